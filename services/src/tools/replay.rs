//! `uav-stack replay RUN_DIR`: the recorded inputs of a run fed through the position and
//! attitude laws offline, every recomputed setpoint and command compared with the recorded one
//! to the last bit (`f64::to_bits`).
//!
//! What the log gives, and what replay takes from it (the flight log's columns say why each
//! exists):
//! * **inputs**: each setpoint names its camera sample (`setpoint.csv` `tick`, `sample_ns`,
//!   found in `camera.csv`); each command its IMU sample (`actuator.csv` `tick`, `sample_ns`,
//!   in `imu.csv`) and its setpoint sample (`setpoint_seq`, `setpoint_instance`).
//! * **decisions that depend on wall-clock ages**, taken from `events.csv` per process start
//!   (`instance`): the attitude loop's failsafe stages (`failsafe_entered`, `descent`,
//!   `motors_off`, `failsafe_left`, applied to the commands published after them: an event is
//!   stamped before the command of its cycle is sent), and how a position loop started
//!   (`fresh_start`, or `resumed_from_saved` with the tick of the saved state).
//! * **parameter changes** (`param_set`: subject the key, value the new value, tick that of
//!   the first input sample computed with it): set in that start's copy of the configuration
//!   before the first output from a sample of that tick or later; the position loop keeps its
//!   virtual states (`PositionController::set_gains`).
//!
//! A position loop is a state machine: each setpoint follows from the last one of its start.
//! A restarted one that resumed from the saved state starts from the recorded setpoint of the
//! saved tick (its `q`, `w`; `held` from its camera sample), which is what the dead one saved
//! after sending it. Where an input is missing (the recorder lost it, or a line was cut by a
//! kill), the outputs that depend on it are counted as *not verified* with the reason, never
//! as a difference, and a position loop's replay picks up again from the next recorded
//! setpoint (its `q`, `w` are the state the loop had after it).
//!
//! Exit status: 0 when every output compared is identical (what was not verified is in the
//! report), [`crate::error::status::DIFFERS`] (5) on a difference, 1 for a directory that is
//! not a run directory (or whose log predates replay).

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use nalgebra::Vector3;
use serde::Serialize;
use uav_config::Config;
use uav_math::attitude::AttitudeController;
use uav_math::position::{OnCameraSamples, PositionController, VirtualState};
use uav_math::so3::{from_row_major, to_row_major};
use uav_msgs::event;
use uav_report::run_files::{
    self, ActuatorRow, CameraRow, Csv, EventRow, ImuRow, RecorderCounts, RunFileError, SetpointRow,
};

use crate::error::CommandError;
use crate::loops::setpoint_guard::{DescentLaw, SetpointGuard, Stage, yaw_of};

/// A run directory's log, as replay reads it.
#[derive(Debug, Clone)]
pub struct RunLog {
    pub dir: PathBuf,
    /// The configuration flown (`config.toml`).
    pub config: Config,
    /// `summary.json`'s mode (none if the supervisor did not write it: killed).
    pub mode: Option<String>,
    /// `summary.json`'s recorder counts.
    pub recorder: Option<RecorderCounts>,
    pub imu: Vec<ImuRow>,
    pub camera: Vec<CameraRow>,
    pub setpoints: Vec<SetpointRow>,
    pub actuators: Vec<ActuatorRow>,
    pub events: Vec<EventRow>,
    /// Last lines cut by a kill (no newline at the end of the file), per file: left out.
    pub cut_lines: Vec<String>,
}

fn not_a_run(dir: &Path, why: impl std::fmt::Display) -> CommandError {
    CommandError::Failed(format!(
        "replay: {} is not a run directory of `uav-stack run`: {why}",
        dir.display()
    ))
}

/// The complete rows of `dir/name`: a last line without its newline (cut by a kill) is left
/// out and named in `cut`.
fn complete_csv(dir: &Path, name: &str, cut: &mut Vec<String>) -> Result<Csv, CommandError> {
    let path = dir.join(name);
    if !path.exists() {
        return Err(not_a_run(dir, format!("it has no {name}")));
    }
    let mut csv = Csv::read(&path).map_err(|e| not_a_run(dir, e))?;
    let text_ends_whole = std::fs::read(&path)
        .map(|b| b.last().is_none_or(|c| *c == b'\n'))
        .unwrap_or(true);
    if !text_ends_whole && csv.rows.pop().is_some() {
        cut.push(name.to_string());
    }
    Ok(csv)
}

/// A file's rows typed; a missing column means a log written before replay existed.
fn typed<T>(
    dir: &Path,
    name: &str,
    csv: &Csv,
    read: fn(&Csv) -> Result<Vec<T>, RunFileError>,
) -> Result<Vec<T>, CommandError> {
    read(csv).map_err(|e| {
        CommandError::Failed(format!(
            "replay: cannot read {} ({e}); a run recorded before `uav-stack replay` existed \
             lacks the columns it needs",
            dir.join(name).display()
        ))
    })
}

impl RunLog {
    /// Reads a run directory: `config.toml`, the CSVs, `events.csv`, and `summary.json` if
    /// it is there.
    pub fn read(dir: &Path) -> Result<RunLog, CommandError> {
        if !dir.is_dir() {
            return Err(not_a_run(dir, "no such directory"));
        }
        let config_path = dir.join("config.toml");
        if !config_path.exists() {
            return Err(not_a_run(dir, "it has no config.toml"));
        }
        let config = Config::load(Some(&config_path))?;
        if let Some(name) = ["position", "attitude"]
            .into_iter()
            .find(|n| config.redundancy.hot_standby(n))
        {
            return Err(CommandError::Failed(format!(
                "replay: {} flew the {name} loop with a hot standby ([redundancy] {name} = \
                 \"hot-standby\"): replay does not follow two replicas' outputs yet",
                dir.display()
            )));
        }
        let summary = run_files::read_summary(dir).ok();
        let mut cut = Vec::new();
        let mut read = |name| complete_csv(dir, name, &mut cut);
        let (imu, camera) = (read("imu.csv")?, read("camera.csv")?);
        let (setpoints, actuators) = (read("setpoint.csv")?, read("actuator.csv")?);
        let events = read("events.csv")?;
        Ok(RunLog {
            dir: dir.to_path_buf(),
            config,
            mode: summary
                .as_ref()
                .map(|s| format!("{:?}", s.mode).to_lowercase()),
            recorder: summary.map(|s| s.recorder),
            imu: typed(dir, "imu.csv", &imu, ImuRow::from_csv)?,
            camera: typed(dir, "camera.csv", &camera, CameraRow::from_csv)?,
            setpoints: typed(dir, "setpoint.csv", &setpoints, SetpointRow::from_csv)?,
            actuators: typed(dir, "actuator.csv", &actuators, ActuatorRow::from_csv)?,
            events: typed(dir, "events.csv", &events, EventRow::from_csv)?,
            cut_lines: cut,
        })
    }
}

/// The first recomputed output that differs from the recorded one.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Difference {
    /// `position` (a setpoint) or `attitude` (a command).
    pub output: &'static str,
    /// Simulated time of its input sample (s).
    pub t_s: f64,
    pub tick: u64,
    pub instance: u64,
    pub seq: u64,
    /// The CSV column (`T`, `tauz`, `rd11`, `qx` ...).
    pub field: String,
    pub recorded: f64,
    pub recomputed: f64,
    pub recorded_bits: String,
    pub recomputed_bits: String,
}

impl Difference {
    /// Where an output is, its fields to be filled by the comparison.
    fn at(output: &'static str, t_s: f64, tick: u64, instance: u64, seq: u64) -> Difference {
        Difference {
            output,
            t_s,
            tick,
            instance,
            seq,
            field: String::new(),
            recorded: 0.0,
            recomputed: 0.0,
            recorded_bits: String::new(),
            recomputed_bits: String::new(),
        }
    }

    pub fn line(&self) -> String {
        let what = match self.output {
            "position" => "setpoint",
            _ => "command",
        };
        format!(
            "first difference: {} {what} at t = {} s (tick {}, instance {}, seq {}): {} \
             recorded {:e} ({}), recomputed {:e} ({})",
            self.output,
            self.t_s,
            self.tick,
            self.instance,
            self.seq,
            self.field,
            self.recorded,
            self.recorded_bits,
            self.recomputed,
            self.recomputed_bits
        )
    }
}

/// Outputs that could not be verified for one reason: how many, and the first.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct NotVerified {
    pub count: u64,
    pub first_tick: u64,
    pub first_instance: u64,
}

/// What replay did with one loop's outputs.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct LoopReport {
    /// Rows of its CSV (`setpoint.csv`, `actuator.csv`): `compared` plus the not verified.
    pub rows: u64,
    pub compared: u64,
    pub identical: u64,
    pub differing: u64,
    /// Of the compared commands, those of the failsafe setpoint (attitude).
    pub failsafe: u64,
    /// Process starts seen in its CSV.
    pub instances: u64,
    /// `param_set` events applied.
    pub param_changes: u64,
    /// Missing from its own sequences (the recorder lost them): nothing to compare.
    pub missing_from_sequence: u64,
    pub not_verified: BTreeMap<String, NotVerified>,
    pub first_difference: Option<Difference>,
}

impl LoopReport {
    fn not_verified(&mut self, why: impl Into<String>, tick: u64, instance: u64) {
        let e = self.not_verified.entry(why.into()).or_insert(NotVerified {
            count: 0,
            first_tick: tick,
            first_instance: instance,
        });
        e.count += 1;
    }

    /// Compares `fields` (name, recorded, recomputed) bit for bit; true if identical.
    fn compare(&mut self, at: Difference, fields: &[(String, f64, f64)]) -> bool {
        self.compared += 1;
        let differs = fields
            .iter()
            .find(|(_, rec, re)| rec.to_bits() != re.to_bits());
        let Some((field, recorded, recomputed)) = differs else {
            self.identical += 1;
            return true;
        };
        self.differing += 1;
        if self.first_difference.is_none() {
            self.first_difference = Some(Difference {
                field: field.clone(),
                recorded: *recorded,
                recomputed: *recomputed,
                recorded_bits: format!("{:#018x}", recorded.to_bits()),
                recomputed_bits: format!("{:#018x}", recomputed.to_bits()),
                ..at
            });
        }
        false
    }

    fn not_verified_total(&self) -> u64 {
        self.not_verified.values().map(|n| n.count).sum()
    }
}

/// The whole replay.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Report {
    pub run_dir: String,
    pub mode: Option<String>,
    pub position: LoopReport,
    pub attitude: LoopReport,
    /// The earlier (by tick) of the two loops' first differences.
    pub first_difference: Option<Difference>,
    /// What `summary.json` says the recorder lost or left out, per topic (none listed: it
    /// lost nothing; absent: no summary).
    pub recorder_lost: Option<BTreeMap<String, u64>>,
    /// Anything else worth knowing about what was or was not verified.
    pub notes: Vec<String>,
}

impl Report {
    pub fn identical(&self) -> bool {
        self.first_difference.is_none()
    }

    pub fn to_text(&self) -> String {
        let mut out = format!(
            "replay of {} ({})\n",
            self.run_dir,
            self.mode
                .as_deref()
                .unwrap_or("mode unknown: no summary.json")
        );
        for (name, what, r) in [
            ("position", "setpoints", &self.position),
            ("attitude", "commands", &self.attitude),
        ] {
            out += &format!(
                "{name}: {} {what} in the log ({} instance(s), {} parameter change(s)): {} \
                 recomputed, {} identical to the bit, {} differing, {} not verified",
                r.rows,
                r.instances,
                r.param_changes,
                r.compared,
                r.identical,
                r.differing,
                r.not_verified_total()
            );
            if name == "attitude" {
                out += &format!(
                    "; {} of the compared from the failsafe setpoint",
                    r.failsafe
                );
            }
            out += "\n";
            if r.missing_from_sequence > 0 {
                out += &format!(
                    "  {} {what} missing from their sequences (lost by the recorder): not \
                     compared\n",
                    r.missing_from_sequence
                );
            }
            for (why, n) in &r.not_verified {
                out += &format!(
                    "  not verified: {} ({}; the first at tick {}, instance {})\n",
                    why, n.count, n.first_tick, n.first_instance
                );
            }
        }
        match &self.recorder_lost {
            None => out += "recorder: no summary.json, its losses unknown\n",
            Some(l) if l.is_empty() => out += "recorder: lost nothing\n",
            Some(l) => {
                let list: Vec<String> = l.iter().map(|(k, v)| format!("{k} {v}")).collect();
                out += &format!("recorder: lost or left out {}\n", list.join(", "));
            }
        }
        for n in &self.notes {
            out += &format!("note: {n}\n");
        }
        match &self.first_difference {
            None => out += "result: every output compared is identical\n",
            Some(d) => out += &format!("{}\nresult: differs\n", d.line()),
        }
        out
    }
}

/// The recorded rows, found by what names them.
struct Index<'a> {
    imu: HashMap<(u64, u64), &'a ImuRow>,
    camera: HashMap<(u64, u64), &'a CameraRow>,
    /// By `(instance, seq)`.
    setpoint: HashMap<(u64, u64), &'a SetpointRow>,
}

impl<'a> Index<'a> {
    fn new(log: &'a RunLog) -> Index<'a> {
        Index {
            imu: log.imu.iter().map(|m| ((m.tick, m.sample_ns), m)).collect(),
            camera: log
                .camera
                .iter()
                .map(|m| ((m.tick, m.sample_ns), m))
                .collect(),
            setpoint: log
                .setpoints
                .iter()
                .map(|m| ((m.instance, m.seq), m))
                .collect(),
        }
    }
}

/// The `param_set` events of process `source`'s start `instance`, by tick.
fn param_events(log: &RunLog, source: u32, instance: u64) -> Vec<&EventRow> {
    let mut v: Vec<&EventRow> = log
        .events
        .iter()
        .filter(|e| {
            e.kind == event::name(event::PARAM_SET)
                && e.source == event::party(source)
                && e.instance == instance
        })
        .collect();
    v.sort_by_key(|e| e.tick);
    v
}

/// Sets the live parameter `key` in `config`, as its owner does; false for a key replay does
/// not know.
fn set_param(config: &mut Config, key: &str, value: f64) -> bool {
    // The owner applied it under the same rules: a value they refuse is not a live change.
    uav_config::live::set(config, key, value).is_ok()
}

/// Applies the parameter changes of `pending` whose tick is at most `tick` (they come first:
/// sorted by tick); returns whether any was applied, or the first unknown key.
fn apply_params(
    config: &mut Config,
    pending: &mut &[&EventRow],
    tick: u64,
    applied: &mut u64,
) -> Result<bool, String> {
    let mut changed = false;
    while let Some((e, rest)) = pending.split_first() {
        if e.tick > tick {
            break;
        }
        if !set_param(config, &e.subject, e.value) {
            return Err(e.subject.clone());
        }
        *pending = rest;
        *applied += 1;
        changed = true;
    }
    Ok(changed)
}

/// Rows of one loop grouped by instance, each group in its sequence order.
fn by_instance<T, F: Fn(&T) -> (u64, u64)>(rows: &[T], key: F) -> BTreeMap<u64, Vec<&T>> {
    let mut m: BTreeMap<u64, Vec<&T>> = BTreeMap::new();
    for r in rows {
        m.entry(key(r).0).or_default().push(r);
    }
    for v in m.values_mut() {
        v.sort_by_key(|r| key(r).1);
    }
    m
}

/// Samples missing between sequence numbers `prev` and `seq` (`prev` none: from 0).
fn gap(prev: Option<u64>, seq: u64) -> u64 {
    match prev {
        Some(p) => seq.saturating_sub(p + 1),
        None => seq,
    }
}

/// The position loop's law on a camera sample, as `loops::position` computes it
/// ([`OnCameraSamples`]), its output in `setpoint.csv`'s order (`rd11..rd33, T, q, w`).
struct PositionLaw<'a>(OnCameraSamples<'a>);

impl PositionLaw<'_> {
    fn error(&self, pos: Vector3<f64>, tick: u64) -> Vector3<f64> {
        self.0.error(pos, tick)
    }

    fn step(
        &self,
        config: &Config,
        controller: &mut Option<PositionController>,
        last_tick: Option<u64>,
        tick: u64,
        pos: Vector3<f64>,
    ) -> [f64; 16] {
        let law = (config.position_gains(), config.vehicle());
        let sp = self.0.cycle(controller, law, last_tick, tick, pos);
        let v = controller.as_ref().expect("started by the cycle").state();
        let mut out = [0.0; 16];
        out[..9].copy_from_slice(&to_row_major(&sp.rd));
        out[9] = sp.thrust_n;
        out[10..13].copy_from_slice(v.q_m.as_slice());
        out[13..16].copy_from_slice(v.w_m.as_slice());
        out
    }
}

const SETPOINT_FIELDS: [&str; 16] = [
    "rd11", "rd12", "rd13", "rd21", "rd22", "rd23", "rd31", "rd32", "rd33", "T", "qx", "qy", "qz",
    "wx", "wy", "wz",
];

fn recorded_setpoint(r: &SetpointRow) -> [f64; 16] {
    let mut out = [0.0; 16];
    out[..9].copy_from_slice(&r.rd);
    out[9] = r.thrust_n;
    out[10..13].copy_from_slice(&r.q_m);
    out[13..16].copy_from_slice(&r.w_m);
    out
}

fn fields(names: &[&str], recorded: &[f64], recomputed: &[f64]) -> Vec<(String, f64, f64)> {
    names
        .iter()
        .zip(recorded.iter().zip(recomputed))
        .map(|(n, (a, b))| (n.to_string(), *a, *b))
        .collect()
}

fn identical(a: &[f64], b: &[f64]) -> bool {
    a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits())
}

/// How a position loop's start began, from its `fresh_start` / `resumed_from_saved` event.
enum Start {
    Fresh,
    /// Resumed from the state saved at this tick.
    Resumed(u64),
    Unknown,
}

fn position_start(log: &RunLog, instance: u64) -> Start {
    let source = event::party(event::SOURCE_POSITION);
    for e in log
        .events
        .iter()
        .filter(|e| e.source == source && e.instance == instance)
    {
        if e.kind == event::name(event::FRESH_START) {
            return Start::Fresh;
        }
        if e.kind == event::name(event::RESUMED_FROM_SAVED) {
            return Start::Resumed(e.tick);
        }
    }
    Start::Unknown
}

/// The virtual states a recorded setpoint leaves (its `q`, `w`; `held` the error of its
/// camera sample), if its camera sample is in the log.
fn state_after(law: &PositionLaw, idx: &Index, r: &SetpointRow) -> Option<VirtualState> {
    let cam = idx.camera.get(&(r.tick, r.sample_ns))?;
    Some(VirtualState {
        q_m: Vector3::from(r.q_m),
        w_m: Vector3::from(r.w_m),
        held_pos_m: law.error(Vector3::from(cam.pos_m), r.tick),
    })
}

fn replay_position(log: &RunLog, idx: &Index, notes: &mut Vec<String>) -> LoopReport {
    let mut rep = LoopReport {
        rows: log.setpoints.len() as u64,
        ..LoopReport::default()
    };
    let scenario = log.config.scenario();
    let law = PositionLaw(OnCameraSamples {
        rates: log.config.rates(),
        scenario: &scenario,
    });
    let groups = by_instance(&log.setpoints, |r| (r.instance, r.seq));
    rep.instances = groups.len() as u64;
    for (&instance, rows) in &groups {
        let mut config = log.config.clone();
        let params = param_events(log, event::SOURCE_POSITION, instance);
        let mut pending = params.as_slice();
        let mut controller: Option<PositionController> = None;
        let mut last_tick: Option<u64> = None;
        // Why the state before the next row is not known (none: it is).
        let mut unknown: Option<&str> = None;
        let mut unknown_param: Option<String> = None;
        match position_start(log, instance) {
            Start::Fresh => {}
            Start::Resumed(saved_tick) => {
                // The saved state is the last one written: that of the latest setpoint of the
                // saved tick of an earlier start. Candidates in that order; if the first
                // setpoint of this start is recomputed identical from a later one, that was it
                // (a loop killed between sending a recompute of one tick and saving it).
                let mut candidates: Vec<&SetpointRow> = log
                    .setpoints
                    .iter()
                    .filter(|r| r.instance < instance && r.tick == saved_tick)
                    .collect();
                candidates.sort_by_key(|r| std::cmp::Reverse((r.instance, r.seq)));
                let states: Vec<VirtualState> = candidates
                    .iter()
                    .filter_map(|r| state_after(&law, idx, r))
                    .collect();
                let first = rows[0];
                let chosen = states.iter().position(|s| {
                    let Some(cam) = idx.camera.get(&(first.tick, first.sample_ns)) else {
                        return false;
                    };
                    let mut trial = log.config.clone();
                    let mut p = params.as_slice();
                    let _ = apply_params(&mut trial, &mut p, first.tick, &mut 0);
                    let mut c = Some(PositionController::resume(
                        trial.position_gains(),
                        trial.vehicle(),
                        *s,
                    ));
                    let re = law.step(
                        &trial,
                        &mut c,
                        Some(saved_tick),
                        first.tick,
                        Vector3::from(cam.pos_m),
                    );
                    identical(&re, &recorded_setpoint(first))
                });
                match (states.first(), chosen) {
                    (None, _) => {
                        unknown = Some("the saved state it resumed from is not in the log")
                    }
                    (Some(s), c) => {
                        let s = c.map_or(*s, |k| states[k]);
                        if let Some(k) = c.filter(|k| *k > 0) {
                            notes.push(format!(
                                "position instance {instance} resumed from the saved state of \
                                 tick {saved_tick}: the {}-th recorded setpoint of that tick, \
                                 not the last",
                                k + 1
                            ));
                        }
                        controller = Some(PositionController::resume(
                            config.position_gains(),
                            config.vehicle(),
                            s,
                        ));
                        last_tick = Some(saved_tick);
                    }
                }
            }
            Start::Unknown => {
                unknown = Some("no fresh_start or resumed_from_saved event for its start")
            }
        }
        let mut prev_seq: Option<u64> = None;
        for r in rows {
            let missing = gap(prev_seq, r.seq);
            prev_seq = Some(r.seq);
            rep.missing_from_sequence += missing;
            // A computation before this one that is not in the log moved the state.
            if missing > 0 {
                unknown = Some("it follows a setpoint missing from setpoint.csv");
            }
            match apply_params(&mut config, &mut pending, r.tick, &mut rep.param_changes) {
                Ok(true) => {
                    if let Some(c) = &mut controller {
                        c.set_gains(config.position_gains());
                    }
                }
                Ok(false) => {}
                Err(key) => unknown_param = Some(key),
            }
            if let Some(key) = &unknown_param {
                rep.not_verified(
                    format!("a change of parameter `{key}`, unknown to replay"),
                    r.tick,
                    instance,
                );
                continue;
            }
            let Some(cam) = idx.camera.get(&(r.tick, r.sample_ns)) else {
                rep.not_verified("its camera sample is not in camera.csv", r.tick, instance);
                unknown = Some("it follows a setpoint whose camera sample is not in camera.csv");
                continue;
            };
            if let Some(why) = unknown {
                rep.not_verified(why, r.tick, instance);
                // Pick up again from this setpoint: its q, w are the state the loop had.
                let s = state_after(&law, idx, r).expect("its camera sample is in the log");
                controller = Some(PositionController::resume(
                    config.position_gains(),
                    config.vehicle(),
                    s,
                ));
                last_tick = Some(r.tick);
                unknown = None;
                continue;
            }
            let re = law.step(
                &config,
                &mut controller,
                last_tick,
                r.tick,
                Vector3::from(cam.pos_m),
            );
            last_tick = Some(r.tick);
            let at = Difference::at("position", r.t_s, r.tick, instance, r.seq);
            rep.compare(at, &fields(&SETPOINT_FIELDS, &recorded_setpoint(r), &re));
        }
    }
    rep
}

/// The attitude loop's failsafe stage after the `failsafe_*`, `descent` and `motors_off`
/// event `kind` at tick `tick`.
fn stage_after(kind: &str, tick: u64, tick_s: f64, stage: Stage) -> Stage {
    let since_s = tick as f64 * tick_s;
    match kind {
        k if k == event::name(event::FAILSAFE_ENTERED) => Stage::LevelHold { since_s },
        k if k == event::name(event::DESCENT) => Stage::Descent { since_s },
        k if k == event::name(event::MOTORS_OFF) => Stage::MotorsOff,
        k if k == event::name(event::FAILSAFE_LEFT) => Stage::Tracking,
        _ => stage,
    }
}

fn replay_attitude(log: &RunLog, idx: &Index) -> LoopReport {
    let mut rep = LoopReport {
        rows: log.actuators.len() as u64,
        ..LoopReport::default()
    };
    let cfg = &log.config;
    let tick_s = cfg.rates().ticks_to_s(1);
    let descent = DescentLaw {
        hover_n: cfg.vehicle().hover_thrust_n(),
        gravity_m_s2: cfg.vehicle.gravity_m_s2,
        thrust_fraction: cfg.attitude.descent_thrust_fraction,
        speed_m_s: cfg.attitude.descent_speed_m_s,
    };
    let stage_kinds = [
        event::FAILSAFE_ENTERED,
        event::DESCENT,
        event::MOTORS_OFF,
        event::FAILSAFE_LEFT,
    ]
    .map(event::name);
    let source = event::party(event::SOURCE_ATTITUDE);
    let groups = by_instance(&log.actuators, |r| (r.instance, r.seq));
    rep.instances = groups.len() as u64;
    for (&instance, rows) in &groups {
        let mut config = cfg.clone();
        let mut ctl = AttitudeController::new(config.attitude_gains(), &config.vehicle());
        let params = param_events(log, event::SOURCE_ATTITUDE, instance);
        let mut pending = params.as_slice();
        let mut unknown_param: Option<String> = None;
        let mut stages: Vec<&EventRow> = log
            .events
            .iter()
            .filter(|e| {
                e.source == source
                    && e.instance == instance
                    && stage_kinds.contains(&e.kind.as_str())
            })
            .collect();
        stages.sort_by_key(|e| e.wall_ns);
        let mut stages = stages.as_slice();
        let mut stage = Stage::Tracking;
        // The yaw the failsafe holds: the configured one until a setpoint says otherwise.
        let mut yaw: Option<f64> = Some(cfg.position.yaw_rad);
        let mut prev_seq = None;
        for r in rows {
            rep.missing_from_sequence += gap(prev_seq, r.seq);
            prev_seq = Some(r.seq);
            match apply_params(&mut config, &mut pending, r.tick, &mut rep.param_changes) {
                Ok(true) => {
                    ctl = AttitudeController::new(config.attitude_gains(), &config.vehicle())
                }
                Ok(false) => {}
                Err(key) => unknown_param = Some(key),
            }
            // The stage events stamped before this command was sent.
            while let Some((e, rest)) = stages.split_first() {
                if e.wall_ns >= r.publish_ns {
                    break;
                }
                stage = stage_after(&e.kind, e.tick, tick_s, stage);
                stages = rest;
            }
            if let Some(key) = &unknown_param {
                rep.not_verified(
                    format!("a change of parameter `{key}`, unknown to replay"),
                    r.tick,
                    instance,
                );
                continue;
            }
            let Some(imu) = idx.imu.get(&(r.tick, r.sample_ns)) else {
                rep.not_verified("its IMU sample is not in imu.csv", r.tick, instance);
                continue;
            };
            let (setpoint, motors_off) = if r.setpoint_failsafe {
                let Some(y) = yaw else {
                    rep.not_verified(
                        "a failsafe command whose yaw comes from a setpoint not in setpoint.csv",
                        r.tick,
                        instance,
                    );
                    continue;
                };
                SetpointGuard::stage_setpoint(y, &descent, stage, r.tick as f64 * tick_s)
            } else {
                let key = (r.setpoint_instance, r.setpoint_seq);
                let Some(sp) = idx.setpoint.get(&key).filter(|sp| {
                    sp.tick == r.setpoint_tick && sp.sample_ns == r.setpoint_sample_ns
                }) else {
                    rep.not_verified("its setpoint is not in setpoint.csv", r.tick, instance);
                    yaw = None;
                    continue;
                };
                yaw = Some(yaw_of(&sp.rd));
                let s = uav_math::position::AttitudeSetpoint {
                    rd: from_row_major(&sp.rd),
                    thrust_n: sp.thrust_n,
                };
                (s, false)
            };
            let torque = if motors_off {
                Vector3::zeros()
            } else {
                ctl.torque_nm(
                    &setpoint.rd,
                    &from_row_major(&imu.r),
                    &Vector3::from(imu.omega_rad_s),
                )
            };
            let at = Difference::at("attitude", r.t_s, r.tick, instance, r.seq);
            let recorded = [r.thrust_n, r.torque_nm[0], r.torque_nm[1], r.torque_nm[2]];
            let recomputed = [setpoint.thrust_n, torque.x, torque.y, torque.z];
            rep.compare(
                at,
                &fields(&["T", "taux", "tauy", "tauz"], &recorded, &recomputed),
            );
            rep.failsafe += u64::from(r.setpoint_failsafe);
        }
    }
    rep
}

/// What the recorder says it lost or left out, per topic (only the non-zero ones).
fn recorder_lost(c: &RecorderCounts) -> BTreeMap<String, u64> {
    [
        ("imu lost", c.imu_lost),
        ("camera lost", c.camera_lost),
        ("setpoint lost", c.setpoint_lost),
        ("actuator lost", c.actuator_lost),
        ("events lost", c.events_lost),
        ("imu malformed", c.imu_malformed),
        ("camera malformed", c.camera_malformed),
        ("setpoint malformed", c.setpoint_malformed),
        ("actuator malformed", c.actuator_malformed),
    ]
    .into_iter()
    .filter(|(_, n)| *n > 0)
    .map(|(k, n)| (k.to_string(), n))
    .collect()
}

/// Replays a run's log.
pub fn replay(log: &RunLog) -> Report {
    let idx = Index::new(log);
    let mut notes = Vec::new();
    for name in &log.cut_lines {
        notes.push(format!(
            "the last line of {name} was cut (a kill): left out"
        ));
    }
    let position = replay_position(log, &idx, &mut notes);
    let attitude = replay_attitude(log, &idx);
    let first_difference = [&position.first_difference, &attitude.first_difference]
        .into_iter()
        .flatten()
        .min_by_key(|d| d.tick)
        .cloned();
    Report {
        run_dir: log.dir.display().to_string(),
        mode: log.mode.clone(),
        position,
        attitude,
        first_difference,
        recorder_lost: log.recorder.as_ref().map(recorder_lost),
        notes,
    }
}

/// `uav-stack replay RUN_DIR [--json]`: the report, or [`CommandError::Differs`] (exit status
/// 5) with it on a difference.
pub fn run(dir: &Path, json: bool) -> Result<String, CommandError> {
    let log = RunLog::read(dir)?;
    let report = replay(&log);
    let text = if json {
        format!(
            "{}\n",
            serde_json::to_string_pretty(&report).expect("a report serializes")
        )
    } else {
        report.to_text()
    };
    match &report.first_difference {
        None => Ok(text),
        Some(d) => Err(CommandError::Differs {
            message: d.line(),
            report: text,
        }),
    }
}

#[cfg(test)]
mod tests {
    //! Replay on a synthetic log, written here with the laws of `uav_math` directly: the
    //! parameter changes (`param_set`) applied from the tick of the first sample computed
    //! with them, and lost samples counted as not verified, never as a difference.

    use super::*;
    use uav_math::position::AttitudeSetpoint as MathSetpoint;
    use uav_math::so3::exp;

    const CAMERA_TICKS: u64 = 80;
    const IMU_TICKS: u64 = 4;
    /// The position loop's `kx` becomes 2.0 from the camera sample of this tick.
    const KX_TICK: u64 = 4 * CAMERA_TICKS;
    /// The attitude loop's `l` becomes 3.0 from the IMU sample of this tick.
    const L_TICK: u64 = 2 * CAMERA_TICKS + 3 * IMU_TICKS;

    fn event_row(source: u32, kind: u32, subject: &str, value: f64, tick: u64) -> EventRow {
        EventRow {
            t_s: 0.0,
            wall_ns: tick,
            tick,
            source: event::party(source).into(),
            kind: event::name(kind).into(),
            subject: subject.into(),
            value,
            instance: 0,
        }
    }

    /// Eight camera samples and the IMU samples between them, with the setpoints and commands
    /// the loops compute from them, `kx` and `l` changed at `KX_TICK` and `L_TICK`.
    fn flight() -> RunLog {
        let config = Config::default();
        let rates = config.rates();
        let ns = |tick: u64| 1_000_000_000 + tick * 250_000;
        let mut log = RunLog {
            dir: PathBuf::from("synthetic"),
            config: config.clone(),
            mode: Some("realtime".into()),
            recorder: None,
            imu: vec![],
            camera: vec![],
            setpoints: vec![],
            actuators: vec![],
            events: vec![
                event_row(
                    event::SOURCE_POSITION,
                    event::FRESH_START,
                    "position",
                    0.0,
                    0,
                ),
                event_row(
                    event::SOURCE_POSITION,
                    event::PARAM_SET,
                    "position.kx",
                    2.0,
                    KX_TICK,
                ),
                event_row(
                    event::SOURCE_ATTITUDE,
                    event::PARAM_SET,
                    "attitude.l",
                    3.0,
                    L_TICK,
                ),
            ],
            cut_lines: vec![],
        };
        let (mut pos_cfg, mut att_cfg) = (config.clone(), config.clone());
        let mut position: Option<PositionController> = None;
        let mut attitude = AttitudeController::new(att_cfg.attitude_gains(), &att_cfg.vehicle());
        let mut setpoint: Option<SetpointRow> = None;
        for k in 0..8 * CAMERA_TICKS / IMU_TICKS {
            let tick = k * IMU_TICKS;
            if tick.is_multiple_of(CAMERA_TICKS) {
                let pos = Vector3::new(
                    1.0 - tick as f64 * 1e-4,
                    -0.5,
                    0.25 + (k as f64).sin() * 1e-3,
                );
                log.camera.push(CameraRow {
                    t_s: rates.tick_time_s(tick),
                    tick,
                    seq: tick / CAMERA_TICKS,
                    sample_ns: ns(tick),
                    publish_ns: ns(tick) + 1000,
                    instance: 0,
                    pos_m: pos.into(),
                });
                if tick == KX_TICK {
                    pos_cfg.position.kx = 2.0;
                    position
                        .as_mut()
                        .unwrap()
                        .set_gains(pos_cfg.position_gains());
                }
                let dt = if tick == 0 {
                    0.0
                } else {
                    rates.ticks_to_s(CAMERA_TICKS)
                };
                let c = position.get_or_insert_with(|| {
                    PositionController::new(pos_cfg.position_gains(), pos_cfg.vehicle(), pos)
                });
                let sp = c.update(pos, dt);
                let row = SetpointRow {
                    t_s: rates.tick_time_s(tick),
                    tick,
                    seq: tick / CAMERA_TICKS,
                    sample_ns: ns(tick),
                    publish_ns: ns(tick) + 50_000,
                    rd: to_row_major(&sp.rd),
                    thrust_n: sp.thrust_n,
                    q_m: c.state().q_m.into(),
                    w_m: c.state().w_m.into(),
                    instance: 0,
                    replica: 0,
                };
                log.setpoints.push(row);
                setpoint = Some(row);
            }
            let r = exp(&Vector3::new(0.01 * k as f64, -0.02, 0.003 * k as f64));
            let omega = Vector3::new(0.1, -0.2 * (k as f64).cos(), 0.05);
            log.imu.push(ImuRow {
                t_s: rates.tick_time_s(tick),
                tick,
                seq: k,
                sample_ns: ns(tick),
                publish_ns: ns(tick) + 1000,
                instance: 0,
                r: to_row_major(&r),
                omega_rad_s: omega.into(),
            });
            if tick == L_TICK {
                att_cfg.attitude.l = 3.0;
                attitude = AttitudeController::new(att_cfg.attitude_gains(), &att_cfg.vehicle());
            }
            let sp = setpoint.unwrap();
            let torque = attitude.torque_nm(&from_row_major(&sp.rd), &r, &omega);
            log.actuators.push(ActuatorRow {
                t_s: rates.tick_time_s(tick),
                tick,
                seq: k,
                sample_ns: ns(tick),
                publish_ns: ns(tick) + 100_000,
                thrust_n: sp.thrust_n,
                torque_nm: torque.into(),
                setpoint_tick: sp.tick,
                setpoint_failsafe: false,
                instance: 0,
                setpoint_seq: sp.seq,
                setpoint_instance: 0,
                setpoint_sample_ns: sp.sample_ns,
                setpoint_replica: 0,
                replica: 0,
            });
        }
        log
    }

    fn param_event<'a>(log: &'a mut RunLog, key: &str) -> &'a mut EventRow {
        log.events.iter_mut().find(|e| e.subject == key).unwrap()
    }

    #[test]
    fn parameter_changes_apply_from_the_tick_of_the_first_sample_computed_with_them() {
        let log = flight();
        let r = replay(&log);
        assert!(r.identical(), "{}", r.to_text());
        assert_eq!((r.position.compared, r.position.identical), (8, 8));
        assert_eq!((r.attitude.compared, r.attitude.identical), (160, 160));
        assert_eq!((r.position.param_changes, r.attitude.param_changes), (1, 1));
        // the change really changes the outputs: without it, the first output from the tick
        // on differs
        let mut without = log.clone();
        without
            .events
            .retain(|e| e.kind != event::name(event::PARAM_SET));
        let r = replay(&without);
        let p = r.position.first_difference.as_ref().unwrap();
        assert_eq!((p.tick, p.seq, p.field.as_str()), (KX_TICK, 4, "rd11"));
        let a = r.attitude.first_difference.as_ref().unwrap();
        assert_eq!((a.tick, a.field.as_str()), (L_TICK, "taux"));
        assert_eq!(r.first_difference.as_ref().unwrap().tick, L_TICK);
    }

    #[test]
    fn a_change_applied_one_sample_late_or_early_is_a_difference_at_that_sample() {
        let mut late = flight();
        param_event(&mut late, "position.kx").tick = KX_TICK + 1;
        param_event(&mut late, "attitude.l").tick = L_TICK + 1;
        let r = replay(&late);
        assert_eq!(r.position.first_difference.as_ref().unwrap().tick, KX_TICK);
        assert_eq!(r.attitude.first_difference.as_ref().unwrap().tick, L_TICK);
        let mut early = flight();
        param_event(&mut early, "attitude.l").tick = L_TICK - IMU_TICKS;
        let r = replay(&early);
        let a = r.attitude.first_difference.as_ref().unwrap();
        assert_eq!(a.tick, L_TICK - IMU_TICKS);
    }

    #[test]
    fn an_unknown_parameter_leaves_the_outputs_after_it_not_verified() {
        let mut log = flight();
        param_event(&mut log, "attitude.l").subject = "attitude.l9".into();
        let r = replay(&log);
        assert!(r.identical(), "{}", r.to_text());
        let n = &r.attitude.not_verified["a change of parameter `attitude.l9`, unknown to replay"];
        assert_eq!((n.count, n.first_tick), (160 - L_TICK / IMU_TICKS, L_TICK));
        assert_eq!(r.attitude.compared + n.count, r.attitude.rows);
    }

    #[test]
    fn lost_samples_are_not_verified_never_a_difference() {
        let mut log = flight();
        // the camera sample of the third setpoint, the setpoint of the sixth, one IMU sample
        log.camera.retain(|c| c.tick != 2 * CAMERA_TICKS);
        log.setpoints.retain(|s| s.seq != 5);
        log.imu.retain(|m| m.tick != 100);
        let r = replay(&log);
        assert!(r.identical(), "{}", r.to_text());
        let p = &r.position;
        assert_eq!(
            p.not_verified["its camera sample is not in camera.csv"].count,
            1
        );
        // the one after the lost camera sample, and the one after the lost setpoint, start
        // the replay again from their own q, w; the rest is compared
        let after = "it follows a setpoint whose camera sample is not in camera.csv";
        assert_eq!(p.not_verified[after].count, 1);
        assert_eq!(
            p.not_verified["it follows a setpoint missing from setpoint.csv"].count,
            1
        );
        assert_eq!((p.missing_from_sequence, p.compared), (1, 4));
        let a = &r.attitude;
        assert_eq!(a.not_verified["its IMU sample is not in imu.csv"].count, 1);
        // the commands of the lost setpoint
        let sp = &a.not_verified["its setpoint is not in setpoint.csv"];
        assert_eq!(
            (sp.count, sp.first_tick),
            (CAMERA_TICKS / IMU_TICKS, 5 * CAMERA_TICKS)
        );
        assert_eq!(a.compared + 1 + sp.count, a.rows);
    }

    #[test]
    fn failsafe_commands_fly_the_stage_the_events_recorded() {
        let mut log = flight();
        let cfg = log.config.clone();
        let tick_s = cfg.rates().ticks_to_s(1);
        let descent = DescentLaw {
            hover_n: cfg.vehicle().hover_thrust_n(),
            gravity_m_s2: cfg.vehicle.gravity_m_s2,
            thrust_fraction: cfg.attitude.descent_thrust_fraction,
            speed_m_s: cfg.attitude.descent_speed_m_s,
        };
        // from tick 400 the level hold, from 480 the descent, from 560 the motors off
        let stages = [
            (400, event::FAILSAFE_ENTERED),
            (480, event::DESCENT),
            (560, event::MOTORS_OFF),
        ];
        for (tick, kind) in stages {
            let mut e = event_row(event::SOURCE_ATTITUDE, kind, "setpoint", 0.0, tick);
            e.wall_ns = 1_000_000_000 + tick * 250_000 + 10;
            log.events.push(e);
        }
        // the yaw of the setpoint the last tracking command used
        let last = log.actuators.iter().rfind(|a| a.tick < 400).unwrap();
        let yaw = yaw_of(&log.setpoints[last.setpoint_seq as usize].rd);
        let mut changed = cfg.clone();
        changed.attitude.l = 3.0;
        let attitude = AttitudeController::new(changed.attitude_gains(), &changed.vehicle());
        for a in log.actuators.iter_mut().filter(|a| a.tick >= 400) {
            let imu = log.imu.iter().find(|m| m.tick == a.tick).unwrap();
            let t_s = a.tick as f64 * tick_s;
            let (thrust_n, motors_off) = match a.tick {
                t if t < 480 => (descent.hover_n, false),
                t if t < 560 => (descent.thrust_n(t_s - 480.0 * tick_s), false),
                _ => (0.0, true),
            };
            let sp = MathSetpoint {
                rd: exp(&Vector3::new(0.0, 0.0, yaw)),
                thrust_n,
            };
            let torque = if motors_off {
                Vector3::zeros()
            } else {
                attitude.torque_nm(
                    &sp.rd,
                    &from_row_major(&imu.r),
                    &Vector3::from(imu.omega_rad_s),
                )
            };
            a.thrust_n = sp.thrust_n;
            a.torque_nm = torque.into();
            a.setpoint_failsafe = true;
            (a.setpoint_tick, a.setpoint_seq, a.setpoint_sample_ns) = (0, 0, 0);
        }
        let r = replay(&log);
        assert!(r.identical(), "{}", r.to_text());
        assert_eq!(r.attitude.failsafe, 60);
        assert_eq!(r.attitude.compared, 160);
    }
}
