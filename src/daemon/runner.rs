//! The real-time loop: absolute deadlines on a clock, overruns, graceful stop.
//!
//! Each iteration sleeps to the absolute deadline `start + k * period` (never a
//! relative sleep, so sleep error does not accumulate), records how late it woke
//! (period jitter), runs [`Controller::tick`], and records the execution time.
//! The schedule is a [`crate::can::Deadlines`], with its one overrun rule: when a
//! tick ends at or after the next deadline, that is one overrun, the missed
//! deadlines are skipped and the schedule re-anchored on the same phase: there
//! is never a burst of catch-up ticks.
//!
//! Stopping: a stop request (SIGTERM, SIGINT, or the caller's flag) puts the
//! safety state machine into Stopping (ramp to rest, axis idle) and the loop
//! exits once the state is Idle or Fault, or after the stopping timeout. A
//! second signal exits at once. Every exit path, a panic inside a tick
//! included, ends with [`Controller::shutdown`], whose last frame is zero torque.

use crate::can::clock::Wake;
use crate::can::{CanBus, Clock, Deadlines, DurationNs, MonotonicNs};
use crate::control::core::{Command, IdleConfirmation};
use crate::control::dynamics::CrankDynamics;
use crate::control::safety::SafetyState;
use crate::daemon::controller::{Controller, TickReport};
use std::sync::atomic::{AtomicBool, AtomicU32, Ordering};
use std::sync::Arc;

static SIGNALS: AtomicU32 = AtomicU32::new(0);

extern "C" fn on_signal(_sig: libc::c_int) {
    // Async-signal-safe: one atomic add, nothing else.
    SIGNALS.fetch_add(1, Ordering::SeqCst);
}

/// Install the SIGTERM/SIGINT handlers (process-wide; call once from `main` paths).
/// Returns false if the kernel refused.
pub fn install_signal_handlers() -> bool {
    let mut ok = true;
    for sig in [libc::SIGTERM, libc::SIGINT] {
        // SAFETY: installing a handler that only touches an atomic; sa_mask empty.
        unsafe {
            let mut sa: libc::sigaction = core::mem::zeroed();
            sa.sa_sigaction = on_signal as *const () as usize;
            libc::sigemptyset(&mut sa.sa_mask);
            ok &= libc::sigaction(sig, &sa, core::ptr::null_mut()) == 0;
        }
    }
    ok
}

/// Signals received since start.
pub fn signals_received() -> u32 {
    SIGNALS.load(Ordering::SeqCst)
}

/// How the loop is told to end.
#[derive(Clone, Debug, Default)]
pub struct StopControl {
    /// Graceful stop requested by the caller (Stopping, then exit).
    pub stop: Arc<AtomicBool>,
    /// Also stop on SIGTERM/SIGINT (a second signal exits at once).
    pub watch_signals: bool,
    /// Stop gracefully at this clock time (e.g. the demo's length).
    pub stop_at: Option<MonotonicNs>,
    /// Exit (with zero torque) at this clock time however far stopping got.
    pub hard_deadline: Option<MonotonicNs>,
}

/// Why the loop ended, and its counters.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct LoopExit {
    /// Ticks run.
    pub ticks: u64,
    /// Deadlines missed.
    pub overruns: u64,
    /// State at exit.
    pub state: SafetyState,
    /// True if the exit was immediate (second signal or hard deadline) rather than after Stopping.
    pub forced: bool,
    /// After a stop: whether the drive's heartbeat confirmed IDLE within
    /// `stop.confirm_timeout_s` (None: the loop did not end through a stop).
    pub stop_confirmed: Option<bool>,
}

/// Run the loop until stopped. `on_tick` sees each tick's report and its start time
/// (keep it allocation-free in steady state; the demo records into a pre-sized buffer).
pub fn run_loop<C, B, D, F>(
    clock: &C,
    bus: &mut B,
    ctl: &mut Controller<D>,
    stop: &StopControl,
    on_tick: F,
) -> LoopExit
where
    C: Clock,
    B: CanBus,
    D: CrankDynamics,
    F: FnMut(&TickReport, u64),
{
    run_loop_with(clock, bus, ctl, stop, None, |_| {}, on_tick)
}

/// As [`run_loop`], with the first deadline at `first_deadline` (default: one period
/// from now; the demo sets it half a period off its plant's service, see
/// [`crate::daemon::rt::half_period_phase`]), and `before_tick` called with each
/// wake-up time just before the tick: in lock-step simulated time
/// (`vscreen demo --simulated`) it advances the plant to the tick's time, as
/// [`crate::daemon::sim::SimRig::step`] does.
pub fn run_loop_with<C, B, D, P, F>(
    clock: &C,
    bus: &mut B,
    ctl: &mut Controller<D>,
    stop: &StopControl,
    first_deadline: Option<MonotonicNs>,
    mut before_tick: P,
    mut on_tick: F,
) -> LoopExit
where
    C: Clock,
    B: CanBus,
    D: CrankDynamics,
    P: FnMut(u64),
    F: FnMut(&TickReport, u64),
{
    let period = DurationNs::from_ns(ctl.period_ns());
    let signals_at_start = signals_received();
    let mut stopping_since: Option<MonotonicNs> = None;
    let stop_grace =
        DurationNs::from_secs_f64(ctl.core().params().stop.timeout_s) + DurationNs::from_ms(1_000);
    let mut forced = false;
    let mut stop_confirmed = None;
    // From the bus's present: what queued during start-up, stale frames dropped
    // (a full queue of them made the encoder look silent at the first tick).
    // (one clock read without a first deadline, as before: the runner's tests count them)
    let start = clock.now();
    ctl.catch_up(bus, start.as_ns());
    let first = first_deadline.unwrap_or(start + period);
    let mut deadlines = Deadlines::starting_at(first, period);
    // A panic anywhere in a tick must still leave the bus with zero torque: catch
    // it, shut down, then let it continue.
    let outcome = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| loop {
        let Wake { wake, late, .. } = deadlines.wait(clock);
        // the controller and the callbacks still count in raw ns
        let wake_ns = wake.as_ns();

        // Graceful stop: one Stop command, then wait for Idle/Fault.
        let sigs = if stop.watch_signals {
            signals_received() - signals_at_start
        } else {
            0
        };
        let want_stop = stop.stop.load(Ordering::Relaxed)
            || sigs > 0
            || stop.stop_at.is_some_and(|t| wake >= t);
        if want_stop && stopping_since.is_none() {
            stopping_since = Some(wake);
            ctl.inject_command(Command::Stop);
        }
        before_tick(wake_ns);
        let report = ctl.tick(wake_ns, bus);
        let end = clock.now();
        ctl.account(late, end.saturating_since(wake));
        on_tick(&report, wake_ns);

        if let Some(since) = stopping_since {
            let state = report.step.state;
            if matches!(state, SafetyState::Idle | SafetyState::Fault) {
                // Zero torque and the idle request are out: wait (bounded) for the
                // drive's heartbeat to confirm IDLE, still ticking zero torque.
                match ctl.stop_confirmation(wake_ns) {
                    IdleConfirmation::Pending => {}
                    IdleConfirmation::Confirmed { .. } => {
                        stop_confirmed = Some(true);
                        break;
                    }
                    IdleConfirmation::NotConfirmed => {
                        stop_confirmed = Some(false);
                        break;
                    }
                }
            }
            if sigs > 1 || wake.saturating_since(since) > stop_grace {
                forced = true;
                break;
            }
        }
        if stop.hard_deadline.is_some_and(|t| wake >= t) {
            forced = true;
            break;
        }

        if let Some(o) = deadlines.complete(end) {
            ctl.account_overrun(end, &o);
        }
    }));
    let now = clock.now_ns();
    ctl.shutdown(bus, now);
    if let Err(panic) = outcome {
        std::panic::resume_unwind(panic);
    }
    LoopExit {
        ticks: ctl.ticks(),
        overruns: ctl.overruns(),
        state: ctl.core().state(),
        forced,
        stop_confirmed,
    }
}
