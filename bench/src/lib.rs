//! Shared pieces of the uav-rt benchmarks.

pub mod stackbench;
