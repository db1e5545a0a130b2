//! The demo path in real time for a few seconds: the plant and the daemon on the
//! in-process bus on the monotonic clock. Asserts only what is robust on a shared
//! machine: no fault, the screen back at Idle, every deadline accounted for
//! (ticked or counted as an overrun) within 1 %, and most of them ticked
//! (jitter figures are reported, not asserted: they belong to the benchmark and
//! the demo's summary).

use vscreen::app::demo::{run_demo, Args};
use vscreen::control::safety::SafetyState;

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
    // Every deadline of the run is accounted for, within 1 %: either it was ticked or
    // it was counted as a missed deadline and skipped (no drift, no catch-up burst).
    let accounted = (s.ticks + s.overruns) as f64;
    assert!(
        (accounted - expected).abs() <= 0.01 * expected,
        "{} ticks + {} overruns, expected {}",
        s.ticks,
        s.overruns,
        s.expected_ticks
    );
    // And the ticks themselves: within 1 % of the schedule on a quiet machine. This
    // machine is a VM whose host steals CPU (a bare SCHED_FIFO sleeper here sees
    // p99 0.9-1.5 ms, max 2.5-21 ms of wake-up lateness when the host is busy).
    // Measured on 2026-12-14: 99.7 % ticked on a quiet host, 91.7-92.8 % alone on a
    // busy one (21 % steal), 88 % beside other tests. So the robust bound is 80 %,
    // still far above what a loop that cannot keep up would reach; the measured
    // figure is printed above.
    assert!(
        s.ticks as f64 >= 0.80 * expected,
        "{} ticks, expected {}",
        s.ticks,
        s.expected_ticks
    );
    assert!(s.frames_rx > 0 && s.frames_tx > s.ticks);
    // Issue 14 item 1: with SCHED_FIFO the demo locks its memory, as `cyclictest -m`
    // does, and then nothing in the loop faults a page in after the warm-up (the
    // stop's path included). Without the privilege the summary says why not.
    let faults = s.loop_page_faults_after_warmup;
    eprintln!("loop page faults after warm-up: {faults:?}");
    if s.rt.iter().any(|l| l.starts_with("memory: locked")) {
        assert_eq!(faults, Some(0), "rt {:?}", s.rt);
    } else {
        assert!(
            s.rt.iter()
                .any(|l| l.contains("SCHED_FIFO refused") || l.starts_with("memory: not locked")),
            "neither locked nor said why: {:?}",
            s.rt
        );
    }
}
