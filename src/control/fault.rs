//! Fault codes and limit flags, and a fixed-size history of faults.
//!
//! The loop distinguishes two kinds of abnormal condition, as a drive's firmware
//! does:
//! - a **fault** ([`FaultCode`]) is latched: the very next frame on the bus is zero
//!   torque, the axis is put idle, and only an explicit fault reset leaves it;
//! - a **limit** ([`LimitFlags`]) is reported but the loop keeps running: the
//!   torque was clamped, the slew limit cut a step, the transmit queue pushed back.
//!
//! Both are small `Copy` values so the hot path can raise them without allocating.

use serde::Serialize;

/// A latched fault. Numeric codes (see [`FaultCode::code`]) are stable: they go on
/// the bus in the telemetry and into the logs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
#[non_exhaustive]
pub enum FaultCode {
    /// No encoder estimate for more than the configured number of loop periods.
    EncoderSilent,
    /// No drive heartbeat within the configured timeout.
    HeartbeatLost,
    /// The drive reported an axis error (the drive's error bits).
    AxisError(u32),
    /// The drive left closed-loop control while the loop was driving it
    /// (for example its watchdog expired, or someone else commanded it).
    DriveLeftClosedLoop,
    /// Arming did not see the drive confirm closed-loop control in time.
    ArmingTimeout,
    /// The crank turned faster than the configured overspeed threshold.
    Overspeed,
    /// The model's predicted crank speed and the measured one disagreed beyond
    /// the bound for longer than the persistence time (a broken link: the dynamics
    /// no longer fit the model).
    ModelResidual,
    /// The motion fits the model only with an unknown load torque beyond its bound,
    /// for longer than the persistence time (a jam, a material overload).
    Overload,
    /// The CAN controller went bus-off.
    BusOff,
    /// The bus reported errors (error-passive, no acknowledgement) or refused I/O.
    BusError,
    /// A measurement or a model output was not a finite number.
    NonFinite,
}

impl FaultCode {
    /// Stable numeric code (1..), as sent in telemetry. 0 means "no fault".
    pub fn code(self) -> u8 {
        match self {
            FaultCode::EncoderSilent => 1,
            FaultCode::HeartbeatLost => 2,
            FaultCode::AxisError(_) => 3,
            FaultCode::DriveLeftClosedLoop => 4,
            FaultCode::ArmingTimeout => 5,
            FaultCode::Overspeed => 6,
            FaultCode::ModelResidual => 7,
            FaultCode::BusOff => 8,
            FaultCode::BusError => 9,
            FaultCode::NonFinite => 10,
            FaultCode::Overload => 11,
        }
    }

    /// Short static name (for logs and status; no formatting in the loop).
    pub fn name(self) -> &'static str {
        match self {
            FaultCode::EncoderSilent => "encoder_silent",
            FaultCode::HeartbeatLost => "heartbeat_lost",
            FaultCode::AxisError(_) => "axis_error",
            FaultCode::DriveLeftClosedLoop => "drive_left_closed_loop",
            FaultCode::ArmingTimeout => "arming_timeout",
            FaultCode::Overspeed => "overspeed",
            FaultCode::ModelResidual => "model_residual",
            FaultCode::BusOff => "bus_off",
            FaultCode::BusError => "bus_error",
            FaultCode::NonFinite => "non_finite",
            FaultCode::Overload => "overload",
        }
    }
}

/// Limits in force during one tick (reported, not latched). A bit set.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct LimitFlags(pub u8);

impl LimitFlags {
    /// The torque was clamped to the torque limit.
    pub const TORQUE: LimitFlags = LimitFlags(1);
    /// The torque change was cut by the slew limit.
    pub const SLEW: LimitFlags = LimitFlags(2);
    /// The profile's speed limit reduced the torque.
    pub const SPEED: LimitFlags = LimitFlags(4);
    /// The PI integrator was held (anti-windup).
    pub const WINDUP: LimitFlags = LimitFlags(8);
    /// The transmit queue refused a frame (back-pressure).
    pub const TX_BACKPRESSURE: LimitFlags = LimitFlags(16);
    /// The bus reported a warning (error-warning level, receive overflow).
    pub const BUS_WARNING: LimitFlags = LimitFlags(32);

    /// No limit in force.
    pub const fn none() -> LimitFlags {
        LimitFlags(0)
    }
    /// True if every bit of `other` is set.
    pub fn contains(self, other: LimitFlags) -> bool {
        self.0 & other.0 == other.0 && other.0 != 0
    }
    /// Set the bits of `other`.
    pub fn insert(&mut self, other: LimitFlags) {
        self.0 |= other.0;
    }
}

/// One entry of the fault history.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub struct FaultRecord {
    /// The fault.
    pub fault: FaultCode,
    /// When it was latched, loop clock ns.
    pub t_ns: u64,
}

/// Entries kept in [`FaultHistory`].
pub const FAULT_HISTORY_LEN: usize = 8;

/// The last [`FAULT_HISTORY_LEN`] faults, newest last; a fixed ring (no heap).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct FaultHistory {
    entries: [Option<FaultRecord>; FAULT_HISTORY_LEN],
    next: usize,
    total: u64,
}

impl Default for FaultHistory {
    fn default() -> Self {
        FaultHistory {
            entries: [None; FAULT_HISTORY_LEN],
            next: 0,
            total: 0,
        }
    }
}

impl FaultHistory {
    /// Hot path: record a fault (overwrites the oldest when full).
    pub fn push(&mut self, fault: FaultCode, t_ns: u64) {
        self.entries[self.next] = Some(FaultRecord { fault, t_ns });
        self.next = (self.next + 1) % FAULT_HISTORY_LEN;
        self.total += 1;
    }
    /// Faults recorded since start (including ones overwritten).
    pub fn total(&self) -> u64 {
        self.total
    }
    /// The kept entries, oldest first.
    pub fn iter(&self) -> impl Iterator<Item = FaultRecord> + '_ {
        (0..FAULT_HISTORY_LEN)
            .filter_map(move |k| self.entries[(self.next + k) % FAULT_HISTORY_LEN])
    }
    /// The most recent fault.
    pub fn last(&self) -> Option<FaultRecord> {
        self.entries[(self.next + FAULT_HISTORY_LEN - 1) % FAULT_HISTORY_LEN]
    }
}

impl Serialize for FaultHistory {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        use serde::ser::SerializeSeq;
        let n = self.iter().count();
        let mut seq = s.serialize_seq(Some(n))?;
        for r in self.iter() {
            seq.serialize_element(&r)?;
        }
        seq.end()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn history_keeps_newest_in_order() {
        let mut h = FaultHistory::default();
        for k in 0..(FAULT_HISTORY_LEN as u64 + 3) {
            h.push(FaultCode::Overspeed, k);
        }
        let ts: Vec<u64> = h.iter().map(|r| r.t_ns).collect();
        assert_eq!(ts.len(), FAULT_HISTORY_LEN);
        assert_eq!(ts[0], 3);
        assert_eq!(*ts.last().unwrap(), FAULT_HISTORY_LEN as u64 + 2);
        assert_eq!(h.last().unwrap().t_ns, FAULT_HISTORY_LEN as u64 + 2);
        assert_eq!(h.total(), FAULT_HISTORY_LEN as u64 + 3);
    }

    #[test]
    fn codes_are_distinct_and_nonzero() {
        let all = [
            FaultCode::EncoderSilent,
            FaultCode::HeartbeatLost,
            FaultCode::AxisError(1),
            FaultCode::DriveLeftClosedLoop,
            FaultCode::ArmingTimeout,
            FaultCode::Overspeed,
            FaultCode::ModelResidual,
            FaultCode::BusOff,
            FaultCode::BusError,
            FaultCode::NonFinite,
            FaultCode::Overload,
        ];
        for (i, a) in all.iter().enumerate() {
            assert_ne!(a.code(), 0);
            for b in &all[i + 1..] {
                assert_ne!(a.code(), b.code());
                assert_ne!(a.name(), b.name());
            }
        }
    }

    #[test]
    fn limit_flags_insert_contains() {
        let mut f = LimitFlags::none();
        assert!(!f.contains(LimitFlags::TORQUE));
        f.insert(LimitFlags::TORQUE);
        f.insert(LimitFlags::SLEW);
        assert!(f.contains(LimitFlags::TORQUE) && f.contains(LimitFlags::SLEW));
        assert!(!f.contains(LimitFlags::SPEED));
    }
}
