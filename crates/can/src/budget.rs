//! Bus load of a periodic schedule: will a configuration fit on a real wire?
//!
//! A classic CAN bus carries one frame at a time; at 1 Mbit/s a bit lasts 1 us, and a
//! frame with `n` data bytes lasts, in the worst case for bit stuffing (a stuff bit after
//! every four equal bits of SOF..CRC, with the stuff bits themselves starting new runs):
//!
//! - 11-bit identifier: `8n + 47 + floor((34 + 8n - 1) / 4)` bits,
//! - 29-bit identifier: `8n + 67 + floor((54 + 8n - 1) / 4)` bits,
//!
//! counting the 3-bit interframe space that must follow each frame (without it the
//! standard frame is the `8n + 44 + ...` often quoted). Source: R. I. Davis, A. Burns,
//! R. J. Bril, J. J. Lukkien, *Controller Area Network (CAN) schedulability analysis:
//! Refuted, revisited and revised*, Real-Time Systems 35 (2007), eq. (15):
//! `C = (g + 8n + 13 + floor((g + 8n - 1)/4)) * tau_bit`, with g = 34 (standard) or 54
//! (extended) the bits of the stuffed region outside the data field, and 13 the unstuffed
//! tail (CRC delimiter, ACK slot and delimiter, EOF, interframe space). An 8-byte standard
//! frame is 111 bits nominal and 135 worst case; an 8-byte extended frame 131 and 160.
//!
//! The load of a schedule is `sum(rate_i * bits_i) / bitrate`. Above ~80 % the lowest
//! priority frames start missing their periods once error frames and retransmissions
//! (each error costs up to 31 bits plus the frame again) or clock drift between nodes come
//! in, so configurations are refused there ([`LOAD_LIMIT_PERCENT`]). The same bit count is
//! what [`crate::vbus`]'s bitrate model books on its timeline ([`crate::vbus::frame_bits`]).

use crate::frame::Frame;
use crate::vbus::{frame_bits, BitStuffing};

/// Highest worst-case bus load a configuration may plan for, percent. 20 % stays free for
/// error frames and their retransmissions, and for one-off requests (arming, limits).
pub const LOAD_LIMIT_PERCENT: f64 = 80.0;

/// A frame sent periodically.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Stream {
    /// What it is (for the report), e.g. `"Set_Input_Torque"`.
    pub name: &'static str,
    /// A representative frame (identifier kind and data length are what count).
    pub frame: Frame,
    /// Frames per second.
    pub rate_hz: f64,
}

impl Stream {
    /// Worst-case bits of one frame, interframe space included.
    pub fn bits(&self) -> u32 {
        frame_bits(&self.frame, BitStuffing::WorstCase)
    }
    /// Worst-case bits per second.
    pub fn bits_per_s(&self) -> f64 {
        self.rate_hz * self.bits() as f64
    }
}

/// The worst-case load of a set of streams on a bus of `bitrate_bps`, percent.
pub fn load_percent(streams: &[Stream], bitrate_bps: u32) -> f64 {
    let bits: f64 = streams.iter().map(Stream::bits_per_s).sum();
    100.0 * bits / bitrate_bps.max(1) as f64
}

/// One line per stream and the total, e.g. for an error message or `config check`:
/// `Set_Input_Torque 4000/s x 95 bit = 38.0 %; ...; total 62.4 % of 1000000 bit/s`.
pub fn describe(streams: &[Stream], bitrate_bps: u32) -> String {
    let mut s = String::new();
    for st in streams {
        s.push_str(&format!(
            "{} {}/s x {} bit = {:.1} %; ",
            st.name,
            st.rate_hz,
            st.bits(),
            100.0 * st.bits_per_s() / bitrate_bps.max(1) as f64
        ));
    }
    s.push_str(&format!(
        "total {:.1} % of {bitrate_bps} bit/s (worst-case stuffing)",
        load_percent(streams, bitrate_bps)
    ));
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frame::CanId;

    /// Worst-case bits by the textbook formulas, written out independently of `frame_bits`.
    fn davis(extended: bool, n: u32) -> u32 {
        let g = if extended { 54 } else { 34 };
        g + 8 * n + 13 + (g + 8 * n - 1) / 4
    }

    #[test]
    fn stream_bits_follow_davis_et_al() {
        for n in 0..=8u32 {
            let data = [0u8; 8];
            for (id, ext) in [
                (CanId::Standard(0x7FF), false),
                (CanId::Extended(0x1FFF_FFFF), true),
            ] {
                let st = Stream {
                    name: "x",
                    frame: Frame::new(id, &data[..n as usize]).unwrap(),
                    rate_hz: 1.0,
                };
                assert_eq!(st.bits(), davis(ext, n), "n {n} extended {ext}");
            }
        }
        // The figures quoted in the module docs.
        assert_eq!(davis(false, 8), 135);
        assert_eq!(davis(true, 8), 160);
    }

    #[test]
    fn load_is_rate_times_bits_over_bitrate() {
        let torque = Stream {
            name: "Set_Input_Torque",
            frame: Frame::new(CanId::Standard(0x00E), &[0; 4]).unwrap(),
            rate_hz: 4000.0,
        };
        let enc = Stream {
            name: "Get_Encoder_Estimates",
            frame: Frame::new(CanId::Standard(0x009), &[0; 8]).unwrap(),
            rate_hz: 4000.0,
        };
        // 4000 * 95 + 4000 * 135 = 920 000 bit/s: 92 % of 1 Mbit/s, the example.
        assert!((load_percent(&[torque, enc], 1_000_000) - 92.0).abs() < 1e-12);
        assert!((load_percent(&[torque], 500_000) - 76.0).abs() < 1e-12);
        let d = describe(&[torque, enc], 1_000_000);
        assert!(
            d.contains("Set_Input_Torque 4000/s x 95 bit = 38.0 %"),
            "{d}"
        );
        assert!(
            d.ends_with("total 92.0 % of 1000000 bit/s (worst-case stuffing)"),
            "{d}"
        );
    }
}
