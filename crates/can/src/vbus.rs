//! The in-process virtual CAN bus, with Linux `vcan` semantics.
//!
//! A CAN bus is a broadcast medium: every node sees every frame another node puts on the
//! wire, and a node does not see its own frames (on SocketCAN a socket receives its own
//! frames only with `CAN_RAW_RECV_OWN_MSGS`, off by default). [`VirtualBus`] reproduces that
//! in one process so the plant (the virtual ODrive) and the control loop can talk through the
//! same [`CanBus`] trait they use on a real interface, in different threads.
//!
//! - [`VirtualBus::endpoint`] makes a node. A frame sent by one endpoint is delivered to every
//!   *other* endpoint (and to the sender too if [`VbusConfig::recv_own_msgs`] is set).
//! - [`VirtualBus::tap`] makes a monitor that receives every frame, including those of all
//!   nodes (a `candump` on the bus). It may also send.
//! - Each endpoint has a bounded receive queue ([`VbusConfig::rx_queue_len`]). When it is
//!   full the frame is dropped for that endpoint and counted in its
//!   [`BusStats::rx_dropped`]; the sender is never blocked (as a kernel socket buffer).
//! - Optional bitrate model ([`VbusConfig::bitrate_bps`]): frames are serialized on one
//!   shared bus timeline. A frame starts when the bus is free, occupies it for its bit time
//!   ([`frame_bits`]), and becomes visible to receivers only once the clock has passed its end
//!   of frame. With a [`SimClock`](crate::clock::SimClock) a test sees delayed frames appear
//!   exactly when it advances time past their delivery. If the backlog exceeds
//!   [`VbusConfig::max_tx_backlog_ns`] a send is refused with [`BusError::TxQueueFull`] (the
//!   analogue of ENOBUFS on a saturated SocketCAN interface). Bus load is reported by
//!   [`VirtualBus::load`]. Frames are put on the timeline in the order they are sent, not
//!   re-ordered by identifier priority as arbitration would when several nodes have a frame
//!   pending at the same instant: the model gets the bus occupancy and delays right, not the
//!   order of simultaneous contenders.
//! - Timestamps come from the [`Clock`] given at construction; a received frame's
//!   `timestamp_ns` is its delivery (end-of-frame) time.
//! - Fault injection: [`VirtualBus::inject_event`] delivers a [`BusEvent`] to every endpoint;
//!   `BusOff` also makes every `try_send` fail with [`BusError::BusOff`] until `Restarted` is
//!   injected. [`VirtualBus::inject_event_to`] targets one endpoint by name.
//!
//! Hot path: `try_send` takes one mutex (the bus timeline, which also serializes delivery
//! so every receiver sees frames in the same order, as on a wire) and pushes into bounded
//! crossbeam array channels; `try_recv` is lock-free. Neither allocates.
//!
//! Blocking receive ([`VbusEndpoint::recv_timeout`]) spins, then parks. It first polls its
//! queue for [`VbusConfig::rx_spin_ns`] (a frame due within that window is seen within
//! ~100 ns, with no system call and no scheduler in the way); then it parks on a futex word
//! of its own, and a sender that finds the word marked parked wakes it with one
//! `FUTEX_WAKE`. A sender never makes a system call for a receiver that is not parked.
//! Measured in `benches/vbus_latency.rs` (before: crossbeam's own blocking receive).

use crate::bus::{BusError, BusEvent, BusStats, CanBus, Received, Rx};
use crate::clock::Clock;
use crate::frame::Frame;
use crossbeam_channel::{bounded, Receiver, Sender, TrySendError};
use std::sync::atomic::{fence, AtomicBool, AtomicU32, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

/// How the bitrate model counts a frame's bits.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum BitStuffing {
    /// Worst-case stuff bits (one per 4 bits after the first of the stuffed region): the
    /// conservative figure used for schedulability analysis. Default.
    #[default]
    WorstCase,
    /// No stuff bits (nominal frame length): a lower bound.
    None,
}

/// Virtual bus configuration.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct VbusConfig {
    /// Receive queue capacity of each endpoint, frames. Default 1024 (on the order of a
    /// SocketCAN socket's default receive buffer for classic frames).
    pub rx_queue_len: usize,
    /// Deliver a node's frames back to itself too (`CAN_RAW_RECV_OWN_MSGS`). Default off.
    pub recv_own_msgs: bool,
    /// Bitrate model: `Some(1_000_000)` for a 1 Mbit/s bus; `None` (default) delivers at once.
    pub bitrate_bps: Option<u32>,
    /// Bit counting of the bitrate model.
    pub stuffing: BitStuffing,
    /// With the bitrate model: refuse a send when the bus is booked more than this far ahead
    /// of now, ns. Default 10 ms (~75 frames at 1 Mbit/s, about a kernel txqueuelen of 10
    /// plus the controller's mailboxes, generously).
    pub max_tx_backlog_ns: u64,
    /// Window over which [`VirtualBus::load`] reports the recent bus load, ns. Default 100 ms.
    pub load_window_ns: u64,
    /// How long [`VbusEndpoint::recv_timeout`] polls its queue before it parks the thread,
    /// ns (wall time, whatever the bus clock). Default 50 us: the wake-up of a parked
    /// thread on this project's VM costs 20-80 us at p99 under SCHED_FIFO (a halted vCPU
    /// has to be re-entered), so a frame due within 50 us is cheaper caught by polling;
    /// longer spins burn a core of a two-core machine for nothing. 0 parks at once.
    pub rx_spin_ns: u64,
}

impl Default for VbusConfig {
    fn default() -> VbusConfig {
        VbusConfig {
            rx_queue_len: 1024,
            recv_own_msgs: false,
            bitrate_bps: None,
            stuffing: BitStuffing::WorstCase,
            max_tx_backlog_ns: 10_000_000,
            load_window_ns: 100_000_000,
            rx_spin_ns: 50_000,
        }
    }
}

/// A [`VbusConfig`] field out of range.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum VbusConfigError {
    /// `rx_queue_len` must be at least 1.
    #[error("vbus rx_queue_len must be >= 1 (got 0)")]
    ZeroQueue,
    /// `bitrate_bps` must be within 1 kbit/s ..= 1 Mbit/s (classic CAN).
    #[error("vbus bitrate_bps {0} outside 1000..=1000000 (classic CAN)")]
    Bitrate(u32),
    /// `load_window_ns` must be non-zero.
    #[error("vbus load_window_ns must be > 0")]
    ZeroWindow,
}

impl VbusConfig {
    /// Check every field; [`VirtualBus::try_new`] calls this.
    pub fn validate(&self) -> Result<(), VbusConfigError> {
        if self.rx_queue_len == 0 {
            return Err(VbusConfigError::ZeroQueue);
        }
        if let Some(b) = self.bitrate_bps {
            if !(1_000..=1_000_000).contains(&b) {
                return Err(VbusConfigError::Bitrate(b));
            }
        }
        if self.load_window_ns == 0 {
            return Err(VbusConfigError::ZeroWindow);
        }
        Ok(())
    }

    /// Default configuration with a bitrate model at `bitrate_bps`.
    pub fn with_bitrate(bitrate_bps: u32) -> VbusConfig {
        VbusConfig {
            bitrate_bps: Some(bitrate_bps),
            ..VbusConfig::default()
        }
    }
}

/// Bits a classic CAN frame occupies on the wire, including the 3-bit interframe space.
///
/// Standard data frame: SOF 1 + id 11 + RTR 1 + IDE 1 + r0 1 + DLC 4 + data 8n + CRC 15 +
/// CRC delimiter 1 + ACK 2 + EOF 7 + IFS 3 = 47 + 8n. Extended: + SRR 1 + id 18 + r1 1 =
/// 67 + 8n. A remote frame has no data field. Worst-case stuffing adds
/// `floor((g + 8n - 1) / 4)` bits where g (SOF..CRC, the stuffed region) is 34 standard / 54
/// extended. Standard 8-byte frame: 111 nominal, 135 worst case; extended: 131 / 160.
pub fn frame_bits(frame: &Frame, stuffing: BitStuffing) -> u32 {
    let data_bits = if frame.is_remote() {
        0
    } else {
        8 * frame.data().len() as u32
    };
    let (fixed, stuffed_region) = if frame.id().is_extended() {
        (67, 54)
    } else {
        (47, 34)
    };
    let stuff = match stuffing {
        BitStuffing::WorstCase => (stuffed_region + data_bits - 1) / 4,
        BitStuffing::None => 0,
    };
    fixed + data_bits + stuff
}

/// Bus load figures.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct BusLoad {
    /// Busy fraction of the last complete load window, percent (0 without a bitrate model).
    pub recent_percent: f64,
    /// Busy fraction since the bus was created, percent.
    pub total_percent: f64,
    /// Total bus-busy time, ns.
    pub busy_ns: u64,
    /// Frames put on the bus.
    pub frames: u64,
}

enum Item {
    Frame { frame: Frame, deliver_at_ns: u64 },
    Event(BusEvent),
}

#[derive(Default)]
struct Counters {
    tx_frames: AtomicU64,
    rx_frames: AtomicU64,
    tx_queue_full: AtomicU64,
    rx_dropped: AtomicU64,
    events: AtomicU64,
}

/// A receiver's park/wake word (a Linux futex). [`Parker::IDLE`] while the receiver runs,
/// [`Parker::PARKED`] from just before it sleeps until a sender or its timeout wakes it.
#[derive(Default)]
struct Parker {
    word: AtomicU32,
}

impl Parker {
    const IDLE: u32 = 0;
    const PARKED: u32 = 1;

    /// Sender side, after the item is in the queue: wake the receiver if it is parked.
    /// The SeqCst fence pairs with the one in [`Parker::park`]: either the receiver sees
    /// the item before it sleeps, or this load sees PARKED (no lost wake-up).
    fn notify(&self) {
        fence(Ordering::SeqCst);
        if self.word.load(Ordering::Relaxed) == Parker::PARKED
            && self.word.swap(Parker::IDLE, Ordering::SeqCst) == Parker::PARKED
        {
            futex_wake(&self.word);
        }
    }

    /// Receiver side: sleep until notified or `timeout`, unless `ready()` already holds
    /// once the word is marked parked.
    fn park(&self, timeout: Duration, ready: impl Fn() -> bool) {
        self.word.store(Parker::PARKED, Ordering::SeqCst);
        fence(Ordering::SeqCst);
        if !ready() {
            futex_wait(&self.word, Parker::PARKED, timeout);
        }
        self.word.store(Parker::IDLE, Ordering::SeqCst);
    }
}

/// Sleep while `*word == expected`, at most `timeout` (spurious returns are fine: callers
/// re-check their condition).
fn futex_wait(word: &AtomicU32, expected: u32, timeout: Duration) {
    let ts = libc::timespec {
        tv_sec: timeout.as_secs().min(i32::MAX as u64) as libc::time_t,
        tv_nsec: timeout.subsec_nanos() as libc::c_long,
    };
    // SAFETY: FUTEX_WAIT reads the aligned u32 behind `word` (alive for the call) and a
    // valid relative timespec; no other pointer is used.
    unsafe {
        libc::syscall(
            libc::SYS_futex,
            word.as_ptr(),
            libc::FUTEX_WAIT | libc::FUTEX_PRIVATE_FLAG,
            expected,
            &ts as *const libc::timespec,
        );
    }
}

/// Wake one thread sleeping on `word`.
fn futex_wake(word: &AtomicU32) {
    // SAFETY: FUTEX_WAKE only uses the address of `word` as a key.
    unsafe {
        libc::syscall(
            libc::SYS_futex,
            word.as_ptr(),
            libc::FUTEX_WAKE | libc::FUTEX_PRIVATE_FLAG,
            1i32,
        );
    }
}

struct Slot {
    id: u64,
    name: &'static str,
    tap: bool,
    tx: Sender<Item>,
    counters: Arc<Counters>,
    parker: Arc<Parker>,
}

struct State {
    slots: Vec<Slot>,
    next_id: u64,
    /// End of the last booked frame on the bus timeline, ns.
    busy_until_ns: u64,
    busy_total_ns: u64,
    frames: u64,
    window_start_ns: u64,
    window_busy_ns: u64,
    last_window_percent: f64,
}

struct Shared {
    config: VbusConfig,
    clock: Arc<dyn Clock>,
    created_ns: u64,
    bus_off: AtomicBool,
    state: Mutex<State>,
}

impl Shared {
    fn lock(&self) -> MutexGuard<'_, State> {
        // A panic while holding the lock cannot leave State inconsistent in a way that matters
        // for a test bus (counters only); keep going rather than poisoning every node.
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }
}

/// The in-process bus. Cheap to clone (a handle); endpoints keep it alive.
#[derive(Clone)]
pub struct VirtualBus {
    shared: Arc<Shared>,
}

impl core::fmt::Debug for VirtualBus {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("VirtualBus")
            .field("config", &self.shared.config)
            .finish_non_exhaustive()
    }
}

impl VirtualBus {
    /// Like [`VirtualBus::new`], refusing an invalid configuration with a typed error.
    pub fn try_new<C: Clock + 'static>(
        config: VbusConfig,
        clock: C,
    ) -> Result<VirtualBus, VbusConfigError> {
        config.validate()?;
        Ok(VirtualBus::new(config, clock))
    }

    /// A bus with `config`, reading time from `clock` (a [`MonotonicClock`](crate::MonotonicClock)
    /// for real time, a [`SimClock`](crate::SimClock) for simulated time). Never fails: a zero
    /// queue length is taken as 1 and a zero bitrate as 1 bit/s; use [`VirtualBus::try_new`]
    /// where the configuration comes from a user.
    pub fn new<C: Clock + 'static>(config: VbusConfig, clock: C) -> VirtualBus {
        let clock: Arc<dyn Clock> = Arc::new(clock);
        let now = clock.now_ns();
        VirtualBus {
            shared: Arc::new(Shared {
                config,
                clock,
                created_ns: now,
                bus_off: AtomicBool::new(false),
                state: Mutex::new(State {
                    slots: Vec::new(),
                    next_id: 0,
                    busy_until_ns: now,
                    busy_total_ns: 0,
                    frames: 0,
                    window_start_ns: now,
                    window_busy_ns: 0,
                    last_window_percent: 0.0,
                }),
            }),
        }
    }

    /// The configuration.
    pub fn config(&self) -> &VbusConfig {
        &self.shared.config
    }

    /// A new node on the bus. `name` identifies it for [`VirtualBus::inject_event_to`] and in
    /// debug output.
    pub fn endpoint(&self, name: &'static str) -> VbusEndpoint {
        self.attach(name, false)
    }

    /// A monitor that receives every frame on the bus, including each sender's own.
    pub fn tap(&self, name: &'static str) -> VbusEndpoint {
        self.attach(name, true)
    }

    fn attach(&self, name: &'static str, tap: bool) -> VbusEndpoint {
        let cap = self.shared.config.rx_queue_len.max(1);
        let (tx, rx) = bounded(cap);
        let counters = Arc::new(Counters::default());
        let parker = Arc::new(Parker::default());
        let mut st = self.shared.lock();
        let id = st.next_id;
        st.next_id += 1;
        st.slots.push(Slot {
            id,
            name,
            tap,
            tx,
            counters: counters.clone(),
            parker: parker.clone(),
        });
        drop(st);
        VbusEndpoint {
            shared: self.shared.clone(),
            id,
            name,
            rx,
            pending: None,
            counters,
            parker,
        }
    }

    /// Deliver `event` to every endpoint. `BusOff` latches the bus off (sends fail with
    /// [`BusError::BusOff`]) until `Restarted` is injected.
    pub fn inject_event(&self, event: BusEvent) {
        self.apply_event_state(event);
        let st = self.shared.lock();
        for s in &st.slots {
            push_event(s, event);
        }
    }

    /// Deliver `event` to the endpoint(s) named `name` only. Returns how many received it.
    /// (Bus-off still applies to the whole bus: the virtual bus has one controller state.)
    pub fn inject_event_to(&self, name: &str, event: BusEvent) -> usize {
        self.apply_event_state(event);
        let st = self.shared.lock();
        let mut n = 0;
        for s in st.slots.iter().filter(|s| s.name == name) {
            push_event(s, event);
            n += 1;
        }
        n
    }

    fn apply_event_state(&self, event: BusEvent) {
        match event {
            BusEvent::BusOff => self.shared.bus_off.store(true, Ordering::SeqCst),
            BusEvent::Restarted => self.shared.bus_off.store(false, Ordering::SeqCst),
            _ => {}
        }
    }

    /// True while an injected bus-off is in force.
    pub fn is_bus_off(&self) -> bool {
        self.shared.bus_off.load(Ordering::SeqCst)
    }

    /// Bus load figures (meaningful with a bitrate model).
    pub fn load(&self) -> BusLoad {
        let now = self.shared.clock.now_ns();
        let mut st = self.shared.lock();
        roll_window(&mut st, now, self.shared.config.load_window_ns);
        let elapsed = now.saturating_sub(self.shared.created_ns).max(1);
        BusLoad {
            recent_percent: st.last_window_percent,
            total_percent: 100.0 * st.busy_total_ns.min(elapsed) as f64 / elapsed as f64,
            busy_ns: st.busy_total_ns,
            frames: st.frames,
        }
    }

    /// Number of attached endpoints (taps included).
    pub fn endpoint_count(&self) -> usize {
        self.shared.lock().slots.len()
    }
}

fn push_event(s: &Slot, event: BusEvent) {
    match s.tx.try_send(Item::Event(event)) {
        Ok(()) => s.parker.notify(),
        Err(_) => {
            s.counters.rx_dropped.fetch_add(1, Ordering::Relaxed);
        }
    }
}

fn roll_window(st: &mut State, now: u64, window_ns: u64) {
    let window_ns = window_ns.max(1);
    if now.saturating_sub(st.window_start_ns) >= window_ns {
        let span = now - st.window_start_ns;
        st.last_window_percent = 100.0 * (st.window_busy_ns.min(span) as f64) / span as f64;
        st.window_start_ns = now;
        st.window_busy_ns = 0;
    }
}

/// One node on a [`VirtualBus`]. Implements [`CanBus`]; `Send`, so it can move to the thread
/// that uses it.
pub struct VbusEndpoint {
    shared: Arc<Shared>,
    id: u64,
    name: &'static str,
    rx: Receiver<Item>,
    /// A frame taken from the queue whose delivery time has not come yet (bitrate model).
    pending: Option<Item>,
    counters: Arc<Counters>,
    parker: Arc<Parker>,
}

impl core::fmt::Debug for VbusEndpoint {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("VbusEndpoint")
            .field("name", &self.name)
            .field("stats", &self.stats())
            .finish_non_exhaustive()
    }
}

impl VbusEndpoint {
    /// The name given at creation.
    pub fn name(&self) -> &'static str {
        self.name
    }

    /// Like [`CanBus::try_recv`] but, when nothing is queued, block the thread up to
    /// `timeout` for the next item (a plant or capture thread that would otherwise spin):
    /// poll for [`VbusConfig::rx_spin_ns`], then park until a sender wakes it (module docs).
    /// Not for the real-time loop, which must never block on the bus. With the bitrate model,
    /// a frame that is queued but not yet due is not waited for: the call returns `Ok(None)`
    /// and the caller waits on its clock.
    pub fn recv_timeout(&mut self, timeout: Duration) -> Result<Option<Rx>, BusError> {
        if let Some(rx) = self.try_recv()? {
            return Ok(Some(rx));
        }
        if self.pending.is_some() {
            return Ok(None);
        }
        let start = Instant::now();
        let spin = Duration::from_nanos(self.shared.config.rx_spin_ns).min(timeout);
        while self.rx.is_empty() && start.elapsed() < spin {
            std::hint::spin_loop();
        }
        loop {
            if !self.rx.is_empty() {
                return self.try_recv();
            }
            let left = timeout.saturating_sub(start.elapsed());
            if left.is_zero() {
                return Ok(None);
            }
            let rx = &self.rx;
            self.parker.park(left, || !rx.is_empty());
        }
    }
}

impl CanBus for VbusEndpoint {
    fn try_send(&mut self, frame: &Frame) -> Result<(), BusError> {
        let sh = &*self.shared;
        if sh.bus_off.load(Ordering::SeqCst) {
            return Err(BusError::BusOff);
        }
        let now = sh.clock.now_ns();
        let mut st = sh.lock();
        let deliver_at_ns = match sh.config.bitrate_bps {
            None => now,
            Some(bps) => {
                if st.busy_until_ns.saturating_sub(now) > sh.config.max_tx_backlog_ns {
                    drop(st);
                    self.counters.tx_queue_full.fetch_add(1, Ordering::Relaxed);
                    return Err(BusError::TxQueueFull);
                }
                let bits = frame_bits(frame, sh.config.stuffing) as u64;
                let dur_ns = (bits * 1_000_000_000).div_ceil(bps.max(1) as u64);
                let start = st.busy_until_ns.max(now);
                st.busy_until_ns = start + dur_ns;
                roll_window(&mut st, now, sh.config.load_window_ns);
                st.busy_total_ns += dur_ns;
                st.window_busy_ns += dur_ns;
                start + dur_ns
            }
        };
        st.frames += 1;
        for s in &st.slots {
            if s.id == self.id && !(s.tap || sh.config.recv_own_msgs) {
                continue;
            }
            match s.tx.try_send(Item::Frame {
                frame: *frame,
                deliver_at_ns,
            }) {
                Ok(()) => s.parker.notify(),
                Err(TrySendError::Full(_)) | Err(TrySendError::Disconnected(_)) => {
                    s.counters.rx_dropped.fetch_add(1, Ordering::Relaxed);
                }
            }
        }
        drop(st);
        self.counters.tx_frames.fetch_add(1, Ordering::Relaxed);
        Ok(())
    }

    fn try_recv(&mut self) -> Result<Option<Rx>, BusError> {
        let item = match self.pending.take() {
            Some(i) => i,
            None => match self.rx.try_recv() {
                Ok(i) => i,
                // The sender side lives in the shared slot list for as long as we exist, so
                // Disconnected cannot happen; treat both as "nothing waiting".
                Err(_) => return Ok(None),
            },
        };
        match item {
            Item::Event(e) => {
                self.counters.events.fetch_add(1, Ordering::Relaxed);
                Ok(Some(Rx::Event(e)))
            }
            Item::Frame {
                frame,
                deliver_at_ns,
            } => {
                if self.shared.config.bitrate_bps.is_some()
                    && self.shared.clock.now_ns() < deliver_at_ns
                {
                    self.pending = Some(Item::Frame {
                        frame,
                        deliver_at_ns,
                    });
                    return Ok(None);
                }
                self.counters.rx_frames.fetch_add(1, Ordering::Relaxed);
                Ok(Some(Rx::Frame(Received {
                    frame,
                    timestamp_ns: deliver_at_ns,
                })))
            }
        }
    }

    fn stats(&self) -> BusStats {
        let c = &self.counters;
        BusStats {
            tx_frames: c.tx_frames.load(Ordering::Relaxed),
            rx_frames: c.rx_frames.load(Ordering::Relaxed),
            tx_queue_full: c.tx_queue_full.load(Ordering::Relaxed),
            rx_dropped: c.rx_dropped.load(Ordering::Relaxed),
            events: c.events.load(Ordering::Relaxed),
        }
    }
}

impl Drop for VbusEndpoint {
    fn drop(&mut self) {
        let id = self.id;
        self.shared.lock().slots.retain(|s| s.id != id);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::clock::SimClock;
    use crate::frame::CanId;

    fn f(id: u16, data: &[u8]) -> Frame {
        Frame::new(CanId::Standard(id), data).unwrap()
    }

    fn recv_frame(ep: &mut VbusEndpoint) -> Option<Received> {
        match ep.try_recv().unwrap() {
            Some(Rx::Frame(r)) => Some(r),
            Some(Rx::Event(e)) => panic!("unexpected event {e:?}"),
            None => None,
        }
    }

    #[test]
    fn other_nodes_see_a_frame_the_sender_does_not() {
        let bus = VirtualBus::new(VbusConfig::default(), SimClock::new());
        let mut a = bus.endpoint("a");
        let mut b = bus.endpoint("b");
        let mut c = bus.endpoint("c");
        a.try_send(&f(0x10, &[1, 2])).unwrap();
        assert_eq!(recv_frame(&mut b).unwrap().frame, f(0x10, &[1, 2]));
        assert_eq!(recv_frame(&mut c).unwrap().frame, f(0x10, &[1, 2]));
        assert!(recv_frame(&mut a).is_none());
        assert_eq!(a.stats().tx_frames, 1);
        assert_eq!(b.stats().rx_frames, 1);
    }

    #[test]
    fn recv_own_msgs_and_tap() {
        let cfg = VbusConfig {
            recv_own_msgs: true,
            ..VbusConfig::default()
        };
        let bus = VirtualBus::new(cfg, SimClock::new());
        let mut a = bus.endpoint("a");
        a.try_send(&f(1, &[])).unwrap();
        assert!(recv_frame(&mut a).is_some());

        let bus = VirtualBus::new(VbusConfig::default(), SimClock::new());
        let mut a = bus.endpoint("a");
        let mut b = bus.endpoint("b");
        let mut tap = bus.tap("tap");
        a.try_send(&f(1, &[])).unwrap();
        b.try_send(&f(2, &[])).unwrap();
        assert_eq!(recv_frame(&mut tap).unwrap().frame.id(), CanId::Standard(1));
        assert_eq!(recv_frame(&mut tap).unwrap().frame.id(), CanId::Standard(2));
        assert!(recv_frame(&mut tap).is_none());
    }

    #[test]
    fn full_queue_drops_and_counts_without_blocking_sender() {
        let cfg = VbusConfig {
            rx_queue_len: 4,
            ..VbusConfig::default()
        };
        let bus = VirtualBus::new(cfg, SimClock::new());
        let mut a = bus.endpoint("a");
        let mut b = bus.endpoint("b");
        for i in 0..10u16 {
            a.try_send(&f(i, &[])).unwrap();
        }
        assert_eq!(b.stats().rx_dropped, 6);
        let mut n = 0;
        while recv_frame(&mut b).is_some() {
            n += 1;
        }
        assert_eq!(n, 4);
    }

    #[test]
    fn config_is_validated_with_typed_errors() {
        assert!(VbusConfig::default().validate().is_ok());
        assert!(VbusConfig::with_bitrate(500_000).validate().is_ok());
        let z = VbusConfig {
            rx_queue_len: 0,
            ..VbusConfig::default()
        };
        assert_eq!(z.validate(), Err(VbusConfigError::ZeroQueue));
        assert_eq!(
            VirtualBus::try_new(VbusConfig::with_bitrate(0), SimClock::new()).err(),
            Some(VbusConfigError::Bitrate(0))
        );
        assert!(VbusConfigError::Bitrate(5_000_000)
            .to_string()
            .contains("5000000"));
        // `new` never panics on the same input.
        let bus = VirtualBus::new(z, SimClock::new());
        let mut a = bus.endpoint("a");
        let b = bus.endpoint("b");
        a.try_send(&f(1, &[])).unwrap();
        a.try_send(&f(2, &[])).unwrap();
        assert_eq!(b.stats().rx_dropped, 1);
    }

    #[test]
    fn bit_counts_match_textbook_values() {
        let std8 = f(0x123, &[0; 8]);
        assert_eq!(frame_bits(&std8, BitStuffing::None), 111);
        assert_eq!(frame_bits(&std8, BitStuffing::WorstCase), 135);
        let ext8 = Frame::new(CanId::Extended(0x1A5C_0001), &[0; 8]).unwrap();
        assert_eq!(frame_bits(&ext8, BitStuffing::None), 131);
        assert_eq!(frame_bits(&ext8, BitStuffing::WorstCase), 160);
        let rtr = Frame::remote(CanId::Standard(0x9), 8).unwrap();
        assert_eq!(frame_bits(&rtr, BitStuffing::None), 47);
    }

    #[test]
    fn bitrate_model_delays_frames_in_simulated_time() {
        let clock = SimClock::new();
        let bus = VirtualBus::new(VbusConfig::with_bitrate(1_000_000), clock.clone());
        let mut a = bus.endpoint("a");
        let mut b = bus.endpoint("b");
        a.try_send(&f(0x00E, &[0; 4])).unwrap(); // 47+32 + floor(65/4)=16 -> 95 bits = 95 us
        a.try_send(&f(0x009, &[0; 8])).unwrap(); // 135 bits, queued behind: ends at 230 us
        assert!(recv_frame(&mut b).is_none(), "nothing before end of frame");
        clock.advance_ns(94_999);
        assert!(recv_frame(&mut b).is_none());
        clock.advance_ns(1);
        let r = recv_frame(&mut b).unwrap();
        assert_eq!(r.timestamp_ns, 95_000);
        assert!(recv_frame(&mut b).is_none());
        clock.set_ns(230_000);
        assert_eq!(recv_frame(&mut b).unwrap().timestamp_ns, 230_000);
        // Load: 230 us busy; over a 1 ms span that's 23 %.
        clock.set_ns(1_000_000);
        let load = bus.load();
        assert!((load.total_percent - 23.0).abs() < 1e-9, "{load:?}");
        assert_eq!(load.frames, 2);
    }

    #[test]
    fn saturated_bus_gives_back_pressure() {
        let clock = SimClock::new();
        let cfg = VbusConfig {
            max_tx_backlog_ns: 1_000_000,
            ..VbusConfig::with_bitrate(125_000)
        };
        let bus = VirtualBus::new(cfg, clock);
        let mut a = bus.endpoint("a");
        let _b = bus.endpoint("b");
        let mut refused = 0;
        for _ in 0..20 {
            match a.try_send(&f(1, &[0; 8])) {
                Ok(()) => {}
                Err(BusError::TxQueueFull) => refused += 1,
                Err(e) => panic!("{e}"),
            }
        }
        // 135 bits at 125 kbit/s = 1.08 ms: once one frame is booked the backlog exceeds 1 ms.
        assert_eq!(refused, 19);
        assert_eq!(a.stats().tx_queue_full, 19);
    }

    #[test]
    fn injected_bus_off_blocks_sends_until_restart() {
        let bus = VirtualBus::new(VbusConfig::default(), SimClock::new());
        let mut a = bus.endpoint("a");
        let mut b = bus.endpoint("b");
        bus.inject_event(BusEvent::BusOff);
        assert!(matches!(a.try_send(&f(1, &[])), Err(BusError::BusOff)));
        assert_eq!(a.try_recv().unwrap(), Some(Rx::Event(BusEvent::BusOff)));
        bus.inject_event(BusEvent::Restarted);
        a.try_send(&f(1, &[])).unwrap();
        assert_eq!(b.try_recv().unwrap(), Some(Rx::Event(BusEvent::BusOff)));
        assert_eq!(b.try_recv().unwrap(), Some(Rx::Event(BusEvent::Restarted)));
        assert!(matches!(b.try_recv().unwrap(), Some(Rx::Frame(_))));
        assert_eq!(bus.inject_event_to("b", BusEvent::ErrorPassive), 1);
        assert_eq!(
            b.try_recv().unwrap(),
            Some(Rx::Event(BusEvent::ErrorPassive))
        );
        assert_eq!(a.try_recv().unwrap(), Some(Rx::Event(BusEvent::Restarted)));
        assert_eq!(a.try_recv().unwrap(), None);
    }

    #[test]
    fn recv_timeout_blocks_until_a_frame_arrives() {
        let bus = VirtualBus::new(VbusConfig::default(), crate::MonotonicClock);
        let mut a = bus.endpoint("a");
        let mut b = bus.endpoint("b");
        assert_eq!(
            b.recv_timeout(std::time::Duration::from_millis(1)).unwrap(),
            None
        );
        let h = std::thread::spawn(move || {
            b.recv_timeout(std::time::Duration::from_secs(10))
                .unwrap()
                .map(|rx| match rx {
                    Rx::Frame(r) => r.frame,
                    Rx::Event(e) => panic!("{e:?}"),
                })
        });
        std::thread::sleep(std::time::Duration::from_millis(5));
        a.try_send(&f(3, &[3])).unwrap();
        assert_eq!(h.join().unwrap(), Some(f(3, &[3])));
    }

    /// A parked receiver must be woken by the sender, never left to its timeout: with no
    /// spin (straight to the futex) and a 20 s timeout, a lost wake-up shows as `None`.
    /// 2000 frames from a sender that sleeps between some of them, so the receiver is
    /// caught in every phase (running, marking itself parked, asleep).
    #[test]
    fn parked_receiver_is_woken_for_every_frame() {
        for spin_ns in [0, 50_000] {
            let cfg = VbusConfig {
                rx_spin_ns: spin_ns,
                ..VbusConfig::default()
            };
            let bus = VirtualBus::new(cfg, crate::MonotonicClock);
            let mut a = bus.endpoint("a");
            let mut b = bus.endpoint("b");
            let n = 2000u16;
            let h = std::thread::spawn(move || {
                let mut got = 0u16;
                while got < n {
                    match b.recv_timeout(std::time::Duration::from_secs(20)).unwrap() {
                        Some(Rx::Frame(r)) => {
                            assert_eq!(r.frame.id(), CanId::Standard(got % 0x800));
                            got += 1;
                        }
                        other => return Err(format!("after {got} frames: {other:?}")),
                    }
                }
                Ok(got)
            });
            for i in 0..n {
                if i % 3 == 0 {
                    std::thread::sleep(std::time::Duration::from_micros(100));
                }
                a.try_send(&f(i % 0x800, &[])).unwrap();
            }
            assert_eq!(h.join().unwrap(), Ok(n), "spin {spin_ns} ns");
        }
    }

    #[test]
    fn recv_timeout_times_out_when_nothing_comes() {
        let cfg = VbusConfig {
            rx_spin_ns: 0,
            ..VbusConfig::default()
        };
        let bus = VirtualBus::new(cfg, crate::MonotonicClock);
        let _a = bus.endpoint("a");
        let mut b = bus.endpoint("b");
        let t = std::time::Instant::now();
        assert_eq!(b.recv_timeout(Duration::from_millis(20)).unwrap(), None);
        assert!(
            t.elapsed() >= Duration::from_millis(20),
            "{:?}",
            t.elapsed()
        );
        // An event wakes a parked receiver too.
        let bus2 = bus.clone();
        let h = std::thread::spawn(move || b.recv_timeout(Duration::from_secs(20)).unwrap());
        std::thread::sleep(Duration::from_millis(5));
        bus2.inject_event(BusEvent::ErrorWarning);
        assert_eq!(h.join().unwrap(), Some(Rx::Event(BusEvent::ErrorWarning)));
    }

    #[test]
    fn endpoints_cross_threads_and_detach_on_drop() {
        let bus = VirtualBus::new(VbusConfig::default(), crate::MonotonicClock);
        let mut a = bus.endpoint("a");
        let b = bus.endpoint("b");
        let h = std::thread::spawn(move || {
            let mut b = b;
            loop {
                if let Some(Rx::Frame(r)) = b.try_recv().unwrap() {
                    return r.frame;
                }
                std::thread::yield_now();
            }
        });
        a.try_send(&f(7, &[7])).unwrap();
        assert_eq!(h.join().unwrap(), f(7, &[7]));
        assert_eq!(bus.endpoint_count(), 1);
    }
}
