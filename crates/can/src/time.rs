//! Time as types: a point on a monotonic clock ([`MonotonicNs`]) and a span of time
//! ([`DurationNs`]), both whole nanoseconds in a `u64` (584 years), both `Copy` and
//! free: `#[repr(transparent)]`, every operation a few integer instructions, nothing
//! allocates (the loop's tick uses them).
//!
//! Why not raw `u64`: a deadline and a period were both `u64` and mixed freely (an
//! instant added to an instant, an instant passed for a period), and `a - b` of two
//! instants wrapped to 584 years when `b` was later. Here only the meaningful
//! combinations exist (instant + span, instant - instant = span, span * count), and
//! none can wrap: an instant moved past the end of `u64` stays at [`MonotonicNs::MAX`]
//! (a deadline that never comes, never one in the past), and the span between an
//! instant and a later one is zero ([`MonotonicNs::saturating_since`]) or `None`
//! ([`MonotonicNs::checked_since`]), never 584 years. The `checked_*` forms say
//! when it happened.

use core::ops::{Add, AddAssign, Mul};

/// Nanoseconds per second.
const NS_PER_S: u64 = 1_000_000_000;

/// A point in time on a monotonic clock, ns since the clock's (arbitrary) epoch.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, PartialOrd, Ord, Hash)]
#[repr(transparent)]
pub struct MonotonicNs(u64);

/// A span of time, ns.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, PartialOrd, Ord, Hash)]
#[repr(transparent)]
pub struct DurationNs(u64);

impl MonotonicNs {
    /// The clock's epoch.
    pub const ZERO: MonotonicNs = MonotonicNs(0);
    /// The end of representable time: where an instant moved too far stays.
    pub const MAX: MonotonicNs = MonotonicNs(u64::MAX);

    /// The instant `ns` nanoseconds after the epoch.
    pub const fn from_ns(ns: u64) -> MonotonicNs {
        MonotonicNs(ns)
    }

    /// Nanoseconds since the epoch (for code that still counts in raw `u64`).
    pub const fn as_ns(self) -> u64 {
        self.0
    }

    /// The span from `earlier` to `self`; `None` when `earlier` is later.
    pub const fn checked_since(self, earlier: MonotonicNs) -> Option<DurationNs> {
        match self.0.checked_sub(earlier.0) {
            Some(d) => Some(DurationNs(d)),
            None => None,
        }
    }

    /// The span from `earlier` to `self`; zero when `earlier` is later (a clock read
    /// before a deadline is "not late", not 584 years late).
    pub const fn saturating_since(self, earlier: MonotonicNs) -> DurationNs {
        DurationNs(self.0.saturating_sub(earlier.0))
    }

    /// `self + d`; `None` past the end of representable time.
    pub const fn checked_add(self, d: DurationNs) -> Option<MonotonicNs> {
        match self.0.checked_add(d.0) {
            Some(t) => Some(MonotonicNs(t)),
            None => None,
        }
    }

    /// `self + d`, staying at [`MonotonicNs::MAX`] past the end of representable time.
    pub const fn saturating_add(self, d: DurationNs) -> MonotonicNs {
        MonotonicNs(self.0.saturating_add(d.0))
    }

    /// `self - d`, staying at the epoch before it.
    pub const fn saturating_sub(self, d: DurationNs) -> MonotonicNs {
        MonotonicNs(self.0.saturating_sub(d.0))
    }
}

/// Instant + span: saturating at [`MonotonicNs::MAX`] (see the module docs).
impl Add<DurationNs> for MonotonicNs {
    type Output = MonotonicNs;
    fn add(self, d: DurationNs) -> MonotonicNs {
        self.saturating_add(d)
    }
}

impl AddAssign<DurationNs> for MonotonicNs {
    fn add_assign(&mut self, d: DurationNs) {
        *self = self.saturating_add(d);
    }
}

impl DurationNs {
    /// No time.
    pub const ZERO: DurationNs = DurationNs(0);
    /// The longest representable span.
    pub const MAX: DurationNs = DurationNs(u64::MAX);

    /// `ns` nanoseconds.
    pub const fn from_ns(ns: u64) -> DurationNs {
        DurationNs(ns)
    }

    /// `us` microseconds, saturating.
    pub const fn from_us(us: u64) -> DurationNs {
        DurationNs(us.saturating_mul(1_000))
    }

    /// `ms` milliseconds, saturating.
    pub const fn from_ms(ms: u64) -> DurationNs {
        DurationNs(ms.saturating_mul(1_000_000))
    }

    /// `s` seconds, rounded to the nearest ns; negative and NaN are zero, too large is
    /// [`DurationNs::MAX`] (Rust's float-to-int cast saturates).
    pub fn from_secs_f64(s: f64) -> DurationNs {
        DurationNs((s * NS_PER_S as f64).round() as u64)
    }

    /// Nanoseconds (for code that still counts in raw `u64`).
    pub const fn as_ns(self) -> u64 {
        self.0
    }

    /// Seconds.
    pub fn as_secs_f64(self) -> f64 {
        self.0 as f64 * 1e-9
    }

    /// `self + other`; `None` on overflow.
    pub const fn checked_add(self, other: DurationNs) -> Option<DurationNs> {
        match self.0.checked_add(other.0) {
            Some(d) => Some(DurationNs(d)),
            None => None,
        }
    }

    /// `self * n`; `None` on overflow.
    pub const fn checked_mul(self, n: u64) -> Option<DurationNs> {
        match self.0.checked_mul(n) {
            Some(d) => Some(DurationNs(d)),
            None => None,
        }
    }

    /// How many whole `period`s fit in `self` (a zero period is taken as 1 ns).
    pub const fn periods_of(self, period: DurationNs) -> u64 {
        let p = if period.0 == 0 { 1 } else { period.0 };
        self.0 / p
    }

    /// The larger of the two.
    pub const fn max(self, other: DurationNs) -> DurationNs {
        if self.0 >= other.0 {
            self
        } else {
            other
        }
    }
}

/// Span + span: saturating at [`DurationNs::MAX`].
impl Add for DurationNs {
    type Output = DurationNs;
    fn add(self, other: DurationNs) -> DurationNs {
        DurationNs(self.0.saturating_add(other.0))
    }
}

/// Span * count: saturating at [`DurationNs::MAX`].
impl Mul<u64> for DurationNs {
    type Output = DurationNs;
    fn mul(self, n: u64) -> DurationNs {
        DurationNs(self.0.saturating_mul(n))
    }
}

impl From<DurationNs> for core::time::Duration {
    fn from(d: DurationNs) -> core::time::Duration {
        core::time::Duration::from_nanos(d.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_instant_never_wraps() {
        let near_end = MonotonicNs::from_ns(u64::MAX - 5);
        assert_eq!(near_end + DurationNs::from_ns(10), MonotonicNs::MAX);
        assert_eq!(near_end.checked_add(DurationNs::from_ns(10)), None);
        assert_eq!(
            near_end.checked_add(DurationNs::from_ns(5)),
            Some(MonotonicNs::MAX)
        );
        let mut t = near_end;
        t += DurationNs::MAX;
        assert_eq!(t, MonotonicNs::MAX);
        assert_eq!(
            MonotonicNs::from_ns(3).saturating_sub(DurationNs::from_ns(5)),
            MonotonicNs::ZERO
        );
    }

    #[test]
    fn the_span_to_a_later_instant_is_zero_or_none_never_huge() {
        let a = MonotonicNs::from_ns(1_000);
        let b = MonotonicNs::from_ns(1_700);
        assert_eq!(b.saturating_since(a), DurationNs::from_ns(700));
        assert_eq!(b.checked_since(a), Some(DurationNs::from_ns(700)));
        assert_eq!(a.saturating_since(b), DurationNs::ZERO);
        assert_eq!(a.checked_since(b), None);
    }

    #[test]
    fn spans_saturate_and_count_periods() {
        let p = DurationNs::from_us(250);
        assert_eq!(p.as_ns(), 250_000);
        assert_eq!(p * 4, DurationNs::from_ms(1));
        assert_eq!(p * u64::MAX, DurationNs::MAX);
        assert_eq!(p.checked_mul(u64::MAX), None);
        assert_eq!(DurationNs::MAX + p, DurationNs::MAX);
        assert_eq!(DurationNs::MAX.checked_add(p), None);
        assert_eq!(DurationNs::from_ms(1).periods_of(p), 4);
        assert_eq!(DurationNs::from_ns(999).periods_of(DurationNs::ZERO), 999);
        assert_eq!(DurationNs::from_secs_f64(1e-3), DurationNs::from_ms(1));
        assert_eq!(DurationNs::from_secs_f64(-1.0), DurationNs::ZERO);
        assert_eq!(DurationNs::from_secs_f64(f64::NAN), DurationNs::ZERO);
        assert_eq!(DurationNs::from_secs_f64(1e30), DurationNs::MAX);
        assert_eq!(DurationNs::from_ms(1).as_secs_f64(), 1e-3);
        assert_eq!(
            core::time::Duration::from(DurationNs::from_ms(2)),
            core::time::Duration::from_millis(2)
        );
    }
}
