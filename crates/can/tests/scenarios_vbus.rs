//! The generic protocol scenarios (`vscreen_can::scenarios`) on the in-process bus: in
//! simulated time without and with the 1 Mbit/s bitrate model, and across threads in real
//! time. The VM test runs the same functions on SocketCAN.

use vscreen_can::cansimple::NodeId;
use vscreen_can::scenarios;
use vscreen_can::vbus::{VbusConfig, VirtualBus};
use vscreen_can::{Clock, MonotonicClock, SimClock};

fn node3() -> NodeId {
    NodeId::new(3).unwrap()
}

fn run_all(cfg: VbusConfig) {
    let clock = SimClock::new();
    let bus = VirtualBus::new(cfg, clock.clone());
    let mut master = bus.endpoint("master");
    let mut drive = bus.endpoint("drive");
    let mut monitor = bus.endpoint("monitor");
    // Each poll that finds nothing advances simulated time by 10 us.
    let mut wait = || clock.advance_ns(10_000);
    scenarios::request_reply(&mut master, &mut drive, node3(), &mut wait).unwrap();
    scenarios::torque_stream(&mut master, &mut drive, node3(), 50, &mut wait).unwrap();
    // The monitor has heard all the traffic so far; the scenario must cope with that.
    scenarios::heartbeat_broadcast(&mut drive, &mut master, &mut monitor, node3(), &mut wait)
        .unwrap();
    scenarios::telemetry_coexists(&mut master, &mut drive, &mut wait).unwrap();
}

#[test]
fn scenarios_pass_on_vbus_without_bitrate_model() {
    run_all(VbusConfig::default());
}

#[test]
fn scenarios_pass_on_vbus_at_1_mbit() {
    run_all(VbusConfig::with_bitrate(1_000_000));
}

#[test]
fn torque_stream_arrives_spaced_by_bit_time_at_1_mbit() {
    let clock = SimClock::new();
    let bus = VirtualBus::new(VbusConfig::with_bitrate(1_000_000), clock.clone());
    let mut master = bus.endpoint("master");
    let mut drive = bus.endpoint("drive");
    let mut wait = || clock.advance_ns(1_000);
    scenarios::torque_stream(&mut master, &mut drive, node3(), 20, &mut wait).unwrap();
    // 20 frames of 95 bits worst case at 1 Mbit/s: the last arrives at 1.9 ms.
    let load = bus.load();
    assert_eq!(load.busy_ns, 20 * 95_000);
    assert!(clock.now_ns() >= 1_900_000, "{}", clock.now_ns());
}

#[test]
fn scenarios_pass_across_threads_in_real_time() {
    let bus = VirtualBus::new(VbusConfig::default(), MonotonicClock);
    let mut master = bus.endpoint("master");
    let mut drive = bus.endpoint("drive");
    // The drive side answers one request in its own thread, like the plant does.
    let h = std::thread::spawn(move || {
        let mut wait = std::thread::yield_now;
        scenarios::request_reply_drive_side(&mut drive, node3(), &mut wait).unwrap();
    });
    let mut wait = std::thread::yield_now;
    scenarios::request_reply_master_side(&mut master, node3(), &mut wait).unwrap();
    h.join().unwrap();
}
