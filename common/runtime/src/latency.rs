//! Timing of the loops: preallocated HdrHistograms in nanoseconds and deadline accounting, the
//! allocation-free part that runs inside every loop. The files they are written to and read
//! from are `uav-report`'s (`uav_report::latency`).
//!
//! # In a loop
//!
//! One [`LoopTimer`] per loop, built before the loop starts (it allocates all its histograms
//! there). Each cycle:
//!
//! ```text
//! let r = periodic.wait();                       // or the wake-up of an event trigger
//! timer.on_release(r.release_ns, r.start_ns, r.skipped);
//! ... read inputs, update ...
//! let h = publisher.send(msg)?;
//! timer.on_publish(h.publish_ns);
//! timer.record_input_age(IMU, h.publish_ns.saturating_sub(imu.header.sample_ns));
//! ```
//!
//! Nothing in [`LoopTimer::on_release`], [`LoopTimer::on_publish`],
//! [`LoopTimer::record_input_age`] or [`LoopTimer::record`] allocates: every histogram is made
//! with [`new_histogram`] (`new_with_bounds(1, 60 s, 3)`, auto-resize off), so recording never
//! grows it, and values above the bound are clamped to it (`tests/no_alloc.rs` checks this with
//! a counting allocator).
//!
//! # Intervals
//!
//! The histograms hold what was recorded since the last [`LoopTimer::take_interval`]; the
//! counters are cumulative. Once a second the loop's driver hands the histograms to a writer
//! thread by swapping them with an emptied [`Interval`] (no allocation, no copy), so that they
//! reach the interval logs while the loop runs and a killed process loses at most its last
//! interval. A timer that is never asked for an interval keeps everything, as before.
//!
//! # Metrics of a loop
//!
//! * `wakeup_lateness`: start minus release;
//! * `execution`: start to publish;
//! * `response`: release to publish. A response over the loop's deadline is a **miss**;
//! * `input_age_<input>`: publish time of the output minus the sample time of the input it used,
//!   one per named input given at construction;
//! * any extra metrics named at construction (the plant's `end_to_end_imu`,
//!   `end_to_end_camera`), recorded with [`LoopTimer::record`].
//!
//! # Skipped releases and coordinated omission
//!
//! The periodic scheduler ([`crate::periodic`]) skips the release times that passed wholly while a
//! cycle overran and reports their number `m` with the next release it runs. Each skipped release
//! counts as a **miss** (and extends the current run of consecutive misses) in `on_release`.
//! Since no cycle ran for them, their latency would be silently missing from the histograms
//! (coordinated omission). We back-fill them explicitly, which is exact for this scheduler: the
//! first output after a skipped release `r_j = release - j * period` (`j = 1..=m`) is the one
//! published by the cycle that runs next, so in `on_publish` we record for each `j` a response of
//! `publish - r_j`, and in `on_release` a wake-up lateness of `start - r_j`. This is what
//! HdrHistogram's `record_correct(value, period)` approximates when it cannot know the release
//! times; here they are known. Execution time and input ages are per cycle that ran and are not
//! back-filled. So, per loop: `execution.len() == cycles`, `wakeup_lateness.len() ==
//! response.len() == cycles + skipped` (when every cycle published).

use hdrhistogram::Histogram;

/// Smallest discernible value (ns).
pub const HIST_LOW_NS: u64 = 1;
/// Largest trackable value (ns): 60 s. Larger values are clamped to it.
pub const HIST_HIGH_NS: u64 = 60_000_000_000;
/// Significant decimal digits: values are kept within 0.1 %.
pub const HIST_SIGFIG: u8 = 3;

/// A histogram in ns that never resizes: `new_with_bounds(1, 60 s, 3)`.
pub fn new_histogram() -> Histogram<u64> {
    Histogram::new_with_bounds(HIST_LOW_NS, HIST_HIGH_NS, HIST_SIGFIG)
        .expect("constant bounds are valid")
}

/// Records `v` (clamped to [`HIST_HIGH_NS`]); never allocates, never fails.
#[inline]
pub fn record_clamped(h: &mut Histogram<u64>, v: u64) {
    h.saturating_record(v.min(HIST_HIGH_NS));
}

/// One named histogram.
#[derive(Debug, Clone)]
pub struct Metric {
    pub name: String,
    pub hist: Histogram<u64>,
}

impl Metric {
    fn new(name: impl Into<String>) -> Self {
        Metric {
            name: name.into(),
            hist: new_histogram(),
        }
    }
}

/// The counters of a [`LoopTimer`] at one moment (see the accessors of the same names).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct LoopCounts {
    pub cycles: u64,
    pub published: u64,
    pub skipped: u64,
    pub misses: u64,
    pub longest_miss_run: u64,
    pub first_release_ns: u64,
    pub last_release_ns: u64,
}

/// What a loop recorded over one interval `[start_ns, end_ns)` (`CLOCK_MONOTONIC`): one histogram
/// per metric, in the order of [`LoopTimer::metrics`], and the timer's counters at `end_ns`.
#[derive(Debug, Clone)]
pub struct Interval {
    pub start_ns: u64,
    pub end_ns: u64,
    pub hists: Vec<Histogram<u64>>,
    pub counts: LoopCounts,
}

impl Interval {
    /// Empties the histograms for the next use (does not allocate).
    pub fn clear(&mut self) {
        for h in &mut self.hists {
            h.reset();
        }
    }
}

/// Index of the fixed metrics in [`LoopTimer::metrics`].
const WAKEUP: usize = 0;
const EXECUTION: usize = 1;
const RESPONSE: usize = 2;
const FIXED: usize = 3;

/// Deadline accounting and the histograms of one loop. See the module documentation.
#[derive(Debug, Clone)]
pub struct LoopTimer {
    name: String,
    period_ns: u64,
    deadline_ns: u64,
    /// wakeup_lateness, execution, response, then one per input, then the extras.
    metrics: Vec<Metric>,
    inputs: usize,
    /// Cycles that ran (`on_release` calls).
    cycles: u64,
    /// Cycles that published (`on_publish` calls).
    published: u64,
    /// Releases skipped by the scheduler after overruns.
    skipped: u64,
    /// Misses: responses over the deadline plus skipped releases.
    misses: u64,
    current_miss_run: u64,
    longest_miss_run: u64,
    /// The first release due since the loop joined its schedule: the first
    /// cycle's release minus the releases skipped before it (0 before any cycle).
    first_release_ns: u64,
    /// The release of the latest cycle.
    last_release_ns: u64,
    // The release being served.
    release_ns: u64,
    start_ns: u64,
    pending_skipped: u64,
    open: bool,
    /// Start of the interval being recorded (set by [`LoopTimer::take_interval`]).
    interval_start_ns: u64,
}

impl LoopTimer {
    /// A timer for loop `name` released every `period_ns`, deadline `deadline_ns` (`None`: the
    /// period), with one input-age histogram per name in `inputs` (`input_age_<name>`) and one
    /// histogram per name in `extras` (named as given). Allocates everything now.
    pub fn new(
        name: &str,
        period_ns: u64,
        deadline_ns: Option<u64>,
        inputs: &[&str],
        extras: &[&str],
    ) -> LoopTimer {
        let mut metrics = vec![
            Metric::new("wakeup_lateness"),
            Metric::new("execution"),
            Metric::new("response"),
        ];
        metrics.extend(inputs.iter().map(|i| Metric::new(format!("input_age_{i}"))));
        metrics.extend(extras.iter().map(|e| Metric::new(*e)));
        LoopTimer {
            name: name.to_string(),
            period_ns,
            deadline_ns: deadline_ns.unwrap_or(period_ns),
            metrics,
            inputs: inputs.len(),
            cycles: 0,
            published: 0,
            skipped: 0,
            misses: 0,
            current_miss_run: 0,
            longest_miss_run: 0,
            first_release_ns: 0,
            last_release_ns: 0,
            release_ns: 0,
            start_ns: 0,
            pending_skipped: 0,
            open: false,
            interval_start_ns: 0,
        }
    }

    /// An empty interval shaped like this timer's histograms (allocates: call it before the
    /// loop).
    pub fn new_interval(&self) -> Interval {
        Interval {
            start_ns: 0,
            end_ns: 0,
            hists: self.metrics.iter().map(|_| new_histogram()).collect(),
            counts: LoopCounts::default(),
        }
    }

    /// Starts the first interval at `now_ns` (before the loop; the default is 0).
    pub fn begin_intervals(&mut self, now_ns: u64) {
        self.interval_start_ns = now_ns;
    }

    /// Ends the interval being recorded at `now_ns`: its histograms go into `into` (which must be
    /// empty, see [`Interval::clear`]; its histograms become the timer's), with the counters as
    /// of now. Never allocates.
    pub fn take_interval(&mut self, into: &mut Interval, now_ns: u64) {
        debug_assert_eq!(
            into.hists.len(),
            self.metrics.len(),
            "interval of another timer"
        );
        for (m, h) in self.metrics.iter_mut().zip(into.hists.iter_mut()) {
            std::mem::swap(&mut m.hist, h);
        }
        into.start_ns = self.interval_start_ns;
        into.end_ns = now_ns;
        into.counts = self.counts();
        self.interval_start_ns = now_ns;
    }

    /// Adds what `interval` recorded to this timer and takes its counters: the cumulative view
    /// that the writer thread keeps of a loop (allocates nothing; not for the loop itself).
    pub fn absorb(&mut self, interval: &Interval) {
        for (m, h) in self.metrics.iter_mut().zip(&interval.hists) {
            m.hist.add(h).expect("histograms of the same bounds add");
        }
        let c = interval.counts;
        self.cycles = c.cycles;
        self.published = c.published;
        self.skipped = c.skipped;
        self.misses = c.misses;
        self.longest_miss_run = c.longest_miss_run;
        self.first_release_ns = c.first_release_ns;
        self.last_release_ns = c.last_release_ns;
    }

    /// The counters now.
    pub fn counts(&self) -> LoopCounts {
        LoopCounts {
            cycles: self.cycles,
            published: self.published,
            skipped: self.skipped,
            misses: self.misses,
            longest_miss_run: self.longest_miss_run,
            first_release_ns: self.first_release_ns,
            last_release_ns: self.last_release_ns,
        }
    }

    pub fn name(&self) -> &str {
        &self.name
    }
    pub fn period_ns(&self) -> u64 {
        self.period_ns
    }
    pub fn deadline_ns(&self) -> u64 {
        self.deadline_ns
    }
    /// Cycles that ran.
    pub fn cycles(&self) -> u64 {
        self.cycles
    }
    /// Cycles that published.
    pub fn published(&self) -> u64 {
        self.published
    }
    /// Releases the scheduler skipped.
    pub fn skipped(&self) -> u64 {
        self.skipped
    }
    /// Deadline misses, skipped releases included.
    pub fn misses(&self) -> u64 {
        self.misses
    }
    /// Longest run of consecutive misses (skipped releases included).
    pub fn longest_miss_run(&self) -> u64 {
        self.longest_miss_run
    }
    /// The first release due, on a periodic schedule: the first cycle's release minus the
    /// releases skipped before it (0 before any cycle). For an event trigger the releases are
    /// the producer's publish times and are not on a grid.
    pub fn first_release_ns(&self) -> u64 {
        self.first_release_ns
    }
    /// The release of the latest cycle (0 before any cycle).
    pub fn last_release_ns(&self) -> u64 {
        self.last_release_ns
    }
    /// Releases due from the first to the last, on a periodic schedule (one every period):
    /// every one of them either ran or was skipped, so this equals `cycles + skipped`. Only
    /// meaningful for a loop released by a periodic timer.
    pub fn releases_due(&self) -> u64 {
        if self.cycles == 0 {
            return 0;
        }
        (self.last_release_ns - self.first_release_ns) / self.period_ns + 1
    }
    /// Number of named inputs.
    pub fn inputs(&self) -> usize {
        self.inputs
    }
    /// All metrics, in order: wakeup_lateness, execution, response, input ages, extras; what was
    /// recorded since the last [`LoopTimer::take_interval`].
    pub fn metrics(&self) -> &[Metric] {
        &self.metrics
    }
    /// The histogram called `name`, if any.
    pub fn metric(&self, name: &str) -> Option<&Histogram<u64>> {
        self.metrics
            .iter()
            .find(|m| m.name == name)
            .map(|m| &m.hist)
    }
    /// Index for [`LoopTimer::record`] of the extra metric `name` (looked up once, before the
    /// loop).
    pub fn extra_index(&self, name: &str) -> Option<usize> {
        self.metrics[FIXED + self.inputs..]
            .iter()
            .position(|m| m.name == name)
    }

    fn miss(&mut self, n: u64) {
        self.misses += n;
        self.current_miss_run += n;
        self.longest_miss_run = self.longest_miss_run.max(self.current_miss_run);
    }

    /// A cycle starts: scheduled `release_ns`, actually started at `start_ns`, after `skipped`
    /// releases the scheduler skipped. Records the wake-up lateness (and back-fills it for the
    /// skipped releases) and counts the skipped releases as misses.
    #[inline]
    pub fn on_release(&mut self, release_ns: u64, start_ns: u64, skipped: u64) {
        if self.cycles == 0 {
            self.first_release_ns =
                release_ns.saturating_sub(skipped.saturating_mul(self.period_ns));
        }
        self.last_release_ns = release_ns;
        self.cycles += 1;
        self.release_ns = release_ns;
        self.start_ns = start_ns;
        self.pending_skipped = skipped;
        self.open = true;
        let lateness = start_ns.saturating_sub(release_ns);
        let h = &mut self.metrics[WAKEUP].hist;
        record_clamped(h, lateness);
        for j in 1..=skipped {
            record_clamped(h, lateness.saturating_add(j.saturating_mul(self.period_ns)));
        }
        if skipped > 0 {
            self.skipped += skipped;
            self.miss(skipped);
        }
    }

    /// The cycle's output was published at `publish_ns`: records execution and response times,
    /// back-fills the responses of the releases skipped before this cycle, and counts a miss if
    /// the response is over the deadline. A second call for the same release is ignored.
    #[inline]
    pub fn on_publish(&mut self, publish_ns: u64) {
        if !self.open {
            return;
        }
        self.open = false;
        self.published += 1;
        record_clamped(
            &mut self.metrics[EXECUTION].hist,
            publish_ns.saturating_sub(self.start_ns),
        );
        let response = publish_ns.saturating_sub(self.release_ns);
        let h = &mut self.metrics[RESPONSE].hist;
        record_clamped(h, response);
        for j in 1..=self.pending_skipped {
            record_clamped(h, response.saturating_add(j.saturating_mul(self.period_ns)));
        }
        if response > self.deadline_ns {
            self.miss(1);
        } else {
            self.current_miss_run = 0;
        }
    }

    /// Records the age of input `input` (index into the `inputs` given to [`LoopTimer::new`]):
    /// the output's publish time minus the sample time of the input it used. Out-of-range
    /// indices are ignored (and assert in debug builds).
    #[inline]
    pub fn record_input_age(&mut self, input: usize, age_ns: u64) {
        debug_assert!(input < self.inputs, "no input {input}");
        if input < self.inputs {
            record_clamped(&mut self.metrics[FIXED + input].hist, age_ns);
        }
    }

    /// Records `value_ns` into extra metric `extra` (index into the `extras` given to
    /// [`LoopTimer::new`], see [`LoopTimer::extra_index`]).
    #[inline]
    pub fn record(&mut self, extra: usize, value_ns: u64) {
        let i = FIXED + self.inputs + extra;
        debug_assert!(i < self.metrics.len(), "no extra metric {extra}");
        if let Some(m) = self.metrics.get_mut(i) {
            record_clamped(&mut m.hist, value_ns);
        }
    }

    /// Zeroes every histogram and counter (e.g. after a warm-up). Does not allocate.
    pub fn reset(&mut self) {
        for m in &mut self.metrics {
            m.hist.reset();
        }
        self.cycles = 0;
        self.published = 0;
        self.skipped = 0;
        self.misses = 0;
        self.current_miss_run = 0;
        self.longest_miss_run = 0;
        self.first_release_ns = 0;
        self.last_release_ns = 0;
        self.open = false;
    }
}

// ---------------------------------------------------------------------------------------------

/// Drives `timer` through `cycles` cycles of a 1 kHz loop on a synthetic clock (releases from
/// 10 ms, each cycle `exec(k)` ns long from its start, 2 µs after its release; input 0 aged
/// 0.5 ms past the response), as a loop would: for the timing and report tests.
pub fn run_synthetic(timer: &mut LoopTimer, cycles: u64, exec: impl Fn(u64) -> u64) {
    const MS: u64 = 1_000_000;
    let mut p = crate::periodic::Periodic::new(MS, 10 * MS, 0);
    let mut now = 10 * MS;
    for k in 0..cycles {
        let (_, release, skipped) = p.advance(now);
        let start = now.max(release) + 2_000;
        timer.on_release(release, start, skipped);
        let publish = start + exec(k);
        timer.on_publish(publish);
        if timer.inputs() > 0 {
            timer.record_input_age(0, publish - release + 500_000);
        }
        now = publish;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    fn run(timer: &mut LoopTimer, cycles: u64, exec: impl Fn(u64) -> u64) {
        run_synthetic(timer, cycles, exec);
    }

    #[test]
    fn histogram_counts_match_the_cycles_run() {
        let mut t = LoopTimer::new("attitude", MS, None, &["imu", "setpoint"], &[]);
        run(&mut t, 1000, |_| 100_000);
        assert_eq!(t.cycles(), 1000);
        for m in t.metrics() {
            let want = if m.name == "input_age_setpoint" {
                0
            } else {
                1000
            };
            assert_eq!(m.hist.len(), want, "{}", m.name);
        }
        assert_eq!((t.misses(), t.skipped(), t.longest_miss_run()), (0, 0, 0));
        assert_eq!(t.releases_due(), 1000);
        assert_eq!(t.first_release_ns(), 10 * MS);
        // 2 µs wake-up lateness, 100 µs execution, recorded within 0.1 %
        let w = t.metric("wakeup_lateness").unwrap();
        assert!(w.equivalent(w.value_at_quantile(0.5), 2_000));
        let r = t.metric("response").unwrap();
        assert!(r.equivalent(r.max(), 102_000));
    }

    #[test]
    fn an_overrun_is_a_miss_and_skipped_releases_too() {
        let mut t = LoopTimer::new("attitude", MS, None, &["imu"], &[]);
        // cycle 5 runs 3.5 ms: its response (3.502 ms) is over the 1 ms deadline, one miss.
        // When it ends, releases 6 and 7 have passed wholly: the scheduler skips them (two more
        // misses) and runs release 8 at once, 0.5 ms late but within its deadline.
        run(&mut t, 20, |k| if k == 5 { 3_500_000 } else { 100_000 });
        assert_eq!(t.skipped(), 2);
        // every release from the first to the last either ran or was skipped
        assert_eq!(t.releases_due(), 20 + 2);
        assert_eq!(t.last_release_ns() - t.first_release_ns(), 21 * MS);
        assert_eq!(t.misses(), 1 + 2);
        assert_eq!(t.longest_miss_run(), 3);
        assert_eq!(t.cycles(), 20);
        assert_eq!(t.metric("execution").unwrap().len(), 20);
        // back-filled for coordinated omission: one response and one lateness per release
        let r = t.metric("response").unwrap();
        assert_eq!(r.len(), 20 + 2);
        assert_eq!(t.metric("wakeup_lateness").unwrap().len(), 20 + 2);
        // release 8 served the skipped releases 6 and 7: responses ~0.6 ms + 1 and 2 periods
        assert_eq!(r.count_between(1_000_001, 3_000_000), 2);
        assert!(r.equivalent(r.max(), 3_502_000));
        // a deadline shorter than the execution time: every cycle misses
        let mut t = LoopTimer::new("position", MS, Some(50_000), &[], &[]);
        run(&mut t, 10, |_| 100_000);
        assert_eq!((t.misses(), t.longest_miss_run(), t.skipped()), (10, 10, 0));
    }

    #[test]
    fn releases_skipped_before_the_first_cycle_are_due_too() {
        // A loop that joins its grid and is late for its first release: the scheduler skips
        // two releases before the first cycle; they count from the first release due.
        let mut t = LoopTimer::new("plant", MS, None, &[], &[]);
        assert_eq!(t.releases_due(), 0);
        t.on_release(13 * MS, 13 * MS + 500_000, 2);
        t.on_publish(13 * MS + 600_000);
        t.on_release(14 * MS, 14 * MS + 1_000, 0);
        t.on_publish(14 * MS + 100_000);
        assert_eq!(t.first_release_ns(), 11 * MS);
        assert_eq!(t.last_release_ns(), 14 * MS);
        assert_eq!(t.releases_due(), t.cycles() + t.skipped());
        assert_eq!(t.releases_due(), 4);
        t.reset();
        assert_eq!((t.releases_due(), t.first_release_ns()), (0, 0));
    }

    #[test]
    fn interrupted_runs_of_misses_keep_the_longest() {
        let mut t = LoopTimer::new("x", 1000, Some(100), &[], &[]);
        let mut release = 0;
        for late in [true, true, false, true, true, true, false, true] {
            t.on_release(release, release, 0);
            t.on_publish(release + if late { 200 } else { 50 });
            release += 1000;
        }
        assert_eq!((t.misses(), t.longest_miss_run()), (6, 3));
    }

    #[test]
    fn intervals_taken_and_absorbed_add_up_to_the_whole_run() {
        let mut whole = LoopTimer::new("attitude", MS, None, &["imu"], &[]);
        run(
            &mut whole,
            300,
            |k| if k == 100 { 3_500_000 } else { 100_000 },
        );
        // the same run, taken in three intervals and absorbed by a cumulative view
        let mut t = LoopTimer::new("attitude", MS, None, &["imu"], &[]);
        let mut sum = LoopTimer::new("attitude", MS, None, &["imu"], &[]);
        let mut iv = t.new_interval();
        t.begin_intervals(5);
        let mut p = crate::periodic::Periodic::new(MS, 10 * MS, 0);
        let (mut now, mut ends) = (10 * MS, Vec::new());
        for k in 0..300u64 {
            let (_, release, skipped) = p.advance(now);
            let start = now.max(release) + 2_000;
            t.on_release(release, start, skipped);
            let publish = start + if k == 100 { 3_500_000 } else { 100_000 };
            t.on_publish(publish);
            t.record_input_age(0, publish - release + 500_000);
            now = publish;
            if k == 99 || k == 199 || k == 299 {
                t.take_interval(&mut iv, now);
                ends.push((iv.start_ns, iv.end_ns, iv.hists[EXECUTION].len()));
                sum.absorb(&iv);
                iv.clear();
            }
        }
        // contiguous intervals, each with its own cycles
        assert_eq!(ends[0].0, 5);
        assert_eq!((ends[1].0, ends[2].0), (ends[0].1, ends[1].1));
        assert_eq!(
            ends.iter().map(|e| e.2).collect::<Vec<_>>(),
            [100, 100, 100]
        );
        // the timer kept nothing after the last take; the sum is the whole run
        assert!(t.metrics().iter().all(|m| m.hist.is_empty()));
        assert_eq!(sum.counts(), whole.counts());
        assert_eq!(sum.counts(), t.counts());
        for (a, b) in sum.metrics().iter().zip(whole.metrics()) {
            assert_eq!(a.hist, b.hist, "{}", a.name);
        }
    }

    #[test]
    fn record_clamps_above_the_bound_and_extras_are_indexed_by_name() {
        let mut t = LoopTimer::new(
            "plant",
            MS,
            None,
            &[],
            &["end_to_end_imu", "end_to_end_camera"],
        );
        let cam = t.extra_index("end_to_end_camera").unwrap();
        t.record(cam, 10 * HIST_HIGH_NS);
        t.record(cam, 5);
        let h = t.metric("end_to_end_camera").unwrap();
        assert_eq!(h.len(), 2);
        assert!(h.equivalent(h.max(), HIST_HIGH_NS));
        assert_eq!(t.metric("end_to_end_imu").unwrap().len(), 0);
        assert_eq!(t.extra_index("nope"), None);
    }
}
