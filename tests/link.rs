//! Two halves of one stack in two iceoryx2 domains on this machine, bridged by `uav-stack run
//! --link-*` (iceoryx2's zenoh link tunnel) over 127.0.0.1 only: the plant in one domain, the
//! controllers in the other, one run id. Nothing crosses but the link: the domains share no
//! shared memory, so the flight flies only if the topics cross it.

mod common;

use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::Duration;

use common::*;

const LIMIT: Duration = Duration::from_secs(240);

/// A free TCP port on 127.0.0.1 (bound and released; the link binds it again at once).
fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// One half: `uav-stack --domain DOMAIN run --only WHICH` of run `id` into `dir`.
fn half(
    domain: &str,
    which: &str,
    id: &str,
    dir: &Path,
    link: [&str; 2],
    args: &[&str],
) -> Command {
    let mut c = uav_stack();
    c.args([
        "--domain", domain, "run", "--only", which, "--run-id", id, "--out",
    ])
    .arg(dir)
    .args(link)
    .args(args);
    c
}

/// What a run of domain `domain` left in /dev/shm and under its base.
fn left_in_domain(domain: &str, id: &str) -> Vec<PathBuf> {
    let uid = unsafe { libc::getuid() };
    let prefix = format!("uav@{domain}.{uid}.{id}.");
    let mut left: Vec<PathBuf> = std::fs::read_dir("/dev/shm")
        .unwrap()
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().starts_with(&prefix))
        .map(|e| e.path())
        .collect();
    let out = uav_stack()
        .args(["--domain", domain, "clean", "--run-id", id])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    left.extend(
        String::from_utf8_lossy(&out.stdout)
            .lines()
            .filter(|l| l.contains("removed"))
            .map(PathBuf::from),
    );
    left
}

/// Flies the two halves (the controllers started first: the plant's first samples then find
/// them), returns both outputs: (plant, controllers).
fn fly_bridged(run: &Run, args: &[&str]) -> (Output, Output) {
    fly_bridged_skewed(run, args, 0)
}

/// As [`fly_bridged`], the controllers' half on a clock `skew_ns` ahead of the plant's, as on
/// another host (`uav_runtime::clock`'s test switch, inherited by its processes and its link).
fn fly_bridged_skewed(run: &Run, args: &[&str], skew_ns: i64) -> (Output, Output) {
    let port = free_port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let mut controllers = half(
        "lc",
        "controllers",
        &run.id,
        &run.path("controllers"),
        ["--link-connect", &endpoint],
        args,
    );
    if skew_ns != 0 {
        controllers.env(uav_runtime::clock::SKEW_ENV, skew_ns.to_string());
    }
    let controllers = controllers
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let plant = half(
        "lp",
        "plant",
        &run.id,
        &run.path("plant"),
        ["--link-listen", &endpoint],
        args,
    )
    .stdout(Stdio::piped())
    .stderr(Stdio::piped())
    .spawn()
    .unwrap();
    let plant = wait_bounded(plant, LIMIT, "the plant's half");
    let controllers = wait_bounded(controllers, LIMIT, "the controllers' half");
    (plant, controllers)
}

fn summary_of(dir: &Path) -> Summary {
    run_files::read_summary(dir).unwrap_or_else(|e| panic!("{e}"))
}

#[test]
fn lockstep_across_the_link_equals_sim_to_the_last_bit() {
    // One bridged run at a time: the start of a bridged run waits a fixed time for the far
    // mirrors (the supervisor's `FAR_MIRROR_SETTLE`), which a loaded host can outlast.
    let _rt = realtime_lock();
    let run = Run::new("lkls");
    let (plant, controllers) = fly_bridged(&run, &["--mode", "lockstep", "--duration", "3"]);
    assert_success(&plant, "the plant's half");
    assert_success(&controllers, "the controllers' half");
    let mut sim = uav_stack();
    sim.args(["sim", "--duration", "3", "--out"])
        .arg(run.path("sim.csv"));
    assert_success(&run_bounded(&mut sim, LIMIT), "sim");
    let sim = Csv::read(&run.path("sim.csv"));
    let truth = Csv::read(&run.path("plant").join("truth.csv"));
    assert_same_shared_columns(&truth, &sim, "bridged lockstep truth.csv vs sim");
    // Each half ran only its own processes.
    let names = |s: &Summary| {
        s.processes
            .iter()
            .map(|p| p.name.clone())
            .collect::<Vec<_>>()
    };
    assert_eq!(names(&summary_of(&run.path("plant"))), ["plant"]);
    assert_eq!(
        names(&summary_of(&run.path("controllers"))),
        ["position", "attitude"]
    );
    for d in ["lp", "lc"] {
        assert_eq!(
            left_in_domain(d, &run.id),
            Vec::<PathBuf>::new(),
            "domain {d}"
        );
    }
}

/// The clock exchange of a link, from its `link.json`: (offset, error bound, replies).
fn clock_of(dir: &Path) -> (i64, i64, u64) {
    let text = std::fs::read_to_string(dir.join("link.json")).unwrap();
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    let c = &v["clock"];
    let n = |k: &str| c[k].as_i64().unwrap_or_else(|| panic!("clock.{k} in {c}"));
    (n("offset_ns"), n("error_ns"), n("replies") as u64)
}

#[test]
fn each_link_finds_the_other_hosts_clock_within_its_error_bound() {
    // 30 s ahead: far from anything a round trip here could hide.
    const SKEW_NS: i64 = 30_000_000_000;
    let _rt = realtime_lock();
    let run = Run::new("lkck");
    let (plant, controllers) =
        fly_bridged_skewed(&run, &["--mode", "lockstep", "--duration", "2"], SKEW_NS);
    assert_success(&plant, "the plant's half");
    assert_success(&controllers, "the controllers' half");
    // Far clock minus ours: the controllers' clock is the plant side's far one.
    for (side, far_minus_ours) in [("plant", SKEW_NS), ("controllers", -SKEW_NS)] {
        let (offset, error, replies) = clock_of(&run.path(side));
        assert!(replies > 0, "{side}: no reply");
        assert!(
            (offset - far_minus_ours).abs() <= error,
            "{side}: estimate {offset} ns +- {error} ns, the truth {far_minus_ours} ns"
        );
    }
    // The clock does not enter lockstep: the flight is still sim's, bit for bit.
    let mut sim = uav_stack();
    sim.args(["sim", "--duration", "2", "--out"])
        .arg(run.path("sim.csv"));
    assert_success(&run_bounded(&mut sim, LIMIT), "sim");
    let sim = Csv::read(&run.path("sim.csv"));
    let truth = Csv::read(&run.path("plant").join("truth.csv"));
    assert_same_shared_columns(&truth, &sim, "skewed bridged lockstep truth.csv vs sim");
}

#[test]
fn a_realtime_flight_across_two_clocks_takes_its_ages_on_the_plants_clock() {
    let _rt = realtime_lock();
    // The controllers' host 30 s ahead: read as ours, every sensor sample would be 30 s old
    // (stale: the attitude loop would publish nothing and the plant fall back to hover).
    const SKEW_NS: i64 = 30_000_000_000;
    let run = Run::new("lkrs");
    let start_ns = uav_runtime::clock::now_ns();
    let (plant, controllers) = fly_bridged_skewed(&run, &["--duration", "10"], SKEW_NS);
    let end_ns = uav_runtime::clock::now_ns();
    assert_success(&plant, "the plant's half");
    assert_success(&controllers, "the controllers' half");
    let s = summary_of(&run.path("plant"));
    assert!(s.verdict.converged, "{:?}", s.verdict);
    let c = summary_of(&run.path("controllers"));
    // Each age on the clock of its sample: a fraction of the skew, not the skew (accounting,
    // not a latency: the bound is the skew itself, a thousand times any delay here).
    let tenth_of_the_skew = (SKEW_NS / 10) as u64;
    for (summary, process, metric) in [
        (&c, "attitude", "input_age_imu"),
        (&c, "position", "input_age_camera"),
        (&s, "plant", "input_age_actuator"),
        (&s, "plant", "end_to_end_imu"),
    ] {
        let m = summary
            .latency
            .metric(process, metric)
            .unwrap_or_else(|| panic!("{process}.{metric} in {:?}", summary.latency));
        assert!(m.p.n > 0, "{process}.{metric}: {m:?}");
        assert!(m.p.max_ns < tenth_of_the_skew, "{process}.{metric}: {m:?}");
    }
    // Each half's events.csv on its own clock, the far half's events (they cross the link)
    // mapped to it: every event within the test's run on that clock.
    for (side, skew, far) in [("plant", 0, "attitude"), ("controllers", SKEW_NS, "plant")] {
        let events = events_of(&run.path(side));
        assert!(events.iter().any(|e| e.source == far), "{side}: {events:?}");
        let (from, to) = (start_ns as i64 + skew, end_ns as i64 + skew);
        // The far half's `time_origin` announcements too: sent before the flight, the
        // plant's half reads them from the events' history at its recorder's start, before
        // its subscriber has the link's estimate (they were left on the far clock, 3 of 8).
        for e in &events {
            let at = e.wall_ns as i64;
            assert!(
                from <= at && at <= to,
                "{side}: {e:?} not in [{from}, {to}]"
            );
        }
    }
    // One time origin: the plant's end of the flight is at the same `t` in both halves'
    // events.csv, within the clock estimate's error, against 1-2 s apart when each half
    // counted from its own origin. The bound is what tells one origin from two, not the
    // estimate's precision (ms on a quiet host, but a first estimate under heavy load was
    // 280 ms off: measured in the README, not asserted here).
    let ended_at = |side: &str| {
        events_of(&run.path(side))
            .into_iter()
            .find(|e| e.kind == "flight_ended")
            .unwrap_or_else(|| panic!("{side}: no flight_ended"))
            .t_s
    };
    let (tp, tc) = (ended_at("plant"), ended_at("controllers"));
    assert!(
        (tp - tc).abs() < 0.5,
        "flight_ended at t = {tp} s (plant), {tc} s (controllers)"
    );
    // The commands flowed: the plant never fell back for want of them all the flight long.
    let pe = events_of(&run.path("plant"));
    assert!(!pe.iter().any(|e| e.kind == "actuators_cut"), "{pe:?}");
}

#[test]
fn a_realtime_flight_across_the_link_converges() {
    let _rt = realtime_lock();
    let run = Run::new("lkrt");
    let (plant, controllers) = fly_bridged(&run, &["--duration", "10"]);
    assert_success(&plant, "the plant's half");
    assert_success(&controllers, "the controllers' half");
    let s = summary_of(&run.path("plant"));
    assert!(s.verdict.converged, "{:?}", s.verdict);
    // The controllers' half saw the flight too: the plant's truth crossed the link.
    let c = summary_of(&run.path("controllers"));
    assert!(c.recorder.truth_rows > 0, "{:?}", c.recorder);
    assert!(s.recorder.actuator_rows > 0, "{:?}", s.recorder);
    for d in ["lp", "lc"] {
        assert_eq!(
            left_in_domain(d, &run.id),
            Vec::<PathBuf>::new(),
            "domain {d}"
        );
    }
}

/// Two network namespaces of this test joined by a veth pair whose addresses exist only inside
/// them; removed on drop (also when the test fails).
struct Namespaces {
    names: [String; 2],
    /// The veth end in the first namespace (the plant's side).
    veth: String,
    /// The plant side's address.
    addr: String,
}

fn ip(args: &[&str]) {
    let out = Command::new("ip")
        .args(args)
        .output()
        .expect("ip (iproute2)");
    assert!(
        out.status.success(),
        "ip {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

impl Namespaces {
    fn new() -> Namespaces {
        let tag = std::process::id() % 100_000;
        let names = [format!("uavp{tag}"), format!("uavc{tag}")];
        let (va, vb) = (format!("uvp{tag}"), format!("uvc{tag}"));
        // A /30 of 10.231.0.0/16 from the pid: two tests of two users do not collide.
        let net = format!("10.231.{}.{}", (tag / 64) % 256, (tag % 64) * 4);
        let base: Vec<u32> = net.split('.').map(|p| p.parse().unwrap()).collect();
        let addr = |k: u32| format!("{}.{}.{}.{}", base[0], base[1], base[2], base[3] + k);
        let ns = Namespaces {
            names: names.clone(),
            veth: va.clone(),
            addr: addr(1),
        };
        for n in &names {
            ip(&["netns", "add", n]);
            ip(&["-n", n, "link", "set", "lo", "up"]);
        }
        ip(&["link", "add", &va, "type", "veth", "peer", "name", &vb]);
        ip(&["link", "set", &va, "netns", &names[0]]);
        ip(&["link", "set", &vb, "netns", &names[1]]);
        for (n, v, a) in [(&names[0], &va, addr(1)), (&names[1], &vb, addr(2))] {
            ip(&["-n", n, "addr", "add", &format!("{a}/30"), "dev", v]);
            ip(&["-n", n, "link", "set", v, "up"]);
        }
        ns
    }

    /// `cmd` run inside namespace `i`.
    fn exec(&self, i: usize, cmd: &Command) -> Command {
        let mut c = Command::new("ip");
        c.args(["netns", "exec", &self.names[i]])
            .arg(cmd.get_program())
            .args(cmd.get_args());
        c
    }
}

impl Drop for Namespaces {
    fn drop(&mut self) {
        // Deleting a namespace deletes the veth pair with it.
        for n in &self.names {
            let _ = Command::new("ip").args(["netns", "delete", n]).status();
        }
    }
}

fn events_of(dir: &Path) -> Vec<run_files::EventRow> {
    run_files::EventRow::read_all(&dir.join("events.csv")).unwrap_or_else(|e| panic!("{e}"))
}

#[test]
fn a_cut_link_between_two_network_namespaces_is_a_fault_both_sides_survive_needs_root() {
    if unsafe { libc::geteuid() } != 0 {
        eprintln!("skipped: network namespaces need root");
        return;
    }
    let _rt = realtime_lock();
    let run = Run::new("lkns");
    let ns = Namespaces::new();
    let endpoint = format!("tcp/{}:7447", ns.addr);
    let (pdir, cdir) = (run.path("plant"), run.path("controllers"));
    let args = ["--duration", "12"];
    let mut controllers = ns.exec(
        1,
        &half(
            "nc",
            "controllers",
            &run.id,
            &cdir,
            ["--link-connect", &endpoint],
            &args,
        ),
    );
    let controllers = controllers
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut plant = ns.exec(
        0,
        &half(
            "np",
            "plant",
            &run.id,
            &pdir,
            ["--link-listen", &endpoint],
            &args,
        ),
    );
    let plant = plant
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Mid-flight (the plant's time origin is its start plus 0.3 s): the cable out for 500 ms.
    std::thread::sleep(Duration::from_secs(6));
    let cut_ns = uav_runtime::clock::now_ns();
    ip(&["-n", &ns.names[0], "link", "set", &ns.veth, "down"]);
    std::thread::sleep(Duration::from_millis(500));
    ip(&["-n", &ns.names[0], "link", "set", &ns.veth, "up"]);
    let plant = wait_bounded(plant, LIMIT, "the plant's half");
    let controllers = wait_bounded(controllers, LIMIT, "the controllers' half");
    assert_success(&plant, "the plant's half");
    assert_success(&controllers, "the controllers' half");
    // Both sides found their far inputs stale and acted, and both recovered with no restart.
    let after = |dir: &Path| -> Vec<run_files::EventRow> {
        events_of(dir)
            .into_iter()
            .filter(|e| e.wall_ns >= cut_ns)
            .collect()
    };
    let (pe, ce) = (after(&pdir), after(&cdir));
    let has = |ev: &[run_files::EventRow], source: &str, kind: &str| {
        ev.iter().any(|e| e.source == source && e.kind == kind)
    };
    // The plant: its commands stale, its fallback; the controllers: their sensors stale, the
    // setpoint failsafe; every input back afterwards.
    assert!(has(&pe, "plant", "input_stale"), "{pe:?}");
    assert!(has(&pe, "plant", "fallback_applied"), "{pe:?}");
    assert!(has(&pe, "plant", "input_back"), "{pe:?}");
    assert!(has(&ce, "attitude", "input_stale"), "{ce:?}");
    assert!(has(&ce, "position", "input_stale"), "{ce:?}");
    let setpoint_stale = ce
        .iter()
        .any(|e| e.source == "attitude" && e.kind == "input_stale" && e.subject == "setpoint");
    assert!(setpoint_stale, "{ce:?}");
    // The attitude loop's setpoint failsafe acts on an IMU sample with a stale setpoint: after
    // the cut, whether the IMU or the setpoint comes back first is the network's order (both
    // were seen here); if it entered, it left.
    if has(&ce, "attitude", "failsafe_entered") {
        assert!(has(&ce, "attitude", "failsafe_left"), "{ce:?}");
    }
    assert!(has(&ce, "attitude", "input_back"), "{ce:?}");
    // And each link said where the silence came from, and when it ended.
    for ev in [&pe, &ce] {
        assert!(has(ev, "link", "link_down"), "{ev:?}");
        assert!(has(ev, "link", "link_up"), "{ev:?}");
    }
    let (ps, cs) = (summary_of(&pdir), summary_of(&cdir));
    assert_eq!((ps.restarts, cs.restarts), (0, 0));
    assert!(ps.verdict.converged, "{:?}", ps.verdict);
    drop(ns);
    let left = Command::new("ip").args(["netns", "list"]).output().unwrap();
    let left = String::from_utf8_lossy(&left.stdout);
    assert!(
        !left.contains(&format!("uavp{}", std::process::id() % 100_000)),
        "{left}"
    );
    for d in ["np", "nc"] {
        assert_eq!(
            left_in_domain(d, &run.id),
            Vec::<PathBuf>::new(),
            "domain {d}"
        );
    }
}

/// Waits (at most a minute) until `ready` holds; false if it never did.
fn wait_until(mut ready: impl FnMut() -> bool) -> bool {
    let until = std::time::Instant::now() + Duration::from_secs(60);
    while std::time::Instant::now() < until {
        if ready() {
            return true;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    false
}

#[test]
fn a_far_half_killed_whole_is_a_link_fault_the_near_half_reports_and_survives() {
    let _rt = realtime_lock();
    let run = Run::new("lkkl");
    let port = free_port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let (pdir, cdir) = (run.path("plant"), run.path("controllers"));
    let args = ["--duration", "60"];
    let controllers = half(
        "kc",
        "controllers",
        &run.id,
        &cdir,
        ["--link-connect", &endpoint],
        &args,
    )
    .stdout(Stdio::piped())
    .stderr(Stdio::piped())
    .spawn()
    .unwrap();
    let mut plant = half(
        "kp",
        "plant",
        &run.id,
        &pdir,
        ["--link-listen", &endpoint],
        &args,
    )
    .stdout(Stdio::piped())
    .stderr(Stdio::piped())
    .spawn()
    .unwrap();
    // Flying: the plant half's truth log grows.
    let truth = pdir.join("truth.csv");
    let flying = wait_until(|| std::fs::metadata(&truth).is_ok_and(|m| m.len() > 100_000));
    // The other host goes away whole: its supervisor SIGKILLed, its plant and link with it.
    plant.kill().unwrap();
    let _ = plant.wait();
    let link_log = cdir.join("link.log");
    let said =
        wait_until(|| std::fs::read_to_string(&link_log).is_ok_and(|l| l.contains("link down")));
    unsafe { libc::kill(controllers.id() as libc::pid_t, libc::SIGTERM) };
    let controllers = wait_bounded(controllers, LIMIT, "the controllers' half");
    assert!(flying, "the flight never started");
    assert!(
        said,
        "{}",
        std::fs::read_to_string(&link_log).unwrap_or_default()
    );
    // Stopped by the signal, its run directory written: the link's word in its events, the
    // loops' own detection beside it (the attitude loop runs on the IMU: with the plant gone
    // it has nothing to command, and its setpoint failsafe acts when an IMU sample comes again,
    // as after the cut of the network test).
    let ce = events_of(&cdir);
    let has = |source: &str, kind: &str| ce.iter().any(|e| e.source == source && e.kind == kind);
    assert!(has("link", "link_down"), "{ce:?}");
    assert!(has("attitude", "input_stale"), "{ce:?}");
    assert!(has("position", "input_stale"), "{ce:?}");
    // Said once the flight was on, not during the start (when a link creating the far side's
    // mirrors is busy for a few hundred ms).
    let first_down = ce.iter().position(|e| e.kind == "link_down").unwrap();
    let first_flown = ce.iter().position(|e| e.tick > 0).unwrap();
    assert!(first_down > first_flown, "{ce:?}");
    // The silence it reports is at least its timeout (250 ms).
    let down = ce.iter().find(|e| e.kind == "link_down").unwrap();
    assert!(down.value >= 250.0, "{down:?}");
    // What the killed half left, its own `clean` removes; the near half left nothing.
    let mut clean = uav_stack();
    clean.args(["--domain", "kp", "clean"]);
    assert_success(&run_bounded(&mut clean, LIMIT), "clean of the killed half");
    for d in ["kp", "kc"] {
        assert_eq!(
            left_in_domain(d, &run.id),
            Vec::<PathBuf>::new(),
            "domain {d}"
        );
    }
    drop(controllers);
}
