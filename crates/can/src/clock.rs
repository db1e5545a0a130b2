//! Clocks. The control loop, the plant and the in-process bus read time only
//! through [`Clock`], so the same code runs in real time (monotonic clock) and in
//! simulated time (a clock a test advances), never knowing which it has.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

/// A monotonic time source in nanoseconds since an arbitrary epoch.
pub trait Clock: Send + Sync {
    /// Current time, ns.
    fn now_ns(&self) -> u64;
    /// Block until `deadline_ns` (absolute). Returns at once if it has passed.
    fn sleep_until_ns(&self, deadline_ns: u64);
}

/// `CLOCK_MONOTONIC`, with absolute-deadline sleeps (`clock_nanosleep(TIMER_ABSTIME)`),
/// so sleep error never accumulates from tick to tick.
#[derive(Clone, Copy, Debug, Default)]
pub struct MonotonicClock;

impl Clock for MonotonicClock {
    fn now_ns(&self) -> u64 {
        let mut ts = libc::timespec {
            tv_sec: 0,
            tv_nsec: 0,
        };
        // SAFETY: ts is a valid out-pointer; CLOCK_MONOTONIC always exists on Linux.
        unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
        ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
    }

    fn sleep_until_ns(&self, deadline_ns: u64) {
        let ts = libc::timespec {
            tv_sec: (deadline_ns / 1_000_000_000) as libc::time_t,
            tv_nsec: (deadline_ns % 1_000_000_000) as libc::c_long,
        };
        loop {
            // SAFETY: valid timespec; remaining-time pointer unused with TIMER_ABSTIME.
            let rc = unsafe {
                libc::clock_nanosleep(
                    libc::CLOCK_MONOTONIC,
                    libc::TIMER_ABSTIME,
                    &ts,
                    std::ptr::null_mut(),
                )
            };
            // EINTR: a signal arrived (SIGTERM handling); the deadline is absolute, so just retry.
            if rc != libc::EINTR {
                break;
            }
        }
    }
}

/// Simulated time: starts at 0 and moves only when a test calls [`SimClock::advance_ns`]
/// or [`SimClock::set_ns`]. `sleep_until_ns` jumps the clock forward to the deadline, so
/// a single-threaded lock-step simulation never blocks.
#[derive(Clone, Debug, Default)]
pub struct SimClock {
    now: Arc<AtomicU64>,
}

impl SimClock {
    /// A clock at t = 0.
    pub fn new() -> SimClock {
        SimClock::default()
    }
    /// Move time forward by `dt_ns`.
    pub fn advance_ns(&self, dt_ns: u64) {
        self.now.fetch_add(dt_ns, Ordering::SeqCst);
    }
    /// Set time (never backwards: a smaller value is ignored).
    pub fn set_ns(&self, t_ns: u64) {
        self.now.fetch_max(t_ns, Ordering::SeqCst);
    }
}

impl Clock for SimClock {
    fn now_ns(&self) -> u64 {
        self.now.load(Ordering::SeqCst)
    }
    fn sleep_until_ns(&self, deadline_ns: u64) {
        self.set_ns(deadline_ns);
    }
}

impl<C: Clock + ?Sized> Clock for Arc<C> {
    fn now_ns(&self) -> u64 {
        (**self).now_ns()
    }
    fn sleep_until_ns(&self, deadline_ns: u64) {
        (**self).sleep_until_ns(deadline_ns)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sim_clock_moves_only_forward() {
        let c = SimClock::new();
        c.advance_ns(10);
        c.set_ns(5);
        assert_eq!(c.now_ns(), 10);
        c.sleep_until_ns(1_000);
        assert_eq!(c.now_ns(), 1_000);
    }

    #[test]
    fn monotonic_sleep_until_reaches_deadline() {
        let c = MonotonicClock;
        let t0 = c.now_ns();
        c.sleep_until_ns(t0 + 2_000_000);
        assert!(c.now_ns() >= t0 + 2_000_000);
    }
}
