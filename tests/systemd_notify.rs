//! Plays systemd's side of the notify protocol: a datagram socket named in
//! NOTIFY_SOCKET, WATCHDOG_USEC set. READY=1 comes only once the loop ticks;
//! WATCHDOG=1 pings come while the tick counter advances and stop when it
//! stalls; STOPPING=1 at the end.
//!
//! One test function: the notifier reads the process environment, which a
//! second concurrent test would race on.

use std::os::unix::net::UnixDatagram;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use vscreen::operator::notify;

/// Receives one notification, or None within `timeout`.
fn recv(sock: &UnixDatagram, timeout: Duration) -> Option<String> {
    sock.set_read_timeout(Some(timeout)).unwrap();
    let mut buf = [0u8; 4096];
    match sock.recv(&mut buf) {
        Ok(n) => Some(String::from_utf8_lossy(&buf[..n]).into_owned()),
        Err(_) => None,
    }
}

fn drain(sock: &UnixDatagram) {
    while recv(sock, Duration::from_millis(1)).is_some() {}
}

#[test]
fn systemd_sees_ready_then_pings_only_while_the_loop_ticks() {
    let dir = std::env::temp_dir().join(format!("vscreen-notify-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("notify.sock");
    let systemd = UnixDatagram::bind(&path).unwrap();
    // a 100 ms watchdog: the feeder checks the counter every 50 ms
    std::env::set_var("NOTIFY_SOCKET", &path);
    std::env::set_var("WATCHDOG_USEC", "100000");
    std::env::set_var("WATCHDOG_PID", std::process::id().to_string());
    assert_eq!(notify::watchdog_interval(), Some(Duration::from_millis(50)));

    let ticks = Arc::new(AtomicU64::new(0));
    let ticking = Arc::new(AtomicBool::new(false));
    let quit = Arc::new(AtomicBool::new(false));
    let ticker = {
        let (t, on, q) = (Arc::clone(&ticks), Arc::clone(&ticking), Arc::clone(&quit));
        std::thread::spawn(move || {
            while !q.load(Ordering::SeqCst) {
                if on.load(Ordering::SeqCst) {
                    t.fetch_add(1, Ordering::SeqCst);
                }
                std::thread::sleep(Duration::from_millis(1));
            }
        })
    };
    let read_ticks = {
        let t = Arc::clone(&ticks);
        move || t.load(Ordering::SeqCst)
    };

    // the loop is not ticking yet: no READY
    let err = notify::ready_when_ticking(&read_ticks, Duration::from_millis(100)).unwrap_err();
    assert!(err.to_string().contains("did not start ticking"), "{err}");
    assert_eq!(
        recv(&systemd, Duration::from_millis(50)),
        None,
        "READY sent before the loop ticked"
    );

    // the loop ticks: READY=1
    ticking.store(true, Ordering::SeqCst);
    notify::ready_when_ticking(&read_ticks, Duration::from_secs(5)).unwrap();
    assert_eq!(
        recv(&systemd, Duration::from_secs(5)).as_deref(),
        Some("READY=1\n")
    );

    // pings while ticking
    let dog = notify::spawn_watchdog(read_ticks.clone())
        .unwrap()
        .expect("watchdog on");
    for i in 0..3 {
        assert_eq!(
            recv(&systemd, Duration::from_secs(5)).as_deref(),
            Some("WATCHDOG=1\n"),
            "ping {i}"
        );
    }

    // the loop stalls: after at most one ping already in flight, silence
    ticking.store(false, Ordering::SeqCst);
    std::thread::sleep(Duration::from_millis(120));
    drain(&systemd);
    let pings_at_stall = dog.pings();
    assert_eq!(
        recv(&systemd, Duration::from_millis(400)),
        None,
        "pinged while the loop was stalled"
    );
    assert_eq!(dog.pings(), pings_at_stall);

    // it resumes: pings resume
    ticking.store(true, Ordering::SeqCst);
    assert_eq!(
        recv(&systemd, Duration::from_secs(5)).as_deref(),
        Some("WATCHDOG=1\n")
    );

    // shutdown: the feeder stops, STOPPING=1 is sent
    drop(dog);
    drain(&systemd);
    notify::stopping().unwrap();
    assert_eq!(
        recv(&systemd, Duration::from_secs(5)).as_deref(),
        Some("STOPPING=1\n")
    );
    let t0 = Instant::now();
    assert_eq!(
        recv(&systemd, Duration::from_millis(200)),
        None,
        "pings after the feeder was dropped"
    );
    assert!(t0.elapsed() >= Duration::from_millis(150));

    // a watchdog meant for another pid is not ours
    std::env::set_var("WATCHDOG_PID", "1");
    assert_eq!(notify::watchdog_interval(), None);

    quit.store(true, Ordering::SeqCst);
    ticker.join().unwrap();
    let _ = std::fs::remove_dir_all(&dir);
}
