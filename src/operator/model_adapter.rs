//! The mechanism model as the [`InverseDynamics`] the profile check needs
//! (shared, behind an `Arc`, by the server's threads).

use std::sync::Arc;

use super::profile_file::InverseDynamics;
use crate::config::DaemonConfig;
use crate::model::{Model, Params};

/// The reference prototype's model (`shared/reference-prototype.md`'s
/// geometry and Table 3 masses), for checks made without a daemon config.
pub fn reference_model() -> anyhow::Result<Arc<dyn InverseDynamics + Send + Sync>> {
    let m = Model::new(Params::reference()).map_err(|e| anyhow::anyhow!("reference model: {e}"))?;
    Ok(Arc::new(m))
}

/// The model the daemon configured ([`DaemonConfig::mechanism_model`]: `[model]
/// params_file`, else the reference prototype). The rotor inertia is left out: the
/// profile check evaluates holding torques at constant speed (qdd = 0), where it adds
/// nothing.
pub fn model_from_config(
    cfg: &DaemonConfig,
) -> anyhow::Result<Arc<dyn InverseDynamics + Send + Sync>> {
    Ok(Arc::new(cfg.mechanism_model()?))
}
