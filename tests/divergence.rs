//! A diverging flight is an error, not a number: a state that becomes
//! non-finite or leaves the sane envelope (|xi| > 1 km, |v| > 100 m/s) stops
//! `uav-stack sim` and `uav-stack run` (lockstep and real time) with one line
//! naming the time and the quantity, and exit status 3; what was flown is
//! still written, and nothing is left in /dev/shm. `certify` reads a
//! diverged point as a result.

mod common;

use std::process::Output;
use std::time::Duration;

use common::*;
use serde_json::Value;

/// A bound on every command, only so that a wedged run fails instead of
/// hanging; never a claim about speed.
const LIMIT: Duration = Duration::from_secs(180);

/// Three times the continuous stability boundary of case 1 (1.70): a slow
/// oscillation of the position loop that grows until |v| passes 100 m/s.
const EPS_5: &str = "[attitude]\neps = 5.0\n";
/// A start no flight survives.
const FAR: &str = "[initial]\nposition_m = [1e308, 0, 0]\n";
/// Below the sampled window's lower end: the attitude loop blows up to
/// non-numbers within milliseconds.
const EPS_TINY: &str = "[attitude]\neps = 0.004\n";
/// 10 m inside the envelope and leaving it at 20 m/s: out within a second
/// whatever the controllers do.
const LEAVING: &str =
    "[initial]\nposition_m = [990.0, 0.0, 0.0]\nvelocity_m_s = [20.0, 0.0, 0.0]\n";

fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

/// The one line of a diverged command, after checking its status.
fn diverged_line(out: &Output, what: &str) -> String {
    assert_eq!(
        out.status.code(),
        Some(3),
        "{what}: {}\nstdout: {}\nstderr: {}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        stderr(out)
    );
    let err = stderr(out);
    let line = err
        .lines()
        .rfind(|l| !l.trim().is_empty())
        .unwrap_or_default()
        .to_string();
    assert!(
        line.starts_with("uav-stack: diverged at t = "),
        "{what}: {err}"
    );
    line
}

/// The time a diverged line names, in seconds.
fn time_of(line: &str) -> f64 {
    let rest = line
        .strip_prefix("uav-stack: diverged at t = ")
        .unwrap_or_else(|| panic!("{line}"));
    rest.split(" s: ")
        .next()
        .and_then(|t| t.parse().ok())
        .unwrap_or_else(|| panic!("no time in {line}"))
}

fn sim(run: &Run, config: &std::path::Path, duration: &str) -> Output {
    run_bounded(
        uav_stack()
            .args(["sim", "--duration", duration, "--config"])
            .arg(config)
            .arg("--out")
            .arg(run.path("sim.csv")),
        LIMIT,
    )
}

fn lockstep(run: &Run, config: &std::path::Path, duration: &str) -> Output {
    let mut cmd = run.run_cmd(&["--mode", "lockstep", "--duration", duration, "--config"]);
    cmd.arg(config);
    run_bounded(&mut cmd, LIMIT)
}

fn speed(csv: &Csv, i: usize) -> f64 {
    let v = ["vx", "vy", "vz"].map(|c| csv.rows[i][csv.col(c)].parse::<f64>().unwrap());
    v.iter().map(|x| x * x).sum::<f64>().sqrt()
}

#[test]
fn sim_of_a_diverging_flight_exits_3_naming_the_time_and_the_quantity_and_keeps_its_rows() {
    let run = Run::new("dvsim");
    let cfg = run.config("eps5.toml", EPS_5);
    let out = sim(&run, &cfg, "60");
    let line = diverged_line(&out, "sim eps = 5");
    assert!(line.contains(": speed "), "{line}");
    assert!(line.ends_with(" m/s beyond 100 m/s"), "{line}");
    // Every row up to the divergence is written, each inside the envelope,
    // and the next row (5 ms later, at 200 Hz) would have been past it.
    let csv = Csv::read(&run.path("sim.csv"));
    let t = csv.f64s("t");
    let t_div = time_of(&line);
    let last = *t.last().expect("rows before the divergence");
    assert!(
        last <= t_div && t_div < last + 0.005 + 1e-3,
        "{last} {t_div}"
    );
    for i in 0..csv.rows.len() {
        assert!(speed(&csv, i) <= 100.0, "row {i}");
    }
    let report = String::from_utf8_lossy(&out.stdout);
    assert!(
        report.contains(&format!("({} rows)", csv.rows.len())),
        "{report}"
    );
}

/// kv = 1e-300: the position law's first setpoint is NaN. Lockstep applies it as sim does;
/// the attitude loop had rejected it (its producer not yet known) and the stack waited until
/// the run's 40 s timeout, or the watchdog killed the position loop. `setpoints`: how many
/// the position loop's replicas published, each the NaN.
fn a_nan_first_setpoint_diverges_at_t_0(tag: &str, extra_toml: &str, setpoints: u64) {
    let run = Run::new(tag);
    let cfg = run.config("kv.toml", &format!("[position]\nkv = 1e-300\n{extra_toml}"));
    let expected = "uav-stack: diverged at t = 0.000 s: position NaN m: not finite";
    assert_eq!(diverged_line(&sim(&run, &cfg, "1"), "sim"), expected);
    let out = lockstep(&run, &cfg, "1");
    assert_eq!(diverged_line(&out, "lockstep"), expected);
    assert!(
        run.out("summary.json").exists(),
        "no summary.json\nstdout: {}\nstderr: {}",
        String::from_utf8_lossy(&out.stdout),
        stderr(&out)
    );
    // The recorder, which takes no answer, rejected them; it has the one truth row and the
    // plant's diverged event.
    let summary = run.summary_json();
    let recorder = &summary["recorder"];
    assert_eq!(recorder["setpoint_malformed"], setpoints, "{recorder}");
    assert_eq!(recorder["setpoint_rows"], 0, "{recorder}");
    assert_eq!(recorder["truth_rows"], 1, "{recorder}");
    let diverged = &summary["diverged"];
    assert_eq!(diverged["quantity"], "position", "{diverged}");
    run.assert_nothing_left();
}

#[test]
fn a_first_setpoint_that_is_not_a_number_diverges_at_t_0_in_lockstep_as_in_sim() {
    a_nan_first_setpoint_diverges_at_t_0("dvnan1", "", 1);
}

/// Both loops with a hot standby: five processes.
const STANDBY: &str = "[redundancy]\nposition = \"hot-standby\"\nattitude = \"hot-standby\"\n";

#[test]
fn with_hot_standbys_a_first_setpoint_that_is_not_a_number_diverges_at_t_0_too() {
    // Each replica's first answer, from its own node (take_answers).
    a_nan_first_setpoint_diverges_at_t_0("dvnhs", STANDBY, 2);
}

#[test]
fn a_flight_over_between_two_drains_of_the_recorder_is_recorded_whole() {
    // The whole flight, every process's life, fits in one 300 ms pause of the recorder: each
    // process leaves only after a drain begun once its ports existed, so its samples are
    // still there to take (a publisher gone before the recorder connected took them along:
    // the truth row, and with it summary.json, was lost when a busy host kept the recorder
    // off the cores).
    let slow = format!("{STANDBY}[recorder]\ndrain_ms = 300\n");
    a_nan_first_setpoint_diverges_at_t_0("dvslow", &slow, 2);
}

#[test]
fn a_start_at_1e308_m_exits_3_at_t_0_in_sim_and_in_lockstep() {
    let run = Run::new("dvfar");
    let cfg = run.config("far.toml", FAR);
    let expected = "uav-stack: diverged at t = 0.000 s: position 1.0e308 m beyond 1000 m";
    let out = sim(&run, &cfg, "20");
    assert_eq!(diverged_line(&out, "sim"), expected);
    assert!(!stderr(&out).contains("NaN"));
    assert!(Csv::read(&run.path("sim.csv")).rows.is_empty());
    let out = lockstep(&run, &cfg, "20");
    assert_eq!(diverged_line(&out, "lockstep"), expected);
    // No truth row was flown, and the run directory is still written as far as it goes:
    // summary.json says where it diverged, with no final state.
    let report = String::from_utf8_lossy(&out.stdout);
    assert!(
        report.contains("no truth row: the flight ended before its first"),
        "{report}"
    );
    let s = run.summary_json();
    assert_eq!(s["recorder"]["truth_rows"], 0, "{s}");
    assert_eq!(s["duration_s"], 0.0, "{s}");
    assert!(s["final_position_error_m"].is_null(), "{s}");
    assert_eq!(s["diverged"]["quantity"], "position", "{s}");
    assert_eq!(s["diverged"]["value"], 1e308, "{s}");
    assert_eq!(s["verdict"]["converged"], false, "{s}");
    run.assert_nothing_left();
}

#[test]
fn eps_5_diverges_in_lockstep_where_sim_does_and_to_the_last_bit() {
    let run = Run::new("dveps5");
    let cfg = run.config("eps5.toml", EPS_5);
    let out = lockstep(&run, &cfg, "60");
    let line = diverged_line(&out, "lockstep eps = 5");
    // Warned before it flew (the first line on stderr, before the divergence's), and judged
    // after (the report, on stdout).
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.lines().next().is_some_and(
            |l| l.starts_with("warning: attitude.eps = 5 is outside the stability window")
        ),
        "no warning before the flight: {err}"
    );
    let report = String::from_utf8_lossy(&out.stdout);
    assert!(report.contains("  NOT converged: final error"), "{report}");
    let v = run.summary().verdict;
    assert!(!v.converged && !v.stability.inside_window, "{v:?}");
    let sim_out = sim(&run, &cfg, "60");
    assert_eq!(line, diverged_line(&sim_out, "sim eps = 5"));
    // The flight log up to the divergence is sim's, bit for bit.
    let truth = Csv::read(&run.out("truth.csv"));
    let sim_csv = Csv::read(&run.path("sim.csv"));
    assert_same_shared_columns(&truth, &sim_csv, "lockstep truth.csv vs sim");
    // summary.json says where, and keeps its usual keys; no restart.
    let s = run.summary();
    let d = s.diverged.as_ref().expect("summary.json says it diverged");
    let at = d.at.as_ref().expect("from the plant's diverged event");
    assert_eq!(at.quantity, "speed", "{d:?}");
    assert_eq!(at.limit, 100.0);
    assert!(at.value > 100.0, "{d:?}");
    assert_eq!(format!("uav-stack: {}", d.message), line);
    assert!((at.t_s - time_of(&line)).abs() <= 5e-4);
    // The usual keys are there (the type has them) and numbers, not null.
    for (key, v) in [
        ("duration_s", s.duration_s),
        ("final_position_error_m", s.final_position_error_m),
    ] {
        assert!(!v.is_nan(), "{key}: {s:?}");
    }
    assert_eq!(s.processes.len(), 3, "{s:?}");
    assert_eq!(s.restarts, 0);
    let events = std::fs::read_to_string(run.out("events.csv")).unwrap();
    assert!(
        events
            .lines()
            .any(|l| l.contains(",plant,diverged,state_speed,")),
        "{events}"
    );
    run.assert_nothing_left();
}

#[test]
fn a_non_finite_state_in_lockstep_exits_3_as_sim_does() {
    // In lockstep the commands are applied as sim applies them, unvalidated;
    // the non-finite state they make is what stops the flight.
    let run = Run::new("dvnan");
    let cfg = run.config("tiny.toml", EPS_TINY);
    let line = diverged_line(&lockstep(&run, &cfg, "5"), "lockstep eps = 0.004");
    assert!(line.ends_with(": not finite"), "{line}");
    assert_eq!(
        line,
        diverged_line(&sim(&run, &cfg, "5"), "sim eps = 0.004")
    );
    run.assert_nothing_left();
}

#[test]
fn a_flight_inside_the_envelope_exits_0_and_says_it_did_not_diverge() {
    let run = Run::new("dvok");
    let cfg = run.config("default.toml", "");
    let out = lockstep(&run, &cfg, "2");
    assert_success(&out, "lockstep");
    assert!(run.summary().diverged.is_none());
    // Not yet arrived after 2 s: a verdict, not a failure; the window check held.
    let v = run.summary().verdict;
    assert!(!v.converged && v.stability.inside_window, "{v:?}");
    let text =
        String::from_utf8_lossy(&out.stdout).to_string() + &String::from_utf8_lossy(&out.stderr);
    assert!(!text.contains("warning: attitude.eps"), "{text}");
    assert!(
        text.contains("  NOT converged") && text.contains(" inside the sampled-loop window"),
        "{text}"
    );
    assert_success(&sim(&run, &cfg, "2"), "sim");
    run.assert_nothing_left();
}

#[test]
fn a_real_time_flight_that_leaves_the_envelope_exits_3_without_a_restart() {
    let _lock = realtime_lock();
    let run = Run::new("dvrt");
    let cfg = run.config("leaving.toml", LEAVING);
    let mut cmd = run.run_cmd(&["--duration", "10", "--config"]);
    cmd.arg(&cfg);
    let out = run_bounded(&mut cmd, LIMIT);
    let line = diverged_line(&out, "real-time run");
    // Real time has its own delays (and rejects absurd thrust): the quantity
    // may be the position or the speed, never a number carried on.
    assert!(
        line.contains(": position ") || line.contains(": speed "),
        "{line}"
    );
    let t = time_of(&line);
    assert!(t > 0.0 && t < 10.0, "{line}");
    let s = run.summary();
    assert_eq!(s.restarts, 0, "{s:?}");
    assert_eq!(
        format!(
            "uav-stack: {}",
            s.diverged.as_ref().expect("diverged").message
        ),
        line
    );
    assert!(run.out("plant.stats.json").exists());
    run.assert_nothing_left();
}

#[test]
fn a_real_time_start_at_1e308_m_exits_3_naming_the_position() {
    let _lock = realtime_lock();
    let run = Run::new("dvrtfar");
    let cfg = run.config("far.toml", FAR);
    let mut cmd = run.run_cmd(&["--duration", "10", "--config"]);
    cmd.arg(&cfg);
    let line = diverged_line(&run_bounded(&mut cmd, LIMIT), "real-time run");
    // The first state the plant steps is the initial one (at the tick it
    // joins the clock, 0 unless it started late).
    assert!(
        line.ends_with(": position 1.0e308 m beyond 1000 m"),
        "{line}"
    );
    run.assert_nothing_left();
}

#[test]
fn certify_reads_diverging_points_of_its_sweep_and_stack_runs_as_results() {
    // eps = 0.004: its own lockstep run and half the window's lower end
    // diverge, the sweep's bisection of the lower end passes through
    // diverging points; the certificate is still made.
    let run = Run::new("dvcert");
    let cfg = run.config("tiny.toml", EPS_TINY);
    let out = run_bounded(
        uav_stack()
            .args([
                "certify",
                "--json",
                "--sweep-duration",
                "20",
                "--stack-duration",
                "3",
                "--config",
            ])
            .arg(&cfg),
        LIMIT,
    );
    assert_success(&out, "certify");
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    let lo = v["empirical_window_eps"][0].as_f64().expect("a lower end");
    assert!(0.004 < lo, "{lo}");
    let points = v["stack_lockstep"].as_array().unwrap();
    let at_eps = points
        .iter()
        .find(|p| p["eps"].as_f64() == Some(0.004))
        .expect("a lockstep point at the configured eps");
    assert_eq!(at_eps["converging"], false, "{at_eps:#}");
    for key in ["diverged", "sim_diverged"] {
        let d = at_eps[key]
            .as_str()
            .unwrap_or_else(|| panic!("{key}: {at_eps:#}"));
        assert!(d.starts_with("diverged at t = "), "{d}");
    }
    assert!(
        points.iter().any(|p| p["diverged"].is_null()),
        "a point inside the window flies: {points:#?}"
    );
    assert_eq!(v["verdict"]["certified"], false);
}
