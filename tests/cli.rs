//! `uav-stack analyze | sim | config` through the real binary, and every binary's `--help`.

mod common;

#[path = "support/help_text.rs"]
mod help_text;
use common::{bin_dir, reference, run_ok, uav_stack};
use help_text::flag_help;

use std::path::PathBuf;

fn scratch(name: &str) -> PathBuf {
    common::scratch("cli", name)
}

/// Compares every number of `theirs` (nested arrays too) with `ours`.
fn assert_json_close(key: &str, ours: &serde_json::Value, theirs: &serde_json::Value, rel: f64) {
    use serde_json::Value as V;
    match (ours, theirs) {
        (V::Array(a), V::Array(b)) => {
            assert_eq!(a.len(), b.len(), "{key}: length");
            for (i, (x, y)) in a.iter().zip(b).enumerate() {
                assert_json_close(&format!("{key}[{i}]"), x, y, rel);
            }
        }
        (V::Number(x), V::Number(y)) => {
            let (x, y) = (x.as_f64().unwrap(), y.as_f64().unwrap());
            // Entries that are zero in exact arithmetic (P4[0][3] is -2e-15 in
            // the reference) are compared absolutely.
            let tol = if y.abs() < 1e-12 {
                1e-12
            } else {
                rel * y.abs()
            };
            assert!((x - y).abs() <= tol, "{key}: ours {x:e}, reference {y:e}");
        }
        (x, y) => assert_eq!(x, y, "{key}"),
    }
}

#[test]
fn analyze_json_on_case1_equals_the_reference_to_1e_9() {
    let out = run_ok(
        uav_stack()
            .args(["analyze", "--json", "--config"])
            .arg(reference("case1.toml")),
    );
    let ours: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let text = std::fs::read_to_string(reference("case1-analysis.json")).unwrap();
    let theirs: serde_json::Value = serde_json::from_str(&text).unwrap();
    for (key, value) in theirs.as_object().unwrap() {
        let mine = ours
            .get(key)
            .unwrap_or_else(|| panic!("analyze --json lacks `{key}`"));
        assert_json_close(key, mine, value, 1e-9);
    }
}

#[test]
fn analyze_for_a_person_names_eps_star_and_the_boundary() {
    let out = run_ok(uav_stack().arg("analyze"));
    let text = String::from_utf8(out.stdout).unwrap();
    assert!(
        text.contains("eps* = min (63)") && text.contains("4.964795e-4"),
        "{text}"
    );
    assert!(text.contains("hover linearisation stable up to eps") && text.contains("1.700223"));
}

#[test]
fn two_sim_runs_write_identical_csvs() {
    let (a, b) = (scratch("a.csv"), scratch("b.csv"));
    for path in [&a, &b] {
        run_ok(
            uav_stack()
                .args(["sim", "--duration", "5", "--out"])
                .arg(path),
        );
    }
    let (x, y) = (std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap());
    assert!(!x.is_empty());
    assert_eq!(x, y);
}

#[test]
fn sim_csv_uses_the_reference_column_names_and_prints_a_summary() {
    let path = scratch("columns.csv");
    let out = run_ok(
        uav_stack()
            .args(["sim", "--duration", "2", "--out"])
            .arg(&path),
    );
    let summary = String::from_utf8(out.stdout).unwrap();
    for word in [
        "final position error",
        "settling time",
        "largest tilt",
        "thrust range",
        "Lyapunov V",
    ] {
        assert!(summary.contains(word), "summary lacks {word}: {summary}");
    }
    let ours = std::fs::read_to_string(&path).unwrap();
    let theirs = std::fs::read_to_string(reference("case1-eps0.1-continuous.csv")).unwrap();
    let ours_cols: Vec<&str> = ours.lines().next().unwrap().split(',').collect();
    for col in theirs.lines().next().unwrap().split(',') {
        assert!(ours_cols.contains(&col), "missing column {col}");
    }
    // 2 s at the default 200 Hz log rate, both ends included.
    assert_eq!(ours.lines().count(), 1 + 401);
}

#[test]
fn config_prints_toml_that_reads_back_the_same() {
    let out = run_ok(
        uav_stack()
            .args(["config", "--config"])
            .arg(reference("case1.toml")),
    );
    let path = scratch("effective.toml");
    std::fs::write(&path, &out.stdout).unwrap();
    let again = run_ok(uav_stack().args(["config", "--config"]).arg(&path));
    assert_eq!(out.stdout, again.stdout);
    let text = String::from_utf8(out.stdout).unwrap();
    assert!(text.contains("[attitude]") && text.contains("eps = 0.1"));
}

#[test]
fn each_broken_config_exits_with_status_2_and_names_the_key() {
    let cases = [
        ("[attitude]\nepss = 0.1\n", "attitude.epss"),
        ("[attitude]\neps = 0.0\n", "attitude.eps"),
        ("[attitude]\nl2 = -3\n", "attitude.l2"),
        ("[vehicle]\nmass_kg = -1.0\n", "vehicle.mass_kg"),
        (
            "[vehicle]\ninertia_kg_m2 = [0.1, 0.1, 0.0]\n",
            "vehicle.inertia_kg_m2[2]",
        ),
        ("[position]\nk1 = 0\n", "position.k1"),
        ("[position]\nrate_hz = 1000\n", "attitude.rate_hz"),
        ("[plant]\ncamera_hz = 70\n", "plant.camera_hz"),
        ("[plant]\nphysics_hz = 0\n", "plant.physics_hz"),
        ("[analysis]\neta = 0\n", "analysis.eta"),
        ("[analysis]\neps_g = 9.81\n", "analysis.eps_g"),
        (
            "[initial]\nrotation = [[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]\n",
            "initial.rotation",
        ),
        (
            "[initial]\nrotation = [[2.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]\n",
            "initial.rotation",
        ),
        ("[attitude]\neps = \"fast\"\n", "attitude.eps"),
        ("[attitude\neps = 1\n", "line 1"),
        (
            "[attitude]\nsetpoint_timeout_ms = 0\n",
            "attitude.setpoint_timeout_ms",
        ),
        (
            "[attitude]\nimu_timeout_ms = -5\n",
            "attitude.imu_timeout_ms",
        ),
        (
            "[position]\ncamera_timeout_ms = nan\n",
            "position.camera_timeout_ms",
        ),
        ("[plant]\nactuator_hold_ms = -1\n", "plant.actuator_hold_ms"),
        (
            "[supervisor]\nmax_restarts = 0\n",
            "supervisor.max_restarts",
        ),
        ("[supervisor]\nrestart = \"yes\"\n", "supervisor.restart"),
        (
            "[supervisor]\nrestart_window_s = 0\n",
            "supervisor.restart_window_s",
        ),
        ("[supervisor]\nbackoff = 1\n", "supervisor.backoff"),
    ];
    for (i, (text, key)) in cases.iter().enumerate() {
        let path = scratch(&format!("broken-{i}.toml"));
        std::fs::write(&path, text).unwrap();
        for sub in ["analyze", "sim", "config"] {
            let out = uav_stack()
                .args([sub, "--config"])
                .arg(&path)
                .output()
                .unwrap();
            let stderr = String::from_utf8_lossy(&out.stderr);
            assert_eq!(out.status.code(), Some(2), "{sub} {text:?}: {stderr}");
            assert_eq!(
                stderr.lines().count(),
                1,
                "{sub} {text:?}: one line, got {stderr}"
            );
            assert!(
                stderr.contains(&format!("`{key}`")),
                "{sub} {text:?}: {stderr}"
            );
            assert!(out.stdout.is_empty(), "{sub} {text:?}: nothing runs");
        }
    }
}

#[test]
fn a_missing_config_file_is_a_config_error() {
    let out = uav_stack()
        .args(["sim", "--config", "/nonexistent/uav.toml"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("/nonexistent/uav.toml"));
}

#[test]
fn help_explains_every_flag() {
    let out = run_ok(uav_stack().args(["sim", "--help"]));
    let text = String::from_utf8(out.stdout).unwrap();
    for flag in ["--config", "--duration", "--out"] {
        assert!(text.contains(flag), "{text}");
    }
}

/// A binary, its command (if any) and what its help says of each flag: `(flag, words)`.
type HelpCase<'a> = (&'a str, &'a [&'a str], &'a [(&'a str, &'a str)]);

/// Every binary's `--help` (and each `uav-stack` command's) exits 0, explains each flag in a
/// line of its own and states its default where it has one, as clap's `[default: ...]` or in
/// words.
#[test]
fn every_binary_explains_its_flags_with_their_defaults() {
    let process = [
        ("--config", "the defaults"),
        ("--run-id", "[default: manual]"),
        ("--mode", "[default: realtime]"),
        ("--t0-ns", "default: now + 0.5 s"),
        ("--out", "default: none"),
        ("--duration", "default: run until stopped"),
        ("--instance", "[default: 0]"),
    ];
    let cases: &[HelpCase] = &[
        ("uav-stack", &[], &[]),
        (
            "uav-stack",
            &["analyze"],
            &[("--config", "every key has a default"), ("--json", "JSON")],
        ),
        (
            "uav-stack",
            &["certify"],
            &[
                ("--config", "every key has a default"),
                ("--attitude-delay-ms", "default:"),
                ("--position-delay-ms", "default:"),
                (
                    "--failsafe-timeout-ms",
                    "default attitude.setpoint_timeout_ms",
                ),
                ("--sweep-duration", "[default: 120]"),
                ("--stack-duration", "[default: 10]"),
            ],
        ),
        (
            "uav-stack",
            &["sim"],
            &[("--duration", "[default: 20]"), ("--out", "default: none")],
        ),
        (
            "uav-stack",
            &["run"],
            &[
                ("--mode", "[default: realtime]"),
                ("--duration", "[default: 15]"),
                ("--out", "default runs/"),
                ("--run-id", "default: a unique one"),
                ("--timeout", "default: 30 + 10 x"),
                ("--kill", "repeatable"),
                ("--freeze", "repeatable"),
                ("--chaos", "default: none"),
                ("--chaos-freezes", "default: none"),
                ("--seed", "[default: 1]"),
            ],
        ),
        (
            "uav-stack",
            &["clean"],
            &[("--run-id", "default: every run")],
        ),
        ("uav-stack", &["config"], &[("--config", "the defaults")]),
        ("uav-plant", &[], &process),
        ("uav-position", &[], &process),
        ("uav-attitude", &[], &process),
        (
            "uav-fixture-inject",
            &[],
            &[
                ("--run-id", "Run id"),
                ("--topic", "imu"),
                ("--count", "[default: 10]"),
                ("--period-ms", "[default: 10]"),
                ("--seed", "[default: 1]"),
                ("--linger-ms", "[default: 500]"),
            ],
        ),
        (
            "uav-fixture-mismatch",
            &[],
            &[("--run-id", "Run id"), ("--variant", "layout")],
        ),
    ];
    for (bin, command, flags) in cases {
        let out = std::process::Command::new(bin_dir().join(bin))
            .args(*command)
            .arg("--help")
            .output()
            .unwrap();
        let text = String::from_utf8_lossy(&out.stdout);
        assert_eq!(
            out.status.code(),
            Some(0),
            "{bin} {command:?} --help: {text}"
        );
        for (flag, says) in *flags {
            let help = flag_help(&text, flag);
            assert!(
                help.contains(says),
                "{bin} {command:?} {flag} does not say `{says}`:\n{help}"
            );
        }
    }
}

#[test]
fn a_value_out_of_range_is_refused_with_its_rule() {
    for (bin, args, rule) in [
        (
            "uav-stack",
            &["run", "--duration=-1"][..],
            "--duration -1: must be a number of seconds > 0",
        ),
        (
            "uav-stack",
            &["run", "--timeout=-1"][..],
            "--timeout -1: must be a number of seconds > 0",
        ),
        (
            "uav-stack",
            &["sim", "--duration=0"][..],
            "--duration 0: must be a number of seconds > 0",
        ),
        (
            "uav-plant",
            &["--duration=-1", "--run-id", "refused"][..],
            "--duration -1: must be a number of seconds > 0",
        ),
    ] {
        let out = std::process::Command::new(bin_dir().join(bin))
            .args(args)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(1), "{bin} {args:?}: {err}");
        assert!(err.contains(rule), "{bin} {args:?}: {err}");
    }
}
