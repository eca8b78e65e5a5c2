//! Conversions between the wire types of `uav-msgs` (flat arrays) and the
//! math types of `uav-math` (nalgebra).

use nalgebra::{Matrix3, Vector3};
use uav_math::plant::{ActuatorCommand, RigidBodyState};
use uav_math::position::AttitudeSetpoint as MathSetpoint;
use uav_math::so3::{from_row_major, to_row_major};
use uav_math::world::WorldState;
use uav_msgs::{Actuator, AttitudeSetpoint, Camera, Header, Imu, PlantSaved, Truth};

/// A header for a message computed from the sensor sample of `tick` taken at `sample_ns`;
/// `seq`, `publish_ns` and `instance` are stamped by the publisher.
pub fn header(tick: u64, sample_ns: u64) -> Header {
    Header {
        seq: 0,
        publish_ns: 0,
        sample_ns,
        tick,
        instance: 0,
    }
}

/// An IMU sample: the measured attitude and body rate.
pub fn imu(measured: &(Matrix3<f64>, Vector3<f64>), tick: u64, sample_ns: u64) -> Imu {
    Imu {
        header: header(tick, sample_ns),
        r: to_row_major(&measured.0),
        omega_rad_s: measured.1.into(),
    }
}

/// A camera sample: the measured position.
pub fn camera(pos_m: &Vector3<f64>, tick: u64, sample_ns: u64) -> Camera {
    Camera {
        header: header(tick, sample_ns),
        pos_m: (*pos_m).into(),
    }
}

pub fn truth(
    s: &RigidBodyState,
    cmd: &ActuatorCommand,
    t_s: f64,
    tick: u64,
    sample_ns: u64,
) -> Truth {
    Truth {
        header: header(tick, sample_ns),
        t_s,
        pos_m: s.pos_m.into(),
        vel_m_s: s.vel_m_s.into(),
        r: to_row_major(&s.r),
        omega_rad_s: s.omega_rad_s.into(),
        thrust_n: cmd.thrust_n,
        torque_nm: cmd.torque_nm.into(),
    }
}

pub fn imu_rotation(m: &Imu) -> Matrix3<f64> {
    from_row_major(&m.r)
}

pub fn setpoint_msg(
    sp: &MathSetpoint,
    q: &Vector3<f64>,
    w: &Vector3<f64>,
    h: Header,
) -> AttitudeSetpoint {
    AttitudeSetpoint {
        header: h,
        rd: to_row_major(&sp.rd),
        thrust_n: sp.thrust_n,
        q_m: (*q).into(),
        w_m: (*w).into(),
        replica: 0,
    }
}

pub fn setpoint(m: &AttitudeSetpoint) -> MathSetpoint {
    MathSetpoint {
        rd: from_row_major(&m.rd),
        thrust_n: m.thrust_n,
    }
}

pub fn command(m: &Actuator) -> ActuatorCommand {
    ActuatorCommand {
        thrust_n: m.thrust_n,
        torque_nm: Vector3::from(m.torque_nm),
    }
}

/// The plant's world and held command at `tick`, saved at `saved_ns`, for its state store.
pub fn saved(tick: u64, w: &WorldState, cmd: &ActuatorCommand, saved_ns: u64) -> PlantSaved {
    let s = &w.body;
    PlantSaved {
        valid: 1,
        tick,
        saved_ns,
        pos_m: s.pos_m.into(),
        vel_m_s: s.vel_m_s.into(),
        r: to_row_major(&s.r),
        omega_rad_s: s.omega_rad_s.into(),
        thrust_n: cmd.thrust_n,
        torque_nm: cmd.torque_nm.into(),
        gust_m_s: w.gust_m_s.into(),
        motor_thrust_n: w.motors.thrust_n,
        motor_torque_nm: w.motors.torque_nm.into(),
        on_ground: u64::from(w.on_ground),
    }
}

pub fn restored(p: &PlantSaved) -> (WorldState, ActuatorCommand) {
    (
        WorldState {
            body: RigidBodyState {
                pos_m: Vector3::from(p.pos_m),
                vel_m_s: Vector3::from(p.vel_m_s),
                r: from_row_major(&p.r),
                omega_rad_s: Vector3::from(p.omega_rad_s),
            },
            gust_m_s: Vector3::from(p.gust_m_s),
            motors: ActuatorCommand {
                thrust_n: p.motor_thrust_n,
                torque_nm: Vector3::from(p.motor_torque_nm),
            },
            on_ground: p.on_ground == 1,
        },
        ActuatorCommand {
            thrust_n: p.thrust_n,
            torque_nm: Vector3::from(p.torque_nm),
        },
    )
}
