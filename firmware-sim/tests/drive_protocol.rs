//! The plant alone against scripted masters on the virtual bus, in simulated time:
//! the drive's state machine, watchdog, broadcast rates, RTR answers and limits, as a
//! master sees them on the wire.

mod common;

use common::{Harness, MS};
use vscreen_can::cansimple::{
    axis_error_v0_6 as e06, AxisState, CmdId, ControlMode, InputMode, Limits, Message, RebootAction,
};
use vscreen_plant::drive::AxisState as DriveState;
use vscreen_plant::PlantConfig;

/// The reference screen swings freely under gravity in IDLE (no friction): well past the
/// factory 2 turn/s, which would trip the overspeed check in tests not about it.
fn quiet() -> PlantConfig {
    let mut cfg = PlantConfig::default();
    cfg.drive.vel_limit_turn_s = 20.0;
    cfg
}

fn closed_loop(h: &mut Harness) {
    h.send(Message::SetAxisState(AxisState::ClosedLoopControl));
    h.run_ms(1);
    assert_eq!(h.plant.drive().state(), DriveState::ClosedLoopControl);
}

#[test]
fn powers_up_idle_enters_and_leaves_closed_loop() {
    let mut h = Harness::new(quiet());
    h.run_ms(150);
    let hb = h.last_heartbeat();
    assert_eq!(hb.axis_state, AxisState::Idle);
    assert_eq!(hb.axis_error.bits(), 0);
    h.send(Message::SetAxisState(AxisState::ClosedLoopControl));
    h.run_ms(101);
    assert_eq!(h.last_heartbeat().axis_state, AxisState::ClosedLoopControl);
    assert_eq!(h.last_heartbeat().procedure_result, 0);
    h.send(Message::SetAxisState(AxisState::Idle));
    h.run_ms(101);
    assert_eq!(h.last_heartbeat().axis_state, AxisState::Idle);
}

#[test]
fn closed_loop_is_refused_while_an_error_is_latched() {
    let mut h = Harness::new(quiet());
    closed_loop(&mut h);
    h.send(Message::Estop);
    h.run_ms(101);
    let hb = h.last_heartbeat();
    assert_eq!(hb.axis_state, AxisState::Idle);
    assert!(hb.axis_error.contains(e06::ESTOP_REQUESTED));
    // Refused: stays IDLE, procedure result DISARMED (3).
    h.send(Message::SetAxisState(AxisState::ClosedLoopControl));
    h.run_ms(101);
    let hb = h.last_heartbeat();
    assert_eq!(hb.axis_state, AxisState::Idle);
    assert_eq!(hb.procedure_result, 3);
    // Get_Error shows the active error and the disarm reason.
    h.request(CmdId::GetError);
    h.run_ms(1);
    match h.last(CmdId::GetError) {
        Some(Message::Error {
            active_errors,
            disarm_reason,
        }) => {
            assert!(active_errors.contains(e06::ESTOP_REQUESTED));
            assert!(disarm_reason.contains(e06::ESTOP_REQUESTED));
        }
        other => panic!("{other:?}"),
    }
    h.send(Message::ClearErrors { identify: false });
    h.run_ms(1);
    h.send(Message::SetAxisState(AxisState::ClosedLoopControl));
    h.run_ms(101);
    let hb = h.last_heartbeat();
    assert_eq!(hb.axis_state, AxisState::ClosedLoopControl);
    assert_eq!(hb.axis_error.bits(), 0);
}

#[test]
fn watchdog_expires_within_one_service_tick_of_its_timeout() {
    let mut cfg = quiet();
    cfg.drive.enable_watchdog = true;
    cfg.drive.watchdog_timeout_s = 0.05;
    let mut h = Harness::new(cfg);
    closed_loop(&mut h);
    // Feed it with torque commands every 1 ms for 200 ms: it never expires.
    h.run_ms_with(200, |h| h.send(Message::set_input_torque(0.01)));
    assert_eq!(h.plant.drive().state(), DriveState::ClosedLoopControl);
    // The last command was read at the tick at now (it was sent 1 ms before).
    let last_feed_ns = h.now_ns();
    let mut tripped_at = None;
    for _ in 0..100 {
        h.run_ms(1);
        if tripped_at.is_none() && h.plant.drive().state() == DriveState::Idle {
            tripped_at = Some(h.now_ns());
        }
    }
    let t = tripped_at.expect("watchdog never expired");
    let tick = h.plant.tick_ns();
    assert!(t > last_feed_ns + 50 * MS, "expired early at {t}");
    assert!(t <= last_feed_ns + 50 * MS + tick, "expired late at {t}");
    assert_eq!(h.plant.torque_nm(), 0.0);
    assert!(h
        .last_heartbeat()
        .axis_error
        .contains(e06::WATCHDOG_TIMER_EXPIRED));
    assert_eq!(h.last_heartbeat().axis_state, AxisState::Idle);
}

#[test]
fn rtr_requests_also_feed_the_watchdog() {
    let mut cfg = quiet();
    cfg.drive.enable_watchdog = true;
    cfg.drive.watchdog_timeout_s = 0.02;
    let mut h = Harness::new(cfg);
    closed_loop(&mut h);
    h.run_ms_with(300, |h| h.request(CmdId::GetEncoderEstimates));
    assert_eq!(h.plant.drive().state(), DriveState::ClosedLoopControl);
    h.run_ms(30);
    assert_eq!(h.plant.drive().state(), DriveState::Idle);
}

#[test]
fn broadcasts_at_default_rates_over_one_second() {
    let mut h = Harness::new(PlantConfig::default());
    h.run_ms(999);
    // Ticks at 0, 1, ..., 999 ms: heartbeats at 0, 100, ..., 900; encoder every 10 ms.
    assert_eq!(h.count(CmdId::Heartbeat, 0, 1000 * MS), 10);
    assert_eq!(h.count(CmdId::GetEncoderEstimates, 0, 1000 * MS), 100);
    // Off by default, as on ODrive.
    assert_eq!(h.count(CmdId::GetIq, 0, 1000 * MS), 0);
}

#[test]
fn encoder_period_of_1_ms_for_a_1_khz_master_and_optional_broadcasts() {
    let mut cfg = PlantConfig::default();
    cfg.can.encoder_msg_rate_ms = 1;
    cfg.can.heartbeat_msg_rate_ms = 50;
    cfg.can.iq_msg_rate_ms = 5;
    cfg.can.torques_msg_rate_ms = 10;
    cfg.can.bus_voltage_msg_rate_ms = 20;
    cfg.can.error_msg_rate_ms = 100;
    let mut h = Harness::new(cfg);
    h.run_ms(999);
    assert_eq!(h.count(CmdId::GetEncoderEstimates, 0, 1000 * MS), 1000);
    assert_eq!(h.count(CmdId::Heartbeat, 0, 1000 * MS), 20);
    assert_eq!(h.count(CmdId::GetIq, 0, 1000 * MS), 200);
    assert_eq!(h.count(CmdId::GetTorques, 0, 1000 * MS), 100);
    assert_eq!(h.count(CmdId::GetBusVoltageCurrent, 0, 1000 * MS), 50);
    assert_eq!(h.count(CmdId::GetError, 0, 1000 * MS), 10);
}

#[test]
fn rtr_requests_are_answered_with_the_drive_state() {
    let mut cfg = quiet();
    cfg.sim.qd0_rad_s = 3.0;
    let mut h = Harness::new(cfg);
    closed_loop(&mut h);
    h.send(Message::set_input_torque(0.05));
    h.run_ms(20);
    for cmd in [
        CmdId::GetVersion,
        CmdId::Heartbeat,
        CmdId::GetError,
        CmdId::GetEncoderEstimates,
        CmdId::GetIq,
        CmdId::GetBusVoltageCurrent,
        CmdId::GetTorques,
    ] {
        h.clear_seen();
        h.request(cmd);
        h.run_ms(1);
        let reply = h
            .last(cmd)
            .unwrap_or_else(|| panic!("no answer to {cmd:?}"));
        let enc = h.plant.encoder();
        match reply {
            Message::Version(v) => {
                assert_eq!((v.fw_version_major, v.fw_version_minor), (0, 6));
            }
            Message::Heartbeat(hb) => assert_eq!(hb.axis_state, AxisState::ClosedLoopControl),
            Message::Error { active_errors, .. } => assert_eq!(active_errors.bits(), 0),
            Message::EncoderEstimates(e) => {
                assert_eq!(e.pos_turns, enc.pos_estimate_turns() as f32);
                assert_eq!(e.vel_turns_s, enc.vel_estimate_turn_s() as f32);
                assert!(e.vel_turns_s > 0.0);
            }
            Message::Iq {
                iq_setpoint_a,
                iq_measured_a,
            } => {
                let expect = 0.05 / (8.27 / 270.0);
                assert!(
                    (iq_setpoint_a as f64 - expect).abs() < 1e-3,
                    "{iq_setpoint_a}"
                );
                assert_eq!(iq_setpoint_a, iq_measured_a);
            }
            Message::BusVoltageCurrent {
                bus_voltage_v,
                bus_current_a,
            } => {
                assert_eq!(bus_voltage_v, 24.0);
                // Driving forward: power drawn from the supply.
                assert!(bus_current_a > 0.0, "{bus_current_a}");
            }
            Message::Torques {
                torque_target_nm,
                torque_estimate_nm,
            } => {
                assert!((torque_target_nm - 0.05).abs() < 1e-6);
                assert!((torque_estimate_nm - 0.05).abs() < 1e-6);
            }
            other => panic!("unexpected {other:?}"),
        }
    }
}

#[test]
fn torque_limit_follows_set_limits_current_limit() {
    let mut h = Harness::new(quiet());
    closed_loop(&mut h);
    h.send(Message::SetLimits(Limits {
        vel_limit_turns_s: 100.0,
        current_limit_a: 1.0,
    }));
    h.send(Message::set_input_torque(0.5));
    h.run_ms(2);
    let kt = 8.27 / 270.0;
    assert!(
        (h.plant.torque_nm() - kt).abs() < 1e-9,
        "{}",
        h.plant.torque_nm()
    );
    assert!((h.plant.drive().torque_limit_nm() - kt).abs() < 1e-12);
    h.send(Message::set_input_torque(-0.5));
    h.run_ms(2);
    assert!((h.plant.torque_nm() + kt).abs() < 1e-9);
}

#[test]
fn default_vel_limit_holds_a_forgetful_master_near_2_turns_s() {
    let mut cfg = PlantConfig::drawing();
    // No overspeed trip, so the speed limiting itself is visible.
    cfg.drive.enable_overspeed_error = false;
    let mut h = Harness::new(cfg.clone());
    closed_loop(&mut h);
    h.send(Message::set_input_torque(0.3));
    let mut max_vel = 0.0f64;
    h.run_ms_with(3000, |h| {
        max_vel = max_vel.max(h.plant.encoder().vel_estimate_turn_s())
    });
    // Torque fades as vel reaches 2 turn/s; gravity can push it a little beyond.
    assert!(max_vel < 2.5, "max {max_vel} turn/s");
    assert!(max_vel > 1.8, "max {max_vel} turn/s");
    // The same master that raises vel_limit goes well past it.
    let mut h = Harness::new(cfg);
    closed_loop(&mut h);
    h.send(Message::SetLimits(Limits {
        vel_limit_turns_s: 50.0,
        current_limit_a: 10.0,
    }));
    h.send(Message::set_input_torque(0.3));
    let mut max_vel = 0.0f64;
    h.run_ms_with(3000, |h| {
        max_vel = max_vel.max(h.plant.encoder().vel_estimate_turn_s())
    });
    assert!(max_vel > 4.0, "max {max_vel} turn/s");
}

#[test]
fn overspeed_trips_velocity_limit_violation() {
    let mut cfg = PlantConfig::default();
    // Speed limiting in torque mode switched off in the drive's config, so 0.3 N*m runs the
    // crank away; the overspeed check (1.2 x 2 turn/s) must disarm the axis.
    cfg.drive.enable_torque_mode_vel_limit = false;
    let mut h = Harness::new(cfg);
    closed_loop(&mut h);
    h.send(Message::set_input_torque(0.3));
    let mut max_vel_armed = 0.0f64;
    h.run_ms_with(3000, |h| {
        if h.plant.drive().state() == DriveState::ClosedLoopControl {
            max_vel_armed = max_vel_armed.max(h.plant.encoder().vel_estimate_turn_s().abs());
        }
    });
    assert!(h
        .plant
        .drive()
        .errors()
        .contains(vscreen_plant::drive::DriveErrors::VELOCITY_LIMIT_VIOLATION));
    assert_eq!(h.plant.drive().state(), DriveState::Idle);
    assert!(h
        .last_heartbeat()
        .axis_error
        .contains(e06::VELOCITY_LIMIT_VIOLATION));
    // Tripped within one tick of crossing 2.4 turn/s (a tick adds at most ~0.01 turn/s here).
    assert!(max_vel_armed <= 2.45, "{max_vel_armed}");
}

#[test]
fn torque_ramp_input_mode_slews_at_the_configured_rate() {
    let mut cfg = quiet();
    cfg.drive.torque_ramp_rate_nm_s = 0.5;
    let mut h = Harness::new(cfg);
    h.send(Message::SetControllerMode {
        control_mode: ControlMode::TorqueControl,
        input_mode: InputMode::TorqueRamp,
    });
    h.run_ms(1);
    closed_loop(&mut h);
    h.send(Message::set_input_torque(0.1));
    h.run_ms(101);
    // 100 ticks after the command: 0.5 N*m/s * 0.1 s = 0.05 N*m.
    let t = h.plant.drive().torque_setpoint_nm();
    assert!((t - 0.05).abs() < 1e-3, "{t}");
    h.run_ms(200);
    let t = h.plant.drive().torque_setpoint_nm();
    // 0.1 as f32 on the wire.
    assert!(
        (t - 0.1).abs() < 1e-7,
        "{t} {:?} {:?}",
        h.plant.drive().state(),
        h.plant.drive().errors()
    );
}

#[test]
fn reboot_takes_the_node_off_the_bus_then_back_idle_without_errors() {
    let mut h = Harness::new(quiet());
    closed_loop(&mut h);
    h.send(Message::Estop);
    h.run_ms(1);
    h.send(Message::Reboot(RebootAction::Reboot));
    h.run_ms(1);
    let t0 = h.now_ns();
    h.clear_seen();
    h.run_ms(450);
    assert!(
        h.seen.is_empty(),
        "node talked while rebooting: {:?}",
        h.seen.first()
    );
    h.run_ms(200);
    let hb = h.last_heartbeat();
    assert_eq!(hb.axis_state, AxisState::Idle);
    assert_eq!(hb.axis_error.bits(), 0);
    assert!(h.seen.iter().all(|s| s.t_ns >= t0 + 500 * MS));
}

#[test]
fn frames_for_other_nodes_are_ignored_and_node_id_is_configurable() {
    let mut cfg = PlantConfig::default();
    cfg.can.node_id = 5;
    let mut h = Harness::new(cfg);
    // Node 0's closed-loop request is not for us.
    let other = vscreen_can::cansimple::encode(
        vscreen_can::cansimple::NodeId::new(0).unwrap(),
        &Message::SetAxisState(AxisState::ClosedLoopControl),
    );
    h.send_frame(other);
    h.run_ms(101);
    assert_eq!(h.plant.drive().state(), DriveState::Idle);
    assert_eq!(h.plant.stats().rx_ignored, 1);
    // Our heartbeat is on id 5 << 5 | 1.
    let hb = h
        .seen
        .iter()
        .find(|s| s.msg.map(|m| m.cmd()) == Some(CmdId::Heartbeat))
        .unwrap();
    assert_eq!(hb.frame.id(), vscreen_can::CanId::Standard(5 << 5 | 1));
    h.send(Message::SetAxisState(AxisState::ClosedLoopControl));
    h.run_ms(1);
    assert_eq!(h.plant.drive().state(), DriveState::ClosedLoopControl);
}

#[test]
fn protocol_0_5_heartbeat_layout_and_error_bits() {
    let mut cfg = PlantConfig::default();
    cfg.can.protocol = vscreen_plant::config::ProtocolVersion::V0_5;
    let mut h = Harness::new(cfg);
    closed_loop(&mut h);
    h.send(Message::Estop);
    h.run_ms(101);
    match h.last(CmdId::Heartbeat) {
        Some(Message::HeartbeatV05(hb)) => {
            assert_eq!(hb.axis_state, AxisState::Idle);
            assert!(hb
                .axis_error
                .contains(vscreen_can::cansimple::axis_error_v0_5::ESTOP_REQUESTED));
        }
        other => panic!("{other:?}"),
    }
}

#[test]
fn malformed_frames_for_the_node_are_counted_not_fatal() {
    let mut h = Harness::new(PlantConfig::default());
    // Set_Input_Torque with 2 bytes instead of 4; an unknown command id 0x1E (between Get_Powers 0x1D and Enter_DFU_Mode 0x1F).
    h.send_frame(vscreen_can::Frame::new(vscreen_can::CanId::Standard(0x0E), &[1, 2]).unwrap());
    h.send_frame(vscreen_can::Frame::new(vscreen_can::CanId::Standard(0x1E), &[0; 8]).unwrap());
    h.run_ms(101);
    assert_eq!(h.plant.stats().rx_decode_errors, 2);
    assert_eq!(h.last_heartbeat().axis_state, AxisState::Idle);
}

fn hb05(h: &Harness) -> vscreen_can::cansimple::HeartbeatV05 {
    match h.last(CmdId::Heartbeat) {
        Some(Message::HeartbeatV05(hb)) => hb,
        other => panic!("{other:?}"),
    }
}

/// fw-v0.5.6 feeds the watchdog once at boot (`Firmware/MotorControl/axis.cpp:80`,
/// `apply_config`) and checks it on every control loop in every state
/// (`main.cpp:416`, `axis.cpp:171-181`): with `enable_watchdog` on and no master
/// talking, IDLE shows WATCHDOG_TIMER_EXPIRED (0x800) one timeout after boot.
/// Clear_Errors (itself a frame that feeds it, `can_simple.cpp:60`) clears it.
#[test]
fn protocol_0_5_latches_the_watchdog_in_idle_after_boot() {
    use vscreen_can::cansimple::axis_error_v0_5 as e05;
    let mut cfg = quiet();
    cfg.can.protocol = vscreen_plant::config::ProtocolVersion::V0_5;
    cfg.can.heartbeat_msg_rate_ms = 10;
    cfg.drive.enable_watchdog = true;
    cfg.drive.watchdog_timeout_s = 0.05;
    let mut h = Harness::new(cfg);
    h.run_ms(40);
    assert_eq!(hb05(&h).axis_error.bits(), 0, "fed at boot");
    h.run_ms(30);
    let hb = hb05(&h);
    assert_eq!(hb.axis_state, AxisState::Idle);
    assert_eq!(hb.axis_error, e05::WATCHDOG_TIMER_EXPIRED);
    assert_eq!(h.plant.drive().counters().watchdog_expiries, 1);
    // Latched, not re-counted, while it stays starved.
    h.run_ms(200);
    assert_eq!(h.plant.drive().counters().watchdog_expiries, 1);
    h.send(Message::ClearErrors { identify: false });
    h.run_ms(11);
    assert_eq!(hb05(&h).axis_error.bits(), 0);
    // A master that keeps talking keeps it fed, in IDLE too.
    h.run_ms_with(300, |h| h.send(Message::SetInputTorque { torque_nm: 0.0 }));
    assert_eq!(hb05(&h).axis_error.bits(), 0);
    // After a reboot it is fed once more, then starves again.
    h.send(Message::Reboot(RebootAction::Reboot));
    h.run_ms(500 + 40);
    assert_eq!(hb05(&h).axis_error.bits(), 0);
    h.run_ms(30);
    assert_eq!(hb05(&h).axis_error, e05::WATCHDOG_TIMER_EXPIRED);
}

/// 0.6.x (closed firmware, unverified): the watchdog is checked only in closed loop
/// unless `drive.watchdog_checked_in_every_state` says otherwise.
#[test]
fn protocol_0_6_watchdog_in_idle_is_a_setting() {
    let mut cfg = quiet();
    cfg.can.heartbeat_msg_rate_ms = 10;
    cfg.drive.enable_watchdog = true;
    cfg.drive.watchdog_timeout_s = 0.05;
    let mut h = Harness::new(cfg.clone());
    h.run_ms(300);
    assert_eq!(h.last_heartbeat().axis_error.bits(), 0);
    cfg.drive.watchdog_checked_in_every_state = Some(true);
    let mut h = Harness::new(cfg.clone());
    h.run_ms(300);
    assert_eq!(
        h.last_heartbeat().axis_error,
        e06::WATCHDOG_TIMER_EXPIRED,
        "{:?}",
        h.last_heartbeat()
    );
    // 0.5.x cannot be told otherwise.
    cfg.can.protocol = vscreen_plant::config::ProtocolVersion::V0_5;
    cfg.drive.watchdog_checked_in_every_state = Some(false);
    let e = cfg.validate().unwrap_err().to_string();
    assert!(e.contains("drive.watchdog_checked_in_every_state"), "{e}");
}

/// The plant's Pos_Estimate is the float32 ODrive sends: after 1e7 turns
/// (2^23 <= 1e7 < 2^24) it can only say whole turns, whatever the crank does.
/// With the circular mapping (0.6 `pos_vel_mapper.config.circular`) the value sent
/// stays in [0, range) and keeps the angle; 0.5.x sends the linear value anyway.
#[test]
fn pos_estimate_is_float32_and_degrades_with_the_count_unless_circular() {
    let estimates = |cfg: PlantConfig| -> Vec<f32> {
        let mut h = Harness::new(cfg);
        h.run_ms(200);
        h.seen
            .iter()
            .filter_map(|s| match s.msg {
                Some(Message::EncoderEstimates(e)) => Some(e.pos_turns),
                _ => None,
            })
            .collect()
    };
    let mut cfg = quiet();
    cfg.can.encoder_msg_rate_ms = 1;
    cfg.sim.q0_rad = 1.2; // 0.19 turn: the screen swings down from there under gravity
    cfg.encoder.start_turns = 1e7;
    let linear = estimates(cfg.clone());
    assert!(linear.len() >= 190);
    assert!(linear.iter().all(|p| *p == 1e7), "{:?}", &linear[..5]);
    cfg.encoder.circular_range_turns = 1.0;
    let circular = estimates(cfg.clone());
    let first = circular[0] as f64;
    assert!(
        (first - 1.2 / std::f64::consts::TAU).abs() < 1e-3,
        "{first}"
    );
    assert!(circular.iter().all(|p| (0.0..1.0).contains(p)));
    // The angle moves as the screen swings.
    let spread = circular
        .iter()
        .fold(0.0f32, |m, p| m.max((p - circular[0]).abs()));
    assert!(spread > 1e-3, "{spread}");
    cfg.can.protocol = vscreen_plant::config::ProtocolVersion::V0_5;
    assert!(estimates(cfg).iter().all(|p| *p == 1e7));
}

/// Get_Encoder_Count (0x0A, 0.5.x): fw-v0.5.6 sends `shadow_count_` and `count_in_cpr_`
/// as int32 (`can_simple.cpp:262-272`), cyclic at `encoder_count_rate_ms`
/// (`can_simple.cpp:416`) and on request (`:97-99`, RTR or DLC 0). The linear count wraps
/// as an int32 (`encoder.cpp:762`); the count within the turn stays exact
/// (`encoder.cpp:763-764`).
#[test]
fn protocol_0_5_get_encoder_count_is_exact_and_wraps_as_int32() {
    use vscreen_can::cansimple::EncoderCount;
    let mut cfg = quiet();
    cfg.can.protocol = vscreen_plant::config::ProtocolVersion::V0_5;
    cfg.can.encoder_msg_rate_ms = 1;
    cfg.can.encoder_count_msg_rate_ms = 1;
    cfg.sim.q0_rad = 1.2;
    cfg.encoder.start_turns = 1e7;
    let mut h = Harness::new(cfg.clone());
    // Plant time 0: 1e7 turns x 16384 CPR = 163_840_000_000 counts; mod 2^32 that is
    // 163_840_000_000 - 38 x 4_294_967_296 = 631_242_752 (< 2^31: positive as int32).
    // q0 = 1.2 rad is floor(1.2 / 2 pi x 16384) = 3129 counts into the turn.
    let first = h
        .seen
        .iter()
        .find_map(|s| match s.msg {
            Some(Message::EncoderCount(c)) => Some(c),
            _ => None,
        })
        .expect("a count at plant time 0");
    assert_eq!(
        first,
        EncoderCount {
            shadow_count: 631_242_752 + 3129,
            count_in_cpr: 3129,
        }
    );
    h.run_ms(300);
    // One per ms, each right after the estimates of its tick.
    assert_eq!(h.count(CmdId::GetEncoderCount, 0, 300 * MS), 300);
    for w in h.seen.windows(2) {
        if let Some(Message::EncoderCount(_)) = w[1].msg {
            assert!(matches!(w[0].msg, Some(Message::EncoderEstimates(_))));
        }
    }
    // The screen swung: counts moved, the in-turn count tracks the true angle to a count.
    let Some(Message::EncoderCount(last)) = h.last(CmdId::GetEncoderCount) else {
        panic!()
    };
    assert_ne!(last.shadow_count, first.shadow_count);
    let q = h.plant.mechanism().encoder_angle_rad();
    let in_turn = (q / std::f64::consts::TAU * 16384.0)
        .floor()
        .rem_euclid(16384.0);
    assert!(
        (last.count_in_cpr as f64 - in_turn).abs() <= 1.0,
        "{last:?} vs {in_turn}"
    );
    // Both counts move by the same delta (encoder.cpp:762-763): congruent modulo the CPR.
    let moved = last.shadow_delta(&first) as i64;
    assert_eq!(
        (moved - (last.count_in_cpr - first.count_in_cpr) as i64).rem_euclid(16384),
        0,
        "{first:?} {last:?}"
    );
    // Requests: an RTR and a data frame of length 0 (ODriveArduino) are both answered.
    let mut cfg_quiet = cfg.clone();
    cfg_quiet.can.encoder_count_msg_rate_ms = 0;
    let mut h = Harness::new(cfg_quiet);
    h.run_ms(5);
    assert_eq!(h.count(CmdId::GetEncoderCount, 0, 10 * MS), 0);
    h.request(CmdId::GetEncoderCount);
    h.run_ms(1);
    h.send_frame(vscreen_can::Frame::new(vscreen_can::CanId::Standard(0x0A), &[]).unwrap());
    h.run_ms(1);
    assert_eq!(h.count(CmdId::GetEncoderCount, 0, 10 * MS), 2);
    // 0.6.x has no 0x0A: the setting is refused, a request is not answered.
    let mut c6 = cfg.clone();
    c6.can.protocol = vscreen_plant::config::ProtocolVersion::V0_6;
    let e = c6.validate().unwrap_err().to_string();
    assert!(e.contains("can.encoder_count_msg_rate_ms"), "{e}");
    c6.can.encoder_count_msg_rate_ms = 0;
    let mut h = Harness::new(c6);
    h.request(CmdId::GetEncoderCount);
    h.run_ms(2);
    assert!(h
        .seen
        .iter()
        .all(|s| s.frame.id() != vscreen_can::CanId::Standard(0x0A) || s.frame.is_remote()));
    assert_eq!(h.plant.stats().rx_decode_errors, 1);
}

/// fw-v0.5.6 does nothing with a frame on the heartbeat id (`can_simple.cpp:66-68`:
/// "We don't currently do anything to respond to ODrive heartbeat messages"), RTR or not;
/// it only feeds the watchdog (`:60`). The 0.6 drive answers it (a Get_* like any other).
#[test]
fn protocol_0_5_ignores_a_heartbeat_request_but_it_feeds_the_watchdog() {
    let mut cfg = quiet();
    cfg.can.protocol = vscreen_plant::config::ProtocolVersion::V0_5;
    cfg.can.heartbeat_msg_rate_ms = 0;
    cfg.drive.enable_watchdog = true;
    cfg.drive.watchdog_timeout_s = 0.05;
    let mut h = Harness::new(cfg.clone());
    h.run_ms_with(200, |h| h.request(CmdId::Heartbeat));
    assert_eq!(h.count(CmdId::Heartbeat, 0, 300 * MS), 0);
    assert_eq!(h.plant.stats().rtr_answered, 0);
    assert!(h.plant.drive().errors().is_empty(), "fed by the requests");
    assert_eq!(h.plant.drive().counters().commands, 200);
    cfg.can.protocol = vscreen_plant::config::ProtocolVersion::V0_6;
    let mut h = Harness::new(cfg);
    h.request(CmdId::Heartbeat);
    h.run_ms(1);
    assert_eq!(h.count(CmdId::Heartbeat, 0, 10 * MS), 1);
}
