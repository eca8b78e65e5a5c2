//! Fault injection on the real stack: real SIGKILLs of real processes,
//! detection, failsafe, restart, recovery; the supervisor's own death;
//! isolation from another Unix user. (Malformed samples: `tests/fuzz.rs`.)
//!
//! Bounds, and why. Where a time is the behaviour itself, the bound comes
//! from the configuration the test flies (read back from the run's
//! `config.toml`, never a literal) plus a slack for the host: these shared
//! hosts preempt a vCPU for 5-20 ms, sometimes longer, for minutes at a time.
//! * detection: the consumer's timeout for the dead producer's output
//!   (`attitude.setpoint_timeout_ms`, `attitude.imu_timeout_ms`,
//!   `plant.actuator_timeout_ms`) plus one consumer period (the cycle that
//!   sees the age), plus [`HOST_SLACK_MS`];
//! * restart: the restart backoff (set to 200 ms here, so that every
//!   failsafe is really exercised before the restarted process takes over)
//!   plus [`RESTART_SLACK_MS`] for the supervisor to see the exit, clean the
//!   dead node and spawn; back (the consumer sees fresh data again): that
//!   plus [`START_SLACK_MS`] for the new process to start and publish;
//! * tilt at most 15 degrees: level hold at hover thrust, or the last
//!   command held then hover thrust with zero torque, for a few hundred ms
//!   near hover tilts the vehicle by a fraction of a degree; the bound is an
//!   order above what was measured and far below a crash;
//! * what a fault cost (its deviation from the nominal flight) is the
//!   host's business and is not bounded here: the tests check that it is
//!   measured (present, finite, in the documented band, over a window in
//!   simulated time that starts at the kill's truth row), that the flight
//!   rejoined the nominal within a window of a few seconds, and that
//!   nothing crashed.

mod common;

use std::time::Duration;

use common::*;
use uav_report::run_files::{EventRow, FaultReport, TruthRow};

const FAULT_CONFIG: &str = "[supervisor]\nrestart_backoff_ms = 200.0\n";

/// Slack on a detection time for the host: five times the longest vCPU
/// stall these hosts usually show (20 ms). A consumer that did not apply its
/// timeout would report nothing before the restarted producer is back.
const HOST_SLACK_MS: f64 = 100.0;
/// Slack on a restart for the host and the supervisor (it polls its
/// children every 5 ms, then cleans the dead node's iceoryx2 resources and
/// forks and execs the process).
const RESTART_SLACK_MS: f64 = 1800.0;
/// Slack from a restart to the restarted process's first fresh output (exec,
/// configuration, real-time set-up, iceoryx2 node and ports, first release).
const START_SLACK_MS: f64 = 1000.0;

fn fly_with(run: &Run, args: &[&str], config: &str, limit_s: u64) -> Summary {
    fly_with_report(run, args, config, limit_s).0
}

/// [`fly_with`], and the report it printed.
fn fly_with_report(run: &Run, args: &[&str], config: &str, limit_s: u64) -> (Summary, String) {
    let cfg = run.config("faults.toml", config);
    let mut cmd = run.run_cmd(args);
    cmd.arg("--config").arg(&cfg);
    let out = run_bounded(&mut cmd, Duration::from_secs(limit_s));
    assert_success(&out, "faulted run");
    run.assert_nothing_left();
    (
        run.summary(),
        String::from_utf8_lossy(&out.stdout).to_string(),
    )
}

/// A time the supervisor measured for a fault; the test fails if it could not.
fn measured(f: &FaultReport, key: &str, v: Option<f64>) -> f64 {
    v.unwrap_or_else(|| panic!("fault has no {key}: {f:?}"))
}

/// The bound on detecting the death of `process`: the timeout of the
/// consumer that watches its output, plus that consumer's period, plus the
/// host's slack (see the top of the file).
fn detect_bound_ms(config: &uav_config::Config, process: &str) -> f64 {
    let period_ms = |hz: u32| 1e3 / f64::from(hz);
    let (timeout_ms, consumer_hz) = match process {
        // The attitude loop sees the setpoints go stale.
        "position" => (config.attitude.setpoint_timeout_ms, config.attitude.rate_hz),
        // The plant sees the actuator commands go stale.
        "attitude" => (config.plant.actuator_timeout_ms, config.plant.physics_hz),
        // The attitude loop sees the IMU go stale (first; the position loop
        // the camera, later).
        _ => (config.attitude.imu_timeout_ms, config.attitude.rate_hz),
    };
    timeout_ms + period_ms(consumer_hz) + HOST_SLACK_MS
}

/// The bounds on a restart and on the consumer seeing fresh data again.
fn restart_bounds_ms(config: &uav_config::Config) -> (f64, f64) {
    let restart = config.supervisor.restart_backoff_ms + RESTART_SLACK_MS;
    (restart, restart + START_SLACK_MS)
}

/// Checks one fault report against the bounds above.
fn assert_fault_handled(f: &FaultReport, config: &uav_config::Config) {
    let what = f.process.as_str();
    let detect = measured(f, "detect_ms", f.detect_ms);
    let bound = detect_bound_ms(config, what);
    assert!(
        detect <= bound,
        "{what}: detected after {detect} ms > {bound}: {f:?}"
    );
    assert!(f.failsafe, "{what}: no failsafe: {f:?}");
    let (restart_bound, back_bound) = restart_bounds_ms(config);
    let (restart, back) = (
        measured(f, "restart_ms", f.restart_ms),
        measured(f, "back_ms", f.back_ms),
    );
    assert!(
        restart >= config.supervisor.restart_backoff_ms && restart <= restart_bound,
        "{what}: restarted after {restart} ms, not within the backoff + {RESTART_SLACK_MS}: {f:?}"
    );
    assert!(back <= back_bound, "{what}: back after {back} ms: {f:?}");
    assert!(f.max_tilt_deg <= 15.0, "{what}: {f:?}");
    let rejoin = measured(f, "rejoin_s", f.rejoin_s);
    assert!(
        (0.0..=f.window_sim_s).contains(&rejoin),
        "{what}: rejoined after {rejoin} s, outside its window: {f:?}"
    );
}

/// The rejoin band the README documents: `max(5 mm, 2 x baseline_deviation_m)`.
fn documented_band_m(s: &Summary) -> f64 {
    0.005_f64.max(2.0 * s.baseline_deviation_m.expect("a baseline"))
}

/// What every fault of a run that flew reports against the nominal flight: the baseline and
/// each fault's deviation figures, measured and finite; the documented band; no crash.
fn assert_cost_measured(s: &Summary) {
    assert!(s.crashed.is_none() && s.diverged.is_none(), "{s:?}");
    let baseline = s.baseline_deviation_m.expect("a baseline deviation");
    assert!(baseline.is_finite() && baseline >= 0.0, "{s:?}");
    for f in &s.faults {
        for (key, v) in [
            ("deviation_at_kill_m", f.deviation_at_kill_m),
            ("max_deviation_m", f.max_deviation_m),
            ("max_tilt_deviation_deg", f.max_tilt_deviation_deg),
        ] {
            let v = measured(f, key, v);
            assert!(v.is_finite() && v >= 0.0, "{key} = {v}: {f:?}");
        }
        assert!(
            f.max_deviation_m >= f.deviation_at_kill_m,
            "the window starts at the kill: {f:?}"
        );
        assert_eq!(f.rejoin_band_m, documented_band_m(s), "{f:?}");
    }
}

/// Each fault's window is measured in simulated time: it starts at the tick of the last truth
/// row released (`sample_ns`) at or before its kill (the `kill_sent` event's wall clock) and
/// runs to the next kill's row, or to the last row.
fn assert_windows_in_simulated_time(run: &Run, s: &Summary) {
    let truth = TruthRow::read_all(&run.out("truth.csv")).unwrap_or_else(|e| panic!("{e}"));
    let events = EventRow::read_all(&run.out("events.csv")).unwrap_or_else(|e| panic!("{e}"));
    let kills: Vec<&EventRow> = events
        .iter()
        .filter(|e| e.kind == "kill_sent" && e.source == "supervisor")
        .collect();
    assert_eq!(kills.len(), s.faults.len(), "one fault per kill: {s:?}");
    let row_at = |wall_ns: u64| {
        truth
            .iter()
            .rposition(|r| r.sample_ns <= wall_ns)
            .expect("a truth row before the kill")
    };
    for (i, (f, k)) in s.faults.iter().zip(&kills).enumerate() {
        assert_eq!(f.process, k.subject, "{f:?}");
        let start = &truth[row_at(k.wall_ns)];
        let end = match kills.get(i + 1) {
            Some(next) => &truth[row_at(next.wall_ns)],
            None => truth.last().unwrap(),
        };
        assert_eq!(
            (f.kill_tick, f.kill_sim_s),
            (start.tick, start.t_s),
            "{f:?}"
        );
        // The same length, however it is rounded (ticks or times subtracted).
        assert!(
            (f.window_sim_s - (end.t_s - start.t_s)).abs() < 1e-9,
            "{f:?}"
        );
    }
}

#[test]
fn killing_each_process_mid_flight_is_detected_failsafed_restarted_and_recovered() {
    let _lock = realtime_lock();
    let run = Run::new("kill3");
    let (s, report) = fly_with_report(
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
    let faults = &s.faults;
    assert_eq!(faults.len(), 3, "{s:?}");
    assert_eq!(s.restarts, 3);
    let config = run.effective_config();
    for (f, process) in faults.iter().zip(["position", "attitude", "plant"]) {
        assert_eq!(f.process, process, "{f:?}");
        assert_fault_handled(f, &config);
        // The printed report lists it with its figures.
        let line = format!(
            "  fault: {process} killed at {:.2} s: detected {:.0} ms, exit seen {:.0} ms, restarted {:.0} ms, back {:.0} ms",
            f.kill_at_s,
            f.detect_ms.unwrap(),
            f.exit_seen_ms.unwrap(),
            f.restart_ms.unwrap(),
            f.back_ms.unwrap()
        );
        assert!(report.contains(&line), "no `{line}` in:\n{report}");
    }
    let v = &s.verdict.faults;
    assert_eq!(
        (v.count, v.detected, v.restarted, v.recovered),
        (3, 3, 3, 3),
        "{v:?}"
    );
    assert!(
        report.contains("  faults: 3 (3 detected, 3 restarted, 3 recovered)"),
        "{report}"
    );
    // What each kill cost, beside the baseline, measured against the nominal flight.
    assert_cost_measured(&s);
    assert_windows_in_simulated_time(&run, &s);
    assert!(s.final_position_error_m < 0.05, "{s:?}");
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
    // The killed plant's IMU went stale at the attitude loop (reported: a kill says nothing,
    // unlike the end of the flight, after which nothing stale is reported).
    let wall_ns = |r: &Vec<String>| r[events.col("wall_ns")].parse::<u64>().unwrap();
    let first_ns = |what: &str, about: &str| {
        let row = events
            .rows
            .iter()
            .find(|r| r[kind] == what && r[subject] == about);
        wall_ns(row.unwrap_or_else(|| panic!("no {what} about {about}")))
    };
    let (plant_killed_ns, ended_ns) = (
        first_ns("kill_sent", "plant"),
        first_ns("flight_ended", "plant"),
    );
    let stale: Vec<(&str, &str, u64)> = events
        .rows
        .iter()
        .filter(|r| r[kind] == "input_stale")
        .map(|r| {
            (
                r[events.col("source")].as_str(),
                r[subject].as_str(),
                wall_ns(r),
            )
        })
        .collect();
    assert!(
        stale.iter().any(
            |&(source, input, at)| (source, input) == ("attitude", "imu") && at > plant_killed_ns
        ),
        "no stale IMU after the plant's kill: {stale:?}"
    );
    assert!(
        stale.iter().all(|&(_, _, at)| at < ended_ns),
        "a stale input reported after the end of the flight: {stale:?}"
    );
    // The restarted plant resumed its saved state.
    assert!(
        events
            .rows
            .iter()
            .any(|r| r[kind] == "resumed_from_saved" && r[events.col("source")] == "plant")
    );
    // The flight log has no gap in simulated time (the world paused while the plant was
    // dead: the restarted plant resumed at its saved tick), the plant's downtime is a gap in
    // wall time only, after its kill, and no sample is lost.
    let truth = Csv::read(&run.out("truth.csv"));
    let t = truth.f64s("t");
    assert!(
        t.windows(2).all(|w| w[1] - w[0] < 0.0051),
        "truth.csv has a gap in simulated time"
    );
    let wall = truth.u64s("sample_ns");
    let backoff_ns = (config.supervisor.restart_backoff_ms * 1e6) as u64;
    let pauses: Vec<u64> = wall
        .windows(2)
        .filter(|w| w[1].saturating_sub(w[0]) > backoff_ns)
        .map(|w| w[0])
        .collect();
    let kill_ns: u64 = events
        .rows
        .iter()
        .find(|r| r[kind] == "kill_sent" && r[subject] == "plant")
        .map(|r| r[events.col("wall_ns")].parse().unwrap())
        .unwrap();
    assert!(
        pauses.iter().any(|p| p.abs_diff(kill_ns) < 1_000_000_000),
        "the plant's downtime after its kill is a pause in wall time: {pauses:?} vs {kill_ns}"
    );
    assert_eq!(s.recorder.truth_lost, 0);
    assert_eq!(s.recorder.actuator_lost, 0);
    assert_instances_add_up(&run, &s);
    // Each producer was killed once: two instances of each in the recorder's accounting, and
    // none lost a sample outside its downtime.
    assert_each_instance_recorded_without_loss(&s, 2);
}

/// Every topic the recorder writes (`truth` from the plant, `setpoint` from the position loop,
/// `actuator` from the attitude loop) has `instances` entries 0, 1, ... of its producer, each
/// a publisher of its own, each starting at seq 0 with no gap up to its last sample (every
/// sample an instance published before its death reached the flight log, and the next
/// instance's first one is its seq 0), nothing malformed, and the topic's totals are their sums.
fn assert_each_instance_recorded_without_loss(s: &Summary, instances: u64) {
    let r = &s.recorder;
    for (topic, rows, lost) in [
        ("truth", r.truth_rows, r.truth_lost),
        ("setpoint", r.setpoint_rows, r.setpoint_lost),
        ("actuator", r.actuator_rows, r.actuator_lost),
    ] {
        let list = &r.instances[topic];
        let seen: Vec<(u64, u64)> = list.iter().map(|c| (c.publisher, c.instance)).collect();
        let expected: Vec<(u64, u64)> = (0..instances).map(|i| (i, i)).collect();
        assert_eq!(seen, expected, "{topic}: {list:?}");
        for c in list {
            assert_eq!(c.lost, 0, "{topic} instance {}: {c:?}", c.instance);
            assert_eq!(c.first_seq, 0, "{topic}: {c:?}");
            assert_eq!(c.malformed, 0, "{topic}: {c:?}");
            assert!(c.rows > 0, "{topic}: {c:?}");
            assert_eq!(c.last_seq + 1, c.rows, "{topic}: a gap in {c:?}");
        }
        assert_eq!(list.iter().map(|c| c.rows).sum::<u64>(), rows, "{topic}");
        assert_eq!(list.iter().map(|c| c.lost).sum::<u64>(), lost, "{topic}");
    }
    // The events too: each publisher's (every process start, the supervisor) from seq 0
    // without a gap, and their rows are events.csv's.
    let events = &r.instances["events"];
    for c in events {
        assert_eq!((c.lost, c.first_seq), (0, 0), "events: {events:?}");
        assert_eq!(c.last_seq + 1, c.rows, "events: a gap in {c:?}");
    }
    assert_eq!(events.iter().map(|c| c.rows).sum::<u64>(), r.events_rows);
    assert_eq!(r.events_lost, 0);
}

/// The interval logs write their times in ms (three decimals of a second): how far one
/// interval's start may read from the previous one's end when nothing lies between them.
const LOG_TIME_RESOLUTION_S: f64 = 2e-3;

/// Every process's figures are the sum of its instances', read from the instances' own files:
/// cycles, published, skipped releases, and every histogram (merged interval log against the
/// instances' interval logs, each a run of contiguous intervals: nothing dropped between two);
/// a killed instance's figures are incomplete and say from when (`unrecorded_ms`). How much
/// that is, about a second by design, is measured, not asserted here (a busy host delays the
/// writer thread).
fn assert_instances_add_up(run: &Run, s: &Summary) {
    use uav_report::latency::{intervals_of, read_process_report};
    for p in &s.processes {
        let name = p.name.as_str();
        assert_eq!(p.instances.len() as u64, p.restarts + 1, "{name}: {p:?}");
        let sum = |f: fn(&uav_report::run_files::InstanceSummary) -> u64| {
            p.instances.iter().map(f).sum::<u64>()
        };
        assert_eq!(p.cycles, sum(|i| i.cycles), "{name}");
        assert_eq!(p.published, sum(|i| i.published), "{name}");
        assert_eq!(p.skipped_releases, sum(|i| i.skipped_releases), "{name}");
        let report = read_process_report(&run.out(""), name).unwrap();
        for (metric, m) in &report.loops[0].metrics {
            let merged = intervals_of(&std::fs::read_to_string(run.out(&m.hlog)).unwrap()).unwrap();
            let merged_n: u64 = merged.iter().map(|(_, _, h)| h.len()).sum();
            assert_eq!(merged_n, m.p.n, "{name} {metric}: the log and its report");
            let mut each = 0;
            for i in &p.instances {
                let path = run.out(&format!("instances/{name}-{}/{}", i.instance, m.hlog));
                let text = std::fs::read_to_string(&path).unwrap();
                let intervals = intervals_of(&text).unwrap();
                for w in intervals.windows(2) {
                    let (end, next) = ((w[0].0 + w[0].1).as_secs_f64(), w[1].0.as_secs_f64());
                    assert!(
                        (next - end).abs() <= LOG_TIME_RESOLUTION_S,
                        "{}: a gap between intervals ({end} s to {next} s)",
                        path.display()
                    );
                }
                let n: u64 = intervals.iter().map(|(_, _, h)| h.len()).sum();
                assert_eq!(Some(&n), i.samples.get(metric), "{}", path.display());
                each += n;
            }
            assert_eq!(
                merged_n, each,
                "{name} {metric}: merged = sum of the instances"
            );
        }
        for i in &p.instances {
            if p.restarts > 0 && i.instance < p.restarts as u32 {
                // killed: incomplete, and its loss said
                assert!(!i.complete, "{name} {}: {i:?}", i.instance);
                let lost = i.unrecorded_ms.unwrap_or_else(|| panic!("{name}: {i:?}"));
                assert!(
                    lost >= 0.0,
                    "{name} {}: {lost} ms unrecorded: {i:?}",
                    i.instance
                );
                assert!(
                    i.cycles > 0,
                    "{name}: a killed instance kept its figures: {i:?}"
                );
            } else {
                assert!(i.complete, "{name} {}: {i:?}", i.instance);
                assert_eq!(i.unrecorded_ms, None);
            }
        }
    }
}

#[test]
fn the_position_loop_restarts_bumpless_from_its_saved_virtual_states() {
    let _lock = realtime_lock();
    let run = Run::new("bump");
    // Early, while q and w are far from their rest values. The saved states
    // may be up to 5 s old when the restarted loop reads them (the default
    // 1 s is well above a restart, but a restart's time is the host's): this
    // test is about resuming, not about the age limit.
    let config = format!("{FAULT_CONFIG}[position]\nresume_max_age_ms = 5000.0\n");
    let s = fly_with(
        &run,
        &["--duration", "8", "--kill", "position@1.5"],
        &config,
        60,
    );
    let kill_at = s.faults[0].kill_at_s;
    let sp = Csv::read(&run.out("setpoint.csv"));
    let t = sp.f64s("t");
    let before = t.iter().rposition(|x| *x < kill_at).unwrap();
    let after = before + 1;
    // No setpoint for at least the restart backoff (a slow host only makes
    // the gap longer).
    let backoff_s = run.effective_config().supervisor.restart_backoff_ms * 1e-3;
    assert!(
        t[after] - t[before] > backoff_s,
        "a restart gap of at least {backoff_s} s is expected: {} .. {}",
        t[before],
        t[after]
    );
    // Bumpless: the first setpoint after the restart is what the law (15)
    // gives from the saved virtual states, run exactly over the gap with the
    // last position held (as an uninterrupted loop would have run them), and
    // far from what a fresh start as Proposition 1 (q = xi, w = 0) gives.
    // How long the gap is belongs to the host: the comparison holds for any.
    // (The loop saves after it publishes: a kill in between leaves the
    // previous cycle's states, so the one before also counts as resumed.)
    let col = |name: &str, i: usize| sp.rows[i][sp.col(name)].parse::<f64>().unwrap();
    let vec3 = |prefix: &str, i: usize| {
        nalgebra::Vector3::new(
            col(&format!("{prefix}x"), i),
            col(&format!("{prefix}y"), i),
            col(&format!("{prefix}z"), i),
        )
    };
    let thrust_vector = |i: usize| {
        nalgebra::Vector3::new(col("rd13", i), col("rd23", i), col("rd33", i)) * col("T", i)
    };
    let truth = Csv::read(&run.out("truth.csv"));
    let tick_col = truth.col("tick");
    let position_at = |tick: u64| {
        let row = truth
            .rows
            .iter()
            .find(|r| r[tick_col].parse::<u64>().unwrap() == tick)
            .unwrap_or_else(|| panic!("no truth row at tick {tick}"));
        let v = |c: &str| row[truth.col(c)].parse::<f64>().unwrap();
        nalgebra::Vector3::new(v("x"), v("y"), v("z"))
    };
    let cfg = run.effective_config();
    let ticks = sp.u64s("tick");
    let xi_after = position_at(ticks[after]);
    let resumed_from = |saved: usize| {
        let state = uav_math::position::VirtualState {
            q_m: vec3("q", saved),
            w_m: vec3("w", saved),
            held_pos_m: position_at(ticks[saved]),
        };
        let mut law = uav_math::position::PositionController::resume(
            cfg.position_gains(),
            cfg.vehicle(),
            state,
        );
        let dt_s = cfg.rates().ticks_to_s(ticks[after] - ticks[saved]);
        let sp = law.update(xi_after, dt_s);
        let n = sp.rd * nalgebra::Vector3::z() * sp.thrust_n;
        (n, *law.state())
    };
    let n_after = thrust_vector(after);
    let resumed = [before, before - 1].into_iter().find(|&saved| {
        let (n, state) = resumed_from(saved);
        (n - n_after).norm() < 1e-9
            && (state.q_m - vec3("q", after)).norm() < 1e-12
            && (state.w_m - vec3("w", after)).norm() < 1e-12
    });
    let fresh = {
        let mut law = uav_math::position::PositionController::new(
            cfg.position_gains(),
            cfg.vehicle(),
            xi_after,
        );
        let sp = law.update(xi_after, 0.0);
        sp.rd * nalgebra::Vector3::z() * sp.thrust_n
    };
    let fresh_jump = (fresh - resumed_from(before).0).norm();
    assert!(
        fresh_jump > 0.5,
        "the test needs a state far from rest: a fresh start is only {fresh_jump} N from a resumed one"
    );
    assert!(
        resumed.is_some(),
        "the first setpoint after the restart ({n_after:?}) is not the law run on from the saved states {:?} (a fresh start: {fresh:?})",
        resumed_from(before).0
    );
    let events = Csv::read(&run.out("events.csv"));
    assert!(
        events
            .rows
            .iter()
            .any(|r| r[events.col("kind")] == "resumed_from_saved"
                && r[events.col("source")] == "position")
    );
    // While the position loop was dead the attitude loop flew its failsafe setpoint: those
    // commands say so, name no setpoint, and stay out of the plant's end_to_end_camera
    // (every applied command is in end_to_end_imu; only those from a position-loop setpoint
    // are in end_to_end_camera).
    let actuator = uav_report::run_files::ActuatorRow::read_all(&run.out("actuator.csv")).unwrap();
    let failsafe: Vec<_> = actuator.iter().filter(|a| a.setpoint_failsafe).collect();
    assert!(
        !failsafe.is_empty(),
        "no command from the failsafe setpoint"
    );
    assert!(failsafe.iter().all(|a| a.setpoint_tick == 0));
    let plant: uav_report::run_files::ProcessLatencyReport =
        uav_report::run_files::read_json(&run.out("plant.latency.json")).unwrap();
    let n = |metric: &str| plant.loops[0].metrics[metric].p.n;
    let (imu, camera) = (n("end_to_end_imu"), n("end_to_end_camera"));
    assert!(
        imu > camera && imu - camera <= failsafe.len() as u64,
        "applied commands {imu}, from a position-loop setpoint {camera}, from the failsafe {}",
        failsafe.len()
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
    assert_eq!(s.restarts, 1, "{s:?}");
    let f = &s.faults[0];
    assert_eq!(f.process, "attitude");
    assert!(f.external);
    assert!(f.restart_ms.is_some() && f.back_ms.is_some(), "{f:?}");
    assert_cost_measured(&s);
    assert!(s.final_position_error_m < 0.05);
    run.assert_nothing_left();
}

#[test]
fn a_plant_that_exits_0_before_the_end_of_the_flight_fails_the_run() {
    let _lock = realtime_lock();
    let run = Run::new("early");
    let cfg = run.config("faults.toml", FAULT_CONFIG);
    let mut cmd = run.run_cmd(&["--duration", "10", "--config"]);
    cmd.arg(&cfg);
    let handle = std::thread::spawn(move || run_bounded(&mut cmd, Duration::from_secs(60)));
    let plant = wait_for_process(&run.id, "plant");
    std::thread::sleep(Duration::from_secs(2));
    // SAFETY: SIGTERM to the stack's plant: it stops cleanly, with status 0, 8 s early.
    assert_eq!(unsafe { libc::kill(plant, libc::SIGTERM) }, 0);
    let out = handle.join().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    assert!(
        stderr.contains("uav-plant exited with status 0 before the end of the flight"),
        "{stderr}"
    );
    // What was flown is still written.
    assert!(run.summary().duration_s < 9.0);
    run.assert_nothing_left();
}

#[test]
fn a_chaos_run_with_a_fixed_seed_survives_every_kill() {
    let _lock = realtime_lock();
    let run = Run::new("chaos");
    // Seed 3977: six kills, each process twice, at least 2.1 s apart. A
    // kill's restart must be back before the next kill (the fault's window
    // ends there): it takes about 0.1 s, and seed 7's 1.2 s gap left a slow
    // host less room than the restart bounds above allow.
    // A restart faster than the consumer's timeout (the position loop back within the
    // setpoint's 60 ms) is never seen stale, so nothing would be "detected": the 200 ms
    // backoff makes every outage outlast every timeout, whatever the host's timing.
    let s = fly_with(
        &run,
        &["--duration", "18", "--chaos", "6", "--seed", "3977"],
        "[supervisor]\nmax_restarts = 10\nrestart_backoff_ms = 200.0\n",
        90,
    );
    let faults = &s.faults;
    assert_eq!(faults.len(), 6);
    assert_eq!(s.restarts, 6);
    for process in ["position", "attitude", "plant"] {
        assert_eq!(
            faults.iter().filter(|f| f.process == process).count(),
            2,
            "{process}: {faults:?}"
        );
    }
    for f in faults {
        assert!(
            f.detect_ms.is_some() && f.restart_ms.is_some() && f.back_ms.is_some(),
            "{f:?}"
        );
        assert!(f.max_tilt_deg <= 15.0, "{f:?}");
    }
    assert_cost_measured(&s);
    assert_windows_in_simulated_time(&run, &s);
    assert!(s.final_position_error_m < 0.05, "{s:?}");
}

#[test]
fn the_lockstep_stack_flies_its_nominal_flight_so_its_baseline_deviation_is_zero() {
    // The nominal is `uav-stack sim` of the same configuration, compared tick by tick: the
    // lockstep stack equals it to the last bit. A start 1.5 m away and 30 degrees over, so
    // that the flight moves and the comparison means something.
    let run = Run::new("nomls");
    let cfg = run.config("tilted.toml", &rotated_start_toml(30.0, [1.0, 1.0, 0.0]));
    let mut cmd = run.run_cmd(&["--mode", "lockstep", "--duration", "4", "--config"]);
    cmd.arg(&cfg);
    assert_success(
        &run_bounded(&mut cmd, Duration::from_secs(60)),
        "lockstep run",
    );
    let s = run.summary();
    assert_eq!(s.baseline_deviation_m, Some(0.0), "{s:?}");
    assert!(s.crashed.is_none() && s.faults.is_empty());
    // Untyped, as the README names them: both keys are there, `crashed` null.
    let json = run.summary_json();
    assert_eq!(json["baseline_deviation_m"], serde_json::json!(0.0));
    assert!(json.as_object().unwrap().contains_key("crashed"));
    assert!(json["crashed"].is_null());
    let truth = Csv::read(&run.out("truth.csv"));
    assert!(truth.rows.len() > 700, "{} rows", truth.rows.len());
}

#[test]
fn too_many_restarts_stop_the_run_with_a_clear_error() {
    let _lock = realtime_lock();
    let run = Run::new("many");
    let cfg = run.config(
        "strict.toml",
        "[supervisor]\nmax_restarts = 1\nrestart_window_s = 30.0\n",
    );
    // The second kill needs the restarted process: 3 s after the first is
    // more than the restart bounds above.
    let mut cmd = run.run_cmd(&[
        "--duration",
        "8",
        "--kill",
        "attitude@2",
        "--kill",
        "attitude@5",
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
fn the_supervisors_death_takes_every_process_with_it_and_clean_removes_the_rest() {
    let _lock = realtime_lock();
    let run = Run::new("sup");
    let mut sup = spawn_quiet(&mut run.run_cmd(&["--duration", "60"]));
    let pids = wait_for_stack(&run.id);
    // Let the flight log grow to more than 200 complete rows (1 s of flight;
    // polled, since how soon is the host's business).
    let columns = run_files::TRUTH_COLUMNS.split(',').count();
    let complete_rows = || {
        std::fs::read_to_string(run.out("truth.csv"))
            .map(|text| {
                text.lines()
                    .skip(1)
                    .filter(|l| l.split(',').count() == columns)
                    .count()
            })
            .unwrap_or(0)
    };
    let started = std::time::Instant::now();
    while complete_rows() <= 200 {
        assert!(
            started.elapsed() < Duration::from_secs(30),
            "the flight log did not grow: {} rows",
            complete_rows()
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    sup.kill().unwrap(); // SIGKILL
    let _ = sup.wait();
    // Hold the dead run's id at once, so that no other test's `uav-stack run` (each cleans
    // what dead runs of this user left) removes its files before we look at them.
    let hold =
        uav_runtime::run_root::RunLock::shared(&run.id).expect("the dead run's lock is free");
    // PDEATHSIG kills the children at once; without it the plant would fly
    // on for the rest of its 60 s and the controllers until stopped. 10 s is
    // a bound for a slow host, not a figure.
    let killed = std::time::Instant::now();
    while pids.iter().any(|p| alive(*p)) && killed.elapsed() < Duration::from_secs(10) {
        std::thread::sleep(Duration::from_millis(10));
    }
    let took = killed.elapsed();
    assert!(
        pids.iter().all(|p| !alive(*p)),
        "still alive after {took:?}: {pids:?}"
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
    drop(hold);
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

/// Needs root, to create a second user and act as it: run by the root pass
/// of `.ci/run`, skipped (saying so) by an unprivileged user.
#[test]
fn another_unix_user_cannot_open_the_stacks_shared_memory_needs_root() {
    // SAFETY: getuid has no preconditions.
    if unsafe { libc::getuid() } != 0 {
        eprintln!(
            "SKIPPED another_unix_user_cannot_open_the_stacks_shared_memory_needs_root: needs root to create a second user"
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
    // As root the test runs: a root that cannot make a user is a broken set-up.
    assert!(has_user, "root could not create the user {user} (useradd)");
    let run = Run::new("user");
    let mut stack = start_background_stack(&run);
    let files: Vec<String> = uav_runtime::ipc::leftovers(&run.id);
    let shm: Vec<&String> = files.iter().filter(|f| is_shm_segment(f)).collect();
    assert!(shm.len() > 5, "the stack's shared memory: {shm:?}");
    for f in &files {
        // Node directories appear and go; what exists must be owner-only.
        let Ok(meta) = std::fs::metadata(f) else {
            continue;
        };
        let mode = std::os::unix::fs::PermissionsExt::mode(&meta.permissions());
        if is_shm_segment(f) {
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
