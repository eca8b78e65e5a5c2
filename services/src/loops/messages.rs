//! Conversions between the wire types of `uav-msgs` (flat arrays) and the
//! math types of `uav-math` (nalgebra).

use nalgebra::{Matrix3, Vector3};
use uav_math::plant::{ActuatorCommand, RigidBodyState};
use uav_math::position::AttitudeSetpoint as MathSetpoint;
use uav_math::so3::{from_row_major, to_row_major};
use uav_msgs::{Actuator, AttitudeSetpoint, Camera, Header, Imu, PlantSaved, Truth};

/// A header for a message computed from the sensor sample of `tick` taken at `sample_ns`;
/// `seq` and `publish_ns` are stamped by the publisher.
pub fn header(tick: u64, sample_ns: u64) -> Header {
    Header {
        seq: 0,
        publish_ns: 0,
        sample_ns,
        tick,
    }
}

pub fn imu(s: &RigidBodyState, tick: u64, sample_ns: u64) -> Imu {
    Imu {
        header: header(tick, sample_ns),
        r: to_row_major(&s.r),
        omega_rad_s: s.omega_rad_s.into(),
    }
}

pub fn camera(s: &RigidBodyState, tick: u64, sample_ns: u64) -> Camera {
    Camera {
        header: header(tick, sample_ns),
        pos_m: s.pos_m.into(),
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

/// The plant's state and held command, for its state store.
pub fn saved(tick: u64, s: &RigidBodyState, cmd: &ActuatorCommand) -> PlantSaved {
    PlantSaved {
        valid: 1,
        tick,
        pos_m: s.pos_m.into(),
        vel_m_s: s.vel_m_s.into(),
        r: uav_math::so3::to_row_major(&s.r),
        omega_rad_s: s.omega_rad_s.into(),
        thrust_n: cmd.thrust_n,
        torque_nm: cmd.torque_nm.into(),
    }
}

pub fn restored(p: &PlantSaved) -> (RigidBodyState, ActuatorCommand) {
    (
        RigidBodyState {
            pos_m: Vector3::from(p.pos_m),
            vel_m_s: Vector3::from(p.vel_m_s),
            r: uav_math::so3::from_row_major(&p.r),
            omega_rad_s: Vector3::from(p.omega_rad_s),
        },
        ActuatorCommand {
            thrust_n: p.thrust_n,
            torque_nm: Vector3::from(p.torque_nm),
        },
    )
}
