//! Which drive setting a fault most likely points at, per firmware line.
//!
//! A drive that was not set up as the README's settings table says fails in a few
//! typical ways, and "arming timed out" alone sends the operator looking in the wrong
//! place. When a fault latches, [`missing_setting`] looks at what the loop saw (which
//! encoder streams arrived, the drive's last heartbeat, the state the loop was in) and
//! names the setting to check, in that firmware's spelling; the loop logs it with the
//! fault. Pure and allocation-free (static text).
//!
//! Sources: fw-v0.5.6 `Firmware/odrive-interface.yaml` (`axis.config.can.*_rate_ms`
//! :601-607, `motor.config.pre_calibrated` :843, `encoder.config.pre_calibrated` :1325,
//! `use_index` :1302), `encoder.cpp:130-137` (`check_pre_calibrated`: an incremental
//! encoder without a found index gets `pre_calibrated = false` at every boot),
//! `axis.cpp:572-588` (closed loop with an uncalibrated motor: INVALID_STATE),
//! `encoder.cpp:836-839` (no phase until the encoder is ready: the motor then fails with
//! UNKNOWN_PHASE_ESTIMATE, odrive-interface.yaml:769). The 0.6.x names
//! (`encoder_msg_rate_ms`, `heartbeat_msg_rate_ms`, `motor.config.phase_resistance_valid`,
//! `phase_inductance_valid`, `commutation_mapper.config.offset_valid`) are from the 0.6.10
//! endpoint list the issue quotes; 0.6's firmware is closed, so they are not checked
//! against sources here.

use crate::can::cansimple::{axis_error_v0_5 as e05, axis_error_v0_6 as e06, ProtocolVersion};
use crate::control::core::{DriveState, Heartbeat};
use crate::control::estimator::CrankEstimator;
use crate::control::fault::FaultCode;
use crate::control::safety::SafetyState;

/// The setting `fault` most likely points at, or `None` when it is no setting's
/// (overspeed while running, a residual, bus-off, ...). `before` is the loop's state
/// before the fault latched, `hb` the drive's last heartbeat.
pub fn missing_setting(
    fault: FaultCode,
    before: SafetyState,
    protocol: ProtocolVersion,
    hb: Option<Heartbeat>,
    est: &CrankEstimator,
) -> Option<&'static str> {
    use ProtocolVersion::{V0_5, V0_6};
    match (fault, protocol) {
        (FaultCode::EncoderSilent, V0_5) => Some(match (est.last_count_rx_ns(), est.last_velocity_rx_ns()) {
            (None, Some(_)) => {
                "no Get_Encoder_Count (0x0A) from the drive: on firmware 0.5.x the crank angle comes from its \
                 counts; set axis0.config.can.encoder_count_rate_ms = 1 (bus.encoder_count_msg_rate_ms)"
            }
            (_, None) => {
                "no Get_Encoder_Estimates from the drive: set axis0.config.can.encoder_rate_ms = 1 \
                 (firmware 0.5.x; factory 10), and check axis0.config.can.node_id and the bitrate"
            }
            _ => {
                "encoder frames slower than faults.encoder_silent_periods allows: set \
                 axis0.config.can.encoder_rate_ms = 1 and encoder_count_rate_ms = 1 (firmware 0.5.x)"
            }
        }),
        (FaultCode::EncoderSilent, V0_6) => Some(if est.last_rx_ns().is_none() {
            "no Get_Encoder_Estimates from the drive: set axis0.config.can.encoder_msg_rate_ms = 1 \
             (firmware 0.6.x; factory 10), and check axis0.config.can.node_id and the bitrate"
        } else {
            "encoder frames slower than faults.encoder_silent_periods allows: set \
             axis0.config.can.encoder_msg_rate_ms = 1 (firmware 0.6.x)"
        }),
        (FaultCode::HeartbeatLost, _) if hb.is_none() => Some(match protocol {
            V0_5 => {
                "no heartbeat from the drive at all: check axis0.config.can.node_id = drive.node_id, \
                 the CAN bitrate, and axis0.config.can.heartbeat_rate_ms = 10 (firmware 0.5.x)"
            }
            V0_6 => {
                "no heartbeat from the drive at all: check axis0.config.can.node_id = drive.node_id, \
                 the CAN bitrate, and axis0.config.can.heartbeat_msg_rate_ms = 10 (firmware 0.6.x)"
            }
        }),
        (FaultCode::HeartbeatLost, V0_5) => Some(
            "heartbeats further apart than faults.heartbeat_timeout_s: set \
             axis0.config.can.heartbeat_rate_ms = 10 (firmware 0.5.x; factory 100), or the drive \
             rebooted or left the bus",
        ),
        (FaultCode::HeartbeatLost, V0_6) => Some(
            "heartbeats further apart than faults.heartbeat_timeout_s: set \
             axis0.config.can.heartbeat_msg_rate_ms = 10 (firmware 0.6.x; factory 100), or the drive \
             rebooted or left the bus",
        ),
        (FaultCode::ArmingTimeout, V0_5) => Some(
            "the drive never reported CLOSED_LOOP_CONTROL: calibrate, then set \
             axis0.motor.config.pre_calibrated = True and axis0.encoder.config.pre_calibrated = True \
             and save; an incremental encoder without index loses pre_calibrated at every boot on \
             firmware 0.5.x (encoder.cpp:130-137): use its index (encoder.config.use_index = True and \
             an index search at start-up) or axis0.config.startup_encoder_offset_calibration = True",
        ),
        (FaultCode::ArmingTimeout, V0_6) => Some(
            "the drive never reported CLOSED_LOOP_CONTROL: run a full calibration and save, so that \
             axis0.config.motor.phase_resistance_valid, phase_inductance_valid and \
             axis0.commutation_mapper.config.offset_valid are True (firmware 0.6.x)",
        ),
        (FaultCode::AxisError(bits), V0_5) if before == SafetyState::Arming => {
            if bits & e05::INVALID_STATE.bits() != 0 {
                Some(
                    "the drive refused closed loop (INVALID_STATE): its motor is not calibrated; \
                     calibrate and set axis0.motor.config.pre_calibrated = True (firmware 0.5.x, \
                     axis.cpp:572-588)",
                )
            } else if bits & e05::MOTOR_FAILED.bits() != 0 {
                Some(
                    "the motor failed on entering closed loop: most likely its encoder is not ready \
                     (UNKNOWN_PHASE_ESTIMATE): an incremental encoder without index loses \
                     pre_calibrated at every boot on firmware 0.5.x (encoder.cpp:130-137); use the \
                     index or axis0.config.startup_encoder_offset_calibration = True",
                )
            } else {
                None
            }
        }
        (FaultCode::AxisError(bits), V0_6) if before == SafetyState::Arming => {
            if bits & (e06::MISSING_ESTIMATE.bits() | e06::CALIBRATION_ERROR.bits()) != 0 {
                Some(
                    "the drive has no valid estimate or calibration: run a full calibration and save \
                     (axis0.commutation_mapper.config.offset_valid, motor phase_resistance_valid, \
                     phase_inductance_valid; firmware 0.6.x)",
                )
            } else if bits & e06::BAD_CONFIG.bits() != 0 {
                Some("the drive reports BAD_CONFIG: check its configuration with odrivetool")
            } else {
                None
            }
        }
        // A drive that stops reporting closed loop by itself with its watchdog's error:
        // the timeout is shorter than the loop's frame spacing allows.
        (FaultCode::AxisError(bits), _)
            if hb.is_some_and(|h| h.watchdog_only && h.state != DriveState::ClosedLoop)
                && matches!(before, SafetyState::Running | SafetyState::Stopping)
                && bits != 0 =>
        {
            Some(
                "the drive's watchdog expired while running: axis0.config.watchdog_timeout must be \
                 well above the loop period and the bus's worst delay (0.05 s is the documented value)",
            )
        }
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::estimator::{EncoderCountSample, EncoderSample};
    use crate::control::params::EncoderConfig;

    fn hb(state: DriveState, bits: u32, watchdog_only: bool) -> Option<Heartbeat> {
        Some(Heartbeat {
            state,
            axis_error: bits,
            watchdog_only,
            rx_ns: 1,
        })
    }

    #[test]
    fn silent_encoder_on_0_5_names_the_count_rate_when_only_counts_are_missing() {
        let mut est = CrankEstimator::new(EncoderConfig::default());
        est.on_velocity(0.0, 5);
        let h = missing_setting(
            FaultCode::EncoderSilent,
            SafetyState::Idle,
            ProtocolVersion::V0_5,
            None,
            &est,
        )
        .unwrap();
        assert!(h.contains("encoder_count_rate_ms = 1"), "{h}");
        // Nothing at all: the estimates' rate (0.5 spelling).
        let none = CrankEstimator::new(EncoderConfig::default());
        let h = missing_setting(
            FaultCode::EncoderSilent,
            SafetyState::Idle,
            ProtocolVersion::V0_5,
            None,
            &none,
        )
        .unwrap();
        assert!(h.contains("axis0.config.can.encoder_rate_ms = 1"), "{h}");
        // 0.6: its spelling.
        let h = missing_setting(
            FaultCode::EncoderSilent,
            SafetyState::Idle,
            ProtocolVersion::V0_6,
            None,
            &none,
        )
        .unwrap();
        assert!(h.contains("encoder_msg_rate_ms = 1"), "{h}");
        // Both streams seen: too slow.
        let mut both = CrankEstimator::new(EncoderConfig::default());
        both.on_velocity(0.0, 5);
        both.on_count(EncoderCountSample {
            shadow_count: 0,
            count_in_cpr: 0,
            rx_ns: 5,
        })
        .unwrap();
        let h = missing_setting(
            FaultCode::EncoderSilent,
            SafetyState::Running,
            ProtocolVersion::V0_5,
            None,
            &both,
        )
        .unwrap();
        assert!(h.contains("slower than"), "{h}");
        let mut six = CrankEstimator::new(EncoderConfig::default());
        six.on_sample(EncoderSample {
            pos_turns: 0.0,
            vel_turns_s: 0.0,
            rx_ns: 1,
        });
        let h = missing_setting(
            FaultCode::EncoderSilent,
            SafetyState::Running,
            ProtocolVersion::V0_6,
            None,
            &six,
        )
        .unwrap();
        assert!(
            h.contains("slower than") && h.contains("encoder_msg_rate_ms"),
            "{h}"
        );
    }

    #[test]
    fn arming_failures_name_the_pre_calibration_settings_per_firmware() {
        let est = CrankEstimator::new(EncoderConfig::default());
        let idle = hb(DriveState::Idle, 0, false);
        let t5 = missing_setting(
            FaultCode::ArmingTimeout,
            SafetyState::Arming,
            ProtocolVersion::V0_5,
            idle,
            &est,
        )
        .unwrap();
        assert!(
            t5.contains("encoder.config.pre_calibrated") && t5.contains("use_index"),
            "{t5}"
        );
        assert!(t5.contains("encoder.cpp:130-137"), "{t5}");
        let t6 = missing_setting(
            FaultCode::ArmingTimeout,
            SafetyState::Arming,
            ProtocolVersion::V0_6,
            idle,
            &est,
        )
        .unwrap();
        assert!(
            t6.contains("offset_valid") && !t6.contains("pre_calibrated"),
            "{t6}"
        );
        // 0.5.x INVALID_STATE (0x1) while arming: the motor calibration.
        let inv = missing_setting(
            FaultCode::AxisError(0x1),
            SafetyState::Arming,
            ProtocolVersion::V0_5,
            hb(DriveState::Idle, 0x1, false),
            &est,
        )
        .unwrap();
        assert!(inv.contains("motor.config.pre_calibrated"), "{inv}");
        // 0.5.x MOTOR_FAILED (0x40) on entering closed loop: the encoder not ready.
        let mf = missing_setting(
            FaultCode::AxisError(0x40),
            SafetyState::Arming,
            ProtocolVersion::V0_5,
            hb(DriveState::Idle, 0x40, false),
            &est,
        )
        .unwrap();
        assert!(mf.contains("UNKNOWN_PHASE_ESTIMATE"), "{mf}");
        // Not a setting: overspeed while running, a residual.
        for f in [FaultCode::Overspeed, FaultCode::ModelResidual] {
            assert_eq!(
                missing_setting(f, SafetyState::Running, ProtocolVersion::V0_5, idle, &est),
                None
            );
        }
        // No heartbeat at all: the node id and bitrate, and the heartbeat rate's spelling.
        let h = missing_setting(
            FaultCode::HeartbeatLost,
            SafetyState::Idle,
            ProtocolVersion::V0_5,
            None,
            &est,
        )
        .unwrap();
        assert!(
            h.contains("node_id") && h.contains("heartbeat_rate_ms = 10"),
            "{h}"
        );
    }
}
