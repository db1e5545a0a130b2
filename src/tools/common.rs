//! What the three tools share: argument parsers that refuse bad numbers at the command
//! line (naming the argument, via clap), loading the configuration file, the unit
//! conversions of the human edge, and all-or-nothing file output.
use std::path::{Path, PathBuf};

use anyhow::Context as _;

use crate::model::Params;

/// The options every engineering command shares (`#[command(flatten)]` into each
/// command's arguments); which figures `--plot` writes is in each command's help.
#[derive(clap::Args, Debug, Clone, Default, PartialEq)]
pub struct Shared {
    /// Write the command's SVG figures into this directory.
    #[arg(long = "plot", value_name = "DIR")]
    pub plot: Option<PathBuf>,
    /// Print a machine-readable JSON summary (instead of the table).
    #[arg(long = "json")]
    pub json: bool,
    /// Mechanism parameters (TOML) over the reference prototype.
    #[arg(long = "config", value_name = "FILE")]
    pub config: Option<PathBuf>,
}

/// Grams per kilogram: masses are grams on the command line and in tables, kg inside.
pub const G_PER_KG: f64 = 1000.0;
/// N*mm per N*m: the paper states its drive torque as 50 N*mm.
pub const NMM_PER_NM: f64 = 1000.0;
/// Millimetres per metre, for platform displacements in figures.
pub const MM_PER_M: f64 = 1000.0;

/// Link masses in grams from kilograms, rounded to 1e-9 g so that a configuration's
/// 0.013 kg prints as 13 g and not as 13.000000000000002 g.
pub fn kg_to_g(masses_kg: [f64; 5]) -> [f64; 5] {
    masses_kg.map(|m| (m * G_PER_KG * 1e9).round() / 1e9)
}

/// Why a command-line number was refused (clap shows it after the argument's name).
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum ArgError {
    /// Not a number at all.
    #[error("{0:?} is not a number")]
    NotANumber(String),
    /// NaN or an infinity.
    #[error("{0:?} is not a finite number")]
    NotFinite(String),
    /// Zero or negative where a positive value is needed.
    #[error("must be > 0, got {0}")]
    NotPositive(f64),
    /// Negative where a non-negative value is needed.
    #[error("must be >= 0, got {0}")]
    Negative(f64),
    /// Not five masses.
    #[error("expected 5 comma-separated masses m1..m5 in grams, got {0}")]
    MassCount(usize),
    /// Mass `m{index}` is not a finite number.
    #[error("m{index}: {why}")]
    Mass {
        /// 1-based, as the paper numbers the links.
        index: usize,
        /// What is wrong with it.
        why: Box<ArgError>,
    },
    /// Mass `m{index}` is zero or negative.
    #[error("m{index} must be > 0 g, got {found}")]
    MassNotPositive {
        /// 1-based.
        index: usize,
        /// The value given, g.
        found: f64,
    },
}

/// clap value parser: a finite `f64` (NaN and infinities are refused, with the text).
pub fn finite_f64(s: &str) -> Result<f64, ArgError> {
    let v: f64 = s
        .trim()
        .parse()
        .map_err(|_| ArgError::NotANumber(s.to_string()))?;
    if !v.is_finite() {
        return Err(ArgError::NotFinite(s.to_string()));
    }
    Ok(v)
}

/// clap value parser: a finite, strictly positive `f64`.
pub fn positive_f64(s: &str) -> Result<f64, ArgError> {
    let v = finite_f64(s)?;
    if v <= 0.0 {
        return Err(ArgError::NotPositive(v));
    }
    Ok(v)
}

/// clap value parser: a finite, non-negative `f64`.
pub fn non_negative_f64(s: &str) -> Result<f64, ArgError> {
    let v = finite_f64(s)?;
    if v < 0.0 {
        return Err(ArgError::Negative(v));
    }
    Ok(v)
}

/// clap value parser: exactly five comma-separated link masses m1..m5 in grams, each
/// finite and strictly positive (a massless link makes the inertia singular).
pub fn masses_g(s: &str) -> Result<[f64; 5], ArgError> {
    let parts: Vec<&str> = s.split(',').map(str::trim).collect();
    if parts.len() != 5 {
        return Err(ArgError::MassCount(parts.len()));
    }
    let mut out = [0.0; 5];
    for (i, (slot, p)) in out.iter_mut().zip(&parts).enumerate() {
        let index = i + 1;
        let v = finite_f64(p).map_err(|e| ArgError::Mass {
            index,
            why: Box::new(e),
        })?;
        if v <= 0.0 {
            return Err(ArgError::MassNotPositive { index, found: v });
        }
        *slot = v;
    }
    Ok(out)
}

/// The parameters: the reference prototype, or `config` (a TOML file) over it.
pub fn load_params(config: Option<&Path>) -> anyhow::Result<Params> {
    let Some(path) = config else {
        return Ok(Params::reference());
    };
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("--config: cannot read config file {}", path.display()))?;
    Params::from_toml_str(&text)
        .with_context(|| format!("--config: config file {} refused", path.display()))
}

/// Error context for a computation on the parameters: what was being done (`doing`)
/// and what the parameters came from (`--config FILE` or the reference prototype).
pub fn context(doing: &str, config: Option<&Path>) -> String {
    match config {
        Some(p) => format!("{doing} with --config file {}", p.display()),
        None => format!("{doing} with the reference prototype"),
    }
}

/// The configuration used, for JSON summaries: the file (or null) and every parameter.
pub fn config_json(params: &Params, config: Option<&Path>) -> serde_json::Value {
    serde_json::json!({
        "file": config.map(|c| c.display().to_string()),
        "params": serde_json::to_value(params).unwrap_or(serde_json::Value::Null),
    })
}

/// Make sure the `--plot` directory exists (created if missing).
pub fn plot_dir(dir: &Path) -> anyhow::Result<PathBuf> {
    std::fs::create_dir_all(dir)
        .with_context(|| format!("--plot: cannot create directory {}", dir.display()))?;
    Ok(dir.to_path_buf())
}

/// Print a JSON value, pretty, to stdout.
pub fn print_json(value: &serde_json::Value) -> anyhow::Result<()> {
    let mut text = serde_json::to_string_pretty(value).context("formatting the JSON summary")?;
    text.push('\n');
    print_out(&text)
}

/// Write `text` to stdout. A closed pipe (`vscreen ... | head`) ends the output quietly
/// instead of panicking as `print!` does.
pub fn print_out(text: &str) -> anyhow::Result<()> {
    use std::io::Write as _;
    let mut out = std::io::stdout().lock();
    match out.write_all(text.as_bytes()).and_then(|()| out.flush()) {
        Err(e) if e.kind() != std::io::ErrorKind::BrokenPipe => Err(e).context("writing to stdout"),
        _ => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn finite_parser_refuses_nan_and_inf() {
        assert_eq!(finite_f64("1e-4"), Ok(1e-4));
        assert!(finite_f64("nan")
            .unwrap_err()
            .to_string()
            .contains("finite"));
        assert!(finite_f64("inf")
            .unwrap_err()
            .to_string()
            .contains("finite"));
        assert!(finite_f64("abc")
            .unwrap_err()
            .to_string()
            .contains("not a number"));
        assert!(positive_f64("0").is_err());
        assert!(positive_f64("-1").is_err());
        assert!(non_negative_f64("-0.5").is_err());
        assert_eq!(non_negative_f64("0"), Ok(0.0));
    }

    #[test]
    fn masses_parser_checks_count_and_sign() {
        assert_eq!(
            masses_g("13,83,65,82,44"),
            Ok([13.0, 83.0, 65.0, 82.0, 44.0])
        );
        assert!(masses_g("13,83,65,82")
            .unwrap_err()
            .to_string()
            .contains("got 4"));
        assert!(masses_g("13,83,65,82,44,1")
            .unwrap_err()
            .to_string()
            .contains("got 6"));
        assert!(masses_g("13,-83,65,82,44")
            .unwrap_err()
            .to_string()
            .contains("m2"));
        assert!(masses_g("13,83,0,82,44")
            .unwrap_err()
            .to_string()
            .contains("m3"));
        assert!(masses_g("13,83,65,nan,44")
            .unwrap_err()
            .to_string()
            .contains("m4"));
    }
}
