//! The real stack under load, beside `cyclictest` in the same conditions.
//!
//! ```text
//! cargo run --release -p uav-bench --bin stack -- [--seconds 10] [--out results] [--fifo 50]
//!     [--load-core 0] [--cyclictest both|default|laptop|off]
//! ```
//!
//! Conditions: {idle, one core loaded, both cores loaded} x {SCHED_OTHER, SCHED_FIFO where
//! allowed} x {timer, event trigger}. Under each load and policy it first runs `cyclictest` (two
//! threads pinned to cores 0 and 1, 1 kHz, `-h 10000`), then `uav-stack run --mode realtime` for
//! `--seconds` with the timer trigger and again with the event trigger. cyclictest normally holds
//! `/dev/cpu_dma_latency` at 0 (idle vCPUs poll); the stack does not, so with `--cyclictest both`
//! it also runs `cyclictest --laptop` (idle vCPUs halt, as they do under the stack).
//!
//! Load comes from `stress-ng --cpu N --taskset C` if it is installed, else from a built-in hog
//! (this binary re-executed with `--hog CORE`: a busy loop pinned to the core). Nothing is
//! installed; what is missing is said in the output and the report.
//!
//! Writes `<out>/stack/report.md`, `report.json`, `wakeup.<load>-<policy>.png|svg` and keeps each
//! run's directory under `<out>/stack/runs/`.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use clap::Parser;
use hdrhistogram::Histogram;
use serde_json::{Value, json};
use uav_bench::stackbench::{
    self as sb, Cyclic, CyclicStats, Figure, MAX, P50, P99, P99_9, metric, us,
};
use uav_report::run_files::{LatencyBlock, MetricSummary, Summary};

const PROCESSES: [&str; 3] = ["plant", "position", "attitude"];
const TRIGGERS: [&str; 2] = ["timer", "event"];

/// The real stack under load, beside `cyclictest` in the same conditions.
///
/// Conditions: {idle, one core loaded, both cores loaded} x {SCHED_OTHER, SCHED_FIFO where
/// allowed (root or `ulimit -r`)} x {timer, event trigger}. Under each load and policy it first
/// runs `cyclictest` (two threads pinned to cores 0 and 1, 1 kHz, `-h 10000`), then `uav-stack
/// run --mode realtime` for `--seconds` with the timer trigger and again with the event trigger.
/// cyclictest normally holds `/dev/cpu_dma_latency` at 0 (idle vCPUs poll); the stack does not,
/// so with `--cyclictest both` it also runs `cyclictest --laptop` (idle vCPUs halt, as they do
/// under the stack). Needs the stack's binaries next to this one (`cargo build
/// --release` first).
///
/// Load comes from `stress-ng --cpu N --taskset C` if it is installed, else from a built-in
/// busy loop pinned to the core. Nothing is installed; what is missing is said in the output and
/// the report.
///
/// Writes <out>/stack/report.md, report.json, wakeup.<load>-<policy>.png|svg and keeps each
/// run's directory under <out>/stack/runs/.
#[derive(Debug, Clone, Parser)]
#[command(name = "stack", args_override_self = true)]
struct Cli {
    /// Length of each `uav-stack run` and each cyclictest run, in seconds (at least 1).
    #[arg(long, value_name = "S", default_value_t = 10.0, value_parser = seconds)]
    seconds: f64,
    /// Results directory: the report goes to DIR/stack.
    #[arg(long, value_name = "DIR", default_value = "results")]
    out: PathBuf,
    /// SCHED_FIFO priority of the FIFO conditions, for the stack's loops and cyclictest
    /// (1..=99); those conditions run only if root or `ulimit -r` allows it.
    #[arg(long, value_name = "PRIO", default_value_t = 50,
          value_parser = clap::value_parser!(i32).range(1..=99))]
    fifo: i32,
    /// The core the one-core load runs on (the both-cores load takes cores 0 and 1).
    #[arg(long, value_name = "N", default_value_t = 0)]
    load_core: usize,
    /// Which cyclictest baselines to run under each load and policy.
    #[arg(long, value_enum, default_value_t = CyclictestRuns::Both)]
    cyclictest: CyclictestRuns,
    /// Internal: be the built-in load on core N (a busy loop until killed).
    #[arg(long, value_name = "N", hide = true)]
    hog: Option<usize>,
}

/// The cyclictest runs of each condition.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum CyclictestRuns {
    /// As it runs by default, then with `--laptop`.
    Both,
    /// As it runs by default: holding `/dev/cpu_dma_latency` at 0.
    Default,
    /// With `--laptop`: not holding it, as under the stack.
    Laptop,
    /// No cyclictest baseline.
    Off,
}

/// `--seconds`: finite, at least 1.
fn seconds(v: &str) -> Result<f64, String> {
    let s: f64 = v.parse().map_err(|e| format!("{e}"))?;
    if s.is_finite() && s >= 1.0 {
        Ok(s)
    } else {
        Err("seconds must be finite and at least 1".into())
    }
}

/// The validated options of a benchmark run.
#[derive(Debug, Clone)]
struct Args {
    seconds: f64,
    out: PathBuf,
    fifo: i32,
    load_core: usize,
    /// The cyclictest runs of each condition: `false` as it runs by default, `true` with
    /// `--laptop`.
    cyclictest: Vec<bool>,
}

impl From<Cli> for Args {
    fn from(c: Cli) -> Args {
        Args {
            seconds: c.seconds,
            out: c.out,
            fifo: c.fifo,
            load_core: c.load_core,
            cyclictest: match c.cyclictest {
                CyclictestRuns::Both => vec![false, true],
                CyclictestRuns::Default => vec![false],
                CyclictestRuns::Laptop => vec![true],
                CyclictestRuns::Off => vec![],
            },
        }
    }
}

/// The built-in CPU hog: pinned to `core`, dies with its parent, spins until killed.
fn hog(core: usize) -> ! {
    // SAFETY: prctl(PR_SET_PDEATHSIG) with a valid signal number.
    unsafe { libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL as libc::c_ulong) };
    if !core_affinity::set_for_current(core_affinity::CoreId { id: core }) {
        eprintln!("hog: cannot pin to core {core}");
    }
    let mut x = 0u64;
    loop {
        x = std::hint::black_box(x.wrapping_mul(6364136223846793005).wrapping_add(1));
    }
}

// ---------------------------------------------------------------------------------------------
// Load

#[derive(Debug, Clone, Copy, PartialEq)]
enum Load {
    Idle,
    One,
    Both,
}

impl Load {
    fn name(self) -> &'static str {
        match self {
            Load::Idle => "idle",
            Load::One => "one-core",
            Load::Both => "both-cores",
        }
    }
}

/// A running load generator.
struct Loader {
    children: Vec<Child>,
    what: String,
}

impl Loader {
    fn start(load: Load, core: usize, stress_ng: Option<&Path>) -> Loader {
        let cores: Vec<usize> = match load {
            Load::Idle => return Loader::none(),
            Load::One => vec![core],
            Load::Both => vec![0, 1],
        };
        let set = cores
            .iter()
            .map(usize::to_string)
            .collect::<Vec<_>>()
            .join(",");
        let children = if let Some(s) = stress_ng {
            let mut c = Command::new(s);
            c.args([
                "--cpu",
                &cores.len().to_string(),
                "--taskset",
                &set,
                "--quiet",
            ])
            .stdout(Stdio::null())
            .stderr(Stdio::null());
            vec![c.spawn().expect("spawn stress-ng")]
        } else {
            let exe = std::env::current_exe().expect("exe");
            cores
                .iter()
                .map(|c| {
                    Command::new(&exe)
                        .args(["--hog", &c.to_string()])
                        .spawn()
                        .expect("spawn hog")
                })
                .collect()
        };
        let what = match stress_ng {
            Some(_) => format!("stress-ng --cpu {} --taskset {set}", cores.len()),
            None => format!("built-in hog on core(s) {set}"),
        };
        // let the load settle on its cores
        std::thread::sleep(Duration::from_millis(500));
        Loader { children, what }
    }

    fn none() -> Loader {
        Loader {
            children: Vec::new(),
            what: "none".into(),
        }
    }

    fn stop(mut self) {
        for c in &mut self.children {
            // SIGTERM (stress-ng stops its workers), then SIGKILL if it is still there.
            // SAFETY: kill on the pid of a child we spawned and have not reaped.
            unsafe { libc::kill(c.id() as libc::pid_t, libc::SIGTERM) };
        }
        let end = Instant::now() + Duration::from_secs(3);
        for c in &mut self.children {
            while c.try_wait().ok().flatten().is_none() && Instant::now() < end {
                std::thread::sleep(Duration::from_millis(20));
            }
            if c.try_wait().ok().flatten().is_none() {
                let _ = c.kill();
                let _ = c.wait();
            }
        }
    }
}

// ---------------------------------------------------------------------------------------------
// cyclictest

#[derive(Debug)]
struct CtRun {
    laptop: bool,
    stats: Option<CyclicStats>,
    hist: Option<Histogram<u64>>,
    command: String,
    error: Option<String>,
}

fn run_cyclictest(ct: &Path, seconds: f64, fifo: Option<i32>, laptop: bool) -> CtRun {
    let secs = (seconds.ceil() as u64).max(1).to_string();
    let mut args: Vec<String> = [
        "-m", "-q", "-t2", "-a", "0,1", "-i", "1000", "-D", &secs, "-h", "10000",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    match fifo {
        Some(p) => args.extend(["--policy=fifo".into(), "-p".into(), p.to_string()]),
        None => args.push("--policy=other".into()),
    }
    if laptop {
        args.push("--laptop".into());
    }
    let command = format!("cyclictest {}", args.join(" "));
    eprintln!("  {command}");
    let out = Command::new(ct).args(&args).output();
    let (stats, hist, error) = match out {
        Err(e) => (None, None, Some(format!("cannot run cyclictest: {e}"))),
        Ok(o) => {
            let c: Cyclic = sb::parse_cyclictest(&String::from_utf8_lossy(&o.stdout));
            let stats = c.stats();
            let err = (!o.status.success() || stats.is_none()).then(|| {
                format!(
                    "cyclictest {}: {}",
                    o.status,
                    String::from_utf8_lossy(&o.stderr).trim()
                )
            });
            (stats, stats.map(|_| c.histogram()), err)
        }
    };
    if let Some(e) = &error {
        eprintln!("  {e}");
    }
    CtRun {
        laptop,
        stats,
        hist,
        command,
        error,
    }
}

// ---------------------------------------------------------------------------------------------
// The stack

#[derive(Debug)]
struct StackRun {
    trigger: &'static str,
    dir: PathBuf,
    error: Option<String>,
    /// The run's line if its flight diverged (exit status 3): a result.
    diverged: Option<String>,
    /// `None` when the run left no readable `summary.json` (`error` says why).
    summary: Option<Summary>,
    latency: Option<LatencyBlock>,
    /// Every process's SCHED_FIFO line said applied (`None`: not requested).
    fifo_applied: Option<bool>,
    refused: Vec<String>,
    /// Wake-up lateness of every process merged, when the run left histograms.
    wakeup_all: Option<Histogram<u64>>,
}

fn config_text(trigger: &str, fifo: Option<i32>) -> String {
    format!(
        "# written by the stack benchmark\n\
         [position]\ntrigger = \"{trigger}\"\n\n\
         [attitude]\ntrigger = \"{trigger}\"\n\n\
         [realtime]\nfifo_priority = {}\npin_cores = true\nmlockall = true\n\
         timer_slack_ns = 1\nspin_us = 0\n",
        fifo.unwrap_or(0)
    )
}

fn run_stack(
    stack: &Path,
    a: &Args,
    runs: &Path,
    label: &str,
    trigger: &'static str,
    fifo: Option<i32>,
    index: usize,
) -> StackRun {
    let dir = runs.join(label);
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(runs).expect("runs dir");
    let config = runs.join(format!("{label}.toml"));
    std::fs::write(&config, config_text(trigger, fifo)).expect("config");
    let run_id = format!("sb{}-{index}", std::process::id() % 100_000);
    eprintln!("  uav-stack run ({label}), {} s", a.seconds);
    let out = sb::stack_run(stack, &config, a.seconds, &dir, &run_id)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .output();
    let end = sb::run_end(&out);
    let (mut error, diverged) = (end.error(), end.diverged());
    let summary = match sb::read_summary(&dir) {
        Ok(s) => Some(s),
        Err(e) => {
            error.get_or_insert(e.to_string());
            None
        }
    };
    let latency = sb::run_latency(&dir, summary.as_ref());
    let rt: Vec<String> = summary
        .iter()
        .flat_map(|s| &s.processes)
        .flat_map(|p| p.rt.iter().cloned())
        .collect();
    let refused: Vec<String> = rt
        .iter()
        .filter(|l| l.contains("refused"))
        .cloned()
        .collect();
    let fifo_applied = fifo.map(|_| {
        let applied = rt
            .iter()
            .filter(|l| l.contains("SCHED_FIFO") && l.ends_with("applied"))
            .count();
        applied >= PROCESSES.len()
    });
    let wakeup_all = uav_report::latency::read_run_histograms(&dir)
        .ok()
        .map(|hs| {
            let w: Vec<&Histogram<u64>> = hs
                .iter()
                .filter(|(_, _, m, _)| m == "wakeup_lateness")
                .map(|(_, _, _, h)| h)
                .collect();
            uav_report::latency::merge(w)
        })
        .filter(|h| !h.is_empty());
    if let Some(e) = error.as_ref().or(diverged.as_ref()) {
        eprintln!("  {e}");
    }
    StackRun {
        trigger,
        dir,
        error,
        diverged,
        summary,
        latency,
        fifo_applied,
        refused,
        wakeup_all,
    }
}

impl StackRun {
    fn m(&self, proc_: &str, name: &str) -> Option<&MetricSummary> {
        metric(self.latency.as_ref(), proc_, name)
    }

    fn process(&self, name: &str) -> Option<&uav_report::run_files::ProcessSummary> {
        self.summary.as_ref()?.process(name)
    }

    /// Misses over releases of one loop: misses / (cycles + skipped releases).
    fn miss_ratio(&self, proc_: &str) -> Option<(u64, u64)> {
        let p = self.process(proc_)?;
        let releases = p.cycles + p.skipped_releases;
        let misses = ["response", "wakeup_lateness", "execution"]
            .iter()
            .find_map(|m| self.m(proc_, m).map(|m| m.misses))?;
        Some((misses, releases))
    }

    fn json(&self) -> Value {
        let mut procs = serde_json::Map::new();
        for p in PROCESSES {
            let s = self.process(p);
            procs.insert(
                p.into(),
                json!({
                    "cycles": s.map(|s| s.cycles),
                    "skipped_releases": s.map(|s| s.skipped_releases),
                    "rate_hz": s.map(|s| s.rate_hz),
                    "miss_ratio": self.miss_ratio(p).map(|(m, r)| m as f64 / r.max(1) as f64),
                    "misses": self.miss_ratio(p).map(|(m, _)| m),
                    "rt": s.map(|s| &s.rt),
                }),
            );
        }
        json!({
            "trigger": self.trigger,
            "run_dir": self.dir,
            "error": self.error,
            "diverged": self.diverged,
            "sched_fifo_applied": self.fifo_applied,
            "rt_refused": self.refused,
            "processes": procs,
            "latency": self.latency,
            "max_tilt_deg": self.summary.as_ref().map(|s| s.max_tilt_deg),
            "final_position_error_m": self.summary.as_ref().map(|s| s.final_position_error_m),
            "wall_s": self.summary.as_ref().map(|s| s.wall_s),
        })
    }
}

fn ratio_text(r: Option<(u64, u64)>) -> String {
    match r {
        None => "n/a".into(),
        Some((m, n)) => format!("{:.3}% ({m})", 100.0 * m as f64 / n.max(1) as f64),
    }
}

fn ct_cells(c: Option<&CtRun>) -> String {
    match c.and_then(|c| c.stats) {
        None => "n/a".into(),
        Some(s) => format!(
            "{} / {} / {} / {}",
            us(Some(s.p50_ns)),
            us(Some(s.p99_ns)),
            us(Some(s.p99_9_ns)),
            us(Some(s.max_ns))
        ),
    }
}

fn pct_cells(m: Option<&MetricSummary>, figures: &[Figure]) -> String {
    figures
        .iter()
        .map(|f| us(m.map(f)))
        .collect::<Vec<_>>()
        .join(" / ")
}

fn ct_json(c: &CtRun) -> Value {
    json!({
        "laptop": c.laptop,
        "cpu_dma_latency": if c.laptop { "not held (--laptop)" } else { "held at 0 by cyclictest" },
        "command": c.command,
        "error": c.error,
        "n": c.stats.map(|s| s.n),
        "p50_ns": c.stats.map(|s| s.p50_ns),
        "p99_ns": c.stats.map(|s| s.p99_ns),
        "p99_9_ns": c.stats.map(|s| s.p99_9_ns),
        "max_ns": c.stats.map(|s| s.max_ns),
        "over_1ms": c.stats.map(|s| s.over_1ms),
        "overflows": c.stats.map(|s| s.overflows),
    })
}

struct Block {
    load: Load,
    fifo: Option<i32>,
    load_what: String,
    ct: Vec<CtRun>,
    runs: Vec<StackRun>,
}

impl Block {
    fn policy(&self) -> &'static str {
        if self.fifo.is_some() { "fifo" } else { "other" }
    }
    fn label(&self) -> String {
        format!("{}-{}", self.load.name(), self.policy())
    }
    fn ct(&self, laptop: bool) -> Option<&CtRun> {
        self.ct.iter().find(|c| c.laptop == laptop)
    }
}

fn main() {
    let cli = Cli::parse();
    if let Some(core) = cli.hog {
        hog(core);
    }
    let a = Args::from(cli);
    let stack = match sb::find_stack() {
        Ok(s) => s,
        Err(e) => {
            eprintln!("stack: {e}");
            std::process::exit(1);
        }
    };
    let cyclictest = sb::which("cyclictest");
    let stress_ng = sb::which("stress-ng");
    let mut missing = Vec::new();
    if cyclictest.is_none() {
        missing.push(
            "cyclictest not found (Debian package rt-tests): no baseline measured".to_string(),
        );
    }
    if stress_ng.is_none() {
        missing.push("stress-ng not found: load from the built-in hog".to_string());
    }
    for m in &missing {
        eprintln!("stack: {m}");
    }
    let (fifo_ok, fifo_why) = sb::fifo_allowed(a.fifo);
    eprintln!(
        "stack: SCHED_FIFO {}: {fifo_why}",
        if fifo_ok { "allowed" } else { "not allowed" }
    );
    let policies: Vec<Option<i32>> = if fifo_ok {
        vec![None, Some(a.fifo)]
    } else {
        vec![None]
    };
    let out = a.out.join("stack");
    let runs_dir = out.join("runs");
    std::fs::create_dir_all(&runs_dir).expect("results dir");
    let machine = sb::machine();
    let load_before = sb::loadavg();
    let started = Instant::now();
    let mut blocks = Vec::new();
    let mut index = 0;
    for load in [Load::Idle, Load::One, Load::Both] {
        let loader = Loader::start(load, a.load_core, stress_ng.as_deref());
        for &fifo in &policies {
            let mut b = Block {
                load,
                fifo,
                load_what: loader.what.clone(),
                ct: Vec::new(),
                runs: Vec::new(),
            };
            eprintln!(
                "condition {} (load: {}, {})",
                b.label(),
                loader.what,
                fifo.map_or("SCHED_OTHER".to_string(), |p| format!("SCHED_FIFO {p}"))
            );
            if let Some(ct) = &cyclictest {
                for &laptop in &a.cyclictest {
                    b.ct.push(run_cyclictest(ct, a.seconds, fifo, laptop));
                }
            }
            for trigger in TRIGGERS {
                index += 1;
                let label = format!("{}-{trigger}", b.label());
                b.runs.push(run_stack(
                    &stack, &a, &runs_dir, &label, trigger, fifo, index,
                ));
            }
            blocks.push(b);
        }
        loader.stop();
    }
    let load_after = sb::loadavg();
    let total_s = started.elapsed().as_secs_f64();

    // -----------------------------------------------------------------------------------------
    // Report
    let load_gen = match &stress_ng {
        Some(p) => format!(
            "stress-ng ({}); one core loaded = core {}",
            sb::first_line(p, &["--version"]),
            a.load_core
        ),
        None => format!(
            "built-in hog (busy loop pinned with sched_setaffinity); one core loaded = core {}",
            a.load_core
        ),
    };
    let ct_version = cyclictest
        .as_deref()
        .map(|p| sb::first_line(p, &["--help"]))
        .unwrap_or_else(|| "not installed".into());
    let fifo_runs: Vec<&StackRun> = blocks
        .iter()
        .filter(|b| b.fifo.is_some())
        .flat_map(|b| &b.runs)
        .collect();
    let fifo_text = if !fifo_ok {
        format!("not allowed ({fifo_why}): SCHED_FIFO conditions skipped")
    } else {
        let applied = fifo_runs
            .iter()
            .filter(|r| r.fifo_applied == Some(true))
            .count();
        format!(
            "allowed ({fifo_why}); priority {}: applied in every process in {applied} of {} \
             FIFO runs",
            a.fifo,
            fifo_runs.len()
        )
    };
    let refused: Vec<String> = blocks
        .iter()
        .flat_map(|b| &b.runs)
        .flat_map(|r| r.refused.iter().cloned())
        .collect();
    let have_latency = blocks
        .iter()
        .flat_map(|b| &b.runs)
        .any(|r| r.latency.is_some());

    let mut md = String::new();
    md.push_str("# Stack: the real stack under load, beside cyclictest\n\n");
    md.push_str(&format!(
        "`uav-stack run --mode realtime` for {} s per condition: plant (4 kHz) and position loop \
         (50 Hz) pinned to core 0, attitude loop (1 kHz) to core 1, `mlockall`, timer slack 1 ns, \
         no spinning (`spin_us = 0`); both loops on the timer or on the event trigger. Under \
         each load and policy `cyclictest` ran just before the two stack runs ({}s, two threads \
         pinned to cores 0 and 1, 1 kHz, `-m -h 10000`); its columns repeat for both triggers. \
         Total {:.0} s.\n\n",
        a.seconds,
        a.seconds.ceil(),
        total_s
    ));
    md.push_str("## Machine\n\n");
    md.push_str(&sb::machine_markdown(&machine));
    md.push_str(&format!(
        "* load average before: {load_before}; after: {load_after} (other work may share the \
         machine)\n* load: {load_gen}\n* SCHED_FIFO: {fifo_text}\n* cyclictest: {ct_version}\n",
    ));
    if !refused.is_empty() {
        md.push_str(&format!(
            "* real-time steps refused: {}\n",
            refused.join("; ")
        ));
    }
    for m in &missing {
        md.push_str(&format!("* **missing**: {m}\n"));
    }
    if !have_latency {
        md.push_str(
            "* the runs left no `latency` block in `summary.json` (nor `<process>.latency.json`): \
             our columns read n/a\n",
        );
    }
    md.push('\n');

    md.push_str(
        "## Wake-up lateness, deadline misses, end to end\n\n\
         µs, `p50 / p99 / p99.9 / max`. cyclictest: both threads merged; `dma0` as cyclictest \
         runs by default (it holds `/dev/cpu_dma_latency` at 0, idle vCPUs poll), `laptop` with \
         `--laptop` (idle vCPUs halt, as under the stack). Ours: wake-up lateness of the three \
         loops merged (`latency.all`). Misses: misses over releases (cycles + skipped \
         releases; skipped releases count as misses), count in brackets. End to end at the \
         plant: IMU sample → torque applied, camera sample → torque applied (`p50 / p99 / \
         max`).\n\n\
         | condition | cyclictest dma0 | cyclictest laptop | ours wake-up (all) | misses plant | \
         misses position | misses attitude | IMU → torque | camera → torque |\n\
         |---|---|---|---|---:|---:|---:|---|---|\n",
    );
    for b in &blocks {
        for r in &b.runs {
            md.push_str(&format!(
                "| {} {} {} | {} | {} | {} | {} | {} | {} | {} | {} |\n",
                b.load.name(),
                b.policy(),
                r.trigger,
                ct_cells(b.ct(false)),
                ct_cells(b.ct(true)),
                pct_cells(r.m("all", "wakeup_lateness"), &[P50, P99, P99_9, MAX]),
                ratio_text(r.miss_ratio("plant")),
                ratio_text(r.miss_ratio("position")),
                ratio_text(r.miss_ratio("attitude")),
                pct_cells(r.m("plant", "end_to_end_imu"), &[P50, P99, MAX]),
                pct_cells(r.m("plant", "end_to_end_camera"), &[P50, P99, MAX]),
            ));
        }
    }
    md.push('\n');

    md.push_str(
        "## Per loop\n\n\
         µs. Wake-up lateness `p50 / p99 / p99.9 / max`, execution and response `p50 / p99 / \
         max`; misses (longest run of consecutive misses); FIFO: the process's `SCHED_FIFO` line.\n\n\
         | condition | loop | cycles | skipped | wake-up | execution | response | misses | \
         FIFO |\n|---|---|---:|---:|---|---|---|---:|---|\n",
    );
    for b in &blocks {
        for r in &b.runs {
            if let Some(e) = &r.error {
                md.push_str(&format!(
                    "| {} {} {} | **failed** | | | {e} | | | | |\n",
                    b.load.name(),
                    b.policy(),
                    r.trigger
                ));
            }
            if let Some(d) = &r.diverged {
                md.push_str(&format!(
                    "| {} {} {} | **diverged** | | | {d} | | | | |\n",
                    b.load.name(),
                    b.policy(),
                    r.trigger
                ));
            }
            for p in PROCESSES {
                let s = r.process(p);
                let fifo = s
                    .and_then(|s| s.rt.iter().find(|l| l.contains("SCHED_FIFO")))
                    .map_or("-".into(), |l| {
                        if l.ends_with("applied") {
                            "applied".to_string()
                        } else {
                            "refused".to_string()
                        }
                    });
                let w = r.m(p, "wakeup_lateness");
                md.push_str(&format!(
                    "| {} {} {} | {p} | {} | {} | {} | {} | {} | {} ({}) | {fifo} |\n",
                    b.load.name(),
                    b.policy(),
                    r.trigger,
                    s.map_or("n/a".into(), |s| s.cycles.to_string()),
                    s.map_or("n/a".into(), |s| s.skipped_releases.to_string()),
                    pct_cells(w, &[P50, P99, P99_9, MAX]),
                    pct_cells(r.m(p, "execution"), &[P50, P99, MAX]),
                    pct_cells(r.m(p, "response"), &[P50, P99, MAX]),
                    w.map_or("n/a".into(), |w| w.misses.to_string()),
                    w.map_or("n/a".into(), |w| w.longest_miss_run.to_string()),
                ));
            }
        }
    }
    md.push('\n');
    md.push_str(
        "## cyclictest\n\n| condition | variant | n | p50 | p99 | p99.9 | max | ≥ 1 ms late | \
         over range |\n|---|---|---:|---:|---:|---:|---:|---:|---:|\n",
    );
    for b in &blocks {
        for c in &b.ct {
            let s = c.stats;
            md.push_str(&format!(
                "| {} | {} | {} | {} | {} | {} | {} | {} | {} |\n",
                b.label(),
                if c.laptop { "laptop" } else { "dma0" },
                s.map_or("n/a".into(), |s| s.n.to_string()),
                us(s.map(|s| s.p50_ns)),
                us(s.map(|s| s.p99_ns)),
                us(s.map(|s| s.p99_9_ns)),
                us(s.map(|s| s.max_ns)),
                s.map_or("n/a".into(), |s| format!(
                    "{:.3}%",
                    100.0 * s.over_1ms as f64 / s.n.max(1) as f64
                )),
                s.map_or("n/a".into(), |s| s.overflows.to_string()),
            ));
        }
    }
    md.push('\n');

    // plots: wake-up lateness of ours (all loops merged) beside cyclictest, per load and policy
    let mut plots = Vec::new();
    for b in &blocks {
        let mut curves: Vec<(String, &Histogram<u64>)> = Vec::new();
        for c in &b.ct {
            if let Some(h) = &c.hist {
                let v = if c.laptop { "laptop" } else { "dma0" };
                curves.push((format!("cyclictest {v}"), h));
            }
        }
        for r in &b.runs {
            if let Some(h) = &r.wakeup_all {
                curves.push((format!("ours {}", r.trigger), h));
            }
        }
        if curves.is_empty() {
            continue;
        }
        let stem = format!("wakeup.{}", b.label());
        let title = format!("wake-up lateness, {}", b.label());
        let mut ok = true;
        for ext in ["png", "svg"] {
            if let Err(e) = uav_report::plots::percentile_plot(
                &out.join(format!("{stem}.{ext}")),
                &title,
                &curves,
            ) {
                eprintln!("stack: plot {stem}.{ext}: {e}");
                ok = false;
            }
        }
        if ok {
            md.push_str(&format!("![{}]({stem}.png)\n", b.label()));
            plots.push(format!("{stem}.png"));
        }
    }

    let report = json!({
        "seconds": a.seconds,
        "total_s": total_s,
        "machine": machine,
        "loadavg_before": load_before,
        "loadavg_after": load_after,
        "load_generator": load_gen,
        "load_core": a.load_core,
        "sched_fifo": fifo_text,
        "sched_fifo_allowed": fifo_ok,
        "fifo_priority": a.fifo,
        "cyclictest": ct_version,
        "missing": missing,
        "plots": plots,
        "conditions": blocks.iter().map(|b| json!({
            "load": b.load.name(),
            "load_generator": b.load_what,
            "policy": b.policy(),
            "cyclictest": b.ct.iter().map(ct_json).collect::<Vec<_>>(),
            "runs": b.runs.iter().map(StackRun::json).collect::<Vec<_>>(),
        })).collect::<Vec<_>>(),
    });
    uav_bench::write_report(&out, &md, &report);
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::CommandFactory;

    #[test]
    fn the_command_line_is_well_formed() {
        Cli::command().debug_assert();
    }

    #[test]
    fn defaults_are_the_documented_ones() {
        let c = Cli::try_parse_from(["stack"]).unwrap();
        assert!(c.hog.is_none());
        let a = Args::from(c);
        assert_eq!((a.seconds, a.fifo, a.load_core), (10.0, 50, 0));
        assert_eq!(a.out, PathBuf::from("results"));
        assert_eq!(a.cyclictest, vec![false, true]);
    }

    #[test]
    fn the_built_in_load_is_started_as_hog_core() {
        let c = Cli::try_parse_from(["stack", "--hog", "1"]).unwrap();
        assert_eq!(c.hog, Some(1));
    }
}
