//! The empirical boundaries: bisections on `eps` with the nonlinear single-process simulation of
//! the paper's flight ([`paper_setup`]: no mission, wind, noise or limits) at the configured
//! rates, no delay.
//!
//! * **converges** (asymptotic): over the flight, the peak position error of the last quarter is
//!   below that of the third quarter (the error envelope decays), and the flight never leaves
//!   the sane envelope (`uav_math::envelope`);
//! * **settles**: the position error stays below a band (1 mm) over the last seconds (10 s) of
//!   the flight (120 s), and the flight never leaves the sane envelope.

use uav_config::Config;
use uav_math::sim::{SimSetup, Simulation};

/// The paper's flight of a configuration: its vehicle, gains and rates without its scenario;
/// with a scenario, from the default configuration's start (a scenario's flight may start at
/// its set point, with no error to decay).
pub fn paper_setup(config: &Config) -> SimSetup {
    let mut s = config.sim_setup();
    if s.scenario != Default::default() {
        s.scenario = Default::default();
        s.initial = Config::default().initial_state();
    }
    s
}

fn at_eps(setup: &SimSetup, eps: f64) -> SimSetup {
    let mut s = setup.clone();
    s.attitude.eps = eps;
    s
}

/// The settle test's parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Settle {
    pub band_m: f64,
    pub window_s: f64,
    pub duration_s: f64,
}

/// The peaks of the position error over the third and the last quarter of a flight of
/// `duration_s` and over its last `window_s`: the envelope test ("the last quarter's peak below
/// the third's", [`ErrorPeaks::decays`]) and the settle test of every certify flight, the
/// sweeps', the jitter runs' and the lockstep points', in one place.
pub struct ErrorPeaks {
    duration_s: f64,
    window_from_s: f64,
    third: f64,
    last: f64,
    window: f64,
}

impl ErrorPeaks {
    pub fn new(duration_s: f64, window_s: f64) -> Self {
        Self {
            duration_s,
            window_from_s: (duration_s - window_s).max(0.0),
            third: f64::NAN,
            last: f64::NAN,
            window: f64::NAN,
        }
    }

    /// The error `error_m` at time `t_s` of the flight.
    pub fn add(&mut self, t_s: f64, error_m: f64) {
        if t_s >= 0.75 * self.duration_s {
            self.last = self.last.max(error_m);
        } else if t_s >= 0.5 * self.duration_s {
            self.third = self.third.max(error_m);
        }
        if t_s >= self.window_from_s {
            self.window = self.window.max(error_m);
        }
    }

    /// The error envelope decays: the last quarter's peak below the third's (false if either
    /// quarter saw no error).
    pub fn decays(&self) -> bool {
        self.last < self.third
    }

    /// The peak over the last `window_s` (NaN if none was seen).
    pub fn window_peak(&self) -> f64 {
        self.window
    }
}

/// The error peaks of a flight of `setup` for `duration_s`; `None` if it left the sane
/// envelope.
fn fly(setup: &SimSetup, duration_s: f64, window_s: f64) -> Option<ErrorPeaks> {
    let ticks = (duration_s * f64::from(setup.rates.physics_hz)) as u64;
    let mut sim = Simulation::new(setup.clone());
    let mut peaks = ErrorPeaks::new(duration_s, window_s);
    for k in 0..ticks {
        sim.step();
        sim.check().ok()?;
        peaks.add(setup.rates.tick_time_s(k), sim.state().pos_m.norm());
    }
    Some(peaks)
}

/// `eps` converges (see the module docs).
pub fn converges(setup: &SimSetup, eps: f64, duration_s: f64) -> bool {
    fly(&at_eps(setup, eps), duration_s, 0.0).is_some_and(|p| p.decays())
}

/// `eps` settles (see the module docs).
pub fn settles(setup: &SimSetup, eps: f64, settle: &Settle) -> bool {
    fly(&at_eps(setup, eps), settle.duration_s, settle.window_s)
        .is_some_and(|p| p.window_peak() < settle.band_m)
}

/// Bisection precision of the boundaries (relative).
const PRECISION: f64 = 0.005;
/// The lower end is an instability of the fast attitude loop, plain within 30 s; the upper end
/// is a slow oscillation of the position loop and needs the whole duration.
const LOWER_SWEEP_S: f64 = 30.0;

/// One end of the set where `ok` holds, from `start` (which must satisfy it): grow (shrink)
/// `eps` by `factor` until `ok` fails, then bisect to 0.5 %; `None` past `limit`.
pub fn edge(ok: impl Fn(f64) -> bool, start: f64, factor: f64, limit: f64) -> Option<f64> {
    let (mut good, mut bad) = (start, start * factor);
    while ok(bad) {
        good = bad;
        bad *= factor;
        if (factor > 1.0 && bad > limit) || (factor < 1.0 && bad < limit) {
            return None;
        }
    }
    while (bad / good - 1.0).abs() > PRECISION {
        let mid = (good * bad).sqrt();
        if ok(mid) {
            good = mid;
        } else {
            bad = mid;
        }
    }
    Some(good)
}

/// The lower end of the empirical (converging) window from a converging `start`.
pub fn converging_lower_end(setup: &SimSetup, start: f64, duration_s: f64) -> Option<f64> {
    let d = duration_s.min(LOWER_SWEEP_S);
    edge(|e| converges(setup, e, d), start, 0.5, 1e-6)
}

/// `empirical_boundary_eps`: the upper end of the converging window from a converging `start`.
pub fn converging_boundary(setup: &SimSetup, start: f64, duration_s: f64) -> Option<f64> {
    edge(|e| converges(setup, e, duration_s), start, 2.0, 1e2)
}

/// `empirical_settle_boundary_eps`: the largest `eps` that settles, from a settling `start`.
pub fn settle_boundary(setup: &SimSetup, start: f64, settle: &Settle) -> Option<f64> {
    edge(|e| settles(setup, e, settle), start, 2.0, 1e2)
}
