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

/// Name of the state store of replica `replica` of the position loop (`[redundancy]`): the
/// loop's own, and its hot standby's.
pub fn state_store(replica: u64) -> &'static str {
    if replica == 0 {
        STATE_STORE
    } else {
        "position-b-state"
    }
}

/// Camera samples a replica holds between two cycles (and while it waits to join its peer).
const HELD_SAMPLES: usize = uav_msgs::CONTROL_CONSUMER_BUFFER;

/// A replica of a hot-standby position loop (`[redundancy] position = "hot-standby"`): the
/// samples it holds, the peer's store, and whether it is in step with the peer.
struct Replica {
    held: std::collections::VecDeque<Camera>,
    peer: StateStore<PositionSaved>,
    /// Integrating every camera sample as the peer does; until then nothing is published.
    in_step: bool,
}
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
    /// Which replica this is (0 without a hot standby).
    replica_number: u64,
    /// The `[testing]` nudge of the virtual state `q`, from the camera tick given on (once).
    nudge_from_tick: Option<u64>,
    /// Real time with a hot standby: every camera sample integrated once, in step with the peer.
    replica: Option<Replica>,
}

impl PositionLoop {
    /// Resumes from the saved virtual states if they are fresh enough.
    /// Returns their age in ms if it did.
    fn resume(&mut self, now: u64) -> Option<f64> {
        let own = self.store.as_ref()?.read();
        // A replica resumes from the newer of its own and its peer's saved states.
        let saved = match &self.replica {
            Some(r) => {
                let peer = r.peer.read();
                if peer.valid == 1 && (own.valid != 1 || peer.tick > own.tick) {
                    peer
                } else {
                    own
                }
            }
            None => own,
        };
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
        self.take_over(&saved);
        Some(age_ms)
    }

    /// Flies on from the virtual states `saved` (its own, or a peer replica's), at its tick.
    fn take_over(&mut self, saved: &PositionSaved) {
        let v = VirtualState {
            q_m: Vector3::from(saved.q_m),
            w_m: Vector3::from(saved.w_m),
            held_pos_m: Vector3::from(saved.held_pos_m),
        };
        let (g, veh) = (self.config.position_gains(), self.config.vehicle());
        self.controller = Some(PositionController::resume(g, veh, v));
        self.last_tick = Some(saved.tick);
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
        if self.params.take_late()
            && let Some(r) = &mut self.replica
        {
            // It computed past a change's tick without it: join the peer again.
            r.in_step = false;
        }
        self.nudge(cam.header.tick);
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
        let msg = uav_msgs::AttitudeSetpoint {
            replica: self.replica_number,
            ..messages::setpoint_msg(&sp, &v.q_m, &v.w_m, h)
        };
        let sent = self.out.send(msg)?;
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

impl PositionLoop {
    /// A hot-standby replica's cycle: every new camera sample on a position tick integrated
    /// once, in order, each published; until it is in step with its peer, it joins it
    /// ([`PositionLoop::join`]). Samples that did not fit in what it holds put it out of step.
    fn replica_cycle(&mut self, io: &mut Io) -> Result<bool, CommandError> {
        let tick = self.last_tick.unwrap_or(0);
        let r = self.replica.as_mut().expect("a replica");
        let subject = (event::INPUT_CAMERA, tick);
        let (fresh, dropped) =
            io.poll_each(&mut self.camera, validate::camera, subject, &mut r.held)?;
        if dropped > 0 {
            r.in_step = false;
        }
        if !matches!(fresh, Freshness::Fresh(_)) {
            return Ok(true); // no position measurement: publish nothing, wait
        }
        if !self.join(io)? {
            return Ok(true);
        }
        let mut held = std::mem::take(&mut self.replica.as_mut().expect("a replica").held);
        for cam in held.iter() {
            let (t, last) = (cam.header.tick, self.last_tick);
            if t.is_multiple_of(self.div) && last.is_none_or(|l| t > l) {
                io.released_by(cam.header.publish_ns);
                self.compute(io, cam)?;
                if !self.replica.as_ref().is_some_and(|r| r.in_step) {
                    break; // out of step (a change applied late): join the peer first
                }
            }
        }
        held.clear();
        self.replica.as_mut().expect("a replica").held = held;
        Ok(true)
    }

    /// Brings a replica in step, if it is not: from the live peer's saved state when every
    /// camera sample after it is held (else it waits for the peer, publishing nothing); with no
    /// live peer, as a single loop starts (resumed from the newer saved state if fresh enough,
    /// else from the first sample held). Returns whether it is in step.
    fn join(&mut self, io: &mut Io) -> Result<bool, CommandError> {
        let r = self.replica.as_mut().expect("a replica");
        if r.in_step {
            return Ok(true);
        }
        let Some(first) = r.held.front().map(|c| c.header.tick) else {
            return Ok(false);
        };
        let now = now_ns();
        let peer = r.peer.read();
        let live_ms = self.config.position.camera_timeout_ms;
        let peer_live = peer.valid == 1
            && ns_to_ms(now.saturating_sub(peer.sample_ns)) <= live_ms
            && validate::position_saved(&peer);
        let (scenario, div) = (&self.scenario, self.div);
        // A position tick after the peer's state and before the first sample held that the
        // plant sent: a sample this replica never got.
        let missed = |from: u64| {
            (from / div + 1..first.div_ceil(div))
                .map(|k| k * div)
                .any(|t| !scenario.camera_dropped(t))
        };
        if peer_live {
            if missed(peer.tick) {
                return Ok(false); // the peer has not integrated up to what this one holds
            }
            self.take_over(&peer);
            let source = self.source();
            io.events
                .emit(event::REPLICA_JOINED, source, peer.tick as f64, peer.tick);
        } else {
            // No live peer: as a single loop starts, from the newer saved state if fresh
            // enough, else from the first sample held.
            let resumed = self.resume(now);
            if resumed.is_none() {
                (self.controller, self.last_tick) = (None, None);
            }
            let (kind, value) = resumed.map_or((event::FRESH_START, 0.0), |age| {
                (event::RESUMED_FROM_SAVED, age)
            });
            let (source, tick) = (self.source(), self.last_tick.unwrap_or(first));
            io.events.emit(kind, source, value, tick);
        }
        self.replica.as_mut().expect("a replica").in_step = true;
        Ok(true)
    }

    /// The `[testing]` nudge: once, at the first sample of tick `>= disagree_at_s`.
    fn nudge(&mut self, tick: u64) {
        if self.nudge_from_tick.is_some_and(|t| tick >= t)
            && let Some(ctl) = &mut self.controller
        {
            self.nudge_from_tick = None;
            let mut v = *ctl.state();
            v.q_m.x += 1e-9;
            let (g, veh) = (self.config.position_gains(), self.config.vehicle());
            *ctl = PositionController::resume(g, veh, v);
        }
    }

    fn source(&self) -> u32 {
        [event::SOURCE_POSITION, event::SOURCE_POSITION_B][self.replica_number as usize]
    }
}

impl Process for PositionLoop {
    fn cycle(&mut self, io: &mut Io) -> Result<bool, CommandError> {
        self.params.serve()?;
        if self.replica.is_some() {
            return self.replica_cycle(io);
        }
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
        io.step_started(now_ns(), cam.header.publish_ns);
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
    let source = [event::SOURCE_POSITION, event::SOURCE_POSITION_B][s.replica as usize];
    let mut events = Events::new(&s.ipc, source)?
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
    let open_store = |replica| {
        StateStore::open_or_create(&s.ipc, state_store(replica), PositionSaved::default())
    };
    let store = realtime.then(|| open_store(s.replica)).transpose()?;
    let replica = if realtime && cfg.redundancy.hot_standby("position") {
        Some(Replica {
            held: std::collections::VecDeque::with_capacity(HELD_SAMPLES),
            peer: open_store(1 - s.replica)?,
            in_step: false,
        })
    } else {
        None
    };
    let mut position = PositionLoop {
        config: cfg.clone(),
        params: LiveParams::open(&s.ipc, "position", &cfg, (realtime, s.replica))?,
        rates,
        scenario: cfg.scenario(),
        controller: None,
        last_tick: None,
        store,
        camera: Input::new(s.ipc.subscriber::<CameraTopic>()?, timeout)
            .expecting(&s.run_id, s.producer_nodes("plant")),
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
        wait: Wait::needing(&Handoff::of(&cfg, s.name), &["plant", "attitude"]),
        replica_number: s.replica,
        nudge_from_tick: (cfg.testing.disagree_replica == s.name)
            .then(|| (cfg.testing.disagree_at_s * f64::from(rates.physics_hz)).round() as u64),
        replica,
    };
    if position.replica.is_none() {
        // A replica says how it started when it joins its peer or starts on its own.
        let resumed = position.resume(now_ns());
        let (kind, value) = resumed.map_or((event::FRESH_START, 0.0), |age| {
            (event::RESUMED_FROM_SAVED, age)
        });
        let tick = position.last_tick.unwrap_or(0);
        events.emit(kind, source, value, tick);
    }
    Driver::new(
        &s,
        schedule,
        events,
        period_ns,
        &["camera"],
        &[],
        args.out.clone(),
    )?
    .run(&mut position)
}
