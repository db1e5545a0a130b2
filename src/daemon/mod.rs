//! # The daemon: the real-time loop and its threads
//!
//! The edges around the pure control step ([`crate::control`]):
//! - [`controller`]: one tick's work on a bus (drain, step, send), no clock;
//! - [`diagnose`]: which drive setting a fault most likely points at;
//! - [`runner`]: the absolute-deadline loop on a clock, overruns, SIGTERM;
//! - [`status`]: the status snapshot published without blocking the loop;
//! - [`events`]: fixed-size log events and the logger thread;
//! - [`handoff`]: what crosses between the loop and the other threads;
//! - [`rt`]: SCHED_FIFO, CPU affinity, mlockall;
//! - [`sim`]: controller and virtual prototype in lock step on simulated time.
//!
//! The configuration these read is [`crate::config`]; what puts them together
//! with the control socket and systemd is [`crate::app`]. This module imports
//! neither [`crate::operator`] nor [`crate::tools`] nor [`crate::app`]
//! (`tests/structure.rs` checks it): its threads talk to the outside only
//! through [`handoff`].
pub mod controller;
pub mod diagnose;
pub mod events;
pub mod handoff;
pub mod rt;
pub mod runner;
pub mod sim;
pub mod status;
