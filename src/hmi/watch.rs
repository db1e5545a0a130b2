//! What the operators' page knows about the daemon: the latest status, the
//! platform's motion over the last seconds, and fault counts. Pure: fed by the
//! poller with each status reply (or each failure to get one), read by the web
//! handlers and the metrics exporter.

use std::collections::{BTreeMap, VecDeque};

use serde::Serialize;

use crate::protocol::StatusReply;

/// Every fault the loop can latch, by its stable name, so that
/// `vscreen_faults_total{kind}` has a series (at 0) for each from the start
/// and `rate()` works on the first fault. Kept equal to
/// [`crate::control::fault::FaultCode::name`]'s set by a test.
pub const FAULT_KINDS: [&str; 11] = [
    "encoder_silent",
    "heartbeat_lost",
    "axis_error",
    "drive_left_closed_loop",
    "arming_timeout",
    "overspeed",
    "model_residual",
    "overload",
    "bus_off",
    "bus_error",
    "non_finite",
];

/// One point of the live plot.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Sample {
    /// Daemon's loop clock, s.
    pub t_s: f64,
    /// Platform centre height, mm.
    pub z_mm: f64,
    /// Platform rotation about x, deg.
    pub alpha_deg: f64,
    /// Platform rotation about R5, deg.
    pub beta_deg: f64,
    /// Screen (crank) frequency, Hz.
    pub crank_hz: f64,
}

/// The page's view of the daemon.
#[derive(Debug)]
pub struct Watch {
    window_s: f64,
    history: VecDeque<Sample>,
    latest: Option<StatusReply>,
    /// Last poll answered with a status.
    up: bool,
    last_error: Option<String>,
    polls_ok: u64,
    polls_failed: u64,
    faults_total: BTreeMap<String, u64>,
    /// Loop-clock time of the newest fault-history entry already counted.
    newest_fault_ns: Option<u64>,
    last_t_ns: u64,
}

/// Most samples kept, whatever the window (bounds memory if the poller runs
/// faster than planned).
const MAX_SAMPLES: usize = 4096;

impl Watch {
    /// A view keeping `window_s` seconds of motion.
    pub fn new(window_s: f64) -> Watch {
        Watch {
            window_s,
            history: VecDeque::new(),
            latest: None,
            up: false,
            last_error: None,
            polls_ok: 0,
            polls_failed: 0,
            faults_total: FAULT_KINDS.iter().map(|k| (k.to_string(), 0)).collect(),
            newest_fault_ns: None,
            last_t_ns: 0,
        }
    }

    /// A status reply arrived.
    pub fn on_status(&mut self, reply: StatusReply) {
        let s = &reply.status;
        if s.t_ns < self.last_t_ns {
            // the daemon restarted: its clock and fault history began again
            self.history.clear();
            self.newest_fault_ns = None;
        }
        self.last_t_ns = s.t_ns;
        // count each fault-history entry once, by its latch time
        for e in &s.fault_history {
            if self.newest_fault_ns.is_none_or(|n| e.t_ns > n) {
                *self.faults_total.entry(e.fault.name.clone()).or_insert(0) += 1;
            }
        }
        if let Some(newest) = s.fault_history.iter().map(|e| e.t_ns).max() {
            self.newest_fault_ns = Some(self.newest_fault_ns.map_or(newest, |n| n.max(newest)));
        }
        let t_s = s.t_ns as f64 * 1e-9;
        let p = &s.platform;
        let sample = Sample {
            t_s,
            z_mm: p.z_m * 1e3,
            alpha_deg: p.alpha_rad.to_degrees(),
            beta_deg: p.beta_rad.to_degrees(),
            crank_hz: s.crank_hz,
        };
        if self.history.back().is_none_or(|b| b.t_s < t_s) {
            self.history.push_back(sample);
        }
        while self
            .history
            .front()
            .is_some_and(|f| f.t_s < t_s - self.window_s)
            || self.history.len() > MAX_SAMPLES
        {
            self.history.pop_front();
        }
        self.latest = Some(reply);
        self.up = true;
        self.last_error = None;
        self.polls_ok += 1;
    }

    /// A poll failed (daemon down, refused, timed out).
    pub fn on_error(&mut self, message: String) {
        self.up = false;
        self.last_error = Some(message);
        self.polls_failed += 1;
    }

    /// The daemon answered the last poll.
    pub fn up(&self) -> bool {
        self.up
    }
    /// The latest status (possibly stale: see [`Watch::up`]).
    pub fn latest(&self) -> Option<&StatusReply> {
        self.latest.as_ref()
    }
    /// Why the last poll failed.
    pub fn last_error(&self) -> Option<&str> {
        self.last_error.as_deref()
    }
    /// The motion over the window, oldest first.
    pub fn history(&self) -> impl Iterator<Item = &Sample> {
        self.history.iter()
    }
    /// Faults latched by kind, as counted from the daemon's fault history since
    /// this process started watching (a restart of either begins again, as a
    /// Prometheus counter may).
    pub fn faults_total(&self) -> &BTreeMap<String, u64> {
        &self.faults_total
    }
    /// Polls answered and failed.
    pub fn polls(&self) -> (u64, u64) {
        (self.polls_ok, self.polls_failed)
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::can::cansimple::ProtocolVersion;
    use crate::control::fault::{FaultCode, FaultHistory};
    use crate::daemon::status::StatusSnapshot;
    use crate::protocol::LoopStatus;

    pub(crate) fn reply_at(t_ns: u64, faults: &[(FaultCode, u64)]) -> StatusReply {
        let mut snap = StatusSnapshot {
            t_ns,
            crank_hz: 5.0,
            ..StatusSnapshot::default()
        };
        let mut h = FaultHistory::default();
        for &(f, t) in faults {
            h.push(f, t);
        }
        snap.fault_history = h;
        snap.platform.z_m = 0.001;
        StatusReply {
            status: LoopStatus::from_snapshot(&snap, ProtocolVersion::V0_6),
            active_profile: None,
            clients: 1,
            encoder_silent_s: 0.005,
        }
    }

    #[test]
    fn fault_kinds_are_the_loops() {
        use FaultCode::*;
        let all = [
            EncoderSilent,
            HeartbeatLost,
            AxisError(0),
            DriveLeftClosedLoop,
            ArmingTimeout,
            Overspeed,
            ModelResidual,
            Overload,
            BusOff,
            BusError,
            NonFinite,
        ];
        let mut ours: Vec<_> = FAULT_KINDS.to_vec();
        let mut theirs: Vec<_> = all.iter().map(|f| f.name()).collect();
        ours.sort();
        theirs.sort();
        assert_eq!(ours, theirs);
    }

    #[test]
    fn each_history_entry_is_counted_once() {
        let mut w = Watch::new(10.0);
        w.on_status(reply_at(1_000, &[(FaultCode::Overspeed, 500)]));
        w.on_status(reply_at(2_000, &[(FaultCode::Overspeed, 500)]));
        assert_eq!(w.faults_total()["overspeed"], 1);
        w.on_status(reply_at(
            3_000,
            &[(FaultCode::Overspeed, 500), (FaultCode::BusOff, 2_500)],
        ));
        assert_eq!(w.faults_total()["overspeed"], 1);
        assert_eq!(w.faults_total()["bus_off"], 1);
        assert_eq!(w.faults_total()["encoder_silent"], 0);
        // the daemon restarts: its clock goes back, the history begins again
        w.on_status(reply_at(100, &[(FaultCode::Overspeed, 50)]));
        assert_eq!(w.faults_total()["overspeed"], 2);
    }

    #[test]
    fn history_keeps_the_window_in_si_to_display_units() {
        let mut w = Watch::new(1.0);
        for k in 0..40u64 {
            w.on_status(reply_at(k * 100_000_000, &[])); // every 0.1 s for 4 s
        }
        let h: Vec<_> = w.history().collect();
        assert_eq!(h.len(), 11, "1 s window at 10 Hz, both ends");
        assert!((h[0].t_s - 2.9).abs() < 1e-9);
        assert!((h[0].z_mm - 1.0).abs() < 1e-12);
        assert!(w.up());
        w.on_error("gone".into());
        assert!(!w.up());
        assert_eq!(w.last_error(), Some("gone"));
        assert_eq!(w.polls(), (40, 1));
    }
}
