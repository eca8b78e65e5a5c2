//! The multi-process stack, for real: three processes, iceoryx2 shared
//! memory, the supervisor `uav-stack run`. Every run has its own run id and
//! directory and a time bound; tests that fly in real time hold a
//! machine-wide lock so that they do not share the two cores.

mod common;

use std::time::Duration;

use common::*;

const LOCKSTEP_LIMIT: Duration = Duration::from_secs(120);

/// `uav-stack sim` of a config into `run`'s directory.
fn sim_csv(run: &Run, config: Option<&std::path::Path>, duration: &str) -> Csv {
    let mut cmd = uav_stack();
    cmd.args(["sim", "--duration", duration, "--out"])
        .arg(run.path("sim.csv"));
    if let Some(c) = config {
        cmd.arg("--config").arg(c);
    }
    assert_success(&run_bounded(&mut cmd, LOCKSTEP_LIMIT), "sim");
    Csv::read(&run.path("sim.csv"))
}

fn lockstep_equals_sim(run: &Run, config: Option<&std::path::Path>, duration: &str) {
    let mut cmd = run.run_cmd(&["--mode", "lockstep", "--duration", duration]);
    if let Some(c) = config {
        cmd.arg("--config").arg(c);
    }
    let out = run_bounded(&mut cmd, LOCKSTEP_LIMIT);
    assert_success(&out, "lockstep run");
    let truth = Csv::read(&run.out("truth.csv"));
    let sim = sim_csv(run, config, duration);
    assert_same_shared_columns(&truth, &sim, "lockstep truth.csv vs sim");
    run.assert_nothing_left();
}

#[test]
fn lockstep_run_equals_sim_to_the_last_bit() {
    let run = Run::new("ls");
    lockstep_equals_sim(&run, None, "8");
}

#[test]
fn lockstep_run_equals_sim_from_a_30_degree_attitude_error() {
    let run = Run::new("ls30");
    let cfg = run.config("tilted.toml", &rotated_start_toml(30.0, [1.0, 1.0, 0.0]));
    lockstep_equals_sim(&run, Some(&cfg), "8");
    let s = run.summary();
    assert!(s["max_tilt_deg"].as_f64().unwrap() >= 29.9, "{s}");
}

#[test]
fn two_stacks_at_once_do_not_interfere() {
    let (a, b) = (Run::new("twoa"), Run::new("twob"));
    let cfg_b = b.config("tilted.toml", &rotated_start_toml(20.0, [0.0, 1.0, 0.0]));
    let mut ca = a.run_cmd(&["--mode", "lockstep", "--duration", "5"]);
    let mut cb = b.run_cmd(&["--mode", "lockstep", "--duration", "5", "--config"]);
    cb.arg(&cfg_b);
    let (ta, tb) = (
        std::thread::spawn(move || run_bounded(&mut ca, LOCKSTEP_LIMIT)),
        std::thread::spawn(move || run_bounded(&mut cb, LOCKSTEP_LIMIT)),
    );
    assert_success(&ta.join().unwrap(), "stack a");
    assert_success(&tb.join().unwrap(), "stack b");
    let sa = sim_csv(&a, None, "5");
    let sb = sim_csv(&b, Some(&cfg_b), "5");
    assert_same_shared_columns(&Csv::read(&a.out("truth.csv")), &sa, "stack a");
    assert_same_shared_columns(&Csv::read(&b.out("truth.csv")), &sb, "stack b");
    a.assert_nothing_left();
    b.assert_nothing_left();
}

#[test]
fn real_time_run_converges_with_three_processes_at_their_rates() {
    let _lock = realtime_lock();
    let run = Run::new("rt");
    let out = run_bounded(
        &mut run.run_cmd(&["--duration", "15"]),
        Duration::from_secs(90),
    );
    assert_success(&out, "real-time run");
    let s = run.summary();
    assert_eq!(s["mode"], "realtime");
    let err = s["final_position_error_m"].as_f64().unwrap();
    assert!(err < 0.02, "final position error {err} m");
    // Started level 1.5 m away: the law never asks for more than about 8 degrees.
    let tilt = s["max_tilt_deg"].as_f64().unwrap();
    assert!(tilt < 20.0, "tilt {tilt}");
    let procs = s["processes"].as_array().unwrap();
    let pids: std::collections::HashSet<u64> =
        procs.iter().map(|p| p["pid"].as_u64().unwrap()).collect();
    assert_eq!(pids.len(), 3, "three distinct processes: {procs:?}");
    assert!(!pids.contains(&u64::from(std::process::id())));
    for p in procs {
        let (cycles, hz) = (
            p["cycles"].as_f64().unwrap(),
            p["configured_rate_hz"].as_f64().unwrap(),
        );
        let expected = hz * 15.0;
        assert!(
            (cycles - expected).abs() <= 0.02 * expected,
            "{}: {cycles} cycles, expected {expected}",
            p["name"]
        );
    }
    // The recorder lost nothing: sequence numbers without a gap in every log.
    let truth = Csv::read(&run.out("truth.csv"));
    assert_contiguous(&truth.u64s("seq"), "truth seq");
    let ticks = truth.u64s("tick");
    assert!(
        ticks.windows(2).all(|w| w[1] == w[0] + 20),
        "truth rows every 20 physics ticks"
    );
    assert_contiguous(
        &Csv::read(&run.out("actuator.csv")).u64s("seq"),
        "actuator seq",
    );
    assert_contiguous(
        &Csv::read(&run.out("setpoint.csv")).u64s("seq"),
        "setpoint seq",
    );
    assert_eq!(s["recorder"]["truth_lost"], 0);
    run.assert_nothing_left();
}

#[test]
fn both_triggers_fly() {
    let _lock = realtime_lock();
    for (tag, trigger) in [("evt", "event"), ("tmr", "timer")] {
        let run = Run::new(tag);
        let cfg = run.config(
            "trigger.toml",
            &format!("[position]\ntrigger = \"{trigger}\"\n[attitude]\ntrigger = \"{trigger}\"\n"),
        );
        let mut cmd = run.run_cmd(&["--duration", "10", "--config"]);
        cmd.arg(&cfg);
        assert_success(&run_bounded(&mut cmd, Duration::from_secs(60)), trigger);
        let s = run.summary();
        assert_eq!(s["config"]["attitude_trigger"], trigger);
        let err = s["final_position_error_m"].as_f64().unwrap();
        assert!(err < 0.05, "{trigger}: final error {err} m");
        run.assert_nothing_left();
    }
}

#[test]
fn a_process_with_another_layout_or_qos_is_refused_clearly() {
    let run = Run::new("mis");
    // A stack that runs long enough for the fixture to meet it.
    let mut stack = start_background_stack(&run);
    let fixture = bin_dir().join("uav-fixture-mismatch");
    for variant in ["layout", "qos"] {
        let out = run_bounded(
            std::process::Command::new(&fixture).args(["--run-id", &run.id, "--variant", variant]),
            Duration::from_secs(30),
        );
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(1), "{variant}: {stderr}");
        assert!(
            stderr.contains("service `imu`") && stderr.contains("another message layout or QoS"),
            "{variant}: {stderr}"
        );
    }
    // The stack is unharmed: still running, and stops cleanly on SIGTERM.
    assert!(stack.try_wait().unwrap().is_none(), "the stack died");
    // SAFETY: signalling our own child.
    unsafe { libc::kill(stack.id() as i32, libc::SIGTERM) };
    let _ = stack.wait();
    let _ = uav_runtime::ipc::cleanup_dead_nodes(&run.id);
    assert!(
        uav_runtime::ipc::list_nodes(&run.id)
            .map(|n| n.is_empty())
            .unwrap_or(true)
    );
}

#[test]
fn lockstep_with_rates_that_do_not_nest_is_a_config_error() {
    let run = Run::new("bad");
    // Lockstep needs the position rate to divide the camera rate.
    let cfg = run.config(
        "bad.toml",
        "[plant]\ncamera_hz = 40\nphysics_hz = 4000\n[position]\nrate_hz = 50\n",
    );
    let mut cmd = run.run_cmd(&["--mode", "lockstep", "--duration", "1", "--config"]);
    cmd.arg(&cfg);
    let out = run_bounded(&mut cmd, Duration::from_secs(30));
    assert_eq!(out.status.code(), Some(2));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("`position.rate_hz`"), "{stderr}");
    run.assert_nothing_left();
}

#[test]
fn a_process_that_dies_at_start_up_fails_the_run_with_its_reason() {
    let run = Run::new("die");
    let bins = run.path("bins");
    std::fs::create_dir_all(&bins).unwrap();
    for name in ["uav-plant", "uav-position"] {
        std::os::unix::fs::symlink(bin_dir().join(name), bins.join(name)).unwrap();
    }
    let fake = bins.join("uav-attitude");
    std::fs::write(
        &fake,
        "#!/bin/sh\necho 'attitude: cannot open the imu service (test)' >&2\nexit 3\n",
    )
    .unwrap();
    std::fs::set_permissions(&fake, std::os::unix::fs::PermissionsExt::from_mode(0o755)).unwrap();
    let mut cmd = run.run_cmd(&["--mode", "lockstep", "--duration", "5"]);
    cmd.env("UAV_RT_BIN_DIR", &bins);
    let out = run_bounded(&mut cmd, Duration::from_secs(30));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    assert!(
        stderr.contains("uav-attitude stopped")
            && stderr.contains("cannot open the imu service (test)"),
        "{stderr}"
    );
    // The others were stopped and nothing is left.
    std::thread::sleep(Duration::from_millis(200));
    assert!(
        uav_runtime::ipc::list_nodes(&run.id)
            .map(|n| n
                .iter()
                .all(|n| n.liveness != uav_runtime::ipc::NodeLiveness::Alive))
            .unwrap_or(true)
    );
    run.assert_nothing_left();
}
