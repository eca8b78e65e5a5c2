//! `uav-attitude`: the attitude law (35) on the latest IMU sample and the
//! latest setpoint, publishing thrust and torque. Stateless.

use nalgebra::Vector3;
use uav_math::attitude::AttitudeController;
use uav_msgs::{Actuator, ActuatorTopic, AttitudeSetpoint, Imu, ImuTopic, SetpointTopic};
use uav_runtime::config::Trigger;
use uav_runtime::ipc::{IpcError, Publisher, Wakeup};
use uav_runtime::periodic::Periodic;
use uav_runtime::shutdown::stop_requested;

use crate::exit::CommandError;
use crate::process::{Mode, ProcessArgs, ProcessStats, ipc_err, start};
use crate::wait::wait_for;
use crate::wire;

/// The torque for one IMU sample and setpoint, published.
fn cycle(
    ctl: &AttitudeController,
    imu: &Imu,
    sp: &AttitudeSetpoint,
    out: &mut Publisher<ActuatorTopic>,
) -> Result<(), IpcError> {
    let setpoint = wire::setpoint(sp);
    let torque = ctl.torque_nm(
        &setpoint.rd,
        &wire::imu_rotation(imu),
        &Vector3::from(imu.omega_rad_s),
    );
    out.send(Actuator {
        header: wire::header(imu.header.tick, imu.header.sample_ns),
        thrust_n: setpoint.thrust_n,
        torque_nm: torque.into(),
        setpoint_sample_ns: sp.header.sample_ns,
        setpoint_tick: sp.header.tick,
    })?;
    Ok(())
}

pub fn run(args: &ProcessArgs) -> Result<(), CommandError> {
    let s = start("attitude", args)?;
    let err = ipc_err("attitude");
    let cfg = s.config;
    let rates = cfg.rates();
    let ctl = AttitudeController::new(cfg.attitude_gains(), &cfg.vehicle());
    let mut imu_sub = s.ipc.subscriber::<ImuTopic>().map_err(&err)?;
    let mut sp_sub = s.ipc.subscriber::<SetpointTopic>().map_err(&err)?;
    let lockstep = args.mode == Mode::Lockstep;
    let wakeup = if lockstep {
        Wakeup::Notify
    } else {
        Wakeup::Silent
    };
    let mut out = s.ipc.publisher::<ActuatorTopic>(wakeup).map_err(&err)?;
    let mut stats = ProcessStats::new(&s);
    let mut setpoint: Option<AttitudeSetpoint> = None;
    let (att_div, pos_div) = (
        rates.divisor(rates.attitude_hz),
        rates.divisor(rates.position_hz),
    );
    if lockstep || cfg.attitude.trigger == Trigger::Event {
        let imu_listener = s.ipc.listener::<ImuTopic>().map_err(&err)?;
        let sp_listener = s.ipc.listener::<SetpointTopic>().map_err(&err)?;
        let mut last_tick: Option<u64> = None;
        while !stop_requested() {
            let fresh =
                |m: &Imu| m.header.tick.is_multiple_of(att_div) && Some(m.header.tick) != last_tick;
            let Some(imu) = wait_for(&mut imu_sub, &imu_listener, fresh, &[&out]).map_err(&err)?
            else {
                break;
            };
            let tick = imu.header.tick;
            stats.cycle(uav_runtime::clock::now_ns());
            last_tick = Some(tick);
            if lockstep && tick.is_multiple_of(pos_div) {
                // The setpoint computed from this tick's camera sample.
                match wait_for(
                    &mut sp_sub,
                    &sp_listener,
                    |sp| sp.header.tick == tick,
                    &[&out],
                )
                .map_err(&err)?
                {
                    Some(sp) => setpoint = Some(sp),
                    None => break,
                }
            } else if let Some(sp) = sp_sub.latest().map_err(&err)? {
                setpoint = Some(sp);
            }
            if let Some(sp) = &setpoint {
                cycle(&ctl, &imu, sp, &mut out).map_err(&err)?;
                stats.published += 1;
            }
        }
    } else {
        let period_ns = 1_000_000_000 / u64::from(rates.attitude_hz);
        let first = s.t0_ns + cfg.attitude.phase_us * 1000;
        let mut periodic = Periodic::new(period_ns, first, cfg.realtime.spin_us * 1000);
        let mut imu: Option<Imu> = None;
        while !stop_requested() {
            let release = periodic.wait();
            stats.cycle(release.start_ns);
            stats.skipped_releases += release.skipped;
            if let Some(m) = imu_sub.latest().map_err(&err)? {
                imu = Some(m);
            }
            if let Some(sp) = sp_sub.latest().map_err(&err)? {
                setpoint = Some(sp);
            }
            if let (Some(m), Some(sp)) = (&imu, &setpoint) {
                cycle(&ctl, m, sp, &mut out).map_err(&err)?;
                stats.published += 1;
            }
        }
    }
    stats.finish(args.out.as_deref())
}
