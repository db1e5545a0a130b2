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
//!   stamp) from the clock's now; the loop thus sees all times on one monotonic axis. The
//!   realtime clock is read between two reads of the bus clock and the age taken from their
//!   midpoint, and stamps are never handed out backwards ([`stamp_on_bus_clock`]). If the
//!   kernel gives no stamp (option refused, no control message), the read time is used and
//!   [`SocketCanBus::kernel_timestamps`] reports false.
//!
//! - **Receive-queue overflow**: `SO_RXQ_OVFL` is enabled next to `SO_TIMESTAMPNS`. When a
//!   reader is too slow, the kernel drops frames at this socket's receive queue (its
//!   `SO_RCVBUF`, ~200 KiB by default, a few hundred frames) and counts them in the socket's
//!   drop counter (`sk_drops`, a `u32`, cumulative since the socket was opened, wrapping).
//!   With `SO_RXQ_OVFL` each queued frame carries the counter's value *at the moment the frame
//!   was queued*, as an `SO_RXQ_OVFL` control message (`SOL_SOCKET`, a `u32`); the kernel
//!   leaves the message out while the counter is still 0. So the drops are reported by the
//!   first frame queued after them: the increase since the previous report (modulo 2^32, see
//!   [`DropCounter`]) is added to [`BusStats::rx_dropped`], and one [`BusEvent::RxOverflow`]
//!   is queued per increase (returned by the next [`CanBus::try_recv`], after the frame that
//!   reported it). Frames dropped after the last frame that got into the queue are only
//!   counted once another frame arrives. [`SocketCanBus::rx_drop_reporting`] says whether the
//!   kernel accepted the option. Not in this counter: frames a controller's own RX FIFO lost
//!   (those come as an error frame with `CAN_ERR_CRTL_RX_OVERFLOW`, see
//!   [`error_frame_events`]) and drops before any socket (the netdev backlog).
//!
//! Each frame is read with one `recvmsg(2)` on the socket's fd into a stack `can_frame` and a
//! fixed-size stack control buffer (no allocation on the receive path); the control messages
//! are parsed by [`parse_cmsgs`], a pure function.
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
use std::os::fd::AsRawFd;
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

/// `CAN_MTU`: the size of a classic `struct can_frame`.
const CAN_MTU: usize = core::mem::size_of::<libc::can_frame>();
const _: () = assert!(CAN_MTU == 16);

/// Size of the `recvmsg` control buffer: room for `SCM_TIMESTAMPNS` (a `timespec`) and
/// `SO_RXQ_OVFL` (a `u32`) with headroom for one more message of either size.
const CTRL_LEN: usize = 128;
// SAFETY: CMSG_SPACE is pure arithmetic on its argument.
const _: () = assert!(
    CTRL_LEN
        >= unsafe {
            2 * libc::CMSG_SPACE(core::mem::size_of::<libc::timespec>() as u32)
                + libc::CMSG_SPACE(core::mem::size_of::<u32>() as u32)
        } as usize
);

/// Control buffer aligned for `cmsghdr` (the kernel writes `size_t`-aligned headers).
#[repr(C, align(8))]
struct CtrlBuf([u8; CTRL_LEN]);

/// What the control messages of one received frame carry.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RxCmsgs {
    /// `SCM_TIMESTAMPNS`: the socket-layer arrival time (CLOCK_REALTIME), if present.
    pub timestamp: Option<(i64, i64)>,
    /// `SO_RXQ_OVFL`: the socket's cumulative drop counter when the frame was queued, if
    /// present (the kernel omits it while the counter is 0).
    pub drop_count: Option<u32>,
}

impl RxCmsgs {
    /// The timestamp as a [`SystemTime`] (negative or out-of-range fields clamped, the same
    /// conversion as `socketcan::timestamp::timespec_to_system_time`).
    pub fn system_time(&self) -> Option<SystemTime> {
        self.timestamp.map(|(sec, nsec)| {
            // SAFETY: timespec is plain data; zeroed is a valid value.
            let mut ts: libc::timespec = unsafe { core::mem::zeroed() };
            ts.tv_sec = sec as libc::time_t;
            ts.tv_nsec = nsec as _;
            socketcan::timestamp::timespec_to_system_time(ts)
        })
    }
}

const fn cmsg_align(len: usize) -> usize {
    let a = core::mem::size_of::<usize>();
    (len + a - 1) & !(a - 1)
}

/// Parse the control messages `recvmsg` left in `ctrl` (exactly the `msg_controllen` bytes the
/// kernel reported): `SCM_TIMESTAMPNS` and `SO_RXQ_OVFL` at level `SOL_SOCKET`; any other
/// message is skipped, and a malformed or truncated header ends the walk (what has been parsed
/// so far is kept). Pure and bounds-checked: the same walk as `CMSG_FIRSTHDR`/`CMSG_NXTHDR`.
pub fn parse_cmsgs(ctrl: &[u8]) -> RxCmsgs {
    let hdr = core::mem::size_of::<libc::cmsghdr>();
    let data_off = cmsg_align(hdr);
    let mut out = RxCmsgs::default();
    let mut off = 0usize;
    while off + hdr <= ctrl.len() {
        // SAFETY: `off + hdr <= ctrl.len()`; read_unaligned has no alignment requirement and
        // cmsghdr is plain data.
        let h: libc::cmsghdr =
            unsafe { core::ptr::read_unaligned(ctrl.as_ptr().add(off).cast::<libc::cmsghdr>()) };
        let len = h.cmsg_len as usize;
        if len < data_off || len > ctrl.len() - off {
            break;
        }
        let data = &ctrl[off + data_off..off + len];
        if h.cmsg_level == libc::SOL_SOCKET {
            if h.cmsg_type == libc::SCM_TIMESTAMPNS
                && data.len() >= core::mem::size_of::<libc::timespec>()
            {
                // SAFETY: length checked above; timespec is plain data.
                let ts: libc::timespec =
                    unsafe { core::ptr::read_unaligned(data.as_ptr().cast::<libc::timespec>()) };
                out.timestamp = Some((ts.tv_sec as i64, ts.tv_nsec as i64));
            } else if h.cmsg_type == libc::SO_RXQ_OVFL && data.len() >= 4 {
                out.drop_count = Some(u32::from_ne_bytes([data[0], data[1], data[2], data[3]]));
            }
        }
        off += cmsg_align(len);
    }
    out
}

/// Follows the kernel's cumulative receive-drop counter (`SO_RXQ_OVFL`, a wrapping `u32`,
/// 0 when the socket is opened).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DropCounter {
    last: u32,
}

impl DropCounter {
    /// Frames dropped since the previous report, given this frame's counter (`None`: the
    /// kernel sent no `SO_RXQ_OVFL` message, the counter has not moved from 0). Modulo 2^32,
    /// so a counter that wrapped still gives the right increase.
    pub fn update(&mut self, reported: Option<u32>) -> u32 {
        match reported {
            Some(now) => {
                let delta = now.wrapping_sub(self.last);
                self.last = now;
                delta
            }
            None => 0,
        }
    }
}

/// Our frame as the `socketcan` crate's, for `write_frame` (`None` only for an id or dlc
/// a [`Frame`] cannot hold). Pure and allocation-free: public so that the send path's
/// conversion can be tested (and allocation-counted) without a CAN socket.
pub fn to_socketcan(frame: &Frame) -> Option<CanFrame> {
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

/// What one `struct can_frame` read from the kernel is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FromKernel {
    /// A data or remote frame.
    Frame(Frame),
    /// An error frame: its class bits (flags masked off) and data bytes, for
    /// [`error_frame_events`].
    Error {
        /// `can_id & CAN_ERR_MASK`.
        class_bits: u32,
        /// The error frame's data, zero-padded to 8 bytes.
        data: [u8; 8],
    },
    /// Not a valid classic frame (the kernel never hands one out; skipped).
    Invalid,
}

/// The receive path's conversion of a raw kernel frame, by socketcan's rules:
/// `CAN_ERR_FLAG` -> error, `CAN_RTR_FLAG` -> remote, else data; `CAN_EFF_FLAG` picks
/// the extended id; dlc normalized. Pure and allocation-free: public so that it can be
/// tested (and allocation-counted) without a CAN socket.
pub fn from_kernel(raw: libc::can_frame) -> FromKernel {
    let ours = match CanFrame::from(raw) {
        CanFrame::Data(d) => Frame::new(from_id(d.id()), d.data()),
        CanFrame::Remote(r) => Frame::remote(from_id(r.id()), r.dlc().min(8) as u8),
        CanFrame::Error(ef) => {
            let mut data = [0u8; 8];
            let d = ef.data();
            let n = d.len().min(8);
            data[..n].copy_from_slice(&d[..n]);
            return FromKernel::Error {
                class_bits: ef.error_bits(),
                data,
            };
        }
    };
    ours.map_or(FromKernel::Invalid, FromKernel::Frame)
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
    rx_drop_reporting: bool,
    drops: DropCounter,
    /// The last receive stamp handed out, ns on `clock`: stamps never go backwards.
    last_stamp_ns: u64,
}

impl core::fmt::Debug for SocketCanBus {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("SocketCanBus")
            .field("iface", &self.iface)
            .field("stats", &self.stats)
            .field("kernel_timestamps", &self.kernel_timestamps)
            .field("rx_drop_reporting", &self.rx_drop_reporting)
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
        let rx_drop_reporting = socket
            .set_socket_option_int(libc::SOL_SOCKET, libc::SO_RXQ_OVFL, 1)
            .is_ok();
        Ok(SocketCanBus {
            socket,
            iface: iface.to_string(),
            clock: Arc::new(clock),
            stats: BusStats::default(),
            events: heapless::Deque::new(),
            kernel_timestamps,
            last_stamp_ns: 0,
            rx_drop_reporting,
            drops: DropCounter::default(),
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

    /// True when the kernel accepted `SO_RXQ_OVFL`: receive-queue drops are counted in
    /// [`BusStats::rx_dropped`] and raised as [`BusEvent::RxOverflow`].
    pub fn rx_drop_reporting(&self) -> bool {
        self.rx_drop_reporting
    }

    /// One `recvmsg` of one classic frame, with its control messages; no allocation.
    fn recv_raw(&self) -> io::Result<(libc::can_frame, RxCmsgs)> {
        let mut frame = socketcan::frame::can_frame_default();
        let mut ctrl = CtrlBuf([0u8; CTRL_LEN]);
        let mut iov = libc::iovec {
            iov_base: (&mut frame as *mut libc::can_frame).cast::<libc::c_void>(),
            iov_len: CAN_MTU,
        };
        // SAFETY: msghdr is plain data; all-zero is a valid empty header.
        let mut msg: libc::msghdr = unsafe { core::mem::zeroed() };
        msg.msg_iov = &mut iov;
        msg.msg_iovlen = 1;
        msg.msg_control = ctrl.0.as_mut_ptr().cast::<libc::c_void>();
        msg.msg_controllen = CTRL_LEN as _;
        // SAFETY: iov and control point at live stack buffers of the lengths given.
        let n = unsafe { libc::recvmsg(self.socket.as_raw_fd(), &mut msg, libc::MSG_TRUNC) };
        if n < 0 {
            return Err(io::Error::last_os_error());
        }
        if msg.msg_flags & libc::MSG_CTRUNC != 0 {
            return Err(io::Error::new(
                io::ErrorKind::InvalidData,
                "recvmsg ancillary control buffer overflowed (MSG_CTRUNC)",
            ));
        }
        if n as usize != CAN_MTU {
            return Err(io::Error::from(io::ErrorKind::InvalidData));
        }
        let used = (msg.msg_controllen as usize).min(CTRL_LEN);
        Ok((frame, parse_cmsgs(&ctrl.0[..used])))
    }

    /// Queue an event, dropping the oldest rather than growing.
    fn queue_event(&mut self, ev: BusEvent) {
        if self.events.is_full() {
            self.events.pop_front();
        }
        let _ = self.events.push_back(ev);
    }

    fn stamp(&mut self, kernel: Option<SystemTime>) -> u64 {
        let stamp = match kernel {
            Some(ts) => {
                // The realtime clock is read between two reads of the bus clock, and
                // the age is taken from the midpoint: a preemption between the reads
                // (seen under qemu TCG: 20 ms) then costs half its length, not all of it.
                let before_ns = self.clock.now_ns();
                let real_now = SystemTime::now();
                let after_ns = self.clock.now_ns();
                let age_ns = real_now
                    .duration_since(ts)
                    .map(|d| d.as_nanos().min(u64::MAX as u128) as u64)
                    .unwrap_or(0);
                stamp_on_bus_clock(before_ns, after_ns, age_ns, self.last_stamp_ns)
            }
            None => {
                self.kernel_timestamps = false;
                self.clock.now_ns().max(self.last_stamp_ns)
            }
        };
        self.last_stamp_ns = stamp;
        stamp
    }
}

/// A kernel receive stamp moved onto the bus clock: the frame arrived `age_ns` before
/// the realtime clock was read, which happened between the bus-clock reads `before_ns`
/// and `after_ns`. The midpoint halves the error of a preemption between the reads,
/// the result is never after `after_ns`, and never before `last_ns` (the previous
/// frame's stamp): frames leave one socket queue in arrival order, so what is left of
/// the conversion error, or a step of the realtime clock, must not reorder them.
pub fn stamp_on_bus_clock(before_ns: u64, after_ns: u64, age_ns: u64, last_ns: u64) -> u64 {
    let mid_ns = before_ns + after_ns.saturating_sub(before_ns) / 2;
    mid_ns.saturating_sub(age_ns).min(after_ns).max(last_ns)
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
            let (raw, cmsgs) = match self.recv_raw() {
                Ok(v) => v,
                Err(e) if e.kind() == io::ErrorKind::WouldBlock => return Ok(None),
                Err(e) if e.kind() == io::ErrorKind::Interrupted => continue,
                Err(e) => return Err(io_err(&self.iface, e)),
            };
            let dropped = self.drops.update(cmsgs.drop_count);
            if dropped > 0 {
                self.stats.rx_dropped += u64::from(dropped);
                self.queue_event(BusEvent::RxOverflow);
            }
            let timestamp_ns = self.stamp(cmsgs.system_time());
            match from_kernel(raw) {
                FromKernel::Frame(frame) => {
                    self.stats.rx_frames += 1;
                    return Ok(Some(Rx::Frame(Received {
                        frame,
                        timestamp_ns,
                    })));
                }
                FromKernel::Error { class_bits, data } => {
                    for ev in error_frame_events(class_bits, &data) {
                        // Bounded: drop the oldest rather than grow.
                        self.queue_event(ev);
                    }
                    match self.events.pop_front() {
                        Some(ev) => {
                            self.stats.events += 1;
                            return Ok(Some(Rx::Event(ev)));
                        }
                        None => continue,
                    }
                }
                // The kernel never hands out an invalid classic frame; skip defensively.
                FromKernel::Invalid => continue,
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

    /// Found by the VM test: under qemu TCG a 20 ms preemption between the bus-clock
    /// read and the realtime read made one frame's stamp older than its predecessor's.
    #[test]
    fn receive_stamps_use_the_midpoint_and_never_go_backwards() {
        // quiet: both reads at 1000, frame 100 ns old
        assert_eq!(stamp_on_bus_clock(1_000, 1_000, 100, 0), 900);
        // a 20 ms preemption between the reads costs half of it, not all of it
        assert_eq!(stamp_on_bus_clock(1_000, 20_001_000, 100, 0), 10_000_900);
        // the previous frame's stamp is a floor; the later bus-clock read a ceiling
        assert_eq!(
            stamp_on_bus_clock(1_000, 20_001_000, 15_000_000, 9_000_000),
            9_000_000
        );
        assert_eq!(stamp_on_bus_clock(1_000, 1_000, 0, 0), 1_000);
        // a realtime clock stepped back (negative age reads as 0): never past `after`
        assert_eq!(stamp_on_bus_clock(5, 7, 0, 0), 6);
        // an age larger than the clock (realtime stepped forward): floor at 0 / last
        assert_eq!(stamp_on_bus_clock(5, 7, u64::MAX, 3), 3);
    }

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
    /// Append one control message the way the kernel lays it out (header, aligned data,
    /// padding to the next aligned header).
    fn push_cmsg(buf: &mut Vec<u8>, level: i32, typ: i32, data: &[u8]) {
        let start = buf.len();
        let hdr = core::mem::size_of::<libc::cmsghdr>();
        // SAFETY: CMSG_LEN and CMSG_SPACE are arithmetic on their argument; no memory is touched.
        let len = unsafe { libc::CMSG_LEN(data.len() as u32) } as usize;
        // SAFETY: as CMSG_LEN.
        let space = unsafe { libc::CMSG_SPACE(data.len() as u32) } as usize;
        buf.resize(start + space, 0);
        let h = &mut buf[start..start + hdr];
        let lo = core::mem::offset_of!(libc::cmsghdr, cmsg_len);
        let lv = core::mem::offset_of!(libc::cmsghdr, cmsg_level);
        let ty = core::mem::offset_of!(libc::cmsghdr, cmsg_type);
        let len_bytes = len.to_ne_bytes();
        // SAFETY: cmsghdr is plain old data; all-zero is a valid value (only its field's size is read).
        let n = core::mem::size_of_val(&unsafe { core::mem::zeroed::<libc::cmsghdr>() }.cmsg_len);
        h[lo..lo + n].copy_from_slice(&len_bytes[..n]);
        h[lv..lv + 4].copy_from_slice(&level.to_ne_bytes());
        h[ty..ty + 4].copy_from_slice(&typ.to_ne_bytes());
        let d = start + len - data.len();
        buf[d..d + data.len()].copy_from_slice(data);
    }

    fn timespec_bytes(sec: i64, nsec: i64) -> Vec<u8> {
        // SAFETY: timespec is plain old data; all-zero is a valid value.
        let mut ts: libc::timespec = unsafe { core::mem::zeroed() };
        ts.tv_sec = sec as libc::time_t;
        ts.tv_nsec = nsec as _;
        let p = (&ts as *const libc::timespec).cast::<u8>();
        // SAFETY: `p` points at `ts`, alive and initialized for this whole expression, and the length is its size.
        unsafe { core::slice::from_raw_parts(p, core::mem::size_of::<libc::timespec>()) }.to_vec()
    }

    #[test]
    fn control_buffer_with_timestamp_and_drop_counter_parses() {
        let mut buf = Vec::new();
        push_cmsg(
            &mut buf,
            libc::SOL_SOCKET,
            libc::SCM_TIMESTAMPNS,
            &timespec_bytes(1_765_000_000, 123_456_789),
        );
        push_cmsg(
            &mut buf,
            libc::SOL_SOCKET,
            libc::SO_RXQ_OVFL,
            &4722u32.to_ne_bytes(),
        );
        assert!(buf.len() <= CTRL_LEN, "{} bytes", buf.len());
        let c = parse_cmsgs(&buf);
        assert_eq!(c.timestamp, Some((1_765_000_000, 123_456_789)));
        assert_eq!(c.drop_count, Some(4722));
        let t = c.system_time().unwrap();
        assert_eq!(
            t.duration_since(SystemTime::UNIX_EPOCH).unwrap(),
            std::time::Duration::new(1_765_000_000, 123_456_789)
        );
        // Order does not matter; in the buffer `CtrlBuf` gives, alignment is preserved.
        let mut rev = Vec::new();
        push_cmsg(
            &mut rev,
            libc::SOL_SOCKET,
            libc::SO_RXQ_OVFL,
            &7u32.to_ne_bytes(),
        );
        push_cmsg(
            &mut rev,
            libc::SOL_SOCKET,
            libc::SCM_TIMESTAMPNS,
            &timespec_bytes(5, 6),
        );
        let mut aligned = CtrlBuf([0u8; CTRL_LEN]);
        aligned.0[..rev.len()].copy_from_slice(&rev);
        let c = parse_cmsgs(&aligned.0[..rev.len()]);
        assert_eq!(c.timestamp, Some((5, 6)));
        assert_eq!(c.drop_count, Some(7));
    }

    #[test]
    fn control_buffer_edge_cases() {
        // Nothing: no stamp, counter not reported (the kernel omits it while it is 0).
        assert_eq!(parse_cmsgs(&[]), RxCmsgs::default());
        // Only a timestamp.
        let mut buf = Vec::new();
        push_cmsg(
            &mut buf,
            libc::SOL_SOCKET,
            libc::SCM_TIMESTAMPNS,
            &timespec_bytes(1, 2),
        );
        assert_eq!(
            parse_cmsgs(&buf),
            RxCmsgs {
                timestamp: Some((1, 2)),
                drop_count: None
            }
        );
        // Unknown messages and other levels are skipped.
        let mut buf = Vec::new();
        push_cmsg(&mut buf, libc::SOL_SOCKET, 9999, &[1, 2, 3]);
        push_cmsg(
            &mut buf,
            libc::SOL_CAN_RAW,
            libc::SO_RXQ_OVFL,
            &1u32.to_ne_bytes(),
        );
        push_cmsg(
            &mut buf,
            libc::SOL_SOCKET,
            libc::SO_RXQ_OVFL,
            &3u32.to_ne_bytes(),
        );
        assert_eq!(parse_cmsgs(&buf).drop_count, Some(3));
        // A truncated buffer (header claims more than there is) stops the walk cleanly.
        let mut buf = Vec::new();
        push_cmsg(
            &mut buf,
            libc::SOL_SOCKET,
            libc::SO_RXQ_OVFL,
            &3u32.to_ne_bytes(),
        );
        push_cmsg(
            &mut buf,
            libc::SOL_SOCKET,
            libc::SCM_TIMESTAMPNS,
            &timespec_bytes(1, 2),
        );
        let cut = buf.len() - 8;
        let c = parse_cmsgs(&buf[..cut]);
        assert_eq!(c.drop_count, Some(3));
        assert_eq!(c.timestamp, None);
        // A zero-length header (malformed) does not loop.
        let zeros = [0u8; 64];
        assert_eq!(parse_cmsgs(&zeros), RxCmsgs::default());
        // A payload too short for its type is ignored.
        let mut buf = Vec::new();
        push_cmsg(&mut buf, libc::SOL_SOCKET, libc::SO_RXQ_OVFL, &[1, 2]);
        assert_eq!(parse_cmsgs(&buf).drop_count, None);
    }

    #[test]
    fn drop_counter_delta_including_wrap_around() {
        let mut d = DropCounter::default();
        assert_eq!(d.update(None), 0, "no message: counter still 0");
        assert_eq!(d.update(Some(4722)), 4722);
        assert_eq!(d.update(Some(4722)), 0, "same counter on the next frames");
        assert_eq!(d.update(None), 0);
        assert_eq!(d.update(Some(4730)), 8);
        let mut d = DropCounter { last: u32::MAX - 2 };
        assert_eq!(d.update(Some(4)), 7, "wrapped: MAX-2 -> 4 is 7 drops");
        assert_eq!(d.update(Some(4)), 0);
    }

    #[test]
    fn raw_frames_keep_flags_through_socketcan_conversion() {
        let raw = |id: u32, dlc: u8| {
            let mut f = socketcan::frame::can_frame_default();
            f.can_id = id;
            f.can_dlc = dlc;
            f.data = [1, 2, 3, 4, 5, 6, 7, 8];
            CanFrame::from(f)
        };
        match raw(0x123, 3) {
            CanFrame::Data(d) => {
                assert_eq!(from_id(d.id()), CanId::Standard(0x123));
                assert_eq!(d.data(), &[1, 2, 3]);
            }
            other => panic!("{other:?}"),
        }
        match raw(libc::CAN_EFF_FLAG | 0x1A5C_0006, 8) {
            CanFrame::Data(d) => assert_eq!(from_id(d.id()), CanId::Extended(0x1A5C_0006)),
            other => panic!("{other:?}"),
        }
        match raw(libc::CAN_RTR_FLAG | 0x029, 8) {
            CanFrame::Remote(r) => {
                assert_eq!(from_id(r.id()), CanId::Standard(0x029));
                assert_eq!(r.dlc(), 8);
            }
            other => panic!("{other:?}"),
        }
        match raw(libc::CAN_ERR_FLAG | err_class::BUSOFF, 8) {
            CanFrame::Error(e) => assert_eq!(e.error_bits(), err_class::BUSOFF),
            other => panic!("{other:?}"),
        }
    }
}
