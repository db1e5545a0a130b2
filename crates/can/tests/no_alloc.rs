//! The hot path allocates nothing: encode/decode of every CANSimple message and telemetry
//! frame, virtual-bus send/receive (with and without the bitrate model), and everything
//! the SocketCAN bus does per frame apart from the system calls (frame conversion both
//! ways, the receive control-message parse, the kernel stamp's move onto the bus clock,
//! the drop counter, error frames to events), counted with a global allocator wrapper
//! over many iterations after warm-up. The system calls themselves (`write`, `recvmsg`)
//! need a CAN socket, which this kernel refuses: the real-socket count belongs to the VM
//! test.

use vscreen_can::cansimple::{self, CmdId, EncoderEstimates, Message, NodeId, ProtocolVersion};
use vscreen_can::socketcan_bus::{self, FromKernel};
use vscreen_can::telemetry;
use vscreen_can::vbus::{VbusConfig, VirtualBus};
use vscreen_can::{CanBus, CanId, Frame, SimClock};
use vscreen_test_support::{counted, CountingAlloc};

#[global_allocator]
static GLOBAL: CountingAlloc = CountingAlloc;

/// Allocations on this thread during `f`'s second run (the first warms up lazy statics
/// and the first channel use).
fn count<F: FnMut()>(mut f: F) -> usize {
    f();
    counted(f).1.allocs as usize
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

    socketcan_per_frame_work_does_not_allocate();
}

/// One kernel control message (header, aligned data), laid out as `recvmsg` leaves it.
fn push_cmsg(buf: &mut Vec<u8>, level: i32, typ: i32, data: &[u8]) {
    // SAFETY: CMSG_LEN / CMSG_SPACE are pure arithmetic on their argument.
    let (len, space) = unsafe {
        (
            libc::CMSG_LEN(data.len() as u32) as usize,
            libc::CMSG_SPACE(data.len() as u32) as usize,
        )
    };
    // SAFETY: cmsghdr is plain data; zeroed is valid.
    let mut h: libc::cmsghdr = unsafe { core::mem::zeroed() };
    h.cmsg_len = len as _;
    h.cmsg_level = level;
    h.cmsg_type = typ;
    let start = buf.len();
    buf.resize(start + space, 0);
    let hdr = core::mem::size_of::<libc::cmsghdr>();
    // SAFETY: the buffer has `space >= hdr` bytes from `start`; cmsghdr is plain data.
    unsafe { core::ptr::write_unaligned(buf[start..].as_mut_ptr().cast::<libc::cmsghdr>(), h) };
    let off = start + (len - data.len());
    buf[off..off + data.len()].copy_from_slice(data);
    debug_assert!(off >= start + hdr);
}

fn socketcan_per_frame_work_does_not_allocate() {
    // Control buffer of a received frame: SCM_TIMESTAMPNS and SO_RXQ_OVFL.
    let mut ctrl = Vec::new();
    let mut ts = Vec::new();
    ts.extend_from_slice(&1_700_000_000i64.to_ne_bytes());
    ts.extend_from_slice(&250_000_000i64.to_ne_bytes());
    push_cmsg(&mut ctrl, libc::SOL_SOCKET, libc::SCM_TIMESTAMPNS, &ts);
    push_cmsg(
        &mut ctrl,
        libc::SOL_SOCKET,
        libc::SO_RXQ_OVFL,
        &3u32.to_ne_bytes(),
    );
    let parsed = socketcan_bus::parse_cmsgs(&ctrl);
    assert_eq!(parsed.timestamp, Some((1_700_000_000, 250_000_000)));
    assert_eq!(parsed.drop_count, Some(3));
    // Raw kernel frames: data (standard and extended), remote, error (bus-off + CRTL).
    let raw = |id: u32, dlc: u8, data: [u8; 8]| {
        // SAFETY: can_frame is plain data; zeroed is valid.
        let mut f: libc::can_frame = unsafe { core::mem::zeroed() };
        f.can_id = id;
        f.can_dlc = dlc;
        f.data = data;
        f
    };
    let raws = [
        raw(0x00E, 4, [0, 0, 0, 0x3F, 0, 0, 0, 0]),
        raw(libc::CAN_EFF_FLAG | 0x1A5C_0006, 8, [9; 8]),
        raw(libc::CAN_RTR_FLAG | 0x029, 8, [0; 8]),
        raw(
            libc::CAN_ERR_FLAG | socketcan_bus::err_class::BUSOFF | socketcan_bus::err_class::CRTL,
            8,
            [0, socketcan_bus::err_crtl::RX_PASSIVE, 0, 0, 0, 0, 0, 0],
        ),
    ];
    let sends = [
        Frame::new(CanId::Standard(0x00E), &[1, 2, 3, 4]).unwrap(),
        Frame::new(CanId::Extended(0x1A5C_0006), &[9; 8]).unwrap(),
        Frame::remote(CanId::Standard(0x029), 8).unwrap(),
    ];
    let mut drops = socketcan_bus::DropCounter::default();
    let mut frames = 0usize;
    let mut events = 0usize;
    let n = count(|| {
        for i in 0..1000u32 {
            for f in &sends {
                std::hint::black_box(socketcan_bus::to_socketcan(f).unwrap());
            }
            let c = socketcan_bus::parse_cmsgs(std::hint::black_box(&ctrl));
            std::hint::black_box(drops.update(c.drop_count.map(|d| d + i)));
            std::hint::black_box(c.system_time());
            std::hint::black_box(socketcan_bus::stamp_on_bus_clock(
                1_000 + i as u64,
                2_000 + i as u64,
                500,
                i as u64,
            ));
            for r in raws {
                match socketcan_bus::from_kernel(std::hint::black_box(r)) {
                    FromKernel::Frame(f) => frames += std::hint::black_box(f).dlc() as usize,
                    FromKernel::Error { class_bits, data } => {
                        events += socketcan_bus::error_frame_events(class_bits, &data).len()
                    }
                    FromKernel::Invalid => panic!("valid frames only"),
                }
            }
        }
    });
    assert!(
        frames > 0 && events > 0,
        "the conversions ran: {frames} {events}"
    );
    assert_eq!(n, 0, "SocketCAN per-frame work allocated {n} times");
}
