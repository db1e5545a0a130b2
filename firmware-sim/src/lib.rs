//! # vscreen-plant: the virtual prototype
//!
//! A stand-in for the real screen on the CAN bus: one ODrive-like motor drive axis in
//! torque control, speaking CANSimple exactly as the controller expects of the real
//! thing ([`vscreen_can::cansimple`]), with the screen mechanism behind it simulated by the
//! forward model ([`vscreen_model`]). Tests and `vscreen demo` use the library in-process
//! on the virtual bus; the `vscreen-plant` binary runs it on a SocketCAN interface.
//!
//! ```no_run
//! use vscreen_can::{SimClock, VirtualBus, VbusConfig, Clock};
//! use vscreen_plant::{Plant, PlantConfig};
//!
//! let clock = SimClock::new();
//! let bus = VirtualBus::new(VbusConfig::default(), clock.clone());
//! let mut cfg = PlantConfig::default();
//! cfg.can.encoder_msg_rate_ms = 1; // a 1 kHz master
//! let mut plant = Plant::new(cfg, bus.endpoint("plant")).unwrap();
//! let _master = bus.endpoint("master");
//! for _ in 0..1000 {
//!     clock.advance_ns(1_000_000);
//!     plant.advance_to(clock.now_ns()); // deterministic: same inputs, same frames
//! }
//! ```
//!
//! ## What a real ODrive does, and what is emulated
//!
//! An ODrive (firmware 0.6.x on S1/Pro/Micro, 0.5.x on v3 boards) powers up with its axis
//! in `IDLE`. A master puts it in `CLOSED_LOOP_CONTROL` with Set_Axis_State, selects torque
//! control with Set_Controller_Mode and streams Set_Input_Torque (N·m); the drive answers
//! with a Heartbeat (errors, state, procedure result) every 100 ms and encoder estimates
//! (turns, turns/s) every 10 ms by default, and with any `Get_*` value requested by an RTR
//! frame. Emulated, in [`drive`]:
//!
//! - axis states IDLE ↔ CLOSED_LOOP_CONTROL; calibration requests run briefly and succeed
//!   (the motor is pre-calibrated); other states refused (`INVALID_STATE`); closed loop
//!   refused while an error is latched (`DISARMED`);
//! - torque control, PASSTHROUGH or TORQUE_RAMP input (`torque_ramp_rate`);
//! - Set_Limits: `vel_limit` and the current limit (torque limit = current limit × Kt);
//! - the factory default speed limiting in torque mode (`enable_torque_mode_vel_limit`):
//!   torque is clamped to `(±vel_limit − vel)·vel_gain`, so a master that never raises the
//!   factory 2 turn/s `vel_limit` is held there; overspeed trip at 1.2 × `vel_limit`;
//! - the axis watchdog (fed by every frame addressed to the node), Estop, Clear_Errors,
//!   Reboot (off the bus for `reboot_time_s`, back IDLE with RAM settings reset);
//! - 0.6.x error bits and heartbeat, or 0.5.x (`can.protocol = "0.5"`);
//! - cyclic Heartbeat, Encoder, Iq, Torques, Bus voltage/current and Error messages at
//!   configurable `*_msg_rate_ms` (0 = off), on an absolute schedule.
//!
//! Behind the drive, [`mechanism`] integrates the screen **as built** (RK4, 10 kHz
//! substeps; 4 kHz for the rigid drawing, chosen by accuracy; the encoder PLL at 8 kHz): its own masses ([`PlantConfig::model`]) and link inertias, Coulomb, viscous
//! and Stribeck friction in every joint reflected to the crank, the motor's delivered
//! torque (torque-constant error, ripple and cogging at harmonics of the electrical
//! angle, the current loop as a first-order lag), a compliant rotor-crank coupling (two
//! masses), a material load that may change over time, and a broken strut as the
//! platform swinging free about R5 (2-DOF). [`build`] holds those deviations
//! (`[build]` in `plant.toml`), with defaults a real build plausibly has;
//! [`PlantConfig::drawing`] is the reference drawing, the controller's own twin.
//! [`encoder`] quantizes the rotor angle (with the mounting eccentricity) to the
//! encoder's CPR (default 16384) and estimates position and velocity with ODrive's PLL
//! (bandwidth 1000 rad/s by default, lag ≈ 1/bandwidth), with seeded noise.
//!
//! Not emulated: velocity/position control, SDO (endpoint) access, thermal, brake
//! resistor and anticogging behaviour, a real ODrive's brief entry into closed loop
//! before disarming on an error. See each module's docs for details.
//!
//! ## Faults
//!
//! [`fault`] schedules what goes wrong, from the library ([`FaultPlan`]) or the command line
//! (`--fault KIND[=VALUE]@T`): dropped and delayed frames, a frozen encoder, a silent node,
//! over-current and under-voltage trips, a jam, a broken strut, garbage frames and bus-off.
//!
//! ## Time
//!
//! [`Plant::advance_to`] runs every service tick (default 1 kHz) due up to a given time:
//! with a [`vscreen_can::SimClock`] in tests (fast, deterministic), or from
//! [`run_realtime`] / [`spawn_realtime`] on the monotonic clock with absolute deadlines.
#![deny(missing_docs)]

pub mod build;
pub mod config;
pub mod drive;
pub mod encoder;
pub mod fault;
pub mod mechanism;
pub mod plant;
pub mod prng;

pub use config::PlantConfig;
pub use fault::{Fault, FaultKind, FaultPlan};
pub use plant::{
    run_realtime, run_realtime_with, spawn_realtime, Plant, PlantError, PlantStats, RealtimeStats,
};
