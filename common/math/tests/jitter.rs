//! The jitter simulation (`Simulation::with_delays`): with zero delays it is
//! the simulation to the last bit; with a constant delay its stability agrees
//! with the sampled-data model (`uav_math::sampled`), an independent
//! computation of the same delayed loop (monodromy of the linearisation).

use nalgebra::{Matrix3, Vector3};
use uav_math::jitter::{CommandDelays, DelayDistribution, DelaySchedule};
use uav_math::params::{AttitudeGains, PositionGains, Vehicle};
use uav_math::plant::RigidBodyState;
use uav_math::sampled::{SampledModel, Timing};
use uav_math::sim::{Rates, SimSetup, Simulation};

fn setup(eps: f64) -> SimSetup {
    SimSetup {
        vehicle: Vehicle {
            mass_kg: 1.0,
            gravity_m_s2: 9.81,
            inertia_kg_m2: Vector3::new(0.0082, 0.0082, 0.0148),
        },
        position: PositionGains {
            kx: 1.0,
            kv: 1.0,
            k1: 1.0,
            yaw_rad: 0.0,
        },
        attitude: AttitudeGains {
            l: 10.0,
            l1: 5.0,
            l2: 10.0,
            eps,
        },
        rates: Rates {
            physics_hz: 4000,
            imu_hz: 1000,
            camera_hz: 50,
            position_hz: 50,
            attitude_hz: 1000,
            log_hz: 200,
        },
        initial: RigidBodyState {
            pos_m: Vector3::new(1.0, -1.0, 0.5),
            vel_m_s: Vector3::zeros(),
            r: Matrix3::identity(),
            omega_rad_s: Vector3::zeros(),
        },
        scenario: Default::default(),
    }
}

fn constant(position_ticks: u64, attitude_ticks: u64) -> CommandDelays {
    CommandDelays::new(
        DelaySchedule::Drawn(DelayDistribution::constant(position_ticks)),
        DelaySchedule::Drawn(DelayDistribution::constant(attitude_ticks)),
        1,
    )
}

#[test]
fn with_zero_delays_the_jitter_simulation_is_the_simulation_to_the_last_bit() {
    let zeros = DelayDistribution::from_counts([(0, 12_345)]).unwrap();
    let delays = CommandDelays::new(
        DelaySchedule::Drawn(zeros.clone()),
        DelaySchedule::Burst {
            intervals: vec![zeros.clone(), zeros],
            interval_ticks: 4000,
        },
        99,
    );
    let plain = Simulation::new(setup(0.1)).run(20.0);
    let mut jitter = Simulation::with_delays(setup(0.1), delays);
    let delayed = jitter.run(20.0);
    assert_eq!(plain.rows.len(), delayed.rows.len());
    for (a, b) in plain.rows.iter().zip(&delayed.rows) {
        assert_eq!(a, b, "at t = {}", a.t_s);
    }
    assert_eq!(jitter.dropped_commands(), (0, 0));
}

#[test]
fn a_delay_shifts_each_command_by_its_ticks() {
    // Attitude delay 3 ticks: the command in use at tick k was computed at the attitude tick
    // at least 3 ticks earlier; with the attitude loop every 4 ticks, the command of tick 4j
    // takes effect at 4j + 3, so the first rows' commands lag the undelayed flight's.
    let plain = Simulation::new(setup(0.1)).run(0.05);
    let delayed = Simulation::with_delays(setup(0.1), constant(0, 3)).run(0.05);
    // Before the first delayed command arrives (tick 3), the command is the default (zero).
    assert_eq!(delayed.rows[0].command.thrust_n, 0.0);
    assert!(plain.rows[0].command.thrust_n > 0.0);
    assert_ne!(plain.rows.last(), delayed.rows.last());
}

/// The peak position error over the last quarter of `duration_s`, against the third.
fn envelope_decays(sim: &mut Simulation, duration_s: f64) -> bool {
    let ticks = (duration_s * 4000.0) as u64;
    let (mut third, mut last) = (0.0f64, 0.0f64);
    for k in 0..ticks {
        sim.step();
        if sim.check().is_err() {
            return false;
        }
        let e = sim.state().pos_m.norm();
        if 4 * k >= 3 * ticks {
            last = last.max(e);
        } else if 2 * k >= ticks {
            third = third.max(e);
        }
    }
    last < third
}

#[test]
fn with_a_constant_delay_it_agrees_with_the_sampled_model_about_the_lower_end() {
    // 2 ms of attitude delay (8 physics ticks) raises the lower end of the window; an eps just
    // above the delayed lower end converges, one just below does not, in both models.
    let s = setup(0.1);
    let model = SampledModel {
        position: s.position,
        attitude: s.attitude,
        gravity_m_s2: 9.81,
    };
    let timing = Timing {
        camera_hz: 50,
        imu_hz: 1000,
        position_hz: 50,
        attitude_hz: 1000,
        position_delay_s: 0.0,
        attitude_delay_s: 0.002,
    };
    let window = model.window(&timing, &Default::default()).unwrap();
    let no_delay = model
        .window(&timing.with_delays(0.0, 0.0), &Default::default())
        .unwrap();
    assert!(window.lo > 1.2 * no_delay.lo, "{window:?} {no_delay:?}");
    for (eps, stable) in [(window.lo * 1.1, true), (window.lo / 1.1, false)] {
        assert_eq!(model.stable(eps, &timing), stable);
        let mut sim = Simulation::with_delays(setup(eps), constant(0, 8));
        assert_eq!(envelope_decays(&mut sim, 20.0), stable, "eps {eps}");
    }
}
