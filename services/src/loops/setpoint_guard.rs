//! The attitude loop's staged failsafe for a stale setpoint (the position loop dead), as flight
//! stacks have it (Crazyflie levels, then stops the motors; PX4 holds, then lands):
//!
//! 1. **level hold**: level, the last yaw, hover thrust (`failsafe_entered`);
//! 2. **descent**, `attitude.land_after_ms` later (`descent`): still level, open loop (the
//!    attitude loop has only `R` and `omega`, no position): [`DescentLaw`];
//! 3. **motors off** on the touchdown (`motors_off`): thrust 0, zero torque. The attitude loop
//!    cannot see the ground; it learns the touchdown from the plant's `landed` event (a
//!    landing gear's contact switch). Final: a setpoint that comes back does not restart the
//!    motors (a landed vehicle disarms); a restarted attitude loop does.
//!
//! A fresh setpoint during the level hold or the descent leaves the failsafe
//! (`failsafe_left`). Stage times are simulated time (the IMU's physics tick): the open-loop
//! model integrates over the plant's time, which pauses while the plant is dead.

use nalgebra::Vector3;
use uav_math::position::AttitudeSetpoint as MathSetpoint;
use uav_math::so3::exp;
use uav_msgs::{AttitudeSetpoint, event};

use crate::loops::freshness::Freshness;
use crate::loops::messages;

/// Yaw of a desired attitude (row-major): heading of its first axis.
pub fn yaw_of(rd: &[f64; 9]) -> f64 {
    rd[3].atan2(rd[0])
}

/// The failsafe's open-loop descent from a level hover: thrust `f m g` accelerates the vehicle
/// down at `a = (1 - f) g` until the model's descent speed `a t` reaches `v_d`, after
/// `t_1 = v_d / a`; then hover thrust `m g` holds that speed (drag ignored). From rest the
/// speed is `min(a t, v_d)`, and the vehicle touches a ground `h >= v_d^2 / (2 a)` below at
/// `v_d`, after `t_1 + (h - v_d^2 / (2 a)) / v_d` (with f = 0.9, v_d = 0.5 m/s: a = 0.98
/// m/s^2, t_1 = 0.51 s over 0.13 m). A constant thrust `f m g` alone would touch down at
/// `sqrt(2 (1 - f) g h)`: over 1 m/s from h = 0.5 m at f = 0.9.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DescentLaw {
    pub hover_n: f64,
    pub gravity_m_s2: f64,
    /// `f`, 0 < f < 1.
    pub thrust_fraction: f64,
    /// `v_d`, m/s.
    pub speed_m_s: f64,
}

impl DescentLaw {
    /// `a = (1 - f) g`, m/s^2 down.
    pub fn acceleration_m_s2(&self) -> f64 {
        (1.0 - self.thrust_fraction) * self.gravity_m_s2
    }

    /// `t_1 = v_d / a`: when the model reaches the descent speed.
    pub fn ramp_s(&self) -> f64 {
        self.speed_m_s / self.acceleration_m_s2()
    }

    /// The thrust `t_s` after the descent began.
    pub fn thrust_n(&self, t_s: f64) -> f64 {
        if t_s < self.ramp_s() {
            self.thrust_fraction * self.hover_n
        } else {
            self.hover_n
        }
    }

    /// The model's descent speed `t_s` after the descent began (from rest): `min(a t, v_d)`.
    pub fn speed_at_m_s(&self, t_s: f64) -> f64 {
        (self.acceleration_m_s2() * t_s.max(0.0)).min(self.speed_m_s)
    }

    /// The model's distance descended `t_s` after the descent began (from rest).
    pub fn descended_m(&self, t_s: f64) -> f64 {
        let (a, t1, t) = (self.acceleration_m_s2(), self.ramp_s(), t_s.max(0.0));
        if t < t1 {
            0.5 * a * t * t
        } else {
            0.5 * a * t1 * t1 + self.speed_m_s * (t - t1)
        }
    }
}

/// Where the failsafe is.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Stage {
    /// Fresh setpoints: no failsafe.
    Tracking,
    /// Level at hover thrust since simulated time `since_s`.
    LevelHold { since_s: f64 },
    /// The open-loop descent since `since_s`.
    Descent { since_s: f64 },
    /// Landed: thrust 0, zero torque, for good.
    MotorsOff,
}

/// What the law flies this cycle.
#[derive(Debug, Clone, Copy)]
pub struct Choice {
    pub setpoint: MathSetpoint,
    /// The header of the setpoint sample behind it (default when there was none).
    pub behind: uav_msgs::Header,
    /// Thrust 0 and zero torque, whatever the law says.
    pub motors_off: bool,
    /// The failsafe event to report: kind and value.
    pub change: Option<(u32, f64)>,
}

/// Chooses the setpoint the law uses: the fresh one, or the failsafe's stage.
pub struct SetpointGuard {
    yaw_rad: f64,
    descent: DescentLaw,
    land_after_s: f64,
    stage: Stage,
    /// The physics tick and descent speed of the plant's last `landed` event.
    touchdown: Option<(u64, f64)>,
    /// Simulated time of a physics tick.
    tick_s: f64,
}

impl SetpointGuard {
    /// Starts out of the failsafe, holding `yaw_rad` until a setpoint says otherwise;
    /// `tick_s` is the physics step (s).
    pub fn new(yaw_rad: f64, descent: DescentLaw, land_after_ms: f64, tick_s: f64) -> Self {
        Self {
            yaw_rad,
            descent,
            land_after_s: land_after_ms * 1e-3,
            stage: Stage::Tracking,
            touchdown: None,
            tick_s,
        }
    }

    pub fn stage(&self) -> Stage {
        self.stage
    }

    /// The plant reported a touchdown (`landed`) at physics tick `tick`, at `speed_m_s`.
    pub fn landed(&mut self, tick: u64, speed_m_s: f64) {
        self.touchdown = Some((tick, speed_m_s));
    }

    /// What stage `stage` flies at simulated time `t_s`, holding `yaw_rad`: level, the stage's
    /// thrust, and whether the motors are off (thrust 0, zero torque). The one place that says
    /// it, for [`SetpointGuard::choose`] and for `uav-stack replay`, which takes the stages
    /// from the log.
    pub fn stage_setpoint(
        yaw_rad: f64,
        descent: &DescentLaw,
        stage: Stage,
        t_s: f64,
    ) -> (MathSetpoint, bool) {
        let (thrust_n, motors_off) = match stage {
            Stage::Descent { since_s } => (descent.thrust_n(t_s - since_s), false),
            Stage::MotorsOff => (0.0, true),
            Stage::Tracking | Stage::LevelHold { .. } => (descent.hover_n, false),
        };
        let level = MathSetpoint {
            rd: exp(&Vector3::new(0.0, 0.0, yaw_rad)),
            thrust_n,
        };
        (level, motors_off)
    }

    /// The stage after this cycle's stale setpoint at simulated time `t_s`, and its event.
    fn advance(&mut self, t_s: f64, age_ms: f64) -> Option<(u32, f64)> {
        let since_s = match self.stage {
            Stage::Tracking => {
                self.stage = Stage::LevelHold { since_s: t_s };
                return Some((event::FAILSAFE_ENTERED, age_ms));
            }
            Stage::LevelHold { since_s } | Stage::Descent { since_s } => since_s,
            Stage::MotorsOff => return None,
        };
        // A touchdown during the failsafe (the descent's, or a drift down in the level hold).
        let tick_s = self.tick_s;
        if let Some((_, speed)) = self
            .touchdown
            .filter(|(tick, _)| *tick as f64 * tick_s >= since_s)
        {
            self.stage = Stage::MotorsOff;
            return Some((event::MOTORS_OFF, speed));
        }
        if matches!(self.stage, Stage::LevelHold { .. }) && t_s - since_s >= self.land_after_s {
            self.stage = Stage::Descent { since_s: t_s };
            return Some((event::DESCENT, self.descent.speed_m_s));
        }
        None
    }

    /// The setpoint for the IMU sample of physics tick `tick`, from the setpoint input's
    /// freshness.
    pub fn choose(&mut self, f: Freshness<AttitudeSetpoint>, tick: u64) -> Choice {
        let t_s = tick as f64 * self.tick_s;
        let (behind, change) = match f {
            Freshness::Fresh(sp) if self.stage != Stage::MotorsOff => {
                self.yaw_rad = yaw_of(&sp.rd);
                let left = std::mem::replace(&mut self.stage, Stage::Tracking) != Stage::Tracking;
                return Choice {
                    setpoint: messages::setpoint(&sp),
                    behind: sp.header,
                    motors_off: false,
                    change: left.then_some((event::FAILSAFE_LEFT, 0.0)),
                };
            }
            Freshness::Fresh(sp) => (sp.header, None),
            Freshness::Stale { last, age_ns } => (
                last.header,
                self.advance(t_s, crate::loops::process::ns_to_ms(age_ns)),
            ),
            // No setpoint yet (the position loop not up, or the first camera sample lost):
            // the level hold, no stage.
            Freshness::Missing => (uav_msgs::Header::default(), None),
        };
        let (setpoint, motors_off) =
            Self::stage_setpoint(self.yaw_rad, &self.descent, self.stage, t_s);
        Choice {
            setpoint,
            behind,
            motors_off,
            change,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const LAW: DescentLaw = DescentLaw {
        hover_n: 9.81,
        gravity_m_s2: 9.81,
        thrust_fraction: 0.9,
        speed_m_s: 0.5,
    };
    /// 4 kHz physics.
    const TICK_S: f64 = 2.5e-4;

    #[test]
    fn the_descent_law_integrated_matches_its_closed_form() {
        // A point mass m = 1 kg under gravity and the law's thrust, e3 down, from rest;
        // semi-implicit Euler at 4 kHz against the closed form.
        let (m, g) = (1.0, 9.81);
        let (mut z, mut v) = (0.0_f64, 0.0_f64);
        let dt = TICK_S;
        for k in 0..(4.0 / dt) as u64 {
            let t = k as f64 * dt;
            let a = g - LAW.thrust_n(t) / m;
            v += a * dt;
            z += v * dt;
            let t_next = t + dt;
            assert!(
                (v - LAW.speed_at_m_s(t_next)).abs() < 1.0 * g * dt,
                "t = {t_next}: v = {v} vs {}",
                LAW.speed_at_m_s(t_next)
            );
            assert!(
                (z - LAW.descended_m(t_next)).abs() < 2e-3,
                "t = {t_next}: z = {z}"
            );
        }
        // a = 0.981 m/s^2, t_1 = 0.5097 s, 0.1274 m descended then; 0.5 m/s after.
        assert!((LAW.acceleration_m_s2() - 0.981).abs() < 1e-12);
        assert!((LAW.ramp_s() - 0.5 / 0.981).abs() < 1e-12);
        assert!((LAW.descended_m(LAW.ramp_s()) - 0.25 / (2.0 * 0.981)).abs() < 1e-12);
        assert!((v - 0.5).abs() < 1e-2, "{v}");
        assert!((LAW.descended_m(4.0) - (0.25 / 1.962 + 0.5 * (4.0 - 0.5 / 0.981))).abs() < 1e-12);
    }

    fn stale(age_ms: u64) -> Freshness<AttitudeSetpoint> {
        Freshness::Stale {
            last: AttitudeSetpoint::default(),
            age_ns: age_ms * 1_000_000,
        }
    }

    fn fresh() -> Freshness<AttitudeSetpoint> {
        let mut sp = AttitudeSetpoint::default();
        // yaw 0.3 rad
        let (c, s) = (0.3_f64.cos(), 0.3_f64.sin());
        sp.rd = [c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0];
        sp.thrust_n = 10.5;
        Freshness::Fresh(sp)
    }

    /// The tick of simulated time `t_s`.
    fn at(t_s: f64) -> u64 {
        (t_s / TICK_S).round() as u64
    }

    #[test]
    fn a_lost_setpoint_levels_then_descends_then_stops_the_motors_on_the_touchdown() {
        let mut g = SetpointGuard::new(0.0, LAW, 2000.0, TICK_S);
        assert_eq!(g.choose(fresh(), at(1.0)).change, None);
        let c = g.choose(stale(61), at(1.06));
        assert_eq!(c.change, Some((event::FAILSAFE_ENTERED, 61.0)));
        assert_eq!(g.stage(), Stage::LevelHold { since_s: 1.06 });
        // level, the last yaw, hover thrust
        let rd = c.setpoint.rd;
        assert!((rd[(1, 0)].atan2(rd[(0, 0)]) - 0.3).abs() < 1e-12);
        assert!((rd[(2, 2)] - 1.0).abs() < 1e-12);
        assert_eq!(c.setpoint.thrust_n, 9.81);
        // 2 s of level hold, then the descent at f m g
        let c = g.choose(stale(2000), at(3.05));
        assert_eq!((c.change, c.setpoint.thrust_n), (None, 9.81));
        let c = g.choose(stale(2001), at(3.06));
        assert_eq!(c.change, Some((event::DESCENT, 0.5)));
        assert!((c.setpoint.thrust_n - 0.9 * 9.81).abs() < 1e-12);
        // hover thrust once the model descends at 0.5 m/s
        let c = g.choose(stale(2600), at(3.06 + 0.52));
        assert_eq!((c.change, c.setpoint.thrust_n), (None, 9.81));
        // a touchdown from before the failsafe does not count; one after it does
        g.landed(at(0.5), 0.1);
        assert_eq!(g.choose(stale(2700), at(3.7)).change, None);
        g.landed(at(5.0), 0.48);
        let c = g.choose(stale(5000), at(5.001));
        assert_eq!(c.change, Some((event::MOTORS_OFF, 0.48)));
        assert!(c.motors_off);
        assert_eq!(c.setpoint.thrust_n, 0.0);
        // for good: a setpoint that comes back does not start the motors
        let c = g.choose(fresh(), at(6.0));
        assert!(c.motors_off && c.change.is_none());
        assert_eq!(g.stage(), Stage::MotorsOff);
    }

    #[test]
    fn a_setpoint_back_during_the_level_hold_or_the_descent_leaves_the_failsafe() {
        let mut g = SetpointGuard::new(0.0, LAW, 2000.0, TICK_S);
        g.choose(stale(61), at(1.0));
        let c = g.choose(fresh(), at(1.5));
        assert_eq!(c.change, Some((event::FAILSAFE_LEFT, 0.0)));
        assert_eq!((c.setpoint.thrust_n, c.motors_off), (10.5, false));
        g.choose(stale(61), at(2.0));
        g.choose(stale(2100), at(4.0));
        assert_eq!(g.stage(), Stage::Descent { since_s: 4.0 });
        let c = g.choose(fresh(), at(4.2));
        assert_eq!(c.change, Some((event::FAILSAFE_LEFT, 0.0)));
        assert_eq!(g.stage(), Stage::Tracking);
        // the next loss starts again from the level hold
        assert_eq!(
            g.choose(stale(61), at(5.0)).change,
            Some((event::FAILSAFE_ENTERED, 61.0))
        );
    }

    #[test]
    fn no_setpoint_yet_is_a_level_hover_without_stages() {
        let mut g = SetpointGuard::new(0.2, LAW, 0.0, TICK_S);
        for t in [0.0, 1.0, 10.0] {
            let c = g.choose(Freshness::Missing, at(t));
            assert_eq!((c.change, c.setpoint.thrust_n), (None, 9.81));
        }
        assert_eq!(g.stage(), Stage::Tracking);
    }
}
