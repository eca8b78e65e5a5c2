//! The sampled-data hover linearisation against the continuous one, and how
//! its stability window moves with delays and rates (reference case 1).

use nalgebra::Vector3;
use uav_math::linear::{HoverModel, continuous_boundary_eps, spectral_abscissa};
use uav_math::params::{AttitudeGains, PositionGains, Vehicle};
use uav_math::sampled::{Loop, SampledModel, Timing, WindowSearch};

fn case1() -> (SampledModel, HoverModel) {
    let position = PositionGains {
        kx: 1.0,
        kv: 1.0,
        k1: 1.0,
        yaw_rad: 0.0,
    };
    let attitude = AttitudeGains {
        l: 10.0,
        l1: 5.0,
        l2: 10.0,
        eps: 0.1,
    };
    let vehicle = Vehicle {
        mass_kg: 1.0,
        gravity_m_s2: 9.81,
        inertia_kg_m2: Vector3::new(0.0082, 0.0082, 0.0148),
    };
    (
        SampledModel {
            position,
            attitude,
            gravity_m_s2: 9.81,
        },
        HoverModel {
            position,
            attitude,
            vehicle,
        },
    )
}

fn default_timing() -> Timing {
    Timing {
        camera_hz: 50,
        imu_hz: 1000,
        position_hz: 50,
        attitude_hz: 1000,
        position_delay_s: 0.0,
        attitude_delay_s: 0.0,
    }
}

#[test]
fn at_very_high_rates_the_sampled_boundary_tends_to_the_continuous_one() {
    let (m, hm) = case1();
    let cont = continuous_boundary_eps(&hm).unwrap();
    assert!((cont - 1.70).abs() < 0.01, "{cont}");
    let gaps: Vec<f64> = [1_000, 10_000, 100_000]
        .iter()
        .map(|&hz| {
            let w = m
                .window(&Timing::fast(hz), &WindowSearch::default())
                .unwrap();
            (w.hi - cont).abs() / cont
        })
        .collect();
    assert!(gaps[0] > gaps[1] && gaps[1] > gaps[2], "{gaps:?}");
    assert!(gaps[2] < 1e-3, "{gaps:?}");
}

#[test]
fn at_very_high_rates_the_growth_rate_is_the_spectral_abscissa() {
    let (m, hm) = case1();
    for eps in [0.2, 0.8, 1.5] {
        let cont = spectral_abscissa(&hm.continuous(eps));
        let sampled = m.growth_rate(eps, &Timing::fast(100_000));
        assert!(
            (sampled - cont).abs() < 1e-3 * cont.abs().max(1.0),
            "{eps}: {sampled} vs {cont}"
        );
    }
}

#[test]
fn the_window_shrinks_as_delay_grows() {
    let (m, _) = case1();
    let windows: Vec<_> = [0.0, 0.5e-3, 2e-3]
        .iter()
        .map(|&d| {
            m.window(
                &default_timing().with_delays(4.0 * d, d),
                &WindowSearch::default(),
            )
            .unwrap()
        })
        .collect();
    for w in windows.windows(2) {
        assert!(w[1].lo > w[0].lo && w[1].hi < w[0].hi, "{windows:?}");
    }
}

#[test]
fn the_window_shrinks_as_the_attitude_rate_falls() {
    let (m, _) = case1();
    let windows: Vec<_> = [2000, 1000, 250]
        .iter()
        .map(|&hz| {
            let t = Timing {
                imu_hz: hz,
                attitude_hz: hz,
                ..default_timing()
            };
            m.window(&t, &WindowSearch::default()).unwrap()
        })
        .collect();
    // It shrinks (in log width) from below; the upper end, set by the slow
    // position loop, moves by well under 1 % (it even rises slightly).
    for w in windows.windows(2) {
        assert!(w[1].lo > w[0].lo, "{windows:?}");
        assert!(w[1].hi / w[1].lo < w[0].hi / w[0].lo, "{windows:?}");
        assert!((w[1].hi / w[0].hi - 1.0).abs() < 0.01, "{windows:?}");
    }
    // The lower end is the attitude loop's sampling limit: eps_min * rate
    // stays about constant.
    let products: Vec<f64> = windows
        .iter()
        .zip([2000.0, 1000.0, 250.0])
        .map(|(w, hz)| w.lo * hz)
        .collect();
    assert!(
        products.iter().all(|p| (p / products[0] - 1.0).abs() < 0.1),
        "{products:?}"
    );
}

#[test]
fn a_delay_inside_the_margin_is_stable_and_past_it_unstable() {
    let (m, _) = case1();
    let t = default_timing();
    for which in [Loop::Position, Loop::Attitude] {
        let margin = m.delay_margin_s(0.1, &t, which, 1.0).unwrap();
        assert!(margin > 0.0);
        let with = |d: f64| match which {
            Loop::Position => t.with_delays(d, 0.0),
            Loop::Attitude => t.with_delays(0.0, d),
        };
        assert!(m.stable(0.1, &with(0.9 * margin)), "{which:?}");
        assert!(!m.stable(0.1, &with(margin + 1e-5)), "{which:?}");
    }
}

/// A slow position loop makes a long hyperperiod (0.1 s at 10 Hz: 100 attitude steps), and at
/// small `eps` the attitude loop is so unstable there that the product overflows: the radius
/// is infinite and the point unstable, where the unbounded Schur iteration never returned
/// (the preflight of every flight hung on it). The window is still found.
#[test]
fn an_overflowing_monodromy_is_unstable_and_the_window_search_ends() {
    let (model, _) = case1();
    let timing = Timing {
        camera_hz: 50,
        imu_hz: 1000,
        position_hz: 10,
        attitude_hz: 1000,
        position_delay_s: 0.0005,
        attitude_delay_s: 0.0004,
    };
    let (ms, _) = model.monodromy(1e-4, &timing);
    assert!(ms.iter().flatten().any(|x| !x.is_finite()));
    assert_eq!(model.spectral_radius(1e-4, &timing), f64::INFINITY);
    assert!(!model.stable(1e-4, &timing));
    let w = model
        .window(&timing, &WindowSearch::default())
        .expect("a stable window at 10 Hz");
    assert!(w.lo > 1e-4 && w.lo < 0.1 && 0.1 < w.hi, "{w:?}");
    assert!(model.stable(0.1, &timing));
}
