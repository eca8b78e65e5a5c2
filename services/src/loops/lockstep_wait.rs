//! Waiting for a particular sample on a topic (lockstep), without missing a sample that arrived
//! before the wait began; every sample waited through is validated, and a malformed one counted.
//!
//! **The handoff** (`[lockstep] handoff`, README "The lockstep handoff"). A lockstep process
//! spends most of its life waiting for its producer's answer, and an answer that wakes a
//! blocked process costs an iceoryx2 notification (a Unix datagram) and a sleeping process
//! waking up: about 35 µs here, two per attitude cycle (`handoff = "block"`, the old way). With
//! `handoff = "poll"` a wait first polls the subscriber (shared memory: a few atomic loads) for
//! up to `poll_us`, and blocks on the event only after that, so an answer computed on the other
//! core in a few microseconds is taken without a wake-up (and, since the waiter no longer
//! consumes the notification, iceoryx2's notifier skips its datagram: one is pending already).
//! Where a process that the answer needs is pinned to the waiting process's own core (`[cores]`:
//! the plant and the position loop share core 0 by default) the wait blocks at once, so that
//! it runs. A spinning loop at `SCHED_FIFO` would keep every lower-priority and normal process
//! (the supervisor's recorder) off its core for the whole poll, and `sched_yield` hands the
//! core only to a process of the same or a higher priority: lockstep processes that poll do
//! not ask for `SCHED_FIFO` ([`crate::loops::process`]; one whose every wait blocks, such as
//! the position loop, or all three on one core, keeps it). Unpinned, the placement is the
//! kernel's: the poll spins, bounded, and the kernel preempts it for a waiting process.
//! The poll is bounded, so a producer that died leaves its consumer blocked on the event as
//! before, beating its heartbeat and looking at the stop flag every [`WAIT_SLICE`]. Which
//! sample is taken does not depend on how the wait waited: lockstep stays equal to `sim` to
//! the last bit either way.

use uav_config::{Config, Handoff as HandoffKind};
use uav_msgs::{Replicated, Topic};
use uav_runtime::clock::now_ns;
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

/// How one process's lockstep waits wait: the configured handoff, and where the processes are.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Handoff {
    /// 0: block at once (`handoff = "block"`).
    poll_ns: u64,
    /// The core of each process, if the processes are pinned (`plant`, `position`, `attitude`,
    /// `position-b`, `attitude-b`).
    cores: Option<[usize; 5]>,
    /// This process's index in `cores`.
    me: usize,
    /// Whether the position and the attitude loop run a hot standby: a lockstep answer then
    /// needs both replicas.
    standby: [bool; 2],
}

fn index(name: &str) -> usize {
    match name {
        "plant" => 0,
        "position" => 1,
        "position-b" => 3,
        "attitude-b" => 4,
        _ => 2,
    }
}

impl Handoff {
    /// The handoff of process `me` (`plant`, `position`, `attitude` or a hot standby) in
    /// `config`.
    pub fn of(config: &Config, me: &str) -> Handoff {
        let c = &config.cores;
        Handoff {
            poll_ns: match config.lockstep.handoff {
                HandoffKind::Poll => config.lockstep.poll_us * 1000,
                HandoffKind::Block => 0,
            },
            cores: config.realtime.pin_cores.then_some(
                ["plant", "position", "attitude", "position-b", "attitude-b"].map(|n| c.of(n)),
            ),
            me: index(me),
            standby: ["position", "attitude"].map(|n| config.redundancy.hot_standby(n)),
        }
    }

    /// Whether any of the lockstep waits of this process polls: the plant's for a command
    /// (the attitude loop answers, on a position tick after the position loop), the attitude
    /// loop's for the IMU (the plant) and the setpoint (the position loop), the position loop's
    /// for the camera (the plant, which needs the attitude loop). A process whose every wait
    /// blocks keeps its `SCHED_FIFO` priority.
    pub fn polls(&self) -> bool {
        let waits: &[&[&str]] = match self.me {
            0 => &[&["attitude"], &["attitude", "position"]],
            1 | 3 => &[&["plant", "attitude"]],
            _ => &[&["plant"], &["position"]],
        };
        waits
            .iter()
            .any(|needs| Wait::needing(self, needs).poll_ns > 0)
    }

    /// Whether one of the processes `needs` (or the hot standby of one) is pinned to this
    /// process's core.
    fn shares_core(&self, needs: &[&str]) -> bool {
        let Some(cores) = self.cores else {
            return false;
        };
        let on_mine = |i: usize| i != self.me && cores[i] == cores[self.me];
        needs.iter().any(|n| {
            let standby = match *n {
                "position" => self.standby[0].then_some(3),
                "attitude" => self.standby[1].then_some(4),
                _ => None,
            };
            on_mine(index(n)) || standby.is_some_and(on_mine)
        })
    }
}

/// How one wait waits: spin on the subscriber for `poll_ns` (0: not at all), then block.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Wait {
    pub poll_ns: u64,
}

impl Wait {
    /// Block at once (the old handoff).
    pub const BLOCK: Wait = Wait { poll_ns: 0 };

    /// The wait of `handoff` for an answer that needs the processes `needs` to run: the
    /// configured poll, spinning, unless one of them is pinned to this process's core: then
    /// it blocks at once and lets that one run. (A poll that yields the core between looks
    /// measured faster on one core, but under the EEVDF scheduler every `sched_yield` pushes
    /// the yielder's deadline a slice later, and with other load on the core a yielding plant
    /// went 1.4 s without running: the watchdog killed it.)
    pub fn needing(handoff: &Handoff, needs: &[&str]) -> Wait {
        if handoff.shares_core(needs) {
            return Wait::BLOCK;
        }
        Wait {
            poll_ns: handoff.poll_ns,
        }
    }
}

/// Polls `input`'s subscriber until a sample is queued (true) or `until_ns` passes (false).
fn poll_until<T: Topic>(input: &mut Input<T>, until_ns: u64) -> Result<bool, IpcError> {
    loop {
        if input.subscriber().has_samples()? {
            return Ok(true);
        }
        if now_ns() >= until_ns {
            return Ok(false);
        }
        std::hint::spin_loop();
    }
}

/// Blocks until a sample on `input` satisfies `wanted` and `valid` ([`Input::take_answer`]:
/// every queued sample is checked, a rejected one counted in the input's `rejected`, as real
/// time counts them, and never taken, except the producer's own, which `sim` would apply);
/// `Ok(None)` once a stop is requested. `valid` is the lockstep rule set
/// ([`crate::loops::validate::Rules::Lockstep`]), which a sample computed from a state inside
/// the sane envelope always satisfies. `how` first polls the subscriber for a bounded time
/// (see the module's doc), then the wait blocks, woken by the topic's events. Between
/// wake-ups the caller's own `publishers` hand their last sample to consumers that connected
/// late (iceoryx2 delivers history only on a send or an explicit connection update), so a
/// process that starts late never deadlocks a lockstep stack. Every wake-up (at least every
/// [`WAIT_SLICE`]) beats the heartbeat: waiting for one's turn is not a hang.
pub fn wait_for<T: Topic>(
    input: &mut Input<T>,
    listener: &Listener<T>,
    valid: impl Fn(&T::Msg) -> bool,
    wanted: impl Fn(&T::Msg) -> bool,
    publishers: &[&dyn Reconnect],
    how: Wait,
) -> Result<Option<T::Msg>, IpcError> {
    let mut polling = (how.poll_ns > 0).then(|| now_ns() + how.poll_ns);
    loop {
        heartbeat::beat();
        if let Some(m) = input.take_answer(&valid, &wanted)? {
            return Ok(Some(m));
        }
        if stop_requested() {
            return Ok(None);
        }
        if let Some(until_ns) = polling {
            if poll_until(input, until_ns)? {
                continue; // a sample came: is it the answer?
            }
            polling = None; // the poll is over: block from now on
        }
        if !listener.wait(WAIT_SLICE)? {
            for p in publishers {
                p.reconnect()?;
            }
        }
    }
}

/// [`wait_for`] for the answers of every replica of a hot-standby producer to one tick
/// (`replicas`: 1 or 2; [`Input::take_answers`]): blocks until each has answered; `Ok(None)`
/// once a stop is requested. Lockstep waits for both replicas, so that neither falls behind
/// and both integrate every sample (the plant cannot go on without them).
pub fn wait_for_each<T: Topic>(
    input: &mut Input<T>,
    listener: &Listener<T>,
    (valid, wanted): (impl Fn(&T::Msg) -> bool, impl Fn(&T::Msg) -> bool),
    replicas: usize,
    publishers: &[&dyn Reconnect],
    how: Wait,
) -> Result<Option<[Option<T::Msg>; 2]>, IpcError>
where
    T::Msg: Replicated,
{
    let mut answers = [None; 2];
    let mut polling = (how.poll_ns > 0).then(|| now_ns() + how.poll_ns);
    loop {
        heartbeat::beat();
        input.take_answers(&valid, &wanted, &mut answers)?;
        if answers[..replicas].iter().all(Option::is_some) {
            return Ok(Some(answers));
        }
        if stop_requested() {
            return Ok(None);
        }
        if let Some(until_ns) = polling {
            if poll_until(input, until_ns)? {
                continue;
            }
            polling = None;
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

    /// The plant's wait for the command of `tick` (lockstep rules), its thrust.
    fn thrust_of(
        input: &mut Input<ActuatorTopic>,
        listener: &Listener<ActuatorTopic>,
        tick: u64,
        how: Wait,
    ) -> Option<f64> {
        let valid = |a: &Actuator| Rules::Lockstep.actuator(a);
        wait_for(input, listener, valid, |a| a.header.tick == tick, &[], how)
            .unwrap()
            .map(|a| a.thrust_n)
    }

    #[test]
    fn a_foreign_malformed_sample_is_rejected_counted_and_the_wait_goes_on_for_the_producers() {
        foreign_malformed_samples_are_waited_through(Wait::BLOCK, "ls");
    }

    #[test]
    fn a_polling_wait_takes_the_same_samples_and_blocks_once_its_poll_is_over() {
        // A poll of 20 ms: the first answer comes while it polls, the second after it ended.
        let poll = Wait {
            poll_ns: 20_000_000,
        };
        foreign_malformed_samples_are_waited_through(poll, "lp");
    }

    #[test]
    fn a_wait_spins_across_cores_and_blocks_where_a_process_it_needs_shares_its_core() {
        let config = |toml: &str| Config::from_toml(toml).unwrap();
        let default = config("");
        let spin = Wait { poll_ns: 50_000 };
        // Plant and position on core 0, attitude on core 1.
        let plant = Handoff::of(&default, "plant");
        assert_eq!(Wait::needing(&plant, &["attitude"]), spin);
        assert_eq!(
            Wait::needing(&plant, &["attitude", "position"]),
            Wait::BLOCK
        );
        let attitude = Handoff::of(&default, "attitude");
        assert_eq!(Wait::needing(&attitude, &["plant"]), spin);
        assert_eq!(Wait::needing(&attitude, &["position"]), spin);
        let position = Handoff::of(&default, "position");
        assert_eq!(
            Wait::needing(&position, &["plant", "attitude"]),
            Wait::BLOCK
        );
        // Unpinned: the kernel places them, the poll is bounded.
        let unpinned = config("[realtime]\npin_cores = false\n");
        assert_eq!(
            Wait::needing(&Handoff::of(&unpinned, "attitude"), &["plant"]),
            spin
        );
        assert!(plant.polls() && attitude.polls() && !position.polls());
        let one_core = config("[cores]\nplant = 0\nposition = 0\nattitude = 0\n");
        for me in ["plant", "position", "attitude"] {
            assert!(!Handoff::of(&one_core, me).polls(), "{me} on one core");
        }
        // The old handoff blocks at once, whatever the cores.
        let block = config("[lockstep]\nhandoff = \"block\"\n");
        for (me, needs) in [("plant", "attitude"), ("attitude", "plant")] {
            assert_eq!(
                Wait::needing(&Handoff::of(&block, me), &[needs]),
                Wait::BLOCK
            );
        }
    }

    fn foreign_malformed_samples_are_waited_through(how: Wait, tag: &str) {
        let run = Run::new(tag);
        let ipc = Ipc::new(&run.0, "plant").unwrap();
        let mut input = Input::new(ipc.subscriber::<ActuatorTopic>().unwrap(), None);
        let listener = ipc.listener::<ActuatorTopic>().unwrap();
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
        let first = thrust_of(&mut input, &listener, 0, how);
        assert_eq!(first, Some(9.81));
        let second = thrust_of(&mut input, &listener, 4, how);
        senders.join().unwrap();
        // Not the first malformed sample of tick 4: the producer's, once it came.
        assert_eq!(second, Some(9.0));
        assert_eq!(input.rejected, 3);
    }

    #[test]
    fn the_producers_own_malformed_sample_is_taken_as_sim_would_apply_it() {
        let run = Run::new("own");
        let ipc = Ipc::new(&run.0, "plant").unwrap();
        let mut input = Input::new(ipc.subscriber::<ActuatorTopic>().unwrap(), None);
        let listener = ipc.listener::<ActuatorTopic>().unwrap();
        let mut producer = ipc.publisher::<ActuatorTopic>(Wakeup::Notify).unwrap();
        producer.send(command(0, 9.81)).unwrap();
        let first = thrust_of(&mut input, &listener, 0, Wait::BLOCK);
        assert!(first.is_some());
        // The law overflowed: sim applies the infinite thrust, and so does lockstep.
        producer.send(command(4, f64::INFINITY)).unwrap();
        let second = thrust_of(&mut input, &listener, 4, Wait::BLOCK);
        assert_eq!(second, Some(f64::INFINITY));
        assert_eq!(input.rejected, 0);
    }

    #[test]
    fn a_malformed_first_answer_is_taken_from_the_producers_node_and_rejected_from_another() {
        // Before any answer names the producer: the foreign publisher's malformed answer to
        // tick 0 is rejected and the wait goes on; the producer's node's malformed answer is
        // taken, as sim applies it (it was rejected too, and the stack waited for ever).
        let run = Run::new("first");
        let ipc = Ipc::new(&run.0, "plant").unwrap();
        let mut input = Input::new(ipc.subscriber::<ActuatorTopic>().unwrap(), None)
            .expecting(&run.0, vec!["attitude".into(), "attitude-b".into()]);
        let listener = ipc.listener::<ActuatorTopic>().unwrap();
        let id = run.0.clone();
        let senders = std::thread::spawn(move || {
            let attitude = Ipc::new(&id, "attitude").unwrap();
            let foreign = Ipc::new(&id, "senders").unwrap();
            let mut producer = attitude.publisher::<ActuatorTopic>(Wakeup::Notify).unwrap();
            let mut other = foreign.publisher::<ActuatorTopic>(Wakeup::Notify).unwrap();
            std::thread::sleep(Duration::from_millis(50));
            other.send(command(0, f64::NAN)).unwrap();
            std::thread::sleep(Duration::from_millis(100));
            producer.send(command(0, f64::INFINITY)).unwrap();
            std::thread::sleep(Duration::from_millis(100));
        });
        let first = thrust_of(&mut input, &listener, 0, Wait::BLOCK);
        senders.join().unwrap();
        assert_eq!(first, Some(f64::INFINITY));
        assert_eq!(input.rejected, 1);
    }
}
