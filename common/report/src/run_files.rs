//! The files of a run directory as Rust types: `summary.json`, each process's
//! `<process>.stats.json` and `<process>.latency.json`, and the CSV flight
//! logs (`truth.csv`, `setpoint.csv`, `actuator.csv`, `events.csv`).
//!
//! The supervisor and the processes write these types and every reader
//! (certify, the benches, the plots, the tests) reads them back through
//! [`read_summary`], [`read_json`] and [`Csv`]: a missing or renamed field is
//! a compile error, or a read error naming the file and the field
//! (`…/summary.json: missing field `final_position_error_m``), never a
//! silent default.
//!
//! The JSON files keep the keys and nesting the README documents; JSON
//! objects are written with their keys sorted (serde_json's map), as they
//! always were. JSON has no NaN or infinity: serde_json writes a non-finite
//! number as `null`, and the `f64` fields here read such a `null` back as
//! NaN (a `null` is the writer's word for "not a number"; a missing field is
//! still an error).

use std::collections::BTreeMap;
use std::fmt;
use std::path::{Path, PathBuf};

use serde::de::DeserializeOwned;
use serde::{Deserialize, Deserializer, Serialize};
use uav_config::Trigger;

use crate::latency::{Percentiles, SamplesAbove};

// ---------------------------------------------------------------------------------------------
// Errors

/// A run file that could not be read: the file, and what is wrong with it
/// (unreadable, not JSON, a missing field or column, a bad number).
#[derive(Debug)]
pub struct RunFileError {
    pub path: PathBuf,
    pub what: String,
}

impl fmt::Display for RunFileError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}: {}", self.path.display(), self.what)
    }
}

impl std::error::Error for RunFileError {}

impl From<RunFileError> for std::io::Error {
    fn from(e: RunFileError) -> Self {
        std::io::Error::new(std::io::ErrorKind::InvalidData, e.to_string())
    }
}

fn file_error(path: &Path, what: impl fmt::Display) -> RunFileError {
    RunFileError {
        path: path.to_path_buf(),
        what: what.to_string(),
    }
}

/// Reads a JSON run file as `T`.
pub fn read_json<T: DeserializeOwned>(path: &Path) -> Result<T, RunFileError> {
    let text = std::fs::read_to_string(path).map_err(|e| file_error(path, e))?;
    serde_json::from_str(&text).map_err(|e| file_error(path, e))
}

/// Writes `value` as pretty JSON (keys sorted, as `json!` did) plus a newline, through a
/// temporary file (see [`write_atomically`]).
pub fn write_json<T: Serialize>(path: &Path, value: &T) -> std::io::Result<()> {
    let v = serde_json::to_value(value).map_err(std::io::Error::other)?;
    write_atomically(path, format!("{v:#}\n").as_bytes())
}

/// Writes `bytes` to `<path>.tmp`, then renames it to `path`: a reader, or a kill of the
/// writer, sees the old file or the new one, never half of one.
pub fn write_atomically(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".tmp");
    let tmp = PathBuf::from(tmp);
    std::fs::write(&tmp, bytes)?;
    std::fs::rename(&tmp, path)
}

/// `f64` that reads `null` (how serde_json writes NaN and infinity) as NaN.
fn nan_if_null<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}

/// An `Option` whose key must be there (`null` is `None`; a missing key is an error).
fn required<'de, D: Deserializer<'de>, T: Deserialize<'de>>(d: D) -> Result<Option<T>, D::Error> {
    Option::<T>::deserialize(d)
}

/// Like [`required`], for an `Option<f64>` whose non-finite values were written as `null`.
fn opt_f64<'de, D: Deserializer<'de>>(d: D) -> Result<Option<f64>, D::Error> {
    Option::<f64>::deserialize(d)
}

// ---------------------------------------------------------------------------------------------
// summary.json

/// File name of the run's summary.
pub const SUMMARY_JSON: &str = "summary.json";

/// `<dir>/summary.json`.
pub fn summary_path(dir: &Path) -> PathBuf {
    dir.join(SUMMARY_JSON)
}

/// Reads `<dir>/summary.json`.
pub fn read_summary(dir: &Path) -> Result<Summary, RunFileError> {
    read_json(&summary_path(dir))
}

/// How the stack advanced (`uav-stack run --mode`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RunMode {
    Realtime,
    Lockstep,
}

/// `summary.json`: what a `uav-stack run` flew and measured.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Summary {
    pub run_id: String,
    pub mode: RunMode,
    /// Simulated time of the last truth sample.
    #[serde(deserialize_with = "nan_if_null")]
    pub duration_s: f64,
    /// Wall time of the flight alone (from the processes' start to the plant's end).
    #[serde(deserialize_with = "nan_if_null")]
    pub wall_s: f64,
    #[serde(deserialize_with = "nan_if_null")]
    pub speed_x_real_time: f64,
    /// Where the command's wall time went, up to this file (see [`Phases`]).
    #[serde(default)]
    pub phases_s: Phases,
    #[serde(deserialize_with = "nan_if_null")]
    pub final_position_error_m: f64,
    #[serde(deserialize_with = "nan_if_null")]
    pub max_tilt_deg: f64,
    #[serde(deserialize_with = "nan_if_null")]
    pub thrust_min_n: f64,
    #[serde(deserialize_with = "nan_if_null")]
    pub thrust_max_n: f64,
    /// One entry per process, in the order the supervisor started them.
    pub processes: Vec<ProcessSummary>,
    /// Restarts of all processes.
    pub restarts: u64,
    /// Real-time steps refused or limited, each once for the whole stack.
    pub realtime_refused: Vec<String>,
    /// The kills that were scheduled (`--kill`, `--chaos`).
    pub kills: Vec<Kill>,
    /// The freezes that were scheduled (`--freeze`, `--chaos-freezes`).
    pub freezes: Vec<Freeze>,
    /// What each kill did.
    pub faults: Vec<FaultReport>,
    /// A run with a hot-standby loop (`[redundancy]`): its switch-overs and replicas.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub redundancy: Option<RedundancySummary>,
    pub recorder: RecorderCounts,
    pub config: SummaryConfig,
    /// `null`, or where the flight left the sane envelope.
    #[serde(deserialize_with = "required")]
    pub diverged: Option<Diverged>,
    /// `null`, or where and how fast the vehicle hit the ground.
    #[serde(deserialize_with = "required")]
    pub crashed: Option<Crashed>,
    /// Every failsafe stage entered, in order: the attitude loop's `failsafe_entered` (the
    /// level hold), `descent`, `motors_off`, `failsafe_left`, and the plant's
    /// `fallback_applied`, `actuators_cut`.
    pub failsafe_stages: Vec<FailsafeStage>,
    /// The largest distance between the flight and its nominal (the same configuration flown
    /// by `uav-stack sim`, compared at the same physics tick) over the part no fault touched:
    /// the whole flight without faults, else up to the first kill. What timing alone costs;
    /// 0 in lockstep. `null` if no row could be compared.
    #[serde(deserialize_with = "opt_f64")]
    pub baseline_deviation_m: Option<f64>,
    /// The largest tilt deviation (angle between the thrust axes `R e3` of the flight and its
    /// nominal) over the same rows: what timing alone costs in attitude. `null` as above.
    #[serde(default, deserialize_with = "opt_f64")]
    pub baseline_tilt_deviation_deg: Option<f64>,
    /// Every process's latency figures, see [`LatencyBlock`].
    pub latency: LatencyBlock,
    /// The plots' file names, in the run directory.
    pub plots: Vec<String>,
    /// What the flight achieved, in the figures a person reads first (see [`Verdict`]).
    pub verdict: Verdict,
}

/// `summary.json` `phases_s`: the wall time of each part of `uav-stack run`, in order, s.
/// What a lockstep user waits for besides the flight.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Phases {
    /// The preflight check of the stability window, with the nominal flight flown beside it.
    pub preflight: f64,
    /// The recorder's and the supervisor's ports, and the processes spawned.
    pub start: f64,
    /// The flight: `wall_s`.
    pub flight: f64,
    /// The processes stopped (their last statistics and latency files) and the recorder's
    /// last rows written.
    pub stop: f64,
    /// The report up to `summary.json`: the deviation from the nominal, the latency merge,
    /// the plots.
    pub report: f64,
}

/// `summary.json` `verdict`: did the flight converge, were the deadlines met, what did the
/// faults do, and was the configuration inside the stability window. A verdict, not an exit
/// status: a short flight that has not yet arrived is not converged, and not a failure.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Verdict {
    /// The final position error (from the set point) is within `converged_within_m`, and the
    /// flight neither diverged nor crashed.
    pub converged: bool,
    /// `[verdict] converged_within_m`.
    #[serde(deserialize_with = "nan_if_null")]
    pub converged_within_m: f64,
    #[serde(deserialize_with = "nan_if_null")]
    pub final_position_error_m: f64,
    /// Per loop: its misses over its releases.
    pub deadlines: Vec<DeadlineVerdict>,
    /// `[verdict] deadline_miss_budget_percent`; `null`: no budget (100, the default).
    #[serde(deserialize_with = "opt_f64")]
    pub deadline_miss_budget_percent: Option<f64>,
    /// Every loop within the budget; `null` without a budget. Over it, the run exits 1.
    #[serde(deserialize_with = "required")]
    pub deadlines_within_budget: Option<bool>,
    pub faults: FaultsVerdict,
    pub stability: StabilityVerdict,
}

/// One loop's deadlines: `misses` (responses over `deadline_us` plus skipped releases) of
/// `releases` (cycles that ran plus releases skipped; for an event-triggered loop, the
/// producer's samples that woke it), summed over the process's instances.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DeadlineVerdict {
    pub process: String,
    pub misses: u64,
    pub releases: u64,
    #[serde(deserialize_with = "nan_if_null")]
    pub miss_percent: f64,
    #[serde(deserialize_with = "nan_if_null")]
    pub deadline_us: f64,
    pub longest_miss_run: u64,
}

/// The faults of the run (`faults`): how many, and how many of them were detected by a
/// consumer, restarted, and recovered (the consumer saw fresh data again and the flight
/// rejoined its nominal).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct FaultsVerdict {
    pub count: u64,
    pub detected: u64,
    pub restarted: u64,
    pub recovered: u64,
}

/// The check made before the flight: `eps` against the stability window of the sampled loop
/// at the configured rates, with the default delays (each loop's phase plus one physics step);
/// `uav-stack certify` is the full check.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct StabilityVerdict {
    #[serde(deserialize_with = "nan_if_null")]
    pub eps: f64,
    pub inside_window: bool,
    /// The window's ends; `null` if no `eps` is stable.
    #[serde(deserialize_with = "opt_f64")]
    pub window_lo: Option<f64>,
    #[serde(deserialize_with = "opt_f64")]
    pub window_hi: Option<f64>,
    #[serde(deserialize_with = "nan_if_null")]
    pub attitude_delay_ms: f64,
    #[serde(deserialize_with = "nan_if_null")]
    pub position_delay_ms: f64,
    /// Each controller loop's measured delays against the delay it tolerates at `eps`.
    #[serde(default)]
    pub delay_margins: Vec<DelayMarginVerdict>,
}

/// One controller loop's delays against its stability margin: the largest delay the sampled
/// loop tolerates at the configured `eps` (the default delay plus the delay margin, the other
/// loop at its default delay), and how many of the run's measured delays exceeded it.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct DelayMarginVerdict {
    /// `attitude` or `position`.
    pub loop_name: String,
    /// The histogram measured: `plant.end_to_end_imu` or `position.input_age_camera`.
    pub metric: String,
    #[serde(deserialize_with = "nan_if_null")]
    pub delay_used_ms: f64,
    /// `null`: beyond the margin search's cap (the loop tolerates more than it checks).
    #[serde(deserialize_with = "opt_f64")]
    pub margin_ms: Option<f64>,
    /// The largest extra delay the margin search checks.
    #[serde(deserialize_with = "nan_if_null")]
    pub margin_cap_ms: f64,
    #[serde(deserialize_with = "opt_f64")]
    pub tolerated_ms: Option<f64>,
    pub samples: u64,
    /// Delays longer than `tolerated_ms`.
    pub over: u64,
    #[serde(deserialize_with = "nan_if_null")]
    pub max_ms: f64,
    /// The run's largest delay was within `tolerated_ms`.
    pub tail_inside: bool,
}

impl Summary {
    /// The entry of process `name` (`plant`, `position`, `attitude`).
    pub fn process(&self, name: &str) -> Option<&ProcessSummary> {
        self.processes.iter().find(|p| p.name == name)
    }
}

/// A process's entry in `summary.json`'s `processes`: the sum over its instances (one per
/// start), each of which is in `instances`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ProcessSummary {
    pub name: String,
    /// The last instance's.
    pub pid: u32,
    pub cycles: u64,
    /// Measured cycle rate.
    #[serde(deserialize_with = "nan_if_null")]
    pub rate_hz: f64,
    pub configured_rate_hz: u32,
    pub skipped_releases: u64,
    /// `null` for a loop with no release grid (event trigger, lockstep).
    #[serde(deserialize_with = "required")]
    pub releases: Option<Releases>,
    pub published: u64,
    /// Samples rejected, per input.
    pub rejected: BTreeMap<String, u64>,
    /// Restarts of this process.
    pub restarts: u64,
    /// The real-time set-up lines of the process (`applied`, `limited`, `refused`).
    pub rt: Vec<String>,
    /// CPU time over its instances, as far as their figures go (s).
    #[serde(default)]
    pub cpu_s: f64,
    /// Every instance, in start order.
    pub instances: Vec<InstanceSummary>,
}

/// One instance (one start) of a process in `summary.json`: what its own files say, up to
/// when, and, for one that did not end normally, how much of its life they miss.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct InstanceSummary {
    pub instance: u32,
    /// 0 if it left no figures (killed before its loop began).
    pub pid: u32,
    pub cycles: u64,
    pub published: u64,
    pub skipped_releases: u64,
    pub rejected: BTreeMap<String, u64>,
    /// As for the process; `null` without a release grid or without figures.
    #[serde(deserialize_with = "required")]
    pub releases: Option<Releases>,
    /// Samples per metric in its interval logs; the process's merged histograms add these up.
    pub samples: BTreeMap<String, u64>,
    /// It ended normally and wrote its last figures.
    pub complete: bool,
    /// Wall-clock seconds since the stack's time origin up to which its figures count; `null`
    /// if it left none.
    #[serde(deserialize_with = "opt_f64")]
    pub recorded_until_s: Option<f64>,
    /// When the supervisor saw it exit (s since the time origin); `null` for an instance
    /// stopped at the end of the run.
    #[serde(deserialize_with = "opt_f64")]
    pub exit_seen_s: Option<f64>,
    /// For an instance that died: `exit_seen_s - recorded_until_s` in ms, the part of its life
    /// whose figures are lost (its files are kept every second, so about a second at most).
    #[serde(deserialize_with = "opt_f64")]
    pub unrecorded_ms: Option<f64>,
    /// CPU time it used, as far as its figures go (s).
    #[serde(default)]
    pub cpu_s: Option<f64>,
    /// A consumer of a hot-standby loop: how this instance arbitrated its answers.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub arbitration: Option<Arbitration>,
}

/// The `redundancy` block of `summary.json` (a run with a hot-standby loop, README "Hot
/// standby"): every switch-over at every consumer, the replicas' agreement and each
/// replica's CPU time.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct RedundancySummary {
    /// `single` or `hot-standby`, per loop.
    pub position: String,
    pub attitude: String,
    pub switchovers: Vec<SwitchoverReport>,
    /// Second answers compared with the first at every consumer, and how many differed.
    pub compared: u64,
    pub disagreements: u64,
    /// CPU time of each process of the run, over its instances (s).
    pub cpu_s: BTreeMap<String, f64>,
}

/// One switch-over, where it happened.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct SwitchoverReport {
    /// The loop switched (`attitude`, `position`) and the consumer that switched.
    #[serde(rename = "loop")]
    pub loop_name: String,
    pub consumer: String,
    pub consumer_instance: u32,
    /// When the first answer of the new primary was used, and when the switch was declared
    /// (wall-clock s since the time origin).
    pub at_s: f64,
    pub declared_s: f64,
    #[serde(flatten)]
    pub record: SwitchoverRecord,
}

/// The release accounting of a timer-released loop: `ran + skipped = due`. For one instance
/// `due = last_index - first_index + 1`; for a process, the sum over its instances (the
/// releases of the downtime between two instances are not due), from the first instance's
/// first index to the last one's last.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Releases {
    pub first_index: u64,
    pub last_index: u64,
    pub due: u64,
    pub ran: u64,
    pub skipped: u64,
}

/// The recorder's row and loss counts: per topic in total, and per publisher instance.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct RecorderCounts {
    /// Rows written to `truth.csv`, `setpoint.csv`, `actuator.csv` (`imu.csv` and `camera.csv`
    /// below).
    pub truth_rows: u64,
    pub setpoint_rows: u64,
    pub actuator_rows: u64,
    /// Samples lost, per topic: the sum of its `instances`' `lost`.
    pub truth_lost: u64,
    pub setpoint_lost: u64,
    pub actuator_lost: u64,
    /// Setpoints and actuator commands received but not written to the CSV because the
    /// validator their consumer applies rejects them (a second publisher's malformed samples,
    /// such as the test injector's): counted here, never logged as the controller's.
    pub setpoint_malformed: u64,
    pub actuator_malformed: u64,
    /// Per topic (`truth`, `setpoint`, `actuator`, `imu`, `camera`, `events`), one entry per publisher the recorder saw
    /// on it, in the order of its first sample: each start of the producer (a restarted
    /// process is a new publisher with the next instance), and any foreign publisher.
    pub instances: BTreeMap<String, Vec<InstanceCounts>>,
    /// Messages written to `flight.mcap`, per channel (`/imu`, `/camera`, `/setpoint`,
    /// `/actuator`, `/truth`, `/events`, `/tf`, `/pose`); empty with `[recorder] mcap = false`.
    #[serde(default)]
    pub mcap_messages: BTreeMap<String, u64>,
    /// Rows written to `imu.csv` and `camera.csv`.
    #[serde(default)]
    pub imu_rows: u64,
    #[serde(default)]
    pub camera_rows: u64,
    /// IMU and camera samples missing from their sequences (as the other topics' `lost`).
    #[serde(default)]
    pub imu_lost: u64,
    #[serde(default)]
    pub camera_lost: u64,
    /// IMU and camera samples received but not written (rejected by their consumer's
    /// validator: a second publisher's malformed samples).
    #[serde(default)]
    pub imu_malformed: u64,
    #[serde(default)]
    pub camera_malformed: u64,
    /// Rows written to `events.csv`, and events missing from their publishers' sequences
    /// (each process start and the supervisor number theirs from 0): a lost event is a
    /// failsafe stage or a parameter change `replay` cannot know of.
    #[serde(default)]
    pub events_rows: u64,
    #[serde(default)]
    pub events_lost: u64,
    /// Samples left out of `flight.mcap` because its writer thread fell far behind the
    /// recorder (0 unless the host starved it for seconds).
    #[serde(default)]
    pub mcap_dropped: u64,
    /// CPU time (user and system) over the run, in µs, of the recorder thread and of the
    /// threads that wrote the CSVs for it (in lockstep, the writers after the flight or past
    /// the memory bound), summed: what the CSV log costs the supervisor (compare runs with
    /// `[recorder] mcap` on and off).
    #[serde(default)]
    pub thread_cpu_us: u64,
    /// CPU time of the thread that wrote the MCAP log over the run, in µs (0 without it): its
    /// writer thread, or in lockstep the one that wrote it after the flight. With
    /// `thread_cpu_us`, what the flight log costs.
    #[serde(default)]
    pub mcap_thread_cpu_us: u64,
    /// Lockstep: the most memory the samples held by the recorder took, in bytes (whole 64 KiB
    /// chunks); 0 when it streamed from the start (real time, `lockstep_buffer_mb = 0`).
    #[serde(default)]
    pub held_bytes: u64,
    /// Lockstep: the held samples reached `[recorder] lockstep_buffer_mb` mid-flight, so they
    /// were written then and the rest of the flight streamed.
    #[serde(default)]
    pub held_bound_reached: bool,
}

/// What the recorder received from one publisher of a topic (one instance of its producer,
/// or a foreign publisher). Sequence numbers start at 0 for each; `lost` counts the missing
/// ones: `first_seq` (samples before the first one received) plus every gap after it. A
/// sample the publisher sent after `last_seq` and the recorder never received (the tail of a
/// killed instance) is not seen by sequence numbers.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct InstanceCounts {
    /// Which publisher of the topic, in the order the recorder first received from them (0, 1,
    /// ...).
    pub publisher: u64,
    /// `Header::instance` of its samples: the producer's start (0 first, one more per
    /// restart); a foreign publisher says 0 or whatever it stamps.
    pub instance: u64,
    /// Rows written to the topic's CSV.
    pub rows: u64,
    /// Samples received but not written (rejected by the consumer's validator).
    pub malformed: u64,
    /// Samples missing from its sequence.
    pub lost: u64,
    pub first_seq: u64,
    pub last_seq: u64,
}

/// The configuration figures `summary.json` repeats.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SummaryConfig {
    #[serde(deserialize_with = "nan_if_null")]
    pub eps: f64,
    pub position_trigger: Trigger,
    pub attitude_trigger: Trigger,
}

/// Where a flight diverged: the plant's one line, and, when the plant's
/// `diverged` event arrived, what left the envelope when.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Diverged {
    pub message: String,
    /// `None` when the event was lost and the line came from the plant's log.
    #[serde(flatten)]
    pub at: Option<DivergedAt>,
}

/// The quantity that left the sane envelope.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DivergedAt {
    #[serde(deserialize_with = "nan_if_null")]
    pub t_s: f64,
    pub quantity: String,
    #[serde(deserialize_with = "nan_if_null")]
    pub value: f64,
    #[serde(deserialize_with = "nan_if_null")]
    pub limit: f64,
}

/// Where a flight ended on the ground: the line that says so, and, when the plant's
/// `crashed` event arrived, when and how fast.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Crashed {
    pub message: String,
    /// `None` when the event was lost and the line came from the plant's log.
    #[serde(flatten)]
    pub at: Option<CrashedAt>,
}

/// A failsafe stage entered: which, by whom, when (simulated time of its physics tick).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FailsafeStage {
    /// The event's kind (`descent`, ...).
    pub stage: String,
    /// The process (`attitude`, `plant`).
    pub source: String,
    #[serde(deserialize_with = "nan_if_null")]
    pub t_s: f64,
    pub tick: u64,
    /// The event's value (an age in ms, a speed in m/s).
    #[serde(deserialize_with = "nan_if_null")]
    pub value: f64,
}

/// The contact of a crash, from the plant's `crashed` event.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CrashedAt {
    /// Simulated time of the contact tick.
    #[serde(deserialize_with = "nan_if_null")]
    pub t_s: f64,
    /// The physics tick of the contact.
    pub tick: u64,
    /// Descent speed at contact.
    #[serde(deserialize_with = "nan_if_null")]
    pub speed_m_s: f64,
}

/// One SIGKILL to send: `at_s` after the stack's time origin.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Kill {
    pub process: String,
    pub at_s: f64,
}

/// One SIGSTOP to send (`--freeze NAME@TIME:DURATION`): `at_s` after the stack's time origin,
/// and a SIGCONT `duration_s` later if the process is still alive (the watchdog kills one
/// frozen for longer than its hang timeout).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Freeze {
    pub process: String,
    pub at_s: f64,
    pub duration_s: f64,
}

/// How a fault's process ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FaultKind {
    /// It exited by itself, with a status.
    Exit,
    /// A signal killed it: ours (`--kill`, `--chaos`) or someone else's.
    Signal,
    /// The supervisor's watchdog killed it: its heartbeat stopped for its hang timeout.
    Hang,
}

/// What one kill did: how fast the stack saw and mended it (wall-clock times from the kill),
/// and what it cost the flight (measured against the nominal flight at the same physics tick,
/// over the fault's window: from the kill to the next kill or the end of the flight, in
/// simulated time).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct FaultReport {
    pub process: String,
    /// A kill of a hot-standby loop's replica that its consumer switched away from: the first
    /// switch-over after the kill (and before the next), from the last answer used from the
    /// killed replica to the first from the other (ms), and the longest gap between two
    /// answers used around it (ms). `null` when no consumer switched (a standby's kill).
    #[serde(default)]
    pub switchover_ms: Option<f64>,
    #[serde(default)]
    pub longest_gap_ms: Option<f64>,
    /// The kill (ours), or the supervisor seeing the exit (a kill from
    /// outside, or a crash), in wall-clock seconds since the stack's time
    /// origin: the times in ms below count from here.
    pub kill_at_s: f64,
    /// Killed by someone else than the supervisor (`kill -9 PID`, a crash).
    pub external: bool,
    /// `exit`, `signal` or `hang` (see [`FaultKind`]).
    pub kind: FaultKind,
    /// The physics tick of the last truth row released at or before the kill
    /// (its `sample_ns`): where the fault's window starts.
    pub kill_tick: u64,
    /// Simulated time of `kill_tick` (within a tick of `kill_at_s` unless a
    /// dead plant paused the world before the kill).
    #[serde(deserialize_with = "nan_if_null")]
    pub kill_sim_s: f64,
    /// Simulated length of the fault's window: to the next kill's tick, or the last truth row.
    #[serde(deserialize_with = "nan_if_null")]
    pub window_sim_s: f64,
    /// Kill to the first consumer reporting the killed process's output stale
    /// (or entering the failsafe for it).
    #[serde(deserialize_with = "opt_f64")]
    pub detect_ms: Option<f64>,
    /// A hang: from the fault's start (our freeze, else the last heartbeat the supervisor saw)
    /// to the watchdog's verdict and SIGKILL; `null` for other kinds.
    #[serde(deserialize_with = "opt_f64")]
    pub hang_detect_ms: Option<f64>,
    /// Kill to the supervisor seeing the process exit.
    #[serde(deserialize_with = "opt_f64")]
    pub exit_seen_ms: Option<f64>,
    /// Kill to the restarted process being spawned.
    #[serde(deserialize_with = "opt_f64")]
    pub restart_ms: Option<f64>,
    /// Kill to the consumer seeing fresh data from the restarted process.
    #[serde(deserialize_with = "opt_f64")]
    pub back_ms: Option<f64>,
    pub failsafe: bool,
    /// Largest absolute tilt over the window, whatever caused it (the planned motion too): how
    /// far over the vehicle was, not what the fault cost (that is `max_tilt_deviation_deg`).
    #[serde(deserialize_with = "nan_if_null")]
    pub max_tilt_deg: f64,
    /// `|xi_run - xi_nominal|` at the kill: what earlier faults (or timing) left.
    #[serde(deserialize_with = "opt_f64")]
    pub deviation_at_kill_m: Option<f64>,
    /// Largest `|xi_run - xi_nominal|` over the window.
    #[serde(deserialize_with = "opt_f64")]
    pub max_deviation_m: Option<f64>,
    /// Largest angle between the thrust axes `R e3` of the run and of the nominal over the
    /// window.
    #[serde(deserialize_with = "opt_f64")]
    pub max_tilt_deviation_deg: Option<f64>,
    /// Simulated time from the kill until the deviation is within `rejoin_band_m` for the rest
    /// of the window (0 if it never left the band); `None` if it is outside at the window's end.
    #[serde(deserialize_with = "opt_f64")]
    pub rejoin_s: Option<f64>,
    /// The band of `rejoin_s`: `max(5 mm, 2 x baseline_deviation_m)`: the run's own timing
    /// noise with room to spare, never tighter than 5 mm.
    #[serde(deserialize_with = "nan_if_null")]
    pub rejoin_band_m: f64,
}

/// The `latency` block of `summary.json`: `{<process>: {<metric>: figures}}`,
/// with process `all` for the exact merge of a metric over the processes. A
/// process with several loops has its metrics keyed `<loop>.<metric>` (the
/// stack's processes have one loop each).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(transparent)]
pub struct LatencyBlock(pub BTreeMap<String, BTreeMap<String, MetricSummary>>);

impl LatencyBlock {
    /// `latency.<process>.<metric>`; for a process with several loops, the
    /// first `<loop>.<metric>`.
    pub fn metric(&self, process: &str, metric: &str) -> Option<&MetricSummary> {
        let p = self.0.get(process)?;
        p.get(metric).or_else(|| {
            p.iter()
                .find(|(k, _)| k.rsplit_once('.').is_some_and(|(_, m)| m == metric))
                .map(|(_, v)| v)
        })
    }

    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }
}

/// One metric of the `latency` block: its percentiles (ns), how many samples lie above each
/// (`samples_above`: `{p50, p90, p99, p99_9, p99_99}`; under 10 the percentile is the worst few
/// samples, see [`SamplesAbove`]), and its loop's misses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct MetricSummary {
    #[serde(flatten)]
    pub p: Percentiles,
    pub samples_above: SamplesAbove,
    pub misses: u64,
    pub longest_miss_run: u64,
}

// ---------------------------------------------------------------------------------------------
// <process>.stats.json

/// `<dir>/<process>.stats.json`.
pub fn stats_path(dir: &Path, process: &str) -> PathBuf {
    dir.join(format!("{process}.stats.json"))
}

/// Counts of one process's loop, written to `<out>/<name>.stats.json`: by the process once a
/// second while it runs and when it ends (`complete`), and by the supervisor for the sum of a
/// process's instances (`instance` is then the last one).
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct ProcessStats {
    pub name: String,
    pub pid: u32,
    /// Which start of the process this is (`--instance`: 0, then one more per restart).
    pub instance: u32,
    #[serde(flatten)]
    pub counts: CycleCounts,
    /// Samples rejected (NaN, infinity, out of range), per input.
    pub rejected: BTreeMap<String, u64>,
    /// Time of physics tick 0, the origin of the stack's release grids.
    pub t0_ns: u64,
    /// Measured cycle rate, `(cycles - 1) / (last - first)`.
    pub rate_hz: f64,
    pub rt: Vec<String>,
    /// The loop ended and wrote its last figures; false while it runs, and for good when it
    /// was killed: the figures then end at `recorded_until_ns`.
    pub complete: bool,
    /// `CLOCK_MONOTONIC` time up to which these figures (and the interval logs) cover the loop.
    pub recorded_until_ns: u64,
    /// CPU time the process used up to `recorded_until_ns` (s), its writer thread included.
    #[serde(default)]
    pub cpu_s: f64,
    /// A consumer of a hot-standby loop (`[redundancy]`): how it arbitrated its answers.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub arbitration: Option<Arbitration>,
}

/// How a consumer arbitrated the answers of a hot-standby loop's two replicas (README "Hot
/// standby"): per input sample, the first answer, preferring its primary's.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Arbitration {
    /// The input arbitrated (`actuator`, `setpoint`).
    pub input: String,
    /// The replica preferred at the end (`attitude`, `attitude-b` ...).
    pub primary: String,
    /// Answers used: one per input sample answered.
    pub used: u64,
    /// Answers that came second for a sample, or to an older sample than the last used.
    pub late: u64,
    /// Second answers compared with the first (computed from the same inputs).
    pub compared: u64,
    /// Compared answers that were not equal to the last bit.
    pub disagreements: u64,
    pub first_disagreement_tick: Option<u64>,
    pub switchovers: Vec<SwitchoverRecord>,
    /// Switch-overs beyond those listed (the list is bounded).
    pub switchovers_not_listed: u64,
    /// Answers used per source (replica and instance), in order of first use.
    pub sources: Vec<AnswerSource>,
    pub sources_not_listed: u64,
}

/// One switch-over at a consumer: the other replica made primary.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct SwitchoverRecord {
    pub from: String,
    pub from_instance: u64,
    pub to: String,
    pub to_instance: u64,
    /// Tick of the input sample of the last answer used from the old primary.
    pub last_old_tick: u64,
    /// Tick of the first answer used from the new primary.
    pub first_new_tick: u64,
    /// `CLOCK_MONOTONIC` ns when that first answer was used, and when the switch was declared
    /// (`switch_after_ms` later, or more).
    pub first_new_ns: u64,
    #[serde(default)]
    pub declared_ns: u64,
    /// From the last answer used from the old primary to the first from the new (ms).
    pub switchover_ms: f64,
    /// The longest time between two answers used, from the last of the old primary to 100 ms
    /// after the switch (ms).
    pub longest_gap_ms: f64,
}

/// The answers a consumer used from one replica's instance.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct AnswerSource {
    pub replica: String,
    pub instance: u64,
    pub used: u64,
    pub first_tick: u64,
    pub last_tick: u64,
}

/// The counters of a loop: one plain value, copied into each second's snapshot without
/// allocating.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct CycleCounts {
    /// Loop cycles that ran (released and computed).
    pub cycles: u64,
    /// Releases skipped after an overrun (timer trigger).
    pub skipped_releases: u64,
    /// Outputs published.
    pub published: u64,
    pub first_cycle_ns: u64,
    pub last_cycle_ns: u64,
    /// Events (diagnostics) that could not be sent: best effort, never fatal to the loop.
    #[serde(default)]
    pub events_failed: u64,
}

impl CycleCounts {
    /// Counts one cycle that started at `now`.
    pub fn cycle(&mut self, now: u64) {
        if self.cycles == 0 {
            self.first_cycle_ns = now;
        }
        self.last_cycle_ns = now;
        self.cycles += 1;
    }

    /// `(cycles - 1) / (last - first)`, 0 under two cycles.
    pub fn rate_hz(&self) -> f64 {
        let span = self.last_cycle_ns.saturating_sub(self.first_cycle_ns);
        if self.cycles > 1 && span > 0 {
            (self.cycles - 1) as f64 * 1e9 / span as f64
        } else {
            0.0
        }
    }
}

impl ProcessStats {
    /// Sets `rate_hz` from the counts.
    pub fn measure_rate(&mut self) {
        self.rate_hz = self.counts.rate_hz();
    }

    /// Writes `<dir>/<name>.stats.json` (through a temporary file, so that a
    /// reader never sees half of it).
    pub fn write(&self, dir: &Path) -> Result<(), RunFileError> {
        let path = stats_path(dir, &self.name);
        let tmp = path.with_extension("json.tmp");
        let text = serde_json::to_string_pretty(self).expect("stats serialise");
        std::fs::write(&tmp, text).map_err(|e| file_error(&tmp, format!("cannot write: {e}")))?;
        std::fs::rename(&tmp, &path).map_err(|e| file_error(&path, format!("cannot write: {e}")))
    }
}

// ---------------------------------------------------------------------------------------------
// <process>.latency.json

/// `<dir>/<process>.latency.json`: a process's timing report.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ProcessLatencyReport {
    pub process: String,
    pub loops: Vec<LoopReport>,
}

/// One loop of a [`ProcessLatencyReport`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LoopReport {
    #[serde(rename = "loop")]
    pub loop_name: String,
    pub period_ns: u64,
    pub deadline_ns: u64,
    pub cycles: u64,
    pub published: u64,
    pub skipped: u64,
    pub first_release_ns: u64,
    pub last_release_ns: u64,
    pub misses: u64,
    pub longest_miss_run: u64,
    /// How long the loop ran (the interval's length in the logs).
    pub duration_ns: u64,
    pub metrics: BTreeMap<String, MetricReport>,
}

/// One metric of a [`LoopReport`]: percentiles (ns), the loop's misses and
/// skipped releases, and the file names of its histogram (`.hlog`, `.hgrm`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MetricReport {
    #[serde(flatten)]
    pub p: Percentiles,
    pub misses: u64,
    pub longest_miss_run: u64,
    pub skipped: u64,
    pub hlog: String,
    pub hgrm: String,
}

// ---------------------------------------------------------------------------------------------
// CSV flight logs

/// Columns of the combined log (`sim` CSV): the reference's columns, then
/// the applied torque.
pub const SIM_COLUMNS: &str = "t,x,y,z,vx,vy,vz,qx,qy,qz,wx,wy,wz,\
r11,r12,r13,r21,r22,r23,r31,r32,r33,ox,oy,oz,T,tilt_deg,taux,tauy,tauz";

/// Columns of the recorder's `truth.csv`: the state columns of [`SIM_COLUMNS`]
/// (same names, same values in lockstep), then the sample's bookkeeping.
pub const TRUTH_COLUMNS: &str = "t,x,y,z,vx,vy,vz,\
r11,r12,r13,r21,r22,r23,r31,r32,r33,ox,oy,oz,T,tilt_deg,taux,tauy,tauz,tick,seq,sample_ns";

/// Columns of `setpoint.csv`: `t` of the camera sample behind it. `instance` is the position
/// loop's start that sent it (its `seq` counts from 0 in each): `uav-stack replay` follows
/// each instance's virtual states on their own. `replica` is the replica that sent it (0: the
/// position loop, 1: its hot standby `position-b`, `[redundancy]`).
pub const SETPOINT_COLUMNS: &str = "t,tick,seq,sample_ns,publish_ns,\
rd11,rd12,rd13,rd21,rd22,rd23,rd31,rd32,rd33,T,qx,qy,qz,wx,wy,wz,instance,replica";

/// Columns of `actuator.csv`: `t` of the IMU sample behind it (`tick`, `sample_ns` name that
/// sample). `setpoint_failsafe` is 1 for a command computed from the attitude loop's failsafe
/// setpoint (`setpoint_*` are then 0). `instance` is the attitude loop's start that sent it;
/// `setpoint_seq` and `setpoint_instance` name the setpoint sample it used, so that `uav-stack
/// replay` finds it in `setpoint.csv` (its tick alone does not: a timer-released or restarted
/// position loop can send several from one camera sample). `setpoint_replica` and `replica`
/// are the replicas (`[redundancy]`) of the position loop that sent the setpoint and of the
/// attitude loop that sent the command (0 without a hot standby).
pub const ACTUATOR_COLUMNS: &str = "t,tick,seq,sample_ns,publish_ns,T,taux,tauy,tauz,\
setpoint_tick,setpoint_failsafe,instance,setpoint_seq,setpoint_instance,setpoint_sample_ns,\
setpoint_replica,replica";

/// Columns of `imu.csv`: every IMU sample the plant published (`omega_*` the physical body
/// rate, rad/s), at full precision, so that `uav-stack replay` recomputes each command from
/// the sample it used (`actuator.csv`'s `tick` and `sample_ns`).
pub const IMU_COLUMNS: &str = "t,tick,seq,sample_ns,publish_ns,instance,\
r11,r12,r13,r21,r22,r23,r31,r32,r33,omega_x,omega_y,omega_z";

/// Columns of `camera.csv`: every camera sample the plant published (inertial position, m), at
/// full precision, so that `uav-stack replay` recomputes each setpoint from the sample it
/// used (`setpoint.csv`'s `tick` and `sample_ns`).
pub const CAMERA_COLUMNS: &str = "t,tick,seq,sample_ns,publish_ns,instance,x,y,z";

/// Columns of `deviation.csv` (a real-time run): each truth row's distance from the nominal
/// flight at the same tick (`deviation_m`) and the angle between the two thrust axes
/// (`tilt_deviation_deg`), in simulated time.
pub const DEVIATION_COLUMNS: &str = "t,tick,deviation_m,tilt_deviation_deg";

/// Columns of `events.csv`: `t` in seconds since the stack's time origin; `instance` that of
/// the reporting process's start (the supervisor's are 0), so that `uav-stack replay` gives
/// each start of a loop its own failsafe stages and parameter changes.
pub const EVENT_COLUMNS: &str = "t,wall_ns,tick,source,kind,subject,value,instance";

/// A CSV run file as its header and rows of cells, kept as written (so that
/// comparisons are bit-exact); typed views by column name.
#[derive(Debug, Clone)]
pub struct Csv {
    pub path: PathBuf,
    pub columns: Vec<String>,
    pub rows: Vec<Vec<String>>,
}

impl Csv {
    /// Reads a CSV file: the first line is the header; empty lines are skipped.
    pub fn read(path: &Path) -> Result<Csv, RunFileError> {
        let text = std::fs::read_to_string(path).map_err(|e| file_error(path, e))?;
        let mut lines = text.lines();
        let columns = lines
            .next()
            .ok_or_else(|| file_error(path, "empty, no header"))?
            .split(',')
            .map(str::to_string)
            .collect();
        let rows = lines
            .filter(|l| !l.trim().is_empty())
            .map(|l| l.split(',').map(str::to_string).collect())
            .collect();
        Ok(Csv {
            path: path.to_path_buf(),
            columns,
            rows,
        })
    }

    /// The index of column `name`.
    pub fn col(&self, name: &str) -> Result<usize, RunFileError> {
        self.columns
            .iter()
            .position(|c| c == name)
            .ok_or_else(|| file_error(&self.path, format!("no column `{name}`")))
    }

    /// Column index by name, for every column.
    pub fn index(&self) -> std::collections::HashMap<&str, usize> {
        self.columns
            .iter()
            .enumerate()
            .map(|(i, c)| (c.as_str(), i))
            .collect()
    }

    /// Column `name` parsed, every row (a cell that does not parse is an error).
    pub fn parsed<T: std::str::FromStr>(&self, name: &str) -> Result<Vec<T>, RunFileError> {
        let i = self.col(name)?;
        self.rows
            .iter()
            .enumerate()
            .map(|(k, r)| {
                let cell = r.get(i).map_or("", String::as_str);
                cell.parse().map_err(|_| {
                    file_error(
                        &self.path,
                        format!("row {}, column `{name}`: not a number: `{cell}`", k + 1),
                    )
                })
            })
            .collect()
    }

    pub fn f64s(&self, name: &str) -> Result<Vec<f64>, RunFileError> {
        self.parsed(name)
    }

    pub fn u64s(&self, name: &str) -> Result<Vec<u64>, RunFileError> {
        self.parsed(name)
    }

    /// Columns `names` as numbers, of every row that has them all: a last
    /// line cut by a kill is skipped, never misread.
    pub fn complete_rows<const N: usize>(
        &self,
        names: [&str; N],
    ) -> Result<Vec<[f64; N]>, RunFileError> {
        let mut idx = [0; N];
        for (k, n) in names.iter().enumerate() {
            idx[k] = self.col(n)?;
        }
        Ok(self
            .rows
            .iter()
            .filter_map(|r| {
                let mut v = [0.0; N];
                for (k, &i) in idx.iter().enumerate() {
                    v[k] = r.get(i)?.parse().ok()?;
                }
                Some(v)
            })
            .collect())
    }
}

/// One row of a CSV, its cells read by column name.
pub struct CsvRow<'a> {
    path: &'a Path,
    columns: &'a [String],
    cells: &'a [&'a str],
    /// The row's index among the data rows (an error names it from 1).
    index: usize,
    /// Where the next column lookup starts: a reader asks for the columns in the same order on
    /// every row, mostly the file's, so a lookup is mostly one comparison.
    next_column: std::cell::Cell<usize>,
}

impl CsvRow<'_> {
    /// The index of column `name`, searched from just after the last one found.
    fn col(&self, name: &str) -> Result<usize, RunFileError> {
        let n = self.columns.len();
        let start = self.next_column.get();
        (0..n)
            .map(|k| (start + k) % n)
            .find(|&i| self.columns[i] == name)
            .inspect(|&i| self.next_column.set(i + 1))
            .ok_or_else(|| file_error(self.path, format!("no column `{name}`")))
    }

    /// Cell `name` parsed; an error names the file, the row and the column.
    pub fn get<T: std::str::FromStr>(&self, name: &str) -> Result<T, RunFileError> {
        let i = self.col(name)?;
        let cell = self.cells.get(i).copied().unwrap_or("");
        cell.parse().map_err(|_| {
            file_error(
                self.path,
                format!(
                    "row {}, column `{name}`: cannot read `{cell}`",
                    self.index + 1
                ),
            )
        })
    }

    /// Cells `names` as numbers.
    pub fn f64s<const N: usize>(&self, names: [&str; N]) -> Result<[f64; N], RunFileError> {
        let mut v = [0.0; N];
        for (k, n) in names.iter().enumerate() {
            v[k] = self.get(n)?;
        }
        Ok(v)
    }
}

impl Csv {
    /// Every row read as `T` (see [`CsvRow`]); the first bad cell is the error.
    pub fn typed<T>(
        &self,
        read: impl Fn(&CsvRow) -> Result<T, RunFileError>,
    ) -> Result<Vec<T>, RunFileError> {
        let mut cells: Vec<&str> = Vec::with_capacity(self.columns.len());
        let next_column = std::cell::Cell::new(0);
        self.rows
            .iter()
            .enumerate()
            .map(|(index, row)| {
                cells.clear();
                cells.extend(row.iter().map(String::as_str));
                let row = CsvRow {
                    path: &self.path,
                    columns: &self.columns,
                    cells: &cells,
                    index,
                    next_column: next_column.clone(),
                };
                let r = read(&row);
                next_column.set(row.next_column.get());
                r
            })
            .collect()
    }

    /// Every row of the CSV file at `path` read as `T`, as [`Csv::read`] then [`Csv::typed`]
    /// give them (the same rows, the same first error), without a `String` per cell, and on
    /// the machine's cores: for the run files a report reads whole (`truth.csv` holds 27
    /// numbers per row at 200 Hz).
    pub fn read_typed<T: Send>(
        path: &Path,
        read: impl Fn(&CsvRow) -> Result<T, RunFileError> + Sync,
    ) -> Result<Vec<T>, RunFileError> {
        let text = std::fs::read_to_string(path).map_err(|e| file_error(path, e))?;
        let mut lines = text.lines();
        let columns: Vec<String> = lines
            .next()
            .ok_or_else(|| file_error(path, "empty, no header"))?
            .split(',')
            .map(str::to_string)
            .collect();
        let rows: Vec<&str> = lines.filter(|l| !l.trim().is_empty()).collect();
        // A few large parts, each read on its own; the parts' rows are joined in order.
        const PART_ROWS: usize = 1024;
        let parts: Vec<(usize, &[&str])> = rows
            .chunks(PART_ROWS)
            .enumerate()
            .map(|(k, part)| (k * PART_ROWS, part))
            .collect();
        let read_part = |&(first, part): &(usize, &[&str])| -> Result<Vec<T>, RunFileError> {
            let mut cells: Vec<&str> = Vec::with_capacity(columns.len());
            let next_column = std::cell::Cell::new(0);
            part.iter()
                .enumerate()
                .map(|(k, line)| {
                    cells.clear();
                    cells.extend(line.split(','));
                    let row = CsvRow {
                        path,
                        columns: &columns,
                        cells: &cells,
                        index: first + k,
                        next_column: next_column.clone(),
                    };
                    let r = read(&row);
                    next_column.set(row.next_column.get());
                    r
                })
                .collect()
        };
        let threads = uav_runtime::parallel::cores().min(parts.len());
        let read = if threads > 1 {
            uav_runtime::parallel::map(&parts, threads, read_part)
        } else {
            parts.iter().map(read_part).collect()
        };
        let mut out = Vec::with_capacity(rows.len());
        for part in read {
            out.extend(part?);
        }
        Ok(out)
    }
}

/// A row of `truth.csv` ([`TRUTH_COLUMNS`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TruthRow {
    pub t_s: f64,
    pub pos_m: [f64; 3],
    pub vel_m_s: [f64; 3],
    /// `R` row-major (`r11 .. r33`).
    pub r: [f64; 9],
    /// The paper's scaled rate, `eps * omega` (`ox, oy, oz`).
    pub omega_scaled: [f64; 3],
    pub thrust_n: f64,
    pub tilt_deg: f64,
    pub torque_nm: [f64; 3],
    pub tick: u64,
    pub seq: u64,
    pub sample_ns: u64,
}

/// A row of `setpoint.csv` ([`SETPOINT_COLUMNS`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SetpointRow {
    pub t_s: f64,
    pub tick: u64,
    pub seq: u64,
    pub sample_ns: u64,
    pub publish_ns: u64,
    /// `R_d` row-major (`rd11 .. rd33`).
    pub rd: [f64; 9],
    pub thrust_n: f64,
    pub q_m: [f64; 3],
    pub w_m: [f64; 3],
    pub instance: u64,
    pub replica: u64,
}

/// A row of `actuator.csv` ([`ACTUATOR_COLUMNS`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ActuatorRow {
    pub t_s: f64,
    pub tick: u64,
    pub seq: u64,
    pub sample_ns: u64,
    pub publish_ns: u64,
    pub thrust_n: f64,
    pub torque_nm: [f64; 3],
    pub setpoint_tick: u64,
    /// Computed from the attitude loop's failsafe setpoint, not a position-loop one.
    pub setpoint_failsafe: bool,
    pub instance: u64,
    pub setpoint_seq: u64,
    pub setpoint_instance: u64,
    pub setpoint_sample_ns: u64,
    pub setpoint_replica: u64,
    pub replica: u64,
}

/// A row of `imu.csv` ([`IMU_COLUMNS`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImuRow {
    pub t_s: f64,
    pub tick: u64,
    pub seq: u64,
    pub sample_ns: u64,
    pub publish_ns: u64,
    pub instance: u64,
    /// `R` row-major (`r11 .. r33`).
    pub r: [f64; 9],
    pub omega_rad_s: [f64; 3],
}

/// A row of `camera.csv` ([`CAMERA_COLUMNS`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraRow {
    pub t_s: f64,
    pub tick: u64,
    pub seq: u64,
    pub sample_ns: u64,
    pub publish_ns: u64,
    pub instance: u64,
    pub pos_m: [f64; 3],
}

/// A row of `events.csv` ([`EVENT_COLUMNS`]).
#[derive(Debug, Clone, PartialEq)]
pub struct EventRow {
    pub t_s: f64,
    pub wall_ns: u64,
    pub tick: u64,
    pub source: String,
    pub kind: String,
    pub subject: String,
    pub value: f64,
    pub instance: u64,
}

const R_COLUMNS: [&str; 9] = [
    "r11", "r12", "r13", "r21", "r22", "r23", "r31", "r32", "r33",
];
const RD_COLUMNS: [&str; 9] = [
    "rd11", "rd12", "rd13", "rd21", "rd22", "rd23", "rd31", "rd32", "rd33",
];

impl TruthRow {
    /// Every row of a `truth.csv` (a cut last line is an error: see [`read_truth`]).
    pub fn read_all(path: &Path) -> Result<Vec<TruthRow>, RunFileError> {
        Csv::read_typed(path, |r| {
            Ok(TruthRow {
                t_s: r.get("t")?,
                pos_m: r.f64s(["x", "y", "z"])?,
                vel_m_s: r.f64s(["vx", "vy", "vz"])?,
                r: r.f64s(R_COLUMNS)?,
                omega_scaled: r.f64s(["ox", "oy", "oz"])?,
                thrust_n: r.get("T")?,
                tilt_deg: r.get("tilt_deg")?,
                torque_nm: r.f64s(["taux", "tauy", "tauz"])?,
                tick: r.get("tick")?,
                seq: r.get("seq")?,
                sample_ns: r.get("sample_ns")?,
            })
        })
    }
}

impl SetpointRow {
    pub fn read_all(path: &Path) -> Result<Vec<SetpointRow>, RunFileError> {
        Self::from_csv(&Csv::read(path)?)
    }

    /// Every row of a CSV already read (the rows a caller kept of it).
    pub fn from_csv(csv: &Csv) -> Result<Vec<SetpointRow>, RunFileError> {
        csv.typed(|r| {
            Ok(SetpointRow {
                t_s: r.get("t")?,
                tick: r.get("tick")?,
                seq: r.get("seq")?,
                sample_ns: r.get("sample_ns")?,
                publish_ns: r.get("publish_ns")?,
                rd: r.f64s(RD_COLUMNS)?,
                thrust_n: r.get("T")?,
                q_m: r.f64s(["qx", "qy", "qz"])?,
                w_m: r.f64s(["wx", "wy", "wz"])?,
                instance: r.get("instance")?,
                replica: r.get("replica")?,
            })
        })
    }
}

impl ActuatorRow {
    pub fn read_all(path: &Path) -> Result<Vec<ActuatorRow>, RunFileError> {
        Self::from_csv(&Csv::read(path)?)
    }

    /// Every row of a CSV already read (the rows a caller kept of it).
    pub fn from_csv(csv: &Csv) -> Result<Vec<ActuatorRow>, RunFileError> {
        csv.typed(|r| {
            Ok(ActuatorRow {
                t_s: r.get("t")?,
                tick: r.get("tick")?,
                seq: r.get("seq")?,
                sample_ns: r.get("sample_ns")?,
                publish_ns: r.get("publish_ns")?,
                thrust_n: r.get("T")?,
                torque_nm: r.f64s(["taux", "tauy", "tauz"])?,
                setpoint_tick: r.get("setpoint_tick")?,
                setpoint_failsafe: r.get::<u64>("setpoint_failsafe")? == 1,
                instance: r.get("instance")?,
                setpoint_seq: r.get("setpoint_seq")?,
                setpoint_instance: r.get("setpoint_instance")?,
                setpoint_sample_ns: r.get("setpoint_sample_ns")?,
                setpoint_replica: r.get("setpoint_replica")?,
                replica: r.get("replica")?,
            })
        })
    }
}

impl ImuRow {
    pub fn read_all(path: &Path) -> Result<Vec<ImuRow>, RunFileError> {
        Self::from_csv(&Csv::read(path)?)
    }

    /// Every row of a CSV already read (the rows a caller kept of it).
    pub fn from_csv(csv: &Csv) -> Result<Vec<ImuRow>, RunFileError> {
        csv.typed(|r| {
            Ok(ImuRow {
                t_s: r.get("t")?,
                tick: r.get("tick")?,
                seq: r.get("seq")?,
                sample_ns: r.get("sample_ns")?,
                publish_ns: r.get("publish_ns")?,
                instance: r.get("instance")?,
                r: r.f64s(R_COLUMNS)?,
                omega_rad_s: r.f64s(["omega_x", "omega_y", "omega_z"])?,
            })
        })
    }
}

impl CameraRow {
    pub fn read_all(path: &Path) -> Result<Vec<CameraRow>, RunFileError> {
        Self::from_csv(&Csv::read(path)?)
    }

    /// Every row of a CSV already read (the rows a caller kept of it).
    pub fn from_csv(csv: &Csv) -> Result<Vec<CameraRow>, RunFileError> {
        csv.typed(|r| {
            Ok(CameraRow {
                t_s: r.get("t")?,
                tick: r.get("tick")?,
                seq: r.get("seq")?,
                sample_ns: r.get("sample_ns")?,
                publish_ns: r.get("publish_ns")?,
                instance: r.get("instance")?,
                pos_m: r.f64s(["x", "y", "z"])?,
            })
        })
    }
}

/// A row of `deviation.csv` ([`DEVIATION_COLUMNS`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DeviationRow {
    pub t_s: f64,
    pub tick: u64,
    pub deviation_m: f64,
    pub tilt_deviation_deg: f64,
}

impl DeviationRow {
    pub fn read_all(path: &Path) -> Result<Vec<DeviationRow>, RunFileError> {
        Csv::read(path)?.typed(|r| {
            Ok(DeviationRow {
                t_s: r.get("t")?,
                tick: r.get("tick")?,
                deviation_m: r.get("deviation_m")?,
                tilt_deviation_deg: r.get("tilt_deviation_deg")?,
            })
        })
    }
}

impl EventRow {
    pub fn read_all(path: &Path) -> Result<Vec<EventRow>, RunFileError> {
        Self::from_csv(&Csv::read(path)?)
    }

    /// Every row of a CSV already read (the rows a caller kept of it).
    pub fn from_csv(csv: &Csv) -> Result<Vec<EventRow>, RunFileError> {
        csv.typed(|r| {
            Ok(EventRow {
                t_s: r.get("t")?,
                wall_ns: r.get("wall_ns")?,
                tick: r.get("tick")?,
                source: r.get("source")?,
                kind: r.get("kind")?,
                subject: r.get("subject")?,
                value: r.get("value")?,
                instance: r.get("instance")?,
            })
        })
    }
}

/// What the readers of `truth.csv` use of a row: time, position, tilt, thrust.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TruthPoint {
    pub t_s: f64,
    /// Inertial frame, e3 down.
    pub pos_m: [f64; 3],
    pub tilt_deg: f64,
    pub thrust_n: f64,
}

/// Reads `t, x, y, z, tilt_deg, T` of a `truth.csv` (or of `sim`'s CSV, which
/// has the same names), skipping a last line cut by a kill.
pub fn read_truth(path: &Path) -> Result<Vec<TruthPoint>, RunFileError> {
    Ok(Csv::read(path)?
        .complete_rows(["t", "x", "y", "z", "tilt_deg", "T"])?
        .into_iter()
        .map(|[t_s, x, y, z, tilt_deg, thrust_n]| TruthPoint {
            t_s,
            pos_m: [x, y, z],
            tilt_deg,
            thrust_n,
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tmp(name: &str) -> PathBuf {
        let d = uav_runtime::scratch_path("run-files");
        uav_runtime::make_dir(&d).unwrap();
        d.join(name)
    }

    #[test]
    fn a_missing_field_is_an_error_naming_the_file_and_the_field() {
        let p = tmp("summary.json");
        std::fs::write(&p, r#"{"run_id": "x", "mode": "lockstep"}"#).unwrap();
        let e = read_json::<Summary>(&p).unwrap_err().to_string();
        assert!(e.contains("summary.json: missing field `"), "{e}");
        let e = read_json::<Releases>(&p).unwrap_err().to_string();
        assert!(e.contains("missing field `first_index`"), "{e}");
    }

    #[test]
    fn null_is_a_non_finite_number_and_a_missing_option_is_still_an_error() {
        let v: DivergedAt = serde_json::from_str(
            r#"{"t_s": 1.5, "quantity": "speed", "value": null, "limit": 100}"#,
        )
        .unwrap();
        assert!(v.value.is_nan());
        assert_eq!(v.limit, 100.0);
        let d: Diverged = serde_json::from_str(r#"{"message": "m"}"#).unwrap();
        assert_eq!(d.at, None);
        let back = serde_json::to_value(&d).unwrap();
        assert_eq!(back, serde_json::json!({"message": "m"}));
        #[derive(Deserialize)]
        #[allow(dead_code)]
        struct R {
            #[serde(deserialize_with = "required")]
            releases: Option<Releases>,
        }
        assert!(serde_json::from_str::<R>(r#"{"releases": null}"#).is_ok());
        assert!(serde_json::from_str::<R>("{}").is_err());
    }

    /// A file with the columns `columns` and one row of the values 1, 2, 3, ...
    fn one_row(name: &str, columns: &str, text_at: Option<(&str, &str)>) -> PathBuf {
        let p = tmp(name);
        let cells: Vec<String> = columns
            .split(',')
            .enumerate()
            .map(|(i, c)| match text_at {
                Some((col, v)) if c == col => v.to_string(),
                _ => (i + 1).to_string(),
            })
            .collect();
        std::fs::write(&p, format!("{columns}\n{}\n", cells.join(","))).unwrap();
        p
    }

    #[test]
    fn every_column_the_writers_declare_is_a_field_of_its_typed_row() {
        let t = TruthRow::read_all(&one_row("t.csv", TRUTH_COLUMNS, None)).unwrap();
        assert_eq!(TRUTH_COLUMNS.split(',').count(), 27);
        assert_eq!(
            (t[0].t_s, t[0].pos_m, t[0].sample_ns),
            (1.0, [2.0, 3.0, 4.0], 27)
        );
        assert_eq!(t[0].r[8], 16.0);
        let s = SetpointRow::read_all(&one_row("s.csv", SETPOINT_COLUMNS, None)).unwrap();
        assert_eq!((s[0].publish_ns, s[0].rd[0], s[0].w_m[2]), (5, 6.0, 21.0));
        let a = ActuatorRow::read_all(&one_row("a.csv", ACTUATOR_COLUMNS, None)).unwrap();
        assert_eq!((a[0].thrust_n, a[0].setpoint_tick), (6.0, 10));
        let path = one_row("e.csv", EVENT_COLUMNS, Some(("kind", "restarted")));
        let e = EventRow::read_all(&path).unwrap();
        assert_eq!((e[0].kind.as_str(), e[0].value), ("restarted", 7.0));
        // a column missing or a cell of the wrong kind says which
        let bad = one_row("b.csv", ACTUATOR_COLUMNS, Some(("tick", "1.5")));
        let err = ActuatorRow::read_all(&bad).unwrap_err().to_string();
        assert!(
            err.ends_with("b.csv: row 1, column `tick`: cannot read `1.5`"),
            "{err}"
        );
        let err = TruthRow::read_all(&bad).unwrap_err().to_string();
        assert!(err.contains("no column `x`"), "{err}");
    }

    #[test]
    fn csv_columns_are_read_by_name_and_a_cut_last_line_is_skipped() {
        let p = tmp("truth.csv");
        std::fs::write(
            &p,
            "t,x,y,z,tilt_deg,T\n0,1,2,3,4,5\n1e-3,1,2,3,4,5\n2e-3,1,2\n",
        )
        .unwrap();
        let c = Csv::read(&p).unwrap();
        assert_eq!(c.col("T").unwrap(), 5);
        let e = c.col("q").unwrap_err().to_string();
        assert!(e.ends_with("truth.csv: no column `q`"), "{e}");
        assert!(c.f64s("tilt_deg").is_err(), "the cut line has no tilt");
        let t = read_truth(&p).unwrap();
        assert_eq!(t.len(), 2);
        assert_eq!(t[1].t_s, 1e-3);
        assert_eq!(t[1].pos_m, [1.0, 2.0, 3.0]);
        assert_eq!(t[1].thrust_n, 5.0);
    }

    /// `read_typed` reads a file in parts on the cores: the rows and the first error are
    /// those of `read` then `typed`, whatever the part a row falls in.
    #[test]
    fn a_csv_read_in_parts_gives_the_rows_and_the_error_of_one_read() {
        let p = tmp("parts.csv");
        let row = |k: usize| format!("{k},{}e-1,{}", k * 3, k % 7);
        let mut text = "n,x,m\n".to_string();
        for k in 0..2500 {
            text.push_str(&row(k));
            text.push('\n');
            if k % 500 == 0 {
                text.push('\n');
            }
        }
        std::fs::write(&p, &text).unwrap();
        // Columns asked out of the file's order: a lookup that starts at the last one found
        // still finds each.
        let read = |r: &CsvRow| Ok((r.get::<f64>("x")?, r.get::<u64>("n")?, r.get::<u64>("m")?));
        let whole = Csv::read(&p).unwrap().typed(read).unwrap();
        assert_eq!(whole.len(), 2500);
        assert_eq!(Csv::read_typed(&p, read).unwrap(), whole);
        assert_eq!(whole[2499], (2499.0 * 3.0 / 10.0, 2499, 2499 % 7));
        // A bad cell in the third part and one in the second: the second part's is the error.
        std::fs::write(
            &p,
            text.replace("\n2100,", "\n2100x,")
                .replace("\n1500,", "\n15o0,"),
        )
        .unwrap();
        let one = Csv::read(&p).unwrap().typed(read).unwrap_err().to_string();
        assert!(
            one.contains("row 1501, column `n`: cannot read `15o0`"),
            "{one}"
        );
        assert_eq!(Csv::read_typed(&p, read).unwrap_err().to_string(), one);
        let e = Csv::read_typed(&p, |r| r.get::<f64>("q"))
            .unwrap_err()
            .to_string();
        assert!(e.ends_with("parts.csv: no column `q`"), "{e}");
    }
}
