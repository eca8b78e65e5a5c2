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
    // The default flight's verdict says what held: converged, inside the window, no fault,
    // and each loop's misses over its releases (cycles plus skipped releases).
    let s = run.summary();
    let v = &s.verdict;
    assert!(
        v.converged && v.final_position_error_m <= v.converged_within_m,
        "{v:?}"
    );
    assert!(v.stability.inside_window, "{v:?}");
    assert_eq!(v.faults.count, 0);
    assert_eq!(v.deadlines_within_budget, None, "no budget by default");
    assert_eq!(v.deadlines.len(), 3, "{v:?}");
    for d in &v.deadlines {
        let p = s.process(&d.process).unwrap();
        assert_eq!(d.releases, p.cycles + p.skipped_releases, "{d:?}");
        let m = s.latency.metric(&d.process, "response").unwrap();
        assert_eq!(d.misses, m.misses, "{d:?}");
    }
    // Where the command's time went: every phase was timed, the flight is `wall_s`.
    let ph = s.phases_s;
    assert_eq!(ph.flight, s.wall_s);
    for (what, t) in [
        ("preflight", ph.preflight),
        ("start", ph.start),
        ("stop", ph.stop),
        ("report", ph.report),
    ] {
        assert!(t.is_finite() && t > 0.0, "{what}: {ph:?}");
    }
    // Lockstep keeps no page faults out of a deadline: it locks no memory, and says so.
    for name in ["plant", "position", "attitude"] {
        let log = std::fs::read_to_string(run.out(&format!("{name}.log"))).unwrap();
        assert!(
            log.lines()
                .any(|l| l.starts_with("rt: mlockall not asked for")),
            "{name}.log:\n{log}"
        );
        assert!(!log.contains("rt: mlockall applied"), "{name}.log:\n{log}");
    }
}

#[test]
fn a_deadline_miss_budget_fails_the_flight_that_exceeds_it_after_writing_its_report() {
    // Lockstep, so that the overrun is the only thing that misses: every 10th attitude cycle
    // busy-waits 3 ms, three times its 1 ms deadline.
    let run = Run::new("budget");
    let cfg = run.config(
        "budget.toml",
        "[verdict]\ndeadline_miss_budget_percent = 1.0\n\
         [testing]\noverrun_loop = \"attitude\"\noverrun_us = 3000\noverrun_every = 10\n",
    );
    let mut cmd = run.run_cmd(&["--mode", "lockstep", "--duration", "1", "--config"]);
    cmd.arg(&cfg);
    let out = run_bounded(&mut cmd, LOCKSTEP_LIMIT);
    assert_eq!(out.status.code(), Some(1), "{out:?}");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("deadline_miss_budget_percent = 1 %"), "{err}");
    assert!(err.contains("OVER the deadline-miss budget"), "{err}");
    let v = run.summary().verdict;
    assert_eq!(v.deadlines_within_budget, Some(false), "{v:?}");
    let attitude = v
        .deadlines
        .iter()
        .find(|d| d.process == "attitude")
        .unwrap();
    // Every 10th of the 1001 cycles (100 of them) overruns, whatever else misses; 10.0 % was
    // asserted here once, which only a chance miss more made (100 of 1001 is 9.99 %).
    assert!(attitude.misses >= 100, "{attitude:?}");
    assert!(attitude.miss_percent > 1.0, "{attitude:?}");
}

#[test]
fn lockstep_run_equals_sim_from_a_30_degree_attitude_error() {
    let run = Run::new("ls30");
    let cfg = run.config("tilted.toml", &rotated_start_toml(30.0, [1.0, 1.0, 0.0]));
    lockstep_equals_sim(&run, Some(&cfg), "8");
    let s = run.summary();
    assert!(s.max_tilt_deg >= 29.9, "{s:?}");
}

#[test]
fn lockstep_with_all_three_processes_on_one_core_equals_sim_to_the_last_bit() {
    // There every wait blocks (each producer shares the core) and the processes keep
    // SCHED_FIFO where allowed: the old handoff, reached through the new rules.
    let run = Run::new("one");
    let cfg = run.config(
        "one-core.toml",
        "[cores]\nplant = 0\nposition = 0\nattitude = 0\n",
    );
    lockstep_equals_sim(&run, Some(&cfg), "4");
    let c = run.effective_config();
    assert_eq!(
        (c.cores.plant, c.cores.position, c.cores.attitude),
        (0, 0, 0)
    );
    assert_eq!(c.lockstep.handoff, uav_config::Handoff::Poll);
}

#[test]
fn a_slow_position_loop_flies_lockstep_equal_to_sim_and_its_preflight_ends() {
    // 10 Hz: the sampled model's hyperperiod is 0.1 s, long enough for the stability window's
    // smallest eps to overflow its monodromy; the preflight hung there on every flight.
    let run = Run::new("p10");
    let cfg = run.config("slow.toml", "[position]\nrate_hz = 10\n");
    lockstep_equals_sim(&run, Some(&cfg), "3");
    let stability = &run.summary_json()["verdict"]["stability"];
    assert_eq!(stability["inside_window"], true, "{stability}");
    let (lo, hi) = (
        stability["window_lo"].as_f64(),
        stability["window_hi"].as_f64(),
    );
    assert!(
        lo > Some(1e-4) && lo < Some(0.1) && hi > Some(0.1),
        "{stability}"
    );
}

#[test]
fn lockstep_with_the_blocking_handoff_equals_sim_to_the_last_bit() {
    let run = Run::new("blk");
    let cfg = run.config("block.toml", "[lockstep]\nhandoff = \"block\"\n");
    lockstep_equals_sim(&run, Some(&cfg), "4");
    assert_eq!(
        run.effective_config().lockstep.handoff,
        uav_config::Handoff::Block
    );
}

#[test]
fn a_lockstep_run_whose_controller_is_sigkilled_ends_with_a_clear_error_not_a_spin() {
    for (name, tag) in [("attitude", "kat"), ("position", "kpo")] {
        let run = Run::new(tag);
        // Long enough to be killed mid-flight; the supervisor's own bound is 60 s.
        let mut child = run
            .run_cmd(&[
                "--mode",
                "lockstep",
                "--duration",
                "36000",
                "--timeout",
                "60",
            ])
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .expect("spawn");
        let pid = wait_for_process(&run.id, name);
        std::thread::sleep(Duration::from_millis(300));
        // SAFETY: a process of our own test's stack.
        unsafe { libc::kill(pid, libc::SIGKILL) };
        // The others wait for it: they must notice the stop, not poll forever.
        let t0 = std::time::Instant::now();
        while child.try_wait().unwrap().is_none() {
            if t0.elapsed() > Duration::from_secs(30) {
                let _ = child.kill();
                panic!("{name} killed: the lockstep run did not end within 30 s");
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        let out = child.wait_with_output().unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(1), "{name}: {stderr}");
        assert!(
            stderr.contains(&format!("uav-{name} stopped (signal: 9 (SIGKILL))")),
            "{name}: {stderr}"
        );
        // Nothing of the stack lives on.
        for p in stack_pids(&run.id) {
            assert!(!alive(p), "{name} killed: process {p} outlived the run");
        }
        run.assert_nothing_left();
    }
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

/// A process of a summary, by name.
fn process<'a>(s: &'a Summary, name: &str) -> &'a run_files::ProcessSummary {
    s.process(name)
        .unwrap_or_else(|| panic!("no process {name}: {s:?}"))
}

/// The release accounting of a timer-released loop: every release due from
/// its first to its last either ran or was skipped, and the loop's own cycle
/// count is the timer's. Returns (first index, last index).
fn assert_releases_accounted(p: &run_files::ProcessSummary) -> (u64, u64) {
    let name = &p.name;
    let r = p
        .releases
        .unwrap_or_else(|| panic!("{name}: no release accounting: {p:?}"));
    let (first, last) = (r.first_index, r.last_index);
    assert_eq!(r.due, last - first + 1, "{name}: {r:?}");
    assert_eq!(
        r.ran + r.skipped,
        r.due,
        "{name}: releases that ran + skipped = releases due: {r:?}"
    );
    assert_eq!(r.ran, p.cycles, "{name}: {p:?}");
    (first, last)
}

/// Sample ticks that strictly increase, each a multiple of `every`: at most
/// one output per sample, never an older one.
fn assert_one_output_per_sample(ticks: &[u64], every: u64, what: &str) {
    assert!(!ticks.is_empty(), "{what}: no rows");
    assert!(
        ticks.iter().all(|t| t % every == 0),
        "{what}: off the sample grid"
    );
    if let Some(w) = ticks.windows(2).find(|w| w[1] <= w[0]) {
        panic!("{what}: tick {} after {}", w[1], w[0]);
    }
}

// What a preempted host changes is how many releases ran and how many were
// skipped, never their sum, the physics ticks or the recorded samples: the
// test asserts those, and the behaviour (it converges), not a rate.
#[test]
fn real_time_run_converges_with_three_processes_and_accounts_for_every_release() {
    let _lock = realtime_lock();
    let run = Run::new("rt");
    let duration_s = 15.0;
    let out = run_bounded(
        &mut run.run_cmd(&["--duration", "15"]),
        Duration::from_secs(90),
    );
    assert_success(&out, "real-time run");
    let s = run.summary();
    assert_eq!(s.mode, run_files::RunMode::Realtime);
    let err = s.final_position_error_m;
    assert!(err < 0.02, "final position error {err} m");
    // Started level 1.5 m away: the law never asks for more than about 8 degrees.
    let tilt = s.max_tilt_deg;
    assert!(tilt < 20.0, "tilt {tilt}");
    let procs = &s.processes;
    let pids: std::collections::HashSet<u32> = procs.iter().map(|p| p.pid).collect();
    assert_eq!(pids.len(), 3, "three distinct processes: {procs:?}");
    assert!(!pids.contains(&std::process::id()));
    // The plant: released on its grid from its first release to tick
    // N = physics_hz x duration, stepping physics through every release it
    // skipped. Its first release is tick 0 when it is up before the stack's
    // time origin (300 ms after the supervisor starts the processes; on a
    // loaded host it can be later, and the plant then joins its grid there).
    // Its last release is N, or later when a stall spans it (physics then
    // catches up with the clock before the loop sees it is done).
    let cfg = run.effective_config();
    let rates = cfg.rates();
    let plant = process(&s, "plant");
    let n = u64::from(rates.physics_hz) * duration_s as u64;
    let (first, last) = assert_releases_accounted(plant);
    assert!(
        first < n / 2,
        "the plant joined at release {first}: {plant:?}"
    );
    assert!(last >= n, "the plant's last release {last} < tick {n}");
    // The controllers, released on their own grids until the supervisor stops
    // them after the plant's last tick: their grids cover the whole flight.
    for (name, phase_us, hz) in [
        ("position", cfg.position.phase_us, rates.position_hz),
        ("attitude", cfg.attitude.phase_us, rates.attitude_hz),
    ] {
        let (_, last) = assert_releases_accounted(process(&s, name));
        assert!(
            phase_us as f64 * 1e-6 + (last + 1) as f64 / f64::from(hz) >= duration_s,
            "{name}: last release {last} before the end of the flight"
        );
    }
    // Physics ticks: a truth row on every `truth_hz` tick from the plant's
    // first release through its last, none missing, none twice.
    let truth = Csv::read(&run.out("truth.csv"));
    let ticks = truth.u64s("tick");
    let every = rates.divisor(rates.log_hz);
    let expected: Vec<u64> = (first.div_ceil(every)..=last / every)
        .map(|k| k * every)
        .collect();
    assert_eq!(
        (ticks.first(), ticks.last(), ticks.len()),
        (expected.first(), expected.last(), expected.len()),
        "truth rows from tick {first} through tick {last}"
    );
    assert!(ticks == expected, "truth rows every {every} physics ticks");
    assert!(
        ticks.contains(&n),
        "physics reached tick {n} = physics_hz x duration"
    );
    // Every sample recorded, nothing lost: sequence numbers without a gap in
    // every log, and as many commands and setpoints as the loops published.
    assert_contiguous(&truth.u64s("seq"), "truth seq");
    let actuator = Csv::read(&run.out("actuator.csv"));
    let setpoint = Csv::read(&run.out("setpoint.csv"));
    assert_contiguous(&actuator.u64s("seq"), "actuator seq");
    assert_contiguous(&setpoint.u64s("seq"), "setpoint seq");
    let rec = &s.recorder;
    for (topic, lost) in [
        ("truth", rec.truth_lost),
        ("setpoint", rec.setpoint_lost),
        ("actuator", rec.actuator_lost),
    ] {
        assert_eq!(lost, 0, "{topic}: {rec:?}");
    }
    assert_eq!(rec.truth_rows, ticks.len() as u64);
    // The plant counts the rows it published while catching up with skipped releases too.
    assert_eq!(rec.truth_rows, process(&s, "plant").published);
    assert_eq!(rec.actuator_rows, process(&s, "attitude").published);
    assert_eq!(rec.setpoint_rows, process(&s, "position").published);
    assert_the_end_is_no_fault(&run, n);
    run.assert_nothing_left();
}

/// A flight flown to its end `last_tick`: the plant said so (`flight_ended` at its last tick),
/// and the end left no input stale (the plant stops first, and its consumers take that for the
/// end). A noisy host may stall a producer past its consumer's timeout mid-flight: such an
/// input comes back, so every `input_stale` is followed by its `input_back`.
fn assert_the_end_is_no_fault(run: &Run, last_tick: u64) {
    let events =
        run_files::EventRow::read_all(&run.out("events.csv")).unwrap_or_else(|e| panic!("{e}"));
    let ended: Vec<_> = events.iter().filter(|e| e.kind == "flight_ended").collect();
    assert_eq!(ended.len(), 1, "{events:?}");
    assert_eq!(
        (ended[0].source.as_str(), ended[0].tick),
        ("plant", last_tick)
    );
    let mut stale = std::collections::BTreeMap::new();
    for e in &events {
        let input = (e.source.as_str(), e.subject.as_str());
        match e.kind.as_str() {
            "input_stale" => assert!(stale.insert(input, e).is_none(), "stale twice: {e:?}"),
            "input_back" => assert!(stale.remove(&input).is_some(), "back unstale: {e:?}"),
            _ => {}
        }
    }
    assert!(
        stale.is_empty(),
        "inputs left stale by a normal end: {stale:?}"
    );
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
        assert_eq!(
            serde_json::to_value(s.config.attitude_trigger).unwrap(),
            trigger
        );
        let err = s.final_position_error_m;
        assert!(err < 0.05, "{trigger}: final error {err} m");
        // The accounting: the plant always keeps its grid; a timer-triggered
        // controller accounts for every release, an event-triggered one has
        // no grid and computes at most once per sample, from the newest one.
        assert_releases_accounted(process(&s, "plant"));
        for name in ["position", "attitude"] {
            let p = process(&s, name);
            if trigger == "timer" {
                assert_releases_accounted(p);
            } else {
                assert!(p.releases.is_none(), "{name}: {p:?}");
            }
        }
        if trigger == "event" {
            let rates = run.effective_config().rates();
            let actuator = Csv::read(&run.out("actuator.csv")).u64s("tick");
            let setpoint = Csv::read(&run.out("setpoint.csv")).u64s("tick");
            let (imu, position) = (
                rates.divisor(rates.imu_hz),
                rates.divisor(rates.position_hz),
            );
            assert_one_output_per_sample(&actuator, imu, "actuator");
            assert_one_output_per_sample(&setpoint, position, "setpoint");
        }
        let rates = run.effective_config().rates();
        assert_the_end_is_no_fault(&run, u64::from(rates.physics_hz) * 10);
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
