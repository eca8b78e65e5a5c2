//! What the sensors report: the IMU's attitude with a small random rotation
//! `R exp(hat(n))`, `n ~ N(0, sigma_att^2 I)` (body frame), and its gyro
//! with a constant bias and white noise; the camera's position with white
//! noise, and dropped samples (each independently, with a probability).
//! Every draw comes from the seed and the physics tick of the sample, so
//! the same flight senses the same noise in every process and every run.

use nalgebra::{Matrix3, Vector3};

use crate::lanes;
use crate::noise::Noise;
use crate::plant::RigidBodyState;
use crate::so3::exp;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sensors {
    pub gyro_noise_rad_s: f64,
    pub gyro_bias_rad_s: Vector3<f64>,
    pub attitude_noise_rad: f64,
    pub camera_noise_m: f64,
    /// Probability that a camera sample is lost.
    pub camera_dropout: f64,
    pub noise: Noise,
}

impl Sensors {
    /// The IMU sample of tick `tick`: attitude and body rate.
    pub fn imu(&self, s: &RigidBodyState, tick: u64) -> (Matrix3<f64>, Vector3<f64>) {
        let r = if self.attitude_noise_rad == 0.0 {
            s.r
        } else {
            s.r * exp(&(self.noise.gaussian3(tick, lanes::ATTITUDE) * self.attitude_noise_rad))
        };
        let omega = s.omega_rad_s
            + self.gyro_bias_rad_s
            + self.noise.gaussian3(tick, lanes::GYRO) * self.gyro_noise_rad_s;
        (r, omega)
    }

    /// Whether the camera sample of tick `tick` is lost.
    pub fn camera_dropped(&self, tick: u64) -> bool {
        self.camera_dropout > 0.0 && self.noise.uniform(tick, lanes::DROPOUT) < self.camera_dropout
    }

    /// The camera sample of tick `tick`, or `None` if it is lost.
    pub fn camera(&self, s: &RigidBodyState, tick: u64) -> Option<Vector3<f64>> {
        (!self.camera_dropped(tick))
            .then(|| s.pos_m + self.noise.gaussian3(tick, lanes::CAMERA) * self.camera_noise_m)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn noisy() -> Sensors {
        Sensors {
            gyro_noise_rad_s: 0.02,
            gyro_bias_rad_s: Vector3::new(0.01, -0.005, 0.0),
            attitude_noise_rad: 0.01,
            camera_noise_m: 0.05,
            camera_dropout: 0.2,
            noise: Noise::new(5),
        }
    }

    fn still() -> RigidBodyState {
        RigidBodyState {
            pos_m: Vector3::new(1.0, 2.0, -3.0),
            vel_m_s: Vector3::zeros(),
            r: exp(&Vector3::new(0.1, -0.2, 0.3)),
            omega_rad_s: Vector3::new(0.5, 0.0, -0.5),
        }
    }

    /// Mean and standard deviation of each component over `n` samples.
    fn moments(xs: &[Vector3<f64>]) -> (Vector3<f64>, Vector3<f64>) {
        let n = xs.len() as f64;
        let mean = xs.iter().sum::<Vector3<f64>>() / n;
        let var = xs
            .iter()
            .map(|x| (x - mean).component_mul(&(x - mean)))
            .sum::<Vector3<f64>>()
            / n;
        (mean, var.map(f64::sqrt))
    }

    #[test]
    fn noise_statistics_over_many_samples() {
        let (s, st) = (noisy(), still());
        let n = 100_000u64;
        let gyro: Vec<_> = (0..n).map(|k| s.imu(&st, k).1 - st.omega_rad_s).collect();
        let (mean, sd) = moments(&gyro);
        // Standard error of the mean 6e-5; of the deviation 4.5e-5.
        assert!((mean - s.gyro_bias_rad_s).norm() < 5e-4, "{mean}");
        assert!((sd - Vector3::repeat(0.02)).abs().max() < 4e-4, "{sd}");
        let att: Vec<_> = (0..n)
            .map(|k| {
                let (angle, axis) = crate::so3::angle_axis(&(st.r.transpose() * s.imu(&st, k).0));
                axis * angle
            })
            .collect();
        let (mean, sd) = moments(&att);
        assert!(
            mean.norm() < 3e-4 && (sd - Vector3::repeat(0.01)).abs().max() < 2e-4,
            "{sd}"
        );
        let cams: Vec<_> = (0..n).filter_map(|k| s.camera(&st, k)).collect();
        let kept = cams.len() as f64 / n as f64;
        // 80 % kept; standard error 0.13 %.
        assert!((kept - 0.8).abs() < 0.007, "{kept}");
        let (mean, sd) = moments(&cams);
        assert!(
            (mean - st.pos_m).norm() < 1.5e-3 && (sd - Vector3::repeat(0.05)).abs().max() < 1e-3
        );
    }

    #[test]
    fn perfect_sensors_report_the_truth() {
        let perfect = Sensors {
            gyro_noise_rad_s: 0.0,
            gyro_bias_rad_s: Vector3::zeros(),
            attitude_noise_rad: 0.0,
            camera_noise_m: 0.0,
            camera_dropout: 0.0,
            noise: Noise::new(1),
        };
        let st = still();
        assert_eq!(perfect.imu(&st, 3), (st.r, st.omega_rad_s));
        assert_eq!(perfect.camera(&st, 3), Some(st.pos_m));
    }
}
