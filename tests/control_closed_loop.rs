//! Closed-loop scenarios in simulated time: the controller and the virtual
//! prototype in lock step (`vscreen::daemon::sim::SimRig`), deterministic.
//!
//! The plant differs from the controller's model on purpose (heavier platform,
//! friction the model does not know), so these show the loop coping with mismatch.

use std::f64::consts::TAU;
use vscreen::can::Clock;
use vscreen::control::core::Command;
use vscreen::control::profile::{ProfileLimits, ProfileMode, TorqueProfile};
use vscreen::control::safety::SafetyState;
use vscreen::daemon::controller::Links;
use vscreen::daemon::sim::{daemon_config_for_sim, plant_config_for_daemon, SimRig};
use vscreen_plant::{FaultPlan, PlantConfig};

/// The plant with deliberate mismatch: platform 10 % heavier, dry and viscous
/// friction at R1 that the controller's model does not have.
fn mismatched_plant() -> PlantConfig {
    let mut p = plant_config_for_daemon();
    p.model.masses_kg[3] *= 1.10;
    p.model.friction.coulomb_nm = 0.004;
    p.model.friction.viscous_nm_per_rad_s = 2e-4;
    p
}

fn rig(rate_hz: u32, plant: PlantConfig) -> SimRig {
    SimRig::new(
        &daemon_config_for_sim(rate_hz),
        plant,
        FaultPlan::none(),
        Links::default(),
    )
    .unwrap()
}

fn start(r: &mut SimRig, profile: TorqueProfile) {
    r.run_for(0.05, |_, _| {});
    r.ctl.core_mut().apply_profile(profile, 0).unwrap();
    r.ctl.inject_command(Command::Start);
}

const LIMITS: ProfileLimits = ProfileLimits {
    torque_nm: 0.5,
    speed_rad_s: 60.0,
};

#[test]
fn speed_hold_reaches_target_and_holds_within_1_percent_rms() {
    let mut r = rig(1000, mismatched_plant());
    let target_hz = 3.0;
    start(
        &mut r,
        TorqueProfile::speed_hold("hold-3hz", target_hz, 2.0, LIMITS),
    );
    // Ramp (2 s) and settle (1 s), then measure 10 s of hold against the plant's true speed.
    r.run_for(3.0, |_, _| {});
    assert_eq!(
        r.ctl.core().state(),
        SafetyState::Running,
        "{:?}",
        r.ctl.core().fault()
    );
    let target = target_hz * TAU;
    let (mut sum_sq, mut n, mut max_err) = (0.0, 0usize, 0.0f64);
    r.run_for(10.0, |rep, plant| {
        let e = plant.mechanism().qd_rad_s() - target;
        sum_sq += e * e;
        n += 1;
        max_err = max_err.max(e.abs());
        assert_eq!(rep.step.state, SafetyState::Running);
    });
    let rms_rel = (sum_sq / n as f64).sqrt() / target;
    eprintln!(
        "speed-hold {target_hz} Hz: RMS error {:.3} % of target, max {:.3} rad/s",
        rms_rel * 100.0,
        max_err
    );
    assert!(
        rms_rel < 0.01,
        "RMS tracking error {:.3} % >= 1 %",
        rms_rel * 100.0
    );
}

#[test]
fn stopping_ends_at_rest_with_axis_idle() {
    let mut r = rig(1000, mismatched_plant());
    start(&mut r, TorqueProfile::speed_hold("hold", 2.0, 1.0, LIMITS));
    r.run_for(3.0, |_, _| {});
    assert_eq!(r.ctl.core().state(), SafetyState::Running);
    r.ctl.inject_command(Command::Stop);
    let mut idle_at = None;
    r.run_for(5.0, |rep, plant| {
        if idle_at.is_none() && rep.step.state == SafetyState::Idle {
            idle_at = Some(plant.time_s());
        }
    });
    let idle_at = idle_at.expect("never reached Idle");
    eprintln!("stopped (Idle) at plant t = {idle_at:.2} s");
    assert_eq!(r.ctl.core().state(), SafetyState::Idle);
    assert_eq!(
        r.plant.drive().state(),
        vscreen_plant::drive::AxisState::Idle
    );
    // Let the crank settle under gravity and friction; then it is at rest.
    r.run_for(3.0, |_, _| {});
    assert!(
        r.plant.mechanism().qd_rad_s().abs() < 0.05,
        "crank still moving at {} rad/s",
        r.plant.mechanism().qd_rad_s()
    );
    assert_eq!(r.ctl.core().fault(), None);
}

#[test]
fn table_profile_follows_its_torque_curve() {
    // A damped screen: viscous friction sets the running speed of an open-loop torque
    // table (~30 rad/s, below the profile's speed limit). The friction has been
    // identified and is in the controller's model (else the model residual would
    // rightly call the unexplained 0.035 N*m an overload); the mass mismatch stays.
    let mut plant = mismatched_plant();
    plant.model.friction.viscous_nm_per_rad_s = 1e-3;
    let cfg = daemon_config_for_sim(1000);
    let mut params = vscreen_model::Params::reference();
    params.friction = plant.model.friction;
    let model = vscreen::control::dynamics::ModelDynamics::with_extra_inertia(
        vscreen_model::Model::new(params).unwrap(),
        cfg.model.rotor_inertia_kg_m2,
    );
    let mut r =
        SimRig::with_model(&cfg, model, plant, FaultPlan::none(), Links::default()).unwrap();
    // Torque over crank angle: a base that keeps the crank turning plus a
    // once-per-turn component.
    let mut angle_rad = heapless::Vec::new();
    let mut torque_nm = heapless::Vec::new();
    for k in 0..12 {
        let a = TAU * k as f64 / 12.0;
        angle_rad.push(a).unwrap();
        torque_nm.push(0.035 + 0.03 * a.sin()).unwrap();
    }
    let profile = TorqueProfile {
        name: heapless::String::try_from("table").unwrap(),
        mode: ProfileMode::Table {
            angle_rad: angle_rad.clone(),
            torque_nm: torque_nm.clone(),
        },
        ramp_s: 0.5,
        limits: ProfileLimits {
            torque_nm: 0.5,
            speed_rad_s: 60.0,
        },
        content_hash: 1,
    };
    // From rest the table alone cannot lift the crank over its gravity hump: spin up
    // with speed-hold, then switch to the table while running (bumplessly).
    start(
        &mut r,
        TorqueProfile::speed_hold("spin-up", 4.0, 1.0, LIMITS),
    );
    r.run_for(2.0, |_, _| {});
    r.ctl
        .core_mut()
        .apply_profile(profile, r.clock.now_ns())
        .unwrap();
    r.run_for(3.0, |_, _| {});
    assert_eq!(
        r.ctl.core().state(),
        SafetyState::Running,
        "{:?}",
        r.ctl.core().fault()
    );
    // After the ramp, the torque applied by the drive (motor torque = crank torque
    // here) follows the table at the crank's true angle.
    let mut max_dev: f64 = 0.0;
    let mut limited = false;
    let mut turned = 0.0;
    let q0 = r.plant.mechanism().q_rad();
    r.run_for(3.0, |rep, plant| {
        let want = vscreen::control::law::table_torque_nm(
            &angle_rad,
            &torque_nm,
            plant.mechanism().q_rad(),
        );
        // The torque the drive applies over this tick (commanded one tick earlier).
        max_dev = max_dev.max((plant.torque_nm() - want).abs());
        limited |= rep.step.limits.0 != 0;
        turned = plant.mechanism().q_rad() - q0;
    });
    eprintln!(
        "table: max |torque - table(q)| = {max_dev:.4} N*m over {:.1} turns",
        turned / TAU
    );
    assert!(
        turned > 3.0 * TAU,
        "the crank did not turn three revolutions ({turned} rad)"
    );
    assert!(
        !limited,
        "a limit acted: the table was not followed as written"
    );
    // Within 0.005 N*m (5 % of the table's swing): the angle estimate is age-compensated.
    assert!(
        max_dev < 0.005,
        "torque deviates from the table by {max_dev} N*m"
    );
}

#[test]
fn speed_hold_at_4_khz_holds_and_a_broken_strut_is_still_caught() {
    let mut r = SimRig::new(
        &daemon_config_for_sim(4000),
        mismatched_plant(),
        FaultPlan::new(vec![vscreen_plant::Fault {
            at_s: 4.0,
            kind: vscreen_plant::FaultKind::BrokenStrut,
        }])
        .unwrap(),
        Links::default(),
    )
    .unwrap();
    start(
        &mut r,
        TorqueProfile::speed_hold("hold-4k", 3.0, 1.0, LIMITS),
    );
    r.run_for(2.0, |_, _| {});
    let target = 3.0 * TAU;
    let (mut sq, mut n) = (0.0, 0usize);
    r.run_for(1.9, |_, plant| {
        let e = plant.mechanism().qd_rad_s() - target;
        sq += e * e;
        n += 1;
    });
    let rms_rel = (sq / n as f64).sqrt() / target;
    eprintln!("4 kHz speed-hold: RMS {:.3} %", rms_rel * 100.0);
    assert!(rms_rel < 0.01, "RMS {:.3} %", rms_rel * 100.0);
    assert_eq!(r.ctl.core().state(), SafetyState::Running);
    r.run_for(1.0, |_, _| {});
    assert_eq!(
        r.ctl.core().fault(),
        Some(vscreen::control::fault::FaultCode::ModelResidual)
    );
}
