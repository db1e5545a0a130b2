//! Telling systemd how the daemon is doing (sd_notify, through the
//! `sd-notify` crate).
//!
//! The unit is `Type=notify` with `WatchdogSec=`: systemd considers the
//! service started only when it receives `READY=1`, and restarts it when
//! `WATCHDOG=1` pings stop arriving for longer than the watchdog time. So:
//!
//! - [`ready_when_ticking`] sends `READY=1` only once the real-time loop is
//!   actually ticking (its tick counter moved), i.e. after the bus is open and
//!   the loop runs, never just because the process started.
//! - [`spawn_watchdog`] pings at half the watchdog time (systemd's advice),
//!   but only if the loop's tick counter advanced since the last ping: a
//!   stalled loop stops the pings and systemd restarts the service, even though
//!   this thread is alive.
//! - [`stopping`] sends `STOPPING=1` at shutdown.
//!
//! Outside systemd (`NOTIFY_SOCKET` unset) all of this is a silent no-op.

use std::io;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use sd_notify::NotifyState;

/// Why READY=1 was not sent.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum NotifyError {
    /// The loop never ticked within the timeout.
    #[error("the control loop did not start ticking within {0:?}; not reporting READY")]
    NotTicking(Duration),
    /// The notification socket refused the message.
    #[error("sd_notify: {0}")]
    Io(#[from] io::Error),
}

/// Sends `READY=1` now (prefer [`ready_when_ticking`]).
pub fn ready() -> io::Result<()> {
    sd_notify::notify(&[NotifyState::Ready])
}

/// Sends `STOPPING=1`.
pub fn stopping() -> io::Result<()> {
    sd_notify::notify(&[NotifyState::Stopping])
}

/// Sends a one-line `STATUS=` text shown by `systemctl status`.
pub fn status(text: &str) -> io::Result<()> {
    sd_notify::notify(&[NotifyState::Status(text)])
}

/// Half the watchdog time systemd set (`WATCHDOG_USEC`, for this pid), or
/// None when the watchdog is off.
pub fn watchdog_interval() -> Option<Duration> {
    sd_notify::watchdog_enabled()
        .map(|d| d / 2)
        .filter(|d| !d.is_zero())
}

/// Waits until `ticks()` advances (the loop runs), then sends `READY=1`.
/// Polls every millisecond, at most `timeout`.
pub fn ready_when_ticking(ticks: &dyn Fn() -> u64, timeout: Duration) -> Result<(), NotifyError> {
    let start = ticks();
    let deadline = Instant::now() + timeout;
    while ticks() == start {
        if Instant::now() >= deadline {
            return Err(NotifyError::NotTicking(timeout));
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    ready()?;
    Ok(())
}

/// A running watchdog feeder; dropping it stops the pings.
pub struct Watchdog {
    stop: Option<crossbeam_channel::Sender<()>>,
    thread: Option<JoinHandle<()>>,
    pings: Arc<AtomicU64>,
}

impl Watchdog {
    /// Pings sent so far.
    pub fn pings(&self) -> u64 {
        self.pings.load(Ordering::Relaxed)
    }
}

impl Drop for Watchdog {
    fn drop(&mut self) {
        drop(self.stop.take());
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// Starts feeding systemd's watchdog from the loop's tick counter, if the
/// watchdog is on (`WATCHDOG_USEC`); None if it is off.
pub fn spawn_watchdog(ticks: impl Fn() -> u64 + Send + 'static) -> io::Result<Option<Watchdog>> {
    match watchdog_interval() {
        Some(interval) => spawn_watchdog_every(interval, ticks).map(Some),
        None => Ok(None),
    }
}

/// Every `interval`, sends `WATCHDOG=1` if `ticks()` moved since the last
/// check; logs once when the loop stalls and once when it resumes.
pub fn spawn_watchdog_every(
    interval: Duration,
    ticks: impl Fn() -> u64 + Send + 'static,
) -> io::Result<Watchdog> {
    let (stop_tx, stop_rx) = crossbeam_channel::bounded::<()>(0);
    let pings = Arc::new(AtomicU64::new(0));
    let p = Arc::clone(&pings);
    let thread = std::thread::Builder::new()
        .name("vscreen-watchdog".into())
        // a counter read and a datagram: a small stack (locked in RAM under mlockall)
        .stack_size(256 * 1024)
        .spawn(move || {
            let mut last = ticks();
            let mut stalled = false;
            // recv_timeout doubles as a sleep that ends at once when the Watchdog is dropped
            while let Err(crossbeam_channel::RecvTimeoutError::Timeout) =
                stop_rx.recv_timeout(interval)
            {
                let now = ticks();
                if now != last {
                    last = now;
                    if stalled {
                        log::warn!("control loop ticking again: feeding the watchdog");
                        stalled = false;
                    }
                    match sd_notify::notify(&[NotifyState::Watchdog]) {
                        Ok(()) => {
                            p.fetch_add(1, Ordering::Relaxed);
                        }
                        Err(e) => log::warn!("watchdog ping: {e}"),
                    }
                } else if !stalled {
                    log::error!(
                        "control loop stalled at tick {now}: no longer feeding the watchdog"
                    );
                    stalled = true;
                }
            }
        })?;
    Ok(Watchdog {
        stop: Some(stop_tx),
        thread: Some(thread),
        pings,
    })
}
