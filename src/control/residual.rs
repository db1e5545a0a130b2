//! Model prediction residual: is the crank moving as the model says it should?
//!
//! A speed observer runs the model alongside the plant: each tick it predicts the
//! crank speed from its previous estimate and the model's acceleration under the
//! commanded torque, compares the prediction with the measured speed (the
//! *residual*), then pulls its estimate toward the measurement with gain
//! `dt / T` (time constant `T`). In steady state the residual is about `T` times
//! the crank acceleration the model cannot explain, so friction and small model
//! mismatch give a small, bounded residual, while a jam (the crank stalls
//! although torque is applied), a broken strut (the inertia and the gravity load
//! change) or a material overload drive it far out. A residual beyond its bound
//! for longer than the persistence time is a fault; a single noisy sample is not.

/// Speed observer and persistence check.
#[derive(Clone, Copy, Debug, Default)]
pub struct ResidualMonitor {
    speed_hat_rad_s: Option<f64>,
    qdd_pred_rad_s2: f64,
    beyond_s: f64,
    residual_rad_s: f64,
}

impl ResidualMonitor {
    /// A monitor with no history (the first update only initializes it).
    pub fn new() -> ResidualMonitor {
        ResidualMonitor::default()
    }

    /// Forget the history (e.g. when the drive is idled: the observer restarts from the measurement).
    pub fn reset(&mut self) {
        *self = ResidualMonitor::default();
    }

    /// The last residual, measured minus predicted crank speed, rad/s.
    pub fn residual_rad_s(&self) -> f64 {
        self.residual_rad_s
    }

    /// Hot path. `qd_meas_rad_s`: the measured speed now; `dt_s`: time since the last
    /// update; `qdd_pred_rad_s2`: the model's acceleration for the coming interval
    /// (at the current state under the torque about to be commanded). Returns true
    /// when the residual has stayed beyond `bound_rad_s` for `persistence_s`.
    pub fn update(
        &mut self,
        qd_meas_rad_s: f64,
        qdd_pred_rad_s2: f64,
        dt_s: f64,
        time_constant_s: f64,
        bound_rad_s: f64,
        persistence_s: f64,
    ) -> bool {
        let predicted = match self.speed_hat_rad_s {
            Some(x) => x + self.qdd_pred_rad_s2 * dt_s,
            None => qd_meas_rad_s,
        };
        let r = qd_meas_rad_s - predicted;
        self.residual_rad_s = r;
        let gain = (dt_s / time_constant_s).clamp(0.0, 1.0);
        self.speed_hat_rad_s = Some(predicted + gain * r);
        self.qdd_pred_rad_s2 = qdd_pred_rad_s2;
        if r.abs() > bound_rad_s || !r.is_finite() {
            self.beyond_s += dt_s;
        } else {
            self.beyond_s = 0.0;
        }
        self.beyond_s > persistence_s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Integrate a crank with true acceleration `a_true` while the model predicts `a_model`.
    fn run(a_true: f64, a_model: f64, seconds: f64) -> (f64, bool) {
        let dt = 1e-3;
        let mut m = ResidualMonitor::new();
        let mut qd = 10.0;
        let mut faulted = false;
        for _ in 0..(seconds / dt) as usize {
            faulted |= m.update(qd, a_model, dt, 0.05, 4.0, 0.1);
            qd += a_true * dt;
        }
        (m.residual_rad_s(), faulted)
    }

    #[test]
    fn matching_model_gives_zero_residual() {
        let (r, f) = run(30.0, 30.0, 2.0);
        assert!(r.abs() < 1e-9, "{r}");
        assert!(!f);
    }

    #[test]
    fn small_mismatch_settles_to_t_times_acceleration_error() {
        // 10 rad/s^2 unexplained: residual -> 0.05 * 10 = 0.5 rad/s, below the bound.
        let (r, f) = run(0.0, 10.0, 2.0);
        assert!((r + 0.5).abs() < 0.02, "{r}");
        assert!(!f);
    }

    #[test]
    fn stall_under_torque_faults() {
        // The model expects 500 rad/s^2, the crank does not move: residual -> 25 rad/s.
        let (r, f) = run(0.0, 500.0, 1.0);
        assert!(r < -20.0, "{r}");
        assert!(f);
    }

    #[test]
    fn brief_excursion_does_not_fault() {
        let mut m = ResidualMonitor::new();
        let dt = 1e-3;
        for k in 0..1000 {
            // 30 ms of a big disturbance, then nothing unexplained.
            let a_model = if (100..130).contains(&k) { 400.0 } else { 0.0 };
            assert!(!m.update(10.0, a_model, dt, 0.05, 4.0, 0.1), "tick {k}");
        }
    }
}
