//! `summary.json` and the terminal report of a run.

use std::path::Path;

use serde::Deserialize;
use serde_json::json;
use uav_config::{Config, Trigger};

use super::{Proc, RunOptions, faults};
use crate::error::CommandError;
use crate::loops::process::ProcessStats;
use crate::stack::recorder::{RecorderStats, position_error_m};

/// What the release accounting reads of a loop in `<process>.latency.json`.
#[derive(Debug, Deserialize)]
struct LoopCounts {
    period_ns: u64,
    cycles: u64,
    skipped: u64,
    first_release_ns: u64,
    last_release_ns: u64,
}

#[derive(Debug, Deserialize)]
struct LatencyReport {
    loops: Vec<LoopCounts>,
}

/// The release grid of a process in real time: its origin (tick 0 plus the
/// loop's phase), or `None` when the loop is not released by a timer (an
/// event trigger, or lockstep).
fn grid_origin_ns(config: &Config, opts: &RunOptions, name: &str, t0_ns: u64) -> Option<u64> {
    if opts.mode != crate::loops::process::Mode::Realtime {
        return None;
    }
    let (trigger, phase_us) = match name {
        "plant" => (Trigger::Timer, 0),
        "position" => (config.position.trigger, config.position.phase_us),
        _ => (config.attitude.trigger, config.attitude.phase_us),
    };
    (trigger == Trigger::Timer).then_some(t0_ns + phase_us * 1000)
}

/// The release accounting of a timer-released loop (its last incarnation):
/// the first and last release index on the grid, the releases due between
/// them, and how many of them ran and were skipped (`ran + skipped = due`).
fn releases(
    dir: &Path,
    name: &str,
    origin_ns: Option<u64>,
) -> Result<serde_json::Value, CommandError> {
    let Some(origin) = origin_ns else {
        return Ok(serde_json::Value::Null);
    };
    let path = uav_report::latency::process_json_path(dir, name);
    let report: LatencyReport = std::fs::read_to_string(&path)
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok())
        .ok_or_else(|| {
            CommandError::Failed(format!(
                "uav-{name} left no latency report ({})",
                path.display()
            ))
        })?;
    let Some(l) = report.loops.first().filter(|l| l.cycles > 0) else {
        return Ok(serde_json::Value::Null);
    };
    let index = |ns: u64| ns.saturating_sub(origin) / l.period_ns;
    let (first, last) = (index(l.first_release_ns), index(l.last_release_ns));
    Ok(json!({
        "first_index": first,
        "last_index": last,
        "due": last - first + 1,
        "ran": l.cycles,
        "skipped": l.skipped,
    }))
}

#[allow(clippy::too_many_arguments)]
pub(super) fn summary_json(
    config: &Config,
    opts: &RunOptions,
    run_id: &str,
    dir: &Path,
    procs: &[Proc],
    rec: &RecorderStats,
    wall_s: f64,
    restarts: usize,
    faults: &[faults::FaultReport],
) -> Result<serde_json::Value, CommandError> {
    let last = rec
        .last_truth
        .ok_or_else(|| CommandError::Failed("the recorder received no truth sample".into()))?;
    let mut processes = Vec::new();
    let mut realtime_refused: Vec<String> = Vec::new();
    for p in procs {
        let path = dir.join(format!("{}.stats.json", p.name));
        let stats: ProcessStats = std::fs::read_to_string(&path)
            .ok()
            .and_then(|t| serde_json::from_str(&t).ok())
            .ok_or_else(|| {
                CommandError::Failed(format!(
                    "uav-{} left no statistics ({})",
                    p.name,
                    path.display()
                ))
            })?;
        for line in &stats.rt {
            // "<process>: rt: <step> refused (...)": each step once for the whole stack (the
            // first process's line; mlockall's figures differ a little between processes).
            let step = line.split_once("rt: ").map_or(line.as_str(), |(_, s)| s);
            let kind = step.split(" refused ").next().unwrap_or(step);
            let kind = kind.split(" limited: ").next().unwrap_or(kind);
            if kind != step && !realtime_refused.iter().any(|r| r.starts_with(kind)) {
                realtime_refused.push(step.to_string());
            }
        }
        let configured = match p.name {
            "plant" => config.plant.physics_hz,
            "position" => config.position.rate_hz,
            _ => config.attitude.rate_hz,
        };
        processes.push(json!({
            "name": stats.name,
            "pid": stats.pid,
            "cycles": stats.cycles,
            "rate_hz": stats.rate_hz,
            "configured_rate_hz": configured,
            "skipped_releases": stats.skipped_releases,
            "releases": releases(dir, p.name, grid_origin_ns(config, opts, p.name, stats.t0_ns))?,
            "published": stats.published,
            "rejected": stats.rejected,
            "restarts": p.restarts.len(),
            "rt": stats.rt,
        }));
    }
    Ok(json!({
        "run_id": run_id,
        "mode": opts.mode,
        "duration_s": last.t_s,
        "wall_s": wall_s,
        "speed_x_real_time": last.t_s / wall_s,
        "final_position_error_m": position_error_m(&last),
        "max_tilt_deg": rec.max_tilt_deg,
        "thrust_min_n": rec.thrust_min_n,
        "thrust_max_n": rec.thrust_max_n,
        "processes": processes,
        "restarts": restarts,
        "realtime_refused": realtime_refused,
        "kills": opts.kills,
        "faults": faults,
        "recorder": {
            "truth_rows": rec.truth_rows,
            "setpoint_rows": rec.setpoint_rows,
            "actuator_rows": rec.actuator_rows,
            "truth_lost": rec.truth_lost,
            "setpoint_lost": rec.setpoint_lost,
            "actuator_lost": rec.actuator_lost,
        },
        "config": {
            "eps": config.attitude.eps,
            "position_trigger": config.position.trigger,
            "attitude_trigger": config.attitude.trigger,
        },
    }))
}

pub(super) fn summary_text(s: &serde_json::Value, dir: &Path) -> String {
    let mut out = format!(
        "run {} ({}): {:.2} s simulated in {:.2} s wall ({:.2}x real time)\n\
         \x20 final position error   {:.3e} m\n\
         \x20 largest tilt           {:.3} deg\n\
         \x20 thrust range           {:.4} .. {:.4} N\n",
        s["run_id"].as_str().unwrap_or(""),
        s["mode"].as_str().unwrap_or(""),
        s["duration_s"].as_f64().unwrap_or(0.0),
        s["wall_s"].as_f64().unwrap_or(0.0),
        s["speed_x_real_time"].as_f64().unwrap_or(0.0),
        s["final_position_error_m"].as_f64().unwrap_or(f64::NAN),
        s["max_tilt_deg"].as_f64().unwrap_or(f64::NAN),
        s["thrust_min_n"].as_f64().unwrap_or(f64::NAN),
        s["thrust_max_n"].as_f64().unwrap_or(f64::NAN),
    );
    if let Some(m) = s["diverged"]["message"].as_str() {
        out.push_str(&format!("  flight ended: {m}\n"));
    }
    for p in s["processes"].as_array().into_iter().flatten() {
        out.push_str(&format!(
            "  {:<9} pid {:<7} {:>7} cycles at {:>8.2} Hz (configured {} Hz), {} skipped releases\n",
            p["name"].as_str().unwrap_or(""),
            p["pid"],
            p["cycles"],
            p["rate_hz"].as_f64().unwrap_or(0.0),
            p["configured_rate_hz"],
            p["skipped_releases"],
        ));
    }
    for step in s["realtime_refused"].as_array().into_iter().flatten() {
        out.push_str(&format!("  real-time: {}\n", step.as_str().unwrap_or("")));
    }
    let r = &s["recorder"];
    out.push_str(&format!(
        "  recorded {} truth, {} setpoint, {} actuator rows; lost {} / {} / {}\n",
        r["truth_rows"],
        r["setpoint_rows"],
        r["actuator_rows"],
        r["truth_lost"],
        r["setpoint_lost"],
        r["actuator_lost"]
    ));
    if let Some(lat) = s["latency"].as_object() {
        out.push_str(
            "  latency (us)            wake-up p50 / p99 / p99.9    response p99.9    misses\n",
        );
        for name in ["plant", "position", "attitude"] {
            let Some(m) = lat.get(name) else { continue };
            let us = |metric: &str, q: &str| {
                m[metric][q]
                    .as_f64()
                    .map_or("n/a".to_string(), |v| format!("{:.0}", v / 1e3))
            };
            out.push_str(&format!(
                "  {:<9}               {:>6} / {:>6} / {:>6}    {:>8}          {}\n",
                name,
                us("wakeup_lateness", "p50_ns"),
                us("wakeup_lateness", "p99_ns"),
                us("wakeup_lateness", "p99_9_ns"),
                us("response", "p99_9_ns"),
                m["response"]["misses"],
            ));
        }
        out.push_str(&format!(
            "  full table: {}\n",
            dir.join("latency.md").display()
        ));
    }
    out.push_str(&format!("run directory: {}\n", dir.display()));
    out
}
