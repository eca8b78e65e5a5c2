//! Why a link stops with status 1; each message names the flag or the part that failed.

use uav_runtime::ipc::IpcError;

#[derive(Debug, thiserror::Error)]
pub enum LinkError {
    /// A `--listen`/`--connect` value zenoh cannot read as an endpoint.
    #[error("--{flag} `{value}`: not a zenoh endpoint ({detail}); write e.g. tcp/127.0.0.1:7447")]
    Endpoint {
        flag: &'static str,
        value: String,
        detail: String,
    },
    /// The run id breaks the rule of `uav_runtime::run_root`.
    #[error("--run-id: {0}")]
    RunId(IpcError),
    /// The domain (`$UAV_RT_DOMAIN`) or the user's iceoryx2 base is unusable.
    #[error("the iceoryx2 domain or root: {0}")]
    Root(IpcError),
    /// The run never became live (no supervisor held its lock) within `--wait-s`.
    #[error(
        "run `{run_id}` is not live in domain {domain}: nobody held its lock within --wait-s {wait_s} s"
    )]
    NotLive {
        run_id: String,
        domain: String,
        wait_s: f64,
    },
    /// The supervisor that started the link died before the link could watch it.
    #[error("supervisor {expected} is gone (parent is now {actual})")]
    ParentGone { expected: i32, actual: i32 },
    /// A zenoh configuration key was refused (a bug of ours, or an endpoint zenoh rejects).
    #[error("the zenoh configuration: {0}")]
    ZenohConfig(String),
    /// zenoh could not open the session (a listen endpoint already in use, ...).
    #[error("cannot open the zenoh session: {0}")]
    ZenohSession(String),
    /// The link's iceoryx2 node or its wake-up could not be made.
    #[error("iceoryx2: {0}")]
    Iceoryx(String),
    /// `--stats` could not be written.
    #[error("--stats {path}: {detail}")]
    Stats { path: String, detail: String },
}
