//! `summary.json` and the terminal report of a run.

use std::path::Path;

use uav_config::{Config, Trigger};
use uav_report::instances::merge_process;
use uav_report::run_files::{
    self, InstanceSummary, LoopReport, ProcessSummary, RedundancySummary, Releases, RunMode,
    Summary, SummaryConfig, SwitchoverReport,
};

use super::{Proc, RunOptions, faults};
use crate::error::CommandError;
use crate::loops::process::Mode;
use crate::stack::recorder::{RecorderStats, position_error_m};

/// The release grid of a process in real time: its origin (tick 0 plus the
/// loop's phase), or `None` when the loop is not released by a timer (an
/// event trigger, or lockstep).
fn grid_origin_ns(config: &Config, opts: &RunOptions, name: &str, t0_ns: u64) -> Option<u64> {
    if opts.mode != crate::loops::process::Mode::Realtime {
        return None;
    }
    let (trigger, phase_us) = match uav_config::loop_of(name) {
        "plant" => (Trigger::Timer, 0),
        "position" => (config.position.trigger, config.position.phase_us),
        _ => (config.attitude.trigger, config.attitude.phase_us),
    };
    (trigger == Trigger::Timer).then_some(t0_ns + phase_us * 1000)
}

/// The release accounting of one instance's loop on the grid that starts at `origin_ns`
/// (`None`: no grid, or no figures).
fn releases(l: Option<&LoopReport>, origin_ns: Option<u64>) -> Option<Releases> {
    let (l, origin) = (l.filter(|l| l.cycles > 0)?, origin_ns?);
    let index = |ns: u64| ns.saturating_sub(origin) / l.period_ns;
    let (first, last) = (index(l.first_release_ns), index(l.last_release_ns));
    Some(Releases {
        first_index: first,
        last_index: last,
        due: last - first + 1,
        ran: l.cycles,
        skipped: l.skipped,
    })
}

/// The releases of several instances: summed, from the first's first index to the last's last.
fn sum_releases(each: impl Iterator<Item = Releases>) -> Option<Releases> {
    each.reduce(|a, b| Releases {
        first_index: a.first_index,
        last_index: b.last_index,
        due: a.due + b.due,
        ran: a.ran + b.ran,
        skipped: a.skipped + b.skipped,
    })
}

/// Seconds of a `CLOCK_MONOTONIC` time since the stack's time origin.
fn since_t0_s(ns: u64, t0_ns: u64) -> f64 {
    (ns as f64 - t0_ns as f64) * 1e-9
}

/// Merges process `p`'s instances into the run's files and its `summary.json` entry.
fn process_summary(
    config: &Config,
    opts: &RunOptions,
    dir: &Path,
    p: &Proc,
    t0_ns: u64,
) -> Result<ProcessSummary, CommandError> {
    let merged = merge_process(dir, p.name, p.instance + 1).map_err(|e| {
        CommandError::Failed(format!("cannot merge the figures of uav-{}: {e}", p.name))
    })?;
    let origin = grid_origin_ns(config, opts, p.name, t0_ns);
    let instances: Vec<InstanceSummary> = merged
        .instances
        .iter()
        .map(|i| {
            let exit_seen_ns = p.exit_seen_ns.get(&i.instance).copied();
            let s = i.stats.as_ref();
            let recorded_until_ns = s.map(|s| s.recorded_until_ns);
            let complete = s.is_some_and(|s| s.complete);
            InstanceSummary {
                instance: i.instance,
                pid: s.map_or(0, |s| s.pid),
                cycles: s.map_or(0, |s| s.counts.cycles),
                published: s.map_or(0, |s| s.counts.published),
                skipped_releases: s.map_or(0, |s| s.counts.skipped_releases),
                rejected: s.map(|s| s.rejected.clone()).unwrap_or_default(),
                releases: releases(i.report.as_ref(), origin),
                samples: i.samples.clone(),
                complete,
                recorded_until_s: recorded_until_ns.map(|ns| since_t0_s(ns, t0_ns)),
                exit_seen_s: exit_seen_ns.map(|ns| since_t0_s(ns, t0_ns)),
                unrecorded_ms: match (complete, exit_seen_ns, recorded_until_ns) {
                    (false, Some(exit), Some(until)) => Some(since_t0_s(exit, until) * 1e3),
                    _ => None,
                },
                cpu_s: s.map(|s| s.cpu_s),
                arbitration: s.and_then(|s| s.arbitration.clone()),
            }
        })
        .collect();
    let stats = merged.stats;
    Ok(ProcessSummary {
        releases: sum_releases(instances.iter().filter_map(|i| i.releases)),
        name: stats.name,
        pid: stats.pid,
        cycles: stats.counts.cycles,
        rate_hz: stats.rate_hz,
        configured_rate_hz: config.rate_hz(p.name),
        skipped_releases: stats.counts.skipped_releases,
        published: stats.counts.published,
        rejected: stats.rejected,
        restarts: u64::from(p.instance),
        rt: stats.rt,
        cpu_s: instances.iter().filter_map(|i| i.cpu_s).sum(),
        instances,
    })
}

/// The `redundancy` block of a run with a hot-standby loop: every consumer instance's
/// switch-overs (sorted by time), its comparisons, every process's CPU time.
fn redundancy(
    config: &Config,
    processes: &[ProcessSummary],
    t0_ns: u64,
) -> Option<RedundancySummary> {
    let r = &config.redundancy;
    if !(r.hot_standby("position") || r.hot_standby("attitude")) {
        return None;
    }
    let kind = |name| {
        if r.hot_standby(name) {
            "hot-standby"
        } else {
            "single"
        }
    };
    let mut out = RedundancySummary {
        position: kind("position").into(),
        attitude: kind("attitude").into(),
        ..RedundancySummary::default()
    };
    for p in processes {
        out.cpu_s.insert(p.name.clone(), p.cpu_s);
        for i in &p.instances {
            let Some(a) = &i.arbitration else { continue };
            out.compared += a.compared;
            out.disagreements += a.disagreements;
            let loop_name = if a.input == "actuator" {
                "attitude"
            } else {
                "position"
            };
            out.switchovers
                .extend(a.switchovers.iter().map(|s| SwitchoverReport {
                    loop_name: loop_name.into(),
                    consumer: p.name.clone(),
                    consumer_instance: i.instance,
                    at_s: since_t0_s(s.first_new_ns, t0_ns),
                    declared_s: since_t0_s(s.declared_ns, t0_ns),
                    record: s.clone(),
                }));
        }
    }
    out.switchovers.sort_by(|a, b| a.at_s.total_cmp(&b.at_s));
    Some(out)
}

/// Every process's instances merged into the run's files (see
/// [`uav_report::instances::merge_process`]), and their `summary.json` entries.
pub(super) fn process_summaries(
    config: &Config,
    opts: &RunOptions,
    dir: &Path,
    procs: &[Proc],
    t0_ns: u64,
) -> Result<Vec<ProcessSummary>, CommandError> {
    procs
        .iter()
        .map(|p| process_summary(config, opts, dir, p, t0_ns))
        .collect()
}

/// `summary.json` of `processes` (see [`process_summaries`]) without what the report adds
/// after it (`diverged`, `crashed`, `latency`, `plots`: empty here).
#[allow(clippy::too_many_arguments)]
pub(super) fn summary(
    config: &Config,
    opts: &RunOptions,
    run_id: &str,
    processes: Vec<ProcessSummary>,
    rec: &RecorderStats,
    wall_s: f64,
    restarts: usize,
    analysis: &faults::Analysis,
    t0_ns: u64,
) -> Summary {
    // A flight that ended before its first truth row (it diverged at tick 0) flew no time and
    // has no final state: its error and tilt are null in the file.
    let last = rec.last_truth;
    let duration_s = last.map_or(0.0, |t| t.t_s);
    let mut realtime_refused: Vec<String> = Vec::new();
    for entry in &processes {
        for line in &entry.rt {
            // "<process>: rt: <step> refused (...)": each step once for the whole stack (the
            // first process's line; mlockall's figures differ a little between processes).
            let step = line.split_once("rt: ").map_or(line.as_str(), |(_, s)| s);
            let kind = step.split(" refused ").next().unwrap_or(step);
            let kind = kind.split(" limited: ").next().unwrap_or(kind);
            if kind != step && !realtime_refused.iter().any(|r| r.starts_with(kind)) {
                realtime_refused.push(step.to_string());
            }
        }
    }
    let redundancy = redundancy(config, &processes, t0_ns);
    let mut faults = analysis.faults.clone();
    if let Some(r) = &redundancy {
        faults::attach_switchovers(&mut faults, &r.switchovers);
    }
    Summary {
        run_id: run_id.to_string(),
        mode: match opts.mode {
            Mode::Realtime => RunMode::Realtime,
            Mode::Lockstep => RunMode::Lockstep,
        },
        duration_s,
        wall_s,
        speed_x_real_time: duration_s / wall_s,
        phases_s: uav_report::run_files::Phases::default(),
        final_position_error_m: last.map_or(f64::NAN, |t| position_error_m(&t, &config.scenario())),
        max_tilt_deg: last.map_or(f64::NAN, |_| rec.max_tilt_deg),
        thrust_min_n: rec.thrust_min_n,
        thrust_max_n: rec.thrust_max_n,
        processes,
        restarts: restarts as u64,
        realtime_refused,
        kills: opts.kills.clone(),
        freezes: opts.freezes.clone(),
        faults,
        redundancy,
        baseline_deviation_m: analysis.baseline_deviation_m,
        baseline_tilt_deviation_deg: analysis.baseline_tilt_deviation_deg,
        failsafe_stages: crate::events::failsafe_stages(&rec.events, &config.rates()),
        recorder: rec.counts.clone(),
        config: SummaryConfig {
            eps: config.attitude.eps,
            position_trigger: config.position.trigger,
            attitude_trigger: config.attitude.trigger,
        },
        diverged: None,
        crashed: None,
        latency: Default::default(),
        plots: Vec::new(),
        verdict: Default::default(),
    }
}

/// The `latency.md` section on instances: each process's starts, what each one's figures count
/// (the rows above merge them), and what a killed one's miss.
pub(super) fn instances_markdown(processes: &[ProcessSummary]) -> String {
    let mut s = String::from(
        "\n## Instances\n\nEach start of a process keeps its own figures; the rows above are \
         their exact merge. A killed instance's figures stop at its last second \
         (`unrecorded`: from there to its exit).\n\n\
         | process | instance | pid | cycles | response n | complete | unrecorded (ms) |\n\
         |---|---:|---:|---:|---:|---|---:|\n",
    );
    for p in processes {
        for i in &p.instances {
            let n = i.samples.get("response").copied().unwrap_or(0);
            let lost = i.unrecorded_ms.map_or("".into(), |ms| format!("{ms:.0}"));
            let done = if i.complete { "yes" } else { "no" };
            s.push_str(&format!(
                "| {} | {} | {} | {} | {n} | {done} | {lost} |\n",
                p.name, i.instance, i.pid, i.cycles
            ));
        }
    }
    s
}

/// A length for the terminal: millimetres under a metre, else metres.
fn length(m: f64) -> String {
    if m.abs() < 1.0 {
        format!("{:.1} mm", m * 1e3)
    } else {
        format!("{m:.3} m")
    }
}

fn or_na(v: Option<f64>, show: impl Fn(f64) -> String) -> String {
    v.map_or("n/a".into(), show)
}

/// One line: the baseline deviation from the nominal flight and what the faults cost (each
/// fault for up to three, else the worst and the count rejoined).
fn deviation_line(s: &Summary) -> String {
    let baseline = or_na(s.baseline_deviation_m, length);
    let mut line = format!("  deviation from the nominal flight: baseline {baseline}");
    if let Some(band) = s.faults.first().map(|f| f.rejoin_band_m) {
        let cost = |f: &run_files::FaultReport| {
            format!(
                "{} / {}",
                or_na(f.max_deviation_m, length),
                or_na(f.max_tilt_deviation_deg, |d| format!("{d:.2} deg"))
            )
        };
        let rejoined =
            |f: &run_files::FaultReport| or_na(f.rejoin_s, |t| format!("rejoined after {t:.2} s"));
        line.push_str(&format!("; faults (rejoin band {}): ", length(band)));
        if s.faults.len() <= 3 {
            let each: Vec<String> = s
                .faults
                .iter()
                .map(|f| {
                    let rejoin = match f.rejoin_s {
                        Some(_) => rejoined(f),
                        None => "not rejoined".into(),
                    };
                    format!("{}@{:.2} s {}, {rejoin}", f.process, f.kill_sim_s, cost(f))
                })
                .collect();
            line.push_str(&each.join("; "));
        } else {
            let worst = s.faults.iter().max_by(|a, b| {
                let d = |f: &run_files::FaultReport| f.max_deviation_m.unwrap_or(f64::NEG_INFINITY);
                d(a).total_cmp(&d(b))
            });
            let back: Vec<f64> = s.faults.iter().filter_map(|f| f.rejoin_s).collect();
            if let Some(w) = worst {
                line.push_str(&format!(
                    "largest {} ({}@{:.2} s); ",
                    cost(w),
                    w.process,
                    w.kill_sim_s
                ));
            }
            line.push_str(&format!("{} of {} rejoined", back.len(), s.faults.len()));
            if let Some(slowest) = back.iter().copied().reduce(f64::max) {
                line.push_str(&format!(", the slowest after {slowest:.2} s"));
            }
        }
    }
    line.push('\n');
    line
}

pub(super) fn summary_text(s: &Summary, dir: &Path) -> String {
    let mode = match s.mode {
        RunMode::Realtime => "realtime",
        RunMode::Lockstep => "lockstep",
    };
    let mut out = format!(
        "run {} ({}): {:.2} s simulated in {:.2} s wall ({:.2}x real time)\n",
        s.run_id, mode, s.duration_s, s.wall_s, s.speed_x_real_time,
    );
    if s.recorder.truth_rows == 0 {
        out.push_str("  no truth row: the flight ended before its first\n");
    } else {
        out.push_str(&format!(
            "  final position error   {:.3e} m\n\
             \x20 largest tilt           {:.3} deg\n\
             \x20 thrust range           {:.4} .. {:.4} N\n",
            s.final_position_error_m, s.max_tilt_deg, s.thrust_min_n, s.thrust_max_n,
        ));
    }
    if let Some(d) = &s.diverged {
        out.push_str(&format!("  flight ended: {}\n", d.message));
    }
    if let Some(c) = &s.crashed {
        out.push_str(&format!("  flight ended: {}\n", c.message));
    }
    out.push_str(&deviation_line(s));
    for f in s.faults.iter().take(MAX_FAULT_LINES) {
        out.push_str(&fault_line(f));
    }
    if s.faults.len() > MAX_FAULT_LINES {
        out.push_str(&format!(
            "  ... and {} more faults (summary.json `faults`)\n",
            s.faults.len() - MAX_FAULT_LINES
        ));
    }
    if let Some(r) = &s.redundancy {
        out.push_str(&redundancy_line(r));
    }
    for p in &s.processes {
        // pid and cycles unpadded: the line as it has always been printed (the widths this
        // format once had were never applied to the JSON values it printed).
        let restarted = match p.restarts {
            0 => String::new(),
            n => format!(", {n} restart(s): {} instances", n + 1),
        };
        out.push_str(&format!(
            "  {:<9} pid {} {} cycles at {:>8.2} Hz (configured {} Hz), {} skipped releases{restarted}\n",
            p.name, p.pid, p.cycles, p.rate_hz, p.configured_rate_hz, p.skipped_releases,
        ));
    }
    for step in &s.realtime_refused {
        out.push_str(&format!("  real-time: {step}\n"));
    }
    let r = &s.recorder;
    out.push_str(&format!(
        "  recorded {} truth, {} setpoint, {} actuator rows; lost {} / {} / {}\n",
        r.truth_rows,
        r.setpoint_rows,
        r.actuator_rows,
        r.truth_lost,
        r.setpoint_lost,
        r.actuator_lost
    ));
    if r.setpoint_malformed + r.actuator_malformed > 0 {
        out.push_str(&format!(
            "  not recorded, malformed: {} setpoints, {} actuator commands\n",
            r.setpoint_malformed, r.actuator_malformed
        ));
    }
    {
        out.push_str(
            "  latency (us)            wake-up p50 / p99 / p99.9    response p99.9    misses\n",
        );
        for name in ["plant", "position", "position-b", "attitude", "attitude-b"] {
            let Some(m) = s.latency.0.get(name) else {
                continue;
            };
            let us = |metric: &str, q: fn(&run_files::MetricSummary) -> u64| {
                m.get(metric)
                    .map_or("n/a".to_string(), |v| format!("{:.0}", q(v) as f64 / 1e3))
            };
            let misses = m
                .get("response")
                .map_or("null".to_string(), |v| v.misses.to_string());
            out.push_str(&format!(
                "  {:<9}               {:>6} / {:>6} / {:>6}    {:>8}          {}\n",
                name,
                us("wakeup_lateness", |v| v.p.p50_ns),
                us("wakeup_lateness", |v| v.p.p99_ns),
                us("wakeup_lateness", |v| v.p.p99_9_ns),
                us("response", |v| v.p.p99_9_ns),
                misses,
            ));
        }
        out.push_str(&format!(
            "  full table: {}\n",
            dir.join("latency.md").display()
        ));
    }
    out.push_str(&super::verdict::text(
        &s.verdict,
        s.mode == RunMode::Lockstep,
    ));
    out.push_str(&format!("run directory: {}\n", dir.display()));
    out
}

/// Faults listed one per line in the report; the rest are counted.
const MAX_FAULT_LINES: usize = 10;

/// One fault for the report: what, when, how it ended, and how fast the stack saw and mended it
/// (wall-clock ms from the kill; what it cost the flight is on the deviation line).
fn fault_line(f: &run_files::FaultReport) -> String {
    let ms = |v: Option<f64>| v.map_or("n/a".into(), |v| format!("{v:.0} ms"));
    let how = match f.kind {
        run_files::FaultKind::Hang => {
            format!("hung, found by the watchdog after {}", ms(f.hang_detect_ms))
        }
        run_files::FaultKind::Signal if f.external => "killed from outside".into(),
        run_files::FaultKind::Signal => "killed".into(),
        run_files::FaultKind::Exit => "exited".into(),
    };
    format!(
        "  fault: {} {how} at {:.2} s: detected {}, exit seen {}, restarted {}, back {}{}\n",
        f.process,
        f.kill_at_s,
        ms(f.detect_ms),
        ms(f.exit_seen_ms),
        ms(f.restart_ms),
        ms(f.back_ms),
        match f.switchover_ms {
            Some(sw) => format!(
                ", switched to the standby in {sw:.2} ms (longest command gap {:.2} ms)",
                f.longest_gap_ms.unwrap_or(f64::NAN)
            ),
            None if f.failsafe => ", failsafe held".into(),
            None => String::new(),
        },
    )
}

/// The hot-standby line: switch-overs, agreement, each replica's CPU time.
fn redundancy_line(r: &RedundancySummary) -> String {
    let cpu: Vec<String> = r
        .cpu_s
        .iter()
        .map(|(p, s)| format!("{p} {:.2} s", s))
        .collect();
    format!(
        "  hot standby (position {}, attitude {}): {} switch-over(s); {} of {} second answers \
         differed from the first; CPU {}\n",
        r.position,
        r.attitude,
        r.switchovers.len(),
        r.disagreements,
        r.compared,
        cpu.join(", ")
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use uav_report::run_files::{Crashed, FaultReport};

    fn summary(faults: Vec<FaultReport>, baseline_deviation_m: Option<f64>) -> Summary {
        Summary {
            run_id: "r".into(),
            mode: RunMode::Realtime,
            duration_s: 10.0,
            wall_s: 10.0,
            phases_s: Default::default(),
            speed_x_real_time: 1.0,
            final_position_error_m: 0.0,
            max_tilt_deg: 0.0,
            thrust_min_n: 0.0,
            thrust_max_n: 0.0,
            processes: Vec::new(),
            restarts: 0,
            realtime_refused: Vec::new(),
            kills: Vec::new(),
            freezes: Vec::new(),
            faults,
            redundancy: None,
            recorder: Default::default(),
            config: SummaryConfig {
                eps: 0.1,
                position_trigger: Trigger::Timer,
                attitude_trigger: Trigger::Timer,
            },
            diverged: None,
            crashed: None,
            baseline_deviation_m,
            baseline_tilt_deviation_deg: None,
            failsafe_stages: Vec::new(),
            latency: Default::default(),
            plots: Vec::new(),
            verdict: Default::default(),
        }
    }

    fn fault(process: &str, at_s: f64, dev_m: f64, rejoin_s: Option<f64>) -> FaultReport {
        FaultReport {
            process: process.into(),
            switchover_ms: None,
            longest_gap_ms: None,
            kill_at_s: at_s,
            external: false,
            kind: run_files::FaultKind::Signal,
            kill_tick: (at_s * 4000.0) as u64,
            kill_sim_s: at_s,
            window_sim_s: 1.0,
            detect_ms: None,
            hang_detect_ms: None,
            exit_seen_ms: None,
            restart_ms: None,
            back_ms: None,
            failsafe: true,
            max_tilt_deg: 1.0,
            deviation_at_kill_m: Some(0.0),
            max_deviation_m: Some(dev_m),
            max_tilt_deviation_deg: Some(1.5),
            rejoin_s,
            rejoin_band_m: 0.05,
        }
    }

    fn line_of(s: &Summary) -> String {
        let text = summary_text(s, Path::new("/run"));
        let lines: Vec<&str> = text.lines().filter(|l| l.contains("nominal")).collect();
        assert_eq!(lines.len(), 1, "one line: {text}");
        lines[0].to_string()
    }

    #[test]
    fn the_terminal_says_the_baseline_and_each_faults_cost_in_one_line() {
        assert_eq!(
            line_of(&summary(Vec::new(), Some(0.0031))),
            "  deviation from the nominal flight: baseline 3.1 mm"
        );
        assert_eq!(
            line_of(&summary(Vec::new(), None)),
            "  deviation from the nominal flight: baseline n/a"
        );
        let two = summary(
            vec![
                fault("position", 6.0, 0.0123, Some(0.84)),
                fault("plant", 12.0, 1.5, None),
            ],
            Some(0.0031),
        );
        assert_eq!(
            line_of(&two),
            "  deviation from the nominal flight: baseline 3.1 mm; faults (rejoin band 50.0 mm): \
             position@6.00 s 12.3 mm / 1.50 deg, rejoined after 0.84 s; \
             plant@12.00 s 1.500 m / 1.50 deg, not rejoined"
        );
        let many = summary(
            (0..5)
                .map(|i| {
                    fault(
                        "attitude",
                        2.0 + f64::from(i),
                        0.01 * f64::from(i),
                        Some(0.1 * f64::from(i)),
                    )
                })
                .chain([fault("plant", 8.0, 0.002, None)])
                .collect(),
            Some(0.001),
        );
        assert_eq!(
            line_of(&many),
            "  deviation from the nominal flight: baseline 1.0 mm; faults (rejoin band 50.0 mm): \
             largest 40.0 mm / 1.50 deg (attitude@6.00 s); 5 of 6 rejoined, the slowest after 0.40 s"
        );
    }

    #[test]
    fn each_fault_is_one_line_with_its_times() {
        let mut f = fault("attitude", 6.0, 0.01, Some(0.2));
        (f.detect_ms, f.exit_seen_ms, f.restart_ms, f.back_ms) =
            (Some(3.2), Some(4.0), Some(27.4), Some(45.0));
        let mut hang = fault("position", 9.0, 0.01, Some(0.2));
        hang.kind = run_files::FaultKind::Hang;
        hang.hang_detect_ms = Some(205.0);
        let text = summary_text(&summary(vec![f, hang], Some(0.001)), Path::new("/run"));
        let lines: Vec<&str> = text.lines().filter(|l| l.starts_with("  fault:")).collect();
        assert_eq!(
            lines,
            [
                "  fault: attitude killed at 6.00 s: detected 3 ms, exit seen 4 ms, restarted 27 ms, back 45 ms, failsafe held",
                "  fault: position hung, found by the watchdog after 205 ms at 9.00 s: detected n/a, exit seen n/a, restarted n/a, back n/a, failsafe held",
            ]
        );
    }

    #[test]
    fn a_crash_is_one_line_of_the_terminal_report() {
        let mut s = summary(Vec::new(), Some(0.0));
        s.crashed = Some(Crashed {
            message: "crashed at t = 12.345 s: hit the ground at 3.25 m/s".into(),
            at: None,
        });
        let text = summary_text(&s, Path::new("/run"));
        let said: Vec<&str> = text.lines().filter(|l| l.contains("crashed")).collect();
        assert_eq!(
            said,
            ["  flight ended: crashed at t = 12.345 s: hit the ground at 3.25 m/s"]
        );
    }
}
