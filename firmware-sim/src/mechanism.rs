//! The simulated mechanism behind the drive, **as built**: the screen's dynamics with its
//! own masses and inertias, friction in every joint, the motor's real torque and a
//! compliant shaft, integrated with classical RK4 at the substep rate.
//!
//! # Equations
//!
//! State: crank angle and speed `q, q̇`; the rotor's angle and speed `θ, ω` (the encoder
//! sits on the rotor); with the strut broken also the platform's angle about its hinge
//! `β, β̇`; and two energy accumulators (motor work, dissipation) integrated with the same
//! RK4 stages so that the energy balance can be checked (`tests/physics.rs`).
//!
//! ```text
//! i'      = (τ_cmd − i) / T_c                        current loop, first-order lag
//! τ_em    = k_t i (1 + r sin(6 p θ + φ_r)) + a_cog sin(n_cog p θ + φ_c)
//! τ_c     = k (θ − q) + d (ω − q̇)                    coupling (rigid: θ ≡ q)
//! J_r ω'  = τ_em − τ_c
//! H(q) q̈  = τ_c − P(q) q̇² − G(q) − B(q) q̇ − D(q, |q̇|) sign(q̇)
//! ```
//!
//! `k_t` is the ratio of the motor's true torque constant to the configured one. `H, P, G`
//! are built from [`vscreen_model::Model::terms`] of the **plant's own** masses and
//! geometry, with each link's inertia about its COM scaled by `build.inertia_scale`
//! (the model ties inertia to mass; a built link does not): per link,
//! `H = Σ m_i (|dr_i/dq|² + s_i c_i·(J_i/m_i) c_i)` and `P` likewise, so `P = H'/2` still
//! holds and energy is conserved exactly in the continuous system.
//!
//! **Joint friction.** Joint `j` joins bodies `A, B` whose angular velocities are
//! `c_A q̇, c_B q̇`; its relative speed is `a_j |q̇|` with `a_j(q) = |c_A − c_B|` (ground:
//! `c = 0`; the ball joints S6, S7 likewise, their torque opposing the relative angular
//! velocity vector). By virtual work its friction torque `f_j` reaches the crank as
//! `a_j f_j`: viscous `B = Σ a_j² b_j`, dry `D = Σ a_j (c_j + (s_j − c_j) e^{−(a_j q̇ / v_s)²})`
//! (Coulomb with a Stribeck rise to the static level `s_j` at low speed), plus the jam's
//! Coulomb level at R1. `model.friction` adds to R1.
//!
//! **Stick-slip.** Dry friction is discontinuous at `q̇ = 0`. After every substep, if `q̇`
//! changed sign (or reached 0) and the crank's net torque at rest cannot overcome the
//! static level `S = Σ a_j s_j (+ jam)`, `q̇` is set to exactly 0 and the crank sticks;
//! while stuck the crank is held (`q̈ = 0`) and only the rotor (and a swinging platform)
//! move, until the net torque breaks it away. This is how a jam stalls the crank.
//!
//! **Material load.** `load_schedule` steps change the mass on the platform over time; a
//! model is built for each step at start-up (model construction checks assembly over a
//! full turn and is not for the hot path), and the step in force is selected by time.
//!
//! **Broken strut.** Without the strut the platform hangs on the hinge R5 and swings
//! freely about it: a second degree of freedom `β`. The four-bar (links 1-3) keeps its
//! 1-DOF terms `H₄, P₄, G₄`; the platform (mass `m`, hinge-to-COM distance `h = l4/2`,
//! body inertias `I_u, I_2, I_3`) has its COM at `r = M(q) + h e2(β)`,
//! `e2 = cos β x + sin β n`, `n = x × u`, and angular velocity `α̇ x − β̇ u` (α the coupler
//! angle). With `ṙ = A q̇ + B β̇`, `A = M' − h sin β α' u`, `B = h ∂e2/∂β`:
//!
//! ```text
//! M11 = H₄ + m|A|² + α'² (I_2 cos²β + I_3 sin²β)    M12 = m A·B    M22 = m h² + I_u
//! M(x) ẍ + C(x, ẋ) + ∇V = Q                          (Lagrange, 2 × 2)
//! C1 = ½ ∂M11/∂q q̇² + ∂M11/∂β q̇ β̇ + ∂M12/∂β β̇²      C2 = (∂M12/∂q − ½ ∂M11/∂β) q̇²
//! ```
//!
//! with the partial derivatives in closed form from the model's second-order coupler
//! coefficients, `V = V₄(q) + m g r_z`, R5's friction acting on `β̇` (dry part smoothed
//! over 0.02 rad/s: the swing never sticks in practice), and the strut and the material
//! gone (fallen off). At the break, `β, β̇` start from the intact values, so the
//! platform's velocity is continuous. The reaction of the swinging plate on the crank
//! is what the controller's 1-DOF model cannot explain (tested in `tests/faults.rs`).
//! Collisions of the swinging plate with the links are not simulated.

use crate::build::{BuildConfig, EncoderBuild, JointFriction, TorqueBuild};
use crate::config::PlantConfig;
use thiserror::Error;
use vscreen_model::{Model, ModelError, Params, Terms};

/// Mass used for "removed" bodies, kg: the model requires positive masses.
pub const NEGLIGIBLE_MASS_KG: f64 = 1e-9;

/// Relative hinge speed over which R5's dry friction is smoothed when the platform
/// swings free, rad/s.
const HINGE_SMOOTHING_RAD_S: f64 = 0.02;

/// Why the mechanism could not be built or stepped.
#[derive(Debug, Clone, PartialEq, Error)]
#[non_exhaustive]
pub enum MechanismError {
    /// The plant's model parameters do not give a working mechanism.
    #[error("plant model ({what}): {source}")]
    Model {
        /// Which variant: `model`, `load_schedule[i]` or `broken strut`.
        what: String,
        /// The model's error.
        #[source]
        source: ModelError,
    },
    /// The state became non-finite (integration blew up).
    #[error("plant state is not finite: q = {q_rad} rad, qd = {qd_rad_s} rad/s")]
    NonFinite {
        /// Crank angle.
        q_rad: f64,
        /// Crank speed.
        qd_rad_s: f64,
    },
}

const Q: usize = 0;
const QD: usize = 1;
const BETA: usize = 2;
const BETAD: usize = 3;
const TH: usize = 4;
const OM: usize = 5;
const WM: usize = 6;
const WD: usize = 7;
const N: usize = 8;
type State = [f64; N];

/// The swinging platform's mass properties (used once the strut is broken).
#[derive(Debug, Clone, Copy)]
struct Plate {
    mass_kg: f64,
    /// Hinge line to COM, m (l4 / 2).
    half_width_m: f64,
    /// Body inertias about the COM along u, e2, e3, kg·m².
    i_kg_m2: [f64; 3],
    /// 2 / l2 (to get u from the coupler's COM and R2).
    two_inv_l2: f64,
}

/// Friction reflected to the crank at one angle.
#[derive(Debug, Clone, Copy)]
struct CrankFriction {
    viscous_nm_per_rad_s: f64,
    dry_nm: f64,
    static_nm: f64,
}

/// One evaluation of the equations of motion.
#[derive(Debug, Clone, Copy)]
struct Eval {
    d: State,
    /// Friction torque needed to hold the crank at rest (the net torque on it), N·m.
    hold_nm: f64,
    /// Static friction level at the crank, N·m.
    static_nm: f64,
    /// Torque on the rotor from the motor, N·m.
    tau_em_nm: f64,
}

/// Crank state and the mechanism's variants.
#[derive(Debug, Clone)]
pub struct Mechanism {
    /// (from time s, model) for each load step, the first from t = 0.
    loads: Vec<(f64, Model)>,
    active_load: usize,
    /// Links 1-3 only (platform and strut masses negligible, no load): the four-bar
    /// once the strut is broken.
    four_bar: Model,
    plate: Plate,
    inertia_scale: [f64; 5],
    joints: [JointFriction; 7],
    torque: TorqueBuild,
    encoder: EncoderBuild,
    rotor_inertia_kg_m2: f64,
    stiffness_nm_per_rad: f64,
    damping_nm_per_rad_s: f64,
    rigid: bool,
    gravity_m_s2: f64,
    strut_broken: bool,
    jam_friction_nm: f64,
    /// Current-loop output in commanded-torque units, N·m.
    current_nm: f64,
    s: State,
    qdd_rad_s2: f64,
    tau_em_nm: f64,
    stuck: bool,
}

fn build(params: Params, what: &str) -> Result<Model, MechanismError> {
    Model::new(params).map_err(|source| MechanismError::Model {
        what: what.to_string(),
        source,
    })
}

fn model_err(what: &'static str) -> impl Fn(ModelError) -> MechanismError {
    move |source| MechanismError::Model {
        what: what.into(),
        source,
    }
}

#[inline]
fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
#[inline]
fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
#[inline]
fn norm(a: [f64; 3]) -> f64 {
    dot(a, a).sqrt()
}
#[inline]
fn lin(a: f64, x: [f64; 3], b: f64, y: [f64; 3]) -> [f64; 3] {
    [
        a * x[0] + b * y[0],
        a * x[1] + b * y[1],
        a * x[2] + b * y[2],
    ]
}

impl Mechanism {
    /// Build from the plant configuration (the model, the build, the load schedule, the
    /// rotor inertia and the initial state).
    pub fn new(cfg: &PlantConfig) -> Result<Mechanism, MechanismError> {
        let base = cfg.model;
        let mut loads = vec![(0.0, build(base, "model")?)];
        let mut steps = cfg.load_schedule.clone();
        steps.sort_by(|a, b| a.at_s.total_cmp(&b.at_s));
        for (i, s) in steps.iter().enumerate() {
            let mut p = base;
            let mut load = p.load.unwrap_or_default();
            load.mass_kg = s.mass_kg;
            p.load = Some(load);
            loads.push((s.at_s, build(p, &format!("load_schedule[{i}]"))?));
        }
        let mut broken = base;
        broken.masses_kg[3] = NEGLIGIBLE_MASS_KG;
        broken.masses_kg[4] = NEGLIGIBLE_MASS_KG;
        broken.load = None;
        let four_bar = build(broken, "broken strut")?;
        let b: &BuildConfig = &cfg.build;
        let g = base.geometry;
        let m4 = base.masses_kg[3];
        let s4 = b.inertia_scale[3];
        let plate = Plate {
            mass_kg: m4,
            half_width_m: 0.5 * g.l4_m,
            i_kg_m2: [
                s4 * m4 * g.l4_m * g.l4_m / 12.0,
                s4 * m4 * g.l2_m * g.l2_m / 12.0,
                s4 * m4 * (g.l2_m * g.l2_m + g.l4_m * g.l4_m) / 12.0,
            ],
            two_inv_l2: 2.0 / g.l2_m,
        };
        let mut joints = b.friction.all();
        joints[0].coulomb_nm += base.friction.coulomb_nm;
        joints[0].static_nm += base.friction.coulomb_nm;
        joints[0].viscous_nm_per_rad_s += base.friction.viscous_nm_per_rad_s;
        let j_r = cfg.motor.rotor_inertia_kg_m2;
        let k = b.coupling.stiffness_nm_per_rad;
        // A compliant shaft needs a rotor to twist against; without one it is rigid.
        let rigid = k <= 0.0 || j_r <= 0.0;
        let damping = 2.0 * b.coupling.damping_ratio * (k * j_r).sqrt();
        let mut s = [0.0; N];
        s[Q] = cfg.sim.q0_rad;
        s[QD] = cfg.sim.qd0_rad_s;
        s[TH] = cfg.sim.q0_rad;
        s[OM] = cfg.sim.qd0_rad_s;
        Ok(Mechanism {
            loads,
            active_load: 0,
            four_bar,
            plate,
            inertia_scale: b.inertia_scale,
            joints,
            torque: b.torque,
            encoder: b.encoder,
            rotor_inertia_kg_m2: j_r,
            stiffness_nm_per_rad: k,
            damping_nm_per_rad_s: damping,
            rigid,
            gravity_m_s2: base.gravity_m_s2,
            strut_broken: false,
            jam_friction_nm: 0.0,
            current_nm: 0.0,
            s,
            qdd_rad_s2: 0.0,
            tau_em_nm: 0.0,
            stuck: false,
        })
    }

    /// The intact model in force now (load step). Once the strut is broken the crank's
    /// dynamics are the 2-DOF system of the module docs, which no [`Model`] describes;
    /// this then returns the four-bar's model (links 1-3).
    pub fn model(&self) -> &Model {
        if self.strut_broken {
            &self.four_bar
        } else {
            &self.loads[self.active_load].1
        }
    }

    /// Select the load step in force at plant time `t_s`.
    pub fn set_time(&mut self, t_s: f64) {
        let mut i = 0;
        for (k, (at, _)) in self.loads.iter().enumerate() {
            if *at <= t_s {
                i = k;
            }
        }
        self.active_load = i;
    }

    /// Break the strut (irreversible): the platform starts to swing about R5 from its
    /// present angle and hinge speed.
    pub fn break_strut(&mut self) {
        if self.strut_broken {
            return;
        }
        let q = self.s[Q];
        let model = &self.loads[self.active_load].1;
        if let (Ok(pose), Ok(t)) = (model.pose(q), model.terms(q)) {
            let u = self.hinge_axis(&t);
            // ω_platform = α' x − β' u, so β' = −c_platform · u.
            let beta1 = -dot(t.bodies[3].c, u);
            self.s[BETA] = pose.beta_rad;
            self.s[BETAD] = beta1 * self.s[QD];
        }
        self.strut_broken = true;
    }

    /// True once the strut is broken.
    pub fn strut_broken(&self) -> bool {
        self.strut_broken
    }

    /// Set the extra (jam) Coulomb friction at R1, N·m.
    pub fn set_jam_friction_nm(&mut self, c_nm: f64) {
        self.jam_friction_nm = c_nm.max(0.0);
    }

    /// Extra jam friction in force, N·m.
    pub fn jam_friction_nm(&self) -> f64 {
        self.jam_friction_nm
    }

    /// Crank angle, rad.
    pub fn q_rad(&self) -> f64 {
        self.s[Q]
    }
    /// Crank speed, rad/s.
    pub fn qd_rad_s(&self) -> f64 {
        self.s[QD]
    }
    /// Crank acceleration at the end of the last substep, rad/s².
    pub fn qdd_rad_s2(&self) -> f64 {
        self.qdd_rad_s2
    }
    /// Rotor angle, rad (equals the crank's with a rigid shaft).
    pub fn rotor_rad(&self) -> f64 {
        if self.rigid {
            self.s[Q]
        } else {
            self.s[TH]
        }
    }
    /// Rotor speed, rad/s.
    pub fn rotor_rad_s(&self) -> f64 {
        if self.rigid {
            self.s[QD]
        } else {
            self.s[OM]
        }
    }
    /// The angle the encoder reads: the rotor's, with the mounting eccentricity, rad.
    pub fn encoder_angle_rad(&self) -> f64 {
        let th = self.rotor_rad();
        th + self.encoder.eccentricity_rad * (th + self.encoder.eccentricity_phase_rad).sin()
    }
    /// Platform angle about the hinge while the strut is broken, rad (0 while intact).
    pub fn hinge_rad(&self) -> f64 {
        self.s[BETA]
    }
    /// Torque the motor puts on the rotor (after the current loop, the torque-constant
    /// error, ripple and cogging), at the end of the last substep, N·m.
    pub fn delivered_torque_nm(&self) -> f64 {
        self.tau_em_nm
    }
    /// Work done by the motor on the rotor since start, J (integrated with RK4).
    pub fn motor_work_j(&self) -> f64 {
        self.s[WM]
    }
    /// Energy dissipated by friction and coupling damping since start, J.
    pub fn dissipated_j(&self) -> f64 {
        self.s[WD]
    }
    /// True while static friction holds the crank.
    pub fn is_stuck(&self) -> bool {
        self.stuck
    }

    /// The friction the drive has to overcome, reflected to R1 and averaged over a
    /// crank turn (uniform in the crank angle) of the intact mechanism at load step 0:
    /// `(viscous N·m·s/rad, Coulomb N·m)`. This is what a fit of a constant
    /// `b q̇ + c sign(q̇)` at the crank should find (in delivered torque; in commanded
    /// torque divide by `build.torque.kt_ratio`).
    pub fn equivalent_crank_friction(&self) -> Result<(f64, f64), MechanismError> {
        const SAMPLES: usize = 720;
        let model = &self.loads[0].1;
        let (mut b, mut c) = (0.0, 0.0);
        for i in 0..SAMPLES {
            let q = i as f64 * core::f64::consts::TAU / SAMPLES as f64;
            let t = model.terms(q).map_err(model_err("terms"))?;
            // At running speed the Stribeck term has died out: Coulomb only.
            let f = self.crank_friction_intact(&t, 1e9);
            b += f.viscous_nm_per_rad_s;
            c += f.dry_nm;
        }
        Ok((b / SAMPLES as f64, c / SAMPLES as f64))
    }

    /// Total energy: kinetic of links, rotor and (broken) swinging platform, gravity,
    /// and the coupling spring, J.
    pub fn energy_j(&self) -> Result<f64, MechanismError> {
        let s = &self.s;
        let (q, qd) = (s[Q], s[QD]);
        let mut e = if self.strut_broken {
            let t = self.four_bar.terms(q).map_err(model_err("energy"))?;
            let v4 = self
                .four_bar
                .energy(q, 0.0)
                .map_err(model_err("energy"))?
                .potential_j;
            let pm = self.plate_terms(&t, s[BETA]);
            let w = s[BETAD];
            0.5 * (pm.m11 * qd * qd + 2.0 * pm.m12 * qd * w + pm.m22 * w * w) + v4 + pm.v_j
        } else {
            let model = &self.loads[self.active_load].1;
            let t = model.terms(q).map_err(model_err("energy"))?;
            let (h, _) = self.h_p_scaled(&t, 5);
            0.5 * h * qd * qd
                + model
                    .energy(q, 0.0)
                    .map_err(model_err("energy"))?
                    .potential_j
        };
        if self.rigid {
            e += 0.5 * self.rotor_inertia_kg_m2 * qd * qd;
        } else {
            let tw = s[TH] - q;
            e += 0.5 * self.rotor_inertia_kg_m2 * s[OM] * s[OM]
                + 0.5 * self.stiffness_nm_per_rad * tw * tw;
        }
        Ok(e)
    }

    /// `H` and `P` with the build's inertia scales, over the first `n` bodies (5: all;
    /// 3: the four-bar).
    #[inline]
    fn h_p_scaled(&self, t: &Terms, n: usize) -> (f64, f64) {
        // Links 1-3 have the same masses in every variant; 4-5 only count intact.
        let masses = &self.loads[self.active_load].1.params().masses_kg;
        let (mut h, mut p) = (t.h_kg_m2, t.p_kg_m2);
        for ((b, s), m) in t.bodies.iter().zip(&self.inertia_scale).zip(masses).take(n) {
            let ds = s - 1.0;
            h += ds * m * (b.k_m2 - dot(b.dr_m_per_rad, b.dr_m_per_rad));
            p += ds * m * (b.p_m2 - dot(b.dr_m_per_rad, b.d2r_m_per_rad2));
        }
        (h, p)
    }

    /// Unit hinge direction u = (R3 − R2)/l2 from the crank's and the coupler's COMs.
    #[inline]
    fn hinge_axis(&self, t: &Terms) -> [f64; 3] {
        let r2 = t.bodies[0].com_m.map(|x| 2.0 * x);
        let mid = t.bodies[1].com_m;
        sub(mid, r2).map(|x| x * self.plate.two_inv_l2)
    }

    /// Friction reflected to the crank, intact mechanism, at crank speed `|qd|`.
    #[inline]
    fn crank_friction_intact(&self, t: &Terms, qd_abs: f64) -> CrankFriction {
        let c = t.bodies.map(|b| b.c);
        let rates = [
            norm(c[0]),
            norm(sub(c[1], c[0])),
            norm(sub(c[1], c[2])),
            norm(c[2]),
            norm(sub(c[3], c[1])),
            norm(sub(c[4], c[3])),
            norm(c[4]),
        ];
        self.crank_friction(&rates, qd_abs)
    }

    #[inline]
    fn crank_friction(&self, rates: &[f64], qd_abs: f64) -> CrankFriction {
        let mut f = CrankFriction {
            viscous_nm_per_rad_s: 0.0,
            dry_nm: self.jam_friction_nm,
            static_nm: self.jam_friction_nm,
        };
        for (a, j) in rates.iter().zip(&self.joints) {
            f.viscous_nm_per_rad_s += a * a * j.viscous_nm_per_rad_s;
            f.dry_nm += a * j.dry_nm(a * qd_abs);
            f.static_nm += a * j.static_nm;
        }
        f
    }

    /// Mass matrix, its partial derivatives and the gravity terms of the swinging
    /// platform plus the four-bar (module docs), at (q, β).
    #[inline]
    fn plate_terms(&self, t: &Terms, beta: f64) -> PlateTerms {
        let pl = &self.plate;
        let (h4, p4) = self.h_p_scaled(t, 3);
        let cpl = &t.bodies[1];
        let u = self.hinge_axis(t);
        let n = [0.0, -u[2], u[1]];
        let x = [1.0, 0.0, 0.0];
        let (a1, a2) = (cpl.c[0], cpl.dc_dq[0]);
        let (sb, cb) = beta.sin_cos();
        let hw = pl.half_width_m;
        let m = pl.mass_kg;
        let [iu, i2, i3] = pl.i_kg_m2;
        let e2 = lin(cb, x, sb, n);
        let e2b = lin(-sb, x, cb, n);
        let a = lin(1.0, cpl.dr_m_per_rad, -hw * sb * a1, u);
        let a_q = sub(
            cpl.d2r_m_per_rad2,
            lin(hw * sb * a2, u, hw * sb * a1 * a1, n),
        );
        let a_b = u.map(|v| -hw * cb * a1 * v);
        let b = e2b.map(|v| hw * v);
        let b_q = u.map(|v| -hw * cb * a1 * v);
        let b_b = e2.map(|v| -hw * v);
        let rot = i2 * cb * cb + i3 * sb * sb;
        let r = a1 * a1 * rot;
        let r_q = 2.0 * a1 * a2 * rot;
        let r_b = a1 * a1 * 2.0 * sb * cb * (i3 - i2);
        let g = self.gravity_m_s2;
        let mid_z = cpl.com_m[2];
        PlateTerms {
            m11: h4 + m * dot(a, a) + r,
            m12: m * dot(a, b),
            m22: m * hw * hw + iu,
            m11_q: 2.0 * p4 + 2.0 * m * dot(a, a_q) + r_q,
            m11_b: 2.0 * m * dot(a, a_b) + r_b,
            m12_q: m * (dot(a_q, b) + dot(a, b_q)),
            m12_b: m * (dot(a_b, b) + dot(a, b_b)),
            v_q: t.g_nm + m * g * a[2],
            v_b: m * g * b[2],
            v_j: m * g * (mid_z + hw * e2[2]),
        }
    }

    /// The equations of motion at state `s` with the current-loop output `i_nm`;
    /// `held`: the crank is stuck (q̈ = 0).
    #[inline]
    fn eval(&self, s: &State, i_nm: f64, held: bool) -> Result<Eval, MechanismError> {
        let q = s[Q];
        let qd = if held { 0.0 } else { s[QD] };
        let (th, om) = if self.rigid { (q, qd) } else { (s[TH], s[OM]) };
        let tb = &self.torque;
        let e_ang = tb.pole_pairs as f64 * th;
        let tau_em =
            tb.kt_ratio * i_nm * (1.0 + tb.ripple * (6.0 * e_ang + tb.ripple_phase_rad).sin())
                + tb.cogging_nm * (tb.cogging_harmonic as f64 * e_ang + tb.cogging_phase_rad).sin();
        let mut d = [0.0; N];
        let (tau_in, extra_inertia) = if self.rigid {
            (tau_em, self.rotor_inertia_kg_m2)
        } else {
            let tau_c =
                self.stiffness_nm_per_rad * (th - q) + self.damping_nm_per_rad_s * (om - qd);
            d[TH] = om;
            d[OM] = (tau_em - tau_c) / self.rotor_inertia_kg_m2;
            let slip = om - qd;
            d[WD] += self.damping_nm_per_rad_s * slip * slip;
            (tau_c, 0.0)
        };
        d[WM] = tau_em * om;
        // Crank row (m11 q̈ + m12 β̈ = f1) and, broken, the hinge row (m12 q̈ + m22 β̈ = f2).
        let (m11, m12, m22, mut f1, f2, fr) = if self.strut_broken {
            let t = self.four_bar.terms(q).map_err(model_err("terms"))?;
            let pm = self.plate_terms(&t, s[BETA]);
            let w = s[BETAD];
            let c1 = 0.5 * pm.m11_q * qd * qd + pm.m11_b * qd * w + pm.m12_b * w * w;
            let c2 = (pm.m12_q - 0.5 * pm.m11_b) * qd * qd;
            let c = t.bodies.map(|b| b.c);
            let rates = [
                norm(c[0]),
                norm(sub(c[1], c[0])),
                norm(sub(c[1], c[2])),
                norm(c[2]),
            ];
            let fr = self.crank_friction(&rates, qd.abs());
            let r5 = &self.joints[4];
            let f5 = r5.viscous_nm_per_rad_s * w
                + r5.dry_nm(w.abs()) * (w / HINGE_SMOOTHING_RAD_S).tanh();
            d[WD] += f5 * w;
            d[BETA] = w;
            (
                pm.m11 + extra_inertia,
                pm.m12,
                pm.m22,
                tau_in - c1 - pm.v_q - fr.viscous_nm_per_rad_s * qd,
                -c2 - pm.v_b - f5,
                fr,
            )
        } else {
            let model = &self.loads[self.active_load].1;
            let t = model.terms(q).map_err(model_err("terms"))?;
            let (h, p) = self.h_p_scaled(&t, 5);
            let fr = self.crank_friction_intact(&t, qd.abs());
            (
                h + extra_inertia,
                0.0,
                1.0,
                tau_in - p * qd * qd - t.g_nm - fr.viscous_nm_per_rad_s * qd,
                0.0,
                fr,
            )
        };
        // Net torque on a crank held at rest: what static friction must supply.
        let hold = f1 - m12 * f2 / m22;
        let crank_free = if qd != 0.0 {
            f1 -= fr.dry_nm.copysign(qd);
            true
        } else if held || hold.abs() <= fr.static_nm {
            false
        } else {
            f1 -= fr.static_nm.copysign(hold);
            true
        };
        let (qdd, bdd) = if crank_free {
            let det = m11 * m22 - m12 * m12;
            ((f1 * m22 - m12 * f2) / det, (m11 * f2 - m12 * f1) / det)
        } else {
            (0.0, f2 / m22)
        };
        d[Q] = qd;
        d[QD] = qdd;
        if self.strut_broken {
            d[BETAD] = bdd;
        }
        d[WD] += fr.viscous_nm_per_rad_s * qd * qd + fr.dry_nm * qd.abs();
        Ok(Eval {
            d,
            hold_nm: hold,
            static_nm: fr.static_nm,
            tau_em_nm: tau_em,
        })
    }

    /// Advance by `dt_s` under the drive's torque command `tau_nm` (one RK4 substep).
    ///
    /// The command is held over the substep, so the current loop's output is known in
    /// closed form, `i(t) = τ + (i₀ − τ) e^{−t/T_c}`; each RK4 stage takes it at its own
    /// time (0, h/2, h/2, h). Holding one value over the substep instead made the whole
    /// integration first order in the substep (tests/substep_accuracy.rs).
    pub fn step(&mut self, tau_nm: f64, dt_s: f64) -> Result<(), MechanismError> {
        let bw = self.torque.current_bandwidth_hz;
        let i0 = self.current_nm;
        let current_at = |t_s: f64| -> f64 {
            if bw > 0.0 {
                tau_nm + (i0 - tau_nm) * (-t_s * core::f64::consts::TAU * bw).exp()
            } else {
                tau_nm
            }
        };
        let i_start = current_at(0.0);
        let i_mid = current_at(0.5 * dt_s);
        let i_end = current_at(dt_s);
        let s0 = self.s;
        if self.stuck {
            let e = self.eval(&s0, i_start, true)?;
            if e.hold_nm.abs() > e.static_nm {
                self.stuck = false;
            }
        }
        let held = self.stuck;
        let h = dt_s;
        let add = |s: &State, k: &State, f: f64| -> State {
            let mut o = *s;
            for (o, k) in o.iter_mut().zip(k) {
                *o += f * k;
            }
            o
        };
        let k1 = self.eval(&s0, i_start, held)?.d;
        let k2 = self.eval(&add(&s0, &k1, 0.5 * h), i_mid, held)?.d;
        let k3 = self.eval(&add(&s0, &k2, 0.5 * h), i_mid, held)?.d;
        let k4 = self.eval(&add(&s0, &k3, h), i_end, held)?.d;
        self.current_nm = i_end;
        let i = i_end;
        let mut s1 = s0;
        for j in 0..N {
            s1[j] += h / 6.0 * (k1[j] + 2.0 * k2[j] + 2.0 * k3[j] + k4[j]);
        }
        if held {
            s1[Q] = s0[Q];
            s1[QD] = 0.0;
        }
        if !s1.iter().all(|v| v.is_finite()) {
            return Err(MechanismError::NonFinite {
                q_rad: s1[Q],
                qd_rad_s: s1[QD],
            });
        }
        // Stick: the speed crossed (or reached) zero and static friction can hold it.
        let (v0, v1) = (s0[QD], s1[QD]);
        if !held && v0 != 0.0 && (v1 == 0.0 || v1.signum() != v0.signum()) {
            let e = self.eval(&s1, i, true)?;
            if e.static_nm > 0.0 && e.hold_nm.abs() <= e.static_nm {
                s1[QD] = 0.0;
                self.stuck = true;
            }
        }
        self.s = s1;
        let e = self.eval(&self.s, i, self.stuck)?;
        self.qdd_rad_s2 = e.d[QD];
        self.tau_em_nm = e.tau_em_nm;
        Ok(())
    }
}

/// [`Mechanism::plate_terms`]'s result.
#[derive(Debug, Clone, Copy)]
struct PlateTerms {
    m11: f64,
    m12: f64,
    m22: f64,
    m11_q: f64,
    m11_b: f64,
    m12_q: f64,
    m12_b: f64,
    v_q: f64,
    v_b: f64,
    /// Potential energy of the platform alone, J.
    v_j: f64,
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frictionless_cfg() -> PlantConfig {
        let mut cfg = PlantConfig::drawing();
        cfg.motor.rotor_inertia_kg_m2 = 0.0;
        cfg.sim.q0_rad = 1.2;
        cfg.sim.qd0_rad_s = 1.0;
        cfg
    }

    #[test]
    fn drive_case_of_the_paper_reaches_140_to_146_degrees() {
        // Reference prototype: 0.05 N*m from q0 = 1.2 rad, qd0 = 1 rad/s, 0.15 s.
        let mut m = Mechanism::new(&frictionless_cfg()).unwrap();
        for _ in 0..1500 {
            m.step(0.05, 1e-4).unwrap();
        }
        let deg = m.q_rad().to_degrees();
        assert!((138.0..=148.0).contains(&deg), "{deg} deg");
    }

    #[test]
    fn rotor_inertia_slows_the_start() {
        let mut a = Mechanism::new(&frictionless_cfg()).unwrap();
        let mut cfg = frictionless_cfg();
        cfg.motor.rotor_inertia_kg_m2 = 1e-3;
        let mut b = Mechanism::new(&cfg).unwrap();
        for _ in 0..500 {
            a.step(0.05, 1e-4).unwrap();
            b.step(0.05, 1e-4).unwrap();
        }
        assert!(
            b.qd_rad_s() < a.qd_rad_s(),
            "{} vs {}",
            b.qd_rad_s(),
            a.qd_rad_s()
        );
    }

    #[test]
    fn jam_friction_stalls_the_crank_and_holds_it() {
        let mut m = Mechanism::new(&frictionless_cfg()).unwrap();
        for _ in 0..500 {
            m.step(0.05, 1e-4).unwrap();
        }
        // A Coulomb level far above the drive and gravity torques.
        m.set_jam_friction_nm(5.0);
        for _ in 0..2000 {
            m.step(0.05, 1e-4).unwrap();
        }
        assert!(m.is_stuck());
        assert_eq!(m.qd_rad_s(), 0.0);
        let q = m.q_rad();
        for _ in 0..1000 {
            m.step(0.05, 1e-4).unwrap();
        }
        assert_eq!(m.q_rad(), q);
        // Released, it breaks away again.
        m.set_jam_friction_nm(0.0);
        for _ in 0..100 {
            m.step(0.05, 1e-4).unwrap();
        }
        assert!(!m.is_stuck());
        assert!(m.q_rad() != q);
    }

    #[test]
    fn load_schedule_switches_the_model_in_force() {
        let mut cfg = frictionless_cfg();
        cfg.load_schedule = vec![
            crate::config::LoadStep {
                at_s: 1.0,
                mass_kg: 0.5,
            },
            crate::config::LoadStep {
                at_s: 2.0,
                mass_kg: 0.0,
            },
        ];
        let mut m = Mechanism::new(&cfg).unwrap();
        let h = |m: &Mechanism| m.model().terms(1.2).unwrap().h_kg_m2;
        let h0 = h(&m);
        m.set_time(1.5);
        assert_eq!(m.model().params().load.unwrap().mass_kg, 0.5);
        assert!(h(&m) > h0 * 1.1, "{} vs {h0}", h(&m));
        m.set_time(2.5);
        assert!((h(&m) - h0).abs() < 1e-12);
        m.set_time(0.5);
        assert_eq!(h(&m), h0);
    }

    #[test]
    fn broken_strut_leaves_the_four_bar_model() {
        let mut m = Mechanism::new(&frictionless_cfg()).unwrap();
        let h_intact = m.model().terms(1.2).unwrap().h_kg_m2;
        m.break_strut();
        let p = m.model().params();
        assert_eq!(p.masses_kg[3], NEGLIGIBLE_MASS_KG);
        assert_eq!(p.masses_kg[4], NEGLIGIBLE_MASS_KG);
        let h_broken = m.model().terms(1.2).unwrap().h_kg_m2;
        eprintln!("H(1.2 rad): intact {h_intact:.3e}, broken strut {h_broken:.3e} kg*m^2");
        assert!(h_broken < h_intact);
    }

    /// The swinging platform's mass matrix, checked against the model's own platform
    /// coefficients: on the intact motion (β = β(q), β̇ = β'(q) q̇) its kinetic energy
    /// `½ vᵀ M v` minus the four-bar's must equal the model's platform share
    /// `½ m4 (|dr/dq|² + s4 c·(J/m)c) q̇²`, and its potential the model's `m4 g z`.
    /// A sign or a factor wrong in `A`, `B` or the rotational part fails this.
    #[test]
    fn swinging_platform_terms_agree_with_the_model_on_the_intact_motion() {
        let mut cfg = PlantConfig::default();
        cfg.build.inertia_scale = [1.1, 0.9, 1.2, 1.3, 0.8];
        let m = Mechanism::new(&cfg).unwrap();
        let intact = &m.loads[0].1;
        let m4 = cfg.model.masses_kg[3];
        for i in 0..36 {
            let q = 0.1 + i as f64 * 0.17;
            let t = intact.terms(q).unwrap();
            let beta = intact.pose(q).unwrap().beta_rad;
            let u = m.hinge_axis(&t);
            let beta1 = -dot(t.bodies[3].c, u);
            let t4 = m.four_bar.terms(q).unwrap();
            let pt = m.plate_terms(&t4, beta);
            let (h4, _) = m.h_p_scaled(&t4, 3);
            let plate_k = pt.m11 - h4 + 2.0 * pt.m12 * beta1 + pt.m22 * beta1 * beta1;
            let b = &t.bodies[3];
            let trans = dot(b.dr_m_per_rad, b.dr_m_per_rad);
            let want = m4 * (trans + 1.3 * (b.k_m2 - trans));
            assert!(
                (plate_k - want).abs() < 1e-9 * want.abs().max(1e-6),
                "q = {q}: {plate_k} vs {want}"
            );
            let v_want = m4 * cfg.model.gravity_m_s2 * b.com_m[2];
            assert!(
                (pt.v_j - v_want).abs() < 1e-12,
                "q = {q}: {} vs {v_want}",
                pt.v_j
            );
        }
    }

    /// The current loop is a first-order lag: after one time constant `1/(2π f)` of a
    /// step, the delivered torque has covered 1 − 1/e of it (ideal motor otherwise).
    #[test]
    fn current_loop_lags_by_one_time_constant() {
        let mut cfg = frictionless_cfg();
        cfg.build.torque.current_bandwidth_hz = 1000.0;
        let mut m = Mechanism::new(&cfg).unwrap();
        let tc = 1.0 / (core::f64::consts::TAU * 1000.0);
        let n = 100;
        for _ in 0..n {
            m.step(0.1, tc / n as f64).unwrap();
        }
        let frac = m.delivered_torque_nm() / 0.1;
        assert!((frac - (1.0 - (-1.0f64).exp())).abs() < 0.01, "{frac}");
    }

    /// Torque-constant error, ripple and cogging: with the crank held still by a jam,
    /// the delivered torque is `kt (1 + r sin(6 p θ + φ)) τ + a sin(n p θ + φc)`.
    #[test]
    fn delivered_torque_has_the_constant_error_ripple_and_cogging() {
        let mut cfg = frictionless_cfg();
        cfg.build.torque = TorqueBuild {
            current_bandwidth_hz: 0.0,
            ..TorqueBuild::default()
        };
        let tb = cfg.build.torque;
        let mut m = Mechanism::new(&cfg).unwrap();
        m.step(0.2, 1e-6).unwrap();
        let th = m.rotor_rad();
        let e = tb.pole_pairs as f64 * th;
        let want = tb.kt_ratio * 0.2 * (1.0 + tb.ripple * (6.0 * e + tb.ripple_phase_rad).sin())
            + tb.cogging_nm * (tb.cogging_harmonic as f64 * e + tb.cogging_phase_rad).sin();
        assert!((m.delivered_torque_nm() - want).abs() < 1e-12);
        assert!(
            (m.delivered_torque_nm() - 0.2).abs() > 1e-3,
            "differs from the command"
        );
    }
}
