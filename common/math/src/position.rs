//! The position law (15) with the virtual states `q, w` of (14) and the
//! virtual control (16); no velocity measurement.
//!
//! ```text
//! T R^d e3 = (m/kv) { kx xi + k1 (xi - q) + k1 (xi - q + w) } + m g e3
//! q' = -w
//! w' = delta = -w - (xi - q) - (xi - q + w)
//! ```
//!
//! **A moving set point** (a mission, [`crate::mission`]): the law runs in
//! the error coordinates `e = xi - xi_r(t)`, the virtual states follow `e`
//! instead of `xi`, and the reference's acceleration is fed forward:
//!
//! ```text
//! T R^d e3 = (m/kv) { kx e + k1 (e - q) + k1 (e - q + w) } + m g e3 - m xi_r''
//! ```
//!
//! With the thrust vector achieved, `m e'' = -T R e3 + m g e3 - m xi_r''` is
//! then exactly the paper's closed loop (19) in `e`, so the stability
//! analysis holds unchanged for any smooth reference; without the
//! feed-forward, `e` is driven by `-xi_r''` and lags the set point. No
//! velocity feed-forward is needed: the virtual states estimate `e'`. With
//! no mission the set point is the origin and `e = xi`: the paper's law.
//!
//! The position `xi` is sampled (camera) and held between samples, so
//! between two updates the virtual dynamics are linear with a constant
//! input. They are integrated **exactly**: per axis, with `z = (q - xi, w)`,
//! `z' = M z` where `M = [[0, -1], [2, -2]]` has eigenvalues `-1 +- i`, so
//! `exp(M h) = e^-h (cos h I + sin h (M + I))` because `(M + I)^2 = -I`.

use nalgebra::{Matrix3, Vector3};

use crate::desired_attitude::thrust_and_attitude;
use crate::mission::Reference;
use crate::params::{PositionGains, Vehicle};
use crate::sim::Rates;
use crate::world::Scenario;

/// What the position loop sends to the attitude loop.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AttitudeSetpoint {
    /// Desired attitude `R^d`, body to inertial.
    pub rd: Matrix3<f64>,
    /// Thrust magnitude `T`.
    pub thrust_n: f64,
}

/// The virtual states of (14), at the time of the last position sample (with a
/// mission, of the error `xi - xi_r`: `held_pos_m` is then the held error).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VirtualState {
    pub q_m: Vector3<f64>,
    pub w_m: Vector3<f64>,
    /// The position sample they were last updated with (held until the next).
    pub held_pos_m: Vector3<f64>,
}

impl VirtualState {
    /// Proposition 1's start: `q(0) = xi(0)`, `w(0) = 0`.
    pub fn at_rest(pos_m: Vector3<f64>) -> Self {
        Self {
            q_m: pos_m,
            w_m: Vector3::zeros(),
            held_pos_m: pos_m,
        }
    }

    /// Exact solution of `q' = -w`, `w' = -w - (xi - q) - (xi - q + w)` over
    /// `dt_s` with `xi` held at `held_pos_m`.
    pub fn advanced(&self, dt_s: f64) -> Self {
        let decay = (-dt_s).exp();
        let (c, s) = (dt_s.cos(), dt_s.sin());
        // exp(M h) = e^-h [[c + s, -s], [2 s, c - s]]
        let dq = self.q_m - self.held_pos_m;
        let w = self.w_m;
        Self {
            q_m: self.held_pos_m + (dq * (c + s) - w * s) * decay,
            w_m: (dq * (2.0 * s) + w * (c - s)) * decay,
            held_pos_m: self.held_pos_m,
        }
    }
}

/// The position controller: gains, vehicle constants and its virtual states.
#[derive(Debug, Clone, Copy)]
pub struct PositionController {
    gains: PositionGains,
    vehicle: Vehicle,
    state: VirtualState,
}

impl PositionController {
    /// Starts as Proposition 1 does, from the first position sample.
    pub fn new(gains: PositionGains, vehicle: Vehicle, first_pos_m: Vector3<f64>) -> Self {
        Self::resume(gains, vehicle, VirtualState::at_rest(first_pos_m))
    }

    /// Resumes from saved virtual states (a restarted position loop).
    pub fn resume(gains: PositionGains, vehicle: Vehicle, state: VirtualState) -> Self {
        Self {
            gains,
            vehicle,
            state,
        }
    }

    /// New gains, the same virtual states: a live change of a gain (`uav-stack param`), as the
    /// position loop applies it and `replay` applies it again.
    pub fn set_gains(&mut self, gains: PositionGains) {
        self.gains = gains;
    }

    pub fn state(&self) -> &VirtualState {
        &self.state
    }

    pub fn yaw_rad(&self) -> f64 {
        self.gains.yaw_rad
    }

    /// The thrust vector `N = T R^d e3` of (15) for a position and virtual state.
    pub fn thrust_vector(&self, pos_m: &Vector3<f64>, v: &VirtualState) -> Vector3<f64> {
        let PositionGains { kx, kv, k1, .. } = self.gains;
        let m = self.vehicle.mass_kg;
        let alpha = pos_m - v.q_m;
        let beta = alpha + v.w_m;
        (pos_m * kx + alpha * k1 + beta * k1) * (m / kv)
            + Vector3::z() * (m * self.vehicle.gravity_m_s2)
    }

    /// One position-loop cycle on a new sample `pos_m`, `dt_s` after the
    /// previous one: the virtual states first run over `dt_s` with the
    /// previous sample held, then the law (15) gives the setpoint.
    pub fn update(&mut self, pos_m: Vector3<f64>, dt_s: f64) -> AttitudeSetpoint {
        self.update_toward(pos_m, None, dt_s)
    }

    /// [`PositionController::update`] toward a moving set point: the law in the error
    /// coordinates `e = pos - reference.pos` (the virtual states follow `e`), with the
    /// reference's acceleration fed forward (zero it for no feed-forward:
    /// `Scenario::law_reference`). `None` is the origin at rest.
    pub fn update_toward(
        &mut self,
        pos_m: Vector3<f64>,
        reference: Option<&Reference>,
        dt_s: f64,
    ) -> AttitudeSetpoint {
        let error = match reference {
            None => pos_m,
            Some(r) => pos_m - r.pos_m,
        };
        let mut next = self.state.advanced(dt_s);
        next.held_pos_m = error;
        self.state = next;
        let mut thrust = self.thrust_vector(&error, &next);
        if let Some(r) = reference {
            thrust -= r.acc_m_s2 * self.vehicle.mass_kg;
        }
        let (thrust_n, rd) = thrust_and_attitude(&thrust, self.gains.yaw_rad);
        AttitudeSetpoint { rd, thrust_n }
    }
}

/// The position loop on camera samples, as the stack's position loop runs it and `replay`
/// runs it again: `dt` from the sample ticks (0 for the first, which starts the virtual states
/// as Proposition 1 does, in the error coordinates), the law toward the mission's reference at
/// the sample's time.
#[derive(Debug, Clone, Copy)]
pub struct OnCameraSamples<'a> {
    pub rates: Rates,
    pub scenario: &'a Scenario,
}

impl OnCameraSamples<'_> {
    /// The error coordinates of position `pos_m` at tick `tick` (the position itself without
    /// a mission).
    pub fn error(&self, pos_m: Vector3<f64>, tick: u64) -> Vector3<f64> {
        let reference = self.scenario.law_reference(self.rates.tick_time_s(tick));
        reference.map_or(pos_m, |r| pos_m - r.pos_m)
    }

    /// One cycle on the sample `pos_m` of tick `tick`, the loop's previous one having been of
    /// `last_tick`; `controller` starts at the first (`None`) with `gains` and `vehicle`.
    pub fn cycle(
        &self,
        controller: &mut Option<PositionController>,
        (gains, vehicle): (PositionGains, Vehicle),
        last_tick: Option<u64>,
        tick: u64,
        pos_m: Vector3<f64>,
    ) -> AttitudeSetpoint {
        let dt = last_tick.map_or(0.0, |last| self.rates.ticks_to_s(tick.saturating_sub(last)));
        let reference = self.scenario.law_reference(self.rates.tick_time_s(tick));
        let first_error = reference.map_or(pos_m, |r| pos_m - r.pos_m);
        controller
            .get_or_insert_with(|| PositionController::new(gains, vehicle, first_error))
            .update_toward(pos_m, reference.as_ref(), dt)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gains() -> PositionGains {
        PositionGains {
            kx: 1.0,
            kv: 1.0,
            k1: 1.0,
            yaw_rad: 0.0,
        }
    }

    fn vehicle() -> Vehicle {
        Vehicle {
            mass_kg: 1.0,
            gravity_m_s2: 9.81,
            inertia_kg_m2: Vector3::new(0.0082, 0.0082, 0.0148),
        }
    }

    #[test]
    fn virtual_states_match_a_fine_euler_integration() {
        let held = Vector3::new(1.0, -2.0, 0.5);
        let v0 = VirtualState {
            q_m: Vector3::new(0.3, 0.1, -0.4),
            w_m: Vector3::new(-0.2, 0.5, 0.1),
            held_pos_m: held,
        };
        let h = 0.37;
        let exact = v0.advanced(h);
        let (mut q, mut w) = (v0.q_m, v0.w_m);
        let n = 200_000;
        let dt = h / n as f64;
        for _ in 0..n {
            let delta = -w - (held - q) - (held - q + w);
            q -= w * dt;
            w += delta * dt;
        }
        assert!((exact.q_m - q).norm() < 1e-5 && (exact.w_m - w).norm() < 1e-5);
    }

    #[test]
    fn advancing_twice_equals_advancing_once() {
        let v0 = VirtualState {
            q_m: Vector3::new(0.3, 0.1, -0.4),
            w_m: Vector3::new(-0.2, 0.5, 0.1),
            held_pos_m: Vector3::new(1.0, 0.0, 0.0),
        };
        let a = v0.advanced(0.01).advanced(0.02);
        let b = v0.advanced(0.03);
        assert!((a.q_m - b.q_m).norm() < 1e-15 && (a.w_m - b.w_m).norm() < 1e-15);
    }

    #[test]
    fn hover_at_the_origin_asks_for_m_g_level() {
        let mut c = PositionController::new(gains(), vehicle(), Vector3::zeros());
        let sp = c.update(Vector3::zeros(), 0.02);
        assert!((sp.thrust_n - 9.81).abs() < 1e-15);
        assert!((sp.rd - Matrix3::identity()).norm() < 1e-15);
    }

    #[test]
    fn closed_translational_loop_with_perfect_attitude_converges() {
        // Three-line plant: v' = -(T/m) R^d e3 + g e3 (R = R^d), sampled at 50 Hz.
        let mut pos = Vector3::new(1.0, -1.0, 0.5);
        let mut vel = Vector3::zeros();
        let mut c = PositionController::new(gains(), vehicle(), pos);
        let dt = 0.02;
        for k in 0..1500 {
            let sp = c.update(pos, if k == 0 { 0.0 } else { dt });
            let acc = -(sp.thrust_n / 1.0) * (sp.rd * Vector3::z()) + Vector3::z() * 9.81;
            for _ in 0..20 {
                vel += acc * (dt / 20.0);
                pos += vel * (dt / 20.0);
            }
        }
        assert!(pos.norm() < 1e-6, "{pos}");
    }
}
