//! The real-time loop and its threads (being written).
pub mod config;
pub mod demo;
pub mod handoff;
pub mod run;
