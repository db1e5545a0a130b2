//! The safety state machine's states.
//!
//! ```text
//!            Start                 drive confirms            Stop
//!   Idle ───────────▶ Arming ─────────────────────▶ Running ──────▶ Stopping
//!    ▲  ◀──── Stop ────┘                               ▲  ◀── Start ──┘ │
//!    │                                                               │ at rest
//!    └───────────────────────────────────────────────────────────────┘ (or timeout)
//!
//!   any state ──(fault)──▶ Fault ──(FaultReset)──▶ Idle
//! ```
//!
//! The transitions are made by [`crate::control::core::ControlCore::step`]; an
//! illegal command is refused there with a reply, never half-applied.

use serde::Serialize;

/// Where the safety state machine is.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum SafetyState {
    /// Zero torque, drive axis idle. Leaves on `Start` (to Arming, if a profile is
    /// loaded) or on a fault (to Fault).
    #[default]
    Idle,
    /// The drive has been asked for torque control and closed loop; zero torque is
    /// commanded until its heartbeat confirms closed loop (to Running). `Stop`
    /// returns to Idle; no confirmation within the arming timeout is a fault.
    Arming,
    /// The active profile's torque is commanded. `Stop` goes to Stopping; a new
    /// profile is switched in bumplessly without leaving Running.
    Running,
    /// The speed is ramped to rest with the stopping gains; at rest (or after the
    /// stopping timeout) the axis is idled (to Idle). `Start` resumes Running.
    Stopping,
    /// Latched: zero torque, axis idle. Only `FaultReset` leaves it (to Idle),
    /// which also clears the drive's errors.
    Fault,
}

impl SafetyState {
    /// Stable numeric code, as sent in telemetry.
    pub fn code(self) -> u8 {
        match self {
            SafetyState::Idle => 0,
            SafetyState::Arming => 1,
            SafetyState::Running => 2,
            SafetyState::Stopping => 3,
            SafetyState::Fault => 4,
        }
    }
    /// Short static name.
    pub fn name(self) -> &'static str {
        match self {
            SafetyState::Idle => "idle",
            SafetyState::Arming => "arming",
            SafetyState::Running => "running",
            SafetyState::Stopping => "stopping",
            SafetyState::Fault => "fault",
        }
    }
    /// True while the drive is (or is being) asked to apply torque.
    pub fn drives_torque(self) -> bool {
        matches!(self, SafetyState::Running | SafetyState::Stopping)
    }
}
