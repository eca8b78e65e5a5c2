//! The full closed loop (model (11) with (15), (16), (35)) linearised at
//! hover, in continuous time, as a function of `eps`; and the largest `eps`
//! for which it is stable.
//!
//! State `(xi, v, q, w, theta, Omega)` (18), with `R = exp(hat(theta))` at
//! yaw 0 (the linearisation does not depend on the yaw, the mass or the
//! inertia: `I` cancels in (35) and `m` in (15)). With
//! `n = (m/kv)((kx + 2 k1) xi - 2 k1 q + k1 w)` the first-order thrust
//! vector deviation:
//!
//! ```text
//! xi' = v                 v' = (-g theta_2, g theta_1, -n_3/m)
//! q'  = -w                w' = -2 w - 2 xi + 2 q
//! theta_d = (-n_2, n_1, 0) / (m g)
//! eps theta' = Omega      eps Omega' = -(l1 + l2) Omega - (l1 l2 + 2 l)(theta - theta_d)
//! ```

use nalgebra::{DMatrix, Vector3};

use crate::params::{AttitudeGains, PositionGains, Vehicle};

/// Indices of the blocks of the state vector.
pub const XI: usize = 0;
pub const V: usize = 3;
pub const Q: usize = 6;
pub const W: usize = 9;
pub const THETA: usize = 12;
pub const OMEGA: usize = 15;
pub const N_STATES: usize = 18;

/// Linear map from `(xi, q, w)` to the thrust vector deviation `n` of (15):
/// returns the three 3x3 blocks as scalars (each is a multiple of `I3`).
fn thrust_gains(p: &PositionGains, vehicle: &Vehicle) -> (f64, f64, f64) {
    let s = vehicle.mass_kg / p.kv;
    (s * (p.kx + 2.0 * p.k1), -2.0 * s * p.k1, s * p.k1)
}

/// Rows of the translational part (xi, v, q, w) and the desired attitude
/// deviation, shared by the continuous and the sampled models.
pub struct HoverModel {
    pub position: PositionGains,
    pub attitude: AttitudeGains,
    pub vehicle: Vehicle,
}

impl HoverModel {
    /// `theta_d` as a linear function of `(xi, q, w)`: a 3x18 matrix.
    pub fn desired_tilt_rows(&self) -> DMatrix<f64> {
        let (cx, cq, cw) = thrust_gains(&self.position, &self.vehicle);
        let mg = self.vehicle.hover_thrust_n();
        let mut m = DMatrix::zeros(3, N_STATES);
        // theta_d_1 = -n_2 / (m g), theta_d_2 = n_1 / (m g)
        for (row, axis, sign) in [(0, 1, -1.0), (1, 0, 1.0)] {
            m[(row, XI + axis)] = sign * cx / mg;
            m[(row, Q + axis)] = sign * cq / mg;
            m[(row, W + axis)] = sign * cw / mg;
        }
        m
    }

    /// The translational rows (xi', v', q', w') of the closed loop; the
    /// attitude enters only through `theta` in `v'`.
    pub fn translational(&self) -> DMatrix<f64> {
        let (cx, cq, cw) = thrust_gains(&self.position, &self.vehicle);
        let g = self.vehicle.gravity_m_s2;
        let m = self.vehicle.mass_kg;
        let mut a = DMatrix::zeros(N_STATES, N_STATES);
        for i in 0..3 {
            a[(XI + i, V + i)] = 1.0;
            a[(Q + i, W + i)] = -1.0;
            a[(W + i, W + i)] = -2.0;
            a[(W + i, XI + i)] = -2.0;
            a[(W + i, Q + i)] = 2.0;
        }
        a[(V, THETA + 1)] = -g;
        a[(V + 1, THETA)] = g;
        a[(V + 2, XI + 2)] = -cx / m;
        a[(V + 2, Q + 2)] = -cq / m;
        a[(V + 2, W + 2)] = -cw / m;
        a
    }

    /// The attitude rows for a given `eps`: `theta' = Omega / eps` and
    /// `Omega' = (-(l1 + l2) Omega - (l1 l2 + 2 l)(theta - theta_d)) / eps`.
    pub fn attitude_rows(&self, eps: f64) -> DMatrix<f64> {
        let AttitudeGains { l, l1, l2, .. } = self.attitude;
        let k_theta = l1 * l2 + 2.0 * l;
        let td = self.desired_tilt_rows();
        let mut a = DMatrix::zeros(N_STATES, N_STATES);
        for i in 0..3 {
            a[(THETA + i, OMEGA + i)] = 1.0 / eps;
            a[(OMEGA + i, OMEGA + i)] = -(l1 + l2) / eps;
            a[(OMEGA + i, THETA + i)] = -k_theta / eps;
            for j in 0..N_STATES {
                a[(OMEGA + i, j)] += k_theta / eps * td[(i, j)];
            }
        }
        a
    }

    /// The continuous closed-loop matrix at hover.
    pub fn continuous(&self, eps: f64) -> DMatrix<f64> {
        self.translational() + self.attitude_rows(eps)
    }
}

/// Largest real part of the eigenvalues of a square matrix; NaN if it has none
/// ([`crate::eigen::eigenvalues`]: an entry not finite, or no convergence).
pub fn spectral_abscissa(a: &DMatrix<f64>) -> f64 {
    crate::eigen::eigenvalues(a).map_or(f64::NAN, |zs| {
        zs.iter().map(|z| z.re).fold(f64::NEG_INFINITY, f64::max)
    })
}

/// Largest `eps` below which `stable(eps)` holds, searched from `eps_lo`
/// (which must be stable) upwards by factors of `growth` up to `eps_max`,
/// then refined by bisection to relative precision `1e-14`. `None` if still
/// stable at `eps_max`.
pub fn stability_boundary(
    stable: impl Fn(f64) -> bool,
    eps_lo: f64,
    growth: f64,
    eps_max: f64,
) -> Option<f64> {
    let mut lo = eps_lo;
    if !stable(lo) {
        return Some(0.0);
    }
    let mut hi = lo * growth;
    while stable(hi) {
        lo = hi;
        hi *= growth;
        if hi > eps_max {
            return None;
        }
    }
    while (hi - lo) > 1e-14 * hi {
        let mid = 0.5 * (lo + hi);
        if stable(mid) {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    Some(0.5 * (lo + hi))
}

/// Largest `eps` for which the continuous hover linearisation is Hurwitz.
pub fn continuous_boundary_eps(model: &HoverModel) -> Option<f64> {
    stability_boundary(
        |eps| spectral_abscissa(&model.continuous(eps)) < 0.0,
        1e-3,
        1.25,
        1e3,
    )
}

/// The deviation state vector from its blocks.
pub fn state_vector(
    xi: Vector3<f64>,
    v: Vector3<f64>,
    q: Vector3<f64>,
    w: Vector3<f64>,
    theta: Vector3<f64>,
    omega_scaled: Vector3<f64>,
) -> nalgebra::DVector<f64> {
    let mut x = nalgebra::DVector::zeros(N_STATES);
    for (start, b) in [
        (XI, xi),
        (V, v),
        (Q, q),
        (W, w),
        (THETA, theta),
        (OMEGA, omega_scaled),
    ] {
        x.rows_mut(start, 3).copy_from(&b);
    }
    x
}
