//! The attitude law (35) in the paper's scaled variables, with the erratum
//! of (32) applied:
//!
//! ```text
//! R~      = (R^d)^T R
//! Omega~  = Omega + l1 vee(Pa(R~))          (32), transpose inside
//! Gamma   = Omega x I Omega
//!           + I ( -l2 Omega~ - 2 l vee(Pa(R~))
//!                 - (l1/2) vee(hat(Omega) R~^T + R~ hat(Omega)) )   (35)
//! ```
//!
//! The plant is the physical rigid body, so the law reads the physical rate
//! `omega`, works with `Omega = eps omega` and returns `tau = Gamma / eps^2`;
//! this is exactly model (11) (see `plant`). The law is stateless.

use nalgebra::{Matrix3, Vector3};

use crate::params::{AttitudeGains, Vehicle};
use crate::so3::{hat, pa, vee};

/// The attitude controller: gains and inertia; no state.
#[derive(Debug, Clone, Copy)]
pub struct AttitudeController {
    gains: AttitudeGains,
    inertia: Matrix3<f64>,
}

/// The errors of (30) and (32) for a measured attitude.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AttitudeError {
    /// `R~ = (R^d)^T R`.
    pub r_tilde: Matrix3<f64>,
    /// `vee(Pa(R~))`.
    pub vee_pa: Vector3<f64>,
    /// `Omega~ = Omega + l1 vee(Pa(R~))`, scaled.
    pub omega_tilde: Vector3<f64>,
}

impl AttitudeController {
    pub fn new(gains: AttitudeGains, vehicle: &Vehicle) -> Self {
        Self {
            gains,
            inertia: vehicle.inertia(),
        }
    }

    pub fn gains(&self) -> &AttitudeGains {
        &self.gains
    }

    /// `R~`, `vee(Pa(R~))` and `Omega~` for a scaled rate `Omega`.
    pub fn error(
        &self,
        rd: &Matrix3<f64>,
        r: &Matrix3<f64>,
        omega_scaled: &Vector3<f64>,
    ) -> AttitudeError {
        let r_tilde = rd.transpose() * r;
        let vee_pa = vee(&pa(&r_tilde));
        AttitudeError {
            r_tilde,
            vee_pa,
            omega_tilde: omega_scaled + vee_pa * self.gains.l1,
        }
    }

    /// The paper's `Gamma` (35) for the scaled rate `Omega`.
    pub fn gamma(
        &self,
        rd: &Matrix3<f64>,
        r: &Matrix3<f64>,
        omega_scaled: &Vector3<f64>,
    ) -> Vector3<f64> {
        let AttitudeGains { l, l1, l2, .. } = self.gains;
        let e = self.error(rd, r, omega_scaled);
        let w_hat = hat(omega_scaled);
        let coupling = vee(&(w_hat * e.r_tilde.transpose() + e.r_tilde * w_hat));
        let i = &self.inertia;
        omega_scaled.cross(&(i * omega_scaled))
            + i * (-e.omega_tilde * l2 - e.vee_pa * (2.0 * l) - coupling * (l1 * 0.5))
    }

    /// The torque to apply to the physical plant, `tau = Gamma(eps omega) / eps^2`.
    pub fn torque_nm(
        &self,
        rd: &Matrix3<f64>,
        r: &Matrix3<f64>,
        omega_rad_s: &Vector3<f64>,
    ) -> Vector3<f64> {
        let eps = self.gains.eps;
        self.gamma(rd, r, &(omega_rad_s * eps)) / (eps * eps)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plant::{ActuatorCommand, Plant, RigidBodyState};
    use crate::so3::{angle, exp};

    fn vehicle() -> Vehicle {
        Vehicle {
            mass_kg: 1.0,
            gravity_m_s2: 9.81,
            inertia_kg_m2: Vector3::new(0.0082, 0.0082, 0.0148),
        }
    }

    fn gains(eps: f64) -> AttitudeGains {
        AttitudeGains {
            l: 10.0,
            l1: 5.0,
            l2: 10.0,
            eps,
        }
    }

    /// Closed attitude loop at 1 kHz on the physical plant from a start
    /// rotation; returns the angle of `R~` after `seconds`.
    fn fly_attitude(start: Matrix3<f64>, rd: Matrix3<f64>, eps: f64, seconds: f64) -> Vec<f64> {
        let plant = Plant::new(vehicle());
        let ctl = AttitudeController::new(gains(eps), &vehicle());
        let mut s = RigidBodyState {
            pos_m: Vector3::zeros(),
            vel_m_s: Vector3::zeros(),
            r: start,
            omega_rad_s: Vector3::zeros(),
        };
        let mut angles = vec![];
        for _ in 0..(seconds * 1000.0) as usize {
            let cmd = ActuatorCommand {
                thrust_n: 9.81,
                torque_nm: ctl.torque_nm(&rd, &s.r, &s.omega_rad_s),
            };
            for _ in 0..4 {
                s = plant.step(&s, &cmd, 2.5e-4);
            }
            angles.push(angle(&(rd.transpose() * s.r)));
        }
        angles
    }

    #[test]
    fn attitude_error_decreases_from_170_degrees() {
        let start = exp(&(Vector3::new(1.0, 2.0, -0.5).normalize() * 170f64.to_radians()));
        let rd = exp(&Vector3::new(0.0, 0.0, 0.3));
        let angles = fly_attitude(start, rd, 0.1, 5.0);
        assert!(angles.last().unwrap() < &1e-6, "{}", angles.last().unwrap());
    }

    #[test]
    fn the_erratum_sign_is_the_stable_one() {
        // At R~ = exp(hat(theta)) with small theta, vee(Pa(R~)) = theta, and
        // Omega~ = 0 means eps theta' = Omega = -l1 theta: a decay.
        let ctl = AttitudeController::new(gains(0.1), &vehicle());
        let theta = Vector3::new(1e-4, -2e-4, 3e-4);
        let e = ctl.error(&Matrix3::identity(), &exp(&theta), &Vector3::zeros());
        assert!((e.vee_pa - theta).norm() < 1e-11);
        assert!((e.omega_tilde - theta * 5.0).norm() < 1e-10);
    }

    #[test]
    fn at_the_setpoint_with_no_rate_the_torque_is_zero() {
        let ctl = AttitudeController::new(gains(0.1), &vehicle());
        let rd = exp(&Vector3::new(0.2, -0.1, 1.0));
        assert!(ctl.torque_nm(&rd, &rd, &Vector3::zeros()).norm() < 1e-12);
    }

    #[test]
    fn smaller_eps_is_a_faster_attitude_loop() {
        let start = exp(&Vector3::new(0.5, 0.0, 0.0));
        let slow = fly_attitude(start, Matrix3::identity(), 0.2, 0.5);
        let fast = fly_attitude(start, Matrix3::identity(), 0.05, 0.5);
        assert!(fast[200] < slow[200]);
    }
}
