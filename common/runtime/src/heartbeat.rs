//! A process's heartbeat: a counter in a small owner-only shared-memory segment of the run
//! (`/dev/shm/uav.<uid>.<run>.heartbeat_<process>`, so [`crate::run_root::teardown`] removes it
//! with the rest of the run) that the process advances every cycle and every time it wakes while
//! it waits on purpose, and that the supervisor's watchdog reads.
//!
//! A beat is one load and one store of an atomic in memory: no syscall, no allocation, no lock
//! (`cargo bench -p uav-bench --bench heartbeat` measures it). The segment holds two words:
//! the count, which only its process writes, and a `stopping` flag the process raises when its
//! loop has ended (writing its files and dropping its ports is not a hang).
//!
//! A process installs its heartbeat once at start-up ([`install`]); [`beat`] and [`stopping`]
//! then work from anywhere in the process (the driver's loop, a lockstep wait) without a handle
//! being passed around, and do nothing in a process that installed none (unit tests).

use std::ffi::CString;
use std::io;
use std::sync::atomic::{AtomicPtr, AtomicU64, Ordering};
use std::time::Duration;

use crate::run_root::{run_prefix, uid};

/// The longest a loop that waits on purpose (for an event, or its turn in lockstep) sleeps
/// between two beats.
pub const BEAT_SLICE: Duration = Duration::from_millis(20);

/// The mapped words: `[count, stopping]`.
const WORDS: usize = 2;
const SIZE: usize = WORDS * std::mem::size_of::<u64>();

/// The shared-memory name of `process`'s heartbeat in run `run_id` (for `shm_open`: with the
/// leading `/`).
pub fn shm_name(run_id: &str, process: &str) -> String {
    format!("/{}heartbeat_{process}", run_prefix(run_id))
}

/// One process's heartbeat segment, mapped. The supervisor holds one per process to read it;
/// the process itself installs its own with [`install`].
pub struct Heartbeat {
    words: *const AtomicU64,
}

// SAFETY: the mapping is shared memory accessed only through atomics, and it is never unmapped
// while a `Heartbeat` exists (see `Drop`).
unsafe impl Send for Heartbeat {}
unsafe impl Sync for Heartbeat {}

impl Heartbeat {
    /// Opens `process`'s heartbeat of run `run_id`, creating it (owner-only, zeroed) if it does
    /// not exist. A segment that is not ours or that others may open is refused.
    pub fn open_or_create(run_id: &str, process: &str) -> io::Result<Heartbeat> {
        let name = shm_name(run_id, process);
        let c_name = CString::new(name.clone()).map_err(io::Error::other)?;
        let context = |e: io::Error| io::Error::new(e.kind(), format!("heartbeat {name}: {e}"));
        // SAFETY: shm_open with a NUL-terminated name; glibc opens it O_NOFOLLOW | O_CLOEXEC.
        let fd = unsafe { libc::shm_open(c_name.as_ptr(), libc::O_CREAT | libc::O_RDWR, 0o600) };
        if fd < 0 {
            return Err(context(io::Error::last_os_error()));
        }
        let mapped = map(fd);
        // SAFETY: our descriptor; the mapping (if any) outlives it.
        unsafe { libc::close(fd) };
        mapped.map_err(context).map(|words| Heartbeat { words })
    }

    fn word(&self, i: usize) -> &AtomicU64 {
        // SAFETY: `i < WORDS`, inside the live mapping of `SIZE` bytes, 8-aligned (page).
        unsafe { &*self.words.add(i) }
    }

    /// Beats so far (of every incarnation of the process: a restarted one continues the count).
    pub fn count(&self) -> u64 {
        self.word(0).load(Ordering::Acquire)
    }

    /// Whether the process said its loop has ended (it is writing its files and leaving).
    pub fn is_stopping(&self) -> bool {
        self.word(1).load(Ordering::Acquire) != 0
    }

    /// Advances the count. Only the process the heartbeat belongs to calls it (one writer), so
    /// a load and a store suffice.
    pub fn beat(&self) {
        let w = self.word(0);
        w.store(w.load(Ordering::Relaxed).wrapping_add(1), Ordering::Release);
    }

    fn set_stopping(&self, on: bool) {
        self.word(1).store(u64::from(on), Ordering::Release);
    }
}

impl Drop for Heartbeat {
    fn drop(&mut self) {
        // SAFETY: the mapping made in `map`, unmapped once.
        unsafe { libc::munmap(self.words as *mut libc::c_void, SIZE) };
    }
}

/// Checks that `fd` is ours and owner-only, sizes it and maps it shared.
fn map(fd: libc::c_int) -> io::Result<*const AtomicU64> {
    // SAFETY: fstat into a zeroed struct on a valid descriptor.
    let mut st: libc::stat = unsafe { std::mem::zeroed() };
    if unsafe { libc::fstat(fd, &mut st) } != 0 {
        return Err(io::Error::last_os_error());
    }
    if st.st_uid != uid() || st.st_mode & 0o077 != 0 {
        return Err(io::Error::new(
            io::ErrorKind::PermissionDenied,
            format!(
                "owned by uid {} with mode {:o}: not an owner-only segment of ours",
                st.st_uid,
                st.st_mode & 0o777
            ),
        ));
    }
    // SAFETY: a valid descriptor; growing a segment others map is harmless (zero-filled).
    if (st.st_size as usize) < SIZE && unsafe { libc::ftruncate(fd, SIZE as libc::off_t) } != 0 {
        return Err(io::Error::last_os_error());
    }
    // SAFETY: a fresh shared mapping of SIZE bytes of a segment at least that long.
    let p = unsafe {
        libc::mmap(
            std::ptr::null_mut(),
            SIZE,
            libc::PROT_READ | libc::PROT_WRITE,
            libc::MAP_SHARED,
            fd,
            0,
        )
    };
    if p == libc::MAP_FAILED {
        return Err(io::Error::last_os_error());
    }
    Ok(p as *const AtomicU64)
}

/// Another process's heartbeat mapped read-only (`O_RDONLY`, `PROT_READ`), for a viewer
/// (`uav-stack top`) that must never disturb it: it creates nothing and can change nothing.
pub struct HeartbeatReader {
    segment: crate::shm::Segment,
}

impl HeartbeatReader {
    /// Maps `process`'s heartbeat of run `run_id` read-only; an error while it does not exist
    /// (or is not an owner-only segment of ours).
    pub fn open(run_id: &str, process: &str) -> Result<Self, crate::shm::SegmentOpenError> {
        let name = shm_name(run_id, process);
        crate::shm::Segment::open(&name, SIZE, crate::shm::Access::ReadOnly)
            .map(|segment| HeartbeatReader { segment })
    }

    fn word(&self, i: usize) -> &AtomicU64 {
        // SAFETY: `i < WORDS`, inside the live mapping of `SIZE` bytes, 8-aligned (page); only
        // loaded from.
        unsafe { &*(self.segment.as_ptr() as *const AtomicU64).add(i) }
    }

    /// Beats so far.
    pub fn count(&self) -> u64 {
        self.word(0).load(Ordering::Acquire)
    }

    /// Whether the process said its loop has ended.
    pub fn is_stopping(&self) -> bool {
        self.word(1).load(Ordering::Acquire) != 0
    }
}

/// This process's heartbeat, once installed (a leaked [`Heartbeat`], alive for the process).
static OWN: AtomicPtr<Heartbeat> = AtomicPtr::new(std::ptr::null_mut());

/// Makes `hb` this process's heartbeat for [`beat`] and [`stopping`] (clearing a `stopping`
/// left by a predecessor). Call it once, at start-up; a second call replaces the first (the
/// first stays mapped).
pub fn install(hb: Heartbeat) {
    hb.set_stopping(false);
    OWN.store(Box::into_raw(Box::new(hb)), Ordering::Release);
}

fn own() -> Option<&'static Heartbeat> {
    // SAFETY: the pointer is null or a leaked Box that is never freed.
    unsafe { OWN.load(Ordering::Acquire).as_ref() }
}

/// One beat of this process's heartbeat (nothing if none is installed). Call it every cycle and
/// every time a wait on purpose wakes up.
#[inline]
pub fn beat() {
    if let Some(hb) = own() {
        hb.beat();
    }
}

/// Says that this process's loop has ended: the watchdog no longer judges it.
pub fn stopping() {
    if let Some(hb) = own() {
        hb.set_stopping(true);
    }
}

#[cfg(test)]
mod tests {
    use std::os::unix::fs::PermissionsExt;

    use super::*;
    use crate::run_root::teardown;

    #[test]
    fn a_beat_in_one_mapping_is_seen_in_another_and_the_segment_is_owner_only_and_torn_down() {
        let run = format!("hb{}", std::process::id() % 100_000);
        teardown(&run);
        let writer = Heartbeat::open_or_create(&run, "plant").unwrap();
        let reader = Heartbeat::open_or_create(&run, "plant").unwrap();
        assert_eq!((reader.count(), reader.is_stopping()), (0, false));
        for _ in 0..3 {
            writer.beat();
        }
        assert_eq!(reader.count(), 3);
        writer.set_stopping(true);
        assert!(reader.is_stopping());
        // A read-only reader sees the same words.
        let viewer = HeartbeatReader::open(&run, "plant").unwrap();
        assert_eq!((viewer.count(), viewer.is_stopping()), (3, true));
        assert!(HeartbeatReader::open(&run, "nobody").is_err());
        // Another process's heartbeat is another segment.
        assert_eq!(
            Heartbeat::open_or_create(&run, "position").unwrap().count(),
            0
        );
        let path = format!("/dev/shm{}", shm_name(&run, "plant"));
        let mode = std::fs::metadata(&path).unwrap().permissions().mode();
        assert_eq!(mode & 0o077, 0, "{path}: {mode:o}");
        // A segment others may open is refused.
        std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o644)).unwrap();
        let e = Heartbeat::open_or_create(&run, "plant").err().unwrap();
        assert_eq!(e.kind(), io::ErrorKind::PermissionDenied, "{e}");
        drop((writer, reader, viewer));
        assert!(teardown(&run) >= 2);
        assert!(!std::path::Path::new(&path).exists());
    }
}
