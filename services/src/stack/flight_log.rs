//! The flight-log CSV layout, shared by `uav-stack sim` and the recorder of
//! the multi-process stack so that their files can be compared line by
//! line. Column names follow the reference trajectory
//! (`tests/reference/case1-eps0.1-continuous.csv`); numbers are written in
//! Rust's shortest round-trip form, so a value read back is the same bits.

use std::fmt::Write as _;

use nalgebra::{Matrix3, Vector3};
use uav_math::sim::Rates;
use uav_msgs::{Actuator, AttitudeSetpoint, Event, Truth, event};
/// The columns of each file, with their readers' types, in `uav_report::run_files`: the
/// combined log (`sim` CSV, [`COLUMNS`]), `truth.csv`, `setpoint.csv`, `actuator.csv`,
/// `events.csv`.
pub use uav_report::run_files::{
    ACTUATOR_COLUMNS, EVENT_COLUMNS, SETPOINT_COLUMNS, SIM_COLUMNS as COLUMNS, TRUTH_COLUMNS,
};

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

fn push_all(out: &mut String, values: &[f64]) {
    values.iter().for_each(|x| push(out, *x));
}

fn push_int(out: &mut String, v: u64) {
    let _ = write!(out, ",{v}");
}

/// The bookkeeping columns `tick, seq, sample_ns, publish_ns`.
fn push_header(out: &mut String, h: &uav_msgs::Header) {
    for v in [h.tick, h.seq, h.sample_ns, h.publish_ns] {
        push_int(out, v);
    }
}

/// A `truth.csv` row (no newline) into `out`, cleared first.
pub fn format_truth(out: &mut String, m: &Truth, rates: &Rates, eps: f64) {
    out.clear();
    push(out, rates.tick_time_s(m.header.tick));
    push_all(out, &m.pos_m);
    push_all(out, &m.vel_m_s);
    push_all(out, &m.r);
    push_all(out, &m.omega_rad_s.map(|w| w * eps));
    push(out, m.thrust_n);
    push(
        out,
        uav_math::so3::tilt_deg(&uav_math::so3::from_row_major(&m.r)),
    );
    push_all(out, &m.torque_nm);
    push_int(out, m.header.tick);
    push_int(out, m.header.seq);
    push_int(out, m.header.sample_ns);
}

/// A `setpoint.csv` row.
pub fn format_setpoint(out: &mut String, m: &AttitudeSetpoint, rates: &Rates) {
    out.clear();
    push(out, rates.tick_time_s(m.header.tick));
    push_header(out, &m.header);
    push_all(out, &m.rd);
    push(out, m.thrust_n);
    push_all(out, &m.q_m);
    push_all(out, &m.w_m);
}

/// An `actuator.csv` row.
pub fn format_actuator(out: &mut String, m: &Actuator, rates: &Rates) {
    out.clear();
    push(out, rates.tick_time_s(m.header.tick));
    push_header(out, &m.header);
    push(out, m.thrust_n);
    push_all(out, &m.torque_nm);
    push_int(out, m.setpoint_tick);
}

/// An `events.csv` row.
pub fn format_event(out: &mut String, m: &Event, t0_ns: u64) {
    out.clear();
    push(out, (m.header.sample_ns as f64 - t0_ns as f64) * 1e-9);
    push_int(out, m.header.sample_ns);
    push_int(out, m.header.tick);
    let _ = write!(
        out,
        ",{},{},{}",
        event::party(m.source),
        event::name(m.kind),
        event::party(m.subject)
    );
    push(out, m.value);
}
