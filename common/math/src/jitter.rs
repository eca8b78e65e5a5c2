//! Command delays drawn per cycle, for the jitter simulation: the
//! single-process simulation ([`crate::sim`]) with every setpoint and every
//! actuator command taking effect a drawn number of physics ticks after the
//! sensor sample it was computed from, instead of at once.
//!
//! A delay is drawn for each command from a [`DelaySchedule`]: a constant, an
//! empirical distribution (a latency histogram rounded to physics ticks), or
//! a sequence of distributions, one per recorded interval, so that a noisy
//! second of the recording is a noisy second of the simulated flight (the
//! burst variant). Draws are a pure function of a seed, the sample's tick and
//! the loop ([`crate::noise::Noise`]): a run is reproducible.
//!
//! A [`DelayLine`] holds the commands in flight; at each tick the newest
//! command that has arrived (by the tick of its sample) wins, and an older
//! one arriving after it is dropped, as the stack's latest-value topics do.

use crate::noise::Noise;

/// An empirical distribution of delays in physics ticks.
#[derive(Debug, Clone, PartialEq)]
pub struct DelayDistribution {
    /// Distinct delays, increasing, with the cumulative count up to each.
    ticks: Vec<u64>,
    cumulative: Vec<u64>,
}

impl DelayDistribution {
    /// From `(delay in ticks, count)` pairs in any order; `None` if every count is zero.
    pub fn from_counts(counts: impl IntoIterator<Item = (u64, u64)>) -> Option<Self> {
        let mut pairs: Vec<(u64, u64)> = counts.into_iter().filter(|&(_, c)| c > 0).collect();
        pairs.sort_unstable();
        let mut ticks: Vec<u64> = Vec::new();
        let mut cumulative: Vec<u64> = Vec::new();
        let mut total = 0u64;
        for (t, c) in pairs {
            total += c;
            if ticks.last() == Some(&t) {
                *cumulative.last_mut().unwrap() = total;
            } else {
                ticks.push(t);
                cumulative.push(total);
            }
        }
        (total > 0).then_some(Self { ticks, cumulative })
    }

    /// Every draw is `ticks`.
    pub fn constant(ticks: u64) -> Self {
        Self {
            ticks: vec![ticks],
            cumulative: vec![1],
        }
    }

    /// The delay at quantile `u` in (0, 1): the least delay whose cumulative share reaches `u`.
    pub fn quantile(&self, u: f64) -> u64 {
        let total = *self.cumulative.last().unwrap();
        let rank = (u * total as f64).ceil().clamp(1.0, total as f64) as u64;
        let i = self.cumulative.partition_point(|&c| c < rank);
        self.ticks[i]
    }

    pub fn max_ticks(&self) -> u64 {
        *self.ticks.last().unwrap()
    }

    pub fn samples(&self) -> u64 {
        *self.cumulative.last().unwrap()
    }
}

/// How one loop's delays are drawn.
#[derive(Debug, Clone, PartialEq)]
pub enum DelaySchedule {
    /// Every command from one distribution.
    Drawn(DelayDistribution),
    /// The command of a sample at time `t` from interval `floor(t / interval_ticks)` (cycling
    /// through the recorded intervals if the flight is longer than the recording).
    Burst {
        intervals: Vec<DelayDistribution>,
        interval_ticks: u64,
    },
}

impl DelaySchedule {
    fn draw(&self, u: f64, sample_tick: u64) -> u64 {
        match self {
            DelaySchedule::Drawn(d) => d.quantile(u),
            DelaySchedule::Burst {
                intervals,
                interval_ticks,
            } => {
                let i = (sample_tick / interval_ticks.max(&1)) as usize % intervals.len();
                intervals[i].quantile(u)
            }
        }
    }
}

/// Which loop's command a delay is for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Channel {
    /// Camera sample to setpoint at the attitude loop.
    Position = 0,
    /// IMU sample to command applied at the plant.
    Attitude = 1,
}

/// The delays of both loops, and the seed of their draws.
#[derive(Debug, Clone, PartialEq)]
pub struct CommandDelays {
    pub position: DelaySchedule,
    pub attitude: DelaySchedule,
    noise: Noise,
}

impl CommandDelays {
    pub fn new(position: DelaySchedule, attitude: DelaySchedule, seed: u64) -> Self {
        Self {
            position,
            attitude,
            noise: Noise::new(seed),
        }
    }

    /// The delay of the command computed from the sample at `sample_tick`.
    pub fn ticks(&self, channel: Channel, sample_tick: u64) -> u64 {
        let u = self.noise.uniform(sample_tick, channel as u64);
        match channel {
            Channel::Position => self.position.draw(u, sample_tick),
            Channel::Attitude => self.attitude.draw(u, sample_tick),
        }
    }
}

/// Commands in flight from one loop to its consumer.
#[derive(Debug, Clone, Default)]
pub struct DelayLine<T> {
    /// `(arrival tick, sample tick, command)`.
    pending: Vec<(u64, u64, T)>,
    /// The sample tick of the command in use.
    in_use: Option<u64>,
    dropped: u64,
}

impl<T: Copy> DelayLine<T> {
    pub fn new() -> Self {
        Self {
            pending: Vec::new(),
            in_use: None,
            dropped: 0,
        }
    }

    /// A command computed from the sample at `sample_tick`, arriving at `arrival_tick`.
    pub fn send(&mut self, sample_tick: u64, arrival_tick: u64, command: T) {
        self.pending.push((arrival_tick, sample_tick, command));
    }

    /// The newest command (by sample) that has arrived by `now` and is newer than the one in
    /// use; the others that arrived are dropped.
    pub fn deliver(&mut self, now: u64) -> Option<T> {
        let mut newest: Option<(u64, T)> = None;
        let in_use = self.in_use;
        let mut dropped = 0;
        self.pending.retain(|&(arrival, sample, command)| {
            if arrival > now {
                return true;
            }
            if in_use.is_none_or(|u| sample > u) && newest.is_none_or(|(s, _)| sample > s) {
                if newest.is_some() {
                    dropped += 1;
                }
                newest = Some((sample, command));
            } else {
                dropped += 1;
            }
            false
        });
        self.dropped += dropped;
        let (sample, command) = newest?;
        self.in_use = Some(sample);
        Some(command)
    }

    /// Commands that arrived after a newer one (never used).
    pub fn dropped(&self) -> u64 {
        self.dropped
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_follow_the_counts() {
        let d = DelayDistribution::from_counts([(4, 1), (1, 8), (2, 1), (1, 0)]).unwrap();
        assert_eq!(d.samples(), 10);
        assert_eq!(d.quantile(1e-9), 1);
        assert_eq!(d.quantile(0.8), 1);
        assert_eq!(d.quantile(0.85), 2);
        assert_eq!(d.quantile(0.95), 4);
        assert_eq!(d.max_ticks(), 4);
        assert!(DelayDistribution::from_counts([(3, 0)]).is_none());
    }

    #[test]
    fn draws_cover_the_distribution_in_proportion() {
        let d = DelayDistribution::from_counts([(0, 900), (10, 100)]).unwrap();
        let delays =
            CommandDelays::new(DelaySchedule::Drawn(d.clone()), DelaySchedule::Drawn(d), 7);
        let late = (0..100_000)
            .filter(|&k| delays.ticks(Channel::Attitude, k) == 10)
            .count();
        assert!((9_000..11_000).contains(&late), "{late}");
        // The two loops draw independently.
        let both = (0..100_000)
            .filter(|&k| {
                delays.ticks(Channel::Attitude, k) == 10 && delays.ticks(Channel::Position, k) == 10
            })
            .count();
        assert!((700..1_300).contains(&both), "{both}");
    }

    #[test]
    fn a_burst_schedule_uses_the_interval_of_the_sample() {
        let quiet = DelayDistribution::constant(1);
        let noisy = DelayDistribution::constant(9);
        let s = DelaySchedule::Burst {
            intervals: vec![quiet, noisy],
            interval_ticks: 100,
        };
        assert_eq!(s.draw(0.5, 99), 1);
        assert_eq!(s.draw(0.5, 100), 9);
        assert_eq!(s.draw(0.5, 250), 1);
    }

    #[test]
    fn the_newest_arrived_command_wins_and_an_older_late_one_is_dropped() {
        let mut line = DelayLine::new();
        line.send(0, 5, 'a');
        line.send(1, 3, 'b');
        assert_eq!(line.deliver(2), None);
        assert_eq!(line.deliver(3), Some('b'));
        // 'a' (sample 0) arrives after 'b' (sample 1): never used.
        assert_eq!(line.deliver(5), None);
        assert_eq!(line.dropped(), 1);
        line.send(2, 6, 'c');
        line.send(3, 6, 'd');
        assert_eq!(line.deliver(6), Some('d'));
        assert_eq!(line.dropped(), 2);
    }
}
