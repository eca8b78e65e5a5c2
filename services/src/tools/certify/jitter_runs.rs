//! The jitter simulation: the configured flight (with its scenario) in the single-process
//! simulation with every setpoint's and command's delay drawn per cycle from the delays'
//! distributions (`uav_math::jitter`), rounded to physics ticks, the newest command that has
//! arrived winning. Several seeded runs draw from the whole distribution; the burst run draws
//! each command from the recorded interval (one second of the run) its sample falls in, so
//! that the run's noisy seconds stay together.
//!
//! A run **converges**:
//! * on the paper's flight (no scenario): as the empirical boundary's test, the error envelope
//!   of the last quarter below that of the third and the flight inside the sane envelope; it
//!   **settles** if the error stays below the settle band over the settle window;
//! * with a scenario (mission, wind, noise, limits): if it never leaves the sane envelope or
//!   crashes and stays within `bound_m` of the same flight without delays at every log row.

use uav_math::jitter::{CommandDelays, DelaySchedule};
use uav_math::sim::{SimSetup, Simulation};
use uav_math::so3::tilt_deg;

use super::delays::Delays;
use super::sweeps::{ErrorPeaks, Settle};

/// How the runs are judged.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Judge {
    Paper(Settle),
    Scenario { bound_m: f64, duration_s: f64 },
}

/// One planned run.
#[derive(Debug, Clone)]
pub struct Plan {
    pub label: String,
    pub delays: CommandDelays,
}

/// What one run did.
#[derive(Debug, Clone)]
pub struct JitterRun {
    pub label: String,
    pub converged: bool,
    /// On the paper's flight; `None` with a scenario.
    pub settled: Option<bool>,
    /// Position error from the set point at the last log row, as `sim` reports it (NaN if it
    /// diverged or crashed).
    pub final_error_m: f64,
    pub max_tilt_deg: f64,
    /// With a scenario: the largest distance from the flight without delays.
    pub max_deviation_m: Option<f64>,
    /// The divergence or crash that ended it.
    pub ended: Option<String>,
    /// `(setpoints, commands)` that arrived after a newer one.
    pub dropped: (u64, u64),
}

/// The runs to make: one if both loops' delays are constant (every seed would draw the same),
/// else `runs` seeded draws from the whole distributions and, where the run recorded two
/// intervals or more, one burst run.
pub fn plan(delays: &Delays, physics_hz: u32, runs: u32, seed: u64) -> Vec<Plan> {
    let drawn = |s| {
        CommandDelays::new(
            delays.position.drawn(physics_hz),
            delays.attitude.drawn(physics_hz),
            s,
        )
    };
    if delays.constant() {
        return vec![Plan {
            label: "constant delays".into(),
            delays: drawn(seed),
        }];
    }
    let mut plans: Vec<Plan> = (0..u64::from(runs))
        .map(|i| Plan {
            label: format!("drawn, seed {}", seed + i),
            delays: drawn(seed + i),
        })
        .collect();
    let burst = |l: &super::delays::LoopDelays| -> DelaySchedule {
        l.burst(physics_hz).unwrap_or_else(|| l.drawn(physics_hz))
    };
    if delays.attitude.interval_count() >= 2 || delays.position.interval_count() >= 2 {
        plans.push(Plan {
            label: format!("burst, seed {seed}"),
            delays: CommandDelays::new(burst(&delays.position), burst(&delays.attitude), seed),
        });
    }
    plans
}

/// Flies one plan.
pub fn fly(setup: &SimSetup, plan: &Plan, judge: &Judge) -> JitterRun {
    let duration_s = match judge {
        Judge::Paper(s) => s.duration_s,
        Judge::Scenario { duration_s, .. } => *duration_s,
    };
    let nominal = match judge {
        Judge::Scenario { .. } => Some(Simulation::new(setup.clone()).run(duration_s).rows),
        Judge::Paper(_) => None,
    };
    let ticks = (duration_s * f64::from(setup.rates.physics_hz)).round() as u64;
    let window_s = match judge {
        Judge::Paper(s) => s.window_s,
        Judge::Scenario { .. } => 0.0,
    };
    let mut peaks = ErrorPeaks::new(duration_s, window_s);
    let mut sim = Simulation::with_delays(setup.clone(), plan.delays.clone());
    let mut tilt = 0.0f64;
    let (mut deviation, mut row_index) = (0.0f64, 0usize);
    let mut ended = None;
    let mut final_error = f64::NAN;
    for k in 0..=ticks {
        if let Err(d) = sim.check() {
            ended = Some(d.to_string());
            break;
        }
        let row = sim.step();
        if let Some(c) = sim.crashed() {
            ended = Some(c.to_string());
            break;
        }
        let state = sim.state();
        let t_s = setup.rates.tick_time_s(k);
        let reference = setup
            .scenario
            .reference(t_s)
            .map_or(nalgebra::Vector3::zeros(), |r| r.pos_m);
        let error = (state.pos_m - reference).norm();
        tilt = tilt.max(tilt_deg(&state.r));
        peaks.add(t_s, error);
        if let Some(row) = &row {
            final_error = row.position_error_m();
        }
        if let (Some(row), Some(nominal)) = (row, &nominal) {
            if let Some(n) = nominal.get(row_index) {
                deviation = deviation.max((row.state.pos_m - n.state.pos_m).norm());
            }
            row_index += 1;
        }
    }
    let ok = ended.is_none();
    let (converged, settled, max_deviation_m) = match judge {
        Judge::Paper(s) => (
            ok && peaks.decays(),
            Some(ok && peaks.window_peak() < s.band_m),
            None,
        ),
        Judge::Scenario { bound_m, .. } => (ok && deviation <= *bound_m, None, Some(deviation)),
    };
    JitterRun {
        label: plan.label.clone(),
        converged,
        settled,
        final_error_m: if ok { final_error } else { f64::NAN },
        max_tilt_deg: tilt,
        max_deviation_m,
        ended,
        dropped: sim.dropped_commands(),
    }
}
