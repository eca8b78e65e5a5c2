//! Test fixture for `tests/fuzz.rs`: a second publisher on a control topic of a running stack
//! that sends seeded random malformed samples, spaced by `--period-ms`, then waits
//! `--linger-ms` (its publisher alive, so that the consumer drains the last ones) and exits.
//!
//! Every sample breaks at least one rule of `services/src/loops/validate.rs` (real time, the
//! default vehicle's limits): a valid sample is drawn, one to three malformations are applied
//! (NaN or an infinity in any field, a value beyond its range, a matrix that is not orthonormal
//! or a reflection), and the fixture checks the result with the validator itself, drawing
//! again in the (rare) case a malformation happened to leave the sample valid.
//!
//! `uav-fixture-inject --run-id ID --topic imu|camera|setpoint|actuator --count N
//! --period-ms P --seed S --linger-ms L`

use std::time::Duration;

use clap::{Parser, ValueEnum};
use nalgebra::Vector3;
use uav_msgs::{
    Actuator, ActuatorTopic, AttitudeSetpoint, Camera, CameraTopic, Header, Imu, ImuTopic,
    SetpointTopic, Topic,
};
use uav_runtime::clock::now_ns;
use uav_runtime::ipc::{Ipc, IpcError, Wakeup};
use uav_services::loops::validate::{self, Limits};

/// Test fixture: publishes seeded random malformed samples on a control topic of a running
/// stack, as a second publisher, then exits.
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
    /// Seed of the malformations (the same seed sends the same samples).
    #[arg(long, value_name = "S", default_value_t = 1)]
    seed: u64,
    /// Time to stay alive after the last sample, in milliseconds.
    #[arg(long, value_name = "L", default_value_t = 500)]
    linger_ms: u64,
}

/// The control topics the fixture can publish on.
#[derive(Clone, Copy, ValueEnum)]
enum Target {
    /// The plant's attitude measurement, read by the attitude loop.
    Imu,
    /// The plant's position measurement, read by the position loop.
    Camera,
    /// The position loop's attitude set point, read by the attitude loop.
    Setpoint,
    /// The attitude loop's thrust and torque, read by the plant.
    Actuator,
}

/// One way to break a sample of type `M`.
type Corruption<'a, M> = dyn Fn(&mut Draw, &mut M) + 'a;

/// SplitMix64: a small seeded generator, enough to spread the malformations.
struct Draw(u64);

impl Draw {
    fn u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1).
    fn unit(&mut self) -> f64 {
        (self.u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    fn below(&mut self, n: usize) -> usize {
        (self.u64() % n as u64) as usize
    }

    fn sign(&mut self) -> f64 {
        if self.u64() & 1 == 0 { 1.0 } else { -1.0 }
    }

    /// A magnitude beyond `limit`: `limit` times 1.01 to 1e10, log-uniform.
    fn beyond(&mut self, limit: f64) -> f64 {
        limit * 1.01 * 10f64.powf(10.0 * self.unit())
    }

    /// NaN, +inf or -inf.
    fn non_finite(&mut self) -> f64 {
        [f64::NAN, f64::INFINITY, f64::NEG_INFINITY][self.below(3)]
    }

    fn vector(&mut self, scale: f64) -> [f64; 3] {
        [0; 3].map(|_| scale * (2.0 * self.unit() - 1.0))
    }

    fn rotation(&mut self) -> [f64; 9] {
        let theta = Vector3::from(self.vector(3.0));
        uav_math::so3::to_row_major(&uav_math::so3::exp(&theta))
    }

    /// One to three of `corruptions` applied to `m`.
    fn corrupt<M>(&mut self, m: &mut M, corruptions: &[&Corruption<'_, M>]) {
        for _ in 0..=self.below(3) {
            corruptions[self.below(corruptions.len())](self, m);
        }
    }
}

/// A matrix that is not a rotation: an entry shifted, the whole scaled, or a reflection
/// (orthonormal, det -1).
fn break_rotation(d: &mut Draw, r: &mut [f64; 9]) {
    match d.below(3) {
        0 => r[d.below(9)] += d.sign() * (1e-3 + d.unit()),
        1 => r
            .iter_mut()
            .for_each(|x| *x *= 1.0 + d.sign() * (1e-3 + 0.5 * d.unit())),
        _ => {
            let row = 3 * d.below(3);
            r[row..row + 3].iter_mut().for_each(|x| *x = -*x);
        }
    }
}

fn header() -> Header {
    // A fresh sample time, so that only the content is wrong.
    Header {
        sample_ns: now_ns(),
        ..Header::default()
    }
}

fn bad_imu(d: &mut Draw) -> Imu {
    let mut m = Imu {
        header: header(),
        r: d.rotation(),
        omega_rad_s: d.vector(5.0),
    };
    d.corrupt(
        &mut m,
        &[
            &|d, m: &mut Imu| m.r[d.below(9)] = d.non_finite(),
            &|d, m: &mut Imu| m.omega_rad_s[d.below(3)] = d.non_finite(),
            &|d, m: &mut Imu| {
                m.omega_rad_s[d.below(3)] = d.sign() * d.beyond(validate::MAX_RATE_RAD_S)
            },
            &|d, m: &mut Imu| break_rotation(d, &mut m.r),
        ],
    );
    m
}

fn bad_camera(d: &mut Draw) -> Camera {
    let mut m = Camera {
        header: header(),
        pos_m: d.vector(3.0),
    };
    d.corrupt(
        &mut m,
        &[
            &|d, m: &mut Camera| m.pos_m[d.below(3)] = d.non_finite(),
            &|d, m: &mut Camera| {
                m.pos_m[d.below(3)] = d.sign() * d.beyond(validate::MAX_POSITION_M)
            },
        ],
    );
    m
}

fn bad_setpoint(d: &mut Draw, limits: &Limits) -> AttitudeSetpoint {
    let mut m = AttitudeSetpoint {
        header: header(),
        rd: d.rotation(),
        thrust_n: 9.81 + d.unit(),
        q_m: d.vector(2.0),
        w_m: d.vector(2.0),
        replica: 0,
    };
    type S = AttitudeSetpoint;
    d.corrupt(
        &mut m,
        &[
            &|d, m: &mut S| m.rd[d.below(9)] = d.non_finite(),
            &|d, m: &mut S| m.thrust_n = d.non_finite(),
            &|d, m: &mut S| m.q_m[d.below(3)] = d.non_finite(),
            &|d, m: &mut S| m.w_m[d.below(3)] = d.non_finite(),
            &|d, m: &mut S| m.thrust_n = -d.beyond(1e-3),
            &|d, m: &mut S| m.thrust_n = d.beyond(limits.thrust_max_n),
            &|d, m: &mut S| break_rotation(d, &mut m.rd),
        ],
    );
    m
}

fn bad_actuator(d: &mut Draw, limits: &Limits) -> Actuator {
    let mut m = Actuator {
        header: header(),
        thrust_n: 9.81 + d.unit(),
        torque_nm: d.vector(0.01),
        ..Actuator::default()
    };
    d.corrupt(
        &mut m,
        &[
            &|d, m: &mut Actuator| m.thrust_n = d.non_finite(),
            &|d, m: &mut Actuator| m.torque_nm[d.below(3)] = d.non_finite(),
            &|d, m: &mut Actuator| m.thrust_n = -d.beyond(1e-3),
            &|d, m: &mut Actuator| m.thrust_n = d.beyond(limits.thrust_max_n),
            &|d, m: &mut Actuator| {
                m.torque_nm[d.below(3)] = d.sign() * d.beyond(limits.torque_max_nm)
            },
        ],
    );
    m
}

/// Draws with `bad` until the sample fails `valid`, so that every sample sent is malformed.
fn malformed<M>(d: &mut Draw, bad: impl Fn(&mut Draw) -> M, valid: impl Fn(&M) -> bool) -> M {
    loop {
        let m = bad(d);
        if !valid(&m) {
            return m;
        }
    }
}

/// Sends `count` samples made by `make`, one every `period`, then keeps the publisher alive
/// for `linger` (its last samples stay readable while the consumer drains them).
fn send_all<T: Topic>(
    ipc: &Ipc,
    (count, period, linger): (u32, Duration, Duration),
    mut make: impl FnMut() -> T::Msg,
) -> Result<(), IpcError> {
    let mut p = ipc.publisher::<T>(Wakeup::Silent)?;
    for _ in 0..count {
        p.send(make())?;
        std::thread::sleep(period);
    }
    std::thread::sleep(linger);
    Ok(())
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    let pace = (
        cli.count,
        Duration::from_millis(cli.period_ms),
        Duration::from_millis(cli.linger_ms),
    );
    let limits = Limits::for_vehicle(&uav_config::Config::default().vehicle());
    let mut d = Draw(cli.seed);
    let mut run = || -> Result<(), IpcError> {
        let ipc = Ipc::new(&cli.run_id, "injector")?;
        let d = &mut d;
        match cli.topic {
            Target::Imu => {
                send_all::<ImuTopic>(&ipc, pace, || malformed(d, bad_imu, validate::imu))?
            }
            Target::Camera => {
                send_all::<CameraTopic>(&ipc, pace, || malformed(d, bad_camera, validate::camera))?
            }
            Target::Setpoint => send_all::<SetpointTopic>(&ipc, pace, || {
                malformed(
                    d,
                    |d| bad_setpoint(d, &limits),
                    |m| validate::setpoint(m, &limits),
                )
            })?,
            Target::Actuator => send_all::<ActuatorTopic>(&ipc, pace, || {
                malformed(
                    d,
                    |d| bad_actuator(d, &limits),
                    |m| validate::actuator(m, &limits),
                )
            })?,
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
