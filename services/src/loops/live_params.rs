//! The live parameters of a controller (`uav-stack param`): the process that owns a key answers
//! requests on its request-response service ([`uav_msgs::param_service`]) when it polls, between
//! two cycles, checks a new value with the configuration's own rules, and applies it at the
//! next **new input sample**: every output computed from that sample on uses it, every earlier
//! one the old value, and a [`event::PARAM_SET`] event with that sample's tick says so (what
//! `replay` needs to recompute each command).
//!
//! Real time, the applied values are also kept in a state store that the supervisor holds open
//! ([`store_name`]), so that a restarted owner flies on with them (and says so with the same
//! events at its first sample).
//!
//! Cost in the loop: polling an empty server is one non-blocking receive; a `set` runs the
//! configuration's rules once (microseconds, and it allocates: a request is rare and comes from
//! a person). Nothing of this stability check happens here: `uav-stack param` checks a change
//! against the stability window before it sends.

use uav_config::Config;
use uav_config::live::{self, LIVE_KEYS};
use uav_msgs::{ParamReply, ParamRequest, ParamsSaved, event, param};
use uav_runtime::ipc::{Ipc, IpcError, Server, StateStore};

use crate::events::Events;

/// The state store of the live values owned by `owner`.
pub fn store_name(owner: &str) -> String {
    format!("params-{owner}")
}

/// One controller's live keys: the server, the values waiting for the next input sample, and
/// (real time) the store of the values applied.
pub struct LiveParams {
    owner: &'static str,
    /// The configuration with every accepted change, applied or waiting.
    accepted: Config,
    /// Per live key (index in [`LIVE_KEYS`]): a value waiting for the next input sample.
    waiting: [Option<f64>; LIVE_KEYS.len()],
    /// `None` for the hot standby of a loop: its primary answers (and refuses every change).
    server: Option<Server<ParamRequest, ParamReply>>,
    /// The loop runs a hot standby (`[redundancy]`): changes are refused.
    replicated: bool,
    store: Option<StateStore<ParamsSaved>>,
    /// Requests refused (malformed, not ours, against the rules).
    pub refused: u64,
}

impl LiveParams {
    /// The live keys of `owner` flying `config`; with a `store` (real time), the values a
    /// predecessor applied wait for this instance's first input sample.
    pub fn open(
        ipc: &Ipc,
        owner: &'static str,
        config: &Config,
        (with_store, replica): (bool, u64),
    ) -> Result<Self, IpcError> {
        let mut p = LiveParams {
            owner,
            accepted: config.clone(),
            waiting: [None; LIVE_KEYS.len()],
            server: (replica == 0)
                .then(|| ipc.server(&uav_msgs::param_service(owner)))
                .transpose()?,
            replicated: config.redundancy.hot_standby(owner),
            store: None,
            refused: 0,
        };
        if with_store {
            let store = ipc.state_store(&store_name(owner), ParamsSaved::default())?;
            let saved = store.read();
            for (i, k) in LIVE_KEYS.iter().enumerate() {
                if k.owner == owner && saved.set_mask & (1 << i) != 0 {
                    let v = saved.values[i];
                    if live::set(&mut p.accepted, k.key, v).is_ok() {
                        p.waiting[i] = Some(v);
                    }
                }
            }
            p.store = Some(store);
        }
        Ok(p)
    }

    /// Answers every request waiting now (call it between two cycles; never blocks).
    pub fn serve(&mut self) -> Result<(), IpcError> {
        let (owner, accepted, waiting, refused, replicated) = (
            self.owner,
            &mut self.accepted,
            &mut self.waiting,
            &mut self.refused,
            self.replicated,
        );
        let Some(server) = &mut self.server else {
            return Ok(());
        };
        server.answer_each(|r| {
            let reply = if replicated && r.op == param::SET {
                let why = format!(
                    "the {owner} loop runs a hot standby ([redundancy] {owner} = \"hot-standby\"): a \
                     live change would have to apply at the same input sample in both replicas, \
                     which uav-rt does not do yet; change the configuration and start a new run"
                );
                ParamReply::refused(r.key, r.value, &why)
            } else {
                answer(owner, accepted, waiting, r)
            };
            if reply.status != param::OK {
                *refused += 1;
            }
            reply
        })?;
        Ok(())
    }

    /// At a new input sample of physics tick `tick`, before computing on it: applies the
    /// waiting values to `config` (the process's own), says so in one event each, and returns
    /// whether anything changed (then the process rebuilds its law from `config`).
    pub fn apply(
        &mut self,
        config: &mut Config,
        events: &mut Events,
        tick: u64,
    ) -> Result<bool, IpcError> {
        if self.waiting.iter().all(Option::is_none) {
            return Ok(false);
        }
        let mut saved = self.store.as_ref().map(|s| s.read()).unwrap_or_default();
        for (i, k) in LIVE_KEYS.iter().enumerate() {
            if let Some(v) = self.waiting[i].take() {
                // Accepted against the same rules in `serve`: it holds.
                let _ = live::set(config, k.key, v);
                let code = event::param_code(k.key).expect("every live key has a code");
                events.emit(event::PARAM_SET, code, v, tick);
                saved.set_mask |= 1 << i;
                saved.values[i] = v;
            }
        }
        if let Some(store) = &mut self.store {
            store.write(saved)?;
        }
        Ok(true)
    }
}

/// The reply to one request.
fn answer(
    owner: &str,
    accepted: &mut Config,
    waiting: &mut [Option<f64>; LIVE_KEYS.len()],
    r: &ParamRequest,
) -> ParamReply {
    let name = event::party(r.key);
    let Some(i) = LIVE_KEYS.iter().position(|k| k.key == name) else {
        return ParamReply::refused(r.key, r.value, &format!("no live key has code {}", r.key));
    };
    if LIVE_KEYS[i].owner != owner {
        let why = format!(
            "{name} is owned by the {} loop, not this one",
            LIVE_KEYS[i].owner
        );
        return ParamReply::refused(r.key, r.value, &why);
    }
    match r.op {
        param::GET => {}
        param::SET => {
            if let Err(e) = live::set(accepted, name, r.value) {
                return ParamReply::refused(r.key, r.value, &e.to_string());
            }
            waiting[i] = Some(r.value);
        }
        op => return ParamReply::refused(r.key, r.value, &format!("unknown operation {op}")),
    }
    ParamReply {
        status: param::OK,
        key: r.key,
        value: live::get(accepted, name).unwrap_or(f64::NAN),
        ..ParamReply::default()
    }
}
