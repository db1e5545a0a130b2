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
        CrankEstimator { cfg, last: None }
    }

    /// The encoder mapping in use.
    pub fn config(&self) -> &EncoderConfig {
        &self.cfg
    }

    /// Hot path: a new sample arrived (the newest replaces older ones).
    pub fn on_sample(&mut self, s: EncoderSample) {
        match self.last {
            Some(prev) if prev.rx_ns > s.rx_ns => {} // out of order: keep the newer
            _ => self.last = Some(s),
        }
    }

    /// When the newest sample arrived.
    pub fn last_rx_ns(&self) -> Option<u64> {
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
