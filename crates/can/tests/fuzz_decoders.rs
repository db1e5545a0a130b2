//! Fuzzing the decoders: they must be total (never panic, whatever the frame) and the codecs
//! must round-trip every valid message.
//!
//! Two layers: proptest (shrinking, random structure) and a plain seeded loop over
//! 1,000,000 random frames through every decoder, which is what CI relies on for volume
//! (a few seconds even in the unoptimized test profile).

use proptest::prelude::*;
use vscreen_can::cansimple::{
    self, AxisError, AxisState, CmdId, ControlMode, EncoderEstimates, Heartbeat, HeartbeatV05,
    InputMode, Limits, Message, NodeId, ProtocolVersion, RebootAction, Version,
};
use vscreen_can::telemetry;
use vscreen_can::{candump, CanId, Frame};

const VERSIONS: [ProtocolVersion; 2] = [ProtocolVersion::V0_5, ProtocolVersion::V0_6];

/// Decode, and if that works, the re-encoded frame must decode to the same message.
fn check_cansimple(f: &Frame) -> bool {
    let mut ok = false;
    for v in VERSIONS {
        if let Ok((node, msg)) = cansimple::decode(f, v) {
            let again = cansimple::decode(&cansimple::encode(node, &msg), v);
            assert_eq!(again, Ok((node, msg)), "re-encode of {f:?} under {v:?}");
            ok = true;
        }
    }
    ok
}

/// Encode a decoded telemetry value again, as the controller would.
fn reencode_telemetry(t: &telemetry::Telemetry) -> Frame {
    use telemetry::Telemetry as T;
    match *t {
        T::PlatformPose {
            z_m,
            alpha_rad,
            beta_rad,
            peak_acc_g,
        } => telemetry::encode_platform(&telemetry::PlatformMotion {
            z_m,
            alpha_rad,
            beta_rad,
            peak_acc_g,
            ..Default::default()
        })[0],
        T::PlatformRates {
            zd_m_s,
            alphad_rad_s,
            betad_rad_s,
        } => telemetry::encode_platform(&telemetry::PlatformMotion {
            zd_m_s,
            alphad_rad_s,
            betad_rad_s,
            ..Default::default()
        })[1],
        T::CrankState(c) => telemetry::encode_crank(&c),
        T::LoopState(s) => telemetry::encode_loop_state(&s),
        T::LoopCounters(c) => telemetry::encode_loop_counters(&c),
        T::Torque(t) => telemetry::encode_torque(&t),
    }
}

fn check_telemetry(f: &Frame) -> bool {
    match telemetry::decode(f) {
        Ok(t) => {
            // Scaled values re-encode to the same bytes (quantization is idempotent, the
            // invalid sentinels decode to NaN and encode back to the sentinel).
            let kind = telemetry::TelemetryKind::from_id(f.id()).expect("decoded => known id");
            assert_eq!(f.dlc(), kind.data_len());
            let again = reencode_telemetry(&t);
            assert_eq!(
                again.id(),
                f.id(),
                "re-encode of {f:?} ({t:?}) changes the id"
            );
            assert_eq!(
                again.data(),
                f.data(),
                "re-encode of {f:?} ({t:?}) changes the bytes"
            );
            true
        }
        Err(_) => false,
    }
}

fn arb_frame() -> impl Strategy<Value = Frame> {
    let id = prop_oneof![
        (0u16..=0x7FF).prop_map(CanId::Standard),
        (0u32..=0x1FFF_FFFF).prop_map(CanId::Extended),
        // Bias toward the interesting ranges: telemetry ids and small standard ids.
        (0u32..=0x1FF).prop_map(|k| CanId::Extended(telemetry::TELEMETRY_BASE_ID | k)),
        (0u16..=0x3F).prop_map(CanId::Standard),
    ];
    (id, any::<bool>(), 0u8..=8, any::<[u8; 8]>()).prop_map(|(id, rtr, dlc, data)| {
        if rtr {
            Frame::remote(id, dlc).unwrap()
        } else {
            Frame::new(id, &data[..dlc as usize]).unwrap()
        }
    })
}

fn finite_f32() -> impl Strategy<Value = f32> {
    prop_oneof![
        any::<f32>().prop_filter("finite", |v| v.is_finite()),
        -1.0e3f32..1.0e3f32,
    ]
}

fn arb_axis_state() -> impl Strategy<Value = AxisState> {
    // 5 is defined by neither firmware (see AxisState).
    (0u8..=14)
        .prop_filter("5 is undefined", |v| *v != 5)
        .prop_map(|v| AxisState::try_from(v).unwrap())
}

fn arb_message() -> impl Strategy<Value = Message> {
    prop_oneof![
        prop::sample::select(
            CmdId::ALL
                .iter()
                .copied()
                .filter(|c| c.is_requestable())
                .collect::<Vec<_>>()
        )
        .prop_map(Message::Request),
        any::<[u8; 8]>().prop_map(|b| Message::Version(Version {
            protocol_version: b[0],
            hw_version_major: b[1],
            hw_version_minor: b[2],
            hw_version_variant: b[3],
            fw_version_major: b[4],
            fw_version_minor: b[5],
            fw_version_revision: b[6],
            fw_version_unreleased: b[7],
        })),
        (any::<u32>(), arb_axis_state(), any::<u8>(), any::<bool>()).prop_map(|(e, s, p, t)| {
            Message::Heartbeat(Heartbeat {
                axis_error: AxisError(e),
                axis_state: s,
                procedure_result: p,
                trajectory_done: t,
            })
        }),
        (any::<u32>(), arb_axis_state(), any::<[bool; 4]>()).prop_map(|(e, s, f)| {
            Message::HeartbeatV05(HeartbeatV05 {
                axis_error: AxisError(e),
                axis_state: s,
                motor_error_flag: f[0],
                encoder_error_flag: f[1],
                controller_error_flag: f[2],
                trajectory_done: f[3],
            })
        }),
        Just(Message::Estop),
        (any::<u32>(), any::<u32>()).prop_map(|(a, d)| Message::Error {
            active_errors: AxisError(a),
            disarm_reason: AxisError(d),
        }),
        any::<u64>().prop_map(|m| Message::MotorErrorV05 { motor_error: m }),
        arb_axis_state().prop_map(Message::SetAxisState),
        (finite_f32(), finite_f32()).prop_map(|(p, v)| Message::EncoderEstimates(
            EncoderEstimates {
                pos_turns: p,
                vel_turns_s: v
            }
        )),
        (any::<i32>(), any::<i32>()).prop_map(|(s, c)| Message::EncoderCount(
            cansimple::EncoderCount {
                shadow_count: s,
                count_in_cpr: c
            }
        )),
        (finite_f32(), finite_f32()).prop_map(|(g, i)| Message::SetVelGains {
            vel_gain_nm_per_turn_s: g,
            vel_integrator_gain_nm_per_turn: i
        }),
        Just(Message::EnterDfuMode),
        (0u8..=3, 0u8..=8).prop_map(|(c, i)| Message::SetControllerMode {
            control_mode: ControlMode::try_from(c).unwrap(),
            input_mode: InputMode::try_from(i).unwrap(),
        }),
        finite_f32().prop_map(|t| Message::SetInputTorque { torque_nm: t }),
        (finite_f32(), finite_f32()).prop_map(|(v, c)| Message::SetLimits(Limits {
            vel_limit_turns_s: v,
            current_limit_a: c
        })),
        (finite_f32(), finite_f32()).prop_map(|(s, m)| Message::Iq {
            iq_setpoint_a: s,
            iq_measured_a: m
        }),
        (0u8..=2).prop_map(|a| Message::Reboot(RebootAction::try_from(a).unwrap())),
        (finite_f32(), finite_f32()).prop_map(|(v, c)| Message::BusVoltageCurrent {
            bus_voltage_v: v,
            bus_current_a: c
        }),
        any::<bool>().prop_map(|i| Message::ClearErrors { identify: i }),
        (finite_f32(), finite_f32()).prop_map(|(a, b)| Message::Torques {
            torque_target_nm: a,
            torque_estimate_nm: b
        }),
    ]
}

/// The firmware version whose decoder reads `m` back as `m`.
fn version_of(m: &Message) -> Vec<ProtocolVersion> {
    match m {
        Message::HeartbeatV05(_) | Message::MotorErrorV05 { .. } | Message::EncoderCount(_) => {
            vec![ProtocolVersion::V0_5]
        }
        Message::Heartbeat(_)
        | Message::Error { .. }
        | Message::Version(_)
        | Message::Torques { .. }
        | Message::EnterDfuMode => vec![ProtocolVersion::V0_6],
        Message::Request(c) if !c.exists_in(ProtocolVersion::V0_5) => {
            vec![ProtocolVersion::V0_6]
        }
        Message::Request(c) if !c.exists_in(ProtocolVersion::V0_6) => {
            vec![ProtocolVersion::V0_5]
        }
        _ => VERSIONS.to_vec(),
    }
}

proptest! {
    // 1,000 cases per property keeps this file at a few seconds in the test profile; the seeded
    // loop below provides the volume.
    #![proptest_config(ProptestConfig {
        cases: 1_000,
        failure_persistence: None,
        ..ProptestConfig::default()
    })]

    #[test]
    fn decoders_never_panic_and_reencode_consistently(f in arb_frame()) {
        check_cansimple(&f);
        check_telemetry(&f);
        let line = candump::format_line(1_234_567_890_123_456_000, "vcan0", &f);
        let (ts, iface, back) = candump::parse_line(&line).unwrap();
        prop_assert_eq!(ts, 1_234_567_890_123_456_000);
        prop_assert_eq!(iface, "vcan0");
        prop_assert_eq!(back, f);
    }

    #[test]
    fn every_valid_message_round_trips(m in arb_message(), node in 0u8..=63) {
        let node = NodeId::new(node).unwrap();
        let f = cansimple::try_encode(node, &m).unwrap();
        for v in version_of(&m) {
            prop_assert_eq!(cansimple::decode(&f, v), Ok((node, m)));
        }
    }

    #[test]
    fn candump_parser_is_total(s in "\\PC{0,60}") {
        let _ = candump::parse_line(&s);
    }

    #[test]
    fn candump_parser_is_total_near_valid(
        id in "[0-9A-Fa-f]{0,9}", sep in "#{0,2}", data in "[0-9A-Fa-fR._]{0,20}"
    ) {
        let _ = candump::parse_line(&format!("(1.000001) can0 {id}{sep}{data}"));
    }

    #[test]
    fn telemetry_round_trips_within_resolution(
        z in -0.3f64..0.3, a in -3.2f64..3.2, q in 0.0f64..std::f64::consts::TAU, qd in -300.0f64..300.0,
        tq in -2000.0f64..2000.0
    ) {
        let [pose, _] = telemetry::encode_platform(&telemetry::PlatformMotion {
            z_m: z, alpha_rad: a, ..Default::default()
        });
        match telemetry::decode(&pose).unwrap() {
            telemetry::Telemetry::PlatformPose { z_m, alpha_rad, .. } => {
                prop_assert!((z_m - z).abs() <= telemetry::Z_RES_M / 2.0 + 1e-12);
                prop_assert!((alpha_rad - a).abs() <= telemetry::ANGLE_RES_RAD / 2.0 + 1e-12);
            }
            other => prop_assert!(false, "{:?}", other),
        }
        let c = telemetry::encode_crank(&telemetry::CrankState {
            q_rad: q, qd_rad_s: qd, ..Default::default()
        });
        match telemetry::decode(&c).unwrap() {
            telemetry::Telemetry::CrankState(s) => {
                let dq = (s.q_rad - q).rem_euclid(std::f64::consts::TAU);
                prop_assert!(dq.min(std::f64::consts::TAU - dq) <= telemetry::Q_RES_RAD / 2.0 + 1e-12);
                prop_assert!((s.qd_rad_s - qd).abs() <= telemetry::QD_RES_RAD_S / 2.0 + 1e-9);
            }
            other => prop_assert!(false, "{:?}", other),
        }
        let t = telemetry::encode_torque(&telemetry::TorqueTelemetry {
            torque_command_nm: tq, torque_limit_nm: 1.0
        });
        match telemetry::decode(&t).unwrap() {
            telemetry::Telemetry::Torque(v) => {
                prop_assert!((v.torque_command_nm - tq).abs() <= telemetry::TORQUE_RES_NM / 2.0 + 1e-9);
            }
            other => prop_assert!(false, "{:?}", other),
        }
    }
}

/// xorshift64*: tiny, seeded, reproducible.
struct Rng(u64);
impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }
}

/// One million random frames through both CANSimple decoders and the telemetry decoder.
/// Half the ids are drawn from the CANSimple and telemetry ranges so that the decoders'
/// success paths are exercised, not only the early rejections; the counts assert that.
#[test]
fn one_million_random_frames_through_every_decoder() {
    const N: usize = 1_000_000;
    let mut rng = Rng(0x5EED_CAFE_F00D_0001);
    let (mut cs_ok, mut tm_ok) = (0usize, 0usize);
    let t0 = std::time::Instant::now();
    for _ in 0..N {
        let r = rng.next();
        let id = match r & 3 {
            0 => CanId::Standard((r >> 8) as u16 & 0x7FF),
            1 => CanId::Extended((r >> 8) as u32 & 0x1FFF_FFFF),
            // A known command on a random node: reaches the payload checks.
            2 => {
                let cmd = CmdId::ALL[((r >> 8) % CmdId::ALL.len() as u64) as usize];
                CanId::Standard(((r >> 16) as u16 & 0x3F) << 5 | cmd.raw() as u16)
            }
            _ => CanId::Extended(telemetry::TELEMETRY_BASE_ID | ((r >> 8) as u32 & 0x7)),
        };
        let data = rng.next().to_le_bytes();
        let dlc = ((r >> 40) % 9) as u8;
        let f = if (r >> 48) & 0xF == 0 {
            Frame::remote(id, dlc).unwrap()
        } else {
            Frame::new(id, &data[..dlc as usize]).unwrap()
        };
        cs_ok += check_cansimple(&f) as usize;
        tm_ok += check_telemetry(&f) as usize;
    }
    let dt = t0.elapsed();
    eprintln!(
        "{N} frames: {cs_ok} decoded as CANSimple, {tm_ok} as telemetry, in {:.2} s",
        dt.as_secs_f64()
    );
    assert!(cs_ok > N / 20, "too few CANSimple successes: {cs_ok}");
    assert!(tm_ok > N / 100, "too few telemetry successes: {tm_ok}");
}
