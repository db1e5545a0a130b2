//! Virtual-bus delivery latency between two threads (target: p99 < 20 us).
//!
//! Two measurements:
//! 1. criterion: round trip loop -> plant -> loop (one frame each way, both threads
//!    busy-polling), reported as criterion's usual statistics;
//! 2. one-way latency percentiles: a sender thread stamps each frame (the received
//!    `timestamp_ns` is the send time on the bus clock when no bitrate model is set), a
//!    receiver thread busy-polls and records `now - timestamp`. Printed as p50/p99/p99.9/max.
//!
//! Both threads spin; on a loaded 2-core machine the tail is dominated by preemption, so
//! the percentiles are printed with the sample count to judge them.
//!
//! The sleeping-receiver runs compare, in the same process and minute, the bus's own
//! wake-up path (spin `rx_spin_ns`, then park on a futex), the park path alone
//! (`rx_spin_ns = 0`), and the path the bus used before (crossbeam's blocking
//! `recv_timeout` on a bare channel, which is what `VbusEndpoint::recv_timeout` called).

use criterion::{criterion_group, Criterion};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;
use vscreen_can::bus::Rx;
use vscreen_can::vbus::{VbusConfig, VirtualBus};
use vscreen_can::{CanBus, CanId, Clock, Frame, MonotonicClock};

fn round_trip(c: &mut Criterion) {
    let bus = VirtualBus::new(VbusConfig::default(), MonotonicClock);
    let mut master = bus.endpoint("loop");
    let mut plant = bus.endpoint("plant");
    let stop = Arc::new(AtomicBool::new(false));
    let stop2 = stop.clone();
    let echo = std::thread::spawn(move || {
        while !stop2.load(Ordering::Relaxed) {
            if let Ok(Some(Rx::Frame(r))) = plant.try_recv() {
                let _ = plant.try_send(&r.frame);
            } else {
                std::hint::spin_loop();
            }
        }
    });
    let f = Frame::new(CanId::Standard(0x00E), &[0, 0, 0, 0x3F]).unwrap();
    {
        // The bus's own cost, no scheduler in the way: send on one endpoint, receive on
        // another, same thread.
        let bus = VirtualBus::new(VbusConfig::default(), MonotonicClock);
        let mut a = bus.endpoint("a");
        let mut b2 = bus.endpoint("b");
        c.bench_function("vbus send + receive, same thread", |b| {
            b.iter(|| {
                a.try_send(&f).unwrap();
                b2.try_recv().unwrap()
            })
        });
    }
    {
        // The same with simulated time: separates the bus's own work from clock_gettime.
        let bus = VirtualBus::new(VbusConfig::default(), vscreen_can::SimClock::new());
        let mut a = bus.endpoint("a");
        let mut b2 = bus.endpoint("b");
        c.bench_function("vbus send + receive, same thread, SimClock", |b| {
            b.iter(|| {
                a.try_send(&f).unwrap();
                b2.try_recv().unwrap()
            })
        });
        c.bench_function("MonotonicClock::now_ns", |b| {
            b.iter(|| MonotonicClock.now_ns())
        });
    }
    c.bench_function("vbus round trip between two threads", |b| {
        b.iter(|| {
            master.try_send(&f).unwrap();
            loop {
                if let Ok(Some(Rx::Frame(_))) = master.try_recv() {
                    break;
                }
                std::hint::spin_loop();
            }
        })
    });
    stop.store(true, Ordering::Relaxed);
    echo.join().unwrap();
}

fn report(what: &str, mut lat: Vec<u64>, dropped: u64) {
    lat.sort_unstable();
    let p = |q: f64| lat[((lat.len() as f64 - 1.0) * q) as usize] as f64 / 1e3;
    println!(
        "vbus one-way latency, {what}: p50 {:.2} us, p99 {:.2} us, p99.9 {:.2} us, \
         max {:.2} us ({} received, {dropped} dropped by a full queue)",
        p(0.5),
        p(0.99),
        p(0.999),
        *lat.last().unwrap_or(&0) as f64 / 1e3,
        lat.len()
    );
}

/// Try to make the calling thread SCHED_FIFO (as the daemon's loop thread would be); true if
/// the kernel allowed it.
fn try_fifo(prio: i32) -> bool {
    let param = libc::sched_param {
        sched_priority: prio,
    };
    // SAFETY: plain syscall on the calling thread (pid 0) with a valid param.
    unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) == 0 }
}

/// How the receiving thread waits for the next frame.
#[derive(Clone, Copy, PartialEq)]
enum Wait {
    /// Busy-poll `try_recv`.
    Spin,
    /// `VbusEndpoint::recv_timeout` with the given `rx_spin_ns`.
    Vbus(u64),
    /// The previous implementation: crossbeam's blocking `recv_timeout` on a bare channel.
    Crossbeam,
}

/// One-way latency of one frame every `period_ns`. With a sleeping `wait` the sender sleeps
/// to absolute deadlines (the daemon's shape: the loop thread ticks, a plant thread waits
/// for commands); with `Wait::Spin` both spin.
fn one_way_percentiles(n: usize, period_ns: u64, wait: Wait, fifo: bool) {
    let clock = MonotonicClock;
    let spin_ns = match wait {
        Wait::Vbus(s) => s,
        _ => 0,
    };
    let bus = VirtualBus::new(
        VbusConfig {
            rx_spin_ns: spin_ns,
            ..VbusConfig::default()
        },
        clock,
    );
    let tx = bus.endpoint("loop");
    let mut rx = bus.endpoint("plant");
    let (cb_tx, cb_rx) = crossbeam_channel::bounded::<u64>(1024);
    let done = Arc::new(AtomicBool::new(false));
    let done2 = done.clone();
    let receiver = std::thread::spawn(move || {
        let rt = fifo && try_fifo(50);
        let mut lat = Vec::with_capacity(n);
        loop {
            let stamp = match wait {
                Wait::Spin => match rx.try_recv() {
                    Ok(Some(Rx::Frame(r))) => Some(r.timestamp_ns),
                    _ => None,
                },
                Wait::Vbus(_) => match rx.recv_timeout(Duration::from_millis(50)) {
                    Ok(Some(Rx::Frame(r))) => Some(r.timestamp_ns),
                    _ => None,
                },
                Wait::Crossbeam => cb_rx.recv_timeout(Duration::from_millis(50)).ok(),
            };
            match stamp {
                Some(t) => lat.push(clock.now_ns() - t),
                // Sender finished and the queue is drained: frames lost to a full queue
                // (receiver preempted) are counted, not waited for.
                None if done2.load(Ordering::Acquire) => break,
                None => std::hint::spin_loop(),
            }
        }
        (lat, rx.stats().rx_dropped, rt)
    });
    let f = Frame::new(CanId::Standard(0x009), &[0; 8]).unwrap();
    let sender_rt = std::thread::spawn(move || {
        let rt = fifo && try_fifo(60);
        let mut tx = tx;
        let t0 = clock.now_ns() + 1_000_000;
        for i in 0..n as u64 {
            let deadline = t0 + i * period_ns;
            if wait == Wait::Spin {
                while clock.now_ns() < deadline {
                    std::hint::spin_loop();
                }
            } else {
                clock.sleep_until(vscreen_can::MonotonicNs::from_ns(deadline));
            }
            if wait == Wait::Crossbeam {
                let _ = cb_tx.try_send(clock.now_ns());
            } else {
                tx.try_send(&f).unwrap();
            }
        }
        rt
    })
    .join()
    .unwrap();
    std::thread::sleep(Duration::from_millis(10));
    done.store(true, Ordering::Release);
    let (lat, dropped, receiver_rt) = receiver.join().unwrap();
    let how = match wait {
        Wait::Spin => "spinning threads".to_string(),
        Wait::Vbus(0) => "sleeping threads, vbus park only".to_string(),
        Wait::Vbus(s) => format!("sleeping threads, vbus spin {} us then park", s / 1000),
        Wait::Crossbeam => "sleeping threads, crossbeam recv_timeout (before)".to_string(),
    };
    let what = format!(
        "{how} ({}), one frame every {} us",
        if sender_rt && receiver_rt {
            "SCHED_FIFO"
        } else {
            "SCHED_OTHER"
        },
        period_ns / 1000
    );
    report(&what, lat, dropped);
}

criterion_group! {
    name = benches;
    config = Criterion::default().measurement_time(Duration::from_secs(3));
    targets = round_trip
}

fn main() {
    benches();
    Criterion::default().configure_from_args().final_summary();
    // Skip the percentile run when cargo test builds/runs benches in test mode.
    if !std::env::args().any(|a| a == "--test" || a == "--list") {
        let spin = VbusConfig::default().rx_spin_ns;
        // The daemon's configuration: real-time priority, sleeping between ticks. (Spinning
        // threads are never made SCHED_FIFO here: on 2 shared cores they would starve the
        // machine.) A frame every 100 us: longer than the spin, so each frame meets a
        // parked receiver; every 40 us: within the spin.
        for fifo in [true, false] {
            for period_ns in [100_000, 40_000] {
                for wait in [Wait::Crossbeam, Wait::Vbus(0), Wait::Vbus(spin)] {
                    one_way_percentiles(20_000, period_ns, wait, fifo);
                }
            }
        }
        one_way_percentiles(200_000, 10_000, Wait::Spin, false);
    }
}
