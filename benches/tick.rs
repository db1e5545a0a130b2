//! One control tick's work, excluding the sleep (target: p99 <= 5 us).
//!
//! The controller runs a 3 Hz speed-hold against the virtual prototype in
//! simulated time; each measured iteration is one `Controller::tick` (drain the
//! bus, control step with two model evaluations, torque command, telemetry every
//! tenth tick, status publication every tenth). The plant's service tick between
//! iterations is not measured. Besides criterion's mean, a fixed-size histogram
//! of single-tick times gives the p50/p99/p99.9/max the target is stated in.

use criterion::{criterion_group, criterion_main, Criterion};
use std::hint::black_box;
use std::sync::Arc;
use std::time::Instant;
use vscreen::can::Clock;
use vscreen::control::core::Command;
use vscreen::control::histogram::Histogram;
use vscreen::control::profile::{ProfileLimits, TorqueProfile};
use vscreen::daemon::controller::Links;
use vscreen::daemon::sim::{daemon_config_for_sim, plant_config_for_daemon, SimRig};
use vscreen::daemon::status::StatusCell;
use vscreen_plant::FaultPlan;

fn running_rig(rate_hz: u32) -> SimRig {
    let links = Links {
        status: Some(Arc::new(StatusCell::new())),
        ..Links::default()
    };
    let mut r = SimRig::new(
        &daemon_config_for_sim(rate_hz),
        plant_config_for_daemon(),
        FaultPlan::none(),
        links,
    )
    .unwrap();
    r.run_for(0.05, |_, _| {});
    let p = TorqueProfile::speed_hold(
        "bench",
        3.0,
        1.0,
        ProfileLimits {
            torque_nm: 0.5,
            speed_rad_s: 60.0,
        },
    );
    r.ctl.core_mut().apply_profile(p, 0).unwrap();
    r.ctl.inject_command(Command::Start);
    r.run_for(2.0, |_, _| {});
    assert!(r.ctl.core().fault().is_none());
    r
}

fn one_tick(r: &mut SimRig) -> u64 {
    r.clock.advance_ns(r.ctl.period_ns());
    let now = r.clock.now_ns();
    r.plant.advance_to(now);
    let t0 = Instant::now();
    black_box(r.ctl.tick(now, &mut r.bus));
    t0.elapsed().as_nanos() as u64
}

fn bench_tick(c: &mut Criterion) {
    let mut r = running_rig(1000);
    c.bench_function("tick (speed-hold, 1 kHz, excluding sleep)", |b| {
        b.iter_custom(|iters| {
            let mut total = std::time::Duration::ZERO;
            for _ in 0..iters {
                total += std::time::Duration::from_nanos(one_tick(&mut r));
            }
            total
        })
    });
    // Percentiles over 50 000 single ticks (50 s of simulated running).
    let mut r = running_rig(1000);
    let mut h = Histogram::new();
    for _ in 0..50_000 {
        h.record(one_tick(&mut r));
    }
    let p = h.percentiles();
    assert!(r.ctl.core().fault().is_none());
    println!(
        "tick percentiles over {} ticks: p50 {:.2} us, p99 {:.2} us, p99.9 {:.2} us, max {:.2} us (target p99 <= 5 us)",
        p.count,
        p.p50_ns as f64 * 1e-3,
        p.p99_ns as f64 * 1e-3,
        p.p999_ns as f64 * 1e-3,
        p.max_ns as f64 * 1e-3
    );
}

criterion_group!(benches, bench_tick);
criterion_main!(benches);
