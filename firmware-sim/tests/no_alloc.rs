//! The plant's service loop allocates nothing once running (a counting global allocator
//! watches this thread while the plant runs 2000 ticks with traffic and faults active).

use vscreen_can::cansimple::{self, AxisState, CmdId, Message, NodeId};
use vscreen_can::{CanBus, Clock, SimClock, VbusConfig, VirtualBus};
use vscreen_plant::{Fault, FaultKind, FaultPlan, Plant, PlantConfig};
use vscreen_test_support::{counted, CountingAlloc};

#[global_allocator]
static GLOBAL: CountingAlloc = CountingAlloc;

#[test]
fn service_ticks_do_not_allocate() {
    let clock = SimClock::new();
    let vbus = VirtualBus::new(VbusConfig::default(), clock.clone());
    let mut master = vbus.endpoint("master");
    let mut cfg = PlantConfig::default();
    cfg.can.encoder_msg_rate_ms = 1;
    cfg.can.iq_msg_rate_ms = 5;
    cfg.drive.vel_limit_turn_s = 20.0;
    cfg.drive.enable_watchdog = true;
    cfg.encoder.noise_counts_std = 1.0;
    cfg.model.friction.viscous_nm_per_rad_s = 2e-3;
    let faults = FaultPlan::new(vec![
        Fault {
            at_s: 0.0,
            kind: FaultKind::DropTx { probability: 0.05 },
        },
        Fault {
            at_s: 0.0,
            kind: FaultKind::Garbage { rate_hz: 200.0 },
        },
        Fault {
            at_s: 0.5,
            kind: FaultKind::DelayTx { delay_s: 0.003 },
        },
        Fault {
            at_s: 1.0,
            kind: FaultKind::Jam { friction_nm: 0.01 },
        },
        Fault {
            at_s: 1.5,
            kind: FaultKind::EncoderFreeze,
        },
    ])
    .unwrap();
    let mut plant = Plant::with_faults(cfg, vbus.endpoint("plant"), faults).unwrap();
    plant.advance_to(0);
    let arm = cansimple::encode(
        NodeId::ZERO,
        &Message::SetAxisState(AxisState::ClosedLoopControl),
    );
    let torque = cansimple::encode(NodeId::ZERO, &Message::set_input_torque(0.05));
    let rtr = cansimple::encode(NodeId::ZERO, &Message::Request(CmdId::GetBusVoltageCurrent));
    master.try_send(&arm).unwrap();
    let mut received = 0u64;
    let (_, n) = counted(|| {
        for k in 0..2000u64 {
            master.try_send(&torque).unwrap();
            if k % 10 == 0 {
                master.try_send(&rtr).unwrap();
            }
            clock.advance_ns(1_000_000);
            plant.advance_to(clock.now_ns());
            while let Ok(Some(_)) = master.try_recv() {
                received += 1;
            }
        }
    });
    let n = n.allocs;
    assert!(received > 2000, "{received}");
    assert_eq!(
        plant.drive().state(),
        vscreen_plant::drive::AxisState::ClosedLoopControl
    );
    assert!(plant.stats().garbage_sent > 300 && plant.encoder().is_frozen());
    assert_eq!(n, 0, "{n} allocations in 2000 service ticks");
}
