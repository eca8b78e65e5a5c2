//! The typed ports of a topic: a [`Publisher`] that stamps and notifies, a [`Subscriber`] that
//! copies samples out and releases them at once, a [`Listener`] for wake-ups.

use core::fmt;
use core::marker::PhantomData;
use core::time::Duration;

use iceoryx2::port::listener::{Listener as IoxListener, ListenerWaitError};
use iceoryx2::port::notifier::Notifier as IoxNotifier;
use iceoryx2::port::publisher::Publisher as IoxPublisher;
use iceoryx2::port::subscriber::Subscriber as IoxSubscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::ipc;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;
use uav_msgs::{Header, Message, Topic};

use super::IpcError;
use crate::clock;

/// A typed publisher: stamps `header.seq` (from 0), `header.publish_ns` and `header.instance`,
/// publishes, and notifies if made with [`Wakeup::Notify`].
pub struct Publisher<T: Topic> {
    pub(super) port: IoxPublisher<ipc::Service, T::Msg, ()>,
    pub(super) notifier: Option<IoxNotifier<ipc::Service>>,
    pub(super) seq: u64,
    /// The start of the process that publishes ([`Publisher::of_instance`]; 0 by default).
    pub(super) instance: u64,
    pub(super) _topic: PhantomData<T>,
}

impl<T: Topic> Publisher<T> {
    /// Sets `seq`, `publish_ns` (now) and `instance` in `msg`'s header, sends it to every subscriber
    /// (overwriting the oldest queued sample of a full subscriber), then notifies. Returns the
    /// header as sent. Does not allocate.
    pub fn send(&mut self, mut msg: T::Msg) -> Result<Header, IpcError> {
        let sample = self.port.loan_uninit().map_err(|e| IpcError::Send {
            service: T::NAME.to_string(),
            detail: format!("loan: {e:?}"),
        })?;
        let h = msg.header_mut();
        h.seq = self.seq;
        h.publish_ns = clock::now_ns();
        h.instance = self.instance;
        let header = *h;
        sample
            .write_payload(msg)
            .send()
            .map_err(|e| IpcError::Send {
                service: T::NAME.to_string(),
                detail: format!("{e:?}"),
            })?;
        self.seq += 1;
        if let Some(n) = &self.notifier {
            n.notify().map_err(|e| IpcError::Send {
                service: T::NAME.to_string(),
                detail: format!("notify: {e:?}"),
            })?;
        }
        Ok(header)
    }

    /// Connects subscribers that appeared since the last send and hands them the history
    /// (the last sample on control topics). iceoryx2 does this only inside `send`, so a
    /// subscriber created after the publisher's last send gets nothing until the next send or
    /// this call: a producer that stops sending while it waits for an answer (lockstep) must
    /// call this while waiting, or a restarted consumer never sees the sample it must answer.
    pub fn update_connections(&self) -> Result<(), IpcError> {
        self.port.update_connections().map_err(|e| IpcError::Send {
            service: T::NAME.to_string(),
            detail: format!("update connections: {e:?}"),
        })
    }

    /// Stamps `instance` (the process's `--instance`: which start it is) in every header sent.
    pub fn of_instance(mut self, instance: u32) -> Self {
        self.instance = u64::from(instance);
        self
    }

    /// Sequence number the next message will carry.
    pub fn next_seq(&self) -> u64 {
        self.seq
    }

    /// Whether `send` also notifies.
    pub fn notifies(&self) -> bool {
        self.notifier.is_some()
    }
}

/// A typed subscriber; samples are copied out and released at once.
pub struct Subscriber<T: Topic> {
    pub(super) port: IoxSubscriber<ipc::Service, T::Msg, ()>,
    /// The topic's service, for [`Subscriber::publisher_nodes`].
    pub(super) factory: PubSubFactory<ipc::Service, T::Msg, ()>,
    pub(super) _topic: PhantomData<T>,
}

impl<T: Topic> Subscriber<T> {
    fn receive_err(e: impl fmt::Debug) -> IpcError {
        IpcError::Receive {
            service: T::NAME.to_string(),
            detail: format!("{e:?}"),
        }
    }

    /// Drains everything queued and returns the newest sample, or `None` if nothing new arrived
    /// since the last call (latest-value-wins).
    pub fn latest(&mut self) -> Result<Option<T::Msg>, IpcError> {
        let mut newest = None;
        while let Some(s) = self.port.receive().map_err(Self::receive_err)? {
            newest = Some(*s.payload());
        }
        Ok(newest)
    }

    /// The oldest unread sample, or `None` if none is queued (for the recorder, which must see
    /// every sample in order).
    // Not an Iterator: it is fallible and `None` means "nothing yet", not "finished".
    #[allow(clippy::should_implement_trait)]
    pub fn next(&mut self) -> Result<Option<T::Msg>, IpcError> {
        Ok(self
            .port
            .receive()
            .map_err(Self::receive_err)?
            .map(|s| *s.payload()))
    }

    /// [`Subscriber::next`] with the id of the publisher port that sent the sample (unique in
    /// the system, new for every publisher, so a restarted process's is another one): the
    /// recorder counts sequence gaps per publisher, so that a second publisher on the topic
    /// fakes none.
    pub fn next_with_origin(&mut self) -> Result<Option<(T::Msg, u128)>, IpcError> {
        Ok(self
            .port
            .receive()
            .map_err(Self::receive_err)?
            .map(|s| (*s.payload(), s.header().publisher_id().value())))
    }

    /// Hands every queued sample, oldest first, to `f`; returns how many (a consumer checks
    /// each and keeps the newest valid one).
    pub fn drain_each(&mut self, mut f: impl FnMut(T::Msg)) -> Result<usize, IpcError> {
        let mut n = 0;
        while let Some(s) = self.port.receive().map_err(Self::receive_err)? {
            f(*s.payload());
            n += 1;
        }
        Ok(n)
    }

    /// [`Subscriber::drain_each`] with the id of the publisher port of each sample (see
    /// [`Subscriber::next_with_origin`]): lockstep tells its producer's samples from another
    /// publisher's.
    pub fn drain_each_with_origin(
        &mut self,
        mut f: impl FnMut(T::Msg, u128),
    ) -> Result<usize, IpcError> {
        let mut n = 0;
        while let Some(s) = self.port.receive().map_err(Self::receive_err)? {
            f(*s.payload(), s.header().publisher_id().value());
            n += 1;
        }
        Ok(n)
    }

    /// The topic's publishers now, each with the name of its node (run `run_id`'s live
    /// nodes), the ids as [`Subscriber::next_with_origin`] gives them: which process a sample
    /// came from.
    pub fn publisher_nodes(&self, run_id: &str) -> Result<Vec<(u128, String)>, IpcError> {
        super::publisher_nodes_of(&self.factory, run_id)
    }

    /// Whether a sample is queued.
    pub fn has_samples(&self) -> Result<bool, IpcError> {
        self.port.has_samples().map_err(Self::receive_err)
    }

    /// This subscriber's queue length.
    pub fn buffer_size(&self) -> usize {
        self.port.buffer_size()
    }
}

/// Wake-ups on a topic's event service.
pub struct Listener<T: Topic> {
    pub(super) port: IoxListener<ipc::Service>,
    pub(super) _topic: PhantomData<T>,
}

impl<T: Topic> Listener<T> {
    fn wait_err(e: impl fmt::Debug) -> IpcError {
        IpcError::Receive {
            service: T::NAME.to_string(),
            detail: format!("wait: {e:?}"),
        }
    }

    /// Blocks until a notification arrives or `timeout` passes; true if woken by a
    /// notification. Every pending notification is consumed, so one wake-up covers all sends
    /// since the last call (read the subscriber with `latest()` afterwards). A signal ends the
    /// wait early (false).
    pub fn wait(&self, timeout: Duration) -> Result<bool, IpcError> {
        match self.port.timed_wait(|_| {}, timeout) {
            Ok(n) => Ok(n > 0),
            Err(ListenerWaitError::InterruptSignal) => Ok(false),
            Err(e) => Err(Self::wait_err(e)),
        }
    }

    /// Consumes pending notifications without blocking; true if there were any.
    pub fn drain(&self) -> Result<bool, IpcError> {
        self.port
            .try_wait(|_| {})
            .map(|n| n > 0)
            .map_err(Self::wait_err)
    }
}
