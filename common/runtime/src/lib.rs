//! Plumbing: the only place in uav-rt that touches iceoryx2, clocks,
//! signals, scheduling and config files.

pub mod clock;
pub mod config;
pub mod ipc;
pub mod latency;
pub mod periodic;
pub mod plots;
pub mod rt;
pub mod run_root;
pub mod shutdown;
