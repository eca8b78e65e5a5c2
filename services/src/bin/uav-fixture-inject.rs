//! Test fixture for `tests/faults.rs::malformed_samples_are_rejected_counted_and_harmless`:
//! a second publisher on a control topic of a running stack that sends
//! malformed samples (NaN, infinity, out of range, a non-rotation), spaced
//! so that the consumer's cycle sees each one, then exits.
//!
//! `uav-fixture-inject --run-id ID --topic setpoint|actuator --count N --period-ms P`

use std::time::Duration;

use clap::{Parser, ValueEnum};
use uav_msgs::{Actuator, ActuatorTopic, AttitudeSetpoint, Header, SetpointTopic};
use uav_runtime::clock::now_ns;
use uav_runtime::ipc::{Ipc, Wakeup};

/// Test fixture: publishes malformed samples (NaN, infinity, out of range, a non-rotation) on a
/// control topic of a running stack, as a second publisher, then exits.
#[derive(Parser)]
#[command(name = "uav-fixture-inject")]
struct Cli {
    /// Run id of the running stack.
    #[arg(long, value_name = "ID")]
    run_id: String,
    /// The topic to publish on.
    #[arg(long, value_enum)]
    topic: Target,
    /// Malformed samples to send.
    #[arg(long, value_name = "N", default_value_t = 10)]
    count: u32,
    /// Time between two samples, in milliseconds.
    #[arg(long, value_name = "P", default_value_t = 10)]
    period_ms: u64,
}

/// The control topics the fixture can publish on.
#[derive(Clone, Copy, ValueEnum)]
enum Target {
    /// The position loop's attitude set point, read by the attitude loop.
    Setpoint,
    /// The attitude loop's thrust and torque, read by the plant.
    Actuator,
}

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
    let cli = Cli::parse();
    let (count, period) = (cli.count, Duration::from_millis(cli.period_ms));
    let run = || -> Result<(), String> {
        let ipc = Ipc::new(&cli.run_id, "injector").map_err(|e| e.to_string())?;
        match cli.topic {
            Target::Setpoint => {
                let mut p = ipc
                    .publisher::<SetpointTopic>(Wakeup::Silent)
                    .map_err(|e| e.to_string())?;
                for i in 0..count {
                    p.send(bad_setpoint(i)).map_err(|e| e.to_string())?;
                    std::thread::sleep(period);
                }
            }
            Target::Actuator => {
                let mut p = ipc
                    .publisher::<ActuatorTopic>(Wakeup::Silent)
                    .map_err(|e| e.to_string())?;
                for i in 0..count {
                    p.send(bad_actuator(i)).map_err(|e| e.to_string())?;
                    std::thread::sleep(period);
                }
            }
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
