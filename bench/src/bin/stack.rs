//! The real stack under load, beside `cyclictest` in the same conditions.
//!
//! ```text
//! cargo run --release -p uav-bench --bin stack -- [--seconds 10] [--out results] [--fifo 50]
//!     [--load-core 0] [--cyclictest both|default|laptop|off]
//!     [--priority-order both|rate-monotonic|equal] [--pairs 3]
//!     [--loads idle,one-core,both-cores] [--triggers timer,event] [--only all|priority]
//! ```
//!
//! Conditions: {idle, one core loaded, both cores loaded} x {SCHED_OTHER, SCHED_FIFO where
//! allowed} x {timer, event trigger}. Under each load and policy it first runs `cyclictest` (two
//! threads pinned to cores 0 and 1, 1 kHz, `-h 10000`), then `uav-stack run --mode realtime` for
//! `--seconds` with the timer trigger and again with the event trigger. cyclictest normally holds
//! `/dev/cpu_dma_latency` at 0 (idle vCPUs poll); the stack does not, so with `--cyclictest both`
//! it also runs `cyclictest --laptop` (idle vCPUs halt, as they do under the stack).
//!
//! Under SCHED_FIFO the stack runs with each `[realtime] priority_order` of `--priority-order`
//! (rate-monotonic: plant `--fifo`, attitude one less, position one less again; equal: all three
//! at `--fifo`), `--pairs` times per trigger, the two orders alternating (rate-monotonic, equal,
//! rate-monotonic, equal, ...) so that drifting host noise falls on both alike; the report
//! compares them per loop: misses over releases due and response p50 / p99.9 / max, medians over
//! the pairs and their ratio rate-monotonic / equal. Under SCHED_OTHER the order means nothing
//! and is not run. `--only priority --loads idle,one-core --triggers timer` runs that comparison
//! alone (no SCHED_OTHER, no cyclictest).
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
use uav_bench::args::fifo_priority;
use uav_bench::stackbench::{
    self as sb, Cyclic, CyclicStats, Figure, MAX, P50, P99, P99_9, metric, us,
};
use uav_config::PriorityOrder;
use uav_report::run_files::{LatencyBlock, MetricSummary, Summary};

const PROCESSES: [&str; 3] = ["plant", "position", "attitude"];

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
/// Under SCHED_FIFO each `[realtime] priority_order` of `--priority-order` runs `--pairs` times
/// per trigger, rate-monotonic and equal alternating, and the report compares the two per loop
/// (misses over releases due, response p50 / p99.9 / max; medians over the pairs and their ratio
/// rate-monotonic / equal). Under SCHED_OTHER the order means nothing and is not run. `--only
/// priority` runs the SCHED_FIFO conditions alone, without cyclictest.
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
    /// Results directory: the report goes to DIR/stack (report.md, report.json, the plots), each
    /// run's directory to DIR/stack/runs.
    #[arg(long, value_name = "DIR", default_value = "results")]
    out: PathBuf,
    /// SCHED_FIFO priority of the FIFO conditions, for the stack's loops and cyclictest
    /// (1..=99); those conditions run only if root or `ulimit -r` allows it.
    #[arg(long, value_name = "PRIO", default_value_t = 50, value_parser = fifo_priority)]
    fifo: i32,
    /// The core the one-core load runs on (the both-cores load takes cores 0 and 1).
    #[arg(long, value_name = "N", default_value_t = 0)]
    load_core: usize,
    /// Which cyclictest baselines to run under each load and policy.
    #[arg(long, value_enum, default_value_t = CyclictestRuns::Both)]
    cyclictest: CyclictestRuns,
    /// The `[realtime] priority_order` of the SCHED_FIFO conditions: `both` alternates
    /// rate-monotonic and equal and compares them (under SCHED_OTHER it means nothing).
    #[arg(long, value_enum, default_value_t = OrderRuns::Both)]
    priority_order: OrderRuns,
    /// Runs of each priority order per trigger in each SCHED_FIFO condition (with `both`: pairs,
    /// rate-monotonic then equal), 1..=50.
    #[arg(long, value_name = "N", default_value_t = 3,
          value_parser = clap::value_parser!(u32).range(1..=50))]
    pairs: u32,
    /// The loads to run under, comma-separated.
    #[arg(long, value_enum, value_delimiter = ',', value_name = "LOAD",
          default_values_t = [Load::Idle, Load::One, Load::Both])]
    loads: Vec<Load>,
    /// The triggers of the position and attitude loops to run, comma-separated.
    #[arg(long, value_enum, value_delimiter = ',', value_name = "TRIGGER",
          default_values_t = [TriggerRun::Timer, TriggerRun::Event])]
    triggers: Vec<TriggerRun>,
    /// `priority`: only the SCHED_FIFO conditions and no cyclictest (the priority-order
    /// comparison alone); `all`: every condition.
    #[arg(long, value_enum, default_value_t = Only::All)]
    only: Only,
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

/// The priority orders of the SCHED_FIFO conditions.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum OrderRuns {
    /// Rate-monotonic and equal, alternating, compared.
    Both,
    /// `priority_order = "rate-monotonic"` only (the stack's default).
    RateMonotonic,
    /// `priority_order = "equal"` only.
    Equal,
}

/// A trigger of the position and attitude loops.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum TriggerRun {
    /// Released on their own timer grid.
    Timer,
    /// Released by their input's event.
    Event,
}

impl TriggerRun {
    fn name(self) -> &'static str {
        match self {
            TriggerRun::Timer => "timer",
            TriggerRun::Event => "event",
        }
    }
}

/// Which conditions to run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum Only {
    /// Every condition, with cyclictest.
    All,
    /// The SCHED_FIFO conditions alone, without cyclictest: the priority-order comparison.
    Priority,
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
    /// The priority orders of the SCHED_FIFO conditions, in the order they alternate.
    orders: Vec<PriorityOrder>,
    /// Runs of each order per trigger in each SCHED_FIFO condition.
    pairs: usize,
    /// Loads in the order they run (idle, one core, both cores), each once.
    loads: Vec<Load>,
    triggers: Vec<&'static str>,
    /// Only the SCHED_FIFO conditions (the priority-order comparison).
    only_priority: bool,
}

impl From<Cli> for Args {
    fn from(c: Cli) -> Args {
        Args {
            seconds: c.seconds,
            out: c.out,
            fifo: c.fifo,
            load_core: c.load_core,
            cyclictest: match (c.only, c.cyclictest) {
                (Only::Priority, _) | (_, CyclictestRuns::Off) => vec![],
                (_, CyclictestRuns::Both) => vec![false, true],
                (_, CyclictestRuns::Default) => vec![false],
                (_, CyclictestRuns::Laptop) => vec![true],
            },
            orders: match c.priority_order {
                OrderRuns::Both => vec![PriorityOrder::RateMonotonic, PriorityOrder::Equal],
                OrderRuns::RateMonotonic => vec![PriorityOrder::RateMonotonic],
                OrderRuns::Equal => vec![PriorityOrder::Equal],
            },
            pairs: c.pairs as usize,
            loads: [Load::Idle, Load::One, Load::Both]
                .into_iter()
                .filter(|l| c.loads.contains(l))
                .collect(),
            triggers: [TriggerRun::Timer, TriggerRun::Event]
                .into_iter()
                .filter(|t| c.triggers.contains(t))
                .map(TriggerRun::name)
                .collect(),
            only_priority: c.only == Only::Priority,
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

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum Load {
    /// Nothing else started.
    Idle,
    /// A busy loop on `--load-core`.
    #[value(name = "one-core")]
    One,
    /// A busy loop on each of cores 0 and 1.
    #[value(name = "both-cores")]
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

/// One `uav-stack run` of a condition.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Plan {
    trigger: &'static str,
    /// `None` under SCHED_OTHER, where the order means nothing.
    order: Option<PriorityOrder>,
    /// Which run of its order and trigger this is (0 first): the pair, with two orders.
    pair: usize,
}

/// The stack runs of one load and policy, in the order they run. Under SCHED_FIFO: per pair, per
/// trigger, each order in turn (A/B/A/B...), so that the two runs of a pair are neighbours in
/// time; under SCHED_OTHER one run per trigger and no order.
fn plan(
    fifo: bool,
    triggers: &[&'static str],
    orders: &[PriorityOrder],
    pairs: usize,
) -> Vec<Plan> {
    if !fifo {
        return triggers
            .iter()
            .map(|&trigger| Plan {
                trigger,
                order: None,
                pair: 0,
            })
            .collect();
    }
    let mut v = Vec::new();
    for pair in 0..pairs {
        for &trigger in triggers {
            for &o in orders {
                v.push(Plan {
                    trigger,
                    order: Some(o),
                    pair,
                });
            }
        }
    }
    v
}

/// `[realtime] priority_order`'s value for `o`.
fn order_key(o: PriorityOrder) -> &'static str {
    match o {
        PriorityOrder::RateMonotonic => "rate-monotonic",
        PriorityOrder::Equal => "equal",
    }
}

#[derive(Debug)]
struct StackRun {
    trigger: &'static str,
    order: Option<PriorityOrder>,
    pair: usize,
    /// The condition in words, as the tables show it (`idle fifo rate-monotonic timer #2`).
    name: String,
    /// `/proc/loadavg` just before the run.
    loadavg: String,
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

fn config_text(trigger: &str, fifo: Option<i32>, order: Option<PriorityOrder>) -> String {
    format!(
        "# written by the stack benchmark\n\
         [position]\ntrigger = \"{trigger}\"\n\n\
         [attitude]\ntrigger = \"{trigger}\"\n\n\
         [realtime]\nfifo_priority = {}\npriority_order = \"{}\"\npin_cores = true\n\
         mlockall = true\ntimer_slack_ns = 1\nspin_us = 0\n",
        fifo.unwrap_or(0),
        order_key(order.unwrap_or(PriorityOrder::RateMonotonic))
    )
}

fn run_stack(
    stack: &Path,
    a: &Args,
    runs: &Path,
    block: &Block,
    plan: Plan,
    index: usize,
) -> StackRun {
    let Plan {
        trigger,
        order,
        pair,
    } = plan;
    let fifo = block.fifo;
    let order_label = order.map_or(String::new(), |o| format!("-{}", order_key(o)));
    let label = format!("{}{order_label}-{trigger}-{}", block.label(), pair + 1);
    let name = format!(
        "{} {}{} {trigger}{}",
        block.load.name(),
        block.policy(),
        order.map_or(String::new(), |o| format!(" {}", order_key(o))),
        if fifo.is_some() && a.pairs > 1 {
            format!(" #{}", pair + 1)
        } else {
            String::new()
        }
    );
    let dir = runs.join(&label);
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(runs).expect("runs dir");
    let config = runs.join(format!("{label}.toml"));
    std::fs::write(&config, config_text(trigger, fifo, order)).expect("config");
    let run_id = format!("sb{}-{index}", std::process::id() % 100_000);
    let loadavg = sb::loadavg();
    eprintln!(
        "  uav-stack run ({label}), {} s, load average {loadavg}",
        a.seconds
    );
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
        order,
        pair,
        name,
        loadavg,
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

    /// The releases due of one loop: its release grid's `due`, or cycles + skipped releases for
    /// a loop with no grid (event trigger).
    fn releases_due(&self, proc_: &str) -> Option<u64> {
        let p = self.process(proc_)?;
        Some(p.releases.map_or(p.cycles + p.skipped_releases, |r| r.due))
    }

    /// Misses over releases of one loop: misses / releases due.
    fn miss_ratio(&self, proc_: &str) -> Option<(u64, u64)> {
        let releases = self.releases_due(proc_)?;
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
                    "releases_due": self.releases_due(p),
                    "fifo_priority": s.and_then(|s| sb::fifo_priority_applied(&s.rt)),
                    "rate_hz": s.map(|s| s.rate_hz),
                    "miss_ratio": self.miss_ratio(p).map(|(m, r)| m as f64 / r.max(1) as f64),
                    "misses": self.miss_ratio(p).map(|(m, _)| m),
                    "rt": s.map(|s| &s.rt),
                }),
            );
        }
        json!({
            "trigger": self.trigger,
            "priority_order": self.order.map(order_key),
            "pair": self.pair + 1,
            "loadavg_before": self.loadavg,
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

// ---------------------------------------------------------------------------------------------
// The priority orders compared

/// One SCHED_FIFO condition and trigger: its rate-monotonic and equal runs, paired.
struct Comparison<'a> {
    block: &'a Block,
    trigger: &'static str,
    /// `(rate-monotonic, equal)` of each pair whose two runs both ended and left a summary.
    pairs: Vec<(&'a StackRun, &'a StackRun)>,
    planned: usize,
}

impl Comparison<'_> {
    fn name(&self) -> String {
        format!(
            "{} {} ({} of {} pairs)",
            self.block.load.name(),
            self.trigger,
            self.pairs.len(),
            self.planned
        )
    }

    /// The medians over the pairs of `f`, rate-monotonic and equal.
    fn medians(&self, f: &dyn Fn(&StackRun) -> Option<f64>) -> (Option<f64>, Option<f64>) {
        let rm: Vec<f64> = self.pairs.iter().filter_map(|p| f(p.0)).collect();
        let eq: Vec<f64> = self.pairs.iter().filter_map(|p| f(p.1)).collect();
        (sb::median(&rm), sb::median(&eq))
    }
}

fn comparisons<'a>(blocks: &'a [Block], a: &Args) -> Vec<Comparison<'a>> {
    let mut v = Vec::new();
    for b in blocks.iter().filter(|b| b.fifo.is_some()) {
        for &trigger in &a.triggers {
            let find = |order, pair| {
                b.runs.iter().find(|r| {
                    r.trigger == trigger
                        && r.order == Some(order)
                        && r.pair == pair
                        && r.error.is_none()
                        && r.summary.is_some()
                })
            };
            let pairs = (0..a.pairs)
                .filter_map(|i| {
                    Some((
                        find(PriorityOrder::RateMonotonic, i)?,
                        find(PriorityOrder::Equal, i)?,
                    ))
                })
                .collect();
            v.push(Comparison {
                block: b,
                trigger,
                pairs,
                planned: a.pairs,
            });
        }
    }
    v
}

fn run_misses(p: &'static str) -> impl Fn(&StackRun) -> Option<f64> {
    move |r| r.miss_ratio(p).map(|(m, _)| m as f64)
}

fn run_response(p: &'static str, f: Figure) -> impl Fn(&StackRun) -> Option<f64> {
    move |r| r.m(p, "response").map(|m| f(m) as f64)
}

/// A median count with its share of `due`: `12 (0.030%)`.
fn count_cell(v: Option<f64>, due: Option<f64>) -> String {
    match (v, due) {
        (None, _) => "n/a".into(),
        (Some(v), Some(d)) if d > 0.0 => format!("{v} ({:.3}%)", 100.0 * v / d),
        (Some(v), _) => format!("{v}"),
    }
}

fn us_f(v: Option<f64>) -> String {
    us(v.map(|v| v.round() as u64))
}

fn ratio_value(a: Option<f64>, b: Option<f64>) -> Option<f64> {
    match (a, b) {
        (Some(a), Some(b)) if b != 0.0 => Some(a / b),
        _ => None,
    }
}

/// The report's priority-order section and its JSON.
fn priority_section(blocks: &[Block], a: &Args, fifo_ok: bool, fifo_why: &str) -> (String, Value) {
    let mut md = String::from("## Priority order: rate-monotonic against equal (SCHED_FIFO)\n\n");
    if !fifo_ok {
        md.push_str(&format!(
            "Not run: SCHED_FIFO is not allowed ({fifo_why}). Under SCHED_OTHER the processes \
             have no real-time priority, so the order means nothing there.\n\n"
        ));
        return (md, Value::Null);
    }
    if a.orders.len() < 2 {
        md.push_str(&format!(
            "Only `priority_order = \"{}\"` was run (`--priority-order`): nothing to compare; its \
             runs are in the tables above.\n\n",
            order_key(a.orders[0])
        ));
        return (md, Value::Null);
    }
    md.push_str(&format!(
        "SCHED_FIFO, `fifo_priority = {p}`. `rate-monotonic` (the default): plant {p}, attitude \
         loop {}, position loop {}; `equal`: all three {p}, so on core 0 the plant and the \
         position loop run in turn (FIFO among equals) instead of the plant preempting. The \
         priority column is what each process's `SCHED_FIFO` line says it applied (first pair). \
         The runs alternate rate-monotonic, equal, rate-monotonic, equal, ... ({} pairs per \
         trigger, each run {} s), so that drifting host noise falls on both alike; the load \
         average before each run is in the last table. Figures are medians over the complete \
         pairs (both runs ended and left a summary); ratio = rate-monotonic / equal of the \
         medians. Misses: response misses (`latency.<process>.response.misses`, skipped \
         releases included) of the median run, with their share of the releases due (the \
         release grid's `due`, cycles + skipped without a grid); `rm < = > eq`: in how many \
         pairs rate-monotonic missed fewer, as many, more. Under SCHED_OTHER the processes \
         have no real-time priority: the order means nothing there and was not run.\n\n",
        (a.fifo - 1).max(1),
        (a.fifo - 2).max(1),
        a.pairs,
        a.seconds,
        p = a.fifo,
    ));
    let cmps = comparisons(blocks, a);
    let prio = |r: &StackRun, p: &str| r.process(p).and_then(|s| sb::fifo_priority_applied(&s.rt));
    let prio_text = |v: Option<u32>| v.map_or("-".to_string(), |v| v.to_string());

    md.push_str(
        "### Deadline misses\n\n\
         | condition | loop | priority rm / eq | releases due | misses rm | misses eq | rm / eq \
         | pairs rm < = > eq |\n|---|---|---|---:|---:|---:|---:|---|\n",
    );
    let mut json_cmps = Vec::new();
    for c in &cmps {
        let mut procs = serde_json::Map::new();
        for p in PROCESSES {
            let due = c.medians(&|r| r.releases_due(p).map(|d| d as f64));
            let due_all = sb::median(&[due.0, due.1].into_iter().flatten().collect::<Vec<_>>());
            let (m_rm, m_eq) = c.medians(&run_misses(p));
            let tally = sb::pair_tally(
                &c.pairs
                    .iter()
                    .filter_map(|(x, y)| Some((run_misses(p)(x)?, run_misses(p)(y)?)))
                    .collect::<Vec<_>>(),
            );
            let (prio_rm, prio_eq) = c
                .pairs
                .first()
                .map_or((None, None), |(x, y)| (prio(x, p), prio(y, p)));
            md.push_str(&format!(
                "| {} | {p} | {} / {} | {} | {} | {} | {} | {} / {} / {} |\n",
                c.name(),
                prio_text(prio_rm),
                prio_text(prio_eq),
                due_all.map_or("n/a".into(), |d| format!("{d}")),
                count_cell(m_rm, due.0),
                count_cell(m_eq, due.1),
                sb::ratio_cell(m_rm, m_eq),
                tally.below,
                tally.equal,
                tally.above,
            ));
            let mut resp = serde_json::Map::new();
            for (key, f) in [("p50_ns", P50), ("p99_9_ns", P99_9), ("max_ns", MAX)] {
                let (x, y) = c.medians(&run_response(p, f));
                resp.insert(
                    key.into(),
                    json!({"rate_monotonic": x, "equal": y, "ratio": ratio_value(x, y)}),
                );
            }
            procs.insert(
                p.into(),
                json!({
                    "fifo_priority": {"rate_monotonic": prio_rm, "equal": prio_eq},
                    "releases_due_median": due_all,
                    "misses_median": {"rate_monotonic": m_rm, "equal": m_eq,
                                      "ratio": ratio_value(m_rm, m_eq)},
                    "pairs_misses": {"rate_monotonic_fewer": tally.below, "same": tally.equal,
                                     "rate_monotonic_more": tally.above},
                    "response": resp,
                }),
            );
        }
        json_cmps.push(json!({
            "load": c.block.load.name(),
            "load_generator": c.block.load_what,
            "trigger": c.trigger,
            "pairs_planned": c.planned,
            "pairs_complete": c.pairs.len(),
            "processes": procs,
            "pairs": c.pairs.iter().map(|(x, y)| json!({
                "pair": x.pair + 1,
                "rate_monotonic": {"run_dir": x.dir, "loadavg_before": x.loadavg},
                "equal": {"run_dir": y.dir, "loadavg_before": y.loadavg},
            })).collect::<Vec<_>>(),
        }));
    }
    md.push('\n');

    md.push_str(
        "### Response time\n\n\
         µs, medians over the pairs, `rm / eq` and their ratio.\n\n\
         | condition | loop | p50 rm / eq | ratio | p99.9 rm / eq | ratio | max rm / eq | ratio \
         |\n|---|---|---|---:|---|---:|---|---:|\n",
    );
    for c in &cmps {
        for p in PROCESSES {
            let mut cells = Vec::new();
            for f in [P50, P99_9, MAX] {
                let (x, y) = c.medians(&run_response(p, f));
                cells.push(format!(
                    "{} / {} | {}",
                    us_f(x),
                    us_f(y),
                    sb::ratio_cell(x, y)
                ));
            }
            md.push_str(&format!("| {} | {p} | {} |\n", c.name(), cells.join(" | ")));
        }
    }
    md.push('\n');

    md.push_str(
        "### Each pair\n\n\
         `rm / eq`. Misses over releases due are counts; response max in µs.\n\n\
         | condition | pair | load average before | misses plant | misses position | misses \
         attitude | max plant | max position | max attitude |\n\
         |---|---:|---|---:|---:|---:|---:|---:|---:|\n",
    );
    for c in &cmps {
        for (x, y) in &c.pairs {
            let m = |r: &StackRun, p: &'static str| {
                r.miss_ratio(p)
                    .map_or("n/a".into(), |(m, d)| format!("{m}/{d}"))
            };
            let mx = |r: &StackRun, p: &'static str| us(r.m(p, "response").map(MAX));
            md.push_str(&format!(
                "| {} {} | {} | {} / {} | {} / {} | {} / {} | {} / {} | {} / {} | {} / {} | {} / \
                 {} |\n",
                c.block.load.name(),
                c.trigger,
                x.pair + 1,
                x.loadavg,
                y.loadavg,
                m(x, "plant"),
                m(y, "plant"),
                m(x, "position"),
                m(y, "position"),
                m(x, "attitude"),
                m(y, "attitude"),
                mx(x, "plant"),
                mx(y, "plant"),
                mx(x, "position"),
                mx(y, "position"),
                mx(x, "attitude"),
                mx(y, "attitude"),
            ));
        }
    }
    md.push('\n');
    (md, Value::Array(json_cmps))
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
    if a.only_priority && !fifo_ok {
        eprintln!(
            "stack: --only priority needs SCHED_FIFO, which is not allowed ({fifo_why}): nothing \
             to run"
        );
        std::process::exit(1);
    }
    let policies: Vec<Option<i32>> = match (fifo_ok, a.only_priority) {
        (false, _) => vec![None],
        (true, false) => vec![None, Some(a.fifo)],
        (true, true) => vec![Some(a.fifo)],
    };
    let out = a.out.join("stack");
    let runs_dir = out.join("runs");
    std::fs::create_dir_all(&runs_dir).expect("results dir");
    let machine = sb::machine();
    let load_before = sb::loadavg();
    let started = Instant::now();
    let mut blocks = Vec::new();
    let mut index = 0;
    for &load in &a.loads {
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
            for p in plan(fifo.is_some(), &a.triggers, &a.orders, a.pairs) {
                index += 1;
                let r = run_stack(&stack, &a, &runs_dir, &b, p, index);
                b.runs.push(r);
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
         no spinning (`spin_us = 0`); both loops on the {} trigger. Under SCHED_FIFO each \
         priority order ({}) ran {} time(s) per trigger, the orders alternating; under \
         SCHED_OTHER the order means nothing and one run per trigger was made. {} Total {:.0} \
         s.\n\n",
        a.seconds,
        a.triggers.join(" or the "),
        a.orders
            .iter()
            .map(|&o| format!("`{}`", order_key(o)))
            .collect::<Vec<_>>()
            .join(", "),
        a.pairs,
        if a.cyclictest.is_empty() {
            "No cyclictest baseline was run.".to_string()
        } else {
            format!(
                "Under each load and policy `cyclictest` ran just before the stack runs ({}s, two \
                 threads pinned to cores 0 and 1, 1 kHz, `-m -h 10000`); its columns repeat for \
                 each run.",
                a.seconds.ceil()
            )
        },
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
         loops merged (`latency.all`). Misses: misses over releases due (the release grid's \
         `due`, cycles + skipped releases without a grid; skipped releases count as misses), \
         count in brackets. End to end at the \
         plant: IMU sample → torque applied, camera sample → torque applied (`p50 / p99 / \
         max`).\n\n\
         | condition | cyclictest dma0 | cyclictest laptop | ours wake-up (all) | misses plant | \
         misses position | misses attitude | IMU → torque | camera → torque |\n\
         |---|---|---|---|---:|---:|---:|---|---|\n",
    );
    for b in &blocks {
        for r in &b.runs {
            md.push_str(&format!(
                "| {} | {} | {} | {} | {} | {} | {} | {} | {} |\n",
                r.name,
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

    let (priority_md, priority_json) = priority_section(&blocks, &a, fifo_ok, &fifo_why);
    md.push_str(&priority_md);

    md.push_str(
        "## Per loop\n\n\
         µs. Wake-up lateness `p50 / p99 / p99.9 / max`, execution and response `p50 / p99 / \
         max`; misses (longest run of consecutive misses); FIFO: the priority its `SCHED_FIFO` line says it applied.\n\n\
         | condition | loop | cycles | skipped | wake-up | execution | response | misses | \
         FIFO |\n|---|---|---:|---:|---|---|---|---:|---|\n",
    );
    for b in &blocks {
        for r in &b.runs {
            if let Some(e) = &r.error {
                md.push_str(&format!("| {} | **failed** | | | {e} | | | | |\n", r.name));
            }
            if let Some(d) = &r.diverged {
                md.push_str(&format!(
                    "| {} | **diverged** | | | {d} | | | | |\n",
                    r.name
                ));
            }
            for p in PROCESSES {
                let s = r.process(p);
                let fifo = s
                    .and_then(|s| s.rt.iter().find(|l| l.contains("SCHED_FIFO")))
                    .map_or("-".into(), |l| {
                        match s.and_then(|s| sb::fifo_priority_applied(&s.rt)) {
                            Some(prio) => format!("{prio} applied"),
                            None if l.ends_with("applied") => "applied".to_string(),
                            None => "refused".to_string(),
                        }
                    });
                let w = r.m(p, "wakeup_lateness");
                md.push_str(&format!(
                    "| {} | {p} | {} | {} | {} | {} | {} | {} ({}) | {fifo} |\n",
                    r.name,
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
        // the first run of each order and trigger: the curves of the others would hide them
        for r in b.runs.iter().filter(|r| r.pair == 0) {
            if let Some(h) = &r.wakeup_all {
                let order = r
                    .order
                    .map_or(String::new(), |o| format!(" {}", order_key(o)));
                curves.push((format!("ours {}{order}", r.trigger), h));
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
        "priority_orders": a.orders.iter().map(|&o| order_key(o)).collect::<Vec<_>>(),
        "pairs": a.pairs,
        "priority_comparison": priority_json,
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
        assert_eq!(
            a.orders,
            vec![PriorityOrder::RateMonotonic, PriorityOrder::Equal]
        );
        assert_eq!(a.pairs, 3);
        assert_eq!(a.loads, vec![Load::Idle, Load::One, Load::Both]);
        assert_eq!(a.triggers, vec!["timer", "event"]);
        assert!(!a.only_priority);
    }

    #[test]
    fn only_priority_drops_cyclictest_and_keeps_the_loads_in_their_order() {
        let c = Cli::try_parse_from([
            "stack",
            "--only",
            "priority",
            "--loads",
            "one-core,idle,idle",
            "--triggers",
            "timer",
            "--pairs",
            "5",
        ])
        .unwrap();
        let a = Args::from(c);
        assert!(a.only_priority);
        assert!(a.cyclictest.is_empty());
        assert_eq!(a.loads, vec![Load::Idle, Load::One]);
        assert_eq!(a.triggers, vec!["timer"]);
        assert_eq!(a.pairs, 5);
        assert!(Cli::try_parse_from(["stack", "--pairs", "0"]).is_err());
        assert!(Cli::try_parse_from(["stack", "--loads", "half"]).is_err());
    }

    #[test]
    fn the_orders_alternate_within_each_pair_and_only_under_fifo() {
        let rm = PriorityOrder::RateMonotonic;
        let eq = PriorityOrder::Equal;
        let p = plan(true, &["timer", "event"], &[rm, eq], 2);
        let got: Vec<(usize, &str, Option<PriorityOrder>)> =
            p.iter().map(|p| (p.pair, p.trigger, p.order)).collect();
        assert_eq!(
            got,
            vec![
                (0, "timer", Some(rm)),
                (0, "timer", Some(eq)),
                (0, "event", Some(rm)),
                (0, "event", Some(eq)),
                (1, "timer", Some(rm)),
                (1, "timer", Some(eq)),
                (1, "event", Some(rm)),
                (1, "event", Some(eq)),
            ]
        );
        let other = plan(false, &["timer", "event"], &[rm, eq], 2);
        assert_eq!(other.len(), 2, "one run per trigger under SCHED_OTHER");
        assert!(other.iter().all(|p| p.order.is_none() && p.pair == 0));
    }

    #[test]
    fn the_written_config_gives_each_order_its_priorities() {
        let of = |order| {
            let c = uav_config::Config::from_toml(&config_text("timer", Some(50), Some(order)))
                .unwrap();
            ["plant", "attitude", "position"].map(|p| c.fifo_priority_of(p))
        };
        assert_eq!(of(PriorityOrder::RateMonotonic), [50, 49, 48]);
        assert_eq!(of(PriorityOrder::Equal), [50, 50, 50]);
        let other = uav_config::Config::from_toml(&config_text("event", None, None)).unwrap();
        assert_eq!(other.fifo_priority_of("plant"), 0);
    }

    #[test]
    fn the_built_in_load_is_started_as_hog_core() {
        let c = Cli::try_parse_from(["stack", "--hog", "1"]).unwrap();
        assert_eq!(c.hog, Some(1));
    }
}
