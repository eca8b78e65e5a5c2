//! `uav-stack sim`: the single-process closed loop, its CSV and its summary.

use std::io::Write;
use std::path::Path;

use nalgebra::Vector3;
use uav_config::Config;
use uav_math::sim::{Flight, FlightSummary, SimRow, Simulation, summarize};

use crate::error::{CommandError, io_context};
use crate::stack::flight_log::{COLUMNS, Row, format_row};

/// Runs the configured closed loop for `duration_s`, or until it leaves
/// the sane envelope.
pub fn simulate(config: &Config, duration_s: f64) -> (Simulation, Flight) {
    let mut sim = Simulation::new(config.sim_setup());
    let flight = sim.run(duration_s);
    (sim, flight)
}

/// Writes the rows as the flight-log CSV.
pub fn write_csv(path: &Path, rows: &[SimRow], eps: f64) -> Result<(), CommandError> {
    let file = std::fs::File::create(path)
        .map_err(io_context(format!("cannot create {}", path.display())))?;
    let mut out = std::io::BufWriter::new(file);
    let write_err = || io_context(format!("cannot write {}", path.display()));
    writeln!(out, "{COLUMNS}").map_err(write_err())?;
    let mut line = String::new();
    for r in rows {
        let omega_scaled: Vector3<f64> = r.state.omega_rad_s * eps;
        format_row(
            &mut line,
            &Row {
                t_s: r.t_s,
                pos_m: &r.state.pos_m,
                vel_m_s: &r.state.vel_m_s,
                q_m: &r.virtual_state.q_m,
                w_m: &r.virtual_state.w_m,
                r: &r.state.r,
                omega_scaled: &omega_scaled,
                thrust_n: r.command.thrust_n,
                torque_nm: &r.command.torque_nm,
            },
        );
        writeln!(out, "{line}").map_err(write_err())?;
    }
    out.flush().map_err(write_err())
}

pub fn summary_text(config: &Config, s: &FlightSummary, rows: usize) -> String {
    let r = config.rates();
    let settle = s
        .settling_time_s
        .map_or("not settled".to_string(), |t| format!("{t:.3} s"));
    let v_verdict = if s.v_final < s.v_initial {
        "decreased"
    } else {
        "did NOT decrease"
    };
    format!(
        "sim: {:.3} s, physics {} Hz, IMU {} Hz, camera {} Hz, position loop {} Hz, attitude loop {} Hz, eps {}\n\
         \x20 final position error   {:.3e} m\n\
         \x20 settling time ({} cm)   {settle}\n\
         \x20 largest tilt           {:.3} deg\n\
         \x20 thrust range           {:.4} .. {:.4} N\n\
         \x20 Lyapunov V             {:.4e} -> {:.4e}: {v_verdict} ({} rises over {rows} samples)\n{}",
        s.duration_s,
        r.physics_hz,
        r.imu_hz,
        r.camera_hz,
        r.position_hz,
        r.attitude_hz,
        config.attitude.eps,
        s.final_position_error_m,
        s.settle_band_m * 100.0,
        s.max_tilt_deg,
        s.thrust_min_n,
        s.thrust_max_n,
        s.v_initial,
        s.v_final,
        s.v_increases,
        s.tracking.map_or(String::new(), |t| format!(
            "  mission tracking       error from the moving set point after the first waypoint: \
             max {:.3} m, rms {:.3} m\n",
            t.max_m, t.rms_m
        )),
    )
}

/// Writes the CSV if asked to; returns the line that says so.
fn write_out(out: Option<&Path>, rows: &[SimRow], eps: f64) -> Result<String, CommandError> {
    let Some(path) = out else {
        return Ok(String::new());
    };
    write_csv(path, rows, eps)?;
    Ok(format!(
        "  wrote {} ({} rows)\n",
        path.display(),
        rows.len()
    ))
}

/// The whole command. A flight that leaves the sane envelope stops there:
/// the rows before it are still written, and the command fails with
/// [`CommandError::Diverged`] (exit status 3). A crash into the ground
/// stops it too: the summary and the rows are written, and the command
/// fails with [`CommandError::Crashed`] (exit status 4).
pub fn run(config: &Config, duration_s: f64, out: Option<&Path>) -> Result<String, CommandError> {
    if !(duration_s.is_finite() && duration_s > 0.0) {
        return Err(CommandError::Failed(format!(
            "--duration {duration_s}: must be a number of seconds > 0"
        )));
    }
    let (sim, flight) = simulate(config, duration_s);
    let rows = &flight.rows;
    if let Some(at) = flight.diverged {
        let report = write_out(out, rows, config.attitude.eps)?;
        return Err(CommandError::diverged(&at, report));
    }
    let analysis = crate::tools::analyze::analyse(config)?;
    let summary = summarize(rows, &sim, &analysis.section6.p4);
    let mut text = summary_text(config, &summary, rows.len());
    text.push_str(&write_out(out, rows, config.attitude.eps)?);
    match flight.crashed {
        Some(c) => Err(CommandError::Crashed {
            message: c.to_string(),
            report: text,
        }),
        None => Ok(text),
    }
}
