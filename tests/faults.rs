//! Fault injection on the real stack: real SIGKILLs of real processes,
//! detection, failsafe, restart, recovery; malformed samples; the
//! supervisor's own death; isolation from another Unix user.
//!
//! Bounds, and why:
//! * detection: the consumer's timeout (setpoint 60 ms, IMU and actuator
//!   5 ms) plus one consumer period plus 40 ms for a descheduled vCPU;
//! * the restart backoff is set to 200 ms here, so that every failsafe is
//!   really exercised before the restarted process takes over;
//! * tilt at most 15 degrees and altitude loss at most 10 cm: level hold
//!   at hover thrust, or the last command held then hover thrust with zero
//!   torque, for a few hundred ms near hover moves the vehicle by
//!   millimetres to centimetres; these bounds are an order above what
//!   was measured and far below a crash;
//! * recovery: back within 5 cm of the set point before the end of the
//!   flight.

mod common;

use std::time::Duration;

use common::*;

const FAULT_CONFIG: &str = "[supervisor]\nrestart_backoff_ms = 200.0\n";

fn fly_with(run: &Run, args: &[&str], config: &str, limit_s: u64) -> serde_json::Value {
    let cfg = run.config("faults.toml", config);
    let mut cmd = run.run_cmd(args);
    cmd.arg("--config").arg(&cfg);
    let out = run_bounded(&mut cmd, Duration::from_secs(limit_s));
    assert_success(&out, "faulted run");
    run.assert_nothing_left();
    run.summary()
}

fn field(f: &serde_json::Value, key: &str) -> f64 {
    f[key]
        .as_f64()
        .unwrap_or_else(|| panic!("fault has no {key}: {f}"))
}

/// Checks one fault report against the bounds above.
fn assert_fault_handled(f: &serde_json::Value, detect_bound_ms: f64) {
    let what = f["process"].as_str().unwrap();
    let detect = field(f, "detect_ms");
    assert!(
        detect <= detect_bound_ms,
        "{what}: detected after {detect} ms > {detect_bound_ms}: {f}"
    );
    assert_eq!(f["failsafe"], true, "{what}: no failsafe: {f}");
    assert!(field(f, "restart_ms") < 2000.0, "{what}: {f}");
    assert!(field(f, "back_ms") < 3000.0, "{what}: {f}");
    assert!(field(f, "max_tilt_deg") <= 15.0, "{what}: {f}");
    assert!(field(f, "altitude_loss_m") <= 0.10, "{what}: {f}");
    assert!(
        f["recover_s"].is_number(),
        "{what}: never back within 5 cm: {f}"
    );
}

#[test]
fn killing_each_process_mid_flight_is_detected_failsafed_restarted_and_recovered() {
    let _lock = realtime_lock();
    let run = Run::new("kill3");
    let s = fly_with(
        &run,
        &[
            "--duration",
            "16",
            "--kill",
            "position@6",
            "--kill",
            "attitude@9",
            "--kill",
            "plant@12",
        ],
        FAULT_CONFIG,
        90,
    );
    let faults = s["faults"].as_array().unwrap();
    assert_eq!(faults.len(), 3, "{s}");
    assert_eq!(s["restarts"], 3);
    for (f, bound) in faults
        .iter()
        .zip([60.0 + 20.0 + 40.0, 5.0 + 1.0 + 40.0, 5.0 + 1.0 + 40.0])
    {
        assert_fault_handled(f, bound);
    }
    assert!(s["final_position_error_m"].as_f64().unwrap() < 0.05, "{s}");
    // Every step is in the event log, in order, for each kill.
    let events = Csv::read(&run.out("events.csv"));
    let (kind, subject) = (events.col("kind"), events.col("subject"));
    for process in ["position", "attitude", "plant"] {
        let seq: Vec<&str> = events
            .rows
            .iter()
            .filter(|r| r[subject] == process && r[events.col("source")] == "supervisor")
            .map(|r| r[kind].as_str())
            .collect();
        assert_eq!(
            seq,
            [
                "kill_sent",
                "process_exited",
                "dead_node_cleaned",
                "restarted"
            ],
            "{process}"
        );
    }
    let failsafes: Vec<&Vec<String>> = events
        .rows
        .iter()
        .filter(|r| r[kind] == "failsafe_entered" || r[kind] == "fallback_applied")
        .collect();
    assert!(failsafes.len() >= 2, "failsafe events: {failsafes:?}");
    // The restarted plant resumed its saved state.
    assert!(
        events
            .rows
            .iter()
            .any(|r| r[kind] == "resumed_from_saved" && r[events.col("source")] == "plant")
    );
    // The flight log has no gap but the plant's downtime, and no lost sample.
    let truth = Csv::read(&run.out("truth.csv"));
    let t = truth.f64s("t");
    let gaps: Vec<(f64, f64)> = t
        .windows(2)
        .filter(|w| w[1] - w[0] > 0.0051)
        .map(|w| (w[0], w[1]))
        .collect();
    assert!(gaps.len() <= 1, "gaps in truth.csv: {gaps:?}");
    if let Some((a, b)) = gaps.first() {
        assert!(
            *a >= 11.9 && *b <= 13.0,
            "the only gap is the plant's downtime after 12 s: {a}..{b}"
        );
    }
    assert_eq!(s["recorder"]["truth_lost"], 0);
    assert_eq!(s["recorder"]["actuator_lost"], 0);
}

#[test]
fn the_position_loop_restarts_bumpless_from_its_saved_virtual_states() {
    let _lock = realtime_lock();
    let run = Run::new("bump");
    // Early, while q and w are far from their rest values.
    let s = fly_with(
        &run,
        &["--duration", "8", "--kill", "position@1.5"],
        FAULT_CONFIG,
        60,
    );
    let kill_at = s["faults"][0]["kill_at_s"].as_f64().unwrap();
    let sp = Csv::read(&run.out("setpoint.csv"));
    let t = sp.f64s("t");
    let before = t.iter().rposition(|x| *x < kill_at).unwrap();
    let after = before + 1;
    assert!(
        t[after] - t[before] > 0.15,
        "a restart gap is expected: {} .. {}",
        t[before],
        t[after]
    );
    let col = |name: &str, i: usize| sp.rows[i][sp.col(name)].parse::<f64>().unwrap();
    // The thrust vector N = T R^d e3 after the restart continues the trend
    // of the last two setpoints before the kill (extrapolated over the gap).
    let n = |i: usize| {
        [
            col("T", i) * col("rd13", i),
            col("T", i) * col("rd23", i),
            col("T", i) * col("rd33", i),
        ]
    };
    let (n0, n1, n2) = (n(before - 1), n(before), n(after));
    let steps = (t[after] - t[before]) / (t[before] - t[before - 1]);
    let jump = (0..3)
        .map(|i| (n2[i] - (n1[i] + (n1[i] - n0[i]) * steps)).powi(2))
        .sum::<f64>()
        .sqrt();
    // What a restart as Proposition 1 (q = xi, w = 0) would have changed:
    // k1 |alpha + beta| with alpha = xi - q, beta = alpha + w.
    let truth = Csv::read(&run.out("truth.csv"));
    let tt = truth.f64s("t");
    let k = tt.iter().position(|x| *x >= t[after] - 1e-9).unwrap();
    let xi: Vec<f64> = ["x", "y", "z"]
        .iter()
        .map(|c| truth.rows[k][truth.col(c)].parse().unwrap())
        .collect();
    let fresh_jump = ["x", "y", "z"]
        .iter()
        .enumerate()
        .map(|(i, c)| {
            let alpha = xi[i] - col(&format!("q{c}"), after);
            (2.0 * alpha + col(&format!("w{c}"), after)).powi(2)
        })
        .sum::<f64>()
        .sqrt();
    assert!(
        fresh_jump > 0.5,
        "the test needs a state far from rest: {fresh_jump}"
    );
    assert!(
        jump < 0.05 && jump < 0.1 * fresh_jump,
        "the thrust vector jumped by {jump} N at the restart (a fresh start: {fresh_jump} N)"
    );
    let events = Csv::read(&run.out("events.csv"));
    assert!(
        events
            .rows
            .iter()
            .any(|r| r[events.col("kind")] == "resumed_from_saved"
                && r[events.col("source")] == "position")
    );
}

#[test]
fn a_kill_from_outside_is_handled_like_ours() {
    let _lock = realtime_lock();
    let run = Run::new("ext");
    let cfg = run.config("faults.toml", FAULT_CONFIG);
    let mut cmd = run.run_cmd(&["--duration", "10", "--config"]);
    cmd.arg(&cfg);
    let handle = std::thread::spawn(move || run_bounded(&mut cmd, Duration::from_secs(60)));
    let attitude = wait_for_process(&run.id, "attitude");
    std::thread::sleep(Duration::from_secs(5));
    // SAFETY: kill -9 of the stack's attitude process.
    assert_eq!(unsafe { libc::kill(attitude, libc::SIGKILL) }, 0);
    assert_success(&handle.join().unwrap(), "run");
    let s = run.summary();
    assert_eq!(s["restarts"], 1, "{s}");
    let f = &s["faults"][0];
    assert_eq!(f["process"], "attitude");
    assert_eq!(f["external"], true);
    assert!(
        f["restart_ms"].is_number() && f["back_ms"].is_number(),
        "{f}"
    );
    assert!(s["final_position_error_m"].as_f64().unwrap() < 0.05);
    run.assert_nothing_left();
}

#[test]
fn a_chaos_run_with_a_fixed_seed_survives_every_kill() {
    let _lock = realtime_lock();
    let run = Run::new("chaos");
    let s = fly_with(
        &run,
        &["--duration", "18", "--chaos", "6", "--seed", "7"],
        "[supervisor]\nmax_restarts = 10\n",
        90,
    );
    let faults = s["faults"].as_array().unwrap();
    assert_eq!(faults.len(), 6);
    assert_eq!(s["restarts"], 6);
    for f in faults {
        assert!(
            f["detect_ms"].is_number() && f["restart_ms"].is_number() && f["back_ms"].is_number(),
            "{f}"
        );
        assert!(
            field(f, "max_tilt_deg") <= 15.0 && field(f, "altitude_loss_m") <= 0.10,
            "{f}"
        );
    }
    assert!(s["final_position_error_m"].as_f64().unwrap() < 0.05, "{s}");
}

#[test]
fn too_many_restarts_stop_the_run_with_a_clear_error() {
    let _lock = realtime_lock();
    let run = Run::new("many");
    let cfg = run.config(
        "strict.toml",
        "[supervisor]\nmax_restarts = 1\nrestart_window_s = 30.0\n",
    );
    let mut cmd = run.run_cmd(&[
        "--duration",
        "8",
        "--kill",
        "attitude@2",
        "--kill",
        "attitude@4",
        "--config",
    ]);
    cmd.arg(&cfg);
    let out = run_bounded(&mut cmd, Duration::from_secs(60));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    assert!(
        stderr.contains("uav-attitude died 2 times within 30 s (supervisor.max_restarts = 1)"),
        "{stderr}"
    );
    run.assert_nothing_left();
}

#[test]
fn malformed_samples_are_rejected_counted_and_harmless() {
    let _lock = realtime_lock();
    let run = Run::new("nan");
    let mut stack = run.run_cmd(&["--duration", "10"]);
    let handle = std::thread::spawn(move || run_bounded(&mut stack, Duration::from_secs(60)));
    // Inject once the stack flies.
    wait_for_stack(&run.id);
    std::thread::sleep(Duration::from_secs(3));
    let inject = |topic: &str, count: &str| {
        let mut c = std::process::Command::new(bin_dir().join("uav-fixture-inject"));
        c.args([
            "--run-id",
            &run.id,
            "--topic",
            topic,
            "--count",
            count,
            "--period-ms",
            "7",
        ]);
        std::thread::spawn(move || run_bounded(&mut c, Duration::from_secs(30)))
    };
    let (a, b) = (inject("setpoint", "40"), inject("actuator", "30"));
    assert_success(&a.join().unwrap(), "setpoint injector");
    assert_success(&b.join().unwrap(), "actuator injector");
    assert_success(&handle.join().unwrap(), "stack");
    let s = run.summary();
    let procs = s["processes"].as_array().unwrap();
    let rejected = |name: &str, input: &str| {
        procs.iter().find(|p| p["name"] == name).unwrap()["rejected"][input]
            .as_u64()
            .unwrap()
    };
    assert_eq!(rejected("attitude", "setpoint"), 40, "{s}");
    assert_eq!(rejected("plant", "actuator"), 30, "{s}");
    assert_eq!(rejected("attitude", "imu"), 0);
    // Unharmed: converged, no tilt excursion, no thrust out of its normal range.
    assert!(s["final_position_error_m"].as_f64().unwrap() < 0.02, "{s}");
    assert!(s["max_tilt_deg"].as_f64().unwrap() < 10.0, "{s}");
    let truth = Csv::read(&run.out("truth.csv"));
    assert!(
        truth
            .f64s("T")
            .iter()
            .all(|t| t.is_finite() && *t > 5.0 && *t < 15.0)
    );
    // Each rejection is in the event log too.
    let events = Csv::read(&run.out("events.csv"));
    let total: f64 = events
        .rows
        .iter()
        .filter(|r| r[events.col("kind")] == "rejected")
        .map(|r| r[events.col("value")].parse::<f64>().unwrap())
        .sum();
    assert_eq!(total, 70.0);
    run.assert_nothing_left();
}

fn alive(pid: i32) -> bool {
    // A zombie is dead: it runs nothing and holds no lock.
    match std::fs::read_to_string(format!("/proc/{pid}/stat")) {
        Ok(stat) => !stat
            .rsplit(')')
            .next()
            .unwrap_or("")
            .trim_start()
            .starts_with('Z'),
        Err(_) => false,
    }
}

#[test]
fn the_supervisors_death_takes_every_process_with_it_and_clean_removes_the_rest() {
    let _lock = realtime_lock();
    let run = Run::new("sup");
    let mut sup = spawn_quiet(&mut run.run_cmd(&["--duration", "60"]));
    let pids = wait_for_stack(&run.id);
    std::thread::sleep(Duration::from_secs(2));
    sup.kill().unwrap(); // SIGKILL
    let _ = sup.wait();
    let killed = std::time::Instant::now();
    while pids.iter().any(|p| alive(*p)) && killed.elapsed() < Duration::from_secs(5) {
        std::thread::sleep(Duration::from_millis(10));
    }
    let took = killed.elapsed();
    assert!(
        pids.iter().all(|p| !alive(*p)),
        "still alive after {took:?}: {pids:?}"
    );
    assert!(
        took < Duration::from_secs(1),
        "the children took {took:?} to die"
    );
    // What was written before the kill stays readable: every complete row parses.
    let text = std::fs::read_to_string(run.out("truth.csv")).unwrap();
    let complete: Vec<&str> = text
        .lines()
        .skip(1)
        .filter(|l| l.split(',').count() == 27)
        .collect();
    assert!(complete.len() > 200, "{} rows", complete.len());
    for l in &complete {
        assert!(l.split(',').all(|v| v.parse::<f64>().is_ok()), "{l}");
    }
    // Something is left (nobody cleaned); `uav-stack clean` removes it.
    assert!(!uav_runtime::ipc::leftovers(&run.id).is_empty());
    let out = run_bounded(
        uav_stack().args(["clean", "--run-id", &run.id]),
        Duration::from_secs(30),
    );
    assert_success(&out, "clean");
    run.assert_nothing_left();
}

#[test]
fn a_second_stack_with_the_same_run_id_is_refused() {
    let run = Run::new("same");
    let mut first = start_background_stack(&run);
    let mut second = uav_stack();
    second
        .args([
            "run",
            "--mode",
            "lockstep",
            "--duration",
            "1",
            "--run-id",
            &run.id,
            "--out",
        ])
        .arg(run.path("second"));
    let out = run_bounded(&mut second, Duration::from_secs(30));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    assert!(
        stderr.contains(&format!(
            "a stack with run id `{}` is already running",
            run.id
        )),
        "{stderr}"
    );
    // SAFETY: signalling our own child.
    unsafe { libc::kill(first.id() as i32, libc::SIGTERM) };
    let status = first.wait().unwrap();
    assert!(!status.success(), "the first stack was stopped by a signal");
    run.assert_nothing_left();
}

#[test]
fn another_unix_user_cannot_open_the_stacks_shared_memory() {
    // SAFETY: getuid has no preconditions.
    if unsafe { libc::getuid() } != 0 {
        eprintln!(
            "SKIPPED another_unix_user_cannot_open_the_stacks_shared_memory: needs root to create a second user"
        );
        return;
    }
    let user = "uavrt-other";
    let _ = std::process::Command::new("useradd")
        .args(["--system", "--no-create-home", user])
        .output();
    let has_user = std::process::Command::new("id")
        .arg(user)
        .output()
        .map(|o| o.status.success())
        .unwrap_or(false);
    if !has_user {
        eprintln!(
            "SKIPPED another_unix_user_cannot_open_the_stacks_shared_memory: could not create user {user}"
        );
        return;
    }
    let run = Run::new("user");
    let mut stack = start_background_stack(&run);
    let files: Vec<String> = uav_runtime::ipc::leftovers(&run.id);
    let shm: Vec<&String> = files
        .iter()
        .filter(|f| f.starts_with("/dev/shm/"))
        .collect();
    assert!(shm.len() > 5, "the stack's shared memory: {shm:?}");
    for f in &files {
        // Node directories appear and go; what exists must be owner-only.
        let Ok(meta) = std::fs::metadata(f) else {
            continue;
        };
        let mode = std::os::unix::fs::PermissionsExt::mode(&meta.permissions());
        if f.starts_with("/dev/shm/") {
            assert_eq!(mode & 0o077, 0, "{f} is open to group or others: {mode:o}");
        } else {
            assert_eq!(mode & 0o007, 0, "{f} is open to others: {mode:o}");
        }
    }
    for f in shm.iter().take(10) {
        let out = std::process::Command::new("runuser")
            .args(["-u", user, "--", "cat", f.as_str()])
            .output()
            .unwrap();
        assert!(!out.status.success(), "{user} could read {f}");
        assert!(
            String::from_utf8_lossy(&out.stderr).contains("Permission denied"),
            "{f}"
        );
    }
    // SAFETY: signalling our own child.
    unsafe { libc::kill(stack.id() as i32, libc::SIGTERM) };
    let _ = stack.wait();
    run.assert_nothing_left();
}
