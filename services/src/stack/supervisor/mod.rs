//! `uav-stack run`: starts the plant, the position loop and the attitude
//! loop as three processes of one run (one configuration, one run id, one
//! time origin), records the flight, stops them after the duration, and
//! writes the run directory: the configuration, the flight log CSVs, each
//! process's log and statistics, and `summary.json`.
//!
//! A plant that exits with status 3 reports a flight that left the sane
//! envelope, one that exits with status 4 a vehicle that hit the ground
//! too fast: either way the run is over (no restart), the others are
//! stopped, the run directory is written as far as it can be
//! (`summary.json` says where the flight diverged or crashed) and the
//! command exits 3 or 4 with one line saying so.
//!
//! After the flight, the report measures it against its nominal: the same
//! configuration flown by `uav-stack sim` ([`nominal`]).
//!
//! **Watchdog.** Every process beats a heartbeat in shared memory
//! ([`uav_runtime::heartbeat`]) each cycle and each time a wait on purpose wakes. The watch
//! loop reads them every 5 ms; a process whose heartbeat has not advanced for its
//! `supervisor.<name>_hang_timeout_ms` (judged only after its first beat, and not once it
//! says its loop has ended) is hung: a `hang_detected` event, a SIGKILL, and the restart
//! policy as for any death. Slow is not hung: a late cycle still beats.

pub mod faults;
pub mod nominal;
mod summary;
mod verdict;

use std::io::{IsTerminal, Write};
use std::os::unix::process::ExitStatusExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use uav_config::Config;
use uav_msgs::{ParamsSaved, PlantSaved, PositionSaved, event};
use uav_report::run_files::{self, Crashed, CrashedAt, Diverged, DivergedAt, Phases, TruthRow};
use uav_runtime::clock::now_ns;
use uav_runtime::heartbeat::Heartbeat;
use uav_runtime::ipc::{self, Ipc, NodeLiveness, StateStore};
use uav_runtime::run_root::{self, LockError, RunLock};
use uav_runtime::shutdown::{PARENT_PID_ENV, install_stop_handler, stop_requested};

use crate::error::{CommandError, io_context, status};
use crate::events::{self, Events};
use crate::loops::process::{Mode, ns_to_ms};
use crate::loops::validate::{Limits, Rules};
use crate::loops::{live_params, plant, position};
use crate::stack::recorder::{Recorder, RecorderOptions, RecorderStats, position_error_m};

/// Options of `uav-stack run`.
#[derive(Debug, Clone)]
pub struct RunOptions {
    pub config: Option<PathBuf>,
    pub mode: Mode,
    pub duration_s: f64,
    pub out: Option<PathBuf>,
    pub run_id: Option<String>,
    /// Wall-clock bound on the whole run; past it the run fails.
    pub timeout_s: Option<f64>,
    /// SIGKILLs to send, sorted by time (from `--kill` and `--chaos`).
    pub kills: Vec<faults::Kill>,
    /// SIGSTOPs to send, each with its SIGCONT, sorted by time (from `--freeze` and
    /// `--chaos-freezes`).
    pub freezes: Vec<faults::Freeze>,
    /// `--only`: the processes this supervisor starts (`None`: all of them); the others run
    /// elsewhere (another domain or host, bridged by `uav-stack link`).
    pub only: Option<String>,
    /// `--link-listen`, `--link-connect`: the zenoh link the supervisor runs beside the
    /// processes (none if both are empty).
    pub link: crate::stack::link::Endpoints,
}

/// The processes `--only SPEC` starts, in start order: `plant`, `controllers` (every process
/// but the plant, hot standbys included) or a comma-separated list of names from
/// [`processes`]; an unknown or repeated name, or an empty list, is refused with the rule.
pub fn only_processes(spec: &str, config: &Config) -> Result<Vec<&'static str>, String> {
    let all = processes(config);
    let wanted: Vec<&str> = match spec {
        "controllers" => all.iter().copied().filter(|n| *n != "plant").collect(),
        _ => spec.split(',').map(str::trim).collect(),
    };
    let rule = || {
        format!(
            "--only {spec}: give `plant`, `controllers` or a comma-separated list of processes \
             of this configuration ({})",
            all.join(", ")
        )
    };
    if wanted.iter().any(|w| w.is_empty()) {
        return Err(rule());
    }
    for (i, w) in wanted.iter().enumerate() {
        if !all.contains(w) {
            return Err(format!("{}: `{w}` is not one of them", rule()));
        }
        if wanted[..i].contains(w) {
            return Err(format!("{}: `{w}` is given twice", rule()));
        }
    }
    Ok(all.into_iter().filter(|n| wanted.contains(n)).collect())
}

/// The three processes, in start order.
pub const PROCESSES: [&str; 3] = ["position", "attitude", "plant"];

/// The processes of a run of `config`, in start order: the three, and the hot standby of each
/// loop that has one (`[redundancy]`) after its primary.
pub fn processes(config: &Config) -> Vec<&'static str> {
    let r = &config.redundancy;
    let mut names = vec!["position"];
    if r.hot_standby("position") {
        names.push("position-b");
    }
    names.push("attitude");
    if r.hot_standby("attitude") {
        names.push("attitude-b");
    }
    names.push("plant");
    names
}

/// One process of the stack across its restarts.
struct Proc {
    name: &'static str,
    child: Child,
    exited: Option<ExitStatus>,
    /// When each restart happened, for the restart policy.
    restarts: Vec<Instant>,
    /// Set when the process died and is to be started again at that time.
    restart_at: Option<Instant>,
    /// Its heartbeat, read by the watchdog.
    heartbeat: Heartbeat,
    /// The instance now running: 0 for the first start, one more per restart.
    instance: u32,
    /// When the supervisor saw each instance that died exit (`CLOCK_MONOTONIC` ns), by
    /// instance: where a killed instance's figures end, to say how much of them is lost.
    exit_seen_ns: std::collections::BTreeMap<u32, u64>,
    /// The count last read and when it was seen to advance (`None` until the first beat of
    /// this incarnation: start-up is not judged).
    beat: (u64, Option<Instant>),
    /// Set when the watchdog killed this incarnation: how long it had not beaten (ms).
    hung_ms: Option<f64>,
}

/// What the watchdog makes of one look at a process's heartbeat.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Pulse {
    /// Beating, or not judged (starting, stopping, dead).
    Alive,
    /// No beat for this long, at least its hang timeout.
    Hung(Duration),
}

impl Proc {
    fn new(name: &'static str, child: Child, heartbeat: Heartbeat) -> Proc {
        let count = heartbeat.count();
        Proc {
            name,
            child,
            exited: None,
            restarts: Vec::new(),
            restart_at: None,
            heartbeat,
            instance: 0,
            exit_seen_ns: Default::default(),
            beat: (count, None),
            hung_ms: None,
        }
    }

    /// A new incarnation: its start-up is not judged until it beats.
    fn started(&mut self, child: Child) {
        self.child = child;
        self.instance += 1;
        self.exited = None;
        self.restart_at = None;
        self.beat = (self.heartbeat.count(), None);
        self.hung_ms = None;
    }

    /// How it ended, for an error line: its exit status, or the watchdog's verdict.
    fn ending(&self, st: ExitStatus) -> String {
        match self.hung_ms {
            Some(ms) => format!("hung: no heartbeat for {ms:.0} ms, killed by the watchdog"),
            None => st.to_string(),
        }
    }

    /// Reads the heartbeat at `now`: hung if it has not advanced for `timeout` since this
    /// incarnation's first beat.
    fn pulse(&mut self, now: Instant, timeout: Duration) -> Pulse {
        let count = self.heartbeat.count();
        if count != self.beat.0 {
            self.beat = (count, Some(now));
            return Pulse::Alive;
        }
        match self.beat.1 {
            Some(at) if self.exited.is_none() && !self.heartbeat.is_stopping() => {
                let quiet = now.saturating_duration_since(at);
                if quiet >= timeout {
                    Pulse::Hung(quiet)
                } else {
                    Pulse::Alive
                }
            }
            _ => Pulse::Alive,
        }
    }
}

impl Proc {
    fn source(&self) -> u32 {
        events::source_of(self.name)
    }
}

/// Environment variable naming another directory to take the process
/// binaries from (tests use it to start a process that fails).
pub const BIN_DIR_ENV: &str = "UAV_RT_BIN_DIR";

/// Where the process binaries are: next to this one, or in `$UAV_RT_BIN_DIR`.
pub(crate) fn binary(name: &str) -> Result<PathBuf, CommandError> {
    let file = format!("uav-{name}");
    let path = match std::env::var_os(BIN_DIR_ENV) {
        Some(dir) => PathBuf::from(dir).join(file),
        None => std::env::current_exe()
            .map_err(io_context("cannot locate uav-stack"))?
            .with_file_name(file),
    };
    if path.exists() {
        Ok(path)
    } else {
        Err(CommandError::Failed(format!(
            "cannot find {} (build every binary: cargo build --release --bins)",
            path.display()
        )))
    }
}

/// A run id unique on this machine: pid and time, 11 characters (within the run-id limit of
/// every base [`ipc::max_run_id_len`] accepts).
fn new_run_id() -> String {
    let t = now_ns() / 1_000_000;
    format!("r{:x}{:04x}", std::process::id(), t & 0xffff)
}

/// `YYYYmmdd-HHMMSS` (UTC) for the default run directory.
fn timestamp() -> String {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0);
    let (days, rem) = (secs / 86_400, secs % 86_400);
    // Civil date from days since 1970-01-01 (H. Hinnant's algorithm).
    let z = days as i64 + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!(
        "{y:04}{m:02}{d:02}-{:02}{:02}{:02}",
        rem / 3600,
        rem % 3600 / 60,
        rem % 60
    )
}

/// Whether iceoryx2 sees a live process in the run (or cannot tell: then it counts as alive).
fn has_live_node(run_id: &str) -> bool {
    ipc::list_nodes(run_id).map_or(true, |n| {
        n.iter().any(|n| n.liveness == NodeLiveness::Alive)
    })
}

/// Claims the run id for the run's whole life (refused while a live stack or a process started
/// by hand uses it), then removes what dead runs of this user left, saying so in one line.
fn claim_run_id(run_id: &str) -> Result<RunLock, CommandError> {
    let in_use = |who: String| {
        CommandError::Failed(format!(
            "a stack with run id `{run_id}` is already running{who}"
        ))
    };
    let lock = match RunLock::exclusive(run_id) {
        Ok(lock) => lock,
        Err(LockError::Held) => return Err(in_use(String::new())),
        Err(LockError::Io(e)) => return Err(CommandError::Failed(e.to_string())),
    };
    let nodes = ipc::list_nodes(run_id).map_err(|e| CommandError::Failed(e.to_string()))?;
    let alive: Vec<String> = nodes
        .iter()
        .filter(|n| n.liveness == NodeLiveness::Alive)
        .map(|n| {
            format!(
                "{} (pid {})",
                n.name.as_deref().unwrap_or("?"),
                n.pid.map_or("?".into(), |p| p.to_string())
            )
        })
        .collect();
    if !alive.is_empty() {
        return Err(in_use(format!(": {}", alive.join(", "))));
    }
    let _ = ipc::cleanup_dead_nodes(run_id);
    ipc::teardown(run_id);
    let cleaned = run_root::clean_dead_runs(None, has_live_node);
    if !cleaned.runs.is_empty() {
        eprintln!(
            "uav-stack: removed what {} dead run(s) of yours left ({} shared memory objects): {}",
            cleaned.runs.len(),
            cleaned.shm_objects,
            cleaned.runs.join(", ")
        );
    }
    Ok(lock)
}

/// What every start of a process needs.
struct Launch<'a> {
    dir: &'a Path,
    run_id: &'a str,
    mode: Mode,
    t0_ns: u64,
    duration_s: f64,
    /// The processes on the far side of the link (`--only`), comma-separated.
    far: String,
    /// Say the time origin to the far half until it comes ([`event::TIME_ORIGIN`]).
    announce_origin: bool,
}

impl Launch<'_> {
    /// Starts instance `instance` of `uav-<name>`, its statistics and latency files in
    /// `<dir>/instances/<name>-<instance>/`; its stderr is appended to `<dir>/<name>.log` (so
    /// that a restarted process's log follows its predecessor's).
    fn spawn(&self, name: &str, instance: u32) -> Result<Child, CommandError> {
        let out = uav_report::instances::instance_dir(self.dir, name, instance);
        // Each level with its mode set (iceoryx2 changes the process's umask for a moment).
        for d in [out.parent().unwrap_or(self.dir), &out] {
            uav_runtime::make_dir(d)
                .map_err(io_context(format!("cannot create {}", d.display())))?;
        }
        let log_path = self.dir.join(format!("{name}.log"));
        let log = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&log_path)
            .map_err(io_context(format!("cannot open {}", log_path.display())))?;
        let mode = if self.mode == Mode::Lockstep {
            "lockstep"
        } else {
            "realtime"
        };
        let mut cmd = Command::new(binary(uav_config::loop_of(name))?);
        cmd.arg("--config")
            .arg(self.dir.join("config.toml"))
            .args(["--run-id", self.run_id, "--mode", mode])
            .args(["--t0-ns", &self.t0_ns.to_string()])
            .args(["--instance", &instance.to_string()])
            .arg("--out")
            .arg(&out)
            .env(PARENT_PID_ENV, std::process::id().to_string())
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(log);
        // The supervisor's domain, whether it came from --domain or from the environment.
        match run_root::domain() {
            Some(d) => cmd.env(run_root::DOMAIN_ENV, d),
            None => cmd.env_remove(run_root::DOMAIN_ENV),
        };
        if name == "plant" {
            cmd.args(["--duration", &self.duration_s.to_string()]);
        }
        if uav_config::replica_of(name) > 0 {
            cmd.args(["--replica", "1"]);
        }
        if !self.far.is_empty() {
            cmd.args(["--far", &self.far]);
        }
        cmd.spawn()
            .map_err(io_context(format!("cannot start uav-{name}")))
    }
}

/// Last line of a process's log, to say why it stopped.
fn last_log_line(dir: &Path, name: &str) -> String {
    std::fs::read_to_string(dir.join(format!("{name}.log")))
        .ok()
        .and_then(|t| {
            t.lines()
                .rev()
                .find(|l| !l.trim().is_empty())
                .map(str::to_string)
        })
        .unwrap_or_default()
}

fn signal(p: &Proc, sig: libc::c_int) {
    if p.exited.is_none() {
        // SAFETY: kill on our own child's pid.
        unsafe {
            libc::kill(p.child.id() as libc::pid_t, sig);
        }
    }
}

/// SIGTERM (and SIGCONT, for one we froze), then SIGKILL after a grace period.
fn stop_all(procs: &mut [Proc]) {
    procs.iter().for_each(|p| {
        signal(p, libc::SIGTERM);
        signal(p, libc::SIGCONT);
    });
    let deadline = Instant::now() + Duration::from_secs(3);
    for p in procs.iter_mut() {
        while p.exited.is_none() {
            match p.child.try_wait() {
                Ok(Some(st)) => p.exited = Some(st),
                // A short poll: a lockstep run waits for this before its report.
                Ok(None) if Instant::now() < deadline => {
                    std::thread::sleep(Duration::from_millis(1))
                }
                _ => {
                    signal(p, libc::SIGKILL);
                    p.exited = p.child.wait().ok();
                }
            }
        }
    }
}

/// One status line (time, position error, tilt, measured loop rates).
fn status_line(
    stats: &RecorderStats,
    prev: &RecorderStats,
    dt_s: f64,
    scenario: &uav_math::world::Scenario,
) -> String {
    let Some(t) = stats.last_truth else {
        return "waiting for the first sample".into();
    };
    let tick_rate = prev
        .last_truth
        .map_or(0.0, |p| (t.header.tick - p.header.tick) as f64 / dt_s);
    let tilt = uav_math::so3::tilt_deg(&uav_math::so3::from_row_major(&t.r));
    format!(
        "t {:6.2} s | error {:.4} m | tilt {:5.2} deg | plant {:6.0} Hz | position {:5.1} Hz | attitude {:6.1} Hz",
        t.t_s,
        position_error_m(&t, scenario),
        tilt,
        tick_rate,
        (stats.counts.setpoint_rows - prev.counts.setpoint_rows) as f64 / dt_s,
        (stats.counts.actuator_rows - prev.counts.actuator_rows) as f64 / dt_s,
    )
}

/// The whole `uav-stack run`; returns the text to print.
pub fn run(opts: &RunOptions) -> Result<String, CommandError> {
    let config = Config::load(opts.config.as_deref())?;
    if opts.mode == Mode::Lockstep {
        config.validate_lockstep()?;
    }
    if !(opts.duration_s.is_finite() && opts.duration_s > 0.0) {
        return Err(CommandError::Failed(format!(
            "--duration {}: must be a number of seconds > 0",
            opts.duration_s
        )));
    }
    if let Some(t) = opts.timeout_s
        && !(t.is_finite() && t > 0.0)
    {
        return Err(CommandError::Failed(format!(
            "--timeout {t}: must be a number of seconds > 0"
        )));
    }
    if opts.mode == Mode::Lockstep && !(opts.kills.is_empty() && opts.freezes.is_empty()) {
        return Err(CommandError::Failed(
            "--kill, --freeze and --chaos need --mode realtime (lockstep is the deterministic mode: it does not restart processes)".into(),
        ));
    }
    for (flag, target) in targets_of(opts) {
        if let Some(name) = faults::needs_standby(target)
            && !config.redundancy.hot_standby(name)
        {
            return Err(CommandError::Failed(format!(
                "{flag} {target}: the {name} loop has no hot standby (redundancy.{name} = \"single\")"
            )));
        }
    }
    let local = local_processes(opts, &config)?;
    for (flag, target) in targets_of(opts) {
        // A role (`<loop>-primary`, `-standby`) may fall on either replica.
        let role_of = target
            .strip_suffix("-primary")
            .or_else(|| target.strip_suffix("-standby"));
        let names: Vec<&str> = match role_of {
            Some(l) => processes(&config)
                .into_iter()
                .filter(|n| uav_config::loop_of(n) == l)
                .collect(),
            None => vec![faults::resolve(
                target,
                [event::SOURCE_POSITION, event::SOURCE_ATTITUDE],
            )],
        };
        if names.iter().any(|n| !local.contains(n)) {
            return Err(CommandError::Failed(format!(
                "{flag} {target}: not started by this supervisor (--only {})",
                opts.only.as_deref().unwrap_or_default()
            )));
        }
    }
    let run_id = opts.run_id.clone().unwrap_or_else(new_run_id);
    // Held until the run's files are gone: no cleaner touches a live run.
    let claim = claim_run_id(&run_id)?;
    let dir = opts
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from("runs").join(format!("{}-{run_id}", timestamp())));
    std::fs::create_dir_all(&dir)
        .map_err(io_context(format!("cannot create {}", dir.display())))?;
    std::fs::write(dir.join("config.toml"), config.to_toml())
        .map_err(io_context("cannot write config.toml"))?;
    let run_dir = std::fs::canonicalize(&dir)
        .map_err(io_context(format!("cannot resolve {}", dir.display())))?;
    crate::stack::run_info::RunInfo {
        run_id: run_id.clone(),
        run_dir,
        supervisor_pid: std::process::id(),
        mode: opts.mode,
        duration_s: opts.duration_s,
    }
    .publish(&claim)?;
    install_stop_handler();

    // The link first: its mirrors of the other half's topics take a moment to appear.
    let link = crate::stack::link::LinkChild::start(&run_id, &opts.link, &dir)?;
    let mut result = fly(&config, opts, &run_id, &dir);
    if let Some(link) = link {
        link.stop();
    }
    // Whatever happened, leave nothing of the run behind.
    let _ = ipc::cleanup_dead_nodes(&run_id);
    ipc::teardown(&run_id);
    let left = ipc::leftovers(&run_id);
    if !left.is_empty() {
        let warning = format!("warning: left behind: {}\n", left.join(", "));
        match &mut result {
            Ok(text)
            | Err(CommandError::Diverged { report: text, .. })
            | Err(CommandError::Crashed { report: text, .. }) => text.push_str(&warning),
            Err(_) => {}
        }
    }
    result
}

/// How long a half of a bridged run waits for the other (`--only` with a link).
const FAR_HALF_TIMEOUT: Duration = Duration::from_secs(60);
/// Once the far half's commands have a mirror here, how long the plant waits more for the far
/// link to mirror its outputs (which it cannot see from here): a guess, not a handshake (the
/// far link opens a mirror in its next discovery round, every 100 ms, in about 165 ms).
const FAR_MIRROR_SETTLE: Duration = Duration::from_millis(700);

/// A plant whose commands come over the link starts only once the link bridges both ways:
/// the commands' topic has a publisher here (the link's mirror of the far side's), its
/// outputs' topics a subscriber (the link's, exporting them), and then [`FAR_MIRROR_SETTLE`]
/// for the far link's mirrors of them, which cannot be seen from here. A sample published
/// before the far side mirrors its topic is lost (history does not cross the link): in
/// lockstep that would be the first IMU sample, and the stack would wait for ever. The
/// controllers need no wait: they wait for their inputs anyway.
///
/// Returns the services it held, to be held until the flight is over: let go before the
/// plant opened its own ports, they left the domain for a moment, both links closed and
/// reopened their bridges, and the first IMU sample was lost in the gap (lockstep then waited
/// for ever, in about one bridged start in three here).
fn wait_for_the_far_half(
    config: &Config,
    opts: &RunOptions,
    run_id: &str,
) -> Result<Option<FarHalfHold>, CommandError> {
    let local = local_processes(opts, config)?;
    if !local.contains(&"plant") || local.iter().any(|p| uav_config::loop_of(p) == "attitude") {
        return Ok(None);
    }
    let err = |e: ipc::IpcError| CommandError::Failed(format!("supervisor: {e}"));
    let ipc = Ipc::new(run_id, "supervisor-far-half").map_err(err)?;
    let actuator = ipc.hold::<uav_msgs::ActuatorTopic>().map_err(err)?;
    // The plant's outputs exist here meanwhile, so that the far link mirrors them too.
    let outputs = (
        ipc.hold::<uav_msgs::ImuTopic>().map_err(err)?,
        ipc.hold::<uav_msgs::CameraTopic>().map_err(err)?,
    );
    let until = Instant::now() + FAR_HALF_TIMEOUT;
    // The link's exporting subscribers on our outputs come once it bridges them.
    while actuator.publishers() == 0 || outputs.0.subscribers() == 0 || outputs.1.subscribers() == 0
    {
        if stop_requested() {
            return Err(CommandError::Failed("stopped by a signal".into()));
        }
        if Instant::now() > until {
            return Err(CommandError::Failed(format!(
                "the far half's commands did not reach this domain over the link within {} s \
                 (is `uav-stack run --only controllers` running with the same --run-id, and \
                 does its link reach {}?)",
                FAR_HALF_TIMEOUT.as_secs(),
                link_endpoints(opts)
            )));
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    // The far link opens its mirrors of our outputs in its next discovery rounds (every
    // 100 ms, about 0.2 s per service): the plant's first samples would be lost before.
    std::thread::sleep(FAR_MIRROR_SETTLE);
    Ok(Some(FarHalfHold {
        _topics: (actuator, outputs.0, outputs.1),
        _ipc: ipc,
    }))
}

/// The services the plant's half holds open for its flight (see [`wait_for_the_far_half`]).
struct FarHalfHold {
    _topics: (
        ipc::HeldTopic<uav_msgs::ActuatorTopic>,
        ipc::HeldTopic<uav_msgs::ImuTopic>,
        ipc::HeldTopic<uav_msgs::CameraTopic>,
    ),
    _ipc: Ipc,
}

/// The link's first estimate of the far host's clock ([`uav_msgs::ClockOffsetTopic`]): the
/// processes of this half compare the far side's stamps with their own clock through it, so
/// they start only once it exists. Said on stderr with its error bound.
fn wait_for_the_far_clock(opts: &RunOptions, run_id: &str) -> Result<(), CommandError> {
    let err = |e: ipc::IpcError| CommandError::Failed(format!("supervisor: {e}"));
    let ipc = Ipc::new(run_id, "supervisor-far-clock").map_err(err)?;
    let mut estimates = ipc
        .subscriber::<uav_msgs::ClockOffsetTopic>()
        .map_err(err)?;
    let until = Instant::now() + FAR_HALF_TIMEOUT;
    loop {
        if let Some(e) = estimates.next().map_err(err)? {
            eprintln!(
                "supervisor: the far host's clock is {:+.3} ms from ours (within {:.3} ms), \
                 estimated by the link",
                e.offset_ns as f64 * 1e-6,
                e.error_ns as f64 * 1e-6
            );
            return Ok(());
        }
        if stop_requested() {
            return Err(CommandError::Failed("stopped by a signal".into()));
        }
        if Instant::now() > until {
            return Err(CommandError::Failed(format!(
                "the link estimated no clock of the far half within {} s (is the other half \
                 running with the same --run-id, and does its link reach {}?)",
                FAR_HALF_TIMEOUT.as_secs(),
                link_endpoints(opts)
            )));
        }
        std::thread::sleep(Duration::from_millis(5));
    }
}

/// How far ahead the half without the plant sets a bridged run's time origin: the plant's half
/// starts its plant after its handshake (the far mirrors, then 0.7 s), about 1-1.5 s after
/// the controllers start here; from the origin on, a timer-released controller runs.
const LINKED_ORIGIN_LEAD_NS: u64 = 3_000_000_000;
/// How long the plant's half waits for the far half's time origin before taking its own.
const FAR_ORIGIN_WAIT: Duration = Duration::from_secs(5);
/// Between two announcements of the time origin to the far half.
const ORIGIN_ANNOUNCE_PERIOD: Duration = Duration::from_millis(200);

/// The plant's half of a bridged run: the time origin the far half announces
/// ([`event::TIME_ORIGIN`], its time on the far clock mapped with the link's estimate). If it
/// is too close (under 0.3 s from now) or past, the first instant after it by a whole number of
/// the stack's common period (every loop's release falls on the same phase of it) that is
/// not. `None` (said on stderr) if none came within [`FAR_ORIGIN_WAIT`]: each half then counts
/// from its own.
fn the_far_time_origin(config: &Config, run_id: &str) -> Result<Option<u64>, CommandError> {
    let err = |e: ipc::IpcError| CommandError::Failed(format!("supervisor: {e}"));
    let ipc = Ipc::new(run_id, "supervisor-far-origin").map_err(err)?;
    let mut events = ipc.subscriber::<uav_msgs::EventTopic>().map_err(err)?;
    let mut estimates = ipc
        .subscriber::<uav_msgs::ClockOffsetTopic>()
        .map_err(err)?;
    let mut offset_ns = None;
    let until = Instant::now() + FAR_ORIGIN_WAIT;
    while Instant::now() < until {
        while let Some(e) = estimates.next().map_err(err)? {
            offset_ns = Some(e.offset_ns);
        }
        // An origin read before this subscriber has the estimate (the link has one: see
        // `wait_for_the_far_clock`) would be taken on the far clock, a whole skew off.
        while let Some(offset_ns) = offset_ns
            && let Some(e) = events.next().map_err(err)?
        {
            if e.kind != event::TIME_ORIGIN || !e.value.is_finite() || e.value < 0.0 {
                continue;
            }
            let far_ns = e.header.sample_ns + (e.value * 1e6).round() as u64;
            let origin = far_ns.wrapping_add_signed(-offset_ns);
            let period = common_period_ns(&config.rates());
            let earliest = now_ns() + 300_000_000;
            let late = earliest.saturating_sub(origin).div_ceil(period);
            let t0 = origin + late * period;
            eprintln!(
                "supervisor: the time origin is the far half's{}",
                if late == 0 {
                    String::new()
                } else {
                    format!(" plus {late} x {} ms (it had passed)", period as f64 * 1e-6)
                }
            );
            return Ok(Some(t0));
        }
        if stop_requested() {
            return Err(CommandError::Failed("stopped by a signal".into()));
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    eprintln!(
        "supervisor: warning: the far half said no time origin within {} s: this half counts \
         from its own",
        FAR_ORIGIN_WAIT.as_secs()
    );
    Ok(None)
}

/// The shortest time after which every loop's release grid repeats (ns): the plant's
/// [`uav_math::sim::Rates::common_period_ticks`], in time.
fn common_period_ns(r: &uav_math::sim::Rates) -> u64 {
    r.common_period_ticks() * 1_000_000_000 / u64::from(r.physics_hz.max(1))
}

/// The endpoints of this half's link, for a message.
fn link_endpoints(opts: &RunOptions) -> String {
    opts.link
        .listen
        .iter()
        .chain(&opts.link.connect)
        .cloned()
        .collect::<Vec<_>>()
        .join(", ")
}

/// The processes of the stack that run on the far side (`--only`: all but this half's).
fn far_processes(opts: &RunOptions, config: &Config) -> Result<Vec<&'static str>, CommandError> {
    let local = local_processes(opts, config)?;
    Ok(processes(config)
        .into_iter()
        .filter(|p| !local.contains(p))
        .collect())
}

/// Every `--kill` and `--freeze` target, with its flag.
fn targets_of(opts: &RunOptions) -> impl Iterator<Item = (&'static str, &String)> {
    let targets = opts.kills.iter().map(|k| ("--kill", &k.process));
    let frozen = opts.freezes.iter().map(|f| ("--freeze", &f.process));
    targets.chain(frozen)
}

/// The processes this supervisor starts (`--only`, else all of them).
fn local_processes(opts: &RunOptions, config: &Config) -> Result<Vec<&'static str>, CommandError> {
    match &opts.only {
        None => Ok(processes(config)),
        Some(spec) => only_processes(spec, config).map_err(CommandError::Failed),
    }
}

/// The supervisor's own iceoryx2 node: its event publisher, and the two
/// state stores it keeps open so that they outlive the processes that write
/// them (an iceoryx2 blackboard dies with its last user).
struct Keeper {
    ipc: Ipc,
    events: Events,
    /// The position loop's saved states: its own, and its hot standby's (`[redundancy]`).
    position_stores: Vec<(&'static str, StateStore<PositionSaved>)>,
    plant_store: Option<StateStore<PlantSaved>>,
    /// The live values each controller applied (`uav-stack param`), for its successor.
    param_stores: Vec<(&'static str, StateStore<ParamsSaved>)>,
}

impl Keeper {
    fn new(run_id: &str, realtime: bool, config: &Config) -> Result<Keeper, CommandError> {
        let err = |e: ipc::IpcError| CommandError::Failed(format!("supervisor: {e}"));
        let ipc = Ipc::new(run_id, "supervisor").map_err(err)?;
        let events = Events::new(&ipc, event::SOURCE_SUPERVISOR).map_err(err)?;
        let mut k = Keeper {
            ipc,
            events,
            position_stores: Vec::new(),
            plant_store: None,
            param_stores: Vec::new(),
        };
        if realtime {
            for replica in 0..config.redundancy.replicas("position") as u64 {
                let name: &'static str = if replica == 0 {
                    "position"
                } else {
                    "position-b"
                };
                let store = position::state_store(replica);
                k.position_stores.push((
                    name,
                    StateStore::open_or_create(&k.ipc, store, PositionSaved::default())
                        .map_err(err)?,
                ));
            }
            k.plant_store = Some(
                StateStore::open_or_create(&k.ipc, plant::STATE_STORE, PlantSaved::default())
                    .map_err(err)?,
            );
            for owner in ["position", "attitude"] {
                let store = StateStore::open_or_create(
                    &k.ipc,
                    &live_params::store_name(owner),
                    ParamsSaved::default(),
                )
                .map_err(err)?;
                k.param_stores.push((owner, store));
            }
        }
        Ok(k)
    }

    /// Before restarting `name`: replaces its store by a fresh one holding
    /// the last value. A SIGKILLed writer never releases its blackboard
    /// entry, so without this every death would use one up.
    fn refresh_store(&mut self, name: &str) -> Result<(), ipc::IpcError> {
        match name {
            "position" | "position-b" => {
                if let Some(i) = self.position_stores.iter().position(|(n, _)| *n == name) {
                    let (owner, old) = self.position_stores.swap_remove(i);
                    let v = old.read();
                    drop(old);
                    let replica = uav_config::replica_of(owner);
                    let store =
                        StateStore::open_or_create(&self.ipc, position::state_store(replica), v)?;
                    self.position_stores.push((owner, store));
                }
            }
            "plant" => {
                if let Some(old) = self.plant_store.take() {
                    let v = old.read();
                    drop(old);
                    self.plant_store = Some(StateStore::open_or_create(
                        &self.ipc,
                        plant::STATE_STORE,
                        v,
                    )?);
                }
            }
            _ => {}
        }
        if let Some(i) = self.param_stores.iter().position(|(o, _)| *o == name) {
            // (A hot standby applies no live change: only its primary refreshes the store.)
            let (owner, old) = self.param_stores.swap_remove(i);
            let v = old.read();
            drop(old);
            let store = StateStore::open_or_create(&self.ipc, &live_params::store_name(owner), v)?;
            self.param_stores.push((owner, store));
        }
        Ok(())
    }

    fn emit(&mut self, kind: u32, subject: u32, value: f64) {
        // The event log is best effort; the run goes on without it.
        self.events.emit(kind, subject, value, 0);
    }
}

/// How a flight that was not stopped by a failure ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Ending {
    /// The plant flew the whole duration.
    Flew,
    /// The plant exited with status 3: its state left the sane envelope.
    Diverged,
    /// The plant exited with status 4: the vehicle hit the ground too fast.
    Crashed,
}

/// The ending a process's exit makes of the flight: the plant's success, divergence or crash
/// end it (no restart); any other exit (`None`) is a death for the restart policy.
fn ending_of(name: &str, st: ExitStatus) -> Option<Ending> {
    if name != "plant" {
        return None;
    }
    match st.code() {
        Some(status::FLEW) => Some(Ending::Flew),
        Some(status::DIVERGED) => Some(Ending::Diverged),
        Some(status::CRASHED) => Some(Ending::Crashed),
        _ => None,
    }
}

/// How `summary.json` says the flight ended: `diverged` and `crashed` (both `null` for a
/// flight that flew).
#[derive(Debug, Clone, Default)]
struct Ended {
    diverged: Option<Diverged>,
    crashed: Option<Crashed>,
}

/// What the monitoring loop ended with.
struct Flight {
    outcome: Result<Ending, CommandError>,
    wall_s: f64,
    restarts: usize,
}

/// Where a diverged flight left the envelope: the plant's one line, and
/// the `diverged` block of `summary.json`. From the plant's `diverged`
/// event; if that was lost, from the last line of the plant's log (the
/// same line).
fn divergence_of(
    rec: &RecorderStats,
    rates: &uav_math::sim::Rates,
    dir: &Path,
) -> (String, Diverged) {
    match rec.events.iter().find_map(|e| events::divergence(e, rates)) {
        Some(d) => (
            d.to_string(),
            Diverged {
                message: d.to_string(),
                at: Some(DivergedAt {
                    t_s: d.t_s,
                    quantity: d.quantity.name().to_string(),
                    value: d.value,
                    limit: d.limit,
                }),
            },
        ),
        None => {
            let line = last_log_line(dir, "plant");
            (
                line.clone(),
                Diverged {
                    message: line,
                    at: None,
                },
            )
        }
    }
}

/// Where and how fast a crashed flight hit the ground: its one line, and the
/// `crashed` block of `summary.json`. From the plant's `crashed` event; if
/// that was lost, from the last line of the plant's log.
fn crash_of(
    rec: &RecorderStats,
    rates: &uav_math::sim::Rates,
    touchdown_m_s: f64,
    dir: &Path,
) -> (String, Crashed) {
    let event = rec
        .events
        .iter()
        .find(|e| e.kind == event::CRASHED && e.source == event::SOURCE_PLANT);
    match event {
        Some(e) => {
            let at = CrashedAt {
                t_s: rates.tick_time_s(e.header.tick),
                tick: e.header.tick,
                speed_m_s: e.value,
            };
            // The line `sim` prints, from the event (at the contact's tick).
            let message = uav_math::ground::Crash {
                t_s: at.t_s,
                tick: at.tick,
                speed_m_s: at.speed_m_s,
                limit_m_s: touchdown_m_s,
            }
            .to_string();
            (
                message.clone(),
                Crashed {
                    message,
                    at: Some(at),
                },
            )
        }
        None => {
            let line = last_log_line(dir, "plant");
            (
                line.clone(),
                Crashed {
                    message: line,
                    at: None,
                },
            )
        }
    }
}

fn fly(
    config: &Config,
    opts: &RunOptions,
    run_id: &str,
    dir: &Path,
) -> Result<String, CommandError> {
    let rates = config.rates();
    let realtime = opts.mode == Mode::Realtime;
    // Before anything flies: a configuration outside the stability window is said, not flown
    // in silence (it still flies: the user may want to see it fail). The nominal flight the
    // report measures the run against does not depend on the run: flown meanwhile, beside it.
    let started = Instant::now();
    let planned_last_tick = (opts.duration_s * f64::from(rates.physics_hz)).round() as u64;
    let mut nominal = nominal::Nominal::new(config);
    let checked = AtomicBool::new(false);
    let preflight = std::thread::scope(|s| {
        s.spawn(|| nominal.fly_ahead(planned_last_tick, || !checked.load(Ordering::Relaxed)));
        let preflight = crate::tools::certify::preflight(config);
        checked.store(true, Ordering::Relaxed);
        preflight
    });
    if let Some(warning) = preflight.warning() {
        eprintln!("{warning}");
    }
    let mut phases = Phases {
        preflight: started.elapsed().as_secs_f64(),
        ..Phases::default()
    };
    let started = Instant::now();
    let far = far_processes(opts, config)?;
    // Held until the flight is over.
    let mut _far_half = None;
    let mut t0_ns = now_ns() + 300_000_000;
    // A bridged run counts from one instant: the controllers' half sets it, ahead of its
    // start by enough for the plant's half to learn it; the plant's half takes it.
    let mut announce_origin = false;
    if !opts.link.is_empty() && !far.is_empty() {
        _far_half = wait_for_the_far_half(config, opts, run_id)?;
        wait_for_the_far_clock(opts, run_id)?;
        if far.contains(&"plant") {
            t0_ns = now_ns() + LINKED_ORIGIN_LEAD_NS;
            announce_origin = true;
        } else {
            t0_ns = the_far_time_origin(config, run_id)?.unwrap_or(t0_ns);
        }
    }
    let rules = if realtime {
        Rules::Realtime(Limits::for_vehicle(&config.vehicle()))
    } else {
        Rules::Lockstep
    };
    let recorder = Recorder::start(
        run_id,
        dir,
        (rates, rules),
        (config.attitude.eps, t0_ns),
        RecorderOptions {
            mcap: config.recorder.mcap,
            // Lockstep holds the samples: formatting them mid-flight stalls the handoffs.
            hold_bytes: if realtime {
                0
            } else {
                config.recorder.lockstep_buffer_bytes()
            },
            far_sources: far
                .iter()
                .fold(0, |bits, p| bits | 1 << crate::events::source_of(p)),
            drain_every: Duration::from_millis(config.recorder.drain_ms),
        },
    )?;
    let mut keeper = Keeper::new(run_id, realtime, config)?;
    let launch = Launch {
        dir,
        run_id,
        mode: opts.mode,
        t0_ns,
        duration_s: opts.duration_s,
        far: far.join(","),
        announce_origin,
    };
    let mut procs = Vec::new();
    for name in local_processes(opts, config)? {
        // Created here, owner-only, before the process that beats it exists.
        let heartbeat = match Heartbeat::open_or_create(run_id, name) {
            Ok(h) => h,
            Err(e) => {
                stop_all(&mut procs);
                let _ = recorder.finish();
                return Err(CommandError::Failed(format!("supervisor: {e}")));
            }
        };
        match launch.spawn(name, 0) {
            Ok(child) => procs.push(Proc::new(name, child, heartbeat)),
            Err(e) => {
                stop_all(&mut procs);
                let _ = recorder.finish();
                return Err(e);
            }
        }
    }
    phases.start = started.elapsed().as_secs_f64();
    let flight = watch(config, opts, &launch, &mut procs, &mut keeper, &recorder);
    phases.flight = flight.wall_s;
    let started = Instant::now();
    stop_all(&mut procs);
    drop(keeper);
    let recorded = recorder.finish()?;
    phases.stop = started.elapsed().as_secs_f64();
    let mut report = |ended: Ended| {
        write_report(
            config,
            opts,
            run_id,
            dir,
            &procs,
            &recorded,
            &flight,
            t0_ns,
            ended,
            (&preflight, &mut nominal),
            phases,
        )
    };
    // What can be written is written; what cannot is said.
    let or_said = |r: Result<Written, CommandError>| {
        r.map_or_else(|e| format!("  summary.json not written: {e}\n"), |w| w.text)
    };
    match flight.outcome {
        Err(e) => Err(e),
        Ok(Ending::Flew) => match early_end(config, opts.duration_s, &recorded) {
            // A plant that exits 0 before its last tick (a stray SIGTERM, a bug) did not fly
            // the flight: the run fails, with what was flown written.
            Some(why) => {
                let written = or_said(report(Ended::default()));
                Err(CommandError::Failed(format!("{why}\n{written}")))
            }
            None => {
                let written = report(Ended::default())?;
                match written.over_budget {
                    Some(why) => Err(CommandError::Failed(format!("{}{why}", written.text))),
                    None => Ok(written.text),
                }
            }
        },
        Ok(Ending::Diverged) => {
            let (message, block) = divergence_of(&recorded, &rates, dir);
            let report = or_said(report(Ended {
                diverged: Some(block),
                crashed: None,
            }));
            Err(CommandError::Diverged { message, report })
        }
        Ok(Ending::Crashed) => {
            let (message, block) =
                crash_of(&recorded, &rates, config.ground.touchdown_speed_m_s, dir);
            let report = or_said(report(Ended {
                diverged: None,
                crashed: Some(block),
            }));
            Err(CommandError::Crashed { message, report })
        }
    }
}

/// Why a plant that exited with status 0 did not fly the whole flight: its last truth row is
/// short of the last row of `duration_s` (`None`: it flew to the end).
fn early_end(config: &Config, duration_s: f64, recorded: &RecorderStats) -> Option<String> {
    let rates = config.rates();
    let last_tick = (duration_s * f64::from(rates.physics_hz)).round() as u64;
    let every = rates.divisor(rates.log_hz);
    let expected = last_tick / every * every;
    let flown = recorded.last_truth.map(|t| t.header.tick);
    (flown.is_none_or(|t| t < expected)).then(|| {
        format!(
            "uav-plant exited with status 0 before the end of the flight: its last truth row \
             is tick {} of {expected} (t = {:.3} s of {duration_s} s)",
            flown.map_or("none".to_string(), |t| t.to_string()),
            flown.map_or(0.0, |t| rates.tick_time_s(t)),
        )
    })
}

/// What [`write_report`] wrote: the terminal text, and why the run fails its deadline-miss
/// budget, if it does.
struct Written {
    text: String,
    over_budget: Option<String>,
}

/// The run's report after the flight: the nominal flight and the faults
/// measured against it, `summary.json` (with `diverged` and `crashed`: null
/// or where the flight ended, and the verdict), latency, plots (unless `[report] plots` is
/// off); returns the terminal text.
#[allow(clippy::too_many_arguments)]
fn write_report(
    config: &Config,
    opts: &RunOptions,
    run_id: &str,
    dir: &Path,
    procs: &[Proc],
    recorded: &RecorderStats,
    flight: &Flight,
    t0_ns: u64,
    ended: Ended,
    (preflight, nominal): (&crate::tools::certify::Preflight, &mut nominal::Nominal),
    phases: Phases,
) -> Result<Written, CommandError> {
    let started = Instant::now();
    std::thread::scope(|s| {
        // The latency report and its charts need only the processes' histograms: drawn
        // beside the read of the truth and the rest of the nominal flight.
        let latency = s.spawn(|| latency_report((config, opts, dir), procs, t0_ns, preflight));
        let truth = TruthRow::read_all(&dir.join("truth.csv"))
            .map_err(|e| CommandError::Failed(e.to_string()))?;
        // The nominal as far as the flight went, by tick (a plant resumed at its saved tick
        // flies fewer simulated seconds than the wall clock saw).
        let last_tick = truth.iter().map(|r| r.tick).max().unwrap_or(0);
        let nominal = nominal.up_to(last_tick);
        let analysis = faults::analyse(&recorded.events, &truth, nominal, t0_ns);
        let deviation_csv = write_deviation(dir, &truth, nominal)?;
        let latency = latency
            .join()
            .unwrap_or_else(|panic| std::panic::resume_unwind(panic))?;
        // The deviation chart is drawn beside the rest of the report.
        let kills = analysis.faults.clone();
        let deviation_plots = config
            .report
            .plots
            .then(|| s.spawn(move || deviation_plots(dir, &deviation_csv, &kills)));
        let mut written = write_summary(
            (config, opts, run_id, dir),
            (recorded, flight, t0_ns),
            ended,
            latency,
            &analysis,
            &truth,
        )?;
        if let Some(drawn) = deviation_plots {
            written.plots.extend(
                drawn
                    .join()
                    .unwrap_or_else(|panic| std::panic::resume_unwind(panic))?,
            );
        }
        written.summary.phases_s = Phases {
            report: started.elapsed().as_secs_f64(),
            ..phases
        };
        written.finish(config, preflight, dir)
    })
}

/// What the processes' files give the report: their `summary.json` entries (their instances
/// merged), every histogram merged into `latency.md` and the summary's block, the delays
/// against the stability margins, and the latency charts.
struct LatencyReport {
    processes: Vec<run_files::ProcessSummary>,
    block: run_files::LatencyBlock,
    delay_margins: Vec<run_files::DelayMarginVerdict>,
    plots: Vec<PathBuf>,
}

fn latency_report(
    (config, opts, dir): (&Config, &RunOptions, &Path),
    procs: &[Proc],
    t0_ns: u64,
    preflight: &crate::tools::certify::Preflight,
) -> Result<LatencyReport, CommandError> {
    let processes = summary::process_summaries(config, opts, dir, procs, t0_ns)?;
    let block = uav_report::latency::merge_run(dir).map_err(io_context(format!(
        "cannot merge the latency reports in {}",
        dir.display()
    )))?;
    let delay_margins = verdict::delay_margins(dir, preflight);
    let plots = if config.report.plots {
        uav_report::plots::latency_plots(dir).map_err(io_context("cannot draw the plots"))?
    } else {
        Vec::new()
    };
    Ok(LatencyReport {
        processes,
        block,
        delay_margins,
        plots,
    })
}

/// The summary, `latency.md` completed and the flight's plots of [`write_report`], with the
/// plots' names still to complete.
fn write_summary(
    (config, opts, run_id, dir): (&Config, &RunOptions, &str, &Path),
    (recorded, flight, t0_ns): (&RecorderStats, &Flight, u64),
    ended: Ended,
    latency: LatencyReport,
    analysis: &faults::Analysis,
    truth: &[TruthRow],
) -> Result<Unfinished, CommandError> {
    let mut summary = summary::summary(
        config,
        opts,
        run_id,
        latency.processes,
        recorded,
        flight.wall_s,
        flight.restarts,
        analysis,
        t0_ns,
    );
    summary.diverged = ended.diverged;
    summary.crashed = ended.crashed;
    summary.latency = latency.block;
    let md = dir.join("latency.md");
    let mut text = std::fs::read_to_string(&md).unwrap_or_default();
    text.push_str(&verdict::delay_margin_markdown(
        &latency.delay_margins,
        config.attitude.eps,
    ));
    text.push_str(&summary::instances_markdown(&summary.processes));
    std::fs::write(&md, text).map_err(io_context(format!("cannot write {}", md.display())))?;
    let marks = flight_marks(&summary.faults, &summary.freezes, truth, t0_ns);
    let mut plots = latency.plots;
    if config.report.plots {
        plots.extend(
            uav_report::plots::flight_plots(
                dir,
                &uav_report::plots::Flight::of_truth(truth),
                &marks,
            )
            .map_err(io_context("cannot draw the plots"))?,
        );
    }
    Ok(Unfinished {
        summary,
        plots,
        delay_margins: latency.delay_margins,
    })
}

/// The report but for the plots' names in the summary and its verdict.
struct Unfinished {
    summary: run_files::Summary,
    plots: Vec<PathBuf>,
    delay_margins: Vec<run_files::DelayMarginVerdict>,
}

impl Unfinished {
    /// Names the plots, gives the verdict and writes `summary.json`.
    fn finish(
        self,
        config: &Config,
        preflight: &crate::tools::certify::Preflight,
        dir: &Path,
    ) -> Result<Written, CommandError> {
        let mut summary = self.summary;
        summary.plots = self
            .plots
            .iter()
            .map(|p| {
                p.file_name()
                    .map(|n| n.to_string_lossy().to_string())
                    .unwrap_or_default()
            })
            .collect();
        summary.verdict = verdict::of(&summary, config, preflight);
        summary.verdict.stability.delay_margins = self.delay_margins;
        let path = run_files::summary_path(dir);
        run_files::write_json(&path, &summary)
            .map_err(io_context(format!("cannot write {}", path.display())))?;
        let over_budget = (summary.verdict.deadlines_within_budget == Some(false)).then(|| {
            format!(
                "uav-stack: a loop missed more than [verdict] deadline_miss_budget_percent = {} % \
                 of its releases\n",
                config.verdict.deadline_miss_budget_percent
            )
        });
        Ok(Written {
            text: summary::summary_text(&summary, dir),
            over_budget,
        })
    }
}

/// `deviation.csv`: each truth row against the nominal row of its tick. Returns its path.
fn write_deviation(
    dir: &Path,
    truth: &[TruthRow],
    nominal: &[nominal::Pose],
) -> Result<PathBuf, CommandError> {
    let run: Vec<nominal::Pose> = truth.iter().map(nominal::Pose::of_truth).collect();
    let mut text = format!("{}\n", run_files::DEVIATION_COLUMNS);
    for (row, dev) in truth.iter().zip(nominal::deviations(&run, nominal)) {
        if let Some(d) = dev {
            text.push_str(&format!(
                "{:e},{},{:e},{:e}\n",
                row.t_s, row.tick, d.pos_m, d.tilt_deg
            ));
        }
    }
    let csv = dir.join("deviation.csv");
    std::fs::write(&csv, text).map_err(io_context(format!("cannot write {}", csv.display())))?;
    Ok(csv)
}

/// The plot of `deviation.csv` with the kills marked; returns the plots written.
fn deviation_plots(
    dir: &Path,
    csv: &Path,
    faults: &[run_files::FaultReport],
) -> Result<Vec<PathBuf>, CommandError> {
    let kills: Vec<(f64, String)> = faults
        .iter()
        .map(|f| (f.kill_sim_s, f.process.clone()))
        .collect();
    let mut out = Vec::new();
    for ext in ["png", "svg"] {
        let p = dir.join(format!("deviation.{ext}"));
        uav_report::plots::deviation_plot(csv, &kills, &p)
            .map_err(io_context(format!("cannot draw {}", p.display())))?;
        out.push(p);
    }
    Ok(out)
}

/// The faults marked on `flight.png`: each kill, exit or watchdog kill at its simulated time,
/// and each freeze at the simulated time of the last truth row sampled before it.
fn flight_marks(
    faults: &[run_files::FaultReport],
    freezes: &[run_files::Freeze],
    truth: &[TruthRow],
    t0_ns: u64,
) -> Vec<uav_report::plots::FlightMark> {
    use run_files::FaultKind;
    use uav_report::plots::FlightMark;
    let mut marks: Vec<FlightMark> = faults
        .iter()
        .filter(|f| f.kill_sim_s.is_finite())
        .map(|f| {
            let what = match (f.kind, f.external) {
                (FaultKind::Signal, false) => "kill",
                (FaultKind::Signal, true) => "killed",
                (FaultKind::Exit, _) => "exit",
                (FaultKind::Hang, _) => "hang",
            };
            FlightMark {
                t_s: f.kill_sim_s,
                label: format!("{what} {}", f.process),
            }
        })
        .collect();
    for f in freezes {
        let at_ns = t0_ns + (f.at_s * 1e9) as u64;
        if let Some(row) = truth.iter().rev().find(|r| r.sample_ns <= at_ns) {
            marks.push(FlightMark {
                t_s: row.t_s,
                label: format!("freeze {}", f.process),
            });
        }
    }
    marks.sort_by(|a, b| a.t_s.total_cmp(&b.t_s));
    marks
}

/// The monitoring loop: sends the scheduled kills, sees processes exit,
/// restarts them under the restart policy, shows the live status, and ends
/// when the plant finishes (or on a failure, a signal or the time bound).
fn watch(
    config: &Config,
    opts: &RunOptions,
    launch: &Launch,
    procs: &mut [Proc],
    keeper: &mut Keeper,
    recorder: &Recorder,
) -> Flight {
    let started = Instant::now();
    let timeout = Duration::from_secs_f64(opts.timeout_s.unwrap_or(30.0 + 10.0 * opts.duration_s));
    let live = opts.mode == Mode::Realtime && std::io::stderr().is_terminal();
    let scenario = config.scenario();
    let policy = &config.supervisor;
    let restart_on = policy.restart && opts.mode == Mode::Realtime;
    let mut kills: std::collections::VecDeque<faults::Kill> = opts.kills.iter().cloned().collect();
    let mut freezes: std::collections::VecDeque<faults::Freeze> =
        opts.freezes.iter().cloned().collect();
    // Frozen processes to let go on: (wall time s, name, pid frozen).
    let mut thaws: Vec<(f64, &'static str, u32)> = Vec::new();
    let hang_timeout =
        |name: &str| Duration::from_secs_f64(config.supervisor.hang_timeout_ms(name) * 1e-3);
    let (mut prev, mut prev_at) = (recorder.stats(), Instant::now());
    let mut restarts = 0;
    let mut announced: Option<Instant> = None;
    let outcome = loop {
        std::thread::sleep(Duration::from_millis(5));
        if launch.announce_origin
            && announced.is_none_or(|at| at.elapsed() >= ORIGIN_ANNOUNCE_PERIOD)
            && let Some(ahead) = launch.t0_ns.checked_sub(now_ns())
        {
            keeper.emit(
                event::TIME_ORIGIN,
                event::SOURCE_SUPERVISOR,
                ahead as f64 * 1e-6,
            );
            announced = Some(Instant::now());
        }
        if stop_requested() {
            break Err(CommandError::Failed("stopped by a signal".into()));
        }
        if started.elapsed() > timeout {
            break Err(CommandError::Failed(format!(
                "the run did not finish within {:.0} s",
                timeout.as_secs_f64()
            )));
        }
        let t_s = (now_ns() as f64 - launch.t0_ns as f64) * 1e-9;
        let due = |at_s: f64| at_s <= t_s;
        let primaries = if kills.front().is_some_and(|k| due(k.at_s))
            || freezes.front().is_some_and(|f| due(f.at_s))
        {
            recorder.stats().primaries
        } else {
            [event::SOURCE_POSITION, event::SOURCE_ATTITUDE]
        };
        while kills.front().is_some_and(|k| k.at_s <= t_s) {
            let k = kills.pop_front().expect("a due kill");
            let name = faults::resolve(&k.process, primaries);
            if let Some(p) = procs
                .iter_mut()
                .find(|p| p.name == name && p.exited.is_none())
            {
                signal(p, libc::SIGKILL);
                keeper.emit(event::KILL_SENT, p.source(), f64::from(p.child.id()));
            }
        }
        while freezes.front().is_some_and(|f| f.at_s <= t_s) {
            let f = freezes.pop_front().expect("a due freeze");
            let name = faults::resolve(&f.process, primaries);
            if let Some(p) = procs
                .iter_mut()
                .find(|p| p.name == name && p.exited.is_none())
            {
                signal(p, libc::SIGSTOP);
                keeper.emit(event::FREEZE_SENT, p.source(), f.duration_s * 1e3);
                thaws.push((f.at_s + f.duration_s, p.name, p.child.id()));
            }
        }
        thaws.retain(|&(at_s, name, pid)| {
            if at_s > t_s {
                return true;
            }
            // Only the incarnation we froze, if the watchdog has not killed it meanwhile.
            if let Some(p) = procs
                .iter()
                .find(|p| p.name == name && p.exited.is_none() && p.child.id() == pid)
            {
                signal(p, libc::SIGCONT);
                keeper.emit(event::THAW_SENT, p.source(), f64::from(pid));
            }
            false
        });
        let now = Instant::now();
        for p in procs.iter_mut() {
            if let Pulse::Hung(quiet) = p.pulse(now, hang_timeout(p.name)) {
                let quiet_ms = ns_to_ms(quiet.as_nanos() as u64);
                keeper.emit(event::HANG_DETECTED, p.source(), quiet_ms);
                signal(p, libc::SIGKILL);
                // judged once: the exit follows
                p.beat.1 = None;
                p.hung_ms = Some(quiet_ms);
            }
        }
        let mut failed = None;
        let mut ended = None;
        for p in procs.iter_mut() {
            if p.exited.is_none()
                && let Ok(Some(st)) = p.child.try_wait()
            {
                p.exited = Some(st);
                p.exit_seen_ns.insert(p.instance, now_ns());
                if let Some(e) = ending_of(p.name, st) {
                    // The flight is over (flown, diverged, crashed), not the plant: no restart.
                    ended = Some(e);
                    continue;
                }
                // the status, or minus the signal
                let how = st.code().or(st.signal().map(|s| -s)).unwrap_or(i32::MIN);
                keeper.emit(event::PROCESS_EXITED, p.source(), f64::from(how));
                let window = Duration::from_secs_f64(policy.restart_window_s);
                p.restarts.retain(|t| t.elapsed() <= window);
                if !restart_on {
                    failed = Some(format!(
                        "uav-{} stopped ({}): {}",
                        p.name,
                        p.ending(st),
                        last_log_line(launch.dir, p.name)
                    ));
                } else if p.restarts.len() >= policy.max_restarts as usize {
                    failed = Some(format!(
                        "uav-{} died {} times within {} s (supervisor.max_restarts = {}): giving up; last: {}",
                        p.name,
                        p.restarts.len() + 1,
                        policy.restart_window_s,
                        policy.max_restarts,
                        p.ending(st)
                    ));
                } else {
                    p.restart_at = Some(
                        Instant::now() + Duration::from_secs_f64(policy.restart_backoff_ms * 1e-3),
                    );
                }
            }
            if p.restart_at.is_some_and(|t| Instant::now() >= t) {
                let cleaned = ipc::cleanup_dead_nodes(launch.run_id).unwrap_or(0);
                keeper.emit(event::DEAD_NODE_CLEANED, p.source(), cleaned as f64);
                if let Err(e) = keeper.refresh_store(p.name) {
                    failed = Some(format!("cannot keep the state of uav-{}: {e}", p.name));
                    continue;
                }
                match launch.spawn(p.name, p.instance + 1) {
                    Ok(child) => {
                        keeper.emit(event::RESTARTED, p.source(), f64::from(child.id()));
                        p.started(child);
                        p.restarts.push(Instant::now());
                        restarts += 1;
                    }
                    Err(e) => failed = Some(e.to_string()),
                }
            }
        }
        // Without a local plant (`--only`), its end comes over the link as its event.
        if ended.is_none() && !procs.iter().any(|p| p.name == "plant") {
            ended = recorder.stats().flight_end.map(|kind| match kind {
                event::DIVERGED => Ending::Diverged,
                event::CRASHED => Ending::Crashed,
                _ => Ending::Flew,
            });
        }
        // A divergence or crash is the flight's end even if another process failed meanwhile.
        if let Some(e @ (Ending::Diverged | Ending::Crashed)) = ended {
            break Ok(e);
        }
        if let Some(why) = failed {
            break Err(CommandError::Failed(why));
        }
        if let Some(e) = ended {
            break Ok(e);
        }
        if live && prev_at.elapsed() >= Duration::from_millis(500) {
            let now = recorder.stats();
            let line = status_line(&now, &prev, prev_at.elapsed().as_secs_f64(), &scenario);
            eprint!("\r{line}");
            let _ = std::io::stderr().flush();
            (prev, prev_at) = (now, Instant::now());
        }
    };
    if live {
        eprintln!();
    }
    Flight {
        outcome,
        wall_s: started.elapsed().as_secs_f64(),
        restarts,
    }
}

/// `uav-stack clean`: removes what dead runs of this user left (runs whose lock is free and
/// with no live node), or one run's. Returns what it did.
pub fn clean(run_id: Option<&str>) -> Result<String, CommandError> {
    if let Some(id) = run_id {
        ipc::validate_run_id(id).map_err(|e| CommandError::Failed(e.to_string()))?;
    }
    let candidates = match run_id {
        Some(id) => vec![id.to_string()],
        None => run_root::runs_of_user(),
    };
    let mut out = String::new();
    for id in candidates {
        let cleaned = run_root::clean_dead_runs(Some(&id), has_live_node);
        if cleaned.runs.is_empty() && run_root::runs_of_user().contains(&id) {
            out.push_str(&format!("run {id}: still running, left alone\n"));
        } else if !cleaned.runs.is_empty() {
            out.push_str(&format!(
                "run {id}: removed ({} shared memory objects)\n",
                cleaned.shm_objects
            ));
        }
    }
    if out.is_empty() {
        out.push_str("nothing to clean\n");
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use std::os::unix::process::ExitStatusExt;

    use super::*;

    #[test]
    fn the_common_period_is_the_least_common_multiple_of_every_loops() {
        let r = |physics_hz, imu_hz, camera_hz, position_hz, attitude_hz| uav_math::sim::Rates {
            physics_hz,
            imu_hz,
            camera_hz,
            position_hz,
            attitude_hz,
            ..Config::default().rates()
        };
        // the defaults: 4 kHz, 1 kHz, 50 Hz: the position loop's 20 ms
        assert_eq!(common_period_ns(&Config::default().rates()), 20_000_000);
        // 25 ms and 2 ms: 50 ms
        assert_eq!(common_period_ns(&r(4000, 1000, 40, 40, 500)), 50_000_000);
        // 30 Hz and 20 Hz of 600 Hz physics: 20 and 30 steps, lcm 60 steps = 100 ms (not the
        // lcm of 33 333 333 ns and 50 000 000 ns)
        assert_eq!(common_period_ns(&r(600, 600, 30, 20, 600)), 100_000_000);
    }

    fn exited(code: i32) -> ExitStatus {
        ExitStatus::from_raw(code << 8)
    }

    #[test]
    fn the_plants_crash_ends_the_flight_like_its_divergence_and_no_other_exit_does() {
        assert_eq!(ending_of("plant", exited(0)), Some(Ending::Flew));
        assert_eq!(ending_of("plant", exited(3)), Some(Ending::Diverged));
        assert_eq!(ending_of("plant", exited(4)), Some(Ending::Crashed));
        // A failure or a SIGKILL is a death the restart policy handles.
        assert_eq!(ending_of("plant", exited(1)), None);
        assert_eq!(
            ending_of("plant", ExitStatus::from_raw(libc::SIGKILL)),
            None
        );
        for name in ["position", "attitude"] {
            for code in [0, 3, 4] {
                assert_eq!(ending_of(name, exited(code)), None, "{name} {code}");
            }
        }
    }

    fn recorded(events: Vec<uav_msgs::Event>) -> RecorderStats {
        RecorderStats {
            counts: Default::default(),
            last_truth: None,
            max_tilt_deg: 0.0,
            thrust_min_n: 0.0,
            thrust_max_n: 0.0,
            events,
            primaries: [event::SOURCE_POSITION, event::SOURCE_ATTITUDE],
            consumer_primaries: Default::default(),
            flight_end: None,
        }
    }

    #[test]
    fn only_names_the_processes_of_one_half_and_refuses_what_is_not_one() {
        let single = Config::default();
        assert_eq!(only_processes("plant", &single).unwrap(), ["plant"]);
        assert_eq!(
            only_processes("controllers", &single).unwrap(),
            ["position", "attitude"]
        );
        // In start order, whatever order they are given in.
        assert_eq!(
            only_processes("attitude,position", &single).unwrap(),
            ["position", "attitude"]
        );
        let mut hot = Config::default();
        hot.redundancy.attitude = uav_config::Redundancy::HotStandby;
        assert_eq!(
            only_processes("controllers", &hot).unwrap(),
            ["position", "attitude", "attitude-b"]
        );
        for (bad, why) in [
            ("attitude-b", "`attitude-b` is not one of them"),
            ("position,position", "`position` is given twice"),
            (
                "position,",
                "give `plant`, `controllers` or a comma-separated list",
            ),
            ("", "give `plant`, `controllers` or a comma-separated list"),
        ] {
            let e = only_processes(bad, &single).unwrap_err();
            assert!(e.contains(why), "{bad}: {e}");
            assert!(e.contains("position, attitude, plant"), "{e}");
        }
    }

    #[test]
    fn a_crash_is_where_and_how_fast_the_plants_event_says_else_its_last_line() {
        let rates = Config::default().rates();
        let crash = uav_msgs::Event {
            header: uav_msgs::Header {
                tick: 49_380,
                ..Default::default()
            },
            kind: event::CRASHED,
            source: event::SOURCE_PLANT,
            value: 3.25,
            ..Default::default()
        };
        // A landing is not a crash.
        let landed = uav_msgs::Event {
            kind: event::LANDED,
            value: 0.4,
            ..crash
        };
        let dir = uav_runtime::scratch_path("crash");
        uav_runtime::make_dir(&dir).unwrap();
        let (message, block) = crash_of(&recorded(vec![landed, crash]), &rates, 1.0, &dir);
        let at = block.at.expect("from the event");
        assert_eq!(at.tick, 49_380);
        assert_eq!(at.t_s, rates.tick_time_s(49_380));
        assert_eq!(at.speed_m_s, 3.25);
        assert_eq!(
            message,
            "crashed at t = 12.3450 s: touched the ground descending at 3.250 m/s \
             (ground.touchdown_speed_m_s = 1)"
        );
        assert_eq!(block.message, message);
        // The event lost: the plant's last line, and no numbers.
        std::fs::write(
            dir.join("plant.log"),
            "started\nplant: crashed (its own words)\n\n",
        )
        .unwrap();
        let (message, block) = crash_of(&recorded(vec![landed]), &rates, 1.0, &dir);
        assert_eq!(message, "plant: crashed (its own words)");
        assert_eq!(block.at, None);
        let _ = std::fs::remove_dir_all(&dir);
        // summary.json's block: the message and the event's numbers side by side, or null.
        let json = serde_json::to_value(Crashed {
            message: "m".into(),
            at: Some(at),
        })
        .unwrap();
        assert_eq!(
            json,
            serde_json::json!({"message": "m", "t_s": at.t_s, "tick": 49_380, "speed_m_s": 3.25})
        );
        let back: Crashed = serde_json::from_value(json).unwrap();
        assert_eq!(back.at, Some(at));
        assert_eq!(
            CommandError::Crashed {
                message,
                report: String::new()
            }
            .exit_code(),
            4
        );
    }
}
