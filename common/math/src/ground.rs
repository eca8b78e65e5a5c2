//! A flat ground at `z = z_m` (e3 down: the ground is below when `z_m > 0`).
//! Reaching it descending faster than the touchdown speed is a crash, which
//! ends the flight; slower is a landing: the ground then stops the body (no
//! descent into it, no sliding: a skid's friction), until the thrust lifts it
//! off. The contact is found at the end of each physics step; the time and
//! descent speed of a touchdown are interpolated inside the step.

use std::fmt;

use nalgebra::Vector3;

use crate::plant::RigidBodyState;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ground {
    pub z_m: f64,
    pub touchdown_speed_m_s: f64,
}

/// A touchdown faster than the limit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Crash {
    /// Time of the contact (interpolated inside the step).
    pub t_s: f64,
    /// The tick whose step reached the ground.
    pub tick: u64,
    /// Descent speed at the contact.
    pub speed_m_s: f64,
    pub limit_m_s: f64,
}

impl fmt::Display for Crash {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "crashed at t = {:.4} s: touched the ground descending at {:.3} m/s \
             (ground.touchdown_speed_m_s = {})",
            self.t_s, self.speed_m_s, self.limit_m_s
        )
    }
}

/// What one step did at the ground.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Contact {
    /// Not touching.
    Airborne,
    /// Touched it this step, slowly enough: now resting on it.
    Landed {
        speed_m_s: f64,
    },
    /// Resting on it (already touching before this step).
    Resting,
    Crashed(Crash),
}

impl Ground {
    /// The contact of a step from `before` (at `t_s`, tick `tick`) to `after` (`dt_s` later),
    /// which it corrects in place when the body rests on the ground.
    pub fn contact(
        &self,
        before: &RigidBodyState,
        after: &mut RigidBodyState,
        t_s: f64,
        tick: u64,
        dt_s: f64,
    ) -> Contact {
        if after.pos_m.z < self.z_m {
            return Contact::Airborne;
        }
        let resting = before.pos_m.z >= self.z_m;
        let contact = if resting {
            Contact::Resting
        } else {
            // Where in the step it crossed, linearly; the descent speed there.
            let f =
                ((self.z_m - before.pos_m.z) / (after.pos_m.z - before.pos_m.z)).clamp(0.0, 1.0);
            let speed_m_s = before.vel_m_s.z + f * (after.vel_m_s.z - before.vel_m_s.z);
            if speed_m_s > self.touchdown_speed_m_s {
                return Contact::Crashed(Crash {
                    t_s: t_s + f * dt_s,
                    tick,
                    speed_m_s,
                    limit_m_s: self.touchdown_speed_m_s,
                });
            }
            Contact::Landed { speed_m_s }
        };
        after.pos_m.z = self.z_m;
        after.vel_m_s = Vector3::zeros();
        contact
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::params::Vehicle;
    use crate::plant::{ActuatorCommand, Plant};
    use nalgebra::Matrix3;

    fn fall(ground: Ground, thrust_n: f64) -> (Vec<Contact>, RigidBodyState, f64) {
        let v = Vehicle {
            mass_kg: 1.0,
            gravity_m_s2: 9.81,
            inertia_kg_m2: Vector3::new(0.0082, 0.0082, 0.0148),
        };
        let plant = Plant::new(v);
        let mut s = RigidBodyState {
            pos_m: Vector3::zeros(),
            vel_m_s: Vector3::zeros(),
            r: Matrix3::identity(),
            omega_rad_s: Vector3::zeros(),
        };
        let cmd = ActuatorCommand {
            thrust_n,
            torque_nm: Vector3::zeros(),
        };
        let dt = 2.5e-4;
        let mut seen = Vec::new();
        for k in 0..40_000u64 {
            let mut next = plant.step(&s, &cmd, dt);
            let c = ground.contact(&s, &mut next, k as f64 * dt, k, dt);
            s = next;
            if c != Contact::Airborne && seen.last() != Some(&c) {
                seen.push(c);
            }
            if matches!(c, Contact::Crashed(_)) {
                break;
            }
        }
        (seen, s, dt)
    }

    #[test]
    fn a_free_fall_hits_the_ground_when_sqrt_2h_over_g_says() {
        let h = 6.0;
        let (seen, _, dt) = fall(
            Ground {
                z_m: h,
                touchdown_speed_m_s: 1.0,
            },
            0.0,
        );
        let Contact::Crashed(c) = seen[0] else {
            panic!("{seen:?}")
        };
        let t = (2.0 * h / 9.81).sqrt();
        assert!((c.t_s - t).abs() < dt, "{} vs {t}", c.t_s);
        assert!(
            (c.speed_m_s - 9.81 * t).abs() < 9.81 * dt,
            "{}",
            c.speed_m_s
        );
        assert!(c.to_string().contains("crashed at t = "));
    }

    #[test]
    fn a_slow_descent_lands_and_rests() {
        // 95 % of hover thrust: 0.49 m/s^2 down; 0.1 m takes 0.64 s and
        // arrives at 0.31 m/s, below the 1 m/s limit.
        let (seen, s, _) = fall(
            Ground {
                z_m: 0.1,
                touchdown_speed_m_s: 1.0,
            },
            0.95 * 9.81,
        );
        let Contact::Landed { speed_m_s } = seen[0] else {
            panic!("{seen:?}")
        };
        assert!(
            (speed_m_s - (2.0f64 * 0.4905 * 0.1).sqrt()).abs() < 1e-3,
            "{speed_m_s}"
        );
        assert_eq!(seen[1], Contact::Resting);
        assert_eq!(s.pos_m.z, 0.1);
        assert_eq!(s.vel_m_s, Vector3::zeros());
    }

    #[test]
    fn thrust_lifts_off_a_resting_body() {
        let g = Ground {
            z_m: 0.0,
            touchdown_speed_m_s: 1.0,
        };
        let at_rest = RigidBodyState {
            pos_m: Vector3::zeros(),
            vel_m_s: Vector3::zeros(),
            r: Matrix3::identity(),
            omega_rad_s: Vector3::zeros(),
        };
        let mut up = at_rest;
        up.pos_m.z = -1e-6;
        up.vel_m_s.z = -0.01;
        assert_eq!(
            g.contact(&at_rest, &mut up, 0.0, 0, 1e-3),
            Contact::Airborne
        );
    }
}
