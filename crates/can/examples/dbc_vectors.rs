//! Test vectors for the DBC cross-check (`tests/dbc/check_dbc.py`).
//!
//! Encodes one frame of every CANSimple message (node 0, firmware 0.6.x) and every telemetry
//! frame with this crate's codec, writes them as a `candump -L` log, and writes what each
//! signal must decode to (with the tolerance the scaling allows) as JSON. An independent DBC
//! parser (Python cantools) then decodes the log with `dbc/vscreen.dbc` and compares.
//!
//! ```text
//! cargo run -p vscreen-can --example dbc_vectors -- target/dbc-vectors
//! python3 tests/dbc/check_dbc.py dbc/vscreen.dbc target/dbc-vectors
//! ```

use std::io::Write;
use std::path::PathBuf;
use vscreen_can::candump::CaptureWriter;
use vscreen_can::cansimple::{
    axis_error_v0_6 as ae, encode, AxisError, AxisState, CmdId, ControlMode, EncoderCount,
    EncoderEstimates, Heartbeat, InputMode, Limits, Message, NodeId, RebootAction, Version,
};
use vscreen_can::telemetry::{self as t, TelemetryKind};
use vscreen_can::Frame;

struct Vector {
    frame: Frame,
    message: &'static str,
    /// (signal, expected physical value, allowed |error|)
    signals: Vec<(&'static str, f64, f64)>,
}

fn exact(pairs: &[(&'static str, f64)]) -> Vec<(&'static str, f64, f64)> {
    pairs.iter().map(|&(n, v)| (n, v, 0.0)).collect()
}

fn cansimple_vectors() -> Vec<Vector> {
    let n = NodeId::ZERO;
    let mut v = Vec::new();
    let mut push = |m: Message, signals: Vec<(&'static str, f64, f64)>| {
        v.push(Vector {
            frame: encode(n, &m),
            message: m.cmd().name(),
            signals,
        })
    };
    push(
        Message::Version(Version {
            protocol_version: 2,
            hw_version_major: 4,
            hw_version_minor: 4,
            hw_version_variant: 58,
            fw_version_major: 0,
            fw_version_minor: 6,
            fw_version_revision: 11,
            fw_version_unreleased: 1,
        }),
        exact(&[
            ("Protocol_Version", 2.0),
            ("Hw_Version_Major", 4.0),
            ("Hw_Version_Minor", 4.0),
            ("Hw_Version_Variant", 58.0),
            ("Fw_Version_Major", 0.0),
            ("Fw_Version_Minor", 6.0),
            ("Fw_Version_Revision", 11.0),
            ("Fw_Version_Unreleased", 1.0),
        ]),
    );
    push(
        Message::Heartbeat(Heartbeat {
            axis_error: ae::WATCHDOG_TIMER_EXPIRED | ae::ESTOP_REQUESTED | ae::DRV_FAULT,
            axis_state: AxisState::ClosedLoopControl,
            procedure_result: 3,
            trajectory_done: true,
        }),
        exact(&[
            ("Axis_Error", (0x0300_0020u32) as f64),
            ("Axis_State", 8.0),
            ("Procedure_Result", 3.0),
            ("Trajectory_Done_Flag", 1.0),
        ]),
    );
    push(Message::Estop, vec![]);
    push(
        Message::Error {
            active_errors: AxisError(0x0100_0040),
            disarm_reason: AxisError(0x8000_1000),
        },
        exact(&[
            ("Active_Errors", 0x0100_0040u32 as f64),
            ("Disarm_Reason", 0x8000_1000u32 as f64),
        ]),
    );
    push(
        Message::SetAxisState(AxisState::ClosedLoopControl),
        exact(&[("Axis_Requested_State", 8.0)]),
    );
    let pos = -1.234_567_f32;
    let vel = 37.518_f32;
    push(
        Message::EncoderEstimates(EncoderEstimates {
            pos_turns: pos,
            vel_turns_s: vel,
        }),
        exact(&[("Pos_Estimate", pos as f64), ("Vel_Estimate", vel as f64)]),
    );
    // 0.5.x only, but the layout is dialect-free: a wrapped (negative) linear count.
    push(
        Message::EncoderCount(EncoderCount {
            shadow_count: -123_456_789,
            count_in_cpr: 16_383,
        }),
        exact(&[("Shadow_Count", -123_456_789.0), ("Count_In_CPR", 16_383.0)]),
    );
    push(
        Message::SetControllerMode {
            control_mode: ControlMode::TorqueControl,
            input_mode: InputMode::TorqueRamp,
        },
        exact(&[("Control_Mode", 1.0), ("Input_Mode", 6.0)]),
    );
    push(
        Message::set_input_torque(0.05),
        exact(&[("Input_Torque", 0.05_f32 as f64)]),
    );
    push(
        Message::SetLimits(Limits {
            vel_limit_turns_s: 50.25,
            current_limit_a: 10.7,
        }),
        exact(&[
            ("Velocity_Limit", 50.25),
            ("Current_Limit", 10.7_f32 as f64),
        ]),
    );
    push(
        Message::Iq {
            iq_setpoint_a: 1.5,
            iq_measured_a: -1.337,
        },
        exact(&[("Iq_Setpoint", 1.5), ("Iq_Measured", -1.337_f32 as f64)]),
    );
    push(
        Message::Reboot(RebootAction::SaveConfiguration),
        exact(&[("Action", 1.0)]),
    );
    push(
        Message::BusVoltageCurrent {
            bus_voltage_v: 24.3,
            bus_current_a: -0.7,
        },
        exact(&[
            ("Bus_Voltage", 24.3_f32 as f64),
            ("Bus_Current", -0.7_f32 as f64),
        ]),
    );
    push(
        Message::ClearErrors { identify: true },
        exact(&[("Identify", 1.0)]),
    );
    push(
        Message::SetVelGains {
            vel_gain_nm_per_turn_s: 0.166_666_7,
            vel_integrator_gain_nm_per_turn: 0.333_333_3,
        },
        exact(&[
            ("Vel_Gain", 0.166_666_7_f32 as f64),
            ("Vel_Integrator_Gain", 0.333_333_3_f32 as f64),
        ]),
    );
    push(Message::EnterDfuMode, vec![]);
    push(
        Message::Torques {
            torque_target_nm: 0.05,
            torque_estimate_nm: -0.0487,
        },
        exact(&[
            ("Torque_Target", 0.05_f32 as f64),
            ("Torque_Estimate", -0.0487_f32 as f64),
        ]),
    );
    for cmd in [
        CmdId::GetEncoderEstimates,
        CmdId::GetEncoderCount,
        CmdId::Heartbeat,
        CmdId::GetTorques,
    ] {
        push(Message::Request(cmd), vec![]);
    }
    v
}

fn telemetry_vectors() -> Vec<Vector> {
    let half = |res: f64| res / 2.0 + 1e-12;
    let m = t::PlatformMotion {
        z_m: 0.012_345_6,
        alpha_rad: -0.203_04,
        beta_rad: -0.431_17,
        zd_m_s: 1.234_56,
        alphad_rad_s: -12.345_6,
        betad_rad_s: 3.210_9,
        peak_acc_g: 7.512_3,
    };
    let [pose, rates] = t::encode_platform(&m);
    let c = t::CrankState {
        q_rad: 2.5,
        qd_rad_s: -150.123,
        qdd_pred_rad_s2: 1234.4,
        residual_rad: -0.001_23,
    };
    let ls = t::LoopState {
        state_code: 4,
        fault_code: 17,
        jitter_p99_us: 42.3,
    };
    let lc = t::LoopCounters {
        tick_count: 3_000_123_456,
        overrun_count: 77,
    };
    let tq = t::TorqueTelemetry {
        torque_command_nm: 0.049_876_4,
        torque_limit_nm: -1.25,
    };
    vec![
        Vector {
            frame: pose,
            message: TelemetryKind::PlatformPose.name(),
            signals: vec![
                ("Z", m.z_m, half(t::Z_RES_M)),
                ("Alpha", m.alpha_rad, half(t::ANGLE_RES_RAD)),
                ("Beta", m.beta_rad, half(t::ANGLE_RES_RAD)),
                ("Peak_Acc", m.peak_acc_g, half(t::PEAK_ACC_RES_G)),
            ],
        },
        Vector {
            frame: rates,
            message: TelemetryKind::PlatformRates.name(),
            signals: vec![
                ("Zd", m.zd_m_s, half(t::ZD_RES_M_S)),
                ("Alphad", m.alphad_rad_s, half(t::ANGLE_RATE_RES_RAD_S)),
                ("Betad", m.betad_rad_s, half(t::ANGLE_RATE_RES_RAD_S)),
            ],
        },
        Vector {
            frame: t::encode_crank(&c),
            message: TelemetryKind::CrankState.name(),
            signals: vec![
                ("Q", c.q_rad, half(t::Q_RES_RAD)),
                ("Qd", c.qd_rad_s, half(t::QD_RES_RAD_S)),
                ("Qdd_Pred", c.qdd_pred_rad_s2, half(t::QDD_RES_RAD_S2)),
                ("Residual", c.residual_rad, half(t::RESIDUAL_RES_RAD)),
            ],
        },
        Vector {
            frame: t::encode_loop_state(&ls),
            message: TelemetryKind::LoopState.name(),
            signals: vec![
                ("State", 4.0, 0.0),
                ("Fault", 17.0, 0.0),
                ("Jitter_P99", ls.jitter_p99_us, 0.5),
            ],
        },
        Vector {
            frame: t::encode_loop_counters(&lc),
            message: TelemetryKind::LoopCounters.name(),
            signals: vec![
                ("Tick_Count", lc.tick_count as f64, 0.0),
                ("Overrun_Count", 77.0, 0.0),
            ],
        },
        Vector {
            frame: t::encode_torque(&tq),
            message: TelemetryKind::Torque.name(),
            signals: vec![
                (
                    "Torque_Command",
                    tq.torque_command_nm,
                    half(t::TORQUE_RES_NM),
                ),
                ("Torque_Limit", tq.torque_limit_nm, half(t::TORQUE_RES_NM)),
            ],
        },
    ]
}

fn main() -> std::io::Result<()> {
    let dir = PathBuf::from(
        std::env::args()
            .nth(1)
            .unwrap_or_else(|| "target/dbc-vectors".into()),
    );
    std::fs::create_dir_all(&dir)?;
    let vectors: Vec<Vector> = cansimple_vectors()
        .into_iter()
        .chain(telemetry_vectors())
        .collect();
    let log_path = dir.join("vectors.log");
    let mut w = CaptureWriter::create(&log_path)?;
    let mut expected = Vec::new();
    for (i, v) in vectors.iter().enumerate() {
        w.write(
            1_700_000_000_000_000_000 + i as u64 * 1_000_000,
            "vcan0",
            &v.frame,
        )?;
        let signals: serde_json::Map<String, serde_json::Value> = v
            .signals
            .iter()
            .map(|(n, val, tol)| (n.to_string(), serde_json::json!([val, tol])))
            .collect();
        expected.push(serde_json::json!({
            "line": i + 1,
            "message": v.message,
            "rtr": v.frame.is_remote(),
            "signals": signals,
        }));
    }
    w.flush()?;
    let json_path = dir.join("expected.json");
    let mut f = std::fs::File::create(&json_path)?;
    writeln!(f, "{}", serde_json::to_string_pretty(&expected)?)?;
    println!(
        "wrote {} frames to {} and expectations to {}",
        vectors.len(),
        log_path.display(),
        json_path.display()
    );
    Ok(())
}
