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
//!   directory and restored, whole or not at all, after a restart; the change log.
//! - [`safe_fs`]: files read as regular files with a size bound, private
//!   directories checked, temporary files made unpredictably.
//! - [`auth`]: who is on the other end of the socket (SO_PEERCRED) and what
//!   they may do.
//! - [`server`]: the control socket (one JSON object per line each way),
//!   robust against bad clients, talking to the loop over bounded channels.
//! - [`client`]: the CLI's side of the socket.
//! - [`notify`]: sd_notify READY/WATCHDOG/STOPPING, the watchdog fed only
//!   while the loop ticks; [`journal`]: a `log` backend with journald priorities.
//! - [`cli`]: `vscreen status|start|stop|fault-reset|profile ...`.
//!
//! The order in which the daemon starts these (socket and restore once the
//! loop ticks, then READY=1) is `crate::app::startup`'s.
//!
//! Data flows one way into the loop: a client's request is parsed, authorized
//! and validated here, then handed to the loop over a bounded channel with a
//! timeout; the loop never waits on anything in this module.
pub mod auth;
pub mod cli;
pub mod client;
pub mod journal;
pub mod model_adapter;
pub mod notify;
pub mod persist;
pub mod profile_file;
/// (Moved to the crate root, where the configuration's loading uses it too.)
pub use crate::safe_fs;
pub mod server;
