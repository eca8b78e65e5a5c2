//! The one TOML configuration of a stack. Every key has a default, so an
//! empty file (or none) is valid; unknown keys are errors, so typos cannot
//! pass silently. Parsing is two-staged: raw TOML is checked key by key
//! against the schema (the serialised defaults), then every rule is checked
//! before anything runs. A violation is one [`ConfigError`] that names the
//! key, its value and the rule.

use std::fmt;
use std::path::Path;

use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};
use uav_math::params::{AnalysisParams, AttitudeGains, PositionGains, Vehicle};
use uav_math::plant::RigidBodyState;
use uav_math::sim::{Rates, SimSetup};

pub mod live;
mod scenario;
pub use scenario::{ActuatorsSection, GroundSection, MissionSection, SensorsSection, WindSection};

/// A configuration that cannot be used: which key, what value, which rule.
#[derive(Debug, Clone, PartialEq)]
pub struct ConfigError {
    /// Dotted key, e.g. `attitude.eps`; the file path for read errors.
    pub key: String,
    /// The offending value as written (or empty).
    pub value: String,
    /// The rule it breaks, in words.
    pub rule: String,
}

impl ConfigError {
    fn new(key: impl Into<String>, value: impl fmt::Display, rule: impl Into<String>) -> Self {
        Self {
            key: key.into(),
            value: value.to_string(),
            rule: rule.into(),
        }
    }
}

impl fmt::Display for ConfigError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.value.is_empty() {
            write!(f, "invalid config: `{}`: {}", self.key, self.rule)
        } else {
            write!(
                f,
                "invalid config: `{}` = {}: {}",
                self.key, self.value, self.rule
            )
        }
    }
}

impl std::error::Error for ConfigError {}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct VehicleSection {
    pub mass_kg: f64,
    pub gravity_m_s2: f64,
    /// Diagonal of the inertia tensor, body axes.
    pub inertia_kg_m2: [f64; 3],
}

/// How a controller is released: its own clock, or the producer's event.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Trigger {
    Timer,
    Event,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PositionSection {
    pub kx: f64,
    pub kv: f64,
    pub k1: f64,
    pub yaw_rad: f64,
    pub rate_hz: u32,
    pub trigger: Trigger,
    /// Timer trigger: each release comes this long after the camera sample
    /// time it is meant to read.
    pub phase_us: u64,
    /// A camera sample older than this is stale: stop publishing, wait.
    pub camera_timeout_ms: f64,
    /// A restarted position loop resumes from the saved virtual states if
    /// they are at most this old; otherwise it starts as Proposition 1.
    pub resume_max_age_ms: f64,
    /// Deadline of a cycle (release to publish); 0 means the period.
    pub deadline_us: u64,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AttitudeSection {
    pub l: f64,
    pub l1: f64,
    pub l2: f64,
    pub eps: f64,
    pub rate_hz: u32,
    pub trigger: Trigger,
    /// Timer trigger: each release comes this long after the IMU sample
    /// time it is meant to read.
    pub phase_us: u64,
    /// An IMU sample older than this is stale: stop publishing, wait.
    pub imu_timeout_ms: f64,
    /// A setpoint whose camera sample is older than this is stale: the staged failsafe
    /// begins, holding the vehicle level with the last yaw at hover thrust.
    pub setpoint_timeout_ms: f64,
    /// The failsafe's level hold lasts this long, then its open-loop descent begins.
    pub land_after_ms: f64,
    /// The descent first pulls `descent_thrust_fraction * m g` (0 < f < 1), accelerating
    /// down at `(1 - f) g`...
    pub descent_thrust_fraction: f64,
    /// ...until its open-loop model says it descends this fast, then hover thrust holds that
    /// speed (drag ignored) down to the touchdown, where the motors stop.
    pub descent_speed_m_s: f64,
    /// Deadline of a cycle (release to publish); 0 means the period.
    pub deadline_us: u64,
}

/// What the plant's actuators do once a stale command has been held `plant.actuator_hold_ms`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ActuatorLoss {
    /// Keep the last command for as long as none comes.
    Hold,
    /// Keep it `plant.actuator_cut_ms` longer, then zero thrust and torque: what a real ESC
    /// does when its signal stops.
    Cut,
    /// Hover thrust and zero torque: a simulator's kindness, no real motor does this.
    Hover,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AnalysisSection {
    pub eta: f64,
    pub eps_g: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PlantSection {
    pub physics_hz: u32,
    pub imu_hz: u32,
    pub camera_hz: u32,
    /// Rate of the truth stream (the flight log) and of `sim`'s CSV rows.
    pub truth_hz: u32,
    /// An actuator command whose IMU sample is older than this is stale.
    pub actuator_timeout_ms: f64,
    /// A stale command is held this much longer, then `actuator_loss` applies.
    pub actuator_hold_ms: f64,
    /// What the actuators do then: `hold`, `cut` or `hover` (see [`ActuatorLoss`]).
    pub actuator_loss: ActuatorLoss,
    /// `cut`: the last command is kept this much longer still before the cut (0: at once).
    pub actuator_cut_ms: f64,
    /// Deadline of a physics cycle (release to done); 0 means the period.
    pub deadline_us: u64,
}

/// Fault injection for tests and demonstrations: make one loop overrun; make one replica of a
/// hot-standby loop disagree.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(default, deny_unknown_fields)]
pub struct TestingSection {
    /// `plant`, `position`, `attitude` (`position-b`, `attitude-b`: a hot standby), or empty
    /// (off).
    pub overrun_loop: String,
    /// Busy-wait this long inside the cycle before publishing...
    pub overrun_us: u64,
    /// ...every this many cycles.
    pub overrun_every: u64,
    /// A replica of a hot-standby loop (`position`, `position-b`, `attitude`, `attitude-b`)
    /// whose output is nudged by 1e-9 (the position loop's virtual state `q`, which it then
    /// integrates on; the attitude loop's torque) from the input sample at `disagree_at_s` of
    /// simulated time on, so that the replicas disagree; empty: off.
    pub disagree_replica: String,
    pub disagree_at_s: f64,
}

/// How many instances of a controller run (README "Hot standby").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum Redundancy {
    /// One process.
    #[default]
    Single,
    /// Two processes computing every cycle from the same inputs, a primary and a standby
    /// (`<loop>` and `<loop>-b`); the consumer uses, per input sample, the first answer,
    /// preferring its primary's.
    HotStandby,
}

/// Which loops run a hot standby.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RedundancySection {
    pub attitude: Redundancy,
    pub position: Redundancy,
    /// A consumer makes the other replica its primary once it has answered first every input
    /// sample for this long (ms, and at least three samples; the primary's answers late or missing).
    /// Until then the other's answers are used all the same, each one first: this only says
    /// which replica is preferred when both answers are there at once.
    pub switch_after_ms: f64,
}

impl Default for RedundancySection {
    fn default() -> Self {
        Self {
            attitude: Redundancy::Single,
            position: Redundancy::Single,
            switch_after_ms: 20.0,
        }
    }
}

impl RedundancySection {
    /// Whether loop `name` (`position`, `attitude`) runs a hot standby.
    pub fn hot_standby(&self, name: &str) -> bool {
        match loop_of(name) {
            "position" => self.position == Redundancy::HotStandby,
            "attitude" => self.attitude == Redundancy::HotStandby,
            _ => false,
        }
    }

    /// How many replicas loop `name` runs (1 or 2).
    pub fn replicas(&self, name: &str) -> usize {
        if self.hot_standby(name) { 2 } else { 1 }
    }
}

/// The loop a process runs: `attitude` for `attitude` and its hot standby `attitude-b`.
pub fn loop_of(process: &str) -> &str {
    process.strip_suffix("-b").unwrap_or(process)
}

/// The replica a process is (0 for `attitude`, 1 for its hot standby `attitude-b`).
pub fn replica_of(process: &str) -> u64 {
    u64::from(process.ends_with("-b"))
}

/// The process name of replica `replica` of loop `name`.
pub fn replica_name(name: &str, replica: u64) -> String {
    if replica == 0 {
        name.to_string()
    } else {
        format!("{name}-b")
    }
}

/// How a lockstep process waits for the sample it needs (README "The lockstep handoff").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Handoff {
    /// Poll the subscriber for up to `poll_us`, then block on the topic's event; no polling
    /// where a process the answer needs shares the waiting process's core.
    Poll,
    /// Block on the topic's event at once (an iceoryx2 notification: a Unix datagram and a
    /// sleeping process waking up).
    Block,
}

/// The lockstep handoff between the processes (`--mode lockstep` only).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LockstepSection {
    pub handoff: Handoff,
    /// `handoff = "poll"`: how long a wait polls before it blocks (µs).
    pub poll_us: u64,
}

impl Default for LockstepSection {
    fn default() -> Self {
        Self {
            handoff: Handoff::Poll,
            poll_us: 50,
        }
    }
}

/// What the supervisor does when a process dies.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SupervisorSection {
    /// Restart a process that died.
    pub restart: bool,
    /// Wait this long after cleaning the dead node before restarting.
    pub restart_backoff_ms: f64,
    /// At most this many restarts within `restart_window_s`; one more stops
    /// the run with an error.
    pub max_restarts: u32,
    pub restart_window_s: f64,
    /// The watchdog: a process whose heartbeat has not advanced for this long (after its first
    /// beat) is hung, SIGKILLed and restarted like a crashed one. A slow loop still beats every
    /// cycle and a waiting one every wait slice, so only a loop making no progress at all for
    /// this long is killed.
    pub plant_hang_timeout_ms: f64,
    pub position_hang_timeout_ms: f64,
    pub attitude_hang_timeout_ms: f64,
}

/// What the supervisor's recorder writes into the run directory besides the CSVs.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RecorderSection {
    /// `flight.mcap`, the MCAP flight log (for Foxglove and PlotJuggler); on by default.
    pub mcap: bool,
    /// Lockstep only: the recorder holds the flight's samples in memory, up to this many MiB,
    /// and writes its files after the flight, so that formatting takes no CPU from the
    /// processes that wait for each other; past the bound it writes what it holds and streams
    /// the rest. 0 streams from the start, as in real time.
    pub lockstep_buffer_mb: u64,
    /// The pause between two drains of the recorder's queues (ms). Its queues hold 2 s of
    /// every topic, so a drain at least every second loses nothing; a longer pause costs less
    /// CPU and a live view (`uav-stack top`, the status line) that lags more.
    pub drain_ms: u64,
}

/// The largest `lockstep_buffer_mb`: 1 TiB, far above any machine's memory, so that the bound
/// in bytes cannot overflow.
pub const MAX_LOCKSTEP_BUFFER_MB: u64 = 1 << 20;

impl RecorderSection {
    /// The lockstep bound in bytes (0: stream).
    pub fn lockstep_buffer_bytes(&self) -> u64 {
        self.lockstep_buffer_mb << 20
    }
}

impl Default for RecorderSection {
    fn default() -> Self {
        Self {
            mcap: true,
            lockstep_buffer_mb: 256,
            drain_ms: 2,
        }
    }
}

/// What the report after the flight draws into the run directory besides `summary.json`,
/// `latency.md` and the CSVs it derives.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ReportSection {
    /// The charts (the latency histograms, the flight, the deviation from the nominal: PNG and
    /// SVG); on by default. Off, a run that is read by a program (a sweep point, a certify
    /// point) saves the time drawing takes (`speed`'s lean case measures it).
    pub plots: bool,
}

impl Default for ReportSection {
    fn default() -> Self {
        Self { plots: true }
    }
}

/// What the end-of-run verdict judges a flight by (`summary.json` `verdict`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct VerdictSection {
    /// The flight converged if its final position error (from the set point) is below this.
    pub converged_within_m: f64,
    /// A loop that misses more than this share of its releases (in %) fails the run (exit
    /// status 1, after the report is written). 100, the default, is no budget: a noisy host
    /// is not the stack's fault, and the verdict shows the misses anyway.
    pub deadline_miss_budget_percent: f64,
}

impl VerdictSection {
    /// The budget, if one is set (below 100 %).
    pub fn deadline_miss_budget(&self) -> Option<f64> {
        (self.deadline_miss_budget_percent < 100.0).then_some(self.deadline_miss_budget_percent)
    }
}

impl Default for VerdictSection {
    fn default() -> Self {
        Self {
            converged_within_m: 0.05,
            deadline_miss_budget_percent: 100.0,
        }
    }
}

impl SupervisorSection {
    /// The hang timeout of process `name` (`plant`, `position`, `attitude`), in ms.
    pub fn hang_timeout_ms(&self, name: &str) -> f64 {
        match loop_of(name) {
            "plant" => self.plant_hang_timeout_ms,
            "position" => self.position_hang_timeout_ms,
            _ => self.attitude_hang_timeout_ms,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct InitialSection {
    pub position_m: [f64; 3],
    pub velocity_m_s: [f64; 3],
    /// Row-major, body to inertial.
    pub rotation: [[f64; 3]; 3],
    pub omega_rad_s: [f64; 3],
}

/// Which core each process is pinned to.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CoresSection {
    pub plant: usize,
    pub position: usize,
    pub attitude: usize,
    /// The hot standbys (`[redundancy]`): by default each on the other core than its primary,
    /// so that one core's stall never silences both.
    pub position_standby: usize,
    pub attitude_standby: usize,
}

impl CoresSection {
    /// The core of process `name` (`plant`, `position`, `attitude`, `position-b`,
    /// `attitude-b`).
    pub fn of(&self, name: &str) -> usize {
        match name {
            "plant" => self.plant,
            "position" => self.position,
            "position-b" => self.position_standby,
            "attitude-b" => self.attitude_standby,
            _ => self.attitude,
        }
    }
}

/// Real-time set-up of every process; each step is a switch, and a step the
/// system refuses is logged in one line and the run goes on.
/// The order of the processes' `SCHED_FIFO` priorities.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PriorityOrder {
    /// The faster loop higher (rate-monotonic scheduling): `fifo_priority` for the fastest,
    /// one less for each slower rate (the plant at 4 kHz above the attitude loop at 1 kHz
    /// above the position loop at 50 Hz, by default), so the 50 Hz loop sharing a core with
    /// the plant never delays a physics step.
    RateMonotonic,
    /// Every process at `fifo_priority`: on a shared core they run in turn (FIFO among equals).
    Equal,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RealtimeSection {
    pub pin_cores: bool,
    pub mlockall: bool,
    /// `SCHED_FIFO` priority (1-99) of the fastest loop; 0 leaves the normal scheduler.
    pub fifo_priority: u32,
    /// How the three processes' priorities follow from `fifo_priority`.
    pub priority_order: PriorityOrder,
    /// `PR_SET_TIMERSLACK` in ns; 0 leaves the default.
    pub timer_slack_ns: u64,
    /// Sleep until this long before each release, then spin.
    pub spin_us: u64,
    /// How often each process brings its statistics and latency files up to date (a writer
    /// thread, off the loop): a killed process loses at most about this much of its figures.
    pub stats_interval_ms: u64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(default, deny_unknown_fields)]
pub struct Config {
    pub vehicle: VehicleSection,
    pub position: PositionSection,
    pub attitude: AttitudeSection,
    pub analysis: AnalysisSection,
    pub plant: PlantSection,
    pub initial: InitialSection,
    pub cores: CoresSection,
    pub realtime: RealtimeSection,
    pub supervisor: SupervisorSection,
    pub recorder: RecorderSection,
    pub report: ReportSection,
    pub verdict: VerdictSection,
    pub testing: TestingSection,
    pub redundancy: RedundancySection,
    pub lockstep: LockstepSection,
    pub mission: MissionSection,
    pub wind: WindSection,
    pub sensors: SensorsSection,
    pub actuators: ActuatorsSection,
    pub ground: GroundSection,
}

// Defaults: reference case 1 (tests/reference/case1.toml), physics 4 kHz,
// IMU and attitude loop 1 kHz, camera and position loop 50 Hz.
impl Default for VehicleSection {
    fn default() -> Self {
        Self {
            mass_kg: 1.0,
            gravity_m_s2: 9.81,
            inertia_kg_m2: [0.0082, 0.0082, 0.0148],
        }
    }
}
impl Default for PositionSection {
    fn default() -> Self {
        Self {
            kx: 1.0,
            kv: 1.0,
            k1: 1.0,
            yaw_rad: 0.0,
            rate_hz: 50,
            trigger: Trigger::Timer,
            phase_us: 400,
            camera_timeout_ms: 100.0,
            resume_max_age_ms: 1000.0,
            deadline_us: 0,
        }
    }
}
impl Default for AttitudeSection {
    fn default() -> Self {
        Self {
            l: 10.0,
            l1: 5.0,
            l2: 10.0,
            eps: 0.1,
            rate_hz: 1000,
            trigger: Trigger::Timer,
            phase_us: 150,
            imu_timeout_ms: 5.0,
            setpoint_timeout_ms: 60.0,
            land_after_ms: 2000.0,
            descent_thrust_fraction: 0.9,
            descent_speed_m_s: 0.5,
            deadline_us: 0,
        }
    }
}
impl Default for AnalysisSection {
    fn default() -> Self {
        Self {
            eta: 0.5,
            eps_g: 0.5,
        }
    }
}
impl Default for PlantSection {
    fn default() -> Self {
        Self {
            physics_hz: 4000,
            imu_hz: 1000,
            camera_hz: 50,
            truth_hz: 200,
            actuator_timeout_ms: 5.0,
            actuator_hold_ms: 20.0,
            actuator_loss: ActuatorLoss::Hover,
            actuator_cut_ms: 0.0,
            deadline_us: 0,
        }
    }
}
impl Default for SupervisorSection {
    fn default() -> Self {
        Self {
            restart: true,
            restart_backoff_ms: 20.0,
            max_restarts: 5,
            restart_window_s: 10.0,
            plant_hang_timeout_ms: 200.0,
            position_hang_timeout_ms: 200.0,
            attitude_hang_timeout_ms: 200.0,
        }
    }
}
impl Default for InitialSection {
    fn default() -> Self {
        Self {
            position_m: [1.0, -1.0, 0.5],
            velocity_m_s: [0.0; 3],
            rotation: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            omega_rad_s: [0.0; 3],
        }
    }
}
impl Default for CoresSection {
    fn default() -> Self {
        Self {
            plant: 0,
            position: 0,
            attitude: 1,
            position_standby: 1,
            attitude_standby: 0,
        }
    }
}
impl Default for RealtimeSection {
    fn default() -> Self {
        Self {
            pin_cores: true,
            mlockall: true,
            fifo_priority: 50,
            priority_order: PriorityOrder::RateMonotonic,
            timer_slack_ns: 1,
            spin_us: 0,
            stats_interval_ms: 1000,
        }
    }
}

/// Names a TOML value's type as the error messages say it.
fn type_name(v: &toml::Value) -> &'static str {
    match v {
        toml::Value::String(_) => "a string",
        toml::Value::Integer(_) => "an integer",
        toml::Value::Float(_) => "a number",
        toml::Value::Boolean(_) => "a boolean",
        toml::Value::Datetime(_) => "a date",
        toml::Value::Array(_) => "an array",
        toml::Value::Table(_) => "a table",
    }
}

/// Checks `given` against the shape of `schema` (a default value): same
/// keys, same types (an integer is accepted where a number is expected),
/// same array lengths.
fn check_shape(key: &str, given: &toml::Value, schema: &toml::Value) -> Result<(), ConfigError> {
    use toml::Value as V;
    match (given, schema) {
        // The one list of any length: each waypoint is four numbers.
        (V::Array(g), V::Array(s)) if s.is_empty() && key == "mission.waypoints" => {
            let row = V::Array(vec![V::Float(0.0); 4]);
            for (i, w) in g.iter().enumerate() {
                check_shape(&format!("{key}[{i}]"), w, &row)?;
            }
            Ok(())
        }
        (V::Table(g), V::Table(s)) => {
            for (k, v) in g {
                let sub = if key.is_empty() {
                    k.clone()
                } else {
                    format!("{key}.{k}")
                };
                match s.get(k) {
                    Some(sv) => check_shape(&sub, v, sv)?,
                    None => {
                        let known: Vec<&str> = s.keys().map(String::as_str).collect();
                        return Err(ConfigError::new(
                            sub,
                            "",
                            format!("unknown key (known here: {})", known.join(", ")),
                        ));
                    }
                }
            }
            Ok(())
        }
        (V::Array(g), V::Array(s)) => {
            if g.len() != s.len() {
                return Err(ConfigError::new(
                    key,
                    given,
                    format!("must be an array of {} elements", s.len()),
                ));
            }
            for (i, (gv, sv)) in g.iter().zip(s).enumerate() {
                check_shape(&format!("{key}[{i}]"), gv, sv)?;
            }
            Ok(())
        }
        (V::Integer(_), V::Float(_)) => Ok(()),
        (V::Integer(i), V::Integer(_)) if *i < 0 => Err(ConfigError::new(
            key,
            given,
            "must be a non-negative integer",
        )),
        (g, s) if std::mem::discriminant(g) == std::mem::discriminant(s) => Ok(()),
        (g, s) => Err(ConfigError::new(
            key,
            g,
            format!("must be {}, not {}", type_name(s), type_name(g)),
        )),
    }
}

/// The dotted key written on the line that holds byte `at` of `text`
/// (`section.key`), for error messages.
fn key_at(text: &str, at: usize) -> String {
    let line_start = text[..at].rfind('\n').map_or(0, |i| i + 1);
    let line = text[line_start..].lines().next().unwrap_or("");
    let key = line.split('=').next().unwrap_or("").trim();
    let section = text[..line_start]
        .lines()
        .rev()
        .find_map(|l| l.trim().strip_prefix('[')?.strip_suffix(']'))
        .map(str::trim);
    match section {
        Some(sec) => format!("{sec}.{key}"),
        None => key.to_string(),
    }
}

/// The default phase of a loop at `rate_hz`: the nominal phase, or 15 % of the period if that
/// is shorter (the defaults at the default rates are their nominal values).
fn phase_for_rate(nominal_us: u64, rate_hz: u32) -> u64 {
    if rate_hz == 0 {
        return nominal_us;
    }
    nominal_us.min(150_000 / u64::from(rate_hz))
}

impl Config {
    /// Parses TOML text and checks every rule.
    pub fn from_toml(text: &str) -> Result<Config, ConfigError> {
        let table: toml::Table = text.parse().map_err(|e: toml::de::Error| {
            let line = e
                .span()
                .map(|s| text[..s.start].lines().count().max(1))
                .unwrap_or(0);
            ConfigError::new(
                format!("line {line}"),
                "",
                format!("malformed TOML: {}", e.message()),
            )
        })?;
        let schema = toml::Value::try_from(Config::default()).expect("defaults serialise");
        let phase_given = |section: &str| {
            table
                .get(section)
                .and_then(|s| s.as_table())
                .is_some_and(|s| s.contains_key("phase_us"))
        };
        let (position_phase_given, attitude_phase_given) =
            (phase_given("position"), phase_given("attitude"));
        // A scenario section written in the file is on unless it says `enabled = false`.
        let switched_on: Vec<&str> = scenario::SWITCHED
            .into_iter()
            .filter(|section| {
                table
                    .get(*section)
                    .and_then(|s| s.as_table())
                    .is_some_and(|s| !s.contains_key("enabled"))
            })
            .collect();
        let given = toml::Value::Table(table);
        check_shape("", &given, &schema)?;
        let config = Config::deserialize(given).map_err(|e| {
            // The shapes matched, so this is a value serde refused (an
            // unknown enum variant): find its key from the parser's span.
            let spanned = toml::from_str::<Config>(text).err();
            let at = spanned.as_ref().and_then(|e| e.span()).map(|s| s.start);
            let key = at.map_or_else(|| "config".to_string(), |at| key_at(text, at));
            let message = spanned.map_or(e.to_string(), |e| e.message().to_string());
            ConfigError::new(key, "", message.replace('\n', " "))
        })?;
        let mut config = config;
        // A phase the user did not write follows the loop's rate, so that a configuration
        // that changes only rates stays valid.
        let defaults = Config::default();
        if !position_phase_given {
            config.position.phase_us =
                phase_for_rate(defaults.position.phase_us, config.position.rate_hz);
        }
        if !attitude_phase_given {
            config.attitude.phase_us =
                phase_for_rate(defaults.attitude.phase_us, config.attitude.rate_hz);
        }
        for section in switched_on {
            match section {
                "wind" => config.wind.enabled = true,
                "sensors" => config.sensors.enabled = true,
                "actuators" => config.actuators.enabled = true,
                _ => config.ground.enabled = true,
            }
        }
        config.validate()?;
        Ok(config)
    }

    /// Reads and checks a file; `None` gives the defaults.
    pub fn load(path: Option<&Path>) -> Result<Config, ConfigError> {
        match path {
            None => Ok(Config::default()),
            Some(p) => {
                let text = std::fs::read_to_string(p).map_err(|e| {
                    ConfigError::new(p.display().to_string(), "", format!("cannot read: {e}"))
                })?;
                Config::from_toml(&text)
            }
        }
    }

    /// The effective configuration as TOML.
    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("config serialises")
    }

    /// Every rule, in a fixed order; the first violation is returned.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let positive = |key: &str, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(ConfigError::new(key, v, "must be a finite number > 0"))
            }
        };
        let finite = |key: &str, v: f64| {
            if v.is_finite() {
                Ok(())
            } else {
                Err(ConfigError::new(key, v, "must be finite"))
            }
        };
        let rate = |key: &str, v: u32| {
            if v > 0 {
                Ok(())
            } else {
                Err(ConfigError::new(key, v, "must be > 0"))
            }
        };
        let v = &self.vehicle;
        positive("vehicle.mass_kg", v.mass_kg)?;
        positive("vehicle.gravity_m_s2", v.gravity_m_s2)?;
        for (i, x) in v.inertia_kg_m2.iter().enumerate() {
            positive(&format!("vehicle.inertia_kg_m2[{i}]"), *x)?;
        }
        let p = &self.position;
        positive("position.kx", p.kx)?;
        positive("position.kv", p.kv)?;
        positive("position.k1", p.k1)?;
        finite("position.yaw_rad", p.yaw_rad)?;
        rate("position.rate_hz", p.rate_hz)?;
        let a = &self.attitude;
        positive("attitude.l", a.l)?;
        positive("attitude.l1", a.l1)?;
        positive("attitude.l2", a.l2)?;
        positive("attitude.eps", a.eps)?;
        rate("attitude.rate_hz", a.rate_hz)?;
        let an = &self.analysis;
        if !(an.eta > 0.0 && an.eta < 4.0) {
            return Err(ConfigError::new(
                "analysis.eta",
                an.eta,
                "must satisfy 0 < eta < 4",
            ));
        }
        let mg = v.mass_kg * v.gravity_m_s2;
        if !(an.eps_g > 0.0 && an.eps_g < mg) {
            return Err(ConfigError::new(
                "analysis.eps_g",
                an.eps_g,
                format!("must satisfy 0 < eps_g < m g = {mg}"),
            ));
        }
        let pl = &self.plant;
        rate("plant.physics_hz", pl.physics_hz)?;
        for (key, hz) in [
            ("plant.imu_hz", pl.imu_hz),
            ("plant.camera_hz", pl.camera_hz),
            ("plant.truth_hz", pl.truth_hz),
            ("position.rate_hz", p.rate_hz),
            ("attitude.rate_hz", a.rate_hz),
        ] {
            rate(key, hz)?;
            if !pl.physics_hz.is_multiple_of(hz) {
                return Err(ConfigError::new(
                    key,
                    hz,
                    format!(
                        "must divide plant.physics_hz = {} (every event falls on a physics step)",
                        pl.physics_hz
                    ),
                ));
            }
        }
        if a.rate_hz <= p.rate_hz {
            return Err(ConfigError::new(
                "attitude.rate_hz",
                a.rate_hz,
                format!(
                    "must be greater than position.rate_hz = {} (the attitude loop is the fast one)",
                    p.rate_hz
                ),
            ));
        }
        let i = &self.initial;
        for (name, arr) in [
            ("initial.position_m", i.position_m),
            ("initial.velocity_m_s", i.velocity_m_s),
            ("initial.omega_rad_s", i.omega_rad_s),
        ] {
            for (k, x) in arr.iter().enumerate() {
                finite(&format!("{name}[{k}]"), *x)?;
            }
        }
        let r = self.initial_rotation();
        let shown = format!("{:?}", i.rotation);
        if r.iter().any(|x| !x.is_finite()) {
            return Err(ConfigError::new(
                "initial.rotation",
                shown,
                "must be finite",
            ));
        }
        let ortho = (r.transpose() * r - Matrix3::identity()).abs().max();
        if ortho > 1e-9 {
            return Err(ConfigError::new(
                "initial.rotation",
                shown,
                format!("must be orthonormal (|R^T R - I| = {ortho:.3e} > 1e-9)"),
            ));
        }
        if r.determinant() < 0.0 {
            return Err(ConfigError::new(
                "initial.rotation",
                shown,
                "must have determinant +1 (a rotation, not a reflection)",
            ));
        }
        for (key, ms) in [
            ("position.camera_timeout_ms", p.camera_timeout_ms),
            ("position.resume_max_age_ms", p.resume_max_age_ms),
            ("attitude.imu_timeout_ms", a.imu_timeout_ms),
            ("attitude.setpoint_timeout_ms", a.setpoint_timeout_ms),
            ("plant.actuator_timeout_ms", pl.actuator_timeout_ms),
            (
                "supervisor.restart_window_s",
                self.supervisor.restart_window_s,
            ),
        ] {
            positive(key, ms)?;
        }
        positive(
            "verdict.converged_within_m",
            self.verdict.converged_within_m,
        )?;
        let every = self.realtime.stats_interval_ms;
        if !(100..=3_600_000).contains(&every) {
            return Err(ConfigError::new(
                "realtime.stats_interval_ms",
                every,
                "must be from 100 (ms) to 3600000 (an hour)",
            ));
        }
        let b = self.verdict.deadline_miss_budget_percent;
        if !(b.is_finite() && (0.0..=100.0).contains(&b)) {
            return Err(ConfigError::new(
                "verdict.deadline_miss_budget_percent",
                b,
                "must be a percentage from 0 to 100",
            ));
        }
        for (key, ms) in [
            ("plant.actuator_hold_ms", pl.actuator_hold_ms),
            ("plant.actuator_cut_ms", pl.actuator_cut_ms),
            ("attitude.land_after_ms", a.land_after_ms),
            (
                "supervisor.restart_backoff_ms",
                self.supervisor.restart_backoff_ms,
            ),
        ] {
            if !(ms.is_finite() && ms >= 0.0) {
                return Err(ConfigError::new(key, ms, "must be a finite number >= 0"));
            }
        }
        // A live loop beats at least once per period and once per wait slice: a timeout of
        // twice the longer of them can never take a live loop for a hung one.
        let slice_ms = uav_runtime::heartbeat::BEAT_SLICE.as_secs_f64() * 1e3;
        for (name, hz) in [
            ("plant", pl.physics_hz),
            ("position", p.rate_hz),
            ("attitude", a.rate_hz),
        ] {
            let key = format!("supervisor.{name}_hang_timeout_ms");
            let ms = self.supervisor.hang_timeout_ms(name);
            positive(&key, ms)?;
            let period_ms = 1e3 / f64::from(hz);
            let min_ms = 2.0 * period_ms.max(slice_ms);
            if ms < min_ms {
                return Err(ConfigError::new(
                    &key,
                    ms,
                    format!(
                        "must be >= {min_ms} ms: twice the longest a live {name} loop goes \
                         without a heartbeat (its period, {period_ms} ms, or the wait slice, \
                         {slice_ms} ms)"
                    ),
                ));
            }
        }
        let f = a.descent_thrust_fraction;
        if !(f > 0.0 && f < 1.0) {
            return Err(ConfigError::new(
                "attitude.descent_thrust_fraction",
                f,
                "must satisfy 0 < f < 1 (a fraction of the hover thrust m g: below 1 to descend)",
            ));
        }
        positive("attitude.descent_speed_m_s", a.descent_speed_m_s)?;
        let t = &self.testing;
        let loops = [
            "",
            "plant",
            "position",
            "attitude",
            "position-b",
            "attitude-b",
        ];
        if !loops.contains(&t.overrun_loop.as_str()) {
            return Err(ConfigError::new(
                "testing.overrun_loop",
                format!("{:?}", t.overrun_loop),
                "must be \"plant\", \"position\", \"attitude\", \"position-b\", \"attitude-b\" \
                 or empty (off)",
            ));
        }
        let r = &self.redundancy;
        for (key, name) in [
            ("testing.overrun_loop", &t.overrun_loop),
            ("testing.disagree_replica", &t.disagree_replica),
        ] {
            if name.ends_with("-b") && !r.hot_standby(name) {
                return Err(ConfigError::new(
                    key,
                    format!("{name:?}"),
                    format!(
                        "names a hot standby: needs redundancy.{} = \"hot-standby\"",
                        loop_of(name)
                    ),
                ));
            }
        }
        if !t.disagree_replica.is_empty() {
            if !["position", "attitude", "position-b", "attitude-b"]
                .contains(&t.disagree_replica.as_str())
                || !r.hot_standby(&t.disagree_replica)
            {
                return Err(ConfigError::new(
                    "testing.disagree_replica",
                    format!("{:?}", t.disagree_replica),
                    "must be a replica of a hot-standby loop (position, position-b, attitude, attitude-b) or empty (off)",
                ));
            }
            if !(t.disagree_at_s.is_finite() && t.disagree_at_s >= 0.0) {
                return Err(ConfigError::new(
                    "testing.disagree_at_s",
                    t.disagree_at_s,
                    "must be a number of seconds >= 0",
                ));
            }
        }
        if !(r.switch_after_ms.is_finite() && r.switch_after_ms > 0.0) {
            return Err(ConfigError::new(
                "redundancy.switch_after_ms",
                r.switch_after_ms,
                "must be a number of ms > 0",
            ));
        }
        if !t.overrun_loop.is_empty() && t.overrun_every == 0 {
            return Err(ConfigError::new(
                "testing.overrun_every",
                0,
                "must be >= 1 when testing.overrun_loop is set",
            ));
        }
        if self.supervisor.restart && self.supervisor.max_restarts == 0 {
            return Err(ConfigError::new(
                "supervisor.max_restarts",
                0,
                "must be >= 1 when supervisor.restart is on",
            ));
        }
        let cores = uav_runtime::rt::online_cores();
        for (key, c) in [
            ("cores.plant", self.cores.plant),
            ("cores.position", self.cores.position),
            ("cores.attitude", self.cores.attitude),
            ("cores.position_standby", self.cores.position_standby),
            ("cores.attitude_standby", self.cores.attitude_standby),
        ] {
            if self.realtime.pin_cores && c >= cores {
                return Err(ConfigError::new(
                    key,
                    c,
                    format!("must be a core of this machine (0..{cores})"),
                ));
            }
        }
        for (key, phase_us, hz) in [
            ("position.phase_us", p.phase_us, p.rate_hz),
            ("attitude.phase_us", a.phase_us, a.rate_hz),
        ] {
            if u128::from(phase_us) * u128::from(hz) >= 1_000_000 {
                let rate_key = key.replace("phase_us", "rate_hz");
                return Err(ConfigError::new(
                    key,
                    phase_us,
                    format!(
                        "must be shorter than the loop's period ({} us at `{rate_key}` = {hz}); \
                         leave it out to get 15 % of the period",
                        1_000_000 / u64::from(hz.max(1))
                    ),
                ));
            }
        }
        if self.realtime.fifo_priority > 99 {
            return Err(ConfigError::new(
                "realtime.fifo_priority",
                self.realtime.fifo_priority,
                "must be 0 (off) or 1..99",
            ));
        }
        if self.realtime.fifo_priority > 0
            && ["plant", "position", "attitude"]
                .iter()
                .any(|p| self.fifo_priority_of(p) == 0)
        {
            return Err(ConfigError::new(
                "realtime.fifo_priority",
                self.realtime.fifo_priority,
                "must be at least 3 with priority_order = \"rate-monotonic\" (the slowest of \
                 three rates gets fifo_priority - 2), or 0 (off)",
            ));
        }
        let held = self.recorder.lockstep_buffer_mb;
        if held > MAX_LOCKSTEP_BUFFER_MB {
            return Err(ConfigError::new(
                "recorder.lockstep_buffer_mb",
                held,
                format!("must be at most {MAX_LOCKSTEP_BUFFER_MB} (MiB, 1 TiB); 0 streams"),
            ));
        }
        let drain = self.recorder.drain_ms;
        if !(1..=1000).contains(&drain) {
            return Err(ConfigError::new(
                "recorder.drain_ms",
                drain,
                "must be from 1 to 1000 (ms: the recorder's queues hold 2 s of every topic)",
            ));
        }
        let poll = self.lockstep.poll_us;
        if self.lockstep.handoff == Handoff::Poll && !(1..=1000).contains(&poll) {
            return Err(ConfigError::new(
                "lockstep.poll_us",
                poll,
                "must be from 1 to 1000 (us) with handoff = \"poll\" (a wait blocks after it)",
            ));
        }
        if u128::from(self.realtime.spin_us) * 1000 * u128::from(a.rate_hz) >= 1_000_000_000 {
            return Err(ConfigError::new(
                "realtime.spin_us",
                self.realtime.spin_us,
                "must be shorter than the attitude period",
            ));
        }
        self.validate_scenario()
    }

    /// The extra rules of lockstep mode: every controller tick is a tick of
    /// the sensor it reads, and every position tick an attitude tick, so that
    /// the plant knows which answers to wait for.
    pub fn validate_lockstep(&self) -> Result<(), ConfigError> {
        let (p, a, pl) = (&self.position, &self.attitude, &self.plant);
        let rule = |key: &str, hz: u32, of: &str, of_hz: u32| {
            if of_hz.is_multiple_of(hz) {
                Ok(())
            } else {
                Err(ConfigError::new(
                    key,
                    hz,
                    format!("must divide {of} = {of_hz} in lockstep mode"),
                ))
            }
        };
        rule(
            "position.rate_hz",
            p.rate_hz,
            "plant.camera_hz",
            pl.camera_hz,
        )?;
        rule("attitude.rate_hz", a.rate_hz, "plant.imu_hz", pl.imu_hz)?;
        rule("position.rate_hz", p.rate_hz, "attitude.rate_hz", a.rate_hz)
    }

    /// Deadline of a loop in ns: its `deadline_us`, or its period.
    pub fn deadline_ns(&self, name: &str) -> u64 {
        let (us, hz) = match loop_of(name) {
            "plant" => (self.plant.deadline_us, self.plant.physics_hz),
            "position" => (self.position.deadline_us, self.position.rate_hz),
            _ => (self.attitude.deadline_us, self.attitude.rate_hz),
        };
        if us > 0 {
            us * 1000
        } else {
            1_000_000_000 / u64::from(hz)
        }
    }

    /// The loop rate of process `name` (Hz): the physics rate for the plant.
    pub fn rate_hz(&self, name: &str) -> u32 {
        match loop_of(name) {
            "plant" => self.plant.physics_hz,
            "position" => self.position.rate_hz,
            _ => self.attitude.rate_hz,
        }
    }

    /// The `SCHED_FIFO` priority of process `name` (0: the normal scheduler): `fifo_priority`
    /// less, rate-monotonically, the number of distinct faster rates.
    pub fn fifo_priority_of(&self, name: &str) -> u32 {
        let rt = &self.realtime;
        if rt.fifo_priority == 0 || rt.priority_order == PriorityOrder::Equal {
            return rt.fifo_priority;
        }
        let mine = self.rate_hz(name);
        let faster: std::collections::BTreeSet<u32> = ["plant", "position", "attitude"]
            .iter()
            .map(|p| self.rate_hz(p))
            .filter(|hz| *hz > mine)
            .collect();
        rt.fifo_priority.saturating_sub(faster.len() as u32)
    }

    /// The test overrun of loop `name`: `(busy-wait ns, every n cycles)`.
    pub fn overrun(&self, name: &str) -> Option<(u64, u64)> {
        let t = &self.testing;
        (t.overrun_loop == name && t.overrun_us > 0)
            .then_some((t.overrun_us * 1000, t.overrun_every))
    }

    pub fn vehicle(&self) -> Vehicle {
        Vehicle {
            mass_kg: self.vehicle.mass_kg,
            gravity_m_s2: self.vehicle.gravity_m_s2,
            inertia_kg_m2: Vector3::from(self.vehicle.inertia_kg_m2),
        }
    }

    pub fn position_gains(&self) -> PositionGains {
        PositionGains {
            kx: self.position.kx,
            kv: self.position.kv,
            k1: self.position.k1,
            yaw_rad: self.position.yaw_rad,
        }
    }

    pub fn attitude_gains(&self) -> AttitudeGains {
        AttitudeGains {
            l: self.attitude.l,
            l1: self.attitude.l1,
            l2: self.attitude.l2,
            eps: self.attitude.eps,
        }
    }

    pub fn analysis_params(&self) -> AnalysisParams {
        AnalysisParams {
            eta: self.analysis.eta,
            eps_g: self.analysis.eps_g,
        }
    }

    /// Writes only what a program reads after the run (`summary.json` and the CSVs): no MCAP
    /// log and no charts. certify's lockstep points fly so, and `speed`'s lean case measures it.
    pub fn set_lean_output(&mut self) {
        self.recorder.mcap = false;
        self.report.plots = false;
    }

    pub fn rates(&self) -> Rates {
        Rates {
            physics_hz: self.plant.physics_hz,
            imu_hz: self.plant.imu_hz,
            camera_hz: self.plant.camera_hz,
            position_hz: self.position.rate_hz,
            attitude_hz: self.attitude.rate_hz,
            log_hz: self.plant.truth_hz,
        }
    }

    pub fn initial_rotation(&self) -> Matrix3<f64> {
        let r = &self.initial.rotation;
        Matrix3::from_fn(|i, j| r[i][j])
    }

    pub fn initial_state(&self) -> RigidBodyState {
        RigidBodyState {
            pos_m: Vector3::from(self.initial.position_m),
            vel_m_s: Vector3::from(self.initial.velocity_m_s),
            r: self.initial_rotation(),
            omega_rad_s: Vector3::from(self.initial.omega_rad_s),
        }
    }

    pub fn sim_setup(&self) -> SimSetup {
        SimSetup {
            vehicle: self.vehicle(),
            position: self.position_gains(),
            attitude: self.attitude_gains(),
            rates: self.rates(),
            initial: self.initial_state(),
            scenario: self.scenario(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_hang_timeout_must_exceed_twice_the_longest_gap_between_beats_and_the_error_names_it() {
        let c = Config::default();
        assert_eq!(c.supervisor.hang_timeout_ms("attitude"), 200.0);
        c.validate().unwrap();
        for (text, key) in [
            (
                "position_hang_timeout_ms = 0",
                "supervisor.position_hang_timeout_ms",
            ),
            (
                "plant_hang_timeout_ms = nan",
                "supervisor.plant_hang_timeout_ms",
            ),
            // the position loop beats every 20 ms: 30 ms could kill a live one
            (
                "position_hang_timeout_ms = 30",
                "supervisor.position_hang_timeout_ms",
            ),
        ] {
            let e = Config::from_toml(&format!("[supervisor]\n{text}\n"))
                .and_then(|c| c.validate().map(|_| c))
                .unwrap_err()
                .to_string();
            assert!(e.contains(key), "{text}: {e}");
        }
        let ok = Config::from_toml("[supervisor]\nattitude_hang_timeout_ms = 40\n").unwrap();
        ok.validate().unwrap();
    }

    #[test]
    fn the_mcap_log_is_on_by_default_and_a_switch_that_is_not_a_boolean_is_refused() {
        assert!(Config::default().recorder.mcap);
        assert!(
            !Config::from_toml("[recorder]\nmcap = false\n")
                .unwrap()
                .recorder
                .mcap
        );
        for text in ["mcap = \"no\"", "mcap = 0"] {
            let e = Config::from_toml(&format!("[recorder]\n{text}\n"))
                .unwrap_err()
                .to_string();
            assert!(
                e.contains("`recorder.mcap`") && e.contains("must be a boolean"),
                "{text}: {e}"
            );
        }
        let e = Config::from_toml("[recorder]\nmcpa = true\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("recorder.mcpa"), "{e}");
    }

    #[test]
    fn the_report_draws_its_charts_by_default_and_a_switch_that_is_not_a_boolean_is_refused() {
        assert!(Config::default().report.plots);
        let off = Config::from_toml("[report]\nplots = false\n").unwrap();
        assert!(!off.report.plots);
        assert_eq!(Config::from_toml(&off.to_toml()).unwrap(), off);
        let e = err("[report]\nplots = \"no\"\n");
        assert_eq!(e.key, "report.plots");
        assert!(e.to_string().contains("must be a boolean"), "{e}");
        assert!(
            err("[report]\nplot = false\n")
                .to_string()
                .contains("report.plot")
        );
    }

    #[test]
    fn the_lockstep_buffer_is_256_mib_by_default_and_a_bound_past_1_tib_is_refused() {
        let r = Config::default().recorder;
        assert_eq!(
            (r.lockstep_buffer_mb, r.lockstep_buffer_bytes()),
            (256, 256 << 20)
        );
        let streams = Config::from_toml("[recorder]\nlockstep_buffer_mb = 0\n").unwrap();
        assert_eq!(streams.recorder.lockstep_buffer_bytes(), 0);
        let e = Config::from_toml("[recorder]\nlockstep_buffer_mb = 1048577\n")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("`recorder.lockstep_buffer_mb` = 1048577") && e.contains("at most"),
            "{e}"
        );
        let e = Config::from_toml("[recorder]\nlockstep_buffer_mb = -1\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("`recorder.lockstep_buffer_mb`"), "{e}");
    }

    #[test]
    fn the_recorder_drains_every_2_ms_by_default_and_from_1_ms_to_1_s() {
        assert_eq!(Config::default().recorder.drain_ms, 2);
        for ms in [1, 1000] {
            let toml = format!("[recorder]\ndrain_ms = {ms}\n");
            assert_eq!(Config::from_toml(&toml).unwrap().recorder.drain_ms, ms);
        }
        for ms in [0, 1001] {
            let e = err(&format!("[recorder]\ndrain_ms = {ms}\n"));
            assert_eq!(e.key, "recorder.drain_ms", "{e}");
            assert!(e.to_string().contains("from 1 to 1000"), "{e}");
        }
    }

    #[test]
    fn an_empty_file_gives_the_defaults() {
        assert_eq!(Config::from_toml("").unwrap(), Config::default());
    }

    #[test]
    fn the_printed_config_parses_back_to_itself() {
        let c = Config::default();
        assert_eq!(Config::from_toml(&c.to_toml()).unwrap(), c);
    }

    #[test]
    fn reference_case_1_parses_with_integers_as_numbers() {
        // `$UAV_RT_REFERENCE_DIR` when the test binary runs from a copy (CI's
        // unprivileged pass), else the source tree.
        let dir = std::env::var_os("UAV_RT_REFERENCE_DIR")
            .filter(|v| !v.is_empty())
            .map_or_else(
                || Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/reference"),
                std::path::PathBuf::from,
            );
        let text = std::fs::read_to_string(dir.join("case1.toml")).unwrap();
        let c = Config::from_toml(&text).unwrap();
        assert_eq!(c.attitude.eps, 0.1);
        assert_eq!(c.vehicle.inertia_kg_m2, [0.0082, 0.0082, 0.0148]);
    }

    fn err(text: &str) -> ConfigError {
        Config::from_toml(text).unwrap_err()
    }

    #[test]
    fn each_broken_rule_names_its_key() {
        let cases = [
            ("[attitude]\nepss = 0.1", "attitude.epss"),
            ("[nonsense]\nx = 1", "nonsense"),
            ("[attitude]\neps = -0.1", "attitude.eps"),
            ("[attitude]\neps = \"small\"", "attitude.eps"),
            ("[vehicle]\nmass_kg = 0", "vehicle.mass_kg"),
            (
                "[vehicle]\ninertia_kg_m2 = [0.1, 0.0, 0.1]",
                "vehicle.inertia_kg_m2[1]",
            ),
            (
                "[vehicle]\ninertia_kg_m2 = [0.1, 0.1]",
                "vehicle.inertia_kg_m2",
            ),
            ("[position]\nkv = -1", "position.kv"),
            ("[position]\nrate_hz = 0", "position.rate_hz"),
            ("[position]\nrate_hz = 2000", "attitude.rate_hz"),
            ("[plant]\nimu_hz = 300", "plant.imu_hz"),
            ("[analysis]\neta = 4.0", "analysis.eta"),
            ("[analysis]\neps_g = 20.0", "analysis.eps_g"),
            (
                "[initial]\nrotation = [[1.0, 0.1, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]",
                "initial.rotation",
            ),
            (
                "[initial]\nrotation = [[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]",
                "initial.rotation",
            ),
            (
                "[initial]\nposition_m = [1.0, nan, 0.0]",
                "initial.position_m[1]",
            ),
            (
                "[position]\nkx = 1.0\ntrigger = \"sometimes\"",
                "position.trigger",
            ),
            (
                "[attitude]\ndescent_thrust_fraction = 1.0",
                "attitude.descent_thrust_fraction",
            ),
            (
                "[attitude]\ndescent_thrust_fraction = 0",
                "attitude.descent_thrust_fraction",
            ),
            (
                "[attitude]\ndescent_speed_m_s = 0",
                "attitude.descent_speed_m_s",
            ),
            ("[attitude]\nland_after_ms = -1", "attitude.land_after_ms"),
            ("[plant]\nactuator_cut_ms = -1", "plant.actuator_cut_ms"),
            ("[plant]\nactuator_loss = \"coast\"", "plant.actuator_loss"),
        ];
        for (text, key) in cases {
            let e = err(text);
            assert_eq!(e.key, key, "{text}: {e}");
            assert!(!e.to_string().contains('\n'));
        }
    }

    #[test]
    fn the_lockstep_handoff_polls_by_default_blocks_on_request_and_bounds_its_poll() {
        let d = Config::default().lockstep;
        assert_eq!((d.handoff, d.poll_us), (Handoff::Poll, 50));
        let c = Config::from_toml("[lockstep]\nhandoff = \"block\"\npoll_us = 0\n").unwrap();
        assert_eq!(
            c.lockstep.handoff,
            Handoff::Block,
            "poll_us is not used then"
        );
        for (text, key) in [
            ("[lockstep]\npoll_us = 0", "lockstep.poll_us"),
            ("[lockstep]\npoll_us = 1001", "lockstep.poll_us"),
            ("[lockstep]\nhandoff = \"spin\"", "lockstep.handoff"),
        ] {
            let e = err(text);
            assert_eq!(e.key, key, "{text}: {e}");
        }
        assert_eq!(
            err("[lockstep]\npoll_us = 5000").to_string(),
            "invalid config: `lockstep.poll_us` = 5000: must be from 1 to 1000 (us) with \
             handoff = \"poll\" (a wait blocks after it)"
        );
    }

    #[test]
    fn a_descent_thrust_fraction_of_one_or_more_says_the_rule() {
        let e = err("[attitude]\ndescent_thrust_fraction = 1.2");
        assert_eq!(
            e.to_string(),
            "invalid config: `attitude.descent_thrust_fraction` = 1.2: must satisfy 0 < f < 1 \
             (a fraction of the hover thrust m g: below 1 to descend)"
        );
    }

    #[test]
    fn the_actuator_loss_is_read_by_name_and_hover_by_default() {
        assert_eq!(Config::default().plant.actuator_loss, ActuatorLoss::Hover);
        for (word, loss) in [
            ("hold", ActuatorLoss::Hold),
            ("cut", ActuatorLoss::Cut),
            ("hover", ActuatorLoss::Hover),
        ] {
            let c = Config::from_toml(&format!("[plant]\nactuator_loss = \"{word}\"")).unwrap();
            assert_eq!(c.plant.actuator_loss, loss);
        }
    }

    #[test]
    fn a_configuration_that_changes_only_rates_is_valid_and_its_phases_follow() {
        let c = Config::from_toml(
            "[plant]\nphysics_hz = 20000\nimu_hz = 10000\ncamera_hz = 5000\n\
             [attitude]\nrate_hz = 10000\n[position]\nrate_hz = 5000\n",
        )
        .unwrap();
        // 15 % of the 100 us and 200 us periods
        assert_eq!(c.attitude.phase_us, 15);
        assert_eq!(c.position.phase_us, 30);
        // at the default rates, the nominal phases
        let d = Config::default();
        assert_eq!(phase_for_rate(d.position.phase_us, 50), d.position.phase_us);
        assert_eq!(
            phase_for_rate(d.attitude.phase_us, 1000),
            d.attitude.phase_us
        );
        // and the printed configuration reads back to itself
        assert_eq!(Config::from_toml(&c.to_toml()).unwrap(), c);
    }

    #[test]
    fn a_phase_written_too_long_for_its_rate_names_the_key_and_the_period() {
        let e = err("[position]\nrate_hz = 500\nphase_us = 4000\n");
        assert_eq!(e.key, "position.phase_us");
        assert!(
            e.rule
                .contains("shorter than the loop's period (2000 us at `position.rate_hz` = 500)"),
            "{e}"
        );
    }

    #[test]
    fn priorities_are_rate_monotonic_by_default_and_equal_on_request() {
        let c = Config::default();
        let of = |c: &Config| ["plant", "attitude", "position"].map(|p| c.fifo_priority_of(p));
        assert_eq!(of(&c), [50, 49, 48]);
        let equal = Config::from_toml("[realtime]\npriority_order = \"equal\"").unwrap();
        assert_eq!(of(&equal), [50, 50, 50]);
        let off = Config::from_toml("[realtime]\nfifo_priority = 0").unwrap();
        assert_eq!(of(&off), [0, 0, 0]);
        // Equal rates share a priority.
        let same = Config::from_toml("[plant]\nphysics_hz = 1000\nimu_hz = 1000\ntruth_hz = 200\n")
            .unwrap();
        assert_eq!(of(&same), [50, 50, 49]);
        let e = Config::from_toml("[realtime]\nfifo_priority = 2").unwrap_err();
        assert_eq!(e.key, "realtime.fifo_priority");
        assert!(e.rule.contains("at least 3"), "{e}");
        assert!(
            Config::from_toml("[realtime]\nfifo_priority = 2\npriority_order = \"equal\"").is_ok()
        );
    }

    #[test]
    fn malformed_toml_says_where() {
        let e = err("[attitude\neps = 1");
        assert!(e.rule.contains("malformed TOML"), "{e}");
        assert_eq!(e.key, "line 1");
    }

    #[test]
    fn the_verdict_section_names_its_rules() {
        let c = Config::default();
        assert_eq!(
            c.verdict.deadline_miss_budget(),
            None,
            "no budget by default"
        );
        let c = Config::from_toml("[verdict]\ndeadline_miss_budget_percent = 0.5").unwrap();
        assert_eq!(c.verdict.deadline_miss_budget(), Some(0.5));
        let e = err("[verdict]\ndeadline_miss_budget_percent = 101");
        assert_eq!(e.key, "verdict.deadline_miss_budget_percent");
        assert!(e.rule.contains("percentage from 0 to 100"), "{e}");
        let e = err("[verdict]\nconverged_within_m = 0");
        assert_eq!(e.key, "verdict.converged_within_m");
    }
}
