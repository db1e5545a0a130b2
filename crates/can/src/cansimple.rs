//! ODrive's *CANSimple* protocol: typed messages, encode and decode. No I/O, no allocation.
//!
//! # CANSimple for a newcomer
//!
//! An ODrive axis is one node on a classic CAN bus. Every frame it sends or accepts has an
//! 11-bit identifier split in two:
//!
//! ```text
//!   bit 10 .. 5      bit 4 .. 0
//! [ node_id (6) ] [ cmd_id (5) ]      can_id = node_id << 5 | cmd_id
//! ```
//!
//! so node ids run 0..=63 (0x3F is conventionally "broadcast") and each node owns 32
//! identifiers. The same identifier is used in both directions: the master *sends*
//! `Set_Input_Torque` (0x0E) to a node, the node *sends* `Heartbeat` (0x01) and the
//! `Get_*` replies. A `Get_*` value is asked for with a **remote frame** (RTR bit set, no data)
//! on that identifier, and the node answers with a data frame on the same identifier;
//! many of them are also sent cyclically (`<axis>.config.can.*_msg_rate_ms`).
//!
//! Payloads are little-endian. Physical quantities are IEEE-754 `f32` in the drive's units:
//! **turns** (of the motor shaft), **turns/s**, **N·m** (motor torque), A, V. vscreen works in
//! SI inside, so this module offers `*_rad` helpers ([`rad_to_turns`], [`turns_to_rad`],
//! [`EncoderEstimates::pos_rad`], …) at the API edge; the wire stays exactly as ODrive has it.
//!
//! Worked example from the ODrive CAN protocol page: axis (node) id 0x01 with command 0x0C
//! gives `0x01 << 5 | 0x0C = 0x2C` (tested below).
//!
//! # Firmware versions
//!
//! The default is firmware **0.6.x** (ODrive S1, Pro, Micro). The older v3.x boards run
//! **0.5.x**, which differs in three places this codec knows about, selected with
//! [`ProtocolVersion`]:
//! - the heartbeat: 0.6.x has `Axis_Error u32 | Axis_State u8 | Procedure_Result u8 |
//!   Trajectory_Done_Flag bit 48`; 0.5.x has `Axis_Error u32 | Axis_State u8 |
//!   Motor_Error_Flag byte 5 | Encoder_Error_Flag byte 6 | Controller_Error_Flag byte 7 bit 0 |
//!   Trajectory_Done_Flag bit 63` (see ODrive's `can_simple.cpp`, `send_heartbeat`);
//! - the axis error bits ([`axis_error_v0_6`] and [`axis_error_v0_5`] are different tables);
//! - command 0x03 is `Get_Error` (active errors + disarm reason) in 0.6.x but
//!   `Get_Motor_Error` (a `u64`) in 0.5.x; `Get_Version` (0x00) and `Get_Torques` (0x1C) do not
//!   exist in 0.5.x.
//!
//! # Decoding is total
//!
//! [`decode`] maps every possible [`Frame`] to a message or a typed [`DecodeError`]: extended
//! identifier, unknown command, command not in this firmware version, RTR on a command that
//! cannot be requested, data shorter than the signals, a non-finite float, an enum value the
//! firmware does not define. A data field *longer* than the signals (up to 8 bytes) is
//! accepted, because DBC-driven tools (cantools, SavvyCAN) pad every message to its DBC length
//! and the firmware reads only the bytes it needs.
//!
//! Sources: ODrive docs "CAN Protocol" (docs.odriverobotics.com/v/latest/can-protocol.html),
//! ODrive's published `odrive-cansimple` DBC files (0.5.6 and 0.6.x), and the open 0.5.x
//! firmware's `Firmware/communication/can/can_simple.cpp`.

use crate::frame::{CanId, Frame};
use core::f64::consts::TAU;
use num_enum::{IntoPrimitive, TryFromPrimitive};
use thiserror::Error;

/// Which ODrive firmware generation the node runs (selects heartbeat layout and error bits).
///
/// In configuration files (feature `serde`): `"0.6"` or `"0.5"`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub enum ProtocolVersion {
    /// Firmware 0.5.x (ODrive v3.x boards).
    #[cfg_attr(feature = "serde", serde(rename = "0.5"))]
    V0_5,
    /// Firmware 0.6.x (ODrive S1, Pro, Micro). The default.
    #[default]
    #[cfg_attr(feature = "serde", serde(rename = "0.6"))]
    V0_6,
}

impl ProtocolVersion {
    /// Every dialect the codec speaks, newest first.
    pub const ALL: [ProtocolVersion; 2] = [ProtocolVersion::V0_6, ProtocolVersion::V0_5];

    /// The dialect as a person names it (`vscreen --version`, `vscreen-plant --version`).
    pub const fn describe(self) -> &'static str {
        match self {
            ProtocolVersion::V0_6 => "0.6 (ODrive firmware 0.6.x: S1, Pro, Micro) [default]",
            ProtocolVersion::V0_5 => "0.5 (ODrive firmware 0.5.x: v3.x boards)",
        }
    }
}

/// Largest CANSimple node id (6 bits).
pub const MAX_NODE_ID: u8 = 0x3F;
/// Number of bits of the command id in the 11-bit identifier.
pub const CMD_ID_BITS: u32 = 5;

/// A node id that was out of range.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Error)]
#[error("CANSimple node id {0} out of range 0..=63")]
pub struct NodeIdError(pub u8);

/// A validated CANSimple node id, 0..=63.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Default)]
pub struct NodeId(u8);

impl NodeId {
    /// Node 0, the factory default of an ODrive axis.
    pub const ZERO: NodeId = NodeId(0);

    /// Validate `id` (0..=63).
    pub const fn new(id: u8) -> Result<NodeId, NodeIdError> {
        if id > MAX_NODE_ID {
            Err(NodeIdError(id))
        } else {
            Ok(NodeId(id))
        }
    }
    /// The raw id.
    pub const fn get(self) -> u8 {
        self.0
    }
}

impl TryFrom<u8> for NodeId {
    type Error = NodeIdError;
    fn try_from(v: u8) -> Result<NodeId, NodeIdError> {
        NodeId::new(v)
    }
}

/// The CANSimple commands this codec speaks (the subset a torque master and a drive need).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, TryFromPrimitive, IntoPrimitive)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[repr(u8)]
pub enum CmdId {
    /// 0x00 Get_Version (0.6.x; node → master, RTR-requested).
    GetVersion = 0x00,
    /// 0x01 Heartbeat (node → master, cyclic, default 100 ms).
    Heartbeat = 0x01,
    /// 0x02 Estop (master → node, no data).
    Estop = 0x02,
    /// 0x03 Get_Error (0.6.x) / Get_Motor_Error (0.5.x) (node → master).
    GetError = 0x03,
    /// 0x07 Set_Axis_State (master → node).
    SetAxisState = 0x07,
    /// 0x09 Get_Encoder_Estimates (node → master, cyclic, default 10 ms).
    GetEncoderEstimates = 0x09,
    /// 0x0A Get_Encoder_Count (0.5.x only; node → master, RTR-requested or cyclic at
    /// `axis.config.can.encoder_count_rate_ms`, default 0 = off: fw-v0.5.6 `can_simple.cpp:97-99`,
    /// `:416`, `axis.hpp:63`). 0.6.x has no 0x0A (ros_odrive `can_simple_messages.hpp`: the
    /// command ids jump from 0x009 to 0x00B).
    GetEncoderCount = 0x0A,
    /// 0x0B Set_Controller_Mode (master → node).
    SetControllerMode = 0x0B,
    /// 0x0E Set_Input_Torque (master → node).
    SetInputTorque = 0x0E,
    /// 0x0F Set_Limits (master → node).
    SetLimits = 0x0F,
    /// 0x14 Get_Iq (node → master).
    GetIq = 0x14,
    /// 0x16 Reboot (master → node).
    Reboot = 0x16,
    /// 0x17 Get_Bus_Voltage_Current (node → master).
    GetBusVoltageCurrent = 0x17,
    /// 0x18 Clear_Errors (master → node).
    ClearErrors = 0x18,
    /// 0x1B Set_Vel_Gains (master → node): `vel_gain` f32 N·m/(turn/s) at byte 0,
    /// `vel_integrator_gain` f32 N·m/turn at byte 4 (fw-v0.5.6 `can_simple.cpp:327-330`;
    /// ros_odrive `can_simple_messages.hpp` `Set_Vel_Gains_msg_t`, cmd 0x01B). In torque
    /// control the drive uses `vel_gain` only in its speed clamp (`controller.cpp:137-141`).
    SetVelGains = 0x1B,
    /// 0x1C Get_Torques (0.6.x; node → master).
    GetTorques = 0x1C,
    /// 0x1F Enter_DFU_Mode (0.6.x; master → node, no data; ros_odrive
    /// `can_simple_messages.hpp` `Enter_DFU_Mode_msg_t`, cmd 0x01F).
    EnterDfuMode = 0x1F,
}

impl CmdId {
    /// Every command this codec knows, in id order.
    pub const ALL: [CmdId; 17] = [
        CmdId::GetVersion,
        CmdId::Heartbeat,
        CmdId::Estop,
        CmdId::GetError,
        CmdId::SetAxisState,
        CmdId::GetEncoderEstimates,
        CmdId::GetEncoderCount,
        CmdId::SetControllerMode,
        CmdId::SetInputTorque,
        CmdId::SetLimits,
        CmdId::GetIq,
        CmdId::Reboot,
        CmdId::GetBusVoltageCurrent,
        CmdId::ClearErrors,
        CmdId::SetVelGains,
        CmdId::GetTorques,
        CmdId::EnterDfuMode,
    ];

    /// The raw 5-bit id.
    pub const fn raw(self) -> u8 {
        self as u8
    }

    /// True for the node → master values a master may ask for with an RTR frame.
    pub const fn is_requestable(self) -> bool {
        matches!(
            self,
            CmdId::GetVersion
                | CmdId::Heartbeat
                | CmdId::GetError
                | CmdId::GetEncoderEstimates
                | CmdId::GetEncoderCount
                | CmdId::GetIq
                | CmdId::GetBusVoltageCurrent
                | CmdId::GetTorques
        )
    }

    /// True if the command exists in firmware `version`.
    pub const fn exists_in(self, version: ProtocolVersion) -> bool {
        match version {
            ProtocolVersion::V0_6 => !matches!(self, CmdId::GetEncoderCount),
            ProtocolVersion::V0_5 => !matches!(
                self,
                CmdId::GetVersion | CmdId::GetTorques | CmdId::EnterDfuMode
            ),
        }
    }

    /// Length in bytes of the data frame this command carries (what [`encode`] emits, and
    /// the DBC length). For a requestable command it is also the DLC of the RTR request.
    ///
    /// Set_Axis_State and Set_Input_Torque go out with 4 bytes, the signal's own, as ODrive's
    /// ROS node sends them (ros_odrive `odrive_can_node.cpp:247-249`, `:283-286`); ODrive's
    /// 0.6 DBC gives them length 8 (`can_simple_messages.hpp:222`, `:392`) and the firmware
    /// reads the first 32 bits whatever the length (fw-v0.5.6 `can_simple.cpp:227`, `:287`).
    /// [`decode`] accepts both. 4 bytes are 32 bits less per 1 kHz torque command (3.2 % of a
    /// 1 Mbit/s bus).
    pub const fn payload_len(self) -> u8 {
        match self {
            CmdId::Estop | CmdId::EnterDfuMode => 0,
            CmdId::Reboot | CmdId::ClearErrors => 1,
            CmdId::SetAxisState | CmdId::SetInputTorque => 4,
            _ => 8,
        }
    }

    /// The ODrive name of the command, as in the DBC (`Set_Input_Torque`, …).
    pub const fn name(self) -> &'static str {
        match self {
            CmdId::GetVersion => "Get_Version",
            CmdId::Heartbeat => "Heartbeat",
            CmdId::Estop => "Estop",
            CmdId::GetError => "Get_Error",
            CmdId::SetAxisState => "Set_Axis_State",
            CmdId::GetEncoderEstimates => "Get_Encoder_Estimates",
            CmdId::GetEncoderCount => "Get_Encoder_Count",
            CmdId::SetControllerMode => "Set_Controller_Mode",
            CmdId::SetInputTorque => "Set_Input_Torque",
            CmdId::SetLimits => "Set_Limits",
            CmdId::GetIq => "Get_Iq",
            CmdId::Reboot => "Reboot",
            CmdId::GetBusVoltageCurrent => "Get_Bus_Voltage_Current",
            CmdId::ClearErrors => "Clear_Errors",
            CmdId::SetVelGains => "Set_Vel_Gains",
            CmdId::GetTorques => "Get_Torques",
            CmdId::EnterDfuMode => "Enter_DFU_Mode",
        }
    }
}

/// The 11-bit identifier `node << 5 | cmd`.
pub const fn arbitration_id(node: NodeId, cmd: CmdId) -> u16 {
    ((node.0 as u16) << CMD_ID_BITS) | cmd as u16
}

/// Split an 11-bit identifier into (node id, raw 5-bit command id). Bits above 10 are ignored.
pub const fn split_id(id: u16) -> (NodeId, u8) {
    (
        NodeId(((id >> CMD_ID_BITS) & 0x3F) as u8),
        (id & 0x1F) as u8,
    )
}

/// ODrive axis states (`AxisState` enum, identical numbering in 0.5.x and 0.6.x). Value 5
/// is defined by neither: fw-v0.5.6 `odrive-interface.yaml:1535-1546` (MOTOR_CALIBRATION,
/// then ENCODER_INDEX_SEARCH with `value: 6`) and ros_odrive `odrive_enums.h:48-49` skip
/// it (it was SENSORLESS_CONTROL in older firmware): a 5 on the wire decodes as
/// [`DecodeError::InvalidEnum`] naming the signal and the value.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, TryFromPrimitive, IntoPrimitive)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[repr(u8)]
pub enum AxisState {
    /// 0: undefined (only meaningful as "no request").
    Undefined = 0,
    /// 1: idle, power stage off (the motor coasts).
    Idle = 1,
    /// 2: run the configured startup sequence.
    StartupSequence = 2,
    /// 3: motor calibration then encoder offset calibration.
    FullCalibrationSequence = 3,
    /// 4: measure phase resistance and inductance.
    MotorCalibration = 4,
    /// 6: search the encoder index pulse.
    EncoderIndexSearch = 6,
    /// 7: encoder offset calibration.
    EncoderOffsetCalibration = 7,
    /// 8: closed-loop control (the state in which torque commands act).
    ClosedLoopControl = 8,
    /// 9: lock-in spin.
    LockinSpin = 9,
    /// 10: find the encoder direction.
    EncoderDirFind = 10,
    /// 11: homing.
    Homing = 11,
    /// 12: hall polarity calibration.
    EncoderHallPolarityCalibration = 12,
    /// 13: hall phase calibration.
    EncoderHallPhaseCalibration = 13,
    /// 14: anticogging calibration (0.6.x).
    AnticoggingCalibration = 14,
}

/// ODrive controller modes (`ControlMode`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, TryFromPrimitive, IntoPrimitive)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[repr(u8)]
pub enum ControlMode {
    /// 0: voltage control.
    VoltageControl = 0,
    /// 1: torque control (vscreen's mode: the controller computes torque).
    TorqueControl = 1,
    /// 2: velocity control.
    VelocityControl = 2,
    /// 3: position control.
    PositionControl = 3,
}

/// ODrive input modes (`InputMode`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, TryFromPrimitive, IntoPrimitive)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[repr(u8)]
pub enum InputMode {
    /// 0: inactive.
    Inactive = 0,
    /// 1: passthrough (the input goes straight to the setpoint; vscreen uses this).
    Passthrough = 1,
    /// 2: velocity ramp.
    VelRamp = 2,
    /// 3: position filter.
    PosFilter = 3,
    /// 4: mix channels.
    MixChannels = 4,
    /// 5: trapezoidal trajectory.
    TrapTraj = 5,
    /// 6: torque ramp.
    TorqueRamp = 6,
    /// 7: mirror another axis.
    Mirror = 7,
    /// 8: tuning.
    Tuning = 8,
}

/// `Reboot` action byte (0.6.x: ros_odrive `can_simple_messages.hpp` `Reboot_msg_t`, one
/// byte; 0 reboot, 1 save configuration, 2 erase configuration as ODrive's 0.6 DBC names
/// them). 0.5.x ignores the payload and always resets (fw-v0.5.6 `can_simple.cpp:136-137`,
/// `NVIC_SystemReset()`). DFU is not a reboot action: 0.6.x has its own message,
/// [`CmdId::EnterDfuMode`] (0x1F).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, TryFromPrimitive, IntoPrimitive)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[repr(u8)]
pub enum RebootAction {
    /// 0: reboot.
    Reboot = 0,
    /// 1: save configuration (and reboot).
    SaveConfiguration = 1,
    /// 2: erase configuration (and reboot).
    EraseConfiguration = 2,
}

/// Result of the last procedure, heartbeat byte 5 (0.6.x `ProcedureResult`, values 0..=15 as
/// ros_odrive `odrive_enums.h:117-132` numbers them). The heartbeat
/// keeps the byte raw ([`Heartbeat::procedure_result`]) so that a result this list does not
/// name still decodes; `ProcedureResult::try_from(byte)` names it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, TryFromPrimitive, IntoPrimitive)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[repr(u8)]
pub enum ProcedureResult {
    /// 0: the last requested state was reached / the procedure finished.
    Success = 0,
    /// 1: a procedure is running.
    Busy = 1,
    /// 2: the procedure was cancelled.
    Cancelled = 2,
    /// 3: the axis was disarmed (an error, or closed loop refused because of one).
    Disarmed = 3,
    /// 4: no response (e.g. from the encoder during calibration).
    NoResponse = 4,
    /// 5: the pole pairs and the encoder's CPR do not match.
    PolePairCprMismatch = 5,
    /// 6: measured phase resistance out of range.
    PhaseResistanceOutOfRange = 6,
    /// 7: measured phase inductance out of range.
    PhaseInductanceOutOfRange = 7,
    /// 8: unbalanced phases.
    UnbalancedPhases = 8,
    /// 9: invalid motor type.
    InvalidMotorType = 9,
    /// 10: illegal hall state.
    IllegalHallState = 10,
    /// 11: the procedure timed out.
    Timeout = 11,
    /// 12: homing requested without an endstop.
    HomingWithoutEndstop = 12,
    /// 13: the requested state is not available.
    InvalidState = 13,
    /// 14: not calibrated (the state needs a calibration first).
    NotCalibrated = 14,
    /// 15: the calibration did not converge.
    NotConverging = 15,
}

/// An enumerated signal's value as a variant, if the firmware defines it. Set_Axis_State and
/// Set_Controller_Mode carry their enums in 32-bit fields; every ODrive enum fits a byte.
pub fn wire_enum<E: TryFromPrimitive<Primitive = u8>>(v: u32) -> Option<E> {
    u8::try_from(v)
        .ok()
        .and_then(|b| E::try_from_primitive(b).ok())
}

/// Axis error bit set as sent in the heartbeat and `Get_Error`. The meaning of each bit depends
/// on the firmware: see [`axis_error_v0_6`] and [`axis_error_v0_5`], and [`AxisError::names`].
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash)]
pub struct AxisError(pub u32);

impl AxisError {
    /// No error.
    pub const NONE: AxisError = AxisError(0);
    /// The raw bits.
    pub const fn bits(self) -> u32 {
        self.0
    }
    /// True if no bit is set.
    pub const fn is_empty(self) -> bool {
        self.0 == 0
    }
    /// True if every bit of `flag` is set.
    pub const fn contains(self, flag: AxisError) -> bool {
        flag.0 != 0 && self.0 & flag.0 == flag.0
    }
    /// Names of the set bits for `version` (unknown bits are reported as `"UNKNOWN"`).
    /// No allocation: iterate.
    pub fn names(self, version: ProtocolVersion) -> impl Iterator<Item = &'static str> {
        let table: &'static [(u32, &'static str)] = match version {
            ProtocolVersion::V0_6 => axis_error_v0_6::TABLE,
            ProtocolVersion::V0_5 => axis_error_v0_5::TABLE,
        };
        (0..32u32)
            .filter(move |b| self.0 & (1 << b) != 0)
            .map(move |b| {
                table
                    .iter()
                    .find(|(v, _)| *v == 1 << b)
                    .map_or("UNKNOWN", |(_, n)| *n)
            })
    }
}

impl core::ops::BitOr for AxisError {
    type Output = AxisError;
    fn bitor(self, rhs: AxisError) -> AxisError {
        AxisError(self.0 | rhs.0)
    }
}

/// Axis error bits of firmware 0.6.x (`ODriveError`), from ODrive's 0.6 DBC value table.
pub mod axis_error_v0_6 {
    use super::AxisError;
    /// 0x1: the axis is still initializing.
    pub const INITIALIZING: AxisError = AxisError(0x1);
    /// 0x2: unexpected system-level error.
    pub const SYSTEM_LEVEL: AxisError = AxisError(0x2);
    /// 0x4: a control-loop timing deadline was missed.
    pub const TIMING_ERROR: AxisError = AxisError(0x4);
    /// 0x8: a required estimate (position/velocity) is missing.
    pub const MISSING_ESTIMATE: AxisError = AxisError(0x8);
    /// 0x10: invalid configuration.
    pub const BAD_CONFIG: AxisError = AxisError(0x10);
    /// 0x20: gate driver fault.
    pub const DRV_FAULT: AxisError = AxisError(0x20);
    /// 0x40: no input received (e.g. the watchdog of the input source).
    pub const MISSING_INPUT: AxisError = AxisError(0x40);
    /// 0x100: DC bus over-voltage.
    pub const DC_BUS_OVER_VOLTAGE: AxisError = AxisError(0x100);
    /// 0x200: DC bus under-voltage.
    pub const DC_BUS_UNDER_VOLTAGE: AxisError = AxisError(0x200);
    /// 0x400: DC bus over-current.
    pub const DC_BUS_OVER_CURRENT: AxisError = AxisError(0x400);
    /// 0x800: DC bus over-regen current.
    pub const DC_BUS_OVER_REGEN_CURRENT: AxisError = AxisError(0x800);
    /// 0x1000: motor current above the limit.
    pub const CURRENT_LIMIT_VIOLATION: AxisError = AxisError(0x1000);
    /// 0x2000: motor over-temperature.
    pub const MOTOR_OVER_TEMP: AxisError = AxisError(0x2000);
    /// 0x4000: inverter over-temperature.
    pub const INVERTER_OVER_TEMP: AxisError = AxisError(0x4000);
    /// 0x8000: velocity above the limit.
    pub const VELOCITY_LIMIT_VIOLATION: AxisError = AxisError(0x8000);
    /// 0x1_0000: position outside the limits.
    pub const POSITION_LIMIT_VIOLATION: AxisError = AxisError(0x1_0000);
    /// 0x100_0000: the axis watchdog expired (no command in time).
    pub const WATCHDOG_TIMER_EXPIRED: AxisError = AxisError(0x100_0000);
    /// 0x200_0000: an Estop was requested.
    pub const ESTOP_REQUESTED: AxisError = AxisError(0x200_0000);
    /// 0x400_0000: spinout detected (electrical vs mechanical power mismatch).
    pub const SPINOUT_DETECTED: AxisError = AxisError(0x400_0000);
    /// 0x800_0000: the brake resistor was disarmed.
    pub const BRAKE_RESISTOR_DISARMED: AxisError = AxisError(0x800_0000);
    /// 0x1000_0000: thermistor disconnected.
    pub const THERMISTOR_DISCONNECTED: AxisError = AxisError(0x1000_0000);
    /// 0x4000_0000: a calibration failed.
    pub const CALIBRATION_ERROR: AxisError = AxisError(0x4000_0000);

    /// (bit, name) for every defined bit.
    pub const TABLE: &[(u32, &str)] = &[
        (0x1, "INITIALIZING"),
        (0x2, "SYSTEM_LEVEL"),
        (0x4, "TIMING_ERROR"),
        (0x8, "MISSING_ESTIMATE"),
        (0x10, "BAD_CONFIG"),
        (0x20, "DRV_FAULT"),
        (0x40, "MISSING_INPUT"),
        (0x100, "DC_BUS_OVER_VOLTAGE"),
        (0x200, "DC_BUS_UNDER_VOLTAGE"),
        (0x400, "DC_BUS_OVER_CURRENT"),
        (0x800, "DC_BUS_OVER_REGEN_CURRENT"),
        (0x1000, "CURRENT_LIMIT_VIOLATION"),
        (0x2000, "MOTOR_OVER_TEMP"),
        (0x4000, "INVERTER_OVER_TEMP"),
        (0x8000, "VELOCITY_LIMIT_VIOLATION"),
        (0x1_0000, "POSITION_LIMIT_VIOLATION"),
        (0x100_0000, "WATCHDOG_TIMER_EXPIRED"),
        (0x200_0000, "ESTOP_REQUESTED"),
        (0x400_0000, "SPINOUT_DETECTED"),
        (0x800_0000, "BRAKE_RESISTOR_DISARMED"),
        (0x1000_0000, "THERMISTOR_DISCONNECTED"),
        (0x4000_0000, "CALIBRATION_ERROR"),
    ];
}

/// Axis error bits of firmware 0.5.x (`AxisError`), from ODrive's 0.5.6 DBC value table.
pub mod axis_error_v0_5 {
    use super::AxisError;
    /// 0x1: a requested state was invalid.
    pub const INVALID_STATE: AxisError = AxisError(0x1);
    /// 0x40: the motor reported an error (see Get_Motor_Error).
    pub const MOTOR_FAILED: AxisError = AxisError(0x40);
    /// 0x80: the sensorless estimator failed.
    pub const SENSORLESS_ESTIMATOR_FAILED: AxisError = AxisError(0x80);
    /// 0x100: the encoder reported an error.
    pub const ENCODER_FAILED: AxisError = AxisError(0x100);
    /// 0x200: the controller reported an error.
    pub const CONTROLLER_FAILED: AxisError = AxisError(0x200);
    /// 0x800: the axis watchdog expired.
    pub const WATCHDOG_TIMER_EXPIRED: AxisError = AxisError(0x800);
    /// 0x1000: min endstop pressed.
    pub const MIN_ENDSTOP_PRESSED: AxisError = AxisError(0x1000);
    /// 0x2000: max endstop pressed.
    pub const MAX_ENDSTOP_PRESSED: AxisError = AxisError(0x2000);
    /// 0x4000: an Estop was requested.
    pub const ESTOP_REQUESTED: AxisError = AxisError(0x4000);
    /// 0x2_0000: homing requested without an endstop.
    pub const HOMING_WITHOUT_ENDSTOP: AxisError = AxisError(0x2_0000);
    /// 0x4_0000: over-temperature.
    pub const OVER_TEMP: AxisError = AxisError(0x4_0000);
    /// 0x8_0000: unknown position.
    pub const UNKNOWN_POSITION: AxisError = AxisError(0x8_0000);

    /// (bit, name) for every defined bit.
    pub const TABLE: &[(u32, &str)] = &[
        (0x1, "INVALID_STATE"),
        (0x40, "MOTOR_FAILED"),
        (0x80, "SENSORLESS_ESTIMATOR_FAILED"),
        (0x100, "ENCODER_FAILED"),
        (0x200, "CONTROLLER_FAILED"),
        (0x800, "WATCHDOG_TIMER_EXPIRED"),
        (0x1000, "MIN_ENDSTOP_PRESSED"),
        (0x2000, "MAX_ENDSTOP_PRESSED"),
        (0x4000, "ESTOP_REQUESTED"),
        (0x2_0000, "HOMING_WITHOUT_ENDSTOP"),
        (0x4_0000, "OVER_TEMP"),
        (0x8_0000, "UNKNOWN_POSITION"),
    ];
}

/// Radians per turn.
pub const RAD_PER_TURN: f64 = TAU;

/// Turns (the drive's unit) to radians.
pub fn turns_to_rad(turns: f32) -> f64 {
    turns as f64 * RAD_PER_TURN
}
/// Radians to turns (the drive's unit).
pub fn rad_to_turns(rad: f64) -> f32 {
    (rad / RAD_PER_TURN) as f32
}

/// Get_Version reply (0.6.x).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Version {
    /// CANSimple protocol version (2 for 0.6.x).
    pub protocol_version: u8,
    /// Hardware major.
    pub hw_version_major: u8,
    /// Hardware minor.
    pub hw_version_minor: u8,
    /// Hardware variant.
    pub hw_version_variant: u8,
    /// Firmware major.
    pub fw_version_major: u8,
    /// Firmware minor.
    pub fw_version_minor: u8,
    /// Firmware revision.
    pub fw_version_revision: u8,
    /// 1 if the firmware is an unreleased build.
    pub fw_version_unreleased: u8,
}

/// Heartbeat of firmware 0.6.x.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Heartbeat {
    /// Active axis errors (0.6.x bits, [`axis_error_v0_6`]).
    pub axis_error: AxisError,
    /// Current axis state.
    pub axis_state: AxisState,
    /// Result of the last procedure ([`ProcedureResult`]: 0 success, 1 busy, …), raw.
    pub procedure_result: u8,
    /// Trajectory done flag.
    pub trajectory_done: bool,
}

/// Heartbeat of firmware 0.5.x.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct HeartbeatV05 {
    /// Axis errors (0.5.x bits, [`axis_error_v0_5`]).
    pub axis_error: AxisError,
    /// Current axis state.
    pub axis_state: AxisState,
    /// Motor error flag (`motor.error != 0`).
    pub motor_error_flag: bool,
    /// Encoder error flag.
    pub encoder_error_flag: bool,
    /// Controller error flag.
    pub controller_error_flag: bool,
    /// Trajectory done flag.
    pub trajectory_done: bool,
}

/// Get_Encoder_Estimates payload.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct EncoderEstimates {
    /// Position estimate, turns (wire unit).
    pub pos_turns: f32,
    /// Velocity estimate, turns/s (wire unit).
    pub vel_turns_s: f32,
}

impl EncoderEstimates {
    /// Build from SI values.
    pub fn from_rad(q_rad: f64, qd_rad_s: f64) -> EncoderEstimates {
        EncoderEstimates {
            pos_turns: rad_to_turns(q_rad),
            vel_turns_s: rad_to_turns(qd_rad_s),
        }
    }
    /// Position, rad.
    pub fn pos_rad(&self) -> f64 {
        turns_to_rad(self.pos_turns)
    }
    /// Velocity, rad/s.
    pub fn vel_rad_s(&self) -> f64 {
        turns_to_rad(self.vel_turns_s)
    }
}

/// Get_Encoder_Count payload (0.5.x): the encoder's raw counts, exact integers
/// (fw-v0.5.6 `can_simple.cpp:262-272`: `shadow_count_` at bit 0, `count_in_cpr_` at bit 32,
/// both `int32`).
///
/// `shadow_count` is the linear count: it grows without bound and wraps as an `int32`
/// (`encoder.cpp:762`, `shadow_count_ += delta_enc`), so only differences taken with
/// wrapping arithmetic ([`EncoderCount::shadow_delta`]) mean anything over a long run.
/// `count_in_cpr` is the count modulo the encoder's CPR, in `[0, cpr)` (`encoder.cpp:763-764`):
/// the exact angle within one motor turn, however long the drive has run.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct EncoderCount {
    /// Linear count, wrapping `int32`.
    pub shadow_count: i32,
    /// Count within one turn, `[0, cpr)`.
    pub count_in_cpr: i32,
}

impl EncoderCount {
    /// Counts moved from `earlier` to `self`, exact as long as fewer than 2^31 counts
    /// separate them (the `int32` wraps in between without harm).
    pub fn shadow_delta(&self, earlier: &EncoderCount) -> i32 {
        self.shadow_count.wrapping_sub(earlier.shadow_count)
    }
}

/// Set_Limits payload.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Limits {
    /// Velocity limit, turns/s.
    pub vel_limit_turns_s: f32,
    /// Motor current limit, A.
    pub current_limit_a: f32,
}

impl Limits {
    /// Build from SI values (velocity in rad/s).
    pub fn from_si(vel_limit_rad_s: f64, current_limit_a: f64) -> Limits {
        Limits {
            vel_limit_turns_s: rad_to_turns(vel_limit_rad_s),
            current_limit_a: current_limit_a as f32,
        }
    }
    /// Velocity limit, rad/s.
    pub fn vel_limit_rad_s(&self) -> f64 {
        turns_to_rad(self.vel_limit_turns_s)
    }
}

/// A CANSimple message, either direction.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Message {
    /// RTR request for a requestable command (`Get_*`, Heartbeat).
    Request(CmdId),
    /// 0x00 Get_Version reply (0.6.x).
    Version(Version),
    /// 0x01 Heartbeat, 0.6.x layout.
    Heartbeat(Heartbeat),
    /// 0x01 Heartbeat, 0.5.x layout.
    HeartbeatV05(HeartbeatV05),
    /// 0x02 Estop.
    Estop,
    /// 0x03 Get_Error reply (0.6.x).
    Error {
        /// Active errors (0.6.x bits).
        active_errors: AxisError,
        /// Why the axis was last disarmed (0.6.x bits).
        disarm_reason: AxisError,
    },
    /// 0x03 Get_Motor_Error reply (0.5.x).
    MotorErrorV05 {
        /// Motor error bits (0.5.x `MotorError`).
        motor_error: u64,
    },
    /// 0x07 Set_Axis_State.
    SetAxisState(AxisState),
    /// 0x09 Get_Encoder_Estimates reply / cyclic.
    EncoderEstimates(EncoderEstimates),
    /// 0x0A Get_Encoder_Count reply / cyclic (0.5.x).
    EncoderCount(EncoderCount),
    /// 0x0B Set_Controller_Mode.
    SetControllerMode {
        /// Control mode.
        control_mode: ControlMode,
        /// Input mode.
        input_mode: InputMode,
    },
    /// 0x0E Set_Input_Torque, N·m at the motor shaft.
    SetInputTorque {
        /// Torque setpoint, N·m.
        torque_nm: f32,
    },
    /// 0x0F Set_Limits.
    SetLimits(Limits),
    /// 0x14 Get_Iq reply.
    Iq {
        /// Iq setpoint, A.
        iq_setpoint_a: f32,
        /// Iq measured, A.
        iq_measured_a: f32,
    },
    /// 0x16 Reboot.
    Reboot(RebootAction),
    /// 0x17 Get_Bus_Voltage_Current reply.
    BusVoltageCurrent {
        /// DC bus voltage, V.
        bus_voltage_v: f32,
        /// DC bus current, A (positive: drawing from the supply).
        bus_current_a: f32,
    },
    /// 0x18 Clear_Errors. `identify` (0.6.x) also blinks the LED.
    ClearErrors {
        /// Blink the status LED to identify the node (0.6.x).
        identify: bool,
    },
    /// 0x1B Set_Vel_Gains.
    SetVelGains {
        /// Velocity loop gain, N·m per turn/s.
        vel_gain_nm_per_turn_s: f32,
        /// Velocity integrator gain, N·m per turn.
        vel_integrator_gain_nm_per_turn: f32,
    },
    /// 0x1F Enter_DFU_Mode (0.6.x).
    EnterDfuMode,
    /// 0x1C Get_Torques reply (0.6.x).
    Torques {
        /// Torque target, N·m.
        torque_target_nm: f32,
        /// Torque estimate, N·m.
        torque_estimate_nm: f32,
    },
}

impl Message {
    /// The command id this message travels on.
    pub const fn cmd(&self) -> CmdId {
        match self {
            Message::Request(c) => *c,
            Message::Version(_) => CmdId::GetVersion,
            Message::Heartbeat(_) | Message::HeartbeatV05(_) => CmdId::Heartbeat,
            Message::Estop => CmdId::Estop,
            Message::Error { .. } | Message::MotorErrorV05 { .. } => CmdId::GetError,
            Message::SetAxisState(_) => CmdId::SetAxisState,
            Message::EncoderEstimates(_) => CmdId::GetEncoderEstimates,
            Message::EncoderCount(_) => CmdId::GetEncoderCount,
            Message::SetControllerMode { .. } => CmdId::SetControllerMode,
            Message::SetInputTorque { .. } => CmdId::SetInputTorque,
            Message::SetLimits(_) => CmdId::SetLimits,
            Message::Iq { .. } => CmdId::GetIq,
            Message::Reboot(_) => CmdId::Reboot,
            Message::BusVoltageCurrent { .. } => CmdId::GetBusVoltageCurrent,
            Message::ClearErrors { .. } => CmdId::ClearErrors,
            Message::SetVelGains { .. } => CmdId::SetVelGains,
            Message::EnterDfuMode => CmdId::EnterDfuMode,
            Message::Torques { .. } => CmdId::GetTorques,
        }
    }

    /// Set_Input_Torque from an SI torque, N·m.
    pub fn set_input_torque(torque_nm: f64) -> Message {
        Message::SetInputTorque {
            torque_nm: torque_nm as f32,
        }
    }

    /// The first non-finite float signal of this message, if any (its DBC signal name).
    pub fn non_finite_signal(&self) -> Option<&'static str> {
        let pairs: [(f32, &'static str); 2] = match self {
            Message::EncoderEstimates(e) => [
                (e.pos_turns, "Pos_Estimate"),
                (e.vel_turns_s, "Vel_Estimate"),
            ],
            Message::SetInputTorque { torque_nm } => [(*torque_nm, "Input_Torque"), (0.0, "")],
            Message::SetLimits(l) => [
                (l.vel_limit_turns_s, "Velocity_Limit"),
                (l.current_limit_a, "Current_Limit"),
            ],
            Message::Iq {
                iq_setpoint_a,
                iq_measured_a,
            } => [
                (*iq_setpoint_a, "Iq_Setpoint"),
                (*iq_measured_a, "Iq_Measured"),
            ],
            Message::BusVoltageCurrent {
                bus_voltage_v,
                bus_current_a,
            } => [
                (*bus_voltage_v, "Bus_Voltage"),
                (*bus_current_a, "Bus_Current"),
            ],
            Message::Torques {
                torque_target_nm,
                torque_estimate_nm,
            } => [
                (*torque_target_nm, "Torque_Target"),
                (*torque_estimate_nm, "Torque_Estimate"),
            ],
            Message::SetVelGains {
                vel_gain_nm_per_turn_s,
                vel_integrator_gain_nm_per_turn,
            } => [
                (*vel_gain_nm_per_turn_s, "Vel_Gain"),
                (*vel_integrator_gain_nm_per_turn, "Vel_Integrator_Gain"),
            ],
            _ => return None,
        };
        pairs.iter().find(|(v, _)| !v.is_finite()).map(|(_, n)| *n)
    }
}

/// Why a frame is not a valid CANSimple message.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Error)]
#[non_exhaustive]
pub enum DecodeError {
    /// CANSimple (as configured here) uses 11-bit identifiers only.
    #[error("extended (29-bit) id {0:#010x} is not a CANSimple frame")]
    ExtendedId(u32),
    /// The 5-bit command id is not one this codec speaks.
    #[error("unknown CANSimple command id {cmd:#04x} (node {node})")]
    UnknownCommand {
        /// Node id from the identifier.
        node: u8,
        /// Raw command id.
        cmd: u8,
    },
    /// The command does not exist in the selected firmware version.
    #[error("{} (0x{:02x}) does not exist in firmware {version:?}", cmd.name(), cmd.raw())]
    NotInVersion {
        /// The command.
        cmd: CmdId,
        /// Selected firmware version.
        version: ProtocolVersion,
    },
    /// An RTR frame on a command that cannot be requested.
    #[error("RTR frame on {}, which is not a requestable (Get_*) message", cmd.name())]
    NotRequestable {
        /// The command.
        cmd: CmdId,
    },
    /// The data is shorter than the message's signals.
    #[error("{} needs {expected} data bytes, frame has {got}", cmd.name())]
    Dlc {
        /// The command.
        cmd: CmdId,
        /// Bytes needed.
        expected: u8,
        /// Bytes present.
        got: u8,
    },
    /// A float signal was NaN or infinite.
    #[error("{} signal {signal} is not finite", cmd.name())]
    NonFinite {
        /// The command.
        cmd: CmdId,
        /// DBC signal name.
        signal: &'static str,
    },
    /// An enumerated signal held a value the firmware does not define.
    #[error("{} signal {signal} has undefined value {value}", cmd.name())]
    InvalidEnum {
        /// The command.
        cmd: CmdId,
        /// DBC signal name.
        signal: &'static str,
        /// The raw value.
        value: u32,
    },
}

/// Why a message could not be encoded by [`try_encode`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Error)]
#[non_exhaustive]
pub enum EncodeError {
    /// A float signal is NaN or infinite; refusing to put it on the bus.
    #[error("{} signal {signal} is not finite; not sent", cmd.name())]
    NonFinite {
        /// The command.
        cmd: CmdId,
        /// DBC signal name.
        signal: &'static str,
    },
    /// `Message::Request` of a command that cannot be requested.
    #[error("{} is not a requestable message", cmd.name())]
    NotRequestable {
        /// The command.
        cmd: CmdId,
    },
}

#[inline]
fn put_u32(buf: &mut [u8; 8], at: usize, v: u32) {
    buf[at..at + 4].copy_from_slice(&v.to_le_bytes());
}
#[inline]
fn put_f32(buf: &mut [u8; 8], at: usize, v: f32) {
    put_u32(buf, at, v.to_bits());
}
#[inline]
fn get_u32(d: &[u8], at: usize) -> u32 {
    u32::from_le_bytes([d[at], d[at + 1], d[at + 2], d[at + 3]])
}

/// Encode `msg` for `node`. Infallible and allocation-free; the frame is exactly what the
/// message says (a non-finite float goes out as is: use [`try_encode`] on a path that must
/// never put NaN on the bus). A [`Message::Request`] becomes an RTR frame with the DLC of the
/// reply.
pub fn encode(node: NodeId, msg: &Message) -> Frame {
    let cmd = msg.cmd();
    let id = CanId::Standard(arbitration_id(node, cmd));
    let mut b = [0u8; 8];
    let len: usize = match msg {
        Message::Request(c) => {
            // Ids are 11-bit and dlc <= 8 by construction: Frame::remote cannot fail here.
            return Frame::remote(id, c.payload_len()).unwrap_or_else(|_| unreachable_frame());
        }
        Message::Version(v) => {
            b = [
                v.protocol_version,
                v.hw_version_major,
                v.hw_version_minor,
                v.hw_version_variant,
                v.fw_version_major,
                v.fw_version_minor,
                v.fw_version_revision,
                v.fw_version_unreleased,
            ];
            8
        }
        Message::Heartbeat(h) => {
            put_u32(&mut b, 0, h.axis_error.0);
            b[4] = h.axis_state.into();
            b[5] = h.procedure_result;
            b[6] = h.trajectory_done as u8;
            8
        }
        Message::HeartbeatV05(h) => {
            put_u32(&mut b, 0, h.axis_error.0);
            b[4] = h.axis_state.into();
            b[5] = h.motor_error_flag as u8;
            b[6] = h.encoder_error_flag as u8;
            b[7] = h.controller_error_flag as u8 | (h.trajectory_done as u8) << 7;
            8
        }
        Message::Estop | Message::EnterDfuMode => 0,
        Message::SetVelGains {
            vel_gain_nm_per_turn_s,
            vel_integrator_gain_nm_per_turn,
        } => {
            put_f32(&mut b, 0, *vel_gain_nm_per_turn_s);
            put_f32(&mut b, 4, *vel_integrator_gain_nm_per_turn);
            8
        }
        Message::Error {
            active_errors,
            disarm_reason,
        } => {
            put_u32(&mut b, 0, active_errors.0);
            put_u32(&mut b, 4, disarm_reason.0);
            8
        }
        Message::MotorErrorV05 { motor_error } => {
            b = motor_error.to_le_bytes();
            8
        }
        Message::SetAxisState(s) => {
            put_u32(&mut b, 0, u8::from(*s).into());
            4
        }
        Message::EncoderEstimates(e) => {
            put_f32(&mut b, 0, e.pos_turns);
            put_f32(&mut b, 4, e.vel_turns_s);
            8
        }
        Message::EncoderCount(c) => {
            put_u32(&mut b, 0, c.shadow_count as u32);
            put_u32(&mut b, 4, c.count_in_cpr as u32);
            8
        }
        Message::SetControllerMode {
            control_mode,
            input_mode,
        } => {
            put_u32(&mut b, 0, u8::from(*control_mode).into());
            put_u32(&mut b, 4, u8::from(*input_mode).into());
            8
        }
        Message::SetInputTorque { torque_nm } => {
            put_f32(&mut b, 0, *torque_nm);
            4
        }
        Message::SetLimits(l) => {
            put_f32(&mut b, 0, l.vel_limit_turns_s);
            put_f32(&mut b, 4, l.current_limit_a);
            8
        }
        Message::Iq {
            iq_setpoint_a,
            iq_measured_a,
        } => {
            put_f32(&mut b, 0, *iq_setpoint_a);
            put_f32(&mut b, 4, *iq_measured_a);
            8
        }
        Message::Reboot(a) => {
            b[0] = (*a).into();
            1
        }
        Message::BusVoltageCurrent {
            bus_voltage_v,
            bus_current_a,
        } => {
            put_f32(&mut b, 0, *bus_voltage_v);
            put_f32(&mut b, 4, *bus_current_a);
            8
        }
        Message::ClearErrors { identify } => {
            b[0] = *identify as u8;
            1
        }
        Message::Torques {
            torque_target_nm,
            torque_estimate_nm,
        } => {
            put_f32(&mut b, 0, *torque_target_nm);
            put_f32(&mut b, 4, *torque_estimate_nm);
            8
        }
    };
    Frame::new(id, &b[..len]).unwrap_or_else(|_| unreachable_frame())
}

/// Never reached: every id built here is 11-bit and every length <= 8. Kept instead of a
/// panic so the codec has no panic path at all.
#[cold]
fn unreachable_frame() -> Frame {
    Frame::remote(CanId::Standard(0), 0).unwrap_or_else(|_| unreachable_frame())
}

/// Encode, refusing a non-finite float or a request of a non-requestable command.
pub fn try_encode(node: NodeId, msg: &Message) -> Result<Frame, EncodeError> {
    if let Message::Request(cmd) = msg {
        if !cmd.is_requestable() {
            return Err(EncodeError::NotRequestable { cmd: *cmd });
        }
    }
    if let Some(signal) = msg.non_finite_signal() {
        return Err(EncodeError::NonFinite {
            cmd: msg.cmd(),
            signal,
        });
    }
    Ok(encode(node, msg))
}

/// Decode a frame as a CANSimple message for firmware `version`. Total: never panics.
///
/// The node id comes from the identifier's upper 6 bits, so it is always in 0..=63; filter on
/// it (`node == my_node`) as the firmware does.
///
/// A data frame of length 0 on a requestable command is read as a request, as the firmware
/// does (`if (msg.rtr || msg.len == 0)` in `can_simple.cpp`). An RTR frame's DLC is not
/// checked (the firmware answers any).
pub fn decode(frame: &Frame, version: ProtocolVersion) -> Result<(NodeId, Message), DecodeError> {
    let raw = match frame.id() {
        CanId::Standard(id) => id,
        CanId::Extended(id) => return Err(DecodeError::ExtendedId(id)),
    };
    let (node, cmd_raw) = split_id(raw);
    let cmd = CmdId::try_from(cmd_raw).map_err(|_| DecodeError::UnknownCommand {
        node: node.0,
        cmd: cmd_raw,
    })?;
    if !cmd.exists_in(version) {
        return Err(DecodeError::NotInVersion { cmd, version });
    }
    let d = frame.data();
    if frame.is_remote() || (d.is_empty() && cmd.is_requestable()) {
        return if cmd.is_requestable() {
            Ok((node, Message::Request(cmd)))
        } else {
            Err(DecodeError::NotRequestable { cmd })
        };
    }
    let need = match (cmd, version) {
        // 0.5.x Reboot / Clear_Errors carry no payload.
        (CmdId::Reboot | CmdId::ClearErrors, ProtocolVersion::V0_5) => 0,
        _ => cmd.payload_len(),
    };
    if d.len() < need as usize {
        return Err(DecodeError::Dlc {
            cmd,
            expected: need,
            got: d.len() as u8,
        });
    }
    let f = |at: usize, signal: &'static str| -> Result<f32, DecodeError> {
        let v = f32::from_bits(get_u32(d, at));
        if v.is_finite() {
            Ok(v)
        } else {
            Err(DecodeError::NonFinite { cmd, signal })
        }
    };
    let axis_state = |v: u32| {
        wire_enum::<AxisState>(v).ok_or(DecodeError::InvalidEnum {
            cmd,
            signal: if cmd == CmdId::Heartbeat {
                "Axis_State"
            } else {
                "Axis_Requested_State"
            },
            value: v,
        })
    };
    let msg = match cmd {
        CmdId::GetVersion => Message::Version(Version {
            protocol_version: d[0],
            hw_version_major: d[1],
            hw_version_minor: d[2],
            hw_version_variant: d[3],
            fw_version_major: d[4],
            fw_version_minor: d[5],
            fw_version_revision: d[6],
            fw_version_unreleased: d[7],
        }),
        CmdId::Heartbeat => match version {
            ProtocolVersion::V0_6 => Message::Heartbeat(Heartbeat {
                axis_error: AxisError(get_u32(d, 0)),
                axis_state: axis_state(d[4] as u32)?,
                procedure_result: d[5],
                trajectory_done: d[6] & 1 != 0,
            }),
            ProtocolVersion::V0_5 => Message::HeartbeatV05(HeartbeatV05 {
                axis_error: AxisError(get_u32(d, 0)),
                axis_state: axis_state(d[4] as u32)?,
                motor_error_flag: d[5] & 1 != 0,
                encoder_error_flag: d[6] & 1 != 0,
                controller_error_flag: d[7] & 1 != 0,
                trajectory_done: d[7] & 0x80 != 0,
            }),
        },
        CmdId::Estop => Message::Estop,
        CmdId::GetError => match version {
            ProtocolVersion::V0_6 => Message::Error {
                active_errors: AxisError(get_u32(d, 0)),
                disarm_reason: AxisError(get_u32(d, 4)),
            },
            ProtocolVersion::V0_5 => Message::MotorErrorV05 {
                motor_error: u64::from(get_u32(d, 0)) | u64::from(get_u32(d, 4)) << 32,
            },
        },
        CmdId::SetAxisState => Message::SetAxisState(axis_state(get_u32(d, 0))?),
        CmdId::GetEncoderEstimates => Message::EncoderEstimates(EncoderEstimates {
            pos_turns: f(0, "Pos_Estimate")?,
            vel_turns_s: f(4, "Vel_Estimate")?,
        }),
        CmdId::GetEncoderCount => Message::EncoderCount(EncoderCount {
            shadow_count: get_u32(d, 0) as i32,
            count_in_cpr: get_u32(d, 4) as i32,
        }),
        CmdId::SetControllerMode => {
            let c = get_u32(d, 0);
            let i = get_u32(d, 4);
            Message::SetControllerMode {
                control_mode: wire_enum::<ControlMode>(c).ok_or(DecodeError::InvalidEnum {
                    cmd,
                    signal: "Control_Mode",
                    value: c,
                })?,
                input_mode: wire_enum::<InputMode>(i).ok_or(DecodeError::InvalidEnum {
                    cmd,
                    signal: "Input_Mode",
                    value: i,
                })?,
            }
        }
        CmdId::SetInputTorque => Message::SetInputTorque {
            torque_nm: f(0, "Input_Torque")?,
        },
        CmdId::SetLimits => Message::SetLimits(Limits {
            vel_limit_turns_s: f(0, "Velocity_Limit")?,
            current_limit_a: f(4, "Current_Limit")?,
        }),
        CmdId::GetIq => Message::Iq {
            iq_setpoint_a: f(0, "Iq_Setpoint")?,
            iq_measured_a: f(4, "Iq_Measured")?,
        },
        CmdId::Reboot => {
            let a = d.first().copied().unwrap_or(0);
            Message::Reboot(
                RebootAction::try_from(a).map_err(|_| DecodeError::InvalidEnum {
                    cmd,
                    signal: "Action",
                    value: a as u32,
                })?,
            )
        }
        CmdId::GetBusVoltageCurrent => Message::BusVoltageCurrent {
            bus_voltage_v: f(0, "Bus_Voltage")?,
            bus_current_a: f(4, "Bus_Current")?,
        },
        CmdId::ClearErrors => Message::ClearErrors {
            identify: d.first().is_some_and(|b| b & 1 != 0),
        },
        CmdId::GetTorques => Message::Torques {
            torque_target_nm: f(0, "Torque_Target")?,
            torque_estimate_nm: f(4, "Torque_Estimate")?,
        },
        CmdId::SetVelGains => Message::SetVelGains {
            vel_gain_nm_per_turn_s: f(0, "Vel_Gain")?,
            vel_integrator_gain_nm_per_turn: f(4, "Vel_Integrator_Gain")?,
        },
        CmdId::EnterDfuMode => Message::EnterDfuMode,
    };
    Ok((node, msg))
}

#[cfg(test)]
mod tests {
    use super::*;

    const NODE1: NodeId = match NodeId::new(1) {
        Ok(n) => n,
        Err(_) => NodeId::ZERO,
    };

    #[test]
    fn odrive_docs_worked_example_axis1_cmd0c_is_0x2c() {
        // "an Axis ID of 0x01 with a command of 0x0C would result in a message ID 0x2C"
        assert_eq!((1u16 << 5) | 0x0C, 0x2C);
        assert_eq!(split_id(0x2C), (NODE1, 0x0C));
        assert_eq!(
            arbitration_id(NODE1, CmdId::SetInputTorque),
            (1 << 5) | 0x0E
        );
    }

    #[test]
    fn node_id_is_validated() {
        assert!(NodeId::new(63).is_ok());
        assert_eq!(NodeId::new(64), Err(NodeIdError(64)));
        assert_eq!(NodeId::try_from(200u8), Err(NodeIdError(200)));
    }

    #[test]
    fn set_input_torque_wire_bytes() {
        // 0.5 N*m = 0x3F000000 little-endian, node 0 -> id 0x00E, 4 data bytes.
        let f = encode(NodeId::ZERO, &Message::SetInputTorque { torque_nm: 0.5 });
        assert_eq!(f.id(), CanId::Standard(0x00E));
        assert_eq!(f.data(), &[0x00, 0x00, 0x00, 0x3F]);
        // cantools pads to 8 bytes: accepted.
        let padded = Frame::new(CanId::Standard(0x00E), &[0, 0, 0, 0x3F, 0, 0, 0, 0]).unwrap();
        assert_eq!(
            decode(&padded, ProtocolVersion::V0_6).unwrap().1,
            Message::SetInputTorque { torque_nm: 0.5 }
        );
    }

    #[test]
    fn set_limits_wire_carries_turns_s_and_amps() {
        // ODrive's Set_Limits (0x0F): vel_limit f32 turns/s at byte 0, current_limit f32 A
        // at byte 4. 3 turn/s given as 6 pi rad/s must be 3.0f32 = 0x40400000 on the wire
        // (not 18.85, the rad/s number), 12.5 A = 0x41480000.
        let l = Limits::from_si(3.0 * core::f64::consts::TAU, 12.5);
        let f = encode(NODE1, &Message::SetLimits(l));
        assert_eq!(f.id(), CanId::Standard((1 << 5) | 0x0F));
        assert_eq!(f.data(), &[0x00, 0x00, 0x40, 0x40, 0x00, 0x00, 0x48, 0x41]);
        let vel = f32::from_le_bytes(f.data()[0..4].try_into().unwrap());
        assert_eq!(vel, 3.0, "vel_limit on the wire, turns/s");
        assert!((l.vel_limit_rad_s() - 3.0 * core::f64::consts::TAU).abs() < 1e-5);
    }

    #[test]
    fn heartbeat_layouts_differ_by_version() {
        // Frame from ODrive's 0.5.x heartbeat: error 1, state 8 (closed loop), traj done.
        let f = Frame::new(
            CanId::Standard(0x021),
            &[0x01, 0, 0, 0, 0x08, 0x00, 0x00, 0x80],
        )
        .unwrap();
        let (n, m) = decode(&f, ProtocolVersion::V0_5).unwrap();
        assert_eq!(n, NODE1);
        assert_eq!(
            m,
            Message::HeartbeatV05(HeartbeatV05 {
                axis_error: axis_error_v0_5::INVALID_STATE,
                axis_state: AxisState::ClosedLoopControl,
                motor_error_flag: false,
                encoder_error_flag: false,
                controller_error_flag: false,
                trajectory_done: true,
            })
        );
        let (_, m6) = decode(&f, ProtocolVersion::V0_6).unwrap();
        assert_eq!(
            m6,
            Message::Heartbeat(Heartbeat {
                axis_error: axis_error_v0_6::INITIALIZING,
                axis_state: AxisState::ClosedLoopControl,
                procedure_result: 0,
                trajectory_done: false,
            })
        );
        assert_eq!(encode(NODE1, &m), f);
    }

    /// Heartbeat bytes from the cantools example of the odrive-can (roxautomation) docs for
    /// the 0.5.6 DBC: `b'\x01\x00\x00\x00\x0b\x00\x00\x00'` decodes to
    /// Axis_Error INVALID_STATE, Axis_State HOMING, all flags 0.
    const HEARTBEAT_0_5_6_DOC_EXAMPLE: [u8; 8] = [0x01, 0, 0, 0, 0x0B, 0, 0, 0];

    #[test]
    fn heartbeat_fixture_from_the_0_5_6_dbc_docs() {
        let f = Frame::new(CanId::Standard(0x001), &HEARTBEAT_0_5_6_DOC_EXAMPLE).unwrap();
        let (node, m) = decode(&f, ProtocolVersion::V0_5).unwrap();
        assert_eq!(node, NodeId::ZERO);
        let Message::HeartbeatV05(h) = m else {
            panic!("{m:?}")
        };
        assert_eq!(h.axis_state, AxisState::Homing);
        assert!(h.axis_error.contains(axis_error_v0_5::INVALID_STATE));
        assert_eq!(
            h.axis_error
                .names(ProtocolVersion::V0_5)
                .collect::<Vec<_>>(),
            ["INVALID_STATE"]
        );
        assert!(!h.motor_error_flag && !h.encoder_error_flag && !h.controller_error_flag);
        assert!(!h.trajectory_done);
        assert_eq!(
            encode(NodeId::ZERO, &m).data(),
            &HEARTBEAT_0_5_6_DOC_EXAMPLE
        );
    }

    #[test]
    fn rtr_requests() {
        let f = encode(NODE1, &Message::Request(CmdId::GetEncoderEstimates));
        assert!(f.is_remote());
        assert_eq!(f.id(), CanId::Standard(0x029));
        assert_eq!(f.dlc(), 8);
        assert_eq!(
            decode(&f, ProtocolVersion::V0_6).unwrap().1,
            Message::Request(CmdId::GetEncoderEstimates)
        );
        let bad = Frame::remote(CanId::Standard(0x02E), 0).unwrap();
        assert_eq!(
            decode(&bad, ProtocolVersion::V0_6),
            Err(DecodeError::NotRequestable {
                cmd: CmdId::SetInputTorque
            })
        );
        assert!(try_encode(NODE1, &Message::Request(CmdId::Estop)).is_err());
    }

    /// Get_Encoder_Count (0x0A), 0.5.x: fw-v0.5.6 `can_simple.cpp:262-272` puts
    /// `shadow_count_` (int32) at bit 0 and `count_in_cpr_` (int32) at bit 32, little-endian;
    /// it answers `if (msg.rtr || msg.len == 0)` (`:97-99`). Hand-made vector: node 1
    /// (id 1 << 5 | 0x0A = 0x02A), shadow_count -2 = 0xFFFF_FFFE (a count that wrapped),
    /// count_in_cpr 8190 = 0x1FFE.
    #[test]
    fn get_encoder_count_wire_bytes_requests_and_dialect() {
        let m = Message::EncoderCount(EncoderCount {
            shadow_count: -2,
            count_in_cpr: 8190,
        });
        let f = encode(NODE1, &m);
        assert_eq!(f.id(), CanId::Standard(0x02A));
        assert_eq!(f.data(), &[0xFE, 0xFF, 0xFF, 0xFF, 0xFE, 0x1F, 0x00, 0x00]);
        assert_eq!(decode(&f, ProtocolVersion::V0_5), Ok((NODE1, m)));
        // 0.6.x has no 0x0A (ros_odrive can_simple_messages.hpp: ids jump 0x009 -> 0x00B).
        assert_eq!(
            decode(&f, ProtocolVersion::V0_6),
            Err(DecodeError::NotInVersion {
                cmd: CmdId::GetEncoderCount,
                version: ProtocolVersion::V0_6
            })
        );
        // Requests: RTR (any DLC) and a data frame of length 0 (ODriveArduino's way).
        for req in [
            Frame::remote(CanId::Standard(0x02A), 8).unwrap(),
            Frame::remote(CanId::Standard(0x02A), 0).unwrap(),
            Frame::new(CanId::Standard(0x02A), &[]).unwrap(),
        ] {
            assert_eq!(
                decode(&req, ProtocolVersion::V0_5),
                Ok((NODE1, Message::Request(CmdId::GetEncoderCount)))
            );
        }
        // Differences across the int32 wrap are exact with wrapping arithmetic.
        let before = EncoderCount {
            shadow_count: i32::MAX - 2,
            count_in_cpr: 0,
        };
        let after = EncoderCount {
            shadow_count: i32::MIN + 3,
            count_in_cpr: 6,
        };
        assert_eq!(after.shadow_delta(&before), 6);
        assert_eq!(before.shadow_delta(&after), -6);
    }

    #[test]
    fn typed_errors() {
        let v = ProtocolVersion::V0_6;
        let ext = Frame::new(CanId::Extended(0x1A5C_0001), &[]).unwrap();
        assert_eq!(decode(&ext, v), Err(DecodeError::ExtendedId(0x1A5C_0001)));
        let unk = Frame::new(CanId::Standard(0x00D), &[0; 8]).unwrap();
        assert_eq!(
            decode(&unk, v),
            Err(DecodeError::UnknownCommand { node: 0, cmd: 0x0D })
        );
        let short = Frame::new(CanId::Standard(0x009), &[0; 7]).unwrap();
        assert_eq!(
            decode(&short, v),
            Err(DecodeError::Dlc {
                cmd: CmdId::GetEncoderEstimates,
                expected: 8,
                got: 7
            })
        );
        let nan = Frame::new(CanId::Standard(0x00E), &f32::NAN.to_le_bytes()).unwrap();
        assert_eq!(
            decode(&nan, v),
            Err(DecodeError::NonFinite {
                cmd: CmdId::SetInputTorque,
                signal: "Input_Torque"
            })
        );
        let st = Frame::new(CanId::Standard(0x007), &[99, 0, 0, 0]).unwrap();
        assert!(matches!(
            decode(&st, v),
            Err(DecodeError::InvalidEnum { value: 99, .. })
        ));
        let torques = Frame::new(CanId::Standard(0x01C), &[0; 8]).unwrap();
        assert_eq!(
            decode(&torques, ProtocolVersion::V0_5),
            Err(DecodeError::NotInVersion {
                cmd: CmdId::GetTorques,
                version: ProtocolVersion::V0_5
            })
        );
        assert!(try_encode(NODE1, &Message::set_input_torque(f64::NAN)).is_err());
        // Messages name what was wrong.
        let e = decode(&nan, v).unwrap_err().to_string();
        assert!(
            e.contains("Set_Input_Torque") && e.contains("Input_Torque"),
            "{e}"
        );
    }

    #[test]
    fn si_helpers() {
        let e = EncoderEstimates::from_rad(core::f64::consts::PI, -TAU);
        assert_eq!(e.pos_turns, 0.5);
        assert_eq!(e.vel_turns_s, -1.0);
        assert!((e.pos_rad() - core::f64::consts::PI).abs() < 1e-6);
    }

    #[test]
    fn axis_error_names() {
        let e = axis_error_v0_6::WATCHDOG_TIMER_EXPIRED | axis_error_v0_6::ESTOP_REQUESTED;
        let mut names = e.names(ProtocolVersion::V0_6);
        assert_eq!(names.next(), Some("WATCHDOG_TIMER_EXPIRED"));
        assert_eq!(names.next(), Some("ESTOP_REQUESTED"));
        assert_eq!(names.next(), None);
        assert!(e.contains(axis_error_v0_6::ESTOP_REQUESTED));
        assert_eq!(
            AxisError(0x80).names(ProtocolVersion::V0_6).next(),
            Some("UNKNOWN")
        );
    }
}
