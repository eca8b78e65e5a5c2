//! The files a run leaves in its directory and the tools read back, apart from the real-time
//! plumbing: the run files as types, written and read through one module ([`run_files`]:
//! `summary.json`, the per-process JSON, the CSV flight logs), each process's latency logs and
//! the run's merged latency report ([`latency`]), and the plots of a run and of the benchmarks
//! ([`plots`]).

pub mod instances;
pub mod latency;
pub mod plots;
pub mod run_files;
