//! The model's dynamic coefficients H(q), G(q) and P(q) checked against a derivation
//! that shares nothing with the model's own dynamics code.
//!
//! The energy and Lagrange tests in `dynamics.rs` use the model's own H, so a wrong
//! inertia (say the coupler's `l2^2/12` written `/3`) keeps them consistent and passes.
//! Here the test takes only the joint *positions* from the model (`Model::pose`), checks
//! that they close every loop of the reference prototype (lengths and the hinge
//! constraint, with the numbers of `shared/reference-prototype.md` typed in again), and
//! then builds the kinetic and potential energy body by body:
//!
//! - each body's mass and centroidal inertia from the prototype's description (slender
//!   rods `m L^2 / 12` about normal axes; the plate `diag(m b^2, m a^2, m (a^2+b^2)) / 12`
//!   in its edge frame), computed here from the lengths, not read from the model;
//! - COM velocities and angular velocities by finite differences of those positions in
//!   the crank angle (a rod's angular velocity is `e x de/dq`, the plate's the axial
//!   vector of `dR/dq R^T` with `R` built from R2, R3, M and S6 here);
//! - `H = sum (m |dr/dq|^2 + w . J w)`, `G = dV/dq` with `V = g sum m z`, and
//!   `P = dH/dq / 2` (Lagrange for one degree of freedom).
//!
//! Finite differences: 4th-order central stencils. With h = 1e-3 rad the truncation is
//! ~h^4 = 1e-12 of the derivative's scale and the rounding ~1e-16 / h = 1e-13, so the
//! stated tolerances (H and G to 1e-8 of their scale, P to 1e-7) leave a wide margin
//! while a /3 on the smallest contributor (the strut, ~0.5 % of H) misses by 1e5.

use core::f64::consts::TAU;
use nalgebra::{Matrix3, Vector3};
use vscreen_model::efficiency;
use vscreen_model::{MaterialLoad, Model, Params};

// The reference prototype, typed in from shared/reference-prototype.md (not taken from
// `Params::reference()`, so that a changed default is seen too).
const L1: f64 = 0.048;
const L2: f64 = 0.495;
const L3: f64 = 0.156;
const L7: f64 = 0.465;
const L4: f64 = 0.375;
const L5: f64 = 0.285;
const L8: f64 = 0.375;
const H_S7: f64 = 0.210;
/// Table 3 "before optimization", kg: crank, coupler, rocker, platform, strut.
const MASSES_KG: [f64; 5] = [0.013, 0.083, 0.065, 0.082, 0.044];
const G_M_S2: f64 = 9.81;

/// Finite-difference step of the 4th-order stencils, rad.
const FD_H: f64 = 1e-3;

/// Positions of everything at one crank angle, as the test needs them.
struct Frame {
    /// COMs of crank, coupler, rocker, platform, strut.
    com: [Vector3<f64>; 5],
    /// Unit axes of the rods crank (R1->R2), coupler (R2->R3), rocker (R4->R3), strut
    /// (S6->S7); index 3 unused.
    axis: [Vector3<f64>; 5],
    /// Platform frame, columns u, e2, e3.
    plate: Matrix3<f64>,
    /// The material load's position (platform COM when there is none).
    load: Vector3<f64>,
}

fn frame(m: &Model, q: f64, load_offset_m: [f64; 3]) -> Frame {
    let p = m.pose(q).unwrap();
    let (r1, r2, r3, r4, mid, s6, s7) = (p.r1_m, p.r2_m, p.r3_m, p.r4_m, p.m_m, p.s6_m, p.s7_m);
    // The positions close the loops of the prototype (to rounding).
    let close = |what: &str, got: f64, want: f64| {
        assert!(
            (got - want).abs() < 1e-12,
            "q={q}: {what} = {got}, want {want}"
        );
    };
    close("|R1R2|", (r2 - r1).norm(), L1);
    close("|R2R3|", (r3 - r2).norm(), L2);
    close("|R4R3|", (r3 - r4).norm(), L3);
    close("|R1R4|", (r4 - r1).norm(), L7);
    close("|M S6|", (s6 - mid).norm(), L4);
    close("|S6S7|", (s7 - s6).norm(), L5);
    close("(S6 - M).u", (s6 - mid).dot(&(r3 - r2)), 0.0);
    close("|M - mid(R2,R3)|", (mid - 0.5 * (r2 + r3)).norm(), 0.0);
    close(
        "|S7 - (l8, l7/2, H)|",
        (s7 - Vector3::new(L8, L7 / 2.0, H_S7)).norm(),
        0.0,
    );
    close(
        "|R2 - l1 (0, cos q, sin q)|",
        (r2 - L1 * Vector3::new(0.0, q.cos(), q.sin())).norm(),
        0.0,
    );
    assert_eq!(r1, Vector3::zeros());
    let u = (r3 - r2).normalize();
    let e2 = (s6 - mid).normalize();
    let e3 = u.cross(&e2);
    let plate_com = mid + 0.5 * (s6 - mid);
    let o = load_offset_m;
    Frame {
        com: [
            0.5 * (r1 + r2),
            0.5 * (r2 + r3),
            0.5 * (r4 + r3),
            plate_com,
            0.5 * (s6 + s7),
        ],
        axis: [
            (r2 - r1).normalize(),
            u,
            (r3 - r4).normalize(),
            Vector3::zeros(),
            (s7 - s6).normalize(),
        ],
        plate: Matrix3::from_columns(&[u, e2, e3]),
        load: plate_com + o[0] * u + o[1] * e2 + o[2] * e3,
    }
}

/// 4th-order central difference of a vector-valued function of q.
fn d_dq<T, F>(f: F, q: f64) -> T
where
    F: Fn(f64) -> T,
    T: core::ops::Sub<Output = T> + core::ops::Add<Output = T> + core::ops::Mul<f64, Output = T>,
{
    let h = FD_H;
    (f(q - 2.0 * h) - f(q + 2.0 * h) + (f(q + h) - f(q - h)) * 8.0) * (1.0 / (12.0 * h))
}

/// Each body's kinetic energy per unit mass at qd = 1 rad/s, times 2 (m^2), and the
/// load's: `|dr/dq|^2 + w . (J/m) w`. Inertia scales with mass (rods and plate), so the
/// body's share of H is `m k`.
fn unit_k_independent(m: &Model, q: f64, load_offset_m: [f64; 3]) -> ([f64; 5], f64) {
    let fr = |x: f64| frame(m, x, load_offset_m);
    let f0 = fr(q);
    let mut k = [0.0; 5];
    // Rods: crank, coupler, rocker, strut. Spin about the rod's own axis is idle.
    for (i, len) in [(0usize, L1), (1, L2), (2, L3), (4, L5)] {
        let v = d_dq(|x| fr(x).com[i], q);
        let e_dot = d_dq(|x| fr(x).axis[i], q);
        let w = f0.axis[i].cross(&e_dot);
        k[i] = v.norm_squared() + len * len / 12.0 * w.norm_squared();
    }
    // The platform: a thin plate a = l2 along u, b = l4 along e2, per unit mass.
    let (a, b) = (L2, L4);
    let j_body = Matrix3::from_diagonal(&Vector3::new(b * b, a * a, a * a + b * b)) / 12.0;
    let r = f0.plate;
    let wm = d_dq(|x| fr(x).plate, q) * r.transpose();
    let w = Vector3::new(
        wm[(2, 1)] - wm[(1, 2)],
        wm[(0, 2)] - wm[(2, 0)],
        wm[(1, 0)] - wm[(0, 1)],
    ) * 0.5;
    let v = d_dq(|x| fr(x).com[3], q);
    k[3] = v.norm_squared() + w.dot(&(r * j_body * r.transpose() * w));
    let k_load = d_dq(|x| fr(x).load, q).norm_squared();
    (k, k_load)
}

/// Generalized inertia from the body-by-body kinetic energy, kg*m^2.
fn h_independent(m: &Model, q: f64, load: Option<MaterialLoad>) -> f64 {
    let (k, k_load) = unit_k_independent(m, q, load.map_or([0.0; 3], |l| l.offset_m));
    let h: f64 = (0..5).map(|i| MASSES_KG[i] * k[i]).sum();
    h + load.map_or(0.0, |l| l.mass_kg * k_load)
}

fn potential_independent(m: &Model, q: f64, load: Option<MaterialLoad>) -> f64 {
    let f = frame(m, q, load.map_or([0.0; 3], |l| l.offset_m));
    let mut mz: f64 = (0..5).map(|i| MASSES_KG[i] * f.com[i].z).sum();
    if let Some(l) = load {
        mz += l.mass_kg * f.load.z;
    }
    G_M_S2 * mz
}

fn max_abs(v: impl Iterator<Item = f64>) -> f64 {
    v.map(f64::abs).fold(0.0, f64::max)
}

fn check_against_independent(params: Params) {
    let load = params.load;
    let m = Model::new(params).unwrap();
    let qs: Vec<f64> = (0..96).map(|i| TAU * i as f64 / 96.0 + 0.0123).collect();
    let model_terms: Vec<_> = qs.iter().map(|&q| m.terms(q).unwrap()).collect();
    let h_scale = max_abs(model_terms.iter().map(|t| t.h_kg_m2));
    let g_scale = max_abs(model_terms.iter().map(|t| t.g_nm));
    let p_scale = max_abs(model_terms.iter().map(|t| t.p_kg_m2));
    let (mut worst_h, mut worst_g, mut worst_p) = (0.0f64, 0.0f64, 0.0f64);
    for (&q, t) in qs.iter().zip(&model_terms) {
        let h = h_independent(&m, q, load);
        let g = d_dq(|x| potential_independent(&m, x, load), q);
        let p = 0.5 * d_dq(|x| h_independent(&m, x, load), q);
        let (eh, eg, ep) = (
            (t.h_kg_m2 - h).abs() / h_scale,
            (t.g_nm - g).abs() / g_scale,
            (t.p_kg_m2 - p).abs() / p_scale,
        );
        assert!(
            eh <= 1e-8,
            "q={q}: model H {:e}, independent {h:e} (rel {eh:e})",
            t.h_kg_m2
        );
        assert!(
            eg <= 1e-8,
            "q={q}: model G {:e}, independent {g:e} (rel {eg:e})",
            t.g_nm
        );
        assert!(
            ep <= 1e-7,
            "q={q}: model P {:e}, independent {p:e} (rel {ep:e})",
            t.p_kg_m2
        );
        worst_h = worst_h.max(eh);
        worst_g = worst_g.max(eg);
        worst_p = worst_p.max(ep);
    }
    eprintln!("worst relative deviation: H {worst_h:e}, G {worst_g:e}, P {worst_p:e}");
}

/// H, G and P of the reference prototype at 96 angles over a turn agree with the
/// body-by-body derivation (H, G to 1e-8 of their largest value, P to 1e-7).
#[test]
fn h_g_p_match_a_body_by_body_energy_derivation() {
    let p = Params::reference();
    assert_eq!(
        p.masses_kg, MASSES_KG,
        "Params::reference() masses are Table 3's"
    );
    check_against_independent(p);
}

/// The same with a material load off the platform's COM (the load is a point mass
/// rigidly attached at an offset in the plate's frame).
#[test]
fn h_g_p_match_with_an_offset_material_load() {
    let mut p = Params::reference();
    p.load = Some(MaterialLoad {
        mass_kg: 0.1,
        offset_m: [0.05, -0.03, 0.02],
    });
    check_against_independent(p);
}

/// f_p (paper Eq. 19: the mean over one crank turn of the platform's share of the
/// kinetic energy) from the independent energies, at 720 angles, for any masses (g).
fn f_p_independent(table: &[[f64; 5]], masses_g: [f64; 5]) -> f64 {
    let sum: f64 = table
        .iter()
        .map(|k| {
            let total: f64 = (0..5).map(|i| masses_g[i] * k[i]).sum();
            masses_g[3] * k[3] / total
        })
        .sum();
    sum / table.len() as f64
}

fn independent_table(m: &Model) -> Vec<[f64; 5]> {
    let n = efficiency::DEFAULT_SAMPLES;
    (0..n)
        .map(|j| unit_k_independent(m, TAU * j as f64 / n as f64, [0.0; 3]).0)
        .collect()
}

/// f_p of Table 3's "before" masses and of the exact optimum's masses
/// (7, 44, 33, 122, 30 g), recomputed from the independent energies: both agree with
/// the model's `efficiency::f_p` to 1e-9 (measured 1.4e-14). `paper.rs` pins the values.
#[test]
fn f_p_from_the_independent_energies() {
    let m = Model::new(Params::reference()).unwrap();
    let table = independent_table(&m);
    for masses_g in [
        [13.0, 83.0, 65.0, 82.0, 44.0],
        [7.0, 44.0, 33.0, 122.0, 30.0],
    ] {
        let f_indep = f_p_independent(&table, masses_g);
        let f_model = efficiency::f_p(&Params::reference().with_masses_g(masses_g)).unwrap();
        eprintln!("{masses_g:?} g: f_p independent {f_indep:.15}, model {f_model:.15}");
        assert!(
            (f_indep - f_model).abs() <= 1e-9,
            "{masses_g:?}: {f_indep} vs {f_model}"
        );
    }
}
