//! `uav-stack top` against real stacks: in a pseudo-terminal (as a user runs it) it shows every
//! process with a non-zero rate and ends by itself once the stack has ended; through a pipe it
//! prints plain blocks; SIGTERM ends it; a run that is not live is an error. Nothing here
//! asserts a rate's value or a wall time: only that the figures are there and the exits.

mod common;

use std::io::Read;
use std::os::fd::{FromRawFd, OwnedFd};
use std::process::{Child, ExitStatus, Stdio};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use common::*;
use uav_services::stack::run_info;

/// Bounds that only turn a hang into a failure.
const TOP_LIMIT: Duration = Duration::from_secs(90);
const STACK_LIMIT: Duration = Duration::from_secs(120);

/// The measured rate of a process's row (`<configured> / <measured> Hz`, or `<measured>
/// steps/s` in lockstep), if the row has one.
fn measured_rate(line: &str) -> Option<f64> {
    let end = line.find(" Hz").or_else(|| line.find(" steps/s"))?;
    line[..end].rsplit(' ').next()?.parse().ok()
}

/// The processes that have a row with a non-zero measured rate somewhere in `output`.
fn rated(output: &str) -> Vec<&'static str> {
    ["plant", "position", "attitude"]
        .into_iter()
        .filter(|p| {
            output
                .lines()
                .filter(|l| l.split_whitespace().next() == Some(p))
                .any(|l| measured_rate(l).is_some_and(|r| r > 0.0))
        })
        .collect()
}

/// Waits for `child` at most `limit`; kills it past the bound and fails with `what`.
fn wait_bounded(child: &mut Child, limit: Duration, what: impl Fn() -> String) -> ExitStatus {
    let t0 = Instant::now();
    loop {
        if let Some(status) = child.try_wait().unwrap() {
            return status;
        }
        if t0.elapsed() > limit {
            let _ = child.kill();
            let _ = child.wait();
            panic!("did not end within {limit:?}: {}", what());
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Reads `from` to its end in a thread, into a shared buffer (a pty's master ends with EIO
/// once every slave is closed: the end too).
fn collect(mut from: impl Read + Send + 'static) -> (Arc<Mutex<Vec<u8>>>, JoinHandle<()>) {
    let buf = Arc::new(Mutex::new(Vec::new()));
    let sink = buf.clone();
    let reader = std::thread::spawn(move || {
        let mut chunk = [0u8; 4096];
        while let Ok(n) = from.read(&mut chunk) {
            if n == 0 {
                break;
            }
            sink.lock().unwrap().extend_from_slice(&chunk[..n]);
        }
    });
    (buf, reader)
}

fn text(buf: &Mutex<Vec<u8>>) -> String {
    String::from_utf8_lossy(&buf.lock().unwrap()).replace('\r', "")
}

/// A pseudo-terminal, 60 rows of 220 columns: (master, slave).
fn pty() -> (std::fs::File, OwnedFd) {
    let (mut master, mut slave) = (-1, -1);
    let size = libc::winsize {
        ws_row: 60,
        ws_col: 220,
        ws_xpixel: 0,
        ws_ypixel: 0,
    };
    // SAFETY: openpty with out-pointers to two ints, no name, default termios, a winsize.
    let rc = unsafe {
        libc::openpty(
            &mut master,
            &mut slave,
            std::ptr::null_mut(),
            std::ptr::null(),
            &size,
        )
    };
    assert_eq!(rc, 0, "openpty: {}", std::io::Error::last_os_error());
    // SAFETY: two fresh descriptors that nothing else owns.
    unsafe {
        (
            std::fs::File::from_raw_fd(master),
            OwnedFd::from_raw_fd(slave),
        )
    }
}

/// `uav-stack top` with `args`, its stdin, stdout and stderr the slave of a fresh pty, in a
/// session of its own (the pty its terminal); returns it and what it writes.
fn top_in_a_terminal(args: &[&str]) -> (Child, Arc<Mutex<Vec<u8>>>, JoinHandle<()>) {
    let (master, slave) = pty();
    let mut cmd = uav_stack();
    cmd.arg("top")
        .args(args)
        .stdin(Stdio::from(slave.try_clone().unwrap()))
        .stdout(Stdio::from(slave.try_clone().unwrap()))
        .stderr(Stdio::from(slave));
    // SAFETY: setsid and ioctl are async-signal-safe; nothing else runs in the child.
    unsafe {
        std::os::unix::process::CommandExt::pre_exec(&mut cmd, || {
            libc::setsid();
            libc::ioctl(0, libc::TIOCSCTTY, 0);
            Ok(())
        });
    }
    let child = cmd.spawn().expect("spawn uav-stack top");
    // Our copies of the slave go with the command: the master then ends when top does.
    drop(cmd);
    let (buf, reader) = collect(master);
    (child, buf, reader)
}

fn is_live(run_id: &str) -> bool {
    run_info::live().iter().any(|r| r.run_id() == run_id)
}

#[test]
fn top_in_a_terminal_shows_every_process_with_a_rate_and_ends_by_itself_with_the_stack() {
    let _rt = realtime_lock();
    let run = Run::new("top");
    let log = |name: &str| std::fs::File::create(run.path(name)).unwrap();
    let mut stack = run
        .run_cmd(&["--mode", "realtime", "--duration", "6"])
        .stdout(log("stack.out"))
        .stderr(log("stack.err"))
        .spawn()
        .expect("spawn uav-stack run");
    wait_for_stack(&run.id);
    let stack_said = || std::fs::read_to_string(run.path("stack.err")).unwrap_or_default();

    // Through a pipe, one view: plain text, every process of the run.
    let once = run_bounded(
        uav_stack().args(["top", "--once", "--run-id", &run.id]),
        TOP_LIMIT,
    );
    assert_success(&once, "top --once");
    let once = String::from_utf8_lossy(&once.stdout).to_string();
    assert!(!once.contains('\x1b'), "escapes in a pipe: {once:?}");
    assert!(once.contains(&format!("run {}", run.id)), "{once}");
    for p in ["plant", "position", "attitude"] {
        assert!(
            once.lines().any(|l| l.starts_with(p)),
            "no row for {p}:\n{once}"
        );
    }

    // In a terminal, refreshing until the stack has ended.
    let (mut top, out, reader) = top_in_a_terminal(&["--run-id", &run.id, "--interval-ms", "250"]);
    let status = wait_bounded(&mut top, TOP_LIMIT, || {
        format!("top\n{}\nstack: {}", text(&out), stack_said())
    });
    reader.join().unwrap();
    let shown = text(&out);
    assert!(status.success(), "top: {status}\n{shown}");
    // It ended because the run did: the run is no longer live once top has left.
    assert!(!is_live(&run.id), "top left while run {} lives", run.id);
    assert!(
        shown.contains(&format!("uav-stack top: run {} ended", run.id)),
        "{shown}"
    );
    // A terminal's views replace each other.
    assert!(
        shown.contains("\x1b[H\x1b[2J"),
        "no screen clearing:\n{shown}"
    );
    assert_eq!(
        rated(&shown),
        ["plant", "position", "attitude"],
        "a process never showed a non-zero rate:\n{shown}"
    );
    let status = wait_bounded(&mut stack, STACK_LIMIT, stack_said);
    assert!(status.success(), "stack: {status}\n{}", stack_said());
    run.assert_nothing_left();
}

#[test]
fn top_of_a_lockstep_stack_shows_steps_per_second_and_a_sigterm_ends_it_with_status_0() {
    let run = Run::new("topls");
    let mut stack = start_background_stack(&run);
    let mut top = uav_stack()
        .args(["top", "--run-id", &run.id, "--interval-ms", "200"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn uav-stack top");
    let (out, reader) = collect(top.stdout.take().unwrap());
    let t0 = Instant::now();
    while rated(&text(&out)).len() < 3 {
        assert!(
            t0.elapsed() < TOP_LIMIT && top.try_wait().unwrap().is_none(),
            "no rate for every process:\n{}",
            text(&out)
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    // SAFETY: signalling our own children.
    unsafe { libc::kill(top.id() as i32, libc::SIGTERM) };
    let status = wait_bounded(&mut top, TOP_LIMIT, || text(&out));
    reader.join().unwrap();
    assert!(status.success(), "top after SIGTERM: {status}");
    let shown = text(&out);
    assert!(shown.contains(" steps/s"), "{shown}");
    assert!(
        !shown.contains(" Hz"),
        "a wall-clock rate in lockstep:\n{shown}"
    );
    unsafe { libc::kill(stack.id() as i32, libc::SIGTERM) };
    wait_bounded(&mut stack, STACK_LIMIT, String::new);
}

#[test]
fn top_of_a_run_that_is_not_live_says_so_and_exits_1() {
    let id = format!("t{}none", std::process::id() % 100_000);
    let out = run_bounded(uav_stack().args(["top", "--run-id", &id]), TOP_LIMIT);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    assert!(
        stderr.contains(&format!("no running stack of yours has run id `{id}`")),
        "{stderr}"
    );
    // A refresh interval out of range is refused before anything is shown.
    let out = run_bounded(uav_stack().args(["top", "--interval-ms", "5"]), TOP_LIMIT);
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--interval-ms 5"));
}
