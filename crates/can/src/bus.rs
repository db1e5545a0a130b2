//! The bus abstraction the control loop and the plant share.
//!
//! Two implementations stand behind [`CanBus`]: SocketCAN (`socketcan` module,
//! a real interface such as can0 or vcan0) and the in-process virtual bus (`vbus`
//! module, crossbeam channels with vcan's semantics). Both are non-blocking: the
//! real-time loop drains what has arrived and never waits on the bus.

use crate::frame::Frame;
use thiserror::Error;

/// A frame as received, with the time it arrived.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Received {
    /// The frame.
    pub frame: Frame,
    /// Arrival time on the receiving side's clock, ns (the kernel's receive
    /// timestamp on SocketCAN where it gives one, else the time it was read).
    pub timestamp_ns: u64,
}

/// Bus conditions reported by the controller (SocketCAN error frames) or the virtual bus.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[non_exhaustive]
pub enum BusEvent {
    /// The controller went bus-off: nothing can be sent until it restarts.
    BusOff,
    /// Error-passive state (error counters above 127).
    ErrorPassive,
    /// Error-warning level (error counters above 96).
    ErrorWarning,
    /// A transmitted frame got no acknowledgement (no other node on the bus).
    NoAck,
    /// The controller restarted after bus-off.
    Restarted,
    /// The controller recovered to error-active (error counters back below 128).
    ErrorActive,
    /// Frames were lost because a receive queue overflowed.
    RxOverflow,
    /// Any other error frame; the raw error class bits.
    Other(u32),
}

/// One item read from a bus.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Rx {
    /// A data or remote frame.
    Frame(Received),
    /// A bus condition.
    Event(BusEvent),
}

/// Why a bus operation failed.
#[derive(Debug, Error)]
#[non_exhaustive]
pub enum BusError {
    /// The transmit queue is full (ENOBUFS on SocketCAN): back-pressure, the frame was not
    /// sent. Counted; the caller decides whether to drop or retry next tick.
    #[error("transmit queue full (back-pressure); frame not sent")]
    TxQueueFull,
    /// The controller is bus-off.
    #[error("bus-off: the CAN controller is not transmitting")]
    BusOff,
    /// The bus or interface was closed.
    #[error("bus closed")]
    Closed,
    /// An OS-level error, with the interface name.
    #[error("CAN interface {iface}: {source}")]
    Io {
        /// Interface name, e.g. `can0`.
        iface: String,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
}

impl BusError {
    /// True for conditions that may clear by themselves (back-pressure); false for ones that need action.
    pub fn should_retry(&self) -> bool {
        matches!(self, BusError::TxQueueFull)
    }
}

/// Counters kept by every bus implementation.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct BusStats {
    /// Frames sent.
    pub tx_frames: u64,
    /// Frames received.
    pub rx_frames: u64,
    /// Sends refused for back-pressure.
    pub tx_queue_full: u64,
    /// Frames dropped because this node's receive queue was full.
    pub rx_dropped: u64,
    /// Bus events seen.
    pub events: u64,
}

/// A CAN bus endpoint (one node). Non-blocking in both directions.
pub trait CanBus: Send {
    /// Queue `frame` for transmission without blocking.
    fn try_send(&mut self, frame: &Frame) -> Result<(), BusError>;
    /// The next received frame or event, or `None` if nothing is waiting. Never blocks.
    fn try_recv(&mut self) -> Result<Option<Rx>, BusError>;
    /// Counters since the endpoint was opened.
    fn stats(&self) -> BusStats;
}

impl<B: CanBus + ?Sized> CanBus for Box<B> {
    fn try_send(&mut self, frame: &Frame) -> Result<(), BusError> {
        (**self).try_send(frame)
    }
    fn try_recv(&mut self) -> Result<Option<Rx>, BusError> {
        (**self).try_recv()
    }
    fn stats(&self) -> BusStats {
        (**self).stats()
    }
}
