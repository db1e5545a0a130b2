//! Every fault of the safety state machine, provoked on the virtual prototype in
//! simulated time. Each test asserts that the controller's very next frames are
//! zero torque then axis idle, within the number of ticks the fault allows, that
//! the fault stays latched (zero torque) after its cause is gone, and that only
//! a fault reset leaves it.

use vscreen::can::cansimple::{self, AxisState, CmdId, Message, ProtocolVersion};
use vscreen::can::{BusError, BusStats, CanBus, Clock, Frame, Rx};
use vscreen::config::DaemonConfig;
use vscreen::control::core::Command;
use vscreen::control::fault::FaultCode;
use vscreen::control::profile::{ProfileLimits, ProfileMode, TorqueProfile};
use vscreen::control::safety::SafetyState;
use vscreen::daemon::controller::Links;
use vscreen::daemon::sim::{daemon_config_for_sim, plant_config_for_daemon, SimRig};
use vscreen_plant::{Fault, FaultKind, FaultPlan};

const MS: u64 = 1_000_000;
const LIMITS: ProfileLimits = ProfileLimits {
    torque_nm: 0.5,
    speed_rad_s: 60.0,
};

fn rig_with(cfg: &DaemonConfig, faults: Vec<Fault>) -> SimRig {
    let mut plant = plant_config_for_daemon();
    plant.model.friction.coulomb_nm = 0.003;
    SimRig::new(
        cfg,
        plant,
        FaultPlan::new(faults).unwrap(),
        Links::default(),
    )
    .unwrap()
}

/// Start a 3 Hz speed-hold and run until `until_s` of plant time, checking it runs.
fn spin_up(r: &mut SimRig, profile: TorqueProfile, until_s: f64) {
    r.run_for(0.05, |_, _| {});
    r.ctl.core_mut().apply_profile(profile, 0).unwrap();
    r.ctl.inject_command(Command::Start);
    let now_s = r.clock.now_ns() as f64 * 1e-9;
    r.run_for(until_s - now_s, |_, _| {});
    assert_eq!(
        r.ctl.core().state(),
        SafetyState::Running,
        "not running before the fault: {:?}",
        r.ctl.core().fault()
    );
    r.tapped();
}

/// The controller's own commands among tapped frames (the plant never sends these).
fn commands(frames: &[vscreen::can::Received]) -> Vec<Message> {
    frames
        .iter()
        .filter_map(|r| cansimple::decode(&r.frame, ProtocolVersion::V0_6).ok())
        .map(|(_, m)| m)
        .filter(|m| {
            matches!(
                m.cmd(),
                CmdId::SetInputTorque | CmdId::SetAxisState | CmdId::ClearErrors
            )
        })
        .collect()
}

fn is_zero_torque(m: &Message) -> bool {
    matches!(m, Message::SetInputTorque { torque_nm } if *torque_nm == 0.0)
}

/// Step until a fault latches (at most `max_ticks`); returns (ticks taken, fault).
/// Asserts the fault tick's frames: zero torque first, then axis idle.
fn expect_fault(
    r: &mut SimRig,
    max_ticks: u64,
    step: &mut dyn FnMut(&mut SimRig) -> vscreen::daemon::controller::TickReport,
) -> (u64, FaultCode) {
    for k in 1..=max_ticks {
        let rep = step(r);
        let cmds = commands(&r.tapped());
        if let Some(f) = rep.step.new_fault {
            assert_eq!(rep.step.torque_nm, 0.0);
            assert!(cmds.len() >= 2, "fault tick sent {cmds:?}");
            assert!(
                is_zero_torque(&cmds[0]),
                "first frame after the fault is {:?}, not zero torque",
                cmds[0]
            );
            assert_eq!(
                cmds[1],
                Message::SetAxisState(AxisState::Idle),
                "second frame is not axis idle"
            );
            assert_eq!(r.ctl.core().state(), SafetyState::Fault);
            return (k, f);
        }
        // Before the fault is detected the loop is still driving: no early idle.
        assert!(!cmds.contains(&Message::SetAxisState(AxisState::Idle)));
    }
    panic!(
        "no fault within {max_ticks} ticks (state {:?})",
        r.ctl.core().state()
    );
}

/// The fault stays latched for `seconds`: state Fault, every torque command zero.
fn assert_latched(
    r: &mut SimRig,
    seconds: f64,
    step: &mut dyn FnMut(&mut SimRig) -> vscreen::daemon::controller::TickReport,
) {
    let ticks = (seconds * 1e9 / r.ctl.period_ns() as f64) as u64;
    for _ in 0..ticks {
        let rep = step(r);
        assert_eq!(rep.step.state, SafetyState::Fault);
        for m in commands(&r.tapped()) {
            if let Message::SetInputTorque { torque_nm } = m {
                assert_eq!(torque_nm, 0.0);
            }
        }
    }
    // Start is refused while latched.
    r.ctl.inject_command(Command::Start);
    let rep = step(r);
    assert_eq!(
        rep.step.reply,
        Some((false, "fault latched: reset it first"))
    );
}

fn plain_step(r: &mut SimRig) -> vscreen::daemon::controller::TickReport {
    r.step()
}

fn reset_to_idle(r: &mut SimRig) {
    r.ctl.inject_command(Command::FaultReset);
    let rep = r.step();
    assert!(rep.step.actions.clear_errors);
    assert!(commands(&r.tapped()).contains(&Message::ClearErrors { identify: false }));
    r.run_for(0.5, |_, _| {});
    assert_eq!(
        r.ctl.core().state(),
        SafetyState::Idle,
        "after reset: {:?}",
        r.ctl.core().fault()
    );
}

fn hold(hz: f64) -> TorqueProfile {
    TorqueProfile::speed_hold("hold", hz, 1.0, LIMITS)
}

#[test]
fn encoder_silent_faults_after_five_periods() {
    // The drive goes silent at 2.0 s (dead transceiver), talks again at 2.5 s.
    let mut r = rig_with(
        &daemon_config_for_sim(1000),
        vec![
            Fault {
                at_s: 2.0,
                kind: FaultKind::Silent,
            },
            Fault {
                at_s: 2.5,
                kind: FaultKind::Resume,
            },
        ],
    );
    spin_up(&mut r, hold(3.0), 1.9995);
    // Last encoder frame at 1.999 s (the plant's tick at 2.0 s is silent); fault when
    // more than 5 periods have passed: the tick at 2.005 s is 6 periods after it.
    let (k, f) = expect_fault(&mut r, 50, &mut plain_step);
    assert_eq!(f, FaultCode::EncoderSilent);
    assert!(k <= 7, "took {k} ticks");
    assert_latched(&mut r, 1.0, &mut plain_step);
    reset_to_idle(&mut r);
}

/// A bus endpoint that loses the drive's heartbeats from a given time on
/// (a filter a bridge or a misconfigured drive could cause).
struct LoseHeartbeats<'a, B> {
    inner: &'a mut B,
    from_ns: u64,
    now_ns: u64,
}

impl<B: CanBus> CanBus for LoseHeartbeats<'_, B> {
    fn try_send(&mut self, frame: &Frame) -> Result<(), BusError> {
        self.inner.try_send(frame)
    }
    fn try_recv(&mut self) -> Result<Option<Rx>, BusError> {
        loop {
            match self.inner.try_recv()? {
                Some(Rx::Frame(r))
                    if self.now_ns >= self.from_ns && r.frame.id().raw() & 0x1F == 0x01 =>
                {
                    continue
                }
                other => return Ok(other),
            }
        }
    }
    fn stats(&self) -> BusStats {
        self.inner.stats()
    }
}

#[test]
fn heartbeat_lost_faults_after_timeout() {
    let cfg = daemon_config_for_sim(1000);
    let mut r = rig_with(&cfg, vec![]);
    spin_up(&mut r, hold(3.0), 1.0);
    let from_ns = r.clock.now_ns();
    let mut step = move |r: &mut SimRig| {
        r.clock.advance_ns(r.ctl.period_ns());
        let now = r.clock.now_ns();
        r.plant.advance_to(now);
        let mut bus = LoseHeartbeats {
            inner: &mut r.bus,
            from_ns,
            now_ns: now,
        };
        r.ctl.tick(now, &mut bus)
    };
    // Last heartbeat at most 10 ms before; timeout 300 ms.
    let (k, f) = expect_fault(&mut r, 400, &mut step);
    assert_eq!(f, FaultCode::HeartbeatLost);
    let timeout_ticks = (cfg.faults.heartbeat_timeout_s * 1000.0) as u64;
    assert!(
        k > timeout_ticks - 12 && k <= timeout_ticks + 1,
        "took {k} ticks"
    );
    assert_latched(&mut r, 0.5, &mut step);
}

#[test]
fn axis_error_from_the_drive_faults_at_next_heartbeat_and_reset_clears_it() {
    let mut r = rig_with(
        &daemon_config_for_sim(1000),
        vec![Fault {
            at_s: 1.5,
            kind: FaultKind::OverCurrent,
        }],
    );
    spin_up(&mut r, hold(3.0), 1.499);
    // The drive trips at 1.5 s and reports it in its next heartbeat (every 10 ms).
    let (k, f) = expect_fault(&mut r, 30, &mut plain_step);
    assert!(
        matches!(f, FaultCode::AxisError(bits) if bits != 0),
        "{f:?}"
    );
    assert!(k <= 12, "took {k} ticks");
    assert_latched(&mut r, 0.5, &mut plain_step);
    // Reset clears the drive's errors too: no new fault afterwards.
    reset_to_idle(&mut r);
    assert!(r.plant.drive().errors().is_empty());
    assert_eq!(r.ctl.core().history().total(), 1);
}

#[test]
fn overspeed_faults_on_the_tick_the_speed_exceeds_the_threshold() {
    let mut cfg = daemon_config_for_sim(1000);
    cfg.limits.speed_rad_s = 25.0;
    // 25 rad/s leaves 12.5 rad/s of headroom under the drive's velocity limit (margin 1.5):
    // the config check wants vel_gain >= 0.5 N*m / 12.5 rad/s for the 0.5 N*m limit
    // (ODrive's torque-mode clamp, controller.cpp:137-141); the daemon sends it when arming.
    cfg.drive.vel_gain_nm_per_rad_s = 0.05;
    let mut r = rig_with(&cfg, vec![]);
    // 0.15 N*m constant with the profile's speed limiter at the same 25 rad/s: the
    // limiter is soft (ODrive-like), and the crank's speed swings with its varying
    // inertia, so the speed crosses the threshold.
    let p = TorqueProfile {
        name: heapless::String::try_from("push").unwrap(),
        mode: ProfileMode::Constant { torque_nm: 0.15 },
        ramp_s: 0.2,
        limits: ProfileLimits {
            torque_nm: 0.5,
            speed_rad_s: 25.0,
        },
        content_hash: 2,
    };
    spin_up(&mut r, p, 0.1);
    let mut last_speed = 0.0;
    let mut step = |r: &mut SimRig| {
        let rep = r.step();
        last_speed = rep.step.crank.qd_rad_s;
        rep
    };
    let (_, f) = expect_fault(&mut r, 5000, &mut step);
    assert_eq!(f, FaultCode::Overspeed);
    assert!(last_speed.abs() > 25.0, "faulted at {last_speed} rad/s");
    assert_latched(&mut r, 0.5, &mut plain_step);
}

#[test]
fn jam_is_caught_by_the_model_residual() {
    // A stone wedges in at 2 s: R1 friction rises by 0.4 N*m over 0.5 s.
    let mut r = rig_with(
        &daemon_config_for_sim(1000),
        vec![Fault {
            at_s: 2.0,
            kind: FaultKind::Jam { friction_nm: 0.4 },
        }],
    );
    spin_up(&mut r, hold(3.0), 2.0);
    let (k, f) = expect_fault(&mut r, 1500, &mut plain_step);
    // Fast enough to show as a residual before the load estimate learns it; a slower
    // jam would trip the load bound (Overload) instead. Either is the right answer.
    assert!(
        matches!(f, FaultCode::ModelResidual | FaultCode::Overload),
        "{f:?}"
    );
    eprintln!("jam caught {k} ms after it began ({f:?})");
    assert_latched(&mut r, 0.5, &mut plain_step);
}

#[test]
fn broken_strut_is_caught_by_the_model_residual() {
    let mut r = rig_with(
        &daemon_config_for_sim(1000),
        vec![Fault {
            at_s: 2.0,
            kind: FaultKind::BrokenStrut,
        }],
    );
    spin_up(&mut r, hold(3.0), 2.0);
    let (k, f) = expect_fault(&mut r, 1500, &mut plain_step);
    assert_eq!(f, FaultCode::ModelResidual);
    eprintln!("broken strut caught {k} ms after it broke");
    assert_latched(&mut r, 0.5, &mut plain_step);
}

#[test]
fn bus_off_faults_at_once_and_zero_torque_follows_restart() {
    let mut r = rig_with(
        &daemon_config_for_sim(1000),
        vec![
            Fault {
                at_s: 1.5,
                kind: FaultKind::BusOff,
            },
            Fault {
                at_s: 1.6,
                kind: FaultKind::BusRestart,
            },
        ],
    );
    spin_up(&mut r, hold(3.0), 1.499);
    // Bus-off: nothing can be sent, so the check is the latch itself, at the next tick.
    let mut faulted = None;
    for k in 1..=3 {
        let rep = r.step();
        if let Some(f) = rep.step.new_fault {
            assert_eq!(rep.step.torque_nm, 0.0);
            faulted = Some((k, f));
            break;
        }
    }
    let (k, f) = faulted.expect("no fault on bus-off");
    assert_eq!(f, FaultCode::BusOff);
    assert!(k <= 2);
    r.tapped();
    // After the controller restarts (1.6 s) the frames that go out are zero torque.
    r.run_for(0.2, |rep, _| assert_eq!(rep.step.state, SafetyState::Fault));
    let cmds = commands(&r.tapped());
    let torques: Vec<_> = cmds
        .iter()
        .filter(|m| m.cmd() == CmdId::SetInputTorque)
        .collect();
    assert!(!torques.is_empty(), "nothing sent after the restart");
    assert!(torques.iter().all(|m| is_zero_torque(m)));
    reset_to_idle(&mut r);
}

#[test]
fn malformed_and_unknown_frames_are_counted_not_fatal() {
    // Garbage on random ids at 2 kHz for the whole run.
    let mut r = rig_with(
        &daemon_config_for_sim(1000),
        vec![Fault {
            at_s: 0.0,
            kind: FaultKind::Garbage { rate_hz: 2000.0 },
        }],
    );
    spin_up(&mut r, hold(3.0), 2.0);
    let f = r.ctl.frames();
    assert!(
        f.rx_unknown + f.rx_malformed + f.rx_wrong_node > 1000,
        "{f:?}"
    );
    assert_eq!(r.ctl.core().fault(), None);
    let _ = MS;
}
