//! Speed of the engineering tools end to end, as a user runs them (the model's own hot
//! paths are benchmarked in `crates/model/benches`): `vscreen simulate`'s run of the
//! paper's case with every sample recorded (crank state, platform state, energy), its
//! CSV text, its Fig. 2 SVG, and `vscreen optimize`'s whole computation (efficiency
//! table, "before" f_p, the paper's 30 x 200 DE, the exact optimum).
use std::hint::black_box;

use criterion::{criterion_group, criterion_main, Criterion};
use vscreen::model::optimize::DeConfig;
use vscreen::model::Params;
use vscreen::tools::optimize;
use vscreen::tools::plot::{self, Chart, Series};
use vscreen::tools::simulate::{self, MethodArg, Plan};

const PAPER_CASE: Plan = Plan {
    torque_nm: 0.05,
    q0_rad: 1.2,
    qd0_rad_s: 1.0,
    t_end_s: 0.15,
    dt_s: 1e-4,
    steps: 1500,
    method: MethodArg::Euler,
};

fn benches(c: &mut Criterion) {
    let params = Params::reference();
    c.bench_function("tools_simulate_paper_case_recorded", |b| {
        b.iter(|| black_box(simulate::simulate(black_box(&params), &PAPER_CASE).unwrap()))
    });
    let run = simulate::simulate(&params, &PAPER_CASE).unwrap();
    c.bench_function("tools_simulate_csv_1501_rows", |b| {
        b.iter(|| black_box(simulate::to_csv(black_box(&run))))
    });
    let q: Vec<(f64, f64)> = run
        .samples
        .iter()
        .map(|s| (s.t_s, s.q_rad.to_degrees()))
        .collect();
    c.bench_function("tools_plot_svg_1501_points", |b| {
        b.iter(|| {
            let series = [Series {
                name: "q",
                points: &q,
            }];
            let chart = Chart {
                title: "q",
                x_label: "t (s)",
                y_label: "q (deg)",
                series: &series,
            };
            black_box(plot::render_svg(None, &[chart]).unwrap())
        })
    });
    let mut g = c.benchmark_group("slow");
    g.sample_size(10);
    g.bench_function("tools_optimize_paper_de_and_exact", |b| {
        let cfg = DeConfig::default();
        b.iter(|| black_box(optimize::optimize(black_box(&params), &cfg).unwrap()))
    });
    g.finish();
}

criterion_group!(tools, benches);
criterion_main!(tools);
