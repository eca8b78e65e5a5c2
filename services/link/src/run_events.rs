//! The link's word in the run's event stream: `link_down` and `link_up` ([`crate::silence`]),
//! from source `link`, beside the consumers' own `input_stale` and failsafes; and the end of
//! the flight, read from the same stream (the plant's `flight_ended`, `diverged` or `crashed`,
//! from this domain or over the link), after which silence is no fault.
//!
//! Best effort, as every process's events: a failed send is counted, said once, and the link
//! goes on bridging.

use uav_msgs::{Event, EventTopic, Header, event};
use uav_runtime::clock::now_ns;
use uav_runtime::ipc::{Ipc, Publisher, Subscriber, Wakeup};

use crate::LinkError;
use crate::silence::Change;

pub struct RunEvents {
    publisher: Publisher<EventTopic>,
    subscriber: Subscriber<EventTopic>,
    flight_over: bool,
    /// Events that could not be sent.
    pub failed: u64,
}

impl RunEvents {
    pub fn open(ipc: &Ipc) -> Result<RunEvents, LinkError> {
        let err = |e: uav_runtime::ipc::IpcError| LinkError::Iceoryx(format!("events: {e}"));
        Ok(RunEvents {
            publisher: ipc.publisher::<EventTopic>(Wakeup::Silent).map_err(err)?,
            subscriber: ipc.subscriber::<EventTopic>().map_err(err)?,
            flight_over: false,
            failed: 0,
        })
    }

    /// Whether the plant has said the flight is over (reads what arrived since the last call).
    pub fn flight_is_over(&mut self) -> bool {
        while let Ok(Some(e)) = self.subscriber.next() {
            let ends = matches!(
                e.kind,
                event::FLIGHT_ENDED | event::DIVERGED | event::CRASHED
            );
            self.flight_over |= ends && e.source == event::SOURCE_PLANT;
        }
        self.flight_over
    }

    /// Publishes `change` as `link_down` or `link_up`, stamped now.
    pub fn say(&mut self, change: Change) {
        let (kind, value) = match change {
            Change::Down { silent_ms } => (event::LINK_DOWN, silent_ms),
            Change::Up { silent_ms } => (event::LINK_UP, silent_ms),
        };
        let e = Event {
            header: Header {
                sample_ns: now_ns(),
                ..Header::default()
            },
            kind,
            source: event::SOURCE_LINK,
            subject: event::SOURCE_LINK,
            _reserved: 0,
            value,
        };
        if let Err(err) = self.publisher.send(e) {
            if self.failed == 0 {
                eprintln!("uav-link: cannot publish an event ({err}); counted from now on");
            }
            self.failed += 1;
        }
    }
}
