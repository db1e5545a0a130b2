//! Profile files: the TOML an operator writes, parsed and validated into the
//! [`TorqueProfile`] the loop runs.
//!
//! A profile says how the crank (joint R1) is driven: a `constant` torque, a
//! periodic `table` of torque over crank angle, `speed`-hold at a target
//! screen frequency (one screen cycle per crank turn), or a `sequence` of speed
//! targets, each ramped to and held by the same speed loop (the excitation
//! `vscreen identify` needs: `profiles/identify.toml`). It carries its own
//! limits, which may only tighten the daemon's configured ones.
//!
//! ```toml
//! name = "speed-hold-4hz"
//! mode = "speed"          # constant | table | speed | sequence
//! ramp_s = 3.0            # time to ramp from what is in force, s
//!
//! [speed]
//! target_hz = 4.0
//! kp_nm_per_rad_s = 0.02
//! ki_nm_per_rad = 0.2
//!
//! [limits]                # optional; each field defaults to the daemon's
//! torque_nm = 0.4
//! speed_rad_s = 40.0
//! ```
//!
//! A `table` profile gives `angle_deg = [...]` (degrees at this human edge,
//! radians inside) and either `torque_nm = [...]` or `torque_nmm = [...]`
//! (N*mm, as the paper quotes its drive torque). A `constant` profile gives
//! `torque_nm` or `torque_nmm` in its `[constant]` section. A `sequence`
//! profile gives the speed loop's gains and `steps = [{ target_hz, hold_s,
//! ramp_s }, ...]` in its `[sequence]` section; a step's `ramp_s` (from the
//! previous step's target, the first from the speed in force) defaults to the
//! profile's `ramp_s`. Every step's target must be holdable and every ramp
//! followable within the torque limit by the model.
//!
//! Every problem is reported with the file, the line and column, the field,
//! and what was expected, and all problems of a file are reported at once, so
//! an operator fixes the file in one pass. The content hash (FNV-1a 64 over
//! the file's bytes) identifies what was applied in logs and status.

use std::fmt;
use std::ops::Range;

use serde::Deserialize;
use toml::Spanned;

use crate::config::Limits;
use crate::control::profile::{ProfileLimits, ProfileMode, TorqueProfile, MAX_TABLE_POINTS};
use crate::control::stability::{check_gains, GainError, Judge};

/// Longest accepted ramp, s. Ten minutes is longer than any screen needs to
/// come up to speed; a larger value is almost surely milliseconds typed as
/// seconds.
pub const MAX_RAMP_S: f64 = 600.0;

/// Largest gap between neighbouring table angles (wrap-around included), deg.
/// A table must describe the whole turn: with points at most a quarter turn
/// apart the periodic interpolant stays anchored by what the operator wrote,
/// instead of inventing the torque over an unspecified half turn.
pub const MAX_TABLE_GAP_DEG: f64 = 90.0;

/// Fewest table points: a periodic cubic needs at least three.
pub const MIN_TABLE_POINTS: usize = 3;

/// Longest hold of one sequence step, s: an hour is longer than any
/// identification needs; more is almost surely a unit typo.
pub const MAX_HOLD_S: f64 = 3600.0;

/// Speeds sampled along a sequence ramp for its feasibility check (both ends
/// included); with [`RAMP_CHECK_ANGLES`] crank angles at each.
pub const RAMP_CHECK_SPEEDS: usize = 5;

/// Crank angles sampled over a turn at each speed of a ramp check (2 deg).
pub const RAMP_CHECK_ANGLES: usize = 180;

/// Crank angles sampled over one turn for the speed-hold feasibility check
/// (1 deg steps: the model's torque varies smoothly, well below 1 deg scale).
pub const HOLD_CHECK_SAMPLES: usize = 360;

/// The torque the model needs to drive the crank at a given state: the control
/// step's own trait (implemented for the mechanism model; tests use fakes).
pub use crate::control::dynamics::InverseDynamics;

/// FNV-1a, 64 bit, over `bytes`: a cheap, stable content hash for logs (not a
/// security measure: the socket's credentials are).
pub fn content_hash(bytes: &[u8]) -> u64 {
    const OFFSET: u64 = 0xcbf2_9ce4_8422_2325;
    const PRIME: u64 = 0x0000_0100_0000_01b3;
    bytes
        .iter()
        .fold(OFFSET, |h, &b| (h ^ u64::from(b)).wrapping_mul(PRIME))
}

/// What was wrong with one field.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum Problem {
    /// The TOML itself did not parse, or a field had the wrong type, was
    /// missing or unknown (toml's message, which says what it expected).
    #[error("{0}")]
    Syntax(String),
    /// A number was NaN or infinite.
    #[error("expected a finite number, found {}", crate::numfmt::Num(*.found))]
    NonFinite {
        /// The value found.
        found: f64,
    },
    /// `mode` named no known mode.
    #[error("unknown mode \"{found}\": expected one of \"constant\", \"table\", \"speed\", \"sequence\"")]
    UnknownMode {
        /// The mode found.
        found: String,
    },
    /// A number outside its allowed range.
    #[error("expected {expected}, found {}", crate::numfmt::Num(*.found))]
    OutOfRange {
        /// What was allowed, in words.
        expected: String,
        /// The value found.
        found: f64,
    },
    /// A limit wider than the daemon's configured one.
    #[error("{} is above the daemon's limit {}: a profile may only tighten the daemon's limits", crate::numfmt::Num(*.found), crate::numfmt::Num(*.daemon))]
    AboveDaemonLimit {
        /// The profile's value.
        found: f64,
        /// The daemon's value.
        daemon: f64,
    },
    /// The speed loop's gains make it unstable or poorly damped on the daemon's loop
    /// and the mechanism's inertia range (the message names the bound).
    #[error("{0}")]
    Gains(GainError),
    /// The section for the chosen mode is missing.
    #[error("mode \"{mode}\" needs a [{mode}] section")]
    MissingSection {
        /// The mode.
        mode: &'static str,
    },
    /// A section for another mode is present.
    #[error("section [{section}] does not apply to mode \"{mode}\": remove it")]
    ExtraSection {
        /// The stray section.
        section: &'static str,
        /// The chosen mode.
        mode: String,
    },
    /// Neither or both of two alternative fields were given.
    #[error("expected exactly one of {a} or {b}")]
    OneOf {
        /// First alternative.
        a: &'static str,
        /// Second alternative.
        b: &'static str,
    },
    /// A text field was unusable.
    #[error("expected {expected}")]
    BadText {
        /// What was expected.
        expected: &'static str,
    },
    /// Table angle and torque arrays differ in length.
    #[error("{angles} angles but {torques} torques: expected one torque per angle")]
    TableLengthMismatch {
        /// Number of angles.
        angles: usize,
        /// Number of torques.
        torques: usize,
    },
    /// Too few or too many table points.
    #[error("{found} points: expected {min} to {max}")]
    TableSize {
        /// Points given.
        found: usize,
        /// Fewest allowed.
        min: usize,
        /// Most allowed.
        max: usize,
    },
    /// Table angles not strictly increasing.
    #[error("angle {} deg at index {index} is not above the previous {} deg: expected strictly increasing angles", crate::numfmt::Num(*.found), crate::numfmt::Num(*.previous))]
    TableNotIncreasing {
        /// Index of the offending point.
        index: usize,
        /// Its angle, deg.
        found: f64,
        /// The previous angle, deg.
        previous: f64,
    },
    /// The table leaves part of the turn undescribed.
    #[error("gap of {} deg between {} and {} deg: expected the table to cover the whole turn with gaps of at most {} deg (wrap-around included)", crate::numfmt::Num(*.gap_deg), crate::numfmt::Num(*.from_deg), crate::numfmt::Num(*.to_deg), crate::numfmt::Num(*.max_gap_deg))]
    TableDoesNotCoverTurn {
        /// The largest gap, deg.
        gap_deg: f64,
        /// Where it starts, deg.
        from_deg: f64,
        /// Where it ends, deg.
        to_deg: f64,
        /// The largest allowed, deg.
        max_gap_deg: f64,
    },
    /// A point at 360 deg that disagrees with the one at 0 deg.
    #[error("the point at 360 deg ({} N*m) must equal the one at 0 deg ({} N*m): the table is periodic", crate::numfmt::Num(*.at_360), crate::numfmt::Num(*.at_0))]
    TableSeamMismatch {
        /// Torque at 0 deg.
        at_0: f64,
        /// Torque at 360 deg.
        at_360: f64,
    },
    /// A torque above the profile's torque limit.
    #[error("torque {} N*m exceeds the profile's torque limit {} N*m", crate::numfmt::Num(*.found_nm), crate::numfmt::Num(*.limit_nm))]
    TorqueAboveLimit {
        /// The torque, N*m.
        found_nm: f64,
        /// The limit, N*m.
        limit_nm: f64,
    },
    /// The speed is above the profile's speed limit.
    #[error("{} Hz is {speed_rad_s:.3} rad/s, above the speed limit {} rad/s", crate::numfmt::Num(*.target_hz), crate::numfmt::Num(*.limit_rad_s))]
    SpeedAboveLimit {
        /// Target, Hz.
        target_hz: f64,
        /// Target, rad/s.
        speed_rad_s: f64,
        /// Limit, rad/s.
        limit_rad_s: f64,
    },
    /// The model says the drive cannot hold this speed within the torque limit.
    #[error("holding {} Hz needs up to {peak_nm:.4} N*m (at crank angle {at_deg:.0} deg) by the model, above the torque limit {} N*m", crate::numfmt::Num(*.target_hz), crate::numfmt::Num(*.limit_nm))]
    SpeedNotHoldable {
        /// Target, Hz.
        target_hz: f64,
        /// Largest |torque| needed over a turn, N*m.
        peak_nm: f64,
        /// Where, deg.
        at_deg: f64,
        /// The torque limit in force, N*m.
        limit_nm: f64,
    },
    /// Too few or too many sequence steps.
    #[error("{found} steps: expected 1 to {max}")]
    SequenceSize {
        /// Steps given.
        found: usize,
        /// Most allowed.
        max: usize,
    },
    /// The model says the drive cannot follow a sequence ramp within the torque limit.
    #[error("ramping from {} Hz to {} Hz in {} s needs up to {peak_nm:.4} N*m (at {at_hz:.2} Hz, crank angle {at_deg:.0} deg) by the model, above the torque limit {} N*m: lengthen the ramp", crate::numfmt::Num(*.from_hz), crate::numfmt::Num(*.to_hz), crate::numfmt::Num(*.ramp_s), crate::numfmt::Num(*.limit_nm))]
    RampNotFollowable {
        /// Speed the ramp starts from, Hz.
        from_hz: f64,
        /// Speed it ends at, Hz.
        to_hz: f64,
        /// Its length, s.
        ramp_s: f64,
        /// Largest |torque| needed along it, N*m.
        peak_nm: f64,
        /// Where: speed, Hz.
        at_hz: f64,
        /// Where: crank angle, deg.
        at_deg: f64,
        /// The torque limit in force, N*m.
        limit_nm: f64,
    },
    /// The model could not evaluate the hold torque.
    #[error("the model cannot evaluate the hold torque at crank angle {at_deg:.0} deg: {reason}")]
    ModelFailed {
        /// Where, deg.
        at_deg: f64,
        /// The model's reason.
        reason: ModelFailure,
    },
}

/// Why the model could not give a torque.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum ModelFailure {
    /// The model refused the state.
    #[error("{0}")]
    Model(crate::control::dynamics::DynamicsError),
    /// It answered with a number that is not finite.
    #[error("non-finite torque {}", crate::numfmt::Num(*.0))]
    NonFinite(f64),
}

/// One problem, located.
#[derive(Debug, Clone, PartialEq)]
pub struct ProfileError {
    /// The file (as the operator named it).
    pub file: String,
    /// 1-based line, if known.
    pub line: Option<usize>,
    /// 1-based column, if known.
    pub column: Option<usize>,
    /// Dotted field path, e.g. `speed.target_hz` (empty for the whole file).
    pub field: String,
    /// What was wrong.
    pub problem: Problem,
}

impl fmt::Display for ProfileError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.file)?;
        if let Some(line) = self.line {
            write!(f, ":{line}")?;
            if let Some(col) = self.column {
                write!(f, ":{col}")?;
            }
        }
        if self.field.is_empty() {
            write!(f, ": {}", self.problem)
        } else {
            write!(f, ": field `{}`: {}", self.field, self.problem)
        }
    }
}

/// Every problem found in one profile file (never empty).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub struct ProfileErrors(pub Vec<ProfileError>);

impl fmt::Display for ProfileErrors {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for (i, e) in self.0.iter().enumerate() {
            if i > 0 {
                writeln!(f)?;
            }
            write!(f, "{e}")?;
        }
        Ok(())
    }
}

impl ProfileErrors {
    /// Whether any problem is of the kind `pred` matches (for tests and callers).
    pub fn any(&self, pred: impl Fn(&Problem) -> bool) -> bool {
        self.0.iter().any(|e| pred(&e.problem))
    }
}

/// A validated profile with what the check learned about it.
#[derive(Debug, Clone, PartialEq)]
pub struct CheckedProfile {
    /// The profile, ready for the loop.
    pub profile: TorqueProfile,
    /// For speed-hold: the largest |torque| the model needs over a turn at
    /// the target speed, N*m (the rest of the limit is the PI's headroom).
    /// For a sequence: the largest over its holds and ramps.
    pub hold_peak_nm: Option<f64>,
}

impl CheckedProfile {
    /// One human line describing the profile.
    pub fn summary(&self) -> String {
        let p = &self.profile;
        let what = match &p.mode {
            ProfileMode::Constant { torque_nm } => format!("constant {torque_nm} N*m"),
            ProfileMode::Table { angle_rad, .. } => format!("table of {} points", angle_rad.len()),
            ProfileMode::Speed { target_hz, .. } => match self.hold_peak_nm {
                Some(peak) => {
                    format!("speed-hold {target_hz} Hz (model needs up to {peak:.4} N*m)")
                }
                None => format!("speed-hold {target_hz} Hz"),
            },
            ProfileMode::Sequence { steps, .. } => {
                let (lo, hi) = steps.iter().fold((f64::INFINITY, 0.0f64), |(lo, hi), s| {
                    (lo.min(s.target_hz), hi.max(s.target_hz))
                });
                let total_s: f64 = steps.iter().map(|s| s.ramp_s + s.hold_s).sum();
                let peak = self
                    .hold_peak_nm
                    .map_or(String::new(), |p| format!(", model needs up to {p:.4} N*m"));
                format!(
                    "speed sequence of {} steps, {lo} .. {hi} Hz over {total_s} s{peak}",
                    steps.len()
                )
            }
        };
        format!(
            "\"{}\": {what}, ramp {} s, limits {} N*m / {} rad/s, hash {:016x}",
            p.name, p.ramp_s, p.limits.torque_nm, p.limits.speed_rad_s, p.content_hash
        )
    }
}

// ---- raw form, as serde reads it -------------------------------------------

type SpF = Spanned<f64>;

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawProfile {
    name: Spanned<String>,
    mode: Spanned<String>,
    ramp_s: SpF,
    constant: Option<Spanned<RawConstant>>,
    table: Option<Spanned<RawTable>>,
    speed: Option<Spanned<RawSpeed>>,
    sequence: Option<Spanned<RawSequence>>,
    limits: Option<Spanned<RawLimits>>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawConstant {
    torque_nm: Option<SpF>,
    torque_nmm: Option<SpF>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawTable {
    angle_deg: Spanned<Vec<SpF>>,
    torque_nm: Option<Spanned<Vec<SpF>>>,
    torque_nmm: Option<Spanned<Vec<SpF>>>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawSpeed {
    target_hz: SpF,
    // the spelling before the unit-suffix convention still loads
    #[serde(alias = "kp_nm_s_per_rad")]
    kp_nm_per_rad_s: SpF,
    ki_nm_per_rad: SpF,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawSequence {
    kp_nm_per_rad_s: SpF,
    ki_nm_per_rad: SpF,
    steps: Spanned<Vec<Spanned<RawStep>>>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawStep {
    target_hz: SpF,
    hold_s: SpF,
    ramp_s: Option<SpF>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawLimits {
    torque_nm: Option<SpF>,
    speed_rad_s: Option<SpF>,
}

/// Collects located problems while validating one file.
struct Report<'a> {
    file: &'a str,
    text: &'a str,
    errors: Vec<ProfileError>,
}

impl Report<'_> {
    fn push(&mut self, span: Option<Range<usize>>, field: &str, problem: Problem) {
        let (line, column) = match span {
            Some(s) => {
                let (l, c) = line_col(self.text, s.start);
                (Some(l), Some(c))
            }
            None => (None, None),
        };
        self.errors.push(ProfileError {
            file: self.file.to_string(),
            line,
            column,
            field: field.to_string(),
            problem,
        });
    }

    /// A finite number, or a located problem (returns None).
    fn finite(&mut self, v: &SpF, field: &str) -> Option<f64> {
        let x = *v.get_ref();
        if x.is_finite() {
            Some(x)
        } else {
            self.push(Some(v.span()), field, Problem::NonFinite { found: x });
            None
        }
    }

    /// A finite number within `[lo, hi]`, else a located problem.
    fn in_range(&mut self, v: &SpF, field: &str, lo: f64, hi: f64, expected: &str) -> Option<f64> {
        let x = self.finite(v, field)?;
        if x < lo || x > hi {
            self.push(
                Some(v.span()),
                field,
                Problem::OutOfRange {
                    expected: expected.to_string(),
                    found: x,
                },
            );
            return None;
        }
        Some(x)
    }
}

impl Report<'_> {
    /// A speed loop's PI gains from `[section]`: each finite and >= 0, then the pair
    /// judged for stability and damping on the daemon's loop (`judge`); a refused pair
    /// is reported at the gain to change, naming its bound. Every mode that closes a
    /// speed loop calls this.
    fn speed_gains(
        &mut self,
        section: &str,
        kp: &SpF,
        ki: &SpF,
        judge: &Judge,
    ) -> Option<(f64, f64)> {
        let kp_field = format!("{section}.kp_nm_per_rad_s");
        let ki_field = format!("{section}.ki_nm_per_rad");
        let kp_v = self.in_range(kp, &kp_field, 0.0, f64::MAX, "a gain >= 0");
        let ki_v = self.in_range(ki, &ki_field, 0.0, f64::MAX, "a gain >= 0");
        let (kp_v, ki_v) = (kp_v?, ki_v?);
        if let Err(e) = check_gains(judge, kp_v, ki_v) {
            let (span, field) = if e.is_kp() {
                (kp.span(), kp_field)
            } else {
                (ki.span(), ki_field)
            };
            self.push(Some(span), &field, Problem::Gains(e));
            return None;
        }
        Some((kp_v, ki_v))
    }
}

/// 1-based line and column of byte `offset` in `text`.
pub fn line_col(text: &str, offset: usize) -> (usize, usize) {
    let offset = offset.min(text.len());
    let before = &text.as_bytes()[..offset];
    let line = before.iter().filter(|&&b| b == b'\n').count() + 1;
    let line_start = before
        .iter()
        .rposition(|&b| b == b'\n')
        .map_or(0, |i| i + 1);
    let column = String::from_utf8_lossy(&before[line_start..])
        .chars()
        .count()
        + 1;
    (line, column)
}

/// Which field toml's error message names, if it names one (for the `field`
/// column of a syntax error; the message itself stays toml's).
fn field_from_toml_message(msg: &str) -> String {
    for pat in ["unknown field `", "missing field `"] {
        if let Some(i) = msg.find(pat) {
            let rest = &msg[i + pat.len()..];
            if let Some(j) = rest.find('`') {
                return rest[..j].to_string();
            }
        }
    }
    String::new()
}

/// The dotted key whose value sits at byte `offset` of `text` (for toml's
/// type errors, which name the type but not the key): the `key =` on that
/// line, under the nearest `[section]` header above it.
fn field_at(text: &str, offset: usize) -> String {
    let offset = offset.min(text.len());
    let line_start = text[..offset].rfind('\n').map_or(0, |i| i + 1);
    let line = text[line_start..].lines().next().unwrap_or("");
    let Some((key, _)) = line.split_once('=') else {
        return String::new();
    };
    let key = key.trim();
    if key.is_empty() || key.contains(['[', '#', '"']) {
        return String::new();
    }
    let section = text[..line_start]
        .lines()
        .rev()
        .map(str::trim)
        .find(|l| l.starts_with('[') && !l.starts_with("[["))
        .and_then(|l| l.strip_prefix('[')?.split(']').next())
        .map(str::trim);
    match section {
        Some(sec) if !sec.is_empty() => format!("{sec}.{key}"),
        _ => key.to_string(),
    }
}

/// Parses and validates a profile file's `text` (named `file` in errors)
/// against the daemon's `daemon_limits`, using `model` to check that a
/// speed-hold target can be held and `judge` (the daemon's speed loop) to check
/// that its gains are stable and well damped. All problems are returned at once.
pub fn parse_profile(
    file: &str,
    text: &str,
    daemon_limits: &Limits,
    model: &dyn InverseDynamics,
    judge: &Judge,
) -> Result<CheckedProfile, ProfileErrors> {
    let mut rep = Report {
        file,
        text,
        errors: Vec::new(),
    };
    let raw: RawProfile = match toml::from_str(text) {
        Ok(r) => r,
        Err(e) => {
            let msg = e.message().trim().to_string();
            let mut field = field_from_toml_message(&msg);
            if field.is_empty() {
                if let Some(span) = e.span() {
                    field = field_at(text, span.start);
                }
            }
            rep.push(e.span(), &field, Problem::Syntax(msg));
            return Err(ProfileErrors(rep.errors));
        }
    };
    let checked = validate(&mut rep, &raw, text, daemon_limits, model, judge);
    match checked {
        Some(c) if rep.errors.is_empty() => Ok(c),
        _ => Err(ProfileErrors(rep.errors)),
    }
}

/// Characters that make a name display as something it is not (issue 10
/// item 13: U+202E reverses the text after it in a terminal): the
/// bidirectional embeddings, overrides, isolates and marks, and the
/// zero-width and other invisible formatting characters.
fn is_bidi_or_invisible(c: char) -> bool {
    matches!(c,
        '\u{061C}' | '\u{200B}'..='\u{200F}' | '\u{202A}'..='\u{202E}'
        | '\u{2060}'..='\u{2069}' | '\u{FEFF}' | '\u{00AD}' | '\u{180E}')
}

/// The whole profile, top down: the name, the ramp, the limits, which section
/// the mode uses, then that section. Problems go to `rep`; `None` when there is
/// not enough left to build the profile.
fn validate(
    rep: &mut Report<'_>,
    raw: &RawProfile,
    text: &str,
    daemon: &Limits,
    model: &dyn InverseDynamics,
    judge: &Judge,
) -> Option<CheckedProfile> {
    let name = validate_name(rep, &raw.name);
    let ramp_s = rep.in_range(
        &raw.ramp_s,
        "ramp_s",
        0.0,
        MAX_RAMP_S,
        "a ramp time from 0 to 600 s",
    );
    let lim = raw.limits.as_ref().map(|l| l.get_ref());
    let torque_limit = tightened_limit(
        rep,
        lim.and_then(|l| l.torque_nm.as_ref()),
        "limits.torque_nm",
        daemon.torque_nm,
    );
    let speed_limit = tightened_limit(
        rep,
        lim.and_then(|l| l.speed_rad_s.as_ref()),
        "limits.speed_rad_s",
        daemon.speed_rad_s,
    );
    let mode_name = validate_mode_sections(rep, raw)?;
    let (mode, hold_peak_nm) = match mode_name {
        "constant" => {
            let c = required_section(rep, &raw.mode, raw.constant.as_ref(), "constant")?;
            (validate_constant(rep, c, torque_limit)?, None)
        }
        "table" => {
            let tb = required_section(rep, &raw.mode, raw.table.as_ref(), "table")?;
            (validate_table(rep, tb, torque_limit)?, None)
        }
        "sequence" => {
            let sq = required_section(rep, &raw.mode, raw.sequence.as_ref(), "sequence")?;
            validate_sequence(rep, sq, ramp_s?, torque_limit, speed_limit, model, judge)?
        }
        _ => {
            let sp = required_section(rep, &raw.mode, raw.speed.as_ref(), "speed")?;
            validate_speed(rep, sp.get_ref(), torque_limit, speed_limit, model, judge)?
        }
    };

    Some(CheckedProfile {
        profile: TorqueProfile {
            name,
            mode,
            ramp_s: ramp_s?,
            limits: ProfileLimits {
                torque_nm: torque_limit?,
                speed_rad_s: speed_limit?,
            },
            content_hash: content_hash(text.as_bytes()),
        },
        hold_peak_nm,
    })
}

/// The profile's name, trimmed: non-empty, at most 64 bytes, nothing that
/// makes it display as something else. A bad name is reported and comes back
/// empty (the other fields are still checked).
fn validate_name(rep: &mut Report<'_>, raw: &Spanned<String>) -> heapless::String<64> {
    let mut name = heapless::String::<64>::new();
    let trimmed = raw.get_ref().trim();
    if trimmed.is_empty()
        || trimmed
            .chars()
            .any(|c| c.is_control() || is_bidi_or_invisible(c))
        || name.push_str(trimmed).is_err()
    {
        rep.push(
            Some(raw.span()),
            "name",
            Problem::BadText {
                expected: "a non-empty name of at most 64 bytes without control, bidirectional or invisible formatting characters",
            },
        );
    }
    name
}

/// One `[limits]` entry: absent means the daemon's own; present, it must be
/// positive and may only tighten the daemon's.
fn tightened_limit(
    rep: &mut Report<'_>,
    v: Option<&SpF>,
    field: &str,
    daemon_value: f64,
) -> Option<f64> {
    let Some(v) = v else {
        return Some(daemon_value);
    };
    let x = rep.finite(v, field)?;
    if x <= 0.0 {
        rep.push(
            Some(v.span()),
            field,
            Problem::OutOfRange {
                expected: "a positive limit".into(),
                found: x,
            },
        );
        return None;
    }
    if x > daemon_value {
        rep.push(
            Some(v.span()),
            field,
            Problem::AboveDaemonLimit {
                found: x,
                daemon: daemon_value,
            },
        );
        return None;
    }
    Some(x)
}

/// The mode must be a known one, and the sections of the other modes absent
/// (each present one is reported). Returns the mode's name.
fn validate_mode_sections<'r>(rep: &mut Report<'_>, raw: &'r RawProfile) -> Option<&'r str> {
    let mode_name = raw.mode.get_ref().as_str();
    let known = ["constant", "table", "speed", "sequence"];
    if !known.contains(&mode_name) {
        rep.push(
            Some(raw.mode.span()),
            "mode",
            Problem::UnknownMode {
                found: mode_name.to_string(),
            },
        );
        return None;
    }
    let present = [
        ("constant", raw.constant.as_ref().map(|s| s.span())),
        ("table", raw.table.as_ref().map(|s| s.span())),
        ("speed", raw.speed.as_ref().map(|s| s.span())),
        ("sequence", raw.sequence.as_ref().map(|s| s.span())),
    ];
    for (section, span) in present {
        if section != mode_name {
            if let Some(span) = span {
                rep.push(
                    Some(span),
                    section,
                    Problem::ExtraSection {
                        section,
                        mode: mode_name.to_string(),
                    },
                );
            }
        }
    }
    Some(mode_name)
}

/// The section the mode needs, or a problem reported at `mode` when it is missing.
fn required_section<'r, T>(
    rep: &mut Report<'_>,
    mode: &Spanned<String>,
    section: Option<&'r Spanned<T>>,
    name: &'static str,
) -> Option<&'r Spanned<T>> {
    if section.is_none() {
        rep.push(
            Some(mode.span()),
            "mode",
            Problem::MissingSection { mode: name },
        );
    }
    section
}

/// The `[constant]` section: exactly one of `torque_nm` / `torque_nmm`, finite
/// and within the torque limit.
fn validate_constant(
    rep: &mut Report<'_>,
    c: &Spanned<RawConstant>,
    torque_limit: Option<f64>,
) -> Option<ProfileMode> {
    let torque_nm = match (&c.get_ref().torque_nm, &c.get_ref().torque_nmm) {
        (Some(t), None) => rep
            .finite(t, "constant.torque_nm")
            .map(|x| (x, t.span(), "constant.torque_nm")),
        (None, Some(t)) => rep
            .finite(t, "constant.torque_nmm")
            .map(|x| (x * 1e-3, t.span(), "constant.torque_nmm")),
        _ => {
            rep.push(
                Some(c.span()),
                "constant",
                Problem::OneOf {
                    a: "torque_nm",
                    b: "torque_nmm",
                },
            );
            None
        }
    };
    let (t, span, field) = torque_nm?;
    if let Some(limit_nm) = torque_limit {
        if t.abs() > limit_nm {
            rep.push(
                Some(span),
                field,
                Problem::TorqueAboveLimit {
                    found_nm: t,
                    limit_nm,
                },
            );
        }
    }
    Some(ProfileMode::Constant { torque_nm: t })
}

/// The `[speed]` section: a positive target within the speed limit that the
/// model says can be held within the torque limit, and stable gains. Returns the
/// mode and the peak torque the hold needs (when a torque limit was known).
fn validate_speed(
    rep: &mut Report<'_>,
    s: &RawSpeed,
    torque_limit: Option<f64>,
    speed_limit: Option<f64>,
    model: &dyn InverseDynamics,
    judge: &Judge,
) -> Option<(ProfileMode, Option<f64>)> {
    let target_hz = rep.finite(&s.target_hz, "speed.target_hz");
    let target_hz = target_hz.filter(|&f| {
        let ok = f > 0.0;
        if !ok {
            rep.push(
                Some(s.target_hz.span()),
                "speed.target_hz",
                Problem::OutOfRange {
                    expected: "a positive frequency, Hz".into(),
                    found: f,
                },
            );
        }
        ok
    });
    let gains = rep.speed_gains("speed", &s.kp_nm_per_rad_s, &s.ki_nm_per_rad, judge);
    let target_hz = target_hz?;
    let speed_rad_s = std::f64::consts::TAU * target_hz;
    if let Some(limit_rad_s) = speed_limit {
        if speed_rad_s > limit_rad_s {
            rep.push(
                Some(s.target_hz.span()),
                "speed.target_hz",
                Problem::SpeedAboveLimit {
                    target_hz,
                    speed_rad_s,
                    limit_rad_s,
                },
            );
        }
    }
    let hold_peak_nm = torque_limit.and_then(|limit_nm| {
        check_hold(rep, &s.target_hz, target_hz, speed_rad_s, limit_nm, model)
    });
    let (kp, ki) = gains?;
    let mode = ProfileMode::Speed {
        target_hz,
        kp_nm_per_rad_s: kp,
        ki_nm_per_rad: ki,
    };
    Some((mode, hold_peak_nm))
}

/// Whether the model says holding `speed_rad_s` stays within `limit_nm`;
/// reported at the target when not. Returns the peak torque when the model
/// could compute it.
fn check_hold(
    rep: &mut Report<'_>,
    target: &SpF,
    target_hz: f64,
    speed_rad_s: f64,
    limit_nm: f64,
    model: &dyn InverseDynamics,
) -> Option<f64> {
    match hold_torque_peak(model, speed_rad_s) {
        Ok((peak_nm, at_deg)) => {
            if peak_nm > limit_nm {
                rep.push(
                    Some(target.span()),
                    "speed.target_hz",
                    Problem::SpeedNotHoldable {
                        target_hz,
                        peak_nm,
                        at_deg,
                        limit_nm,
                    },
                );
            }
            Some(peak_nm)
        }
        Err((at_deg, reason)) => {
            rep.push(
                Some(target.span()),
                "speed.target_hz",
                Problem::ModelFailed { at_deg, reason },
            );
            None
        }
    }
}

/// Largest |inverse-dynamics torque| over one turn at constant crank speed
/// `qd_rad_s` (qdd = 0): what the drive must deliver to hold that speed.
/// Returns (peak N*m, crank angle deg where it occurs), or (angle, reason).
pub fn hold_torque_peak(
    model: &dyn InverseDynamics,
    qd_rad_s: f64,
) -> Result<(f64, f64), (f64, ModelFailure)> {
    let mut peak = (0.0_f64, 0.0_f64);
    for i in 0..HOLD_CHECK_SAMPLES {
        let q_rad = std::f64::consts::TAU * i as f64 / HOLD_CHECK_SAMPLES as f64;
        let at_deg = q_rad.to_degrees();
        let tau = model
            .inverse(q_rad, qd_rad_s, 0.0)
            .map_err(|e| (at_deg, ModelFailure::Model(e)))?;
        if !tau.is_finite() {
            return Err((at_deg, ModelFailure::NonFinite(tau)));
        }
        if tau.abs() > peak.0 {
            peak = (tau.abs(), at_deg);
        }
    }
    Ok(peak)
}

/// Largest |inverse-dynamics torque| along a linear speed ramp from
/// `from_rad_s` to `to_rad_s` over `ramp_s` (its constant acceleration applied
/// at every sampled speed). Returns (peak N*m, speed rad/s, crank angle deg),
/// or (angle, reason).
pub fn ramp_torque_peak(
    model: &dyn InverseDynamics,
    from_rad_s: f64,
    to_rad_s: f64,
    ramp_s: f64,
) -> Result<(f64, f64, f64), (f64, ModelFailure)> {
    let qdd = (to_rad_s - from_rad_s) / ramp_s;
    let mut peak = (0.0_f64, from_rad_s, 0.0_f64);
    for k in 0..RAMP_CHECK_SPEEDS {
        let qd = from_rad_s + (to_rad_s - from_rad_s) * k as f64 / (RAMP_CHECK_SPEEDS - 1) as f64;
        for i in 0..RAMP_CHECK_ANGLES {
            let q_rad = std::f64::consts::TAU * i as f64 / RAMP_CHECK_ANGLES as f64;
            let at_deg = q_rad.to_degrees();
            let tau = model
                .inverse(q_rad, qd, qdd)
                .map_err(|e| (at_deg, ModelFailure::Model(e)))?;
            if !tau.is_finite() {
                return Err((at_deg, ModelFailure::NonFinite(tau)));
            }
            if tau.abs() > peak.0 {
                peak = (tau.abs(), qd, at_deg);
            }
        }
    }
    Ok(peak)
}

/// The `[sequence]` section: gains, and every step's target, ramp and hold, each
/// checked against the limits and, by the model, for the torque it needs. The
/// first step's ramp is judged from rest (where a start begins). Returns the mode
/// and the largest torque the model needs over the holds and ramps.
fn validate_sequence(
    rep: &mut Report<'_>,
    sq: &Spanned<RawSequence>,
    default_ramp_s: f64,
    torque_limit: Option<f64>,
    speed_limit: Option<f64>,
    model: &dyn InverseDynamics,
    judge: &Judge,
) -> Option<(ProfileMode, Option<f64>)> {
    use crate::control::profile::{SequenceStep, MAX_SEQUENCE_STEPS};
    let q = sq.get_ref();
    // the same speed loop as a speed hold: the same stability check of its gains
    let gains = rep.speed_gains("sequence", &q.kp_nm_per_rad_s, &q.ki_nm_per_rad, judge);
    let raw_steps = q.steps.get_ref();
    if raw_steps.is_empty() || raw_steps.len() > MAX_SEQUENCE_STEPS {
        rep.push(
            Some(q.steps.span()),
            "sequence.steps",
            Problem::SequenceSize {
                found: raw_steps.len(),
                max: MAX_SEQUENCE_STEPS,
            },
        );
        return None;
    }
    let mut steps = heapless::Vec::<SequenceStep, MAX_SEQUENCE_STEPS>::new();
    let mut ok = true;
    let mut peak_all = 0.0f64;
    let mut prev_rad_s = 0.0f64; // the first ramp is judged from rest
    for (i, st) in raw_steps.iter().enumerate() {
        let st = st.get_ref();
        let f_target = format!("sequence.steps[{i}].target_hz");
        let f_ramp = format!("sequence.steps[{i}].ramp_s");
        let f_hold = format!("sequence.steps[{i}].hold_s");
        let target_hz = rep.finite(&st.target_hz, &f_target).filter(|&f| {
            let good = f > 0.0;
            if !good {
                rep.push(
                    Some(st.target_hz.span()),
                    &f_target,
                    Problem::OutOfRange {
                        expected: "a positive frequency, Hz".into(),
                        found: f,
                    },
                );
            }
            good
        });
        let ramp = match &st.ramp_s {
            Some(r) => rep.in_range(r, &f_ramp, 0.0, MAX_RAMP_S, "a ramp time from 0 to 600 s"),
            None => Some(default_ramp_s),
        };
        let hold = rep.in_range(
            &st.hold_s,
            &f_hold,
            0.0,
            MAX_HOLD_S,
            "a hold time from 0 to 3600 s",
        );
        let (Some(target_hz), Some(ramp_s), Some(hold_s)) = (target_hz, ramp, hold) else {
            ok = false;
            continue;
        };
        let speed_rad_s = std::f64::consts::TAU * target_hz;
        let span = Some(st.target_hz.span());
        if let Some(limit_rad_s) = speed_limit {
            if speed_rad_s > limit_rad_s {
                rep.push(
                    span.clone(),
                    &f_target,
                    Problem::SpeedAboveLimit {
                        target_hz,
                        speed_rad_s,
                        limit_rad_s,
                    },
                );
                ok = false;
            }
        }
        if let Some(limit_nm) = torque_limit {
            match hold_torque_peak(model, speed_rad_s) {
                Ok((peak_nm, at_deg)) => {
                    peak_all = peak_all.max(peak_nm);
                    if peak_nm > limit_nm {
                        rep.push(
                            span.clone(),
                            &f_target,
                            Problem::SpeedNotHoldable {
                                target_hz,
                                peak_nm,
                                at_deg,
                                limit_nm,
                            },
                        );
                        ok = false;
                    }
                }
                Err((at_deg, reason)) => {
                    rep.push(
                        span.clone(),
                        &f_target,
                        Problem::ModelFailed { at_deg, reason },
                    );
                    ok = false;
                }
            }
            if ramp_s > 0.0 {
                match ramp_torque_peak(model, prev_rad_s, speed_rad_s, ramp_s) {
                    Ok((peak_nm, at_rad_s, at_deg)) => {
                        peak_all = peak_all.max(peak_nm);
                        if peak_nm > limit_nm {
                            let field = if st.ramp_s.is_some() {
                                &f_ramp
                            } else {
                                "ramp_s"
                            };
                            let span = st.ramp_s.as_ref().map_or(span.clone(), |r| Some(r.span()));
                            rep.push(
                                span,
                                field,
                                Problem::RampNotFollowable {
                                    from_hz: prev_rad_s / std::f64::consts::TAU,
                                    to_hz: target_hz,
                                    ramp_s,
                                    peak_nm,
                                    at_hz: at_rad_s / std::f64::consts::TAU,
                                    at_deg,
                                    limit_nm,
                                },
                            );
                            ok = false;
                        }
                    }
                    Err((at_deg, reason)) => {
                        rep.push(span, &f_target, Problem::ModelFailed { at_deg, reason });
                        ok = false;
                    }
                }
            }
        }
        prev_rad_s = speed_rad_s;
        // capacity checked above (len <= MAX_SEQUENCE_STEPS)
        let _ = steps.push(SequenceStep {
            target_hz,
            ramp_s,
            hold_s,
        });
    }
    let (kp, ki) = gains?;
    if !ok {
        return None;
    }
    Some((
        ProfileMode::Sequence {
            steps,
            kp_nm_per_rad_s: kp,
            ki_nm_per_rad: ki,
        },
        torque_limit.map(|_| peak_all),
    ))
}

fn validate_table(
    rep: &mut Report<'_>,
    tb: &Spanned<RawTable>,
    torque_limit: Option<f64>,
) -> Option<ProfileMode> {
    let t = tb.get_ref();
    let (torques, field, scale) = match (&t.torque_nm, &t.torque_nmm) {
        (Some(v), None) => (v, "table.torque_nm", 1.0),
        (None, Some(v)) => (v, "table.torque_nmm", 1e-3),
        _ => {
            rep.push(
                Some(tb.span()),
                "table",
                Problem::OneOf {
                    a: "torque_nm",
                    b: "torque_nmm",
                },
            );
            return None;
        }
    };
    let angles = t.angle_deg.get_ref();
    let torques_v = torques.get_ref();
    if angles.len() != torques_v.len() {
        rep.push(
            Some(torques.span()),
            field,
            Problem::TableLengthMismatch {
                angles: angles.len(),
                torques: torques_v.len(),
            },
        );
        return None;
    }
    // finiteness first, every element, so the operator sees all bad entries
    let mut ok = true;
    let mut a_deg = Vec::with_capacity(angles.len());
    let mut t_nm = Vec::with_capacity(angles.len());
    for (i, (a, tq)) in angles.iter().zip(torques_v).enumerate() {
        let fa = format!("table.angle_deg[{i}]");
        let ft = format!("{field}[{i}]");
        let av = rep.finite(a, &fa);
        let tv = rep.finite(tq, &ft);
        match (av, tv) {
            (Some(av), Some(tv)) => {
                a_deg.push((av, a.span()));
                t_nm.push((tv * scale, tq.span(), ft));
            }
            _ => ok = false,
        }
    }
    if !ok {
        return None;
    }
    // a closing point at 360 deg duplicating 0 deg is accepted and dropped
    if a_deg.len() >= 2 && a_deg[0].0 == 0.0 && a_deg[a_deg.len() - 1].0 == 360.0 {
        let (first, last) = (t_nm[0].0, t_nm[t_nm.len() - 1].0);
        if first != last {
            let span = t_nm[t_nm.len() - 1].1.clone();
            rep.push(
                Some(span),
                field,
                Problem::TableSeamMismatch {
                    at_0: first,
                    at_360: last,
                },
            );
            return None;
        }
        a_deg.pop();
        t_nm.pop();
    }
    let n = a_deg.len();
    if !(MIN_TABLE_POINTS..=MAX_TABLE_POINTS).contains(&n) {
        rep.push(
            Some(t.angle_deg.span()),
            "table.angle_deg",
            Problem::TableSize {
                found: n,
                min: MIN_TABLE_POINTS,
                max: MAX_TABLE_POINTS,
            },
        );
        return None;
    }
    for (i, (a, span)) in a_deg.iter().enumerate() {
        if !(0.0..360.0).contains(a) {
            rep.push(
                Some(span.clone()),
                &format!("table.angle_deg[{i}]"),
                Problem::OutOfRange {
                    expected: "an angle in [0, 360) deg".into(),
                    found: *a,
                },
            );
            ok = false;
        }
        if i > 0 && *a <= a_deg[i - 1].0 {
            rep.push(
                Some(span.clone()),
                &format!("table.angle_deg[{i}]"),
                Problem::TableNotIncreasing {
                    index: i,
                    found: *a,
                    previous: a_deg[i - 1].0,
                },
            );
            ok = false;
        }
    }
    if !ok {
        return None;
    }
    // coverage: largest gap, the wrap from the last point back to the first included
    let mut worst = (
        a_deg[0].0 + 360.0 - a_deg[n - 1].0,
        a_deg[n - 1].0,
        a_deg[0].0,
    );
    for w in a_deg.windows(2) {
        let gap = w[1].0 - w[0].0;
        if gap > worst.0 {
            worst = (gap, w[0].0, w[1].0);
        }
    }
    if worst.0 > MAX_TABLE_GAP_DEG {
        rep.push(
            Some(t.angle_deg.span()),
            "table.angle_deg",
            Problem::TableDoesNotCoverTurn {
                gap_deg: worst.0,
                from_deg: worst.1,
                to_deg: worst.2,
                max_gap_deg: MAX_TABLE_GAP_DEG,
            },
        );
        ok = false;
    }
    if let Some(limit_nm) = torque_limit {
        for (tv, span, ft) in &t_nm {
            if tv.abs() > limit_nm {
                rep.push(
                    Some(span.clone()),
                    ft,
                    Problem::TorqueAboveLimit {
                        found_nm: *tv,
                        limit_nm,
                    },
                );
                ok = false;
            }
        }
    }
    if !ok {
        return None;
    }
    let mut angle_rad = heapless::Vec::new();
    let mut torque_nm = heapless::Vec::new();
    for ((a, _), (tv, _, _)) in a_deg.iter().zip(&t_nm) {
        // capacity was checked above (n <= MAX_TABLE_POINTS)
        let _ = angle_rad.push(a.to_radians());
        let _ = torque_nm.push(*tv);
    }
    Some(ProfileMode::Table {
        angle_rad,
        torque_nm,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A model whose hold torque is `base + slope * qd`, peaking at q = 90 deg.
    struct FakeModel {
        slope: f64,
    }
    impl InverseDynamics for FakeModel {
        fn inverse(
            &self,
            q: f64,
            qd: f64,
            _qdd: f64,
        ) -> Result<f64, crate::control::dynamics::DynamicsError> {
            Ok(0.01 * q.sin() + self.slope * qd)
        }
    }

    const LIMITS: Limits = Limits {
        torque_nm: 0.5,
        slew_nm_s: 50.0,
        speed_rad_s: 60.0,
    };
    const MODEL: FakeModel = FakeModel { slope: 0.001 };

    /// The reference prototype's 1 kHz loop, prepared once for all tests.
    fn judge() -> &'static Judge {
        static J: std::sync::OnceLock<Judge> = std::sync::OnceLock::new();
        J.get_or_init(|| Judge::new(&crate::control::stability::SpeedLoop::reference()))
    }

    fn check(text: &str) -> Result<CheckedProfile, ProfileErrors> {
        parse_profile("p.toml", text, &LIMITS, &MODEL, judge())
    }

    const SPEED: &str = "name = \"s\"\nmode = \"speed\"\nramp_s = 2\n[speed]\ntarget_hz = 4.0\nkp_nm_per_rad_s = 0.02\nki_nm_per_rad = 0.2\n";

    #[test]
    fn speed_profile_parses_and_inherits_daemon_limits() {
        let c = check(SPEED).unwrap();
        assert_eq!(
            c.profile.limits,
            ProfileLimits {
                torque_nm: 0.5,
                speed_rad_s: 60.0
            }
        );
        assert_eq!(c.profile.ramp_s, 2.0);
        assert!(matches!(c.profile.mode, ProfileMode::Speed { target_hz, .. } if target_hz == 4.0));
        assert_eq!(c.profile.content_hash, content_hash(SPEED.as_bytes()));
        // peak = 0.01 + 0.001 * 2*pi*4
        let want = 0.01 + 0.001 * std::f64::consts::TAU * 4.0;
        assert!((c.hold_peak_nm.unwrap() - want).abs() < 1e-9);
    }

    #[test]
    fn errors_name_file_line_and_field() {
        let text = SPEED.replace("target_hz = 4.0", "target_hz = nan");
        let e = check(&text).unwrap_err();
        assert_eq!(e.0.len(), 1, "{e}");
        assert_eq!(e.0[0].line, Some(5));
        assert_eq!(e.0[0].field, "speed.target_hz");
        assert!(matches!(e.0[0].problem, Problem::NonFinite { .. }));
        let s = e.to_string();
        assert!(
            s.starts_with("p.toml:5:13: field `speed.target_hz`: expected a finite number"),
            "{s}"
        );
    }

    #[test]
    fn unknown_mode_and_unknown_field_are_located() {
        let e = check(&SPEED.replace("\"speed\"", "\"sped\"")).unwrap_err();
        assert!(e.any(|p| matches!(p, Problem::UnknownMode { found } if found == "sped")));
        assert_eq!(e.0[0].line, Some(2));
        let e = check(&format!("{SPEED}bogus = 1\n")).unwrap_err();
        assert_eq!(e.0[0].field, "bogus", "{e}");
        assert_eq!(e.0[0].line, Some(8), "{e}");
        let e = check("name = \"x\"\nmode = \"speed\"\n").unwrap_err();
        assert!(e.to_string().contains("ramp_s"), "{e}");
    }

    #[test]
    fn limits_may_only_tighten() {
        let e = check(&format!("{SPEED}[limits]\ntorque_nm = 0.8\n")).unwrap_err();
        assert!(
            e.any(|p| matches!(p, Problem::AboveDaemonLimit { daemon, .. } if *daemon == 0.5)),
            "{e}"
        );
        assert_eq!(e.0[0].line, Some(9));
        let c = check(&format!(
            "{SPEED}[limits]\ntorque_nm = 0.3\nspeed_rad_s = 30\n"
        ))
        .unwrap();
        assert_eq!(
            c.profile.limits,
            ProfileLimits {
                torque_nm: 0.3,
                speed_rad_s: 30.0
            }
        );
        let e = check(&format!("{SPEED}[limits]\nspeed_rad_s = -1\n")).unwrap_err();
        assert!(e.any(|p| matches!(p, Problem::OutOfRange { .. })), "{e}");
    }

    #[test]
    fn speed_the_drive_cannot_hold_is_refused() {
        // 0.01 + 0.02 * 2*pi*4 = 0.51 N*m > 0.5
        let e = parse_profile(
            "p.toml",
            SPEED,
            &LIMITS,
            &FakeModel { slope: 0.02 },
            judge(),
        )
        .unwrap_err();
        assert!(e.any(|p| matches!(p, Problem::SpeedNotHoldable { at_deg, .. } if (*at_deg - 90.0).abs() < 1.0)), "{e}");
        // and a speed over the speed limit
        let e = check(&SPEED.replace("4.0", "12.0")).unwrap_err();
        assert!(
            e.any(|p| matches!(p, Problem::SpeedAboveLimit { .. })),
            "{e}"
        );
    }

    const TABLE: &str = "name = \"t\"\nmode = \"table\"\nramp_s = 1\n[table]\nangle_deg = [0, 90, 180, 270]\ntorque_nmm = [50, 20, -10, 20]\n";

    #[test]
    fn table_in_nmm_and_degrees_converts_to_si() {
        let c = check(TABLE).unwrap();
        let ProfileMode::Table {
            angle_rad,
            torque_nm,
        } = c.profile.mode
        else {
            panic!("not a table")
        };
        assert_eq!(angle_rad.len(), 4);
        assert!((angle_rad[1] - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
        assert!((torque_nm[0] - 0.05).abs() < 1e-12);
        // a closing point at 360 equal to 0 is dropped, a different one refused
        let closed = TABLE.replace("270]", "270, 360]").replace("20]", "20, 50]");
        assert_eq!(
            check(&closed).unwrap().profile.mode,
            check(TABLE).unwrap().profile.mode
        );
        let e = check(&TABLE.replace("270]", "270, 360]").replace("20]", "20, 40]")).unwrap_err();
        assert!(
            e.any(|p| matches!(p, Problem::TableSeamMismatch { .. })),
            "{e}"
        );
    }

    #[test]
    fn table_must_increase_and_cover_the_turn() {
        let e = check(&TABLE.replace("[0, 90, 180, 270]", "[0, 90, 90, 270]")).unwrap_err();
        assert!(
            e.any(|p| matches!(p, Problem::TableNotIncreasing { index: 2, .. })),
            "{e}"
        );
        assert_eq!(e.0[0].field, "table.angle_deg[2]");
        let e = check(&TABLE.replace("[0, 90, 180, 270]", "[0, 30, 60, 90]")).unwrap_err();
        assert!(
            e.any(
                |p| matches!(p, Problem::TableDoesNotCoverTurn { gap_deg, .. } if *gap_deg == 270.0)
            ),
            "{e}"
        );
        let e = check(&TABLE.replace("[0, 90, 180, 270]", "[0, 90, 180]")).unwrap_err();
        assert!(
            e.any(|p| matches!(p, Problem::TableLengthMismatch { .. })),
            "{e}"
        );
        let e = check(&TABLE.replace("[50, 20, -10, 20]", "[50, 20, -10, 900]")).unwrap_err();
        assert!(
            e.any(|p| matches!(p, Problem::TorqueAboveLimit { .. })),
            "{e}"
        );
        assert_eq!(e.0[0].field, "table.torque_nmm[3]");
    }

    #[test]
    fn all_problems_reported_at_once() {
        let text = "name = \"\"\nmode = \"constant\"\nramp_s = inf\n[constant]\ntorque_nm = 0.7\n[speed]\ntarget_hz = 1\nkp_nm_per_rad_s = 0\nki_nm_per_rad = 0\n";
        let e = check(text).unwrap_err();
        let fields: Vec<&str> = e.0.iter().map(|e| e.field.as_str()).collect();
        assert!(fields.contains(&"name"), "{e}");
        assert!(fields.contains(&"ramp_s"), "{e}");
        assert!(fields.contains(&"speed"), "{e}");
        assert!(fields.contains(&"constant.torque_nm"), "{e}");
    }

    #[test]
    fn missing_section_and_one_of() {
        let e = check("name = \"c\"\nmode = \"constant\"\nramp_s = 0\n").unwrap_err();
        assert!(
            e.any(|p| matches!(p, Problem::MissingSection { mode: "constant" })),
            "{e}"
        );
        let e = check("name = \"c\"\nmode = \"constant\"\nramp_s = 0\n[constant]\n").unwrap_err();
        assert!(e.any(|p| matches!(p, Problem::OneOf { .. })), "{e}");
    }

    #[test]
    fn garbage_is_a_syntax_error_not_a_panic() {
        for text in ["", "\u{0}\u{1}", "[[[", "name = 1", "mode = \"speed\"\x00"] {
            let e = check(text).unwrap_err();
            assert!(!e.0.is_empty());
        }
    }

    #[test]
    fn type_errors_name_the_field_too() {
        let e = check("name = \"x\"\nmode = \"constant\"\nramp_s = \"fast\"\n").unwrap_err();
        assert_eq!(
            (e.0[0].field.as_str(), e.0[0].line),
            ("ramp_s", Some(3)),
            "{e}"
        );
        let e =
            check(&SPEED.replace("kp_nm_per_rad_s = 0.02", "kp_nm_per_rad_s = [1]")).unwrap_err();
        assert_eq!(e.0[0].field, "speed.kp_nm_per_rad_s", "{e}");
        assert!(e.to_string().contains("expected f64"), "{e}");
    }

    const SEQUENCE: &str = "name = \"q\"\nmode = \"sequence\"\nramp_s = 1.5\n[sequence]\nkp_nm_per_rad_s = 0.02\nki_nm_per_rad = 0.2\nsteps = [\n  { target_hz = 1.0, hold_s = 2.0, ramp_s = 2.0 },\n  { target_hz = 4.0, hold_s = 1.0 },\n  { target_hz = 2.0, hold_s = 0.5, ramp_s = 0.5 },\n]\n";

    /// A model with inertia: torque = J qdd + 0.01 sin q + slope qd.
    struct FakeInertia {
        j: f64,
    }
    impl InverseDynamics for FakeInertia {
        fn inverse(
            &self,
            q: f64,
            qd: f64,
            qdd: f64,
        ) -> Result<f64, crate::control::dynamics::DynamicsError> {
            Ok(self.j * qdd + 0.01 * q.sin() + 0.001 * qd)
        }
    }

    #[test]
    fn sequence_parses_with_each_steps_ramp_defaulting_to_the_profiles() {
        let c = check(SEQUENCE).unwrap();
        let ProfileMode::Sequence {
            steps,
            kp_nm_per_rad_s,
            ki_nm_per_rad,
        } = &c.profile.mode
        else {
            panic!("not a sequence: {:?}", c.profile.mode)
        };
        assert_eq!((*kp_nm_per_rad_s, *ki_nm_per_rad), (0.02, 0.2));
        let got: Vec<(f64, f64, f64)> = steps
            .iter()
            .map(|s| (s.target_hz, s.ramp_s, s.hold_s))
            .collect();
        assert_eq!(got, [(1.0, 2.0, 2.0), (4.0, 1.5, 1.0), (2.0, 0.5, 0.5)]);
        // the highest hold (4 Hz) and no inertia in the fake: 0.01 + 0.001 * 2 pi 4
        let want = 0.01 + 0.001 * std::f64::consts::TAU * 4.0;
        assert!((c.hold_peak_nm.unwrap() - want).abs() < 1e-9);
        assert!(
            c.summary()
                .contains("speed sequence of 3 steps, 1 .. 4 Hz over 7.5 s"),
            "{}",
            c.summary()
        );
    }

    #[test]
    fn sequence_errors_name_the_step_and_field() {
        let e = check(&SEQUENCE.replace("target_hz = 4.0", "target_hz = nan")).unwrap_err();
        assert_eq!(e.0[0].field, "sequence.steps[1].target_hz", "{e}");
        assert_eq!(e.0[0].line, Some(9), "{e}");
        let e = check(&SEQUENCE.replace("hold_s = 0.5", "hold_s = -1")).unwrap_err();
        assert_eq!(e.0[0].field, "sequence.steps[2].hold_s", "{e}");
        assert!(e.any(|p| matches!(p, Problem::OutOfRange { .. })), "{e}");
        let e = check(&SEQUENCE.replace("ramp_s = 0.5 }", "ramp_s = 6000 }")).unwrap_err();
        assert_eq!(e.0[0].field, "sequence.steps[2].ramp_s", "{e}");
        // 12 Hz is above the daemon's 60 rad/s
        let e = check(&SEQUENCE.replace("target_hz = 2.0", "target_hz = 12.0")).unwrap_err();
        assert!(
            e.any(|p| matches!(p, Problem::SpeedAboveLimit { .. })),
            "{e}"
        );
        assert_eq!(e.0[0].field, "sequence.steps[2].target_hz", "{e}");
        // two bad steps: both reported at once
        let e = check(
            &SEQUENCE
                .replace("target_hz = 1.0", "target_hz = -1.0")
                .replace("hold_s = 1.0", "hold_s = inf"),
        )
        .unwrap_err();
        let fields: Vec<&str> = e.0.iter().map(|e| e.field.as_str()).collect();
        assert_eq!(
            fields,
            ["sequence.steps[0].target_hz", "sequence.steps[1].hold_s"],
            "{e}"
        );
        let e = check(&SEQUENCE.replace("hold_s = 2.0, ", "hold = 2.0, ")).unwrap_err();
        assert!(e.to_string().contains("hold"), "{e}");
        let e =
            check(&SEQUENCE.replace("kp_nm_per_rad_s = 0.02", "kp_nm_per_rad_s = -1")).unwrap_err();
        assert_eq!(e.0[0].field, "sequence.kp_nm_per_rad_s", "{e}");
        // the speed loop's stability check (control::stability) judges a sequence too
        let e = check(&SEQUENCE.replace("kp_nm_per_rad_s = 0.02", "kp_nm_per_rad_s = 3.0"))
            .unwrap_err();
        assert!(e.any(|p| matches!(p, Problem::Gains(_))), "{e}");
        assert_eq!(e.0[0].field, "sequence.kp_nm_per_rad_s", "{e}");
    }

    #[test]
    fn sequence_sizes_sections_and_modes() {
        let start = SEQUENCE.find("steps = [").unwrap();
        let empty = format!("{}steps = []\n", &SEQUENCE[..start]);
        let e = check(&empty).unwrap_err();
        assert!(
            e.any(|p| matches!(p, Problem::SequenceSize { found: 0, .. })),
            "{e}"
        );
        let many: Vec<String> = (0..33)
            .map(|_| "{ target_hz = 1.0, hold_s = 0.1 }".to_string())
            .collect();
        let e = check(&format!(
            "{}steps = [{}]\n",
            &SEQUENCE[..start],
            many.join(", ")
        ))
        .unwrap_err();
        assert!(
            e.any(|p| matches!(p, Problem::SequenceSize { found: 33, max: 32 })),
            "{e}"
        );
        let e = check(&format!(
            "{SEQUENCE}[speed]\ntarget_hz = 1\nkp_nm_per_rad_s = 0\nki_nm_per_rad = 0\n"
        ))
        .unwrap_err();
        assert!(
            e.any(|p| matches!(
                p,
                Problem::ExtraSection {
                    section: "speed",
                    ..
                }
            )),
            "{e}"
        );
        let e = check("name = \"q\"\nmode = \"sequence\"\nramp_s = 1\n").unwrap_err();
        assert!(
            e.any(|p| matches!(p, Problem::MissingSection { mode: "sequence" })),
            "{e}"
        );
        let e = check(&SEQUENCE.replace("\"sequence\"", "\"sequense\"")).unwrap_err();
        assert!(e.to_string().contains("\"sequence\""), "{e}");
    }

    #[test]
    fn a_ramp_the_drive_cannot_follow_is_refused_naming_it() {
        // J = 0.05 kg*m^2: 1 -> 4 Hz in 1.5 s is 12.6 rad/s^2, 0.63 N*m > 0.5
        let e = parse_profile(
            "p.toml",
            SEQUENCE,
            &LIMITS,
            &FakeInertia { j: 0.05 },
            judge(),
        )
        .unwrap_err();
        let bad: Vec<&ProfileError> =
            e.0.iter()
                .filter(|e| matches!(e.problem, Problem::RampNotFollowable { .. }))
                .collect();
        // the second step's ramp is the profile's default: the field named is `ramp_s`
        assert_eq!(bad[0].field, "ramp_s", "{e}");
        let Problem::RampNotFollowable {
            from_hz,
            to_hz,
            peak_nm,
            ..
        } = bad[0].problem
        else {
            unreachable!()
        };
        assert_eq!((from_hz, to_hz), (1.0, 4.0));
        let accel = std::f64::consts::TAU * 3.0 / 1.5;
        let want = 0.05 * accel + 0.01 + 0.001 * std::f64::consts::TAU * 4.0;
        assert!((peak_nm - want).abs() < 1e-3 * want, "{peak_nm} vs {want}");
        assert!(e.to_string().contains("lengthen the ramp"), "{e}");
        // a light crank follows it
        assert!(parse_profile(
            "p.toml",
            SEQUENCE,
            &LIMITS,
            &FakeInertia { j: 1e-3 },
            judge()
        )
        .is_ok());
    }

    /// Issue 10 item 13: 5e-324 came back as a 300-digit decimal.
    #[test]
    fn tiny_and_huge_values_are_named_short() {
        let e = check(&SPEED.replace("ramp_s = 2", "ramp_s = -5e-324")).unwrap_err();
        let msg = e.to_string();
        assert!(msg.contains("found -5e-324") && msg.len() < 200, "{msg}");
        let e = check(&SPEED.replace("target_hz = 4.0", "target_hz = 1e300")).unwrap_err();
        let msg = e.to_string();
        assert!(
            msg.contains("1e300 Hz") && !msg.contains("000000000"),
            "{msg}"
        );
    }

    #[test]
    fn fnv1a_known_vectors() {
        assert_eq!(content_hash(b""), 0xcbf2_9ce4_8422_2325);
        assert_eq!(content_hash(b"a"), 0xaf63_dc4c_8601_ec8c);
    }

    /// Issue 10 item 13: U+202E and other bidi controls were accepted in names.
    #[test]
    fn bidi_and_invisible_characters_are_refused_in_names() {
        let model = crate::operator::model_adapter::reference_model().unwrap();
        for bad in [
            "a\u{202E}b",
            "x\u{2066}y",
            "zero\u{200B}width",
            "\u{FEFF}bom",
        ] {
            let text = format!(
                "name = \"{bad}\"\nmode = \"constant\"\nramp_s = 1\n[constant]\ntorque_nm = 0.01\n"
            );
            let e = parse_profile("t.toml", &text, &Limits::default(), model.as_ref(), judge())
                .unwrap_err();
            assert!(e.to_string().contains("bidirectional"), "{bad:?}: {e}");
        }
        let ok = "name = \"Sieb-größe 2\"\nmode = \"constant\"\nramp_s = 1\n[constant]\ntorque_nm = 0.01\n";
        assert!(parse_profile("t.toml", ok, &Limits::default(), model.as_ref(), judge()).is_ok());
    }
}
