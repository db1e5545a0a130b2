//! Clocks. The control loop, the plant and the in-process bus read time only
//! through [`Clock`], so the same code runs in real time (monotonic clock) and in
//! simulated time (a clock a test advances), never knowing which it has.
//!
//! [`Deadlines`] is the one absolute-deadline schedule of every periodic loop (the
//! daemon's runner, the virtual prototype's real-time service, the demo), with one
//! overrun rule, as copper-rs's loop rate limiter is for its tasks.

use crate::time::{DurationNs, MonotonicNs};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

/// A monotonic time source.
pub trait Clock: Send + Sync {
    /// The current time.
    fn now(&self) -> MonotonicNs;
    /// Block until `deadline` (absolute). Returns at once if it has passed.
    fn sleep_until(&self, deadline: MonotonicNs);

    /// The current time in raw ns, for the code that still counts in `u64` (the
    /// controller's tick, the buses' frame stamps).
    fn now_ns(&self) -> u64 {
        self.now().as_ns()
    }
}

/// `CLOCK_MONOTONIC`, with absolute-deadline sleeps (`clock_nanosleep(TIMER_ABSTIME)`),
/// so sleep error never accumulates from tick to tick.
#[derive(Clone, Copy, Debug, Default)]
pub struct MonotonicClock;

impl Clock for MonotonicClock {
    fn now(&self) -> MonotonicNs {
        let mut ts = libc::timespec {
            tv_sec: 0,
            tv_nsec: 0,
        };
        // SAFETY: ts is a valid out-pointer; CLOCK_MONOTONIC always exists on Linux.
        unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
        // Both fields are non-negative for CLOCK_MONOTONIC; u64 ns lasts 584 years of uptime.
        MonotonicNs::from_ns(ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64)
    }

    fn sleep_until(&self, deadline: MonotonicNs) {
        let deadline_ns = deadline.as_ns();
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

/// Simulated time: starts at 0 and moves only when a test calls [`SimClock::advance`]
/// or [`SimClock::set`]. `sleep_until` jumps the clock forward to the deadline, so a
/// single-threaded lock-step simulation never blocks.
#[derive(Clone, Debug, Default)]
pub struct SimClock {
    now: Arc<AtomicU64>,
}

impl SimClock {
    /// A clock at t = 0.
    pub fn new() -> SimClock {
        SimClock::default()
    }
    /// Move time forward by `dt`, staying at [`MonotonicNs::MAX`] at the end of time.
    pub fn advance(&self, dt: DurationNs) {
        let step = |t: u64| Some(MonotonicNs::from_ns(t).saturating_add(dt).as_ns());
        // the closure always returns Some: the update cannot fail
        let _ = self
            .now
            .fetch_update(Ordering::SeqCst, Ordering::SeqCst, step);
    }
    /// Set time (never backwards: an earlier instant is ignored).
    pub fn set(&self, t: MonotonicNs) {
        self.now.fetch_max(t.as_ns(), Ordering::SeqCst);
    }
    /// [`SimClock::advance`] by `dt_ns` ns (tests' shorthand).
    pub fn advance_ns(&self, dt_ns: u64) {
        self.advance(DurationNs::from_ns(dt_ns));
    }
    /// [`SimClock::set`] to `t_ns` ns (tests' shorthand).
    pub fn set_ns(&self, t_ns: u64) {
        self.set(MonotonicNs::from_ns(t_ns));
    }
}

impl Clock for SimClock {
    fn now(&self) -> MonotonicNs {
        MonotonicNs::from_ns(self.now.load(Ordering::SeqCst))
    }
    fn sleep_until(&self, deadline: MonotonicNs) {
        self.set(deadline);
    }
}

impl<C: Clock + ?Sized> Clock for Arc<C> {
    fn now(&self) -> MonotonicNs {
        (**self).now()
    }
    fn sleep_until(&self, deadline: MonotonicNs) {
        (**self).sleep_until(deadline)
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
/// is counted once, with the number of periods skipped. At the end of representable time
/// the deadline stays at [`MonotonicNs::MAX`] (it never wraps into the past).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Deadlines {
    period: DurationNs,
    next: MonotonicNs,
    overruns: u64,
    skipped_periods: u64,
}

/// One wake-up at a deadline.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Wake {
    /// The deadline slept to.
    pub deadline: MonotonicNs,
    /// When the sleep returned.
    pub wake: MonotonicNs,
    /// How late the wake-up was (`wake - deadline`, zero if early).
    pub late: DurationNs,
}

/// What [`Deadlines::complete`] found when the work overran.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Overrun {
    /// The first deadline missed (the one after the deadline whose work overran).
    pub missed_deadline: MonotonicNs,
    /// How far past it the work ended.
    pub late: DurationNs,
    /// Deadlines skipped (at least 1).
    pub skipped: u64,
}

impl Deadlines {
    /// First deadline at `first`, then every `period` (zero is taken as 1 ns).
    pub fn starting_at(first: MonotonicNs, period: DurationNs) -> Deadlines {
        Deadlines {
            period: period.max(DurationNs::from_ns(1)),
            next: first,
            overruns: 0,
            skipped_periods: 0,
        }
    }

    /// The deadline the loop waits for next.
    pub fn next(&self) -> MonotonicNs {
        self.next
    }

    /// The period.
    pub fn period(&self) -> DurationNs {
        self.period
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
        clock.sleep_until(self.next);
        let wake = clock.now();
        Wake {
            deadline: self.next,
            wake,
            late: wake.saturating_since(self.next),
        }
    }

    /// Hot path: the work for the current deadline ended at `end`; move to the next
    /// deadline, applying the overrun rule (see the type's docs).
    pub fn complete(&mut self, end: MonotonicNs) -> Option<Overrun> {
        self.next += self.period;
        let late = end.checked_since(self.next)?;
        let missed_deadline = self.next;
        let skipped = late.periods_of(self.period) + 1;
        self.next += self.period * skipped;
        self.overruns += 1;
        self.skipped_periods += skipped;
        Some(Overrun {
            missed_deadline,
            late,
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
        c.sleep_until(MonotonicNs::from_ns(1_000));
        assert_eq!(c.now_ns(), 1_000);
    }

    #[test]
    fn monotonic_sleep_until_reaches_deadline() {
        let c = MonotonicClock;
        let t0 = c.now();
        c.sleep_until(t0 + DurationNs::from_ms(2));
        assert!(c.now() >= t0 + DurationNs::from_ms(2));
    }

    fn t(ns: u64) -> MonotonicNs {
        MonotonicNs::from_ns(ns)
    }
    fn d(ns: u64) -> DurationNs {
        DurationNs::from_ns(ns)
    }

    #[test]
    fn deadlines_on_time_keep_the_grid() {
        let mut dl = Deadlines::starting_at(t(1_000), d(1_000));
        assert_eq!(dl.next(), t(1_000));
        assert_eq!(dl.complete(t(1_500)), None);
        assert_eq!(dl.next(), t(2_000));
        // ending just before the next deadline is on time
        assert_eq!(dl.complete(t(2_999)), None);
        assert_eq!(dl.next(), t(3_000));
        assert_eq!((dl.overruns(), dl.skipped_periods()), (0, 0));
    }

    #[test]
    fn deadlines_count_one_overrun_and_reanchor_on_the_phase() {
        // an odd phase: deadlines at 1_234 + k * 1_000
        let mut dl = Deadlines::starting_at(t(1_234), d(1_000));
        // ending exactly at the next deadline is an overrun (the rule is inclusive)
        assert_eq!(
            dl.complete(t(2_234)),
            Some(Overrun {
                missed_deadline: t(2_234),
                late: d(0),
                skipped: 1
            })
        );
        assert_eq!(dl.next(), t(3_234));
        // work for 3_234 ends at 6_000: 4_234 and 5_234 are missed, back on 6_234
        assert_eq!(
            dl.complete(t(6_000)),
            Some(Overrun {
                missed_deadline: t(4_234),
                late: d(1_766),
                skipped: 2
            })
        );
        assert_eq!(dl.next(), t(6_234));
        assert_eq!(dl.next().as_ns() % 1_000, 234, "phase kept");
        assert_eq!((dl.overruns(), dl.skipped_periods()), (2, 3));
        // and on time again afterwards
        assert_eq!(dl.complete(t(6_300)), None);
        assert_eq!(dl.next(), t(7_234));
    }

    #[test]
    fn deadlines_at_the_end_of_time_stay_there() {
        // raw u64 arithmetic wrapped here: the next deadline became one in the far past
        let mut dl = Deadlines::starting_at(t(u64::MAX - 1_500), d(1_000));
        assert_eq!(dl.complete(t(u64::MAX - 1_400)), None);
        assert_eq!(dl.next(), t(u64::MAX - 500));
        let o = dl.complete(MonotonicNs::MAX).unwrap();
        assert_eq!(o.missed_deadline, MonotonicNs::MAX);
        assert_eq!(o.late, DurationNs::ZERO);
        assert_eq!(dl.next(), MonotonicNs::MAX);
        let mut zero = Deadlines::starting_at(t(0), DurationNs::ZERO);
        assert_eq!(zero.period(), d(1));
        assert_eq!(zero.complete(t(0)), None);
        assert_eq!(zero.next(), t(1));
    }

    #[test]
    fn deadlines_wait_reports_lateness() {
        let c = SimClock::new();
        let dl = Deadlines::starting_at(t(5_000), d(1_000));
        assert_eq!(
            dl.wait(&c),
            Wake {
                deadline: t(5_000),
                wake: t(5_000),
                late: d(0)
            }
        );
        c.set(t(5_700)); // the clock is already past the deadline: no sleep, 700 ns late
        let w = dl.wait(&c);
        assert_eq!((w.wake, w.late), (t(5_700), d(700)));
    }

    #[test]
    fn sim_clock_stays_at_the_end_of_time() {
        let c = SimClock::new();
        c.set(t(u64::MAX - 3));
        c.advance(d(10));
        assert_eq!(c.now(), MonotonicNs::MAX);
    }
}
