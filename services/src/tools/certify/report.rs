//! The certificate's verdict, with its scope and its checks, and the report as text, JSON and a
//! plot.
//!
//! The verdict's level:
//! * `certified`: `eps` is inside the sampled window at the **max** delays, every jitter run
//!   converges, and the stale-setpoint hold outlasts the failsafe timeout;
//! * `conditional`: inside the sampled window at the **p99.9** delays, but a check above
//!   failed (the max delays outside the window, a jitter run that does not converge, or a
//!   stale hold shorter than the failsafe timeout);
//! * `not_certified`: outside the sampled window at the p99.9 delays.
//!
//! With constant delays (given, or the configured defaults) p99.9 and max are the same delay:
//! the window is one check, not two.

use std::path::Path;

use serde_json::{Value, json};
use uav_math::sampled::{Window, WindowSearch};

use super::delays::{Level, LoopDelays};
use super::jitter_runs::Judge;
use super::{Certificate, STALE_BOUND_M};
use crate::error::{CommandError, io_context};

/// One sentence per term of the report.
pub const DEFINITIONS: [(&str, &str); 7] = [
    (
        "sampled window",
        "the eps interval in which the hover linearisation, sampled at the configured rates with \
         zero-order hold and a pure delay per loop, is stable",
    ),
    (
        "delay margin",
        "the extra delay a loop tolerates on top of the delay used, the other loop's delay \
         fixed, before the sampled loop is unstable at the configured eps",
    ),
    (
        "empirical boundary",
        "the largest eps for which the nonlinear simulation of the paper's flight converges: \
         its position error's peak over the last quarter of the sweep duration is below the \
         third quarter's (asymptotic; it lands on the linear boundary)",
    ),
    (
        "empirical settle boundary",
        "the largest eps for which the position error of the paper's flight stays below the \
         settle band over the settle window at the end of the sweep duration",
    ),
    (
        "jitter run",
        "the nonlinear simulation of the configured flight with each setpoint's and command's \
         delay drawn per cycle from the delays' distributions, rounded to physics ticks, the \
         newest arrived command winning (burst: drawn from the recorded second the sample falls \
         in)",
    ),
    (
        "stale-setpoint hold",
        "the shortest time, over position-loop deaths in the first 5 s, until the linear flight \
         on the last setpoint is 5 cm off the healthy flight (p99.9 delays)",
    ),
    (
        "lockstep point converges",
        "the real stack's peak distance from the set point over the last quarter of the run is \
         below the third quarter's, and the run did not diverge",
    ),
];

/// The verdict's level.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum VerdictLevel {
    Certified,
    Conditional,
    NotCertified,
}

impl VerdictLevel {
    pub fn name(self) -> &'static str {
        match self {
            VerdictLevel::Certified => "certified",
            VerdictLevel::Conditional => "conditional",
            VerdictLevel::NotCertified => "not_certified",
        }
    }

    fn heading(self) -> &'static str {
        match self {
            VerdictLevel::Certified => "CERTIFIED",
            VerdictLevel::Conditional => "CONDITIONAL",
            VerdictLevel::NotCertified => "NOT CERTIFIED",
        }
    }
}

/// One check of the verdict.
#[derive(Debug, Clone)]
pub struct Check {
    pub name: &'static str,
    pub passed: bool,
    pub detail: String,
}

#[derive(Debug, Clone)]
pub struct Verdict {
    pub level: VerdictLevel,
    /// The model and the delays the checks are about.
    pub scope: String,
    pub checks: Vec<Check>,
    /// `eps / eps_min` and `eps_max / eps` of the p99.9 window.
    pub factor_above_lower: Option<f64>,
    pub factor_below_upper: Option<f64>,
    pub text: String,
}

fn window_words(w: &Option<Window>, eps: f64) -> String {
    match w {
        None => format!(
            "the sampled loop is stable for no eps in {:e}..{:e}",
            WindowSearch::default().eps_min,
            WindowSearch::default().eps_max
        ),
        Some(w) if w.contains(eps) => format!(
            "eps = {eps} is inside [{:.4e}, {:.4e}], {:.2}x above its lower end and {:.2}x \
             below its upper end",
            w.lo,
            w.hi,
            eps / w.lo,
            w.hi / eps
        ),
        Some(w) => format!(
            "eps = {eps} is outside [{:.4e}, {:.4e}] ({})",
            w.lo,
            w.hi,
            if eps < w.lo {
                format!("{:.2}x below its lower end", w.lo / eps)
            } else {
                format!("{:.2}x above its upper end", eps / w.hi)
            }
        ),
    }
}

pub fn verdict(c: &Certificate) -> Verdict {
    let constant = c.delays.constant();
    let p99_9 = c.level(Level::P99_9);
    let max = c.level(Level::Max);
    let mut checks = Vec::new();
    let at = |l: &super::LevelWindow| {
        format!(
            "delays {:.3} ms attitude, {:.3} ms position: {}",
            l.attitude_delay_ms,
            l.position_delay_ms,
            window_words(&l.window, c.eps)
        )
    };
    if constant {
        checks.push(Check {
            name: "window",
            passed: p99_9.inside,
            detail: format!("sampled window at the constant {}", at(p99_9)),
        });
    } else {
        checks.push(Check {
            name: "window_p99_9",
            passed: p99_9.inside,
            detail: format!("sampled window at the p99.9 {}", at(p99_9)),
        });
        checks.push(Check {
            name: "window_max",
            passed: max.inside,
            detail: format!("sampled window at the max {}", at(max)),
        });
    }
    let converged = c.jitter.iter().filter(|r| r.converged).count();
    checks.push(Check {
        name: "jitter",
        passed: converged == c.jitter.len(),
        detail: format!(
            "{converged} of {} jitter runs converge ({})",
            c.jitter.len(),
            match c.judge {
                Judge::Paper(_) => "error envelope decays".to_string(),
                Judge::Scenario { bound_m, .. } =>
                    format!("within {bound_m} m of the flight without delays"),
            }
        ),
    });
    let stale_ok = c.stale_hold_ms > c.failsafe_timeout_ms;
    checks.push(Check {
        name: "stale_hold",
        passed: stale_ok,
        detail: format!(
            "stale-setpoint hold {}{:.1} ms {} the failsafe timeout {} ms",
            if c.stale_hold_capped { ">= " } else { "" },
            c.stale_hold_ms,
            if stale_ok { ">" } else { "<=" },
            c.failsafe_timeout_ms
        ),
    });
    let level = if !p99_9.inside {
        VerdictLevel::NotCertified
    } else if checks.iter().all(|c| c.passed) {
        VerdictLevel::Certified
    } else {
        VerdictLevel::Conditional
    };
    let t = &c.timing;
    let mut scope = format!(
        "model: the hover linearisation sampled at the configured rates (camera {} Hz, IMU {} \
         Hz, position loop {} Hz, attitude loop {} Hz, physics {} Hz), zero-order hold, a pure \
         delay per loop; delays: {}; jitter: the nonlinear single-process simulation",
        t.camera_hz,
        t.imu_hz,
        t.position_hz,
        t.attitude_hz,
        c.physics_hz,
        c.delays.scope()
    );
    if c.scenario {
        scope.push_str(
            " of the configured scenario (mission, wind, noise, limits); the linear analysis \
             does not cover the scenario: the windows, the boundaries and the stale hold are \
             those of the paper's flight (no scenario, from the default configuration's start)",
        );
    } else {
        scope.push_str(" of the paper's flight");
    }
    let failed: Vec<&str> = checks
        .iter()
        .filter(|c| !c.passed)
        .map(|c| c.name)
        .collect();
    let text = format!(
        "{}: {}{}",
        level.heading(),
        window_words(&p99_9.window, c.eps),
        if failed.is_empty() {
            "; every check passed".to_string()
        } else {
            format!("; failed: {}", failed.join(", "))
        }
    );
    let (fl, fu) = match p99_9.window {
        Some(w) => (Some(c.eps / w.lo), Some(w.hi / c.eps)),
        None => (None, None),
    };
    Verdict {
        level,
        scope,
        checks,
        factor_above_lower: fl,
        factor_below_upper: fu,
        text,
    }
}

fn window_json(w: &Option<Window>) -> Value {
    w.map_or(Value::Null, |w| json!([w.lo, w.hi]))
}

fn loop_delays_json(l: &LoopDelays) -> Value {
    json!({
        "source": l.origin.describe(),
        "p50_ms": l.p50_ms,
        "p99_9_ms": l.p99_9_ms,
        "max_ms": l.max_ms,
        "samples": l.samples,
        "intervals": l.interval_count(),
    })
}

/// The worst of a figure over the jitter runs (NaN-aware: a diverged run's NaN is worst).
fn worst(c: &Certificate, f: impl Fn(&super::JitterRun) -> f64) -> f64 {
    c.jitter.iter().map(f).fold(0.0, |a: f64, b| {
        if a.is_nan() || b.is_nan() {
            f64::NAN
        } else {
            a.max(b)
        }
    })
}

fn jitter_json(c: &Certificate) -> Value {
    json!({
        "judge": match c.judge {
            Judge::Paper(_) => "paper flight: error envelope decays; settles: below the settle band over the settle window",
            Judge::Scenario { .. } => "scenario: within scenario_bound_m of the flight without delays",
        },
        "scenario": c.scenario,
        "scenario_bound_m": match c.judge { Judge::Scenario { bound_m, .. } => json!(bound_m), Judge::Paper(_) => Value::Null },
        "duration_s": c.sweep_duration_s,
        "count": c.jitter.len(),
        "converged": c.jitter.iter().filter(|r| r.converged).count(),
        "settled": c.jitter.iter().filter(|r| r.settled == Some(true)).count(),
        "worst_final_error_m": worst(c, |r| r.final_error_m),
        "worst_tilt_deg": worst(c, |r| r.max_tilt_deg),
        "runs": c.jitter.iter().map(|r| json!({
            "label": r.label,
            "converged": r.converged,
            "settled": r.settled,
            "final_position_error_m": r.final_error_m,
            "max_tilt_deg": r.max_tilt_deg,
            "max_deviation_m": r.max_deviation_m,
            "ended": r.ended,
            "dropped_setpoints": r.dropped.0,
            "dropped_commands": r.dropped.1,
        })).collect::<Vec<_>>(),
    })
}

pub fn to_json(c: &Certificate) -> Value {
    let v = verdict(c);
    let p99_9 = c.level(Level::P99_9);
    json!({
        "eps": c.eps,
        "eps_star": c.eps_star,
        "eps_star_corrected": c.eps_star_corrected,
        "continuous_boundary_eps": c.continuous_boundary_eps,
        "sampled_window_eps": window_json(&p99_9.window),
        "sampled_window_eps_no_delay": window_json(&c.sampled_window_no_delay),
        "empirical_boundary_eps": c.empirical.1,
        "empirical_window_eps": [c.empirical.0, c.empirical.1],
        "empirical_settle_boundary_eps": c.settle_boundary,
        "empirical_sweep_duration_s": c.sweep_duration_s,
        "settle": {
            "band_m": c.settle.band_m,
            "window_s": c.settle.window_s,
            "duration_s": c.settle.duration_s,
            "computed": c.settle_computed,
        },
        "definitions": DEFINITIONS.iter().map(|(k, d)| ((*k).to_string(), json!(d))).collect::<serde_json::Map<_, _>>(),
        "rates_hz": {
            "camera": c.timing.camera_hz,
            "imu": c.timing.imu_hz,
            "position": c.timing.position_hz,
            "attitude": c.timing.attitude_hz,
            "physics": c.physics_hz,
        },
        "delay_ms": {
            "attitude": p99_9.attitude_delay_ms,
            "position": p99_9.position_delay_ms,
        },
        "delays": {
            "attitude": loop_delays_json(&c.delays.attitude),
            "position": loop_delays_json(&c.delays.position),
        },
        "levels": c.levels.iter().map(|l| json!({
            "level": l.level.name(),
            "delay_ms": {"attitude": l.attitude_delay_ms, "position": l.position_delay_ms},
            "sampled_window_eps": window_json(&l.window),
            "eps_inside": l.inside,
            "delay_margin_ms": {"attitude": l.margin_ms.0, "position": l.margin_ms.1},
        })).collect::<Vec<_>>(),
        "delay_margin_ms": {
            "attitude": p99_9.margin_ms.0,
            "position": p99_9.margin_ms.1,
        },
        "delay_margin_cap_ms": {
            "attitude": super::margin_caps_s(&c.timing).0 * 1e3,
            "position": super::margin_caps_s(&c.timing).1 * 1e3,
        },
        "stale_setpoint_hold_ms": c.stale_hold_ms,
        "stale_setpoint_hold_capped": c.stale_hold_capped,
        "stale_setpoint_bound_m": STALE_BOUND_M,
        "failsafe_timeout_ms": c.failsafe_timeout_ms,
        "jitter": jitter_json(c),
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
        "jobs": c.jobs,
        "verdict": {
            "level": v.level.name(),
            "certified": v.level == super::VerdictLevel::Certified,
            "scope": v.scope,
            "checks": v.checks.iter().map(|k| json!({
                "name": k.name,
                "passed": k.passed,
                "detail": k.detail,
            })).collect::<Vec<_>>(),
            "factor_above_lower_end": v.factor_above_lower,
            "factor_below_upper_end": v.factor_below_upper,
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

fn margin(x: Option<f64>, cap_s: f64) -> String {
    x.map_or(format!("> {:.3} ms", cap_s * 1e3), |x| format!("{x:.3} ms"))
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
    for (name, l) in [
        ("attitude", &c.delays.attitude),
        ("position", &c.delays.position),
    ] {
        line(
            &format!("{name} delay p50 / p99.9 / max"),
            format!(
                "{:.3} / {:.3} / {:.3} ms ({}{})",
                l.p50_ms,
                l.p99_9_ms,
                l.max_ms,
                l.origin.describe(),
                if l.samples > 0 {
                    format!(", {} samples", l.samples)
                } else {
                    String::new()
                }
            ),
        );
    }
    let levels = if c.delays.constant() {
        std::slice::from_ref(c.level(Level::P99_9))
    } else {
        &c.levels[..]
    };
    let caps = super::margin_caps_s(&c.timing);
    for l in levels {
        line(
            &if c.delays.constant() {
                "sampled window at the constant delays".to_string()
            } else {
                format!("sampled window at the {} delays", l.level.name())
            },
            format!(
                "{}; delay margin {} attitude, {} position",
                win(&l.window),
                margin(l.margin_ms.0, caps.0),
                margin(l.margin_ms.1, caps.1)
            ),
        );
    }
    line("sampled window, no delay", win(&c.sampled_window_no_delay));
    line(
        "stale-setpoint hold (5 cm) vs failsafe timeout",
        format!(
            "{}{:.1} ms vs {} ms",
            if c.stale_hold_capped { ">= " } else { "" },
            c.stale_hold_ms,
            c.failsafe_timeout_ms
        ),
    );
    line(
        &format!("empirical window (sim, {} s per point)", c.sweep_duration_s),
        format!("[{}, {}]", opt(c.empirical.0), opt(c.empirical.1)),
    );
    line(
        &format!(
            "empirical settle boundary ({} mm, last {} s)",
            c.settle.band_m * 1e3,
            c.settle.window_s
        ),
        if c.settle_computed {
            opt(c.settle_boundary)
        } else {
            format!(
                "not computed: the sweep duration {} s is not longer than the settle window",
                c.sweep_duration_s
            )
        },
    );
    for (name, b) in [
        ("empirical boundary / eps*", c.empirical.1),
        ("empirical settle boundary / eps*", c.settle_boundary),
    ] {
        if let Some(b) = b {
            line(
                name,
                format!(
                    "{:.0}x (corrected: {:.0}x)",
                    b / c.eps_star,
                    b / c.eps_star_corrected
                ),
            );
        }
    }
    let converged = c.jitter.iter().filter(|r| r.converged).count();
    line(
        &format!("jitter runs ({} s each)", c.sweep_duration_s),
        format!(
            "{converged} of {} converge{}; worst final error {:.3e} m, worst tilt {:.2} deg",
            c.jitter.len(),
            match c.judge {
                Judge::Paper(_) => format!(
                    ", {} settle",
                    c.jitter.iter().filter(|r| r.settled == Some(true)).count()
                ),
                Judge::Scenario { bound_m, .. } =>
                    format!(" (within {bound_m} m of the flight without delays)"),
            },
            worst(c, |r| r.final_error_m),
            worst(c, |r| r.max_tilt_deg)
        ),
    );
    for r in c.jitter.iter().filter(|r| !r.converged) {
        line(
            &format!("  jitter run {}", r.label),
            r.ended
                .clone()
                .unwrap_or_else(|| "does not converge".into()),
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
    out.push_str(&format!("scope: {}\n", v.scope));
    for k in &v.checks {
        out.push_str(&format!(
            "  [{}] {:<13} {}\n",
            if k.passed { "pass" } else { "FAIL" },
            k.name,
            k.detail
        ));
    }
    out.push_str("definitions:\n");
    for (k, d) in DEFINITIONS {
        out.push_str(&format!("  {k}: {d}.\n"));
    }
    format!("{out}verdict: {}\n", v.text)
}

/// The plot: eps on a log axis with every boundary as a vertical line and the sampled window
/// (at the p99.9 delays) as a band.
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
        marks.push(mark("empirical boundary (converges)", b, (44, 160, 44)));
    }
    if let Some(b) = c.settle_boundary {
        marks.push(mark("empirical settle boundary", b, (31, 119, 180)));
    }
    if let Some(b) = c.empirical.0 {
        marks.push(mark("empirical lower end", b, (44, 160, 44)));
    }
    let band = c.level(Level::P99_9).window.map(|w| Band {
        label: "sampled window (p99.9 delays)".into(),
        lo: w.lo,
        hi: w.hi,
    });
    marks_plot(
        path,
        "ε: certificate, boundaries, sampled window",
        "ε (log scale)",
        &marks,
        band.as_ref(),
    )
    .map_err(io_context(format!("cannot draw {}", path.display())))
}
