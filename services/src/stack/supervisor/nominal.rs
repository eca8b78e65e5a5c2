//! A real-time flight against its nominal: the same configuration flown by `uav-stack sim`
//! (deterministic; the lockstep stack equals it to the last bit), compared with `truth.csv`
//! row by row at the same physics tick. What timing alone costs (the baseline) and what a fault
//! costs are deviations from the nominal, never distances from a fixed point: the set point
//! may move, and the nominal flies it too.
//!
//! Conventions as everywhere: `R` maps body to inertial, e3 points down, thrust is `-T R e3`.

use nalgebra::Vector3;
use uav_config::Config;
use uav_math::sim::{SimRow, Simulation};
use uav_report::run_files::TruthRow;

/// The narrowest rejoin band: a fault is over once the flight is back within this of the
/// nominal, however small the baseline. Five times the timing noise of the default flight
/// (its baseline is about 1 mm here), and under what a fault costs it (a position-loop kill in
/// hover, about 6 mm): a band of 5 cm, the old recovery band, would call every such fault
/// rejoined at once.
pub const REJOIN_BAND_MIN_M: f64 = 0.005;
/// The rejoin band is at least this many baselines wide, so that timing noise alone never
/// reads as "not rejoined" where timing costs more (wind, manoeuvres).
pub const REJOIN_BAND_BASELINES: f64 = 2.0;

/// Where the vehicle is and where its thrust axis points at one physics tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    pub tick: u64,
    /// Simulated time of `tick`.
    pub t_s: f64,
    /// Inertial frame, e3 down.
    pub pos_m: Vector3<f64>,
    /// `R e3`: the body axis thrust acts along.
    pub thrust_axis: Vector3<f64>,
}

impl Pose {
    pub fn of_truth(r: &TruthRow) -> Pose {
        Pose {
            tick: r.tick,
            t_s: r.t_s,
            pos_m: Vector3::from(r.pos_m),
            // The third column of R (row-major r13, r23, r33).
            thrust_axis: Vector3::new(r.r[2], r.r[5], r.r[8]),
        }
    }

    pub fn of_sim(r: &SimRow) -> Pose {
        Pose {
            tick: r.tick,
            t_s: r.t_s,
            pos_m: r.state.pos_m,
            thrust_axis: r.state.r.column(2).into_owned(),
        }
    }
}

/// A run's nominal, flown while the run is prepared and finished after it: it flies ahead
/// while the preflight check runs (so that the report waits less for it after the flight),
/// and goes on from there to wherever the run ended. How far it got ahead changes nothing:
/// each pose depends only on the ticks before it.
pub struct Nominal {
    sim: Simulation,
    rows: Vec<SimRow>,
    /// It left the sane envelope or crashed: no pose after the last one.
    over: bool,
    poses: Vec<Pose>,
}

impl Nominal {
    pub fn new(config: &Config) -> Nominal {
        Nominal {
            sim: Simulation::new(config.sim_setup()),
            rows: Vec::new(),
            over: false,
            poses: Vec::new(),
        }
    }

    /// Flies on toward `last_tick` while `go_on()` says so (asked at every log row).
    pub fn fly_ahead(&mut self, last_tick: u64, go_on: impl Fn() -> bool) {
        if self.over {
            return;
        }
        let ended = self.sim.run_to(last_tick, &mut self.rows, go_on);
        self.over = ended.is_err() || self.sim.crashed().is_some();
        self.poses
            .extend(self.rows.drain(..).map(|r| Pose::of_sim(&r)));
    }

    /// The nominal as far as the run went: `uav-stack sim`'s flight to `last_tick`, one pose
    /// per log row (at `plant.truth_hz`, the ticks of `truth.csv`); it ends earlier if the
    /// nominal itself leaves the sane envelope.
    pub fn up_to(&mut self, last_tick: u64) -> &[Pose] {
        self.fly_ahead(last_tick, || true);
        let n = self.poses.partition_point(|p| p.tick <= last_tick);
        &self.poses[..n]
    }
}

/// How far one pose is from the nominal pose of the same tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Deviation {
    /// `|xi_run - xi_nominal|`.
    pub pos_m: f64,
    /// The angle between the two thrust axes `R e3`.
    pub tilt_deg: f64,
}

impl Deviation {
    pub fn between(run: &Pose, nominal: &Pose) -> Deviation {
        let (a, b) = (run.thrust_axis, nominal.thrust_axis);
        Deviation {
            pos_m: (run.pos_m - nominal.pos_m).norm(),
            // atan2 of sine and cosine: exact near 0, where acos of the dot product is not.
            tilt_deg: a.cross(&b).norm().atan2(a.dot(&b)).to_degrees(),
        }
    }
}

/// Each run pose's deviation from the nominal pose of its tick; `None` where the nominal has
/// no row at that tick (it ended first). `nominal` is sorted by tick; `run` may have gaps and
/// repeated ticks (a restarted plant).
pub fn deviations(run: &[Pose], nominal: &[Pose]) -> Vec<Option<Deviation>> {
    run.iter()
        .map(|p| {
            nominal
                .binary_search_by_key(&p.tick, |n| n.tick)
                .ok()
                .map(|i| Deviation::between(p, &nominal[i]))
        })
        .collect()
}

/// The largest position deviation among `dev` (the rows that have one); `None` if none has.
pub fn max_deviation_m(dev: &[Option<Deviation>]) -> Option<f64> {
    dev.iter().flatten().map(|d| d.pos_m).reduce(f64::max)
}

/// The largest tilt deviation among `dev` (the rows that have one); `None` if none has.
pub fn max_tilt_deviation_deg(dev: &[Option<Deviation>]) -> Option<f64> {
    dev.iter().flatten().map(|d| d.tilt_deg).reduce(f64::max)
}

/// The band a fault's flight must be back in to have rejoined the nominal:
/// `max(REJOIN_BAND_MIN_M, REJOIN_BAND_BASELINES x baseline)`.
pub fn rejoin_band_m(baseline_m: Option<f64>) -> f64 {
    REJOIN_BAND_MIN_M.max(REJOIN_BAND_BASELINES * baseline_m.unwrap_or(0.0))
}

/// What a stretch of the flight (a fault's window) cost against the nominal.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WindowCost {
    pub max_deviation_m: Option<f64>,
    pub max_tilt_deviation_deg: Option<f64>,
    /// Simulated time from the window's first row until the position deviation is within
    /// `band_m` for the rest of the window: 0 if it never left, `None` if it is outside at the
    /// last row that has a nominal (or no row has).
    pub rejoin_s: Option<f64>,
}

/// The cost of the window `run[i]`, `dev[i]` (the same rows; `run[0]` is the kill's row).
pub fn window_cost(run: &[Pose], dev: &[Option<Deviation>], band_m: f64) -> WindowCost {
    let compared: Vec<(f64, Deviation)> = run
        .iter()
        .zip(dev)
        .filter_map(|(p, d)| d.map(|d| (p.t_s, d)))
        .collect();
    let t_kill = run.first().map_or(0.0, |p| p.t_s);
    let last_out = compared.iter().rposition(|(_, d)| d.pos_m > band_m);
    let rejoin_s = match last_out {
        None if compared.is_empty() => None,
        None => Some(0.0),
        Some(j) => compared.get(j + 1).map(|(t, _)| t - t_kill),
    };
    WindowCost {
        max_deviation_m: compared.iter().map(|(_, d)| d.pos_m).reduce(f64::max),
        max_tilt_deviation_deg: compared.iter().map(|(_, d)| d.tilt_deg).reduce(f64::max),
        rejoin_s,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tools::simulate::simulate;

    /// The definition: `uav-stack sim`'s flight of `config` to `last_tick`, as poses.
    fn nominal_flight(config: &Config, last_tick: u64) -> Vec<Pose> {
        let duration_s = config.rates().tick_time_s(last_tick);
        let (_, flight) = simulate(config, duration_s);
        flight.rows.iter().map(Pose::of_sim).collect()
    }

    #[test]
    fn the_nominal_flown_ahead_is_the_nominal_flown_to_where_the_run_ended() {
        // The default flight and the waypoint square in gusty wind, both to 2 s; runs that
        // ended early (off and on a log tick), on plan, and past it.
        // Compiled in: the unprivileged pass of `.ci/run` runs the test binaries away from
        // the checkout.
        let square = include_str!("../../../../scenarios/square-wind.toml");
        for config in [Config::default(), Config::from_toml(square).unwrap()] {
            for ahead in [0, 1, 20, 4321, 8000, 9000] {
                for last_tick in [0, 1, 19, 20, 4321, 7999, 8000, 8020, 8100] {
                    let mut nominal = Nominal::new(&config);
                    // Ahead by `ahead` ticks, then stopped at a log row.
                    let stop_after = (ahead / 20) as usize;
                    let rows = std::cell::Cell::new(0);
                    nominal.fly_ahead(ahead, || {
                        rows.set(rows.get() + 1);
                        rows.get() <= stop_after
                    });
                    assert_eq!(
                        nominal.up_to(last_tick),
                        nominal_flight(&config, last_tick).as_slice(),
                        "ahead {ahead}, last tick {last_tick}"
                    );
                }
            }
        }
    }

    /// 200 Hz log rows of a 4 kHz plant: tick `20 k` at `k / 200` s.
    fn pose(k: u64, pos_m: Vector3<f64>, thrust_axis: Vector3<f64>) -> Pose {
        Pose {
            tick: 20 * k,
            t_s: k as f64 / 200.0,
            pos_m,
            thrust_axis,
        }
    }

    /// A nominal at rest at `(1, 2, -3)`, level, for 4 s.
    fn at_rest() -> Vec<Pose> {
        (0..=800)
            .map(|k| pose(k, Vector3::new(1.0, 2.0, -3.0), Vector3::z()))
            .collect()
    }

    /// The bump of the test: 0 until 1 s, then up linearly to 0.2 m at 1.5 s, and down
    /// linearly to 0 at 2.503 s. It is back within 5 cm from `t = 2.503 - 0.25075 =
    /// 2.25225 s` on: the first log row inside is the one at 2.255 s (at 2.250 s it is still
    /// 0.45 mm outside).
    fn bump_m(t: f64) -> f64 {
        if t <= 1.0 {
            0.0
        } else if t <= 1.5 {
            0.4 * (t - 1.0)
        } else {
            (0.2 * (2.503 - t) / 1.003).max(0.0)
        }
    }

    #[test]
    fn a_bump_away_from_a_nominal_at_rest_costs_its_height_and_rejoins_when_back_in_the_band() {
        let nominal = at_rest();
        // The run: displaced by the bump along y, tilted 10 degrees about x during it.
        let tilted = Vector3::new(0.0, -(10f64.to_radians().sin()), 10f64.to_radians().cos());
        let run: Vec<Pose> = nominal
            .iter()
            .map(|n| {
                let b = bump_m(n.t_s);
                let axis = if b > 0.0 { tilted } else { n.thrust_axis };
                Pose {
                    pos_m: n.pos_m + Vector3::new(0.0, b, 0.0),
                    thrust_axis: axis,
                    ..*n
                }
            })
            .collect();
        let dev = deviations(&run, &nominal);
        assert!(dev.iter().all(Option::is_some));
        // The baseline before the bump is 0, so the band is the narrowest one.
        let before = run.iter().position(|p| p.t_s >= 1.0).unwrap();
        let baseline = max_deviation_m(&dev[..=before]);
        assert_eq!(baseline, Some(0.0));
        assert_eq!(rejoin_band_m(baseline), REJOIN_BAND_MIN_M);
        // A fault at 0.5 s whose window runs to 4 s, against a band of 5 cm.
        let band = 0.05;
        let start = run.iter().position(|p| p.t_s >= 0.5).unwrap();
        let cost = window_cost(&run[start..], &dev[start..], band);
        assert!(
            (cost.max_deviation_m.unwrap() - 0.2).abs() < 1e-12,
            "{cost:?}"
        );
        assert!((cost.max_tilt_deviation_deg.unwrap() - 10.0).abs() < 1e-9);
        // Back within 5 cm at the row of 2.255 s, counted from the kill at 0.5 s.
        let rejoin = cost.rejoin_s.unwrap();
        assert!((rejoin - 1.755).abs() < 1e-9, "{rejoin}");
        // A window that ends while the bump is outside the band has not rejoined.
        let end = run.iter().position(|p| p.t_s >= 2.0).unwrap();
        let cut = window_cost(&run[start..=end], &dev[start..=end], band);
        assert_eq!(cut.rejoin_s, None);
        // A window after the bump never left: rejoined at once, no cost.
        let late = run.iter().position(|p| p.t_s >= 3.0).unwrap();
        let after = window_cost(&run[late..], &dev[late..], band);
        assert_eq!(
            (after.rejoin_s, after.max_deviation_m),
            (Some(0.0), Some(0.0))
        );
    }

    #[test]
    fn rows_are_compared_at_the_same_tick_whatever_the_gaps_and_repeats() {
        // A nominal moving along x at 1 m/s; a run that misses ticks 100..200 (a dead plant)
        // and repeats tick 200 (a restarted plant resuming at its saved tick).
        let moving: Vec<Pose> = (0..=400)
            .map(|k| pose(k, Vector3::new(k as f64 / 200.0, 0.0, 0.0), Vector3::z()))
            .collect();
        let mut run: Vec<Pose> = moving[..100].to_vec();
        run.extend_from_slice(&moving[200..=200]);
        run.extend_from_slice(&moving[200..]);
        let dev = deviations(&run, &moving);
        assert_eq!(dev.len(), run.len());
        assert!(dev.iter().all(|d| d.unwrap().pos_m == 0.0));
        // Rows the nominal does not reach (it ended first) are not compared.
        let short = &moving[..=300];
        let dev = deviations(&run, short);
        assert_eq!(dev.iter().filter(|d| d.is_none()).count(), 100);
        let cost = window_cost(&run, &dev, 0.05);
        assert_eq!(cost.max_deviation_m, Some(0.0));
        assert_eq!(cost.rejoin_s, Some(0.0));
    }

    #[test]
    fn the_rejoin_band_is_two_baselines_and_never_under_5_mm() {
        assert_eq!(rejoin_band_m(None), 0.005);
        assert_eq!(rejoin_band_m(Some(0.0)), 0.005);
        assert_eq!(rejoin_band_m(Some(0.001)), 0.005);
        assert_eq!(rejoin_band_m(Some(0.04)), 0.08);
    }

    #[test]
    fn the_tilt_deviation_is_the_angle_between_the_thrust_axes() {
        let p = |axis: Vector3<f64>| pose(0, Vector3::zeros(), axis);
        let d = |a, b| Deviation::between(&p(a), &p(b)).tilt_deg;
        assert_eq!(d(Vector3::z(), Vector3::z()), 0.0);
        assert!((d(Vector3::z(), Vector3::x()) - 90.0).abs() < 1e-12);
        assert!((d(Vector3::z(), -Vector3::z()) - 180.0).abs() < 1e-12);
        let small = 1e-7_f64;
        let tipped = Vector3::new(small.sin(), 0.0, small.cos());
        assert!((d(Vector3::z(), tipped) - small.to_degrees()).abs() < 1e-15);
    }
}
