//! The mathematics checked against the independent reference of
//! `tests/reference/` (numpy/scipy, continuous time) and against
//! closed-loop properties.

use nalgebra::{Matrix3, Matrix4, Vector3};
use uav_math::analysis::{
    Section6, a4, characteristic_polynomial, lyapunov_residual, routh_hurwitz, solve_lyapunov,
};
use uav_math::params::{AnalysisParams, AttitudeGains, PositionGains, Vehicle};
use uav_math::plant::RigidBodyState;
use uav_math::sim::{Rates, SimSetup, Simulation};
use uav_math::so3::{exp, orthonormality_error};

/// `tests/reference`: `$UAV_RT_REFERENCE_DIR` if set (the test binary run from
/// a copy, as CI's unprivileged pass does), else in the source tree.
fn reference_dir() -> std::path::PathBuf {
    match std::env::var_os("UAV_RT_REFERENCE_DIR").filter(|v| !v.is_empty()) {
        Some(dir) => dir.into(),
        None => std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/reference"),
    }
}

fn vehicle() -> Vehicle {
    Vehicle {
        mass_kg: 1.0,
        gravity_m_s2: 9.81,
        inertia_kg_m2: Vector3::new(0.0082, 0.0082, 0.0148),
    }
}

fn position() -> PositionGains {
    PositionGains {
        kx: 1.0,
        kv: 1.0,
        k1: 1.0,
        yaw_rad: 0.0,
    }
}

fn attitude(eps: f64) -> AttitudeGains {
    AttitudeGains {
        l: 10.0,
        l1: 5.0,
        l2: 10.0,
        eps,
    }
}

fn initial() -> RigidBodyState {
    RigidBodyState {
        pos_m: Vector3::new(1.0, -1.0, 0.5),
        vel_m_s: Vector3::zeros(),
        r: Matrix3::identity(),
        omega_rad_s: Vector3::zeros(),
    }
}

fn setup(eps: f64, rates: Rates) -> SimSetup {
    SimSetup {
        vehicle: vehicle(),
        position: position(),
        attitude: attitude(eps),
        rates,
        initial: initial(),
        scenario: Default::default(),
    }
}

fn default_rates() -> Rates {
    Rates {
        physics_hz: 4000,
        imu_hz: 1000,
        camera_hz: 50,
        position_hz: 50,
        attitude_hz: 1000,
        log_hz: 200,
    }
}

fn all_at(hz: u32) -> Rates {
    Rates {
        physics_hz: hz,
        imu_hz: hz,
        camera_hz: hz,
        position_hz: hz,
        attitude_hz: hz,
        log_hz: 200,
    }
}

fn section6() -> Section6 {
    Section6::compute(
        &vehicle(),
        &position(),
        &attitude(0.1),
        &AnalysisParams {
            eta: 0.5,
            eps_g: 0.5,
        },
    )
    .unwrap()
}

fn close(name: &str, ours: f64, theirs: f64, rel: f64) {
    let err = (ours - theirs).abs() / theirs.abs().max(1e-300);
    assert!(
        err <= rel,
        "{name}: ours {ours:e}, reference {theirs:e}, relative error {err:e}"
    );
}

#[test]
fn section_6_constants_equal_the_reference_to_1e_9() {
    let text = std::fs::read_to_string(reference_dir().join("case1-analysis.json")).unwrap();
    let r: serde_json::Value = serde_json::from_str(&text).unwrap();
    let f = |k: &str| r[k].as_f64().unwrap();
    let s = section6();
    let rel = 1e-9;
    close("P_eig_min", s.p_eig_min, f("P_eig_min"), rel);
    close("P_eig_max", s.p_eig_max, f("P_eig_max"), rel);
    close("K1", s.k1, f("K1"), rel);
    close("K2", s.k2, f("K2"), rel);
    close("Tmin", s.t_min, f("Tmin"), rel);
    close("Tmax", s.t_max, f("Tmax"), rel);
    close("c", s.c, f("c"), rel);
    close("s1", s.s1, f("s1"), rel);
    close("s2", s.s2, f("s2"), rel);
    close("s3", s.printed.s3, f("s3"), rel);
    close("b1", s.b1, f("b1"), rel);
    close("b2", s.b2, f("b2"), rel);
    close("b3", s.b3, f("b3"), rel);
    close("b4", s.printed.b4, f("b4"), rel);
    close("b5", s.printed.b5, f("b5"), rel);
    close("eps1_star", s.eps1_star, f("eps1_star"), rel);
    close("A", s.printed.a_coef, f("A"), rel);
    close("B", s.printed.b_coef, f("B"), rel);
    close("C", s.printed.c_coef, f("C"), rel);
    close("eps2_star", s.printed.eps2_star, f("eps2_star"), rel);
    close("eps_star", s.printed.eps_star, f("eps_star"), rel);
    close(
        "eps_star_numeric_sigma_PD",
        s.printed.eps_star_numeric,
        f("eps_star_numeric_sigma_PD"),
        rel,
    );
    close(
        "eps_star_with_corrected_bound_40",
        s.corrected.eps_star,
        f("eps_star_with_corrected_bound_40"),
        rel,
    );
    close("V0_bound", s.v0_bound, f("V0_bound"), rel);
    close("l_lower_bound", s.l_lower_bound, f("l_lower_bound"), rel);
    close(
        "linear_stability_boundary_eps",
        s.linear_stability_boundary_eps.unwrap(),
        f("linear_stability_boundary_eps"),
        rel,
    );
    for i in 0..4 {
        for j in 0..4 {
            let theirs = r["P4"][i][j].as_f64().unwrap();
            assert!((s.p4[(i, j)] - theirs).abs() < 1e-9 * 5.0, "P4[{i}][{j}]");
        }
    }
    assert_eq!(s.a_hurwitz_routh, r["A_hurwitz"].as_bool().unwrap());
}

#[test]
fn v0_of_the_initial_state_equals_the_reference() {
    let text = std::fs::read_to_string(reference_dir().join("case1-analysis.json")).unwrap();
    let r: serde_json::Value = serde_json::from_str(&text).unwrap();
    let sim = Simulation::new(setup(0.1, default_rates()));
    let v = uav_math::position::VirtualState::at_rest(initial().pos_m);
    let v0 = uav_math::lyapunov::lyapunov(
        &section6().p4,
        sim.position_controller(),
        sim.attitude_controller(),
        &initial(),
        &v,
    );
    close("V0", v0, r["V0"].as_f64().unwrap(), 1e-9);
}

/// A small deterministic generator of positive gains.
fn gains_grid() -> impl Iterator<Item = PositionGains> {
    let values = [0.05, 0.3, 1.0, 2.7, 11.0, 60.0];
    values.into_iter().flat_map(move |kx| {
        values.into_iter().flat_map(move |kv| {
            values.into_iter().map(move |k1| PositionGains {
                kx,
                kv,
                k1,
                yaw_rad: 0.0,
            })
        })
    })
}

#[test]
fn a_is_hurwitz_for_positive_gains_and_p_solves_the_lyapunov_equation() {
    for g in gains_grid() {
        let a = a4(&g);
        assert!(routh_hurwitz(&characteristic_polynomial(&a)), "{g:?}");
        let eig = a.complex_eigenvalues();
        assert!(eig.iter().all(|z| z.re < 0.0), "{g:?}: {eig}");
        let p = solve_lyapunov(&a, &Matrix4::identity()).unwrap();
        let scale = p.abs().max().max(1.0);
        assert!(
            lyapunov_residual(&a, &p, &Matrix4::identity()) < 1e-12 * scale,
            "{g:?}"
        );
        assert!(p.symmetric_eigen().eigenvalues.min() > 0.0);
    }
}

#[test]
fn routh_rejects_an_unstable_polynomial() {
    // (s - 1)(s + 1)(s + 2)(s + 3) = s^4 + 5 s^3 + 5 s^2 - 5 s - 6
    assert!(!routh_hurwitz(&[1.0, 5.0, 5.0, -5.0, -6.0]));
    // s^4 + s^2 + 1: roots on... complex with positive real parts too
    assert!(!routh_hurwitz(&[1.0, 0.0, 1.0, 0.0, 1.0]));
    // (s + 1)^4
    assert!(routh_hurwitz(&[1.0, 4.0, 6.0, 4.0, 1.0]));
}

/// Reads the reference trajectory: (t, position) rows.
fn reference_trajectory() -> Vec<(f64, Vector3<f64>)> {
    let text =
        std::fs::read_to_string(reference_dir().join("case1-eps0.1-continuous.csv")).unwrap();
    text.lines()
        .skip(1)
        .map(|line| {
            let v: Vec<f64> = line.split(',').map(|x| x.parse().unwrap()).collect();
            (v[0], Vector3::new(v[1], v[2], v[3]))
        })
        .collect()
}

#[test]
fn every_rate_at_10_khz_stays_within_1_mm_of_the_continuous_reference() {
    let reference = reference_trajectory();
    let rows = Simulation::new(setup(0.1, all_at(10_000))).run(20.0).rows;
    let mut worst: f64 = 0.0;
    for (t, pos) in &reference {
        let row = rows
            .iter()
            .find(|r| (r.t_s - t).abs() < 1e-9)
            .expect("a row at every reference time");
        worst = worst.max((row.state.pos_m - pos).norm());
    }
    assert!(worst < 1e-3, "largest deviation {worst:e} m");
}

#[test]
fn at_the_default_rates_the_vehicle_converges_within_1_cm_in_20_s() {
    let rows = Simulation::new(setup(0.1, default_rates())).run(20.0).rows;
    let err = rows.last().unwrap().state.pos_m.norm();
    assert!(err < 0.01, "final error {err} m");
}

#[test]
fn r_stays_orthonormal_to_1e_12_over_60_s() {
    let init = RigidBodyState {
        r: exp(&Vector3::new(0.4, -0.3, 1.0)),
        omega_rad_s: Vector3::new(1.0, -2.0, 0.5),
        ..initial()
    };
    let mut s = setup(0.1, default_rates());
    s.initial = init;
    let rows = Simulation::new(s).run(60.0).rows;
    let worst = rows
        .iter()
        .map(|r| orthonormality_error(&r.state.r))
        .fold(0.0, f64::max);
    assert!(worst < 1e-12, "{worst:e}");
    for r in &rows {
        assert!((r.state.r.determinant() - 1.0).abs() < 1e-12);
    }
}

#[test]
fn lyapunov_function_decreases_along_the_trajectory_for_small_eps() {
    // Small eps, fast loops: the closed loop is close to the continuous one
    // of the proof. V must decrease from row to row (sampled at 200 Hz).
    let rates = Rates {
        physics_hz: 20_000,
        imu_hz: 20_000,
        camera_hz: 20_000,
        position_hz: 20_000,
        attitude_hz: 20_000,
        log_hz: 200,
    };
    let mut sim = Simulation::new(setup(0.02, rates));
    let rows = sim.run(10.0).rows;
    let summary = uav_math::sim::summarize(&rows, &sim, &section6().p4);
    assert_eq!(summary.v_increases, 0, "{summary:?}");
    assert!(summary.v_final < 1e-3 * summary.v_initial, "{summary:?}");
}

#[test]
fn two_runs_of_one_configuration_are_identical_to_the_last_bit() {
    let a = Simulation::new(setup(0.1, default_rates())).run(5.0).rows;
    let b = Simulation::new(setup(0.1, default_rates())).run(5.0).rows;
    assert_eq!(a.len(), b.len());
    for (x, y) in a.iter().zip(&b) {
        assert_eq!(format!("{x:?}"), format!("{y:?}"));
    }
}

#[test]
fn a_flight_that_converges_never_leaves_the_envelope() {
    let flight = Simulation::new(setup(0.1, default_rates())).run(20.0);
    assert_eq!(flight.diverged, None);
    assert_eq!(flight.rows.len(), 20 * 200 + 1);
}

#[test]
fn a_diverging_flight_stops_at_its_first_state_outside_the_envelope() {
    // Three times the continuous stability boundary of case 1 (1.70).
    let s = setup(5.0, default_rates());
    let flight = Simulation::new(s.clone()).run(60.0);
    let d = flight.diverged.expect("eps = 5 diverges");
    // The same flight without the check, tick by tick: every row before the
    // divergence is the same, and the state at its time is the first outside.
    let mut unchecked = Simulation::new(s.clone());
    let mut rows = Vec::new();
    let first_outside = loop {
        let t_s = s.rates.tick_time_s(unchecked.tick());
        if let Err(e) = uav_math::envelope::check(unchecked.state(), t_s) {
            break e;
        }
        if let Some(r) = unchecked.step() {
            rows.push(r);
        }
    };
    assert_eq!(d, first_outside);
    assert_eq!(format!("{:?}", flight.rows), format!("{rows:?}"));
    assert!(d.t_s > 0.0 && d.t_s < 60.0, "{d}");
}

#[test]
fn a_start_outside_the_envelope_stops_at_t_0_with_no_row() {
    let mut s = setup(0.1, default_rates());
    s.initial.pos_m = Vector3::new(1e308, 0.0, 0.0);
    let flight = Simulation::new(s).run(20.0);
    assert!(flight.rows.is_empty());
    let d = flight.diverged.expect("1e308 m is outside");
    assert_eq!(d.t_s, 0.0);
    assert_eq!(d.quantity, uav_math::envelope::Quantity::Position);
    assert_eq!(d.value, 1e308);
}
