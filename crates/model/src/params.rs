//! Parameters of the mechanism: geometry, masses, gravity, friction and material load.
//!
//! [`Params::reference()`] is the reference prototype of `shared/reference-prototype.md`
//! (lengths reconstructed from the paper's Ref. \[18\], masses from the paper's Table 3
//! "before optimization"). A TOML file may override any field; a missing field keeps the
//! reference value (`#[serde(default)]`), an unknown field is refused
//! (`deny_unknown_fields`) so that a typo never silently falls back to a default.
//!
//! ```toml
//! masses_kg = [0.008, 0.046, 0.035, 0.122, 0.025]
//! [geometry]
//! l3_m = 0.160
//! [friction]
//! viscous_nm_per_rad_s = 1e-4
//! [load]
//! mass_kg = 0.05
//! offset_m = [0.0, 0.0, 0.01]
//! ```
//!
//! All values are SI. Grams appear only in [`Params::with_masses_g`], for the human edge.

use serde::{Deserialize, Serialize};

/// Why a configuration was refused. Every variant names the offending field by its path
/// in the TOML file (e.g. `masses_kg[2]`, `geometry.l3_m`).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum ConfigError {
    /// The TOML text could not be parsed or has an unknown / mistyped field. The message
    /// is the `toml` crate's, which includes the line and column.
    #[error("invalid parameter file: {0}")]
    Toml(String),
    /// A field must be a finite number and is not (NaN or infinite).
    #[error("{field} must be a finite number, got {value}")]
    NotFinite {
        /// Path of the field, e.g. `geometry.l3_m`.
        field: String,
        /// The value found.
        value: f64,
    },
    /// A field must be strictly positive.
    #[error("{field} must be positive (> 0), got {value}")]
    NotPositive {
        /// Path of the field.
        field: String,
        /// The value found.
        value: f64,
    },
    /// A field must be zero or positive.
    #[error("{field} must be non-negative (>= 0), got {value}")]
    Negative {
        /// Path of the field.
        field: String,
        /// The value found.
        value: f64,
    },
    /// A field is outside its allowed range (optimizer settings, bounds).
    #[error("{field} = {value} is out of range: expected {expected}")]
    OutOfRange {
        /// Path of the field.
        field: String,
        /// The value found.
        value: f64,
        /// What was expected, in words.
        expected: &'static str,
    },
}

impl ConfigError {
    /// The path of the offending field, when the error is about one field.
    pub fn field(&self) -> Option<&str> {
        match self {
            ConfigError::Toml(_) => None,
            ConfigError::NotFinite { field, .. }
            | ConfigError::NotPositive { field, .. }
            | ConfigError::Negative { field, .. }
            | ConfigError::OutOfRange { field, .. } => Some(field),
        }
    }
}

/// Link lengths and joint placements, in metres (see the crate docs for the figure).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Geometry {
    /// Crank R1R2 (link 1). Reference 0.048 m.
    pub l1_m: f64,
    /// Coupler R2R3 (link 2), also the platform's edge length along the hinge R5.
    /// Reference 0.495 m.
    pub l2_m: f64,
    /// Rocker R3R4 (link 3). Reference 0.156 m.
    pub l3_m: f64,
    /// Ground R1R4. Reference 0.465 m.
    pub l7_m: f64,
    /// Distance of S6 from the hinge line R2R3, the platform's width. Reference 0.375 m.
    pub l4_m: f64,
    /// Strut S6S7 (link 5). Reference 0.285 m.
    pub l5_m: f64,
    /// Offset AB of the fixed ball joint S7 along x. Reference 0.375 m.
    pub l8_m: f64,
    /// Height AS7 of the fixed ball joint S7 above the base plane. Reference 0.210 m.
    pub h_m: f64,
}

impl Default for Geometry {
    fn default() -> Self {
        Geometry {
            l1_m: 0.048,
            l2_m: 0.495,
            l3_m: 0.156,
            l7_m: 0.465,
            l4_m: 0.375,
            l5_m: 0.285,
            l8_m: 0.375,
            h_m: 0.210,
        }
    }
}

/// Friction at the driven joint R1. Both are zero in the reference prototype.
///
/// The friction torque opposes the crank speed: `viscous * qd + coulomb * sign(qd)`.
/// At exactly zero speed the Coulomb part is static friction: see
/// [`crate::Model::forward`].
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Friction {
    /// Viscous coefficient, N*m per rad/s.
    #[serde(alias = "viscous_nm_s_per_rad")]
    pub viscous_nm_per_rad_s: f64,
    /// Coulomb (dry) friction torque level, N*m.
    pub coulomb_nm: f64,
}

/// Material carried on the screen platform, modelled as a point mass rigidly attached
/// to it (it moves with the platform; no sliding, no rotational inertia of its own).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MaterialLoad {
    /// Mass of the material, kg.
    pub mass_kg: f64,
    /// Position of the point mass relative to the platform's COM, in the platform's
    /// body frame `(u, e2, e3)`: `u` along the hinge line R2 -> R3, `e2` in the plate from
    /// the hinge toward S6, `e3 = u x e2` normal to the plate. Metres. `[0, 0, 0]` puts
    /// the material at the plate's centre; `[0, 0, h]` lifts it `h` off the plate.
    pub offset_m: [f64; 3],
}

impl Default for MaterialLoad {
    fn default() -> Self {
        MaterialLoad {
            mass_kg: 0.0,
            offset_m: [0.0; 3],
        }
    }
}

/// Every parameter of the model, SI.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Params {
    /// Link lengths and joint placements.
    pub geometry: Geometry,
    /// Masses of links 1..5 in kg: crank, coupler, rocker, platform (link 4), strut.
    /// Inertias follow the masses (slender rods, thin plate; see the crate docs).
    pub masses_kg: [f64; 5],
    /// Gravitational acceleration along -z, m/s^2. Reference 9.81.
    pub gravity_m_s2: f64,
    /// Friction at R1.
    pub friction: Friction,
    /// Optional material on the platform.
    pub load: Option<MaterialLoad>,
}

impl Default for Params {
    fn default() -> Self {
        Params::reference()
    }
}

/// Table 3 of the paper, "before optimization", in grams.
pub const REFERENCE_MASSES_G: [f64; 5] = [13.0, 83.0, 65.0, 82.0, 44.0];

fn check_positive(field: &str, value: f64) -> Result<(), ConfigError> {
    if !value.is_finite() {
        return Err(ConfigError::NotFinite {
            field: field.to_string(),
            value,
        });
    }
    if value <= 0.0 {
        return Err(ConfigError::NotPositive {
            field: field.to_string(),
            value,
        });
    }
    Ok(())
}

fn check_non_negative(field: &str, value: f64) -> Result<(), ConfigError> {
    if !value.is_finite() {
        return Err(ConfigError::NotFinite {
            field: field.to_string(),
            value,
        });
    }
    if value < 0.0 {
        return Err(ConfigError::Negative {
            field: field.to_string(),
            value,
        });
    }
    Ok(())
}

fn check_finite(field: &str, value: f64) -> Result<(), ConfigError> {
    if !value.is_finite() {
        return Err(ConfigError::NotFinite {
            field: field.to_string(),
            value,
        });
    }
    Ok(())
}

impl Params {
    /// The reference prototype, exactly as `shared/reference-prototype.md` gives it.
    pub fn reference() -> Params {
        Params {
            geometry: Geometry::default(),
            masses_kg: REFERENCE_MASSES_G.map(|g| g / 1000.0),
            gravity_m_s2: 9.81,
            friction: Friction::default(),
            load: None,
        }
    }

    /// Parse a TOML override file on top of the reference prototype, then validate it.
    /// The `toml` error message (with line and column) is kept in [`ConfigError::Toml`].
    pub fn from_toml_str(text: &str) -> Result<Params, ConfigError> {
        let params: Params = toml::from_str(text).map_err(|e| ConfigError::Toml(e.to_string()))?;
        params.validate()?;
        Ok(params)
    }

    /// The same parameters with the link masses given in grams (the paper's unit).
    /// Not validated here: [`crate::Model::new`] validates.
    pub fn with_masses_g(mut self, masses_g: [f64; 5]) -> Params {
        self.masses_kg = masses_g.map(|g| g / 1000.0);
        self
    }

    /// Check every field: lengths and masses positive and finite, gravity and friction
    /// finite and non-negative, load mass non-negative and offset finite. Whether the
    /// geometry assembles is checked by [`crate::Model::new`].
    pub fn validate(&self) -> Result<(), ConfigError> {
        let g = &self.geometry;
        let lengths = [
            ("geometry.l1_m", g.l1_m),
            ("geometry.l2_m", g.l2_m),
            ("geometry.l3_m", g.l3_m),
            ("geometry.l7_m", g.l7_m),
            ("geometry.l4_m", g.l4_m),
            ("geometry.l5_m", g.l5_m),
            ("geometry.l8_m", g.l8_m),
        ];
        for (field, value) in lengths {
            check_positive(field, value)?;
        }
        // H may be zero or negative in principle (S7 at or below the base plane); it only
        // has to be finite. Whether the strut then reaches is the assembly check's job.
        check_finite("geometry.h_m", g.h_m)?;
        for (i, &m) in self.masses_kg.iter().enumerate() {
            check_positive(&format!("masses_kg[{i}]"), m)?;
        }
        check_non_negative("gravity_m_s2", self.gravity_m_s2)?;
        check_non_negative(
            "friction.viscous_nm_per_rad_s",
            self.friction.viscous_nm_per_rad_s,
        )?;
        check_non_negative("friction.coulomb_nm", self.friction.coulomb_nm)?;
        if let Some(load) = &self.load {
            check_non_negative("load.mass_kg", load.mass_kg)?;
            for (i, &o) in load.offset_m.iter().enumerate() {
                check_finite(&format!("load.offset_m[{i}]"), o)?;
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every value of `shared/reference-prototype.md`, compared exactly. The masses are
    /// converted as `g / 1000`, not `g * 1e-3`: the latter gave
    /// `13.0 * 1e-3 = 0.013000000000000001`, not the decimal the spec writes.
    #[test]
    fn reference_matches_the_spec() {
        let p = Params::reference();
        assert_eq!(p.geometry.l1_m, 0.048);
        assert_eq!(p.geometry.l2_m, 0.495);
        assert_eq!(p.geometry.l3_m, 0.156);
        assert_eq!(p.geometry.l7_m, 0.465);
        assert_eq!(p.geometry.l4_m, 0.375);
        assert_eq!(p.geometry.l5_m, 0.285);
        assert_eq!(p.geometry.l8_m, 0.375);
        assert_eq!(p.geometry.h_m, 0.210);
        assert_eq!(p.masses_kg, [0.013, 0.083, 0.065, 0.082, 0.044]);
        assert_eq!(p.gravity_m_s2, 9.81);
        assert_eq!(p.friction, Friction::default());
        assert!(p.load.is_none());
        assert!(p.validate().is_ok());
    }

    #[test]
    fn toml_overrides_only_what_it_names() {
        let p = Params::from_toml_str("gravity_m_s2 = 0.0\n[geometry]\nl3_m = 0.16\n").unwrap();
        assert_eq!(p.geometry.l3_m, 0.16);
        assert_eq!(p.geometry.l2_m, 0.495);
        assert_eq!(p.gravity_m_s2, 0.0);
        assert_eq!(p.masses_kg, Params::reference().masses_kg);
    }

    #[test]
    fn toml_load_section_parses() {
        let p = Params::from_toml_str("[load]\nmass_kg = 0.05\noffset_m = [0.0, 0.01, 0.02]\n")
            .unwrap();
        let load = p.load.unwrap();
        assert_eq!(load.mass_kg, 0.05);
        assert_eq!(load.offset_m, [0.0, 0.01, 0.02]);
    }

    #[test]
    fn unknown_field_is_refused_with_its_line() {
        let err =
            Params::from_toml_str("gravity_m_s2 = 9.81\n[geometry]\nl9_m = 1.0\n").unwrap_err();
        let ConfigError::Toml(msg) = &err else {
            panic!("expected a TOML error, got {err:?}");
        };
        assert!(msg.contains("l9_m"), "{msg}");
        assert!(msg.contains("line 3"), "{msg}");
    }

    #[test]
    fn bad_values_name_their_field() {
        let cases: [(&str, &str); 6] = [
            (
                "masses_kg = [0.013, 0.083, 0.0, 0.082, 0.044]",
                "masses_kg[2]",
            ),
            (
                "masses_kg = [0.013, 0.083, 0.065, -0.082, 0.044]",
                "masses_kg[3]",
            ),
            ("[geometry]\nl3_m = -0.1", "geometry.l3_m"),
            ("[geometry]\nl1_m = nan", "geometry.l1_m"),
            ("[friction]\ncoulomb_nm = -1.0", "friction.coulomb_nm"),
            ("[load]\nmass_kg = inf", "load.mass_kg"),
        ];
        for (text, field) in cases {
            let err = Params::from_toml_str(text).unwrap_err();
            assert_eq!(err.field(), Some(field), "{text}: {err}");
            assert!(err.to_string().contains(field), "{err}");
        }
    }

    #[test]
    fn toml_round_trip_is_lossless() {
        let mut p = Params::reference();
        p.load = Some(MaterialLoad {
            mass_kg: 0.25,
            offset_m: [0.01, -0.02, 0.03],
        });
        p.friction.coulomb_nm = 1e-3;
        let text = toml::to_string(&p).unwrap();
        assert_eq!(Params::from_toml_str(&text).unwrap(), p);
        let text = toml::to_string(&Params::reference()).unwrap();
        assert_eq!(Params::from_toml_str(&text).unwrap(), Params::reference());
    }

    #[test]
    fn grams_helper_converts_to_kg() {
        let p = Params::reference().with_masses_g([8.0, 46.0, 35.0, 122.0, 25.0]);
        assert_eq!(p.masses_kg, [0.008, 0.046, 0.035, 0.122, 0.025]);
    }
}
