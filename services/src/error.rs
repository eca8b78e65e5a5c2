//! Errors that end a command, with the exit status they map to. Printed
//! once, in `main`.
//!
//! The exit statuses, one table for every command (README "Exit statuses"):
//! [`status::FLEW`] 0 flew to the end (faults survived included),
//! [`status::FAILED`] 1 failed (a process gave up, I/O),
//! [`status::CONFIG`] 2 configuration error, [`status::DIVERGED`] 3
//! diverged (non-finite or out of the sane envelope),
//! [`status::CRASHED`] 4 crashed (touched the ground faster than
//! `ground.touchdown_speed_m_s`), [`status::DIFFERS`] 5 `uav-stack replay` recomputed a
//! command that differs from the recorded one.

use std::fmt;

use uav_config::ConfigError;
use uav_math::envelope::Divergence;

/// The exit statuses.
pub mod status {
    /// The command did its work; a flight flew to the end.
    pub const FLEW: i32 = 0;
    /// A process gave up, an I/O error, a bad flag.
    pub const FAILED: i32 = 1;
    /// The configuration breaks a rule; nothing ran. (clap exits with it
    /// too for a command line it cannot parse.)
    pub const CONFIG: i32 = 2;
    /// The flight left the sane envelope (`uav_math::envelope`).
    pub const DIVERGED: i32 = 3;
    /// The vehicle hit the ground faster than `ground.touchdown_speed_m_s`.
    pub const CRASHED: i32 = 4;
    /// `uav-stack replay`: a recomputed setpoint or command differs from the recorded one.
    pub const DIFFERS: i32 = 5;
}

/// Why a command failed.
#[derive(Debug, thiserror::Error)]
pub enum CommandError {
    /// The configuration breaks a rule: exit status 2, nothing ran.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// The flight left the sane envelope: exit status 3. `message` is the
    /// [`Divergence`]'s line (time, quantity, value, limit); `report` what
    /// the command still wrote (files, the run's summary), printed to
    /// stdout before the message.
    #[error("{message}")]
    Diverged { message: String, report: String },
    /// The vehicle hit the ground too fast: exit status 4. `message` is the
    /// crash's line (time, descent speed, limit); `report` as for `Diverged`.
    #[error("{message}")]
    Crashed { message: String, report: String },
    /// `uav-stack replay` found a difference: exit status 5. `message` is the first
    /// difference's line; `report` the whole replay report.
    #[error("{message}")]
    Differs { message: String, report: String },
    /// Anything else: exit status 1.
    #[error("{0}")]
    Failed(String),
}

impl CommandError {
    /// The flight diverged at `at`; `report` is what was still written.
    pub fn diverged(at: &Divergence, report: String) -> Self {
        CommandError::Diverged {
            message: at.to_string(),
            report,
        }
    }

    pub fn exit_code(&self) -> i32 {
        match self {
            CommandError::Config(_) => status::CONFIG,
            CommandError::Diverged { .. } => status::DIVERGED,
            CommandError::Crashed { .. } => status::CRASHED,
            CommandError::Differs { .. } => status::DIFFERS,
            CommandError::Failed(_) => status::FAILED,
        }
    }

    /// The error as process `name` reports it (a failure's line starts with the process).
    pub fn in_process(self, name: &str) -> Self {
        match self {
            CommandError::Failed(msg) => CommandError::Failed(format!("{name}: {msg}")),
            other => other,
        }
    }

    /// What to print to stdout before the message, if anything.
    pub fn report(&self) -> &str {
        match self {
            CommandError::Diverged { report, .. }
            | CommandError::Crashed { report, .. }
            | CommandError::Differs { report, .. } => report,
            _ => "",
        }
    }
}

impl From<uav_runtime::ipc::IpcError> for CommandError {
    fn from(e: uav_runtime::ipc::IpcError) -> Self {
        CommandError::Failed(e.to_string())
    }
}

impl From<crate::stack::recorder::RecorderError> for CommandError {
    fn from(e: crate::stack::recorder::RecorderError) -> Self {
        CommandError::Failed(e.to_string())
    }
}

impl From<std::io::Error> for CommandError {
    fn from(e: std::io::Error) -> Self {
        CommandError::Failed(e.to_string())
    }
}

/// Shorthand for an I/O failure with what was being done.
pub fn io_context(what: impl fmt::Display) -> impl FnOnce(std::io::Error) -> CommandError {
    move |e| CommandError::Failed(format!("{what}: {e}"))
}
