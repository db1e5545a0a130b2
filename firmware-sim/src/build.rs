//! The prototype **as built** (`[build]` in `plant.toml`): how the machine on the floor
//! differs from the reference drawing, beyond the masses in `[model]`.
//!
//! A drawing gives slender rods and a thin plate with frictionless joints, a motor whose
//! torque is exactly its current times the catalogue constant, and a rigid shaft. A
//! built screen has bolts and brackets (inertias that are not `m L^2 / 12`), grease and
//! seals in every joint (Coulomb, viscous and Stribeck friction, reflected to the crank
//! through the joint's speed ratio), a motor whose constant is a few percent off and whose
//! torque ripples with the electrical angle, a current loop that takes a fraction of a
//! millisecond to follow, a jaw coupling between rotor and crank that twists, and an
//! encoder that is noisy and mounted a little off-centre. Every one of these is here,
//! with a default that a real build of this size plausibly has; [`BuildConfig::drawing`]
//! turns them all off (the controller's own twin).
//!
//! ```toml
//! [build]
//! inertia_scale = [1.10, 0.92, 1.06, 1.15, 0.95]   # link inertia / drawn m L^2/12
//! [build.friction.r1]                             # the crank bearing (and seal)
//! coulomb_nm = 3e-3
//! static_nm = 4e-3
//! stribeck_rad_s = 0.05
//! viscous_nm_per_rad_s = 1.5e-4
//! [build.torque]
//! kt_ratio = 0.96              # delivered / commanded torque (torque-constant error)
//! ripple = 0.015               # relative, at the 6th electrical harmonic
//! cogging_nm = 2e-3            # at the 12th electrical harmonic (12 slots, 14 poles)
//! pole_pairs = 7
//! current_bandwidth_hz = 1500  # current loop as a first-order lag
//! [build.coupling]
//! stiffness_nm_per_rad = 250.0 # 0: rigid shaft
//! damping_ratio = 0.1
//! [build.encoder]
//! eccentricity_rad = 1.5e-3
//! eccentricity_phase_rad = 0.7
//! noise_counts_std = 0.5
//! ```

use crate::config::PlantConfigError;
use serde::{Deserialize, Serialize};

/// Friction in one joint, acting on the joint's relative rotation speed `v` (rad/s):
/// `viscous * v + (coulomb + (static - coulomb) exp(-(v / stribeck)^2)) sign(v)`; at
/// rest the joint holds up to `static_nm`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct JointFriction {
    /// Kinetic (Coulomb) level, N·m.
    pub coulomb_nm: f64,
    /// Break-away (static) level, N·m; at least `coulomb_nm`.
    pub static_nm: f64,
    /// Stribeck speed, rad/s: how fast friction falls from static to Coulomb.
    pub stribeck_rad_s: f64,
    /// Viscous coefficient, N·m per rad/s.
    #[serde(alias = "viscous_nm_s_per_rad")]
    pub viscous_nm_per_rad_s: f64,
}

impl JointFriction {
    /// No friction.
    pub const NONE: JointFriction = JointFriction {
        coulomb_nm: 0.0,
        static_nm: 0.0,
        stribeck_rad_s: 0.05,
        viscous_nm_per_rad_s: 0.0,
    };

    const fn new(coulomb_nm: f64, static_nm: f64, viscous: f64) -> JointFriction {
        JointFriction {
            coulomb_nm,
            static_nm,
            stribeck_rad_s: 0.05,
            viscous_nm_per_rad_s: viscous,
        }
    }

    /// The Coulomb + Stribeck level at relative speed `v_rad_s` (>= 0), N·m.
    #[inline]
    pub fn dry_nm(&self, v_rad_s: f64) -> f64 {
        let x = v_rad_s / self.stribeck_rad_s;
        self.coulomb_nm + (self.static_nm - self.coulomb_nm) * (-x * x).exp()
    }
}

impl Default for JointFriction {
    fn default() -> Self {
        JointFriction::NONE
    }
}

/// Friction in each joint of the mechanism.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct JointsFriction {
    /// R1, crank to ground (the motor-side bearing and seal). Adds to `model.friction`.
    pub r1: JointFriction,
    /// R2, crank to coupler.
    pub r2: JointFriction,
    /// R3, coupler to rocker.
    pub r3: JointFriction,
    /// R4, rocker to ground.
    pub r4: JointFriction,
    /// R5, the platform's hinge on the coupler.
    pub r5: JointFriction,
    /// S6, ball joint platform to strut.
    pub s6: JointFriction,
    /// S7, ball joint strut to ground.
    pub s7: JointFriction,
}

impl JointsFriction {
    /// All joints frictionless.
    pub const NONE: JointsFriction = JointsFriction {
        r1: JointFriction::NONE,
        r2: JointFriction::NONE,
        r3: JointFriction::NONE,
        r4: JointFriction::NONE,
        r5: JointFriction::NONE,
        s6: JointFriction::NONE,
        s7: JointFriction::NONE,
    };

    /// The joints in order R1, R2, R3, R4, R5, S6, S7.
    pub fn all(&self) -> [JointFriction; 7] {
        [
            self.r1, self.r2, self.r3, self.r4, self.r5, self.s6, self.s7,
        ]
    }
}

impl Default for JointsFriction {
    /// Greased ball and roller bearings of this size: a few mN·m of dry friction, the
    /// crank's sealed bearing the largest; break-away 30 % above running friction.
    fn default() -> Self {
        JointsFriction {
            r1: JointFriction::new(3.0e-3, 4.0e-3, 1.5e-4),
            r2: JointFriction::new(1.0e-3, 1.3e-3, 3.0e-5),
            r3: JointFriction::new(1.0e-3, 1.3e-3, 3.0e-5),
            r4: JointFriction::new(1.0e-3, 1.3e-3, 3.0e-5),
            r5: JointFriction::new(1.5e-3, 2.0e-3, 4.0e-5),
            s6: JointFriction::new(5.0e-4, 6.5e-4, 1.0e-5),
            s7: JointFriction::new(5.0e-4, 6.5e-4, 1.0e-5),
        }
    }
}

/// From the drive's torque command to the torque on the rotor.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TorqueBuild {
    /// Delivered / commanded torque: the motor's true torque constant over the one the
    /// drive is configured with. Default 0.96.
    pub kt_ratio: f64,
    /// Torque ripple, relative amplitude at the 6th harmonic of the electrical angle.
    pub ripple: f64,
    /// Ripple phase, rad (electrical, at the harmonic).
    pub ripple_phase_rad: f64,
    /// Cogging torque amplitude, N·m, independent of the current.
    pub cogging_nm: f64,
    /// Harmonic of the electrical angle the cogging sits at (12 slots, 14 poles: 12).
    pub cogging_harmonic: u32,
    /// Cogging phase, rad.
    pub cogging_phase_rad: f64,
    /// Motor pole pairs (electrical angle = pole_pairs × rotor angle).
    pub pole_pairs: u32,
    /// Current-loop bandwidth, Hz: the torque follows the command as a first-order lag
    /// with time constant `1 / (2π f)`. 0: instantaneous.
    pub current_bandwidth_hz: f64,
}

impl TorqueBuild {
    /// The catalogue motor: exact constant, no ripple, no cogging, instantaneous.
    pub const IDEAL: TorqueBuild = TorqueBuild {
        kt_ratio: 1.0,
        ripple: 0.0,
        ripple_phase_rad: 0.0,
        cogging_nm: 0.0,
        cogging_harmonic: 12,
        cogging_phase_rad: 0.0,
        pole_pairs: 7,
        current_bandwidth_hz: 0.0,
    };
}

impl Default for TorqueBuild {
    fn default() -> Self {
        TorqueBuild {
            kt_ratio: 0.96,
            ripple: 0.015,
            ripple_phase_rad: 0.4,
            cogging_nm: 2.0e-3,
            cogging_harmonic: 12,
            cogging_phase_rad: 1.1,
            pole_pairs: 7,
            current_bandwidth_hz: 1500.0,
        }
    }
}

/// The shaft coupling between the motor's rotor (where the encoder is) and the crank.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CouplingBuild {
    /// Torsional stiffness, N·m/rad; 0 is a rigid shaft. Default 250: with the 4e-5
    /// kg·m² rotor the two-mass resonance sits near 400 Hz, over a hundred times the
    /// screen's 3 Hz (a small jaw coupling with a stiff spider). Found with `vscreen
    /// demo --plant-config`: a softer 40 N·m/rad (160 Hz) coupling, with the encoder on
    /// the rotor and the default speed gains, rings against the speed loop (tracking
    /// 4.2 % RMS instead of 1.4 %).
    pub stiffness_nm_per_rad: f64,
    /// Damping ratio of the rotor on the coupling (against a locked crank).
    pub damping_ratio: f64,
}

impl Default for CouplingBuild {
    fn default() -> Self {
        CouplingBuild {
            stiffness_nm_per_rad: 250.0,
            damping_ratio: 0.1,
        }
    }
}

/// The encoder as mounted (on the rotor).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EncoderBuild {
    /// Eccentricity: the reading is `θ + e sin(θ + φ)`, rad.
    pub eccentricity_rad: f64,
    /// Its phase φ, rad.
    pub eccentricity_phase_rad: f64,
    /// Gaussian position noise, counts (adds to `encoder.noise_counts_std`).
    pub noise_counts_std: f64,
}

impl Default for EncoderBuild {
    fn default() -> Self {
        EncoderBuild {
            eccentricity_rad: 1.5e-3,
            eccentricity_phase_rad: 0.7,
            noise_counts_std: 0.5,
        }
    }
}

/// `[build]`: everything in which the machine as built differs from its drawing,
/// besides the masses in `[model]`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BuildConfig {
    /// Inertia of each link about its COM over the drawing's `m L^2 / 12` (rods) or
    /// thin-plate value for its mass: crank, coupler, rocker, platform, strut.
    pub inertia_scale: [f64; 5],
    /// Joint friction.
    pub friction: JointsFriction,
    /// Motor torque.
    pub torque: TorqueBuild,
    /// Rotor-crank coupling.
    pub coupling: CouplingBuild,
    /// Encoder mounting.
    pub encoder: EncoderBuild,
}

impl Default for BuildConfig {
    fn default() -> Self {
        BuildConfig {
            inertia_scale: DEFAULT_INERTIA_SCALE,
            friction: JointsFriction::default(),
            torque: TorqueBuild::default(),
            coupling: CouplingBuild::default(),
            encoder: EncoderBuild::default(),
        }
    }
}

/// Default inertia scales: bolted ends and a stiffened plate.
pub const DEFAULT_INERTIA_SCALE: [f64; 5] = [1.10, 0.92, 1.06, 1.15, 0.95];

/// Default link masses as built, kg: the drawing's Table 3 masses with brackets,
/// bolts and a thicker platform (+6 %, +5 %, -4 %, +10 %, +6 %).
pub const AS_BUILT_MASSES_KG: [f64; 5] = [0.01378, 0.08715, 0.0624, 0.0902, 0.04664];

impl BuildConfig {
    /// The drawing: every deviation off (the controller's own twin).
    pub fn drawing() -> BuildConfig {
        BuildConfig {
            inertia_scale: [1.0; 5],
            friction: JointsFriction::NONE,
            torque: TorqueBuild::IDEAL,
            coupling: CouplingBuild {
                stiffness_nm_per_rad: 0.0,
                damping_ratio: 0.0,
            },
            encoder: EncoderBuild {
                eccentricity_rad: 0.0,
                eccentricity_phase_rad: 0.0,
                noise_counts_std: 0.0,
            },
        }
    }

    /// Check every field; the error names it by its TOML path.
    pub fn validate(&self) -> Result<(), PlantConfigError> {
        let bad = |field: &str, v: f64, expected: &'static str| {
            Err(PlantConfigError::Invalid {
                field: field.to_string(),
                value: v.to_string(),
                expected,
            })
        };
        for (i, &s) in self.inertia_scale.iter().enumerate() {
            if !(s.is_finite() && (0.0..=100.0).contains(&s)) {
                return bad(&format!("build.inertia_scale[{i}]"), s, "0..=100");
            }
        }
        let names = ["r1", "r2", "r3", "r4", "r5", "s6", "s7"];
        for (j, name) in self.friction.all().iter().zip(names) {
            for (field, v) in [
                ("coulomb_nm", j.coulomb_nm),
                ("static_nm", j.static_nm),
                ("viscous_nm_per_rad_s", j.viscous_nm_per_rad_s),
            ] {
                if !(v.is_finite() && (0.0..=100.0).contains(&v)) {
                    return bad(&format!("build.friction.{name}.{field}"), v, "0..=100");
                }
            }
            if j.static_nm < j.coulomb_nm {
                return bad(
                    &format!("build.friction.{name}.static_nm"),
                    j.static_nm,
                    "at least coulomb_nm (break-away is not below running friction)",
                );
            }
            if !(j.stribeck_rad_s.is_finite() && j.stribeck_rad_s > 0.0) {
                return bad(
                    &format!("build.friction.{name}.stribeck_rad_s"),
                    j.stribeck_rad_s,
                    "> 0 rad/s",
                );
            }
        }
        let t = &self.torque;
        if !(t.kt_ratio.is_finite() && (0.1..=10.0).contains(&t.kt_ratio)) {
            return bad("build.torque.kt_ratio", t.kt_ratio, "0.1..=10");
        }
        if !(t.ripple.is_finite() && (0.0..=0.5).contains(&t.ripple)) {
            return bad("build.torque.ripple", t.ripple, "0..=0.5");
        }
        if !(t.cogging_nm.is_finite() && (0.0..=10.0).contains(&t.cogging_nm)) {
            return bad("build.torque.cogging_nm", t.cogging_nm, "0..=10 N*m");
        }
        if !(t.ripple_phase_rad.is_finite() && t.cogging_phase_rad.is_finite()) {
            return bad(
                "build.torque.ripple_phase_rad",
                t.ripple_phase_rad + t.cogging_phase_rad,
                "finite phases",
            );
        }
        if !(1..=100).contains(&t.pole_pairs) {
            return bad("build.torque.pole_pairs", t.pole_pairs as f64, "1..=100");
        }
        if !(1..=1000).contains(&t.cogging_harmonic) {
            return bad(
                "build.torque.cogging_harmonic",
                t.cogging_harmonic as f64,
                "1..=1000",
            );
        }
        if !(t.current_bandwidth_hz.is_finite() && (0.0..=1e6).contains(&t.current_bandwidth_hz)) {
            return bad(
                "build.torque.current_bandwidth_hz",
                t.current_bandwidth_hz,
                "0 (instantaneous) ..= 1e6 Hz",
            );
        }
        let c = &self.coupling;
        if !(c.stiffness_nm_per_rad.is_finite() && (0.0..=1e7).contains(&c.stiffness_nm_per_rad)) {
            return bad(
                "build.coupling.stiffness_nm_per_rad",
                c.stiffness_nm_per_rad,
                "0 (rigid) ..= 1e7 N*m/rad",
            );
        }
        if !(c.damping_ratio.is_finite() && (0.0..=10.0).contains(&c.damping_ratio)) {
            return bad("build.coupling.damping_ratio", c.damping_ratio, "0..=10");
        }
        let e = &self.encoder;
        if !(e.eccentricity_rad.is_finite() && (0.0..=0.1).contains(&e.eccentricity_rad)) {
            return bad(
                "build.encoder.eccentricity_rad",
                e.eccentricity_rad,
                "0..=0.1 rad",
            );
        }
        if !e.eccentricity_phase_rad.is_finite() {
            return bad(
                "build.encoder.eccentricity_phase_rad",
                e.eccentricity_phase_rad,
                "a finite phase",
            );
        }
        if !(e.noise_counts_std.is_finite() && (0.0..=1e6).contains(&e.noise_counts_std)) {
            return bad(
                "build.encoder.noise_counts_std",
                e.noise_counts_std,
                ">= 0 counts",
            );
        }
        Ok(())
    }
}
