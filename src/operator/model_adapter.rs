//! The mechanism model seen as the [`InverseDynamics`] the profile check needs.

use std::sync::Arc;

use super::profile_file::InverseDynamics;
use crate::model::{Model, Params};

impl InverseDynamics for Model {
    fn inverse_torque_nm(&self, q_rad: f64, qd_rad_s: f64, qdd_rad_s2: f64) -> Result<f64, String> {
        self.inverse(q_rad, qd_rad_s, qdd_rad_s2)
            .map_err(|e| e.to_string())
    }
}

/// The reference prototype's model (`/work/shared/reference-prototype.md`'s
/// geometry and Table 3 masses), for checks made without a daemon config.
pub fn reference_model() -> anyhow::Result<Arc<dyn InverseDynamics + Send + Sync>> {
    let m = Model::new(Params::reference()).map_err(|e| anyhow::anyhow!("reference model: {e}"))?;
    Ok(Arc::new(m))
}
