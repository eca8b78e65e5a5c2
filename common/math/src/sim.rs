//! A deterministic single-process simulation of the whole closed loop at
//! configurable rates. Every rate divides the physics rate, so every event
//! falls on a physics tick; at tick `k` (time `k / physics_hz`), in order:
//!
//! 0. the state is checked against the sane envelope ([`crate::envelope`]):
//!    [`Simulation::run`] stops at the first state outside, before it is
//!    sensed or logged;
//! 1. the IMU samples `(R, omega)` and the camera samples `xi` (on their
//!    ticks; with `[sensors]`, noisy, and a camera sample may be lost);
//! 2. the position loop runs on the latest camera sample (on its ticks),
//!    toward the mission's set point at that sample's time; on a tick whose
//!    camera sample was lost it does not run, and its setpoint holds;
//! 3. the attitude loop runs on the latest IMU sample and setpoint;
//! 4. a log row is taken (on log ticks);
//! 5. the world ([`crate::world`]) advances one physics step holding the
//!    latest command (zero-order hold of every command); [`Simulation::run`]
//!    stops at a crash into the ground.
//!
//! The multi-process lockstep mode follows exactly this order, which is why
//! it reproduces this simulation to the last bit.

use nalgebra::{Matrix4, Vector3};

use crate::attitude::AttitudeController;
use crate::envelope::{self, Divergence};
use crate::ground::{Contact, Crash};
use crate::jitter::{Channel, CommandDelays, DelayLine};
use crate::params::{AttitudeGains, PositionGains, Vehicle};
use crate::plant::{ActuatorCommand, RigidBodyState};
use crate::position::{AttitudeSetpoint, PositionController, VirtualState};
use crate::world::{Scenario, World, WorldState};

/// Rates of the simulation, in Hz; each divides `physics_hz`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rates {
    pub physics_hz: u32,
    pub imu_hz: u32,
    pub camera_hz: u32,
    pub position_hz: u32,
    pub attitude_hz: u32,
    /// Rate of the log (truth) rows.
    pub log_hz: u32,
}

impl Rates {
    /// Physics ticks per period of a rate.
    pub fn divisor(&self, hz: u32) -> u64 {
        u64::from(self.physics_hz / hz)
    }

    /// Physics ticks after which every sensor's, loop's and log row's release grid repeats:
    /// the least common multiple of their periods in ticks (every rate divides the physics
    /// rate: a rule of the config).
    pub fn common_period_ticks(&self) -> u64 {
        fn gcd(a: u64, b: u64) -> u64 {
            if b == 0 { a } else { gcd(b, a % b) }
        }
        [
            self.imu_hz,
            self.camera_hz,
            self.log_hz,
            self.attitude_hz,
            self.position_hz,
        ]
        .into_iter()
        .filter(|&hz| hz > 0)
        .map(|hz| self.divisor(hz).max(1))
        .fold(1, |l, p| l / gcd(l, p) * p)
    }

    /// Time of physics tick `k`, computed the same way everywhere.
    pub fn tick_time_s(&self, k: u64) -> f64 {
        k as f64 / f64::from(self.physics_hz)
    }

    /// Time between two ticks, computed the same way everywhere.
    pub fn ticks_to_s(&self, ticks: u64) -> f64 {
        ticks as f64 / f64::from(self.physics_hz)
    }
}

/// One closed-loop configuration.
#[derive(Debug, Clone, PartialEq)]
pub struct SimSetup {
    pub vehicle: Vehicle,
    pub position: PositionGains,
    pub attitude: AttitudeGains,
    pub rates: Rates,
    pub initial: RigidBodyState,
    /// What the flight adds to the paper's (empty: the paper's flight).
    pub scenario: Scenario,
}

/// One log row.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SimRow {
    pub tick: u64,
    pub t_s: f64,
    pub state: RigidBodyState,
    pub virtual_state: VirtualState,
    pub setpoint: AttitudeSetpoint,
    pub command: ActuatorCommand,
    /// The set point at this row's time (the origin without a mission).
    pub reference_m: Vector3<f64>,
}

impl SimRow {
    /// Distance from the set point.
    pub fn position_error_m(&self) -> f64 {
        (self.state.pos_m - self.reference_m).norm()
    }
}

/// What [`Simulation::run`] flew: the log rows up to the end, up to the
/// first state outside the sane envelope (that divergence), or up to a crash
/// into the ground (that crash).
#[derive(Debug, Clone, PartialEq)]
pub struct Flight {
    pub rows: Vec<SimRow>,
    pub diverged: Option<Divergence>,
    pub crashed: Option<Crash>,
}

/// The closed loop, advanced one physics tick at a time.
pub struct Simulation {
    setup: SimSetup,
    world: World,
    position: PositionController,
    attitude: AttitudeController,
    state: WorldState,
    tick: u64,
    imu: (nalgebra::Matrix3<f64>, Vector3<f64>),
    camera: Vector3<f64>,
    /// The tick of the camera sample in `camera`.
    camera_tick: u64,
    last_position_tick: Option<u64>,
    setpoint: AttitudeSetpoint,
    command: ActuatorCommand,
    crashed: Option<Crash>,
    /// The tick of the IMU sample in `imu`.
    imu_tick: u64,
    /// With delays (the jitter simulation), the commands in flight.
    delayed: Option<Box<Delayed>>,
}

/// The jitter simulation's delay lines ([`crate::jitter`]).
struct Delayed {
    delays: CommandDelays,
    setpoints: DelayLine<AttitudeSetpoint>,
    commands: DelayLine<ActuatorCommand>,
}

/// Hands `computed` (if the loop computed something at tick `k`, from its input sample of
/// `sample_tick`) to `slot`, what the next stage uses: at once without simulated delays; with
/// them, through its delay line (it arrives at `max(k, sample_tick + delay)`), which then
/// delivers whatever is due at `k`.
fn hand_over<T: Copy>(
    slot: &mut T,
    line: Option<(&mut DelayLine<T>, &CommandDelays)>,
    channel: Channel,
    sample_tick: u64,
    k: u64,
    computed: Option<T>,
) {
    match line {
        None => {
            if let Some(v) = computed {
                *slot = v;
            }
        }
        Some((line, delays)) => {
            if let Some(v) = computed {
                let arrival = k.max(sample_tick + delays.ticks(channel, sample_tick));
                line.send(sample_tick, arrival, v);
            }
            if let Some(v) = line.deliver(k) {
                *slot = v;
            }
        }
    }
}

impl Simulation {
    /// The closed loop with every setpoint and command delayed as `delays` draws them: a
    /// command computed from the sample at tick `s` takes effect at tick
    /// `max(now, s + drawn delay)`, the newest arrived winning. With zero delays this is
    /// [`Simulation::new`]'s flight to the last bit.
    pub fn with_delays(setup: SimSetup, delays: CommandDelays) -> Self {
        let mut sim = Self::new(setup);
        sim.delayed = Some(Box::new(Delayed {
            delays,
            setpoints: DelayLine::new(),
            commands: DelayLine::new(),
        }));
        sim
    }

    /// Setpoints and commands that arrived after a newer one (the jitter simulation).
    pub fn dropped_commands(&self) -> (u64, u64) {
        self.delayed
            .as_ref()
            .map_or((0, 0), |d| (d.setpoints.dropped(), d.commands.dropped()))
    }

    pub fn new(setup: SimSetup) -> Self {
        let s = setup.initial;
        let world = World::new(setup.vehicle, setup.scenario.clone());
        // Until the first position update (a lost first camera sample): level, the
        // configured yaw, hover thrust, as the attitude loop's failsafe holds it.
        let level_hold = AttitudeSetpoint {
            rd: crate::so3::exp(&Vector3::new(0.0, 0.0, setup.position.yaw_rad)),
            thrust_n: setup.vehicle.hover_thrust_n(),
        };
        // Proposition 1's start, in the error coordinates (the mission starts at the origin).
        let first_error = s.pos_m
            - setup
                .scenario
                .reference(0.0)
                .map_or(Vector3::zeros(), |r| r.pos_m);
        Self {
            position: PositionController::new(setup.position, setup.vehicle, first_error),
            attitude: AttitudeController::new(setup.attitude, &setup.vehicle),
            state: world.start(s),
            world,
            setup,
            tick: 0,
            imu: (s.r, s.omega_rad_s),
            camera: s.pos_m,
            camera_tick: 0,
            last_position_tick: None,
            setpoint: level_hold,
            command: ActuatorCommand::default(),
            crashed: None,
            imu_tick: 0,
            delayed: None,
        }
    }

    pub fn position_controller(&self) -> &PositionController {
        &self.position
    }

    pub fn attitude_controller(&self) -> &AttitudeController {
        &self.attitude
    }

    pub fn state(&self) -> &RigidBodyState {
        &self.state.body
    }

    /// The whole world's state (turbulence, motors, ground contact).
    pub fn world_state(&self) -> &WorldState {
        &self.state
    }

    pub fn setup(&self) -> &SimSetup {
        &self.setup
    }

    /// The crash that ended the flight, if any.
    pub fn crashed(&self) -> Option<Crash> {
        self.crashed
    }

    /// The tick that [`Simulation::step`] runs next.
    pub fn tick(&self) -> u64 {
        self.tick
    }

    /// Step 0 above: the current state against the sane envelope, at the
    /// time of the current tick.
    pub fn check(&self) -> Result<(), Divergence> {
        envelope::check(&self.state.body, self.setup.rates.tick_time_s(self.tick))
    }

    /// Runs tick `k` (steps 1-5 above, without the check); returns the log row on log ticks.
    /// After a crash ([`Simulation::crashed`]) the world no longer moves.
    pub fn step(&mut self) -> Option<SimRow> {
        let rates = self.setup.rates;
        let k = self.tick;
        let on = |hz: u32| k.is_multiple_of(rates.divisor(hz));
        if on(rates.imu_hz) {
            self.imu = self.world.imu(&self.state, k);
            self.imu_tick = k;
        }
        let mut camera_lost = false;
        if on(rates.camera_hz) {
            match self.world.camera(&self.state, k) {
                Some(pos) => (self.camera, self.camera_tick) = (pos, k),
                None => camera_lost = true,
            }
        }
        let setpoint = (on(rates.position_hz) && !camera_lost).then(|| {
            let dt = self
                .last_position_tick
                .map_or(0.0, |last| rates.ticks_to_s(k - last));
            let sc = &self.setup.scenario;
            let reference = sc.law_reference(rates.tick_time_s(self.camera_tick));
            if self.last_position_tick.is_none() {
                // Proposition 1's start from the first sample the loop gets (a later one
                // when the first is lost), in the error coordinates.
                let first_error = self.camera - reference.map_or(Vector3::zeros(), |r| r.pos_m);
                self.position =
                    PositionController::new(self.setup.position, self.setup.vehicle, first_error);
            }
            self.last_position_tick = Some(k);
            self.position
                .update_toward(self.camera, reference.as_ref(), dt)
        });
        let d = self.delayed.as_deref_mut();
        let line = d.map(|d| (&mut d.setpoints, &d.delays));
        hand_over(
            &mut self.setpoint,
            line,
            Channel::Position,
            self.camera_tick,
            k,
            setpoint,
        );
        let command = on(rates.attitude_hz).then(|| ActuatorCommand {
            thrust_n: self.setpoint.thrust_n,
            torque_nm: self
                .attitude
                .torque_nm(&self.setpoint.rd, &self.imu.0, &self.imu.1),
        });
        let d = self.delayed.as_deref_mut();
        let line = d.map(|d| (&mut d.commands, &d.delays));
        hand_over(
            &mut self.command,
            line,
            Channel::Attitude,
            self.imu_tick,
            k,
            command,
        );
        let t_s = rates.tick_time_s(k);
        let row = on(rates.log_hz).then(|| SimRow {
            tick: k,
            t_s,
            state: self.state.body,
            virtual_state: *self.position.state(),
            setpoint: self.setpoint,
            command: self.command,
            reference_m: self
                .setup
                .scenario
                .reference(t_s)
                .map_or(Vector3::zeros(), |r| r.pos_m),
        });
        if self.crashed.is_none() {
            let contact =
                self.world
                    .step(&mut self.state, &self.command, k, t_s, rates.ticks_to_s(1));
            if let Contact::Crashed(c) = contact {
                self.crashed = Some(c);
            }
        }
        self.tick += 1;
        row
    }

    /// Runs until `duration_s` (inclusive of the row at that time), or
    /// until the first state outside the sane envelope, and returns every
    /// log row taken before.
    pub fn run(&mut self, duration_s: f64) -> Flight {
        let last_tick = (duration_s * f64::from(self.setup.rates.physics_hz)).round() as u64;
        let mut rows = Vec::new();
        let diverged = self.run_to(last_tick, &mut rows, || true).err();
        Flight {
            rows,
            diverged,
            crashed: self.crashed,
        }
    }

    /// Runs on from the current tick through `last_tick`, each log row pushed to `rows`, and
    /// stops early: where `go_on()` says no (asked after each log row; a later call goes on
    /// from there, to the same rows), at a crash, or at the first state outside the sane
    /// envelope (`Err`).
    pub fn run_to(
        &mut self,
        last_tick: u64,
        rows: &mut Vec<SimRow>,
        go_on: impl Fn() -> bool,
    ) -> Result<(), Divergence> {
        while self.tick <= last_tick && self.crashed.is_none() {
            self.check()?;
            if let Some(row) = self.step() {
                rows.push(row);
                if !go_on() {
                    break;
                }
            }
        }
        Ok(())
    }
}

/// What the terminal summary of a flight reports.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FlightSummary {
    pub duration_s: f64,
    pub final_position_error_m: f64,
    /// Time after which the position error stays below `settle_band_m`;
    /// `None` if it ends outside.
    pub settling_time_s: Option<f64>,
    pub settle_band_m: f64,
    pub max_tilt_deg: f64,
    pub thrust_min_n: f64,
    pub thrust_max_n: f64,
    pub v_initial: f64,
    pub v_final: f64,
    /// Number of log rows at which `V` rose above the previous row's value.
    pub v_increases: usize,
    /// With a mission: the distance from the moving set point once the
    /// set point has reached the first waypoint.
    pub tracking: Option<Tracking>,
}

/// How closely a mission's set point was followed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Tracking {
    pub max_m: f64,
    pub rms_m: f64,
}

/// The tracking of `rows` from `from_s` on; `None` without rows there.
pub fn tracking(rows: &[SimRow], from_s: f64) -> Option<Tracking> {
    let errors: Vec<f64> = rows
        .iter()
        .filter(|r| r.t_s >= from_s)
        .map(SimRow::position_error_m)
        .collect();
    (!errors.is_empty()).then(|| Tracking {
        max_m: errors.iter().copied().fold(0.0, f64::max),
        rms_m: (errors.iter().map(|e| e * e).sum::<f64>() / errors.len() as f64).sqrt(),
    })
}

/// Band for the settling time: the set-point band used for recovery too.
pub const SETTLE_BAND_M: f64 = 0.05;

/// Summarises log rows; `p4` is the per-axis Lyapunov matrix of section 6.
pub fn summarize(rows: &[SimRow], sim: &Simulation, p4: &Matrix4<f64>) -> FlightSummary {
    // With a mission, V of the error from the set point.
    let v_of = |r: &SimRow| {
        let error = RigidBodyState {
            pos_m: r.state.pos_m - r.reference_m,
            ..r.state
        };
        crate::lyapunov::lyapunov(
            p4,
            sim.position_controller(),
            sim.attitude_controller(),
            &error,
            &r.virtual_state,
        )
    };
    let vs: Vec<f64> = rows.iter().map(v_of).collect();
    let last = rows.last().expect("a flight has at least one row");
    let settling_time_s = match rows
        .iter()
        .rposition(|r| r.position_error_m() >= SETTLE_BAND_M)
    {
        None => Some(0.0),
        Some(i) if i + 1 < rows.len() => Some(rows[i + 1].t_s),
        Some(_) => None,
    };
    FlightSummary {
        duration_s: last.t_s,
        final_position_error_m: last.position_error_m(),
        settling_time_s,
        settle_band_m: SETTLE_BAND_M,
        max_tilt_deg: rows
            .iter()
            .map(|r| crate::so3::tilt_deg(&r.state.r))
            .fold(0.0, f64::max),
        thrust_min_n: rows
            .iter()
            .map(|r| r.command.thrust_n)
            .fold(f64::INFINITY, f64::min),
        thrust_max_n: rows
            .iter()
            .map(|r| r.command.thrust_n)
            .fold(f64::NEG_INFINITY, f64::max),
        v_initial: vs[0],
        v_final: *vs.last().unwrap(),
        v_increases: vs.windows(2).filter(|w| w[1] > w[0]).count(),
        tracking: sim.setup().scenario.mission.as_ref().and_then(|m| {
            let first = m.legs().first()?;
            tracking(rows, first.arrive_s())
        }),
    }
}
