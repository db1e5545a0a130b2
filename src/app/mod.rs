//! # The composition roots: where the program is put together
//!
//! Everything else is a library of parts that do not know each other's
//! wiring: [`crate::daemon`] (the loop and its threads) knows nothing of
//! [`crate::operator`] (socket, profiles, systemd) or [`crate::tools`] (plots);
//! this module is the one place that imports all of them and connects them:
//! - [`startup`]: the one start-up sequence for a running loop (ticks seen,
//!   control socket up and the saved profile restored, then READY=1 and the
//!   watchdog), used by `vscreen run` and by the integration tests;
//! - [`run`] (`vscreen run`): the daemon on SocketCAN or the in-process bus;
//! - [`demo`] (`vscreen demo`): daemon and virtual prototype together in real time.
pub mod demo;
pub mod run;
pub mod startup;
