//! The multi-process stack around the loops: the supervisor that starts, watches, kills and
//! restarts them ([`supervisor`]), the recorder of the flight log ([`recorder`],
//! [`flight_log`], its numbers written by [`float_text`] into [`csv_files`]; the MCAP file
//! [`mcap_log`]; in lockstep the samples held in memory, [`held_samples`], and written after
//! the flight, [`lockstep_writer`]) and its loss accounting ([`sequence_gaps`]); what a live
//! run says about itself ([`run_info`]); its zenoh link to another domain or host ([`link`]).

pub mod crossed_events;
pub mod csv_files;
pub mod flight_log;
pub mod float_text;
pub mod held_samples;
pub mod json_text;
pub mod link;
pub mod lockstep_writer;
pub mod mcap_log;
pub mod recorder;
pub mod run_info;
pub mod sequence_gaps;
pub mod supervisor;
