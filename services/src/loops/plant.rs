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

use uav_config::Trigger;
use uav_math::envelope;
use uav_math::plant::{ActuatorCommand, Plant, RigidBodyState};
use uav_math::sim::Rates;
use uav_msgs::{ActuatorTopic, CameraTopic, ImuTopic, PlantSaved, TruthTopic, event};
use uav_runtime::clock::now_ns;
use uav_runtime::ipc::{IpcError, Listener, Publisher, StateStore, Wakeup};
use uav_runtime::periodic::Periodic;

use crate::error::CommandError;
use crate::events::Events;
use crate::loops::actuator_hold::{ActuatorIn, CommandHold};
use crate::loops::driver::{Driver, Io, Process, Schedule};
use crate::loops::freshness::Input;
use crate::loops::lockstep_wait::wait_for;
use crate::loops::messages;
use crate::loops::process::{Mode, ProcessArgs, ms_to_ns, start};
use crate::loops::validate::Limits;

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
            st.write(messages::saved(self.tick, &self.state, &self.cmd))?;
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
        .map_or((cfg.initial_state(), hover), messages::restored);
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
