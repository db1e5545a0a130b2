//! Bad input is refused with a typed error that names what is wrong, and no run starts.

use vscreen_model::integrate::{self, Method, State};
use vscreen_model::model::{AssemblyFailure, Singularity};
use vscreen_model::optimize::{self, DeConfig};
use vscreen_model::{ConfigError, Model, ModelError, Params};

fn field_of(e: &ModelError) -> Option<&str> {
    match e {
        ModelError::Config(c) => c.field(),
        _ => None,
    }
}

/// A change to the reference parameters.
type Mutation = Box<dyn Fn(&mut Params)>;

#[test]
fn zero_negative_and_nan_parameters_name_their_field() {
    let cases: Vec<(Mutation, &str)> = vec![
        (Box::new(|p| p.masses_kg[2] = 0.0), "masses_kg[2]"),
        (Box::new(|p| p.masses_kg[0] = -0.01), "masses_kg[0]"),
        (Box::new(|p| p.geometry.l3_m = 0.0), "geometry.l3_m"),
        (Box::new(|p| p.geometry.l5_m = -0.2), "geometry.l5_m"),
        (Box::new(|p| p.geometry.l2_m = f64::NAN), "geometry.l2_m"),
        (Box::new(|p| p.geometry.h_m = f64::INFINITY), "geometry.h_m"),
        (Box::new(|p| p.gravity_m_s2 = f64::NAN), "gravity_m_s2"),
        (
            Box::new(|p| p.friction.viscous_nm_per_rad_s = -1.0),
            "friction.viscous_nm_per_rad_s",
        ),
    ];
    for (mutate, field) in cases {
        let mut p = Params::reference();
        mutate(&mut p);
        let e = Model::new(p).unwrap_err();
        assert_eq!(field_of(&e), Some(field), "{e}");
        assert!(e.to_string().contains(field), "{e}");
    }
}

/// A four-bar that is not a crank-rocker opens somewhere in the turn: refused, with the
/// crank angle.
#[test]
fn geometry_that_cannot_assemble_over_a_turn_is_refused() {
    let mut p = Params::reference();
    p.geometry.l2_m = 0.33; // l2 + l3 < l7 + l1: the loop opens with the crank away from R4
    match Model::new(p).unwrap_err() {
        ModelError::CannotAssemble { q_rad, reason } => {
            assert_eq!(reason, AssemblyFailure::FourBarLoopOpen);
            assert!((0.0..=core::f64::consts::TAU).contains(&q_rad));
        }
        e => panic!("unexpected {e}"),
    }
    let mut p = Params::reference();
    p.geometry.l5_m = 0.05; // the strut cannot reach S7
    let e = Model::new(p).unwrap_err();
    assert!(
        matches!(
            e,
            ModelError::CannotAssemble {
                reason: AssemblyFailure::StrutCannotReach,
                ..
            }
        ),
        "{e}"
    );
    assert!(e.to_string().contains("q = "), "{e}");
}

/// A change-point four-bar (l1 + l7 = l2 + l3): at q = pi the coupler and rocker are
/// aligned (toggle), where the velocity coefficients are unbounded. Refused.
#[test]
fn toggle_four_bar_is_refused() {
    let mut p = Params::reference();
    p.geometry.l2_m = p.geometry.l1_m + p.geometry.l7_m - p.geometry.l3_m;
    let e = Model::new(p).unwrap_err();
    match e {
        ModelError::Singular {
            q_rad,
            reason: Singularity::FourBarToggle,
        }
        | ModelError::CannotAssemble {
            q_rad,
            reason: AssemblyFailure::FourBarLoopOpen,
        } => {
            assert!((q_rad - core::f64::consts::PI).abs() < 0.05, "{e}");
        }
        e => panic!("unexpected {e}"),
    }
}

/// A strut that is just long enough for the turn touches its tangent configuration:
/// singular (or unreachable) somewhere, never silently accepted with infinite beta'.
#[test]
fn strut_at_its_reach_limit_is_refused() {
    // Shrink l5 until the model is refused; the last accepted model must still be sound
    // and the first refused one must say why.
    let mut l5 = 0.285;
    loop {
        let mut p = Params::reference();
        p.geometry.l5_m = l5;
        match Model::new(p) {
            Ok(m) => assert!(m.terms(1.0).unwrap().h_kg_m2 > 0.0),
            Err(e) => {
                assert!(
                    matches!(
                        e,
                        ModelError::CannotAssemble { .. }
                            | ModelError::Singular {
                                reason: Singularity::StrutTangent | Singularity::BetaBranchJump,
                                ..
                            }
                    ),
                    "{e}"
                );
                break;
            }
        }
        l5 -= 0.005;
        assert!(l5 > 0.0, "never refused");
    }
}

#[test]
fn non_finite_dynamics_inputs_are_refused() {
    let m = Model::new(Params::reference()).unwrap();
    let e = m.forward(f64::NAN, 0.0, 0.0).unwrap_err();
    assert!(
        matches!(e, ModelError::NonFinite { what: "q_rad", .. }),
        "{e}"
    );
    let e = m.forward(1.0, f64::INFINITY, 0.0).unwrap_err();
    assert!(
        matches!(
            e,
            ModelError::NonFinite {
                what: "qd_rad_s",
                ..
            }
        ),
        "{e}"
    );
    let e = m.forward_full(1.0, 0.0, f64::NAN).unwrap_err();
    assert!(
        matches!(e, ModelError::NonFinite { what: "tau_nm", .. }),
        "{e}"
    );
    let e = m.inverse(1.0, 0.0, f64::NAN).unwrap_err();
    assert!(
        matches!(
            e,
            ModelError::NonFinite {
                what: "qdd_rad_s2",
                ..
            }
        ),
        "{e}"
    );
    assert!(m.pose(f64::NEG_INFINITY).is_err());
    // Finite but absurd inputs that overflow inside are caught at the output, never NaN.
    let e = m.platform(1.0, 1e200, 0.0).unwrap_err();
    assert!(
        matches!(
            e,
            ModelError::NonFinite {
                what: "platform state",
                ..
            }
        ),
        "{e}"
    );
    let e = m.forward(1.0, 1e200, 0.0).unwrap_err();
    assert!(
        matches!(
            e,
            ModelError::NonFinite {
                what: "qdd_rad_s2",
                ..
            }
        ),
        "{e}"
    );
    let e = m.inverse(1.0, 1e200, 0.0).unwrap_err();
    assert!(
        matches!(e, ModelError::NonFinite { what: "tau_nm", .. }),
        "{e}"
    );
    assert!(m.energy(1.0, f64::NAN).is_err());
}

#[test]
fn bad_time_steps_are_refused_before_any_step() {
    let m = Model::new(Params::reference()).unwrap();
    let s0 = State {
        t_s: 0.0,
        q_rad: 1.2,
        qd_rad_s: 1.0,
    };
    for dt in [0.0, -1e-4, f64::NAN] {
        let mut samples = 0;
        let e = integrate::simulate(&m, s0, 0.05, dt, 0.15, Method::Euler, |_| samples += 1)
            .unwrap_err();
        assert_eq!(samples, 0, "no run starts");
        assert!(e.to_string().contains("dt_s"), "{e}");
        let mut s = s0;
        assert!(integrate::step(&m, &mut s, 0.05, dt, Method::Rk4).is_err());
        assert_eq!(s, s0, "state untouched");
    }
    let e = integrate::simulate(&m, s0, 0.05, 1e-4, -1.0, Method::Euler, |_| {}).unwrap_err();
    assert!(e.to_string().contains("t_end_s"), "{e}");
    let bad = State {
        q_rad: f64::NAN,
        ..s0
    };
    assert!(integrate::simulate(&m, bad, 0.05, 1e-4, 0.1, Method::Euler, |_| {}).is_err());
    let e = integrate::simulate(&m, s0, f64::NAN, 1e-4, 0.1, Method::Euler, |_| {}).unwrap_err();
    assert!(e.to_string().contains("tau_nm"), "{e}");
}

#[test]
fn bad_optimizer_settings_name_their_field() {
    let p = Params::reference();
    let cases: Vec<(DeConfig, &str)> = vec![
        (
            DeConfig {
                pop: 3,
                ..DeConfig::default()
            },
            "pop",
        ),
        (
            DeConfig {
                iters: 0,
                ..DeConfig::default()
            },
            "iters",
        ),
        (
            DeConfig {
                cr_range: (0.8, 1.2),
                ..DeConfig::default()
            },
            "cr_range.1",
        ),
        (
            DeConfig {
                f_range: (-0.1, 1.0),
                ..DeConfig::default()
            },
            "f_range.0",
        ),
        (
            DeConfig {
                m_min_g: 1000.0,
                ..DeConfig::default()
            },
            "m_min_g",
        ),
        (
            DeConfig {
                m_min_g: f64::NAN,
                ..DeConfig::default()
            },
            "m_min_g",
        ),
        (
            DeConfig {
                bounds_g: [
                    (7.0, 25.0),
                    (44.0, 176.0),
                    (33.0, 124.0),
                    (122.0, 21.0),
                    (22.0, 66.0),
                ],
                ..DeConfig::default()
            },
            "bounds_g[3].1",
        ),
        (
            DeConfig {
                bounds_g: [
                    (0.0, 25.0),
                    (44.0, 176.0),
                    (33.0, 124.0),
                    (21.0, 122.0),
                    (22.0, 66.0),
                ],
                ..DeConfig::default()
            },
            "bounds_g[0].0",
        ),
    ];
    for (cfg, field) in cases {
        let e = optimize::differential_evolution(&p, &cfg).unwrap_err();
        assert_eq!(field_of(&e), Some(field), "{e}");
    }
    let e = optimize::exact_optimum(&p, &optimize::TABLE1_BOUNDS_G, 1e4).unwrap_err();
    assert_eq!(field_of(&e), Some("m_min_g"));
    assert!(matches!(
        Params::from_toml_str("masses_kg = [1.0, 2.0]"),
        Err(ConfigError::Toml(_))
    ));
}
