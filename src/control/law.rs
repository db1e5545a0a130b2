//! The torque law: what torque the active profile asks for this tick, with the
//! ramp between profiles, the torque and slew limits, and anti-windup.
//!
//! - **Constant**: the profile's torque.
//! - **Table**: torque over crank angle, a periodic cubic Hermite interpolation
//!   of the table (C1-smooth across points and across the 2*pi wrap; tangents from
//!   the neighbouring points), so the torque has no steps as the crank turns.
//! - **Speed**: hold a crank speed. The feedforward is the model's inverse
//!   dynamics at the reference speed and the reference's acceleration (what the
//!   mechanism needs to follow the reference exactly), plus PI feedback on the
//!   speed error for what the model does not know (friction, load, mismatch).
//! - **Sequence**: the same speed loop, its reference a list of steps (ramp
//!   linearly to a target, hold it), run once; the last target is then held.
//!
//! Switching is bumpless: a new profile starts from the torque and the speed in
//! force. Torque profiles blend linearly from the torque in force to theirs over
//! the ramp time; a speed profile ramps its reference linearly from the speed in
//! force to its target, and its integrator starts at the value that makes the
//! first torque equal to the torque in force.
//!
//! Anti-windup is conditional integration: the integrator does not integrate in a
//! direction that pushes the torque further into a limit.

use super::dynamics::CrankDynamics;
use super::fault::LimitFlags;
use super::params::{Limits, StopConfig};
use super::profile::{ProfileMode, TorqueProfile};
use core::f64::consts::TAU;

/// Hot path: periodic cubic Hermite interpolation of a table at angle `q_rad`
/// (any value: wrapped to [0, 2*pi)). `angle_rad` strictly increasing within [0, 2*pi).
pub fn table_torque_nm(angle_rad: &[f64], torque_nm: &[f64], q_rad: f64) -> f64 {
    let n = angle_rad.len();
    if n == 0 {
        return 0.0;
    }
    if n == 1 {
        return torque_nm[0];
    }
    let q = q_rad.rem_euclid(TAU);
    // Segment k: from point k to point k+1 (the last segment wraps to point 0 + 2*pi).
    let k = match angle_rad.partition_point(|&a| a <= q) {
        0 => n - 1, // before the first point: in the wrap segment
        p => p - 1,
    };
    let x = |i: isize| -> f64 {
        // Angle of point i, unwrapped around segment k.
        let w = i.rem_euclid(n as isize) as usize;
        let turns = i.div_euclid(n as isize) as f64;
        angle_rad[w] + turns * TAU
    };
    let y = |i: isize| torque_nm[i.rem_euclid(n as isize) as usize];
    let k = k as isize;
    let (x0, x1) = (x(k), x(k + 1));
    // q in the segment's unwrapped coordinates.
    let qs = if q < x0 { q + TAU } else { q };
    let h = x1 - x0;
    // Three-point derivative at each end, weighted by the neighbouring spacings.
    let slope = |i: isize| -> f64 {
        let (xm, xc, xp) = (x(i - 1), x(i), x(i + 1));
        let (hm, hp) = (xc - xm, xp - xc);
        let dm = (y(i) - y(i - 1)) / hm;
        let dp = (y(i + 1) - y(i)) / hp;
        (dm * hp + dp * hm) / (hm + hp)
    };
    let (m0, m1) = (slope(k), slope(k + 1));
    let t = ((qs - x0) / h).clamp(0.0, 1.0);
    let (t2, t3) = (t * t, t * t * t);
    let h00 = 2.0 * t3 - 3.0 * t2 + 1.0;
    let h10 = t3 - 2.0 * t2 + t;
    let h01 = -2.0 * t3 + 3.0 * t2;
    let h11 = t3 - t2;
    h00 * y(k) + h10 * h * m0 + h01 * y(k + 1) + h11 * h * m1
}

/// What the law is doing.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Plan {
    /// Nothing: zero torque.
    Zero,
    /// Blend from `from_nm` into the profile's torque (constant or table).
    Torque { from_nm: f64 },
    /// Speed reference ramp from `from_rad_s` to `to_rad_s` over `ramp_s`, PI gains.
    Speed {
        from_rad_s: f64,
        to_rad_s: f64,
        ramp_s: f64,
        kp: f64,
        ki: f64,
    },
    /// A speed sequence: step `step` of the profile's steps, which began at
    /// `step_start_ns` from the reference `from_rad_s`; PI gains.
    Sequence {
        step: usize,
        step_start_ns: u64,
        from_rad_s: f64,
        kp: f64,
        ki: f64,
    },
}

/// The inputs of one evaluation.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LawInput {
    /// Now, loop clock ns.
    pub now_ns: u64,
    /// Time since the previous evaluation, s.
    pub dt_s: f64,
    /// Estimated crank angle, rad.
    pub q_rad: f64,
    /// Estimated crank speed, rad/s.
    pub qd_rad_s: f64,
    /// Torque commanded last tick, N*m (for the slew limit).
    pub prev_torque_nm: f64,
}

/// The result of one evaluation.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct LawOutput {
    /// Torque to command at R1 after all limits, N*m.
    pub torque_nm: f64,
    /// Model feedforward part (speed mode), N*m.
    pub feedforward_nm: f64,
    /// Speed reference (speed mode), rad/s; NaN otherwise.
    pub speed_ref_rad_s: f64,
    /// True when a speed ramp has reached its target (or a torque blend has finished).
    pub ramp_done: bool,
    /// Limits that acted.
    pub limits: LimitFlags,
    /// The model failed: the torque is zero and the caller should fault.
    pub model_failed: bool,
}

/// The torque law's state across ticks.
#[derive(Clone, Debug)]
pub struct TorqueLaw {
    profile: Option<TorqueProfile>,
    plan: Plan,
    start_ns: u64,
    integ_nm: f64,
    last_ref_rad_s: f64,
    last_ff_nm: f64,
}

impl Default for TorqueLaw {
    fn default() -> Self {
        TorqueLaw {
            profile: None,
            plan: Plan::Zero,
            start_ns: 0,
            integ_nm: 0.0,
            last_ref_rad_s: f64::NAN,
            last_ff_nm: 0.0,
        }
    }
}

fn ramp_fraction(now_ns: u64, start_ns: u64, ramp_s: f64) -> f64 {
    if ramp_s <= 0.0 {
        return 1.0;
    }
    ((now_ns.saturating_sub(start_ns)) as f64 * 1e-9 / ramp_s).clamp(0.0, 1.0)
}

impl TorqueLaw {
    /// A law with no profile (zero torque).
    pub fn new() -> TorqueLaw {
        TorqueLaw::default()
    }

    /// The active profile, if any.
    pub fn profile(&self) -> Option<&TorqueProfile> {
        self.profile.as_ref()
    }

    /// True while the law follows its profile (not idle, not stopping).
    pub fn is_following_profile(&self) -> bool {
        match (self.plan, &self.profile) {
            (Plan::Zero, _) | (_, None) => false,
            (Plan::Torque { .. }, Some(_)) => true,
            (
                Plan::Speed {
                    ki, kp, to_rad_s, ..
                },
                Some(p),
            ) => {
                matches!(p.mode, ProfileMode::Speed { target_hz, kp_nm_per_rad_s, ki_nm_per_rad }
                    if target_hz * TAU == to_rad_s && kp == kp_nm_per_rad_s && ki == ki_nm_per_rad)
            }
            (Plan::Sequence { .. }, Some(_)) => true,
        }
    }

    /// Store a profile without starting it (the daemon is idle).
    pub fn set_profile(&mut self, profile: TorqueProfile) {
        self.profile = Some(profile);
    }

    /// Zero torque, integrator cleared (the axis is idle).
    pub fn halt(&mut self) {
        self.plan = Plan::Zero;
        self.integ_nm = 0.0;
        self.last_ref_rad_s = f64::NAN;
        self.last_ff_nm = 0.0;
    }

    /// Start (or switch to) `profile` bumplessly from the torque `tau_nm` and
    /// speed `qd_rad_s` in force. `None` restarts the stored profile.
    pub fn engage<D: CrankDynamics>(
        &mut self,
        profile: Option<TorqueProfile>,
        now_ns: u64,
        q_rad: f64,
        qd_rad_s: f64,
        tau_nm: f64,
        model: &D,
    ) {
        if let Some(p) = profile {
            self.profile = Some(p);
        }
        let Some(p) = &self.profile else {
            self.halt();
            return;
        };
        self.start_ns = now_ns;
        match p.mode {
            ProfileMode::Constant { .. } | ProfileMode::Table { .. } => {
                self.plan = Plan::Torque { from_nm: tau_nm };
                self.integ_nm = 0.0;
            }
            ProfileMode::Speed {
                target_hz,
                kp_nm_per_rad_s,
                ki_nm_per_rad,
            } => {
                // Start the reference from the reference in force if there is one
                // (a speed-to-speed switch), else from the measured speed.
                let from = if self.last_ref_rad_s.is_finite() {
                    self.last_ref_rad_s
                } else {
                    qd_rad_s
                };
                let to = target_hz * TAU;
                self.plan = Plan::Speed {
                    from_rad_s: from,
                    to_rad_s: to,
                    ramp_s: p.ramp_s,
                    kp: kp_nm_per_rad_s,
                    ki: ki_nm_per_rad,
                };
                // Bumpless: integrator such that ff + P + I equals the torque in force.
                let qdd_ref = if p.ramp_s > 0.0 {
                    (to - from) / p.ramp_s
                } else {
                    0.0
                };
                let ff = model.inverse(q_rad, from, qdd_ref).unwrap_or(0.0);
                let ff = if ff.is_finite() { ff } else { 0.0 };
                self.integ_nm = tau_nm - ff - kp_nm_per_rad_s * (from - qd_rad_s);
            }
            ProfileMode::Sequence {
                ref steps,
                kp_nm_per_rad_s,
                ki_nm_per_rad,
            } => {
                let from = if self.last_ref_rad_s.is_finite() {
                    self.last_ref_rad_s
                } else {
                    qd_rad_s
                };
                self.plan = Plan::Sequence {
                    step: 0,
                    step_start_ns: now_ns,
                    from_rad_s: from,
                    kp: kp_nm_per_rad_s,
                    ki: ki_nm_per_rad,
                };
                let qdd_ref = match steps.first() {
                    Some(st) if st.ramp_s > 0.0 => (st.target_hz * TAU - from) / st.ramp_s,
                    _ => 0.0,
                };
                let ff = model.inverse(q_rad, from, qdd_ref).unwrap_or(0.0);
                let ff = if ff.is_finite() { ff } else { 0.0 };
                self.integ_nm = tau_nm - ff - kp_nm_per_rad_s * (from - qd_rad_s);
            }
        }
    }

    /// Ramp the speed to zero with the stopping gains, bumplessly from the torque and speed in force.
    pub fn begin_stop<D: CrankDynamics>(
        &mut self,
        now_ns: u64,
        q_rad: f64,
        qd_rad_s: f64,
        tau_nm: f64,
        stop: &StopConfig,
        model: &D,
    ) {
        let from = if self.last_ref_rad_s.is_finite() {
            self.last_ref_rad_s
        } else {
            qd_rad_s
        };
        let ramp_s = from.abs() / stop.decel_rad_s2;
        self.start_ns = now_ns;
        self.plan = Plan::Speed {
            from_rad_s: from,
            to_rad_s: 0.0,
            ramp_s,
            kp: stop.kp_nm_per_rad_s,
            ki: stop.ki_nm_per_rad,
        };
        let qdd_ref = if ramp_s > 0.0 { -from / ramp_s } else { 0.0 };
        let ff = model.inverse(q_rad, from, qdd_ref).unwrap_or(0.0);
        let ff = if ff.is_finite() { ff } else { 0.0 };
        self.integ_nm = tau_nm - ff - stop.kp_nm_per_rad_s * (from - qd_rad_s);
    }

    /// Hot path: the torque for this tick, after the torque, speed and slew limits.
    pub fn evaluate<D: CrankDynamics>(
        &mut self,
        inp: &LawInput,
        limits: &Limits,
        stop: &StopConfig,
        model: &D,
    ) -> LawOutput {
        let mut out = LawOutput {
            speed_ref_rad_s: f64::NAN,
            ..LawOutput::default()
        };
        let (torque_limit, speed_limit) = match &self.profile {
            Some(p) => (
                p.limits.torque_nm.min(limits.torque_nm),
                p.limits.speed_rad_s.min(limits.speed_rad_s),
            ),
            None => (limits.torque_nm, limits.speed_rad_s),
        };
        let mut pi_terms: Option<(f64, f64, f64)> = None; // (ki, error, unclamped total)
                                                          // Speed loops (speed, sequence, stop): (reference, its acceleration, kp, ki).
        let mut speed_loop: Option<(f64, f64, f64, f64)> = None;
        let raw = match (self.plan, &self.profile) {
            (Plan::Zero, _) | (Plan::Torque { .. }, None) => {
                out.ramp_done = true;
                0.0
            }
            (Plan::Torque { from_nm }, Some(p)) => {
                let target = match &p.mode {
                    ProfileMode::Constant { torque_nm } => *torque_nm,
                    ProfileMode::Table {
                        angle_rad,
                        torque_nm,
                    } => table_torque_nm(angle_rad, torque_nm, inp.q_rad),
                    // unreachable: speed loops use Plan::Speed or Plan::Sequence
                    ProfileMode::Speed { .. } | ProfileMode::Sequence { .. } => 0.0,
                };
                let s = ramp_fraction(inp.now_ns, self.start_ns, p.ramp_s);
                out.ramp_done = s >= 1.0;
                from_nm + (target - from_nm) * s
            }
            (
                Plan::Speed {
                    from_rad_s,
                    to_rad_s,
                    ramp_s,
                    kp,
                    ki,
                },
                _,
            ) => {
                let s = ramp_fraction(inp.now_ns, self.start_ns, ramp_s);
                out.ramp_done = s >= 1.0;
                let reference = from_rad_s + (to_rad_s - from_rad_s) * s;
                let qdd_ref = if s < 1.0 && ramp_s > 0.0 {
                    (to_rad_s - from_rad_s) / ramp_s
                } else {
                    0.0
                };
                speed_loop = Some((reference, qdd_ref, kp, ki));
                0.0
            }
            (
                Plan::Sequence {
                    mut step,
                    mut step_start_ns,
                    mut from_rad_s,
                    kp,
                    ki,
                },
                Some(TorqueProfile {
                    mode: ProfileMode::Sequence { steps, .. },
                    ..
                }),
            ) if !steps.is_empty() => {
                // Advance past the steps whose ramp and hold are over (at most the
                // step count per tick; the last step is never left).
                while step + 1 < steps.len() {
                    let st = steps[step];
                    let dur_ns = ((st.ramp_s + st.hold_s) * 1e9) as u64;
                    if inp.now_ns.saturating_sub(step_start_ns) < dur_ns {
                        break;
                    }
                    from_rad_s = st.target_hz * TAU;
                    step_start_ns = step_start_ns.saturating_add(dur_ns);
                    step += 1;
                }
                self.plan = Plan::Sequence {
                    step,
                    step_start_ns,
                    from_rad_s,
                    kp,
                    ki,
                };
                let st = steps[step];
                let to_rad_s = st.target_hz * TAU;
                let s = ramp_fraction(inp.now_ns, step_start_ns, st.ramp_s);
                out.ramp_done = s >= 1.0 && step + 1 == steps.len();
                let reference = from_rad_s + (to_rad_s - from_rad_s) * s;
                let qdd_ref = if s < 1.0 && st.ramp_s > 0.0 {
                    (to_rad_s - from_rad_s) / st.ramp_s
                } else {
                    0.0
                };
                speed_loop = Some((reference, qdd_ref, kp, ki));
                0.0
            }
            (Plan::Sequence { .. }, _) => {
                // a sequence plan without its sequence profile: nothing to follow
                self.halt();
                out.ramp_done = true;
                0.0
            }
        };
        let raw = match speed_loop {
            Some((reference, qdd_ref, kp, ki)) => {
                let ff = match model.inverse(inp.q_rad, reference, qdd_ref) {
                    Ok(v) if v.is_finite() => v,
                    _ => {
                        out.model_failed = true;
                        self.halt();
                        return out;
                    }
                };
                let err = reference - inp.qd_rad_s;
                out.speed_ref_rad_s = reference;
                out.feedforward_nm = ff;
                self.last_ref_rad_s = reference;
                self.last_ff_nm = ff;
                let total = ff + kp * err + self.integ_nm + ki * err * inp.dt_s;
                pi_terms = Some((ki, err, total));
                total
            }
            None => raw,
        };

        // Speed limit in torque modes, as a drive's vel_limit does in torque control:
        // the torque allowed toward the limit falls to zero at the limit speed.
        let mut tau = raw;
        if matches!(self.plan, Plan::Torque { .. }) {
            let g = stop.speed_limit_gain_nm_per_rad_s;
            let hi = g * (speed_limit - inp.qd_rad_s);
            let lo = g * (-speed_limit - inp.qd_rad_s);
            if tau > hi || tau < lo {
                tau = tau.clamp(lo.min(hi), hi.max(lo));
                out.limits.insert(LimitFlags::SPEED);
            }
        }
        if tau.abs() > torque_limit {
            tau = tau.clamp(-torque_limit, torque_limit);
            out.limits.insert(LimitFlags::TORQUE);
        }
        let max_step = limits.slew_nm_s * inp.dt_s;
        if (tau - inp.prev_torque_nm).abs() > max_step {
            tau = inp.prev_torque_nm + (tau - inp.prev_torque_nm).clamp(-max_step, max_step);
            out.limits.insert(LimitFlags::SLEW);
        }
        // Conditional integration: integrate unless the limited torque is short of
        // the wanted one in the direction the error pushes.
        if let Some((ki, err, total)) = pi_terms {
            let step = ki * err * inp.dt_s;
            let short = total - tau;
            if short * step > 0.0 && short.abs() > 1e-12 {
                out.limits.insert(LimitFlags::WINDUP);
            } else {
                self.integ_nm += step;
            }
            // The integrator alone never exceeds the torque limit.
            self.integ_nm = self.integ_nm.clamp(-torque_limit, torque_limit);
        }
        out.torque_nm = tau;
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::dynamics::ConstantInertia;
    use crate::control::profile::ProfileLimits;

    const J: ConstantInertia = ConstantInertia {
        inertia_kg_m2: 2e-3,
        load_nm: 0.02,
    };
    const LIM: Limits = Limits {
        torque_nm: 0.5,
        slew_nm_s: 50.0,
        speed_rad_s: 60.0,
    };

    fn table_profile(angles_deg: &[f64], torques: &[f64]) -> TorqueProfile {
        let mut a = heapless::Vec::new();
        let mut t = heapless::Vec::new();
        for (&x, &y) in angles_deg.iter().zip(torques) {
            a.push(x.to_radians()).unwrap();
            t.push(y).unwrap();
        }
        TorqueProfile {
            name: heapless::String::new(),
            mode: ProfileMode::Table {
                angle_rad: a,
                torque_nm: t,
            },
            ramp_s: 0.0,
            limits: ProfileLimits {
                torque_nm: 0.5,
                speed_rad_s: 60.0,
            },
            content_hash: 0,
        }
    }

    #[test]
    fn table_passes_through_points_and_wraps_smoothly() {
        let a: Vec<f64> = [0.0, 90.0, 180.0, 270.0]
            .iter()
            .map(|d: &f64| d.to_radians())
            .collect();
        let t = [0.1, 0.2, 0.1, 0.0];
        for (x, y) in a.iter().zip(&t) {
            assert!((table_torque_nm(&a, &t, *x) - y).abs() < 1e-12);
            assert!((table_torque_nm(&a, &t, *x + TAU) - y).abs() < 1e-12);
        }
        // Continuity and smoothness across the wrap at 2*pi.
        let e = 1e-7;
        let before = table_torque_nm(&a, &t, TAU - e);
        let after = table_torque_nm(&a, &t, e);
        assert!((before - after).abs() < 1e-6);
        let d_before =
            (table_torque_nm(&a, &t, TAU - e) - table_torque_nm(&a, &t, TAU - 2.0 * e)) / e;
        let d_after = (table_torque_nm(&a, &t, 2.0 * e) - table_torque_nm(&a, &t, e)) / e;
        assert!((d_before - d_after).abs() < 1e-3, "{d_before} vs {d_after}");
        // A sinusoid sampled at 32 points is reproduced to within 1 % of its amplitude.
        let a: Vec<f64> = (0..32).map(|k| TAU * k as f64 / 32.0).collect();
        let t: Vec<f64> = a.iter().map(|x| x.sin()).collect();
        for k in 0..1000 {
            let q = TAU * k as f64 / 1000.0;
            assert!((table_torque_nm(&a, &t, q) - q.sin()).abs() < 0.01);
        }
    }

    #[test]
    fn table_non_uniform_first_point_not_zero() {
        let a: Vec<f64> = [30.0, 100.0, 250.0]
            .iter()
            .map(|d: &f64| d.to_radians())
            .collect();
        let t = [0.3, -0.1, 0.05];
        for (x, y) in a.iter().zip(&t) {
            assert!((table_torque_nm(&a, &t, *x) - y).abs() < 1e-12);
        }
        let v = table_torque_nm(&a, &t, 10f64.to_radians());
        assert!(v.is_finite() && v.abs() < 1.0);
    }

    /// Integrate J qdd = tau - load with the law in the loop.
    fn simulate(law: &mut TorqueLaw, seconds: f64, qd0: f64) -> (f64, f64) {
        let dt = 1e-3;
        let (mut q, mut qd, mut tau) = (0.0, qd0, 0.0);
        let stop = StopConfig::default();
        let mut t_ns = 0u64;
        let mut max_step: f64 = 0.0;
        for _ in 0..(seconds / dt) as usize {
            let out = law.evaluate(
                &LawInput {
                    now_ns: t_ns,
                    dt_s: dt,
                    q_rad: q,
                    qd_rad_s: qd,
                    prev_torque_nm: tau,
                },
                &LIM,
                &stop,
                &J,
            );
            max_step = max_step.max((out.torque_nm - tau).abs());
            tau = out.torque_nm;
            let qdd = (tau - 0.03) / J.inertia_kg_m2; // plant load 0.03: the model thinks 0.02
            qd += qdd * dt;
            q += qd * dt;
            t_ns += 1_000_000;
        }
        (qd, max_step)
    }

    #[test]
    fn speed_hold_reaches_target_despite_mismatch() {
        let mut law = TorqueLaw::new();
        let p = TorqueProfile::speed_hold(
            "t",
            3.0,
            1.0,
            ProfileLimits {
                torque_nm: 0.5,
                speed_rad_s: 60.0,
            },
        );
        law.engage(Some(p), 0, 0.0, 0.0, 0.0, &J);
        let (qd, max_step) = simulate(&mut law, 3.0, 0.0);
        assert!((qd - 3.0 * TAU).abs() < 0.01 * 3.0 * TAU, "qd {qd}");
        assert!(max_step <= LIM.slew_nm_s * 1e-3 + 1e-12);
    }

    #[test]
    fn switch_is_bumpless() {
        let mut law = TorqueLaw::new();
        // Torque in force 0.2 N*m at 10 rad/s; switching to a speed profile must start at 0.2.
        let p = TorqueProfile::speed_hold(
            "t",
            2.0,
            2.0,
            ProfileLimits {
                torque_nm: 0.5,
                speed_rad_s: 60.0,
            },
        );
        law.engage(Some(p), 0, 1.0, 10.0, 0.2, &J);
        let stop = StopConfig::default();
        let out = law.evaluate(
            &LawInput {
                now_ns: 0,
                dt_s: 1e-3,
                q_rad: 1.0,
                qd_rad_s: 10.0,
                prev_torque_nm: 0.2,
            },
            &LIM,
            &stop,
            &J,
        );
        assert!((out.torque_nm - 0.2).abs() < 1e-3, "{}", out.torque_nm);
        assert!(!out.limits.contains(LimitFlags::SLEW));
        // And to a table, blending from the torque in force.
        law.engage(
            Some(table_profile(&[0.0, 180.0], &[0.0, 0.0])),
            0,
            1.0,
            10.0,
            0.2,
            &J,
        );
        let mut tp = table_profile(&[0.0, 180.0], &[0.0, 0.0]);
        tp.ramp_s = 1.0;
        law.engage(Some(tp), 0, 1.0, 10.0, 0.2, &J);
        let out = law.evaluate(
            &LawInput {
                now_ns: 500_000_000,
                dt_s: 1e-3,
                q_rad: 1.0,
                qd_rad_s: 10.0,
                prev_torque_nm: 0.1,
            },
            &LIM,
            &stop,
            &J,
        );
        assert!((out.torque_nm - 0.1).abs() < 1e-9, "{}", out.torque_nm);
    }

    #[test]
    fn torque_limit_and_antiwindup() {
        let mut law = TorqueLaw::new();
        let p = TorqueProfile::speed_hold(
            "t",
            9.0,
            0.0,
            ProfileLimits {
                torque_nm: 0.1,
                speed_rad_s: 60.0,
            },
        );
        law.engage(Some(p), 0, 0.0, 0.0, 0.0, &J);
        let stop = StopConfig::default();
        let mut tau = 0.0;
        for k in 0..2000u64 {
            let out = law.evaluate(
                &LawInput {
                    now_ns: k * 1_000_000,
                    dt_s: 1e-3,
                    q_rad: 0.0,
                    qd_rad_s: 0.0,
                    prev_torque_nm: tau,
                },
                &LIM,
                &stop,
                &J,
            );
            assert!(out.torque_nm.abs() <= 0.1 + 1e-12);
            tau = out.torque_nm;
        }
        // Held at the limit for 2 s with a 56 rad/s error: the integrator stayed bounded.
        assert!(law.integ_nm.abs() <= 0.1 + 1e-12);
    }

    #[test]
    fn constant_profile_speed_limited() {
        let mut law = TorqueLaw::new();
        let p = TorqueProfile {
            name: heapless::String::new(),
            mode: ProfileMode::Constant { torque_nm: 0.3 },
            ramp_s: 0.0,
            limits: ProfileLimits {
                torque_nm: 0.5,
                speed_rad_s: 20.0,
            },
            content_hash: 0,
        };
        law.engage(Some(p), 0, 0.0, 0.0, 0.0, &J);
        let (qd, _) = simulate(&mut law, 5.0, 0.0);
        assert!(qd < 20.5 && qd > 15.0, "qd {qd}");
    }

    fn sequence(steps: &[(f64, f64, f64)]) -> TorqueProfile {
        let mut v = heapless::Vec::new();
        for &(target_hz, ramp_s, hold_s) in steps {
            v.push(crate::control::profile::SequenceStep {
                target_hz,
                ramp_s,
                hold_s,
            })
            .unwrap();
        }
        TorqueProfile {
            name: heapless::String::new(),
            mode: ProfileMode::Sequence {
                steps: v,
                kp_nm_per_rad_s: 0.03,
                ki_nm_per_rad: 0.25,
            },
            ramp_s: 1.0,
            limits: ProfileLimits {
                torque_nm: 0.5,
                speed_rad_s: 60.0,
            },
            content_hash: 0,
        }
    }

    /// The reference of a sequence, by hand: 0 -> 2 Hz over 1 s, hold 1 s; -> 1 Hz
    /// over 0.5 s, hold 0.5 s; -> 3 Hz at once (ramp 0), then held for ever.
    #[test]
    fn sequence_reference_ramps_and_holds_each_step_in_turn() {
        let mut law = TorqueLaw::new();
        law.engage(
            Some(sequence(&[
                (2.0, 1.0, 1.0),
                (1.0, 0.5, 0.5),
                (3.0, 0.0, 0.2),
            ])),
            0,
            0.0,
            0.0,
            0.0,
            &J,
        );
        let stop = StopConfig::default();
        let (mut q, mut qd, mut tau) = (0.0, 0.0, 0.0);
        let dt = 1e-3;
        let w = |hz: f64| hz * TAU;
        let want = |t: f64| -> (f64, f64) {
            match t {
                t if t < 1.0 => (w(2.0) * t, w(2.0)),
                t if t < 2.0 => (w(2.0), 0.0),
                t if t < 2.5 => (w(2.0) - w(1.0) * (t - 2.0) / 0.5, -w(1.0) / 0.5),
                t if t < 3.0 => (w(1.0), 0.0),
                _ => (w(3.0), 0.0),
            }
        };
        let mut max_err: f64 = 0.0;
        for k in 0..6000u64 {
            let t = k as f64 * dt;
            let out = law.evaluate(
                &LawInput {
                    now_ns: k * 1_000_000,
                    dt_s: dt,
                    q_rad: q,
                    qd_rad_s: qd,
                    prev_torque_nm: tau,
                },
                &LIM,
                &stop,
                &J,
            );
            // away from the corners (one tick either side) the reference is exact
            let near_corner = [1.0, 2.0, 2.5, 3.0].iter().any(|c| (t - c).abs() < 1.5e-3);
            if !near_corner {
                let (r, a) = want(t);
                assert!(
                    (out.speed_ref_rad_s - r).abs() < 1e-9,
                    "t {t}: ref {} want {r}",
                    out.speed_ref_rad_s
                );
                // the feedforward is the model's at the reference and its acceleration
                let ff = J.inertia_kg_m2 * a + J.load_nm;
                assert!(
                    (out.feedforward_nm - ff).abs() < 1e-12,
                    "t {t}: ff {}",
                    out.feedforward_nm
                );
            }
            assert_eq!(out.ramp_done, t >= 3.0, "t {t}");
            if t > 4.0 {
                max_err = max_err.max((qd - w(3.0)).abs());
            }
            tau = out.torque_nm;
            qd += (tau - 0.03) / J.inertia_kg_m2 * dt;
            q += qd * dt;
        }
        // the same PI holds the last target despite the model's load error
        assert!(max_err < 0.01 * w(3.0), "speed error {max_err}");
        assert!(law.is_following_profile());
    }

    #[test]
    fn a_sequence_starts_from_the_reference_in_force_and_stops_like_any() {
        let mut law = TorqueLaw::new();
        let p = TorqueProfile::speed_hold(
            "t",
            2.0,
            0.0,
            ProfileLimits {
                torque_nm: 0.5,
                speed_rad_s: 60.0,
            },
        );
        law.engage(Some(p), 0, 0.0, w2(), 0.02, &J);
        let stop = StopConfig::default();
        let inp = |now_ns: u64| LawInput {
            now_ns,
            dt_s: 1e-3,
            q_rad: 0.0,
            qd_rad_s: w2(),
            prev_torque_nm: 0.02,
        };
        law.evaluate(&inp(0), &LIM, &stop, &J);
        // switch to a sequence whose first step ramps to 4 Hz over 2 s: it starts at 2 Hz
        law.engage(
            Some(sequence(&[(4.0, 2.0, 1.0)])),
            1_000_000,
            0.0,
            w2(),
            0.02,
            &J,
        );
        let out = law.evaluate(&inp(1_000_000), &LIM, &stop, &J);
        assert!(
            (out.speed_ref_rad_s - w2()).abs() < 1e-9,
            "{}",
            out.speed_ref_rad_s
        );
        assert!(
            (out.torque_nm - 0.02).abs() < 1e-3,
            "bumpless: {}",
            out.torque_nm
        );
        let out = law.evaluate(&inp(1_001_000_000), &LIM, &stop, &J);
        assert!(
            (out.speed_ref_rad_s - 3.0 * TAU).abs() < 1e-6,
            "{}",
            out.speed_ref_rad_s
        );
        // a stop ramps down from the reference in force
        law.begin_stop(1_001_000_000, 0.0, 3.0 * TAU, 0.02, &stop, &J);
        assert!(!law.is_following_profile());
        let (qd, _) = simulate(&mut law, 3.0, 3.0 * TAU);
        assert!(qd.abs() < 0.2, "qd {qd}");
    }

    fn w2() -> f64 {
        2.0 * TAU
    }

    #[test]
    fn stop_ramps_to_rest() {
        let mut law = TorqueLaw::new();
        law.begin_stop(0, 0.0, 20.0, 0.05, &StopConfig::default(), &J);
        let (qd, _) = simulate(&mut law, 3.0, 20.0);
        assert!(qd.abs() < 0.2, "qd {qd}");
    }
}
