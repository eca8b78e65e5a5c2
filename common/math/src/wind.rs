//! Wind: the air moves at a mean velocity plus turbulence, and the body
//! feels a linear drag force from its velocity relative to the air,
//! `F = c (v_air - v)`.
//!
//! The turbulence is a first-order filtered white noise per axis (an
//! Ornstein-Uhlenbeck process) with standard deviation `gust_m_s` and time
//! constant `gust_tau_s`, advanced exactly at every physics tick:
//! `g(k+1) = a g(k) + sigma sqrt(1 - a^2) n(k)`, `a = exp(-h / tau)`, with
//! `n(k)` drawn from the seed and the tick. It starts from a draw of its
//! stationary distribution. Its state `g` travels in the plant's saved
//! state, so a restarted plant continues the same gusts.

use nalgebra::Vector3;

use crate::lanes;
use crate::noise::Noise;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Wind {
    pub mean_m_s: Vector3<f64>,
    pub gust_m_s: f64,
    pub gust_tau_s: f64,
    /// Linear drag coefficient `c` (N per m/s of air-relative velocity).
    pub drag_n_s_m: f64,
    pub noise: Noise,
}

impl Wind {
    /// The turbulence at tick 0.
    pub fn initial_gust(&self) -> Vector3<f64> {
        self.noise.gaussian3(0, lanes::GUST_START) * self.gust_m_s
    }

    /// The turbulence one physics step of `dt_s` after tick `tick`.
    pub fn next_gust(&self, gust: &Vector3<f64>, tick: u64, dt_s: f64) -> Vector3<f64> {
        if self.gust_m_s == 0.0 {
            return Vector3::zeros();
        }
        let a = (-dt_s / self.gust_tau_s).exp();
        gust * a + self.noise.gaussian3(tick, lanes::GUST) * (self.gust_m_s * (1.0 - a * a).sqrt())
    }

    /// The air's velocity with turbulence `gust`.
    pub fn air_m_s(&self, gust: &Vector3<f64>) -> Vector3<f64> {
        self.mean_m_s + gust
    }

    /// The steady position offset the position law (15) settles at in a
    /// steady wind, hovering: with no integral action the thrust balances
    /// the drag at `(m kx / kv) e = F`, so `e = kv F / (m kx)` with
    /// `F = c v_mean`.
    pub fn steady_offset_m(&self, mass_kg: f64, kx: f64, kv: f64) -> Vector3<f64> {
        self.mean_m_s * (self.drag_n_s_m * kv / (mass_kg * kx))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn turbulence_has_its_variance_and_correlation_time() {
        let wind = Wind {
            mean_m_s: Vector3::zeros(),
            gust_m_s: 2.0,
            gust_tau_s: 0.5,
            drag_n_s_m: 0.1,
            noise: Noise::new(9),
        };
        let dt = 1e-3;
        let lag = 500; // one time constant
        let n = 400_000;
        let mut g = wind.initial_gust();
        let mut xs = Vec::with_capacity(n);
        for k in 0..n as u64 {
            xs.push(g.x);
            g = wind.next_gust(&g, k, dt);
        }
        let var = xs.iter().map(|x| x * x).sum::<f64>() / n as f64;
        let cov = xs.windows(lag + 1).map(|w| w[0] * w[lag]).sum::<f64>() / (n - lag) as f64;
        // 400 s of a 0.5 s process: about 400 independent samples, so the
        // variance is known to ~7 %: the bounds are three of that.
        assert!((var / 4.0 - 1.0).abs() < 0.2, "variance {var}");
        let rho = cov / var;
        assert!(
            (rho - (-1.0f64).exp()).abs() < 0.1,
            "autocorrelation at tau: {rho}"
        );
    }

    #[test]
    fn no_gust_is_no_turbulence() {
        let wind = Wind {
            mean_m_s: Vector3::new(3.0, 0.0, 0.0),
            gust_m_s: 0.0,
            gust_tau_s: 1.0,
            drag_n_s_m: 0.2,
            noise: Noise::new(1),
        };
        assert_eq!(wind.initial_gust(), Vector3::zeros());
        assert_eq!(wind.next_gust(&Vector3::zeros(), 5, 1e-3), Vector3::zeros());
        let offset = wind.steady_offset_m(1.0, 1.0, 1.0);
        assert!(
            (offset - Vector3::new(0.6, 0.0, 0.0)).norm() < 1e-15,
            "{offset}"
        );
    }
}
