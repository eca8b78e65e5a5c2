//! Hot standby (`[redundancy]`, README "Hot standby"), on the real stack: five processes, real
//! SIGKILLs. What is asserted is the accounting and the behaviour, never a time: which replica's
//! answers the consumer used before and after a kill (its `arbitration` record in
//! `summary.json`), that a switch-over was recorded and attributed, that the flight went on,
//! and that the replicas agree to the last bit (lockstep: equal to `sim`).

mod common;

use std::time::Duration;

use common::*;
use uav_report::run_files::{Arbitration, EventRow, FaultReport, SwitchoverReport};

const BOTH: &str = "[redundancy]\nattitude = \"hot-standby\"\nposition = \"hot-standby\"\n";
const LIMIT: Duration = Duration::from_secs(120);

/// The waypoint square in wind with both loops replicated: its first side is flown from 4.5 s
/// to 9.5 s (a 2.5 s climb, a 2 s hold, 4 m at 1.5 m/s peak), so a kill at 7 s is mid-segment.
fn square_hot_standby() -> String {
    format!("{}\n{BOTH}", include_str!("../scenarios/square-wind.toml"))
}

/// The killed primary restarted 200 ms after its exit (20 ms by default): the standby is then
/// the only one answering for long enough to be switched to on a loaded host too. With the
/// default, a standby that missed every other release under load (as `uav-ci` in CI, at the
/// normal scheduler) had answered 2 camera samples first, not the 3 a switch needs, when the
/// restarted primary joined and was preferred again: no switch at all, which is the vehicle
/// never feeling the kill, not the switch these tests are about.
fn square_hot_standby_primary_back_later() -> String {
    format!(
        "{}[supervisor]\nrestart_backoff_ms = 200\n",
        square_hot_standby()
    )
}

fn fly(run: &Run, args: &[&str], config: &str) -> Summary {
    let cfg = run.config("hs.toml", config);
    let mut cmd = run.run_cmd(args);
    cmd.arg("--config").arg(&cfg);
    let out = run_bounded(&mut cmd, LIMIT);
    assert_success(&out, "hot-standby run");
    run.assert_nothing_left();
    run.summary()
}

fn events(run: &Run) -> Vec<EventRow> {
    EventRow::read_all(&run.out("events.csv")).unwrap()
}

/// The arbitration of every instance of consumer `name`.
fn arbitrations<'a>(s: &'a Summary, name: &str) -> Vec<&'a Arbitration> {
    s.process(name)
        .unwrap_or_else(|| panic!("no process {name}"))
        .instances
        .iter()
        .filter_map(|i| i.arbitration.as_ref())
        .collect()
}

/// The only fault of a run, a kill.
fn the_fault(s: &Summary) -> &FaultReport {
    assert_eq!(s.faults.len(), 1, "{:?}", s.faults);
    &s.faults[0]
}

#[test]
fn lockstep_with_both_loops_hot_standby_equals_sim_to_the_last_bit_and_every_answer_agrees() {
    let run = Run::new("hsls");
    let s = fly(&run, &["--mode", "lockstep", "--duration", "4"], BOTH);
    let names: Vec<&str> = s.processes.iter().map(|p| p.name.as_str()).collect();
    assert_eq!(
        names,
        ["position", "position-b", "attitude", "attitude-b", "plant"]
    );
    let sim = {
        let mut cmd = uav_stack();
        cmd.args(["sim", "--duration", "4", "--out"])
            .arg(run.path("sim.csv"));
        assert_success(&run_bounded(&mut cmd, LIMIT), "sim");
        Csv::read(&run.path("sim.csv"))
    };
    let truth = Csv::read(&run.out("truth.csv"));
    assert_same_shared_columns(&truth, &sim, "hot-standby lockstep truth.csv vs sim");
    // Lockstep waits for both replicas: each consumer compared every second answer, all equal.
    let r = s.redundancy.as_ref().expect("a redundancy block");
    assert_eq!(
        (r.position.as_str(), r.attitude.as_str()),
        ("hot-standby", "hot-standby")
    );
    assert_eq!(r.disagreements, 0, "{r:?}");
    assert!(r.switchovers.is_empty(), "{:?}", r.switchovers);
    let plant = arbitrations(&s, "plant");
    assert_eq!(plant.len(), 1);
    let attitude_ticks = 4 * 1000 + 1;
    assert_eq!(plant[0].used, attitude_ticks, "{:?}", plant[0]);
    assert_eq!(plant[0].compared, attitude_ticks, "{:?}", plant[0]);
    for consumer in ["attitude", "attitude-b"] {
        let a = arbitrations(&s, consumer);
        assert_eq!(a[0].used, 4 * 50 + 1, "{consumer}: {:?}", a[0]);
        assert_eq!(a[0].compared, a[0].used, "{consumer}: {:?}", a[0]);
        assert_eq!(a[0].primary, "position");
    }
    for (name, cpu) in &r.cpu_s {
        assert!(*cpu > 0.0, "{name}: {cpu}");
    }
    // Both replicas' answers reach the flight log, each row with its replica; every answer is
    // a row or counted lost (the recorder runs at the normal scheduler beside five processes).
    let actuator = Csv::read(&run.out("actuator.csv"));
    let replicas = actuator.u64s("replica");
    for r in [0, 1] {
        assert!(replicas.contains(&r), "no row of attitude replica {r}");
    }
    let rec = &s.recorder;
    assert_eq!(replicas.len() as u64, rec.actuator_rows, "{rec:?}");
    assert_eq!(
        rec.actuator_rows + rec.actuator_lost,
        2 * attitude_ticks,
        "{rec:?}"
    );
}

#[test]
fn a_replica_made_to_disagree_is_detected_and_reported_while_the_flight_stays_the_primarys() {
    // The standby's virtual state is nudged by 1e-9 m at 1 s: from there on its setpoints
    // differ; the consumers use the primary's, so lockstep still equals `sim`.
    let run = Run::new("hsdis");
    let cfg = format!("{BOTH}[testing]\ndisagree_replica = \"position-b\"\ndisagree_at_s = 1.0\n");
    let s = fly(&run, &["--mode", "lockstep", "--duration", "3"], &cfg);
    let r = s.redundancy.as_ref().unwrap();
    // Every setpoint from 1 s to 3 s, at both attitude replicas.
    let after = 2 * 50 + 1;
    assert_eq!(r.disagreements, 2 * after, "{r:?}");
    for consumer in ["attitude", "attitude-b"] {
        let a = arbitrations(&s, consumer)[0];
        assert_eq!(a.first_disagreement_tick, Some(4000), "{a:?}");
    }
    let reported: Vec<EventRow> = events(&run)
        .into_iter()
        .filter(|e| e.kind == "replica_disagreed")
        .collect();
    assert_eq!(reported.len(), 2, "once per consumer: {reported:?}");
    assert!(
        reported
            .iter()
            .all(|e| e.subject == "position-b" && e.value == 4000.0)
    );
    let sim = {
        let mut cmd = uav_stack();
        cmd.args(["sim", "--duration", "3", "--out"])
            .arg(run.path("sim.csv"));
        assert_success(&run_bounded(&mut cmd, LIMIT), "sim");
        Csv::read(&run.path("sim.csv"))
    };
    assert_same_shared_columns(&Csv::read(&run.out("truth.csv")), &sim, "truth vs sim");
    // The attitude loop's standby, nudged in its torque: the plant reports it.
    let run = Run::new("hsdisa");
    let cfg = format!("{BOTH}[testing]\ndisagree_replica = \"attitude-b\"\ndisagree_at_s = 1.0\n");
    let s = fly(&run, &["--mode", "lockstep", "--duration", "2"], &cfg);
    let plant = arbitrations(&s, "plant")[0];
    assert_eq!(plant.disagreements, 1000 + 1, "{plant:?}");
    assert_eq!(plant.first_disagreement_tick, Some(4000), "{plant:?}");
}

/// The switch-over away from `killed` attributed to its kill, and the consumers' records:
/// the killed instance's answers stop before the new primary's first, and no answer of it is
/// used after the switch.
fn assert_switched_away(s: &Summary, f: &FaultReport, consumers: &[&str]) -> Vec<SwitchoverReport> {
    let killed = f.process.as_str();
    assert!(
        f.switchover_ms.is_some(),
        "no switch-over attributed: {f:?}"
    );
    assert!(f.longest_gap_ms.is_some(), "{f:?}");
    let r = s.redundancy.as_ref().unwrap();
    let mut found = Vec::new();
    for consumer in consumers {
        let sw = r
            .switchovers
            .iter()
            .find(|w| {
                w.consumer == *consumer && w.record.from == killed && w.declared_s >= f.kill_at_s
            })
            .unwrap_or_else(|| panic!("{consumer} did not switch away from {killed}: {r:?}"));
        // The dead instance (the last one of `killed` that ran before the kill).
        let dead = sw.record.from_instance;
        for a in arbitrations(s, consumer) {
            for src in a
                .sources
                .iter()
                .filter(|x| x.replica == killed && x.instance == dead)
            {
                assert!(
                    src.last_tick < sw.record.first_new_tick,
                    "{consumer} used {killed}#{dead} at tick {} after the switch at {}: {a:?}",
                    src.last_tick,
                    sw.record.first_new_tick
                );
            }
            // Accounting: every answer used is counted to one source.
            if a.sources_not_listed == 0 {
                assert_eq!(
                    a.sources.iter().map(|x| x.used).sum::<u64>(),
                    a.used,
                    "{a:?}"
                );
            }
        }
        assert_ne!(sw.record.to, killed);
        found.push(sw.clone());
    }
    assert_eq!(r.disagreements, 0, "{r:?}");
    found
}

#[test]
fn killing_the_attitude_primary_mid_segment_switches_the_plant_to_the_standby() {
    let _lock = realtime_lock();
    let run = Run::new("hska");
    let args = ["--duration", "8.5", "--kill", "attitude-primary@7"];
    let s = fly(&run, &args, &square_hot_standby_primary_back_later());
    let f = the_fault(&s);
    assert!(f.process.starts_with("attitude"), "{f:?}");
    assert_switched_away(&s, f, &["plant"]);
    // The killed replica came back, as the standby.
    let ev = events(&run);
    assert!(
        ev.iter()
            .any(|e| e.kind == "restarted" && e.subject == f.process),
        "{ev:?}"
    );
    assert!(s.verdict.faults.count == 1);
    assert_eq!(s.process(&f.process).unwrap().restarts, 1);
}

#[test]
fn killing_the_position_primary_mid_segment_switches_both_attitude_replicas_and_it_rejoins() {
    let _lock = realtime_lock();
    let run = Run::new("hskp");
    let args = ["--duration", "8.5", "--kill", "position-primary@7"];
    let s = fly(&run, &args, &square_hot_standby_primary_back_later());
    let f = the_fault(&s);
    assert!(f.process.starts_with("position"), "{f:?}");
    assert_switched_away(&s, f, &["attitude", "attitude-b"]);
    // The restarted replica copied the live one's virtual states before it published again.
    let ev = events(&run);
    let joined = ev
        .iter()
        .find(|e| e.kind == "replica_joined" && e.source == f.process && e.instance == 1);
    assert!(joined.is_some(), "{ev:?}");
    let setpoints = Csv::read(&run.out("setpoint.csv"));
    let replica = if f.process == "position" { 0 } else { 1 };
    let joined_tick = joined.unwrap().value as u64;
    let (ticks, replicas, instances) = (
        setpoints.u64s("tick"),
        setpoints.u64s("replica"),
        setpoints.u64s("instance"),
    );
    let first_after = (0..ticks.len())
        .filter(|&i| replicas[i] == replica && instances[i] == 1)
        .map(|i| ticks[i])
        .min()
        .expect("the restarted replica published");
    assert!(
        first_after > joined_tick,
        "published {first_after} <= joined {joined_tick}"
    );
}

#[test]
fn killing_a_standby_switches_nothing_and_killing_both_replicas_falls_back_to_the_failsafe() {
    let _lock = realtime_lock();
    let run = Run::new("hsks");
    let s = fly(
        &run,
        &["--duration", "5", "--kill", "attitude-standby@2.5"],
        BOTH,
    );
    let f = the_fault(&s);
    assert!(f.process.starts_with("attitude"), "{f:?}");
    assert_eq!(f.switchover_ms, None, "no consumer used the standby: {f:?}");
    // No consumer switched away from the killed instance (its first, instance 0): it was not
    // the one used. (Its successor may take turns as primary later, when the host stalls the
    // other.)
    let r = s.redundancy.as_ref().unwrap();
    assert!(
        !r.switchovers.iter().any(|w| w.record.from == f.process
            && w.record.from_instance == 0
            && w.declared_s >= f.kill_at_s),
        "{r:?}"
    );
    // Both attitude replicas at once: the plant's actuator failsafe, then both restart.
    let run = Run::new("hskb");
    let args = [
        "--duration",
        "5",
        "--kill",
        "attitude@2.5",
        "--kill",
        "attitude-b@2.5",
    ];
    let s = fly(
        &run,
        &args,
        &format!("{BOTH}[supervisor]\nrestart_backoff_ms = 200.0\n"),
    );
    assert_eq!(s.faults.len(), 2, "{:?}", s.faults);
    let ev = events(&run);
    let kinds_of = |source: &str| -> Vec<&str> {
        ev.iter()
            .filter(|e| e.source == source && e.t_s >= 2.5)
            .map(|e| e.kind.as_str())
            .collect()
    };
    let plant = kinds_of("plant");
    assert!(plant.contains(&"fallback_applied"), "{plant:?}");
    for replica in ["attitude", "attitude-b"] {
        assert!(
            ev.iter()
                .any(|e| e.kind == "restarted" && e.subject == replica),
            "{replica}: {ev:?}"
        );
    }
    // (Each fault's window ends at the next kill: the second one's holds the failsafe.)
    assert!(s.faults.iter().any(|f| f.failsafe), "{:?}", s.faults);
}

#[test]
fn a_hot_standby_the_config_does_not_have_is_refused_with_the_rule() {
    let run = Run::new("hsno");
    let mut cmd = run.run_cmd(&["--duration", "1", "--kill", "attitude-b@0.5"]);
    let out = run_bounded(&mut cmd, LIMIT);
    assert_eq!(out.status.code(), Some(1), "{out:?}");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("the attitude loop has no hot standby"),
        "{err}"
    );
    let cfg = run.config("bad.toml", "[testing]\ndisagree_replica = \"position-b\"\n");
    let mut cmd = run.run_cmd(&["--duration", "1", "--config"]);
    cmd.arg(&cfg);
    let out = run_bounded(&mut cmd, LIMIT);
    assert_eq!(out.status.code(), Some(2), "{out:?}");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("testing.disagree_replica") && err.contains("hot-standby"),
        "{err}"
    );
}

#[test]
fn a_live_change_of_a_replicated_loop_applies_at_the_same_sample_in_both_replicas() {
    // Lockstep, so that the replicas keep in step whatever the host does: the primary's
    // change is written for both with a tick 0.1 s ahead, and each applies it there.
    let run = Run::new("hsprm");
    let cfg = run.config("hs.toml", BOTH);
    let mut cmd = run.run_cmd(&["--mode", "lockstep", "--duration", "600", "--timeout", "60"]);
    cmd.arg("--config").arg(&cfg);
    let mut stack = spawn_quiet(&mut cmd);
    wait_for_stack(&run.id);
    for (key, value) in [("position.kx", "1.2"), ("attitude.l", "12")] {
        let mut set = uav_stack();
        set.args(["param", "set", key, value, "--run-id", &run.id]);
        assert_success(&run_bounded(&mut set, LIMIT), "param set");
    }
    let applied = |ev: &[EventRow]| -> Vec<(String, String, u64)> {
        ev.iter()
            .filter(|e| e.kind == "param_set")
            .map(|e| (e.source.clone(), e.subject.clone(), e.tick))
            .collect()
    };
    let start = std::time::Instant::now();
    let seen = loop {
        let seen = applied(&EventRow::read_all(&run.out("events.csv")).unwrap_or_default());
        if seen.len() >= 4 || start.elapsed() > Duration::from_secs(30) {
            break seen;
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    // SAFETY: signalling our own child.
    unsafe { libc::kill(stack.id() as i32, libc::SIGTERM) };
    let _ = stack.wait();
    let tick_of = |source: &str, key: &str| {
        seen.iter()
            .find(|(s, k, _)| s == source && k == key)
            .map(|(_, _, t)| *t)
            .unwrap_or_else(|| panic!("no param_set of {key} from {source}: {seen:?}"))
    };
    for (key, a, b) in [
        ("position.kx", "position", "position-b"),
        ("attitude.l", "attitude", "attitude-b"),
    ] {
        assert_eq!(tick_of(a, key), tick_of(b, key), "{key}: {seen:?}");
    }
    let ev = EventRow::read_all(&run.out("events.csv")).unwrap();
    let disagreed: Vec<&EventRow> = ev
        .iter()
        .filter(|e| e.kind == "replica_disagreed")
        .collect();
    assert!(disagreed.is_empty(), "{disagreed:?}");
}
