//! A link's life: wait for the run to be live, bridge until it ends or a signal, count.
//!
//! The loop is iceoryx2-link's reactive one: it sleeps on the link's wake-up listener, which
//! the zenoh carrier signals for every frame that arrives and every change of the other side's
//! offers, and propagates on every wake-up. It sleeps in `ppoll` on the listener's descriptor
//! ([`wait_for_wake`]), not in the listener's `timed_wait`. Two things wake nothing, so the
//! sleep is bounded:
//!
//! * a sample published in this domain (the wake-up is the carrier's; iceoryx2-link has no
//!   hook for local publishers, and our real-time publishers do not notify), so while any
//!   bridge is open the wait is at most [`OUTBOUND_POLL`]: that is the added latency of the
//!   outbound direction, half of it on average (a 1 ms poll measured 1.2-1.4 ms one-way median
//!   for imu at 1 kHz, 250 us measured 0.5 ms, for about 5 % of a core more per link);
//! * a service created or removed in this domain: [`Link::discover`] lists every local service
//!   (up to about 2 ms), so it runs every [`DISCOVER_PERIOD`], with the zenoh peer count and
//!   (every [`PATTERN_SCAN_PERIOD`]) the scan for services the link cannot carry at all
//!   (request-response, blackboards), which never reach the allow-list's filter.
//!
//! The run's liveness is watched by a thread of its own ([`LivenessWatch`]): it reads
//! `/proc/locks`, and the kernel freezes every lock list of the machine for that reader
//! (`percpu_down_write` on its lock semaphore, an RCU grace period): the first read after a
//! pause blocks for one to several jiffies (4-16 ms here at `HZ=250`). On the bridging thread
//! that stalled every sample in flight, ten times a second.

use std::cell::RefCell;
use std::rc::Rc;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use iceoryx2::config::Config;
use iceoryx2::node::NodeBuilder;
use iceoryx2::port::listener::Listener;
use iceoryx2::prelude::{
    CallbackProgression, FileDescriptorBased, NodeName, SignalHandlingMode, ipc,
};
use iceoryx2::service::Service as _;
use iceoryx2::service::messaging_pattern::MessagingPattern;
use iceoryx2::service::service_hash::ServiceHash;
use iceoryx2::service::service_name::ServiceName;
use iceoryx2::service::static_config::messaging_pattern::MessagingPattern as Pattern;
use iceoryx2_integrations_zenoh_link_carrier::ZenohCarrier;
use iceoryx2_link::{DiscoveryError, Link};
use iceoryx2_link_tunnel::Tunnel;
use uav_runtime::clock::now_ns;
use uav_runtime::shutdown::stop_requested;
use zenoh::Wait;

use crate::LinkError;
use crate::allow::{self, TOPICS};
use crate::clock::Exchange;
use crate::mirror::mirror_config;
use crate::monitor::{self, EVENT, PUBLISH_SUBSCRIBE};
use crate::run_events::RunEvents;
use crate::settings::Settings;
use crate::silence::Silence;
use crate::stats::{Refused, Stats};
use crate::zenoh_config::zenoh_config;

/// Longest sleep between two propagations while a bridge is open: what a sample published in
/// this domain may wait (with no bridge open, the sleep lasts until the next discovery).
pub const OUTBOUND_POLL: Duration = Duration::from_micros(250);
/// Between two discoveries (local and remote services), liveness checks and peer counts.
pub const DISCOVER_PERIOD: Duration = Duration::from_millis(100);
/// Between two scans for services of patterns the link does not carry.
pub const PATTERN_SCAN_PERIOD: Duration = Duration::from_secs(1);
/// Shortest time between two summary lines on stderr (printed only when something changed).
pub const SUMMARY_PERIOD: Duration = Duration::from_secs(5);
/// Between two looks for the run, waiting for it to become live and then while bridging (the
/// link exits within two of these after the run ends, [`LOOKS_TO_END`]).
pub const LIVENESS_PERIOD: Duration = Duration::from_millis(200);
/// The link's node in the run.
pub const NODE_NAME: &str = "uav-link";
/// The node of the link's own ports: its events and its clock exchange.
pub const PORTS_NODE_NAME: &str = "uav-link-ports";

/// Why a link stopped bridging (both are a clean exit).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Ending {
    /// The run is no longer live (its supervisor let go of the run's lock).
    RunEnded,
    /// SIGTERM or SIGINT.
    Signal,
}

impl Ending {
    pub fn as_str(self) -> &'static str {
        match self {
            Ending::RunEnded => "run ended",
            Ending::Signal => "signal",
        }
    }
}

/// Whether the run is live in this process's domain: someone holds its lock.
pub fn is_live(run_id: &str) -> bool {
    uav_runtime::run_root::live_runs()
        .iter()
        .any(|(id, _)| id == run_id)
}

/// Waits for the run to become live; `Ok(false)` if a signal came first.
fn wait_until_live(s: &Settings) -> Result<bool, LinkError> {
    let start = Instant::now();
    loop {
        if stop_requested() {
            return Ok(false);
        }
        if is_live(&s.run_id) {
            return Ok(true);
        }
        if start.elapsed() >= s.wait {
            return Err(LinkError::NotLive {
                run_id: s.run_id.clone(),
                domain: s.domain_label(),
                wait_s: s.wait.as_secs_f64(),
            });
        }
        std::thread::sleep(LIVENESS_PERIOD);
    }
}

/// How many looks in a row must find the run's lock free before the link takes the run as
/// ended. One look reads `/proc/locks` a page at a time, a few times over, and a lock held
/// throughout can still fall between pages in every one of its reads (rarely, while other
/// locks are taken and freed: `uav_runtime::run_root::live_runs`): a second look, a period
/// later, would have to miss it too.
const LOOKS_TO_END: u32 = 2;

/// A thread that looks whether the run is still live every [`LIVENESS_PERIOD`], off the
/// bridging thread (see the module doc), and raises a flag once [`LOOKS_TO_END`] looks in a
/// row found it not.
struct LivenessWatch {
    ended: Arc<AtomicBool>,
    quit: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl LivenessWatch {
    fn start(run_id: &str) -> LivenessWatch {
        let ended = Arc::new(AtomicBool::new(false));
        let quit = Arc::new(AtomicBool::new(false));
        let (e, q, id) = (ended.clone(), quit.clone(), run_id.to_string());
        let thread = std::thread::Builder::new()
            .name("liveness".into())
            .spawn(move || {
                let mut missed = 0;
                while !q.load(Ordering::Relaxed) {
                    missed = if is_live(&id) { 0 } else { missed + 1 };
                    if missed == LOOKS_TO_END {
                        e.store(true, Ordering::Relaxed);
                        return;
                    }
                    // woken early by the drop of the watch
                    std::thread::park_timeout(LIVENESS_PERIOD);
                }
            })
            .ok();
        LivenessWatch {
            ended,
            quit,
            thread,
        }
    }

    /// Whether the run has ended (a watch that could not start says so at once: the link then
    /// stops rather than outlive its run).
    fn run_ended(&self) -> bool {
        self.thread.is_none() || self.ended.load(Ordering::Relaxed)
    }
}

impl Drop for LivenessWatch {
    fn drop(&mut self) {
        self.quit.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            t.thread().unpark();
            let _ = t.join();
        }
    }
}

/// The hash of each bridge of the allow-list, `[topic][pattern]`, to ask [`Link::bridges`].
fn bridge_hashes() -> [[ServiceHash; 2]; TOPICS.len()] {
    type Hasher = <ipc::Service as iceoryx2::service::Service>::ServiceNameHasher;
    core::array::from_fn(|t| {
        let name = ServiceName::new(TOPICS[t].0).expect("a topic name is a service name");
        let mut h = [ServiceHash::new::<Hasher>(&name, MessagingPattern::PublishSubscribe); 2];
        h[EVENT] = ServiceHash::new::<Hasher>(&name, MessagingPattern::Event);
        h
    })
}

/// Sleeps until `listener` is signalled or `timeout` has passed, then takes its notifications.
///
/// Not [`Listener::timed_wait`]: on a socket pair (the listener of the link's wake-up, a
/// process-local service) it waits with `SO_RCVTIMEO`, which Linux counts in jiffies (a 1 ms
/// timeout sleeps 4 ms at `HZ=250`) and reads as "forever" when zero. `ppoll` sleeps on a
/// high-resolution timer.
fn wait_for_wake<S: iceoryx2::service::Service>(listener: &Listener<S>, timeout: Duration)
where
    Listener<S>: FileDescriptorBased,
{
    // SAFETY: the descriptor is only polled here, while `listener` (its owner) lives.
    let fd = unsafe { listener.file_descriptor().native_handle() };
    let mut pfd = libc::pollfd {
        fd,
        events: libc::POLLIN,
        revents: 0,
    };
    let ts = libc::timespec {
        tv_sec: timeout.as_secs() as libc::time_t,
        tv_nsec: timeout.subsec_nanos() as libc::c_long,
    };
    // SAFETY: one valid pollfd, a valid timespec, no signal mask change.
    let ready = unsafe { libc::ppoll(&mut pfd, 1, &ts, core::ptr::null()) };
    if ready > 0 {
        let _ = listener.try_wait(|_| {});
    }
}

/// Notes every service of the run whose pattern the link cannot carry.
fn scan_uncarried(cfg: &Config, refused: &RefCell<Refused>) {
    let _ = ipc::Service::list(cfg, |d| {
        let why = match d.static_details.messaging_pattern() {
            Pattern::RequestResponse(_) => {
                Some("request-response: the link carries publish-subscribe and event services only")
            }
            Pattern::Blackboard(_) => {
                Some("blackboard: the link carries publish-subscribe and event services only")
            }
            _ => None,
        };
        if let Some(why) = why {
            refused
                .borrow_mut()
                .note(d.static_details.name().as_str(), why);
        }
        CallbackProgression::Continue
    });
}

/// Bridges the run of `s` until it ends or a signal comes; counts into `stats` and `refused`.
pub fn run(
    s: &Settings,
    stats: &mut Stats,
    refused: &Rc<RefCell<Refused>>,
) -> Result<Ending, LinkError> {
    if !wait_until_live(s)? {
        return Ok(Ending::Signal);
    }
    let cfg = uav_runtime::ipc::iox_config(&s.run_id).map_err(LinkError::RunId)?;
    monitor::enable();
    let iox = |what: &str, e: &dyn core::fmt::Debug| LinkError::Iceoryx(format!("{what}: {e:?}"));
    let node = NodeBuilder::new()
        .name(&NodeName::new(NODE_NAME).map_err(|e| iox("the node name", &e))?)
        .config(&cfg)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(|e| iox("cannot create the link's node", &e))?;
    // uav-runtime closes the run's files to their owner whenever it creates a node
    // (`run_root::restrict_to_owner`, not public): if the link's node came first, the run's
    // management segment is world-writable until one of ours does: the node of the link's own
    // ports (its events, its clock exchange) is one.
    let ports = uav_runtime::ipc::Ipc::new(&s.run_id, PORTS_NODE_NAME)
        .map_err(|e| LinkError::Iceoryx(format!("the link's ports: {e}")))?;
    let mut run_events = RunEvents::open(&ports)?;
    let mut clock = Exchange::open(&ports)
        .map_err(|e| LinkError::Iceoryx(format!("the clock exchange: {e}")))?;
    let mut silence = Silence::new(s.down_after);

    let zcfg = zenoh_config(&s.run_id, &s.listen, &s.connect)?;
    let session = zenoh::open(zcfg)
        .wait()
        .map_err(|e| LinkError::ZenohSession(e.to_string()))?;
    let carrier = ZenohCarrier::open(session.clone())
        .map_err(|e| iox("cannot create the zenoh carrier", &e))?;
    let filter = {
        let refused = refused.clone();
        move |name: &ServiceName| {
            let admitted = allow::is_allowed(name.as_str());
            if !admitted && !allow::LOCAL_ONLY.contains(&name.as_str()) {
                refused
                    .borrow_mut()
                    .note(name.as_str(), "not in the allow-list");
            }
            admitted
        }
    };
    let mut link = Link::new(node, Tunnel::new(carrier, &mirror_config(&cfg)))
        .with_filter(filter)
        .with_monitoring();
    let listener = link
        .listener()
        .map_err(|e| iox("cannot create the link's wake-up listener", &e))?;

    let liveness = LivenessWatch::start(&s.run_id);
    let hashes = bridge_hashes();
    let mut next_discover = Instant::now();
    let mut next_scan = Instant::now();
    let mut next_summary = Instant::now() + SUMMARY_PERIOD;
    let mut last_summary = String::new();
    let mut failing: Option<DiscoveryError> = None;
    let ending = loop {
        if stop_requested() {
            break Ending::Signal;
        }
        if liveness.run_ended() {
            break Ending::RunEnded;
        }
        let now = Instant::now();
        if now >= next_discover {
            next_discover = now + DISCOVER_PERIOD;
            stats.discover_cycles += 1;
            match link.discover() {
                Ok(()) => failing = None,
                Err(e) => {
                    stats.discover_errors += 1;
                    if failing != Some(e) {
                        eprintln!("uav-link: discovery failed ({e}), retried every cycle");
                        failing = Some(e);
                    }
                }
            }
            for (t, h) in hashes.iter().enumerate() {
                for p in [PUBLISH_SUBSCRIBE, EVENT] {
                    stats.bridged[t][p] |= link.bridges().contains(&h[p]);
                }
            }
            let peers = session.info().peers_zid().wait().count();
            if stats.set_peers(peers) {
                eprintln!("uav-link: {peers} zenoh peer(s) connected");
            }
            if now >= next_scan {
                next_scan = now + PATTERN_SCAN_PERIOD;
                scan_uncarried(&cfg, refused);
            }
            if now >= next_summary {
                next_summary = now + SUMMARY_PERIOD;
                let line = stats.summary_line(&refused.borrow());
                let body = line.split_once(" s, ").map_or("", |(_, b)| b).to_string();
                if body != last_summary {
                    eprintln!("{line}");
                    last_summary = body;
                }
            }
        }
        stats.propagate_cycles += 1;
        // A failing bridge is reported once by iceoryx2-link itself (error level).
        if link.propagate().is_err() {
            stats.propagate_errors += 1;
        }
        if let Some(m) = clock.step(now_ns)
            && clock.stats.replies == 1
        {
            eprintln!(
                "uav-link: the far clock is {:+.3} ms from ours (+-{:.3} ms)",
                m.offset_ns as f64 * 1e-6,
                m.error_ns() as f64 * 1e-6
            );
        }
        if run_events.flight_is_over() {
            silence.disarm();
        }
        // Watched once the far side flies: before, a link busy creating the far side's mirrors
        // (about 165 ms each) is silent for a few hundred ms without any fault.
        let watched = monitor::flight_inbound() > 0;
        if let Some(change) = watched
            .then(|| silence.observe(monitor::inbound_total(), now_ns()))
            .flatten()
        {
            stats.far_side(change);
            eprintln!("uav-link: {}", change.describe());
            run_events.say(change);
        }
        let poll = if link.bridges().empty() {
            DISCOVER_PERIOD
        } else {
            OUTBOUND_POLL
        };
        let wait = poll.min(next_discover.saturating_duration_since(Instant::now()));
        wait_for_wake(&listener, wait);
    };
    // What the last cycle moved, then the ports, the node and the session go.
    let _ = link.propagate();
    stats.events_failed = run_events.failed;
    stats.clock = clock.stats;
    drop(liveness);
    drop(run_events);
    drop(clock);
    drop(ports);
    drop(listener);
    drop(link);
    let _ = session.close().wait();
    Ok(ending)
}
