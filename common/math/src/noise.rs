//! A counter-based random generator: every draw is a pure function of a
//! seed, a physics tick and a lane (which quantity, which axis), so the
//! single-process simulation and the multi-process plant draw the same
//! numbers at the same tick, and a restarted plant continues the same
//! sequence without keeping any generator state.

/// The splitmix64 finaliser: a bijective mix of 64 bits.
fn mix(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The draws of one seed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Noise {
    seed: u64,
}

impl Noise {
    pub fn new(seed: u64) -> Self {
        Self { seed }
    }

    /// 64 random bits for `(tick, lane)`.
    pub fn bits(&self, tick: u64, lane: u64) -> u64 {
        let keyed = mix(self.seed ^ mix(lane.wrapping_add(1).wrapping_mul(0x9E37_79B9_7F4A_7C15)));
        mix(keyed ^ tick.wrapping_mul(0xD1B5_4A32_D192_ED03))
    }

    /// Uniform in the open interval (0, 1).
    pub fn uniform(&self, tick: u64, lane: u64) -> f64 {
        ((self.bits(tick, lane) >> 11) as f64 + 0.5) / (1u64 << 53) as f64
    }

    /// Standard normal (Box-Muller on the lanes `2 lane` and `2 lane + 1`).
    pub fn gaussian(&self, tick: u64, lane: u64) -> f64 {
        let u1 = self.uniform(tick, 2 * lane);
        let u2 = self.uniform(tick, 2 * lane + 1);
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }

    /// Three independent standard normals on lanes `lane .. lane + 3`.
    pub fn gaussian3(&self, tick: u64, lane: u64) -> nalgebra::Vector3<f64> {
        nalgebra::Vector3::new(
            self.gaussian(tick, lane),
            self.gaussian(tick, lane + 1),
            self.gaussian(tick, lane + 2),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn draws_are_a_function_of_seed_tick_and_lane() {
        let n = Noise::new(7);
        assert_eq!(n.bits(10, 2), Noise::new(7).bits(10, 2));
        assert_ne!(n.bits(10, 2), n.bits(11, 2));
        assert_ne!(n.bits(10, 2), n.bits(10, 3));
        assert_ne!(n.bits(10, 2), Noise::new(8).bits(10, 2));
    }

    #[test]
    fn gaussian_moments_over_many_draws() {
        // 200 000 draws: the standard error of the mean is 0.0022, of the
        // variance 0.0032; the bounds are about five of them.
        let n = Noise::new(42);
        let xs: Vec<f64> = (0..200_000).map(|k| n.gaussian(k, 3)).collect();
        let mean = xs.iter().sum::<f64>() / xs.len() as f64;
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / xs.len() as f64;
        let kurt =
            xs.iter().map(|x| (x - mean).powi(4)).sum::<f64>() / xs.len() as f64 / var.powi(2);
        assert!(mean.abs() < 0.012, "{mean}");
        assert!((var - 1.0).abs() < 0.016, "{var}");
        assert!((kurt - 3.0).abs() < 0.06, "{kurt}");
        // Neighbouring ticks and lanes are uncorrelated.
        let lag: f64 = xs.windows(2).map(|w| w[0] * w[1]).sum::<f64>() / xs.len() as f64;
        assert!(lag.abs() < 0.012, "{lag}");
        let other: f64 = (0..200_000)
            .map(|k| n.gaussian(k, 3) * n.gaussian(k, 4))
            .sum::<f64>()
            / 2e5;
        assert!(other.abs() < 0.012, "{other}");
    }

    #[test]
    fn uniform_stays_inside_the_open_interval_and_is_flat() {
        let n = Noise::new(1);
        let mut bins = [0u32; 10];
        for k in 0..100_000 {
            let u = n.uniform(k, 0);
            assert!(u > 0.0 && u < 1.0);
            bins[(u * 10.0) as usize] += 1;
        }
        // 10 000 expected per bin, standard deviation 95.
        assert!(
            bins.iter().all(|&b| (9_500..=10_500).contains(&b)),
            "{bins:?}"
        );
    }
}
