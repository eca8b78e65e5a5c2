//! The commands beside `run`: the live parameters of a running stack ([`param`]); the offline ones: the section-6 analysis ([`analyze`]), the single-process simulation
//! ([`simulate`]) and the timing-aware stability certificate ([`certify`]).

pub mod analyze;
pub mod certify;
pub mod param;
pub mod simulate;
