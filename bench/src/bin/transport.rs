//! One-way latency of our own messages over five transports, same harness, same pinning.
//!
//! ```text
//! cargo run --release -p uav-bench --bin transport -- [--samples 20000] [--warmup 1000]
//!     [--interval-us 500] [--dma both|off|on] [--fifo PRIO] [--out results]
//! ```
//!
//! Two **processes**, as in the stack: this one pinned to core 0 and a child (this binary
//! re-executed with `--child KIND`) pinned to core 1. Every `interval` the parent sends an `Imu`
//! (128 bytes, core 0 to core 1, as plant to attitude loop); the child answers at once with an
//! `Actuator` (80 bytes, core 1 to core 0). Both ends stamp `CLOCK_MONOTONIC` (shared by the two
//! cores): the ping carries its send time, the child stamps its receive time into the reply,
//! which carries its own send time. So both directions are measured **one way** directly
//! (no round-trip halving); `rtt/2` is reported beside as a cross-check. The pacing matters: a
//! receiver that has been blocked for `interval` sits on a halted vCPU, as the stack's loops do.
//!
//! Transports: iceoryx2 through `uav_runtime::ipc` (our topics, QoS and ports) busy-polled
//! (the receiver sleeps until half an interval before the next message is due, then spins, as
//! a timer loop with sleep-then-spin does) and with event wake-up (`Listener::wait`); a Unix
//! datagram socket, UDP on loopback and a pair of FIFOs (pipes), each with blocking reads.
//! With `--dma both` every transport runs twice: once as the machine is, once with
//! `/dev/cpu_dma_latency` held at 0 (idle CPUs poll instead of halting, as cyclictest does).
//!
//! Writes `<out>/transport/report.md`, `report.json` and `percentiles.<condition>.png|svg`.

use std::ffi::OsString;
use std::io::{BufRead, BufReader, Read, Write};
use std::os::unix::net::UnixDatagram;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use clap::Parser;
use hdrhistogram::Histogram;
use serde_json::{Value, json};
use uav_bench::args::{at_least_one, fifo_priority};
use uav_msgs::{Actuator, ActuatorTopic, Imu, ImuTopic};
use uav_report::latency::Percentiles;
use uav_runtime::clock::{now_ns, sleep_until_ns};
use uav_runtime::ipc::{self, Ipc, Wakeup};
use uav_runtime::latency;
use uav_runtime::rt::{self, RtRequest};

const KINDS: [&str; 5] = ["iox-poll", "iox-event", "unix-dgram", "udp", "pipe"];
/// A reply not seen within this time is counted lost.
const REPLY_TIMEOUT: Duration = Duration::from_millis(200);

/// One-way latency of our own messages over five transports, same harness, same pinning.
///
/// Two processes, as in the stack: this one pinned to core 0 and a child pinned to core 1.
/// Every interval the parent sends an `Imu` (128 bytes, core 0 to core 1, as plant to attitude
/// loop); the child answers at once with an `Actuator` (80 bytes, core 1 to core 0). Both ends
/// stamp CLOCK_MONOTONIC, so both directions are measured one way directly; rtt/2 is reported
/// beside as a cross-check.
///
/// Transports: iceoryx2 through `uav_runtime::ipc` busy-polled (sleep until half an interval
/// before the message is due, then spin) and with event wake-up; a Unix datagram socket, UDP
/// on loopback and a pair of FIFOs (pipes), each with blocking reads. With `--dma both` every
/// transport runs twice: once as the machine is, once with /dev/cpu_dma_latency held at 0.
///
/// Writes <out>/transport/report.md, report.json and percentiles.<condition>.png|svg.
#[derive(Debug, Clone, Parser)]
#[command(name = "transport", args_override_self = true)]
struct Cli {
    /// Pings measured per transport and condition, after the warm-up (at least 1).
    #[arg(long, value_name = "N", default_value_t = 20_000, value_parser = at_least_one::<u64>)]
    samples: u64,
    /// Pings sent before the measured ones and not counted (0 or more).
    #[arg(long, value_name = "N", default_value_t = 1_000)]
    warmup: u64,
    /// Time between two pings, in microseconds (1 to 1 000 000).
    #[arg(long, value_name = "U", default_value_t = 500, value_parser = interval_us)]
    interval_us: u64,
    /// With /dev/cpu_dma_latency held at 0, without, or both (each transport runs once per
    /// condition).
    #[arg(long, value_enum, default_value_t = DmaConditions::Both)]
    dma: DmaConditions,
    /// SCHED_FIFO priority of both processes (1..=99; default: none, SCHED_OTHER); needs root or
    /// an rtprio limit, the report says whether it was applied.
    #[arg(long, value_name = "PRIO", value_parser = fifo_priority)]
    fifo: Option<i32>,
    /// Results directory: the report goes to DIR/transport (report.md, report.json, the plots).
    /// `--results`, its old name, still works.
    #[arg(long, alias = "results", value_name = "DIR", default_value = "results")]
    out: PathBuf,
    /// Internal: be the child end of transport KIND.
    #[arg(long, value_name = "KIND", hide = true)]
    child: Option<String>,
    /// Internal: the child's directory for sockets and FIFOs.
    #[arg(long, value_name = "DIR", hide = true)]
    dir: Option<PathBuf>,
    /// Internal: the child's iceoryx2 run id.
    #[arg(long, value_name = "ID", hide = true)]
    run: Option<String>,
    /// Internal: the parent's UDP port.
    #[arg(long, value_name = "PORT", hide = true, default_value_t = 0)]
    port: u16,
}

/// `--interval-us`: 1 to 1 000 000 microseconds.
fn interval_us(v: &str) -> Result<u64, String> {
    match at_least_one::<u64>(v)? {
        u if u <= 1_000_000 => Ok(u),
        _ => Err("must be at most 1000000 (one second)".into()),
    }
}

/// The `/dev/cpu_dma_latency` conditions of a run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum DmaConditions {
    /// As the machine is, then held at 0.
    Both,
    /// As the machine is (not held).
    Off,
    /// Held at 0: idle CPUs poll instead of halting, as under cyclictest.
    On,
}

/// The validated options of a run (the parent's or the child's).
#[derive(Debug, Clone)]
struct Args {
    samples: u64,
    warmup: u64,
    interval_ns: u64,
    /// The conditions in order: `false` not holding `/dev/cpu_dma_latency`, `true` holding it.
    dma: Vec<bool>,
    fifo: Option<i32>,
    out: PathBuf,
    child: Option<String>,
    dir: PathBuf,
    run: String,
    port: u16,
}

impl From<Cli> for Args {
    fn from(c: Cli) -> Args {
        Args {
            samples: c.samples,
            warmup: c.warmup,
            interval_ns: c.interval_us * 1000,
            dma: match c.dma {
                DmaConditions::Both => vec![false, true],
                DmaConditions::Off => vec![false],
                DmaConditions::On => vec![true],
            },
            fifo: c.fifo,
            out: c.out,
            child: c.child,
            dir: c.dir.unwrap_or_default(),
            run: c.run.unwrap_or_default(),
            port: c.port,
        }
    }
}

fn bytes_of<T: Copy>(v: &T) -> &[u8] {
    // SAFETY: T is one of our flat repr(C) messages of u64/f64 fields (no padding, see uav-msgs'
    // layout test); reading its bytes is sound.
    unsafe { std::slice::from_raw_parts((v as *const T).cast::<u8>(), size_of::<T>()) }
}

fn from_bytes<T: Copy>(b: &[u8]) -> Option<T> {
    (b.len() == size_of::<T>()).then(|| {
        // SAFETY: exactly size_of::<T>() bytes; every bit pattern is a valid u64/f64 struct.
        unsafe { std::ptr::read_unaligned(b.as_ptr().cast::<T>()) }
    })
}

fn setup_rt(core: usize, fifo: Option<i32>) -> Vec<String> {
    rt::apply(&RtRequest {
        core: Some(core),
        mlockall: true,
        fifo_priority: fifo,
        timer_slack_ns: Some(1),
    })
    .iter()
    .map(|o| o.to_string())
    .collect()
}

/// Holds `/dev/cpu_dma_latency` at 0 while alive.
struct DmaLatency(#[allow(dead_code)] std::fs::File);

fn hold_dma_latency() -> Result<DmaLatency, String> {
    let mut f = std::fs::OpenOptions::new()
        .write(true)
        .open("/dev/cpu_dma_latency")
        .map_err(|e| e.to_string())?;
    f.write_all(&0i32.to_ne_bytes())
        .map_err(|e| e.to_string())?;
    Ok(DmaLatency(f))
}

// ---------------------------------------------------------------------------------------------
// The two ends of a transport

/// The parent's end: send a ping, receive the reply.
trait Ping {
    /// Sends `m`, stamping `m.header.publish_ns`; returns the send time.
    fn send(&mut self, m: Imu) -> u64;
    /// The reply to ping `seq`, with the time it was received; `None` after [`REPLY_TIMEOUT`].
    fn recv(&mut self, seq: u64) -> Option<(Actuator, u64)>;
}

/// The child's end: receive a ping, send the reply.
trait Pong {
    fn recv(&mut self) -> Option<(Imu, u64)>;
    fn send(&mut self, m: Actuator);
}

fn stamp(m: &mut Imu) -> u64 {
    let t = now_ns();
    m.header.publish_ns = t;
    t
}

struct IoxPing {
    _ipc: Ipc,
    tx: ipc::Publisher<ImuTopic>,
    rx: ipc::Subscriber<ActuatorTopic>,
    listener: Option<ipc::Listener<ActuatorTopic>>,
}

impl Ping for IoxPing {
    fn send(&mut self, m: Imu) -> u64 {
        self.tx.send(m).expect("iceoryx2 send").publish_ns
    }
    fn recv(&mut self, seq: u64) -> Option<(Actuator, u64)> {
        let end = now_ns() + REPLY_TIMEOUT.as_nanos() as u64;
        loop {
            if let Some(l) = &self.listener {
                l.wait(REPLY_TIMEOUT).expect("wait");
            }
            if let Some(m) = self.rx.latest().expect("receive") {
                let t = now_ns();
                if m.header.tick == seq {
                    return Some((m, t));
                }
            } else if self.listener.is_none() {
                std::hint::spin_loop();
            }
            if now_ns() > end {
                return None;
            }
        }
    }
}

struct IoxPong {
    _ipc: Ipc,
    tx: ipc::Publisher<ActuatorTopic>,
    rx: ipc::Subscriber<ImuTopic>,
    listener: Option<ipc::Listener<ImuTopic>>,
    interval_ns: u64,
    /// Send time of the last ping (on the sender's grid).
    last_sent_ns: u64,
}

impl Pong for IoxPong {
    fn recv(&mut self) -> Option<(Imu, u64)> {
        if self.listener.is_none() && self.last_sent_ns > 0 {
            // polled like a timer loop on the sender's grid: sleep, then spin from half an
            // interval before the next ping is due (a late wake-up delays one sample only)
            sleep_until_ns(self.last_sent_ns + self.interval_ns / 2, 0);
        }
        loop {
            if let Some(l) = &self.listener {
                l.wait(Duration::from_secs(1)).ok()?;
            }
            if let Some(m) = self.rx.latest().ok()? {
                let t = now_ns();
                self.last_sent_ns = m.header.publish_ns;
                return Some((m, t));
            }
            if self.listener.is_none() {
                std::hint::spin_loop();
            }
        }
    }
    fn send(&mut self, m: Actuator) {
        // the publisher stamps publish_ns; seq is our own (the ping's)
        let _ = self.tx.send(m);
    }
}

/// A byte transport with blocking reads (socket or FIFO).
struct Bytes<R, W> {
    r: R,
    w: W,
    buf: [u8; 256],
}

trait ReadMsg {
    fn read_msg(&mut self, buf: &mut [u8]) -> Option<usize>;
}
trait WriteMsg {
    fn write_msg(&mut self, b: &[u8]);
}

impl ReadMsg for UnixDatagram {
    fn read_msg(&mut self, buf: &mut [u8]) -> Option<usize> {
        self.recv(buf).ok()
    }
}
impl WriteMsg for UnixDatagram {
    fn write_msg(&mut self, b: &[u8]) {
        let _ = self.send(b);
    }
}
impl ReadMsg for std::net::UdpSocket {
    fn read_msg(&mut self, buf: &mut [u8]) -> Option<usize> {
        self.recv(buf).ok()
    }
}
impl WriteMsg for std::net::UdpSocket {
    fn write_msg(&mut self, b: &[u8]) {
        let _ = self.send(b);
    }
}
/// A FIFO read end; messages are fixed-size, each written in one `write` (atomic under
/// PIPE_BUF).
struct FifoRead(std::fs::File, usize);
impl ReadMsg for FifoRead {
    fn read_msg(&mut self, buf: &mut [u8]) -> Option<usize> {
        self.0.read_exact(&mut buf[..self.1]).ok().map(|_| self.1)
    }
}
impl WriteMsg for std::fs::File {
    fn write_msg(&mut self, b: &[u8]) {
        let _ = self.write_all(b);
    }
}

impl<R: ReadMsg, W: WriteMsg> Ping for Bytes<R, W> {
    fn send(&mut self, mut m: Imu) -> u64 {
        let t = stamp(&mut m);
        self.w.write_msg(bytes_of(&m));
        t
    }
    fn recv(&mut self, seq: u64) -> Option<(Actuator, u64)> {
        let end = now_ns() + REPLY_TIMEOUT.as_nanos() as u64;
        loop {
            let n = self.r.read_msg(&mut self.buf)?;
            let t = now_ns();
            if let Some(m) = from_bytes::<Actuator>(&self.buf[..n])
                && m.header.tick == seq
            {
                return Some((m, t));
            }
            if t > end {
                return None;
            }
        }
    }
}

impl<R: ReadMsg, W: WriteMsg> Pong for Bytes<R, W> {
    fn recv(&mut self) -> Option<(Imu, u64)> {
        loop {
            let n = self.r.read_msg(&mut self.buf)?;
            let t = now_ns();
            if let Some(m) = from_bytes::<Imu>(&self.buf[..n]) {
                return Some((m, t));
            }
        }
    }
    fn send(&mut self, mut m: Actuator) {
        m.header.publish_ns = now_ns();
        self.w.write_msg(bytes_of(&m));
    }
}

fn mkfifo(p: &Path) {
    let c = std::ffi::CString::new(p.as_os_str().as_encoded_bytes()).expect("path");
    // SAFETY: valid NUL-terminated path.
    let rc = unsafe { libc::mkfifo(c.as_ptr(), 0o600) };
    assert_eq!(rc, 0, "mkfifo {}", p.display());
}

// ---------------------------------------------------------------------------------------------
// Child

fn child_main(a: &Args, kind: &str) {
    let rt = setup_rt(1, a.fifo);
    let fifo_ok = a.fifo.is_some()
        && rt
            .iter()
            .any(|l| l.contains("SCHED_FIFO") && l.ends_with("applied"));
    let ready = |extra: String| {
        println!("ready {extra} fifo={fifo_ok}");
        std::io::stdout().flush().ok();
    };
    let mut pong: Box<dyn Pong> = match kind {
        "iox-poll" | "iox-event" => {
            let event = kind == "iox-event";
            let ipc = Ipc::new(&a.run, "pong").expect("node");
            let rx = ipc.subscriber::<ImuTopic>().expect("subscriber");
            let tx = ipc
                .publisher::<ActuatorTopic>(if event {
                    Wakeup::Notify
                } else {
                    Wakeup::Silent
                })
                .expect("publisher");
            let listener = event.then(|| ipc.listener::<ImuTopic>().expect("listener"));
            ready(String::new());
            Box::new(IoxPong {
                _ipc: ipc,
                tx,
                rx,
                listener,
                interval_ns: a.interval_ns,
                last_sent_ns: 0,
            })
        }
        "unix-dgram" => {
            let s = UnixDatagram::bind(a.dir.join("child.sock")).expect("bind");
            s.connect(a.dir.join("parent.sock")).expect("connect");
            let w = s.try_clone().expect("clone");
            ready(String::new());
            Box::new(Bytes {
                r: s,
                w,
                buf: [0; 256],
            })
        }
        "udp" => {
            let s = std::net::UdpSocket::bind("127.0.0.1:0").expect("bind");
            s.connect(("127.0.0.1", a.port)).expect("connect");
            let port = s.local_addr().expect("addr").port();
            let w = s.try_clone().expect("clone");
            ready(port.to_string());
            Box::new(Bytes {
                r: s,
                w,
                buf: [0; 256],
            })
        }
        "pipe" => {
            let r = std::fs::File::open(a.dir.join("ping")).expect("open ping");
            let w = std::fs::OpenOptions::new()
                .write(true)
                .open(a.dir.join("pong"))
                .expect("open pong");
            ready(String::new());
            Box::new(Bytes {
                r: FifoRead(r, size_of::<Imu>()),
                w,
                buf: [0; 256],
            })
        }
        _ => panic!("unknown transport {kind}"),
    };
    while let Some((m, t)) = pong.recv() {
        if m.header.tick == u64::MAX {
            break;
        }
        let mut reply = Actuator::default();
        reply.header.tick = m.header.tick;
        reply.header.sample_ns = t;
        pong.send(reply);
    }
}

// ---------------------------------------------------------------------------------------------
// Parent

#[derive(Debug)]
struct Measured {
    kind: &'static str,
    dma: bool,
    /// Both directions, one way.
    oneway: Histogram<u64>,
    forward: Histogram<u64>,
    back: Histogram<u64>,
    rtt_half: Histogram<u64>,
    lost: u64,
    child_fifo: bool,
}

/// The command line of the child end of `kind` (parsed by [`Cli`] like any other).
fn child_args(a: &Args, kind: &str, run: &str, port: u16) -> Vec<OsString> {
    let mut v: Vec<OsString> = ["--child", kind, "--run", run, "--port", &port.to_string()]
        .iter()
        .map(OsString::from)
        .collect();
    v.extend([
        "--interval-us".into(),
        (a.interval_ns / 1000).to_string().into(),
    ]);
    v.extend(["--dir".into(), a.dir.clone().into_os_string()]);
    if let Some(p) = a.fifo {
        v.extend(["--fifo".into(), p.to_string().into()]);
    }
    v
}

fn spawn_child(a: &Args, kind: &str, run: &str, port: u16) -> Child {
    Command::new(std::env::current_exe().expect("exe"))
        .args(child_args(a, kind, run, port))
        .stdout(Stdio::piped())
        .spawn()
        .expect("spawn child")
}

fn read_ready(child: &mut Child) -> (String, bool) {
    let out = child.stdout.take().expect("stdout");
    let mut line = String::new();
    BufReader::new(out)
        .read_line(&mut line)
        .expect("ready line");
    let mut it = line.split_whitespace();
    assert_eq!(it.next(), Some("ready"), "child said `{line}`");
    let rest: Vec<&str> = it.collect();
    let fifo = rest.contains(&"fifo=true");
    let extra = rest
        .iter()
        .find(|s| !s.starts_with("fifo="))
        .unwrap_or(&"")
        .to_string();
    (extra, fifo)
}

fn measure(a: &Args, kind: &'static str, dma: bool) -> Measured {
    let run = format!("tr{}-{}", std::process::id(), &kind[..3]);
    ipc::teardown(&run);
    let _ = std::fs::remove_dir_all(&a.dir);
    std::fs::create_dir_all(&a.dir).expect("tmp dir");
    let (mut child, mut ping, child_fifo): (Child, Box<dyn Ping>, bool) = match kind {
        "iox-poll" | "iox-event" => {
            let event = kind == "iox-event";
            let ipc = Ipc::new(&run, "ping").expect("node");
            let tx = ipc
                .publisher::<ImuTopic>(if event {
                    Wakeup::Notify
                } else {
                    Wakeup::Silent
                })
                .expect("publisher");
            let rx = ipc.subscriber::<ActuatorTopic>().expect("subscriber");
            let listener = event.then(|| ipc.listener::<ActuatorTopic>().expect("listener"));
            let mut c = spawn_child(a, kind, &run, 0);
            let (_, f) = read_ready(&mut c);
            (
                c,
                Box::new(IoxPing {
                    _ipc: ipc,
                    tx,
                    rx,
                    listener,
                }),
                f,
            )
        }
        "unix-dgram" => {
            let s = UnixDatagram::bind(a.dir.join("parent.sock")).expect("bind");
            s.set_read_timeout(Some(REPLY_TIMEOUT)).ok();
            let mut c = spawn_child(a, kind, &run, 0);
            let (_, f) = read_ready(&mut c);
            s.connect(a.dir.join("child.sock")).expect("connect");
            let w = s.try_clone().expect("clone");
            (
                c,
                Box::new(Bytes {
                    r: s,
                    w,
                    buf: [0; 256],
                }),
                f,
            )
        }
        "udp" => {
            let s = std::net::UdpSocket::bind("127.0.0.1:0").expect("bind");
            s.set_read_timeout(Some(REPLY_TIMEOUT)).ok();
            let port = s.local_addr().expect("addr").port();
            let mut c = spawn_child(a, kind, &run, port);
            let (p, f) = read_ready(&mut c);
            s.connect(("127.0.0.1", p.parse::<u16>().expect("port")))
                .expect("connect");
            let w = s.try_clone().expect("clone");
            (
                c,
                Box::new(Bytes {
                    r: s,
                    w,
                    buf: [0; 256],
                }),
                f,
            )
        }
        "pipe" => {
            mkfifo(&a.dir.join("ping"));
            mkfifo(&a.dir.join("pong"));
            let mut c = spawn_child(a, kind, &run, 0);
            let w = std::fs::OpenOptions::new()
                .write(true)
                .open(a.dir.join("ping"))
                .expect("open ping");
            let r = std::fs::File::open(a.dir.join("pong")).expect("open pong");
            let (_, f) = read_ready(&mut c);
            (
                c,
                Box::new(Bytes {
                    r: FifoRead(r, size_of::<Actuator>()),
                    w,
                    buf: [0; 256],
                }),
                f,
            )
        }
        _ => unreachable!(),
    };
    let mut m = Measured {
        kind,
        dma,
        oneway: latency::new_histogram(),
        forward: latency::new_histogram(),
        back: latency::new_histogram(),
        rtt_half: latency::new_histogram(),
        lost: 0,
        child_fifo,
    };
    let total = a.warmup + a.samples;
    let t0 = now_ns() + 20_000_000;
    for i in 0..total {
        sleep_until_ns(t0 + i * a.interval_ns, 30_000);
        let mut msg = Imu::default();
        // The ping's number goes in `tick`: iceoryx2's publisher stamps `seq` with its own
        // count, which a pong that missed the first pings (sent before it connected) would
        // answer out of step.
        msg.header.tick = i;
        let sent = ping.send(msg);
        let Some((reply, t)) = ping.recv(i) else {
            m.lost += (i >= a.warmup) as u64;
            continue;
        };
        if i < a.warmup {
            continue;
        }
        let fwd = reply.header.sample_ns.saturating_sub(sent);
        let back = t.saturating_sub(reply.header.publish_ns);
        latency::record_clamped(&mut m.forward, fwd);
        latency::record_clamped(&mut m.back, back);
        latency::record_clamped(&mut m.oneway, fwd);
        latency::record_clamped(&mut m.oneway, back);
        latency::record_clamped(&mut m.rtt_half, t.saturating_sub(sent) / 2);
    }
    let mut stop = Imu::default();
    stop.header.tick = u64::MAX;
    ping.send(stop);
    drop(ping);
    let deadline = now_ns() + 2_000_000_000;
    while child.try_wait().ok().flatten().is_none() && now_ns() < deadline {
        std::thread::sleep(Duration::from_millis(10));
    }
    if child.try_wait().ok().flatten().is_none() {
        let _ = child.kill();
        let _ = child.wait();
    }
    ipc::teardown(&run);
    let _ = std::fs::remove_dir_all(&a.dir);
    m
}

// ---------------------------------------------------------------------------------------------
// Report

fn read_trim(p: &str) -> String {
    std::fs::read_to_string(p)
        .map(|s| s.trim().to_string())
        .unwrap_or_else(|_| "?".into())
}

fn cpu_model() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split_once(':'))
                .map(|(_, v)| v.trim().to_string())
        })
        .unwrap_or_else(|| "?".into())
}

fn us(ns: u64) -> String {
    let v = ns as f64 / 1000.0;
    if v < 10.0 {
        format!("{v:.2}")
    } else {
        format!("{v:.1}")
    }
}

fn ratio(a: u64, b: u64) -> String {
    if b == 0 {
        "-".into()
    } else {
        let r = a as f64 / b as f64;
        if r < 0.1 {
            format!("{r:.3}x")
        } else {
            format!("{r:.1}x")
        }
    }
}

fn pjson(p: &Percentiles) -> Value {
    json!({"n": p.n, "p50_ns": p.p50_ns, "p90_ns": p.p90_ns, "p99_ns": p.p99_ns,
           "p99_9_ns": p.p99_9_ns, "max_ns": p.max_ns})
}

fn main() {
    let mut a = Args::from(Cli::parse());
    if let Some(kind) = a.child.clone() {
        child_main(&a, &kind);
        return;
    }
    a.dir = uav_runtime::scratch_path("transport");
    let rt_lines = setup_rt(0, a.fifo);
    for l in &rt_lines {
        eprintln!("{l}");
    }
    let parent_fifo = a.fifo.is_some()
        && rt_lines
            .iter()
            .any(|l| l.contains("SCHED_FIFO") && l.ends_with("applied"));
    let load_before = read_trim("/proc/loadavg");
    let mut all = Vec::new();
    let mut dma_status = Vec::new();
    for &dma in &a.dma {
        let held = if dma {
            match hold_dma_latency() {
                Ok(h) => Some(h),
                Err(e) => {
                    eprintln!(
                        "cannot hold /dev/cpu_dma_latency at 0: {e}; skipping that condition"
                    );
                    dma_status.push(format!("refused: {e}"));
                    continue;
                }
            }
        } else {
            None
        };
        dma_status.push(if dma {
            "held at 0".into()
        } else {
            "not held".into()
        });
        for kind in KINDS {
            eprintln!(
                "transport {kind} (cpu_dma_latency {}): {} samples every {} us",
                if dma { "0" } else { "not held" },
                a.samples,
                a.interval_ns / 1000
            );
            let m = measure(&a, kind, dma);
            let p = Percentiles::of(&m.oneway);
            eprintln!(
                "  one-way p50 {} us, p99 {} us, max {} us, lost {}",
                us(p.p50_ns),
                us(p.p99_ns),
                us(p.max_ns),
                m.lost
            );
            all.push(m);
        }
        drop(held);
    }
    let load_after = read_trim("/proc/loadavg");
    let osrelease = read_trim("/proc/sys/kernel/osrelease");
    let version = read_trim("/proc/sys/kernel/version");
    let clocksource = read_trim("/sys/devices/system/clocksource/clocksource0/current_clocksource");
    let idle = read_trim("/sys/devices/system/cpu/cpuidle/current_driver");
    let model = cpu_model();
    let nproc = rt::online_cores();
    let child_fifo = all.iter().all(|m| m.child_fifo);
    let fifo_text = match a.fifo {
        None => "not requested (SCHED_OTHER, timer slack 1 ns)".to_string(),
        Some(p) => format!(
            "requested at {p}: parent {}, child {}",
            if parent_fifo { "applied" } else { "refused" },
            if child_fifo { "applied" } else { "refused" }
        ),
    };

    let out = a.out.join("transport");
    std::fs::create_dir_all(&out).expect("results dir");
    let mut md = String::new();
    md.push_str("# Transport: one-way latency of our messages\n\n");
    md.push_str(&format!(
        "Two processes pinned to cores 0 and 1 (`mlockall`, timer slack 1 ns). Every {} µs the \
         process on core 0 sends an `Imu` ({} bytes); the one on core 1 answers at once with an \
         `Actuator` ({} bytes). One-way latency from `CLOCK_MONOTONIC` stamps at both ends \
         (both directions, {} pings each after {} warm-up pings); `rtt/2` beside as a \
         cross-check. iceoryx2 goes through `uav_runtime::ipc` (our topics and QoS); its polled \
         receiver sleeps until half an interval before the message is due, then spins; every \
         other receiver blocks.\n\n",
        a.interval_ns / 1000,
        size_of::<Imu>(),
        size_of::<Actuator>(),
        a.samples,
        a.warmup
    ));
    md.push_str("## Machine\n\n");
    md.push_str(&format!(
        "* kernel: {osrelease} `{version}`\n* CPU: {model}, nproc {nproc}\n* clocksource: \
         {clocksource}, cpuidle driver: {idle}\n* load average before: {load_before}; after: \
         {load_after}\n* SCHED_FIFO: {fifo_text}\n* /dev/cpu_dma_latency: {}\n\n",
        dma_status.join(", then ")
    ));
    let mut jrows = Vec::new();
    for &dma in &a.dma {
        let rows: Vec<&Measured> = all.iter().filter(|m| m.dma == dma).collect();
        if rows.is_empty() {
            continue;
        }
        let cond = if dma { "dma0" } else { "idle-default" };
        let find = |k: &str| {
            rows.iter()
                .find(|m| m.kind == k)
                .map(|m| Percentiles::of(&m.oneway))
        };
        let (poll, event) = (find("iox-poll").unwrap(), find("iox-event").unwrap());
        md.push_str(&format!(
            "## {}\n\nOne way, µs. Ratios: p50 and p99 over iceoryx2 polled / event.\n\n\
             | transport | n | p50 | p90 | p99 | p99.9 | max | lost | fwd p50 | back p50 | rtt/2 p50 | p50 / poll | p99 / poll | p50 / event | p99 / event |\n\
             |---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n",
            if dma {
                "/dev/cpu_dma_latency held at 0"
            } else {
                "/dev/cpu_dma_latency not held (idle vCPUs halt)"
            }
        ));
        for m in &rows {
            let p = Percentiles::of(&m.oneway);
            let f = Percentiles::of(&m.forward);
            let b = Percentiles::of(&m.back);
            let r = Percentiles::of(&m.rtt_half);
            md.push_str(&format!(
                "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |\n",
                m.kind,
                p.n,
                us(p.p50_ns),
                us(p.p90_ns),
                us(p.p99_ns),
                us(p.p99_9_ns),
                us(p.max_ns),
                m.lost,
                us(f.p50_ns),
                us(b.p50_ns),
                us(r.p50_ns),
                ratio(p.p50_ns, poll.p50_ns),
                ratio(p.p99_ns, poll.p99_ns),
                ratio(p.p50_ns, event.p50_ns),
                ratio(p.p99_ns, event.p99_ns),
            ));
            jrows.push(json!({
                "transport": m.kind,
                "condition": cond,
                "cpu_dma_latency_held": dma,
                "one_way": pjson(&p),
                "forward": pjson(&f),
                "back": pjson(&b),
                "rtt_half": pjson(&r),
                "lost": m.lost,
                "p50_over_iox_poll": p.p50_ns as f64 / poll.p50_ns.max(1) as f64,
                "p99_over_iox_poll": p.p99_ns as f64 / poll.p99_ns.max(1) as f64,
                "p50_over_iox_event": p.p50_ns as f64 / event.p50_ns.max(1) as f64,
                "p99_over_iox_event": p.p99_ns as f64 / event.p99_ns.max(1) as f64,
            }));
        }
        md.push('\n');
        let curves: Vec<(String, &Histogram<u64>)> = rows
            .iter()
            .map(|m| (m.kind.to_string(), &m.oneway))
            .collect();
        for ext in ["png", "svg"] {
            let title = format!(
                "one-way latency, {}",
                if dma {
                    "cpu_dma_latency 0"
                } else {
                    "default idle"
                }
            );
            uav_report::plots::percentile_plot(
                &out.join(format!("percentiles.{cond}.{ext}")),
                &title,
                &curves,
            )
            .expect("plot");
        }
        md.push_str(&format!("![percentiles](percentiles.{cond}.png)\n\n"));
    }
    let report = json!({
        "samples": a.samples,
        "warmup": a.warmup,
        "interval_ns": a.interval_ns,
        "measure": "one-way from CLOCK_MONOTONIC stamps at both ends, both directions; rtt_half as cross-check",
        "messages": {"forward": "Imu", "forward_bytes": size_of::<Imu>(), "back": "Actuator", "back_bytes": size_of::<Actuator>()},
        "pinning": {"parent_core": 0, "child_core": 1, "processes": true},
        "machine": {
            "kernel": osrelease, "kernel_version": version, "cpu_model": model, "nproc": nproc,
            "clocksource": clocksource, "cpuidle_driver": idle,
            "loadavg_before": load_before, "loadavg_after": load_after,
            "sched_fifo": fifo_text, "sched_fifo_applied": parent_fifo && child_fifo,
            "cpu_dma_latency": dma_status,
        },
        "rows": jrows,
    });
    uav_bench::write_report(&out, &md, &report);
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::CommandFactory;

    #[test]
    fn the_command_line_is_well_formed() {
        Cli::command().debug_assert();
    }

    #[test]
    fn the_child_parses_the_command_line_its_parent_gives_it() {
        let parent = Args::from(
            Cli::try_parse_from(["transport", "--interval-us", "250", "--fifo", "40"]).unwrap(),
        );
        let parent = Args {
            dir: PathBuf::from("/tmp/uav-transport-1"),
            ..parent
        };
        let argv = child_args(&parent, "udp", "tr1-udp", 40_000);
        let child = Args::from(
            Cli::try_parse_from(std::iter::once("transport".into()).chain(argv)).unwrap(),
        );
        assert_eq!(child.child.as_deref(), Some("udp"));
        assert_eq!(child.run, "tr1-udp");
        assert_eq!(child.port, 40_000);
        assert_eq!(child.interval_ns, 250_000);
        assert_eq!(child.dir, parent.dir);
        assert_eq!(child.fifo, Some(40));
    }

    #[test]
    fn defaults_are_the_documented_ones() {
        let a = Args::from(Cli::try_parse_from(["transport"]).unwrap());
        assert_eq!(
            (a.samples, a.warmup, a.interval_ns),
            (20_000, 1_000, 500_000)
        );
        assert_eq!(a.dma, vec![false, true]);
        assert_eq!((a.fifo, a.out), (None, PathBuf::from("results")));
        // the old name of the output folder still works
        let old = Args::from(Cli::try_parse_from(["transport", "--results", "r"]).unwrap());
        assert_eq!(old.out, PathBuf::from("r"));
        assert!(a.child.is_none());
    }
}
