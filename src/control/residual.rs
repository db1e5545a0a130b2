//! Model prediction residual: is the crank moving as the model says it should?
//!
//! A speed observer runs the model alongside the plant. Each tick it predicts
//! the crank speed from its previous estimate and the model's acceleration under
//! the commanded torque plus a slowly estimated *load torque* `d` (what the model
//! does not know: friction, material, small mass errors), compares the
//! prediction with the measured speed (the *residual* `r`), and corrects:
//!
//! ```text
//! x_pred = x + dt * qdd_model(q, qd, tau + d)
//! r      = qd_measured - x_pred
//! x      = x_pred + (dt / T) * r                  fast: time constant T (~50 ms)
//! d      = d + (H / (T * T_d)) * dt * r           slow: time constant T_d (~1 s)
//! ```
//!
//! Two time scales: a constant or slowly changing unknown torque ends up in `d`
//! (so friction does not make a residual), while an abrupt change of the
//! dynamics — a broken strut changes the inertia and the gravity load within a
//! turn — shows up in `r` at once. Two faults follow:
//! - the RMS of `r` over ~0.1 s, or the magnitude of its mean over the same time,
//!   beyond its bound for the persistence time ([`ResidualVerdict::Residual`]): the
//!   motion does not fit the model. The RMS sees any mismatch; the mean sees a
//!   mismatch of one sign, which is what a sudden change of the dynamics is at
//!   first (a broken strut: the crank runs slower than predicted for the first
//!   ~0.2 s), while the healthy residual of a fitted model (torque ripple,
//!   cogging, encoder noise) is mostly zero-mean at these time scales: the mean
//!   separates the two about twice as well as the RMS does (measured on the
//!   as-built prototype at 3 Hz: largest healthy mean 0.03 against RMS 0.07 rad/s,
//!   both ~0.25 rad/s in the strut's first 0.15 s);
//! - `|d|` beyond its bound for the persistence time ([`ResidualVerdict::Overload`]):
//!   the motion fits only with a large extra load (a jam stalling the crank,
//!   a material overload).
//!
//! A single noisy sample is not a fault; neither is a transient that ends
//! within the persistence time.
//!
//! **The bounds** are not constants of this module: they are statements about the
//! healthy residual's distribution on one machine with one model, so they come from
//! measuring it. `vscreen identify` replays this monitor with the fitted model over
//! the commissioning capture and writes each bound as 3x the largest healthy value of
//! the same statistic, scheduled on the crank speed (`faults.residual_bound_by_speed`,
//! `faults.residual_mean_bound_by_speed`, see `tools::identify`), since the healthy
//! residual itself varies with the speed by 2x. The defaults (`0.5 + 0.05 |q̇|`, no
//! mean check) are for an unfitted model. The RMS filter's time constant
//! ([`RMS_TIME_CONSTANT_S`]) costs little detection time: on the as-built prototype a
//! 5 ms filter would catch the broken strut 12 ms sooner than the 0.1 s one, at a 1.7x
//! higher healthy RMS; what a fault needs is a bound matched to the healthy level at
//! its operating point, and a statistic that sees its signature.

/// Time constant of the residual's RMS filter, s.
pub const RMS_TIME_CONSTANT_S: f64 = 0.1;

/// The monitor's settings.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ResidualSettings {
    /// Fast observer time constant `T`, s.
    pub time_constant_s: f64,
    /// Slow load-torque time constant `T_d`, s.
    pub load_time_constant_s: f64,
    /// Nominal crank inertia `H` (with the rotor), kg*m^2.
    pub inertia_kg_m2: f64,
    /// Bound on the residual's RMS, rad/s.
    pub bound_rad_s: f64,
    /// Bound on the magnitude of the residual's mean (same filter), rad/s;
    /// infinite: not checked.
    pub mean_bound_rad_s: f64,
    /// Bound on the estimated load torque, N*m.
    pub load_bound_nm: f64,
    /// How long a bound must be exceeded to fault, s.
    pub persistence_s: f64,
}

/// What the monitor concluded this tick.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ResidualVerdict {
    /// Within bounds (or not yet persistent).
    Ok,
    /// The residual stayed beyond its bound.
    Residual,
    /// The load torque stayed beyond its bound.
    Overload,
}

/// Speed observer with load-torque estimate and persistence checks.
#[derive(Clone, Copy, Debug, Default)]
pub struct ResidualMonitor {
    speed_hat_rad_s: Option<f64>,
    qdd_pred_rad_s2: f64,
    load_nm: f64,
    rms_sq: f64,
    mean_rad_s: f64,
    residual_rad_s: f64,
    residual_beyond_s: f64,
    load_beyond_s: f64,
}

impl ResidualMonitor {
    /// A monitor with no history (the first update only initializes it).
    pub fn new() -> ResidualMonitor {
        ResidualMonitor::default()
    }

    /// Forget the history (the axis was idled: restart from the measurement).
    pub fn reset(&mut self) {
        *self = ResidualMonitor::default();
    }

    /// Hot path: the loop ran late (a scheduling stall): restart the speed estimate
    /// from the measurement, keep the learned load and the RMS. A late tick says
    /// nothing about the plant, only about the scheduler.
    pub fn resync(&mut self, qd_meas_rad_s: f64) {
        self.speed_hat_rad_s = Some(qd_meas_rad_s);
        self.residual_rad_s = 0.0;
    }

    /// The last residual, measured minus predicted crank speed, rad/s.
    pub fn residual_rad_s(&self) -> f64 {
        self.residual_rad_s
    }

    /// RMS of the residual over the last ~0.1 s, rad/s.
    pub fn residual_rms_rad_s(&self) -> f64 {
        self.rms_sq.sqrt()
    }

    /// Mean of the residual over the last ~0.1 s (the RMS's filter), rad/s.
    pub fn residual_mean_rad_s(&self) -> f64 {
        self.mean_rad_s
    }

    /// The estimated load torque the model does not know (resisting: negative), N*m.
    /// Add it to the commanded torque when predicting.
    pub fn load_nm(&self) -> f64 {
        self.load_nm
    }

    /// Hot path. `qd_meas_rad_s`: the measured speed now; `dt_s`: time since the last
    /// update; `qdd_pred_rad_s2`: the model's acceleration for the coming interval,
    /// at the current state under the torque about to be commanded plus
    /// [`ResidualMonitor::load_nm`].
    pub fn update(
        &mut self,
        qd_meas_rad_s: f64,
        qdd_pred_rad_s2: f64,
        dt_s: f64,
        s: &ResidualSettings,
    ) -> ResidualVerdict {
        let predicted = match self.speed_hat_rad_s {
            Some(x) => x + self.qdd_pred_rad_s2 * dt_s,
            None => qd_meas_rad_s,
        };
        let r = qd_meas_rad_s - predicted;
        self.residual_rad_s = r;
        let gain = (dt_s / s.time_constant_s).clamp(0.0, 1.0);
        self.speed_hat_rad_s = Some(predicted + gain * r);
        self.load_nm += s.inertia_kg_m2 / (s.time_constant_s * s.load_time_constant_s) * dt_s * r;
        self.qdd_pred_rad_s2 = qdd_pred_rad_s2;
        let a = (dt_s / RMS_TIME_CONSTANT_S).clamp(0.0, 1.0);
        self.rms_sq += a * (r * r - self.rms_sq);
        self.mean_rad_s += a * (r - self.mean_rad_s);

        let bad_r = !self.rms_sq.is_finite()
            || self.rms_sq.sqrt() > s.bound_rad_s
            || self.mean_rad_s.abs() > s.mean_bound_rad_s;
        self.residual_beyond_s = if bad_r {
            self.residual_beyond_s + dt_s
        } else {
            0.0
        };
        let bad_d = !self.load_nm.is_finite() || self.load_nm.abs() > s.load_bound_nm;
        self.load_beyond_s = if bad_d {
            self.load_beyond_s + dt_s
        } else {
            0.0
        };
        if self.residual_beyond_s > s.persistence_s {
            ResidualVerdict::Residual
        } else if self.load_beyond_s > s.persistence_s {
            ResidualVerdict::Overload
        } else {
            ResidualVerdict::Ok
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const S: ResidualSettings = ResidualSettings {
        time_constant_s: 0.05,
        load_time_constant_s: 1.0,
        inertia_kg_m2: 1e-3,
        bound_rad_s: 1.0,
        mean_bound_rad_s: f64::INFINITY,
        load_bound_nm: 0.1,
        persistence_s: 0.1,
    };

    /// A crank of inertia 1e-3 kg*m^2 under an unknown constant load torque
    /// `load_nm`, optionally with a periodic extra acceleration the model lacks.
    fn run(load_nm: f64, periodic_rad_s2: f64, seconds: f64) -> (ResidualMonitor, ResidualVerdict) {
        run_ramped(load_nm, 0.0, periodic_rad_s2, seconds)
    }

    /// As `run`, the load reaching `load_nm` linearly over `ramp_s`.
    fn run_ramped(
        load_nm: f64,
        ramp_s: f64,
        periodic_rad_s2: f64,
        seconds: f64,
    ) -> (ResidualMonitor, ResidualVerdict) {
        let dt = 1e-3;
        let mut m = ResidualMonitor::new();
        let mut qd = 10.0;
        let mut verdict = ResidualVerdict::Ok;
        for k in 0..(seconds / dt) as usize {
            let t = k as f64 * dt;
            // The model: no acceleration under the commanded torque, plus the estimated load.
            let a_model = m.load_nm() / S.inertia_kg_m2;
            let v = m.update(qd, a_model, dt, &S);
            if v != ResidualVerdict::Ok && verdict == ResidualVerdict::Ok {
                verdict = v;
            }
            let load = if ramp_s > 0.0 {
                load_nm * (t / ramp_s).min(1.0)
            } else {
                load_nm
            };
            qd += (load / S.inertia_kg_m2 + periodic_rad_s2 * (20.0 * t).sin()) * dt;
        }
        (m, verdict)
    }

    #[test]
    fn matching_model_gives_zero_residual() {
        let (m, v) = run(0.0, 0.0, 2.0);
        assert!(m.residual_rad_s().abs() < 1e-9);
        assert_eq!(v, ResidualVerdict::Ok);
    }

    #[test]
    fn small_constant_load_is_learned_not_a_fault() {
        // 0.02 N*m of friction the model lacks: learned into the load estimate.
        let (m, v) = run(-0.02, 0.0, 8.0);
        assert!((m.load_nm() + 0.02).abs() < 0.002, "load {}", m.load_nm());
        assert!(
            m.residual_rms_rad_s() < 0.05,
            "rms {}",
            m.residual_rms_rad_s()
        );
        assert_eq!(v, ResidualVerdict::Ok);
    }

    #[test]
    fn slowly_growing_large_load_is_an_overload() {
        // Material piling up: 0.3 N*m over 30 s. Slow enough to be learned as load
        // (the residual needed to track it is 0.01 N*m/s / K = 0.5 rad/s, inside the
        // bound), so it is the load bound that trips.
        let (m, v) = run_ramped(-0.3, 30.0, 0.0, 30.0);
        assert_eq!(v, ResidualVerdict::Overload, "load {}", m.load_nm());
    }

    #[test]
    fn sudden_large_load_is_a_residual_fault() {
        let (_, v) = run(-0.3, 0.0, 1.0);
        assert_eq!(v, ResidualVerdict::Residual);
    }

    #[test]
    fn dynamics_change_within_a_turn_is_a_residual_fault() {
        // 400 rad/s^2 at 20 rad/s the model cannot explain: the RMS residual ~ 400*0.05/sqrt(2)... well beyond 1.
        let (_, v) = run(0.0, 400.0, 1.0);
        assert_eq!(v, ResidualVerdict::Residual);
    }

    #[test]
    fn a_one_signed_residual_trips_the_mean_bound_before_the_rms_bound() {
        // The model predicts 8 rad/s^2 more than the crank does for 0.4 s: a residual
        // of one sign, ~8 * T = 0.4 rad/s, under the RMS bound (1.0); with a mean bound
        // of 0.15 it is a fault, within the filters' rise plus the persistence.
        let s = ResidualSettings {
            mean_bound_rad_s: 0.15,
            ..S
        };
        let dt = 1e-3;
        for (settings, want) in [(S, None), (s, Some(0.3))] {
            let mut m = ResidualMonitor::new();
            let mut tripped = None;
            for k in 0..1500 {
                let t = k as f64 * dt;
                let extra = if (0.3..0.7).contains(&t) { 8.0 } else { 0.0 };
                let v = m.update(10.0, extra + m.load_nm() / S.inertia_kg_m2, dt, &settings);
                if v == ResidualVerdict::Residual && tripped.is_none() {
                    tripped = Some(t - 0.3);
                }
            }
            match (tripped, want) {
                (None, None) => {}
                (Some(t), Some(w)) => assert!(t <= w, "tripped {t} s after it began"),
                other => panic!("{other:?}"),
            }
        }
    }

    #[test]
    fn brief_excursion_does_not_fault() {
        let mut m = ResidualMonitor::new();
        let dt = 1e-3;
        for k in 0..1000 {
            // 10 ms of a big unexplained acceleration (a knock), then nothing.
            let a_model = if (100..110).contains(&k) { 200.0 } else { 0.0 };
            assert_eq!(
                m.update(10.0, a_model + m.load_nm() / S.inertia_kg_m2, dt, &S),
                ResidualVerdict::Ok,
                "tick {k}"
            );
        }
    }
}
