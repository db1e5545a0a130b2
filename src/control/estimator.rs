//! Crank-state estimator: the drive's encoder estimate to the crank's (q, qd) now.
//!
//! The drive broadcasts its encoder estimate (position in motor turns, velocity in
//! motor turns/s) every millisecond or so. By the time the loop uses it, the
//! sample is a fraction of a period old; at 30 rad/s, 0.5 ms is 15 mrad of crank
//! angle, enough to put the table profile and the feedforward off phase. The
//! estimator maps the sample to the crank through the gear ratio, the direction
//! and the zero offset, then carries it forward to the present with the model's
//! acceleration under the torque that was being commanded (the prediction the
//! previous tick made).
//!
//! # A crank angle that never degrades
//! ODrive's Pos_Estimate is a float32 that grows without bound (0.5.x sends
//! `pos_estimate_linear`, `can_simple.cpp` `get_encoder_estimates_callback`): its
//! resolution is 1/128 turn at 2^16 turns (3.6 h at 5 Hz), 1/8 turn at 2^20 and a
//! whole turn at 2^24 (39 days). A screen runs for weeks, so the estimator never
//! uses the drive's turn count: it takes only the angle within one crank turn from
//! each sample (`pos mod gear_ratio`) and counts the crank turns itself, in an
//! integer, from wrap-arounds between consecutive samples (at most half a crank
//! turn apart: 500 turn/s at a 1 ms encoder period). The angle it reports is
//! `2 pi (turns + p / gear_ratio)`, small from the daemon's start and exact to f64.
//! That is exact only if the drive's value within the turn is: on 0.6.x set the
//! drive's circular position mapping so that Pos_Estimate stays in
//! `[0, gear_ratio)` turns (its float32 resolution there is 2^-24 of the range);
//! on a drive left linear the angle within the turn is as coarse as the float32
//! at the drive's total count. The README's settings table names the setting per
//! firmware line.
//!
//! # Firmware 0.5.x: the exact counts
//! fw-v0.5.6 has no circular CAN value (it sends `pos_estimate_linear` whatever
//! `circular_setpoints` says), but it has Get_Encoder_Count (0x0A,
//! `can_simple.cpp:262-272`, broadcast at `axis0.config.can.encoder_count_rate_ms`):
//! `shadow_count`, the linear count as an `int32` that wraps (`encoder.cpp:762`), and
//! `count_in_cpr`, the count within one motor turn in `[0, cpr)` (`encoder.cpp:763-764`).
//! Both are exact integers. On 0.5.x the daemon takes the position from them
//! ([`CrankEstimator::on_count`]) and only the velocity from Get_Encoder_Estimates
//! ([`CrankEstimator::on_velocity`]; a float32 velocity does not degrade with time):
//! - the motor's whole turns are followed in an `i64` from `shadow_count`'s differences
//!   taken with wrapping arithmetic (exact while consecutive counts are less than 2^31
//!   apart: days at any speed this machine reaches);
//! - the angle within the motor turn is `count_in_cpr / cpr`, exact however long the
//!   drive has run. The two move by the same delta in the firmware (`encoder.cpp:762-763`),
//!   so `linear - count_in_cpr` is a whole number of turns; it is rounded to the nearest
//!   one, which also absorbs an index or absolute-encoder offset below half a turn.
//!
//! The start is taken from the first `shadow_count` as the drive's count since boot. With a
//! gear (`gear_ratio != 1`) the crank's phase at the daemon's start is its whole motor turns
//! modulo the ratio, so it is right only while `shadow_count` has not wrapped since the drive's
//! boot (2^31 counts: 262 144 turns at 8192 CPR) or when `cpr * gear_ratio` divides 2^32; a
//! direct drive (ratio 1) needs only `count_in_cpr` and is always exact.

use super::params::EncoderConfig;
use core::f64::consts::TAU;

/// One encoder estimate as the drive sent it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EncoderSample {
    /// Motor position, turns.
    pub pos_turns: f64,
    /// Motor velocity, turns/s.
    pub vel_turns_s: f64,
    /// When it arrived, loop clock ns.
    pub rx_ns: u64,
}

/// One Get_Encoder_Count as the drive sent it (firmware 0.5.x).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct EncoderCountSample {
    /// Linear count, a wrapping `int32`.
    pub shadow_count: i32,
    /// Count within the motor turn, `[0, cpr)`.
    pub count_in_cpr: i32,
    /// When it arrived, loop clock ns.
    pub rx_ns: u64,
}

/// Why a count sample was refused.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CountError {
    /// `count_in_cpr` outside `[0, encoder.cpr)`: the configured CPR is not the drive's.
    OutOfRange,
}

/// A count arriving this soon after the estimates was sent with them (one drive pass;
/// frame times are 0.14 ms at 1 Mbit/s, 1.1 ms at 125 kbit/s), ns.
pub const PAIRED_WITHIN_NS: u64 = 500_000;

/// The count stream's state (0.5.x).
#[derive(Clone, Copy, Debug)]
struct CountTrack {
    prev_shadow: i32,
    /// The drive's linear count, unwrapped, since its first sample.
    linear: i64,
    rx_ns: u64,
}

/// The crank's estimated state at a given time.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct CrankState {
    /// Crank angle, rad (continuous, not wrapped).
    pub q_rad: f64,
    /// Crank speed, rad/s.
    pub qd_rad_s: f64,
    /// Age of the sample it was carried forward from, ns.
    pub age_ns: u64,
}

/// Longest age the estimator extrapolates over, s. Beyond it the sample is held
/// as is: the silent-encoder fault is the right answer, not a long extrapolation.
pub const MAX_COMPENSATED_AGE_S: f64 = 0.005;

impl EncoderConfig {
    /// Hot path: crank (q, qd) from the motor's (turns, turns/s).
    pub fn crank_from_motor(&self, pos_turns: f64, vel_turns_s: f64) -> (f64, f64) {
        let k = self.direction as f64 * TAU / self.gear_ratio;
        (self.zero_offset_rad + k * pos_turns, k * vel_turns_s)
    }

    /// Hot path: the motor torque (N*m) that gives crank torque `tau_crank_nm`.
    pub fn motor_torque_nm(&self, tau_crank_nm: f64) -> f64 {
        self.direction as f64 * tau_crank_nm / self.gear_ratio
    }
}

/// Keeps the newest encoder sample and estimates the crank state from it.
#[derive(Clone, Copy, Debug)]
pub struct CrankEstimator {
    cfg: EncoderConfig,
    last: Option<EncoderSample>,
    /// Whole crank turns counted since the first sample.
    crank_turns: i64,
    /// The previous sample's position within the crank turn, motor turns in `[0, gear_ratio)`.
    prev_in_turn: Option<f64>,
    /// 0.5.x: the counts followed so far (None until the first, or on 0.6.x).
    counts: Option<CountTrack>,
    /// 0.5.x: the newest velocity (turns/s) and when it arrived, ns.
    velocity: Option<(f64, u64)>,
}

/// The estimator's result when the sample or the model is not usable.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum EstimateError {
    /// No sample received yet.
    NoSample,
    /// The sample or the compensation was not finite.
    NonFinite,
}

impl CrankEstimator {
    /// An estimator with no sample yet.
    pub fn new(cfg: EncoderConfig) -> CrankEstimator {
        CrankEstimator {
            cfg,
            last: None,
            crank_turns: 0,
            prev_in_turn: None,
            counts: None,
            velocity: None,
        }
    }

    /// The encoder mapping in use.
    pub fn config(&self) -> &EncoderConfig {
        &self.cfg
    }

    /// Hot path (0.5.x): a Get_Encoder_Count arrived. The position is taken from the
    /// counts (module doc), the velocity from the newest [`CrankEstimator::on_velocity`].
    pub fn on_count(&mut self, c: EncoderCountSample) -> Result<(), CountError> {
        let cpr = self.cfg.cpr.max(1) as i64;
        let in_cpr = c.count_in_cpr as i64;
        if !(0..cpr).contains(&in_cpr) {
            return Err(CountError::OutOfRange);
        }
        let track = match self.counts {
            Some(t) if t.rx_ns > c.rx_ns => return Ok(()), // out of order: keep the newer
            Some(t) => CountTrack {
                prev_shadow: c.shadow_count,
                linear: t.linear + c.shadow_count.wrapping_sub(t.prev_shadow) as i64,
                rx_ns: c.rx_ns,
            },
            None => CountTrack {
                prev_shadow: c.shadow_count,
                linear: c.shadow_count as i64,
                rx_ns: c.rx_ns,
            },
        };
        self.counts = Some(track);
        let mut whole_turns = (track.linear - in_cpr + cpr / 2).div_euclid(cpr);
        let ratio = self.cfg.gear_ratio;
        if ratio.fract() == 0.0 && (1.0..1e9).contains(&ratio) {
            // Only the turns modulo an integer ratio matter (`on_sample` reduces so):
            // reduce exactly here, so the f64 keeps the in-turn count's resolution.
            whole_turns = whole_turns.rem_euclid(ratio as i64);
        }
        let pos_turns = whole_turns as f64 + in_cpr as f64 / cpr as f64;
        let vel_turns_s = self.velocity.map_or(0.0, |(v, _)| v);
        // The drive sends the estimates and then the counts in one pass
        // (`can_simple.cpp:409-420`): the counts wait one frame time behind the estimates
        // on the wire (135 us at 1 Mbit/s), so the estimates' arrival is the better stamp
        // of when both were sampled (without it the angle lags by that frame time).
        let rx_ns = match self.velocity {
            Some((_, v_ns)) if v_ns <= c.rx_ns && c.rx_ns - v_ns < PAIRED_WITHIN_NS => v_ns,
            _ => c.rx_ns,
        };
        self.on_sample(EncoderSample {
            pos_turns,
            vel_turns_s,
            rx_ns,
        });
        Ok(())
    }

    /// Hot path (0.5.x): a Get_Encoder_Estimates arrived; only its velocity is used (its
    /// float32 position degrades with the drive's count: the counts give the position).
    pub fn on_velocity(&mut self, vel_turns_s: f64, rx_ns: u64) {
        if self.velocity.is_some_and(|(_, t)| t > rx_ns) {
            return;
        }
        self.velocity = Some((vel_turns_s, rx_ns));
        if let Some(last) = &mut self.last {
            last.vel_turns_s = vel_turns_s;
        }
    }

    /// When the newest Get_Encoder_Count arrived (0.5.x).
    pub fn last_count_rx_ns(&self) -> Option<u64> {
        self.counts.map(|t| t.rx_ns)
    }

    /// When the newest velocity (0.5.x) arrived.
    pub fn last_velocity_rx_ns(&self) -> Option<u64> {
        self.velocity.map(|(_, t)| t)
    }

    /// Hot path: a new sample arrived (the newest replaces older ones).
    pub fn on_sample(&mut self, s: EncoderSample) {
        match self.last {
            Some(prev) if prev.rx_ns > s.rx_ns => {} // out of order: keep the newer
            _ => {
                // Only the angle within the crank turn is taken from the drive; the
                // turns are counted here (see the module doc).
                let range = self.cfg.gear_ratio;
                let p = s.pos_turns.rem_euclid(range);
                let mut s = s;
                if p.is_finite() {
                    if let Some(prev) = self.prev_in_turn {
                        let d = p - prev;
                        if d < -0.5 * range {
                            self.crank_turns += 1;
                        } else if d > 0.5 * range {
                            self.crank_turns -= 1;
                        }
                    }
                    self.prev_in_turn = Some(p);
                    s.pos_turns = self.crank_turns as f64 * range + p;
                }
                self.last = Some(s);
            }
        }
    }

    /// Whole crank turns counted since the first sample (signed, motor direction).
    pub fn crank_turns(&self) -> i64 {
        self.crank_turns
    }

    /// When the newest sample arrived. On 0.5.x (counts and velocity in two messages)
    /// the older of the two streams' newest: either going silent is a silent encoder.
    pub fn last_rx_ns(&self) -> Option<u64> {
        if self.counts.is_some() || self.velocity.is_some() {
            return match (self.last_count_rx_ns(), self.last_velocity_rx_ns()) {
                (Some(a), Some(b)) => Some(a.min(b)),
                _ => None,
            };
        }
        self.last.map(|s| s.rx_ns)
    }

    /// Hot path: the crank state at `now_ns`, carrying the newest sample forward
    /// over its age with the crank acceleration `qdd_rad_s2` (the model's prediction
    /// under the torque in force, from the previous tick: the state has barely moved
    /// since, and reusing it saves a model evaluation per tick).
    pub fn estimate(&self, now_ns: u64, qdd_rad_s2: f64) -> Result<CrankState, EstimateError> {
        let s = self.last.ok_or(EstimateError::NoSample)?;
        let (q0, qd0) = self.cfg.crank_from_motor(s.pos_turns, s.vel_turns_s);
        if !(q0.is_finite() && qd0.is_finite()) {
            return Err(EstimateError::NonFinite);
        }
        let age_ns = now_ns.saturating_sub(s.rx_ns);
        let age_s = (age_ns as f64 * 1e-9).min(MAX_COMPENSATED_AGE_S);
        // A bad prediction must not poison the measurement: fall back to constant speed.
        let qdd = if qdd_rad_s2.is_finite() {
            qdd_rad_s2
        } else {
            0.0
        };
        let q = q0 + qd0 * age_s + 0.5 * qdd * age_s * age_s;
        let qd = qd0 + qdd * age_s;
        Ok(CrankState {
            q_rad: q,
            qd_rad_s: qd,
            age_ns,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mapping_gear_direction_offset() {
        let cfg = EncoderConfig {
            gear_ratio: 4.0,
            direction: -1,
            zero_offset_rad: 0.5,
            ..EncoderConfig::default()
        };
        let (q, qd) = cfg.crank_from_motor(2.0, 8.0);
        assert!((q - (0.5 - TAU * 0.5)).abs() < 1e-12);
        assert!((qd + TAU * 2.0).abs() < 1e-12);
        // Torque maps back through the same ratio and sign (power is conserved).
        let tau_m = cfg.motor_torque_nm(1.0);
        assert!((tau_m + 0.25).abs() < 1e-12);
        let crank_power = 1.0 * qd;
        let motor_power = tau_m * TAU * 8.0;
        assert!((crank_power - motor_power).abs() < 1e-9);
    }

    #[test]
    fn age_compensation_uses_predicted_acceleration() {
        let mut e = CrankEstimator::new(EncoderConfig::default());
        assert_eq!(e.estimate(0, 0.0), Err(EstimateError::NoSample));
        e.on_sample(EncoderSample {
            pos_turns: 0.0,
            vel_turns_s: 1.0,
            rx_ns: 1_000_000,
        });
        // 1 ms old, accelerating at 10 rad/s^2.
        let s = e.estimate(2_000_000, 10.0).unwrap();
        assert_eq!(s.age_ns, 1_000_000);
        assert!((s.qd_rad_s - (TAU + 10.0 * 1e-3)).abs() < 1e-12);
        assert!((s.q_rad - (TAU * 1e-3 + 0.5 * 10.0 * 1e-6)).abs() < 1e-12);
    }

    /// Issue 11 item 2: at 1e7 turns a float32 Pos_Estimate has a resolution of one
    /// whole turn (2^23 <= 1e7 < 2^24: ulp 1.0), so the linear value cannot give the
    /// angle. Fed the angle within the turn (a drive with circular mapping, float32
    /// in [0, 1)), the estimator keeps it exact however far the count has run, and
    /// counts the turns itself.
    #[test]
    fn angle_stays_exact_with_the_turns_counted_here() {
        let f32_ulp_at_1e7 = {
            let x = 1e7f32;
            f32::from_bits(x.to_bits() + 1) - x
        };
        assert_eq!(f32_ulp_at_1e7, 1.0);
        let cfg = EncoderConfig {
            gear_ratio: 2.0,
            direction: 1,
            zero_offset_rad: 0.0,
            ..EncoderConfig::default()
        };
        let mut e = CrankEstimator::new(cfg);
        // Motor at 0.3 crank turns per ms (well under half a turn per sample), from
        // 1e7 + 0.25 crank turns, forward then back.
        let start_motor_turns = 2.0 * (1e7 + 0.25);
        let mut t = 0u64;
        let mut motor = start_motor_turns;
        let check = |e: &mut CrankEstimator, motor: f64, t: u64| {
            let sent = (motor.rem_euclid(2.0)) as f32; // the drive's circular value
            e.on_sample(EncoderSample {
                pos_turns: sent as f64,
                vel_turns_s: 0.0,
                rx_ns: t,
            });
            let q = e.estimate(t, 0.0).unwrap().q_rad;
            let true_q = TAU * (motor - start_motor_turns) / 2.0 + TAU * 0.25;
            assert!((q - true_q).abs() < 1e-6, "q {q} true {true_q}");
        };
        for _ in 0..1000 {
            motor += 0.6;
            t += 1;
            check(&mut e, motor, t);
        }
        assert_eq!(e.crank_turns(), 300);
        for _ in 0..1500 {
            motor -= 0.6;
            t += 1;
            check(&mut e, motor, t);
        }
        assert_eq!(e.crank_turns(), -150);
    }

    /// Issue 11 item 2 on 0.5.x: the angle from Get_Encoder_Count stays exact however far
    /// the count has run and across the int32 wraps of `shadow_count`. The test's own model
    /// of the drive: a linear count `L` (i64), `shadow_count = L mod 2^32` as int32
    /// (fw-v0.5.6 `encoder.cpp:762`), `count_in_cpr = L mod cpr` (`:763-764`).
    #[test]
    fn angle_from_counts_is_exact_across_int32_wraps() {
        // (gear ratio, CPR, motor turns before the daemon starts): a direct drive after 1e7
        // turns (shadow_count wrapped long ago; count_in_cpr alone gives the phase); a 2:1
        // gear with 2 x 16384 dividing 2^32 (wraps harmless); a 7:1 gear with a 4000-CPR
        // encoder started before its first wrap (the wraps during the run must be unwrapped).
        for (gear, cpr, start_turns) in [
            (1.0, 16384i64, 10_000_000i64),
            (2.0, 16384, 10_000_000),
            (7.0, 4000, 500_000),
        ] {
            let drive = |l: i64, t: u64| EncoderCountSample {
                shadow_count: (l.rem_euclid(1 << 32) as u64 as u32) as i32,
                count_in_cpr: l.rem_euclid(cpr) as i32,
                rx_ns: t,
            };
            let cfg = EncoderConfig {
                gear_ratio: gear,
                cpr: cpr as u32,
                ..EncoderConfig::default()
            };
            let mut e = CrankEstimator::new(cfg);
            e.on_velocity(0.0, 0);
            // A quarter crank turn and 3 counts past the start turns.
            let l0: i64 = start_turns * cpr + (gear * 0.25 * cpr as f64) as i64 + 3;
            let phase0 = TAU * (l0 as f64 / cpr as f64).rem_euclid(gear) / gear;
            let mut l = l0;
            let mut t = 0u64;
            let mut wraps = 0;
            let check = |e: &mut CrankEstimator, l: i64, t: u64| {
                e.on_count(drive(l, t)).unwrap();
                let q = e.estimate(t, 0.0).unwrap().q_rad;
                let truth = phase0 + TAU * (l - l0) as f64 / (cpr as f64 * gear);
                assert!((q - truth).abs() < 1e-9, "gear {gear}: q {q} truth {truth}");
            };
            check(&mut e, l, t);
            // 1931 counts per sample (under half a motor turn even at 4000 CPR): 2.4e6
            // samples run through 4.6e9 counts, more than the whole int32 range, then back.
            for _ in 0..2_400_000 {
                let before = drive(l, 0).shadow_count;
                l += 1931;
                t += 1;
                if drive(l, 0).shadow_count < before {
                    wraps += 1;
                }
                check(&mut e, l, t);
            }
            assert!(wraps >= 1, "the test must cross an int32 wrap");
            for _ in 0..2_500_000 {
                l -= 1931;
                t += 1;
                check(&mut e, l, t);
            }
            assert!(l < l0);
        }
    }

    #[test]
    fn counts_need_both_streams_and_a_matching_cpr() {
        let mut e = CrankEstimator::new(EncoderConfig {
            cpr: 8192,
            ..EncoderConfig::default()
        });
        e.on_count(EncoderCountSample {
            shadow_count: 10,
            count_in_cpr: 10,
            rx_ns: 5,
        })
        .unwrap();
        // Counts without a velocity: the velocity stream is silent.
        assert_eq!(e.last_rx_ns(), None);
        e.on_velocity(2.0, 7);
        assert_eq!(e.last_rx_ns(), Some(5));
        let s = e.estimate(7, 0.0).unwrap();
        assert!((s.qd_rad_s - TAU * 2.0).abs() < 1e-12);
        // A count_in_cpr beyond the configured CPR: the drive's CPR is another one.
        assert_eq!(
            e.on_count(EncoderCountSample {
                shadow_count: 9000,
                count_in_cpr: 9000,
                rx_ns: 9,
            }),
            Err(CountError::OutOfRange)
        );
        assert_eq!(e.last_count_rx_ns(), Some(5));
    }

    #[test]
    fn stale_sample_is_not_extrapolated_far() {
        let mut e = CrankEstimator::new(EncoderConfig::default());
        e.on_sample(EncoderSample {
            pos_turns: 0.0,
            vel_turns_s: 1.0,
            rx_ns: 0,
        });
        let s = e.estimate(1_000_000_000, 0.0).unwrap();
        assert!((s.q_rad - TAU * MAX_COMPENSATED_AGE_S).abs() < 1e-12);
    }

    #[test]
    fn out_of_order_sample_ignored_and_nan_reported() {
        let mut e = CrankEstimator::new(EncoderConfig::default());
        e.on_sample(EncoderSample {
            pos_turns: 1.0,
            vel_turns_s: 0.0,
            rx_ns: 10,
        });
        e.on_sample(EncoderSample {
            pos_turns: 2.0,
            vel_turns_s: 0.0,
            rx_ns: 5,
        });
        assert_eq!(e.last_rx_ns(), Some(10));
        e.on_sample(EncoderSample {
            pos_turns: f64::NAN,
            vel_turns_s: 0.0,
            rx_ns: 20,
        });
        assert_eq!(e.estimate(20, 0.0), Err(EstimateError::NonFinite));
    }
}
