//! The lockstep flight log held in memory (`[recorder] lockstep_buffer_mb`): a lockstep run
//! whose recorder held its samples and wrote them after the stop, or reached its bound
//! mid-flight, has the files of one that streamed them (`lockstep_buffer_mb = 0`), and a
//! SIGKILLed supervisor leaves no corrupt file.
//!
//! Two runs are the same flight to the last bit (lockstep equals `sim`, tests/stack.rs), but
//! their wall-clock fields differ (each sample's `sample_ns` and `publish_ns`, an event's `t`):
//! every other field is compared as text, byte for byte. The library's recorder tests feed the
//! same samples through both writers and compare whole files.

mod common;

use std::collections::BTreeMap;
use std::path::Path;
use std::time::{Duration, Instant};

use common::python_mcap::{python, read_mcap};
use common::*;
use serde_json::Value;

/// The recorder's CSV files.
const CSVS: [&str; 6] = [
    "truth.csv",
    "setpoint.csv",
    "actuator.csv",
    "events.csv",
    "imu.csv",
    "camera.csv",
];

/// Columns that hold a wall-clock time (`CLOCK_MONOTONIC`), different in every run.
const WALL_CLOCK_COLUMNS: [&str; 4] = ["sample_ns", "publish_ns", "setpoint_sample_ns", "wall_ns"];

/// Payload fields of the MCAP messages that hold a wall-clock time.
const WALL_CLOCK_FIELDS: [&str; 4] = ["sample_ns", "publish_ns", "setpoint_sample_ns", "timestamp"];

/// A lockstep run of `duration_s` with `[recorder] lockstep_buffer_mb = mb`.
fn fly(tag: &str, mb: u64, duration_s: &str) -> Run {
    let run = Run::new(tag);
    let cfg = run.config(
        "recorder.toml",
        &format!("[recorder]\nlockstep_buffer_mb = {mb}\n"),
    );
    let out = run_bounded(
        run.run_cmd(&["--mode", "lockstep", "--duration", duration_s, "--config"])
            .arg(&cfg),
        Duration::from_secs(120),
    );
    assert_success(&out, &format!("uav-stack run ({tag})"));
    run
}

/// A CSV's lines with the wall-clock fields blanked (`events.csv`'s `t` too).
fn without_wall_clock(path: &Path) -> Vec<String> {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut lines = text.lines();
    let header = lines.next().expect("a header").to_string();
    let events = path.ends_with("events.csv");
    let blank: Vec<bool> = header
        .split(',')
        .map(|c| WALL_CLOCK_COLUMNS.contains(&c) || (events && c == "t"))
        .collect();
    assert!(
        blank.iter().any(|b| *b),
        "{}: no wall-clock column",
        path.display()
    );
    let mut out = vec![header];
    for line in lines {
        let fields: Vec<&str> = line
            .split(',')
            .zip(&blank)
            .map(|(f, b)| if *b { "-" } else { f })
            .collect();
        out.push(fields.join(","));
    }
    out
}

/// Events of different processes arrive in the order the processes happened to start in (a
/// race of the start-up, not of the recorder): they are compared as a set.
fn in_a_fixed_order(topic: &str, mut rows: Vec<String>) -> Vec<String> {
    if topic.contains("events") {
        rows[1..].sort();
    }
    rows
}

fn assert_same_csvs(held: &Run, streamed: &Run) {
    for csv in CSVS {
        let (a, b) = (
            in_a_fixed_order(csv, without_wall_clock(&held.out(csv))),
            in_a_fixed_order(csv, without_wall_clock(&streamed.out(csv))),
        );
        assert!(a.len() > 1, "{csv}: no rows");
        assert_eq!(a.len(), b.len(), "{csv}: row counts");
        for (k, (ra, rb)) in a.iter().zip(&b).enumerate() {
            assert_eq!(ra, rb, "{csv}: line {k}");
        }
    }
}

/// The recorder's counts that do not depend on how it wrote: rows, losses, malformed samples,
/// per-instance accounting, MCAP messages per channel.
fn assert_same_counts(held: &Summary, streamed: &Summary) {
    let (a, b) = (&held.recorder, &streamed.recorder);
    let rows = |r: &run_files::RecorderCounts| {
        [
            r.truth_rows,
            r.setpoint_rows,
            r.actuator_rows,
            r.events_rows,
            r.imu_rows,
            r.camera_rows,
        ]
    };
    let lost = |r: &run_files::RecorderCounts| {
        [
            r.truth_lost,
            r.setpoint_lost,
            r.actuator_lost,
            r.events_lost,
            r.imu_lost,
            r.camera_lost,
            r.setpoint_malformed,
            r.actuator_malformed,
            r.imu_malformed,
            r.camera_malformed,
            r.mcap_dropped,
        ]
    };
    assert_eq!(rows(a), rows(b), "rows");
    assert!(rows(a).iter().all(|n| *n > 0), "rows {:?}", rows(a));
    assert_eq!(lost(a), lost(b), "losses");
    assert_eq!(lost(a), [0; 11], "a lockstep flight lost samples");
    assert_eq!(a.instances, b.instances, "instances");
    assert_eq!(a.mcap_messages, b.mcap_messages, "mcap_messages");
    assert_eq!(a.mcap_messages.len(), 8);
    // Both say whose CPU wrote the files.
    for r in [a, b] {
        assert!(r.thread_cpu_us > 0 && r.mcap_thread_cpu_us > 0, "{r:?}");
    }
}

/// Every message of every channel, its wall-clock fields and times taken out (and the events'
/// sequence numbers, which follow their order of arrival: see [`in_a_fixed_order`]).
fn messages_without_wall_clock(read: &Value) -> BTreeMap<String, Vec<String>> {
    let channels = read["channels"].as_object().expect("channels");
    channels
        .iter()
        .map(|(topic, messages)| {
            let kept = messages
                .as_array()
                .unwrap()
                .iter()
                .map(|m| {
                    let mut data = m["data"].clone();
                    let fields = data.as_object_mut().expect("an object payload");
                    for f in WALL_CLOCK_FIELDS {
                        fields.remove(f);
                    }
                    if topic == "/events" {
                        fields.remove("t_s");
                        return data.to_string();
                    }
                    serde_json::json!({"sequence": m["sequence"], "data": data}).to_string()
                })
                .collect::<Vec<String>>();
            let mut kept = kept;
            if topic == "/events" {
                kept.sort();
            }
            (topic.clone(), kept)
        })
        .collect()
}

fn assert_same_mcap(held: &Run, streamed: &Run, test: &str) {
    let Some(python) = python(test) else {
        return;
    };
    let read = |run: &Run| read_mcap(&python, &run.out("flight.mcap"), "messages");
    let (a, b) = (read(held), read(streamed));
    let (a, b) = (
        messages_without_wall_clock(&a),
        messages_without_wall_clock(&b),
    );
    assert_eq!(a.keys().collect::<Vec<_>>(), b.keys().collect::<Vec<_>>());
    for (topic, ma) in &a {
        let mb = &b[topic];
        assert_eq!(ma.len(), mb.len(), "{topic}: messages");
        for (k, (x, y)) in ma.iter().zip(mb).enumerate() {
            assert_eq!(x, y, "{topic}: message {k}");
        }
    }
    // The held file reads whole with the indexed reader and the stream reader alike, its
    // summary counting what was written.
    let indexed = read_mcap(&python, &held.out("flight.mcap"), "indexed");
    assert_eq!(indexed["complete"], true, "{indexed:#}");
    let streamed_read = read_mcap(&python, &held.out("flight.mcap"), "stream");
    assert_eq!(streamed_read["complete"], true);
    for (topic, n) in &held.summary().recorder.mcap_messages {
        assert_eq!(indexed["summary_counts"][topic], *n, "{topic}");
        assert_eq!(streamed_read["channels"][topic]["count"], *n, "{topic}");
        assert_eq!(indexed["channels"][topic]["monotonic"], true, "{topic}");
    }
}

#[test]
fn a_lockstep_flight_held_in_memory_writes_the_files_a_streamed_one_writes() {
    let held = fly("held", 256, "3");
    let streamed = fly("streamed", 0, "3");
    let (hs, ss) = (held.summary(), streamed.summary());
    assert!(
        hs.recorder.held_bytes > 0,
        "nothing held: {:?}",
        hs.recorder
    );
    assert!(!hs.recorder.held_bound_reached);
    assert_eq!(
        ss.recorder.held_bytes, 0,
        "lockstep_buffer_mb = 0 held samples"
    );
    assert!(!ss.recorder.held_bound_reached);
    assert_same_counts(&hs, &ss);
    assert_same_csvs(&held, &streamed);
    assert_same_mcap(&held, &streamed, "a_lockstep_flight_held_in_memory");
}

#[test]
fn a_lockstep_flight_past_its_memory_bound_writes_the_files_a_streamed_one_writes() {
    // About 0.3 MB of samples per simulated second: 1 MiB is reached after some 3 s.
    let bounded = fly("bound", 1, "6");
    let streamed = fly("bstream", 0, "6");
    let (bs, ss) = (bounded.summary(), streamed.summary());
    assert!(bs.recorder.held_bound_reached, "{:?}", bs.recorder);
    assert!(
        bs.recorder.held_bytes <= 1 << 20,
        "{}",
        bs.recorder.held_bytes
    );
    assert_same_counts(&bs, &ss);
    assert_same_csvs(&bounded, &streamed);
    assert_same_mcap(
        &bounded,
        &streamed,
        "a_lockstep_flight_past_its_memory_bound",
    );
}

#[test]
fn a_killed_lockstep_supervisor_leaves_the_csv_headers_the_events_and_a_readable_mcap() {
    let run = Run::new("heldkill");
    // 300 simulated seconds take seconds: the kill comes while the recorder holds them.
    let mut sup = spawn_quiet(&mut run.run_cmd(&["--mode", "lockstep", "--duration", "300"]));
    let pids = wait_for_stack(&run.id);
    std::thread::sleep(Duration::from_millis(300));
    sup.kill().unwrap(); // SIGKILL
    let _ = sup.wait();
    // Hold the dead run's id, so that no other test's run cleans its files meanwhile.
    let hold =
        uav_runtime::run_root::RunLock::shared(&run.id).expect("the dead run's lock is free");
    let killed = Instant::now();
    while pids.iter().any(|p| alive(*p)) && killed.elapsed() < Duration::from_secs(10) {
        std::thread::sleep(Duration::from_millis(10));
    }
    for csv in CSVS {
        let text = std::fs::read_to_string(run.out(csv)).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        assert!(text.ends_with('\n'), "{csv}: a cut line");
        let columns = lines[0].split(',').count();
        assert!(columns > 5, "{csv}: no header: {text}");
        if csv == "events.csv" {
            // The events are written as they come: the processes' starts at least.
            assert!(lines.len() > 1, "{csv}: {text}");
            assert!(
                lines.iter().all(|l| l.split(',').count() == columns),
                "{text}"
            );
        } else {
            assert_eq!(lines.len(), 1, "{csv}: rows written mid-flight");
        }
    }
    if let Some(python) = python("a_killed_lockstep_supervisor_leaves") {
        let read = read_mcap(&python, &run.out("flight.mcap"), "stream");
        // Its schemas and channels, no message, no footer.
        assert_eq!(read["complete"], false, "{read:#}");
        let schemas = read["schemas"].as_array().unwrap();
        assert_eq!(schemas.len(), 8, "{read:#}");
        assert!(schemas.iter().all(|s| s["parses"] == true), "{read:#}");
        let channels = read["channels"].as_object().unwrap();
        assert_eq!(channels.len(), 8, "{read:#}");
        assert!(channels.values().all(|c| c["count"] == 0), "{read:#}");
    }
    drop(hold);
    let out = run_bounded(
        uav_stack().args(["clean", "--run-id", &run.id]),
        Duration::from_secs(30),
    );
    assert_success(&out, "clean");
}
