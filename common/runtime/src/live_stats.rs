//! A process's live figures, for `uav-stack top`: a fixed `#[repr(C)]` record in a small
//! owner-only shared-memory segment of the run (`/dev/shm/uav.<uid>.<run>.live_<process>`, so
//! [`crate::run_root::teardown`] removes it with the rest of the run), written by the process
//! and read by anyone of the user's through a **read-only** mapping ([`LiveReader`]:
//! `O_RDONLY`, `PROT_READ`), so that a reader can never change what a loop sees or does.
//!
//! # What is in it, and who writes it
//!
//! * [`Identity`] (pid, instance, configured rate, mode), written once when the process
//!   installs its segment ([`install`]), before its loop starts;
//! * [`Figures`] of the last statistics interval (rate, wake-up lateness p50/p99, deadline
//!   misses, input ages), written by the loop's **writer thread** once per interval
//!   ([`publish`]), from the histograms the loop handed it anyway: the loop itself does
//!   nothing more;
//! * three state words the loop sets with one atomic store each when its state changes (no
//!   allocation, no lock, no syscall): a state code ([`set_state`], the process's failsafe),
//!   a mask of stale inputs ([`set_input_stale`]) and a flight code ([`set_flight`]). What the
//!   codes mean is the caller's (`uav_services::events`).
//!
//! # Consistent reads: a seqlock
//!
//! The identity and the figures are many words; a reader must not see half of an update. The
//! one writer makes the sequence word odd, stores the words, and makes it even again; a reader
//! reads the sequence, the words, the sequence again, and keeps the copy only when both reads
//! are the same even number, else retries ([`LiveReader::read`], a bounded number of times:
//! a writer killed in the middle of an update leaves the sequence odd, which reads as
//! [`LiveReadError::Busy`] until the restarted process writes again). Every word is an
//! `AtomicU64`, so no access is a data race, and atomic loads of at most 8 bytes from a
//! read-only mapping are allowed (the standard library's "atomic accesses to read-only
//! memory"). The three state words are single words outside the seqlock: each is consistent
//! by itself, and their writer (the loop) is not the figures' (the writer thread).

use std::sync::atomic::{AtomicPtr, AtomicU64, Ordering, fence};
use std::time::Duration;

use crate::run_root::run_prefix;
use crate::shm::{Access, Segment, SegmentOpenError};

/// Inputs whose ages the record holds, at most.
pub const MAX_INPUTS: usize = 4;
/// Bytes of an input's name (longer names are cut).
pub const NAME_BYTES: usize = 16;

/// `"uavlive"` and the layout's version: a segment of another layout is not read.
const MAGIC: u64 = 0x7561_766c_6976_6500 | 1;

/// The shared-memory name of `process`'s live figures in run `run_id` (for `shm_open`: with
/// the leading `/`).
pub fn shm_name(run_id: &str, process: &str) -> String {
    format!("/{}live_{process}", run_prefix(run_id))
}

/// Who writes the record: set once per start of the process.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Identity {
    pub pid: u64,
    /// Which start of the process this is (`--instance`: 0, then one more per restart).
    pub instance: u64,
    /// The configured rate of its loop (Hz; the physics rate for the plant).
    pub rate_hz: u64,
    /// 1 in lockstep (no wall-clock rate: the loop runs as fast as its inputs come), else 0.
    pub lockstep: u64,
    /// `CLOCK_MONOTONIC` time of the start (ns).
    pub started_ns: u64,
    /// How often the figures are brought up to date (`[realtime] stats_interval_ms`, ns).
    pub interval_ns: u64,
}

/// The age of one input over the last interval (publish time of an output minus the sample
/// time of the input it used, ns).
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct InputAge {
    /// The input's name, NUL-padded ([`InputAge::name`]).
    pub name: [u8; NAME_BYTES],
    /// Ages recorded in the interval.
    pub samples: u64,
    pub p50_ns: u64,
    pub p99_ns: u64,
    pub max_ns: u64,
}

impl InputAge {
    /// An entry for input `name` (cut to [`NAME_BYTES`] at a character boundary).
    pub fn named(name: &str) -> InputAge {
        let mut a = InputAge::default();
        let mut end = name.len().min(NAME_BYTES);
        while !name.is_char_boundary(end) {
            end -= 1;
        }
        a.name[..end].copy_from_slice(&name.as_bytes()[..end]);
        a
    }

    /// The input's name.
    pub fn name(&self) -> &str {
        let end = self.name.iter().position(|b| *b == 0).unwrap_or(NAME_BYTES);
        std::str::from_utf8(&self.name[..end]).unwrap_or("?")
    }
}

/// What the loop did over its last statistics interval `[start_ns, end_ns)`
/// (`CLOCK_MONOTONIC`), and its totals at the end of it. All zero before the first interval.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Figures {
    pub start_ns: u64,
    /// The end of the interval: when the figures were last brought up to date (0: never).
    pub end_ns: u64,
    /// Cycles (lockstep: steps) since the start, and in the interval.
    pub cycles: u64,
    pub interval_cycles: u64,
    /// Outputs published since the start.
    pub published: u64,
    /// Releases skipped after overruns since the start.
    pub skipped: u64,
    /// Deadline misses (responses over the deadline plus skipped releases) since the start,
    /// and in the interval.
    pub misses: u64,
    pub interval_misses: u64,
    /// Wake-up lateness (start minus release) in the interval: samples, p50, p99, max (ns).
    pub wakeup_samples: u64,
    pub wakeup_p50_ns: u64,
    pub wakeup_p99_ns: u64,
    pub wakeup_max_ns: u64,
    /// Entries of `input` in use.
    pub inputs: u64,
    pub input: [InputAge; MAX_INPUTS],
}

impl Figures {
    /// Cycles per second over the interval (0 before the first one).
    pub fn rate_hz(&self) -> f64 {
        let span = self.end_ns.saturating_sub(self.start_ns);
        if span == 0 {
            0.0
        } else {
            self.interval_cycles as f64 * 1e9 / span as f64
        }
    }

    /// The input ages in use.
    pub fn input_ages(&self) -> &[InputAge] {
        &self.input[..(self.inputs as usize).min(MAX_INPUTS)]
    }
}

/// Types made of `u64` words only, with no padding, for which every bit pattern is a value.
///
/// # Safety
///
/// `Self` is `#[repr(C)]`, 8-aligned, a whole number of `u64` words long, without padding, and
/// every bit pattern of its bytes is a valid value.
unsafe trait Words: Copy + Default {
    const N: usize = std::mem::size_of::<Self>() / 8;
}
// SAFETY: six u64 fields.
unsafe impl Words for Identity {}
// SAFETY: u64 fields and `InputAge`s (16 bytes of u8 then four u64: no padding either).
unsafe impl Words for Figures {}

const _: () = {
    assert!(std::mem::size_of::<Identity>() == 6 * 8);
    assert!(std::mem::size_of::<InputAge>() == NAME_BYTES + 4 * 8);
    assert!(std::mem::size_of::<Figures>() == 13 * 8 + MAX_INPUTS * (NAME_BYTES + 4 * 8));
    assert!(std::mem::align_of::<Figures>() == 8 && std::mem::align_of::<Identity>() == 8);
};

const ID_WORDS: usize = std::mem::size_of::<Identity>() / 8;
const FIGURE_WORDS: usize = std::mem::size_of::<Figures>() / 8;

/// The segment's layout.
#[repr(C)]
struct Shared {
    /// [`MAGIC`] once the first identity has been written.
    magic: AtomicU64,
    /// The seqlock's sequence: odd while an update of `identity` or `figures` is under way.
    seq: AtomicU64,
    state: AtomicU64,
    stale_inputs: AtomicU64,
    flight: AtomicU64,
    identity: [AtomicU64; ID_WORDS],
    figures: [AtomicU64; FIGURE_WORDS],
}

const SIZE: usize = std::mem::size_of::<Shared>();

fn store<T: Words>(dst: &[AtomicU64], v: &T) {
    // SAFETY: `Words`: `T` is `T::N` initialised u64 words.
    let src = unsafe { std::slice::from_raw_parts(v as *const T as *const u64, T::N) };
    for (d, s) in dst.iter().zip(src) {
        d.store(*s, Ordering::Relaxed);
    }
}

fn load<T: Words>(src: &[AtomicU64]) -> T {
    let mut v = T::default();
    // SAFETY: `Words`: any u64 words are a `T`.
    let dst = unsafe { std::slice::from_raw_parts_mut(&mut v as *mut T as *mut u64, T::N) };
    for (d, s) in dst.iter_mut().zip(src) {
        *d = s.load(Ordering::Relaxed);
    }
    v
}

/// The writer's side: the process's own segment, mapped read-write.
pub struct LiveStats {
    segment: Segment,
}

impl LiveStats {
    /// Opens `process`'s segment of run `run_id`, creating it (owner-only, zeroed) if it does
    /// not exist (a restarted process opens its predecessor's). A segment that is not ours or
    /// that others may open is refused.
    pub fn open_or_create(run_id: &str, process: &str) -> Result<LiveStats, SegmentOpenError> {
        let segment = Segment::open(&shm_name(run_id, process), SIZE, Access::CreateReadWrite)?;
        Ok(LiveStats { segment })
    }

    fn shared(&self) -> &Shared {
        // SAFETY: a live mapping of `SIZE` bytes, page-aligned, accessed through atomics only.
        unsafe { &*(self.segment.as_ptr() as *const Shared) }
    }

    /// One update of the seqlocked words; one writer at a time (see [`install`]).
    fn update(&self, write: impl FnOnce(&Shared)) {
        let s = self.shared();
        // Odd, whatever a predecessor killed in the middle of an update left.
        let odd = (s.seq.load(Ordering::Relaxed) + 1) | 1;
        s.seq.store(odd, Ordering::Relaxed);
        fence(Ordering::Release);
        write(s);
        s.seq.store(odd + 1, Ordering::Release);
    }

    /// A new start of the process: its identity, no figures yet, every state word 0.
    pub fn begin(&self, identity: &Identity) {
        let s = self.shared();
        s.state.store(0, Ordering::Relaxed);
        s.stale_inputs.store(0, Ordering::Relaxed);
        s.flight.store(0, Ordering::Relaxed);
        self.update(|s| {
            store(&s.identity, identity);
            store(&s.figures, &Figures::default());
        });
        s.magic.store(MAGIC, Ordering::Release);
    }

    /// The figures of the interval that just ended.
    pub fn publish(&self, figures: &Figures) {
        self.update(|s| store(&s.figures, figures));
    }

    pub fn set_state(&self, code: u32) {
        self.shared()
            .state
            .store(u64::from(code), Ordering::Release);
    }

    /// Marks input `bit` (0 to 63) stale or fresh again.
    pub fn set_input_stale(&self, bit: u32, stale: bool) {
        let (mask, w) = (1u64 << (bit % 64), &self.shared().stale_inputs);
        if stale {
            w.fetch_or(mask, Ordering::Release);
        } else {
            w.fetch_and(!mask, Ordering::Release);
        }
    }

    pub fn set_flight(&self, code: u32) {
        self.shared()
            .flight
            .store(u64::from(code), Ordering::Release);
    }
}

/// One consistent read of a process's record.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct LiveRecord {
    pub identity: Identity,
    pub figures: Figures,
    /// The state code the process set last (0 after its start).
    pub state: u32,
    /// Its stale inputs, one bit each.
    pub stale_inputs: u64,
    /// The flight code it set last (0 after its start).
    pub flight: u32,
}

/// Why a record could not be read.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LiveReadError {
    /// The process has not written its identity yet (it is starting).
    NotWritten,
    /// A segment of another layout (another build of uav-rt).
    Incompatible,
    /// An update stayed under way through every retry: the writer was preempted for long, or
    /// killed in the middle of it (its next start writes again).
    Busy,
}

impl std::fmt::Display for LiveReadError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            LiveReadError::NotWritten => "not written yet",
            LiveReadError::Incompatible => "written by another build (another layout)",
            LiveReadError::Busy => "an update is under way",
        })
    }
}

/// A reader's side: another process's segment, mapped read-only.
pub struct LiveReader {
    segment: Segment,
}

/// Tries of [`LiveReader::read`] before it gives up, and the pause between two.
const READ_TRIES: u32 = 200;
const READ_PAUSE: Duration = Duration::from_micros(50);

impl LiveReader {
    /// Maps `process`'s segment of run `run_id` read-only (`O_RDONLY`, `PROT_READ`): nothing a
    /// reader does can reach the writer. [`SegmentOpenError::Missing`] or
    /// [`SegmentOpenError::TooShort`] while the process has not created it yet.
    pub fn open(run_id: &str, process: &str) -> Result<LiveReader, SegmentOpenError> {
        let segment = Segment::open(&shm_name(run_id, process), SIZE, Access::ReadOnly)?;
        Ok(LiveReader { segment })
    }

    fn shared(&self) -> &Shared {
        // SAFETY: a live read-only mapping of `SIZE` bytes, page-aligned, only loaded from.
        unsafe { &*(self.segment.as_ptr() as *const Shared) }
    }

    /// A consistent copy of the record (see the module documentation): retried while an update
    /// is under way, [`LiveReadError::Busy`] after [`READ_TRIES`] tries (about 10 ms).
    pub fn read(&self) -> Result<LiveRecord, LiveReadError> {
        let s = self.shared();
        match s.magic.load(Ordering::Acquire) {
            0 => return Err(LiveReadError::NotWritten),
            MAGIC => {}
            _ => return Err(LiveReadError::Incompatible),
        }
        for attempt in 0..READ_TRIES {
            let before = s.seq.load(Ordering::Acquire);
            if before.is_multiple_of(2) {
                let identity: Identity = load(&s.identity);
                let figures: Figures = load(&s.figures);
                fence(Ordering::Acquire);
                if s.seq.load(Ordering::Relaxed) == before {
                    return Ok(LiveRecord {
                        identity,
                        figures,
                        state: s.state.load(Ordering::Acquire) as u32,
                        stale_inputs: s.stale_inputs.load(Ordering::Acquire),
                        flight: s.flight.load(Ordering::Acquire) as u32,
                    });
                }
            }
            if attempt < 10 {
                std::hint::spin_loop();
            } else {
                std::thread::sleep(READ_PAUSE);
            }
        }
        Err(LiveReadError::Busy)
    }
}

/// This process's segment, once installed (a leaked [`LiveStats`], alive for the process).
static OWN: AtomicPtr<LiveStats> = AtomicPtr::new(std::ptr::null_mut());

/// Makes `live` this process's segment for [`publish`] and the state setters, and writes the
/// start's `identity`. Call it once, at start-up, before the loop and its writer thread start
/// (so that the identity's update and the writer thread's never overlap); a second call
/// replaces the first (the first stays mapped).
pub fn install(live: LiveStats, identity: &Identity) {
    live.begin(identity);
    OWN.store(Box::into_raw(Box::new(live)), Ordering::Release);
}

fn own() -> Option<&'static LiveStats> {
    // SAFETY: the pointer is null or a leaked Box that is never freed.
    unsafe { OWN.load(Ordering::Acquire).as_ref() }
}

/// Publishes the figures of the interval that ended (nothing if no segment is installed).
/// From the one thread that writes the figures (the loop's writer thread).
pub fn publish(figures: &Figures) {
    if let Some(l) = own() {
        l.publish(figures);
    }
}

/// Sets this process's state code: one atomic store (nothing if no segment is installed).
#[inline]
pub fn set_state(code: u32) {
    if let Some(l) = own() {
        l.set_state(code);
    }
}

/// Marks input `bit` of this process stale or fresh: one atomic operation.
#[inline]
pub fn set_input_stale(bit: u32, stale: bool) {
    if let Some(l) = own() {
        l.set_input_stale(bit, stale);
    }
}

/// Sets this process's flight code: one atomic store.
#[inline]
pub fn set_flight(code: u32) {
    if let Some(l) = own() {
        l.set_flight(code);
    }
}

#[cfg(test)]
mod tests {
    use std::os::unix::fs::PermissionsExt;
    use std::sync::Arc;
    use std::sync::atomic::AtomicBool;

    use super::*;
    use crate::run_root::teardown;

    /// Figures whose every word follows from `k`, so that a torn copy shows.
    fn figures(k: u64) -> Figures {
        let mut f = Figures {
            start_ns: k,
            end_ns: k + 1_000,
            cycles: 10 * k,
            interval_cycles: k % 977,
            published: 10 * k + 1,
            skipped: k / 3,
            misses: k / 2,
            interval_misses: k % 7,
            wakeup_samples: k + 5,
            wakeup_p50_ns: k + 50,
            wakeup_p99_ns: k + 99,
            wakeup_max_ns: k + 100,
            inputs: 2,
            ..Figures::default()
        };
        for (i, name) in ["imu", "setpoint"].into_iter().enumerate() {
            f.input[i] = InputAge {
                samples: k + i as u64,
                p50_ns: 2 * k + i as u64,
                p99_ns: 3 * k + i as u64,
                max_ns: 4 * k + i as u64,
                ..InputAge::named(name)
            };
        }
        f
    }

    #[test]
    fn records_read_while_written_are_whole_and_the_segment_is_read_only_owner_only_and_torn_down()
    {
        let run = format!("ls{}", std::process::id() % 100_000);
        teardown(&run);
        // No segment yet: a reader says so and creates nothing.
        assert_eq!(
            LiveReader::open(&run, "attitude").err(),
            Some(SegmentOpenError::Missing)
        );
        let writer = Arc::new(LiveStats::open_or_create(&run, "attitude").unwrap());
        let reader = LiveReader::open(&run, "attitude").unwrap();
        assert_eq!(reader.read(), Err(LiveReadError::NotWritten));
        let id = Identity {
            pid: 42,
            instance: 3,
            rate_hz: 1000,
            lockstep: 0,
            started_ns: 7,
            interval_ns: 1_000_000_000,
        };
        writer.begin(&id);
        let first = reader.read().unwrap();
        assert_eq!((first.identity, first.figures), (id, Figures::default()));
        assert_eq!((first.state, first.stale_inputs, first.flight), (0, 0, 0));

        // One writer thread publishing as fast as it can, one reader reading meanwhile.
        let done = Arc::new(AtomicBool::new(false));
        let w = {
            let (writer, done) = (writer.clone(), done.clone());
            std::thread::spawn(move || {
                let mut k = 1;
                while !done.load(Ordering::Relaxed) || k < 10_000 {
                    writer.publish(&figures(k));
                    k += 1;
                }
                k - 1
            })
        };
        let (mut reads, mut last) = (0u64, 0u64);
        while reads < 20_000 {
            match reader.read() {
                Ok(r) => {
                    let k = r.figures.start_ns;
                    if k > 0 {
                        assert_eq!(r.figures, figures(k), "a torn record at k = {k}");
                    }
                    assert!(k >= last, "went back from {last} to {k}");
                    assert_eq!(r.identity, id);
                    (last, reads) = (k, reads + 1);
                }
                // A long preemption of the writer in an update: acceptable, not a torn read.
                Err(LiveReadError::Busy) => {}
                Err(e) => panic!("{e}"),
            }
        }
        done.store(true, Ordering::Relaxed);
        let written = w.join().unwrap();
        let r = reader.read().unwrap();
        assert_eq!(r.figures, figures(written));
        assert_eq!(r.figures.input_ages()[1].name(), "setpoint");

        // The state words, each by itself.
        writer.set_state(2);
        writer.set_input_stale(2, true);
        writer.set_input_stale(0, true);
        writer.set_input_stale(0, false);
        writer.set_flight(1);
        let r = reader.read().unwrap();
        assert_eq!((r.state, r.stale_inputs, r.flight), (2, 0b100, 1));

        // A writer killed in the middle of an update: busy, not torn; its successor's start
        // clears it and the state words.
        let odd = writer.shared().seq.load(Ordering::Relaxed) + 1;
        writer.shared().seq.store(odd, Ordering::Relaxed);
        assert_eq!(reader.read(), Err(LiveReadError::Busy));
        let again = Identity { instance: 4, ..id };
        LiveStats::open_or_create(&run, "attitude")
            .unwrap()
            .begin(&again);
        let r = reader.read().unwrap();
        assert_eq!((r.identity, r.figures), (again, Figures::default()));
        assert_eq!((r.state, r.stale_inputs, r.flight), (0, 0, 0));

        // The reader's mapping is read-only and shared ("r--s" in /proc/self/maps).
        let maps = std::fs::read_to_string("/proc/self/maps").unwrap();
        let name = shm_name(&run, "attitude");
        let perms: Vec<&str> = maps
            .lines()
            .filter(|l| l.ends_with(&name))
            .filter_map(|l| l.split_whitespace().nth(1))
            .collect();
        assert!(perms.contains(&"r--s"), "{perms:?}");
        assert!(perms.contains(&"rw-s"), "{perms:?}");

        // Owner-only, and one others may open is refused to writers and readers alike.
        let path = format!("/dev/shm{name}");
        let mode = std::fs::metadata(&path).unwrap().permissions().mode();
        assert_eq!(mode & 0o077, 0, "{path}: {mode:o}");
        std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o644)).unwrap();
        assert!(matches!(
            LiveReader::open(&run, "attitude").err(),
            Some(SegmentOpenError::NotOwnerOnly { mode: 0o644, .. })
        ));
        assert!(matches!(
            LiveStats::open_or_create(&run, "attitude").err(),
            Some(SegmentOpenError::NotOwnerOnly { .. })
        ));
        drop((writer, reader));
        assert!(teardown(&run) >= 1);
        assert!(!std::path::Path::new(&path).exists());
    }

    #[test]
    fn a_segment_its_writer_has_not_sized_yet_is_not_mapped_by_a_reader() {
        let run = format!("lz{}", std::process::id() % 100_000);
        teardown(&run);
        let name = shm_name(&run, "plant");
        let c = std::ffi::CString::new(name.clone()).unwrap();
        // SAFETY: shm_open with a NUL-terminated name; the descriptor is closed at once.
        let fd = unsafe { libc::shm_open(c.as_ptr(), libc::O_CREAT | libc::O_RDWR, 0o600) };
        assert!(fd >= 0);
        unsafe { libc::close(fd) };
        assert_eq!(
            LiveReader::open(&run, "plant").err(),
            Some(SegmentOpenError::TooShort { len: 0 })
        );
        // still zero bytes: the reader grew nothing
        assert_eq!(
            std::fs::metadata(format!("/dev/shm{name}")).unwrap().len(),
            0
        );
        teardown(&run);
    }

    #[test]
    fn input_names_are_cut_to_their_bytes_at_a_character_boundary() {
        assert_eq!(InputAge::named("camera").name(), "camera");
        assert_eq!(
            InputAge::named("a_very_long_input_name").name(),
            "a_very_long_inpu"
        );
        assert_eq!(InputAge::named("ééééééééé").name(), "éééééééé");
    }
}
