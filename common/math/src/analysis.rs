//! The stability analysis of section 6: the translational matrix `A`
//! (19)-(20), its Hurwitz test (Routh), `P` from `(1/2)(A^T P + P A) = -Q`
//! with `Q = I`, the constants (49)-(53), the matrix `sigma` (56), `eps1*`
//! (57), `eps2*` (58)-(62), `eps*` (63), the bounds (44) and (45), and the
//! variant with the corrected bound (40) (`mu <= 2 |Omega^d|`, so `s3` grows
//! by `sqrt(2)`).

use nalgebra::{DMatrix, DVector, Matrix4, Matrix6, SymmetricEigen};

use crate::linear::{HoverModel, continuous_boundary_eps};
use crate::params::{AnalysisParams, AttitudeGains, PositionGains, Vehicle};

/// Per-axis closed translational loop (19), state `(xi, v, alpha, beta)`;
/// the full `A` is `kron(A4, I3)`.
pub fn a4(p: &PositionGains) -> Matrix4<f64> {
    let (kx, kv, k1) = (p.kx, p.kv, p.k1);
    Matrix4::new(
        0.0,
        1.0,
        0.0,
        0.0, //
        -kx / kv,
        0.0,
        -k1 / kv,
        -k1 / kv, //
        0.0,
        1.0,
        -1.0,
        1.0, //
        0.0,
        1.0,
        -1.0,
        -1.0,
    )
}

/// `kron(a, I3)`.
pub fn kron_i3(a: &Matrix4<f64>) -> DMatrix<f64> {
    DMatrix::from_fn(12, 12, |i, j| {
        if i % 3 == j % 3 {
            a[(i / 3, j / 3)]
        } else {
            0.0
        }
    })
}

/// Coefficients `[1, c1, .., cn]` of `det(s I - A)`, by Faddeev-LeVerrier.
pub fn characteristic_polynomial(a: &Matrix4<f64>) -> [f64; 5] {
    let mut coeffs = [1.0, 0.0, 0.0, 0.0, 0.0];
    let mut m = Matrix4::identity();
    #[allow(clippy::needless_range_loop)] // k is also the degree
    for k in 1..=4 {
        let am = a * m;
        coeffs[k] = -am.trace() / k as f64;
        m = am + Matrix4::identity() * coeffs[k];
    }
    coeffs
}

/// Routh's criterion: all roots of `c0 s^n + .. + cn` in the open left half
/// plane iff the first column of the Routh array is of one sign (no zero).
pub fn routh_hurwitz(coeffs: &[f64]) -> bool {
    let n = coeffs.len();
    let width = n.div_ceil(2);
    let mut rows: Vec<Vec<f64>> = vec![
        (0..width)
            .map(|i| *coeffs.get(2 * i).unwrap_or(&0.0))
            .collect(),
        (0..width)
            .map(|i| *coeffs.get(2 * i + 1).unwrap_or(&0.0))
            .collect(),
    ];
    for r in 2..n {
        let (up, prev) = (&rows[r - 2], &rows[r - 1]);
        if prev[0] == 0.0 {
            return false;
        }
        let next = (0..width)
            .map(|i| {
                let a = up.get(i + 1).copied().unwrap_or(0.0);
                let b = prev.get(i + 1).copied().unwrap_or(0.0);
                (prev[0] * a - up[0] * b) / prev[0]
            })
            .collect();
        rows.push(next);
    }
    let sign = coeffs[0].signum();
    rows.iter().all(|row| row[0] * sign > 0.0)
}

/// Solves `(1/2)(A^T P + P A) = -Q` for symmetric `P` (21) by vectorisation:
/// `(I kron A^T + A^T kron I) vec(P) = -2 vec(Q)`.
pub fn solve_lyapunov(a: &Matrix4<f64>, q: &Matrix4<f64>) -> Option<Matrix4<f64>> {
    let at = a.transpose();
    let big = DMatrix::from_fn(16, 16, |r, c| {
        // vec stacks columns: index = row + 4 col
        let (i, j) = (r % 4, r / 4);
        let (k, l) = (c % 4, c / 4);
        let mut v = 0.0;
        if j == l {
            v += at[(i, k)];
        }
        if i == k {
            v += at[(j, l)];
        }
        v
    });
    let rhs = DVector::from_fn(16, |r, _| -2.0 * q[(r % 4, r / 4)]);
    let x = big.lu().solve(&rhs)?;
    let p = Matrix4::from_fn(|i, j| x[i + 4 * j]);
    Some((p + p.transpose()) * 0.5)
}

/// Largest entry of `|(1/2)(A^T P + P A) + Q|`.
pub fn lyapunov_residual(a: &Matrix4<f64>, p: &Matrix4<f64>, q: &Matrix4<f64>) -> f64 {
    ((a.transpose() * p + p * a) * 0.5 + q).abs().max()
}

/// The coefficients of (49)-(53) for one value of `s3`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Bounds {
    pub s3: f64,
    pub b4: f64,
    pub b5: f64,
    /// (59)-(61)
    pub a_coef: f64,
    pub b_coef: f64,
    pub c_coef: f64,
    /// (62), computed as `2C / (-B + sqrt(B^2 - 4AC))` (same root, no cancellation).
    pub eps2_star: f64,
    /// (63)
    pub eps_star: f64,
    /// Largest eps for which `sigma` (56) is positive definite, by bisection.
    pub eps_star_numeric: f64,
}

/// Everything section 6 computes for one configuration.
#[derive(Debug, Clone, PartialEq)]
pub struct Section6 {
    pub a4: Matrix4<f64>,
    pub char_poly: [f64; 5],
    pub a_hurwitz_routh: bool,
    pub a_spectral_abscissa: f64,
    pub p4: Matrix4<f64>,
    pub lyapunov_residual: f64,
    pub p_eig_min: f64,
    pub p_eig_max: f64,
    /// `lambda_min(Q)`.
    pub a: f64,
    pub k1: f64,
    pub k2: f64,
    pub t_min: f64,
    pub t_max: f64,
    pub c: f64,
    pub s1: f64,
    pub s2: f64,
    pub b1: f64,
    pub b2: f64,
    pub b3: f64,
    pub eps1_star: f64,
    /// As printed: (40) with `sqrt(2)`.
    pub printed: Bounds,
    /// With the corrected (40): `mu <= 2 |Omega^d|`.
    pub corrected: Bounds,
    pub v0_bound: f64,
    pub l_lower_bound: f64,
    /// Largest eps with the continuous hover linearisation Hurwitz.
    pub linear_stability_boundary_eps: Option<f64>,
}

/// `sigma` (56) at `eps`.
pub fn sigma(a: f64, b: [f64; 5], att: &AttitudeGains, eps: f64) -> Matrix6<f64> {
    let [b1, b2, b3, b4, b5] = b;
    let d5 = 2.0 * att.l * att.l1 / eps;
    let d6 = att.l2 / eps;
    Matrix6::new(
        a, 0.0, 0.0, 0.0, -b1, 0.0, //
        0.0, a, 0.0, 0.0, -b2, -b4, //
        0.0, 0.0, a, 0.0, -b3, -b5, //
        0.0, 0.0, 0.0, a, -b1, 0.0, //
        -b1, -b2, -b3, -b1, d5, 0.0, //
        0.0, -b4, -b5, 0.0, 0.0, d6,
    )
}

fn positive_definite(m: &Matrix6<f64>) -> bool {
    nalgebra::Cholesky::new(*m).is_some()
}

/// Largest eps for which `sigma` is positive definite (`sigma` is PD for
/// small eps, and loses it once as eps grows): 0 if it is PD at no eps the
/// search reaches, infinite if at every one, NaN without a finite positive
/// `guess`. (Unbounded, the search halved for ever at gains that make `sigma`
/// never PD: `position.kv = 1e-300` hung `uav-stack analyze`.)
fn sigma_boundary(a: f64, b: [f64; 5], att: &AttitudeGains, guess: f64) -> f64 {
    if !(guess.is_finite() && guess > 0.0) {
        return f64::NAN;
    }
    let pd = |eps: f64| positive_definite(&sigma(a, b, att, eps));
    let (mut lo, mut hi) = (guess * 1e-3, guess * 2.0);
    while !pd(lo) {
        lo *= 0.5;
        if lo < f64::MIN_POSITIVE {
            return 0.0;
        }
    }
    while pd(hi) {
        hi *= 2.0;
        if !hi.is_finite() {
            return f64::INFINITY;
        }
    }
    for _ in 0..200 {
        let mid = 0.5 * (lo + hi);
        if pd(mid) {
            lo = mid;
        } else {
            hi = mid;
        }
        if hi - lo <= f64::EPSILON * hi {
            break;
        }
    }
    lo
}

impl Section6 {
    pub fn compute(
        vehicle: &Vehicle,
        position: &PositionGains,
        attitude: &AttitudeGains,
        analysis: &AnalysisParams,
    ) -> Option<Section6> {
        let PositionGains { kx, kv, k1, .. } = *position;
        let AttitudeGains { l, l1, l2, .. } = *attitude;
        let m = vehicle.mass_kg;
        let g = vehicle.gravity_m_s2;
        let a4 = a4(position);
        let char_poly = characteristic_polynomial(&a4);
        let q = Matrix4::identity();
        let p4 = solve_lyapunov(&a4, &q)?;
        let p_eig = SymmetricEigen::new(p4).eigenvalues;
        let (p_eig_min, p_eig_max) = (p_eig.min(), p_eig.max());
        let a = 1.0; // lambda_min(Q), Q = I
        let t_min = analysis.eps_g;
        let t_max = 2.0 * m * g - analysis.eps_g;
        let c = analysis.eta.sqrt() / 2.0;
        let s1 = 0.5 * p_eig_max * t_max * 2f64.sqrt() / m / c;
        let s2 = l / t_min * m / kv;
        let b1 = s1;
        let b2 = s1 + s2 * (kx + 2.0 * k1);
        let b3 = s1 + 2.0 * s2 * k1;
        let eps1_star = 2.0 * a * l * l1
            / (4.0 * s1 * s1
                + s2 * s2 * (8.0 * k1 * k1 + kx * kx + 4.0 * kx * k1)
                + 2.0 * s1 * s2 * (4.0 * k1 + kx));
        let bounds = |s3: f64| {
            let b4 = s3 * (kx + 2.0 * k1);
            let b5 = 2.0 * s3 * k1;
            let a_coef =
                a * a * s3 * s3 * s1 * s1 * (3.0 * kx * kx + 8.0 * kx * k1 + 16.0 * k1 * k1);
            let b_coef = -a.powi(3)
                * (4.0 * l2 * s1 * s1
                    + 8.0 * l2 * s1 * s2 * k1
                    + 8.0 * l2 * s2 * s2 * k1 * k1
                    + 2.0 * s3 * s3 * l * l1 * kx * kx
                    + 8.0 * s3 * s3 * l * l1 * kx * k1
                    + 16.0 * s3 * s3 * k1 * k1 * l * l1
                    + 2.0 * l2 * s1 * s2 * kx
                    + l2 * s2 * s2 * kx * kx
                    + 4.0 * l2 * s2 * s2 * kx * k1);
            let c_coef = 2.0 * l2 * l * l1 * a.powi(4);
            let disc = b_coef * b_coef - 4.0 * a_coef * c_coef;
            let eps2_star = 2.0 * c_coef / (-b_coef + disc.sqrt());
            let eps_star = eps1_star.min(eps2_star);
            let eps_star_numeric = sigma_boundary(a, [b1, b2, b3, b4, b5], attitude, eps_star);
            Bounds {
                s3,
                b4,
                b5,
                a_coef,
                b_coef,
                c_coef,
                eps2_star,
                eps_star,
                eps_star_numeric,
            }
        };
        let s3 = 2f64.sqrt() * l1 / 4.0 * m / (kv * t_min);
        let k1_const = kx.max(k1);
        let k2_const = p_eig_min;
        let v0_bound =
            k2_const * (g - analysis.eps_g / m).powi(2) / (2.0 * (3.0 * k1_const / kv).powi(2));
        let model = HoverModel {
            position: *position,
            attitude: *attitude,
            vehicle: *vehicle,
        };
        let full_a = crate::analysis::kron_i3(&a4);
        Some(Section6 {
            a4,
            char_poly,
            a_hurwitz_routh: routh_hurwitz(&char_poly),
            a_spectral_abscissa: crate::linear::spectral_abscissa(&full_a),
            p4,
            lyapunov_residual: lyapunov_residual(&a4, &p4, &q),
            p_eig_min,
            p_eig_max,
            a,
            k1: k1_const,
            k2: k2_const,
            t_min,
            t_max,
            c,
            s1,
            s2,
            b1,
            b2,
            b3,
            eps1_star,
            printed: bounds(s3),
            corrected: bounds(s3 * 2f64.sqrt()),
            v0_bound,
            l_lower_bound: v0_bound / (4.0 - analysis.eta),
            linear_stability_boundary_eps: continuous_boundary_eps(&model),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gains() -> AttitudeGains {
        AttitudeGains {
            l: 10.0,
            l1: 5.0,
            l2: 10.0,
            eps: 0.1,
        }
    }

    #[test]
    fn the_sigma_search_ends_where_sigma_is_never_positive_definite_or_the_guess_is_not_a_number() {
        // Infinite coupling terms: sigma is PD at no eps; the search halved for ever.
        let never = [f64::INFINITY; 5];
        assert_eq!(sigma_boundary(1.0, never, &gains(), 1e-3), 0.0);
        for guess in [f64::NAN, f64::INFINITY, 0.0, -1.0] {
            assert!(sigma_boundary(1.0, [1.0; 5], &gains(), guess).is_nan());
        }
        // A finite search still finds its boundary: sigma PD below it, not above.
        let b = [197.343, 257.343, 237.343, 10.6066, 7.0711];
        let e = sigma_boundary(1.0, b, &gains(), 5e-4);
        assert!(e > 0.0 && e.is_finite(), "{e}");
        assert!(positive_definite(&sigma(1.0, b, &gains(), e * 0.999)));
        assert!(!positive_definite(&sigma(1.0, b, &gains(), e * 1.001)));
    }

    #[test]
    fn section_6_of_an_absurdly_small_kv_returns() {
        // `uav-stack analyze` with `position.kv = 1e-300` hung in the sigma search.
        let vehicle = Vehicle {
            mass_kg: 1.0,
            gravity_m_s2: 9.81,
            inertia_kg_m2: nalgebra::Vector3::new(0.0082, 0.0082, 0.0148),
        };
        let position = PositionGains {
            kx: 1.0,
            kv: 1e-300,
            k1: 1.0,
            yaw_rad: 0.0,
        };
        let params = AnalysisParams {
            eta: 0.5,
            eps_g: 0.5,
        };
        if let Some(s) = Section6::compute(&vehicle, &position, &gains(), &params) {
            let e = s.corrected.eps_star_numeric;
            assert!(
                !(e > 0.0 && e.is_finite()),
                "no certificate at such a kv: {e}"
            );
        }
    }
}
