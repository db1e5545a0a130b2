//! # The control step
//!
//! Everything the real-time loop *decides*, as pure code: no bus, no clock, no
//! threads, no allocation. The daemon ([`crate::daemon`]) is the thin edge that
//! feeds it the drive's messages and the time, and turns its decisions into frames.
//!
//! The plant being controlled is one crank (joint R1) driving the screen through
//! the four-bar and the strut. Its state is the crank angle `q` and speed `qd`;
//! the mechanism model maps them to the platform's motion and gives the crank's
//! dynamics `H(q) qdd + C(q) qd^2 + G(q) = tau` (see [`dynamics`]).
//!
//! - [`estimator`]: the drive's encoder estimate to (q, qd) now, age-compensated.
//! - [`law`]: the torque from the active [`profile`] (constant, table, speed-hold
//!   with model feedforward and PI), ramps, bumpless switching, torque/slew limits.
//! - [`residual`]: the model's predicted crank speed against the measured one.
//! - [`safety`]: the state machine (Idle, Arming, Running, Stopping, Fault).
//! - [`fault`]: latched faults versus reported limits, and the fault history.
//! - [`histogram`]: fixed-size latency histograms (jitter, execution time).
//! - [`turns`]: the screen frequency and peak acceleration over whole crank turns.
//! - [`core`]: one tick's decisions, tying the above together.
//! - [`params`]: limits, encoder mapping, fault thresholds (config sections).
pub mod core;
pub mod dynamics;
pub mod estimator;
pub mod fault;
pub mod histogram;
pub mod law;
pub mod params;
pub mod profile;
pub mod residual;
pub mod safety;
pub mod stability;
pub mod turns;

pub use self::core::{Command, ControlCore, DriveActions, DriveState, Heartbeat, StepOutput};
pub use dynamics::{CrankDynamics, PlatformMotion};
pub use fault::{FaultCode, FaultHistory, LimitFlags};
pub use params::{
    ControlParams, EncoderConfig, FaultThresholds, Limits, SpeedSchedule, StopConfig,
};
pub use safety::SafetyState;
