//! The files a loop's timing and counts go to, kept up to date while it runs: once a second
//! the driver hands what the loop recorded ([`Snapshot`]: the histograms of the interval, the
//! counters) to a writer thread, which appends the interval to each metric's `.hlog` and
//! rewrites `<name>.latency.json`, the `.hgrm` files and `<name>.stats.json` from the sum so
//! far. So a killed process loses at most its last second of figures, and its files say up to
//! when they count (`recorded_until_ns`, `complete`).
//!
//! The hand-off never allocates and never blocks the loop: two boxed snapshots go round between
//! the loop and the writer over bounded channels; the loop swaps its histograms with an emptied
//! one ([`LoopTimer::take_interval`]) when the writer has given one back, and otherwise tries
//! again on its next cycle (the interval just gets longer). The writer runs under the ordinary
//! scheduler at nice 10, so that compressing and writing never delays the loop on its core.
//!
//! The writer also publishes each interval's figures for `uav-stack top`
//! ([`uav_runtime::live_stats`]): percentiles of the histograms it was handed anyway, so the
//! loop does nothing more for them.

use std::io;
use std::path::{Path, PathBuf};
use std::sync::mpsc::{Receiver, SyncSender, TryRecvError, sync_channel};
use std::thread::JoinHandle;
use std::time::{Duration, SystemTime};

use uav_report::latency::{IntervalLogFile, metric_stem, write_report_files};
use uav_report::run_files::{
    AnswerSource, Arbitration, CycleCounts, ProcessStats, SwitchoverRecord,
};
use uav_runtime::clock::now_ns;
use uav_runtime::latency::{Interval, LoopTimer};
use uav_runtime::live_stats::{self, Figures, InputAge};

use crate::loops::arbiter::{MAX_SOURCES, MAX_SWITCHOVERS, Record};

/// Inputs whose rejections a process counts, at most.
pub const MAX_INPUTS: usize = 2;

/// Rejected samples per input, `(input, count)`, without allocating (unused entries `None`).
pub type Rejected = [Option<(&'static str, u64)>; MAX_INPUTS];

/// What the loop hands over: one interval of its histograms and its counters at the end of it.
pub struct Snapshot {
    pub interval: Interval,
    pub counts: CycleCounts,
    pub rejected: Rejected,
    pub arbitration: Option<Arbitrated>,
}

/// A consumer's arbitration of a hot-standby loop's answers: the input, the event codes of the
/// two replicas' names, the record.
pub type Arbitrated = (&'static str, [&'static str; 2], Record);

/// The counters a loop hands over: cycles, rejections, arbitration.
pub type Figures3 = (CycleCounts, Rejected, Option<Arbitrated>);

/// The writer thread of one loop and the loop's side of the hand-off.
pub struct TimingFiles {
    empty: Receiver<Box<Snapshot>>,
    filled: Option<SyncSender<Box<Snapshot>>>,
    writer: Option<JoinHandle<io::Result<()>>>,
    /// How often the loop hands its figures over (`[realtime] stats_interval_ms`).
    interval_ns: u64,
    next_ns: u64,
}

impl TimingFiles {
    /// Creates the interval logs of `timer`'s metrics in `dir` and starts the writer, which
    /// writes `stats` (the process's identity: name, pid, instance, t0, rt lines) with the
    /// counts of each snapshot, every `interval_ns`. The first interval starts now.
    pub fn start(
        dir: &Path,
        timer: &mut LoopTimer,
        stats: &ProcessStats,
        interval_ns: u64,
    ) -> io::Result<Self> {
        uav_runtime::make_dir(dir)?;
        let now = now_ns();
        // Interval times count from physics tick 0 (its wall-clock time), for every instance.
        let base = if stats.t0_ns >= now {
            SystemTime::now() + Duration::from_nanos(stats.t0_ns - now)
        } else {
            SystemTime::now() - Duration::from_nanos(now - stats.t0_ns)
        };
        let mut logs = Vec::new();
        for m in timer.metrics() {
            let stem = metric_stem(&stats.name, timer.name(), &m.name);
            logs.push(IntervalLogFile::create(
                &dir.join(format!("{stem}.hlog")),
                &stem,
                base,
            )?);
        }
        let (filled_tx, filled_rx) = sync_channel::<Box<Snapshot>>(2);
        let (empty_tx, empty_rx) = sync_channel::<Box<Snapshot>>(2);
        for _ in 0..2 {
            empty_tx
                .send(Box::new(Snapshot {
                    interval: timer.new_interval(),
                    counts: CycleCounts::default(),
                    rejected: [None; MAX_INPUTS],
                    arbitration: None,
                }))
                .expect("the channel holds two");
        }
        timer.begin_intervals(now);
        // The instance's statistics exist from its first cycle on, with nothing counted yet.
        let mut stats = stats.clone();
        stats.recorded_until_ns = now;
        stats.write(dir).map_err(io::Error::from)?;
        let writer = Writer {
            dir: dir.to_path_buf(),
            logs,
            sum: timer.clone(),
            stats,
            first_ns: now,
        };
        let thread = std::thread::Builder::new()
            .name(format!("{}-files", writer.stats.name))
            .spawn(move || writer.run(filled_rx, empty_tx))?;
        Ok(TimingFiles {
            empty: empty_rx,
            filled: Some(filled_tx),
            writer: Some(thread),
            interval_ns,
            next_ns: now + interval_ns,
        })
    }

    /// Once a cycle: when an interval has passed since the last hand-off, hands the interval
    /// and the counters (`figures`, asked for only then) to the writer if it has a snapshot
    /// free (else tries next cycle). Never allocates, never blocks.
    #[inline]
    pub fn maybe_hand_off(
        &mut self,
        timer: &mut LoopTimer,
        figures: impl FnOnce() -> Figures3,
        now: u64,
    ) {
        if now < self.next_ns {
            return;
        }
        let Ok(mut snap) = self.empty.try_recv() else {
            return;
        };
        timer.take_interval(&mut snap.interval, now);
        (snap.counts, snap.rejected, snap.arbitration) = figures();
        if let Some(tx) = &self.filled {
            // Full or gone: the writer failed, which `finish` reports.
            let _ = tx.try_send(snap);
        }
        self.next_ns = now + self.interval_ns;
    }

    /// The loop has ended: hands over the last interval (waiting for the writer if need be),
    /// lets the writer mark the figures complete, and returns its first error.
    pub fn finish(
        mut self,
        timer: &mut LoopTimer,
        (counts, rejected, arbitration): Figures3,
    ) -> io::Result<()> {
        let now = now_ns();
        let snap = match self.empty.try_recv() {
            Ok(s) => Some(s),
            Err(TryRecvError::Empty) => self.empty.recv().ok(),
            Err(TryRecvError::Disconnected) => None,
        };
        if let (Some(mut snap), Some(tx)) = (snap, self.filled.take()) {
            timer.take_interval(&mut snap.interval, now);
            snap.counts = counts;
            snap.rejected = rejected;
            snap.arbitration = arbitration;
            let _ = tx.send(snap);
        }
        self.filled = None;
        match self.writer.take().map(JoinHandle::join) {
            Some(Ok(result)) => result,
            Some(Err(_)) => Err(io::Error::other("the timing writer thread panicked")),
            None => Ok(()),
        }
    }
}

/// The CPU time of this process so far (s).
fn process_cpu_s() -> f64 {
    let mut t = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes the timespec we own.
    if unsafe { libc::clock_gettime(libc::CLOCK_PROCESS_CPUTIME_ID, &mut t) } != 0 {
        return 0.0;
    }
    t.tv_sec as f64 + t.tv_nsec as f64 * 1e-9
}

/// The arbitration record as `stats.json` says it, replicas by name (`names[replica]`).
fn arbitration_file(input: &str, names: [&str; 2], r: &Record) -> Arbitration {
    let name = |replica: u64| names[(replica as usize).min(1)].to_string();
    Arbitration {
        input: input.to_string(),
        primary: name(r.primary),
        used: r.used,
        late: r.late,
        compared: r.compared,
        disagreements: r.disagreements,
        first_disagreement_tick: r.first_disagreement_tick,
        switchovers: r
            .switchovers()
            .iter()
            .map(|s| SwitchoverRecord {
                from: name(s.from_replica),
                from_instance: s.from_instance,
                to: name(s.to_replica),
                to_instance: s.to_instance,
                last_old_tick: s.last_old_tick,
                first_new_tick: s.first_new_tick,
                first_new_ns: s.first_new_ns,
                declared_ns: s.declared_ns,
                switchover_ms: s.switchover_ns as f64 / 1e6,
                longest_gap_ms: s.longest_gap_ns as f64 / 1e6,
            })
            .collect(),
        switchovers_not_listed: r.n_switchovers.saturating_sub(MAX_SWITCHOVERS) as u64,
        sources: r
            .sources()
            .iter()
            .map(|s| AnswerSource {
                replica: name(s.replica),
                instance: s.instance,
                used: s.used,
                first_tick: s.first_tick,
                last_tick: s.last_tick,
            })
            .collect(),
        sources_not_listed: r.n_sources.saturating_sub(MAX_SOURCES) as u64,
    }
}

/// The writer thread's state: the interval logs, the sum of the intervals so far, the stats.
struct Writer {
    dir: PathBuf,
    logs: Vec<IntervalLogFile>,
    sum: LoopTimer,
    stats: ProcessStats,
    first_ns: u64,
}

impl Writer {
    fn run(
        mut self,
        filled: Receiver<Box<Snapshot>>,
        empty: SyncSender<Box<Snapshot>>,
    ) -> io::Result<()> {
        uav_runtime::rt::background_scheduling_for_this_thread();
        while let Ok(mut snap) = filled.recv() {
            self.write(&snap)?;
            snap.interval.clear();
            // The loop may have ended meanwhile.
            let _ = empty.send(snap);
        }
        // The loop ended (its last snapshot was the last one sent): the figures are complete.
        self.stats.complete = true;
        self.write_stats()
    }

    fn write(&mut self, snap: &Snapshot) -> io::Result<()> {
        let iv = &snap.interval;
        let t0 = self.stats.t0_ns;
        let start = iv.start_ns.max(t0);
        let (from, length) = (
            Duration::from_nanos(start - t0),
            Duration::from_nanos(iv.end_ns.saturating_sub(start)),
        );
        // First, so that `uav-stack top` sees the interval before the files are written.
        self.show_live(snap);
        for (log, h) in self.logs.iter_mut().zip(&iv.hists) {
            log.append(h, from, length)?;
        }
        self.sum.absorb(iv);
        let ran = Duration::from_nanos(iv.end_ns.saturating_sub(self.first_ns));
        write_report_files(&self.dir, &self.stats.name, &[&self.sum], ran)?;
        self.stats.counts = snap.counts;
        for (input, n) in snap.rejected.iter().flatten() {
            self.stats.rejected.insert(input.to_string(), *n);
        }
        self.stats.recorded_until_ns = iv.end_ns;
        self.stats.cpu_s = process_cpu_s();
        if let Some((input, names, record)) = &snap.arbitration {
            self.stats.arbitration = Some(arbitration_file(input, *names, record));
        }
        self.write_stats()
    }

    /// Publishes the interval's figures for `uav-stack top` ([`live_stats`]); call it before
    /// the interval is absorbed and its counts taken (the interval's misses and cycles are the
    /// difference from the totals before it).
    fn show_live(&self, snap: &Snapshot) {
        let iv = &snap.interval;
        let mut f = Figures {
            start_ns: iv.start_ns,
            end_ns: iv.end_ns,
            cycles: snap.counts.cycles,
            interval_cycles: snap.counts.cycles.saturating_sub(self.stats.counts.cycles),
            published: snap.counts.published,
            skipped: snap.counts.skipped_releases,
            misses: iv.counts.misses,
            interval_misses: iv.counts.misses.saturating_sub(self.sum.misses()),
            ..Figures::default()
        };
        for (m, h) in self.sum.metrics().iter().zip(&iv.hists) {
            let (n, p50, p99, max) = (
                h.len(),
                h.value_at_quantile(0.5),
                h.value_at_quantile(0.99),
                h.max(),
            );
            if m.name == "wakeup_lateness" {
                (
                    f.wakeup_samples,
                    f.wakeup_p50_ns,
                    f.wakeup_p99_ns,
                    f.wakeup_max_ns,
                ) = (n, p50, p99, max);
            } else if let Some(input) = m.name.strip_prefix("input_age_")
                && (f.inputs as usize) < live_stats::MAX_INPUTS
            {
                f.input[f.inputs as usize] = InputAge {
                    samples: n,
                    p50_ns: p50,
                    p99_ns: p99,
                    max_ns: max,
                    ..InputAge::named(input)
                };
                f.inputs += 1;
            }
        }
        live_stats::publish(&f);
    }

    fn write_stats(&mut self) -> io::Result<()> {
        self.stats.measure_rate();
        self.stats.write(&self.dir).map_err(io::Error::from)
    }
}
