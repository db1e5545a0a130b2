//! Prints the paper's numbers as this model reproduces them: the drive case of section 4
//! (Euler, dt 1e-4 s, t = 0.15 s; and RK4 for comparison), f_p before optimization, the
//! DE result of section 5 (Table 3) and the exact optimum.
//!
//! `cargo run --release -p vscreen-model --example paper_report`

use vscreen_model::efficiency;
use vscreen_model::integrate::{self, Method, State};
use vscreen_model::optimize::{self, DeConfig, TABLE1_BOUNDS_G};
use vscreen_model::params::REFERENCE_MASSES_G;
use vscreen_model::{Model, ModelError, Params};

fn main() -> Result<(), ModelError> {
    let params = Params::reference();
    let model = Model::new(params)?;
    let s0 = State {
        t_s: 0.0,
        q_rad: 1.2,
        qd_rad_s: 1.0,
    };
    for method in [Method::Euler, Method::Rk4] {
        let mut last = None;
        integrate::simulate(&model, s0, 0.05, 1e-4, 0.15, method, |s| last = Some(*s))?;
        let s = last.expect("simulate reports the final sample");
        println!(
            "{method:>5}: t = {:.4} s  q = {:.6} rad ({:.2} deg)  qd = {:.6} rad/s  qdd = {:.4} rad/s^2  \
             platform z = {:.6} m  |a| = {:.4} g",
            s.state.t_s,
            s.state.q_rad,
            s.state.q_rad.to_degrees(),
            s.state.qd_rad_s,
            s.qdd_rad_s2,
            s.platform.z_m,
            s.platform.acc_g
        );
    }
    // Energy bookkeeping (friction off): paper case with RK4, and a 2 s coast.
    let e = |s: &State| model.energy(s.q_rad, s.qd_rad_s).map(|e| e.total_j());
    let end = integrate::simulate(&model, s0, 0.05, 1e-4, 0.15, Method::Rk4, |_| {})?;
    let work = 0.05 * (end.q_rad - s0.q_rad);
    println!(
        "energy balance, RK4 dt 1e-4, 0.15 s: dE = {:.12} J, drive work = {work:.12} J, rel. error {:.2e}",
        e(&end)? - e(&s0)?,
        ((e(&end)? - e(&s0)?) - work).abs() / work
    );
    let q_top = (0..3600)
        .map(|i| core::f64::consts::TAU * i as f64 / 3600.0)
        .max_by(|a, b| {
            let pa = model.energy(*a, 0.0).map_or(f64::NAN, |e| e.potential_j);
            let pb = model.energy(*b, 0.0).map_or(f64::NAN, |e| e.potential_j);
            pa.total_cmp(&pb)
        })
        .unwrap_or(0.0);
    let c0 = State {
        t_s: 0.0,
        q_rad: q_top,
        qd_rad_s: 15.0,
    };
    let e0 = e(&c0)?;
    let mut worst = 0.0f64;
    let end = integrate::simulate(&model, c0, 0.0, 1e-4, 2.0, Method::Rk4, |s| {
        if let Ok(x) = e(&s.state) {
            worst = worst.max((x - e0).abs());
        }
    })?;
    println!(
        "2 s RK4 coast from q = {q_top:.4} rad, qd0 = 15 rad/s: {:.2} turns, max |E - E0| / |E0| = {:.2e}",
        (end.q_rad - q_top) / core::f64::consts::TAU,
        worst / e0.abs()
    );
    let before = efficiency::f_p(&params)?;
    println!("f_p before (Table 3 masses {REFERENCE_MASSES_G:?} g) = {before:.6}");
    let paper_after = efficiency::f_p(&params.with_masses_g([8.0, 46.0, 35.0, 122.0, 25.0]))?;
    println!("f_p of the paper's 'after' masses [8, 46, 35, 122, 25] g = {paper_after:.6}");
    let de = optimize::differential_evolution(&params, &DeConfig::default())?;
    println!(
        "DE (30 x 200, seed 1): masses = {:?} g  f_p = {:.9}  (+{:.1} %)  evaluations = {}",
        de.best_masses_g.map(|m| (m * 1e4).round() / 1e4),
        de.best_f_p,
        100.0 * (de.best_f_p / before - 1.0),
        de.evaluations
    );
    let (x, f) = optimize::exact_optimum(&params, &TABLE1_BOUNDS_G, optimize::DEFAULT_M_MIN_G)?;
    println!(
        "exact optimum: masses = {x:?} g  f_p = {f:.9}  (DE - exact = {:.2e})",
        de.best_f_p - f
    );
    Ok(())
}
