//! Cost of one heartbeat beat (what every loop pays each cycle for the supervisor's watchdog):
//! the installed beat of a process, on a real shared-memory segment of a scratch run.
//! `cargo bench -p uav-bench --bench heartbeat`

use criterion::{Criterion, criterion_group, criterion_main};
use uav_runtime::heartbeat::{self, Heartbeat};
use uav_runtime::run_root::teardown;

fn beat(c: &mut Criterion) {
    let run = format!("bhb{}", std::process::id() % 100_000);
    teardown(&run);
    heartbeat::install(Heartbeat::open_or_create(&run, "bench").expect("a heartbeat segment"));
    let reader = Heartbeat::open_or_create(&run, "bench").expect("a second mapping");
    c.bench_function("heartbeat, one beat", |b| b.iter(heartbeat::beat));
    assert!(reader.count() > 0, "the beats reach the segment");
    teardown(&run);
}

criterion_group!(benches, beat);
criterion_main!(benches);
