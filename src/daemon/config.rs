//! The daemon's configuration file (`/etc/vscreen/vscreen.toml`) (being written).

/// Limits the daemon enforces; profiles may only tighten them.
#[derive(Clone, Copy, Debug, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(default, deny_unknown_fields)]
pub struct Limits {
    /// Largest |torque| commanded at R1, N*m.
    pub torque_nm: f64,
    /// Largest torque change per second, N*m/s.
    pub slew_nm_per_s: f64,
    /// Crank overspeed fault threshold, rad/s.
    pub speed_rad_s: f64,
}

impl Default for Limits {
    fn default() -> Self {
        // 0.5 N*m is 10x the paper's 50 N*mm drive case: headroom for speed-hold
        // against gravity on the reference prototype. 60 rad/s is ~9.5 Hz crank.
        Limits { torque_nm: 0.5, slew_nm_per_s: 50.0, speed_rad_s: 60.0 }
    }
}
