//! Dynamics: two independent formulations agree, energy is balanced, friction and the
//! load behave as documented, forward and inverse dynamics invert each other.

use core::f64::consts::TAU;
use proptest::prelude::*;
use vscreen_model::integrate::{self, Method, State};
use vscreen_model::model::body;
use vscreen_model::{Friction, MaterialLoad, Model, Params};

fn reference() -> Model {
    Model::new(Params::reference()).expect("reference prototype assembles")
}

/// dH/dq by central differences with two levels of Richardson extrapolation (error
/// O(h^6)). H itself needs only first derivatives, so this is independent of the
/// second-order jet parts the virtual-work P is built from.
fn dh_dq(m: &Model, q: f64) -> f64 {
    let h = |x: f64| m.terms(x).unwrap().h_kg_m2;
    let d = |s: f64| (h(q + s) - h(q - s)) / (2.0 * s);
    let s = 2e-2;
    let r1 = (4.0 * d(s / 2.0) - d(s)) / 3.0;
    let r2 = (4.0 * d(s / 4.0) - d(s / 2.0)) / 3.0;
    (16.0 * r2 - r1) / 15.0
}

/// Virtual work (Eq. 8/11 with the gyroscopic term) gives P; Lagrange's equation for one
/// DOF gives P = dH/dq / 2. They agree to 1e-9 (relative to P's scale) at 200 angles,
/// also with a material load off the COM.
#[test]
fn virtual_work_p_equals_half_dh_dq() {
    let mut loaded = Params::reference();
    loaded.load = Some(MaterialLoad {
        mass_kg: 0.1,
        offset_m: [0.05, -0.03, 0.02],
    });
    for params in [Params::reference(), loaded] {
        let m = Model::new(params).unwrap();
        let qs: Vec<f64> = (0..200).map(|i| TAU * i as f64 / 200.0 + 0.003).collect();
        let scale = qs
            .iter()
            .map(|&q| m.terms(q).unwrap().p_kg_m2.abs())
            .fold(0.0, f64::max);
        for &q in &qs {
            let p = m.terms(q).unwrap().p_kg_m2;
            let lagrange = 0.5 * dh_dq(&m, q);
            assert!(
                (p - lagrange).abs() <= 1e-9 * scale,
                "q={q}: P={p:e}, dH/dq/2={lagrange:e}, rel {:e}",
                (p - lagrange).abs() / scale
            );
        }
    }
}

/// The gyroscopic torque omega x (J omega) projected on the virtual rotation c is
/// c . (c x J c): a triple product with a repeated vector. It is computed, and it is
/// zero (to rounding) at every angle, although omega x J omega itself is not.
#[test]
fn gyroscopic_projection_vanishes_for_one_dof() {
    let m = reference();
    for i in 0..360 {
        let q = TAU * i as f64 / 360.0;
        let t = m.terms(q).unwrap();
        assert!(
            t.p_gyro_kg_m2.abs() < 1e-18 * (1.0 + t.h_kg_m2),
            "{}",
            t.p_gyro_kg_m2
        );
    }
    // The gyroscopic torque vector itself is not zero for the platform: the plate's
    // angular velocity is not along a principal axis.
    let q = 1.0;
    let p = m.pose(q).unwrap();
    let c = nalgebra::Vector3::from(m.terms(q).unwrap().bodies[body::PLATFORM].c);
    let g = m.params().geometry;
    let jb = nalgebra::Matrix3::from_diagonal(&nalgebra::Vector3::new(
        g.l4_m * g.l4_m,
        g.l2_m * g.l2_m,
        g.l2_m * g.l2_m + g.l4_m * g.l4_m,
    )) / 12.0;
    let r = p.platform_rotation;
    let jc = r * jb * r.transpose() * c;
    assert!(c.cross(&jc).norm() > 1e-6 * c.norm() * jc.norm());
    assert!(c.dot(&c.cross(&jc)).abs() < 1e-15);
}

fn total_energy(m: &Model, s: &State) -> f64 {
    m.energy(s.q_rad, s.qd_rad_s).unwrap().total_j()
}

/// The paper's drive case with RK4 (dt 1e-4, 0.15 s), friction off: the change of
/// kinetic + potential energy equals the drive work tau * (q_end - q0) to 1e-9.
#[test]
fn energy_balance_over_the_paper_case() {
    let m = reference();
    let tau = 0.05;
    let s0 = State {
        t_s: 0.0,
        q_rad: 1.2,
        qd_rad_s: 1.0,
    };
    let e0 = total_energy(&m, &s0);
    let end = integrate::simulate(&m, s0, tau, 1e-4, 0.15, Method::Rk4, |_| {}).unwrap();
    let work = tau * (end.q_rad - s0.q_rad);
    let de = total_energy(&m, &end) - e0;
    assert!(work > 0.05, "the crank turned: work {work}");
    assert!((de - work).abs() <= 1e-9 * work, "dE {de} vs W {work}");
}

/// A 2 s RK4 coast (zero torque, gravity on, qd0 = 15 rad/s, several turns) keeps the
/// total energy to 1e-9 relative. It starts at the top of the potential (where the
/// speed is lowest), so that 15 rad/s carries the crank over every turn instead of
/// swinging back like a pendulum.
#[test]
fn coast_conserves_total_energy() {
    let m = reference();
    let q_top = (0..3600)
        .map(|i| TAU * i as f64 / 3600.0)
        .max_by(|a, b| {
            let pa = m.energy(*a, 0.0).unwrap().potential_j;
            let pb = m.energy(*b, 0.0).unwrap().potential_j;
            pa.total_cmp(&pb)
        })
        .unwrap();
    let s0 = State {
        t_s: 0.0,
        q_rad: q_top,
        qd_rad_s: 15.0,
    };
    let e0 = total_energy(&m, &s0);
    let mut worst = 0.0f64;
    let end = integrate::simulate(&m, s0, 0.0, 1e-4, 2.0, Method::Rk4, |s| {
        worst = worst.max((total_energy(&m, &s.state) - e0).abs());
    })
    .unwrap();
    assert!(
        end.q_rad - s0.q_rad > 3.0 * TAU,
        "several turns: {}",
        end.q_rad
    );
    assert!(worst <= 1e-9 * e0.abs(), "energy drift {worst:e} of {e0}");
}

/// With zero torque and no gravity the kinetic energy is constant (while qd varies).
#[test]
fn zero_gravity_zero_torque_keeps_kinetic_energy() {
    let mut p = Params::reference();
    p.gravity_m_s2 = 0.0;
    let m = Model::new(p).unwrap();
    let s0 = State {
        t_s: 0.0,
        q_rad: 2.0,
        qd_rad_s: 10.0,
    };
    let k0 = m.energy(s0.q_rad, s0.qd_rad_s).unwrap().kinetic_j;
    let (mut qd_min, mut qd_max) = (f64::INFINITY, 0.0f64);
    let mut worst = 0.0f64;
    integrate::simulate(&m, s0, 0.0, 1e-4, 1.0, Method::Rk4, |s| {
        let e = m.energy(s.state.q_rad, s.state.qd_rad_s).unwrap();
        assert_eq!(e.potential_j, 0.0);
        worst = worst.max((e.kinetic_j - k0).abs());
        qd_min = qd_min.min(s.state.qd_rad_s);
        qd_max = qd_max.max(s.state.qd_rad_s);
    })
    .unwrap();
    assert!(worst <= 1e-10 * k0, "KE drift {worst:e}");
    assert!(qd_max / qd_min > 1.5, "qd varies: {qd_min}..{qd_max}");
}

/// Viscous friction dissipates exactly the work it does; the drive balances it.
#[test]
fn friction_work_is_accounted_for() {
    let mut p = Params::reference();
    p.friction = Friction {
        viscous_nm_per_rad_s: 2e-4,
        coulomb_nm: 1e-3,
    };
    let m = Model::new(p).unwrap();
    let tau = 0.05;
    let s0 = State {
        t_s: 0.0,
        q_rad: 1.2,
        qd_rad_s: 1.0,
    };
    let e0 = total_energy(&m, &s0);
    // Friction work by the trapezoid rule on a fine RK4 run is accurate to ~1e-7.
    let mut fw = 0.0;
    let mut prev: Option<(f64, f64)> = None;
    let end = integrate::simulate(&m, s0, tau, 1e-5, 0.1, Method::Rk4, |s| {
        let qd = s.state.qd_rad_s;
        let power = (2e-4 * qd + 1e-3 * qd.signum()) * qd;
        if let Some((t0, p0)) = prev {
            fw += 0.5 * (p0 + power) * (s.state.t_s - t0);
        }
        prev = Some((s.state.t_s, power));
    })
    .unwrap();
    let de = total_energy(&m, &end) - e0;
    let drive = tau * (end.q_rad - s0.q_rad);
    assert!(fw > 1e-4 * drive, "friction did work: {fw}");
    assert!(
        (de - (drive - fw)).abs() <= 1e-6 * drive,
        "dE {de} W {drive} Wf {fw}"
    );
}

/// Coulomb friction at rest: a torque below the Coulomb level (net of gravity) leaves
/// the crank stuck; above it, it breaks away with the Coulomb level opposing.
#[test]
fn coulomb_sticks_below_the_level_and_breaks_away_above() {
    let mut p = Params::reference();
    p.friction.coulomb_nm = 0.02;
    let m = Model::new(p).unwrap();
    let q = 1.0;
    let t = m.terms(q).unwrap();
    let hold = t.g_nm;
    assert_eq!(m.forward(q, 0.0, hold + 0.019).unwrap(), 0.0);
    assert_eq!(m.forward(q, 0.0, hold - 0.019).unwrap(), 0.0);
    let qdd = m.forward(q, 0.0, hold + 0.03).unwrap();
    assert!((qdd - 0.01 / t.h_kg_m2).abs() < 1e-9 * qdd.abs());
    // A stepped crank that stays stuck does not creep.
    let mut s = State {
        t_s: 0.0,
        q_rad: q,
        qd_rad_s: 0.0,
    };
    for _ in 0..100 {
        integrate::step(&m, &mut s, hold + 0.01, 1e-3, Method::Rk4).unwrap();
    }
    assert_eq!((s.q_rad, s.qd_rad_s), (q, 0.0));
    // A crank coasting to rest under Coulomb friction stops (qd = 0 exactly) instead of
    // chattering around zero.
    let mut s = State {
        t_s: 0.0,
        q_rad: q,
        qd_rad_s: 0.5,
    };
    for _ in 0..2000 {
        integrate::step(&m, &mut s, hold, 1e-4, Method::Euler).unwrap();
    }
    assert_eq!(s.qd_rad_s, 0.0);
}

/// forward_full returns the same qdd as forward and the same state as platform.
#[test]
fn forward_full_is_forward_plus_platform() {
    let m = reference();
    for i in 0..20 {
        let q = 0.3 * i as f64;
        let (qd, tau) = (3.0 - 0.4 * i as f64, 0.01 * i as f64 - 0.05);
        let (qdd, s) = m.forward_full(q, qd, tau).unwrap();
        assert_eq!(qdd, m.forward(q, qd, tau).unwrap());
        assert_eq!(s, m.platform(q, qd, qdd).unwrap());
    }
}

/// A material load adds its mass to H and G exactly as a point mass on the platform.
#[test]
fn material_load_is_a_point_mass_on_the_platform() {
    let mut p = Params::reference();
    p.load = Some(MaterialLoad {
        mass_kg: 0.2,
        offset_m: [0.0; 3],
    });
    let loaded = Model::new(p).unwrap();
    let mut p2 = Params::reference();
    p2.masses_kg[3] += 0.2;
    // Same as a heavier platform minus the extra plate inertia: compare translational
    // parts via G (gravity acts on the COM only).
    let heavier = Model::new(p2).unwrap();
    for i in 0..12 {
        let q = 0.5 * i as f64;
        let a = loaded.terms(q).unwrap();
        let b = heavier.terms(q).unwrap();
        assert!((a.g_nm - b.g_nm).abs() < 1e-14);
        assert!(a.h_kg_m2 < b.h_kg_m2);
        assert!(a.h_kg_m2 > reference().terms(q).unwrap().h_kg_m2);
    }
}

fn with_friction() -> &'static Model {
    static MODEL: std::sync::OnceLock<Model> = std::sync::OnceLock::new();
    MODEL.get_or_init(|| {
        let mut p = Params::reference();
        p.friction = Friction {
            viscous_nm_per_rad_s: 1e-4,
            coulomb_nm: 2e-3,
        };
        Model::new(p).unwrap()
    })
}

proptest! {
    /// inverse(q, qd, forward(q, qd, tau)) == tau, with friction, for qd != 0.
    #[test]
    fn inverse_inverts_forward(q in -10.0f64..10.0, qd in 0.01f64..40.0, sign in prop::bool::ANY,
                               tau in -0.5f64..0.5) {
        let m = with_friction();
        let qd = if sign { qd } else { -qd };
        let qdd = m.forward(q, qd, tau).unwrap();
        let back = m.inverse(q, qd, qdd).unwrap();
        prop_assert!((back - tau).abs() <= 1e-12 * (1.0 + tau.abs()), "{back} vs {tau}");
    }

    /// Forward dynamics never returns NaN: any finite input gives a finite qdd or an error.
    #[test]
    fn forward_is_finite_for_finite_input(q in -1e3f64..1e3, qd in -1e3f64..1e3, tau in -1e3f64..1e3) {
        let m = with_friction();
        let (qdd, s) = m.forward_full(q, qd, tau).unwrap();
        prop_assert!(qdd.is_finite() && s.acc_g.is_finite());
    }
}

/// The plant simulator models a broken strut by giving the platform and strut a
/// negligible mass (1e-9 kg; masses must be positive): the model must still build and
/// give the crank's dynamics of links 1-3 alone.
#[test]
fn negligible_platform_and_strut_masses_leave_links_1_to_3() {
    let mut p = Params::reference();
    p.masses_kg[3] = 1e-9;
    p.masses_kg[4] = 1e-9;
    let m = Model::new(p).unwrap();
    for i in 0..36 {
        let q = TAU * i as f64 / 36.0;
        let t = m.terms(q).unwrap();
        let only_123: f64 = (0..3).map(|b| p.masses_kg[b] * t.bodies[b].k_m2).sum();
        assert!((t.h_kg_m2 - only_123).abs() <= 1e-6 * only_123);
        assert!(m.forward(q, 3.0, 0.01).unwrap().is_finite());
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 64, ..ProptestConfig::default() })]
    /// Arbitrary (also absurd) parameters never panic: Model::new either refuses them with
    /// a typed error or gives a model whose closure holds and whose dynamics are finite.
    #[test]
    fn arbitrary_parameters_are_refused_or_sound(
        scale in prop::array::uniform8(0.5f64..1.5),
        mass in prop::array::uniform5(-0.01f64..0.2),
        bad in prop::option::of(0usize..3),
        q in -7.0f64..7.0,
    ) {
        let mut p = Params::reference();
        let g = &mut p.geometry;
        for (x, s) in [&mut g.l1_m, &mut g.l2_m, &mut g.l3_m, &mut g.l7_m, &mut g.l4_m,
                       &mut g.l5_m, &mut g.l8_m, &mut g.h_m].into_iter().zip(scale) {
            *x *= s;
        }
        p.masses_kg = mass;
        match bad {
            Some(0) => p.geometry.l5_m = f64::NAN,
            Some(1) => p.gravity_m_s2 = f64::INFINITY,
            _ => {}
        }
        match Model::new(p) {
            Err(e) => prop_assert!(!e.to_string().is_empty()),
            Ok(m) => {
                prop_assert!(mass.iter().all(|&x| x > 0.0));
                let pose = m.pose(q).unwrap();
                prop_assert!(((pose.r3_m - pose.r4_m).norm() - p.geometry.l3_m).abs() < 1e-12);
                prop_assert!(((pose.s6_m - pose.s7_m).norm() - p.geometry.l5_m).abs() < 1e-12);
                let (qdd, s) = m.forward_full(q, 5.0, 0.05).unwrap();
                prop_assert!(qdd.is_finite() && s.acc_g.is_finite());
            }
        }
    }
}
