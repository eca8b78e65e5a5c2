//! Parameters of the vehicle and of the two control laws, in SI units.

use nalgebra::{Matrix3, Vector3};

/// The rigid body.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Vehicle {
    pub mass_kg: f64,
    pub gravity_m_s2: f64,
    /// Diagonal of the inertia tensor in body axes.
    pub inertia_kg_m2: Vector3<f64>,
}

impl Vehicle {
    pub fn inertia(&self) -> Matrix3<f64> {
        Matrix3::from_diagonal(&self.inertia_kg_m2)
    }

    /// Thrust that balances gravity, `m g`.
    pub fn hover_thrust_n(&self) -> f64 {
        self.mass_kg * self.gravity_m_s2
    }
}

/// Gains of the position law (15) and the fixed desired yaw of footnote 2.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PositionGains {
    pub kx: f64,
    pub kv: f64,
    pub k1: f64,
    pub yaw_rad: f64,
}

/// Gains of the attitude law (35) and the time-scale parameter `eps`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AttitudeGains {
    pub l: f64,
    pub l1: f64,
    pub l2: f64,
    pub eps: f64,
}

/// Constants of the proof of Proposition 1: `eta` of (45) and (70), and
/// `eps_g` of (44), (68) (`T_min = eps_g`, `T_max = 2 m g - eps_g`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AnalysisParams {
    pub eta: f64,
    pub eps_g: f64,
}
