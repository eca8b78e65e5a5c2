//! The three control processes — plant, position loop, attitude loop — each in one file that
//! says what it reads, what it computes and what it does when an input is stale; their
//! failsafes ([`actuator_hold`]: the plant's hold, then `hold`, `cut` or `hover`;
//! [`setpoint_guard`]: the attitude loop's level hold, descent, motors off); and what they share: the loop itself ([`driver`]), start-up and
//! statistics ([`process`]), an input's freshness ([`freshness`]), sample checks
//! ([`validate`]), the lockstep handoff ([`lockstep_wait`]), leaving only once the recorder has connected ([`recorded`]), the live parameters ([`live_params`]) and the conversions between wire
//! messages and math types ([`messages`]).

pub mod actuator_hold;
pub mod arbiter;
pub mod attitude;
pub mod driver;
pub mod far_clock;
pub mod freshness;
pub mod live_params;
pub mod lockstep_wait;
pub mod messages;
pub mod plant;
pub mod position;
pub mod process;
pub mod recorded;
pub mod setpoint_guard;
pub mod timing_files;
pub mod validate;
