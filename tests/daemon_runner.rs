//! The real-time runner on a simulated clock: graceful stop ends at Idle with
//! zero torque as the very last frame, and a late tick is counted as overruns and
//! re-anchored on the same phase instead of bursting.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use vscreen::can::cansimple::{self, AxisState, Message, ProtocolVersion};
use vscreen::can::{CanBus, Clock, MonotonicNs, Rx, SimClock};
use vscreen::control::core::Command;
use vscreen::control::profile::{ProfileLimits, TorqueProfile};
use vscreen::control::safety::SafetyState;
use vscreen::daemon::runner::{run_loop, StopControl};
use vscreen::daemon::sim::SimRig;

fn running_rig() -> SimRig {
    let mut r = SimRig::default_at(1000).unwrap();
    r.run_for(0.05, |_, _| {});
    let p = TorqueProfile::speed_hold(
        "hold",
        2.0,
        0.5,
        ProfileLimits {
            torque_nm: 0.5,
            speed_rad_s: 60.0,
        },
    );
    r.ctl.core_mut().apply_profile(p, 0).unwrap();
    r.ctl.inject_command(Command::Start);
    r.run_for(1.5, |_, _| {});
    assert_eq!(r.ctl.core().state(), SafetyState::Running);
    r
}

/// A simulated clock whose `now` jumps ahead once, at a chosen tick, as if the
/// loop thread had been preempted in the middle of a tick.
struct StallingClock {
    inner: SimClock,
    calls: AtomicU64,
    stall_at_call: u64,
    stall_ns: u64,
}

impl Clock for StallingClock {
    fn now(&self) -> MonotonicNs {
        let c = self.calls.fetch_add(1, Ordering::SeqCst);
        if c == self.stall_at_call {
            self.inner.advance_ns(self.stall_ns);
        }
        self.inner.now()
    }
    fn sleep_until(&self, deadline: MonotonicNs) {
        self.inner.sleep_until(deadline)
    }
}

#[test]
fn graceful_stop_ends_idle_with_zero_torque_last() {
    let mut r = running_rig();
    r.tapped();
    let t0 = r.clock.now_ns();
    let stop = StopControl {
        stop_at: Some(MonotonicNs::from_ns(t0 + 500_000_000)),
        ..StopControl::default()
    };
    let SimRig {
        clock,
        plant,
        ctl,
        bus,
        tap,
        ..
    } = &mut r;
    let dropped_before = tap.stats().rx_dropped;
    let mut cmds = Vec::new();
    let mut drain = |cmds: &mut Vec<Message>| {
        while let Ok(Some(item)) = tap.try_recv() {
            if let Rx::Frame(f) = item {
                if let Ok((_, m @ (Message::SetInputTorque { .. } | Message::SetAxisState(_)))) =
                    cansimple::decode(&f.frame, ProtocolVersion::V0_6)
                {
                    cmds.push(m);
                }
            }
        }
    };
    let exit = run_loop(&*clock, bus, ctl, &stop, |_, now| {
        plant.advance_to(now);
        drain(&mut cmds);
    });
    drain(&mut cmds); // the shutdown frames
    assert_eq!(exit.state, SafetyState::Idle);
    assert!(!exit.forced);
    assert_eq!(
        tap.stats().rx_dropped,
        dropped_before,
        "the tap lost frames"
    );
    let n = cmds.len();
    assert!(n > 100);
    assert_eq!(
        cmds[n - 1],
        Message::SetInputTorque { torque_nm: 0.0 },
        "last frame"
    );
    assert_eq!(cmds[n - 2], Message::SetAxisState(AxisState::Idle));
    // Stopping took the ramp (2 Hz at 15 rad/s^2: ~0.85 s) after the stop at 0.5 s.
    let took_s = (clock.now_ns() - t0) as f64 * 1e-9;
    assert!(took_s > 1.2 && took_s < 3.0, "stopped after {took_s} s");
}

#[test]
fn a_late_tick_is_counted_and_the_schedule_keeps_its_phase() {
    let mut r = running_rig();
    let sim = r.clock.clone();
    let t0 = sim.now_ns();
    let period = r.ctl.period_ns();
    // The tick at ~0.2 s takes 3.5 periods (each iteration reads the clock at its
    // wake-up and at its end; call 402 is the end of the 201st tick).
    let clock = StallingClock {
        inner: sim.clone(),
        calls: AtomicU64::new(0),
        stall_at_call: 402,
        stall_ns: 3 * period + period / 2,
    };
    let stop = StopControl {
        hard_deadline: Some(MonotonicNs::from_ns(t0 + 400_000_000)),
        ..StopControl::default()
    };
    let wakes = Arc::new(std::sync::Mutex::new(Vec::new()));
    let w = wakes.clone();
    let SimRig {
        plant, ctl, bus, ..
    } = &mut r;
    let overruns_before = ctl.overruns();
    let exit = run_loop(&clock, bus, ctl, &stop, |_, now| {
        plant.advance_to(now);
        w.lock().unwrap().push(now);
    });
    let wakes = wakes.lock().unwrap();
    // It ended 2.5 periods after the next deadline: that deadline and the two after
    // it were missed, and skipped.
    assert_eq!(exit.overruns - overruns_before, 3);
    // Every wake-up is on the original phase (t0 + k * period), and no two wake-ups
    // are closer than a period (no burst of catch-up ticks).
    for pair in wakes.windows(2) {
        assert!(
            pair[1] - pair[0] >= period,
            "burst: {} ns apart",
            pair[1] - pair[0]
        );
    }
    assert!(
        wakes.iter().all(|&t| (t - t0) % period == 0),
        "a wake-up left the phase"
    );
    // 400 ms at 1 kHz is 400 deadlines, 3 of them skipped.
    assert_eq!(wakes.len(), 400 - 3);
    let _ = bus.stats();
}

#[test]
fn a_panic_in_the_loop_still_ends_with_zero_torque() {
    let mut r = running_rig();
    r.tapped();
    let SimRig {
        clock,
        plant,
        ctl,
        bus,
        tap,
        ..
    } = &mut r;
    let stop = StopControl::default();
    let mut n = 0;
    let result = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        run_loop(&*clock, bus, ctl, &stop, |_, now| {
            plant.advance_to(now);
            n += 1;
            if n == 50 {
                panic!("injected failure");
            }
        })
    }));
    assert!(result.is_err());
    let mut last = Vec::new();
    while let Ok(Some(item)) = tap.try_recv() {
        if let Rx::Frame(f) = item {
            if let Ok((_, m @ (Message::SetInputTorque { .. } | Message::SetAxisState(_)))) =
                cansimple::decode(&f.frame, ProtocolVersion::V0_6)
            {
                last.push(m);
            }
        }
    }
    let k = last.len();
    assert!(k >= 3);
    assert_eq!(last[k - 1], Message::SetInputTorque { torque_nm: 0.0 });
    assert_eq!(last[k - 2], Message::SetAxisState(AxisState::Idle));
    // Before the shutdown frames the loop was driving torque.
    assert!(matches!(last[k - 4], Message::SetInputTorque { torque_nm } if torque_nm != 0.0));
}

#[test]
fn sigterm_means_stopping_then_exit() {
    assert!(vscreen::daemon::runner::install_signal_handlers());
    let mut r = running_rig();
    let SimRig {
        clock,
        plant,
        ctl,
        bus,
        ..
    } = &mut r;
    let stop = StopControl {
        watch_signals: true,
        ..StopControl::default()
    };
    let mut n = 0;
    let mut states = Vec::new();
    let exit = run_loop(&*clock, bus, ctl, &stop, |rep, now| {
        plant.advance_to(now);
        n += 1;
        states.push(rep.step.state);
        if n == 100 {
            // SAFETY: raising a signal whose handler only bumps an atomic.
            unsafe { libc::raise(libc::SIGTERM) };
        }
    });
    assert_eq!(exit.state, SafetyState::Idle);
    assert!(!exit.forced);
    assert!(states[..100].iter().all(|s| *s == SafetyState::Running));
    assert!(
        states.contains(&SafetyState::Stopping),
        "never went through Stopping"
    );
    assert!(
        states.len() > 500,
        "exited without ramping down ({} ticks)",
        states.len()
    );
}

/// A slow start-up leaves a backlog: the bus is open, the loop does not tick yet
/// (mlockall of the whole process took 2.7 s in a starved systemd guest), the
/// controller's receive queue fills and then drops the newer frames, as a kernel
/// socket does. The loop must start from the bus's present: before
/// `Controller::catch_up`, the first tick drained 256 of the oldest frames, saw
/// no encoder estimate younger than the 5-period silence window and latched
/// encoder_silent at once (seen at every loaded boot of tests/systemd-vm).
#[test]
fn a_backlog_queued_during_start_up_is_not_an_encoder_silence() {
    let mut r = SimRig::default_at(1000).unwrap();
    // 2 s of the drive talking (encoder every 1 ms, heartbeat every 10 ms) to a
    // daemon that does not read yet, on the drive's own clock.
    for _ in 0..2000 {
        r.clock.advance_ns(1_000_000);
        let now = r.clock.now_ns();
        r.plant.advance_to(now);
    }
    let dropped = r.bus.stats().rx_dropped;
    assert!(
        dropped > 0,
        "the scenario needs a full receive queue (it dropped nothing)"
    );
    let t0 = r.clock.now_ns();
    let stop = StopControl {
        stop_at: Some(MonotonicNs::from_ns(t0 + 300_000_000)),
        ..StopControl::default()
    };
    let SimRig {
        clock,
        plant,
        ctl,
        bus,
        ..
    } = &mut r;
    let mut faults = Vec::new();
    let exit = run_loop(&*clock, bus, ctl, &stop, |rep, now| {
        plant.advance_to(now);
        faults.extend(rep.step.new_fault);
    });
    assert!(
        faults.is_empty(),
        "faults after a start-up backlog ({dropped} frames dropped by the full queue): {faults:?}"
    );
    assert_eq!(ctl.core().fault(), None);
    assert_eq!(exit.state, SafetyState::Idle);
    // It did see the drive: estimates from the present, not the backlog.
    assert!(ctl.frames().rx > 1024, "{:?}", ctl.frames());
}
