//! The events that crossed a link, on our clock.
//!
//! An event is stamped on its publisher's host's clock (`header.sample_ns`), and the events of
//! a bridged run cross the link both ways: the far half's processes, supervisor and link say
//! theirs here too. A process's event crossed if the process is on the far side (`--only`
//! says which); the supervisors' and the links' are told apart by their publisher: an event
//! that crossed comes from one of the link's mirror publishers, on its node (`uav-link`),
//! whose nodes are looked up whenever the topic's publishers change (a bridge reopened at the
//! end of a flight may be gone by the time its last sample is read: a process's event is then
//! still placed by its source, and the far half's time origin by which half announces it).
//! The recorder maps their time with the link's estimate of the far clock
//! ([`uav_msgs::ClockOffsetTopic`]; the first event that crossed waits for the first estimate),
//! so that `events.csv` is on one clock, ours, whatever the host of the event. A run on one
//! host has no link: nothing is mapped.
//!
//! (The other logs keep their stamps as sent: a sample's `sample_ns` and `publish_ns` columns
//! are on the clocks of the hosts that stamped them.)

use std::collections::HashMap;
use std::time::{Duration, Instant};

use uav_msgs::{ClockOffsetTopic, Event, EventTopic, event};
use uav_runtime::ipc::{HeldTopic, Ipc, IpcError, Subscriber};

/// The node of the link's bridges (`uav_link::run::NODE_NAME`; uav-link is the one package
/// that links zenoh, so the name is repeated here rather than imported).
pub const LINK_NODE: &str = "uav-link";

/// How long the first event that crossed waits for the link's first estimate of the far clock:
/// ten of its exchanges.
pub const FIRST_ESTIMATE_WAIT: Duration = Duration::from_millis(500);

pub struct CrossedEvents {
    run_id: String,
    topic: HeldTopic<EventTopic>,
    estimates: Subscriber<ClockOffsetTopic>,
    /// Far clock minus ours, from the link's latest estimate (`None` before the first).
    offset_ns: Option<i64>,
    /// Whether an event that crossed has waited for the first estimate (once: a link that
    /// never estimates does not stall every drain).
    waited: bool,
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
            offset_ns: None,
            waited: false,
            crossed: HashMap::new(),
            publishers: 0,
            far_sources,
            mapped: 0,
        })
    }

    /// `m`, sent by publisher `publisher`, with its time on our clock.
    pub fn on_our_clock(&mut self, mut m: Event, publisher: u128) -> Event {
        self.read_estimates();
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
            let offset_ns = self.offset_ns();
            m.header.sample_ns = m.header.sample_ns.wrapping_add_signed(-offset_ns);
            self.mapped += 1;
        }
        m
    }

    fn read_estimates(&mut self) {
        while let Ok(Some(e)) = self.estimates.next() {
            self.offset_ns = Some(e.offset_ns);
        }
    }

    /// The far clock minus ours, waiting for the first estimate if there is none yet (0 if
    /// none comes within [`FIRST_ESTIMATE_WAIT`]). The link has one before a bridged run's
    /// processes start (the supervisor waits for it), and the topic keeps its last estimate
    /// for a new subscriber, delivered at the link's next exchange (every 50 ms); but the
    /// recorder's first drain reads the events' history at once, and the far half's time
    /// origin announcements in it were left on the far clock, a whole skew off (3 of 8
    /// skewed runs).
    fn offset_ns(&mut self) -> i64 {
        if self.offset_ns.is_none() && !self.waited {
            self.waited = true;
            let until = Instant::now() + FIRST_ESTIMATE_WAIT;
            while self.offset_ns.is_none() && Instant::now() < until {
                std::thread::sleep(Duration::from_millis(1));
                self.read_estimates();
            }
        }
        self.offset_ns.unwrap_or(0)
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

#[cfg(test)]
mod tests {
    //! On real iceoryx2 ports in one process: a link's event read before the recorder's
    //! subscriber has the link's first estimate of the far clock (the events' history at the
    //! recorder's start) is mapped with that estimate, not left on the far clock.

    use std::time::Duration;

    use uav_msgs::{ClockOffset, Header};
    use uav_runtime::ipc::{Wakeup, teardown};

    use super::*;

    /// A run of its own, torn down even when the test fails.
    struct Run(String);
    impl Drop for Run {
        fn drop(&mut self) {
            teardown(&self.0);
        }
    }

    #[test]
    fn an_event_that_crossed_before_the_first_estimate_is_mapped_with_it() {
        let run = Run(format!("ce{}", std::process::id() % 100_000));
        teardown(&run.0);
        let recorder = Ipc::new(&run.0, "recorder").unwrap();
        let mut crossed = CrossedEvents::open(&recorder, &run.0, 0).unwrap();
        let mut events = recorder.subscriber::<EventTopic>().unwrap();
        // The far supervisor's time origin, mirrored here by the link's node.
        let link = Ipc::new(&run.0, LINK_NODE).unwrap();
        let mut mirror = link.publisher::<EventTopic>(Wakeup::Silent).unwrap();
        let far_ns = 40_000_000_000;
        mirror
            .send(Event {
                header: Header {
                    sample_ns: far_ns,
                    ..Header::default()
                },
                kind: event::TIME_ORIGIN,
                source: event::SOURCE_SUPERVISOR,
                ..Event::default()
            })
            .unwrap();
        let (m, publisher) = events.next_with_origin().unwrap().expect("the event");
        // The link's estimate comes 100 ms later: the far clock 30 s ahead of ours.
        let offset_ns = 30_000_000_000;
        let (ready, port_open) = std::sync::mpsc::channel();
        let estimator = std::thread::spawn({
            let run = run.0.clone();
            move || {
                let ipc = Ipc::new(&run, "uav-link-clock").unwrap();
                let mut out = ipc.publisher::<ClockOffsetTopic>(Wakeup::Silent).unwrap();
                // The 100 ms counted from here: the port's creation is not in the wait.
                ready.send(()).unwrap();
                std::thread::sleep(Duration::from_millis(100));
                out.send(ClockOffset {
                    offset_ns,
                    ..ClockOffset::default()
                })
                .unwrap();
                // Held until the estimate has been read.
                std::thread::sleep(Duration::from_millis(800));
            }
        });
        port_open.recv().unwrap();
        crossed.watch_publishers();
        let ours = crossed.on_our_clock(m, publisher);
        assert_eq!(ours.header.sample_ns, far_ns - offset_ns as u64);
        assert_eq!(crossed.mapped, 1);
        estimator.join().unwrap();
    }
}
