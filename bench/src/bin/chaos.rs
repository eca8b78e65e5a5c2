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
//!
//! With `--redundancy` it compares the hot standby (`[redundancy]`) with a single replica
//! instead: see [`redundancy`].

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
///
/// With --redundancy: the hot standby side by side with a single replica. Each run of kills flies
/// --config (default: the waypoint square in wind, scenarios/square-wind.toml) twice, first with
/// `[redundancy] attitude = position = "single"`, then with both "hot-standby", with the same
/// kills: --kills N kills of each loop's primary
/// (`--kill attitude-primary@T`, `--kill position-primary@T`) per arm, drawn by the bench from
/// --seed, at least --gap-s apart, --per-run to a run. Writes <out>/chaos-redundancy/report.md
/// and report.json, runs under <out>/chaos-redundancy/runs/.
#[derive(Debug, Clone, Parser)]
#[command(name = "chaos", args_override_self = true)]
struct Args {
    /// SIGKILLs over the whole soak (at least 1) [default: 200]. With --redundancy: kills of
    /// each loop (attitude, position) in each arm [default: 100].
    #[arg(long, value_name = "N", value_parser = at_least_one::<u32>)]
    kills: Option<u32>,
    /// Seed of the first run's kill schedule; run i uses seed S + i. With --redundancy the
    /// bench draws the whole schedule from S.
    #[arg(long, value_name = "S", default_value_t = 1)]
    seed: u64,
    /// SIGKILLs per run of `uav-stack run` (at least 1; with --redundancy, of both loops
    /// together); the last run takes what is left.
    #[arg(long, value_name = "K", default_value_t = 20, value_parser = at_least_one::<u32>)]
    per_run: u32,
    /// Mean time between two kills of a run, in seconds (at least 0.51: the supervisor keeps
    /// kills 0.5 s apart); with --redundancy, the least time between two kills.
    #[arg(long, value_name = "G", default_value_t = 1.5, value_parser = gap_s)]
    gap_s: f64,
    /// Length of every run in seconds, instead of 4 + K * gap (to fly a scenario to its end);
    /// K kills at least 0.5 s apart must fit between 2 s after its start and 2 s before its end.
    /// With --redundancy the default is the mission's end plus 2 s, rounded up (35 s for the
    /// square), or what K kills --gap-s apart need if that is longer.
    #[arg(long = "duration", value_name = "S", value_parser = duration_s)]
    duration_s: Option<f64>,
    /// Configuration (TOML) the runs fly, e.g. a scenario; the stack's defaults without it.
    /// With --redundancy the default is the workspace's scenarios/square-wind.toml, and a
    /// relative path not found here is looked for in the workspace.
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
    /// directory to DIR/chaos/runs (with --redundancy: DIR/chaos-redundancy).
    #[arg(long, value_name = "DIR", default_value = "results")]
    out: PathBuf,
    /// Hot standby against single, side by side, with the same kills of each loop's primary
    /// (see above); --freezes is not taken.
    #[arg(long)]
    redundancy: bool,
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
    /// `--kills`, or its default for the mode.
    fn kills(&self) -> u32 {
        self.kills
            .unwrap_or(if self.redundancy { 100 } else { 200 })
    }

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
        if self.redundancy {
            return redundancy::check(self);
        }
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

/// What became of `--fifo`, in words, for the report.
fn fifo_text(a: &Args, config: &Config) -> String {
    if a.fifo == 0 {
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
    }
}

/// A usage error (status 2), as clap's own.
fn refuse(why: String) -> ! {
    Args::command()
        .error(clap::error::ErrorKind::ValueValidation, why)
        .exit()
}

fn main() {
    let a = Args::parse();
    if let Err(why) = a.check() {
        refuse(why);
    }
    if a.redundancy {
        redundancy::main(&a);
        return;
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
    let mut left = a.kills();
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
    let fifo_text = fifo_text(&a, &config);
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
        "kills_requested": a.kills(),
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

/// `--redundancy`: the hot standby (`[redundancy]`) side by side with a single replica, under
/// the same kills of each loop's primary.
///
/// Why this way: a hot standby is meant to make a primary's death invisible to the flight, so
/// what a kill costs with it is set beside what the same kill costs without it (same scenario,
/// same kill times, same machine at about the same time: the arms alternate run by run so that
/// host noise hits both alike), and beside the unfaulted real-time flight's own deviation (the
/// run's `baseline_deviation_m`), which is all a kill may cost when the switch-over is perfect.
mod redundancy {
    use std::collections::BTreeMap;

    use super::*;
    use uav_config::{Redundancy, loop_of};
    use uav_report::run_files::{FaultKind, SwitchoverReport};

    /// The replicated loops, in the table's order (the plant has no replica).
    pub(super) const LOOPS: [&str; 2] = ["attitude", "position"];
    /// The goal for a hot-standby primary kill (the issue's): no more deviation than the run's
    /// baseline plus this, and a tilt deviation under [`GOAL_TILT_DEG`].
    pub(super) const GOAL_EXCESS_M: f64 = 1e-3;
    pub(super) const GOAL_TILT_DEG: f64 = 0.1;
    /// A fault is the scheduled kill of its loop it is nearest to, within this: the supervisor
    /// sends a kill within its 5 ms poll of the due time, and kills are at least 0.51 s apart.
    const MATCH_S: f64 = 0.25;
    /// The scenario flown without `--config`: the waypoint square in wind.
    const DEFAULT_SCENARIO: &str = "scenarios/square-wind.toml";

    /// One side of the comparison.
    #[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
    pub(super) enum Arm {
        Single,
        HotStandby,
    }

    /// In the order each seed flies them.
    pub(super) const ARMS: [Arm; 2] = [Arm::Single, Arm::HotStandby];

    impl Arm {
        fn key(self) -> &'static str {
            match self {
                Arm::Single => "single",
                Arm::HotStandby => "hot-standby",
            }
        }

        fn label(self) -> &'static str {
            match self {
                Arm::Single => "single",
                Arm::HotStandby => "hot standby",
            }
        }

        fn redundancy(self) -> Redundancy {
            match self {
                Arm::Single => Redundancy::Single,
                Arm::HotStandby => Redundancy::HotStandby,
            }
        }
    }

    /// A kill the bench schedules: the primary of `loop_name` at `at_s` (seconds after the
    /// stack's time origin, as `--kill` takes them).
    #[derive(Debug, Clone, PartialEq)]
    pub(super) struct Planned {
        pub loop_name: &'static str,
        pub at_s: f64,
    }

    impl Planned {
        /// The `--kill` value: `<loop>-primary` is the loop itself without a hot standby, so
        /// both arms take the same flags.
        pub fn arg(&self) -> String {
            format!("{}-primary@{}", self.loop_name, self.at_s)
        }
    }

    /// splitmix64, as the supervisor draws `--chaos`: a seed gives the same schedule everywhere.
    struct SplitMix(u64);

    impl SplitMix {
        fn next(&mut self) -> u64 {
            self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut z = self.0;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            z ^ (z >> 31)
        }

        fn uniform(&mut self) -> f64 {
            (self.next() >> 11) as f64 / (1u64 << 53) as f64
        }
    }

    /// The kills of every run, the same for both arms: `per_loop` kills of each loop's primary,
    /// in pairs of one of each in random order (so that exactly `per_loop` of each are flown and
    /// neither loop always follows the other), `per_run` to a run (the last takes what is
    /// left), at random times between [`MARGIN_S`] after the start and [`MARGIN_S`] before the
    /// end of the run, at least `gap_s` apart (drawn as the supervisor draws `--chaos`: sorted
    /// uniform offsets over what the gaps leave free). All of it from `seed`.
    pub(super) fn schedule(
        seed: u64,
        per_loop: u32,
        per_run: u32,
        duration_s: f64,
        gap_s: f64,
    ) -> Vec<Vec<Planned>> {
        let mut rng = SplitMix(seed);
        let [a, p] = LOOPS;
        let loops: Vec<&'static str> = (0..per_loop)
            .flat_map(|_| if rng.next() & 1 == 0 { [a, p] } else { [p, a] })
            .collect();
        loops
            .chunks(per_run as usize)
            .map(|run| {
                let free_s = duration_s - 2.0 * MARGIN_S - gap_s * (run.len() - 1) as f64;
                let mut offsets: Vec<f64> = run.iter().map(|_| rng.uniform() * free_s).collect();
                offsets.sort_by(f64::total_cmp);
                run.iter()
                    .zip(offsets)
                    .enumerate()
                    .map(|(i, (loop_name, off))| Planned {
                        loop_name,
                        at_s: MARGIN_S + off + gap_s * i as f64,
                    })
                    .collect()
            })
            .collect()
    }

    /// The least length of a run that holds `--per-run` kills `--gap-s` apart.
    fn need_s(a: &Args) -> f64 {
        2.0 * MARGIN_S + a.gap_s * f64::from(a.per_run - 1)
    }

    /// What the flags mean together in this mode.
    pub(super) fn check(a: &Args) -> Result<(), String> {
        if a.freezes > 0 {
            return Err("--freezes is not taken with --redundancy (its faults are the bench's kills of each loop's primary)".into());
        }
        match a.duration_s {
            Some(d) if d < need_s(a) => Err(format!(
                "--duration {d}: {} kills at least {} s apart need a run of at least {} s (or fewer --per-run)",
                a.per_run,
                a.gap_s,
                need_s(a)
            )),
            _ => Ok(()),
        }
    }

    /// The length of every run: `--duration`, else the mission to the end of its last hold plus
    /// the [`MARGIN_S`] kept free of kills, rounded up to a whole second (35 s for the square),
    /// or what the kills of a run need if that is longer.
    pub(super) fn duration_s(a: &Args, config: &Config) -> f64 {
        a.duration_s.unwrap_or_else(|| {
            let mission_end_s = config.scenario().mission.map_or(0.0, |m| m.end_s());
            (mission_end_s + MARGIN_S).max(need_s(a)).ceil()
        })
    }

    /// `--config`, or the square in wind; a relative path not found here is looked for in the
    /// workspace this bench was built from (as `speed --scenario` does), so the bench runs from
    /// anywhere.
    pub(super) fn config_path(a: &Args) -> PathBuf {
        let p = a
            .config
            .clone()
            .unwrap_or_else(|| PathBuf::from(DEFAULT_SCENARIO));
        let in_workspace = Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join(&p);
        if p.is_relative() && !p.exists() && in_workspace.exists() {
            in_workspace
        } else {
            p
        }
    }

    /// Pairs each scheduled kill with the fault of its loop the supervisor measured nearest to
    /// it (a signal of ours, within [`MATCH_S`]). A kill that left no fault (the run failed,
    /// the replica was not alive to be killed) stays `None`: counted as not measured, never
    /// dropped. The faults no kill explains (a hang the watchdog found, an exit nobody sent)
    /// are returned apart.
    pub(super) fn match_faults(
        planned: &[Planned],
        faults: &[FaultReport],
    ) -> (Vec<Option<FaultReport>>, Vec<FaultReport>) {
        let mut used = vec![false; faults.len()];
        let matched = planned
            .iter()
            .map(|k| {
                let off = |f: &FaultReport| (f.kill_at_s - k.at_s).abs();
                let best = faults
                    .iter()
                    .enumerate()
                    .filter(|(i, f)| {
                        !used[*i]
                            && !f.external
                            && f.kind == FaultKind::Signal
                            && loop_of(&f.process) == k.loop_name
                            && off(f) <= MATCH_S
                    })
                    .min_by(|(_, x), (_, y)| off(x).total_cmp(&off(y)))
                    .map(|(i, _)| i)?;
                used[best] = true;
                Some(faults[best].clone())
            })
            .collect();
        let others = faults
            .iter()
            .zip(&used)
            .filter(|(_, u)| !**u)
            .map(|(f, _)| f.clone())
            .collect();
        (matched, others)
    }

    /// The switch-overs no fault explains. The supervisor gives a fault of a replica the first
    /// switch-over away from it declared after it and before the next fault
    /// (`attach_switchovers`); here every consumer's such switch-over counts as explained (both
    /// attitude replicas switch when the position primary dies), and the rest are spontaneous:
    /// a primary late for `switch_after_ms` with nobody killing it.
    pub(super) fn spontaneous(
        switchovers: &[SwitchoverReport],
        faults: &[FaultReport],
    ) -> Vec<SwitchoverReport> {
        let mut starts: Vec<(f64, &str)> = faults
            .iter()
            .map(|f| (f.kill_at_s, f.process.as_str()))
            .collect();
        starts.sort_by(|x, y| x.0.total_cmp(&y.0));
        let explained = |s: &SwitchoverReport| {
            starts.iter().enumerate().any(|(i, &(at_s, process))| {
                let until_s = starts.get(i + 1).map_or(f64::INFINITY, |n| n.0);
                loop_of(process) == s.loop_name
                    && s.record.from == process
                    && s.declared_s >= at_s
                    && s.declared_s < until_s
            })
        };
        switchovers
            .iter()
            .filter(|s| !explained(s))
            .cloned()
            .collect()
    }

    /// User and system CPU time of this process's reaped children so far (s): the `uav-stack
    /// run`s, and through them every process they started and reaped.
    fn children_cpu_s() -> Option<f64> {
        // SAFETY: rusage is plain data; all zeros is a valid value.
        let mut u: libc::rusage = unsafe { std::mem::zeroed() };
        // SAFETY: getrusage writes into the rusage we own.
        if unsafe { libc::getrusage(libc::RUSAGE_CHILDREN, &mut u) } != 0 {
            return None;
        }
        let s = |t: libc::timeval| t.tv_sec as f64 + t.tv_usec as f64 * 1e-6;
        Some(s(u.ru_utime) + s(u.ru_stime))
    }

    /// One run of one arm.
    struct ArmRun {
        arm: Arm,
        index: usize,
        duration_s: f64,
        flown: Flown,
        /// Each scheduled kill and the fault the supervisor measured for it.
        kills: Vec<(Planned, Option<FaultReport>)>,
        other_faults: Vec<FaultReport>,
        spontaneous: Vec<SwitchoverReport>,
        /// Switch-overs the consumers counted but did not list (their record is bounded).
        switchovers_not_listed: u64,
        /// CPU of `uav-stack` and everything it started (getrusage of reaped children).
        tree_cpu_s: Option<f64>,
    }

    impl ArmRun {
        fn baseline_m(&self) -> Option<f64> {
            self.flown.summary.as_ref()?.baseline_deviation_m
        }

        fn baseline_tilt_deg(&self) -> Option<f64> {
            self.flown.summary.as_ref()?.baseline_tilt_deviation_deg
        }

        fn result(&self) -> String {
            let f = &self.flown;
            match (&f.error, &f.diverged, &f.crashed) {
                (Some(e), _, _) => format!("**failed**: {e}"),
                (None, Some(d), _) => format!("**diverged**: {d}"),
                (None, None, Some(c)) => format!("**crashed**: {c}"),
                (None, None, None) => "flew".into(),
            }
        }
    }

    fn run_arm(
        stack: &Path,
        config: &Path,
        dir: &Path,
        arm: Arm,
        index: usize,
        planned: &[Planned],
        duration_s: f64,
    ) -> ArmRun {
        let run_dir = dir.join(format!("run-{index:03}-{}", arm.key()));
        let _ = std::fs::remove_dir_all(&run_dir);
        let run_id = format!(
            "chr{}-{index}{}",
            std::process::id() % 100_000,
            &arm.key()[..1]
        );
        eprintln!(
            "run {index} {}: {} kills, --duration {duration_s}",
            arm.label(),
            planned.len()
        );
        let mut cmd = sb::stack_run(stack, config, duration_s, &run_dir, &run_id);
        for k in planned {
            cmd.arg("--kill").arg(k.arg());
        }
        let cpu_before = children_cpu_s();
        let flown = fly(cmd, &run_dir);
        let tree_cpu_s = children_cpu_s().zip(cpu_before).map(|(b, a)| b - a);
        let faults = flown.summary.as_ref().map_or(&[][..], |s| &s.faults[..]);
        let (matched, other_faults) = match_faults(planned, faults);
        let spontaneous = flown
            .summary
            .as_ref()
            .and_then(|s| s.redundancy.as_ref())
            .map_or_else(Vec::new, |r| spontaneous(&r.switchovers, faults));
        let switchovers_not_listed = flown
            .summary
            .iter()
            .flat_map(|s| &s.processes)
            .flat_map(|p| &p.instances)
            .filter_map(|i| i.arbitration.as_ref())
            .map(|a| a.switchovers_not_listed)
            .sum();
        let run = ArmRun {
            arm,
            index,
            duration_s,
            kills: planned.iter().cloned().zip(matched).collect(),
            other_faults,
            spontaneous,
            switchovers_not_listed,
            tree_cpu_s,
            flown,
        };
        eprintln!(
            "  {} of {} kills measured, {} other faults, {} spontaneous switch-overs, baseline {} mm / {}°, {:.1} s wall",
            run.kills.iter().filter(|(_, f)| f.is_some()).count(),
            run.kills.len(),
            run.other_faults.len(),
            run.spontaneous.len(),
            num(run.baseline_m().map(|m| m * 1e3), 2),
            num(run.baseline_tilt_deg(), 3),
            run.flown.wall_s
        );
        run
    }

    /// The issue's goal for one kill: `max_deviation_m` at most the run's baseline plus 1 mm
    /// and `max_tilt_deviation_deg` under 0.1 deg; a kill without these numbers misses it.
    pub(super) fn meets_goal(f: &FaultReport, baseline_m: Option<f64>) -> bool {
        match (f.max_deviation_m, baseline_m, f.max_tilt_deviation_deg) {
            (Some(d), Some(b), Some(t)) => d <= b + GOAL_EXCESS_M && t < GOAL_TILT_DEG,
            _ => false,
        }
    }

    /// The goal with the tilt measured like the position: over the run's own tilt baseline
    /// (what the host's timing alone tilts the vehicle before the first kill). On a host whose
    /// stalls alone tilt it by more than 0.1°, this is the part of the goal a kill decides.
    pub(super) fn meets_goal_over_baselines(
        f: &FaultReport,
        baseline_m: Option<f64>,
        baseline_tilt_deg: Option<f64>,
    ) -> bool {
        match (f.max_tilt_deviation_deg, baseline_tilt_deg) {
            (Some(t), Some(bt)) => {
                let shifted = FaultReport {
                    max_tilt_deviation_deg: Some(t - bt),
                    ..f.clone()
                };
                meets_goal(&shifted, baseline_m)
            }
            _ => false,
        }
    }

    /// What the kills of one loop cost in one arm.
    #[derive(Debug, Default)]
    struct Tally {
        scheduled: usize,
        measured: usize,
        /// Kills that found the `-b` replica primary (an earlier switch-over made it so).
        killed_b: usize,
        deviation_mm: Vec<f64>,
        excess_mm: Vec<f64>,
        tilt_deg: Vec<f64>,
        tilt_excess_deg: Vec<f64>,
        at_kill_mm: Vec<f64>,
        detect_ms: Vec<f64>,
        switchover_ms: Vec<f64>,
        gap_ms: Vec<f64>,
        failsafe: usize,
        goal: usize,
        goal_over_baselines: usize,
    }

    fn tally(runs: &[ArmRun], arm: Arm, loop_name: &str) -> Tally {
        let mut t = Tally::default();
        for r in runs.iter().filter(|r| r.arm == arm) {
            let baseline_m = r.baseline_m();
            let baseline_tilt_deg = r.baseline_tilt_deg();
            for (_, f) in r.kills.iter().filter(|(k, _)| k.loop_name == loop_name) {
                t.scheduled += 1;
                let Some(f) = f else { continue };
                t.measured += 1;
                t.killed_b += usize::from(f.process.ends_with("-b"));
                let mm = |m: Option<f64>| m.map(|m| m * 1e3);
                t.deviation_mm.extend(mm(f.max_deviation_m));
                t.excess_mm
                    .extend(mm(f.max_deviation_m.zip(baseline_m).map(|(d, b)| d - b)));
                t.tilt_deg.extend(f.max_tilt_deviation_deg);
                t.tilt_excess_deg.extend(
                    f.max_tilt_deviation_deg
                        .zip(baseline_tilt_deg)
                        .map(|(d, b)| d - b),
                );
                t.at_kill_mm.extend(mm(f.deviation_at_kill_m));
                t.detect_ms.extend(f.detect_ms);
                t.switchover_ms.extend(f.switchover_ms);
                t.gap_ms.extend(f.longest_gap_ms);
                t.failsafe += usize::from(f.failsafe);
                t.goal += usize::from(meets_goal(f, baseline_m));
                t.goal_over_baselines +=
                    usize::from(meets_goal_over_baselines(f, baseline_m, baseline_tilt_deg));
            }
        }
        t
    }

    /// Median (the mean of the middle two for an even count), nearest-rank p95 and max.
    pub(super) fn spread(v: &[f64]) -> Option<[f64; 3]> {
        let median = sb::median(v)?;
        let mut s: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
        s.sort_by(f64::total_cmp);
        let p95 = s[((0.95 * s.len() as f64).ceil() as usize).clamp(1, s.len()) - 1];
        Some([median, p95, s[s.len() - 1]])
    }

    fn spread_cell(v: &[f64], digits: usize) -> String {
        spread(v).map_or("—".into(), |q| {
            q.map(|x| num(Some(x), digits)).join(" / ")
        })
    }

    fn spread_json(v: &[f64]) -> Value {
        let q = spread(v);
        json!({"n": v.len(), "median": q.map(|q| q[0]), "p95": q.map(|q| q[1]), "max": q.map(|q| q[2])})
    }

    fn share(n: usize, of: usize) -> String {
        if of == 0 {
            "—".into()
        } else {
            format!("{n} of {of} ({:.0} %)", 100.0 * n as f64 / of as f64)
        }
    }

    /// A row of the side-by-side table: what, the cell of one loop in one arm, and the value
    /// whose hot / single ratio is shown (`None`: no ratio makes sense).
    type Row = (
        &'static str,
        fn(&Tally) -> String,
        Option<fn(&Tally) -> Option<f64>>,
    );

    const ROWS: [Row; 15] = [
        ("kills scheduled", |t| t.scheduled.to_string(), None),
        (
            "measured (a fault report)",
            |t| share(t.measured, t.scheduled),
            None,
        ),
        (
            "found the `-b` replica primary",
            |t| share(t.killed_b, t.measured),
            None,
        ),
        (
            "`max_deviation_m` (mm)",
            |t| spread_cell(&t.deviation_mm, 2),
            Some(|t| sb::median(&t.deviation_mm)),
        ),
        (
            "`max_deviation_m` − run's `baseline_deviation_m` (mm)",
            |t| spread_cell(&t.excess_mm, 2),
            Some(|t| sb::median(&t.excess_mm).filter(|m| *m > 0.0)),
        ),
        (
            "`max_tilt_deviation_deg`",
            |t| spread_cell(&t.tilt_deg, 3),
            Some(|t| sb::median(&t.tilt_deg)),
        ),
        (
            "`max_tilt_deviation_deg` − run's `baseline_tilt_deviation_deg`",
            |t| spread_cell(&t.tilt_excess_deg, 3),
            Some(|t| sb::median(&t.tilt_excess_deg).filter(|m| *m > 0.0)),
        ),
        (
            "`deviation_at_kill_m` (mm)",
            |t| spread_cell(&t.at_kill_mm, 2),
            None,
        ),
        ("`detect_ms`", |t| spread_cell(&t.detect_ms, 1), None),
        (
            "`switchover_ms`",
            |t| spread_cell(&t.switchover_ms, 2),
            None,
        ),
        ("`longest_gap_ms`", |t| spread_cell(&t.gap_ms, 2), None),
        (
            "switched to the other replica",
            |t| share(t.switchover_ms.len(), t.measured),
            None,
        ),
        ("failsafe", |t| share(t.failsafe, t.measured), None),
        (
            "**goal**: ≤ baseline + 1 mm and tilt deviation < 0.1°",
            |t| share(t.goal, t.scheduled),
            None,
        ),
        (
            "goal over both baselines: ≤ baseline + 1 mm and ≤ tilt baseline + 0.1°",
            |t| share(t.goal_over_baselines, t.scheduled),
            None,
        ),
    ];

    /// The side-by-side table: a row per metric, per loop a column for each arm and the ratio.
    fn table(tallies: &BTreeMap<(&str, Arm), Tally>) -> String {
        let mut md = String::from("| |");
        for l in LOOPS {
            md.push_str(&format!(" {l} single | {l} hot standby | hot / single |"));
        }
        md.push_str("\n|---|");
        md.push_str(&"---:|---:|---:|".repeat(LOOPS.len()));
        md.push('\n');
        for (what, cell, ratio) in ROWS {
            md.push_str(&format!("| {what} |"));
            for l in LOOPS {
                let (s, h) = (&tallies[&(l, Arm::Single)], &tallies[&(l, Arm::HotStandby)]);
                let r = ratio.map_or(String::new(), |r| sb::ratio_cell(r(h), r(s)));
                md.push_str(&format!(" {} | {} | {r} |", cell(s), cell(h)));
            }
            md.push('\n');
        }
        md
    }

    fn tally_json(t: &Tally) -> Value {
        json!({
            "scheduled": t.scheduled, "measured": t.measured, "found_b_primary": t.killed_b,
            "max_deviation_mm": spread_json(&t.deviation_mm),
            "excess_over_baseline_mm": spread_json(&t.excess_mm),
            "max_tilt_deviation_deg": spread_json(&t.tilt_deg),
            "tilt_excess_over_baseline_deg": spread_json(&t.tilt_excess_deg),
            "deviation_at_kill_mm": spread_json(&t.at_kill_mm),
            "detect_ms": spread_json(&t.detect_ms),
            "switchover_ms": spread_json(&t.switchover_ms),
            "longest_gap_ms": spread_json(&t.gap_ms),
            "switched": t.switchover_ms.len(), "failsafe": t.failsafe, "goal_met": t.goal,
            "goal_over_baselines_met": t.goal_over_baselines,
        })
    }

    /// A row of the CPU table: what, and its median per run in each arm ([`ARMS`]' order).
    type CpuRow = (String, [Option<f64>; 2]);

    const ALL: &str = "all processes";
    const BUSY: &str = "cores busy (all processes / flight s)";
    const TREE: &str = "uav-stack and all it started";

    /// CPU time per run, median over an arm's runs: per process (`processes[].cpu_s`), all of
    /// them, that over the flight's length (two cores are 2.0), and `uav-stack` with everything
    /// it started (getrusage: the supervisor, the recorder and the nominal flight too).
    fn cpu(runs: &[ArmRun]) -> Vec<CpuRow> {
        let figures = |r: &ArmRun| -> Vec<(String, f64)> {
            let mut v = Vec::new();
            if let Some(s) = &r.flown.summary {
                v.extend(s.processes.iter().map(|p| (p.name.clone(), p.cpu_s)));
                let all: f64 = s.processes.iter().map(|p| p.cpu_s).sum();
                v.push((ALL.to_string(), all));
                if s.duration_s > 0.0 {
                    v.push((BUSY.to_string(), all / s.duration_s));
                }
            }
            v.extend(r.tree_cpu_s.map(|c| (TREE.to_string(), c)));
            v
        };
        let per_run: Vec<(Arm, Vec<(String, f64)>)> =
            runs.iter().map(|r| (r.arm, figures(r))).collect();
        let mut names: Vec<String> = Vec::new();
        for (n, _) in per_run.iter().flat_map(|(_, f)| f) {
            if !names.contains(n) && ![ALL, BUSY, TREE].contains(&n.as_str()) {
                names.push(n.clone());
            }
        }
        names.extend([ALL, BUSY, TREE].map(String::from));
        names
            .into_iter()
            .map(|n| {
                let median = |arm: Arm| {
                    let v: Vec<f64> = per_run
                        .iter()
                        .filter(|(a, _)| *a == arm)
                        .flat_map(|(_, f)| f.iter().filter(|(m, _)| *m == n).map(|(_, x)| *x))
                        .collect();
                    sb::median(&v)
                };
                let cells = ARMS.map(median);
                (n, cells)
            })
            .collect()
    }

    pub(super) fn main(a: &Args) {
        let mut a = a.clone();
        a.config = Some(config_path(&a));
        let base = soak_config(&a).unwrap_or_else(|why| refuse(why));
        let duration_s = duration_s(&a, &base);
        let stack = sb::find_stack().unwrap_or_else(|e| {
            eprintln!("chaos: {e}");
            std::process::exit(1);
        });
        let out = a.out.join("chaos-redundancy");
        let runs_dir = out.join("runs");
        std::fs::create_dir_all(&runs_dir).expect("results dir");
        let config_file = a.config.clone().expect("resolved above");
        let mut configs = BTreeMap::new();
        for arm in ARMS {
            let mut c = base.clone();
            c.redundancy.attitude = arm.redundancy();
            c.redundancy.position = arm.redundancy();
            let text = format!(
                "# written by the chaos bench (--redundancy, arm {}): `{}` with a restart policy that never ends the soak\n{}",
                arm.label(),
                config_file.display(),
                c.to_toml()
            );
            let path = runs_dir.join(format!("{}.toml", arm.key()));
            std::fs::write(&path, &text).expect("config");
            configs.insert(arm.key(), (path, text));
        }
        let per_loop = a.kills();
        let plan = schedule(a.seed, per_loop, a.per_run, duration_s, a.gap_s);
        let machine = sb::machine();
        let load_before = sb::loadavg();
        let started = Instant::now();
        let mut runs = Vec::new();
        for (i, kills) in plan.iter().enumerate() {
            for arm in ARMS {
                let config = &configs[arm.key()].0;
                runs.push(run_arm(
                    &stack, config, &runs_dir, arm, i, kills, duration_s,
                ));
            }
        }
        let load_after = sb::loadavg();
        let total_s = started.elapsed().as_secs_f64();

        let mut tallies = BTreeMap::new();
        for l in LOOPS {
            for arm in ARMS {
                tallies.insert((l, arm), tally(&runs, arm, l));
            }
        }
        let table = table(&tallies);
        let of_arm = |arm: Arm| runs.iter().filter(move |r| r.arm == arm);
        let count =
            |arm: Arm, pred: &dyn Fn(&ArmRun) -> bool| of_arm(arm).filter(|r| pred(r)).count();

        // -------------------------------------------------------------------------------------
        // Report
        let mut md = String::new();
        md.push_str("# Chaos bench: hot standby against a single replica\n\n");
        md.push_str(&format!(
            "{per_loop} kills of each loop's primary per arm (`--kill attitude-primary@T`, \
             `--kill position-primary@T`: the replica the consumer uses as primary when the \
             kill is due; without a hot standby the loop itself), {} runs per arm of {duration_s} \
             s each, at most {} kills per run at least {} s apart between {MARGIN_S} s after the \
             start and {MARGIN_S} s before the end, drawn from seed {} (the same kills in both \
             arms). Each run of kills flew `{}` first with `[redundancy] attitude = position = \
             \"single\"`, then with both `\"hot-standby\"` (alternating run by run, so host noise \
             hits both alike), with `[supervisor] restart = true, max_restarts = \
             {MAX_RESTARTS}`{}. Total {total_s:.0} s.\n\n\
             A kill's cost is measured by the supervisor against the nominal flight (`uav-stack \
             sim`) over the kill's window (to the next kill or the end); the **baseline** is \
             the run's deviation before its first kill: what real-time timing alone costs. \
             Cells: median / p95 / max over the kills that have the value; hot / single: the \
             ratio of the medians. `detect_ms` and `failsafe` are the supervisor's: the first \
             stale report of the loop's output, and any failsafe, anywhere in the kill's window; \
             with a hot standby the output goes stale only when both replicas are late, so these \
             may be a later host stall rather than the kill.\n\n",
            plan.len(),
            a.per_run,
            a.gap_s,
            a.seed,
            config_file.display(),
            if a.fifo > 0 {
                format!(", `[realtime] fifo_priority = {}`", a.fifo)
            } else {
                String::new()
            },
        ));
        md.push_str(&table);
        let goal = |l: &str, arm: Arm| {
            let t = &tallies[&(l, arm)];
            share(t.goal, t.scheduled)
        };
        md.push_str(&format!(
            "\n**Goal** (a hot-standby primary kill costs at most the unfaulted baseline + \
             {} mm and under {GOAL_TILT_DEG}° of tilt deviation): hot standby attitude {}, \
             position {}; the same kills single: attitude {}, position {}.\n\n",
            GOAL_EXCESS_M * 1e3,
            goal("attitude", Arm::HotStandby),
            goal("position", Arm::HotStandby),
            goal("attitude", Arm::Single),
            goal("position", Arm::Single),
        ));

        md.push_str("## Runs\n\n| | single | hot standby |\n|---|---:|---:|\n");
        let run_rows: [(&str, &dyn Fn(Arm) -> String); 10] = [
            ("runs", &|arm| of_arm(arm).count().to_string()),
            ("flew (exit status 0)", &|arm| {
                count(arm, &|r| r.flown.completed).to_string()
            }),
            ("diverged / crashed", &|arm| {
                format!(
                    "{} / {}",
                    count(arm, &|r| r.flown.diverged.is_some()),
                    count(arm, &|r| r.flown.crashed.is_some())
                )
            }),
            ("failed (error below)", &|arm| {
                count(arm, &|r| r.flown.error.is_some()).to_string()
            }),
            ("baseline deviation (mm)", &|arm| {
                let v: Vec<f64> = of_arm(arm)
                    .filter_map(|r| r.baseline_m())
                    .map(|m| m * 1e3)
                    .collect();
                spread_cell(&v, 2)
            }),
            ("baseline tilt deviation (°)", &|arm| {
                let v: Vec<f64> = of_arm(arm).filter_map(|r| r.baseline_tilt_deg()).collect();
                spread_cell(&v, 3)
            }),
            ("faults no kill explains", &|arm| {
                of_arm(arm)
                    .map(|r| r.other_faults.len())
                    .sum::<usize>()
                    .to_string()
            }),
            ("spontaneous switch-overs", &|arm| {
                of_arm(arm)
                    .map(|r| r.spontaneous.len())
                    .sum::<usize>()
                    .to_string()
            }),
            ("switch-overs not listed (bounded record)", &|arm| {
                of_arm(arm)
                    .map(|r| r.switchovers_not_listed)
                    .sum::<u64>()
                    .to_string()
            }),
            ("disagreements / second answers compared", &|arm| {
                let r = of_arm(arm).filter_map(|r| r.flown.summary.as_ref()?.redundancy.as_ref());
                let (d, c) = r.fold((0, 0), |(d, c), r| (d + r.disagreements, c + r.compared));
                format!("{d} / {c}")
            }),
        ];
        for (what, cell) in run_rows {
            md.push_str(&format!(
                "| {what} | {} | {} |\n",
                cell(Arm::Single),
                cell(Arm::HotStandby)
            ));
        }
        md.push('\n');

        let cpu_rows = cpu(&runs);
        md.push_str(
            "## CPU per run\n\nMedian over the runs (s of CPU per run; `processes[].cpu_s`, \
             and for the whole, getrusage of `uav-stack` and everything it started and \
             reaped, the recorder and the nominal flight included):\n\n\
             | | single | hot standby | hot / single |\n|---|---:|---:|---:|\n",
        );
        for (n, [s, h]) in &cpu_rows {
            let (s, h) = (*s, *h);
            md.push_str(&format!(
                "| {n} | {} | {} | {} |\n",
                num(s, 2),
                num(h, 2),
                sb::ratio_cell(h, s)
            ));
        }
        md.push('\n');

        let spontaneous: Vec<&ArmRun> = runs.iter().filter(|r| !r.spontaneous.is_empty()).collect();
        if !spontaneous.is_empty() {
            md.push_str("## Spontaneous switch-overs\n\n| run | loop | consumer | from → to | declared at s | switchover ms |\n|---|---|---|---|---:|---:|\n");
            for r in spontaneous {
                for s in &r.spontaneous {
                    md.push_str(&format!(
                        "| {} {} | {} | {} #{} | {} #{} → {} #{} | {:.3} | {:.2} |\n",
                        r.index,
                        r.arm.label(),
                        s.loop_name,
                        s.consumer,
                        s.consumer_instance,
                        s.record.from,
                        s.record.from_instance,
                        s.record.to,
                        s.record.to_instance,
                        s.declared_s,
                        s.record.switchover_ms
                    ));
                }
            }
            md.push('\n');
        }

        md.push_str(
            "## Every run\n\n| run | arm | kills | measured | restarts | baseline mm | \
             baseline ° | spontaneous | result | wall s |\n|---:|---|---:|---:|---:|---:|---:|---:|---|---:|\n",
        );
        for r in &runs {
            md.push_str(&format!(
                "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {:.1} |\n",
                r.index,
                r.arm.label(),
                r.kills.len(),
                r.kills.iter().filter(|(_, f)| f.is_some()).count(),
                r.flown
                    .summary
                    .as_ref()
                    .map_or("n/a".into(), |s| s.restarts.to_string()),
                num(r.baseline_m().map(|m| m * 1e3), 2),
                num(r.baseline_tilt_deg(), 3),
                r.spontaneous.len(),
                r.result(),
                r.flown.wall_s
            ));
        }
        md.push('\n');

        md.push_str("## Machine\n\n");
        md.push_str(&sb::machine_markdown(&machine));
        md.push_str(&format!(
            "* load average before: {load_before}; after: {load_after} (other work may share the \
             machine)\n* SCHED_FIFO: {}\n",
            fifo_text(&a, &base)
        ));

        let report = json!({
            "kills_per_loop_per_arm": per_loop,
            "per_run": a.per_run,
            "gap_s": a.gap_s,
            "duration_s": duration_s,
            "seed": a.seed,
            "config_file": config_file,
            "configs": configs.iter().map(|(k, (_, text))| (k.to_string(), json!(text))).collect::<serde_json::Map<_, _>>(),
            "goal": {"excess_over_baseline_m": GOAL_EXCESS_M, "tilt_deviation_deg": GOAL_TILT_DEG},
            "total_s": total_s,
            "machine": machine,
            "loadavg_before": load_before,
            "loadavg_after": load_after,
            "sched_fifo": fifo_text(&a, &base),
            "loops": LOOPS.iter().map(|l| (l.to_string(), json!({
                "single": tally_json(&tallies[&(*l, Arm::Single)]),
                "hot-standby": tally_json(&tallies[&(*l, Arm::HotStandby)]),
            }))).collect::<serde_json::Map<_, _>>(),
            "cpu_s_per_run_median": cpu_rows.iter().map(|(n, [s, h])| (n.clone(), json!({
                "single": s, "hot-standby": h,
            }))).collect::<serde_json::Map<_, _>>(),
            "runs": runs.iter().map(|r| {
                let s = r.flown.summary.as_ref();
                json!({
                    "index": r.index, "arm": r.arm.key(), "duration_s": r.duration_s,
                    "completed": r.flown.completed, "error": r.flown.error,
                    "diverged": r.flown.diverged, "crashed": r.flown.crashed,
                    "wall_s": r.flown.wall_s,
                    "restarts": s.map(|s| s.restarts),
                    "baseline_deviation_m": r.baseline_m(),
                    "baseline_tilt_deviation_deg": r.baseline_tilt_deg(),
                    "cpu_s": s.map(|s| s.processes.iter().map(|p| (p.name.clone(), json!(p.cpu_s))).collect::<serde_json::Map<_, _>>()),
                    "tree_cpu_s": r.tree_cpu_s,
                    "redundancy": s.and_then(|s| s.redundancy.as_ref()),
                    "kills": r.kills.iter().map(|(k, f)| json!({
                        "loop": k.loop_name, "at_s": k.at_s, "fault": f,
                        "goal_met": f.as_ref().map(|f| meets_goal(f, r.baseline_m())),
                        "goal_over_baselines_met": f.as_ref().map(|f| {
                            meets_goal_over_baselines(f, r.baseline_m(), r.baseline_tilt_deg())
                        }),
                    })).collect::<Vec<_>>(),
                    "other_faults": r.other_faults,
                    "spontaneous_switchovers": r.spontaneous,
                    "switchovers_not_listed": r.switchovers_not_listed,
                })
            }).collect::<Vec<_>>(),
        });
        uav_bench::write_report(&out, &md, &report);
        println!("{table}");
    }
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
        assert_eq!((a.kills(), a.seed, a.per_run, a.fifo), (200, 1, 20, 0));
        assert!(!a.redundancy);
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
    #[test]
    fn the_redundancy_mode_flies_the_square_in_wind_by_default_for_its_whole_mission() {
        let a = Args::try_parse_from(["chaos", "--redundancy"]).unwrap();
        assert!(a.redundancy && a.check().is_ok());
        assert_eq!((a.kills(), a.per_run, a.gap_s), (100, 20, 1.5));
        // The path in the checkout; the scenario compiled in, since CI's unprivileged pass runs
        // this test where the checkout cannot be read.
        let path = redundancy::config_path(&a);
        assert!(path.ends_with("scenarios/square-wind.toml"), "{path:?}");
        let c = Config::from_toml(include_str!("../../../scenarios/square-wind.toml")).unwrap();
        // the square's last hold ends at 32.5 s: + 2 s without kills, rounded up
        assert_eq!(redundancy::duration_s(&a, &c), 35.0);
        let short = Args::try_parse_from(["chaos", "--redundancy", "--per-run", "4"]).unwrap();
        assert_eq!(redundancy::duration_s(&short, &Config::default()), 9.0);
        let tight = Args::try_parse_from([
            "chaos",
            "--redundancy",
            "--duration",
            "20",
            "--per-run",
            "20",
        ])
        .unwrap();
        assert!(
            tight
                .check()
                .unwrap_err()
                .starts_with("--duration 20: 20 kills")
        );
        let freezes = Args::try_parse_from(["chaos", "--redundancy", "--freezes", "1"]).unwrap();
        assert!(freezes.check().unwrap_err().starts_with("--freezes"));
    }

    #[test]
    fn the_kill_schedule_is_the_seeds_balanced_spaced_and_inside_the_margins() {
        let plan = redundancy::schedule(7, 25, 20, 35.0, 1.5);
        assert_eq!(plan, redundancy::schedule(7, 25, 20, 35.0, 1.5));
        assert_ne!(plan, redundancy::schedule(8, 25, 20, 35.0, 1.5));
        assert_eq!(plan.iter().map(Vec::len).collect::<Vec<_>>(), [20, 20, 10]);
        for l in redundancy::LOOPS {
            let n = plan.iter().flatten().filter(|k| k.loop_name == l).count();
            assert_eq!(n, 25, "{l}");
        }
        for run in &plan {
            assert!(run[0].at_s >= MARGIN_S && run[run.len() - 1].at_s <= 35.0 - MARGIN_S);
            for w in run.windows(2) {
                assert!(w[1].at_s - w[0].at_s >= 1.5 - 1e-9, "{w:?}");
            }
        }
        let k = &plan[0][0];
        assert_eq!(k.arg(), format!("{}-primary@{}", k.loop_name, k.at_s));
    }

    fn fault(process: &str, kill_at_s: f64) -> FaultReport {
        FaultReport {
            process: process.into(),
            switchover_ms: None,
            longest_gap_ms: None,
            kill_at_s,
            external: false,
            kind: uav_report::run_files::FaultKind::Signal,
            kill_tick: 0,
            kill_sim_s: kill_at_s,
            window_sim_s: 1.0,
            detect_ms: None,
            hang_detect_ms: None,
            exit_seen_ms: None,
            restart_ms: None,
            back_ms: None,
            failsafe: false,
            max_tilt_deg: 1.0,
            deviation_at_kill_m: None,
            max_deviation_m: Some(0.0025),
            max_tilt_deviation_deg: Some(0.05),
            rejoin_s: Some(0.0),
            rejoin_band_m: 0.005,
        }
    }

    #[test]
    fn every_kill_is_matched_to_its_fault_or_counted_unmeasured() {
        use redundancy::Planned;
        let planned = [
            Planned {
                loop_name: "attitude",
                at_s: 3.0,
            },
            Planned {
                loop_name: "position",
                at_s: 4.5,
            },
            Planned {
                loop_name: "attitude",
                at_s: 6.0,
            },
        ];
        let mut hang = fault("position-b", 6.01);
        hang.kind = uav_report::run_files::FaultKind::Hang;
        // the position kill sent no signal (no fault): unmeasured; the hang is no kill of ours
        let faults = [fault("attitude", 3.004), hang, fault("attitude-b", 6.003)];
        let (matched, others) = redundancy::match_faults(&planned, &faults);
        let got: Vec<Option<&str>> = matched
            .iter()
            .map(|f| f.as_ref().map(|f| f.process.as_str()))
            .collect();
        assert_eq!(got, [Some("attitude"), None, Some("attitude-b")]);
        assert_eq!(others.len(), 1);
        assert_eq!(others[0].process, "position-b");
    }

    #[test]
    fn a_switchover_no_kill_explains_is_spontaneous() {
        use uav_report::run_files::{SwitchoverRecord, SwitchoverReport};
        let sw = |loop_name: &str, consumer: &str, from: &str, declared_s: f64| SwitchoverReport {
            loop_name: loop_name.into(),
            consumer: consumer.into(),
            declared_s,
            at_s: declared_s,
            record: SwitchoverRecord {
                from: from.into(),
                ..Default::default()
            },
            ..Default::default()
        };
        let faults = [fault("position", 3.0), fault("attitude-b", 5.0)];
        let switchovers = [
            sw("position", "attitude", "position", 3.03),
            sw("position", "attitude-b", "position", 3.03),
            sw("attitude", "plant", "attitude-b", 5.02),
            // before any kill, from a replica nobody killed, and after the next kill
            sw("attitude", "plant", "attitude", 2.0),
            sw("position", "attitude", "position-b", 4.0),
            sw("position", "attitude", "position", 5.5),
        ];
        let s = redundancy::spontaneous(&switchovers, &faults);
        let at: Vec<f64> = s.iter().map(|s| s.declared_s).collect();
        assert_eq!(at, [2.0, 4.0, 5.5]);
    }

    #[test]
    fn the_goal_is_the_baseline_plus_1_mm_and_under_a_tenth_of_a_degree() {
        let f = fault("attitude", 3.0); // 2.5 mm, 0.05 deg
        assert!(redundancy::meets_goal(&f, Some(0.0015)));
        assert!(!redundancy::meets_goal(&f, Some(0.0014)));
        assert!(!redundancy::meets_goal(&f, None), "no baseline: not met");
        let tilted = FaultReport {
            max_tilt_deviation_deg: Some(0.1),
            ..f.clone()
        };
        assert!(!redundancy::meets_goal(&tilted, Some(0.01)));
        // Over the tilt baseline: 0.1 deg over a 0.02 deg baseline is 0.08 deg of the kill's.
        assert!(redundancy::meets_goal_over_baselines(
            &tilted,
            Some(0.01),
            Some(0.02)
        ));
        assert!(!redundancy::meets_goal_over_baselines(
            &tilted,
            Some(0.01),
            Some(0.0)
        ));
        assert!(!redundancy::meets_goal_over_baselines(
            &tilted,
            Some(0.01),
            None
        ));
        let unmeasured = FaultReport {
            max_deviation_m: None,
            ..f
        };
        assert!(!redundancy::meets_goal(&unmeasured, Some(0.01)));
        assert_eq!(
            redundancy::spread(&[3.0, 1.0, 2.0, 4.0]),
            Some([2.5, 4.0, 4.0])
        );
        let v: Vec<f64> = (1..=100).map(f64::from).collect();
        assert_eq!(redundancy::spread(&v), Some([50.5, 95.0, 100.0]));
        assert_eq!(redundancy::spread(&[]), None);
    }
}
