//! What a running stack says about itself to the tools that find it from another terminal
//! (`uav-stack param`, `uav-stack top`): the supervisor writes a [`RunInfo`] into its run lock
//! ([`RunLock::describe`]) once the run directory exists, and [`live`] reads the user's live
//! runs back. Reading takes no lock and touches no shared memory of the run.

use std::path::PathBuf;

use serde::{Deserialize, Serialize};
use uav_runtime::run_root::{self, RunLock};

use crate::error::CommandError;
use crate::loops::process::Mode;

/// One live run, as its supervisor describes it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunInfo {
    pub run_id: String,
    /// The run directory (absolute): its `config.toml` is the configuration flown.
    pub run_dir: PathBuf,
    pub supervisor_pid: u32,
    pub mode: Mode,
    /// Simulated time the run flies (s).
    pub duration_s: f64,
}

impl RunInfo {
    /// The configuration the run flies (`<run_dir>/config.toml`, written before any process
    /// starts).
    pub fn config_path(&self) -> PathBuf {
        self.run_dir.join("config.toml")
    }

    /// Writes this description into the supervisor's lock.
    pub fn publish(&self, lock: &RunLock) -> Result<(), CommandError> {
        let text = serde_json::to_string(self).expect("a RunInfo serializes");
        lock.describe(&text).map_err(|e| {
            CommandError::Failed(format!(
                "cannot describe run {} in its lock: {e}",
                self.run_id
            ))
        })
    }
}

/// A live run: described by its supervisor, or started by hand (processes holding the run id,
/// no supervisor: nothing to say about it).
#[derive(Debug, Clone, PartialEq)]
pub enum LiveRun {
    Supervised(RunInfo),
    ByHand(String),
}

impl LiveRun {
    pub fn run_id(&self) -> &str {
        match self {
            LiveRun::Supervised(i) => &i.run_id,
            LiveRun::ByHand(id) => id,
        }
    }
}

/// The user's live runs, sorted by run id.
pub fn live() -> Vec<LiveRun> {
    run_root::live_runs()
        .into_iter()
        .map(|(id, text)| match serde_json::from_str::<RunInfo>(&text) {
            Ok(info) if info.run_id == id => LiveRun::Supervised(info),
            _ => LiveRun::ByHand(id),
        })
        .collect()
}

/// The supervised run `run_id`, or without it the user's only supervised run; an error that
/// lists the candidates otherwise.
pub fn find(run_id: Option<&str>) -> Result<RunInfo, CommandError> {
    let runs = live();
    let supervised: Vec<&RunInfo> = runs
        .iter()
        .filter_map(|r| match r {
            LiveRun::Supervised(i) => Some(i),
            LiveRun::ByHand(_) => None,
        })
        .collect();
    let names = || {
        let ids: Vec<&str> = runs.iter().map(LiveRun::run_id).collect();
        if ids.is_empty() {
            "none".to_string()
        } else {
            ids.join(", ")
        }
    };
    match run_id {
        Some(id) => supervised
            .iter()
            .find(|i| i.run_id == id)
            .map(|i| (*i).clone())
            .ok_or_else(|| {
                CommandError::Failed(format!(
                    "no running stack of yours has run id `{id}` (running: {})",
                    names()
                ))
            }),
        None => match supervised.as_slice() {
            [one] => Ok((*one).clone()),
            [] => Err(CommandError::Failed(format!(
                "no stack of yours is running under `uav-stack run` (running: {})",
                names()
            ))),
            _ => Err(CommandError::Failed(format!(
                "{} stacks of yours are running: say which with --run-id ({})",
                supervised.len(),
                names()
            ))),
        },
    }
}
