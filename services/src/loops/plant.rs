//! `uav-plant`: integrates the rigid body at the physics rate holding the
//! latest actuator command, and publishes the IMU, the camera and the truth
//! on their ticks. Per physics tick `k`, the order of `uav-math`'s `sim`:
//! sensors of tick `k`, the command to hold, the truth row, one step.
//!
//! Faults (real time): a stale actuator command is held for
//! `actuator_hold_ms`, then the safe fallback (hover thrust, zero torque)
//! is applied and reported. The state is saved every step, and a restarted
//! plant resumes from it at the current tick (the downtime is a gap in the
//! log, reported as an event).
//!
//! Every physics step first checks the state against the sane envelope
//! (`uav_math::envelope`, a few comparisons): the first state outside is
//! neither sensed nor logged; the plant reports a `diverged` event, writes
//! its statistics and timing as on a normal end, and exits with status 3.
//! In lockstep the commands are applied unvalidated, as `sim` applies them
//! (that is what makes the two equal to the last bit): a non-finite command
//! shows as a non-finite state one step later, and stops the flight there.

use nalgebra::Vector3;
use uav_config::Trigger;
use uav_math::envelope::{self, Divergence};
use uav_math::plant::{ActuatorCommand, Plant, RigidBodyState};
use uav_msgs::{ActuatorTopic, CameraTopic, ImuTopic, PlantSaved, TruthTopic, event};
use uav_runtime::clock::now_ns;
use uav_runtime::ipc::{IpcError, StateStore, Wakeup};
use uav_runtime::latency::LoopTimer;
use uav_runtime::periodic::Periodic;
use uav_runtime::shutdown::stop_requested;

use crate::error::CommandError;
use crate::events::Events;
use crate::loops::freshness::{Freshness, Input};
use crate::loops::lockstep_wait::wait_for;
use crate::loops::messages;
use crate::loops::process::{
    Mode, Overrun, ProcessArgs, ProcessStats, ipc_err, ms_to_ns, start, write_timing,
};
use crate::loops::validate::{self, Limits};

/// Name of the plant's state store.
pub const STATE_STORE: &str = "plant-state";

/// Wake-ups the consumer needs: events in lockstep and for an event trigger.
fn wakeup(mode: Mode, consumer: Trigger) -> Wakeup {
    if mode == Mode::Lockstep || consumer == Trigger::Event {
        Wakeup::Notify
    } else {
        Wakeup::Silent
    }
}

fn saved(tick: u64, s: &RigidBodyState, cmd: &ActuatorCommand) -> PlantSaved {
    PlantSaved {
        valid: 1,
        tick,
        pos_m: s.pos_m.into(),
        vel_m_s: s.vel_m_s.into(),
        r: uav_math::so3::to_row_major(&s.r),
        omega_rad_s: s.omega_rad_s.into(),
        thrust_n: cmd.thrust_n,
        torque_nm: cmd.torque_nm.into(),
    }
}

fn restored(p: &PlantSaved) -> (RigidBodyState, ActuatorCommand) {
    (
        RigidBodyState {
            pos_m: Vector3::from(p.pos_m),
            vel_m_s: Vector3::from(p.vel_m_s),
            r: uav_math::so3::from_row_major(&p.r),
            omega_rad_s: Vector3::from(p.omega_rad_s),
        },
        ActuatorCommand {
            thrust_n: p.thrust_n,
            torque_nm: Vector3::from(p.torque_nm),
        },
    )
}

/// The command to hold in real time, from the actuator input's freshness.
struct CommandHold {
    fallback: ActuatorCommand,
    hold_ns: u64,
    started_ns: u64,
    in_fallback: bool,
}

impl CommandHold {
    /// Returns the command to apply, and whether the fallback was just
    /// entered (`Some(true)`) or left (`Some(false)`).
    fn apply(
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
struct ActuatorIn {
    input: Input<ActuatorTopic>,
    hold: CommandHold,
    limits: Limits,
    timeout_ns: u64,
    last_cmd_ns: u64,
}

impl ActuatorIn {
    /// Takes what arrived since the last cycle and updates the command to hold.
    fn update(
        &mut self,
        cmd: &mut ActuatorCommand,
        timer: &mut LoopTimer,
        events: &mut Events,
        tick: u64,
    ) -> Result<(), IpcError> {
        let limits = self.limits;
        let rejected = self.input.poll(|a| validate::actuator(a, &limits))?;
        events.rejected(rejected, event::INPUT_ACTUATOR, tick)?;
        let now = now_ns();
        let (fresh, change) = self.input.check(now);
        if let Freshness::Fresh(a) = fresh
            && a.header.publish_ns != self.last_cmd_ns
        {
            // A new command applied: how old its samples are now.
            self.last_cmd_ns = a.header.publish_ns;
            timer.record_input_age(0, now.saturating_sub(a.header.publish_ns));
            timer.record(0, now.saturating_sub(a.header.sample_ns));
            if a.setpoint_sample_ns > 0 {
                timer.record(1, now.saturating_sub(a.setpoint_sample_ns));
            }
        }
        events.transition(change, event::INPUT_ACTUATOR, tick)?;
        match self.hold.apply(fresh, cmd, now, self.timeout_ns) {
            Some(true) => events.emit(event::FALLBACK_APPLIED, event::INPUT_ACTUATOR, 0.0, tick),
            Some(false) => events.emit(event::FAILSAFE_LEFT, event::INPUT_ACTUATOR, 0.0, tick),
            None => Ok(()),
        }
    }
}

pub fn run(args: &ProcessArgs) -> Result<(), CommandError> {
    let s = start("plant", args)?;
    let err = ipc_err("plant");
    let cfg = &s.config;
    let rates = cfg.rates();
    let realtime = args.mode == Mode::Realtime;
    let mut imu_pub = s
        .ipc
        .publisher::<ImuTopic>(wakeup(args.mode, cfg.attitude.trigger))
        .map_err(&err)?;
    let mut cam_pub = s
        .ipc
        .publisher::<CameraTopic>(wakeup(args.mode, cfg.position.trigger))
        .map_err(&err)?;
    let mut truth_pub = s
        .ipc
        .publisher::<TruthTopic>(Wakeup::Silent)
        .map_err(&err)?;
    let mut events = Events::new(&s.ipc, event::SOURCE_PLANT).map_err(&err)?;
    let timeout_ns = ms_to_ns(cfg.plant.actuator_timeout_ms);
    let act_listener = (!realtime)
        .then(|| s.ipc.listener::<ActuatorTopic>())
        .transpose()
        .map_err(&err)?;
    let mut store = realtime
        .then(|| StateStore::open_or_create(&s.ipc, STATE_STORE, PlantSaved::default()))
        .transpose()
        .map_err(&err)?;
    let plant = Plant::new(cfg.vehicle());
    let dt_s = rates.ticks_to_s(1);
    let period_ns = 1_000_000_000 / u64::from(rates.physics_hz);
    let last_tick = args
        .duration
        .map(|d| (d * f64::from(rates.physics_hz)).round() as u64);
    let div = |hz| rates.divisor(hz);
    let (imu_div, cam_div, truth_div, att_div) = (
        div(rates.imu_hz),
        div(rates.camera_hz),
        div(rates.log_hz),
        div(rates.attitude_hz),
    );
    let hover = ActuatorCommand {
        thrust_n: cfg.vehicle().hover_thrust_n(),
        ..ActuatorCommand::default()
    };
    let input = Input::new(
        s.ipc.subscriber::<ActuatorTopic>().map_err(&err)?,
        realtime.then_some(timeout_ns),
    );
    let mut actuator = ActuatorIn {
        input,
        hold: CommandHold {
            fallback: hover,
            hold_ns: ms_to_ns(cfg.plant.actuator_hold_ms),
            // Counted from tick 0 (or from now, for a restarted plant).
            started_ns: now_ns().max(s.t0_ns),
            in_fallback: false,
        },
        limits: Limits::for_vehicle(&cfg.vehicle()),
        timeout_ns,
        last_cmd_ns: 0,
    };
    // Before the first command arrives, real time holds hover thrust; in
    // lockstep the first command is always waited for.
    let (mut state, mut cmd) = (cfg.initial_state(), hover);
    let resume = store.as_ref().map(|st| st.read()).filter(|p| p.valid == 1);
    if let Some(p) = &resume {
        (state, cmd) = restored(p);
    }
    let mut stats = ProcessStats::new(&s);
    let deadline = Some(cfg.deadline_ns("plant"));
    let extras = ["end_to_end_imu", "end_to_end_camera"];
    let mut timer = LoopTimer::new("plant", period_ns, deadline, &["actuator"], &extras);
    let mut overrun = Overrun::new(cfg, "plant");
    let started_ns = now_ns();
    let mut periodic = Periodic::joining(period_ns, s.t0_ns, cfg.realtime.spin_us * 1000, now_ns());
    let mut tick: u64 = 0;
    let mut first = true;
    // The state of `tick` against the envelope, at that tick's time.
    let within = |state: &RigidBodyState, tick: u64| {
        envelope::check(state, rates.tick_time_s(tick)).map_err(|d| (d, tick))
    };
    let mut diverged: Option<(Divergence, u64)> = None;
    'flight: while !stop_requested() && last_tick.is_none_or(|last| tick <= last) {
        let sample_ns = if realtime {
            let release = periodic.wait();
            stats.cycle(release.start_ns);
            timer.on_release(release.release_ns, release.start_ns, release.skipped);
            if first {
                // A restarted plant resumes its saved state at the current
                // tick; the downtime is a gap in the log.
                tick = release.index;
                if let Some(p) = &resume {
                    let gap_ms = rates.ticks_to_s(tick.saturating_sub(p.tick)) * 1e3;
                    events
                        .emit(event::RESUMED_FROM_SAVED, event::SOURCE_PLANT, gap_ms, tick)
                        .map_err(&err)?;
                }
                first = false;
            } else {
                stats.skipped_releases += release.skipped;
            }
            // Physics keeps up with the clock through skipped releases,
            // and the flight log keeps every truth row.
            while tick < release.index {
                if let Err(d) = within(&state, tick) {
                    diverged = Some(d);
                    break 'flight;
                }
                if tick.is_multiple_of(truth_div) {
                    let at_ns = s.t0_ns + tick * period_ns;
                    truth_pub
                        .send(messages::truth(
                            &state,
                            &cmd,
                            rates.tick_time_s(tick),
                            tick,
                            at_ns,
                        ))
                        .map_err(&err)?;
                }
                state = plant.step(&state, &cmd, dt_s);
                tick += 1;
            }
            release.release_ns
        } else {
            let now = now_ns();
            stats.cycle(now);
            timer.on_release(now, now, 0);
            now
        };
        if let Err(d) = within(&state, tick) {
            diverged = Some(d);
            break;
        }
        if tick.is_multiple_of(imu_div) {
            imu_pub
                .send(messages::imu(&state, tick, sample_ns))
                .map_err(&err)?;
        }
        if tick.is_multiple_of(cam_div) {
            cam_pub
                .send(messages::camera(&state, tick, sample_ns))
                .map_err(&err)?;
        }
        match &act_listener {
            None => actuator
                .update(&mut cmd, &mut timer, &mut events, tick)
                .map_err(&err)?,
            Some(listener) if tick.is_multiple_of(att_div) => {
                // Lockstep: the command computed from this tick's samples.
                let sub = actuator.input.subscriber();
                let answer = wait_for(
                    sub,
                    listener,
                    |a| a.header.tick == tick,
                    &[&imu_pub, &cam_pub],
                );
                match answer.map_err(&err)? {
                    Some(a) => cmd = messages::command(&a),
                    None => break, // stopped while waiting
                }
            }
            Some(_) => {}
        }
        if tick.is_multiple_of(truth_div) {
            let t_s = rates.tick_time_s(tick);
            truth_pub
                .send(messages::truth(&state, &cmd, t_s, tick, sample_ns))
                .map_err(&err)?;
            stats.published += 1;
        }
        if let Some(st) = &mut store {
            st.write(saved(tick, &state, &cmd)).map_err(&err)?;
        }
        state = plant.step(&state, &cmd, dt_s);
        tick += 1;
        overrun.maybe();
        timer.on_publish(now_ns());
    }
    if let Some((d, tick)) = &diverged {
        // Best effort: the exit status says it too.
        let _ = events.diverged(d, *tick);
    }
    stats
        .rejected
        .insert("actuator".into(), actuator.input.rejected);
    write_timing(args.out.as_deref(), "plant", &timer, started_ns)?;
    stats.finish(args.out.as_deref())?;
    match diverged {
        Some((at, _)) => Err(CommandError::diverged(&at, String::new())),
        None => Ok(()),
    }
}
