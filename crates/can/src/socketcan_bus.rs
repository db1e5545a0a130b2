//! [`CanBus`] on a Linux SocketCAN interface (`can0`, `vcan0`, …) through the `socketcan`
//! crate (4.x).
//!
//! # SocketCAN for a newcomer
//!
//! Linux exposes a CAN controller as a network interface. A raw CAN socket bound to it reads
//! and writes whole frames (`struct can_frame`, 16 bytes). Bring an interface up with
//! `ip link set can0 up type can bitrate 1000000` (or `ip link add vcan0 type vcan` for a
//! virtual one); this module only opens it.
//!
//! What [`SocketCanBus`] sets up:
//! - **Classic frames** only (`CanSocket`, not `CanFdSocket`).
//! - **Non-blocking** read and write: [`CanBus::try_recv`] returns `Ok(None)` when nothing is
//!   queued (EAGAIN), and [`CanBus::try_send`] never waits.
//! - **Back-pressure**: a full transmit queue (ENOBUFS, the interface's `txqueuelen` exceeded,
//!   or EAGAIN on the socket buffer) is [`BusError::TxQueueFull`] and counted in
//!   [`BusStats::tx_queue_full`], not an I/O failure.
//! - **Error frames**: the error filter accepts all classes (`CAN_RAW_ERR_FILTER` =
//!   `CAN_ERR_MASK`), and each error frame the kernel synthesizes becomes one or more
//!   [`BusEvent`]s via [`error_frame_events`]: bus-off, error-passive, error-warning,
//!   back to error-active, no-ACK, restarted, RX overflow.
//! - **Receive timestamps**: `SO_TIMESTAMPNS` is enabled and every frame is read with
//!   `recvmsg`, so the kernel's socket-layer arrival time (CLOCK_REALTIME) comes with it. It
//!   is converted to the bus's [`Clock`] by subtracting the frame's age (realtime now − kernel
//!   stamp) from the clock's now; the loop thus sees all times on one monotonic axis. If the
//!   kernel gives no stamp (option refused, no control message), the read time is used and
//!   [`SocketCanBus::kernel_timestamps`] reports false.
//!
//! Own frames are not received (`CAN_RAW_RECV_OWN_MSGS` off, the kernel default), the same as
//! the virtual bus.
//!
//! This machine's kernel has no `AF_CAN`: [`SocketCanBus::open`] fails there with
//! [`BusError::Io`] naming the interface. The real path is exercised in a VM (see the
//! "real SocketCAN path" issue) by running the generic scenarios of [`crate::scenarios`].

use crate::bus::{BusError, BusEvent, BusStats, CanBus, Received, Rx};
use crate::clock::{Clock, MonotonicClock};
use crate::frame::{CanId, Frame};
use socketcan::{
    CanFrame, CanRemoteFrame, CanSocket, EmbeddedFrame, ExtendedId, Id, Socket, SocketOptions,
    StandardId,
};
use std::io;
use std::sync::Arc;
use std::time::SystemTime;

/// `CAN_ERR_*` error classes of `<linux/can/error.h>` (bits of the error frame's id).
pub mod err_class {
    /// TX timeout (by netdevice driver).
    pub const TX_TIMEOUT: u32 = 0x001;
    /// Lost arbitration (data\[0\]: bit).
    pub const LOSTARB: u32 = 0x002;
    /// Controller problems (data\[1\]).
    pub const CRTL: u32 = 0x004;
    /// Protocol violations (data\[2..3\]).
    pub const PROT: u32 = 0x008;
    /// Transceiver status (data\[4\]).
    pub const TRX: u32 = 0x010;
    /// Received no ACK on transmission.
    pub const ACK: u32 = 0x020;
    /// Bus off.
    pub const BUSOFF: u32 = 0x040;
    /// Bus error (may flood!).
    pub const BUSERROR: u32 = 0x080;
    /// Controller restarted.
    pub const RESTARTED: u32 = 0x100;
    /// TX/RX error counters in data\[6..7\].
    pub const CNT: u32 = 0x200;
}

/// `CAN_ERR_CRTL_*` bits of data\[1\].
pub mod err_crtl {
    /// RX buffer overflow.
    pub const RX_OVERFLOW: u8 = 0x01;
    /// TX buffer overflow.
    pub const TX_OVERFLOW: u8 = 0x02;
    /// Reached warning level for RX errors.
    pub const RX_WARNING: u8 = 0x04;
    /// Reached warning level for TX errors.
    pub const TX_WARNING: u8 = 0x08;
    /// Reached error-passive status RX.
    pub const RX_PASSIVE: u8 = 0x10;
    /// Reached error-passive status TX.
    pub const TX_PASSIVE: u8 = 0x20;
    /// Recovered to error-active state.
    pub const ACTIVE: u8 = 0x40;
}

/// Maximum number of events one error frame can produce.
pub const MAX_EVENTS_PER_ERROR_FRAME: usize = 8;

/// The [`BusEvent`]s an error frame reports, most severe first. `class_bits` is the error
/// frame's id with the flag bits masked off, `data` its 8 data bytes. Pure: unit-tested here,
/// used by [`SocketCanBus`] on every error frame. Classes with no dedicated event (lost
/// arbitration, protocol violation, bus error, …) become one [`BusEvent::Other`] carrying
/// those raw class bits.
pub fn error_frame_events(
    class_bits: u32,
    data: &[u8; 8],
) -> heapless::Vec<BusEvent, MAX_EVENTS_PER_ERROR_FRAME> {
    use err_class as c;
    use err_crtl as k;
    let mut out = heapless::Vec::new();
    let mut push = |e| {
        // Capacity covers every distinct event below; a full vector cannot happen.
        let _ = out.push(e);
    };
    if class_bits & c::BUSOFF != 0 {
        push(BusEvent::BusOff);
    }
    if class_bits & c::RESTARTED != 0 {
        push(BusEvent::Restarted);
    }
    let crtl = if class_bits & c::CRTL != 0 {
        data[1]
    } else {
        0
    };
    if crtl & (k::RX_PASSIVE | k::TX_PASSIVE) != 0 {
        push(BusEvent::ErrorPassive);
    } else if crtl & (k::RX_WARNING | k::TX_WARNING) != 0 {
        push(BusEvent::ErrorWarning);
    }
    if class_bits & c::ACK != 0 {
        push(BusEvent::NoAck);
    }
    if crtl & (k::RX_OVERFLOW | k::TX_OVERFLOW) != 0 {
        push(BusEvent::RxOverflow);
    }
    if crtl & k::ACTIVE != 0 {
        push(BusEvent::ErrorActive);
    }
    let handled = c::BUSOFF | c::RESTARTED | c::ACK | c::CRTL | c::CNT;
    let other = class_bits & !handled;
    if other != 0 {
        push(BusEvent::Other(other));
    }
    out
}

/// Map a failed `write(2)` on a CAN socket to a [`BusError`]: ENOBUFS (the interface's
/// `txqueuelen` is full: the kernel's back-pressure on CAN) and EAGAIN (socket send buffer
/// full on a non-blocking socket) are [`BusError::TxQueueFull`]; every other errno (ENETDOWN
/// when the interface is down, …) is [`BusError::Io`] naming the interface. Bus-off itself is
/// not a write error on SocketCAN: it arrives as an error frame ([`error_frame_events`]).
pub fn classify_write_error(iface: &str, e: io::Error) -> BusError {
    if e.raw_os_error() == Some(libc::ENOBUFS) || e.kind() == io::ErrorKind::WouldBlock {
        BusError::TxQueueFull
    } else {
        io_err(iface, e)
    }
}

fn to_socketcan(frame: &Frame) -> Option<CanFrame> {
    let id: Id = match frame.id() {
        CanId::Standard(v) => Id::Standard(StandardId::new(v)?),
        CanId::Extended(v) => Id::Extended(ExtendedId::new(v)?),
    };
    if frame.is_remote() {
        CanRemoteFrame::new_remote(id, frame.dlc() as usize).map(CanFrame::Remote)
    } else {
        CanFrame::new(id, frame.data())
    }
}

fn from_id(id: Id) -> CanId {
    match id {
        Id::Standard(s) => CanId::Standard(s.as_raw()),
        Id::Extended(e) => CanId::Extended(e.as_raw()),
    }
}

/// A SocketCAN interface as a [`CanBus`].
pub struct SocketCanBus {
    socket: CanSocket,
    iface: String,
    clock: Arc<dyn Clock>,
    stats: BusStats,
    events: heapless::Deque<BusEvent, 16>,
    kernel_timestamps: bool,
}

impl core::fmt::Debug for SocketCanBus {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("SocketCanBus")
            .field("iface", &self.iface)
            .field("stats", &self.stats)
            .field("kernel_timestamps", &self.kernel_timestamps)
            .finish_non_exhaustive()
    }
}

fn io_err(iface: &str, source: io::Error) -> BusError {
    BusError::Io {
        iface: iface.to_string(),
        source,
    }
}

impl SocketCanBus {
    /// Open `iface` with the monotonic clock for timestamps.
    pub fn open(iface: &str) -> Result<SocketCanBus, BusError> {
        SocketCanBus::open_with_clock(iface, MonotonicClock)
    }

    /// Open `iface`, stamping received frames on `clock`'s time axis.
    pub fn open_with_clock<C: Clock + 'static>(
        iface: &str,
        clock: C,
    ) -> Result<SocketCanBus, BusError> {
        // IFNAMSIZ is 16 including the NUL.
        if iface.is_empty() || iface.len() > 15 || iface.contains(['/', ' ', '\0']) {
            return Err(io_err(
                iface,
                io::Error::new(
                    io::ErrorKind::InvalidInput,
                    "not a valid interface name (1..=15 characters, no '/', space or NUL)",
                ),
            ));
        }
        let socket = CanSocket::open(iface).map_err(|e| io_err(iface, e))?;
        socket.set_nonblocking(true).map_err(|e| io_err(iface, e))?;
        socket
            .set_error_filter_accept_all()
            .map_err(|e| io_err(iface, e))?;
        let kernel_timestamps = socket.set_recv_timestamp(true).is_ok();
        Ok(SocketCanBus {
            socket,
            iface: iface.to_string(),
            clock: Arc::new(clock),
            stats: BusStats::default(),
            events: heapless::Deque::new(),
            kernel_timestamps,
        })
    }

    /// The interface name.
    pub fn iface(&self) -> &str {
        &self.iface
    }

    /// True while received frames carry the kernel's `SO_TIMESTAMPNS` arrival time (false:
    /// the time of the read is used).
    pub fn kernel_timestamps(&self) -> bool {
        self.kernel_timestamps
    }

    fn stamp(&mut self, kernel: Option<SystemTime>) -> u64 {
        let now_ns = self.clock.now_ns();
        match kernel {
            Some(ts) => {
                let age_ns = SystemTime::now()
                    .duration_since(ts)
                    .map(|d| d.as_nanos().min(u64::MAX as u128) as u64)
                    .unwrap_or(0);
                now_ns.saturating_sub(age_ns)
            }
            None => {
                self.kernel_timestamps = false;
                now_ns
            }
        }
    }
}

impl CanBus for SocketCanBus {
    fn try_send(&mut self, frame: &Frame) -> Result<(), BusError> {
        let Some(f) = to_socketcan(frame) else {
            // Frame's constructors guarantee a valid id and dlc; keep a typed error anyway.
            return Err(io_err(
                &self.iface,
                io::Error::new(io::ErrorKind::InvalidInput, "frame not representable"),
            ));
        };
        match self.socket.write_frame(&f) {
            Ok(()) => {
                self.stats.tx_frames += 1;
                Ok(())
            }
            Err(e) => {
                let err = classify_write_error(&self.iface, e);
                if matches!(err, BusError::TxQueueFull) {
                    self.stats.tx_queue_full += 1;
                }
                Err(err)
            }
        }
    }

    fn try_recv(&mut self) -> Result<Option<Rx>, BusError> {
        if let Some(e) = self.events.pop_front() {
            self.stats.events += 1;
            return Ok(Some(Rx::Event(e)));
        }
        loop {
            let (frame, ts) = match self.socket.read_frame_with_timestamps() {
                Ok(v) => v,
                Err(e) if e.kind() == io::ErrorKind::WouldBlock => return Ok(None),
                Err(e) if e.kind() == io::ErrorKind::Interrupted => continue,
                Err(e) => return Err(io_err(&self.iface, e)),
            };
            let timestamp_ns = self.stamp(ts.socket);
            let ours = match frame {
                CanFrame::Data(d) => Frame::new(from_id(d.id()), d.data()),
                CanFrame::Remote(r) => Frame::remote(from_id(r.id()), r.dlc().min(8) as u8),
                CanFrame::Error(ef) => {
                    let mut data = [0u8; 8];
                    let d = ef.data();
                    let n = d.len().min(8);
                    data[..n].copy_from_slice(&d[..n]);
                    for ev in error_frame_events(ef.error_bits(), &data) {
                        // Bounded: drop the oldest rather than grow.
                        if self.events.is_full() {
                            self.events.pop_front();
                        }
                        let _ = self.events.push_back(ev);
                    }
                    match self.events.pop_front() {
                        Some(ev) => {
                            self.stats.events += 1;
                            return Ok(Some(Rx::Event(ev)));
                        }
                        None => continue,
                    }
                }
            };
            match ours {
                Ok(frame) => {
                    self.stats.rx_frames += 1;
                    return Ok(Some(Rx::Frame(Received {
                        frame,
                        timestamp_ns,
                    })));
                }
                // The kernel never hands out an invalid classic frame; skip defensively.
                Err(_) => continue,
            }
        }
    }

    fn stats(&self) -> BusStats {
        self.stats
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn open_fails_with_typed_error_naming_the_interface() {
        // This kernel has no AF_CAN and no such interface: either way a BusError::Io that
        // names it. (On a machine with vcan0 up this would succeed; the VM test covers that.)
        match SocketCanBus::open("vscreen-nope0") {
            Err(BusError::Io { iface, source }) => {
                assert_eq!(iface, "vscreen-nope0");
                let msg = BusError::Io {
                    iface: iface.clone(),
                    source,
                }
                .to_string();
                assert!(msg.contains("vscreen-nope0"), "{msg}");
            }
            Err(e) => panic!("wrong error {e}"),
            Ok(_) => panic!("no such interface should exist"),
        }
    }

    #[test]
    fn open_vcan0_here_fails_cleanly() {
        // Where vcan0 exists (the VM) opening works; here it must fail cleanly, never panic.
        match SocketCanBus::open("vcan0") {
            Err(e) => {
                eprintln!("SocketCanBus::open(\"vcan0\") here: {e}");
                assert!(
                    matches!(&e, BusError::Io { iface, .. } if iface == "vcan0"),
                    "{e}"
                );
            }
            Ok(bus) => assert_eq!(bus.iface(), "vcan0"),
        }
    }

    #[test]
    fn bad_interface_names_are_refused_before_the_kernel() {
        for name in ["", "a/b", "0123456789abcdef"] {
            match SocketCanBus::open(name) {
                Err(BusError::Io { iface, source }) => {
                    assert_eq!(iface, name);
                    assert_eq!(source.kind(), io::ErrorKind::InvalidInput);
                }
                other => panic!("{name:?}: {other:?}"),
            }
        }
    }

    #[test]
    fn enobufs_and_eagain_are_back_pressure_other_errnos_are_io() {
        let e = |errno| io::Error::from_raw_os_error(errno);
        assert!(matches!(
            classify_write_error("can0", e(libc::ENOBUFS)),
            BusError::TxQueueFull
        ));
        assert!(matches!(
            classify_write_error("can0", e(libc::EAGAIN)),
            BusError::TxQueueFull
        ));
        assert!(BusError::TxQueueFull.should_retry());
        match classify_write_error("can0", e(libc::ENETDOWN)) {
            BusError::Io { iface, source } => {
                assert_eq!(iface, "can0");
                assert_eq!(source.raw_os_error(), Some(libc::ENETDOWN));
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn error_frames_map_to_events() {
        use err_class as c;
        use err_crtl as k;
        let none = [0u8; 8];
        assert_eq!(
            error_frame_events(c::BUSOFF, &none).as_slice(),
            &[BusEvent::BusOff]
        );
        assert_eq!(
            error_frame_events(c::RESTARTED, &none).as_slice(),
            &[BusEvent::Restarted]
        );
        assert_eq!(
            error_frame_events(c::ACK, &none).as_slice(),
            &[BusEvent::NoAck]
        );
        let mut d = [0u8; 8];
        d[1] = k::TX_PASSIVE | k::TX_WARNING;
        assert_eq!(
            error_frame_events(c::CRTL | c::CNT, &d).as_slice(),
            &[BusEvent::ErrorPassive]
        );
        d[1] = k::RX_WARNING | k::RX_OVERFLOW;
        assert_eq!(
            error_frame_events(c::CRTL, &d).as_slice(),
            &[BusEvent::ErrorWarning, BusEvent::RxOverflow]
        );
        // CRTL data ignored when the CRTL class bit is not set.
        assert_eq!(
            error_frame_events(c::ACK, &d).as_slice(),
            &[BusEvent::NoAck]
        );
        assert_eq!(
            error_frame_events(c::BUSOFF | c::PROT | c::BUSERROR, &none).as_slice(),
            &[BusEvent::BusOff, BusEvent::Other(c::PROT | c::BUSERROR)]
        );
        d[1] = k::ACTIVE;
        assert_eq!(
            error_frame_events(c::CRTL, &d).as_slice(),
            &[BusEvent::ErrorActive]
        );
    }

    #[test]
    fn frames_convert_to_socketcan_and_back() {
        let cases = [
            Frame::new(CanId::Standard(0x00E), &[1, 2, 3, 4]).unwrap(),
            Frame::new(CanId::Extended(0x1A5C_0006), &[9; 8]).unwrap(),
            Frame::remote(CanId::Standard(0x029), 8).unwrap(),
        ];
        for f in cases {
            let s = to_socketcan(&f).unwrap();
            let back = match s {
                CanFrame::Data(d) => Frame::new(from_id(d.id()), d.data()).unwrap(),
                CanFrame::Remote(r) => Frame::remote(from_id(r.id()), r.dlc() as u8).unwrap(),
                CanFrame::Error(_) => panic!("error frame"),
            };
            assert_eq!(back, f);
        }
    }
}
