//! Orderly stop on SIGTERM/SIGINT, and dying with the supervisor.

use std::sync::atomic::{AtomicBool, Ordering};

static STOP: AtomicBool = AtomicBool::new(false);

extern "C" fn on_stop_signal(_sig: libc::c_int) {
    // Only an atomic store: async-signal-safe.
    STOP.store(true, Ordering::SeqCst);
}

/// Installs a SIGTERM and SIGINT handler that only sets the returned flag; loops poll it and
/// return cleanly (so ports, nodes and logs are dropped and flushed). `SA_RESTART` is not set, so
/// a blocking sleep returns early with EINTR and the loop sees the flag promptly
/// ([`crate::clock::sleep_until_ns`] resumes its sleep, so check the flag every cycle).
/// Idempotent. Create iceoryx2 nodes with signal handling disabled (the `ipc` module does) so
/// that iceoryx2 does not install its own handlers over these.
pub fn install_stop_handler() -> &'static AtomicBool {
    for sig in [libc::SIGTERM, libc::SIGINT] {
        // SAFETY: a zeroed sigaction is valid; the handler only stores to an atomic.
        unsafe {
            let mut sa: libc::sigaction = core::mem::zeroed();
            sa.sa_sigaction = on_stop_signal as *const () as libc::sighandler_t;
            libc::sigemptyset(&mut sa.sa_mask);
            sa.sa_flags = 0;
            let rc = libc::sigaction(sig, &sa, core::ptr::null_mut());
            assert_eq!(rc, 0, "sigaction({sig}) failed");
        }
    }
    &STOP
}

/// The stop flag (false until SIGTERM/SIGINT once [`install_stop_handler`] ran).
pub fn stop_requested() -> bool {
    STOP.load(Ordering::Relaxed)
}

/// Name of the environment variable in which the supervisor passes its pid to children.
pub const PARENT_PID_ENV: &str = "UAV_RT_SUPERVISOR_PID";

/// Outcome of [`die_with_parent`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ParentWatch {
    /// PR_SET_PDEATHSIG is armed and the parent was still alive after arming.
    Armed { parent_pid: i32 },
    /// The parent had already died (we were reparented) before the signal was armed; the
    /// caller should exit at once.
    ParentGone { expected: i32, actual: i32 },
    /// prctl failed.
    Failed(String),
}

/// Makes the kernel SIGKILL this process when its parent thread dies
/// (`prctl(PR_SET_PDEATHSIG, SIGKILL)`), so no child outlives the supervisor.
///
/// **The race:** if the parent died between our `fork` and this call, the death signal is never
/// sent (we were already reparented). So after arming, `getppid()` is compared with the expected
/// parent: `expected_parent` if given, else the pid in [`PARENT_PID_ENV`], else "anything but 1"
/// (a best-effort check; with a subreaper the new parent is not 1). A mismatch returns
/// [`ParentWatch::ParentGone`]. Arming before checking closes the window: a parent dying after
/// the check triggers the signal.
///
/// Note that the death signal fires when the parent *thread* that forked us exits; the
/// supervisor must spawn children from a thread that lives as long as it does (its main thread).
pub fn die_with_parent(expected_parent: Option<i32>) -> ParentWatch {
    // SAFETY: plain prctl with integer arguments.
    let rc = unsafe {
        libc::prctl(
            libc::PR_SET_PDEATHSIG,
            libc::SIGKILL as libc::c_ulong,
            0,
            0,
            0,
        )
    };
    if rc != 0 {
        return ParentWatch::Failed(std::io::Error::last_os_error().to_string());
    }
    let expected = expected_parent.or_else(|| {
        std::env::var(PARENT_PID_ENV)
            .ok()
            .and_then(|v| v.trim().parse().ok())
    });
    // SAFETY: getppid cannot fail.
    let actual = unsafe { libc::getppid() };
    match expected {
        Some(e) if e != actual => ParentWatch::ParentGone {
            expected: e,
            actual,
        },
        None if actual == 1 => ParentWatch::ParentGone {
            expected: -1,
            actual,
        },
        _ => ParentWatch::Armed { parent_pid: actual },
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sigterm_sets_the_flag() {
        let flag = install_stop_handler();
        assert!(!flag.load(Ordering::SeqCst));
        // SAFETY: raising a signal whose handler we installed.
        unsafe { libc::raise(libc::SIGTERM) };
        assert!(flag.load(Ordering::SeqCst));
        assert!(stop_requested());
        STOP.store(false, Ordering::SeqCst);
    }

    #[test]
    fn die_with_parent_checks_the_parent() {
        // SAFETY: getppid cannot fail.
        let ppid = unsafe { libc::getppid() };
        // The test harness runs in its own thread; arming PDEATHSIG in it is harmless since
        // the parent (cargo) outlives us.
        assert_eq!(
            die_with_parent(Some(ppid)),
            ParentWatch::Armed { parent_pid: ppid }
        );
        assert_eq!(
            die_with_parent(Some(ppid + 100_000)),
            ParentWatch::ParentGone {
                expected: ppid + 100_000,
                actual: ppid
            }
        );
    }
}
