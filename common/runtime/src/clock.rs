//! `CLOCK_MONOTONIC` time in nanoseconds and absolute-time sleeping.
//!
//! All uav-rt timestamps (message headers, release times, histograms) are on this clock, which
//! is shared by every process on the machine, and only by them: another host's differs (a
//! bridged run estimates the difference over its link, `uav-link`'s `clock`).
//!
//! A test switch gives a process another host's clock: `UAV_RT_TEST_CLOCK_SKEW_NS` (an
//! integer, negative too) shifts every time it reads ([`now_ns`]) and sleeps towards
//! ([`sleep_until_ns`]); its children inherit it. The tests of a bridged run on one machine set
//! it on one half, which cannot otherwise catch a stamp compared across clocks.

use std::sync::OnceLock;

/// The test switch that shifts this process's clock (see the module doc).
pub const SKEW_ENV: &str = "UAV_RT_TEST_CLOCK_SKEW_NS";

/// The shift of [`SKEW_ENV`], read once (0 when unset).
///
/// # Panics
/// If it is set to anything but an integer: a test that means to shift the clock must not
/// fly on an unshifted one.
pub fn skew_ns() -> i64 {
    static SKEW: OnceLock<i64> = OnceLock::new();
    *SKEW.get_or_init(|| match std::env::var(SKEW_ENV) {
        Err(_) => 0,
        Ok(v) => v
            .trim()
            .parse()
            .unwrap_or_else(|_| panic!("{SKEW_ENV}=`{v}`: not an integer number of nanoseconds")),
    })
}

/// Nanoseconds on `CLOCK_MONOTONIC` (shifted by [`skew_ns`]).
pub fn now_ns() -> u64 {
    raw_now_ns().wrapping_add_signed(skew_ns())
}

fn raw_now_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec; CLOCK_MONOTONIC always exists on Linux.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    debug_assert_eq!(rc, 0);
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// Sleeps until `t_ns` on `CLOCK_MONOTONIC`: `clock_nanosleep(TIMER_ABSTIME)` until
/// `t_ns - spin_ns`, then busy-spins until `t_ns`. Returns at once if `t_ns` has passed.
/// A signal (EINTR) resumes the sleep towards the same absolute time, so it never drifts.
///
/// Keep `spin_ns` small (tens of microseconds): under `SCHED_FIFO` a spinning thread holds its
/// core.
pub fn sleep_until_ns(t_ns: u64, spin_ns: u64) {
    let wake = t_ns.saturating_sub(spin_ns);
    if wake > now_ns() {
        // The kernel sleeps on the unshifted clock.
        let wake = wake.wrapping_add_signed(skew_ns().wrapping_neg());
        let ts = libc::timespec {
            tv_sec: (wake / 1_000_000_000) as libc::time_t,
            tv_nsec: (wake % 1_000_000_000) as libc::c_long,
        };
        loop {
            // SAFETY: `ts` is a valid timespec; the remainder pointer may be null for TIMER_ABSTIME.
            let rc = unsafe {
                libc::clock_nanosleep(
                    libc::CLOCK_MONOTONIC,
                    libc::TIMER_ABSTIME,
                    &ts,
                    core::ptr::null_mut(),
                )
            };
            // clock_nanosleep returns the error number instead of setting errno.
            if rc != libc::EINTR {
                break;
            }
        }
    }
    while now_ns() < t_ns {
        core::hint::spin_loop();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn monotonic() {
        let mut last = now_ns();
        for _ in 0..10_000 {
            let t = now_ns();
            assert!(t >= last);
            last = t;
        }
    }

    #[test]
    fn sleep_until_reaches_the_deadline() {
        for spin in [0, 50_000] {
            let target = now_ns() + 2_000_000;
            sleep_until_ns(target, spin);
            let t = now_ns();
            assert!(t >= target, "woke {} ns early", target - t);
        }
        // A past deadline returns without sleeping. The bound only catches a sleep towards a
        // wrong (e.g. wrapped-around) deadline: it is 5 s, far above any stall of the host
        // (preemptions of 5-20 ms, rarely more), so a loaded machine cannot trip it.
        let t0 = now_ns();
        sleep_until_ns(t0 - 1_000, 0);
        sleep_until_ns(0, 50_000);
        assert!(now_ns() - t0 < 5_000_000_000);
    }
}
