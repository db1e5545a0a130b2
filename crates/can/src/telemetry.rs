//! vscreen's own telemetry frames: what the controller predicts and how its loop is doing,
//! published on the same bus so one capture (candump, SavvyCAN with `dbc/vscreen.dbc`) shows
//! the drive's view and the controller's view side by side.
//!
//! # Identifiers
//!
//! Telemetry uses **29-bit extended** identifiers `TELEMETRY_BASE_ID | kind`
//! (`0x1A5C_0000 | kind`, kind 0x01..=0x06). CANSimple uses 11-bit identifiers only, and an
//! extended frame never matches a standard one (the IDE bit differs), so telemetry cannot
//! collide with any CANSimple node. On arbitration, the first 11 bits of 0x1A5C_0000 are 0x697
//! (node 52, cmd 0x17), and an extended frame loses to a standard frame with the same first
//! 11 bits: telemetry yields to every CANSimple frame of nodes 0..=51 (and to node 52's
//! commands up to 0x17), i.e. to all drive traffic on a bus with ordinary node ids.
//!
//! # Frames (all little-endian, scaled integers)
//!
//! | kind | name | bytes | signals (type, resolution, range) |
//! |------|------|-------|-----------------------------------|
//! | 0x01 | `VS_Platform_Pose` | 8 | z i16 1e-5 m (±0.327 m); alpha i16 1e-4 rad (±3.276 rad); beta i16 1e-4 rad; peak_acc u16 1e-3 g (0..65.534 g) |
//! | 0x02 | `VS_Platform_Rates` | 6 | zd i16 1e-4 m/s (±3.276 m/s); alphad i16 1e-3 rad/s (±32.76 rad/s); betad i16 1e-3 rad/s |
//! | 0x03 | `VS_Crank_State` | 8 | q u16 2π/65536 rad (0..2π, wrapped); qd i16 1e-2 rad/s (±327.6 rad/s); qdd_pred i16 1 rad/s² (±32766 rad/s²); residual i16 1e-4 rad (±3.276 rad) |
//! | 0x04 | `VS_Loop_State` | 4 | state u8; fault u8; jitter_p99 u16 1 µs (0..65534 µs) |
//! | 0x05 | `VS_Loop_Counters` | 8 | tick_count u32 (wraps); overrun_count u32 (saturates) |
//! | 0x06 | `VS_Torque` | 8 | torque_command i32 1e-6 N·m (±2147 N·m); torque_limit i32 1e-6 N·m |
//!
//! Out-of-range values saturate to the largest representable value. A non-finite value
//! (NaN, ±inf) is sent as the *invalid* sentinel, the most negative value of a signed signal
//! or the largest value of an unsigned one (`i16::MIN`, `u16::MAX`, `i32::MIN`), and decodes
//! back to NaN; saturation therefore stops one step short of the sentinel. The crank angle
//! uses all 65536 codes for a full turn, so a non-finite angle is sent as 0 with `residual`
//! set to the sentinel: a receiver treats a NaN residual as "crank state invalid".

use crate::frame::{CanId, Frame};
use core::f64::consts::TAU;
use thiserror::Error;

/// Base of vscreen's 29-bit telemetry identifiers; the low byte is the [`TelemetryKind`].
pub const TELEMETRY_BASE_ID: u32 = 0x1A5C_0000;

/// Resolution of `z`, m per LSB.
pub const Z_RES_M: f64 = 1e-5;
/// Resolution of `alpha` and `beta`, rad per LSB.
pub const ANGLE_RES_RAD: f64 = 1e-4;
/// Resolution of the peak platform acceleration, g per LSB.
pub const PEAK_ACC_RES_G: f64 = 1e-3;
/// Resolution of `zd`, m/s per LSB.
pub const ZD_RES_M_S: f64 = 1e-4;
/// Resolution of `alphad` and `betad`, rad/s per LSB.
pub const ANGLE_RATE_RES_RAD_S: f64 = 1e-3;
/// Resolution of the crank angle, rad per LSB (a full turn in 16 bits).
pub const Q_RES_RAD: f64 = TAU / 65536.0;
/// Resolution of the crank speed, rad/s per LSB.
pub const QD_RES_RAD_S: f64 = 1e-2;
/// Resolution of the predicted crank acceleration, rad/s² per LSB.
pub const QDD_RES_RAD_S2: f64 = 1.0;
/// Resolution of the crank residual (measured − predicted angle), rad per LSB.
pub const RESIDUAL_RES_RAD: f64 = 1e-4;
/// Resolution of torque command and limit, N·m per LSB.
pub const TORQUE_RES_NM: f64 = 1e-6;

/// The telemetry frame kinds (low byte of the identifier).
#[derive(
    Clone, Copy, Debug, PartialEq, Eq, Hash, num_enum::TryFromPrimitive, num_enum::IntoPrimitive,
)]
#[repr(u8)]
pub enum TelemetryKind {
    /// Predicted platform pose and peak acceleration.
    PlatformPose = 0x01,
    /// Predicted platform rates.
    PlatformRates = 0x02,
    /// Crank state.
    CrankState = 0x03,
    /// Loop state machine, fault, jitter.
    LoopState = 0x04,
    /// Loop tick and overrun counters.
    LoopCounters = 0x05,
    /// Torque command and limit.
    Torque = 0x06,
}

impl TelemetryKind {
    /// All kinds in id order.
    pub const ALL: [TelemetryKind; 6] = [
        TelemetryKind::PlatformPose,
        TelemetryKind::PlatformRates,
        TelemetryKind::CrankState,
        TelemetryKind::LoopState,
        TelemetryKind::LoopCounters,
        TelemetryKind::Torque,
    ];
    /// The 29-bit identifier.
    pub const fn id(self) -> u32 {
        TELEMETRY_BASE_ID | self as u32
    }
    /// Data length of the frame.
    pub const fn data_len(self) -> u8 {
        match self {
            TelemetryKind::PlatformRates => 6,
            TelemetryKind::LoopState => 4,
            _ => 8,
        }
    }
    /// The DBC message name.
    pub const fn name(self) -> &'static str {
        match self {
            TelemetryKind::PlatformPose => "VS_Platform_Pose",
            TelemetryKind::PlatformRates => "VS_Platform_Rates",
            TelemetryKind::CrankState => "VS_Crank_State",
            TelemetryKind::LoopState => "VS_Loop_State",
            TelemetryKind::LoopCounters => "VS_Loop_Counters",
            TelemetryKind::Torque => "VS_Torque",
        }
    }
    /// The kind for an identifier, if it is a telemetry identifier.
    pub fn from_id(id: CanId) -> Option<TelemetryKind> {
        let raw = match id {
            CanId::Extended(r) => r,
            CanId::Standard(_) => return None,
        };
        if raw & !0xFF != TELEMETRY_BASE_ID {
            return None;
        }
        TelemetryKind::try_from((raw & 0xFF) as u8).ok()
    }
}

/// Predicted platform motion (the model's forward prediction for this tick), SI.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct PlatformMotion {
    /// Heave of the platform reference point, m.
    pub z_m: f64,
    /// Rotation about x, rad.
    pub alpha_rad: f64,
    /// Rotation about the R5 hinge axis, rad.
    pub beta_rad: f64,
    /// dz/dt, m/s.
    pub zd_m_s: f64,
    /// dalpha/dt, rad/s.
    pub alphad_rad_s: f64,
    /// dbeta/dt, rad/s.
    pub betad_rad_s: f64,
    /// Peak platform acceleration over the last crank turn, in g (9.80665 m/s²).
    pub peak_acc_g: f64,
}

/// Crank state as the controller sees it, SI.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct CrankState {
    /// Crank angle, rad (sent wrapped to [0, 2π)).
    pub q_rad: f64,
    /// Crank speed, rad/s.
    pub qd_rad_s: f64,
    /// Predicted crank acceleration from the model, rad/s².
    pub qdd_pred_rad_s2: f64,
    /// Measured minus predicted crank angle, rad.
    pub residual_rad: f64,
}

/// Loop state.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct LoopState {
    /// State machine code (the daemon defines the codes).
    pub state_code: u8,
    /// Fault code, 0 = none (the daemon defines the codes).
    pub fault_code: u8,
    /// p99 of the tick start jitter over the reporting window, µs.
    pub jitter_p99_us: f64,
}

/// Loop counters.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct LoopCounters {
    /// Ticks since start (sent modulo 2^32).
    pub tick_count: u64,
    /// Missed deadlines since start (sent saturated at u32::MAX).
    pub overrun_count: u64,
}

/// Torque command and the limit in force, N·m.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct TorqueTelemetry {
    /// Torque sent to the drive, N·m.
    pub torque_command_nm: f64,
    /// Torque limit in force, N·m.
    pub torque_limit_nm: f64,
}

/// A decoded telemetry frame (values back in SI; NaN where the sentinel was sent). Platform
/// pose and rates arrive in two frames, so the decoded forms are split accordingly.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Telemetry {
    /// `VS_Platform_Pose`.
    PlatformPose {
        /// m.
        z_m: f64,
        /// rad.
        alpha_rad: f64,
        /// rad.
        beta_rad: f64,
        /// g.
        peak_acc_g: f64,
    },
    /// `VS_Platform_Rates`.
    PlatformRates {
        /// m/s.
        zd_m_s: f64,
        /// rad/s.
        alphad_rad_s: f64,
        /// rad/s.
        betad_rad_s: f64,
    },
    /// `VS_Crank_State`.
    CrankState(CrankState),
    /// `VS_Loop_State`.
    LoopState(LoopState),
    /// `VS_Loop_Counters` (tick count modulo 2^32, overruns saturated at u32::MAX).
    LoopCounters(LoopCounters),
    /// `VS_Torque`.
    Torque(TorqueTelemetry),
}

/// Why a frame is not a vscreen telemetry frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Error)]
#[non_exhaustive]
pub enum TelemetryError {
    /// Not a telemetry identifier (standard id, other base, unknown kind).
    #[error("CAN id {0:?} is not a vscreen telemetry id (0x1A5C00xx extended)")]
    NotTelemetry(CanId),
    /// RTR frame: telemetry is never requested.
    #[error("{0} arrived as a remote frame")]
    Remote(&'static str),
    /// Wrong data length.
    #[error("{name} needs {expected} data bytes, frame has {got}")]
    Dlc {
        /// Message name.
        name: &'static str,
        /// Expected length.
        expected: u8,
        /// Actual length.
        got: u8,
    },
}

#[inline]
fn q_i16(v: f64, res: f64) -> i16 {
    if !v.is_finite() {
        return i16::MIN;
    }
    // `as` saturates; keep clear of the sentinel.
    ((v / res).round() as i16).max(i16::MIN + 1)
}
#[inline]
fn q_u16(v: f64, res: f64) -> u16 {
    if !v.is_finite() {
        return u16::MAX;
    }
    ((v / res).round() as u16).min(u16::MAX - 1)
}
#[inline]
fn q_i32(v: f64, res: f64) -> i32 {
    if !v.is_finite() {
        return i32::MIN;
    }
    ((v / res).round() as i32).max(i32::MIN + 1)
}
#[inline]
fn d_i16(raw: i16, res: f64) -> f64 {
    if raw == i16::MIN {
        f64::NAN
    } else {
        raw as f64 * res
    }
}
#[inline]
fn d_u16(raw: u16, res: f64) -> f64 {
    if raw == u16::MAX {
        f64::NAN
    } else {
        raw as f64 * res
    }
}
#[inline]
fn d_i32(raw: i32, res: f64) -> f64 {
    if raw == i32::MIN {
        f64::NAN
    } else {
        raw as f64 * res
    }
}

fn frame(kind: TelemetryKind, b: &[u8; 8]) -> Frame {
    let len = kind.data_len() as usize;
    // 29-bit id below MAX_EXTENDED_ID and len <= 8 by construction: cannot fail.
    Frame::new(CanId::Extended(kind.id()), &b[..len])
        .unwrap_or_else(|_| Frame::remote(CanId::Standard(0), 0).unwrap_or_else(|_| unreachable()))
}

#[cold]
fn unreachable() -> Frame {
    // Frame::remote(Standard(0), 0) is always valid; this function only exists so that the
    // encoder contains no panic path.
    Frame::remote(CanId::Standard(0), 0).unwrap_or_else(|_| unreachable())
}

/// Encode predicted platform motion as `VS_Platform_Pose` and `VS_Platform_Rates`.
pub fn encode_platform(m: &PlatformMotion) -> [Frame; 2] {
    let mut a = [0u8; 8];
    a[0..2].copy_from_slice(&q_i16(m.z_m, Z_RES_M).to_le_bytes());
    a[2..4].copy_from_slice(&q_i16(m.alpha_rad, ANGLE_RES_RAD).to_le_bytes());
    a[4..6].copy_from_slice(&q_i16(m.beta_rad, ANGLE_RES_RAD).to_le_bytes());
    a[6..8].copy_from_slice(&q_u16(m.peak_acc_g, PEAK_ACC_RES_G).to_le_bytes());
    let mut b = [0u8; 8];
    b[0..2].copy_from_slice(&q_i16(m.zd_m_s, ZD_RES_M_S).to_le_bytes());
    b[2..4].copy_from_slice(&q_i16(m.alphad_rad_s, ANGLE_RATE_RES_RAD_S).to_le_bytes());
    b[4..6].copy_from_slice(&q_i16(m.betad_rad_s, ANGLE_RATE_RES_RAD_S).to_le_bytes());
    [
        frame(TelemetryKind::PlatformPose, &a),
        frame(TelemetryKind::PlatformRates, &b),
    ]
}

/// Encode the crank state as `VS_Crank_State` (angle wrapped to [0, 2π)).
pub fn encode_crank(c: &CrankState) -> Frame {
    let mut a = [0u8; 8];
    let q = if c.q_rad.is_finite() {
        // rem_euclid keeps [0, 2π); the u16 wrap maps 2π - ε rounding up to 65536 back to 0.
        ((c.q_rad.rem_euclid(TAU) / Q_RES_RAD).round() as u32 & 0xFFFF) as u16
    } else {
        // No spare code in a full-turn u16; a non-finite angle is sent as 0 and flagged by a
        // NaN residual.
        0
    };
    let residual = if c.q_rad.is_finite() {
        c.residual_rad
    } else {
        f64::NAN
    };
    a[0..2].copy_from_slice(&q.to_le_bytes());
    a[2..4].copy_from_slice(&q_i16(c.qd_rad_s, QD_RES_RAD_S).to_le_bytes());
    a[4..6].copy_from_slice(&q_i16(c.qdd_pred_rad_s2, QDD_RES_RAD_S2).to_le_bytes());
    a[6..8].copy_from_slice(&q_i16(residual, RESIDUAL_RES_RAD).to_le_bytes());
    frame(TelemetryKind::CrankState, &a)
}

/// Encode loop state as `VS_Loop_State`.
pub fn encode_loop_state(s: &LoopState) -> Frame {
    let mut a = [0u8; 8];
    a[0] = s.state_code;
    a[1] = s.fault_code;
    a[2..4].copy_from_slice(&q_u16(s.jitter_p99_us, 1.0).to_le_bytes());
    frame(TelemetryKind::LoopState, &a)
}

/// Encode loop counters as `VS_Loop_Counters`.
pub fn encode_loop_counters(c: &LoopCounters) -> Frame {
    let mut a = [0u8; 8];
    a[0..4].copy_from_slice(&(c.tick_count as u32).to_le_bytes());
    a[4..8].copy_from_slice(&(c.overrun_count.min(u32::MAX as u64) as u32).to_le_bytes());
    frame(TelemetryKind::LoopCounters, &a)
}

/// Encode torque command and limit as `VS_Torque`.
pub fn encode_torque(t: &TorqueTelemetry) -> Frame {
    let mut a = [0u8; 8];
    a[0..4].copy_from_slice(&q_i32(t.torque_command_nm, TORQUE_RES_NM).to_le_bytes());
    a[4..8].copy_from_slice(&q_i32(t.torque_limit_nm, TORQUE_RES_NM).to_le_bytes());
    frame(TelemetryKind::Torque, &a)
}

/// Decode a telemetry frame. Total: every frame gives a value or a [`TelemetryError`].
pub fn decode(f: &Frame) -> Result<Telemetry, TelemetryError> {
    let kind = TelemetryKind::from_id(f.id()).ok_or(TelemetryError::NotTelemetry(f.id()))?;
    if f.is_remote() {
        return Err(TelemetryError::Remote(kind.name()));
    }
    let d = f.data();
    if d.len() != kind.data_len() as usize {
        return Err(TelemetryError::Dlc {
            name: kind.name(),
            expected: kind.data_len(),
            got: d.len() as u8,
        });
    }
    let i16_at = |at: usize| i16::from_le_bytes([d[at], d[at + 1]]);
    let u16_at = |at: usize| u16::from_le_bytes([d[at], d[at + 1]]);
    let u32_at = |at: usize| u32::from_le_bytes([d[at], d[at + 1], d[at + 2], d[at + 3]]);
    Ok(match kind {
        TelemetryKind::PlatformPose => Telemetry::PlatformPose {
            z_m: d_i16(i16_at(0), Z_RES_M),
            alpha_rad: d_i16(i16_at(2), ANGLE_RES_RAD),
            beta_rad: d_i16(i16_at(4), ANGLE_RES_RAD),
            peak_acc_g: d_u16(u16_at(6), PEAK_ACC_RES_G),
        },
        TelemetryKind::PlatformRates => Telemetry::PlatformRates {
            zd_m_s: d_i16(i16_at(0), ZD_RES_M_S),
            alphad_rad_s: d_i16(i16_at(2), ANGLE_RATE_RES_RAD_S),
            betad_rad_s: d_i16(i16_at(4), ANGLE_RATE_RES_RAD_S),
        },
        TelemetryKind::CrankState => Telemetry::CrankState(CrankState {
            q_rad: u16_at(0) as f64 * Q_RES_RAD,
            qd_rad_s: d_i16(i16_at(2), QD_RES_RAD_S),
            qdd_pred_rad_s2: d_i16(i16_at(4), QDD_RES_RAD_S2),
            residual_rad: d_i16(i16_at(6), RESIDUAL_RES_RAD),
        }),
        TelemetryKind::LoopState => Telemetry::LoopState(LoopState {
            state_code: d[0],
            fault_code: d[1],
            jitter_p99_us: d_u16(u16_at(2), 1.0),
        }),
        TelemetryKind::LoopCounters => Telemetry::LoopCounters(LoopCounters {
            tick_count: u32_at(0) as u64,
            overrun_count: u32_at(4) as u64,
        }),
        TelemetryKind::Torque => Telemetry::Torque(TorqueTelemetry {
            torque_command_nm: d_i32(u32_at(0) as i32, TORQUE_RES_NM),
            torque_limit_nm: d_i32(u32_at(4) as i32, TORQUE_RES_NM),
        }),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ids_are_extended_and_never_cansimple() {
        let [pose, rates] = encode_platform(&PlatformMotion::default());
        let all = [
            pose,
            rates,
            encode_crank(&CrankState::default()),
            encode_loop_state(&LoopState::default()),
            encode_loop_counters(&LoopCounters::default()),
            encode_torque(&TorqueTelemetry::default()),
        ];
        for (k, f) in TelemetryKind::ALL.into_iter().zip(all) {
            assert_eq!(f.id(), CanId::Extended(k.id()));
            assert_eq!(f.dlc(), k.data_len());
            assert_eq!(TelemetryKind::from_id(f.id()), Some(k));
            assert!(k.id() <= crate::frame::MAX_EXTENDED_ID);
            // CANSimple rejects every telemetry frame as an extended id.
            let probe = Frame::new(CanId::Extended(k.id()), &[0; 8]).unwrap();
            assert!(matches!(
                crate::cansimple::decode(&probe, Default::default()),
                Err(crate::cansimple::DecodeError::ExtendedId(_))
            ));
        }
        assert_eq!(TelemetryKind::from_id(CanId::Standard(0x006)), None);
        assert_eq!(TelemetryKind::from_id(CanId::Extended(0x1A5C_0107)), None);
    }

    #[test]
    fn platform_round_trip_within_resolution() {
        let m = PlatformMotion {
            z_m: 0.012_345,
            alpha_rad: -0.2,
            beta_rad: -0.43,
            zd_m_s: 1.234,
            alphad_rad_s: -12.3,
            betad_rad_s: 3.21,
            peak_acc_g: 7.5,
        };
        let [a, b] = encode_platform(&m);
        match decode(&a).unwrap() {
            Telemetry::PlatformPose {
                z_m,
                alpha_rad,
                beta_rad,
                peak_acc_g,
            } => {
                assert!((z_m - m.z_m).abs() <= Z_RES_M / 2.0 + 1e-12);
                assert!((alpha_rad - m.alpha_rad).abs() <= ANGLE_RES_RAD / 2.0 + 1e-12);
                assert!((beta_rad - m.beta_rad).abs() <= ANGLE_RES_RAD / 2.0 + 1e-12);
                assert!((peak_acc_g - 7.5).abs() < 1e-9);
            }
            other => panic!("{other:?}"),
        }
        match decode(&b).unwrap() {
            Telemetry::PlatformRates {
                zd_m_s,
                alphad_rad_s,
                betad_rad_s,
            } => {
                assert!((zd_m_s - 1.234).abs() < 1e-9);
                assert!((alphad_rad_s + 12.3).abs() < 1e-9);
                assert!((betad_rad_s - 3.21).abs() < 1e-9);
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn saturation_and_sentinel() {
        let f = encode_torque(&TorqueTelemetry {
            torque_command_nm: 1e9,
            torque_limit_nm: f64::NAN,
        });
        match decode(&f).unwrap() {
            Telemetry::Torque(t) => {
                assert!((t.torque_command_nm - i32::MAX as f64 * TORQUE_RES_NM).abs() < 1e-9);
                assert!(t.torque_limit_nm.is_nan());
            }
            other => panic!("{other:?}"),
        }
        let f = encode_crank(&CrankState {
            q_rad: -0.5,
            qd_rad_s: -1e6,
            qdd_pred_rad_s2: f64::INFINITY,
            residual_rad: 0.001,
        });
        match decode(&f).unwrap() {
            Telemetry::CrankState(c) => {
                assert!((c.q_rad - (TAU - 0.5)).abs() <= Q_RES_RAD);
                assert!((c.qd_rad_s - (i16::MIN + 1) as f64 * QD_RES_RAD_S).abs() < 1e-9);
                assert!(c.qdd_pred_rad_s2.is_nan());
                assert!((c.residual_rad - 0.001).abs() < 1e-9);
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn loop_frames_and_errors() {
        let f = encode_loop_counters(&LoopCounters {
            tick_count: (1 << 32) + 5,
            overrun_count: 1 << 40,
        });
        assert_eq!(
            decode(&f).unwrap(),
            Telemetry::LoopCounters(LoopCounters {
                tick_count: 5,
                overrun_count: u32::MAX as u64
            })
        );
        let f = encode_loop_state(&LoopState {
            state_code: 3,
            fault_code: 7,
            jitter_p99_us: 12.4,
        });
        assert_eq!(f.dlc(), 4);
        assert_eq!(
            decode(&f).unwrap(),
            Telemetry::LoopState(LoopState {
                state_code: 3,
                fault_code: 7,
                jitter_p99_us: 12.0
            })
        );
        let short = Frame::new(CanId::Extended(TelemetryKind::Torque.id()), &[0; 7]).unwrap();
        assert_eq!(
            decode(&short),
            Err(TelemetryError::Dlc {
                name: "VS_Torque",
                expected: 8,
                got: 7
            })
        );
        let rtr = Frame::remote(CanId::Extended(TelemetryKind::Torque.id()), 8).unwrap();
        assert_eq!(decode(&rtr), Err(TelemetryError::Remote("VS_Torque")));
    }
}
