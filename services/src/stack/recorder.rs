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
//!
//! In lockstep the plant and the attitude loop poll for each other's answers on the two
//! cores, so every slice the recorder spends formatting text stalls the flight. There the
//! recorder only drains and accounts during the flight, holds the accepted samples in memory
//! ([`HeldSamples`]) and writes the files once the plant has ended the flight (or at the stop),
//! on several threads at once ([`write_held`]): the same CSV bytes. Past `[recorder]
//! lockstep_buffer_mb`, or from the plant's end of the flight on, a writer thread writes what
//! was held and then every later drain ([`SpillThread`]).

use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, mpsc};
use std::thread::JoinHandle;
use std::time::Duration;

use nalgebra::Vector3;
use uav_math::sim::Rates;
use uav_math::world::Scenario;
use uav_msgs::{
    Actuator, ActuatorTopic, CameraTopic, Event, EventTopic, ImuTopic, Message, SetpointTopic,
    Topic, Truth, TruthTopic, event,
};
use uav_report::run_files::RecorderCounts;
use uav_runtime::heartbeat::Heartbeat;
use uav_runtime::ipc::{Ipc, IpcError, Subscriber};

use crate::loops::recorded::RECORDER_HEARTBEAT;
use crate::loops::validate::Rules;
use crate::stack::crossed_events::CrossedEvents;
use crate::stack::csv_files::{CsvFiles, RowFormat};
use crate::stack::held_samples::{Batch, HeldSamples};
use crate::stack::lockstep_writer::{SpillThread, write_held};
use crate::stack::mcap_log::{McapCounts, McapLog, McapLogError, McapThread};
use crate::stack::sequence_gaps::{Origin, SequenceGaps};

/// What the recorder has seen so far (shared with the live status line).
#[derive(Debug, Clone, Default)]
pub struct RecorderStats {
    /// Rows written and samples lost, per topic, as `summary.json` has them (a lockstep
    /// recorder counts a held sample's row before the flight's end writes it).
    pub counts: RecorderCounts,
    pub last_truth: Option<Truth>,
    pub max_tilt_deg: f64,
    pub thrust_min_n: f64,
    pub thrust_max_n: f64,
    /// Every event, in arrival order (also in `events.csv`); filled by
    /// [`Recorder::finish`] only, so that the live copy stays small.
    pub events: Vec<Event>,
    /// The primary of each hot-standby loop (position, attitude) as the vehicle uses it: its
    /// event code ([`Primaries::followed`]).
    pub primaries: [u32; 2],
    /// Each consumer's primary by its last `switchover` event (reset to replica 0 when the
    /// consumer restarts).
    pub consumer_primaries: Primaries,
    /// The plant's end of the flight as its event says it (`flight_ended`, `diverged`,
    /// `crashed`), once seen: how a supervisor without a local plant (`--only`) learns it.
    pub flight_end: Option<u32>,
}

/// The primary of each consumer of a hot-standby loop, by event code: the plant's (of the
/// attitude loop), then each attitude replica's (of the position loop).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Primaries {
    pub plant: Option<u32>,
    pub attitude: Option<u32>,
    pub attitude_b: Option<u32>,
}

impl Primaries {
    /// A `switchover` from `consumer` to `primary`, or a consumer that (re)started (`None`:
    /// it prefers replica 0 again).
    fn set(&mut self, consumer: u32, primary: Option<u32>) {
        match consumer {
            event::SOURCE_PLANT => self.plant = primary,
            event::SOURCE_ATTITUDE => self.attitude = primary,
            event::SOURCE_ATTITUDE_B => self.attitude_b = primary,
            _ => {}
        }
    }

    /// The replica the vehicle follows, of the position and of the attitude loop: the plant's
    /// primary, and the primary of that attitude replica.
    pub fn followed(&self) -> [u32; 2] {
        let attitude = self.plant.unwrap_or(event::SOURCE_ATTITUDE);
        let of_it = if attitude == event::SOURCE_ATTITUDE_B {
            self.attitude_b
        } else {
            self.attitude
        };
        [of_it.unwrap_or(event::SOURCE_POSITION), attitude]
    }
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
    #[error("recorder: {0}")]
    Heartbeat(String),
    #[error("the recorder thread panicked")]
    Panicked,
    #[error("{0}")]
    Mcap(#[from] McapLogError),
}

/// One topic's subscriber and the sequence bookkeeping of its publishers.
struct Source<T: Topic> {
    sub: Subscriber<T>,
    gaps: SequenceGaps,
}

/// What one drain of a source did.
#[derive(Debug, Clone, Copy, Default)]
struct Drained {
    lost: u64,
    /// Samples accepted: rows of its CSV file.
    kept: u64,
    malformed: u64,
}

impl<T: Topic> Source<T> {
    fn open(ipc: &Ipc) -> Result<Self, RecorderError> {
        Ok(Self {
            sub: ipc.recorder::<T>()?,
            gaps: SequenceGaps::default(),
        })
    }

    /// Drains every queued sample: accounts its sequence to its publisher's instance, and
    /// hands it to `keep` if `valid` accepts it (else counts it malformed).
    fn drain(
        &mut self,
        valid: impl Fn(&T::Msg) -> bool,
        mut keep: impl FnMut(&T::Msg),
    ) -> Result<Drained, RecorderError> {
        self.drain_from(valid, |m, _| keep(m))
    }

    /// [`Source::drain`] handing `keep` the publisher of each sample too.
    fn drain_from(
        &mut self,
        valid: impl Fn(&T::Msg) -> bool,
        mut keep: impl FnMut(&T::Msg, u128),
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
            keep(&m, publisher);
            d.kept += 1;
        }
        Ok(d)
    }
}

/// What the recorder writes besides the CSVs, and when.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RecorderOptions {
    /// `flight.mcap` too (`[recorder] mcap`).
    pub mcap: bool,
    /// Hold the samples in memory, up to this many bytes, and write the files after the flight
    /// (lockstep: `[recorder] lockstep_buffer_mb`); 0 writes each drain at once (real time).
    pub hold_bytes: u64,
    /// The run's other half is across a link: bit `s` set for each event source `s` (a
    /// process, [`crate::events::source_of`]) on the far side; the events that crossed are
    /// mapped to our clock ([`CrossedEvents`]). 0: one host.
    pub far_sources: u32,
    /// The pause between two drains (`[recorder] drain_ms`).
    pub drain_every: Duration,
}

/// Where a drain's samples go.
enum Sink {
    /// Written at once, every file flushed, the MCAP log on its writer thread.
    Stream(Box<Streaming>),
    /// Held until the stop, or until they would pass the bound.
    Hold(Box<Holding>),
    /// Past the bound, or after the plant's end of the flight: the writer thread has what was
    /// held and takes every drain after it.
    Spilled(SpillThread),
}

struct Streaming {
    csv: CsvFiles,
    mcap: Option<McapThread>,
}

/// The held samples, and the files they go to. The events, a few a run, are written at once
/// all the same: `events.csv` is watched live (a `param_set` says at which tick).
struct Holding {
    held: HeldSamples,
    /// Bytes the held samples may take.
    bound: u64,
    csv: CsvFiles,
    mcap: Option<McapLog>,
}

/// What the sink's threads did, at the end.
struct Sunk {
    mcap: Option<McapCounts>,
    /// CPU of the threads that wrote the CSVs, besides the recorder thread.
    csv_cpu_us: u64,
}

impl Sink {
    fn open(
        dir: &Path,
        (run_id, rates, t0_ns): (&str, Rates, u64),
        options: RecorderOptions,
    ) -> Result<Sink, RecorderError> {
        let csv = CsvFiles::create(dir)?;
        if options.hold_bytes == 0 {
            let mcap = match options.mcap {
                true => Some(McapThread::start(dir, run_id, rates, t0_ns)?),
                false => None,
            };
            return Ok(Sink::Stream(Box::new(Streaming { csv, mcap })));
        }
        let mcap = match options.mcap {
            true => {
                let mut log = McapLog::create(dir, run_id, rates, t0_ns)?;
                // Its schemas, channels and metadata on disk at once: a killed supervisor
                // leaves a file that a stream reader reads to its end.
                log.flush()?;
                Some(log)
            }
            false => None,
        };
        Ok(Sink::Hold(Box::new(Holding {
            held: HeldSamples::default(),
            bound: options.hold_bytes,
            csv,
            mcap,
        })))
    }

    /// Takes a drain's samples (the batch is left empty).
    fn put(
        self,
        batch: &mut Batch,
        format: &RowFormat,
        line: &mut String,
    ) -> Result<Sink, RecorderError> {
        match self {
            Sink::Stream(mut s) => {
                s.csv.write_batch(batch, format, line)?;
                match &mut s.mcap {
                    Some(log) => log.send(std::mem::take(batch)),
                    None => batch.clear(),
                }
                Ok(Sink::Stream(s))
            }
            Sink::Hold(h) if h.held.bytes_with(batch) as u64 > h.bound => {
                let Holding {
                    held, csv, mcap, ..
                } = *h;
                let writer = SpillThread::start(held, csv, mcap, *format)?;
                writer.send(std::mem::take(batch));
                Ok(Sink::Spilled(writer))
            }
            Sink::Hold(mut h) => {
                h.csv.write_events(&batch.events, format, line)?;
                h.held.append(batch);
                batch.clear();
                Ok(Sink::Hold(h))
            }
            Sink::Spilled(writer) => {
                writer.send(std::mem::take(batch));
                Ok(Sink::Spilled(writer))
            }
        }
    }

    /// Once the plant has ended the flight: what is held goes to the writer thread at once,
    /// so that the files are written while the processes stop (tens of ms) instead of after.
    fn flight_over(self, format: &RowFormat) -> Result<Sink, RecorderError> {
        match self {
            Sink::Hold(h) => {
                let Holding {
                    held, csv, mcap, ..
                } = *h;
                Ok(Sink::Spilled(SpillThread::start(held, csv, mcap, *format)?))
            }
            other => Ok(other),
        }
    }

    /// Bytes of samples held in memory now.
    fn held_bytes(&self) -> u64 {
        match self {
            Sink::Hold(h) => h.held.bytes() as u64,
            _ => 0,
        }
    }

    /// Writes what is held or queued and closes every file.
    fn finish(self, format: &RowFormat) -> Result<Sunk, RecorderError> {
        match self {
            Sink::Stream(s) => Ok(Sunk {
                mcap: s.mcap.map(McapThread::finish).transpose()?,
                csv_cpu_us: 0,
            }),
            Sink::Hold(h) => {
                let Holding {
                    held,
                    mut csv,
                    mut mcap,
                    ..
                } = *h;
                let cpu = write_held(&held, &mut csv, mcap.as_mut(), format)?;
                let mcap = match mcap {
                    Some(log) => Some(McapCounts {
                        messages: log.finish()?,
                        dropped: 0,
                        thread_cpu_us: cpu.mcap_us,
                    }),
                    None => None,
                };
                Ok(Sunk {
                    mcap,
                    csv_cpu_us: cpu.csv_us,
                })
            }
            Sink::Spilled(writer) => {
                let spilled = writer.finish()?;
                Ok(Sunk {
                    mcap: spilled.mcap_messages.map(|messages| McapCounts {
                        messages,
                        dropped: 0,
                        thread_cpu_us: spilled.cpu.mcap_us,
                    }),
                    csv_cpu_us: spilled.cpu.csv_us,
                })
            }
        }
    }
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
            primaries: [event::SOURCE_POSITION, event::SOURCE_ATTITUDE],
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

    /// Drains what is left, writes what a lockstep recorder still holds, closes the files and
    /// returns the final figures.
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
        let truth = Source::<TruthTopic>::open(&ipc)?;
        let setpoint = Source::<SetpointTopic>::open(&ipc)?;
        let actuator = Source::<ActuatorTopic>::open(&ipc)?;
        let events = Source::<EventTopic>::open(&ipc)?;
        let imu = Source::<ImuTopic>::open(&ipc)?;
        let camera = Source::<CameraTopic>::open(&ipc)?;
        let crossed = match options.far_sources {
            0 => None,
            far => Some(CrossedEvents::open(&ipc, run_id, far)?),
        };
        let sink = Sink::open(dir, (run_id, rates, t0_ns), options)?;
        let events = (events, crossed);
        // Beaten as each drain begins: a process leaves only after a drain begun once its
        // ports existed (`loops::recorded`).
        let beat = Heartbeat::open_or_create(run_id, RECORDER_HEARTBEAT)
            .map_err(|e| RecorderError::Heartbeat(e.to_string()))?;
        let sources = (truth, setpoint, actuator, events, (imu, camera));
        Ok::<_, RecorderError>((ipc, beat, sources, sink))
    })();
    let (_ipc, beat, sources, sink) = match opened {
        Ok(t) => {
            let _ = ready.send(Ok(()));
            t
        }
        Err(e) => {
            let _ = ready.send(Err(e.clone()));
            return Err(e);
        }
    };
    let (mut truth, mut setpoint, mut actuator, events, (mut imu, mut camera)) = sources;
    let (mut events, mut crossed) = events;
    let format = RowFormat { rates, eps, t0_ns };
    let mut sink = Some(sink);
    let mut line = String::with_capacity(1024);
    // The accepted samples of one drain, handed to the sink.
    let mut batch = Batch::default();
    let mut all_events = Vec::new();
    // The plant has said the flight is over: nothing more to slow down.
    let mut flight_over = false;
    // The thread's own figures; the shared copy is replaced after each drain.
    let mut s = stats.lock().expect("recorder stats").clone();
    loop {
        // Read the flag before draining, so the last drain follows the stop.
        let stopping = stop.load(Ordering::SeqCst);
        beat.beat();
        // The truth has one producer, the plant, and no consumer to validate it.
        let d =
            truth.drain(
                |_| true,
                |m: &Truth| {
                    s.max_tilt_deg = s.max_tilt_deg.max(uav_math::so3::tilt_deg(
                        &uav_math::so3::from_row_major(&m.r),
                    ));
                    s.last_truth = Some(*m);
                    batch.truth.push(*m);
                },
            )?;
        s.counts.truth_lost += d.lost;
        s.counts.truth_rows += d.kept;
        let d = setpoint.drain(|m| rules.setpoint(m), |m| batch.setpoint.push(*m))?;
        s.counts.setpoint_lost += d.lost;
        s.counts.setpoint_rows += d.kept;
        s.counts.setpoint_malformed += d.malformed;
        let d = actuator.drain(
            |m| rules.actuator(m),
            |m: &Actuator| {
                s.thrust_min_n = s.thrust_min_n.min(m.thrust_n);
                s.thrust_max_n = s.thrust_max_n.max(m.thrust_n);
                batch.actuator.push(*m);
            },
        )?;
        s.counts.actuator_lost += d.lost;
        s.counts.actuator_rows += d.kept;
        s.counts.actuator_malformed += d.malformed;
        // Every process start and the supervisor publish events, each its own stream.
        if let Some(c) = &mut crossed {
            c.watch_publishers();
        }
        let d = events.drain_from(
            |_| true,
            |m: &Event, publisher| {
                let m = &match &mut crossed {
                    Some(c) => c.on_our_clock(*m, publisher),
                    None => *m,
                };
                all_events.push(*m);
                batch.events.push(*m);
                if ends_the_flight(m) {
                    flight_over = true;
                    s.flight_end.get_or_insert(m.kind);
                }
                match m.kind {
                    event::SWITCHOVER => s.consumer_primaries.set(m.source, Some(m.subject)),
                    // A restarted consumer prefers replica 0 again.
                    event::RESTARTED => s.consumer_primaries.set(m.subject, None),
                    _ => {}
                }
                s.primaries = s.consumer_primaries.followed();
            },
        )?;
        s.counts.events_lost += d.lost;
        s.counts.events_rows += d.kept;
        let d = imu.drain(|m| rules.imu(m), |m| batch.imu.push(*m))?;
        s.counts.imu_lost += d.lost;
        s.counts.imu_rows += d.kept;
        s.counts.imu_malformed += d.malformed;
        let d = camera.drain(|m| rules.camera(m), |m| batch.camera.push(*m))?;
        s.counts.camera_lost += d.lost;
        s.counts.camera_rows += d.kept;
        s.counts.camera_malformed += d.malformed;
        let holding = matches!(sink, Some(Sink::Hold(_)));
        let mut next = sink
            .take()
            .expect("a sink")
            .put(&mut batch, &format, &mut line)?;
        s.counts.held_bytes = s.counts.held_bytes.max(next.held_bytes());
        s.counts.held_bound_reached |= holding && matches!(next, Sink::Spilled(_));
        if flight_over {
            next = next.flight_over(&format)?;
        }
        if let Sink::Stream(streaming) = &next
            && let Some(log) = &streaming.mcap
        {
            s.counts.mcap_dropped = log.dropped();
        }
        sink = Some(next);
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
            let sunk = sink.take().expect("a sink").finish(&format)?;
            if let Some(written) = sunk.mcap {
                s.counts.mcap_messages = written.messages;
                s.counts.mcap_dropped = written.dropped;
                s.counts.mcap_thread_cpu_us = written.thread_cpu_us;
            }
            s.counts.thread_cpu_us = thread_cpu_us() + sunk.csv_cpu_us;
            *stats.lock().expect("recorder stats") = s;
            return Ok(all_events);
        }
        // Queues hold 2 s of every topic: a drain at least every second.
        std::thread::sleep(options.drain_every);
    }
}

/// Whether an event is the plant's end of the flight (its last tick, a divergence, a crash).
fn ends_the_flight(e: &Event) -> bool {
    e.source == event::SOURCE_PLANT
        && matches!(
            e.kind,
            event::FLIGHT_ENDED | event::DIVERGED | event::CRASHED
        )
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_replica_followed_is_the_plants_primary_and_that_attitude_replicas_primary() {
        let mut p = Primaries::default();
        assert_eq!(
            p.followed(),
            [event::SOURCE_POSITION, event::SOURCE_ATTITUDE]
        );
        // attitude-b switched to position-b; the plant still follows attitude.
        p.set(event::SOURCE_ATTITUDE_B, Some(event::SOURCE_POSITION_B));
        assert_eq!(
            p.followed(),
            [event::SOURCE_POSITION, event::SOURCE_ATTITUDE]
        );
        p.set(event::SOURCE_PLANT, Some(event::SOURCE_ATTITUDE_B));
        assert_eq!(
            p.followed(),
            [event::SOURCE_POSITION_B, event::SOURCE_ATTITUDE_B]
        );
        // attitude-b restarted: it prefers position again.
        p.set(event::SOURCE_ATTITUDE_B, None);
        assert_eq!(
            p.followed(),
            [event::SOURCE_POSITION, event::SOURCE_ATTITUDE_B]
        );
    }
    use crate::stack::mcap_log;
    use std::collections::BTreeMap;
    use uav_msgs::{AttitudeSetpoint, Camera, Header, Imu, event};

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

    /// Numbers that take every digit count `{:e}` writes (a linear congruential sequence).
    struct Numbers(u64);

    impl Numbers {
        fn next(&mut self) -> f64 {
            self.0 = self
                .0
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((self.0 >> 11) as f64 / (1u64 << 53) as f64 - 0.5) * 20.0
        }
        fn array<const N: usize>(&mut self) -> [f64; N] {
            std::array::from_fn(|_| self.next())
        }
    }

    /// `drains` drains of a 1 ms lockstep step each: 4 physics ticks, an IMU sample and a
    /// command, a truth sample every 5 ms, a setpoint and a camera sample every 20 ms, and an
    /// event now and then whose sample time lies before the last one (several processes
    /// publish them).
    fn drains(n: u64) -> Vec<Batch> {
        let mut x = Numbers(7);
        let t0_ns = 1_000_000_000;
        let header = |seq, tick: u64| Header {
            seq,
            publish_ns: t0_ns + tick * 250_000 + 31_000,
            sample_ns: t0_ns + tick * 250_000,
            tick,
            instance: 0,
        };
        (0..n)
            .map(|k| {
                let tick = 4 * k;
                let mut b = Batch::default();
                b.imu.push(Imu {
                    header: header(k, tick),
                    r: x.array(),
                    omega_rad_s: x.array(),
                });
                b.actuator.push(Actuator {
                    header: header(k, tick),
                    thrust_n: x.next(),
                    torque_nm: x.array(),
                    setpoint_tick: tick / 80 * 80,
                    setpoint_sample_ns: t0_ns + tick / 80 * 80 * 250_000,
                    setpoint_failsafe: 0,
                    setpoint_seq: k / 20,
                    setpoint_instance: 0,
                    setpoint_replica: 0,
                    replica: 0,
                });
                if k % 5 == 0 {
                    b.truth.push(Truth {
                        header: header(k / 5, tick),
                        t_s: rates().tick_time_s(tick),
                        pos_m: x.array(),
                        vel_m_s: x.array(),
                        r: x.array(),
                        omega_rad_s: x.array(),
                        thrust_n: x.next(),
                        torque_nm: x.array(),
                    });
                }
                if k % 20 == 0 {
                    b.setpoint.push(AttitudeSetpoint {
                        header: header(k / 20, tick),
                        rd: x.array(),
                        thrust_n: x.next(),
                        q_m: x.array(),
                        w_m: x.array(),
                        replica: 0,
                    });
                    b.camera.push(Camera {
                        header: header(k / 20, tick),
                        pos_m: x.array(),
                    });
                }
                if k % 97 == 3 {
                    b.events.push(Event {
                        header: header(k / 97, tick.saturating_sub(9)),
                        kind: event::PARAM_SET,
                        source: event::SOURCE_ATTITUDE,
                        subject: event::SOURCE_ATTITUDE,
                        value: x.next(),
                        ..Event::default()
                    });
                }
                b
            })
            .collect()
    }

    /// Records `drains` through a sink with `hold_bytes` into a fresh directory, the plant's
    /// end of the flight coming after drain `over_at` (if any); returns the directory and
    /// whether the sink ended on the writer thread.
    fn record(
        name: &str,
        drains: &[Batch],
        hold_bytes: u64,
        over_at: Option<usize>,
    ) -> (std::path::PathBuf, bool) {
        let dir = uav_runtime::scratch_path(&format!("recorder-{name}"));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let format = RowFormat {
            rates: rates(),
            eps: 0.1,
            t0_ns: 1_000_000_000,
        };
        let options = RecorderOptions {
            mcap: true,
            hold_bytes,
            far_sources: 0,
            drain_every: Duration::from_millis(2),
        };
        let mut sink = Sink::open(&dir, ("trec", rates(), format.t0_ns), options).unwrap();
        let (mut line, mut reached) = (String::new(), false);
        for (k, d) in drains.iter().enumerate() {
            sink = sink.put(&mut d.clone(), &format, &mut line).unwrap();
            if over_at == Some(k) {
                sink = sink.flight_over(&format).unwrap();
            }
            reached |= matches!(sink, Sink::Spilled(_));
        }
        if hold_bytes > 0 && !reached {
            // Nothing but the headers and the events is written before the stop.
            let truth = std::fs::read_to_string(dir.join("truth.csv")).unwrap();
            assert_eq!(truth.lines().count(), 1, "{name}: {truth}");
            let events = std::fs::read_to_string(dir.join("events.csv")).unwrap();
            let held_events: usize = drains.iter().map(|d| d.events.len()).sum();
            assert_eq!(events.lines().count(), 1 + held_events, "{name}");
        }
        sink.finish(&format).unwrap();
        (dir, reached)
    }

    /// Every message of an MCAP file per channel: sequence, log time, publish time, payload.
    type Messages = BTreeMap<String, Vec<(u32, u64, u64, Vec<u8>)>>;

    fn messages(file: &Path) -> Messages {
        let bytes = std::fs::read(file).unwrap();
        let mut by_topic = Messages::new();
        for m in mcap::MessageStream::new(&bytes).unwrap() {
            let m = m.unwrap();
            by_topic.entry(m.channel.topic.clone()).or_default().push((
                m.sequence,
                m.log_time,
                m.publish_time,
                m.data.into_owned(),
            ));
        }
        by_topic
    }

    const CSVS: [&str; 6] = [
        "truth.csv",
        "setpoint.csv",
        "actuator.csv",
        "events.csv",
        "imu.csv",
        "camera.csv",
    ];

    #[test]
    fn held_samples_written_at_the_stop_the_flights_end_or_past_the_bound_are_the_streamed_files() {
        let drains = drains(1500);
        let (streamed, _) = record("streamed", &drains, 0, None);
        let (held, reached) = record("held", &drains, 256 << 20, None);
        assert!(!reached);
        // One 64 KiB chunk per topic is about 400 IMU samples: the bound is reached mid-way.
        let (spilled, reached) = record("spilled", &drains, 6 * 64 * 1024, None);
        assert!(reached, "the bound was not reached");
        // The plant's end of the flight before the last drains (the last commands, the
        // controllers' own events) have come.
        let (ended, reached) = record("ended", &drains, 256 << 20, Some(1490));
        assert!(reached, "the flight's end did not start the writer");
        let written = [&held, &spilled, &ended];
        for csv in CSVS {
            let want = std::fs::read(streamed.join(csv)).unwrap();
            assert!(want.len() > 100, "{csv}");
            for dir in written {
                let got = std::fs::read(dir.join(csv)).unwrap();
                assert!(
                    got == want,
                    "{}: not the streamed bytes",
                    dir.join(csv).display()
                );
            }
        }
        let want = messages(&streamed.join(mcap_log::FILE_NAME));
        assert_eq!(want["/imu"].len(), 1500);
        assert_eq!(want["/pose"].len(), 300);
        assert_eq!(want["/events"].len(), 16);
        for dir in written {
            let got = messages(&dir.join(mcap_log::FILE_NAME));
            assert_eq!(
                got.keys().collect::<Vec<_>>(),
                want.keys().collect::<Vec<_>>()
            );
            for (topic, m) in &want {
                assert!(got[topic] == *m, "{}: {topic} differs", dir.display());
            }
        }
    }
}
