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
use uav_math::envelope;
use uav_math::plant::{ActuatorCommand, Plant, RigidBodyState};
use uav_math::sim::Rates;
use uav_msgs::{Actuator, ActuatorTopic, CameraTopic, ImuTopic, PlantSaved, TruthTopic, event};
use uav_runtime::clock::now_ns;
use uav_runtime::ipc::{IpcError, Listener, Publisher, StateStore, Wakeup};
use uav_runtime::periodic::Periodic;

use crate::error::CommandError;
use crate::events::Events;
use crate::loops::driver::{Driver, Io, Process, Schedule};
use crate::loops::freshness::{Freshness, Input};
use crate::loops::lockstep_wait::wait_for;
use crate::loops::messages;
use crate::loops::process::{Mode, ProcessArgs, ms_to_ns, start};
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

/// The physics, what it publishes, and where it saves its state.
struct PlantLoop {
    plant: Plant,
    rates: Rates,
    dt_s: f64,
    period_ns: u64,
    t0_ns: u64,
    state: RigidBodyState,
    cmd: ActuatorCommand,
    /// The physics tick of `state`.
    tick: u64,
    /// The last tick of the flight (`--duration`), if any.
    last_tick: Option<u64>,
    /// Physics ticks per IMU, camera, truth and attitude tick.
    imu_div: u64,
    camera_div: u64,
    truth_div: u64,
    attitude_div: u64,
    imu_pub: Publisher<ImuTopic>,
    camera_pub: Publisher<CameraTopic>,
    truth_pub: Publisher<TruthTopic>,
    actuator: ActuatorIn,
    store: Option<StateStore<PlantSaved>>,
    /// The saved state this plant resumed from, until its first release.
    resume: Option<PlantSaved>,
    first: bool,
    /// Lockstep: the actuator's wake-ups.
    lockstep: Option<Listener<ActuatorTopic>>,
}

impl PlantLoop {
    /// The state of this tick against the sane envelope; outside, the `diverged` event.
    fn within(&self, io: &mut Io) -> Result<(), CommandError> {
        envelope::check(&self.state, self.rates.tick_time_s(self.tick)).map_err(|d| {
            // Best effort: the exit status says it too.
            let _ = io.events.diverged(&d, self.tick);
            CommandError::diverged(&d, String::new())
        })
    }

    /// The sensors of this tick, on their ticks.
    fn sense(&mut self, sample_ns: u64) -> Result<(), IpcError> {
        if self.tick.is_multiple_of(self.imu_div) {
            self.imu_pub
                .send(messages::imu(&self.state, self.tick, sample_ns))?;
        }
        if self.tick.is_multiple_of(self.camera_div) {
            self.camera_pub
                .send(messages::camera(&self.state, self.tick, sample_ns))?;
        }
        Ok(())
    }

    /// The truth row of this tick (on its ticks), the saved state, one physics step. Returns
    /// the truth rows published.
    fn log_and_step(&mut self, sample_ns: u64) -> Result<u64, IpcError> {
        let mut rows = 0;
        if self.tick.is_multiple_of(self.truth_div) {
            let t_s = self.rates.tick_time_s(self.tick);
            self.truth_pub.send(messages::truth(
                &self.state,
                &self.cmd,
                t_s,
                self.tick,
                sample_ns,
            ))?;
            rows = 1;
        }
        if let Some(st) = &mut self.store {
            st.write(saved(self.tick, &self.state, &self.cmd))?;
        }
        self.state = self.plant.step(&self.state, &self.cmd, self.dt_s);
        self.tick += 1;
        Ok(rows)
    }

    /// Physics keeps up with the clock through skipped releases, and the flight log keeps
    /// every truth row (at the time each tick was due).
    fn catch_up(&mut self, io: &mut Io, release_index: u64) -> Result<(), CommandError> {
        while self.tick < release_index {
            self.within(io)?;
            if self.tick.is_multiple_of(self.truth_div) {
                let at_ns = self.t0_ns + self.tick * self.period_ns;
                let t_s = self.rates.tick_time_s(self.tick);
                self.truth_pub.send(messages::truth(
                    &self.state,
                    &self.cmd,
                    t_s,
                    self.tick,
                    at_ns,
                ))?;
            }
            self.state = self.plant.step(&self.state, &self.cmd, self.dt_s);
            self.tick += 1;
        }
        Ok(())
    }

    /// Whether the flight goes on after this tick.
    fn more(&self) -> bool {
        self.last_tick.is_none_or(|last| self.tick <= last)
    }
}

impl Process for PlantLoop {
    fn cycle(&mut self, io: &mut Io) -> Result<bool, CommandError> {
        let release = io.release.expect("the plant runs on its timer");
        if std::mem::take(&mut self.first) {
            // A restarted plant resumes its saved state at the current tick; the downtime is a
            // gap in the log.
            self.tick = release.index;
            if let Some(p) = self.resume.take() {
                let gap_ms = self.rates.ticks_to_s(self.tick.saturating_sub(p.tick)) * 1e3;
                let source = event::SOURCE_PLANT;
                io.events
                    .emit(event::RESUMED_FROM_SAVED, source, gap_ms, self.tick)?;
            }
        }
        self.catch_up(io, release.index)?;
        self.within(io)?;
        self.sense(release.release_ns)?;
        self.actuator.update(&mut self.cmd, io, self.tick)?;
        let rows = self.log_and_step(release.release_ns)?;
        io.overrun();
        io.cycle_done(now_ns(), rows);
        Ok(self.more())
    }

    fn step(&mut self, io: &mut Io) -> Result<bool, CommandError> {
        let now = now_ns();
        io.step_started();
        io.released_by(now);
        self.within(io)?;
        self.sense(now)?;
        if self.tick.is_multiple_of(self.attitude_div) {
            // The command computed from this tick's samples.
            let listener = self.lockstep.as_ref().expect("lockstep listens");
            let tick = self.tick;
            let answer = wait_for(
                self.actuator.input.subscriber(),
                listener,
                |a| a.header.tick == tick,
                &[&self.imu_pub, &self.camera_pub],
            )?;
            match answer {
                Some(a) => self.cmd = messages::command(&a),
                None => return Ok(false), // stopped while waiting
            }
        }
        let rows = self.log_and_step(now)?;
        io.overrun();
        io.cycle_done(now_ns(), rows);
        Ok(self.more())
    }

    fn rejected(&self) -> Vec<(&'static str, u64)> {
        vec![("actuator", self.actuator.input.rejected)]
    }
}

pub fn run(args: &ProcessArgs) -> Result<(), CommandError> {
    set_up_and_run(args).map_err(|e| e.in_process("plant"))
}

fn set_up_and_run(args: &ProcessArgs) -> Result<(), CommandError> {
    let s = start("plant", args)?;
    let cfg = &s.config;
    let rates = cfg.rates();
    let realtime = args.mode == Mode::Realtime;
    let events = Events::new(&s.ipc, event::SOURCE_PLANT)?;
    let timeout_ns = ms_to_ns(cfg.plant.actuator_timeout_ms);
    let store = realtime
        .then(|| StateStore::open_or_create(&s.ipc, STATE_STORE, PlantSaved::default()))
        .transpose()?;
    let period_ns = 1_000_000_000 / u64::from(rates.physics_hz);
    let hover = ActuatorCommand {
        thrust_n: cfg.vehicle().hover_thrust_n(),
        ..ActuatorCommand::default()
    };
    let actuator = ActuatorIn {
        input: Input::new(
            s.ipc.subscriber::<ActuatorTopic>()?,
            realtime.then_some(timeout_ns),
        ),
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
    // Before the first command arrives, real time holds hover thrust; in lockstep the first
    // command is always waited for.
    let resume = store.as_ref().map(|st| st.read()).filter(|p| p.valid == 1);
    let (state, cmd) = resume
        .as_ref()
        .map_or((cfg.initial_state(), hover), restored);
    let div = |hz| rates.divisor(hz);
    let mut plant = PlantLoop {
        plant: Plant::new(cfg.vehicle()),
        rates,
        dt_s: rates.ticks_to_s(1),
        period_ns,
        t0_ns: s.t0_ns,
        state,
        cmd,
        tick: 0,
        last_tick: args
            .duration
            .map(|d| (d * f64::from(rates.physics_hz)).round() as u64),
        imu_div: div(rates.imu_hz),
        camera_div: div(rates.camera_hz),
        truth_div: div(rates.log_hz),
        attitude_div: div(rates.attitude_hz),
        imu_pub: s
            .ipc
            .publisher::<ImuTopic>(wakeup(args.mode, cfg.attitude.trigger))?,
        camera_pub: s
            .ipc
            .publisher::<CameraTopic>(wakeup(args.mode, cfg.position.trigger))?,
        truth_pub: s.ipc.publisher::<TruthTopic>(Wakeup::Silent)?,
        actuator,
        store,
        resume,
        first: true,
        lockstep: (!realtime)
            .then(|| s.ipc.listener::<ActuatorTopic>())
            .transpose()?,
    };
    let schedule = if realtime {
        let spin_ns = cfg.realtime.spin_us * 1000;
        Schedule::Timer(Periodic::joining(period_ns, s.t0_ns, spin_ns, now_ns()))
    } else {
        Schedule::Lockstep
    };
    let extras = ["end_to_end_imu", "end_to_end_camera"];
    Driver::new(
        &s,
        schedule,
        events,
        period_ns,
        &["actuator"],
        &extras,
        args.out.clone(),
    )
    .run(&mut plant)
}
