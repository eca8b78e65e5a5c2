//! Waiting for a particular sample on a topic (lockstep), without spinning
//! and without missing a sample that arrived before the wait began; every
//! sample waited through is validated, and a malformed one counted.

use uav_msgs::Topic;
use uav_runtime::heartbeat;
use uav_runtime::ipc::{IpcError, Listener, Publisher};
use uav_runtime::shutdown::stop_requested;

use crate::loops::freshness::Input;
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

/// Blocks until a sample on `input` satisfies `wanted` and `valid` ([`Input::take_answer`]:
/// every queued sample is checked, a rejected one counted in the input's `rejected`, as real
/// time counts them, and never taken, except the producer's own, which `sim` would apply),
/// woken by the topic's events; `Ok(None)` once a stop is requested. `valid` is the lockstep
/// rule set ([`crate::loops::validate::Rules::Lockstep`]), which a sample computed from a
/// state inside the sane envelope always satisfies. Between wake-ups the caller's own
/// `publishers` hand their last sample to consumers that connected late (iceoryx2 delivers
/// history only on a send or an explicit connection update), so a process that starts late
/// never deadlocks a lockstep stack. Every wake-up (at least every [`WAIT_SLICE`]) beats the
/// heartbeat: waiting for one's turn is not a hang.
pub fn wait_for<T: Topic>(
    input: &mut Input<T>,
    listener: &Listener<T>,
    valid: impl Fn(&T::Msg) -> bool,
    wanted: impl Fn(&T::Msg) -> bool,
    publishers: &[&dyn Reconnect],
) -> Result<Option<T::Msg>, IpcError> {
    loop {
        heartbeat::beat();
        if let Some(m) = input.take_answer(&valid, &wanted)? {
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

#[cfg(test)]
mod tests {
    //! The lockstep wait on real iceoryx2 ports in one process: the producer's sample of the
    //! tick waited for is taken, a second publisher's malformed ones (of that tick too) are
    //! rejected and counted, and the wait does not end on them.

    use std::time::Duration;

    use uav_msgs::{Actuator, ActuatorTopic, Header};
    use uav_runtime::ipc::{Ipc, Wakeup, teardown};

    use super::*;
    use crate::loops::validate::Rules;

    /// A run of its own, torn down even when the test fails.
    struct Run(String);
    impl Run {
        fn new(tag: &str) -> Run {
            let id = format!("w{}{tag}", std::process::id() % 100_000);
            teardown(&id);
            Run(id)
        }
    }
    impl Drop for Run {
        fn drop(&mut self) {
            teardown(&self.0);
        }
    }

    fn command(tick: u64, thrust_n: f64) -> Actuator {
        Actuator {
            header: Header {
                tick,
                ..Header::default()
            },
            thrust_n,
            ..Actuator::default()
        }
    }

    #[test]
    fn a_foreign_malformed_sample_is_rejected_counted_and_the_wait_goes_on_for_the_producers() {
        let run = Run::new("ls");
        let ipc = Ipc::new(&run.0, "plant").unwrap();
        let mut input = Input::new(ipc.subscriber::<ActuatorTopic>().unwrap(), None);
        let listener = ipc.listener::<ActuatorTopic>().unwrap();
        let valid = |a: &Actuator| Rules::Lockstep.actuator(a);
        let id = run.0.clone();
        // The producer answers ticks 0 and 4, a second publisher sends malformed commands of
        // tick 4 (and one of tick 3) before the producer's answer to it.
        let senders = std::thread::spawn(move || {
            let ipc = Ipc::new(&id, "senders").unwrap();
            let mut producer = ipc.publisher::<ActuatorTopic>(Wakeup::Notify).unwrap();
            let mut foreign = ipc.publisher::<ActuatorTopic>(Wakeup::Notify).unwrap();
            std::thread::sleep(Duration::from_millis(50));
            producer.send(command(0, 9.81)).unwrap();
            std::thread::sleep(Duration::from_millis(50));
            foreign.send(command(4, f64::NAN)).unwrap();
            foreign.send(command(3, f64::INFINITY)).unwrap();
            std::thread::sleep(Duration::from_millis(100));
            foreign.send(command(4, f64::NAN)).unwrap();
            std::thread::sleep(Duration::from_millis(100));
            producer.send(command(4, 9.0)).unwrap();
        });
        let first = wait_for(&mut input, &listener, valid, |a| a.header.tick == 0, &[]);
        assert_eq!(first.unwrap().map(|a| a.thrust_n), Some(9.81));
        let second = wait_for(&mut input, &listener, valid, |a| a.header.tick == 4, &[]);
        senders.join().unwrap();
        // Not the first malformed sample of tick 4: the producer's, once it came.
        assert_eq!(second.unwrap().map(|a| a.thrust_n), Some(9.0));
        assert_eq!(input.rejected, 3);
    }

    #[test]
    fn the_producers_own_malformed_sample_is_taken_as_sim_would_apply_it() {
        let run = Run::new("own");
        let ipc = Ipc::new(&run.0, "plant").unwrap();
        let mut input = Input::new(ipc.subscriber::<ActuatorTopic>().unwrap(), None);
        let listener = ipc.listener::<ActuatorTopic>().unwrap();
        let valid = |a: &Actuator| Rules::Lockstep.actuator(a);
        let mut producer = ipc.publisher::<ActuatorTopic>(Wakeup::Notify).unwrap();
        producer.send(command(0, 9.81)).unwrap();
        let first = wait_for(&mut input, &listener, valid, |a| a.header.tick == 0, &[]);
        assert!(first.unwrap().is_some());
        // The law overflowed: sim applies the infinite thrust, and so does lockstep.
        producer.send(command(4, f64::INFINITY)).unwrap();
        let second = wait_for(&mut input, &listener, valid, |a| a.header.tick == 4, &[]);
        assert_eq!(second.unwrap().map(|a| a.thrust_n), Some(f64::INFINITY));
        assert_eq!(input.rejected, 0);
    }
}
