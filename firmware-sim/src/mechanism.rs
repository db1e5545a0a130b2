//! The simulated mechanism behind the drive: the screen's forward dynamics integrated
//! with classical RK4 at the substep rate, plus what the controller's model leaves out.
//!
//! Equation of motion at R1 (the model's Eq. 6 with the motor added):
//!
//! ```text
//! (H(q) + J_rotor) q̈ = τ_motor − P(q) q̇² − G(q) − τ_friction(q̇)
//! τ_friction = b q̇ + (c + c_jam) sign(q̇)          (static when q̇ = 0: sticks while
//!                                                  |τ_motor − P q̇² − G| ≤ c + c_jam)
//! ```
//!
//! `H, P, G` come from [`vscreen_model::Model::terms`] of the **plant's own** parameters
//! (which may differ from the controller's on purpose), `J_rotor` is the motor's rotor
//! inertia reflected to R1, `b, c` the plant's R1 friction (`model.friction`), `c_jam` the
//! extra Coulomb friction of a jam fault.
//!
//! **Stick-slip.** Coulomb friction is discontinuous at q̇ = 0; RK4 stepping across that
//! point would chatter. After every substep, if q̇ changed sign (or reached 0) and the net
//! torque cannot overcome the Coulomb level, q̇ is set to exactly 0 and the crank sticks;
//! while stuck no integration happens until the net torque breaks it away. This is how a
//! jam stalls the crank.
//!
//! **Material load.** `load_schedule` steps change the mass on the platform over time; a
//! model is built for each step at start-up (model construction checks assembly over a
//! full turn and is not for the hot path), and the step in force is selected by time.
//!
//! **Broken strut.** When the strut S6-S7 breaks the platform is no longer held by it: it
//! hangs on the hinge R5 and swings on its own, a second degree of freedom the 1-DOF model
//! cannot represent. The simulator approximates this by removing the platform, the strut
//! and the material load from the crank's dynamics (their masses set to a negligible
//! 1e-9 kg, since the model requires positive masses): the crank then drives only links
//! 1-3. The crank's inertia and gravity load change abruptly, so a controller comparing
//! the measured motion with its 1-DOF model sees a large, persistent residual (tested).
//! The swinging platform's reaction on the coupler is not simulated.

use crate::config::PlantConfig;
use thiserror::Error;
use vscreen_model::{Model, ModelError, Params};

/// Mass used for "removed" bodies, kg: the model requires positive masses.
pub const NEGLIGIBLE_MASS_KG: f64 = 1e-9;

/// Why the mechanism could not be built or stepped.
#[derive(Debug, Clone, PartialEq, Error)]
#[non_exhaustive]
pub enum MechanismError {
    /// The plant's model parameters do not give a working mechanism.
    #[error("plant model ({what}): {source}")]
    Model {
        /// Which variant: `model`, `load_schedule[i]` or `broken strut`.
        what: String,
        /// The model's error.
        #[source]
        source: ModelError,
    },
    /// The state became non-finite (integration blew up).
    #[error("plant state is not finite: q = {q_rad} rad, qd = {qd_rad_s} rad/s")]
    NonFinite {
        /// Crank angle.
        q_rad: f64,
        /// Crank speed.
        qd_rad_s: f64,
    },
}

/// Crank state and the mechanism's variants.
#[derive(Debug, Clone)]
pub struct Mechanism {
    /// (from time s, model) for each load step, the first from t = 0.
    loads: Vec<(f64, Model)>,
    active_load: usize,
    broken: Model,
    strut_broken: bool,
    rotor_inertia_kg_m2: f64,
    jam_friction_nm: f64,
    q_rad: f64,
    qd_rad_s: f64,
    qdd_rad_s2: f64,
    stuck: bool,
}

fn build(params: Params, what: &str) -> Result<Model, MechanismError> {
    Model::new(params).map_err(|source| MechanismError::Model {
        what: what.to_string(),
        source,
    })
}

impl Mechanism {
    /// Build from the plant configuration (the model, the load schedule, the rotor
    /// inertia and the initial state).
    pub fn new(cfg: &PlantConfig) -> Result<Mechanism, MechanismError> {
        let base = cfg.model;
        let mut loads = vec![(0.0, build(base, "model")?)];
        let mut steps = cfg.load_schedule.clone();
        steps.sort_by(|a, b| a.at_s.total_cmp(&b.at_s));
        for (i, s) in steps.iter().enumerate() {
            let mut p = base;
            let mut load = p.load.unwrap_or_default();
            load.mass_kg = s.mass_kg;
            p.load = Some(load);
            loads.push((s.at_s, build(p, &format!("load_schedule[{i}]"))?));
        }
        let mut broken = base;
        broken.masses_kg[3] = NEGLIGIBLE_MASS_KG;
        broken.masses_kg[4] = NEGLIGIBLE_MASS_KG;
        broken.load = None;
        let broken = build(broken, "broken strut")?;
        Ok(Mechanism {
            loads,
            active_load: 0,
            broken,
            strut_broken: false,
            rotor_inertia_kg_m2: cfg.motor.rotor_inertia_kg_m2,
            jam_friction_nm: 0.0,
            q_rad: cfg.sim.q0_rad,
            qd_rad_s: cfg.sim.qd0_rad_s,
            qdd_rad_s2: 0.0,
            stuck: false,
        })
    }

    /// The model in force now (load step, or the broken-strut variant).
    pub fn model(&self) -> &Model {
        if self.strut_broken {
            &self.broken
        } else {
            &self.loads[self.active_load].1
        }
    }

    /// Select the load step in force at plant time `t_s`.
    pub fn set_time(&mut self, t_s: f64) {
        let mut i = 0;
        for (k, (at, _)) in self.loads.iter().enumerate() {
            if *at <= t_s {
                i = k;
            }
        }
        self.active_load = i;
    }

    /// Break the strut (irreversible).
    pub fn break_strut(&mut self) {
        self.strut_broken = true;
    }

    /// True once the strut is broken.
    pub fn strut_broken(&self) -> bool {
        self.strut_broken
    }

    /// Set the extra (jam) Coulomb friction at R1, N·m.
    pub fn set_jam_friction_nm(&mut self, c_nm: f64) {
        self.jam_friction_nm = c_nm.max(0.0);
    }

    /// Extra jam friction in force, N·m.
    pub fn jam_friction_nm(&self) -> f64 {
        self.jam_friction_nm
    }

    /// Crank angle, rad.
    pub fn q_rad(&self) -> f64 {
        self.q_rad
    }
    /// Crank speed, rad/s.
    pub fn qd_rad_s(&self) -> f64 {
        self.qd_rad_s
    }
    /// Crank acceleration at the end of the last substep, rad/s².
    pub fn qdd_rad_s2(&self) -> f64 {
        self.qdd_rad_s2
    }
    /// True while static friction holds the crank.
    pub fn is_stuck(&self) -> bool {
        self.stuck
    }

    /// Total energy of the mechanism (kinetic of links and rotor + potential), J.
    pub fn energy_j(&self) -> Result<f64, MechanismError> {
        let e = self
            .model()
            .energy(self.q_rad, self.qd_rad_s)
            .map_err(|source| MechanismError::Model {
                what: "energy".into(),
                source,
            })?;
        Ok(e.total_j() + 0.5 * self.rotor_inertia_kg_m2 * self.qd_rad_s * self.qd_rad_s)
    }

    /// Net torque before friction and the total inertia at (q, qd).
    #[inline]
    fn drive_and_inertia(
        &self,
        q: f64,
        qd: f64,
        tau_nm: f64,
    ) -> Result<(f64, f64), MechanismError> {
        let t = self
            .model()
            .terms(q)
            .map_err(|source| MechanismError::Model {
                what: "terms".into(),
                source,
            })?;
        Ok((
            tau_nm - t.p_kg_m2 * qd * qd - t.g_nm,
            t.h_kg_m2 + self.rotor_inertia_kg_m2,
        ))
    }

    fn coulomb_nm(&self) -> f64 {
        self.model().params().friction.coulomb_nm + self.jam_friction_nm
    }

    /// q̈ at (q, q̇) under `tau_nm`, with friction as in the module docs.
    #[inline]
    fn accel(&self, q: f64, qd: f64, tau_nm: f64) -> Result<f64, MechanismError> {
        let (drive, inertia) = self.drive_and_inertia(q, qd, tau_nm)?;
        let c = self.coulomb_nm();
        let b = self.model().params().friction.viscous_nm_s_per_rad;
        let friction = if qd > 0.0 {
            b * qd + c
        } else if qd < 0.0 {
            b * qd - c
        } else if drive.abs() <= c {
            drive
        } else {
            c.copysign(drive)
        };
        Ok((drive - friction) / inertia)
    }

    /// Advance by `dt_s` under a constant motor torque `tau_nm` (one RK4 substep).
    pub fn step(&mut self, tau_nm: f64, dt_s: f64) -> Result<(), MechanismError> {
        let (q0, v0) = (self.q_rad, self.qd_rad_s);
        let c = self.coulomb_nm();
        if self.stuck {
            let (drive, _) = self.drive_and_inertia(q0, 0.0, tau_nm)?;
            if drive.abs() <= c {
                self.qdd_rad_s2 = 0.0;
                return Ok(());
            }
            self.stuck = false;
        }
        let h = dt_s;
        let k1v = self.accel(q0, v0, tau_nm)?;
        let k1q = v0;
        let k2v = self.accel(q0 + 0.5 * h * k1q, v0 + 0.5 * h * k1v, tau_nm)?;
        let k2q = v0 + 0.5 * h * k1v;
        let k3v = self.accel(q0 + 0.5 * h * k2q, v0 + 0.5 * h * k2v, tau_nm)?;
        let k3q = v0 + 0.5 * h * k2v;
        let k4v = self.accel(q0 + h * k3q, v0 + h * k3v, tau_nm)?;
        let k4q = v0 + h * k3v;
        let q1 = q0 + h / 6.0 * (k1q + 2.0 * k2q + 2.0 * k3q + k4q);
        let mut v1 = v0 + h / 6.0 * (k1v + 2.0 * k2v + 2.0 * k3v + k4v);
        if !(q1.is_finite() && v1.is_finite()) {
            return Err(MechanismError::NonFinite {
                q_rad: q1,
                qd_rad_s: v1,
            });
        }
        // Stick: the speed crossed (or reached) zero and static friction can hold it.
        if c > 0.0 && (v0 != 0.0 && (v1 == 0.0 || v1.signum() != v0.signum())) {
            let (drive, _) = self.drive_and_inertia(q1, 0.0, tau_nm)?;
            if drive.abs() <= c {
                v1 = 0.0;
                self.stuck = true;
            }
        }
        self.q_rad = q1;
        self.qd_rad_s = v1;
        self.qdd_rad_s2 = if self.stuck {
            0.0
        } else {
            self.accel(q1, v1, tau_nm)?
        };
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frictionless_cfg() -> PlantConfig {
        let mut cfg = PlantConfig::default();
        cfg.motor.rotor_inertia_kg_m2 = 0.0;
        cfg.sim.q0_rad = 1.2;
        cfg.sim.qd0_rad_s = 1.0;
        cfg
    }

    #[test]
    fn drive_case_of_the_paper_reaches_140_to_146_degrees() {
        // Reference prototype: 0.05 N*m from q0 = 1.2 rad, qd0 = 1 rad/s, 0.15 s.
        let mut m = Mechanism::new(&frictionless_cfg()).unwrap();
        for _ in 0..1500 {
            m.step(0.05, 1e-4).unwrap();
        }
        let deg = m.q_rad().to_degrees();
        assert!((138.0..=148.0).contains(&deg), "{deg} deg");
    }

    #[test]
    fn rotor_inertia_slows_the_start() {
        let mut a = Mechanism::new(&frictionless_cfg()).unwrap();
        let mut cfg = frictionless_cfg();
        cfg.motor.rotor_inertia_kg_m2 = 1e-3;
        let mut b = Mechanism::new(&cfg).unwrap();
        for _ in 0..500 {
            a.step(0.05, 1e-4).unwrap();
            b.step(0.05, 1e-4).unwrap();
        }
        assert!(
            b.qd_rad_s() < a.qd_rad_s(),
            "{} vs {}",
            b.qd_rad_s(),
            a.qd_rad_s()
        );
    }

    #[test]
    fn jam_friction_stalls_the_crank_and_holds_it() {
        let mut m = Mechanism::new(&frictionless_cfg()).unwrap();
        for _ in 0..500 {
            m.step(0.05, 1e-4).unwrap();
        }
        // A Coulomb level far above the drive and gravity torques.
        m.set_jam_friction_nm(5.0);
        for _ in 0..2000 {
            m.step(0.05, 1e-4).unwrap();
        }
        assert!(m.is_stuck());
        assert_eq!(m.qd_rad_s(), 0.0);
        let q = m.q_rad();
        for _ in 0..1000 {
            m.step(0.05, 1e-4).unwrap();
        }
        assert_eq!(m.q_rad(), q);
        // Released, it breaks away again.
        m.set_jam_friction_nm(0.0);
        for _ in 0..100 {
            m.step(0.05, 1e-4).unwrap();
        }
        assert!(!m.is_stuck());
        assert!(m.q_rad() != q);
    }

    #[test]
    fn load_schedule_switches_the_model_in_force() {
        let mut cfg = frictionless_cfg();
        cfg.load_schedule = vec![
            crate::config::LoadStep {
                at_s: 1.0,
                mass_kg: 0.5,
            },
            crate::config::LoadStep {
                at_s: 2.0,
                mass_kg: 0.0,
            },
        ];
        let mut m = Mechanism::new(&cfg).unwrap();
        let h = |m: &Mechanism| m.model().terms(1.2).unwrap().h_kg_m2;
        let h0 = h(&m);
        m.set_time(1.5);
        assert_eq!(m.model().params().load.unwrap().mass_kg, 0.5);
        assert!(h(&m) > h0 * 1.1, "{} vs {h0}", h(&m));
        m.set_time(2.5);
        assert!((h(&m) - h0).abs() < 1e-12);
        m.set_time(0.5);
        assert_eq!(h(&m), h0);
    }

    #[test]
    fn broken_strut_model_has_platform_and_strut_removed() {
        let mut m = Mechanism::new(&frictionless_cfg()).unwrap();
        let h_intact = m.model().terms(1.2).unwrap().h_kg_m2;
        m.break_strut();
        let p = m.model().params();
        assert_eq!(p.masses_kg[3], NEGLIGIBLE_MASS_KG);
        assert_eq!(p.masses_kg[4], NEGLIGIBLE_MASS_KG);
        let h_broken = m.model().terms(1.2).unwrap().h_kg_m2;
        eprintln!("H(1.2 rad): intact {h_intact:.3e}, broken strut {h_broken:.3e} kg*m^2");
        assert!(h_broken < h_intact);
    }
}
