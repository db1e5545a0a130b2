//! # vscreen-can: the CAN side of vscreen
//!
//! CAN (Controller Area Network) is the two-wire bus that links the screen's
//! controller to the R1 drive. Frames carry an identifier (which doubles as
//! priority) and up to 8 bytes. The drive speaks ODrive's *CANSimple* protocol:
//! the identifier is `node_id << 5 | cmd_id`, payloads are little-endian.
//!
//! Layers, pure at the bottom:
//! - [`frame`]: the classic frame type (no I/O, no allocation).
//! - [`cansimple`]: typed CANSimple messages, encode/decode (no I/O, no allocation).
//! - [`telemetry`]: vscreen's own 29-bit telemetry frames.
//! - [`bus`]: the [`bus::CanBus`] trait, implemented by [`vbus`] (in-process) and
//!   [`socketcan_bus`] (Linux SocketCAN).
//! - [`clock`]: the [`clock::Clock`] trait (monotonic and simulated time).
//! - [`candump`]: capture and replay in can-utils' `candump -L` format.
#![deny(missing_docs)]

pub mod bus;
pub mod candump;
pub mod cansimple;
pub mod clock;
pub mod frame;
pub mod scenarios;
pub mod socketcan_bus;
pub mod telemetry;
pub mod vbus;

pub use bus::{BusError, BusEvent, BusStats, CanBus, Received, Rx};
pub use clock::{Clock, MonotonicClock, SimClock};
pub use frame::{CanId, Frame, FrameError};
pub use vbus::{VbusConfig, VbusEndpoint, VirtualBus};
