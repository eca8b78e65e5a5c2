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

/// A scratch path for tests and benchmarks: `<temp>/uav-scratch-<uid>/<name>-<pid>`, in a
/// directory of this user's own, so that two users' runs (CI runs the suite as root, then as
/// an ordinary user, and pids repeat) never meet on one path. The parent is created; the path
/// itself is not.
pub fn scratch_path(name: &str) -> std::path::PathBuf {
    let parent = std::env::temp_dir().join(format!("uav-scratch-{}", run_root::uid()));
    let _ = std::fs::create_dir_all(&parent);
    parent.join(format!("{name}-{}", std::process::id()))
}
