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
    push_int(out, m.setpoint_failsafe);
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

#[cfg(test)]
mod tests {
    use super::*;
    use uav_msgs::Header;
    use uav_report::run_files::{ActuatorRow, TruthRow};

    fn rates() -> Rates {
        Rates {
            physics_hz: 4000,
            imu_hz: 1000,
            camera_hz: 50,
            position_hz: 50,
            attitude_hz: 1000,
            log_hz: 200,
        }
    }

    fn file(name: &str, columns: &str, row: &str) -> std::path::PathBuf {
        let p = uav_runtime::scratch_path(&format!("flight-log-{name}"));
        std::fs::write(&p, format!("{columns}\n{row}\n")).unwrap();
        p
    }

    #[test]
    fn rows_written_here_read_back_typed_to_the_last_bit() {
        let header = Header {
            seq: 7,
            publish_ns: 1_234_567_891,
            sample_ns: 1_234_000_000,
            tick: 4001,
            instance: 2,
        };
        let truth = Truth {
            header,
            t_s: 1.00025,
            pos_m: [0.1, -1.0 / 3.0, 1e-300],
            vel_m_s: [f64::MIN_POSITIVE, 2.5, -0.0],
            r: [1.0, 0.0, 0.0, 0.0, 0.6, -0.8, 0.0, 0.8, 0.6],
            omega_rad_s: [0.3, -0.2, 0.1],
            thrust_n: 9.81,
            torque_nm: [1e-7, -2e-7, 3.0],
        };
        let mut row = String::new();
        format_truth(&mut row, &truth, &rates(), 0.1);
        let back = TruthRow::read_all(&file("truth.csv", TRUTH_COLUMNS, &row)).unwrap();
        let t = back[0];
        assert_eq!(t.t_s, rates().tick_time_s(4001));
        assert_eq!(t.pos_m, truth.pos_m);
        assert_eq!(t.vel_m_s.map(f64::to_bits), truth.vel_m_s.map(f64::to_bits));
        assert_eq!(t.r, truth.r);
        assert_eq!(t.omega_scaled, truth.omega_rad_s.map(|w| w * 0.1));
        assert_eq!((t.thrust_n, t.torque_nm), (truth.thrust_n, truth.torque_nm));
        assert_eq!((t.tick, t.seq, t.sample_ns), (4001, 7, 1_234_000_000));
        let act = Actuator {
            header,
            thrust_n: 10.1,
            torque_nm: [0.01, -0.02, 1.0 / 7.0],
            setpoint_sample_ns: 0,
            setpoint_tick: 3920,
            setpoint_failsafe: 1,
        };
        format_actuator(&mut row, &act, &rates());
        let a = ActuatorRow::read_all(&file("actuator.csv", ACTUATOR_COLUMNS, &row)).unwrap()[0];
        assert_eq!(
            (a.tick, a.seq, a.sample_ns, a.publish_ns),
            (4001, 7, 1_234_000_000, 1_234_567_891)
        );
        assert_eq!(
            (
                a.thrust_n,
                a.torque_nm,
                a.setpoint_tick,
                a.setpoint_failsafe
            ),
            (10.1, act.torque_nm, 3920, true)
        );
    }
}
