//! Test fixture for `services/link/tests/link.rs`: one process of a run in one iceoryx2 domain
//! (`$UAV_RT_DOMAIN`), so that a test drives two domains bridged by two `uav-link`s. Not a
//! tool: it prints JSON for the tests, one object per line, on stdout.
//!
//! * `hold`: takes the run's lock as its supervisor would (`RunLock::exclusive`), so that the
//!   domain's link sees the run live, and holds it until stdin closes.
//! * `publish --topic imu|actuator --count N --period-us P [--off-list]`: with `--off-list`,
//!   first services outside the link's allow-list, kept open: one sample on `probe_offlist`
//!   (publish-subscribe, like ours), a request-response server `param_probe` (like our
//!   parameter services) and a state store `state_probe` (a blackboard); then waits until the topic's service has a subscriber and its event twin a
//!   listener in this domain (the link's, on its mirrors: the opens below come after the
//!   mirrors), opens it through `uav_runtime::ipc::Ipc` with our QoS (notifying), prints
//!   `{"ready": true}`, waits for a line on stdin, publishes N samples whose every field is a
//!   function of the sample's index, prints them as sent (`{"sent": [...]}`) and waits for
//!   stdin to close.
//! * `subscribe --topic imu|actuator --count N --timeout-s S`: subscribes through `Ipc` (the
//!   recorder's deep queue) and listens on the topic's event twin (so that both services exist
//!   here first), prints `{"ready": true}`, then every sample it gets until N or the timeout,
//!   each with the time it was read (`{"received": [...], "read_ns": [...]}`).
//! * `open-all [--wait-for-mirrors-s S] [--subscribers-only]`: opens a publisher (notifying), a
//!   subscriber and a listener of every topic through `Ipc` (first waiting, with the flag,
//!   until every topic's two services exist in this domain: the mirrors), prints
//!   `{"opened": [...]}` or `{"error": "..."}`, and holds them until stdin closes.
//! * `list`, `nodes`, `leftovers`: the run's services, iceoryx2 nodes, and files left.
//! * `teardown`: takes the run's lock (refused while someone holds it) and removes the run.

use std::any::Any;
use std::io::{BufRead, Read};
use std::time::{Duration, Instant};

use clap::{Parser, Subcommand, ValueEnum};
use iceoryx2::node::NodeBuilder;
use iceoryx2::prelude::{CallbackProgression, SignalHandlingMode, ipc};
use iceoryx2::service::Service as _;
use iceoryx2::service::messaging_pattern::MessagingPattern;
use iceoryx2::service::port_factory::PortFactory as _;
use iceoryx2::service::service_name::ServiceName;
use iceoryx2::service::static_config::messaging_pattern::MessagingPattern as Pattern;
use serde_json::{Value, json};
use uav_msgs::{
    Actuator, ActuatorTopic, CONTROL_QOS, CameraTopic, EventTopic, Header, Imu, ImuTopic, Qos,
    SetpointTopic, Topic, TruthTopic,
};
use uav_runtime::clock::now_ns;
use uav_runtime::ipc::{Ipc, Wakeup, iox_config, leftovers, list_nodes, teardown};
use uav_runtime::run_root::RunLock;

#[derive(Parser)]
#[command(
    name = "uav-link-probe",
    about = "Test fixture of uav-link's tests (see its doc comment)."
)]
struct Cli {
    #[arg(long, value_name = "ID")]
    run_id: String,
    #[command(subcommand)]
    role: Role,
}

#[derive(Subcommand)]
enum Role {
    Hold,
    Publish {
        #[arg(long, value_enum)]
        topic: Which,
        #[arg(long)]
        count: u64,
        #[arg(long, default_value_t = 1000)]
        period_us: u64,
        #[arg(long)]
        off_list: bool,
        #[arg(long, default_value_t = 60.0)]
        wait_s: f64,
    },
    Subscribe {
        #[arg(long, value_enum)]
        topic: Which,
        #[arg(long)]
        count: usize,
        #[arg(long, default_value_t = 60.0)]
        timeout_s: f64,
    },
    OpenAll {
        #[arg(long)]
        wait_for_mirrors_s: Option<f64>,
        #[arg(long)]
        subscribers_only: bool,
    },
    List,
    Nodes,
    Leftovers,
    Teardown,
}

#[derive(Clone, Copy, ValueEnum)]
enum Which {
    Imu,
    Actuator,
}

/// A service outside the link's allow-list, declared like one of ours.
struct OffListTopic;
impl Topic for OffListTopic {
    type Msg = Imu;
    const NAME: &'static str = "probe_offlist";
    const QOS: Qos = CONTROL_QOS;
}

type Failure = String;

fn main() {
    let cli = Cli::parse();
    let result = match cli.role {
        Role::Hold => hold(&cli.run_id),
        Role::Publish {
            topic,
            count,
            period_us,
            off_list,
            wait_s,
        } => {
            let period = Duration::from_micros(period_us);
            let wait = Duration::from_secs_f64(wait_s);
            match topic {
                Which::Imu => publish::<ImuTopic>(&cli.run_id, count, period, off_list, wait),
                Which::Actuator => {
                    publish::<ActuatorTopic>(&cli.run_id, count, period, off_list, wait)
                }
            }
        }
        Role::Subscribe {
            topic,
            count,
            timeout_s,
        } => {
            let timeout = Duration::from_secs_f64(timeout_s);
            match topic {
                Which::Imu => subscribe::<ImuTopic>(&cli.run_id, count, timeout),
                Which::Actuator => subscribe::<ActuatorTopic>(&cli.run_id, count, timeout),
            }
        }
        Role::OpenAll {
            wait_for_mirrors_s,
            subscribers_only,
        } => open_all(&cli.run_id, wait_for_mirrors_s, subscribers_only),
        Role::List => list(&cli.run_id),
        Role::Nodes => nodes(&cli.run_id),
        Role::Leftovers => {
            say(json!({"leftovers": leftovers(&cli.run_id)}));
            Ok(())
        }
        Role::Teardown => match RunLock::exclusive(&cli.run_id) {
            Ok(lock) => {
                let removed = teardown(&cli.run_id);
                drop(lock);
                say(json!({"removed": removed}));
                Ok(())
            }
            Err(e) => Err(format!("cannot take the run's lock: {e:?}")),
        },
    };
    if let Err(e) = result {
        say(json!({"error": e}));
        std::process::exit(1);
    }
}

fn say(v: Value) {
    println!("{v}");
}

fn until_stdin_closes() {
    let _ = std::io::stdin().read_to_end(&mut Vec::new());
}

fn hold(run_id: &str) -> Result<(), Failure> {
    let lock = RunLock::exclusive(run_id).map_err(|e| format!("lock: {e:?}"))?;
    say(json!({"held": true}));
    until_stdin_closes();
    drop(lock);
    Ok(())
}

/// A message every field of which is a function of its index `k` (the header's `seq` and
/// `publish_ns` are the publisher's).
trait Probe: Topic {
    fn make(k: u64) -> Self::Msg;
    fn to_json(m: &Self::Msg) -> Value;
}

fn header_json(h: &Header) -> Value {
    json!({"seq": h.seq, "publish_ns": h.publish_ns, "sample_ns": h.sample_ns, "tick": h.tick,
           "instance": h.instance})
}

impl Probe for ImuTopic {
    fn make(k: u64) -> Imu {
        let x = k as f64;
        Imu {
            header: Header {
                sample_ns: 1_000 * k + 7,
                tick: 4 * k,
                ..Header::default()
            },
            r: core::array::from_fn(|i| x + i as f64 / 3.0),
            omega_rad_s: [-x * 0.5, x.sqrt(), 1.0 / (x + 1.0)],
        }
    }
    fn to_json(m: &Imu) -> Value {
        json!({"header": header_json(&m.header), "r": m.r, "omega_rad_s": m.omega_rad_s})
    }
}

impl Probe for ActuatorTopic {
    fn make(k: u64) -> Actuator {
        let x = k as f64;
        Actuator {
            header: Header {
                sample_ns: 3 * k + 1,
                tick: k,
                instance: 2,
                ..Header::default()
            },
            thrust_n: 9.81 + x / 7.0,
            torque_nm: [x / 8.0, -x / 9.0, 1.0 / 3.0],
            setpoint_sample_ns: 5 * k,
            setpoint_tick: k + 11,
            setpoint_failsafe: k % 2,
            setpoint_seq: k + 1,
            setpoint_instance: 3,
            setpoint_replica: k % 2,
            replica: 1,
        }
    }
    fn to_json(m: &Actuator) -> Value {
        json!({"header": header_json(&m.header), "thrust_n": m.thrust_n, "torque_nm": m.torque_nm,
               "setpoint_sample_ns": m.setpoint_sample_ns, "setpoint_tick": m.setpoint_tick,
               "setpoint_failsafe": m.setpoint_failsafe, "setpoint_seq": m.setpoint_seq,
               "setpoint_instance": m.setpoint_instance, "setpoint_replica": m.setpoint_replica,
               "replica": m.replica})
    }
}

/// Waits until the publish-subscribe service `name` has a subscriber in this domain, and its
/// event twin a listener.
fn wait_for_subscriber<M>(run_id: &str, name: &str, wait: Duration) -> Result<(), Failure>
where
    M: core::fmt::Debug + iceoryx2::prelude::ZeroCopySend + 'static,
{
    let cfg = iox_config(run_id).map_err(|e| e.to_string())?;
    let node = NodeBuilder::new()
        .config(&cfg)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(|e| format!("node: {e:?}"))?;
    let sname = ServiceName::new(name).map_err(|e| format!("{e:?}"))?;
    let start = Instant::now();
    loop {
        let subscribed = node
            .service_builder(&sname)
            .publish_subscribe::<M>()
            .open()
            .is_ok_and(|f| f.dynamic_config().number_of_subscribers() >= 1);
        let listened = node
            .service_builder(&sname)
            .event()
            .open()
            .is_ok_and(|f| f.dynamic_config().number_of_listeners() >= 1);
        if subscribed && listened {
            return Ok(());
        }
        if start.elapsed() > wait {
            return Err(format!(
                "`{name}` has no subscriber or listener after {wait:?}"
            ));
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn publish<T: Probe>(
    run_id: &str,
    count: u64,
    period: Duration,
    off_list: bool,
    wait: Duration,
) -> Result<(), Failure> {
    let ipc = Ipc::new(run_id, "probe-pub").map_err(|e| e.to_string())?;
    let _off_list = if off_list {
        let mut p = ipc
            .publisher::<OffListTopic>(Wakeup::Silent)
            .map_err(|e| e.to_string())?;
        p.send(ImuTopic::make(0)).map_err(|e| e.to_string())?;
        let server = ipc
            .server::<uav_msgs::ParamRequest, uav_msgs::ParamReply>("param_probe")
            .map_err(|e| e.to_string())?;
        let store = ipc
            .state_store::<u64>("state_probe", 7)
            .map_err(|e| e.to_string())?;
        Some((p, server, store))
    } else {
        None
    };
    wait_for_subscriber::<T::Msg>(run_id, T::NAME, wait)?;
    let mut p = ipc
        .publisher::<T>(Wakeup::Notify)
        .map_err(|e| e.to_string())?;
    say(json!({"ready": true}));
    let mut go = String::new();
    let _ = std::io::stdin().lock().read_line(&mut go);
    let mut sent = Vec::with_capacity(count as usize);
    let start = Instant::now();
    for k in 0..count {
        // paced on a grid from the start, not by sleeps that add up
        let due = start + period * k as u32;
        if let Some(d) = due.checked_duration_since(Instant::now()) {
            std::thread::sleep(d);
        }
        let mut m = T::make(k);
        let h = p.send(m).map_err(|e| e.to_string())?;
        *uav_msgs::Message::header_mut(&mut m) = h;
        sent.push(T::to_json(&m));
    }
    say(json!({"sent": sent}));
    until_stdin_closes();
    Ok(())
}

fn subscribe<T: Probe>(run_id: &str, count: usize, timeout: Duration) -> Result<(), Failure> {
    let ipc = Ipc::new(run_id, "probe-sub").map_err(|e| e.to_string())?;
    let mut s = ipc.recorder::<T>().map_err(|e| e.to_string())?;
    let _listener = ipc.listener::<T>().map_err(|e| e.to_string())?;
    say(json!({"ready": true}));
    let mut received = Vec::with_capacity(count);
    let mut read_ns = Vec::with_capacity(count);
    let start = Instant::now();
    while received.len() < count && start.elapsed() < timeout {
        match s.next().map_err(|e| e.to_string())? {
            Some(m) => {
                read_ns.push(now_ns());
                received.push(T::to_json(&m));
            }
            None => std::thread::sleep(Duration::from_micros(100)),
        }
    }
    say(json!({"received": received, "read_ns": read_ns}));
    Ok(())
}

fn open_topic<T: Topic>(
    ipc: &Ipc,
    subscribers_only: bool,
    keep: &mut Vec<Box<dyn Any>>,
) -> Result<(), Failure> {
    let named = |e: uav_runtime::ipc::IpcError| format!("{}: {e}", T::NAME);
    if !subscribers_only {
        keep.push(Box::new(ipc.publisher::<T>(Wakeup::Notify).map_err(named)?));
    }
    keep.push(Box::new(ipc.subscriber::<T>().map_err(named)?));
    keep.push(Box::new(ipc.listener::<T>().map_err(named)?));
    Ok(())
}

const ALL: [&str; 6] = [
    ImuTopic::NAME,
    CameraTopic::NAME,
    SetpointTopic::NAME,
    ActuatorTopic::NAME,
    TruthTopic::NAME,
    EventTopic::NAME,
];

fn open_all(run_id: &str, wait_s: Option<f64>, subscribers_only: bool) -> Result<(), Failure> {
    if let Some(wait_s) = wait_s {
        let cfg = iox_config(run_id).map_err(|e| e.to_string())?;
        let start = Instant::now();
        let exists = |name: &str, p| {
            let n = ServiceName::new(name).expect("a topic name");
            ipc::Service::does_exist(&n, &cfg, p).unwrap_or(false)
        };
        while !ALL.iter().all(|n| {
            exists(n, MessagingPattern::PublishSubscribe) && exists(n, MessagingPattern::Event)
        }) {
            if start.elapsed().as_secs_f64() > wait_s {
                return Err(format!("the mirrors did not all appear within {wait_s} s"));
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }
    let ipc = Ipc::new(run_id, "probe-all").map_err(|e| e.to_string())?;
    let mut keep: Vec<Box<dyn Any>> = Vec::new();
    open_topic::<ImuTopic>(&ipc, subscribers_only, &mut keep)?;
    open_topic::<CameraTopic>(&ipc, subscribers_only, &mut keep)?;
    open_topic::<SetpointTopic>(&ipc, subscribers_only, &mut keep)?;
    open_topic::<ActuatorTopic>(&ipc, subscribers_only, &mut keep)?;
    open_topic::<TruthTopic>(&ipc, subscribers_only, &mut keep)?;
    open_topic::<EventTopic>(&ipc, subscribers_only, &mut keep)?;
    say(json!({"opened": ALL}));
    until_stdin_closes();
    Ok(())
}

fn list(run_id: &str) -> Result<(), Failure> {
    let cfg = iox_config(run_id).map_err(|e| e.to_string())?;
    let mut services = Vec::new();
    ipc::Service::list(&cfg, |d| {
        let pattern = match d.static_details.messaging_pattern() {
            Pattern::PublishSubscribe(_) => "publish-subscribe",
            Pattern::Event(_) => "event",
            Pattern::RequestResponse(_) => "request-response",
            Pattern::Blackboard(_) => "blackboard",
            _ => "other",
        };
        services.push(json!({"name": d.static_details.name().as_str(), "pattern": pattern}));
        CallbackProgression::Continue
    })
    .map_err(|e| format!("list: {e:?}"))?;
    say(json!({"services": services}));
    Ok(())
}

fn nodes(run_id: &str) -> Result<(), Failure> {
    let nodes = list_nodes(run_id).map_err(|e| e.to_string())?;
    let nodes: Vec<Value> = nodes
        .iter()
        .map(|n| json!({"name": n.name, "pid": n.pid, "liveness": format!("{:?}", n.liveness)}))
        .collect();
    say(json!({"nodes": nodes}));
    Ok(())
}
