//! The events that crossed a link, on our clock.
//!
//! An event is stamped on its publisher's host's clock (`header.sample_ns`), and the events of
//! a bridged run cross the link both ways: the far half's processes, supervisor and link say
//! theirs here too. Which samples crossed is exact: they come from the link's mirror
//! publishers, on its node (`uav-link`); the recorder maps their time with the link's estimate
//! of the far clock ([`uav_msgs::ClockOffsetTopic`]), so that `events.csv` is on one clock,
//! ours, whatever the host of the event. A run on one host has no link: nothing is mapped.
//!
//! (The other logs keep their stamps as sent: a sample's `sample_ns` and `publish_ns` columns
//! are on the clocks of the hosts that stamped them.)

use std::collections::HashMap;

use uav_msgs::{ClockOffsetTopic, Event, EventTopic};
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
    /// Events mapped.
    pub mapped: u64,
}

impl CrossedEvents {
    pub fn open(ipc: &Ipc, run_id: &str) -> Result<CrossedEvents, IpcError> {
        Ok(CrossedEvents {
            run_id: run_id.to_string(),
            topic: ipc.hold::<EventTopic>()?,
            estimates: ipc.subscriber::<ClockOffsetTopic>()?,
            offset_ns: 0,
            crossed: HashMap::new(),
            publishers: 0,
            mapped: 0,
        })
    }

    /// `m`, sent by publisher `publisher`, with its time on our clock.
    pub fn on_our_clock(&mut self, mut m: Event, publisher: u128) -> Event {
        while let Ok(Some(e)) = self.estimates.next() {
            self.offset_ns = e.offset_ns;
        }
        let now = self.topic.publishers();
        if now != self.publishers || !self.crossed.contains_key(&publisher) {
            self.look_up();
            self.publishers = now;
        }
        // A publisher gone before it was ever looked up is taken as ours.
        if self.crossed.get(&publisher) == Some(&true) {
            m.header.sample_ns = m.header.sample_ns.wrapping_add_signed(-self.offset_ns);
            self.mapped += 1;
        }
        m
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
