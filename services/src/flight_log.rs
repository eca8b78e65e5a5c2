//! The flight-log CSV layout, shared by `uav-stack sim` and the recorder of
//! the multi-process stack so that their files can be compared line by
//! line. Column names follow the reference trajectory
//! (`tests/reference/case1-eps0.1-continuous.csv`); numbers are written in
//! Rust's shortest round-trip form, so a value read back is the same bits.

use std::fmt::Write as _;

use nalgebra::{Matrix3, Vector3};

/// Columns of the combined log (`sim` CSV): the reference's columns, then
/// the applied torque.
pub const COLUMNS: &str = "t,x,y,z,vx,vy,vz,qx,qy,qz,wx,wy,wz,\
r11,r12,r13,r21,r22,r23,r31,r32,r33,ox,oy,oz,T,tilt_deg,taux,tauy,tauz";

/// One row's values.
pub struct Row<'a> {
    pub t_s: f64,
    pub pos_m: &'a Vector3<f64>,
    pub vel_m_s: &'a Vector3<f64>,
    pub q_m: &'a Vector3<f64>,
    pub w_m: &'a Vector3<f64>,
    pub r: &'a Matrix3<f64>,
    /// The paper's scaled rate, `eps * omega`.
    pub omega_scaled: &'a Vector3<f64>,
    pub thrust_n: f64,
    pub torque_nm: &'a Vector3<f64>,
}

fn push(out: &mut String, v: f64) {
    if !out.is_empty() {
        out.push(',');
    }
    let _ = write!(out, "{v:e}");
}

/// Formats a row (no newline) into `out`, which is cleared first.
pub fn format_row(out: &mut String, row: &Row) {
    out.clear();
    push(out, row.t_s);
    for v in [row.pos_m, row.vel_m_s, row.q_m, row.w_m] {
        v.iter().for_each(|x| push(out, *x));
    }
    uav_math::so3::to_row_major(row.r)
        .iter()
        .for_each(|x| push(out, *x));
    row.omega_scaled.iter().for_each(|x| push(out, *x));
    push(out, row.thrust_n);
    push(out, uav_math::so3::tilt_deg(row.r));
    row.torque_nm.iter().for_each(|x| push(out, *x));
}
