//! The recorder's six CSV files (`truth.csv`, `setpoint.csv`, `actuator.csv`, `events.csv`,
//! `imu.csv`, `camera.csv`): created with their header lines, flushed at once, when the
//! recorder starts (so a killed supervisor leaves at least the headers), and written with
//! [`flight_log`]'s rows, from a drain's [`Batch`] or from [`HeldSamples`] (one job per file,
//! so that several threads can write them at once; the events are never held). The text of a row depends on the sample
//! only, never on when or by which thread it is written.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use uav_math::sim::Rates;
use uav_msgs::{Actuator, AttitudeSetpoint, Camera, Event, Imu, Truth};

use crate::stack::flight_log;
use crate::stack::held_samples::{Batch, Held, HeldSamples};
use crate::stack::recorder::RecorderError;

/// What a row's text needs besides its sample.
#[derive(Debug, Clone, Copy)]
pub struct RowFormat {
    pub rates: Rates,
    /// The attitude loop's `eps`: `truth.csv` has the scaled rate `eps * omega`.
    pub eps: f64,
    /// The run's time origin: `events.csv`'s `t`.
    pub t0_ns: u64,
}

impl RowFormat {
    fn truth(&self, line: &mut String, m: &Truth) {
        flight_log::format_truth(line, m, &self.rates, self.eps);
    }
    fn setpoint(&self, line: &mut String, m: &AttitudeSetpoint) {
        flight_log::format_setpoint(line, m, &self.rates);
    }
    fn actuator(&self, line: &mut String, m: &Actuator) {
        flight_log::format_actuator(line, m, &self.rates);
    }
    fn event(&self, line: &mut String, m: &Event) {
        flight_log::format_event(line, m, self.t0_ns);
    }
    fn imu(&self, line: &mut String, m: &Imu) {
        flight_log::format_imu(line, m, &self.rates);
    }
    fn camera(&self, line: &mut String, m: &Camera) {
        flight_log::format_camera(line, m, &self.rates);
    }
}

pub(crate) fn file_error(
    what: &'static str,
    path: &Path,
) -> impl FnOnce(std::io::Error) -> RecorderError {
    let path = path.display().to_string();
    move |e| RecorderError::File {
        what,
        path,
        detail: e.to_string(),
    }
}

/// One CSV file of the run directory.
pub struct CsvFile {
    out: BufWriter<File>,
    path: PathBuf,
}

impl CsvFile {
    /// Creates it with its header line, on disk at once.
    fn create(dir: &Path, name: &str, columns: &str) -> Result<CsvFile, RecorderError> {
        let path = dir.join(name);
        let f = File::create(&path).map_err(file_error("create", &path))?;
        let mut file = CsvFile {
            out: BufWriter::new(f),
            path,
        };
        writeln!(file.out, "{columns}").map_err(file_error("write", &file.path))?;
        file.flush()?;
        Ok(file)
    }

    /// Writes one row per sample (`line` is the scratch text).
    fn rows<'a, M: 'a>(
        &mut self,
        line: &mut String,
        samples: impl IntoIterator<Item = &'a M>,
        row: impl Fn(&mut String, &M),
    ) -> Result<(), RecorderError> {
        for m in samples {
            row(line, m);
            writeln!(self.out, "{line}").map_err(file_error("write", &self.path))?;
        }
        Ok(())
    }

    fn flush(&mut self) -> Result<(), RecorderError> {
        self.out.flush().map_err(file_error("write", &self.path))
    }
}

/// Writes a file's rows with the scratch text it is given, and flushes it.
pub type WriteRows<'a> = Box<dyn FnOnce(&mut String) -> Result<(), RecorderError> + Send + 'a>;

/// Writing one file's held rows, with roughly what it costs.
pub struct CsvJob<'a> {
    /// Rows times the numbers of a row (an integer counted as a quarter): what the file costs
    /// to format, to share the files between threads evenly.
    pub weight: usize,
    pub write: WriteRows<'a>,
}

impl<'a> CsvJob<'a> {
    fn new<M: Copy + Sync>(
        file: &'a mut CsvFile,
        held: &'a Held<M>,
        numbers_per_row: usize,
        row: impl Fn(&mut String, &M) + Send + 'a,
    ) -> CsvJob<'a> {
        CsvJob {
            weight: held.len() * numbers_per_row,
            write: Box::new(move |line| {
                file.rows(line, held.iter(), row)?;
                file.flush()
            }),
        }
    }
}

/// The six files.
pub struct CsvFiles {
    truth: CsvFile,
    setpoint: CsvFile,
    actuator: CsvFile,
    events: CsvFile,
    imu: CsvFile,
    camera: CsvFile,
}

impl CsvFiles {
    /// Creates the six files in `dir`, each with its header line.
    pub fn create(dir: &Path) -> Result<CsvFiles, RecorderError> {
        Ok(CsvFiles {
            truth: CsvFile::create(dir, "truth.csv", flight_log::TRUTH_COLUMNS)?,
            setpoint: CsvFile::create(dir, "setpoint.csv", flight_log::SETPOINT_COLUMNS)?,
            actuator: CsvFile::create(dir, "actuator.csv", flight_log::ACTUATOR_COLUMNS)?,
            events: CsvFile::create(dir, "events.csv", flight_log::EVENT_COLUMNS)?,
            imu: CsvFile::create(dir, "imu.csv", flight_log::IMU_COLUMNS)?,
            camera: CsvFile::create(dir, "camera.csv", flight_log::CAMERA_COLUMNS)?,
        })
    }

    /// Writes a batch's rows and flushes every file (the streaming write: what was written
    /// survives a kill).
    pub fn write_batch(
        &mut self,
        b: &Batch,
        f: &RowFormat,
        line: &mut String,
    ) -> Result<(), RecorderError> {
        self.truth.rows(line, &b.truth, |l, m| f.truth(l, m))?;
        self.setpoint
            .rows(line, &b.setpoint, |l, m| f.setpoint(l, m))?;
        self.actuator
            .rows(line, &b.actuator, |l, m| f.actuator(l, m))?;
        self.events.rows(line, &b.events, |l, m| f.event(l, m))?;
        self.imu.rows(line, &b.imu, |l, m| f.imu(l, m))?;
        self.camera.rows(line, &b.camera, |l, m| f.camera(l, m))?;
        for file in [
            &mut self.truth,
            &mut self.setpoint,
            &mut self.actuator,
            &mut self.events,
            &mut self.imu,
            &mut self.camera,
        ] {
            file.flush()?;
        }
        Ok(())
    }

    /// Writes events' rows and flushes `events.csv`: a lockstep recorder that holds the other
    /// topics writes the events (a few a run) as they come, since people and tests watch
    /// `events.csv` live (a `param_set` says at which tick a change took effect).
    pub fn write_events(
        &mut self,
        events: &[Event],
        f: &RowFormat,
        line: &mut String,
    ) -> Result<(), RecorderError> {
        if events.is_empty() {
            return Ok(());
        }
        self.events.rows(line, events, |l, m| f.event(l, m))?;
        self.events.flush()
    }

    /// One job per file but `events.csv` (written as they come, [`Self::write_events`]) that
    /// writes its held rows and flushes it.
    pub fn jobs<'a>(&'a mut self, h: &'a HeldSamples, f: &'a RowFormat) -> Vec<CsvJob<'a>> {
        vec![
            CsvJob::new(&mut self.truth, &h.truth, 25, |l, m| f.truth(l, m)),
            CsvJob::new(&mut self.setpoint, &h.setpoint, 18, |l, m| f.setpoint(l, m)),
            CsvJob::new(&mut self.actuator, &h.actuator, 8, |l, m| f.actuator(l, m)),
            CsvJob::new(&mut self.imu, &h.imu, 14, |l, m| f.imu(l, m)),
            CsvJob::new(&mut self.camera, &h.camera, 5, |l, m| f.camera(l, m)),
        ]
    }
}
