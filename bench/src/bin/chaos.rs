//! Chaos soak: hundreds of random SIGKILLs through `uav-stack run --chaos`, survival, recovery
//! timings and what the faults cost against the nominal flight.
//!
//! ```text
//! cargo run --release -p uav-bench --bin chaos -- [--kills 200] [--seed 1] [--per-run 20]
//!     [--gap-s 1.5] [--duration S] [--config FILE] [--fifo PRIO] [--freezes F] [--out results]
//! ```
//!
//! The kills are spread over several runs of `uav-stack run --mode realtime --chaos K --seed S`
//! (run `i` gets seed `S + i`), each `4 + K * gap` s long (or `--duration`): the supervisor places
//! its K kills at random between 2 s after the start and 2 s before the end, at least 0.5 s apart,
//! so over the runs the kills cover the whole flight. The runs fly `--config` (the stack's
//! defaults without it) with `[supervisor] restart = true` and `max_restarts` raised so the
//! restart policy never ends the soak and, with `--fifo`, `[realtime] fifo_priority`.
//!
//! Writes `<out>/chaos/report.md` and `report.json`; each run's directory stays under
//! `<out>/chaos/runs/`.

use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::time::Instant;

use clap::{CommandFactory, Parser};
use serde_json::{Value, json};
use uav_bench::args::{at_least_one, fifo_priority_or_0};
use uav_bench::stackbench::{self as sb, num};
use uav_config::Config;
use uav_report::run_files::{FaultReport, Summary};

const PROCESSES: [&str; 3] = ["plant", "position", "attitude"];
/// The supervisor's smallest time between two chaos kills, and its margins.
const SPACING_S: f64 = 0.5;
const MARGIN_S: f64 = 2.0;
/// The restart limit of the soak's config: high enough never to be reached.
const MAX_RESTARTS: u32 = 100_000;
/// `uav-stack`'s exit status for a flight that hit the ground (README "Exit statuses"): a
/// result, like a divergence, not a failure of the run.
const STATUS_CRASHED: i32 = 4;
/// Parts of the flight the kill times are counted in, to show they cover all of it.
const FLIGHT_PARTS: usize = 5;

/// Chaos soak: hundreds of random SIGKILLs through `uav-stack run --chaos`, survival, recovery
/// timings and what the faults cost against the nominal flight.
///
/// The kills are spread over several runs of `uav-stack run --mode realtime --chaos K --seed S`
/// (run i gets seed S + i), each 4 + K * gap s long (or --duration): the supervisor places its K
/// kills at random between 2 s after the start and 2 s before the end, at least 0.5 s apart, so
/// over the runs the kills cover the whole flight. The runs fly --config (the stack's defaults
/// without it) with `[supervisor] restart = true` and `max_restarts` raised so the restart policy
/// never ends the soak and, with --fifo, `[realtime] fifo_priority`. Needs the stack's binaries
/// next to this one (`cargo build --release` first).
///
/// Writes <out>/chaos/report.md and report.json; each run's directory stays under
/// <out>/chaos/runs/.
#[derive(Debug, Clone, Parser)]
#[command(name = "chaos", args_override_self = true)]
struct Args {
    /// SIGKILLs over the whole soak (at least 1).
    #[arg(long, value_name = "N", default_value_t = 200, value_parser = at_least_one::<u32>)]
    kills: u32,
    /// Seed of the first run's kill schedule; run i uses seed S + i.
    #[arg(long, value_name = "S", default_value_t = 1)]
    seed: u64,
    /// SIGKILLs per run of `uav-stack run` (at least 1); the last run takes what is left.
    #[arg(long, value_name = "K", default_value_t = 20, value_parser = at_least_one::<u32>)]
    per_run: u32,
    /// Mean time between two kills of a run, in seconds (at least 0.51: the supervisor keeps
    /// kills 0.5 s apart).
    #[arg(long, value_name = "G", default_value_t = 1.5, value_parser = gap_s)]
    gap_s: f64,
    /// Length of every run in seconds, instead of 4 + K * gap (to fly a scenario to its end);
    /// K kills at least 0.5 s apart must fit between 2 s after its start and 2 s before its end.
    #[arg(long = "duration", value_name = "S", value_parser = duration_s)]
    duration_s: Option<f64>,
    /// Configuration (TOML) the runs fly, e.g. a scenario; the stack's defaults without it.
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
    /// SCHED_FIFO priority of the stack's loops, written as `[realtime] fifo_priority`
    /// (1..=99); 0 leaves the configuration's.
    #[arg(long, value_name = "PRIO", default_value_t = 0, value_parser = fifo_priority_or_0)]
    fifo: i32,
    /// Freezes per run besides its kills (`uav-stack run --chaos-freezes F`: SIGSTOPs of 1 s,
    /// each a hang the watchdog must find, kill and restart); each run is then 1.5 s longer per
    /// fault (the supervisor spaces faults 1.5 s apart when some are freezes). 0: kills only.
    #[arg(long, value_name = "F", default_value_t = 0)]
    freezes: u32,
    /// Results directory: the report goes to DIR/chaos (report.md, report.json), each run's
    /// directory to DIR/chaos/runs.
    #[arg(long, value_name = "DIR", default_value = "results")]
    out: PathBuf,
}

/// The supervisor's spacing of chaos faults when some are freezes (its kill spacing plus the
/// 1 s freeze), and the freeze's length kept clear of the run's end.
const FREEZE_SPACING_S: f64 = 1.5;
const FREEZE_S: f64 = 1.0;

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

/// `--duration`: a finite number of seconds longer than the two margins.
fn duration_s(v: &str) -> Result<f64, String> {
    let d: f64 = v.parse().map_err(|e| format!("{e}"))?;
    if d.is_finite() && d > 2.0 * MARGIN_S {
        Ok(d)
    } else {
        Err(format!(
            "a run's length must be finite and more than {} s (no kill in its first and last {MARGIN_S} s)",
            2.0 * MARGIN_S
        ))
    }
}

impl Args {
    /// The length of a run with `k` kills.
    fn run_duration_s(&self, k: u32) -> f64 {
        let freezes = if self.freezes > 0 {
            FREEZE_S + FREEZE_SPACING_S * f64::from(k + self.freezes)
        } else {
            0.0
        };
        self.duration_s
            .unwrap_or(2.0 * MARGIN_S + self.gap_s * f64::from(k) + freezes)
    }

    /// What the flags mean together: `--duration` must hold `--per-run` kills.
    fn check(&self) -> Result<(), String> {
        let need = 2.0 * MARGIN_S + SPACING_S * f64::from(self.per_run);
        match self.duration_s {
            Some(d) if d < need => Err(format!(
                "--duration {d}: {} kills at least {SPACING_S} s apart need a run of at least {need} s (or fewer --per-run)",
                self.per_run
            )),
            _ => Ok(()),
        }
    }
}

/// The configuration the runs fly: `--config` (or the defaults), the restart policy that never
/// ends the soak, `--fifo`.
fn soak_config(a: &Args) -> Result<Config, String> {
    let mut config = Config::load(a.config.as_deref()).map_err(|e| {
        format!(
            "--config {}: {e}",
            a.config.as_deref().unwrap_or(Path::new("-")).display()
        )
    })?;
    config.supervisor.restart = true;
    config.supervisor.max_restarts = MAX_RESTARTS;
    if a.fifo > 0 {
        config.realtime.fifo_priority = a.fifo as u32;
    }
    Ok(config)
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
    /// The run's line if its vehicle hit the ground (exit status 4): a result too.
    crashed: Option<String>,
    /// `None` when the run left no readable `summary.json` (`error` says why).
    summary: Option<Summary>,
    faults: Vec<Fault>,
    wall_s: f64,
}

/// One kill as the supervisor measured it, and where in its run's flight it fell.
#[derive(Debug, Clone)]
struct Fault {
    process: String,
    raw: FaultReport,
    /// `kill_sim_s` over the run's simulated length, in 0..=1.
    flight_fraction: Option<f64>,
}

impl Fault {
    /// Already back on the nominal when killed (within the rejoin band): the kill met a flight
    /// no earlier fault still disturbed.
    fn on_nominal_at_kill(&self) -> bool {
        self.raw
            .deviation_at_kill_m
            .is_some_and(|d| d <= self.raw.rejoin_band_m)
    }
}

/// A number of a fault, `None` when the supervisor could not measure it (or it is not finite).
type Measure = fn(&FaultReport) -> Option<f64>;

fn finite(v: f64) -> Option<f64> {
    v.is_finite().then_some(v)
}

/// The last non-empty stderr line of a run, without the `uav-stack: ` prefix.
fn last_line(stderr: &[u8]) -> String {
    let text = String::from_utf8_lossy(stderr);
    let line = text.lines().rfind(|l| !l.trim().is_empty()).unwrap_or("");
    line.strip_prefix("uav-stack: ").unwrap_or(line).to_string()
}

/// How one `uav-stack run` ended, and the summary it left.
#[derive(Debug)]
struct Flown {
    /// Exit status 0: flew to the end.
    completed: bool,
    error: Option<String>,
    /// The run's line if its flight diverged (exit status 3): a result, the summary is written.
    diverged: Option<String>,
    /// The run's line if its vehicle hit the ground (exit status 4): a result too.
    crashed: Option<String>,
    /// `None` when the run left no readable `summary.json` (`error` says why).
    summary: Option<Summary>,
    wall_s: f64,
}

/// Runs `cmd` (a `uav-stack run` writing `run_dir`, see [`sb::stack_run`]) to its end and reads
/// how it ended: a failure is kept with its line, never dropped.
fn fly(mut cmd: std::process::Command, run_dir: &Path) -> Flown {
    let started = Instant::now();
    let out = cmd.stdout(Stdio::null()).stderr(Stdio::piped()).output();
    let wall_s = started.elapsed().as_secs_f64();
    let crashed = out
        .as_ref()
        .ok()
        .filter(|o| o.status.code() == Some(STATUS_CRASHED))
        .map(|o| last_line(&o.stderr));
    let end = sb::run_end(&out);
    let diverged = end.diverged();
    let mut error = end.error().filter(|_| crashed.is_none());
    let completed = end == sb::RunEnd::Flew;
    let summary = sb::read_summary(run_dir)
        .map_err(|e| {
            error.get_or_insert(e.to_string());
        })
        .ok();
    if let Some(e) = error.as_ref().or(diverged.as_ref()).or(crashed.as_ref()) {
        eprintln!("  {e}");
    }
    Flown {
        completed,
        error,
        diverged,
        crashed,
        summary,
        wall_s,
    }
}

fn run_once(stack: &Path, a: &Args, dir: &Path, config: &Path, index: usize, k: u32) -> Run {
    let seed = a.seed + index as u64;
    let duration_s = a.run_duration_s(k);
    let run_dir = dir.join(format!("run-{index:03}"));
    let _ = std::fs::remove_dir_all(&run_dir);
    let run_id = format!("ch{}-{index}", std::process::id() % 100_000);
    eprintln!(
        "run {index}: --chaos {k} --chaos-freezes {} --seed {seed} --duration {duration_s}",
        a.freezes
    );
    let mut cmd = sb::stack_run(stack, config, duration_s, &run_dir, &run_id);
    cmd.args(["--chaos", &k.to_string(), "--seed", &seed.to_string()]);
    if a.freezes > 0 {
        cmd.args(["--chaos-freezes", &a.freezes.to_string()]);
    }
    let Flown {
        completed,
        error,
        diverged,
        crashed,
        summary,
        wall_s,
    } = fly(cmd, &run_dir);
    let flown_s = summary.as_ref().map(|s| s.duration_s);
    let faults: Vec<Fault> = summary
        .iter()
        .flat_map(|s| &s.faults)
        .map(|f| Fault {
            process: f.process.clone(),
            raw: f.clone(),
            flight_fraction: flown_s
                .filter(|d| *d > 0.0)
                .and_then(|d| finite(f.kill_sim_s / d)),
        })
        .collect();
    eprintln!(
        "  {} faults measured ({} hangs), {} restarts, baseline deviation {} mm, {:.1} s wall",
        faults.len(),
        faults
            .iter()
            .filter(|f| f.raw.kind == uav_report::run_files::FaultKind::Hang)
            .count(),
        summary.as_ref().map_or(0, |s| s.restarts),
        num(
            summary
                .as_ref()
                .and_then(|s| s.baseline_deviation_m)
                .map(|m| m * 1e3),
            2
        ),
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
        crashed,
        summary,
        faults,
        wall_s,
    }
}

/// The timings (wall clock, from the kill) and the costs (against the nominal, over the fault's
/// window, in simulated time): key, what it is, digits, the value.
const METRICS: [(&str, &str, usize, Measure); 9] = [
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
        "max_deviation_mm",
        "largest distance from the nominal flight (mm)",
        1,
        |f| f.max_deviation_m.map(|m| m * 1e3),
    ),
    (
        "max_tilt_deviation_deg",
        "largest angle between the thrust axes of flight and nominal (deg)",
        2,
        |f| f.max_tilt_deviation_deg,
    ),
    (
        "rejoin_s",
        "kill → back within the rejoin band for good (simulated s)",
        3,
        |f| f.rejoin_s,
    ),
    (
        "deviation_at_kill_mm",
        "distance from the nominal at the kill (mm)",
        1,
        |f| f.deviation_at_kill_m.map(|m| m * 1e3),
    ),
    (
        "max_tilt_deg",
        "largest absolute tilt in the window (deg)",
        2,
        |f| finite(f.max_tilt_deg),
    ),
];

fn main() {
    let a = Args::parse();
    let refuse = |why: String| -> ! {
        Args::command()
            .error(clap::error::ErrorKind::ValueValidation, why)
            .exit()
    };
    if let Err(why) = a.check() {
        refuse(why);
    }
    let config = soak_config(&a).unwrap_or_else(|why| refuse(why));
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
    let config_path = runs_dir.join("chaos.toml");
    let config_from = a
        .config
        .as_ref()
        .map_or("the stack's defaults".to_string(), |p| {
            format!("`{}`", p.display())
        });
    let config_text = format!(
        "# written by the chaos soak: {config_from} with a restart policy that never ends it\n{}",
        config.to_toml()
    );
    std::fs::write(&config_path, &config_text).expect("config");
    let machine = sb::machine();
    let load_before = sb::loadavg();
    let started = Instant::now();
    let mut runs = Vec::new();
    let mut left = a.kills;
    while left > 0 {
        let k = left.min(a.per_run);
        runs.push(run_once(&stack, &a, &runs_dir, &config_path, runs.len(), k));
        left -= k;
    }
    let load_after = sb::loadavg();
    let total_s = started.elapsed().as_secs_f64();
    let faults: Vec<&Fault> = runs.iter().flat_map(|r| &r.faults).collect();
    let scheduled: u32 = runs.iter().map(|r| r.scheduled).sum();
    let completed = runs.iter().filter(|r| r.completed).count();
    let diverged = runs.iter().filter(|r| r.diverged.is_some()).count();
    let crashed = runs.iter().filter(|r| r.crashed.is_some()).count();
    let fifo_text = if a.fifo == 0 {
        format!(
            "not requested: the configuration's `fifo_priority = {}`",
            config.realtime.fifo_priority
        )
    } else {
        let (ok, why) = sb::fifo_allowed(a.fifo);
        format!(
            "requested at {} ({}: {why})",
            a.fifo,
            if ok { "allowed" } else { "not allowed" }
        )
    };
    let band = faults.first().map(|f| f.raw.rejoin_band_m);

    // -----------------------------------------------------------------------------------------
    // Report
    let mut md = String::new();
    md.push_str("# Chaos soak: random SIGKILLs of the stack's processes\n\n");
    md.push_str(&format!(
        "{} kills over {} runs of `uav-stack run --mode realtime --chaos K --seed S` (at most {} \
         kills per run, seeds {}..{}, each run {}: kills between 2 s after the start and 2 s \
         before the end, at least 0.5 s apart). Configuration: {config_from}, with \
         `[supervisor] restart = true, max_restarts = {MAX_RESTARTS}` (the default 5 per 10 s \
         would end the soak){}. Total {:.0} s.\n\n\
         What a fault costs is measured against the **nominal flight**: the same configuration \
         flown by `uav-stack sim` (deterministic; the lockstep stack equals it to the last bit), \
         compared at the same physics tick, over the fault's window (from the kill to the next \
         kill or the end, in simulated time). The **baseline** is the run's largest deviation \
         before its first kill: what timing alone costs. A fault has **rejoined** when the \
         flight is back within the supervisor's rejoin band (`rejoin_band_m`: max(5 mm, 2 x \
         the run's baseline){}) for the rest of its window; `on nominal at kill` counts kills \
         that met a flight already back within the band.\n\n",
        scheduled,
        runs.len(),
        a.per_run,
        a.seed,
        a.seed + runs.len() as u64 - 1,
        match a.duration_s {
            Some(d) => format!("{d} s long"),
            None => format!(
                "`4 + K x {}` s long (about {} s between kills)",
                a.gap_s, a.gap_s
            ),
        },
        if a.fifo > 0 {
            format!(", `[realtime] fifo_priority = {}`", a.fifo)
        } else {
            String::new()
        },
        total_s,
        band.map_or(String::new(), |b| format!(
            "; {} mm in the first run",
            num(Some(b * 1e3), 1)
        )),
    ));
    md.push_str("## Machine\n\n");
    md.push_str(&sb::machine_markdown(&machine));
    md.push_str(&format!(
        "* load average before: {load_before}; after: {load_after} (other work may share the \
         machine)\n* SCHED_FIFO: {fifo_text}\n\n"
    ));

    md.push_str(&format!(
        "## Survival\n\nRuns completed (exit status 0, summary written): **{completed} of {}**; \
         diverged (exit status 3: the flight left the sane envelope): {diverged}; crashed (exit \
         status 4: the vehicle hit the ground): **{crashed}**. Kills scheduled {scheduled}, sent \
         and measured {}.\n\n\
         | killed | kills | detected | failsafe | exit seen | restarted | back | rejoined | on \
         nominal at kill | rejoined of those |\n|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n",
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
        let c = [
            fs.len(),
            count(&|f| f.raw.detect_ms.is_some()),
            count(&|f| f.raw.failsafe),
            count(&|f| f.raw.exit_seen_ms.is_some()),
            count(&|f| f.raw.restart_ms.is_some()),
            count(&|f| f.raw.back_ms.is_some()),
            count(&|f| f.raw.rejoin_s.is_some()),
            count(&Fault::on_nominal_at_kill),
            count(&|f| f.on_nominal_at_kill() && f.raw.rejoin_s.is_some()),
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
                "restarted": c[4], "back": c[5], "rejoined": c[6], "on_nominal_at_kill": c[7],
                "rejoined_of_on_nominal": c[8],
            }),
        );
    }
    md.push('\n');

    // Where in the flight the kills fell (simulated time over the run's length).
    let mut parts = [0usize; FLIGHT_PARTS];
    for f in &faults {
        if let Some(x) = f.flight_fraction {
            parts[((x * FLIGHT_PARTS as f64) as usize).min(FLIGHT_PARTS - 1)] += 1;
        }
    }
    md.push_str(&format!(
        "## Where the kills fell\n\nKills per fifth of the flight (the kill's simulated time \
         over its run's):\n\n| {} |\n|{}\n| {} |\n\n",
        (0..FLIGHT_PARTS)
            .map(|i| format!(
                "{}-{} %",
                i * 100 / FLIGHT_PARTS,
                (i + 1) * 100 / FLIGHT_PARTS
            ))
            .collect::<Vec<_>>()
            .join(" | "),
        "---:|".repeat(FLIGHT_PARTS),
        parts
            .iter()
            .map(usize::to_string)
            .collect::<Vec<_>>()
            .join(" | ")
    ));

    let baselines: Vec<f64> = runs
        .iter()
        .filter_map(|r| r.summary.as_ref()?.baseline_deviation_m)
        .map(|m| m * 1e3)
        .collect();
    let qb = sb::percentiles(&baselines);
    md.push_str(&format!(
        "## Baseline\n\nLargest distance from the nominal before the first kill, over the runs \
         (mm): n {}, median {}, p90 {}, max {}.\n\n",
        baselines.len(),
        num(qb.map(|q| q[0]), 2),
        num(qb.map(|q| q[1]), 2),
        num(qb.map(|q| q[3]), 2),
    ));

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
        "## Runs\n\n| run | seed | duration s | kills | measured | restarts | baseline mm | \
         completed | wall s |\n|---:|---:|---:|---:|---:|---:|---:|---|---:|\n",
    );
    for r in &runs {
        md.push_str(&format!(
            "| {} | {} | {} | {} | {} | {} | {} | {} | {:.1} |\n",
            r.index,
            r.seed,
            r.duration_s,
            r.scheduled,
            r.faults.len(),
            r.summary
                .as_ref()
                .map_or("n/a".into(), |s| s.restarts.to_string()),
            num(
                r.summary
                    .as_ref()
                    .and_then(|s| s.baseline_deviation_m)
                    .map(|m| m * 1e3),
                2
            ),
            match (&r.error, &r.diverged, &r.crashed) {
                (Some(e), _, _) => format!("**no**: {e}"),
                (None, Some(d), _) => format!("**diverged**: {d}"),
                (None, None, Some(c)) => format!("**crashed**: {c}"),
                (None, None, None) => "yes".to_string(),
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
        "duration_s": a.duration_s,
        "config_file": a.config,
        "seed": a.seed,
        "config": config_text,
        "total_s": total_s,
        "machine": machine,
        "loadavg_before": load_before,
        "loadavg_after": load_after,
        "sched_fifo": fifo_text,
        "runs_completed": completed,
        "runs_diverged": diverged,
        "runs_crashed": crashed,
        "kills_per_fifth_of_flight": parts,
        "baseline_deviation_mm": {"n": baselines.len(), "p50": qb.map(|q| q[0]),
                                  "p90": qb.map(|q| q[1]), "max": qb.map(|q| q[3])},
        "runs": runs.iter().map(|r| json!({
            "index": r.index, "seed": r.seed, "duration_s": r.duration_s,
            "kills": r.scheduled, "measured": r.faults.len(), "completed": r.completed,
            "error": r.error, "diverged": r.diverged, "crashed": r.crashed,
            "restarts": r.summary.as_ref().map(|s| s.restarts),
            "baseline_deviation_m": r.summary.as_ref().and_then(|s| s.baseline_deviation_m),
            "wall_s": r.wall_s,
            "faults": r.faults.iter().map(|f| {
                let mut v = serde_json::to_value(&f.raw).expect("a fault serialises");
                if let Some(o) = v.as_object_mut() {
                    o.insert("flight_fraction".into(), json!(f.flight_fraction));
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
        assert_eq!((a.duration_s, a.config.as_ref()), (None, None));
        assert_eq!(a.run_duration_s(20), 34.0);
        assert_eq!(a.run_duration_s(3), 8.5);
    }

    #[test]
    fn a_duration_must_hold_the_kills_of_a_run() {
        let a = Args::try_parse_from(["chaos", "--duration", "40", "--per-run", "20"]).unwrap();
        assert_eq!(a.run_duration_s(20), 40.0);
        assert_eq!(a.run_duration_s(3), 40.0);
        assert!(a.check().is_ok());
        let tight = Args::try_parse_from(["chaos", "--duration", "10", "--per-run", "20"]).unwrap();
        let why = tight.check().unwrap_err();
        assert!(why.starts_with("--duration 10: 20 kills"), "{why}");
        assert!(Args::try_parse_from(["chaos", "--duration", "4"]).is_err());
    }

    #[test]
    fn the_soak_flies_the_given_configuration_with_a_restart_policy_that_never_ends_it() {
        let dir = uav_runtime::scratch_path("chaos");
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("scenario.toml");
        std::fs::write(
            &file,
            "[attitude]\neps = 0.05\n[supervisor]\nmax_restarts = 2\n",
        )
        .unwrap();
        let args = |extra: &[&str]| {
            let mut v = vec!["chaos", "--config", file.to_str().unwrap()];
            v.extend_from_slice(extra);
            Args::try_parse_from(v).unwrap()
        };
        let c = soak_config(&args(&[])).unwrap();
        assert_eq!(c.attitude.eps, 0.05);
        assert!(c.supervisor.restart);
        assert_eq!(c.supervisor.max_restarts, MAX_RESTARTS);
        assert_eq!(
            c.realtime.fifo_priority,
            Config::default().realtime.fifo_priority
        );
        assert_eq!(
            soak_config(&args(&["--fifo", "70"]))
                .unwrap()
                .realtime
                .fifo_priority,
            70
        );
        std::fs::write(&file, "[attitude]\neps = -1.0\n").unwrap();
        let why = soak_config(&args(&[])).unwrap_err();
        assert!(
            why.contains("scenario.toml") && why.contains("attitude.eps"),
            "{why}"
        );
        let _ = std::fs::remove_dir_all(&dir);
    }
}
