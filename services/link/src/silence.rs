//! When the far side went quiet: `link_down` after [`Silence::timeout`] without anything
//! arriving over the link, `link_up` at the first arrival after it.
//!
//! Pure: fed the link's count of inbound samples and notifications (iceoryx2-link's own
//! monitoring, [`crate::monitor`]) and the time, it says what changed. It is armed by the
//! first arrival it is shown (a link that never heard the far side says so in its stats, not
//! as a link fault; the link shows it arrivals once the far side flies) and disarmed for good once the flight is over ([`Silence::disarm`]): the far side
//! then stops sending because it ended, not because the link failed.

use std::time::Duration;

/// Silence after which the link reports the far side gone. The far side of a flying run
/// sends at least the IMU (1 kHz) or the actuator commands (1 kHz); the consumers' own input
/// timeouts (5-60 ms) see the same silence first and act on it: this says where it came from.
/// It is long enough that neither a host's preemption of a link (5-20 ms here) nor a far link
/// busy creating its mirrors of services new to it (about 165 ms each, its loop stalled
/// meanwhile: 100 ms reported a `link_down` at the start of some flights here, when the
/// controllers' services appear) is a link fault.
pub const DEFAULT_TIMEOUT: Duration = Duration::from_millis(250);

/// A change of the link's state.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Change {
    /// Nothing arrived for `silent_ms` (the timeout, or more if the link was not looking).
    Down { silent_ms: f64 },
    /// Something arrived again after `silent_ms` without anything.
    Up { silent_ms: f64 },
}

impl Change {
    /// The change in words, for the link's stderr.
    pub fn describe(&self) -> String {
        match self {
            Change::Down { silent_ms } => {
                format!("link down: nothing from the far side for {silent_ms:.0} ms")
            }
            Change::Up { silent_ms } => {
                format!("link up: the far side is heard again after {silent_ms:.0} ms")
            }
        }
    }
}

#[derive(Debug, Clone)]
pub struct Silence {
    pub timeout: Duration,
    /// Inbound count and time (ns) of the last arrival seen; `None` before the first.
    last: Option<(u64, u64)>,
    down: bool,
    disarmed: bool,
    /// Times down, for the stats.
    pub downs: u64,
}

impl Silence {
    pub fn new(timeout: Duration) -> Silence {
        Silence {
            timeout,
            last: None,
            down: false,
            disarmed: false,
            downs: 0,
        }
    }

    /// No more changes from now on (the flight is over).
    pub fn disarm(&mut self) {
        self.disarmed = true;
    }

    pub fn is_down(&self) -> bool {
        self.down
    }

    /// What changed at `now_ns`, when the link had seen `inbound` arrivals in all.
    pub fn observe(&mut self, inbound: u64, now_ns: u64) -> Option<Change> {
        let ms = |since: u64| now_ns.saturating_sub(since) as f64 * 1e-6;
        match self.last {
            None if inbound > 0 => {
                self.last = Some((inbound, now_ns));
                None
            }
            None => None,
            Some((count, at)) if inbound != count => {
                self.last = Some((inbound, now_ns));
                if self.down {
                    self.down = false;
                    // Said even when disarmed meanwhile: a `link_down` is always closed.
                    return Some(Change::Up { silent_ms: ms(at) });
                }
                None
            }
            Some((_, at)) => {
                let silent = now_ns.saturating_sub(at);
                if !self.down && !self.disarmed && silent > self.timeout.as_nanos() as u64 {
                    self.down = true;
                    self.downs += 1;
                    return Some(Change::Down { silent_ms: ms(at) });
                }
                None
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    #[test]
    fn a_link_that_never_heard_the_far_side_reports_nothing() {
        let mut s = Silence::new(Duration::from_millis(100));
        for t in 0..1000 {
            assert_eq!(s.observe(0, t * MS), None);
        }
        assert_eq!(s.downs, 0);
    }

    #[test]
    fn down_once_after_the_timeout_then_up_at_the_first_arrival() {
        let mut s = Silence::new(Duration::from_millis(100));
        assert_eq!(s.observe(5, 1000 * MS), None);
        assert_eq!(s.observe(9, 1001 * MS), None);
        // exactly the timeout is not yet silence
        assert_eq!(s.observe(9, 1101 * MS), None);
        assert_eq!(
            s.observe(9, 1102 * MS),
            Some(Change::Down { silent_ms: 101.0 })
        );
        assert!(s.is_down());
        // said once
        for t in 1103..1600 {
            assert_eq!(s.observe(9, t * MS), None);
        }
        assert_eq!(
            s.observe(10, 1601 * MS),
            Some(Change::Up { silent_ms: 600.0 })
        );
        assert!(!s.is_down());
        assert_eq!(s.observe(11, 1602 * MS), None);
        assert_eq!(s.downs, 1);
    }

    #[test]
    fn steady_arrivals_never_go_down() {
        let mut s = Silence::new(Duration::from_millis(100));
        for t in 0..10_000 {
            // one arrival every 50 ms
            assert_eq!(s.observe(1 + t / 50, t * MS), None);
        }
    }

    #[test]
    fn after_the_flight_silence_is_no_fault_but_an_open_down_is_closed() {
        let mut s = Silence::new(Duration::from_millis(100));
        s.observe(1, 0);
        s.disarm();
        assert_eq!(s.observe(1, 500 * MS), None);

        let mut s = Silence::new(Duration::from_millis(100));
        s.observe(1, 0);
        assert!(matches!(s.observe(1, 200 * MS), Some(Change::Down { .. })));
        s.disarm();
        assert_eq!(
            s.observe(2, 300 * MS),
            Some(Change::Up { silent_ms: 300.0 })
        );
        assert_eq!(s.observe(2, 900 * MS), None);
    }
}
