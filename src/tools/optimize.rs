//! `vscreen optimize`: the paper's Sec. 5 mass optimization, printed as its Table 3.
//!
//! Differential evolution over the five link masses m1..m5 (design variables, Eq. 16)
//! within the bounds of Table 1, under the total-mass constraint m1 + ... + m5 >= m_min
//! (Eq. 17; 236 g, the paper's optimized total, by default), maximising f_p (Eq. 19).
//! Paper settings by default: population 30, 200 generations, scaling factor dithered
//! in [0, 1], crossover in [0.8, 1]; deterministic under `--seed`.
//!
//! Because zeta_p(q) is a ratio of forms linear in the masses at every q, the problem's
//! true optimum can be computed independently ([`crate::model::optimize::exact_optimum`]);
//! the command reports it next to the DE result so a reader sees whether DE found it.
use std::fmt::Write as _;

use anyhow::Context as _;
use serde_json::json;

use super::common::{self, non_negative_f64};
use super::plot::{self, Chart, Series};
use crate::model::efficiency::{self, EfficiencyTable};
use crate::model::optimize::{self, DeConfig, DeResult};
use crate::model::{Model, ModelError, Params};

/// Command-line arguments of `vscreen optimize`.
#[derive(clap::Args, Debug, Clone)]
pub struct Args {
    /// Population size (>= 4: DE/rand/1 draws three partners distinct from the target).
    #[arg(long = "pop", allow_hyphen_values = true, value_name = "N", default_value_t = 30,
          value_parser = clap::value_parser!(u32).range(4..=100_000))]
    pub pop: u32,
    /// Number of generations (>= 1).
    #[arg(long = "iters", allow_hyphen_values = true, value_name = "N", default_value_t = 200,
          value_parser = clap::value_parser!(u32).range(1..=1_000_000))]
    pub iters: u32,
    /// Random seed; the same seed gives the same result.
    #[arg(
        long = "seed",
        allow_hyphen_values = true,
        value_name = "N",
        default_value_t = 1
    )]
    pub seed: u64,
    /// Minimum total mass m1 + ... + m5, grams (Eq. 17). The paper's optimized total.
    #[arg(long = "m-min", allow_hyphen_values = true, value_name = "G", default_value_t = 236.0,
          value_parser = non_negative_f64)]
    pub m_min_g: f64,
    /// --plot, --json, --config.
    #[command(flatten)]
    pub shared: common::Shared,
}

/// Everything the command reports.
#[derive(Debug, Clone)]
pub struct Outcome {
    /// The configuration's masses (the paper's Table 3 "before"), grams.
    pub before_masses_g: [f64; 5],
    /// Their f_p.
    pub before_f_p: f64,
    /// The DE's result (best masses, f_p, history, evaluations).
    pub de: DeResult,
    /// The true optimum by vertex enumeration: masses (grams) and f_p.
    pub exact_masses_g: [f64; 5],
    /// f_p at the true optimum.
    pub exact_f_p: f64,
    /// The settings used.
    pub config: DeConfig,
}

impl Outcome {
    /// Relative shortfall of the DE's f_p from the true optimum's (0 when DE found it).
    pub fn gap(&self) -> f64 {
        (self.exact_f_p - self.de.best_f_p) / self.exact_f_p
    }

    /// Whether the DE result is the true optimum, to 1e-6 in f_p: the vertex
    /// enumeration is exact, DE converges to it only to its own tolerance.
    pub fn de_is_optimal(&self) -> bool {
        self.gap().abs() <= EXACT_MATCH_REL
    }
}

/// Relative f_p difference within which the DE result counts as the exact optimum.
/// 30 x 200 generations of DE land within ~1e-9 of it; 1e-6 leaves room for short runs
/// that are still visibly converged.
pub const EXACT_MATCH_REL: f64 = 1e-6;

/// Percentage change from `a` to `b`.
fn change_pct(a: f64, b: f64) -> f64 {
    100.0 * (b - a) / a
}

/// The settings of the paper's Table 2 with the command line's overrides, checked
/// (errors name the argument).
pub fn de_config(args: &Args) -> anyhow::Result<DeConfig> {
    let cfg = DeConfig {
        pop: args.pop as usize,
        iters: args.iters as usize,
        seed: args.seed,
        m_min_g: args.m_min_g,
        ..DeConfig::default()
    };
    let max_total_g: f64 = cfg.bounds_g.iter().map(|b| b.1).sum();
    if cfg.m_min_g > max_total_g {
        anyhow::bail!(
            "--m-min {} g cannot be met: the upper bounds of Table 1 sum to {max_total_g} g",
            cfg.m_min_g
        );
    }
    cfg.validate().context("DE settings")?;
    Ok(cfg)
}

/// Run the optimization (pure: no I/O). One [`EfficiencyTable`] serves the "before"
/// f_p, the DE and the exact optimum, so all three see the same quadrature.
pub fn optimize(params: &Params, cfg: &DeConfig) -> Result<Outcome, ModelError> {
    let model = Model::new(*params)?;
    let table = EfficiencyTable::new(&model, efficiency::DEFAULT_SAMPLES)?;
    let before_masses_g = common::kg_to_g(params.masses_kg);
    let before_f_p = table.f_p_kg(&params.masses_kg);
    let de = optimize::differential_evolution_table(&table, cfg)?;
    let (exact_masses_g, exact_f_p) =
        optimize::exact_optimum_table(&table, &cfg.bounds_g, cfg.m_min_g)?;
    Ok(Outcome {
        before_masses_g,
        before_f_p,
        de,
        exact_masses_g,
        exact_f_p,
        config: *cfg,
    })
}

/// The paper's Table 3 with the exact-optimum check, as text.
pub fn to_table(o: &Outcome) -> String {
    let mut s = String::new();
    let c = &o.config;
    let _ = writeln!(
        s,
        "Differential evolution: population {}, {} generations, F in [{}, {}], CR in [{}, {}], seed {}, m1+..+m5 >= {} g, {} evaluations",
        c.pop, c.iters, c.f_range.0, c.f_range.1, c.cr_range.0, c.cr_range.1, c.seed, c.m_min_g, o.de.evaluations
    );
    let _ = writeln!(s);
    let _ = writeln!(
        s,
        "Table 3. Masses and energy transfer efficiency before and after optimization"
    );
    let _ = writeln!(
        s,
        "{:<16}{:>9}{:>9}{:>9}{:>9}{:>9}{:>10}{:>10}",
        "", "m1/g", "m2/g", "m3/g", "m4/g", "m5/g", "total/g", "f_p"
    );
    let row = |s: &mut String, name: &str, m: &[f64; 5], f: f64| {
        let _ = write!(s, "{name:<16}");
        for v in m {
            let _ = write!(s, "{v:>9.2}");
        }
        let _ = writeln!(s, "{:>10.2}{f:>10.4}", m.iter().sum::<f64>());
    };
    row(&mut s, "Before", &o.before_masses_g, o.before_f_p);
    row(&mut s, "After", &o.de.best_masses_g, o.de.best_f_p);
    let _ = write!(s, "{:<16}", "Change (%)");
    for (a, b) in o.before_masses_g.iter().zip(&o.de.best_masses_g) {
        let _ = write!(s, "{:>9.1}", change_pct(*a, *b));
    }
    let total_b: f64 = o.before_masses_g.iter().sum();
    let total_a: f64 = o.de.best_masses_g.iter().sum();
    let _ = writeln!(
        s,
        "{:>10.1}{:>10.1}",
        change_pct(total_b, total_a),
        change_pct(o.before_f_p, o.de.best_f_p)
    );
    row(&mut s, "Exact optimum", &o.exact_masses_g, o.exact_f_p);
    let _ = writeln!(s);
    let verdict = if o.de_is_optimal() {
        "DE found the exact optimum"
    } else {
        "DE did NOT reach the exact optimum (more --iters or a larger --pop)"
    };
    let _ = writeln!(
        s,
        "exact optimum check (vertex enumeration): f_p {:.9} vs DE {:.9}, relative gap {:.2e}: {verdict}",
        o.exact_f_p,
        o.de.best_f_p,
        o.gap()
    );
    s
}

/// The JSON summary.
pub fn to_json(
    o: &Outcome,
    params: &Params,
    config: Option<&std::path::Path>,
) -> serde_json::Value {
    let c = &o.config;
    let change: Vec<f64> = o
        .before_masses_g
        .iter()
        .zip(&o.de.best_masses_g)
        .map(|(a, b)| change_pct(*a, *b))
        .collect();
    json!({
        "before": { "masses_g": o.before_masses_g, "f_p": o.before_f_p },
        "after": {
            "masses_g": o.de.best_masses_g,
            "f_p": o.de.best_f_p,
            "total_g": o.de.best_masses_g.iter().sum::<f64>(),
            "feasible": o.de.feasible,
        },
        "change_pct": { "masses": change, "f_p": change_pct(o.before_f_p, o.de.best_f_p) },
        "history": o.de.history,
        "evaluations": o.de.evaluations,
        "exact_optimum": {
            "masses_g": o.exact_masses_g,
            "f_p": o.exact_f_p,
            "relative_gap": o.gap(),
            "de_is_optimal": o.de_is_optimal(),
        },
        "de": {
            "pop": c.pop,
            "iters": c.iters,
            "seed": c.seed,
            "m_min_g": c.m_min_g,
            "f_range": [c.f_range.0, c.f_range.1],
            "cr_range": [c.cr_range.0, c.cr_range.1],
            "bounds_g": c.bounds_g,
        },
        "config": common::config_json(params, config),
    })
}

/// Fig. 9: best f_p per generation, with the exact optimum as a reference line.
pub fn write_plot(o: &Outcome, dir: &std::path::Path) -> anyhow::Result<std::path::PathBuf> {
    let best: Vec<(f64, f64)> =
        o.de.history
            .iter()
            .enumerate()
            .map(|(i, f)| ((i + 1) as f64, *f))
            .collect();
    let n = best.len().max(1) as f64;
    let exact = [(1.0, o.exact_f_p), (n, o.exact_f_p)];
    let before = [(1.0, o.before_f_p), (n, o.before_f_p)];
    let path = dir.join("fig9_convergence.svg");
    let title = format!(
        "Fig. 9: differential evolution (population {}, seed {})",
        o.config.pop, o.config.seed
    );
    plot::line_chart(
        &path,
        &Chart {
            title: &title,
            x_label: "generation",
            y_label: "f_p (dimensionless)",
            series: &[
                Series {
                    name: "before optimization",
                    points: &before,
                },
                Series {
                    name: "exact optimum",
                    points: &exact,
                },
                Series {
                    name: "best f_p (DE)",
                    points: &best,
                },
            ],
        },
    )
    .with_context(|| format!("--plot: {}", path.display()))?;
    Ok(path)
}

/// zeta_p(q) over one crank turn before and after optimization, with both f_p: where in
/// the turn the new masses gain.
pub fn write_zeta_plot(
    o: &Outcome,
    params: &Params,
    dir: &std::path::Path,
) -> anyhow::Result<std::path::PathBuf> {
    let curve = |masses_g: [f64; 5]| -> anyhow::Result<Vec<(f64, f64)>> {
        let model = Model::new(params.with_masses_g(masses_g))?;
        Ok(super::efficiency::zeta_curve(&model)?)
    };
    let before = curve(o.before_masses_g).context("zeta_p before optimization")?;
    let after = curve(o.de.best_masses_g).context("zeta_p after optimization")?;
    let path = dir.join("zeta_p_before_after.svg");
    let before_name = format!("before (f_p = {:.4})", o.before_f_p);
    let after_name = format!("after (f_p = {:.4})", o.de.best_f_p);
    plot::line_chart(
        &path,
        &Chart {
            title: "Energy transfer efficiency over one crank turn, before and after optimization",
            x_label: "q (deg)",
            y_label: "zeta_p = E_p / T (dimensionless)",
            series: &[
                Series {
                    name: &before_name,
                    points: &before,
                },
                Series {
                    name: &after_name,
                    points: &after,
                },
            ],
        },
    )
    .with_context(|| format!("--plot: {}", path.display()))?;
    Ok(path)
}

/// Run the command.
pub fn run(args: Args) -> anyhow::Result<()> {
    let cfg = de_config(&args)?;
    let params = common::load_params(args.shared.config.as_deref())?;
    let outcome = optimize(&params, &cfg)
        .with_context(|| common::context("optimizing", args.shared.config.as_deref()))?;
    if let Some(dir) = &args.shared.plot {
        let dir = common::plot_dir(dir)?;
        write_plot(&outcome, &dir)?;
        write_zeta_plot(&outcome, &params, &dir)?;
    }
    if args.shared.json {
        common::print_json(&to_json(&outcome, &params, args.shared.config.as_deref()))
    } else {
        common::print_out(&to_table(&outcome))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn args() -> Args {
        Args {
            pop: 10,
            iters: 20,
            seed: 5,
            m_min_g: 236.0,
            shared: common::Shared::default(),
        }
    }

    #[test]
    fn unreachable_m_min_is_refused_by_name() {
        let mut a = args();
        a.m_min_g = 514.0; // Table 1's upper bounds sum to 513 g
        let e = de_config(&a).unwrap_err().to_string();
        assert!(e.contains("--m-min") && e.contains("513"), "{e}");
        a.m_min_g = 513.0;
        assert!(de_config(&a).is_ok());
    }

    #[test]
    fn change_is_in_percent() {
        assert_eq!(change_pct(13.0, 26.0), 100.0);
        assert!((change_pct(0.35, 0.55) - 57.142857142857).abs() < 1e-9);
    }

    #[test]
    fn outcome_respects_bounds_and_never_beats_the_exact_optimum() {
        let cfg = de_config(&args()).unwrap();
        let o = optimize(&Params::reference(), &cfg).unwrap();
        assert!(o.de.feasible);
        for (m, (lo, hi)) in o.de.best_masses_g.iter().zip(cfg.bounds_g) {
            assert!((lo..=hi).contains(m));
        }
        assert!(o.de.best_masses_g.iter().sum::<f64>() >= cfg.m_min_g - 1e-9);
        assert!(o.gap() >= -1e-12, "DE above the exact optimum: {}", o.gap());
        let table = to_table(&o);
        assert!(table.contains("Table 3") && table.contains("Change (%)"));
    }
}
