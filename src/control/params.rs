//! The control step's parameters: limits, encoder mapping, fault thresholds,
//! stopping behaviour. These are sections of the daemon's configuration file
//! (`crate::config`), deserialized with serde (unknown fields refused)
//! and checked by [`ControlParams::validate`], whose errors name the field.

use serde::{Deserialize, Serialize};
use thiserror::Error;

/// A parameter outside its allowed range; names the config field.
#[derive(Clone, Debug, PartialEq, Error)]
#[error("{field} = {}: {expected}", crate::numfmt::Num(*.value))]
pub struct ParamError {
    /// Dotted path of the field in the config file, e.g. `limits.torque_nm`.
    pub field: &'static str,
    /// The value found.
    pub value: f64,
    /// What was expected.
    pub expected: &'static str,
}

/// Smallest and largest plausible `encoder.gear_ratio`, motor turns per crank turn.
pub const MIN_GEAR_RATIO: f64 = 0.01;
/// See [`MIN_GEAR_RATIO`].
pub const MAX_GEAR_RATIO: f64 = 1000.0;

fn check(
    field: &'static str,
    value: f64,
    ok: bool,
    expected: &'static str,
) -> Result<(), ParamError> {
    if ok && value.is_finite() {
        Ok(())
    } else {
        Err(ParamError {
            field,
            value,
            expected,
        })
    }
}

/// Limits the daemon enforces; profiles may only tighten them.
#[derive(Clone, Copy, Debug, PartialEq, Deserialize, Serialize, schemars::JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct Limits {
    /// Largest |torque| commanded at R1, N*m.
    pub torque_nm: f64,
    /// Largest torque change per second, N*m/s. Spelled `slew_nm_per_s` before the
    /// unit-suffix convention; that key still loads.
    #[serde(alias = "slew_nm_per_s")]
    pub slew_nm_s: f64,
    /// Crank overspeed fault threshold, rad/s.
    pub speed_rad_s: f64,
}

impl Default for Limits {
    fn default() -> Self {
        // 0.5 N*m is 10x the paper's 50 N*mm drive case: headroom for speed-hold
        // against gravity on the reference prototype. 60 rad/s is ~9.5 Hz crank.
        Limits {
            torque_nm: 0.5,
            slew_nm_s: 50.0,
            speed_rad_s: 60.0,
        }
    }
}

/// How the drive's encoder reading maps to the crank angle `q`.
///
/// `q_rad = zero_offset_rad + direction * 2*pi * pos_turns / gear_ratio`, and the
/// motor torque sent to the drive is `direction * tau_crank / gear_ratio`.
#[derive(Clone, Copy, Debug, PartialEq, Deserialize, Serialize, schemars::JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct EncoderConfig {
    /// Motor turns per crank turn (dimensionless; 1 for a direct drive).
    pub gear_ratio: f64,
    /// +1 if the motor's positive direction turns the crank counterclockwise about +x, else -1
    /// (dimensionless).
    pub direction: i8,
    /// Crank angle when the drive reports position 0, rad.
    pub zero_offset_rad: f64,
    /// The drive's encoder counts per motor turn (`axis0.encoder.config.cpr`, 4 x the
    /// pulses per revolution; ODrive's default 8192, fw-v0.5.6 `encoder.hpp:27`). Firmware
    /// 0.5.x only: the crank angle comes from Get_Encoder_Count's counts there
    /// (see [`crate::control::estimator`]); 4 ..= 2^24 (dimensionless counts).
    pub cpr: u32,
}

impl Default for EncoderConfig {
    fn default() -> Self {
        EncoderConfig {
            gear_ratio: 1.0,
            direction: 1,
            zero_offset_rad: 0.0,
            cpr: 8192,
        }
    }
}

/// A bound scheduled on the crank speed: up to [`SpeedSchedule::MAX_POINTS`] points
/// `[speed_rad_s, bound_rad_s]`, speeds strictly increasing, linear between them.
/// Fixed-size (the thresholds are `Copy` and the control step allocates nothing); in
/// TOML an array of pairs, `[[6.3, 0.44], [18.8, 0.22]]`.
#[derive(Clone, Copy, Debug, PartialEq, Deserialize, Serialize)]
#[serde(try_from = "Vec<[f64; 2]>", into = "Vec<[f64; 2]>")]
pub struct SpeedSchedule {
    points: [[f64; 2]; SpeedSchedule::MAX_POINTS],
    len: usize,
}

impl SpeedSchedule {
    /// Most points a schedule holds.
    pub const MAX_POINTS: usize = 16;
    /// No schedule.
    pub const EMPTY: SpeedSchedule = SpeedSchedule {
        points: [[0.0; 2]; SpeedSchedule::MAX_POINTS],
        len: 0,
    };

    /// A schedule from its points; refused (naming why) unless the speeds are finite,
    /// at least 0 and strictly increasing, the bounds finite and positive, and at
    /// most [`SpeedSchedule::MAX_POINTS`] of them.
    pub fn new(points: &[[f64; 2]]) -> Result<SpeedSchedule, &'static str> {
        if points.len() > SpeedSchedule::MAX_POINTS {
            return Err("at most 16 [speed_rad_s, bound_rad_s] points");
        }
        let mut s = SpeedSchedule::EMPTY;
        for (k, &[v, b]) in points.iter().enumerate() {
            if !(v.is_finite() && v >= 0.0) {
                return Err("speeds finite and >= 0, rad/s");
            }
            if !(b.is_finite() && b > 0.0) {
                return Err("bounds finite and > 0, rad/s");
            }
            if k > 0 && v <= points[k - 1][0] {
                return Err("speeds strictly increasing");
            }
            s.points[k] = [v, b];
        }
        s.len = points.len();
        Ok(s)
    }

    /// The points.
    pub fn points(&self) -> &[[f64; 2]] {
        &self.points[..self.len]
    }

    /// Hot path: the bound at `speed_rad_s` (its magnitude), or `None` outside the
    /// points' speed range (or when empty).
    #[inline]
    pub fn at(&self, speed_rad_s: f64) -> Option<f64> {
        let v = speed_rad_s.abs();
        let p = self.points();
        let (first, last) = (p.first()?, p.last()?);
        if !(first[0]..=last[0]).contains(&v) {
            return None;
        }
        for w in p.windows(2) {
            let ([v0, b0], [v1, b1]) = (w[0], w[1]);
            if v <= v1 {
                return Some(b0 + (b1 - b0) * (v - v0) / (v1 - v0));
            }
        }
        Some(first[1]) // a single point
    }
}

impl Default for SpeedSchedule {
    fn default() -> Self {
        SpeedSchedule::EMPTY
    }
}

impl TryFrom<Vec<[f64; 2]>> for SpeedSchedule {
    type Error = &'static str;
    fn try_from(v: Vec<[f64; 2]>) -> Result<Self, Self::Error> {
        SpeedSchedule::new(&v)
    }
}

impl From<SpeedSchedule> for Vec<[f64; 2]> {
    fn from(s: SpeedSchedule) -> Self {
        s.points().to_vec()
    }
}

/// When a condition becomes a latched fault.
#[derive(Clone, Copy, Debug, PartialEq, Deserialize, Serialize, schemars::JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct FaultThresholds {
    /// Encoder silent for more than this many loop periods is a fault.
    pub encoder_silent_periods: u32,
    /// No drive heartbeat for this long is a fault, s (ODrive's default heartbeat period is 0.1 s).
    pub heartbeat_timeout_s: f64,
    /// Arming must see the drive in closed loop within this time, s.
    pub arming_timeout_s: f64,
    /// Bound on the RMS of measured - predicted crank speed at standstill, rad/s.
    pub residual_bound_rad_s: f64,
    /// The bound grows with the crank speed by this much per rad/s (model mismatch
    /// and the encoder's lag both grow with speed), rad/s per rad/s.
    pub residual_bound_per_rad_s: f64,
    /// The residual's bound scheduled on the crank speed, `[speed_rad_s, bound_rad_s]`
    /// points in increasing speed, interpolated linearly; outside the points, and when
    /// empty, the bound is `residual_bound_rad_s + residual_bound_per_rad_s * |qd|`.
    /// `vscreen identify` writes it from the fitted model's healthy residual at each
    /// speed of the capture (see `tools::identify`).
    #[schemars(with = "Vec<[f64; 2]>")]
    pub residual_bound_by_speed: SpeedSchedule,
    /// Bound on the magnitude of the residual's mean (over the RMS's ~0.1 s),
    /// scheduled on the crank speed as `residual_bound_by_speed`; not checked at
    /// speeds outside its points (nor when empty, the default). Written by
    /// `vscreen identify`.
    #[schemars(with = "Vec<[f64; 2]>")]
    pub residual_mean_bound_by_speed: SpeedSchedule,
    /// The residual must stay beyond its bound this long to fault, s.
    pub residual_persistence_s: f64,
    /// Time constant of the speed observer that produces the residual, s.
    pub residual_time_constant_s: f64,
    /// Time constant of the observer's load-torque estimate, s: unknown torques that
    /// change slower than this (friction, material) are learned, not a residual.
    pub load_time_constant_s: f64,
    /// Bound on the estimated load torque the model does not know, N*m (overload, jam).
    pub load_bound_nm: f64,
    /// After a fault reset, axis errors in heartbeats are ignored this long, s
    /// (heartbeats already in flight still carry the cleared error).
    pub clear_errors_grace_s: f64,
}

impl Default for FaultThresholds {
    fn default() -> Self {
        FaultThresholds {
            // 5 periods: one or two lost frames are tolerated, a silent encoder is not.
            encoder_silent_periods: 5,
            // 3 heartbeats at ODrive's 100 ms default.
            heartbeat_timeout_s: 0.3,
            arming_timeout_s: 1.0,
            // Calibrated on the virtual prototype with a 10 % platform mass error and
            // unknown friction: healthy RMS residual ~0.03 rad/s per rad/s of crank
            // speed (0.2 at 1 Hz, 0.4 at 3 Hz, 1.0 at 5 Hz); a broken strut gives
            // 1.5 / 2.1 / 3.6. The bound 0.5 + 0.05 * |qd| sits between, ~2x from each.
            residual_bound_rad_s: 0.5,
            residual_bound_per_rad_s: 0.05,
            residual_bound_by_speed: SpeedSchedule::EMPTY,
            residual_mean_bound_by_speed: SpeedSchedule::EMPTY,
            residual_persistence_s: 0.1,
            residual_time_constant_s: 0.05,
            load_time_constant_s: 1.0,
            // 20 % of the default 0.5 N*m torque limit; the friction of a healthy
            // screen is a few mN*m.
            load_bound_nm: 0.1,
            clear_errors_grace_s: 0.05,
        }
    }
}

/// Longest torque delay the residual's prediction models, loop periods (the core
/// keeps this many past commands).
pub const MAX_TORQUE_DELAY_PERIODS: f64 = 3.0;

/// How Stopping brings the crank to rest.
#[derive(Clone, Copy, Debug, PartialEq, Deserialize, Serialize, schemars::JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct StopConfig {
    /// Deceleration of the speed reference while stopping, rad/s^2.
    pub decel_rad_s2: f64,
    /// Below this crank speed the crank counts as at rest, rad/s.
    pub rest_speed_rad_s: f64,
    /// Proportional gain of the stopping speed loop, N*m per rad/s.
    #[serde(alias = "kp_nm_s_per_rad")]
    pub kp_nm_per_rad_s: f64,
    /// Integral gain of the stopping speed loop, N*m per rad.
    pub ki_nm_per_rad: f64,
    /// Give up ramping after this long and idle the axis anyway, s.
    pub timeout_s: f64,
    /// After the axis-idle request, wait this long at most for the drive's heartbeat
    /// to report IDLE before saying the stop was not confirmed, s. Default 0.1: ten
    /// heartbeat periods at the 10 ms the daemon asks for.
    pub confirm_timeout_s: f64,
    /// Gain of the speed limiter that enforces a profile's speed limit in
    /// torque modes (as ODrive's vel_limit does in torque control), N*m per rad/s.
    /// Spelled `speed_limit_gain_nm_s_per_rad` before the unit-suffix convention; that
    /// key still loads.
    #[serde(alias = "speed_limit_gain_nm_s_per_rad")]
    pub speed_limit_gain_nm_per_rad_s: f64,
}

impl Default for StopConfig {
    fn default() -> Self {
        StopConfig {
            decel_rad_s2: 15.0,
            rest_speed_rad_s: 0.5,
            kp_nm_per_rad_s: 0.02,
            ki_nm_per_rad: 0.2,
            timeout_s: 10.0,
            confirm_timeout_s: 0.1,
            speed_limit_gain_nm_per_rad_s: 0.05,
        }
    }
}

/// Everything the control step needs besides the model.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ControlParams {
    /// Loop period, s.
    pub period_s: f64,
    /// The daemon's limits.
    pub limits: Limits,
    /// Encoder mapping.
    pub encoder: EncoderConfig,
    /// Fault thresholds.
    pub faults: FaultThresholds,
    /// Stopping.
    pub stop: StopConfig,
    /// Time from a torque command to its effect on the measured crank speed, s
    /// (`[model] torque_delay_s`): the bus, the drive's service, its current loop and
    /// its encoder estimate. The residual's prediction for each loop period uses the
    /// torque in force over it, not the one just sent (on the virtual prototype an
    /// unmodelled 1.6 ms is a per-tick residual of ~0.25 rad/s at 3 Hz), and the
    /// feedforward is taken at the crank angle where the torque will act. 0 to
    /// [`MAX_TORQUE_DELAY_PERIODS`] loop periods; `vscreen identify` measures it.
    pub torque_delay_s: f64,
}

impl ControlParams {
    /// Default parameters at a loop rate, Hz.
    pub fn at_rate_hz(rate_hz: f64) -> ControlParams {
        ControlParams {
            period_s: 1.0 / rate_hz,
            limits: Limits::default(),
            encoder: EncoderConfig::default(),
            faults: FaultThresholds::default(),
            stop: StopConfig::default(),
            torque_delay_s: 0.0,
        }
    }

    /// Check every field; the error names the first bad one.
    pub fn validate(&self) -> Result<(), ParamError> {
        check(
            "rate_hz",
            1.0 / self.period_s,
            self.period_s > 0.0,
            "a positive loop rate",
        )?;
        let l = &self.limits;
        check(
            "limits.torque_nm",
            l.torque_nm,
            l.torque_nm > 0.0,
            "a positive torque, N*m",
        )?;
        check(
            "limits.slew_nm_s",
            l.slew_nm_s,
            l.slew_nm_s > 0.0,
            "a positive slew rate, N*m/s",
        )?;
        check(
            "limits.speed_rad_s",
            l.speed_rad_s,
            l.speed_rad_s > 0.0,
            "a positive speed, rad/s",
        )?;
        let e = &self.encoder;
        check(
            "encoder.gear_ratio",
            e.gear_ratio,
            // a reducer beyond 1000:1 or an overdrive beyond 1:100 is a typo on a
            // screen drive, and at 1e-300 every speed limit overflows (overspeed at start)
            (MIN_GEAR_RATIO..=MAX_GEAR_RATIO).contains(&e.gear_ratio),
            "0.01 ..= 1000 motor turns per crank turn",
        )?;
        check(
            "encoder.cpr",
            e.cpr as f64,
            (4..=1 << 24).contains(&e.cpr),
            "4 ..= 16777216 counts per motor turn (the drive's encoder.config.cpr)",
        )?;
        check(
            "encoder.direction",
            e.direction as f64,
            e.direction == 1 || e.direction == -1,
            "+1 or -1",
        )?;
        check(
            "encoder.zero_offset_rad",
            e.zero_offset_rad,
            // the crank's zero within one turn; at 1e300 rad every angle the model
            // sees is rounding noise (model_residual at start)
            e.zero_offset_rad.abs() <= std::f64::consts::TAU,
            "an angle within one turn, -2*pi ..= 2*pi rad",
        )?;
        check(
            "model.torque_delay_s",
            self.torque_delay_s,
            self.torque_delay_s >= 0.0
                && self.torque_delay_s <= MAX_TORQUE_DELAY_PERIODS * self.period_s,
            "a time from 0 to 3 loop periods, s",
        )?;
        let f = &self.faults;
        check(
            "faults.encoder_silent_periods",
            f.encoder_silent_periods as f64,
            f.encoder_silent_periods >= 1,
            "at least 1 period",
        )?;
        check(
            "faults.heartbeat_timeout_s",
            f.heartbeat_timeout_s,
            f.heartbeat_timeout_s > 0.0,
            "a positive time, s",
        )?;
        check(
            "faults.arming_timeout_s",
            f.arming_timeout_s,
            f.arming_timeout_s > 0.0,
            "a positive time, s",
        )?;
        check(
            "faults.residual_bound_rad_s",
            f.residual_bound_rad_s,
            f.residual_bound_rad_s > 0.0,
            "a positive speed, rad/s",
        )?;
        check(
            "faults.residual_bound_per_rad_s",
            f.residual_bound_per_rad_s,
            f.residual_bound_per_rad_s >= 0.0,
            "a factor >= 0",
        )?;
        check(
            "faults.residual_persistence_s",
            f.residual_persistence_s,
            f.residual_persistence_s >= 0.0,
            "a time >= 0, s",
        )?;
        check(
            "faults.residual_time_constant_s",
            f.residual_time_constant_s,
            f.residual_time_constant_s >= self.period_s,
            "a time of at least one loop period, s",
        )?;
        check(
            "faults.clear_errors_grace_s",
            f.clear_errors_grace_s,
            f.clear_errors_grace_s >= 0.0,
            "a time >= 0, s",
        )?;
        let s = &self.stop;
        check(
            "stop.decel_rad_s2",
            s.decel_rad_s2,
            s.decel_rad_s2 > 0.0,
            "a positive deceleration, rad/s^2",
        )?;
        check(
            "stop.rest_speed_rad_s",
            s.rest_speed_rad_s,
            s.rest_speed_rad_s > 0.0,
            "a positive speed, rad/s",
        )?;
        check(
            "stop.kp_nm_per_rad_s",
            s.kp_nm_per_rad_s,
            s.kp_nm_per_rad_s >= 0.0,
            "a gain >= 0",
        )?;
        check(
            "stop.ki_nm_per_rad",
            s.ki_nm_per_rad,
            s.ki_nm_per_rad >= 0.0,
            "a gain >= 0",
        )?;
        check(
            "stop.timeout_s",
            s.timeout_s,
            s.timeout_s > 0.0,
            "a positive time, s",
        )?;
        check(
            "stop.confirm_timeout_s",
            s.confirm_timeout_s,
            s.confirm_timeout_s > 0.0 && s.confirm_timeout_s <= 10.0,
            "a positive time up to 10 s",
        )?;
        check(
            "stop.speed_limit_gain_nm_per_rad_s",
            s.speed_limit_gain_nm_per_rad_s,
            s.speed_limit_gain_nm_per_rad_s > 0.0,
            "a positive gain",
        )?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_valid() {
        ControlParams::at_rate_hz(1000.0).validate().unwrap();
    }

    #[test]
    fn a_speed_schedule_interpolates_and_says_where_it_does_not_apply() {
        let s = SpeedSchedule::new(&[[6.0, 0.4], [18.0, 0.2], [30.0, 0.5]]).unwrap();
        assert_eq!(s.at(6.0), Some(0.4));
        assert!((s.at(12.0).unwrap() - 0.3).abs() < 1e-12);
        assert!((s.at(-24.0).unwrap() - 0.35).abs() < 1e-12, "by |speed|");
        assert_eq!(s.at(30.0), Some(0.5));
        assert_eq!(s.at(5.9), None);
        assert_eq!(s.at(30.1), None);
        assert_eq!(SpeedSchedule::EMPTY.at(10.0), None);
        let one = SpeedSchedule::new(&[[10.0, 0.3]]).unwrap();
        assert_eq!((one.at(10.0), one.at(11.0)), (Some(0.3), None));
        // TOML both ways
        #[derive(Deserialize, Serialize)]
        struct W {
            s: SpeedSchedule,
        }
        let w: W = toml::from_str("s = [[6.0, 0.4], [18.0, 0.2], [30.0, 0.5]]").unwrap();
        assert_eq!(w.s, s);
        let back: W = toml::from_str(&toml::to_string(&w).unwrap()).unwrap();
        assert_eq!(back.s, s);
        for bad in [
            "s = [[18.0, 0.4], [6.0, 0.2]]",
            "s = [[6.0, 0.4], [6.0, 0.2]]",
            "s = [[-1.0, 0.4]]",
            "s = [[6.0, 0.0]]",
            "s = [[6.0, nan]]",
        ] {
            assert!(toml::from_str::<W>(bad).is_err(), "{bad} accepted");
        }
        let many: Vec<[f64; 2]> = (0..17).map(|k| [k as f64, 0.1]).collect();
        assert!(SpeedSchedule::new(&many).is_err());
    }

    #[test]
    fn bad_fields_are_named() {
        let mut p = ControlParams::at_rate_hz(1000.0);
        p.limits.torque_nm = f64::NAN;
        assert_eq!(p.validate().unwrap_err().field, "limits.torque_nm");
        let mut p = ControlParams::at_rate_hz(1000.0);
        p.encoder.direction = 0;
        assert_eq!(p.validate().unwrap_err().field, "encoder.direction");
        let mut p = ControlParams::at_rate_hz(1000.0);
        p.faults.residual_time_constant_s = 1e-5;
        assert_eq!(
            p.validate().unwrap_err().field,
            "faults.residual_time_constant_s"
        );
    }
}
