//! The flight-log CSV layout, shared by `uav-stack sim` and the recorder of
//! the multi-process stack so that their files can be compared line by
//! line. Column names follow the reference trajectory
//! (`tests/reference/case1-eps0.1-continuous.csv`); numbers are written in
//! Rust's shortest round-trip form (`{:e}`, by [`float_text`], which writes the same text
//! faster), so a value read back is the same bits.

use std::fmt::Write as _;

use nalgebra::{Matrix3, Vector3};
use uav_math::sim::Rates;
use uav_msgs::{Actuator, AttitudeSetpoint, Camera, Event, Imu, Truth, event};

use crate::stack::float_text;
/// The columns of each file, with their readers' types, in `uav_report::run_files`: the
/// combined log (`sim` CSV, [`COLUMNS`]), `truth.csv`, `setpoint.csv`, `actuator.csv`,
/// `imu.csv`, `camera.csv`, `events.csv`.
pub use uav_report::run_files::{
    ACTUATOR_COLUMNS, CAMERA_COLUMNS, EVENT_COLUMNS, IMU_COLUMNS, SETPOINT_COLUMNS,
    SIM_COLUMNS as COLUMNS, TRUTH_COLUMNS,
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

/// A number after a comma (none first): `{:e}`'s text, written by [`float_text::push_exp`].
fn push(out: &mut String, v: f64) {
    if !out.is_empty() {
        out.push(',');
    }
    float_text::push_exp(out, v);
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
    out.push(',');
    float_text::push_u64(out, v);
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
    push_int(out, m.header.instance);
    push_int(out, m.replica);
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
    for v in [
        m.header.instance,
        m.setpoint_seq,
        m.setpoint_instance,
        m.setpoint_sample_ns,
        m.setpoint_replica,
        m.replica,
    ] {
        push_int(out, v);
    }
}

/// An `imu.csv` row.
pub fn format_imu(out: &mut String, m: &Imu, rates: &Rates) {
    out.clear();
    push(out, rates.tick_time_s(m.header.tick));
    push_header(out, &m.header);
    push_int(out, m.header.instance);
    push_all(out, &m.r);
    push_all(out, &m.omega_rad_s);
}

/// A `camera.csv` row.
pub fn format_camera(out: &mut String, m: &Camera, rates: &Rates) {
    out.clear();
    push(out, rates.tick_time_s(m.header.tick));
    push_header(out, &m.header);
    push_int(out, m.header.instance);
    push_all(out, &m.pos_m);
}

/// An `events.csv` row, for a person as much as for a reader: `t` in seconds since the time
/// origin with nine decimals (exact: formatted from the integer nanoseconds), the value as
/// [`push_value`] writes it.
pub fn format_event(out: &mut String, m: &Event, t0_ns: u64) {
    out.clear();
    let since = i128::from(m.header.sample_ns) - i128::from(t0_ns);
    let sign = if since < 0 { "-" } else { "" };
    let ns = since.unsigned_abs();
    let _ = write!(
        out,
        "{sign}{}.{:09}",
        ns / 1_000_000_000,
        ns % 1_000_000_000
    );
    push_int(out, m.header.sample_ns);
    push_int(out, m.header.tick);
    let _ = write!(
        out,
        ",{},{},{}",
        event::party(m.source),
        event::name(m.kind),
        event::party(m.subject)
    );
    out.push(',');
    push_value(out, m.value);
    push_int(out, m.header.instance);
}

/// An event's value in plain decimals, shortest round-trip (a pid or a count reads `29422`,
/// an age `5.023`; read back, the same bits); only a magnitude no person reads in decimals (a
/// diverged state's `1e308`, below 1e-6) and non-finite values keep Rust's `e` form.
fn push_value(out: &mut String, v: f64) {
    let _ = if v == 0.0 || (v.is_finite() && (1e-6..1e15).contains(&v.abs())) {
        write!(out, "{v}")
    } else {
        write!(out, "{v:e}")
    };
}

#[cfg(test)]
mod tests {
    use super::*;
    use uav_msgs::Header;
    use uav_report::run_files::{ActuatorRow, CameraRow, EventRow, ImuRow, SetpointRow, TruthRow};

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
            setpoint_seq: 195,
            setpoint_instance: 1,
            setpoint_replica: 1,
            replica: 1,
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
        assert_eq!(
            (
                a.instance,
                a.setpoint_seq,
                a.setpoint_instance,
                a.setpoint_sample_ns
            ),
            (2, 195, 1, 0)
        );
        assert_eq!((a.setpoint_replica, a.replica), (1, 1));
        let sp = AttitudeSetpoint {
            header,
            rd: [1.0, 0.0, 0.0, 0.0, 0.6, -0.8, 0.0, 0.8, 0.6],
            thrust_n: 1.0 / 3.0,
            q_m: [1e-300, -0.1, 2.0],
            w_m: [f64::MIN_POSITIVE, 0.7, -0.0],
            replica: 1,
        };
        format_setpoint(&mut row, &sp, &rates());
        let s = SetpointRow::read_all(&file("setpoint.csv", SETPOINT_COLUMNS, &row)).unwrap()[0];
        assert_eq!((s.tick, s.seq, s.instance, s.replica), (4001, 7, 2, 1));
        assert_eq!((s.rd, s.thrust_n, s.q_m), (sp.rd, sp.thrust_n, sp.q_m));
        assert_eq!(s.w_m.map(f64::to_bits), sp.w_m.map(f64::to_bits));
        let imu = Imu {
            header,
            r: truth.r,
            omega_rad_s: [0.1 + 0.2, -1e-17, 5.0 / 7.0],
        };
        format_imu(&mut row, &imu, &rates());
        let i = ImuRow::read_all(&file("imu.csv", IMU_COLUMNS, &row)).unwrap()[0];
        assert_eq!(
            (i.tick, i.seq, i.sample_ns, i.instance),
            (4001, 7, 1_234_000_000, 2)
        );
        assert_eq!((i.r, i.omega_rad_s), (imu.r, imu.omega_rad_s));
        let cam = Camera {
            header,
            pos_m: [0.1 + 0.2, -1.0 / 3.0, 1e-300],
        };
        format_camera(&mut row, &cam, &rates());
        let c = CameraRow::read_all(&file("camera.csv", CAMERA_COLUMNS, &row)).unwrap()[0];
        assert_eq!((c.tick, c.publish_ns, c.instance), (4001, 1_234_567_891, 2));
        assert_eq!(c.pos_m, cam.pos_m);
    }

    #[test]
    fn event_rows_read_in_plain_decimals_and_back_to_the_same_values() {
        let t0_ns = 10_000_000_000;
        let event = |sample_ns, kind, value| Event {
            header: Header {
                sample_ns,
                tick: 24_016,
                ..Header::default()
            },
            kind,
            source: event::SOURCE_SUPERVISOR,
            subject: event::SOURCE_PLANT,
            value,
            ..Event::default()
        };
        let mut row = String::new();
        let mut rows = Vec::new();
        for (sample_ns, kind, value, text) in [
            (
                16_004_065_281,
                event::KILL_SENT,
                29422.0,
                "6.004065281,16004065281,24016,supervisor,kill_sent,plant,29422,0",
            ),
            (
                16_009_000_001,
                event::PROCESS_EXITED,
                -9.0,
                "6.009000001,16009000001,24016,supervisor,process_exited,plant,-9,0",
            ),
            (
                9_700_000_000,
                event::INPUT_STALE,
                5.023,
                "-0.300000000,9700000000,24016,supervisor,input_stale,plant,5.023,0",
            ),
            (
                10_000_000_000,
                event::DIVERGED,
                1e308,
                "0.000000000,10000000000,24016,supervisor,diverged,plant,1e308,0",
            ),
            (
                10_000_000_000,
                event::DIVERGED,
                f64::NAN,
                "0.000000000,10000000000,24016,supervisor,diverged,plant,NaN,0",
            ),
        ] {
            format_event(&mut row, &event(sample_ns, kind, value), t0_ns);
            assert_eq!(row, text);
            rows.push((row.clone(), sample_ns, value));
        }
        let all: Vec<String> = rows.iter().map(|r| r.0.clone()).collect();
        let back = EventRow::read_all(&file("events.csv", EVENT_COLUMNS, &all.join("\n"))).unwrap();
        for (e, (_, sample_ns, value)) in back.iter().zip(&rows) {
            let since_ns = *sample_ns as f64 - t0_ns as f64;
            assert_eq!((e.t_s * 1e9).round(), since_ns, "{e:?}");
            assert_eq!(e.wall_ns, *sample_ns);
            assert_eq!(e.value.to_bits(), value.to_bits(), "{e:?}");
        }
    }
}
