//! `uav-stack replay RUN_DIR` on real runs: the setpoints and commands of a real-time run,
//! recomputed from the samples its loops used, are identical to the recorded ones to the last
//! bit, one for one with the CSV rows; a command altered by one bit in a copy of the run is
//! reported as the first difference, with its tick, instance and field, and exit status 5;
//! killed and restarted loops (a resumed position loop, a restarted attitude loop) replay too;
//! a lockstep run replays; a directory that is not a run is a clear error. The parameter
//! changes are tested on a synthetic log in `services/src/tools/replay.rs`.

mod common;

use std::path::Path;
use std::time::{Duration, Instant};

use common::*;
use serde_json::Value;

const LIMIT: Duration = Duration::from_secs(120);

/// Status of `uav-stack replay` on a difference (README, "Exit statuses").
const DIFFERS: i32 = 5;

/// `uav-stack replay --json DIR`: its exit status and report.
fn replay(dir: &Path) -> (i32, Value) {
    let started = Instant::now();
    let out = run_bounded(
        uav_stack().arg("replay").arg("--json").arg(dir),
        Duration::from_secs(60),
    );
    eprintln!(
        "replay of {} took {:.3} s",
        dir.display(),
        started.elapsed().as_secs_f64()
    );
    let status = out.status.code().expect("replay exited");
    let report = serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
        panic!(
            "replay printed no JSON report ({e}), status {status}:\nstdout: {}\nstderr: {}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        )
    });
    (status, report)
}

fn u64_of(v: &Value) -> u64 {
    v.as_u64().unwrap_or_else(|| panic!("not a count: {v}"))
}

/// Outputs of one loop that replay could not verify, summed over the reasons.
fn not_verified(l: &Value) -> u64 {
    l["not_verified"]
        .as_object()
        .unwrap()
        .values()
        .map(|n| u64_of(&n["count"]))
        .sum()
}

/// Every output of `loop_` accounted for: one per row of `csv`, each compared or not
/// verified, and every compared one identical.
fn assert_accounted(run: &Run, report: &Value, loop_: &str, csv: &str) -> u64 {
    let l = &report[loop_];
    let rows = Csv::read(&run.out(csv)).0.rows.len() as u64;
    assert_eq!(u64_of(&l["rows"]), rows, "{loop_}: {l:#}");
    assert_eq!(
        u64_of(&l["compared"]) + not_verified(l),
        rows,
        "{loop_}: {l:#}"
    );
    assert_eq!(l["identical"], l["compared"], "{loop_}: {l:#}");
    assert_eq!(u64_of(&l["differing"]), 0, "{loop_}: {l:#}");
    u64_of(&l["compared"])
}

/// Whether the recorder lost or left out nothing (`summary.json`'s counts, as replay read
/// them): then nothing may go unverified.
fn recorder_lost_nothing(report: &Value) -> bool {
    report["recorder_lost"]
        .as_object()
        .is_some_and(|m| m.is_empty())
}

/// Copies what replay reads of a run directory into `to`.
fn copy_log(from: &Path, to: &Path) {
    let _ = std::fs::remove_dir_all(to);
    std::fs::create_dir_all(to).unwrap();
    for f in [
        "config.toml",
        "summary.json",
        "imu.csv",
        "camera.csv",
        "setpoint.csv",
        "actuator.csv",
        "events.csv",
    ] {
        std::fs::copy(from.join(f), to.join(f)).unwrap_or_else(|e| panic!("{f}: {e}"));
    }
}

#[test]
fn a_real_time_run_replays_identical_and_a_torque_altered_by_one_bit_is_the_first_difference() {
    let run = Run::new("rpl");
    {
        let _lock = realtime_lock();
        let out = run_bounded(&mut run.run_cmd(&["--duration", "6"]), LIMIT);
        assert_success(&out, "uav-stack run");
    }
    let (status, report) = replay(&run.path("out"));
    assert_eq!(status, 0, "{report:#}");
    assert_eq!(report["first_difference"], Value::Null, "{report:#}");
    assert_eq!(report["mode"], "realtime");
    let setpoints = assert_accounted(&run, &report, "position", "setpoint.csv");
    let commands = assert_accounted(&run, &report, "attitude", "actuator.csv");
    eprintln!("6 s real time: {setpoints} setpoints and {commands} commands identical");
    if recorder_lost_nothing(&report) {
        for l in ["position", "attitude"] {
            assert_eq!(not_verified(&report[l]), 0, "{l}: {report:#}");
        }
    }
    assert!(setpoints > 200 && commands > 4000, "{report:#}");

    // One bit of one torque, in a copy of the run: a command from the middle of the flight
    // that replay compared (a tracking command whose inputs are all in the log).
    let altered = run.path("altered");
    copy_log(&run.path("out"), &altered);
    let mut csv = Csv::read(&altered.join("actuator.csv")).0;
    let (tauy, failsafe) = (
        csv.col("tauy").unwrap(),
        csv.col("setpoint_failsafe").unwrap(),
    );
    let k = (csv.rows.len() / 2..csv.rows.len())
        .find(|k| csv.rows[*k][failsafe] == "0")
        .expect("a tracking command");
    let original: f64 = csv.rows[k][tauy].parse().unwrap();
    let flipped = f64::from_bits(original.to_bits() ^ 1);
    csv.rows[k][tauy] = format!("{flipped:e}");
    let row = csv.rows[k].clone();
    let text: Vec<String> = std::iter::once(csv.columns.join(","))
        .chain(csv.rows.iter().map(|r| r.join(",")))
        .collect();
    std::fs::write(altered.join("actuator.csv"), text.join("\n") + "\n").unwrap();
    let (status, report) = replay(&altered);
    assert_eq!(status, DIFFERS, "{report:#}");
    let d = &report["first_difference"];
    let cell = |name: &str| row[csv.col(name).unwrap()].parse::<u64>().unwrap();
    assert_eq!(d["output"], "attitude", "{d:#}");
    assert_eq!(d["field"], "tauy", "{d:#}");
    assert_eq!(u64_of(&d["tick"]), cell("tick"), "{d:#}");
    assert_eq!(u64_of(&d["seq"]), cell("seq"), "{d:#}");
    assert_eq!(u64_of(&d["instance"]), cell("instance"), "{d:#}");
    assert_eq!(d["t_s"].as_f64().unwrap(), row[0].parse::<f64>().unwrap());
    assert_eq!(d["recorded"].as_f64().unwrap().to_bits(), flipped.to_bits());
    assert_eq!(
        d["recomputed"].as_f64().unwrap().to_bits(),
        original.to_bits()
    );
    // only that command differs; the position loop is untouched
    assert_eq!(u64_of(&report["attitude"]["differing"]), 1, "{report:#}");
    assert_eq!(report["position"]["first_difference"], Value::Null);
    // and a person reads it in one line on stderr, the report on stdout
    let out = run_bounded(
        uav_stack().arg("replay").arg(&altered),
        Duration::from_secs(60),
    );
    assert_eq!(out.status.code(), Some(DIFFERS));
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("result: differs"), "{stdout}");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("first difference: attitude command")
            && stderr.contains(&format!("tick {}", cell("tick")))
            && stderr.contains("tauy"),
        "{stderr}"
    );
}

#[test]
fn killed_and_restarted_loops_replay_each_start_on_its_own() {
    let run = Run::new("rplkill");
    {
        let _lock = realtime_lock();
        let out = run_bounded(
            &mut run.run_cmd(&[
                "--duration",
                "6",
                "--kill",
                "position@2",
                "--kill",
                "attitude@4",
            ]),
            LIMIT,
        );
        assert_success(&out, "uav-stack run");
    }
    let (status, report) = replay(&run.path("out"));
    assert_eq!(status, 0, "{report:#}");
    let setpoints = assert_accounted(&run, &report, "position", "setpoint.csv");
    let commands = assert_accounted(&run, &report, "attitude", "actuator.csv");
    assert_eq!(u64_of(&report["position"]["instances"]), 2, "{report:#}");
    assert_eq!(u64_of(&report["attitude"]["instances"]), 2, "{report:#}");
    // The setpoint gap was flown on the failsafe setpoint, replayed too.
    assert!(u64_of(&report["attitude"]["failsafe"]) > 0, "{report:#}");
    // What the kills may make unverifiable: a dead loop's last samples, which the recorder
    // may not have drained before its node was cleaned (so the resumed state or a setpoint
    // is missing); a handful at most, each said.
    let allowed = [
        "the saved state it resumed from is not in the log",
        "its setpoint is not in setpoint.csv",
        "a failsafe command whose yaw comes from a setpoint not in setpoint.csv",
    ];
    for l in ["position", "attitude"] {
        for (why, n) in report[l]["not_verified"].as_object().unwrap() {
            assert!(allowed.contains(&why.as_str()), "{l}: {why}: {report:#}");
            assert!(u64_of(&n["count"]) <= 50, "{l}: {why}: {report:#}");
        }
    }
    eprintln!(
        "killed and restarted: {setpoints} setpoints and {commands} commands identical; not \
         verified: {} and {}",
        report["position"]["not_verified"], report["attitude"]["not_verified"]
    );
}

#[test]
fn a_lockstep_run_replays_identical() {
    let run = Run::new("rplls");
    let out = run_bounded(
        &mut run.run_cmd(&["--mode", "lockstep", "--duration", "3"]),
        LIMIT,
    );
    assert_success(&out, "uav-stack run --mode lockstep");
    let (status, report) = replay(&run.path("out"));
    assert_eq!(status, 0, "{report:#}");
    assert_eq!(report["mode"], "lockstep");
    for (l, csv) in [("position", "setpoint.csv"), ("attitude", "actuator.csv")] {
        let compared = assert_accounted(&run, &report, l, csv);
        assert_eq!(not_verified(&report[l]), 0, "{l}: {report:#}");
        assert!(compared > 0);
    }
}

#[test]
fn replay_of_a_directory_that_is_not_a_run_says_so_with_status_1() {
    let dir = scratch("replay", "not-a-run");
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    for target in [dir.clone(), dir.join("missing")] {
        let out = run_bounded(
            uav_stack().arg("replay").arg(&target),
            Duration::from_secs(30),
        );
        assert_eq!(out.status.code(), Some(1), "{out:?}");
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(
            stderr.contains("is not a run directory of `uav-stack run`"),
            "{stderr}"
        );
    }
}
