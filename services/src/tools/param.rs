//! `uav-stack param list|get|set`: the live parameters of a running stack, over iceoryx2
//! request-response to the process that owns each key ([`crate::loops::live_params`]).
//!
//! `set` checks before it sends: the key must be live ([`uav_config::live`]), the value must
//! keep every rule of the configuration, and the configuration the stack would then fly (the
//! run's `config.toml` with every live value now in force) must stay inside the stability
//! window of its sampled loop ([`crate::tools::certify::preflight`], the analysis `certify`
//! and the supervisor's pre-flight run) — unless `--force`. The owner checks the rules again
//! and applies the value at its next input sample; `events.csv` and the MCAP file say at which
//! tick.

use std::time::Duration;

use clap::{Args, Subcommand};
use uav_config::live::{self, LIVE_KEYS};
use uav_config::{Config, ConfigError};
use uav_msgs::{ParamReply, ParamRequest, event, param};
use uav_runtime::ipc::{Client, Ipc};

use crate::error::CommandError;
use crate::stack::run_info::{self, RunInfo};

/// How long the owner has to answer: it polls between two cycles, so a frozen or dead owner is
/// what makes this run out.
const ANSWER_TIMEOUT: Duration = Duration::from_secs(2);

#[derive(Debug, Args)]
pub struct ParamArgs {
    #[command(subcommand)]
    pub command: ParamCommand,
}

#[derive(Debug, Subcommand)]
pub enum ParamCommand {
    /// Every live key with its value now, from the process that owns it.
    List {
        /// The running stack (default: your only one).
        #[arg(long, value_name = "ID")]
        run_id: Option<String>,
    },
    /// One key's value: a live key from its owner, any other from the run's config.toml.
    Get {
        #[arg(long, value_name = "ID")]
        run_id: Option<String>,
        /// Dotted key, e.g. attitude.l.
        key: String,
    },
    /// Sets a live key; it takes effect at its owner's next input sample.
    Set {
        #[arg(long, value_name = "ID")]
        run_id: Option<String>,
        /// Send it even if it leaves the stability window of the sampled loop.
        #[arg(long)]
        force: bool,
        /// Dotted key, e.g. attitude.l.
        key: String,
        /// The new value (a number).
        #[arg(allow_hyphen_values = true)]
        value: String,
    },
}

pub fn run(args: &ParamArgs) -> Result<String, CommandError> {
    match &args.command {
        ParamCommand::List { run_id } => {
            let stack = Stack::find(run_id.as_deref())?;
            let mut out = format!(
                "run {} ({})\n",
                stack.info.run_id,
                stack.info.run_dir.display()
            );
            for k in LIVE_KEYS {
                let line = match stack.get(k.key) {
                    Ok(v) => format!("{} = {v}", k.key),
                    Err(e) => format!("{}: {e}", k.key),
                };
                out.push_str(&format!("{line:<32} (owner: {} loop)\n", k.owner));
            }
            Ok(out)
        }
        ParamCommand::Get { run_id, key } => {
            let stack = Stack::find(run_id.as_deref())?;
            if live::live_key(key).is_some() {
                return Ok(format!("{key} = {}\n", stack.get(key)?));
            }
            if !live::is_config_key(key) {
                return Err(live::not_live(key).into());
            }
            let config = stack.file_config()?;
            let text = live::value_text(&config, key).unwrap_or_default();
            Ok(format!("{key} = {text} (fixed for the run)\n"))
        }
        ParamCommand::Set {
            run_id,
            force,
            key,
            value,
        } => set(run_id.as_deref(), *force, key, value),
    }
}

fn set(run_id: Option<&str>, force: bool, key: &str, value: &str) -> Result<String, CommandError> {
    let Some(k) = live::live_key(key) else {
        return Err(live::not_live(key).into());
    };
    let v: f64 = value.trim().parse().map_err(|_| ConfigError {
        key: key.to_string(),
        value: value.to_string(),
        rule: "must be a number".into(),
    })?;
    let stack = Stack::find(run_id)?;
    // The configuration flown now, then with the change.
    let mut config = stack.file_config()?;
    for other in LIVE_KEYS {
        let now = stack.get(other.key)?;
        live::set(&mut config, other.key, now)?;
    }
    let was = live::get(&config, key).unwrap_or(f64::NAN);
    live::set(&mut config, key, v)?;
    let pre = crate::tools::certify::preflight(&config);
    let mut note = String::new();
    if !pre.inside {
        let window = match &pre.window {
            Some(w) => format!("[{:.4e}, {:.4e}]", w.lo, w.hi),
            None => "empty".into(),
        };
        let why = format!(
            "attitude.eps = {} would be outside the stability window {window} of the sampled \
             loop at the running rates and delays (certify's pre-flight analysis)",
            config.attitude.eps
        );
        if !force {
            return Err(ConfigError {
                key: key.to_string(),
                value: value.to_string(),
                rule: format!("refused: {why}; --force sends it anyway"),
            }
            .into());
        }
        note = format!("warning: sent with --force: {why}\n");
    }
    let reply = stack.ask(k.owner, param::SET, key, v)?;
    let from = if config.redundancy.hot_standby(k.owner) {
        format!(
            "both its replicas apply it from their input sample {} s after the last one it \
             computed",
            crate::loops::live_params::REPLICATED_MARGIN_S
        )
    } else {
        "applies it from its next input sample".to_string()
    };
    Ok(format!(
        "{note}{key} = {} (was {was}): the {} loop {from} (a param_set event in events.csv \
         says at which tick)\n",
        reply.value, k.owner
    ))
}

/// A running stack, and our clients of its two owners' services.
struct Stack {
    info: RunInfo,
    /// Keeps our node alive for the clients.
    _ipc: Ipc,
    clients: Vec<(&'static str, Client<ParamRequest, ParamReply>)>,
}

impl Stack {
    fn find(run_id: Option<&str>) -> Result<Stack, CommandError> {
        let info = run_info::find(run_id)?;
        let ipc = Ipc::new(&info.run_id, "param")?;
        let mut clients = Vec::new();
        for owner in ["position", "attitude"] {
            clients.push((owner, ipc.client(&uav_msgs::param_service(owner))?));
        }
        Ok(Stack {
            info,
            _ipc: ipc,
            clients,
        })
    }

    /// The run's configuration as flown from the start (its `config.toml`).
    fn file_config(&self) -> Result<Config, CommandError> {
        Ok(Config::load(Some(&self.info.config_path()))?)
    }

    /// Asks `owner`; an error for no answer or a refusal.
    fn ask(&self, owner: &str, op: u32, key: &str, value: f64) -> Result<ParamReply, CommandError> {
        let client = &self
            .clients
            .iter()
            .find(|(o, _)| *o == owner)
            .expect("every owner has a client")
            .1;
        let code = event::param_code(key).expect("a live key has a code");
        let request = ParamRequest {
            op,
            key: code,
            value,
        };
        match client.call(request, ANSWER_TIMEOUT)? {
            None => Err(CommandError::Failed(format!(
                "the {owner} loop of run {} did not answer within {} s (is it alive?)",
                self.info.run_id,
                ANSWER_TIMEOUT.as_secs()
            ))),
            Some(r) if r.status == param::OK => Ok(r),
            Some(r) => Err(ConfigError {
                key: key.to_string(),
                value: value.to_string(),
                rule: format!("refused by the {owner} loop: {}", r.reason()),
            }
            .into()),
        }
    }

    fn get(&self, key: &str) -> Result<f64, CommandError> {
        let k = live::live_key(key).ok_or_else(|| live::not_live(key))?;
        Ok(self.ask(k.owner, param::GET, key, 0.0)?.value)
    }
}
