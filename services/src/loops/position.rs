//! `uav-position`: the position law (15)-(16) on the latest camera sample,
//! publishing the attitude setpoint `(R^d, T)` and its virtual states.
//!
//! With a mission, the law runs toward the set point at the camera sample's
//! time (its physics tick: the mission waits while the plant is dead).
//!
//! Faults (real time): a stale camera stops the publishing (the attitude
//! loop then holds the vehicle level). The virtual states are saved every
//! cycle; a restarted position loop resumes from them if they are fresh
//! (bumpless), otherwise it starts as Proposition 1 does.

use std::time::Duration;

use nalgebra::Vector3;
use uav_config::{Config, Trigger};
use uav_math::position::{OnCameraSamples, PositionController, VirtualState};
use uav_math::sim::Rates;
use uav_math::world::Scenario;
use uav_msgs::{Camera, CameraTopic, PositionSaved, SetpointTopic, event};
use uav_runtime::clock::now_ns;
use uav_runtime::ipc::{IpcError, Listener, Publisher, StateStore, Wakeup};
use uav_runtime::periodic::Periodic;

use crate::error::CommandError;
use crate::events::Events;
use crate::loops::driver::{Driver, Io, Process, Schedule};
use crate::loops::freshness::{Freshness, Input};
use crate::loops::live_params::LiveParams;
use crate::loops::lockstep_wait::{Handoff, Wait, wait_for};
use crate::loops::messages;
use crate::loops::process::{Mode, ProcessArgs, ms_to_ns, ns_to_ms, start};
use crate::loops::timing_files::Rejected;
use crate::loops::validate::{self, Rules};

/// Name of the position loop's state store.
pub const STATE_STORE: &str = "position-state";

/// The controller, what it last consumed, and where it saves its state.
struct PositionLoop {
    /// The configuration flown, with the live changes applied so far.
    config: Config,
    params: LiveParams,
    rates: Rates,
    scenario: Scenario,
    controller: Option<PositionController>,
    last_tick: Option<u64>,
    store: Option<StateStore<PositionSaved>>,
    camera: Input<CameraTopic>,
    out: Publisher<SetpointTopic>,
    /// Woken by the camera's event: compute once per new sample on a position tick.
    event_trigger: bool,
    /// Camera ticks per position tick.
    div: u64,
    /// Lockstep: the camera's wake-ups.
    lockstep: Option<Listener<CameraTopic>>,
    /// How the lockstep wait for the camera waits.
    wait: Wait,
}

impl PositionLoop {
    /// Resumes from the saved virtual states if they are fresh enough.
    /// Returns their age in ms if it did.
    fn resume(&mut self, now: u64) -> Option<f64> {
        let saved = self.store.as_ref()?.read();
        let age_ms = ns_to_ms(now.saturating_sub(saved.sample_ns));
        if saved.valid != 1 || age_ms > self.config.position.resume_max_age_ms {
            return None;
        }
        if !validate::position_saved(&saved) {
            // A corrupted store: start as Proposition 1 does, and say why.
            eprintln!(
                "position: the saved virtual states are not valid ({saved:?}): a fresh start"
            );
            return None;
        }
        let v = VirtualState {
            q_m: Vector3::from(saved.q_m),
            w_m: Vector3::from(saved.w_m),
            held_pos_m: Vector3::from(saved.held_pos_m),
        };
        let (g, veh) = (self.config.position_gains(), self.config.vehicle());
        self.controller = Some(PositionController::resume(g, veh, v));
        self.last_tick = Some(saved.tick);
        Some(age_ms)
    }

    /// The law on camera sample `cam`, published: `dt` from the sample ticks (0 for the
    /// first, which starts the virtual states as Proposition 1 does).
    fn compute(&mut self, io: &mut Io, cam: &Camera) -> Result<(), IpcError> {
        if Some(cam.header.tick) != self.last_tick
            && self
                .params
                .apply(&mut self.config, io.events, cam.header.tick)?
            && let Some(ctl) = &mut self.controller
        {
            ctl.set_gains(self.config.position_gains());
        }
        let pos = Vector3::from(cam.pos_m);
        let law = OnCameraSamples {
            rates: self.rates,
            scenario: &self.scenario,
        };
        let gains = (self.config.position_gains(), self.config.vehicle());
        let sp = law.cycle(
            &mut self.controller,
            gains,
            self.last_tick,
            cam.header.tick,
            pos,
        );
        let v = *self
            .controller
            .as_ref()
            .expect("started by the cycle")
            .state();
        let h = messages::header(cam.header.tick, cam.header.sample_ns);
        io.overrun();
        let sent = self
            .out
            .send(messages::setpoint_msg(&sp, &v.q_m, &v.w_m, h))?;
        io.published(&sent, &[(0, cam.header.sample_ns)]);
        self.last_tick = Some(cam.header.tick);
        if let Some(store) = &mut self.store {
            store.write(PositionSaved {
                valid: 1,
                tick: cam.header.tick,
                sample_ns: cam.header.sample_ns,
                q_m: v.q_m.into(),
                w_m: v.w_m.into(),
                held_pos_m: v.held_pos_m.into(),
            })?;
        }
        Ok(())
    }
}

impl Process for PositionLoop {
    fn cycle(&mut self, io: &mut Io) -> Result<bool, CommandError> {
        self.params.serve()?;
        let tick = self.last_tick.unwrap_or(0);
        let fresh = io.poll(
            &mut self.camera,
            validate::camera,
            event::INPUT_CAMERA,
            tick,
        )?;
        let Freshness::Fresh(cam) = fresh else {
            return Ok(true); // no position measurement: publish nothing, wait
        };
        // The timer runs every release; an event, once per new sample on a position tick.
        let due = !self.event_trigger
            || (Some(cam.header.tick) != self.last_tick
                && cam.header.tick.is_multiple_of(self.div));
        if due {
            io.released_by(cam.header.publish_ns);
            self.compute(io, &cam)?;
        }
        Ok(true)
    }

    fn step(&mut self, io: &mut Io) -> Result<bool, CommandError> {
        self.params.serve()?;
        // Every camera sample that falls on a position tick.
        let listener = self.lockstep.as_ref().expect("lockstep listens");
        let (div, last) = (self.div, self.last_tick);
        let fresh = |c: &Camera| c.header.tick.is_multiple_of(div) && Some(c.header.tick) != last;
        let valid = |c: &Camera| Rules::Lockstep.camera(c);
        let how = self.wait;
        let Some(cam) = wait_for(&mut self.camera, listener, valid, fresh, &[&self.out], how)?
        else {
            return Ok(false);
        };
        io.step_started();
        io.released_by(cam.header.publish_ns);
        self.compute(io, &cam)?;
        Ok(true)
    }

    fn rejected(&self) -> Rejected {
        [Some(("camera", self.camera.rejected)), None]
    }
}

pub fn run(args: &ProcessArgs) -> Result<(), CommandError> {
    set_up_and_run(args).map_err(|e| e.in_process("position"))
}

fn set_up_and_run(args: &ProcessArgs) -> Result<(), CommandError> {
    let s = start("position", args)?;
    let cfg = s.config.clone();
    let rates = cfg.rates();
    let realtime = args.mode == Mode::Realtime;
    let mut events = Events::new(&s.ipc, event::SOURCE_POSITION)?
        .of_instance(s.instance)
        .quiet_after_the_flight(&s.ipc)?;
    let timeout = realtime.then(|| ms_to_ns(cfg.position.camera_timeout_ms));
    let period_ns = 1_000_000_000 / u64::from(rates.position_hz);
    let first_release_ns = s.t0_ns + cfg.position.phase_us * 1000;
    let spin_ns = cfg.realtime.spin_us * 1000;
    let schedule = Schedule::controller(
        args.mode,
        cfg.position.trigger,
        || Periodic::joining(period_ns, first_release_ns, spin_ns, now_ns()),
        || Ok(Box::new(s.ipc.listener::<CameraTopic>()?)),
        // A timeout still checks the camera's age (a dead plant).
        Duration::from_nanos(timeout.unwrap_or(period_ns)),
    )?;
    let wakeup = if realtime {
        Wakeup::Silent
    } else {
        Wakeup::Notify
    };
    let store = realtime
        .then(|| StateStore::open_or_create(&s.ipc, STATE_STORE, PositionSaved::default()))
        .transpose()?;
    let mut position = PositionLoop {
        config: cfg.clone(),
        params: LiveParams::open(&s.ipc, "position", &cfg, (realtime, s.replica))?,
        rates,
        scenario: cfg.scenario(),
        controller: None,
        last_tick: None,
        store,
        camera: Input::new(s.ipc.subscriber::<CameraTopic>()?, timeout),
        out: s
            .ipc
            .publisher::<SetpointTopic>(wakeup)?
            .of_instance(s.instance),
        event_trigger: realtime && cfg.position.trigger == Trigger::Event,
        div: rates.divisor(rates.position_hz),
        lockstep: (!realtime)
            .then(|| s.ipc.listener::<CameraTopic>())
            .transpose()?,
        // The camera sample comes after the plant has flown a position period, which needs
        // the attitude loop's commands too.
        wait: Wait::needing(&Handoff::of(&cfg, "position"), &["plant", "attitude"]),
    };
    let resumed = position.resume(now_ns());
    let (kind, value) = resumed.map_or((event::FRESH_START, 0.0), |age| {
        (event::RESUMED_FROM_SAVED, age)
    });
    let tick = position.last_tick.unwrap_or(0);
    events.emit(kind, event::SOURCE_POSITION, value, tick);
    Driver::new(
        &s,
        schedule,
        events,
        period_ns,
        &["camera"],
        &[],
        args.out.clone(),
    )
    .run(&mut position)
}
