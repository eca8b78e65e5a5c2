//! The stack on anyone's machine: as an ordinary user (real-time steps refused in one line, the
//! flight unharmed), beside another user's stack with the same run id, with a planted iceoryx2
//! root, and after a SIGKILLed supervisor (the next run cleans up, a live run is left alone).
//!
//! Run as root, the tests create the users they need; run as an ordinary user, they fly as that
//! user, and the tests that need a second user say so in their name (`..._needs_root`) and in
//! their output when skipped. The tests of this file run one at a time (they clean the user's
//! dead runs, which would race with each other).

mod common;

use std::os::unix::fs::{MetadataExt, PermissionsExt};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::{Mutex, MutexGuard};
use std::time::{Duration, Instant};

use common::*;
use uav_runtime::rt::{Allowance, fifo_refusal};
use uav_runtime::run_root::{self, RunLock};

static ONE_AT_A_TIME: Mutex<()> = Mutex::new(());

fn serial() -> MutexGuard<'static, ()> {
    ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner())
}

fn is_root() -> bool {
    // SAFETY: getuid has no preconditions.
    unsafe { libc::getuid() == 0 }
}

/// Says that a test was skipped and why, in the test's output.
fn skipped(test: &str, why: &str) {
    eprintln!("SKIPPED {test}: {why}");
}

/// Creates (if needed) an unprivileged system user; returns its uid.
fn unprivileged_user(name: &str) -> u32 {
    let _ = Command::new("useradd")
        .args(["--system", "--no-create-home", "--shell", "/bin/sh", name])
        .output();
    let out = Command::new("id").args(["-u", name]).output().unwrap();
    assert!(out.status.success(), "could not create user {name}");
    String::from_utf8_lossy(&out.stdout).trim().parse().unwrap()
}

/// A directory of this test, readable by every user, removed when dropped.
struct Scratch(PathBuf);

impl Scratch {
    fn new(tag: &str) -> Scratch {
        let dir = PathBuf::from(format!("/tmp/uavrt-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::set_permissions(&dir, std::fs::Permissions::from_mode(0o755)).unwrap();
        Scratch(dir)
    }

    /// A subdirectory owned by `uid` (when root), for that user's run directory.
    fn owned_by(&self, name: &str, uid: Option<u32>) -> PathBuf {
        let d = self.0.join(name);
        std::fs::create_dir_all(&d).unwrap();
        if let Some(uid) = uid {
            std::os::unix::fs::chown(&d, Some(uid), None).unwrap();
        }
        d
    }

    /// The stack's binaries copied here (mode 0755), so that another user can run them
    /// wherever this checkout lives.
    fn binaries(&self) -> PathBuf {
        let d = self.0.join("bin");
        std::fs::create_dir_all(&d).unwrap();
        for name in ["uav-stack", "uav-plant", "uav-position", "uav-attitude"] {
            let to = d.join(name);
            std::fs::copy(bin_dir().join(name), &to).unwrap();
            std::fs::set_permissions(&to, std::fs::Permissions::from_mode(0o755)).unwrap();
        }
        std::fs::set_permissions(&d, std::fs::Permissions::from_mode(0o755)).unwrap();
        d
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// `uav-stack` from `bins`, as `user` (through `runuser`) or as ourselves.
fn stack_as(user: Option<&str>, bins: &Path, args: &[&str]) -> Command {
    let stack = bins.join("uav-stack");
    let mut c = match user {
        Some(u) => {
            let mut c = Command::new("runuser");
            c.args(["-u", u, "--"]).arg(stack);
            c
        }
        None => Command::new(stack),
    };
    c.args(args).current_dir("/tmp");
    c
}

fn stderr(out: &std::process::Output) -> String {
    String::from_utf8_lossy(&out.stderr).to_string()
}

fn read_summary(dir: &Path) -> Summary {
    run_files::read_summary(dir).unwrap_or_else(|e| panic!("{e}"))
}

fn run_id(tag: &str) -> String {
    format!("m{}{tag}", std::process::id() % 100_000)
}

#[test]
fn an_ordinary_user_flies_the_default_configuration_and_is_told_what_was_refused() {
    let _one = serial();
    let _rt = realtime_lock();
    let scratch = Scratch::new("plain");
    // As root: a user of our own, with the limits an ordinary account has (rtprio 0, memlock
    // 8 MiB: inherited from root's, no capabilities). Otherwise: ourselves.
    let (user, uid) = if is_root() {
        let uid = unprivileged_user("uavrt-plain");
        (Some("uavrt-plain"), Some(uid))
    } else {
        (None, None)
    };
    let bins = scratch.binaries();
    let out_dir = scratch.owned_by("home", uid).join("run");
    let id = run_id("u");
    let mut cmd = stack_as(
        user,
        &bins,
        &["run", "--duration", "5", "--run-id", &id, "--out"],
    );
    cmd.arg(&out_dir);
    let out = run_bounded(&mut cmd, Duration::from_secs(90));
    assert_success(&out, "an ordinary user's run");
    let report = String::from_utf8_lossy(&out.stdout).to_string();
    let s = read_summary(&out_dir);
    // Flew: started 1.5 m away, the simulation is 0.096 m away after 5 s.
    let err = s.final_position_error_m;
    assert!(err < 0.15, "final position error {err} m");
    // Each process's log has one line per real-time step.
    let mut logged = Vec::new();
    // Rate-monotonic priorities by default: the faster loop higher.
    for (name, fifo) in [("plant", 50), ("attitude", 49), ("position", 48)] {
        let log = std::fs::read_to_string(out_dir.join(format!("{name}.log"))).unwrap();
        let fifo = format!("SCHED_FIFO {fifo}");
        for step in ["pin to core", "mlockall", "timer slack", fifo.as_str()] {
            assert!(
                log.lines().any(|l| l.starts_with(&format!("rt: {step}"))
                    && (l.ends_with(" applied")
                        || l.contains(" refused (")
                        || l.contains(" limited: "))),
                "{name}.log has no line for {step}:\n{log}"
            );
        }
        logged.extend(log.lines().map(str::to_string));
    }
    // Never MCL_FUTURE without the capability: the flight above did not crash, and the
    // mlockall line says what was locked.
    let refused = &s.realtime_refused;
    let allowance = if is_root() {
        None // the user's limits, not ours: the fresh user has rtprio 0
    } else {
        Some(Allowance::current())
    };
    let fifo_expected_refused = allowance
        .as_ref()
        .is_none_or(|a| fifo_refusal(a, 50).is_some());
    if fifo_expected_refused {
        let line = refused
            .iter()
            .find(|r| r.starts_with("SCHED_FIFO 50 refused ("))
            .unwrap_or_else(|| panic!("SCHED_FIFO refusal not in the summary: {s:?}"));
        assert!(
            line.ends_with("loops run at normal priority; see README \"Real-time set-up\""),
            "{line}"
        );
        assert!(
            report.contains(&format!("real-time: {line}")),
            "the terminal report names the refusal:\n{report}"
        );
    }
    // The summary lists exactly the refused or limited steps of the logs, each once.
    for line in &logged {
        if let Some(step) = line.strip_prefix("rt: ")
            && (step.contains(" refused (") || step.contains(" limited: "))
        {
            let kind = step.split([' ']).take(2).collect::<Vec<_>>().join(" ");
            assert!(
                refused.iter().any(|r| r.starts_with(&kind)),
                "{step} is not in the summary: {refused:?}"
            );
        }
    }
    // Nothing of the run is left (the other user's root is not ours to look into: its shared
    // memory is).
    if uid.is_none() {
        let left = uav_runtime::ipc::leftovers(&id);
        assert!(left.is_empty(), "the run left {left:?}");
    }
    if let Some(uid) = uid {
        let shm: Vec<String> = std::fs::read_dir("/dev/shm")
            .unwrap()
            .flatten()
            .map(|e| e.file_name().to_string_lossy().to_string())
            .filter(|n| n.starts_with(&format!("uav.{uid}.{id}.")))
            .collect();
        assert!(shm.is_empty(), "the user's run left {shm:?}");
    }
}

#[test]
fn two_users_fly_the_same_run_id_side_by_side_and_cannot_open_each_other_needs_root() {
    let test = "two_users_fly_the_same_run_id_side_by_side_and_cannot_open_each_other_needs_root";
    if !is_root() {
        return skipped(test, "needs root to create a second user");
    }
    let _one = serial();
    let other = "uavrt-other2";
    let uid = unprivileged_user(other);
    let scratch = Scratch::new("two");
    let bins = scratch.binaries();
    let id = run_id("s");
    let mine = scratch.0.join("mine");
    let theirs = scratch.owned_by("theirs", Some(uid)).join("run");
    let args = |dir: &Path| {
        vec![
            "run".to_string(),
            "--mode".into(),
            "lockstep".into(),
            "--duration".into(),
            "120".into(),
            "--run-id".into(),
            id.clone(),
            "--out".into(),
            dir.display().to_string(),
        ]
    };
    let spawn = |user: Option<&str>, dir: &Path| {
        let a = args(dir);
        let a: Vec<&str> = a.iter().map(String::as_str).collect();
        let mut c = stack_as(user, &bins, &a);
        std::thread::spawn(move || run_bounded(&mut c, Duration::from_secs(120)))
    };
    let (a, b) = (spawn(None, &mine), spawn(Some(other), &theirs));
    // While both fly: the other user sees nothing of ours.
    let shm_of = |uid: u32| {
        std::fs::read_dir("/dev/shm")
            .unwrap()
            .flatten()
            .map(|e| e.path())
            .filter(|p| {
                p.file_name()
                    .unwrap()
                    .to_string_lossy()
                    .starts_with(&format!("uav.{uid}.{id}."))
            })
            .collect::<Vec<_>>()
    };
    let t0 = Instant::now();
    while (shm_of(0).len() < 5 || shm_of(uid).len() < 5) && t0.elapsed() < Duration::from_secs(30) {
        std::thread::sleep(Duration::from_millis(20));
    }
    let ours = shm_of(0);
    assert!(ours.len() >= 5, "our stack's shared memory: {ours:?}");
    for f in ours.iter().take(8) {
        let out = Command::new("runuser")
            .args(["-u", other, "--", "cat"])
            .arg(f)
            .output()
            .unwrap();
        assert!(!out.status.success(), "{other} could read {}", f.display());
    }
    let base = run_root::base_dir();
    let out = Command::new("runuser")
        .args(["-u", other, "--", "ls"])
        .arg(&base)
        .output()
        .unwrap();
    assert!(
        !out.status.success() && stderr(&out).contains("Permission denied"),
        "{other} could list {}: {}",
        base.display(),
        stderr(&out)
    );
    let ra = a.join().unwrap();
    let rb = b.join().unwrap();
    assert_success(&ra, "root's stack");
    assert_success(&rb, "the other user's stack");
    // Neither met the other: each flight equals the single-process simulation to the bit.
    let sim = scratch.0.join("sim.csv");
    run_ok(
        uav_stack()
            .args(["sim", "--duration", "120", "--out"])
            .arg(&sim),
    );
    let sim = Csv::read(&sim);
    assert_same_shared_columns(&Csv::read(&mine.join("truth.csv")), &sim, "root's flight");
    assert_same_shared_columns(&Csv::read(&theirs.join("truth.csv")), &sim, "their flight");
    assert!(shm_of(0).is_empty() && shm_of(uid).is_empty());
}

/// Points `XDG_RUNTIME_DIR` at `dir` for one command.
fn with_runtime_dir(cmd: &mut Command, dir: &Path) {
    cmd.env("XDG_RUNTIME_DIR", dir);
}

fn expect_refused_root(dir: &Path, base: &Path, what: &str) {
    let mut cmd = uav_stack();
    cmd.args(["run", "--mode", "lockstep", "--duration", "1", "--out"])
        .arg(dir.join("run"));
    with_runtime_dir(&mut cmd, dir);
    let out = run_bounded(&mut cmd, Duration::from_secs(30));
    let err = stderr(&out);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(
        err.contains(&format!("the iceoryx2 root {}", base.display()))
            && err.contains(what)
            && err.contains("refusing"),
        "{err}"
    );
    assert_eq!(err.trim().lines().count(), 1, "one line: {err}");
    // and a process started by hand is refused the same way
    let mut plant = Command::new(bin_dir().join("uav-plant"));
    plant.args(["--run-id", "hand", "--duration", "0.1"]);
    with_runtime_dir(&mut plant, dir);
    let out = run_bounded(&mut plant, Duration::from_secs(30));
    assert_eq!(out.status.code(), Some(1), "{}", stderr(&out));
    assert!(stderr(&out).contains(what), "{}", stderr(&out));
}

#[test]
fn a_planted_symlink_as_the_iceoryx2_root_is_refused_with_a_clear_error() {
    let _one = serial();
    // A short directory of ours as XDG_RUNTIME_DIR (so that it is used), holding a symlink
    // where the root would be.
    let dir = PathBuf::from(format!("/tmp/u{}", std::process::id() % 10_000));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let target = dir.join("elsewhere");
    std::fs::create_dir_all(&target).unwrap();
    let base = dir.join("uav-iox2");
    std::os::unix::fs::symlink(&target, &base).unwrap();
    expect_refused_root(&dir, &base, "is not a directory (a symlink or a file)");
    assert_eq!(
        std::fs::read_dir(&target).unwrap().count(),
        0,
        "nothing written through it"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_planted_foreign_owned_iceoryx2_root_is_refused_with_a_clear_error_needs_root() {
    let test = "a_planted_foreign_owned_iceoryx2_root_is_refused_with_a_clear_error_needs_root";
    if !is_root() {
        return skipped(
            test,
            "needs root to plant a directory owned by another user",
        );
    }
    let _one = serial();
    let uid = unprivileged_user("uavrt-planter");
    let dir = PathBuf::from(format!("/tmp/v{}", std::process::id() % 10_000));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let base = dir.join("uav-iox2");
    std::fs::create_dir_all(&base).unwrap();
    std::os::unix::fs::chown(&base, Some(uid), None).unwrap();
    std::fs::set_permissions(&base, std::fs::Permissions::from_mode(0o777)).unwrap();
    expect_refused_root(&dir, &base, &format!("belongs to uid {uid}, not to you"));
    assert_eq!(
        std::fs::read_dir(&base).unwrap().count(),
        0,
        "nothing written in it"
    );
    assert_eq!(std::fs::metadata(&base).unwrap().uid(), uid);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn after_a_sigkilled_supervisor_the_next_run_removes_its_leftovers_and_leaves_live_runs_alone() {
    let _one = serial();
    // A live stack, and a run id that is claimed but has not started its processes yet.
    let live = Run::new("live");
    let mut live_stack = start_background_stack(&live);
    let claimed = run_id("c");
    let claim = RunLock::exclusive(&claimed).unwrap();
    let marker =
        PathBuf::from("/dev/shm").join(format!("{}marker", run_root::run_prefix(&claimed)));
    std::fs::write(&marker, b"").unwrap();
    // A stack whose supervisor is SIGKILLed: its children die with it, its files stay.
    let dead = Run::new("dead");
    let mut sup = start_background_stack(&dead);
    let pids = stack_pids(&dead.id);
    sup.kill().unwrap();
    let _ = sup.wait();
    let t0 = Instant::now();
    // Generous: a SIGKILLed supervisor's children get SIGKILL at once (PR_SET_PDEATHSIG);
    // the bound only keeps a broken build from hanging the test.
    while pids.iter().any(|p| alive(*p)) && t0.elapsed() < Duration::from_secs(20) {
        std::thread::sleep(Duration::from_millis(10));
    }
    assert!(
        pids.iter().all(|p| !alive(*p)),
        "children outlived the supervisor"
    );
    let left = uav_runtime::ipc::leftovers(&dead.id);
    assert!(
        left.iter().any(|f| is_shm_segment(f)),
        "a SIGKILLed supervisor leaves shared memory: {left:?}"
    );
    // The next run of the same user removes them and says so in one line.
    let next = Run::new("next");
    let out = run_bounded(
        &mut next.run_cmd(&["--mode", "lockstep", "--duration", "0.5"]),
        Duration::from_secs(60),
    );
    assert_success(&out, "the next run");
    let err = stderr(&out);
    let line = err
        .lines()
        .find(|l| l.starts_with("uav-stack: removed what "))
        .unwrap_or_else(|| panic!("no cleanup line: {err}"));
    assert!(line.contains(&dead.id), "{line}");
    assert!(
        !line.contains(&live.id) && !line.contains(&claimed),
        "{line}"
    );
    dead.assert_nothing_left();
    // The live run and the claimed one are untouched.
    assert!(
        live_stack.try_wait().unwrap().is_none(),
        "the live stack died"
    );
    assert!(
        !uav_runtime::ipc::leftovers(&live.id).is_empty(),
        "the live stack's files are gone"
    );
    assert_eq!(wait_for_stack(&live.id).len(), 3);
    assert!(marker.exists(), "a claimed run's files were removed");
    // `uav-stack clean` leaves them alone too, and says so.
    let out = run_ok(uav_stack().args(["clean", "--run-id", &live.id]));
    assert!(
        String::from_utf8_lossy(&out.stdout).contains("still running, left alone"),
        "{}",
        String::from_utf8_lossy(&out.stdout)
    );
    // SAFETY: signalling our own child.
    unsafe { libc::kill(live_stack.id() as i32, libc::SIGTERM) };
    let _ = live_stack.wait();
    live.assert_nothing_left();
    drop(claim);
    let _ = std::fs::remove_file(&marker);
    next.assert_nothing_left();
}

#[test]
fn a_run_id_too_long_for_the_users_root_is_refused_naming_the_limit() {
    let limit = uav_runtime::ipc::max_run_id_len();
    let id = "x".repeat(limit + 1);
    let out = run_bounded(
        uav_stack().args([
            "run",
            "--mode",
            "lockstep",
            "--duration",
            "1",
            "--run-id",
            &id,
        ]),
        Duration::from_secs(30),
    );
    let err = stderr(&out);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(
        err.contains(&format!("use 1 to {limit} characters"))
            && err.contains(&run_root::base_dir().display().to_string()),
        "{err}"
    );
}

#[test]
fn a_configuration_that_changes_only_rates_flies() {
    let run = Run::new("rates");
    let cfg = run.config(
        "rates.toml",
        "[plant]\nphysics_hz = 20000\nimu_hz = 10000\ncamera_hz = 5000\n\
         [attitude]\nrate_hz = 10000\n[position]\nrate_hz = 5000\n",
    );
    let mut cmd = run.run_cmd(&["--mode", "lockstep", "--duration", "0.5", "--config"]);
    cmd.arg(&cfg);
    assert_success(
        &run_bounded(&mut cmd, Duration::from_secs(60)),
        "rates-only run",
    );
    let effective = std::fs::read_to_string(run.out("config.toml")).unwrap();
    assert!(effective.contains("phase_us = 30"), "{effective}");
    assert!(effective.contains("phase_us = 15"), "{effective}");
    run.assert_nothing_left();
}
