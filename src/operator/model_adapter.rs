//! The mechanism model seen as the [`InverseDynamics`] the profile check needs.

use std::sync::Arc;

use anyhow::Context;

use super::profile_file::InverseDynamics;
use crate::config::DaemonConfig;
use crate::model::{Model, Params};

impl InverseDynamics for Model {
    fn inverse_torque_nm(&self, q_rad: f64, qd_rad_s: f64, qdd_rad_s2: f64) -> Result<f64, String> {
        self.inverse(q_rad, qd_rad_s, qdd_rad_s2)
            .map_err(|e| e.to_string())
    }
}

/// The reference prototype's model (`shared/reference-prototype.md`'s
/// geometry and Table 3 masses), for checks made without a daemon config.
pub fn reference_model() -> anyhow::Result<Arc<dyn InverseDynamics + Send + Sync>> {
    let m = Model::new(Params::reference()).map_err(|e| anyhow::anyhow!("reference model: {e}"))?;
    Ok(Arc::new(m))
}

/// The model the daemon configured (`[model] params_file`, else the
/// reference prototype). The rotor inertia is left out: the profile check
/// evaluates holding torques at constant speed (qdd = 0), where it adds nothing.
pub fn model_from_config(
    cfg: &DaemonConfig,
) -> anyhow::Result<Arc<dyn InverseDynamics + Send + Sync>> {
    let Some(path) = &cfg.model.params_file else {
        return reference_model();
    };
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("model.params_file {}", path.display()))?;
    let params = Params::from_toml_str(&text)
        .map_err(|e| anyhow::anyhow!("model.params_file {}: {e}", path.display()))?;
    let m = Model::new(params)
        .map_err(|e| anyhow::anyhow!("model.params_file {}: {e}", path.display()))?;
    Ok(Arc::new(m))
}
