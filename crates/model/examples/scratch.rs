use vscreen_model::*;
fn main() {
    let m = Model::new(Params::reference()).unwrap();
    let mut st = State { t_s: 0.0, q_rad: 1.2, qd_rad_s: 1.0 };
    let mut last = None;
    integrate::simulate(&m, st, 0.05, 1e-4, 0.15, Method::Euler, |s| last = Some(*s)).unwrap();
    let l = last.unwrap();
    println!("euler: q={} qd={} qdd={} deg={}", l.state.q_rad, l.state.qd_rad_s, l.qdd_rad_s2, l.state.q_rad.to_degrees());
    for _ in 0..1500 { integrate::step(&m, &mut st, 0.05, 1e-4, Method::Rk4).unwrap(); }
    println!("rk4: {:?}", st);
    println!("f_p before {}", efficiency::f_p(&Params::reference()).unwrap());
    let p = Params::reference().with_masses_g([8.0,46.0,35.0,122.0,25.0]);
    println!("f_p paper after {}", efficiency::f_p(&p).unwrap());
    let ex = optimize::exact_optimum(&Params::reference(), &optimize::TABLE1_BOUNDS_G, 236.0).unwrap();
    println!("exact {:?}", ex);
    let de = optimize::differential_evolution(&Params::reference(), &optimize::DeConfig::default()).unwrap();
    println!("de {:?} {} {} hist0 {}", de.best_masses_g, de.best_f_p, de.evaluations, de.history[0]);
    let mut bmin=1e9f64; let mut bmax=-1e9f64;
    for i in 0..360 { let q = i as f64 * 1f64.to_radians(); let po = m.pose(q).unwrap(); bmin=bmin.min(po.beta_rad); bmax=bmax.max(po.beta_rad);
      if i % 45 == 0 { let t = m.terms(q).unwrap(); println!("q={q:.3} H={:.6e} P={:.6e} G={:.6e} gyro={:e}", t.h_kg_m2, t.p_kg_m2, t.g_nm, t.p_gyro_kg_m2); } }
    println!("beta range deg {} {}", bmin.to_degrees(), bmax.to_degrees());
}
