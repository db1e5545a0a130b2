//! The crank encoder and the drive's position/velocity estimator.
//!
//! A real ODrive never sees the shaft angle: it reads an encoder with a finite number
//! of counts per revolution (CPR) and runs a phase-locked loop (PLL) on the counts to
//! get a smooth position and a velocity estimate. What goes out on the bus in
//! `Get_Encoder_Estimates` is the PLL's output, not the true motion. This module
//! reproduces that chain:
//!
//! 1. true crank angle `q_rad` (+ optional seeded Gaussian noise, in counts) →
//! 2. quantized count `floor(q / 2π · CPR)`: the position resolution is `2π / CPR` rad →
//! 3. a second-order tracking PLL like ODrive's encoder estimator:
//!    `pos += dt·vel; e = meas − pos; pos += dt·kp·e; vel += dt·ki·e` with
//!    `kp = 2·bw`, `ki = kp²/4` (critically damped), where `bw` is ODrive's
//!    `encoder.config.bandwidth` (default 1000 rad/s). Like ODrive, a velocity below
//!    `0.5·dt·ki` (one count's worth of integrator step) snaps to zero.
//!
//! The PLL is a type-2 loop: it follows a constant velocity with zero steady-state
//! error. Under a constant acceleration `a` its position estimate lags by `a / ki =
//! 4a / bw²` (4e-6 turn per turn/s² at 1000 rad/s) and its velocity estimate by
//! `kp·a / ki = 2a / bw`: the reported velocity is the true one of `2 / bw` = 2 ms ago at
//! the default bandwidth (tested). A controller that differentiates these estimates sees
//! that lag, as it would on the bench.
//!
//! Position is reported in turns relative to q = 0 (an absolute encoder mounted on R1,
//! zero at q = 0, counting positive with q), velocity in turns/s, plus the whole
//! turns the drive had already counted when the simulation started
//! ([`Encoder::with_start_turns`]: a drive that has run for weeks). The estimate is
//! kept in f64 here; what goes on the wire is its float32 (the plant rounds it, as
//! ODrive sends it), so the wire value degrades with the count exactly as ODrive's
//! does: at 1e7 turns its resolution is a whole turn. The raw count is also kept as
//! ODrive keeps it (fw-v0.5.6 `encoder.cpp:762-764`): `shadow_count` an `int32` that
//! wraps, `count_in_cpr` the count modulo CPR.

use crate::prng::SplitMix64;
use std::f64::consts::TAU;

/// The encoder plus the drive's PLL estimator.
#[derive(Clone, Debug)]
pub struct Encoder {
    cpr: u32,
    kp_per_s: f64,
    ki_per_s2: f64,
    noise_counts_std: f64,
    rng: SplitMix64,
    frozen: bool,
    /// Last count read from the (possibly frozen) encoder, start turns included.
    count: i64,
    /// The drive's count at q = 0: start turns x CPR.
    offset_counts: i64,
    /// PLL position estimate, counts (continuous).
    pos_est_counts: f64,
    /// PLL velocity estimate, counts/s.
    vel_est_counts_s: f64,
}

impl Encoder {
    /// An encoder with `cpr` counts per revolution, PLL bandwidth `bandwidth_rad_s`,
    /// Gaussian position noise of `noise_counts_std` counts (0 for none) from a
    /// generator seeded with `seed`, initialised (locked) at crank angle `q_rad` at rest.
    pub fn new(
        cpr: u32,
        bandwidth_rad_s: f64,
        noise_counts_std: f64,
        seed: u64,
        q_rad: f64,
    ) -> Encoder {
        let kp = 2.0 * bandwidth_rad_s;
        let mut e = Encoder {
            cpr,
            kp_per_s: kp,
            ki_per_s2: 0.25 * kp * kp,
            noise_counts_std,
            rng: SplitMix64::new(seed),
            frozen: false,
            count: 0,
            offset_counts: 0,
            pos_est_counts: 0.0,
            vel_est_counts_s: 0.0,
        };
        e.count = e.quantize(q_rad);
        e.pos_est_counts = e.count as f64;
        e
    }

    /// The drive had counted `turns` whole turns (rounded to a count) before q = 0:
    /// its linear position and `shadow_count` start there.
    pub fn with_start_turns(mut self, turns: f64) -> Encoder {
        let offset = (turns * self.cpr as f64).round() as i64;
        self.count += offset - self.offset_counts;
        self.pos_est_counts += (offset - self.offset_counts) as f64;
        self.offset_counts = offset;
        self
    }

    /// `shadow_count` as ODrive reports it in Get_Encoder_Count: the linear count as a
    /// wrapping `int32` (fw-v0.5.6 `encoder.cpp:762`, `can_simple.cpp`
    /// `get_encoder_count_callback`).
    pub fn shadow_count(&self) -> i32 {
        self.count as i32
    }

    /// `count_in_cpr`: the count modulo CPR, in `[0, CPR)` (fw-v0.5.6 `encoder.cpp:763-764`).
    pub fn count_in_cpr(&self) -> i32 {
        self.count.rem_euclid(self.cpr as i64) as i32
    }

    /// Re-lock the estimator at `q_rad`, velocity zero (what a reboot does).
    pub fn reset(&mut self, q_rad: f64) {
        self.count = self.quantize(q_rad);
        self.pos_est_counts = self.count as f64;
        self.vel_est_counts_s = 0.0;
    }

    /// Counts per revolution.
    pub fn cpr(&self) -> u32 {
        self.cpr
    }

    /// The position resolution: one count, in radians (`2π / CPR`).
    pub fn resolution_rad(&self) -> f64 {
        TAU / self.cpr as f64
    }

    /// The raw count the encoder reports for crank angle `q_rad` (noise-free): `floor(q/2π·CPR)`.
    pub fn count_for(&self, q_rad: f64) -> i64 {
        (q_rad / TAU * self.cpr as f64).floor() as i64 + self.offset_counts
    }

    fn quantize(&mut self, q_rad: f64) -> i64 {
        let mut counts = q_rad / TAU * self.cpr as f64;
        if self.noise_counts_std > 0.0 {
            counts += self.noise_counts_std * self.rng.next_normal();
        }
        counts.floor() as i64 + self.offset_counts
    }

    /// Freeze (true) or release (false) the encoder: frozen, it keeps reporting the
    /// last count (a loose coupling, a dead read head), and the PLL's velocity decays to zero.
    pub fn set_frozen(&mut self, frozen: bool) {
        self.frozen = frozen;
    }

    /// True while frozen.
    pub fn is_frozen(&self) -> bool {
        self.frozen
    }

    /// Read the encoder at the true angle `q_rad` and advance the PLL by `dt_s`.
    pub fn update(&mut self, q_rad: f64, dt_s: f64) {
        if !self.frozen {
            self.count = self.quantize(q_rad);
        }
        self.pos_est_counts += dt_s * self.vel_est_counts_s;
        let err = self.count as f64 - self.pos_est_counts;
        self.pos_est_counts += dt_s * self.kp_per_s * err;
        self.vel_est_counts_s += dt_s * self.ki_per_s2 * err;
        // ODrive: below one integrator step the velocity is noise; report exactly zero.
        if self.vel_est_counts_s.abs() < 0.5 * dt_s * self.ki_per_s2 {
            self.vel_est_counts_s = 0.0;
        }
    }

    /// Last raw count read (what `shadow_count` shows on an ODrive).
    pub fn count(&self) -> i64 {
        self.count
    }

    /// The raw count as an angle, rad (quantized to [`Encoder::resolution_rad`]; the
    /// start turns are not included).
    pub fn count_rad(&self) -> f64 {
        (self.count - self.offset_counts) as f64 * self.resolution_rad()
    }

    /// PLL position estimate, turns.
    pub fn pos_estimate_turns(&self) -> f64 {
        self.pos_est_counts / self.cpr as f64
    }

    /// PLL velocity estimate, turns/s.
    pub fn vel_estimate_turn_s(&self) -> f64 {
        self.vel_est_counts_s / self.cpr as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantization_step_is_two_pi_over_cpr() {
        let e = Encoder::new(16384, 1000.0, 0.0, 1, 0.0);
        assert!((e.resolution_rad() - TAU / 16384.0).abs() < 1e-15);
        // Angles just either side of one count boundary give adjacent counts.
        let step = e.resolution_rad();
        let q = 100.0 * step;
        assert_eq!(e.count_for(q + 1e-9), 100);
        assert_eq!(e.count_for(q - 1e-9), 99);
        assert_eq!(e.count_for(q + step - 1e-9), 100);
        // Sweeping through one turn visits every count once.
        let mut distinct = std::collections::BTreeSet::new();
        for i in 0..(16384 * 4) {
            distinct.insert(e.count_for(i as f64 * step / 4.0 + step / 8.0));
        }
        assert_eq!(distinct.len(), 16384);
    }

    #[test]
    fn pll_tracks_constant_velocity_without_steady_error() {
        let mut e = Encoder::new(16384, 1000.0, 0.0, 1, 0.0);
        let w_rad_s = 10.0;
        let dt = 1e-4;
        for i in 1..=5000 {
            e.update(w_rad_s * i as f64 * dt, dt);
        }
        let v_true = w_rad_s / TAU;
        assert!(
            (e.vel_estimate_turn_s() - v_true).abs() / v_true < 2e-3,
            "{}",
            e.vel_estimate_turn_s()
        );
        let p_true = w_rad_s * 0.5 / TAU;
        // Within two counts of the truth (quantization plus floor bias).
        assert!((e.pos_estimate_turns() - p_true).abs() < 2.0 / 16384.0);
    }

    #[test]
    fn pll_velocity_lags_a_step_with_time_constant_near_one_over_bandwidth() {
        let mut e = Encoder::new(1 << 20, 1000.0, 0.0, 1, 0.0);
        let dt = 1e-4;
        let w = 20.0;
        let mut q = 0.0;
        // After 0.2 ms the estimate is well short of the new speed; after 10 ms it has it.
        for _ in 0..2 {
            q += w * dt;
            e.update(q, dt);
        }
        assert!(e.vel_estimate_turn_s() < 0.6 * w / TAU);
        for _ in 0..98 {
            q += w * dt;
            e.update(q, dt);
        }
        assert!((e.vel_estimate_turn_s() - w / TAU).abs() < 0.01 * w / TAU);
    }

    #[test]
    fn velocity_lags_a_constant_acceleration_by_two_over_bandwidth() {
        let bw = 1000.0;
        let mut e = Encoder::new(1 << 24, bw, 0.0, 1, 0.0);
        let dt = 1e-4;
        let a = 50.0; // rad/s^2
        let mut t = 0.0;
        for _ in 0..2000 {
            t += dt;
            e.update(0.5 * a * t * t, dt);
        }
        let v_true = a * t / TAU;
        let lag_s = (v_true - e.vel_estimate_turn_s()) / (a / TAU);
        // 2/bw = 2 ms; the discrete loop at 10 kHz and the quantization move it a little.
        assert!((lag_s - 2.0 / bw).abs() < 0.2e-3, "lag {lag_s} s");
    }

    #[test]
    fn frozen_encoder_holds_count_and_velocity_goes_to_zero() {
        let mut e = Encoder::new(16384, 1000.0, 0.0, 1, 0.0);
        let dt = 1e-4;
        for i in 1..=1000 {
            e.update(10.0 * i as f64 * dt, dt);
        }
        e.set_frozen(true);
        let held = e.count();
        for i in 1001..=3000 {
            e.update(10.0 * i as f64 * dt, dt);
        }
        assert_eq!(e.count(), held);
        assert_eq!(e.vel_estimate_turn_s(), 0.0);
    }

    #[test]
    fn noise_is_seeded_and_reproducible() {
        let run = |seed| {
            let mut e = Encoder::new(16384, 1000.0, 3.0, seed, 1.0);
            (0..50)
                .map(|_| {
                    e.update(1.0, 1e-4);
                    e.count()
                })
                .collect::<Vec<_>>()
        };
        assert_eq!(run(5), run(5));
        assert_ne!(run(5), run(6));
    }
}
