//! The daemon's traffic on the CAN bus, and whether the wire can carry it.
//!
//! Per loop tick the daemon sends one Set_Input_Torque (it feeds the drive's watchdog);
//! the drive broadcasts its encoder estimate and heartbeat at the periods set on it
//! (`axis0.config.can.encoder_msg_rate_ms`, `heartbeat_msg_rate_ms`, mirrored in
//! `[bus]`); at the telemetry rate the daemon sends its six 29-bit telemetry frames.
//! One-off frames (axis state, limits, clear errors) are left to the headroom that
//! [`LOAD_LIMIT_PERCENT`] keeps. [`streams`] lists that schedule with frames built by the
//! same encoders the loop uses, and [`check`] refuses it above the limit with the
//! breakdown, so the operator sees which rate to lower.
//!
//! What a 1 Mbit/s bus sustains (worst-case stuffing; default telemetry at 100 Hz is
//! 900 bit per tick = 9.0 %, the heartbeat every 10 ms 1.35 %): a 1 kHz loop with the
//! encoder every tick, 33.35 %; 2 kHz with the encoder at 1 kHz, 42.85 %; 4 kHz with the
//! encoder at 1 kHz (every fourth tick: ODrive's fastest broadcast, 1 ms), 61.85 %; 4 kHz
//! with the encoder at 500 Hz (2 ms), 55.1 %. At 500 kbit/s everything doubles: 1 kHz
//! with the encoder every tick is 66.7 %, 2 kHz (encoder 1 kHz) 85.7 %: refused.
//!
//! What can be configured: `encoder_msg_rate_ms` is a whole number of ms, as the drive's
//! own setting is, so the encoder streams at 1 kHz at most and a loop faster than that
//! gets a fresh estimate every `rate_hz / 1000`-th tick at best. An encoder every second
//! tick at 4 kHz (2 kHz, 75.35 %, would fit the wire) or every tick (4 kHz, 102.35 %,
//! would not) is not a configuration this daemon has: only polling by RTR or a drive
//! with a sub-ms broadcast would give it, and neither is implemented. The two figures
//! are pinned below for the day one is. Pinned by the tests below.

use crate::can::budget::{self, Stream};
use crate::can::cansimple::{self, CmdId, Message, NodeId};
use crate::can::telemetry::TelemetryKind;
use crate::can::{CanId, Frame};
use crate::config::DaemonConfig;

pub use crate::can::budget::LOAD_LIMIT_PERCENT;

/// The periodic frames `cfg` puts on the bus.
pub fn streams(cfg: &DaemonConfig) -> Vec<Stream> {
    let node = NodeId::new(cfg.drive.node_id).unwrap_or(NodeId::ZERO);
    let per_ms = |ms: u32| if ms == 0 { 0.0 } else { 1000.0 / ms as f64 };
    let mut v = vec![
        Stream {
            name: "Set_Input_Torque",
            frame: cansimple::encode(node, &Message::set_input_torque(0.0)),
            rate_hz: cfg.loop_.rate_hz as f64,
        },
        Stream {
            name: "Get_Encoder_Estimates",
            frame: cansimple::encode(node, &Message::EncoderEstimates(Default::default())),
            rate_hz: per_ms(cfg.bus.encoder_msg_rate_ms),
        },
        Stream {
            name: "Heartbeat",
            // 8 bytes in both firmware generations.
            frame: heartbeat_frame(node),
            rate_hz: per_ms(cfg.bus.heartbeat_msg_rate_ms),
        },
    ];
    // 0.5.x: the crank angle comes from Get_Encoder_Count (0x0A), a stream of its own.
    if cfg.drive.protocol == cansimple::ProtocolVersion::V0_5 {
        v.push(Stream {
            name: "Get_Encoder_Count",
            frame: cansimple::encode(node, &Message::EncoderCount(Default::default())),
            rate_hz: per_ms(cfg.bus.encoder_count_msg_rate_ms),
        });
    }
    for kind in TelemetryKind::ALL {
        let data = [0u8; 8];
        if let Ok(frame) = Frame::new(
            CanId::Extended(kind.id()),
            &data[..kind.data_len() as usize],
        ) {
            v.push(Stream {
                name: kind.name(),
                frame,
                rate_hz: cfg.loop_.telemetry_hz as f64,
            });
        }
    }
    v
}

fn heartbeat_frame(node: NodeId) -> Frame {
    let id = CanId::Standard(((node.get() as u16) << 5) | CmdId::Heartbeat as u16);
    Frame::new(id, &[0; 8]).unwrap_or_else(|_| unreachable!("8 bytes fit a frame"))
}

/// Worst-case bus load of `cfg`, percent of `bus.bitrate_bps`.
pub fn load_percent(cfg: &DaemonConfig) -> f64 {
    budget::load_percent(&streams(cfg), cfg.bus.bitrate_bps)
}

/// The schedule, stream by stream, with the total (for `config check` and errors).
pub fn describe(cfg: &DaemonConfig) -> String {
    budget::describe(&streams(cfg), cfg.bus.bitrate_bps)
}

/// A schedule whose worst-case load exceeds [`LOAD_LIMIT_PERCENT`].
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[error("worst-case bus load {load_percent:.1} % is above {LOAD_LIMIT_PERCENT} %: {breakdown}")]
pub struct Overloaded {
    /// The worst-case load, percent of the bitrate.
    pub load_percent: f64,
    /// Stream by stream, with the total ([`describe`]).
    pub breakdown: String,
}

/// The worst-case load, percent; refused when it exceeds [`LOAD_LIMIT_PERCENT`].
pub fn check(cfg: &DaemonConfig) -> Result<f64, Overloaded> {
    let load = load_percent(cfg);
    if load > LOAD_LIMIT_PERCENT {
        Err(Overloaded {
            load_percent: load,
            breakdown: describe(cfg),
        })
    } else {
        Ok(load)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg(rate_hz: u32, encoder_ms: u32, bitrate: u32) -> DaemonConfig {
        let mut c = DaemonConfig::default();
        c.loop_.rate_hz = rate_hz;
        c.bus.encoder_msg_rate_ms = encoder_ms;
        c.bus.bitrate_bps = bitrate;
        c
    }

    /// By hand, from the Davis et al. worst case: torque (standard, 4 bytes) 95 bit,
    /// encoder and heartbeat (standard, 8) 135 bit, telemetry 160 + 140 (6 bytes) +
    /// 160 + 120 (4 bytes) + 160 + 160 = 900 bit per telemetry tick.
    fn by_hand(rate_hz: f64, encoder_hz: f64, bitrate: f64) -> f64 {
        let bits = rate_hz * 95.0 + encoder_hz * 135.0 + 100.0 * 135.0 + 100.0 * 900.0;
        100.0 * bits / bitrate
    }

    #[test]
    fn schedule_matches_the_hand_count() {
        for (rate, enc_ms, enc_hz, bitrate, documented) in [
            (1000, 1, 1000.0, 1_000_000, 33.35),
            (2000, 1, 1000.0, 1_000_000, 42.85),
            (4000, 1, 1000.0, 1_000_000, 61.85),
            (1000, 1, 1000.0, 500_000, 66.7),
            (4000, 2, 500.0, 1_000_000, 55.1),
        ] {
            let c = cfg(rate, enc_ms, bitrate);
            let got = load_percent(&c);
            let want = by_hand(rate as f64, enc_hz, bitrate as f64);
            assert!((got - want).abs() < 1e-9, "{rate} Hz: {got} vs {want}");
            assert!((got - documented).abs() < 0.01, "{rate} Hz: {got}");
            assert_eq!(check(&c), Ok(got));
        }
    }

    /// Firmware 0.5.x adds Get_Encoder_Count (8 bytes, 135 bit worst case) at its period:
    /// 1 kHz loop, estimates and counts every 1 ms: 33.35 % + 13.5 % = 46.85 %.
    #[test]
    fn protocol_0_5_adds_the_encoder_count_stream() {
        let mut c = cfg(1000, 1, 1_000_000);
        c.drive.protocol = cansimple::ProtocolVersion::V0_5;
        let got = load_percent(&c);
        assert!((got - 46.85).abs() < 1e-9, "{got}");
        assert!(describe(&c).contains("Get_Encoder_Count 1000/s x 135 bit = 13.5 %"));
        c.bus.encoder_count_msg_rate_ms = 10;
        assert!((load_percent(&c) - (33.35 + 1.35)).abs() < 1e-9);
    }

    #[test]
    fn encoder_every_tick_at_4_khz_does_not_fit() {
        // The encoder faster than ODrive's 1 ms broadcast (by RTR, or another drive; not
        // configurable: the config's period is whole ms), so put 2 kHz and 4 kHz encoder
        // streams in directly: what such a schedule would cost.
        let c = cfg(4000, 1, 1_000_000);
        for (enc_hz, want) in [(2000.0, 75.35), (4000.0, 102.35)] {
            let mut s = streams(&c);
            s[1].rate_hz = enc_hz;
            let got = budget::load_percent(&s, 1_000_000);
            assert!((got - want).abs() < 0.01, "{enc_hz}: {got}");
            assert!((got - by_hand(4000.0, enc_hz, 1e6)).abs() < 1e-9);
        }
        let slow = cfg(2000, 1, 500_000);
        let e = check(&slow).unwrap_err();
        assert!((e.load_percent - 85.7).abs() < 0.01, "{e}");
        let e = e.breakdown;
        assert!(e.contains("total 85.7 % of 500000 bit/s"), "{e}");
        assert!(
            e.contains("Set_Input_Torque 2000/s x 95 bit = 38.0 %"),
            "{e}"
        );
    }
}
