//! Where a run lives on the machine, per Unix user: the user's iceoryx2 base directory, each
//! run's root and `/dev/shm` prefix, the lock that says a run is alive, and the cleanup of what a
//! dead run left.
//!
//! * **One base per user**: `$XDG_RUNTIME_DIR/uav-iox2` when that directory is set and belongs
//!   to the user, else `/dev/shm/uav-<uid>` where `/dev/shm` is a tmpfs (it holds the runs'
//!   shared memory already), else `/tmp/uav-iox2-<uid>`. In memory, not on a disk: iceoryx2
//!   creates, fsyncs and removes a few hundred small files per run (node and port tags, service
//!   configurations), and on ext4 each creation scans for a free inode. It is created `0700`,
//!   and a base that is not a plain directory owned by the user is refused
//!   ([`IpcError::Root`]): a directory another user planted could watch or break every stack of
//!   ours. The base is never removed, so it cannot be planted between two runs.
//! * **A run** `<id>` has the root `<base>/<id>/` and the shared memory prefix
//!   `uav.<uid>.<id>.` (the uid too, so that two users' runs of the same id — `manual` for
//!   processes started by hand — never collide in `/dev/shm`). `.` cannot occur in a run id, so
//!   the prefix of run `a` is never a prefix of run `a_b`'s.
//! * **Run ids** are 1 to [`max_run_id_len`] of `[A-Za-z0-9_-]`: the id occurs twice in a
//!   listener's socket path `<base>/<id>/uav.<uid>.<id>.<u128 id, up to 39 digits>.event`, which
//!   must fit `sun_path` (107 bytes and a NUL), so the limit follows from the base's length.
//! * **Liveness**: a run is alive while its lock `<base>/<id>.lock` is held — exclusively by the
//!   supervisor for its whole life (from claiming the id, before any process starts), shared by
//!   each process started by hand. [`clean_dead_runs`] cleans only runs whose lock it can take.
//! * **Domains** keep stacks of one user apart even when they share a run id (the two halves of
//!   a stack bridged by `uav-stack link`, on one machine): domain `<d>` (1 to
//!   [`MAX_DOMAIN_LEN`] of `[A-Za-z0-9_-]`, from [`set_domain`] or `$UAV_RT_DOMAIN`, which the
//!   supervisor hands to every process it starts) has the base `<base>/@<d>` (`@` cannot occur
//!   in a run id, so no run's root is a domain's base) and the prefix `uav@<d>.<uid>.<run>.`
//!   (never a prefix of the default domain's `uav.<uid>.`, nor of another domain's). Both count
//!   against the socket-path budget: the run-id limit shrinks by twice the domain's length.

use std::collections::HashSet;
use std::fs::{self, File};
use std::io;
use std::os::fd::AsRawFd;
use std::os::unix::fs::{DirBuilderExt, MetadataExt, PermissionsExt};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use crate::ipc::IpcError;

/// The environment variable that names the domain of a process (see the module doc).
pub const DOMAIN_ENV: &str = "UAV_RT_DOMAIN";
/// Longest domain name.
pub const MAX_DOMAIN_LEN: usize = 8;

/// The domain this process uses: set once by [`set_domain`], else read from [`DOMAIN_ENV`] at
/// first use. `Err` holds a domain name that breaks the rule (reported by [`ensure_base`]).
static DOMAIN: OnceLock<Result<Option<String>, String>> = OnceLock::new();

fn check_domain(d: &str) -> Result<(), String> {
    let ok = !d.is_empty()
        && d.len() <= MAX_DOMAIN_LEN
        && d.bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_');
    if ok {
        Ok(())
    } else {
        Err(format!(
            "invalid domain `{d}`: use 1 to {MAX_DOMAIN_LEN} characters of A-Z, a-z, 0-9, `-`, `_`"
        ))
    }
}

/// Selects this process's domain (`None`: the default one), before anything of a run is
/// opened; a process can be in one domain only, so a second call with another domain fails, as
/// does a name that breaks the rule (the error says it).
pub fn set_domain(domain: Option<&str>) -> Result<(), IpcError> {
    if let Some(d) = domain {
        check_domain(d).map_err(IpcError::Root)?;
    }
    let wanted = domain.map(str::to_string);
    let set = DOMAIN.get_or_init(|| Ok(wanted.clone()));
    if set.as_ref().ok() == Some(&wanted) {
        Ok(())
    } else {
        Err(IpcError::Root(format!(
            "this process already uses domain {:?}, cannot switch to {wanted:?}",
            set.as_ref().ok().cloned().flatten()
        )))
    }
}

/// This process's domain (`None`: the default one); a name in [`DOMAIN_ENV`] that breaks the
/// rule counts as none here, and [`ensure_base`] refuses it.
pub fn domain() -> Option<&'static str> {
    domain_setting().as_ref().ok().and_then(|d| d.as_deref())
}

fn domain_setting() -> &'static Result<Option<String>, String> {
    DOMAIN.get_or_init(|| match std::env::var(DOMAIN_ENV) {
        Ok(d) if d.is_empty() => Ok(None),
        Ok(d) => check_domain(&d)
            .map(|()| Some(d))
            .map_err(|e| format!("${DOMAIN_ENV}: {e}")),
        Err(_) => Ok(None),
    })
}

/// The start of every shared memory name of the domain: `uav` or `uav@<domain>`.
fn prefix_head() -> String {
    match domain() {
        None => "uav".into(),
        Some(d) => format!("uav@{d}"),
    }
}

/// Directory of shared memory objects.
pub(crate) const SHM_DIR: &str = "/dev/shm";
/// `sun_path` without its NUL.
const SUN_PATH_MAX: usize = 107;
/// The longest iceoryx2 port id in a socket name (a `u128` in decimal).
const PORT_ID_DIGITS: usize = 39;
/// Shortest run-id limit worth using `$XDG_RUNTIME_DIR` for; with a longer path `/tmp` is used.
const MIN_RUN_ID_LEN: usize = 12;

/// The calling user's id.
pub fn uid() -> u32 {
    // SAFETY: getuid has no preconditions and cannot fail.
    unsafe { libc::getuid() }
}

/// Longest run id whose sockets under `base` fit `sun_path`:
/// `base/ id /<head>. uid . id . <39 digits>.event`.
fn run_id_limit(base: &Path, head: &str, uid: u32) -> usize {
    let fixed = base.as_os_str().len()
        + uid.to_string().len()
        + "/".len() * 2
        + head.len()
        + "...".len()
        + PORT_ID_DIGITS
        + ".event".len();
    SUN_PATH_MAX.saturating_sub(fixed) / 2
}

/// The calling user's iceoryx2 base directory in this process's domain (not checked; see
/// [`ensure_base`]).
pub fn base_dir() -> PathBuf {
    let user = user_base_dir();
    match domain() {
        None => user,
        Some(d) => user.join(format!("@{d}")),
    }
}

/// The calling user's base directory of the default domain.
fn user_base_dir() -> PathBuf {
    let uid = uid();
    if let Some(xdg) = std::env::var_os("XDG_RUNTIME_DIR").map(PathBuf::from)
        && xdg.is_absolute()
        && fs::metadata(&xdg).is_ok_and(|m| m.is_dir() && m.uid() == uid)
    {
        let base = xdg.join("uav-iox2");
        if run_id_limit(&base, "uav", uid) >= MIN_RUN_ID_LEN {
            return base;
        }
    }
    if is_tmpfs(Path::new(SHM_DIR)) {
        return PathBuf::from(format!("{SHM_DIR}/uav-{uid}"));
    }
    PathBuf::from(format!("/tmp/uav-iox2-{uid}"))
}

/// Whether `dir` is on a tmpfs (memory, no disk behind its files).
fn is_tmpfs(dir: &Path) -> bool {
    use std::os::unix::ffi::OsStrExt;
    let Ok(path) = std::ffi::CString::new(dir.as_os_str().as_bytes()) else {
        return false;
    };
    // SAFETY: statfs writes the struct it is given; `path` is NUL-terminated.
    let mut st: libc::statfs = unsafe { std::mem::zeroed() };
    let rc = unsafe { libc::statfs(path.as_ptr(), &mut st) };
    rc == 0 && st.f_type == libc::TMPFS_MAGIC
}

/// Longest run id on this machine for this user (see the module doc).
pub fn max_run_id_len() -> usize {
    run_id_limit(&base_dir(), &prefix_head(), uid())
}

/// Checks that the base is a directory of the user's, creating it `0700` if it does not exist
/// (and closing it to `0700` if the user made it wider). Returns it.
pub fn ensure_base() -> Result<PathBuf, IpcError> {
    if let Err(e) = domain_setting() {
        return Err(IpcError::Root(e.clone()));
    }
    let user = ensure_dir(user_base_dir())?;
    match domain() {
        None => Ok(user),
        Some(_) => ensure_dir(base_dir()),
    }
}

/// Checks that `base` is a directory of the user's, creating it `0700` if it does not exist
/// (and closing it to `0700` if the user made it wider).
fn ensure_dir(base: PathBuf) -> Result<PathBuf, IpcError> {
    let uid = uid();
    match fs::DirBuilder::new().mode(0o700).create(&base) {
        Ok(()) => {}
        Err(e) if e.kind() == io::ErrorKind::AlreadyExists => {}
        Err(e) => {
            return Err(IpcError::Root(format!(
                "cannot create the iceoryx2 root {}: {e}",
                base.display()
            )));
        }
    }
    let meta = fs::symlink_metadata(&base).map_err(|e| {
        IpcError::Root(format!(
            "cannot read the iceoryx2 root {}: {e}",
            base.display()
        ))
    })?;
    if !meta.file_type().is_dir() {
        return Err(IpcError::Root(format!(
            "the iceoryx2 root {} is not a directory (a symlink or a file): refusing to use it; remove it",
            base.display()
        )));
    }
    if meta.uid() != uid {
        return Err(IpcError::Root(format!(
            "the iceoryx2 root {} belongs to uid {}, not to you (uid {uid}): refusing to use it, \
             since a directory planted by another user could watch or break your stacks; \
             have its owner or root remove it, or set XDG_RUNTIME_DIR to a directory of yours",
            base.display(),
            meta.uid()
        )));
    }
    if meta.mode() & 0o077 != 0 {
        fs::set_permissions(&base, fs::Permissions::from_mode(0o700)).map_err(|e| {
            IpcError::Root(format!("cannot make {} owner-only: {e}", base.display()))
        })?;
    }
    Ok(base)
}

/// Whether the base exists and is the user's own directory (for removals: never act inside a
/// base someone else planted).
fn base_is_ours(base: &Path) -> bool {
    fs::symlink_metadata(base).is_ok_and(|m| m.file_type().is_dir() && m.uid() == uid())
}

/// Checks a run id: 1 to [`max_run_id_len`] of `[A-Za-z0-9_-]`.
pub fn validate_run_id(run_id: &str) -> Result<(), IpcError> {
    let max_len = max_run_id_len();
    let ok = !run_id.is_empty()
        && run_id.len() <= max_len
        && run_id
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_');
    if ok {
        Ok(())
    } else {
        Err(IpcError::InvalidRunId {
            run_id: run_id.to_string(),
            max_len,
            base: base_dir().display().to_string(),
        })
    }
}

/// The prefix of every iceoryx2 file of the run: `uav.<uid>.<run>.` (`uav@<domain>.…` in a
/// domain).
pub fn run_prefix(run_id: &str) -> String {
    format!("{}.{}.{run_id}.", prefix_head(), uid())
}

/// The iceoryx2 root directory of the run: `<base>/<run>/`.
pub fn run_root(run_id: &str) -> String {
    format!("{}/{run_id}/", base_dir().display())
}

fn lock_path(base: &Path, run_id: &str) -> PathBuf {
    base.join(format!("{run_id}.lock"))
}

/// Shared memory objects of the run.
fn shm_entries(run_id: &str) -> Vec<PathBuf> {
    let prefix = run_prefix(run_id);
    fs::read_dir(SHM_DIR)
        .map(|dir| {
            dir.flatten()
                .filter(|e| e.file_name().to_string_lossy().starts_with(&prefix))
                .map(|e| e.path())
                .collect()
        })
        .unwrap_or_default()
}

/// Removes everything the run left on the machine: `/dev/shm/uav.<uid>.<run>.*` and the run's
/// root directory. Call it only when no process of the run is alive (hold its [`RunLock`], or
/// be the supervisor that started them). Returns the number of shared memory objects removed.
/// Best effort, never fails.
pub fn teardown(run_id: &str) -> usize {
    if validate_run_id(run_id).is_err() {
        return 0;
    }
    let removed = shm_entries(run_id)
        .iter()
        .filter(|p| fs::remove_file(p).is_ok())
        .count();
    let base = base_dir();
    if base_is_ours(&base) {
        let _ = fs::remove_dir_all(base.join(run_id));
    }
    removed
}

/// Paths a run has left: shared memory objects with its prefix and the files under its root.
/// Empty after a clean shutdown plus [`teardown`].
pub fn leftovers(run_id: &str) -> Vec<String> {
    let mut out: Vec<String> = shm_entries(run_id)
        .iter()
        .map(|p| p.display().to_string())
        .collect();
    fn walk(p: &Path, out: &mut Vec<String>) {
        out.push(p.display().to_string());
        if let Ok(dir) = fs::read_dir(p) {
            for e in dir.flatten() {
                walk(&e.path(), out);
            }
        }
    }
    let root = run_root(run_id);
    if Path::new(&root).exists() {
        walk(Path::new(&root), &mut out);
    }
    out.sort();
    out
}

/// Makes the run's files owner-only. iceoryx2 0.10 creates every data, connection and
/// management segment `0600`, but the small `…global_mgmt` segment of a prefix `0666` (writable
/// by every user) and its root directories `0750`; this closes both (the base is `0700` too).
/// Best effort.
pub(crate) fn restrict_to_owner(run_id: &str) {
    for p in shm_entries(run_id) {
        if p.to_string_lossy().ends_with("global_mgmt") {
            let _ = fs::set_permissions(&p, fs::Permissions::from_mode(0o600));
        }
    }
    let root = run_root(run_id);
    for sub in ["", "nodes", "services"] {
        let p = Path::new(&root).join(sub);
        let _ = fs::set_permissions(&p, fs::Permissions::from_mode(0o700));
    }
}

/// Run ids of this user that have something on this machine: a root directory or a lock in the
/// base, or shared memory objects named `uav.<uid>.<run>.…`.
pub fn runs_of_user() -> Vec<String> {
    let mut ids = std::collections::BTreeSet::new();
    let base = base_dir();
    if base_is_ours(&base)
        && let Ok(dir) = fs::read_dir(&base)
    {
        for e in dir.flatten() {
            let name = e.file_name().to_string_lossy().to_string();
            ids.insert(name.strip_suffix(".lock").unwrap_or(&name).to_string());
        }
    }
    let ours = format!("{}.{}.", prefix_head(), uid());
    if let Ok(dir) = fs::read_dir(SHM_DIR) {
        for e in dir.flatten() {
            let name = e.file_name().to_string_lossy().to_string();
            if let Some(rest) = name.strip_prefix(&ours)
                && let Some((id, _)) = rest.split_once('.')
            {
                ids.insert(id.to_string());
            }
        }
    }
    ids.into_iter()
        .filter(|id| validate_run_id(id).is_ok())
        .collect()
}

/// A held lock on a run id: while it lives, no cleaner touches the run.
#[derive(Debug)]
pub struct RunLock {
    /// Held open for the lock's life: closing it releases the lock.
    _held: File,
    path: PathBuf,
    exclusive: bool,
}

/// Why a lock could not be taken.
#[derive(Debug)]
pub enum LockError {
    /// Someone holds it: the run is alive.
    Held,
    Io(IpcError),
}

impl RunLock {
    fn take(run_id: &str, exclusive: bool) -> Result<RunLock, LockError> {
        validate_run_id(run_id).map_err(LockError::Io)?;
        let base = ensure_base().map_err(LockError::Io)?;
        let path = lock_path(&base, run_id);
        let io_err = |e: io::Error| {
            LockError::Io(IpcError::Root(format!(
                "cannot lock {}: {e}",
                path.display()
            )))
        };
        loop {
            let file = fs::OpenOptions::new()
                .create(true)
                .truncate(false)
                .write(true)
                .open(&path)
                .map_err(io_err)?;
            let op = if exclusive {
                libc::LOCK_EX
            } else {
                libc::LOCK_SH
            };
            // SAFETY: flock on an open file descriptor.
            if unsafe { libc::flock(file.as_raw_fd(), op | libc::LOCK_NB) } != 0 {
                let e = io::Error::last_os_error();
                return Err(if e.raw_os_error() == Some(libc::EWOULDBLOCK) {
                    LockError::Held
                } else {
                    io_err(e)
                });
            }
            // The holder before us may have removed the file after we opened it: then we hold
            // a lock nobody else can see; open the path again.
            let same = match (file.metadata(), fs::metadata(&path)) {
                (Ok(a), Ok(b)) => a.ino() == b.ino() && a.dev() == b.dev(),
                _ => false,
            };
            if same {
                return Ok(RunLock {
                    _held: file,
                    path,
                    exclusive,
                });
            }
        }
    }

    /// The supervisor's claim on a run id, for the run's whole life; [`LockError::Held`] while
    /// another supervisor or a process started by hand uses the id.
    pub fn exclusive(run_id: &str) -> Result<RunLock, LockError> {
        Self::take(run_id, true)
    }

    /// A process started by hand: shares the id with the other processes of its run and keeps
    /// cleaners away. [`LockError::Held`] if a supervisor owns the run (then its lock covers us).
    pub fn shared(run_id: &str) -> Result<RunLock, LockError> {
        Self::take(run_id, false)
    }

    /// Writes `text` (what the run is: its directory, its supervisor) into the lock file, for
    /// [`live_runs`] to read; the exclusive holder only.
    pub fn describe(&self, text: &str) -> io::Result<()> {
        use std::io::Write;
        if !self.exclusive {
            return Err(io::Error::other(
                "only the supervisor's lock describes its run",
            ));
        }
        let mut f = &self._held;
        f.set_len(0)?;
        f.write_all(text.as_bytes())?;
        f.sync_data()
    }
}

/// The runs of this user that are alive (their lock is held), each with the text its holder
/// wrote with [`RunLock::describe`] (empty for processes started by hand, or a supervisor
/// that has not written it yet). Only reads: whether a lock is held comes from the kernel's
/// table of locks (`/proc/locks`), so that looking never takes a lock a starting run could
/// find held.
pub fn live_runs() -> Vec<(String, String)> {
    let base = base_dir();
    if !base_is_ours(&base) {
        return Vec::new();
    }
    let mut locks = Vec::new();
    for id in runs_of_user() {
        let path = lock_path(&base, &id);
        let Ok(meta) = fs::metadata(&path) else {
            continue;
        };
        let dev = meta.dev();
        locks.push((id, path, (libc::major(dev), libc::minor(dev), meta.ino())));
    }
    let held = held_flocks(|held| locks.iter().all(|(_, _, key)| held.contains(key)));
    locks
        .into_iter()
        .filter(|(_, _, key)| held.contains(key))
        .map(|(id, path, _)| (id, fs::read_to_string(&path).unwrap_or_default()))
        .collect()
}

/// A lock's file: (major, minor, inode).
type LockedFile = (u32, u32, u64);

/// How many times [`held_flocks`] reads `/proc/locks` at most.
const LOCK_TABLE_READS: usize = 8;

/// The files someone holds an flock on, from `/proc/locks`. The kernel writes that file a page
/// (about 80 locks) per read, each page from the table as it is then, so while other locks come
/// and go a lock held throughout can fall between two pages and be missed (about one read in
/// 300 did, with 50 locks taken and released beside 230 held). A run its supervisor still holds
/// would then look ended. So until `enough` says every lock looked for is found, the table is
/// read again, up to [`LOCK_TABLE_READS`] times, and what any read saw held counts: a lock
/// freed meanwhile is seen free by the next look. Two reads of the same text do not end it
/// early: with the locks beside it taken and freed at a steady pace, two reads in a row came
/// out the same and both without the held lock (4 reads that stopped there missed it 1 or 2
/// times in 6000 looks in 4 of 9 runs of this crate's tests; 8 reads without that stop, in none
/// of 6). A miss is rare, not impossible: a caller that acts on a run's end looks again a while
/// later, as uav-link's liveness watch does.
fn held_flocks(enough: impl Fn(&HashSet<LockedFile>) -> bool) -> HashSet<LockedFile> {
    let mut held = HashSet::new();
    for _ in 0..LOCK_TABLE_READS {
        held.extend(parse_flocks(
            &fs::read_to_string("/proc/locks").unwrap_or_default(),
        ));
        if enough(&held) {
            break;
        }
    }
    held
}

/// The files of the held flocks of one read of `/proc/locks`, whose lines read
/// `1: FLOCK  ADVISORY  WRITE 23509 fe:00:10011255 0 EOF` (waiters, `1: -> FLOCK ...`, hold
/// nothing and are left out).
fn parse_flocks(text: &str) -> HashSet<LockedFile> {
    text.lines()
        .filter(|l| !l.contains("->"))
        .filter(|l| l.split_whitespace().nth(1) == Some("FLOCK"))
        .filter_map(|l| {
            let id = l.split_whitespace().nth(5)?;
            let mut parts = id.split(':');
            let major = u32::from_str_radix(parts.next()?, 16).ok()?;
            let minor = u32::from_str_radix(parts.next()?, 16).ok()?;
            let inode = parts.next()?.parse().ok()?;
            Some((major, minor, inode))
        })
        .collect()
}

impl Drop for RunLock {
    fn drop(&mut self) {
        // The exclusive holder is the last user: remove the file before the lock goes (a
        // waiter that opened it meanwhile sees the inode change and opens the path again).
        if self.exclusive {
            let _ = fs::remove_file(&self.path);
        }
    }
}

/// What [`clean_dead_runs`] removed.
#[derive(Debug, Default, Clone, PartialEq, Eq)]
pub struct Cleaned {
    pub runs: Vec<String>,
    pub shm_objects: usize,
}

/// Cleans every run of this user that is dead: its lock is free, and `alive` (iceoryx2's node
/// list, for processes of older versions that held no lock) says no process of it lives. Runs
/// that are alive, including one that has claimed its id but not yet started its processes,
/// are never touched. `only` restricts it to one id.
pub fn clean_dead_runs(only: Option<&str>, alive: impl Fn(&str) -> bool) -> Cleaned {
    let ids = match only {
        Some(id) => vec![id.to_string()],
        None => runs_of_user(),
    };
    let mut cleaned = Cleaned::default();
    for id in ids {
        let Ok(lock) = RunLock::exclusive(&id) else {
            continue;
        };
        if alive(&id) {
            // Not ours to remove: let go of the lock and leave its file.
            let mut lock = lock;
            lock.exclusive = false;
            drop(lock);
            continue;
        }
        let had_something = !leftovers(&id).is_empty();
        cleaned.shm_objects += teardown(&id);
        if had_something {
            cleaned.runs.push(id);
        }
        drop(lock);
    }
    cleaned
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn without_a_runtime_directory_the_base_is_in_memory_where_dev_shm_is_a_tmpfs() {
        assert!(!is_tmpfs(Path::new("/nonexistent-uav-dir")));
        if std::env::var_os("XDG_RUNTIME_DIR").is_some() {
            return; // the runtime directory's base, if it is usable: not this test's case
        }
        let expected = if is_tmpfs(Path::new(SHM_DIR)) {
            format!("{SHM_DIR}/uav-{}", uid())
        } else {
            format!("/tmp/uav-iox2-{}", uid())
        };
        assert_eq!(base_dir(), PathBuf::from(expected));
    }

    #[test]
    fn the_run_id_limit_keeps_every_socket_path_inside_sun_path() {
        let base = Path::new("/tmp/uav-iox2-1000");
        let n = run_id_limit(base, "uav", 1000);
        let id = "x".repeat(n);
        let socket = format!(
            "{}/{id}/uav.1000.{id}.{}.event",
            base.display(),
            "9".repeat(PORT_ID_DIGITS)
        );
        assert!(socket.len() <= SUN_PATH_MAX, "{}", socket.len());
        let longer = "x".repeat(n + 1);
        let socket = format!(
            "{}/{longer}/uav.1000.{longer}.{}.event",
            base.display(),
            "9".repeat(PORT_ID_DIGITS)
        );
        assert!(socket.len() > SUN_PATH_MAX - 1);
        assert_eq!(n, 16);
        assert!(max_run_id_len() >= MIN_RUN_ID_LEN);
        // The tmpfs base is no longer than the /tmp one: the same run ids fit.
        assert!(
            run_id_limit(&PathBuf::from(format!("{SHM_DIR}/uav-1000")), "uav", 1000) >= n,
            "a run id that fits under /tmp fits under /dev/shm"
        );
    }

    #[test]
    fn a_domain_costs_twice_its_length_of_the_run_id_budget() {
        let d = "ctrl-a";
        let base = PathBuf::from(format!("/tmp/uav-iox2-1000/@{d}"));
        let head = format!("uav@{d}");
        let n = run_id_limit(&base, &head, 1000);
        let socket = |id: &str| {
            format!(
                "{}/{id}/{head}.1000.{id}.{}.event",
                base.display(),
                "9".repeat(PORT_ID_DIGITS)
            )
        };
        assert!(socket(&"x".repeat(n)).len() <= SUN_PATH_MAX);
        assert!(socket(&"x".repeat(n + 1)).len() > SUN_PATH_MAX - 1);
        let plain = run_id_limit(Path::new("/tmp/uav-iox2-1000"), "uav", 1000);
        // `/@<d>` in the base and `@<d>` in the prefix: 2 x len + 3 bytes, over the id's two
        // occurrences.
        assert!(
            (plain - d.len() - 2..=plain - d.len() - 1).contains(&n),
            "{n} {plain}"
        );
        assert!(check_domain(d).is_ok());
        for bad in ["", "a.b", "a/b", "x@y", &"d".repeat(MAX_DOMAIN_LEN + 1)] {
            let e = check_domain(bad).unwrap_err();
            assert!(e.contains("invalid domain"), "{e}");
        }
        assert!(check_domain(&"d".repeat(MAX_DOMAIN_LEN)).is_ok());
    }

    #[test]
    fn the_base_is_the_users_own_directory() {
        let base = ensure_base().unwrap();
        let meta = fs::symlink_metadata(&base).unwrap();
        assert!(meta.is_dir());
        assert_eq!(meta.uid(), uid());
        assert_eq!(meta.mode() & 0o077, 0);
        assert!(run_prefix("abc").starts_with(&format!("uav.{}.", uid())));
        assert!(run_root("abc").starts_with(&*base.to_string_lossy()));
    }

    #[test]
    fn a_run_lock_is_exclusive_and_shared_locks_coexist() {
        let id = format!("lk{}", std::process::id());
        let a = RunLock::exclusive(&id).unwrap();
        assert!(matches!(RunLock::exclusive(&id), Err(LockError::Held)));
        assert!(matches!(RunLock::shared(&id), Err(LockError::Held)));
        drop(a);
        assert!(
            !lock_path(&base_dir(), &id).exists(),
            "removed by its holder"
        );
        let s1 = RunLock::shared(&id).unwrap();
        let s2 = RunLock::shared(&id).unwrap();
        assert!(matches!(RunLock::exclusive(&id), Err(LockError::Held)));
        drop((s1, s2));
        let b = RunLock::exclusive(&id).unwrap();
        drop(b);
    }

    #[test]
    fn a_locked_run_is_never_cleaned_and_a_dead_one_is() {
        let live = format!("lv{}", std::process::id());
        let dead = format!("dd{}", std::process::id());
        let marker = |id: &str| PathBuf::from(SHM_DIR).join(format!("{}marker", run_prefix(id)));
        fs::write(marker(&live), b"").unwrap();
        fs::write(marker(&dead), b"").unwrap();
        let hold = RunLock::exclusive(&live).unwrap();
        // (one id at a time: other tests' runs of this user hold no lock)
        let cleaned = clean_dead_runs(Some(&dead), |_| false);
        assert_eq!(cleaned.runs, vec![dead.clone()]);
        assert_eq!(cleaned.shm_objects, 1);
        assert!(runs_of_user().contains(&live));
        let cleaned = clean_dead_runs(Some(&live), |_| false);
        assert!(cleaned.runs.is_empty(), "{cleaned:?}");
        assert!(!marker(&dead).exists());
        assert!(marker(&live).exists(), "a held run is left alone");
        // a run with a live iceoryx2 node is left alone even with its lock free
        drop(hold);
        let cleaned = clean_dead_runs(Some(&live), |id| id == live);
        assert!(cleaned.runs.is_empty());
        assert!(marker(&live).exists());
        let _ = fs::remove_file(marker(&live));
    }

    #[test]
    fn a_live_run_is_listed_with_its_description_and_a_dead_one_is_not() {
        let live = format!("li{}", std::process::id());
        let hold = RunLock::exclusive(&live).unwrap();
        hold.describe("{\"run_dir\": \"/x\"}").unwrap();
        let found = live_runs();
        let mine = found.iter().find(|(id, _)| *id == live);
        assert_eq!(mine.map(|(_, t)| t.as_str()), Some("{\"run_dir\": \"/x\"}"));
        // a shared holder cannot describe the run
        drop(hold);
        assert!(!live_runs().iter().any(|(id, _)| *id == live));
        let shared = RunLock::shared(&live).unwrap();
        assert!(shared.describe("x").is_err());
        // held by hand, with no description: listed, empty
        let found = live_runs();
        assert_eq!(
            found
                .iter()
                .find(|(id, _)| *id == live)
                .map(|(_, t)| t.as_str()),
            Some("")
        );
        drop(shared);
        let _ = fs::remove_file(lock_path(&base_dir(), &live));
    }
    #[test]
    fn a_held_run_lock_is_never_missed_while_other_locks_come_and_go() {
        use std::sync::atomic::{AtomicBool, Ordering};
        let live = format!("ch{}", std::process::id());
        let hold = RunLock::exclusive(&live).unwrap();
        let dir = std::env::temp_dir().join(format!("uav-lock-churn-{}", std::process::id()));
        fs::create_dir_all(&dir).unwrap();
        let lock = |name: String| {
            let f = File::create(dir.join(name)).unwrap();
            assert_eq!(unsafe { libc::flock(f.as_raw_fd(), libc::LOCK_EX) }, 0);
            f
        };
        let stop = AtomicBool::new(false);
        let mut misses = 0;
        std::thread::scope(|s| {
            s.spawn(|| {
                let files: Vec<File> = (0..50).map(|i| lock(format!("c{i}"))).collect();
                while !stop.load(Ordering::Relaxed) {
                    for f in &files {
                        unsafe { libc::flock(f.as_raw_fd(), libc::LOCK_UN) };
                    }
                    for f in &files {
                        unsafe { libc::flock(f.as_raw_fd(), libc::LOCK_EX) };
                    }
                }
            });
            // Locks held throughout, one more every few looks: the run's lock moves across the
            // table's page boundaries.
            let mut held = Vec::new();
            for i in 0..6_000 {
                if i % 20 == 0 {
                    held.push(lock(format!("h{i}")));
                }
                if !live_runs().iter().any(|(id, _)| *id == live) {
                    misses += 1;
                }
            }
            stop.store(true, Ordering::Relaxed);
        });
        drop(hold);
        let _ = fs::remove_dir_all(&dir);
        assert_eq!(misses, 0, "a held run looked ended {misses} times in 6000");
    }
}
