//! `uav-stack certify` through the real binary: the sampled-data boundary
//! against the continuous one, the empirical boundaries (the settle boundary
//! against the independent reference's), the window against delays and rates,
//! delays from a run's histograms, the jitter simulation, the verdict's three
//! levels on constructed histograms, and a lockstep run of a configuration
//! outside the window.

mod common;

use common::{run_ok, uav_stack};

use std::path::{Path, PathBuf};
use std::time::{Duration, SystemTime};

use serde_json::Value;
use uav_report::latency::IntervalLogFile;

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
fn at_high_rates_the_boundaries_find_the_continuous_one_and_the_reference_settle_boundary() {
    let cfg = write_config("fast.toml", FAST);
    let v = certify_json(
        &[
            "--no-stack",
            "--attitude-delay-ms",
            "0",
            "--position-delay-ms",
            "0",
            "--sweep-duration",
            "120",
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
    // The settle boundary against the independent reference's (continuous model).
    let reference: Value = serde_json::from_str(
        &std::fs::read_to_string(common::reference("case1-settle-boundary.json")).unwrap(),
    )
    .unwrap();
    let theirs = reference["settle_boundary_eps"].as_f64().unwrap();
    assert_eq!(v["settle"]["band_m"], reference["settle_band_m"]);
    assert_eq!(v["settle"]["window_s"].as_f64(), Some(10.0));
    assert_eq!(v["settle"]["duration_s"].as_f64(), Some(120.0));
    let settle = v["empirical_settle_boundary_eps"].as_f64().unwrap();
    assert!(
        (settle / theirs - 1.0).abs() < 0.05,
        "settle boundary {settle} vs the reference's {theirs}"
    );
    assert!(settle < emp, "settling is stricter: {settle} vs {emp}");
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
        "levels",
        "jitter",
        "definitions",
        "verdict",
    ] {
        assert!(v.get(key).is_some_and(|x| !x.is_null()), "{key}: {v:#}");
    }
    assert!(v.get("empirical_settle_boundary_eps").is_some(), "{v:#}");
    let eps_star = v["eps_star"].as_f64().unwrap();
    assert!((eps_star / 4.9648e-4 - 1.0).abs() < 1e-3, "{eps_star}");
    let (lo, hi) = window(&v, "sampled_window_eps");
    assert!(lo < 0.1 && 0.1 < hi, "{lo} {hi}");
    assert_eq!(v["verdict"]["level"], "certified", "{:#}", v["verdict"]);
    assert_eq!(v["verdict"]["certified"], true);
    assert!(
        v["verdict"]["text"]
            .as_str()
            .unwrap()
            .starts_with("CERTIFIED:")
    );
    // Without --run the delays are the configured defaults, constant: one window check (p99.9
    // and max are the same delay), one jitter run, and the scope says so.
    let checks: Vec<&str> = v["verdict"]["checks"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c["name"].as_str().unwrap())
        .collect();
    assert_eq!(checks, ["window", "jitter", "stale_hold"]);
    let scope = v["verdict"]["scope"].as_str().unwrap();
    assert!(scope.contains("configured default delays"), "{scope}");
    assert!(scope.contains("no run measured"), "{scope}");
    assert_eq!(v["jitter"]["count"], 1);
    assert_eq!(v["jitter"]["converged"], 1);
    assert!(
        v["definitions"]["delay margin"]
            .as_str()
            .unwrap()
            .contains("on top of the delay used")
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
    assert!(
        text.contains("sampled window at the constant delays"),
        "{text}"
    );
    assert!(text.contains("[pass] window"), "{text}");
    assert!(
        text.contains("delay margin: the extra delay a loop tolerates on top of the delay used"),
        "{text}"
    );
    assert!(text.contains("empirical settle boundary:"), "{text}");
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
    assert_eq!(v["verdict"]["level"], "not_certified");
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

/// A run directory holding only the two histograms certify reads, written as the loops write
/// them (interval logs, one interval per second): each of `intervals` seconds holds the
/// `(delay ns, count)` samples given for it.
fn run_with_delays(
    name: &str,
    attitude: &[(u64, u64)],
    position: &[(u64, u64)],
    intervals: u64,
) -> PathBuf {
    let dir = scratch(name);
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    for (stem, samples) in [
        ("plant.plant.end_to_end_imu", attitude),
        ("position.position.input_age_camera", position),
    ] {
        let mut log = IntervalLogFile::create(
            &dir.join(format!("{stem}.hlog")),
            stem,
            SystemTime::UNIX_EPOCH,
        )
        .unwrap();
        for i in 0..intervals {
            let mut h = uav_runtime::latency::new_histogram();
            for &(ns, n) in samples {
                h.record_n(ns, n).unwrap();
            }
            log.append(&h, Duration::from_secs(i), Duration::from_secs(1))
                .unwrap();
        }
    }
    dir
}

/// certify --run DIR, quick: no lockstep runs, 20 s sweeps, a 5 s settle window.
fn certify_run(dir: &Path, extra: &[&str]) -> Value {
    let mut args = vec![
        "--no-stack",
        "--sweep-duration",
        "20",
        "--settle-window-s",
        "5",
        "--run",
        dir.to_str().unwrap(),
    ];
    args.extend(extra);
    certify_json(&args, None)
}

fn check(v: &Value, name: &str) -> bool {
    v["verdict"]["checks"]
        .as_array()
        .unwrap()
        .iter()
        .find(|c| c["name"] == name)
        .unwrap_or_else(|| panic!("no check {name}: {:#}", v["verdict"]))["passed"]
        .as_bool()
        .unwrap()
}

#[test]
fn delays_come_from_the_run_histograms_at_p50_p99_9_and_max_or_a_clear_error() {
    // Attitude: 999 samples a second at 0.3 ms, one at 2 ms; position: all at 2.5 ms.
    let dir = run_with_delays(
        "run-with-latency",
        &[(300_000, 999), (2_000_000, 1)],
        &[(2_500_000, 50)],
        4,
    );
    let v = certify_run(&dir, &[]);
    let att = &v["delays"]["attitude"];
    assert_eq!(att["samples"], 4000);
    assert_eq!(att["intervals"], 4);
    let close = |x: &Value, want: f64| (x.as_f64().unwrap() / want - 1.0).abs() < 2e-3;
    assert!(close(&att["p50_ms"], 0.3), "{att}");
    assert!(close(&att["p99_9_ms"], 0.3), "{att}");
    assert!(close(&att["max_ms"], 2.0), "{att}");
    assert!(
        att["source"]
            .as_str()
            .unwrap()
            .contains("plant.plant.end_to_end_imu.hlog")
    );
    assert!(close(&v["delays"]["position"]["max_ms"], 2.5));
    let levels: Vec<&str> = v["levels"]
        .as_array()
        .unwrap()
        .iter()
        .map(|l| l["level"].as_str().unwrap())
        .collect();
    assert_eq!(levels, ["p50", "p99.9", "max"]);
    // The window at max is narrower at its lower end than at p99.9 (more attitude delay).
    let lo = |i: usize| v["levels"][i]["sampled_window_eps"][0].as_f64().unwrap();
    assert!(lo(2) > lo(1), "{:#}", v["levels"]);
    // Several seeded runs and the burst run; the scope names the files.
    assert_eq!(v["jitter"]["count"], 9);
    let scope = v["verdict"]["scope"].as_str().unwrap();
    assert!(
        scope.contains("measured: position.position.input_age_camera.hlog"),
        "{scope}"
    );
    // A flag overrides one loop's histogram with a constant.
    let v = certify_run(&dir, &["--attitude-delay-ms", "0.7"]);
    assert_eq!(v["delays"]["attitude"]["max_ms"].as_f64(), Some(0.7));
    assert!(close(&v["delays"]["position"]["p99_9_ms"], 2.5));

    let bare = scratch("run-without-latency");
    std::fs::create_dir_all(&bare).unwrap();
    let out = uav_stack()
        .args(["certify", "--no-stack", "--run"])
        .arg(&bare)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("plant.plant.end_to_end_imu.hlog"), "{err}");
    assert!(err.contains("--attitude-delay-ms"), "{err}");
}

#[test]
fn the_verdict_has_three_levels_on_constructed_histograms() {
    // Inside at p99.9, but one attitude command in a thousand 30 ms late: beyond the attitude
    // loop's delay margin (about 7 ms at eps 0.1): conditional, and the check says which.
    let tail = run_with_delays(
        "run-tail-outside",
        &[(400_000, 999), (30_000_000, 1)],
        &[(650_000, 50)],
        10,
    );
    let v = certify_run(&tail, &[]);
    let margin = v["levels"][1]["delay_margin_ms"]["attitude"]
        .as_f64()
        .unwrap();
    assert!(0.4 + margin < 30.0, "{margin}");
    assert_eq!(v["verdict"]["level"], "conditional", "{:#}", v["verdict"]);
    assert_eq!(v["verdict"]["certified"], false);
    assert!(check(&v, "window_p99_9"));
    assert!(!check(&v, "window_max"));
    assert!(
        v["verdict"]["text"]
            .as_str()
            .unwrap()
            .starts_with("CONDITIONAL:")
    );
    // Every delay inside the margins, and every jitter run converges: certified.
    let inside = run_with_delays(
        "run-inside",
        &[(400_000, 990), (1_500_000, 10)],
        &[(650_000, 45), (5_000_000, 5)],
        10,
    );
    let v = certify_run(&inside, &[]);
    assert_eq!(v["verdict"]["level"], "certified", "{:#}", v["verdict"]);
    assert_eq!(v["verdict"]["certified"], true);
    assert!(check(&v, "window_max") && check(&v, "jitter"));
    assert_eq!(v["jitter"]["converged"], v["jitter"]["count"]);
    // Outside at p99.9 (every attitude command 10 ms late): not certified, and the jitter
    // simulation does not converge either.
    let outside = run_with_delays("run-outside", &[(10_000_000, 1000)], &[(650_000, 50)], 10);
    let v = certify_run(&outside, &[]);
    assert_eq!(v["verdict"]["level"], "not_certified", "{:#}", v["verdict"]);
    assert!(!check(&v, "window_p99_9"));
    assert_eq!(v["jitter"]["converged"], 0, "{:#}", v["jitter"]);
}

#[test]
fn the_jitter_simulation_with_zero_delays_is_sim() {
    // Every delay 1 ns (the histograms' least value): 0 physics ticks.
    let dir = run_with_delays("run-zero", &[(1, 1000)], &[(1, 50)], 3);
    let v = certify_run(&dir, &[]);
    let csv = scratch("zero-sim.csv");
    run_ok(
        uav_stack()
            .args(["sim", "--duration", "20", "--out"])
            .arg(&csv),
    );
    let rows = common::Csv::read(&csv);
    let last = |col: &str| *rows.f64s(col).last().unwrap();
    let sim_final = nalgebra::Vector3::new(last("x"), last("y"), last("z")).norm();
    let runs = v["jitter"]["runs"].as_array().unwrap();
    assert_eq!(runs.len(), 9);
    for r in runs {
        assert_eq!(
            r["final_position_error_m"].as_f64(),
            Some(sim_final),
            "{r:#}"
        );
        assert_eq!(r["dropped_commands"], 0);
    }
}

#[test]
fn with_a_scenario_the_jitter_runs_are_judged_against_the_flight_without_delays() {
    let cfg = write_config("gusty.toml", include_str!("../scenarios/gusty-hover.toml"));
    let v = certify_json(
        &[
            "--no-stack",
            "--sweep-duration",
            "20",
            "--settle-window-s",
            "5",
        ],
        Some(&cfg),
    );
    let j = &v["jitter"];
    assert_eq!(j["scenario"], true);
    assert_eq!(j["scenario_bound_m"].as_f64(), Some(0.05));
    let dev = j["runs"][0]["max_deviation_m"].as_f64().unwrap();
    // The default delays move the flight, a little.
    assert!(dev > 0.0 && dev < 0.05, "{dev}");
    assert_eq!(j["converged"], 1);
    let scope = v["verdict"]["scope"].as_str().unwrap();
    assert!(
        scope.contains("does not cover") || scope.contains("not the scenario"),
        "{scope}"
    );
    // A tighter bound than the deviation fails the check: conditional.
    let tight = format!("{}", dev / 2.0);
    let v = certify_json(
        &[
            "--no-stack",
            "--sweep-duration",
            "20",
            "--settle-window-s",
            "5",
            "--scenario-bound-m",
            &tight,
        ],
        Some(&cfg),
    );
    assert_eq!(v["jitter"]["converged"], 0);
    assert_eq!(v["verdict"]["level"], "conditional");
}

#[test]
fn a_run_reports_its_delays_against_the_margins_certify_computes() {
    let dir = scratch("margins-run");
    let _ = std::fs::remove_dir_all(&dir);
    let out = run_ok(
        uav_stack()
            .args(["run", "--duration", "2", "--out"])
            .arg(&dir),
    );
    let s: Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap()).unwrap();
    let margins = s["verdict"]["stability"]["delay_margins"]
        .as_array()
        .unwrap();
    let c = certify_json(&["--no-stack", "--sweep-duration", "10"], None);
    for (loop_name, metric) in [
        ("attitude", "plant.end_to_end_imu"),
        ("position", "position.input_age_camera"),
    ] {
        let m = margins
            .iter()
            .find(|m| m["loop_name"] == loop_name)
            .unwrap_or_else(|| panic!("{loop_name}: {margins:#?}"));
        assert_eq!(m["metric"], metric);
        // The same analysis as certify's at the configured default delays.
        let used = c["delay_ms"][loop_name].as_f64().unwrap();
        let margin = c["delay_margin_ms"][loop_name].as_f64().unwrap();
        assert_eq!(m["delay_used_ms"].as_f64(), Some(used));
        let tolerated = m["tolerated_ms"].as_f64().unwrap();
        assert!((tolerated - (used + margin)).abs() < 1e-9, "{m:#}");
        // The accounting: the samples are the histogram's, the tail flag follows the max.
        let (process, name) = metric.split_once('.').unwrap();
        assert_eq!(m["samples"], s["latency"][process][name]["n"], "{m:#}");
        let over = m["over"].as_u64().unwrap();
        assert!(over <= m["samples"].as_u64().unwrap());
        let inside = m["max_ms"].as_f64().unwrap() <= tolerated;
        assert_eq!(m["tail_inside"].as_bool(), Some(inside));
        assert_eq!(inside, over == 0, "{m:#}");
    }
    // No age is recorded after the flight: the position loop runs at most one cycle per camera
    // sample of the 2 s flight (it kept cycling on the last one until the supervisor stopped
    // it, and recorded those growing ages as delays).
    let position = margins
        .iter()
        .find(|m| m["loop_name"] == "position")
        .unwrap();
    assert!(
        position["samples"].as_u64().unwrap() <= 2 * 50 + 1,
        "{position:#}"
    );
    let text = String::from_utf8(out.stdout).unwrap();
    assert!(text.contains("stability margin, attitude loop: "), "{text}");
    let md = std::fs::read_to_string(dir.join("latency.md")).unwrap();
    assert!(
        md.contains("## Delays against the stability margin"),
        "{md}"
    );
}
