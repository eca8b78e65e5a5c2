//! Fault injection (`--kill NAME@TIME`, `--freeze NAME@TIME:DURATION`, `--chaos N
//! --seed S`, `--chaos-freezes N`) and the measurement of each fault (a kill, an exit nobody
//! announced, or a hang the watchdog found): from the events, time to detect, to restart
//! and until the consumer sees fresh data again (wall clock); from the
//! flight log against the nominal flight ([`super::nominal`]), what the
//! fault cost over its window (simulated time): the largest deviation in
//! position and in thrust axis, and when the flight rejoined the nominal.

use uav_msgs::{Event, event};
pub use uav_report::run_files::{FaultKind, FaultReport, Freeze, Kill, SwitchoverReport, TruthRow};

use super::PROCESSES;
use super::nominal::{self, Pose};

/// A fault schedule that cannot be flown: a `--kill` that is not `NAME@SECONDS`, a kill
/// after the end of the flight, more `--chaos` kills than fit.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{0}")]
pub struct ScheduleError(String);

/// What a kill or a freeze may name: a process (`attitude-b` is the hot standby of the
/// attitude loop, `[redundancy]`), or the replica of a loop that its consumer uses as primary
/// (or standby) when the fault is due (`attitude-primary` is `attitude` without a hot standby).
pub const TARGETS: [&str; 9] = [
    "plant",
    "position",
    "attitude",
    "position-b",
    "attitude-b",
    "position-primary",
    "attitude-primary",
    "position-standby",
    "attitude-standby",
];

/// The loop whose hot standby a target needs (`attitude-b`, `attitude-standby`), if any.
pub fn needs_standby(target: &str) -> Option<&str> {
    target
        .strip_suffix("-b")
        .or_else(|| target.strip_suffix("-standby"))
}

/// The process a target names now: the replica that is primary (`primaries`: the event codes
/// of the position and the attitude loop's primaries) or standby for `<loop>-primary` and
/// `<loop>-standby`, else the target itself.
pub fn resolve(target: &str, primaries: [u32; 2]) -> &'static str {
    // (primary, standby) of a loop whose replicas are `a` and `b`, by its primary's code.
    let roles = |code: u32, a: &'static str, b: &'static str| {
        if code == crate::events::source_of(b) {
            (b, a)
        } else {
            (a, b)
        }
    };
    let position = roles(primaries[0], "position", "position-b");
    let attitude = roles(primaries[1], "attitude", "attitude-b");
    match target {
        "position-primary" => position.0,
        "attitude-primary" => attitude.0,
        "position-standby" => position.1,
        "attitude-standby" => attitude.1,
        t => TARGETS.into_iter().find(|n| *n == t).unwrap_or("plant"),
    }
}

/// Parses `NAME@TIME` (`plant@8`, `position@2.5`, `attitude-primary@4`).
pub fn parse_kill(text: &str) -> Result<Kill, ScheduleError> {
    let refuse = |rule: String| ScheduleError(format!("--kill {text}: {rule}"));
    let (name, at) = text
        .split_once('@')
        .ok_or_else(|| refuse("expected NAME@SECONDS, e.g. position@8".into()))?;
    if !TARGETS.contains(&name) {
        return Err(refuse(format!(
            "NAME must be one of {}",
            TARGETS.join(", ")
        )));
    }
    let at_s: f64 = at
        .parse()
        .ok()
        .filter(|t: &f64| t.is_finite() && *t >= 0.0)
        .ok_or_else(|| refuse("SECONDS must be a number >= 0".into()))?;
    Ok(Kill {
        process: name.to_string(),
        at_s,
    })
}

/// Parses `NAME@TIME:DURATION` (`attitude@5:1`: SIGSTOP at 5 s, SIGCONT at 6 s).
pub fn parse_freeze(text: &str) -> Result<Freeze, ScheduleError> {
    let refuse = |rule: String| ScheduleError(format!("--freeze {text}: {rule}"));
    let (kill_part, duration) = text.rsplit_once(':').ok_or_else(|| {
        refuse("expected NAME@SECONDS:SECONDS, e.g. attitude@5:1 (frozen at 5 s for 1 s)".into())
    })?;
    let at = parse_kill(kill_part).map_err(|e| {
        refuse(
            e.0.trim_start_matches(&format!("--kill {kill_part}: "))
                .replace("NAME@SECONDS", "NAME@SECONDS:SECONDS")
                .to_string(),
        )
    })?;
    let duration_s: f64 = duration
        .parse()
        .ok()
        .filter(|t: &f64| t.is_finite() && *t > 0.0)
        .ok_or_else(|| refuse("the DURATION after `:` must be a number of seconds > 0".into()))?;
    Ok(Freeze {
        process: at.process,
        at_s: at.at_s,
        duration_s,
    })
}

/// splitmix64: a small generator, so a seed gives the same schedule everywhere.
struct SplitMix(u64);

impl SplitMix {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    fn uniform(&mut self) -> f64 {
        (self.next() >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// `n` kills of random processes at random times in `[start_s, end_s]`, at
/// least `spacing_s` apart, sorted; the same for the same seed.
pub fn chaos(
    n: u32,
    seed: u64,
    start_s: f64,
    end_s: f64,
    spacing_s: f64,
) -> Result<Vec<Kill>, ScheduleError> {
    let span = end_s - start_s - spacing_s * f64::from(n);
    if n == 0 || span < 0.0 {
        return Err(ScheduleError(format!(
            "--chaos {n}: {n} kills at least {spacing_s} s apart do not fit between {start_s} s and {end_s} s; use a longer --duration"
        )));
    }
    let mut rng = SplitMix(seed);
    let mut offsets: Vec<f64> = (0..n).map(|_| rng.uniform() * span).collect();
    offsets.sort_by(f64::total_cmp);
    Ok(offsets
        .iter()
        .enumerate()
        .map(|(i, off)| Kill {
            process: PROCESSES[(rng.next() % 3) as usize].to_string(),
            at_s: start_s + off + spacing_s * i as f64,
        })
        .collect())
}

/// Smallest time between two chaos kills, so that each fault can be seen
/// on its own.
pub const CHAOS_SPACING_S: f64 = 0.5;

/// How long a chaos freeze lasts: far above the default hang timeout (200 ms), so that each
/// is a hang the watchdog must find.
pub const CHAOS_FREEZE_S: f64 = 1.0;

/// The faults to inject into a run.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Schedule {
    /// SIGKILLs, sorted by time.
    pub kills: Vec<Kill>,
    /// SIGSTOPs (each with its SIGCONT), sorted by time.
    pub freezes: Vec<Freeze>,
}

/// The faults of a run: every `--kill` and `--freeze`; `--chaos N` random kills and
/// `--chaos-freezes F` random freezes of [`CHAOS_FREEZE_S`] between 2 s after the start and 2 s
/// before the end (with freezes, N + F faults drawn as `--chaos N+F` would draw kills, spaced
/// by [`CHAOS_FREEZE_S`] more, and F of them, chosen by the seed, made freezes; without, the
/// kills of `--chaos N` alone, as always); each sorted by time.
pub fn schedule(
    kill_args: &[String],
    freeze_args: &[String],
    chaos_n: Option<u32>,
    chaos_freezes: Option<u32>,
    seed: u64,
    duration_s: f64,
) -> Result<Schedule, ScheduleError> {
    let mut kills = kill_args
        .iter()
        .map(|k| parse_kill(k))
        .collect::<Result<Vec<_>, _>>()?;
    let mut freezes = freeze_args
        .iter()
        .map(|f| parse_freeze(f))
        .collect::<Result<Vec<_>, _>>()?;
    let (n, f) = (chaos_n.unwrap_or(0), chaos_freezes.unwrap_or(0));
    if f == 0 {
        if let Some(n) = chaos_n {
            kills.extend(chaos(n, seed, 2.0, duration_s - 2.0, CHAOS_SPACING_S)?);
        }
    } else {
        let spacing = CHAOS_SPACING_S + CHAOS_FREEZE_S;
        let drawn = chaos(n + f, seed, 2.0, duration_s - 2.0 - CHAOS_FREEZE_S, spacing)
            .map_err(|e| ScheduleError(format!("--chaos-freezes {f}: {e}")))?;
        let mut rng = SplitMix(seed ^ 0xF8EE_2E5F_8EE2_E5F8);
        let mut frozen = vec![false; drawn.len()];
        for left in (n + 1..=n + f).rev() {
            // the `left`-th of the still unfrozen faults (uniform)
            let k = (rng.next() % u64::from(left)) as usize;
            let i = (0..drawn.len())
                .filter(|&i| !frozen[i])
                .nth(k)
                .expect("a fault");
            frozen[i] = true;
        }
        for (d, frozen) in drawn.into_iter().zip(frozen) {
            if frozen {
                freezes.push(Freeze {
                    process: d.process,
                    at_s: d.at_s,
                    duration_s: CHAOS_FREEZE_S,
                });
            } else {
                kills.push(d);
            }
        }
    }
    if let Some(k) = kills.iter().find(|k| k.at_s > duration_s) {
        return Err(ScheduleError(format!(
            "--kill {}@{}: after the end of the flight ({duration_s} s)",
            k.process, k.at_s
        )));
    }
    if let Some(k) = freezes.iter().find(|k| k.at_s > duration_s) {
        return Err(ScheduleError(format!(
            "--freeze {}@{}:{}: after the end of the flight ({duration_s} s)",
            k.process, k.at_s, k.duration_s
        )));
    }
    kills.sort_by(|a, b| a.at_s.total_cmp(&b.at_s));
    freezes.sort_by(|a, b| a.at_s.total_cmp(&b.at_s));
    Ok(Schedule { kills, freezes })
}

/// Which input, watched by which process, goes stale when `process` dies.
fn watched_input(process: &str) -> &'static [u32] {
    match uav_config::loop_of(process) {
        "position" => &[event::INPUT_SETPOINT],
        "attitude" => &[event::INPUT_ACTUATOR],
        _ => &[event::INPUT_IMU, event::INPUT_CAMERA],
    }
}

fn source_code(process: &str) -> u32 {
    crate::events::source_of(process)
}

/// Each fault of a hot-standby loop's replica gets the first switch-over away from it declared
/// after it, before the next fault (`switchovers` sorted by time, on the faults' clock; the
/// first answer of the other replica may have been used just before the kill, when the host
/// stalled the killed one first).
pub fn attach_switchovers(faults: &mut [FaultReport], switchovers: &[SwitchoverReport]) {
    let next: Vec<f64> = faults
        .iter()
        .skip(1)
        .map(|f| f.kill_at_s)
        .chain([f64::INFINITY])
        .collect();
    for (f, until_s) in faults.iter_mut().zip(next) {
        let of_loop = uav_config::loop_of(&f.process);
        if let Some(s) = switchovers.iter().find(|s| {
            s.loop_name == of_loop
                && s.record.from == f.process
                && s.declared_s >= f.kill_at_s
                && s.declared_s < until_s
        }) {
            f.switchover_ms = Some(s.record.switchover_ms);
            f.longest_gap_ms = Some(s.record.longest_gap_ms);
        }
    }
}

/// What the faults of a run cost, and what its timing alone costs.
#[derive(Debug, Clone)]
pub struct Analysis {
    pub faults: Vec<FaultReport>,
    /// The largest deviation from the nominal before the first kill (the whole flight without
    /// one); `None` if no row could be compared.
    pub baseline_deviation_m: Option<f64>,
    /// The largest tilt deviation over the same rows: what timing alone costs in attitude.
    pub baseline_tilt_deviation_deg: Option<f64>,
}

/// Where a fault starts, and what kind it is.
#[derive(Debug, Clone, Copy)]
struct Start {
    /// Wall clock (`CLOCK_MONOTONIC` ns): our kill or freeze, the last heartbeat a hang was
    /// judged from, or the exit the supervisor saw.
    at_ns: u64,
    /// The process (its source code).
    subject: u32,
    kind: FaultKind,
    external: bool,
}

/// The faults in the events, by start time: our kills (`signal`); the watchdog's hangs
/// (`hang`, starting at our freeze that caused it, else at the last heartbeat seen: the hang
/// event's time less its value); and exits nobody announced by a kill or a hang just before
/// (`exit` with a status, `signal` if a signal killed the process).
fn fault_starts(events: &[Event]) -> Vec<Start> {
    let announced = |exit: &Event| {
        events.iter().any(|k| {
            matches!(k.kind, event::KILL_SENT | event::HANG_DETECTED)
                && k.subject == exit.subject
                && k.header.sample_ns <= exit.header.sample_ns
                && exit.header.sample_ns - k.header.sample_ns < 1_000_000_000
        })
    };
    // The freeze of `hang`'s process still in force when the hang was found.
    let freeze_of = |hang: &Event| {
        events
            .iter()
            .filter(|e| e.subject == hang.subject && e.header.sample_ns <= hang.header.sample_ns)
            .filter(|e| matches!(e.kind, event::FREEZE_SENT | event::THAW_SENT))
            .max_by_key(|e| e.header.sample_ns)
            .filter(|e| e.kind == event::FREEZE_SENT)
    };
    let mut starts: Vec<Start> = events
        .iter()
        .filter_map(|e| {
            let (at_ns, kind, external) = match e.kind {
                event::KILL_SENT => (e.header.sample_ns, FaultKind::Signal, false),
                event::HANG_DETECTED => {
                    let at = freeze_of(e).map_or_else(
                        || e.header.sample_ns.saturating_sub((e.value * 1e6) as u64),
                        |f| f.header.sample_ns,
                    );
                    (at, FaultKind::Hang, false)
                }
                event::PROCESS_EXITED if !announced(e) => {
                    let kind = if e.value < 0.0 {
                        FaultKind::Signal
                    } else {
                        FaultKind::Exit
                    };
                    (e.header.sample_ns, kind, true)
                }
                _ => return None,
            };
            Some(Start {
                at_ns,
                subject: e.subject,
                kind,
                external,
            })
        })
        .collect();
    starts.sort_by_key(|s| s.at_ns);
    starts
}

/// The truth row a kill at wall-clock `kill_ns` falls on: the last one released at or before it
/// (by its `sample_ns`); the first row if none was.
fn row_at_kill(truth: &[TruthRow], kill_ns: u64) -> usize {
    truth
        .iter()
        .rposition(|r| r.sample_ns <= kill_ns)
        .unwrap_or(0)
}

/// Measures every fault (see [`fault_starts`]) from the events, the truth log and the nominal flight (poses by tick,
/// [`nominal::Nominal`]). `t0_ns` is the stack's time origin. A fault's window runs in
/// simulated time from the truth row of its kill to that of the next kill, or to the last row:
/// a plant that resumes at its saved tick pauses the world while it is dead, so wall and
/// simulated time part after its kill.
pub fn analyse(events: &[Event], truth: &[TruthRow], nominal: &[Pose], t0_ns: u64) -> Analysis {
    let t_of = |e: &Event| (e.header.sample_ns as f64 - t0_ns as f64) * 1e-9;
    let kills = fault_starts(events);
    let run: Vec<Pose> = truth.iter().map(Pose::of_truth).collect();
    let dev = nominal::deviations(&run, nominal);
    let starts: Vec<usize> = kills.iter().map(|k| row_at_kill(truth, k.at_ns)).collect();
    let last_row = truth.len().saturating_sub(1);
    let before_first_kill = match starts.first() {
        None => &dev[..],
        Some(&first) => &dev[..dev.len().min(first + 1)],
    };
    let baseline_deviation_m = nominal::max_deviation_m(before_first_kill);
    let baseline_tilt_deviation_deg = nominal::max_tilt_deviation_deg(before_first_kill);
    let band_m = nominal::rejoin_band_m(baseline_deviation_m);
    let mut out = Vec::new();
    let t_ns = |ns: u64| (ns as f64 - t0_ns as f64) * 1e-9;
    for (i, k) in kills.iter().enumerate() {
        let process = event::party(k.subject).to_string();
        let t_kill = t_ns(k.at_ns);
        let t_next = kills.get(i + 1).map_or(f64::INFINITY, |n| t_ns(n.at_ns));
        let after = |pred: &dyn Fn(&Event) -> bool| {
            events
                .iter()
                .filter(|e| t_of(e) >= t_kill && t_of(e) <= t_next && pred(e))
                .map(|e| (t_of(e) - t_kill) * 1e3)
                .next()
        };
        let inputs = watched_input(&process);
        // Detected: a consumer reports the dead producer's output stale, or
        // (when it was already stale from a hiccup just before) enters the
        // failsafe for it.
        let detect_ms = after(&|e| {
            matches!(
                e.kind,
                event::INPUT_STALE | event::FAILSAFE_ENTERED | event::FALLBACK_APPLIED
            ) && inputs.contains(&e.subject)
        });
        let hang_detect_ms = (k.kind == FaultKind::Hang)
            .then(|| after(&|e| e.kind == event::HANG_DETECTED && e.subject == k.subject))
            .flatten();
        let exit_seen_ms =
            after(&|e| e.kind == event::PROCESS_EXITED && e.subject == source_code(&process));
        let restart_ms =
            after(&|e| e.kind == event::RESTARTED && e.subject == source_code(&process));
        let back_ms = after(&|e| e.kind == event::INPUT_BACK && inputs.contains(&e.subject));
        // The failsafe of a dead plant is the controllers' silence (they
        // stop publishing on stale sensors): its detection is its failsafe.
        let failsafe =
            after(&|e| matches!(e.kind, event::FAILSAFE_ENTERED | event::FALLBACK_APPLIED))
                .is_some()
                || (process == "plant" && detect_ms.is_some());
        // The window's rows: from the kill's row to the next kill's (inclusive), or the last.
        let first = starts[i];
        let last = starts.get(i + 1).map_or(last_row, |&n| n.max(first));
        let window = run.get(first..=last).unwrap_or(&[]);
        let window_dev = dev.get(first..=last).unwrap_or(&[]);
        let cost = nominal::window_cost(window, window_dev, band_m);
        out.push(FaultReport {
            process,
            // Filled from the consumers' records ([`attach_switchovers`]).
            switchover_ms: None,
            longest_gap_ms: None,
            kill_at_s: t_kill,
            external: k.external,
            kind: k.kind,
            kill_tick: window.first().map_or(0, |p| p.tick),
            kill_sim_s: window.first().map_or(0.0, |p| p.t_s),
            window_sim_s: match (window.first(), window.last()) {
                (Some(a), Some(b)) => b.t_s - a.t_s,
                _ => 0.0,
            },
            detect_ms,
            hang_detect_ms,
            exit_seen_ms,
            restart_ms,
            back_ms,
            failsafe,
            max_tilt_deg: truth
                .get(first..=last)
                .unwrap_or(&[])
                .iter()
                .map(|r| r.tilt_deg)
                .fold(0.0, f64::max),
            deviation_at_kill_m: window_dev.first().copied().flatten().map(|d| d.pos_m),
            max_deviation_m: cost.max_deviation_m,
            max_tilt_deviation_deg: cost.max_tilt_deviation_deg,
            rejoin_s: cost.rejoin_s,
            rejoin_band_m: band_m,
        });
    }
    Analysis {
        faults: out,
        baseline_deviation_m,
        baseline_tilt_deviation_deg,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_primary_or_standby_target_is_the_replica_in_that_role_when_the_kill_is_due() {
        let start = [event::SOURCE_POSITION, event::SOURCE_ATTITUDE];
        let swapped = [event::SOURCE_POSITION_B, event::SOURCE_ATTITUDE_B];
        let resolved = |p| {
            [
                "position-primary",
                "position-standby",
                "attitude-primary",
                "attitude-standby",
            ]
            .map(|t| resolve(t, p))
        };
        assert_eq!(
            resolved(start),
            ["position", "position-b", "attitude", "attitude-b"]
        );
        assert_eq!(
            resolved(swapped),
            ["position-b", "position", "attitude-b", "attitude"]
        );
        assert_eq!(resolve("attitude-b", start), "attitude-b");
        assert_eq!(needs_standby("attitude-standby"), Some("attitude"));
        assert_eq!(needs_standby("position-b"), Some("position"));
        assert_eq!(needs_standby("attitude-primary"), None);
    }

    #[test]
    fn kill_arguments_parse_and_bad_ones_say_why() {
        assert_eq!(
            parse_kill("plant@8").unwrap(),
            Kill {
                process: "plant".into(),
                at_s: 8.0
            }
        );
        assert!(
            parse_kill("motor@1")
                .unwrap_err()
                .to_string()
                .contains("NAME must be one of")
        );
        assert!(
            parse_kill("plant")
                .unwrap_err()
                .to_string()
                .contains("NAME@SECONDS")
        );
        assert!(
            parse_kill("plant@-1")
                .unwrap_err()
                .to_string()
                .contains(">= 0")
        );
    }

    const T0_NS: u64 = 1_000_000_000_000;
    /// A 4 kHz plant: 250 us per tick; truth rows every 20 ticks (200 Hz).
    const TICK_NS: u64 = 250_000;

    fn truth_row(k: u64, pos_m: [f64; 3], tilt_deg: f64, paused_ns: u64) -> TruthRow {
        let tick = 20 * k;
        TruthRow {
            t_s: tick as f64 / 4000.0,
            pos_m,
            vel_m_s: [0.0; 3],
            r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            omega_scaled: [0.0; 3],
            thrust_n: 0.0,
            tilt_deg,
            torque_nm: [0.0; 3],
            tick,
            seq: 0,
            sample_ns: T0_NS + tick * TICK_NS + paused_ns,
        }
    }

    fn ev(kind: u32, subject: u32, wall_s: f64) -> Event {
        Event {
            header: uav_msgs::Header {
                sample_ns: T0_NS + (wall_s * 1e9).round() as u64,
                ..Default::default()
            },
            kind,
            source: event::SOURCE_SUPERVISOR,
            subject,
            ..Default::default()
        }
    }

    #[test]
    fn a_faults_window_runs_in_simulated_time_from_its_kill_to_the_next_and_costs_its_bump() {
        let at = [0.5, -1.0, -2.0];
        // The nominal: at rest at `at`, level, 5 s.
        let nominal: Vec<Pose> = (0..=1000)
            .map(|k| Pose::of_truth(&truth_row(k, at, 0.0, 0)))
            .collect();
        // The run: on the nominal until the plant dies just after 2 s (wall and simulated);
        // the world pauses for 0.5 s of wall time, the restarted plant resumes at its saved
        // tick (the row of 2 s again) and the vehicle is 10 cm off (tilted 3 deg) for 0.1 s
        // of simulated time.
        let mut truth: Vec<TruthRow> = (0..=400).map(|k| truth_row(k, at, 0.0, 0)).collect();
        let paused = 500_000_000;
        truth.extend((400..=1000).map(|k| {
            if k < 420 {
                truth_row(k, [at[0], at[1] + 0.1, at[2]], 3.0, paused)
            } else {
                truth_row(k, at, 0.0, paused)
            }
        }));
        let events = [
            ev(event::KILL_SENT, event::SOURCE_PLANT, 2.001),
            ev(event::PROCESS_EXITED, event::SOURCE_PLANT, 2.006),
            // Wall time 3.5 s is simulated time 3.0 s.
            ev(event::KILL_SENT, event::SOURCE_POSITION, 3.5),
        ];
        let a = analyse(&events, &truth, &nominal, T0_NS);
        assert_eq!(a.baseline_deviation_m, Some(0.0));
        assert_eq!(a.faults.len(), 2, "{:?}", a.faults);
        let (plant, position) = (&a.faults[0], &a.faults[1]);
        assert_eq!((plant.process.as_str(), plant.external), ("plant", false));
        assert!((plant.kill_at_s - 2.001).abs() < 1e-9);
        assert_eq!((plant.kill_tick, plant.kill_sim_s), (8000, 2.0));
        assert_eq!((position.kill_tick, position.kill_sim_s), (12_000, 3.0));
        assert!((position.kill_at_s - 3.5).abs() < 1e-9);
        assert_eq!(plant.window_sim_s, 1.0);
        assert_eq!(position.window_sim_s, 2.0);
        assert_eq!(plant.deviation_at_kill_m, Some(0.0));
        assert!((plant.max_deviation_m.unwrap() - 0.1).abs() < 1e-12);
        assert_eq!(plant.max_tilt_deg, 3.0);
        assert!((plant.rejoin_s.unwrap() - 0.1).abs() < 1e-12, "{plant:?}");
        assert_eq!(plant.rejoin_band_m, nominal::REJOIN_BAND_MIN_M);
        assert_eq!(
            (position.max_deviation_m, position.rejoin_s),
            (Some(0.0), Some(0.0))
        );
        // Without a kill the baseline is the whole flight.
        let none = analyse(&[], &truth, &nominal, T0_NS);
        assert!(none.faults.is_empty());
        assert!((none.baseline_deviation_m.unwrap() - 0.1).abs() < 1e-12);
    }

    #[test]
    fn freeze_arguments_parse_and_chaos_freezes_replace_some_of_the_chaos_kills() {
        assert_eq!(
            parse_freeze("attitude@5:1").unwrap(),
            Freeze {
                process: "attitude".into(),
                at_s: 5.0,
                duration_s: 1.0
            }
        );
        for (bad, rule) in [
            ("attitude@5", "NAME@SECONDS:SECONDS"),
            ("motor@5:1", "NAME must be one of"),
            ("attitude@5:0", "> 0"),
            ("attitude@x:1", ">= 0"),
        ] {
            let e = parse_freeze(bad).unwrap_err().to_string();
            assert!(
                e.starts_with(&format!("--freeze {bad}: ")) && e.contains(rule),
                "{e}"
            );
        }
        // Without freezes, --chaos draws the kills it always drew.
        let kills = schedule(&[], &[], Some(6), None, 7, 30.0).unwrap();
        assert_eq!(
            kills.kills,
            chaos(6, 7, 2.0, 28.0, CHAOS_SPACING_S).unwrap()
        );
        let mixed = schedule(&[], &["plant@3:0.5".into()], Some(4), Some(3), 7, 30.0).unwrap();
        assert_eq!((mixed.kills.len(), mixed.freezes.len()), (4, 4));
        assert_eq!(
            mixed,
            schedule(&[], &["plant@3:0.5".into()], Some(4), Some(3), 7, 30.0).unwrap()
        );
        let chaos_freezes: Vec<&Freeze> = mixed
            .freezes
            .iter()
            .filter(|f| f.duration_s == CHAOS_FREEZE_S)
            .collect();
        assert_eq!(chaos_freezes.len(), 3);
        assert!(chaos_freezes.iter().all(|f| f.at_s + f.duration_s <= 28.0));
    }

    #[test]
    fn each_fault_has_its_kind_and_a_hang_starts_at_its_freeze_or_its_last_heartbeat() {
        let with = |kind, subject, wall_s, value| Event {
            value,
            ..ev(kind, subject, wall_s)
        };
        let events = [
            ev(event::KILL_SENT, event::SOURCE_PLANT, 1.0),
            with(event::PROCESS_EXITED, event::SOURCE_PLANT, 1.005, -9.0),
            // our freeze, found hung 205 ms later
            with(event::FREEZE_SENT, event::SOURCE_ATTITUDE, 2.0, 1000.0),
            with(event::HANG_DETECTED, event::SOURCE_ATTITUDE, 2.205, 204.0),
            with(event::PROCESS_EXITED, event::SOURCE_ATTITUDE, 2.21, -9.0),
            // a hang of its own (a deadlock, someone else's SIGSTOP): from its last beat
            with(event::HANG_DETECTED, event::SOURCE_POSITION, 3.25, 250.0),
            with(event::PROCESS_EXITED, event::SOURCE_POSITION, 3.255, -9.0),
            // someone else's SIGKILL, then an exit with a status
            with(event::PROCESS_EXITED, event::SOURCE_ATTITUDE, 4.0, -9.0),
            with(event::PROCESS_EXITED, event::SOURCE_POSITION, 5.0, 1.0),
        ];
        let a = analyse(&events, &[], &[], T0_NS);
        let got: Vec<(&str, FaultKind, bool)> = a
            .faults
            .iter()
            .map(|f| (f.process.as_str(), f.kind, f.external))
            .collect();
        assert_eq!(
            got,
            [
                ("plant", FaultKind::Signal, false),
                ("attitude", FaultKind::Hang, false),
                ("position", FaultKind::Hang, false),
                ("attitude", FaultKind::Signal, true),
                ("position", FaultKind::Exit, true),
            ]
        );
        let (frozen, own) = (&a.faults[1], &a.faults[2]);
        assert!((frozen.kill_at_s - 2.0).abs() < 1e-9, "{frozen:?}");
        assert!(
            (frozen.hang_detect_ms.unwrap() - 205.0).abs() < 1e-6,
            "{frozen:?}"
        );
        assert!((own.kill_at_s - 3.0).abs() < 1e-9, "{own:?}");
        assert!(
            (own.hang_detect_ms.unwrap() - 250.0).abs() < 1e-6,
            "{own:?}"
        );
        assert!(
            a.faults
                .iter()
                .filter(|f| f.kind != FaultKind::Hang)
                .all(|f| f.hang_detect_ms.is_none())
        );
    }

    #[test]
    fn a_chaos_schedule_is_fixed_by_its_seed_sorted_and_spaced() {
        let a = chaos(20, 7, 2.0, 60.0, 0.5).unwrap();
        assert_eq!(a, chaos(20, 7, 2.0, 60.0, 0.5).unwrap());
        assert_ne!(a, chaos(20, 8, 2.0, 60.0, 0.5).unwrap());
        assert!(a.windows(2).all(|w| w[1].at_s - w[0].at_s >= 0.5 - 1e-12));
        assert!(a.iter().all(|k| k.at_s >= 2.0 && k.at_s <= 60.0));
        assert!(chaos(200, 1, 2.0, 10.0, 0.5).is_err());
    }
}
