//! `uav-stack certify`: a timing-aware stability certificate for one configuration. It ties the
//! paper's `eps*`, the continuous hover linearisation, the sampled-data loop at the configured
//! rates with the delays of a run (p50, p99.9 and max), a jitter simulation that draws every
//! command's delay from the run's own histograms, two empirical boundaries of the
//! single-process simulation and a few lockstep runs of the real stack into one table, one plot
//! and one verdict with its scope.
//!
//! Definitions (also printed with the report, [`report::DEFINITIONS`]):
//! * **sampled window**: the `eps` interval in which the sampled-data hover linearisation
//!   (`uav_math::sampled`) is stable with the delays;
//! * **delay margin** of a loop: the extra delay it tolerates on top of the delay used, the
//!   other loop's delay fixed, before the sampled loop is unstable at the configured `eps`;
//! * **stale-setpoint hold**: the position loop dies right after one of its samples during the
//!   first 5 s of the configured flight (linear model, p99.9 delays); the time until the
//!   position differs from the healthy flight's by 5 cm, worst case over the deaths. Compared
//!   with the failsafe timeout (`attitude.setpoint_timeout_ms`);
//! * the empirical boundaries ([`sweeps`]), the jitter runs ([`jitter_runs`]), the lockstep
//!   points ([`stack_points`]): each module says its test.
//!
//! The independent parts run side by side on `--jobs` threads (default: the machine's cores);
//! every part is deterministic, so the result does not depend on the number of threads.

mod delays;
mod jitter_runs;
mod report;
mod stack_points;
mod sweeps;

use std::path::PathBuf;

use uav_config::Config;
use uav_math::analysis::Section6;
use uav_math::sampled::{LinearState, Loop, SampledModel, Timing, Window, WindowSearch};
use uav_runtime::parallel;

use crate::error::CommandError;

pub use delays::{
    ATTITUDE_DELAY_METRIC, Delays, Level, LoopDelays, Origin, POSITION_DELAY_METRIC,
    delay_histogram_file,
};
pub use jitter_runs::{JitterRun, Judge};
pub use report::{Check, Verdict, VerdictLevel, plot, to_json, to_text, verdict};
pub use stack_points::StackPoint;
pub use sweeps::Settle;

/// Flags of `uav-stack certify`.
#[derive(clap::Args, Debug, Clone, Default)]
pub struct CertifyArgs {
    /// TOML configuration; every key has a default.
    #[arg(long, value_name = "F")]
    pub config: Option<PathBuf>,
    /// Run directory whose latency histograms give the delays (plant.plant.end_to_end_imu.hlog,
    /// position.position.input_age_camera.hlog).
    #[arg(long, value_name = "DIR")]
    pub run: Option<PathBuf>,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
    /// Write the eps plot (.png or .svg).
    #[arg(long, value_name = "F.png|F.svg")]
    pub plot: Option<PathBuf>,
    /// Skip the lockstep runs of the real stack.
    #[arg(long)]
    pub no_stack: bool,
    /// Attitude-loop delay (IMU sample to command applied), ms, constant; default: --run's
    /// end_to_end_imu histogram, else the loop's phase_us plus one physics step.
    #[arg(long, value_name = "MS")]
    pub attitude_delay_ms: Option<f64>,
    /// Position-loop delay (camera sample to setpoint published), ms, constant; default: --run's
    /// input_age_camera histogram, else the loop's phase_us plus one physics step.
    #[arg(long, value_name = "MS")]
    pub position_delay_ms: Option<f64>,
    /// Failsafe timeout of a stale setpoint (default attitude.setpoint_timeout_ms).
    #[arg(long, value_name = "MS")]
    pub failsafe_timeout_ms: Option<f64>,
    /// Simulated seconds per point of the empirical sweeps (and of each jitter run).
    #[arg(long, value_name = "S", default_value_t = 120.0)]
    pub sweep_duration: f64,
    /// Settle test: the band the position error must stay below, mm.
    #[arg(long, value_name = "MM", default_value_t = 1.0)]
    pub settle_band_mm: f64,
    /// Settle test: over the last this many seconds of the sweep duration.
    #[arg(long, value_name = "S", default_value_t = 10.0)]
    pub settle_window_s: f64,
    /// Seeded jitter runs drawing from the whole distributions (plus one burst run when the
    /// run recorded two intervals or more); one run when both delays are constant.
    #[arg(long, value_name = "N", default_value_t = 8)]
    pub jitter_runs: u32,
    /// Seed of the first jitter run (the others count up from it).
    #[arg(long, value_name = "N", default_value_t = 1)]
    pub seed: u64,
    /// With a scenario: a jitter run converges if it stays within this distance of the same
    /// flight without delays, m.
    #[arg(long, value_name = "M", default_value_t = 0.05)]
    pub scenario_bound_m: f64,
    /// Simulated seconds per lockstep run of the stack.
    #[arg(long, value_name = "S", default_value_t = 10.0)]
    pub stack_duration: f64,
    /// Threads for the independent parts (default: the machine's cores).
    #[arg(long, value_name = "N")]
    pub jobs: Option<usize>,
}

impl CertifyArgs {
    /// Every flag against its rule.
    fn check(&self) -> Result<(), CommandError> {
        let positive = |flag: &str, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(CommandError::Failed(format!(
                    "{flag} {v}: must be a finite number > 0"
                )))
            }
        };
        positive("--sweep-duration", self.sweep_duration)?;
        positive("--stack-duration", self.stack_duration)?;
        positive("--settle-band-mm", self.settle_band_mm)?;
        positive("--settle-window-s", self.settle_window_s)?;
        positive("--scenario-bound-m", self.scenario_bound_m)?;
        if let Some(ms) = self.failsafe_timeout_ms {
            positive("--failsafe-timeout-ms", ms)?;
        }
        if self.jitter_runs == 0 {
            return Err(CommandError::Failed(
                "--jitter-runs 0: must be at least 1".into(),
            ));
        }
        if self.jobs == Some(0) {
            return Err(CommandError::Failed("--jobs 0: must be at least 1".into()));
        }
        Ok(())
    }

    fn settle(&self) -> Settle {
        Settle {
            band_m: self.settle_band_mm * 1e-3,
            window_s: self.settle_window_s,
            duration_s: self.sweep_duration,
        }
    }
}

/// The sampled loop at one delay level.
#[derive(Debug, Clone)]
pub struct LevelWindow {
    pub level: Level,
    pub attitude_delay_ms: f64,
    pub position_delay_ms: f64,
    pub window: Option<Window>,
    pub inside: bool,
    /// `(attitude, position)`, ms; `None`: beyond the search's cap ([`margin_caps_s`]);
    /// `Some(0.0)` when unstable already.
    pub margin_ms: (Option<f64>, Option<f64>),
}

/// Everything the report shows.
#[derive(Debug, Clone)]
pub struct Certificate {
    pub eps: f64,
    pub eps_star: f64,
    pub eps_star_corrected: f64,
    pub continuous_boundary_eps: Option<f64>,
    pub timing: Timing,
    pub physics_hz: u32,
    pub delays: Delays,
    /// At p50, p99.9 and max.
    pub levels: Vec<LevelWindow>,
    pub sampled_window_no_delay: Option<Window>,
    pub stale_hold_ms: f64,
    pub stale_hold_capped: bool,
    pub failsafe_timeout_ms: f64,
    /// `(lower end, empirical_boundary_eps)` of the converging window.
    pub empirical: (Option<f64>, Option<f64>),
    pub settle_boundary: Option<f64>,
    pub settle: Settle,
    /// `false` when the sweep duration is not longer than the settle window.
    pub settle_computed: bool,
    pub sweep_duration_s: f64,
    pub judge: Judge,
    /// The configuration has a scenario (mission, wind, noise, limits, ground).
    pub scenario: bool,
    pub jitter: Vec<JitterRun>,
    pub stack: Vec<StackPoint>,
    pub stack_duration_s: f64,
    pub jobs: usize,
}

impl Certificate {
    pub fn level(&self, level: Level) -> &LevelWindow {
        self.levels.iter().find(|l| l.level == level).unwrap()
    }
}

pub(crate) const STALE_BOUND_M: f64 = 0.05;
const STALE_SCAN_S: f64 = 5.0;
const STALE_HORIZON_S: f64 = 10.0;
/// The delay-margin search's cap (position, attitude), s.
pub const MAX_EXTRA_DELAY_S: (f64, f64) = (2.0, 0.5);

fn timing_of(config: &Config) -> Timing {
    Timing {
        camera_hz: config.plant.camera_hz,
        imu_hz: config.plant.imu_hz,
        position_hz: config.position.rate_hz,
        attitude_hz: config.attitude.rate_hz,
        position_delay_s: 0.0,
        attitude_delay_s: 0.0,
    }
}

fn model_of(config: &Config) -> SampledModel {
    SampledModel {
        position: config.position_gains(),
        attitude: config.attitude_gains(),
        gravity_m_s2: config.vehicle.gravity_m_s2,
    }
}

fn search_at(eps: f64) -> WindowSearch {
    WindowSearch {
        prefer: Some(eps),
        ..WindowSearch::default()
    }
}

/// The delay-margin search's cap in periods of the loop: each period of delay is a slot of the
/// sampled model's state, and at 5 kHz the seconds of [`MAX_EXTRA_DELAY_S`] would be thousands
/// of slots (minutes of eigenvalues before every run).
pub const MAX_EXTRA_DELAY_PERIODS: f64 = 40.0;

/// The delay-margin search's cap of each loop, s: `(attitude, position)`.
pub fn margin_caps_s(timing: &Timing) -> (f64, f64) {
    let periods = |hz: u32| MAX_EXTRA_DELAY_PERIODS / f64::from(hz);
    (
        MAX_EXTRA_DELAY_S.1.min(periods(timing.attitude_hz)),
        MAX_EXTRA_DELAY_S.0.min(periods(timing.position_hz)),
    )
}

/// The delay margin of `which` loop at `eps`, ms; `None` beyond its cap ([`margin_caps_s`]).
fn margin_ms(model: &SampledModel, eps: f64, timing: &Timing, which: Loop) -> Option<f64> {
    let (attitude_cap, position_cap) = margin_caps_s(timing);
    let cap = match which {
        Loop::Attitude => attitude_cap,
        Loop::Position => position_cap,
    };
    model
        .delay_margin_s(eps, timing, which, cap)
        .map(|s| s * 1e3)
}

/// Each loop's delay margin at `eps`, ms: `(attitude, position)`; `None` beyond its cap.
fn margins_ms(model: &SampledModel, eps: f64, timing: &Timing) -> (Option<f64>, Option<f64>) {
    (
        margin_ms(model, eps, timing, Loop::Attitude),
        margin_ms(model, eps, timing, Loop::Position),
    )
}

/// The cheap check of a configuration before it flies: is its `eps` inside the stability
/// window of the sampled loop at the configured rates, with the default delays, and how much
/// delay each loop tolerates there? (No sweep, no simulation: a few hundred monodromy matrices,
/// well under a second.)
#[derive(Debug, Clone)]
pub struct Preflight {
    pub eps: f64,
    pub window: Option<Window>,
    pub inside: bool,
    pub attitude_delay_ms: f64,
    pub position_delay_ms: f64,
    /// The largest delay each loop tolerates at `eps` (the default delay plus its margin), ms;
    /// `None` beyond the margin search's cap.
    pub attitude_tolerated_ms: Option<f64>,
    pub position_tolerated_ms: Option<f64>,
    /// The margin search's caps ([`margin_caps_s`]), ms.
    pub attitude_margin_cap_ms: f64,
    pub position_margin_cap_ms: f64,
}

pub fn preflight(config: &Config) -> Preflight {
    let d = Delays::configured_defaults(config);
    let model = model_of(config);
    let timing = timing_of(config).with_delays(d.position.p50_ms / 1e3, d.attitude.p50_ms / 1e3);
    let eps = config.attitude.eps;
    // Four independent searches, side by side (the position margin is the longest: its
    // sampled model carries the most delay slots).
    enum Part {
        Margin(Loop),
        Window,
        Inside,
    }
    enum Found {
        Margin(Loop, Option<f64>),
        Window(Option<Window>),
        Inside(bool),
    }
    let parts = [
        Part::Margin(Loop::Position),
        Part::Window,
        Part::Margin(Loop::Attitude),
        Part::Inside,
    ];
    let found = parallel::map(&parts, parallel::cores(), |part| match part {
        Part::Margin(which) => Found::Margin(*which, margin_ms(&model, eps, &timing, *which)),
        Part::Window => Found::Window(model.window(&timing, &search_at(eps))),
        Part::Inside => Found::Inside(model.stable(eps, &timing)),
    });
    let (mut att, mut pos, mut window, mut inside) = (None, None, None, false);
    for f in found {
        match f {
            Found::Margin(Loop::Attitude, m) => att = m,
            Found::Margin(Loop::Position, m) => pos = m,
            Found::Window(w) => window = w,
            Found::Inside(i) => inside = i,
        }
    }
    Preflight {
        eps,
        window,
        inside,
        attitude_delay_ms: d.attitude.p50_ms,
        position_delay_ms: d.position.p50_ms,
        attitude_tolerated_ms: att.map(|m| d.attitude.p50_ms + m),
        position_tolerated_ms: pos.map(|m| d.position.p50_ms + m),
        attitude_margin_cap_ms: margin_caps_s(&timing).0 * 1e3,
        position_margin_cap_ms: margin_caps_s(&timing).1 * 1e3,
    }
}

impl Preflight {
    /// The warning to print before the flight, if `eps` is outside the window.
    pub fn warning(&self) -> Option<String> {
        if self.inside {
            return None;
        }
        let window = match &self.window {
            Some(w) => format!("[{:.4e}, {:.4e}]", w.lo, w.hi),
            None => "empty".into(),
        };
        Some(format!(
            "warning: attitude.eps = {} is outside the stability window {window} of the sampled \
             loop at the configured rates (delays {:.3} ms attitude, {:.3} ms position): \
             expect this flight not to converge (`uav-stack certify` for the full check)",
            self.eps, self.attitude_delay_ms, self.position_delay_ms
        ))
    }
}

/// The independent parts, longest first.
enum Job {
    UpperBoundary(f64),
    SettleBoundary(f64),
    Stack(f64, bool),
    Jitter(usize),
    LowerEnd(f64),
    Stale,
}

enum Outcome {
    Edge(Option<f64>),
    Stack(Result<StackPoint, CommandError>),
    Jitter(JitterRun),
    Stale(f64, bool),
}

pub fn certify(config: &Config, args: &CertifyArgs) -> Result<Certificate, CommandError> {
    args.check()?;
    let jobs = args.jobs.unwrap_or_else(parallel::cores);
    let eps = config.attitude.eps;
    let s6 = Section6::compute(
        &config.vehicle(),
        &config.position_gains(),
        &config.attitude_gains(),
        &config.analysis_params(),
    )
    .ok_or_else(|| CommandError::Failed("the Lyapunov equation (21) has no solution".into()))?;
    let delays = Delays::resolve(
        config,
        args.run.as_deref(),
        args.attitude_delay_ms,
        args.position_delay_ms,
    )?;
    let model = model_of(config);
    let timing_at = |level: Level| {
        let (att, pos) = delays.at(level);
        timing_of(config).with_delays(pos / 1e3, att / 1e3)
    };
    let settle = args.settle();
    // The configured flight (for the jitter runs) and the paper's (for the boundaries and the
    // stale hold).
    let setup = config.sim_setup();
    let paper = sweeps::paper_setup(config);

    // First the windows (and whether the sweeps can start at eps), side by side.
    enum First {
        Level(Level),
        NoDelay,
        Converges,
        Settles,
    }
    enum FirstOut {
        Level(LevelWindow),
        NoDelay(Option<Window>),
        Converges(bool),
        Settles(bool),
    }
    // With constant delays the three levels are one delay: computed once.
    let mut first: Vec<First> = vec![First::Converges, First::Settles, First::NoDelay];
    if delays.constant() {
        first.push(First::Level(Level::P99_9));
    } else {
        first.extend(Level::ALL.map(First::Level));
    }
    let mut levels = Vec::new();
    let (mut no_delay, mut starts_converging, mut starts_settling) = (None, false, false);
    for out in parallel::map(&first, jobs, |job| match job {
        First::Level(level) => {
            let timing = timing_at(*level);
            let (attitude_delay_ms, position_delay_ms) = delays.at(*level);
            let inside = model.stable(eps, &timing);
            FirstOut::Level(LevelWindow {
                level: *level,
                attitude_delay_ms,
                position_delay_ms,
                window: model.window(&timing, &search_at(eps)),
                inside,
                margin_ms: if inside {
                    margins_ms(&model, eps, &timing)
                } else {
                    (Some(0.0), Some(0.0))
                },
            })
        }
        First::NoDelay => FirstOut::NoDelay(model.window(&timing_of(config), &search_at(eps))),
        First::Converges => {
            FirstOut::Converges(sweeps::converges(&paper, eps, args.sweep_duration))
        }
        First::Settles => FirstOut::Settles(sweeps::settles(&paper, eps, &settle)),
    }) {
        match out {
            FirstOut::Level(l) => levels.push(l),
            FirstOut::NoDelay(w) => no_delay = w,
            FirstOut::Converges(y) => starts_converging = y,
            FirstOut::Settles(y) => starts_settling = y,
        }
    }
    if delays.constant() {
        let one = levels[0].clone();
        levels = Level::ALL
            .map(|level| LevelWindow {
                level,
                ..one.clone()
            })
            .to_vec();
    }

    // Then every other part.
    let middle = no_delay.map(|w| (w.lo * w.hi).sqrt());
    let converging_start = if starts_converging { Some(eps) } else { middle };
    // The settle boundary needs a flight longer than its window.
    let settle_computed = settle.window_s < settle.duration_s;
    let settling_start = if !settle_computed {
        None
    } else if starts_settling {
        Some(eps)
    } else {
        middle.filter(|&m| sweeps::settles(&paper, m, &settle))
    };
    let judge = if setup.scenario == Default::default() {
        Judge::Paper(settle)
    } else {
        Judge::Scenario {
            bound_m: args.scenario_bound_m,
            duration_s: args.sweep_duration,
        }
    };
    let plans = jitter_runs::plan(
        &delays,
        config.plant.physics_hz,
        args.jitter_runs,
        args.seed,
    );
    let mut second = Vec::new();
    if let Some(start) = converging_start {
        second.push(Job::UpperBoundary(start));
    }
    if let Some(start) = settling_start {
        second.push(Job::SettleBoundary(start));
    }
    if !args.no_stack {
        let mut points = vec![eps];
        if let Some(w) = no_delay {
            points.insert(0, 0.5 * w.lo);
            points.push(0.5 * w.hi);
        }
        for p in points {
            second.push(Job::Stack(p, no_delay.is_some_and(|w| w.contains(p))));
        }
    }
    second.extend((0..plans.len()).map(Job::Jitter));
    if let Some(start) = converging_start {
        second.push(Job::LowerEnd(start));
    }
    second.push(Job::Stale);
    let p99_9 = timing_at(Level::P99_9);
    let stale_inside = model.stable(eps, &p99_9);
    let init = paper.initial;
    let outcomes = parallel::map(&second, jobs, |job| match job {
        Job::UpperBoundary(start) => Outcome::Edge(sweeps::converging_boundary(
            &paper,
            *start,
            args.sweep_duration,
        )),
        Job::SettleBoundary(start) => {
            Outcome::Edge(sweeps::settle_boundary(&paper, *start, &settle))
        }
        Job::LowerEnd(start) => Outcome::Edge(sweeps::converging_lower_end(
            &paper,
            *start,
            args.sweep_duration,
        )),
        Job::Stack(p, inside) => Outcome::Stack(stack_points::point(
            config,
            *p,
            args.stack_duration,
            *inside,
        )),
        Job::Jitter(i) => {
            let mut s = setup.clone();
            s.attitude.eps = eps;
            Outcome::Jitter(jitter_runs::fly(&s, &plans[*i], &judge))
        }
        Job::Stale => {
            if !stale_inside {
                return Outcome::Stale(0.0, false);
            }
            let (angle, axis) = uav_math::so3::angle_axis(&init.r);
            let theta = axis * angle;
            let x0 = LinearState {
                xi: init.pos_m.into(),
                v: init.vel_m_s.into(),
                theta: theta.into(),
                omega: init.omega_rad_s.into(),
            };
            let hold = model.stale_setpoint_hold(
                eps,
                &p99_9,
                &x0,
                STALE_SCAN_S,
                STALE_BOUND_M,
                STALE_HORIZON_S,
            );
            Outcome::Stale(hold.hold_s * 1e3, hold.death_s.is_none())
        }
    });
    let (mut upper, mut settle_boundary, mut lower) = (None, None, None);
    let (mut stack, mut jitter) = (Vec::new(), Vec::new());
    let (mut stale_hold_ms, mut stale_hold_capped) = (0.0, false);
    for (job, out) in second.iter().zip(outcomes) {
        match (job, out) {
            (Job::UpperBoundary(_), Outcome::Edge(e)) => upper = e,
            (Job::SettleBoundary(_), Outcome::Edge(e)) => settle_boundary = e,
            (Job::LowerEnd(_), Outcome::Edge(e)) => lower = e,
            (Job::Stack(..), Outcome::Stack(p)) => stack.push(p?),
            (Job::Jitter(_), Outcome::Jitter(r)) => jitter.push(r),
            (Job::Stale, Outcome::Stale(ms, capped)) => {
                (stale_hold_ms, stale_hold_capped) = (ms, capped)
            }
            _ => unreachable!("each job has its outcome"),
        }
    }
    Ok(Certificate {
        eps,
        eps_star: s6.printed.eps_star,
        eps_star_corrected: s6.corrected.eps_star,
        continuous_boundary_eps: s6.linear_stability_boundary_eps,
        timing: p99_9,
        physics_hz: config.plant.physics_hz,
        scenario: !matches!(judge, Judge::Paper(_)),
        delays,
        levels,
        sampled_window_no_delay: no_delay,
        stale_hold_ms,
        stale_hold_capped,
        failsafe_timeout_ms: args
            .failsafe_timeout_ms
            .unwrap_or(config.attitude.setpoint_timeout_ms),
        empirical: (lower, upper),
        settle_boundary,
        settle,
        settle_computed,
        sweep_duration_s: args.sweep_duration,
        judge,
        jitter,
        stack,
        stack_duration_s: args.stack_duration,
        jobs,
    })
}

/// `uav-stack certify`: the report as text or JSON (and the plot).
pub fn run(args: &CertifyArgs) -> Result<String, CommandError> {
    let config = Config::load(args.config.as_deref())?;
    let c = certify(&config, args)?;
    if let Some(p) = &args.plot {
        plot(&c, p)?;
    }
    Ok(if args.json {
        format!("{:#}\n", to_json(&c))
    } else {
        to_text(&c)
    })
}
