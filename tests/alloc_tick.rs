//! Steady-state ticks allocate nothing: a counting global allocator around the
//! controller's tick, in lock step with the virtual prototype.
//!
//! Only the controller's tick is counted (the plant is a test fixture, stepped
//! outside the counted region). The scenario covers the paths a running screen
//! takes: speed-hold at 1 kHz with telemetry and status publication, operator
//! requests arriving over the channel (a profile switch while running, whose box
//! goes back to the logger thread), log events, and a fault with its reset: the drive
//! falls silent for 100 ms (the plant's `silent`/`resume` faults), the controller
//! latches the fault, the operator resets it and starts again.

use std::sync::Arc;
use vscreen::can::Clock;
use vscreen::control::fault::FaultCode;
use vscreen::control::profile::{ProfileLimits, TorqueProfile};
use vscreen::control::safety::SafetyState;
use vscreen::daemon::controller::Links;
use vscreen::daemon::events::Logger;
use vscreen::daemon::handoff::{LoopCommand, LoopRequest};
use vscreen::daemon::sim::{daemon_config_for_sim, plant_config_for_daemon, SimRig};
use vscreen::daemon::status::StatusCell;
use vscreen_plant::FaultPlan;
use vscreen_test_support::CountingAlloc;

#[global_allocator]
static GLOBAL: CountingAlloc = CountingAlloc;

/// Allocations and frees on this thread while `f` runs.
fn counted<R>(f: impl FnOnce() -> R) -> (R, u64) {
    let (r, n) = vscreen_test_support::counted(f);
    (r, n.total())
}

#[test]
fn steady_state_ticks_allocate_nothing() {
    // The counter sees heap operations (so a zero below means something).
    let (_, n) = counted(|| drop(std::hint::black_box(Box::new(7u64))));
    assert_eq!(n, 2);
    let (logger, sink) = Logger::spawn().unwrap();
    let status = Arc::new(StatusCell::new());
    let (req_tx, req_rx) = crossbeam_channel::bounded::<LoopRequest>(16);
    let (rep_tx, rep_rx) = crossbeam_channel::bounded(16);
    let links = Links {
        requests: Some(req_rx),
        replies: Some(rep_tx),
        status: Some(status.clone()),
        events: Some(sink),
    };
    let mut r = SimRig::new(
        &daemon_config_for_sim(1000),
        plant_config_for_daemon(),
        // At 9.2 s (while running, after the stop/start below) the drive stops
        // transmitting for 100 ms.
        FaultPlan::new(vec![
            vscreen_plant::Fault {
                at_s: 9.2,
                kind: vscreen_plant::FaultKind::Silent,
            },
            vscreen_plant::Fault {
                at_s: 9.3,
                kind: vscreen_plant::FaultKind::Resume,
            },
        ])
        .unwrap(),
        links,
    )
    .unwrap();
    let limits = ProfileLimits {
        torque_nm: 0.5,
        speed_rad_s: 60.0,
    };

    // Warm-up (allowed to allocate: start-up): apply a profile, start, reach speed.
    req_tx
        .send(LoopRequest {
            id: 1,
            command: LoopCommand::ApplyProfile(Box::new(TorqueProfile::speed_hold(
                "a", 3.0, 1.0, limits,
            ))),
        })
        .unwrap();
    req_tx
        .send(LoopRequest {
            id: 2,
            command: LoopCommand::Start,
        })
        .unwrap();
    r.run_for(2.0, |_, _| {});
    assert_eq!(rep_rx.try_iter().count(), 2);

    let mut total = 0u64;
    let mut ticks = 0u64;
    let mut tick = |r: &mut SimRig| {
        r.clock.advance_ns(r.ctl.period_ns());
        let now = r.clock.now_ns();
        r.plant.advance_to(now); // the fixture, not counted
        let (rep, n) = counted(|| r.ctl.tick(now, &mut r.bus));
        total += n;
        ticks += 1;
        rep
    };
    // 2 s of steady running, with a status reader on another thread.
    let reader = {
        let st = status.clone();
        std::thread::spawn(move || {
            for _ in 0..200 {
                let _ = st.read();
                std::thread::sleep(std::time::Duration::from_micros(500));
            }
        })
    };
    for _ in 0..2000 {
        tick(&mut r);
    }
    // A profile switch while running (the box is handed back to the logger thread).
    let boxed = Box::new(TorqueProfile::speed_hold("b", 4.0, 1.0, limits));
    req_tx
        .send(LoopRequest {
            id: 3,
            command: LoopCommand::ApplyProfile(boxed),
        })
        .unwrap();
    for _ in 0..1000 {
        tick(&mut r);
    }
    // Stop, run down to Idle, start again, all through the request channel.
    req_tx
        .send(LoopRequest {
            id: 4,
            command: LoopCommand::Stop,
        })
        .unwrap();
    for _ in 0..3000 {
        tick(&mut r);
    }
    req_tx
        .send(LoopRequest {
            id: 5,
            command: LoopCommand::Start,
        })
        .unwrap();
    for _ in 0..1000 {
        tick(&mut r);
    }
    // The drive's silence (9.2 .. 9.3 s) latches a fault; reset it and start again.
    for _ in 0..500 {
        tick(&mut r);
    }
    let latched = r.ctl.core().fault();
    assert!(
        matches!(
            latched,
            Some(FaultCode::EncoderSilent) | Some(FaultCode::HeartbeatLost)
        ),
        "the drive's silence latched a fault: {latched:?}"
    );
    assert_eq!(r.ctl.core().state(), SafetyState::Fault);
    req_tx
        .send(LoopRequest {
            id: 6,
            command: LoopCommand::FaultReset,
        })
        .unwrap();
    for _ in 0..200 {
        tick(&mut r);
    }
    assert_eq!(r.ctl.core().fault(), None, "reset cleared the fault");
    req_tx
        .send(LoopRequest {
            id: 7,
            command: LoopCommand::Start,
        })
        .unwrap();
    for _ in 0..1000 {
        tick(&mut r);
    }
    assert_eq!(r.ctl.core().state(), SafetyState::Running);
    reader.join().unwrap();
    let replies: Vec<_> = rep_rx.try_iter().collect();
    assert_eq!(replies.len(), 5, "{replies:?}");
    assert!(replies.iter().all(|r| r.ok), "{replies:?}");
    assert_eq!(r.ctl.core().fault(), None);
    assert!(status.publications() > 50);
    eprintln!("{ticks} ticks, {total} allocations or frees");
    assert_eq!(
        total, 0,
        "{total} heap operations in {ticks} steady-state ticks"
    );
    drop(r);
    logger.join();
}
