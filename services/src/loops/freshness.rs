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
}

impl<T: Topic> Input<T> {
    pub fn new(sub: Subscriber<T>, timeout_ns: Option<u64>) -> Self {
        Self {
            sub,
            timeout_ns,
            latest: None,
            stale: false,
            rejected: 0,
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
