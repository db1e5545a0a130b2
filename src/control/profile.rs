//! Torque profiles as the control loop runs them.
//!
//! An operator writes a profile as a TOML file (parsed and validated by
//! [`crate::operator`]); the loop receives it in this compiled, fixed-size form,
//! so swapping profiles at a tick boundary never touches the heap.

/// Most points a periodic torque table may have.
pub const MAX_TABLE_POINTS: usize = 256;

/// How the loop computes the R1 torque.
#[derive(Clone, Debug, PartialEq)]
pub enum ProfileMode {
    /// A constant torque at R1, N*m.
    Constant {
        /// Commanded torque, N*m (counterclockwise about +x positive).
        torque_nm: f64,
    },
    /// A periodic table of torque over crank angle, interpolated smoothly
    /// (periodic cubic), covering the whole turn.
    Table {
        /// Crank angles, rad, strictly increasing within [0, 2*pi).
        angle_rad: heapless::Vec<f64, MAX_TABLE_POINTS>,
        /// Torque at each angle, N*m.
        torque_nm: heapless::Vec<f64, MAX_TABLE_POINTS>,
    },
    /// Hold a target screen frequency (one screen cycle per crank turn) with the
    /// model's inverse-dynamics feedforward plus PI feedback on crank speed.
    Speed {
        /// Target screen (= crank) frequency, Hz.
        target_hz: f64,
        /// Proportional gain, N*m per rad/s of speed error.
        kp_nm_s_per_rad: f64,
        /// Integral gain, N*m per rad of integrated speed error.
        ki_nm_per_rad: f64,
    },
}

/// A profile's own limits; they can only tighten the daemon's configured limits.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ProfileLimits {
    /// Largest |torque| the profile may command, N*m.
    pub torque_nm: f64,
    /// Largest |crank speed| the profile may reach, rad/s.
    pub speed_rad_s: f64,
}

/// A validated profile, ready for the loop.
#[derive(Clone, Debug, PartialEq)]
pub struct TorqueProfile {
    /// Operator-facing name.
    pub name: heapless::String<64>,
    /// What to command.
    pub mode: ProfileMode,
    /// Time to ramp from the torque/speed in force to this profile's, s.
    pub ramp_s: f64,
    /// The profile's limits.
    pub limits: ProfileLimits,
    /// Hash of the profile file's content (set by the operator side; identifies
    /// what was applied in logs and status).
    pub content_hash: u64,
}
