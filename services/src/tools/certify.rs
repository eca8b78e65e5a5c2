//! `uav-stack certify`: a timing-aware stability certificate for one
//! configuration. It ties the paper's `eps*`, the continuous hover
//! linearisation, the sampled-data loop at the configured rates with the
//! measured (or given) latencies, an empirical sweep of the single-process
//! simulation and a few lockstep runs of the real stack into one table, one
//! plot and one verdict.
//!
//! Definitions (also printed with the report):
//! * **sampled window**: the `eps` interval in which the sampled-data hover
//!   linearisation (`uav_math::sampled`) is stable with the delays;
//! * **delay margin** of a loop: the largest extra delay it tolerates at the
//!   configured `eps`, the other loop's delay fixed;
//! * **stale-setpoint hold**: the position loop dies right after one of its
//!   samples during the first 5 s of the configured flight (linear model);
//!   the time until the position differs from the healthy flight's by
//!   5 cm, worst case over the deaths. Compared with the failsafe timeout
//!   (`attitude.setpoint_timeout_ms`);
//! * **empirical boundary**: bisection on `eps` with the nonlinear
//!   single-process simulation at the configured rates (no delay, as the
//!   simulation has none); `eps` converges if, over the sweep duration,
//!   the peak position error of the last quarter is below that of the
//!   third quarter (the error envelope decays) and the flight never left
//!   the sane envelope (`uav_math::envelope`: a diverged point does not
//!   converge). A lockstep run of the stack that exits with status 3
//!   (diverged) is a point that does not converge, not an error.
//!
//! Delays: `--run DIR` reads `DIR/summary.json`: the attitude delay is
//! `latency.plant.end_to_end_imu.p99_9_ns` (IMU sample to command applied),
//! the position delay `latency.position.input_age_camera.p99_9_ns` (camera
//! sample to setpoint published). Flags override. Without either, each
//! loop's delay defaults to its configured `phase_us` plus one physics step
//! (the release offset and the plant's zero-order hold: the least a
//! real-time run can have).

use std::path::{Path, PathBuf};
use std::process::Command;

use serde_json::{Value, json};
use uav_config::Config;
use uav_math::analysis::Section6;
use uav_math::sampled::{LinearState, Loop, SampledModel, Timing, Window, WindowSearch};
use uav_math::sim::{SimSetup, Simulation};
use uav_report::run_files::{self, Summary};

use crate::error::{CommandError, io_context, status};

/// Flags of `uav-stack certify`.
#[derive(clap::Args, Debug, Clone, Default)]
pub struct CertifyArgs {
    /// TOML configuration; every key has a default.
    #[arg(long, value_name = "F")]
    pub config: Option<PathBuf>,
    /// Run directory whose summary.json gives the measured p99.9 latencies.
    #[arg(long, value_name = "DIR")]
    pub run: Option<PathBuf>,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
    /// Write the eps plot (.png or .svg).
    #[arg(long, value_name = "F.png|F.svg")]
    pub plot: Option<PathBuf>,
    /// Skip the lockstep runs of the real stack.
    #[arg(long)]
    pub no_stack: bool,
    /// Attitude-loop delay (IMU sample to command applied), ms; default: from --run's
    /// `end_to_end_imu` p99.9, else the loop's `phase_us` plus one physics step.
    #[arg(long, value_name = "MS")]
    pub attitude_delay_ms: Option<f64>,
    /// Position-loop delay (camera sample to setpoint available), ms; default: from --run's
    /// `input_age_camera` p99.9, else the loop's `phase_us` plus one physics step.
    #[arg(long, value_name = "MS")]
    pub position_delay_ms: Option<f64>,
    /// Failsafe timeout of a stale setpoint (default attitude.setpoint_timeout_ms).
    #[arg(long, value_name = "MS")]
    pub failsafe_timeout_ms: Option<f64>,
    /// Simulated seconds per point of the empirical sweep.
    #[arg(long, value_name = "S", default_value_t = 120.0)]
    pub sweep_duration: f64,
    /// Simulated seconds per lockstep run of the stack.
    #[arg(long, value_name = "S", default_value_t = 10.0)]
    pub stack_duration: f64,
}

/// Where a delay came from.
#[derive(Debug, Clone)]
pub struct Delay {
    pub ms: f64,
    pub source: String,
}

/// One empirical point of the real stack in lockstep.
#[derive(Debug, Clone)]
pub struct StackPoint {
    pub eps: f64,
    /// NaN if the run diverged.
    pub final_position_error_m: f64,
    /// The run's one line if it diverged (exit status 3).
    pub diverged: Option<String>,
    pub converging: bool,
    /// The single-process simulation's final error for the same run (NaN
    /// if it diverged), and its divergence.
    pub sim_final_position_error_m: f64,
    pub sim_diverged: Option<String>,
    pub in_sampled_window: bool,
}

/// Everything the report shows.
#[derive(Debug, Clone)]
pub struct Certificate {
    pub eps: f64,
    pub eps_star: f64,
    pub eps_star_corrected: f64,
    pub continuous_boundary_eps: Option<f64>,
    pub timing: Timing,
    pub attitude_delay: Delay,
    pub position_delay: Delay,
    pub sampled_window: Option<Window>,
    pub sampled_window_no_delay: Option<Window>,
    pub delay_margin_ms: (Option<f64>, Option<f64>),
    pub stale_hold_ms: f64,
    pub stale_hold_capped: bool,
    pub failsafe_timeout_ms: f64,
    pub empirical: (Option<f64>, Option<f64>),
    pub sweep_duration_s: f64,
    pub stack: Vec<StackPoint>,
    pub stack_duration_s: f64,
}

const STALE_BOUND_M: f64 = 0.05;
const LOWER_SWEEP_S: f64 = 30.0;
const STALE_SCAN_S: f64 = 5.0;
const STALE_HORIZON_S: f64 = 10.0;
const MAX_EXTRA_DELAY_S: (f64, f64) = (2.0, 0.5);

/// `eps` converges in the nonlinear simulation (see the module docs).
pub fn converges(setup: &SimSetup, eps: f64, duration_s: f64) -> bool {
    let mut s = setup.clone();
    s.attitude.eps = eps;
    let ticks = (duration_s * f64::from(s.rates.physics_hz)) as u64;
    let mut sim = Simulation::new(s);
    let (mut third, mut last) = (0.0f64, 0.0f64);
    for k in 0..ticks {
        sim.step();
        if sim.check().is_err() {
            return false;
        }
        let e = sim.state().pos_m.norm();
        if 4 * k >= 3 * ticks {
            last = last.max(e);
        } else if 2 * k >= ticks {
            third = third.max(e);
        }
    }
    last < third
}

/// The empirical window: from a converging start, grow (shrink) `eps` by
/// 1.5 until it stops converging, then bisect to 0.5 % (the lower end with
/// at most 30 s per point).
pub fn empirical_window(
    setup: &SimSetup,
    start: f64,
    duration_s: f64,
) -> (Option<f64>, Option<f64>) {
    let ok = |e: f64| converges(setup, e, duration_s);
    if !ok(start) {
        return (None, None);
    }
    let edge = |factor: f64, limit: f64| {
        // The lower end is an instability of the fast attitude loop, plain
        // within 30 s; the upper end is a slow oscillation of the position
        // loop and needs the whole duration.
        let d = if factor < 1.0 {
            duration_s.min(LOWER_SWEEP_S)
        } else {
            duration_s
        };
        let ok = |e: f64| converges(setup, e, d);
        let (mut good, mut bad) = (start, start * factor);
        while ok(bad) {
            good = bad;
            bad *= factor;
            if (factor > 1.0 && bad > limit) || (factor < 1.0 && bad < limit) {
                return None;
            }
        }
        while (bad / good - 1.0).abs() > 0.005 {
            let mid = (good * bad).sqrt();
            if ok(mid) {
                good = mid;
            } else {
                bad = mid;
            }
        }
        Some(good)
    };
    (edge(1.0 / 1.5, 1e-6), edge(1.5, 1e2))
}

fn timing_of(config: &Config) -> Timing {
    Timing {
        camera_hz: config.plant.camera_hz,
        imu_hz: config.plant.imu_hz,
        position_hz: config.position.rate_hz,
        attitude_hz: config.attitude.rate_hz,
        position_delay_s: 0.0,
        attitude_delay_s: 0.0,
    }
}

/// The p99.9 of `latency.<process>.<metric>` in a run's summary.json.
fn run_latency_ms(summary: &Summary, process: &str, metric: &str) -> Option<f64> {
    summary
        .latency
        .0
        .get(process)?
        .get(metric)
        .map(|m| m.p.p99_9_ns as f64 / 1e6)
}

/// The delays certify assumes without a run to measure them: each loop's phase plus one
/// physics step (attitude, position).
fn default_delays(config: &Config) -> (Delay, Delay) {
    let physics_ms = 1e3 / f64::from(config.plant.physics_hz);
    let default = |phase_us: u64| Delay {
        ms: phase_us as f64 / 1e3 + physics_ms,
        source: "default: phase_us + one physics step".into(),
    };
    (
        default(config.attitude.phase_us),
        default(config.position.phase_us),
    )
}

/// The cheap check of a configuration before it flies: is its `eps` inside the stability
/// window of the sampled loop at the configured rates, with the default delays? (No sweep, no
/// simulation: a few hundred monodromy matrices, well under a second.)
#[derive(Debug, Clone)]
pub struct Preflight {
    pub eps: f64,
    pub window: Option<Window>,
    pub inside: bool,
    pub attitude_delay_ms: f64,
    pub position_delay_ms: f64,
}

pub fn preflight(config: &Config) -> Preflight {
    let (att, pos) = default_delays(config);
    let model = SampledModel {
        position: config.position_gains(),
        attitude: config.attitude_gains(),
        gravity_m_s2: config.vehicle.gravity_m_s2,
    };
    let timing = timing_of(config).with_delays(pos.ms / 1e3, att.ms / 1e3);
    let eps = config.attitude.eps;
    let search = WindowSearch {
        prefer: Some(eps),
        ..WindowSearch::default()
    };
    Preflight {
        eps,
        window: model.window(&timing, &search),
        inside: model.stable(eps, &timing),
        attitude_delay_ms: att.ms,
        position_delay_ms: pos.ms,
    }
}

impl Preflight {
    /// The warning to print before the flight, if `eps` is outside the window.
    pub fn warning(&self) -> Option<String> {
        if self.inside {
            return None;
        }
        let window = match &self.window {
            Some(w) => format!("[{:.4e}, {:.4e}]", w.lo, w.hi),
            None => "empty".into(),
        };
        Some(format!(
            "warning: attitude.eps = {} is outside the stability window {window} of the sampled \
             loop at the configured rates (delays {:.3} ms attitude, {:.3} ms position): \
             expect this flight not to converge (`uav-stack certify` for the full check)",
            self.eps, self.attitude_delay_ms, self.position_delay_ms
        ))
    }
}

fn delays(config: &Config, args: &CertifyArgs) -> Result<(Delay, Delay), CommandError> {
    let (mut att, mut pos) = default_delays(config);
    if let Some(dir) = &args.run {
        let path = run_files::summary_path(dir);
        let summary = run_files::read_summary(dir).map_err(|e| {
            CommandError::Failed(format!(
                "{e}: certify reads `latency.plant.end_to_end_imu.p99_9_ns` and \
                 `latency.position.input_age_camera.p99_9_ns` of a run's summary; give the \
                 delays with --attitude-delay-ms and --position-delay-ms instead"
            ))
        })?;
        let get = |process: &str, metric: &str, flag: &str| {
            run_latency_ms(&summary, process, metric)
                .map(|ms| Delay {
                    ms,
                    source: format!("measured: latency.{process}.{metric}.p99_9_ns"),
                })
                .ok_or_else(|| {
                    CommandError::Failed(format!(
                        "{} has no `latency.{process}.{metric}.p99_9_ns` (a run without latency \
                         measurement?); give the delay with {flag} instead",
                        path.display()
                    ))
                })
        };
        if args.attitude_delay_ms.is_none() {
            att = get("plant", "end_to_end_imu", "--attitude-delay-ms")?;
        }
        if args.position_delay_ms.is_none() {
            pos = get("position", "input_age_camera", "--position-delay-ms")?;
        }
    }
    for (d, flag, given) in [
        (&mut att, "--attitude-delay-ms", args.attitude_delay_ms),
        (&mut pos, "--position-delay-ms", args.position_delay_ms),
    ] {
        if let Some(ms) = given {
            if !(ms.is_finite() && ms >= 0.0) {
                return Err(CommandError::Failed(format!(
                    "{flag} {ms}: must be a finite number >= 0"
                )));
            }
            *d = Delay {
                ms,
                source: format!("given: {flag}"),
            };
        }
    }
    Ok((att, pos))
}

/// How a lockstep run of the stack ended.
#[derive(Debug, Clone, PartialEq)]
enum Lockstep {
    Flew {
        final_position_error_m: f64,
    },
    /// Exit status 3, with the run's one line.
    Diverged(String),
}

/// Runs the real stack in lockstep for `duration_s` at `eps`.
fn lockstep_run(config: &Config, eps: f64, duration_s: f64) -> Result<Lockstep, CommandError> {
    let me = std::env::current_exe().map_err(io_context("cannot locate uav-stack"))?;
    let dir = uav_runtime::scratch_path(&format!("certify-{}", (eps * 1e9) as u64));
    std::fs::create_dir_all(&dir)
        .map_err(io_context(format!("cannot create {}", dir.display())))?;
    let mut c = config.clone();
    c.attitude.eps = eps;
    let cfg = dir.join("config.toml");
    std::fs::write(&cfg, c.to_toml())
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
            .map(|s| Lockstep::Flew {
                final_position_error_m: s.final_position_error_m,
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

/// The simulation's final position error at `eps`, or its divergence.
fn sim_final_error(setup: &SimSetup, eps: f64, duration_s: f64) -> Result<f64, String> {
    let mut s = setup.clone();
    s.attitude.eps = eps;
    let flight = Simulation::new(s).run(duration_s);
    match flight.diverged {
        Some(d) => Err(d.to_string()),
        None => Ok(flight
            .rows
            .last()
            .map_or(f64::NAN, |r| r.state.pos_m.norm())),
    }
}

pub fn certify(config: &Config, args: &CertifyArgs) -> Result<Certificate, CommandError> {
    let eps = config.attitude.eps;
    let s6 = Section6::compute(
        &config.vehicle(),
        &config.position_gains(),
        &config.attitude_gains(),
        &config.analysis_params(),
    )
    .ok_or_else(|| CommandError::Failed("the Lyapunov equation (21) has no solution".into()))?;
    let (attitude_delay, position_delay) = delays(config, args)?;
    let model = SampledModel {
        position: config.position_gains(),
        attitude: config.attitude_gains(),
        gravity_m_s2: config.vehicle.gravity_m_s2,
    };
    let timing = timing_of(config).with_delays(position_delay.ms / 1e3, attitude_delay.ms / 1e3);
    let search = WindowSearch {
        prefer: Some(eps),
        ..WindowSearch::default()
    };
    let sampled_window = model.window(&timing, &search);
    let sampled_window_no_delay = model.window(&timing_of(config), &search);
    let margin = |which, max| {
        model
            .delay_margin_s(eps, &timing, which, max)
            .map(|s| s * 1e3)
    };
    let delay_margin_ms = (
        margin(Loop::Attitude, MAX_EXTRA_DELAY_S.1),
        margin(Loop::Position, MAX_EXTRA_DELAY_S.0),
    );
    let init = config.initial_state();
    let (angle, axis) = uav_math::so3::angle_axis(&init.r);
    let theta = axis * angle;
    let x0 = LinearState {
        xi: init.pos_m.into(),
        v: init.vel_m_s.into(),
        theta: theta.into(),
        omega: init.omega_rad_s.into(),
    };
    let stale = if model.stable(eps, &timing) {
        model.stale_setpoint_hold(
            eps,
            &timing,
            &x0,
            STALE_SCAN_S,
            STALE_BOUND_M,
            STALE_HORIZON_S,
        )
    } else {
        uav_math::sampled::StaleHold {
            hold_s: 0.0,
            death_s: Some(0.0),
        }
    };
    let setup = config.sim_setup();
    let start = if converges(&setup, eps, args.sweep_duration) {
        eps
    } else {
        sampled_window_no_delay.map_or(eps, |w| (w.lo * w.hi).sqrt())
    };
    let empirical = empirical_window(&setup, start, args.sweep_duration);
    let mut stack = Vec::new();
    if !args.no_stack {
        let mut points = vec![eps];
        if let Some(w) = sampled_window_no_delay {
            points.insert(0, 0.5 * w.lo);
            points.push(0.5 * w.hi);
        }
        let e0 = init.pos_m.norm();
        for p in points {
            let (fe, diverged) = match lockstep_run(config, p, args.stack_duration)? {
                Lockstep::Flew {
                    final_position_error_m,
                } => (final_position_error_m, None),
                Lockstep::Diverged(line) => (f64::NAN, Some(line)),
            };
            let sim = sim_final_error(&setup, p, args.stack_duration);
            stack.push(StackPoint {
                eps: p,
                final_position_error_m: fe,
                converging: fe.is_finite() && fe < 0.5 * e0.max(STALE_BOUND_M),
                diverged,
                sim_final_position_error_m: *sim.as_ref().unwrap_or(&f64::NAN),
                sim_diverged: sim.err(),
                in_sampled_window: sampled_window_no_delay.is_some_and(|w| w.contains(p)),
            });
        }
    }
    Ok(Certificate {
        eps,
        eps_star: s6.printed.eps_star,
        eps_star_corrected: s6.corrected.eps_star,
        continuous_boundary_eps: s6.linear_stability_boundary_eps,
        timing,
        attitude_delay,
        position_delay,
        sampled_window,
        sampled_window_no_delay,
        delay_margin_ms,
        stale_hold_ms: stale.hold_s * 1e3,
        stale_hold_capped: stale.death_s.is_none(),
        failsafe_timeout_ms: args
            .failsafe_timeout_ms
            .unwrap_or(config.attitude.setpoint_timeout_ms),
        empirical,
        sweep_duration_s: args.sweep_duration,
        stack,
        stack_duration_s: args.stack_duration,
    })
}

/// The verdict's parts.
#[derive(Debug, Clone)]
pub struct Verdict {
    pub inside_window: bool,
    /// `eps / eps_min` and `eps_max / eps` (both > 1 inside).
    pub factor_above_lower: Option<f64>,
    pub factor_below_upper: Option<f64>,
    pub latency_within_margin: bool,
    pub stale_hold_exceeds_failsafe: bool,
    pub certified: bool,
    pub text: String,
}

pub fn verdict(c: &Certificate) -> Verdict {
    let inside = c.sampled_window.is_some_and(|w| w.contains(c.eps));
    let lat_ok = |m: Option<f64>| m.is_none_or(|m| m > 0.0);
    let latency_within_margin =
        inside && lat_ok(c.delay_margin_ms.0) && lat_ok(c.delay_margin_ms.1);
    let stale_ok = c.stale_hold_ms > c.failsafe_timeout_ms;
    let certified = inside && latency_within_margin && stale_ok;
    let (fl, fu) = match c.sampled_window {
        Some(w) => (Some(c.eps / w.lo), Some(w.hi / c.eps)),
        None => (None, None),
    };
    let mut text = match c.sampled_window {
        None => format!(
            "NOT CERTIFIED: the sampled loop is stable for no eps in {:e}..{:e}",
            WindowSearch::default().eps_min,
            WindowSearch::default().eps_max
        ),
        Some(w) if inside => format!(
            "CERTIFIED{}: eps = {} is inside the sampled window [{:.4e}, {:.4e}], {:.2}x above its lower end and {:.2}x below its upper end",
            if certified { "" } else { " ONLY IN PART" },
            c.eps,
            w.lo,
            w.hi,
            c.eps / w.lo,
            w.hi / c.eps
        ),
        Some(w) => format!(
            "NOT CERTIFIED: eps = {} is outside the sampled window [{:.4e}, {:.4e}] ({})",
            c.eps,
            w.lo,
            w.hi,
            if c.eps < w.lo {
                format!("{:.2}x below its lower end", w.lo / c.eps)
            } else {
                format!("{:.2}x above its upper end", c.eps / w.hi)
            }
        ),
    };
    if inside {
        text.push_str(if latency_within_margin {
            "; the p99.9 latencies are within the delay margins"
        } else {
            "; a p99.9 latency exceeds its delay margin"
        });
    }
    text.push_str(&format!(
        "; stale-setpoint hold {} ms {} the failsafe timeout {} ms",
        fmt_ms(c.stale_hold_ms),
        if stale_ok { ">" } else { "<=" },
        c.failsafe_timeout_ms
    ));
    Verdict {
        inside_window: inside,
        factor_above_lower: fl,
        factor_below_upper: fu,
        latency_within_margin,
        stale_hold_exceeds_failsafe: stale_ok,
        certified,
        text,
    }
}

fn fmt_ms(ms: f64) -> String {
    format!("{ms:.1}")
}

fn window_json(w: &Option<Window>) -> Value {
    w.map_or(Value::Null, |w| json!([w.lo, w.hi]))
}

pub fn to_json(c: &Certificate) -> Value {
    let v = verdict(c);
    json!({
        "eps": c.eps,
        "eps_star": c.eps_star,
        "eps_star_corrected": c.eps_star_corrected,
        "continuous_boundary_eps": c.continuous_boundary_eps,
        "sampled_window_eps": window_json(&c.sampled_window),
        "sampled_window_eps_no_delay": window_json(&c.sampled_window_no_delay),
        "empirical_boundary_eps": c.empirical.1,
        "empirical_window_eps": [c.empirical.0, c.empirical.1],
        "empirical_sweep_duration_s": c.sweep_duration_s,
        "rates_hz": {
            "camera": c.timing.camera_hz,
            "imu": c.timing.imu_hz,
            "position": c.timing.position_hz,
            "attitude": c.timing.attitude_hz,
        },
        "delay_ms": {
            "attitude": c.attitude_delay.ms,
            "position": c.position_delay.ms,
        },
        "delay_source": {
            "attitude": c.attitude_delay.source,
            "position": c.position_delay.source,
        },
        "delay_margin_ms": {
            "attitude": c.delay_margin_ms.0,
            "position": c.delay_margin_ms.1,
        },
        "stale_setpoint_hold_ms": c.stale_hold_ms,
        "stale_setpoint_hold_capped": c.stale_hold_capped,
        "stale_setpoint_bound_m": STALE_BOUND_M,
        "failsafe_timeout_ms": c.failsafe_timeout_ms,
        "stack_lockstep": c.stack.iter().map(|p| json!({
            "eps": p.eps,
            "duration_s": c.stack_duration_s,
            "final_position_error_m": p.final_position_error_m,
            "diverged": p.diverged,
            "sim_final_position_error_m": p.sim_final_position_error_m,
            "sim_diverged": p.sim_diverged,
            "converging": p.converging,
            "in_sampled_window_no_delay": p.in_sampled_window,
        })).collect::<Vec<_>>(),
        "verdict": {
            "certified": v.certified,
            "eps_inside_window": v.inside_window,
            "factor_above_lower_end": v.factor_above_lower,
            "factor_below_upper_end": v.factor_below_upper,
            "latency_within_margin": v.latency_within_margin,
            "stale_hold_exceeds_failsafe": v.stale_hold_exceeds_failsafe,
            "text": v.text,
        },
    })
}

fn opt(x: Option<f64>) -> String {
    x.map_or("none found".into(), |x| format!("{x:.4e}"))
}

fn win(w: &Option<Window>) -> String {
    w.map_or("none".into(), |w| {
        format!(
            "[{}{:.4e}, {:.4e}{}]",
            if w.lo_open { "<=" } else { "" },
            w.lo,
            w.hi,
            if w.hi_open { "+" } else { "" }
        )
    })
}

pub fn to_text(c: &Certificate) -> String {
    let t = &c.timing;
    let mut out = format!(
        "certificate for eps = {} (camera {} Hz, IMU {} Hz, position loop {} Hz, attitude loop {} Hz)\n",
        c.eps, t.camera_hz, t.imu_hz, t.position_hz, t.attitude_hz
    );
    let mut line = |k: &str, v: String| out.push_str(&format!("  {k:<46} {v}\n"));
    line("eps* (63) as printed", format!("{:.4e}", c.eps_star));
    line(
        "eps* with the corrected bound (40)",
        format!("{:.4e}", c.eps_star_corrected),
    );
    line(
        "continuous hover linearisation stable up to",
        opt(c.continuous_boundary_eps),
    );
    line(
        "delays used (attitude, position)",
        format!(
            "{:.3} ms ({}), {:.3} ms ({})",
            c.attitude_delay.ms,
            c.attitude_delay.source,
            c.position_delay.ms,
            c.position_delay.source
        ),
    );
    line("sampled window, with the delays", win(&c.sampled_window));
    line("sampled window, no delay", win(&c.sampled_window_no_delay));
    let m = |x: Option<f64>, max: f64| {
        x.map_or(format!("> {} ms", max * 1e3), |x| format!("{x:.3} ms"))
    };
    line(
        "delay margin at eps: attitude loop",
        m(c.delay_margin_ms.0, MAX_EXTRA_DELAY_S.1),
    );
    line(
        "delay margin at eps: position loop",
        m(c.delay_margin_ms.1, MAX_EXTRA_DELAY_S.0),
    );
    line(
        "stale-setpoint hold (5 cm) vs failsafe timeout",
        format!(
            "{}{} ms vs {} ms",
            if c.stale_hold_capped { ">= " } else { "" },
            fmt_ms(c.stale_hold_ms),
            c.failsafe_timeout_ms
        ),
    );
    line(
        &format!("empirical window (sim, {} s per point)", c.sweep_duration_s),
        format!("[{}, {}]", opt(c.empirical.0), opt(c.empirical.1)),
    );
    if let Some(b) = c.empirical.1 {
        line(
            "empirical boundary / eps*",
            format!(
                "{:.0}x (corrected: {:.0}x)",
                b / c.eps_star,
                b / c.eps_star_corrected
            ),
        );
    }
    for p in &c.stack {
        line(
            &format!(
                "stack lockstep {} s at eps {:.4e}",
                c.stack_duration_s, p.eps
            ),
            format!(
                "{} (sim {}): {}{}",
                p.diverged
                    .clone()
                    .unwrap_or_else(|| format!("final error {:.3e} m", p.final_position_error_m)),
                p.sim_diverged
                    .clone()
                    .unwrap_or_else(|| format!("{:.3e} m", p.sim_final_position_error_m)),
                if p.converging {
                    "converging"
                } else {
                    "not converging"
                },
                if p.in_sampled_window {
                    ""
                } else {
                    " (outside the window)"
                }
            ),
        );
    }
    let v = verdict(c);
    format!("{out}verdict: {}\n", v.text)
}

/// The plot: eps on a log axis with every boundary as a vertical line and
/// the sampled window as a band.
pub fn plot(c: &Certificate, path: &Path) -> Result<(), CommandError> {
    use uav_report::plots::{Band, Mark, marks_plot};
    let mark = |label: &str, x: f64, (r, g, b): (u8, u8, u8)| Mark {
        label: label.to_string(),
        x,
        color: plotters::style::RGBColor(r, g, b),
    };
    let mut marks = vec![
        mark("eps*", c.eps_star, (140, 86, 75)),
        mark("eps* (40) corrected", c.eps_star_corrected, (227, 119, 194)),
        mark("configured eps", c.eps, (0, 0, 0)),
    ];
    if let Some(b) = c.continuous_boundary_eps {
        marks.push(mark("continuous boundary", b, (214, 39, 40)));
    }
    if let Some(b) = c.empirical.1 {
        marks.push(mark("empirical boundary", b, (44, 160, 44)));
    }
    if let Some(b) = c.empirical.0 {
        marks.push(mark("empirical lower end", b, (44, 160, 44)));
    }
    let band = c.sampled_window.map(|w| Band {
        label: "sampled window (with delays)".into(),
        lo: w.lo,
        hi: w.hi,
    });
    marks_plot(
        path,
        "eps: certificate, boundaries, sampled window",
        "eps (log scale)",
        &marks,
        band.as_ref(),
    )
    .map_err(io_context(format!("cannot draw {}", path.display())))
}

/// `uav-stack certify`: the report as text or JSON (and the plot).
pub fn run(args: &CertifyArgs) -> Result<String, CommandError> {
    let config = Config::load(args.config.as_deref())?;
    let c = certify(&config, args)?;
    if let Some(p) = &args.plot {
        plot(&c, p)?;
    }
    Ok(if args.json {
        format!("{:#}\n", to_json(&c))
    } else {
        to_text(&c)
    })
}
