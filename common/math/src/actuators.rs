//! What the motors do with a command: saturation (thrust between a minimum
//! and a maximum, each torque axis within a bound), then a first-order lag
//! of time constant `tau` between the saturated command and what acts on
//! the body. Per physics step of `h` the plant applies the motors' output
//! at the start of the step, held over it, and the output then moves
//! exactly as the lag's solution for a held input:
//! `u(k+1) = c + (u(k) - c) exp(-h / tau)`, `c` the saturated command.

use nalgebra::Vector3;

use crate::plant::ActuatorCommand;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Actuators {
    /// `[min, max]` thrust (N).
    pub thrust_limit_n: [f64; 2],
    /// Largest torque magnitude per body axis (N m).
    pub torque_limit_nm: Vector3<f64>,
    /// Motor time constant; 0 is no lag.
    pub time_constant_s: f64,
}

impl Actuators {
    /// The command within the limits.
    pub fn saturate(&self, cmd: &ActuatorCommand) -> ActuatorCommand {
        let [lo, hi] = self.thrust_limit_n;
        ActuatorCommand {
            thrust_n: cmd.thrust_n.clamp(lo, hi),
            torque_nm: cmd
                .torque_nm
                .zip_map(&self.torque_limit_nm, |t, lim| t.clamp(-lim, lim)),
        }
    }

    /// The motors' output `dt_s` after `output`, driven by the (saturated) command `target`.
    pub fn respond(
        &self,
        output: &ActuatorCommand,
        target: &ActuatorCommand,
        dt_s: f64,
    ) -> ActuatorCommand {
        if self.time_constant_s == 0.0 {
            return *target;
        }
        let keep = (-dt_s / self.time_constant_s).exp();
        ActuatorCommand {
            thrust_n: target.thrust_n + (output.thrust_n - target.thrust_n) * keep,
            torque_nm: target.torque_nm + (output.torque_nm - target.torque_nm) * keep,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn motors(tau: f64) -> Actuators {
        Actuators {
            thrust_limit_n: [1.0, 15.0],
            torque_limit_nm: Vector3::new(0.1, 0.2, 0.05),
            time_constant_s: tau,
        }
    }

    #[test]
    fn saturation_holds_each_limit() {
        let a = motors(0.0);
        let wild = ActuatorCommand {
            thrust_n: 40.0,
            torque_nm: Vector3::new(-3.0, 0.15, 0.01),
        };
        let s = a.saturate(&wild);
        assert_eq!(s.thrust_n, 15.0);
        assert_eq!(s.torque_nm, Vector3::new(-0.1, 0.15, 0.01));
        assert_eq!(a.saturate(&ActuatorCommand::default()).thrust_n, 1.0);
    }

    #[test]
    fn the_lag_step_response_is_one_minus_the_exponential() {
        let tau = 0.02;
        let a = motors(tau);
        let dt = 2.5e-4;
        let target = ActuatorCommand {
            thrust_n: 10.0,
            torque_nm: Vector3::new(0.1, 0.0, 0.0),
        };
        let mut out = ActuatorCommand::default();
        for k in 1..=400 {
            out = a.respond(&out, &target, dt);
            let expected = 1.0 - (-(k as f64) * dt / tau).exp();
            assert!((out.thrust_n / 10.0 - expected).abs() < 1e-12, "{k}");
            assert!((out.torque_nm.x / 0.1 - expected).abs() < 1e-12);
        }
        // One time constant in: 63.2 %.
        let mut out = ActuatorCommand::default();
        for _ in 0..80 {
            out = a.respond(&out, &target, dt);
        }
        assert!((out.thrust_n - 6.3212).abs() < 1e-4, "{}", out.thrust_n);
        assert_eq!(motors(0.0).respond(&out, &target, dt), target);
    }
}
