//! Cost of one call of each control law and of one physics step, on the
//! default (reference case 1) parameters, at a state in mid-flight.
//! `cargo bench -p uav-bench --bench control_laws`

use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
use nalgebra::Vector3;
use uav_math::attitude::AttitudeController;
use uav_math::params::{AttitudeGains, PositionGains, Vehicle};
use uav_math::plant::{ActuatorCommand, Plant, RigidBodyState};
use uav_math::position::PositionController;
use uav_math::so3::exp;

fn vehicle() -> Vehicle {
    Vehicle {
        mass_kg: 1.0,
        gravity_m_s2: 9.81,
        inertia_kg_m2: Vector3::new(0.0082, 0.0082, 0.0148),
    }
}

fn control_laws(c: &mut Criterion) {
    let att = AttitudeController::new(
        AttitudeGains {
            l: 10.0,
            l1: 5.0,
            l2: 10.0,
            eps: 0.1,
        },
        &vehicle(),
    );
    let rd = exp(&Vector3::new(0.05, -0.08, 0.0));
    let r = exp(&Vector3::new(0.1, 0.02, 0.3));
    let omega = Vector3::new(0.4, -0.2, 0.1);
    c.bench_function("attitude law (35), one torque", |b| {
        b.iter(|| att.torque_nm(black_box(&rd), black_box(&r), black_box(&omega)))
    });

    let gains = PositionGains {
        kx: 1.0,
        kv: 1.0,
        k1: 1.0,
        yaw_rad: 0.0,
    };
    let mut pos = PositionController::new(gains, vehicle(), Vector3::new(1.0, -1.0, 0.5));
    let xi = Vector3::new(0.9, -0.95, 0.45);
    c.bench_function("position law (15)-(16), one update", |b| {
        b.iter(|| pos.update(black_box(xi), black_box(0.02)))
    });

    let plant = Plant::new(vehicle());
    let s = RigidBodyState {
        pos_m: Vector3::new(0.3, 0.2, -0.1),
        vel_m_s: Vector3::new(0.1, -0.2, 0.05),
        r,
        omega_rad_s: omega,
    };
    let cmd = ActuatorCommand {
        thrust_n: 9.9,
        torque_nm: Vector3::new(0.01, -0.02, 0.001),
    };
    c.bench_function("plant, one RKMK4 physics step", |b| {
        b.iter(|| plant.step(black_box(&s), black_box(&cmd), black_box(2.5e-4)))
    });
}

criterion_group!(benches, control_laws);
criterion_main!(benches);
