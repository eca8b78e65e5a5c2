//! `uav-stack run`: starts the plant, the position loop and the attitude
//! loop as three processes of one run (one configuration, one run id, one
//! time origin), records the flight, stops them after the duration, and
//! writes the run directory: the configuration, the flight log CSVs, each
//! process's log and statistics, and `summary.json`.

use std::fs::File;
use std::io::{IsTerminal, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use serde_json::json;
use uav_runtime::clock::now_ns;
use uav_runtime::config::Config;
use uav_runtime::ipc::{self, NodeLiveness};
use uav_runtime::shutdown::{PARENT_PID_ENV, install_stop_handler, stop_requested};

use crate::exit::{CommandError, io_context};
use crate::process::{Mode, ProcessStats};
use crate::recorder::{Recorder, RecorderStats, position_error_m};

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
}

/// The three processes, in start order.
pub const PROCESSES: [&str; 3] = ["position", "attitude", "plant"];

/// A started child process.
struct Proc {
    name: &'static str,
    child: Child,
    exited: Option<ExitStatus>,
}

/// Environment variable naming another directory to take the process
/// binaries from (tests use it to start a process that fails).
pub const BIN_DIR_ENV: &str = "UAV_RT_BIN_DIR";

/// Where the process binaries are: next to this one, or in `$UAV_RT_BIN_DIR`.
fn binary(name: &str) -> Result<PathBuf, CommandError> {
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

/// A run id unique on this machine: pid and time, within iceoryx2's limit.
fn new_run_id() -> String {
    let t = now_ns() / 1_000_000;
    format!("r{}x{:x}", std::process::id(), t & 0xff_ffff)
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

/// Refuses a run id that a live stack uses; cleans what a dead one left.
fn claim_run_id(run_id: &str) -> Result<(), CommandError> {
    ipc::validate_run_id(run_id).map_err(|e| CommandError::Failed(e.to_string()))?;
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
        return Err(CommandError::Failed(format!(
            "a stack with run id `{run_id}` is already running: {}",
            alive.join(", ")
        )));
    }
    let _ = ipc::cleanup_dead_nodes(run_id);
    ipc::teardown(run_id);
    Ok(())
}

fn spawn(
    name: &'static str,
    dir: &Path,
    run_id: &str,
    mode: Mode,
    t0_ns: u64,
    duration_s: f64,
) -> Result<Proc, CommandError> {
    let log_path = dir.join(format!("{name}.log"));
    let log = File::create(&log_path)
        .map_err(io_context(format!("cannot create {}", log_path.display())))?;
    let mut cmd = Command::new(binary(name)?);
    cmd.arg("--config")
        .arg(dir.join("config.toml"))
        .args([
            "--run-id",
            run_id,
            "--mode",
            if mode == Mode::Lockstep {
                "lockstep"
            } else {
                "realtime"
            },
        ])
        .args(["--t0-ns", &t0_ns.to_string()])
        .arg("--out")
        .arg(dir)
        .env(PARENT_PID_ENV, std::process::id().to_string())
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(log);
    if name == "plant" {
        cmd.args(["--duration", &duration_s.to_string()]);
    }
    let child = cmd
        .spawn()
        .map_err(io_context(format!("cannot start uav-{name}")))?;
    Ok(Proc {
        name,
        child,
        exited: None,
    })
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

/// SIGTERM, then SIGKILL after a grace period.
fn stop_all(procs: &mut [Proc]) {
    procs.iter().for_each(|p| signal(p, libc::SIGTERM));
    let deadline = Instant::now() + Duration::from_secs(3);
    for p in procs.iter_mut() {
        while p.exited.is_none() {
            match p.child.try_wait() {
                Ok(Some(st)) => p.exited = Some(st),
                Ok(None) if Instant::now() < deadline => {
                    std::thread::sleep(Duration::from_millis(10))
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
    rates_hz: (f64, f64, f64),
) -> String {
    let Some(t) = stats.last_truth else {
        return "waiting for the first sample".into();
    };
    let tick_rate = prev
        .last_truth
        .map_or(0.0, |p| (t.header.tick - p.header.tick) as f64 / dt_s);
    let tilt = uav_math::so3::tilt_deg(&uav_math::so3::from_row_major(&t.r));
    let _ = rates_hz;
    format!(
        "t {:6.2} s | error {:.4} m | tilt {:5.2} deg | plant {:6.0} Hz | position {:5.1} Hz | attitude {:6.1} Hz",
        t.t_s,
        position_error_m(&t),
        tilt,
        tick_rate,
        (stats.setpoint_rows - prev.setpoint_rows) as f64 / dt_s,
        (stats.actuator_rows - prev.actuator_rows) as f64 / dt_s,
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
    let run_id = opts.run_id.clone().unwrap_or_else(new_run_id);
    claim_run_id(&run_id)?;
    let dir = opts
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from("runs").join(format!("{}-{run_id}", timestamp())));
    std::fs::create_dir_all(&dir)
        .map_err(io_context(format!("cannot create {}", dir.display())))?;
    std::fs::write(dir.join("config.toml"), config.to_toml())
        .map_err(io_context("cannot write config.toml"))?;
    install_stop_handler();

    let result = fly(&config, opts, &run_id, &dir);
    // Whatever happened, leave nothing of the run behind.
    let _ = ipc::cleanup_dead_nodes(&run_id);
    ipc::teardown(&run_id);
    let left = ipc::leftovers(&run_id);
    let mut text = result?;
    if !left.is_empty() {
        text.push_str(&format!("warning: left behind: {}\n", left.join(", ")));
    }
    Ok(text)
}

fn fly(
    config: &Config,
    opts: &RunOptions,
    run_id: &str,
    dir: &Path,
) -> Result<String, CommandError> {
    let rates = config.rates();
    let recorder =
        Recorder::start(run_id, dir, rates, config.attitude.eps).map_err(CommandError::Failed)?;
    let t0_ns = now_ns() + 300_000_000;
    let mut procs = Vec::new();
    for name in PROCESSES {
        match spawn(name, dir, run_id, opts.mode, t0_ns, opts.duration_s) {
            Ok(p) => procs.push(p),
            Err(e) => {
                stop_all(&mut procs);
                let _ = recorder.finish();
                return Err(e);
            }
        }
    }
    let started = Instant::now();
    let timeout = Duration::from_secs_f64(opts.timeout_s.unwrap_or(30.0 + 10.0 * opts.duration_s));
    let live = opts.mode == Mode::Realtime && std::io::stderr().is_terminal();
    let (mut prev, mut prev_at) = (recorder.stats(), Instant::now());
    let outcome: Result<(), CommandError> = loop {
        std::thread::sleep(Duration::from_millis(20));
        if stop_requested() {
            break Err(CommandError::Failed("stopped by a signal".into()));
        }
        if started.elapsed() > timeout {
            break Err(CommandError::Failed(format!(
                "the run did not finish within {:.0} s",
                timeout.as_secs_f64()
            )));
        }
        let mut failed = None;
        let mut plant_done = false;
        for p in procs.iter_mut() {
            if p.exited.is_none()
                && let Ok(Some(st)) = p.child.try_wait()
            {
                p.exited = Some(st);
            }
            match p.exited {
                Some(st) if st.success() && p.name == "plant" => plant_done = true,
                Some(st) => {
                    failed.get_or_insert_with(|| {
                        format!(
                            "uav-{} stopped ({st}): {}",
                            p.name,
                            last_log_line(dir, p.name)
                        )
                    });
                }
                None => {}
            }
        }
        if let Some(why) = failed {
            break Err(CommandError::Failed(why));
        }
        if plant_done {
            break Ok(());
        }
        if live && prev_at.elapsed() >= Duration::from_millis(500) {
            let now = recorder.stats();
            let line = status_line(
                &now,
                &prev,
                prev_at.elapsed().as_secs_f64(),
                (0.0, 0.0, 0.0),
            );
            eprint!("\r{line}");
            let _ = std::io::stderr().flush();
            (prev, prev_at) = (now, Instant::now());
        }
    };
    if live {
        eprintln!();
    }
    let wall_s = started.elapsed().as_secs_f64();
    stop_all(&mut procs);
    let recorded = recorder.finish().map_err(CommandError::Failed)?;
    outcome?;
    let summary = summary_json(config, opts, run_id, dir, &procs, &recorded, wall_s)?;
    let path = dir.join("summary.json");
    std::fs::write(&path, format!("{summary:#}\n"))
        .map_err(io_context(format!("cannot write {}", path.display())))?;
    Ok(summary_text(&summary, dir))
}

fn summary_json(
    config: &Config,
    opts: &RunOptions,
    run_id: &str,
    dir: &Path,
    procs: &[Proc],
    rec: &RecorderStats,
    wall_s: f64,
) -> Result<serde_json::Value, CommandError> {
    let last = rec
        .last_truth
        .ok_or_else(|| CommandError::Failed("the recorder received no truth sample".into()))?;
    let mut processes = Vec::new();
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
            "published": stats.published,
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

fn summary_text(s: &serde_json::Value, dir: &Path) -> String {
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
    out.push_str(&format!("run directory: {}\n", dir.display()));
    out
}

/// `uav-stack clean`: removes what crashed runs left (runs with no live
/// node), or one run's. Returns what it did.
pub fn clean(run_id: Option<&str>) -> Result<String, CommandError> {
    let ids: Vec<String> = match run_id {
        Some(id) => vec![id.to_string()],
        None => ipc::runs_on_machine(),
    };
    let mut out = String::new();
    for id in ids {
        let alive = ipc::list_nodes(&id)
            .map(|n| n.iter().any(|n| n.liveness == NodeLiveness::Alive))
            .unwrap_or(false);
        if alive {
            out.push_str(&format!("run {id}: still running, left alone\n"));
            continue;
        }
        let _ = ipc::cleanup_dead_nodes(&id);
        let removed = ipc::teardown(&id);
        out.push_str(&format!(
            "run {id}: removed ({removed} shared memory objects)\n"
        ));
    }
    if out.is_empty() {
        out.push_str("nothing to clean\n");
    }
    Ok(out)
}
