//! The mechanism model: closed-form kinematics on jets, the dynamic response equation
//! (paper Eq. 6) from the principle of virtual work (Eqs. 4-12), forward and inverse
//! dynamics, the platform's motion law and the energies.
//!
//! Everything here is a pure function of the crank angle `q` (and `qd`, `qdd`, `tau`),
//! allocation-free, and refuses non-finite input with a typed [`ModelError`].
//!
//! # How one evaluation goes
//!
//! 1. `kin` runs the closed-form position analysis of the crate docs on [`Jet`]s: the
//!    crank point R2, the four-bar's R3 (circle intersection, open branch), the hinge
//!    direction u, beta (from `A cos(beta) + B sin(beta) = C`, smaller-|beta| root, its
//!    derivatives by implicit differentiation), the platform axes and the strut. Each
//!    quantity comes out with its exact first and second q-derivatives.
//! 2. `terms_from_kin` turns those into the paper's coefficients: per body
//!    `dr/dq` and `d2r/dq2` of the COM (rows of B and of the velocity-product
//!    accelerations, Eqs. 2-3, 13-14), the angular-velocity coefficient `c` and `c'`
//!    (rows of C), then `H`, `P`, `G` of Eq. (6) with the masses and inertias.
//! 3. [`Model::forward`] solves Eq. (6) for qdd with the friction rule; the platform's
//!    motion at `(q, qd, qdd)` is the chain rule on the coefficients.
//!
//! [`Model::forward_full`] is the hot path (the controller's and the plant's per-tick
//! call): a few hundred nanoseconds, no allocation (both measured, see the benches and
//! `tests/no_alloc.rs`). [`Model::new`] is not: it checks a full crank turn densely.

// `!(x > 0.0)` is used on purpose throughout: it is also true for NaN, which must be
// refused as well.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

use nalgebra::{Matrix3, Vector3};

use crate::jet::{Jet, Jet3};
use crate::params::{ConfigError, Params};

/// Standard gravity used to express accelerations in g (`acc_g`), m/s^2. Kept separate
/// from [`Params::gravity_m_s2`] so that a zero-gravity study still reports accelerations
/// in the usual unit.
pub const G_UNIT_M_S2: f64 = 9.81;

/// Number of crank angles [`Model::new`] checks over one turn (spacing 0.088 deg). Dense
/// enough that a branch jump or a loss of assembly between two samples would need a
/// feature narrower than 1.5 mrad of crank travel.
pub const ASSEMBLY_CHECK_SAMPLES: usize = 4096;

/// Relative margin below which a square-root discriminant counts as singular rather than
/// merely small: at `1e-10` the derivatives there are ~1e5 times their usual size and the
/// velocity coefficients stop being meaningful for a real machine.
const SINGULAR_MARGIN: f64 = 1e-10;

/// Largest accepted deviation of beta from its first-order prediction between two
/// consecutive check samples, rad. Any smooth motion of the reference prototype deviates
/// by ~1e-6 rad; a switch to the other strut branch jumps by twice the half-angle, far
/// more than this.
const BRANCH_JUMP_RAD: f64 = 0.05;

/// Why the mechanism cannot be put together at a crank angle.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum AssemblyFailure {
    /// The circles (R2, l2) and (R4, l3) do not intersect: the four-bar loop is open.
    FourBarLoopOpen,
    /// No beta puts S6 at distance l5 from S7: the strut cannot reach.
    StrutCannotReach,
}

impl core::fmt::Display for AssemblyFailure {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(match self {
            AssemblyFailure::FourBarLoopOpen => {
                "the four-bar loop R1-R2-R3-R4 does not close (|R2R4| outside [|l2-l3|, l2+l3])"
            }
            AssemblyFailure::StrutCannotReach => {
                "the strut S6-S7 cannot reach (no beta with |S6 - S7| = l5)"
            }
        })
    }
}

/// Why the mechanism is singular at a crank angle.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum Singularity {
    /// R3 on the line R2R4 (coupler and rocker aligned): the loop is at its limit.
    FourBarToggle,
    /// The beta equation `A cos(beta) + B sin(beta) = C` has a double root: the strut is
    /// tangent to the circle S6 sweeps about the hinge, beta's derivative is infinite.
    StrutTangent,
    /// The generalized inertia H is not positive.
    MassMatrixNotPositive,
    /// Beta left the smaller-|beta| branch between two samples of the assembly check
    /// (the two roots exchange order).
    BetaBranchJump,
}

impl core::fmt::Display for Singularity {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(match self {
            Singularity::FourBarToggle => "four-bar toggle: R3 lies on the line R2R4",
            Singularity::StrutTangent => {
                "strut tangent: the beta equation has a double root (beta' infinite)"
            }
            Singularity::MassMatrixNotPositive => "generalized inertia H(q) is not positive",
            Singularity::BetaBranchJump => "beta jumps off the smaller-|beta| branch",
        })
    }
}

/// Errors of the model.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum ModelError {
    /// A parameter is invalid (names the field).
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// The mechanism cannot be assembled at this crank angle.
    #[error("cannot assemble at q = {q_rad} rad: {reason}")]
    CannotAssemble {
        /// Crank angle, rad.
        q_rad: f64,
        /// What fails.
        reason: AssemblyFailure,
    },
    /// The mechanism is singular at this crank angle.
    #[error("singular at q = {q_rad} rad: {reason}")]
    Singular {
        /// Crank angle, rad.
        q_rad: f64,
        /// Which singularity.
        reason: Singularity,
    },
    /// An input (or a computed output) is NaN or infinite.
    #[error("{what} is not finite ({value})")]
    NonFinite {
        /// Name of the quantity, with its unit (e.g. `qd_rad_s`).
        what: &'static str,
        /// The value found.
        value: f64,
    },
    /// The adaptive integrator used its whole step budget before reaching the end time
    /// (see [`crate::integrate::AdaptiveConfig::max_steps`]).
    #[error(
        "dopri45 gave up after {limit} trial steps at t = {t_s} s of {t_end_s} s \
         (step now {dt_s} s): the error estimate keeps the step tiny; raise max_steps or \
         loosen rtol/atol if the dynamics are genuinely this stiff"
    )]
    StepLimit {
        /// The budget, trial steps (accepted + rejected).
        limit: u64,
        /// Time reached, s.
        t_s: f64,
        /// End time asked for, s.
        t_end_s: f64,
        /// The step size at the moment it gave up, s.
        dt_s: f64,
    },
    /// An argument is out of its domain (e.g. `dt_s <= 0`).
    #[error("{what} = {value} is invalid: expected {expected}")]
    InvalidArgument {
        /// Name of the argument, with its unit.
        what: &'static str,
        /// The value given.
        value: f64,
        /// What was expected.
        expected: &'static str,
    },
}

#[inline]
fn finite(what: &'static str, value: f64) -> Result<f64, ModelError> {
    if value.is_finite() {
        Ok(value)
    } else {
        Err(ModelError::NonFinite { what, value })
    }
}

// Small fixed-size vector helpers on [f64; 3] (cheaper to read than nalgebra here and
// trivially inlined).
#[inline]
fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
#[inline]
fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}
#[inline]
fn add(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}
#[inline]
fn scale(a: [f64; 3], k: f64) -> [f64; 3] {
    [a[0] * k, a[1] * k, a[2] * k]
}
#[inline]
fn norm(a: [f64; 3]) -> f64 {
    dot(a, a).sqrt()
}

/// Index of each body in the per-body arrays.
pub mod body {
    /// Link 1, the crank R1R2.
    pub const CRANK: usize = 0;
    /// Link 2, the coupler R2R3 (carries the hinge R5).
    pub const COUPLER: usize = 1;
    /// Link 3, the rocker R4R3.
    pub const ROCKER: usize = 2;
    /// Link 4, the screen platform.
    pub const PLATFORM: usize = 3;
    /// Link 5, the strut S6S7.
    pub const STRUT: usize = 4;
}

/// Velocity coefficients of one body at a crank angle (paper Eqs. 13-14 with `qd = 1`,
/// `qdd = 0`). Multiply by `qd` (and `qd^2`) to get velocities (and the velocity-product
/// accelerations).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct BodyCoeffs {
    /// COM position r_i, world, m.
    pub com_m: [f64; 3],
    /// dr_i/dq, m/rad (the rows of the paper's B).
    pub dr_m_per_rad: [f64; 3],
    /// d2r_i/dq2, m/rad^2: the COM acceleration is `dr qdd + d2r qd^2`.
    pub d2r_m_per_rad2: [f64; 3],
    /// Angular velocity coefficient c_i = vee(R' R^T) (rows of the paper's C), rad/rad:
    /// omega_i = c_i qd. For the slender rods it is `e x e'` (the axis spin is idle).
    pub c: [f64; 3],
    /// dc_i/dq, rad/rad^2: the angular acceleration is `c qdd + c' qd^2`.
    pub dc_dq: [f64; 3],
    /// Kinetic energy per unit mass per `qd^2 / 2`: `|dr/dq|^2 + c . (J/m) c`, m^2.
    /// The body's share of H is `m k_m2` (inertia scales with mass).
    pub k_m2: f64,
    /// The body's velocity-product term per unit mass without the gyroscopic part:
    /// `dr/dq . d2r/dq2 + c . (J/m) c'`, m^2.
    pub p_m2: f64,
    /// The gyroscopic projection per unit mass `c . (c x (J/m) c)`, m^2: zero for the
    /// rods by construction (J c is parallel to c), computed for the platform.
    pub gyro_m2: f64,
}

/// Coefficients of the 1-DOF dynamic response equation (paper Eq. 6) at a crank angle:
///
/// `H(q) qdd + P(q) qd^2 + G(q) = tau - tau_friction(qd)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Terms {
    /// Crank angle the terms are evaluated at, rad.
    pub q_rad: f64,
    /// Generalized inertia H (Eq. 7), kg*m^2.
    pub h_kg_m2: f64,
    /// Velocity-product coefficient (Eq. 8 with the gyroscopic term): `P qd^2` is a
    /// generalized force in N*m. Equals `dH/dq / 2` (Lagrange), kg*m^2 (per rad).
    pub p_kg_m2: f64,
    /// Part of `p_kg_m2` contributed by the gyroscopic torques `omega x (J omega)`
    /// projected on the virtual rotations: `sum_i c_i . (c_i x J_i c_i)`. For a 1-DOF
    /// mechanism this is identically zero (a triple product with a repeated vector); it
    /// is computed, not assumed, and reported so a test can show it.
    pub p_gyro_kg_m2: f64,
    /// Gravity generalized force G = dV/dq (Eq. 12 with gravity as the external force),
    /// N*m.
    pub g_nm: f64,
    /// Per-body coefficients, indexed by [`body`].
    pub bodies: [BodyCoeffs; 5],
    /// The material load's point coefficients (zero when there is no load).
    pub load: BodyCoeffs,
}

/// Positions and orientations at a crank angle, world frame, m and rad.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    /// Crank angle, rad.
    pub q_rad: f64,
    /// R1, the crank pivot (origin).
    pub r1_m: Vector3<f64>,
    /// R2, crank-coupler joint.
    pub r2_m: Vector3<f64>,
    /// R3, coupler-rocker joint.
    pub r3_m: Vector3<f64>,
    /// R4, rocker pivot.
    pub r4_m: Vector3<f64>,
    /// M, midpoint of R2R3 on the hinge R5.
    pub m_m: Vector3<f64>,
    /// S6, platform end of the strut.
    pub s6_m: Vector3<f64>,
    /// S7, fixed ball joint.
    pub s7_m: Vector3<f64>,
    /// Platform COM.
    pub platform_com_m: Vector3<f64>,
    /// Material load position (equals the platform COM when there is no load).
    pub load_m: Vector3<f64>,
    /// Platform orientation: columns are the body axes `u` (along R2 -> R3), `e2` (in the
    /// plate, from the hinge toward S6) and `e3 = u x e2`, in world coordinates.
    pub platform_rotation: Matrix3<f64>,
    /// Coupler angle about +x from +y (direction of R2 -> R3); also the platform's
    /// rotation alpha about x, rad.
    pub coupler_angle_rad: f64,
    /// Rocker angle about +x from +y (direction of R4 -> R3), rad.
    pub rocker_angle_rad: f64,
    /// Platform rotation about the hinge R5, rad (spec branch: about -28..-20 deg).
    pub beta_rad: f64,
}

/// The platform's motion at an instant (paper Figs. 4-8), world frame.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize)]
pub struct PlatformState {
    /// COM position, m.
    pub com_m: [f64; 3],
    /// COM velocity, m/s.
    pub vel_m_s: [f64; 3],
    /// COM acceleration, m/s^2 (kinematic, gravity not included).
    pub acc_m_s2: [f64; 3],
    /// Angular velocity, rad/s.
    pub omega_rad_s: [f64; 3],
    /// Angular acceleration, rad/s^2.
    pub omega_dot_rad_s2: [f64; 3],
    /// COM height z, m.
    pub z_m: f64,
    /// dz/dt, m/s.
    pub z_m_s: f64,
    /// d2z/dt2, m/s^2.
    pub z_m_s2: f64,
    /// Rotation alpha about x (the coupler angle: direction of the hinge line from +y),
    /// rad.
    pub alpha_rad: f64,
    /// d alpha/dt, rad/s.
    pub alpha_rad_s: f64,
    /// d2 alpha/dt2, rad/s^2.
    pub alpha_rad_s2: f64,
    /// Rotation beta about the hinge R5, rad: the plate direction is
    /// `e2 = cos(beta) x + sin(beta) n` (`n = x cross u`), so positive beta turns the
    /// plate about `-u`; the angular velocity is `alpha' x - beta' u`.
    pub beta_rad: f64,
    /// d beta/dt, rad/s.
    pub beta_rad_s: f64,
    /// d2 beta/dt2, rad/s^2.
    pub beta_rad_s2: f64,
    /// |COM acceleration| in g (divided by [`G_UNIT_M_S2`]).
    pub acc_g: f64,
}

/// Kinetic and potential energy of the whole mechanism (with the load), J.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Energy {
    /// Kinetic energy `H qd^2 / 2`, J.
    pub kinetic_j: f64,
    /// Gravitational potential energy, zero at z = 0 (the plane of R1), J.
    pub potential_j: f64,
}

impl Energy {
    /// kinetic + potential, J.
    pub fn total_j(&self) -> f64 {
        self.kinetic_j + self.potential_j
    }
}

/// A point or direction in the four-bar plane x = 0, as jets of its (y, z) coordinates.
type Planar = [Jet; 2];

#[inline]
fn planar3(p: &Planar) -> Jet3 {
    Jet3([Jet::cst(0.0), p[0], p[1]])
}

/// Everything the closed-form kinematics produces at one crank angle, as jets. The
/// four-bar lives in the plane x = 0 and is kept two-dimensional (no work on zeros).
#[derive(Debug, Clone, Copy)]
struct Kin {
    r2: Planar,
    r3: Planar,
    mid: Planar,
    /// Unit hinge direction u = (R3 - R2) / l2.
    u: Planar,
    /// Rocker unit axis (R3 - R4) / l3.
    e_rocker: Planar,
    /// Platform axes u, e2, e3 (3D).
    axes: [Jet3; 3],
    beta: Jet,
    s6: Jet3,
    plate_com: Jet3,
    strut_com: Jet3,
    /// Strut unit axis (S7 - S6) / l5.
    e_strut: Jet3,
    /// The load's position (the platform COM when there is no load).
    load: Jet3,
}

/// The validated mechanism model. Cheap to clone, `Send + Sync`, no interior state:
/// every method is a pure function.
#[derive(Debug, Clone)]
pub struct Model {
    params: Params,
    /// Inertia per unit mass about normal axes for the rods: L^2/12, m^2.
    rod_j_per_kg: [f64; 5],
    /// Platform body inertia per unit mass along (u, e2, e3), m^2.
    plate_j_per_kg: [f64; 3],
    load_mass_kg: f64,
    load_offset_m: [f64; 3],
    s7: [f64; 3],
    /// 1 / l1, 1 / l2, 1 / l3, -, 1 / l5 (precomputed: divisions are the slowest
    /// arithmetic on the per-tick path).
    inv_len: [f64; 5],
    /// 1 / (2 l4).
    half_inv_l4: f64,
}

impl Model {
    /// Validate the parameters and check that the mechanism assembles, on the spec's
    /// branches, without singularity, at [`ASSEMBLY_CHECK_SAMPLES`] crank angles over a
    /// full turn, with H > 0 and beta continuous on the smaller-|beta| branch. The error
    /// names the field, or the crank angle and the reason.
    pub fn new(params: Params) -> Result<Model, ModelError> {
        params.validate()?;
        let g = params.geometry;
        let (load_mass_kg, load_offset_m) = match params.load {
            Some(l) => (l.mass_kg, l.offset_m),
            None => (0.0, [0.0; 3]),
        };
        let model = Model {
            params,
            rod_j_per_kg: [
                g.l1_m * g.l1_m / 12.0,
                g.l2_m * g.l2_m / 12.0,
                g.l3_m * g.l3_m / 12.0,
                0.0,
                g.l5_m * g.l5_m / 12.0,
            ],
            plate_j_per_kg: [
                g.l4_m * g.l4_m / 12.0,
                g.l2_m * g.l2_m / 12.0,
                (g.l2_m * g.l2_m + g.l4_m * g.l4_m) / 12.0,
            ],
            load_mass_kg,
            load_offset_m,
            s7: [g.l8_m, g.l7_m / 2.0, g.h_m],
            inv_len: [1.0 / g.l1_m, 1.0 / g.l2_m, 1.0 / g.l3_m, 0.0, 1.0 / g.l5_m],
            half_inv_l4: 0.5 / g.l4_m,
        };
        let n = ASSEMBLY_CHECK_SAMPLES;
        let dq = core::f64::consts::TAU / n as f64;
        let mut prev: Option<(f64, Jet)> = None;
        for i in 0..=n {
            // Sample n + 1 closes the turn so the last interval is checked too.
            let q = i as f64 * dq;
            let k = model.kin(q)?;
            let t = model.terms_from_kin(q, &k);
            if !(t.h_kg_m2 > 0.0) {
                return Err(ModelError::Singular {
                    q_rad: q,
                    reason: Singularity::MassMatrixNotPositive,
                });
            }
            if let Some((_, b0)) = prev {
                let predicted = b0.v + b0.d1 * dq;
                if (k.beta.v - predicted).abs() > BRANCH_JUMP_RAD {
                    return Err(ModelError::Singular {
                        q_rad: q,
                        reason: Singularity::BetaBranchJump,
                    });
                }
            }
            prev = Some((q, k.beta));
        }
        Ok(model)
    }

    /// The parameters this model was built from.
    pub fn params(&self) -> &Params {
        &self.params
    }

    /// Closed-form kinematics on jets (see the crate docs for frames and branches).
    #[inline(always)]
    fn kin(&self, q_rad: f64) -> Result<Kin, ModelError> {
        let g = &self.params.geometry;
        let q = Jet::var(q_rad);
        let (s, c) = q.sin_cos();
        let r2: Planar = [c.scale(g.l1_m), s.scale(g.l1_m)];

        // Four-bar: R3 = R2 + k d + m perp(d), d = R4 - R2, perp = +90 deg about +x,
        // k = a/D, m = h/D with a the foot of R3 along d and h its height above it.
        let dy = Jet::cst(g.l7_m) - r2[0];
        let dz = -r2[1];
        let d2 = dy * dy + dz * dz;
        let l2sq = g.l2_m * g.l2_m;
        let l3sq = g.l3_m * g.l3_m;
        let inv_d2 = d2.recip();
        let k = (Jet::cst(l2sq - l3sq) + d2) * inv_d2.scale(0.5);
        let msq = inv_d2.scale(l2sq) - k * k; // (h/D)^2
        if !(msq.v > 0.0) {
            return Err(if msq.v.is_nan() {
                ModelError::NonFinite {
                    what: "four-bar discriminant",
                    value: msq.v,
                }
            } else {
                ModelError::CannotAssemble {
                    q_rad,
                    reason: AssemblyFailure::FourBarLoopOpen,
                }
            });
        }
        // h^2 / l2^2 = msq * D^2 / l2^2: a dimensionless toggle margin.
        if msq.v * d2.v / l2sq < SINGULAR_MARGIN {
            return Err(ModelError::Singular {
                q_rad,
                reason: Singularity::FourBarToggle,
            });
        }
        let m = msq.sqrt();
        let r3: Planar = [r2[0] + k * dy - m * dz, r2[1] + k * dz + m * dy];

        // Hinge line: u along R2 -> R3, n = x cross u = (0, -u_z, u_y); M its midpoint.
        let inv_l2 = self.inv_len[1];
        let u: Planar = [(r3[0] - r2[0]).scale(inv_l2), (r3[1] - r2[1]).scale(inv_l2)];
        let mid: Planar = [(r2[0] + r3[0]).scale(0.5), (r2[1] + r3[1]).scale(0.5)];

        // Strut: |M + l4 e2(beta) - S7| = l5 gives A cos(beta) + B sin(beta) = C with
        // w = M - S7, A = w.x, B = w.n, C = (l5^2 - |w|^2 - l4^2) / (2 l4).
        // w = (-l8, M_y - S7_y, M_z - S7_z): A = -l8 is constant.
        let wy = mid[0] - Jet::cst(self.s7[1]);
        let wz = mid[1] - Jet::cst(self.s7[2]);
        let a = Jet::cst(-self.s7[0]);
        let b = wz * u[0] - wy * u[1];
        let ww = wy * wy + wz * wz + Jet::cst(self.s7[0] * self.s7[0]);
        let cc = (Jet::cst(g.l5_m * g.l5_m - g.l4_m * g.l4_m) - ww).scale(self.half_inv_l4);
        // Solve on plain values first: with A = rho cos(phi), B = rho sin(phi) the roots
        // are beta = phi +- gamma, cos(gamma) = C / rho. Their sines and cosines follow
        // from the angle-addition formulas, so no acos/atan2 is needed to pick the branch.
        let rho = (a.v * a.v + b.v * b.v).sqrt();
        let (c_phi, s_phi, c_gamma) = (a.v / rho, b.v / rho, cc.v / rho);
        let disc = 1.0 - c_gamma * c_gamma;
        if !(disc > 0.0) {
            return Err(if disc.is_nan() {
                ModelError::NonFinite {
                    what: "strut discriminant",
                    value: disc,
                }
            } else {
                ModelError::CannotAssemble {
                    q_rad,
                    reason: AssemblyFailure::StrutCannotReach,
                }
            });
        }
        if disc < SINGULAR_MARGIN {
            return Err(ModelError::Singular {
                q_rad,
                reason: Singularity::StrutTangent,
            });
        }
        let s_gamma = disc.sqrt();
        // cos(phi -+ gamma), sin(phi -+ gamma): the spec's branch has the smaller |beta|,
        // i.e. the larger cos(beta) (both roots taken in (-pi, pi]).
        let (c_plus, s_plus) = (
            c_phi * c_gamma - s_phi * s_gamma,
            s_phi * c_gamma + c_phi * s_gamma,
        );
        let (c_minus, s_minus) = (
            c_phi * c_gamma + s_phi * s_gamma,
            s_phi * c_gamma - c_phi * s_gamma,
        );
        let (c, s) = if c_plus >= c_minus {
            (c_plus, s_plus)
        } else {
            (c_minus, s_minus)
        };
        // Derivatives by implicit differentiation of F = A cos(beta) + B sin(beta) - C = 0
        // (exact; the jets supply A', A'', B', B'', C', C''). dF/dbeta = B c - A s has
        // magnitude rho sin(gamma) > 0, guaranteed by the discriminant check above.
        let dfdb = b.v * c - a.v * s;
        let beta1 = (cc.d1 - a.d1 * c - b.d1 * s) / dfdb;
        // Second derivative; A c + B s = C on the root.
        let beta2 = (cc.d2 - a.d2 * c - b.d2 * s - 2.0 * beta1 * (b.d1 * c - a.d1 * s)
            + beta1 * beta1 * cc.v)
            / dfdb;
        let beta = Jet {
            v: s.atan2(c),
            d1: beta1,
            d2: beta2,
        };
        let sb = Jet {
            v: s,
            d1: c * beta1,
            d2: c * beta2 - s * beta1 * beta1,
        };
        let cb = Jet {
            v: c,
            d1: -s * beta1,
            d2: -s * beta2 - c * beta1 * beta1,
        };
        let u3 = planar3(&u);
        let e2 = Jet3([cb, -(sb * u[1]), sb * u[0]]);
        let e3 = u3.cross(&e2);
        let mid3 = planar3(&mid);
        let s6 = mid3 + e2.scale(g.l4_m);
        let plate_com = mid3 + e2.scale(0.5 * g.l4_m);
        let s7 = Jet3::cst(self.s7);
        let inv_l3 = self.inv_len[2];
        let e_rocker: Planar = [
            r3[0].scale(inv_l3) - Jet::cst(g.l7_m * inv_l3),
            r3[1].scale(inv_l3),
        ];
        let load = if self.load_mass_kg > 0.0 {
            let o = self.load_offset_m;
            plate_com + u3.scale(o[0]) + e2.scale(o[1]) + e3.scale(o[2])
        } else {
            plate_com
        };
        Ok(Kin {
            r2,
            r3,
            mid,
            u,
            e_rocker,
            axes: [u3, e2, e3],
            beta,
            s6,
            plate_com,
            strut_com: (s6 + s7).scale(0.5),
            e_strut: (s7 - s6).scale(self.inv_len[4]),
            load,
        })
    }

    /// H, P, G and the per-body coefficients from the jets (paper Eqs. 7-12).
    #[inline(always)]
    fn terms_from_kin(&self, q_rad: f64, k: &Kin) -> Terms {
        let p = &self.params;
        let g = &p.geometry;
        let mass = &p.masses_kg;
        let mut bodies = [BodyCoeffs::default(); 5];

        // Planar rods (crank, coupler, rocker): COM velocity in the plane, rotation about
        // x at theta' = e_y e_z' - e_z e_y' (e the unit axis), theta'' = e_y e_z'' - e_z e_y''
        // (the e' x e' part vanishes). J = m L^2 / 12 about x.
        let r4y = Jet::cst(g.l7_m);
        let coms: [Planar; 3] = [
            [k.r2[0].scale(0.5), k.r2[1].scale(0.5)],
            k.mid,
            [(k.r3[0] + r4y).scale(0.5), k.r3[1].scale(0.5)],
        ];
        let inv_l1 = self.inv_len[0];
        let axes: [Planar; 3] = [
            [k.r2[0].scale(inv_l1), k.r2[1].scale(inv_l1)],
            k.u,
            k.e_rocker,
        ];
        for i in 0..3 {
            let (pc, e) = (&coms[i], &axes[i]);
            let w = e[0].v * e[1].d1 - e[1].v * e[0].d1;
            let wd = e[0].v * e[1].d2 - e[1].v * e[0].d2;
            let v = [0.0, pc[0].d1, pc[1].d1];
            let a = [0.0, pc[0].d2, pc[1].d2];
            let j = self.rod_j_per_kg[i];
            bodies[i] = BodyCoeffs {
                com_m: [0.0, pc[0].v, pc[1].v],
                dr_m_per_rad: v,
                d2r_m_per_rad2: a,
                c: [w, 0.0, 0.0],
                dc_dq: [wd, 0.0, 0.0],
                k_m2: v[1] * v[1] + v[2] * v[2] + j * w * w,
                p_m2: v[1] * a[1] + v[2] * a[2] + j * w * wd,
                gyro_m2: 0.0,
            };
        }

        // The strut, a slender rod in space with unit axis e: omega = e x e' (its spin
        // about e is idle and carries no inertia), omega' = e x e''. Both are normal to e,
        // where J = m L^2 / 12, so J c is parallel to c and the gyroscopic projection is
        // exactly zero.
        {
            let e = &k.e_strut;
            let (c, cd) = (cross(e.v(), e.d1()), cross(e.v(), e.d2()));
            let v = k.strut_com.d1();
            let a = k.strut_com.d2();
            let j = self.rod_j_per_kg[body::STRUT];
            bodies[body::STRUT] = BodyCoeffs {
                com_m: k.strut_com.v(),
                dr_m_per_rad: v,
                d2r_m_per_rad2: a,
                c,
                dc_dq: cd,
                k_m2: dot(v, v) + j * dot(c, c),
                p_m2: dot(v, a) + j * dot(c, cd),
                gyro_m2: 0.0,
            };
        }

        // The platform: c = vee(R' R^T) = 1/2 sum_k e_k x e_k', c' = 1/2 sum_k e_k x e_k''
        // (the e_k' x e_k' terms vanish); J_world = sum_k J_k e_k e_k^T. Here J c is not
        // parallel to c, and the gyroscopic term c . (c x J c) is computed as such.
        {
            let mut c = [0.0; 3];
            let mut cd = [0.0; 3];
            for ax in &k.axes {
                c = add(c, cross(ax.v(), ax.d1()));
                cd = add(cd, cross(ax.v(), ax.d2()));
            }
            c = scale(c, 0.5);
            cd = scale(cd, 0.5);
            let mut jc = [0.0; 3];
            let mut jcd = [0.0; 3];
            for (ax, &jk) in k.axes.iter().zip(&self.plate_j_per_kg) {
                let e = ax.v();
                jc = add(jc, scale(e, jk * dot(e, c)));
                jcd = add(jcd, scale(e, jk * dot(e, cd)));
            }
            let v = k.plate_com.d1();
            let a = k.plate_com.d2();
            bodies[body::PLATFORM] = BodyCoeffs {
                com_m: k.plate_com.v(),
                dr_m_per_rad: v,
                d2r_m_per_rad2: a,
                c,
                dc_dq: cd,
                k_m2: dot(v, v) + dot(c, jc),
                p_m2: dot(v, a) + dot(c, jcd),
                gyro_m2: dot(c, cross(c, jc)),
            };
        }

        // Sum with the masses: H (Eq. 7/10), P (Eq. 8/11: the COM velocity-product
        // acceleration, J eps(qd) and the gyroscopic omega x J omega projected on the
        // virtual motion), G (Eq. 12 with gravity).
        let mut h = 0.0;
        let mut pp = 0.0;
        let mut gyro = 0.0;
        let mut gz = 0.0;
        for (b, &m) in bodies.iter().zip(mass) {
            h += m * b.k_m2;
            pp += m * (b.p_m2 + b.gyro_m2);
            gyro += m * b.gyro_m2;
            gz += m * b.dr_m_per_rad[2];
        }
        let lv = k.load.d1();
        let la = k.load.d2();
        let ml = self.load_mass_kg;
        let load = BodyCoeffs {
            com_m: k.load.v(),
            dr_m_per_rad: lv,
            d2r_m_per_rad2: la,
            c: [0.0; 3],
            dc_dq: [0.0; 3],
            k_m2: dot(lv, lv),
            p_m2: dot(lv, la),
            gyro_m2: 0.0,
        };
        h += ml * load.k_m2;
        pp += ml * load.p_m2;
        gz += ml * lv[2];
        Terms {
            q_rad,
            h_kg_m2: h,
            p_kg_m2: pp,
            p_gyro_kg_m2: gyro,
            g_nm: p.gravity_m_s2 * gz,
            bodies,
            load,
        }
    }

    #[inline(always)]
    fn checked_terms(&self, q_rad: f64) -> Result<(Kin, Terms), ModelError> {
        finite("q_rad", q_rad)?;
        let k = self.kin(q_rad)?;
        let t = self.terms_from_kin(q_rad, &k);
        finite("h_kg_m2", t.h_kg_m2)?;
        finite("p_kg_m2", t.p_kg_m2)?;
        finite("g_nm", t.g_nm)?;
        if !(t.h_kg_m2 > 0.0) {
            return Err(ModelError::Singular {
                q_rad,
                reason: Singularity::MassMatrixNotPositive,
            });
        }
        Ok((k, t))
    }

    /// Positions and orientations at crank angle `q_rad`.
    pub fn pose(&self, q_rad: f64) -> Result<Pose, ModelError> {
        finite("q_rad", q_rad)?;
        let k = self.kin(q_rad)?;
        let v3 = |j: &Jet3| Vector3::from(j.v());
        let pl = |p: &Planar| Vector3::new(0.0, p[0].v, p[1].v);
        let [u, e2, e3] = k.axes.map(|a| Vector3::from(a.v()));
        Ok(Pose {
            q_rad,
            r1_m: Vector3::zeros(),
            r2_m: pl(&k.r2),
            r3_m: pl(&k.r3),
            r4_m: Vector3::new(0.0, self.params.geometry.l7_m, 0.0),
            m_m: pl(&k.mid),
            s6_m: v3(&k.s6),
            s7_m: Vector3::from(self.s7),
            platform_com_m: v3(&k.plate_com),
            load_m: v3(&k.load),
            platform_rotation: Matrix3::from_columns(&[u, e2, e3]),
            coupler_angle_rad: k.u[1].v.atan2(k.u[0].v),
            rocker_angle_rad: k.e_rocker[1].v.atan2(k.e_rocker[0].v),
            beta_rad: k.beta.v,
        })
    }

    /// The coefficients of the dynamic response equation at `q_rad`.
    pub fn terms(&self, q_rad: f64) -> Result<Terms, ModelError> {
        self.checked_terms(q_rad).map(|(_, t)| t)
    }

    /// Friction torque at R1 opposing the motion, N*m, and the crank acceleration, from
    /// the terms. See [`Model::forward`] for the zero-speed rule.
    #[inline(always)]
    fn qdd_from_terms(&self, t: &Terms, qd_rad_s: f64, tau_nm: f64) -> f64 {
        let f = &self.params.friction;
        let drive = tau_nm - t.p_kg_m2 * qd_rad_s * qd_rad_s - t.g_nm;
        let friction = if qd_rad_s > 0.0 {
            f.viscous_nm_per_rad_s * qd_rad_s + f.coulomb_nm
        } else if qd_rad_s < 0.0 {
            f.viscous_nm_per_rad_s * qd_rad_s - f.coulomb_nm
        } else if drive.abs() <= f.coulomb_nm {
            // Stuck: static friction balances whatever the drive and gravity apply.
            drive
        } else {
            f.coulomb_nm.copysign(drive)
        };
        (drive - friction) / t.h_kg_m2
    }

    /// Forward dynamics: the crank acceleration qdd (rad/s^2) under the drive torque
    /// `tau_nm` at R1 (counterclockwise about +x positive), solving Eq. 6 for qdd.
    ///
    /// Friction at R1 is `viscous * qd + coulomb * sign(qd)` while moving. At exactly
    /// `qd == 0` the Coulomb part is static: if the net torque `tau - G(q)` does not exceed
    /// the Coulomb level in magnitude, the crank sticks (qdd = 0, and it stays stuck as
    /// long as that holds); otherwise it breaks away with the friction at the Coulomb
    /// level opposing the net torque. (An integrator stepping across `qd = 0` sees the
    /// kinetic friction change sign; [`crate::integrate`] documents how it treats that.)
    pub fn forward(&self, q_rad: f64, qd_rad_s: f64, tau_nm: f64) -> Result<f64, ModelError> {
        finite("qd_rad_s", qd_rad_s)?;
        finite("tau_nm", tau_nm)?;
        let (_, t) = self.checked_terms(q_rad)?;
        finite("qdd_rad_s2", self.qdd_from_terms(&t, qd_rad_s, tau_nm))
    }

    /// Inverse dynamics: the drive torque (N*m) that produces `qdd_rad_s2` at
    /// `(q_rad, qd_rad_s)`, including friction. At `qd == 0` the Coulomb level is added
    /// in the direction of the demanded acceleration (the torque needed to break away);
    /// for `qd == 0, qdd == 0` no friction is added (holding needs only `G`).
    pub fn inverse(&self, q_rad: f64, qd_rad_s: f64, qdd_rad_s2: f64) -> Result<f64, ModelError> {
        finite("qd_rad_s", qd_rad_s)?;
        finite("qdd_rad_s2", qdd_rad_s2)?;
        let (_, t) = self.checked_terms(q_rad)?;
        let f = &self.params.friction;
        let friction = if qd_rad_s != 0.0 {
            f.viscous_nm_per_rad_s * qd_rad_s + f.coulomb_nm.copysign(qd_rad_s)
        } else if qdd_rad_s2 != 0.0 {
            f.coulomb_nm.copysign(qdd_rad_s2)
        } else {
            0.0
        };
        let tau = t.h_kg_m2 * qdd_rad_s2 + t.p_kg_m2 * qd_rad_s * qd_rad_s + t.g_nm + friction;
        finite("tau_nm", tau)
    }

    #[inline(always)]
    fn platform_from(
        &self,
        k: &Kin,
        t: &Terms,
        qd: f64,
        qdd: f64,
    ) -> Result<PlatformState, ModelError> {
        let b = &t.bodies[body::PLATFORM];
        let qd2 = qd * qd;
        let vel = scale(b.dr_m_per_rad, qd);
        let acc = add(scale(b.dr_m_per_rad, qdd), scale(b.d2r_m_per_rad2, qd2));
        let omega = scale(b.c, qd);
        let omega_dot = add(scale(b.c, qdd), scale(b.dc_dq, qd2));
        // alpha is the coupler angle: value by atan2, rates from the coupler's rotation
        // coefficient (the same derivative, already computed).
        let cpl = &t.bodies[body::COUPLER];
        let alpha = Jet {
            v: k.u[1].v.atan2(k.u[0].v),
            d1: cpl.c[0],
            d2: cpl.dc_dq[0],
        };
        let beta = k.beta;
        let s = PlatformState {
            com_m: b.com_m,
            vel_m_s: vel,
            acc_m_s2: acc,
            omega_rad_s: omega,
            omega_dot_rad_s2: omega_dot,
            z_m: b.com_m[2],
            z_m_s: vel[2],
            z_m_s2: acc[2],
            alpha_rad: alpha.v,
            alpha_rad_s: alpha.d1 * qd,
            alpha_rad_s2: alpha.d1 * qdd + alpha.d2 * qd2,
            beta_rad: beta.v,
            beta_rad_s: beta.d1 * qd,
            beta_rad_s2: beta.d1 * qdd + beta.d2 * qd2,
            acc_g: norm(acc) / G_UNIT_M_S2,
        };
        // One branch for all: x * 0 is 0 for finite x and NaN for NaN or +-inf, so the
        // sum is 0 exactly when every component is finite (each is multiplied before adding, so
        // nothing can overflow).
        let mut probe = 0.0;
        for v in [s.vel_m_s, s.acc_m_s2, s.omega_rad_s, s.omega_dot_rad_s2] {
            probe += v[0] * 0.0 + v[1] * 0.0 + v[2] * 0.0;
        }
        probe +=
            s.alpha_rad_s2 * 0.0 + s.beta_rad_s2 * 0.0 + s.alpha_rad_s * 0.0 + s.beta_rad_s * 0.0;
        let all_finite = probe == 0.0 && s.acc_g.is_finite();
        if !all_finite {
            return Err(ModelError::NonFinite {
                what: "platform state",
                value: s.acc_g,
            });
        }
        Ok(s)
    }

    /// The platform's motion at `(q, qd, qdd)`: COM position, velocity, acceleration,
    /// angular velocity and acceleration, z, alpha, beta and their rates.
    pub fn platform(
        &self,
        q_rad: f64,
        qd_rad_s: f64,
        qdd_rad_s2: f64,
    ) -> Result<PlatformState, ModelError> {
        finite("qd_rad_s", qd_rad_s)?;
        finite("qdd_rad_s2", qdd_rad_s2)?;
        let (k, t) = self.checked_terms(q_rad)?;
        self.platform_from(&k, &t, qd_rad_s, qdd_rad_s2)
    }

    /// Forward dynamics and the platform's acceleration-level state in one pass.
    ///
    /// Hot path: the controller's per-tick call. No allocation, bounded work (no loops
    /// that depend on the input), median ~0.35-0.4 us on the project's 2-core machine.
    #[inline]
    pub fn forward_full(
        &self,
        q_rad: f64,
        qd_rad_s: f64,
        tau_nm: f64,
    ) -> Result<(f64, PlatformState), ModelError> {
        finite("qd_rad_s", qd_rad_s)?;
        finite("tau_nm", tau_nm)?;
        let (k, t) = self.checked_terms(q_rad)?;
        let qdd = finite("qdd_rad_s2", self.qdd_from_terms(&t, qd_rad_s, tau_nm))?;
        let s = self.platform_from(&k, &t, qd_rad_s, qdd)?;
        Ok((qdd, s))
    }

    /// Kinetic and potential energy at `(q, qd)`.
    pub fn energy(&self, q_rad: f64, qd_rad_s: f64) -> Result<Energy, ModelError> {
        finite("qd_rad_s", qd_rad_s)?;
        let (_, t) = self.checked_terms(q_rad)?;
        let p = &self.params;
        let mut z_mass = self.load_mass_kg * t.load.com_m[2];
        for (b, &m) in t.bodies.iter().zip(&p.masses_kg) {
            z_mass += m * b.com_m[2];
        }
        Ok(Energy {
            kinetic_j: 0.5 * t.h_kg_m2 * qd_rad_s * qd_rad_s,
            potential_j: p.gravity_m_s2 * z_mass,
        })
    }

    /// Kinetic energy per unit mass and per `qd^2/2` of each body and of the load at
    /// `q_rad`: `k_i = |dr_i/dq|^2 + c_i . (J_i/m_i) c_i`, m^2. The kinetic energy is
    /// `qd^2/2 * (sum_i m_i k_i + m_load k_load)`; used by [`crate::efficiency`].
    pub fn unit_kinetic(&self, q_rad: f64) -> Result<([f64; 5], f64), ModelError> {
        let t = self.terms(q_rad)?;
        Ok((t.bodies.map(|b| b.k_m2), t.load.k_m2))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const fn assert_send_sync<T: Send + Sync>() {}
    // The controller shares one model between threads.
    const _: () = assert_send_sync::<Model>();

    #[test]
    fn everything_is_periodic_in_the_crank_angle() {
        let m = Model::new(Params::reference()).unwrap();
        for i in 0..24 {
            let q = -3.0 + 0.37 * i as f64;
            let (a, b) = (
                m.terms(q).unwrap(),
                m.terms(q + core::f64::consts::TAU).unwrap(),
            );
            assert!((a.h_kg_m2 - b.h_kg_m2).abs() < 1e-15);
            assert!((a.p_kg_m2 - b.p_kg_m2).abs() < 1e-15);
            assert!((a.g_nm - b.g_nm).abs() < 1e-14);
            let (pa, pb) = (
                m.pose(q).unwrap(),
                m.pose(q + core::f64::consts::TAU).unwrap(),
            );
            assert!((pa.s6_m - pb.s6_m).norm() < 1e-13);
            assert!((pa.beta_rad - pb.beta_rad).abs() < 1e-13);
        }
    }

    #[test]
    fn crank_is_link_1_rotating_about_x_at_the_crank_speed() {
        let m = Model::new(Params::reference()).unwrap();
        let t = m.terms(0.7).unwrap();
        let crank = t.bodies[body::CRANK];
        let g = m.params().geometry;
        // COM at l1/2 on the crank; its speed coefficient is l1/2 normal to the crank.
        let expect = [
            0.0,
            -0.5 * g.l1_m * 0.7f64.sin(),
            0.5 * g.l1_m * 0.7f64.cos(),
        ];
        for (got, want) in crank.dr_m_per_rad.iter().zip(expect) {
            assert!((got - want).abs() < 1e-15);
        }
        assert_eq!(crank.c, [1.0, 0.0, 0.0]);
        assert!((crank.k_m2 - (0.25 + 1.0 / 12.0) * g.l1_m * g.l1_m).abs() < 1e-16);
    }

    #[test]
    fn errors_say_where_and_why() {
        let e = ModelError::CannotAssemble {
            q_rad: 3.1,
            reason: AssemblyFailure::StrutCannotReach,
        };
        let s = e.to_string();
        assert!(s.contains("q = 3.1 rad") && s.contains("strut"), "{s}");
        let e = ModelError::Singular {
            q_rad: 0.5,
            reason: Singularity::FourBarToggle,
        };
        assert!(e.to_string().contains("toggle"));
    }
}
