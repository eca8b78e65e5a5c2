//! What a link did, as JSON at exit (`--stats`) and as one line on stderr every few seconds.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::Path;
use std::time::Instant;

use serde_json::{Value, json};

use crate::allow::TOPICS;
use crate::clock::ClockStats;
use crate::monitor::{self, EVENT, PUBLISH_SUBSCRIBE};
use crate::silence::Change;

/// The services the link refused, each named once on stderr when first refused.
#[derive(Debug, Default)]
pub struct Refused {
    why: BTreeMap<String, &'static str>,
}

impl Refused {
    /// Records `name`, refused for `why`; the first time only, says so on stderr.
    pub fn note(&mut self, name: &str, why: &'static str) {
        if !self.why.contains_key(name) {
            eprintln!("uav-link: refused service {name} ({why})");
            self.why.insert(name.to_string(), why);
        }
    }

    pub fn len(&self) -> usize {
        self.why.len()
    }

    pub fn is_empty(&self) -> bool {
        self.why.is_empty()
    }

    pub fn names(&self) -> impl Iterator<Item = (&str, &'static str)> {
        self.why.iter().map(|(n, w)| (n.as_str(), *w))
    }
}

/// The counts of one link's life.
#[derive(Debug)]
pub struct Stats {
    pub started: Instant,
    /// Whether bridge `[topic][pattern]` was ever open.
    pub bridged: [[bool; 2]; TOPICS.len()],
    /// zenoh peers now, connections gained, connections lost.
    pub peers: usize,
    pub peers_up: u64,
    pub peers_down: u64,
    pub discover_cycles: u64,
    pub discover_errors: u64,
    pub propagate_cycles: u64,
    pub propagate_errors: u64,
    /// `link_down`s said, and the longest silence of the far side that ended (ms).
    pub far_side_downs: u64,
    pub longest_silence_ms: f64,
    /// Events the link could not publish.
    pub events_failed: u64,
    /// The clock exchange ([`crate::clock`]).
    pub clock: ClockStats,
}

impl Default for Stats {
    fn default() -> Self {
        Stats {
            started: Instant::now(),
            bridged: [[false; 2]; TOPICS.len()],
            peers: 0,
            peers_up: 0,
            peers_down: 0,
            discover_cycles: 0,
            discover_errors: 0,
            propagate_cycles: 0,
            propagate_errors: 0,
            far_side_downs: 0,
            longest_silence_ms: 0.0,
            events_failed: 0,
            clock: ClockStats::default(),
        }
    }
}

const PATTERNS: [(usize, &str); 2] = [(PUBLISH_SUBSCRIBE, "publish-subscribe"), (EVENT, "event")];

impl Stats {
    /// Records the number of zenoh peers seen now; true if it changed.
    pub fn set_peers(&mut self, now: usize) -> bool {
        if now > self.peers {
            self.peers_up += (now - self.peers) as u64;
        } else if now < self.peers {
            self.peers_down += (self.peers - now) as u64;
        }
        let changed = now != self.peers;
        self.peers = now;
        changed
    }

    /// Counts a change of the far side's state ([`Silence`](crate::silence::Silence)).
    pub fn far_side(&mut self, change: Change) {
        match change {
            Change::Down { .. } => self.far_side_downs += 1,
            Change::Up { silent_ms } => {
                self.longest_silence_ms = self.longest_silence_ms.max(silent_ms)
            }
        }
    }

    /// Every bridge of the allow-list, with what it moved each way.
    pub fn bridges_json(&self) -> Vec<Value> {
        let mut out = Vec::new();
        for (t, (name, _)) in TOPICS.iter().enumerate() {
            for (p, pattern) in PATTERNS {
                let m = monitor::moved(t, p);
                out.push(json!({
                    "service": name,
                    "pattern": pattern,
                    "bridged": self.bridged[t][p],
                    "outbound": m.outbound,
                    "inbound": m.inbound,
                }));
            }
        }
        out
    }

    /// The whole record (`context`: run, domain, endpoints, why it ended).
    pub fn to_json(&self, context: Value, refused: &Refused) -> Value {
        let refused_list: Vec<Value> = refused
            .names()
            .map(|(n, w)| json!({"service": n, "why": w}))
            .collect();
        json!({
            "link": context,
            "uptime_s": self.started.elapsed().as_secs_f64(),
            "bridges": self.bridges_json(),
            "refused": refused_list,
            "refused_count": refused.len(),
            "zenoh": {
                "peers": self.peers,
                "peers_connected": self.peers_up,
                "peers_lost": self.peers_down,
                "dropped_arrivals": monitor::inbox_drops(),
            },
            "far_side": {
                "link_downs": self.far_side_downs,
                "longest_silence_ms": self.longest_silence_ms,
                "events_failed": self.events_failed,
            },
            "clock": {
                "offset_ns": self.clock.estimate.map(|m| m.offset_ns),
                "error_ns": self.clock.estimate.map(|m| m.error_ns()),
                "round_trip_ns": self.clock.estimate.map(|m| m.round_trip_ns),
                "requests": self.clock.requests,
                "answered": self.clock.answered,
                "replies": self.clock.replies,
                "send_failures": self.clock.send_failures,
            },
            "cycles": {
                "discover": self.discover_cycles,
                "discover_errors": self.discover_errors,
                "propagate": self.propagate_cycles,
                "propagate_errors": self.propagate_errors,
            },
        })
    }

    /// One line: time, peers, each bridge that is open or moved something, refusals, drops.
    pub fn summary_line(&self, refused: &Refused) -> String {
        let mut line = format!(
            "uav-link: {:.0} s, {} zenoh peer{}",
            self.started.elapsed().as_secs_f64(),
            self.peers,
            if self.peers == 1 { "" } else { "s" }
        );
        for (t, (name, _)) in TOPICS.iter().enumerate() {
            for (p, _) in PATTERNS {
                let m = monitor::moved(t, p);
                if self.bridged[t][p] || m.outbound + m.inbound > 0 {
                    let kind = if p == EVENT { " (event)" } else { "" };
                    line.push_str(&format!(
                        " | {name}{kind} out {} in {}",
                        m.outbound, m.inbound
                    ));
                }
            }
        }
        line.push_str(&format!(
            " | refused {} | dropped {}",
            refused.len(),
            monitor::inbox_drops()
        ));
        line
    }
}

/// Writes `value` to `path` through a temporary file in the same directory and a rename, so
/// that a reader sees the old file or the whole new one.
pub fn write_atomically(path: &Path, value: &Value) -> std::io::Result<()> {
    let name = path
        .file_name()
        .ok_or_else(|| std::io::Error::other("no file name"))?;
    let mut tmp_name = name.to_os_string();
    tmp_name.push(format!(".tmp.{}", std::process::id()));
    let tmp = path.with_file_name(tmp_name);
    let result = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(serde_json::to_string_pretty(value)?.as_bytes())?;
        f.write_all(b"\n")?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn peers_gained_and_lost_are_counted_by_the_change_of_their_number() {
        let mut s = Stats::default();
        assert!(s.set_peers(1));
        assert!(!s.set_peers(1));
        assert!(s.set_peers(0));
        assert!(s.set_peers(2));
        assert_eq!((s.peers, s.peers_up, s.peers_down), (2, 3, 1));
    }

    #[test]
    fn a_refused_name_is_recorded_once() {
        let mut r = Refused::default();
        r.note("x", "not in the allow-list");
        r.note("x", "not in the allow-list");
        r.note("param_plant", "request-response");
        assert_eq!(r.len(), 2);
    }

    #[test]
    fn the_stats_file_is_replaced_whole() {
        let dir = uav_runtime::scratch_path("link-stats");
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("s.json");
        write_atomically(&p, &json!({"a": 1})).unwrap();
        write_atomically(&p, &json!({"a": 2})).unwrap();
        let v: Value = serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
        assert_eq!(v["a"], 2);
        let names: Vec<_> = std::fs::read_dir(&dir).unwrap().flatten().collect();
        assert_eq!(names.len(), 1, "no temporary file left");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
