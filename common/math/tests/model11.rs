//! Model (11) in the paper's scaled variables, integrated directly with an
//! independent, plain RK4 written here, against the physical plant driven by
//! the scaled attitude law (`Omega = eps omega`, `tau = Gamma / eps^2`); and
//! the hover linearisation against finite differences of the nonlinear loop.

use nalgebra::{DMatrix, Matrix3, Vector3};
use uav_math::attitude::AttitudeController;
use uav_math::desired_attitude::thrust_and_attitude;
use uav_math::linear::{HoverModel, N_STATES, OMEGA, Q, THETA, V, W, XI};
use uav_math::params::{AttitudeGains, PositionGains, Vehicle};
use uav_math::plant::{ActuatorCommand, Plant, RigidBodyState};
use uav_math::position::{PositionController, VirtualState};
use uav_math::so3::{exp, hat, vee};

fn vehicle() -> Vehicle {
    Vehicle {
        mass_kg: 1.3,
        gravity_m_s2: 9.81,
        inertia_kg_m2: Vector3::new(0.0082, 0.011, 0.0148),
    }
}

fn position() -> PositionGains {
    PositionGains {
        kx: 1.0,
        kv: 1.2,
        k1: 0.8,
        yaw_rad: 0.3,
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

/// Model (11): `xi' = v`, `m v' = -T R e3 + m g e3`, `eps R' = R hat(Omega)`,
/// `eps I Omega' = -Omega x I Omega + Gamma`, Gamma and T held over `h`.
fn model11_step(
    veh: &Vehicle,
    eps: f64,
    (xi, v, r, om): (Vector3<f64>, Vector3<f64>, Matrix3<f64>, Vector3<f64>),
    thrust: f64,
    gamma: &Vector3<f64>,
    h: f64,
) -> (Vector3<f64>, Vector3<f64>, Matrix3<f64>, Vector3<f64>) {
    let i = veh.inertia();
    let i_inv = i.try_inverse().unwrap();
    let f = |v: &Vector3<f64>, r: &Matrix3<f64>, om: &Vector3<f64>| {
        (
            *v,
            -(thrust / veh.mass_kg) * (r * Vector3::z()) + Vector3::z() * veh.gravity_m_s2,
            r * hat(om) / eps,
            i_inv * (-om.cross(&(i * om)) + gamma) / eps,
        )
    };
    let k1 = f(&v, &r, &om);
    let k2 = f(
        &(v + k1.1 * h / 2.0),
        &(r + k1.2 * h / 2.0),
        &(om + k1.3 * h / 2.0),
    );
    let k3 = f(
        &(v + k2.1 * h / 2.0),
        &(r + k2.2 * h / 2.0),
        &(om + k2.3 * h / 2.0),
    );
    let k4 = f(&(v + k3.1 * h), &(r + k3.2 * h), &(om + k3.3 * h));
    (
        xi + (k1.0 + k2.0 * 2.0 + k3.0 * 2.0 + k4.0) * h / 6.0,
        v + (k1.1 + k2.1 * 2.0 + k3.1 * 2.0 + k4.1) * h / 6.0,
        r + (k1.2 + k2.2 * 2.0 + k3.2 * 2.0 + k4.2) * h / 6.0,
        om + (k1.3 + k2.3 * 2.0 + k3.3 * 2.0 + k4.3) * h / 6.0,
    )
}

#[test]
fn physical_plant_with_the_scaled_law_reproduces_model_11() {
    let eps = 0.2;
    let veh = vehicle();
    let ctl = AttitudeController::new(attitude(eps), &veh);
    let plant = Plant::new(veh);
    let r0 = exp(&Vector3::new(0.5, -0.4, 0.2));
    let omega0 = Vector3::new(0.3, -0.2, 0.4); // physical
    let mut phys = RigidBodyState {
        pos_m: Vector3::new(0.5, 0.2, -0.1),
        vel_m_s: Vector3::new(0.1, 0.0, 0.2),
        r: r0,
        omega_rad_s: omega0,
    };
    let mut scaled = (phys.pos_m, phys.vel_m_s, r0, omega0 * eps);
    let mut pos_ctl = PositionController::new(position(), veh, phys.pos_m);
    let h = 1e-4;
    let mut worst: f64 = 0.0;
    for k in 0..30_000 {
        // Same sampled setpoint for both, from the physical trajectory.
        let sp = pos_ctl.update(phys.pos_m, if k == 0 { 0.0 } else { h });
        let tau = ctl.torque_nm(&sp.rd, &phys.r, &phys.omega_rad_s);
        let gamma = ctl.gamma(&sp.rd, &scaled.2, &scaled.3);
        phys = plant.step(
            &phys,
            &ActuatorCommand {
                thrust_n: sp.thrust_n,
                torque_nm: tau,
            },
            h,
        );
        scaled = model11_step(&veh, eps, scaled, sp.thrust_n, &gamma, h);
        worst = worst
            .max((phys.pos_m - scaled.0).norm())
            .max((phys.r - scaled.2).norm())
            .max((phys.omega_rad_s * eps - scaled.3).norm());
    }
    assert!(worst < 1e-8, "largest difference {worst:e}");
}

/// The nonlinear closed loop (continuous control) as a vector field of the
/// deviation state `(xi, v, q, w, theta, Omega)` around hover at yaw `psi`.
fn closed_loop_field(x: &nalgebra::DVector<f64>, eps: f64) -> nalgebra::DVector<f64> {
    let veh = vehicle();
    let b = |i: usize| Vector3::new(x[i], x[i + 1], x[i + 2]);
    let (xi, v, q, w, theta, om) = (b(XI), b(V), b(Q), b(W), b(THETA), b(OMEGA));
    let yaw = position().yaw_rad;
    let r_hover = exp(&Vector3::new(0.0, 0.0, yaw));
    let r = r_hover * exp(&theta);
    let vs = VirtualState {
        q_m: q,
        w_m: w,
        held_pos_m: xi,
    };
    let pc = PositionController::resume(position(), veh, vs);
    let (thrust, rd) = thrust_and_attitude(&pc.thrust_vector(&xi, &vs), yaw);
    let att = AttitudeController::new(attitude(eps), &veh);
    let gamma = att.gamma(&rd, &r, &om);
    let i = veh.inertia();
    let acc = -(thrust / veh.mass_kg) * (r * Vector3::z()) + Vector3::z() * veh.gravity_m_s2;
    let alpha = xi - q;
    let delta = -w - alpha - (alpha + w);
    // theta' to first order in (theta, Omega) is Omega / eps.
    let r_dot = r * hat(&om) / eps;
    let theta_dot = vee(&(r_hover.transpose() * r_dot));
    let om_dot = i.try_inverse().unwrap() * (-om.cross(&(i * om)) + gamma) / eps;
    uav_math::linear::state_vector(v, acc, -w, delta, theta_dot, om_dot)
}

#[test]
fn hover_linearisation_equals_the_jacobian_of_the_nonlinear_loop() {
    let eps = 0.3;
    let model = HoverModel {
        position: position(),
        attitude: attitude(eps),
        vehicle: vehicle(),
    };
    // The linear model is written at yaw 0 in body axes; at yaw psi the
    // translational axes rotate with it, so compare in the yaw frame.
    let lin = model.continuous(eps);
    let h = 1e-6;
    let mut jac = DMatrix::zeros(N_STATES, N_STATES);
    let yaw = exp(&Vector3::new(0.0, 0.0, position().yaw_rad));
    for j in 0..N_STATES {
        let mut e = nalgebra::DVector::zeros(N_STATES);
        e[j] = h;
        let d = (closed_loop_field(&e, eps) - closed_loop_field(&-e.clone(), eps)) / (2.0 * h);
        jac.set_column(j, &d);
    }
    // Rotate inertial blocks (xi, v, q, w) into the yaw frame.
    let mut t = DMatrix::<f64>::identity(N_STATES, N_STATES);
    for blk in [XI, V, Q, W] {
        t.view_mut((blk, blk), (3, 3)).copy_from(&yaw.transpose());
    }
    let jac_yaw = &t * jac * t.transpose();
    let diff = (&jac_yaw - &lin).abs().max();
    assert!(
        diff < 1e-5 * lin.abs().max(),
        "max difference {diff:e}\n{jac_yaw:.4}\n{lin:.4}"
    );
}
