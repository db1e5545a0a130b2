//! Integrators: the paper's Euler scheme as written, convergence orders against a fine
//! RK4 reference, the adaptive Dormand-Prince, and the simulate loop's bookkeeping.

use vscreen_model::integrate::{self, AdaptiveConfig, Driven, Method, State, Stepper};
use vscreen_model::{Model, Params};

fn reference() -> Model {
    Model::new(Params::reference()).expect("reference prototype assembles")
}

const S0: State = State {
    t_s: 0.0,
    q_rad: 1.2,
    qd_rad_s: 1.0,
};
const TAU_NM: f64 = 0.05;
const T_END_S: f64 = 0.15;

fn run(m: &Model, method: Method, steps: u32) -> State {
    let dt = T_END_S / steps as f64;
    integrate::simulate(m, S0, TAU_NM, dt, T_END_S, method, |_| {}).unwrap()
}

/// One Euler step is exactly Eq. (15): qd += qdd dt; q += qd_old dt + qdd dt^2 / 2.
#[test]
fn euler_is_the_papers_equation_15() {
    let m = reference();
    let dt = 1e-4;
    let mut s = S0;
    let qdd = integrate::step(&m, &mut s, TAU_NM, dt, Method::Euler).unwrap();
    assert_eq!(qdd, m.forward(S0.q_rad, S0.qd_rad_s, TAU_NM).unwrap());
    assert_eq!(s.qd_rad_s, S0.qd_rad_s + qdd * dt);
    assert_eq!(s.q_rad, S0.q_rad + S0.qd_rad_s * dt + 0.5 * qdd * dt * dt);
    assert_eq!(s.t_s, dt);
}

/// Error at t = 0.15 s against RK4 with 3000 steps: RK4's falls as dt^4, Euler's as dt.
#[test]
fn convergence_orders_rk4_four_euler_one() {
    let m = reference();
    let truth = run(&m, Method::Rk4, 3000);
    let err = |s: State| (s.q_rad - truth.q_rad).abs() + 0.01 * (s.qd_rad_s - truth.qd_rad_s).abs();
    let order = |method: Method, n: u32| {
        let (e1, e2) = (err(run(&m, method, n)), err(run(&m, method, 2 * n)));
        (e1 / e2).log2()
    };
    let rk4 = [order(Method::Rk4, 50), order(Method::Rk4, 100)];
    let euler = [order(Method::Euler, 600), order(Method::Euler, 1200)];
    for p in rk4 {
        assert!((3.6..4.4).contains(&p), "RK4 order {rk4:?}");
    }
    for p in euler {
        assert!((0.85..1.15).contains(&p), "Euler order {euler:?}");
    }
}

/// Dormand-Prince 5(4) at tight tolerance agrees with fine RK4, with far fewer steps.
#[test]
fn adaptive_dopri_agrees_with_fine_rk4() {
    let m = reference();
    let truth = run(&m, Method::Rk4, 3000);
    let mut s = S0;
    let cfg = AdaptiveConfig {
        rtol: 1e-11,
        atol: 1e-12,
        // Bounded so a broken error estimate fails here instead of running for minutes.
        max_steps: 10_000,
        ..AdaptiveConfig::default()
    };
    let mut last_t = 0.0;
    let stats = integrate::dopri45(
        &Driven {
            model: &m,
            tau_nm: TAU_NM,
        },
        &mut s,
        T_END_S,
        &cfg,
        |st| {
            assert!(st.t_s > last_t);
            last_t = st.t_s;
        },
    )
    .unwrap();
    assert_eq!(s.t_s, T_END_S);
    assert!(
        (s.q_rad - truth.q_rad).abs() < 1e-9,
        "{} vs {}",
        s.q_rad,
        truth.q_rad
    );
    assert!((s.qd_rad_s - truth.qd_rad_s).abs() < 1e-7);
    assert!(stats.accepted < 3000, "{stats:?}");
}

/// simulate: n + 1 samples at t0 + k dt, ends exactly at t_end; the samples' qdd is the
/// model's at that state; the last step is shortened when t_end is off the grid.
#[test]
fn simulate_samples_every_step_and_lands_on_t_end() {
    let m = reference();
    let mut n = 0;
    let mut times = Vec::new();
    let end = integrate::simulate(&m, S0, TAU_NM, 1e-4, 0.15, Method::Euler, |s| {
        n += 1;
        times.push(s.state.t_s);
        let qdd = m
            .forward(s.state.q_rad, s.state.qd_rad_s, s.tau_nm)
            .unwrap();
        assert_eq!(qdd, s.qdd_rad_s2);
    })
    .unwrap();
    assert_eq!(n, 1501);
    assert_eq!(end.t_s, 0.15);
    assert_eq!(times[700], 700.0 * 1e-4);
    // Same trajectory as stepping by hand.
    let mut s = S0;
    for _ in 0..1500 {
        integrate::step(&m, &mut s, TAU_NM, 1e-4, Method::Euler).unwrap();
    }
    assert!((s.q_rad - end.q_rad).abs() < 1e-12);
    // Off-grid end: 0.1 / 0.03 = 3.33 -> 4 steps, the last one 0.01 s.
    let mut t = Vec::new();
    let end = integrate::simulate(&m, S0, TAU_NM, 0.03, 0.1, Method::Rk4, |s| {
        t.push(s.state.t_s)
    })
    .unwrap();
    assert_eq!(t.len(), 5);
    assert_eq!(end.t_s, 0.1);
}

/// A torque function is asked once per step, at the step's start (zero-order hold).
#[test]
fn torque_function_is_sampled_once_per_step() {
    let m = reference();
    let mut calls = 0;
    let tau = |t: f64, _q: f64, _qd: f64| {
        calls += 1;
        if t < 0.05 {
            0.05
        } else {
            -0.05
        }
    };
    let mut taus = Vec::new();
    integrate::simulate(&m, S0, tau, 1e-3, 0.1, Method::Rk4, |s| taus.push(s.tau_nm)).unwrap();
    assert_eq!(calls, 101);
    assert_eq!(taus[10], 0.05);
    assert_eq!(taus[60], -0.05);
}

/// The Stepper works on any Dynamics (here a harmonic oscillator with a known solution).
#[test]
fn stepper_is_generic_over_dynamics() {
    struct Oscillator;
    impl integrate::Dynamics for Oscillator {
        fn qdd_rad_s2(&self, _t: f64, q: f64, _qd: f64) -> Result<f64, vscreen_model::ModelError> {
            Ok(-q)
        }
    }
    let stepper = Stepper::new(Method::Rk4);
    let mut s = State {
        t_s: 0.0,
        q_rad: 1.0,
        qd_rad_s: 0.0,
    };
    for _ in 0..1000 {
        stepper.step(&Oscillator, &mut s, 1e-3).unwrap();
    }
    assert!((s.q_rad - 1f64.cos()).abs() < 1e-12);
    assert!((s.qd_rad_s + 1f64.sin()).abs() < 1e-12);
}

/// Method parses from the CLI spellings.
#[test]
fn method_parses_from_str() {
    assert_eq!("euler".parse::<Method>().unwrap(), Method::Euler);
    assert_eq!("RK4".parse::<Method>().unwrap(), Method::Rk4);
    let e = "heun".parse::<Method>().unwrap_err();
    assert!(
        e.to_string().contains("heun") && e.to_string().contains("rk4"),
        "{e}"
    );
    assert_eq!(Method::Rk4.to_string(), "rk4");
}

/// The harmonic oscillator `q'' = -q` has the known solution `q = cos t`.
struct Oscillator;
impl integrate::Dynamics for Oscillator {
    fn qdd_rad_s2(&self, _t: f64, q: f64, _qd: f64) -> Result<f64, vscreen_model::ModelError> {
        Ok(-q)
    }
}

/// DOPRI 5(4) on the oscillator over one period (2 pi s) at rtol = atol = 1e-8: the
/// error at the end is below 1e-6 and it takes few steps. A wrong coefficient of the
/// embedded 4th-order weights (e.g. the last, 1/40, written 1/30) makes the two solutions
/// differ at first order in h, so the controller shrinks the step without end: the step
/// guard then returns `StepLimit` within 5000 trial steps, and this test fails in
/// milliseconds instead of hanging. Measured with the correct coefficients: 61 accepted
/// steps, 0 rejected (2026-12-15).
#[test]
fn dopri_meets_a_known_solution_in_few_steps() {
    let cfg = AdaptiveConfig {
        rtol: 1e-8,
        atol: 1e-8,
        dt0_s: 1e-3,
        dt_max_s: 1.0,
        max_steps: 5000,
        ..AdaptiveConfig::default()
    };
    let mut s = State {
        t_s: 0.0,
        q_rad: 1.0,
        qd_rad_s: 0.0,
    };
    let t_end = core::f64::consts::TAU;
    let stats = integrate::dopri45(&Oscillator, &mut s, t_end, &cfg, |_| {}).unwrap();
    eprintln!("{stats:?}, q error {:e}", s.q_rad - 1.0);
    assert_eq!(s.t_s, t_end);
    assert!((s.q_rad - 1.0).abs() < 1e-6, "q(2 pi) = {}", s.q_rad);
    assert!(s.qd_rad_s.abs() < 1e-6, "qd(2 pi) = {}", s.qd_rad_s);
    assert!(stats.accepted + stats.rejected < 200, "{stats:?}");
}

/// Order of the method seen from outside: the global error of DOPRI 5(4) falls as
/// ~tol (it is tolerance-proportional), and the step count grows as tol^(-1/5) (a
/// 5th-order method): from rtol 1e-6 to 1e-11 the steps grow ~10x, not 1e5x.
#[test]
fn dopri_step_count_grows_as_the_fifth_root_of_the_tolerance() {
    let steps = |tol: f64| {
        let cfg = AdaptiveConfig {
            rtol: tol,
            atol: tol,
            dt0_s: 1e-3,
            dt_max_s: 1.0,
            max_steps: 100_000,
            ..AdaptiveConfig::default()
        };
        let mut s = State {
            t_s: 0.0,
            q_rad: 1.0,
            qd_rad_s: 0.0,
        };
        let st = integrate::dopri45(&Oscillator, &mut s, 10.0, &cfg, |_| {}).unwrap();
        (st.accepted, (s.q_rad - 10f64.cos()).abs())
    };
    let (n6, e6) = steps(1e-6);
    let (n11, e11) = steps(1e-11);
    eprintln!("rtol 1e-6: {n6} steps, error {e6:e}; rtol 1e-11: {n11} steps, error {e11:e}");
    let growth = n11 as f64 / n6 as f64;
    assert!(
        (5.0..20.0).contains(&growth),
        "step growth {growth} ({n6} -> {n11})"
    );
    assert!(e11 < 1e-8 && e6 < 1e-4, "errors {e6:e}, {e11:e}");
}

/// The step guard: a budget too small for the run ends it with `StepLimit`, naming the
/// time reached, and leaves the state at the last accepted step.
#[test]
fn dopri_step_guard_returns_a_typed_error() {
    let cfg = AdaptiveConfig {
        rtol: 1e-12,
        atol: 1e-12,
        max_steps: 10,
        ..AdaptiveConfig::default()
    };
    let mut s = State {
        t_s: 0.0,
        q_rad: 1.0,
        qd_rad_s: 0.0,
    };
    let mut last = s;
    let e = integrate::dopri45(&Oscillator, &mut s, 100.0, &cfg, |st| last = *st).unwrap_err();
    match e {
        vscreen_model::ModelError::StepLimit {
            limit,
            t_s,
            t_end_s,
            ..
        } => {
            assert_eq!(limit, 10);
            assert_eq!(t_end_s, 100.0);
            assert!(t_s > 0.0 && t_s < 1.0, "{t_s}");
        }
        other => panic!("expected StepLimit, got {other:?}"),
    }
    assert_eq!(s, last);
    let msg = e.to_string();
    assert!(
        msg.contains("10 trial steps") && msg.contains("max_steps"),
        "{msg}"
    );
}
