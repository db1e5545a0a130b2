//! `vcan-probe`: checks of `vscreen_can::SocketCanBus` against a real kernel's
//! SocketCAN (a vcan interface in the tests/vcan-vm guest).
//!
//! The bus contract the daemon and the plant rely on, verified where it can
//! only be verified, on the kernel: a missing interface is a typed error naming
//! it; reads never block; two sockets on one interface see each other's frames,
//! every kind (standard, extended, remote, 0..=8 bytes) in order and unchanged,
//! and not their own; the kernel's receive timestamps are used and lie on the
//! bus clock's axis; a flood meets back-pressure (`TxQueueFull`) or goes
//! through, never an I/O error, and every flood frame the reader's full receive
//! queue lost is counted (`rx_dropped`, `RxOverflow`: sent = received + dropped). Latency from send to receive is measured.
//!
//! Prints one JSON object (the host checker reads it) and exits 1 if any check
//! failed. The frames it sends are listed in `tests/vcan-vm/check_capture.py`
//! too: the host finds them in candump's capture, independently of this program.
use std::time::Instant;
use vscreen_can::socketcan_bus::SocketCanBus;
use vscreen_can::{BusError, BusEvent, CanBus, CanId, Clock, Frame, MonotonicClock, Rx};

/// The ordered-delivery frames (must match `PROBE_ORDER_FRAMES` in check_capture.py).
fn order_frames() -> Vec<Frame> {
    let mut v = vec![
        Frame::new(CanId::Standard(0x100), &[]).unwrap(),
        Frame::new(CanId::Standard(0x7FF), &[1, 2, 3, 4, 5, 6, 7, 8]).unwrap(),
        Frame::new(CanId::Extended(0x1ABC_DEF0), &[0xAA]).unwrap(),
        Frame::new(CanId::Extended(0x0000_0001), &[]).unwrap(),
        Frame::remote(CanId::Standard(0x029), 8).unwrap(),
        Frame::remote(CanId::Extended(0x1FFF_FFFE), 0).unwrap(),
    ];
    for i in 0..64u32 {
        v.push(Frame::new(CanId::Standard(0x300 + (i % 8) as u16), &i.to_le_bytes()).unwrap());
    }
    v
}

const LATENCY_SAMPLES: usize = 200;
const FLOOD_FRAMES: u32 = 5000;

struct Checks {
    items: Vec<(String, bool, String)>,
}

impl Checks {
    fn check(&mut self, name: &str, ok: bool, detail: String) {
        eprintln!(
            "probe: [{}] {name}: {detail}",
            if ok { "ok" } else { "FAIL" }
        );
        self.items.push((name.to_string(), ok, detail));
    }
}

fn json_str(s: &str) -> String {
    let mut o = String::from("\"");
    for c in s.chars() {
        match c {
            '"' => o.push_str("\\\""),
            '\\' => o.push_str("\\\\"),
            c if (c as u32) < 0x20 => o.push_str(&format!("\\u{:04x}", c as u32)),
            c => o.push(c),
        }
    }
    o.push('"');
    o
}

/// Poll `bus` until a frame arrives or `timeout_ms` passes.
fn recv_frame(
    bus: &mut SocketCanBus,
    timeout_ms: u64,
) -> Result<Option<vscreen_can::Received>, BusError> {
    let t0 = Instant::now();
    loop {
        match bus.try_recv()? {
            Some(Rx::Frame(r)) => return Ok(Some(r)),
            Some(Rx::Event(_)) => continue,
            None if t0.elapsed().as_millis() as u64 >= timeout_ms => return Ok(None),
            None => std::thread::yield_now(),
        }
    }
}

fn run(iface: &str, c: &mut Checks) -> Result<Vec<(String, String)>, BusError> {
    let mut measured = Vec::new();
    let clock = MonotonicClock;

    match SocketCanBus::open("vcan9") {
        Err(e @ BusError::Io { .. }) => {
            let msg = e.to_string();
            c.check(
                "missing interface is a typed error naming it",
                msg.contains("vcan9"),
                msg,
            )
        }
        Err(e) => c.check(
            "missing interface is a typed error naming it",
            false,
            format!("other error: {e}"),
        ),
        Ok(_) => c.check(
            "missing interface is a typed error naming it",
            false,
            "vcan9 opened".into(),
        ),
    }

    let mut a = SocketCanBus::open(iface)?;
    let mut b = SocketCanBus::open(iface)?;
    c.check(
        "kernel receive timestamps enabled",
        a.kernel_timestamps() && b.kernel_timestamps(),
        format!("a: {}, b: {}", a.kernel_timestamps(), b.kernel_timestamps()),
    );

    let t0 = Instant::now();
    let empty = b.try_recv()?;
    let dt_us = t0.elapsed().as_micros();
    c.check(
        "try_recv on an empty socket returns None at once",
        empty.is_none(),
        format!("{empty:?} in {dt_us} us"),
    );

    // Ordered delivery of every frame kind.
    let sent = order_frames();
    for f in &sent {
        a.try_send(f)?;
    }
    let mut got = Vec::new();
    let mut stamps = Vec::new();
    while got.len() < sent.len() {
        match recv_frame(&mut b, 2000)? {
            Some(r) => {
                got.push(r.frame);
                stamps.push(r.timestamp_ns);
            }
            None => break,
        }
    }
    let first_diff = sent.iter().zip(&got).position(|(s, g)| s != g);
    c.check(
        "every frame kind delivered in order, unchanged",
        got.len() == sent.len() && first_diff.is_none(),
        format!(
            "{} sent, {} received, first difference at {:?}",
            sent.len(),
            got.len(),
            first_diff
        ),
    );
    let now = clock.now_ns();
    let monotone = stamps.windows(2).all(|w| w[1] >= w[0]);
    let max_age_ms = stamps
        .iter()
        .map(|&s| now.saturating_sub(s))
        .max()
        .unwrap_or(0) as f64
        / 1e6;
    c.check(
        "receive timestamps ordered and on the bus clock's axis",
        monotone && max_age_ms < 2000.0 && stamps.iter().all(|&s| s <= now),
        format!("monotone {monotone}, oldest {max_age_ms:.1} ms before now"),
    );
    let own = a.try_recv()?;
    c.check(
        "own frames are not received",
        own.is_none(),
        format!("{own:?}"),
    );

    // Latency: one frame in flight at a time.
    let mut lat_us = Vec::with_capacity(LATENCY_SAMPLES);
    let mut stamp_outside = 0u32;
    for i in 0..LATENCY_SAMPLES as u32 {
        let f = Frame::new(CanId::Standard(0x400), &i.to_le_bytes()).unwrap();
        let t_send = clock.now_ns();
        a.try_send(&f)?;
        match recv_frame(&mut b, 1000)? {
            Some(r) if r.frame == f => {
                let t_recv = clock.now_ns();
                lat_us.push((t_recv - t_send) as f64 / 1e3);
                // The kernel stamp must fall between the send and the read.
                if r.timestamp_ns + 1_000_000 < t_send || r.timestamp_ns > t_recv {
                    stamp_outside += 1;
                }
            }
            other => {
                c.check(
                    "latency frames arrive",
                    false,
                    format!("frame {i}: {other:?}"),
                );
                break;
            }
        }
    }
    lat_us.sort_by(|x, y| x.partial_cmp(y).unwrap());
    if !lat_us.is_empty() {
        let p =
            |q: f64| lat_us[((q * lat_us.len() as f64).ceil() as usize).clamp(1, lat_us.len()) - 1];
        measured.push(("latency_us_p50".into(), format!("{:.1}", p(0.5))));
        measured.push(("latency_us_p99".into(), format!("{:.1}", p(0.99))));
        measured.push((
            "latency_us_max".into(),
            format!("{:.1}", lat_us[lat_us.len() - 1]),
        ));
        c.check(
            "latency frames arrive",
            lat_us.len() == LATENCY_SAMPLES,
            format!("{} of {LATENCY_SAMPLES}", lat_us.len()),
        );
        c.check(
            "kernel stamp between send and read",
            stamp_outside == 0,
            format!(
                "{stamp_outside} of {} stamps outside [send - 1 ms, read]",
                lat_us.len()
            ),
        );
    }

    // Flood without reading: back-pressure or delivery, never an I/O error.
    let mut full = 0u32;
    let mut io_error = None;
    for i in 0..FLOOD_FRAMES {
        let f = Frame::new(CanId::Standard(0x500), &i.to_le_bytes()).unwrap();
        match a.try_send(&f) {
            Ok(()) => {}
            Err(BusError::TxQueueFull) => full += 1,
            Err(e) => {
                io_error = Some(e.to_string());
                break;
            }
        }
    }
    let mut flood_rx = 0u32;
    let mut overflow_events = 0u32;
    while let Some(rx) = b.try_recv()? {
        match rx {
            Rx::Frame(r) if r.frame.id() == CanId::Standard(0x500) => flood_rx += 1,
            Rx::Event(BusEvent::RxOverflow) => overflow_events += 1,
            _ => {}
        }
    }
    // The kernel reports receive-queue drops with the next frame queued after them
    // (SO_RXQ_OVFL: the socket's drop counter as of that frame's enqueue), so one more
    // frame after the drain carries the count of everything the flood lost.
    let reporter = Frame::new(CanId::Standard(0x501), &[0x0F]).unwrap();
    a.try_send(&reporter)?;
    let mut reporter_seen = false;
    let t_rep = Instant::now();
    while t_rep.elapsed().as_millis() < 2000 {
        match b.try_recv()? {
            Some(Rx::Frame(r)) if r.frame == reporter => reporter_seen = true,
            Some(Rx::Frame(r)) if r.frame.id() == CanId::Standard(0x500) => flood_rx += 1,
            Some(Rx::Event(BusEvent::RxOverflow)) => overflow_events += 1,
            Some(_) => {}
            None if reporter_seen => break,
            None => std::thread::yield_now(),
        }
    }
    let sent_ok = FLOOD_FRAMES - full;
    let dropped = b.stats().rx_dropped;
    measured.push(("flood_sent".into(), sent_ok.to_string()));
    measured.push(("flood_tx_queue_full".into(), full.to_string()));
    measured.push(("flood_received".into(), flood_rx.to_string()));
    measured.push(("flood_rx_dropped".into(), dropped.to_string()));
    measured.push((
        "flood_rx_overflow_events".into(),
        overflow_events.to_string(),
    ));
    measured.push(("flood_rx_events".into(), b.stats().events.to_string()));
    c.check(
        "flood: back-pressure counted, no I/O error",
        io_error.is_none() && a.stats().tx_queue_full == full as u64,
        format!(
            "{FLOOD_FRAMES} attempted, {full} TxQueueFull, {flood_rx} read back; error {io_error:?}; stats {:?}",
            a.stats()
        ),
    );
    c.check(
        "receive-drop reporting (SO_RXQ_OVFL) enabled",
        b.rx_drop_reporting(),
        format!("rx_drop_reporting {}", b.rx_drop_reporting()),
    );
    c.check(
        "flood: every frame received or counted in rx_dropped",
        reporter_seen
            && u64::from(flood_rx) + dropped == u64::from(sent_ok)
            && (dropped == 0 || overflow_events > 0),
        format!(
            "{sent_ok} sent, {flood_rx} received, rx_dropped {dropped}, {overflow_events} RxOverflow \
             events, reporter frame seen {reporter_seen}; stats {:?}",
            b.stats()
        ),
    );
    Ok(measured)
}

fn main() {
    let iface = std::env::args()
        .nth(1)
        .unwrap_or_else(|| "vcan0".to_string());
    let mut c = Checks { items: Vec::new() };
    let measured = match run(&iface, &mut c) {
        Ok(m) => m,
        Err(e) => {
            c.check("bus operations succeed", false, e.to_string());
            Vec::new()
        }
    };
    let ok = !c.items.is_empty() && c.items.iter().all(|(_, ok, _)| *ok);
    let checks: Vec<String> = c
        .items
        .iter()
        .map(|(n, ok, d)| {
            format!(
                "{{\"check\":{},\"ok\":{ok},\"detail\":{}}}",
                json_str(n),
                json_str(d)
            )
        })
        .collect();
    let meas: Vec<String> = measured
        .iter()
        .map(|(k, v)| format!("{}:{}", json_str(k), v))
        .collect();
    println!(
        "{{\"ok\":{ok},\"checks\":[{}],\"measured\":{{{}}}}}",
        checks.join(","),
        meas.join(",")
    );
    std::process::exit(if ok { 0 } else { 1 });
}
