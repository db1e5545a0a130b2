//! Time integration of the crank's equation of motion `qdd = f(t, q, qd)`.
//!
//! - [`Method::Euler`] is the paper's scheme, Eq. (15), exactly as written:
//!   `qd_{i+1} = qd_i + qdd_i dt`, `q_{i+1} = q_i + qd_i dt + qdd_i dt^2 / 2`
//!   (first order: the velocity update is explicit Euler).
//! - [`Method::Rk4`] is the classical fourth-order Runge-Kutta on `(q, qd)`.
//! - [`dopri45`] is an adaptive Dormand-Prince 5(4) with error control, for studies
//!   where the step should follow the dynamics.
//!
//! The drive torque is held constant over each step (zero-order hold, as a digital drive
//! applies it); a [`TorqueSource`] is asked for it once per step, at the step's start.
//!
//! Nothing here allocates: [`Stepper`] is `Copy` and works on any [`Dynamics`], so the
//! plant simulator and the controller can drive their own systems with it.
//!
//! Coulomb friction and zero speed: the steppers integrate the model as written; when a
//! fixed step carries `qd` across zero under Coulomb friction, the next step sees the
//! friction reversed, so a coasting crank ends in a small limit cycle of amplitude
//! ~`coulomb * dt / H` around `qd = 0` instead of sticking. [`Stepper::step`] removes
//! that chatter: if a step changes the sign of `qd` while the system reports that it
//! would stick there ([`Dynamics::sticks`]), the step ends with `qd = 0`.

use core::str::FromStr;

use crate::model::{Model, ModelError, PlatformState};

/// Time and crank state.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct State {
    /// Time, s.
    pub t_s: f64,
    /// Crank angle, rad.
    pub q_rad: f64,
    /// Crank speed, rad/s.
    pub qd_rad_s: f64,
}

/// Fixed-step integration method.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Method {
    /// The paper's Eq. (15).
    Euler,
    /// Classical Runge-Kutta, fourth order.
    Rk4,
}

/// An integration method name that is neither `euler` nor `rk4`.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown integration method {0:?}: expected \"euler\" or \"rk4\"")]
pub struct ParseMethodError(pub String);

impl FromStr for Method {
    type Err = ParseMethodError;
    /// Case-insensitive `euler` or `rk4`.
    fn from_str(s: &str) -> Result<Method, ParseMethodError> {
        match s.trim().to_ascii_lowercase().as_str() {
            "euler" => Ok(Method::Euler),
            "rk4" => Ok(Method::Rk4),
            _ => Err(ParseMethodError(s.to_string())),
        }
    }
}

impl core::fmt::Display for Method {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(match self {
            Method::Euler => "euler",
            Method::Rk4 => "rk4",
        })
    }
}

/// A second-order system `qdd = f(t, q, qd)` that a [`Stepper`] can integrate.
pub trait Dynamics {
    /// The acceleration, rad/s^2.
    fn qdd_rad_s2(&self, t_s: f64, q_rad: f64, qd_rad_s: f64) -> Result<f64, ModelError>;

    /// Whether the system, at rest at `(t, q)`, would stay at rest (static friction holds
    /// it). Default: never.
    fn sticks(&self, _t_s: f64, _q_rad: f64) -> Result<bool, ModelError> {
        Ok(false)
    }
}

/// The mechanism under a constant drive torque: the [`Dynamics`] the tools integrate.
#[derive(Debug, Clone, Copy)]
pub struct Driven<'a> {
    /// The model.
    pub model: &'a Model,
    /// Drive torque at R1, N*m.
    pub tau_nm: f64,
}

impl Dynamics for Driven<'_> {
    #[inline]
    fn qdd_rad_s2(&self, _t_s: f64, q_rad: f64, qd_rad_s: f64) -> Result<f64, ModelError> {
        self.model.forward(q_rad, qd_rad_s, self.tau_nm)
    }

    fn sticks(&self, _t_s: f64, q_rad: f64) -> Result<bool, ModelError> {
        let c = self.model.params().friction.coulomb_nm;
        if c == 0.0 {
            return Ok(false);
        }
        let t = self.model.terms(q_rad)?;
        Ok((self.tau_nm - t.g_nm).abs() <= c)
    }
}

/// A fixed-step integrator, reusable without allocation.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Stepper {
    /// The method.
    pub method: Method,
}

fn check_dt(dt_s: f64) -> Result<(), ModelError> {
    if !dt_s.is_finite() {
        return Err(ModelError::NonFinite {
            what: "dt_s",
            value: dt_s,
        });
    }
    if dt_s <= 0.0 {
        return Err(ModelError::InvalidArgument {
            what: "dt_s",
            value: dt_s,
            expected: "a positive time step in seconds",
        });
    }
    Ok(())
}

fn check_state(s: &State) -> Result<(), ModelError> {
    for (what, v) in [("t_s", s.t_s), ("q_rad", s.q_rad), ("qd_rad_s", s.qd_rad_s)] {
        if !v.is_finite() {
            return Err(ModelError::NonFinite { what, value: v });
        }
    }
    Ok(())
}

impl Stepper {
    /// A stepper with the given method.
    pub const fn new(method: Method) -> Stepper {
        Stepper { method }
    }

    /// Advance `state` by `dt_s`. Returns qdd at the start of the step (rad/s^2). On
    /// error the state is left unchanged.
    #[inline]
    pub fn step<D: Dynamics>(
        &self,
        sys: &D,
        state: &mut State,
        dt_s: f64,
    ) -> Result<f64, ModelError> {
        check_dt(dt_s)?;
        check_state(state)?;
        let qdd0 = sys.qdd_rad_s2(state.t_s, state.q_rad, state.qd_rad_s)?;
        self.step_from(sys, state, dt_s, qdd0)?;
        Ok(qdd0)
    }

    /// The step body, given qdd at the start already evaluated.
    #[inline]
    fn step_from<D: Dynamics>(
        &self,
        sys: &D,
        state: &mut State,
        dt_s: f64,
        qdd0: f64,
    ) -> Result<(), ModelError> {
        let State {
            t_s: t,
            q_rad: q,
            qd_rad_s: qd,
        } = *state;
        let h = dt_s;
        let (q1, qd1) = match self.method {
            Method::Euler => (q + qd * h + 0.5 * qdd0 * h * h, qd + qdd0 * h),
            Method::Rk4 => {
                let k1q = qd;
                let k1v = qdd0;
                let k2q = qd + 0.5 * h * k1v;
                let k2v = sys.qdd_rad_s2(t + 0.5 * h, q + 0.5 * h * k1q, k2q)?;
                let k3q = qd + 0.5 * h * k2v;
                let k3v = sys.qdd_rad_s2(t + 0.5 * h, q + 0.5 * h * k2q, k3q)?;
                let k4q = qd + h * k3v;
                let k4v = sys.qdd_rad_s2(t + h, q + h * k3q, k4q)?;
                (
                    q + h / 6.0 * (k1q + 2.0 * k2q + 2.0 * k3q + k4q),
                    qd + h / 6.0 * (k1v + 2.0 * k2v + 2.0 * k3v + k4v),
                )
            }
        };
        let mut qd1 = qd1;
        if qd != 0.0 && qd1 != 0.0 && (qd1 > 0.0) != (qd > 0.0) && sys.sticks(t + h, q1)? {
            qd1 = 0.0;
        }
        if !q1.is_finite() || !qd1.is_finite() {
            return Err(ModelError::NonFinite {
                what: "integrated state",
                value: if q1.is_finite() { qd1 } else { q1 },
            });
        }
        *state = State {
            t_s: t + h,
            q_rad: q1,
            qd_rad_s: qd1,
        };
        Ok(())
    }
}

/// One step of the mechanism under a constant torque `tau_nm` (N*m) for `dt_s`.
/// Returns qdd at the start of the step, rad/s^2.
pub fn step(
    model: &Model,
    state: &mut State,
    tau_nm: f64,
    dt_s: f64,
    method: Method,
) -> Result<f64, ModelError> {
    Stepper::new(method).step(&Driven { model, tau_nm }, state, dt_s)
}

/// Where the drive torque of a simulation comes from: a constant (`f64`) or any
/// `FnMut(t_s, q_rad, qd_rad_s) -> tau_nm`, asked once per step (zero-order hold).
pub trait TorqueSource {
    /// The torque for the step starting at `(t, q, qd)`, N*m.
    fn torque_nm(&mut self, t_s: f64, q_rad: f64, qd_rad_s: f64) -> f64;
}

impl TorqueSource for f64 {
    #[inline]
    fn torque_nm(&mut self, _t_s: f64, _q_rad: f64, _qd_rad_s: f64) -> f64 {
        *self
    }
}

impl<F: FnMut(f64, f64, f64) -> f64> TorqueSource for F {
    #[inline]
    fn torque_nm(&mut self, t_s: f64, q_rad: f64, qd_rad_s: f64) -> f64 {
        self(t_s, q_rad, qd_rad_s)
    }
}

/// One recorded instant of a simulation.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Sample {
    /// Time and crank state.
    pub state: State,
    /// Crank acceleration at this instant under `tau_nm`, rad/s^2.
    pub qdd_rad_s2: f64,
    /// Drive torque applied from this instant over the next step, N*m.
    pub tau_nm: f64,
    /// The platform's motion at this instant.
    pub platform: PlatformState,
}

/// Integrate from `initial` to `t_end_s` with fixed step `dt_s`, calling `on_sample`
/// with the state at the start of every step and once more at the end (so `n + 1`
/// samples for `n` steps; the last step is shortened to land exactly on `t_end_s`).
/// Times are computed as `t0 + k dt` (no accumulated rounding). Returns the final state.
/// No allocation.
pub fn simulate<T: TorqueSource, F: FnMut(&Sample)>(
    model: &Model,
    initial: State,
    mut torque: T,
    dt_s: f64,
    t_end_s: f64,
    method: Method,
    mut on_sample: F,
) -> Result<State, ModelError> {
    check_dt(dt_s)?;
    check_state(&initial)?;
    if !t_end_s.is_finite() {
        return Err(ModelError::NonFinite {
            what: "t_end_s",
            value: t_end_s,
        });
    }
    if t_end_s < initial.t_s {
        return Err(ModelError::InvalidArgument {
            what: "t_end_s",
            value: t_end_s,
            expected: "an end time not before the initial time",
        });
    }
    let span = t_end_s - initial.t_s;
    // Round to the nearest whole number of steps when the span is one to within
    // rounding (0.15 / 1e-4 = 1500.0000000000002), otherwise one extra short step.
    let ratio = span / dt_s;
    let n = if (ratio - ratio.round()).abs() <= 1e-9 * ratio.max(1.0) {
        ratio.round() as u64
    } else {
        ratio.ceil() as u64
    };
    let stepper = Stepper::new(method);
    let mut state = initial;
    for k in 0..n {
        let tau = torque.torque_nm(state.t_s, state.q_rad, state.qd_rad_s);
        if !tau.is_finite() {
            return Err(ModelError::NonFinite {
                what: "tau_nm",
                value: tau,
            });
        }
        let (qdd, platform) = model.forward_full(state.q_rad, state.qd_rad_s, tau)?;
        on_sample(&Sample {
            state,
            qdd_rad_s2: qdd,
            tau_nm: tau,
            platform,
        });
        let t_next = if k + 1 == n {
            t_end_s
        } else {
            initial.t_s + (k + 1) as f64 * dt_s
        };
        let h = t_next - state.t_s;
        if h > 0.0 {
            stepper.step_from(&Driven { model, tau_nm: tau }, &mut state, h, qdd)?;
        }
        state.t_s = t_next;
    }
    let tau = torque.torque_nm(state.t_s, state.q_rad, state.qd_rad_s);
    let tau = if tau.is_finite() { tau } else { 0.0 };
    let (qdd, platform) = model.forward_full(state.q_rad, state.qd_rad_s, tau)?;
    on_sample(&Sample {
        state,
        qdd_rad_s2: qdd,
        tau_nm: tau,
        platform,
    });
    Ok(state)
}

/// Settings of the adaptive Dormand-Prince 5(4) integrator.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdaptiveConfig {
    /// Relative tolerance on `(q, qd)`.
    pub rtol: f64,
    /// Absolute tolerance on `q` (rad) and `qd` (rad/s).
    pub atol: f64,
    /// First trial step, s.
    pub dt0_s: f64,
    /// Largest step, s.
    pub dt_max_s: f64,
    /// Smallest step before giving up, s.
    pub dt_min_s: f64,
    /// Most trial steps (accepted + rejected) before giving up with
    /// [`ModelError::StepLimit`]. A guard, not a tuning knob: a broken error estimate (or
    /// dynamics far stiffer than expected) shrinks the step until the run would take
    /// hours; this turns that into a prompt error. The paper's case at rtol 1e-13 takes
    /// 199 steps; a smooth run at `dt_max_s` takes `duration / dt_max_s`.
    pub max_steps: u64,
}

impl Default for AdaptiveConfig {
    fn default() -> Self {
        AdaptiveConfig {
            rtol: 1e-10,
            atol: 1e-12,
            dt0_s: 1e-4,
            dt_max_s: 1e-2,
            dt_min_s: 1e-12,
            // ~3 s of work in a release build; 10 000 s of smooth motion at dt_max.
            max_steps: 1_000_000,
        }
    }
}

/// Statistics of an adaptive run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct AdaptiveStats {
    /// Accepted steps.
    pub accepted: u64,
    /// Rejected trial steps.
    pub rejected: u64,
}

/// Integrate `sys` from `state` to `t_end_s` with the adaptive Dormand-Prince 5(4)
/// method (local extrapolation: the 5th-order solution is propagated), calling
/// `on_step` after each accepted step. No allocation. Meant for smooth dynamics: it has
/// no stick rule for Coulomb friction (near `qd = 0` the step shrinks to follow the
/// friction's sign flips, and the run may end with an `InvalidArgument` on `dt_s`); use
/// [`Stepper`] there.
pub fn dopri45<D: Dynamics, F: FnMut(&State)>(
    sys: &D,
    state: &mut State,
    t_end_s: f64,
    cfg: &AdaptiveConfig,
    mut on_step: F,
) -> Result<AdaptiveStats, ModelError> {
    check_state(state)?;
    check_dt(cfg.dt0_s)?;
    check_dt(cfg.dt_max_s)?;
    check_dt(cfg.dt_min_s)?;
    if !(cfg.rtol > 0.0 && cfg.rtol.is_finite()) {
        return Err(ModelError::InvalidArgument {
            what: "rtol",
            value: cfg.rtol,
            expected: "a positive finite relative tolerance",
        });
    }
    if !(cfg.atol > 0.0 && cfg.atol.is_finite()) {
        return Err(ModelError::InvalidArgument {
            what: "atol",
            value: cfg.atol,
            expected: "a positive finite absolute tolerance",
        });
    }
    if !t_end_s.is_finite() || t_end_s < state.t_s {
        return Err(ModelError::InvalidArgument {
            what: "t_end_s",
            value: t_end_s,
            expected: "a finite end time not before the initial time",
        });
    }
    // Dormand-Prince coefficients (Hairer, Norsett, Wanner, Solving ODEs I, Table 5.2).
    const C: [f64; 7] = [0.0, 0.2, 0.3, 0.8, 8.0 / 9.0, 1.0, 1.0];
    const A: [[f64; 6]; 7] = [
        [0.0; 6],
        [0.2, 0.0, 0.0, 0.0, 0.0, 0.0],
        [3.0 / 40.0, 9.0 / 40.0, 0.0, 0.0, 0.0, 0.0],
        [44.0 / 45.0, -56.0 / 15.0, 32.0 / 9.0, 0.0, 0.0, 0.0],
        [
            19372.0 / 6561.0,
            -25360.0 / 2187.0,
            64448.0 / 6561.0,
            -212.0 / 729.0,
            0.0,
            0.0,
        ],
        [
            9017.0 / 3168.0,
            -355.0 / 33.0,
            46732.0 / 5247.0,
            49.0 / 176.0,
            -5103.0 / 18656.0,
            0.0,
        ],
        [
            35.0 / 384.0,
            0.0,
            500.0 / 1113.0,
            125.0 / 192.0,
            -2187.0 / 6784.0,
            11.0 / 84.0,
        ],
    ];
    const B5: [f64; 7] = [
        35.0 / 384.0,
        0.0,
        500.0 / 1113.0,
        125.0 / 192.0,
        -2187.0 / 6784.0,
        11.0 / 84.0,
        0.0,
    ];
    const B4: [f64; 7] = [
        5179.0 / 57600.0,
        0.0,
        7571.0 / 16695.0,
        393.0 / 640.0,
        -92097.0 / 339200.0,
        187.0 / 2100.0,
        1.0 / 40.0,
    ];
    let mut stats = AdaptiveStats::default();
    let mut h = cfg.dt0_s.min(cfg.dt_max_s);
    while state.t_s < t_end_s {
        if stats.accepted + stats.rejected >= cfg.max_steps {
            return Err(ModelError::StepLimit {
                limit: cfg.max_steps,
                t_s: state.t_s,
                t_end_s,
                dt_s: h,
            });
        }
        let remaining = t_end_s - state.t_s;
        let last = h >= remaining;
        if last {
            h = remaining;
        }
        let (t, q, qd) = (state.t_s, state.q_rad, state.qd_rad_s);
        let mut kq = [0.0; 7];
        let mut kv = [0.0; 7];
        for s in 0..7 {
            let mut yq = q;
            let mut yv = qd;
            for j in 0..s {
                yq += h * A[s][j] * kq[j];
                yv += h * A[s][j] * kv[j];
            }
            kq[s] = yv;
            kv[s] = sys.qdd_rad_s2(t + C[s] * h, yq, yv)?;
        }
        let (mut q5, mut v5, mut q4, mut v4) = (q, qd, q, qd);
        for s in 0..7 {
            q5 += h * B5[s] * kq[s];
            v5 += h * B5[s] * kv[s];
            q4 += h * B4[s] * kq[s];
            v4 += h * B4[s] * kv[s];
        }
        let sq = cfg.atol + cfg.rtol * q.abs().max(q5.abs());
        let sv = cfg.atol + cfg.rtol * qd.abs().max(v5.abs());
        let err = (0.5 * (((q5 - q4) / sq).powi(2) + ((v5 - v4) / sv).powi(2))).sqrt();
        if !err.is_finite() {
            return Err(ModelError::NonFinite {
                what: "dopri45 error estimate",
                value: err,
            });
        }
        if err <= 1.0 {
            *state = State {
                t_s: if last { t_end_s } else { t + h },
                q_rad: q5,
                qd_rad_s: v5,
            };
            stats.accepted += 1;
            on_step(state);
        } else {
            stats.rejected += 1;
        }
        // Standard controller: safety 0.9, growth limited to [0.2, 5].
        let factor = if err == 0.0 {
            5.0
        } else {
            (0.9 * err.powf(-0.2)).clamp(0.2, 5.0)
        };
        h = (h * factor).min(cfg.dt_max_s);
        if h < cfg.dt_min_s && state.t_s < t_end_s {
            return Err(ModelError::InvalidArgument {
                what: "dt_s",
                value: h,
                expected: "adaptive step above dt_min_s (the dynamics are too stiff here)",
            });
        }
    }
    Ok(stats)
}
