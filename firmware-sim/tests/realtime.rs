//! The real-time runner on the monotonic clock: absolute deadlines, no drift, and the
//! plant talking on the bus while it runs in its own thread.

use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use vscreen_can::cansimple::{self, AxisState, CmdId, Message, NodeId, ProtocolVersion};
use vscreen_can::{CanBus, Clock, MonotonicClock, Rx, VbusConfig, VirtualBus};
use vscreen_plant::{spawn_realtime, Plant, PlantConfig};

#[test]
fn runs_in_real_time_without_drift_and_answers_on_the_bus() {
    let clock = MonotonicClock;
    let vbus = VirtualBus::new(
        VbusConfig {
            rx_queue_len: 1 << 14,
            ..VbusConfig::default()
        },
        clock,
    );
    let mut master = vbus.endpoint("master");
    let mut cfg = PlantConfig::default();
    cfg.can.encoder_msg_rate_ms = 1;
    cfg.drive.vel_limit_turn_s = 20.0;
    let plant = Plant::new(cfg, vbus.endpoint("plant")).unwrap();
    let stop = Arc::new(AtomicBool::new(false));
    let t0 = clock.now_ns();
    let handle = spawn_realtime(plant, clock, stop.clone(), Some(0.5)).unwrap();
    // Arm it over the bus while it runs.
    std::thread::sleep(std::time::Duration::from_millis(50));
    master
        .try_send(&cansimple::encode(
            NodeId::ZERO,
            &Message::SetAxisState(AxisState::ClosedLoopControl),
        ))
        .unwrap();
    let (plant, rt) = handle.join().unwrap();
    let wall_s = (clock.now_ns() - t0) as f64 * 1e-9;
    // Simulated time equals wall time: 0.5 s of ticks at 1 kHz (the last deadline is 0.5 s).
    assert!(
        (plant.time_s() - 0.5).abs() < 0.0015,
        "sim {} s",
        plant.time_s()
    );
    assert_eq!(plant.stats().ticks, 501);
    // Sanity only: a loaded CI machine may need catch-up, but never less than real time.
    assert!((0.5..5.0).contains(&wall_s), "wall {wall_s} s");
    assert_eq!(
        plant.drive().state(),
        vscreen_plant::drive::AxisState::ClosedLoopControl
    );
    let mut encoder_frames = 0;
    while let Some(item) = master.try_recv().unwrap() {
        if let Rx::Frame(r) = item {
            if let Ok((_, m)) = cansimple::decode(&r.frame, ProtocolVersion::V0_6) {
                if m.cmd() == CmdId::GetEncoderEstimates {
                    encoder_frames += 1;
                }
            }
        }
    }
    assert_eq!(encoder_frames, 501);
    eprintln!(
        "real time: {} periods, {} overruns, wake-up late mean {:.1} us max {:.1} us",
        rt.periods, rt.overruns, rt.mean_late_us, rt.max_late_us
    );
}

/// A service that overruns past the last deadline before `max_s` (the loaded-host case
/// that once gave 500 ticks of 501): the runner still serves every tick due by
/// `max_s`. Simulated clock, so the overrun is exact: the service at 498 ms takes 2.5 ms.
#[test]
fn an_overrun_over_the_last_deadline_still_serves_every_tick() {
    let clock = vscreen_can::SimClock::new();
    clock.set_ns(1_000_000_000);
    let vbus = VirtualBus::new(VbusConfig::default(), clock.clone());
    let _master = vbus.endpoint("master");
    let mut plant = Plant::new(PlantConfig::default(), vbus.endpoint("plant")).unwrap();
    let stop = AtomicBool::new(false);
    let mut slowed = false;
    let rt = vscreen_plant::run_realtime_with(&mut plant, &clock, &stop, Some(0.5), |p| {
        if !slowed && p.time_s() >= 0.498 {
            slowed = true;
            clock.advance_ns(2_500_000);
        }
    });
    assert!(slowed, "the slow service happened");
    assert!(rt.overruns >= 1, "it counted as an overrun: {rt:?}");
    assert_eq!(plant.stats().ticks, 501, "every tick of 0..=500 ms served");
    assert!(
        (plant.time_s() - 0.5).abs() < 1e-9,
        "plant at {} s",
        plant.time_s()
    );
}
