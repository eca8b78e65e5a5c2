//! The physical plant: a rigid body with thrust along `-R e3` and a body
//! torque, `I omega' = -omega x I omega + tau` (model (11) with
//! `omega = Omega / eps`, `tau = Gamma / eps^2`; no eps here).
//!
//! Stepped with a fourth-order Runge-Kutta-Munthe-Kaas scheme: the rotation
//! is written `R = R0 exp(hat(theta))` over one step and RK4 integrates the
//! local coordinate `theta` (with `dexp^-1` to second order, which keeps the
//! local error at fifth order for the small `theta` of one step), so `R` is a
//! product of exact rotations; one polar Newton step per step removes the
//! rounding drift.

use nalgebra::{Matrix3, Vector3};

use crate::params::Vehicle;
use crate::so3::{exp, reorthonormalize};

/// Full state of the vehicle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RigidBodyState {
    /// Position `xi` in the inertial frame (e3 down).
    pub pos_m: Vector3<f64>,
    /// Velocity `v` in the inertial frame.
    pub vel_m_s: Vector3<f64>,
    /// Orientation, body to inertial.
    pub r: Matrix3<f64>,
    /// Physical body angular velocity `omega`.
    pub omega_rad_s: Vector3<f64>,
}

/// What the attitude loop sends to the plant: thrust magnitude and body
/// torque (physical units).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ActuatorCommand {
    pub thrust_n: f64,
    pub torque_nm: Vector3<f64>,
}

/// Moving air: the body feels `F = drag (v_air - v)` (see `crate::wind`),
/// with the air's velocity held over a step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Air {
    pub velocity_m_s: Vector3<f64>,
    pub drag_n_s_m: f64,
}

/// Derivative of `(xi, v, theta, omega)` in the local chart around `r0`.
#[derive(Clone, Copy)]
struct Rate {
    pos: Vector3<f64>,
    vel: Vector3<f64>,
    theta: Vector3<f64>,
    omega: Vector3<f64>,
}

/// Inverse of the differential of the exponential map for a body rate
/// (`R' = R hat(omega)`, `R = R0 exp(hat(theta))`), to second order:
/// `theta' = omega + theta x omega / 2 + theta x (theta x omega) / 12`.
fn dexp_inv(theta: &Vector3<f64>, omega: &Vector3<f64>) -> Vector3<f64> {
    let t_x_w = theta.cross(omega);
    omega + t_x_w * 0.5 + theta.cross(&t_x_w) / 12.0
}

/// Stepper for one vehicle; holds the inertia and its inverse.
#[derive(Debug, Clone, Copy)]
pub struct Plant {
    vehicle: Vehicle,
    inertia: Matrix3<f64>,
    inertia_inv: Matrix3<f64>,
}

impl Plant {
    pub fn new(vehicle: Vehicle) -> Self {
        let inertia = vehicle.inertia();
        let inertia_inv = Matrix3::from_diagonal(&vehicle.inertia_kg_m2.map(|i| 1.0 / i));
        Self {
            vehicle,
            inertia,
            inertia_inv,
        }
    }

    pub fn vehicle(&self) -> &Vehicle {
        &self.vehicle
    }

    fn rate(
        &self,
        r0: &Matrix3<f64>,
        vel: &Vector3<f64>,
        theta: &Vector3<f64>,
        omega: &Vector3<f64>,
        cmd: &ActuatorCommand,
        air: Option<&Air>,
    ) -> Rate {
        let r = r0 * exp(theta);
        let e3 = Vector3::z();
        let m = self.vehicle.mass_kg;
        let mut acc = -(cmd.thrust_n / m) * (r * e3) + self.vehicle.gravity_m_s2 * e3;
        if let Some(air) = air {
            acc += (air.velocity_m_s - vel) * (air.drag_n_s_m / m);
        }
        let omega_dot = self.inertia_inv * (-omega.cross(&(self.inertia * omega)) + cmd.torque_nm);
        Rate {
            pos: *vel,
            vel: acc,
            theta: dexp_inv(theta, omega),
            omega: omega_dot,
        }
    }

    /// Advances the state by `dt_s` holding `cmd` constant (zero-order hold).
    pub fn step(&self, s: &RigidBodyState, cmd: &ActuatorCommand, dt_s: f64) -> RigidBodyState {
        self.step_in(s, cmd, None, dt_s)
    }

    /// [`Plant::step`] in moving air (`None`: still air, no drag: the paper's model).
    pub fn step_in(
        &self,
        s: &RigidBodyState,
        cmd: &ActuatorCommand,
        air: Option<&Air>,
        dt_s: f64,
    ) -> RigidBodyState {
        let r0 = s.r;
        let zero = Vector3::zeros();
        let k1 = self.rate(&r0, &s.vel_m_s, &zero, &s.omega_rad_s, cmd, air);
        let stage = |k: &Rate, h: f64| {
            (
                s.pos_m + k.pos * h,
                s.vel_m_s + k.vel * h,
                k.theta * h,
                s.omega_rad_s + k.omega * h,
            )
        };
        let (_, v2, th2, w2) = stage(&k1, dt_s * 0.5);
        let k2 = self.rate(&r0, &v2, &th2, &w2, cmd, air);
        let (_, v3, th3, w3) = stage(&k2, dt_s * 0.5);
        let k3 = self.rate(&r0, &v3, &th3, &w3, cmd, air);
        let (_, v4, th4, w4) = stage(&k3, dt_s);
        let k4 = self.rate(&r0, &v4, &th4, &w4, cmd, air);
        let avg = |f: fn(&Rate) -> Vector3<f64>| {
            (f(&k1) + f(&k2) * 2.0 + f(&k3) * 2.0 + f(&k4)) * (dt_s / 6.0)
        };
        let theta = avg(|k| k.theta);
        RigidBodyState {
            pos_m: s.pos_m + avg(|k| k.pos),
            vel_m_s: s.vel_m_s + avg(|k| k.vel),
            r: reorthonormalize(&(r0 * exp(&theta))),
            omega_rad_s: s.omega_rad_s + avg(|k| k.omega),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::so3::orthonormality_error;

    fn vehicle() -> Vehicle {
        Vehicle {
            mass_kg: 1.0,
            gravity_m_s2: 9.81,
            inertia_kg_m2: Vector3::new(0.0082, 0.0082, 0.0148),
        }
    }

    fn at_rest() -> RigidBodyState {
        RigidBodyState {
            pos_m: Vector3::zeros(),
            vel_m_s: Vector3::zeros(),
            r: Matrix3::identity(),
            omega_rad_s: Vector3::zeros(),
        }
    }

    #[test]
    fn hover_thrust_holds_the_vehicle_still() {
        let plant = Plant::new(vehicle());
        let cmd = ActuatorCommand {
            thrust_n: vehicle().hover_thrust_n(),
            torque_nm: Vector3::zeros(),
        };
        let mut s = at_rest();
        for _ in 0..4000 {
            s = plant.step(&s, &cmd, 2.5e-4);
        }
        assert!(s.pos_m.norm() < 1e-12 && s.vel_m_s.norm() < 1e-12);
    }

    #[test]
    fn free_fall_matches_the_closed_form() {
        let plant = Plant::new(vehicle());
        let mut s = at_rest();
        for _ in 0..1000 {
            s = plant.step(&s, &ActuatorCommand::default(), 1e-3);
        }
        // e3 is down: z = g t^2 / 2.
        assert!((s.pos_m.z - 0.5 * 9.81).abs() < 1e-12);
    }

    #[test]
    fn drag_relaxes_the_velocity_to_the_wind_with_time_constant_m_over_c() {
        // Hover thrust cancels gravity; m v' = c (v_air - v), so
        // v(t) = v_air (1 - exp(-c t / m)): a hand computation.
        let plant = Plant::new(vehicle());
        let cmd = ActuatorCommand {
            thrust_n: vehicle().hover_thrust_n(),
            torque_nm: Vector3::zeros(),
        };
        let air = Air {
            velocity_m_s: Vector3::new(4.0, -2.0, 0.0),
            drag_n_s_m: 0.25,
        };
        let mut s = at_rest();
        for _ in 0..8000 {
            s = plant.step_in(&s, &cmd, Some(&air), 2.5e-4);
        }
        let expected = air.velocity_m_s * (1.0 - (-0.25 * 2.0f64).exp());
        assert!((s.vel_m_s - expected).norm() < 1e-10, "{}", s.vel_m_s);
        // The force at rest in that wind: c v_air = (1, -0.5, 0) N.
        let first = plant.step_in(&at_rest(), &cmd, Some(&air), 1e-6);
        assert!((first.vel_m_s / 1e-6 - Vector3::new(1.0, -0.5, 0.0)).norm() < 1e-6);
    }

    #[test]
    fn torque_free_spin_conserves_energy_and_momentum_and_stays_orthonormal() {
        let v = vehicle();
        let plant = Plant::new(v);
        let mut s = at_rest();
        s.omega_rad_s = Vector3::new(3.0, -2.0, 5.0);
        let energy = |s: &RigidBodyState| 0.5 * s.omega_rad_s.dot(&(v.inertia() * s.omega_rad_s));
        let momentum = |s: &RigidBodyState| s.r * v.inertia() * s.omega_rad_s;
        let (e0, h0) = (energy(&s), momentum(&s));
        for _ in 0..40_000 {
            s = plant.step(&s, &ActuatorCommand::default(), 2.5e-4);
        }
        assert!((energy(&s) - e0).abs() / e0 < 1e-9);
        let dh = (momentum(&s) - h0).norm() / h0.norm();
        assert!(dh < 1e-11, "{dh}");
        assert!(orthonormality_error(&s.r) < 1e-14);
    }

    #[test]
    fn constant_rate_rotation_is_the_exponential() {
        // With a spherical inertia the rate stays constant and R(t) = exp(t hat(w)).
        let v = Vehicle {
            inertia_kg_m2: Vector3::new(0.01, 0.01, 0.01),
            ..vehicle()
        };
        let plant = Plant::new(v);
        let mut s = at_rest();
        let w = Vector3::new(0.3, -1.2, 2.0);
        s.omega_rad_s = w;
        for _ in 0..1000 {
            s = plant.step(&s, &ActuatorCommand::default(), 1e-3);
        }
        assert!((s.r - exp(&w)).norm() < 1e-12);
    }
}
