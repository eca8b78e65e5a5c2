//! Wire types and topic descriptors shared by every uav-rt process, nothing else.
//!
//! Every payload is a flat `#[repr(C)]` struct of `u64`/`f64` scalars and fixed arrays, derives
//! iceoryx2's [`ZeroCopySend`] and carries an explicit, stable `type_name`, so that the plant, the
//! two controllers, the supervisor and the tests agree on the layout no matter which crate path
//! they are built from. Units are in the field names. Times are `CLOCK_MONOTONIC` nanoseconds.
//! Matrices are row-major `[f64; 9]`.
//!
//! A topic is described once, by a type implementing [`Topic`]: its service name, its message
//! type and its QoS. The runtime's IPC layer declares every service from that descriptor only,
//! so a publisher and a subscriber can never disagree on a setting.

use core::fmt::Debug;

pub use iceoryx2::prelude::ZeroCopySend;

/// Common header of every message.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
#[type_name("uav_rt::Header")]
pub struct Header {
    /// Per-publisher sequence number, from 0 (each instance starts again at 0); a gap means
    /// lost samples.
    pub seq: u64,
    /// When this message was sent (`CLOCK_MONOTONIC` ns).
    pub publish_ns: u64,
    /// Time of the sensor sample this message was computed from (`CLOCK_MONOTONIC` ns).
    pub sample_ns: u64,
    /// The plant's physics tick index of that sensor sample (for lockstep).
    pub tick: u64,
    /// Which start of the publishing process sent it (0 for the first, one more per restart:
    /// its `--instance`), so that a reader counts each instance's sequence on its own.
    pub instance: u64,
}

/// Attitude measurement, published by the plant at the IMU rate.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("uav_rt::Imu")]
pub struct Imu {
    pub header: Header,
    /// Rotation body to inertial, row-major.
    pub r: [f64; 9],
    /// Physical body angular velocity (rad/s), body frame.
    pub omega_rad_s: [f64; 3],
}

/// Position measurement, published by the plant at the camera rate. Position only, never velocity.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("uav_rt::Camera")]
pub struct Camera {
    pub header: Header,
    /// Inertial position (m), e3 down.
    pub pos_m: [f64; 3],
}

/// Output of the position loop: desired attitude and thrust.
/// `header.sample_ns`/`tick` identify the camera sample it was computed from.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("uav_rt::AttitudeSetpoint")]
pub struct AttitudeSetpoint {
    pub header: Header,
    /// Desired rotation body to inertial, row-major.
    pub rd: [f64; 9],
    /// Thrust magnitude (N).
    pub thrust_n: f64,
    /// Virtual state `q` of the position loop (m), for the log.
    pub q_m: [f64; 3],
    /// Virtual state `w` of the position loop (m), for the log.
    pub w_m: [f64; 3],
    /// Which replica of the position loop computed it (0: `position`, 1: `position-b`, its
    /// hot standby): the attitude loop arbitrates by it.
    pub replica: u64,
}

/// Output of the attitude loop, applied by the plant.
/// `header.sample_ns`/`tick` identify the IMU sample used; `setpoint_*` the camera sample behind
/// the setpoint used.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("uav_rt::Actuator")]
pub struct Actuator {
    pub header: Header,
    /// Thrust magnitude (N), along `-R e3`.
    pub thrust_n: f64,
    /// Body torque (N m).
    pub torque_nm: [f64; 3],
    /// `sample_ns` of the camera sample behind the setpoint used.
    pub setpoint_sample_ns: u64,
    /// `tick` of the camera sample behind the setpoint used.
    pub setpoint_tick: u64,
    /// 1: computed from the attitude loop's failsafe setpoint (level hold), not from a
    /// position-loop setpoint; `setpoint_sample_ns`, `setpoint_tick`, `setpoint_seq` and
    /// `setpoint_instance` are then 0.
    pub setpoint_failsafe: u64,
    /// `seq` and `instance` of the setpoint used: which setpoint sample it was, for
    /// `uav-stack replay` (a timer-released position loop, or a restarted one, can publish
    /// several setpoints from one camera sample, so its tick alone does not say).
    pub setpoint_seq: u64,
    pub setpoint_instance: u64,
    /// Which replica of the position loop computed the setpoint used (0 for the failsafe's).
    pub setpoint_replica: u64,
    /// Which replica of the attitude loop computed it (0: `attitude`, 1: `attitude-b`, its hot
    /// standby): the plant arbitrates by it.
    pub replica: u64,
}

/// Full plant state for the flight log.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("uav_rt::Truth")]
pub struct Truth {
    pub header: Header,
    /// Simulated time (s).
    pub t_s: f64,
    /// Inertial position (m).
    pub pos_m: [f64; 3],
    /// Inertial velocity (m/s).
    pub vel_m_s: [f64; 3],
    /// Rotation body to inertial, row-major.
    pub r: [f64; 9],
    /// Physical body angular velocity (rad/s).
    pub omega_rad_s: [f64; 3],
    /// Thrust applied (N).
    pub thrust_n: f64,
    /// Torque applied (N m).
    pub torque_nm: [f64; 3],
}

/// Access to the [`Header`] of a message, so that the IPC layer can stamp `seq`, `publish_ns`
/// and `instance`, and readers can check ages.
pub trait Message: Debug + Copy + ZeroCopySend + Send + 'static {
    fn header(&self) -> &Header;
    fn header_mut(&mut self) -> &mut Header;
}

macro_rules! impl_message {
    ($($t:ty),*) => {$(
        impl Message for $t {
            fn header(&self) -> &Header { &self.header }
            fn header_mut(&mut self) -> &mut Header { &mut self.header }
        }
    )*};
}
/// Something that happened in the stack: a stale input detected, a
/// failsafe entered or left, a sample rejected, a process killed, exited,
/// restarted or resumed. Every process (and the supervisor) publishes these
/// on one topic and the recorder writes them to `events.csv`.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("uav_rt::Event")]
pub struct Event {
    /// `sample_ns` is when it happened; `tick` the physics tick if known.
    pub header: Header,
    /// One of the [`event`] kinds.
    pub kind: u32,
    /// The process that reports it ([`event::SOURCE_PLANT`] ...).
    pub source: u32,
    /// What it is about: an input ([`event::INPUT_IMU`] ...) or a process.
    pub subject: u32,
    pub _reserved: u32,
    /// A number that goes with it (an age in ms, a count, a pid).
    pub value: f64,
}

/// Codes of [`Event`]; `name` gives their words for the log.
pub mod event {
    pub const STARTED: u32 = 1;
    pub const INPUT_STALE: u32 = 2;
    pub const INPUT_BACK: u32 = 3;
    pub const FAILSAFE_ENTERED: u32 = 4;
    pub const FAILSAFE_LEFT: u32 = 5;
    pub const REJECTED: u32 = 6;
    pub const RESUMED_FROM_SAVED: u32 = 7;
    pub const FRESH_START: u32 = 8;
    pub const KILL_SENT: u32 = 9;
    /// The supervisor saw a process end: the value is its exit status (>= 0), or minus the
    /// signal that killed it (-9 for SIGKILL).
    pub const PROCESS_EXITED: u32 = 10;
    pub const DEAD_NODE_CLEANED: u32 = 11;
    pub const RESTARTED: u32 = 12;
    pub const FALLBACK_APPLIED: u32 = 13;
    /// The plant's state left the sane envelope; the subject is the
    /// quantity ([`STATE_POSITION`] ...), the value its magnitude or the
    /// non-finite entry, the tick that of the state.
    pub const DIVERGED: u32 = 14;
    /// The vehicle touched the ground faster than `ground.touchdown_speed_m_s`
    /// (a crash; the flight ends): the value is the descent speed (m/s), the
    /// tick that of the contact.
    pub const CRASHED: u32 = 15;
    /// The vehicle rests on the ground (touched it slowly enough): the value
    /// is the descent speed at contact (m/s).
    pub const LANDED: u32 = 16;
    /// The supervisor's watchdog found a process hung (its heartbeat did not advance for its
    /// `supervisor.<name>_hang_timeout_ms`) and SIGKILLs it: the value is the time since the
    /// heartbeat last advanced (ms, as the supervisor's 5 ms polls saw it).
    pub const HANG_DETECTED: u32 = 17;
    /// The supervisor stopped a process (SIGSTOP, `--freeze`): the value is the planned
    /// duration (ms).
    pub const FREEZE_SENT: u32 = 18;
    /// The supervisor let a frozen process go on (SIGCONT) after its freeze: the value is
    /// its pid.
    pub const THAW_SENT: u32 = 19;
    /// The attitude loop's setpoint failsafe left its level hold for the open-loop descent
    /// (`attitude.land_after_ms` after it was entered, [`FAILSAFE_ENTERED`] being the level
    /// hold): the value is the descent speed it aims at (m/s).
    pub const DESCENT: u32 = 20;
    /// The attitude loop's setpoint failsafe stopped the motors (thrust 0, zero torque): the
    /// plant reported the touchdown ([`LANDED`]), whose descent speed is the value (m/s).
    pub const MOTORS_OFF: u32 = 21;
    /// The plant cut its actuators (`plant.actuator_loss = "cut"`): zero thrust and torque;
    /// the value is the age of the last command (ms).
    pub const ACTUATORS_CUT: u32 = 22;
    /// The plant has flown the last tick of its `--duration`: the flight is over, and the
    /// inputs the plant fed go stale because it ended, not because it failed (the consumers
    /// report no stale input after it). The tick is the last one flown, the value its
    /// simulated time (s).
    pub const FLIGHT_ENDED: u32 = 23;
    /// A live parameter (`uav-stack param set`) took effect: the subject is the key
    /// ([`PARAM_POSITION_KX`] ...), the value its new value, the tick that of the first input
    /// sample computed with it. A process applies a change only between two input samples,
    /// never between two computations on the same sample: every output computed from a sample
    /// of tick `>= tick` uses the new value, every one from an earlier sample the old one.
    pub const PARAM_SET: u32 = 24;
    /// A consumer of a hot-standby loop (`[redundancy]`) made the other replica its primary:
    /// the subject is the new primary ([`SOURCE_ATTITUDE_B`] ...), the value the switch-over
    /// time (ms, the last command used from the old primary to the first from the new).
    pub const SWITCHOVER: u32 = 25;
    /// Two replicas' answers to the same input sample, from the same inputs, differ: the subject
    /// is the replica whose answer came second, the value the input's tick. Reported on the
    /// first disagreement and then once per 1000.
    pub const REPLICA_DISAGREED: u32 = 26;
    /// A (re)started position replica copied the live replica's virtual states and is in step
    /// with it from the next camera sample: the value is the tick of the state copied.
    pub const REPLICA_JOINED: u32 = 27;
    /// The zenoh link of a run (`uav-link`, source [`SOURCE_LINK`]) received nothing from the
    /// far side for its timeout: the value is the time since the last sample or notification
    /// that crossed (ms). The consumers' input ages find the same silence ([`INPUT_STALE`]);
    /// this says the link is where it came from.
    pub const LINK_DOWN: u32 = 28;
    /// The link receives from the far side again after a [`LINK_DOWN`]: the value is how long
    /// nothing crossed (ms).
    pub const LINK_UP: u32 = 29;
    /// The time origin (physics tick 0) of a bridged run, from the supervisor of the half
    /// without the plant, a few times a second until it comes: the value is how long after the
    /// event's own stamp it is (ms). The plant's half takes it, through the link's clock
    /// estimate, as its own, so that both halves count from one instant.
    pub const TIME_ORIGIN: u32 = 30;

    pub const SOURCE_SUPERVISOR: u32 = 0;
    pub const SOURCE_PLANT: u32 = 1;
    pub const SOURCE_POSITION: u32 = 2;
    pub const SOURCE_ATTITUDE: u32 = 3;
    /// The hot standbys of the two loops (`[redundancy]`).
    pub const SOURCE_POSITION_B: u32 = 4;
    pub const SOURCE_ATTITUDE_B: u32 = 5;
    /// The run's zenoh link to another domain or host (`uav-link`).
    pub const SOURCE_LINK: u32 = 6;

    pub const INPUT_IMU: u32 = 11;
    pub const INPUT_CAMERA: u32 = 12;
    pub const INPUT_SETPOINT: u32 = 13;
    pub const INPUT_ACTUATOR: u32 = 14;

    /// The quantities of the state a [`DIVERGED`] event is about.
    pub const STATE_POSITION: u32 = 21;
    pub const STATE_SPEED: u32 = 22;
    pub const STATE_ROTATION: u32 = 23;
    pub const STATE_BODY_RATE: u32 = 24;

    /// The live parameters a [`PARAM_SET`] event is about (the keys of the configuration).
    pub const PARAM_POSITION_KX: u32 = 31;
    pub const PARAM_POSITION_KV: u32 = 32;
    pub const PARAM_ATTITUDE_L: u32 = 33;
    pub const PARAM_ATTITUDE_EPS: u32 = 34;
    pub const PARAM_POSITION_K1: u32 = 35;
    pub const PARAM_ATTITUDE_L1: u32 = 36;
    pub const PARAM_ATTITUDE_L2: u32 = 37;

    /// The subject code of live key `key` (`attitude.l` ...): [`party`] read backwards.
    pub fn param_code(key: &str) -> Option<u32> {
        (PARAM_POSITION_KX..=PARAM_ATTITUDE_L2).find(|c| party(*c) == key)
    }

    pub fn name(code: u32) -> &'static str {
        match code {
            STARTED => "started",
            INPUT_STALE => "input_stale",
            INPUT_BACK => "input_back",
            FAILSAFE_ENTERED => "failsafe_entered",
            FAILSAFE_LEFT => "failsafe_left",
            REJECTED => "rejected",
            RESUMED_FROM_SAVED => "resumed_from_saved",
            FRESH_START => "fresh_start",
            KILL_SENT => "kill_sent",
            PROCESS_EXITED => "process_exited",
            DEAD_NODE_CLEANED => "dead_node_cleaned",
            RESTARTED => "restarted",
            FALLBACK_APPLIED => "fallback_applied",
            DIVERGED => "diverged",
            CRASHED => "crashed",
            LANDED => "landed",
            HANG_DETECTED => "hang_detected",
            FREEZE_SENT => "freeze_sent",
            THAW_SENT => "thaw_sent",
            DESCENT => "descent",
            MOTORS_OFF => "motors_off",
            ACTUATORS_CUT => "actuators_cut",
            FLIGHT_ENDED => "flight_ended",
            PARAM_SET => "param_set",
            SWITCHOVER => "switchover",
            REPLICA_DISAGREED => "replica_disagreed",
            REPLICA_JOINED => "replica_joined",
            LINK_DOWN => "link_down",
            LINK_UP => "link_up",
            TIME_ORIGIN => "time_origin",
            _ => "unknown",
        }
    }

    /// Words for a source or subject code.
    pub fn party(code: u32) -> &'static str {
        match code {
            SOURCE_SUPERVISOR => "supervisor",
            SOURCE_PLANT => "plant",
            SOURCE_POSITION => "position",
            SOURCE_ATTITUDE => "attitude",
            SOURCE_POSITION_B => "position-b",
            SOURCE_ATTITUDE_B => "attitude-b",
            SOURCE_LINK => "link",
            INPUT_IMU => "imu",
            INPUT_CAMERA => "camera",
            INPUT_SETPOINT => "setpoint",
            INPUT_ACTUATOR => "actuator",
            STATE_POSITION => "state_position",
            STATE_SPEED => "state_speed",
            STATE_ROTATION => "state_rotation",
            STATE_BODY_RATE => "state_body_rate",
            PARAM_POSITION_KX => "position.kx",
            PARAM_POSITION_KV => "position.kv",
            PARAM_ATTITUDE_L => "attitude.l",
            PARAM_ATTITUDE_EPS => "attitude.eps",
            PARAM_POSITION_K1 => "position.k1",
            PARAM_ATTITUDE_L1 => "attitude.l1",
            PARAM_ATTITUDE_L2 => "attitude.l2",
            _ => "-",
        }
    }
}

/// What the position loop saves every cycle so that a restarted one
/// resumes where the dead one stopped (bumpless).
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("uav_rt::PositionSaved")]
pub struct PositionSaved {
    /// 0 until a position loop has saved a state.
    pub valid: u64,
    /// Tick and time of the camera sample the state belongs to.
    pub tick: u64,
    pub sample_ns: u64,
    pub q_m: [f64; 3],
    pub w_m: [f64; 3],
    pub held_pos_m: [f64; 3],
}

/// What the plant saves every physics step so that a restarted plant
/// resumes from it.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("uav_rt::PlantSaved")]
pub struct PlantSaved {
    /// 0 until a plant has saved a state.
    pub valid: u64,
    /// The tick this state is at (before stepping it).
    pub tick: u64,
    /// When it was saved (`CLOCK_MONOTONIC` ns).
    pub saved_ns: u64,
    pub pos_m: [f64; 3],
    pub vel_m_s: [f64; 3],
    pub r: [f64; 9],
    pub omega_rad_s: [f64; 3],
    /// The command held.
    pub thrust_n: f64,
    pub torque_nm: [f64; 3],
    /// The rest of the world (`uav_math::world::WorldState`): the turbulence,
    /// what the motors produce, and whether the vehicle rests on the ground (0 or 1).
    pub gust_m_s: [f64; 3],
    pub motor_thrust_n: f64,
    pub motor_torque_nm: [f64; 3],
    pub on_ground: u64,
}

/// One message of the clock exchange between the two links of a bridged run (topic
/// [`ClockProbeTopic`], carried by the link): a request stamps `t1_ns` when sent; the far link
/// answers it with `to` set to the requester, `t1_ns` echoed, `t2_ns` the request's arrival
/// and `t3_ns` the reply's departure, both on its own clock (NTP's four timestamps, the fourth
/// being the reply's arrival back home).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
#[type_name("uav_rt::ClockProbe")]
pub struct ClockProbe {
    pub header: Header,
    /// The sending link (a random id, never 0).
    pub from: u64,
    /// 0 for a request; for a reply, the link that asked.
    pub to: u64,
    pub t1_ns: u64,
    pub t2_ns: u64,
    pub t3_ns: u64,
}

/// The far side's clock as this domain's link estimates it over the link (topic
/// [`ClockOffsetTopic`], which stays in its domain): far `CLOCK_MONOTONIC` minus ours, from
/// the exchange of [`ClockProbe`]s with the shortest round trip of the last few seconds. The
/// estimate is off by at most `error_ns` (half that round trip) as long as neither clock
/// drifts from the other by more meanwhile.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
#[type_name("uav_rt::ClockOffset")]
pub struct ClockOffset {
    /// `sample_ns`: when the exchange it comes from ended (our clock).
    pub header: Header,
    pub offset_ns: i64,
    pub error_ns: u64,
    pub round_trip_ns: u64,
    /// Replies the estimate has seen so far.
    pub replies: u64,
}

impl_message!(
    Imu,
    Camera,
    AttitudeSetpoint,
    Actuator,
    Truth,
    Event,
    ClockProbe,
    ClockOffset
);

/// An output computed by a replicated loop (`[redundancy]`): which replica sent it, and whether
/// two answers to the same input sample agree to the last bit.
pub trait Replicated: Message {
    fn replica(&self) -> u64;
    /// Whether `self` and `other`, two answers to the same input sample, were computed from the
    /// same inputs (then they must be equal to the last bit): an attitude command from the same
    /// position-loop setpoint; a setpoint always.
    fn same_inputs(&self, other: &Self) -> bool;
    /// Whether the computed values (not the bookkeeping: sequence, times, replica) are equal
    /// to the last bit.
    fn same_values(&self, other: &Self) -> bool;
}

fn bits<const N: usize>(a: &[f64; N], b: &[f64; N]) -> bool {
    a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits())
}

impl Replicated for AttitudeSetpoint {
    fn replica(&self) -> u64 {
        self.replica
    }
    fn same_inputs(&self, other: &Self) -> bool {
        self.header.tick == other.header.tick
    }
    fn same_values(&self, o: &Self) -> bool {
        bits(&self.rd, &o.rd)
            && self.thrust_n.to_bits() == o.thrust_n.to_bits()
            && bits(&self.q_m, &o.q_m)
            && bits(&self.w_m, &o.w_m)
    }
}

impl Replicated for Actuator {
    fn replica(&self) -> u64 {
        self.replica
    }
    /// The same IMU sample and the same position-loop setpoint; a command from the attitude
    /// loop's failsafe setpoint is computed from that replica's own failsafe state (when it
    /// entered the level hold, the yaw it holds), not from an input they share.
    fn same_inputs(&self, o: &Self) -> bool {
        self.header.tick == o.header.tick
            && self.setpoint_tick == o.setpoint_tick
            && self.setpoint_failsafe == 0
            && o.setpoint_failsafe == 0
    }
    fn same_values(&self, o: &Self) -> bool {
        self.thrust_n.to_bits() == o.thrust_n.to_bits() && bits(&self.torque_nm, &o.torque_nm)
    }
}

/// Quality of service of a publish-subscribe service (and the sizes of its event twin).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Qos {
    /// Samples a late subscriber receives on connecting.
    pub history_size: usize,
    /// Largest queue a subscriber may ask for (the recorder's, which must see every sample).
    pub subscriber_max_buffer_size: usize,
    /// Queue of a consumer's subscriber, drained every cycle (newest valid sample wins).
    pub consumer_buffer_size: usize,
    /// On a full subscriber queue the publisher overwrites the oldest sample (never blocks).
    pub enable_safe_overflow: bool,
    pub max_publishers: usize,
    pub max_subscribers: usize,
    pub max_nodes: usize,
}

/// Samples the recorder's subscriber on a control topic queues: 2 s at 1 kHz.
pub const CONTROL_RECORD_BUFFER: usize = 2048;

/// Samples a consumer's subscriber on a control topic queues ([`CONTROL_QOS`]): 128 ms of the
/// fastest control producer (1 kHz, the IMU and the actuator commands).
pub const CONTROL_CONSUMER_BUFFER: usize = 128;

/// Control topics are latest-value-wins for their consumers: history 1 (a late subscriber
/// gets the last sample at once), safe overflow (a publisher never blocks on a dead or slow
/// subscriber), and a consumer queue of [`CONTROL_CONSUMER_BUFFER`] that the consumer drains
/// every cycle, keeping the newest *valid* sample. The queue is deep rather than 1 so that a
/// malformed sample (NaN, out of range) can neither hide the good sample published just before
/// it nor go uncounted: every sample that arrived since the last cycle is checked, even when
/// the host preempted the consumer for tens of milliseconds (these shared hosts stall a vCPU
/// for 5-20 ms, sometimes more, and a queue of 4 overflowed after a 4 ms stall of the plant at
/// 1 kHz of commands, so injected samples went uncounted). Draining the queue every cycle
/// keeps latest-value-wins: the newest valid sample is used, however many arrived. The recorder
/// alone subscribes with a deeper queue ([`CONTROL_RECORD_BUFFER`]) on the same service, so
/// that the flight log has every setpoint and actuator command. Four publishers so that two
/// replicas of a hot-standby loop (`[redundancy]`) and a restarted one (or a test publisher)
/// fit beside a not yet cleaned dead one; eight subscribers for the consumers, the recorder,
/// tests and a restart. One more publisher, subscriber and node each for the zenoh link of a
/// bridged run (`uav-link`), so that a bridged hot-standby pair still fits.
pub const CONTROL_QOS: Qos = Qos {
    history_size: 1,
    subscriber_max_buffer_size: CONTROL_RECORD_BUFFER,
    consumer_buffer_size: CONTROL_CONSUMER_BUFFER,
    enable_safe_overflow: true,
    max_publishers: 5,
    max_subscribers: 8,
    max_nodes: 24,
};

/// Samples a log subscriber can queue: 2.05 s at a 4 kHz truth rate.
pub const LOG_BUFFER: usize = 8192;

/// Log topics (the truth state) are queued deep for the recorder.
///
/// Safe overflow stays **on**: the alternative, overflow off with the publisher's
/// `RetryUntilDelivered` back-pressure, would let a stalled or SIGKILLed recorder (whose full
/// queue stays registered until its node is cleaned up) stop the plant's physics loop, and with
/// `DiscardData` it loses the newest samples instead of the oldest, which is no better. So the
/// "recorder loses nothing" guarantee rests on capacity, not on back-pressure: the queue holds
/// [`LOG_BUFFER`] samples (about 2 s at 4 kHz) while the recorder drains it every few
/// milliseconds, and any loss is *detected*, never silent, because `header.seq` is contiguous per
/// publisher and the recorder counts gaps. History 0: the recorder subscribes before the plant
/// starts. Fewer subscribers than control topics since every subscriber slot costs the publisher
/// `LOG_BUFFER` preallocated samples of shared memory (about 2.3 MB each).
pub const LOG_QOS: Qos = Qos {
    history_size: 0,
    subscriber_max_buffer_size: LOG_BUFFER,
    consumer_buffer_size: LOG_BUFFER,
    enable_safe_overflow: true,
    // The plant, a restarted one beside its not yet cleaned predecessor, the link's mirror.
    max_publishers: 3,
    max_subscribers: 4,
    max_nodes: 24,
};

/// The event stream: deep for the recorder, room for every process, the
/// supervisor and restarted processes beside not yet cleaned dead ones. Subscribers: the
/// recorder, one per controller (each learns the end of the flight from it, the attitude loop
/// also the plant's touchdown, [`event::LANDED`]) and a restarted one beside a dead one, the
/// zenoh link of a bridged run (`uav-link`: the end of the flight, after which the far side's
/// silence is no link fault) and tests.
pub const EVENT_QOS: Qos = Qos {
    history_size: 0,
    subscriber_max_buffer_size: 1024,
    consumer_buffer_size: 1024,
    enable_safe_overflow: true,
    max_publishers: 12,
    max_subscribers: 9,
    max_nodes: 24,
};

/// The clock exchange and its estimate: a few messages a second, read whole by one link or by
/// each process that maps the far side's stamps to its own clock (the loops, their replicas
/// and restarts, the supervisor, tests: no more than the events have, so that the link's
/// mirrors are no larger for it). History 1: a late reader of the estimate has the last one at
/// once.
pub const CLOCK_QOS: Qos = Qos {
    history_size: 1,
    subscriber_max_buffer_size: 64,
    consumer_buffer_size: 64,
    enable_safe_overflow: true,
    max_publishers: 4,
    max_subscribers: 9,
    max_nodes: 24,
};

/// A request of `uav-stack param` to the process that owns a live key (its request-response
/// service [`param_service`]).
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("uav_rt::ParamRequest")]
pub struct ParamRequest {
    /// [`param::GET`] or [`param::SET`].
    pub op: u32,
    /// The key, as an [`event`] subject code ([`event::param_code`]).
    pub key: u32,
    /// The new value ([`param::SET`]).
    pub value: f64,
}

/// The owner's answer to a [`ParamRequest`].
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("uav_rt::ParamReply")]
pub struct ParamReply {
    /// [`param::OK`] or [`param::REFUSED`].
    pub status: u32,
    pub key: u32,
    /// The key's value now (a set: the value it will take from the next input sample on).
    pub value: f64,
    /// Why a request was refused (UTF-8, NUL-padded).
    pub reason: [u8; param::REASON_LEN],
}

impl Default for ParamReply {
    fn default() -> Self {
        Self {
            status: 0,
            key: 0,
            value: 0.0,
            reason: [0; param::REASON_LEN],
        }
    }
}

impl ParamReply {
    /// The reason, as text.
    pub fn reason(&self) -> String {
        let end = self
            .reason
            .iter()
            .position(|b| *b == 0)
            .unwrap_or(self.reason.len());
        String::from_utf8_lossy(&self.reason[..end]).into_owned()
    }

    /// A refusal of `key` for `why` (cut to [`param::REASON_LEN`] bytes on a char boundary).
    pub fn refused(key: u32, value: f64, why: &str) -> Self {
        let mut r = Self {
            status: param::REFUSED,
            key,
            value,
            ..Self::default()
        };
        let mut n = why.len().min(param::REASON_LEN);
        while !why.is_char_boundary(n) {
            n -= 1;
        }
        r.reason[..n].copy_from_slice(&why.as_bytes()[..n]);
        r
    }
}

/// The live values an owner has applied (`uav-stack param set`), kept in a state store that
/// outlives it, so that a restarted owner flies on with them rather than with its file's.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("uav_rt::ParamsSaved")]
pub struct ParamsSaved {
    /// Bit `i`: `values[i]` was set (the index of the key among the live keys).
    pub set_mask: u64,
    pub values: [f64; param::MAX_KEYS],
    /// A hot-standby loop (`[redundancy]`): the change its primary accepted last, for both
    /// replicas to apply at the first input sample of tick `>= pending_tick` (`pending_id`
    /// counts the changes, from 1; bit `i` of `pending_mask`: `pending_values[i]` is in it).
    pub pending_id: u64,
    pub pending_tick: u64,
    pub pending_mask: u64,
    pub pending_values: [f64; param::MAX_KEYS],
}

/// Codes of [`ParamRequest`] and [`ParamReply`].
pub mod param {
    pub const GET: u32 = 1;
    pub const SET: u32 = 2;
    pub const OK: u32 = 0;
    pub const REFUSED: u32 = 1;
    pub const REASON_LEN: usize = 240;
    /// Live keys a [`super::ParamsSaved`] has room for.
    pub const MAX_KEYS: usize = 8;
}

/// The request-response service of live keys owned by process `owner`.
pub fn param_service(owner: &str) -> String {
    format!("param_{owner}")
}

/// A topic: one publish-subscribe service plus an event service of the same name.
pub trait Topic: 'static {
    /// The payload type.
    type Msg: Message;
    /// Service name within a run (the run's isolation comes from the iceoryx2 config prefix).
    const NAME: &'static str;
    /// QoS; every process declares the service with exactly these values.
    const QOS: Qos;
}

macro_rules! topic {
    ($(#[$m:meta])* $name:ident, $msg:ty, $s:literal, $qos:expr) => {
        $(#[$m])*
        #[derive(Debug, Clone, Copy)]
        pub struct $name;
        impl Topic for $name {
            type Msg = $msg;
            const NAME: &'static str = $s;
            const QOS: Qos = $qos;
        }
    };
}

topic!(
    /// Plant to attitude loop, IMU rate.
    ImuTopic, Imu, "imu", CONTROL_QOS
);
topic!(
    /// Plant to position loop, camera rate.
    CameraTopic, Camera, "camera", CONTROL_QOS
);
topic!(
    /// Position loop to attitude loop.
    SetpointTopic, AttitudeSetpoint, "setpoint", CONTROL_QOS
);
topic!(
    /// Attitude loop to plant.
    ActuatorTopic, Actuator, "actuator", CONTROL_QOS
);
topic!(
    /// Plant to recorder, every physics step that is logged.
    TruthTopic, Truth, "truth", LOG_QOS
);
topic!(
    /// Every process and the supervisor to the recorder.
    EventTopic, Event, "events", EVENT_QOS
);
topic!(
    /// Between the two links of a bridged run, both ways: the clock exchange.
    ClockProbeTopic, ClockProbe, "clock", CLOCK_QOS
);
topic!(
    /// The local link to this domain's processes: the far side's clock offset.
    ClockOffsetTopic, ClockOffset, "clock_offset", CLOCK_QOS
);

#[cfg(test)]
mod tests {
    use super::*;

    fn type_name<T: ZeroCopySend>() -> &'static str {
        // SAFETY: type_name() only returns the string given in the derive.
        unsafe { <T as ZeroCopySend>::type_name() }
    }

    #[test]
    fn explicit_type_names() {
        assert_eq!(type_name::<Imu>(), "uav_rt::Imu");
        assert_eq!(type_name::<Camera>(), "uav_rt::Camera");
        assert_eq!(type_name::<AttitudeSetpoint>(), "uav_rt::AttitudeSetpoint");
        assert_eq!(type_name::<Actuator>(), "uav_rt::Actuator");
        assert_eq!(type_name::<Truth>(), "uav_rt::Truth");
        assert_eq!(type_name::<ClockProbe>(), "uav_rt::ClockProbe");
        assert_eq!(type_name::<ClockOffset>(), "uav_rt::ClockOffset");
    }

    #[test]
    fn flat_layout_without_padding() {
        use core::mem::{align_of, size_of};
        assert_eq!(size_of::<Header>(), 40);
        assert_eq!(size_of::<Imu>(), 40 + 12 * 8);
        assert_eq!(size_of::<Camera>(), 40 + 3 * 8);
        assert_eq!(size_of::<AttitudeSetpoint>(), 40 + 17 * 8);
        assert_eq!(size_of::<Actuator>(), 40 + 11 * 8);
        assert_eq!(size_of::<Truth>(), 40 + 23 * 8);
        assert_eq!(size_of::<Event>(), 40 + 4 * 4 + 8);
        assert_eq!(align_of::<Truth>(), 8);
    }

    #[test]
    fn topic_names_and_qos() {
        let names = [
            ImuTopic::NAME,
            CameraTopic::NAME,
            SetpointTopic::NAME,
            ActuatorTopic::NAME,
            TruthTopic::NAME,
        ];
        assert_eq!(names, ["imu", "camera", "setpoint", "actuator", "truth"]);
        assert_eq!(ImuTopic::QOS.history_size, 1);
        assert_eq!(ImuTopic::QOS.consumer_buffer_size, CONTROL_CONSUMER_BUFFER);
        // a consumer's queue holds tens of ms of the 1 kHz producers, within what the
        // service allows a subscriber
        const { assert!(CONTROL_CONSUMER_BUFFER >= 64) };
        const { assert!(CONTROL_CONSUMER_BUFFER <= CONTROL_QOS.subscriber_max_buffer_size) };
        const { assert!(ActuatorTopic::QOS.enable_safe_overflow) };
        // ~2 s at 4 kHz
        const { assert!(TruthTopic::QOS.subscriber_max_buffer_size >= 8000) };
    }
}
