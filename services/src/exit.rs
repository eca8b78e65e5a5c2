//! Errors that end a command, with the exit status they map to. Printed
//! once, in `main`.

use std::fmt;

use uav_runtime::config::ConfigError;

/// Why a command failed.
#[derive(Debug)]
pub enum CommandError {
    /// The configuration breaks a rule: exit status 2, nothing ran.
    Config(ConfigError),
    /// Anything else: exit status 1.
    Failed(String),
}

impl CommandError {
    pub fn exit_code(&self) -> i32 {
        match self {
            CommandError::Config(_) => 2,
            CommandError::Failed(_) => 1,
        }
    }
}

impl fmt::Display for CommandError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            CommandError::Config(e) => write!(f, "{e}"),
            CommandError::Failed(msg) => write!(f, "{msg}"),
        }
    }
}

impl From<ConfigError> for CommandError {
    fn from(e: ConfigError) -> Self {
        CommandError::Config(e)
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
