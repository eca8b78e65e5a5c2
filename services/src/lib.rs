//! The uav-rt processes. Each binary's `main` is thin: it parses its
//! arguments and calls one function here, which wires `uav-runtime` to
//! `uav-math`.

pub mod analyze;
pub mod attitude_process;
pub mod certify;
pub mod events;
pub mod exit;
pub mod flight_log;
pub mod input;
pub mod plant_process;
pub mod position_process;
pub mod process;
pub mod recorder;
pub mod simulate;
pub mod supervisor;
pub mod validate;
pub mod wait;
pub mod wire;
