//! Arbitration at the consumer of a hot-standby loop (`[redundancy]`, README "Hot standby"):
//! two replicas answer every input sample; the consumer uses, per input sample (its tick), the
//! first answer that arrives, preferring its primary's when both are there at once. No answer
//! is used twice, none to an older sample than the last one used, so a dead replica, or one
//! that comes back from a stall with old answers, is simply never first. Once the other replica
//! has answered first every sample for `switch_after` (and at least [`SWITCH_MIN_SAMPLES`]
//! samples), that one is the primary (a switch-over, recorded with its times); the replica that comes back is then
//! the standby.
//!
//! Every answer that comes second is compared with the one used for the same sample: computed
//! from the same inputs ([`Replicated::same_inputs`]), the two must be equal to the last bit;
//! a difference is a disagreement, counted and reported.
//!
//! Pure bookkeeping on plain values: the consumer feeds each valid sample of a poll
//! ([`Arbiter::see`]), then takes the answer to use ([`Arbiter::commit`]). Nothing allocates:
//! the record ([`Record`]) is a fixed-size value, copied to the timing files' writer.

use uav_msgs::Replicated;

/// Switch-overs a record keeps (more are counted).
pub const MAX_SWITCHOVERS: usize = 32;
/// Answer sources (replica, instance) a record keeps (more are counted).
pub const MAX_SOURCES: usize = 24;
/// Input samples in a row the other replica must answer first before it is made primary, at
/// the least (a 50 Hz loop's two samples would span only 20 ms).
pub const SWITCH_MIN_SAMPLES: u32 = 3;
/// How long after a switch-over the longest gap between two answers used is still measured.
pub const GAP_WINDOW_NS: u64 = 100_000_000;

/// One switch-over: the consumer made the other replica its primary.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Switchover {
    pub from_replica: u64,
    pub from_instance: u64,
    pub to_replica: u64,
    pub to_instance: u64,
    /// Tick of the input sample of the last answer used from the old primary (0: none yet).
    pub last_old_tick: u64,
    /// Tick of the first answer used from the new primary in the run that made it primary.
    pub first_new_tick: u64,
    /// Consumer's clock (`CLOCK_MONOTONIC` ns): when that first answer was used, and when the
    /// switch was declared.
    pub first_new_ns: u64,
    pub declared_ns: u64,
    /// From the last answer used from the old primary to the first from the new (ns).
    pub switchover_ns: u64,
    /// The longest time between two answers used, from the last of the old primary to
    /// [`GAP_WINDOW_NS`] after the switch (ns).
    pub longest_gap_ns: u64,
}

/// The answers used from one source: a replica's instance.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Source {
    pub replica: u64,
    pub instance: u64,
    pub used: u64,
    pub first_tick: u64,
    pub last_tick: u64,
}

/// What the arbitration did, so far.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Record {
    /// The replica the consumer prefers now.
    pub primary: u64,
    /// Answers used (one per input sample answered).
    pub used: u64,
    /// Answers that came after another for the same sample was used, or to an older sample.
    pub late: u64,
    /// Answers to a sample compared with the one used for it (same inputs).
    pub compared: u64,
    pub disagreements: u64,
    /// Tick of the input sample of the first disagreement.
    pub first_disagreement_tick: Option<u64>,
    pub switchovers: [Switchover; MAX_SWITCHOVERS],
    /// Switch-overs so far (the first [`MAX_SWITCHOVERS`] are kept).
    pub n_switchovers: usize,
    pub sources: [Source; MAX_SOURCES],
    /// Sources so far (the first [`MAX_SOURCES`] are kept; a later one's answers are counted
    /// in `used` only).
    pub n_sources: usize,
}

impl Default for Record {
    fn default() -> Self {
        Record {
            primary: 0,
            used: 0,
            late: 0,
            compared: 0,
            disagreements: 0,
            first_disagreement_tick: None,
            switchovers: [Switchover::default(); MAX_SWITCHOVERS],
            n_switchovers: 0,
            sources: [Source::default(); MAX_SOURCES],
            n_sources: 0,
        }
    }
}

impl Record {
    pub fn switchovers(&self) -> &[Switchover] {
        &self.switchovers[..self.n_switchovers.min(MAX_SWITCHOVERS)]
    }

    pub fn sources(&self) -> &[Source] {
        &self.sources[..self.n_sources.min(MAX_SOURCES)]
    }

    fn count_source(&mut self, replica: u64, instance: u64, tick: u64) {
        let n = self.n_sources.min(MAX_SOURCES);
        if let Some(s) = self.sources[..n]
            .iter_mut()
            .find(|s| s.replica == replica && s.instance == instance)
        {
            s.used += 1;
            s.last_tick = tick;
            return;
        }
        if n < MAX_SOURCES {
            self.sources[n] = Source {
                replica,
                instance,
                used: 1,
                first_tick: tick,
                last_tick: tick,
            };
        }
        self.n_sources += 1;
    }
}

/// A disagreement to report: the input sample's tick and the replica whose answer came second.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Disagreement {
    pub tick: u64,
    pub replica: u64,
}

/// The consumer's side of one replicated input.
#[derive(Debug, Clone)]
pub struct Arbiter<M> {
    switch_after_ns: u64,
    /// The answer used last, and when.
    used: Option<(M, u64)>,
    /// The best answer seen in this poll to a sample newer than the last used.
    candidate: Option<M>,
    /// The last answer used from the primary, and when.
    last_primary: Option<(M, u64)>,
    /// Answers used in a row from the other replica, the first of them and when.
    in_a_row: u32,
    run_first: Option<(M, u64)>,
    /// The longest gap in the run so far (ns).
    run_gap_ns: u64,
    record: Record,
}

impl<M: Replicated> Arbiter<M> {
    /// Replica 0 is the primary at the start.
    pub fn new(switch_after_ns: u64) -> Self {
        Arbiter {
            switch_after_ns,
            used: None,
            candidate: None,
            last_primary: None,
            in_a_row: 0,
            run_first: None,
            run_gap_ns: 0,
            record: Record::default(),
        }
    }

    pub fn record(&self) -> &Record {
        &self.record
    }

    /// The answers compared so far disagree for the first time, or the 1000th time since.
    fn worth_reporting(&self) -> bool {
        (self.record.disagreements - 1).is_multiple_of(1000)
    }

    /// Compares `m` with `other`, an answer to the same sample: a disagreement to report, if
    /// any.
    fn compare(&mut self, m: &M, other: &M) -> Option<Disagreement> {
        if !m.same_inputs(other) {
            return None;
        }
        self.record.compared += 1;
        if m.same_values(other) {
            return None;
        }
        self.record.disagreements += 1;
        let tick = m.header().tick;
        self.record.first_disagreement_tick.get_or_insert(tick);
        self.worth_reporting().then_some(Disagreement {
            tick,
            replica: m.replica(),
        })
    }

    /// One valid sample of this poll, in arrival order.
    pub fn see(&mut self, m: M) -> Option<Disagreement> {
        let tick = m.header().tick;
        if let Some((used, _)) = self.used
            && tick <= used.header().tick
        {
            self.record.late += 1;
            return if tick == used.header().tick {
                self.compare(&m, &used)
            } else {
                None
            };
        }
        let Some(c) = self.candidate else {
            self.candidate = Some(m);
            return None;
        };
        let c_tick = c.header().tick;
        if tick > c_tick {
            self.candidate = Some(m);
            return None;
        }
        if tick < c_tick {
            self.record.late += 1;
            return None;
        }
        // Both replicas' answers to one sample in one poll: the primary's is used.
        let primary = self.record.primary;
        let d = self.compare(&m, &c);
        self.record.late += 1;
        if m.replica() == primary && c.replica() != primary {
            self.candidate = Some(m);
        }
        d
    }

    /// The answer to use after this poll (`None`: nothing new), taken `now_ns`, and the
    /// switch-over it completes, if any.
    pub fn commit(&mut self, now_ns: u64) -> (Option<M>, Option<Switchover>) {
        let Some(m) = self.candidate.take() else {
            return (None, None);
        };
        let (tick, instance) = (m.header().tick, m.header().instance);
        let gap_ns = self.used.map_or(0, |(_, at)| now_ns.saturating_sub(at));
        self.used = Some((m, now_ns));
        self.record.used += 1;
        self.record.count_source(m.replica(), instance, tick);
        self.widen_last_gap(gap_ns, now_ns);
        if m.replica() == self.record.primary {
            (self.in_a_row, self.run_first, self.run_gap_ns) = (0, None, 0);
            self.last_primary = Some((m, now_ns));
            return (Some(m), None);
        }
        self.in_a_row += 1;
        if self.run_first.is_none() {
            self.run_first = Some((m, now_ns));
            self.run_gap_ns = 0;
        }
        self.run_gap_ns = self.run_gap_ns.max(gap_ns);
        let (first, first_ns) = self.run_first.expect("set above");
        if self.in_a_row < SWITCH_MIN_SAMPLES
            || now_ns.saturating_sub(first_ns) < self.switch_after_ns
        {
            return (Some(m), None);
        }
        self.run_first = None;
        let (last_old_tick, last_old_ns, from_instance) =
            self.last_primary.map_or((0, first_ns, 0), |(p, at)| {
                (p.header().tick, at, p.header().instance)
            });
        let s = Switchover {
            from_replica: self.record.primary,
            from_instance,
            to_replica: m.replica(),
            to_instance: instance,
            last_old_tick,
            first_new_tick: first.header().tick,
            first_new_ns: first_ns,
            declared_ns: now_ns,
            switchover_ns: first_ns.saturating_sub(last_old_ns),
            longest_gap_ns: self.run_gap_ns,
        };
        let n = self.record.n_switchovers;
        if n < MAX_SWITCHOVERS {
            self.record.switchovers[n] = s;
        }
        self.record.n_switchovers += 1;
        self.record.primary = m.replica();
        self.last_primary = Some((m, now_ns));
        (self.in_a_row, self.run_gap_ns) = (0, 0);
        (Some(m), Some(s))
    }

    /// The last switch-over's longest gap, while its window lasts.
    fn widen_last_gap(&mut self, gap_ns: u64, now_ns: u64) {
        let n = self.record.n_switchovers;
        if n == 0 || n > MAX_SWITCHOVERS {
            return;
        }
        let s = &mut self.record.switchovers[n - 1];
        if now_ns <= s.declared_ns + GAP_WINDOW_NS {
            s.longest_gap_ns = s.longest_gap_ns.max(gap_ns);
        }
    }
}

#[cfg(test)]
mod tests {
    //! The rule on hand-made answers: first wins, the primary preferred in one poll, nothing
    //! used twice or out of order, the switch-over after `switch_after` in a row, its times,
    //! and disagreements only between answers from the same inputs.

    use uav_msgs::{Actuator, Header};

    use super::*;

    fn cmd(replica: u64, instance: u64, tick: u64, thrust: f64) -> Actuator {
        Actuator {
            header: Header {
                tick,
                instance,
                ..Header::default()
            },
            thrust_n: thrust,
            setpoint_tick: tick / 80 * 80,
            replica,
            ..Actuator::default()
        }
    }

    /// One poll holding `answers`, at `now`: the answer used.
    fn poll(a: &mut Arbiter<Actuator>, answers: &[Actuator], now: u64) -> Option<Actuator> {
        for m in answers {
            a.see(*m);
        }
        a.commit(now).0
    }

    #[test]
    fn the_primary_is_preferred_in_one_poll_and_the_first_answer_wins_across_polls() {
        let mut a = Arbiter::new(1_500);
        let used = poll(&mut a, &[cmd(1, 0, 4, 1.0), cmd(0, 0, 4, 1.0)], 10).unwrap();
        assert_eq!(used.replica, 0);
        // The standby's answer to tick 8 comes a poll before the primary's: it is used, the
        // primary's is late (and compared: equal).
        assert_eq!(poll(&mut a, &[cmd(1, 0, 8, 2.0)], 20).unwrap().replica, 1);
        assert_eq!(poll(&mut a, &[cmd(0, 0, 8, 2.0)], 30), None);
        let r = a.record();
        assert_eq!((r.used, r.late, r.compared, r.disagreements), (2, 2, 2, 0));
        assert_eq!(r.primary, 0, "one answer first is no switch-over");
        // An answer to an older sample than the last used is never used.
        assert_eq!(poll(&mut a, &[cmd(0, 0, 4, 1.0)], 40), None);
    }

    #[test]
    fn a_silent_primary_is_switched_away_from_after_switch_after_and_never_used_again() {
        let mut a = Arbiter::new(1_500);
        for (i, tick) in [4, 8, 12].into_iter().enumerate() {
            let now = 1_000 * (i as u64 + 1);
            poll(&mut a, &[cmd(0, 0, tick, 1.0), cmd(1, 0, tick, 1.0)], now);
        }
        // The primary dies after tick 12: the standby answers 16, 20, 24 alone.
        let mut switched = None;
        for (i, tick) in [16, 20, 24].into_iter().enumerate() {
            let now = 10_000 + 1_000 * i as u64;
            a.see(cmd(1, 0, tick, 1.0));
            let (used, s) = a.commit(now);
            assert_eq!(used.unwrap().replica, 1);
            assert_eq!(s.is_some(), i == 2, "declared once the run lasts 1.5 us");
            switched = switched.or(s);
        }
        let s = switched.expect("a switch-over");
        assert_eq!(
            (
                s.from_replica,
                s.to_replica,
                s.last_old_tick,
                s.first_new_tick
            ),
            (0, 1, 12, 16)
        );
        assert_eq!(s.switchover_ns, 10_000 - 3_000);
        assert_eq!(s.longest_gap_ns, 7_000);
        assert_eq!(a.record().primary, 1);
        // The restarted replica (instance 1) is the standby now: in one poll, the new
        // primary's answer is used.
        let used = poll(&mut a, &[cmd(0, 1, 28, 1.0), cmd(1, 0, 28, 1.0)], 13_000).unwrap();
        assert_eq!(used.replica, 1);
        let sources = a.record().sources();
        let dead = sources
            .iter()
            .find(|s| (s.replica, s.instance) == (0, 0))
            .unwrap();
        assert_eq!((dead.used, dead.last_tick), (3, 12));
        let b = sources.iter().find(|s| s.replica == 1).unwrap();
        assert_eq!((b.used, b.first_tick, b.last_tick), (4, 16, 28));
    }

    #[test]
    fn only_answers_from_the_same_inputs_are_compared_and_a_difference_is_reported_once_per_1000() {
        let mut a = Arbiter::new(1_500);
        // A different setpoint behind the standby's answer: not comparable.
        let mut other_setpoint = cmd(1, 0, 4, 9.0);
        other_setpoint.setpoint_tick = 80;
        let d = [cmd(0, 0, 4, 1.0), other_setpoint].map(|m| a.see(m));
        assert_eq!(d, [None, None]);
        a.commit(1);
        assert_eq!((a.record().compared, a.record().disagreements), (0, 0));
        // The same inputs, one bit apart: reported, then counted silently.
        let nudged = f64::from_bits(1.0f64.to_bits() + 1);
        let mut reports = 0;
        for k in 0..1001u64 {
            let tick = 8 + 4 * k;
            let d = [cmd(0, 0, tick, 1.0), cmd(1, 0, tick, nudged)].map(|m| a.see(m));
            reports += d.iter().flatten().count();
            a.commit(2 + k);
        }
        let r = a.record();
        assert_eq!((r.compared, r.disagreements, reports), (1001, 1001, 2));
        assert_eq!(r.first_disagreement_tick, Some(8));
        // Two failsafe commands: each replica's own failsafe state, not a shared input.
        let failsafe = |replica, torque| Actuator {
            setpoint_failsafe: 1,
            setpoint_tick: 0,
            ..cmd(replica, 0, 9000, torque)
        };
        a.see(failsafe(0, 1.0));
        a.see(failsafe(1, 2.0));
        a.commit(3000);
        assert_eq!(a.record().compared, 1001);
    }
}
