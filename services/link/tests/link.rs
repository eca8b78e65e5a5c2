//! `uav-link` between two iceoryx2 domains of one machine (`UAV_RT_DOMAIN=a` and `=b`, the same
//! run id), over zenoh on 127.0.0.1 only: real processes, real shared memory. The processes of
//! a run are `uav-link-probe` (a test fixture: see its doc comment); a probe `hold`ing the
//! run's lock plays the supervisor, so that the domain's link sees the run live.
//!
//! Nothing here asserts a time or a rate: the tests check the accounting (which samples, in
//! which order, with which contents, what each link counted) and the behaviour; every wait is
//! bounded, as a failure timeout only.

use std::io::{BufRead, BufReader, Read};
use std::path::PathBuf;
use std::process::{Child, ChildStdin, Command, ExitStatus, Stdio};
use std::sync::mpsc::{Receiver, channel};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use serde_json::Value;

/// Failure timeout of one step (a process's answer, a link's exit).
const STEP: Duration = Duration::from_secs(60);

/// Where the binaries are: `$UAV_RT_BIN_DIR`, else where cargo built them.
fn bin(name: &str) -> PathBuf {
    let built = PathBuf::from(env!("CARGO_BIN_EXE_uav-link"))
        .parent()
        .unwrap()
        .to_path_buf();
    std::env::var_os("UAV_RT_BIN_DIR")
        .filter(|v| !v.is_empty())
        .map_or(built, PathBuf::from)
        .join(name)
}

/// A scratch file of this test process.
fn scratch(name: &str) -> PathBuf {
    let dir = std::env::var_os("UAV_RT_TEST_TMPDIR")
        .filter(|v| !v.is_empty())
        .map_or_else(|| PathBuf::from(env!("CARGO_TARGET_TMPDIR")), PathBuf::from)
        .join(format!("link-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

/// A run id of its own for each test (short: a domain takes from the run-id budget).
fn run_id(tag: &str) -> String {
    format!("lk{}{tag}", std::process::id() % 100_000)
}

/// A TCP port of 127.0.0.1 that was free a moment ago.
fn free_port() -> u16 {
    let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    l.local_addr().unwrap().port()
}

/// The machine-wide lock of the tests that depend on the host keeping up (the stack's
/// real-time tests take it too): one such test at a time. The link's zenoh carrier queues 64
/// frames per service, so a link starved for long enough would drop samples.
struct HostLock(#[allow(dead_code)] std::fs::File);

fn host_lock() -> HostLock {
    let path = std::env::temp_dir().join("uav-rt-realtime-tests.lock");
    let f = std::fs::File::open(&path)
        .or_else(|_| {
            std::fs::OpenOptions::new()
                .create(true)
                .truncate(false)
                .write(true)
                .open(&path)
        })
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    // SAFETY: flock on an open file descriptor.
    let rc = unsafe { libc::flock(std::os::fd::AsRawFd::as_raw_fd(&f), libc::LOCK_EX) };
    assert_eq!(rc, 0);
    HostLock(f)
}

/// A running child: its stdout as lines, its stderr kept; killed if the test ends first.
struct Proc {
    what: String,
    child: Child,
    stdin: Option<ChildStdin>,
    lines: Receiver<String>,
    stderr: Arc<Mutex<String>>,
}

impl Proc {
    fn spawn(what: &str, cmd: &mut Command) -> Proc {
        let mut child = cmd
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap_or_else(|e| panic!("{what}: {e}"));
        let (tx, lines) = channel();
        let out = child.stdout.take().unwrap();
        std::thread::spawn(move || {
            for line in BufReader::new(out).lines().map_while(Result::ok) {
                if tx.send(line).is_err() {
                    break;
                }
            }
        });
        let stderr = Arc::new(Mutex::new(String::new()));
        let mut err = child.stderr.take().unwrap();
        let sink = stderr.clone();
        std::thread::spawn(move || {
            let mut buf = [0u8; 4096];
            while let Ok(n) = err.read(&mut buf) {
                if n == 0 {
                    break;
                }
                sink.lock()
                    .unwrap()
                    .push_str(&String::from_utf8_lossy(&buf[..n]));
            }
        });
        Proc {
            what: what.to_string(),
            stdin: child.stdin.take(),
            child,
            lines,
            stderr,
        }
    }

    fn stderr(&self) -> String {
        self.stderr.lock().unwrap().clone()
    }

    /// The next line of stdout as JSON; fails the test on a `{"error": ...}`, a timeout or EOF.
    fn json(&self) -> Value {
        let line = self.lines.recv_timeout(STEP).unwrap_or_else(|e| {
            panic!(
                "{}: no answer within {STEP:?} ({e})\nstderr:\n{}",
                self.what,
                self.stderr()
            )
        });
        let v: Value = serde_json::from_str(&line)
            .unwrap_or_else(|e| panic!("{}: not JSON ({e}): {line}", self.what));
        assert!(
            v.get("error").is_none(),
            "{}: {v}\nstderr:\n{}",
            self.what,
            self.stderr()
        );
        v
    }

    /// Writes `line` to its stdin (a `publish` probe starts at the first line).
    fn tell(&mut self, line: &str) {
        use std::io::Write;
        let stdin = self.stdin.as_mut().expect("stdin open");
        writeln!(stdin, "{line}").unwrap();
        stdin.flush().unwrap();
    }

    /// Closes its stdin: a `hold`, `publish` or `open-all` probe lets go and exits.
    fn release(&mut self) {
        self.stdin.take();
    }

    fn signal(&self, sig: libc::c_int) {
        // SAFETY: kill on a child of ours that has not been waited for.
        assert_eq!(unsafe { libc::kill(self.child.id() as i32, sig) }, 0);
    }

    fn is_running(&mut self) -> bool {
        self.child.try_wait().unwrap().is_none()
    }

    /// Waits for it to exit on its own (failure timeout [`STEP`]).
    fn exit(&mut self) -> ExitStatus {
        let start = Instant::now();
        loop {
            if let Some(s) = self.child.try_wait().unwrap() {
                // let the stderr reader drain the pipe
                std::thread::sleep(Duration::from_millis(50));
                return s;
            }
            assert!(
                start.elapsed() < STEP,
                "{} did not exit within {STEP:?}\nstderr:\n{}",
                self.what,
                self.stderr()
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        if self.is_running() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

fn probe(domain: &str, run: &str, args: &[&str]) -> Proc {
    let mut c = Command::new(bin("uav-link-probe"));
    c.env("UAV_RT_DOMAIN", domain)
        .env_remove("UAV_RT_SUPERVISOR_PID")
        .args(["--run-id", run])
        .args(args);
    Proc::spawn(&format!("probe {} in {domain}", args[0]), &mut c)
}

/// A probe that runs to its end; its one line of JSON.
fn probe_once(domain: &str, run: &str, args: &[&str]) -> Value {
    let mut p = probe(domain, run, args);
    let v = p.json();
    assert!(p.exit().success(), "{}: {}", p.what, p.stderr());
    v
}

fn link(domain: &str, run: &str, args: &[&str]) -> Proc {
    let mut c = Command::new(bin("uav-link"));
    c.env("UAV_RT_DOMAIN", domain)
        .env_remove("UAV_RT_SUPERVISOR_PID")
        .args(["--run-id", run])
        .args(args);
    Proc::spawn(&format!("uav-link in {domain}"), &mut c)
}

/// Both domains' supervisors (`hold` probes), and a link in each: `a` listens on a free port of
/// 127.0.0.1, `b` connects to it.
struct Pair {
    run: String,
    hold: [Proc; 2],
    link: [Proc; 2],
    stats: [PathBuf; 2],
}

impl Pair {
    fn start(tag: &str) -> Pair {
        let run = run_id(tag);
        let hold = ["a", "b"].map(|d| probe(d, &run, &["hold"]));
        for h in &hold {
            assert_eq!(h.json()["held"], true);
        }
        let endpoint = format!("tcp/127.0.0.1:{}", free_port());
        let stats = ["a", "b"].map(|d| scratch(&format!("{run}-{d}.json")));
        let link = [
            link(
                "a",
                &run,
                &["--listen", &endpoint, "--stats", stats[0].to_str().unwrap()],
            ),
            link(
                "b",
                &run,
                &[
                    "--connect",
                    &endpoint,
                    "--stats",
                    stats[1].to_str().unwrap(),
                ],
            ),
        ];
        Pair {
            run,
            hold,
            link,
            stats,
        }
    }

    /// Ends both runs (each link then exits by itself, then the run is torn down as its
    /// supervisor would); both links' stats and stderr.
    fn end(mut self) -> [(Value, String); 2] {
        for (i, d) in ["a", "b"].into_iter().enumerate() {
            self.hold[i].release();
            assert!(self.hold[i].exit().success());
            let status = self.link[i].exit();
            assert!(
                status.success(),
                "{}: {status}\n{}",
                self.link[i].what,
                self.link[i].stderr()
            );
            probe_once(d, &self.run, &["teardown"]);
        }
        [0, 1].map(|i| (read_stats(&self.stats[i]), self.link[i].stderr()))
    }
}

fn read_stats(p: &PathBuf) -> Value {
    let text = std::fs::read_to_string(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    serde_json::from_str(&text).unwrap()
}

/// What a link's stats say bridge `service`/`pattern` moved: (bridged, outbound, inbound).
fn bridge(stats: &Value, service: &str, pattern: &str) -> (bool, u64, u64) {
    let b = stats["bridges"]
        .as_array()
        .unwrap()
        .iter()
        .find(|b| b["service"] == service && b["pattern"] == pattern)
        .unwrap_or_else(|| panic!("no bridge {service}/{pattern} in {stats}"));
    (
        b["bridged"].as_bool().unwrap(),
        b["outbound"].as_u64().unwrap(),
        b["inbound"].as_u64().unwrap(),
    )
}

fn seqs(samples: &Value) -> Vec<u64> {
    samples
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["header"]["seq"].as_u64().unwrap())
        .collect()
}

/// Waits (failure timeout [`STEP`]) until `p`'s stderr contains `text`.
fn wait_for_stderr(p: &Proc, text: &str) {
    let start = Instant::now();
    while !p.stderr().contains(text) {
        assert!(
            start.elapsed() < STEP,
            "{}: no `{text}` within {STEP:?}; stderr:\n{}",
            p.what,
            p.stderr()
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

#[test]
fn imu_crosses_from_a_to_b_and_actuator_from_b_to_a_in_order_with_every_field_intact() {
    let _host = host_lock();
    const N: usize = 300;
    let pair = Pair::start("x");
    let r = pair.run.clone();
    let n = N.to_string();
    // Subscribers first (each creates its topic's service in its domain, the link there
    // exports it, the link on the other side mirrors it), then each publisher waits for the
    // mirror's subscriber (the link's) and opens the mirror with our QoS.
    let sub_b = probe("b", &r, &["subscribe", "--topic", "imu", "--count", &n]);
    let sub_a = probe(
        "a",
        &r,
        &["subscribe", "--topic", "actuator", "--count", &n],
    );
    assert_eq!(sub_b.json()["ready"], true);
    assert_eq!(sub_a.json()["ready"], true);
    let args = |topic| {
        [
            "publish",
            "--topic",
            topic,
            "--count",
            &n,
            "--period-us",
            "2000",
        ]
    };
    let mut pub_a = probe("a", &r, &args("imu"));
    let mut pub_b = probe("b", &r, &args("actuator"));
    // both directions bridged before either starts: creating a mirror stalls a link for a
    // moment (see the crate's README), and what arrives meanwhile beyond the carrier's queue
    // is dropped (and counted, `dropped_arrivals`)
    assert_eq!(pub_a.json()["ready"], true);
    assert_eq!(pub_b.json()["ready"], true);
    pub_a.tell("go");
    pub_b.tell("go");
    let sent_imu = pub_a.json()["sent"].clone();
    let sent_act = pub_b.json()["sent"].clone();
    let got_imu = sub_b.json();
    let got_act = sub_a.json();

    pub_a.release();
    pub_b.release();
    assert!(pub_a.exit().success() && pub_b.exit().success());
    let [(a, a_err), (b, b_err)] = pair.end();
    // what each link said, for a failure's message
    let said = format!("link a:\n{a_err}\nlink b:\n{b_err}");

    let want: Vec<u64> = (0..N as u64).collect();
    assert_eq!(seqs(&sent_imu), want, "what the publisher in a sent");
    assert_eq!(
        seqs(&got_imu["received"]),
        want,
        "imu in b: all, in order, once\n{said}"
    );
    assert_eq!(
        got_imu["received"], sent_imu,
        "imu in b: every field as sent in a"
    );
    assert_eq!(
        seqs(&got_act["received"]),
        want,
        "actuator in a: all, in order, once\n{said}"
    );
    assert_eq!(
        got_act["received"], sent_act,
        "actuator in a: every field as sent in b"
    );

    // the links' own accounting agrees: every sample once out of one domain, once into the other
    let n = N as u64;
    assert_eq!(bridge(&a, "imu", "publish-subscribe"), (true, n, 0), "{a}");
    assert_eq!(bridge(&b, "imu", "publish-subscribe"), (true, 0, n), "{b}");
    assert_eq!(
        bridge(&b, "actuator", "publish-subscribe"),
        (true, n, 0),
        "{b}"
    );
    assert_eq!(
        bridge(&a, "actuator", "publish-subscribe"),
        (true, 0, n),
        "{a}"
    );
    // the publishers notify after each sample: what left a arrived in b (a listener may take
    // several notifications of one id at once, so there are at most as many as samples)
    for (topic, from, to) in [("imu", &a, &b), ("actuator", &b, &a)] {
        let (bridged, out, _) = bridge(from, topic, "event");
        assert!(bridged && (1..=n).contains(&out), "{topic}: {from}");
        assert_eq!(bridge(to, topic, "event"), (true, 0, out), "{topic}: {to}");
    }
    for s in [&a, &b] {
        assert_eq!(s["zenoh"]["dropped_arrivals"], 0, "{s}");
        assert_eq!(s["zenoh"]["peers_connected"], 1, "{s}");
        assert_eq!(s["link"]["exit"], "run ended", "{s}");
    }
}

/// The services outside the allow-list a `publish --off-list` probe opens: publish-subscribe,
/// request-response, blackboard.
const OFF_LIST: [&str; 3] = ["probe_offlist", "param_probe", "state_probe"];

#[test]
fn services_outside_the_allow_list_never_reach_the_other_domain() {
    let _host = host_lock();
    let pair = Pair::start("o");
    let r = pair.run.clone();
    let sub_b = probe("b", &r, &["subscribe", "--topic", "imu", "--count", "20"]);
    assert_eq!(sub_b.json()["ready"], true);
    // the off-list services exist in a before the imu samples start, and until the publisher
    // is released
    let mut pub_a = probe(
        "a",
        &r,
        &["publish", "--topic", "imu", "--count", "20", "--off-list"],
    );
    assert_eq!(pub_a.json()["ready"], true);
    pub_a.tell("go");
    assert_eq!(seqs(&pub_a.json()["sent"]).len(), 20);
    assert_eq!(seqs(&sub_b.json()["received"]).len(), 20, "imu crossed");
    for name in OFF_LIST {
        wait_for_stderr(&pair.link[0], &format!("refused service {name} ("));
    }
    let services = probe_once("b", &r, &["list"])["services"].clone();
    let names: Vec<&str> = services
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["name"].as_str().unwrap())
        .collect();
    assert!(
        names.contains(&"imu"),
        "the allowed topic is in b: {services}"
    );
    for refused in OFF_LIST {
        assert!(
            !names.contains(&refused),
            "{refused} is not in b: {services}"
        );
    }
    let in_a = probe_once("a", &r, &["list"])["services"].clone();
    for refused in OFF_LIST {
        assert!(
            in_a.as_array()
                .unwrap()
                .iter()
                .any(|s| s["name"] == refused),
            "{refused} is in a: {in_a}"
        );
    }
    pub_a.release();
    assert!(pub_a.exit().success());
    let [(a, a_err), (b, _)] = pair.end();
    let why = [
        "not in the allow-list",
        "request-response: the link carries publish-subscribe and event services only",
        "blackboard: the link carries publish-subscribe and event services only",
    ];
    for (name, why) in OFF_LIST.iter().zip(why) {
        let refused: Vec<&Value> = a["refused"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|x| x["service"] == *name)
            .collect();
        assert_eq!(refused.len(), 1, "{name}: {a}");
        assert_eq!(refused[0]["why"], why, "{name}");
        // said once, however many discoveries saw it
        let line = format!("refused service {name} (");
        assert_eq!(a_err.matches(&line).count(), 1, "{name}: {a_err}");
        // b never heard of it
        assert!(
            b["refused"]
                .as_array()
                .unwrap()
                .iter()
                .all(|x| x["service"] != *name),
            "{name}: {b}"
        );
    }
    assert_eq!(bridge(&b, "imu", "publish-subscribe"), (true, 0, 20), "{b}");
}

#[test]
fn a_link_exits_0_when_its_run_ends_and_on_sigterm_and_the_runs_leave_nothing_behind() {
    let _host = host_lock();
    let Pair {
        run: r,
        mut hold,
        mut link,
        stats,
    } = Pair::start("e");
    // something to bridge, so that both links hold ports and mirrors when they stop
    let sub_b = probe("b", &r, &["subscribe", "--topic", "imu", "--count", "10"]);
    assert_eq!(sub_b.json()["ready"], true);
    let mut pub_a = probe("a", &r, &["publish", "--topic", "imu", "--count", "10"]);
    assert_eq!(pub_a.json()["ready"], true);
    pub_a.tell("go");
    pub_a.json();
    assert_eq!(seqs(&sub_b.json()["received"]).len(), 10);
    pub_a.release();
    assert!(pub_a.exit().success());

    // run a ends: its link goes by itself; b's run is still live, its link stays
    hold[0].release();
    assert!(hold[0].exit().success());
    let status = link[0].exit();
    assert!(status.success(), "{status}: {}", link[0].stderr());
    assert!(
        link[1].is_running(),
        "b's run is live: {}",
        link[1].stderr()
    );
    link[1].signal(libc::SIGTERM);
    let status = link[1].exit();
    assert!(status.success(), "{status}: {}", link[1].stderr());
    hold[1].release();
    assert!(hold[1].exit().success());
    assert_eq!(read_stats(&stats[0])["link"]["exit"], "run ended");
    assert_eq!(read_stats(&stats[1])["link"]["exit"], "signal");

    for d in ["a", "b"] {
        let nodes = probe_once(d, &r, &["nodes"])["nodes"].clone();
        assert_eq!(
            nodes,
            serde_json::json!([]),
            "no node of the run left in {d}"
        );
        probe_once(d, &r, &["teardown"]);
        let left = probe_once(d, &r, &["leftovers"])["leftovers"].clone();
        assert_eq!(
            left,
            serde_json::json!([]),
            "nothing of the run left in {d}"
        );
    }
}

#[test]
fn every_topic_opens_with_our_qos_on_its_mirror_and_beside_the_links_ports() {
    let _host = host_lock();
    let run = run_id("q");
    let hold = ["a", "b"].map(|d| probe(d, &run, &["hold"]));
    for h in &hold {
        assert_eq!(h.json()["held"], true);
    }
    // ours first in a: every topic's services exist, with our QoS, before any link
    let mut first_a = probe("a", &run, &["open-all"]);
    assert_eq!(first_a.json()["opened"].as_array().unwrap().len(), 6);
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let stats = ["a", "b"].map(|d| scratch(&format!("{run}-{d}.json")));
    let pair = Pair {
        run: run.clone(),
        hold,
        link: [
            link(
                "a",
                &run,
                &["--listen", &endpoint, "--stats", stats[0].to_str().unwrap()],
            ),
            link(
                "b",
                &run,
                &[
                    "--connect",
                    &endpoint,
                    "--stats",
                    stats[1].to_str().unwrap(),
                ],
            ),
        ],
        stats,
    };
    // mirror first in b: the link creates them all from a's offers, then ours open on them
    let mut mirrored_b = probe("b", &run, &["open-all", "--wait-for-mirrors-s", "60"]);
    assert_eq!(mirrored_b.json()["opened"].as_array().unwrap().len(), 6);
    // a second process of ours on each side, now that the link's ports are in every service
    let mut second_b = probe("b", &run, &["open-all"]);
    assert_eq!(second_b.json()["opened"].as_array().unwrap().len(), 6);
    let mut second_a = probe("a", &run, &["open-all", "--subscribers-only"]);
    assert_eq!(second_a.json()["opened"].as_array().unwrap().len(), 6);
    for p in [&mut first_a, &mut mirrored_b, &mut second_b, &mut second_a] {
        p.release();
        assert!(p.exit().success(), "{}", p.stderr());
    }
    for l in &pair.link {
        assert!(!l.stderr().contains("Failed to bridge"), "{}", l.stderr());
    }
    let [(a, _), (b, _)] = pair.end();
    for s in [&a, &b] {
        for b in s["bridges"].as_array().unwrap() {
            // The links' clock exchange is publish-subscribe only: nobody waits on it.
            let expected = !(b["service"] == "clock" && b["pattern"] == "event");
            assert_eq!(
                b["bridged"], expected,
                "every topic was bridged: {b} in {s}"
            );
        }
    }
}

#[test]
fn a_link_without_an_endpoint_is_a_usage_error() {
    let out = Command::new(bin("uav-link"))
        .args(["--run-id", "x"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2), "{out:?}");
}

#[test]
fn a_bad_endpoint_exits_1_naming_its_flag() {
    let out = Command::new(bin("uav-link"))
        .args(["--run-id", "x", "--connect", "127.0.0.1:7447"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1), "{out:?}");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("--connect `127.0.0.1:7447`"), "{err}");
}

#[test]
fn a_bad_run_id_exits_1_naming_its_flag() {
    let out = Command::new(bin("uav-link"))
        .args(["--run-id", "a.b", "--listen", "tcp/127.0.0.1:0"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1), "{out:?}");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("--run-id: invalid run id `a.b`"), "{err}");
}

#[test]
fn a_run_that_never_becomes_live_ends_the_link_with_status_1() {
    let run = run_id("n");
    let out = Command::new(bin("uav-link"))
        .env("UAV_RT_DOMAIN", "a")
        .args([
            "--run-id",
            &run,
            "--listen",
            "tcp/127.0.0.1:0",
            "--wait-s",
            "0.2",
        ])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1), "{out:?}");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains(&format!("run `{run}` is not live in domain `a`")),
        "{err}"
    );
}

#[test]
fn a_listen_endpoint_in_use_exits_1_naming_the_zenoh_session() {
    let run = run_id("u");
    let mut hold = probe("a", &run, &["hold"]);
    assert_eq!(hold.json()["held"], true);
    let taken = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let endpoint = format!("tcp/127.0.0.1:{}", taken.local_addr().unwrap().port());
    let mut l = link("a", &run, &["--listen", &endpoint]);
    let status = l.exit();
    assert_eq!(status.code(), Some(1), "{}", l.stderr());
    assert!(
        l.stderr().contains("cannot open the zenoh session"),
        "{}",
        l.stderr()
    );
    hold.release();
    assert!(hold.exit().success());
    probe_once("a", &run, &["teardown"]);
}
