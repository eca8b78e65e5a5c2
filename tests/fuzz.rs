//! The malformed-sample fuzz (issue 12 item 7): a real-time stack flies while a second
//! publisher on each control topic (`uav-fixture-inject`, one per topic) sends 1 000 seeded
//! random malformed samples — NaN or infinities in any field, values out of range, matrices
//! that are not rotations. Every one is rejected and counted exactly by its consumer, the
//! flight is unharmed, and the recorder neither writes the foreign setpoints and commands
//! into the flight log nor takes them for gaps in the real producers' sequences.

mod common;

use std::time::{Duration, Instant};

use common::*;

/// Samples per topic.
const COUNT: u64 = 1000;

/// Time between two injected samples of one topic (ms).
///
/// Why the counts stay exact on a noisy host: every consumer drains its whole queue each cycle
/// and checks every sample, and a queue holds 128 samples (`uav_msgs::CONTROL_CONSUMER_BUFFER`,
/// every control topic), so a sample goes uncounted only if its consumer is stalled while 128
/// newer ones arrive. At one injected sample per 5 ms (200 Hz) on each topic:
/// * the attitude loop's IMU queue gets the plant's 1 kHz plus 200 Hz: full after 107 ms
///   without a cycle; the plant's actuator queue the same (1 kHz commands plus 200 Hz);
/// * the attitude loop's setpoint queue gets 50 Hz plus 200 Hz: full after 512 ms;
/// * the position loop's camera queue (drained at 50 Hz) 50 Hz plus 200 Hz: 512 ms;
/// * the recorder's setpoint and actuator queues (2048, drained every 2 ms) after 1.7 s.
///
/// These hosts stall a vCPU for 5-20 ms, sometimes more: at least five times that, and the
/// 1 kHz producers alone already need the 107 ms. 1 000 samples then take 5 s of a 15 s
/// flight, started once every loop runs, so that the injection ends seconds before the flight
/// does even if every sleep overshoots by half.
const PERIOD_MS: u64 = 5;

/// The flight (s).
const DURATION_S: &str = "15";

/// Rows (header excluded) of a CSV of the run being written.
fn rows(run: &Run, file: &str) -> usize {
    std::fs::read_to_string(run.out(file))
        .map(|t| t.lines().count().saturating_sub(1))
        .unwrap_or(0)
}

#[test]
fn a_thousand_random_malformed_samples_per_topic_are_rejected_counted_and_harmless() {
    let _lock = realtime_lock();
    let run = Run::new("fuzz");
    let mut stack = run.run_cmd(&["--duration", DURATION_S]);
    let flight = std::thread::spawn(move || run_bounded(&mut stack, Duration::from_secs(90)));
    // Every consumer subscribes before its loop starts; all three loops publish once the
    // recorder has rows of each of their outputs.
    wait_for_stack(&run.id);
    let t0 = Instant::now();
    while ["truth.csv", "setpoint.csv", "actuator.csv"]
        .iter()
        .any(|f| rows(&run, f) == 0)
    {
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "the loops did not start"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    let topics = ["imu", "camera", "setpoint", "actuator"];
    let injectors: Vec<_> = topics
        .iter()
        .enumerate()
        .map(|(i, topic)| {
            let mut c = std::process::Command::new(bin_dir().join("uav-fixture-inject"));
            c.args(["--run-id", &run.id, "--topic", topic]);
            c.args(["--count", &COUNT.to_string()]);
            c.args(["--period-ms", &PERIOD_MS.to_string()]);
            c.args(["--seed", &(17 + i).to_string()]);
            std::thread::spawn(move || run_bounded(&mut c, Duration::from_secs(40)))
        })
        .collect();
    for (topic, injector) in topics.iter().zip(injectors) {
        assert_success(&injector.join().unwrap(), &format!("{topic} injector"));
    }
    assert_success(&flight.join().unwrap(), "stack");

    let s = run.summary();
    let rejected = |name: &str, input: &str| {
        let p = s.process(name).unwrap();
        *p.rejected
            .get(input)
            .unwrap_or_else(|| panic!("{name}: no rejected count for {input}: {p:?}"))
    };
    // Every sample rejected and counted, by the consumer of its topic, exactly.
    assert_eq!(rejected("attitude", "imu"), COUNT, "{s:?}");
    assert_eq!(rejected("position", "camera"), COUNT, "{s:?}");
    assert_eq!(rejected("attitude", "setpoint"), COUNT, "{s:?}");
    assert_eq!(rejected("plant", "actuator"), COUNT, "{s:?}");
    // Each rejection is in the event log too.
    let events = Csv::read(&run.out("events.csv"));
    let (kind, subject, value) = (
        events.col("kind"),
        events.col("subject"),
        events.col("value"),
    );
    for topic in topics {
        let total: f64 = events
            .rows
            .iter()
            .filter(|r| r[kind] == "rejected" && r[subject] == topic)
            .map(|r| r[value].parse::<f64>().unwrap())
            .sum();
        assert_eq!(total, COUNT as f64, "rejected events about {topic}");
    }

    // Unharmed: no fault, converged, no tilt excursion, no thrust out of its normal range
    // (the applied thrust in the truth, and the commands in the flight log).
    assert!(s.faults.is_empty(), "{s:?}");
    assert_eq!(s.restarts, 0);
    assert!(s.final_position_error_m < 0.02, "{s:?}");
    assert!(s.max_tilt_deg < 10.0, "{s:?}");
    let truth = Csv::read(&run.out("truth.csv"));
    let thrust = truth.f64s("T");
    assert!(
        thrust
            .iter()
            .all(|t| t.is_finite() && *t > 5.0 && *t < 15.0)
    );
    assert!(
        s.thrust_min_n > 5.0 && s.thrust_max_n < 15.0,
        "the recorded commands are the attitude loop's: {s:?}"
    );

    // The recorder: nothing of the real producers lost, the injector's setpoints and commands
    // counted as malformed and not written, each publisher on its own.
    let r = &s.recorder;
    assert_eq!(
        (r.truth_lost, r.setpoint_lost, r.actuator_lost),
        (0, 0, 0),
        "{r:?}"
    );
    assert_eq!(
        (r.setpoint_malformed, r.actuator_malformed),
        (COUNT, COUNT),
        "{r:?}"
    );
    assert_eq!(r.instances["truth"].len(), 1, "{r:?}");
    for (topic, csv, written) in [
        ("setpoint", "setpoint.csv", r.setpoint_rows),
        ("actuator", "actuator.csv", r.actuator_rows),
    ] {
        let list = &r.instances[topic];
        assert_eq!(
            list.len(),
            2,
            "{topic}: the producer and the injector: {list:?}"
        );
        let (producer, injector) = (&list[0], &list[1]);
        assert_eq!((producer.publisher, producer.instance), (0, 0), "{list:?}");
        assert_eq!(
            (producer.lost, producer.malformed, producer.first_seq),
            (0, 0, 0),
            "{topic}: {list:?}"
        );
        assert_eq!(producer.rows, written, "{topic}: {list:?}");
        assert_eq!(producer.last_seq + 1, producer.rows, "{topic}: {list:?}");
        assert_eq!(
            (
                injector.publisher,
                injector.rows,
                injector.malformed,
                injector.lost
            ),
            (1, 0, COUNT, 0),
            "{topic}: {list:?}"
        );
        assert_eq!(rows(&run, csv) as u64, written, "{csv}");
    }
    run.assert_nothing_left();
}
