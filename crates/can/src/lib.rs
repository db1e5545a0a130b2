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
//! - [`budget`]: worst-case bus load of a periodic schedule (does it fit on the wire?).
//! - [`clock`]: the [`clock::Clock`] trait (monotonic and simulated time).
//! - [`candump`]: capture and replay in can-utils' `candump -L` format.
//! - [`scenarios`]: protocol scenarios written against [`CanBus`] only, run on the virtual
//!   bus here and on SocketCAN in the VM test.
//!
//! The DBC describing both the drive's messages (node 0) and the telemetry is
//! `dbc/vscreen.dbc` at the repository root; `tests/dbc/run.sh` cross-checks it against this
//! codec with Python cantools.
//!
//! ```
//! use vscreen_can::cansimple::{self, Message, NodeId, ProtocolVersion};
//! use vscreen_can::{CanBus, Rx, SimClock, VbusConfig, VirtualBus};
//!
//! let bus = VirtualBus::new(VbusConfig::default(), SimClock::new());
//! let (mut master, mut drive) = (bus.endpoint("loop"), bus.endpoint("plant"));
//! let node = NodeId::new(0).unwrap();
//! master.try_send(&cansimple::encode(node, &Message::set_input_torque(0.05))).unwrap();
//! let Some(Rx::Frame(r)) = drive.try_recv().unwrap() else { panic!() };
//! let (n, msg) = cansimple::decode(&r.frame, ProtocolVersion::V0_6).unwrap();
//! assert_eq!((n, msg), (node, Message::SetInputTorque { torque_nm: 0.05 }));
//! ```
#![deny(missing_docs)]

pub mod budget;
pub mod bus;
pub mod candump;
pub mod cansimple;
pub mod clock;
pub mod frame;
pub mod scenarios;
pub mod socketcan_bus;
pub mod telemetry;
pub mod time;
pub mod vbus;

pub use bus::{BusError, BusEvent, BusStats, CanBus, Received, Rx};
pub use clock::{Clock, Deadlines, MonotonicClock, SimClock};
pub use frame::{CanId, Frame, FrameError};
pub use time::{DurationNs, MonotonicNs};
pub use vbus::{VbusConfig, VbusConfigError, VbusEndpoint, VirtualBus};
