//! # Is a speed loop's PI stable and well damped?
//!
//! Speed-hold profiles (and the stopping ramp) close a loop on the crank speed: the
//! torque is the model's feedforward plus `kp * e + ki * integral(e)` of the speed
//! error `e` (see [`super::law`]). The feedforward does not change the loop's
//! stability; the gains do. A gain typed 100 times too large (issue 10 item 6:
//! `kp_nm_per_rad_s = 3.0` for 0.03) makes the loop oscillate at half the loop rate and
//! trip the drive within a second, so a profile's gains are judged here before the
//! daemon accepts them.
//!
//! ## The loop as it is analysed
//!
//! The plant is the crank with the inertia it presents to the motor,
//! `J(q) = H(q) + J_rotor` (the mechanism's generalized inertia over a crank turn plus
//! the rotor reflected through the gear). `J` varies by a factor of ~3.5 over a turn on
//! the reference prototype. The unstable modes a wrong gain excites are near half the
//! loop rate, hundreds of times faster than `J` changes at a few crank turns per
//! second, so the loop is judged "frozen" at each inertia `J` of the turn's range
//! `[J_min, J_max]` (both ends and points between). What the discrete-time loop has,
//! per period `T = 1 / rate`:
//!
//! - the drive's current loop, a first-order lag `tau_c = 1 / bw_c`
//!   ([`CURRENT_LOOP_BANDWIDTH_RAD_S`]), integrated exactly over the held command;
//! - the drive's encoder PLL, which makes the velocity the daemon reads: ODrive's
//!   `kp = 2 bw`, `ki = bw^2 / 4`, a critically damped double pole at `bw / 2`
//!   ([`ENCODER_PLL_BANDWIDTH_RAD_S`]);
//! - one period of pure delay ([`DELAY_PERIODS`]: the encoder sample the loop uses is
//!   up to a period old) on top of the hold's own half period;
//! - the PI exactly as [`super::law`] computes it: `u[k] = (kp + ki T) e[k] + I[k]`,
//!   `I[k+1] = I[k] + ki T e[k]`.
//!
//! The continuous part (crank, current lag, PLL) is discretized with a zero-order
//! hold (a matrix exponential), the delays and the PI are added as discrete states,
//! and the closed loop's poles are the eigenvalues of the resulting matrix. Friction
//! (which damps) and the limits (which only act at large errors) are left out.
//!
//! ## What is refused, and why these margins
//!
//! - **Damping**: every pole `z` must have a damping ratio `zeta >= 0.3`
//!   ([`MIN_DAMPING`]) for every `J` in the range, where `zeta = -ln|z| / |ln z|` (the
//!   continuous pole `s = ln(z) / T`). Below 0.3 a step rings with more than ~37 %
//!   overshoot, and small changes push it to instability. This implies `|z| < 1`.
//! - **Gain margin 2** (6 dB, [`GAIN_MARGIN`]): the loop must stay stable (`|z| < 1`)
//!   with twice the gain, i.e. with half the inertia. The model's inertia is an
//!   estimate (masses identified, rotor from a data sheet) and a drive's torque
//!   constant can be off by tens of percent; 6 dB is the textbook minimum.
//!
//! A `ki` of zero has no integrator: its state is then a constant (the bumpless start's
//! offset), not a mode, and is left out. `kp = ki = 0` is no feedback at all: the speed
//! is an undamped integrator (`z = 1`) and is refused.
//!
//! When gains are refused, [`kp_range`] and [`ki_max`] say what would pass, so the
//! message can name the bound.

use nalgebra::{DMatrix, Schur};

/// Least damping ratio of any closed-loop pole (dimensionless). 0.3: a step response
/// overshoots at most ~37 %; the classic lower bound for a loop that must not ring.
pub const MIN_DAMPING: f64 = 0.3;

/// The loop must stay stable with this many times the gain (6 dB; the model's
/// inertia and the drive's torque constant are estimates).
pub const GAIN_MARGIN: f64 = 2.0;

/// The drive's current (torque) loop bandwidth, rad/s: ODrive's default
/// `motor.config.current_control_bandwidth` (1000 rad/s, a 1 ms lag).
pub const CURRENT_LOOP_BANDWIDTH_RAD_S: f64 = 1000.0;

/// The drive's encoder PLL bandwidth, rad/s: ODrive's default
/// `encoder.config.bandwidth` (1000 rad/s). The velocity the drive sends is the PLL's.
pub const ENCODER_PLL_BANDWIDTH_RAD_S: f64 = 1000.0;

/// Periods of pure delay in the loop, besides the zero-order hold's half period: the
/// measurement is up to one period old (the drive sends its estimate every 1 ms at a
/// phase of its own; the estimator's model-based age compensation is not counted on).
/// The command goes out at the tick and the drive applies it within ~0.25 ms (one CAN
/// frame, one 8 kHz drive cycle), less than the compensation that is not counted.
pub const DELAY_PERIODS: usize = 1;

/// Inertias judged across `[J_min, J_max]` (both ends included, evenly spaced).
pub const INERTIA_POINTS: usize = 9;

/// Crank angles sampled for the inertia range over one turn (0.1 deg: H(q) is smooth).
pub const INERTIA_SAMPLES: usize = 3600;

/// The speed loop's plant and timing, what the gains are judged against.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SpeedLoop {
    /// Loop period, s (1 / `loop.rate_hz`).
    pub period_s: f64,
    /// Smallest inertia the motor sees over a crank turn, kg*m^2.
    pub inertia_min_kg_m2: f64,
    /// Largest inertia the motor sees over a crank turn, kg*m^2.
    pub inertia_max_kg_m2: f64,
    /// The drive's current-loop time constant, s (0: instantaneous).
    pub current_lag_s: f64,
    /// The drive's encoder PLL bandwidth, rad/s (0: the exact speed).
    pub pll_bandwidth_rad_s: f64,
    /// Whole periods of pure delay between the speed and the torque it causes (1 or
    /// 2; see [`DELAY_PERIODS`]).
    pub delay_periods: usize,
}

/// Why a speed loop could not be described.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum SpeedLoopError {
    /// The mechanism model failed at a crank angle.
    #[error("the model's inertia H(q) at {at_deg:.1} deg: {reason}")]
    Model {
        /// Crank angle, deg.
        at_deg: f64,
        /// The model's message.
        reason: String,
    },
    /// The resulting inertia or period is not a positive finite number.
    #[error("{what} = {value:e} is not a positive finite number")]
    NotPositive {
        /// Which quantity.
        what: &'static str,
        /// Its value.
        value: f64,
    },
}

impl SpeedLoop {
    /// The loop of a daemon at `rate_hz` driving `model` with `rotor_inertia_kg_m2`
    /// reflected to the crank, with ODrive's default current loop and PLL.
    pub fn from_model(
        model: &vscreen_model::Model,
        rotor_inertia_kg_m2: f64,
        rate_hz: f64,
    ) -> Result<SpeedLoop, SpeedLoopError> {
        let (mut lo, mut hi) = (f64::INFINITY, 0.0_f64);
        for k in 0..INERTIA_SAMPLES {
            let q = core::f64::consts::TAU * k as f64 / INERTIA_SAMPLES as f64;
            let h = model
                .terms(q)
                .map_err(|e| SpeedLoopError::Model {
                    at_deg: q.to_degrees(),
                    reason: e.to_string(),
                })?
                .h_kg_m2;
            lo = lo.min(h);
            hi = hi.max(h);
        }
        let s = SpeedLoop {
            period_s: 1.0 / rate_hz,
            inertia_min_kg_m2: lo + rotor_inertia_kg_m2,
            inertia_max_kg_m2: hi + rotor_inertia_kg_m2,
            current_lag_s: 1.0 / CURRENT_LOOP_BANDWIDTH_RAD_S,
            pll_bandwidth_rad_s: ENCODER_PLL_BANDWIDTH_RAD_S,
            delay_periods: DELAY_PERIODS,
        };
        for (what, value) in [
            ("the loop period", s.period_s),
            ("J_min", s.inertia_min_kg_m2),
            ("J_max", s.inertia_max_kg_m2),
        ] {
            if !(value.is_finite() && value > 0.0) {
                return Err(SpeedLoopError::NotPositive { what, value });
            }
        }
        Ok(s)
    }

    /// The reference prototype's model with no rotor at 1 kHz (the defaults of an
    /// empty daemon configuration): what a check without a configuration judges against.
    pub fn reference() -> SpeedLoop {
        let model = vscreen_model::Model::new(vscreen_model::Params::reference())
            .expect("the reference prototype's model builds");
        SpeedLoop::from_model(&model, 0.0, 1000.0)
            .expect("the reference prototype's inertia is positive")
    }

    /// The loop rate, Hz.
    pub fn rate_hz(&self) -> f64 {
        1.0 / self.period_s
    }

    /// The inertias judged: `INERTIA_POINTS` evenly spaced over `[J_min, J_max]`.
    fn inertias(&self) -> impl Iterator<Item = f64> + '_ {
        let (a, b) = (self.inertia_min_kg_m2, self.inertia_max_kg_m2);
        (0..INERTIA_POINTS).map(move |i| a + (b - a) * i as f64 / (INERTIA_POINTS - 1) as f64)
    }

    /// One line saying what the gains were judged against.
    pub fn describe(&self) -> String {
        format!(
            "the {} Hz loop ({} period(s) of delay, current loop {} ms, encoder PLL {} \
             rad/s) and J = {}..{} kg*m^2",
            num(self.rate_hz()),
            self.delay_periods,
            num(self.current_lag_s * 1e3),
            num(self.pll_bandwidth_rad_s),
            num(self.inertia_min_kg_m2),
            num(self.inertia_max_kg_m2)
        )
    }
}

/// A number for a message: 3 significant digits, in exponent form when tiny or huge
/// (never a 300-digit decimal).
pub fn num(x: f64) -> String {
    let a = x.abs();
    if x == 0.0 || !x.is_finite() {
        format!("{x}")
    } else if (1e-3..1e5).contains(&a) {
        let digits = (2 - a.log10().floor() as i32).max(0) as usize;
        let s = format!("{x:.digits$}");
        if s.contains('.') {
            s.trim_end_matches('0').trim_end_matches('.').to_string()
        } else {
            s
        }
    } else {
        format!("{x:.2e}")
    }
}

/// A closed-loop pole, z-plane.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Pole {
    /// Real part.
    pub re: f64,
    /// Imaginary part.
    pub im: f64,
}

impl Pole {
    /// |z|.
    pub fn radius(&self) -> f64 {
        self.re.hypot(self.im)
    }

    /// The damping ratio of the continuous pole `s = ln(z) / T`: `-ln|z| / |ln z|`.
    /// 1 for z = 0 (dead-beat) and for real z in (0, 1); <= 0 for |z| >= 1. NaN in,
    /// NaN out (and NaN passes no check).
    pub fn damping(&self) -> f64 {
        let r = self.radius();
        if r == 0.0 {
            return 1.0;
        }
        let ln_r = r.ln();
        let arg = self.im.atan2(self.re);
        let mag = ln_r.hypot(arg);
        if mag == 0.0 {
            return 0.0; // z = 1: an undamped integrator
        }
        -ln_r / mag
    }
}

/// The worst of the poles over the inertias judged.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Margins {
    /// Least damping ratio of any pole at any inertia in `[J_min, J_max]`.
    pub min_damping: f64,
    /// The inertia where that occurs, kg*m^2.
    pub min_damping_at_kg_m2: f64,
    /// Largest |z| at any inertia in `[J_min, J_max]`.
    pub max_radius: f64,
    /// Largest |z| with [`GAIN_MARGIN`] times the gain (inertias divided by it).
    pub max_radius_with_margin: f64,
}

impl Margins {
    /// True when the loop is stable, damped at least [`MIN_DAMPING`] and keeps its gain
    /// margin (false for any NaN).
    pub fn pass(&self) -> bool {
        self.min_damping >= MIN_DAMPING && self.max_radius_with_margin < 1.0
    }
}

/// The crank, current loop and PLL over one period with the command held (a
/// zero-order hold), at one inertia: `x[k+1] = ad x[k] + bd u[k]`, states `[w, tm, v,
/// vd]` (crank speed, motor torque, the PLL's velocity and its rate). A lag of zero
/// keeps its states as decoupled ones decaying to `e^-1` in a period: real poles
/// (0.37) that pass every check.
#[derive(Clone, Debug)]
struct Hold {
    ad: [[f64; 4]; 4],
    bd: [f64; 4],
    /// Which state the daemon measures: the PLL's `v`, or `w` without a PLL.
    measured: usize,
}

impl Hold {
    fn new(lp: &SpeedLoop, j: f64) -> Option<Hold> {
        // [[Ac, Bc], [0, 0]] * T, exponentiated: [[Ad, Bd], [0, 1]].
        let mut ac = DMatrix::<f64>::zeros(5, 5);
        if lp.current_lag_s > 0.0 {
            ac[(0, 1)] = 1.0 / j;
            ac[(1, 1)] = -1.0 / lp.current_lag_s;
            ac[(1, 4)] = 1.0 / lp.current_lag_s;
        } else {
            ac[(0, 4)] = 1.0 / j;
            ac[(1, 1)] = -1.0 / lp.period_s;
        }
        let pll = lp.pll_bandwidth_rad_s > 0.0;
        if pll {
            // ODrive's PLL: kp = 2 bw, ki = kp^2 / 4, so v / w = ki / (s^2 + kp s + ki).
            let pk = 2.0 * lp.pll_bandwidth_rad_s;
            let pi = 0.25 * pk * pk;
            ac[(2, 3)] = 1.0;
            ac[(3, 0)] = pi;
            ac[(3, 2)] = -pi;
            ac[(3, 3)] = -pk;
        } else {
            ac[(2, 2)] = -1.0 / lp.period_s;
            ac[(3, 3)] = -1.0 / lp.period_s;
        }
        let m = (ac * lp.period_s).exp();
        if m.iter().any(|x| !x.is_finite()) {
            return None;
        }
        let mut h = Hold {
            ad: [[0.0; 4]; 4],
            bd: [0.0; 4],
            measured: if pll { 2 } else { 0 },
        };
        for r in 0..4 {
            for c in 0..4 {
                h.ad[r][c] = m[(r, c)];
            }
            h.bd[r] = m[(r, 4)];
        }
        Some(h)
    }

    /// The discrete closed-loop state matrix with the PI and `delay` periods of delay.
    /// States: the four of the hold, the delay line `y1..yd` (`y1` = the measured speed
    /// one period ago), and the integrator `I` (absent when `ki = 0`). The PI acts on
    /// the oldest `yd`: `u = -(kp + ki T) yd + I` (the speed error about a reference is
    /// `-y`), `I' = I - ki T yd`. Where the delay sits (measurement or actuation) does not
    /// change the loop transfer `C(z) P(z) z^-d`, so all of it is on the measurement.
    fn closed_loop(&self, delay: usize, t: f64, kp: f64, ki: f64) -> DMatrix<f64> {
        let integ = ki != 0.0;
        let n = 4 + delay + usize::from(integ);
        let ii = 4 + delay; // the integrator's index
        let mut a = DMatrix::<f64>::zeros(n, n);
        // the input's coefficients in u: on the oldest measurement (or, without delay,
        // on the measured state itself) and on the integrator
        let (src, kq) = if delay == 0 {
            (self.measured, -(kp + ki * t))
        } else {
            (3 + delay, -(kp + ki * t))
        };
        for r in 0..4 {
            for c in 0..4 {
                a[(r, c)] = self.ad[r][c];
            }
            a[(r, src)] += self.bd[r] * kq;
            if integ {
                a[(r, ii)] += self.bd[r];
            }
        }
        if delay > 0 {
            a[(4, self.measured)] = 1.0;
            for i in 1..delay {
                a[(4 + i, 3 + i)] = 1.0;
            }
        }
        if integ {
            a[(ii, src)] = -ki * t;
            a[(ii, ii)] = 1.0;
        }
        a
    }
}

/// A speed loop prepared for judging many gains: the hold at each inertia judged, and
/// at each inertia divided by the gain margin.
#[derive(Clone, Debug)]
pub struct Judge {
    lp: SpeedLoop,
    /// (inertia, its hold) over `[J_min, J_max]`; `None`: could not be discretized.
    at: Vec<(f64, Option<Hold>)>,
    /// The same with the inertias divided by [`GAIN_MARGIN`].
    margin: Vec<Option<Hold>>,
}

impl Judge {
    /// Prepares `lp` (one matrix exponential per inertia judged).
    pub fn new(lp: &SpeedLoop) -> Judge {
        Judge {
            lp: *lp,
            at: lp.inertias().map(|j| (j, Hold::new(lp, j))).collect(),
            margin: lp
                .inertias()
                .map(|j| Hold::new(lp, j / GAIN_MARGIN))
                .collect(),
        }
    }

    /// The loop judged.
    pub fn speed_loop(&self) -> &SpeedLoop {
        &self.lp
    }

    /// The margins of the gains `kp` (N*m per rad/s) and `ki` (N*m per rad).
    pub fn margins(&self, kp: f64, ki: f64) -> Margins {
        let mut out = Margins {
            min_damping: f64::INFINITY,
            min_damping_at_kg_m2: self.lp.inertia_min_kg_m2,
            max_radius: 0.0,
            max_radius_with_margin: 0.0,
        };
        let (d, t) = (self.lp.delay_periods, self.lp.period_s);
        for ((j, hold), hold_margin) in self.at.iter().zip(&self.margin) {
            match hold
                .as_ref()
                .and_then(|h| eigen(h.closed_loop(d, t, kp, ki)))
            {
                Some(ps) => {
                    for p in ps {
                        let z = p.damping();
                        if z.is_nan() || z < out.min_damping {
                            out.min_damping = z;
                            out.min_damping_at_kg_m2 = *j;
                        }
                        out.max_radius = out.max_radius.max(p.radius());
                    }
                }
                None => {
                    out.min_damping = f64::NEG_INFINITY;
                    out.min_damping_at_kg_m2 = *j;
                    out.max_radius = f64::INFINITY;
                }
            }
            let r = hold_margin
                .as_ref()
                .and_then(|h| eigen(h.closed_loop(d, t, kp, ki)))
                .map_or(f64::INFINITY, |ps| {
                    ps.iter().map(Pole::radius).fold(0.0, f64::max)
                });
            out.max_radius_with_margin = out.max_radius_with_margin.max(r);
        }
        out
    }

    /// True when `kp`, `ki` pass (finite, non-negative and [`Margins::pass`]).
    pub fn acceptable(&self, kp: f64, ki: f64) -> bool {
        kp.is_finite() && ki.is_finite() && kp >= 0.0 && ki >= 0.0 && self.margins(kp, ki).pass()
    }
}

/// The eigenvalues of `a`, or `None` when they cannot be computed (entries not finite,
/// or the iteration does not converge): treated as unstable.
fn eigen(a: DMatrix<f64>) -> Option<Vec<Pole>> {
    if a.iter().any(|x| !x.is_finite()) {
        return None;
    }
    let schur = Schur::try_new(a, f64::EPSILON, 10_000)?;
    let p: Vec<Pole> = schur
        .complex_eigenvalues()
        .iter()
        .map(|c| Pole { re: c.re, im: c.im })
        .collect();
    if p.iter().any(|p| !(p.re.is_finite() && p.im.is_finite())) {
        return None;
    }
    Some(p)
}

/// The closed loop's poles at inertia `j_kg_m2` (see the module docs for the loop).
/// `None` when they cannot be computed: treat as unstable.
pub fn poles(lp: &SpeedLoop, j_kg_m2: f64, kp: f64, ki: f64) -> Option<Vec<Pole>> {
    let h = Hold::new(lp, j_kg_m2)?;
    eigen(h.closed_loop(lp.delay_periods, lp.period_s, kp, ki))
}

/// The margins of `kp`, `ki` on `lp` (see [`Judge::margins`]).
pub fn margins(lp: &SpeedLoop, kp: f64, ki: f64) -> Margins {
    Judge::new(lp).margins(kp, ki)
}

/// The largest kp worth trying: a loop gain `kp T / J_max` of 10 is far past any
/// delayed loop's limit (a pure gain with one period of delay is unstable above 1).
fn kp_ceiling(lp: &SpeedLoop) -> f64 {
    10.0 * lp.inertia_max_kg_m2 / lp.period_s
}

/// Bisects between a passing `good` and a failing `bad` argument of `pass`.
fn bisect(mut good: f64, mut bad: f64, pass: impl Fn(f64) -> bool) -> f64 {
    for _ in 0..30 {
        let mid = 0.5 * (good + bad);
        if pass(mid) {
            good = mid;
        } else {
            bad = mid;
        }
    }
    good
}

/// The range of kp that passes with this `ki`, `(lowest, highest)`, N*m per rad/s;
/// `None` if no kp does. Found on a log grid over 8 decades below [`kp_ceiling`], then
/// refined by bisection (for messages, not for the loop).
pub fn kp_range(judge: &Judge, ki: f64) -> Option<(f64, f64)> {
    let top = kp_ceiling(judge.speed_loop());
    const N: usize = 48;
    let grid: Vec<f64> = (0..=N)
        .map(|i| top * 10f64.powf(-8.0 * (1.0 - i as f64 / N as f64)))
        .collect();
    let pass = |kp: f64| judge.acceptable(kp, ki);
    let ok: Vec<bool> = grid.iter().map(|&kp| pass(kp)).collect();
    let first = ok.iter().position(|&b| b)?;
    let last = ok.iter().rposition(|&b| b)?;
    let lo = match first {
        0 if pass(0.0) => 0.0,
        0 => bisect(grid[0], 0.0, pass),
        i => bisect(grid[i], grid[i - 1], pass),
    };
    let hi = if last == N {
        grid[N]
    } else {
        bisect(grid[last], grid[last + 1], pass)
    };
    Some((lo, hi))
}

/// The largest ki that passes with this `kp`, N*m per rad; `None` if even `ki = 0`
/// fails.
pub fn ki_max(judge: &Judge, kp: f64) -> Option<f64> {
    let pass = |ki: f64| judge.acceptable(kp, ki);
    if !pass(0.0) {
        return None;
    }
    let lp = judge.speed_loop();
    // a loop gain ki T^2 / J_max of 10 is past any limit, as for kp; then down by
    // decades to a passing value, then bisect
    let mut bad = 10.0 * lp.inertia_max_kg_m2 / (lp.period_s * lp.period_s);
    while bad > 1e-12 && !pass(bad * 0.1) {
        bad *= 0.1;
    }
    let good = if pass(bad * 0.1) { bad * 0.1 } else { 0.0 };
    Some(bisect(good, bad, pass))
}

/// Why gains were refused: the words for the message, naming the bound.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum GainError {
    /// kp is outside the passing range.
    #[error(
        "kp = {kp} N*m*s/rad is {side} the bound {bound} N*m*s/rad ({range}) for {plant}: {why}",
        kp = num(*.kp), bound = num(*.bound)
    )]
    Kp {
        /// The gain found.
        kp: f64,
        /// "above" or "below".
        side: &'static str,
        /// The bound crossed.
        bound: f64,
        /// The passing range in words (with which ki).
        range: String,
        /// What was judged against.
        plant: String,
        /// What the poles say.
        why: String,
    },
    /// ki is too large for this kp (kp alone passes).
    #[error(
        "ki = {ki} N*m/rad is above the bound {bound} N*m/rad for kp = {kp} N*m*s/rad and \
         {plant}: {why}",
        ki = num(*.ki), kp = num(*.kp), bound = num(*.bound)
    )]
    Ki {
        /// The integral gain found.
        ki: f64,
        /// The proportional gain it was judged with.
        kp: f64,
        /// The largest passing ki with this kp.
        bound: f64,
        /// What was judged against.
        plant: String,
        /// What the poles say.
        why: String,
    },
}

impl GainError {
    /// True when the proportional gain is the one to change.
    pub fn is_kp(&self) -> bool {
        matches!(self, GainError::Kp { .. })
    }

    /// The bound the message names (kp's or ki's).
    pub fn bound(&self) -> f64 {
        match self {
            GainError::Kp { bound, .. } | GainError::Ki { bound, .. } => *bound,
        }
    }
}

/// What the poles say about a failing pair, in words.
fn why(m: &Margins) -> String {
    if m.max_radius.is_nan() || m.max_radius >= 1.0 {
        if m.max_radius.is_finite() {
            format!("unstable, poles |z| = {}", num(m.max_radius))
        } else {
            "unstable, the loop gain is beyond evaluation".into()
        }
    } else if m.min_damping.is_nan() || m.min_damping < MIN_DAMPING {
        format!(
            "damping ratio {} at J = {} kg*m^2, below the minimum {MIN_DAMPING} (poles |z| = {})",
            num(m.min_damping),
            num(m.min_damping_at_kg_m2),
            num(m.max_radius)
        )
    } else {
        format!(
            "unstable with {GAIN_MARGIN}x the gain (poles |z| = {}): less than the \
             {GAIN_MARGIN}x gain margin",
            num(m.max_radius_with_margin)
        )
    }
}

/// Judges a speed loop's gains: `Ok(margins)` when stable, damped at least
/// [`MIN_DAMPING`] over the whole inertia range and with a gain margin of
/// [`GAIN_MARGIN`]; otherwise the error names the bound: the kp range for this ki when
/// kp is outside it, else the largest ki for this kp; when no kp passes with this ki,
/// the kp range without integral action. Gains must be finite and >= 0 (checked
/// before; a non-finite one fails as "beyond evaluation").
pub fn check_gains(judge: &Judge, kp: f64, ki: f64) -> Result<Margins, GainError> {
    let m = judge.margins(kp, ki);
    if m.pass() && kp.is_finite() && ki.is_finite() {
        return Ok(m);
    }
    let plant = judge.speed_loop().describe();
    let why = why(&m);
    let kp_error = |lo: f64, hi: f64, range: String| GainError::Kp {
        kp,
        side: if kp > hi { "above" } else { "below" },
        bound: if kp > hi { hi } else { lo },
        range,
        plant: plant.clone(),
        why: why.clone(),
    };
    let ki_words = num(ki);
    // a range whose low end is next to nothing reads as an upper bound
    let span = |lo: f64, hi: f64| {
        if lo < 1e-6 * hi {
            format!("kp <= {}", num(hi))
        } else {
            format!("kp = {}..{}", num(lo), num(hi))
        }
    };
    match kp_range(judge, ki) {
        Some((lo, hi)) if !(lo..=hi).contains(&kp) => Err(kp_error(
            lo,
            hi,
            format!(
                "with ki = {ki_words} N*m/rad the loop passes for {}",
                span(lo, hi)
            ),
        )),
        Some(_) => Err(GainError::Ki {
            ki,
            kp,
            bound: ki_max(judge, kp).unwrap_or(0.0),
            plant: plant.clone(),
            why: why.clone(),
        }),
        None => match (judge.acceptable(kp, 0.0), kp_range(judge, 0.0)) {
            (true, _) => Err(GainError::Ki {
                ki,
                kp,
                bound: ki_max(judge, kp).unwrap_or(0.0),
                plant: plant.clone(),
                why: why.clone(),
            }),
            (false, Some((lo, hi))) => Err(kp_error(
                lo,
                hi,
                format!(
                    "no kp passes with ki = {ki_words} N*m/rad; without integral action \
                     {} does",
                    span(lo, hi)
                ),
            )),
            (false, None) => Err(kp_error(0.0, 0.0, "no gains pass on this loop".to_string())),
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A loop with no lags: what the hand derivations below describe.
    fn bare(j: f64, t: f64, delay_periods: usize) -> SpeedLoop {
        SpeedLoop {
            period_s: t,
            inertia_min_kg_m2: j,
            inertia_max_kg_m2: j,
            current_lag_s: 0.0,
            pll_bandwidth_rad_s: 0.0,
            delay_periods,
        }
    }

    fn radius(lp: &SpeedLoop, j: f64, kp: f64, ki: f64) -> f64 {
        poles(lp, j, kp, ki)
            .unwrap()
            .iter()
            .map(Pole::radius)
            .fold(0.0, f64::max)
    }

    /// A pure gain K = kp T / J on the crank with d periods of delay has the
    /// characteristic polynomial z^d (z - 1) + K. Jury's test by hand: d = 0 is stable
    /// for K < 2; d = 1 (z^2 - z + K) for K < 1; d = 2 (z^3 - z^2 + K: |a0| < 1 and
    /// |a0^2 - 1| > |a0 a2 - a1|, i.e. 1 - K^2 > K) for K < (sqrt 5 - 1) / 2.
    #[test]
    fn a_pure_gain_is_stable_up_to_jurys_bound() {
        let (j, t) = (2e-4, 1e-3);
        for (d, k_crit) in [(0, 2.0), (1, 1.0), (2, (5f64.sqrt() - 1.0) / 2.0)] {
            let lp = bare(j, t, d);
            let kp_crit = k_crit * j / t;
            let below = radius(&lp, j, 0.99 * kp_crit, 0.0);
            let above = radius(&lp, j, 1.01 * kp_crit, 0.0);
            assert!(below < 1.0 && above > 1.0, "d {d}: {below} {above}");
        }
    }

    /// d = 1, pure gain: z^2 - z + K = 0 has, for K > 1/4, |z| = sqrt K and
    /// arg z = atan(sqrt(4K - 1)); zeta = -ln|z| / |ln z| by hand for K = 0.5:
    /// |z| = 0.7071, arg = pi/4, zeta = 0.3466 / hypot(0.3466, 0.7854) = 0.4037.
    #[test]
    fn damping_by_hand() {
        let (j, t) = (2e-4, 1e-3);
        let lp = bare(j, t, 1);
        let m = margins(&lp, 0.5 * j / t, 0.0);
        assert!((m.min_damping - 0.4037).abs() < 1e-3, "{m:?}");
        assert!((m.max_radius - 0.5f64.sqrt()).abs() < 1e-9, "{m:?}");
        // and the pole helper itself on the edge cases
        assert_eq!(Pole { re: 0.0, im: 0.0 }.damping(), 1.0);
        assert_eq!(Pole { re: 0.5, im: 0.0 }.damping(), 1.0);
        assert_eq!(Pole { re: 1.0, im: 0.0 }.damping(), 0.0);
        assert!(Pole { re: -1.2, im: 0.0 }.damping() < 0.0);
        assert!(Pole {
            re: f64::NAN,
            im: 0.0
        }
        .damping()
        .is_nan());
    }

    /// The integrator with a pure gain and no delay: the closed loop is
    /// z^2 - (2 - Kp - Ki) z + (1 - Kp) with Kp = kp T / J, Ki = ki T^2 / J, which is
    /// stable (Jury, second order) iff 1 - Kp < 1, 1 + (2 - Kp - Ki) + 1 - Kp > 0 and
    /// Ki > 0: 0 < Kp and 2 Kp + Ki < 4.
    #[test]
    fn the_pi_without_delay_matches_the_second_order_jury_test() {
        let (j, t) = (2e-4, 1e-3);
        let lp = bare(j, t, 0);
        let kp = 1.2 * j / t; // Kp = 1.2: Ki must stay below 1.6
        let ki_crit = 1.6 * j / (t * t);
        assert!(radius(&lp, j, kp, 0.99 * ki_crit) < 1.0);
        assert!(radius(&lp, j, kp, 1.01 * ki_crit) > 1.0);
    }

    /// The full loop (current lag, PLL, delay) simulated in the time domain with its
    /// own code (small Euler substeps of the ODEs, the PI at each tick): a speed
    /// disturbance dies out just below the stability bound found from the eigenvalues
    /// and grows just above it. This checks the ZOH discretization and the matrix.
    #[test]
    fn the_eigenvalue_bound_matches_a_time_domain_simulation() {
        let lp = SpeedLoop {
            period_s: 1e-3,
            inertia_min_kg_m2: 1.5e-4,
            inertia_max_kg_m2: 1.5e-4,
            current_lag_s: 1e-3,
            pll_bandwidth_rad_s: 1000.0,
            delay_periods: 1,
        };
        let (j, ki) = (1.5e-4, 0.25);
        let kp_crit = bisect(0.0, 1.0, |kp| radius(&lp, j, kp, ki) < 1.0);
        assert!(kp_crit > 1e-3 && kp_crit < 0.5, "{kp_crit}");
        let growth = |kp: f64| -> f64 {
            let t = lp.period_s;
            let sub = 2000;
            let h = t / sub as f64;
            let (pk, pi) = (2.0 * lp.pll_bandwidth_rad_s, 1e6);
            let (mut w, mut tm, mut v, mut vd) = (1.0, 0.0, 0.0, 0.0);
            let mut delayed = 0.0; // the measurement of the previous tick
            let mut integ = 0.0;
            let peak = |n: usize, w: f64, acc: &mut [f64; 2]| {
                let i = usize::from(n >= 300);
                acc[i] = acc[i].max(w.abs());
            };
            let mut acc = [0.0f64; 2];
            for n in 0..400 {
                let e = -delayed;
                let u = kp * e + integ + ki * e * t;
                integ += ki * e * t;
                delayed = v;
                for _ in 0..sub {
                    let dw = tm / j;
                    let dtm = (u - tm) / lp.current_lag_s;
                    let dv = vd;
                    let dvd = pi * (w - v) - pk * vd;
                    w += h * dw;
                    tm += h * dtm;
                    v += h * dv;
                    vd += h * dvd;
                }
                peak(n, w, &mut acc);
            }
            acc[1] / acc[0]
        };
        let (below, above) = (growth(0.9 * kp_crit), growth(1.1 * kp_crit));
        assert!(
            below < 0.5 && above > 2.0,
            "kp_crit {kp_crit}: {below} {above}"
        );
    }

    /// The reference prototype at 1 kHz: the shipped gains (kp 0.02, ki 0.2) pass; the
    /// issue's typos (kp 3.0, kp = ki = f64::MAX) are refused naming a kp bound that
    /// itself passes (and 10 % more does not).
    #[test]
    fn the_reference_loop_passes_the_shipped_gains_and_names_the_bound_for_typos() {
        let judge = Judge::new(&SpeedLoop::reference());
        let m = check_gains(&judge, 0.02, 0.2).expect("the shipped gains");
        assert!(m.min_damping >= MIN_DAMPING && m.max_radius_with_margin < 1.0);
        for (kp, ki) in [(3.0, 0.2), (f64::MAX, f64::MAX)] {
            let e = check_gains(&judge, kp, ki).unwrap_err();
            assert!(e.is_kp(), "{e}");
            let msg = e.to_string();
            assert!(msg.contains("above the bound"), "{msg}");
            assert!(msg.contains("1000 Hz loop"), "{msg}");
            let b = e.bound();
            let ki_b = if ki < 1e300 { ki } else { 0.0 };
            assert!(judge.acceptable(b, ki_b), "{msg}");
            assert!(!judge.acceptable(1.1 * b, ki_b), "{msg}");
        }
        // kp = ki = 0: no feedback, an undamped integrator
        assert!(check_gains(&judge, 0.0, 0.0).is_err());
        // an integral gain too large for a good kp names ki's bound
        let e = check_gains(&judge, 0.015, 50.0).unwrap_err();
        assert!(!e.is_kp() || e.to_string().contains("no kp passes"), "{e}");
    }

    #[test]
    fn numbers_in_messages_are_short() {
        assert_eq!(num(5e-324), "4.94e-324");
        assert_eq!(num(f64::MAX), "1.80e308");
        assert_eq!(num(0.016934), "0.0169");
        assert_eq!(num(1000.0), "1000");
        assert_eq!(num(2.5), "2.5");
        assert_eq!(num(0.0), "0");
    }
}
