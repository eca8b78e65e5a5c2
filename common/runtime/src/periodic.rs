//! A periodic release schedule on absolute `CLOCK_MONOTONIC` times.
//!
//! Release `k` is exactly `first_release_ns + k * period_ns`: the schedule never drifts, however
//! late a wake-up is. When a cycle overruns past one or more whole release times, those releases
//! are skipped (not run late one after another) and reported, so the caller can count them and
//! correct its latency histograms for coordinated omission.

use crate::clock;

/// One release of a periodic loop.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Release {
    /// The scheduled release time (on the grid).
    pub release_ns: u64,
    /// When the caller got control back (after the sleep, or at once if late).
    pub start_ns: u64,
    /// Whole releases skipped since the previous one because the loop overran.
    pub skipped: u64,
    /// Index `k` of this release on the grid.
    pub index: u64,
}

/// Periodic schedule: `wait()` returns at each release time.
#[derive(Debug, Clone)]
pub struct Periodic {
    period_ns: u64,
    first_release_ns: u64,
    /// Index of the next release on the grid.
    next_index: u64,
    spin_ns: u64,
}

impl Periodic {
    /// A schedule with releases at `first_release_ns + k * period_ns`; the last `spin_ns` before
    /// each release are busy-waited. Panics if `period_ns` is 0.
    pub fn new(period_ns: u64, first_release_ns: u64, spin_ns: u64) -> Self {
        assert!(period_ns > 0, "period must be positive");
        Self {
            period_ns,
            first_release_ns,
            next_index: 0,
            spin_ns,
        }
    }

    /// A schedule on the grid `first_release_ns + k * period_ns` that a
    /// process joins at `now_ns` (a restarted one, long after the grid
    /// began): its first release is the next grid point, and the grid points
    /// before it are not counted as skipped.
    pub fn joining(period_ns: u64, first_release_ns: u64, spin_ns: u64, now_ns: u64) -> Self {
        let mut p = Self::new(period_ns, first_release_ns, spin_ns);
        if now_ns > first_release_ns {
            p.next_index = (now_ns - first_release_ns).div_ceil(period_ns);
        }
        p
    }

    pub fn period_ns(&self) -> u64 {
        self.period_ns
    }

    /// The release time `wait()` will aim for next (ignoring skips).
    pub fn next_release_ns(&self) -> u64 {
        self.release_at(self.next_index)
    }

    fn release_at(&self, k: u64) -> u64 {
        self.first_release_ns + k * self.period_ns
    }

    /// Pure scheduling step: given the current time, returns `(index, release_ns, skipped)` of
    /// the release to run next and advances past it. The release is the latest grid point
    /// `<= now` if the loop is late (the ones before it are skipped), otherwise the next one,
    /// which the caller sleeps until.
    pub fn advance(&mut self, now_ns: u64) -> (u64, u64, u64) {
        let mut k = self.next_index;
        let mut skipped = 0;
        let release = self.release_at(k);
        if now_ns > release {
            // Latest grid point not after now.
            let latest = (now_ns - self.first_release_ns) / self.period_ns;
            skipped = latest - k;
            k = latest;
        }
        self.next_index = k + 1;
        (k, self.release_at(k), skipped)
    }

    /// Sleeps until the next release (or returns at once when late, skipping the release times
    /// that have wholly passed) and reports it.
    pub fn wait(&mut self) -> Release {
        let (index, release_ns, skipped) = self.advance(clock::now_ns());
        clock::sleep_until_ns(release_ns, self.spin_ns);
        Release {
            release_ns,
            start_ns: clock::now_ns(),
            skipped,
            index,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn joining_late_starts_at_the_next_grid_point_without_skips() {
        let mut p = Periodic::joining(1_000, 10_000, 0, 25_500);
        assert_eq!(p.advance(25_600), (16, 26_000, 0));
        let mut q = Periodic::joining(1_000, 10_000, 0, 5_000);
        assert_eq!(q.advance(5_000), (0, 10_000, 0));
    }

    #[test]
    fn no_drift_when_on_time() {
        let mut p = Periodic::new(1_000_000, 5_000_000, 0);
        for k in 0..10_000u64 {
            let release = 5_000_000 + k * 1_000_000;
            // asked a little early or (less than a period) late, every time: never accumulates
            let now = if k % 2 == 0 {
                release - 100
            } else {
                release + 999_999
            };
            assert_eq!(p.advance(now), (k, release, 0));
        }
        assert_eq!(p.next_release_ns(), 5_000_000 + 10_000 * 1_000_000);
    }

    #[test]
    fn late_but_within_a_period_is_not_a_skip() {
        let mut p = Periodic::new(1_000, 0, 0);
        assert_eq!(p.advance(0), (0, 0, 0));
        // cycle 0 finished at 999: release 1 is still ahead
        assert_eq!(p.advance(999), (1, 1_000, 0));
        // running release 1 took until 1_999: release 2 is late by 999 ns but not skipped
        assert_eq!(p.advance(1_999), (2, 2_000, 0));
    }

    #[test]
    fn overrun_skips_whole_releases_and_stays_on_grid() {
        let mut p = Periodic::new(1_000, 10_000, 0);
        assert_eq!(p.advance(9_000), (0, 10_000, 0));
        // cycle 0 overran until 13_500: releases 1 (11_000) and 2 (12_000) have passed wholly,
        // release 3 (13_000) is the latest passed one and runs at once.
        assert_eq!(p.advance(13_500), (3, 13_000, 2));
        assert_eq!(p.next_release_ns(), 14_000);
        // back on time
        assert_eq!(p.advance(13_700), (4, 14_000, 0));
        // exactly on a release time is not late
        assert_eq!(p.advance(15_000), (5, 15_000, 0));
    }

    #[test]
    fn wait_sleeps_to_the_grid() {
        let t0 = clock::now_ns() + 1_000_000;
        let mut p = Periodic::new(500_000, t0, 20_000);
        let mut skipped = 0;
        let mut last: Option<u64> = None;
        for k in 0..20u64 {
            let r = p.wait();
            skipped += r.skipped;
            assert_eq!(r.release_ns, t0 + r.index * 500_000);
            assert!(r.start_ns >= r.release_ns);
            assert!(r.index >= k);
            // each release follows the previous one after exactly the ones it skipped
            assert_eq!(
                r.index,
                last.map_or(0, |l| l + 1) + r.skipped,
                "release {k}"
            );
            last = Some(r.index);
        }
        // A preempted host skips releases (a 10 ms stall skips 20 of them); whatever it did,
        // every release due up to the last one either ran or was counted as skipped.
        assert_eq!(last, Some(20 + skipped - 1));
    }
}
