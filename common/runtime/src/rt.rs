//! Real-time set-up of the calling thread/process. Every step is a switch. Before asking the
//! kernel, each step checks what the system allows this user ([`Allowance`]: the memlock and
//! rtprio limits, `CAP_IPC_LOCK`/`CAP_SYS_NICE`, the CPUs the affinity mask and cgroup cpuset
//! allow), so that a step is applied, applied in part, or refused with one line saying why, and
//! never in a way that can crash the process later. The process carries on either way; the
//! report says what the measurements were taken under.
//!
//! Memory locking is the step that can hurt: `mlockall(MCL_FUTURE)` under a finite
//! `RLIMIT_MEMLOCK` (8 MiB for an ordinary user) makes every later mapping past the limit fail,
//! and the process dies of SIGSEGV the next time its stack or heap grows (`MCL_ONFAULT` does not
//! help: locked mappings count against the limit all the same). So `MCL_FUTURE` is used only
//! with `CAP_IPC_LOCK` or an unlimited limit; otherwise only what is mapped now is locked
//! (`MCL_CURRENT`, when it fits the limit), or the step is refused.

use core::fmt;
use std::io;

/// Where a refused step sends the reader.
pub const README_HINT: &str = "see README \"Real-time set-up\"";

/// What to apply. `None`/`false` leaves a setting as it is.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct RtRequest {
    /// Pin the calling thread to this CPU.
    pub core: Option<usize>,
    /// Lock the process's memory (see the module doc for how much).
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

/// How a step ended.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum RtResult {
    Applied,
    /// Applied in part; what was left out and why.
    Limited(String),
    /// Not applied; why, and what the process does instead.
    Refused(String),
}

/// The result of one step.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RtOutcome {
    pub step: RtStep,
    pub result: RtResult,
}

impl RtOutcome {
    pub fn applied(&self) -> bool {
        self.result == RtResult::Applied
    }

    pub fn refused(&self) -> bool {
        matches!(self.result, RtResult::Refused(_))
    }

    /// The line without the `rt: ` prefix (the same in every process that met the same limit,
    /// so a report can list each once).
    pub fn summary(&self) -> String {
        match &self.result {
            RtResult::Applied => format!("{} applied", self.step),
            RtResult::Limited(why) => format!("{} limited: {why}", self.step),
            RtResult::Refused(why) => format!("{} refused {why}", self.step),
        }
    }
}

impl fmt::Display for RtOutcome {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "rt: {}", self.summary())
    }
}

/// What the system allows the calling process, read before asking for anything.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Allowance {
    /// `RLIMIT_MEMLOCK` (soft) in bytes; `None` = unlimited.
    pub memlock_limit_bytes: Option<u64>,
    /// `RLIMIT_RTPRIO` (soft): the highest `SCHED_FIFO` priority allowed without a capability.
    pub rtprio_limit: u64,
    pub cap_ipc_lock: bool,
    pub cap_sys_nice: bool,
    /// The CPUs this thread may run on (its affinity mask, which a cgroup cpuset narrows).
    pub allowed_cpus: Vec<usize>,
    /// The process's mapped memory now (`VmSize`), which `MCL_CURRENT` would lock.
    pub mapped_bytes: u64,
}

const CAP_IPC_LOCK: u32 = 14;
const CAP_SYS_NICE: u32 = 23;

/// Soft limit of a resource; `None` = unlimited.
fn soft_limit(resource: libc::__rlimit_resource_t) -> Option<u64> {
    let mut r = libc::rlimit {
        rlim_cur: 0,
        rlim_max: 0,
    };
    // SAFETY: getrlimit writes into a valid rlimit.
    let rc = unsafe { libc::getrlimit(resource, &mut r) };
    if rc != 0 {
        return Some(0);
    }
    (r.rlim_cur != libc::RLIM_INFINITY).then_some(r.rlim_cur)
}

/// A field of `/proc/self/status`, first word.
fn proc_status_field(status: &str, key: &str) -> Option<String> {
    status
        .lines()
        .find_map(|l| l.strip_prefix(key))
        .and_then(|rest| rest.split_whitespace().next())
        .map(str::to_string)
}

fn allowed_cpus() -> Vec<usize> {
    // SAFETY: an all-zero cpu_set_t is valid; sched_getaffinity fills it for the calling thread.
    let mut set: libc::cpu_set_t = unsafe { core::mem::zeroed() };
    let rc =
        unsafe { libc::sched_getaffinity(0, core::mem::size_of::<libc::cpu_set_t>(), &mut set) };
    if rc != 0 {
        return Vec::new();
    }
    (0..libc::CPU_SETSIZE as usize)
        // SAFETY: `i` is below CPU_SETSIZE.
        .filter(|&i| unsafe { libc::CPU_ISSET(i, &set) })
        .collect()
}

impl Allowance {
    /// Reads the limits, capabilities, affinity and mapped size of the calling thread/process.
    pub fn current() -> Allowance {
        let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
        let cap_eff = proc_status_field(&status, "CapEff:")
            .and_then(|h| u64::from_str_radix(&h, 16).ok())
            .unwrap_or(0);
        let mapped_kib = proc_status_field(&status, "VmSize:")
            .and_then(|k| k.parse::<u64>().ok())
            .unwrap_or(u64::MAX / 1024);
        Allowance {
            memlock_limit_bytes: soft_limit(libc::RLIMIT_MEMLOCK),
            rtprio_limit: soft_limit(libc::RLIMIT_RTPRIO).unwrap_or(99),
            cap_ipc_lock: cap_eff & (1 << CAP_IPC_LOCK) != 0,
            cap_sys_nice: cap_eff & (1 << CAP_SYS_NICE) != 0,
            allowed_cpus: allowed_cpus(),
            mapped_bytes: mapped_kib * 1024,
        }
    }
}

/// Number of online CPUs (`sysconf(_SC_NPROCESSORS_ONLN)`), at least 1.
pub fn online_cores() -> usize {
    // SAFETY: sysconf has no preconditions.
    let n = unsafe { libc::sysconf(libc::_SC_NPROCESSORS_ONLN) };
    if n < 1 { 1 } else { n as usize }
}

fn mib(bytes: u64) -> String {
    format!("{:.1} MiB", bytes as f64 / (1024.0 * 1024.0))
}

/// How much memory locking the allowance permits.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum MlockPlan {
    /// `MCL_CURRENT | MCL_FUTURE`: everything, now and later.
    All,
    /// `MCL_CURRENT` only: what is mapped now fits the limit, later growth is not locked.
    CurrentOnly { limit_bytes: u64 },
    /// Nothing: even what is mapped now exceeds the limit.
    Nothing { limit_bytes: u64 },
}

pub fn plan_mlock(a: &Allowance) -> MlockPlan {
    match a.memlock_limit_bytes {
        _ if a.cap_ipc_lock => MlockPlan::All,
        None => MlockPlan::All,
        Some(limit_bytes) if a.mapped_bytes <= limit_bytes => {
            MlockPlan::CurrentOnly { limit_bytes }
        }
        Some(limit_bytes) => MlockPlan::Nothing { limit_bytes },
    }
}

/// Why `SCHED_FIFO` at `priority` is not allowed, if it is not.
pub fn fifo_refusal(a: &Allowance, priority: i32) -> Option<String> {
    if !(1..=99).contains(&priority) {
        return Some(format!(
            "(priority {priority} out of range 1..=99): loops run at normal priority"
        ));
    }
    if a.cap_sys_nice || a.rtprio_limit >= priority as u64 {
        return None;
    }
    let why = if a.rtprio_limit == 0 {
        "(rtprio 0)".to_string()
    } else {
        format!(
            "(rtprio {} < {priority}: set [realtime] fifo_priority to {} or less)",
            a.rtprio_limit, a.rtprio_limit
        )
    };
    Some(format!(
        "{why}: loops run at normal priority; {README_HINT}"
    ))
}

/// Why pinning to `core` is not allowed, if it is not.
pub fn pin_refusal(a: &Allowance, core: usize) -> Option<String> {
    if a.allowed_cpus.is_empty() || a.allowed_cpus.contains(&core) {
        return None;
    }
    let list: Vec<String> = a.allowed_cpus.iter().map(usize::to_string).collect();
    Some(format!(
        "(this process may run on CPUs {} only: taskset or a cgroup cpuset): runs unpinned",
        list.join(",")
    ))
}

fn pin(a: &Allowance, core: usize) -> RtResult {
    let n = online_cores();
    if core >= n {
        return RtResult::Refused(format!("(no such core, {n} online): runs unpinned"));
    }
    if let Some(why) = pin_refusal(a, core) {
        return RtResult::Refused(why);
    }
    // SAFETY: clearing errno before the call, so a failure reports its own error.
    unsafe { *libc::__errno_location() = 0 };
    if core_affinity::set_for_current(core_affinity::CoreId { id: core }) {
        RtResult::Applied
    } else {
        let e = io::Error::last_os_error();
        let why = if e.raw_os_error() == Some(0) {
            "sched_setaffinity failed".to_string()
        } else {
            e.to_string()
        };
        RtResult::Refused(format!("({why}): runs unpinned"))
    }
}

/// Stack the loop may use without growing its (locked) stack mapping; see [`mlockall`].
const STACK_PREFAULT_BYTES: usize = 1 << 20;

/// Grows the main thread's stack mapping by touching [`STACK_PREFAULT_BYTES`] of it.
#[inline(never)]
fn prefault_stack() {
    let mut buf = [0u8; STACK_PREFAULT_BYTES];
    for i in (0..buf.len()).step_by(4096) {
        // SAFETY: `i` is inside `buf`.
        unsafe { core::ptr::write_volatile(buf.as_mut_ptr().add(i), 1) };
    }
    std::hint::black_box(&buf);
}

/// Locks memory as far as the allowance permits without risking the process. `MCL_CURRENT`
/// marks the stack mapping locked, and a locked stack that must grow past the memlock limit
/// kills the process with SIGSEGV; so before locking only what is mapped, the stack is grown
/// by [`STACK_PREFAULT_BYTES`] (more than the loops use) and that is counted in.
fn mlockall(a: &Allowance) -> RtResult {
    let mut mapped_bytes = a.mapped_bytes;
    let mut plan = plan_mlock(a);
    if plan != MlockPlan::All {
        prefault_stack();
        mapped_bytes = Allowance::current().mapped_bytes;
        plan = plan_mlock(&Allowance {
            mapped_bytes,
            ..a.clone()
        });
    }
    let (flags, partial) = match plan {
        MlockPlan::All => (libc::MCL_CURRENT | libc::MCL_FUTURE, None),
        MlockPlan::CurrentOnly { limit_bytes } => (libc::MCL_CURRENT, Some(limit_bytes)),
        MlockPlan::Nothing { limit_bytes } => {
            return RtResult::Refused(format!(
                "({} mapped > memlock limit {}, no CAP_IPC_LOCK): memory is not locked; {README_HINT}",
                mib(mapped_bytes),
                mib(limit_bytes)
            ));
        }
    };
    // SAFETY: mlockall has no memory-safety preconditions.
    if unsafe { libc::mlockall(flags) } != 0 {
        let e = io::Error::last_os_error();
        return RtResult::Refused(format!("({e}): memory is not locked; {README_HINT}"));
    }
    match partial {
        None => RtResult::Applied,
        Some(limit) => RtResult::Limited(format!(
            "locked the {} mapped now, not what is mapped later (memlock limit {}, no CAP_IPC_LOCK); {README_HINT}",
            mib(mapped_bytes),
            mib(limit)
        )),
    }
}

fn fifo(a: &Allowance, priority: i32) -> RtResult {
    if let Some(why) = fifo_refusal(a, priority) {
        return RtResult::Refused(why);
    }
    let param = libc::sched_param {
        sched_priority: priority,
    };
    // SAFETY: pid 0 is the calling thread; `param` is valid.
    if unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) } != 0 {
        let e = io::Error::last_os_error();
        return RtResult::Refused(format!(
            "({e}): loops run at normal priority; {README_HINT}"
        ));
    }
    RtResult::Applied
}

fn timer_slack(ns: u64) -> RtResult {
    // SAFETY: PR_SET_TIMERSLACK takes an unsigned long by value.
    let rc = unsafe { libc::prctl(libc::PR_SET_TIMERSLACK, ns as libc::c_ulong, 0, 0, 0) };
    if rc != 0 {
        RtResult::Refused(format!("({})", io::Error::last_os_error()))
    } else {
        RtResult::Applied
    }
}

/// Applies the requested steps in a fixed order (pin, mlockall, timer slack, SCHED_FIFO) and
/// reports each. Pinning and scheduling apply to the calling thread (and threads it creates
/// afterwards); call it first thing in `main`.
pub fn apply(req: &RtRequest) -> Vec<RtOutcome> {
    let allowance = Allowance::current();
    let mut out = Vec::new();
    let mut push = |step, result| out.push(RtOutcome { step, result });
    if let Some(core) = req.core {
        push(RtStep::Pin { core }, pin(&allowance, core));
    }
    if req.mlockall {
        push(RtStep::MlockAll, mlockall(&allowance));
    }
    if let Some(ns) = req.timer_slack_ns {
        push(RtStep::TimerSlack { ns }, timer_slack(ns));
    }
    if let Some(priority) = req.fifo_priority {
        push(RtStep::Fifo { priority }, fifo(&allowance, priority));
    }
    out
}

/// Puts the calling thread under the ordinary scheduler (`SCHED_OTHER`) at nice 10: for a
/// helper thread of a real-time process, which would otherwise inherit the loop's `SCHED_FIFO`
/// priority and hold the loop's core while it works, or, without real-time priority, compete
/// with the loop as an equal. Returns whether the kernel agreed to both.
pub fn background_scheduling_for_this_thread() -> bool {
    let param = libc::sched_param { sched_priority: 0 };
    // SAFETY: pid 0 is the calling thread; `param` is a valid sched_param.
    let other = unsafe { libc::sched_setscheduler(0, libc::SCHED_OTHER, &param) == 0 };
    // SAFETY: on Linux a thread id names one thread for PRIO_PROCESS; raising nice is allowed.
    let nice = unsafe {
        let tid = libc::syscall(libc::SYS_gettid) as libc::id_t;
        libc::setpriority(libc::PRIO_PROCESS, tid, 10) == 0
    };
    other && nice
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

    fn user(memlock: Option<u64>, rtprio: u64) -> Allowance {
        Allowance {
            memlock_limit_bytes: memlock,
            rtprio_limit: rtprio,
            cap_ipc_lock: false,
            cap_sys_nice: false,
            allowed_cpus: vec![0, 1],
            mapped_bytes: 3 << 20,
        }
    }

    #[test]
    fn online_cores_is_positive() {
        assert!(online_cores() >= 1);
    }

    #[test]
    fn nothing_requested_nothing_done() {
        assert!(apply(&RtRequest::default()).is_empty());
    }

    #[test]
    fn an_ordinary_user_never_gets_mcl_future_under_a_finite_memlock_limit() {
        let a = user(Some(8 << 20), 0);
        assert_eq!(
            plan_mlock(&a),
            MlockPlan::CurrentOnly {
                limit_bytes: 8 << 20
            }
        );
        let big = Allowance {
            mapped_bytes: 9 << 20,
            ..a.clone()
        };
        assert_eq!(
            plan_mlock(&big),
            MlockPlan::Nothing {
                limit_bytes: 8 << 20
            }
        );
        // Unlimited, or the capability: everything, now and later.
        assert_eq!(plan_mlock(&user(None, 0)), MlockPlan::All);
        let cap = Allowance {
            cap_ipc_lock: true,
            ..big
        };
        assert_eq!(plan_mlock(&cap), MlockPlan::All);
    }

    #[test]
    fn fifo_is_refused_in_one_line_naming_the_limit() {
        assert_eq!(
            fifo_refusal(&user(None, 0), 50).unwrap(),
            "(rtprio 0): loops run at normal priority; see README \"Real-time set-up\""
        );
        let low = fifo_refusal(&user(None, 40), 50).unwrap();
        assert!(
            low.starts_with("(rtprio 40 < 50: set [realtime] fifo_priority to 40 or less)"),
            "{low}"
        );
        assert_eq!(fifo_refusal(&user(None, 50), 50), None);
        let nice = Allowance {
            cap_sys_nice: true,
            ..user(None, 0)
        };
        assert_eq!(fifo_refusal(&nice, 50), None);
        assert!(
            fifo_refusal(&nice, 1000)
                .unwrap()
                .contains("out of range 1..=99")
        );
    }

    #[test]
    fn pinning_outside_the_allowed_cpus_is_refused() {
        let a = Allowance {
            allowed_cpus: vec![0],
            ..user(None, 0)
        };
        assert_eq!(pin_refusal(&a, 0), None);
        assert_eq!(
            pin_refusal(&a, 1).unwrap(),
            "(this process may run on CPUs 0 only: taskset or a cgroup cpuset): runs unpinned"
        );
    }

    #[test]
    fn this_process_allowance_is_readable() {
        let a = Allowance::current();
        assert!(!a.allowed_cpus.is_empty());
        assert!(a.mapped_bytes > 0);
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
                    "rt: pin to core 10000 refused (no such core, {} online): runs unpinned",
                    online_cores()
                )
            );
            assert!(
                bad[1]
                    .to_string()
                    .starts_with("rt: SCHED_FIFO 1000 refused (priority 1000 out of range")
            );
        })
        .join()
        .unwrap();
    }

    #[test]
    fn fifo_applies_or_names_the_limit() {
        let msg = std::thread::spawn(|| {
            let o = &apply(&RtRequest {
                fifo_priority: Some(10),
                ..Default::default()
            })[0];
            o.to_string()
        })
        .join()
        .unwrap();
        // applied (root, or an rtprio limit), or refused in one line that says why and where to
        // read on
        assert!(
            msg == "rt: SCHED_FIFO 10 applied"
                || (msg.starts_with("rt: SCHED_FIFO 10 refused (") && msg.ends_with(README_HINT)),
            "{msg}"
        );
    }
}
