//! The commands beside `run` that act on running stacks: their live parameters ([`param`])
//! and a live view of them ([`top`]); and the offline ones: the section-6 analysis
//! ([`analyze`]), the single-process simulation ([`simulate`]), the timing-aware stability
//! certificate ([`certify`]) and the replay of a run's log through the laws ([`replay`]).

pub mod analyze;
pub mod certify;
pub mod param;
pub mod replay;
pub mod simulate;
pub mod top;
