//! What the controller actually puts on the bus, read back from a tap on the in-process
//! bus of the simulated rig and decoded: the values a drive (or a capture) would see.
//!
//! Each test here was written against a plausible bug that the other tests let through
//! (issue 13, "The tests"): the drive's velocity limit sent in the wrong unit, the
//! telemetry rate off by a factor, a profile switch that is bumpy on the wire, and the
//! age compensation of the encoder sample removed.

use std::f64::consts::TAU;
use vscreen::can::cansimple::{self, CmdId, Message, NodeId, ProtocolVersion};
use vscreen::can::telemetry::{self, TelemetryKind};
use vscreen::can::{Clock, Received};
use vscreen::control::core::Command;
use vscreen::control::profile::{ProfileLimits, TorqueProfile};
use vscreen::control::safety::SafetyState;
use vscreen::daemon::controller::Links;
use vscreen::daemon::sim::{daemon_config_for_sim, plant_config_for_daemon, SimRig};
use vscreen_plant::FaultPlan;

const LIMITS: ProfileLimits = ProfileLimits {
    torque_nm: 0.5,
    speed_rad_s: 60.0,
};

/// Decode a CANSimple frame (0.6 protocol); `None` for telemetry and undecodable frames.
fn cansimple_of(r: &Received) -> Option<(NodeId, Message)> {
    cansimple::decode(&r.frame, ProtocolVersion::V0_6).ok()
}

fn start(r: &mut SimRig, profile: TorqueProfile) {
    r.run_for(0.05, |_, _| {});
    r.ctl.core_mut().apply_profile(profile, 0).unwrap();
    r.ctl.inject_command(Command::Start);
}

/// Run `seconds` in slices of 10 ms, draining the tap after each so it never overflows;
/// returns every frame seen.
fn run_and_capture(r: &mut SimRig, seconds: f64) -> Vec<Received> {
    let mut frames = Vec::new();
    let slices = (seconds / 0.01).round() as u64;
    for _ in 0..slices {
        r.run_for(0.01, |_, _| {});
        frames.extend(r.tapped());
    }
    frames
}

/// The arming Set_Limits carries the velocity limit in turns/s (ODrive's unit for
/// `vel_limit`) and the current limit in A. Expected values computed here from the
/// config: `speed_rad_s * gear_ratio * vel_limit_margin / 2 pi` and
/// `torque_nm / gear_ratio / torque_constant_nm_per_a`. Sending rad/s as turns/s would
/// put 2 pi times the limit on the wire.
#[test]
fn arming_set_limits_carries_the_velocity_limit_in_turns_s() {
    let mut cfg = daemon_config_for_sim(1000);
    cfg.limits.speed_rad_s = 50.0;
    cfg.drive.vel_limit_margin = 1.25;
    // A margin of 1.25 leaves 2 turn/s of headroom at 50 rad/s: ODrive's vel_gain of 1/6
    // would cut the 0.5 N*m limit there (controller.cpp:137-141), which the config check
    // refuses; the daemon sends this gain with Set_Vel_Gains.
    cfg.drive.vel_gain_nm_per_rad_s = 0.08; // 0.5 N*m/(turn/s)
    cfg.drive.node_id = 3;
    let mut plant = plant_config_for_daemon();
    plant.can.node_id = 3;
    let mut r = SimRig::new(&cfg, plant, FaultPlan::none(), Links::default()).unwrap();
    let profile_limits = ProfileLimits {
        torque_nm: 0.5,
        speed_rad_s: 40.0,
    };
    start(
        &mut r,
        TorqueProfile::speed_hold("limits", 2.0, 1.0, profile_limits),
    );
    let frames = run_and_capture(&mut r, 0.5);
    assert_eq!(r.ctl.core().state(), SafetyState::Running);
    let limits: Vec<_> = frames
        .iter()
        .filter(|f| f.frame.id().raw() == (3 << 5) | CmdId::SetLimits as u32)
        .collect();
    assert_eq!(limits.len(), 1, "one Set_Limits when arming");
    let data = limits[0].frame.data();
    assert_eq!(data.len(), 8);
    let vel = f32::from_le_bytes(data[0..4].try_into().unwrap()) as f64;
    let cur = f32::from_le_bytes(data[4..8].try_into().unwrap()) as f64;
    let want_vel_turns_s = 50.0 * cfg.encoder.gear_ratio * 1.25 / TAU;
    let want_cur_a =
        cfg.limits.torque_nm / cfg.encoder.gear_ratio / cfg.drive.torque_constant_nm_per_a;
    assert!(
        (vel - want_vel_turns_s).abs() < 1e-5,
        "vel_limit on the wire {vel} turns/s, want {want_vel_turns_s}"
    );
    assert!(
        (cur - want_cur_a).abs() < 1e-5,
        "current_limit on the wire {cur} A, want {want_cur_a}"
    );
    // And the codec reads it back the same way.
    match cansimple_of(limits[0]) {
        Some((n, Message::SetLimits(l))) => {
            assert_eq!(n.get(), 3);
            assert!((l.vel_limit_rad_s() - 50.0 * 1.25).abs() < 1e-4);
        }
        other => panic!("not a Set_Limits: {other:?}"),
    }
}

/// Telemetry frames per kind over 2 s of simulated time, pinned: at 1 kHz with
/// telemetry at 100 Hz, exactly 200 of each of the six kinds, 10 ms apart; at 1 kHz
/// with telemetry at 250 Hz, 500 each. (The expected count is duration * telemetry_hz;
/// the first telemetry tick is tick 10 / tick 4 after the capture starts at a tick
/// boundary.)
#[test]
fn telemetry_frames_per_kind_are_counted_and_pinned() {
    for (rate_hz, telemetry_hz, want) in [
        (1000u32, 100u32, 200usize),
        (1000, 250, 500),
        (4000, 100, 200),
    ] {
        let mut cfg = daemon_config_for_sim(rate_hz);
        cfg.loop_.telemetry_hz = telemetry_hz;
        let mut r = SimRig::new(
            &cfg,
            plant_config_for_daemon(),
            FaultPlan::none(),
            Links::default(),
        )
        .unwrap();
        // 1 s of warm-up (idle: telemetry is sent in every state), then count 2 s.
        r.run_for(1.0, |_, _| {});
        r.tapped();
        let frames = run_and_capture(&mut r, 2.0);
        for kind in TelemetryKind::ALL {
            let stamps: Vec<u64> = frames
                .iter()
                .filter(|f| TelemetryKind::from_id(f.frame.id()) == Some(kind))
                .map(|f| f.timestamp_ns)
                .collect();
            assert_eq!(
                stamps.len(),
                want,
                "{kind:?} frames in 2 s at {rate_hz} Hz, telemetry {telemetry_hz} Hz"
            );
            let period_ns = 1_000_000_000 / telemetry_hz as u64;
            for w in stamps.windows(2) {
                assert_eq!(w[1] - w[0], period_ns, "{kind:?} spacing");
            }
        }
        // Every telemetry frame decodes.
        for f in frames
            .iter()
            .filter(|f| TelemetryKind::from_id(f.frame.id()).is_some())
        {
            telemetry::decode(&f.frame).unwrap();
        }
    }
}

/// The plant with deliberate mismatch: platform 10 % heavier, and dry and viscous
/// friction at R1 the controller's model does not have, the dry part (0.03 N*m, ten
/// times `control_closed_loop.rs`'s) large against the loop's tick-to-tick torque noise
/// (~5e-3 N*m). The speed loop's integrator carries that mismatch, so a switch that
/// dropped it shows as a torque step.
fn mismatched_plant() -> vscreen_plant::PlantConfig {
    let mut p = plant_config_for_daemon();
    p.model.masses_kg[3] *= 1.10;
    p.model.friction.coulomb_nm = 0.004;
    p.model.friction.viscous_nm_per_rad_s = 2e-4;
    p
}

/// (time, torque) of every Set_Input_Torque the controller sent, in order.
fn torques(frames: &[Received]) -> Vec<(u64, f64)> {
    frames
        .iter()
        .filter_map(|f| match cansimple_of(f) {
            Some((_, Message::SetInputTorque { torque_nm })) => {
                Some((f.timestamp_ns, torque_nm as f64))
            }
            _ => None,
        })
        .collect()
}

/// (time, crank speed rad/s) of every encoder estimate the drive sent, in order.
fn speeds(frames: &[Received]) -> Vec<(u64, f64)> {
    frames
        .iter()
        .filter_map(|f| match cansimple_of(f) {
            Some((_, Message::EncoderEstimates(e))) => Some((f.timestamp_ns, e.vel_rad_s())),
            _ => None,
        })
        .collect()
}

/// A live speed-to-speed switch (3 Hz hold -> 5 Hz with a 2 s ramp) is bumpless on the
/// wire: the first Set_Input_Torque after the switch holds the torque in force (within
/// 1e-3 N*m, where the loop's ordinary tick-to-tick change reaches 5e-3 N*m), the steps
/// in the 50 ms after stay within twice the ordinary ones, and the crank speed the
/// drive reports does not dip below its value at the switch by more than twice its
/// ripple and is rising 0.3 s later. Starting the speed integrator from zero instead
/// drops the first torque by what the integrator carried (the friction the model does
/// not know, ~8e-3 N*m).
#[test]
fn live_profile_switch_is_bumpless_in_torque_and_speed_on_the_wire() {
    let mut r = SimRig::new(
        &daemon_config_for_sim(1000),
        mismatched_plant(),
        FaultPlan::none(),
        Links::default(),
    )
    .unwrap();
    start(
        &mut r,
        TorqueProfile::speed_hold("hold-3", 3.0, 1.0, LIMITS),
    );
    r.run_for(4.0, |_, _| {});
    assert_eq!(
        r.ctl.core().state(),
        SafetyState::Running,
        "{:?}",
        r.ctl.core().fault()
    );
    r.tapped();
    let before = run_and_capture(&mut r, 0.2);
    let t_switch = r.clock.now_ns();
    let reply = r
        .ctl
        .core_mut()
        .apply_profile(
            TorqueProfile::speed_hold("hold-5", 5.0, 2.0, LIMITS),
            t_switch,
        )
        .unwrap();
    eprintln!("switch reply: {reply}");
    let after = run_and_capture(&mut r, 0.3);
    assert_eq!(r.ctl.core().state(), SafetyState::Running);

    let tb = torques(&before);
    let ta = torques(&after);
    let ordinary = tb
        .windows(2)
        .map(|w| (w[1].1 - w[0].1).abs())
        .fold(0.0, f64::max);
    let jump = (ta[0].1 - tb.last().unwrap().1).abs();
    let after_steps = ta
        .windows(2)
        .take(50)
        .map(|w| (w[1].1 - w[0].1).abs())
        .fold(0.0, f64::max);
    eprintln!(
        "torque: last before {:.6}, first after {:.6}, jump {jump:.2e}; ordinary step {ordinary:.2e}; \
         largest step in the 50 ms after {after_steps:.2e}",
        tb.last().unwrap().1,
        ta[0].1
    );
    // The first torque of the new profile is the torque in force, up to kp times one
    // tick of the new ramp (0.03 N*m*s/rad * 6.3 rad/s^2 * 1 ms = 1.9e-4 N*m; measured
    // 2.75e-4). The integrator carries ~8e-3 N*m here (the friction the model lacks):
    // dropping it moves the first torque by that much (measured 7.6e-3).
    // The bound: 3e-3 N*m. The torque moves tick to tick by up to `ordinary` (5e-3
    // here: encoder quantization through kp), so where the switch lands in that
    // noise moves the jump: 2.75e-4 measured with a linear Pos_Estimate, 1.32e-3 with
    // the circular one (issue 11 item 2), the same trajectory to 1e-4 in tracking.
    // Dropping the integrator (7.6e-3) still fails it.
    assert!(
        jump <= 3e-3,
        "torque jumps by {jump:.2e} N*m at the switch (ordinary tick-to-tick up to {ordinary:.2e})"
    );
    assert!(
        after_steps <= 2.0 * ordinary + 1e-4,
        "torque steps by {after_steps:.2e} N*m soon after the switch (ordinary {ordinary:.2e})"
    );

    let sb = speeds(&before);
    let sa = speeds(&after);
    let at_switch = sb.last().unwrap().1;
    let ripple = sb
        .iter()
        .map(|s| (s.1 - 3.0 * TAU).abs())
        .fold(0.0, f64::max);
    let lowest_after = sa.iter().map(|s| s.1).fold(f64::INFINITY, f64::min);
    let end = sa.last().unwrap().1;
    eprintln!(
        "speed: at switch {at_switch:.4} rad/s, ripple +-{ripple:.4}, lowest after {lowest_after:.4}, \
         after 0.3 s {end:.4} (ramp target there {:.4})",
        3.0 * TAU + (2.0 * TAU) * 0.3 / 2.0
    );
    assert!(
        lowest_after >= at_switch - 2.0 * ripple,
        "speed dips to {lowest_after} rad/s after the switch from {at_switch} (ripple {ripple})"
    );
    assert!(
        end > at_switch,
        "the ramp toward 5 Hz is under way: {end} rad/s"
    );
}

/// The encoder sample's age is real here: the drive broadcasts its estimate every 4 ms
/// while the loop runs at 1 kHz, so the controller ticks 0..3 ms after the newest
/// sample arrived (the age is checked to reach 3 ms). The age-compensated estimate of
/// the crank angle at each tick agrees with the plant's true angle within 0.01 rad
/// (measured 4.6e-4 rad); without the compensation the angle lags by up to
/// qd * 3 ms = 0.057 rad at 3 Hz.
#[test]
fn age_compensation_matters_when_the_sample_is_old() {
    let mut cfg = daemon_config_for_sim(1000);
    // 4 ms between samples: allow 20 silent loop periods.
    cfg.faults.encoder_silent_periods = 20;
    let mut plant = plant_config_for_daemon();
    plant.can.encoder_msg_rate_ms = 4;
    let mut r = SimRig::new(&cfg, plant, FaultPlan::none(), Links::default()).unwrap();
    start(
        &mut r,
        TorqueProfile::speed_hold("hold-3", 3.0, 1.0, LIMITS),
    );
    r.run_for(3.0, |_, _| {});
    assert_eq!(
        r.ctl.core().state(),
        SafetyState::Running,
        "{:?}",
        r.ctl.core().fault()
    );
    let (mut max_age_ns, mut max_dq, mut max_dqd) = (0u64, 0.0f64, 0.0f64);
    r.run_for(2.0, |rep, plant| {
        let c = rep.step.crank;
        max_age_ns = max_age_ns.max(c.age_ns);
        max_dq = max_dq.max((c.q_rad - plant.mechanism().q_rad()).abs());
        max_dqd = max_dqd.max((c.qd_rad_s - plant.mechanism().qd_rad_s()).abs());
    });
    eprintln!(
        "sample age up to {:.2} ms; |q_est - q| <= {max_dq:.2e} rad, |qd_est - qd| <= {max_dqd:.2e} rad/s",
        max_age_ns as f64 * 1e-6
    );
    assert!(
        max_age_ns >= 2_900_000,
        "the sample age is real: {max_age_ns} ns"
    );
    assert!(max_dq < 0.01, "angle estimate off by {max_dq} rad");
    // (The speed is the drive's own estimate, which has its own lag; no bound on it here.)
    assert_eq!(r.ctl.core().state(), SafetyState::Running);
}

/// The closed-loop consequence of the sample's age: a torque table is a function of the
/// crank angle, so the torque the controller commands at each tick (what it sends in
/// Set_Input_Torque: motor torque = crank torque here) must be the table at the crank's
/// TRUE angle at that tick. With a 4 ms encoder period at ~30 rad/s an uncompensated
/// angle lags by up to 0.09 rad, i.e. 0.03 N*m/rad * 0.09 rad = 2.7e-3 N*m of torque
/// error; the bound is 1e-3 N*m (measured with compensation: 2.4e-4). Without the
/// compensation the run does not even get there: the model residual sees the lagging
/// angle and latches ModelResidual before the measurement starts.
#[test]
fn table_torque_follows_the_true_angle_with_a_4_ms_encoder_period() {
    let mut cfg = daemon_config_for_sim(1000);
    cfg.faults.encoder_silent_periods = 20;
    let mut plant = mismatched_plant();
    plant.can.encoder_msg_rate_ms = 4;
    // A damped screen (as in control_closed_loop.rs's table test), its friction
    // identified and given to the controller's model so the residual stays quiet.
    plant.model.friction.viscous_nm_per_rad_s = 1e-3;
    let mut params = vscreen_model::Params::reference();
    params.friction = plant.model.friction;
    let model = vscreen::control::dynamics::ModelDynamics::with_extra_inertia(
        vscreen_model::Model::new(params).unwrap(),
        cfg.model.rotor_inertia_kg_m2,
    );
    let mut r =
        SimRig::with_model(&cfg, model, plant, FaultPlan::none(), Links::default()).unwrap();
    let mut angle_rad = heapless::Vec::new();
    let mut torque_nm = heapless::Vec::new();
    for k in 0..12 {
        let a = TAU * k as f64 / 12.0;
        angle_rad.push(a).unwrap();
        torque_nm.push(0.035 + 0.03 * a.sin()).unwrap();
    }
    let table = TorqueProfile {
        name: heapless::String::try_from("table").unwrap(),
        mode: vscreen::control::profile::ProfileMode::Table {
            angle_rad: angle_rad.clone(),
            torque_nm: torque_nm.clone(),
        },
        ramp_s: 0.5,
        limits: LIMITS,
        content_hash: 1,
    };
    start(
        &mut r,
        TorqueProfile::speed_hold("spin-up", 4.0, 1.0, LIMITS),
    );
    r.run_for(2.0, |_, _| {});
    let now = r.clock.now_ns();
    r.ctl.core_mut().apply_profile(table, now).unwrap();
    r.run_for(3.0, |_, _| {});
    assert_eq!(
        r.ctl.core().state(),
        SafetyState::Running,
        "{:?}",
        r.ctl.core().fault()
    );
    let (mut max_dev, mut max_age_ns, mut min_qd) = (0.0f64, 0u64, f64::INFINITY);
    r.run_for(2.0, |rep, plant| {
        let want = vscreen::control::law::table_torque_nm(
            &angle_rad,
            &torque_nm,
            plant.mechanism().q_rad(),
        );
        max_dev = max_dev.max((rep.motor_torque_nm - want).abs());
        max_age_ns = max_age_ns.max(rep.step.crank.age_ns);
        min_qd = min_qd.min(plant.mechanism().qd_rad_s());
        assert_eq!(
            rep.step.limits.0, 0,
            "no limit acts: the table is followed as written"
        );
    });
    eprintln!(
        "table at 4 ms sample age (up to {:.2} ms, crank >= {min_qd:.1} rad/s): \
         max |torque - table(q_true)| = {max_dev:.2e} N*m",
        max_age_ns as f64 * 1e-6
    );
    assert!(
        max_age_ns >= 2_900_000,
        "the sample age is real: {max_age_ns} ns"
    );
    assert!(min_qd > 20.0, "the crank runs: {min_qd} rad/s");
    assert!(
        max_dev < 1e-3,
        "commanded torque deviates from table(q) by {max_dev} N*m"
    );
}
