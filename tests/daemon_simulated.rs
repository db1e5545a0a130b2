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
    assert_eq!(s.stop_confirmed, Some(true), "the drive confirmed IDLE");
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
        s.plant_ticks.abs_diff(s.ticks + before + 5) <= 1,
        "plant {} ticks vs loop {}",
        s.plant_ticks,
        s.ticks
    );
    let bus = s.bus.expect("bus counters in simulated time");
    assert!(bus.consistent, "frames sent = received + dropped: {bus:?}");
    assert!(bus.daemon_tx > s.ticks && bus.drive_tx > s.ticks, "{bus:?}");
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
    // Issue 11 item 4: the capture ends after the stop's confirmation: the drive's
    // last heartbeat on it (node 0: id 001, byte 4 the axis state) reports IDLE (1).
    assert_eq!(s.stop_confirmed, Some(true));
    let last_hb = lines
        .iter()
        .rev()
        .find_map(|l| l.split_whitespace().nth(2)?.strip_prefix("001#"))
        .expect("no heartbeat in the capture");
    assert_eq!(&last_hb[8..10], "01", "last heartbeat {last_hb}");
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

/// Issue 11 item 2's acceptance: a drive that has counted 1e7 turns (23 days at
/// 5 Hz), where a linear float32 Pos_Estimate has a resolution of one whole turn.
/// With the 0.6 circular mapping the drive's value stays in [0, 1) turn and the
/// daemon counts the turns itself: the angle error against the plant's true crank
/// angle stays within 0.01 rad on every tick of the hold, and the speed is held.
#[test]
fn crank_angle_stays_exact_after_1e7_drive_turns() {
    let s = run_demo(&Args {
        drive_start_turns: 1e7,
        ..simulated(8.0)
    })
    .expect("simulated demo at 1e7 turns");
    eprintln!("estimator at 1e7 turns: {:?}", s.estimator);
    assert!(s.faults.is_empty(), "faults: {:?}", s.faults);
    assert!(s.tracking_rms_percent <= 1.0, "{}", s.tracking_rms_percent);
    assert!(s.estimator.samples > 3000, "{:?}", s.estimator);
    assert!(s.estimator.angle_error_max_rad <= 0.01, "{:?}", s.estimator);
    // The same as a drive that starts at zero: nothing degraded.
    let z = run_demo(&simulated(8.0)).expect("simulated demo at 0 turns");
    assert!(
        (s.estimator.angle_error_rms_rad - z.estimator.angle_error_rms_rad).abs() < 1e-4,
        "{:?} vs {:?}",
        s.estimator,
        z.estimator
    );
}

/// Issue 11 item 2 on firmware 0.5.x, the acceptance run (`vscreen demo --simulated
/// --protocol 0.5 --drive-start-turns 1e7 --seconds 20`): fw-v0.5.6 sends the linear
/// float32 Pos_Estimate (`can_simple.cpp:241`, whole turns only at 1e7 turns), so the
/// daemon takes the crank angle from Get_Encoder_Count's exact counts (`:262-272`;
/// `shadow_count` wrapped as int32 many times by then) and only the velocity from the
/// estimates. Angle error within 0.01 rad on every hold tick, speed held, no fault, and
/// nothing degraded against a drive that starts at zero.
#[test]
fn protocol_0_5_crank_angle_from_the_exact_counts_after_1e7_drive_turns() {
    let on_0_5 = |turns: f64| Args {
        protocol: "0.5".into(),
        drive_start_turns: turns,
        ..simulated(20.0)
    };
    let s = run_demo(&on_0_5(1e7)).expect("simulated demo on 0.5 at 1e7 turns");
    eprintln!(
        "0.5 at 1e7 turns: estimator {:?}, tracking {} %",
        s.estimator, s.tracking_rms_percent
    );
    assert!(s.faults.is_empty(), "faults: {:?}", s.faults);
    assert!(s.tracking_rms_percent <= 1.0, "{}", s.tracking_rms_percent);
    assert!(s.estimator.samples > 10_000, "{:?}", s.estimator);
    assert!(s.estimator.angle_error_max_rad <= 0.01, "{:?}", s.estimator);
    let z = run_demo(&on_0_5(0.0)).expect("simulated demo on 0.5 at 0 turns");
    assert!(
        (s.estimator.angle_error_rms_rad - z.estimator.angle_error_rms_rad).abs() < 1e-4,
        "{:?} vs {:?}",
        s.estimator,
        z.estimator
    );
}
