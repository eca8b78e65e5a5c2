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
//! **A hot-standby loop** (`[redundancy]`): the primary replica (`position`, not `position-b`)
//! answers; a change it accepts is not applied at its own next sample but written to the store
//! with a tick [`REPLICATED_MARGIN_S`] ahead of the last sample it computed, and both replicas
//! apply it at their first input sample of that tick or later: so every output computed from a
//! sample of tick `>= T` uses the new value in both, and the two stay equal to the last bit. A
//! replica that finds it already computed a sample of tick `>= T` with the old value (stalled
//! past the margin) applies it at once and says it is late ([`LiveParams::take_late`]): a
//! position replica then joins its peer again; its outputs meanwhile are counted as
//! disagreements.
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
    /// `None` for the hot standby of a loop: its primary answers.
    server: Option<Server<ParamRequest, ParamReply>>,
    /// The loop runs a hot standby (`[redundancy]`): changes go through the store.
    replicated: Option<Replicated>,
    store: Option<StateStore<ParamsSaved>>,
    /// Requests refused (malformed, not ours, against the rules).
    pub refused: u64,
}

/// How far ahead of the last sample computed a replicated change is applied (s): longer than
/// the stalls these hosts show, so that the other replica has not computed past it.
pub const REPLICATED_MARGIN_S: f64 = 0.1;

/// A replica's side of the changes of a hot-standby loop.
#[derive(Debug, Clone, Copy)]
struct Replicated {
    replica: u64,
    /// [`REPLICATED_MARGIN_S`] in physics ticks.
    margin_ticks: u64,
    /// The tick of the last input sample computed.
    last_tick: Option<u64>,
    /// The last change applied (`ParamsSaved::pending_id`).
    applied_id: u64,
    /// A change applied after a sample past its tick was computed without it.
    late: bool,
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
        let rates = config.rates();
        let replicated = config.redundancy.hot_standby(owner).then(|| Replicated {
            replica,
            margin_ticks: (REPLICATED_MARGIN_S * f64::from(rates.physics_hz)).ceil() as u64,
            last_tick: None,
            applied_id: 0,
            late: false,
        });
        let mut p = LiveParams {
            owner,
            accepted: config.clone(),
            waiting: [None; LIVE_KEYS.len()],
            server: (replica == 0)
                .then(|| ipc.server(&uav_msgs::param_service(owner)))
                .transpose()?,
            replicated,
            store: None,
            refused: 0,
        };
        // The replicas of a hot-standby loop share their changes through the store, in lockstep
        // too.
        if with_store || replicated.is_some() {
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
        let (owner, accepted, refused) = (self.owner, &mut self.accepted, &mut self.refused);
        let Some(server) = &mut self.server else {
            return Ok(());
        };
        // A replicated change waits in its own list until it is announced.
        let mut fresh = [None; LIVE_KEYS.len()];
        let waiting = match self.replicated {
            Some(_) => &mut fresh,
            None => &mut self.waiting,
        };
        server.answer_each(|r| {
            let reply = answer(owner, accepted, waiting, r);
            if reply.status != param::OK {
                *refused += 1;
            }
            reply
        })?;
        if let Some(rep) = &mut self.replicated
            && fresh.iter().any(Option::is_some)
            && let Some(store) = &mut self.store
        {
            // For both replicas, a margin ahead of the last sample computed (merged with a
            // change not yet applied, which then waits as long).
            let mut saved = store.read();
            let first = saved.pending_id == rep.applied_id;
            if first {
                saved.pending_mask = 0;
            }
            saved.pending_id += 1;
            saved.pending_tick = rep.last_tick.map_or(0, |t| t + rep.margin_ticks);
            for (i, v) in fresh.iter().enumerate() {
                if let Some(v) = v {
                    saved.pending_mask |= 1 << i;
                    saved.pending_values[i] = *v;
                }
            }
            store.write(saved)?;
        }
        Ok(())
    }

    /// Whether a replicated change was applied late (see the module's doc), once.
    pub fn take_late(&mut self) -> bool {
        self.replicated
            .as_mut()
            .is_some_and(|r| std::mem::take(&mut r.late))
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
        let pending = self.apply_replicated(config, events, tick)?;
        if self.waiting.iter().all(Option::is_none) {
            return Ok(pending);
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
        // A hot standby never writes: its primary owns the store.
        let writes = self.replicated.is_none_or(|r| r.replica == 0);
        if let Some(store) = &mut self.store
            && writes
        {
            store.write(saved)?;
        }
        Ok(true)
    }

    /// A hot-standby loop's replica at the sample of `tick`: applies the change in the store
    /// if its tick has come (the primary records the values applied). Returns whether it did.
    fn apply_replicated(
        &mut self,
        config: &mut Config,
        events: &mut Events,
        tick: u64,
    ) -> Result<bool, IpcError> {
        let (Some(rep), Some(store)) = (&mut self.replicated, &mut self.store) else {
            return Ok(false);
        };
        let last = rep.last_tick.replace(tick);
        // A blackboard read per sample: cheap; the writer is the primary's serve().
        let mut saved = store.read();
        if saved.pending_id == rep.applied_id || tick < saved.pending_tick {
            return Ok(false);
        }
        // Computed a sample of the change's tick or later without it: late.
        rep.late = last.is_some_and(|l| l >= saved.pending_tick);
        rep.applied_id = saved.pending_id;
        for (i, k) in LIVE_KEYS.iter().enumerate() {
            if saved.pending_mask & (1 << i) != 0 {
                let v = saved.pending_values[i];
                // Accepted by the primary against the same rules: it holds.
                let _ = live::set(config, k.key, v);
                let _ = live::set(&mut self.accepted, k.key, v);
                let code = event::param_code(k.key).expect("every live key has a code");
                events.emit(event::PARAM_SET, code, v, tick);
                saved.set_mask |= 1 << i;
                saved.values[i] = v;
            }
        }
        if rep.replica == 0 {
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
