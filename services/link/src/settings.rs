//! The command line, in two stages: [`Args`] as clap reads it (usage errors: status 2), then
//! [`Settings`] checked against the rules (status 1, the message naming the flag).

use std::path::PathBuf;
use std::time::Duration;

use clap::{ArgGroup, Parser};
use zenoh::config::EndPoint;

use crate::LinkError;
use crate::zenoh_config::parse_endpoint;

/// Bridges one run's topics (imu, camera, setpoint, actuator, truth, events) between this
/// iceoryx2 domain ($UAV_RT_DOMAIN) and the link at the other end of the zenoh endpoints.
#[derive(Debug, Parser)]
#[command(
    name = "uav-link",
    version,
    group(ArgGroup::new("endpoints").required(true).multiple(true).args(["listen", "connect"])),
    after_help = "The domain is $UAV_RT_DOMAIN (unset: the default one). The link starts once \
                  the run is live (its supervisor holds the run's lock), bridges until the run \
                  ends or SIGTERM/SIGINT, then exits 0. Only the given endpoints are ever \
                  contacted (no scouting)."
)]
pub struct Args {
    /// The run whose topics cross.
    #[arg(long, value_name = "ID")]
    pub run_id: String,
    /// A zenoh endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable).
    #[arg(long, value_name = "ENDPOINT")]
    pub listen: Vec<String>,
    /// A zenoh endpoint of the other link to connect to, retried until it answers (repeatable).
    #[arg(long, value_name = "ENDPOINT")]
    pub connect: Vec<String>,
    /// Write what was moved, per service and direction, to FILE as JSON at exit.
    #[arg(long, value_name = "FILE")]
    pub stats: Option<PathBuf>,
    /// Seconds to wait for the run to become live before giving up (status 1).
    #[arg(long, value_name = "S", default_value_t = 30.0, value_parser = non_negative_seconds)]
    pub wait_s: f64,
    /// Milliseconds without anything from the far side after which the link says
    /// `link_down` in the run's events (and `link_up` once it hears it again).
    #[arg(long, value_name = "MS", default_value_t = crate::silence::DEFAULT_TIMEOUT.as_millis() as f64, value_parser = positive_ms)]
    pub down_after_ms: f64,
}

fn positive_ms(text: &str) -> Result<f64, String> {
    let ms: f64 = text.parse().map_err(|e| format!("{e}"))?;
    if ms.is_finite() && ms > 0.0 && ms <= 3_600_000.0 {
        Ok(ms)
    } else {
        Err(format!(
            "`{text}` is not a number of milliseconds in (0, 3600000]"
        ))
    }
}

fn non_negative_seconds(text: &str) -> Result<f64, String> {
    let s: f64 = text.parse().map_err(|e| format!("{e}"))?;
    if s.is_finite() && s >= 0.0 {
        Ok(s)
    } else {
        Err(format!("`{text}` is not a number of seconds >= 0"))
    }
}

/// A link's checked settings.
#[derive(Debug, Clone)]
pub struct Settings {
    pub run_id: String,
    /// This process's iceoryx2 domain (`None`: the default one).
    pub domain: Option<String>,
    pub listen: Vec<EndPoint>,
    pub connect: Vec<EndPoint>,
    pub stats: Option<PathBuf>,
    pub wait: Duration,
    /// Silence of the far side that is a `link_down`.
    pub down_after: Duration,
}

impl Settings {
    /// Checks the domain (from `$UAV_RT_DOMAIN`), the run id and every endpoint.
    pub fn from_args(args: Args) -> Result<Settings, LinkError> {
        uav_runtime::run_root::ensure_base().map_err(LinkError::Root)?;
        uav_runtime::ipc::validate_run_id(&args.run_id).map_err(LinkError::RunId)?;
        let listen = args
            .listen
            .iter()
            .map(|e| parse_endpoint("listen", e))
            .collect::<Result<Vec<_>, _>>()?;
        let connect = args
            .connect
            .iter()
            .map(|e| parse_endpoint("connect", e))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Settings {
            run_id: args.run_id,
            domain: uav_runtime::run_root::domain().map(str::to_string),
            listen,
            connect,
            stats: args.stats,
            wait: Duration::from_secs_f64(args.wait_s),
            down_after: Duration::from_secs_f64(args.down_after_ms * 1e-3),
        })
    }

    /// The domain as the messages name it.
    pub fn domain_label(&self) -> String {
        match &self.domain {
            Some(d) => format!("`{d}`"),
            None => "(default)".into(),
        }
    }
}
