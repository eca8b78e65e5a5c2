//! A mission: the set point moves from the origin through a list of
//! waypoints and holds each for its time. Each segment is the minimum-jerk
//! rest-to-rest path `p(s) = a + (b - a) (10 s^3 - 15 s^4 + 6 s^5)`,
//! `s = t / T`: position, velocity and acceleration are continuous (the
//! velocity and the acceleration are zero at both ends, where the holds
//! join), and the peak speed, reached mid-segment, is `1.875 |b - a| / T`.
//! `T` is chosen so that the peak speed is the mission's cruise speed.
//!
//! Time is the flight's simulated time (the physics tick), never the wall
//! clock: when the plant stops, the mission waits.

use nalgebra::Vector3;

/// Peak speed of the minimum-jerk profile over its mean speed.
pub const PEAK_OVER_MEAN: f64 = 1.875;

/// One waypoint: where (inertial frame, e3 down) and how long to hold it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Waypoint {
    pub pos_m: Vector3<f64>,
    pub hold_s: f64,
}

/// The set point and its first two derivatives at one time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reference {
    pub pos_m: Vector3<f64>,
    pub vel_m_s: Vector3<f64>,
    pub acc_m_s2: Vector3<f64>,
}

impl Reference {
    /// At rest at `pos_m`.
    pub fn at(pos_m: Vector3<f64>) -> Self {
        Self {
            pos_m,
            vel_m_s: Vector3::zeros(),
            acc_m_s2: Vector3::zeros(),
        }
    }
}

/// One piece of the timeline: a move from `from` to `to` over `[t0, t0 + duration]`,
/// then the hold of `to` until `hold_end_s`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Leg {
    pub from_m: Vector3<f64>,
    pub to_m: Vector3<f64>,
    pub start_s: f64,
    pub duration_s: f64,
    pub hold_end_s: f64,
}

impl Leg {
    /// When the set point arrives at `to_m`.
    pub fn arrive_s(&self) -> f64 {
        self.start_s + self.duration_s
    }
}

/// The mission's timeline, fixed once.
#[derive(Debug, Clone, PartialEq)]
pub struct Mission {
    legs: Vec<Leg>,
    /// Use the reference's acceleration as a feed-forward in the position law.
    pub feed_forward: bool,
}

impl Mission {
    /// From the origin through `waypoints` at peak speed `speed_m_s` (> 0).
    pub fn new(waypoints: &[Waypoint], speed_m_s: f64, feed_forward: bool) -> Self {
        let mut legs = Vec::with_capacity(waypoints.len());
        let (mut at, mut t) = (Vector3::zeros(), 0.0);
        for w in waypoints {
            let duration_s = PEAK_OVER_MEAN * (w.pos_m - at).norm() / speed_m_s;
            let leg = Leg {
                from_m: at,
                to_m: w.pos_m,
                start_s: t,
                duration_s,
                hold_end_s: t + duration_s + w.hold_s,
            };
            legs.push(leg);
            (at, t) = (w.pos_m, leg.hold_end_s);
        }
        Self { legs, feed_forward }
    }

    pub fn legs(&self) -> &[Leg] {
        &self.legs
    }

    /// When the last waypoint's hold ends.
    pub fn end_s(&self) -> f64 {
        self.legs.last().map_or(0.0, |l| l.hold_end_s)
    }

    /// The set point at time `t_s`: the origin before the first leg, the
    /// last waypoint after the end.
    pub fn reference(&self, t_s: f64) -> Reference {
        let Some(leg) = self
            .legs
            .iter()
            .find(|l| t_s < l.hold_end_s)
            .or(self.legs.last())
        else {
            return Reference::at(Vector3::zeros());
        };
        let tau = t_s - leg.start_s;
        if tau <= 0.0 {
            return Reference::at(leg.from_m);
        }
        if tau >= leg.duration_s {
            return Reference::at(leg.to_m);
        }
        let big_t = leg.duration_s;
        let s = tau / big_t;
        let (s2, s3) = (s * s, s * s * s);
        let shape = 10.0 * s3 - 15.0 * s3 * s + 6.0 * s3 * s2;
        let d_shape = (30.0 * s2 - 60.0 * s3 + 30.0 * s2 * s2) / big_t;
        let dd_shape = (60.0 * s - 180.0 * s2 + 120.0 * s3) / (big_t * big_t);
        let d = leg.to_m - leg.from_m;
        Reference {
            pos_m: leg.from_m + d * shape,
            vel_m_s: d * d_shape,
            acc_m_s2: d * dd_shape,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn square() -> Mission {
        let w = |x: f64, y: f64| Waypoint {
            pos_m: Vector3::new(x, y, -2.0),
            hold_s: 1.0,
        };
        Mission::new(&[w(0.0, 0.0), w(3.0, 0.0), w(3.0, 3.0)], 1.5, true)
    }

    #[test]
    fn the_timeline_visits_each_waypoint_for_its_hold() {
        let m = square();
        let legs = m.legs();
        assert_eq!(legs.len(), 3);
        // Origin to (0, 0, -2): 2 m at peak 1.5 m/s is 2.5 s.
        assert!((legs[0].duration_s - 2.5).abs() < 1e-12);
        assert!((legs[1].start_s - 3.5).abs() < 1e-12);
        for l in legs {
            let mid_hold = 0.5 * (l.arrive_s() + l.hold_end_s);
            assert_eq!(m.reference(mid_hold), Reference::at(l.to_m));
        }
        assert_eq!(m.reference(-1.0).pos_m, Vector3::zeros());
        assert_eq!(m.reference(1e6).pos_m, legs[2].to_m);
    }

    #[test]
    fn velocity_and_acceleration_are_the_derivatives_and_continuous() {
        let m = square();
        let h = 1e-5;
        let mut peak: f64 = 0.0;
        let mut t = 0.0;
        while t < m.end_s() + 1.0 {
            let (a, b, c) = (m.reference(t - h), m.reference(t), m.reference(t + h));
            let v_fd = (c.pos_m - a.pos_m) / (2.0 * h);
            let a_fd = (c.vel_m_s - a.vel_m_s) / (2.0 * h);
            assert!((v_fd - b.vel_m_s).norm() < 1e-6, "v at {t}");
            // The jerk jumps where a segment meets a hold: O(jerk h) there.
            assert!((a_fd - b.acc_m_s2).norm() < 2e-4, "a at {t}");
            // No jumps: neighbours within 2 h of the largest slope.
            assert!((c.vel_m_s - a.vel_m_s).norm() < 1e-3 && (c.pos_m - a.pos_m).norm() < 1e-4);
            peak = peak.max(b.vel_m_s.norm());
            t += 0.01;
        }
        assert!(
            (peak - 1.5).abs() < 1e-3,
            "the peak speed is the cruise speed: {peak}"
        );
    }

    #[test]
    fn no_waypoints_is_the_origin() {
        let m = Mission::new(&[], 1.0, true);
        assert_eq!(m.reference(3.0), Reference::at(Vector3::zeros()));
    }
}
