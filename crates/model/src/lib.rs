//! # vscreen-model: the mechanism model of the 1-DOF parallel vibrating screen
//!
//! Forward and inverse dynamics, kinematics, energies, energy-transfer efficiency and
//! mass optimization of the parallel vibrating screen mechanism (PVSM) of Xiao, Wu, Li,
//! Shen and Yang (2021), "Forward Dynamic Solution and Optimization of a 1-DOF Parallel
//! Mechanism for Vibrating Screen" (`shared/paper.md`; equation numbers below are the
//! paper's), with the reference geometry of `shared/reference-prototype.md`. Pure: no
//! I/O, no threads, no allocation on the per-tick paths.
//!
//! ## The mechanism
//!
//! A planar four-bar R1-R2-R3-R4 stands in the vertical plane `x = 0`: the crank R1R2
//! (link 1, driven at R1 by the motor), the coupler R2R3 (link 2), the rocker R4R3
//! (link 3) and the ground R1R4. The screen platform (link 4) is a plate hinged along the
//! coupler by the revolute joint R5, whose axis is the line R2R3; its far edge is held by
//! the strut S6S7 (link 5), a rod with ball joints at S6 (on the platform) and S7 (fixed).
//! One crank angle `q` fixes everything: the platform translates in z, rotates by alpha
//! about x (with the coupler) and by beta about the hinge R5 (paper section 2).
//!
//! ## Frames and branches
//!
//! World frame: origin at R1; `x` normal to the four-bar plane, toward the platform;
//! `y` along R1 -> R4; `z` up; gravity along -z. Then, for crank angle `q` (about +x,
//! from +y):
//!
//! - `R2 = (0, l1 cos q, l1 sin q)`, `R4 = (0, l7, 0)`.
//! - `R3` is where the circles (R2, l2) and (R4, l3) meet, on the side reached by
//!   rotating `R4 - R2` by +90 deg about +x (the "open" branch, R3 above the line R2R4).
//! - `u = (R3 - R2)/l2` (hinge direction), `n = x cross u`, `M` the midpoint of R2R3.
//! - `S6 = M + l4 (cos(beta) x + sin(beta) n)`, with beta the root of
//!   `|S6 - S7| = l5`, i.e. `A cos(beta) + B sin(beta) = C`, on the branch with the
//!   smaller |beta| (about -28..-20 deg in the reference prototype). `S7 = (l8, l7/2, H)`.
//! - The platform's body frame is `(u, e2, e3)` with `e2 = cos(beta) x + sin(beta) n` (in
//!   the plate, hinge -> S6) and `e3 = u x e2`; its rotation matrix has these columns.
//!
//! [`Model::new`] checks that this assembles, without singularity and without a branch
//! jump, at [`model::ASSEMBLY_CHECK_SAMPLES`] angles over a full crank turn.
//!
//! ## Bodies
//!
//! Links 1, 2, 3 and the strut are slender rods (COM at mid-length, `m L^2 / 12` about
//! axes normal to the rod, nothing about the rod; the strut's spin about its own axis is
//! an idle freedom). The platform is a thin plate `a = l2` by `b = l4`, its edge on the
//! hinge, COM at `M + (l4/2) e2`, body inertia `diag(m b^2, m a^2, m (a^2 + b^2)) / 12` in
//! `(u, e2, e3)`, world inertia `R J R^T`. Inertias scale with the masses. An optional
//! [`MaterialLoad`] is a point mass fixed in the platform frame.
//!
//! ## Dynamics
//!
//! The closed-form kinematics runs on second-order Taylor jets ([`jet::Jet`]), giving
//! exact `dr_i/dq` and `d2r_i/dq2` for every COM and the angular velocity coefficients
//! `c_i = vee(R' R^T)` with their derivatives: the paper's velocity coefficient matrices
//! B and C of Eq. (2) and the velocity-product accelerations of Eqs. (3), (13)-(14). The
//! principle of virtual work, Eqs. (4)-(5), then gives the dynamic response equation
//! Eq. (6) in scalar form ([`Terms`]):
//!
//! `H(q) qdd + P(q) qd^2 + G(q) = tau - tau_friction(qd)`
//!
//! with `H = sum m_i |dr_i/dq|^2 + c_i . J_i c_i` (Eq. 7, Eq. 10),
//! `P = sum m_i dr_i/dq . d2r_i/dq2 + c_i . (J_i c_i' + c_i x J_i c_i)` (Eq. 8, Eq. 11,
//! with the gyroscopic term the paper's Eq. (5) drops) and `G = g sum m_i dz_i/dq`
//! (Eq. 12, gravity). The gyroscopic term's projection `c . (c x J c)` is a triple
//! product with a repeated vector, hence identically zero for a 1-DOF mechanism; it is
//! computed anyway and reported as [`Terms::p_gyro_kg_m2`], and a test shows it vanishes.
//! Lagrange's equation gives the same `P` as `dH/dq / 2`; a test checks the two agree.
//!
//! ## Example: the paper's drive case
//!
//! ```
//! use vscreen_model::integrate::{self, Method, State};
//! use vscreen_model::{efficiency, Model, Params};
//!
//! let model = Model::new(Params::reference())?;
//! let start = State { t_s: 0.0, q_rad: 1.2, qd_rad_s: 1.0 };
//! // 0.05 N*m for 0.15 s, the paper's Euler scheme with dt = 1e-4 s.
//! let mut peak_acc_g = 0.0f64;
//! let end = integrate::simulate(&model, start, 0.05, 1e-4, 0.15, Method::Euler, |s| {
//!     peak_acc_g = peak_acc_g.max(s.platform.acc_g);
//! })?;
//! assert!((2.3..2.7).contains(&end.q_rad)); // about 140 deg
//! let f_p = efficiency::f_p(model.params())?; // Eq. (19), about 0.36
//! assert!((0.30..0.40).contains(&f_p));
//! # Ok::<(), vscreen_model::ModelError>(())
//! ```
//!
//! ## Modules
//!
//! - [`params`]: [`Params`] (TOML-overridable), validation, [`ConfigError`].
//! - [`model`]: [`Model`]: pose, terms, forward / inverse dynamics, platform motion law
//!   (Figs. 4-8), energies, [`ModelError`].
//! - [`integrate`]: the paper's Euler scheme Eq. (15), RK4, adaptive Dormand-Prince, and
//!   an allocation-free `simulate`.
//! - [`efficiency`]: zeta_p and f_p, Eqs. (18)-(19), and the fast table for optimizing.
//! - [`optimize`]: differential evolution (section 5, Tables 1-3, Fig. 9) and the exact
//!   optimum by vertex enumeration.
#![deny(missing_docs)]

pub mod efficiency;
pub mod integrate;
pub mod jet;
pub mod model;
pub mod optimize;
pub mod params;

pub use integrate::{Method, State, Stepper};
pub use model::{BodyCoeffs, Energy, Model, ModelError, PlatformState, Pose, Terms};
pub use params::{ConfigError, Friction, Geometry, MaterialLoad, Params};
