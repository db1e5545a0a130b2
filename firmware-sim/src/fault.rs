//! Fault injection: a schedule of things going wrong, in plant time.
//!
//! A [`FaultPlan`] is a list of [`Fault`]s, each a [`FaultKind`] that takes effect at
//! `at_s` seconds of plant time (from the plant's start). Effects persist until another
//! fault changes them (e.g. `DropRx { probability: 0.0 }` ends a drop phase,
//! `EncoderResume` unfreezes the encoder, `Resume` ends silence).
//!
//! The same plan comes from the library (tests build it) or the command line
//! (`--fault KIND[=VALUE]@AT_S`, parsed by [`Fault::parse`]):
//!
//! | CLI                     | effect                                                            |
//! |-------------------------|-------------------------------------------------------------------|
//! | `drop-rx=P@T`           | each received frame is lost with probability P                     |
//! | `drop-tx=P@T`           | each transmitted frame is lost with probability P                  |
//! | `delay-tx=MS@T`         | every transmitted frame leaves MS milliseconds late                |
//! | `delay-rx=MS@T`         | every received frame reaches the drive MS milliseconds late        |
//! | `encoder-freeze@T`      | the encoder count stops changing (the PLL velocity decays to 0)    |
//! | `encoder-resume@T`      | the encoder reads again                                            |
//! | `silent@T`              | the node transmits nothing at all (dead CAN transceiver)           |
//! | `resume@T`              | it transmits again                                                 |
//! | `over-current@T`        | the drive trips on over-current (error latched, axis to IDLE)      |
//! | `under-voltage@T`       | DC bus sags to a third of nominal (at most 90 % of the trip level); the drive trips DC_BUS_UNDER_VOLTAGE |
//! | `jam=NM@T`              | Coulomb friction at R1 ramps up by NM N·m over `JAM_RAMP_S` (stalls the crank) |
//! | `broken-strut@T`        | the strut S6-S7 breaks: see [`crate::mechanism`]                   |
//! | `garbage=HZ@T`          | random frames on random 11-bit ids at HZ frames/s                  |
//! | `bus-off@T`             | bus-off: the plant stops transmitting and receiving; with a bus-off hook (the virtual bus) a `BusEvent::BusOff` is injected on the bus, so every node sees it |
//! | `bus-restart@T`         | the controller restarts (`BusEvent::Restarted` via the hook) and the plant talks again |

use thiserror::Error;

/// How long a jam takes to build up to its full friction, s. A jam is a stone wedging in,
/// not an instantaneous lock: a ramp lets a controller's residual see it growing.
pub const JAM_RAMP_S: f64 = 0.5;

/// One thing that goes wrong.
#[derive(Clone, Copy, Debug, PartialEq)]
#[non_exhaustive]
pub enum FaultKind {
    /// Received frames are lost with this probability (0..=1).
    DropRx {
        /// Probability per frame.
        probability: f64,
    },
    /// Transmitted frames are lost with this probability (0..=1).
    DropTx {
        /// Probability per frame.
        probability: f64,
    },
    /// Transmitted frames are held back by this delay (0 ends the delay).
    DelayTx {
        /// Delay, s.
        delay_s: f64,
    },
    /// Received frames reach the drive this much later (0 ends the delay).
    DelayRx {
        /// Delay, s.
        delay_s: f64,
    },
    /// The encoder count freezes.
    EncoderFreeze,
    /// The encoder reads again.
    EncoderResume,
    /// The node sends no frames at all.
    Silent,
    /// The node sends frames again.
    Resume,
    /// Over-current trip (the drive's current-limit violation error).
    OverCurrent,
    /// DC bus under-voltage: the bus voltage sags and the drive trips.
    UnderVoltage,
    /// R1 friction rises by this much (Coulomb, N·m) over [`JAM_RAMP_S`].
    Jam {
        /// Added Coulomb friction at full jam, N·m.
        friction_nm: f64,
    },
    /// The strut breaks.
    BrokenStrut,
    /// Garbage frames on random ids at this rate (0 stops them).
    Garbage {
        /// Frames per second.
        rate_hz: f64,
    },
    /// The plant's CAN controller goes bus-off.
    BusOff,
    /// The controller recovers from bus-off (`Restarted`) and transmits again.
    BusRestart,
}

/// A fault and when it strikes.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Fault {
    /// Plant time at which it takes effect, s (≥ 0).
    pub at_s: f64,
    /// What happens.
    pub kind: FaultKind,
}

/// Why a fault specification was refused.
#[derive(Clone, Debug, PartialEq, Error)]
#[non_exhaustive]
pub enum FaultError {
    /// The `@AT_S` part is missing.
    #[error("fault `{0}`: missing `@TIME_S` (e.g. `encoder-freeze@5.0`)")]
    MissingTime(String),
    /// The time is not a finite number ≥ 0.
    #[error("fault `{spec}`: time `{time}` is not a finite number of seconds >= 0")]
    BadTime {
        /// The whole specification.
        spec: String,
        /// The time text.
        time: String,
    },
    /// Unknown fault name.
    #[error("fault `{0}`: unknown kind (known: drop-rx, drop-tx, delay-tx, delay-rx, encoder-freeze, encoder-resume, silent, resume, over-current, under-voltage, jam, broken-strut, garbage, bus-off, bus-restart)")]
    UnknownKind(String),
    /// The kind needs `=VALUE` and has none, or has one it does not take.
    #[error("fault `{spec}`: {why}")]
    BadValue {
        /// The whole specification.
        spec: String,
        /// What is wrong with the value.
        why: &'static str,
    },
}

fn value_in(
    spec: &str,
    v: Option<&str>,
    lo: f64,
    hi: f64,
    why: &'static str,
) -> Result<f64, FaultError> {
    let bad = || FaultError::BadValue {
        spec: spec.to_string(),
        why,
    };
    let x: f64 = v.ok_or_else(bad)?.trim().parse().map_err(|_| bad())?;
    if x.is_finite() && x >= lo && x <= hi {
        Ok(x)
    } else {
        Err(bad())
    }
}

impl Fault {
    /// Check the fault's numbers (finite, in range). Names what is wrong.
    pub fn validate(&self) -> Result<(), FaultError> {
        let spec = format!("{:?}", self);
        let bad = |why| {
            Err(FaultError::BadValue {
                spec: spec.clone(),
                why,
            })
        };
        if !(self.at_s.is_finite() && self.at_s >= 0.0) {
            return Err(FaultError::BadTime {
                spec: spec.clone(),
                time: self.at_s.to_string(),
            });
        }
        match self.kind {
            FaultKind::DropRx { probability } | FaultKind::DropTx { probability }
                if !(0.0..=1.0).contains(&probability) =>
            {
                bad("probability must be within 0..=1")
            }
            FaultKind::DelayTx { delay_s }
                if !(delay_s.is_finite() && (0.0..=10.0).contains(&delay_s)) =>
            {
                bad("delay must be within 0..=10 s")
            }
            FaultKind::Jam { friction_nm } if !(friction_nm.is_finite() && friction_nm >= 0.0) => {
                bad("jam friction must be a finite torque >= 0 N*m")
            }
            FaultKind::Garbage { rate_hz }
                if !(rate_hz.is_finite() && (0.0..=100_000.0).contains(&rate_hz)) =>
            {
                bad("garbage rate must be within 0..=100000 frames/s")
            }
            _ => Ok(()),
        }
    }

    /// Parse `KIND[=VALUE]@AT_S`, e.g. `encoder-freeze@5.0`, `drop-rx=0.01@0`, `jam=0.5@3`,
    /// `delay-tx=5@1` (milliseconds), `garbage=10@0`.
    pub fn parse(spec: &str) -> Result<Fault, FaultError> {
        let (head, time) = spec
            .rsplit_once('@')
            .ok_or_else(|| FaultError::MissingTime(spec.to_string()))?;
        let at_s: f64 = time
            .trim()
            .parse()
            .ok()
            .filter(|t: &f64| t.is_finite() && *t >= 0.0)
            .ok_or_else(|| FaultError::BadTime {
                spec: spec.to_string(),
                time: time.to_string(),
            })?;
        let (name, value) = match head.split_once('=') {
            Some((n, v)) => (n.trim(), Some(v)),
            None => (head.trim(), None),
        };
        let no_value = |k: FaultKind| {
            if value.is_some() {
                Err(FaultError::BadValue {
                    spec: spec.to_string(),
                    why: "this fault takes no `=VALUE`",
                })
            } else {
                Ok(k)
            }
        };
        let kind = match name {
            "drop-rx" => FaultKind::DropRx {
                probability: value_in(
                    spec,
                    value,
                    0.0,
                    1.0,
                    "needs `=P`, a probability within 0..=1",
                )?,
            },
            "drop-tx" => FaultKind::DropTx {
                probability: value_in(
                    spec,
                    value,
                    0.0,
                    1.0,
                    "needs `=P`, a probability within 0..=1",
                )?,
            },
            "delay-tx" => FaultKind::DelayTx {
                delay_s: value_in(
                    spec,
                    value,
                    0.0,
                    10_000.0,
                    "needs `=MS`, a delay within 0..=10000 ms",
                )? * 1e-3,
            },
            "delay-rx" => FaultKind::DelayRx {
                delay_s: value_in(
                    spec,
                    value,
                    0.0,
                    10_000.0,
                    "needs `=MS`, a delay within 0..=10000 ms",
                )? * 1e-3,
            },
            "encoder-freeze" => no_value(FaultKind::EncoderFreeze)?,
            "encoder-resume" => no_value(FaultKind::EncoderResume)?,
            "silent" => no_value(FaultKind::Silent)?,
            "resume" => no_value(FaultKind::Resume)?,
            "over-current" => no_value(FaultKind::OverCurrent)?,
            "under-voltage" => no_value(FaultKind::UnderVoltage)?,
            "jam" => FaultKind::Jam {
                friction_nm: value_in(
                    spec,
                    value,
                    0.0,
                    1.0e3,
                    "needs `=NM`, the added friction within 0..=1000 N*m",
                )?,
            },
            "broken-strut" => no_value(FaultKind::BrokenStrut)?,
            "garbage" => FaultKind::Garbage {
                rate_hz: value_in(
                    spec,
                    value,
                    0.0,
                    100_000.0,
                    "needs `=HZ`, frames per second within 0..=100000",
                )?,
            },
            "bus-off" => no_value(FaultKind::BusOff)?,
            "bus-restart" => no_value(FaultKind::BusRestart)?,
            _ => return Err(FaultError::UnknownKind(spec.to_string())),
        };
        Ok(Fault { at_s, kind })
    }
}

/// A schedule of faults, applied in time order.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct FaultPlan {
    faults: Vec<Fault>,
}

impl FaultPlan {
    /// No faults.
    pub fn none() -> FaultPlan {
        FaultPlan::default()
    }

    /// A plan from a list (sorted by time here; ties keep their order).
    pub fn new(mut faults: Vec<Fault>) -> Result<FaultPlan, FaultError> {
        for f in &faults {
            f.validate()?;
        }
        faults.sort_by(|a, b| a.at_s.total_cmp(&b.at_s));
        Ok(FaultPlan { faults })
    }

    /// Add one fault (kept sorted).
    pub fn push(&mut self, fault: Fault) -> Result<(), FaultError> {
        fault.validate()?;
        let i = self.faults.partition_point(|f| f.at_s <= fault.at_s);
        self.faults.insert(i, fault);
        Ok(())
    }

    /// The faults in time order.
    pub fn faults(&self) -> &[Fault] {
        &self.faults
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_every_kind() {
        let cases = [
            ("drop-rx=0.01@0", FaultKind::DropRx { probability: 0.01 }),
            ("drop-tx=0.5@1", FaultKind::DropTx { probability: 0.5 }),
            ("delay-tx=5@1", FaultKind::DelayTx { delay_s: 0.005 }),
            ("delay-rx=2@1", FaultKind::DelayRx { delay_s: 0.002 }),
            ("encoder-freeze@5.0", FaultKind::EncoderFreeze),
            ("encoder-resume@6", FaultKind::EncoderResume),
            ("silent@2", FaultKind::Silent),
            ("resume@3", FaultKind::Resume),
            ("over-current@1", FaultKind::OverCurrent),
            ("under-voltage@1", FaultKind::UnderVoltage),
            ("jam=0.5@3", FaultKind::Jam { friction_nm: 0.5 }),
            ("broken-strut@2", FaultKind::BrokenStrut),
            ("garbage=10@0", FaultKind::Garbage { rate_hz: 10.0 }),
            ("bus-off@4", FaultKind::BusOff),
            ("bus-restart@5", FaultKind::BusRestart),
        ];
        for (s, k) in cases {
            let f = Fault::parse(s).unwrap_or_else(|e| panic!("{s}: {e}"));
            assert_eq!(f.kind, k, "{s}");
        }
        assert_eq!(Fault::parse("silent@2.5").unwrap().at_s, 2.5);
    }

    #[test]
    fn bad_specs_give_named_errors() {
        assert!(matches!(
            Fault::parse("silent"),
            Err(FaultError::MissingTime(_))
        ));
        assert!(matches!(
            Fault::parse("silent@-1"),
            Err(FaultError::BadTime { .. })
        ));
        assert!(matches!(
            Fault::parse("silent@nan"),
            Err(FaultError::BadTime { .. })
        ));
        assert!(matches!(
            Fault::parse("melt@1"),
            Err(FaultError::UnknownKind(_))
        ));
        assert!(matches!(
            Fault::parse("drop-rx@1"),
            Err(FaultError::BadValue { .. })
        ));
        assert!(matches!(
            Fault::parse("drop-rx=2@1"),
            Err(FaultError::BadValue { .. })
        ));
        assert!(matches!(
            Fault::parse("silent=1@1"),
            Err(FaultError::BadValue { .. })
        ));
        let e = Fault::parse("jam=x@1").unwrap_err().to_string();
        assert!(e.contains("jam=x@1"), "{e}");
    }

    #[test]
    fn plan_is_sorted_and_validated() {
        let p = FaultPlan::new(vec![
            Fault {
                at_s: 2.0,
                kind: FaultKind::Resume,
            },
            Fault {
                at_s: 1.0,
                kind: FaultKind::Silent,
            },
        ])
        .unwrap();
        assert_eq!(p.faults()[0].kind, FaultKind::Silent);
        assert!(FaultPlan::new(vec![Fault {
            at_s: 0.0,
            kind: FaultKind::DropTx { probability: -0.1 }
        }])
        .is_err());
    }
}
