//! The sane envelope of a flight. A state whose position `|xi|` exceeds
//! [`MAX_POSITION_M`], whose speed `|v|` exceeds [`MAX_SPEED_M_S`], or with
//! any non-finite entry (position, velocity, `R`, `omega`) has diverged: the
//! flight is over, and what it would go on to compute is not a result.
//!
//! [`check`] is a few comparisons and never allocates, so that a physics
//! loop can call it every step; only a state that fails it pays for the
//! description ([`Divergence`]).

use std::fmt;

use nalgebra::Vector3;

use crate::plant::RigidBodyState;

/// Largest distance from the origin (the set point) of a sane flight, m.
pub const MAX_POSITION_M: f64 = 1.0e3;
/// Largest speed of a sane flight, m/s.
pub const MAX_SPEED_M_S: f64 = 100.0;

/// The part of the state that left the envelope.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Quantity {
    /// `|xi|`, m.
    Position,
    /// `|v|`, m/s.
    Speed,
    /// An entry of `R` (only finiteness is checked).
    Rotation,
    /// An entry of `omega`, rad/s (only finiteness is checked).
    BodyRate,
}

impl Quantity {
    /// Words for the message and the logs.
    pub fn name(self) -> &'static str {
        match self {
            Quantity::Position => "position",
            Quantity::Speed => "speed",
            Quantity::Rotation => "rotation",
            Quantity::BodyRate => "body rate",
        }
    }

    /// Unit of the value, `""` for the rotation's entries.
    pub fn unit(self) -> &'static str {
        match self {
            Quantity::Position => "m",
            Quantity::Speed => "m/s",
            Quantity::Rotation => "",
            Quantity::BodyRate => "rad/s",
        }
    }

    /// The bound on the value: [`MAX_POSITION_M`], [`MAX_SPEED_M_S`], or
    /// `f64::INFINITY` where only finiteness is checked.
    pub fn limit(self) -> f64 {
        match self {
            Quantity::Position => MAX_POSITION_M,
            Quantity::Speed => MAX_SPEED_M_S,
            Quantity::Rotation | Quantity::BodyRate => f64::INFINITY,
        }
    }
}

/// Where and how a flight left the envelope.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Divergence {
    /// Simulated time of the first state outside, s.
    pub t_s: f64,
    pub quantity: Quantity,
    /// The magnitude (position, speed) or the first non-finite entry.
    pub value: f64,
    /// [`Quantity::limit`].
    pub limit: f64,
}

impl Divergence {
    pub fn new(t_s: f64, quantity: Quantity, value: f64) -> Self {
        Self {
            t_s,
            quantity,
            value,
            limit: quantity.limit(),
        }
    }
}

impl fmt::Display for Divergence {
    /// `diverged at t = 3.215 s: speed 1.2e2 m/s beyond 100 m/s`, or
    /// `diverged at t = 0.051 s: body rate NaN rad/s: not finite`.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let q = self.quantity;
        let space = if q.unit().is_empty() { "" } else { " " };
        write!(f, "diverged at t = {:.3} s: {} ", self.t_s, q.name())?;
        if self.value.is_finite() {
            write!(
                f,
                "{}{space}{unit} beyond {}{space}{unit}",
                beside(self.value, self.limit),
                self.limit,
                unit = q.unit()
            )
        } else {
            write!(f, "{}{space}{}: not finite", self.value, q.unit())
        }
    }
}

/// `value` in scientific notation with as few digits as tell it from
/// `limit` (at least two: `1.2e2`, `1.00003e2` beside 100).
fn beside(value: f64, limit: f64) -> String {
    (1..=16)
        .map(|p| (format!("{value:.p$e}"), format!("{limit:.p$e}")))
        .find(|(v, l)| v != l)
        .map_or_else(|| format!("{value:e}"), |(v, _)| v)
}

/// `|v|` without overflow for huge entries (`1e308` stays `1e308`); NaN if
/// an entry is NaN, infinity if one is infinite.
fn magnitude(v: &Vector3<f64>) -> f64 {
    let a = v.amax();
    if v.iter().any(|x| x.is_nan()) {
        f64::NAN
    } else if a == 0.0 || a.is_infinite() {
        a
    } else {
        a * (v / a).norm()
    }
}

/// `|v| <= limit`, false for a NaN entry.
#[inline]
fn within(v: &Vector3<f64>, limit: f64) -> bool {
    v.norm_squared() <= limit * limit
}

/// The first quantity outside the envelope (position, speed, rotation,
/// body rate, in this order), if any.
#[inline]
fn outside(s: &RigidBodyState) -> Option<Quantity> {
    if !within(&s.pos_m, MAX_POSITION_M) {
        Some(Quantity::Position)
    } else if !within(&s.vel_m_s, MAX_SPEED_M_S) {
        Some(Quantity::Speed)
    } else if !s.r.iter().all(|x| x.is_finite()) {
        Some(Quantity::Rotation)
    } else if !s.omega_rad_s.iter().all(|x| x.is_finite()) {
        Some(Quantity::BodyRate)
    } else {
        None
    }
}

/// `Ok` for a state inside the envelope; else the first quantity outside
/// at time `t_s`.
#[inline]
pub fn check(s: &RigidBodyState, t_s: f64) -> Result<(), Divergence> {
    match outside(s) {
        None => Ok(()),
        Some(q) => Err(describe(s, q, t_s)),
    }
}

/// The [`Divergence`] of quantity `q` of a state that failed [`check`].
#[cold]
fn describe(s: &RigidBodyState, q: Quantity, t_s: f64) -> Divergence {
    let first_non_finite = |xs: &[f64]| {
        xs.iter()
            .copied()
            .find(|x| !x.is_finite())
            .unwrap_or(f64::NAN)
    };
    let value = match q {
        Quantity::Position => magnitude(&s.pos_m),
        Quantity::Speed => magnitude(&s.vel_m_s),
        Quantity::Rotation => first_non_finite(s.r.as_slice()),
        Quantity::BodyRate => first_non_finite(s.omega_rad_s.as_slice()),
    };
    Divergence::new(t_s, q, value)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Matrix3;

    fn hover() -> RigidBodyState {
        RigidBodyState {
            pos_m: Vector3::new(1.0, -1.0, 0.5),
            vel_m_s: Vector3::new(0.0, 2.0, 0.0),
            r: Matrix3::identity(),
            omega_rad_s: Vector3::new(0.1, 0.0, 0.0),
        }
    }

    fn diverged(f: impl Fn(&mut RigidBodyState), t_s: f64) -> Divergence {
        let mut s = hover();
        f(&mut s);
        check(&s, t_s).expect_err("outside the envelope")
    }

    #[test]
    fn a_state_inside_the_envelope_passes_up_to_the_limits() {
        assert_eq!(check(&hover(), 0.0), Ok(()));
        let mut s = hover();
        s.pos_m = Vector3::new(0.0, 0.0, MAX_POSITION_M);
        s.vel_m_s = Vector3::new(-MAX_SPEED_M_S, 0.0, 0.0);
        s.omega_rad_s = Vector3::new(1e12, 0.0, 0.0);
        assert_eq!(check(&s, 0.0), Ok(()));
    }

    #[test]
    fn a_speed_beyond_100_m_s_is_named_with_the_time() {
        let d = diverged(|s| s.vel_m_s = Vector3::new(0.0, 72.0, 96.0), 3.215);
        assert_eq!(d.quantity, Quantity::Speed);
        assert_eq!(d.value, 120.0);
        assert_eq!(d.limit, MAX_SPEED_M_S);
        assert_eq!(
            d.to_string(),
            "diverged at t = 3.215 s: speed 1.2e2 m/s beyond 100 m/s"
        );
    }

    #[test]
    fn a_huge_position_is_measured_without_overflow() {
        let d = diverged(|s| s.pos_m = Vector3::new(1e308, 0.0, 0.0), 0.0);
        assert_eq!(d.quantity, Quantity::Position);
        assert_eq!(d.value, 1e308);
        assert_eq!(
            d.to_string(),
            "diverged at t = 0.000 s: position 1.0e308 m beyond 1000 m"
        );
        let d = diverged(|s| s.pos_m = Vector3::new(3e3, 4e3, 0.0), 1.0);
        assert_eq!(d.value, 5e3);
    }

    #[test]
    fn a_value_just_past_its_limit_is_shown_with_the_digits_that_tell_them_apart() {
        let d = diverged(|s| s.vel_m_s = Vector3::new(100.003, 0.0, 0.0), 15.414);
        assert_eq!(
            d.to_string(),
            "diverged at t = 15.414 s: speed 1.00003e2 m/s beyond 100 m/s"
        );
    }

    #[test]
    fn a_non_finite_entry_anywhere_is_a_divergence() {
        type Corrupt = fn(&mut RigidBodyState);
        let cases: [(Corrupt, Quantity, &str); 5] = [
            (
                |s| s.pos_m.y = f64::NAN,
                Quantity::Position,
                "position NaN m: not finite",
            ),
            (
                |s| s.vel_m_s.z = f64::NEG_INFINITY,
                Quantity::Speed,
                "speed inf m/s: not finite",
            ),
            (
                |s| s.r[(1, 2)] = f64::NAN,
                Quantity::Rotation,
                "rotation NaN: not finite",
            ),
            (
                |s| s.omega_rad_s.x = f64::INFINITY,
                Quantity::BodyRate,
                "body rate inf rad/s: not finite",
            ),
            (
                |s| s.omega_rad_s.z = f64::NAN,
                Quantity::BodyRate,
                "body rate NaN rad/s: not finite",
            ),
        ];
        for (corrupt, quantity, words) in cases {
            let d = diverged(corrupt, 0.25);
            assert_eq!(d.quantity, quantity, "{d}");
            assert_eq!(d.to_string(), format!("diverged at t = 0.250 s: {words}"));
        }
    }

    #[test]
    fn the_position_is_named_first_when_everything_is_lost() {
        let d = diverged(
            |s| {
                s.pos_m.x = f64::NAN;
                s.vel_m_s.x = f64::NAN;
                s.r[(0, 0)] = f64::NAN;
                s.omega_rad_s.x = f64::NAN;
            },
            1.0,
        );
        assert_eq!(d.quantity, Quantity::Position);
    }
}
