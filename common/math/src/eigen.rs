//! Eigenvalues that always come back. nalgebra's `complex_eigenvalues` iterates its Schur
//! decomposition until it converges, without bound, and on a matrix with an infinite or NaN
//! entry it never does: the monodromy of a loop so unstable that one hyperperiod's product
//! overflows (eps = 1e-4 at a 10 Hz position loop) hung the preflight of every flight. Here a
//! matrix that is not finite has no eigenvalues, the iteration is bounded, and the matrix is
//! first scaled by a power of two (exact: the eigenvalues scale back to the same bits) so that
//! no intermediate square overflows on a finite matrix with huge entries.

use nalgebra::{Complex, DMatrix, Schur};

/// Sweeps of the QR iteration allowed per row: LAPACK's `dhseqr` allows 30 per eigenvalue,
/// and a convergent iteration takes two to four.
const SWEEPS_PER_ROW: usize = 100;

/// Why a matrix has no eigenvalues here.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NoEigenvalues {
    /// An entry is infinite or NaN.
    NotFinite,
    /// The Schur iteration did not converge within its bound.
    NotConverged,
}

/// The eigenvalues of square `m`, in the order of its Schur form.
pub fn eigenvalues(m: &DMatrix<f64>) -> Result<Vec<Complex<f64>>, NoEigenvalues> {
    if m.iter().any(|x| !x.is_finite()) {
        return Err(NoEigenvalues::NotFinite);
    }
    let largest = m.iter().fold(0.0_f64, |a, x| a.max(x.abs()));
    if largest == 0.0 {
        return Ok(vec![Complex::new(0.0, 0.0); m.nrows()]);
    }
    let e = scale_exponent(largest);
    let (down, up) = (2f64.powi(-e), 2f64.powi(e));
    let schur = Schur::try_new(m * down, f64::EPSILON, SWEEPS_PER_ROW * m.nrows().max(1))
        .ok_or(NoEigenvalues::NotConverged)?;
    Ok(schur.complex_eigenvalues().iter().map(|z| z * up).collect())
}

/// `e` with `largest` in [2^(e-1), 2^e), so that `m * 2^-e` has entries at most 1, kept in
/// [-1022, 1023] where `2^e` and `2^-e` are both finite: unbounded, a largest entry at 2^1023
/// or past (a product that nearly overflowed) made `2^e` infinite, a subnormal one `2^-e`, and
/// every eigenvalue came back NaN. At those ends the scaled entries stay below 2.
fn scale_exponent(largest: f64) -> i32 {
    (largest.log2().floor() as i32 + 1).clamp(f64::MIN_EXP - 1, f64::MAX_EXP - 1)
}

/// The spectral radius of square `m`: infinite if an entry is not finite (the product it came
/// from overflowed: it grows without bound), NaN if the iteration did not converge.
pub fn spectral_radius(m: &DMatrix<f64>) -> f64 {
    match eigenvalues(m) {
        Ok(zs) => largest(zs.iter().map(|z| z.norm())),
        Err(NoEigenvalues::NotFinite) => f64::INFINITY,
        Err(NoEigenvalues::NotConverged) => f64::NAN,
    }
}

/// The largest of spectral radii (0 of none), NaN if one is NaN (`f64::max` would drop it).
pub fn largest(radii: impl IntoIterator<Item = f64>) -> f64 {
    radii.into_iter().fold(0.0, |a: f64, b| {
        if a.is_nan() || b.is_nan() {
            f64::NAN
        } else {
            a.max(b)
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A rotation by `a` scaled by `r`, in a block-diagonal matrix beside `d`: eigenvalues
    /// `r e^{±ia}` and `d`.
    fn rotation_and(r: f64, a: f64, d: f64) -> DMatrix<f64> {
        DMatrix::from_row_slice(
            3,
            3,
            &[
                r * a.cos(),
                -r * a.sin(),
                0.0,
                r * a.sin(),
                r * a.cos(),
                0.0,
                0.0,
                0.0,
                d,
            ],
        )
    }

    #[test]
    fn a_matrix_with_an_infinite_or_nan_entry_has_none_and_an_infinite_radius() {
        for bad in [f64::INFINITY, f64::NEG_INFINITY, f64::NAN] {
            let mut m = rotation_and(2.0, 0.3, 0.5);
            m[(1, 2)] = bad;
            assert_eq!(eigenvalues(&m), Err(NoEigenvalues::NotFinite));
            assert_eq!(spectral_radius(&m), f64::INFINITY);
        }
    }

    #[test]
    fn the_eigenvalues_are_those_of_the_matrix_at_any_scale() {
        // Known eigenvalues 2e^{±0.3i} and 0.5, and the same matrix times 1e200 (its squares
        // overflow) and times 1e-200.
        for scale in [1.0, 1e200, 1e-200] {
            let m = rotation_and(2.0 * scale, 0.3, 0.5 * scale);
            let mut zs = eigenvalues(&m).unwrap();
            zs.sort_by(|a, b| a.im.total_cmp(&b.im));
            let want = [
                Complex::from_polar(2.0 * scale, -0.3),
                Complex::new(0.5 * scale, 0.0),
                Complex::from_polar(2.0 * scale, 0.3),
            ];
            for (z, w) in zs.iter().zip(want) {
                assert!((z - w).norm() <= 1e-14 * scale, "{scale}: {z} against {w}");
            }
            assert!((spectral_radius(&m) - 2.0 * scale).abs() <= 1e-14 * scale);
        }
        assert_eq!(spectral_radius(&DMatrix::zeros(4, 4)), 0.0);
    }

    #[test]
    fn the_eigenvalues_are_those_of_the_matrix_at_the_ends_of_the_range() {
        // A largest entry past 2^1023 (2^1024 overflows) and subnormal ones (2^1060 does):
        // with the power of two unbounded, every eigenvalue came back NaN and the radius 0.
        let big = rotation_and(1.5e308, 0.3, 0.5e308);
        assert!((spectral_radius(&big) - 1.5e308).abs() <= 1e-14 * 1.5e308);
        let tiny = DMatrix::from_diagonal(&nalgebra::DVector::from_vec(vec![4e-320, 1e-321]));
        let mut zs = eigenvalues(&tiny).unwrap();
        zs.sort_by(|a, b| a.re.total_cmp(&b.re));
        assert_eq!(zs, [Complex::new(1e-321, 0.0), Complex::new(4e-320, 0.0)]);
        assert_eq!(spectral_radius(&tiny), 4e-320);
    }

    #[test]
    fn the_power_of_two_scaling_leaves_every_bit_of_nalgebras_eigenvalues() {
        let m = DMatrix::from_fn(9, 9, |i, j| {
            ((i * 7 + j * 3) % 11) as f64 - 4.5 + 0.1 * j as f64
        });
        let ours = eigenvalues(&(&m * 1000.0)).unwrap();
        let theirs = (&m * 1000.0).complex_eigenvalues();
        assert_eq!(ours.len(), theirs.len());
        for (a, b) in ours.iter().zip(theirs.iter()) {
            assert_eq!(
                (a.re.to_bits(), a.im.to_bits()),
                (b.re.to_bits(), b.im.to_bits())
            );
        }
    }
}
