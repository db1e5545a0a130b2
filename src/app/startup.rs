//! The one start-up sequence: everything the daemon (`vscreen run`) starts
//! on the operators' side once its loop runs, in the right order, in one call.
//! `tests/operator_live.rs` calls the same function, so the integration tests
//! exercise the production order.
//!
//! The loop must already be running (its thread started, the bus open): the
//! server restores the saved profile by asking the loop to apply it, and
//! READY=1 means "the loop ticks". So [`attach`]:
//!
//! 1. waits until the loop's tick counter advances (else: an error, and the
//!    daemon should exit non-zero so systemd restarts it);
//! 2. binds the control socket and restores the saved profile (autostart if
//!    configured);
//! 3. waits until the loop has published a status snapshot since the restore
//!    (a client asking right after READY sees the restored profile, not the
//!    empty snapshot of a loop that has not published yet), then sends READY=1;
//! 4. starts feeding the watchdog from the tick counter (if WatchdogSec is set).
//!
//! [`OperatorSide::shutdown`] sends STOPPING=1 and stops the server and the
//! watchdog feeder.

use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use crossbeam_channel::{Receiver, Sender};

use crate::config::DaemonConfig;
use crate::daemon::handoff::{LoopReply, LoopRequest};
use crate::daemon::status::StatusCell;
use crate::operator::model_adapter::model_from_config;
use crate::operator::notify::{self, Watchdog};
use crate::operator::server::{spawn, LoopHandle, ServerConfig, ServerHandle};

/// How long the loop may take to tick once after its thread starts (5 s: the
/// bus is open by then; anything longer is a loop that will not run).
pub const READY_TIMEOUT: Duration = Duration::from_secs(5);

/// The running operators' side.
pub struct OperatorSide {
    /// The control socket server.
    pub server: ServerHandle,
    /// The watchdog feeder (None when systemd's watchdog is off).
    pub watchdog: Option<Watchdog>,
}

impl OperatorSide {
    /// STOPPING=1, then stop serving and feeding the watchdog. Call when the
    /// daemon begins its shutdown (SIGTERM), before the loop's Stopping ramp.
    pub fn shutdown(self) {
        if let Err(e) = notify::stopping() {
            log::warn!("sd_notify STOPPING: {e}");
        }
        drop(self.watchdog);
        self.server.shutdown();
    }
}

/// Starts the operators' side for a running loop: see the module docs.
pub fn attach(
    cfg: &DaemonConfig,
    requests: Sender<LoopRequest>,
    replies: Receiver<LoopReply>,
    status: Arc<StatusCell>,
) -> anyhow::Result<OperatorSide> {
    let ticks = {
        let s = Arc::clone(&status);
        move || s.ticks()
    };
    // ticking first: the restore below needs a loop that answers
    wait_for_change(&ticks, "tick")?;
    let model = model_from_config(cfg)?;
    let scfg = ServerConfig::from_daemon(cfg, model)?;
    let cell = Arc::clone(&status);
    let server = spawn(
        scfg,
        LoopHandle {
            requests,
            replies,
            status,
        },
    )
    .context("starting the control socket")?;
    // the restore has been answered by the loop: its next snapshot shows it (found
    // by tests/systemd-vm: `systemctl restart`, then status at once, read t_ns 0 and
    // no profile on a starved guest)
    wait_for_change(&|| cell.publications(), "publish its status")?;
    // the loop ticks and the socket is up: READY (after one more tick)
    notify::ready_when_ticking(&ticks, READY_TIMEOUT)?;
    let watchdog = notify::spawn_watchdog(ticks).context("starting the watchdog feeder")?;
    if let (Some(_), Some(every)) = (&watchdog, notify::watchdog_interval()) {
        log::info!("feeding systemd's watchdog every {every:?} while the loop ticks");
    }
    Ok(OperatorSide { server, watchdog })
}

/// Waits until the loop's `counter` moves from its value now, at most
/// [`READY_TIMEOUT`]; `what` names the step in the error ("did not {what}").
fn wait_for_change(counter: &dyn Fn() -> u64, what: &str) -> anyhow::Result<()> {
    let start = counter();
    let deadline = std::time::Instant::now() + READY_TIMEOUT;
    while counter() == start {
        anyhow::ensure!(
            std::time::Instant::now() < deadline,
            "the control loop did not {what} within {READY_TIMEOUT:?}"
        );
        std::thread::sleep(Duration::from_millis(1));
    }
    Ok(())
}
