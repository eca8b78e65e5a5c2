//! The scenario sections (`[mission]`, `[wind]`, `[sensors]`, `[actuators]`,
//! `[ground]`) and the shipped scenarios: the physics of each against an
//! independent check, the waypoint square flown, and the multi-process
//! lockstep stack equal to `sim` to the last bit with every section on.
//! (Each section's own physics has unit tests in `uav-math`: drag against a
//! hand computation, noise statistics, the lag's step response, saturation,
//! a free fall reaching the ground at `sqrt(2 h / g)`.)

mod common;

use std::time::Duration;

use common::*;
use nalgebra::Vector3;
use uav_config::Config;
use uav_math::sim::{Flight, Simulation};

const LIMIT: Duration = Duration::from_secs(180);

/// The shipped scenarios, compiled in (the tests also run from a copy without the source tree).
const SCENARIOS: [(&str, &str); 5] = [
    ("paper", include_str!("../scenarios/paper.toml")),
    ("gusty-hover", include_str!("../scenarios/gusty-hover.toml")),
    ("square-wind", include_str!("../scenarios/square-wind.toml")),
    (
        "noisy-sensors",
        include_str!("../scenarios/noisy-sensors.toml"),
    ),
    (
        "actuator-limited",
        include_str!("../scenarios/actuator-limited.toml"),
    ),
];

fn scenario(name: &str) -> &'static str {
    SCENARIOS.iter().find(|(n, _)| *n == name).unwrap().1
}

fn fly(config: &Config, duration_s: f64) -> Flight {
    Simulation::new(config.sim_setup()).run(duration_s)
}

#[test]
fn every_shipped_scenario_parses_and_the_papers_is_the_default_flight() {
    for (name, text) in SCENARIOS {
        Config::from_toml(text).unwrap_or_else(|e| panic!("scenarios/{name}.toml: {e}"));
    }
    let paper = Config::from_toml(scenario("paper")).unwrap();
    assert_eq!(paper, Config::default());
    assert_eq!(paper.scenario(), Default::default());
}

#[test]
fn every_shipped_scenario_flies_without_a_crash_or_a_divergence() {
    for (name, text) in SCENARIOS {
        let f = fly(&Config::from_toml(text).unwrap(), 30.0);
        assert!(f.diverged.is_none() && f.crashed.is_none(), "{name}: {f:?}");
        assert!((f.rows.last().unwrap().t_s - 30.0).abs() < 1e-9, "{name}");
    }
}

#[test]
fn a_steady_wind_leaves_the_offset_kv_c_v_over_m_kx_and_no_more() {
    // Law (15) has no integral action: at rest, (m kx / kv) e = c v_wind.
    let c = Config::from_toml(
        "[initial]\nposition_m = [0.0, 0.0, 0.0]\n\
         [position]\nkx = 1.5\nkv = 1.2\n\
         [wind]\nmean_m_s = [2.0, -1.0, 0.5]\ndrag_n_s_m = 0.2\n",
    )
    .unwrap();
    let f = fly(&c, 60.0);
    let expected = Vector3::new(2.0, -1.0, 0.5) * (0.2 * 1.2 / (1.0 * 1.5));
    let last = f.rows.last().unwrap();
    assert!(
        (last.state.pos_m - expected).norm() < 1e-4,
        "{} vs {expected}",
        last.state.pos_m
    );
    assert!(last.state.vel_m_s.norm() < 1e-5);
}

#[test]
fn the_waypoint_square_is_flown_every_waypoint_reached_in_order() {
    let c = Config::from_toml(scenario("square-wind")).unwrap();
    let sc = c.scenario();
    let mission = sc.mission.as_ref().unwrap();
    let wind = sc.wind.unwrap();
    // The bound: the steady wind offset, plus 0.15 m for the gusts (three of
    // their standard deviations' worth of offset, 3 * 0.5 m/s * c kv / m kx).
    let bound = wind.steady_offset_m(1.0, 1.0, 1.0).norm() + 0.15;
    let f = fly(&c, mission.end_s() + 2.0);
    assert!(f.crashed.is_none() && f.diverged.is_none());
    let mut last_reached = 0.0;
    for (i, leg) in mission.legs().iter().enumerate() {
        let reached = f
            .rows
            .iter()
            .filter(|r| r.t_s >= leg.start_s && r.t_s <= leg.hold_end_s)
            .find(|r| (r.state.pos_m - leg.to_m).norm() <= bound)
            .unwrap_or_else(|| panic!("waypoint {i} {} not reached within {bound} m", leg.to_m));
        assert!(reached.t_s >= last_reached, "waypoint {i} out of order");
        last_reached = reached.t_s;
        // And held: within the bound over the second half of its hold.
        let half = 0.5 * (leg.arrive_s() + leg.hold_end_s);
        for r in f
            .rows
            .iter()
            .filter(|r| r.t_s >= half && r.t_s <= leg.hold_end_s)
        {
            let d = (r.state.pos_m - leg.to_m).norm();
            assert!(d <= bound, "waypoint {i}: {d} m at {} s", r.t_s);
        }
    }
}

#[test]
fn the_feed_forward_tracks_the_moving_set_point_closely_and_without_it_the_vehicle_lags() {
    // The square in still air: with the reference's acceleration fed forward the
    // error dynamics are the paper's (19) and the error stays small; without it the
    // vehicle lags the set point by most of a metre at 1.5 m/s.
    let calm = |ff: bool| {
        let text = scenario("square-wind")
            .replace("feed_forward = true", &format!("feed_forward = {ff}"))
            .replace("[wind]", "[wind]\nenabled = false");
        let c = Config::from_toml(&text).unwrap();
        let f = fly(&c, 40.0);
        let from = c.scenario().mission.unwrap().legs()[0].arrive_s();
        uav_math::sim::tracking(&f.rows, from).unwrap()
    };
    let (with, without) = (calm(true), calm(false));
    assert!(with.max_m < 0.05, "{with:?}");
    assert!(
        without.max_m > 0.5 && without.rms_m > 10.0 * with.rms_m,
        "{without:?}"
    );
}

#[test]
fn saturated_and_lagged_actuators_never_apply_more_than_their_limits() {
    let c = Config::from_toml(scenario("actuator-limited")).unwrap();
    let a = c.scenario().actuators.unwrap();
    let mut sim = Simulation::new(c.sim_setup());
    let mut asked_more = false;
    for _ in 0..40_000 {
        let row = sim.step();
        let m = sim.world_state().motors;
        assert!(
            m.thrust_n >= a.thrust_limit_n[0] - 1e-12 && m.thrust_n <= a.thrust_limit_n[1] + 1e-12
        );
        for k in 0..3 {
            assert!(
                m.torque_nm[k].abs() <= a.torque_limit_nm[k] + 1e-12,
                "{m:?}"
            );
        }
        if let Some(r) = row {
            asked_more |= r.command.torque_nm.x.abs() > a.torque_limit_nm.x;
        }
    }
    assert!(
        asked_more,
        "the law asked more than the limit at least once"
    );
}

#[test]
fn a_crash_into_the_ground_ends_sim_with_status_4_and_says_when() {
    let run = Run::new("crash");
    // A vehicle 0.5 m above the ground, falling at 3 m/s.
    let cfg = run.config(
        "crash.toml",
        "[initial]\nposition_m = [0.0, 0.0, 0.5]\nvelocity_m_s = [0.0, 0.0, 3.0]\n\
         [ground]\nz_m = 1.0\ntouchdown_speed_m_s = 1.0\n",
    );
    let out = run_bounded(
        uav_stack()
            .args(["sim", "--duration", "5", "--config"])
            .arg(&cfg),
        LIMIT,
    );
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(4), "{stderr}");
    assert!(stderr.contains("crashed at t = 0.1"), "{stderr}");
    assert!(String::from_utf8_lossy(&out.stdout).contains("final position error"));
}

#[test]
fn scenario_sections_with_broken_values_name_the_key_and_the_rule() {
    for (text, key) in [
        (
            "[mission]\nwaypoints = [[0.0, 0.0, -1.0]]",
            "mission.waypoints[0]",
        ),
        (
            "[mission]\nwaypoints = [[0.0, 0.0, -1.0, -2.0]]",
            "mission.waypoints[0]",
        ),
        ("[mission]\nspeed_m_s = 0.0", "mission.speed_m_s"),
        ("[wind]\ngust_tau_s = 0.0", "wind.gust_tau_s"),
        ("[wind]\ndrag_n_s_m = -1.0", "wind.drag_n_s_m"),
        ("[sensors]\ncamera_dropout = 1.0", "sensors.camera_dropout"),
        (
            "[sensors]\ngyro_noise_rad_s = -0.1",
            "sensors.gyro_noise_rad_s",
        ),
        (
            "[actuators]\nthrust_limit_n = [12.0, 15.0]",
            "actuators.thrust_limit_n",
        ),
        (
            "[actuators]\ntorque_limit_nm = [0.1, 0.0, 0.1]",
            "actuators.torque_limit_nm[1]",
        ),
        ("[ground]\nz_m = 0.2", "initial.position_m[2]"),
        (
            "[ground]\nz_m = 2.0\n[mission]\nwaypoints = [[0.0, 0.0, 3.0, 1.0]]",
            "mission.waypoints[0]",
        ),
        ("[wind]\nspeed = 3.0", "wind.speed"),
    ] {
        let e = Config::from_toml(text).expect_err(text);
        assert_eq!(e.key, key, "{text}: {e}");
        assert!(!e.rule.is_empty());
    }
    // A section written is on; `enabled = false` keeps it off.
    let on = Config::from_toml("[wind]\nmean_m_s = [1.0, 0.0, 0.0]").unwrap();
    assert!(on.wind.enabled && on.scenario().wind.is_some());
    let off = Config::from_toml("[wind]\nenabled = false\nmean_m_s = [1.0, 0.0, 0.0]").unwrap();
    assert!(off.scenario().wind.is_none());
    assert_eq!(Config::from_toml(&on.to_toml()).unwrap(), on);
}

/// Every section on, a camera that loses one sample in five: the lockstep stack's
/// truth equals `sim`'s to the last bit, so every process draws the same noise at
/// the same tick, the lockstep handshake knows the lost samples, and the mission
/// follows the physics tick.
const EVERYTHING: &str = "
[initial]
position_m = [0.5, -0.5, 0.0]

[mission]
waypoints = [[0.0, 0.0, -1.0, 0.5], [1.5, 0.0, -1.0, 0.5]]
speed_m_s = 1.5

[wind]
mean_m_s = [1.0, 0.5, 0.0]
gust_m_s = 0.5
gust_tau_s = 1.0
drag_n_s_m = 0.1
seed = 4

[sensors]
gyro_noise_rad_s = 0.01
gyro_bias_rad_s = [0.005, 0.0, -0.002]
attitude_noise_rad = 0.003
camera_noise_m = 0.01
camera_dropout = 0.2
seed = 9

[actuators]
thrust_limit_n = [3.0, 14.0]
torque_limit_nm = [0.2, 0.2, 0.1]
motor_time_constant_ms = 8.0

[ground]
z_m = 0.8
touchdown_speed_m_s = 1.0
";

#[test]
fn lockstep_equals_sim_to_the_last_bit_with_every_section_on() {
    let run = Run::new("scn");
    let cfg = run.config("everything.toml", EVERYTHING);
    let out = run_bounded(
        run.run_cmd(&["--mode", "lockstep", "--duration", "6", "--config"])
            .arg(&cfg),
        LIMIT,
    );
    assert_success(&out, "lockstep run");
    let mut sim = uav_stack();
    sim.args(["sim", "--duration", "6", "--config"])
        .arg(&cfg)
        .arg("--out")
        .arg(run.path("sim.csv"));
    assert_success(&run_bounded(&mut sim, LIMIT), "sim");
    let truth = Csv::read(&run.out("truth.csv"));
    assert_same_shared_columns(&truth, &Csv::read(&run.path("sim.csv")), "truth vs sim");
    // The camera did lose samples, and the setpoints skip those ticks.
    let c = Config::from_toml(EVERYTHING).unwrap();
    let sc = c.scenario();
    let lost: Vec<u64> = (0..=6 * 50)
        .map(|i| i * 80)
        .filter(|t| sc.camera_dropped(*t))
        .collect();
    assert!(lost.len() > 30, "{} lost", lost.len());
    let setpoint_ticks = Csv::read(&run.out("setpoint.csv")).u64s("tick");
    assert!(lost.iter().all(|t| !setpoint_ticks.contains(t)));
    assert_eq!(setpoint_ticks.len() + lost.len(), 6 * 50 + 1);
    run.assert_nothing_left();
}

#[test]
fn a_killed_plant_pauses_the_world_and_the_restarted_one_flies_every_tick_of_the_flight() {
    let _lock = realtime_lock();
    let run = Run::new("pause");
    let cfg = run.config("gusty.toml", scenario("gusty-hover"));
    let out = run_bounded(
        run.run_cmd(&["--duration", "4", "--kill", "plant@2", "--config"])
            .arg(&cfg),
        LIMIT,
    );
    assert_success(&out, "run with a plant kill");
    run.assert_nothing_left();
    let s = run.summary();
    assert_eq!(s.restarts, 1, "{s:?}");
    // Simulated time has no gap: the restarted plant resumed at its saved tick, so the
    // truth rows run every 20 ticks (4000 / 200 Hz) from 0 to the last tick of the flight.
    // A kill between publishing a row and saving the step after it resumes one tick early
    // and publishes that row again: at most one repeat.
    let ticks = Csv::read(&run.out("truth.csv")).u64s("tick");
    let config = run.effective_config();
    let every = u64::from(config.plant.physics_hz / config.plant.truth_hz);
    assert_eq!(ticks[0], 0);
    assert_eq!(
        *ticks.last().unwrap(),
        4 * u64::from(config.plant.physics_hz)
    );
    let mut repeats = 0;
    for w in ticks.windows(2) {
        match w[1] - w[0] {
            d if d == every => {}
            0 => repeats += 1,
            d => panic!("a gap of {d} ticks after tick {}", w[0]),
        }
    }
    assert!(repeats <= 1, "{repeats} repeated rows");
    // The restarted plant says how long the world stood still.
    let events = Csv::read(&run.out("events.csv"));
    let (kind, source, value) = (
        events.col("kind"),
        events.col("source"),
        events.col("value"),
    );
    let resumed: Vec<f64> = events
        .rows
        .iter()
        .filter(|r| r[kind] == "resumed_from_saved" && r[source] == "plant")
        .map(|r| r[value].parse().unwrap())
        .collect();
    assert_eq!(resumed.len(), 1, "{resumed:?}");
    assert!(resumed[0] > 0.0);
}

/// A square of 2 m sides in wind, 1 m up, each corner held 4 s: a kill during each
/// segment leaves the rest of the segment and the hold to rejoin the nominal flight.
const SQUARE_FOR_KILLS: &str = "
[initial]
position_m = [0.0, 0.0, 0.0]

[mission]
waypoints = [[0.0, 0.0, -1.0, 4.0], [2.0, 0.0, -1.0, 4.0], [2.0, 2.0, -1.0, 4.0], [0.0, 2.0, -1.0, 4.0]]
speed_m_s = 1.5

[wind]
mean_m_s = [1.0, 0.5, 0.0]
gust_m_s = 0.3
gust_tau_s = 2.0
drag_n_s_m = 0.1
seed = 5

[ground]
z_m = 1.0
";

#[test]
fn a_kill_of_each_process_during_a_segment_of_the_square_is_survived_and_costed() {
    let _lock = realtime_lock();
    let run = Run::new("sqk");
    let cfg = run.config("square.toml", SQUARE_FOR_KILLS);
    let c = Config::from_toml(SQUARE_FOR_KILLS).unwrap();
    let legs = c.scenario().mission.unwrap().legs().to_vec();
    // Mid-segment: 6.5 s in the first side (5.25 .. 7.75), 13 s in the second, 19.5 s in
    // the third (simulated time; the plant's kill comes last, so until then wall time is
    // simulated time).
    for (k, at) in [(1, 6.5), (2, 13.0), (3, 19.5)] {
        assert!(legs[k].start_s < at && at < legs[k].arrive_s());
    }
    let out = run_bounded(
        run.run_cmd(&[
            "--duration",
            "25",
            "--kill",
            "position@6.5",
            "--kill",
            "attitude@13",
            "--kill",
            "plant@19.5",
            "--config",
        ])
        .arg(&cfg),
        LIMIT,
    );
    assert_success(&out, "the square with three kills");
    run.assert_nothing_left();
    let s = run.summary();
    assert!(s.crashed.is_none(), "{s:?}");
    assert_eq!(s.restarts, 3);
    let baseline = s.baseline_deviation_m.expect("a baseline deviation");
    assert!(baseline.is_finite() && baseline >= 0.0);
    assert_eq!(s.faults.len(), 3, "{:?}", s.faults);
    for (f, process) in s.faults.iter().zip(["position", "attitude", "plant"]) {
        assert_eq!(f.process, process);
        assert!(f.restart_ms.is_some(), "{f:?}");
        if f.detect_ms.is_none() {
            // Only a restart quicker than the consumer's timeout goes unseen: the restarted
            // position loop published before the attitude loop found its setpoint stale.
            assert_eq!(process, "position", "{f:?}");
            let published = Csv::read(&run.out("setpoint.csv")).u64s("publish_ns");
            let longest_gap_ms =
                published.windows(2).map(|w| w[1] - w[0]).max().unwrap() as f64 * 1e-6;
            assert!(
                longest_gap_ms < c.attitude.setpoint_timeout_ms + 1.0,
                "a {longest_gap_ms} ms gap in the setpoints went undetected: {f:?}"
            );
        }
        let deviation = f.max_deviation_m.expect("a deviation from the nominal");
        assert!(deviation.is_finite() && deviation >= f.deviation_at_kill_m.unwrap());
        assert!(f.max_tilt_deviation_deg.unwrap().is_finite());
        assert_eq!(f.rejoin_band_m, (2.0 * baseline).max(0.005));
        assert!(
            f.rejoin_s.is_some(),
            "{process} never rejoined the nominal flight: {f:?}"
        );
    }
    // deviation.csv holds what the figures were taken from: each fault's largest deviation is
    // the largest row of its window, and the plot marks the kills.
    let dev = uav_report::run_files::DeviationRow::read_all(&run.out("deviation.csv")).unwrap();
    assert_eq!(dev.len(), Csv::read(&run.out("truth.csv")).rows.len());
    for (i, f) in s.faults.iter().enumerate() {
        let end = s.faults.get(i + 1).map_or(u64::MAX, |n| n.kill_tick);
        let largest = dev
            .iter()
            .filter(|r| r.tick >= f.kill_tick && r.tick <= end)
            .map(|r| r.deviation_m)
            .fold(0.0, f64::max);
        assert_eq!(largest, f.max_deviation_m.unwrap(), "{f:?}");
    }
    assert!(
        s.plots.iter().any(|p| p == "deviation.png"),
        "{:?}",
        s.plots
    );
    // The report says it too (the figures themselves belong to the host and the bench).
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        stdout.contains("deviation from the nominal flight: baseline"),
        "{stdout}"
    );
}

#[test]
fn a_crash_ends_the_stack_with_status_4_and_no_restart_in_both_modes() {
    let _lock = realtime_lock();
    for mode in ["lockstep", "realtime"] {
        let run = Run::new(&format!("cr{}", &mode[..1]));
        let cfg = run.config(
            "crash.toml",
            "[initial]\nposition_m = [0.0, 0.0, 0.5]\nvelocity_m_s = [0.0, 0.0, 3.0]\n\
             [ground]\nz_m = 1.0\ntouchdown_speed_m_s = 1.0\n",
        );
        let out = run_bounded(
            run.run_cmd(&["--mode", mode, "--duration", "5", "--config"])
                .arg(&cfg),
            LIMIT,
        );
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(4), "{mode}: {stderr}");
        assert!(stderr.contains("crashed at t = "), "{mode}: {stderr}");
        run.assert_nothing_left();
        let s = run.summary();
        assert_eq!(s.restarts, 0, "{mode}");
        let at = s
            .crashed
            .expect("summary.json says crashed")
            .at
            .expect("from the event");
        if mode == "lockstep" {
            // The same contact as sim's: the tick and the descent speed, to the bit.
            let c = Config::load(Some(&cfg)).unwrap();
            let expected = fly(&c, 5.0).crashed.expect("sim crashes");
            assert_eq!((at.tick, at.speed_m_s), (expected.tick, expected.speed_m_s));
        }
    }
}
