//! Owner-only POSIX shared-memory segments of a run (`/dev/shm/uav.<uid>.<run>.<what>`, so that
//! [`crate::run_root::teardown`] removes them with the run), mapped either by their one writer
//! (created if need be, read-write) or by a reader that can never change them (`O_RDONLY`,
//! `PROT_READ`: a store through the mapping faults instead of reaching the writer).
//!
//! A segment that is not the user's, or that others may open, is refused on both sides: a
//! segment another user planted could feed a reader lies or watch a writer.

use std::ffi::CString;
use std::fmt;

use crate::run_root::uid;

/// How a segment is opened and mapped.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Access {
    /// The writer: created owner-only (zeroed) if it does not exist, grown to the length,
    /// mapped read-write.
    CreateReadWrite,
    /// A reader: opened `O_RDONLY`, mapped `PROT_READ`; never created, never grown.
    ReadOnly,
}

/// Why a segment could not be opened and mapped.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SegmentOpenError {
    /// No such segment (a reader's: its writer has not started, or the run was torn down).
    Missing,
    /// Not an owner-only segment of ours: its owner and mode.
    NotOwnerOnly { uid: u32, mode: u32 },
    /// Shorter than the mapping (a reader's: its writer has not sized it yet).
    TooShort { len: u64 },
    /// Another failure of `shm_open`, `fstat`, `ftruncate` or `mmap` (the errno).
    Os(i32),
}

impl fmt::Display for SegmentOpenError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            SegmentOpenError::Missing => write!(f, "no such segment"),
            SegmentOpenError::NotOwnerOnly { uid, mode } => write!(
                f,
                "owned by uid {uid} with mode {mode:o}: not an owner-only segment of ours"
            ),
            SegmentOpenError::TooShort { len } => write!(f, "only {len} bytes long"),
            SegmentOpenError::Os(errno) => {
                write!(f, "{}", std::io::Error::from_raw_os_error(*errno))
            }
        }
    }
}

impl std::error::Error for SegmentOpenError {}

fn last_errno() -> i32 {
    std::io::Error::last_os_error().raw_os_error().unwrap_or(0)
}

/// One mapped segment, unmapped on drop. The memory is accessed through atomics only.
pub struct Segment {
    ptr: *mut libc::c_void,
    len: usize,
}

// SAFETY: the mapping is shared memory accessed only through atomics, and it is never unmapped
// while a `Segment` exists.
unsafe impl Send for Segment {}
unsafe impl Sync for Segment {}

impl Segment {
    /// Opens `name` (with its leading `/`) and maps its first `len` bytes as `access` says.
    pub fn open(name: &str, len: usize, access: Access) -> Result<Segment, SegmentOpenError> {
        let c_name = CString::new(name).map_err(|_| SegmentOpenError::Os(libc::EINVAL))?;
        let (flags, prot) = match access {
            Access::CreateReadWrite => (
                libc::O_CREAT | libc::O_RDWR,
                libc::PROT_READ | libc::PROT_WRITE,
            ),
            Access::ReadOnly => (libc::O_RDONLY, libc::PROT_READ),
        };
        // SAFETY: shm_open with a NUL-terminated name; glibc opens it O_NOFOLLOW | O_CLOEXEC.
        let fd = unsafe { libc::shm_open(c_name.as_ptr(), flags, 0o600) };
        if fd < 0 {
            let errno = last_errno();
            return Err(if errno == libc::ENOENT {
                SegmentOpenError::Missing
            } else {
                SegmentOpenError::Os(errno)
            });
        }
        let mapped = map(fd, len, access, prot);
        // SAFETY: our descriptor; the mapping (if any) outlives it.
        unsafe { libc::close(fd) };
        mapped.map(|ptr| Segment { ptr, len })
    }

    /// The start of the mapping (page-aligned).
    pub fn as_ptr(&self) -> *const u8 {
        self.ptr as *const u8
    }
}

impl Drop for Segment {
    fn drop(&mut self) {
        // SAFETY: the mapping made in `map`, unmapped once.
        unsafe { libc::munmap(self.ptr, self.len) };
    }
}

/// Checks that `fd` is ours and owner-only, sizes it (the writer) or checks its size (a
/// reader), and maps it shared.
fn map(
    fd: libc::c_int,
    len: usize,
    access: Access,
    prot: libc::c_int,
) -> Result<*mut libc::c_void, SegmentOpenError> {
    // SAFETY: fstat into a zeroed struct on a valid descriptor.
    let mut st: libc::stat = unsafe { std::mem::zeroed() };
    if unsafe { libc::fstat(fd, &mut st) } != 0 {
        return Err(SegmentOpenError::Os(last_errno()));
    }
    if st.st_uid != uid() || st.st_mode & 0o077 != 0 {
        return Err(SegmentOpenError::NotOwnerOnly {
            uid: st.st_uid,
            mode: st.st_mode & 0o777,
        });
    }
    if (st.st_size as usize) < len {
        match access {
            // A reader never grows it (and a mapping past its end would fault on access).
            Access::ReadOnly => {
                return Err(SegmentOpenError::TooShort {
                    len: st.st_size as u64,
                });
            }
            // SAFETY: a valid descriptor; growing a segment is harmless (zero-filled).
            Access::CreateReadWrite => {
                if unsafe { libc::ftruncate(fd, len as libc::off_t) } != 0 {
                    return Err(SegmentOpenError::Os(last_errno()));
                }
            }
        }
    }
    // SAFETY: a fresh shared mapping of `len` bytes of a segment at least that long.
    let p = unsafe { libc::mmap(std::ptr::null_mut(), len, prot, libc::MAP_SHARED, fd, 0) };
    if p == libc::MAP_FAILED {
        return Err(SegmentOpenError::Os(last_errno()));
    }
    Ok(p)
}
