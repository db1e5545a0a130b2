//! Statistics over whole crank turns: what an operator means by "the screen runs at
//! 4 Hz" (whole turns per second over the last turn, not the instantaneous speed,
//! which ripples within a turn as the mechanism's inertia varies) and the peak
//! platform acceleration over the last turn.

use core::f64::consts::TAU;

/// Per-turn statistics, updated once per tick (hot path: no allocation).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TurnStats {
    /// Peak |a| over the last completed turn (or the current one once it exceeds it), g.
    peak_acc_g: f64,
    /// Peak |a| over the turn in progress, g.
    turn_peak_acc_g: f64,
    /// Crank angle where the turn in progress began, rad (NaN before the first tick).
    start_q_rad: f64,
    /// When it began, ns.
    start_ns: u64,
    /// Whole turns per second over the last completed turn, Hz.
    turn_hz: f64,
    /// When that turn completed, ns (0: none yet).
    turn_hz_at_ns: u64,
}

impl Default for TurnStats {
    fn default() -> Self {
        TurnStats::new()
    }
}

impl TurnStats {
    /// No turn seen yet.
    pub const fn new() -> TurnStats {
        TurnStats {
            peak_acc_g: 0.0,
            turn_peak_acc_g: 0.0,
            start_q_rad: f64::NAN,
            start_ns: 0,
            turn_hz: 0.0,
            turn_hz_at_ns: 0,
        }
    }

    /// Hot path: one tick's crank angle (unwrapped, rad) and platform |a| (g) at `now_ns`.
    pub fn update(&mut self, now_ns: u64, q_rad: f64, acc_g: f64) {
        self.turn_peak_acc_g = self.turn_peak_acc_g.max(acc_g);
        if !self.start_q_rad.is_finite() {
            self.start_q_rad = q_rad;
            self.start_ns = now_ns;
        }
        let turned = q_rad - self.start_q_rad;
        if turned.abs() >= TAU {
            self.peak_acc_g = self.turn_peak_acc_g;
            self.turn_peak_acc_g = 0.0;
            let dt_s = now_ns.saturating_sub(self.start_ns) as f64 * 1e-9;
            if dt_s > 0.0 {
                self.turn_hz = turned / TAU / dt_s;
                self.turn_hz_at_ns = now_ns;
            }
            self.start_q_rad = q_rad;
            self.start_ns = now_ns;
        } else if self.turn_peak_acc_g > self.peak_acc_g {
            self.peak_acc_g = self.turn_peak_acc_g;
        }
    }

    /// Peak platform acceleration over the last turn, g.
    pub fn peak_acc_g(&self) -> f64 {
        self.peak_acc_g
    }

    /// The crank (screen) frequency: the mean over the last whole turn while turns
    /// keep completing (within two turn times, at least 0.5 s), else the
    /// instantaneous speed `qd_rad_s` (starting, stopping, rocking), Hz.
    pub fn crank_hz(&self, now_ns: u64, qd_rad_s: f64) -> f64 {
        let fresh_ns = if self.turn_hz.abs() > 0.0 {
            (2e9 / self.turn_hz.abs()).max(5e8) as u64
        } else {
            0
        };
        if self.turn_hz_at_ns > 0 && now_ns.saturating_sub(self.turn_hz_at_ns) <= fresh_ns {
            self.turn_hz
        } else {
            qd_rad_s / TAU
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A crank at a mean of 4 Hz with a +-20 % ripple within the turn, ticked at 1 kHz.
    fn rippled(ticks: u64) -> (TurnStats, u64, f64) {
        let mut t = TurnStats::new();
        let (mut q, mut now, mut qd) = (0.3f64, 0u64, 0.0f64);
        for k in 0..ticks {
            now = k * 1_000_000;
            // qd = 8 pi (1 + 0.2 sin q): over a whole turn in time the mean is not 4 Hz
            // exactly, so integrate and compare turns / time below
            qd = 8.0 * core::f64::consts::PI * (1.0 + 0.2 * q.sin());
            t.update(now, q, 1.0 + (k % 500) as f64 * 1e-3);
            q += qd * 1e-3;
        }
        (t, now, qd)
    }

    #[test]
    fn crank_frequency_is_whole_turns_over_time() {
        // before a turn completes: the instantaneous speed
        let (t, now, qd) = rippled(100);
        assert_eq!(t.crank_hz(now, qd), qd / TAU);
        // after: turns over the last turn's time, which differs from qd / 2 pi
        let mut t = TurnStats::new();
        let (mut q, mut start) = (0.0, None::<(u64, f64)>);
        let mut last_turn = (0u64, 0.0);
        for k in 0..2_000u64 {
            let now = k * 1_000_000;
            t.update(now, q, 1.0);
            let (s_ns, s_q) = *start.get_or_insert((now, q));
            if q - s_q >= TAU {
                last_turn = (now - s_ns, q - s_q);
                start = Some((now, q));
            }
            q += 8.0 * core::f64::consts::PI * (1.0 + 0.2 * q.sin()) * 1e-3;
        }
        let now = 1_999 * 1_000_000;
        let want = last_turn.1 / TAU / (last_turn.0 as f64 * 1e-9);
        assert!((t.crank_hz(now, 0.0) - want).abs() < 1e-12, "{}", want);
        assert!((want - 4.0).abs() < 0.2, "{want}");
        // stale after the crank stops turning: the instantaneous speed again
        assert_eq!(t.crank_hz(now + 600_000_000, 0.0), 0.0);
    }

    #[test]
    fn peak_acceleration_is_over_the_last_turn() {
        let mut t = TurnStats::new();
        let dq = TAU / 100.0;
        // first turn peaks at 3 g, the second only at 2 g
        for k in 0..=100u64 {
            t.update(k, k as f64 * dq, if k == 50 { 3.0 } else { 1.0 });
        }
        assert_eq!(t.peak_acc_g(), 3.0);
        for k in 101..=200u64 {
            t.update(k, k as f64 * dq, if k == 150 { 2.0 } else { 1.0 });
        }
        assert_eq!(t.peak_acc_g(), 2.0, "the 3 g turn is over");
    }
}
