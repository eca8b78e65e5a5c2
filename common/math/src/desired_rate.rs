//! `Omega^d` of appendix A, a diagnostic: the angular velocity of `R^d`
//! (`R^d' = R^d hat(Omega^d)`, physical time), from the time derivative of
//! the thrust vector `N = T R^d e3` of (15) along the closed loop:
//!
//! ```text
//! N' = (m/kv) { kx v + k1 (v + w) + k1 (v + w + delta) }     (q' = -w, w' = delta)
//! hat(Omega^d) e3 = (Omega^d_2, -Omega^d_1, 0) = (1/T) Pi_e3 (R^d)^T N'   (A.8)
//! ```
//!
//! Like the paper (stabilisation, section 5), this returns `Omega^d_3 = 0`;
//! with a fixed desired yaw the true third component is not zero in general
//! (reference README, findings), so this is the roll/pitch part only.
//! It needs the velocity, which the controller never has: analysis only.

use nalgebra::{Matrix3, Vector3};

use crate::params::{PositionGains, Vehicle};
use crate::position::VirtualState;

/// `N'` of (15) along the closed loop (14)-(16).
pub fn thrust_vector_rate(
    gains: &PositionGains,
    vehicle: &Vehicle,
    pos_m: &Vector3<f64>,
    vel_m_s: &Vector3<f64>,
    v: &VirtualState,
) -> Vector3<f64> {
    let PositionGains { kx, kv, k1, .. } = *gains;
    let alpha = pos_m - v.q_m;
    let beta = alpha + v.w_m;
    let delta = -v.w_m - alpha - beta;
    (vel_m_s * kx + (vel_m_s + v.w_m) * k1 + (vel_m_s + v.w_m + delta) * k1)
        * (vehicle.mass_kg / kv)
}

/// Roll and pitch components of `Omega^d` (A.8), third component zero.
pub fn desired_rate(rd: &Matrix3<f64>, thrust_n: f64, n_dot: &Vector3<f64>) -> Vector3<f64> {
    let b = rd.transpose() * n_dot / thrust_n;
    // (Omega^d_2, -Omega^d_1) = (b_1, b_2)
    Vector3::new(-b.y, b.x, 0.0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::desired_attitude::thrust_and_attitude;
    use crate::position::PositionController;
    use crate::so3::vee;

    #[test]
    fn desired_rate_matches_a_finite_difference_of_rd_e3() {
        let gains = PositionGains {
            kx: 1.0,
            kv: 1.0,
            k1: 1.0,
            yaw_rad: 0.0,
        };
        let vehicle = Vehicle {
            mass_kg: 1.0,
            gravity_m_s2: 9.81,
            inertia_kg_m2: Vector3::new(0.0082, 0.0082, 0.0148),
        };
        let pos = Vector3::new(0.4, -0.3, 0.2);
        let vel = Vector3::new(0.5, 0.2, -0.1);
        let v = VirtualState {
            q_m: Vector3::new(0.1, 0.0, 0.3),
            w_m: Vector3::new(0.05, -0.1, 0.02),
            held_pos_m: pos,
        };
        let ctl = PositionController::resume(gains, vehicle, v);
        let n = ctl.thrust_vector(&pos, &v);
        let (t, rd) = thrust_and_attitude(&n, 0.0);
        let od = desired_rate(
            &rd,
            t,
            &thrust_vector_rate(&gains, &vehicle, &pos, &vel, &v),
        );
        // Advance the closed loop by h with continuous (not held) xi.
        let h = 1e-6;
        let alpha = pos - v.q_m;
        let delta = -v.w_m - alpha - (alpha + v.w_m);
        let v2 = VirtualState {
            q_m: v.q_m - v.w_m * h,
            w_m: v.w_m + delta * h,
            held_pos_m: pos + vel * h,
        };
        let (_, rd2) = thrust_and_attitude(&ctl.thrust_vector(&(pos + vel * h), &v2), 0.0);
        let od_fd = vee(&(rd.transpose() * (rd2 - rd) / h));
        assert!((od.xy() - od_fd.xy()).norm() < 1e-4, "{od} vs {od_fd}");
    }
}
