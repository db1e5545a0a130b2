//! Each injected fault does what it says, seen from a scripted master on the virtual bus.

mod common;

use common::{Harness, MS};
use vscreen_can::cansimple::{axis_error_v0_6 as e06, AxisState, CmdId, Limits, Message};
use vscreen_can::{BusEvent, CanBus};
use vscreen_model::Model;
use vscreen_plant::drive::AxisState as DriveState;
use vscreen_plant::{Fault, FaultKind, FaultPlan, PlantConfig};

fn plan(faults: &[(f64, FaultKind)]) -> FaultPlan {
    FaultPlan::new(
        faults
            .iter()
            .map(|&(at_s, kind)| Fault { at_s, kind })
            .collect(),
    )
    .unwrap()
}

fn quiet() -> PlantConfig {
    let mut cfg = PlantConfig::drawing();
    cfg.drive.vel_limit_turn_s = 20.0;
    cfg.can.encoder_msg_rate_ms = 1;
    // Some bearing drag, so a constant torque settles at a finite speed (~25 rad/s at 0.05 N*m).
    cfg.model.friction.viscous_nm_per_rad_s = 2e-3;
    cfg
}

fn arm(h: &mut Harness) {
    h.send(Message::SetAxisState(AxisState::ClosedLoopControl));
    h.run_ms(1);
    assert_eq!(h.plant.drive().state(), DriveState::ClosedLoopControl);
}

#[test]
fn drop_tx_loses_about_that_fraction_of_frames() {
    let mut h = Harness::with_faults(
        quiet(),
        plan(&[(0.0, FaultKind::DropTx { probability: 0.3 })]),
    );
    h.run_ms(1999);
    let n = h.count(CmdId::GetEncoderEstimates, 0, 2000 * MS);
    // 2000 sent with p = 0.7 of arriving: mean 1400, sd ~20.
    assert!((1300..=1500).contains(&n), "{n}");
    assert_eq!(
        h.plant.stats().tx_dropped_fault as usize + n + h.count(CmdId::Heartbeat, 0, 2000 * MS),
        2020
    );
}

#[test]
fn drop_rx_of_one_makes_the_drive_deaf() {
    let mut h = Harness::with_faults(
        quiet(),
        plan(&[(0.0, FaultKind::DropRx { probability: 1.0 })]),
    );
    h.send(Message::SetAxisState(AxisState::ClosedLoopControl));
    h.run_ms(10);
    assert_eq!(h.plant.drive().state(), DriveState::Idle);
    assert_eq!(h.plant.stats().rx_dropped_fault, 1);
}

#[test]
fn delay_tx_holds_every_frame_back_by_the_delay() {
    let mut h = Harness::with_faults(
        quiet(),
        plan(&[(0.5, FaultKind::DelayTx { delay_s: 0.005 })]),
    );
    h.run_ms(600);
    // Before 0.5 s one encoder frame per ms; the frame of tick 500 ms arrives at 505 ms,
    // nothing in between.
    assert_eq!(h.count(CmdId::GetEncoderEstimates, 500 * MS, 505 * MS), 0);
    assert_eq!(h.count(CmdId::GetEncoderEstimates, 505 * MS, 506 * MS), 1);
    assert_eq!(h.count(CmdId::GetEncoderEstimates, 506 * MS, 600 * MS), 94);
    // RTR answers are late too.
    h.clear_seen();
    let t0 = h.now_ns();
    h.request(CmdId::GetVersion);
    h.run_ms(10);
    let at = h
        .seen
        .iter()
        .find(|s| s.msg.map(|m| m.cmd()) == Some(CmdId::GetVersion))
        .unwrap()
        .t_ns;
    assert_eq!(at, t0 + 6 * MS);
}

#[test]
fn encoder_freeze_holds_the_reported_position_while_the_crank_moves() {
    let mut cfg = quiet();
    cfg.sim.qd0_rad_s = 5.0;
    let mut h = Harness::with_faults(
        cfg,
        plan(&[
            (0.2, FaultKind::EncoderFreeze),
            (0.6, FaultKind::EncoderResume),
        ]),
    );
    h.run_ms(250);
    let q0 = h.plant.mechanism().q_rad();
    let pos = |h: &Harness| match h.last(CmdId::GetEncoderEstimates) {
        Some(Message::EncoderEstimates(e)) => e,
        other => panic!("{other:?}"),
    };
    let p0 = pos(&h);
    h.run_ms(300);
    assert!(
        (h.plant.mechanism().q_rad() - q0).abs() > 0.1,
        "the crank kept turning"
    );
    let p1 = pos(&h);
    assert!((p1.pos_turns - p0.pos_turns).abs() < 1e-4, "{p0:?} {p1:?}");
    assert_eq!(p1.vel_turns_s, 0.0);
    h.run_ms(100);
    let p2 = pos(&h);
    let truth_turns = h.plant.mechanism().q_rad() / std::f64::consts::TAU;
    assert!(
        (p2.pos_turns as f64 - truth_turns).abs() < 1e-2,
        "{p2:?} vs {truth_turns}"
    );
}

#[test]
fn silent_node_sends_nothing_until_resumed_but_still_listens() {
    let mut h = Harness::with_faults(
        quiet(),
        plan(&[(0.1, FaultKind::Silent), (0.5, FaultKind::Resume)]),
    );
    h.run_ms(600);
    let any = |from: u64, to: u64| {
        h.seen
            .iter()
            .filter(|s| s.t_ns >= from && s.t_ns < to)
            .count()
    };
    assert!(any(0, 100 * MS) > 90);
    assert_eq!(any(101 * MS, 500 * MS), 0);
    assert!(any(501 * MS, 600 * MS) > 90);
}

#[test]
fn over_current_latches_the_current_limit_error_and_disarms() {
    let mut h = Harness::with_faults(quiet(), plan(&[(0.1, FaultKind::OverCurrent)]));
    arm(&mut h);
    h.send(Message::set_input_torque(0.05));
    h.run_ms(300);
    assert_eq!(h.plant.drive().state(), DriveState::Idle);
    assert_eq!(h.plant.torque_nm(), 0.0);
    let hb = h.last_heartbeat();
    assert!(hb.axis_error.contains(e06::CURRENT_LIMIT_VIOLATION));
    assert_eq!(hb.axis_state, AxisState::Idle);
    h.request(CmdId::GetError);
    h.run_ms(1);
    match h.last(CmdId::GetError) {
        Some(Message::Error { disarm_reason, .. }) => {
            assert!(disarm_reason.contains(e06::CURRENT_LIMIT_VIOLATION))
        }
        other => panic!("{other:?}"),
    }
}

#[test]
fn under_voltage_sags_the_bus_trips_and_cannot_be_cleared_while_low() {
    let mut cfg = quiet();
    cfg.can.bus_voltage_msg_rate_ms = 10;
    let mut h = Harness::with_faults(cfg, plan(&[(0.1, FaultKind::UnderVoltage)]));
    arm(&mut h);
    h.run_ms(200);
    match h.last(CmdId::GetBusVoltageCurrent) {
        Some(Message::BusVoltageCurrent { bus_voltage_v, .. }) => assert_eq!(bus_voltage_v, 8.0),
        other => panic!("{other:?}"),
    }
    assert_eq!(h.plant.drive().state(), DriveState::Idle);
    assert!(h
        .last_heartbeat()
        .axis_error
        .contains(e06::DC_BUS_UNDER_VOLTAGE));
    h.send(Message::ClearErrors { identify: false });
    h.run_ms(1);
    h.send(Message::SetAxisState(AxisState::ClosedLoopControl));
    h.run_ms(101);
    assert_eq!(h.plant.drive().state(), DriveState::Idle);
    assert!(h
        .last_heartbeat()
        .axis_error
        .contains(e06::DC_BUS_UNDER_VOLTAGE));
}

#[test]
fn jam_stalls_the_crank_against_the_drive_torque() {
    let mut h = Harness::with_faults(quiet(), plan(&[(0.5, FaultKind::Jam { friction_nm: 2.0 })]));
    arm(&mut h);
    h.send(Message::set_input_torque(0.2));
    h.run_ms(400);
    assert!(
        h.plant.mechanism().qd_rad_s().abs() > 1.0,
        "turning before the jam"
    );
    assert!(!h.plant.mechanism().is_stuck());
    // The jam builds over JAM_RAMP_S = 0.5 s; then the crank is held.
    h.run_ms(700);
    assert!(h.plant.mechanism().is_stuck());
    let q = h.plant.mechanism().q_rad();
    h.run_ms(200);
    assert_eq!(h.plant.mechanism().q_rad(), q);
    assert_eq!(h.plant.encoder().vel_estimate_turn_s(), 0.0);
    // The drive keeps pushing (a jam is not a drive error).
    assert_eq!(h.plant.drive().state(), DriveState::ClosedLoopControl);
    assert!((h.plant.torque_nm() - 0.2).abs() < 1e-6);
}

/// The controller's 1-DOF model predicts q̈ from the applied torque; a broken strut makes
/// the crank's real acceleration depart from it for good.
#[test]
fn broken_strut_shows_in_the_model_residual() {
    let mut cfg = quiet();
    cfg.motor.rotor_inertia_kg_m2 = 0.0;
    let controller_model = Model::new(cfg.model).unwrap();
    let mut h = Harness::with_faults(cfg, plan(&[(1.0, FaultKind::BrokenStrut)]));
    arm(&mut h);
    h.send(Message::set_input_torque(0.05));
    let mut before = 0.0f64;
    let mut after = 0.0f64;
    // The torque held over the interval just simulated (the drive sets it at each tick).
    let mut held_nm = 0.0;
    h.run_ms_with(2000, |h| {
        let m = h.plant.mechanism();
        let predicted = controller_model
            .forward(m.q_rad(), m.qd_rad_s(), held_nm)
            .unwrap();
        let residual = (m.qdd_rad_s2() - predicted).abs() / predicted.abs().max(1.0);
        let t = h.now_ns();
        if t > 10 * MS && t < 1000 * MS {
            before = before.max(residual);
        } else if t > 1001 * MS {
            after = after.max(residual);
        }
        held_nm = h.plant.torque_nm();
    });
    eprintln!("model residual: intact {before:.2e}, broken {after:.3}");
    assert!(h.plant.mechanism().strut_broken());
    assert!(before < 1e-6, "intact: residual {before}");
    assert!(after > 0.2, "broken: residual {after}");
}

#[test]
fn garbage_frames_arrive_at_the_rate_and_the_drive_carries_on() {
    let mut h = Harness::with_faults(
        quiet(),
        plan(&[(0.0, FaultKind::Garbage { rate_hz: 500.0 })]),
    );
    h.run_ms(999);
    assert_eq!(h.plant.stats().garbage_sent, 500);
    // The master sees the garbage (frames besides the plant's 100 + 1000 regular ones).
    let regular =
        h.count(CmdId::Heartbeat, 0, 1000 * MS) + h.count(CmdId::GetEncoderEstimates, 0, 1000 * MS);
    assert_eq!(regular, 1010);
    assert_eq!(h.seen.len(), 1010 + 500);
    assert_eq!(h.last_heartbeat().axis_state, AxisState::Idle);
}

#[test]
fn bus_off_is_seen_by_every_node_and_silences_the_plant_until_restart() {
    let mut h = Harness::with_faults(
        quiet(),
        plan(&[(0.2, FaultKind::BusOff), (0.6, FaultKind::BusRestart)]),
    );
    h.run_ms(300);
    assert!(
        h.events.iter().any(|&(_, e)| e == BusEvent::BusOff),
        "{:?}",
        h.events
    );
    assert!(h.vbus.is_bus_off());
    let sent_during = h.seen.iter().filter(|s| s.t_ns > 201 * MS).count();
    assert_eq!(sent_during, 0);
    // The master cannot send either.
    let f = vscreen_can::cansimple::encode(h.node, &Message::Estop);
    assert!(h.master.try_send(&f).is_err());
    h.run_ms(400);
    assert!(h.events.iter().any(|&(_, e)| e == BusEvent::Restarted));
    assert!(h.seen.iter().filter(|s| s.t_ns > 601 * MS).count() > 90);
    assert_eq!(h.plant.last_bus_event(), Some(BusEvent::Restarted));
}

#[test]
fn same_seed_same_traffic_with_noise_and_drops() {
    let run = || {
        let mut cfg = quiet();
        cfg.encoder.noise_counts_std = 2.0;
        let mut h = Harness::with_faults(
            cfg,
            plan(&[
                (0.0, FaultKind::DropTx { probability: 0.1 }),
                (0.0, FaultKind::Garbage { rate_hz: 50.0 }),
            ]),
        );
        h.send(Message::SetLimits(Limits {
            vel_limit_turns_s: 20.0,
            current_limit_a: 10.0,
        }));
        h.run_ms(300);
        h.seen.iter().map(|s| (s.t_ns, s.frame)).collect::<Vec<_>>()
    };
    let a = run();
    assert!(a.len() > 200);
    assert_eq!(a, run());
}

#[test]
fn delay_rx_makes_commands_act_late() {
    let mut h = Harness::with_faults(
        quiet(),
        plan(&[(0.0, FaultKind::DelayRx { delay_s: 0.02 })]),
    );
    h.send(Message::SetAxisState(AxisState::ClosedLoopControl));
    // Read at the tick 1 ms after sending, acted on 20 ms after that.
    h.run_ms(20);
    assert_eq!(h.plant.drive().state(), DriveState::Idle);
    h.run_ms(1);
    assert_eq!(h.plant.drive().state(), DriveState::ClosedLoopControl);
}
