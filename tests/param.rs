//! `uav-stack param` against a real stack flying in real time: a live key set mid-flight is
//! applied by its owner at an input sample that the event log names, `get` reads it back, a
//! restarted owner flies on with it; a key fixed for the run, a value against the rules and an
//! `eps` outside the stability window are refused with the reason, and nothing changes.

mod common;

use std::process::{Child, Output};
use std::time::{Duration, Instant};

use common::*;

fn param(run: &Run, args: &[&str]) -> Output {
    let mut cmd = uav_stack();
    cmd.arg("param")
        .args(args.iter().take(1))
        .args(["--run-id", &run.id]);
    cmd.args(&args[1..]);
    run_bounded(&mut cmd, Duration::from_secs(60))
}

fn text(out: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    )
}

/// `param get KEY` as a number.
fn get(run: &Run, key: &str) -> f64 {
    let out = param(run, &["get", key]);
    assert_success(&out, "param get");
    let s = String::from_utf8_lossy(&out.stdout);
    let v = s.split('=').nth(1).unwrap_or_else(|| panic!("{s}"));
    v.trim().parse().unwrap_or_else(|_| panic!("{s}"))
}

fn refused(out: &Output, why: &str) {
    assert_eq!(out.status.code(), Some(2), "{}", text(out));
    assert!(text(out).contains(why), "{}", text(out));
}

/// The `param_set` rows of the run's event log: (tick, source, key, value).
fn param_events(run: &Run) -> Vec<(u64, String, String, f64)> {
    let events = Csv::read(&run.out("events.csv"));
    let (tick, source, kind, subject, value) = (
        events.col("tick"),
        events.col("source"),
        events.col("kind"),
        events.col("subject"),
        events.col("value"),
    );
    events
        .rows
        .iter()
        .filter(|r| r[kind] == "param_set")
        .map(|r| {
            (
                r[tick].parse().unwrap(),
                r[source].clone(),
                r[subject].clone(),
                r[value].parse().unwrap(),
            )
        })
        .collect()
}

fn wait_ended(mut child: Child) -> std::process::ExitStatus {
    let start = Instant::now();
    loop {
        if let Some(st) = child.try_wait().unwrap() {
            return st;
        }
        assert!(
            start.elapsed() < Duration::from_secs(120),
            "the stack did not end"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

#[test]
fn a_live_key_set_mid_flight_is_applied_at_a_logged_sample_and_survives_a_restart_of_its_owner() {
    let _rt = realtime_lock();
    let run = Run::new("pset");
    let child = spawn_quiet(&mut run.run_cmd(&["--duration", "10", "--kill", "attitude@6"]));
    wait_for_stack(&run.id);
    assert_eq!(get(&run, "attitude.l"), 10.0);
    let list = param(&run, &["list"]);
    assert_success(&list, "param list");
    for key in ["position.kx", "position.kv", "attitude.l", "attitude.eps"] {
        assert!(text(&list).contains(key), "{}", text(&list));
    }

    // Refused, with the reason, and nothing changes.
    refused(
        &param(&run, &["set", "plant.physics_hz", "1000"]),
        "cannot change in flight",
    );
    refused(&param(&run, &["set", "attitude.nope", "1"]), "no such key");
    refused(
        &param(&run, &["set", "position.kx", "-1"]),
        "must be a finite number > 0",
    );
    refused(
        &param(&run, &["set", "attitude.l", "ten"]),
        "must be a number",
    );
    let eps = param(&run, &["set", "attitude.eps", "5"]);
    refused(&eps, "outside the stability window");
    assert!(text(&eps).contains("--force"), "{}", text(&eps));
    assert_eq!(get(&run, "attitude.eps"), 0.1, "a refused eps is not sent");
    assert_eq!(get(&run, "position.kx"), 1.0);

    let set = param(&run, &["set", "attitude.l", "12"]);
    assert_success(&set, "param set attitude.l 12");
    assert_eq!(get(&run, "attitude.l"), 12.0);
    assert_success(
        &param(&run, &["set", "position.kx", "1.5"]),
        "param set position.kx",
    );
    let ended = wait_ended(child);
    assert!(ended.success(), "the flight: {ended}");

    // Applied at one IMU sample by the first instance, and again at the first sample of the
    // instance restarted after the kill at 6 s (which found the value in its store).
    let events = param_events(&run);
    let rates = run.effective_config().rates();
    let kill_tick = (6.0 * rates.physics_hz as f64) as u64;
    let att: Vec<_> = events.iter().filter(|e| e.2 == "attitude.l").collect();
    assert_eq!(att.len(), 2, "{events:?}");
    assert!(
        att.iter().all(|e| e.1 == "attitude" && e.3 == 12.0),
        "{events:?}"
    );
    assert!(
        att[0].0 < kill_tick && att[1].0 > kill_tick,
        "{events:?} (kill at tick {kill_tick})"
    );
    let divisor = rates.divisor(rates.attitude_hz);
    assert!(
        att.iter().all(|e| e.0 % divisor == 0),
        "at IMU samples: {events:?}"
    );
    let kx: Vec<_> = events.iter().filter(|e| e.2 == "position.kx").collect();
    assert_eq!(kx.len(), 1, "{events:?}");
    assert_eq!((kx[0].1.as_str(), kx[0].3), ("position", 1.5), "{events:?}");
    assert_eq!(
        kx[0].0 % rates.divisor(rates.position_hz),
        0,
        "at a camera sample"
    );
    assert_eq!(events.len(), 3, "nothing else was set: {events:?}");
    let s = run.summary();
    assert!(s.restarts >= 1, "the attitude loop was restarted");
    run.assert_nothing_left();

    // Every command and setpoint is the law's with the value in force at its sample.
    let (status, report) = replay(&run.path("out"));
    assert_eq!(status, 0, "{report:#}");
    for l in ["attitude", "position"] {
        assert_eq!(report[l]["differing"], 0, "{l}: {report:#}");
        assert_eq!(
            report[l]["identical"], report[l]["compared"],
            "{l}: {report:#}"
        );
    }
    // Without the param_set events, replay flies the file's values and differs from the
    // first sample computed with a new one on (the position loop's at its change, the
    // attitude loop's at its change at the latest: a new setpoint changes its commands too).
    let bare = run.path("without-param-events");
    let _ = std::fs::remove_dir_all(&bare);
    std::fs::create_dir_all(&bare).unwrap();
    for f in std::fs::read_dir(run.path("out")).unwrap().flatten() {
        if f.path().is_file() {
            std::fs::copy(f.path(), bare.join(f.file_name())).unwrap();
        }
    }
    let text = std::fs::read_to_string(run.out("events.csv")).unwrap();
    let kept: Vec<&str> = text
        .lines()
        .filter(|l| !l.contains(",param_set,"))
        .collect();
    std::fs::write(bare.join("events.csv"), kept.join("\n") + "\n").unwrap();
    let (status, report) = replay(&bare);
    assert_eq!(status, 5, "{report:#}");
    let first_change = att[0].0.min(kx[0].0);
    let d = &report["first_difference"];
    assert_eq!(
        d["tick"].as_u64(),
        Some(first_change),
        "{d:#} (changes {events:?})"
    );
    assert_eq!(d["instance"], 0, "{d:#}");
}

/// `uav-stack replay --json DIR`: its exit status and report.
fn replay(dir: &std::path::Path) -> (i32, serde_json::Value) {
    let out = run_bounded(
        uav_stack().arg("replay").arg("--json").arg(dir),
        Duration::from_secs(120),
    );
    let status = out.status.code().expect("replay exited");
    let report = serde_json::from_slice(&out.stdout)
        .unwrap_or_else(|e| panic!("no JSON report ({e}), status {status}: {}", text(&out)));
    (status, report)
}

#[test]
fn param_without_a_running_stack_says_so() {
    let run = Run::new("pnone");
    let out = param(&run, &["get", "attitude.l"]);
    assert_eq!(out.status.code(), Some(1), "{}", text(&out));
    assert!(text(&out).contains(&run.id), "{}", text(&out));
}

#[test]
fn an_eps_outside_the_window_is_sent_only_with_force_and_then_applied_in_lockstep_too() {
    let run = Run::new("pforce");
    let mut stack = start_background_stack(&run);
    refused(
        &param(&run, &["set", "attitude.eps", "5"]),
        "outside the stability window",
    );
    assert_eq!(get(&run, "attitude.eps"), 0.1);
    let forced = param(&run, &["set", "--force", "attitude.eps", "5"]);
    assert_success(&forced, "param set --force");
    assert!(
        text(&forced).contains("warning: sent with --force"),
        "{}",
        text(&forced)
    );
    assert_eq!(get(&run, "attitude.eps"), 5.0);
    // The rules are never waived.
    refused(
        &param(&run, &["set", "--force", "attitude.eps", "0"]),
        "must be a finite number > 0",
    );
    // The lockstep attitude loop applies it at its next step: the event says so.
    let start = Instant::now();
    while !std::fs::read_to_string(run.out("events.csv"))
        .unwrap_or_default()
        .contains(",param_set,attitude.eps,5")
    {
        assert!(
            start.elapsed() < Duration::from_secs(30),
            "no param_set event for attitude.eps"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    // SAFETY: signalling our own child.
    unsafe { libc::kill(stack.id() as i32, libc::SIGTERM) };
    let _ = stack.wait();
}
