//! The supervisor's watchdog on the real stack: real SIGSTOPs (`--freeze`) of real processes,
//! found hung from their heartbeats, SIGKILLed and restarted; and what must not be taken for a
//! hang: a loop overrunning its deadline every cycle, controllers waiting for a dead plant, a
//! freeze shorter than the timeout.
//!
//! Bounds, and why. The hang timeout is read back from the run's `config.toml`. The watchdog's
//! verdict comes at least the timeout after the process's last beat, which is at most one of
//! its periods before the freeze (a timer loop beats at each release: the 50 Hz position loop
//! frozen just before a release last beat almost 20 ms earlier, and is found hung that much
//! less than the timeout after the freeze), and within [`VERDICT_SLACK_MS`] more: the
//! supervisor polls every 5 ms, and these hosts preempt it for 5-20 ms, sometimes longer. What the hang cost the flight is not bounded here
//! (the faults tests cost kills); the flight must go on and the process come back.

mod common;

use std::time::Duration;

use common::*;
use uav_report::run_files::{EventRow, FaultKind, FaultReport};

/// Slack on the watchdog's verdict past the hang timeout, for its 5 ms polls and the host.
const VERDICT_SLACK_MS: f64 = 1000.0;

fn fly(run: &Run, args: &[&str], config: &str, limit_s: u64) -> Summary {
    let cfg = run.config("hangs.toml", config);
    let mut cmd = run.run_cmd(args);
    cmd.arg("--config").arg(&cfg);
    let out = run_bounded(&mut cmd, Duration::from_secs(limit_s));
    assert_success(&out, "run");
    run.assert_nothing_left();
    run.summary()
}

fn events(run: &Run) -> Vec<EventRow> {
    EventRow::read_all(&run.out("events.csv")).unwrap_or_else(|e| panic!("{e}"))
}

fn hangs(events: &[EventRow]) -> Vec<&EventRow> {
    events
        .iter()
        .filter(|e| e.kind == "hang_detected")
        .collect()
}

/// One fault found hung: its kind, the verdict within the timeout (less the process's period
/// `period_ms`, the most its last beat can precede the freeze) and the slack, the kill seen,
/// the restart, the process back.
fn assert_hang_handled(f: &FaultReport, timeout_ms: f64, period_ms: f64) {
    let what = &f.process;
    assert_eq!(f.kind, FaultKind::Hang, "{what}: {f:?}");
    assert!(!f.external, "{what}: the watchdog's kill is ours: {f:?}");
    let verdict = f
        .hang_detect_ms
        .unwrap_or_else(|| panic!("no verdict: {f:?}"));
    assert!(
        verdict >= timeout_ms - period_ms && verdict <= timeout_ms + VERDICT_SLACK_MS,
        "{what}: found hung {verdict} ms after the freeze, timeout {timeout_ms}, period \
         {period_ms}: {f:?}"
    );
    let exit = f.exit_seen_ms.unwrap_or_else(|| panic!("no exit: {f:?}"));
    let restart = f.restart_ms.unwrap_or_else(|| panic!("no restart: {f:?}"));
    assert!(verdict <= exit && exit <= restart, "{what}: {f:?}");
    assert!(f.back_ms.is_some_and(|b| b >= restart), "{what}: {f:?}");
}

#[test]
fn a_frozen_attitude_loop_position_loop_and_plant_are_each_found_hung_killed_and_restarted() {
    let _lock = realtime_lock();
    let run = Run::new("hfrz");
    let s = fly(
        &run,
        &[
            "--duration",
            "7.5",
            "--freeze",
            "attitude@1.5:1",
            "--freeze",
            "position@3.5:1",
            "--freeze",
            "plant@5.5:1",
        ],
        "",
        90,
    );
    let config = run.effective_config();
    assert_eq!(s.faults.len(), 3, "{:?}", s.faults);
    for (f, name) in s.faults.iter().zip(["attitude", "position", "plant"]) {
        assert_eq!(f.process, name, "{f:?}");
        let period_ms = 1e3 / f64::from(config.rate_hz(name));
        assert_hang_handled(f, config.supervisor.hang_timeout_ms(name), period_ms);
        assert_eq!(s.process(name).unwrap().restarts, 1, "{name}");
    }
    assert_eq!(s.restarts, 3);
    assert_eq!(s.freezes.len(), 3);
    let ev = events(&run);
    assert_eq!(hangs(&ev).len(), 3, "{:?}", hangs(&ev));
    // Killed before its thaw was due: no SIGCONT to a process that is gone.
    assert!(ev.iter().all(|e| e.kind != "thaw_sent"), "{ev:?}");
    // Each kill is a SIGKILL the supervisor saw.
    let exits: Vec<f64> = ev
        .iter()
        .filter(|e| e.kind == "process_exited")
        .map(|e| e.value)
        .collect();
    assert_eq!(exits, [-9.0; 3]);
    assert!(s.crashed.is_none() && s.diverged.is_none(), "{s:?}");
}

#[test]
fn a_loop_overrunning_its_deadline_by_10_ms_every_cycle_is_slow_not_hung() {
    let _lock = realtime_lock();
    let run = Run::new("hslow");
    let s = fly(
        &run,
        &["--duration", "3"],
        "[position]\ndeadline_us = 1000\n\
         [testing]\noverrun_loop = \"position\"\noverrun_us = 10000\noverrun_every = 1\n",
        60,
    );
    // Each cycle busy-waits 10 ms against a 1 ms deadline: it did overrun every cycle...
    let report = uav_report::latency::read_process_report(&run.path("out"), "position")
        .unwrap_or_else(|e| panic!("{e}"));
    let lp = &report.loops[0];
    assert!(lp.published > 50, "{} published", lp.published);
    assert!(lp.misses >= lp.published / 2, "{} misses", lp.misses);
    // ...and was never taken for hung.
    assert!(s.faults.is_empty(), "{:?}", s.faults);
    assert_eq!(s.restarts, 0);
    assert!(hangs(&events(&run)).is_empty());
}

#[test]
fn controllers_waiting_for_a_dead_plant_are_alive_and_only_the_plant_is_a_fault() {
    let _lock = realtime_lock();
    let run = Run::new("hwait");
    // The plant stays dead 600 ms, three hang timeouts: the controllers wait for it.
    let s = fly(
        &run,
        &["--duration", "4", "--kill", "plant@1.5"],
        "[supervisor]\nrestart_backoff_ms = 600.0\n",
        60,
    );
    let config = run.effective_config();
    assert!(
        config.supervisor.restart_backoff_ms > 2.0 * config.supervisor.hang_timeout_ms("position")
    );
    assert_eq!(s.faults.len(), 1, "{:?}", s.faults);
    let f = &s.faults[0];
    assert_eq!(
        (f.process.as_str(), f.kind),
        ("plant", FaultKind::Signal),
        "{f:?}"
    );
    assert_eq!(f.hang_detect_ms, None);
    assert_eq!(s.restarts, 1);
    assert!(hangs(&events(&run)).is_empty());
}

#[test]
fn a_freeze_shorter_than_the_hang_timeout_is_no_fault() {
    let _lock = realtime_lock();
    let run = Run::new("hshort");
    let s = fly(
        &run,
        &["--duration", "3", "--freeze", "attitude@1.5:0.05"],
        "",
        60,
    );
    assert!(s.faults.is_empty(), "{:?}", s.faults);
    assert_eq!(s.restarts, 0);
    let ev = events(&run);
    assert!(hangs(&ev).is_empty());
    // Frozen and let go on, by us.
    for kind in ["freeze_sent", "thaw_sent"] {
        assert_eq!(
            ev.iter()
                .filter(|e| e.kind == kind && e.subject == "attitude")
                .count(),
            1,
            "{kind}: {ev:?}"
        );
    }
}

#[test]
fn freeze_arguments_that_cannot_be_flown_are_refused_with_the_rule() {
    for (arg, rule) in [
        ("attitude@5", "NAME@SECONDS:SECONDS"),
        ("motor@5:1", "NAME must be one of"),
        ("attitude@5:0", "> 0"),
        ("attitude@-1:1", ">= 0"),
    ] {
        let out = uav_stack()
            .args(["run", "--duration", "3", "--freeze", arg])
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{arg}");
        assert!(
            stderr.contains(&format!("--freeze {arg}")) && stderr.contains(rule),
            "{arg}: {stderr}"
        );
    }
}
