//! The control step: a pure function of state, measurement and profile (being written).
pub mod profile;
