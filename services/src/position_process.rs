//! `uav-position`: the position law (15)-(16) on the latest camera sample,
//! publishing the attitude setpoint `(R^d, T)` and its virtual states.

use nalgebra::Vector3;
use uav_math::position::PositionController;
use uav_math::sim::Rates;
use uav_msgs::{Camera, CameraTopic, SetpointTopic};
use uav_runtime::config::{Config, Trigger};
use uav_runtime::ipc::{IpcError, Publisher, Wakeup};
use uav_runtime::periodic::Periodic;
use uav_runtime::shutdown::stop_requested;

use crate::exit::CommandError;
use crate::process::{Mode, ProcessArgs, ProcessStats, ipc_err, start};
use crate::wait::wait_for;
use crate::wire;

/// The controller and what it last consumed.
struct PositionLoop {
    config: Config,
    rates: Rates,
    controller: Option<PositionController>,
    last_tick: Option<u64>,
}

impl PositionLoop {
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
        let v = ctl.state();
        let h = wire::header(cam.header.tick, cam.header.sample_ns);
        out.send(wire::setpoint_msg(&sp, &v.q_m, &v.w_m, h))?;
        self.last_tick = Some(cam.header.tick);
        Ok(())
    }
}

pub fn run(args: &ProcessArgs) -> Result<(), CommandError> {
    let s = start("position", args)?;
    let err = ipc_err("position");
    let cfg = s.config;
    let rates = cfg.rates();
    let mut cam_sub = s.ipc.subscriber::<CameraTopic>().map_err(&err)?;
    let event_driven = args.mode == Mode::Lockstep || cfg.position.trigger == Trigger::Event;
    let cam_listener = if event_driven {
        Some(s.ipc.listener::<CameraTopic>().map_err(&err)?)
    } else {
        None
    };
    let wakeup = if args.mode == Mode::Lockstep {
        Wakeup::Notify
    } else {
        Wakeup::Silent
    };
    let mut out = s.ipc.publisher::<SetpointTopic>(wakeup).map_err(&err)?;
    let mut lp = PositionLoop {
        config: cfg,
        rates,
        controller: None,
        last_tick: None,
    };
    let mut stats = ProcessStats::new(&s);
    let div = rates.divisor(rates.position_hz);
    match cam_listener {
        Some(listener) => {
            // Every new camera sample that falls on a position tick.
            while !stop_requested() {
                let last = lp.last_tick;
                let fresh =
                    |c: &Camera| c.header.tick.is_multiple_of(div) && Some(c.header.tick) != last;
                let Some(cam) = wait_for(&mut cam_sub, &listener, fresh, &[&out]).map_err(&err)?
                else {
                    break;
                };
                stats.cycle(uav_runtime::clock::now_ns());
                lp.cycle(&cam, &mut out).map_err(&err)?;
                stats.published += 1;
            }
        }
        None => {
            let period_ns = 1_000_000_000 / u64::from(rates.position_hz);
            let first = s.t0_ns + cfg.position.phase_us * 1000;
            let mut periodic = Periodic::new(period_ns, first, cfg.realtime.spin_us * 1000);
            let mut latest: Option<Camera> = None;
            while !stop_requested() {
                let release = periodic.wait();
                stats.cycle(release.start_ns);
                stats.skipped_releases += release.skipped;
                if let Some(c) = cam_sub.latest().map_err(&err)? {
                    latest = Some(c);
                }
                if let Some(cam) = latest {
                    lp.cycle(&cam, &mut out).map_err(&err)?;
                    stats.published += 1;
                }
            }
        }
    }
    stats.finish(args.out.as_deref())
}
