//! The per-tick paths allocate nothing: a counting global allocator watches this
//! thread while forward_full, the steppers and a whole simulate run execute.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

use vscreen_model::integrate::{self, Driven, Method, State, Stepper};
use vscreen_model::{Friction, Model, Params};

struct Counting;

thread_local! {
    static WATCHING: Cell<bool> = const { Cell::new(false) };
    static COUNT: Cell<u64> = const { Cell::new(0) };
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        // try_with: the thread-locals may be gone during thread teardown.
        let _ = WATCHING.try_with(|w| {
            if w.get() {
                let _ = COUNT.try_with(|c| c.set(c.get() + 1));
            }
        });
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static ALLOC: Counting = Counting;

fn count_allocations(f: impl FnOnce()) -> u64 {
    COUNT.with(|c| c.set(0));
    WATCHING.with(|w| w.set(true));
    f();
    WATCHING.with(|w| w.set(false));
    COUNT.with(|c| c.get())
}

#[test]
fn per_tick_paths_do_not_allocate() {
    let mut p = Params::reference();
    p.friction = Friction {
        viscous_nm_s_per_rad: 1e-4,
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
