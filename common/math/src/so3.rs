//! SO(3) helpers of the paper's section 2: `hat` (written `(.)x` in the
//! paper), its inverse `vee` (`V(.)`), the antisymmetric and symmetric parts
//! `Pa`, `Ps`, angle-axis coordinates and the exponential map.

use nalgebra::{Matrix3, Rotation3, Vector3};

/// `hat(b) c = b x c` (paper (1)).
pub fn hat(b: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -b.z, b.y, b.z, 0.0, -b.x, -b.y, b.x, 0.0)
}

/// Inverse of [`hat`] on antisymmetric matrices (paper (2)). Reads the
/// antisymmetric part, so `vee(M) = vee(Pa(M))` for any `M`.
pub fn vee(m: &Matrix3<f64>) -> Vector3<f64> {
    Vector3::new(
        0.5 * (m[(2, 1)] - m[(1, 2)]),
        0.5 * (m[(0, 2)] - m[(2, 0)]),
        0.5 * (m[(1, 0)] - m[(0, 1)]),
    )
}

/// Antisymmetric part `(M - M^T) / 2` (paper (3)).
pub fn pa(m: &Matrix3<f64>) -> Matrix3<f64> {
    (m - m.transpose()) * 0.5
}

/// Symmetric part `(M + M^T) / 2` (paper (3)).
pub fn ps(m: &Matrix3<f64>) -> Matrix3<f64> {
    (m + m.transpose()) * 0.5
}

/// Angle-axis coordinates `(gamma, n)` of a rotation, `gamma` in `[0, pi]`.
/// For `gamma = 0` the axis is arbitrary and `e1` is returned.
pub fn angle_axis(r: &Matrix3<f64>) -> (f64, Vector3<f64>) {
    let rot = Rotation3::from_matrix_unchecked(*r);
    match rot.axis_angle() {
        Some((axis, angle)) => (angle, axis.into_inner()),
        None => (0.0, Vector3::x()),
    }
}

/// Rotation angle in `[0, pi]`, from the trace (identity (7)), clamped against
/// rounding.
pub fn angle(r: &Matrix3<f64>) -> f64 {
    ((r.trace() - 1.0) * 0.5).clamp(-1.0, 1.0).acos()
}

/// Exponential map `so(3) -> SO(3)`: `exp(hat(theta))`, the rotation by
/// `|theta|` about `theta / |theta|` (Rodrigues, through nalgebra).
pub fn exp(theta: &Vector3<f64>) -> Matrix3<f64> {
    Rotation3::new(*theta).into_inner()
}

/// Projects a nearly orthonormal matrix back onto SO(3) with one Newton step
/// of the polar decomposition, `R (3 I - R^T R) / 2`. Converges
/// quadratically, so applied after every integration step it keeps
/// `|R^T R - I|` at rounding level instead of letting it accumulate.
pub fn reorthonormalize(r: &Matrix3<f64>) -> Matrix3<f64> {
    r * (Matrix3::identity() * 3.0 - r.transpose() * r) * 0.5
}

/// Largest entry of `|R^T R - I|`.
pub fn orthonormality_error(r: &Matrix3<f64>) -> f64 {
    (r.transpose() * r - Matrix3::identity()).abs().max()
}

/// Angle in degrees between the thrust axis `R e3` and `e3`.
pub fn tilt_deg(r: &Matrix3<f64>) -> f64 {
    r[(2, 2)].clamp(-1.0, 1.0).acos().to_degrees()
}

/// Row-major copy of a 3x3 matrix (the wire and CSV layout).
pub fn to_row_major(m: &Matrix3<f64>) -> [f64; 9] {
    [
        m[(0, 0)],
        m[(0, 1)],
        m[(0, 2)],
        m[(1, 0)],
        m[(1, 1)],
        m[(1, 2)],
        m[(2, 0)],
        m[(2, 1)],
        m[(2, 2)],
    ]
}

/// Inverse of [`to_row_major`].
pub fn from_row_major(a: &[f64; 9]) -> Matrix3<f64> {
    Matrix3::from_row_slice(a)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A small deterministic generator, so the identities are checked on many
    /// matrices without a dependency.
    struct Lcg(u64);
    impl Lcg {
        fn uniform(&mut self) -> f64 {
            self.0 = self
                .0
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((self.0 >> 11) as f64) / ((1u64 << 53) as f64) * 2.0 - 1.0
        }
        fn vector(&mut self, scale: f64) -> Vector3<f64> {
            Vector3::new(self.uniform(), self.uniform(), self.uniform()) * scale
        }
        fn matrix(&mut self) -> Matrix3<f64> {
            Matrix3::from_fn(|_, _| self.uniform() * 3.0)
        }
        fn rotation(&mut self) -> Matrix3<f64> {
            // Angles up to just below pi, axes everywhere.
            let axis = self.vector(1.0).normalize();
            let gamma = (self.uniform() * 0.5 + 0.5) * 3.1;
            exp(&(axis * gamma))
        }
    }

    const N: usize = 500;

    #[test]
    fn hat_and_vee_are_inverse() {
        let mut g = Lcg(1);
        for _ in 0..N {
            let b = g.vector(5.0);
            assert!((vee(&hat(&b)) - b).norm() < 1e-15);
            let m = g.matrix();
            let a = pa(&m);
            assert!((hat(&vee(&a)) - a).norm() < 1e-14);
        }
    }

    #[test]
    fn hat_is_the_cross_product() {
        let mut g = Lcg(2);
        for _ in 0..N {
            let (b, c) = (g.vector(2.0), g.vector(2.0));
            assert!((hat(&b) * c - b.cross(&c)).norm() < 1e-14);
        }
    }

    #[test]
    fn identity_4_trace_of_pa_times_ps_is_zero() {
        let mut g = Lcg(3);
        for _ in 0..N {
            let m = g.matrix();
            assert!((pa(&m) * ps(&m)).trace().abs() < 1e-12);
        }
    }

    #[test]
    fn identity_5_half_trace_of_hat_b_m() {
        let mut g = Lcg(4);
        for _ in 0..N {
            let (b, m) = (g.vector(2.0), g.matrix());
            let lhs = 0.5 * (hat(&b) * m).trace();
            let rhs = -b.dot(&vee(&pa(&m)));
            assert!((lhs - rhs).abs() < 1e-12, "{lhs} vs {rhs}");
        }
    }

    #[test]
    fn identity_6_half_trace_of_a_transpose_a() {
        let mut g = Lcg(5);
        for _ in 0..N {
            let a = pa(&g.matrix());
            let lhs = 0.5 * (a.transpose() * a).trace();
            assert!((lhs - vee(&a).norm_squared()).abs() < 1e-12);
        }
    }

    #[test]
    fn identity_7_trace_of_i_minus_r() {
        let mut g = Lcg(6);
        for _ in 0..N {
            let r = g.rotation();
            let (gamma, _) = angle_axis(&r);
            let lhs = (Matrix3::identity() - r).trace();
            assert!((lhs - 2.0 * (1.0 - gamma.cos())).abs() < 1e-12);
        }
    }

    #[test]
    fn identity_8_norm_of_vee_pa_r() {
        let mut g = Lcg(7);
        for _ in 0..N {
            let r = g.rotation();
            let (gamma, _) = angle_axis(&r);
            let lhs = vee(&pa(&r)).norm();
            let rhs = (gamma / 2.0).cos() * (Matrix3::identity() - r).trace().sqrt();
            assert!((lhs - rhs).abs() < 1e-12, "{lhs} vs {rhs}");
        }
    }

    #[test]
    fn exp_matches_angle_axis_and_is_orthonormal() {
        let mut g = Lcg(8);
        for _ in 0..N {
            let axis = g.vector(1.0).normalize();
            let gamma = (g.uniform() * 0.5 + 0.5) * 3.0;
            let r = exp(&(axis * gamma));
            assert!(orthonormality_error(&r) < 1e-14);
            assert!((r.determinant() - 1.0).abs() < 1e-14);
            let (gamma2, axis2) = angle_axis(&r);
            assert!((gamma - gamma2).abs() < 1e-12);
            assert!((axis - axis2).norm() < 1e-10);
            assert!((angle(&r) - gamma).abs() < 1e-7);
        }
    }

    #[test]
    fn reorthonormalize_repairs_a_perturbed_rotation() {
        let mut g = Lcg(9);
        let r = g.rotation() + Matrix3::from_fn(|_, _| 1e-7 * g.uniform());
        let fixed = reorthonormalize(&r);
        assert!(orthonormality_error(&fixed) < 1e-13);
        assert!((fixed - r).norm() < 1e-6);
    }

    #[test]
    fn row_major_round_trips() {
        let m = Matrix3::new(1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0);
        assert_eq!(
            to_row_major(&m),
            [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0]
        );
        assert_eq!(from_row_major(&to_row_major(&m)), m);
    }
}
