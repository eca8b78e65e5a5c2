//! The events that crossed a link, on our clock.
//!
//! An event is stamped on its publisher's host's clock (`header.sample_ns`), and the events of
//! a bridged run cross the link both ways: the far half's processes, supervisor and link say
//! theirs here too. A process's event crossed if the process is on the far side (`--only`
//! says which); the supervisors' and the links' are told apart by their publisher: an event
//! that crossed comes from one of the link's mirror publishers, on its node (`uav-link`),
//! whose nodes are looked up whenever the topic's publishers change (a bridge reopened at the
//! end of a flight may be gone by the time its last sample is read: a process's event is then
//! still placed by its source, and the far half's time origin by which half announces it). The recorder maps their time with the link's estimate of the
//! far clock ([`uav_msgs::ClockOffsetTopic`]), so that `events.csv` is on one clock, ours,
//! whatever the host of the event. A run on one host has no link: nothing is mapped.
//!
//! (The other logs keep their stamps as sent: a sample's `sample_ns` and `publish_ns` columns
//! are on the clocks of the hosts that stamped them.)

use std::collections::HashMap;

use uav_msgs::{ClockOffsetTopic, Event, EventTopic, event};
use uav_runtime::ipc::{HeldTopic, Ipc, IpcError, Subscriber};

/// The node of the link's bridges (`uav_link::run::NODE_NAME`; uav-link is the one package
/// that links zenoh, so the name is repeated here rather than imported).
pub const LINK_NODE: &str = "uav-link";

pub struct CrossedEvents {
    run_id: String,
    topic: HeldTopic<EventTopic>,
    estimates: Subscriber<ClockOffsetTopic>,
    /// Far clock minus ours, from the link's latest estimate (0 before the first).
    offset_ns: i64,
    /// Whether each publisher known is one of the link's: every publisher of the topic, looked
    /// up whenever their number changes (so a bridge's publisher is known from its start,
    /// before its first sample is read) and when an unknown one sends.
    crossed: HashMap<u128, bool>,
    publishers: usize,
    /// Bit `s`: event source `s` is a process on the far side.
    far_sources: u32,
    /// Events mapped.
    pub mapped: u64,
}

impl CrossedEvents {
    pub fn open(ipc: &Ipc, run_id: &str, far_sources: u32) -> Result<CrossedEvents, IpcError> {
        Ok(CrossedEvents {
            run_id: run_id.to_string(),
            topic: ipc.hold::<EventTopic>()?,
            estimates: ipc.subscriber::<ClockOffsetTopic>()?,
            offset_ns: 0,
            crossed: HashMap::new(),
            publishers: 0,
            far_sources,
            mapped: 0,
        })
    }

    /// `m`, sent by publisher `publisher`, with its time on our clock.
    pub fn on_our_clock(&mut self, mut m: Event, publisher: u128) -> Event {
        while let Ok(Some(e)) = self.estimates.next() {
            self.offset_ns = e.offset_ns;
        }
        let by_source = match m.source {
            event::SOURCE_SUPERVISOR | event::SOURCE_LINK => None,
            s => Some(s < 32 && self.far_sources & (1 << s) != 0),
        };
        let crossed = by_source.unwrap_or_else(|| {
            if !self.crossed.contains_key(&publisher) {
                self.look_up();
            }
            match self.crossed.get(&publisher) {
                Some(&link) => link,
                // A publisher gone before it was ever looked up: a sample from the history
                // the recorder got when it subscribed, such as the time origin the far half
                // announced before this half's start, through a bridge reopened since. The
                // time origin is announced by the half without the plant only; anything else
                // is taken as ours.
                None => m.kind == event::TIME_ORIGIN && !self.plant_is_far(),
            }
        });
        if crossed {
            m.header.sample_ns = m.header.sample_ns.wrapping_add_signed(-self.offset_ns);
            self.mapped += 1;
        }
        m
    }

    fn plant_is_far(&self) -> bool {
        self.far_sources & (1 << event::SOURCE_PLANT) != 0
    }

    /// Looks up the publishers' nodes if their number changed since the last look (call it
    /// before every drain: a bridge's publisher is then known from its start).
    pub fn watch_publishers(&mut self) {
        let now = self.topic.publishers();
        if now != self.publishers {
            self.look_up();
            self.publishers = now;
        }
    }

    /// Learns the node of every publisher of the topic now (a failed look-up is tried again at
    /// the next event).
    fn look_up(&mut self) {
        if let Ok(publishers) = self.topic.publisher_nodes(&self.run_id) {
            for (id, node) in publishers {
                self.crossed.insert(id, node == LINK_NODE);
            }
        }
    }
}
