//! What the control step needs from a mechanism model.
//!
//! The control step is written against the small [`CrankDynamics`] trait rather
//! than the model crate directly: the daemon plugs in the reference prototype's
//! model (`vscreen_model::Model`, see [`ModelDynamics`]), and unit tests plug in a
//! crank with constant inertia whose answers are known by hand.
//!
//! The mechanism has one degree of freedom, the crank angle `q` at R1, so its
//! dynamics are the scalar `H(q) qdd + C(q) qd^2 + G(q) = tau`: the forward model
//! gives `qdd` for a torque (used to predict and to compensate a sample's age),
//! the inverse model gives the torque for a wanted `qdd` (the speed-hold feedforward).

use serde::Serialize;
use thiserror::Error;

/// The screen platform's motion as the model predicts it (link 4: z heave,
/// alpha rock about x, beta rock about the hinge R5).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct PlatformMotion {
    /// Platform centre of mass height, m.
    pub z_m: f64,
    /// Its rate, m/s.
    pub z_m_s: f64,
    /// Its acceleration, m/s^2.
    pub z_m_s2: f64,
    /// Platform rotation about x, rad.
    pub alpha_rad: f64,
    /// Its rate, rad/s.
    pub alpha_rad_s: f64,
    /// Its acceleration, rad/s^2.
    pub alpha_rad_s2: f64,
    /// Platform rotation about the hinge R5, rad.
    pub beta_rad: f64,
    /// Its rate, rad/s.
    pub beta_rad_s: f64,
    /// Its acceleration, rad/s^2.
    pub beta_rad_s2: f64,
    /// Magnitude of the platform centre's acceleration, in g (9.81 m/s^2).
    pub acc_g: f64,
}

/// Why a model evaluation failed.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Error)]
#[non_exhaustive]
pub enum DynamicsError {
    /// An input was not finite.
    #[error("non-finite input to the model")]
    NonFinite,
    /// The mechanism cannot be assembled at this crank angle (or the model failed).
    #[error("model evaluation failed at this crank angle")]
    Singular,
}

/// The scalar crank dynamics, evaluated on the hot path (bounded time, no allocation).
pub trait CrankDynamics {
    /// Hot path: crank acceleration (rad/s^2) and the platform's motion under torque `tau_nm` at R1.
    fn forward(
        &self,
        q_rad: f64,
        qd_rad_s: f64,
        tau_nm: f64,
    ) -> Result<(f64, PlatformMotion), DynamicsError>;
    /// Hot path: torque at R1 (N*m) that gives crank acceleration `qdd_rad_s2` at (q, qd).
    fn inverse(&self, q_rad: f64, qd_rad_s: f64, qdd_rad_s2: f64) -> Result<f64, DynamicsError>;
}

/// A crank with constant inertia and a constant load torque: `J qdd = tau - load`.
/// For tests and as a fallback when no model is wanted.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ConstantInertia {
    /// Inertia about R1, kg*m^2.
    pub inertia_kg_m2: f64,
    /// Constant resisting torque, N*m.
    pub load_nm: f64,
}

impl CrankDynamics for ConstantInertia {
    fn forward(
        &self,
        q_rad: f64,
        qd_rad_s: f64,
        tau_nm: f64,
    ) -> Result<(f64, PlatformMotion), DynamicsError> {
        if !(q_rad.is_finite() && qd_rad_s.is_finite() && tau_nm.is_finite()) {
            return Err(DynamicsError::NonFinite);
        }
        Ok((
            (tau_nm - self.load_nm) / self.inertia_kg_m2,
            PlatformMotion::default(),
        ))
    }
    fn inverse(&self, q_rad: f64, qd_rad_s: f64, qdd_rad_s2: f64) -> Result<f64, DynamicsError> {
        if !(q_rad.is_finite() && qd_rad_s.is_finite() && qdd_rad_s2.is_finite()) {
            return Err(DynamicsError::NonFinite);
        }
        Ok(self.inertia_kg_m2 * qdd_rad_s2 + self.load_nm)
    }
}

/// The reference prototype's model (`vscreen_model::Model`) as the control step
/// uses it, optionally with an extra inertia at R1 that the mechanism model does
/// not contain (the motor's rotor, reflected through the gear: `J_rotor * ratio^2`).
///
/// With no extra inertia, [`CrankDynamics::forward`] is one `forward_full` call;
/// with it, the terms are evaluated once and the platform once more (the crank
/// acceleration changes, and the platform's acceleration with it).
#[derive(Clone, Debug)]
pub struct ModelDynamics {
    /// The mechanism model.
    pub model: vscreen_model::Model,
    /// Extra inertia at R1, kg*m^2 (0: the mechanism alone).
    pub extra_inertia_kg_m2: f64,
}

impl ModelDynamics {
    /// The model with no extra inertia.
    pub fn new(model: vscreen_model::Model) -> ModelDynamics {
        ModelDynamics {
            model,
            extra_inertia_kg_m2: 0.0,
        }
    }
}

fn motion_of(s: &vscreen_model::PlatformState) -> PlatformMotion {
    PlatformMotion {
        z_m: s.z_m,
        z_m_s: s.z_m_s,
        z_m_s2: s.z_m_s2,
        alpha_rad: s.alpha_rad,
        alpha_rad_s: s.alpha_rad_s,
        alpha_rad_s2: s.alpha_rad_s2,
        beta_rad: s.beta_rad,
        beta_rad_s: s.beta_rad_s,
        beta_rad_s2: s.beta_rad_s2,
        acc_g: s.acc_g,
    }
}

fn map_err(e: vscreen_model::ModelError) -> DynamicsError {
    match e {
        vscreen_model::ModelError::NonFinite { .. } => DynamicsError::NonFinite,
        _ => DynamicsError::Singular,
    }
}

impl CrankDynamics for ModelDynamics {
    fn forward(
        &self,
        q_rad: f64,
        qd_rad_s: f64,
        tau_nm: f64,
    ) -> Result<(f64, PlatformMotion), DynamicsError> {
        if self.extra_inertia_kg_m2 == 0.0 {
            let (qdd, s) = self
                .model
                .forward_full(q_rad, qd_rad_s, tau_nm)
                .map_err(map_err)?;
            return Ok((qdd, motion_of(&s)));
        }
        // (H + J) qdd = tau - P qd^2 - G - friction (kinetic friction; at exactly zero
        // speed the static case is left to the PI loop: the prediction is for one tick).
        if !(qd_rad_s.is_finite() && tau_nm.is_finite()) {
            return Err(DynamicsError::NonFinite);
        }
        let t = self.model.terms(q_rad).map_err(map_err)?;
        let f = &self.model.params().friction;
        let friction = f.viscous_nm_s_per_rad * qd_rad_s
            + if qd_rad_s != 0.0 {
                f.coulomb_nm.copysign(qd_rad_s)
            } else {
                0.0
            };
        let rest = t.p_kg_m2 * qd_rad_s * qd_rad_s + t.g_nm + friction;
        let qdd = (tau_nm - rest) / (t.h_kg_m2 + self.extra_inertia_kg_m2);
        if !qdd.is_finite() {
            return Err(DynamicsError::NonFinite);
        }
        let s = self.model.platform(q_rad, qd_rad_s, qdd).map_err(map_err)?;
        Ok((qdd, motion_of(&s)))
    }

    fn inverse(&self, q_rad: f64, qd_rad_s: f64, qdd_rad_s2: f64) -> Result<f64, DynamicsError> {
        let tau = self
            .model
            .inverse(q_rad, qd_rad_s, qdd_rad_s2)
            .map_err(map_err)?;
        Ok(tau + self.extra_inertia_kg_m2 * qdd_rad_s2)
    }
}
