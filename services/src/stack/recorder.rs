//! The flight recorder, a thread of the supervisor: drains the truth, the
//! setpoints and the actuator commands through deep-queued subscribers and
//! writes them as CSV into the run directory, flushed every drain so that
//! what was written survives a kill. Sequence gaps are counted per publisher
//! instance ([`SequenceGaps`]), never hidden. A setpoint or actuator command
//! that its consumer's validator rejects (a second publisher's malformed
//! sample) is counted as malformed and not written: the CSVs hold what the
//! controllers sent. The IMU and camera samples go to `imu.csv` and `camera.csv` the same way
//! (`uav-stack replay` recomputes every command from the samples the loops used). With
//! `[recorder] mcap` (the default) it also writes `flight.mcap` ([`McapLog`]): the same
//! samples.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, mpsc};
use std::thread::JoinHandle;
use std::time::Duration;

use nalgebra::Vector3;
use uav_math::sim::Rates;
use uav_math::world::Scenario;
use uav_msgs::{
    Actuator, ActuatorTopic, AttitudeSetpoint, Camera, CameraTopic, Event, EventTopic, Imu,
    ImuTopic, Message, SetpointTopic, Topic, Truth, TruthTopic,
};
use uav_report::run_files::RecorderCounts;
use uav_runtime::ipc::{Ipc, IpcError, Subscriber};

use crate::loops::validate::Rules;
use crate::stack::flight_log::{self, TRUTH_COLUMNS};
use crate::stack::mcap_log::{McapLogError, McapThread, Sample};
use crate::stack::sequence_gaps::{Origin, SequenceGaps};

/// What the recorder has seen so far (shared with the live status line).
#[derive(Debug, Clone, Default)]
pub struct RecorderStats {
    /// Rows written and samples lost, per topic, as `summary.json` has them.
    pub counts: RecorderCounts,
    pub last_truth: Option<Truth>,
    pub max_tilt_deg: f64,
    pub thrust_min_n: f64,
    pub thrust_max_n: f64,
    /// Every event, in arrival order (also in `events.csv`); filled by
    /// [`Recorder::finish`] only, so that the live copy stays small.
    pub events: Vec<Event>,
}

/// Why the recorder could not start or lost its files.
#[derive(Debug, Clone, thiserror::Error)]
pub enum RecorderError {
    #[error("recorder: {0}")]
    Ipc(#[from] IpcError),
    /// A flight-log file could not be created or written (`what` is "create" or "write").
    #[error("cannot {what} {path}: {detail}")]
    File {
        what: &'static str,
        path: String,
        detail: String,
    },
    #[error("cannot start the recorder thread: {0}")]
    Thread(String),
    #[error("the recorder did not start within 10 s")]
    NotStarted,
    #[error("the recorder thread panicked")]
    Panicked,
    #[error("{0}")]
    Mcap(#[from] McapLogError),
}

fn file_error(what: &'static str, path: &Path) -> impl FnOnce(std::io::Error) -> RecorderError {
    let path = path.display().to_string();
    move |e| RecorderError::File {
        what,
        path,
        detail: e.to_string(),
    }
}

/// One CSV file and the sequence bookkeeping of its topic.
struct Table<T: Topic> {
    sub: Subscriber<T>,
    out: BufWriter<File>,
    path: PathBuf,
    gaps: SequenceGaps,
}

/// What one drain of a table did.
#[derive(Debug, Clone, Copy, Default)]
struct Drained {
    lost: u64,
    written: u64,
    malformed: u64,
}

impl<T: Topic> Table<T> {
    fn open(ipc: &Ipc, dir: &Path, file: &str, columns: &str) -> Result<Self, RecorderError> {
        let sub = ipc.recorder::<T>()?;
        let path = dir.join(file);
        let f = File::create(&path).map_err(file_error("create", &path))?;
        let mut out = BufWriter::new(f);
        writeln!(out, "{columns}").map_err(file_error("write", &path))?;
        Ok(Self {
            sub,
            out,
            path,
            gaps: SequenceGaps::default(),
        })
    }

    /// Drains every queued sample: accounts its sequence to its publisher's instance, and
    /// writes it through `row` if `valid` accepts it (else counts it malformed).
    fn drain(
        &mut self,
        line: &mut String,
        valid: impl Fn(&T::Msg) -> bool,
        mut row: impl FnMut(&T::Msg, &mut String),
    ) -> Result<Drained, RecorderError> {
        let mut d = Drained::default();
        while let Some((m, publisher)) = self.sub.next_with_origin()? {
            let h = m.header();
            let origin = Origin {
                publisher,
                instance: h.instance,
            };
            let ok = valid(&m);
            d.lost += self.gaps.record(origin, h.seq, ok);
            if !ok {
                d.malformed += 1;
                continue;
            }
            row(&m, line);
            writeln!(self.out, "{line}").map_err(file_error("write", &self.path))?;
            d.written += 1;
        }
        self.out.flush().map_err(file_error("write", &self.path))?;
        Ok(d)
    }
}

/// What the recorder writes besides the CSVs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RecorderOptions {
    /// `flight.mcap` too (`[recorder] mcap`).
    pub mcap: bool,
}

/// A running recorder.
pub struct Recorder {
    stop: Arc<AtomicBool>,
    stats: Arc<Mutex<RecorderStats>>,
    thread: JoinHandle<Result<Vec<Event>, RecorderError>>,
}

impl Recorder {
    /// Starts the recorder thread and returns once its subscribers exist (so
    /// that no sample published afterwards is missed). `rules` are the consumers' (by mode),
    /// with which it tells a malformed setpoint or command.
    pub fn start(
        run_id: &str,
        dir: &Path,
        (rates, rules): (Rates, Rules),
        (eps, t0_ns): (f64, u64),
        options: RecorderOptions,
    ) -> Result<Recorder, RecorderError> {
        let stop = Arc::new(AtomicBool::new(false));
        let stats = Arc::new(Mutex::new(RecorderStats {
            thrust_min_n: f64::INFINITY,
            thrust_max_n: f64::NEG_INFINITY,
            ..RecorderStats::default()
        }));
        let (ready_tx, ready_rx) = mpsc::channel::<Result<(), RecorderError>>();
        let (run_id, dir) = (run_id.to_string(), dir.to_path_buf());
        let (stop2, stats2) = (stop.clone(), stats.clone());
        let thread = std::thread::Builder::new()
            .name("recorder".into())
            .spawn(move || {
                record(
                    &run_id,
                    &dir,
                    (rates, rules, eps, t0_ns),
                    options,
                    &stop2,
                    &stats2,
                    ready_tx,
                )
            })
            .map_err(|e| RecorderError::Thread(e.to_string()))?;
        match ready_rx.recv_timeout(Duration::from_secs(10)) {
            Ok(Ok(())) => Ok(Recorder {
                stop,
                stats,
                thread,
            }),
            Ok(Err(e)) => Err(e),
            Err(_) => Err(RecorderError::NotStarted),
        }
    }

    pub fn stats(&self) -> RecorderStats {
        self.stats.lock().expect("recorder stats").clone()
    }

    /// Drains what is left, closes the files and returns the final figures.
    pub fn finish(self) -> Result<RecorderStats, RecorderError> {
        self.stop.store(true, Ordering::SeqCst);
        let events = self.thread.join().map_err(|_| RecorderError::Panicked)??;
        let mut stats = self.stats.lock().expect("recorder stats").clone();
        stats.events = events;
        Ok(stats)
    }
}

fn record(
    run_id: &str,
    dir: &Path,
    (rates, rules, eps, t0_ns): (Rates, Rules, f64, u64),
    options: RecorderOptions,
    stop: &AtomicBool,
    stats: &Mutex<RecorderStats>,
    ready: mpsc::Sender<Result<(), RecorderError>>,
) -> Result<Vec<Event>, RecorderError> {
    let opened = (|| {
        let ipc = Ipc::new(run_id, "recorder")?;
        let truth = Table::<TruthTopic>::open(&ipc, dir, "truth.csv", TRUTH_COLUMNS)?;
        let setpoint =
            Table::<SetpointTopic>::open(&ipc, dir, "setpoint.csv", flight_log::SETPOINT_COLUMNS)?;
        let actuator =
            Table::<ActuatorTopic>::open(&ipc, dir, "actuator.csv", flight_log::ACTUATOR_COLUMNS)?;
        let events = Table::<EventTopic>::open(&ipc, dir, "events.csv", flight_log::EVENT_COLUMNS)?;
        let imu = Table::<ImuTopic>::open(&ipc, dir, "imu.csv", flight_log::IMU_COLUMNS)?;
        let camera =
            Table::<CameraTopic>::open(&ipc, dir, "camera.csv", flight_log::CAMERA_COLUMNS)?;
        let mcap = if options.mcap {
            Some(McapThread::start(dir, run_id, rates, t0_ns)?)
        } else {
            None
        };
        Ok::<_, RecorderError>((ipc, truth, setpoint, actuator, events, (imu, camera), mcap))
    })();
    let (_ipc, mut truth, mut setpoint, mut actuator, mut events, (mut imu, mut camera), mut mcap) =
        match opened {
            Ok(t) => {
                let _ = ready.send(Ok(()));
                t
            }
            Err(e) => {
                let _ = ready.send(Err(e.clone()));
                return Err(e);
            }
        };
    let mut line = String::with_capacity(1024);
    // The samples of one drain for the MCAP log, handed to its writer thread.
    let mut batch: Vec<Sample> = Vec::new();
    let mut all_events = Vec::new();
    // The thread's own figures; the shared copy is replaced after each drain.
    let mut s = stats.lock().expect("recorder stats").clone();
    loop {
        // Read the flag before draining, so the last drain follows the stop.
        let stopping = stop.load(Ordering::SeqCst);
        // The truth has one producer, the plant, and no consumer to validate it.
        let d =
            truth.drain(
                &mut line,
                |_| true,
                |m: &Truth, line| {
                    flight_log::format_truth(line, m, &rates, eps);
                    s.max_tilt_deg = s.max_tilt_deg.max(uav_math::so3::tilt_deg(
                        &uav_math::so3::from_row_major(&m.r),
                    ));
                    s.last_truth = Some(*m);
                    if mcap.is_some() {
                        batch.push(Sample::Truth(*m));
                    }
                },
            )?;
        s.counts.truth_lost += d.lost;
        s.counts.truth_rows += d.written;
        let d = setpoint.drain(
            &mut line,
            |m| rules.setpoint(m),
            |m: &AttitudeSetpoint, line| {
                flight_log::format_setpoint(line, m, &rates);
                if mcap.is_some() {
                    batch.push(Sample::Setpoint(*m));
                }
            },
        )?;
        s.counts.setpoint_lost += d.lost;
        s.counts.setpoint_rows += d.written;
        s.counts.setpoint_malformed += d.malformed;
        let d = actuator.drain(
            &mut line,
            |m| rules.actuator(m),
            |m: &Actuator, line| {
                flight_log::format_actuator(line, m, &rates);
                s.thrust_min_n = s.thrust_min_n.min(m.thrust_n);
                s.thrust_max_n = s.thrust_max_n.max(m.thrust_n);
                if mcap.is_some() {
                    batch.push(Sample::Actuator(*m));
                }
            },
        )?;
        s.counts.actuator_lost += d.lost;
        s.counts.actuator_rows += d.written;
        s.counts.actuator_malformed += d.malformed;
        // Every process start and the supervisor publish events, each its own stream.
        let d = events.drain(
            &mut line,
            |_| true,
            |m: &Event, line| {
                flight_log::format_event(line, m, t0_ns);
                all_events.push(*m);
                if mcap.is_some() {
                    batch.push(Sample::Event(*m));
                }
            },
        )?;
        s.counts.events_lost += d.lost;
        s.counts.events_rows += d.written;
        let d = imu.drain(
            &mut line,
            |m| rules.imu(m),
            |m: &Imu, line| {
                flight_log::format_imu(line, m, &rates);
                if mcap.is_some() {
                    batch.push(Sample::Imu(*m));
                }
            },
        )?;
        s.counts.imu_lost += d.lost;
        s.counts.imu_rows += d.written;
        s.counts.imu_malformed += d.malformed;
        let d = camera.drain(
            &mut line,
            |m| rules.camera(m),
            |m: &Camera, line| {
                flight_log::format_camera(line, m, &rates);
                if mcap.is_some() {
                    batch.push(Sample::Camera(*m));
                }
            },
        )?;
        s.counts.camera_lost += d.lost;
        s.counts.camera_rows += d.written;
        s.counts.camera_malformed += d.malformed;
        if let Some(log) = &mut mcap {
            log.send(std::mem::take(&mut batch));
            s.counts.mcap_dropped = log.dropped();
        }
        s.counts.thread_cpu_us = thread_cpu_us();
        s.counts.instances = [
            ("truth", truth.gaps.counts()),
            ("setpoint", setpoint.gaps.counts()),
            ("actuator", actuator.gaps.counts()),
            ("imu", imu.gaps.counts()),
            ("camera", camera.gaps.counts()),
            ("events", events.gaps.counts()),
        ]
        .into_iter()
        .map(|(topic, c)| (topic.to_string(), c))
        .collect();
        *stats.lock().expect("recorder stats") = s.clone();
        if stopping {
            if let Some(log) = mcap {
                let written = log.finish()?;
                s.counts.mcap_messages = written.messages;
                s.counts.mcap_dropped = written.dropped;
                s.counts.mcap_thread_cpu_us = written.thread_cpu_us;
                s.counts.thread_cpu_us = thread_cpu_us();
                *stats.lock().expect("recorder stats") = s;
            }
            return Ok(all_events);
        }
        // Queues hold 2 s of every topic: a 2 ms drain period is ample.
        std::thread::sleep(Duration::from_millis(2));
    }
}

/// CPU time of the calling thread (user and system), in µs.
pub(crate) fn thread_cpu_us() -> u64 {
    let mut t = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes the timespec it is given.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut t) };
    if rc != 0 {
        return 0;
    }
    t.tv_sec as u64 * 1_000_000 + t.tv_nsec as u64 / 1000
}

/// Position error of a truth sample: its distance from the set point at its time (the
/// origin without a mission).
pub fn position_error_m(t: &Truth, scenario: &Scenario) -> f64 {
    let set_point = scenario
        .reference(t.t_s)
        .map_or(Vector3::zeros(), |r| r.pos_m);
    (Vector3::from(t.pos_m) - set_point).norm()
}
