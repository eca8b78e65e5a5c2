//! Real-time plumbing: the only place in uav-rt that touches iceoryx2, clocks, signals and
//! scheduling, and the timing every loop records. No configuration, no report files: those are
//! `uav-config` and `uav-report`.

pub mod clock;
pub mod heartbeat;
pub mod ipc;
pub mod latency;
pub mod live_stats;
pub mod parallel;
pub mod periodic;
pub mod rt;
pub mod run_root;
pub mod shm;
pub mod shutdown;

/// A scratch path for tests and benchmarks: `<temp>/uav-scratch-<uid>/<name>-<pid>`, in a
/// directory of this user's own, so that two users' runs (CI runs the suite as root, then as
/// an ordinary user, and pids repeat) never meet on one path. The parent is created; the path
/// itself is not.
pub fn scratch_path(name: &str) -> std::path::PathBuf {
    let parent = std::env::temp_dir().join(format!("uav-scratch-{}", run_root::uid()));
    let _ = make_dir(&parent);
    parent.join(format!("{name}-{}", std::process::id()))
}

/// Creates a scratch `dir` (and its parents) for tests and benchmarks and sets its mode to
/// `0755` explicitly. iceoryx2 0.10
/// briefly sets the **process-wide** umask to `!permission` while it creates a listener's
/// socket (`unix_datagram_socket.rs`), so a directory created by another thread meanwhile
/// comes out `0600`, unusable even by its owner: never trust the umask for a directory.
pub fn make_dir(dir: &std::path::Path) -> std::io::Result<()> {
    use std::os::unix::fs::PermissionsExt;
    std::fs::create_dir_all(dir)?;
    std::fs::set_permissions(dir, std::fs::Permissions::from_mode(0o755))
}
