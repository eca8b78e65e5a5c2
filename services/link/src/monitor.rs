//! What the link moved, read from iceoryx2-link's own monitoring, and iceoryx2's log on stderr.
//!
//! iceoryx2-link counts what each bridge moves in each direction but keeps the counters to
//! itself; with [`iceoryx2_link::Link::with_monitoring`] it reports them after every
//! propagation, at trace level, as `{pattern:?} bridge of {name} moved {out} out, {in} in` from
//! `BridgeTable::report` (and only for a bridge that moved something). [`install`] makes this
//! module iceoryx2's logger, before anything of iceoryx2 runs: it sums those reports into
//! atomic counters per topic, pattern and direction (the text is formatted into a buffer on
//! the stack: nothing is allocated per report), counts the zenoh carrier's dropped arrivals
//! (its queue of 64 frames per service was full), prints the opening and closing of every
//! bridge, and every other message at or above `$IOX2_LOG_LEVEL` (default: warn), on stderr.

use core::fmt::{self, Write};
use std::sync::atomic::{AtomicU8, AtomicU64, Ordering};

use iceoryx2::prelude::LogLevel;
use iceoryx2_log::Log;

use uav_msgs::Topic;

use crate::allow::{TOPICS, topic_index};

/// Index of a publish-subscribe bridge in [`moved`].
pub const PUBLISH_SUBSCRIBE: usize = 0;
/// Index of an event bridge in [`moved`].
pub const EVENT: usize = 1;

/// Samples or notifications moved by one bridge since the start.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Moved {
    /// From this domain to the other side.
    pub outbound: u64,
    /// From the other side into this domain.
    pub inbound: u64,
}

#[allow(clippy::declare_interior_mutable_const)]
const ZERO: AtomicU64 = AtomicU64::new(0);
#[allow(clippy::declare_interior_mutable_const)]
const BRIDGE: [AtomicU64; 2] = [ZERO; 2];
#[allow(clippy::declare_interior_mutable_const)]
const TOPIC: [[AtomicU64; 2]; 2] = [BRIDGE; 2];

/// `[topic][pattern][0: out, 1: in]`, topics in the order of [`TOPICS`].
static MOVED: [[[AtomicU64; 2]; 2]; TOPICS.len()] = [TOPIC; TOPICS.len()];
/// Frames the zenoh carrier dropped because a channel's queue was full.
static INBOX_DROPS: AtomicU64 = AtomicU64::new(0);
/// Messages at or above this level are printed.
static PRINT_LEVEL: AtomicU8 = AtomicU8::new(LogLevel::Warn as u8);

/// What bridge `pattern` ([`PUBLISH_SUBSCRIBE`] or [`EVENT`]) of `TOPICS[topic]` moved.
pub fn moved(topic: usize, pattern: usize) -> Moved {
    let c = &MOVED[topic][pattern];
    Moved {
        outbound: c[0].load(Ordering::Relaxed),
        inbound: c[1].load(Ordering::Relaxed),
    }
}

/// Samples and notifications moved into this domain, over every bridge, since the start.
pub fn inbound_total() -> u64 {
    MOVED
        .iter()
        .flatten()
        .map(|c| c[1].load(Ordering::Relaxed))
        .sum()
}

/// Samples moved into this domain on the flight's own topics (the sensors, the setpoint, the
/// commands, the truth): nonzero once the far side flies.
pub fn flight_inbound() -> u64 {
    MOVED
        .iter()
        .zip(TOPICS)
        .filter(|(_, (name, _))| FLIGHT_TOPICS.contains(name))
        .map(|(c, _)| c[PUBLISH_SUBSCRIBE][1].load(Ordering::Relaxed))
        .sum()
}

/// The topics of [`flight_inbound`].
const FLIGHT_TOPICS: [&str; 5] = [
    uav_msgs::ImuTopic::NAME,
    uav_msgs::CameraTopic::NAME,
    uav_msgs::SetpointTopic::NAME,
    uav_msgs::ActuatorTopic::NAME,
    uav_msgs::TruthTopic::NAME,
];

/// Frames the zenoh carrier dropped (its queue was full): lost samples or notifications.
pub fn inbox_drops() -> u64 {
    INBOX_DROPS.load(Ordering::Relaxed)
}

/// Makes this module iceoryx2's logger (false if a logger was set already: call it first).
pub fn install() -> bool {
    let level = std::env::var("IOX2_LOG_LEVEL")
        .ok()
        .and_then(|v| level_named(&v))
        .unwrap_or(LogLevel::Warn);
    PRINT_LEVEL.store(level as u8, Ordering::Relaxed);
    iceoryx2::prelude::set_logger(&MONITOR)
}

/// Lets iceoryx2 hand every message to the logger, the bridges' trace-level reports included
/// (call it after the first `uav_runtime::ipc::iox_config`, which sets the level once).
pub fn enable() {
    iceoryx2::prelude::set_log_level(LogLevel::Trace);
}

fn level_named(name: &str) -> Option<LogLevel> {
    Some(match name.to_ascii_lowercase().as_str() {
        "trace" => LogLevel::Trace,
        "debug" => LogLevel::Debug,
        "info" => LogLevel::Info,
        "warn" => LogLevel::Warn,
        "error" => LogLevel::Error,
        "fatal" => LogLevel::Fatal,
        _ => return None,
    })
}

struct Monitor;
static MONITOR: Monitor = Monitor;

impl Log for Monitor {
    fn log(&self, level: LogLevel, origin: fmt::Arguments, message: fmt::Arguments) {
        let mut from = StackText::new();
        let _ = from.write_fmt(origin);
        let from = from.as_str().trim_matches('"');
        if level == LogLevel::Trace && from.ends_with("BridgeTable::report") {
            let mut text = StackText::new();
            let _ = text.write_fmt(message);
            if let Some((topic, pattern, out, inb)) = parse_report(text.as_str()) {
                MOVED[topic][pattern][0].fetch_add(out, Ordering::Relaxed);
                MOVED[topic][pattern][1].fetch_add(inb, Ordering::Relaxed);
            }
            return;
        }
        // A bridge opened or closed (iceoryx2-link says so at trace level): rare, and what one
        // wants to see first when samples go missing.
        if level == LogLevel::Trace
            && (from.ends_with("BridgeTable::reconcile") || from.ends_with("BridgeTable::retain"))
        {
            eprintln!("uav-link: {message}");
            return;
        }
        if level == LogLevel::Warn && from.ends_with("Inbox::push") {
            // Printed once; the count is in the summary lines and the stats.
            if INBOX_DROPS.fetch_add(1, Ordering::Relaxed) > 0 {
                return;
            }
        }
        if level as u8 >= PRINT_LEVEL.load(Ordering::Relaxed) {
            eprintln!("uav-link: iceoryx2 {level:?}: {message} [{from}]");
        }
    }
}

/// Reads `{pattern:?} bridge of {name} moved {out} out, {in} in` for a topic of ours.
fn parse_report(text: &str) -> Option<(usize, usize, u64, u64)> {
    let (pattern, rest) = text.split_once(" bridge of ")?;
    let pattern = match pattern {
        "PublishSubscribe" => PUBLISH_SUBSCRIBE,
        "Event" => EVENT,
        _ => return None,
    };
    let (rest, inbound) = rest.strip_suffix(" in")?.rsplit_once(", ")?;
    let (name, outbound) = rest.strip_suffix(" out")?.rsplit_once(" moved ")?;
    Some((
        topic_index(name)?,
        pattern,
        outbound.parse().ok()?,
        inbound.parse().ok()?,
    ))
}

/// Text formatted on the stack, cut at its capacity.
struct StackText {
    bytes: [u8; 256],
    len: usize,
}

impl StackText {
    fn new() -> Self {
        StackText {
            bytes: [0; 256],
            len: 0,
        }
    }

    fn as_str(&self) -> &str {
        let b = &self.bytes[..self.len];
        match core::str::from_utf8(b) {
            Ok(s) => s,
            // cut inside a character: up to it
            Err(e) => core::str::from_utf8(&b[..e.valid_up_to()]).unwrap_or(""),
        }
    }
}

impl Write for StackText {
    fn write_str(&mut self, s: &str) -> fmt::Result {
        let n = s.len().min(self.bytes.len() - self.len);
        self.bytes[self.len..self.len + n].copy_from_slice(&s.as_bytes()[..n]);
        self.len += n;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_bridge_report_is_read_as_topic_pattern_and_both_counts() {
        assert_eq!(
            parse_report("PublishSubscribe bridge of imu moved 17 out, 0 in"),
            Some((0, PUBLISH_SUBSCRIBE, 17, 0))
        );
        assert_eq!(
            parse_report("Event bridge of events moved 0 out, 3 in"),
            Some((5, EVENT, 0, 3))
        );
        // not one of ours, or not a report
        assert_eq!(
            parse_report("PublishSubscribe bridge of probe moved 1 out, 0 in"),
            None
        );
        assert_eq!(parse_report("Opened PublishSubscribe bridge of imu"), None);
    }

    #[test]
    fn stack_text_cuts_at_its_capacity_on_a_character_boundary() {
        let mut t = StackText::new();
        let long = "é".repeat(200); // 400 bytes
        let _ = t.write_str(&long);
        assert_eq!(t.as_str().len(), 256);
        assert!(t.as_str().chars().all(|c| c == 'é'));
    }
}
