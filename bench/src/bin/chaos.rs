//! Chaos soak: hundreds of random SIGKILLs through `uav-stack run --chaos`, survival and
//! recovery percentiles.
//!
//! ```text
//! cargo run --release -p uav-bench --bin chaos -- [--kills 200] [--seed 1] [--per-run 20]
//!     [--gap-s 1.5] [--fifo PRIO] [--out results]
//! ```
//!
//! The kills are spread over several runs of `uav-stack run --mode realtime --chaos K --seed S`
//! (run `i` gets seed `S + i`), each `4 + K * gap` s long: the supervisor places its K kills at
//! random between 2 s after the start and 2 s before the end, at least 0.5 s apart, so the mean
//! time between kills is about `gap`. The runs use the stack's default configuration except
//! `[supervisor] max_restarts` (raised so the restart policy never ends the soak) and, with
//! `--fifo`, `[realtime] fifo_priority`.
//!
//! Writes `<out>/chaos/report.md` and `report.json`; each run's directory stays under
//! `<out>/chaos/runs/`.

use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::time::Instant;

use clap::Parser;
use serde_json::{Value, json};
use uav_bench::stackbench::{self as sb, num};
use uav_report::run_files::{self, FaultReport, Summary};

const PROCESSES: [&str; 3] = ["plant", "position", "attitude"];
/// The supervisor's smallest time between two chaos kills, and its margins.
const SPACING_S: f64 = 0.5;
const MARGIN_S: f64 = 2.0;
/// The restart limit of the soak's config: high enough never to be reached.
const MAX_RESTARTS: u32 = 100_000;
/// The recovery band of `recover_s` (the supervisor's).
const BAND_M: f64 = 0.05;

/// Chaos soak: hundreds of random SIGKILLs through `uav-stack run --chaos`, survival and
/// recovery percentiles.
///
/// The kills are spread over several runs of `uav-stack run --mode realtime --chaos K --seed S`
/// (run i gets seed S + i), each 4 + K * gap s long: the supervisor places its K kills at random
/// between 2 s after the start and 2 s before the end, at least 0.5 s apart, so the mean time
/// between kills is about the gap. The runs use the stack's default configuration except
/// `[supervisor] max_restarts` (raised so the restart policy never ends the soak) and, with
/// `--fifo`, `[realtime] fifo_priority`. Needs the stack's binaries next to this one
/// (`cargo build --release` first).
///
/// Writes <out>/chaos/report.md and report.json; each run's directory stays under
/// <out>/chaos/runs/.
#[derive(Debug, Clone, Parser)]
#[command(name = "chaos", args_override_self = true)]
struct Args {
    /// SIGKILLs over the whole soak (at least 1).
    #[arg(long, value_name = "N", default_value_t = 200,
          value_parser = clap::value_parser!(u32).range(1..))]
    kills: u32,
    /// Seed of the first run's kill schedule; run i uses seed S + i.
    #[arg(long, value_name = "S", default_value_t = 1)]
    seed: u64,
    /// SIGKILLs per run of `uav-stack run` (at least 1); the last run takes what is left.
    #[arg(long, value_name = "K", default_value_t = 20,
          value_parser = clap::value_parser!(u32).range(1..))]
    per_run: u32,
    /// Mean time between two kills of a run, in seconds (at least 0.51: the supervisor keeps
    /// kills 0.5 s apart).
    #[arg(long, value_name = "G", default_value_t = 1.5, value_parser = gap_s)]
    gap_s: f64,
    /// SCHED_FIFO priority of the stack's loops, written as `[realtime] fifo_priority`
    /// (1..=99); 0 leaves the stack's default configuration.
    #[arg(long, value_name = "PRIO", default_value_t = 0,
          value_parser = clap::value_parser!(i32).range(0..=99))]
    fifo: i32,
    /// Results directory: the report goes to DIR/chaos.
    #[arg(long, value_name = "DIR", default_value = "results")]
    out: PathBuf,
}

/// `--gap-s`: a finite number of seconds, at least the supervisor's kill spacing plus 10 ms.
fn gap_s(v: &str) -> Result<f64, String> {
    let g: f64 = v.parse().map_err(|e| format!("{e}"))?;
    if g.is_finite() && g >= SPACING_S + 0.01 {
        Ok(g)
    } else {
        Err(format!(
            "seconds between kills must be finite and at least {} (kills are at least {SPACING_S} s apart)",
            SPACING_S + 0.01
        ))
    }
}

/// One run of the soak.
#[derive(Debug)]
struct Run {
    index: usize,
    seed: u64,
    duration_s: f64,
    scheduled: u32,
    completed: bool,
    error: Option<String>,
    /// The run's line if its flight diverged (exit status 3): a result, the
    /// summary is written.
    diverged: Option<String>,
    /// `None` when the run left no readable `summary.json` (`error` says why).
    summary: Option<Summary>,
    faults: Vec<Fault>,
    wall_s: f64,
}

/// One kill as the supervisor measured it, with the position error at the kill from the flight
/// log.
#[derive(Debug, Clone)]
struct Fault {
    process: String,
    raw: FaultReport,
    error_at_kill_m: Option<f64>,
}

/// A number of a fault, `None` when the supervisor could not measure it (or it is not finite).
type Measure = fn(&FaultReport) -> Option<f64>;

fn finite(v: f64) -> Option<f64> {
    v.is_finite().then_some(v)
}

/// `(t, |position|)` rows of a run's `truth.csv` (the set point is the origin); none if the
/// file cannot be read.
fn read_errors(path: &Path) -> Vec<(f64, f64)> {
    run_files::read_truth(path)
        .map(|rows| {
            rows.iter()
                .map(|p| (p.t_s, p.pos_m.iter().map(|x| x * x).sum::<f64>().sqrt()))
                .collect()
        })
        .unwrap_or_default()
}

fn error_at(rows: &[(f64, f64)], t: f64) -> Option<f64> {
    rows.iter()
        .take_while(|(ti, _)| *ti <= t)
        .last()
        .map(|r| r.1)
}

fn run_once(stack: &Path, a: &Args, dir: &Path, config: &Path, index: usize, k: u32) -> Run {
    let seed = a.seed + index as u64;
    let duration_s = 2.0 * MARGIN_S + a.gap_s * f64::from(k);
    let run_dir = dir.join(format!("run-{index:03}"));
    let _ = std::fs::remove_dir_all(&run_dir);
    let run_id = format!("ch{}-{index}", std::process::id() % 100_000);
    eprintln!("run {index}: --chaos {k} --seed {seed} --duration {duration_s}");
    let started = Instant::now();
    let out = sb::stack_run(stack, config, duration_s, &run_dir, &run_id)
        .args(["--chaos", &k.to_string(), "--seed", &seed.to_string()])
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .output();
    let wall_s = started.elapsed().as_secs_f64();
    let end = sb::run_end(&out);
    let (mut error, diverged) = (end.error(), end.diverged());
    let completed = end == sb::RunEnd::Flew;
    let summary = sb::read_summary(&run_dir)
        .map_err(|e| {
            error.get_or_insert(e.to_string());
        })
        .ok();
    let errors = read_errors(&run_dir.join("truth.csv"));
    let faults: Vec<Fault> = summary
        .iter()
        .flat_map(|s| &s.faults)
        .map(|f| Fault {
            process: f.process.clone(),
            raw: f.clone(),
            error_at_kill_m: finite(f.kill_at_s).and_then(|t| error_at(&errors, t)),
        })
        .collect();
    if let Some(e) = error.as_ref().or(diverged.as_ref()) {
        eprintln!("  {e}");
    }
    eprintln!(
        "  {} kills measured, {} restarts, {:.1} s wall",
        faults.len(),
        summary.as_ref().map_or(0, |s| s.restarts),
        wall_s
    );
    Run {
        index,
        seed,
        duration_s,
        scheduled: k,
        completed,
        error,
        diverged,
        summary,
        faults,
        wall_s,
    }
}

const METRICS: [(&str, &str, usize, Measure); 8] = [
    (
        "detect_ms",
        "kill → consumer sees the input stale (ms)",
        1,
        |f| f.detect_ms,
    ),
    (
        "exit_seen_ms",
        "kill → supervisor sees the exit (ms)",
        1,
        |f| f.exit_seen_ms,
    ),
    (
        "restart_ms",
        "kill → restarted process spawned (ms)",
        1,
        |f| f.restart_ms,
    ),
    (
        "back_ms",
        "kill → consumer sees fresh data again (ms)",
        1,
        |f| f.back_ms,
    ),
    (
        "recover_s",
        "kill → back within 5 cm for good (s)",
        2,
        |f| f.recover_s,
    ),
    (
        "max_tilt_deg",
        "largest tilt until the next kill (deg)",
        2,
        |f| finite(f.max_tilt_deg),
    ),
    ("altitude_loss_m", "largest altitude loss (m)", 4, |f| {
        finite(f.altitude_loss_m)
    }),
    (
        "max_position_error_m",
        "largest position error (m)",
        3,
        |f| finite(f.max_position_error_m),
    ),
];

fn main() {
    let a = Args::parse();
    let stack = match sb::find_stack() {
        Ok(s) => s,
        Err(e) => {
            eprintln!("chaos: {e}");
            std::process::exit(1);
        }
    };
    let out = a.out.join("chaos");
    let runs_dir = out.join("runs");
    std::fs::create_dir_all(&runs_dir).expect("results dir");
    let config = runs_dir.join("chaos.toml");
    let mut config_text = format!(
        "# written by the chaos soak: the restart policy must not end the soak\n\
         [supervisor]\nrestart = true\nmax_restarts = {MAX_RESTARTS}\n"
    );
    if a.fifo > 0 {
        config_text.push_str(&format!("\n[realtime]\nfifo_priority = {}\n", a.fifo));
    }
    std::fs::write(&config, &config_text).expect("config");
    let machine = sb::machine();
    let load_before = sb::loadavg();
    let started = Instant::now();
    let mut runs = Vec::new();
    let mut left = a.kills;
    while left > 0 {
        let k = left.min(a.per_run);
        runs.push(run_once(&stack, &a, &runs_dir, &config, runs.len(), k));
        left -= k;
    }
    let load_after = sb::loadavg();
    let total_s = started.elapsed().as_secs_f64();
    let faults: Vec<&Fault> = runs.iter().flat_map(|r| &r.faults).collect();
    let scheduled: u32 = runs.iter().map(|r| r.scheduled).sum();
    let completed = runs.iter().filter(|r| r.completed).count();
    let diverged = runs.iter().filter(|r| r.diverged.is_some()).count();
    let fifo_text = if a.fifo == 0 {
        "not requested (SCHED_OTHER)".to_string()
    } else {
        let (ok, why) = sb::fifo_allowed(a.fifo);
        format!(
            "requested at {} ({}: {why})",
            a.fifo,
            if ok { "allowed" } else { "not allowed" }
        )
    };

    // -----------------------------------------------------------------------------------------
    // Report
    let mut md = String::new();
    md.push_str("# Chaos soak: random SIGKILLs of the stack's processes\n\n");
    md.push_str(&format!(
        "{} kills over {} runs of `uav-stack run --mode realtime --chaos K --seed S` (at most {} \
         kills per run, seeds {}..{}, each run `4 + K x {}` s: kills between 2 s after the \
         start and 2 s before the end, at least 0.5 s apart, about {} s apart on average). \
         Stack defaults except `[supervisor] max_restarts = {MAX_RESTARTS}` (the default 5 per \
         10 s would end the soak){}. The vehicle starts at the default initial state, 1.5 m \
         from the set point, so the first kills of each run hit it in flight; `in band at kill` \
         counts kills with the vehicle already within 5 cm. A fault's window ends at the next \
         kill: `recovered` means back within 5 cm for the rest of that window. Total {:.0} \
         s.\n\n",
        scheduled,
        runs.len(),
        a.per_run,
        a.seed,
        a.seed + runs.len() as u64 - 1,
        a.gap_s,
        a.gap_s,
        if a.fifo > 0 {
            format!(", `[realtime] fifo_priority = {}`", a.fifo)
        } else {
            String::new()
        },
        total_s
    ));
    md.push_str("## Machine\n\n");
    md.push_str(&sb::machine_markdown(&machine));
    md.push_str(&format!(
        "* load average before: {load_before}; after: {load_after} (other work may share the \
         machine)\n* SCHED_FIFO: {fifo_text}\n\n"
    ));

    md.push_str(&format!(
        "## Survival\n\nRuns completed (exit status 0, summary written): **{completed} of {}**; \
         diverged (exit status 3: the flight left the sane envelope): {diverged}. \
         Kills scheduled {scheduled}, sent and measured {}.\n\n\
         | killed | kills | detected | failsafe | exit seen | restarted | back | recovered | in \
         band at kill | recovered of those |\n|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n",
        runs.len(),
        faults.len()
    ));
    let mut jcounts = serde_json::Map::new();
    for p in PROCESSES.iter().copied().chain(["all"]) {
        let fs: Vec<&&Fault> = faults
            .iter()
            .filter(|f| p == "all" || f.process == p)
            .collect();
        let count = |pred: &dyn Fn(&Fault) -> bool| fs.iter().filter(|f| pred(f)).count();
        let in_band = |f: &Fault| f.error_at_kill_m.is_some_and(|e| e < BAND_M);
        let c = [
            fs.len(),
            count(&|f| f.raw.detect_ms.is_some()),
            count(&|f| f.raw.failsafe),
            count(&|f| f.raw.exit_seen_ms.is_some()),
            count(&|f| f.raw.restart_ms.is_some()),
            count(&|f| f.raw.back_ms.is_some()),
            count(&|f| f.raw.recover_s.is_some()),
            count(&in_band),
            count(&|f| in_band(f) && f.raw.recover_s.is_some()),
        ];
        md.push_str(&format!(
            "| {p} | {} |\n",
            c.iter()
                .map(usize::to_string)
                .collect::<Vec<_>>()
                .join(" | ")
        ));
        jcounts.insert(
            p.into(),
            json!({
                "kills": c[0], "detected": c[1], "failsafe": c[2], "exit_seen": c[3],
                "restarted": c[4], "back": c[5], "recovered": c[6], "in_band_at_kill": c[7],
                "recovered_of_in_band": c[8],
            }),
        );
    }
    md.push('\n');

    md.push_str(
        "## Percentiles\n\nNearest rank over the kills that have the value (n).\n\n\
         | measure | killed | n | p50 | p90 | p99 | max |\n|---|---|---:|---:|---:|---:|---:|\n",
    );
    let mut jpct = serde_json::Map::new();
    for (key, what, digits, measure) in METRICS {
        let mut jm = serde_json::Map::new();
        for p in PROCESSES.iter().copied().chain(["all"]) {
            let v: Vec<f64> = faults
                .iter()
                .filter(|f| p == "all" || f.process == p)
                .filter_map(|f| measure(&f.raw))
                .collect();
            let q = sb::percentiles(&v);
            let cell = |i: usize| num(q.map(|q| q[i]), digits);
            md.push_str(&format!(
                "| {} | {p} | {} | {} | {} | {} | {} |\n",
                if p == "plant" {
                    format!("`{key}`: {what}")
                } else {
                    String::new()
                },
                v.len(),
                cell(0),
                cell(1),
                cell(2),
                cell(3)
            ));
            jm.insert(
                p.into(),
                json!({"n": v.len(), "p50": q.map(|q| q[0]), "p90": q.map(|q| q[1]),
                       "p99": q.map(|q| q[2]), "max": q.map(|q| q[3])}),
            );
        }
        jpct.insert(key.into(), Value::Object(jm));
    }
    md.push('\n');

    md.push_str(
        "## Runs\n\n| run | seed | duration s | kills | measured | restarts | completed | wall s \
         |\n|---:|---:|---:|---:|---:|---:|---|---:|\n",
    );
    for r in &runs {
        md.push_str(&format!(
            "| {} | {} | {} | {} | {} | {} | {} | {:.1} |\n",
            r.index,
            r.seed,
            r.duration_s,
            r.scheduled,
            r.faults.len(),
            r.summary
                .as_ref()
                .map_or("n/a".into(), |s| s.restarts.to_string()),
            match (&r.error, &r.diverged) {
                (Some(e), _) => format!("**no**: {e}"),
                (None, Some(d)) => format!("**diverged**: {d}"),
                (None, None) => "yes".to_string(),
            },
            r.wall_s
        ));
    }
    md.push('\n');

    let report = json!({
        "kills_requested": a.kills,
        "kills_scheduled": scheduled,
        "kills_measured": faults.len(),
        "per_run": a.per_run,
        "gap_s": a.gap_s,
        "seed": a.seed,
        "config": config_text,
        "total_s": total_s,
        "machine": machine,
        "loadavg_before": load_before,
        "loadavg_after": load_after,
        "sched_fifo": fifo_text,
        "runs_completed": completed,
        "runs_diverged": diverged,
        "runs": runs.iter().map(|r| json!({
            "index": r.index, "seed": r.seed, "duration_s": r.duration_s,
            "kills": r.scheduled, "measured": r.faults.len(), "completed": r.completed,
            "error": r.error, "diverged": r.diverged, "restarts": r.summary.as_ref().map(|s| s.restarts), "wall_s": r.wall_s,
            "faults": r.faults.iter().map(|f| {
                let mut v = serde_json::to_value(&f.raw).expect("a fault serialises");
                if let Some(o) = v.as_object_mut() {
                    o.insert("error_at_kill_m".into(), json!(f.error_at_kill_m));
                }
                v
            }).collect::<Vec<_>>(),
        })).collect::<Vec<_>>(),
        "counts": jcounts,
        "percentiles": jpct,
    });
    uav_bench::write_report(&out, &md, &report);
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::CommandFactory;

    #[test]
    fn the_command_line_is_well_formed() {
        Args::command().debug_assert();
    }

    #[test]
    fn defaults_are_the_documented_ones() {
        let a = Args::try_parse_from(["chaos"]).unwrap();
        assert_eq!((a.kills, a.seed, a.per_run, a.fifo), (200, 1, 20, 0));
        assert_eq!(a.gap_s, 1.5);
        assert_eq!(a.out, PathBuf::from("results"));
    }
}
