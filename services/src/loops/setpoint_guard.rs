//! The attitude loop's failsafe for a stale setpoint (the position loop dead): level, the
//! last yaw, hover thrust, entered and left with an event.

use nalgebra::Vector3;
use uav_math::position::AttitudeSetpoint as MathSetpoint;
use uav_math::so3::exp;
use uav_msgs::{AttitudeSetpoint, event};

use crate::loops::freshness::Freshness;
use crate::loops::messages;

/// Yaw of a desired attitude: heading of its first axis.
fn yaw_of(rd: &[f64; 9]) -> f64 {
    rd[3].atan2(rd[0])
}

/// Chooses the setpoint the law uses: the fresh one, or the failsafe one
/// (level, the last yaw, hover thrust) when it is stale or missing.
pub struct SetpointGuard {
    yaw_rad: f64,
    hover_n: f64,
    in_failsafe: bool,
}

impl SetpointGuard {
    /// Starts out of the failsafe, holding `yaw_rad` until a setpoint says otherwise.
    pub fn new(yaw_rad: f64, hover_n: f64) -> Self {
        Self {
            yaw_rad,
            hover_n,
            in_failsafe: false,
        }
    }

    fn level_hold(&self) -> MathSetpoint {
        MathSetpoint {
            rd: exp(&Vector3::new(0.0, 0.0, self.yaw_rad)),
            thrust_n: self.hover_n,
        }
    }

    /// The setpoint, the header of the sample behind it, and the failsafe
    /// event to report if it was just entered or left (kind, age in ms).
    pub fn choose(
        &mut self,
        f: Freshness<AttitudeSetpoint>,
    ) -> (MathSetpoint, uav_msgs::Header, Option<(u32, f64)>) {
        match f {
            Freshness::Fresh(sp) => {
                self.yaw_rad = yaw_of(&sp.rd);
                let left =
                    std::mem::take(&mut self.in_failsafe).then_some((event::FAILSAFE_LEFT, 0.0));
                (messages::setpoint(&sp), sp.header, left)
            }
            Freshness::Stale { last, age_ns } => {
                let entered =
                    (!self.in_failsafe).then_some((event::FAILSAFE_ENTERED, age_ns as f64 * 1e-6));
                self.in_failsafe = true;
                (self.level_hold(), last.header, entered)
            }
            Freshness::Missing => (self.level_hold(), uav_msgs::Header::default(), None),
        }
    }
}
