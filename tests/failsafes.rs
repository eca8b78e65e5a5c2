//! The staged failsafes through the real processes, over a ground: a dead position loop
//! costs a level hold, an open-loop descent and the motors off on the ground, and no crash;
//! a dead attitude loop with ESCs that cut (`plant.actuator_loss = "cut"`) costs a crash,
//! reported as one. A dead process stays dead here: restart is on (with it off the run fails
//! at the death) with a backoff longer than the flight. The laws themselves have unit tests:
//! the descent law against its closed form and the stages in `setpoint_guard`, `hold`, `cut`
//! and `hover` in `actuator_hold`.

mod common;

use std::time::Duration;

use common::*;
use uav_config::{ActuatorLoss, Config};
use uav_report::run_files::EventRow;

const LIMIT: Duration = Duration::from_secs(120);

/// The shipped scenarios with a ground, compiled in.
const GROUNDED: [(&str, &str); 2] = [
    ("square-wind", include_str!("../scenarios/square-wind.toml")),
    (
        "actuator-limited",
        include_str!("../scenarios/actuator-limited.toml"),
    ),
];

/// Hover at the origin 1.5 m above a ground; a dead process stays dead; the level hold is
/// 1 s.
const OVER_GROUND: &str = "\
[initial]
position_m = [0.0, 0.0, 0.0]

[ground]
z_m = 1.5
touchdown_speed_m_s = 1.0

[attitude]
land_after_ms = 1000.0

[supervisor]
restart_backoff_ms = 60000.0
";

fn events(run: &Run) -> Vec<EventRow> {
    EventRow::read_all(&run.out("events.csv")).unwrap_or_else(|e| panic!("{e}"))
}

/// The first event of `kind` from `source`.
fn first<'a>(events: &'a [EventRow], source: &str, kind: &str) -> &'a EventRow {
    events
        .iter()
        .find(|e| e.source == source && e.kind == kind)
        .unwrap_or_else(|| panic!("no {kind} from {source}: {events:#?}"))
}

fn tick_s(config: &Config) -> f64 {
    1.0 / f64::from(config.plant.physics_hz)
}

#[test]
fn a_dead_position_loop_costs_a_level_hold_a_descent_and_the_motors_off_on_the_ground() {
    let _lock = realtime_lock();
    let run = Run::new("fsland");
    let cfg = run.config("land.toml", OVER_GROUND);
    let config = Config::load(Some(&cfg)).unwrap();
    let out = run_bounded(
        run.run_cmd(&["--duration", "8", "--kill", "position@1.5", "--config"])
            .arg(&cfg),
        LIMIT,
    );
    assert_success(&out, "the landing");
    run.assert_nothing_left();
    let s = run.summary();
    assert!(s.crashed.is_none() && s.diverged.is_none(), "{s:?}");
    assert_eq!(s.restarts, 0, "the position loop stays dead");

    // From the kill on (a host stall before it may have cost a brief failsafe of its own).
    let all = events(&run);
    let kill_ns = first(&all, "supervisor", "kill_sent").wall_ns;
    let ev: Vec<EventRow> = all.into_iter().filter(|e| e.wall_ns > kill_ns).collect();
    let entered = first(&ev, "attitude", "failsafe_entered");
    let descent = first(&ev, "attitude", "descent");
    let landed = first(&ev, "plant", "landed");
    let off = first(&ev, "attitude", "motors_off");
    assert!(
        !ev.iter()
            .any(|e| e.source == "attitude" && e.kind == "failsafe_left"),
        "{ev:#?}"
    );
    // In order: the level hold lasts land_after_ms in simulated time (to the next IMU tick the
    // attitude loop read), the motors stop once the plant has reported the touchdown (by the
    // clock: `motors_off` carries the tick of the last IMU sample the attitude loop read, which
    // can be a few ticks before the landing's when the IMU is late, as it is without real-time
    // priority).
    let held_s = (descent.tick - entered.tick) as f64 * tick_s(&config);
    assert!((1.0..1.1).contains(&held_s), "level hold {held_s} s");
    assert!(
        landed.tick > descent.tick && off.wall_ns >= landed.wall_ns,
        "{ev:#?}"
    );
    // The touchdown at the descent speed, under the crash limit; motors_off says it.
    let v_d = config.attitude.descent_speed_m_s;
    assert!(
        (landed.value - v_d).abs() < 0.1,
        "touchdown {} m/s",
        landed.value
    );
    assert_eq!(off.value, landed.value);
    // The descent took what the open-loop law says for 1.5 m from the hover (within 0.5 s:
    // the hover it starts from is the level hold's, not exactly at rest).
    let law = uav_services::loops::setpoint_guard::DescentLaw {
        hover_n: config.vehicle().hover_thrust_n(),
        gravity_m_s2: config.vehicle.gravity_m_s2,
        thrust_fraction: config.attitude.descent_thrust_fraction,
        speed_m_s: v_d,
    };
    let h = config.ground.z_m - law.descended_m(law.ramp_s());
    let expected_s = law.ramp_s() + h / v_d;
    let took_s = (landed.tick - descent.tick) as f64 * tick_s(&config);
    assert!(
        (took_s - expected_s).abs() < 0.5,
        "descent {took_s} s, law {expected_s} s"
    );

    // The summary lists the stages in order, with their times.
    let since_kill: Vec<_> = s
        .failsafe_stages
        .iter()
        .filter(|f| f.source == "attitude" && f.tick >= entered.tick)
        .collect();
    let stages: Vec<(&str, &str)> = since_kill
        .iter()
        .map(|f| (f.source.as_str(), f.stage.as_str()))
        .collect();
    assert_eq!(
        stages,
        [
            ("attitude", "failsafe_entered"),
            ("attitude", "descent"),
            ("attitude", "motors_off")
        ],
        "{s:?}"
    );
    // (The stages since the kill: a host stall before it may have staged a failsafe too.)
    assert_eq!(since_kill[1].tick, descent.tick);
    assert_eq!(since_kill[1].t_s, descent.tick as f64 * tick_s(&config));

    // On the ground with the motors off to the end: thrust 0, at the ground's height.
    let truth = run_files::read_truth(&run.out("truth.csv")).unwrap();
    let off_s = off.tick as f64 * tick_s(&config);
    let after: Vec<_> = truth.iter().filter(|t| t.t_s > off_s + 0.05).collect();
    assert!(!after.is_empty());
    for t in after {
        assert_eq!(t.thrust_n, 0.0, "{t:?}");
        assert!((t.pos_m[2] - config.ground.z_m).abs() < 1e-9, "{t:?}");
    }
}

#[test]
fn a_dead_attitude_loop_over_a_ground_with_cutting_escs_is_a_crash() {
    let _lock = realtime_lock();
    let run = Run::new("fscut");
    let cfg = run.config(
        "cut.toml",
        &format!("{OVER_GROUND}\n[plant]\nactuator_loss = \"cut\"\n"),
    );
    let out = run_bounded(
        run.run_cmd(&["--duration", "6", "--kill", "attitude@1.5", "--config"])
            .arg(&cfg),
        LIMIT,
    );
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(4), "{stderr}");
    assert!(stderr.contains("crashed at t = "), "{stderr}");
    run.assert_nothing_left();
    let s = run.summary();
    let at = s
        .crashed
        .as_ref()
        .expect("crashed")
        .at
        .expect("from the event");
    // A free fall of 1.5 m from the hover: sqrt(2 g h) = 5.4 m/s.
    let free_fall = (2.0 * 9.81 * 1.5_f64).sqrt();
    assert!((at.speed_m_s - free_fall).abs() < 0.3, "{at:?}");
    let all = events(&run);
    let kill_ns = first(&all, "supervisor", "kill_sent").wall_ns;
    let ev: Vec<EventRow> = all.into_iter().filter(|e| e.wall_ns > kill_ns).collect();
    let fallback = first(&ev, "plant", "fallback_applied");
    let cut = first(&ev, "plant", "actuators_cut");
    let crashed = first(&ev, "plant", "crashed");
    assert!(
        fallback.tick <= cut.tick && cut.tick < crashed.tick,
        "{ev:#?}"
    );
    assert_eq!(
        s.failsafe_stages
            .iter()
            .filter(|f| f.tick >= fallback.tick)
            .map(|f| f.stage.as_str())
            .collect::<Vec<_>>(),
        ["fallback_applied", "actuators_cut"]
    );
}

#[test]
fn the_shipped_scenarios_over_a_ground_cut_and_land_below_their_crash_speed() {
    for (name, text) in GROUNDED {
        let c = Config::from_toml(text).unwrap_or_else(|e| panic!("{name}: {e}"));
        assert!(c.ground.enabled, "{name}");
        assert_eq!(c.plant.actuator_loss, ActuatorLoss::Cut, "{name}");
        assert!(
            c.attitude.descent_speed_m_s < c.ground.touchdown_speed_m_s,
            "{name}: the failsafe's descent would crash"
        );
    }
    // The paper's flight has no ground, and keeps the simulator's hover.
    assert_eq!(Config::default().plant.actuator_loss, ActuatorLoss::Hover);
}
