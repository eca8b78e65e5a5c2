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
    let mut csv = Csv::create(path)?;
    csv.write(rows, eps)?;
    csv.finish()
}

/// A flight-log CSV being written, rows after rows.
struct Csv {
    out: std::io::BufWriter<std::fs::File>,
    path: std::path::PathBuf,
    line: String,
}

impl Csv {
    fn create(path: &Path) -> Result<Csv, CommandError> {
        let file = std::fs::File::create(path)
            .map_err(io_context(format!("cannot create {}", path.display())))?;
        let mut csv = Csv {
            out: std::io::BufWriter::new(file),
            path: path.to_path_buf(),
            line: String::new(),
        };
        writeln!(csv.out, "{COLUMNS}").map_err(csv.write_error())?;
        Ok(csv)
    }

    fn write_error(&self) -> impl FnOnce(std::io::Error) -> CommandError {
        io_context(format!("cannot write {}", self.path.display()))
    }

    fn write(&mut self, rows: &[SimRow], eps: f64) -> Result<(), CommandError> {
        for r in rows {
            let omega_scaled: Vector3<f64> = r.state.omega_rad_s * eps;
            format_row(
                &mut self.line,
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
            writeln!(self.out, "{}", self.line).map_err(self.write_error())?;
        }
        Ok(())
    }

    fn finish(mut self) -> Result<(), CommandError> {
        self.out.flush().map_err(self.write_error())
    }
}

/// Log rows handed from the simulation to the CSV writer at a time.
const CSV_CHUNK_ROWS: usize = 512;

/// [`simulate`], with the CSV (if `out`) written by a second thread while the flight is flown:
/// the formatting costs about as much as the physics, and the machine has a second core.
fn simulate_writing(
    config: &Config,
    duration_s: f64,
    out: Option<&Path>,
) -> Result<(Simulation, Flight), CommandError> {
    let Some(path) = out else {
        return Ok(simulate(config, duration_s));
    };
    let eps = config.attitude.eps;
    let mut csv = Csv::create(path)?;
    let (to_writer, chunks) = std::sync::mpsc::sync_channel::<Vec<SimRow>>(16);
    std::thread::scope(|s| {
        let writer = s.spawn(move || {
            for chunk in chunks {
                csv.write(&chunk, eps)?;
            }
            csv.finish()
        });
        let mut sim = Simulation::new(config.sim_setup());
        let last_tick = (duration_s * f64::from(config.rates().physics_hz)).round() as u64;
        let mut rows = Vec::new();
        let diverged = loop {
            let from = rows.len();
            let taken = std::cell::Cell::new(0);
            let flown = sim.run_to(last_tick, &mut rows, || {
                taken.set(taken.get() + 1);
                taken.get() < CSV_CHUNK_ROWS
            });
            // A writer that failed has hung up: its error is told below.
            let _ = to_writer.send(rows[from..].to_vec());
            match flown {
                Err(d) => break Some(d),
                Ok(()) if sim.tick() > last_tick || sim.crashed().is_some() => break None,
                Ok(()) => {}
            }
        };
        drop(to_writer);
        writer
            .join()
            .unwrap_or_else(|panic| std::panic::resume_unwind(panic))?;
        let crashed = sim.crashed();
        Ok((
            sim,
            Flight {
                rows,
                diverged,
                crashed,
            },
        ))
    })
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

/// The line that says the CSV was written, if it was asked for.
fn wrote(out: Option<&Path>, rows: &[SimRow]) -> String {
    out.map_or(String::new(), |path| {
        format!("  wrote {} ({} rows)\n", path.display(), rows.len())
    })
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
    let (sim, flight) = simulate_writing(config, duration_s, out)?;
    let rows = &flight.rows;
    if let Some(at) = flight.diverged {
        return Err(CommandError::diverged(&at, wrote(out, rows)));
    }
    let analysis = crate::tools::analyze::analyse(config)?;
    let summary = summarize(rows, &sim, &analysis.section6.p4);
    let mut text = summary_text(config, &summary, rows.len());
    text.push_str(&wrote(out, rows));
    match flight.crashed {
        Some(c) => Err(CommandError::Crashed {
            message: c.to_string(),
            report: text,
        }),
        None => Ok(text),
    }
}
