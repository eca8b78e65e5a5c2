//! The files a run leaves in its directory and the tools read back, apart from the real-time
//! plumbing: each process's latency logs and the run's merged latency report
//! ([`latency`]), and the plots of a run and of the benchmarks ([`plots`]).

pub mod latency;
pub mod plots;
