//! Mass optimization of the paper's section 5: maximize f_p (Eq. 19) over the link
//! masses (Eq. 16) within the bounds of Table 1, subject to the total-mass constraint
//! Eq. (17) `m1 + ... + m5 >= m_min`; by differential evolution (as the paper), and
//! exactly, by vertex enumeration, to check it.
//!
//! Masses are in grams here (the paper's unit and the optimizer's natural scale); f_p is
//! scale-invariant in the masses, so no conversion error can creep in.
//!
//! # Differential evolution
//!
//! DE/rand/1/bin (Storn and Price 1997): for each target `x_i`, a mutant
//! `v = x_r1 + F (x_r2 - x_r3)` with distinct random `r1, r2, r3 != i`, a binomial
//! crossover with rate CR (one coordinate always from `v`), then one-to-one selection.
//! F and CR are dithered: drawn once per generation, uniformly from
//! [`DeConfig::f_range`] and [`DeConfig::cr_range`] (the paper's Table 2: 0..1 and
//! 0.8..1).
//!
//! Bounds (Table 1) are kept by repair: a coordinate that leaves the box is replaced by a
//! random point between the violated bound and the target's coordinate (so it stays
//! inside and the search can still approach the bound). The total-mass constraint
//! Eq. (17) is handled by Deb's feasibility rules in the selection: a feasible point
//! beats an infeasible one; two infeasible points compare by the violation
//! `m_min - sum`; two feasible points by f_p. No penalty weight to tune.
//!
//! The run is deterministic under [`DeConfig::seed`] ([`SplitMix64`], no external RNG).

use crate::efficiency::{EfficiencyTable, DEFAULT_SAMPLES};
use crate::model::{Model, ModelError};
use crate::params::{ConfigError, Params};

/// Table 1 of the paper: bounds of m1..m5, grams.
pub const TABLE1_BOUNDS_G: [(f64, f64); 5] = [
    (7.0, 25.0),
    (44.0, 176.0),
    (33.0, 124.0),
    (21.0, 122.0),
    (22.0, 66.0),
];

/// Default m_min of Eq. (17), grams: the paper's optimized total (it does not state its
/// m_min; its Table 3 "after" masses sum to 236 g).
pub const DEFAULT_M_MIN_G: f64 = 236.0;

/// SplitMix64 (Steele, Lea, Flood 2014): a tiny, fast, well-mixed 64-bit generator.
/// Plenty for DE's sampling; not for cryptography.
#[derive(Debug, Clone)]
pub struct SplitMix64 {
    state: u64,
}

impl SplitMix64 {
    /// A generator from a seed (every seed, including 0, is fine).
    pub fn new(seed: u64) -> SplitMix64 {
        SplitMix64 { state: seed }
    }

    /// Next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1), 53 bits.
    pub fn next_f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Uniform in [lo, hi).
    pub fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.next_f64()
    }

    /// Uniform integer in 0..n (n > 0), by rejection-free multiply-shift (bias < 2^-32
    /// for the small n used here).
    pub fn below(&mut self, n: usize) -> usize {
        (((self.next_u64() >> 32) * n as u64) >> 32) as usize
    }
}

/// Settings of the differential evolution (defaults: the paper's Table 2 and Table 1).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DeConfig {
    /// Population size (>= 4). Paper: 30.
    pub pop: usize,
    /// Generations. Paper: 200.
    pub iters: usize,
    /// Range of the scaling factor F, drawn per generation. Paper: 0..1.
    pub f_range: (f64, f64),
    /// Range of the crossover rate CR, drawn per generation. Paper: 0.8..1.
    pub cr_range: (f64, f64),
    /// Seed of the generator.
    pub seed: u64,
    /// m_min of Eq. (17), grams.
    pub m_min_g: f64,
    /// Bounds of m1..m5, grams (Table 1).
    pub bounds_g: [(f64, f64); 5],
}

impl Default for DeConfig {
    fn default() -> Self {
        DeConfig {
            pop: 30,
            iters: 200,
            f_range: (0.0, 1.0),
            cr_range: (0.8, 1.0),
            seed: 1,
            m_min_g: DEFAULT_M_MIN_G,
            bounds_g: TABLE1_BOUNDS_G,
        }
    }
}

fn out_of_range(field: String, value: f64, expected: &'static str) -> ConfigError {
    ConfigError::OutOfRange {
        field,
        value,
        expected,
    }
}

/// Check bounds and m_min: each bound positive and finite with lo <= hi, m_min finite,
/// and the constraint satisfiable (sum of upper bounds >= m_min).
pub fn validate_bounds(bounds_g: &[(f64, f64); 5], m_min_g: f64) -> Result<(), ConfigError> {
    for (i, &(lo, hi)) in bounds_g.iter().enumerate() {
        for (which, v) in [("0", lo), ("1", hi)] {
            if !v.is_finite() {
                return Err(ConfigError::NotFinite {
                    field: format!("bounds_g[{i}].{which}"),
                    value: v,
                });
            }
        }
        if lo <= 0.0 {
            return Err(ConfigError::NotPositive {
                field: format!("bounds_g[{i}].0"),
                value: lo,
            });
        }
        if hi < lo {
            return Err(out_of_range(
                format!("bounds_g[{i}].1"),
                hi,
                "an upper bound not below the lower bound",
            ));
        }
    }
    if !m_min_g.is_finite() {
        return Err(ConfigError::NotFinite {
            field: "m_min_g".into(),
            value: m_min_g,
        });
    }
    let max_total: f64 = bounds_g.iter().map(|b| b.1).sum();
    if m_min_g > max_total {
        return Err(out_of_range(
            "m_min_g".into(),
            m_min_g,
            "at most the sum of the upper mass bounds (else no mass set is feasible)",
        ));
    }
    Ok(())
}

impl DeConfig {
    /// Check every field (names it on error).
    pub fn validate(&self) -> Result<(), ConfigError> {
        if self.pop < 4 {
            return Err(out_of_range(
                "pop".into(),
                self.pop as f64,
                "at least 4 (DE/rand/1 needs three others)",
            ));
        }
        if self.iters == 0 {
            return Err(out_of_range("iters".into(), 0.0, "at least 1 generation"));
        }
        let ranges = [
            ("f_range", self.f_range, 2.0, "0 <= lo <= hi <= 2"),
            ("cr_range", self.cr_range, 1.0, "0 <= lo <= hi <= 1"),
        ];
        for (name, (lo, hi), max, expected) in ranges {
            if !(lo.is_finite() && lo >= 0.0 && lo <= hi) {
                return Err(out_of_range(format!("{name}.0"), lo, expected));
            }
            if !(hi.is_finite() && hi <= max) {
                return Err(out_of_range(format!("{name}.1"), hi, expected));
            }
        }
        validate_bounds(&self.bounds_g, self.m_min_g)
    }
}

/// Outcome of a DE run.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct DeResult {
    /// Best mass set found, grams.
    pub best_masses_g: [f64; 5],
    /// Its f_p.
    pub best_f_p: f64,
    /// Whether the best point satisfies Eq. (17) (always, unless m_min is barely
    /// reachable and the population never got there).
    pub feasible: bool,
    /// Best f_p at the end of each generation (length `iters`), for Fig. 9.
    pub history: Vec<f64>,
    /// Number of f_p evaluations.
    pub evaluations: usize,
}

#[derive(Debug, Clone, Copy)]
struct Member {
    x: [f64; 5],
    f: f64,
    viol: f64,
}

impl Member {
    fn eval(table: &EfficiencyTable, x: [f64; 5], m_min_g: f64) -> Member {
        let sum: f64 = x.iter().sum();
        Member {
            x,
            f: table.f_p_g(&x),
            viol: (m_min_g - sum).max(0.0),
        }
    }

    /// Deb's feasibility rules: is `self` at least as good as `other`?
    fn beats(&self, other: &Member) -> bool {
        match (self.viol == 0.0, other.viol == 0.0) {
            (true, true) => self.f >= other.f,
            (true, false) => true,
            (false, true) => false,
            (false, false) => self.viol <= other.viol,
        }
    }
}

/// Differential evolution on a geometry's [`EfficiencyTable`].
pub fn differential_evolution_table(
    table: &EfficiencyTable,
    cfg: &DeConfig,
) -> Result<DeResult, ModelError> {
    cfg.validate()?;
    let mut rng = SplitMix64::new(cfg.seed);
    let b = &cfg.bounds_g;
    let mut pop: Vec<Member> = (0..cfg.pop)
        .map(|_| {
            let x = core::array::from_fn(|j| rng.uniform(b[j].0, b[j].1));
            Member::eval(table, x, cfg.m_min_g)
        })
        .collect();
    let mut evaluations = cfg.pop;
    let mut next = pop.clone();
    let mut history = Vec::with_capacity(cfg.iters);
    let best_of = |pop: &[Member]| {
        let mut best = pop[0];
        for m in &pop[1..] {
            if m.beats(&best) && !(m.viol == best.viol && m.f == best.f) {
                best = *m;
            }
        }
        best
    };
    for _ in 0..cfg.iters {
        let f = rng.uniform(cfg.f_range.0, cfg.f_range.1);
        let cr = rng.uniform(cfg.cr_range.0, cfg.cr_range.1);
        for i in 0..cfg.pop {
            let n = cfg.pop;
            let r1 = loop {
                let r = rng.below(n);
                if r != i {
                    break r;
                }
            };
            let r2 = loop {
                let r = rng.below(n);
                if r != i && r != r1 {
                    break r;
                }
            };
            let r3 = loop {
                let r = rng.below(n);
                if r != i && r != r1 && r != r2 {
                    break r;
                }
            };
            let target = pop[i].x;
            let jrand = rng.below(5);
            let mut trial = target;
            for j in 0..5 {
                if j == jrand || rng.next_f64() < cr {
                    let mut v = pop[r1].x[j] + f * (pop[r2].x[j] - pop[r3].x[j]);
                    let (lo, hi) = b[j];
                    if v < lo {
                        v = lo + rng.next_f64() * (target[j] - lo);
                    } else if v > hi {
                        v = hi - rng.next_f64() * (hi - target[j]);
                    }
                    trial[j] = v;
                }
            }
            let t = Member::eval(table, trial, cfg.m_min_g);
            evaluations += 1;
            next[i] = if t.beats(&pop[i]) { t } else { pop[i] };
        }
        core::mem::swap(&mut pop, &mut next);
        history.push(best_of(&pop).f);
    }
    let best = best_of(&pop);
    Ok(DeResult {
        best_masses_g: best.x,
        best_f_p: best.f,
        feasible: best.viol == 0.0,
        history,
        evaluations,
    })
}

/// Differential evolution for a parameter set (its geometry, gravity-independent f_p,
/// and load; its own masses are ignored: they are the design variables).
pub fn differential_evolution(params: &Params, cfg: &DeConfig) -> Result<DeResult, ModelError> {
    cfg.validate()?;
    let model = Model::new(*params)?;
    let table = EfficiencyTable::new(&model, DEFAULT_SAMPLES)?;
    differential_evolution_table(&table, cfg)
}

/// The true optimum of the mass problem, by enumerating the candidate vertices.
///
/// # Why a vertex is optimal
///
/// At each crank angle `q_j` write `E_j = m4 k4_j + L_j` (platform and load) and
/// `S_j = sum_{i != 4} m_i k_ij` (the other links; `k_ij >= 0`), so that
/// `zeta_j = E_j / (E_j + S_j)` and `f_p = mean_j zeta_j`.
///
/// 1. *f_p is non-decreasing in m4.* `d zeta_j / d m4 = k4_j S_j / (E_j + S_j)^2 >= 0`.
///    Raising m4 to its upper bound keeps every constraint (the box, and Eq. 17 since the
///    sum grows) and does not lower f_p, so some optimum has `m4 = m4_max`.
/// 2. *For fixed m4, f_p is convex in `m' = (m1, m2, m3, m5)`.* `zeta_j = phi_j(S_j(m'))`
///    with `phi_j(s) = E_j / (E_j + s)`, convex for `s >= 0`
///    (`phi'' = 2 E_j / (E_j + s)^3 >= 0`), composed with the linear `S_j`; a mean of
///    convex functions is convex.
/// 3. A convex function on a compact polytope attains its maximum at a vertex. The
///    polytope is the box of m' cut by `sum m' >= m_min - m4_max`; its vertices are the
///    box corners that satisfy the cut (16 candidates) and the points where the plane
///    `sum m' = m_min - m4_max` crosses a box edge (three coordinates at a bound, the
///    fourth solved from the plane and kept if inside its bounds: 4 x 8 candidates).
///
/// Evaluating f_p at these <= 48 points and keeping the best is therefore exact (up to
/// the rectangle-rule quadrature of f_p, the same for every candidate). The test
/// `exact_optimum_dominates_random_feasible_points` checks steps 1-3 numerically.
///
/// Returns `(masses_g, f_p)`.
pub fn exact_optimum(
    params: &Params,
    bounds_g: &[(f64, f64); 5],
    m_min_g: f64,
) -> Result<([f64; 5], f64), ModelError> {
    validate_bounds(bounds_g, m_min_g)?;
    let model = Model::new(*params)?;
    let table = EfficiencyTable::new(&model, DEFAULT_SAMPLES)?;
    exact_optimum_table(&table, bounds_g, m_min_g)
}

/// [`exact_optimum`] on a prepared table.
pub fn exact_optimum_table(
    table: &EfficiencyTable,
    bounds_g: &[(f64, f64); 5],
    m_min_g: f64,
) -> Result<([f64; 5], f64), ModelError> {
    validate_bounds(bounds_g, m_min_g)?;
    const OTHERS: [usize; 4] = [0, 1, 2, 4];
    let m4 = bounds_g[3].1;
    let need = m_min_g - m4; // required sum of the other four
    let mut best: Option<([f64; 5], f64)> = None;
    let mut consider = |x: [f64; 5]| {
        let f = table.f_p_g(&x);
        if best.is_none_or(|(_, bf)| f > bf) {
            best = Some((x, f));
        }
    };
    // Box corners of m' that satisfy the cut.
    for mask in 0u32..16 {
        let mut x = [0.0; 5];
        x[3] = m4;
        for (bit, &i) in OTHERS.iter().enumerate() {
            x[i] = if mask >> bit & 1 == 1 {
                bounds_g[i].1
            } else {
                bounds_g[i].0
            };
        }
        let s: f64 = OTHERS.iter().map(|&i| x[i]).sum();
        if s >= need {
            consider(x);
        }
    }
    // The cut plane crossing a box edge: coordinate `free` solved from the plane.
    for &free in &OTHERS {
        let rest: Vec<usize> = OTHERS.iter().copied().filter(|&i| i != free).collect();
        for mask in 0u32..8 {
            let mut x = [0.0; 5];
            x[3] = m4;
            let mut s = 0.0;
            for (bit, &i) in rest.iter().enumerate() {
                x[i] = if mask >> bit & 1 == 1 {
                    bounds_g[i].1
                } else {
                    bounds_g[i].0
                };
                s += x[i];
            }
            let v = need - s;
            let (lo, hi) = bounds_g[free];
            if v >= lo && v <= hi {
                x[free] = v;
                consider(x);
            }
        }
    }
    // validate_bounds guarantees the all-upper corner is feasible, so best is set.
    best.ok_or(ModelError::InvalidArgument {
        what: "m_min_g",
        value: m_min_g,
        expected: "a reachable total mass",
    })
}
