//! Reporting events ([`uav_msgs::Event`]) from a process: detections,
//! failsafes, rejections, resumptions. Non-blocking; the recorder writes
//! them to `events.csv`.

use uav_msgs::{Event, EventTopic, event};
use uav_runtime::clock::now_ns;
use uav_runtime::ipc::{Ipc, IpcError, Publisher, Wakeup};

use crate::input::Transition;

pub struct Events {
    source: u32,
    publisher: Publisher<EventTopic>,
}

impl Events {
    pub fn new(ipc: &Ipc, source: u32) -> Result<Self, IpcError> {
        Ok(Self {
            source,
            publisher: ipc.publisher::<EventTopic>(Wakeup::Silent)?,
        })
    }

    /// Reports `kind` about `subject` now, with a number and the physics tick.
    pub fn emit(&mut self, kind: u32, subject: u32, value: f64, tick: u64) -> Result<(), IpcError> {
        self.publisher.send(Event {
            header: uav_msgs::Header {
                seq: 0,
                publish_ns: 0,
                sample_ns: now_ns(),
                tick,
            },
            kind,
            source: self.source,
            subject,
            _reserved: 0,
            value,
        })?;
        Ok(())
    }

    /// Reports a freshness change of input `subject` (ages in ms).
    pub fn transition(
        &mut self,
        t: Option<Transition>,
        subject: u32,
        tick: u64,
    ) -> Result<(), IpcError> {
        match t {
            Some(Transition::BecameStale { age_ns }) => {
                self.emit(event::INPUT_STALE, subject, age_ns as f64 * 1e-6, tick)
            }
            Some(Transition::CameBack) => self.emit(event::INPUT_BACK, subject, 0.0, tick),
            None => Ok(()),
        }
    }

    /// Reports `n` rejected samples of input `subject`.
    pub fn rejected(&mut self, n: u64, subject: u32, tick: u64) -> Result<(), IpcError> {
        if n > 0 {
            self.emit(event::REJECTED, subject, n as f64, tick)?;
        }
        Ok(())
    }
}
