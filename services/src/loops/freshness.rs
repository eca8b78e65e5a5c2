//! One input of a loop: the subscriber, the newest valid sample, its age
//! against the timeout, and the count of rejected samples. Each cycle the
//! loop polls (every queued sample is checked, the newest valid one kept)
//! and asks whether the input is fresh at `now`.

use uav_msgs::{Message, Topic};
use uav_runtime::ipc::{IpcError, Subscriber};

/// The input's state at one instant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Freshness<M> {
    /// Nothing valid received yet.
    Missing,
    /// The newest valid sample is within the timeout.
    Fresh(M),
    /// The newest valid sample is older than the timeout (`age_ns`).
    Stale { last: M, age_ns: u64 },
}

/// A change of freshness to report as an event.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Transition {
    BecameStale { age_ns: u64 },
    CameBack,
}

pub struct Input<T: Topic> {
    sub: Subscriber<T>,
    /// `None` disables the age check (lockstep).
    timeout_ns: Option<u64>,
    latest: Option<T::Msg>,
    stale: bool,
    /// Samples rejected so far.
    pub rejected: u64,
    /// Lockstep: the publisher whose sample answered the last wait ([`Input::take_answer`]).
    producer: Option<u128>,
}

impl<T: Topic> Input<T> {
    pub fn new(sub: Subscriber<T>, timeout_ns: Option<u64>) -> Self {
        Self {
            sub,
            timeout_ns,
            latest: None,
            stale: false,
            rejected: 0,
            producer: None,
        }
    }

    /// Takes every queued sample; keeps the newest one that `valid` accepts.
    /// Returns how many were rejected in this poll.
    pub fn poll(&mut self, valid: impl Fn(&T::Msg) -> bool) -> Result<u64, IpcError> {
        let mut rejected = 0;
        let latest = &mut self.latest;
        self.sub.drain_each(|m| {
            if valid(&m) {
                *latest = Some(m);
            } else {
                rejected += 1;
            }
        })?;
        self.rejected += rejected;
        Ok(rejected)
    }

    /// Lockstep: takes every queued sample and returns the newest that `wanted` accepts (the
    /// sample of the tick waited for), if `valid` accepts it too; every other sample `valid`
    /// rejects is counted in [`Input::rejected`] and never taken. One exception keeps lockstep
    /// equal to `sim`, which applies whatever its laws compute: the wanted sample of the
    /// publisher that answered the last wait (the producer of the exchange) is taken even if
    /// malformed, as `sim` would apply it (the flight then leaves the envelope at the next
    /// step). So a second publisher's malformed samples are rejected and counted, and the
    /// wait goes on for the producer's sample of that tick: no deadlock. Not kept as the
    /// input's latest ([`Input::set`] does that).
    pub fn take_answer(
        &mut self,
        valid: impl Fn(&T::Msg) -> bool,
        wanted: impl Fn(&T::Msg) -> bool,
    ) -> Result<Option<T::Msg>, IpcError> {
        let (mut answer, mut rejected, producer) = (None, 0, self.producer);
        self.sub.drain_each_with_origin(|m, from| {
            let ok = valid(&m);
            if wanted(&m) && (ok || producer == Some(from)) {
                answer = Some((m, from));
            } else if !ok {
                rejected += 1;
            }
        })?;
        self.rejected += rejected;
        Ok(answer.map(|(m, from)| {
            self.producer = Some(from);
            m
        }))
    }

    /// The newest valid sample, fresh or not.
    pub fn last(&self) -> Option<&T::Msg> {
        self.latest.as_ref()
    }

    /// Replaces the newest sample (with a lockstep answer taken directly).
    pub fn set(&mut self, m: T::Msg) {
        self.latest = Some(m);
    }

    /// Freshness at `now_ns`, and the transition since the last call.
    pub fn check(&mut self, now_ns: u64) -> (Freshness<T::Msg>, Option<Transition>) {
        let Some(m) = self.latest else {
            return (Freshness::Missing, None);
        };
        let age_ns = now_ns.saturating_sub(m.header().sample_ns);
        let stale = self.timeout_ns.is_some_and(|t| age_ns > t);
        let transition = match (self.stale, stale) {
            (false, true) => Some(Transition::BecameStale { age_ns }),
            (true, false) => Some(Transition::CameBack),
            _ => None,
        };
        self.stale = stale;
        if stale {
            (Freshness::Stale { last: m, age_ns }, transition)
        } else {
            (Freshness::Fresh(m), transition)
        }
    }

    pub fn subscriber(&mut self) -> &mut Subscriber<T> {
        &mut self.sub
    }
}
