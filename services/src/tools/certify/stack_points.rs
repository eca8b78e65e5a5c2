//! Lockstep runs of the real stack: three processes over iceoryx2 flying the configuration at
//! one `eps` each, beside the single-process simulation of the same flight.
//!
//! A lockstep point **converges** by the same stated test as the empirical boundary, on the
//! run's `truth.csv`: the peak distance from the set point over the last quarter of the run is
//! below that over the third quarter (the error envelope decays), and the run did not diverge
//! (exit status 3).

use std::process::Command;

use nalgebra::Vector3;
use uav_config::Config;
use uav_math::sim::Simulation;
use uav_report::run_files::{self, TruthPoint};

use super::sweeps::ErrorPeaks;
use crate::error::{CommandError, io_context, status};

/// One lockstep point.
#[derive(Debug, Clone)]
pub struct StackPoint {
    pub eps: f64,
    /// NaN if the run diverged.
    pub final_position_error_m: f64,
    /// The run's one line if it diverged (exit status 3).
    pub diverged: Option<String>,
    pub converging: bool,
    /// The single-process simulation's final error for the same flight (NaN if it diverged),
    /// and its divergence.
    pub sim_final_position_error_m: f64,
    pub sim_diverged: Option<String>,
    pub in_sampled_window: bool,
}

/// The error envelope of `errors` (time, error) decays ([`ErrorPeaks::decays`]).
fn envelope_decays(errors: &[(f64, f64)], duration_s: f64) -> bool {
    let mut peaks = ErrorPeaks::new(duration_s, 0.0);
    for &(t, e) in errors {
        peaks.add(t, e);
    }
    peaks.decays()
}

/// How a lockstep run of the stack ended.
enum Lockstep {
    Flew {
        final_position_error_m: f64,
        truth: Vec<TruthPoint>,
    },
    /// Exit status 3, with the run's one line.
    Diverged(String),
}

/// The configuration a lockstep point flies: `config` at `eps`, writing only what the point
/// reads (`summary.json` and `truth.csv`): no MCAP log and no charts, which would take time
/// and go unread.
fn point_config(config: &Config, eps: f64) -> Config {
    let mut c = config.clone();
    c.attitude.eps = eps;
    c.set_lean_output();
    c
}

/// Runs the real stack in lockstep for `duration_s` at `eps`.
fn lockstep_run(config: &Config, eps: f64, duration_s: f64) -> Result<Lockstep, CommandError> {
    let me = std::env::current_exe().map_err(io_context("cannot locate uav-stack"))?;
    let dir = uav_runtime::scratch_path(&format!("certify-{}", (eps * 1e9) as u64));
    std::fs::create_dir_all(&dir)
        .map_err(io_context(format!("cannot create {}", dir.display())))?;
    let cfg = dir.join("config.toml");
    std::fs::write(&cfg, point_config(config, eps).to_toml())
        .map_err(io_context(format!("cannot write {}", cfg.display())))?;
    let out_dir = dir.join("run");
    let out = Command::new(&me)
        .args(["run", "--mode", "lockstep", "--duration"])
        .arg(duration_s.to_string())
        .arg("--config")
        .arg(&cfg)
        .arg("--out")
        .arg(&out_dir)
        .args(["--timeout", "300"])
        .output()
        .map_err(io_context(format!("cannot start {}", me.display())))?;
    let stderr = String::from_utf8_lossy(&out.stderr);
    let result = match out.status.code() {
        Some(status::FLEW) => run_files::read_summary(&out_dir)
            .and_then(|s| {
                Ok(Lockstep::Flew {
                    final_position_error_m: s.final_position_error_m,
                    truth: run_files::read_truth(&out_dir.join("truth.csv"))?,
                })
            })
            .map_err(|e| CommandError::Failed(e.to_string())),
        Some(status::DIVERGED) => {
            let line = stderr.lines().rfind(|l| !l.trim().is_empty()).unwrap_or("");
            let line = line.strip_prefix("uav-stack: ").unwrap_or(line);
            Ok(Lockstep::Diverged(line.to_string()))
        }
        _ => Err(CommandError::Failed(format!(
            "lockstep run at eps {eps} failed ({}): {}",
            out.status,
            stderr.trim()
        ))),
    };
    let _ = std::fs::remove_dir_all(&dir);
    result
}

/// Flies the stack and the simulation at `eps` for `duration_s`.
pub fn point(
    config: &Config,
    eps: f64,
    duration_s: f64,
    in_sampled_window: bool,
) -> Result<StackPoint, CommandError> {
    let scenario = config.scenario();
    let (final_position_error_m, diverged, converging) =
        match lockstep_run(config, eps, duration_s)? {
            Lockstep::Flew {
                final_position_error_m,
                truth,
            } => {
                let errors: Vec<(f64, f64)> = truth
                    .iter()
                    .map(|p| {
                        let reference = scenario
                            .reference(p.t_s)
                            .map_or(Vector3::zeros(), |r| r.pos_m);
                        (p.t_s, (Vector3::from(p.pos_m) - reference).norm())
                    })
                    .collect();
                (
                    final_position_error_m,
                    None,
                    envelope_decays(&errors, duration_s),
                )
            }
            Lockstep::Diverged(line) => (f64::NAN, Some(line), false),
        };
    let mut setup = config.sim_setup();
    setup.attitude.eps = eps;
    let flight = Simulation::new(setup).run(duration_s);
    let (sim_final_position_error_m, sim_diverged) = match flight.diverged {
        Some(d) => (f64::NAN, Some(d.to_string())),
        None => (
            flight
                .rows
                .last()
                .map_or(f64::NAN, |r| r.position_error_m()),
            None,
        ),
    };
    Ok(StackPoint {
        eps,
        final_position_error_m,
        diverged,
        converging,
        sim_final_position_error_m,
        sim_diverged,
        in_sampled_window,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_envelope_test_compares_the_last_quarter_with_the_third() {
        let decaying: Vec<(f64, f64)> = (0..100)
            .map(|i| (i as f64 / 10.0, 1.0 / (1.0 + i as f64)))
            .collect();
        assert!(envelope_decays(&decaying, 10.0));
        let growing: Vec<(f64, f64)> = (0..100).map(|i| (i as f64 / 10.0, i as f64)).collect();
        assert!(!envelope_decays(&growing, 10.0));
        assert!(!envelope_decays(&[], 10.0));
    }

    #[test]
    fn a_point_flies_the_configuration_at_its_eps_without_the_log_and_charts_it_never_reads() {
        let config = Config::default();
        let c = point_config(&config, 0.02);
        assert_eq!(c.attitude.eps, 0.02);
        assert!(!c.recorder.mcap && !c.report.plots);
        let mut back = c.clone();
        back.attitude.eps = config.attitude.eps;
        back.recorder.mcap = config.recorder.mcap;
        back.report.plots = config.report.plots;
        assert_eq!(back, config, "nothing else changes");
    }
}
