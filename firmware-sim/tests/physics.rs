//! The physics of the plant checked against the model: energy conservation without
//! friction, the encoder's resolution, the paper's drive case through the bus.

mod common;

use common::{Harness, MS};
use std::f64::consts::TAU;
use vscreen_can::cansimple::{AxisState, CmdId, Limits, Message};
use vscreen_plant::mechanism::Mechanism;
use vscreen_plant::PlantConfig;

fn conservative() -> PlantConfig {
    let mut cfg = PlantConfig::drawing();
    cfg.motor.rotor_inertia_kg_m2 = 0.0;
    cfg.model.friction = Default::default();
    cfg.sim.qd0_rad_s = 8.0;
    cfg
}

/// With friction off, no rotor inertia and zero torque, the total energy (model's
/// `Model::energy`, kinetic + gravity) stays constant. RK4 at 10 kHz over 5 s of swinging
/// and turning keeps it to better than 1e-9 relative (the observed drift is printed).
#[test]
fn frictionless_plant_conserves_energy_as_the_model_does() {
    let cfg = conservative();
    let mut m = Mechanism::new(&cfg).unwrap();
    let e0 = m.energy_j().unwrap();
    let mut worst = 0.0f64;
    for _ in 0..50_000 {
        m.step(0.0, 1e-4).unwrap();
        worst = worst.max(((m.energy_j().unwrap() - e0) / e0).abs());
    }
    eprintln!("RK4 10 kHz, 5 s: worst relative energy error {worst:.3e} (E0 = {e0:.6} J)");
    assert!(worst < 1e-9, "{worst}");
    // It really moved: several crank turns.
    assert!(m.q_rad().abs() > 2.0 * TAU, "q = {}", m.q_rad());
}

/// The same through the whole plant (IDLE drive: zero torque), at its own substep rate.
#[test]
fn idle_plant_on_the_bus_conserves_energy() {
    let cfg = conservative();
    let mut h = Harness::new(cfg);
    let e0 = h.plant.mechanism().energy_j().unwrap();
    h.run_ms(2000);
    let e1 = h.plant.mechanism().energy_j().unwrap();
    assert!(((e1 - e0) / e0).abs() < 1e-9, "{e0} -> {e1}");
}

/// With rotor inertia the rotor's kinetic energy is part of the total, and still conserved.
#[test]
fn rotor_inertia_energy_is_conserved_too() {
    let mut cfg = conservative();
    cfg.motor.rotor_inertia_kg_m2 = 4e-5;
    let mut m = Mechanism::new(&cfg).unwrap();
    let e0 = m.energy_j().unwrap();
    for _ in 0..20_000 {
        m.step(0.0, 1e-4).unwrap();
    }
    assert!(((m.energy_j().unwrap() - e0) / e0).abs() < 1e-9);
}

/// Work done by the motor shows up as energy: ∫τ q̇ dt = ΔE (within the integrator's error).
#[test]
fn motor_work_equals_energy_gain() {
    let cfg = conservative();
    let mut m = Mechanism::new(&cfg).unwrap();
    let e0 = m.energy_j().unwrap();
    let tau = 0.05;
    let q0 = m.q_rad();
    for _ in 0..10_000 {
        m.step(tau, 1e-4).unwrap();
    }
    let work = tau * (m.q_rad() - q0);
    let gain = m.energy_j().unwrap() - e0;
    // After 1 s the crank turns at ~100 rad/s (0.01 rad per substep): RK4's error grows
    // with (ω·dt)^4; observed ~2e-7 relative.
    eprintln!(
        "work {work:.9} J, energy gain {gain:.9} J, relative {:.2e}",
        ((gain - work) / work).abs()
    );
    assert!(
        ((gain - work) / work).abs() < 1e-6,
        "work {work} gain {gain}"
    );
}

/// The raw reading is the true angle floored to a whole count, and it moves in steps of
/// exactly one count, 2π/CPR, for two resolutions (slow crank, gravity off, so every
/// change is a single count).
#[test]
fn encoder_quantization_step_is_two_pi_over_cpr() {
    for cpr in [16384u32, 1000] {
        let mut cfg = conservative();
        cfg.encoder.cpr = cpr;
        cfg.model.gravity_m_s2 = 0.0;
        cfg.sim.qd0_rad_s = 0.05;
        let mut h = Harness::new(cfg);
        let step = h.plant.encoder().resolution_rad();
        assert_eq!(step, TAU / cpr as f64);
        let mut readings = Vec::new();
        h.run_ms_with(2000, |h| {
            let e = h.plant.encoder();
            let q = h.plant.mechanism().q_rad();
            assert!(
                q - e.count_rad() >= -1e-12 && q - e.count_rad() < step + 1e-12,
                "q {q} read {}",
                e.count_rad()
            );
            readings.push(e.count_rad());
        });
        let changes: Vec<f64> = readings
            .windows(2)
            .map(|w| w[1] - w[0])
            .filter(|d| *d != 0.0)
            .collect();
        // 0.05 rad/s for 2 s = 0.1 rad: 16 counts at CPR 1000, 260 at 16384.
        assert!(changes.len() >= 15, "{cpr}: {} changes", changes.len());
        for d in &changes {
            assert!(
                (d - step).abs() < 1e-12,
                "{cpr}: change {d} rad, step {step} rad"
            );
        }
    }
}

/// The paper's drive case, run through the bus: 50 N·mm from q0 = 1.2 rad, q̇0 = 1 rad/s
/// reaches ~140-146° after 0.15 s (reference prototype, no rotor inertia, no friction).
#[test]
fn paper_drive_case_through_the_bus() {
    let mut cfg = conservative();
    cfg.sim.qd0_rad_s = 1.0;
    cfg.can.encoder_msg_rate_ms = 1;
    let mut h = Harness::new(cfg);
    h.send(Message::SetLimits(Limits {
        vel_limit_turns_s: 100.0,
        current_limit_a: 10.0,
    }));
    h.send(Message::set_input_torque(0.05));
    h.send(Message::SetAxisState(AxisState::ClosedLoopControl));
    h.run_ms(1);
    let t0 = h.now_ns();
    let q_start = h.plant.mechanism().q_rad();
    h.run_ms(150);
    assert_eq!(h.now_ns() - t0, 150 * MS);
    let q = h.plant.mechanism().q_rad().to_degrees();
    // Started 1 ms late (at 1.2 + ~0.001 rad), so allow a little around the paper's band.
    assert!((q_start - 1.2).abs() < 0.01);
    assert!((138.0..=148.0).contains(&q), "{q} deg");
    match h.last(CmdId::GetEncoderEstimates) {
        Some(Message::EncoderEstimates(e)) => {
            assert!(
                (e.pos_turns as f64 * 360.0 - q).abs() < 1.0,
                "{} vs {q}",
                e.pos_turns * 360.0
            )
        }
        other => panic!("{other:?}"),
    }
}
