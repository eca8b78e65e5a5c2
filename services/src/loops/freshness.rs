//! One input of a loop: the subscriber, the newest valid sample, its age
//! against the timeout, and the count of rejected samples. Each cycle the
//! loop polls (every queued sample is checked, the newest valid one kept)
//! and asks whether the input is fresh at `now`.

use uav_msgs::{Message, Replicated, Topic};
use uav_runtime::ipc::{IpcError, Subscriber};

use crate::loops::arbiter::{Arbiter, Disagreement, Switchover};

/// What one arbitrated poll did ([`Input::poll_arbitrated`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Arbitrated {
    pub rejected: u64,
    pub switchover: Option<Switchover>,
    pub disagreement: Option<Disagreement>,
}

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
    /// The same for each replica of a hot-standby producer ([`Input::take_answers`]).
    producers: [Option<u128>; 2],
    /// Lockstep: which processes produce this input ([`Input::expecting`]).
    producer_nodes: Option<ProducerNodes>,
}

/// The nodes that produce a lockstep input, to tell the producer's malformed answer to the
/// first wait, before any answer has named the producer, from another publisher's.
struct ProducerNodes {
    run_id: String,
    names: Vec<String>,
    /// The publishers looked up so far, and whether each is on one of `names`.
    known: Vec<(u128, bool)>,
}

impl ProducerNodes {
    /// Whether publisher `from` of `sub` is on a producer's node (looked up once per
    /// publisher; one the look-up does not list is taken as not one, and looked up again for
    /// its next sample).
    fn produces<T: Topic>(&mut self, sub: &Subscriber<T>, from: u128) -> bool {
        if let Some(&(_, yes)) = self.known.iter().find(|(id, _)| *id == from) {
            return yes;
        }
        for (id, node) in sub.publisher_nodes(&self.run_id).unwrap_or_default() {
            if !self.known.iter().any(|(k, _)| *k == id) {
                self.known.push((id, self.names.contains(&node)));
            }
        }
        self.known.iter().any(|&(id, yes)| id == from && yes)
    }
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
            producers: [None; 2],
            producer_nodes: None,
        }
    }

    /// Lockstep: this input is produced by the processes whose nodes are `names`, in run
    /// `run_id` ([`Input::take_answer`]).
    pub fn expecting(mut self, run_id: &str, names: Vec<String>) -> Self {
        self.producer_nodes = Some(ProducerNodes {
            run_id: run_id.to_string(),
            names,
            known: Vec::new(),
        });
        self
    }

    /// Of the wanted malformed samples `unknown` from publishers not yet known as the producer
    /// (oldest first), the newest that `of` accepts and a producer's node sent, taken out of
    /// `unknown`.
    fn producers_first(
        &mut self,
        unknown: &mut Vec<(T::Msg, u128)>,
        of: impl Fn(&T::Msg) -> bool,
    ) -> Option<(T::Msg, u128)> {
        let nodes = self.producer_nodes.as_mut()?;
        let i = (0..unknown.len())
            .rev()
            .find(|&i| of(&unknown[i].0) && nodes.produces(&self.sub, unknown[i].1))?;
        Some(unknown.remove(i))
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

    /// Takes every queued sample and hands each one `valid` accepts to `arbiter` (a
    /// hot-standby loop's answers, [`Arbiter`]); the answer it picks, if any, becomes the
    /// newest sample. Returns how many were rejected in this poll, the switch-over this poll
    /// completed and a disagreement to report, if any.
    pub fn poll_arbitrated(
        &mut self,
        valid: impl Fn(&T::Msg) -> bool,
        arbiter: &mut Arbiter<T::Msg>,
        now_ns: u64,
    ) -> Result<Arbitrated, IpcError>
    where
        T::Msg: Replicated,
    {
        let (mut rejected, mut disagreement) = (0, None);
        self.sub.drain_each(|m| {
            if valid(&m) {
                disagreement = arbiter.see(m).or(disagreement);
            } else {
                rejected += 1;
            }
        })?;
        self.rejected += rejected;
        let (used, switchover) = arbiter.commit(now_ns);
        if let Some(m) = used {
            self.latest = Some(m);
        }
        Ok(Arbitrated {
            rejected,
            switchover,
            disagreement,
        })
    }

    /// Takes every queued sample and appends each one `valid` accepts to `into` (never grown
    /// past its capacity: the oldest are dropped first), in arrival order; the newest becomes
    /// the input's newest. Returns how many were rejected, and how many did not fit.
    pub fn poll_each(
        &mut self,
        valid: impl Fn(&T::Msg) -> bool,
        into: &mut std::collections::VecDeque<T::Msg>,
    ) -> Result<(u64, u64), IpcError> {
        let (mut rejected, mut dropped) = (0, 0);
        let latest = &mut self.latest;
        self.sub.drain_each(|m| {
            if valid(&m) {
                if into.len() == into.capacity() {
                    into.pop_front();
                    dropped += 1;
                }
                into.push_back(m);
                *latest = Some(m);
            } else {
                rejected += 1;
            }
        })?;
        self.rejected += rejected;
        Ok((rejected, dropped))
    }

    /// Lockstep: takes every queued sample and returns the newest that `wanted` accepts (the
    /// sample of the tick waited for), if `valid` accepts it too; every other sample `valid`
    /// rejects is counted in [`Input::rejected`] and never taken. One exception keeps lockstep
    /// equal to `sim`, which applies whatever its laws compute: the wanted sample of the
    /// producer of the exchange is taken even if malformed, as `sim` would apply it (the
    /// flight then leaves the envelope at the next step). The producer is the publisher that
    /// answered the last wait; before the first answer, one on a producer's node
    /// ([`Input::expecting`]; without it, a malformed first answer was rejected and the stack
    /// waited for ever). So a second publisher's malformed samples are rejected and counted,
    /// and the wait goes on for the producer's sample of that tick: no deadlock. Not kept as
    /// the input's latest ([`Input::set`] does that).
    pub fn take_answer(
        &mut self,
        valid: impl Fn(&T::Msg) -> bool,
        wanted: impl Fn(&T::Msg) -> bool,
    ) -> Result<Option<T::Msg>, IpcError> {
        let (mut answer, mut rejected, producer) = (None, 0, self.producer);
        // Before the first answer: malformed answers whose publisher is still to look up.
        let mut unknown = Vec::new();
        self.sub.drain_each_with_origin(|m, from| {
            let ok = valid(&m);
            if wanted(&m) && (ok || producer == Some(from)) {
                answer = Some((m, from));
            } else if !ok && producer.is_none() && wanted(&m) {
                unknown.push((m, from));
            } else if !ok {
                rejected += 1;
            }
        })?;
        if answer.is_none() && !unknown.is_empty() {
            answer = self.producers_first(&mut unknown, |_| true);
        }
        rejected += unknown.len() as u64;
        self.rejected += rejected;
        Ok(answer.map(|(m, from)| {
            self.producer = Some(from);
            m
        }))
    }

    /// Lockstep with a hot-standby producer: as [`Input::take_answer`], but every wanted
    /// sample goes to `into[its replica]`, so that the answers of both replicas to one tick
    /// are taken, whichever comes first (each replica's own malformed answer is taken as
    /// `sim` would apply it, its first one if it comes from a producer's node).
    pub fn take_answers(
        &mut self,
        valid: impl Fn(&T::Msg) -> bool,
        wanted: impl Fn(&T::Msg) -> bool,
        into: &mut [Option<T::Msg>; 2],
    ) -> Result<(), IpcError>
    where
        T::Msg: Replicated,
    {
        let replica = |m: &T::Msg| (m.replica() as usize).min(1);
        let (mut rejected, producers) = (0, &mut self.producers);
        // Before a replica's first answer: its malformed answers, publisher still to look up.
        let mut unknown = Vec::new();
        self.sub.drain_each_with_origin(|m, from| {
            let ok = valid(&m);
            let r = replica(&m);
            if wanted(&m) && (ok || producers[r] == Some(from)) {
                into[r] = Some(m);
                producers[r] = Some(from);
            } else if !ok && producers[r].is_none() && wanted(&m) {
                unknown.push((m, from));
            } else if !ok {
                rejected += 1;
            }
        })?;
        for (r, answer) in into.iter_mut().enumerate() {
            if answer.is_none()
                && !unknown.is_empty()
                && let Some((m, from)) = self.producers_first(&mut unknown, |m| replica(m) == r)
            {
                *answer = Some(m);
                self.producers[r] = Some(from);
            }
        }
        rejected += unknown.len() as u64;
        self.rejected += rejected;
        Ok(())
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
