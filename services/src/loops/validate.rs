//! Checks of incoming samples. A sample with NaN, infinity or a value out
//! of its physical range is rejected, counted and treated as missing. The
//! ranges are wide (physically absurd values, not saturation): they catch a
//! broken producer without ever touching a real command.

use uav_math::params::Vehicle;
use uav_msgs::{Actuator, AttitudeSetpoint, Camera, Imu, PlantSaved, PositionSaved};

/// Largest position magnitude accepted (m).
pub const MAX_POSITION_M: f64 = 1.0e4;
/// Largest body rate accepted (rad/s).
pub const MAX_RATE_RAD_S: f64 = 1.0e3;
/// Largest thrust accepted, as a multiple of `m g`.
pub const MAX_THRUST_G: f64 = 10.0;
/// Largest angular acceleration a torque may ask for (rad/s^2): the torque
/// bound is this times the largest principal inertia.
pub const MAX_ANGULAR_ACCEL: f64 = 1.0e6;
/// Largest `|R^T R - I|` entry accepted for a rotation.
pub const ROTATION_TOLERANCE: f64 = 1.0e-6;

/// The bounds for one vehicle.
#[derive(Debug, Clone, Copy)]
pub struct Limits {
    pub thrust_max_n: f64,
    pub torque_max_nm: f64,
}

impl Limits {
    pub fn for_vehicle(v: &Vehicle) -> Self {
        Self {
            thrust_max_n: MAX_THRUST_G * v.hover_thrust_n(),
            torque_max_nm: MAX_ANGULAR_ACCEL * v.inertia_kg_m2.max(),
        }
    }
}

fn finite(values: &[f64]) -> bool {
    values.iter().all(|x| x.is_finite())
}

fn norm(v: &[f64]) -> f64 {
    v.iter().map(|x| x * x).sum::<f64>().sqrt()
}

fn rotation(r: &[f64; 9]) -> bool {
    let m = uav_math::so3::from_row_major(r);
    finite(r)
        && uav_math::so3::orthonormality_error(&m) <= ROTATION_TOLERANCE
        && m.determinant() > 0.0
}

pub fn imu(m: &Imu) -> bool {
    rotation(&m.r) && finite(&m.omega_rad_s) && norm(&m.omega_rad_s) <= MAX_RATE_RAD_S
}

pub fn camera(m: &Camera) -> bool {
    finite(&m.pos_m) && norm(&m.pos_m) <= MAX_POSITION_M
}

/// A plant state read back from its store: finite, a rotation, inside the sane envelope (a
/// corrupted store must not be flown on).
pub fn plant_saved(p: &PlantSaved) -> bool {
    let (world, cmd) = crate::loops::messages::restored(p);
    let scalars = [cmd.thrust_n, world.motors.thrust_n];
    rotation(&p.r)
        && finite(&scalars)
        && finite(&p.torque_nm)
        && finite(&p.gust_m_s)
        && finite(&p.motor_torque_nm)
        && p.on_ground <= 1
        && uav_math::envelope::check(&world.body, 0.0).is_ok()
}

/// Saved virtual states read back from their store: finite, and positions inside the sane
/// envelope.
pub fn position_saved(p: &PositionSaved) -> bool {
    [p.q_m, p.w_m, p.held_pos_m]
        .iter()
        .all(|v| finite(v) && norm(v) <= MAX_POSITION_M)
}

pub fn setpoint(m: &AttitudeSetpoint, limits: &Limits) -> bool {
    rotation(&m.rd)
        && m.thrust_n.is_finite()
        && (0.0..=limits.thrust_max_n).contains(&m.thrust_n)
        && finite(&m.q_m)
        && finite(&m.w_m)
}

pub fn actuator(m: &Actuator, limits: &Limits) -> bool {
    m.thrust_n.is_finite()
        && (0.0..=limits.thrust_max_n).contains(&m.thrust_n)
        && finite(&m.torque_nm)
        && norm(&m.torque_nm) <= limits.torque_max_nm
}

/// The rules a consumer applies, by mode.
///
/// * **Real time**: every rule above: the form (finite, rotations that are rotations) and the
///   physical ranges.
/// * **Lockstep**: the form only. Lockstep must equal `uav-stack sim`, and `sim` applies
///   whatever its laws compute until the state leaves the sane envelope: the position law is
///   not saturated (with `eps = 5` the setpoints reach 136 N, above 10 m g, before the speed
///   leaves the envelope) and the envelope bounds no body rate (`eps = 0.004` asks for
///   3.8e16 N m before its state turns non-finite), so a range rule would reject the genuine
///   sample of a tick, and the lockstep stack would wait for it forever. The form always
///   holds for a sample computed from a state inside the envelope: the state is finite, `R` is
///   re-orthonormalized every physics step, the sensor noise is a rotation `exp(hat(n))` and a
///   finite offset, `R^d` is built from orthonormal axes (the scenario tests fly noisy sensors
///   in lockstep against `sim`).
#[derive(Debug, Clone, Copy)]
pub enum Rules {
    Realtime(Limits),
    Lockstep,
}

impl Rules {
    pub fn imu(&self, m: &Imu) -> bool {
        match self {
            Rules::Realtime(_) => imu(m),
            Rules::Lockstep => rotation(&m.r) && finite(&m.omega_rad_s),
        }
    }

    pub fn camera(&self, m: &Camera) -> bool {
        match self {
            Rules::Realtime(_) => camera(m),
            Rules::Lockstep => finite(&m.pos_m),
        }
    }

    pub fn setpoint(&self, m: &AttitudeSetpoint) -> bool {
        match self {
            Rules::Realtime(limits) => setpoint(m, limits),
            Rules::Lockstep => {
                rotation(&m.rd) && m.thrust_n.is_finite() && finite(&m.q_m) && finite(&m.w_m)
            }
        }
    }

    pub fn actuator(&self, m: &Actuator) -> bool {
        match self {
            Rules::Realtime(limits) => actuator(m, limits),
            Rules::Lockstep => m.thrust_n.is_finite() && finite(&m.torque_nm),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn limits() -> Limits {
        Limits {
            thrust_max_n: 98.1,
            torque_max_nm: 14_800.0,
        }
    }

    fn good_setpoint() -> AttitudeSetpoint {
        AttitudeSetpoint {
            rd: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            thrust_n: 9.81,
            ..AttitudeSetpoint::default()
        }
    }

    #[test]
    fn a_good_setpoint_passes_and_each_corruption_is_rejected() {
        assert!(setpoint(&good_setpoint(), &limits()));
        let corrupt: [fn(&mut AttitudeSetpoint); 6] = [
            |s| s.thrust_n = f64::NAN,
            |s| s.thrust_n = f64::INFINITY,
            |s| s.thrust_n = -1.0,
            |s| s.thrust_n = 1e6,
            |s| s.rd[4] = 1.1,
            |s| s.q_m[0] = f64::NAN,
        ];
        for c in corrupt {
            let mut s = good_setpoint();
            c(&mut s);
            assert!(!setpoint(&s, &limits()), "{s:?}");
        }
    }

    fn good_imu() -> Imu {
        Imu {
            r: uav_math::so3::to_row_major(&uav_math::so3::exp(&nalgebra::Vector3::new(
                0.3, -0.2, 1.0,
            ))),
            omega_rad_s: [1.0, -2.0, 0.5],
            ..Imu::default()
        }
    }

    #[test]
    fn a_good_imu_sample_passes_and_each_corruption_is_rejected() {
        assert!(imu(&good_imu()));
        let corrupt: [fn(&mut Imu); 7] = [
            |m| m.r[2] = f64::NAN,
            |m| m.r[4] *= 1.01,
            |m| m.r = [-1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            |m| m.r = [0.0; 9],
            |m| m.omega_rad_s[0] = f64::NAN,
            |m| m.omega_rad_s[2] = f64::INFINITY,
            |m| m.omega_rad_s[1] = 2.0 * MAX_RATE_RAD_S,
        ];
        for c in corrupt {
            let mut m = good_imu();
            c(&mut m);
            assert!(!imu(&m), "{m:?}");
        }
    }

    #[test]
    fn a_good_camera_sample_passes_and_each_corruption_is_rejected() {
        let good = Camera {
            pos_m: [1.0, -2.0, 0.5],
            ..Camera::default()
        };
        assert!(camera(&good));
        for bad in [
            [f64::NAN, 0.0, 0.0],
            [0.0, f64::NEG_INFINITY, 0.0],
            [0.0, 0.0, 2.0 * MAX_POSITION_M],
        ] {
            assert!(!camera(&Camera { pos_m: bad, ..good }), "{bad:?}");
        }
    }

    #[test]
    fn noisy_sensors_of_a_scenario_are_never_rejected() {
        // The scenario's noise (a random rotation of R, gyro noise and bias, camera noise) is
        // what a real sensor reports: the validators must let it through.
        let text = "[sensors]\ngyro_noise_rad_s = 0.05\ngyro_bias_rad_s = [0.02, -0.01, 0.0]\n\
                    attitude_noise_rad = 0.02\ncamera_noise_m = 0.1\ncamera_dropout = 0.3\n";
        let config = uav_config::Config::from_toml(text).unwrap();
        let world = uav_math::world::World::new(config.vehicle(), config.scenario());
        let mut state = world.start(config.initial_state());
        state.body.r = uav_math::so3::exp(&nalgebra::Vector3::new(0.4, -0.3, 2.0));
        for tick in 0..20_000 {
            let (r, omega) = world.imu(&state, tick);
            let m = Imu {
                r: uav_math::so3::to_row_major(&r),
                omega_rad_s: omega.into(),
                ..Imu::default()
            };
            assert!(imu(&m), "tick {tick}: {m:?}");
            assert!(Rules::Lockstep.imu(&m), "tick {tick}: {m:?}");
            if let Some(pos) = world.camera(&state, tick) {
                assert!(camera(&Camera {
                    pos_m: pos.into(),
                    ..Camera::default()
                }));
            }
        }
    }

    #[test]
    fn a_corrupted_saved_state_is_not_resumed_from() {
        let config = uav_config::Config::default();
        let world = uav_math::world::World::new(config.vehicle(), config.scenario());
        let good = crate::loops::messages::saved(
            7,
            &world.start(config.initial_state()),
            &Default::default(),
            1,
        );
        assert!(plant_saved(&good));
        let corrupt: [fn(&mut PlantSaved); 6] = [
            |p| p.pos_m[0] = f64::NAN,
            |p| p.vel_m_s[2] = 1e9,
            |p| p.r[0] = 2.0,
            |p| p.thrust_n = f64::INFINITY,
            |p| p.gust_m_s[1] = f64::NAN,
            |p| p.on_ground = 7,
        ];
        for c in corrupt {
            let mut p = good;
            c(&mut p);
            assert!(!plant_saved(&p), "{p:?}");
        }
        let v = PositionSaved {
            valid: 1,
            q_m: [1.0, 2.0, 3.0],
            ..PositionSaved::default()
        };
        assert!(position_saved(&v));
        assert!(!position_saved(&PositionSaved {
            w_m: [f64::NAN, 0.0, 0.0],
            ..v
        }));
        assert!(!position_saved(&PositionSaved {
            held_pos_m: [0.0, 0.0, 1e9],
            ..v
        }));
    }

    #[test]
    fn lockstep_takes_what_sim_flies_out_of_range_but_never_a_malformed_sample() {
        let lockstep = Rules::Lockstep;
        // What the divergence tests' flights send before their state leaves the envelope.
        let strong = AttitudeSetpoint {
            thrust_n: 136.4,
            ..good_setpoint()
        };
        assert!(!setpoint(&strong, &limits()) && lockstep.setpoint(&strong));
        let huge = Actuator {
            thrust_n: 9.81,
            torque_nm: [3.8e16, -2.1e16, 7.8e11],
            ..Actuator::default()
        };
        assert!(!actuator(&huge, &limits()) && lockstep.actuator(&huge));
        let spin = Imu {
            omega_rad_s: [5.0e3, 0.0, 0.0],
            ..good_imu()
        };
        assert!(!imu(&spin) && lockstep.imu(&spin));
        // The form: finite, rotations that are rotations.
        assert!(!lockstep.setpoint(&AttitudeSetpoint {
            w_m: [0.0, f64::NAN, 0.0],
            ..good_setpoint()
        }));
        let mut reflected = good_imu();
        reflected.r[0] = -reflected.r[0];
        reflected.r[3] = -reflected.r[3];
        reflected.r[6] = -reflected.r[6];
        assert!(!lockstep.imu(&reflected));
        assert!(!lockstep.actuator(&Actuator {
            torque_nm: [0.0, 0.0, f64::INFINITY],
            ..huge
        }));
        assert!(!lockstep.camera(&Camera {
            pos_m: [f64::NAN, 0.0, 0.0],
            ..Camera::default()
        }));
        // And whatever real time accepts, lockstep accepts.
        let realtime = Rules::Realtime(limits());
        assert!(realtime.setpoint(&good_setpoint()) && lockstep.setpoint(&good_setpoint()));
        assert!(realtime.imu(&good_imu()) && lockstep.imu(&good_imu()));
    }

    #[test]
    fn a_reflection_is_not_a_rotation() {
        let mut s = good_setpoint();
        s.rd[0] = -1.0;
        assert!(!setpoint(&s, &limits()));
    }

    #[test]
    fn actuator_torque_and_thrust_bounds() {
        let mut a = Actuator {
            thrust_n: 9.81,
            torque_nm: [5.5, 5.5, 0.5],
            ..Actuator::default()
        };
        assert!(actuator(&a, &limits()));
        a.torque_nm[1] = 1e9;
        assert!(!actuator(&a, &limits()));
        a.torque_nm[1] = f64::NEG_INFINITY;
        assert!(!actuator(&a, &limits()));
    }
}
