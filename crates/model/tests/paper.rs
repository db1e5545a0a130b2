//! The paper's results, reproduced: the drive case of section 4 (Fig. 2), f_p before
//! optimization (Table 3), and the section 5 optimization, whose DE result is shown to
//! be the true optimum.

use vscreen_model::efficiency::{self, EfficiencyTable, DEFAULT_SAMPLES};
use vscreen_model::integrate::{self, Method, State};
use vscreen_model::optimize::{self, DeConfig, SplitMix64, TABLE1_BOUNDS_G};
use vscreen_model::{Model, Params};

/// 0.05 N*m from q0 = 1.2 rad, qd0 = 1 rad/s, Euler dt 1e-4: q(0.15 s) in 2.3..2.7 rad
/// (the paper's Fig. 2 reaches ~146 deg = 2.55 rad), the crank accelerating throughout.
#[test]
fn paper_drive_case_reaches_the_papers_angle() {
    let m = Model::new(Params::reference()).unwrap();
    let s0 = State {
        t_s: 0.0,
        q_rad: 1.2,
        qd_rad_s: 1.0,
    };
    let mut qd_prev = 0.0;
    let end = integrate::simulate(&m, s0, 0.05, 1e-4, 0.15, Method::Euler, |s| {
        assert!(
            s.state.qd_rad_s > qd_prev,
            "speed rises at t = {}",
            s.state.t_s
        );
        qd_prev = s.state.qd_rad_s;
    })
    .unwrap();
    assert!(
        (2.3..2.7).contains(&end.q_rad),
        "q(0.15 s) = {} rad",
        end.q_rad
    );
}

/// f_p with Table 3's "before" masses is in 0.30..0.40 (paper: 0.35).
#[test]
fn f_p_before_optimization_matches_table_3() {
    let f = efficiency::f_p(&Params::reference()).unwrap();
    assert!((0.30..0.40).contains(&f), "f_p = {f}");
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
