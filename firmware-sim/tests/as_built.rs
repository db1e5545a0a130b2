//! The prototype as built (`[build]`): its energy balance closes with everything on,
//! the broken strut is a 2-DOF system that conserves energy, the coupling resonates
//! where its stiffness says, and the friction reaches the crank as the joints' speed
//! ratios say.

use std::f64::consts::TAU;
use vscreen_plant::mechanism::Mechanism;
use vscreen_plant::PlantConfig;

/// Everything on (joint friction with Stribeck, ripple, cogging, current lag,
/// compliant damped coupling): over 1.5 s of driven running the change of the total
/// energy equals the motor's work minus what friction and the coupling's damping
/// dissipated, both integrated with the same RK4 stages.
#[test]
fn energy_balance_closes_with_every_deviation_on() {
    let mut cfg = PlantConfig::default();
    cfg.sim.qd0_rad_s = 15.0;
    let mut m = Mechanism::new(&cfg).unwrap();
    let e0 = m.energy_j().unwrap();
    // 2e-5 s: the 400 Hz coupling (omega * dt = 0.05) is resolved to well below 1e-7;
    // at the plant's own 1e-4 s the balance closes to ~1e-5 over these 1.5 s.
    for _ in 0..75_000 {
        m.step(0.12, 2e-5).unwrap();
        assert!(!m.is_stuck());
    }
    let de = m.energy_j().unwrap() - e0;
    let w = m.motor_work_j();
    let diss = m.dissipated_j();
    let err = (de - (w - diss)).abs() / w.abs();
    eprintln!("dE {de:.6} J, motor work {w:.6} J, dissipated {diss:.6} J: error {err:.2e}");
    assert!(w > 0.5 && diss > 0.2, "it really worked: {w} J, {diss} J");
    assert!(err < 1e-7, "{err}");
}

/// A broken strut, no friction, no torque: the crank and the free-swinging platform
/// exchange energy (2-DOF) but the total stays constant. A Coriolis term inconsistent
/// with the mass matrix breaks this at once.
#[test]
fn broken_strut_two_dof_system_conserves_energy() {
    let mut cfg = PlantConfig::drawing();
    cfg.motor.rotor_inertia_kg_m2 = 0.0;
    cfg.sim.qd0_rad_s = 10.0;
    let mut m = Mechanism::new(&cfg).unwrap();
    for _ in 0..1000 {
        m.step(0.0, 1e-4).unwrap();
    }
    m.break_strut();
    let e0 = m.energy_j().unwrap();
    let beta0 = m.hinge_rad();
    let mut worst = 0.0f64;
    let mut swing = 0.0f64;
    for _ in 0..30_000 {
        m.step(0.0, 1e-4).unwrap();
        worst = worst.max(((m.energy_j().unwrap() - e0) / e0).abs());
        swing = swing.max((m.hinge_rad() - beta0).abs());
    }
    eprintln!(
        "broken strut, 3 s coast: worst relative energy error {worst:.2e}, swing {swing:.2} rad"
    );
    assert!(worst < 1e-8, "{worst}");
    assert!(swing > 0.3, "the platform swings about R5: {swing} rad");
}

/// Crank jammed, rotor released with a twist: it rings on the coupling at
/// `sqrt(k / J_r) / 2π` (159 Hz for 40 N*m/rad on 4e-5 kg*m^2), counted from the zero
/// crossings of the twist.
#[test]
fn rotor_rings_on_the_coupling_at_its_resonance() {
    let mut cfg = PlantConfig::drawing();
    cfg.build.coupling.stiffness_nm_per_rad = 40.0;
    cfg.build.coupling.damping_ratio = 0.01;
    let mut m = Mechanism::new(&cfg).unwrap();
    m.set_jam_friction_nm(50.0);
    m.step(0.0, 1e-5).unwrap();
    assert!(m.is_stuck() || m.qd_rad_s() == 0.0);
    // Twist the rotor with a short torque pulse, then let it ring.
    for _ in 0..20 {
        m.step(0.2, 1e-5).unwrap();
    }
    let mut crossings = Vec::new();
    let mut prev = m.rotor_rad() - m.q_rad();
    for i in 0..20_000 {
        m.step(0.0, 1e-5).unwrap();
        let tw = m.rotor_rad() - m.q_rad();
        if prev < 0.0 && tw >= 0.0 {
            crossings.push(i as f64 * 1e-5);
        }
        prev = tw;
    }
    let n = crossings.len();
    assert!(n > 10, "{n} crossings");
    let f = (n - 1) as f64 / (crossings[n - 1] - crossings[0]);
    let want = (40.0f64 / 4e-5).sqrt() / TAU;
    eprintln!("coupling resonance {f:.1} Hz, expected {want:.1} Hz");
    assert!((f - want).abs() < 0.01 * want, "{f} vs {want}");
}

/// The friction the drive pays over whole turns, found by balancing a constant torque
/// until the energy no longer drifts (gravity off, a heavy rigid rotor so the speed
/// hardly varies), equals the equivalent crank friction the mechanism reports (the
/// angle average of `Σ a_j f_j`, computed from the joint speed ratios): dry friction
/// alone (speed-independent above the Stribeck speed), then viscous alone.
#[test]
fn equivalent_crank_friction_is_what_a_steady_turn_costs() {
    fn balanced_torque(cfg: &PlantConfig, guess: f64) -> (f64, f64) {
        let mut m = Mechanism::new(cfg).unwrap();
        let mut tau = guess;
        let mut mean_speed = 0.0;
        for _ in 0..4 {
            let (q0, e0) = (m.q_rad(), m.energy_j().unwrap());
            let mut t = 0.0;
            while m.q_rad() - q0 < 3.0 * TAU {
                m.step(tau, 1e-4).unwrap();
                t += 1e-4;
            }
            let dq = m.q_rad() - q0;
            mean_speed = dq / t;
            tau -= (m.energy_j().unwrap() - e0) / dq;
        }
        (tau, mean_speed)
    }
    let mut cfg = PlantConfig::default();
    cfg.model.gravity_m_s2 = 0.0;
    cfg.build.torque = vscreen_plant::build::TorqueBuild::IDEAL;
    cfg.build.coupling.stiffness_nm_per_rad = 0.0;
    cfg.motor.rotor_inertia_kg_m2 = 0.05;
    cfg.sim.qd0_rad_s = 20.0;
    let mut dry = cfg.clone();
    let mut wet = cfg.clone();
    for j in [
        &mut dry.build.friction.r1,
        &mut dry.build.friction.r2,
        &mut dry.build.friction.r3,
        &mut dry.build.friction.r4,
        &mut dry.build.friction.r5,
        &mut dry.build.friction.s6,
        &mut dry.build.friction.s7,
    ] {
        j.viscous_nm_per_rad_s = 0.0;
    }
    for j in [
        &mut wet.build.friction.r1,
        &mut wet.build.friction.r2,
        &mut wet.build.friction.r3,
        &mut wet.build.friction.r4,
        &mut wet.build.friction.r5,
        &mut wet.build.friction.s6,
        &mut wet.build.friction.s7,
    ] {
        j.coulomb_nm = 0.0;
        j.static_nm = 0.0;
    }
    let (_, c) = Mechanism::new(&dry)
        .unwrap()
        .equivalent_crank_friction()
        .unwrap();
    let (b, _) = Mechanism::new(&wet)
        .unwrap()
        .equivalent_crank_friction()
        .unwrap();
    let (tau_dry, _) = balanced_torque(&dry, c);
    let (tau_wet, w) = balanced_torque(&wet, b * 20.0);
    eprintln!(
        "equivalent crank friction: c {c:.4e} N*m (balanced {tau_dry:.4e}), b {b:.4e} N*m*s/rad (balanced at {w:.2} rad/s: {:.4e})",
        tau_wet / w
    );
    assert!((tau_dry - c).abs() < 0.005 * c, "{tau_dry} vs {c}");
    assert!((tau_wet / w - b).abs() < 0.01 * b, "{} vs {b}", tau_wet / w);
}
