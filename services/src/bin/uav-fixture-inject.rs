//! Test fixture for `tests/faults.rs::malformed_samples_are_rejected_counted_and_harmless`:
//! a second publisher on a control topic of a running stack that sends
//! malformed samples (NaN, infinity, out of range, a non-rotation), spaced
//! so that the consumer's cycle sees each one, then exits.
//!
//! `uav-fixture-inject --run-id ID --topic setpoint|actuator --count N --period-ms P`

use std::time::Duration;

use uav_msgs::{Actuator, ActuatorTopic, AttitudeSetpoint, Header, SetpointTopic};
use uav_runtime::clock::now_ns;
use uav_runtime::ipc::{Ipc, Wakeup};

fn header() -> Header {
    // A fresh sample time, so that only the content is wrong.
    Header {
        sample_ns: now_ns(),
        ..Header::default()
    }
}

const IDENTITY: [f64; 9] = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];

fn bad_setpoint(i: u32) -> AttitudeSetpoint {
    let mut s = AttitudeSetpoint {
        header: header(),
        rd: IDENTITY,
        thrust_n: 9.81,
        ..AttitudeSetpoint::default()
    };
    match i % 5 {
        0 => s.thrust_n = f64::NAN,
        1 => s.rd[1] = f64::INFINITY,
        2 => s.thrust_n = 1.0e6,
        3 => s.rd = [2.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        _ => s.thrust_n = -5.0,
    }
    s
}

fn bad_actuator(i: u32) -> Actuator {
    let mut a = Actuator {
        header: header(),
        thrust_n: 9.81,
        ..Actuator::default()
    };
    match i % 4 {
        0 => a.thrust_n = f64::NAN,
        1 => a.torque_nm[0] = f64::NEG_INFINITY,
        2 => a.torque_nm[2] = 1.0e12,
        _ => a.thrust_n = 1.0e9,
    }
    a
}

fn main() -> std::process::ExitCode {
    let args: Vec<String> = std::env::args().collect();
    let arg = |flag: &str| {
        args.iter()
            .position(|a| a == flag)
            .and_then(|i| args.get(i + 1))
            .cloned()
            .unwrap_or_default()
    };
    let count: u32 = arg("--count").parse().unwrap_or(10);
    let period = Duration::from_millis(arg("--period-ms").parse().unwrap_or(10));
    let run = || -> Result<(), String> {
        let ipc = Ipc::new(&arg("--run-id"), "injector").map_err(|e| e.to_string())?;
        match arg("--topic").as_str() {
            "setpoint" => {
                let mut p = ipc
                    .publisher::<SetpointTopic>(Wakeup::Silent)
                    .map_err(|e| e.to_string())?;
                for i in 0..count {
                    p.send(bad_setpoint(i)).map_err(|e| e.to_string())?;
                    std::thread::sleep(period);
                }
            }
            "actuator" => {
                let mut p = ipc
                    .publisher::<ActuatorTopic>(Wakeup::Silent)
                    .map_err(|e| e.to_string())?;
                for i in 0..count {
                    p.send(bad_actuator(i)).map_err(|e| e.to_string())?;
                    std::thread::sleep(period);
                }
            }
            other => return Err(format!("--topic {other}: setpoint or actuator")),
        }
        Ok(())
    };
    match run() {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("uav-fixture-inject: {e}");
            std::process::ExitCode::from(1)
        }
    }
}
