//! The drive: a pure state machine that behaves like one ODrive 0.6.x axis in torque
//! control, as seen from the CAN bus. No I/O: the plant feeds it decoded commands and
//! the encoder's estimates, and it answers with replies and a torque command.
//!
//! # What a real ODrive axis does (and this emulates)
//! - **States.** An axis powers up in `IDLE` (motor unpowered, free to turn). A master
//!   requests `CLOSED_LOOP_CONTROL` with Set_Axis_State; the drive refuses (stays `IDLE`,
//!   procedure result `DISARMED`) while any error is latched. Any error raised in closed
//!   loop disarms the axis: back to `IDLE`, zero torque, the error latched in
//!   `active_errors` and recorded as `disarm_reason` until Clear_Errors. Calibration
//!   requests (`MOTOR_CALIBRATION`, `ENCODER_OFFSET_CALIBRATION`, `FULL_CALIBRATION_SEQUENCE`,
//!   `STARTUP_SEQUENCE`) run for [`CALIBRATION_TIME_S`] (procedure result `BUSY`) and end in
//!   `IDLE` with `SUCCESS`: the simulated motor and encoder are pre-calibrated. Other
//!   states (homing, lock-in spin, index search, ...) are refused with `INVALID_STATE`.
//! - **Torque control.** Control mode `TORQUE_CONTROL`, input mode `PASSTHROUGH`
//!   (setpoint = `input_torque`) or `TORQUE_RAMP` (setpoint slews toward `input_torque` at
//!   `torque_ramp_rate`). The setpoint is clamped to the torque limit
//!   (`current_limit × torque_constant`, set by Set_Limits' current limit).
//! - **Speed limiting in torque mode** (`enable_torque_mode_vel_limit`, on by default):
//!   the output torque is clamped to `[(-vel_limit - vel)·vel_gain, (vel_limit - vel)·vel_gain]`,
//!   so torque fades as |vel| approaches `vel_limit` and turns into braking above it.
//!   With the factory `vel_limit` of 2 turn/s a master that forgets Set_Limits is held there.
//! - **Overspeed** (`enable_overspeed_error`): |vel| > `vel_limit_tolerance · vel_limit`
//!   raises VELOCITY_LIMIT_VIOLATION.
//! - **Watchdog** (`enable_watchdog`, `watchdog_timeout`): every frame addressed to the node
//!   feeds it (fw-v0.5.6 `can_simple.cpp:60`), as do boot and a reboot (`axis.cpp:80`)
//!   and entering closed loop (`axis.cpp:577`); if it starves for longer than the
//!   timeout, WATCHDOG_TIMER_EXPIRED is latched and the axis disarms. Where it is checked
//!   is [`DriveConfig::watchdog_checked_in_every_state`]: 0.5.x checks it in every state
//!   (`main.cpp:416`), so a drive nobody talked to since boot sits in IDLE with the
//!   error latched; otherwise only in closed loop.
//! - **Estop** raises ESTOP_REQUESTED (disarms); **Clear_Errors** clears the latched errors
//!   (not the under-voltage condition if the bus is still low: it re-trips);
//!   **Reboot** takes the node off the bus for `reboot_time_s`, after which it is back in
//!   `IDLE` with errors cleared and the RAM settings (limits, modes) back at their config values.
//!
//! # What it does not emulate
//! Velocity/position control modes and their input modes (Set_Controller_Mode with them is
//! ignored and counted in [`DriveCounters::unsupported`]), SDO endpoint access, the
//! current loop's own dynamics (the torque is updated at the service rate, 1 kHz by default, and
//! held between service ticks, where a real ODrive updates it at 8 kHz),
//! thermal limits, brake-resistor logic, anticogging.

use crate::config::{DriveConfig, InputModeConfig};
// The wire vocabulary is the codec's: one AxisState, ProcedureResult, ControlMode and
// InputMode for the drive, the plant and the daemon.
use vscreen_can::cansimple::{
    axis_error_v0_5 as v05, axis_error_v0_6 as v06, ControlMode, InputMode,
};
pub use vscreen_can::cansimple::{AxisState, ProcedureResult};

/// How long a (simulated) calibration takes, s. Real calibrations take seconds; the
/// simulator only needs the state sequence IDLE → calibration (BUSY) → IDLE (SUCCESS).
pub const CALIBRATION_TIME_S: f64 = 0.2;

/// Drive error conditions, protocol-neutral. The wire bits depend on the firmware
/// dialect: see [`DriveErrors::to_bits_v06`] and [`DriveErrors::to_bits_v05`].
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct DriveErrors(u16);

impl DriveErrors {
    /// No error.
    pub const NONE: DriveErrors = DriveErrors(0);
    /// The axis watchdog starved.
    pub const WATCHDOG_TIMER_EXPIRED: DriveErrors = DriveErrors(1 << 0);
    /// Estop received.
    pub const ESTOP_REQUESTED: DriveErrors = DriveErrors(1 << 1);
    /// Motor over-current (0.6: CURRENT_LIMIT_VIOLATION; 0.5: MOTOR_FAILED).
    pub const OVER_CURRENT: DriveErrors = DriveErrors(1 << 2);
    /// DC bus below the under-voltage trip level.
    pub const DC_BUS_UNDER_VOLTAGE: DriveErrors = DriveErrors(1 << 3);
    /// Speed beyond `vel_limit_tolerance · vel_limit` (0.5: CONTROLLER_FAILED).
    pub const VELOCITY_LIMIT_VIOLATION: DriveErrors = DriveErrors(1 << 4);
    /// A state was requested that the axis cannot enter (closed loop uncalibrated):
    /// 0.5: INVALID_STATE (`axis.cpp:587-588`), cleared by the next request (`:487`);
    /// 0.6 has no such axis error (the procedure result says NOT_CALIBRATED instead).
    pub const INVALID_STATE: DriveErrors = DriveErrors(1 << 5);

    /// True if no error is set.
    pub fn is_empty(self) -> bool {
        self.0 == 0
    }
    /// True if all of `other`'s errors are set.
    pub fn contains(self, other: DriveErrors) -> bool {
        self.0 & other.0 == other.0 && !other.is_empty()
    }
    /// Set `other`'s errors.
    pub fn insert(&mut self, other: DriveErrors) {
        self.0 |= other.0;
    }

    /// ODrive 0.6.x `ODriveError` bits.
    pub fn to_bits_v06(self) -> u32 {
        let mut b = 0;
        if self.contains(Self::WATCHDOG_TIMER_EXPIRED) {
            b |= v06::WATCHDOG_TIMER_EXPIRED.bits();
        }
        if self.contains(Self::ESTOP_REQUESTED) {
            b |= v06::ESTOP_REQUESTED.bits();
        }
        if self.contains(Self::OVER_CURRENT) {
            b |= v06::CURRENT_LIMIT_VIOLATION.bits();
        }
        if self.contains(Self::DC_BUS_UNDER_VOLTAGE) {
            b |= v06::DC_BUS_UNDER_VOLTAGE.bits();
        }
        if self.contains(Self::VELOCITY_LIMIT_VIOLATION) {
            b |= v06::VELOCITY_LIMIT_VIOLATION.bits();
        }
        b
    }

    /// ODrive 0.5.x `axis.error` bits (the sub-module detail lives in motor/controller
    /// errors there, which CANSimple 0.5 reports with separate messages not emulated here).
    pub fn to_bits_v05(self) -> u32 {
        let mut b = 0;
        if self.contains(Self::WATCHDOG_TIMER_EXPIRED) {
            b |= v05::WATCHDOG_TIMER_EXPIRED.bits();
        }
        if self.contains(Self::ESTOP_REQUESTED) {
            b |= v05::ESTOP_REQUESTED.bits();
        }
        if self.contains(Self::OVER_CURRENT) {
            b |= v05::MOTOR_FAILED.bits();
        }
        // 0.5.x reports DC bus under-voltage as a board-level (`odrv.error`) error, not an
        // axis bit; the axis is disarmed with MOTOR_FAILED (the motor sees the under-voltage).
        if self.contains(Self::DC_BUS_UNDER_VOLTAGE) {
            b |= v05::MOTOR_FAILED.bits();
        }
        if self.contains(Self::VELOCITY_LIMIT_VIOLATION) {
            b |= v05::CONTROLLER_FAILED.bits();
        }
        if self.contains(Self::INVALID_STATE) {
            b |= v05::INVALID_STATE.bits();
        }
        b
    }
}

/// What the drive reads from the simulated hardware each service tick.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Sensors {
    /// Encoder PLL position estimate, turns.
    pub pos_estimate_turns: f64,
    /// Encoder PLL velocity estimate, turn/s.
    pub vel_estimate_turn_s: f64,
    /// DC bus voltage, V.
    pub bus_voltage_v: f64,
    /// True crank speed, rad/s (for the bus-power estimate only, not for control).
    pub shaft_speed_rad_s: f64,
}

/// A command from the master, already decoded (the plant maps CANSimple onto this).
#[derive(Clone, Copy, Debug, PartialEq)]
#[non_exhaustive]
pub enum Command {
    /// Set_Axis_State.
    SetAxisState(AxisState),
    /// Set_Controller_Mode.
    SetControllerMode {
        /// Control mode (only torque control is emulated).
        control_mode: ControlMode,
        /// Input mode (passthrough or torque ramp are emulated).
        input_mode: InputMode,
    },
    /// Set_Input_Torque, N·m.
    SetInputTorque(f64),
    /// Set_Limits: velocity limit turn/s, current limit A.
    SetLimits {
        /// turn/s.
        vel_limit_turn_s: f64,
        /// A.
        current_limit_a: f64,
    },
    /// Set_Vel_Gains' `vel_gain`, N·m per turn/s (the integrator gain is not used in
    /// torque control). Kept in RAM until a reboot, as Set_Limits' values.
    SetVelGain(f64),
    /// Estop.
    Estop,
    /// Clear_Errors.
    ClearErrors,
    /// Reboot.
    Reboot,
    /// Anything else addressed to the node (an RTR request, an unsupported command): it
    /// still feeds the watchdog, as on ODrive.
    Other,
}

/// Counters of what the drive did.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct DriveCounters {
    /// Frames addressed to the node (watchdog feeds).
    pub commands: u64,
    /// Closed-loop requests refused because of a latched error.
    pub closed_loop_refused: u64,
    /// Commands the simulator ignores (non-torque modes).
    pub unsupported: u64,
    /// Watchdog expiries.
    pub watchdog_expiries: u64,
    /// Reboots.
    pub reboots: u64,
}

/// One ODrive axis in torque control.
#[derive(Clone, Debug)]
pub struct Drive {
    cfg: DriveConfig,
    state: AxisState,
    procedure_result: ProcedureResult,
    errors: DriveErrors,
    disarm_reason: DriveErrors,
    input_mode: InputModeConfig,
    input_torque_nm: f64,
    torque_setpoint_nm: f64,
    torque_output_nm: f64,
    vel_limit_turn_s: f64,
    current_limit_a: f64,
    vel_gain_nm_per_turn_s: f64,
    last_feed_ns: u64,
    busy_until_ns: u64,
    rebooting_until_ns: Option<u64>,
    /// Undervoltage condition from the hardware (kept until the bus recovers).
    undervoltage: bool,
    /// Motor and encoder calibrated (config, or a calibration ran since power-up).
    calibrated: bool,
    counters: DriveCounters,
}

impl Drive {
    /// A freshly powered axis in IDLE with the configured settings.
    pub fn new(cfg: DriveConfig) -> Drive {
        Drive {
            cfg,
            state: AxisState::Idle,
            procedure_result: ProcedureResult::Success,
            errors: DriveErrors::NONE,
            disarm_reason: DriveErrors::NONE,
            input_mode: cfg.input_mode,
            input_torque_nm: 0.0,
            torque_setpoint_nm: 0.0,
            torque_output_nm: 0.0,
            vel_limit_turn_s: cfg.vel_limit_turn_s,
            current_limit_a: cfg.current_limit_a,
            vel_gain_nm_per_turn_s: cfg.vel_gain_nm_per_turn_s,
            last_feed_ns: 0,
            busy_until_ns: 0,
            rebooting_until_ns: None,
            undervoltage: false,
            calibrated: cfg.calibrated,
            counters: DriveCounters::default(),
        }
    }

    /// Current axis state.
    pub fn state(&self) -> AxisState {
        self.state
    }
    /// Procedure result of the last state request.
    pub fn procedure_result(&self) -> ProcedureResult {
        self.procedure_result
    }
    /// Latched errors (`active_errors`).
    pub fn errors(&self) -> DriveErrors {
        self.errors
    }
    /// The error that last disarmed the axis (`disarm_reason`).
    pub fn disarm_reason(&self) -> DriveErrors {
        self.disarm_reason
    }
    /// Present velocity limit, turn/s.
    pub fn vel_limit_turn_s(&self) -> f64 {
        self.vel_limit_turn_s
    }
    /// Present `vel_gain`, N·m per turn/s (config, or the last Set_Vel_Gains).
    pub fn vel_gain_nm_per_turn_s(&self) -> f64 {
        self.vel_gain_nm_per_turn_s
    }
    /// Present current limit, A.
    pub fn current_limit_a(&self) -> f64 {
        self.current_limit_a
    }
    /// Present torque limit, N·m (`current_limit × torque_constant`).
    pub fn torque_limit_nm(&self) -> f64 {
        self.current_limit_a * self.cfg.torque_constant_nm_per_a
    }
    /// The torque setpoint after input mode and limit (`torque_setpoint`), N·m.
    pub fn torque_setpoint_nm(&self) -> f64 {
        self.torque_setpoint_nm
    }
    /// The torque the motor produces (after speed limiting), N·m. Zero unless in closed loop.
    pub fn torque_output_nm(&self) -> f64 {
        self.torque_output_nm
    }
    /// `Iq` setpoint = measured here (ideal current loop), A.
    pub fn iq_a(&self) -> f64 {
        self.torque_output_nm / self.cfg.torque_constant_nm_per_a
    }
    /// Present input mode.
    pub fn input_mode(&self) -> InputModeConfig {
        self.input_mode
    }
    /// True while rebooting (the node is off the bus).
    pub fn is_rebooting(&self) -> bool {
        self.rebooting_until_ns.is_some()
    }
    /// Counters.
    pub fn counters(&self) -> DriveCounters {
        self.counters
    }
    /// The configuration the drive was built with.
    pub fn config(&self) -> &DriveConfig {
        &self.cfg
    }

    /// Estimated DC bus current, A: mechanical power plus copper loss over the bus voltage
    /// (negative when regenerating).
    pub fn bus_current_a(&self, sensors: &Sensors) -> f64 {
        let iq = self.iq_a();
        // Three-phase copper loss with Iq as the peak phase current: 1.5·Iq²·R (ODrive's convention).
        let p_w = self.torque_output_nm * sensors.shaft_speed_rad_s
            + 1.5 * iq * iq * self.cfg.phase_resistance_ohm;
        p_w / sensors.bus_voltage_v.max(1e-3)
    }

    fn disarm(&mut self, e: DriveErrors) {
        self.errors.insert(e);
        if self.state == AxisState::ClosedLoopControl
            || self.procedure_result == ProcedureResult::Busy
        {
            self.disarm_reason = e;
            self.procedure_result = ProcedureResult::Disarmed;
        }
        self.state = AxisState::Idle;
        self.torque_output_nm = 0.0;
        self.torque_setpoint_nm = 0.0;
    }

    /// Raise an error from the hardware side (fault injection, hardware checks): latched,
    /// and it disarms the axis if armed.
    pub fn raise(&mut self, e: DriveErrors) {
        self.disarm(e);
    }

    /// Tell the drive whether its DC bus is below the trip level (a condition, re-raised
    /// after Clear_Errors while it persists).
    pub fn set_undervoltage(&mut self, low: bool) {
        self.undervoltage = low;
        if low {
            self.disarm(DriveErrors::DC_BUS_UNDER_VOLTAGE);
        }
    }

    /// Handle one command addressed to this node at time `now_ns`. Returns false if the
    /// node is rebooting (the frame is not seen at all).
    pub fn handle(&mut self, now_ns: u64, cmd: Command) -> bool {
        if self.rebooting_until_ns.is_some() {
            return false;
        }
        self.counters.commands += 1;
        // ODrive feeds the axis watchdog on every CAN message addressed to the node.
        self.last_feed_ns = now_ns;
        match cmd {
            Command::SetAxisState(s) => self.request_state(now_ns, s),
            Command::SetControllerMode {
                control_mode,
                input_mode,
            } => match (control_mode, input_mode) {
                (ControlMode::TorqueControl, InputMode::Passthrough) => {
                    self.input_mode = InputModeConfig::Passthrough
                }
                (ControlMode::TorqueControl, InputMode::TorqueRamp) => {
                    self.input_mode = InputModeConfig::TorqueRamp
                }
                _ => self.counters.unsupported += 1,
            },
            Command::SetInputTorque(t) => {
                // A non-finite setpoint is ignored; the codec already refuses them on the wire.
                if t.is_finite() {
                    self.input_torque_nm = t;
                }
            }
            Command::SetLimits {
                vel_limit_turn_s,
                current_limit_a,
            } => {
                if vel_limit_turn_s.is_finite() && vel_limit_turn_s >= 0.0 {
                    self.vel_limit_turn_s = vel_limit_turn_s;
                }
                if current_limit_a.is_finite() && current_limit_a >= 0.0 {
                    self.current_limit_a = current_limit_a;
                }
            }
            Command::SetVelGain(g) => {
                // fw-v0.5.6 stores any float (`can_simple.cpp:327-330`); a non-finite or
                // negative gain is refused here (the codec refuses non-finite on the wire).
                if g.is_finite() && g >= 0.0 {
                    self.vel_gain_nm_per_turn_s = g;
                }
            }
            Command::Estop => self.disarm(DriveErrors::ESTOP_REQUESTED),
            Command::ClearErrors => {
                self.errors = DriveErrors::NONE;
                self.disarm_reason = DriveErrors::NONE;
                if self.procedure_result == ProcedureResult::Disarmed {
                    self.procedure_result = ProcedureResult::Success;
                }
                if self.undervoltage {
                    self.errors.insert(DriveErrors::DC_BUS_UNDER_VOLTAGE);
                }
            }
            Command::Reboot => {
                self.counters.reboots += 1;
                self.state = AxisState::Idle;
                self.torque_output_nm = 0.0;
                self.torque_setpoint_nm = 0.0;
                self.rebooting_until_ns = Some(now_ns + (self.cfg.reboot_time_s * 1e9) as u64);
            }
            Command::Other => {}
        }
        true
    }

    fn request_state(&mut self, now_ns: u64, s: AxisState) {
        // fw-v0.5.6 `axis.cpp:487`: a new request clears the last INVALID_STATE.
        self.errors = DriveErrors(self.errors.0 & !DriveErrors::INVALID_STATE.0);
        match s {
            AxisState::Undefined => {}
            AxisState::Idle => {
                if self.state != AxisState::Idle && self.procedure_result == ProcedureResult::Busy {
                    self.procedure_result = ProcedureResult::Success;
                }
                self.state = AxisState::Idle;
                self.torque_output_nm = 0.0;
                self.torque_setpoint_nm = 0.0;
            }
            AxisState::ClosedLoopControl if !self.calibrated => {
                // fw-v0.5.6 `axis.cpp:575-576, 587-588` (motor not calibrated); 0.6.x:
                // refused with NOT_CALIBRATED (unverified: closed firmware).
                self.counters.closed_loop_refused += 1;
                self.errors.insert(DriveErrors::INVALID_STATE);
                self.procedure_result = ProcedureResult::NotCalibrated;
                self.state = AxisState::Idle;
            }
            AxisState::ClosedLoopControl => {
                if !self.errors.is_empty() {
                    self.counters.closed_loop_refused += 1;
                    self.procedure_result = ProcedureResult::Disarmed;
                    self.state = AxisState::Idle;
                } else if self.state != AxisState::ClosedLoopControl {
                    self.state = AxisState::ClosedLoopControl;
                    self.procedure_result = ProcedureResult::Success;
                    // Entering closed loop: start from the present input, feed the watchdog.
                    self.torque_setpoint_nm = match self.input_mode {
                        InputModeConfig::Passthrough => self.input_torque_nm,
                        InputModeConfig::TorqueRamp => 0.0,
                    };
                    self.last_feed_ns = now_ns;
                }
            }
            AxisState::StartupSequence
            | AxisState::FullCalibrationSequence
            | AxisState::MotorCalibration
            | AxisState::EncoderOffsetCalibration => {
                if !self.errors.is_empty() {
                    self.procedure_result = ProcedureResult::Disarmed;
                    self.state = AxisState::Idle;
                } else {
                    self.state = s;
                    self.procedure_result = ProcedureResult::Busy;
                    self.torque_output_nm = 0.0;
                    self.busy_until_ns = now_ns + (CALIBRATION_TIME_S * 1e9) as u64;
                }
            }
            // index search, homing, lock-in spin, ...: not emulated
            _ => self.procedure_result = ProcedureResult::InvalidState,
        }
    }

    /// One service tick at `now_ns`, `dt_s` after the previous one: reboot completion,
    /// procedures, watchdog, overspeed, then the torque for the next interval. Returns the
    /// motor torque to apply, N·m (zero unless in closed loop).
    pub fn service(&mut self, now_ns: u64, dt_s: f64, sensors: &Sensors) -> f64 {
        if let Some(until) = self.rebooting_until_ns {
            if now_ns >= until {
                // Back from reboot: RAM settings from config, errors cleared, IDLE.
                let counters = self.counters;
                let undervoltage = self.undervoltage;
                *self = Drive::new(self.cfg);
                self.counters = counters;
                self.undervoltage = undervoltage;
                if undervoltage {
                    self.errors.insert(DriveErrors::DC_BUS_UNDER_VOLTAGE);
                }
                self.last_feed_ns = now_ns;
            } else {
                return 0.0;
            }
        }
        if self.procedure_result == ProcedureResult::Busy && now_ns >= self.busy_until_ns {
            self.state = AxisState::Idle;
            self.procedure_result = ProcedureResult::Success;
            // The simulated calibration always succeeds (kept until a reboot).
            self.calibrated = true;
        }
        let closed_loop = self.state == AxisState::ClosedLoopControl;
        if self.cfg.enable_watchdog
            && (closed_loop || self.cfg.watchdog_checked_in_every_state == Some(true))
        {
            let timeout_ns = (self.cfg.watchdog_timeout_s * 1e9) as u64;
            if now_ns.saturating_sub(self.last_feed_ns) > timeout_ns {
                // The firmware sets the bit on every loop while starved; count expiries.
                if !self.errors.contains(DriveErrors::WATCHDOG_TIMER_EXPIRED) {
                    self.counters.watchdog_expiries += 1;
                }
                self.disarm(DriveErrors::WATCHDOG_TIMER_EXPIRED);
                return 0.0;
            }
        }
        if !closed_loop {
            self.torque_output_nm = 0.0;
            return 0.0;
        }
        let vel = sensors.vel_estimate_turn_s;
        if self.cfg.enable_overspeed_error
            && vel.abs() > self.cfg.vel_limit_tolerance * self.vel_limit_turn_s
        {
            self.disarm(DriveErrors::VELOCITY_LIMIT_VIOLATION);
            return 0.0;
        }
        let t_lim = self.torque_limit_nm();
        self.torque_setpoint_nm = match self.input_mode {
            InputModeConfig::Passthrough => self.input_torque_nm,
            InputModeConfig::TorqueRamp => {
                let max_step = (dt_s * self.cfg.torque_ramp_rate_nm_s).abs();
                let step =
                    (self.input_torque_nm - self.torque_setpoint_nm).clamp(-max_step, max_step);
                self.torque_setpoint_nm + step
            }
        }
        .clamp(-t_lim, t_lim);
        let mut torque = self.torque_setpoint_nm;
        if self.cfg.enable_torque_mode_vel_limit {
            // fw-v0.5.6 `controller.cpp:137-141` (limitVel), applied in torque mode at
            // `:388-393`.
            let g = self.vel_gain_nm_per_turn_s;
            let t_max = (self.vel_limit_turn_s - vel) * g;
            let t_min = (-self.vel_limit_turn_s - vel) * g;
            // max/min rather than clamp: clamp panics if t_min > t_max, which cannot happen
            // for vel_limit >= 0, but a drive must never panic.
            torque = torque.min(t_max).max(t_min);
        }
        self.torque_output_nm = torque.clamp(-t_lim, t_lim);
        self.torque_output_nm
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn armed() -> Drive {
        let mut d = Drive::new(DriveConfig::default());
        d.handle(0, Command::SetAxisState(AxisState::ClosedLoopControl));
        assert_eq!(d.state(), AxisState::ClosedLoopControl);
        d
    }

    fn at_rest() -> Sensors {
        Sensors {
            bus_voltage_v: 24.0,
            ..Sensors::default()
        }
    }

    #[test]
    fn idle_produces_no_torque() {
        let mut d = Drive::new(DriveConfig::default());
        d.handle(0, Command::SetInputTorque(0.1));
        assert_eq!(d.service(1_000_000, 1e-3, &at_rest()), 0.0);
    }

    #[test]
    fn passthrough_torque_and_limit() {
        let mut d = armed();
        d.handle(0, Command::SetInputTorque(0.1));
        assert!((d.service(1_000_000, 1e-3, &at_rest()) - 0.1).abs() < 1e-12);
        d.handle(0, Command::SetInputTorque(5.0));
        let lim = 10.0 * 8.27 / 270.0;
        assert!((d.service(2_000_000, 1e-3, &at_rest()) - lim).abs() < 1e-12);
        d.handle(
            0,
            Command::SetLimits {
                vel_limit_turn_s: 2.0,
                current_limit_a: 1.0,
            },
        );
        assert!((d.service(3_000_000, 1e-3, &at_rest()) - lim / 10.0).abs() < 1e-12);
    }

    #[test]
    fn torque_fades_toward_vel_limit_and_brakes_beyond() {
        let mut d = armed();
        d.handle(0, Command::SetInputTorque(0.2));
        let s = |v| Sensors {
            vel_estimate_turn_s: v,
            ..at_rest()
        };
        // 1.5 turn/s: headroom (2 - 1.5)/6 = 0.0833 N*m < 0.2 requested.
        let t = d.service(1_000_000, 1e-3, &s(1.5));
        assert!((t - 0.5 / 6.0).abs() < 1e-9, "{t}");
        // Above the limit the torque turns negative (braking), still within the overspeed margin.
        let t = d.service(2_000_000, 1e-3, &s(2.2));
        assert!(t < 0.0, "{t}");
    }

    #[test]
    fn torque_ramp_slews_at_its_rate() {
        let mut d = Drive::new(DriveConfig {
            torque_ramp_rate_nm_s: 1.0,
            ..DriveConfig::default()
        });
        d.handle(
            0,
            Command::SetControllerMode {
                control_mode: ControlMode::TorqueControl,
                input_mode: InputMode::TorqueRamp,
            },
        );
        d.handle(0, Command::SetAxisState(AxisState::ClosedLoopControl));
        d.handle(0, Command::SetInputTorque(0.1));
        let mut t = 0.0;
        for k in 1..=50 {
            t = d.service(k * 1_000_000, 1e-3, &at_rest());
        }
        assert!((t - 0.05).abs() < 1e-9, "{t}");
        for k in 51..=200 {
            t = d.service(k * 1_000_000, 1e-3, &at_rest());
        }
        assert!((t - 0.1).abs() < 1e-9, "{t}");
    }

    #[test]
    fn closed_loop_refused_with_latched_error_until_cleared() {
        let mut d = armed();
        d.handle(0, Command::Estop);
        assert_eq!(d.state(), AxisState::Idle);
        assert!(d.errors().contains(DriveErrors::ESTOP_REQUESTED));
        assert_eq!(d.disarm_reason(), DriveErrors::ESTOP_REQUESTED);
        d.handle(1, Command::SetAxisState(AxisState::ClosedLoopControl));
        assert_eq!(d.state(), AxisState::Idle);
        assert_eq!(d.procedure_result(), ProcedureResult::Disarmed);
        assert_eq!(d.counters().closed_loop_refused, 1);
        d.handle(2, Command::ClearErrors);
        d.handle(3, Command::SetAxisState(AxisState::ClosedLoopControl));
        assert_eq!(d.state(), AxisState::ClosedLoopControl);
    }

    #[test]
    fn watchdog_expires_only_when_starved_in_closed_loop() {
        let cfg = DriveConfig {
            enable_watchdog: true,
            watchdog_timeout_s: 0.05,
            ..DriveConfig::default()
        };
        let mut d = Drive::new(cfg);
        // IDLE: no expiry even when starved.
        d.service(1_000_000_000, 1e-3, &at_rest());
        assert!(d.errors().is_empty());
        d.handle(
            1_000_000_000,
            Command::SetAxisState(AxisState::ClosedLoopControl),
        );
        d.service(1_050_000_000, 1e-3, &at_rest());
        assert_eq!(d.state(), AxisState::ClosedLoopControl);
        d.service(1_051_000_000, 1e-3, &at_rest());
        assert_eq!(d.state(), AxisState::Idle);
        assert!(d.errors().contains(DriveErrors::WATCHDOG_TIMER_EXPIRED));
        assert_eq!(d.errors().to_bits_v06(), 0x0100_0000);
        assert_eq!(d.errors().to_bits_v05(), 0x0000_0800);
    }

    #[test]
    fn reboot_goes_quiet_then_comes_back_idle_with_errors_cleared() {
        let mut d = armed();
        d.handle(
            0,
            Command::SetLimits {
                vel_limit_turn_s: 9.0,
                current_limit_a: 3.0,
            },
        );
        d.raise(DriveErrors::OVER_CURRENT);
        d.handle(10, Command::Reboot);
        assert!(d.is_rebooting());
        assert!(!d.handle(20, Command::ClearErrors));
        d.service(400_000_000, 1e-3, &at_rest());
        assert!(d.is_rebooting());
        d.service(500_000_010, 1e-3, &at_rest());
        assert!(!d.is_rebooting());
        assert_eq!(d.state(), AxisState::Idle);
        assert!(d.errors().is_empty());
        assert_eq!(d.vel_limit_turn_s(), 2.0);
        assert_eq!(d.counters().reboots, 1);
    }

    #[test]
    fn calibration_is_busy_then_idle_success_and_unknown_states_refused() {
        let mut d = Drive::new(DriveConfig::default());
        d.handle(0, Command::SetAxisState(AxisState::FullCalibrationSequence));
        assert_eq!(d.procedure_result(), ProcedureResult::Busy);
        d.service(100_000_000, 1e-3, &at_rest());
        assert_eq!(d.state(), AxisState::FullCalibrationSequence);
        d.service(200_000_000, 1e-3, &at_rest());
        assert_eq!(d.state(), AxisState::Idle);
        assert_eq!(d.procedure_result(), ProcedureResult::Success);
        d.handle(0, Command::SetAxisState(AxisState::Homing));
        assert_eq!(d.procedure_result(), ProcedureResult::InvalidState);
        assert_eq!(d.state(), AxisState::Idle);
    }

    #[test]
    fn overspeed_trips_velocity_limit_violation() {
        let mut d = armed();
        let s = Sensors {
            vel_estimate_turn_s: 2.5,
            ..at_rest()
        };
        d.service(1_000_000, 1e-3, &s);
        assert_eq!(d.state(), AxisState::Idle);
        assert!(d.errors().contains(DriveErrors::VELOCITY_LIMIT_VIOLATION));
    }

    #[test]
    fn undervoltage_re_trips_after_clear_while_bus_is_low() {
        let mut d = armed();
        d.set_undervoltage(true);
        assert_eq!(d.state(), AxisState::Idle);
        d.handle(0, Command::ClearErrors);
        assert!(d.errors().contains(DriveErrors::DC_BUS_UNDER_VOLTAGE));
        d.set_undervoltage(false);
        d.handle(0, Command::ClearErrors);
        assert!(d.errors().is_empty());
    }
}
