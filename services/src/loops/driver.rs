//! The loop of every process, written once (in the spirit of copper-rs's runtime, which owns the
//! loop and calls a task's `process`): the release (a timer on the absolute grid, a producer's
//! event, or lockstep), the timing of each cycle, the statistics and the files they are written
//! to, the `[testing]` overrun, and the stop. A process supplies what only it knows, through
//! [`Process`]: its inputs, its law, its failsafe and what it publishes.
//!
//! Real time, each release: the driver waits (timer: [`Periodic::wait`]; event: the producer's
//! notification, with a timeout so that a dead producer's silence is still noticed), counts the
//! cycle and, for a timer, times its release; then [`Process::cycle`] polls its inputs
//! ([`Io::poll`]: every queued sample validated, rejections and freshness changes reported),
//! runs its law or failsafe and publishes ([`Io::released_by`] for an event-released cycle,
//! [`Io::published`] after each send). Lockstep: [`Process::step`] blocks for the inputs of the
//! next step (the lockstep handoff), then computes and publishes the same way. Whatever ends the
//! loop (a stop, the end of the flight, an error, a divergence), the statistics and the
//! latency files are written.

use std::path::PathBuf;
use std::time::Duration;

use uav_msgs::{Header, Topic};
use uav_runtime::clock::now_ns;
use uav_runtime::ipc::{IpcError, Listener};
use uav_runtime::latency::LoopTimer;
use uav_runtime::periodic::{Periodic, Release};
use uav_runtime::shutdown::stop_requested;

use crate::error::CommandError;
use crate::events::Events;
use crate::loops::freshness::{Freshness, Input};
use crate::loops::process::{Overrun, ProcessStats, write_timing};

/// Wake-ups of an event-triggered loop (a topic's [`Listener`], or a fake in tests).
pub trait Wake {
    /// Blocks until notified (true) or `timeout` passes (false).
    fn wait(&self, timeout: Duration) -> Result<bool, IpcError>;
}

impl<T: Topic> Wake for Listener<T> {
    fn wait(&self, timeout: Duration) -> Result<bool, IpcError> {
        Listener::wait(self, timeout)
    }
}

/// What releases the loop.
pub enum Schedule {
    /// Real time, on the absolute grid of the [`Periodic`].
    Timer(Periodic),
    /// Real time, woken by the producer's event; after `timeout` without one the loop runs
    /// anyway, so that it sees its input go stale.
    Event {
        wake: Box<dyn Wake>,
        timeout: Duration,
    },
    /// Lockstep: [`Process::step`] blocks for its inputs.
    Lockstep,
}

/// What a process supplies to the driver.
pub trait Process {
    /// Real time, once per release or wake-up: take what arrived, run the law (fresh inputs) or
    /// the failsafe (stale ones), publish. `Ok(false)` at the end of the flight.
    fn cycle(&mut self, io: &mut Io) -> Result<bool, CommandError>;
    /// Lockstep, once per step: block for the inputs of the next step, then compute and
    /// publish. `Ok(false)` once stopped while waiting (or at the end of the flight).
    fn step(&mut self, io: &mut Io) -> Result<bool, CommandError>;
    /// Samples rejected so far, per input, for the statistics.
    fn rejected(&self) -> Vec<(&'static str, u64)>;
}

/// The driver's side of one cycle, handed to the process.
pub struct Io<'a> {
    pub events: &'a mut Events,
    timer: &'a mut LoopTimer,
    stats: &'a mut ProcessStats,
    overrun: &'a mut Overrun,
    /// The timer's release of this cycle (real time with a timer trigger).
    pub release: Option<Release>,
}

impl Io<'_> {
    /// Polls `input` (every queued sample checked by `valid`, the newest valid one kept),
    /// reports rejected samples and a change of freshness as events about `subject` at physics
    /// tick `tick`, and returns its freshness now.
    pub fn poll<T: Topic>(
        &mut self,
        input: &mut Input<T>,
        valid: impl Fn(&T::Msg) -> bool,
        subject: u32,
        tick: u64,
    ) -> Result<Freshness<T::Msg>, IpcError> {
        let rejected = input.poll(valid)?;
        self.events.rejected(rejected, subject, tick)?;
        let (fresh, change) = input.check(now_ns());
        self.events.transition(change, subject, tick)?;
        Ok(fresh)
    }

    /// A cycle released by a sample published at `publish_ns` (an event trigger or lockstep):
    /// its release, for the timing.
    pub fn released_by(&mut self, publish_ns: u64) {
        if self.release.is_none() {
            self.timer.on_release(publish_ns, now_ns(), 0);
        }
    }

    /// Counts a lockstep step (real-time cycles are counted by the driver).
    pub fn step_started(&mut self) {
        self.stats.cycle(now_ns());
    }

    /// Busy-waits here when `[testing]` makes this loop overrun; call it just before sending.
    pub fn overrun(&mut self) {
        self.overrun.maybe();
    }

    /// An output was published with `sent`; `ages` are (input index, sample time of the input
    /// it was computed from).
    pub fn published(&mut self, sent: &Header, ages: &[(usize, u64)]) {
        self.timer.on_publish(sent.publish_ns);
        for &(input, sample_ns) in ages {
            self.timer
                .record_input_age(input, sent.publish_ns.saturating_sub(sample_ns));
        }
        self.stats.published += 1;
    }

    /// The end of a cycle that published something not timed by [`Io::published`] (the plant's
    /// physics step).
    pub fn cycle_done(&mut self, at_ns: u64, published: u64) {
        self.timer.on_publish(at_ns);
        self.stats.published += published;
    }

    /// A metric of the loop's timer (the plant's end-to-end figures).
    pub fn timer(&mut self) -> &mut LoopTimer {
        self.timer
    }
}

/// One process's loop: its schedule, timer, statistics, overrun and events.
pub struct Driver {
    pub schedule: Schedule,
    pub timer: LoopTimer,
    pub stats: ProcessStats,
    pub overrun: Overrun,
    pub events: Events,
    /// Where the statistics and latency files go (none: printed).
    pub out: Option<PathBuf>,
}

impl Driver {
    /// Runs `process` until a stop is requested or it ends; then writes the statistics and
    /// the latency files, whatever ended the loop, and returns how it ended.
    pub fn run(mut self, process: &mut impl Process) -> Result<(), CommandError> {
        let started_ns = now_ns();
        let ended = self.run_loop(process);
        for (input, n) in process.rejected() {
            self.stats.rejected.insert(input.to_string(), n);
        }
        let name = self.stats.name.clone();
        write_timing(self.out.as_deref(), &name, &self.timer, started_ns)?;
        self.stats.finish(self.out.as_deref())?;
        ended.map_err(|e| e.in_process(&name))
    }

    fn run_loop(&mut self, process: &mut impl Process) -> Result<(), CommandError> {
        while !stop_requested() {
            let mut io = Io {
                events: &mut self.events,
                timer: &mut self.timer,
                stats: &mut self.stats,
                overrun: &mut self.overrun,
                release: None,
            };
            match &mut self.schedule {
                Schedule::Lockstep => {
                    if !process.step(&mut io)? {
                        break;
                    }
                    continue;
                }
                Schedule::Timer(periodic) => {
                    let r = periodic.wait();
                    io.stats.cycle(r.start_ns);
                    io.stats.skipped_releases += r.skipped;
                    io.timer.on_release(r.release_ns, r.start_ns, r.skipped);
                    io.release = Some(r);
                }
                Schedule::Event { wake, timeout } => {
                    if wake.wait(*timeout)? {
                        io.stats.cycle(now_ns());
                    }
                }
            }
            if !process.cycle(&mut io)? {
                break;
            }
        }
        Ok(())
    }
}
