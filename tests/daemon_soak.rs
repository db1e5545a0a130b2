//! Issue 11 item 6: the soak. One simulated hour of `vscreen demo --simulated` at
//! the default speed-hold (3 Hz), the drive having counted 1e7 turns before it
//! starts. Too long for a debug build (about 20 min of wall time here), so it is
//! `#[ignore]`d in the everyday suite and run by `.ci/run` in release:
//! `cargo test --release -p vscreen --test daemon_soak -- --ignored`.
//! It also holds the demo's memory to issue 14 item 5 (RSS < 10 MiB) over the whole
//! run: this test process does nothing else, so its peak RSS (VmHWM) is the run's.

use vscreen::app::demo::{run_demo, Args, DRIVE_UP_BEFORE_DAEMON_S};
use vscreen::control::safety::SafetyState;

#[test]
#[ignore = "one simulated hour: run in release (.ci/run does)"]
fn one_simulated_hour_at_the_default_speed_hold() {
    let seconds = std::env::var("VSCREEN_SOAK_SECONDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(3600.0);
    let s = run_demo(&Args {
        seconds,
        simulated: true,
        drive_start_turns: 1e7,
        ..Args::default()
    })
    .expect("soak run");
    eprintln!(
        "soak: {:.0} s simulated in {:.1} s wall (x{:.1}); tracking RMS {:.3} %, max {:.3} rad/s; \
         angle error max {:.4} rad, RMS {:.4} rad; ticks {} of {}; bus {:?}; stop confirmed {:?}; RSS {} KiB, peak {} KiB",
        s.duration_s,
        s.wall_s,
        s.real_time_factor,
        s.tracking_rms_percent,
        s.tracking_max_rad_s,
        s.estimator.angle_error_max_rad,
        s.estimator.angle_error_rms_rad,
        s.ticks,
        s.expected_ticks,
        s.bus,
        s.stop_confirmed,
        s.rss_kib,
        s.rss_peak_kib
    );
    assert!(s.faults.is_empty(), "faults: {:?}", s.faults);
    assert_eq!(s.final_state, SafetyState::Idle);
    assert_eq!(s.stop_confirmed, Some(true));
    assert!(s.duration_s >= seconds - 5.0, "{}", s.duration_s);
    // Speed held, angle exact, over the whole hold.
    assert!(s.tracking_rms_percent <= 1.0, "{}", s.tracking_rms_percent);
    assert!(s.estimator.angle_error_max_rad <= 0.01, "{:?}", s.estimator);
    assert!(s.estimator.samples as f64 >= 0.9 * (seconds - 10.0) * 1000.0);
    // Every counter consistent: ticks = deadlines, frames sent = received + dropped.
    assert_eq!(s.ticks, s.expected_ticks);
    assert_eq!(s.overruns, 0);
    let before = (DRIVE_UP_BEFORE_DAEMON_S * 1e3) as u64;
    // The plant serviced every 1 ms: before the daemon, with it, and 5 ms after.
    assert!(
        s.plant_ticks.abs_diff(s.ticks + before + 5) <= 1,
        "{}",
        s.plant_ticks
    );
    let bus = s.bus.expect("bus counters in simulated time");
    assert!(bus.consistent, "{bus:?}");
    assert_eq!(bus.daemon_rx_dropped + bus.drive_rx_dropped, 0, "{bus:?}");
    assert_eq!(s.frames_rejected, 0);
    // Memory bounded however long the run: nothing grows with its length (before,
    // plot samples were kept without --plot: 17 MiB from 33 min on, 21.5 MiB a day).
    const RSS_LIMIT_KIB: u64 = 10 * 1024;
    assert!(s.rss_peak_kib > 0, "VmHWM unreadable");
    assert!(
        s.rss_peak_kib < RSS_LIMIT_KIB,
        "peak RSS {} KiB (now {} KiB)",
        s.rss_peak_kib,
        s.rss_kib
    );
}
