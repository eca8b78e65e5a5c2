//! Shared pieces of the uav-rt benchmarks.
