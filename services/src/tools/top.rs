//! `uav-stack top`: a live view of the user's running stacks. It lists every live run (its
//! lock held: [`run_info::live`]) and shows, refreshing, one row per process of the runs it
//! watches: rate, wake-up lateness p50/p99 of the last statistics interval, deadline misses,
//! input ages, failsafe state, restarts and whether its heartbeat advances.
//!
//! **It cannot disturb the loops.** Everything it shows is read from shared memory through
//! read-only mappings (`O_RDONLY`, `PROT_READ`): each process's live figures
//! ([`uav_runtime::live_stats`], written by the process's timing-files writer thread once an
//! interval and by one atomic store when its failsafe state changes) and its heartbeat. A
//! reader takes no lock a loop takes, sends nothing, creates nothing, and a seqlock lets it
//! retry instead of making the writer wait. Each refresh maps the segments afresh and unmaps
//! them, so a torn-down run leaves nothing mapped here.
//!
//! It watches the runs named by `--run-id`, or else every run live when it starts, and ends
//! with status 0 once they have all ended (their run no longer live), or on SIGINT/SIGTERM.
//! With no live run to watch it says so and exits with status 1.

use std::collections::HashMap;
use std::io::{IsTerminal, Write};
use std::time::{Duration, Instant};

use clap::Args;
use uav_runtime::clock::now_ns;
use uav_runtime::heartbeat::HeartbeatReader;
use uav_runtime::live_stats::{LiveReadError, LiveReader, LiveRecord};
use uav_runtime::shm::SegmentOpenError;
use uav_runtime::shutdown::{install_stop_handler, stop_requested};

use crate::error::CommandError;
use crate::events::{FailsafeState, FlightState, stale_inputs};
use crate::loops::process::Mode;
use crate::stack::run_info::{self, LiveRun};

/// Command line of `uav-stack top`.
#[derive(Debug, Clone, Args)]
pub struct TopArgs {
    /// Watch only this run (default: every stack of yours running when top starts).
    #[arg(long, value_name = "ID")]
    pub run_id: Option<String>,
    /// Time between two refreshes (ms, 100 to 60000).
    #[arg(long, value_name = "N", default_value_t = 1000)]
    pub interval_ms: u64,
    /// Print one view and exit.
    #[arg(long)]
    pub once: bool,
}

/// The processes of a stack, in the order of the rows.
pub const PROCESSES: [&str; 3] = ["plant", "position", "attitude"];

/// The rows of run `id`: the three processes, and the hot standbys its configuration has
/// (`[redundancy]`; a run started by hand shows the three).
fn processes_of(live: &[LiveRun], id: &str) -> Vec<&'static str> {
    let config = live.iter().find_map(|r| match r {
        LiveRun::Supervised(i) if i.run_id == id => {
            uav_config::Config::load(Some(&i.config_path())).ok()
        }
        _ => None,
    });
    let Some(config) = config else {
        return PROCESSES.to_vec();
    };
    let mut rows = vec!["plant"];
    for name in ["position", "attitude"] {
        rows.push(name);
        if config.redundancy.hot_standby(name) {
            rows.push(if name == "position" {
                "position-b"
            } else {
                "attitude-b"
            });
        }
    }
    rows
}

/// How long the first view waits to see whether each heartbeat advances.
const FIRST_LOOK: Duration = Duration::from_millis(200);
/// Figures older than this many statistics intervals are marked old.
const OLD_INTERVALS: u64 = 3;

/// What one look at a process's live figures found.
#[derive(Debug, Clone, PartialEq)]
pub enum Seen {
    /// No segment, or nothing written to it yet: the process has not started.
    NotStarted,
    /// A segment that could not be read, and why.
    Unreadable(String),
    Record(Box<LiveRecord>),
}

/// What one look at a process's heartbeat found, against the look before.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Pulse {
    /// No heartbeat segment.
    Missing,
    /// Not looked at before: nothing to compare with.
    Unknown,
    Advancing,
    /// The same count as at the look before.
    Still,
    /// The process said its loop has ended.
    Stopping,
}

impl Pulse {
    fn word(self) -> &'static str {
        match self {
            Pulse::Missing => "-",
            Pulse::Unknown => "?",
            Pulse::Advancing => "advancing",
            Pulse::Still => "NOT ADVANCING",
            Pulse::Stopping => "stopping",
        }
    }
}

/// Reads `process`'s live figures of run `run_id` (read-only; the mapping is gone on return).
pub fn look(run_id: &str, process: &str) -> Seen {
    match LiveReader::open(run_id, process) {
        Err(SegmentOpenError::Missing | SegmentOpenError::TooShort { .. }) => Seen::NotStarted,
        Err(e) => Seen::Unreadable(e.to_string()),
        Ok(reader) => match reader.read() {
            Ok(r) => Seen::Record(Box::new(r)),
            Err(LiveReadError::NotWritten) => Seen::NotStarted,
            Err(e) => Seen::Unreadable(e.to_string()),
        },
    }
}

/// The heartbeats looked at so far: `(run, process)` to the count last seen.
#[derive(Default)]
struct Pulses(HashMap<(String, &'static str), u64>);

impl Pulses {
    fn look(&mut self, run_id: &str, process: &'static str) -> Pulse {
        let Ok(hb) = HeartbeatReader::open(run_id, process) else {
            return Pulse::Missing;
        };
        let (count, stopping) = (hb.count(), hb.is_stopping());
        let before = self.0.insert((run_id.to_string(), process), count);
        match before {
            _ if stopping => Pulse::Stopping,
            None => Pulse::Unknown,
            Some(b) if count != b => Pulse::Advancing,
            Some(_) => Pulse::Still,
        }
    }
}

/// The column titles, aligned with [`row`].
pub fn header() -> String {
    format!(
        "{:<10} {:>7}  {:<20} {:<15} {:<13} {:<38} {:<28} {:>8}  {}",
        "process",
        "pid",
        "rate",
        "wake p50/p99 us",
        "misses (last)",
        "input age p50/p99 ms",
        "failsafe",
        "restarts",
        "heartbeat"
    )
}

fn us(ns: u64) -> String {
    format!("{:.0}", ns as f64 / 1e3)
}

fn ms(ns: u64) -> String {
    format!("{:.2}", ns as f64 / 1e6)
}

/// One process's row: `seen` its figures, `pulse` its heartbeat, `now` (`CLOCK_MONOTONIC` ns)
/// to judge how old the figures are.
pub fn row(process: &str, seen: &Seen, pulse: Pulse, now: u64) -> String {
    let r = match seen {
        Seen::Record(r) => r,
        Seen::NotStarted => {
            return format!(
                "{process:<10} {:>7}  not started (no live figures yet); heartbeat {}",
                "-",
                pulse.word()
            );
        }
        Seen::Unreadable(why) => {
            return format!("{process:<10} {:>7}  live figures unreadable: {why}", "-");
        }
    };
    let (id, f) = (&r.identity, &r.figures);
    let measured = f.end_ns > 0;
    let rate = match (id.lockstep != 0, measured) {
        (true, true) => format!("{:.1} steps/s", f.rate_hz()),
        (true, false) => "- steps/s".to_string(),
        (false, true) => format!("{} / {:.1} Hz", id.rate_hz, f.rate_hz()),
        (false, false) => format!("{} / - Hz", id.rate_hz),
    };
    let wake = if f.wakeup_samples > 0 {
        format!("{} / {}", us(f.wakeup_p50_ns), us(f.wakeup_p99_ns))
    } else {
        "-".to_string()
    };
    let misses = if measured {
        format!("{} (+{})", f.misses, f.interval_misses)
    } else {
        "-".to_string()
    };
    let ages: Vec<String> = f
        .input_ages()
        .iter()
        .map(|a| match a.samples {
            0 => format!("{} -", a.name()),
            _ => format!("{} {}/{}", a.name(), ms(a.p50_ns), ms(a.p99_ns)),
        })
        .collect();
    let ages = if ages.is_empty() {
        "-".to_string()
    } else {
        ages.join("  ")
    };
    let mut failsafe = FailsafeState::from_code(r.state)
        .map_or_else(|| format!("state {}", r.state), |s| s.name().to_string());
    let stale: Vec<&str> = stale_inputs(r.stale_inputs).collect();
    if !stale.is_empty() {
        failsafe += &format!(", stale {}", stale.join(","));
    }
    match FlightState::from_code(r.flight) {
        FlightState::Flying => {}
        FlightState::Ended => failsafe += ", flight ended",
        FlightState::Diverged => failsafe += ", DIVERGED",
        FlightState::Crashed => failsafe += ", CRASHED",
    }
    let mut line = format!(
        "{process:<10} {:>7}  {rate:<20} {wake:<15} {misses:<13} {ages:<38} {failsafe:<28} {:>8}  {}",
        id.pid,
        id.instance,
        pulse.word()
    );
    let age_ns = now.saturating_sub(f.end_ns);
    if measured && id.interval_ns > 0 && age_ns > OLD_INTERVALS * id.interval_ns {
        line += &format!("  (figures {:.1} s old)", age_ns as f64 / 1e9);
    } else if !measured && pulse != Pulse::Missing {
        line += "  (no interval yet)";
    }
    line
}

/// A live run in the list of stacks.
fn describe(run: &LiveRun) -> String {
    match run {
        LiveRun::Supervised(i) => format!(
            "  {:<16} {:<9} supervisor {:<8} {} s flight  {}",
            i.run_id,
            match i.mode {
                Mode::Realtime => "realtime",
                Mode::Lockstep => "lockstep",
            },
            i.supervisor_pid,
            i.duration_s,
            i.run_dir.display()
        ),
        LiveRun::ByHand(id) => {
            format!("  {id:<16} by hand (processes started without uav-stack run)")
        }
    }
}

/// One view: the live runs, then the rows of each watched run still live.
fn view(live: &[LiveRun], watched: &[String], pulses: &mut Pulses, interval_ms: u64) -> String {
    let mut out = format!(
        "uav-stack top: {} live stack{} of yours (every {interval_ms} ms; Ctrl-C leaves)\n",
        live.len(),
        if live.len() == 1 { "" } else { "s" }
    );
    for run in live {
        out += &describe(run);
        out += "\n";
    }
    let now = now_ns();
    for id in watched {
        if !live.iter().any(|r| r.run_id() == id) {
            out += &format!("\nrun {id}: ended\n");
            continue;
        }
        out += &format!("\nrun {id}\n{}\n", header());
        for p in processes_of(live, id) {
            let pulse = pulses.look(id, p);
            out += &row(p, &look(id, p), pulse, now);
            out += "\n";
        }
    }
    out
}

/// Sleeps `d` in short slices; false if a stop was asked for meanwhile.
fn pause(d: Duration) -> bool {
    let until = Instant::now() + d;
    while !stop_requested() {
        let left = until.saturating_duration_since(Instant::now());
        if left.is_zero() {
            return true;
        }
        std::thread::sleep(left.min(Duration::from_millis(50)));
    }
    false
}

/// `uav-stack top`: see the module documentation. Returns what to print last.
pub fn run(args: &TopArgs) -> Result<String, CommandError> {
    if !(100..=60_000).contains(&args.interval_ms) {
        return Err(CommandError::Failed(format!(
            "--interval-ms {}: must be 100 to 60000",
            args.interval_ms
        )));
    }
    install_stop_handler();
    let live = run_info::live();
    let watched: Vec<String> = match &args.run_id {
        Some(id) if live.iter().any(|r| r.run_id() == id) => vec![id.clone()],
        Some(id) => {
            let running: Vec<&str> = live.iter().map(LiveRun::run_id).collect();
            return Err(CommandError::Failed(format!(
                "no running stack of yours has run id `{id}` (running: {})",
                if running.is_empty() {
                    "none".to_string()
                } else {
                    running.join(", ")
                }
            )));
        }
        None if live.is_empty() => {
            return Err(CommandError::Failed(
                "no stack of yours is running: nothing to show (start one with `uav-stack run`)"
                    .to_string(),
            ));
        }
        None => live.iter().map(|r| r.run_id().to_string()).collect(),
    };
    let tty = std::io::stdout().is_terminal();
    let mut pulses = Pulses::default();
    // A first look at the heartbeats, so that the first view can say whether they advance.
    for id in &watched {
        for p in processes_of(&live, id) {
            pulses.look(id, p);
        }
    }
    if !pause(FIRST_LOOK) {
        return Ok(String::new());
    }
    let mut live = live;
    loop {
        let text = view(&live, &watched, &mut pulses, args.interval_ms);
        let mut stdout = std::io::stdout().lock();
        // On a terminal each view replaces the last (cursor home, clear the screen); in a pipe
        // or a file the views follow each other, one block each.
        let shown = if tty {
            write!(stdout, "\x1b[H\x1b[2J{text}")
        } else {
            writeln!(stdout, "{text}")
        };
        if shown.and_then(|()| stdout.flush()).is_err() {
            return Ok(String::new()); // the reader went away (a closed pipe): nothing to say
        }
        drop(stdout);
        let ended = watched
            .iter()
            .all(|id| !live.iter().any(|r| r.run_id() == id));
        if ended {
            return Ok(format!(
                "uav-stack top: {} ended\n",
                if watched.len() == 1 {
                    format!("run {}", watched[0])
                } else {
                    format!("runs {}", watched.join(", "))
                }
            ));
        }
        if args.once || !pause(Duration::from_millis(args.interval_ms)) {
            return Ok(String::new());
        }
        live = run_info::live();
    }
}

#[cfg(test)]
mod tests {
    use uav_runtime::live_stats::{Figures, Identity, InputAge};

    use super::*;

    fn record(lockstep: bool) -> LiveRecord {
        let mut figures = Figures {
            start_ns: 1_000_000_000,
            end_ns: 2_000_000_000,
            cycles: 4_000,
            interval_cycles: 3_990,
            misses: 12,
            interval_misses: 2,
            wakeup_samples: 3_990,
            wakeup_p50_ns: 12_400,
            wakeup_p99_ns: 85_000,
            inputs: 1,
            ..Figures::default()
        };
        figures.input[0] = InputAge {
            samples: 3_990,
            p50_ns: 310_000,
            p99_ns: 950_000,
            ..InputAge::named("actuator")
        };
        LiveRecord {
            identity: Identity {
                pid: 4321,
                instance: 2,
                rate_hz: 4000,
                lockstep: u64::from(lockstep),
                started_ns: 0,
                interval_ns: 1_000_000_000,
            },
            figures,
            state: FailsafeState::Fallback as u32,
            stale_inputs: 1 << 3,
            flight: FlightState::Ended as u32,
        }
    }

    #[test]
    fn a_row_says_rate_wake_up_misses_ages_failsafe_restarts_and_heartbeat() {
        let seen = Seen::Record(Box::new(record(false)));
        let line = row("plant", &seen, Pulse::Advancing, 2_500_000_000);
        for part in [
            "plant",
            "4321",
            "4000 / 3990.0 Hz",
            "12 / 85",
            "12 (+2)",
            "actuator 0.31/0.95",
            "fallback, stale actuator, flight ended",
            "advancing",
        ] {
            assert!(line.contains(part), "{part:?} not in {line:?}");
        }
        // restarts: the instance, in its column
        assert_eq!(
            line.split_whitespace().rev().nth(1),
            Some("2"),
            "restarts in {line:?}"
        );
        assert!(!line.contains("old"), "{line}");
        // figures that have not been brought up to date for long say how old they are
        let line = row("plant", &seen, Pulse::Still, 9_000_000_000);
        assert!(line.contains("(figures 7.0 s old)"), "{line}");
        assert!(line.contains("NOT ADVANCING"), "{line}");
        // lockstep has no wall-clock rate: steps per second
        let line = row(
            "plant",
            &Seen::Record(Box::new(record(true))),
            Pulse::Advancing,
            0,
        );
        assert!(line.contains("3990.0 steps/s"), "{line}");
    }

    #[test]
    fn a_process_without_figures_yet_says_so() {
        let line = row("attitude", &Seen::NotStarted, Pulse::Missing, 0);
        assert!(line.contains("not started"), "{line}");
        let mut r = record(false);
        r.figures = Figures::default();
        let line = row("attitude", &Seen::Record(Box::new(r)), Pulse::Advancing, 0);
        assert!(line.contains("4000 / - Hz"), "{line}");
        assert!(line.contains("(no interval yet)"), "{line}");
    }
}
