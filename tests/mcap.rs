//! The MCAP flight log (`flight.mcap`) read by an independent reader, the Python `mcap`
//! package (PyPI), through `tests/mcap_read.py`: a run's file holds one message per CSV row on
//! each logged topic, schemas that parse, log times monotonic per channel; a SIGKILLed
//! supervisor's file (no summary, no footer) is still read by the package's stream reader up
//! to its last whole chunk, and holds a prefix of what the CSVs hold.
//!
//! The interpreter and the skip rule: `common::python_mcap`.

mod common;

use std::path::Path;
use std::time::{Duration, Instant};

use common::python_mcap::{python, read_mcap};
use common::*;
use serde_json::Value;

fn channel<'a>(read: &'a Value, topic: &str) -> &'a Value {
    let c = &read["channels"][topic];
    assert!(c.is_object(), "no channel {topic}: {read:#}");
    c
}

fn count(read: &Value, topic: &str) -> u64 {
    channel(read, topic)["count"].as_u64().unwrap()
}

fn u64s(v: &Value) -> Vec<u64> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_u64().unwrap())
        .collect()
}

/// The channels of the CSV topics: `(channel, csv file)`.
const CSV_CHANNELS: [(&str, &str); 5] = [
    ("/truth", "truth.csv"),
    ("/setpoint", "setpoint.csv"),
    ("/actuator", "actuator.csv"),
    ("/imu", "imu.csv"),
    ("/camera", "camera.csv"),
];

#[test]
fn a_runs_mcap_has_one_message_per_csv_row_parsable_schemas_and_monotonic_times() {
    let Some(python) = python("a_runs_mcap_has_one_message_per_csv_row") else {
        return;
    };
    let run = Run::new("mcap");
    let out = run_bounded(
        &mut run.run_cmd(&["--mode", "lockstep", "--duration", "3"]),
        Duration::from_secs(60),
    );
    assert_success(&out, "uav-stack run");
    let file = run.out("flight.mcap");
    let read = read_mcap(&python, &file, "indexed");
    assert_eq!(read["complete"], true, "{read:#}");
    // Schemas: one per channel, JSON Schema that parses, Foxglove's two among them.
    let schemas = read["schemas"].as_array().unwrap();
    assert_eq!(schemas.len(), 8, "{schemas:#?}");
    for s in schemas {
        assert_eq!(s["encoding"], "jsonschema", "{s}");
        assert_eq!(s["parses"], true, "{s}");
        assert_eq!(s["title"], s["name"], "{s}");
    }
    for topic in [
        "/imu",
        "/camera",
        "/setpoint",
        "/actuator",
        "/truth",
        "/events",
        "/tf",
        "/pose",
    ] {
        let c = channel(&read, topic);
        assert_eq!(c["message_encoding"], "json", "{topic}");
        assert_eq!(c["payloads_parse"], true, "{topic}");
        assert_eq!(c["monotonic"], true, "{topic}: log times go back");
        assert!(c["count"].as_u64().unwrap() > 0, "{topic}: empty");
        // the summary's statistics agree with the messages read
        assert_eq!(read["summary_counts"][topic], c["count"], "{topic}");
    }
    assert_eq!(channel(&read, "/tf")["schema"], "foxglove.FrameTransform");
    assert_eq!(channel(&read, "/pose")["schema"], "foxglove.PoseInFrame");
    assert_eq!(read["metadata"]["uav-rt"]["run_id"], run.id.as_str());
    // Every CSV row is a message, tick for tick; the pose is the truth's.
    for (topic, csv) in CSV_CHANNELS {
        let rows = Csv::read(&run.out(csv)).u64s("tick");
        let c = channel(&read, topic);
        assert_eq!(u64s(&c["ticks"]), rows, "{topic} against {csv}");
        assert_eq!(c["log_time_is_sample_ns"], true, "{topic}");
    }
    let truth_rows = Csv::read(&run.out("truth.csv")).rows.len() as u64;
    assert_eq!(count(&read, "/tf"), truth_rows);
    assert_eq!(count(&read, "/pose"), truth_rows);
    let events = Csv::read(&run.out("events.csv")).rows.len() as u64;
    assert_eq!(count(&read, "/events"), events);
    // The IMU and camera sequences are whole but for what the recorder counted lost, on the
    // plant's sensor ticks.
    let summary = run.summary();
    let rec = &summary.recorder;
    let config = run.effective_config();
    for (topic, lost, hz) in [
        ("/imu", rec.imu_lost, config.plant.imu_hz),
        ("/camera", rec.camera_lost, config.plant.camera_hz),
    ] {
        let c = channel(&read, topic);
        let seqs = u64s(&c["seqs"]);
        assert_eq!(
            seqs.len() as u64 + lost,
            seqs.last().unwrap() + 1,
            "{topic}"
        );
        let every = u64::from(config.plant.physics_hz / hz);
        assert!(
            u64s(&c["ticks"]).iter().all(|t| t % every == 0),
            "{topic}: a sample off the sensor's ticks"
        );
        assert_eq!(c["log_time_is_sample_ns"], true, "{topic}");
    }
    // summary.json counts the messages of each channel.
    for (topic, n) in &rec.mcap_messages {
        assert_eq!(count(&read, topic), *n, "{topic}: summary.json");
    }
    assert_eq!(rec.mcap_messages.len(), 8);
    assert_eq!(
        rec.mcap_dropped, 0,
        "the writer thread fell behind a 3 s flight"
    );
    // The stream reader reads the whole file too, to its footer.
    let streamed = read_mcap(&python, &file, "stream");
    assert_eq!(streamed["complete"], true, "{streamed:#}");
    assert_eq!(streamed["error"], Value::Null);
    for (topic, n) in &rec.mcap_messages {
        assert_eq!(count(&streamed, topic), *n, "{topic}: streamed");
    }
}

#[test]
fn recorder_mcap_false_writes_no_mcap_file() {
    let run = Run::new("nomcap");
    let cfg = run.config("nomcap.toml", "[recorder]\nmcap = false\n");
    let out = run_bounded(
        run.run_cmd(&["--mode", "lockstep", "--duration", "1", "--config"])
            .arg(&cfg),
        Duration::from_secs(60),
    );
    assert_success(&out, "uav-stack run");
    assert!(!run.out("flight.mcap").exists());
    let summary = run.summary();
    assert!(summary.recorder.mcap_messages.is_empty());
    assert!(summary.recorder.truth_rows > 0);
}

/// The complete rows' ticks of a CSV that a kill may have cut mid-row.
fn complete_ticks(path: &Path) -> Vec<u64> {
    let text = std::fs::read_to_string(path).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let tick = header.iter().position(|c| *c == "tick").unwrap();
    lines
        .filter(|l| l.split(',').count() == header.len())
        .map(|l| l.split(',').nth(tick).unwrap().parse().unwrap())
        .collect()
}

#[test]
fn a_killed_supervisors_mcap_is_streamed_to_its_last_whole_chunk_and_loses_only_a_tail() {
    let Some(python) = python("a_killed_supervisors_mcap_is_streamed") else {
        return;
    };
    let _lock = realtime_lock();
    let run = Run::new("mcapkill");
    let mut sup = spawn_quiet(&mut run.run_cmd(&["--duration", "60"]));
    let pids = wait_for_stack(&run.id);
    let file = run.out("flight.mcap");
    // Wait until whole chunks with 1 s of the flight are on disk (polled: how soon is the
    // host's business), and note what the stream reader reads of them.
    let started = Instant::now();
    let before = loop {
        if file.exists() {
            let read = read_mcap(&python, &file, "stream");
            if read["channels"]["/truth"]["count"].as_u64().unwrap_or(0) >= 200 {
                break read;
            }
        }
        assert!(
            started.elapsed() < Duration::from_secs(30),
            "flight.mcap did not grow"
        );
        std::thread::sleep(Duration::from_millis(100));
    };
    sup.kill().unwrap(); // SIGKILL
    let _ = sup.wait();
    // Hold the dead run's id, so that no other test's run cleans its files meanwhile.
    let hold =
        uav_runtime::run_root::RunLock::shared(&run.id).expect("the dead run's lock is free");
    let killed = Instant::now();
    while pids.iter().any(|p| alive(*p)) && killed.elapsed() < Duration::from_secs(10) {
        std::thread::sleep(Duration::from_millis(10));
    }
    let after = read_mcap(&python, &file, "stream");
    // No footer: the stream ends where the kill cut it, after whole chunks.
    assert_eq!(after["complete"], false, "{after:#}");
    assert_eq!(after["data_end"], false);
    eprintln!("stream reader stopped at: {}", after["error"]);
    for s in after["schemas"].as_array().unwrap() {
        assert_eq!(s["parses"], true, "{s}");
    }
    // At least every message of the chunks closed before the kill.
    for (topic, c) in before["channels"].as_object().unwrap() {
        assert!(
            count(&after, topic) >= c["count"].as_u64().unwrap(),
            "{topic}: {} messages after the kill, {} before",
            count(&after, topic),
            c["count"]
        );
    }
    // What it holds is what the CSVs hold, from their first row: only a tail is missing.
    for (topic, csv) in CSV_CHANNELS {
        let rows = complete_ticks(&run.out(csv));
        let ticks = u64s(&channel(&after, topic)["ticks"]);
        assert!(!ticks.is_empty(), "{topic}: nothing");
        assert!(
            ticks.len() <= rows.len() && rows[..ticks.len()] == ticks[..],
            "{topic}: {} messages are not the first rows of {csv} ({} rows)",
            ticks.len(),
            rows.len()
        );
        assert_eq!(channel(&after, topic)["monotonic"], true, "{topic}");
        eprintln!(
            "{topic}: {} messages in flight.mcap, {} rows in {csv}",
            ticks.len(),
            rows.len()
        );
    }
    assert_eq!(count(&after, "/tf"), count(&after, "/truth"));
    drop(hold);
    let out = run_bounded(
        uav_stack().args(["clean", "--run-id", &run.id]),
        Duration::from_secs(30),
    );
    assert_success(&out, "clean");
}
