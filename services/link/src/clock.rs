//! The far side's clock, estimated over the link: `CLOCK_MONOTONIC` is per host, and every
//! stamp of ours is on it (a sensor sample's time on the plant's host, a command's publish
//! time on the controllers'), so a bridged run needs the other host's clock in terms of ours.
//!
//! NTP's exchange, between the two links: each sends a request ([`ClockProbe`], `t1` on its
//! clock) every [`REQUEST_PERIOD`]; the far link stamps its arrival (`t2`) and its reply's
//! departure (`t3`) on its clock; the reply's arrival home is `t4`. Then
//!
//! ```text
//! offset = ((t2 - t1) + (t3 - t4)) / 2        far clock minus ours
//! round trip = (t4 - t1) - (t3 - t2)          the time spent between the two links
//! ```
//!
//! and the true offset lies within half the round trip of the estimate, whatever the split of
//! the round trip between the two directions (each is >= 0): that bound is the estimate's
//! `error_ns`. Queueing only adds to a round trip, so of the last [`WINDOW`] replies the one
//! with the shortest round trip gives the estimate (NTP's clock filter), published in this
//! domain on [`ClockOffsetTopic`] for the processes that read the far side's stamps. Both
//! links ask and answer: each side has its own estimate, the mirror of the other's.
//!
//! The timestamps are taken by the link itself, the moment it publishes a probe or reads one
//! (its loop reads right after each propagation, which is when an arriving probe reaches this
//! domain), so the link's own polling (up to [`crate::run::OUTBOUND_POLL`] each way) is in the
//! round trip and in the bound, not in the estimate's bias.

use std::collections::VecDeque;
use std::hash::{BuildHasher, Hasher};

use uav_msgs::{ClockOffset, ClockOffsetTopic, ClockProbe, ClockProbeTopic, Header};
use uav_runtime::ipc::{Ipc, IpcError, Publisher, Subscriber, Wakeup};

/// Between two requests of one link.
pub const REQUEST_PERIOD_NS: u64 = 50_000_000;
/// Replies the estimate chooses from: the last 3.2 s at [`REQUEST_PERIOD_NS`].
pub const WINDOW: usize = 64;

/// What one reply says: the offset it measures and its round trip.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Measure {
    pub offset_ns: i64,
    pub round_trip_ns: u64,
}

impl Measure {
    /// From NTP's four timestamps: `t1`, `t4` on our clock, `t2`, `t3` on the far one.
    pub fn of(t1: u64, t2: u64, t3: u64, t4: u64) -> Measure {
        let (t1, t2, t3, t4) = (t1 as i128, t2 as i128, t3 as i128, t4 as i128);
        let offset = ((t2 - t1) + (t3 - t4)) / 2;
        let round_trip = ((t4 - t1) - (t3 - t2)).max(0);
        Measure {
            offset_ns: offset as i64,
            round_trip_ns: round_trip as u64,
        }
    }

    /// The bound of its error: half the round trip (rounded up).
    pub fn error_ns(&self) -> u64 {
        self.round_trip_ns.div_ceil(2)
    }
}

/// The last [`WINDOW`] measures, and the best of them.
#[derive(Debug, Default)]
pub struct Filter {
    window: VecDeque<Measure>,
    pub replies: u64,
}

impl Filter {
    /// Adds a measure; returns the estimate now (the shortest round trip of the window, the
    /// latest of equals).
    pub fn add(&mut self, m: Measure) -> Measure {
        if self.window.len() == WINDOW {
            self.window.pop_front();
        }
        self.window.push_back(m);
        self.replies += 1;
        self.best().expect("just added")
    }

    pub fn best(&self) -> Option<Measure> {
        self.window
            .iter()
            .rev()
            .min_by_key(|m| m.round_trip_ns)
            .copied()
    }
}

/// The exchange's counts and its last estimate, for the link's stats.
#[derive(Debug, Default, Clone, Copy)]
pub struct ClockStats {
    pub requests: u64,
    pub answered: u64,
    pub replies: u64,
    pub estimate: Option<Measure>,
    pub send_failures: u64,
}

/// One link's side of the exchange.
pub struct Exchange {
    id: u64,
    probes_out: Publisher<ClockProbeTopic>,
    probes_in: Subscriber<ClockProbeTopic>,
    estimate_out: Publisher<ClockOffsetTopic>,
    next_request_ns: u64,
    filter: Filter,
    pub stats: ClockStats,
}

/// A random link id, never 0.
fn random_id() -> u64 {
    let mut h = std::collections::hash_map::RandomState::new().build_hasher();
    h.write_u32(std::process::id());
    h.write_u64(uav_runtime::clock::now_ns());
    h.finish().max(1)
}

impl Exchange {
    pub fn open(ipc: &Ipc) -> Result<Exchange, IpcError> {
        Ok(Exchange {
            id: random_id(),
            probes_out: ipc.publisher::<ClockProbeTopic>(Wakeup::Silent)?,
            probes_in: ipc.subscriber::<ClockProbeTopic>()?,
            estimate_out: ipc.publisher::<ClockOffsetTopic>(Wakeup::Silent)?,
            next_request_ns: 0,
            filter: Filter::default(),
            stats: ClockStats::default(),
        })
    }

    /// Answers the far link's requests, takes its replies to ours, and asks again when due;
    /// `now` reads our clock. Returns the new estimate, if a reply came.
    pub fn step(&mut self, now: impl Fn() -> u64) -> Option<Measure> {
        let mut estimate = None;
        while let Ok(Some(p)) = self.probes_in.next() {
            let arrived = now();
            if p.from == self.id {
                continue;
            }
            if p.to == 0 {
                let reply = ClockProbe {
                    from: self.id,
                    to: p.from,
                    t1_ns: p.t1_ns,
                    t2_ns: arrived,
                    t3_ns: now(),
                    ..ClockProbe::default()
                };
                self.send_probe(reply);
                self.stats.answered += 1;
            } else if p.to == self.id {
                let m = self
                    .filter
                    .add(Measure::of(p.t1_ns, p.t2_ns, p.t3_ns, arrived));
                self.publish(m, arrived);
                estimate = Some(m);
            }
        }
        let t = now();
        if t >= self.next_request_ns {
            self.next_request_ns = t + REQUEST_PERIOD_NS;
            let request = ClockProbe {
                from: self.id,
                t1_ns: now(),
                ..ClockProbe::default()
            };
            self.send_probe(request);
            self.stats.requests += 1;
        }
        estimate
    }

    fn send_probe(&mut self, p: ClockProbe) {
        if self.probes_out.send(p).is_err() {
            self.stats.send_failures += 1;
        }
    }

    fn publish(&mut self, m: Measure, at_ns: u64) {
        self.stats.replies = self.filter.replies;
        self.stats.estimate = Some(m);
        let estimate = ClockOffset {
            header: Header {
                sample_ns: at_ns,
                ..Header::default()
            },
            offset_ns: m.offset_ns,
            error_ns: m.error_ns(),
            round_trip_ns: m.round_trip_ns,
            replies: self.filter.replies,
        };
        if self.estimate_out.send(estimate).is_err() {
            self.stats.send_failures += 1;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A far clock ahead of ours by `offset`, a request taking `up` ns and the reply `down` ns,
    /// the far link holding it `hold` ns: the four timestamps.
    fn exchange(t1: u64, offset: i64, up: u64, hold: u64, down: u64) -> Measure {
        let far = |ours: u64| (ours as i64 + offset) as u64;
        let t2 = far(t1 + up);
        let t3 = far(t1 + up + hold);
        let t4 = t1 + up + hold + down;
        Measure::of(t1, t2, t3, t4)
    }

    #[test]
    fn a_symmetric_path_gives_the_offset_exactly_and_the_time_spent_between() {
        for offset in [0, 30_000_000_000, -30_000_000_000, 1, -7] {
            let m = exchange(40_000_000_000, offset, 500_000, 20_000, 500_000);
            assert_eq!(m.offset_ns, offset);
            assert_eq!(m.round_trip_ns, 1_000_000);
            assert_eq!(m.error_ns(), 500_000);
        }
    }

    #[test]
    fn an_asymmetric_path_is_off_by_half_the_difference_within_the_bound() {
        // 3 ms out, 1 ms back: off by (3 - 1) / 2 = 1 ms, bound 2 ms.
        let m = exchange(50_000_000_000, 12_345, 3_000_000, 0, 1_000_000);
        assert_eq!(m.offset_ns, 12_345 + 1_000_000);
        assert_eq!(m.error_ns(), 2_000_000);
        // all one way: the worst case, exactly at the bound
        let m = exchange(50_000_000_000, 0, 4_000_000, 0, 0);
        assert_eq!(m.offset_ns.unsigned_abs(), m.error_ns());
    }

    #[test]
    fn the_filter_keeps_the_shortest_round_trip_of_its_window() {
        let mut f = Filter::default();
        let m = |offset_ns, round_trip_ns| Measure {
            offset_ns,
            round_trip_ns,
        };
        assert_eq!(f.add(m(10, 900)), m(10, 900));
        assert_eq!(f.add(m(20, 300)), m(20, 300));
        assert_eq!(f.add(m(30, 800)), m(20, 300));
        // equals: the latest
        assert_eq!(f.add(m(40, 300)), m(40, 300));
        // the best leaves the window after WINDOW more
        for _ in 0..WINDOW {
            f.add(m(50, 1000));
        }
        assert_eq!(f.best(), Some(m(50, 1000)));
        assert_eq!(f.replies, 4 + WINDOW as u64);
    }
}
