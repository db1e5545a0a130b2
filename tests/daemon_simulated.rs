//! `vscreen demo --simulated`: the same controller, loop and plant as the
//! real-time demo, in lock-step simulated time on one thread. Deterministic, so
//! the assertions are exact where real time can only bound them: every deadline
//! ticked, none overrun, the same result twice.

use vscreen::app::demo::{run_demo, Args, DRIVE_UP_BEFORE_DAEMON_S};
use vscreen::control::safety::SafetyState;

fn simulated(seconds: f64) -> Args {
    Args {
        seconds,
        simulated: true,
        ..Args::default()
    }
}

#[test]
fn simulated_demo_holds_speed_and_accounts_for_every_tick() {
    let s = run_demo(&simulated(12.0)).expect("simulated demo");
    eprintln!(
        "simulated demo: {:.1} s in {:.2} s wall (x{:.1}), RMS {:.3} %",
        s.duration_s, s.wall_s, s.real_time_factor, s.tracking_rms_percent
    );
    assert_eq!(s.clock, "simulated");
    assert!(s.faults.is_empty(), "faults: {:?}", s.faults);
    assert_eq!(s.final_state, SafetyState::Idle);
    // The same speed-hold acceptance as the closed-loop tests.
    assert!(
        s.tracking_rms_percent <= 1.0,
        "tracking RMS {:.3} %",
        s.tracking_rms_percent
    );
    // Simulated time never runs late: every deadline is ticked, none skipped.
    assert_eq!(s.overruns, 0);
    assert_eq!(s.ticks, s.expected_ticks);
    // The run ends after the stop ramp, before --seconds + the hard-deadline grace.
    assert!(
        s.duration_s > 10.0 && s.duration_s <= 12.0 + 5.0,
        "{}",
        s.duration_s
    );
    // The plant was serviced once per 1 ms across the whole run, and before it while
    // the drive was up alone (plus its first tick).
    let before = (DRIVE_UP_BEFORE_DAEMON_S * 1e3) as u64;
    assert!(
        s.plant_ticks.abs_diff(s.ticks + before) <= 1,
        "plant {} ticks vs loop {}",
        s.plant_ticks,
        s.ticks
    );
    assert!(s.wall_s > 0.0 && s.real_time_factor.is_finite() && s.real_time_factor > 0.0);
    assert!(
        (s.real_time_factor - s.duration_s / s.wall_s).abs() < 1e-9 * s.real_time_factor,
        "real_time_factor is simulated s per wall s"
    );
}

#[test]
fn simulated_demo_is_deterministic() {
    let a = run_demo(&simulated(4.0)).expect("run a");
    let b = run_demo(&simulated(4.0)).expect("run b");
    assert_eq!(a.ticks, b.ticks);
    assert_eq!((a.frames_tx, a.frames_rx), (b.frames_tx, b.frames_rx));
    assert_eq!(
        a.tracking_rms_rad_s.to_bits(),
        b.tracking_rms_rad_s.to_bits()
    );
    assert_eq!(a.torque_max_nm.to_bits(), b.torque_max_nm.to_bits());
}

#[test]
fn simulated_demo_capture_is_candump_in_simulated_time() {
    let dir = std::env::temp_dir().join(format!("vscreen-simcap-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("run.log");
    let args = Args {
        capture: Some(path.clone()),
        ..simulated(4.0)
    };
    let s = run_demo(&args).expect("simulated demo with capture");
    let text = std::fs::read_to_string(&path).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines.len() as u64, s.captured_frames);
    // Everything the controller sent and received is on the capture (and the telemetry).
    assert!(s.captured_frames >= s.frames_tx + s.frames_rx, "{s:?}");
    // candump -L stamps: "(sec.usec) vcan0 ID#DATA", spanning the simulated run and
    // the time the drive was up before the daemon started.
    let stamp = |l: &str| -> f64 { l[1..l.find(')').unwrap()].parse().unwrap() };
    let span = stamp(lines[lines.len() - 1]) - stamp(lines[0]);
    assert!(
        (span - s.duration_s - DRIVE_UP_BEFORE_DAEMON_S).abs() < 0.05,
        "capture spans {span} s, run {} s",
        s.duration_s
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// Issue 11 item 1's acceptance, in simulated time: the whole stack on 0.5.x. The
/// drive has been up unattended for DRIVE_UP_BEFORE_DAEMON_S (> its 50 ms watchdog
/// timeout), so it shows WATCHDOG_TIMER_EXPIRED in IDLE when the daemon starts
/// (fw-v0.5.6 `main.cpp:416`); the daemon clears it once before arming and holds
/// the speed without a fault.
#[test]
fn protocol_0_5_drive_with_its_boot_watchdog_error_is_brought_up() {
    let s = run_demo(&Args {
        protocol: "0.5".into(),
        ..simulated(8.0)
    })
    .expect("simulated demo on 0.5");
    assert_eq!(s.protocol, "0.5");
    assert!(s.faults.is_empty(), "faults: {:?}", s.faults);
    assert_eq!(s.final_state, SafetyState::Idle);
    assert!(s.tracking_rms_percent <= 1.0, "{}", s.tracking_rms_percent);
    assert_eq!(
        s.drive_watchdog_expiries, 1,
        "the drive latched it once, at boot"
    );
    assert_eq!(s.drive_watchdog_clears, 1, "and the daemon cleared it once");
    // On 0.6 (watchdog checked in closed loop only) there is nothing to clear.
    let s = run_demo(&simulated(8.0)).expect("simulated demo on 0.6");
    assert_eq!((s.drive_watchdog_expiries, s.drive_watchdog_clears), (0, 0));
    assert!(s.faults.is_empty(), "faults: {:?}", s.faults);
}
