//! The uav-rt processes. Each binary's `main` is thin: it parses its arguments and calls one
//! function here.
//!
//! Where a change goes:
//! * [`loops`]: the three control processes — each one's inputs, law, failsafe and outputs
//!   (a new failsafe, a new input check) — and what they share;
//! * [`stack`]: the supervisor (`uav-stack run`, `clean`), the recorder and the flight-log
//!   CSVs, fault injection and its analysis, `summary.json` (a new column in the flight log, a
//!   new metric in the summary: computed here, its field and column declared in
//!   `uav_report::run_files`, which every reader reads through);
//! * [`tools`]: the offline commands `analyze`, `sim`, `certify`;
//! * [`events`]: the diagnostics every process reports; [`error`]: errors that end a command
//!   and their exit statuses.
//!
//! A new topic is a type in `uav-msgs`; a new configuration key is in `uav-config`.

pub mod error;
pub mod events;
pub mod loops;
pub mod stack;
pub mod tools;
