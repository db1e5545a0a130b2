//! `vscreen efficiency`: the global energy transfer efficiency f_p of a mass set.
//!
//! The paper's Sec. 5 measures how much of the mechanism's kinetic energy reaches the
//! screen: at a crank angle q, zeta_p(q) = E_p / T, the platform's kinetic energy over
//! the whole mechanism's (Eq. 18). Both are proportional to qd^2 in a 1-DOF mechanism,
//! so zeta_p depends on q only. f_p (Eq. 19) is its mean over one crank turn. The
//! paper's "before optimization" masses (13, 83, 65, 82, 44 g) give f_p ~ 0.35.
//!
//! Masses are grams on the command line (`--masses m1,m2,m3,m4,m5`: crank, coupler,
//! rocker, platform, strut) and kilograms inside; inertias scale with the masses.

use anyhow::Context as _;
use serde_json::json;

use super::common::{self, masses_g};
use super::plot::{self, Chart, Series};
use crate::model::{efficiency, Model, ModelError, Params};

/// Crank angles sampled for the zeta_p figure: one point per degree is smooth enough
/// to show every feature of a curve that varies on the scale of the four-bar's angles.
pub const PLOT_POINTS: usize = 361;

/// Command-line arguments of `vscreen efficiency`.
#[derive(clap::Args, Debug, Clone)]
pub struct Args {
    /// Link masses m1..m5 in grams (crank, coupler, rocker, platform, strut).
    /// Default: those of the configuration (the paper's 13,83,65,82,44).
    #[arg(long = "masses", value_name = "M1,M2,M3,M4,M5", value_parser = masses_g,
          allow_hyphen_values = true)]
    pub masses_g: Option<[f64; 5]>,
    /// --plot, --json, --config.
    #[command(flatten)]
    pub shared: common::Shared,
}

/// The parameters with the `--masses` override applied.
pub fn params_for(args: &Args) -> anyhow::Result<Params> {
    let base = common::load_params(args.shared.config.as_deref())?;
    Ok(match args.masses_g {
        Some(m) => base.with_masses_g(m),
        None => base,
    })
}

/// Run the command.
pub fn run(args: Args) -> anyhow::Result<()> {
    let params = params_for(&args)?;
    let masses_g = args
        .masses_g
        .unwrap_or_else(|| common::kg_to_g(params.masses_kg));
    let model = Model::new(params)
        .with_context(|| common::context("building the model", args.shared.config.as_deref()))?;
    let f_p = efficiency::f_p_model(&model).context("computing f_p")?;
    if let Some(dir) = &args.shared.plot {
        let curve = zeta_curve(&model).context("computing zeta_p over the turn")?;
        let dir = common::plot_dir(dir)?;
        let path = dir.join("zeta_p.svg");
        let title = format!(
            "Energy transfer efficiency over one crank turn (f_p = {f_p:.4}, masses {} g)",
            fmt_masses(&masses_g)
        );
        let mean = [(0.0, f_p), (360.0, f_p)];
        plot::line_chart(
            &path,
            &Chart {
                title: &title,
                x_label: "q (deg)",
                y_label: "zeta_p = E_p / T (dimensionless)",
                series: &[
                    Series {
                        name: "zeta_p(q)",
                        points: &curve,
                    },
                    Series {
                        name: "f_p (mean)",
                        points: &mean,
                    },
                ],
            },
        )
        .with_context(|| format!("--plot: {}", path.display()))?;
    }
    if args.shared.json {
        common::print_json(&json!({
            "f_p": f_p,
            "masses_g": masses_g,
            "samples_per_turn": efficiency::DEFAULT_SAMPLES,
            "config": common::config_json(&params, args.shared.config.as_deref()),
        }))
    } else {
        common::print_out(&format!(
            "masses m1..m5: {} g\nf_p (global energy transfer efficiency, Eq. 19): {f_p:.6}\n",
            fmt_masses(&masses_g)
        ))
    }
}

/// zeta_p at [`PLOT_POINTS`] crank angles over one turn, as (q in degrees, zeta_p).
pub fn zeta_curve(model: &Model) -> Result<Vec<(f64, f64)>, ModelError> {
    (0..PLOT_POINTS)
        .map(|i| {
            let q_deg = 360.0 * i as f64 / (PLOT_POINTS - 1) as f64;
            efficiency::zeta_p(model, q_deg.to_radians()).map(|z| (q_deg, z))
        })
        .collect()
}

/// `13, 83, 65, 82, 44` with up to 3 decimals, trailing zeros dropped.
pub fn fmt_masses(m: &[f64; 5]) -> String {
    m.iter()
        .map(|v| {
            let s = format!("{v:.3}");
            s.trim_end_matches('0').trim_end_matches('.').to_owned()
        })
        .collect::<Vec<_>>()
        .join(", ")
}
