//! The only uav-rt code that touches iceoryx2.
//!
//! * A **run id** isolates one stack: every process of the run builds its iceoryx2 [`Config`]
//!   with [`iox_config`], which sets the prefix `uav.<uid>.<run>.` on every file iceoryx2
//!   creates and the root directory `<user's base>/<run>/` ([`crate::run_root`]: one base per
//!   Unix user, owner-only). Two runs, or two users, never meet; [`teardown`] removes everything
//!   a run left behind.
//! * Every topic is declared from its [`Topic`] descriptor by one function
//!   ([`open_pubsub`]/[`open_event`]), which every process calls, so publisher and subscriber
//!   can never disagree on type or QoS. Each topic is a publish-subscribe service and an event
//!   service of the same name; a [`Publisher`] made with [`Wakeup::Notify`] notifies after each
//!   send, so a [`Listener`] can sleep until data arrives.
//! * Samples are always copied out and released at once; nothing holds a sample across cycles.
//! * Nodes are created with iceoryx2's signal handling disabled: [`crate::shutdown`] owns
//!   SIGTERM/SIGINT.
//! * [`StateStore`] keeps one `Copy` value in an iceoryx2 blackboard (the position loop's
//!   virtual states, the plant's state) so that a restarted process resumes from it.

use core::fmt;
use core::marker::PhantomData;
use core::time::Duration;
use std::sync::Once;

use iceoryx2::config::Config;
use iceoryx2::node::{Node, NodeBuilder, NodeState, NodeView};
use iceoryx2::prelude::{
    CallbackProgression, FileName, LogLevel, NodeName, Path, SemanticString, ServiceName,
    SignalHandlingMode, ZeroCopySend, ipc,
};
use iceoryx2::service::builder::event::{EventCreateError, EventOpenError, EventOpenOrCreateError};
use iceoryx2::service::builder::publish_subscribe::{
    PublishSubscribeCreateError, PublishSubscribeOpenError, PublishSubscribeOpenOrCreateError,
};
use iceoryx2::service::port_factory::event::PortFactory as EventFactory;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;
use uav_msgs::{Qos, Topic};

mod ports;
mod request_response;
mod state_store;

pub use ports::{Listener, Publisher, Subscriber};
pub use request_response::{Client, Server};
pub use state_store::{STATE_SLOTS, StateStore};

use crate::run_root::restrict_to_owner;
pub use crate::run_root::{
    leftovers, max_run_id_len, run_prefix, run_root, teardown, validate_run_id,
};

/// Attempts of an open-or-create that hit a service being torn down or half-cleaned.
const OPEN_ATTEMPTS: u32 = 20;
const OPEN_RETRY_PAUSE: Duration = Duration::from_millis(10);

/// What went wrong in the IPC layer.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum IpcError {
    /// The run id is empty, too long for the user's iceoryx2 base or has characters other than
    /// `[A-Za-z0-9_-]`.
    #[error(
        "invalid run id `{run_id}`: use 1 to {max_len} characters of A-Z, a-z, 0-9, `-`, `_` \
         (the limit keeps iceoryx2's socket paths under {base} within 107 bytes)"
    )]
    InvalidRunId {
        run_id: String,
        max_len: usize,
        base: String,
    },
    /// The user's iceoryx2 base directory is unusable (not the user's own, not creatable).
    #[error("{0}")]
    Root(String),
    /// A node, service or port name is not acceptable to iceoryx2.
    #[error("invalid iceoryx2 name `{name}`: {reason}")]
    InvalidName { name: String, reason: String },
    /// The iceoryx2 node could not be created (permissions, full /dev/shm, ...).
    #[error("cannot create iceoryx2 node `{node}`: {detail}")]
    Node { node: String, detail: String },
    /// The service exists in this run but with another message type, layout or QoS.
    #[error("service `{service}` of this run exists with another message layout or QoS: {detail}")]
    Incompatible { service: String, detail: String },
    /// The service could not be opened or created for another reason (permissions, corrupted
    /// after retries, too many nodes, ...).
    #[error("cannot open or create service `{service}`: {detail}")]
    ServiceUnavailable { service: String, detail: String },
    /// A port (publisher, subscriber, notifier, listener, reader, writer) could not be created,
    /// typically because the service's maximum number of that port is reached.
    #[error("cannot create a port on service `{service}`: {detail}")]
    Port { service: String, detail: String },
    /// Publishing or notifying failed.
    #[error("cannot send on service `{service}`: {detail}")]
    Send { service: String, detail: String },
    /// Receiving or waiting failed.
    #[error("cannot receive on service `{service}`: {detail}")]
    Receive { service: String, detail: String },
    /// Listing or cleaning the run's nodes failed.
    #[error("cannot list or clean the run's nodes: {0}")]
    Nodes(String),
}

fn init_logging() {
    static ONCE: Once = Once::new();
    // iceoryx2 reports every failure it returns at debug level, and warns when it falls back to
    // its defaults; we pass our config explicitly and report errors ourselves, so only its own
    // errors are shown unless IOX2_LOG_LEVEL says otherwise.
    ONCE.call_once(|| iceoryx2::prelude::set_log_level_from_env_or(LogLevel::Error));
}

/// The iceoryx2 config of a run: default settings with the run's prefix and root path, and no
/// config file (so every process of the run agrees whatever files exist on the machine).
pub fn iox_config(run_id: &str) -> Result<Config, IpcError> {
    init_logging();
    validate_run_id(run_id)?;
    crate::run_root::ensure_base()?;
    let mut cfg = Config::default();
    let prefix = run_prefix(run_id);
    cfg.global.prefix = FileName::new(prefix.as_bytes()).map_err(|e| IpcError::InvalidName {
        name: prefix.clone(),
        reason: format!("{e:?}"),
    })?;
    let root = run_root(run_id);
    let root_path = Path::new(root.as_bytes()).map_err(|e| IpcError::InvalidName {
        name: root.clone(),
        reason: format!("{e:?}"),
    })?;
    cfg.global.set_root_path(&root_path);
    Ok(cfg)
}

/// Topic `T`'s services held open by [`Ipc::hold`] (they live while this does).
pub struct HeldTopic<T: Topic> {
    _pubsub: PubSubFactory<ipc::Service, T::Msg, ()>,
    _event: EventFactory<ipc::Service>,
}

impl<T: Topic> HeldTopic<T> {
    /// How many publishers the topic has now (a bridge's mirror publisher counts).
    pub fn publishers(&self) -> usize {
        use iceoryx2::service::port_factory::PortFactory;
        self._pubsub.dynamic_config().number_of_publishers()
    }

    /// How many subscribers the topic has now (a bridge's exporting subscriber counts).
    pub fn subscribers(&self) -> usize {
        use iceoryx2::service::port_factory::PortFactory;
        self._pubsub.dynamic_config().number_of_subscribers()
    }

    /// The topic's publishers now, each with the name of its node (run `run_id`'s live nodes
    /// whose details are readable; a publisher on any other is left out): the ids as
    /// [`Subscriber::next_with_origin`] gives them. For the recorder, which samples crossed a
    /// link (`uav-link`'s mirror publishers are on its node).
    pub fn publisher_nodes(&self, run_id: &str) -> Result<Vec<(u128, String)>, IpcError> {
        publisher_nodes_of(&self._pubsub, run_id)
    }
}

/// The publishers of the topic of `factory` now, each with the name of its node (see
/// [`HeldTopic::publisher_nodes`]).
pub(super) fn publisher_nodes_of<M>(
    factory: &PubSubFactory<ipc::Service, M, ()>,
    run_id: &str,
) -> Result<Vec<(u128, String)>, IpcError>
where
    M: fmt::Debug + Copy + ZeroCopySend + 'static,
{
    use iceoryx2::service::port_factory::PortFactory;
    let cfg = iox_config(run_id)?;
    let mut nodes = Vec::new();
    Node::<ipc::Service>::list(&cfg, |state| {
        if let NodeState::Alive(v) = &state
            && let Some(d) = v.details().as_ref()
        {
            nodes.push((*v.id(), d.name().as_str().to_string()));
        }
        CallbackProgression::Continue
    })
    .map_err(|e| IpcError::Nodes(format!("{e:?}")))?;
    let mut ids = Vec::new();
    factory.dynamic_config().list_publishers(|p| {
        if let Some((_, name)) = nodes.iter().find(|(id, _)| *id == p.node_id) {
            ids.push((p.publisher_id.value(), name.clone()));
        }
        CallbackProgression::Continue
    });
    Ok(ids)
}

/// Liveness of a node of the run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NodeLiveness {
    Alive,
    /// Its process died without cleaning up; [`cleanup_dead_nodes`] removes its resources.
    Dead,
    /// Not readable by this process, or inconsistent.
    Unknown,
}

/// One node of the run, from [`list_nodes`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct NodeInfo {
    pub name: Option<String>,
    pub pid: Option<i32>,
    pub liveness: NodeLiveness,
}

fn node_details<V: NodeView>(v: &V) -> (Option<String>, Option<i32>) {
    match v.details() {
        Some(d) => (
            Some(d.name().as_str().to_string()),
            Some(d.process_id().value()),
        ),
        None => (None, None),
    }
}

/// Lists the nodes of the run (name, pid, liveness).
pub fn list_nodes(run_id: &str) -> Result<Vec<NodeInfo>, IpcError> {
    let cfg = iox_config(run_id)?;
    let mut out = Vec::new();
    Node::<ipc::Service>::list(&cfg, |state| {
        let info = match &state {
            NodeState::Alive(v) => {
                let (name, pid) = node_details(v);
                NodeInfo {
                    name,
                    pid,
                    liveness: NodeLiveness::Alive,
                }
            }
            NodeState::Dead(v) => {
                let (name, pid) = node_details(v);
                NodeInfo {
                    name,
                    pid,
                    liveness: NodeLiveness::Dead,
                }
            }
            NodeState::Inaccessible(_) | NodeState::Undefined(_) => NodeInfo {
                name: None,
                pid: None,
                liveness: NodeLiveness::Unknown,
            },
        };
        out.push(info);
        CallbackProgression::Continue
    })
    .map_err(|e| IpcError::Nodes(format!("{e:?}")))?;
    Ok(out)
}

/// Removes the stale resources of every dead node of the run (its ports are deregistered from
/// all services, so a restarted process finds free publisher slots and a publisher stops
/// delivering to a dead subscriber). Returns how many dead nodes were cleaned. iceoryx2 does
/// nothing in the background: the supervisor calls this before restarting a process. (Creating
/// a node also cleans dead nodes, by iceoryx2's default.)
pub fn cleanup_dead_nodes(run_id: &str) -> Result<usize, IpcError> {
    let cfg = iox_config(run_id)?;
    let mut dead = Vec::new();
    Node::<ipc::Service>::list(&cfg, |state| {
        if let NodeState::Dead(v) = state {
            dead.push(v);
        }
        CallbackProgression::Continue
    })
    .map_err(|e| IpcError::Nodes(format!("{e:?}")))?;
    let mut cleaned = 0;
    for v in dead {
        if v.try_remove_stale_resources().is_ok() {
            cleaned += 1;
        }
    }
    Ok(cleaned)
}

/// Whether a [`Publisher`] fires the topic's event after each sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Wakeup {
    /// `send` also notifies (one syscall): for event-triggered consumers.
    Notify,
    /// `send` only publishes: for timer-triggered consumers.
    Silent,
}

/// One process's iceoryx2 node in a run.
pub struct Ipc {
    run_id: String,
    node: Node<ipc::Service>,
}

impl fmt::Debug for Ipc {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Ipc")
            .field("run_id", &self.run_id)
            .field("node", &self.node.name().as_str())
            .finish()
    }
}

fn service_name(name: &str) -> Result<ServiceName, IpcError> {
    ServiceName::new(name).map_err(|e| IpcError::InvalidName {
        name: name.to_string(),
        reason: format!("{e:?}"),
    })
}

fn pubsub_open_hint(e: &PublishSubscribeOpenError) -> Option<&'static str> {
    use PublishSubscribeOpenError as E;
    Some(match e {
        E::IncompatibleTypes => "its message type name, size or alignment differ from ours",
        E::IncompatibleMessagingPattern => "it is not a publish-subscribe service",
        E::IncompatibleAttributes => "its attributes differ",
        E::DoesNotSupportRequestedMinBufferSize => "its subscriber buffer is smaller than ours",
        E::DoesNotSupportRequestedMinHistorySize => "its history is shorter than ours",
        E::DoesNotSupportRequestedMinSubscriberBorrowedSamples => {
            "it allows fewer borrowed samples than ours"
        }
        E::DoesNotSupportRequestedAmountOfPublishers => "it allows fewer publishers than ours",
        E::DoesNotSupportRequestedAmountOfSubscribers => "it allows fewer subscribers than ours",
        E::DoesNotSupportRequestedAmountOfNodes => "it allows fewer nodes than ours",
        E::IncompatibleOverflowBehavior => "its safe-overflow setting differs from ours",
        _ => return None,
    })
}

fn event_open_hint(e: &EventOpenError) -> Option<&'static str> {
    use EventOpenError as E;
    Some(match e {
        E::IncompatibleMessagingPattern => "it is not an event service",
        E::IncompatibleAttributes => "its attributes differ",
        E::IncompatibleDeadline => "its deadline differs",
        E::IncompatibleNotifierCreatedEvent
        | E::IncompatibleNotifierDroppedEvent
        | E::IncompatibleNotifierDeadEvent => "its notifier life-cycle events differ",
        E::DoesNotSupportRequestedAmountOfNotifiers => "it allows fewer notifiers than ours",
        E::DoesNotSupportRequestedAmountOfListeners => "it allows fewer listeners than ours",
        E::DoesNotSupportRequestedMaxEventId => "its largest event id is smaller than ours",
        E::DoesNotSupportRequestedAmountOfNodes => "it allows fewer nodes than ours",
        _ => return None,
    })
}

/// What to do with an error of one attempt to open a service.
enum Attempt {
    /// The service exists with settings that do not match ours: say so.
    Incompatible(String),
    /// A previous instance is being torn down or created: clean and retry.
    Retry,
    /// Anything else: give up.
    Fail,
}

/// Runs `open` until it succeeds, at most [`OPEN_ATTEMPTS`] times, cleaning
/// dead nodes between attempts that `classify` says to retry.
fn open_with_retries<F, E: fmt::Debug>(
    node: &Node<ipc::Service>,
    name: &str,
    mut open: impl FnMut() -> Result<F, E>,
    classify: impl Fn(&E) -> Attempt,
) -> Result<F, IpcError> {
    let mut last = String::new();
    for _ in 0..OPEN_ATTEMPTS {
        let e = match open() {
            Ok(f) => return Ok(f),
            Err(e) => e,
        };
        match classify(&e) {
            Attempt::Incompatible(detail) => {
                return Err(IpcError::Incompatible {
                    service: name.to_string(),
                    detail,
                });
            }
            Attempt::Retry => {
                last = format!("{e:?}");
                node.try_cleanup_dead_nodes();
                std::thread::sleep(OPEN_RETRY_PAUSE);
            }
            Attempt::Fail => {
                return Err(IpcError::ServiceUnavailable {
                    service: name.to_string(),
                    detail: format!("{e:?}"),
                });
            }
        }
    }
    Err(IpcError::ServiceUnavailable {
        service: name.to_string(),
        detail: format!("still failing after {OPEN_ATTEMPTS} attempts: {last}"),
    })
}

/// Declares the publish-subscribe service `name` with payload `M` and QoS `qos` (open or create,
/// retrying while a previous instance is being torn down). Every topic goes through this
/// function; tests use it directly to provoke a mismatch.
pub(crate) fn open_pubsub<M>(
    node: &Node<ipc::Service>,
    name: &str,
    qos: &Qos,
) -> Result<PubSubFactory<ipc::Service, M, ()>, IpcError>
where
    M: fmt::Debug + Copy + ZeroCopySend + 'static,
{
    let sname = service_name(name)?;
    use PublishSubscribeCreateError as C;
    use PublishSubscribeOpenError as O;
    use PublishSubscribeOpenOrCreateError as E;
    let open = || {
        node.service_builder(&sname)
            .publish_subscribe::<M>()
            .history_size(qos.history_size)
            .subscriber_max_buffer_size(qos.subscriber_max_buffer_size)
            .subscriber_max_borrowed_samples(2)
            .enable_safe_overflow(qos.enable_safe_overflow)
            .max_publishers(qos.max_publishers)
            .max_subscribers(qos.max_subscribers)
            .max_nodes(qos.max_nodes)
            .open_or_create()
    };
    let classify = |e: &E| match e {
        E::PublishSubscribeOpenError(o) if pubsub_open_hint(o).is_some() => Attempt::Incompatible(
            format!("{} ({o:?})", pubsub_open_hint(o).unwrap_or_default()),
        ),
        E::SystemInFlux
        | E::PublishSubscribeOpenError(
            O::IsMarkedForDestruction
            | O::ServiceInCorruptedState
            | O::DoesNotExist
            | O::HangsInCreation,
        )
        | E::PublishSubscribeCreateError(
            C::AlreadyExists
            | C::IsBeingCreatedByAnotherInstance
            | C::ServiceInCorruptedState
            | C::HangsInCreation,
        ) => Attempt::Retry,
        _ => Attempt::Fail,
    };
    open_with_retries(node, name, open, classify)
}

/// Declares the event service `name` sized after the topic's QoS (notifiers = publishers,
/// listeners = subscribers).
pub(crate) fn open_event(
    node: &Node<ipc::Service>,
    name: &str,
    qos: &Qos,
) -> Result<EventFactory<ipc::Service>, IpcError> {
    let sname = service_name(name)?;
    use EventCreateError as C;
    use EventOpenError as O;
    use EventOpenOrCreateError as E;
    let open = || {
        node.service_builder(&sname)
            .event()
            .max_notifiers(qos.max_publishers)
            .max_listeners(qos.max_subscribers)
            .max_nodes(qos.max_nodes)
            .open_or_create()
    };
    let classify = |e: &E| match e {
        E::EventOpenError(o) if event_open_hint(o).is_some() => Attempt::Incompatible(format!(
            "{} ({o:?})",
            event_open_hint(o).unwrap_or_default()
        )),
        E::SystemInFlux
        | E::EventOpenError(
            O::IsMarkedForDestruction
            | O::ServiceInCorruptedState
            | O::DoesNotExist
            | O::HangsInCreation,
        )
        | E::EventCreateError(
            C::AlreadyExists | C::IsBeingCreatedByAnotherInstance | C::ServiceInCorruptedState,
        ) => Attempt::Retry,
        _ => Attempt::Fail,
    };
    open_with_retries(node, name, open, classify)
}

impl Ipc {
    /// Creates this process's node `node_name` in run `run_id`.
    pub fn new(run_id: &str, node_name: &str) -> Result<Ipc, IpcError> {
        let cfg = iox_config(run_id)?;
        let name = NodeName::new(node_name).map_err(|e| IpcError::InvalidName {
            name: node_name.to_string(),
            reason: format!("{e:?}"),
        })?;
        let node = NodeBuilder::new()
            .name(&name)
            .config(&cfg)
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<ipc::Service>()
            .map_err(|e| IpcError::Node {
                node: node_name.to_string(),
                detail: format!("{e:?}"),
            })?;
        restrict_to_owner(run_id);
        Ok(Ipc {
            run_id: run_id.to_string(),
            node,
        })
    }

    pub fn run_id(&self) -> &str {
        &self.run_id
    }

    pub fn node_name(&self) -> &str {
        self.node.name().as_str()
    }

    /// Removes the stale resources of dead nodes of this run; returns how many were cleaned.
    pub fn cleanup_dead_nodes(&self) -> usize {
        self.node.try_cleanup_dead_nodes().cleanups as usize
    }

    /// A publisher on topic `T`; with [`Wakeup::Notify`] it also owns a notifier on the topic's
    /// event service.
    pub fn publisher<T: Topic>(&self, wakeup: Wakeup) -> Result<Publisher<T>, IpcError> {
        let factory = open_pubsub::<T::Msg>(&self.node, T::NAME, &T::QOS)?;
        let port = factory
            .publisher_builder()
            .create()
            .map_err(|e| IpcError::Port {
                service: T::NAME.to_string(),
                detail: format!("publisher: {e:?}"),
            })?;
        let notifier = match wakeup {
            Wakeup::Silent => None,
            Wakeup::Notify => Some(
                open_event(&self.node, T::NAME, &T::QOS)?
                    .notifier_builder()
                    .create()
                    .map_err(|e| IpcError::Port {
                        service: T::NAME.to_string(),
                        detail: format!("notifier: {e:?}"),
                    })?,
            ),
        };
        Ok(Publisher {
            port,
            notifier,
            seq: 0,
            instance: 0,
            _topic: PhantomData,
        })
    }

    /// Topic `T`'s publish-subscribe and event services, opened (or created) with our QoS and
    /// held open without a port: what a bridge (`uav-link`) holds so that the services exist,
    /// with our QoS, before any process of its half publishes or subscribes.
    pub fn hold<T: Topic>(&self) -> Result<HeldTopic<T>, IpcError> {
        Ok(HeldTopic {
            _pubsub: open_pubsub::<T::Msg>(&self.node, T::NAME, &T::QOS)?,
            _event: open_event(&self.node, T::NAME, &T::QOS)?,
        })
    }

    /// A consumer's subscriber on topic `T`: queue of `T::QOS.consumer_buffer_size` (128 on
    /// control topics, drained every cycle: latest value wins).
    pub fn subscriber<T: Topic>(&self) -> Result<Subscriber<T>, IpcError> {
        self.subscriber_with_buffer(T::QOS.consumer_buffer_size)
    }

    /// The recorder's subscriber on topic `T`: the deepest queue the service allows, so that
    /// every sample is seen in order (read it with [`Subscriber::next`]).
    pub fn recorder<T: Topic>(&self) -> Result<Subscriber<T>, IpcError> {
        self.subscriber_with_buffer(T::QOS.subscriber_max_buffer_size)
    }

    fn subscriber_with_buffer<T: Topic>(&self, buffer: usize) -> Result<Subscriber<T>, IpcError> {
        let factory = open_pubsub::<T::Msg>(&self.node, T::NAME, &T::QOS)?;
        let port = factory
            .subscriber_builder()
            .buffer_size(buffer)
            .create()
            .map_err(|e| IpcError::Port {
                service: T::NAME.to_string(),
                detail: format!("subscriber: {e:?}"),
            })?;
        Ok(Subscriber {
            port,
            factory,
            _topic: PhantomData,
        })
    }

    /// A listener on topic `T`'s event service, woken by publishers made with [`Wakeup::Notify`].
    pub fn listener<T: Topic>(&self) -> Result<Listener<T>, IpcError> {
        let port = open_event(&self.node, T::NAME, &T::QOS)?
            .listener_builder()
            .create()
            .map_err(|e| IpcError::Port {
                service: T::NAME.to_string(),
                detail: format!("listener: {e:?}"),
            })?;
        Ok(Listener {
            port,
            _topic: PhantomData,
        })
    }

    /// Opens the state store `name` of this run, or creates it holding `initial`. See
    /// [`StateStore`].
    pub fn state_store<V>(&self, name: &str, initial: V) -> Result<StateStore<V>, IpcError>
    where
        V: fmt::Debug + Copy + ZeroCopySend + 'static,
    {
        StateStore::open_or_create(self, name, initial)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::clock;
    use uav_msgs::{
        ActuatorTopic, CONTROL_QOS, CameraTopic, Imu, ImuTopic, LOG_QOS, SetpointTopic, Truth,
        TruthTopic,
    };

    /// A run id unique to this test and process, torn down when dropped (even on failure).
    struct Run(String);
    impl Run {
        fn new(tag: &str) -> Run {
            let id = format!("t{}-{tag}", std::process::id());
            teardown(&id);
            Run(id)
        }
    }
    impl Drop for Run {
        fn drop(&mut self) {
            teardown(&self.0);
        }
    }

    fn imu(x: f64) -> Imu {
        Imu {
            omega_rad_s: [x, 0.0, 0.0],
            ..Default::default()
        }
    }

    #[test]
    fn run_ids_are_checked() {
        assert!(validate_run_id("abc-1_X").is_ok());
        for bad in ["", "a.b", "a/b", "a b", &"x".repeat(max_run_id_len() + 1)] {
            let e = iox_config(bad).unwrap_err();
            assert!(matches!(e, IpcError::InvalidRunId { .. }), "{bad}: {e}");
        }
        let e = iox_config(&"x".repeat(max_run_id_len() + 1)).unwrap_err();
        assert!(
            e.to_string()
                .contains(&format!("use 1 to {} characters", max_run_id_len())),
            "{e}"
        );
        let longest = "x".repeat(max_run_id_len());
        assert!(iox_config(&longest).is_ok());
    }

    #[test]
    fn longest_run_id_works_end_to_end() {
        let mut id = format!("t{}-", std::process::id());
        while id.len() < max_run_id_len() {
            id.push('x');
        }
        let run = Run(id);
        teardown(&run.0);
        let a = Ipc::new(&run.0, "a_node_name_of_some_length").unwrap();
        let mut p = a.publisher::<SetpointTopic>(Wakeup::Notify).unwrap();
        let l = a.listener::<SetpointTopic>().unwrap();
        let mut s = a.subscriber::<SetpointTopic>().unwrap();
        let mut st = a.state_store::<u64>("position_state", 1).unwrap();
        st.write(2).unwrap();
        p.send(Default::default()).unwrap();
        assert!(l.wait(Duration::from_secs(1)).unwrap());
        assert!(s.latest().unwrap().is_some());
        // the listener socket, with the longest (39-digit) port id, fits sun_path
        let worst = run_root(&run.0).len() + run_prefix(&run.0).len() + 39 + ".event".len();
        assert!(worst <= 107, "{worst}");
        assert!(leftovers(&run.0).iter().any(|p| p.ends_with(".event")));
    }

    #[test]
    fn latest_value_wins() {
        let run = Run::new("latest");
        let a = Ipc::new(&run.0, "plant").unwrap();
        let b = Ipc::new(&run.0, "attitude").unwrap();
        let mut sub = b.subscriber::<ImuTopic>().unwrap();
        let mut publ = a.publisher::<ImuTopic>(Wakeup::Silent).unwrap();
        assert_eq!(sub.latest().unwrap(), None);
        for k in 0..5 {
            publ.send(imu(k as f64)).unwrap();
        }
        let got = sub.latest().unwrap().expect("a sample");
        assert_eq!(got.header.seq, 4);
        assert_eq!(got.omega_rad_s[0], 4.0);
        assert!(got.header.publish_ns > 0 && got.header.publish_ns <= clock::now_ns());
        assert_eq!(sub.latest().unwrap(), None, "nothing new");
        // a late subscriber gets the last sample (history 1), but only once the publisher
        // updates its connections (at its next send, or explicitly)
        let mut late = b.subscriber::<ImuTopic>().unwrap();
        assert_eq!(late.next().unwrap(), None);
        publ.update_connections().unwrap();
        assert_eq!(late.next().unwrap().map(|m| m.header.seq), Some(4));
        assert_eq!(late.next().unwrap(), None);
    }

    #[test]
    fn recorder_sees_every_truth_sample_in_order() {
        let run = Run::new("truth");
        let a = Ipc::new(&run.0, "plant").unwrap();
        let b = Ipc::new(&run.0, "recorder").unwrap();
        let mut sub = b.subscriber::<TruthTopic>().unwrap();
        assert_eq!(sub.buffer_size(), LOG_QOS.subscriber_max_buffer_size);
        let mut publ = a.publisher::<TruthTopic>(Wakeup::Silent).unwrap();
        for k in 0..1000 {
            publ.send(Truth {
                t_s: k as f64 * 1e-3,
                ..Default::default()
            })
            .unwrap();
        }
        for k in 0..1000u64 {
            let m = sub
                .next()
                .unwrap()
                .unwrap_or_else(|| panic!("sample {k} missing"));
            assert_eq!(m.header.seq, k);
            assert_eq!(m.t_s, k as f64 * 1e-3);
        }
        assert_eq!(sub.next().unwrap(), None);
    }

    #[test]
    fn runs_do_not_meet() {
        let r1 = Run::new("iso1");
        let r2 = Run::new("iso2");
        let a = Ipc::new(&r1.0, "plant").unwrap();
        let b = Ipc::new(&r2.0, "plant").unwrap();
        let mut s1 = a.subscriber::<CameraTopic>().unwrap();
        let mut s2 = b.subscriber::<CameraTopic>().unwrap();
        let mut p1 = a.publisher::<CameraTopic>(Wakeup::Silent).unwrap();
        p1.send(Default::default()).unwrap();
        assert!(s1.latest().unwrap().is_some());
        assert_eq!(s2.latest().unwrap(), None);
        // and each run lists only its own nodes
        assert_eq!(list_nodes(&r2.0).unwrap().len(), 1);
    }

    #[test]
    fn teardown_leaves_nothing() {
        let run = Run::new("teardown");
        {
            let a = Ipc::new(&run.0, "plant").unwrap();
            let b = Ipc::new(&run.0, "attitude").unwrap();
            let mut p = a.publisher::<ActuatorTopic>(Wakeup::Notify).unwrap();
            let mut s = b.subscriber::<ActuatorTopic>().unwrap();
            let l = b.listener::<ActuatorTopic>().unwrap();
            let mut st = a.state_store::<[f64; 6]>("pos_state", [0.0; 6]).unwrap();
            st.write([1.0; 6]).unwrap();
            p.send(Default::default()).unwrap();
            assert!(l.wait(Duration::from_secs(1)).unwrap());
            assert!(s.latest().unwrap().is_some());
            assert!(!leftovers(&run.0).is_empty());
        }
        // What a clean shutdown leaves behind.
        let after_drop = leftovers(&run.0);
        eprintln!("after clean drop: {after_drop:#?}");
        teardown(&run.0);
        assert_eq!(leftovers(&run.0), Vec::<String>::new());
        assert!(!std::path::Path::new(&run_root(&run.0)).exists());
    }

    #[derive(Debug, Clone, Copy, ZeroCopySend)]
    #[repr(C)]
    #[type_name("uav_rt::Imu")]
    struct ImposterImu {
        r: [f64; 9],
    }

    #[derive(Debug, Clone, Copy, ZeroCopySend)]
    #[repr(C)]
    #[type_name("test::Other")]
    struct Other {
        x: u64,
    }

    #[test]
    fn incompatible_service_is_named() {
        let run = Run::new("mismatch");
        let a = Ipc::new(&run.0, "plant").unwrap();
        let _p = a.publisher::<ImuTopic>(Wakeup::Notify).unwrap();
        // same type name, other layout
        let e = open_pubsub::<ImposterImu>(&a.node, ImuTopic::NAME, &CONTROL_QOS)
            .err()
            .unwrap();
        assert!(matches!(e, IpcError::Incompatible { .. }), "{e}");
        let msg = e.to_string();
        assert!(
            msg.starts_with(
                "service `imu` of this run exists with another message layout or QoS: "
            ),
            "{msg}"
        );
        eprintln!("{msg}");
        // other type
        let e = open_pubsub::<Other>(&a.node, ImuTopic::NAME, &CONTROL_QOS)
            .err()
            .unwrap();
        assert!(e.to_string().contains("IncompatibleTypes"), "{e}");
        // same type, other QoS
        let e = open_pubsub::<Imu>(&a.node, ImuTopic::NAME, &LOG_QOS)
            .err()
            .unwrap();
        assert!(matches!(e, IpcError::Incompatible { .. }), "{e}");
        eprintln!("{e}");
        // a blackboard with another value type
        let _s = a.state_store::<[f64; 6]>("st", [0.0; 6]).unwrap();
        let e = a.state_store::<[f64; 3]>("st", [0.0; 3]).err().unwrap();
        assert!(matches!(e, IpcError::Incompatible { .. }), "{e}");
    }

    #[test]
    fn notifier_wakes_listener() {
        let run = Run::new("event");
        let a = Ipc::new(&run.0, "plant").unwrap();
        let b = Ipc::new(&run.0, "attitude").unwrap();
        let l = b.listener::<ImuTopic>().unwrap();
        let mut s = b.subscriber::<ImuTopic>().unwrap();
        let mut p = a.publisher::<ImuTopic>(Wakeup::Notify).unwrap();
        let mut silent = a.publisher::<ImuTopic>(Wakeup::Silent).unwrap();
        let t0 = clock::now_ns();
        assert!(!l.wait(Duration::from_millis(20)).unwrap(), "timeout");
        assert!(clock::now_ns() - t0 >= 19_000_000);
        for _ in 0..3 {
            p.send(imu(1.0)).unwrap();
        }
        assert!(l.wait(Duration::from_secs(1)).unwrap());
        // all three notifications were consumed by one wait
        assert!(!l.wait(Duration::from_millis(5)).unwrap());
        assert_eq!(s.latest().unwrap().map(|m| m.header.seq), Some(2));
        silent.send(imu(2.0)).unwrap();
        assert!(!l.drain().unwrap());
        assert_eq!(s.latest().unwrap().map(|m| m.omega_rad_s[0]), Some(2.0));
        // woken from another thread while blocked
        drop(p); // free the publisher slot (max 2) for the thread, before it starts
        let run_id = run.0.clone();
        let h = std::thread::spawn(move || {
            let c = Ipc::new(&run_id, "position").unwrap();
            let mut p = c.publisher::<ImuTopic>(Wakeup::Notify);
            std::thread::sleep(Duration::from_millis(50));
            p.as_mut().unwrap().send(imu(3.0)).unwrap();
        });
        assert!(l.wait(Duration::from_secs(5)).unwrap());
        h.join().unwrap();
    }

    #[test]
    fn state_survives_its_writer_while_someone_holds_it() {
        let run = Run::new("state");
        let holder = Ipc::new(&run.0, "supervisor").unwrap();
        let keep;
        {
            let a = Ipc::new(&run.0, "position").unwrap();
            let mut st = a.state_store::<[f64; 6]>("pos_state", [0.0; 6]).unwrap();
            assert!(st.created());
            assert_eq!(st.read(), [0.0; 6]);
            keep = holder
                .state_store::<[f64; 6]>("pos_state", [9.0; 6])
                .unwrap();
            assert!(!keep.created());
            st.write([1.0, 2.0, 3.0, 4.0, 5.0, 6.0]).unwrap();
        }
        let c = Ipc::new(&run.0, "position").unwrap();
        let mut st = c.state_store::<[f64; 6]>("pos_state", [9.0; 6]).unwrap();
        assert!(!st.created());
        assert_eq!(st.read(), [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
        // the writer slot is free again
        st.write([7.0; 6]).unwrap();
        assert_eq!(keep.read(), [7.0; 6]);
    }

    #[test]
    fn state_without_holder_is_gone_with_its_last_user() {
        let run = Run::new("state2");
        {
            let a = Ipc::new(&run.0, "position").unwrap();
            let mut st = a.state_store::<u64>("s", 0).unwrap();
            st.write(42).unwrap();
        }
        let c = Ipc::new(&run.0, "position").unwrap();
        let st = c.state_store::<u64>("s", 5).unwrap();
        assert!(st.created());
        assert_eq!(st.read(), 5);
    }

    /// Child process for `dead_node_is_cleaned_and_state_survives`: not a test on its own.
    #[test]
    #[ignore]
    fn child_publisher() {
        let Ok(run) = std::env::var("UAV_RT_TEST_CHILD_RUN") else {
            return;
        };
        let a = Ipc::new(&run, "child").unwrap();
        let mut p = a.publisher::<ImuTopic>(Wakeup::Notify).unwrap();
        let mut st = a.state_store::<u64>("s", 0).unwrap();
        st.write(1234).unwrap();
        p.send(imu(5.0)).unwrap();
        println!("ready");
        loop {
            std::thread::sleep(Duration::from_secs(1));
        }
    }

    #[test]
    fn dead_node_is_cleaned_and_state_survives() {
        use std::io::BufRead;
        let run = Run::new("dead");
        let holder = Ipc::new(&run.0, "supervisor").unwrap();
        let mut sub = holder.subscriber::<ImuTopic>().unwrap();
        let mut child = std::process::Command::new(std::env::current_exe().unwrap())
            .args([
                "--exact",
                "ipc::tests::child_publisher",
                "--ignored",
                "--nocapture",
            ])
            .env("UAV_RT_TEST_CHILD_RUN", &run.0)
            .stdout(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        let mut out = std::io::BufReader::new(child.stdout.take().unwrap());
        let mut line = String::new();
        while !line.contains("ready") {
            line.clear();
            assert!(out.read_line(&mut line).unwrap() > 0, "child ended early");
        }
        let keep = holder.state_store::<u64>("s", 0).unwrap();
        assert!(!keep.created());
        assert_eq!(sub.latest().unwrap().map(|m| m.omega_rad_s[0]), Some(5.0));
        let pid = child.id() as i32;
        let alive = list_nodes(&run.0).unwrap();
        assert!(
            alive
                .iter()
                .any(|n| n.pid == Some(pid) && n.liveness == NodeLiveness::Alive),
            "{alive:?}"
        );
        child.kill().unwrap(); // SIGKILL
        child.wait().unwrap();
        let nodes = list_nodes(&run.0).unwrap();
        assert!(
            nodes
                .iter()
                .any(|n| n.name.as_deref() == Some("child") && n.liveness == NodeLiveness::Dead),
            "{nodes:?}"
        );
        assert_eq!(cleanup_dead_nodes(&run.0).unwrap(), 1);
        assert!(
            list_nodes(&run.0)
                .unwrap()
                .iter()
                .all(|n| n.liveness == NodeLiveness::Alive)
        );
        // the value written by the killed process is still there
        assert_eq!(keep.read(), 1234);
        // and a restarted process can publish and write again (slots freed)
        let c = Ipc::new(&run.0, "child").unwrap();
        let mut st = c.state_store::<u64>("s", 0).unwrap();
        assert_eq!(st.read(), 1234);
        st.write(99).unwrap(); // claims a fresh slot: the dead writer's stays claimed
        assert_eq!(st.read(), 99);
        assert_eq!(keep.read(), 99);
        let mut p = c.publisher::<ImuTopic>(Wakeup::Notify).unwrap();
        let mut p2 = holder.publisher::<ImuTopic>(Wakeup::Silent).unwrap();
        p.send(imu(6.0)).unwrap();
        p2.send(imu(7.0)).unwrap();
        let got = sub.latest().unwrap().unwrap();
        assert!(got.omega_rad_s[0] == 6.0 || got.omega_rad_s[0] == 7.0);
    }
}
