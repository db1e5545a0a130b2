//! Classic CAN 2.0 frames, independent of any transport.
//!
//! A frame is an identifier (11-bit standard or 29-bit extended), an RTR flag and
//! 0..=8 data bytes. The type is `Copy` and fixed-size so the real-time loop can
//! move frames around without touching the heap.

use thiserror::Error;

/// Largest standard (11-bit) identifier.
pub const MAX_STANDARD_ID: u16 = 0x7FF;
/// Largest extended (29-bit) identifier.
pub const MAX_EXTENDED_ID: u32 = 0x1FFF_FFFF;

/// A CAN arbitration identifier.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum CanId {
    /// 11-bit identifier (CANSimple uses these).
    Standard(u16),
    /// 29-bit identifier (vscreen's own telemetry uses these so it cannot collide with a drive).
    Extended(u32),
}

impl CanId {
    /// The raw identifier bits, without the extended flag.
    pub fn raw(self) -> u32 {
        match self {
            CanId::Standard(id) => id as u32,
            CanId::Extended(id) => id,
        }
    }
    /// True for a 29-bit identifier.
    pub fn is_extended(self) -> bool {
        matches!(self, CanId::Extended(_))
    }
}

/// Why a frame could not be built.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Error)]
#[non_exhaustive]
pub enum FrameError {
    /// Identifier does not fit its format.
    #[error("CAN id {0:#x} out of range for its format")]
    IdOutOfRange(u32),
    /// More than 8 data bytes for a classic frame.
    #[error("data length {0} exceeds 8 bytes of a classic CAN frame")]
    TooLong(usize),
}

/// A classic CAN data or remote (RTR) frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Frame {
    id: CanId,
    rtr: bool,
    len: u8,
    data: [u8; 8],
}

impl Frame {
    /// A data frame. Fails if the id is out of range or `data` is longer than 8 bytes.
    pub fn new(id: CanId, data: &[u8]) -> Result<Frame, FrameError> {
        check_id(id)?;
        if data.len() > 8 {
            return Err(FrameError::TooLong(data.len()));
        }
        let mut buf = [0u8; 8];
        buf[..data.len()].copy_from_slice(data);
        Ok(Frame {
            id,
            rtr: false,
            len: data.len() as u8,
            data: buf,
        })
    }

    /// A remote (RTR) frame requesting `dlc` bytes.
    pub fn remote(id: CanId, dlc: u8) -> Result<Frame, FrameError> {
        check_id(id)?;
        if dlc > 8 {
            return Err(FrameError::TooLong(dlc as usize));
        }
        Ok(Frame {
            id,
            rtr: true,
            len: dlc,
            data: [0; 8],
        })
    }

    /// The identifier.
    pub fn id(&self) -> CanId {
        self.id
    }
    /// True for a remote (RTR) frame.
    pub fn is_remote(&self) -> bool {
        self.rtr
    }
    /// Data length code (0..=8). For an RTR frame, the requested length.
    pub fn dlc(&self) -> u8 {
        self.len
    }
    /// The data bytes (empty for an RTR frame).
    pub fn data(&self) -> &[u8] {
        if self.rtr {
            &[]
        } else {
            &self.data[..self.len as usize]
        }
    }
}

fn check_id(id: CanId) -> Result<(), FrameError> {
    match id {
        CanId::Standard(v) if v > MAX_STANDARD_ID => Err(FrameError::IdOutOfRange(v as u32)),
        CanId::Extended(v) if v > MAX_EXTENDED_ID => Err(FrameError::IdOutOfRange(v)),
        _ => Ok(()),
    }
}
