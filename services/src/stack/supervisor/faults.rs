//! Fault injection (`--kill NAME@TIME`, `--chaos N --seed S`) and the
//! measurement of each fault: from the events, time to detect, to restart
//! and until the consumer sees fresh data again (wall clock); from the
//! flight log against the nominal flight ([`super::nominal`]), what the
//! fault cost over its window (simulated time): the largest deviation in
//! position and in thrust axis, and when the flight rejoined the nominal.

use uav_msgs::{Event, event};
pub use uav_report::run_files::{FaultReport, Kill, TruthRow};

use super::PROCESSES;
use super::nominal::{self, Pose};

/// A fault schedule that cannot be flown: a `--kill` that is not `NAME@SECONDS`, a kill
/// after the end of the flight, more `--chaos` kills than fit.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{0}")]
pub struct ScheduleError(String);

/// Parses `NAME@TIME` (`plant@8`, `position@2.5`).
pub fn parse_kill(text: &str) -> Result<Kill, ScheduleError> {
    let refuse = |rule: String| ScheduleError(format!("--kill {text}: {rule}"));
    let (name, at) = text
        .split_once('@')
        .ok_or_else(|| refuse("expected NAME@SECONDS, e.g. position@8".into()))?;
    if !PROCESSES.contains(&name) {
        return Err(refuse(format!(
            "NAME must be one of {}",
            PROCESSES.join(", ")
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

/// The kills of a run: every `--kill`, and `--chaos N` random ones between
/// 2 s after the start and 2 s before the end; sorted by time.
pub fn schedule(
    kill_args: &[String],
    chaos_n: Option<u32>,
    seed: u64,
    duration_s: f64,
) -> Result<Vec<Kill>, ScheduleError> {
    let mut kills = kill_args
        .iter()
        .map(|k| parse_kill(k))
        .collect::<Result<Vec<_>, _>>()?;
    if let Some(n) = chaos_n {
        kills.extend(chaos(n, seed, 2.0, duration_s - 2.0, CHAOS_SPACING_S)?);
    }
    if let Some(k) = kills.iter().find(|k| k.at_s > duration_s) {
        return Err(ScheduleError(format!(
            "--kill {}@{}: after the end of the flight ({duration_s} s)",
            k.process, k.at_s
        )));
    }
    kills.sort_by(|a, b| a.at_s.total_cmp(&b.at_s));
    Ok(kills)
}

/// Which input, watched by which process, goes stale when `process` dies.
fn watched_input(process: &str) -> &'static [u32] {
    match process {
        "position" => &[event::INPUT_SETPOINT],
        "attitude" => &[event::INPUT_ACTUATOR],
        _ => &[event::INPUT_IMU, event::INPUT_CAMERA],
    }
}

fn source_code(process: &str) -> u32 {
    match process {
        "plant" => event::SOURCE_PLANT,
        "position" => event::SOURCE_POSITION,
        _ => event::SOURCE_ATTITUDE,
    }
}

/// What the faults of a run cost, and what its timing alone costs.
#[derive(Debug, Clone)]
pub struct Analysis {
    pub faults: Vec<FaultReport>,
    /// The largest deviation from the nominal before the first kill (the whole flight without
    /// one); `None` if no row could be compared.
    pub baseline_deviation_m: Option<f64>,
}

/// The truth row a kill at wall-clock `kill_ns` falls on: the last one released at or before it
/// (by its `sample_ns`); the first row if none was.
fn row_at_kill(truth: &[TruthRow], kill_ns: u64) -> usize {
    truth
        .iter()
        .rposition(|r| r.sample_ns <= kill_ns)
        .unwrap_or(0)
}

/// Measures every kill from the events, the truth log and the nominal flight (poses by tick,
/// [`nominal::nominal_flight`]). `t0_ns` is the stack's time origin. A fault's window runs in
/// simulated time from the truth row of its kill to that of the next kill, or to the last row:
/// a plant that resumes at its saved tick pauses the world while it is dead, so wall and
/// simulated time part after its kill.
pub fn analyse(events: &[Event], truth: &[TruthRow], nominal: &[Pose], t0_ns: u64) -> Analysis {
    let t_of = |e: &Event| (e.header.sample_ns as f64 - t0_ns as f64) * 1e-9;
    // A fault starts with our kill, or with an exit nobody announced.
    let announced = |exit: &Event| {
        events.iter().any(|k| {
            k.kind == event::KILL_SENT
                && k.subject == exit.subject
                && k.header.sample_ns <= exit.header.sample_ns
                && exit.header.sample_ns - k.header.sample_ns < 1_000_000_000
        })
    };
    let kills: Vec<&Event> = events
        .iter()
        .filter(|e| {
            e.kind == event::KILL_SENT || (e.kind == event::PROCESS_EXITED && !announced(e))
        })
        .collect();
    let run: Vec<Pose> = truth.iter().map(Pose::of_truth).collect();
    let dev = nominal::deviations(&run, nominal);
    let starts: Vec<usize> = kills
        .iter()
        .map(|k| row_at_kill(truth, k.header.sample_ns))
        .collect();
    let last_row = truth.len().saturating_sub(1);
    let baseline_deviation_m = match starts.first() {
        None => nominal::max_deviation_m(&dev),
        Some(&first) => nominal::max_deviation_m(&dev[..dev.len().min(first + 1)]),
    };
    let band_m = nominal::rejoin_band_m(baseline_deviation_m);
    let mut out = Vec::new();
    for (i, k) in kills.iter().enumerate() {
        let process = event::party(k.subject).to_string();
        let t_kill = t_of(k);
        let t_next = kills.get(i + 1).map_or(f64::INFINITY, |n| t_of(n));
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
            kill_at_s: t_kill,
            external: k.kind == event::PROCESS_EXITED,
            kill_tick: window.first().map_or(0, |p| p.tick),
            kill_sim_s: window.first().map_or(0.0, |p| p.t_s),
            window_sim_s: match (window.first(), window.last()) {
                (Some(a), Some(b)) => b.t_s - a.t_s,
                _ => 0.0,
            },
            detect_ms,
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
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
    fn a_chaos_schedule_is_fixed_by_its_seed_sorted_and_spaced() {
        let a = chaos(20, 7, 2.0, 60.0, 0.5).unwrap();
        assert_eq!(a, chaos(20, 7, 2.0, 60.0, 0.5).unwrap());
        assert_ne!(a, chaos(20, 8, 2.0, 60.0, 0.5).unwrap());
        assert!(a.windows(2).all(|w| w[1].at_s - w[0].at_s >= 0.5 - 1e-12));
        assert!(a.iter().all(|k| k.at_s >= 2.0 && k.at_s <= 60.0));
        assert!(chaos(200, 1, 2.0, 10.0, 0.5).is_err());
    }
}
