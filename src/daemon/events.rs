//! Log events: the loop never formats a log line; it sends these fixed-size
//! values over a bounded channel (`try_send`: a full queue drops the event and
//! counts it) to a logger thread that writes them through the `log` facade.
//!
//! The logger thread also drops the profile boxes the loop hands back (see
//! [`crate::daemon::handoff`]), so no heap memory is freed on the loop's thread.

use crate::can::{BusEvent, Clock, MonotonicClock};
use crate::control::fault::FaultCode;
use crate::control::profile::TorqueProfile;
use crate::control::safety::SafetyState;
use crossbeam_channel::{Receiver, Sender};
use std::thread::JoinHandle;

/// Capacity of the event queue: a burst of a few hundred events (a fault storm, a
/// flood of overruns) is kept; beyond that they are counted as dropped.
pub const EVENT_QUEUE_LEN: usize = 512;
/// Capacity of the reclaim queue (profile boxes to drop).
pub const RECLAIM_QUEUE_LEN: usize = 8;

/// One thing worth a log line, as the loop saw it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum LogEvent {
    /// The safety state changed.
    State {
        /// Loop time, ns.
        t_ns: u64,
        /// From.
        from: SafetyState,
        /// To.
        to: SafetyState,
    },
    /// A fault latched.
    Fault {
        /// Loop time, ns.
        t_ns: u64,
        /// The fault.
        fault: FaultCode,
        /// The drive setting it most likely points at ([`crate::daemon::diagnose`]).
        hint: Option<&'static str>,
    },
    /// An operator request was answered.
    Request {
        /// Loop time, ns.
        t_ns: u64,
        /// Request id.
        id: u64,
        /// Accepted.
        ok: bool,
        /// What happened.
        message: &'static str,
    },
    /// A profile was applied (or refused).
    Profile {
        /// Loop time, ns.
        t_ns: u64,
        /// Its content hash.
        hash: u64,
        /// Accepted.
        ok: bool,
        /// What happened.
        message: &'static str,
    },
    /// A deadline was missed.
    Overrun {
        /// Loop time, ns.
        t_ns: u64,
        /// How late the tick finished past its next deadline, ns.
        late_ns: u64,
        /// Periods skipped to re-anchor the schedule.
        skipped: u64,
    },
    /// The bus reported a condition.
    Bus {
        /// Loop time, ns.
        t_ns: u64,
        /// The event.
        event: BusEvent,
    },
    /// The drive's watchdog error alone was cleared before arming (the pre-arm
    /// policy of [`crate::control::core::ControlCore::step`]).
    DriveWatchdogCleared {
        /// Loop time, ns.
        t_ns: u64,
        /// The drive's axis error bits that were cleared.
        axis_error: u32,
        /// Such clears since start.
        count: u64,
    },
    /// How a stop ended: the drive's heartbeat confirmed IDLE, or the bounded wait ended.
    StopConfirmation {
        /// Loop time, ns.
        t_ns: u64,
        /// Confirmed (with the delay) or not.
        confirmation: crate::control::core::IdleConfirmation,
    },
    /// A send failed.
    TxError {
        /// Loop time, ns.
        t_ns: u64,
        /// Why (static text).
        what: &'static str,
    },
}

/// The loop's side: an event sender and a reclaim sender.
#[derive(Clone, Debug)]
pub struct EventSink {
    events: Sender<LogEvent>,
    reclaim: Sender<Box<TorqueProfile>>,
}

impl EventSink {
    /// Hot path: queue an event; false if the queue was full (the caller counts it).
    pub fn emit(&self, e: LogEvent) -> bool {
        self.events.try_send(e).is_ok()
    }
    /// Hot path: hand a box back to be dropped elsewhere. Returns it if the queue is full.
    pub fn reclaim(&self, b: Box<TorqueProfile>) -> Result<(), Box<TorqueProfile>> {
        self.reclaim.try_send(b).map_err(|e| e.into_inner())
    }
}

/// The logger thread.
pub struct Logger {
    handle: Option<JoinHandle<()>>,
}

fn write(e: &LogEvent) {
    let s = |t_ns: u64| t_ns as f64 * 1e-9;
    match *e {
        LogEvent::State { t_ns, from, to } => log::info!("t={:.3}s state {} -> {}", s(t_ns), from.name(), to.name()),
        LogEvent::Fault { t_ns, fault, hint } => {
            match fault {
                FaultCode::AxisError(bits) => {
                    log::error!("t={:.3}s FAULT {} (drive axis error bits {bits:#x}); zero torque, axis idle", s(t_ns), fault.name())
                }
                _ => log::error!("t={:.3}s FAULT {}; zero torque, axis idle", s(t_ns), fault.name()),
            }
            if let Some(h) = hint {
                log::error!("t={:.3}s most likely: {h}", s(t_ns));
            }
        }
        LogEvent::Request { t_ns, id, ok, message } => {
            if ok {
                log::info!("t={:.3}s request {id}: {message}", s(t_ns))
            } else {
                log::warn!("t={:.3}s request {id} refused: {message}", s(t_ns))
            }
        }
        LogEvent::Profile { t_ns, hash, ok, message } => {
            if ok {
                log::info!("t={:.3}s profile {hash:016x}: {message}", s(t_ns))
            } else {
                log::warn!("t={:.3}s profile {hash:016x} refused: {message}", s(t_ns))
            }
        }
        LogEvent::Overrun { t_ns, late_ns, skipped } => log::warn!(
            "t={:.3}s overrun: tick ended {:.1} us past its next deadline; {skipped} period(s) skipped",
            s(t_ns),
            late_ns as f64 * 1e-3
        ),
        LogEvent::Bus { t_ns, event } => log::warn!("t={:.3}s bus event {event:?}", s(t_ns)),
        LogEvent::DriveWatchdogCleared { t_ns, axis_error, count } => log::warn!(
            "t={:.3}s drive shows its watchdog error alone ({axis_error:#x}: no master talked to it, e.g. since its boot): Clear_Errors sent before arming ({count} so far)",
            s(t_ns)
        ),
        LogEvent::StopConfirmation { t_ns, confirmation } => match confirmation {
            crate::control::core::IdleConfirmation::Confirmed { after_ns } => log::info!(
                "t={:.3}s stop confirmed: the drive's heartbeat reports IDLE {:.1} ms after the request",
                s(t_ns),
                after_ns as f64 * 1e-6
            ),
            _ => log::warn!(
                "t={:.3}s stop NOT confirmed: no heartbeat reporting IDLE within stop.confirm_timeout_s of the request",
                s(t_ns)
            ),
        },
        LogEvent::TxError { t_ns, what } => log::warn!("t={:.3}s send failed: {what}", s(t_ns)),
    }
}

impl Logger {
    /// Start the logger thread; returns it and the loop's sink. The thread ends
    /// when every sink clone has been dropped.
    pub fn spawn() -> std::io::Result<(Logger, EventSink)> {
        let (etx, erx) = crossbeam_channel::bounded::<LogEvent>(EVENT_QUEUE_LEN);
        let (rtx, rrx) = crossbeam_channel::bounded::<Box<TorqueProfile>>(RECLAIM_QUEUE_LEN);
        let handle = std::thread::Builder::new()
            .name("vscreen-log".into())
            // formats log lines only; small, as it is locked in RAM under mlockall
            .stack_size(512 * 1024)
            .spawn(move || run(erx, rrx))?;
        Ok((
            Logger {
                handle: Some(handle),
            },
            EventSink {
                events: etx,
                reclaim: rtx,
            },
        ))
    }

    /// Wait for the thread to drain and end (drop every sink first).
    pub fn join(mut self) {
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

/// Shortest time between two overrun log lines, ns. On a starved machine the loop
/// can overrun hundreds of times a second; one line per overrun buries the faults
/// and state changes an operator needs to see (and the demo's progress line), so
/// overruns after the first are summed into one line per interval. Every overrun
/// is still counted in the loop's statistics.
pub const OVERRUN_LOG_INTERVAL_NS: u64 = 1_000_000_000;

/// Overruns held back by the rate limit.
#[derive(Default)]
struct OverrunDigest {
    last_logged_ns: Option<u64>,
    count: u64,
    skipped: u64,
    worst_late_ns: u64,
    last_t_ns: u64,
}

impl OverrunDigest {
    /// Log `e` now, or fold it into the digest. Other events pass straight through.
    fn take(&mut self, e: &LogEvent) {
        let LogEvent::Overrun {
            t_ns,
            late_ns,
            skipped,
        } = *e
        else {
            write(e);
            return;
        };
        match self.last_logged_ns {
            Some(t0) if t_ns.saturating_sub(t0) < OVERRUN_LOG_INTERVAL_NS => {
                self.count += 1;
                self.skipped += skipped;
                self.worst_late_ns = self.worst_late_ns.max(late_ns);
                self.last_t_ns = t_ns;
            }
            _ => {
                self.flush();
                write(e);
                self.last_logged_ns = Some(t_ns);
            }
        }
    }

    /// The event queue went quiet: if overruns are held back and their interval
    /// has passed on the loop's clock (`now_ns`), write them now rather than at the
    /// next overrun, which may never come.
    fn idle(&mut self, now_ns: u64) {
        if let Some(t0) = self.last_logged_ns {
            if self.count > 0 && now_ns.saturating_sub(t0) >= OVERRUN_LOG_INTERVAL_NS {
                self.flush();
                self.last_logged_ns = Some(self.last_t_ns);
            }
        }
    }

    fn flush(&mut self) {
        if self.count > 0 {
            log::warn!(
                "t={:.3}s {} more overrun(s) in the last {:.1} s, {} period(s) skipped, worst {:.1} us late",
                self.last_t_ns as f64 * 1e-9,
                self.count,
                OVERRUN_LOG_INTERVAL_NS as f64 * 1e-9,
                self.skipped,
                self.worst_late_ns as f64 * 1e-3
            );
        }
        self.count = 0;
        self.skipped = 0;
        self.worst_late_ns = 0;
    }
}

fn run(events: Receiver<LogEvent>, reclaim: Receiver<Box<TorqueProfile>>) {
    crate::daemon::rt::reset_to_default_scheduler();
    use crossbeam_channel::RecvTimeoutError;
    let mut overruns = OverrunDigest::default();
    loop {
        match events.recv_timeout(std::time::Duration::from_millis(50)) {
            Ok(e) => overruns.take(&e),
            // Loop time is CLOCK_MONOTONIC in the daemon and the demo.
            Err(RecvTimeoutError::Timeout) => overruns.idle(MonotonicClock.now_ns()),
            Err(RecvTimeoutError::Disconnected) => break,
        }
        while let Ok(b) = reclaim.try_recv() {
            drop(b);
        }
    }
    overruns.flush();
    while let Ok(b) = reclaim.try_recv() {
        drop(b);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn overruns_are_summed_into_one_line_per_interval() {
        let mut d = OverrunDigest::default();
        let ov = |t_ns, late_ns| LogEvent::Overrun {
            t_ns,
            late_ns,
            skipped: 2,
        };
        d.take(&ov(1_000, 10)); // first: logged at once
        assert_eq!(d.last_logged_ns, Some(1_000));
        for i in 1..=5u64 {
            d.take(&ov(1_000 + i * 100_000_000, i * 1_000));
        }
        assert_eq!((d.count, d.skipped, d.worst_late_ns), (5, 10, 5_000));
        // past the interval: the digest is flushed and this one logged
        d.take(&ov(1_000 + OVERRUN_LOG_INTERVAL_NS, 7));
        assert_eq!(d.count, 0);
        assert_eq!(d.last_logged_ns, Some(1_000 + OVERRUN_LOG_INTERVAL_NS));
        // held-back overruns are written once the queue is idle past the interval,
        // not only when the next overrun comes
        let t1 = 1_000 + OVERRUN_LOG_INTERVAL_NS;
        d.take(&ov(t1 + 10, 3));
        d.idle(t1 + OVERRUN_LOG_INTERVAL_NS / 2);
        assert_eq!(d.count, 1, "still inside the interval: held back");
        d.idle(t1 + OVERRUN_LOG_INTERVAL_NS);
        assert_eq!(d.count, 0, "interval passed: written");
        assert_eq!(d.last_logged_ns, Some(t1 + 10));
    }

    #[test]
    fn logger_drains_and_ends_when_sink_dropped() {
        let (logger, sink) = Logger::spawn().unwrap();
        assert!(sink.emit(LogEvent::TxError {
            t_ns: 1,
            what: "test"
        }));
        let b = Box::new(TorqueProfile::speed_hold(
            "x",
            1.0,
            1.0,
            crate::control::profile::ProfileLimits {
                torque_nm: 0.1,
                speed_rad_s: 10.0,
            },
        ));
        assert!(sink.reclaim(b).is_ok());
        drop(sink);
        logger.join();
    }
}
