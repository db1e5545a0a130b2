//! The codec against ODrive's own published definitions, not against `dbc/vscreen.dbc`:
//! hand-written vectors, each from the layout or value it cites.
//!
//! Sources (read-only mirrors; nothing copied, the numbers are restated here):
//! - 0.6.x: ros_odrive `odrive_base/include/can_simple_messages.hpp` (generated from
//!   ODrive's 0.6 DBC: `can_set_signal_raw<T>(buf, signal, start_bit, length, little_endian)`
//!   and `msg_length` per message), `odrive_base/include/odrive_enums.h`, and
//!   `odrive_node/src/odrive_can_node.cpp` (what ODrive's own ROS node sends);
//! - 0.5.x: ODrive `fw-v0.5.6` `Firmware/communication/can/can_simple.hpp` (command ids),
//!   `can_simple.cpp` (layouts) and `Firmware/odrive-interface.yaml` (enums).

use vscreen_can::cansimple::{
    axis_error_v0_5 as e05, axis_error_v0_6 as e06, decode, encode, AxisState, CmdId, DecodeError,
    Message, NodeId, ProcedureResult, ProtocolVersion, RebootAction,
};
use vscreen_can::{CanId, Frame};

const V6: ProtocolVersion = ProtocolVersion::V0_6;
const V5: ProtocolVersion = ProtocolVersion::V0_5;

fn frame(id: u16, data: &[u8]) -> Frame {
    Frame::new(CanId::Standard(id), data).unwrap()
}

fn le_f32(v: f32) -> [u8; 4] {
    v.to_le_bytes()
}

/// (ours, 0.6 cmd_id with its can_simple_messages.hpp line, 0.5.6 enum position).
type IdRow = (CmdId, Option<(u8, u32)>, Option<u8>);

/// Command ids: can_simple_messages.hpp `cmd_id` (0.6.x) and can_simple.hpp's enum
/// (fw-v0.5.6 `can_simple.hpp:10-39`, counted from MSG_CO_NMT_CTRL = 0x000).
#[test]
fn command_ids_match_both_firmware_lines() {
    // (ours, 0.6 cmd_id with its can_simple_messages.hpp line, 0.5.6 enum position)
    let table: [IdRow; 17] = [
        (CmdId::GetVersion, Some((0x000, 47)), None),
        (CmdId::Heartbeat, Some((0x001, 91)), Some(0x01)), // MSG_ODRIVE_HEARTBEAT :11
        (CmdId::Estop, Some((0x002, 123)), Some(0x02)),    // MSG_ODRIVE_ESTOP :12
        (CmdId::GetError, Some((0x003, 155)), Some(0x03)), // MSG_GET_MOTOR_ERROR :13
        (CmdId::SetAxisState, Some((0x007, 221)), Some(0x07)), // MSG_SET_AXIS_REQUESTED_STATE :17
        (CmdId::GetEncoderEstimates, Some((0x009, 254)), Some(0x09)), // :19
        (CmdId::GetEncoderCount, None, Some(0x0A)),        // MSG_GET_ENCODER_COUNT :20; not in 0.6
        (CmdId::SetControllerMode, Some((0x00B, 288)), Some(0x0B)), // MSG_SET_CONTROLLER_MODES :21
        (CmdId::SetInputTorque, Some((0x00E, 391)), Some(0x0E)), // :24
        (CmdId::SetLimits, Some((0x00F, 424)), Some(0x0F)), // :25
        (CmdId::GetIq, Some((0x014, 554)), Some(0x14)),    // :30
        (CmdId::Reboot, Some((0x016, 620)), Some(0x16)),   // MSG_RESET_ODRIVE :32
        (CmdId::GetBusVoltageCurrent, Some((0x017, 653)), Some(0x17)), // :33
        (CmdId::ClearErrors, Some((0x018, 685)), Some(0x18)), // :34
        (CmdId::SetVelGains, Some((0x01B, 780)), Some(0x1B)), // MSG_SET_VEL_GAINS :37
        (CmdId::GetTorques, Some((0x01C, 814)), None),
        (CmdId::EnterDfuMode, Some((0x01F, 878)), None),
    ];
    assert_eq!(
        table.len(),
        CmdId::ALL.len(),
        "every command is cross-checked"
    );
    for (cmd, v6, v5) in table {
        for (id, version) in [(v6.map(|(id, _)| id), V6), (v5, V5)] {
            assert_eq!(
                cmd.exists_in(version),
                id.is_some(),
                "{cmd:?} in {version:?}"
            );
            if let Some(id) = id {
                assert_eq!(cmd.raw(), id, "{cmd:?} ({version:?})");
            }
        }
    }
}

/// Layouts of 0.6.x, from can_simple_messages.hpp's encode_buf (start bit, length).
#[test]
fn layouts_match_the_generated_0_6_definitions() {
    // Heartbeat :78-81: Axis_Error u32 @0, Axis_State u8 @32, Procedure_Result u8 @40,
    // Trajectory_Done_Flag 1 bit @48.
    let f = frame(0x001, &[0x00, 0x00, 0x00, 0x01, 8, 14, 1, 0]);
    let Ok((_, Message::Heartbeat(h))) = decode(&f, V6) else {
        panic!("{:?}", decode(&f, V6))
    };
    assert_eq!(h.axis_error, e06::WATCHDOG_TIMER_EXPIRED);
    assert_eq!(h.axis_state, AxisState::ClosedLoopControl);
    assert_eq!(
        ProcedureResult::try_from(h.procedure_result),
        Ok(ProcedureResult::NotCalibrated)
    );
    assert!(h.trajectory_done);
    // Get_Error :146-147: Active_Errors u32 @0, Disarm_Reason u32 @32.
    let f = frame(0x003, &[0x00, 0x80, 0, 0, 0x00, 0x10, 0, 0]);
    assert_eq!(
        decode(&f, V6).unwrap().1,
        Message::Error {
            active_errors: e06::VELOCITY_LIMIT_VIOLATION,
            disarm_reason: e06::CURRENT_LIMIT_VIOLATION,
        }
    );
    // Get_Encoder_Estimates :245-246: float @0, float @32.
    let mut d = [0u8; 8];
    d[..4].copy_from_slice(&le_f32(-2.5));
    d[4..].copy_from_slice(&le_f32(12.0));
    let Message::EncoderEstimates(e) = decode(&frame(0x009, &d), V6).unwrap().1 else {
        panic!()
    };
    assert_eq!((e.pos_turns, e.vel_turns_s), (-2.5, 12.0));
    // Set_Controller_Mode :279-280: u32 @0, u32 @32 (TORQUE_CONTROL 1, PASSTHROUGH 1:
    // odrive_enums.h CONTROL_MODE_*, INPUT_MODE_*).
    let f = encode(
        NodeId::ZERO,
        &Message::SetControllerMode {
            control_mode: vscreen_can::cansimple::ControlMode::TorqueControl,
            input_mode: vscreen_can::cansimple::InputMode::Passthrough,
        },
    );
    assert_eq!(f.data(), &[1, 0, 0, 0, 1, 0, 0, 0]);
    // Set_Limits :415-416: Velocity_Limit float @0, Current_Limit float @32.
    let f = encode(
        NodeId::ZERO,
        &Message::SetLimits(vscreen_can::cansimple::Limits {
            vel_limit_turns_s: 10.0,
            current_limit_a: 4.0,
        }),
    );
    assert_eq!(&f.data()[..4], &le_f32(10.0));
    assert_eq!(&f.data()[4..], &le_f32(4.0));
    // Set_Vel_Gains :771-772, msg_length 8 (:781).
    let f = encode(
        NodeId::ZERO,
        &Message::SetVelGains {
            vel_gain_nm_per_turn_s: 0.25,
            vel_integrator_gain_nm_per_turn: 0.5,
        },
    );
    assert_eq!(f.id(), CanId::Standard(0x01B));
    assert_eq!(f.data(), &[0, 0, 0x80, 0x3E, 0, 0, 0, 0x3F]);
    // Reboot :613, msg_length 1 (:621); Clear_Errors Identify u8 @0, msg_length 1 (:686).
    assert_eq!(
        encode(
            NodeId::ZERO,
            &Message::Reboot(RebootAction::SaveConfiguration)
        )
        .data(),
        &[1]
    );
    assert_eq!(
        encode(NodeId::ZERO, &Message::ClearErrors { identify: true }).data(),
        &[1]
    );
    // Estop and Enter_DFU_Mode carry nothing (msg_length 0: :124, :879).
    assert!(encode(NodeId::ZERO, &Message::Estop).data().is_empty());
    assert_eq!(
        decode(&frame(0x01F, &[]), V6).unwrap().1,
        Message::EnterDfuMode
    );
    assert!(matches!(
        decode(&frame(0x01F, &[]), V5),
        Err(DecodeError::NotInVersion { .. })
    ));
}

/// Set_Axis_State and Set_Input_Torque: the generated definitions give msg_length 8
/// (can_simple_messages.hpp:222, :392), ODrive's ROS node sends 4 bytes
/// (odrive_can_node.cpp:247-249, :283-286), and fw-v0.5.6 reads 32 bits at bit 0 whatever
/// the length (can_simple.cpp:227, :287). Both decode; vscreen sends 4 (the signal's bytes,
/// as the ROS node does: 32 bit less per 1 kHz torque command, 3.2 % of a 1 Mbit/s bus).
#[test]
fn set_axis_state_and_set_input_torque_decode_at_4_and_8_bytes_and_go_out_at_4() {
    for version in [V6, V5] {
        for len in [4usize, 8] {
            let mut d = [0u8; 8];
            d[0] = 8;
            assert_eq!(
                decode(&frame(0x007, &d[..len]), version).unwrap().1,
                Message::SetAxisState(AxisState::ClosedLoopControl),
                "{version:?} len {len}"
            );
            let mut t = [0u8; 8];
            t[..4].copy_from_slice(&le_f32(0.125));
            assert_eq!(
                decode(&frame(0x00E, &t[..len]), version).unwrap().1,
                Message::SetInputTorque { torque_nm: 0.125 },
                "{version:?} len {len}"
            );
        }
    }
    let sent = encode(NodeId::ZERO, &Message::set_input_torque(0.125));
    assert_eq!(sent.dlc(), 4);
    let sent = encode(NodeId::ZERO, &Message::SetAxisState(AxisState::Idle));
    assert_eq!(sent.data(), &[1, 0, 0, 0]);
}

/// Enum values: odrive_enums.h (0.6) and odrive-interface.yaml (0.5.6).
#[test]
fn enum_values_match_the_published_tables() {
    // AXIS_STATE_* odrive_enums.h:44-57; fw-v0.5.6 odrive-interface.yaml:1523-1546: both
    // skip 5 (ENCODER_INDEX_SEARCH carries `value: 6`).
    let states: [(u8, AxisState); 14] = [
        (0, AxisState::Undefined),
        (1, AxisState::Idle),
        (2, AxisState::StartupSequence),
        (3, AxisState::FullCalibrationSequence),
        (4, AxisState::MotorCalibration),
        (6, AxisState::EncoderIndexSearch),
        (7, AxisState::EncoderOffsetCalibration),
        (8, AxisState::ClosedLoopControl),
        (9, AxisState::LockinSpin),
        (10, AxisState::EncoderDirFind),
        (11, AxisState::Homing),
        (12, AxisState::EncoderHallPolarityCalibration),
        (13, AxisState::EncoderHallPhaseCalibration),
        (14, AxisState::AnticoggingCalibration),
    ];
    for (v, s) in states {
        assert_eq!(AxisState::try_from(v), Ok(s));
    }
    assert!(AxisState::try_from(5).is_err());
    // A heartbeat or a request with state 5 is an error naming the signal and the value.
    let hb = frame(0x001, &[0, 0, 0, 0, 5, 0, 0, 0]);
    for version in [V6, V5] {
        let e = decode(&hb, version).unwrap_err();
        assert_eq!(
            e,
            DecodeError::InvalidEnum {
                cmd: CmdId::Heartbeat,
                signal: "Axis_State",
                value: 5
            }
        );
        assert!(
            e.to_string().contains("Axis_State has undefined value 5"),
            "{e}"
        );
    }
    // PROCEDURE_RESULT_* odrive_enums.h:117-132: 0..=15, all defined.
    for v in 0..=15u8 {
        assert_eq!(u8::from(ProcedureResult::try_from(v).unwrap()), v);
    }
    assert!(ProcedureResult::try_from(16).is_err());
    assert_eq!(
        ProcedureResult::try_from(14),
        Ok(ProcedureResult::NotCalibrated)
    );
    assert_eq!(ProcedureResult::try_from(11), Ok(ProcedureResult::Timeout));
    // Reboot actions 0..=2 (Reboot_msg_t Action, one byte); DFU is its own 0x1F.
    for v in 0..=2u8 {
        assert_eq!(u8::from(RebootAction::try_from(v).unwrap()), v);
    }
    assert!(matches!(
        decode(&frame(0x016, &[3]), V6),
        Err(DecodeError::InvalidEnum {
            signal: "Action",
            value: 3,
            ..
        })
    ));
    // 0.5.x ignores the payload (can_simple.cpp:136-137 resets at once): any byte reboots.
    assert_eq!(
        decode(&frame(0x016, &[]), V5).unwrap().1,
        Message::Reboot(RebootAction::Reboot)
    );
    // ODRIVE_ERROR_* odrive_enums.h:90-112 against the 0.6 table.
    for (bit, name) in [
        (0x1, "INITIALIZING"),
        (0x8, "MISSING_ESTIMATE"),
        (0x1000, "CURRENT_LIMIT_VIOLATION"),
        (0x8000, "VELOCITY_LIMIT_VIOLATION"),
        (0x0100_0000, "WATCHDOG_TIMER_EXPIRED"),
        (0x0200_0000, "ESTOP_REQUESTED"),
        (0x4000_0000, "CALIBRATION_ERROR"),
    ] {
        assert!(e06::TABLE.contains(&(bit, name)), "{name}");
    }
    // fw-v0.5.6 Axis.Error: WATCHDOG_TIMER_EXPIRED 0x800, INVALID_STATE 0x1, MOTOR_FAILED 0x40.
    assert_eq!(e05::WATCHDOG_TIMER_EXPIRED.bits(), 0x800);
    assert_eq!(e05::INVALID_STATE.bits(), 0x1);
    assert_eq!(e05::MOTOR_FAILED.bits(), 0x40);
}

/// RTR requests with DLC 0, as ODriveArduino sends them, and data frames of length 0,
/// which fw-v0.5.6 answers too (`if (msg.rtr || msg.len == 0)`, can_simple.cpp:73-141).
#[test]
fn requests_with_dlc_0_are_requests() {
    for (cmd, version) in [
        (CmdId::GetEncoderEstimates, V6),
        (CmdId::GetEncoderEstimates, V5),
        (CmdId::GetEncoderCount, V5),
        (CmdId::GetIq, V5),
        (CmdId::GetBusVoltageCurrent, V6),
        (CmdId::GetError, V5),
    ] {
        let id = cmd.raw() as u16;
        for f in [
            Frame::remote(CanId::Standard(id), 0).unwrap(),
            frame(id, &[]),
        ] {
            assert_eq!(
                decode(&f, version).unwrap().1,
                Message::Request(cmd),
                "{cmd:?} {version:?} {f:?}"
            );
        }
    }
}

/// 0.5.x heartbeat layout (can_simple.cpp:448-464): axis error u32 @0, state u8 @32, motor
/// flag byte @40, encoder flag byte @48, controller flag bit @56 and trajectory done @63.
#[test]
fn heartbeat_0_5_layout_matches_send_heartbeat() {
    let f = frame(0x001, &[0x00, 0x08, 0, 0, 1, 1, 1, 0x81]);
    let Message::HeartbeatV05(h) = decode(&f, V5).unwrap().1 else {
        panic!()
    };
    assert_eq!(h.axis_error, e05::WATCHDOG_TIMER_EXPIRED);
    assert_eq!(h.axis_state, AxisState::Idle);
    assert!(h.motor_error_flag && h.encoder_error_flag && h.controller_error_flag);
    assert!(h.trajectory_done);
}
