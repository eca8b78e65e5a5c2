//! `uav-attitude`: the attitude law (35) on the latest IMU sample and the
//! latest setpoint, publishing thrust and torque. The law is stateless, so a
//! restarted attitude loop takes over at once.
//!
//! Faults (real time): a stale setpoint (position loop dead) is replaced by
//! the failsafe setpoint: level, the last yaw, hover thrust. A stale IMU
//! (plant dead) stops the publishing (the plant then falls back itself).

use nalgebra::Vector3;
use uav_config::Trigger;
use uav_math::attitude::AttitudeController;
use uav_math::position::AttitudeSetpoint as MathSetpoint;
use uav_math::so3::exp;
use uav_msgs::{Actuator, ActuatorTopic, AttitudeSetpoint, Imu, ImuTopic, SetpointTopic, event};
use uav_runtime::clock::now_ns;
use uav_runtime::ipc::{IpcError, Publisher, Wakeup};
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

/// The torque for one IMU sample and setpoint, published.
fn publish(
    ctl: &AttitudeController,
    imu: &Imu,
    sp: &MathSetpoint,
    behind: &uav_msgs::Header,
    out: &mut Publisher<ActuatorTopic>,
) -> Result<uav_msgs::Header, IpcError> {
    let torque = ctl.torque_nm(
        &sp.rd,
        &messages::imu_rotation(imu),
        &Vector3::from(imu.omega_rad_s),
    );
    out.send(Actuator {
        header: messages::header(imu.header.tick, imu.header.sample_ns),
        thrust_n: sp.thrust_n,
        torque_nm: torque.into(),
        setpoint_sample_ns: behind.sample_ns,
        setpoint_tick: behind.tick,
    })
}

/// Input indices of the attitude loop's timer.
const IMU: usize = 0;
const SETPOINT: usize = 1;

/// Records a published cycle: response, execution and the inputs' ages
/// (the setpoint's only when a real one was used).
fn record(
    timer: &mut LoopTimer,
    sent: &uav_msgs::Header,
    imu: &Imu,
    setpoint: Option<&uav_msgs::Header>,
) {
    timer.on_publish(sent.publish_ns);
    timer.record_input_age(IMU, sent.publish_ns.saturating_sub(imu.header.sample_ns));
    if let Some(sp) = setpoint {
        timer.record_input_age(SETPOINT, sent.publish_ns.saturating_sub(sp.sample_ns));
    }
}

/// Yaw of a desired attitude: heading of its first axis.
fn yaw_of(rd: &[f64; 9]) -> f64 {
    rd[3].atan2(rd[0])
}

/// Chooses the setpoint the law uses: the fresh one, or the failsafe one
/// (level, the last yaw, hover thrust) when it is stale or missing.
struct SetpointGuard {
    yaw_rad: f64,
    hover_n: f64,
    in_failsafe: bool,
}

impl SetpointGuard {
    fn level_hold(&self) -> MathSetpoint {
        MathSetpoint {
            rd: exp(&Vector3::new(0.0, 0.0, self.yaw_rad)),
            thrust_n: self.hover_n,
        }
    }

    /// The setpoint, the header of the sample behind it, and the failsafe
    /// event to report if it was just entered or left (kind, age in ms).
    fn choose(
        &mut self,
        f: Freshness<AttitudeSetpoint>,
    ) -> (MathSetpoint, uav_msgs::Header, Option<(u32, f64)>) {
        match f {
            Freshness::Fresh(sp) => {
                self.yaw_rad = yaw_of(&sp.rd);
                let left =
                    std::mem::take(&mut self.in_failsafe).then_some((event::FAILSAFE_LEFT, 0.0));
                (messages::setpoint(&sp), sp.header, left)
            }
            Freshness::Stale { last, age_ns } => {
                let entered =
                    (!self.in_failsafe).then_some((event::FAILSAFE_ENTERED, age_ns as f64 * 1e-6));
                self.in_failsafe = true;
                (self.level_hold(), last.header, entered)
            }
            Freshness::Missing => (self.level_hold(), uav_msgs::Header::default(), None),
        }
    }
}

pub fn run(args: &ProcessArgs) -> Result<(), CommandError> {
    let s = start("attitude", args)?;
    let err = ipc_err("attitude");
    let cfg = s.config.clone();
    let rates = cfg.rates();
    let realtime = args.mode == Mode::Realtime;
    let ctl = AttitudeController::new(cfg.attitude_gains(), &cfg.vehicle());
    let limits = Limits::for_vehicle(&cfg.vehicle());
    let timeout = |ms| realtime.then(|| ms_to_ns(ms));
    let mut imu = Input::new(
        s.ipc.subscriber::<ImuTopic>().map_err(&err)?,
        timeout(cfg.attitude.imu_timeout_ms),
    );
    let mut setpoint = Input::new(
        s.ipc.subscriber::<SetpointTopic>().map_err(&err)?,
        timeout(cfg.attitude.setpoint_timeout_ms),
    );
    let wakeup = if realtime {
        Wakeup::Silent
    } else {
        Wakeup::Notify
    };
    let mut out = s.ipc.publisher::<ActuatorTopic>(wakeup).map_err(&err)?;
    let mut events = Events::new(&s.ipc, event::SOURCE_ATTITUDE).map_err(&err)?;
    events
        .emit(event::STARTED, event::SOURCE_ATTITUDE, 0.0, 0)
        .map_err(&err)?;
    let mut stats = ProcessStats::new(&s);
    let period_ns = 1_000_000_000 / u64::from(rates.attitude_hz);
    let deadline = Some(cfg.deadline_ns("attitude"));
    let mut timer = LoopTimer::new("attitude", period_ns, deadline, &["imu", "setpoint"], &[]);
    let mut overrun = Overrun::new(&cfg, "attitude");
    let started_ns = now_ns();
    let (att_div, pos_div) = (
        rates.divisor(rates.attitude_hz),
        rates.divisor(rates.position_hz),
    );
    let event_driven = !realtime || cfg.attitude.trigger == Trigger::Event;
    let imu_listener = event_driven
        .then(|| s.ipc.listener::<ImuTopic>())
        .transpose()
        .map_err(&err)?;
    if !realtime {
        let imu_listener = imu_listener.expect("lockstep listens");
        let sp_listener = s.ipc.listener::<SetpointTopic>().map_err(&err)?;
        let mut last_tick: Option<u64> = None;
        while !stop_requested() {
            let fresh =
                |m: &Imu| m.header.tick.is_multiple_of(att_div) && Some(m.header.tick) != last_tick;
            let Some(m) =
                wait_for(imu.subscriber(), &imu_listener, fresh, &[&out]).map_err(&err)?
            else {
                break;
            };
            let tick = m.header.tick;
            stats.cycle(now_ns());
            timer.on_release(m.header.publish_ns, now_ns(), 0);
            last_tick = Some(tick);
            if tick.is_multiple_of(pos_div) {
                // The setpoint computed from this tick's camera sample.
                let answer = wait_for(
                    setpoint.subscriber(),
                    &sp_listener,
                    |sp| sp.header.tick == tick,
                    &[&out],
                );
                match answer.map_err(&err)? {
                    Some(sp) => setpoint.set(sp),
                    None => break,
                }
            }
            if let Some(sp) = setpoint.last() {
                overrun.maybe();
                let sent = publish(&ctl, &m, &messages::setpoint(sp), &sp.header, &mut out)
                    .map_err(&err)?;
                record(&mut timer, &sent, &m, Some(&sp.header));
                stats.published += 1;
            }
        }
        write_timing(args.out.as_deref(), "attitude", &timer, started_ns)?;
        return stats.finish(args.out.as_deref());
    }
    let first = s.t0_ns + cfg.attitude.phase_us * 1000;
    let mut periodic = Periodic::joining(period_ns, first, cfg.realtime.spin_us * 1000, now_ns());
    let mut guard = SetpointGuard {
        yaw_rad: cfg.position.yaw_rad,
        hover_n: cfg.vehicle().hover_thrust_n(),
        in_failsafe: false,
    };
    let mut last_imu_tick: Option<u64> = None;
    while !stop_requested() {
        match &imu_listener {
            None => {
                let release = periodic.wait();
                stats.cycle(release.start_ns);
                stats.skipped_releases += release.skipped;
                timer.on_release(release.release_ns, release.start_ns, release.skipped);
            }
            Some(l) => {
                // A timeout still checks the ages (a dead plant).
                if l.wait(std::time::Duration::from_nanos(5 * period_ns))
                    .map_err(&err)?
                {
                    stats.cycle(now_ns());
                }
            }
        }
        let tick = last_imu_tick.unwrap_or(0);
        let rejected = imu.poll(validate::imu).map_err(&err)?;
        events
            .rejected(rejected, event::INPUT_IMU, tick)
            .map_err(&err)?;
        let rejected = setpoint
            .poll(|sp| validate::setpoint(sp, &limits))
            .map_err(&err)?;
        events
            .rejected(rejected, event::INPUT_SETPOINT, tick)
            .map_err(&err)?;
        let now = now_ns();
        let (imu_fresh, change) = imu.check(now);
        events
            .transition(change, event::INPUT_IMU, tick)
            .map_err(&err)?;
        let (sp_fresh, change) = setpoint.check(now);
        events
            .transition(change, event::INPUT_SETPOINT, tick)
            .map_err(&err)?;
        let Freshness::Fresh(m) = imu_fresh else {
            continue; // no attitude measurement: publish nothing, wait
        };
        if imu_listener.is_some() && last_imu_tick == Some(m.header.tick) {
            continue; // woken without a new sample
        }
        last_imu_tick = Some(m.header.tick);
        if imu_listener.is_some() {
            // Event trigger: released by the IMU sample's publication.
            timer.on_release(m.header.publish_ns, now_ns(), 0);
        }
        let (sp, behind, change) = guard.choose(sp_fresh);
        if let Some((kind, age_ms)) = change {
            events
                .emit(kind, event::INPUT_SETPOINT, age_ms, m.header.tick)
                .map_err(&err)?;
        }
        overrun.maybe();
        let sent = publish(&ctl, &m, &sp, &behind, &mut out).map_err(&err)?;
        let used = matches!(sp_fresh, Freshness::Fresh(_)).then_some(&behind);
        record(&mut timer, &sent, &m, used);
        stats.published += 1;
    }
    stats.rejected.insert("imu".into(), imu.rejected);
    stats.rejected.insert("setpoint".into(), setpoint.rejected);
    write_timing(args.out.as_deref(), "attitude", &timer, started_ns)?;
    stats.finish(args.out.as_deref())
}
