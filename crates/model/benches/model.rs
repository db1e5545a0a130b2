//! Speed of the model's hot paths (targets from issue 2): one forward_full (<= 1 us
//! median), one RK4 step, the paper's case end to end (1500 Euler steps, < 2 ms), f_p of
//! one mass set, and the paper's full DE (30 x 200, < 1 s).

use criterion::{criterion_group, criterion_main, Criterion};
use std::hint::black_box;
use vscreen_model::efficiency::{EfficiencyTable, DEFAULT_SAMPLES};
use vscreen_model::integrate::{self, Method, State};
use vscreen_model::optimize::{self, DeConfig};
use vscreen_model::{efficiency, Model, Params};

fn benches(c: &mut Criterion) {
    let m = Model::new(Params::reference()).unwrap();
    let s0 = State {
        t_s: 0.0,
        q_rad: 1.2,
        qd_rad_s: 1.0,
    };
    c.bench_function("forward_full", |b| {
        let mut q = 0.0;
        b.iter(|| {
            q += 0.01;
            black_box(
                m.forward_full(black_box(q), black_box(10.0), black_box(0.05))
                    .unwrap(),
            )
        })
    });
    c.bench_function("rk4_step", |b| {
        let mut s = s0;
        b.iter(|| {
            let q = integrate::step(&m, &mut s, 0.05, 1e-4, Method::Rk4).unwrap();
            if s.t_s > 0.15 {
                s = s0;
            }
            black_box(q)
        })
    });
    c.bench_function("paper_case_euler_1500_steps", |b| {
        b.iter(|| {
            let mut last = 0.0;
            let end = integrate::simulate(&m, s0, 0.05, 1e-4, 0.15, Method::Euler, |s| {
                last = s.platform.acc_g
            })
            .unwrap();
            black_box((end, last))
        })
    });
    let table = EfficiencyTable::new(&m, DEFAULT_SAMPLES).unwrap();
    c.bench_function("f_p_one_mass_set_table", |b| {
        b.iter(|| black_box(table.f_p_g(black_box(&[13.0, 83.0, 65.0, 82.0, 44.0]))))
    });
    c.bench_function("f_p_from_params", |b| {
        b.iter(|| black_box(efficiency::f_p(black_box(&Params::reference())).unwrap()))
    });
    let mut g = c.benchmark_group("de");
    g.sample_size(10);
    g.bench_function("de_30x200_from_params", |b| {
        b.iter(|| {
            black_box(
                optimize::differential_evolution(&Params::reference(), &DeConfig::default())
                    .unwrap(),
            )
        })
    });
    g.finish();
}

criterion_group!(model, benches);
criterion_main!(model);
