//! The **sampled-data** closed loop at hover: the continuous plant
//! linearised at hover, driven by zero-order-held commands; the camera,
//! the IMU, the position loop and the attitude loop each at its own rate;
//! and a pure delay per loop. Stability is the spectral radius of the
//! monodromy matrix over one hyperperiod (the least common period of every
//! rate) being below one.
//!
//! The model follows the single-process simulation (`sim`) event for event;
//! with both delays zero it is that simulation linearised. Everything is
//! exact between events (matrix exponentials of the open-loop flow), so the
//! only approximation is the linearisation.
//!
//! State (all deviations from hover at the origin, yaw 0):
//!
//! ```text
//! plant       xi, v, theta, omega (physical rate)        theta' = omega, omega' = a (held)
//!                                                         v' = (-g theta_2, g theta_1, -dT) (dT held)
//! position    q, w, xi_held                              q' = -w, w' = -2 w - 2 xi_held + 2 q
//! sensors     cam (xi), imu (theta, omega)               sampled and held
//! pipelines   position slots n_0..n_mp, setpoint n       attitude slots u_0..u_ma, command u
//! ```
//!
//! With the mass cancelled (it cancels in (15) and in the thrust), the
//! position loop computes the thrust-vector deviation per unit mass
//! `n = ((kx + 2 k1) xi_held - 2 k1 q + k1 w) / kv`, the desired tilt is
//! `theta_d = (-n_2, n_1, 0) / g` and the thrust deviation `dT = n_3`; the
//! attitude law (35) linearised (the inertia cancels, see `linear`) is the
//! angular acceleration `a = -(l1 + l2)/eps omega - (l1 l2 + 2 l)/eps^2
//! (theta - theta_d)`.
//!
//! **Delays.** A loop's delay `d` is the time from the sensor sample its
//! output is computed from to the output taking effect (the setpoint at the
//! attitude loop; the command at the plant). Writing `d = m T + r` with
//! `0 <= r < T` (T the loop's period), the loop keeps its last `m + 1`
//! outputs in a shift register and the output of sample `k - m` takes effect
//! at `t_k + r`: exact for any delay, not only whole periods.
//!
//! Events at the same instant happen in the order of `sim`: sensors, the
//! position loop, its release, the attitude loop, its release.

use std::collections::HashMap;

use nalgebra::{DMatrix, DVector};

use crate::eigen;
use crate::params::{AttitudeGains, PositionGains};

/// Rates (Hz) and delays (s) of the sampled loop.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Timing {
    pub camera_hz: u32,
    pub imu_hz: u32,
    pub position_hz: u32,
    pub attitude_hz: u32,
    /// Camera sample to the setpoint taking effect at the attitude loop.
    pub position_delay_s: f64,
    /// IMU sample to the command taking effect at the plant.
    pub attitude_delay_s: f64,
}

impl Timing {
    /// Every rate equal to `hz` for the attitude side and `hz / 10` for the
    /// position side, no delay: close to continuous time when `hz` is high.
    pub fn fast(hz: u32) -> Self {
        Self {
            camera_hz: hz / 10,
            imu_hz: hz,
            position_hz: hz / 10,
            attitude_hz: hz,
            position_delay_s: 0.0,
            attitude_delay_s: 0.0,
        }
    }

    pub fn with_delays(self, position_delay_s: f64, attitude_delay_s: f64) -> Self {
        Self {
            position_delay_s,
            attitude_delay_s,
            ..self
        }
    }

    fn hyperperiod_hz(&self) -> u64 {
        [
            self.camera_hz,
            self.imu_hz,
            self.position_hz,
            self.attitude_hz,
        ]
        .iter()
        .fold(0u64, |g, &f| gcd(g, u64::from(f)))
    }
}

/// Which loop (for delay margins).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Loop {
    Position,
    Attitude,
}

fn gcd(a: u64, b: u64) -> u64 {
    if b == 0 { a } else { gcd(b, a % b) }
}

/// Picoseconds: every event time is rounded to this grid so that events
/// meant to coincide do.
const PS: f64 = 1e12;

#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
enum Event {
    Camera,
    Imu,
    PositionCompute,
    PositionRelease,
    AttitudeCompute,
    AttitudeRelease,
}

/// Every event, in declaration order (`ev as usize` indexes it).
const EVENTS: [Event; 6] = [
    Event::Camera,
    Event::Imu,
    Event::PositionCompute,
    Event::PositionRelease,
    Event::AttitudeCompute,
    Event::AttitudeRelease,
];

/// The closed loop decouples at hover into independent channels: `Lateral`
/// (x with pitch; y with roll is its mirror image, `theta_1 -> -theta_1`,
/// so it has the same eigenvalues), `Vertical` (z and the thrust) and `Yaw`.
/// The loop is stable iff every channel is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
enum Channel {
    Lateral,
    Vertical,
    Yaw,
}

const CHANNELS: [Channel; 3] = [Channel::Lateral, Channel::Vertical, Channel::Yaw];

/// Index layout of one channel's state for given register lengths. Absent
/// blocks are `None`.
#[derive(Debug, Clone, Copy)]
struct Layout {
    channel: Channel,
    mp: usize,
    ma: usize,
    /// xi, v, q, w, xi_held, cam.
    trans: Option<usize>,
    /// theta, omega, imu_theta, imu_omega.
    att: Option<usize>,
    /// position slots 0..=mp then the setpoint.
    pslots: Option<usize>,
    /// attitude slots 0..=ma then the command.
    aslots: usize,
    n: usize,
}

impl Layout {
    const XI: usize = 0;
    const V: usize = 1;
    const Q: usize = 2;
    const W: usize = 3;
    const XH: usize = 4;
    const CAM: usize = 5;
    const TH: usize = 0;
    const OM: usize = 1;
    const IMU_TH: usize = 2;
    const IMU_OM: usize = 3;

    fn new(channel: Channel, mp: usize, ma: usize) -> Self {
        let mut n = 0;
        let mut take = |len: usize| {
            let at = n;
            n += len;
            at
        };
        let translational = channel != Channel::Yaw;
        let trans = translational.then(|| take(6));
        let att = (channel != Channel::Vertical).then(|| take(4));
        let pslots = translational.then(|| take(mp + 2));
        let aslots = take(ma + 2);
        Self {
            channel,
            mp,
            ma,
            trans,
            att,
            pslots,
            aslots,
            n,
        }
    }
    fn t(&self, k: usize) -> usize {
        self.trans.expect("translational channel") + k
    }
    fn a(&self, k: usize) -> usize {
        self.att.expect("attitude channel") + k
    }
    fn pslot(&self, i: usize) -> usize {
        self.pslots.expect("translational channel") + i
    }
    fn set(&self) -> usize {
        self.pslot(self.mp + 1)
    }
    fn aslot(&self, i: usize) -> usize {
        self.aslots + i
    }
    fn cmd(&self) -> usize {
        self.aslot(self.ma + 1)
    }
}

/// Splits a delay into whole periods and the rest: `d = m T + r`.
fn split_delay(delay_s: f64, hz: u32) -> (usize, i64) {
    let periods = delay_s.max(0.0) * f64::from(hz);
    let m = (periods + 1e-9).floor();
    let r_s = ((periods - m).max(0.0)) / f64::from(hz);
    (m as usize, (r_s * PS).round() as i64)
}

/// The linearised sampled-data closed loop of one configuration's gains.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SampledModel {
    pub position: PositionGains,
    /// `l, l1, l2`; its `eps` is ignored (every function takes `eps`).
    pub attitude: AttitudeGains,
    pub gravity_m_s2: f64,
}

/// One hyperperiod: groups of simultaneous events, each after a flow of
/// `dt_ps` from the previous group, and a final flow to the period's end.
struct Schedule {
    mp: usize,
    ma: usize,
    steps: Vec<(i64, Vec<Event>)>,
    tail_ps: i64,
}

impl SampledModel {
    fn schedule(&self, timing: &Timing) -> Schedule {
        let h_hz = timing.hyperperiod_hz();
        let h_ps = (PS / h_hz as f64).round() as i64;
        let (mp, rp) = split_delay(timing.position_delay_s, timing.position_hz);
        let (ma, ra) = split_delay(timing.attitude_delay_s, timing.attitude_hz);
        let mut events: Vec<(i64, Event)> = Vec::new();
        let mut add = |hz: u32, offset_ps: i64, ev: Event| {
            let count = u64::from(hz) / h_hz;
            for i in 0..count {
                let t = (i as f64 * PS / f64::from(hz)).round() as i64 + offset_ps;
                events.push((t.min(h_ps - 1), ev));
            }
        };
        add(timing.camera_hz, 0, Event::Camera);
        add(timing.imu_hz, 0, Event::Imu);
        add(timing.position_hz, 0, Event::PositionCompute);
        add(timing.position_hz, rp, Event::PositionRelease);
        add(timing.attitude_hz, 0, Event::AttitudeCompute);
        add(timing.attitude_hz, ra, Event::AttitudeRelease);
        events.sort();
        let mut steps: Vec<(i64, Vec<Event>)> = Vec::new();
        let mut last_t = 0;
        for (t, ev) in events {
            match steps.last_mut() {
                Some(group) if t == last_t => group.1.push(ev),
                _ => {
                    steps.push((t - last_t, vec![ev]));
                    last_t = t;
                }
            }
        }
        Schedule {
            mp,
            ma,
            steps,
            tail_ps: h_ps - last_t,
        }
    }

    /// The open-loop flow of a channel between events (commands and samples
    /// held).
    fn flow_matrix(&self, lay: &Layout) -> DMatrix<f64> {
        let g = self.gravity_m_s2;
        let mut a = DMatrix::zeros(lay.n, lay.n);
        if lay.trans.is_some() {
            a[(lay.t(Layout::XI), lay.t(Layout::V))] = 1.0;
            a[(lay.t(Layout::Q), lay.t(Layout::W))] = -1.0;
            a[(lay.t(Layout::W), lay.t(Layout::W))] = -2.0;
            a[(lay.t(Layout::W), lay.t(Layout::XH))] = -2.0;
            a[(lay.t(Layout::W), lay.t(Layout::Q))] = 2.0;
        }
        match lay.channel {
            // v' = -g theta (x with pitch).
            Channel::Lateral => a[(lay.t(Layout::V), lay.a(Layout::TH))] = -g,
            // v' = -dT.
            Channel::Vertical => a[(lay.t(Layout::V), lay.cmd())] = -1.0,
            Channel::Yaw => {}
        }
        if lay.att.is_some() {
            a[(lay.a(Layout::TH), lay.a(Layout::OM))] = 1.0;
            a[(lay.a(Layout::OM), lay.cmd())] = 1.0;
        }
        a
    }

    /// The jump of one event on a channel, as row operations on the state
    /// before it (every other row is kept): a jump is the identity but for
    /// a few rows, so it is never built as a dense matrix. The operations
    /// apply in order, in place; each reads only rows not yet written by
    /// the event (registers shift from the top down). `position_alive =
    /// false` is a dead position loop: it computes nothing new and its last
    /// output stays (what was in flight is still delivered).
    fn jump_ops(&self, lay: &Layout, ev: Event, eps: f64, position_alive: bool) -> Vec<RowOp> {
        let mut ops = Vec::new();
        let copy = |to: usize, from: usize| RowOp::Copy { to, from };
        let translational = lay.trans.is_some();
        let attitude = lay.att.is_some();
        match ev {
            Event::Camera if translational => ops.push(copy(lay.t(Layout::CAM), lay.t(Layout::XI))),
            Event::Imu if attitude => {
                ops.push(copy(lay.a(Layout::IMU_TH), lay.a(Layout::TH)));
                ops.push(copy(lay.a(Layout::IMU_OM), lay.a(Layout::OM)));
            }
            Event::PositionCompute if translational => {
                for s in (1..=lay.mp).rev() {
                    ops.push(copy(lay.pslot(s), lay.pslot(s - 1)));
                }
                if position_alive {
                    let PositionGains { kx, kv, k1, .. } = self.position;
                    ops.push(RowOp::combination(
                        lay.pslot(0),
                        vec![
                            (lay.t(Layout::CAM), (kx + 2.0 * k1) / kv),
                            (lay.t(Layout::Q), -2.0 * k1 / kv),
                            (lay.t(Layout::W), k1 / kv),
                        ],
                    ));
                    ops.push(copy(lay.t(Layout::XH), lay.t(Layout::CAM)));
                }
            }
            Event::PositionRelease if translational => ops.push(copy(lay.set(), lay.pslot(lay.mp))),
            Event::AttitudeCompute => {
                for s in (1..=lay.ma).rev() {
                    ops.push(copy(lay.aslot(s), lay.aslot(s - 1)));
                }
                let AttitudeGains { l, l1, l2, .. } = self.attitude;
                let k_om = (l1 + l2) / eps;
                let k_th = (l1 * l2 + 2.0 * l) / (eps * eps);
                let mut terms = Vec::new();
                if attitude {
                    terms.push((lay.a(Layout::IMU_OM), -k_om));
                    terms.push((lay.a(Layout::IMU_TH), -k_th));
                }
                match lay.channel {
                    // theta_d = n / g enters with +k_th.
                    Channel::Lateral => terms.push((lay.set(), k_th / self.gravity_m_s2)),
                    // The thrust passes through the attitude loop.
                    Channel::Vertical => terms.push((lay.set(), 1.0)),
                    Channel::Yaw => {}
                }
                ops.push(RowOp::combination(lay.aslot(0), terms));
            }
            Event::AttitudeRelease => ops.push(copy(lay.cmd(), lay.aslot(lay.ma))),
            _ => {}
        }
        ops
    }

    /// Precomputed flows of one hyperperiod, per channel: they do not depend
    /// on `eps`, so a search over `eps` at one timing builds them once.
    fn stepper(&self, timing: &Timing) -> Stepper {
        let sched = self.schedule(timing);
        let mut dts: Vec<i64> = sched.steps.iter().map(|(dt, _)| *dt).collect();
        dts.push(sched.tail_ps);
        let channels = CHANNELS
            .iter()
            .map(|&ch| {
                let lay = Layout::new(ch, sched.mp, sched.ma);
                let a = self.flow_matrix(&lay);
                // A is zero outside the rows and columns of the states it
                // touches, so exp(A dt) is the identity outside that block:
                // only the block (at most 8 states, whatever the delay
                // slots) is exponentiated.
                let touched =
                    |i: usize| a.row(i).iter().chain(a.column(i).iter()).any(|&x| x != 0.0);
                let active: Vec<usize> = (0..lay.n).filter(|&i| touched(i)).collect();
                let a_block = a.select_rows(&active).select_columns(&active);
                // One exponential per distinct interval.
                let mut flows: Vec<Flow> = Vec::new();
                let mut index_of: HashMap<i64, usize> = HashMap::new();
                let flow_of = dts
                    .iter()
                    .map(|&dt_ps| {
                        *index_of.entry(dt_ps).or_insert_with(|| {
                            let e = (&a_block * (dt_ps as f64 / PS)).exp();
                            flows.push(Flow::new(&e, &active));
                            flows.len() - 1
                        })
                    })
                    .collect();
                ChannelSteps {
                    layout: lay,
                    flows,
                    flow_of,
                }
            })
            .collect();
        let mut groups: Vec<Vec<Event>> = sched.steps.into_iter().map(|(_, evs)| evs).collect();
        groups.push(Vec::new());
        Stepper {
            channels,
            dts,
            groups,
        }
    }

    /// The row operations of every event's jump at `eps`, per channel of `st`.
    fn jumps(&self, st: &Stepper, eps: f64, position_alive: bool) -> Jumps {
        st.channels
            .iter()
            .map(|c| EVENTS.map(|ev| self.jump_ops(&c.layout, ev, eps, position_alive)))
            .collect()
    }

    fn monodromy_on(&self, st: &Stepper, eps: f64) -> Vec<DMatrix<f64>> {
        let jumps = self.jumps(st, eps, true);
        (0..st.channels.len())
            .map(|c| st.monodromy(&jumps, c))
            .collect()
    }

    /// The monodromy matrix of each channel (lateral, vertical, yaw) over
    /// one hyperperiod, and the hyperperiod (s). The lateral channel stands
    /// for x and y (mirror images).
    pub fn monodromy(&self, eps: f64, timing: &Timing) -> (Vec<DMatrix<f64>>, f64) {
        let ms = self.monodromy_on(&self.stepper(timing), eps);
        (ms, 1.0 / timing.hyperperiod_hz() as f64)
    }

    /// Spectral radius of the monodromy (the largest over the channels): infinite if a
    /// hyperperiod's product overflows, NaN if a channel's eigenvalues do not converge
    /// ([`eigen::spectral_radius`]).
    pub fn spectral_radius(&self, eps: f64, timing: &Timing) -> f64 {
        self.radius_on(&self.stepper(timing), eps)
    }

    fn radius_on(&self, st: &Stepper, eps: f64) -> f64 {
        eigen::largest(
            self.monodromy_on(st, eps)
                .iter()
                .map(|m| eigen::spectral_radius(&deflated(m))),
        )
    }

    /// The slowest growth rate `ln(rho) / H` (1/s): negative iff stable;
    /// comparable with the spectral abscissa of the continuous loop.
    pub fn growth_rate(&self, eps: f64, timing: &Timing) -> f64 {
        self.spectral_radius(eps, timing).ln() * timing.hyperperiod_hz() as f64
    }

    pub fn stable(&self, eps: f64, timing: &Timing) -> bool {
        self.stable_on(&self.stepper(timing), eps)
    }

    fn stable_on(&self, st: &Stepper, eps: f64) -> bool {
        let r = self.radius_on(st, eps);
        r.is_finite() && r < 1.0
    }

    /// The stability window in `eps` (see [`Window`]); `None` if no grid
    /// point is stable.
    pub fn window(&self, timing: &Timing, search: &WindowSearch) -> Option<Window> {
        let st = self.stepper(timing);
        window_of(|eps| self.stable_on(&st, eps), search)
    }

    /// The largest extra delay (s) `which` loop tolerates at `eps`, the
    /// other loop's delay fixed: the first instability found scanning the
    /// extra delay upwards (steps of a quarter period up to four periods,
    /// then growing by 10 %) refined by bisection to 1 us. `Some(0.0)` if
    /// unstable already; `None` if still stable at `max_extra_s`.
    pub fn delay_margin_s(
        &self,
        eps: f64,
        timing: &Timing,
        which: Loop,
        max_extra_s: f64,
    ) -> Option<f64> {
        let period = match which {
            Loop::Position => 1.0 / f64::from(timing.position_hz),
            Loop::Attitude => 1.0 / f64::from(timing.attitude_hz),
        };
        let with = |extra: f64| match which {
            Loop::Position => Timing {
                position_delay_s: timing.position_delay_s + extra,
                ..*timing
            },
            Loop::Attitude => Timing {
                attitude_delay_s: timing.attitude_delay_s + extra,
                ..*timing
            },
        };
        let ok = |extra: f64| self.stable(eps, &with(extra));
        if !ok(0.0) {
            return Some(0.0);
        }
        let mut lo = 0.0;
        let mut hi = period / 4.0;
        while ok(hi) {
            lo = hi;
            hi = if hi < 4.0 * period {
                hi + period / 4.0
            } else {
                hi * 1.1
            };
            if hi > max_extra_s {
                return None;
            }
        }
        while hi - lo > 1e-6 {
            let mid = 0.5 * (lo + hi);
            if ok(mid) {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        Some(lo)
    }

    /// How long the attitude loop can fly on a stale setpoint. The linear
    /// loop flies from `x0`; the position loop dies right after one of its
    /// samples (every sample in the first `scan_s` is tried) and the
    /// attitude loop keeps the last setpoint it was sent. The hold time is
    /// the time from the death until the position differs from the healthy
    /// flight's (same start, loop alive) by more than `bound_m`; the result
    /// is the worst (shortest) hold over the deaths, capped at `horizon_s`.
    pub fn stale_setpoint_hold(
        &self,
        eps: f64,
        timing: &Timing,
        x0: &LinearState,
        scan_s: f64,
        bound_m: f64,
        horizon_s: f64,
    ) -> StaleHold {
        let st = self.stepper(timing);
        let healthy = (&st, self.jumps(&st, eps, true));
        let dead = (&st, self.jumps(&st, eps, false));
        // The three translational axes: x (lateral), y (lateral, mirrored),
        // z (vertical); yaw does not move the position.
        let lat = &st.channels[0].layout;
        let ver = &st.channels[1].layout;
        let axes: [(usize, DVector<f64>); 3] = [
            (0, x0.lateral(lat, 0)),
            (0, x0.lateral(lat, 1)),
            (1, x0.vertical(ver)),
        ];
        let pos = |xs: &[(usize, DVector<f64>); 3]| {
            nalgebra::Vector3::from_fn(|i, _| xs[i].1[Layout::XI])
        };
        let mut scratch = Vec::new();
        let mut step =
            |(st, jumps): &(&Stepper, Jumps), index: usize, xs: &mut [(usize, DVector<f64>); 3]| {
                for (ch, x) in xs.iter_mut() {
                    st.apply(jumps, *ch, index, x, &mut scratch);
                }
            };
        let mut xs = axes;
        let mut worst = StaleHold {
            hold_s: horizon_s,
            death_s: None,
        };
        let to_ps = |s: f64| (s * PS).round() as i64;
        let mut t_ps: i64 = 0;
        let mut index = 0usize;
        while t_ps <= to_ps(scan_s) {
            t_ps += st.dt(index);
            step(&healthy, index, &mut xs);
            if st.computes(index) {
                let (mut xh, mut xd) = (xs.clone(), xs.clone());
                let mut j = index;
                let mut elapsed: i64 = 0;
                loop {
                    j += 1;
                    elapsed += st.dt(j);
                    if elapsed >= to_ps(worst.hold_s) {
                        break;
                    }
                    step(&healthy, j, &mut xh);
                    step(&dead, j, &mut xd);
                    if (pos(&xh) - pos(&xd)).norm() > bound_m {
                        worst = StaleHold {
                            hold_s: elapsed as f64 / PS,
                            death_s: Some(t_ps as f64 / PS),
                        };
                        break;
                    }
                }
            }
            index += 1;
        }
        worst
    }
}

/// `m` without the states whose row or column is zero, repeatedly: each
/// such state splits `m` block-triangularly with a zero block, so the rest
/// keeps every other eigenvalue and only zeros are lost (a held sample is
/// overwritten before it is read in every hyperperiod; it does not change
/// the spectral radius). A matrix with a non-finite entry is kept whole.
fn deflated(m: &DMatrix<f64>) -> DMatrix<f64> {
    if m.iter().any(|x| !x.is_finite()) {
        return m.clone();
    }
    let mut keep: Vec<usize> = (0..m.nrows()).collect();
    loop {
        let zero = |i: usize| {
            keep.iter().all(|&j| m[(i, j)] == 0.0) || keep.iter().all(|&j| m[(j, i)] == 0.0)
        };
        let before = keep.len();
        let next: Vec<usize> = keep.iter().copied().filter(|&i| !zero(i)).collect();
        if next.len() == before {
            break;
        }
        keep = next;
    }
    m.select_rows(&keep).select_columns(&keep)
}

/// Result of [`SampledModel::stale_setpoint_hold`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StaleHold {
    /// Shortest time to exceed the bound (the horizon if never exceeded).
    pub hold_s: f64,
    /// Time of the position-loop death that gives it (`None`: never exceeded).
    pub death_s: Option<f64>,
}

/// One row of a jump: the row `to` becomes a copy of the row `from`, or a
/// linear combination of rows (columns ascending, as a dense product sums).
#[derive(Debug, Clone)]
enum RowOp {
    Copy { to: usize, from: usize },
    Combination { to: usize, terms: Vec<(usize, f64)> },
}

impl RowOp {
    fn combination(to: usize, mut terms: Vec<(usize, f64)>) -> Self {
        terms.sort_by_key(|&(col, _)| col);
        Self::Combination { to, terms }
    }

    /// Applies the operation to the rows of `x` (row-major, `w` columns).
    fn apply(&self, x: &mut [f64], w: usize, scratch: &mut Vec<f64>) {
        match self {
            RowOp::Copy { to, from } => x.copy_within(from * w..(from + 1) * w, to * w),
            RowOp::Combination { to, terms } => {
                scratch.clear();
                scratch.resize(w, 0.0);
                for &(col, c) in terms {
                    for (o, v) in scratch.iter_mut().zip(&x[col * w..(col + 1) * w]) {
                        *o += c * v;
                    }
                }
                x[to * w..(to + 1) * w].copy_from_slice(scratch);
            }
        }
    }
}

/// A flow `exp(A dt)` as its rows that are not rows of the identity (the
/// held samples, slots and commands do not move between events), each as
/// its nonzero entries: applying it touches only the plant and controller
/// states.
struct Flow {
    rows: Vec<(usize, Vec<(usize, f64)>)>,
}

impl Flow {
    /// From the block `e` of `exp(A dt)` on the states `at` (the identity
    /// elsewhere).
    fn new(e: &DMatrix<f64>, at: &[usize]) -> Self {
        let rows = (0..e.nrows())
            .filter(|&i| (0..e.ncols()).any(|j| e[(i, j)] != if i == j { 1.0 } else { 0.0 }))
            .map(|i| {
                let terms = (0..e.ncols())
                    .filter(|&j| e[(i, j)] != 0.0)
                    .map(|j| (at[j], e[(i, j)]))
                    .collect();
                (at[i], terms)
            })
            .collect();
        Self { rows }
    }

    /// `x <- exp(A dt) x` on the rows of `x` (row-major, `w` columns): every
    /// moving row is computed from the rows before the flow, then written.
    fn apply(&self, x: &mut [f64], w: usize, scratch: &mut Vec<f64>) {
        scratch.clear();
        scratch.resize(self.rows.len() * w, 0.0);
        for ((_, terms), out) in self.rows.iter().zip(scratch.chunks_exact_mut(w)) {
            for &(col, c) in terms {
                for (o, v) in out.iter_mut().zip(&x[col * w..(col + 1) * w]) {
                    *o += c * v;
                }
            }
        }
        for ((i, _), row) in self.rows.iter().zip(scratch.chunks_exact(w)) {
            x[i * w..(i + 1) * w].copy_from_slice(row);
        }
    }
}

/// One channel's flows (one per distinct interval).
struct ChannelSteps {
    layout: Layout,
    flows: Vec<Flow>,
    /// The flow of each step.
    flow_of: Vec<usize>,
}

/// The row operations of each event's jump (indexed by `Event as usize`),
/// per channel.
type Jumps = Vec<[Vec<RowOp>; 6]>;

/// A hyperperiod's steps (a flow, then the jumps of a group of events; the
/// last is the flow to the end of the period with no event), repeated
/// forever.
struct Stepper {
    channels: Vec<ChannelSteps>,
    dts: Vec<i64>,
    groups: Vec<Vec<Event>>,
}

impl Stepper {
    fn dt(&self, index: usize) -> i64 {
        self.dts[index % self.dts.len()]
    }

    fn computes(&self, index: usize) -> bool {
        self.groups[index % self.dts.len()].contains(&Event::PositionCompute)
    }

    /// One step on the rows of `x` (row-major, `w` columns): the state
    /// (`w = 1`) or a product of steps (`w = n`).
    fn step(
        &self,
        jumps: &Jumps,
        channel: usize,
        index: usize,
        x: &mut [f64],
        w: usize,
        scratch: &mut Vec<f64>,
    ) {
        let c = &self.channels[channel];
        let index = index % self.dts.len();
        c.flows[c.flow_of[index]].apply(x, w, scratch);
        for ev in &self.groups[index] {
            for op in &jumps[channel][*ev as usize] {
                op.apply(x, w, scratch);
            }
        }
    }

    fn apply(
        &self,
        jumps: &Jumps,
        channel: usize,
        index: usize,
        x: &mut DVector<f64>,
        scratch: &mut Vec<f64>,
    ) {
        self.step(jumps, channel, index, x.as_mut_slice(), 1, scratch);
    }

    /// The product of one hyperperiod's steps of `channel`, built in place
    /// from the identity (`M <- step M`), never forming a step matrix.
    fn monodromy(&self, jumps: &Jumps, channel: usize) -> DMatrix<f64> {
        let n = self.channels[channel].layout.n;
        let mut m = vec![0.0; n * n];
        for i in 0..n {
            m[i * n + i] = 1.0;
        }
        let mut scratch = Vec::new();
        for index in 0..self.dts.len() {
            self.step(jumps, channel, index, &mut m, n, &mut scratch);
        }
        DMatrix::from_row_slice(n, n, &m)
    }
}

/// A deviation state of the plant at hover. The controller starts as
/// Proposition 1 does (`q = xi`, `w = 0`), the sensors and the held
/// position at the initial values, setpoints and commands at hover.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LinearState {
    pub xi: [f64; 3],
    pub v: [f64; 3],
    /// Rotation vector of `R` (small).
    pub theta: [f64; 3],
    /// Physical body rate.
    pub omega: [f64; 3],
}

impl LinearState {
    fn translational(&self, lay: &Layout, x: &mut DVector<f64>, axis: usize) {
        x[lay.t(Layout::XI)] = self.xi[axis];
        x[lay.t(Layout::V)] = self.v[axis];
        x[lay.t(Layout::Q)] = self.xi[axis];
        x[lay.t(Layout::XH)] = self.xi[axis];
        x[lay.t(Layout::CAM)] = self.xi[axis];
    }

    /// Axis 0: x with pitch; axis 1: y with minus roll (the mirror image).
    fn lateral(&self, lay: &Layout, axis: usize) -> DVector<f64> {
        let mut x = DVector::zeros(lay.n);
        self.translational(lay, &mut x, axis);
        let (k, sign) = if axis == 0 { (1, 1.0) } else { (0, -1.0) };
        for (slot, value) in [
            (Layout::TH, self.theta[k]),
            (Layout::IMU_TH, self.theta[k]),
            (Layout::OM, self.omega[k]),
            (Layout::IMU_OM, self.omega[k]),
        ] {
            x[lay.a(slot)] = sign * value;
        }
        x
    }

    fn vertical(&self, lay: &Layout) -> DVector<f64> {
        let mut x = DVector::zeros(lay.n);
        self.translational(lay, &mut x, 2);
        x
    }
}

/// The log-grid search of a stability window.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WindowSearch {
    pub eps_min: f64,
    pub eps_max: f64,
    pub points_per_decade: u32,
    /// Keep the stable interval that contains this `eps` if it is stable
    /// (else the widest one, in log terms).
    pub prefer: Option<f64>,
    /// Relative precision of the bisection at each end.
    pub rel_tol: f64,
}

impl Default for WindowSearch {
    fn default() -> Self {
        Self {
            eps_min: 1e-6,
            eps_max: 1e2,
            points_per_decade: 12,
            prefer: None,
            rel_tol: 1e-6,
        }
    }
}

/// A stability window `[lo, hi]`; an end that is still stable at the edge
/// of the search grid is flagged (the window may extend beyond it).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Window {
    pub lo: f64,
    pub hi: f64,
    pub lo_open: bool,
    pub hi_open: bool,
}

impl Window {
    pub fn contains(&self, eps: f64) -> bool {
        eps >= self.lo && eps <= self.hi
    }
}

/// The stable interval of `stable` on a log grid, ends refined by bisection.
pub fn window_of(stable: impl Fn(f64) -> bool, search: &WindowSearch) -> Option<Window> {
    let decades = (search.eps_max / search.eps_min).log10();
    let n = (decades * f64::from(search.points_per_decade)).ceil() as usize;
    let mut grid: Vec<f64> = (0..=n)
        .map(|i| search.eps_min * 10f64.powf(decades * i as f64 / n as f64))
        .collect();
    let mut pinned = None;
    if let Some(p) = search
        .prefer
        .filter(|&p| p > search.eps_min && p < search.eps_max)
    {
        let at = grid.partition_point(|&e| e < p);
        grid.insert(at, p);
        pinned = Some(at);
    }
    let ok: Vec<bool> = grid.iter().map(|&e| stable(e)).collect();
    // Runs of stable grid points.
    let mut runs: Vec<(usize, usize)> = Vec::new();
    let mut i = 0;
    while i < grid.len() {
        if ok[i] {
            let s = i;
            while i + 1 < grid.len() && ok[i + 1] {
                i += 1;
            }
            runs.push((s, i));
        }
        i += 1;
    }
    let run = match pinned.filter(|&p| ok[p]) {
        Some(p) => *runs.iter().find(|(s, e)| *s <= p && p <= *e)?,
        None => *runs.iter().max_by(|a, b| {
            let w = |r: &(usize, usize)| grid[r.1] / grid[r.0];
            w(a).total_cmp(&w(b))
        })?,
    };
    let bisect = |mut good: f64, mut bad: f64| {
        while (good - bad).abs() > search.rel_tol * good.abs().max(bad.abs()) {
            let mid = (good * bad).sqrt();
            if stable(mid) {
                good = mid;
            } else {
                bad = mid;
            }
        }
        good
    };
    let (lo, lo_open) = if run.0 == 0 {
        (grid[0], true)
    } else {
        (bisect(grid[run.0], grid[run.0 - 1]), false)
    };
    let (hi, hi_open) = if run.1 + 1 == grid.len() {
        (grid[run.1], true)
    } else {
        (bisect(grid[run.1], grid[run.1 + 1]), false)
    };
    Some(Window {
        lo,
        hi,
        lo_open,
        hi_open,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The jump of one event as a dense matrix: the definition the row
    /// operations stand for.
    fn jump_matrix(m: &SampledModel, lay: &Layout, ev: Event, eps: f64) -> DMatrix<f64> {
        let mut j = DMatrix::identity(lay.n, lay.n);
        let copy = |j: &mut DMatrix<f64>, to: usize, from: usize| {
            j.row_mut(to).fill(0.0);
            j[(to, from)] = 1.0;
        };
        let translational = lay.trans.is_some();
        let attitude = lay.att.is_some();
        match ev {
            Event::Camera if translational => copy(&mut j, lay.t(Layout::CAM), lay.t(Layout::XI)),
            Event::Imu if attitude => {
                copy(&mut j, lay.a(Layout::IMU_TH), lay.a(Layout::TH));
                copy(&mut j, lay.a(Layout::IMU_OM), lay.a(Layout::OM));
            }
            Event::PositionCompute if translational => {
                for s in (1..=lay.mp).rev() {
                    copy(&mut j, lay.pslot(s), lay.pslot(s - 1));
                }
                let PositionGains { kx, kv, k1, .. } = m.position;
                let p0 = lay.pslot(0);
                j.row_mut(p0).fill(0.0);
                j[(p0, lay.t(Layout::CAM))] = (kx + 2.0 * k1) / kv;
                j[(p0, lay.t(Layout::Q))] = -2.0 * k1 / kv;
                j[(p0, lay.t(Layout::W))] = k1 / kv;
                copy(&mut j, lay.t(Layout::XH), lay.t(Layout::CAM));
            }
            Event::PositionRelease if translational => copy(&mut j, lay.set(), lay.pslot(lay.mp)),
            Event::AttitudeCompute => {
                for s in (1..=lay.ma).rev() {
                    copy(&mut j, lay.aslot(s), lay.aslot(s - 1));
                }
                let AttitudeGains { l, l1, l2, .. } = m.attitude;
                let k_om = (l1 + l2) / eps;
                let k_th = (l1 * l2 + 2.0 * l) / (eps * eps);
                let a0 = lay.aslot(0);
                j.row_mut(a0).fill(0.0);
                if attitude {
                    j[(a0, lay.a(Layout::IMU_OM))] = -k_om;
                    j[(a0, lay.a(Layout::IMU_TH))] = -k_th;
                }
                match lay.channel {
                    Channel::Lateral => j[(a0, lay.set())] = k_th / m.gravity_m_s2,
                    Channel::Vertical => j[(a0, lay.set())] = 1.0,
                    Channel::Yaw => {}
                }
            }
            Event::AttitudeRelease => copy(&mut j, lay.cmd(), lay.aslot(lay.ma)),
            _ => {}
        }
        j
    }

    /// `M = prod_k (J_k exp(A dt_k))` with dense matrices, per channel.
    /// Also the largest Frobenius norm of the partial products (and of `M`):
    /// the scale of the rounding.
    fn dense_monodromy(m: &SampledModel, eps: f64, timing: &Timing) -> Vec<(f64, DMatrix<f64>)> {
        let sched = m.schedule(timing);
        CHANNELS
            .iter()
            .map(|&ch| {
                let lay = Layout::new(ch, sched.mp, sched.ma);
                let a = m.flow_matrix(&lay);
                let flow = |dt_ps: i64| (&a * (dt_ps as f64 / PS)).exp();
                let mut prod = DMatrix::identity(lay.n, lay.n);
                let mut peak: f64 = 1.0;
                for (dt, evs) in &sched.steps {
                    prod = flow(*dt) * prod;
                    for ev in evs {
                        prod = jump_matrix(m, &lay, *ev, eps) * prod;
                    }
                    peak = peak.max(prod.norm());
                }
                prod = flow(sched.tail_ps) * prod;
                (prod.norm().max(peak), prod)
            })
            .collect()
    }

    fn dense_radius(ms: &[(f64, DMatrix<f64>)]) -> f64 {
        eigen::largest(ms.iter().map(|(_, m)| eigen::spectral_radius(m)))
    }

    fn model() -> SampledModel {
        SampledModel {
            position: PositionGains {
                kx: 1.0,
                kv: 1.0,
                k1: 1.0,
                yaw_rad: 0.0,
            },
            attitude: AttitudeGains {
                l: 10.0,
                l1: 5.0,
                l2: 10.0,
                eps: 0.1,
            },
            gravity_m_s2: 9.81,
        }
    }

    #[test]
    fn a_position_gain_that_nearly_overflows_the_monodromy_is_unstable() {
        // kv = f64::MIN_POSITIVE: gains ~1e308, a lateral and vertical monodromy with entries
        // past 2^1023. Their eigenvalues came back NaN, the radius 0, and the loop "stable"
        // for every eps where the yaw channel is (eps > 2.3: a window [2.3, 100]).
        let m = SampledModel {
            position: PositionGains {
                kv: f64::MIN_POSITIVE,
                ..model().position
            },
            ..model()
        };
        let timing = Timing {
            camera_hz: 50,
            imu_hz: 1000,
            position_hz: 50,
            attitude_hz: 1000,
            position_delay_s: 0.65e-3,
            attitude_delay_s: 0.4e-3,
        };
        let r = m.spectral_radius(10.0, &timing);
        assert!(r.is_nan() || r >= 1.0, "{r}");
        assert_eq!(m.window(&timing, &WindowSearch::default()), None);
    }

    #[test]
    fn the_monodromy_is_the_dense_product_of_its_steps() {
        let m = model();
        let base = Timing {
            camera_hz: 50,
            imu_hz: 1000,
            position_hz: 50,
            attitude_hz: 1000,
            position_delay_s: 0.0,
            attitude_delay_s: 0.0,
        };
        let timings = [
            base,
            base.with_delays(0.65e-3, 0.4e-3),
            base.with_delays(0.045, 2.3e-3),
            Timing {
                camera_hz: 30,
                imu_hz: 400,
                position_hz: 60,
                attitude_hz: 200,
                ..base
            }
            .with_delays(0.02, 1e-3),
            Timing::fast(2000),
        ];
        let mut verdicts = [0, 0];
        for timing in &timings {
            for eps in [0.01, 0.1, 0.5, 1.4, 2.5] {
                let (fast, _) = m.monodromy(eps, timing);
                let dense = dense_monodromy(&m, eps, timing);
                for (f, (scale, d)) in fast.iter().zip(&dense) {
                    // Relative to the monodromy, or to the partial products
                    // where they grow larger (a fast attitude loop at small
                    // eps): both products round at that scale.
                    let rel = (f - d).norm() / scale;
                    assert!(rel < 1e-12, "{timing:?} eps {eps}: {rel:e}");
                }
                // The radius of the whole dense monodromy (no deflation):
                // eigenvalues of these non-normal products move by up to
                // ~3e-11 relative with the product's rounding alone.
                let radius = dense_radius(&dense);
                let r = m.spectral_radius(eps, timing);
                assert!(
                    (r - radius).abs() < 1e-9 * radius,
                    "{timing:?} eps {eps}: {r} {radius}"
                );
                let stable = radius.is_finite() && radius < 1.0;
                assert_eq!(m.stable(eps, timing), stable, "{timing:?} eps {eps}");
                verdicts[usize::from(stable)] += 1;
            }
        }
        // Both verdicts are exercised.
        assert!(verdicts[0] > 0 && verdicts[1] > 0, "{verdicts:?}");
    }
}
