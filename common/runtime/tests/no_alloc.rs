//! A loop's timing allocates nothing after its warm-up: a counting global allocator sees zero
//! allocations while a [`LoopTimer`] records thousands of cycles, overruns, skipped releases,
//! input ages, end-to-end values and out-of-range values included. Its own test binary, since
//! `#[global_allocator]` applies to the whole binary.

use std::sync::atomic::Ordering;

use uav_runtime::latency::LoopTimer;
use uav_runtime::periodic::Periodic;

#[path = "../../../tests/support/counting_alloc.rs"]
mod counting_alloc;
use counting_alloc::{ALLOCS, COUNTING};

/// One cycle on a synthetic clock, as a process loop calls the timer.
fn cycle(t: &mut LoopTimer, p: &mut Periodic, now: &mut u64, k: u64, e2e: usize) {
    let (_, release, skipped) = p.advance(*now);
    let start = (*now).max(release) + 1_000 + k % 7_000;
    t.on_release(release, start, skipped);
    // every 500th cycle overruns by several periods; values span 1 ns to beyond 60 s
    let exec = match k % 500 {
        499 => 4_300_000,
        250 => 1,
        _ => 20_000 + (k * 7919) % 300_000,
    };
    let publish = start + exec;
    t.on_publish(publish);
    t.record_input_age(0, publish - release + k % 1_000_000);
    t.record_input_age(1, (k % 3) * 20_000_000);
    t.record(
        e2e,
        if k.is_multiple_of(1000) {
            u64::MAX
        } else {
            300_000 + k
        },
    );
    *now = publish;
}

#[test]
fn recording_in_a_loop_allocates_nothing_after_warm_up() {
    let mut t = LoopTimer::new("attitude", 1_000_000, None, &["imu", "setpoint"], &["e2e"]);
    let e2e = t.extra_index("e2e").unwrap();
    let mut p = Periodic::new(1_000_000, 1_000_000, 0);
    let mut now = 1_000_000;
    for k in 0..100 {
        cycle(&mut t, &mut p, &mut now, k, e2e);
    }
    COUNTING.set(true);
    for k in 100..50_100 {
        cycle(&mut t, &mut p, &mut now, k, e2e);
    }
    t.reset();
    for k in 0..1_000 {
        cycle(&mut t, &mut p, &mut now, k, e2e);
    }
    COUNTING.set(false);
    let allocs = ALLOCS.load(Ordering::SeqCst);
    assert_eq!(allocs, 0, "{allocs} allocations while recording");
    // it did record (and the counter is live: a Vec allocates)
    assert!(t.skipped() > 0 && t.misses() > 0);
    assert_eq!(t.metric("execution").unwrap().len(), 1_000);
    COUNTING.set(true);
    let v = std::hint::black_box(vec![1u8; 16]);
    COUNTING.set(false);
    drop(v);
    assert_eq!(ALLOCS.load(Ordering::SeqCst), 1);
}
