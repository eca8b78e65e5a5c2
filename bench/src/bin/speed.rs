//! Faster than real time, side by side: the physics and laws alone (the floor), `uav-stack sim`
//! without and with its CSV, and `uav-stack run --mode lockstep` with the blocking and the
//! polling handoff, on two cores and on one, and with the polling handoff writing no MCAP log
//! and no charts, for the default configuration and a waypoint scenario.
//!
//! ```text
//! cargo build --release && cargo run --release -p uav-bench --bin speed -- [--reps 5]
//!     [--sim-s 60] [--lockstep-s 20] [--scenario scenarios/square-wind.toml] [--out results]
//!     [--baseline DIR]
//! ```
//!
//! Writes `<out>/speed/report.md` and `report.json`.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Instant;

use clap::Parser;
use serde_json::{Value, json};
use uav_bench::args::at_least_one;
use uav_bench::stackbench as sb;
use uav_config::{Config, Handoff};
use uav_math::sim::Simulation;
use uav_report::run_files::Phases;

/// Faster than real time, side by side: the floor (the world stepped and the laws called in
/// this process, no logging: what `sim` costs at the least), `uav-stack sim` without and with
/// `--out F.csv`, and `uav-stack run --mode lockstep` with `[lockstep] handoff = "block"` and
/// `"poll"`, on the configured cores and with all three processes on core 0, and the poll
/// handoff without the MCAP log and the charts (`[recorder] mcap`, `[report] plots` off); each
/// for the default configuration and for --scenario. Every command is timed whole, as a user
/// waits for it (process start, the analysis, the CSV, the supervisor's recorder and report).
/// The cases run interleaved, --reps times, and the report gives the median wall time of each,
/// its multiple of real time, its cost per simulated second over the floor's, where each
/// lockstep command's time went (its summary's `phases_s`), and the machine's load average and
/// core count; with --baseline, another build's lockstep beside ours. Needs the stack's
/// binaries next to this one (`cargo build --release` first).
///
/// Writes <out>/speed/report.md and report.json; the runs' directories are removed.
#[derive(Debug, Clone, Parser)]
#[command(name = "speed", args_override_self = true)]
struct Args {
    /// Repetitions of every case (at least 1); the report gives medians.
    #[arg(long, value_name = "N", default_value_t = 5, value_parser = at_least_one::<u32>)]
    reps: u32,
    /// Simulated seconds of the floor and of `sim` (at least 1).
    #[arg(long, value_name = "S", default_value_t = 60, value_parser = at_least_one::<u32>)]
    sim_s: u32,
    /// Simulated seconds of each lockstep run (at least 1).
    #[arg(long, value_name = "S", default_value_t = 20, value_parser = at_least_one::<u32>)]
    lockstep_s: u32,
    /// The second configuration flown (a waypoint mission).
    #[arg(
        long,
        value_name = "FILE",
        default_value = "scenarios/square-wind.toml",
        value_parser = scenario
    )]
    scenario: PathBuf,
    /// Repetitions of `uav-stack certify` on the default configuration with --jobs 1 and with
    /// --jobs 2, interleaved (0: skip that section).
    #[arg(long, value_name = "N", default_value_t = 3)]
    certify_reps: u32,
    /// Results directory: the report goes to DIR/speed (report.md, report.json).
    #[arg(long, value_name = "DIR", default_value = "results")]
    out: PathBuf,
    /// Another build's binaries (a directory holding its uav-stack, uav-plant, uav-position and
    /// uav-attitude, e.g. main's `target/release` copied before a change): its `uav-stack run
    /// --mode lockstep` is timed too, interleaved with ours, with its own defaults (the default
    /// configuration) or --scenario, so the report gives ours against it measured side by side.
    #[arg(long, value_name = "DIR", value_parser = baseline)]
    baseline: Option<PathBuf>,
}

/// `--baseline`: a directory with the stack's four binaries.
fn baseline(v: &str) -> Result<PathBuf, String> {
    let dir = PathBuf::from(v);
    let missing: Vec<&str> = ["uav-stack", "uav-plant", "uav-position", "uav-attitude"]
        .into_iter()
        .filter(|b| !dir.join(b).is_file())
        .collect();
    if missing.is_empty() {
        Ok(dir)
    } else {
        Err(format!("{v} has no {}", missing.join(", ")))
    }
}

/// `--scenario`: a configuration the stack accepts, in lockstep too; a relative path that is
/// not found here is looked for in the workspace this bench was built from.
fn scenario(v: &str) -> Result<PathBuf, String> {
    let mut p = PathBuf::from(v);
    let in_workspace = Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join(&p);
    if p.is_relative() && !p.exists() && in_workspace.exists() {
        p = in_workspace;
    }
    let c = Config::load(Some(&p)).map_err(|e| e.to_string())?;
    c.validate_lockstep().map_err(|e| e.to_string())?;
    Ok(p)
}

/// One thing timed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Case {
    Floor,
    Sim,
    SimCsv,
    LockstepBlock,
    LockstepPoll,
    OneCoreBlock,
    OneCorePoll,
    /// The poll handoff writing only what a program reads ([`Config::set_lean_output`]: no
    /// MCAP log, no charts), as certify's lockstep points fly.
    LockstepLean,
    /// `--baseline`'s lockstep (its defaults: the poll handoff where it has one).
    Baseline,
}

const CASES: [Case; 9] = [
    Case::Floor,
    Case::Sim,
    Case::SimCsv,
    Case::LockstepBlock,
    Case::LockstepPoll,
    Case::OneCoreBlock,
    Case::OneCorePoll,
    Case::LockstepLean,
    Case::Baseline,
];

impl Case {
    fn name(self) -> &'static str {
        match self {
            Case::Floor => "floor: physics + laws in-process",
            Case::Sim => "uav-stack sim",
            Case::SimCsv => "uav-stack sim --out F.csv",
            Case::LockstepBlock => "lockstep, handoff block",
            Case::LockstepPoll => "lockstep, handoff poll",
            Case::OneCoreBlock => "lockstep on one core, block",
            Case::OneCorePoll => "lockstep on one core, poll",
            Case::LockstepLean => "lockstep, poll, no MCAP log or charts",
            Case::Baseline => "--baseline's lockstep",
        }
    }

    fn key(self) -> &'static str {
        match self {
            Case::Floor => "floor",
            Case::Sim => "sim",
            Case::SimCsv => "sim_csv",
            Case::LockstepBlock => "lockstep_block",
            Case::LockstepPoll => "lockstep_poll",
            Case::OneCoreBlock => "one_core_block",
            Case::OneCorePoll => "one_core_poll",
            Case::LockstepLean => "lockstep_lean",
            Case::Baseline => "baseline_lockstep",
        }
    }

    fn lockstep(self) -> Option<Lockstep> {
        let (handoff, one_core, lean) = match self {
            Case::LockstepBlock => (Handoff::Block, false, false),
            Case::LockstepPoll => (Handoff::Poll, false, false),
            Case::OneCoreBlock => (Handoff::Block, true, false),
            Case::OneCorePoll => (Handoff::Poll, true, false),
            Case::LockstepLean => (Handoff::Poll, false, true),
            _ => return None,
        };
        Some(Lockstep {
            handoff,
            one_core,
            lean,
        })
    }
}

/// How a lockstep case differs from the configuration it flies.
#[derive(Debug, Clone, Copy)]
struct Lockstep {
    handoff: Handoff,
    /// All three processes on core 0.
    one_core: bool,
    /// No MCAP log and no charts (`[recorder] mcap`, `[report] plots` off).
    lean: bool,
}

/// One configuration flown: its name, its file, and the derived lockstep files.
struct Flown {
    name: String,
    config: Config,
    file: PathBuf,
    /// `file` is the user's scenario (a baseline build reads it too), not our defaults written.
    scenario: bool,
}

/// The times of one case: wall (s) per repetition, the lockstep flight alone (the
/// supervisor's `wall_s`, without start-up and report) and where the lockstep command's time
/// went (`summary.json` `phases_s`).
#[derive(Default, Clone)]
struct Times {
    wall_s: Vec<f64>,
    flight_s: Vec<f64>,
    phases: Vec<Phases>,
    failures: Vec<String>,
}

/// What one repetition of a case measured.
struct Measured {
    wall_s: f64,
    flight_s: Option<f64>,
    phases: Option<Phases>,
}

/// The floor: `seconds` of the closed loop stepped in this process (the envelope checked,
/// every log row made and dropped).
fn floor(config: &Config, seconds: u32) -> f64 {
    let mut sim = Simulation::new(config.sim_setup());
    let rates = config.rates();
    let last = u64::from(seconds) * u64::from(rates.physics_hz);
    let t0 = Instant::now();
    for _ in 0..=last {
        if sim.check().is_err() {
            break;
        }
        std::hint::black_box(sim.step());
    }
    t0.elapsed().as_secs_f64()
}

/// Runs `cmd`, timing it; `Err` with the status and last line of stderr unless it exits 0.
fn timed(cmd: &mut Command) -> Result<f64, String> {
    let t0 = Instant::now();
    let out = cmd
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .output()
        .map_err(|e| e.to_string())?;
    let wall = t0.elapsed().as_secs_f64();
    if out.status.success() {
        Ok(wall)
    } else {
        let err = String::from_utf8_lossy(&out.stderr);
        Err(format!(
            "{}: {}",
            out.status,
            err.lines().last().unwrap_or("")
        ))
    }
}

/// The configuration of a lockstep case, written next to the runs.
fn lockstep_config(base: &Config, case: Lockstep) -> Config {
    let mut c = base.clone();
    c.lockstep.handoff = case.handoff;
    if case.lean {
        c.set_lean_output();
    }
    if case.one_core {
        c.cores.plant = 0;
        c.cores.position = 0;
        c.cores.attitude = 0;
    }
    c
}

/// The lockstep run of `stack` (`config`: none for its own defaults) into `dir`, timed.
fn lockstep_run(
    stack: &Path,
    seconds: u32,
    config: Option<&Path>,
    dir: &Path,
) -> Result<Measured, String> {
    let mut cmd = Command::new(stack);
    cmd.args(["run", "--mode", "lockstep", "--duration"])
        .arg(seconds.to_string())
        .arg("--out")
        .arg(dir);
    if let Some(c) = config {
        cmd.arg("--config").arg(c);
    }
    let wall = timed(&mut cmd);
    // A baseline older than `phases_s` reads as all zeros: not reported.
    let summary = sb::read_summary(dir).ok();
    let _ = std::fs::remove_dir_all(dir);
    wall.map(|wall_s| Measured {
        wall_s,
        flight_s: summary.as_ref().map(|s| s.wall_s),
        phases: summary
            .map(|s| s.phases_s)
            .filter(|p| *p != Phases::default()),
    })
}

fn run_case(
    stack: &Path,
    a: &Args,
    work: &Path,
    flown: &Flown,
    case: Case,
    rep: u32,
) -> Result<Measured, String> {
    let seconds = |s: u32| s.to_string();
    let only_wall = |wall_s| Measured {
        wall_s,
        flight_s: None,
        phases: None,
    };
    match case {
        Case::Floor => Ok(only_wall(floor(&flown.config, a.sim_s))),
        Case::Baseline => {
            let base = a.baseline.as_ref().ok_or("no --baseline")?;
            let dir = work.join(format!("{}-{}-{rep}", flown.name, case.key()));
            let config = flown.scenario.then_some(flown.file.as_path());
            lockstep_run(&base.join("uav-stack"), a.lockstep_s, config, &dir)
        }
        Case::Sim | Case::SimCsv => {
            let mut cmd = Command::new(stack);
            cmd.args(["sim", "--duration", &seconds(a.sim_s), "--config"])
                .arg(&flown.file);
            let csv = work.join(format!("{}-{rep}.csv", flown.name));
            if case == Case::SimCsv {
                cmd.arg("--out").arg(&csv);
            }
            let wall = timed(&mut cmd);
            let _ = std::fs::remove_file(&csv);
            wall.map(only_wall)
        }
        _ => {
            let lockstep = case.lockstep().expect("a lockstep case");
            let file = work.join(format!("{}-{}.toml", flown.name, case.key()));
            let toml = lockstep_config(&flown.config, lockstep).to_toml();
            std::fs::write(&file, toml).map_err(|e| e.to_string())?;
            let dir = work.join(format!("{}-{}-{rep}", flown.name, case.key()));
            lockstep_run(stack, a.lockstep_s, Some(&file), &dir)
        }
    }
}

/// The cases' order in repetition `rep`: each repetition starts one case later, so that no case
/// always runs in one place of the sequence (always after the same case, or always first): a
/// fixed place would add a bias of its own to every side-by-side ratio.
fn rotated(n: usize, rep: u32) -> impl Iterator<Item = usize> {
    let first = rep as usize % n;
    (0..n).map(move |i| (first + i) % n)
}

fn median(v: &[f64]) -> Option<f64> {
    sb::median(v)
}

fn main() {
    let a = Args::parse();
    let stack = match sb::find_stack() {
        Ok(s) => s,
        Err(e) => {
            eprintln!("speed: {e}");
            std::process::exit(1);
        }
    };
    let out = a.out.join("speed");
    let work = out.join("work");
    std::fs::create_dir_all(&work).expect("the output directory");
    let default_file = work.join("default.toml");
    std::fs::write(&default_file, Config::default().to_toml()).expect("default.toml");
    let scenario_config = Config::load(Some(&a.scenario)).expect("checked while parsing");
    let flown = [
        Flown {
            name: "default".into(),
            config: Config::default(),
            file: default_file,
            scenario: false,
        },
        Flown {
            name: a
                .scenario
                .file_stem()
                .map_or("scenario".into(), |s| s.to_string_lossy().to_string()),
            config: scenario_config,
            file: a.scenario.clone(),
            scenario: true,
        },
    ];
    let load_before = sb::loadavg();
    let machine = sb::machine();
    let mut times = vec![vec![Times::default(); CASES.len()]; flown.len()];
    let started = Instant::now();
    for rep in 0..a.reps {
        eprintln!(
            "speed: repetition {} of {} (load {})",
            rep + 1,
            a.reps,
            sb::loadavg()
        );
        for (f, fl) in flown.iter().enumerate() {
            for c in rotated(CASES.len(), rep) {
                let case = &CASES[c];
                if *case == Case::Baseline && a.baseline.is_none() {
                    continue;
                }
                let t = &mut times[f][c];
                match run_case(&stack, &a, &work, fl, *case, rep) {
                    Ok(m) => {
                        t.wall_s.push(m.wall_s);
                        t.flight_s.extend(m.flight_s);
                        t.phases.extend(m.phases);
                    }
                    Err(e) => {
                        eprintln!("speed: {} {}: {e}", fl.name, case.name());
                        t.failures.push(e);
                    }
                }
            }
        }
    }
    let certify = certify_jobs(&stack, &flown[0].file, a.certify_reps);
    let load_after = sb::loadavg();
    let _ = std::fs::remove_dir_all(&work);
    let (md, mut report) = report(&a, &flown, &times, (&load_before, &load_after), &machine);
    let md = format!(
        "{md}{}\n{} repetitions in {:.0} s.\n",
        certify.0,
        a.reps,
        started.elapsed().as_secs_f64()
    );
    report["certify"] = certify.1;
    uav_bench::write_report(&out, &md, &report);
}

/// `uav-stack certify --json` of `config` with `--jobs 1` and `--jobs 2`, `reps` times each,
/// interleaved: the same work sequentially and on both cores (the two reports must be equal but
/// for their `jobs`). Returns the report's section and its JSON.
fn certify_jobs(stack: &Path, config: &Path, reps: u32) -> (String, Value) {
    if reps == 0 {
        return (String::new(), Value::Null);
    }
    let mut walls: [Vec<f64>; 2] = [Vec::new(), Vec::new()];
    let mut outputs: [Option<Value>; 2] = [None, None];
    let mut failures = Vec::new();
    for rep in 0..reps {
        for (i, jobs) in ["1", "2"].iter().enumerate() {
            eprintln!(
                "speed: certify --jobs {jobs}, repetition {} of {reps}",
                rep + 1
            );
            let t0 = Instant::now();
            let out = Command::new(stack)
                .args(["certify", "--json", "--jobs", jobs, "--config"])
                .arg(config)
                .stdin(Stdio::null())
                .output();
            let wall = t0.elapsed().as_secs_f64();
            match out {
                Ok(o) if o.status.success() => {
                    walls[i].push(wall);
                    let mut v: Value = serde_json::from_slice(&o.stdout).unwrap_or(Value::Null);
                    v["jobs"] = Value::Null;
                    outputs[i] = Some(v);
                }
                Ok(o) => failures.push(format!(
                    "--jobs {jobs}: {}: {}",
                    o.status,
                    String::from_utf8_lossy(&o.stderr)
                        .lines()
                        .last()
                        .unwrap_or("")
                )),
                Err(e) => failures.push(format!("--jobs {jobs}: {e}")),
            }
        }
    }
    let same = outputs[0].is_some() && outputs[0] == outputs[1];
    let (one, two) = (median(&walls[0]), median(&walls[1]));
    let speedup = one.zip(two).map(|(a, b)| a / b);
    let md = format!(
        "\n## certify on the default configuration\n\n\
         | what | wall (s), median of {reps} |\n\
         |---|---:|\n\
         | `certify --jobs 1` (sequential) | {} |\n\
         | `certify --jobs 2` (both cores) | {} |\n\n\
         --jobs 2 is {}× faster (goal ≥ 1.6×); the two reports are {}.{}\n",
        sb::num(one, 2),
        sb::num(two, 2),
        sb::num(speedup, 2),
        if same { "equal" } else { "NOT equal" },
        if failures.is_empty() {
            String::new()
        } else {
            format!(" Failures: {}.", failures.join("; "))
        }
    );
    let json = json!({
        "wall_s_jobs_1": walls[0],
        "wall_s_jobs_2": walls[1],
        "speedup": speedup,
        "reports_equal": same,
        "failures": failures,
    });
    (md, json)
}

/// The medians of each phase of the lockstep command, and of the rest of its wall time (the
/// supervisor's own start and exit, the removal of the run's shared memory), each repetition's
/// rest its wall time less its phases.
fn phase_medians(t: &Times) -> Option<[f64; 6]> {
    if t.phases.len() != t.wall_s.len() {
        return None; // a repetition without its phases: no rest to tell
    }
    let m = |f: &dyn Fn(&Phases, f64) -> f64| {
        let v: Vec<f64> = t
            .phases
            .iter()
            .zip(&t.wall_s)
            .map(|(p, w)| f(p, *w))
            .collect();
        median(&v)
    };
    Some([
        m(&|p, _| p.preflight)?,
        m(&|p, _| p.start)?,
        m(&|p, _| p.flight)?,
        m(&|p, _| p.stop)?,
        m(&|p, _| p.report)?,
        m(&|p, w| w - (p.preflight + p.start + p.flight + p.stop + p.report))?,
    ])
}

/// Simulated seconds of a case.
fn simulated_s(a: &Args, case: Case) -> f64 {
    f64::from(if case.lockstep().is_some() || case == Case::Baseline {
        a.lockstep_s
    } else {
        a.sim_s
    })
}

fn report(
    a: &Args,
    flown: &[Flown],
    times: &[Vec<Times>],
    (load_before, load_after): (&str, &str),
    machine: &Value,
) -> (String, Value) {
    let mut md = String::from("# Speed: × real time, side by side\n\n");
    md.push_str(&format!(
        "Load average {load_before} before, {load_after} after; nproc {}. Medians of {} \
         interleaved repetitions; the floor and `sim` fly {} s, lockstep {} s. \"Cost\" is wall \
         time per simulated second over the floor's (1.0 = the physics and laws alone).\n\n",
        machine["nproc"], a.reps, a.sim_s, a.lockstep_s
    ));
    md.push_str(&sb::machine_markdown(machine));
    let mut configs = Vec::new();
    for (f, fl) in flown.iter().enumerate() {
        md.push_str(&format!(
            "\n## {}\n\n| what | wall (s) | × real time | cost over the floor | lockstep flight alone (s) | failed |\n|---|---:|---:|---:|---:|---:|\n",
            fl.name
        ));
        let per_s = |c: usize| median(&times[f][c].wall_s).map(|w| w / simulated_s(a, CASES[c]));
        let floor_per_s = per_s(0);
        let mut cases = serde_json::Map::new();
        for (c, case) in CASES.iter().enumerate() {
            let t = &times[f][c];
            if *case == Case::Baseline && a.baseline.is_none() {
                continue;
            }
            let wall = median(&t.wall_s);
            let x_rt = wall.map(|w| simulated_s(a, *case) / w);
            let cost = per_s(c).zip(floor_per_s).map(|(p, f)| p / f);
            let flight = median(&t.flight_s);
            md.push_str(&format!(
                "| {} | {} | {} | {} | {} | {} |\n",
                case.name(),
                sb::num(wall, 3),
                sb::num(x_rt, 0),
                sb::num(cost, 2),
                sb::num(flight, 3),
                t.failures.len()
            ));
            cases.insert(
                case.key().into(),
                json!({
                    "wall_s": t.wall_s,
                    "median_wall_s": wall,
                    "x_real_time": x_rt,
                    "cost_over_floor": cost,
                    "flight_s": t.flight_s,
                    "phases_s": t.phases,
                    "failures": t.failures,
                }),
            );
        }
        md.push_str(
            "\nWhere each lockstep command's wall time went (medians, s; `summary.json` \
             `phases_s`; the rest: the supervisor's own start and exit):\n\n\
             | what | preflight | start | flight | stop | report | rest |\n\
             |---|---:|---:|---:|---:|---:|---:|\n",
        );
        for (c, case) in CASES.iter().enumerate() {
            if let Some(p) = phase_medians(&times[f][c]) {
                let cells: Vec<String> = p.iter().map(|v| sb::num(Some(*v), 3)).collect();
                md.push_str(&format!("| {} | {} |\n", case.name(), cells.join(" | ")));
            }
        }
        let x = |c: Case| {
            let i = CASES.iter().position(|k| *k == c).expect("a case");
            median(&times[f][i].wall_s).map(|w| simulated_s(a, c) / w)
        };
        let poll = x(Case::LockstepPoll);
        let of_sim = poll.zip(x(Case::Sim)).map(|(l, s)| l / s);
        let csv_cost = per_s(2).zip(floor_per_s).map(|(p, f)| p / f);
        let over_baseline = poll.zip(x(Case::Baseline)).map(|(p, b)| p / b);
        md.push_str(&format!(
            "\nGoals: lockstep (poll) {}× real time (goal ≥ 100×; {}× without the MCAP log and \
             the charts), {} of `sim`'s speed (goal ≥ 0.33), poll over block {}×; `sim --out` {}× \
             the floor (goal ≤ 1.5).{}\n",
            sb::num(poll, 0),
            sb::num(x(Case::LockstepLean), 0),
            sb::num(of_sim, 2),
            sb::num(poll.zip(x(Case::LockstepBlock)).map(|(p, b)| p / b), 2),
            sb::num(csv_cost, 2),
            if a.baseline.is_some() {
                format!(
                    " Lockstep (poll) over --baseline's: {}× as fast.",
                    sb::num(over_baseline, 2)
                )
            } else {
                String::new()
            }
        ));
        configs.push(json!({
            "name": fl.name,
            "file": fl.file.display().to_string(),
            "cases": cases,
            "lockstep_poll_of_sim_speed": of_sim,
            "lockstep_poll_over_baseline": over_baseline,
            "sim_csv_over_floor": csv_cost,
        }));
    }
    let report = json!({
        "reps": a.reps,
        "sim_s": a.sim_s,
        "lockstep_s": a.lockstep_s,
        "loadavg_before": load_before,
        "loadavg_after": load_after,
        "machine": machine,
        "configs": configs,
    });
    (md, report)
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::CommandFactory;

    #[test]
    fn the_command_line_is_well_formed() {
        Args::command().debug_assert();
    }

    #[test]
    fn each_repetition_runs_every_case_once_starting_one_later() {
        let orders: Vec<Vec<usize>> = (0..4).map(|r| rotated(3, r).collect()).collect();
        assert_eq!(
            orders,
            [vec![0, 1, 2], vec![1, 2, 0], vec![2, 0, 1], vec![0, 1, 2]]
        );
    }

    #[test]
    fn a_lockstep_case_sets_the_handoff_the_cores_and_the_files_only() {
        let d = Config::default();
        let c = lockstep_config(&d, Case::OneCoreBlock.lockstep().unwrap());
        assert_eq!(c.lockstep.handoff, Handoff::Block);
        assert_eq!(
            (c.cores.plant, c.cores.position, c.cores.attitude),
            (0, 0, 0)
        );
        assert_eq!(Config::from_toml(&c.to_toml()).unwrap(), c);
        let p = lockstep_config(&d, Case::LockstepPoll.lockstep().unwrap());
        assert_eq!(p, d);
        let mut lean = lockstep_config(&d, Case::LockstepLean.lockstep().unwrap());
        assert!(!lean.recorder.mcap && !lean.report.plots);
        (lean.recorder.mcap, lean.report.plots) = (true, true);
        assert_eq!(lean, d, "lean changes the files only");
    }
}
