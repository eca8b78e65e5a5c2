//! `uav-position`: the position law (15)-(16) on the latest camera sample,
//! publishing the attitude setpoint `(R^d, T)` and its virtual states.
//!
//! Faults (real time): a stale camera stops the publishing (the attitude
//! loop then holds the vehicle level). The virtual states are saved every
//! cycle; a restarted position loop resumes from them if they are fresh
//! (bumpless), otherwise it starts as Proposition 1 does.

use nalgebra::Vector3;
use uav_config::{Config, Trigger};
use uav_math::position::{PositionController, VirtualState};
use uav_math::sim::Rates;
use uav_msgs::{Camera, CameraTopic, PositionSaved, SetpointTopic, event};
use uav_runtime::clock::now_ns;
use uav_runtime::ipc::{IpcError, Publisher, StateStore, Wakeup};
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
use crate::loops::validate;

/// Name of the position loop's state store.
pub const STATE_STORE: &str = "position-state";

/// The controller, what it last consumed, and where it saves its state.
struct PositionLoop {
    config: Config,
    rates: Rates,
    controller: Option<PositionController>,
    last_tick: Option<u64>,
    store: Option<StateStore<PositionSaved>>,
    timer: LoopTimer,
    overrun: Overrun,
}

impl PositionLoop {
    /// Resumes from the saved virtual states if they are fresh enough.
    /// Returns their age in ms if it did.
    fn resume(&mut self, now: u64) -> Option<f64> {
        let saved = self.store.as_ref()?.read();
        let age_ms = now.saturating_sub(saved.sample_ns) as f64 * 1e-6;
        if saved.valid != 1 || age_ms > self.config.position.resume_max_age_ms {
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

    /// One cycle on camera sample `cam`: `dt` from the sample ticks (0 for
    /// the first, which starts the virtual states as Proposition 1 does).
    fn cycle(&mut self, cam: &Camera, out: &mut Publisher<SetpointTopic>) -> Result<(), IpcError> {
        let pos = Vector3::from(cam.pos_m);
        let dt = self.last_tick.map_or(0.0, |last| {
            self.rates.ticks_to_s(cam.header.tick.saturating_sub(last))
        });
        let (gains, vehicle) = (self.config.position_gains(), self.config.vehicle());
        let ctl = self
            .controller
            .get_or_insert_with(|| PositionController::new(gains, vehicle, pos));
        let sp = ctl.update(pos, dt);
        let v = *ctl.state();
        let h = messages::header(cam.header.tick, cam.header.sample_ns);
        self.overrun.maybe();
        let sent = out.send(messages::setpoint_msg(&sp, &v.q_m, &v.w_m, h))?;
        self.timer.on_publish(sent.publish_ns);
        self.timer
            .record_input_age(0, sent.publish_ns.saturating_sub(cam.header.sample_ns));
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

pub fn run(args: &ProcessArgs) -> Result<(), CommandError> {
    let s = start("position", args)?;
    let err = ipc_err("position");
    let cfg = s.config.clone();
    let rates = cfg.rates();
    let realtime = args.mode == Mode::Realtime;
    let mut events = Events::new(&s.ipc, event::SOURCE_POSITION).map_err(&err)?;
    let timeout = realtime.then(|| ms_to_ns(cfg.position.camera_timeout_ms));
    let mut camera = Input::new(s.ipc.subscriber::<CameraTopic>().map_err(&err)?, timeout);
    let event_driven = !realtime || cfg.position.trigger == Trigger::Event;
    let listener = event_driven
        .then(|| s.ipc.listener::<CameraTopic>())
        .transpose()
        .map_err(&err)?;
    let wakeup = if realtime {
        Wakeup::Silent
    } else {
        Wakeup::Notify
    };
    let mut out = s.ipc.publisher::<SetpointTopic>(wakeup).map_err(&err)?;
    let store = realtime
        .then(|| StateStore::open_or_create(&s.ipc, STATE_STORE, PositionSaved::default()))
        .transpose()
        .map_err(&err)?;
    let period_ns = 1_000_000_000 / u64::from(rates.position_hz);
    let deadline = Some(cfg.deadline_ns("position"));
    let mut lp = PositionLoop {
        config: cfg.clone(),
        rates,
        controller: None,
        last_tick: None,
        store,
        timer: LoopTimer::new("position", period_ns, deadline, &["camera"], &[]),
        overrun: Overrun::new(&cfg, "position"),
    };
    let started_ns = now_ns();
    let mut stats = ProcessStats::new(&s);
    let resumed = lp.resume(now_ns());
    let (kind, value) = resumed.map_or((event::FRESH_START, 0.0), |age| {
        (event::RESUMED_FROM_SAVED, age)
    });
    events
        .emit(
            kind,
            event::SOURCE_POSITION,
            value,
            lp.last_tick.unwrap_or(0),
        )
        .map_err(&err)?;
    let div = rates.divisor(rates.position_hz);
    if !realtime {
        // Lockstep: every camera sample that falls on a position tick.
        let listener = listener.expect("lockstep listens");
        while !stop_requested() {
            let last = lp.last_tick;
            let fresh =
                |c: &Camera| c.header.tick.is_multiple_of(div) && Some(c.header.tick) != last;
            let Some(cam) =
                wait_for(camera.subscriber(), &listener, fresh, &[&out]).map_err(&err)?
            else {
                break;
            };
            stats.cycle(now_ns());
            lp.timer.on_release(cam.header.publish_ns, now_ns(), 0);
            lp.cycle(&cam, &mut out).map_err(&err)?;
            stats.published += 1;
        }
        write_timing(args.out.as_deref(), "position", &lp.timer, started_ns)?;
        return stats.finish(args.out.as_deref());
    }
    let first = s.t0_ns + cfg.position.phase_us * 1000;
    let mut periodic = Periodic::joining(period_ns, first, cfg.realtime.spin_us * 1000, now_ns());
    let wait_ns = timeout.unwrap_or(period_ns);
    while !stop_requested() {
        // Released by the timer, or woken by the camera's event.
        match &listener {
            None => {
                let release = periodic.wait();
                stats.cycle(release.start_ns);
                stats.skipped_releases += release.skipped;
                lp.timer
                    .on_release(release.release_ns, release.start_ns, release.skipped);
            }
            Some(l) => {
                // A timeout still checks the camera's age (a dead plant).
                if l.wait(std::time::Duration::from_nanos(wait_ns))
                    .map_err(&err)?
                {
                    stats.cycle(now_ns());
                }
            }
        }
        let rejected = camera.poll(validate::camera).map_err(&err)?;
        let tick = lp.last_tick.unwrap_or(0);
        events
            .rejected(rejected, event::INPUT_CAMERA, tick)
            .map_err(&err)?;
        let (fresh, change) = camera.check(now_ns());
        events
            .transition(change, event::INPUT_CAMERA, tick)
            .map_err(&err)?;
        if let Freshness::Fresh(cam) = fresh {
            // The timer runs every release; an event, once per new sample on a position tick.
            let due = listener.is_none()
                || (Some(cam.header.tick) != lp.last_tick && cam.header.tick.is_multiple_of(div));
            if due {
                if listener.is_some() {
                    // Event trigger: released by the camera sample's publication.
                    lp.timer.on_release(cam.header.publish_ns, now_ns(), 0);
                }
                lp.cycle(&cam, &mut out).map_err(&err)?;
                stats.published += 1;
            }
        }
    }
    stats.rejected.insert("camera".into(), camera.rejected);
    write_timing(args.out.as_deref(), "position", &lp.timer, started_ns)?;
    stats.finish(args.out.as_deref())
}
