//! `uav-stack certify` through the real binary: the sampled-data boundary
//! against the continuous one, the empirical sweep, the window against
//! delays and rates, the verdict, and a lockstep run of a configuration
//! outside the window.

mod common;

use common::{Summary, run_files, run_ok, uav_stack};

use std::path::{Path, PathBuf};

use serde_json::Value;

fn scratch(name: &str) -> PathBuf {
    common::scratch("certify", name)
}

fn write_config(name: &str, text: &str) -> PathBuf {
    let p = scratch(name);
    std::fs::write(&p, text).unwrap();
    p
}

fn certify_json(args: &[&str], config: Option<&Path>) -> Value {
    let mut cmd = uav_stack();
    cmd.args(["certify", "--json"]).args(args);
    if let Some(c) = config {
        cmd.arg("--config").arg(c);
    }
    serde_json::from_slice(&run_ok(&mut cmd).stdout).unwrap()
}

fn window(v: &Value, key: &str) -> (f64, f64) {
    let w = v[key].as_array().unwrap_or_else(|| panic!("{key}: {v:#}"));
    (w[0].as_f64().unwrap(), w[1].as_f64().unwrap())
}

/// Case 1 at rates ten times the default and more (physics 10 kHz, attitude
/// 5 kHz, position 500 Hz), no delay, starting the sweep at eps = 1.
const FAST: &str = "\
[plant]\nphysics_hz = 10000\nimu_hz = 5000\ncamera_hz = 500\ntruth_hz = 100\n\
[position]\nrate_hz = 500\nphase_us = 100\n\
[attitude]\nrate_hz = 5000\nphase_us = 20\neps = 1.0\n";

#[test]
fn at_high_rates_the_sampled_and_the_empirical_boundaries_find_the_continuous_one() {
    let cfg = write_config("fast.toml", FAST);
    let v = certify_json(
        &[
            "--no-stack",
            "--attitude-delay-ms",
            "0",
            "--position-delay-ms",
            "0",
            "--sweep-duration",
            "80",
        ],
        Some(&cfg),
    );
    let cont = v["continuous_boundary_eps"].as_f64().unwrap();
    assert!((cont - 1.70).abs() < 0.01, "{cont}");
    let (_, hi) = window(&v, "sampled_window_eps");
    assert!(
        (hi / cont - 1.0).abs() < 0.01,
        "sampled {hi} vs continuous {cont}"
    );
    let emp = v["empirical_boundary_eps"].as_f64().unwrap();
    assert!(
        (emp / cont - 1.0).abs() < 0.05,
        "empirical {emp} vs continuous {cont}"
    );
}

#[test]
fn the_default_configuration_is_certified_and_the_report_has_every_key() {
    let v = certify_json(&["--no-stack", "--sweep-duration", "40"], None);
    for key in [
        "eps_star",
        "eps_star_corrected",
        "continuous_boundary_eps",
        "sampled_window_eps",
        "empirical_boundary_eps",
        "delay_margin_ms",
        "stale_setpoint_hold_ms",
        "verdict",
    ] {
        assert!(v.get(key).is_some_and(|x| !x.is_null()), "{key}: {v:#}");
    }
    let eps_star = v["eps_star"].as_f64().unwrap();
    assert!((eps_star / 4.9648e-4 - 1.0).abs() < 1e-3, "{eps_star}");
    let (lo, hi) = window(&v, "sampled_window_eps");
    assert!(lo < 0.1 && 0.1 < hi, "{lo} {hi}");
    assert_eq!(v["verdict"]["eps_inside_window"], true);
    assert_eq!(v["verdict"]["certified"], true, "{:#}", v["verdict"]);
    assert!(
        v["verdict"]["text"]
            .as_str()
            .unwrap()
            .starts_with("CERTIFIED:")
    );
    for l in ["attitude", "position"] {
        assert!(v["delay_margin_ms"][l].as_f64().unwrap() > 0.0, "{l}");
    }
    assert!(
        v["stale_setpoint_hold_ms"].as_f64().unwrap() > v["failsafe_timeout_ms"].as_f64().unwrap()
    );
    // The text report shows the same verdict.
    let out = run_ok(uav_stack().args(["certify", "--no-stack", "--sweep-duration", "20"]));
    let text = String::from_utf8(out.stdout).unwrap();
    assert!(text.contains("verdict: CERTIFIED:"), "{text}");
    assert!(text.contains("sampled window, with the delays"), "{text}");
}

#[test]
fn a_configuration_outside_the_window_is_refused_and_does_not_converge_in_lockstep() {
    // eps below the lower end: the 1 kHz attitude loop cannot follow.
    let cfg = write_config("outside.toml", "[attitude]\neps = 0.004\n");
    let plot = scratch("outside.svg");
    let v = certify_json(
        &[
            "--sweep-duration",
            "20",
            "--stack-duration",
            "5",
            "--plot",
            plot.to_str().unwrap(),
        ],
        Some(&cfg),
    );
    let (lo, _) = window(&v, "sampled_window_eps");
    assert!(0.004 < lo, "{lo}");
    assert_eq!(v["verdict"]["eps_inside_window"], false);
    assert_eq!(v["verdict"]["certified"], false);
    assert!(
        v["verdict"]["text"]
            .as_str()
            .unwrap()
            .starts_with("NOT CERTIFIED")
    );
    let at_eps = v["stack_lockstep"]
        .as_array()
        .unwrap()
        .iter()
        .find(|p| p["eps"].as_f64() == Some(0.004))
        .expect("a lockstep point at the configured eps");
    assert_eq!(at_eps["converging"], false, "{at_eps:#}");
    assert!(std::fs::read_to_string(&plot).unwrap().contains("<svg"));
    // And the configuration itself, flown by the real stack in lockstep:
    // it diverges (exit status 3), with the line certify reported.
    let dir = scratch("outside-run");
    let _ = std::fs::remove_dir_all(&dir);
    let out = uav_stack()
        .args(["run", "--mode", "lockstep", "--duration", "5", "--config"])
        .arg(&cfg)
        .arg("--out")
        .arg(&dir)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(3), "{out:?}");
    let err = String::from_utf8_lossy(&out.stderr);
    let line = err.lines().rfind(|l| !l.trim().is_empty()).unwrap();
    assert_eq!(
        Some(line),
        at_eps["diverged"]
            .as_str()
            .map(|d| format!("uav-stack: {d}"))
            .as_deref(),
        "{at_eps:#}"
    );
}

#[test]
fn the_window_shrinks_as_delay_grows_and_as_the_attitude_rate_falls() {
    let quick = ["--no-stack", "--sweep-duration", "10"];
    let at = |delays: (&str, &str), cfg: Option<&Path>| {
        let mut a = quick.to_vec();
        a.extend([
            "--attitude-delay-ms",
            delays.0,
            "--position-delay-ms",
            delays.1,
        ]);
        window(&certify_json(&a, cfg), "sampled_window_eps")
    };
    let w0 = at(("0", "0"), None);
    let w1 = at(("1", "4"), None);
    let w2 = at(("3", "12"), None);
    assert!(w0.0 < w1.0 && w1.0 < w2.0, "{w0:?} {w1:?} {w2:?}");
    assert!(w0.1 > w1.1 && w1.1 > w2.1, "{w0:?} {w1:?} {w2:?}");
    let slow = write_config("slow.toml", "[attitude]\nrate_hz = 250\n");
    let ws = at(("0", "0"), Some(&slow));
    assert!(ws.0 > w0.0 && ws.1 / ws.0 < w0.1 / w0.0, "{ws:?} vs {w0:?}");
}

/// A `summary.json` of a run that measured only `(process, metric, p99.9 ns)`.
fn summary_with_latency(p99_9: &[(&str, &str, u64)]) -> Summary {
    let mut latency = run_files::LatencyBlock::default();
    for &(process, metric, p99_9_ns) in p99_9 {
        let figures = run_files::MetricSummary {
            p: uav_report::latency::Percentiles {
                n: 1000,
                p50_ns: p99_9_ns / 2,
                p90_ns: p99_9_ns / 2,
                p99_ns: p99_9_ns,
                p99_9_ns,
                p99_99_ns: p99_9_ns,
                max_ns: p99_9_ns,
            },
            samples_above: Default::default(),
            misses: 0,
            longest_miss_run: 0,
        };
        latency
            .0
            .entry(process.to_string())
            .or_default()
            .insert(metric.to_string(), figures);
    }
    Summary {
        run_id: "fixture".into(),
        mode: run_files::RunMode::Realtime,
        duration_s: 20.0,
        wall_s: 20.0,
        speed_x_real_time: 1.0,
        final_position_error_m: 0.01,
        max_tilt_deg: 8.0,
        thrust_min_n: 9.0,
        thrust_max_n: 11.0,
        processes: Vec::new(),
        restarts: 0,
        realtime_refused: Vec::new(),
        kills: Vec::new(),
        freezes: Vec::new(),
        faults: Vec::new(),
        recorder: run_files::RecorderCounts::default(),
        config: run_files::SummaryConfig {
            eps: 0.1,
            position_trigger: uav_config::Trigger::Timer,
            attitude_trigger: uav_config::Trigger::Timer,
        },
        diverged: None,
        crashed: None,
        baseline_deviation_m: None,
        failsafe_stages: Vec::new(),
        latency,
        plots: Vec::new(),
        verdict: Default::default(),
    }
}

#[test]
fn measured_latencies_come_from_the_run_directory_or_a_clear_error() {
    let dir = scratch("run-with-latency");
    std::fs::create_dir_all(&dir).unwrap();
    run_files::write_json(
        &run_files::summary_path(&dir),
        &summary_with_latency(&[
            ("plant", "end_to_end_imu", 700_000),
            ("position", "input_age_camera", 2_500_000),
        ]),
    )
    .unwrap();
    let v = certify_json(
        &[
            "--no-stack",
            "--sweep-duration",
            "10",
            "--run",
            dir.to_str().unwrap(),
        ],
        None,
    );
    assert_eq!(v["delay_ms"]["attitude"].as_f64(), Some(0.7));
    assert_eq!(v["delay_ms"]["position"].as_f64(), Some(2.5));
    let bare = scratch("run-without-latency");
    std::fs::create_dir_all(&bare).unwrap();
    std::fs::write(
        bare.join("summary.json"),
        r#"{"final_position_error_m": 0.01}"#,
    )
    .unwrap();
    let out = uav_stack()
        .args(["certify", "--no-stack", "--run"])
        .arg(&bare)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("latency.plant.end_to_end_imu.p99_9_ns"),
        "{err}"
    );
    assert!(err.contains("--attitude-delay-ms"), "{err}");
}
