//! The far side's stamps on this host's clock, in a run whose processes are split across a
//! link (`uav-stack run --only`: the others are `--far`).
//!
//! `CLOCK_MONOTONIC` is per host. Every sensor sample time is on the plant's host's clock (a
//! sample's `header.sample_ns`, and the same time carried on in the setpoint and the commands
//! computed from it, so the plant's own end-to-end ages never cross clocks); a publish time
//! is on its publisher's. A loop whose plant is far compares sample times with "now on the
//! plant's clock" ([`FarClock::sample_now`]), and a process reading a far publisher's publish
//! time maps it to its own clock ([`FarClock::publish_to_local`]), both with the offset the
//! link estimates over the network (`uav-link`'s clock exchange, topic
//! [`uav_msgs::ClockOffsetTopic`]: far clock minus ours, within its error bound). On one host
//! nothing is far and every mapping is the identity.
//!
//! Until the link's first estimate the offset is taken as 0 (`uav-stack run` starts the loops
//! of a linked half only once the estimate exists).

use uav_msgs::ClockOffsetTopic;
use uav_runtime::ipc::{Ipc, IpcError, Subscriber};

pub struct FarClock {
    /// The link's estimates (none when nothing is far).
    estimates: Option<Subscriber<ClockOffsetTopic>>,
    /// Far clock minus ours (ns): the latest estimate, 0 before the first.
    offset_ns: i64,
    /// Loops (`plant`, `position`, `attitude`) on the far side.
    far: [bool; 3],
}

const LOOPS: [&str; 3] = ["plant", "position", "attitude"];

impl FarClock {
    /// Nothing far: every stamp is on our clock.
    pub fn local() -> FarClock {
        FarClock {
            estimates: None,
            offset_ns: 0,
            far: [false; 3],
        }
    }

    /// The processes `far` (names of processes or of their loops) run on the far side; with any,
    /// the link's estimates are read from `ipc`.
    pub fn open(ipc: &Ipc, far: &[String]) -> Result<FarClock, IpcError> {
        let mut c = FarClock::local();
        for p in far {
            let l = uav_config::loop_of(p);
            if let Some(i) = LOOPS.iter().position(|n| *n == l) {
                c.far[i] = true;
            }
        }
        if c.far.contains(&true) {
            c.estimates = Some(ipc.subscriber::<ClockOffsetTopic>()?);
        }
        Ok(c)
    }

    /// Takes the link's latest estimate, if a new one came (an empty receive, as a rule).
    pub fn refresh(&mut self) {
        if let Some(sub) = &mut self.estimates {
            while let Ok(Some(e)) = sub.next() {
                self.offset_ns = e.offset_ns;
            }
        }
    }

    fn is_far(&self, process: &str) -> bool {
        let l = uav_config::loop_of(process);
        LOOPS
            .iter()
            .position(|n| *n == l)
            .is_some_and(|i| self.far[i])
    }

    /// `now_ns` (our clock) on the clock of the sensor samples: the plant's host's.
    pub fn sample_now(&self, now_ns: u64) -> u64 {
        if self.far[0] {
            now_ns.wrapping_add_signed(self.offset_ns)
        } else {
            now_ns
        }
    }

    /// A sample time (the plant's host's clock) on ours.
    pub fn sample_to_local(&self, sample_ns: u64) -> u64 {
        if self.far[0] {
            sample_ns.wrapping_add_signed(self.offset_ns.wrapping_neg())
        } else {
            sample_ns
        }
    }

    /// A publish time stamped by `publisher` (a process name) on ours.
    pub fn publish_to_local(&self, publisher: &str, publish_ns: u64) -> u64 {
        if self.is_far(publisher) {
            publish_ns.wrapping_add_signed(self.offset_ns.wrapping_neg())
        } else {
            publish_ns
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn far(names: &[&str], offset_ns: i64) -> FarClock {
        let mut c = FarClock::local();
        for n in names {
            let l = uav_config::loop_of(n);
            c.far[LOOPS.iter().position(|x| *x == l).unwrap()] = true;
        }
        c.offset_ns = offset_ns;
        c
    }

    #[test]
    fn on_one_host_every_stamp_is_ours() {
        let c = FarClock::local();
        assert_eq!(c.sample_now(123), 123);
        assert_eq!(c.sample_to_local(123), 123);
        assert_eq!(c.publish_to_local("attitude", 123), 123);
    }

    #[test]
    fn the_controllers_half_reads_the_plants_clock_ahead_or_behind() {
        // The plant's host is 30 s behind ours: its sample taken 2 ms ago is stamped
        // (ours - 30 s - 2 ms); on its clock, now is (ours - 30 s).
        let ours = 1_000_000_000_000;
        for offset in [-30_000_000_000i64, 30_000_000_000] {
            let c = far(&["plant"], offset);
            let sample = (ours as i64 + offset - 2_000_000) as u64;
            assert_eq!(c.sample_now(ours) - sample, 2_000_000);
            assert_eq!(ours - c.sample_to_local(sample), 2_000_000);
            // the plant publishes; a local loop's time is ours
            assert_eq!(c.publish_to_local("position", 77), 77);
        }
    }

    #[test]
    fn the_plants_half_maps_the_far_commands_publish_time_and_keeps_its_own_sample_times() {
        let c = far(&["position", "attitude", "attitude-b"], 5_000_000_000);
        assert_eq!(c.sample_now(42), 42);
        assert_eq!(c.publish_to_local("attitude", 5_000_000_042), 42);
        assert_eq!(c.publish_to_local("attitude-b", 5_000_000_042), 42);
        assert_eq!(c.publish_to_local("plant", 42), 42);
    }
}
