//! The verdict of a flight (`summary.json` `verdict` and the last lines of the report): the
//! run's own figures judged by `[verdict]` and by the pre-flight stability check.

use uav_config::Config;
use uav_report::run_files::{DeadlineVerdict, FaultsVerdict, StabilityVerdict, Summary, Verdict};

use crate::tools::certify::Preflight;

/// Judges the run summarised in `s` (its faults, latency and processes filled in).
pub fn of(s: &Summary, config: &Config, pre: &Preflight) -> Verdict {
    let bound = config.verdict.converged_within_m;
    let ended_in_flight = s.diverged.is_none() && s.crashed.is_none();
    let deadlines: Vec<DeadlineVerdict> = s
        .processes
        .iter()
        .map(|p| {
            let response = s.latency.metric(&p.name, "response");
            let misses = response.map_or(0, |m| m.misses);
            let releases = p.cycles + p.skipped_releases;
            DeadlineVerdict {
                process: p.name.clone(),
                misses,
                releases,
                miss_percent: uav_report::latency::miss_percent(misses, releases),
                deadline_us: config.deadline_ns(&p.name) as f64 / 1e3,
                longest_miss_run: response.map_or(0, |m| m.longest_miss_run),
            }
        })
        .collect();
    let budget = config.verdict.deadline_miss_budget();
    let within = budget.map(|b| deadlines.iter().all(|d| d.miss_percent <= b));
    let count = |f: fn(&uav_report::run_files::FaultReport) -> bool| {
        s.faults.iter().filter(|x| f(x)).count() as u64
    };
    Verdict {
        converged: ended_in_flight && s.final_position_error_m <= bound,
        converged_within_m: bound,
        final_position_error_m: s.final_position_error_m,
        deadlines,
        deadline_miss_budget_percent: budget,
        deadlines_within_budget: within,
        faults: FaultsVerdict {
            count: s.faults.len() as u64,
            detected: count(|f| f.detect_ms.is_some()),
            restarted: count(|f| f.restart_ms.is_some()),
            recovered: count(|f| f.back_ms.is_some() && f.rejoin_s.is_some()),
        },
        stability: StabilityVerdict {
            eps: pre.eps,
            inside_window: pre.inside,
            window_lo: pre.window.as_ref().map(|w| w.lo),
            window_hi: pre.window.as_ref().map(|w| w.hi),
            attitude_delay_ms: pre.attitude_delay_ms,
            position_delay_ms: pre.position_delay_ms,
        },
    }
}

/// A length for a person: millimetres under a metre, else metres.
fn length(m: f64) -> String {
    if !m.is_finite() {
        format!("{m}")
    } else if m.abs() < 1.0 {
        format!("{:.1} mm", m * 1e3)
    } else {
        format!("{m:.3} m")
    }
}

/// The verdict's lines for the end of the report (`lockstep`: the deadlines are then of a
/// flight that did not run on the clock, and are said to be).
pub fn text(v: &Verdict, lockstep: bool) -> String {
    let mut out = String::from("verdict:\n");
    let error = length(v.final_position_error_m);
    let bound = length(v.converged_within_m);
    if v.converged {
        out.push_str(&format!(
            "  converged: final error {error}, within {bound} of the set point\n"
        ));
    } else {
        out.push_str(&format!(
            "  NOT converged: final error {error}, bound {bound} ([verdict] converged_within_m)\n"
        ));
    }
    if lockstep {
        out.push_str("  deadlines (lockstep: not on the clock, for the record only)\n");
    }
    for d in &v.deadlines {
        out.push_str(&format!(
            "  deadlines {:<9} {} misses of {} releases ({:.3} %) over {:.0} us, longest run {}\n",
            d.process, d.misses, d.releases, d.miss_percent, d.deadline_us, d.longest_miss_run
        ));
    }
    match (v.deadline_miss_budget_percent, v.deadlines_within_budget) {
        (Some(b), Some(true)) => out.push_str(&format!("  every loop within the {b} % budget\n")),
        (Some(b), _) => out.push_str(&format!("  OVER the deadline-miss budget of {b} %\n")),
        _ => {}
    }
    let f = &v.faults;
    if f.count > 0 {
        out.push_str(&format!(
            "  faults: {} ({} detected, {} restarted, {} recovered)\n",
            f.count, f.detected, f.restarted, f.recovered
        ));
    } else {
        out.push_str("  faults: none\n");
    }
    let st = &v.stability;
    let window = match (st.window_lo, st.window_hi) {
        (Some(lo), Some(hi)) => format!("[{lo:.4e}, {hi:.4e}]"),
        _ => "(empty)".into(),
    };
    out.push_str(&format!(
        "  stability: eps {} {} the sampled-loop window {window} at the configured rates\n",
        st.eps,
        if st.inside_window {
            "inside"
        } else {
            "OUTSIDE"
        }
    ));
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_text_says_what_held_and_what_did_not() {
        let mut v = Verdict {
            converged: true,
            converged_within_m: 0.05,
            final_position_error_m: 7.6e-5,
            deadlines: vec![DeadlineVerdict {
                process: "plant".into(),
                misses: 60,
                releases: 24_000,
                miss_percent: 0.25,
                deadline_us: 250.0,
                longest_miss_run: 3,
            }],
            stability: StabilityVerdict {
                eps: 0.1,
                inside_window: true,
                window_lo: Some(7.5e-3),
                window_hi: Some(1.63),
                ..Default::default()
            },
            ..Default::default()
        };
        let t = text(&v, false);
        assert!(
            t.contains("converged: final error 0.1 mm, within 50.0 mm"),
            "{t}"
        );
        assert!(
            t.contains("60 misses of 24000 releases (0.250 %) over 250 us"),
            "{t}"
        );
        assert!(
            t.contains("faults: none") && t.contains("eps 0.1 inside"),
            "{t}"
        );
        v.converged = false;
        v.stability.inside_window = false;
        v.deadline_miss_budget_percent = Some(0.1);
        v.deadlines_within_budget = Some(false);
        let t = text(&v, true);
        assert!(t.contains("lockstep: not on the clock"), "{t}");
        assert!(t.contains("NOT converged") && t.contains("OUTSIDE"), "{t}");
        assert!(t.contains("OVER the deadline-miss budget of 0.1 %"), "{t}");
    }
}
