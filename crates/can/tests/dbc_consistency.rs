//! `dbc/vscreen.dbc` against the codec, inside `cargo test` (the Python cantools check in
//! `tests/dbc/check_dbc.py` is the fully independent one; this keeps the two from drifting
//! even where Python is not installed).
//!
//! A minimal DBC reader (BO_, SG_ little-endian signals, SIG_VALTYPE_ floats) decodes frames
//! produced by the Rust encoders purely from the DBC's layout and scaling, and the result is
//! compared with the Rust decoder's values.

use std::collections::HashMap;
use vscreen_can::cansimple::{self, CmdId, Message, NodeId, ProtocolVersion};
use vscreen_can::telemetry::{self, Telemetry, TelemetryKind};
use vscreen_can::{CanId, Frame};

#[derive(Debug, Clone)]
struct Sig {
    name: String,
    start: u32,
    len: u32,
    signed: bool,
    factor: f64,
    offset: f64,
    float: bool,
}

#[derive(Debug, Clone)]
struct Msg {
    name: String,
    dlc: u8,
    sigs: Vec<Sig>,
}

fn load() -> HashMap<u32, Msg> {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../dbc/vscreen.dbc");
    let text = std::fs::read_to_string(path).expect("dbc/vscreen.dbc readable");
    let mut msgs: HashMap<u32, Msg> = HashMap::new();
    let mut cur: Option<u32> = None;
    for line in text.lines() {
        let t = line.trim();
        if let Some(rest) = t.strip_prefix("BO_ ") {
            // BO_ <id> <name>: <dlc> <sender>
            let mut it = rest.split_whitespace();
            let id: u32 = it.next().unwrap().parse().unwrap();
            let name = it.next().unwrap().trim_end_matches(':').to_string();
            let dlc: u8 = it.next().unwrap().parse().unwrap();
            msgs.insert(
                id,
                Msg {
                    name,
                    dlc,
                    sigs: vec![],
                },
            );
            cur = Some(id);
        } else if let Some(rest) = t.strip_prefix("SG_ ") {
            // SG_ <name> : <start>|<len>@1<+|-> (<factor>,<offset>) [..] "unit" rx
            let (name, rest) = rest.split_once(" : ").unwrap();
            let (layout, rest) = rest.split_once(' ').unwrap();
            let (start, rest2) = layout.split_once('|').unwrap();
            let (len, order_sign) = rest2.split_once('@').unwrap();
            assert!(
                order_sign.starts_with('1'),
                "{name}: only little-endian expected"
            );
            let scale = rest.split_once('(').unwrap().1.split_once(')').unwrap().0;
            let (factor, offset) = scale.split_once(',').unwrap();
            msgs.get_mut(&cur.unwrap()).unwrap().sigs.push(Sig {
                name: name.trim().to_string(),
                start: start.parse().unwrap(),
                len: len.parse().unwrap(),
                signed: order_sign.ends_with('-'),
                factor: factor.parse().unwrap(),
                offset: offset.parse().unwrap(),
                float: false,
            });
        } else if let Some(rest) = t.strip_prefix("SIG_VALTYPE_ ") {
            let mut it = rest.split_whitespace();
            let id: u32 = it.next().unwrap().parse().unwrap();
            let name = it.next().unwrap();
            let s = msgs
                .get_mut(&id)
                .unwrap()
                .sigs
                .iter_mut()
                .find(|s| s.name == name)
                .unwrap();
            s.float = true;
        } else if !t.starts_with("BO_") && !t.starts_with("SG_") {
            cur = if t.is_empty() { None } else { cur };
        }
    }
    msgs
}

fn dbc_id(id: CanId) -> u32 {
    match id {
        CanId::Standard(v) => v as u32,
        CanId::Extended(v) => v | 0x8000_0000,
    }
}

/// Decode a frame with the DBC layout only.
fn dbc_decode(m: &Msg, data: &[u8]) -> HashMap<String, f64> {
    let mut buf = [0u8; 8];
    buf[..data.len()].copy_from_slice(data);
    let word = u64::from_le_bytes(buf);
    m.sigs
        .iter()
        .map(|s| {
            let raw = (word >> s.start)
                & if s.len == 64 {
                    u64::MAX
                } else {
                    (1 << s.len) - 1
                };
            let v = if s.float {
                assert_eq!(s.len, 32);
                f32::from_bits(raw as u32) as f64
            } else if s.signed && raw >> (s.len - 1) & 1 == 1 {
                (raw as i64 - (1i64 << s.len)) as f64
            } else {
                raw as f64
            };
            (s.name.clone(), v * s.factor + s.offset)
        })
        .collect()
}

#[test]
fn every_cansimple_command_is_in_the_dbc_with_its_length() {
    let db = load();
    for cmd in CmdId::ALL {
        let m = db
            .get(&(cmd.raw() as u32))
            .unwrap_or_else(|| panic!("{} missing from the DBC", cmd.name()));
        assert_eq!(m.name, cmd.name());
        assert_eq!(m.dlc, cmd.payload_len(), "{}", cmd.name());
        let f = cansimple::encode(NodeId::ZERO, &Message::Request(cmd));
        assert_eq!(f.id(), CanId::Standard(cmd.raw() as u16));
    }
    for k in TelemetryKind::ALL {
        let m = db
            .get(&(k.id() | 0x8000_0000))
            .unwrap_or_else(|| panic!("{} missing", k.name()));
        assert_eq!(m.name, k.name());
        assert_eq!(m.dlc, k.data_len());
    }
}

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-9 * (1.0 + a.abs().max(b.abs())) || (a.is_nan() && b.is_nan())
}

#[test]
fn dbc_layout_decodes_cansimple_frames_like_the_codec() {
    let db = load();
    let msgs = [
        Message::set_input_torque(-0.0375),
        Message::EncoderEstimates(cansimple::EncoderEstimates {
            pos_turns: -3.5,
            vel_turns_s: 12.25,
        }),
        Message::Torques {
            torque_target_nm: 0.5,
            torque_estimate_nm: -0.125,
        },
        // 0.5.x: a wrapped linear count (negative) and the count within the turn.
        Message::EncoderCount(cansimple::EncoderCount {
            shadow_count: i32::MIN + 7,
            count_in_cpr: 8191,
        }),
        Message::SetLimits(cansimple::Limits {
            vel_limit_turns_s: 40.0,
            current_limit_a: 7.5,
        }),
    ];
    for m in msgs {
        let f = cansimple::encode(NodeId::ZERO, &m);
        let d = &db[&dbc_id(f.id())];
        let vals = dbc_decode(d, f.data());
        let version = if m.cmd().exists_in(ProtocolVersion::V0_6) {
            ProtocolVersion::V0_6
        } else {
            ProtocolVersion::V0_5
        };
        let (_, back) = cansimple::decode(&f, version).unwrap();
        let want: Vec<(&str, f64)> = match back {
            Message::SetInputTorque { torque_nm } => vec![("Input_Torque", torque_nm as f64)],
            Message::EncoderEstimates(e) => vec![
                ("Pos_Estimate", e.pos_turns as f64),
                ("Vel_Estimate", e.vel_turns_s as f64),
            ],
            Message::EncoderCount(c) => vec![
                ("Shadow_Count", c.shadow_count as f64),
                ("Count_In_CPR", c.count_in_cpr as f64),
            ],
            Message::Torques {
                torque_target_nm,
                torque_estimate_nm,
            } => vec![
                ("Torque_Target", torque_target_nm as f64),
                ("Torque_Estimate", torque_estimate_nm as f64),
            ],
            Message::SetLimits(l) => vec![
                ("Velocity_Limit", l.vel_limit_turns_s as f64),
                ("Current_Limit", l.current_limit_a as f64),
            ],
            other => panic!("{other:?}"),
        };
        assert_eq!(vals.len(), want.len(), "{}", d.name);
        for (n, v) in want {
            assert!(
                close(vals[n], v),
                "{}.{n}: dbc {} codec {v}",
                d.name,
                vals[n]
            );
        }
    }
}

#[test]
fn dbc_scaling_decodes_telemetry_like_the_codec() {
    let db = load();
    let [pose, rates] = telemetry::encode_platform(&telemetry::PlatformMotion {
        z_m: -0.0213,
        alpha_rad: 0.31,
        beta_rad: -0.42,
        zd_m_s: -0.77,
        alphad_rad_s: 5.5,
        betad_rad_s: -6.25,
        peak_acc_g: 4.321,
    });
    let frames: [Frame; 6] = [
        pose,
        rates,
        telemetry::encode_crank(&telemetry::CrankState {
            q_rad: 4.0,
            qd_rad_s: -99.99,
            qdd_pred_rad_s2: -2048.0,
            residual_rad: 0.0042,
        }),
        telemetry::encode_loop_state(&telemetry::LoopState {
            state_code: 2,
            fault_code: 9,
            jitter_p99_us: 250.0,
        }),
        telemetry::encode_loop_counters(&telemetry::LoopCounters {
            tick_count: 123_456_789,
            overrun_count: 3,
        }),
        telemetry::encode_torque(&telemetry::TorqueTelemetry {
            torque_command_nm: -0.049_999,
            torque_limit_nm: 0.2,
        }),
    ];
    for f in frames {
        let d = &db[&dbc_id(f.id())];
        let v = dbc_decode(d, f.data());
        let want: Vec<(&str, f64)> = match telemetry::decode(&f).unwrap() {
            Telemetry::PlatformPose {
                z_m,
                alpha_rad,
                beta_rad,
                peak_acc_g,
            } => vec![
                ("Z", z_m),
                ("Alpha", alpha_rad),
                ("Beta", beta_rad),
                ("Peak_Acc", peak_acc_g),
            ],
            Telemetry::PlatformRates {
                zd_m_s,
                alphad_rad_s,
                betad_rad_s,
            } => vec![
                ("Zd", zd_m_s),
                ("Alphad", alphad_rad_s),
                ("Betad", betad_rad_s),
            ],
            Telemetry::CrankState(c) => vec![
                ("Q", c.q_rad),
                ("Qd", c.qd_rad_s),
                ("Qdd_Pred", c.qdd_pred_rad_s2),
                ("Residual", c.residual_rad),
            ],
            Telemetry::LoopState(s) => vec![
                ("State", s.state_code as f64),
                ("Fault", s.fault_code as f64),
                ("Jitter_P99", s.jitter_p99_us),
            ],
            Telemetry::LoopCounters(c) => vec![
                ("Tick_Count", c.tick_count as f64),
                ("Overrun_Count", c.overrun_count as f64),
            ],
            Telemetry::Torque(t) => vec![
                ("Torque_Command", t.torque_command_nm),
                ("Torque_Limit", t.torque_limit_nm),
            ],
        };
        assert_eq!(v.len(), want.len(), "{}", d.name);
        for (n, w) in want {
            assert!(close(v[n], w), "{}.{n}: dbc {} codec {w}", d.name, v[n]);
        }
    }
}

/// The DBC's value tables (`VAL_ <msg> <signal> <n> "NAME" ...;`), by signal name.
fn value_tables() -> HashMap<String, Vec<(u8, String)>> {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../dbc/vscreen.dbc");
    let text = std::fs::read_to_string(path).expect("dbc/vscreen.dbc readable");
    let mut out = HashMap::new();
    for line in text.lines() {
        let Some(rest) = line.trim().strip_prefix("VAL_ ") else {
            continue;
        };
        let mut words = rest.trim_end_matches(';').split_whitespace();
        let (_msg, signal) = (words.next().unwrap(), words.next().unwrap().to_string());
        let rest: Vec<&str> = words.collect();
        let pairs = rest
            .chunks(2)
            .map(|p| (p[0].parse().unwrap(), p[1].trim_matches('"').to_string()))
            .collect();
        out.insert(signal, pairs);
    }
    out
}

/// `ClosedLoopControl` -> `CLOSED_LOOP_CONTROL`.
fn screaming(debug_name: &str) -> String {
    let mut s = String::new();
    for (i, c) in debug_name.chars().enumerate() {
        if c.is_uppercase() && i > 0 {
            s.push('_');
        }
        s.push(c.to_ascii_uppercase());
    }
    s
}

/// Every byte the enum accepts, with the variant's name, from its derived conversions.
fn defined<E: TryFrom<u8> + Into<u8> + Copy + std::fmt::Debug>() -> Vec<(u8, String)> {
    (0..=255u8)
        .filter_map(|b| E::try_from(b).ok())
        .map(|e| (e.into(), screaming(&format!("{e:?}"))))
        .collect()
}

#[test]
fn the_wire_enums_number_their_variants_as_the_dbc_does() {
    use cansimple::{AxisState, ControlMode, InputMode, ProcedureResult, RebootAction};
    let tables = value_tables();
    let check = |signal: &str, ours: Vec<(u8, String)>| {
        let theirs = &tables[signal];
        let nums = |v: &[(u8, String)]| v.iter().map(|p| p.0).collect::<Vec<_>>();
        assert_eq!(nums(&ours), nums(theirs), "{signal}: defined values");
        for ((n, a), (_, b)) in ours.iter().zip(theirs) {
            // the DBC may spell a name out further (ENTER_DFU_MODE for EnterDfu)
            assert!(
                b.starts_with(a.as_str()),
                "{signal} {n}: {a} vs the DBC's {b}"
            );
        }
    };
    check("Axis_State", defined::<AxisState>());
    check("Axis_Requested_State", defined::<AxisState>());
    check("Control_Mode", defined::<ControlMode>());
    check("Input_Mode", defined::<InputMode>());
    check("Action", defined::<RebootAction>());
    check("Procedure_Result", defined::<ProcedureResult>());
    // and the derived conversion back: every defined byte survives a round trip
    for b in 0..=255u8 {
        if let Ok(s) = AxisState::try_from(b) {
            assert_eq!(u8::from(s), b);
        }
        assert_eq!(
            cansimple::wire_enum::<AxisState>(u32::from(b) | 0x100),
            None,
            "a 32-bit value above 255 is no axis state"
        );
    }
}
