//! One simulated millisecond of the whole closed loop, as `vscreen demo --simulated`
//! runs it: the plant's service tick (4 RK4 substeps, PLL, drive, broadcasts) and one
//! 1 kHz controller tick (drain, two model evaluations, torque, telemetry every tenth),
//! through the in-process bus with its 1 Mbit/s bitrate model, on a simulated clock.
//! A simulated day at 200x real time needs this under 5 us.

use criterion::{criterion_group, criterion_main, Criterion};
use std::hint::black_box;
use vscreen::control::core::Command;
use vscreen::control::profile::{ProfileLimits, TorqueProfile};
use vscreen::daemon::controller::Links;
use vscreen::daemon::sim::{daemon_config_for_sim, plant_config_for_daemon, SimRig};
use vscreen_plant::FaultPlan;

fn bench(c: &mut Criterion) {
    let mut r = SimRig::new(
        &daemon_config_for_sim(1000),
        plant_config_for_daemon(),
        FaultPlan::none(),
        Links::default(),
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
    c.bench_function(
        "one simulated ms of the closed loop (plant + 1 kHz tick)",
        |b| {
            b.iter(|| {
                let rep = r.step();
                // The rig's tap sees every frame; keep its queue from filling.
                while let Ok(Some(x)) = vscreen::can::CanBus::try_recv(&mut r.tap) {
                    black_box(x);
                }
                black_box(rep)
            })
        },
    );
    assert!(r.ctl.core().fault().is_none(), "the loop stayed healthy");
}

criterion_group!(benches, bench);
criterion_main!(benches);
