//! Issue 11 item 4: a drive that reboots under the daemon (a brown-out, a watchdog
//! reset of its MCU) comes back on the bus in IDLE with its errors cleared, as if
//! nothing happened. The daemon must latch a fault and never re-arm it without an
//! operator: tested on the bus, in simulated time, for both firmware lines.

use vscreen::can::cansimple::{self, AxisState, Message, NodeId, ProtocolVersion, RebootAction};
use vscreen::can::{CanBus, Clock};
use vscreen::control::core::Command;
use vscreen::control::profile::{ProfileLimits, TorqueProfile};
use vscreen::control::safety::SafetyState;
use vscreen::daemon::controller::Links;
use vscreen::daemon::sim::{daemon_config_for_sim, plant_config_for_daemon, with_protocol, SimRig};
use vscreen_plant::drive::AxisState as DriveState;
use vscreen_plant::FaultPlan;

fn rebooted_under_the_daemon(version: ProtocolVersion) {
    let mut cfg = daemon_config_for_sim(1000);
    cfg.drive.protocol = version;
    let plant = with_protocol(plant_config_for_daemon(), version);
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
    r.run_for(3.0, |_, _| {});
    assert_eq!(r.ctl.core().state(), SafetyState::Running);
    r.tapped();

    // The drive reboots (the tap sends Reboot as a brown-out would, from outside the daemon).
    let f = cansimple::encode(NodeId::ZERO, &Message::Reboot(RebootAction::Reboot));
    r.tap.try_send(&f).unwrap();
    let t_reboot = r.clock.now_ns();
    r.run_for(0.2, |_, _| {});
    let fault = r
        .ctl
        .core()
        .fault()
        .expect("no fault latched after the reboot");
    assert_eq!(r.ctl.core().state(), SafetyState::Fault);
    eprintln!("{version:?}: reboot -> {fault:?}");

    // It comes back IDLE with no error; the daemon stays in Fault for 10 s and never
    // asks for closed loop again.
    r.run_for(10.0, |rep, _| assert_eq!(rep.step.torque_nm, 0.0));
    assert_eq!(r.plant.drive().counters().reboots, 1);
    assert_eq!(r.plant.drive().state(), DriveState::Idle);
    assert!(
        r.plant.drive().errors().is_empty(),
        "back with its errors cleared"
    );
    assert_eq!(r.ctl.core().state(), SafetyState::Fault);
    let closed_loop_requests = r
        .tapped()
        .iter()
        .filter(|x| x.timestamp_ns > t_reboot)
        .filter_map(|x| cansimple::decode(&x.frame, version).ok())
        .filter(|(_, m)| matches!(m, Message::SetAxisState(AxisState::ClosedLoopControl)))
        .count();
    assert_eq!(closed_loop_requests, 0, "re-armed without an operator");

    // The operator's reset (then start) brings it back.
    r.ctl.inject_command(Command::FaultReset);
    r.run_for(0.1, |_, _| {});
    assert_eq!(r.ctl.core().state(), SafetyState::Idle);
    r.ctl.inject_command(Command::Start);
    r.run_for(2.0, |_, _| {});
    assert_eq!(r.ctl.core().state(), SafetyState::Running);
}

#[test]
fn reboot_under_the_daemon_latches_on_0_6() {
    rebooted_under_the_daemon(ProtocolVersion::V0_6);
}

#[test]
fn reboot_under_the_daemon_latches_on_0_5() {
    rebooted_under_the_daemon(ProtocolVersion::V0_5);
}
