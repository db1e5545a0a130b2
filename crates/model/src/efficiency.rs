//! Energy transfer efficiency, paper Eqs. (18)-(19).
//!
//! `zeta_p(q) = E_p / T`: the platform's share of the mechanism's kinetic energy at crank
//! angle `q`. Both energies are proportional to `qd^2`, so zeta_p depends on `q` only, and
//! `f_p`, its mean over one crank turn (Eq. 19 with the crank angle as the integration
//! variable `w`), is a property of the geometry and masses alone.
//!
//! A material load (if configured) moves with the platform and is counted in `E_p` and
//! in `T` alike.
//!
//! # Fast form for the optimizer
//!
//! With inertias proportional to masses (slender rods, thin plate), each body's kinetic
//! energy is `m_i k_i(q) qd^2 / 2` with `k_i(q) = |dr_i/dq|^2 + c_i . (J_i/m_i) c_i`
//! independent of the masses. So
//!
//! `zeta_p(q; m) = (m4 k4(q) + L(q)) / (sum_i m_i k_i(q) + L(q))`
//!
//! (`L` the load's term), a ratio of forms linear in the masses. [`EfficiencyTable`]
//! computes `k_i` at the sample angles once; each mass set then costs one dot product per
//! sample angle.
//!
//! The mean over one turn uses `N` equally spaced angles (the rectangle rule, which for a
//! smooth periodic integrand converges faster than any power of `1/N`); `N =`
//! [`DEFAULT_SAMPLES`] gives f_p to about 1e-12.

use crate::model::{body, Model, ModelError};
use crate::params::{ConfigError, Params};

/// Crank angles per turn for f_p (every 0.5 deg).
pub const DEFAULT_SAMPLES: usize = 720;

/// zeta_p = E_p / T at crank angle `q_rad` (Eq. 18), dimensionless in [0, 1].
pub fn zeta_p(model: &Model, q_rad: f64) -> Result<f64, ModelError> {
    let (k, load) = model.unit_kinetic(q_rad)?;
    let p = model.params();
    let ml = p.load.map_or(0.0, |l| l.mass_kg);
    let m = &p.masses_kg;
    let e_p = m[body::PLATFORM] * k[body::PLATFORM] + ml * load;
    let total: f64 = m.iter().zip(&k).map(|(m, k)| m * k).sum::<f64>() + ml * load;
    Ok(e_p / total)
}

/// The global index f_p (Eq. 19) of a parameter set: validates, builds the model (with
/// its full-turn assembly check) and averages zeta_p over [`DEFAULT_SAMPLES`] angles.
pub fn f_p(params: &Params) -> Result<f64, ModelError> {
    let model = Model::new(*params)?;
    f_p_model(&model)
}

/// f_p of an already built model.
pub fn f_p_model(model: &Model) -> Result<f64, ModelError> {
    Ok(EfficiencyTable::new(model, DEFAULT_SAMPLES)?.f_p_kg(&model.params().masses_kg))
}

/// Per-angle unit kinetic-energy coefficients, so f_p of any mass set is a few dot
/// products (see the module docs). Built once per geometry.
#[derive(Debug, Clone)]
pub struct EfficiencyTable {
    /// `k_i(q_j)` for the five bodies, m^2.
    k: Vec<[f64; 5]>,
    /// `m_load k_load(q_j)` (the load's mass is fixed by the parameters), kg*m^2.
    load: Vec<f64>,
}

impl EfficiencyTable {
    /// Tabulate at `samples` equally spaced crank angles over one turn.
    pub fn new(model: &Model, samples: usize) -> Result<EfficiencyTable, ModelError> {
        if samples == 0 {
            return Err(ConfigError::OutOfRange {
                field: "samples".into(),
                value: 0.0,
                expected: "at least one crank angle",
            }
            .into());
        }
        let ml = model.params().load.map_or(0.0, |l| l.mass_kg);
        let mut k = Vec::with_capacity(samples);
        let mut load = Vec::with_capacity(samples);
        for j in 0..samples {
            let q = core::f64::consts::TAU * j as f64 / samples as f64;
            let (kj, lj) = model.unit_kinetic(q)?;
            k.push(kj);
            load.push(ml * lj);
        }
        Ok(EfficiencyTable { k, load })
    }

    /// Number of sample angles.
    pub fn samples(&self) -> usize {
        self.k.len()
    }

    /// f_p for link masses in kg (link 4 is the platform). The masses are expected to be
    /// positive and finite (the optimizer's bounds guarantee it); a zero total energy
    /// cannot occur then.
    pub fn f_p_kg(&self, masses_kg: &[f64; 5]) -> f64 {
        let mut sum = 0.0;
        for (k, &l) in self.k.iter().zip(&self.load) {
            let e_p = masses_kg[body::PLATFORM] * k[body::PLATFORM] + l;
            let total = masses_kg[0] * k[0]
                + masses_kg[1] * k[1]
                + masses_kg[2] * k[2]
                + masses_kg[3] * k[3]
                + masses_kg[4] * k[4]
                + l;
            sum += e_p / total;
        }
        sum / self.k.len() as f64
    }

    /// f_p for link masses in grams.
    pub fn f_p_g(&self, masses_g: &[f64; 5]) -> f64 {
        self.f_p_kg(&masses_g.map(|g| g / 1000.0))
    }

    /// zeta_p at sample `j` (angle `2 pi j / samples`) for masses in kg.
    pub fn zeta_p_kg(&self, j: usize, masses_kg: &[f64; 5]) -> Option<f64> {
        let k = self.k.get(j)?;
        let l = self.load[j];
        let total: f64 = masses_kg.iter().zip(k).map(|(m, k)| m * k).sum::<f64>() + l;
        Some((masses_kg[body::PLATFORM] * k[body::PLATFORM] + l) / total)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn table_agrees_with_direct_zeta() {
        let model = Model::new(Params::reference()).unwrap();
        let table = EfficiencyTable::new(&model, 36).unwrap();
        let m = model.params().masses_kg;
        for j in 0..36 {
            let q = core::f64::consts::TAU * j as f64 / 36.0;
            let direct = zeta_p(&model, q).unwrap();
            let fast = table.zeta_p_kg(j, &m).unwrap();
            assert!((direct - fast).abs() < 1e-15, "{direct} vs {fast}");
            assert!(direct > 0.0 && direct < 1.0);
        }
    }

    #[test]
    fn zeta_equals_the_energy_ratio_from_first_principles() {
        // E_p = m4 |v4|^2/2 + omega.J omega/2 computed from the platform state and the
        // body inertia, against zeta_p.
        let p = Params::reference();
        let model = Model::new(p).unwrap();
        let q = 2.0;
        let qd = 3.0;
        let s = model.platform(q, qd, 0.0).unwrap();
        let pose = model.pose(q).unwrap();
        let g = p.geometry;
        let m4 = p.masses_kg[3];
        let jb = nalgebra::Matrix3::from_diagonal(&nalgebra::Vector3::new(
            m4 * g.l4_m * g.l4_m / 12.0,
            m4 * g.l2_m * g.l2_m / 12.0,
            m4 * (g.l2_m * g.l2_m + g.l4_m * g.l4_m) / 12.0,
        ));
        let r = pose.platform_rotation;
        let jw = r * jb * r.transpose();
        let w = nalgebra::Vector3::from(s.omega_rad_s);
        let v = nalgebra::Vector3::from(s.vel_m_s);
        let e_p = 0.5 * m4 * v.norm_squared() + 0.5 * w.dot(&(jw * w));
        let t = model.energy(q, qd).unwrap().kinetic_j;
        assert!((e_p / t - zeta_p(&model, q).unwrap()).abs() < 1e-13);
    }

    #[test]
    fn f_p_does_not_depend_on_the_sample_count_beyond_rounding() {
        let model = Model::new(Params::reference()).unwrap();
        let m = model.params().masses_kg;
        let a = EfficiencyTable::new(&model, 720).unwrap().f_p_kg(&m);
        let b = EfficiencyTable::new(&model, 1440).unwrap().f_p_kg(&m);
        assert!((a - b).abs() < 1e-12, "{a} vs {b}");
    }
}
