//! Real-time set-up of the calling thread/process. Every step is a switch; a step that the OS
//! refuses is reported with the OS error in one line, and the process carries on without it
//! (the report says what the measurements were taken under).

use core::fmt;
use std::io;

/// What to apply. `None`/`false` leaves a setting as it is.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct RtRequest {
    /// Pin the calling thread to this CPU.
    pub core: Option<usize>,
    /// `mlockall(MCL_CURRENT | MCL_FUTURE)`: no page faults on the loop's memory.
    pub mlockall: bool,
    /// `SCHED_FIFO` at this priority (1..=99) for the calling thread.
    pub fifo_priority: Option<i32>,
    /// `PR_SET_TIMERSLACK` in ns (1 = tightest; has no effect on real-time threads).
    pub timer_slack_ns: Option<u64>,
}

/// One real-time step.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RtStep {
    Pin { core: usize },
    MlockAll,
    Fifo { priority: i32 },
    TimerSlack { ns: u64 },
}

impl fmt::Display for RtStep {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            RtStep::Pin { core } => write!(f, "pin to core {core}"),
            RtStep::MlockAll => write!(f, "mlockall"),
            RtStep::Fifo { priority } => write!(f, "SCHED_FIFO {priority}"),
            RtStep::TimerSlack { ns } => write!(f, "timer slack {ns} ns"),
        }
    }
}

/// The result of one step.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RtOutcome {
    pub step: RtStep,
    /// `None` if applied, otherwise why it was refused.
    pub refused: Option<String>,
}

impl RtOutcome {
    pub fn applied(&self) -> bool {
        self.refused.is_none()
    }
}

impl fmt::Display for RtOutcome {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match &self.refused {
            None => write!(f, "rt: {} applied", self.step),
            Some(why) => write!(f, "rt: {} refused: {why}", self.step),
        }
    }
}

/// Number of online CPUs (`sysconf(_SC_NPROCESSORS_ONLN)`), at least 1.
pub fn online_cores() -> usize {
    // SAFETY: sysconf has no preconditions.
    let n = unsafe { libc::sysconf(libc::_SC_NPROCESSORS_ONLN) };
    if n < 1 { 1 } else { n as usize }
}

fn os_error_hint(e: &io::Error, hint: &str) -> String {
    match e.raw_os_error() {
        Some(libc::EPERM) | Some(libc::ENOMEM) if !hint.is_empty() => format!("{e} ({hint})"),
        _ => e.to_string(),
    }
}

fn pin(core: usize) -> Option<String> {
    let n = online_cores();
    if core >= n {
        return Some(format!("no such core ({n} online)"));
    }
    // SAFETY: clearing errno before the call, so a failure reports its own error.
    unsafe { *libc::__errno_location() = 0 };
    if core_affinity::set_for_current(core_affinity::CoreId { id: core }) {
        None
    } else {
        let e = io::Error::last_os_error();
        Some(if e.raw_os_error() == Some(0) {
            "sched_setaffinity failed".to_string()
        } else {
            e.to_string()
        })
    }
}

fn mlockall() -> Option<String> {
    // SAFETY: mlockall has no memory-safety preconditions.
    let rc = unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) };
    (rc != 0).then(|| {
        os_error_hint(
            &io::Error::last_os_error(),
            "needs root, CAP_IPC_LOCK or a larger memlock limit",
        )
    })
}

fn fifo(priority: i32) -> Option<String> {
    // SAFETY: plain syscalls with a valid sched_param.
    let (lo, hi) = unsafe {
        (
            libc::sched_get_priority_min(libc::SCHED_FIFO),
            libc::sched_get_priority_max(libc::SCHED_FIFO),
        )
    };
    if priority < lo || priority > hi {
        return Some(format!("priority out of range {lo}..={hi}"));
    }
    let param = libc::sched_param {
        sched_priority: priority,
    };
    // SAFETY: pid 0 is the calling thread; `param` is valid.
    let rc = unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) };
    (rc != 0).then(|| os_error_hint(&io::Error::last_os_error(), "needs root or an rtprio limit"))
}

fn timer_slack(ns: u64) -> Option<String> {
    // SAFETY: PR_SET_TIMERSLACK takes an unsigned long by value.
    let rc = unsafe { libc::prctl(libc::PR_SET_TIMERSLACK, ns as libc::c_ulong, 0, 0, 0) };
    (rc != 0).then(|| io::Error::last_os_error().to_string())
}

/// Applies the requested steps in a fixed order (pin, mlockall, timer slack, SCHED_FIFO) and
/// reports each. Pinning and scheduling apply to the calling thread (and threads it creates
/// afterwards); call it first thing in `main`.
pub fn apply(req: &RtRequest) -> Vec<RtOutcome> {
    let mut out = Vec::new();
    if let Some(core) = req.core {
        out.push(RtOutcome {
            step: RtStep::Pin { core },
            refused: pin(core),
        });
    }
    if req.mlockall {
        out.push(RtOutcome {
            step: RtStep::MlockAll,
            refused: mlockall(),
        });
    }
    if let Some(ns) = req.timer_slack_ns {
        out.push(RtOutcome {
            step: RtStep::TimerSlack { ns },
            refused: timer_slack(ns),
        });
    }
    if let Some(priority) = req.fifo_priority {
        out.push(RtOutcome {
            step: RtStep::Fifo { priority },
            refused: fifo(priority),
        });
    }
    out
}

/// [`apply`] and print every outcome on stderr, one line each.
pub fn apply_and_log(req: &RtRequest) -> Vec<RtOutcome> {
    let out = apply(req);
    for o in &out {
        eprintln!("{o}");
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn online_cores_is_positive() {
        assert!(online_cores() >= 1);
    }

    #[test]
    fn nothing_requested_nothing_done() {
        assert!(apply(&RtRequest::default()).is_empty());
    }

    #[test]
    fn steps_report_in_one_line() {
        // Run in a thread so pinning/slack do not leak into other tests.
        std::thread::spawn(|| {
            let out = apply(&RtRequest {
                core: Some(0),
                mlockall: false,
                fifo_priority: None,
                timer_slack_ns: Some(1),
            });
            assert_eq!(out.len(), 2);
            assert!(out[0].applied(), "{}", out[0]);
            assert!(out[1].applied(), "{}", out[1]);
            assert_eq!(out[1].to_string(), "rt: timer slack 1 ns applied");
            let bad = apply(&RtRequest {
                core: Some(10_000),
                fifo_priority: Some(1_000),
                ..Default::default()
            });
            assert_eq!(
                bad[0].to_string(),
                format!(
                    "rt: pin to core 10000 refused: no such core ({} online)",
                    online_cores()
                )
            );
            assert!(
                bad[1]
                    .to_string()
                    .starts_with("rt: SCHED_FIFO 1000 refused: priority out of range")
            );
        })
        .join()
        .unwrap();
    }

    #[test]
    fn fifo_refusal_names_the_os_error() {
        let msg = std::thread::spawn(|| {
            let o = &apply(&RtRequest {
                fifo_priority: Some(10),
                ..Default::default()
            })[0];
            o.to_string()
        })
        .join()
        .unwrap();
        // as root it applies, otherwise EPERM with the hint
        assert!(
            msg == "rt: SCHED_FIFO 10 applied"
                || msg.contains("Operation not permitted (needs root or an rtprio limit)"),
            "{msg}"
        );
    }
}
