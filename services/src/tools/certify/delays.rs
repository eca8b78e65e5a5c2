//! The delays certify judges the loop at: a run's measured latency histograms (`--run DIR`), a
//! constant given on the command line, or the configured defaults; each loop's at p50, p99.9
//! and max, and as the distributions the jitter simulation draws from.
//!
//! * attitude loop: IMU sample to command applied at the plant,
//!   `DIR/plant.plant.end_to_end_imu.hlog`;
//! * position loop: camera sample to setpoint published,
//!   `DIR/position.position.input_age_camera.hlog` (the attitude loop then samples it at its own
//!   rate, as the models do).

use std::path::Path;

use hdrhistogram::Histogram;
use uav_config::Config;
use uav_math::jitter::{DelayDistribution, DelaySchedule};
use uav_report::latency::{Percentiles, intervals_of, metric_stem, sum_of_intervals};

use crate::error::CommandError;

/// The histogram that measures the attitude loop's delay, `(process, metric)`.
pub const ATTITUDE_DELAY_METRIC: (&str, &str) = ("plant", "end_to_end_imu");
/// The histogram that measures the position loop's delay, `(process, metric)`.
pub const POSITION_DELAY_METRIC: (&str, &str) = ("position", "input_age_camera");

/// The interval log of a delay histogram in a run directory.
pub fn delay_histogram_file((process, metric): (&str, &str)) -> String {
    format!("{}.hlog", metric_stem(process, process, metric))
}

/// Where a loop's delays come from.
#[derive(Debug, Clone, PartialEq)]
pub enum Origin {
    /// A run's histogram (the file's name).
    Measured(String),
    /// A flag's constant.
    Given(&'static str),
    /// The loop's `phase_us` plus one physics step: the least a real-time run can have.
    ConfiguredDefault,
}

impl Origin {
    pub fn describe(&self) -> String {
        match self {
            Origin::Measured(file) => format!("measured: {file}"),
            Origin::Given(flag) => format!("given: {flag}"),
            Origin::ConfiguredDefault => "configured default: phase_us + one physics step".into(),
        }
    }
}

/// One loop's delays.
#[derive(Debug, Clone)]
pub struct LoopDelays {
    pub origin: Origin,
    pub p50_ms: f64,
    pub p99_9_ms: f64,
    pub max_ms: f64,
    /// Samples behind the figures (0 for a constant).
    pub samples: u64,
    /// The whole distribution, and one per recorded interval (empty for a constant).
    whole: Option<Histogram<u64>>,
    intervals: Vec<Histogram<u64>>,
    interval_s: f64,
}

/// The three delay levels the window is computed at.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Level {
    P50,
    P99_9,
    Max,
}

impl Level {
    pub const ALL: [Level; 3] = [Level::P50, Level::P99_9, Level::Max];

    pub fn name(self) -> &'static str {
        match self {
            Level::P50 => "p50",
            Level::P99_9 => "p99.9",
            Level::Max => "max",
        }
    }
}

impl LoopDelays {
    fn constant(ms: f64, origin: Origin) -> Self {
        Self {
            origin,
            p50_ms: ms,
            p99_9_ms: ms,
            max_ms: ms,
            samples: 0,
            whole: None,
            intervals: Vec::new(),
            interval_s: 1.0,
        }
    }

    fn measured(file: String, text: &str) -> Result<Self, String> {
        let whole = sum_of_intervals(text).map_err(|e| e.to_string())?;
        if whole.is_empty() {
            return Err("no sample recorded".into());
        }
        let intervals = intervals_of(text).map_err(|e| e.to_string())?;
        let interval_s = intervals
            .iter()
            .map(|(_, d, _)| d.as_secs_f64())
            .fold(0.0, f64::max)
            .max(1e-3);
        let p = Percentiles::of(&whole);
        Ok(Self {
            origin: Origin::Measured(file),
            p50_ms: p.p50_ns as f64 / 1e6,
            p99_9_ms: p.p99_9_ns as f64 / 1e6,
            max_ms: p.max_ns as f64 / 1e6,
            samples: whole.len(),
            whole: Some(whole),
            intervals: intervals
                .into_iter()
                .map(|(_, _, h)| h)
                .filter(|h| !h.is_empty())
                .collect(),
            interval_s,
        })
    }

    pub fn at(&self, level: Level) -> f64 {
        match level {
            Level::P50 => self.p50_ms,
            Level::P99_9 => self.p99_9_ms,
            Level::Max => self.max_ms,
        }
    }

    /// A constant delay: every draw is the same.
    pub fn is_constant(&self) -> bool {
        self.whole.is_none()
    }

    /// Every command's delay drawn from the whole distribution, rounded to physics ticks.
    pub fn drawn(&self, physics_hz: u32) -> DelaySchedule {
        DelaySchedule::Drawn(match &self.whole {
            Some(h) => distribution(h, physics_hz),
            None => DelayDistribution::constant(ms_to_ticks(self.p50_ms, physics_hz)),
        })
    }

    /// The burst variant: a command's delay drawn from the recorded interval its sample time
    /// falls in (in their recorded order); `None` with fewer than two intervals.
    pub fn burst(&self, physics_hz: u32) -> Option<DelaySchedule> {
        (self.intervals.len() >= 2).then(|| DelaySchedule::Burst {
            intervals: self
                .intervals
                .iter()
                .map(|h| distribution(h, physics_hz))
                .collect(),
            interval_ticks: (self.interval_s * f64::from(physics_hz)).round() as u64,
        })
    }

    /// The recorded intervals (for the burst variant).
    pub fn interval_count(&self) -> usize {
        self.intervals.len()
    }
}

fn ms_to_ticks(ms: f64, physics_hz: u32) -> u64 {
    (ms * 1e-3 * f64::from(physics_hz)).round() as u64
}

/// A histogram (ns) as a distribution of physics ticks, each bucket at its median value
/// rounded to the nearest tick.
fn distribution(h: &Histogram<u64>, physics_hz: u32) -> DelayDistribution {
    DelayDistribution::from_counts(h.iter_recorded().map(|v| {
        let ns = h.median_equivalent(v.value_iterated_to());
        (ms_to_ticks(ns as f64 / 1e6, physics_hz), v.count_at_value())
    }))
    .expect("a histogram with samples")
}

/// Both loops' delays.
#[derive(Debug, Clone)]
pub struct Delays {
    pub attitude: LoopDelays,
    pub position: LoopDelays,
}

impl Delays {
    /// Each loop's `phase_us` plus one physics step (the release offset and the plant's
    /// zero-order hold: the least a real-time run can have).
    pub fn configured_defaults(config: &Config) -> Self {
        let physics_ms = 1e3 / f64::from(config.plant.physics_hz);
        let default = |phase_us: u64| {
            LoopDelays::constant(
                phase_us as f64 / 1e3 + physics_ms,
                Origin::ConfiguredDefault,
            )
        };
        Self {
            attitude: default(config.attitude.phase_us),
            position: default(config.position.phase_us),
        }
    }

    /// From `run` (if given), each overridden by its flag's constant.
    pub fn resolve(
        config: &Config,
        run: Option<&Path>,
        attitude_ms: Option<f64>,
        position_ms: Option<f64>,
    ) -> Result<Self, CommandError> {
        let mut d = Self::configured_defaults(config);
        if let Some(dir) = run {
            let read = |which: (&str, &str), flag: &str| {
                let (_, metric) = which;
                let file = delay_histogram_file(which);
                let path = dir.join(&file);
                std::fs::read_to_string(&path)
                    .map_err(|e| e.to_string())
                    .and_then(|text| LoopDelays::measured(file, &text))
                    .map_err(|e| {
                        CommandError::Failed(format!(
                            "{}: {e}: certify reads the run's {metric} histogram there; give the \
                             delay with {flag} instead",
                            path.display()
                        ))
                    })
            };
            if attitude_ms.is_none() {
                d.attitude = read(ATTITUDE_DELAY_METRIC, "--attitude-delay-ms")?;
            }
            if position_ms.is_none() {
                d.position = read(POSITION_DELAY_METRIC, "--position-delay-ms")?;
            }
        }
        for (slot, flag, given) in [
            (&mut d.attitude, "--attitude-delay-ms", attitude_ms),
            (&mut d.position, "--position-delay-ms", position_ms),
        ] {
            if let Some(ms) = given {
                if !(ms.is_finite() && ms >= 0.0) {
                    return Err(CommandError::Failed(format!(
                        "{flag} {ms}: must be a finite number >= 0"
                    )));
                }
                *slot = LoopDelays::constant(ms, Origin::Given(flag));
            }
        }
        Ok(d)
    }

    /// Both loops at a constant delay: every jitter run would draw the same.
    pub fn constant(&self) -> bool {
        self.attitude.is_constant() && self.position.is_constant()
    }

    /// `(attitude, position)` at `level`, ms.
    pub fn at(&self, level: Level) -> (f64, f64) {
        (self.attitude.at(level), self.position.at(level))
    }

    /// The verdict's words for where the delays come from.
    pub fn scope(&self) -> String {
        match (&self.attitude.origin, &self.position.origin) {
            (Origin::ConfiguredDefault, Origin::ConfiguredDefault) => {
                "the configured default delays (each loop's phase_us plus one physics step; no \
                 run measured: give --run DIR for measured ones)"
                    .into()
            }
            (a, p) => format!(
                "attitude delay {}, position delay {}",
                a.describe(),
                p.describe()
            ),
        }
    }
}
