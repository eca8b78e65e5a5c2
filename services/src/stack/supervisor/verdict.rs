//! The verdict of a flight (`summary.json` `verdict` and the last lines of the report): the
//! run's own figures judged by `[verdict]` and by the pre-flight stability check.

use std::path::Path;

use uav_config::Config;
use uav_report::latency::sum_of_intervals;
use uav_report::run_files::{
    DeadlineVerdict, DelayMarginVerdict, FaultsVerdict, StabilityVerdict, Summary, Verdict,
};

use crate::tools::certify::{
    ATTITUDE_DELAY_METRIC, POSITION_DELAY_METRIC, Preflight, delay_histogram_file,
};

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
            delay_margins: Vec::new(),
        },
    }
}

/// Each controller loop's measured delays in the run directory `dir` against the delay the
/// pre-flight analysis says it tolerates (see [`DelayMarginVerdict`]); a loop whose histogram
/// is missing or empty is left out.
pub fn delay_margins(dir: &Path, pre: &Preflight) -> Vec<DelayMarginVerdict> {
    [
        (
            "attitude",
            ATTITUDE_DELAY_METRIC,
            pre.attitude_delay_ms,
            pre.attitude_tolerated_ms,
            pre.attitude_margin_cap_ms,
        ),
        (
            "position",
            POSITION_DELAY_METRIC,
            pre.position_delay_ms,
            pre.position_tolerated_ms,
            pre.position_margin_cap_ms,
        ),
    ]
    .into_iter()
    .filter_map(|(loop_name, which, used, tolerated, cap)| {
        let (process, metric) = which;
        let file = dir.join(delay_histogram_file(which));
        let h = sum_of_intervals(&std::fs::read_to_string(file).ok()?).ok()?;
        if h.is_empty() {
            return None;
        }
        let max_ms = h.max() as f64 / 1e6;
        let over = tolerated.map_or(0, |t| {
            let ns = (t * 1e6) as u64;
            h.len() - h.count_between(0, ns)
        });
        Some(DelayMarginVerdict {
            loop_name: loop_name.into(),
            metric: format!("{process}.{metric}"),
            delay_used_ms: used,
            margin_ms: tolerated.map(|t| t - used),
            margin_cap_ms: cap,
            tolerated_ms: tolerated,
            samples: h.len(),
            over,
            max_ms,
            tail_inside: tolerated.is_none_or(|t| max_ms <= t),
        })
    })
    .collect()
}

/// The delay-margin lines of the report.
pub fn delay_margin_lines(margins: &[DelayMarginVerdict]) -> Vec<String> {
    margins
        .iter()
        .map(|m| match m.tolerated_ms {
            Some(t) => format!(
                "{} loop: {} of {} delays ({}) over the {t:.3} ms it tolerates; max {:.3} ms, \
                 tail {}",
                m.loop_name,
                m.over,
                m.samples,
                m.metric,
                m.max_ms,
                if m.tail_inside { "inside" } else { "OUTSIDE" }
            ),
            None => format!(
                "{} loop: it tolerates more than the {:.3} ms the analysis \
                 checks; {} delays ({}), max {:.3} ms",
                m.loop_name,
                m.delay_used_ms + m.margin_cap_ms,
                m.samples,
                m.metric,
                m.max_ms
            ),
        })
        .collect()
}

/// `latency.md`'s section on the delays that matter to stability.
pub fn delay_margin_markdown(margins: &[DelayMarginVerdict], eps: f64) -> String {
    if margins.is_empty() {
        return String::new();
    }
    let mut out = format!(
        "\n## Delays against the stability margin\n\nThe largest delay each controller loop \
         tolerates at eps {eps} (the sampled-loop analysis of this configuration: the default \
         delay plus the delay margin, the other loop at its default delay; `uav-stack certify` \
         for the full check), and the run's delays over it.\n\n\
         | loop | delay | tolerated (ms) | over | samples | max (ms) | tail |\n\
         |---|---|---:|---:|---:|---:|---|\n"
    );
    for m in margins {
        out.push_str(&format!(
            "| {} | `{}` | {} | {} | {} | {:.3} | {} |\n",
            m.loop_name,
            m.metric,
            m.tolerated_ms.map_or(
                format!("> {:.3}", m.delay_used_ms + m.margin_cap_ms),
                |t| format!("{t:.3}")
            ),
            m.over,
            m.samples,
            m.max_ms,
            if m.tail_inside { "inside" } else { "outside" }
        ));
    }
    out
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
    // NaN: no truth row was flown (the flight diverged at its first tick).
    let error = match v.final_position_error_m {
        e if e.is_nan() => "none (no truth row)".to_string(),
        e => length(e),
    };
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
    for line in delay_margin_lines(&st.delay_margins) {
        out.push_str(&format!("  stability margin, {line}\n"));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn delays_over_the_tolerated_delay_are_counted_from_the_run_histograms() {
        let dir = uav_runtime::scratch_path("verdict-margins");
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let mut h = uav_runtime::latency::new_histogram();
        h.record_n(300_000, 990).unwrap();
        h.record_n(9_000_000, 10).unwrap();
        let file = delay_histogram_file(ATTITUDE_DELAY_METRIC);
        let text = uav_report::latency::to_interval_log(
            &h,
            file.trim_end_matches(".hlog"),
            std::time::Duration::from_secs(1),
        )
        .unwrap();
        std::fs::write(dir.join(file), text).unwrap();
        let pre = Preflight {
            eps: 0.1,
            window: None,
            inside: true,
            attitude_delay_ms: 0.4,
            position_delay_ms: 0.65,
            attitude_tolerated_ms: Some(7.7),
            position_tolerated_ms: Some(300.0),
            attitude_margin_cap_ms: 40.0,
            position_margin_cap_ms: 800.0,
        };
        // No position histogram: that loop is left out.
        let m = delay_margins(&dir, &pre);
        assert_eq!(m.len(), 1);
        assert_eq!(
            (m[0].loop_name.as_str(), m[0].samples, m[0].over),
            ("attitude", 1000, 10)
        );
        assert!(!m[0].tail_inside);
        assert!((m[0].margin_ms.unwrap() - 7.3).abs() < 1e-9);
        let lines = delay_margin_lines(&m);
        assert!(lines[0].contains("10 of 1000 delays"), "{lines:?}");
        assert!(lines[0].contains("tail OUTSIDE"), "{lines:?}");
        let tolerant = Preflight {
            attitude_tolerated_ms: None,
            ..pre
        };
        let m = delay_margins(&dir, &tolerant);
        assert_eq!((m[0].over, m[0].tail_inside), (0, true));
        let _ = std::fs::remove_dir_all(&dir);
    }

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
