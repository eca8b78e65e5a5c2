//! The plant's actuator input in real time, and what its actuators do when the commands stop:
//! the newest valid command and its age; a stale command held for `actuator_hold_ms`; then
//! `plant.actuator_loss` (`hold`: the last command for good; `cut`: the last command
//! `actuator_cut_ms` longer, then zero thrust and torque, as a real ESC; `hover`: hover thrust
//! and zero torque, a simulator's kindness); and the timing of each new command applied.
//! Before any command has arrived (the plant's start) the plant holds hover thrust whatever
//! the loss: the vehicle is handed over in hover.

use uav_config::ActuatorLoss;
use uav_math::plant::ActuatorCommand;
use uav_msgs::{Actuator, ActuatorTopic, event};
use uav_runtime::clock::now_ns;
use uav_runtime::ipc::IpcError;

use crate::loops::arbiter::Arbiter;
use crate::loops::driver::Io;
use crate::loops::freshness::{Freshness, Input};
use crate::loops::messages;
use crate::loops::validate::{self, Limits};

/// Event codes of the attitude loop's two replicas, and their names.
pub const ATTITUDE_SOURCES: [u32; 2] = [event::SOURCE_ATTITUDE, event::SOURCE_ATTITUDE_B];
pub const ATTITUDE_NAMES: [&str; 2] = ["attitude", "attitude-b"];

/// Where the commands are.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Loss {
    /// Fresh, or stale and still held.
    Commanded,
    /// Held `hold_ns` past the timeout: the loss behaviour applies.
    Fallback,
    /// `cut`: zero thrust and torque.
    Cut,
}

/// What one [`CommandHold::apply`] changed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Changes {
    /// The hold ended: the loss behaviour began (`fallback_applied`).
    pub fallback: bool,
    /// The actuators were cut (`actuators_cut`).
    pub cut: bool,
    /// A fresh command after a fallback (`failsafe_left`).
    pub left: bool,
}

/// The command to hold in real time, from the actuator input's freshness.
pub struct CommandHold {
    pub loss: ActuatorLoss,
    /// Hover thrust, zero torque: `hover`'s fallback, and the command before the first one.
    pub hover: ActuatorCommand,
    pub hold_ns: u64,
    /// `cut`: how much longer the last command is kept after the hold.
    pub cut_ns: u64,
    pub started_ns: u64,
    pub state: Loss,
}

impl CommandHold {
    /// Updates the command to apply; returns what changed. `age_ns` of a stale command is
    /// that of its IMU sample.
    pub fn apply(
        &mut self,
        f: Freshness<uav_msgs::Actuator>,
        cmd: &mut ActuatorCommand,
        now: u64,
        timeout_ns: u64,
    ) -> Changes {
        let mut changes = Changes::default();
        let (age_ns, never) = match f {
            Freshness::Fresh(a) => {
                *cmd = messages::command(&a);
                changes.left =
                    std::mem::replace(&mut self.state, Loss::Commanded) != Loss::Commanded;
                return changes;
            }
            Freshness::Stale { last, age_ns } => {
                if self.state == Loss::Commanded {
                    *cmd = messages::command(&last);
                }
                (age_ns, false)
            }
            Freshness::Missing => (now.saturating_sub(self.started_ns), true),
        };
        let held = timeout_ns + self.hold_ns;
        if self.state == Loss::Commanded && age_ns > held {
            self.state = Loss::Fallback;
            changes.fallback = true;
            match self.loss {
                _ if never => *cmd = self.hover,
                ActuatorLoss::Hover => *cmd = self.hover,
                ActuatorLoss::Hold | ActuatorLoss::Cut => {}
            }
        }
        let cut_due = self.loss == ActuatorLoss::Cut && !never && age_ns > held + self.cut_ns;
        if self.state == Loss::Fallback && cut_due {
            self.state = Loss::Cut;
            changes.cut = true;
            *cmd = ActuatorCommand::default();
        }
        changes
    }
}

/// The actuator input in real time: the newest valid command and its age,
/// the hold-then-fallback, and the timing of each new command applied.
pub struct ActuatorIn {
    pub input: Input<ActuatorTopic>,
    /// The attitude loop runs a hot standby: its commands are arbitrated.
    pub arbiter: Option<Arbiter<Actuator>>,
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
        let subject = event::INPUT_ACTUATOR;
        let fresh = match &mut self.arbiter {
            Some(arbiter) => io.poll_arbitrated(
                &mut self.input,
                (valid, arbiter),
                (subject, ATTITUDE_SOURCES),
                tick,
            )?,
            None => io.poll(&mut self.input, valid, subject, tick)?,
        };
        let now = now_ns();
        if let Freshness::Fresh(a) = fresh
            && a.header.publish_ns != self.last_cmd_ns
        {
            // A new command applied: how old its samples are now (its publish time on the
            // attitude loop's clock, its sample times on the plant's).
            self.last_cmd_ns = a.header.publish_ns;
            let published = io.clock.publish_to_local("attitude", a.header.publish_ns);
            let sample_now = io.clock.sample_now(now);
            let timer = io.timer();
            timer.record_input_age(0, now.saturating_sub(published));
            timer.record(0, sample_now.saturating_sub(a.header.sample_ns));
            if a.setpoint_sample_ns > 0 {
                timer.record(1, sample_now.saturating_sub(a.setpoint_sample_ns));
            }
        }
        let events = &mut io.events;
        let changes = self.hold.apply(fresh, cmd, now, self.timeout_ns);
        let subject = event::INPUT_ACTUATOR;
        if changes.fallback {
            events.emit(event::FALLBACK_APPLIED, subject, 0.0, tick);
        }
        if changes.cut {
            let age_ms = match fresh {
                Freshness::Stale { age_ns, .. } => crate::loops::process::ns_to_ms(age_ns),
                _ => 0.0,
            };
            events.emit(event::ACTUATORS_CUT, subject, age_ms, tick);
        }
        if changes.left {
            events.emit(event::FAILSAFE_LEFT, subject, 0.0, tick);
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;
    const TIMEOUT: u64 = 5 * MS;

    fn hold(loss: ActuatorLoss, cut_ms: u64) -> CommandHold {
        CommandHold {
            loss,
            hover: ActuatorCommand {
                thrust_n: 9.81,
                ..ActuatorCommand::default()
            },
            hold_ns: 20 * MS,
            cut_ns: cut_ms * MS,
            started_ns: 0,
            state: Loss::Commanded,
        }
    }

    fn last() -> Actuator {
        Actuator {
            thrust_n: 12.0,
            torque_nm: [0.01, -0.02, 0.003],
            ..Actuator::default()
        }
    }

    fn stale(age_ms: u64) -> Freshness<Actuator> {
        Freshness::Stale {
            last: last(),
            age_ns: age_ms * MS,
        }
    }

    /// Applies a fresh command, then stale ones of these ages; the command after each.
    fn fly(h: &mut CommandHold, ages_ms: &[u64]) -> Vec<(ActuatorCommand, Changes)> {
        let mut cmd = ActuatorCommand::default();
        h.apply(Freshness::Fresh(last()), &mut cmd, 0, TIMEOUT);
        ages_ms
            .iter()
            .map(|a| {
                let c = h.apply(stale(*a), &mut cmd, 0, TIMEOUT);
                (cmd, c)
            })
            .collect()
    }

    const FALLBACK: Changes = Changes {
        fallback: true,
        cut: false,
        left: false,
    };

    #[test]
    fn hold_keeps_the_last_command_for_good() {
        let last_cmd = messages::command(&last());
        let steps = fly(&mut hold(ActuatorLoss::Hold, 0), &[10, 25, 26, 10_000]);
        assert_eq!(steps[0], (last_cmd, Changes::default()));
        assert_eq!(steps[1], (last_cmd, Changes::default()));
        assert_eq!(steps[2], (last_cmd, FALLBACK));
        assert_eq!(steps[3], (last_cmd, Changes::default()));
    }

    #[test]
    fn hover_applies_hover_thrust_and_zero_torque_after_the_hold() {
        let h = &mut hold(ActuatorLoss::Hover, 0);
        let steps = fly(h, &[25, 26, 10_000]);
        assert_eq!(steps[0].0, messages::command(&last()));
        assert_eq!(steps[1], (h.hover, FALLBACK));
        assert_eq!(steps[2], (h.hover, Changes::default()));
    }

    #[test]
    fn cut_zeroes_thrust_and_torque_after_the_hold_and_the_cut_delay() {
        let last_cmd = messages::command(&last());
        let zero = ActuatorCommand::default();
        let cut = Changes {
            cut: true,
            ..Changes::default()
        };
        // at once after the hold
        let steps = fly(&mut hold(ActuatorLoss::Cut, 0), &[25, 26, 1000]);
        assert_eq!(steps[0], (last_cmd, Changes::default()));
        assert_eq!(
            steps[1],
            (
                zero,
                Changes {
                    cut: true,
                    ..FALLBACK
                }
            )
        );
        assert_eq!(steps[2], (zero, Changes::default()));
        // 100 ms later: the last command until then
        let steps = fly(&mut hold(ActuatorLoss::Cut, 100), &[26, 125, 126]);
        assert_eq!(steps[0], (last_cmd, FALLBACK));
        assert_eq!(steps[1], (last_cmd, Changes::default()));
        assert_eq!(steps[2], (zero, cut));
    }

    #[test]
    fn a_fresh_command_after_a_cut_is_applied_and_leaves_the_fallback() {
        let h = &mut hold(ActuatorLoss::Cut, 0);
        fly(h, &[26]);
        assert_eq!(h.state, Loss::Cut);
        let mut cmd = ActuatorCommand::default();
        let c = h.apply(Freshness::Fresh(last()), &mut cmd, 0, TIMEOUT);
        assert_eq!(
            (cmd, c),
            (
                messages::command(&last()),
                Changes {
                    left: true,
                    ..Changes::default()
                }
            )
        );
    }

    #[test]
    fn before_the_first_command_the_plant_holds_hover_whatever_the_loss() {
        for loss in [ActuatorLoss::Hold, ActuatorLoss::Cut, ActuatorLoss::Hover] {
            let h = &mut hold(loss, 0);
            let mut cmd = h.hover;
            for now_ms in [10, 26, 1000] {
                h.apply(Freshness::Missing, &mut cmd, now_ms * MS, TIMEOUT);
                assert_eq!(cmd, h.hover, "{loss:?} at {now_ms} ms");
            }
            assert_eq!(h.state, Loss::Fallback);
        }
    }
}
