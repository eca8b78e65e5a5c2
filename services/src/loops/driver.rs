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
//!
//! **Heartbeat.** The driver beats the process's heartbeat ([`heartbeat::beat`]) after every
//! return of its wait: each timer release (late ones too), each producer event, and every
//! [`WAIT_SLICE`] of a wait for an event that does not come; lockstep waits beat in
//! [`crate::loops::lockstep_wait::wait_for`]. So a loop that is slow, or that rightly waits for a
//! dead producer, keeps beating; only one that makes no progress at all stops. When the loop
//! ends it says so ([`heartbeat::stopping`]) before writing its files.

use std::path::PathBuf;
use std::time::Duration;

use uav_config::Trigger;
use uav_msgs::{Header, Replicated, Topic, event};
use uav_report::run_files::CycleCounts;
use uav_runtime::clock::now_ns;
use uav_runtime::heartbeat;
use uav_runtime::ipc::{IpcError, Listener};
use uav_runtime::latency::LoopTimer;
use uav_runtime::periodic::{Periodic, Release};
use uav_runtime::shutdown::stop_requested;

use crate::error::CommandError;
use crate::events::Events;
use crate::loops::arbiter::Arbiter;
use crate::loops::far_clock::FarClock;
use crate::loops::freshness::{Arbitrated, Freshness, Input};
use crate::loops::process::{Mode, Overrun, ProcessStats, Started, WAIT_SLICE};
use crate::loops::recorded::{LEAVE_WAIT, RecorderSeen};
use crate::loops::timing_files::{Arbitrated as ArbitrationFigures, Rejected, TimingFiles};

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

impl Schedule {
    /// A controller's schedule: lockstep, or in real time its own timer (`first_release_ns +
    /// k * period_ns`, joined now) or the producer's event (`wake`, with `timeout`).
    pub fn controller(
        mode: Mode,
        trigger: Trigger,
        periodic: impl FnOnce() -> Periodic,
        wake: impl FnOnce() -> Result<Box<dyn Wake>, IpcError>,
        timeout: Duration,
    ) -> Result<Schedule, IpcError> {
        Ok(match (mode, trigger) {
            (Mode::Lockstep, _) => Schedule::Lockstep,
            (Mode::Realtime, Trigger::Timer) => Schedule::Timer(periodic()),
            (Mode::Realtime, Trigger::Event) => Schedule::Event {
                wake: wake()?,
                timeout,
            },
        })
    }
}

/// What a process supplies to the driver.
pub trait Process {
    /// Real time, once per release or wake-up: take what arrived, run the law (fresh inputs) or
    /// the failsafe (stale ones), publish. `Ok(false)` at the end of the flight.
    fn cycle(&mut self, io: &mut Io) -> Result<bool, CommandError>;
    /// Lockstep, once per step: block for the inputs of the next step, then compute and
    /// publish. `Ok(false)` once stopped while waiting (or at the end of the flight).
    fn step(&mut self, io: &mut Io) -> Result<bool, CommandError>;
    /// Samples rejected so far, per input, for the statistics (called once a second inside
    /// the loop: it must not allocate).
    fn rejected(&self) -> Rejected;
    /// A consumer of a hot-standby loop: its arbitration so far (called as `rejected`).
    fn arbitration(&self) -> Option<ArbitrationFigures> {
        None
    }
}

/// The driver's side of one cycle, handed to the process.
pub struct Io<'a> {
    pub events: &'a mut Events,
    timer: &'a mut LoopTimer,
    stats: &'a mut ProcessStats,
    overrun: &'a mut Overrun,
    /// The timer's release of this cycle (real time with a timer trigger).
    pub release: Option<Release>,
    /// The far side's stamps on our clock: every input's age is taken on the clock of its
    /// sample times, the plant's host's.
    pub clock: &'a FarClock,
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
        self.events.rejected(rejected, subject, tick);
        let (fresh, change) = input.check(self.clock.sample_now(now_ns()));
        self.events.transition(change, subject, tick);
        Ok(fresh)
    }

    /// [`Io::poll`] keeping every valid sample, in arrival order, in `into`
    /// ([`Input::poll_each`]); returns the input's freshness and how many samples did not fit.
    pub fn poll_each<T: Topic>(
        &mut self,
        input: &mut Input<T>,
        valid: impl Fn(&T::Msg) -> bool,
        (subject, tick): (u32, u64),
        into: &mut std::collections::VecDeque<T::Msg>,
    ) -> Result<(Freshness<T::Msg>, u64), IpcError> {
        let (rejected, dropped) = input.poll_each(valid, into)?;
        self.events.rejected(rejected, subject, tick);
        let (fresh, change) = input.check(self.clock.sample_now(now_ns()));
        self.events.transition(change, subject, tick);
        Ok((fresh, dropped))
    }

    /// [`Io::poll`] for the answers of a hot-standby loop: `arbiter` picks the answer to use
    /// ([`Input::poll_arbitrated`]); a switch-over and a disagreement are reported as events
    /// with subject the replica concerned (`sources`: the event codes of replicas 0 and 1).
    pub fn poll_arbitrated<T: Topic>(
        &mut self,
        input: &mut Input<T>,
        (valid, arbiter): (impl Fn(&T::Msg) -> bool, &mut Arbiter<T::Msg>),
        (subject, sources): (u32, [u32; 2]),
        tick: u64,
    ) -> Result<Freshness<T::Msg>, IpcError>
    where
        T::Msg: Replicated,
    {
        let now = now_ns();
        let polled = input.poll_arbitrated(valid, arbiter, now)?;
        self.events.rejected(polled.rejected, subject, tick);
        self.report_arbitration(&polled, sources, tick);
        let (fresh, change) = input.check(self.clock.sample_now(now));
        self.events.transition(change, subject, tick);
        Ok(fresh)
    }

    /// Lockstep: the answers of both replicas to one sample (waited for with
    /// [`crate::loops::lockstep_wait::wait_for_each`]): `arbiter` takes the primary's and
    /// compares the other's, reported as [`Io::poll_arbitrated`] reports. Returns the answer
    /// used.
    pub fn arbitrate<M: Replicated>(
        &mut self,
        arbiter: &mut Arbiter<M>,
        answers: [Option<M>; 2],
        (sources, tick): ([u32; 2], u64),
    ) -> Option<M> {
        let disagreement = answers
            .iter()
            .flatten()
            .fold(None, |d, m| arbiter.see(*m).or(d));
        let (used, switchover) = arbiter.commit(now_ns());
        let polled = Arbitrated {
            rejected: 0,
            switchover,
            disagreement,
        };
        self.report_arbitration(&polled, sources, tick);
        used
    }

    /// The events of one arbitration: a switch-over (subject the new primary, value its time
    /// in ms) and a disagreement (subject the replica whose answer came second, value the
    /// input's tick).
    fn report_arbitration(&mut self, polled: &Arbitrated, sources: [u32; 2], tick: u64) {
        let source = |replica: u64| sources[(replica as usize).min(1)];
        if let Some(s) = polled.switchover {
            let ms = crate::loops::process::ns_to_ms(s.switchover_ns);
            self.events.emit(
                event::SWITCHOVER,
                source(s.to_replica),
                ms,
                s.first_new_tick,
            );
        }
        if let Some(d) = polled.disagreement {
            self.events.emit(
                event::REPLICA_DISAGREED,
                source(d.replica),
                d.tick as f64,
                tick,
            );
        }
    }

    /// A cycle released by a sample the plant published at `publish_ns` (an event trigger or
    /// lockstep; the plant's own release is its `now`): its release, for the timing.
    pub fn released_by(&mut self, publish_ns: u64) {
        self.released_at(publish_ns, now_ns());
    }

    /// [`Io::released_by`], the cycle started at `now_ns`.
    fn released_at(&mut self, publish_ns: u64, now_ns: u64) {
        if self.release.is_none() {
            let release_ns = self.clock.sample_to_local(publish_ns);
            self.timer.on_release(release_ns, now_ns, 0);
        }
    }

    /// Counts a lockstep step that started at `now_ns` (real-time cycles are counted by the
    /// driver), released by a sample the plant published at `publish_ns` (the plant's own
    /// step: its start), as [`Io::released_by`]. One clock read for both, the caller's: the
    /// plant steps 4 000 times a simulated second.
    pub fn step_started(&mut self, now_ns: u64, publish_ns: u64) {
        self.stats.counts.cycle(now_ns);
        self.released_at(publish_ns, now_ns);
    }

    /// Busy-waits here when `[testing]` makes this loop overrun; call it just before sending.
    pub fn overrun(&mut self) {
        self.overrun.maybe();
    }

    /// An output was published with `sent`; `ages` are (input index, sample time of the input
    /// it was computed from). Once the plant has said the flight is over, the ages are not
    /// recorded: the plant applies nothing more, and a loop still running on its last sample
    /// until the supervisor stops it would record its growing age as a delay of the flight.
    pub fn published(&mut self, sent: &Header, ages: &[(usize, u64)]) {
        self.timer.on_publish(sent.publish_ns);
        let ages = if self.events.flight_is_over() {
            &[]
        } else {
            ages
        };
        let published_ns = self.clock.sample_now(sent.publish_ns);
        for &(input, sample_ns) in ages {
            self.timer
                .record_input_age(input, published_ns.saturating_sub(sample_ns));
        }
        self.stats.counts.published += 1;
    }

    /// The end of a cycle that published something not timed by [`Io::published`] (the plant's
    /// physics step).
    pub fn cycle_done(&mut self, at_ns: u64, published: u64) {
        self.timer.on_publish(at_ns);
        self.stats.counts.published += published;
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
    /// The configured rate of the loop (Hz; the physics rate for the plant), for the end line.
    pub rate_hz: u32,
    /// Where the statistics and latency files go (none: only the end line is printed).
    pub out: Option<PathBuf>,
    /// How often they are brought up to date (`[realtime] stats_interval_ms`).
    pub stats_interval_ns: u64,
    /// The far side's stamps on our clock (a run split across a link).
    pub clock: FarClock,
    /// The recorder's beat once the process's ports were open: waited past before they go.
    pub recorder: RecorderSeen,
}

impl Driver {
    /// The driver of the loop of started process `s`, at `period_ns`, timing the inputs and
    /// extra metrics named; its deadline and overrun from the configuration, its files in
    /// `out`.
    pub fn new(
        s: &Started,
        schedule: Schedule,
        events: Events,
        period_ns: u64,
        inputs: &[&str],
        extras: &[&str],
        out: Option<PathBuf>,
    ) -> Result<Driver, IpcError> {
        let deadline = Some(s.config.deadline_ns(s.name));
        Ok(Driver {
            schedule,
            timer: LoopTimer::new(s.name, period_ns, deadline, inputs, extras),
            stats: ProcessStats::new(s),
            overrun: Overrun::new(&s.config, s.name),
            events,
            rate_hz: s.config.rate_hz(s.name),
            out,
            stats_interval_ns: s.config.realtime.stats_interval_ms * 1_000_000,
            clock: FarClock::open(&s.ipc, &s.far)?,
            // Every port exists by now: the process's own and its events'.
            recorder: RecorderSeen::now(&s.run_id),
        })
    }

    /// Runs `process` until a stop is requested or it ends, its statistics and latency files
    /// kept up to date every second ([`TimingFiles`]) if there is an output directory; then
    /// writes their last figures, whatever ended the loop, prints its [`Driver::end_line`] and
    /// returns how it ended.
    pub fn run(mut self, process: &mut impl Process) -> Result<(), CommandError> {
        let name = self.stats.name.clone();
        let files_error = |e| {
            CommandError::Failed(format!(
                "{name}: cannot write its statistics and latency files: {e}"
            ))
        };
        let mut files = match &self.out {
            Some(dir) => Some(
                TimingFiles::start(dir, &mut self.timer, &self.stats, self.stats_interval_ns)
                    .map_err(files_error)?,
            ),
            None => None,
        };
        let ended = self.run_loop(process, files.as_mut());
        heartbeat::stopping();
        if !self.recorder.wait(LEAVE_WAIT) {
            eprintln!(
                "{name}: the recorder began no drain in {} s since this process opened its \
                 ports: what it published may be missing from the flight log",
                LEAVE_WAIT.as_secs_f64()
            );
        }
        self.stats.counts.events_failed = self.events.failed();
        let rejected = process.rejected();
        for (input, n) in rejected.iter().flatten() {
            self.stats.rejected.insert(input.to_string(), *n);
        }
        if let Some(f) = files {
            let arbitration = process.arbitration();
            f.finish(&mut self.timer, (self.stats.counts, rejected, arbitration))
                .map_err(files_error)?;
        }
        eprintln!("{}", self.end_line());
        ended.map_err(|e| e.in_process(&name))
    }

    /// What the loop did, in one line: rates, cycles, skipped releases and deadline misses of
    /// the releases (every cycle the timer saw, plus the skipped ones), against the deadline.
    pub fn end_line(&self) -> String {
        let (c, t) = (self.stats.counts, &self.timer);
        let releases = t.cycles() + t.skipped();
        let share = uav_report::latency::miss_percent(t.misses(), releases);
        format!(
            "{}: {} Hz configured, {:.2} Hz measured; {} cycles, {} skipped releases, \
             {} deadline misses of {releases} releases ({share:.2} %, deadline {} us)",
            self.stats.name,
            self.rate_hz,
            c.rate_hz(),
            c.cycles,
            c.skipped_releases,
            t.misses(),
            t.deadline_ns() as f64 / 1e3,
        )
    }

    fn run_loop(
        &mut self,
        process: &mut impl Process,
        mut files: Option<&mut TimingFiles>,
    ) -> Result<(), CommandError> {
        while !stop_requested() {
            if let Some(f) = files.as_deref_mut() {
                let figures = || {
                    let counts = CycleCounts {
                        events_failed: self.events.failed(),
                        ..self.stats.counts
                    };
                    (counts, process.rejected(), process.arbitration())
                };
                f.maybe_hand_off(&mut self.timer, figures, now_ns());
            }
            self.clock.refresh();
            let mut io = Io {
                events: &mut self.events,
                timer: &mut self.timer,
                stats: &mut self.stats,
                overrun: &mut self.overrun,
                release: None,
                clock: &self.clock,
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
                    heartbeat::beat();
                    io.stats.counts.cycle(r.start_ns);
                    io.stats.counts.skipped_releases += r.skipped;
                    io.timer.on_release(r.release_ns, r.start_ns, r.skipped);
                    io.release = Some(r);
                }
                Schedule::Event { wake, timeout } => {
                    if wait_beating(wake.as_ref(), *timeout)? {
                        io.stats.counts.cycle(now_ns());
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

/// Waits for `wake` up to `timeout` in slices of at most [`WAIT_SLICE`], beating the heartbeat
/// after each: however long the timeout, a loop waiting for its producer keeps beating.
fn wait_beating(wake: &dyn Wake, timeout: Duration) -> Result<bool, IpcError> {
    let mut left = timeout;
    loop {
        let slice = left.min(WAIT_SLICE);
        let woken = wake.wait(slice)?;
        heartbeat::beat();
        left = left.saturating_sub(slice);
        if woken || left.is_zero() || stop_requested() {
            return Ok(woken);
        }
    }
}

#[cfg(test)]
mod tests {
    //! The driver with a fake process on real iceoryx2 ports: the order of each cycle, a stale
    //! input reaching the failsafe, and lockstep waiting for its inputs.

    use std::cell::RefCell;
    use std::rc::Rc;

    use uav_config::Config;
    use uav_msgs::{Actuator, ActuatorTopic, Imu, ImuTopic, event};
    use uav_runtime::ipc::{Ipc, Publisher, Wakeup, teardown};

    use super::*;
    use crate::loops::lockstep_wait::{Wait, wait_for};

    /// A run of its own, torn down even when the test fails.
    struct Run(String);
    impl Run {
        fn new(tag: &str) -> Run {
            let id = format!("d{}{tag}", std::process::id() % 100_000);
            teardown(&id);
            Run(id)
        }
    }
    impl Drop for Run {
        fn drop(&mut self) {
            teardown(&self.0);
        }
    }

    type Log = Rc<RefCell<Vec<String>>>;

    /// Reads the IMU, answers with an actuator command: the law on a fresh sample, the
    /// failsafe on a stale one; stops after `cycles`.
    struct Fake {
        imu: Input<ImuTopic>,
        out: Publisher<ActuatorTopic>,
        log: Log,
        cycles: u64,
        lockstep: Option<Listener<ImuTopic>>,
    }

    impl Fake {
        fn say(&self, what: impl Into<String>) {
            self.log.borrow_mut().push(what.into());
        }

        fn answer(&mut self, io: &mut Io, m: &Imu, what: &str) -> Result<(), CommandError> {
            self.say(format!("{what} {}", m.header.tick));
            let sent = self.out.send(Actuator {
                header: m.header,
                ..Default::default()
            })?;
            self.say("publish");
            io.published(&sent, &[(0, m.header.sample_ns)]);
            Ok(())
        }
    }

    impl Process for Fake {
        fn cycle(&mut self, io: &mut Io) -> Result<bool, CommandError> {
            self.say("cycle");
            let log = self.log.clone();
            let valid = |m: &Imu| {
                log.borrow_mut().push("validate".into());
                m.omega_rad_s.iter().all(|w| w.is_finite())
            };
            match io.poll(&mut self.imu, valid, event::INPUT_IMU, 0)? {
                Freshness::Fresh(m) => self.answer(io, &m, "law")?,
                Freshness::Stale { last, .. } => self.answer(io, &last, "failsafe")?,
                Freshness::Missing => self.say("missing"),
            }
            self.cycles -= 1;
            Ok(self.cycles > 0)
        }

        fn step(&mut self, io: &mut Io) -> Result<bool, CommandError> {
            let listener = self.lockstep.as_ref().unwrap();
            let Some(m) = wait_for(
                &mut self.imu,
                listener,
                |_| true,
                |_| true,
                &[],
                Wait::BLOCK,
            )?
            else {
                return Ok(false);
            };
            io.step_started(now_ns(), m.header.publish_ns);
            self.say(format!("got {}", m.header.tick));
            self.answer(io, &m, "law")?;
            self.cycles -= 1;
            Ok(self.cycles > 0)
        }

        fn rejected(&self) -> Rejected {
            [Some(("imu", self.imu.rejected)), None]
        }
    }

    fn imu(tick: u64, sample_ns: u64, omega: f64) -> Imu {
        Imu {
            header: uav_msgs::Header {
                tick,
                sample_ns,
                ..Default::default()
            },
            omega_rad_s: [omega, 0.0, 0.0],
            ..Default::default()
        }
    }

    fn driver(ipc: &Ipc, schedule: Schedule, out: &std::path::Path) -> Driver {
        Driver {
            schedule,
            timer: LoopTimer::new("fake", 1_000_000, None, &["imu"], &[]),
            stats: ProcessStats(uav_report::run_files::ProcessStats {
                name: "fake".into(),
                ..Default::default()
            }),
            overrun: Overrun::new(&Config::default(), "fake"),
            events: Events::new(ipc, event::SOURCE_ATTITUDE).unwrap(),
            rate_hz: 1000,
            out: Some(out.to_path_buf()),
            stats_interval_ns: 1_000_000_000,
            clock: FarClock::local(),
            // A run without a recorder: nothing to wait for.
            recorder: RecorderSeen::now("norecorder"),
        }
    }

    fn stats(dir: &std::path::Path) -> serde_json::Value {
        let text = std::fs::read_to_string(dir.join("fake.stats.json")).unwrap();
        serde_json::from_str(&text).unwrap()
    }

    fn scratch(tag: &str) -> std::path::PathBuf {
        let d = uav_runtime::scratch_path(&format!("driver-{tag}"));
        let _ = std::fs::remove_dir_all(&d);
        uav_runtime::make_dir(&d).unwrap();
        d
    }

    #[test]
    fn each_cycle_polls_validates_computes_publishes_then_is_timed_and_a_stale_input_reaches_the_failsafe()
     {
        let run = Run::new("ord");
        let ipc = Ipc::new(&run.0, "fake").unwrap();
        let mut producer = ipc.publisher::<ImuTopic>(Wakeup::Silent).unwrap();
        let log: Log = Rc::default();
        let mut fake = Fake {
            // 10 s: fresh whatever the host does between send and cycle
            imu: Input::new(ipc.subscriber::<ImuTopic>().unwrap(), Some(10_000_000_000)),
            out: ipc.publisher::<ActuatorTopic>(Wakeup::Silent).unwrap(),
            log: log.clone(),
            cycles: 1,
            lockstep: None,
        };
        let dir = scratch("ord");
        let periodic = || Schedule::Timer(Periodic::new(1_000_000, now_ns() + 1_000_000, 0));
        // A fresh sample and a malformed one: validated each, the law on the valid one.
        producer.send(imu(7, now_ns(), 1.0)).unwrap();
        producer.send(imu(8, now_ns(), f64::NAN)).unwrap();
        driver(&ipc, periodic(), &dir).run(&mut fake).unwrap();
        assert_eq!(
            *log.borrow(),
            ["cycle", "validate", "validate", "law 7", "publish"]
        );
        let s = stats(&dir);
        assert_eq!(s["cycles"], 1);
        assert_eq!(s["published"], 1);
        assert_eq!(s["rejected"]["imu"], 1);
        // timed: the cycle's execution and input age, and a response for it and for every
        // release the host made it skip (back-filled)
        let lat = std::fs::read_to_string(dir.join("fake.latency.json")).unwrap();
        let lat: serde_json::Value = serde_json::from_str(&lat).unwrap();
        let (m, skipped) = (&lat["loops"][0]["metrics"], &lat["loops"][0]["skipped"]);
        assert_eq!(m["execution"]["n"], 1, "{lat}");
        assert_eq!(m["input_age_imu"]["n"], 1, "{lat}");
        assert_eq!(
            m["response"]["n"].as_u64(),
            skipped.as_u64().map(|k| k + 1),
            "{lat}"
        );
        // A sample 100 s old against the 10 s timeout: the failsafe.
        log.borrow_mut().clear();
        fake.cycles = 1;
        producer
            .send(imu(9, now_ns().saturating_sub(100_000_000_000), 1.0))
            .unwrap();
        driver(&ipc, periodic(), &dir).run(&mut fake).unwrap();
        assert_eq!(
            *log.borrow(),
            ["cycle", "validate", "failsafe 9", "publish"]
        );
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn lockstep_waits_for_each_input_before_it_computes() {
        let run = Run::new("ls");
        let ipc = Ipc::new(&run.0, "fake").unwrap();
        let log: Log = Rc::default();
        let mut fake = Fake {
            imu: Input::new(ipc.subscriber::<ImuTopic>().unwrap(), None),
            out: ipc.publisher::<ActuatorTopic>(Wakeup::Silent).unwrap(),
            log: log.clone(),
            cycles: 3,
            lockstep: Some(ipc.listener::<ImuTopic>().unwrap()),
        };
        // The producer sends ticks 0, 1, 2, each after the answer to the one before.
        let id = run.0.clone();
        let producer = std::thread::spawn(move || {
            let ipc = Ipc::new(&id, "producer").unwrap();
            let mut p = ipc.publisher::<ImuTopic>(Wakeup::Notify).unwrap();
            let mut answers = ipc.subscriber::<ActuatorTopic>().unwrap();
            let mut sent_at = Vec::new();
            for tick in 0..3 {
                std::thread::sleep(Duration::from_millis(30));
                sent_at.push(now_ns());
                p.send(imu(tick, now_ns(), 0.0)).unwrap();
                let t0 = std::time::Instant::now();
                while answers.latest().unwrap().is_none() {
                    assert!(
                        t0.elapsed() < Duration::from_secs(20),
                        "no answer to {tick}"
                    );
                    std::thread::sleep(Duration::from_millis(1));
                }
            }
            sent_at
        });
        let dir = scratch("ls");
        driver(&ipc, Schedule::Lockstep, &dir)
            .run(&mut fake)
            .unwrap();
        producer.join().unwrap();
        assert_eq!(
            *log.borrow(),
            [
                "got 0", "law 0", "publish", "got 1", "law 1", "publish", "got 2", "law 2",
                "publish"
            ]
        );
        let s = stats(&dir);
        assert_eq!(s["cycles"], 3);
        assert_eq!(s["published"], 3);
        let _ = std::fs::remove_dir_all(&dir);
    }
}
