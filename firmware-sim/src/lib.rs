//! # vscreen-plant: the virtual prototype (being written)
#![deny(missing_docs)]

pub mod config;
pub mod drive;
pub mod encoder;
pub mod fault;
pub mod mechanism;
pub mod plant;
pub mod prng;

pub use config::PlantConfig;
pub use fault::{Fault, FaultKind, FaultPlan};
pub use plant::{run_realtime, spawn_realtime, Plant, PlantError, PlantStats, RealtimeStats};
