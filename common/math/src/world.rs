//! The vehicle in its world: the rigid body of [`crate::plant`] with what a
//! scenario adds around it (the air of [`crate::wind`], the motors of
//! [`crate::actuators`], the ground of [`crate::ground`]) stepped together,
//! and what its [`crate::sensors`] report. With an empty [`Scenario`] it is
//! exactly the paper's plant: still air, perfect sensors, unlimited
//! instantaneous actuators, no ground.
//!
//! The single-process simulation and the multi-process plant both step a
//! [`World`], so the two fly the same physics; everything random is drawn
//! from seeds and physics ticks, and everything that evolves is in
//! [`WorldState`] (which the plant saves), so lockstep equals `sim` and a
//! restarted plant continues the same world.

use nalgebra::{Matrix3, Vector3};

use crate::actuators::Actuators;
use crate::ground::{Contact, Ground};
use crate::mission::{Mission, Reference};
use crate::params::Vehicle;
use crate::plant::{ActuatorCommand, Air, Plant, RigidBodyState};
use crate::sensors::Sensors;
use crate::wind::Wind;

/// What a flight adds to the paper's: every part optional, none by default.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Scenario {
    pub mission: Option<Mission>,
    pub wind: Option<Wind>,
    pub sensors: Option<Sensors>,
    pub actuators: Option<Actuators>,
    pub ground: Option<Ground>,
}

impl Scenario {
    /// The set point at time `t_s`; `None` without a mission (the origin, at rest).
    pub fn reference(&self, t_s: f64) -> Option<Reference> {
        self.mission.as_ref().map(|m| m.reference(t_s))
    }

    /// The set point as law (15) tracks it at time `t_s`: the reference, with its acceleration
    /// zeroed when the mission says `feed_forward = false`; `None` without a mission.
    pub fn law_reference(&self, t_s: f64) -> Option<Reference> {
        let m = self.mission.as_ref()?;
        let r = m.reference(t_s);
        Some(if m.feed_forward {
            r
        } else {
            Reference {
                acc_m_s2: Vector3::zeros(),
                ..r
            }
        })
    }

    /// Whether the camera sample of `tick` is lost.
    pub fn camera_dropped(&self, tick: u64) -> bool {
        self.sensors.is_some_and(|s| s.camera_dropped(tick))
    }
}

/// Everything of the world that evolves.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WorldState {
    pub body: RigidBodyState,
    /// The turbulence (zero without wind).
    pub gust_m_s: Vector3<f64>,
    /// What the motors produce (the command itself without `[actuators]`).
    pub motors: ActuatorCommand,
    /// Resting on the ground.
    pub on_ground: bool,
}

/// The physics and the sensors of one flight.
#[derive(Debug, Clone)]
pub struct World {
    plant: Plant,
    scenario: Scenario,
}

impl World {
    pub fn new(vehicle: Vehicle, scenario: Scenario) -> Self {
        Self {
            plant: Plant::new(vehicle),
            scenario,
        }
    }

    pub fn scenario(&self) -> &Scenario {
        &self.scenario
    }

    /// The world at the start of a flight from `body`: the turbulence drawn
    /// from its stationary law, the motors at hover thrust (the vehicle is
    /// flying when the flight starts).
    pub fn start(&self, body: RigidBodyState) -> WorldState {
        WorldState {
            body,
            gust_m_s: self
                .scenario
                .wind
                .map_or(Vector3::zeros(), |w| w.initial_gust()),
            motors: ActuatorCommand {
                thrust_n: self.plant.vehicle().hover_thrust_n(),
                torque_nm: Vector3::zeros(),
            },
            on_ground: self.scenario.ground.is_some_and(|g| body.pos_m.z >= g.z_m),
        }
    }

    /// The IMU sample of tick `tick`: attitude and body rate.
    pub fn imu(&self, w: &WorldState, tick: u64) -> (Matrix3<f64>, Vector3<f64>) {
        match &self.scenario.sensors {
            None => (w.body.r, w.body.omega_rad_s),
            Some(s) => s.imu(&w.body, tick),
        }
    }

    /// The camera sample of tick `tick`, `None` if it is lost.
    pub fn camera(&self, w: &WorldState, tick: u64) -> Option<Vector3<f64>> {
        match &self.scenario.sensors {
            None => Some(w.body.pos_m),
            Some(s) => s.camera(&w.body, tick),
        }
    }

    /// One physics step of `dt_s` from tick `tick` (at `t_s`) holding `cmd`: the motors
    /// saturate the command and act with their output at the start of the step; the air is
    /// held; the ground stops or ends the flight. Returns the contact with the ground.
    pub fn step(
        &self,
        w: &mut WorldState,
        cmd: &ActuatorCommand,
        tick: u64,
        t_s: f64,
        dt_s: f64,
    ) -> Contact {
        let sc = &self.scenario;
        let (target, acting) = match &sc.actuators {
            None => (*cmd, *cmd),
            Some(a) => (a.saturate(cmd), w.motors),
        };
        let air = sc.wind.map(|wind| Air {
            velocity_m_s: wind.air_m_s(&w.gust_m_s),
            drag_n_s_m: wind.drag_n_s_m,
        });
        let mut next = self.plant.step_in(&w.body, &acting, air.as_ref(), dt_s);
        let contact = match &sc.ground {
            None => Contact::Airborne,
            Some(g) => g.contact(&w.body, &mut next, t_s, tick, dt_s),
        };
        w.body = next;
        w.on_ground = matches!(contact, Contact::Landed { .. } | Contact::Resting);
        w.motors = match &sc.actuators {
            None => target,
            Some(a) => a.respond(&w.motors, &target, dt_s),
        };
        if let Some(wind) = &sc.wind {
            w.gust_m_s = wind.next_gust(&w.gust_m_s, tick, dt_s);
        }
        contact
    }
}
