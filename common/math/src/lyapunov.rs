//! The Lyapunov function of Proposition 1, `V = S + L` (43), of a state:
//!
//! ```text
//! S = (1/2) X^T P X,  X = (xi, v, alpha, beta), alpha = xi - q, beta = xi - q + w   (22), (17)
//! L = l tr(I - R~) + (1/2) |Omega~|^2                                               (37)
//! ```
//!
//! `P = kron(P4, I3)` (section 6) and `Omega~` in the scaled variables.

use nalgebra::{Matrix4, Vector3};

use crate::attitude::AttitudeController;
use crate::plant::RigidBodyState;
use crate::position::{PositionController, VirtualState};

/// `S` (22) with `P = kron(p4, I3)`.
pub fn translational(p4: &Matrix4<f64>, s: &RigidBodyState, v: &VirtualState) -> f64 {
    let alpha = s.pos_m - v.q_m;
    let beta = alpha + v.w_m;
    let blocks: [Vector3<f64>; 4] = [s.pos_m, s.vel_m_s, alpha, beta];
    let mut acc = 0.0;
    for i in 0..4 {
        for j in 0..4 {
            acc += p4[(i, j)] * blocks[i].dot(&blocks[j]);
        }
    }
    0.5 * acc
}

/// `L` (37) for the desired attitude that the position law asks at this state.
pub fn rotational(
    position: &PositionController,
    attitude: &AttitudeController,
    s: &RigidBodyState,
    v: &VirtualState,
) -> f64 {
    let n = position.thrust_vector(&s.pos_m, v);
    let yaw = position.yaw_rad();
    let (_, rd) = crate::desired_attitude::thrust_and_attitude(&n, yaw);
    let e = attitude.error(&rd, &s.r, &(s.omega_rad_s * attitude.gains().eps));
    attitude.gains().l * (3.0 - e.r_tilde.trace()) + 0.5 * e.omega_tilde.norm_squared()
}

/// `V = S + L` (43).
pub fn lyapunov(
    p4: &Matrix4<f64>,
    position: &PositionController,
    attitude: &AttitudeController,
    s: &RigidBodyState,
    v: &VirtualState,
) -> f64 {
    translational(p4, s, v) + rotational(position, attitude, s, v)
}
