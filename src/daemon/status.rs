//! The loop's status, published for the other threads without blocking the loop.
//!
//! The loop writes a [`StatusSnapshot`] (a `Copy` value) plus its two latency
//! histograms into a [`StatusCell`] a few times per second... more exactly at
//! `loop.status_hz`, with `try_lock`: if a reader holds the lock at that instant,
//! the loop skips this publication and tries again next tick (it never waits).
//! Readers (the control socket, the systemd watchdog, the demo's progress line)
//! lock briefly, copy, and compute the percentiles on their own time.

use crate::control::dynamics::PlatformMotion;
use crate::control::fault::{FaultCode, FaultHistory};
use crate::control::histogram::{Histogram, Percentiles};
use crate::control::safety::SafetyState;
use serde::Serialize;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;

/// A fixed-size name (a profile's), serialized as a string.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Name {
    bytes: [u8; 64],
    len: u8,
}

impl Default for Name {
    fn default() -> Self {
        Name {
            bytes: [0; 64],
            len: 0,
        }
    }
}

impl Name {
    /// Hot path: copy `s` (truncated at 64 bytes on a char boundary).
    pub fn new(s: &str) -> Name {
        let mut n = Name::default();
        let mut end = s.len().min(64);
        while !s.is_char_boundary(end) {
            end -= 1;
        }
        n.bytes[..end].copy_from_slice(&s.as_bytes()[..end]);
        n.len = end as u8;
        n
    }
    /// The name.
    pub fn as_str(&self) -> &str {
        core::str::from_utf8(&self.bytes[..self.len as usize]).unwrap_or("")
    }
}

impl Serialize for Name {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(self.as_str())
    }
}

/// Frame counters of the loop's bus endpoint.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct FrameCounters {
    /// Frames sent.
    pub tx: u64,
    /// Frames received.
    pub rx: u64,
    /// Encoder estimates received from our node.
    pub rx_encoder: u64,
    /// Heartbeats received from our node.
    pub rx_heartbeat: u64,
    /// Frames on unknown identifiers (not CANSimple, not our telemetry).
    pub rx_unknown: u64,
    /// CANSimple frames that did not decode (wrong length, non-finite, bad enum).
    pub rx_malformed: u64,
    /// Valid CANSimple frames from or for another node.
    pub rx_wrong_node: u64,
    /// Other valid frames of our node (replies, another master's commands).
    pub rx_other: u64,
    /// Sends refused for back-pressure (transmit queue full).
    pub tx_queue_full: u64,
    /// Sends that failed otherwise (bus-off, I/O).
    pub tx_errors: u64,
    /// Bus events (error frames) seen.
    pub bus_events: u64,
}

/// The loop's status at one instant. `Copy`, so the loop can publish it without allocating.
#[derive(Clone, Copy, Debug, Default, Serialize)]
pub struct StatusSnapshot {
    /// Loop clock time of this snapshot, ns.
    pub t_ns: u64,
    /// Safety state.
    pub state: SafetyState,
    /// The latched fault, if any.
    pub fault: Option<FaultCode>,
    /// The last few faults, oldest first.
    pub fault_history: FaultHistory,
    /// Active profile's name (empty: none).
    pub profile_name: Name,
    /// Active profile's content hash (hex in the operator's files).
    pub profile_hash: u64,
    /// Crank angle, rad (wrapped to [0, 2*pi)).
    pub crank_q_rad: f64,
    /// Crank speed, rad/s.
    pub crank_speed_rad_s: f64,
    /// Crank (= screen) frequency, Hz: whole turns per second over the last turn
    /// (the speed ripples within a turn as the inertia varies); the instantaneous
    /// speed while turns are not completing (starting, rocking).
    pub crank_hz: f64,
    /// Speed reference, rad/s (null when not in a speed mode).
    pub speed_ref_rad_s: Option<f64>,
    /// Torque commanded at R1, N*m.
    pub torque_nm: f64,
    /// Predicted platform motion.
    pub platform: PlatformMotion,
    /// Peak predicted platform acceleration over the last crank turn, g.
    pub peak_acc_g: f64,
    /// Measured minus predicted crank speed, rad/s.
    pub residual_rad_s: f64,
    /// Limit flags of the last tick (bit set; see `control::fault::LimitFlags`).
    pub limits: u8,
    /// Ticks run.
    pub ticks: u64,
    /// Deadlines missed.
    pub overruns: u64,
    /// Period jitter (wake-up lateness), ns. Filled in by [`StatusCell::read`].
    pub jitter: Percentiles,
    /// Tick execution time, ns. Filled in by [`StatusCell::read`].
    pub exec: Percentiles,
    /// Frame counters.
    pub frames: FrameCounters,
    /// The drive's last reported axis state (raw CANSimple number; 255: none yet).
    pub drive_axis_state: u8,
    /// The drive's last reported axis error bits.
    pub drive_axis_error: u32,
    /// Log events dropped because the logger's queue was full.
    pub log_events_dropped: u64,
}

struct Inner {
    snap: StatusSnapshot,
    jitter: Histogram,
    exec: Histogram,
}

/// Where the loop publishes its status. Shared as `Arc<StatusCell>`.
pub struct StatusCell {
    inner: Mutex<Inner>,
    publications: AtomicU64,
    ticks: AtomicU64,
}

impl Default for StatusCell {
    fn default() -> Self {
        StatusCell {
            inner: Mutex::new(Inner {
                snap: StatusSnapshot::default(),
                jitter: Histogram::new(),
                exec: Histogram::new(),
            }),
            publications: AtomicU64::new(0),
            ticks: AtomicU64::new(0),
        }
    }
}

impl StatusCell {
    /// An empty cell.
    pub fn new() -> StatusCell {
        StatusCell::default()
    }

    /// Hot path: the tick counter, updated every tick (lock-free). A watchdog
    /// feeder checks it advances.
    pub fn set_ticks(&self, ticks: u64) {
        self.ticks.store(ticks, Ordering::Release);
    }

    /// Ticks the loop has run (lock-free).
    pub fn ticks(&self) -> u64 {
        self.ticks.load(Ordering::Acquire)
    }

    /// Hot path: publish, unless a reader holds the lock (then returns false and
    /// the caller tries again next tick). Never blocks.
    pub fn try_publish(&self, snap: &StatusSnapshot, jitter: &Histogram, exec: &Histogram) -> bool {
        match self.inner.try_lock() {
            Ok(mut g) => {
                g.snap = *snap;
                g.jitter.clone_from(jitter);
                g.exec.clone_from(exec);
                drop(g);
                self.publications.fetch_add(1, Ordering::Release);
                true
            }
            Err(_) => false,
        }
    }

    /// Publications so far.
    pub fn publications(&self) -> u64 {
        self.publications.load(Ordering::Acquire)
    }

    /// The latest snapshot with its percentiles (off the hot path).
    pub fn read(&self) -> StatusSnapshot {
        let (mut snap, jitter, exec) = {
            let g = match self.inner.lock() {
                Ok(g) => g,
                Err(p) => p.into_inner(),
            };
            (g.snap, g.jitter.clone(), g.exec.clone())
        };
        snap.jitter = jitter.percentiles();
        snap.exec = exec.percentiles();
        snap
    }
}

impl crate::daemon::handoff::StatusSource for StatusCell {
    fn snapshot(&self) -> StatusSnapshot {
        self.read()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn name_truncates_on_char_boundary() {
        assert_eq!(Name::new("screen-a").as_str(), "screen-a");
        let long = "é".repeat(40); // 80 bytes
        let n = Name::new(&long);
        assert_eq!(n.as_str().len(), 64);
        assert!(long.starts_with(n.as_str()));
    }

    #[test]
    fn publish_skips_when_locked_and_read_fills_percentiles() {
        let cell = StatusCell::new();
        let mut h = Histogram::new();
        for v in 1..=100 {
            h.record(v * 1000);
        }
        let snap = StatusSnapshot {
            ticks: 7,
            ..StatusSnapshot::default()
        };
        {
            let _g = cell.inner.lock().unwrap();
            assert!(!cell.try_publish(&snap, &h, &h));
        }
        assert!(cell.try_publish(&snap, &h, &h));
        let r = cell.read();
        assert_eq!(r.ticks, 7);
        assert_eq!(r.jitter.max_ns, 100_000);
        assert!(r.jitter.p50_ns >= 50_000 && r.jitter.p50_ns <= 52_000);
        let j = serde_json::to_value(r).unwrap();
        assert_eq!(j["state"], "idle");
        assert_eq!(j["profile_name"], "");
    }
}
