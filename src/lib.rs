//! # vscreen: real-time drive controller for a 1-DOF parallel vibrating screen
//!
//! The screen platform is carried by a spatial parallel mechanism: a four-bar
//! R1-R2-R3-R4 whose coupler carries the platform through the hinge R5, and a
//! strut S6-S7 that fixes the platform's tilt. One motor at R1 (the crank) drives
//! everything; the platform heaves (z) and rocks (alpha about x, beta about R5).
//!
//! Crates and modules, pure cores first:
//! - [`model`] (crate `vscreen-model`): the mechanism's kinematics and dynamics, no I/O.
//! - [`can`] (crate `vscreen-can`): CANSimple codec, telemetry frames, the bus and clock traits.
//! - [`control`]: the control step, a pure function of state, measurement and profile.
//! - [`config`]: the daemon's configuration file (read by daemon, operator and app).
//! - [`daemon`]: the real-time loop and its threads (the edges: bus, clock, logger).
//! - [`operator`]: profile files, the control socket, systemd integration.
//! - [`protocol`]: the control socket's typed, versioned requests and replies (every client's).
//! - [`hmi`]: the operators' web page and Prometheus metrics (`vscreen hmi`), a
//!   separate process and a client of the control socket.
//! - [`tools`]: the engineering commands (simulate, efficiency, optimize) and plots.
//! - [`app`]: the composition roots (`vscreen run`, `vscreen demo`, the start-up
//!   sequence): the only module that wires daemon, operator and tools together.
#![deny(missing_docs)]

pub use vscreen_can as can;
pub use vscreen_model as model;

pub mod app;
pub mod config;
pub mod control;
pub mod daemon;
pub mod hmi;
pub mod numfmt;
pub mod operator;
pub mod protocol;
pub mod safe_fs;
pub mod tools;
