//! What the three process binaries share: their command line, their
//! start-up (config, stop signals, dying with the supervisor, real-time
//! set-up, iceoryx2 node) and the statistics they leave in the run
//! directory when they stop.

use std::path::PathBuf;
use std::time::Duration;

use clap::{Args, ValueEnum};
use serde::{Deserialize, Serialize};
use uav_config::Config;
use uav_report::run_files;
use uav_runtime::clock::now_ns;
use uav_runtime::heartbeat::{self, Heartbeat};
use uav_runtime::ipc::Ipc;
use uav_runtime::live_stats::{self, Identity, LiveStats};
use uav_runtime::rt::{RtRequest, apply_and_log};
use uav_runtime::run_root::{LockError, RunLock};
use uav_runtime::shutdown::{PARENT_PID_ENV, ParentWatch, die_with_parent, install_stop_handler};

use crate::error::CommandError;
use crate::loops::lockstep_wait::Handoff;

/// How the stack advances (README "The multi-process stack").
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Mode {
    /// Every process keeps its own clock-driven schedule; latest value wins.
    Realtime,
    /// The plant advances only when the commands computed from its last
    /// outputs have arrived; reproduces `uav-stack sim` to the last bit.
    Lockstep,
}

/// Command line of `uav-plant`, `uav-position` and `uav-attitude`.
#[derive(Debug, Clone, Args)]
pub struct ProcessArgs {
    /// TOML configuration (the same file for every process of a stack); without it, the
    /// defaults (`uav-stack config` prints them).
    #[arg(long, value_name = "F")]
    pub config: Option<PathBuf>,
    /// Run id: the iceoryx2 prefix and root of this stack (1 to about 16 of [A-Za-z0-9_-]; the
    /// limit follows from the length of your iceoryx2 root, and the error says it).
    #[arg(long, value_name = "ID", default_value = "manual")]
    pub run_id: String,
    /// How the stack advances: every process on its own clock, or the plant waiting for the
    /// commands of its last outputs (the same for every process of a stack).
    #[arg(long, value_enum, default_value = "realtime")]
    pub mode: Mode,
    /// CLOCK_MONOTONIC time (ns) of physics tick 0, shared by the stack; default: now + 0.5 s.
    #[arg(long, value_name = "NS")]
    pub t0_ns: Option<u64>,
    /// Directory to keep this process's statistics (`<name>.stats.json`) and latency files
    /// (`.latency.json`, `.hlog`, `.hgrm`) in, updated every second while it runs; default: none
    /// (its end line is printed either way). The flight log and summary.json are written only by
    /// `uav-stack run`.
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
    /// Plant only: stop after this simulated time (s, > 0); default: run until stopped.
    #[arg(long, value_name = "S")]
    pub duration: Option<f64>,
    /// Which start of this process this is (the supervisor counts from 0 and adds one per
    /// restart): it names the instance's files and is in the header of every sample it sends.
    #[arg(long, value_name = "N", default_value_t = 0)]
    pub instance: u32,
    /// Controllers only: which replica of a hot-standby loop this is (`[redundancy]`): 0 the
    /// loop itself (`attitude`), 1 its standby (`attitude-b`), which names its files and is in
    /// every output it sends.
    #[arg(long, value_name = "R", default_value_t = 0, value_parser = clap::value_parser!(u64).range(0..=1))]
    pub replica: u64,
    /// The processes of this stack that run on the other side of a link (`uav-stack run
    /// --only` passes the rest): their stamps are on another host's clock, mapped to ours with
    /// the link's estimate (comma-separated: plant, position, attitude, position-b, attitude-b).
    #[arg(long, value_name = "LIST", value_delimiter = ',', value_parser = far_process)]
    pub far: Vec<String>,
}

fn far_process(text: &str) -> Result<String, String> {
    const NAMES: [&str; 5] = ["plant", "position", "attitude", "position-b", "attitude-b"];
    if NAMES.contains(&text) {
        Ok(text.to_string())
    } else {
        Err(format!(
            "`{text}` is not a process of the stack ({})",
            NAMES.join(", ")
        ))
    }
}

/// A started process: its configuration, node and real-time outcome lines.
pub struct Started {
    pub name: &'static str,
    pub config: Config,
    pub ipc: Ipc,
    pub rt_lines: Vec<String>,
    pub t0_ns: u64,
    /// Which start of this process this is (`--instance`).
    pub instance: u32,
    /// Which replica of its loop this is (`--replica`).
    pub replica: u64,
    /// Started by hand: a shared hold on the run id, so that no cleaner removes the run while
    /// this process lives (a supervisor's run is held by the supervisor).
    pub run_lock: Option<RunLock>,
    /// The processes on the far side of a link (`--far`).
    pub far: Vec<String>,
    pub run_id: String,
}

impl Started {
    /// The nodes a lockstep input of this process comes from, for [`Input::expecting`]: loop
    /// `producer` (`plant`, `position`, `attitude`) and its hot standby, or the link's node
    /// where `producer` is on the far side.
    ///
    /// [`Input::expecting`]: crate::loops::freshness::Input::expecting
    pub fn producer_nodes(&self, producer: &'static str) -> Vec<String> {
        let mut names = vec![producer.to_string()];
        let standby = process_name(producer, 1);
        if standby != producer {
            names.push(standby.to_string());
        }
        if self.far.iter().any(|f| f == producer) {
            names.push(crate::stack::crossed_events::LINK_NODE.to_string());
        }
        names
    }
}

/// The process name of replica `replica` of loop `name` (`attitude`, `attitude-b`).
fn process_name(name: &'static str, replica: u64) -> &'static str {
    match (name, replica) {
        ("position", 1) => "position-b",
        ("attitude", 1) => "attitude-b",
        _ => name,
    }
}

/// Start-up common to every process, in this order: config (status 2 on a
/// violation), stop handler, die with the supervisor, real-time set-up
/// (each refused step logged in one line), iceoryx2 node, heartbeat (installed here, beaten
/// first by the loop: start-up is never judged a hang).
pub fn start(name: &'static str, args: &ProcessArgs) -> Result<Started, CommandError> {
    let config = Config::load(args.config.as_deref())?;
    if args.replica > 0 && !config.redundancy.hot_standby(name) {
        return Err(CommandError::Failed(format!(
            "{name}: --replica {} needs redundancy.{name} = \"hot-standby\"",
            args.replica
        )));
    }
    let name = process_name(name, args.replica);
    install_stop_handler();
    // Started by the supervisor (which says so in the environment): die with it.
    // Started by hand: live on, holding the run id.
    let supervised = std::env::var_os(PARENT_PID_ENV).is_some();
    if supervised && let ParentWatch::ParentGone { expected, actual } = die_with_parent(None) {
        return Err(CommandError::Failed(format!(
            "supervisor {expected} is gone (parent is now {actual})"
        )));
    }
    let run_lock = match (supervised, RunLock::shared(&args.run_id)) {
        (true, _) | (false, Err(LockError::Held)) => None,
        (false, Ok(lock)) => Some(lock),
        (false, Err(LockError::Io(e))) => return Err(e.into()),
    };
    let rt = &config.realtime;
    let fifo = Some(config.fifo_priority_of(name) as i32).filter(|p| *p > 0);
    // A polling lockstep loop at SCHED_FIFO would keep every normal process off its core for
    // as long as it polls (the supervisor's recorder lost 90 % of the commands so, here):
    // lockstep is not on the clock, so its polling loops stay at the normal scheduler (a
    // process whose every wait blocks keeps its priority).
    let polls = args.mode == Mode::Lockstep && Handoff::of(&config, name).polls();
    // With a hot standby five processes hand off to each other on two cores without a pause:
    // at SCHED_FIFO, even blocking, the chain keeps the recorder off both cores (it lost 3.6 %
    // of the commands of a 20 s lockstep run so). Lockstep is not on the clock.
    let r = &config.redundancy;
    let replicated =
        args.mode == Mode::Lockstep && (r.hot_standby("position") || r.hot_standby("attitude"));
    // Locking memory keeps page faults out of a loop's deadlines; lockstep has none, and
    // locking every shared-memory segment it maps (each populated at once) costs its start
    // and its exit.
    let lock = rt.mlockall && args.mode == Mode::Realtime;
    let request = RtRequest {
        core: rt.pin_cores.then(|| config.cores.of(name)),
        mlockall: lock,
        fifo_priority: fifo.filter(|_| !polls && !replicated),
        timer_slack_ns: (rt.timer_slack_ns > 0).then_some(rt.timer_slack_ns),
    };
    let mut rt_lines: Vec<String> = apply_and_log(&request)
        .iter()
        .map(|o| format!("{name}: {o}"))
        .collect();
    if rt.mlockall && !lock {
        let line = "rt: mlockall not asked for: lockstep is not on the clock (a page fault \
                    costs time, never a deadline)";
        eprintln!("{line}");
        rt_lines.push(format!("{name}: {line}"));
    }
    if let (Some(p), true) = (fifo, polls) {
        let line = format!(
            "rt: SCHED_FIFO {p} not asked for: this process polls in lockstep ([lockstep] handoff \
             = \"poll\") and runs at the normal scheduler (a polling loop at SCHED_FIFO starves \
             the normal processes of its core)"
        );
        eprintln!("{line}");
        rt_lines.push(format!("{name}: {line}"));
    } else if let (Some(p), true) = (fifo, replicated) {
        let line = format!(
            "rt: SCHED_FIFO {p} not asked for: a lockstep stack with a hot standby runs at the \
             normal scheduler (five processes handing off on two cores at SCHED_FIFO starve \
             the recorder)"
        );
        eprintln!("{line}");
        rt_lines.push(format!("{name}: {line}"));
    }
    let ipc = Ipc::new(&args.run_id, name)?;
    // The watchdog's view of this process: beaten by the driver from its first cycle on.
    let hb = Heartbeat::open_or_create(&args.run_id, name)
        .map_err(|e| CommandError::Failed(format!("{name}: {e}")))?;
    heartbeat::install(hb);
    show_live(name, args, &config);
    let t0_ns = args.t0_ns.unwrap_or_else(|| now_ns() + 500_000_000);
    Ok(Started {
        name,
        config,
        ipc,
        rt_lines,
        t0_ns,
        instance: args.instance,
        replica: args.replica,
        run_lock,
        far: args.far.clone(),
        run_id: args.run_id.clone(),
    })
}

/// Installs this process's live figures for `uav-stack top` ([`live_stats`]: who it is now;
/// the writer thread of its timing files brings the figures up to date, its events the
/// state). Diagnostics, best effort: a segment that cannot be made costs one log line.
fn show_live(name: &str, args: &ProcessArgs, config: &Config) {
    match LiveStats::open_or_create(&args.run_id, name) {
        Ok(live) => live_stats::install(
            live,
            &Identity {
                pid: u64::from(std::process::id()),
                instance: u64::from(args.instance),
                rate_hz: u64::from(config.rate_hz(name)),
                lockstep: u64::from(args.mode == Mode::Lockstep),
                started_ns: now_ns(),
                interval_ns: config.realtime.stats_interval_ms * 1_000_000,
            },
        ),
        Err(e) => eprintln!(
            "{name}: no live figures for uav-stack top ({}: {e}); the loop goes on",
            live_stats::shm_name(&args.run_id, name)
        ),
    }
}

/// How long a lockstep or event wait blocks before it looks at the stop flag again and beats
/// the heartbeat (so a loop rightly waiting for a dead producer is alive, not hung).
pub const WAIT_SLICE: Duration = uav_runtime::heartbeat::BEAT_SLICE;

/// Counts of one process's loop, written to `<out>/<name>.stats.json` (see
/// [`crate::loops::timing_files`]): the run file [`run_files::ProcessStats`] (its fields
/// through `Deref`), started from the process's start-up.
#[derive(Debug, Clone, Default)]
pub struct ProcessStats(pub run_files::ProcessStats);

impl std::ops::Deref for ProcessStats {
    type Target = run_files::ProcessStats;
    fn deref(&self) -> &Self::Target {
        &self.0
    }
}

impl std::ops::DerefMut for ProcessStats {
    fn deref_mut(&mut self) -> &mut Self::Target {
        &mut self.0
    }
}

impl ProcessStats {
    pub fn new(started: &Started) -> Self {
        Self(run_files::ProcessStats {
            name: started.name.to_string(),
            pid: std::process::id(),
            instance: started.instance,
            rt: started.rt_lines.clone(),
            t0_ns: started.t0_ns,
            ..Default::default()
        })
    }
}

/// A binary's `main`: runs `body`, prints an error once, maps it to the exit status.
pub fn main_with(body: impl FnOnce() -> Result<(), CommandError>) -> std::process::ExitCode {
    match body() {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("{e}");
            std::process::ExitCode::from(e.exit_code() as u8)
        }
    }
}

/// Milliseconds of the config as nanoseconds.
pub fn ms_to_ns(ms: f64) -> u64 {
    (ms * 1e6).round() as u64
}

/// Nanoseconds as milliseconds, for an event's value: a division, correctly rounded, so that
/// 5 023 000 ns is 5.023 in `events.csv` (`* 1e-6` would write 5.0230000000000005).
pub fn ns_to_ms(ns: u64) -> f64 {
    ns as f64 / 1e6
}

/// The `[testing]` overrun of a loop: busy-waits inside every `every`-th
/// cycle so that the cycle misses its deadline (and, when long enough, the
/// next releases are skipped).
pub struct Overrun {
    spec: Option<(u64, u64)>,
    cycle: u64,
}

impl Overrun {
    pub fn new(config: &Config, name: &str) -> Self {
        Self {
            spec: config.overrun(name),
            cycle: 0,
        }
    }

    /// Call once per cycle, before publishing.
    pub fn maybe(&mut self) {
        self.cycle += 1;
        if let Some((ns, every)) = self.spec
            && self.cycle.is_multiple_of(every)
        {
            let until = now_ns() + ns;
            while now_ns() < until {
                std::hint::spin_loop();
            }
        }
    }
}
