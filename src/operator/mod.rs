//! # The operators' side: profile files, the control socket, persistence, systemd
//!
//! The daemon runs unattended on the screen's controller. Operators change how
//! the screen is driven without stopping it, and systemd manages the service.
//! This module is everything between them and the real-time loop:
//!
//! - [`profile_file`]: the TOML torque profiles operators write, parsed and
//!   validated (against the daemon's limits and the mechanism model) into the
//!   loop's fixed-size [`crate::control::profile::TorqueProfile`].
//! - [`persist`]: the active profile saved atomically under the state
//!   directory and restored, whole or not at all, after a restart.
//!
//! Data flows one way into the loop: a client's request is parsed, authorized
//! and validated here, then handed to the loop over a bounded channel with a
//! timeout; the loop never waits on anything in this module.
pub mod cli;
pub mod profile_file;
