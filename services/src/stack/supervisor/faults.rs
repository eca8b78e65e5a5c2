//! Fault injection (`--kill NAME@TIME`, `--chaos N --seed S`) and the
//! measurement of each fault from the flight log: time to detect, time to
//! restart, time until the consumer sees fresh data again, largest tilt,
//! altitude loss and time back within 5 cm of the set point.

use uav_msgs::{Event, event};
pub use uav_report::run_files::{FaultReport, Kill, TruthPoint, read_truth};

use super::PROCESSES;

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

/// Measures every kill from the events and the truth log. `t0_ns` is the
/// stack's time origin; each kill's window ends at the next kill or the end.
pub fn analyse(
    events: &[Event],
    truth: &[TruthPoint],
    t0_ns: u64,
    band_m: f64,
) -> Vec<FaultReport> {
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
    let end_s = truth.last().map_or(0.0, |p| p.t_s);
    let mut out = Vec::new();
    for (i, k) in kills.iter().enumerate() {
        let process = event::party(k.subject).to_string();
        let t_kill = t_of(k);
        let t_next = kills.get(i + 1).map_or(end_s, |n| t_of(n));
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
        let window: Vec<&TruthPoint> = truth
            .iter()
            .filter(|p| p.t_s >= t_kill && p.t_s <= t_next)
            .collect();
        let z0 = window.first().map_or(0.0, |p| p.pos_m[2]);
        let err = |p: &TruthPoint| p.pos_m.iter().map(|x| x * x).sum::<f64>().sqrt();
        let last_out = window.iter().rposition(|p| err(p) >= band_m);
        let recover_s = match last_out {
            None => Some(0.0),
            Some(j) if j + 1 < window.len() => Some(window[j + 1].t_s - t_kill),
            Some(_) => None,
        };
        out.push(FaultReport {
            process,
            kill_at_s: t_kill,
            external: k.kind == event::PROCESS_EXITED,
            detect_ms,
            exit_seen_ms,
            restart_ms,
            back_ms,
            failsafe,
            max_tilt_deg: window.iter().map(|p| p.tilt_deg).fold(0.0, f64::max),
            altitude_loss_m: window.iter().map(|p| p.pos_m[2] - z0).fold(0.0, f64::max),
            max_position_error_m: window.iter().map(|p| err(p)).fold(0.0, f64::max),
            recover_s,
        });
    }
    out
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
