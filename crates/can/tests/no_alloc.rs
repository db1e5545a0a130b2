//! The hot path allocates nothing: encode/decode of every CANSimple message and telemetry
//! frame, and virtual-bus send/receive (with and without the bitrate model), counted with a
//! global allocator wrapper over many iterations after warm-up.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use vscreen_can::cansimple::{self, CmdId, EncoderEstimates, Message, NodeId, ProtocolVersion};
use vscreen_can::telemetry;
use vscreen_can::vbus::{VbusConfig, VirtualBus};
use vscreen_can::{CanBus, SimClock};

struct Counting;
static ALLOCS: AtomicUsize = AtomicUsize::new(0);
static COUNTING: AtomicBool = AtomicBool::new(false);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        if COUNTING.load(Ordering::Relaxed) {
            ALLOCS.fetch_add(1, Ordering::Relaxed);
        }
        unsafe { System.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        unsafe { System.dealloc(p, l) }
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
        if COUNTING.load(Ordering::Relaxed) {
            ALLOCS.fetch_add(1, Ordering::Relaxed);
        }
        unsafe { System.realloc(p, l, n) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

fn count<F: FnMut()>(mut f: F) -> usize {
    f(); // warm-up (lazy statics, first channel use)
    ALLOCS.store(0, Ordering::SeqCst);
    COUNTING.store(true, Ordering::SeqCst);
    f();
    COUNTING.store(false, Ordering::SeqCst);
    ALLOCS.load(Ordering::SeqCst)
}

// One test function: the counter is global, so parallel tests would pollute each other.
#[test]
fn hot_paths_do_not_allocate() {
    // The counter itself must see allocations, or the zeros below would prove nothing.
    assert!(count(|| drop(std::hint::black_box(Vec::<u8>::with_capacity(8)))) > 0);
    let node = NodeId::new(5).unwrap();
    let msgs = [
        Message::set_input_torque(0.05),
        Message::EncoderEstimates(EncoderEstimates::from_rad(1.0, 2.0)),
        Message::Request(CmdId::GetEncoderEstimates),
        Message::Estop,
        Message::ClearErrors { identify: false },
    ];
    let n = count(|| {
        for _ in 0..1000 {
            for m in &msgs {
                let f = cansimple::encode(node, m);
                let d = cansimple::decode(&f, ProtocolVersion::V0_6);
                assert!(d.is_ok());
                std::hint::black_box(d.ok());
                let _ = cansimple::decode(&f, ProtocolVersion::V0_5);
            }
            // Error paths too: an extended frame and a short one.
            let bad = telemetry::encode_torque(&telemetry::TorqueTelemetry::default());
            std::hint::black_box(cansimple::decode(&bad, ProtocolVersion::V0_6).err());
        }
    });
    assert_eq!(n, 0, "CANSimple codec allocated {n} times");

    let n = count(|| {
        for i in 0..1000 {
            let [a, b] = telemetry::encode_platform(&telemetry::PlatformMotion {
                z_m: i as f64 * 1e-5,
                ..Default::default()
            });
            let c = telemetry::encode_crank(&telemetry::CrankState::default());
            let l = telemetry::encode_loop_state(&telemetry::LoopState::default());
            let k = telemetry::encode_loop_counters(&telemetry::LoopCounters::default());
            let t = telemetry::encode_torque(&telemetry::TorqueTelemetry::default());
            for f in [a, b, c, l, k, t] {
                assert!(telemetry::decode(&f).is_ok());
            }
        }
    });
    assert_eq!(n, 0, "telemetry codec allocated {n} times");

    for cfg in [VbusConfig::default(), VbusConfig::with_bitrate(1_000_000)] {
        let clock = SimClock::new();
        let bus = VirtualBus::new(cfg, clock.clone());
        let mut a = bus.endpoint("loop");
        let mut b = bus.endpoint("plant");
        let mut tap = bus.tap("capture");
        let f = cansimple::encode(node, &Message::set_input_torque(0.01));
        let n = count(|| {
            for _ in 0..1000 {
                a.try_send(&f).unwrap();
                clock.advance_ns(200_000);
                assert!(b.try_recv().unwrap().is_some());
                assert!(tap.try_recv().unwrap().is_some());
                assert!(a.try_recv().unwrap().is_none());
            }
        });
        assert_eq!(n, 0, "virtual bus ({cfg:?}) allocated {n} times");
    }
}
