//! [`StateStore`]: one value in an iceoryx2 blackboard that a restarted process resumes from.

use core::fmt;

use iceoryx2::port::reader::{EntryHandle, Reader};
use iceoryx2::port::writer::{EntryHandleMut, Writer};
use iceoryx2::prelude::{ZeroCopySend, ipc};
use iceoryx2::service::builder::blackboard::{BlackboardCreateError, BlackboardOpenError};
use iceoryx2::service::port_factory::blackboard::PortFactory as BlackboardFactory;

#[cfg(doc)]
use super::cleanup_dead_nodes;
use super::{Ipc, IpcError, OPEN_ATTEMPTS, OPEN_RETRY_PAUSE, service_name};

/// Writer slots of a [`StateStore`] (see there): the store survives this many writer deaths
/// minus one.
pub const STATE_SLOTS: u64 = 16;
const STATE_MAX_READERS: usize = 8;
const STATE_MAX_NODES: usize = 16;

/// A value and the store-wide write counter at which it was written.
#[derive(Debug, Clone, Copy)]
#[repr(C)]
struct Stamped<V> {
    seq: u64,
    value: V,
}

// SAFETY: `Stamped` is `repr(C)` and holds only a `u64` and a `V` that is itself
// `ZeroCopySend`. Its type name is the Rust one (`uav_runtime::ipc::Stamped<V>`), the same in
// every process since all link this crate.
unsafe impl<V: ZeroCopySend> ZeroCopySend for Stamped<V> {}

/// One `Copy` value kept in shared memory under a name, for a process to resume from after a
/// restart, built on an iceoryx2 blackboard service. Reads and writes are lock-free.
///
/// **Lifetime.** A blackboard, like every iceoryx2 service, lives as long as some node has it
/// open. When the only process using it dies and its node is cleaned up, the service and its
/// value are removed, so a restarted process finds no store and starts from `initial`. For a
/// bumpless restart the supervisor therefore opens the store too (as a reader) and keeps it
/// open for the run; then a value written by a process that was SIGKILLed is read back by its
/// successor (tested). The store does not say whether its value is fresh: put a time stamp in
/// `V` if the reader must decide.
///
/// **Writer slots.** In iceoryx2 0.10 a blackboard entry admits one writer handle, and the
/// handle of a SIGKILLed writer is *never released*: cleaning up the dead node frees its writer
/// port but the entry stays claimed (`HandleAlreadyExists`), so a restarted process could read
/// but never write again. The store therefore holds [`STATE_SLOTS`] entries (keys
/// `0..STATE_SLOTS`) of `(seq, V)`: a writer claims the first free entry and stamps each write
/// with a counter above every stamp in the store; `read` returns the value with the highest
/// stamp. Each writer death leaks one entry, so a run survives `STATE_SLOTS - 1` of them; then
/// `write` fails with a clear [`IpcError::Port`].
///
/// One writer at a time (iceoryx2 allows one writer port per blackboard): the writer is created
/// on the first `write` and fails while another live process holds it (a dead writer's port is
/// released by [`cleanup_dead_nodes`], which creating a node also does).
pub struct StateStore<V: fmt::Debug + Copy + ZeroCopySend + 'static> {
    name: String,
    factory: BlackboardFactory<ipc::Service, u64>,
    entries: Vec<EntryHandle<ipc::Service, u64, Stamped<V>>>,
    _reader: Reader<ipc::Service, u64>,
    writer: Option<StoreWriter<V>>,
    created: bool,
}

struct StoreWriter<V: fmt::Debug + Copy + ZeroCopySend + 'static> {
    // field order = drop order: the entry handle before its port
    entry: EntryHandleMut<ipc::Service, u64, Stamped<V>>,
    _port: Writer<ipc::Service, u64>,
    seq: u64,
}

impl<V: fmt::Debug + Copy + ZeroCopySend + 'static> StateStore<V> {
    /// Opens the store `name`, or creates it holding `initial` if it does not exist.
    pub fn open_or_create(ipc: &Ipc, name: &str, initial: V) -> Result<Self, IpcError> {
        let sname = service_name(name)?;
        let unavailable = |detail: String| IpcError::ServiceUnavailable {
            service: name.to_string(),
            detail,
        };
        let mut last = String::new();
        let mut opened = None;
        for _ in 0..OPEN_ATTEMPTS {
            match ipc
                .node
                .service_builder(&sname)
                .blackboard_opener::<u64>()
                .max_readers(STATE_MAX_READERS)
                .max_nodes(STATE_MAX_NODES)
                .open()
            {
                Ok(f) => {
                    opened = Some((f, false));
                    break;
                }
                Err(BlackboardOpenError::DoesNotExist) => {}
                Err(
                    e @ (BlackboardOpenError::IsMarkedForDestruction
                    | BlackboardOpenError::ServiceInCorruptedState
                    | BlackboardOpenError::HangsInCreation),
                ) => {
                    last = format!("{e:?}");
                    ipc.node.try_cleanup_dead_nodes();
                    std::thread::sleep(OPEN_RETRY_PAUSE);
                    continue;
                }
                Err(
                    e @ (BlackboardOpenError::IncompatibleKeys
                    | BlackboardOpenError::IncompatibleAttributes
                    | BlackboardOpenError::IncompatibleMessagingPattern
                    | BlackboardOpenError::DoesNotSupportRequestedAmountOfReaders
                    | BlackboardOpenError::DoesNotSupportRequestedAmountOfNodes),
                ) => {
                    return Err(IpcError::Incompatible {
                        service: name.to_string(),
                        detail: format!("blackboard {e:?}"),
                    });
                }
                Err(e) => return Err(unavailable(format!("{e:?}"))),
            }
            let mut creator = ipc
                .node
                .service_builder(&sname)
                .blackboard_creator::<u64>()
                .max_readers(STATE_MAX_READERS)
                .max_nodes(STATE_MAX_NODES);
            for k in 0..STATE_SLOTS {
                creator = creator.add::<Stamped<V>>(
                    k,
                    Stamped {
                        seq: 0,
                        value: initial,
                    },
                );
            }
            match creator.create() {
                Ok(f) => {
                    opened = Some((f, true));
                    break;
                }
                Err(
                    e @ (BlackboardCreateError::AlreadyExists
                    | BlackboardCreateError::IsBeingCreatedByAnotherInstance
                    | BlackboardCreateError::ServiceInCorruptedState
                    | BlackboardCreateError::HangsInCreation),
                ) => {
                    last = format!("{e:?}");
                    std::thread::sleep(OPEN_RETRY_PAUSE);
                }
                Err(e) => return Err(unavailable(format!("{e:?}"))),
            }
        }
        let Some((factory, created)) = opened else {
            return Err(unavailable(format!(
                "still failing after {OPEN_ATTEMPTS} attempts: {last}"
            )));
        };
        let reader = factory
            .reader_builder()
            .create()
            .map_err(|e| IpcError::Port {
                service: name.to_string(),
                detail: format!("reader: {e:?}"),
            })?;
        let mut entries = Vec::with_capacity(STATE_SLOTS as usize);
        for k in 0..STATE_SLOTS {
            entries.push(
                reader
                    .entry::<Stamped<V>>(&k)
                    .map_err(|e| IpcError::Incompatible {
                        service: name.to_string(),
                        detail: format!(
                            "its value type name, size or alignment differ from ours ({e:?})"
                        ),
                    })?,
            );
        }
        Ok(StateStore {
            name: name.to_string(),
            factory,
            entries,
            _reader: reader,
            writer: None,
            created,
        })
    }

    /// True if this call created the store (so it holds `initial`), false if it already existed.
    pub fn created(&self) -> bool {
        self.created
    }

    fn newest(&self) -> Stamped<V> {
        let mut best = *self.entries[0].get();
        for e in &self.entries[1..] {
            let v = *e.get();
            if v.seq > best.seq {
                best = v;
            }
        }
        best
    }

    /// The most recently written value (or `initial` if none was written).
    pub fn read(&self) -> V {
        self.newest().value
    }

    /// Replaces the value. The first call claims the store's writer port and a free slot.
    pub fn write(&mut self, v: V) -> Result<(), IpcError> {
        if self.writer.is_none() {
            let port_err = |d: String| IpcError::Port {
                service: self.name.clone(),
                detail: d,
            };
            let port = self
                .factory
                .writer_builder()
                .create()
                .map_err(|e| port_err(format!("writer: {e:?}")))?;
            let entry = (0..STATE_SLOTS)
                .find_map(|k| port.entry::<Stamped<V>>(&k).ok())
                .ok_or_else(|| {
                    port_err(format!(
                        "all {STATE_SLOTS} writer slots are held by live or dead writers"
                    ))
                })?;
            let seq = self.newest().seq;
            self.writer = Some(StoreWriter {
                entry,
                _port: port,
                seq,
            });
        }
        if let Some(w) = &mut self.writer {
            w.seq += 1;
            w.entry.update_with_copy(Stamped {
                seq: w.seq,
                value: v,
            });
        }
        Ok(())
    }
}
