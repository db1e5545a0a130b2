//! Fixed-size latency histograms (period jitter, execution time).
//!
//! Averages hide the one late tick that matters, so the loop keeps histograms and
//! reports percentiles (p50, p99, p99.9) and the maximum. The buckets are
//! log-linear, as in HdrHistogram: each power of two of nanoseconds is split into
//! [`SUB_BUCKETS`] equal sub-buckets, so any value is known to within 1/32 (~3 %)
//! of itself from 1 ns to about 18 minutes, in a fixed array recorded into in
//! constant time with no allocation.

use serde::Serialize;

/// Sub-buckets per power of two (relative resolution 1/32).
pub const SUB_BUCKETS: usize = 32;
const SUB_BITS: u32 = 5;
/// Powers of two covered above the linear range (values up to 2^40 ns ~ 18 min).
const OCTAVES: usize = 36;
/// Number of buckets.
pub const BUCKETS: usize = SUB_BUCKETS * (OCTAVES + 1);

/// A latency histogram in nanoseconds.
#[derive(Clone, Debug)]
pub struct Histogram {
    counts: [u32; BUCKETS],
    count: u64,
    max_ns: u64,
    sum_ns: u128,
}

impl Default for Histogram {
    fn default() -> Self {
        Histogram {
            counts: [0; BUCKETS],
            count: 0,
            max_ns: 0,
            sum_ns: 0,
        }
    }
}

/// Upper bounds of the cumulative buckets a summary reports ([`Percentiles::le_counts`]),
/// ns: 10 us to 100 ms in 1-2-5 steps, the range that separates a healthy 1 kHz
/// loop (tens of us) from a host that steals milliseconds. Prometheus's histogram
/// (`vscreen_loop_jitter_seconds` on the operators' page) is exported on these.
pub const LE_BOUNDS_NS: [u64; 14] = [
    10_000,
    20_000,
    50_000,
    100_000,
    200_000,
    500_000,
    1_000_000,
    2_000_000,
    5_000_000,
    10_000_000,
    20_000_000,
    50_000_000,
    100_000_000,
    u64::MAX,
];

/// Percentile summary of a histogram, ns.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct Percentiles {
    /// Samples recorded.
    pub count: u64,
    /// Median, ns.
    pub p50_ns: u64,
    /// 99th percentile, ns.
    pub p99_ns: u64,
    /// 99.9th percentile, ns.
    pub p999_ns: u64,
    /// Largest sample, ns (exact).
    pub max_ns: u64,
    /// Mean, ns.
    pub mean_ns: u64,
    /// Sum of all samples, ns (saturating).
    pub sum_ns: u64,
    /// Samples at or below each bound of [`LE_BOUNDS_NS`] (cumulative). A sample
    /// is counted under a bound when its bucket's upper edge is at or below it, so
    /// a count is exact to the histogram's resolution (1/32 of the bound).
    pub le_counts: [u64; LE_BOUNDS_NS.len()],
}

fn bucket_of(v: u64) -> usize {
    if v < SUB_BUCKETS as u64 {
        return v as usize;
    }
    // Position of the top bit; values in [2^k, 2^(k+1)) with k >= SUB_BITS.
    let k = 63 - v.leading_zeros();
    let octave = (k - SUB_BITS + 1) as usize;
    if octave > OCTAVES {
        return BUCKETS - 1;
    }
    let sub = ((v >> (k - SUB_BITS)) as usize) & (SUB_BUCKETS - 1);
    octave * SUB_BUCKETS + sub
}

/// Largest value that falls in bucket `b` (percentiles report this upper edge,
/// so they never understate a latency).
fn bucket_upper(b: usize) -> u64 {
    let octave = b / SUB_BUCKETS;
    let sub = (b % SUB_BUCKETS) as u64;
    if octave == 0 {
        return sub;
    }
    let shift = octave as u32 - 1;
    let lo = (SUB_BUCKETS as u64 + sub) << shift;
    lo + (1u64 << shift) - 1
}

impl Histogram {
    /// An empty histogram.
    pub fn new() -> Histogram {
        Histogram::default()
    }

    /// Hot path: record one sample, ns. Constant time, no allocation.
    pub fn record(&mut self, v_ns: u64) {
        let b = bucket_of(v_ns);
        self.counts[b] = self.counts[b].saturating_add(1);
        self.count += 1;
        self.sum_ns += v_ns as u128;
        if v_ns > self.max_ns {
            self.max_ns = v_ns;
        }
    }

    /// Samples recorded.
    pub fn count(&self) -> u64 {
        self.count
    }

    /// Largest sample, ns.
    pub fn max_ns(&self) -> u64 {
        self.max_ns
    }

    /// The value at quantile `q` in [0, 1] (upper edge of its bucket, never above the max).
    /// 0 for an empty histogram.
    pub fn quantile_ns(&self, q: f64) -> u64 {
        if self.count == 0 {
            return 0;
        }
        let q = if q.is_finite() {
            q.clamp(0.0, 1.0)
        } else {
            1.0
        };
        // Rank of the sample at quantile q (1-based, ceil), at least 1.
        let rank = ((q * self.count as f64).ceil() as u64).max(1);
        let mut seen = 0u64;
        for (b, &c) in self.counts.iter().enumerate() {
            seen += c as u64;
            if seen >= rank {
                return bucket_upper(b).min(self.max_ns);
            }
        }
        self.max_ns
    }

    /// Samples whose bucket lies at or below `bound_ns` (see [`Percentiles::le_counts`]).
    pub fn count_le(&self, bound_ns: u64) -> u64 {
        if bound_ns == u64::MAX {
            return self.count;
        }
        self.counts
            .iter()
            .enumerate()
            .take_while(|&(b, _)| bucket_upper(b) <= bound_ns)
            .map(|(_, &c)| c as u64)
            .sum()
    }

    /// p50, p99, p99.9, max, mean and the cumulative counts. Scans the buckets:
    /// call it off the hot path or at a low rate (the status reader does).
    pub fn percentiles(&self) -> Percentiles {
        Percentiles {
            sum_ns: u64::try_from(self.sum_ns).unwrap_or(u64::MAX),
            le_counts: LE_BOUNDS_NS.map(|b| self.count_le(b)),
            count: self.count,
            p50_ns: self.quantile_ns(0.50),
            p99_ns: self.quantile_ns(0.99),
            p999_ns: self.quantile_ns(0.999),
            max_ns: self.max_ns,
            mean_ns: if self.count == 0 {
                0
            } else {
                (self.sum_ns / self.count as u128) as u64
            },
        }
    }

    /// Forget everything.
    pub fn reset(&mut self) {
        *self = Histogram::default();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn buckets_are_monotonic_and_cover_values() {
        let mut prev = 0;
        for v in (0..100_000u64).chain([1 << 20, 1 << 30, 1 << 39, u64::MAX]) {
            let b = bucket_of(v);
            assert!(b >= prev || v > 100_000, "bucket went back at {v}");
            prev = b;
            if b < BUCKETS - 1 {
                assert!(bucket_upper(b) >= v, "upper edge of {b} below {v}");
                // Resolution: the bucket's upper edge is within 1/32 of the value.
                assert!(bucket_upper(b) - v <= v / 32 + 1, "bucket too wide at {v}");
            }
        }
    }

    #[test]
    fn percentiles_of_uniform_ramp() {
        let mut h = Histogram::new();
        for v in 1..=10_000u64 {
            h.record(v * 100); // 100 ns .. 1 ms
        }
        let p = h.percentiles();
        assert_eq!(p.count, 10_000);
        assert_eq!(p.max_ns, 1_000_000);
        let within = |got: u64, want: u64| (got as f64 - want as f64).abs() <= want as f64 * 0.04;
        assert!(within(p.p50_ns, 500_000), "p50 {}", p.p50_ns);
        assert!(within(p.p99_ns, 990_000), "p99 {}", p.p99_ns);
        assert!(within(p.p999_ns, 999_000), "p99.9 {}", p.p999_ns);
        assert!(within(p.mean_ns, 500_050));
    }

    #[test]
    fn empty_and_single() {
        let mut h = Histogram::new();
        assert_eq!(h.percentiles(), Percentiles::default());
        h.record(7);
        let p = h.percentiles();
        assert_eq!((p.p50_ns, p.p99_ns, p.max_ns), (7, 7, 7));
        h.reset();
        assert_eq!(h.count(), 0);
    }

    #[test]
    fn cumulative_counts_at_the_bounds() {
        let mut h = Histogram::new();
        // 3 samples of 5 us, 2 of 150 us, 1 of 3 ms, 1 of 1 s
        for v in [
            5_000,
            5_000,
            5_000,
            150_000,
            150_000,
            3_000_000,
            1_000_000_000,
        ] {
            h.record(v);
        }
        let p = h.percentiles();
        assert_eq!(p.le_counts, [3, 3, 3, 3, 5, 5, 5, 5, 6, 6, 6, 6, 6, 7]);
        assert_eq!(p.sum_ns, 1_003_315_000);
        // a sample just above a bound is not counted under it
        let mut h = Histogram::new();
        h.record(100_500);
        assert_eq!(h.count_le(100_000), 0);
        assert_eq!(h.count_le(200_000), 1);
    }

    #[test]
    fn one_outlier_shows_in_max_not_p99() {
        let mut h = Histogram::new();
        for _ in 0..10_000 {
            h.record(1_000);
        }
        h.record(5_000_000);
        let p = h.percentiles();
        assert!(p.p99_ns <= 1_031);
        assert_eq!(p.max_ns, 5_000_000);
    }
}
