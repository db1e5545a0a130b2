//! The demo path in real time for a few seconds: the plant and the daemon on the
//! in-process bus on the monotonic clock. Asserts only what is robust on a shared
//! machine: no fault, the screen back at Idle, and the tick count within 1 % of
//! what the schedule calls for (jitter figures are reported, not asserted: they
//! belong to the benchmark and the demo's summary).

use vscreen::control::safety::SafetyState;
use vscreen::daemon::demo::{run_demo, Args};

#[test]
fn demo_runs_in_real_time_without_fault() {
    let args = Args {
        seconds: 4.0,
        target_hz: 2.0,
        ..Args::default()
    };
    let s = run_demo(&args).expect("demo failed to run");
    eprintln!(
        "real-time demo: {} ticks of {} expected, {} overruns, jitter p99 {:.1} us max {:.1} us, rt {:?}",
        s.ticks,
        s.expected_ticks,
        s.overruns,
        s.jitter.p99_ns as f64 * 1e-3,
        s.jitter.max_ns as f64 * 1e-3,
        s.rt
    );
    assert!(s.faults.is_empty(), "faults: {:?}", s.faults);
    assert_eq!(s.final_state, SafetyState::Idle);
    let expected = s.expected_ticks as f64;
    assert!(
        (s.ticks as f64 - expected).abs() <= 0.01 * expected,
        "{} ticks, expected {}",
        s.ticks,
        s.expected_ticks
    );
    assert!(s.frames_rx > 0 && s.frames_tx > s.ticks);
}
