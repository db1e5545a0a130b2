//! The paper's results, reproduced: the drive case of section 4 (Fig. 2), f_p before
//! optimization (Table 3), and the section 5 optimization, whose DE result is shown to
//! be the true optimum.

use vscreen_model::efficiency::{self, EfficiencyTable, DEFAULT_SAMPLES};
use vscreen_model::integrate::{self, AdaptiveConfig, Driven, Method, State};
use vscreen_model::optimize::{self, DeConfig, SplitMix64, TABLE1_BOUNDS_G};
use vscreen_model::{Model, Params};

/// Pinned values of the paper's drive case at 0.15 s (0.05 N*m from q0 = 1.2 rad,
/// qd0 = 1 rad/s, dt 1e-4), recomputed on 2026-12-15 with this code (commit a226412).
/// Where each is independently supported:
/// - RK4: DOPRI 5(4) at rtol 1e-13 (a different integrator) lands within 4e-13 rad and
///   8e-12 rad/s of it; `rk4_pin_agrees_with_tight_dopri` re-checks that here.
/// - Euler: a test-local loop of Eq. (15) on `Model::forward` reproduces it to 1e-12
///   (`paper_drive_case_reaches_the_papers_angle`); its distance from RK4 (5.4e-4 rad) is
///   Euler's O(dt) error. The paper's Fig. 2 reaches ~146 deg = 2.55 rad.
/// - The dynamics themselves: `independent_dynamics.rs` (H, G, P body by body).
const EULER_Q_RAD: f64 = 2.442779845836424;
const EULER_QD_RAD_S: f64 = 21.855568002063848;
const RK4_Q_RAD: f64 = 2.443322020019632;
const RK4_QD_RAD_S: f64 = 21.887759309089105;
/// f_p of Table 3's "before" masses (13, 83, 65, 82, 44 g); the paper reports 0.35.
/// Recomputed independently in `independent_dynamics.rs` (0.359922530176750).
const F_P_BEFORE: f64 = 0.359922530176764;
/// The exact optimum (vertex enumeration) under Table 1's bounds and m_min = 236 g:
/// masses in g and f_p. Recomputed independently in `independent_dynamics.rs`
/// (0.606478912395428).
const OPTIMUM_G: [f64; 5] = [7.0, 44.0, 33.0, 122.0, 30.0];
const F_P_OPTIMUM: f64 = 0.606478912395441;
/// Tolerance of the pins (absolute, in each quantity's unit).
const PIN: f64 = 1e-9;

const S0: State = State {
    t_s: 0.0,
    q_rad: 1.2,
    qd_rad_s: 1.0,
};

fn assert_pinned(what: &str, got: f64, want: f64) {
    assert!(
        (got - want).abs() <= PIN,
        "{what} = {got:.15}, pinned {want:.15} (diff {:e})",
        got - want
    );
}

/// The paper's Euler scheme: q, qd at 0.15 s pinned, the crank accelerating throughout,
/// and the same numbers from a loop of Eq. (15) written out here.
#[test]
fn paper_drive_case_reaches_the_papers_angle() {
    let m = Model::new(Params::reference()).unwrap();
    let mut qd_prev = 0.0;
    let mut samples = 0;
    let end = integrate::simulate(&m, S0, 0.05, 1e-4, 0.15, Method::Euler, |s| {
        assert!(
            s.state.qd_rad_s > qd_prev,
            "speed rises at t = {}",
            s.state.t_s
        );
        qd_prev = s.state.qd_rad_s;
        samples += 1;
    })
    .unwrap();
    assert_eq!(samples, 1501, "t = 0, 1e-4, ..., 0.15 s");
    assert_pinned("Euler q(0.15 s)", end.q_rad, EULER_Q_RAD);
    assert_pinned("Euler qd(0.15 s)", end.qd_rad_s, EULER_QD_RAD_S);
    let (mut q, mut qd) = (S0.q_rad, S0.qd_rad_s);
    for _ in 0..1500 {
        let qdd = m.forward(q, qd, 0.05).unwrap();
        q += qd * 1e-4 + 0.5 * qdd * 1e-8;
        qd += qdd * 1e-4;
    }
    assert!((q - end.q_rad).abs() < 1e-12 && (qd - end.qd_rad_s).abs() < 1e-12);
}

/// RK4 on the paper's case: q, qd at 0.15 s pinned.
#[test]
fn rk4_drive_case_is_pinned() {
    let m = Model::new(Params::reference()).unwrap();
    let end = integrate::simulate(&m, S0, 0.05, 1e-4, 0.15, Method::Rk4, |_| {}).unwrap();
    assert_pinned("RK4 q(0.15 s)", end.q_rad, RK4_Q_RAD);
    assert_pinned("RK4 qd(0.15 s)", end.qd_rad_s, RK4_QD_RAD_S);
}

/// The RK4 pin is the solution, not just what RK4 gives: DOPRI 5(4) at rtol 1e-13
/// agrees with it to 1e-9.
#[test]
fn rk4_pin_agrees_with_tight_dopri() {
    let m = Model::new(Params::reference()).unwrap();
    let mut s = S0;
    let cfg = AdaptiveConfig {
        rtol: 1e-13,
        atol: 1e-14,
        max_steps: 10_000,
        ..AdaptiveConfig::default()
    };
    integrate::dopri45(
        &Driven {
            model: &m,
            tau_nm: 0.05,
        },
        &mut s,
        0.15,
        &cfg,
        |_| {},
    )
    .unwrap();
    assert_pinned("DOPRI q(0.15 s)", s.q_rad, RK4_Q_RAD);
    assert_pinned("DOPRI qd(0.15 s)", s.qd_rad_s, RK4_QD_RAD_S);
}

/// f_p with Table 3's "before" masses, pinned (paper: 0.35).
#[test]
fn f_p_before_optimization_matches_table_3() {
    let f = efficiency::f_p(&Params::reference()).unwrap();
    assert_pinned("f_p before", f, F_P_BEFORE);
}

/// The exact optimum: its masses (a vertex of Table 1's box cut by m_min) and its f_p.
#[test]
fn exact_optimum_is_pinned() {
    let (x, f) = optimize::exact_optimum(&Params::reference(), &TABLE1_BOUNDS_G, 236.0).unwrap();
    for k in 0..5 {
        assert_pinned(&format!("optimum m{} (g)", k + 1), x[k], OPTIMUM_G[k]);
    }
    assert_pinned("f_p at the optimum", f, F_P_OPTIMUM);
}

/// The paper's DE (30 x 200, F in 0..1, CR in 0.8..1, Table 1, m_min 236 g) raises f_p by
/// more than 50 %, and lands on the exact optimum found by vertex enumeration.
#[test]
fn de_raises_f_p_and_finds_the_exact_optimum() {
    let params = Params::reference();
    let before = efficiency::f_p(&params).unwrap();
    let cfg = DeConfig::default();
    let de = optimize::differential_evolution(&params, &cfg).unwrap();
    let (x, f) = optimize::exact_optimum(&params, &TABLE1_BOUNDS_G, 236.0).unwrap();
    assert!(de.feasible);
    assert!(de.best_f_p > 1.5 * before, "{} vs {before}", de.best_f_p);
    assert_eq!(de.history.len(), 200);
    assert_eq!(de.evaluations, 30 + 30 * 200);
    assert!(
        de.history.windows(2).all(|w| w[1] >= w[0]),
        "elitist history is monotone"
    );
    // The same vertex from three seeds, to within what 200 generations resolve (measured
    // over seeds 1-12: f_p within 1.2e-6 relative, masses within 3e-3 g).
    for seed in 1..=3 {
        let r = optimize::differential_evolution(&params, &DeConfig { seed, ..cfg }).unwrap();
        assert!(
            (r.best_f_p - f).abs() <= 5e-6 * f,
            "seed {seed}: DE {} vs exact {f}",
            r.best_f_p
        );
        assert!(r.best_f_p <= f + 1e-12, "no point beats the exact optimum");
        for k in 0..5 {
            assert!(
                (r.best_masses_g[k] - x[k]).abs() < 0.01,
                "seed {seed}: m{} {:?} vs {x:?}",
                k + 1,
                r.best_masses_g
            );
        }
    }
    assert!(de.best_masses_g.iter().sum::<f64>() >= 236.0);
    // Deterministic under the seed.
    let again = optimize::differential_evolution(&params, &cfg).unwrap();
    assert_eq!(again, de);
}

/// The three steps of exact_optimum's proof, checked numerically on the reference
/// geometry: f_p is non-decreasing in m4, convex in the other masses (midpoint
/// inequality on random pairs), and no random feasible mass set beats the vertex optimum.
#[test]
fn exact_optimum_dominates_random_feasible_points() {
    let model = Model::new(Params::reference()).unwrap();
    let table = EfficiencyTable::new(&model, DEFAULT_SAMPLES).unwrap();
    let b = TABLE1_BOUNDS_G;
    let (xbest, fbest) = optimize::exact_optimum_table(&table, &b, 236.0).unwrap();
    assert_eq!(xbest[3], 122.0);
    assert!(
        (xbest.iter().sum::<f64>() - 236.0).abs() < 1e-9,
        "the cut is active: {xbest:?}"
    );
    let mut rng = SplitMix64::new(7);
    let draw = |rng: &mut SplitMix64| -> [f64; 5] {
        core::array::from_fn(|j| rng.uniform(b[j].0, b[j].1))
    };
    let mut checked = 0;
    while checked < 2000 {
        let x = draw(&mut rng);
        if x.iter().sum::<f64>() < 236.0 {
            continue;
        }
        checked += 1;
        let f = table.f_p_g(&x);
        assert!(f <= fbest + 1e-15, "{x:?}: {f} > {fbest}");
        // Step 1: raising m4 never lowers f_p.
        let mut up = x;
        up[3] = (x[3] + 10.0).min(b[3].1);
        assert!(table.f_p_g(&up) >= f);
        // Step 2: convex in (m1, m2, m3, m5) for fixed m4.
        let mut y = draw(&mut rng);
        y[3] = x[3];
        let mid: [f64; 5] = core::array::from_fn(|j| 0.5 * (x[j] + y[j]));
        assert!(table.f_p_g(&mid) <= 0.5 * (f + table.f_p_g(&y)) + 1e-15);
    }
    // Points near the optimum on the cut plane are worse too.
    for _ in 0..500 {
        let mut x = xbest;
        let (i, j) = (rng.below(4), rng.below(4));
        let (i, j) = ([0, 1, 2, 4][i], [0, 1, 2, 4][j]);
        let d = rng.uniform(0.0, 1.0);
        x[i] += d;
        x[j] -= d;
        if (0..5).all(|k| x[k] >= b[k].0 && x[k] <= b[k].1) {
            assert!(table.f_p_g(&x) <= fbest + 1e-15);
        }
    }
}
