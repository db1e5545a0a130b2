//! # The daemon: the real-time loop and its threads
//!
//! The edges around the pure control step ([`crate::control`]):
//! - [`controller`]: one tick's work on a bus (drain, step, send), no clock;
//! - [`runner`]: the absolute-deadline loop on a clock, overruns, SIGTERM;
//! - [`status`]: the status snapshot published without blocking the loop;
//! - [`events`]: fixed-size log events and the logger thread;
//! - [`handoff`]: what crosses between the loop and the other threads;
//! - [`rt`]: SCHED_FIFO, CPU affinity, mlockall;
//! - [`config`]: the daemon's configuration file;
//! - [`bus_budget`]: the daemon's worst-case load on the CAN bus, refused above 80 %;
//! - [`sim`]: controller and virtual prototype in lock step on simulated time;
//! - [`run`] (`vscreen run`) and [`demo`] (`vscreen demo`).
pub mod bus_budget;
pub mod config;
pub mod controller;
pub mod demo;
pub mod events;
pub mod handoff;
pub mod rt;
pub mod run;
pub mod runner;
pub mod sim;
pub mod status;
