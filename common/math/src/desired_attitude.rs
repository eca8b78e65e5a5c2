//! The desired attitude `R^d` from the thrust vector and a fixed yaw
//! (footnote 2): `b3 = R^d e3` is the direction of the position law's
//! output, `c = (cos psi_d, sin psi_d, 0)`, `b1 = normalize(c - (c.b3) b3)`,
//! `b2 = b3 x b1`, `R^d = [b1 b2 b3]`.

use nalgebra::{Matrix3, Vector3};

/// Below this the heading direction `c` is (nearly) parallel to the thrust
/// axis and `b1` is taken from the body y heading instead.
const DEGENERATE_NORM: f64 = 1e-9;

/// `R^d` with `R^d e3 = b3` (unit) and heading `yaw_rad`.
pub fn desired_rotation(b3: &Vector3<f64>, yaw_rad: f64) -> Matrix3<f64> {
    let c = Vector3::new(yaw_rad.cos(), yaw_rad.sin(), 0.0);
    let mut b1 = c - b3 * c.dot(b3);
    if b1.norm() < DEGENERATE_NORM {
        // Thrust axis horizontal along the heading: use the heading rotated
        // by 90 degrees, which is then perpendicular to b3.
        let c_perp = Vector3::new(-yaw_rad.sin(), yaw_rad.cos(), 0.0);
        b1 = b3.cross(&c_perp);
    }
    let b1 = b1.normalize();
    let b2 = b3.cross(&b1);
    Matrix3::from_columns(&[b1, b2, *b3])
}

/// Splits the thrust vector `N = T R^d e3` into `T = |N|` and `R^d` (12).
/// A zero vector (no thrust asked) keeps the thrust axis at `e3`.
pub fn thrust_and_attitude(n: &Vector3<f64>, yaw_rad: f64) -> (f64, Matrix3<f64>) {
    let thrust = n.norm();
    let b3 = if thrust > 0.0 {
        n / thrust
    } else {
        Vector3::z()
    };
    (thrust, desired_rotation(&b3, yaw_rad))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::so3::orthonormality_error;

    #[test]
    fn desired_rotation_is_a_rotation_with_the_asked_thrust_axis() {
        for (i, yaw) in [0.0, 0.7, -2.5, 3.1].iter().enumerate() {
            let b3 = Vector3::new(0.3 * i as f64, -0.2, 1.0).normalize();
            let rd = desired_rotation(&b3, *yaw);
            assert!(orthonormality_error(&rd) < 1e-15);
            assert!((rd.determinant() - 1.0).abs() < 1e-14);
            assert!((rd * Vector3::z() - b3).norm() < 1e-15);
        }
    }

    #[test]
    fn level_thrust_gives_the_pure_yaw_rotation() {
        let rd = desired_rotation(&Vector3::z(), 0.4);
        let expected = crate::so3::exp(&Vector3::new(0.0, 0.0, 0.4));
        assert!((rd - expected).norm() < 1e-15);
    }

    #[test]
    fn horizontal_thrust_along_the_heading_is_still_defined() {
        let rd = desired_rotation(&Vector3::x(), 0.0);
        assert!(orthonormality_error(&rd) < 1e-15);
        assert!((rd * Vector3::z() - Vector3::x()).norm() < 1e-15);
    }
}
