//! Clocks. The control loop, the plant and the in-process bus read time only
//! through [`Clock`], so the same code runs in real time (monotonic clock) and in
//! simulated time (a clock a test advances), never knowing which it has.
//!
//! [`Deadlines`] is the one absolute-deadline schedule of every periodic loop (the
//! daemon's runner, the virtual prototype's real-time service, the demo), with one
//! overrun rule, as copper-rs's loop rate limiter is for its tasks.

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

/// An absolute-deadline schedule: deadlines on the grid `first + k * period`, so sleep
/// error never accumulates, with the one overrun rule every loop uses.
///
/// A loop calls [`Deadlines::wait`] (sleep to the current deadline), does its work, then
/// [`Deadlines::complete`] with the time the work ended. **Overrun rule:** the work for a
/// deadline overran if it ended at or after the *next* deadline. Then every deadline up to
/// the end of the work is missed: the schedule re-anchors on the first grid point after
/// it (the phase `first + k * period` is kept, no burst of catch-up ticks) and the overrun
/// is counted once, with the number of periods skipped.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Deadlines {
    period_ns: u64,
    next_ns: u64,
    overruns: u64,
    skipped_periods: u64,
}

/// One wake-up at a deadline.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Wake {
    /// The deadline slept to, ns.
    pub deadline_ns: u64,
    /// When the sleep returned, ns.
    pub wake_ns: u64,
    /// How late the wake-up was (`wake - deadline`, 0 if early), ns.
    pub late_ns: u64,
}

/// What [`Deadlines::complete`] found when the work overran.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Overrun {
    /// The first deadline missed (the one after the deadline whose work overran), ns.
    pub missed_deadline_ns: u64,
    /// How far past it the work ended, ns.
    pub late_ns: u64,
    /// Deadlines skipped (at least 1).
    pub skipped: u64,
}

impl Deadlines {
    /// First deadline at `first_ns`, then every `period_ns` (0 is taken as 1 ns).
    pub fn starting_at(first_ns: u64, period_ns: u64) -> Deadlines {
        Deadlines {
            period_ns: period_ns.max(1),
            next_ns: first_ns,
            overruns: 0,
            skipped_periods: 0,
        }
    }

    /// The deadline the loop waits for next, ns.
    pub fn next_ns(&self) -> u64 {
        self.next_ns
    }

    /// The period, ns.
    pub fn period_ns(&self) -> u64 {
        self.period_ns
    }

    /// Overruns counted so far (one per overrunning deadline).
    pub fn overruns(&self) -> u64 {
        self.overruns
    }

    /// Deadlines skipped so far (an overrun skips one or more).
    pub fn skipped_periods(&self) -> u64 {
        self.skipped_periods
    }

    /// Hot path: sleep on `clock` until the current deadline.
    pub fn wait<C: Clock + ?Sized>(&self, clock: &C) -> Wake {
        clock.sleep_until_ns(self.next_ns);
        let wake_ns = clock.now_ns();
        Wake {
            deadline_ns: self.next_ns,
            wake_ns,
            late_ns: wake_ns.saturating_sub(self.next_ns),
        }
    }

    /// Hot path: the work for the current deadline ended at `end_ns`; move to the next
    /// deadline, applying the overrun rule (see the type's docs).
    pub fn complete(&mut self, end_ns: u64) -> Option<Overrun> {
        self.next_ns += self.period_ns;
        if end_ns < self.next_ns {
            return None;
        }
        let missed_deadline_ns = self.next_ns;
        let skipped = (end_ns - missed_deadline_ns) / self.period_ns + 1;
        self.next_ns += skipped * self.period_ns;
        self.overruns += 1;
        self.skipped_periods += skipped;
        Some(Overrun {
            missed_deadline_ns,
            late_ns: end_ns - missed_deadline_ns,
            skipped,
        })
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

    #[test]
    fn deadlines_on_time_keep_the_grid() {
        let mut d = Deadlines::starting_at(1_000, 1_000);
        assert_eq!(d.next_ns(), 1_000);
        assert_eq!(d.complete(1_500), None);
        assert_eq!(d.next_ns(), 2_000);
        // ending just before the next deadline is on time
        assert_eq!(d.complete(2_999), None);
        assert_eq!(d.next_ns(), 3_000);
        assert_eq!((d.overruns(), d.skipped_periods()), (0, 0));
    }

    #[test]
    fn deadlines_count_one_overrun_and_reanchor_on_the_phase() {
        // an odd phase: deadlines at 1_234 + k * 1_000
        let mut d = Deadlines::starting_at(1_234, 1_000);
        // ending exactly at the next deadline is an overrun (the rule is inclusive)
        assert_eq!(
            d.complete(2_234),
            Some(Overrun {
                missed_deadline_ns: 2_234,
                late_ns: 0,
                skipped: 1
            })
        );
        assert_eq!(d.next_ns(), 3_234);
        // work for 3_234 ends at 6_000: 4_234 and 5_234 are missed, back on 6_234
        assert_eq!(
            d.complete(6_000),
            Some(Overrun {
                missed_deadline_ns: 4_234,
                late_ns: 1_766,
                skipped: 2
            })
        );
        assert_eq!(d.next_ns(), 6_234);
        assert_eq!(d.next_ns() % 1_000, 234, "phase kept");
        assert_eq!((d.overruns(), d.skipped_periods()), (2, 3));
        // and on time again afterwards
        assert_eq!(d.complete(6_300), None);
        assert_eq!(d.next_ns(), 7_234);
    }

    #[test]
    fn deadlines_wait_reports_lateness() {
        let c = SimClock::new();
        let d = Deadlines::starting_at(5_000, 1_000);
        assert_eq!(
            d.wait(&c),
            Wake {
                deadline_ns: 5_000,
                wake_ns: 5_000,
                late_ns: 0
            }
        );
        c.set_ns(5_700); // the clock is already past the deadline: no sleep, 700 ns late
        let w = d.wait(&c);
        assert_eq!((w.wake_ns, w.late_ns), (5_700, 700));
    }
}
