//! A tiny seeded pseudo-random generator (SplitMix64), so that noise and random faults
//! are reproducible from a seed without pulling in the `rand` crate. The bit source is
//! the model crate's [`vscreen_model::optimize::SplitMix64`] (the one the mass
//! optimizer uses); this wrapper adds the draws the plant needs (chance, normal).
//!
//! SplitMix64 (Steele, Lea, Flood 2014) passes BigCrush, needs one `u64` of state and
//! a handful of instructions per draw: more than enough for measurement noise and for
//! deciding whether to drop a frame. It is *not* cryptographic.

/// SplitMix64 generator. The same seed always gives the same sequence.
#[derive(Clone, Debug)]
pub struct SplitMix64 {
    bits: vscreen_model::optimize::SplitMix64,
    /// A spare standard-normal draw from the last Box-Muller pair.
    spare_normal: Option<f64>,
}

impl SplitMix64 {
    /// A generator seeded with `seed` (any value, including 0, is fine).
    pub fn new(seed: u64) -> SplitMix64 {
        SplitMix64 {
            bits: vscreen_model::optimize::SplitMix64::new(seed),
            spare_normal: None,
        }
    }

    /// The next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.bits.next_u64()
    }

    /// Uniform in [0, 1), 53 bits of precision.
    pub fn next_f64(&mut self) -> f64 {
        self.bits.next_f64()
    }

    /// True with probability `p` (clamped to [0, 1]).
    pub fn chance(&mut self, p: f64) -> bool {
        if p <= 0.0 {
            return false;
        }
        self.next_f64() < p
    }

    /// Uniform integer in `0..n` (`n` > 0; returns 0 for `n` = 0).
    pub fn below(&mut self, n: u64) -> u64 {
        if n == 0 {
            0
        } else {
            // Multiply-shift: unbiased enough for fault injection (bias < n / 2^64).
            ((self.next_u64() as u128 * n as u128) >> 64) as u64
        }
    }

    /// A standard normal draw (mean 0, standard deviation 1), Box-Muller.
    pub fn next_normal(&mut self) -> f64 {
        if let Some(z) = self.spare_normal.take() {
            return z;
        }
        // 1 - u keeps the argument of ln in (0, 1].
        let u1 = 1.0 - self.next_f64();
        let u2 = self.next_f64();
        let r = (-2.0 * u1.ln()).sqrt();
        let (s, c) = (2.0 * std::f64::consts::PI * u2).sin_cos();
        self.spare_normal = Some(r * s);
        r * c
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_seed_same_sequence_different_seed_differs() {
        let mut a = SplitMix64::new(42);
        let mut b = SplitMix64::new(42);
        let mut c = SplitMix64::new(43);
        let xa: Vec<u64> = (0..8).map(|_| a.next_u64()).collect();
        let xb: Vec<u64> = (0..8).map(|_| b.next_u64()).collect();
        let xc: Vec<u64> = (0..8).map(|_| c.next_u64()).collect();
        assert_eq!(xa, xb);
        assert_ne!(xa, xc);
    }

    #[test]
    fn normal_draws_have_unit_variance() {
        let mut g = SplitMix64::new(7);
        let n = 20_000;
        let xs: Vec<f64> = (0..n).map(|_| g.next_normal()).collect();
        let mean = xs.iter().sum::<f64>() / n as f64;
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n as f64;
        // Standard error of the mean is 1/sqrt(n) ~ 0.007; of the variance ~ 0.01.
        assert!(mean.abs() < 0.03, "mean {mean}");
        assert!((var - 1.0).abs() < 0.05, "variance {var}");
    }

    #[test]
    fn chance_matches_probability() {
        let mut g = SplitMix64::new(1);
        let hits = (0..100_000).filter(|_| g.chance(0.1)).count();
        assert!((9_000..11_000).contains(&hits), "hits {hits}");
        assert!(!g.chance(0.0));
        assert!((0..100).all(|_| g.below(5) < 5));
    }
}
