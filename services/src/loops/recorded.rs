//! A process leaves only once the supervisor's recorder has connected to its ports.
//!
//! An iceoryx2 subscriber takes a publisher's samples only after it has connected to that
//! publisher, which it does on its next receive after the publisher appeared; a publisher that
//! is gone before then takes its queued samples with it. So a process whose whole life fell
//! between two drains of the recorder left nothing in the flight log: a lockstep flight that
//! diverged at its first tick lost its one truth row (and `summary.json` with it), and a
//! replica stopped with it lost its setpoint, whenever the host kept the recorder's thread off
//! the cores for a few milliseconds.
//!
//! The recorder beats a heartbeat of its own ([`RECORDER_HEARTBEAT`]) as each drain begins. A
//! process notes the beat once its ports exist ([`RecorderSeen::now`]) and, before they go,
//! waits for a later one ([`RecorderSeen::wait`]): a drain begun after its ports existed, so
//! connected to them. A process that lived longer than a drain period waits for nothing.

use std::time::{Duration, Instant};

use uav_runtime::heartbeat::{self, HeartbeatReader};

/// The recorder's heartbeat in the run's heartbeats (no process has this name).
pub const RECORDER_HEARTBEAT: &str = "recorder";

/// How long a leaving process waits for the recorder, at most: under the supervisor's three
/// seconds between its SIGTERM and its SIGKILL, so that the process still writes its files.
pub const LEAVE_WAIT: Duration = Duration::from_secs(1);

/// The recorder's beat when this process's ports were all open.
pub struct RecorderSeen {
    /// `None`: no recorder (a process started by hand, outside a supervisor).
    noted: Option<(HeartbeatReader, u64)>,
}

impl RecorderSeen {
    /// Notes the recorder's beat of run `run_id`; call it once every port exists.
    pub fn now(run_id: &str) -> Self {
        let noted = HeartbeatReader::open(run_id, RECORDER_HEARTBEAT)
            .ok()
            .map(|r| {
                let beat = r.count();
                (r, beat)
            });
        RecorderSeen { noted }
    }

    /// Whether the recorder has begun a drain since [`RecorderSeen::now`] (or there is none).
    pub fn drained_since(&self) -> bool {
        self.noted
            .as_ref()
            .is_none_or(|(r, beat)| r.count() != *beat)
    }

    /// Waits up to `bound` for a drain begun since [`RecorderSeen::now`], beating this
    /// process's heartbeat; whether one began.
    pub fn wait(&self, bound: Duration) -> bool {
        let until = Instant::now() + bound;
        while !self.drained_since() {
            if Instant::now() >= until {
                return false;
            }
            heartbeat::beat();
            std::thread::sleep(Duration::from_micros(200));
        }
        true
    }
}

#[cfg(test)]
mod tests {
    use uav_runtime::heartbeat::Heartbeat;
    use uav_runtime::run_root::teardown;

    use super::*;

    #[test]
    fn a_process_waits_for_a_drain_begun_after_its_ports_opened_and_not_for_ever() {
        let run = format!("rs{}", std::process::id() % 100_000);
        teardown(&run);
        // No recorder: nothing to wait for.
        assert!(RecorderSeen::now(&run).wait(Duration::ZERO));
        let recorder = Heartbeat::open_or_create(&run, RECORDER_HEARTBEAT).unwrap();
        recorder.beat();
        let seen = RecorderSeen::now(&run);
        // A drain begun before the note does not count; the wait ends at its bound.
        assert!(!seen.drained_since());
        assert!(!seen.wait(Duration::from_millis(5)));
        // One begun after it does, at once.
        recorder.beat();
        assert!(seen.drained_since() && seen.wait(Duration::ZERO));
        drop(recorder);
        teardown(&run);
    }
}
