//! How much of a core the plant needs: one service tick (1 ms of plant time: 10 RK4
//! substeps, encoder PLL, bus drain, drive, broadcasts) must take well under 1 ms for the
//! binary to keep real time on a shared machine.

use criterion::{criterion_group, criterion_main, Criterion};
use std::hint::black_box;
use vscreen_can::cansimple::{self, AxisState, Message, NodeId};
use vscreen_can::{CanBus, Clock, SimClock, VbusConfig, VirtualBus};
use vscreen_plant::mechanism::Mechanism;
use vscreen_plant::{Plant, PlantConfig};

fn bench(c: &mut Criterion) {
    let clock = SimClock::new();
    let vbus = VirtualBus::new(VbusConfig::default(), clock.clone());
    let mut master = vbus.endpoint("master");
    let mut cfg = PlantConfig::default();
    cfg.can.encoder_msg_rate_ms = 1;
    cfg.drive.vel_limit_turn_s = 20.0;
    cfg.model.friction.viscous_nm_per_rad_s = 2e-3;
    let mut plant = Plant::new(cfg.clone(), vbus.endpoint("plant")).unwrap();
    plant.advance_to(0);
    master
        .try_send(&cansimple::encode(
            NodeId::ZERO,
            &Message::SetAxisState(AxisState::ClosedLoopControl),
        ))
        .unwrap();
    c.bench_function(
        "plant service tick (1 ms: default RK4 substeps, torque command in, encoder out)",
        |b| {
            b.iter(|| {
                master
                    .try_send(&cansimple::encode(
                        NodeId::ZERO,
                        &Message::set_input_torque(0.05),
                    ))
                    .unwrap();
                clock.advance_ns(1_000_000);
                plant.advance_to(clock.now_ns());
                while let Ok(Some(rx)) = master.try_recv() {
                    black_box(rx);
                }
            })
        },
    );
    let mut m = Mechanism::new(&cfg).unwrap();
    c.bench_function("mechanism RK4 substep", |b| {
        b.iter(|| m.step(black_box(0.05), 1e-4).unwrap())
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
