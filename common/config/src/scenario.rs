//! The scenario sections: what a flight adds to the paper's (a mission,
//! wind, sensor noise, actuator limits, a ground). All are off by default,
//! so the default flight is exactly the paper's. A section written in the
//! file is on unless it says `enabled = false`; `[mission]` is on when it
//! has waypoints.

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};
use uav_math::actuators::Actuators;
use uav_math::ground::Ground;
use uav_math::mission::{Mission, Waypoint};
use uav_math::noise::Noise;
use uav_math::sensors::Sensors;
use uav_math::wind::Wind;
use uav_math::world::Scenario;

use crate::{Config, ConfigError};

/// The set point moves from the origin through the waypoints.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MissionSection {
    /// `[x, y, z, hold_s]` each: inertial frame (z down), then how long the
    /// set point holds it.
    pub waypoints: Vec<[f64; 4]>,
    /// Peak speed of each segment (reached mid-segment; the mean speed of a
    /// segment is 1/1.875 of it).
    pub speed_m_s: f64,
    /// Feed the reference's acceleration forward in law (15).
    pub feed_forward: bool,
}

impl Default for MissionSection {
    fn default() -> Self {
        Self {
            waypoints: Vec::new(),
            speed_m_s: 1.0,
            feed_forward: true,
        }
    }
}

/// Mean wind and turbulence; linear drag.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct WindSection {
    pub enabled: bool,
    /// Mean air velocity, inertial frame.
    pub mean_m_s: [f64; 3],
    /// Standard deviation of the turbulence, per axis.
    pub gust_m_s: f64,
    /// Its correlation time (first-order filter).
    pub gust_tau_s: f64,
    /// Drag force per m/s of velocity relative to the air.
    pub drag_n_s_m: f64,
    pub seed: u64,
}

impl Default for WindSection {
    fn default() -> Self {
        Self {
            enabled: false,
            mean_m_s: [0.0; 3],
            gust_m_s: 0.0,
            gust_tau_s: 1.0,
            drag_n_s_m: 0.1,
            seed: 1,
        }
    }
}

/// What the IMU and the camera report.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SensorsSection {
    pub enabled: bool,
    /// White noise on each gyro axis (standard deviation per sample).
    pub gyro_noise_rad_s: f64,
    /// Constant gyro bias, body axes.
    pub gyro_bias_rad_s: [f64; 3],
    /// Attitude measurement noise: a random rotation of this standard
    /// deviation per axis.
    pub attitude_noise_rad: f64,
    /// White noise on each camera position axis.
    pub camera_noise_m: f64,
    /// Probability that a camera sample is lost (0 <= p < 1).
    pub camera_dropout: f64,
    pub seed: u64,
}

impl Default for SensorsSection {
    fn default() -> Self {
        Self {
            enabled: false,
            gyro_noise_rad_s: 0.0,
            gyro_bias_rad_s: [0.0; 3],
            attitude_noise_rad: 0.0,
            camera_noise_m: 0.0,
            camera_dropout: 0.0,
            seed: 1,
        }
    }
}

/// Saturation and a first-order lag between the command and what acts.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ActuatorsSection {
    pub enabled: bool,
    /// `[min, max]` thrust.
    pub thrust_limit_n: [f64; 2],
    /// Largest torque magnitude per body axis.
    pub torque_limit_nm: [f64; 3],
    /// Motor time constant; 0 is no lag.
    pub motor_time_constant_ms: f64,
}

impl Default for ActuatorsSection {
    fn default() -> Self {
        Self {
            enabled: false,
            thrust_limit_n: [0.0, 20.0],
            torque_limit_nm: [1.0, 1.0, 0.5],
            motor_time_constant_ms: 20.0,
        }
    }
}

/// A flat ground at `z = z_m` (z down: 6.0 is 6 m below the origin).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GroundSection {
    pub enabled: bool,
    pub z_m: f64,
    /// Touching the ground descending faster than this is a crash.
    pub touchdown_speed_m_s: f64,
}

impl Default for GroundSection {
    fn default() -> Self {
        Self {
            enabled: false,
            z_m: 5.0,
            touchdown_speed_m_s: 1.0,
        }
    }
}

/// The sections that `enabled` switches.
pub const SWITCHED: [&str; 4] = ["wind", "sensors", "actuators", "ground"];

fn rule(key: &str, value: impl std::fmt::Display, what: &str) -> ConfigError {
    ConfigError::new(key, value, what)
}

fn nonnegative(key: &str, v: f64) -> Result<(), ConfigError> {
    if v.is_finite() && v >= 0.0 {
        Ok(())
    } else {
        Err(rule(key, v, "must be a finite number >= 0"))
    }
}

fn positive(key: &str, v: f64) -> Result<(), ConfigError> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(rule(key, v, "must be a finite number > 0"))
    }
}

impl Config {
    /// The rules of the scenario sections.
    pub(crate) fn validate_scenario(&self) -> Result<(), ConfigError> {
        let m = &self.mission;
        positive("mission.speed_m_s", m.speed_m_s)?;
        for (i, w) in m.waypoints.iter().enumerate() {
            let key = format!("mission.waypoints[{i}]");
            let shown = format!("{w:?}");
            if w.iter().any(|x| !x.is_finite()) {
                return Err(rule(&key, shown, "must be finite"));
            }
            if w[3] < 0.0 {
                return Err(rule(
                    &key,
                    shown,
                    "its hold_s (the 4th number) must be >= 0",
                ));
            }
            let r = Vector3::new(w[0], w[1], w[2]).norm();
            if r > uav_math::envelope::MAX_POSITION_M / 2.0 {
                return Err(rule(
                    &key,
                    shown,
                    &format!(
                        "must be within {} m of the origin (half the sane envelope)",
                        uav_math::envelope::MAX_POSITION_M / 2.0
                    ),
                ));
            }
            if self.ground.enabled && w[2] >= self.ground.z_m {
                return Err(rule(
                    &key,
                    shown,
                    &format!(
                        "must be above the ground (z < ground.z_m = {})",
                        self.ground.z_m
                    ),
                ));
            }
        }
        let w = &self.wind;
        if w.enabled {
            for (k, x) in w.mean_m_s.iter().enumerate() {
                if !x.is_finite() {
                    return Err(rule(&format!("wind.mean_m_s[{k}]"), x, "must be finite"));
                }
            }
            nonnegative("wind.gust_m_s", w.gust_m_s)?;
            positive("wind.gust_tau_s", w.gust_tau_s)?;
            positive("wind.drag_n_s_m", w.drag_n_s_m)?;
        }
        let s = &self.sensors;
        if s.enabled {
            nonnegative("sensors.gyro_noise_rad_s", s.gyro_noise_rad_s)?;
            for (k, x) in s.gyro_bias_rad_s.iter().enumerate() {
                if !x.is_finite() {
                    return Err(rule(
                        &format!("sensors.gyro_bias_rad_s[{k}]"),
                        x,
                        "must be finite",
                    ));
                }
            }
            nonnegative("sensors.attitude_noise_rad", s.attitude_noise_rad)?;
            nonnegative("sensors.camera_noise_m", s.camera_noise_m)?;
            if !(s.camera_dropout >= 0.0 && s.camera_dropout < 1.0) {
                return Err(rule(
                    "sensors.camera_dropout",
                    s.camera_dropout,
                    "must be a probability, 0 <= p < 1",
                ));
            }
        }
        let a = &self.actuators;
        if a.enabled {
            let [lo, hi] = a.thrust_limit_n;
            let shown = format!("{:?}", a.thrust_limit_n);
            let hover = self.vehicle().hover_thrust_n();
            if !(lo.is_finite() && hi.is_finite() && lo >= 0.0 && lo < hi) {
                return Err(rule(
                    "actuators.thrust_limit_n",
                    shown,
                    "must be [min, max] with 0 <= min < max, finite",
                ));
            }
            if !(lo < hover && hover < hi) {
                return Err(rule(
                    "actuators.thrust_limit_n",
                    shown,
                    &format!("must contain the hover thrust m g = {hover} (min < m g < max)"),
                ));
            }
            for (k, x) in a.torque_limit_nm.iter().enumerate() {
                positive(&format!("actuators.torque_limit_nm[{k}]"), *x)?;
            }
            nonnegative("actuators.motor_time_constant_ms", a.motor_time_constant_ms)?;
        }
        let g = &self.ground;
        if g.enabled {
            if !g.z_m.is_finite() {
                return Err(rule("ground.z_m", g.z_m, "must be finite"));
            }
            positive("ground.touchdown_speed_m_s", g.touchdown_speed_m_s)?;
            let z0 = self.initial.position_m[2];
            if z0 > g.z_m {
                return Err(rule(
                    "initial.position_m[2]",
                    z0,
                    &format!(
                        "must be on or above the ground (z <= ground.z_m = {})",
                        g.z_m
                    ),
                ));
            }
        }
        Ok(())
    }

    /// The scenario of the flight (empty by default: the paper's).
    pub fn scenario(&self) -> Scenario {
        let m = &self.mission;
        let waypoints: Vec<Waypoint> = m
            .waypoints
            .iter()
            .map(|w| Waypoint {
                pos_m: Vector3::new(w[0], w[1], w[2]),
                hold_s: w[3],
            })
            .collect();
        let (w, s, a, g) = (&self.wind, &self.sensors, &self.actuators, &self.ground);
        Scenario {
            mission: (!waypoints.is_empty())
                .then(|| Mission::new(&waypoints, m.speed_m_s, m.feed_forward)),
            wind: w.enabled.then(|| Wind {
                mean_m_s: Vector3::from(w.mean_m_s),
                gust_m_s: w.gust_m_s,
                gust_tau_s: w.gust_tau_s,
                drag_n_s_m: w.drag_n_s_m,
                noise: Noise::new(w.seed),
            }),
            sensors: s.enabled.then(|| Sensors {
                gyro_noise_rad_s: s.gyro_noise_rad_s,
                gyro_bias_rad_s: Vector3::from(s.gyro_bias_rad_s),
                attitude_noise_rad: s.attitude_noise_rad,
                camera_noise_m: s.camera_noise_m,
                camera_dropout: s.camera_dropout,
                noise: Noise::new(s.seed),
            }),
            actuators: a.enabled.then(|| Actuators {
                thrust_limit_n: a.thrust_limit_n,
                torque_limit_nm: Vector3::from(a.torque_limit_nm),
                time_constant_s: a.motor_time_constant_ms * 1e-3,
            }),
            ground: g.enabled.then_some(Ground {
                z_m: g.z_m,
                touchdown_speed_m_s: g.touchdown_speed_m_s,
            }),
        }
    }
}
