//! Torque profiles as the control loop runs them.
//!
//! An operator writes a profile as a TOML file (parsed and validated by
//! [`crate::operator`]); the loop receives it in this compiled, fixed-size form,
//! so swapping profiles at a tick boundary never touches the heap.

/// Most points a periodic torque table may have.
pub const MAX_TABLE_POINTS: usize = 256;

/// Most steps a speed sequence may have (an identification run needs ~10).
pub const MAX_SEQUENCE_STEPS: usize = 32;

/// One step of a speed sequence: ramp the speed reference linearly from the
/// previous step's target (the first step: from the speed in force) to
/// `target_hz` over `ramp_s`, then hold it for `hold_s`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SequenceStep {
    /// Target screen (= crank) frequency, Hz.
    pub target_hz: f64,
    /// Time to ramp to the target, s (0: a step in the reference).
    pub ramp_s: f64,
    /// Time to hold the target before the next step, s (the last step's target
    /// is held until the operator stops or applies another profile).
    pub hold_s: f64,
}

/// How the loop computes the R1 torque.
// The table variant is ~4 KiB on purpose: fixed-size, so a profile moves into
// the loop by value and is dropped there without touching the heap.
#[allow(clippy::large_enum_variant)]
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
        kp_nm_per_rad_s: f64,
        /// Integral gain, N*m per rad of integrated speed error.
        ki_nm_per_rad: f64,
    },
    /// A sequence of speed targets, each reached by a linear ramp and held, with
    /// the same feedforward and PI as `Speed` (an excitation for `vscreen
    /// identify`: accelerations, decelerations and holds at several speeds).
    Sequence {
        /// The steps, run once in order; the last target is then held.
        steps: heapless::Vec<SequenceStep, MAX_SEQUENCE_STEPS>,
        /// Proportional gain, N*m per rad/s of speed error.
        kp_nm_per_rad_s: f64,
        /// Integral gain, N*m per rad of integrated speed error.
        ki_nm_per_rad: f64,
    },
}

impl ProfileMode {
    /// The speed loop's PI gains (kp N*m per rad/s, ki N*m per rad), for the
    /// modes that close a speed loop.
    pub fn speed_gains(&self) -> Option<(f64, f64)> {
        match self {
            ProfileMode::Speed {
                kp_nm_per_rad_s,
                ki_nm_per_rad,
                ..
            }
            | ProfileMode::Sequence {
                kp_nm_per_rad_s,
                ki_nm_per_rad,
                ..
            } => Some((*kp_nm_per_rad_s, *ki_nm_per_rad)),
            ProfileMode::Constant { .. } | ProfileMode::Table { .. } => None,
        }
    }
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

/// Why the loop refused a profile (the operator side checks the same things with
/// file and line; the loop checks again because it trusts nothing it receives).
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum ProfileError {
    /// A number in the profile is not finite.
    #[error("profile field {0} is not a finite number")]
    NonFinite(&'static str),
    /// A limit is not positive or is above the daemon's.
    #[error("profile limit {0} is not positive or exceeds the daemon's limit")]
    LimitAboveDaemon(&'static str),
    /// The table is empty, lengths differ, or angles are not strictly increasing within [0, 2*pi).
    #[error("profile table is empty, mismatched, or its angles are not strictly increasing within [0, 2*pi)")]
    BadTable,
    /// A constant or table torque exceeds the profile's torque limit.
    #[error("profile torque exceeds its torque limit")]
    TorqueAboveLimit,
    /// The target speed exceeds the profile's speed limit.
    #[error("profile target speed exceeds its speed limit")]
    SpeedAboveLimit,
    /// A gain or the ramp time is negative.
    #[error("profile field {0} is negative")]
    Negative(&'static str),
    /// A speed sequence without steps.
    #[error("profile sequence has no steps")]
    EmptySequence,
}

impl TorqueProfile {
    /// Check the profile against the daemon's limits. No allocation (the loop calls it).
    pub fn validate(&self, daemon: &crate::control::params::Limits) -> Result<(), ProfileError> {
        let finite = |v: f64, f: &'static str| {
            if v.is_finite() {
                Ok(())
            } else {
                Err(ProfileError::NonFinite(f))
            }
        };
        finite(self.ramp_s, "ramp_s")?;
        if self.ramp_s < 0.0 {
            return Err(ProfileError::Negative("ramp_s"));
        }
        finite(self.limits.torque_nm, "limits.torque_nm")?;
        finite(self.limits.speed_rad_s, "limits.speed_rad_s")?;
        if !(self.limits.torque_nm > 0.0 && self.limits.torque_nm <= daemon.torque_nm) {
            return Err(ProfileError::LimitAboveDaemon("limits.torque_nm"));
        }
        if !(self.limits.speed_rad_s > 0.0 && self.limits.speed_rad_s <= daemon.speed_rad_s) {
            return Err(ProfileError::LimitAboveDaemon("limits.speed_rad_s"));
        }
        match &self.mode {
            ProfileMode::Constant { torque_nm } => {
                finite(*torque_nm, "torque_nm")?;
                if torque_nm.abs() > self.limits.torque_nm {
                    return Err(ProfileError::TorqueAboveLimit);
                }
            }
            ProfileMode::Table {
                angle_rad,
                torque_nm,
            } => {
                if angle_rad.is_empty() || angle_rad.len() != torque_nm.len() {
                    return Err(ProfileError::BadTable);
                }
                let mut prev = -1.0;
                for (&a, &t) in angle_rad.iter().zip(torque_nm.iter()) {
                    finite(a, "table.angle")?;
                    finite(t, "table.torque")?;
                    if !(a > prev && (0.0..core::f64::consts::TAU).contains(&a)) {
                        return Err(ProfileError::BadTable);
                    }
                    if t.abs() > self.limits.torque_nm {
                        return Err(ProfileError::TorqueAboveLimit);
                    }
                    prev = a;
                }
            }
            ProfileMode::Speed {
                target_hz,
                kp_nm_per_rad_s,
                ki_nm_per_rad,
            } => {
                finite(*target_hz, "target_hz")?;
                finite(*kp_nm_per_rad_s, "kp_nm_per_rad_s")?;
                finite(*ki_nm_per_rad, "ki_nm_per_rad")?;
                if *kp_nm_per_rad_s < 0.0 {
                    return Err(ProfileError::Negative("kp_nm_per_rad_s"));
                }
                if *ki_nm_per_rad < 0.0 {
                    return Err(ProfileError::Negative("ki_nm_per_rad"));
                }
                if (target_hz * core::f64::consts::TAU).abs() > self.limits.speed_rad_s {
                    return Err(ProfileError::SpeedAboveLimit);
                }
            }
            ProfileMode::Sequence {
                steps,
                kp_nm_per_rad_s,
                ki_nm_per_rad,
            } => {
                finite(*kp_nm_per_rad_s, "kp_nm_per_rad_s")?;
                finite(*ki_nm_per_rad, "ki_nm_per_rad")?;
                if *kp_nm_per_rad_s < 0.0 {
                    return Err(ProfileError::Negative("kp_nm_per_rad_s"));
                }
                if *ki_nm_per_rad < 0.0 {
                    return Err(ProfileError::Negative("ki_nm_per_rad"));
                }
                if steps.is_empty() {
                    return Err(ProfileError::EmptySequence);
                }
                for s in steps {
                    finite(s.target_hz, "sequence.target_hz")?;
                    finite(s.ramp_s, "sequence.ramp_s")?;
                    finite(s.hold_s, "sequence.hold_s")?;
                    if s.ramp_s < 0.0 {
                        return Err(ProfileError::Negative("sequence.ramp_s"));
                    }
                    if s.hold_s < 0.0 {
                        return Err(ProfileError::Negative("sequence.hold_s"));
                    }
                    if (s.target_hz * core::f64::consts::TAU).abs() > self.limits.speed_rad_s {
                        return Err(ProfileError::SpeedAboveLimit);
                    }
                }
            }
        }
        Ok(())
    }

    /// A speed-hold profile (for the demo, tests and a daemon without a saved profile).
    pub fn speed_hold(
        name: &str,
        target_hz: f64,
        ramp_s: f64,
        limits: ProfileLimits,
    ) -> TorqueProfile {
        let mut n = heapless::String::new();
        for c in name.chars() {
            if n.push(c).is_err() {
                break;
            }
        }
        TorqueProfile {
            name: n,
            // Gains tuned on the virtual prototype (crank inertia ~1e-3 kg*m^2 with the
            // rotor): ~30 rad/s speed-loop bandwidth, integral corner ~8 rad/s.
            mode: ProfileMode::Speed {
                target_hz,
                kp_nm_per_rad_s: 0.03,
                ki_nm_per_rad: 0.25,
            },
            ramp_s,
            limits,
            content_hash: 0,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn seq(steps: &[(f64, f64, f64)]) -> TorqueProfile {
        let mut v = heapless::Vec::new();
        for &(target_hz, ramp_s, hold_s) in steps {
            v.push(SequenceStep {
                target_hz,
                ramp_s,
                hold_s,
            })
            .unwrap();
        }
        TorqueProfile {
            name: heapless::String::new(),
            mode: ProfileMode::Sequence {
                steps: v,
                kp_nm_per_rad_s: 0.03,
                ki_nm_per_rad: 0.25,
            },
            ramp_s: 1.0,
            limits: ProfileLimits {
                torque_nm: 0.4,
                speed_rad_s: 30.0,
            },
            content_hash: 0,
        }
    }

    /// The loop trusts nothing it receives: a sequence is checked again there.
    #[test]
    fn the_loop_refuses_a_bad_sequence() {
        let daemon = crate::control::params::Limits::default();
        assert_eq!(
            seq(&[(1.0, 1.0, 1.0), (4.0, 0.0, 2.0)]).validate(&daemon),
            Ok(())
        );
        assert_eq!(seq(&[]).validate(&daemon), Err(ProfileError::EmptySequence));
        assert_eq!(
            seq(&[(1.0, 1.0, -1.0)]).validate(&daemon),
            Err(ProfileError::Negative("sequence.hold_s"))
        );
        assert_eq!(
            seq(&[(1.0, f64::NAN, 1.0)]).validate(&daemon),
            Err(ProfileError::NonFinite("sequence.ramp_s"))
        );
        // 5 Hz = 31.4 rad/s, above the profile's 30
        assert_eq!(
            seq(&[(1.0, 1.0, 1.0), (5.0, 1.0, 1.0)]).validate(&daemon),
            Err(ProfileError::SpeedAboveLimit)
        );
        assert_eq!(
            seq(&[(1.0, 1.0, 1.0)]).mode.speed_gains(),
            Some((0.03, 0.25))
        );
    }
}
