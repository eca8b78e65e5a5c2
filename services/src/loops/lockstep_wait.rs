//! Waiting for a particular sample on a topic (lockstep and event
//! triggers), without spinning and without missing a sample that arrived
//! before the wait began.

use uav_msgs::Topic;
use uav_runtime::heartbeat;
use uav_runtime::ipc::{IpcError, Listener, Publisher, Subscriber};
use uav_runtime::shutdown::stop_requested;

use crate::loops::process::WAIT_SLICE;

/// A publisher whose late subscribers can be handed the last sample.
pub trait Reconnect {
    fn reconnect(&self) -> Result<(), IpcError>;
}

impl<T: Topic> Reconnect for Publisher<T> {
    fn reconnect(&self) -> Result<(), IpcError> {
        self.update_connections()
    }
}

/// Blocks until the newest sample on `sub` satisfies `accept`, woken by the
/// topic's events; `Ok(None)` once a stop is requested. Between wake-ups the
/// caller's own `publishers` hand their last sample to consumers that
/// connected late (iceoryx2 delivers history only on a send or an explicit
/// connection update), so a process that starts late never deadlocks a
/// lockstep stack. Every wake-up (at least every [`WAIT_SLICE`]) beats the
/// heartbeat: waiting for one's turn is not a hang.
pub fn wait_for<T: Topic>(
    sub: &mut Subscriber<T>,
    listener: &Listener<T>,
    accept: impl Fn(&T::Msg) -> bool,
    publishers: &[&dyn Reconnect],
) -> Result<Option<T::Msg>, IpcError> {
    loop {
        heartbeat::beat();
        if let Some(m) = sub.latest()?
            && accept(&m)
        {
            return Ok(Some(m));
        }
        if stop_requested() {
            return Ok(None);
        }
        if !listener.wait(WAIT_SLICE)? {
            for p in publishers {
                p.reconnect()?;
            }
        }
    }
}
