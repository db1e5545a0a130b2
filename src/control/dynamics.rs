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

/// The inverse dynamics: the torque the mechanism needs for a crank motion. One trait
/// for the loop's feedforward (through [`CrankDynamics`]) and the operators' profile
/// check (`crate::operator::profile_file`), implemented by the mechanism model itself,
/// by [`ModelDynamics`] and by [`ConstantInertia`].
pub trait InverseDynamics {
    /// Hot path: torque at R1 (N*m) that gives crank acceleration `qdd_rad_s2` at (q, qd).
    fn inverse(&self, q_rad: f64, qd_rad_s: f64, qdd_rad_s2: f64) -> Result<f64, DynamicsError>;
}

/// The scalar crank dynamics, evaluated on the hot path (bounded time, no allocation).
pub trait CrankDynamics: InverseDynamics {
    /// Hot path: crank acceleration (rad/s^2) and the platform's motion under torque `tau_nm` at R1.
    fn forward(
        &self,
        q_rad: f64,
        qd_rad_s: f64,
        tau_nm: f64,
    ) -> Result<(f64, PlatformMotion), DynamicsError>;
}

/// The mechanism alone (no rotor inertia): what the profile check evaluates.
impl InverseDynamics for vscreen_model::Model {
    fn inverse(&self, q_rad: f64, qd_rad_s: f64, qdd_rad_s2: f64) -> Result<f64, DynamicsError> {
        vscreen_model::Model::inverse(self, q_rad, qd_rad_s, qdd_rad_s2).map_err(map_err)
    }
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
}

impl InverseDynamics for ConstantInertia {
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
/// [`CrankDynamics::forward`] is one `forward_full` call either way. With an extra
/// inertia `J`, the crank acceleration is rescaled `qdd = qdd0 * H / (H + J)` with
/// `H(q)` from a table built at construction, and the platform's accelerations are
/// corrected by `(qdd - qdd0) * dr/dq`, where `dr/dq` is the platform's velocity
/// divided by the crank speed (exact: velocity is linear in the crank speed). At
/// standstill (no velocity to divide by) it evaluates the platform once more.
#[derive(Clone, Debug)]
pub struct ModelDynamics {
    model: vscreen_model::Model,
    extra_inertia_kg_m2: f64,
    h_table_kg_m2: Vec<f64>,
}

/// Samples of the inertia table over one crank turn.
pub const INERTIA_TABLE_LEN: usize = 2048;

impl ModelDynamics {
    /// The model with no extra inertia.
    pub fn new(model: vscreen_model::Model) -> ModelDynamics {
        ModelDynamics::with_extra_inertia(model, 0.0)
    }

    /// The model plus `extra_inertia_kg_m2` at R1 (start-up only: builds the inertia table).
    pub fn with_extra_inertia(
        model: vscreen_model::Model,
        extra_inertia_kg_m2: f64,
    ) -> ModelDynamics {
        let h_table_kg_m2 = if extra_inertia_kg_m2 != 0.0 {
            (0..INERTIA_TABLE_LEN)
                .map(|k| {
                    let q = core::f64::consts::TAU * k as f64 / INERTIA_TABLE_LEN as f64;
                    model.terms(q).map(|t| t.h_kg_m2).unwrap_or(f64::NAN)
                })
                .collect()
        } else {
            Vec::new()
        };
        ModelDynamics {
            model,
            extra_inertia_kg_m2,
            h_table_kg_m2,
        }
    }

    /// The mechanism model.
    pub fn model(&self) -> &vscreen_model::Model {
        &self.model
    }

    /// The extra inertia at R1, kg*m^2.
    pub fn extra_inertia_kg_m2(&self) -> f64 {
        self.extra_inertia_kg_m2
    }

    /// Hot path: the mechanism's inertia H(q) from the table (linear interpolation), kg*m^2.
    fn h_kg_m2(&self, q_rad: f64) -> f64 {
        let n = self.h_table_kg_m2.len();
        let x = q_rad.rem_euclid(core::f64::consts::TAU) / core::f64::consts::TAU * n as f64;
        let i = (x as usize).min(n - 1);
        let f = x - i as f64;
        let a = self.h_table_kg_m2[i];
        let b = self.h_table_kg_m2[(i + 1) % n];
        a + (b - a) * f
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
        let (qdd0, s) = self
            .model
            .forward_full(q_rad, qd_rad_s, tau_nm)
            .map_err(map_err)?;
        if self.extra_inertia_kg_m2 == 0.0 {
            return Ok((qdd0, motion_of(&s)));
        }
        // (H + J) qdd = F = H qdd0.
        let h = self.h_kg_m2(q_rad);
        let qdd = qdd0 * h / (h + self.extra_inertia_kg_m2);
        if !qdd.is_finite() {
            return Err(DynamicsError::NonFinite);
        }
        if qd_rad_s.abs() < 1e-6 {
            // No velocity to take dr/dq from: evaluate the platform at the new qdd.
            let s = self.model.platform(q_rad, qd_rad_s, qdd).map_err(map_err)?;
            return Ok((qdd, motion_of(&s)));
        }
        // Platform accelerations are dr/dq * qdd + d2r/dq2 * qd^2, and dr/dq = velocity / qd.
        let k = (qdd - qdd0) / qd_rad_s;
        let mut m = motion_of(&s);
        m.z_m_s2 += k * s.z_m_s;
        m.alpha_rad_s2 += k * s.alpha_rad_s;
        m.beta_rad_s2 += k * s.beta_rad_s;
        let a = [0, 1, 2].map(|i| s.acc_m_s2[i] + k * s.vel_m_s[i]);
        m.acc_g =
            (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt() / vscreen_model::model::G_UNIT_M_S2;
        Ok((qdd, m))
    }
}

impl InverseDynamics for ModelDynamics {
    fn inverse(&self, q_rad: f64, qd_rad_s: f64, qdd_rad_s2: f64) -> Result<f64, DynamicsError> {
        let tau = self
            .model
            .inverse(q_rad, qd_rad_s, qdd_rad_s2)
            .map_err(map_err)?;
        Ok(tau + self.extra_inertia_kg_m2 * qdd_rad_s2)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The fast path (one forward_full, inertia table, velocity-based correction)
    /// against the direct computation from the terms. Tolerance 1e-5 relative: the
    /// linear interpolation of H over 2048 points (measured ~2e-6).
    #[test]
    fn extra_inertia_fast_path_matches_terms() {
        let model = vscreen_model::Model::new(vscreen_model::Params::reference()).unwrap();
        let j = 4e-5;
        let d = ModelDynamics::with_extra_inertia(model.clone(), j);
        for k in 0..50 {
            let q = 0.37 * k as f64;
            for &(qd, tau) in &[(20.0, 0.1), (-5.0, -0.02), (0.0, 0.05), (35.0, 0.0)] {
                let (qdd, m) = d.forward(q, qd, tau).unwrap();
                let t = model.terms(q).unwrap();
                let rest = model.inverse(q, qd, 0.0).unwrap();
                let want = (tau - rest) / (t.h_kg_m2 + j);
                assert!(
                    (qdd - want).abs() <= 1e-5 * want.abs().max(1.0),
                    "q {q} qd {qd}: {qdd} vs {want}"
                );
                // The correction of the platform accelerations is exact for a given qdd.
                let p = model.platform(q, qd, qdd).unwrap();
                assert!(
                    (m.acc_g - p.acc_g).abs() <= 1e-9,
                    "acc_g {} vs {}",
                    m.acc_g,
                    p.acc_g
                );
                assert!((m.z_m_s2 - p.z_m_s2).abs() <= 1e-9);
                assert!((m.alpha_rad_s2 - p.alpha_rad_s2).abs() <= 1e-9);
                assert!((m.beta_rad_s2 - p.beta_rad_s2).abs() <= 1e-9);
            }
        }
        // Inverse adds J qdd.
        let a = d.inverse(1.0, 10.0, 100.0).unwrap();
        let b = model.inverse(1.0, 10.0, 100.0).unwrap();
        assert!((a - b - j * 100.0).abs() < 1e-12);
    }
}
