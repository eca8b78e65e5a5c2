//! The offline commands: the section-6 analysis ([`analyze`]), the single-process simulation
//! ([`simulate`]), the timing-aware stability certificate ([`certify`]) and the replay of a
//! run's log through the laws ([`replay`]).

pub mod analyze;
pub mod certify;
pub mod replay;
pub mod simulate;
