//! Kinematics: closure over a full turn, the spec's branches, and the exact (jet)
//! derivatives against finite differences of the positions.

use core::f64::consts::TAU;
use vscreen_model::model::body;
use vscreen_model::{Model, Params};

fn reference() -> Model {
    Model::new(Params::reference()).expect("reference prototype assembles")
}

/// |R3 - R4| = l3, |R2 - R3| = l2, |S6 - S7| = l5, |S6 - hinge| = l4 to 1e-12 at 3600
/// angles; R3 on the open branch; beta within the spec's -28..-20 deg.
#[test]
fn closure_holds_over_a_full_turn_on_the_spec_branches() {
    let m = reference();
    let g = m.params().geometry;
    let (mut bmin, mut bmax) = (f64::INFINITY, f64::NEG_INFINITY);
    for i in 0..3600 {
        let q = TAU * i as f64 / 3600.0;
        let p = m.pose(q).unwrap();
        assert!(((p.r2_m - p.r1_m).norm() - g.l1_m).abs() < 1e-12);
        assert!(
            ((p.r3_m - p.r2_m).norm() - g.l2_m).abs() < 1e-12,
            "l2 at q={q}"
        );
        assert!(
            ((p.r3_m - p.r4_m).norm() - g.l3_m).abs() < 1e-12,
            "l3 at q={q}"
        );
        assert!(
            ((p.s6_m - p.s7_m).norm() - g.l5_m).abs() < 1e-12,
            "l5 at q={q}"
        );
        // S6 is l4 from the hinge line, perpendicular to it, from its midpoint.
        let u = p.platform_rotation.column(0).into_owned();
        let ms6 = p.s6_m - p.m_m;
        assert!((ms6.norm() - g.l4_m).abs() < 1e-12);
        assert!(ms6.dot(&u).abs() < 1e-12);
        // Open branch: (R3 - R2) is on the +90 deg side of (R4 - R2) about +x.
        let d = p.r4_m - p.r2_m;
        let r = p.r3_m - p.r2_m;
        assert!(d.cross(&r).x > 0.0, "R3 off the open branch at q={q}");
        // The rotation is proper and orthonormal.
        let rr = p.platform_rotation;
        assert!((rr.transpose() * rr - nalgebra::Matrix3::identity()).norm() < 1e-13);
        assert!((rr.determinant() - 1.0).abs() < 1e-13);
        bmin = bmin.min(p.beta_rad);
        bmax = bmax.max(p.beta_rad);
    }
    let (lo, hi) = (bmin.to_degrees(), bmax.to_degrees());
    assert!(lo > -28.5 && hi < -19.5, "beta range {lo}..{hi} deg");
    // The spec says "about -28 .. -20 deg": the range is wide, not a constant.
    assert!(hi - lo > 5.0, "beta range {lo}..{hi} deg");
}

/// Richardson-extrapolated central difference of a vector function (error O(h^4)).
fn fd1(f: &dyn Fn(f64) -> [f64; 3], q: f64, h: f64) -> [f64; 3] {
    let d = |h: f64| {
        let (a, b) = (f(q + h), f(q - h));
        [0, 1, 2].map(|k| (a[k] - b[k]) / (2.0 * h))
    };
    let (d1, d2) = (d(h), d(h / 2.0));
    [0, 1, 2].map(|k| (4.0 * d2[k] - d1[k]) / 3.0)
}

fn close(a: [f64; 3], b: [f64; 3], tol: f64, what: &str) {
    for k in 0..3 {
        assert!(
            (a[k] - b[k]).abs() <= tol,
            "{what}[{k}]: exact {} vs fd {}",
            a[k],
            b[k]
        );
    }
}

/// dr_i/dq and d2r_i/dq2 of every COM, the platform's angular velocity coefficient and
/// its derivative, and beta's and alpha's derivatives agree with finite differences.
#[test]
fn exact_derivatives_match_finite_differences() {
    let m = reference();
    let h = 1e-3;
    for i in 0..48 {
        let q = TAU * i as f64 / 48.0 + 0.01;
        let t = m.terms(q).unwrap();
        for b in 0..5 {
            let com = |x: f64| m.terms(x).unwrap().bodies[b].com_m;
            let dr = |x: f64| m.terms(x).unwrap().bodies[b].dr_m_per_rad;
            close(t.bodies[b].dr_m_per_rad, fd1(&com, q, h), 1e-9, "dr/dq");
            close(t.bodies[b].d2r_m_per_rad2, fd1(&dr, q, h), 1e-8, "d2r/dq2");
            let c = |x: f64| m.terms(x).unwrap().bodies[b].c;
            close(t.bodies[b].dc_dq, fd1(&c, q, h), 1e-8, "dc/dq");
        }
        // Platform angular velocity from the rotation matrix: vee(R' R^T).
        let rot = |x: f64| m.pose(x).unwrap().platform_rotation;
        let rd = (rot(q + h) - rot(q - h)) / (2.0 * h);
        let rd2 = (rot(q + h / 2.0) - rot(q - h / 2.0)) / h;
        let rdot = (4.0 * rd2 - rd) / 3.0;
        let w = rdot * rot(q).transpose();
        let vee = [
            w[(2, 1)] - w[(1, 2)],
            w[(0, 2)] - w[(2, 0)],
            w[(1, 0)] - w[(0, 1)],
        ]
        .map(|x| x / 2.0);
        close(t.bodies[body::PLATFORM].c, vee, 1e-9, "platform c");
        // Planar links rotate about x only: crank at exactly 1 rad/rad.
        assert!((t.bodies[body::CRANK].c[0] - 1.0).abs() < 1e-14);
        // beta and alpha rates from the platform state (qd = 1, qdd = 0).
        let s = m.platform(q, 1.0, 0.0).unwrap();
        let beta = |x: f64| [m.pose(x).unwrap().beta_rad, 0.0, 0.0];
        let alpha = |x: f64| [m.pose(x).unwrap().coupler_angle_rad, 0.0, 0.0];
        let bd = |x: f64| [m.platform(x, 1.0, 0.0).unwrap().beta_rad_s, 0.0, 0.0];
        assert!((s.beta_rad_s - fd1(&beta, q, h)[0]).abs() < 1e-9);
        assert!((s.alpha_rad_s - fd1(&alpha, q, h)[0]).abs() < 1e-9);
        assert!((s.beta_rad_s2 - fd1(&bd, q, h)[0]).abs() < 1e-8);
        // The orientation is a rotation alpha about x (with the coupler) then beta about
        // the hinge; with the spec's sign (e2 = cos(beta) x + sin(beta) n, n = x cross u)
        // positive beta turns the plate about -u, so omega = alpha' x - beta' u.
        let u = m.pose(q).unwrap().platform_rotation.column(0).into_owned();
        let omega = nalgebra::Vector3::new(s.alpha_rad_s, 0.0, 0.0) - u * s.beta_rad_s;
        close(
            s.omega_rad_s,
            omega.into(),
            1e-12,
            "omega = alpha' x - beta' u",
        );
    }
}

/// The platform's motion law is the chain rule applied to the coefficients: velocity
/// `dr qd`, acceleration `dr qdd + d2r qd^2`, at arbitrary (qd, qdd).
#[test]
fn platform_state_is_consistent_with_the_coefficients() {
    let m = reference();
    let (q, qd, qdd) = (2.2, -7.0, 130.0);
    let t = m.terms(q).unwrap();
    let s = m.platform(q, qd, qdd).unwrap();
    let b = t.bodies[body::PLATFORM];
    for k in 0..3 {
        assert!((s.vel_m_s[k] - b.dr_m_per_rad[k] * qd).abs() < 1e-15);
        let a = b.dr_m_per_rad[k] * qdd + b.d2r_m_per_rad2[k] * qd * qd;
        assert!((s.acc_m_s2[k] - a).abs() < 1e-12);
    }
    assert_eq!(s.z_m, s.com_m[2]);
    assert_eq!(s.z_m_s2, s.acc_m_s2[2]);
    let an = (s.acc_m_s2.iter().map(|x| x * x).sum::<f64>()).sqrt();
    assert!((s.acc_g - an / 9.81).abs() < 1e-15);
    let p = m.pose(q).unwrap();
    assert!((p.platform_com_m - nalgebra::Vector3::from(s.com_m)).norm() < 1e-15);
    assert!((p.coupler_angle_rad - s.alpha_rad).abs() < 1e-15);
}
