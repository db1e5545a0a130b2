//! `vscreen identify`: fit the controller's model to the screen as built, from a
//! `candump -L` capture of the controller driving it (torque commands out, encoder
//! estimates in).
//!
//! # The regression
//!
//! The mechanism's dynamics are linear in its masses, the rotor inertia and the friction
//! coefficients: with per-unit-mass kinetic coefficients `k_i(q)` and COM heights
//! `z_i(q)` of each link (from the model's kinematics, which the fit keeps),
//! `H = Σ m_i k_i(q) + J`, `V = g Σ m_i z_i(q)`. The **energy form** of the equation of
//! motion over a window `[a, b]` of the capture is then
//!
//! ```text
//! ∫ τ dq  =  Σ m_i [½ k_i q̇² + g z_i]_a^b  +  J [½ q̇²]_a^b  +  b ∫ q̇² dt  +  c ∫ |q̇| dt
//! ```
//!
//! one linear equation `y = Y θ` per window in `θ = (m_1..m_5, J, b, c)`. The left side is
//! exact for a torque held between commands (`Σ τ_k Δq_k`, raw encoder positions); the
//! speeds at the ends come from a local quadratic (Savitzky-Golay) fit of the positions,
//! so no acceleration is ever differentiated out of the noise. Windows are 0.1 s of
//! running (|q̇| > 2 rad/s throughout, past the Stribeck region).
//!
//! **Identifiable combinations.** Columns are scaled to unit norm and the scaled
//! regressor's SVD `U Σ Vᵀ` tells which combinations of θ the data determine: the
//! right singular vectors with `σ_k ≥ σ_max / MAX_COND`. Only those are fitted (starting
//! from the base model's θ); the others stay at the base value (a truncated-SVD fit,
//! as robot identification does with its base parameters). The report lists each kept
//! combination, the standard error of every parameter (`σ² S⁻¹ V_k Σ_k⁻² V_kᵀ S⁻¹`, with
//! `σ²` the residual variance), R² before and after, and the residual.
//!
//! **Refusal.** Inertia, viscous and Coulomb friction must be told apart, which needs
//! the speed to change (a ramp) and to run at several speeds. When the scaled columns
//! `(J, b, c)` have a condition number above [`MAX_COND`] the capture is refused,
//! naming the combination it could not see and the speed range it covered.
//!
//! **Residual thresholds.** The fitted model then replays the daemon's residual
//! monitor ([`crate::control::residual`]) over the capture, and every bound written is
//! [`RESIDUAL_BOUND_FACTOR`] times the largest value the healthy machine gave the same
//! statistic under the same filter: a threshold is a statement about the residual's
//! healthy distribution, which only the fitted model on this machine's capture can
//! measure (on the twin it is ~0, on an unfitted model it is the model error, 10x
//! larger). The healthy residual depends on the operating point (at 1 Hz the cogging
//! and ripple are filtered less by the inertia, at 5 Hz the model's errors grow with
//! the speed: largest RMS 0.15, 0.07, 0.16 rad/s over 30 s holds at 1, 3, 5 Hz on the as-built
//! default), so one number for every speed is set by the worst one and is several
//! times too lax elsewhere; the bounds are therefore **scheduled on the crank speed**
//! (`faults.residual_bound_by_speed` for the RMS, `faults.residual_mean_bound_by_speed`
//! for the mean; [`bound_schedule`]): one point per [`SCHEDULE_BIN_RAD_S`] bin the
//! capture ran in, from the bin and its neighbours. `residual_bound_rad_s` (the same
//! rule over the whole capture, never below [`RESIDUAL_BOUND_FLOOR_RAD_S`]) applies at
//! speeds the capture did not cover; the load bound likewise from the largest learned
//! load, never below the base config's; the persistence is shortened to at most
//! [`FITTED_PERSISTENCE_S`]. The factor 3 is the margin for what a 32 s capture does
//! not show: the hour's rarer coincidences, another day's temperature. A broken strut
//! at 3 Hz is then caught in ~90 ms instead of 239 ms (see `tests/identify.rs`).
//!
//! Known bias: the delivered torque is the commanded one times the motor's true torque
//! constant over the configured one; the fit cannot tell that factor from a uniform
//! scale of every parameter, so it returns parameters in commanded-torque units (what
//! the controller needs), i.e. the plant's divided by that ratio.

use crate::can::candump::CandumpReader;
use crate::can::cansimple::{self, Message, ProtocolVersion};
use crate::config::DaemonConfig;
use crate::control::dynamics::{CrankDynamics, InverseDynamics, ModelDynamics};
use crate::control::residual::{ResidualMonitor, ResidualSettings};
use crate::control::SpeedSchedule;
use anyhow::Context;
use nalgebra::{DMatrix, DVector};
use serde::Serialize;
use std::path::{Path, PathBuf};
use vscreen_model::{Model, Params};

/// Largest condition number (scaled columns) of the fitted subspace, and of the
/// inertia/friction columns below which a capture is refused.
pub const MAX_COND: f64 = 100.0;
/// Window length of one energy equation, s.
pub const WINDOW_S: f64 = 0.1;
/// Slowest crank speed a window may contain, rad/s (above Stribeck and stick-slip).
pub const MIN_SPEED_RAD_S: f64 = 2.0;
/// Half-width of the Savitzky-Golay window for speeds, samples (±20 ms at 1 kHz).
pub const SG_HALF: usize = 20;
/// Residual bound = this × the largest healthy residual RMS of the fitted model.
pub const RESIDUAL_BOUND_FACTOR: f64 = 3.0;
/// Smallest residual bound written, rad/s.
pub const RESIDUAL_BOUND_FLOOR_RAD_S: f64 = 0.05;
/// Width of the crank-speed bins the residual bound is scheduled on, rad/s (half a
/// turn per second: the shipped excitation holds at whole and half turns per second).
pub const SCHEDULE_BIN_RAD_S: f64 = core::f64::consts::PI;
/// Healthy running a speed bin needs in the capture to set its own bound, s.
pub const SCHEDULE_MIN_TIME_S: f64 = 0.2;
/// Speed bins counted (up to 100π rad/s, 50 turn/s).
const MAX_SCHEDULE_BINS: usize = 100;

/// Persistence written with the fitted bounds, s (at most; a shorter base value is kept).
/// The healthy residual of a fitted model stays a factor [`RESIDUAL_BOUND_FACTOR`] below
/// its bound, so a shorter confirmation is safe (a jam is caught in ~60 ms with it).
pub const FITTED_PERSISTENCE_S: f64 = 0.03;

/// The parameters in θ, as they are named in the written config.
pub const PARAM_NAMES: [&str; 8] = [
    "masses_kg[0]",
    "masses_kg[1]",
    "masses_kg[2]",
    "masses_kg[3]",
    "masses_kg[4]",
    "rotor_inertia_kg_m2",
    "friction.viscous_nm_per_rad_s",
    "friction.coulomb_nm",
];

/// Command-line arguments.
#[derive(clap::Args, Debug, Clone)]
pub struct Args {
    /// The `candump -L` capture of a run (e.g. `vscreen demo --capture`, or candump on can0).
    #[arg(long, value_name = "FILE")]
    pub capture: PathBuf,
    /// The daemon config the capture was taken with (its [model] is the starting point).
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Write the base config with the fitted [model] and residual thresholds here.
    #[arg(long, value_name = "FITTED.toml")]
    pub out: PathBuf,
    /// Print the report as JSON.
    #[arg(long)]
    pub json: bool,
    /// Write measured vs predicted torque over the crank angle (before, after) as SVG here.
    #[arg(long, value_name = "DIR")]
    pub plot: Option<PathBuf>,
}

/// The capture as time series at the encoder's rate.
#[derive(Debug, Clone, Default)]
pub struct Series {
    /// Sample time, s from the first sample.
    pub t_s: Vec<f64>,
    /// Crank angle, rad (raw encoder estimate).
    pub q_rad: Vec<f64>,
    /// The drive's velocity estimate, rad/s.
    pub vel_est_rad_s: Vec<f64>,
    /// Crank torque commanded and in force when the sample was taken, N*m.
    pub tau_nm: Vec<f64>,
    /// The torque command the daemon computed from this sample, N*m: the first
    /// command after it (the daemon answers each encoder estimate within its loop
    /// period); the command in force when none came before the next sample.
    pub tau_from_nm: Vec<f64>,
    /// Smoothed crank speed (Savitzky-Golay), rad/s; NaN near the ends.
    pub qd_rad_s: Vec<f64>,
    /// Smoothed crank acceleration (Savitzky-Golay), rad/s^2; NaN near the ends.
    pub qdd_rad_s2: Vec<f64>,
}

/// Read a capture: encoder estimates of the drive's node and the torque commands to it.
pub fn read_capture(path: &Path, cfg: &DaemonConfig) -> anyhow::Result<Series> {
    read_capture_shown(path, cfg, false)
}

/// As [`read_capture`], with a progress bar over the capture's lines when
/// `show` (a long capture takes minutes to read on a small controller).
fn read_capture_shown(path: &Path, cfg: &DaemonConfig, show: bool) -> anyhow::Result<Series> {
    let bar = if show {
        // one cheap pass to count the lines: the bar's total
        let lines = std::fs::read(path)
            .map(|b| b.iter().filter(|&&c| c == b'\n').count() as u64)
            .unwrap_or(0);
        super::progress::Progress::new(lines, "frames", true)
    } else {
        super::progress::Progress::hidden()
    };
    let mut records = 0u64;
    let mut r = CandumpReader::open(path).with_context(|| format!("capture {}", path.display()))?;
    let version: ProtocolVersion = cfg.drive.protocol;
    let node = cfg.drive.node_id;
    let enc = cfg.encoder;
    let mut s = Series::default();
    let mut tau_motor = 0.0f64;
    let mut t0 = None;
    // The drive's position within one crank turn (0.6.x circular mapping, or a
    // linear float32 taken mod the gear ratio, as the estimator does) and the crank
    // turns counted here from its wrap-arounds: consecutive samples are far less
    // than half a turn apart (500 turn/s at 1 ms).
    let gear = enc.gear_ratio.abs().max(f64::MIN_POSITIVE);
    let mut prev_within: Option<f64> = None;
    let mut turns = 0i64;
    let mut sample_rx_ns: Vec<u64> = Vec::new();
    let mut tau_from: Vec<Option<f64>> = Vec::new();
    while let Some(rec) = r
        .next_record()
        .with_context(|| format!("capture {}", path.display()))?
    {
        records += 1;
        if records % 4096 == 0 {
            bar.set(records);
        }
        let Ok((n, msg)) = cansimple::decode(&rec.frame, version) else {
            continue; // telemetry and other nodes' frames
        };
        if n.get() != node {
            continue;
        }
        match msg {
            Message::SetInputTorque { torque_nm } => {
                tau_motor = torque_nm as f64;
                let crank = tau_motor * enc.gear_ratio * enc.direction as f64;
                // the first command after a sample is the one computed from it
                let from = sample_rx_ns.len().checked_sub(1);
                if let Some(i) = from {
                    tau_from[i].get_or_insert(crank);
                }
            }
            Message::EncoderEstimates(e) => {
                let t = rec.timestamp_ns;
                let t0 = *t0.get_or_insert(t);
                let within = (e.pos_turns as f64).rem_euclid(gear);
                if let Some(p) = prev_within {
                    let d = within - p;
                    if d < -0.5 * gear {
                        turns += 1;
                    } else if d > 0.5 * gear {
                        turns -= 1;
                    }
                }
                prev_within = Some(within);
                let pos_turns = turns as f64 * gear + within;
                let (q, qd) = enc.crank_from_motor(pos_turns, e.vel_turns_s as f64);
                s.t_s.push((t - t0) as f64 * 1e-9);
                s.q_rad.push(q);
                s.vel_est_rad_s.push(qd);
                let crank = tau_motor * enc.gear_ratio * enc.direction as f64;
                sample_rx_ns.push(t);
                tau_from.push(None);
                s.tau_nm.push(crank);
            }
            _ => {}
        }
    }
    // a sample no command was computed from: the daemon's command stayed as it was
    let mut held = 0.0;
    s.tau_from_nm = tau_from
        .iter()
        .map(|t| {
            held = t.unwrap_or(held);
            held
        })
        .collect();
    anyhow::ensure!(
        s.t_s.len() > 4 * SG_HALF,
        "capture {}: only {} encoder estimates of node {node}: nothing to fit",
        path.display(),
        s.t_s.len()
    );
    smooth(&mut s);
    Ok(s)
}

/// Savitzky-Golay (local quadratic) speed and acceleration from the positions.
fn smooth(s: &mut Series) {
    let n = s.t_s.len();
    let w = SG_HALF as isize;
    let (mut s2, mut s4) = (0.0, 0.0);
    for k in -w..=w {
        let k = k as f64;
        s2 += k * k;
        s4 += k * k * k * k;
    }
    let m = (2 * w + 1) as f64;
    s.qd_rad_s = vec![f64::NAN; n];
    s.qdd_rad_s2 = vec![f64::NAN; n];
    for i in SG_HALF..n.saturating_sub(SG_HALF) {
        let dt = (s.t_s[i + SG_HALF] - s.t_s[i - SG_HALF]) / (2 * SG_HALF) as f64;
        if dt.is_nan() || dt <= 0.0 {
            continue;
        }
        let (mut b, mut c) = (0.0, 0.0);
        for k in -w..=w {
            let q = s.q_rad[(i as isize + k) as usize];
            let kf = k as f64;
            b += kf * q;
            c += (kf * kf - s2 / m) * q;
        }
        s.qd_rad_s[i] = b / s2 / dt;
        s.qdd_rad_s2[i] = 2.0 * c / (s4 - s2 * s2 / m) / (dt * dt);
    }
}

/// One energy equation per window: regressor rows and left sides.
fn energy_rows(s: &Series, model: &Model) -> anyhow::Result<(DMatrix<f64>, DVector<f64>, f64)> {
    let n = s.t_s.len();
    let g = model.params().gravity_m_s2;
    let load_mass = model.params().load.map(|l| l.mass_kg).unwrap_or(0.0);
    let mut rows: Vec<[f64; 8]> = Vec::new();
    let mut ys = Vec::new();
    let mut i = SG_HALF;
    let mut max_len = 0.0f64;
    while i + SG_HALF < n {
        // Grow the window while the crank runs, up to WINDOW_S.
        let a = i;
        let mut b = a;
        while b + 1 + SG_HALF < n
            && s.t_s[b + 1] - s.t_s[a] <= WINDOW_S
            && s.qd_rad_s[b + 1].abs() > MIN_SPEED_RAD_S
            && s.qd_rad_s[b + 1].signum() == s.qd_rad_s[a].signum()
        {
            b += 1;
        }
        if b == a || s.qd_rad_s[a].abs() <= MIN_SPEED_RAD_S || s.t_s[b] - s.t_s[a] < 0.5 * WINDOW_S
        {
            i = b + 1;
            continue;
        }
        let unit = |k: usize| -> anyhow::Result<([f64; 5], [f64; 5], f64, f64)> {
            let t = model
                .terms(s.q_rad[k])
                .map_err(|e| anyhow::anyhow!("model at q = {} rad: {e}", s.q_rad[k]))?;
            Ok((
                t.bodies.map(|b| b.k_m2),
                t.bodies.map(|b| b.com_m[2]),
                t.load.k_m2,
                t.load.com_m[2],
            ))
        };
        let (ka, za, kla, zla) = unit(a)?;
        let (kb, zb, klb, zlb) = unit(b)?;
        let (va, vb) = (s.qd_rad_s[a], s.qd_rad_s[b]);
        let mut row = [0.0; 8];
        for j in 0..5 {
            row[j] = 0.5 * (kb[j] * vb * vb - ka[j] * va * va) + g * (zb[j] - za[j]);
        }
        row[5] = 0.5 * (vb * vb - va * va);
        let (mut work, mut v2, mut vabs) = (0.0, 0.0, 0.0);
        for k in a..b {
            let dq = s.q_rad[k + 1] - s.q_rad[k];
            let dt = s.t_s[k + 1] - s.t_s[k];
            work += s.tau_nm[k] * dq;
            let v = 0.5 * (s.qd_rad_s[k] + s.qd_rad_s[k + 1]);
            v2 += v * v * dt;
            vabs += dq.abs();
        }
        row[6] = v2;
        row[7] = vabs;
        // The base config's material load is known: take its share off the left side.
        let load_part = load_mass * (0.5 * (klb * vb * vb - kla * va * va) + g * (zlb - zla));
        rows.push(row);
        ys.push(work - load_part);
        max_len = max_len.max(s.t_s[b] - s.t_s[a]);
        i = b;
    }
    let y = DVector::from_vec(ys);
    let m = DMatrix::from_fn(rows.len(), 8, |r, c| rows[r][c]);
    Ok((m, y, max_len))
}

/// One kept (identifiable) combination of parameters.
#[derive(Debug, Clone, Serialize)]
pub struct Combination {
    /// Singular value relative to the largest (1 = best determined).
    pub relative_singular_value: f64,
    /// Weights on the parameters (scaled units, unit norm), largest first: (name, weight).
    pub weights: Vec<(String, f64)>,
}

/// One fitted parameter.
#[derive(Debug, Clone, Serialize)]
pub struct Fitted {
    /// Name as in the config.
    pub name: String,
    /// Base (unfitted) value.
    pub base: f64,
    /// Fitted value.
    pub value: f64,
    /// Standard error (from the residual variance; windows assumed independent).
    pub std_error: f64,
    /// False when the data did not determine it and it was kept at the base value.
    pub fitted: bool,
}

/// The fit's report.
#[derive(Debug, Clone, Serialize)]
pub struct Report {
    /// Energy equations (windows) used.
    pub windows: usize,
    /// Crank speed range over them, rad/s.
    pub speed_min_rad_s: f64,
    /// Largest crank speed, rad/s.
    pub speed_max_rad_s: f64,
    /// Condition number of the scaled (inertia, viscous, Coulomb) columns.
    pub cond_inertia_friction: f64,
    /// Condition number of the whole scaled regressor.
    pub cond_all: f64,
    /// The combinations the data determine (base parameters).
    pub identifiable: Vec<Combination>,
    /// Every parameter.
    pub params: Vec<Fitted>,
    /// R^2 of the energy equations with the base model.
    pub r2_base: f64,
    /// R^2 with the fitted model.
    pub r2: f64,
    /// RMS residual of the energy equations, as mean torque over each window's angle, N*m.
    pub residual_rms_nm: f64,
    /// Same with the base model, N*m.
    pub residual_rms_base_nm: f64,
    /// Daemon residual monitor replayed on the capture: largest RMS, base model, rad/s.
    pub monitor_rms_max_base_rad_s: f64,
    /// Same with the fitted model, rad/s.
    pub monitor_rms_max_rad_s: f64,
    /// Largest |learned load| with the fitted model, N*m.
    pub monitor_load_max_nm: f64,
    /// Per-sample residual RMS of the monitor replayed with the base model (and the
    /// base config's torque delay), rad/s.
    pub monitor_residual_rms_base_rad_s: f64,
    /// Same with the fitted model and the fitted delay, rad/s.
    pub monitor_residual_rms_rad_s: f64,
    /// The torque delay measured: the one (0 to 3 loop periods) whose replayed
    /// residual is smallest, s; written as `[model] torque_delay_s`.
    pub torque_delay_s: f64,
    /// Residual bound written, rad/s: over the whole capture, and the daemon's bound
    /// at speeds outside `residual_bound_by_speed`.
    pub residual_bound_rad_s: f64,
    /// The bound scheduled on the crank speed, `[speed_rad_s, bound_rad_s]` points.
    pub residual_bound_by_speed: Vec<[f64; 2]>,
    /// The bound on the residual's mean, scheduled likewise.
    pub residual_mean_bound_by_speed: Vec<[f64; 2]>,
    /// Load bound written, N*m.
    pub load_bound_nm: f64,
}

/// Why a capture was refused.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum IdentifyError {
    /// Too few windows of running.
    #[error("the capture has {0} windows of {WINDOW_S} s with the crank running above {MIN_SPEED_RAD_S} rad/s; at least 30 are needed (run profiles/identify.toml)")]
    TooShort(usize),
    /// The inertia and the friction coefficients cannot be told apart.
    #[error("the capture does not excite enough: condition number {cond:.0} > {MAX_COND} of the (inertia, viscous, Coulomb) columns; the data cannot see {weakest} (crank speed {vmin:.1} .. {vmax:.1} rad/s; the fit needs ramps and holds at several speeds: run profiles/identify.toml)")]
    PoorExcitation {
        /// The condition number.
        cond: f64,
        /// The least-determined combination, in words.
        weakest: String,
        /// Slowest speed seen, rad/s.
        vmin: f64,
        /// Fastest, rad/s.
        vmax: f64,
    },
}

fn theta_of(p: &Params, rotor_j: f64) -> [f64; 8] {
    let m = p.masses_kg;
    [
        m[0],
        m[1],
        m[2],
        m[3],
        m[4],
        rotor_j,
        p.friction.viscous_nm_per_rad_s,
        p.friction.coulomb_nm,
    ]
}

fn describe(v: &[f64], idx: &[usize]) -> String {
    let mut w: Vec<(usize, f64)> = idx.iter().zip(v).map(|(&i, &x)| (i, x)).collect();
    w.sort_by(|a, b| b.1.abs().total_cmp(&a.1.abs()));
    w.iter()
        .filter(|(_, x)| x.abs() > 0.2)
        .map(|(i, x)| format!("{x:+.2} {}", PARAM_NAMES[*i]))
        .collect::<Vec<_>>()
        .join(" ")
}

/// The result of a fit: the report and the fitted parameters.
#[derive(Debug, Clone)]
pub struct Fit {
    /// What was found.
    pub report: Report,
    /// Fitted mechanism parameters (geometry and load kept from the base).
    pub params: Params,
    /// Fitted rotor inertia, kg*m^2.
    pub rotor_inertia_kg_m2: f64,
}

/// Fit the base config's model to a capture's series.
pub fn fit(s: &Series, base: &DaemonConfig) -> anyhow::Result<Fit> {
    let base_model = base.mechanism_model().context("base model")?;
    let base_params = *base_model.params();
    let theta0 = theta_of(&base_params, base.model.rotor_inertia_kg_m2);
    let (y_mat, y, _) = energy_rows(s, &base_model)?;
    let nw = y.len();
    if nw < 30 {
        return Err(IdentifyError::TooShort(nw).into());
    }
    let speeds = s
        .qd_rad_s
        .iter()
        .filter(|v| v.is_finite() && v.abs() > MIN_SPEED_RAD_S);
    let (vmin, vmax) = speeds.fold((f64::INFINITY, 0.0f64), |(lo, hi), v| {
        (lo.min(v.abs()), hi.max(v.abs()))
    });
    let scale: Vec<f64> = (0..8).map(|c| y_mat.column(c).norm().max(1e-300)).collect();
    let ys = DMatrix::from_fn(nw, 8, |r, c| y_mat[(r, c)] / scale[c]);
    // Inertia / friction block first: the capture must tell these apart.
    let essential = [5usize, 6, 7];
    let ess = DMatrix::from_fn(nw, 3, |r, c| ys[(r, essential[c])]);
    let svd_e = ess.clone().svd(false, true);
    let (emax, emin) = (svd_e.singular_values.max(), svd_e.singular_values.min());
    let cond_e = emax / emin.max(1e-300);
    if cond_e.is_nan() || cond_e > MAX_COND {
        let vt = svd_e.v_t.as_ref().expect("v_t requested");
        let k = svd_e.singular_values.imin();
        let v: Vec<f64> = (0..3).map(|c| vt[(k, c)]).collect();
        return Err(IdentifyError::PoorExcitation {
            cond: cond_e,
            weakest: describe(&v, &essential),
            vmin,
            vmax,
        }
        .into());
    }
    let reg = regress(&y_mat, &y, &theta0, &scale)?;
    let Regression {
        theta,
        se,
        free,
        r0,
        resid,
        cond_all,
        identifiable,
        r2_base,
        r2,
    } = reg;
    let rms_torque = |r: &DVector<f64>| {
        let mut acc = 0.0;
        for i in 0..nw {
            let a = y_mat[(i, 7)].max(1e-9);
            acc += (r[i] / a).powi(2);
        }
        (acc / nw as f64).sqrt()
    };
    let mut params = base_params;
    params.masses_kg.copy_from_slice(&theta[..5]);
    params.friction.viscous_nm_per_rad_s = theta[6];
    params.friction.coulomb_nm = theta[7];
    let fitted_model =
        Model::new(params).context("the fitted parameters do not give a working mechanism")?;
    let rotor_j = theta[5];
    let base_dyn = ModelDynamics::with_extra_inertia(base_model, theta0[5]);
    let period_s = 1.0 / f64::from(base.loop_.rate_hz);
    let base_delay = base.model.torque_delay_s / period_s;
    let base_replay = replay_monitor(s, &base_dyn, base, base_delay);
    let fitted_dyn = ModelDynamics::with_extra_inertia(fitted_model, rotor_j);
    let delay_periods = fit_torque_delay(s, &fitted_dyn, base);
    let replay = replay_monitor(s, &fitted_dyn, base, delay_periods);
    let (rms, load) = (replay.rms_max_rad_s, replay.load_max_nm);
    let base_rms = base_replay.rms_max_rad_s;
    let bound = (RESIDUAL_BOUND_FACTOR * rms).max(RESIDUAL_BOUND_FLOOR_RAD_S);
    let load_bound = (RESIDUAL_BOUND_FACTOR * load).max(base.faults.load_bound_nm);
    let report = Report {
        windows: nw,
        speed_min_rad_s: vmin,
        speed_max_rad_s: vmax,
        cond_inertia_friction: cond_e,
        cond_all,
        identifiable,
        params: (0..8)
            .map(|p| Fitted {
                name: PARAM_NAMES[p].into(),
                base: theta0[p],
                value: theta[p],
                std_error: se[p],
                fitted: free.contains(&p),
            })
            .collect(),
        r2_base,
        r2,
        residual_rms_nm: rms_torque(&resid),
        residual_rms_base_nm: rms_torque(&r0),
        monitor_rms_max_base_rad_s: base_rms,
        monitor_rms_max_rad_s: rms,
        monitor_load_max_nm: load,
        monitor_residual_rms_base_rad_s: base_replay.residual_rms_rad_s,
        monitor_residual_rms_rad_s: replay.residual_rms_rad_s,
        torque_delay_s: delay_periods * period_s,
        residual_bound_rad_s: bound,
        residual_bound_by_speed: bound_schedule(&replay.rms_max_by_speed, bound),
        residual_mean_bound_by_speed: bound_schedule(&replay.mean_max_by_speed, bound),
        load_bound_nm: load_bound,
    };
    Ok(Fit {
        report,
        params,
        rotor_inertia_kg_m2: rotor_j,
    })
}

/// What the least-squares fit found, in the parameters' own units.
#[derive(Debug, Clone)]
struct Regression {
    /// Fitted θ (the base value where not determined).
    theta: [f64; 8],
    /// Standard error of each θ (0 where not fitted).
    se: [f64; 8],
    /// The parameters fitted (the others kept at the base).
    free: Vec<usize>,
    /// Residual of the equations with the base θ.
    r0: DVector<f64>,
    /// Residual with the fitted θ.
    resid: DVector<f64>,
    /// Condition number of the last scaled regressor fitted.
    cond_all: f64,
    /// The kept combinations.
    identifiable: Vec<Combination>,
    /// R² with the base θ.
    r2_base: f64,
    /// R² with the fitted θ.
    r2: f64,
}

/// The coefficient of determination of a residual `r` against the left sides `y`:
/// `1 - |r|² / Σ (y - ȳ)²`.
fn r_squared(y: &DVector<f64>, r: &DVector<f64>) -> f64 {
    let mean = y.mean();
    let tss = y.iter().map(|v| (v - mean).powi(2)).sum::<f64>();
    1.0 - r.norm_squared() / tss
}

/// Truncated-SVD least squares of `y = Y θ` around the base `theta0`, on the columns
/// scaled by `scale` (their norms): only the combinations with `σ_k ≥ σ_max /`
/// [`MAX_COND`] are fitted; a mass that comes out non-physical (or a friction or
/// inertia below zero) is not determined by the data: kept at the base, refitted.
/// Standard errors `σ̂² Σ_k (V_ck / σ_k)² / scale_c²` with `σ̂² = |r|² / (n - kept)`.
fn regress(
    y_mat: &DMatrix<f64>,
    y: &DVector<f64>,
    theta0: &[f64; 8],
    scale: &[f64],
) -> anyhow::Result<Regression> {
    let nw = y.len();
    let ys = DMatrix::from_fn(nw, 8, |r, c| y_mat[(r, c)] / scale[c]);
    // Fit the deviation from the base on the identifiable subspace; a mass that comes
    // out non-physical is not determined by this capture: keep it at the base and refit.
    let r0 = y - y_mat * DVector::from_row_slice(theta0);
    let mut free: Vec<usize> = (0..8).collect();
    let (mut theta, mut se, mut kept) = (*theta0, [0.0; 8], Vec::new());
    let mut cond_all = 0.0;
    let mut resid = r0.clone();
    for _ in 0..8 {
        let a = DMatrix::from_fn(nw, free.len(), |r, c| ys[(r, free[c])]);
        let svd = a.clone().svd(true, true);
        let u = svd.u.as_ref().expect("u");
        let vt = svd.v_t.as_ref().expect("v_t");
        let sv = &svd.singular_values;
        let smax = sv.max();
        cond_all = smax / sv.min().max(1e-300);
        let mut delta = DVector::zeros(free.len());
        kept.clear();
        for k in 0..sv.len() {
            if sv[k] * MAX_COND >= smax {
                let coef = u.column(k).dot(&r0) / sv[k];
                delta += vt.row(k).transpose() * coef;
                kept.push(k);
            }
        }
        resid = &r0 - &a * &delta;
        let dof = (nw - kept.len()).max(1) as f64;
        let sigma2 = resid.norm_squared() / dof;
        theta = *theta0;
        se = [0.0; 8];
        for (c, &p) in free.iter().enumerate() {
            theta[p] = theta0[p] + delta[c] / scale[p];
            let mut var = 0.0;
            for &k in &kept {
                var += (vt[(k, c)] / sv[k]).powi(2);
            }
            se[p] = (sigma2 * var).sqrt() / scale[p];
        }
        // Masses must stay positive, friction non-negative, inertia non-negative.
        let bad: Vec<usize> = free
            .iter()
            .copied()
            .filter(|&p| {
                if p < 5 {
                    theta[p] <= 0.05 * theta0[p]
                } else {
                    theta[p] < 0.0
                }
            })
            .collect();
        if bad.is_empty() {
            break;
        }
        free.retain(|p| !bad.contains(p));
        anyhow::ensure!(!free.is_empty(), "no parameter could be fitted");
    }
    // Report the kept combinations in terms of the free parameters.
    let a = DMatrix::from_fn(nw, free.len(), |r, c| ys[(r, free[c])]);
    let svd = a.svd(false, true);
    let vt = svd.v_t.as_ref().expect("v_t");
    let smax = svd.singular_values.max();
    let mut identifiable = Vec::new();
    for k in 0..svd.singular_values.len() {
        let sk = svd.singular_values[k];
        if sk * MAX_COND >= smax {
            let mut w: Vec<(String, f64)> = free
                .iter()
                .enumerate()
                .map(|(c, &p)| (PARAM_NAMES[p].to_string(), vt[(k, c)]))
                .filter(|(_, x)| x.abs() > 0.1)
                .collect();
            w.sort_by(|a, b| b.1.abs().total_cmp(&a.1.abs()));
            identifiable.push(Combination {
                relative_singular_value: sk / smax,
                weights: w,
            });
        }
    }
    Ok(Regression {
        theta,
        se,
        r2_base: r_squared(y, &r0),
        r2: r_squared(y, &resid),
        free,
        r0,
        resid,
        cond_all,
        identifiable,
    })
}

/// What the daemon's residual monitor saw, replayed over a capture.
#[derive(Debug, Clone)]
struct Replay {
    /// Largest residual RMS (the monitor's 0.1 s filter), rad/s.
    rms_max_rad_s: f64,
    /// Largest |learned load|, N*m.
    load_max_nm: f64,
    /// RMS of the per-sample residual over all of it, rad/s.
    residual_rms_rad_s: f64,
    /// Per speed bin `k` (|q̇| within half a [`SCHEDULE_BIN_RAD_S`] of `k` bins): the
    /// largest residual RMS there and the running time spent there, (rad/s, s).
    rms_max_by_speed: Vec<(f64, f64)>,
    /// The same for the magnitude of the residual's mean.
    mean_max_by_speed: Vec<(f64, f64)>,
}

/// The torque delay, in loop periods, that makes the fitted model's replayed
/// residual smallest: a scan of 0 to 3 periods by 0.25, then by 0.05 around the
/// best. The delay between a command and its effect on the measured speed (the
/// bus, the drive's service, its current loop, its PLL) is not in the energy
/// equations, whose windows are long, but it dominates the per-tick residual.
fn fit_torque_delay(s: &Series, dynamics: &ModelDynamics, cfg: &DaemonConfig) -> f64 {
    let max = crate::control::params::MAX_TORQUE_DELAY_PERIODS;
    let score = |d: f64| replay_monitor(s, dynamics, cfg, d).residual_rms_rad_s;
    let best = |cands: &mut dyn Iterator<Item = f64>| -> f64 {
        cands
            .map(|d| (d, score(d)))
            .filter(|(_, r)| r.is_finite())
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .map_or(0.0, |(d, _)| d)
    };
    let coarse = best(&mut (0..=12).map(|k| k as f64 * 0.25));
    let fine = best(&mut (-5..=5).map(|k| (coarse + k as f64 * 0.05).clamp(0.0, max)));
    // the faults' own check wants at most MAX periods; round off the scan's float noise
    (fine * 100.0).round() / 100.0
}

/// Replay the daemon's residual monitor over the running parts of the capture with a
/// model, predicting as the daemon does with each command acting `delay_periods`
/// loop periods after its send ([`crate::control::params::ControlParams::torque_delay_s`]);
/// the figures are taken after a 1 s settling of each running stretch.
fn replay_monitor(
    s: &Series,
    dynamics: &ModelDynamics,
    cfg: &DaemonConfig,
    delay_periods: f64,
) -> Replay {
    let f = &cfg.faults;
    let settings = ResidualSettings {
        time_constant_s: f.residual_time_constant_s,
        load_time_constant_s: f.load_time_constant_s,
        inertia_kg_m2: dynamics
            .model()
            .terms(0.0)
            .map(|t| t.h_kg_m2)
            .unwrap_or(1e-3)
            + dynamics.extra_inertia_kg_m2(),
        bound_rad_s: f64::INFINITY,
        mean_bound_rad_s: f64::INFINITY,
        load_bound_nm: f64::INFINITY,
        persistence_s: f64::INFINITY,
    };
    let mut mon = ResidualMonitor::new();
    let (mut rms_max, mut load_max) = (0.0f64, 0.0f64);
    let (mut sq, mut count) = (0.0f64, 0usize);
    let mut running_since: Option<f64> = None;
    let mut by_speed: Vec<(f64, f64)> = Vec::new();
    let mut mean_by_speed: Vec<(f64, f64)> = Vec::new();
    // as the core's torque_in_force_nm: d = n + f periods
    let n = delay_periods.floor() as usize;
    let frac = delay_periods - n as f64;
    for i in (n + 2)..s.t_s.len() {
        let (q, qd) = (s.q_rad[i], s.vel_est_rad_s[i]);
        let tau = frac * s.tau_from_nm[i - n - 1] + (1.0 - frac) * s.tau_from_nm[i - n];
        if qd.abs() <= MIN_SPEED_RAD_S {
            mon.reset();
            running_since = None;
            continue;
        }
        let since = *running_since.get_or_insert(s.t_s[i]);
        let qdd = match dynamics.forward(q, qd, tau + mon.load_nm()) {
            Ok((a, _)) if a.is_finite() => a,
            _ => continue,
        };
        let dt = s.t_s[i] - s.t_s[i - 1];
        mon.update(qd, qdd, dt, &settings);
        if s.t_s[i] - since > 1.0 {
            let k = (qd.abs() / SCHEDULE_BIN_RAD_S).round() as usize;
            if k < MAX_SCHEDULE_BINS {
                if by_speed.len() <= k {
                    by_speed.resize(k + 1, (0.0, 0.0));
                }
                if mean_by_speed.len() <= k {
                    mean_by_speed.resize(k + 1, (0.0, 0.0));
                }
                let b = &mut by_speed[k];
                b.0 = b.0.max(mon.residual_rms_rad_s());
                b.1 += dt;
                let b = &mut mean_by_speed[k];
                b.0 = b.0.max(mon.residual_mean_rad_s().abs());
                b.1 += dt;
            }
            rms_max = rms_max.max(mon.residual_rms_rad_s());
            load_max = load_max.max(mon.load_nm().abs());
            sq += mon.residual_rad_s().powi(2);
            count += 1;
        }
    }
    Replay {
        rms_max_by_speed: by_speed,
        mean_max_by_speed: mean_by_speed,
        rms_max_rad_s: rms_max,
        load_max_nm: load_max,
        residual_rms_rad_s: if count > 0 {
            (sq / count as f64).sqrt()
        } else {
            f64::NAN
        },
    }
}

/// The residual bound scheduled on the crank speed from the fitted model's replayed
/// healthy residual: a point at the centre of each speed bin the capture ran in for at
/// least [`SCHEDULE_MIN_TIME_S`], [`RESIDUAL_BOUND_FACTOR`] × the largest RMS seen in
/// that bin or its two neighbours (so that the linear interpolation between centres
/// never falls below a healthy value seen between them), never below
/// [`RESIDUAL_BOUND_FLOOR_RAD_S`]; a bin inside the range that the capture crossed too
/// briefly gets `global_bound` (the bound over the whole capture), as do speeds
/// outside the points (the daemon falls back to `residual_bound_rad_s`). Coarser bins
/// when the capture spans more than [`SpeedSchedule::MAX_POINTS`] of them.
fn bound_schedule(by_speed: &[(f64, f64)], global_bound: f64) -> Vec<[f64; 2]> {
    let seen: Vec<usize> = (0..by_speed.len())
        .filter(|&k| by_speed[k].1 >= SCHEDULE_MIN_TIME_S)
        .collect();
    let (Some(&lo), Some(&hi)) = (seen.first(), seen.last()) else {
        return Vec::new();
    };
    let m = (hi - lo) / SpeedSchedule::MAX_POINTS + 1; // bins merged per point
    let merged: Vec<(f64, f64)> = by_speed
        .chunks(m)
        .map(|c| {
            c.iter()
                .fold((0.0f64, 0.0), |a, b| (a.0.max(b.0), a.1 + b.1))
        })
        .collect();
    let (lo, hi) = (lo / m, hi / m);
    let centre =
        |j: usize| (j * m) as f64 * SCHEDULE_BIN_RAD_S + (m - 1) as f64 * 0.5 * SCHEDULE_BIN_RAD_S;
    (lo..=hi)
        .map(|j| {
            let bound = if merged[j].1 >= SCHEDULE_MIN_TIME_S {
                let near = j.saturating_sub(1)..=(j + 1).min(merged.len() - 1);
                let worst = near.map(|i| merged[i].0).fold(0.0f64, f64::max);
                (RESIDUAL_BOUND_FACTOR * worst).max(RESIDUAL_BOUND_FLOOR_RAD_S)
            } else {
                global_bound
            };
            [centre(j), bound]
        })
        .take(SpeedSchedule::MAX_POINTS)
        .collect()
}

/// The base config with the fitted model inline and the thresholds from the fit.
pub fn fitted_config(base: &DaemonConfig, fit: &Fit) -> DaemonConfig {
    let mut c = base.clone();
    c.model.params_file = None;
    c.model.masses_kg = Some(fit.params.masses_kg);
    c.model.geometry = Some(fit.params.geometry);
    c.model.gravity_m_s2 = Some(fit.params.gravity_m_s2);
    c.model.friction = Some(fit.params.friction);
    c.model.load = fit.params.load;
    c.model.rotor_inertia_kg_m2 = fit.rotor_inertia_kg_m2;
    c.faults.residual_bound_rad_s = fit.report.residual_bound_rad_s;
    c.faults.residual_bound_per_rad_s = 0.0;
    c.faults.residual_bound_by_speed =
        SpeedSchedule::new(&fit.report.residual_bound_by_speed).unwrap_or(SpeedSchedule::EMPTY);
    c.faults.residual_mean_bound_by_speed =
        SpeedSchedule::new(&fit.report.residual_mean_bound_by_speed)
            .unwrap_or(SpeedSchedule::EMPTY);
    c.faults.load_bound_nm = fit.report.load_bound_nm;
    c.faults.residual_persistence_s = c.faults.residual_persistence_s.min(FITTED_PERSISTENCE_S);
    c.model.torque_delay_s = fit.report.torque_delay_s;
    c
}

fn plot(dir: &Path, s: &Series, base: &DaemonConfig, fit: &Fit) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("plot dir {}", dir.display()))?;
    let before = base.model()?;
    let after = ModelDynamics::with_extra_inertia(Model::new(fit.params)?, fit.rotor_inertia_kg_m2);
    let (mut meas, mut pb, mut pa) = (Vec::new(), Vec::new(), Vec::new());
    let step = (s.t_s.len() / 4000).max(1);
    for i in (0..s.t_s.len()).step_by(step) {
        let (q, qd, qdd) = (s.q_rad[i], s.qd_rad_s[i], s.qdd_rad_s2[i]);
        if !(qd.is_finite() && qd.abs() > MIN_SPEED_RAD_S && qdd.is_finite()) {
            continue;
        }
        let deg = q.rem_euclid(core::f64::consts::TAU).to_degrees();
        let (Ok(tb), Ok(ta)) = (before.inverse(q, qd, qdd), after.inverse(q, qd, qdd)) else {
            continue;
        };
        meas.push((deg, s.tau_nm[i] * 1e3));
        pb.push((deg, tb * 1e3));
        pa.push((deg, ta * 1e3));
    }
    let panel =
        |title: &'static str, pred: &'static str, pts: &[(f64, f64)]| -> anyhow::Result<String> {
            let series = [
                crate::tools::plot::Series {
                    name: "measured (commanded)",
                    points: &meas,
                },
                crate::tools::plot::Series {
                    name: pred,
                    points: pts,
                },
            ];
            Ok(crate::tools::plot::render_svg(
                Some(title),
                &[crate::tools::plot::Chart {
                    title,
                    x_label: "crank angle (deg)",
                    y_label: "torque (N*mm)",
                    series: &series,
                }],
            )?)
        };
    for (name, title, pts) in [
        (
            "torque-before.svg",
            "Torque over crank angle: base model",
            &pb,
        ),
        (
            "torque-after.svg",
            "Torque over crank angle: fitted model",
            &pa,
        ),
    ] {
        let svg = panel(title, "predicted", pts)?;
        crate::tools::plot::write_atomic(&dir.join(name), svg.as_bytes())?;
    }
    Ok(())
}

/// `vscreen identify`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let base = match &args.config {
        Some(p) => DaemonConfig::load(p)?,
        None => DaemonConfig::default(),
    };
    let show = super::progress::Progress::wanted(args.json);
    let s = read_capture_shown(&args.capture, &base, show)?;
    let fit = fit(&s, &base).with_context(|| format!("capture {}", args.capture.display()))?;
    let out = fitted_config(&base, &fit);
    let r = &fit.report;
    let text = toml::to_string(&out).context("serializing the fitted config")?;
    let header = format!(
        "# Written by vscreen identify from {} ({} windows, R^2 {:.4} -> {:.4}).\n# [model]: fitted; [faults] residual_bound_rad_s = {:.0} x the largest healthy residual RMS {:.4} rad/s.\n",
        args.capture.display(),
        r.windows,
        r.r2_base,
        r.r2,
        RESIDUAL_BOUND_FACTOR,
        r.monitor_rms_max_rad_s
    );
    crate::tools::plot::write_atomic(&args.out, format!("{header}{text}").as_bytes())
        .with_context(|| format!("writing {}", args.out.display()))?;
    // The file must load as a daemon config.
    DaemonConfig::load(&args.out).context("the written config does not load")?;
    if let Some(dir) = &args.plot {
        plot(dir, &s, &base, &fit)?;
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(r)?);
    } else {
        println!(
            "vscreen identify: {} windows, crank speed {:.1} .. {:.1} rad/s",
            r.windows, r.speed_min_rad_s, r.speed_max_rad_s
        );
        println!(
            "  condition number: inertia/friction {:.1}, all {:.1} (limit {MAX_COND})",
            r.cond_inertia_friction, r.cond_all
        );
        println!(
            "  R^2 {:.5} (base {:.5}); residual {:.3} N*mm (base {:.3})",
            r.r2,
            r.r2_base,
            r.residual_rms_nm * 1e3,
            r.residual_rms_base_nm * 1e3
        );
        for p in &r.params {
            println!(
                "  {:32} {:12.5e} -> {:12.5e} +- {:9.2e}{}",
                p.name,
                p.base,
                p.value,
                p.std_error,
                if p.fitted {
                    ""
                } else {
                    "  (not determined: base kept)"
                }
            );
        }
        println!("  identifiable combinations (scaled):");
        for c in &r.identifiable {
            let w: Vec<String> = c
                .weights
                .iter()
                .map(|(n, x)| format!("{x:+.2} {n}"))
                .collect();
            println!(
                "    s/smax {:.3}: {}",
                c.relative_singular_value,
                w.join(" ")
            );
        }
        println!(
            "  residual monitor: largest RMS {:.4} rad/s (base model {:.4}); bound written {:.4} rad/s, load bound {:.4} N*m",
            r.monitor_rms_max_rad_s, r.monitor_rms_max_base_rad_s, r.residual_bound_rad_s, r.load_bound_nm
        );
        println!("  wrote {}", args.out.display());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    //! The regression on synthetic data whose parameters and noise are known: the
    //! estimates, their standard errors, R² and the identifiable combinations are
    //! checked against independent formulas (ordinary least squares by the normal
    //! equations) and against the spread of the estimates over many noise draws.
    use super::*;

    /// A small deterministic generator: uniform and Gaussian draws.
    struct Rng(u64);
    impl Rng {
        fn uniform(&mut self) -> f64 {
            self.0 = self
                .0
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((self.0 >> 11) as f64 + 0.5) / (1u64 << 53) as f64
        }
        fn gauss(&mut self) -> f64 {
            let (u, v) = (self.uniform(), self.uniform());
            (-2.0 * u.ln()).sqrt() * (core::f64::consts::TAU * v).cos()
        }
    }

    /// Parameters of the size the screen's are: grams of mass, a rotor inertia, friction.
    const THETA: [f64; 8] = [0.014, 0.087, 0.062, 0.090, 0.047, 4.0e-5, 3.0e-4, 8.0e-3];

    /// Columns of very different sizes, as the energy regressor's are.
    const COLUMN_SIZE: [f64; 8] = [2.0, 1.0, 0.5, 1.5, 0.8, 300.0, 40.0, 6.0];

    fn regressor(rng: &mut Rng, rows: usize) -> DMatrix<f64> {
        DMatrix::from_fn(rows, 8, |_, c| COLUMN_SIZE[c] * (rng.uniform() - 0.5))
    }

    fn column_norms(x: &DMatrix<f64>) -> Vec<f64> {
        (0..x.ncols()).map(|c| x.column(c).norm()).collect()
    }

    fn noisy(rng: &mut Rng, x: &DMatrix<f64>, theta: &[f64; 8], sigma: f64) -> DVector<f64> {
        let clean = x * DVector::from_row_slice(theta);
        DVector::from_fn(x.nrows(), |r, _| clean[r] + sigma * rng.gauss())
    }

    /// The base model: every parameter 20 % off, as an unfitted model is.
    fn base() -> [f64; 8] {
        THETA.map(|t| 1.2 * t)
    }

    #[test]
    fn a_well_posed_regression_matches_ordinary_least_squares() {
        let mut rng = Rng(42);
        let (rows, sigma) = (40, 2e-4);
        let x = regressor(&mut rng, rows);
        let y = noisy(&mut rng, &x, &THETA, sigma);
        let theta0 = base();
        let reg = regress(&x, &y, &theta0, &column_norms(&x)).unwrap();
        assert_eq!(
            reg.free,
            (0..8).collect::<Vec<_>>(),
            "every parameter fitted"
        );
        assert_eq!(reg.identifiable.len(), 8, "all eight combinations kept");
        assert!(reg.cond_all < MAX_COND, "cond {}", reg.cond_all);

        // Independently: θ = (XᵀX)⁻¹ Xᵀ y, σ̂² = |y - Xθ|² / (n - p), cov = σ̂² (XᵀX)⁻¹.
        let xtx_inv = (x.transpose() * &x).try_inverse().unwrap();
        let ols = &xtx_inv * x.transpose() * &y;
        let r = &y - &x * &ols;
        let s2 = r.norm_squared() / (rows - 8) as f64;
        let mean = y.mean();
        let tss: f64 = y.iter().map(|v| (v - mean).powi(2)).sum();
        for p in 0..8 {
            let se = (s2 * xtx_inv[(p, p)]).sqrt();
            let rel = |a: f64, b: f64| (a - b).abs() / b.abs();
            assert!(
                rel(reg.theta[p], ols[p]) < 1e-6,
                "{}: {} vs OLS {}",
                PARAM_NAMES[p],
                reg.theta[p],
                ols[p]
            );
            assert!(
                rel(reg.se[p], se) < 1e-6,
                "{}: SE {} vs OLS {se}",
                PARAM_NAMES[p],
                reg.se[p]
            );
            // and the truth lies within a few standard errors of the estimate
            assert!(
                (reg.theta[p] - THETA[p]).abs() < 4.0 * reg.se[p],
                "{}: {} ± {} vs true {}",
                PARAM_NAMES[p],
                reg.theta[p],
                reg.se[p],
                THETA[p]
            );
        }
        let r2 = 1.0 - r.norm_squared() / tss;
        assert!((reg.r2 - r2).abs() < 1e-9, "R² {} vs {r2}", reg.r2);
        let r0 = &y - &x * DVector::from_row_slice(&theta0);
        let r2_base = 1.0 - r0.norm_squared() / tss;
        assert!((reg.r2_base - r2_base).abs() < 1e-9);
        assert!(reg.r2 > reg.r2_base, "the fit explains more than the base");
        assert!((reg.resid.norm() - r.norm()).abs() < 1e-9 * r.norm().max(1e-30));
    }

    #[test]
    fn standard_errors_are_the_spread_of_the_estimates_over_noise_draws() {
        let mut rng = Rng(7);
        let (rows, sigma, draws) = (60, 5e-4, 400);
        let x = regressor(&mut rng, rows);
        let scale = column_norms(&x);
        let theta0 = base();
        let (mut sum, mut sum_sq, mut se_sq) = ([0.0; 8], [0.0; 8], [0.0; 8]);
        let mut r2_sum = 0.0;
        for _ in 0..draws {
            let y = noisy(&mut rng, &x, &THETA, sigma);
            let reg = regress(&x, &y, &theta0, &scale).unwrap();
            for p in 0..8 {
                sum[p] += reg.theta[p];
                sum_sq[p] += reg.theta[p] * reg.theta[p];
                se_sq[p] += reg.se[p] * reg.se[p];
            }
            r2_sum += reg.r2;
        }
        let n = draws as f64;
        // The expected R²: 1 - (n - p) σ² / TSS of the clean signal plus the noise.
        let clean = &x * DVector::from_row_slice(&THETA);
        let mean = clean.mean();
        let signal: f64 = clean.iter().map(|v| (v - mean).powi(2)).sum();
        let noise = (rows - 1) as f64 * sigma * sigma;
        let r2_expected = 1.0 - (rows - 8) as f64 * sigma * sigma / (signal + noise);
        assert!(
            ((r2_sum / n) - r2_expected).abs() < 0.2 * (1.0 - r2_expected),
            "mean R² {} vs expected {r2_expected}",
            r2_sum / n
        );
        for p in 0..8 {
            let mean = sum[p] / n;
            let spread = (sum_sq[p] / n - mean * mean).sqrt();
            let se = (se_sq[p] / n).sqrt();
            // unbiased: the mean within 4 standard errors of the mean
            assert!(
                (mean - THETA[p]).abs() < 4.0 * spread / n.sqrt(),
                "{}: mean {mean} vs true {}",
                PARAM_NAMES[p],
                THETA[p]
            );
            // the reported SE is the spread (400 draws: ~3.5 % sampling error)
            assert!(
                (se / spread - 1.0).abs() < 0.12,
                "{}: SE {se} vs spread {spread}",
                PARAM_NAMES[p]
            );
        }
    }

    #[test]
    fn a_combination_the_data_cannot_split_is_reported_and_left_alone() {
        // Two masses whose columns are equal (links that always move together): only
        // their sum is determined.
        let mut rng = Rng(3);
        let (rows, sigma) = (80, 2e-4);
        let mut x = regressor(&mut rng, rows);
        for r in 0..rows {
            x[(r, 3)] = x[(r, 1)];
        }
        let y = noisy(&mut rng, &x, &THETA, sigma);
        let scale = column_norms(&x);
        let theta0 = base();
        let reg = regress(&x, &y, &theta0, &scale).unwrap();
        assert_eq!(reg.free, (0..8).collect::<Vec<_>>());
        assert!(reg.cond_all > 1e6, "cond {}", reg.cond_all);
        assert_eq!(reg.identifiable.len(), 7, "{:?}", reg.identifiable);
        // The sum appears as one combination, equal weights in the scaled units.
        let pair = reg
            .identifiable
            .iter()
            .find(|c| c.weights.iter().any(|(n, _)| n == "masses_kg[1]"))
            .expect("masses_kg[1] in a kept combination");
        let w = |name: &str| {
            pair.weights
                .iter()
                .find(|(n, _)| n == name)
                .map_or(0.0, |(_, w)| *w)
        };
        assert!(
            (w("masses_kg[1]") - w("masses_kg[3]")).abs() < 1e-6 && w("masses_kg[1]").abs() > 0.5,
            "{pair:?}"
        );
        // Fitted: m1 + m3 (what the data see), not the difference (kept at the base).
        let sum = |t: &[f64; 8]| t[1] + t[3];
        let sum_se = (reg.se[1].powi(2) + reg.se[3].powi(2)).sqrt();
        assert!(
            (sum(&reg.theta) - sum(&THETA)).abs() < 4.0 * sum_se,
            "{} ± {sum_se} vs {}",
            sum(&reg.theta),
            sum(&THETA)
        );
        let diff = |t: &[f64; 8]| t[1] - t[3];
        assert!(
            (diff(&reg.theta) - diff(&theta0)).abs() < 1e-9,
            "the undetermined direction moved: {} vs {}",
            diff(&reg.theta),
            diff(&theta0)
        );
        // the other parameters are still found
        for p in [0, 2, 4, 5, 6, 7] {
            assert!(
                (reg.theta[p] - THETA[p]).abs() < 4.0 * reg.se[p],
                "{}",
                PARAM_NAMES[p]
            );
        }
    }

    #[test]
    fn a_mass_the_data_make_negative_is_kept_at_the_base() {
        let mut rng = Rng(11);
        let x = regressor(&mut rng, 60);
        let mut truth = THETA;
        truth[2] = -0.01; // no physical mechanism: the data say "negative"
        let y = noisy(&mut rng, &x, &truth, 1e-4);
        let theta0 = base();
        let reg = regress(&x, &y, &theta0, &column_norms(&x)).unwrap();
        assert!(!reg.free.contains(&2), "free {:?}", reg.free);
        assert_eq!(reg.theta[2], theta0[2]);
        assert_eq!(reg.se[2], 0.0);
        assert_eq!(reg.free.len(), 7);
    }
}
