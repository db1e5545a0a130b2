//! `vscreen simulate`: integrate the forward dynamics and report the motion law.
//!
//! The paper's Sec. 4 drive case is the default: a constant 0.05 N*m (50 N*mm) drive
//! torque at R1, crank angle q0 = 1.2 rad and speed qd0 = 1 rad/s at t = 0, integrated
//! to 0.15 s by the paper's Euler scheme (Eq. 15) with a 1e-4 s step. After each step
//! the platform's state (COM position, velocity, acceleration, angular velocity and
//! acceleration; z, alpha, beta) is evaluated from the crank's (q, qd, qdd).
//!
//! Outputs: a short table of the final state (default), a JSON summary (`--json`), a CSV
//! of every step (`--out`), SVG figures like the paper's Figs. 2 and 4-8 (`--plot DIR`).
//! Every argument is checked before anything runs. Memory does not grow with the run
//! (issue 10 item 11: 1e7 steps kept every sample, 2.4 GB): the summary keeps only the
//! last sample, the CSV is streamed to a temporary file that is renamed over `--out`
//! only when the run has succeeded (a failed run leaves nothing behind), and the plots
//! keep at most [`MAX_PLOT_SAMPLES`] samples, evenly decimated.
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::Context as _;
use serde_json::json;

use super::common::{self, finite_f64, positive_f64, MM_PER_M, NMM_PER_NM};
use super::plot::{self, Chart, Series};
use super::progress::Progress;
use crate::model::integrate::{self, State};
use crate::model::{Method, Model, ModelError, Params, PlatformState};

/// The most steps one run may take: 1e7 steps of ~300 bytes of record each is ~3 GB,
/// beyond which a typo in `--dt` is far likelier than a real need.
pub const MAX_STEPS: u64 = 10_000_000;

/// Most samples a figure is drawn from: a run with more steps is decimated evenly
/// (every k-th step, and always the last). 20,000 points are more than an SVG's width
/// can show and take ~6 MB.
pub const MAX_PLOT_SAMPLES: u64 = 20_000;

/// Largest |initial crank angle| accepted, rad. At 1e17 rad an f64 resolves 16 rad, so
/// the integration's small increments of q vanish and q freezes; at 1e6 rad it resolves
/// 1.2e-10 rad, far below any step's travel. The mechanism is periodic in q: an angle of
/// many turns means nothing more than its remainder.
pub const MAX_ABS_Q0_RAD: f64 = 1e6;

/// Integration scheme, as named on the command line.
#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
pub enum MethodArg {
    /// The paper's Eq. (15): qd += qdd dt, q += qd dt + qdd dt^2 / 2 (first order).
    Euler,
    /// Classical fourth-order Runge-Kutta.
    Rk4,
}

impl From<MethodArg> for Method {
    fn from(m: MethodArg) -> Method {
        match m {
            MethodArg::Euler => Method::Euler,
            MethodArg::Rk4 => Method::Rk4,
        }
    }
}

impl MethodArg {
    /// Name as written on the command line and in the JSON.
    pub fn name(self) -> &'static str {
        match self {
            MethodArg::Euler => "euler",
            MethodArg::Rk4 => "rk4",
        }
    }
}

/// Command-line arguments of `vscreen simulate`.
#[derive(clap::Args, Debug, Clone)]
pub struct Args {
    /// Constant drive torque at R1, N*m (counterclockwise about +x). Paper: 0.05.
    #[arg(long = "torque", allow_hyphen_values = true, value_name = "N_M", value_parser = finite_f64,
          default_value_t = 0.05, conflicts_with = "torque_nmm")]
    pub torque_nm: f64,
    /// The same drive torque in N*mm, as the paper writes it (50 N*mm = 0.05 N*m).
    #[arg(long = "torque-nmm", allow_hyphen_values = true, value_name = "N_MM", value_parser = finite_f64)]
    pub torque_nmm: Option<f64>,
    /// Initial crank angle q0, rad. Paper: 1.2.
    #[arg(long = "q0", allow_hyphen_values = true, value_name = "RAD", value_parser = finite_f64, default_value_t = 1.2)]
    pub q0_rad: f64,
    /// Initial crank speed qd0, rad/s. Paper: 1.
    #[arg(long = "qd0", allow_hyphen_values = true, value_name = "RAD_S", value_parser = finite_f64, default_value_t = 1.0)]
    pub qd0_rad_s: f64,
    /// End time, s (> 0). Paper: 0.15.
    #[arg(long = "t-end", allow_hyphen_values = true, value_name = "S", value_parser = positive_f64, default_value_t = 0.15)]
    pub t_end_s: f64,
    /// Integration step, s (> 0). Paper: 1e-4.
    #[arg(long = "dt", allow_hyphen_values = true, value_name = "S", value_parser = positive_f64, default_value_t = 1e-4)]
    pub dt_s: f64,
    /// Integration scheme. The paper uses Euler.
    #[arg(long = "method", value_enum, default_value_t = MethodArg::Euler)]
    pub method: MethodArg,
    /// Write every step to this CSV file (header names each column and its unit).
    #[arg(long = "out", value_name = "FILE")]
    pub out: Option<PathBuf>,
    /// --plot, --json, --config.
    #[command(flatten)]
    pub shared: common::Shared,
}

/// A validated run: what to integrate, SI throughout.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Plan {
    /// Drive torque, N*m.
    pub torque_nm: f64,
    /// Initial crank angle, rad.
    pub q0_rad: f64,
    /// Initial crank speed, rad/s.
    pub qd0_rad_s: f64,
    /// End time, s.
    pub t_end_s: f64,
    /// Nominal step, s.
    pub dt_s: f64,
    /// Number of steps; a last, shorter step lands exactly on `t_end_s` if needed.
    pub steps: u64,
    /// Scheme.
    pub method: MethodArg,
}

impl Plan {
    /// Check the arguments' combination (each number was already checked by clap) and
    /// fix the step count. Errors name the argument.
    pub fn from_args(a: &Args) -> anyhow::Result<Plan> {
        let torque_nm = match a.torque_nmm {
            Some(nmm) => nmm / NMM_PER_NM,
            None => a.torque_nm,
        };
        // The step count of `integrate::simulate`: t_end/dt rounded when it is a whole
        // number to within rounding (0.15/1e-4 = 1500.0000000000002 gives 1500 steps),
        // otherwise one more, shortened, step. Checked here so a typo is refused at once.
        let ratio = a.t_end_s / a.dt_s;
        let steps = if (ratio - ratio.round()).abs() <= 1e-9 * ratio.max(1.0) {
            ratio.round()
        } else {
            ratio.ceil()
        };
        if steps > MAX_STEPS as f64 {
            anyhow::bail!(
                "--t-end {} s / --dt {} s gives {steps} steps, more than the limit of {MAX_STEPS}",
                a.t_end_s,
                a.dt_s,
            );
        }
        // a step longer than the run would report the initial state as the result
        if a.dt_s > a.t_end_s {
            anyhow::bail!(
                "--dt {} s is longer than --t-end {} s: the step must be at most the run's length",
                a.dt_s,
                a.t_end_s,
            );
        }
        if a.q0_rad.abs() > MAX_ABS_Q0_RAD {
            anyhow::bail!(
                "--q0 {} rad is beyond +-{MAX_ABS_Q0_RAD:e} rad: an f64 that large cannot \
                 resolve the crank's motion (give the angle within a turn)",
                a.q0_rad
            );
        }
        Ok(Plan {
            torque_nm,
            q0_rad: a.q0_rad,
            qd0_rad_s: a.qd0_rad_s,
            t_end_s: a.t_end_s,
            dt_s: a.dt_s,
            steps: steps as u64,
            method: a.method,
        })
    }
}

/// The crank's and the platform's state at one instant.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Sample {
    /// Time, s.
    pub t_s: f64,
    /// Crank angle, rad.
    pub q_rad: f64,
    /// Crank speed, rad/s.
    pub qd_rad_s: f64,
    /// Crank acceleration, rad/s^2.
    pub qdd_rad_s2: f64,
    /// Kinetic + potential energy of the mechanism, J.
    pub energy_j: f64,
    /// Work done by the drive torque since t = 0, J (`sum tau dq`; with friction off
    /// it equals the change of `energy_j`).
    pub drive_work_j: f64,
    /// The platform's motion (COM, velocity, acceleration, angular rates, z/alpha/beta).
    pub platform: PlatformState,
}

/// A finished run.
#[derive(Debug, Clone)]
pub struct Run {
    /// What was integrated.
    pub plan: Plan,
    /// The initial state and one sample after every step (`plan.steps + 1` samples).
    pub samples: Vec<Sample>,
}

/// Integrate the plan on the given parameters (pure: no I/O), keeping every sample. The
/// model is built first, so a configuration that cannot be assembled over a full crank
/// turn is refused before the first step. For runs of any length use [`simulate_each`].
pub fn simulate(params: &Params, plan: &Plan) -> Result<Run, ModelError> {
    simulate_observed(params, plan, |_| {})
}

/// [`simulate`], telling `on_step` the number of steps done after every step (for a
/// progress bar).
pub fn simulate_observed(
    params: &Params,
    plan: &Plan,
    mut on_step: impl FnMut(u64),
) -> Result<Run, ModelError> {
    let capacity = usize::try_from(plan.steps + 1).unwrap_or(0);
    let mut samples: Vec<Sample> = Vec::with_capacity(capacity);
    simulate_each(params, plan, |k, s| {
        samples.push(*s);
        on_step(k);
    })?;
    Ok(Run {
        plan: *plan,
        samples,
    })
}

/// Integrate the plan, handing `on_sample` each sample with its index (0 is the initial
/// state, `plan.steps` the last) and keeping none: memory does not depend on the run's
/// length. Returns the last sample.
pub fn simulate_each(
    params: &Params,
    plan: &Plan,
    mut on_sample: impl FnMut(u64, &Sample),
) -> Result<Sample, ModelError> {
    let model = Model::new(*params)?;
    let mut energy_err = None;
    let mut drive_work_j = 0.0;
    let mut prev: Option<(f64, f64)> = None; // (q, tau) of the previous sample
    let mut index = 0u64;
    let mut last = Sample::default();
    integrate::simulate(
        &model,
        State {
            t_s: 0.0,
            q_rad: plan.q0_rad,
            qd_rad_s: plan.qd0_rad_s,
        },
        plan.torque_nm,
        plan.dt_s,
        plan.t_end_s,
        plan.method.into(),
        |s| {
            // The torque is held over each step, so its work is tau times the crank's
            // travel during the step.
            if let Some((q, tau)) = prev {
                drive_work_j += tau * (s.state.q_rad - q);
            }
            prev = Some((s.state.q_rad, s.tau_nm));
            let energy_j = match model.energy(s.state.q_rad, s.state.qd_rad_s) {
                Ok(e) => e.total_j(),
                Err(e) => {
                    energy_err.get_or_insert(e);
                    f64::NAN
                }
            };
            last = Sample {
                t_s: s.state.t_s,
                q_rad: s.state.q_rad,
                qd_rad_s: s.state.qd_rad_s,
                qdd_rad_s2: s.qdd_rad_s2,
                energy_j,
                drive_work_j,
                platform: s.platform,
            };
            on_sample(index, &last);
            index += 1;
        },
    )?;
    if let Some(e) = energy_err {
        return Err(e);
    }
    Ok(last)
}

/// CSV header: one column per quantity, each named with its unit. `z_m_s` is dz/dt in
/// m/s, `alpha_rad_s2` is d2(alpha)/dt2 in rad/s^2, and so on.
pub const CSV_HEADER: &str = "t_s,q_rad,qd_rad_s,qdd_rad_s2,\
com_x_m,com_y_m,com_z_m,z_m,alpha_rad,beta_rad,\
v_x_m_s,v_y_m_s,v_z_m_s,a_x_m_s2,a_y_m_s2,a_z_m_s2,\
omega_x_rad_s,omega_y_rad_s,omega_z_rad_s,eps_x_rad_s2,eps_y_rad_s2,eps_z_rad_s2,\
z_m_s,alpha_rad_s,beta_rad_s,z_m_s2,alpha_rad_s2,beta_rad_s2,acc_g,energy_j,drive_work_j";

/// Number of columns of [`CSV_HEADER`].
pub const CSV_COLUMNS: usize = 31;

/// One CSV row's values, in [`CSV_HEADER`]'s order.
fn csv_row(s: &Sample) -> [f64; CSV_COLUMNS] {
    let p = &s.platform;
    [
        s.t_s,
        s.q_rad,
        s.qd_rad_s,
        s.qdd_rad_s2,
        p.com_m[0],
        p.com_m[1],
        p.com_m[2],
        p.z_m,
        p.alpha_rad,
        p.beta_rad,
        p.vel_m_s[0],
        p.vel_m_s[1],
        p.vel_m_s[2],
        p.acc_m_s2[0],
        p.acc_m_s2[1],
        p.acc_m_s2[2],
        p.omega_rad_s[0],
        p.omega_rad_s[1],
        p.omega_rad_s[2],
        p.omega_dot_rad_s2[0],
        p.omega_dot_rad_s2[1],
        p.omega_dot_rad_s2[2],
        p.z_m_s,
        p.alpha_rad_s,
        p.beta_rad_s,
        p.z_m_s2,
        p.alpha_rad_s2,
        p.beta_rad_s2,
        p.acc_g,
        s.energy_j,
        s.drive_work_j,
    ]
}

/// The run as CSV text, header first, one row per sample, full precision (Rust prints
/// the shortest text that reads back to the same f64).
pub fn to_csv(run: &Run) -> String {
    let mut out = String::with_capacity(CSV_HEADER.len() + 1 + run.samples.len() * 600);
    out.push_str(CSV_HEADER);
    out.push('\n');
    for s in &run.samples {
        push_csv_row(&mut out, s);
    }
    out
}

/// Appends one sample's CSV row (with its newline) to `out`.
fn push_csv_row(out: &mut String, s: &Sample) {
    for (i, v) in csv_row(s).iter().enumerate() {
        if i > 0 {
            out.push(',');
        }
        let _ = write!(out, "{v}");
    }
    out.push('\n');
}

/// A CSV streamed to a temporary file beside `--out`, renamed over it by
/// [`CsvStream::finish`]; dropped unfinished (a failed run), the temporary is removed.
struct CsvStream {
    out: std::io::BufWriter<std::fs::File>,
    tmp: PathBuf,
    path: PathBuf,
    row: String,
    error: Option<std::io::Error>,
    done: bool,
}

impl CsvStream {
    fn create(path: &Path) -> anyhow::Result<CsvStream> {
        use std::io::Write as _;
        let name = path
            .file_name()
            .map_or_else(|| "out".to_string(), |n| n.to_string_lossy().into_owned());
        let tmp = path.with_file_name(format!(".{name}.tmp{}", std::process::id()));
        let file = std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(&tmp)
            .with_context(|| format!("--out: cannot create {}", tmp.display()))?;
        let mut s = CsvStream {
            out: std::io::BufWriter::with_capacity(1 << 16, file),
            tmp,
            path: path.to_path_buf(),
            row: String::with_capacity(1024),
            error: None,
            done: false,
        };
        if let Err(e) = writeln!(s.out, "{CSV_HEADER}") {
            s.error = Some(e);
        }
        Ok(s)
    }

    /// Writes one row; the first error is kept (and stops further writing).
    fn push(&mut self, sample: &Sample) {
        use std::io::Write as _;
        if self.error.is_some() {
            return;
        }
        self.row.clear();
        push_csv_row(&mut self.row, sample);
        if let Err(e) = self.out.write_all(self.row.as_bytes()) {
            self.error = Some(e);
        }
    }

    fn finish(mut self) -> anyhow::Result<()> {
        use std::io::Write as _;
        let what = || format!("--out: cannot write {}", self.tmp.display());
        if let Some(e) = self.error.take() {
            return Err(e).with_context(what);
        }
        self.out.flush().with_context(what)?;
        self.out.get_ref().sync_all().with_context(what)?;
        std::fs::rename(&self.tmp, &self.path)
            .with_context(|| format!("--out: cannot write {}", self.path.display()))?;
        self.done = true;
        Ok(())
    }
}

impl Drop for CsvStream {
    fn drop(&mut self) {
        if !self.done {
            let _ = std::fs::remove_file(&self.tmp);
        }
    }
}

/// The JSON summary: the final state, every quantity named with its unit, and the
/// configuration used.
pub fn to_json(run: &Run, params: &Params, config: Option<&Path>) -> serde_json::Value {
    let f = run.samples.last().copied().unwrap_or_default();
    let p = &run.plan;
    json!({
        "t_s": f.t_s,
        "q_rad": f.q_rad,
        "q_deg": f.q_rad.to_degrees(),
        "qd_rad_s": f.qd_rad_s,
        "qdd_rad_s2": f.qdd_rad_s2,
        "energy_j": f.energy_j,
        "drive_work_j": f.drive_work_j,
        "platform": f.platform,
        "steps": p.steps,
        "run": {
            "torque_nm": p.torque_nm,
            "q0_rad": p.q0_rad,
            "qd0_rad_s": p.qd0_rad_s,
            "t_end_s": p.t_end_s,
            "dt_s": p.dt_s,
            "method": p.method.name(),
        },
        "config": common::config_json(params, config),
    })
}

/// The human-readable final-state table.
pub fn to_table(run: &Run) -> String {
    let f = run.samples.last().copied().unwrap_or_default();
    let pf = &f.platform;
    let p = &run.plan;
    let mut s = String::new();
    let _ = writeln!(
        s,
        "vscreen simulate: {} steps of {} s ({}), torque {} N*m, q0 {} rad, qd0 {} rad/s",
        p.steps,
        p.dt_s,
        p.method.name(),
        p.torque_nm,
        p.q0_rad,
        p.qd0_rad_s
    );
    let _ = writeln!(s, "final state:");
    let v3 = |v: [f64; 3]| format!("({:+.6e}, {:+.6e}, {:+.6e})", v[0], v[1], v[2]);
    let deg = |r: f64| format!("{r:.6} ({:.3} deg)", r.to_degrees());
    let rows: [(&str, String, &str); 15] = [
        ("t", format!("{:.6}", f.t_s), "s"),
        ("q", deg(f.q_rad), "rad"),
        ("qd", format!("{:.6}", f.qd_rad_s), "rad/s"),
        ("qdd", format!("{:.6}", f.qdd_rad_s2), "rad/s^2"),
        ("platform COM (x, y, z)", v3(pf.com_m), "m"),
        ("platform z", format!("{:.6e}", pf.z_m), "m"),
        ("platform alpha", deg(pf.alpha_rad), "rad"),
        ("platform beta", deg(pf.beta_rad), "rad"),
        ("COM velocity", v3(pf.vel_m_s), "m/s"),
        ("COM acceleration", v3(pf.acc_m_s2), "m/s^2"),
        ("|COM acceleration|", format!("{:.4}", pf.acc_g), "g"),
        ("angular velocity", v3(pf.omega_rad_s), "rad/s"),
        ("angular acceleration", v3(pf.omega_dot_rad_s2), "rad/s^2"),
        (
            "energy, kinetic + potential",
            format!("{:.6e}", f.energy_j),
            "J",
        ),
        (
            "drive work since t = 0",
            format!("{:.6e}", f.drive_work_j),
            "J",
        ),
    ];
    let w = rows.iter().map(|r| r.0.len()).max().unwrap_or(0);
    for (name, value, unit) in rows {
        let _ = writeln!(s, "  {name:<w$}  {value}  {unit}");
    }
    s
}

/// Which vector of a sample a figure shows.
type VectorOf = fn(&Sample) -> [f64; 3];

/// The time axis every figure shares.
const T_LABEL: &str = "t (s)";

/// Figs. 5-8: one vector each, its three components in one panel:
/// (file, title, y label, the vector).
const VECTOR_FIGURES: [(&str, &str, &str, VectorOf); 4] = [
    (
        "fig5_velocity.svg",
        "Fig. 5: platform COM velocity",
        "v (m/s)",
        |s| s.platform.vel_m_s,
    ),
    (
        "fig6_acceleration.svg",
        "Fig. 6: platform COM acceleration",
        "a (m/s^2)",
        |s| s.platform.acc_m_s2,
    ),
    (
        "fig7_angular_velocity.svg",
        "Fig. 7: platform angular velocity",
        "omega (rad/s)",
        |s| s.platform.omega_rad_s,
    ),
    (
        "fig8_angular_acceleration.svg",
        "Fig. 8: platform angular acceleration",
        "epsilon (rad/s^2)",
        |s| s.platform.omega_dot_rad_s2,
    ),
];

/// Write the paper's figures into `dir`: Fig. 2 (crank) and Figs. 4-8 (platform),
/// plus the platform's z, alpha, beta. Returns the files written.
pub fn write_plots(run: &Run, dir: &Path) -> anyhow::Result<Vec<PathBuf>> {
    let mut written = vec![plot_crank(run, dir)?, plot_displacement(run, dir)?];
    for figure in VECTOR_FIGURES {
        written.push(plot_vector(run, dir, figure)?);
    }
    written.push(plot_pose(run, dir)?);
    Ok(written)
}

/// One panel of a figure that has one series per panel.
struct Panel<'a> {
    title: &'a str,
    y_label: &'a str,
    name: &'a str,
    points: Vec<(f64, f64)>,
}

/// One quantity of every sample against time.
fn column(run: &Run, f: impl Fn(&Sample) -> f64) -> Vec<(f64, f64)> {
    run.samples.iter().map(|s| (s.t_s, f(s))).collect()
}

/// The three components of a vector of every sample against time, times `scale`.
fn components(run: &Run, f: impl Fn(&Sample) -> [f64; 3], scale: f64) -> [Vec<(f64, f64)>; 3] {
    let n = run.samples.len();
    let mut out = [
        Vec::with_capacity(n),
        Vec::with_capacity(n),
        Vec::with_capacity(n),
    ];
    for s in &run.samples {
        for (o, c) in out.iter_mut().zip(f(s)) {
            o.push((s.t_s, c * scale));
        }
    }
    out
}

/// Panels stacked in `dir/file` under `title`; returns the path written.
fn stacked(dir: &Path, file: &str, title: &str, panels: &[Panel<'_>]) -> anyhow::Result<PathBuf> {
    let path = dir.join(file);
    let series: Vec<[Series<'_>; 1]> = panels
        .iter()
        .map(|p| {
            [Series {
                name: p.name,
                points: &p.points,
            }]
        })
        .collect();
    let charts: Vec<Chart<'_>> = panels
        .iter()
        .zip(&series)
        .map(|(p, series)| Chart {
            title: p.title,
            x_label: T_LABEL,
            y_label: p.y_label,
            series,
        })
        .collect();
    plot::figure(&path, title, &charts).with_context(|| format!("--plot: {}", path.display()))?;
    Ok(path)
}

/// Fig. 2: the crank. The paper plots q in degrees (60 .. 146 deg).
fn plot_crank(run: &Run, dir: &Path) -> anyhow::Result<PathBuf> {
    stacked(
        dir,
        "fig2_crank.svg",
        "Fig. 2: crank (generalized coordinate q) vs time",
        &[
            Panel {
                title: "(a) generalized coordinate",
                y_label: "q (deg)",
                name: "q",
                points: column(run, |s| s.q_rad.to_degrees()),
            },
            Panel {
                title: "(b) generalized speed",
                y_label: "qd (rad/s)",
                name: "qd",
                points: column(run, |s| s.qd_rad_s),
            },
            Panel {
                title: "(c) generalized acceleration",
                y_label: "qdd (rad/s^2)",
                name: "qdd",
                points: column(run, |s| s.qdd_rad_s2),
            },
        ],
    )
}

/// Fig. 4: COM displacement from its initial position, one panel per component
/// (their absolute positions differ by far more than their motions).
fn plot_displacement(run: &Run, dir: &Path) -> anyhow::Result<PathBuf> {
    let c0 = run
        .samples
        .first()
        .map(|s| s.platform.com_m)
        .unwrap_or_default();
    let [dx, dy, dz] = components(
        run,
        |s| {
            [
                s.platform.com_m[0] - c0[0],
                s.platform.com_m[1] - c0[1],
                s.platform.com_m[2] - c0[2],
            ]
        },
        MM_PER_M,
    );
    let title = format!(
        "Fig. 4: platform COM displacement from ({:.1}, {:.1}, {:.1}) mm",
        c0[0] * MM_PER_M,
        c0[1] * MM_PER_M,
        c0[2] * MM_PER_M
    );
    let panel = |axis, y_label, points| Panel {
        title: axis,
        y_label,
        name: axis,
        points,
    };
    stacked(
        dir,
        "fig4_displacement.svg",
        &title,
        &[
            panel("x", "dx (mm)", dx),
            panel("y", "dy (mm)", dy),
            panel("z", "dz (mm)", dz),
        ],
    )
}

/// One of Figs. 5-8: a vector's three components in one panel.
fn plot_vector(
    run: &Run,
    dir: &Path,
    (file, title, y_label, vector): (&str, &str, &str, VectorOf),
) -> anyhow::Result<PathBuf> {
    let [x, y, z] = components(run, vector, 1.0);
    let path = dir.join(file);
    plot::line_chart(
        &path,
        &Chart {
            title,
            x_label: T_LABEL,
            y_label,
            series: &[
                Series {
                    name: "x",
                    points: &x,
                },
                Series {
                    name: "y",
                    points: &y,
                },
                Series {
                    name: "z",
                    points: &z,
                },
            ],
        },
    )
    .with_context(|| format!("--plot: {}", path.display()))?;
    Ok(path)
}

/// The paper's own output coordinates of the platform: z, alpha, beta.
fn plot_pose(run: &Run, dir: &Path) -> anyhow::Result<PathBuf> {
    stacked(
        dir,
        "platform_pose.svg",
        "Platform output coordinates z, alpha, beta vs time",
        &[
            Panel {
                title: "heave z",
                y_label: "z (mm)",
                name: "z",
                points: column(run, |s| s.platform.z_m * MM_PER_M),
            },
            Panel {
                title: "rotation alpha about x",
                y_label: "alpha (deg)",
                name: "alpha",
                points: column(run, |s| s.platform.alpha_rad.to_degrees()),
            },
            Panel {
                title: "rotation beta about R5",
                y_label: "beta (deg)",
                name: "beta",
                points: column(run, |s| s.platform.beta_rad.to_degrees()),
            },
        ],
    )
}

/// Run the command.
pub fn run(args: Args) -> anyhow::Result<()> {
    let plan = Plan::from_args(&args)?;
    let params = common::load_params(args.shared.config.as_deref())?;
    let plotting = args.shared.plot.is_some();
    // A bar on a terminal for a long run (1e7 steps take tens of seconds); never with
    // --json. Updated every 4096 steps: indicatif reads the clock on every update.
    let bar = Progress::new(plan.steps, "steps", Progress::wanted(args.shared.json));
    let mut csv = args.out.as_deref().map(CsvStream::create).transpose()?;
    // the figures' samples: every stride-th, and the last
    let stride = (plan.steps + 1).div_ceil(MAX_PLOT_SAMPLES).max(1);
    let mut plotted: Vec<Sample> = Vec::new();
    let last = simulate_each(&params, &plan, |k, s| {
        if let Some(c) = csv.as_mut() {
            c.push(s);
        }
        if plotting && (k % stride == 0 || k == plan.steps) {
            plotted.push(*s);
        }
        if k % 4096 == 0 {
            bar.set(k);
        }
    })
    .with_context(|| common::context("simulating", args.shared.config.as_deref()))?;
    bar.message("writing");
    bar.set(plan.steps);
    // the figure directory only once the run has succeeded: a failed run leaves nothing
    let plot_dir = args
        .shared
        .plot
        .as_deref()
        .map(common::plot_dir)
        .transpose()?;
    if let Some(c) = csv {
        c.finish()?;
    }
    if let Some(dir) = &plot_dir {
        write_plots(
            &Run {
                plan,
                samples: plotted,
            },
            dir,
        )?;
    }
    bar.finish();
    let summary = Run {
        plan,
        samples: vec![last],
    };
    if args.shared.json {
        common::print_json(&to_json(&summary, &params, args.shared.config.as_deref()))
    } else {
        common::print_out(&to_table(&summary))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn args(t_end_s: f64, dt_s: f64) -> Args {
        Args {
            torque_nm: 0.05,
            torque_nmm: None,
            q0_rad: 1.2,
            qd0_rad_s: 1.0,
            t_end_s,
            dt_s,
            method: MethodArg::Euler,
            out: None,
            shared: common::Shared::default(),
        }
    }

    #[test]
    fn csv_header_names_one_column_per_value() {
        let names: Vec<&str> = CSV_HEADER.split(',').collect();
        assert_eq!(names.len(), CSV_COLUMNS);
        let mut unique = names.clone();
        unique.sort_unstable();
        unique.dedup();
        assert_eq!(unique.len(), names.len(), "duplicate column names");
        // Every column carries its unit (or is dimensionless by name: acc_g is in g).
        for n in names {
            assert!(
                ["_s", "_m", "_rad", "_s2", "_g", "_j"]
                    .iter()
                    .any(|u| n.ends_with(u)),
                "column {n} has no unit suffix"
            );
        }
    }

    #[test]
    fn paper_case_is_1500_steps_despite_rounding() {
        // 0.15 / 1e-4 = 1500.0000000000002 in floating point.
        let p = Plan::from_args(&args(0.15, 1e-4)).unwrap();
        assert_eq!(p.steps, 1500);
    }

    #[test]
    fn torque_in_nmm_is_converted() {
        let mut a = args(0.15, 1e-4);
        a.torque_nmm = Some(50.0);
        assert_eq!(Plan::from_args(&a).unwrap().torque_nm, 0.05);
    }

    /// A step longer than the run is a typo (issue 10 item 11: `--dt 1e9` rounded to 0
    /// steps and reported the initial state with exit 0).
    #[test]
    fn a_step_longer_than_the_run_is_refused() {
        let e = Plan::from_args(&args(0.15, 1e9)).unwrap_err().to_string();
        assert!(e.contains("--dt") && e.contains("--t-end"), "{e}");
        assert!(Plan::from_args(&args(1e-4, 1e-3)).is_err());
        assert_eq!(Plan::from_args(&args(1e-3, 1e-3)).unwrap().steps, 1);
    }

    #[test]
    fn too_many_steps_refused_naming_both_arguments() {
        let e = Plan::from_args(&args(100.0, 1e-6)).unwrap_err().to_string();
        assert!(e.contains("--t-end") && e.contains("--dt"), "{e}");
    }

    /// The plan's step count must be the integrator's, or the CSV row count and the
    /// reported `steps` would disagree: a span that is not a whole number of steps ends
    /// with one short step landing exactly on t_end.
    #[test]
    fn plan_step_count_matches_the_integrator() {
        let params = Params::reference();
        for (t_end_s, dt_s) in [(0.15, 1e-4), (2.5e-4, 1e-4), (1e-3, 3e-4), (1e-3, 1e-3)] {
            let plan = Plan::from_args(&args(t_end_s, dt_s)).unwrap();
            let run = simulate(&params, &plan).unwrap();
            assert_eq!(run.samples.len() as u64, plan.steps + 1, "{t_end_s}/{dt_s}");
            let last = run.samples.last().unwrap();
            assert_eq!(last.t_s, t_end_s);
            assert_eq!(run.samples[0].q_rad, 1.2);
        }
    }

    #[test]
    fn csv_rows_read_back_to_the_samples() {
        let plan = Plan::from_args(&args(1e-3, 1e-4)).unwrap();
        let run = simulate(&Params::reference(), &plan).unwrap();
        let text = to_csv(&run);
        let rows: Vec<Vec<f64>> = text
            .lines()
            .skip(1)
            .map(|l| l.split(',').map(|c| c.parse().unwrap()).collect())
            .collect();
        assert_eq!(rows.len(), run.samples.len());
        for (row, s) in rows.iter().zip(&run.samples) {
            assert_eq!(row.as_slice(), csv_row(s).as_slice(), "lossless text");
        }
    }

    /// The energy and work columns are consistent: without friction, the change of
    /// kinetic + potential energy over the paper's case equals the drive work (RK4;
    /// the model's own tests hold this to 1e-9, the tool must not lose it).
    #[test]
    fn energy_change_equals_drive_work_without_friction() {
        let mut a = args(0.15, 1e-4);
        a.method = MethodArg::Rk4;
        let run = simulate(&Params::reference(), &Plan::from_args(&a).unwrap()).unwrap();
        let (first, last) = (run.samples[0], *run.samples.last().unwrap());
        assert_eq!(first.drive_work_j, 0.0);
        let expected_work_j = 0.05 * (last.q_rad - first.q_rad);
        assert!((last.drive_work_j - expected_work_j).abs() <= 1e-15);
        let de_j = last.energy_j - first.energy_j;
        assert!(
            (de_j - last.drive_work_j).abs() <= 1e-9 * last.drive_work_j,
            "dE {de_j} J vs W {} J",
            last.drive_work_j
        );
    }

    #[test]
    fn unassemblable_geometry_is_refused_before_any_step() {
        let mut p = Params::reference();
        p.geometry.l3_m = 0.01;
        let plan = Plan::from_args(&args(0.15, 1e-4)).unwrap();
        let e = simulate(&p, &plan).unwrap_err();
        assert!(matches!(e, ModelError::CannotAssemble { .. }), "{e}");
    }
}
