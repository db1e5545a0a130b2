//! The plant's RK4 substep is chosen by accuracy, not habit.
//!
//! Over a simulated minute of the demo's duty at speed (3 Hz crank, the speed target
//! swinging by 10 %, the demo's prototype: the drawing with a heavier platform and
//! bearing friction), the mechanism at [`PlantConfig::drawing`]'s substep stays within
//! 1e-6 rad and 1e-6 rad/s of the same mechanism at 10 kHz. Both runs are driven as the
//! daemon drives the plant: a torque held for each 1 ms service period, computed from
//! that run's own state at the period's start (a PI speed law), so differences the loop
//! corrects are corrected and differences that grow (phase) show.
//!
//! Measured (06:10 UTC 2026-12-15, release build): max |dq| / |dqd| against 10 kHz is
//! 8.5e-6 / 9.7e-5 at 1 kHz, 5.3e-7 / 6.1e-6 at 2 kHz, 3.2e-8 / 3.7e-7 at 4 kHz,
//! 1.3e-8 / 1.5e-7 at 5 kHz: RK4's fourth order (x16 per halving). 4 kHz is the
//! coarsest rate that meets both bounds, so the drawing runs at 4 kHz.
//!
//! The prototype as built ([`PlantConfig::default`]) runs at 10 kHz: its 400 Hz compliant
//! coupling needs it (the third test). Its error was first order in the substep while
//! the current loop's output was held over each substep (1.7e-4 rad at 10 kHz against
//! 40 kHz); with the output taken at each RK4 stage's time it is fourth order
//! (9.0e-7 rad at 10 kHz).
//!
//! Starting from rest and stopping to rest is different: stick-slip events (the crank
//! held by static friction) are detected at substep boundaries, a first-order error in
//! their timing whatever the rate; the second test bounds that run separately.

use vscreen_plant::mechanism::Mechanism;
use vscreen_plant::PlantConfig;

struct Trace {
    q: Vec<f64>,
    qd: Vec<f64>,
}

const TARGET_RAD_S: f64 = 3.0 * core::f64::consts::TAU;

fn demo_plant() -> PlantConfig {
    // As the demo builds its prototype (src/app/demo.rs): the drawing, with a 5 %
    // heavier platform and bearing friction the controller does not know.
    let mut c = PlantConfig::drawing();
    c.model.masses_kg[3] *= 1.05;
    c.model.friction.coulomb_nm = 0.003;
    c.model.friction.viscous_nm_per_rad_s = 1e-4;
    c
}

/// 60 s at `substep_hz` following `w_ref(t)`, torque updated every 1 ms.
fn run(cfg: &PlantConfig, substep_hz: u32, w_ref: impl Fn(f64) -> f64) -> Trace {
    let mut m = Mechanism::new(cfg).unwrap();
    let per_ms = substep_hz / 1000;
    let h = 1.0 / substep_hz as f64;
    let (kp, ki, limit) = (0.02, 0.2, 0.5);
    let mut integral = 0.0f64;
    let n = 60_000;
    let mut tr = Trace {
        q: Vec::with_capacity(n),
        qd: Vec::with_capacity(n),
    };
    for k in 0..n {
        let t = k as f64 * 1e-3;
        let w = w_ref(t);
        let e = w - m.qd_rad_s();
        integral = (integral + ki * e * 1e-3).clamp(-limit, limit);
        let tau = if w > 0.0 {
            (kp * e + integral).clamp(-limit, limit)
        } else {
            0.0
        };
        m.set_time(t);
        for _ in 0..per_ms {
            m.step(tau, h).unwrap();
        }
        tr.q.push(m.q_rad());
        tr.qd.push(m.qd_rad_s());
    }
    tr
}

/// Largest |a - b| and the ms where it is.
fn max_diff(a: &[f64], b: &[f64]) -> (f64, usize) {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .enumerate()
        .fold((0.0, 0), |acc, (i, d)| if d > acc.0 { (d, i) } else { acc })
}

fn compare(cfg: &PlantConfig, w_ref: impl Fn(f64) -> f64 + Copy) -> (f64, f64, Trace) {
    let reference = run(cfg, 10_000, w_ref);
    {
        // The next rate down, for the record (it misses the bounds at speed).
        let hz = 2000;
        let t = run(cfg, hz, w_ref);
        println!(
            "substep {hz} Hz: max |dq| {:.2e} rad, max |dqd| {:.2e} rad/s",
            max_diff(&t.q, &reference.q).0,
            max_diff(&t.qd, &reference.qd).0
        );
    }
    let t = run(cfg, cfg.sim.substep_hz, w_ref);
    let (dq, iq) = max_diff(&t.q, &reference.q);
    let (dqd, iqd) = max_diff(&t.qd, &reference.qd);
    println!(
        "chosen {} Hz: max |dq| {dq:.2e} rad at {iq} ms, max |dqd| {dqd:.2e} rad/s at {iqd} ms",
        cfg.sim.substep_hz
    );
    (dq, dqd, reference)
}

#[test]
fn drawing_substep_tracks_a_10_khz_reference_over_a_minute_at_speed() {
    let mut cfg = demo_plant();
    assert_eq!(cfg.sim.substep_hz, 4000, "the drawing's rate, chosen here");
    cfg.sim.qd0_rad_s = TARGET_RAD_S;
    let swing = |t: f64| TARGET_RAD_S * (1.0 + 0.1 * (t / 10.0).min(1.0) * (0.5 * t).sin());
    let (dq, dqd, reference) = compare(&cfg, swing);
    // The duty ran: the crank turned ~190 times and the speed swung.
    assert!(reference.q.last().unwrap() - cfg.sim.q0_rad > 1000.0);
    let top = reference.qd.iter().cloned().fold(0.0, f64::max);
    assert!(top > 1.08 * TARGET_RAD_S, "top speed {top}");
    assert!(
        dq <= 1e-6,
        "substep {} Hz: |dq| {dq:e} rad",
        cfg.sim.substep_hz
    );
    assert!(
        dqd <= 1e-6,
        "substep {} Hz: |dqd| {dqd:e} rad/s",
        cfg.sim.substep_hz
    );
}

/// From rest, ramp to 3 Hz over 3 s, hold, ramp down to rest at 55 s. Measured at the
/// same time as above: max |dq| 2.3e-3 rad at 1 kHz, 4.7e-4 at 2 kHz, 2.6e-4 at 4 kHz,
/// 3.5e-4 at 5 kHz, all at the final stick (not monotonic in the rate: where each run's
/// last slip ends depends on which substep sees the speed cross zero). Bound: 1e-3 rad
/// (0.06 degree, 2.6 counts of the plant's 16384 CPR encoder).
#[test]
fn stick_slip_at_start_and_stop_stays_within_a_few_encoder_counts() {
    let cfg = demo_plant();
    let duty = |t: f64| TARGET_RAD_S * (t / 3.0).min(1.0) * ((55.0 - t) / 5.0).clamp(0.0, 1.0);
    let (dq, _dqd, reference) = compare(&cfg, duty);
    let top = reference.qd.iter().cloned().fold(0.0, f64::max);
    assert!(top > 18.0, "reached {top} rad/s");
    assert!(reference.qd[59_999].abs() < 0.5, "back near rest");
    assert!(
        dq <= 1e-3,
        "substep {} Hz: |dq| {dq:e} rad",
        cfg.sim.substep_hz
    );
}

/// The prototype as built: every deviation on (current lag, ripple, cogging, a 400 Hz
/// compliant coupling, joint friction). Its substep (10 kHz) against a 40 kHz run over
/// the same minute. Measured 08:50 UTC (release): max |dq| 2.1e-3 / 6.1e-5 / 2.1e-5 /
/// 2.4e-6 / 9.0e-7 / 4.6e-8 rad at 2 / 4 / 5 / 8 / 10 / 20 kHz, fourth order (x16 per
/// halving or better) since the current loop's output is taken at each RK4 stage's own
/// time; holding it over the substep had made it first order (1.7e-4 rad at 10 kHz).
/// The crank speed carries the coupling's lightly damped ringing, excited by every 1 ms
/// torque step: 1.2e-5 rad/s at 10 kHz, 6.8e-7 at 20 kHz. 10 kHz is kept for the as-built
/// plant (the angle within 1e-6 rad); the speed bound here is the measured one with a
/// margin, so that a return to first order (x190 on the angle) fails.
#[test]
fn as_built_substep_is_fourth_order_and_within_1e6_rad_of_a_40_khz_reference() {
    let mut cfg = PlantConfig::default();
    assert_eq!(
        cfg.sim.substep_hz, 10_000,
        "the as-built plant's rate, chosen here"
    );
    assert!(
        cfg.build.torque.current_bandwidth_hz > 0.0,
        "the current lag is on"
    );
    assert!(
        cfg.build.coupling.stiffness_nm_per_rad > 0.0,
        "the coupling is compliant"
    );
    cfg.sim.qd0_rad_s = TARGET_RAD_S;
    let swing = |t: f64| TARGET_RAD_S * (1.0 + 0.1 * (t / 10.0).min(1.0) * (0.5 * t).sin());
    let reference = run(&cfg, 40_000, swing);
    let half = run(&cfg, cfg.sim.substep_hz / 2, swing);
    let chosen = run(&cfg, cfg.sim.substep_hz, swing);
    let (dq_half, _) = max_diff(&half.q, &reference.q);
    let (dq, iq) = max_diff(&chosen.q, &reference.q);
    let (dqd, iqd) = max_diff(&chosen.qd, &reference.qd);
    println!(
        "as built: {} Hz max |dq| {dq_half:.2e} rad; {} Hz max |dq| {dq:.2e} rad at {iq} ms, \
         max |dqd| {dqd:.2e} rad/s at {iqd} ms",
        cfg.sim.substep_hz / 2,
        cfg.sim.substep_hz
    );
    assert!(
        reference.q.last().unwrap() - cfg.sim.q0_rad > 1000.0,
        "the duty ran"
    );
    assert!(dq <= 1e-6, "|dq| {dq:e} rad at {} Hz", cfg.sim.substep_hz);
    assert!(
        dqd <= 3e-5,
        "|dqd| {dqd:e} rad/s at {} Hz",
        cfg.sim.substep_hz
    );
    // Halving the rate must cost at least x8 (fourth order gives x16; first order x2).
    assert!(
        dq_half >= 8.0 * dq,
        "order: {dq_half:e} at half the rate vs {dq:e}: not fourth order"
    );
}
