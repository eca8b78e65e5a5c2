//! The MCAP flight log (`flight.mcap`), written by the recorder beside its CSVs: one channel
//! per topic, JSON messages with JSON Schema schemas, and the vehicle's pose with Foxglove's
//! well-known schemas so that its 3D panel shows the flight.
//!
//! * Every message's log time is the sample time of its header (`sample_ns`,
//!   `CLOCK_MONOTONIC`), its publish time the header's `publish_ns`; the payload keeps the
//!   whole header (`seq`, `instance`, `tick`, both times) and the simulated time `t_s` of its
//!   tick. Log times are kept non-decreasing per channel: a message that arrives with a sample
//!   time before its channel's previous one (events do, as several processes publish them;
//!   so may a restarted process's first samples, read before its dead predecessor's last ones
//!   from another publisher) is logged at the previous one's log time; its own time stays in
//!   the payload.
//! * Non-finite numbers (a diverged state) are written as JSON `null`.
//! * It runs on a thread of its own ([`McapThread`]): the recorder copies each drain's samples
//!   out of shared memory and hands them over, so that formatting and writing never delay the
//!   drains that keep the recorder's queues from overflowing (a lockstep flight at many times
//!   real time, beside `SCHED_FIFO` processes, leaves the recorder little CPU). If the writer
//!   falls [`MAX_BACKLOG`] samples behind, a drain's samples are dropped from the MCAP log and
//!   counted (`mcap_dropped`), never hidden.
//! * Chunks are uncompressed and built in memory (the writer does not seek), each written
//!   whole when closed: at least every [`CHUNK_INTERVAL`] of wall time, or at 1 MiB. So the file
//!   of a killed supervisor ends with whole chunks, readable by a streaming reader up to the
//!   last one (no summary, no footer); only the messages of the open chunk are lost.
//! * A lockstep recorder that held its samples in memory writes them all at once
//!   ([`McapLog::held`]), in log-time order, in chunks of 1 MiB: the same messages per channel
//!   as streaming, in chunks that depend on the samples only, not on wall time.
//!
//! **Frames.** Ours is NED-like: inertial e3 points down, `R` maps body to inertial (README,
//! "Conventions"). Foxglove's world is z-up. The map is the fixed rotation of pi about x,
//! `M = diag(1, -1, -1)`, applied to the inertial frame and to the body frame alike:
//! positions `(x, y, z) -> (x, -y, -z)`, rotations `R -> M R M`, which is the rotation by
//! the same angle about the mapped axis, so the quaternion `(w, x, y, z) -> (w, x, -y, -z)`.
//! The body frame shown is then x forward, y left, z up (hover is upright, thrust along +z).

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use mcap::records::{MessageHeader, Metadata};
use mcap::{WriteOptions, Writer};
use nalgebra::{Matrix3, Rotation3, UnitQuaternion};
use serde_json::{Value, json};
use uav_math::sim::Rates;
use uav_msgs::{Actuator, AttitudeSetpoint, Camera, Event, Header, Imu, Truth, event};

use crate::stack::held_samples::{Batch, HeldSamples};
use crate::stack::json_text::Object;

/// A chunk is closed once it is this old (wall time), checked at every drain of the recorder
/// (every 2 ms): well within 100 ms even when the recorder thread is preempted for tens of ms.
pub const CHUNK_INTERVAL: Duration = Duration::from_millis(50);

/// Samples handed to the writer thread and not yet written past which a drain's samples are
/// dropped from the MCAP log (and counted): about 3 s of every topic of a 1 kHz flight, some
/// 60 MB.
pub const MAX_BACKLOG: u64 = 300_000;

/// The file's name in the run directory.
pub const FILE_NAME: &str = "flight.mcap";

/// The frame the vehicle's pose is given in, and the vehicle's own frame (Foxglove side).
pub const WORLD_FRAME: &str = "world";
pub const BODY_FRAME: &str = "uav";

/// The channels, in the order they are created (their topic names).
pub const CHANNELS: [&str; 8] = [
    "/imu",
    "/camera",
    "/setpoint",
    "/actuator",
    "/truth",
    "/events",
    "/tf",
    "/pose",
];

#[derive(Clone, Copy)]
enum Ch {
    Imu,
    Camera,
    Setpoint,
    Actuator,
    Truth,
    Events,
    Tf,
    Pose,
}

/// Why the MCAP log could not be written.
#[derive(Debug, Clone, thiserror::Error)]
#[error("cannot write {path}: {detail}")]
pub struct McapLogError {
    pub path: String,
    pub detail: String,
}

/// Maps a position of our inertial frame (e3 down) to Foxglove's z-up world: a rotation of pi
/// about x, `(x, y, z) -> (x, -y, -z)`.
pub fn position_to_z_up(p: [f64; 3]) -> [f64; 3] {
    [p[0], -p[1], -p[2]]
}

/// Maps a rotation body to inertial (row-major, ours) to Foxglove's frames (`M R M`, both frames
/// rotated by pi about x), as a unit quaternion `[x, y, z, w]`.
pub fn rotation_to_z_up(r: &[f64; 9]) -> [f64; 4] {
    let m = Matrix3::from_row_slice(r);
    // A logged R is orthonormal to rounding (the plant re-orthonormalizes it every step): the
    // direct conversion, normalized, is exact enough, where the iterative nearest rotation
    // (`Rotation3::from_matrix`) was the MCAP writer's costliest call.
    let q = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(m));
    let q = UnitQuaternion::new_normalize(q.into_inner());
    // Rotation by theta about u maps to the rotation by theta about M u: (w, x, -y, -z).
    [q.i, -q.j, -q.k, q.w]
}

/// The header fields every payload carries, first in each message.
fn head(o: &mut Object, h: &Header, rates: &Rates) {
    o.f64("t_s", rates.tick_time_s(h.tick))
        .u64("tick", h.tick)
        .u64("seq", h.seq)
        .u64("instance", h.instance)
        .u64("sample_ns", h.sample_ns)
        .u64("publish_ns", h.publish_ns);
}

/// `{sec, nsec}` of a `CLOCK_MONOTONIC` time (Foxglove's timestamp).
fn put_time(o: &mut Object, key: &str, ns: u64) {
    o.object(key, |t| {
        t.u64("sec", ns / 1_000_000_000)
            .u64("nsec", ns % 1_000_000_000);
    });
}

fn put_xyz(o: &mut Object, key: &str, [x, y, z]: [f64; 3]) {
    o.object(key, |p| {
        p.f64("x", x).f64("y", y).f64("z", z);
    });
}

fn put_quat(o: &mut Object, key: &str, [x, y, z, w]: [f64; 4]) {
    o.object(key, |q| {
        q.f64("x", x).f64("y", y).f64("z", z).f64("w", w);
    });
}

fn number() -> Value {
    json!({"type": ["number", "null"]})
}
fn integer() -> Value {
    json!({"type": "integer", "minimum": 0})
}
fn vector(n: usize, what: &str) -> Value {
    json!({"type": "array", "items": {"type": ["number", "null"]}, "minItems": n, "maxItems": n,
           "description": what})
}

/// A JSON Schema of an object with these properties, every one required.
fn object(title: &str, description: &str, props: Vec<(&str, Value)>) -> Value {
    let required: Vec<&str> = props.iter().map(|(k, _)| *k).collect();
    let properties: serde_json::Map<String, Value> =
        props.into_iter().map(|(k, v)| (k.to_string(), v)).collect();
    json!({
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": title,
        "description": description,
        "type": "object",
        "properties": properties,
        "required": required,
    })
}

fn header_props() -> Vec<(&'static str, Value)> {
    vec![
        (
            "t_s",
            json!({"type": "number", "description": "simulated time of `tick` (s)"}),
        ),
        (
            "tick",
            json!({"type": "integer", "minimum": 0, "description": "physics tick of the sensor sample"}),
        ),
        (
            "seq",
            json!({"type": "integer", "minimum": 0, "description": "per-publisher sequence number, from 0"}),
        ),
        (
            "instance",
            json!({"type": "integer", "minimum": 0, "description": "start of the publishing process (0 first)"}),
        ),
        (
            "sample_ns",
            json!({"type": "integer", "minimum": 0, "description": "sensor sample time, CLOCK_MONOTONIC ns (the log time)"}),
        ),
        (
            "publish_ns",
            json!({"type": "integer", "minimum": 0, "description": "publish time, CLOCK_MONOTONIC ns"}),
        ),
    ]
}

fn with_header(extra: Vec<(&'static str, Value)>) -> Vec<(&'static str, Value)> {
    let mut p = header_props();
    p.extend(extra);
    p
}

fn xyz() -> Value {
    json!({"type": "object", "properties": {"x": {"type": "number"}, "y": {"type": "number"},
           "z": {"type": "number"}}, "required": ["x", "y", "z"]})
}
fn quat() -> Value {
    json!({"type": "object", "properties": {"x": {"type": "number"}, "y": {"type": "number"},
           "z": {"type": "number"}, "w": {"type": "number"}}, "required": ["x", "y", "z", "w"]})
}
fn timestamp() -> Value {
    json!({"type": "object", "properties": {"sec": integer(),
           "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}},
           "required": ["sec", "nsec"]})
}

/// `(topic, schema name, schema)` of every channel, in [`CHANNELS`] order.
fn schemas() -> Vec<(&'static str, &'static str, Value)> {
    let rot = || vector(9, "rotation body to inertial, row-major, inertial e3 down");
    let v3 = |what: &str| vector(3, what);
    vec![
        (
            "/imu",
            "uav_rt.Imu",
            object(
                "uav_rt.Imu",
                "attitude measurement (IMU rate)",
                with_header(vec![
                    ("r", rot()),
                    (
                        "omega_rad_s",
                        v3("body angular velocity (rad/s), body frame"),
                    ),
                ]),
            ),
        ),
        (
            "/camera",
            "uav_rt.Camera",
            object(
                "uav_rt.Camera",
                "position measurement (camera rate)",
                with_header(vec![("pos_m", v3("inertial position (m), e3 down"))]),
            ),
        ),
        (
            "/setpoint",
            "uav_rt.AttitudeSetpoint",
            object(
                "uav_rt.AttitudeSetpoint",
                "position loop output: desired attitude and thrust",
                with_header(vec![
                    (
                        "rd",
                        vector(9, "desired rotation body to inertial, row-major"),
                    ),
                    ("thrust_n", number()),
                    ("q_m", v3("virtual state q (m)")),
                    ("w_m", v3("virtual state w (m)")),
                    ("replica", integer()),
                ]),
            ),
        ),
        (
            "/actuator",
            "uav_rt.Actuator",
            object(
                "uav_rt.Actuator",
                "attitude loop output, applied by the plant",
                with_header(vec![
                    ("thrust_n", number()),
                    ("torque_nm", v3("body torque (N m)")),
                    ("setpoint_tick", integer()),
                    ("setpoint_sample_ns", integer()),
                    ("setpoint_failsafe", json!({"type": "boolean"})),
                    ("setpoint_seq", integer()),
                    ("setpoint_instance", integer()),
                    ("setpoint_replica", integer()),
                    ("replica", integer()),
                ]),
            ),
        ),
        (
            "/truth",
            "uav_rt.Truth",
            object(
                "uav_rt.Truth",
                "the plant's full state (truth rate)",
                with_header(vec![
                    ("pos_m", v3("inertial position (m), e3 down")),
                    ("vel_m_s", v3("inertial velocity (m/s)")),
                    ("r", rot()),
                    ("omega_rad_s", v3("body angular velocity (rad/s)")),
                    ("thrust_n", number()),
                    ("torque_nm", v3("torque applied (N m)")),
                    ("tilt_deg", number()),
                ]),
            ),
        ),
        (
            "/events",
            "uav_rt.Event",
            object(
                "uav_rt.Event",
                "something that happened in the stack (events.csv)",
                vec![
                    (
                        "t_s",
                        json!({"type": "number", "description": "seconds since the run's time origin"}),
                    ),
                    ("sample_ns", integer()),
                    ("tick", integer()),
                    ("source", json!({"type": "string"})),
                    ("kind", json!({"type": "string"})),
                    ("subject", json!({"type": "string"})),
                    ("value", number()),
                    ("instance", integer()),
                ],
            ),
        ),
        (
            "/tf",
            "foxglove.FrameTransform",
            object(
                "foxglove.FrameTransform",
                "the vehicle's frame in the z-up world (pi about x from ours)",
                vec![
                    ("timestamp", timestamp()),
                    ("parent_frame_id", json!({"type": "string"})),
                    ("child_frame_id", json!({"type": "string"})),
                    ("translation", xyz()),
                    ("rotation", quat()),
                ],
            ),
        ),
        (
            "/pose",
            "foxglove.PoseInFrame",
            object(
                "foxglove.PoseInFrame",
                "the vehicle's pose in the z-up world (pi about x from ours)",
                vec![
                    ("timestamp", timestamp()),
                    ("frame_id", json!({"type": "string"})),
                    (
                        "pose",
                        json!({"type": "object", "properties": {"position": xyz(), "orientation": quat()},
                            "required": ["position", "orientation"]}),
                    ),
                ],
            ),
        ),
    ]
}

/// The MCAP writer of one run.
pub struct McapLog {
    writer: Writer<BufWriter<File>>,
    path: PathBuf,
    rates: Rates,
    t0_ns: u64,
    ids: [u16; CHANNELS.len()],
    counts: [u64; CHANNELS.len()],
    last_log_ns: [u64; CHANNELS.len()],
    buf: Vec<u8>,
    chunk_opened: Instant,
    /// The first write error: later writes are skipped and [`McapLog::tick`] returns it.
    failed: Option<String>,
}

impl McapLog {
    /// Creates `dir/flight.mcap` with its schemas, channels and the run's metadata.
    pub fn create(
        dir: &Path,
        run_id: &str,
        rates: Rates,
        t0_ns: u64,
    ) -> Result<McapLog, McapLogError> {
        let path = dir.join(FILE_NAME);
        let fail = |e: &dyn std::fmt::Display| McapLogError {
            path: path.display().to_string(),
            detail: e.to_string(),
        };
        let file = File::create(&path).map_err(|e| fail(&e))?;
        let mut writer = WriteOptions::new()
            .compression(None)
            .profile("")
            .library(format!("uav-rt {}", env!("CARGO_PKG_VERSION")))
            .chunk_size(Some(WriteOptions::DEFAULT_CHUNK_SIZE))
            // Chunks are built in memory and written whole: a kill leaves no half chunk.
            .disable_seeking(true)
            .create(BufWriter::with_capacity(1 << 16, file))
            .map_err(|e| fail(&e))?;
        let mut ids = [0; CHANNELS.len()];
        for (i, (topic, name, schema)) in schemas().into_iter().enumerate() {
            debug_assert_eq!(topic, CHANNELS[i]);
            let data = serde_json::to_vec(&schema).expect("a schema serialises");
            let schema_id = writer
                .add_schema(name, "jsonschema", &data)
                .map_err(|e| fail(&e))?;
            ids[i] = writer
                .add_channel(schema_id, topic, "json", &BTreeMap::new())
                .map_err(|e| fail(&e))?;
        }
        let metadata = BTreeMap::from([
            ("run_id".to_string(), run_id.to_string()),
            ("t0_ns".to_string(), t0_ns.to_string()),
            ("physics_hz".to_string(), rates.physics_hz.to_string()),
            (
                "log_time".to_string(),
                "sample time, CLOCK_MONOTONIC ns".to_string(),
            ),
            (
                "frames".to_string(),
                "ours: inertial e3 down, R body to inertial; /tf and /pose: z-up world, \
                 rotated by pi about x: (x, y, z) -> (x, -y, -z), quaternion (w, x, y, z) -> \
                 (w, x, -y, -z)"
                    .to_string(),
            ),
        ]);
        writer
            .write_metadata(&Metadata {
                name: "uav-rt".to_string(),
                metadata,
            })
            .map_err(|e| fail(&e))?;
        Ok(McapLog {
            writer,
            path,
            rates,
            t0_ns,
            ids,
            counts: [0; CHANNELS.len()],
            last_log_ns: [0; CHANNELS.len()],
            buf: Vec::with_capacity(1024),
            chunk_opened: Instant::now(),
            failed: None,
        })
    }

    /// Writes one message on `ch`, its JSON object written by `fill`.
    fn put(&mut self, ch: Ch, sample_ns: u64, publish_ns: u64, fill: impl FnOnce(&mut Object)) {
        if self.failed.is_some() {
            return;
        }
        let i = ch as usize;
        self.buf.clear();
        let mut o = Object::new(&mut self.buf);
        fill(&mut o);
        o.end();
        let log_time = sample_ns.max(self.last_log_ns[i]);
        self.last_log_ns[i] = log_time;
        let header = MessageHeader {
            channel_id: self.ids[i],
            sequence: self.counts[i] as u32,
            log_time,
            publish_time: publish_ns,
        };
        match self.writer.write_to_known_channel(&header, &self.buf) {
            Ok(()) => self.counts[i] += 1,
            Err(e) => self.failed = Some(e.to_string()),
        }
    }

    pub fn imu(&mut self, m: &Imu) {
        let h = &m.header;
        let rates = self.rates;
        self.put(Ch::Imu, h.sample_ns, h.publish_ns, |o| {
            head(o, h, &rates);
            o.f64s("r", &m.r).f64s("omega_rad_s", &m.omega_rad_s);
        });
    }

    pub fn camera(&mut self, m: &Camera) {
        let h = &m.header;
        let rates = self.rates;
        self.put(Ch::Camera, h.sample_ns, h.publish_ns, |o| {
            head(o, h, &rates);
            o.f64s("pos_m", &m.pos_m);
        });
    }

    pub fn setpoint(&mut self, m: &AttitudeSetpoint) {
        let h = &m.header;
        let rates = self.rates;
        self.put(Ch::Setpoint, h.sample_ns, h.publish_ns, |o| {
            head(o, h, &rates);
            o.f64s("rd", &m.rd)
                .f64("thrust_n", m.thrust_n)
                .f64s("q_m", &m.q_m)
                .f64s("w_m", &m.w_m)
                // Which replica of the position loop sent it (`[redundancy]`).
                .u64("replica", m.replica);
        });
    }

    pub fn actuator(&mut self, m: &Actuator) {
        let h = &m.header;
        let rates = self.rates;
        self.put(Ch::Actuator, h.sample_ns, h.publish_ns, |o| {
            head(o, h, &rates);
            o.f64("thrust_n", m.thrust_n)
                .f64s("torque_nm", &m.torque_nm)
                .u64("setpoint_tick", m.setpoint_tick)
                .u64("setpoint_sample_ns", m.setpoint_sample_ns)
                .bool("setpoint_failsafe", m.setpoint_failsafe != 0)
                // Which setpoint sample it used (as `actuator.csv`'s `setpoint_seq`,
                // `setpoint_instance`), and which replicas sent it and this command.
                .u64("setpoint_seq", m.setpoint_seq)
                .u64("setpoint_instance", m.setpoint_instance)
                .u64("setpoint_replica", m.setpoint_replica)
                .u64("replica", m.replica);
        });
    }

    /// A truth sample: on `/truth`, and the vehicle's pose on `/tf` (`foxglove.FrameTransform`)
    /// and `/pose` (`foxglove.PoseInFrame`).
    pub fn truth(&mut self, m: &Truth) {
        let h = &m.header;
        let rates = self.rates;
        self.put(Ch::Truth, h.sample_ns, h.publish_ns, |o| {
            head(o, h, &rates);
            o.f64s("pos_m", &m.pos_m)
                .f64s("vel_m_s", &m.vel_m_s)
                .f64s("r", &m.r)
                .f64s("omega_rad_s", &m.omega_rad_s)
                .f64("thrust_n", m.thrust_n)
                .f64s("torque_nm", &m.torque_nm)
                .f64(
                    "tilt_deg",
                    uav_math::so3::tilt_deg(&uav_math::so3::from_row_major(&m.r)),
                );
        });
        let position = position_to_z_up(m.pos_m);
        let orientation = rotation_to_z_up(&m.r);
        self.put(Ch::Tf, h.sample_ns, h.publish_ns, |o| {
            put_time(o, "timestamp", h.sample_ns);
            o.str("parent_frame_id", WORLD_FRAME)
                .str("child_frame_id", BODY_FRAME);
            put_xyz(o, "translation", position);
            put_quat(o, "rotation", orientation);
        });
        self.put(Ch::Pose, h.sample_ns, h.publish_ns, |o| {
            put_time(o, "timestamp", h.sample_ns);
            o.str("frame_id", WORLD_FRAME).object("pose", |p| {
                put_xyz(p, "position", position);
                put_quat(p, "orientation", orientation);
            });
        });
    }

    pub fn event(&mut self, m: &Event) {
        let h = &m.header;
        // A division, correctly rounded: 0.820602588 as events.csv writes it (`* 1e-9` gave
        // 0.8206025880000001). Seconds since the run's time origin (as `events.csv`'s `t`).
        let t_s = (i128::from(h.sample_ns) - i128::from(self.t0_ns)) as f64 / 1e9;
        self.put(Ch::Events, h.sample_ns, h.publish_ns, |o| {
            o.f64("t_s", t_s)
                .u64("sample_ns", h.sample_ns)
                .u64("tick", h.tick)
                .str("source", event::party(m.source))
                .str("kind", event::name(m.kind))
                .str("subject", event::party(m.subject))
                .f64("value", m.value)
                // The reporting process's start (`events.csv`'s `instance`).
                .u64("instance", h.instance);
        });
    }

    /// Closes the open chunk (and writes it to the file) if it is [`CHUNK_INTERVAL`] old;
    /// returns the first write error, if any.
    pub fn tick(&mut self) -> Result<(), McapLogError> {
        if self.chunk_opened.elapsed() >= CHUNK_INTERVAL {
            return self.flush();
        }
        self.result()
    }

    /// Closes the open chunk, if any, and puts what was written on disk (a reader then reads
    /// the file to here); returns the first write error, if any.
    pub fn flush(&mut self) -> Result<(), McapLogError> {
        if self.failed.is_none()
            && let Err(e) = self.writer.flush()
        {
            self.failed = Some(e.to_string());
        }
        self.chunk_opened = Instant::now();
        self.result()
    }

    /// The first write error, if any.
    fn result(&self) -> Result<(), McapLogError> {
        match &self.failed {
            None => Ok(()),
            Some(detail) => Err(McapLogError {
                path: self.path.display().to_string(),
                detail: detail.clone(),
            }),
        }
    }

    /// Messages written per channel, by topic.
    pub fn counts(&self) -> BTreeMap<String, u64> {
        CHANNELS
            .iter()
            .zip(self.counts)
            .map(|(t, n)| (t.to_string(), n))
            .collect()
    }

    /// Closes the last chunk and writes the summary and the footer.
    pub fn finish(mut self) -> Result<BTreeMap<String, u64>, McapLogError> {
        self.result()?;
        let fail = |e: &dyn std::fmt::Display| McapLogError {
            path: self.path.display().to_string(),
            detail: e.to_string(),
        };
        self.writer.finish().map_err(|e| fail(&e))?;
        let counts = self.counts();
        let mut out = self.writer.into_inner();
        std::io::Write::flush(&mut out).map_err(|e| fail(&e))?;
        Ok(counts)
    }
}

impl McapLog {
    /// Writes a drain's samples in the order the recorder drained them (topic by topic).
    pub fn batch(&mut self, b: &Batch) {
        b.truth.iter().for_each(|m| self.truth(m));
        b.setpoint.iter().for_each(|m| self.setpoint(m));
        b.actuator.iter().for_each(|m| self.actuator(m));
        b.events.iter().for_each(|m| self.event(m));
        b.imu.iter().for_each(|m| self.imu(m));
        b.camera.iter().for_each(|m| self.camera(m));
    }

    /// The log time the next message of channel `ch` sampled at `sample_ns` gets.
    fn log_time(&self, ch: Ch, sample_ns: u64) -> u64 {
        sample_ns.max(self.last_log_ns[ch as usize])
    }

    /// Writes held samples in log-time order: of the six topics' next samples always the one
    /// with the earliest log time (ties in the drain's topic order), each topic's in arrival
    /// order. Every channel gets the messages, sequence numbers and log times that streaming
    /// gives; only the interleaving of the channels is the samples' rather than the drains'.
    /// No chunk is closed by wall time here: the writer closes one at 1 MiB.
    pub fn held(&mut self, h: &HeldSamples) {
        // In the drain's order: truth, setpoint, actuator, events, imu, camera.
        let mut next = [0usize; 6];
        let key = |log: &McapLog, topic: usize, i: usize| -> Option<u64> {
            let at = |ch, sample_ns| log.log_time(ch, sample_ns);
            match topic {
                0 => h.truth.get(i).map(|m| at(Ch::Truth, m.header.sample_ns)),
                1 => h
                    .setpoint
                    .get(i)
                    .map(|m| at(Ch::Setpoint, m.header.sample_ns)),
                2 => h
                    .actuator
                    .get(i)
                    .map(|m| at(Ch::Actuator, m.header.sample_ns)),
                3 => h.events.get(i).map(|m| at(Ch::Events, m.header.sample_ns)),
                4 => h.imu.get(i).map(|m| at(Ch::Imu, m.header.sample_ns)),
                _ => h.camera.get(i).map(|m| at(Ch::Camera, m.header.sample_ns)),
            }
        };
        let mut keys: [Option<u64>; 6] = std::array::from_fn(|t| key(self, t, 0));
        // The first topic with the smallest key, until every topic is written.
        while let Some(t) = (0..6)
            .filter(|t| keys[*t].is_some())
            .min_by_key(|t| keys[*t])
        {
            let i = next[t];
            match t {
                0 => self.truth(h.truth.get(i).expect("keyed")),
                1 => self.setpoint(h.setpoint.get(i).expect("keyed")),
                2 => self.actuator(h.actuator.get(i).expect("keyed")),
                3 => self.event(h.events.get(i).expect("keyed")),
                4 => self.imu(h.imu.get(i).expect("keyed")),
                _ => self.camera(h.camera.get(i).expect("keyed")),
            }
            next[t] += 1;
            keys[t] = key(self, t, next[t]);
        }
    }
}

/// What the MCAP log wrote: messages per channel, and the samples dropped because the writer
/// fell [`MAX_BACKLOG`] behind.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct McapCounts {
    pub messages: BTreeMap<String, u64>,
    pub dropped: u64,
    /// CPU time of the writer thread (user and system), µs.
    pub thread_cpu_us: u64,
}

/// What the writer thread ends with: messages per channel and its CPU time (µs).
type Written = Result<(BTreeMap<String, u64>, u64), McapLogError>;

/// The [`McapLog`] on a thread of its own, fed a batch of samples per drain of the recorder.
pub struct McapThread {
    tx: Option<mpsc::Sender<Batch>>,
    backlog: Arc<AtomicU64>,
    dropped: u64,
    thread: JoinHandle<Written>,
}

impl McapThread {
    /// Creates the file (see [`McapLog::create`]) and starts its writer thread.
    pub fn start(
        dir: &Path,
        run_id: &str,
        rates: Rates,
        t0_ns: u64,
    ) -> Result<McapThread, McapLogError> {
        let mut log = McapLog::create(dir, run_id, rates, t0_ns)?;
        let (tx, rx) = mpsc::channel::<Batch>();
        let backlog = Arc::new(AtomicU64::new(0));
        let pending = backlog.clone();
        let path = log.path.display().to_string();
        let thread = std::thread::Builder::new()
            .name("mcap".into())
            .spawn(move || {
                loop {
                    match rx.recv_timeout(CHUNK_INTERVAL / 2) {
                        Ok(batch) => {
                            log.batch(&batch);
                            pending.fetch_sub(batch.len() as u64, Ordering::Relaxed);
                        }
                        Err(mpsc::RecvTimeoutError::Timeout) => {}
                        Err(mpsc::RecvTimeoutError::Disconnected) => {
                            let counts = log.finish()?;
                            return Ok((counts, crate::stack::recorder::thread_cpu_us()));
                        }
                    }
                    log.tick()?;
                }
            })
            .map_err(|e| McapLogError {
                path,
                detail: format!("cannot start its writer thread: {e}"),
            })?;
        Ok(McapThread {
            tx: Some(tx),
            backlog,
            dropped: 0,
            thread,
        })
    }

    /// Hands a drain's samples to the writer (never blocks); drops and counts them if the
    /// writer is [`MAX_BACKLOG`] behind or has stopped (its error comes with [`Self::finish`]).
    pub fn send(&mut self, batch: Batch) {
        if batch.is_empty() {
            return;
        }
        let n = batch.len() as u64;
        let behind = self.backlog.load(Ordering::Relaxed) >= MAX_BACKLOG;
        let sent = !behind
            && self.tx.as_ref().is_some_and(|tx| {
                self.backlog.fetch_add(n, Ordering::Relaxed);
                tx.send(batch).is_ok()
            });
        if !sent {
            self.dropped += n;
        }
    }

    /// Samples dropped so far.
    pub fn dropped(&self) -> u64 {
        self.dropped
    }

    /// Writes what was handed over, closes the file (summary and footer) and returns its counts.
    pub fn finish(mut self) -> Result<McapCounts, McapLogError> {
        drop(self.tx.take());
        let (messages, thread_cpu_us) = self.thread.join().map_err(|_| McapLogError {
            path: FILE_NAME.to_string(),
            detail: "its writer thread panicked".to_string(),
        })??;
        Ok(McapCounts {
            messages,
            dropped: self.dropped,
            thread_cpu_us,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    /// The messages as they were written with serde before [`json_text`]: the reference the
    /// log's JSON is held to, byte for byte.
    mod serde_reference {
        use super::*;

        /// The header fields every payload carries.
        #[derive(serde::Serialize)]
        pub struct Head {
            pub t_s: f64,
            pub tick: u64,
            pub seq: u64,
            pub instance: u64,
            pub sample_ns: u64,
            pub publish_ns: u64,
        }

        pub fn head(h: &Header, rates: &Rates) -> Head {
            Head {
                t_s: rates.tick_time_s(h.tick),
                tick: h.tick,
                seq: h.seq,
                instance: h.instance,
                sample_ns: h.sample_ns,
                publish_ns: h.publish_ns,
            }
        }

        #[derive(serde::Serialize)]
        pub struct ImuMsg<'a> {
            #[serde(flatten)]
            pub head: Head,
            pub r: &'a [f64; 9],
            pub omega_rad_s: &'a [f64; 3],
        }

        #[derive(serde::Serialize)]
        pub struct CameraMsg<'a> {
            #[serde(flatten)]
            pub head: Head,
            pub pos_m: &'a [f64; 3],
        }

        #[derive(serde::Serialize)]
        pub struct SetpointMsg<'a> {
            #[serde(flatten)]
            pub head: Head,
            pub rd: &'a [f64; 9],
            pub thrust_n: f64,
            pub q_m: &'a [f64; 3],
            pub w_m: &'a [f64; 3],
            /// Which replica of the position loop sent it (`[redundancy]`).
            pub replica: u64,
        }

        #[derive(serde::Serialize)]
        pub struct ActuatorMsg<'a> {
            #[serde(flatten)]
            pub head: Head,
            pub thrust_n: f64,
            pub torque_nm: &'a [f64; 3],
            pub setpoint_tick: u64,
            pub setpoint_sample_ns: u64,
            pub setpoint_failsafe: bool,
            /// Which setpoint sample it used (as `actuator.csv`'s `setpoint_seq`, `setpoint_instance`).
            pub setpoint_seq: u64,
            pub setpoint_instance: u64,
            /// Which replicas sent the setpoint used and this command (`[redundancy]`).
            pub setpoint_replica: u64,
            pub replica: u64,
        }

        #[derive(serde::Serialize)]
        pub struct TruthMsg<'a> {
            #[serde(flatten)]
            pub head: Head,
            pub pos_m: &'a [f64; 3],
            pub vel_m_s: &'a [f64; 3],
            pub r: &'a [f64; 9],
            pub omega_rad_s: &'a [f64; 3],
            pub thrust_n: f64,
            pub torque_nm: &'a [f64; 3],
            pub tilt_deg: f64,
        }

        #[derive(serde::Serialize)]
        pub struct EventMsg {
            /// Seconds since the run's time origin (as `events.csv`'s `t`).
            pub t_s: f64,
            pub sample_ns: u64,
            pub tick: u64,
            pub source: &'static str,
            pub kind: &'static str,
            pub subject: &'static str,
            pub value: f64,
            /// The reporting process's start (`events.csv`'s `instance`).
            pub instance: u64,
        }

        #[derive(serde::Serialize)]
        pub struct Time {
            pub sec: u64,
            pub nsec: u64,
        }

        pub fn time(ns: u64) -> Time {
            Time {
                sec: ns / 1_000_000_000,
                nsec: ns % 1_000_000_000,
            }
        }

        #[derive(serde::Serialize)]
        pub struct Xyz {
            pub x: f64,
            pub y: f64,
            pub z: f64,
        }

        #[derive(serde::Serialize)]
        pub struct Quat {
            pub x: f64,
            pub y: f64,
            pub z: f64,
            pub w: f64,
        }

        /// `foxglove.FrameTransform`.
        #[derive(serde::Serialize)]
        pub struct FrameTransform {
            pub timestamp: Time,
            pub parent_frame_id: &'static str,
            pub child_frame_id: &'static str,
            pub translation: Xyz,
            pub rotation: Quat,
        }

        #[derive(serde::Serialize)]
        pub struct Pose {
            pub position: Xyz,
            pub orientation: Quat,
        }

        /// `foxglove.PoseInFrame`.
        #[derive(serde::Serialize)]
        pub struct PoseInFrame {
            pub timestamp: Time,
            pub frame_id: &'static str,
            pub pose: Pose,
        }
    }

    /// A deterministic spread of values: every sign and magnitude, non-finite ones too.
    fn values(seed: &mut u64) -> impl FnMut() -> f64 + '_ {
        move || {
            *seed ^= *seed << 13;
            *seed ^= *seed >> 7;
            *seed ^= *seed << 17;
            match *seed % 8 {
                0 => f64::from_bits(*seed),
                1 => [f64::NAN, f64::INFINITY, -0.0, 0.0, 1e300][(*seed >> 8) as usize % 5],
                _ => (*seed >> 11) as f64 / (1u64 << 45) as f64 - 100.0,
            }
        }
    }

    #[test]
    fn every_message_is_the_json_serde_wrote() {
        use serde_reference as r;
        let dir = std::env::temp_dir().join(format!("uav-mcap-json-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let rates = uav_config::Config::default().rates();
        let t0_ns = 1_000_000_000;
        let mut log = McapLog::create(&dir, "r1", rates, t0_ns).unwrap();
        let mut seed = 0x2545_F491_4F6C_DD1Du64;
        let mut next = values(&mut seed);
        let mut expected: BTreeMap<&str, Vec<Vec<u8>>> = BTreeMap::new();
        let mut want = |topic, v: Vec<u8>| expected.entry(topic).or_default().push(v);
        for i in 0..300u64 {
            let header = Header {
                seq: i,
                publish_ns: t0_ns + 2_000 * i + 7,
                sample_ns: t0_ns + 2_000 * i,
                tick: 4 * i,
                instance: i % 3,
            };
            let head = || r::head(&header, &rates);
            let imu = Imu {
                header,
                r: std::array::from_fn(|_| next()),
                omega_rad_s: std::array::from_fn(|_| next()),
            };
            log.imu(&imu);
            want(
                "/imu",
                serde_json::to_vec(&r::ImuMsg {
                    head: head(),
                    r: &imu.r,
                    omega_rad_s: &imu.omega_rad_s,
                })
                .unwrap(),
            );
            let camera = Camera {
                header,
                pos_m: std::array::from_fn(|_| next()),
            };
            log.camera(&camera);
            want(
                "/camera",
                serde_json::to_vec(&r::CameraMsg {
                    head: head(),
                    pos_m: &camera.pos_m,
                })
                .unwrap(),
            );
            let sp = AttitudeSetpoint {
                header,
                rd: std::array::from_fn(|_| next()),
                thrust_n: next(),
                q_m: std::array::from_fn(|_| next()),
                w_m: std::array::from_fn(|_| next()),
                replica: i % 2,
            };
            log.setpoint(&sp);
            want(
                "/setpoint",
                serde_json::to_vec(&r::SetpointMsg {
                    head: head(),
                    rd: &sp.rd,
                    thrust_n: sp.thrust_n,
                    q_m: &sp.q_m,
                    w_m: &sp.w_m,
                    replica: sp.replica,
                })
                .unwrap(),
            );
            let a = Actuator {
                header,
                thrust_n: next(),
                torque_nm: std::array::from_fn(|_| next()),
                setpoint_tick: 80 * i,
                setpoint_sample_ns: t0_ns + i,
                setpoint_failsafe: (i % 2) as _,
                setpoint_seq: i / 2,
                setpoint_instance: i % 5,
                setpoint_replica: i % 2,
                replica: (i + 1) % 2,
            };
            log.actuator(&a);
            want(
                "/actuator",
                serde_json::to_vec(&r::ActuatorMsg {
                    head: head(),
                    thrust_n: a.thrust_n,
                    torque_nm: &a.torque_nm,
                    setpoint_tick: a.setpoint_tick,
                    setpoint_sample_ns: a.setpoint_sample_ns,
                    setpoint_failsafe: a.setpoint_failsafe != 0,
                    setpoint_seq: a.setpoint_seq,
                    setpoint_instance: a.setpoint_instance,
                    setpoint_replica: a.setpoint_replica,
                    replica: a.replica,
                })
                .unwrap(),
            );
            let t = Truth {
                header,
                pos_m: std::array::from_fn(|_| next()),
                vel_m_s: std::array::from_fn(|_| next()),
                r: std::array::from_fn(|_| next()),
                omega_rad_s: std::array::from_fn(|_| next()),
                thrust_n: next(),
                torque_nm: std::array::from_fn(|_| next()),
                ..Default::default()
            };
            log.truth(&t);
            want(
                "/truth",
                serde_json::to_vec(&r::TruthMsg {
                    head: head(),
                    pos_m: &t.pos_m,
                    vel_m_s: &t.vel_m_s,
                    r: &t.r,
                    omega_rad_s: &t.omega_rad_s,
                    thrust_n: t.thrust_n,
                    torque_nm: &t.torque_nm,
                    tilt_deg: uav_math::so3::tilt_deg(&uav_math::so3::from_row_major(&t.r)),
                })
                .unwrap(),
            );
            let [x, y, z] = position_to_z_up(t.pos_m);
            let [qx, qy, qz, qw] = rotation_to_z_up(&t.r);
            let tf = r::FrameTransform {
                timestamp: r::time(header.sample_ns),
                parent_frame_id: WORLD_FRAME,
                child_frame_id: BODY_FRAME,
                translation: r::Xyz { x, y, z },
                rotation: r::Quat {
                    x: qx,
                    y: qy,
                    z: qz,
                    w: qw,
                },
            };
            want("/tf", serde_json::to_vec(&tf).unwrap());
            let pose = r::PoseInFrame {
                timestamp: r::time(header.sample_ns),
                frame_id: WORLD_FRAME,
                pose: r::Pose {
                    position: tf.translation,
                    orientation: tf.rotation,
                },
            };
            want("/pose", serde_json::to_vec(&pose).unwrap());
            let e = Event {
                header,
                kind: (i % 40) as u32,
                source: (i % 9) as u32,
                subject: (i % 41) as u32,
                value: next(),
                ..Default::default()
            };
            log.event(&e);
            want(
                "/events",
                serde_json::to_vec(&r::EventMsg {
                    t_s: (i128::from(header.sample_ns) - i128::from(t0_ns)) as f64 / 1e9,
                    sample_ns: header.sample_ns,
                    tick: header.tick,
                    source: event::party(e.source),
                    kind: event::name(e.kind),
                    subject: event::party(e.subject),
                    value: e.value,
                    instance: header.instance,
                })
                .unwrap(),
            );
        }
        log.finish().unwrap();
        let bytes = std::fs::read(dir.join(FILE_NAME)).unwrap();
        let mut written: BTreeMap<String, Vec<Vec<u8>>> = BTreeMap::new();
        for m in mcap::MessageStream::new(&bytes).unwrap() {
            let m = m.unwrap();
            written
                .entry(m.channel.topic.clone())
                .or_default()
                .push(m.data.into_owned());
        }
        std::fs::remove_dir_all(&dir).unwrap();
        assert_eq!(written.len(), CHANNELS.len());
        for (topic, msgs) in &expected {
            let ours = &written[*topic];
            assert_eq!(ours.len(), msgs.len(), "{topic}");
            for (o, e) in ours.iter().zip(msgs) {
                assert_eq!(
                    String::from_utf8_lossy(o),
                    String::from_utf8_lossy(e),
                    "{topic}"
                );
            }
        }
    }

    /// Our frame to Foxglove's: `M = diag(1, -1, -1)`.
    fn m() -> Matrix3<f64> {
        Matrix3::from_diagonal(&Vector3::new(1.0, -1.0, -1.0))
    }

    #[test]
    fn a_point_below_the_origin_is_above_it_in_the_z_up_world() {
        // 2 m north, 3 m east, 5 m up (z = -5 with e3 down)
        assert_eq!(position_to_z_up([2.0, 3.0, -5.0]), [2.0, -3.0, 5.0]);
        // gravity (+g e3 ours) points down in the z-up world
        assert_eq!(position_to_z_up([0.0, 0.0, 9.81]), [0.0, 0.0, -9.81]);
    }

    #[test]
    fn a_rotation_maps_to_m_r_m_and_its_quaternion_flips_y_and_z() {
        // roll 0.35, pitch -0.1, yaw 0.5 rad, ours
        let r = Rotation3::from_euler_angles(0.35, -0.1, 0.5);
        let rm = *r.matrix();
        let row_major: Vec<f64> = (0..3)
            .flat_map(|i| (0..3).map(move |j| rm[(i, j)]))
            .collect();
        let q = rotation_to_z_up(&row_major.try_into().unwrap());
        let shown =
            UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q[3], q[0], q[1], q[2]));
        let expected = m() * rm * m();
        assert!((shown.to_rotation_matrix().matrix() - expected).norm() < 1e-12);
        // a body point maps consistently: M (R b) = (M R M) (M b)
        let b = Vector3::new(0.3, -0.2, 1.0);
        let world_ours = rm * b;
        let world_shown = shown * (m() * b);
        assert!((m() * world_ours - world_shown).norm() < 1e-12);
        // hover (R = I) is upright, and the thrust -T R e3 (ours: up) is +z in the z-up world
        let level = rotation_to_z_up(&[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]);
        assert_eq!(level, [0.0, 0.0, 0.0, 1.0]);
        let thrust_ours = -(rm * Vector3::z()) * 9.81;
        let thrust_shown = shown * Vector3::z() * 9.81;
        assert!((m() * thrust_ours - thrust_shown).norm() < 1e-12);
    }

    #[test]
    fn every_schema_is_an_object_schema_naming_every_field() {
        for (topic, name, s) in schemas() {
            assert_eq!(s["title"], name, "{topic}");
            assert_eq!(s["type"], "object");
            assert_eq!(
                s["required"].as_array().unwrap().len(),
                s["properties"].as_object().unwrap().len()
            );
        }
        assert_eq!(schemas().len(), CHANNELS.len());
    }
}
