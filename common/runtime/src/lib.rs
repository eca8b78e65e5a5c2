//! Real-time plumbing: the only place in uav-rt that touches iceoryx2, clocks, signals and
//! scheduling, and the timing every loop records. No configuration, no report files: those are
//! `uav-config` and `uav-report`.

pub mod clock;
pub mod heartbeat;
pub mod ipc;
pub mod latency;
pub mod periodic;
pub mod rt;
pub mod run_root;
pub mod shutdown;
