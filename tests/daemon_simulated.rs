//! `vscreen demo --simulated`: the same controller, loop and plant as the
//! real-time demo, in lock-step simulated time on one thread. Deterministic, so
//! the assertions are exact where real time can only bound them: every deadline
//! ticked, none overrun, the same result twice.

use vscreen::app::demo::{run_demo, Args};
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
    // The plant was serviced once per 1 ms across the whole run (plus its first tick).
    assert!(
        s.plant_ticks.abs_diff(s.ticks) <= 1,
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
    // candump -L stamps: "(sec.usec) vcan0 ID#DATA", spanning the simulated run.
    let stamp = |l: &str| -> f64 { l[1..l.find(')').unwrap()].parse().unwrap() };
    let span = stamp(lines[lines.len() - 1]) - stamp(lines[0]);
    assert!(
        (span - s.duration_s).abs() < 0.05,
        "capture spans {span} s, run {} s",
        s.duration_s
    );
    std::fs::remove_dir_all(&dir).ok();
}
