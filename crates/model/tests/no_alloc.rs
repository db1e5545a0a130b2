//! The per-tick paths allocate nothing: a counting global allocator watches this
//! thread while forward_full, the steppers and a whole simulate run execute.

use vscreen_test_support::{counted, CountingAlloc};

use vscreen_model::integrate::{self, Driven, Method, State, Stepper};
use vscreen_model::{Friction, Model, Params};

#[global_allocator]
static ALLOC: CountingAlloc = CountingAlloc;

fn count_allocations(f: impl FnOnce()) -> u64 {
    counted(f).1.allocs
}

#[test]
fn per_tick_paths_do_not_allocate() {
    let mut p = Params::reference();
    p.friction = Friction {
        viscous_nm_per_rad_s: 1e-4,
        coulomb_nm: 1e-3,
    };
    let m = Model::new(p).unwrap();
    // The counter works: a Vec allocates.
    assert!(count_allocations(|| drop(std::hint::black_box(vec![1u8; 16]))) > 0);
    let n = count_allocations(|| {
        let mut acc = 0.0;
        for i in 0..10_000 {
            let q = i as f64 * 1e-3;
            let (qdd, s) = m.forward_full(q, 5.0, 0.05).unwrap();
            acc += qdd + s.acc_g;
            acc += m.inverse(q, 5.0, qdd).unwrap();
            acc += m.terms(q).unwrap().h_kg_m2;
        }
        let mut s = State {
            t_s: 0.0,
            q_rad: 1.2,
            qd_rad_s: 1.0,
        };
        for method in [Method::Euler, Method::Rk4] {
            let stepper = Stepper::new(method);
            for _ in 0..1000 {
                acc += stepper
                    .step(
                        &Driven {
                            model: &m,
                            tau_nm: 0.05,
                        },
                        &mut s,
                        1e-4,
                    )
                    .unwrap();
            }
        }
        let mut d = s;
        let stats = integrate::dopri45(
            &Driven {
                model: &m,
                tau_nm: 0.05,
            },
            &mut d,
            s.t_s + 0.01,
            // Bounded so a broken error estimate fails fast (default budget: 1e6 steps).
            &integrate::AdaptiveConfig {
                max_steps: 10_000,
                ..integrate::AdaptiveConfig::default()
            },
            |x| acc += x.q_rad,
        )
        .unwrap();
        acc += stats.accepted as f64;
        let end = integrate::simulate(&m, s, 0.05, 1e-4, s.t_s + 0.05, Method::Rk4, |x| {
            acc += x.platform.acc_g
        })
        .unwrap();
        std::hint::black_box((acc, end));
    });
    assert_eq!(n, 0, "allocations on the per-tick paths");
}
