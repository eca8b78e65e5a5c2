//! `uav-attitude`: the attitude law (35) on the latest IMU sample and the
//! latest setpoint, publishing thrust and torque. The law is stateless, so a
//! restarted attitude loop takes over at once.
//!
//! Faults (real time): a stale setpoint (position loop dead) starts the staged
//! failsafe (`setpoint_guard`): level hold, after `land_after_ms` an open-loop
//! descent, motors off on the touchdown, which the plant's `landed` event
//! (the events topic) tells. A stale IMU (plant dead) stops the publishing
//! (the plant then falls back itself).

use std::time::Duration;

use nalgebra::Vector3;
use uav_config::Trigger;
use uav_math::attitude::AttitudeController;
use uav_math::position::AttitudeSetpoint as MathSetpoint;
use uav_msgs::{Actuator, ActuatorTopic, Imu, ImuTopic, SetpointTopic, event};
use uav_runtime::clock::now_ns;
use uav_runtime::ipc::{IpcError, Listener, Publisher, Wakeup};
use uav_runtime::periodic::Periodic;

use crate::error::CommandError;
use crate::events::Events;
use crate::loops::arbiter::Arbiter;
use crate::loops::driver::{Driver, Io, Process, Schedule};
use crate::loops::freshness::{Freshness, Input};
use crate::loops::live_params::LiveParams;
use crate::loops::lockstep_wait::{Handoff, Wait, wait_for, wait_for_each};
use crate::loops::messages;
use crate::loops::process::{Mode, ProcessArgs, ms_to_ns, start};
use crate::loops::setpoint_guard::{DescentLaw, SetpointGuard};
use crate::loops::timing_files::Arbitrated as ArbitrationFigures;
use crate::loops::timing_files::Rejected;
use crate::loops::validate::{self, Limits, Rules};

/// The position-loop setpoint a command is computed from: its header and the replica that sent
/// it.
type Behind<'a> = Option<(&'a uav_msgs::Header, u64)>;

/// Who publishes: this replica's number, and the `[testing]` nudge of its torque (N m) from
/// the IMU tick given on.
#[derive(Debug, Clone, Copy)]
struct Me {
    replica: u64,
    nudge_from_tick: Option<u64>,
}

/// The torque for one IMU sample and setpoint, published; `behind` is the position-loop setpoint
/// used, `None` for the failsafe setpoint (the command says so). `motors_off`: zero torque,
/// whatever the law says (the setpoint's thrust is 0 then).
fn publish(
    (ctl, me): (&AttitudeController, Me),
    imu: &Imu,
    sp: &MathSetpoint,
    behind: Behind,
    motors_off: bool,
    out: &mut Publisher<ActuatorTopic>,
) -> Result<uav_msgs::Header, IpcError> {
    let (from, setpoint_replica) =
        behind.map_or((uav_msgs::Header::default(), 0), |(h, r)| (*h, r));
    let mut torque = if motors_off {
        Vector3::zeros()
    } else {
        ctl.torque_nm(
            &sp.rd,
            &messages::imu_rotation(imu),
            &Vector3::from(imu.omega_rad_s),
        )
    };
    if me.nudge_from_tick.is_some_and(|t| imu.header.tick >= t) {
        torque.x += 1e-9;
    }
    out.send(Actuator {
        header: messages::header(imu.header.tick, imu.header.sample_ns),
        thrust_n: sp.thrust_n,
        torque_nm: torque.into(),
        setpoint_sample_ns: from.sample_ns,
        setpoint_tick: from.tick,
        setpoint_failsafe: u64::from(behind.is_none()),
        setpoint_seq: from.seq,
        setpoint_instance: from.instance,
        setpoint_replica,
        replica: me.replica,
    })
}

/// Event codes of the position loop's two replicas, and their names.
const POSITION_SOURCES: [u32; 2] = [event::SOURCE_POSITION, event::SOURCE_POSITION_B];
const POSITION_NAMES: [&str; 2] = ["position", "position-b"];

/// Input indices of the attitude loop's timer.
const IMU: usize = 0;
const SETPOINT: usize = 1;

/// The attitude loop's inputs, law, failsafe and output.
struct AttitudeLoop {
    /// The configuration flown, with the live changes applied so far.
    config: uav_config::Config,
    params: LiveParams,
    ctl: AttitudeController,
    limits: Limits,
    imu: Input<ImuTopic>,
    setpoint: Input<SetpointTopic>,
    out: Publisher<ActuatorTopic>,
    guard: SetpointGuard,
    /// Real time: the failsafe learns the plant's `landed` (its touchdown) from the events.
    realtime: bool,
    /// Woken by the IMU's event: compute once per new sample.
    event_trigger: bool,
    last_imu_tick: Option<u64>,
    lockstep: Option<Lockstep>,
    me: Me,
    /// The position loop runs a hot standby: its setpoints are arbitrated.
    arbiter: Option<Arbiter<uav_msgs::AttitudeSetpoint>>,
}

/// Lockstep: the wake-ups and the ticks to answer.
struct Lockstep {
    imu: Listener<ImuTopic>,
    setpoint: Listener<SetpointTopic>,
    attitude_div: u64,
    position_div: u64,
    /// Which camera samples the plant loses (no setpoint comes from those ticks).
    scenario: uav_math::world::Scenario,
    /// How the waits for the IMU (the plant answers) and the setpoint (the position loop) wait.
    wait_imu: Wait,
    wait_setpoint: Wait,
}

impl AttitudeLoop {
    /// Publishes the torque for `imu` and setpoint `sp` (computed from the sample `behind`;
    /// `None`: the failsafe setpoint, whose stale sample is neither sent nor timed), and times
    /// it.
    fn answer(
        &mut self,
        io: &mut Io,
        imu: &Imu,
        sp: &MathSetpoint,
        behind: Behind,
        motors_off: bool,
    ) -> Result<(), CommandError> {
        io.overrun();
        let who = (&self.ctl, self.me);
        let sent = publish(who, imu, sp, behind, motors_off, &mut self.out)?;
        match behind {
            Some((b, _)) => io.published(
                &sent,
                &[(IMU, imu.header.sample_ns), (SETPOINT, b.sample_ns)],
            ),
            None => io.published(&sent, &[(IMU, imu.header.sample_ns)]),
        }
        Ok(())
    }

    /// At the new IMU sample of `tick`: applies the live changes waiting, rebuilding the law.
    fn apply_params(&mut self, io: &mut Io, tick: u64) -> Result<(), IpcError> {
        if self.params.apply(&mut self.config, io.events, tick)? {
            self.ctl =
                AttitudeController::new(self.config.attitude_gains(), &self.config.vehicle());
        }
        Ok(())
    }

    /// Real time: tells the failsafe about the plant's touchdown reported since the last cycle.
    fn read_touchdown(&mut self, events: &mut Events) {
        if self.realtime
            && let Some((tick, speed)) = events.take_touchdown()
        {
            self.guard.landed(tick, speed);
        }
    }
}

impl Process for AttitudeLoop {
    fn cycle(&mut self, io: &mut Io) -> Result<bool, CommandError> {
        self.params.serve()?;
        let tick = self.last_imu_tick.unwrap_or(0);
        let imu = io.poll(&mut self.imu, validate::imu, event::INPUT_IMU, tick)?;
        let limits = self.limits;
        let valid = |sp: &uav_msgs::AttitudeSetpoint| validate::setpoint(sp, &limits);
        let setpoint = match &mut self.arbiter {
            Some(arbiter) => io.poll_arbitrated(
                &mut self.setpoint,
                (valid, arbiter),
                (event::INPUT_SETPOINT, POSITION_SOURCES),
                tick,
            )?,
            None => io.poll(&mut self.setpoint, valid, event::INPUT_SETPOINT, tick)?,
        };
        let Freshness::Fresh(m) = imu else {
            return Ok(true); // no attitude measurement: publish nothing, wait
        };
        let new_sample = self.last_imu_tick != Some(m.header.tick);
        if self.event_trigger && !new_sample {
            return Ok(true); // woken without a new sample
        }
        self.last_imu_tick = Some(m.header.tick);
        io.released_by(m.header.publish_ns);
        if new_sample {
            self.apply_params(io, m.header.tick)?;
        }
        self.read_touchdown(io.events);
        let c = self.guard.choose(setpoint, m.header.tick);
        if let Some((kind, value)) = c.change {
            io.events
                .emit(kind, event::INPUT_SETPOINT, value, m.header.tick);
        }
        let from = match setpoint {
            Freshness::Fresh(sp) if !c.motors_off => Some(sp.replica),
            _ => None,
        };
        let used = from.map(|r| (&c.behind, r));
        self.answer(io, &m, &c.setpoint, used, c.motors_off)?;
        Ok(true)
    }

    fn step(&mut self, io: &mut Io) -> Result<bool, CommandError> {
        self.params.serve()?;
        let ls = self.lockstep.as_ref().expect("lockstep listens");
        let (div, last) = (ls.attitude_div, self.last_imu_tick);
        let fresh = |m: &Imu| m.header.tick.is_multiple_of(div) && Some(m.header.tick) != last;
        let valid = |m: &Imu| Rules::Lockstep.imu(m);
        let how = ls.wait_imu;
        let Some(m) = wait_for(&mut self.imu, &ls.imu, valid, fresh, &[&self.out], how)? else {
            return Ok(false);
        };
        let tick = m.header.tick;
        io.step_started(now_ns(), m.header.publish_ns);
        self.last_imu_tick = Some(tick);
        if tick.is_multiple_of(ls.position_div) && !ls.scenario.camera_dropped(tick) {
            // The setpoint computed from this tick's camera sample (by both replicas of a
            // hot-standby position loop: the primary's is used, the other's compared).
            let rules = (
                |sp: &uav_msgs::AttitudeSetpoint| Rules::Lockstep.setpoint(sp),
                |sp: &uav_msgs::AttitudeSetpoint| sp.header.tick == tick,
            );
            let answer = match &mut self.arbiter {
                None => wait_for(
                    &mut self.setpoint,
                    &ls.setpoint,
                    rules.0,
                    rules.1,
                    &[&self.out],
                    ls.wait_setpoint,
                )?,
                Some(arbiter) => {
                    let answers = wait_for_each(
                        &mut self.setpoint,
                        &ls.setpoint,
                        rules,
                        2,
                        &[&self.out],
                        ls.wait_setpoint,
                    )?;
                    answers.and_then(|a| io.arbitrate(arbiter, a, (POSITION_SOURCES, tick)))
                }
            };
            match answer {
                Some(sp) => self.setpoint.set(sp),
                None => return Ok(false),
            }
        }
        self.apply_params(io, tick)?;
        match self.setpoint.last().copied() {
            Some(sp) => {
                let behind = Some((&sp.header, sp.replica));
                self.answer(io, &m, &messages::setpoint(&sp), behind, false)?
            }
            None => {
                // No setpoint yet (the first camera sample was lost): the failsafe's level
                // hold, as `sim` flies it.
                let c = self.guard.choose(Freshness::Missing, tick);
                self.answer(io, &m, &c.setpoint, None, false)?;
            }
        }
        Ok(true)
    }

    fn rejected(&self) -> Rejected {
        [
            Some(("imu", self.imu.rejected)),
            Some(("setpoint", self.setpoint.rejected)),
        ]
    }

    fn arbitration(&self) -> Option<ArbitrationFigures> {
        let a = self.arbiter.as_ref()?;
        Some(("setpoint", POSITION_NAMES, *a.record()))
    }
}

pub fn run(args: &ProcessArgs) -> Result<(), CommandError> {
    set_up_and_run(args).map_err(|e| e.in_process("attitude"))
}

fn set_up_and_run(args: &ProcessArgs) -> Result<(), CommandError> {
    let s = start("attitude", args)?;
    let cfg = &s.config;
    let rates = cfg.rates();
    let realtime = args.mode == Mode::Realtime;
    let timeout = |ms| realtime.then(|| ms_to_ns(ms));
    let source = [event::SOURCE_ATTITUDE, event::SOURCE_ATTITUDE_B][s.replica as usize];
    let mut events = Events::new(&s.ipc, source)?
        .of_instance(s.instance)
        .quiet_after_the_flight(&s.ipc)?;
    events.emit(event::STARTED, source, 0.0, 0);
    let wakeup = if realtime {
        Wakeup::Silent
    } else {
        Wakeup::Notify
    };
    let period_ns = 1_000_000_000 / u64::from(rates.attitude_hz);
    let first_release_ns = s.t0_ns + cfg.attitude.phase_us * 1000;
    let spin_ns = cfg.realtime.spin_us * 1000;
    let schedule = Schedule::controller(
        args.mode,
        cfg.attitude.trigger,
        || Periodic::joining(period_ns, first_release_ns, spin_ns, now_ns()),
        || Ok(Box::new(s.ipc.listener::<ImuTopic>()?)),
        // A timeout still checks the ages (a dead plant).
        Duration::from_nanos(5 * period_ns),
    )?;
    let lockstep = if realtime {
        None
    } else {
        Some(Lockstep {
            imu: s.ipc.listener::<ImuTopic>()?,
            setpoint: s.ipc.listener::<SetpointTopic>()?,
            attitude_div: rates.divisor(rates.attitude_hz),
            position_div: rates.divisor(rates.position_hz),
            scenario: cfg.scenario(),
            wait_imu: Wait::needing(&Handoff::of(cfg, s.name), &["plant"]),
            wait_setpoint: Wait::needing(&Handoff::of(cfg, s.name), &["position"]),
        })
    };
    let mut attitude = AttitudeLoop {
        config: cfg.clone(),
        params: LiveParams::open(&s.ipc, "attitude", cfg, (realtime, s.replica))?,
        ctl: AttitudeController::new(cfg.attitude_gains(), &cfg.vehicle()),
        limits: Limits::for_vehicle(&cfg.vehicle()),
        imu: Input::new(
            s.ipc.subscriber::<ImuTopic>()?,
            timeout(cfg.attitude.imu_timeout_ms),
        )
        .expecting(&s.run_id, s.producer_nodes("plant")),
        setpoint: Input::new(
            s.ipc.subscriber::<SetpointTopic>()?,
            timeout(cfg.attitude.setpoint_timeout_ms),
        )
        .expecting(&s.run_id, s.producer_nodes("position")),
        out: s
            .ipc
            .publisher::<ActuatorTopic>(wakeup)?
            .of_instance(s.instance),
        guard: SetpointGuard::new(
            cfg.position.yaw_rad,
            DescentLaw {
                hover_n: cfg.vehicle().hover_thrust_n(),
                gravity_m_s2: cfg.vehicle.gravity_m_s2,
                thrust_fraction: cfg.attitude.descent_thrust_fraction,
                speed_m_s: cfg.attitude.descent_speed_m_s,
            },
            cfg.attitude.land_after_ms,
            rates.ticks_to_s(1),
        ),
        realtime,
        event_trigger: realtime && cfg.attitude.trigger == Trigger::Event,
        last_imu_tick: None,
        lockstep,
        me: Me {
            replica: s.replica,
            nudge_from_tick: (cfg.testing.disagree_replica == s.name)
                .then(|| (cfg.testing.disagree_at_s * f64::from(rates.physics_hz)).round() as u64),
        },
        arbiter: cfg
            .redundancy
            .hot_standby("position")
            .then(|| Arbiter::new(ms_to_ns(cfg.redundancy.switch_after_ms))),
    };
    let inputs = ["imu", "setpoint"];
    Driver::new(
        &s,
        schedule,
        events,
        period_ns,
        &inputs,
        &[],
        args.out.clone(),
    )?
    .run(&mut attitude)
}
