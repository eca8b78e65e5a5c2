//! The plant's actuator input in real time, and its failsafe: the newest valid command and its
//! age, a stale command held for `actuator_hold_ms`, then the fallback (hover thrust, zero
//! torque), and the timing of each new command applied.

use uav_math::plant::ActuatorCommand;
use uav_msgs::{Actuator, ActuatorTopic, event};
use uav_runtime::clock::now_ns;
use uav_runtime::ipc::IpcError;

use crate::loops::driver::Io;
use crate::loops::freshness::{Freshness, Input};
use crate::loops::messages;
use crate::loops::validate::{self, Limits};

/// The command to hold in real time, from the actuator input's freshness.
pub struct CommandHold {
    pub fallback: ActuatorCommand,
    pub hold_ns: u64,
    pub started_ns: u64,
    pub in_fallback: bool,
}

impl CommandHold {
    /// Returns the command to apply, and whether the fallback was just
    /// entered (`Some(true)`) or left (`Some(false)`).
    pub fn apply(
        &mut self,
        f: Freshness<uav_msgs::Actuator>,
        cmd: &mut ActuatorCommand,
        now: u64,
        timeout_ns: u64,
    ) -> Option<bool> {
        let too_old = match f {
            Freshness::Fresh(a) => {
                *cmd = messages::command(&a);
                return self.in_fallback.then(|| {
                    self.in_fallback = false;
                    false
                });
            }
            Freshness::Stale { last, age_ns } => {
                if !self.in_fallback {
                    *cmd = messages::command(&last);
                }
                age_ns > timeout_ns + self.hold_ns
            }
            Freshness::Missing => now.saturating_sub(self.started_ns) > timeout_ns + self.hold_ns,
        };
        if too_old && !self.in_fallback {
            self.in_fallback = true;
            *cmd = self.fallback;
            return Some(true);
        }
        None
    }
}

/// The actuator input in real time: the newest valid command and its age,
/// the hold-then-fallback, and the timing of each new command applied.
pub struct ActuatorIn {
    pub input: Input<ActuatorTopic>,
    pub hold: CommandHold,
    pub limits: Limits,
    pub timeout_ns: u64,
    pub last_cmd_ns: u64,
}

impl ActuatorIn {
    /// Takes what arrived since the last cycle and updates the command to hold.
    pub fn update(
        &mut self,
        cmd: &mut ActuatorCommand,
        io: &mut Io,
        tick: u64,
    ) -> Result<(), IpcError> {
        let limits = self.limits;
        let valid = |a: &Actuator| validate::actuator(a, &limits);
        let fresh = io.poll(&mut self.input, valid, event::INPUT_ACTUATOR, tick)?;
        let now = now_ns();
        if let Freshness::Fresh(a) = fresh
            && a.header.publish_ns != self.last_cmd_ns
        {
            // A new command applied: how old its samples are now.
            self.last_cmd_ns = a.header.publish_ns;
            let timer = io.timer();
            timer.record_input_age(0, now.saturating_sub(a.header.publish_ns));
            timer.record(0, now.saturating_sub(a.header.sample_ns));
            if a.setpoint_sample_ns > 0 {
                timer.record(1, now.saturating_sub(a.setpoint_sample_ns));
            }
        }
        let events = &mut io.events;
        match self.hold.apply(fresh, cmd, now, self.timeout_ns) {
            Some(true) => events.emit(event::FALLBACK_APPLIED, event::INPUT_ACTUATOR, 0.0, tick),
            Some(false) => events.emit(event::FAILSAFE_LEFT, event::INPUT_ACTUATOR, 0.0, tick),
            None => Ok(()),
        }
    }
}
