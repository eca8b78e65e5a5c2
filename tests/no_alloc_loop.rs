//! The attitude loop's steady-state cycle allocates nothing of its own after
//! its warm-up: real iceoryx2 ports (IMU and setpoint in, actuator out),
//! input validation and age checks, the poll of its live-parameter server, the law (35), the timing histograms and
//! their hand-off to the writer thread of the loop's files (every 1000 cycles
//! here, on a clock that advances 1 ms per cycle). A counting global allocator
//! (this test binary only) sees every allocation of the loop's thread; the
//! writer thread's own (compression, files) are its business.
//!
//! iceoryx2 0.10 itself allocates exactly one small block per sent sample:
//! `Publisher::loan_uninit` wraps each sample's shared state in a heap `Arc`
//! (`ChunkMutSharedState::new`; upstream issue eclipse-iceoryx/iceoryx2#101,
//! "Introduce `Rc` with custom allocator", is open). The test counts the
//! sends and asserts that they are the only allocations.

use std::sync::atomic::Ordering;

use nalgebra::Vector3;
use uav_config::Config;
use uav_math::attitude::AttitudeController;
use uav_msgs::{Actuator, ActuatorTopic, AttitudeSetpoint, Header, Imu, ImuTopic, SetpointTopic};
use uav_report::run_files::CycleCounts;
use uav_runtime::clock::now_ns;
use uav_runtime::ipc::{Ipc, Wakeup};
use uav_runtime::latency::LoopTimer;
use uav_services::events::Events;
use uav_services::loops::arbiter::Arbiter;
use uav_services::loops::freshness::{Freshness, Input};
use uav_services::loops::live_params::LiveParams;
use uav_services::loops::timing_files::TimingFiles;
use uav_services::loops::validate::{self, Limits};

#[path = "support/counting_alloc.rs"]
mod counting_alloc;
use counting_alloc::{ALLOCS, COUNTING};

const IDENTITY: [f64; 9] = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];

#[test]
fn an_attitude_cycle_allocates_nothing_but_iceoryx2s_one_block_per_send() {
    let run_id = format!("na{}", std::process::id() % 100_000);
    let config = Config::default();
    // Producers (the plant's and the position loop's side) and the consumer.
    let producer = Ipc::new(&run_id, "producer").unwrap();
    let consumer = Ipc::new(&run_id, "attitude").unwrap();
    let mut imu_pub = producer.publisher::<ImuTopic>(Wakeup::Notify).unwrap();
    // The position loop with its hot standby (`[redundancy]`): the consumer arbitrates.
    let mut sp_pub = producer.publisher::<SetpointTopic>(Wakeup::Silent).unwrap();
    let mut sp_standby = producer.publisher::<SetpointTopic>(Wakeup::Silent).unwrap();
    let mut arbiter = Arbiter::<AttitudeSetpoint>::new(20_000_000);
    let mut act_sub = producer.subscriber::<ActuatorTopic>().unwrap();
    // The age checks run as in uav-attitude, but with 10 s timeouts instead of
    // 5 ms and 60 ms: the test is about allocation, and a host that preempts
    // this thread between a send and its check must not make a sample stale.
    let timeout_ns = Some(10_000_000_000);
    let mut imu = Input::new(consumer.subscriber::<ImuTopic>().unwrap(), timeout_ns);
    let mut setpoint = Input::new(consumer.subscriber::<SetpointTopic>().unwrap(), timeout_ns);
    let mut out = consumer.publisher::<ActuatorTopic>(Wakeup::Silent).unwrap();
    let mut ctl = AttitudeController::new(config.attitude_gains(), &config.vehicle());
    // The live parameters, polled every cycle as in uav-attitude (no request comes).
    let mut flown = config.clone();
    let mut params = LiveParams::open(&consumer, "attitude", &config, (true, 0)).unwrap();
    let mut events = Events::new(&consumer, uav_msgs::event::SOURCE_ATTITUDE).unwrap();
    let limits = Limits::for_vehicle(&config.vehicle());
    let mut timer = LoopTimer::new("attitude", 1_000_000, None, &["imu", "setpoint"], &[]);
    let mut applied = 0u64;
    let sends = std::cell::Cell::new(0u64);
    let dir = uav_runtime::scratch_path("no-alloc");
    let _ = std::fs::remove_dir_all(&dir);
    let stats = uav_report::run_files::ProcessStats {
        name: "attitude".into(),
        t0_ns: now_ns(),
        ..Default::default()
    };
    let mut files = TimingFiles::start(&dir, &mut timer, &stats, 1_000_000_000).unwrap();
    let clock0 = now_ns();

    let mut cycle = |k: u64| {
        let now = now_ns();
        let h = Header {
            sample_ns: now,
            tick: k,
            ..Header::default()
        };
        let omega = [0.1 * (k % 7) as f64, -0.05, 0.02];
        imu_pub
            .send(Imu {
                header: h,
                r: IDENTITY,
                omega_rad_s: omega,
            })
            .unwrap();
        sends.set(sends.get() + 1);
        if k.is_multiple_of(20) {
            for (replica, p) in [&mut sp_pub, &mut sp_standby].into_iter().enumerate() {
                p.send(AttitudeSetpoint {
                    header: h,
                    rd: IDENTITY,
                    thrust_n: 9.81,
                    replica: replica as u64,
                    ..AttitudeSetpoint::default()
                })
                .unwrap();
                sends.set(sends.get() + 1);
            }
        }
        // The consumer's cycle, as in uav-attitude.
        params.serve().unwrap();
        timer.on_release(now, now_ns(), 0);
        imu.poll(validate::imu).unwrap();
        setpoint
            .poll_arbitrated(|sp| validate::setpoint(sp, &limits), &mut arbiter, now_ns())
            .unwrap();
        let t = now_ns();
        let (Freshness::Fresh(m), _) = imu.check(t) else {
            panic!("imu not fresh")
        };
        let (Freshness::Fresh(sp), _) = setpoint.check(t) else {
            panic!("setpoint not fresh")
        };
        if params.apply(&mut flown, &mut events, k).unwrap() {
            ctl = AttitudeController::new(flown.attitude_gains(), &flown.vehicle());
        }
        let rd = uav_math::so3::from_row_major(&sp.rd);
        let r = uav_math::so3::from_row_major(&m.r);
        let torque = ctl.torque_nm(&rd, &r, &Vector3::from(m.omega_rad_s));
        let sent = out
            .send(Actuator {
                header: Header {
                    sample_ns: m.header.sample_ns,
                    tick: k,
                    ..Header::default()
                },
                thrust_n: sp.thrust_n,
                torque_nm: torque.into(),
                setpoint_sample_ns: sp.header.sample_ns,
                setpoint_tick: sp.header.tick,
                setpoint_failsafe: 0,
                setpoint_seq: sp.header.seq,
                setpoint_instance: sp.header.instance,
                setpoint_replica: sp.replica,
                replica: 0,
            })
            .unwrap();
        sends.set(sends.get() + 1);
        timer.on_publish(sent.publish_ns);
        timer.record_input_age(0, sent.publish_ns - m.header.sample_ns);
        timer.record_input_age(1, sent.publish_ns - sp.header.sample_ns);
        // The plant's side takes the command.
        if act_sub.latest().unwrap().is_some() {
            applied += 1;
        }
        let counts = CycleCounts {
            cycles: k + 1,
            published: k + 1,
            ..CycleCounts::default()
        };
        let figures = || {
            let rejected = [
                Some(("imu", imu.rejected)),
                Some(("setpoint", setpoint.rejected)),
            ];
            let arbitration = Some(("setpoint", ["position", "position-b"], *arbiter.record()));
            (counts, rejected, arbitration)
        };
        files.maybe_hand_off(&mut timer, figures, clock0 + k * 1_000_000);
    };
    for k in 0..200 {
        cycle(k);
    }
    let warm_sends = sends.get();
    COUNTING.set(true);
    for k in 200..5_200 {
        cycle(k);
    }
    COUNTING.set(false);
    let allocations = ALLOCS.load(Ordering::SeqCst);
    let counted_sends = sends.get() - warm_sends;
    assert_eq!(applied, 5_200, "every command reached the plant's side");
    assert_eq!(
        allocations, counted_sends,
        "5000 steady-state cycles: {allocations} allocations for {counted_sends} iceoryx2 sends (one each is iceoryx2's own)"
    );
    // The hand-offs happened and lost nothing: the interval logs hold every cycle.
    let counts = CycleCounts {
        cycles: 5_200,
        ..CycleCounts::default()
    };
    files
        .finish(&mut timer, (counts, [None, None], None))
        .unwrap();
    // Every setpoint sample answered by both replicas: one used, the other compared.
    let r = arbiter.record();
    assert_eq!(
        (r.used, r.compared, r.disagreements),
        (260, 260, 0),
        "{r:?}"
    );
    let log = std::fs::read_to_string(dir.join("attitude.attitude.execution.hlog")).unwrap();
    let intervals = uav_report::latency::intervals_of(&log).unwrap();
    // Five hand-offs were due and one more at the end. The first two always happen (two empty
    // snapshots wait in the channel from the start) and so does the last (`finish` waits for
    // one); a writer still busy makes the loop try the others again on later cycles.
    assert!(intervals.len() >= 3, "{} intervals", intervals.len());
    let n: u64 = intervals.iter().map(|(_, _, h)| h.len()).sum();
    assert_eq!(n, 5_200);
    let _ = std::fs::remove_dir_all(&dir);
    drop((producer, consumer));
    uav_runtime::ipc::teardown(&run_id);
}
