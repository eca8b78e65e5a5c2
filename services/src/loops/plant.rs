//! `uav-plant`: integrates the rigid body at the physics rate holding the
//! latest actuator command, and publishes the IMU, the camera and the truth
//! on their ticks. Per physics tick `k`, the order of `uav-math`'s `sim`:
//! sensors of tick `k`, the command to hold, the truth row, one step.
//!
//! The physics is `uav_math::world`: the rigid body with the scenario's
//! wind, motors and ground, and the scenario's sensors; a crash into the
//! ground reports a `crashed` event and ends the plant with status 4.
//!
//! Faults (real time): a stale actuator command is held for
//! `actuator_hold_ms`, then `actuator_loss` applies and is reported (`hold`
//! the last command, `cut` zero thrust and torque after `actuator_cut_ms`,
//! `hover` hover thrust and zero torque: `actuator_hold`). The world is
//! saved after every step, and a restarted plant resumes from it **at its
//! saved tick**: the world pauses while the plant is dead (simulated time,
//! the mission and the gusts included), and the downtime is reported as an event. A plant's ticks keep
//! the same phase to the release grid (a fresh plant starts tick 0, and a
//! restarted one its saved tick, on a release congruent to it modulo every
//! sensor's and loop's period), so the controllers' timers still read each
//! sample when it is due.
//!
//! Every physics step first checks the state against the sane envelope
//! (`uav_math::envelope`, a few comparisons): the first state outside is
//! neither sensed nor logged; the plant reports a `diverged` event, writes
//! its statistics and timing as on a normal end, and exits with status 3.
//! In lockstep every command is checked for its form (`validate::Rules`) and a
//! malformed one of another publisher rejected and counted, but the attitude
//! loop's own command is applied as `sim` applies it (that is what makes the
//! two equal to the last bit): a non-finite command shows as a non-finite
//! state one step later, and stops the flight there.

use uav_config::Trigger;
use uav_math::envelope;
use uav_math::ground::Contact;
use uav_math::plant::ActuatorCommand;
use uav_math::sim::Rates;
use uav_math::world::{World, WorldState};
use uav_msgs::{ActuatorTopic, CameraTopic, ImuTopic, PlantSaved, TruthTopic, event};
use uav_runtime::clock::now_ns;
use uav_runtime::ipc::{IpcError, Listener, Publisher, StateStore, Wakeup};
use uav_runtime::periodic::Periodic;

use crate::error::CommandError;
use crate::events::Events;
use crate::loops::actuator_hold::{
    ATTITUDE_NAMES, ATTITUDE_SOURCES, ActuatorIn, CommandHold, Loss,
};
use crate::loops::arbiter::Arbiter;
use crate::loops::driver::{Driver, Io, Process, Schedule};
use crate::loops::freshness::Input;
use crate::loops::lockstep_wait::{Handoff, Reconnect, Wait, wait_for, wait_for_each};
use crate::loops::messages;
use crate::loops::process::{Mode, ProcessArgs, ms_to_ns, ns_to_ms, start};
use crate::loops::timing_files::Arbitrated as ArbitrationFigures;
use crate::loops::timing_files::Rejected;
use crate::loops::validate::{self, Limits, Rules};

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
    world: World,
    rates: Rates,
    dt_s: f64,
    period_ns: u64,
    t0_ns: u64,
    state: WorldState,
    cmd: ActuatorCommand,
    /// The physics tick of `state`.
    tick: u64,
    /// Real time: the release index minus the tick, fixed at the first release flown.
    offset: Option<u64>,
    /// Physics ticks per common period of every sensor and loop.
    align: u64,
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
    /// Lockstep: the actuator's wake-ups.
    lockstep: Option<Listener<ActuatorTopic>>,
    /// Lockstep: how the wait for a command waits, on an attitude tick (the attitude loop
    /// answers) and on a tick whose camera sample the position loop answers first.
    wait_attitude: Wait,
    wait_position: Wait,
    /// Physics ticks per position tick.
    position_div: u64,
}

impl PlantLoop {
    /// The state of this tick against the sane envelope; outside, the `diverged` event.
    fn within(&self, io: &mut Io) -> Result<(), CommandError> {
        envelope::check(&self.state.body, self.rates.tick_time_s(self.tick)).map_err(|d| {
            // Best effort: the exit status says it too.
            io.events.diverged(&d, self.tick);
            CommandError::diverged(&d, String::new())
        })
    }

    /// The sensors of this tick, on their ticks (a lost camera sample is not sent). Returns
    /// whether a camera sample was sent.
    fn sense(&mut self, sample_ns: u64) -> Result<bool, IpcError> {
        let tick = self.tick;
        let mut camera = false;
        if tick.is_multiple_of(self.imu_div) {
            let measured = self.world.imu(&self.state, tick);
            self.imu_pub
                .send(messages::imu(&measured, tick, sample_ns))?;
        }
        if tick.is_multiple_of(self.camera_div)
            && let Some(pos) = self.world.camera(&self.state, tick)
        {
            self.camera_pub
                .send(messages::camera(&pos, tick, sample_ns))?;
            camera = true;
        }
        Ok(camera)
    }

    /// The truth row of this tick (on its ticks, stamped `sample_ns`), one physics step, the
    /// saved state. Returns the truth rows published.
    fn log_and_step(&mut self, io: &mut Io, sample_ns: u64) -> Result<u64, CommandError> {
        let mut rows = 0;
        if self.tick.is_multiple_of(self.truth_div) {
            let t_s = self.rates.tick_time_s(self.tick);
            self.truth_pub.send(messages::truth(
                &self.state.body,
                &self.cmd,
                t_s,
                self.tick,
                sample_ns,
            ))?;
            rows = 1;
        }
        self.step_world(io)?;
        if let Some(st) = &mut self.store {
            st.write(messages::saved(self.tick, &self.state, &self.cmd, now_ns()))?;
        }
        Ok(rows)
    }

    /// One step of the world; a touchdown is reported, a crash ends the plant.
    fn step_world(&mut self, io: &mut Io) -> Result<(), CommandError> {
        let (tick, t_s) = (self.tick, self.rates.tick_time_s(self.tick));
        let source = event::SOURCE_PLANT;
        match self
            .world
            .step(&mut self.state, &self.cmd, tick, t_s, self.dt_s)
        {
            Contact::Crashed(c) => {
                // Best effort: the exit status says it too.
                io.events.emit(event::CRASHED, source, c.speed_m_s, tick);
                return Err(CommandError::Crashed {
                    message: c.to_string(),
                    report: String::new(),
                });
            }
            Contact::Landed { speed_m_s } => io.events.emit(event::LANDED, source, speed_m_s, tick),
            Contact::Airborne | Contact::Resting => {}
        }
        self.tick += 1;
        Ok(())
    }

    /// Physics keeps up with the clock through skipped releases, and the flight log keeps
    /// every truth row (at the time each tick was due). Returns the truth rows published.
    fn catch_up(
        &mut self,
        io: &mut Io,
        offset: u64,
        release_index: u64,
    ) -> Result<u64, CommandError> {
        let mut rows = 0;
        while self.tick + offset < release_index && self.more() {
            self.within(io)?;
            let at_ns = self.t0_ns + (self.tick + offset) * self.period_ns;
            rows += self.log_and_step(io, at_ns)?;
        }
        Ok(rows)
    }

    /// The release offset, fixed at the first release congruent to the plant's tick modulo
    /// `align` (`None`: wait for it). A resumed plant reports its downtime then.
    fn join(&mut self, io: &mut Io, release_index: u64) -> Result<Option<u64>, IpcError> {
        if let Some(o) = self.offset {
            return Ok(Some(o));
        }
        if release_index % self.align != self.tick % self.align || release_index < self.tick {
            return Ok(None);
        }
        let offset = release_index - self.tick;
        self.offset = Some(offset);
        if let Some(p) = self.resume.take() {
            // How long the world stood still.
            let down_ms = ns_to_ms(now_ns().saturating_sub(p.saved_ns));
            let source = event::SOURCE_PLANT;
            io.events
                .emit(event::RESUMED_FROM_SAVED, source, down_ms, self.tick);
        }
        Ok(Some(offset))
    }

    /// Whether the flight goes on after this tick.
    fn more(&self) -> bool {
        self.last_tick.is_none_or(|last| self.tick <= last)
    }

    /// Whether the flight goes on; at its end the plant says so (`flight_ended`), so that the
    /// controllers take their inputs going stale for the end they are.
    fn goes_on(&self, io: &mut Io) -> bool {
        let more = self.more();
        if !more {
            // The last tick flown, and its simulated time.
            let last = self.tick.saturating_sub(1);
            let t_s = self.rates.tick_time_s(last);
            io.events
                .emit(event::FLIGHT_ENDED, event::SOURCE_PLANT, t_s, last);
        }
        more
    }
}

impl Process for PlantLoop {
    fn cycle(&mut self, io: &mut Io) -> Result<bool, CommandError> {
        let release = io.release.expect("the plant runs on its timer");
        let Some(offset) = self.join(io, release.index)? else {
            io.cycle_done(now_ns(), 0);
            return Ok(true); // not yet on the plant's phase
        };
        let caught_up = self.catch_up(io, offset, release.index)?;
        if !self.goes_on(io) {
            // A stall spanned the end of the flight: it ended while catching up.
            io.cycle_done(now_ns(), caught_up);
            return Ok(false);
        }
        self.within(io)?;
        self.sense(release.release_ns)?;
        self.actuator.update(&mut self.cmd, io, self.tick)?;
        let rows = caught_up + self.log_and_step(io, release.release_ns)?;
        io.overrun();
        io.cycle_done(now_ns(), rows);
        Ok(self.goes_on(io))
    }

    fn step(&mut self, io: &mut Io) -> Result<bool, CommandError> {
        let now = now_ns();
        io.step_started(now, now);
        self.within(io)?;
        let camera = self.sense(now)?;
        if self.tick.is_multiple_of(self.attitude_div) {
            // The command computed from this tick's samples (and from the setpoint of its
            // camera sample, on a position tick).
            let listener = self.lockstep.as_ref().expect("lockstep listens");
            let tick = self.tick;
            let how = if camera && tick.is_multiple_of(self.position_div) {
                self.wait_position
            } else {
                self.wait_attitude
            };
            let rules = (
                |a: &uav_msgs::Actuator| Rules::Lockstep.actuator(a),
                |a: &uav_msgs::Actuator| a.header.tick == tick,
            );
            let publishers: [&dyn Reconnect; 2] = [&self.imu_pub, &self.camera_pub];
            let answer = match &mut self.actuator.arbiter {
                None => wait_for(
                    &mut self.actuator.input,
                    listener,
                    rules.0,
                    rules.1,
                    &publishers,
                    how,
                )?,
                // Both replicas' commands: the primary's applied, the other's compared.
                Some(arbiter) => wait_for_each(
                    &mut self.actuator.input,
                    listener,
                    rules,
                    2,
                    &publishers,
                    how,
                )?
                .and_then(|a| io.arbitrate(arbiter, a, (ATTITUDE_SOURCES, tick))),
            };
            match answer {
                Some(a) => self.cmd = messages::command(&a),
                None => return Ok(false), // stopped while waiting
            }
        }
        let rows = self.log_and_step(io, now)?;
        io.overrun();
        io.cycle_done(now_ns(), rows);
        Ok(self.goes_on(io))
    }

    fn rejected(&self) -> Rejected {
        [Some(("actuator", self.actuator.input.rejected)), None]
    }

    fn arbitration(&self) -> Option<ArbitrationFigures> {
        let a = self.actuator.arbiter.as_ref()?;
        Some(("actuator", ATTITUDE_NAMES, *a.record()))
    }
}

pub fn run(args: &ProcessArgs) -> Result<(), CommandError> {
    set_up_and_run(args).map_err(|e| e.in_process("plant"))
}

fn set_up_and_run(args: &ProcessArgs) -> Result<(), CommandError> {
    if let Some(d) = args.duration
        && !(d.is_finite() && d > 0.0)
    {
        return Err(CommandError::Failed(format!(
            "--duration {d}: must be a number of seconds > 0"
        )));
    }
    let s = start("plant", args)?;
    let cfg = &s.config;
    let rates = cfg.rates();
    let realtime = args.mode == Mode::Realtime;
    let events = Events::new(&s.ipc, event::SOURCE_PLANT)?.of_instance(s.instance);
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
        )
        .expecting(&s.run_id, s.producer_nodes("attitude")),
        arbiter: cfg
            .redundancy
            .hot_standby("attitude")
            .then(|| Arbiter::new(ms_to_ns(cfg.redundancy.switch_after_ms))),
        hold: CommandHold {
            loss: cfg.plant.actuator_loss,
            hover,
            hold_ns: ms_to_ns(cfg.plant.actuator_hold_ms),
            cut_ns: ms_to_ns(cfg.plant.actuator_cut_ms),
            // Counted from tick 0 (or from now, for a restarted plant).
            started_ns: now_ns().max(s.t0_ns),
            state: Loss::Commanded,
        },
        limits: Limits::for_vehicle(&cfg.vehicle()),
        timeout_ns,
        last_cmd_ns: 0,
    };
    // Before the first command arrives, real time holds hover thrust; in lockstep the first
    // command is always waited for.
    let resume = store.as_ref().map(|st| st.read()).filter(|p| p.valid == 1);
    if let Some(p) = resume.as_ref().filter(|p| !validate::plant_saved(p)) {
        // The saved world is the flight: a corrupted one cannot be flown on, nor replaced by
        // the initial state (that would teleport the vehicle).
        return Err(CommandError::Failed(format!(
            "the saved state in `{STATE_STORE}` is not a valid state (non-finite, not a rotation \
             or outside the sane envelope): cannot resume at tick {}",
            p.tick
        )));
    }
    let world = World::new(cfg.vehicle(), cfg.scenario());
    let handoff = Handoff::of(cfg, "plant");
    let (state, cmd) = resume.as_ref().map_or_else(
        || (world.start(cfg.initial_state()), hover),
        messages::restored,
    );
    let div = |hz| rates.divisor(hz);
    let align = rates.common_period_ticks();
    let mut plant = PlantLoop {
        world,
        rates,
        dt_s: rates.ticks_to_s(1),
        period_ns,
        t0_ns: s.t0_ns,
        state,
        cmd,
        tick: resume.as_ref().map_or(0, |p| p.tick),
        offset: None,
        align,
        last_tick: args
            .duration
            .map(|d| (d * f64::from(rates.physics_hz)).round() as u64),
        imu_div: div(rates.imu_hz),
        camera_div: div(rates.camera_hz),
        truth_div: div(rates.log_hz),
        attitude_div: div(rates.attitude_hz),
        imu_pub: s
            .ipc
            .publisher::<ImuTopic>(wakeup(args.mode, cfg.attitude.trigger))?
            .of_instance(s.instance),
        camera_pub: s
            .ipc
            .publisher::<CameraTopic>(wakeup(args.mode, cfg.position.trigger))?
            .of_instance(s.instance),
        truth_pub: s
            .ipc
            .publisher::<TruthTopic>(Wakeup::Silent)?
            .of_instance(s.instance),
        actuator,
        store,
        resume,
        lockstep: (!realtime)
            .then(|| s.ipc.listener::<ActuatorTopic>())
            .transpose()?,
        wait_attitude: Wait::needing(&handoff, &["attitude"]),
        wait_position: Wait::needing(&handoff, &["attitude", "position"]),
        position_div: div(rates.position_hz),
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
    )?
    .run(&mut plant)
}
