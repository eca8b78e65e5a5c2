//! The offline commands: the section-6 analysis ([`analyze`]), the single-process simulation
//! ([`simulate`]) and the timing-aware stability certificate ([`certify`]); and the live view
//! of running stacks ([`top`]).

pub mod analyze;
pub mod certify;
pub mod simulate;
pub mod top;
