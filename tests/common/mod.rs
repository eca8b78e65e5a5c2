//! What the multi-process tests share: the real binaries, a run directory
//! and run id per test, a time bound on every process, a machine-wide lock
//! for the tests that fly in real time, and the run files read typed
//! (`uav_report::run_files`: the summary, and CSV files that panic with the
//! reader's error).
//!
//! Paths default to what cargo compiled in, and each can be moved by the
//! environment, so that the built test binaries also run elsewhere (CI runs
//! them a second time as an unprivileged user, from a copy it can read):
//! `UAV_RT_BIN_DIR` the binaries (the supervisor takes its process binaries
//! from there too), `UAV_RT_TEST_TMPDIR` the scratch space,
//! `UAV_RT_REFERENCE_DIR` the files of `tests/reference`.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

pub use uav_report::run_files::{self, Summary};

pub mod python_mcap;

/// `$name` as a path if it is set, else `default`.
fn dir_from_env(name: &str, default: &str) -> PathBuf {
    std::env::var_os(name)
        .filter(|v| !v.is_empty())
        .map_or_else(|| PathBuf::from(default), PathBuf::from)
}

/// Where `uav-stack`, the process binaries and the fixtures are:
/// `$UAV_RT_BIN_DIR`, else where cargo built them.
pub fn bin_dir() -> PathBuf {
    let built = Path::new(env!("CARGO_BIN_EXE_uav-stack"))
        .parent()
        .unwrap()
        .to_string_lossy()
        .into_owned();
    dir_from_env("UAV_RT_BIN_DIR", &built)
}

pub fn uav_stack() -> Command {
    Command::new(bin_dir().join("uav-stack"))
}

/// The tests' scratch space: `$UAV_RT_TEST_TMPDIR`, else cargo's target tmp dir.
pub fn tmp_dir() -> PathBuf {
    dir_from_env("UAV_RT_TEST_TMPDIR", env!("CARGO_TARGET_TMPDIR"))
}

/// A file of `tests/reference`: in `$UAV_RT_REFERENCE_DIR`, else in the source tree.
pub fn reference(name: &str) -> PathBuf {
    let tree = concat!(env!("CARGO_MANIFEST_DIR"), "/../tests/reference");
    dir_from_env("UAV_RT_REFERENCE_DIR", tree).join(name)
}

/// A file in a scratch directory `area` of the test target dir.
pub fn scratch(area: &str, name: &str) -> PathBuf {
    let dir = tmp_dir().join(area);
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

/// Runs a command that must succeed; its stderr is in the failure message.
pub fn run_ok(cmd: &mut Command) -> Output {
    let out = cmd.output().unwrap();
    assert!(
        out.status.success(),
        "{:?}: {}",
        cmd,
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// A fresh directory and a run id (within the user's run-id limit) for one test.
pub struct Run {
    pub dir: PathBuf,
    pub id: String,
}

impl Run {
    /// Panics on a tag already taken in this test binary: two tests sharing
    /// a run id would race for one stack's lock and one output directory.
    pub fn new(tag: &str) -> Run {
        static TAKEN: std::sync::Mutex<std::collections::BTreeSet<String>> =
            std::sync::Mutex::new(std::collections::BTreeSet::new());
        let fresh = TAKEN
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .insert(tag.to_string());
        assert!(
            fresh,
            "run tag {tag:?} is taken by another test of this binary"
        );
        let id = format!("t{}{}", std::process::id() % 100_000, tag);
        assert!(
            id.len() <= uav_runtime::ipc::max_run_id_len(),
            "run id {id} too long"
        );
        let dir = tmp_dir().join("stack").join(&id);
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        Run { dir, id }
    }

    pub fn path(&self, name: &str) -> PathBuf {
        self.dir.join(name)
    }

    /// Writes a config file into the run directory and returns its path.
    pub fn config(&self, name: &str, toml: &str) -> PathBuf {
        let p = self.path(name);
        std::fs::write(&p, toml).unwrap();
        p
    }

    /// `uav-stack run` of this run (own id and directory) plus `args`.
    pub fn run_cmd(&self, args: &[&str]) -> Command {
        let mut c = uav_stack();
        c.arg("run")
            .args(["--run-id", &self.id, "--out"])
            .arg(self.path("out"))
            .args(args);
        c
    }

    /// The run's `summary.json`, typed; a missing field fails the test with the file and field.
    pub fn summary(&self) -> Summary {
        run_files::read_summary(&self.path("out")).unwrap_or_else(|e| panic!("{e}"))
    }

    /// The run's `summary.json` as untyped JSON: only for checking the keys the
    /// README documents, independently of the typed module.
    pub fn summary_json(&self) -> serde_json::Value {
        let path = run_files::summary_path(&self.path("out"));
        let text =
            std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
    }

    pub fn out(&self, name: &str) -> PathBuf {
        self.path("out").join(name)
    }

    /// The configuration the run flew (`config.toml` of its directory).
    pub fn effective_config(&self) -> uav_config::Config {
        let path = self.out("config.toml");
        uav_config::Config::load(Some(&path)).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
    }

    /// Nothing of this run left in /dev/shm or its iceoryx2 root.
    pub fn assert_nothing_left(&self) {
        let left = uav_runtime::ipc::leftovers(&self.id);
        assert!(left.is_empty(), "run {} left: {left:?}", self.id);
    }
}

impl Drop for Run {
    fn drop(&mut self) {
        // Clean up even when the test failed.
        let _ = uav_runtime::ipc::cleanup_dead_nodes(&self.id);
        uav_runtime::ipc::teardown(&self.id);
    }
}

/// Runs a command to completion within `limit`, killing it past the bound.
pub fn run_bounded(cmd: &mut Command, limit: Duration) -> Output {
    let child = cmd
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn");
    wait_bounded(child, limit, &format!("{cmd:?}"))
}

/// Waits for a child (its output piped) within `limit`, killing it past the bound; `what`
/// names it in the failure.
pub fn wait_bounded(mut child: std::process::Child, limit: Duration, what: &str) -> Output {
    let start = Instant::now();
    loop {
        if child.try_wait().unwrap().is_some() {
            return child.wait_with_output().unwrap();
        }
        if start.elapsed() > limit {
            let _ = child.kill();
            let out = child.wait_with_output().unwrap();
            panic!(
                "{what} did not finish within {limit:?}\nstdout: {}\nstderr: {}",
                String::from_utf8_lossy(&out.stdout),
                String::from_utf8_lossy(&out.stderr)
            );
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Whether `f` (a path of [`uav_runtime::ipc::leftovers`]) is a shared memory segment, an
/// entry of `/dev/shm` itself: the user's iceoryx2 base may be a directory in `/dev/shm` too,
/// and what is inside it is the run's root, not a segment.
pub fn is_shm_segment(f: &str) -> bool {
    std::path::Path::new(f).parent() == Some(std::path::Path::new("/dev/shm"))
}

pub fn assert_success(out: &Output, what: &str) {
    assert!(
        out.status.success(),
        "{what} failed ({}):\nstdout: {}\nstderr: {}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}

/// Held while a test flies a stack in real time: one at a time on the
/// machine, across test binaries and users (an flock on a file in the temp
/// dir; whoever comes first creates it, and the others, who may not write
/// it, lock it opened for reading).
pub struct RealtimeLock(std::fs::File);

pub fn realtime_lock() -> RealtimeLock {
    let path = std::env::temp_dir().join("uav-rt-realtime-tests.lock");
    let f = std::fs::File::open(&path)
        .or_else(|_| {
            std::fs::OpenOptions::new()
                .create(true)
                .truncate(false)
                .write(true)
                .open(&path)
        })
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    // SAFETY: flock on an open file descriptor.
    let rc = unsafe { libc::flock(std::os::fd::AsRawFd::as_raw_fd(&f), libc::LOCK_EX) };
    assert_eq!(rc, 0);
    RealtimeLock(f)
}

/// A CSV file of a run ([`run_files::Csv`]: a header and rows of strings,
/// values kept as written so that comparisons are bit-exact), whose readers
/// fail the test with the file and the column.
pub struct Csv(pub run_files::Csv);

impl std::ops::Deref for Csv {
    type Target = run_files::Csv;
    fn deref(&self) -> &run_files::Csv {
        &self.0
    }
}

impl Csv {
    pub fn read(path: &Path) -> Csv {
        Csv(run_files::Csv::read(path).unwrap_or_else(|e| panic!("{e}")))
    }

    pub fn col(&self, name: &str) -> usize {
        self.0.col(name).unwrap_or_else(|e| panic!("{e}"))
    }

    pub fn f64s(&self, name: &str) -> Vec<f64> {
        self.0.f64s(name).unwrap_or_else(|e| panic!("{e}"))
    }

    pub fn u64s(&self, name: &str) -> Vec<u64> {
        self.0.u64s(name).unwrap_or_else(|e| panic!("{e}"))
    }
}

/// Asserts that every column the two files share is equal, value for value,
/// as text (so to the last bit).
pub fn assert_same_shared_columns(a: &Csv, b: &Csv, what: &str) {
    assert_eq!(a.rows.len(), b.rows.len(), "{what}: row counts");
    let ib = b.index();
    let shared: Vec<(usize, usize, &str)> = a
        .columns
        .iter()
        .enumerate()
        .filter_map(|(i, c)| ib.get(c.as_str()).map(|j| (i, *j, c.as_str())))
        .collect();
    assert!(
        shared.len() >= 20,
        "{what}: only {} shared columns",
        shared.len()
    );
    for (k, (ra, rb)) in a.rows.iter().zip(&b.rows).enumerate() {
        for (i, j, name) in &shared {
            assert_eq!(ra[*i], rb[*j], "{what}: row {k}, column {name}");
        }
    }
}

/// Checks that sequence numbers run 0, 1, 2, ... with no gap.
pub fn assert_contiguous(seq: &[u64], what: &str) {
    assert!(!seq.is_empty(), "{what}: empty");
    for (i, w) in seq.windows(2).enumerate() {
        assert_eq!(w[1], w[0] + 1, "{what}: gap after row {i}");
    }
}

/// A config with an initial rotation of `deg` degrees about `axis`.
pub fn rotated_start_toml(deg: f64, axis: [f64; 3]) -> String {
    let axis = nalgebra::Vector3::from(axis).normalize();
    let r = nalgebra::Rotation3::new(axis * deg.to_radians()).into_inner();
    format!(
        "[initial]\nrotation = [[{:?}, {:?}, {:?}], [{:?}, {:?}, {:?}], [{:?}, {:?}, {:?}]]\n",
        r[(0, 0)],
        r[(0, 1)],
        r[(0, 2)],
        r[(1, 0)],
        r[(1, 1)],
        r[(1, 2)],
        r[(2, 0)],
        r[(2, 1)],
        r[(2, 2)]
    )
}

/// Pids of the stack's three processes (plant, position, attitude), from
/// iceoryx2's node list.
pub fn stack_pids(run_id: &str) -> Vec<i32> {
    uav_runtime::ipc::list_nodes(run_id)
        .unwrap_or_default()
        .iter()
        .filter(|n| matches!(n.name.as_deref(), Some("plant" | "position" | "attitude")))
        .filter_map(|n| n.pid)
        .collect()
}

/// Waits until all three processes of the run are up (at most 20 s) and
/// returns their pids.
pub fn wait_for_stack(run_id: &str) -> Vec<i32> {
    let t0 = Instant::now();
    loop {
        let pids = stack_pids(run_id);
        if pids.len() == 3 {
            return pids;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "stack {run_id} did not start"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// Pid of one process of the run, once it is up.
pub fn wait_for_process(run_id: &str, name: &str) -> i32 {
    wait_for_stack(run_id);
    uav_runtime::ipc::list_nodes(run_id)
        .unwrap_or_default()
        .iter()
        .find(|n| n.name.as_deref() == Some(name))
        .and_then(|n| n.pid)
        .unwrap_or_else(|| panic!("no {name} in run {run_id}"))
}

/// Starts a command in the background with its output discarded.
pub fn spawn_quiet(cmd: &mut Command) -> std::process::Child {
    cmd.stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("spawn")
}

/// Starts a stack that flies (lockstep) until it is stopped, at most 60 s,
/// output discarded; returns once its three processes are up. It flies with the blocking
/// handoff, at its old pace (600 simulated seconds take about a minute), so that it is still
/// flying when the test acts on it, and its flight log stays small.
pub fn start_background_stack(run: &Run) -> std::process::Child {
    let config = run.config("background.toml", "[lockstep]\nhandoff = \"block\"\n");
    let mut cmd = run.run_cmd(&[
        "--mode",
        "lockstep",
        "--duration",
        "600",
        "--timeout",
        "60",
        "--config",
    ]);
    cmd.arg(config);
    let child = spawn_quiet(&mut cmd);
    wait_for_stack(&run.id);
    child
}

/// Whether a process is alive: any of its threads is not a zombie. A zombie is dead (it runs
/// nothing and holds no lock), but a killed process whose main thread is already a zombie
/// still holds its files and locks until its last thread (the writer of its timing files) has
/// exited.
pub fn alive(pid: i32) -> bool {
    let not_zombie = |stat: &str| {
        !stat
            .rsplit(')')
            .next()
            .unwrap_or("")
            .trim_start()
            .starts_with('Z')
    };
    let Ok(tasks) = std::fs::read_dir(format!("/proc/{pid}/task")) else {
        return false;
    };
    tasks
        .flatten()
        .any(|t| std::fs::read_to_string(t.path().join("stat")).is_ok_and(|stat| not_zombie(&stat)))
}
