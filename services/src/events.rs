//! Reporting events ([`uav_msgs::Event`]) from a process: detections,
//! failsafes, rejections, resumptions. Non-blocking; the recorder writes
//! them to `events.csv`.
//!
//! **Best effort**, in the loops as in the supervisor: a control loop must not
//! die because its diagnostics could not be sent. A failed send is counted
//! ([`Events::failed`], in the process's statistics as `events_failed`) and
//! said once in the process's log; the loop goes on.

use uav_math::envelope::{Divergence, Quantity};
use uav_math::sim::Rates;
use uav_msgs::{Event, EventTopic, event};
use uav_report::run_files::FailsafeStage;
use uav_runtime::clock::now_ns;
use uav_runtime::ipc::{Ipc, IpcError, Publisher, Subscriber, Wakeup};
use uav_runtime::live_stats;

use crate::loops::freshness::Transition;
use crate::loops::process::ns_to_ms;

pub struct Events {
    source: u32,
    publisher: Publisher<EventTopic>,
    failed: u64,
    /// A controller's view of the events topic, for the end of the flight (see
    /// [`Events::quiet_after_the_flight`]).
    flight_end: Option<Subscriber<EventTopic>>,
    flight_over: bool,
    /// The plant's last `landed` not yet taken ([`Events::take_touchdown`]): tick and speed.
    touchdown: Option<(u64, f64)>,
}

impl Events {
    pub fn new(ipc: &Ipc, source: u32) -> Result<Self, IpcError> {
        Ok(Self {
            source,
            publisher: ipc.publisher::<EventTopic>(Wakeup::Silent)?,
            failed: 0,
            flight_end: None,
            flight_over: false,
            touchdown: None,
        })
    }

    /// A controller's events: once the plant has said the flight is over (`flight_ended`, or
    /// its `diverged` or `crashed`), a change of freshness is the end of the flight, not a
    /// fault, and is not reported. So a normal end (the plant stops first, and the attitude
    /// loop's IMU goes stale before the supervisor stops it) writes no `input_stale`, and a
    /// killed plant, which says nothing, still does. The topic is read at every poll of an
    /// input (an empty receive, as a rule): a subscriber first read only at the end missed the
    /// plant's event in some runs here.
    pub fn quiet_after_the_flight(mut self, ipc: &Ipc) -> Result<Self, IpcError> {
        self.flight_end = Some(ipc.subscriber::<EventTopic>()?);
        Ok(self)
    }

    /// Whether the plant has said the flight is over (reads what arrived since the last call).
    pub fn flight_is_over(&mut self) -> bool {
        if let Some(sub) = &mut self.flight_end {
            while let Ok(Some(e)) = sub.next() {
                let ends = matches!(
                    e.kind,
                    event::FLIGHT_ENDED | event::DIVERGED | event::CRASHED
                );
                if ends && e.source == event::SOURCE_PLANT {
                    self.flight_over = true;
                    live_stats::set_flight(FlightState::of_event(e.kind) as u32);
                }
                if e.kind == event::LANDED && e.source == event::SOURCE_PLANT {
                    self.touchdown = Some((e.header.tick, e.value));
                }
            }
        }
        self.flight_over
    }

    /// The plant's touchdown (`landed`: its tick and descent speed) reported since the last
    /// call, if any (the latest, should it have landed twice). Read from the same subscriber as
    /// the end of the flight ([`Events::quiet_after_the_flight`]), so that a controller holds
    /// one subscriber of the events topic, not two.
    pub fn take_touchdown(&mut self) -> Option<(u64, f64)> {
        self.flight_is_over();
        self.touchdown.take()
    }

    /// Stamps the process's `--instance` in every event's header.
    pub fn of_instance(mut self, instance: u32) -> Self {
        self.publisher = self.publisher.of_instance(instance);
        self
    }

    /// Events that could not be sent so far.
    pub fn failed(&self) -> u64 {
        self.failed
    }

    /// Reports `kind` about `subject` now, with a number and the physics tick; a send that
    /// fails is counted, never fatal.
    pub fn emit(&mut self, kind: u32, subject: u32, value: f64, tick: u64) {
        let sent = self.publisher.send(Event {
            header: uav_msgs::Header {
                seq: 0,
                publish_ns: 0,
                sample_ns: now_ns(),
                tick,
                instance: 0,
            },
            kind,
            source: self.source,
            subject,
            _reserved: 0,
            value,
        });
        self.show_live(kind, subject);
        if let Err(e) = sent {
            if self.failed == 0 {
                eprintln!(
                    "events: cannot send ({e}): counting the failures (events_failed), the loop goes on"
                );
            }
            self.failed += 1;
        }
    }

    /// What `uav-stack top` shows of this process ([`uav_runtime::live_stats`]): its failsafe
    /// stage, its stale inputs, the end of the flight the plant reports. One atomic store each
    /// (nothing without an installed segment): no allocation, no lock, no syscall.
    fn show_live(&self, kind: u32, subject: u32) {
        if let Some(state) = FailsafeState::of_event(kind) {
            live_stats::set_state(state as u32);
        }
        match kind {
            event::INPUT_STALE | event::INPUT_BACK => {
                if let Some(bit) = input_bit(subject) {
                    live_stats::set_input_stale(bit, kind == event::INPUT_STALE);
                }
            }
            event::FLIGHT_ENDED | event::DIVERGED | event::CRASHED
                if self.source == event::SOURCE_PLANT =>
            {
                live_stats::set_flight(FlightState::of_event(kind) as u32);
            }
            _ => {}
        }
    }

    /// Reports a freshness change of input `subject` (ages in ms), unless the flight is over.
    pub fn transition(&mut self, t: Option<Transition>, subject: u32, tick: u64) {
        if self.flight_is_over() {
            return;
        }
        match t {
            Some(Transition::BecameStale { age_ns }) => {
                self.emit(event::INPUT_STALE, subject, ns_to_ms(age_ns), tick)
            }
            Some(Transition::CameBack) => self.emit(event::INPUT_BACK, subject, 0.0, tick),
            None => {}
        }
    }

    /// Reports that the state of physics tick `tick` left the sane envelope.
    pub fn diverged(&mut self, d: &Divergence, tick: u64) {
        self.emit(event::DIVERGED, subject_of(d.quantity), d.value, tick)
    }

    /// Reports `n` rejected samples of input `subject`.
    pub fn rejected(&mut self, n: u64, subject: u32, tick: u64) {
        if n > 0 {
            self.emit(event::REJECTED, subject, n as f64, tick);
        }
    }
}

/// A process's failsafe stage as `uav-stack top` shows it: the stage its last failsafe event
/// entered (the state code of its [`uav_runtime::live_stats`] segment).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum FailsafeState {
    /// No failsafe (after `failsafe_left`, and at every start).
    Nominal = 0,
    /// The attitude loop holds the vehicle level at hover thrust (`failsafe_entered`).
    LevelHold = 1,
    /// The attitude loop's open-loop descent (`descent`).
    Descent = 2,
    /// The attitude loop stopped the motors on the ground (`motors_off`).
    MotorsOff = 3,
    /// The plant's actuators do their `actuator_loss` behaviour (`fallback_applied`).
    Fallback = 4,
    /// The plant cut its actuators (`actuators_cut`).
    Cut = 5,
}

impl FailsafeState {
    /// The stage event `kind` enters, if it is a failsafe event.
    pub fn of_event(kind: u32) -> Option<FailsafeState> {
        Some(match kind {
            event::FAILSAFE_LEFT => FailsafeState::Nominal,
            event::FAILSAFE_ENTERED => FailsafeState::LevelHold,
            event::DESCENT => FailsafeState::Descent,
            event::MOTORS_OFF => FailsafeState::MotorsOff,
            event::FALLBACK_APPLIED => FailsafeState::Fallback,
            event::ACTUATORS_CUT => FailsafeState::Cut,
            _ => return None,
        })
    }

    /// The stage of state code `code` (`None` for a code of another build).
    pub fn from_code(code: u32) -> Option<FailsafeState> {
        [
            FailsafeState::Nominal,
            FailsafeState::LevelHold,
            FailsafeState::Descent,
            FailsafeState::MotorsOff,
            FailsafeState::Fallback,
            FailsafeState::Cut,
        ]
        .into_iter()
        .find(|s| *s as u32 == code)
    }

    pub fn name(self) -> &'static str {
        match self {
            FailsafeState::Nominal => "nominal",
            FailsafeState::LevelHold => "level hold",
            FailsafeState::Descent => "descent",
            FailsafeState::MotorsOff => "motors off",
            FailsafeState::Fallback => "fallback",
            FailsafeState::Cut => "cut",
        }
    }
}

/// Whether the flight is over, as a process learnt it from the plant (the flight code of its
/// [`uav_runtime::live_stats`] segment).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum FlightState {
    Flying = 0,
    /// The plant flew the last tick of its `--duration` (`flight_ended`).
    Ended = 1,
    Diverged = 2,
    Crashed = 3,
}

impl FlightState {
    /// The end event `kind` says (`flight_ended`, `diverged`, `crashed`; anything else is not
    /// an end: `Flying`).
    pub fn of_event(kind: u32) -> FlightState {
        match kind {
            event::FLIGHT_ENDED => FlightState::Ended,
            event::DIVERGED => FlightState::Diverged,
            event::CRASHED => FlightState::Crashed,
            _ => FlightState::Flying,
        }
    }

    pub fn from_code(code: u32) -> FlightState {
        match code {
            1 => FlightState::Ended,
            2 => FlightState::Diverged,
            3 => FlightState::Crashed,
            _ => FlightState::Flying,
        }
    }
}

/// The event code of process `name` (`plant`, `position`, `attitude`, `position-b`,
/// `attitude-b`; the supervisor for any other).
pub fn source_of(name: &str) -> u32 {
    match name {
        "plant" => event::SOURCE_PLANT,
        "position" => event::SOURCE_POSITION,
        "attitude" => event::SOURCE_ATTITUDE,
        "position-b" => event::SOURCE_POSITION_B,
        "attitude-b" => event::SOURCE_ATTITUDE_B,
        _ => event::SOURCE_SUPERVISOR,
    }
}

/// The stale-input bit of input `subject` ([`event::INPUT_IMU`] ... [`event::INPUT_ACTUATOR`]).
pub fn input_bit(subject: u32) -> Option<u32> {
    (event::INPUT_IMU..=event::INPUT_ACTUATOR)
        .contains(&subject)
        .then(|| subject - event::INPUT_IMU)
}

/// The names of the inputs a stale-input mask marks.
pub fn stale_inputs(mask: u64) -> impl Iterator<Item = &'static str> {
    (event::INPUT_IMU..=event::INPUT_ACTUATOR)
        .filter(move |s| mask & (1 << (s - event::INPUT_IMU)) != 0)
        .map(event::party)
}

/// The event subject of a quantity of the state.
fn subject_of(q: Quantity) -> u32 {
    match q {
        Quantity::Position => event::STATE_POSITION,
        Quantity::Speed => event::STATE_SPEED,
        Quantity::Rotation => event::STATE_ROTATION,
        Quantity::BodyRate => event::STATE_BODY_RATE,
    }
}

/// The divergence a [`event::DIVERGED`] event reports (its time from its
/// tick, as the plant computed it), or `None` for any other event.
pub fn divergence(e: &Event, rates: &Rates) -> Option<Divergence> {
    if e.kind != event::DIVERGED {
        return None;
    }
    let quantity = [
        Quantity::Position,
        Quantity::Speed,
        Quantity::Rotation,
        Quantity::BodyRate,
    ]
    .into_iter()
    .find(|q| subject_of(*q) == e.subject)?;
    Some(Divergence::new(
        rates.tick_time_s(e.header.tick),
        quantity,
        e.value,
    ))
}

/// The failsafe stages the events record, in order (`summary.json`'s `failsafe_stages`).
pub fn failsafe_stages(events: &[Event], rates: &Rates) -> Vec<FailsafeStage> {
    events
        .iter()
        .filter(|e| {
            matches!(
                e.kind,
                event::FAILSAFE_ENTERED
                    | event::DESCENT
                    | event::MOTORS_OFF
                    | event::FAILSAFE_LEFT
                    | event::FALLBACK_APPLIED
                    | event::ACTUATORS_CUT
            )
        })
        .map(|e| FailsafeStage {
            stage: event::name(e.kind).to_string(),
            source: event::party(e.source).to_string(),
            t_s: rates.tick_time_s(e.header.tick),
            tick: e.header.tick,
            value: e.value,
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_controller_reports_stale_inputs_until_the_plant_says_the_flight_ended() {
        let run = format!("ev{}", std::process::id() % 100_000);
        uav_runtime::ipc::teardown(&run);
        let ipc = Ipc::new(&run, "events-test").unwrap();
        let mut log = ipc.subscriber::<EventTopic>().unwrap();
        let mut attitude = Events::new(&ipc, event::SOURCE_ATTITUDE)
            .unwrap()
            .quiet_after_the_flight(&ipc)
            .unwrap();
        let mut plant = Events::new(&ipc, event::SOURCE_PLANT).unwrap();
        let mut position = Events::new(&ipc, event::SOURCE_POSITION).unwrap();
        let stale = Some(Transition::BecameStale { age_ns: 5_023_000 });
        // What the attitude loop reported (the order across publishers is iceoryx2's).
        let reported = |log: &mut Subscriber<EventTopic>| {
            std::iter::from_fn(|| log.next().unwrap())
                .filter(|e| e.source == event::SOURCE_ATTITUDE)
                .map(|e| (event::name(e.kind), e.value, e.header.tick))
                .collect::<Vec<_>>()
        };
        // A stale input mid-flight (a killed plant says nothing): reported, its age in ms.
        attitude.transition(stale, event::INPUT_IMU, 7);
        attitude.transition(Some(Transition::CameBack), event::INPUT_IMU, 8);
        assert_eq!(
            reported(&mut log),
            [("input_stale", 5.023, 7), ("input_back", 0.0, 8)]
        );
        // Another process's end is not the flight's; the plant's is: nothing after it.
        position.emit(event::FLIGHT_ENDED, event::SOURCE_POSITION, 15.0, 9);
        attitude.transition(stale, event::INPUT_IMU, 9);
        plant.emit(event::FLIGHT_ENDED, event::SOURCE_PLANT, 15.0, 60_000);
        attitude.transition(Some(Transition::CameBack), event::INPUT_IMU, 10);
        attitude.transition(stale, event::INPUT_IMU, 60_000);
        assert_eq!(reported(&mut log), [("input_stale", 5.023, 9)]);
        drop((log, attitude, plant, position, ipc));
        uav_runtime::ipc::teardown(&run);
    }

    #[test]
    fn every_failsafe_stage_has_a_code_of_its_own_and_stale_inputs_a_bit_each() {
        for kind in [
            event::FAILSAFE_LEFT,
            event::FAILSAFE_ENTERED,
            event::DESCENT,
            event::MOTORS_OFF,
            event::FALLBACK_APPLIED,
            event::ACTUATORS_CUT,
        ] {
            let s = FailsafeState::of_event(kind).unwrap();
            assert_eq!(FailsafeState::from_code(s as u32), Some(s));
        }
        assert_eq!(FailsafeState::of_event(event::INPUT_STALE), None);
        let bits = [event::INPUT_SETPOINT, event::INPUT_IMU].map(|s| 1 << input_bit(s).unwrap());
        assert_eq!(
            stale_inputs(bits[0] | bits[1]).collect::<Vec<_>>(),
            ["imu", "setpoint"]
        );
        assert_eq!(input_bit(event::SOURCE_PLANT), None);
        for kind in [event::FLIGHT_ENDED, event::DIVERGED, event::CRASHED] {
            let f = FlightState::of_event(kind);
            assert_ne!(f, FlightState::Flying);
            assert_eq!(FlightState::from_code(f as u32), f);
        }
    }

    #[test]
    fn a_divergence_survives_the_trip_through_an_event() {
        let rates = Rates {
            physics_hz: 4000,
            imu_hz: 1000,
            camera_hz: 50,
            position_hz: 50,
            attitude_hz: 1000,
            log_hz: 200,
        };
        for (q, value) in [
            (Quantity::Position, 1e308),
            (Quantity::Speed, 100.5),
            (Quantity::Rotation, f64::NAN),
            (Quantity::BodyRate, f64::INFINITY),
        ] {
            let tick = 12_859;
            let d = Divergence::new(rates.tick_time_s(tick), q, value);
            let e = Event {
                header: uav_msgs::Header {
                    tick,
                    ..uav_msgs::Header::default()
                },
                kind: event::DIVERGED,
                subject: subject_of(q),
                value,
                ..Event::default()
            };
            let back = divergence(&e, &rates).expect("a divergence");
            assert_eq!(back.to_string(), d.to_string());
            assert_eq!(back.quantity, q);
        }
        let other = Event {
            kind: event::REJECTED,
            ..Event::default()
        };
        assert_eq!(divergence(&other, &rates), None);
    }
}
