//! The drive settings the daemon depends on (issue 11 item 3), on the bus in simulated
//! time: the torque-mode speed clamp's `vel_gain` (set by the daemon with Set_Vel_Gains,
//! and checked against the config's limits), and the missing settings an arming failure
//! names.

use vscreen::config::DaemonConfig;
use vscreen::control::core::Command;
use vscreen::control::profile::{ProfileLimits, TorqueProfile};
use vscreen::control::safety::SafetyState;
use vscreen::daemon::controller::{Controller, DriveLink, Links};
use vscreen::daemon::sim::{daemon_config_for_sim, plant_config_for_daemon, SimRig};
use vscreen_plant::FaultPlan;

/// ODrive clamps torque in torque mode to `(vel_limit - |vel|) * vel_gain`
/// (fw-v0.5.6 `controller.cpp:137-141`). The daemon sets `vel_limit` to
/// `vel_limit_margin` x the overspeed threshold, so at the threshold the clamp leaves
/// `(margin - 1) x threshold x vel_gain`. By hand: 50 rad/s x 0.25 = 12.5 rad/s of
/// headroom (1.9894 turn/s); x ODrive's 1/6 N*m/(turn/s) = 0.3316 N*m < the 0.5 N*m limit:
/// refused, and the gain needed is 0.5 / 12.5 = 0.04 N*m*s/rad (0.2513 N*m/(turn/s)).
#[test]
fn a_config_whose_torque_limit_the_drive_clamp_would_cut_is_refused() {
    let mut cfg = DaemonConfig::default();
    cfg.limits.speed_rad_s = 50.0;
    cfg.limits.torque_nm = 0.5;
    cfg.drive.vel_limit_margin = 1.25;
    let e = cfg.validate("t.toml").unwrap_err().to_string();
    assert!(e.contains("drive.vel_gain_nm_per_rad_s = 0.0265"), "{e}");
    assert!(e.contains("controller.cpp:137-141"), "{e}");
    assert!(e.contains("leaves 0.3316 N*m"), "{e}");
    assert!(e.contains(">= 0.04000"), "{e}");
    cfg.drive.vel_gain_nm_per_rad_s = 0.04;
    assert!(cfg.validate("t.toml").is_ok());
    // The defaults pass: 60 rad/s, margin 1.5 -> 4.77 turn/s x 1/6 = 0.80 N*m >= 0.5.
    assert!(DaemonConfig::default().validate("t.toml").is_ok());
}

fn speed_hold(r: &mut SimRig) -> (f64, Vec<vscreen::control::fault::FaultCode>) {
    let limits = ProfileLimits {
        torque_nm: 0.5,
        speed_rad_s: 60.0,
    };
    r.run_for(0.05, |_, _| {});
    r.ctl
        .core_mut()
        .apply_profile(TorqueProfile::speed_hold("t", 3.0, 1.0, limits), 0)
        .unwrap();
    r.ctl.inject_command(Command::Start);
    let mut faults = Vec::new();
    r.run_for(3.0, |rep, _| faults.extend(rep.step.new_fault));
    // Judge the hold after the 1 s ramp and 2 s of settling: 3 Hz = 18.85 rad/s.
    let target = 3.0 * core::f64::consts::TAU;
    let mut sq = 0.0;
    let mut n = 0.0;
    r.run_for(3.0, |rep, plant| {
        faults.extend(rep.step.new_fault);
        let e = plant.mechanism().qd_rad_s() - target;
        sq += e * e;
        n += 1.0;
    });
    ((sq / n).sqrt() / target * 100.0, faults)
}

/// A drive whose `vel_gain` was tuned low (0.003 N*m/(turn/s), e.g. for a position
/// application): at 3 turn/s under a 14.3 turn/s vel_limit its clamp leaves
/// 11.3 x 0.003 = 0.034 N*m, a third of the 0.1 N*m the speed-hold needs at its peak.
/// The daemon sets the gain it was configured with (Set_Vel_Gains, 0x1B) when arming,
/// and the speed is held; a daemon that leaves the drive's gain (the same controller
/// with the low gain in its link) cannot hold it.
#[test]
fn the_daemon_sets_vel_gain_when_arming_so_the_drive_clamp_does_not_cut_torque() {
    let cfg = daemon_config_for_sim(1000);
    let mut plant = plant_config_for_daemon();
    plant.drive.vel_gain_nm_per_turn_s = 0.003;
    let mut r = SimRig::new(&cfg, plant.clone(), FaultPlan::none(), Links::default()).unwrap();
    let (rms, faults) = speed_hold(&mut r);
    assert!(faults.is_empty(), "{faults:?}");
    assert_eq!(r.ctl.core().state(), SafetyState::Running);
    assert!(rms <= 1.0, "tracking RMS {rms} %");
    assert!((r.plant.drive().vel_gain_nm_per_turn_s() - 1.0 / 6.0).abs() < 1e-6);

    let mut r = SimRig::new(&cfg, plant, FaultPlan::none(), Links::default()).unwrap();
    let link = DriveLink {
        vel_gain_nm_per_rad_s: 0.003 / core::f64::consts::TAU,
        ..DriveLink::from_config(&cfg).unwrap()
    };
    r.ctl = Controller::new(
        cfg.control_params(),
        cfg.model().unwrap(),
        link,
        cfg.loop_.telemetry_hz,
        cfg.loop_.status_hz,
        Links::default(),
    );
    let (rms_cut, faults_cut) = speed_hold(&mut r);
    eprintln!("vel_gain set: {rms} %; left at 0.003: {rms_cut} %, faults {faults_cut:?}");
    assert!(
        rms_cut > 5.0 || !faults_cut.is_empty(),
        "the clamp must show: {rms_cut} % {faults_cut:?}"
    );
}

/// Arm a speed-hold and run until a fault latches (at most 3 s); the fault and the hint.
fn arm_until_fault(
    version: vscreen::can::cansimple::ProtocolVersion,
    plant: vscreen_plant::PlantConfig,
) -> (vscreen::control::fault::FaultCode, &'static str) {
    let mut cfg = daemon_config_for_sim(1000);
    cfg.drive.protocol = version;
    let plant = vscreen::daemon::sim::with_protocol(plant, version);
    let mut r = SimRig::new(&cfg, plant, FaultPlan::none(), Links::default()).unwrap();
    let limits = ProfileLimits {
        torque_nm: 0.5,
        speed_rad_s: 60.0,
    };
    r.ctl
        .core_mut()
        .apply_profile(TorqueProfile::speed_hold("t", 3.0, 1.0, limits), 0)
        .unwrap();
    r.ctl.inject_command(Command::Start);
    let mut fault = None;
    for _ in 0..3000 {
        let rep = r.step();
        if let Some(f) = rep.step.new_fault {
            fault = Some(f);
            break;
        }
    }
    let f = fault.expect("a fault within 3 s");
    (f, r.ctl.last_fault_hint().expect("a hint for a setting"))
}

/// A drive without its pre-calibration (the plant's `drive.calibrated = false`): 0.5.x
/// refuses closed loop with INVALID_STATE (fw-v0.5.6 `axis.cpp:572-588`), 0.6.x stays idle
/// (NOT_CALIBRATED; unverified, closed firmware) and arming times out. Either way the
/// fault names the pre-calibration settings of that firmware line, not only the timeout.
#[test]
fn arming_against_an_uncalibrated_drive_names_the_calibration_settings() {
    use vscreen::can::cansimple::ProtocolVersion;
    use vscreen::control::fault::FaultCode;
    let mut plant = plant_config_for_daemon();
    plant.drive.calibrated = false;
    let (f, hint) = arm_until_fault(ProtocolVersion::V0_5, plant.clone());
    assert_eq!(f, FaultCode::AxisError(0x1), "{hint}");
    assert!(
        hint.contains("axis0.motor.config.pre_calibrated = True"),
        "{hint}"
    );
    let (f, hint) = arm_until_fault(ProtocolVersion::V0_6, plant);
    assert_eq!(f, FaultCode::ArmingTimeout, "{hint}");
    assert!(hint.contains("offset_valid"), "{hint}");
}

/// A 0.5.x drive that does not broadcast Get_Encoder_Count (its factory
/// `encoder_count_rate_ms = 0`, fw-v0.5.6 `axis.hpp:63`): the encoder is silent for the
/// daemon (its position comes from the counts) and the fault names that setting.
#[test]
fn a_0_5_drive_without_encoder_count_broadcasts_is_named() {
    use vscreen::can::cansimple::ProtocolVersion;
    use vscreen::control::fault::FaultCode;
    let cfg = daemon_config_for_sim(1000);
    let mut plant =
        vscreen::daemon::sim::with_protocol(plant_config_for_daemon(), ProtocolVersion::V0_5);
    plant.can.encoder_count_msg_rate_ms = 0;
    let mut cfg5 = cfg.clone();
    cfg5.drive.protocol = ProtocolVersion::V0_5;
    let mut r = SimRig::new(&cfg5, plant, FaultPlan::none(), Links::default()).unwrap();
    let mut fault = None;
    for _ in 0..1000 {
        if let Some(f) = r.step().step.new_fault {
            fault = Some(f);
            break;
        }
    }
    assert_eq!(fault, Some(FaultCode::EncoderSilent));
    let hint = r.ctl.last_fault_hint().unwrap();
    assert!(
        hint.contains("axis0.config.can.encoder_count_rate_ms = 1"),
        "{hint}"
    );
}
