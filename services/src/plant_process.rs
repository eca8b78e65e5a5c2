//! `uav-plant`: integrates the rigid body at the physics rate holding the
//! latest actuator command, and publishes the IMU, the camera and the truth
//! on their ticks. Per physics tick `k`, the order of `uav-math`'s `sim`:
//! sensors of tick `k`, the command to hold, the truth row, one step.

use uav_math::plant::{ActuatorCommand, Plant};
use uav_msgs::{ActuatorTopic, CameraTopic, ImuTopic, TruthTopic};
use uav_runtime::clock::now_ns;
use uav_runtime::config::Trigger;
use uav_runtime::ipc::Wakeup;
use uav_runtime::periodic::Periodic;
use uav_runtime::shutdown::stop_requested;

use crate::exit::CommandError;
use crate::process::{Mode, ProcessArgs, ProcessStats, ipc_err, start};
use crate::wait::wait_for;
use crate::wire;

/// Wake-ups the consumer needs: events in lockstep and for an event trigger.
fn wakeup(mode: Mode, consumer: Trigger) -> Wakeup {
    if mode == Mode::Lockstep || consumer == Trigger::Event {
        Wakeup::Notify
    } else {
        Wakeup::Silent
    }
}

pub fn run(args: &ProcessArgs) -> Result<(), CommandError> {
    let s = start("plant", args)?;
    let err = ipc_err("plant");
    let cfg = &s.config;
    let rates = cfg.rates();
    let mut imu_pub = s
        .ipc
        .publisher::<ImuTopic>(wakeup(args.mode, cfg.attitude.trigger))
        .map_err(&err)?;
    let mut cam_pub = s
        .ipc
        .publisher::<CameraTopic>(wakeup(args.mode, cfg.position.trigger))
        .map_err(&err)?;
    let mut truth_pub = s
        .ipc
        .publisher::<TruthTopic>(Wakeup::Silent)
        .map_err(&err)?;
    let mut act_sub = s.ipc.subscriber::<ActuatorTopic>().map_err(&err)?;
    let act_listener = match args.mode {
        Mode::Lockstep => Some(s.ipc.listener::<ActuatorTopic>().map_err(&err)?),
        Mode::Realtime => None,
    };
    let plant = Plant::new(cfg.vehicle());
    let dt_s = rates.ticks_to_s(1);
    let period_ns = 1_000_000_000 / u64::from(rates.physics_hz);
    let last_tick = args
        .duration
        .map(|d| (d * f64::from(rates.physics_hz)).round() as u64);
    let (imu_div, cam_div, truth_div, att_div) = (
        rates.divisor(rates.imu_hz),
        rates.divisor(rates.camera_hz),
        rates.divisor(rates.log_hz),
        rates.divisor(rates.attitude_hz),
    );
    let mut state = cfg.initial_state();
    // Before the first command arrives, real time holds hover thrust; in
    // lockstep the first command is always waited for.
    let mut cmd = ActuatorCommand {
        thrust_n: cfg.vehicle().hover_thrust_n(),
        ..ActuatorCommand::default()
    };
    let mut stats = ProcessStats::new(&s);
    let mut periodic = Periodic::new(period_ns, s.t0_ns, cfg.realtime.spin_us * 1000);
    let mut tick: u64 = 0;
    while !stop_requested() && last_tick.is_none_or(|last| tick <= last) {
        let sample_ns = match args.mode {
            Mode::Realtime => {
                let release = periodic.wait();
                stats.cycle(release.start_ns);
                stats.skipped_releases += release.skipped;
                // Physics keeps up with the clock through skipped releases,
                // and the flight log keeps every truth row.
                while tick < release.index {
                    if tick.is_multiple_of(truth_div) {
                        let at_ns = s.t0_ns + tick * period_ns;
                        truth_pub
                            .send(wire::truth(
                                &state,
                                &cmd,
                                rates.tick_time_s(tick),
                                tick,
                                at_ns,
                            ))
                            .map_err(&err)?;
                    }
                    state = plant.step(&state, &cmd, dt_s);
                    tick += 1;
                }
                release.release_ns
            }
            Mode::Lockstep => {
                let now = now_ns();
                stats.cycle(now);
                now
            }
        };
        if tick.is_multiple_of(imu_div) {
            imu_pub
                .send(wire::imu(&state, tick, sample_ns))
                .map_err(&err)?;
        }
        if tick.is_multiple_of(cam_div) {
            cam_pub
                .send(wire::camera(&state, tick, sample_ns))
                .map_err(&err)?;
        }
        match &act_listener {
            None => {
                if let Some(a) = act_sub.latest().map_err(&err)? {
                    cmd = wire::command(&a);
                }
            }
            Some(listener) if tick.is_multiple_of(att_div) => {
                // Lockstep: the command computed from this tick's samples.
                let answer = wait_for(
                    &mut act_sub,
                    listener,
                    |a| a.header.tick == tick,
                    &[&imu_pub, &cam_pub],
                );
                match answer.map_err(&err)? {
                    Some(a) => cmd = wire::command(&a),
                    None => break, // stopped while waiting
                }
            }
            Some(_) => {}
        }
        if tick.is_multiple_of(truth_div) {
            let t_s = rates.tick_time_s(tick);
            truth_pub
                .send(wire::truth(&state, &cmd, t_s, tick, sample_ns))
                .map_err(&err)?;
            stats.published += 1;
        }
        state = plant.step(&state, &cmd, dt_s);
        tick += 1;
    }
    stats.finish(args.out.as_deref())
}
