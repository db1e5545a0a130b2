//! The loop's per-tick work around the pure control step: the bus edge.
//!
//! [`Controller::tick`] does one tick's work at a given time on a given bus:
//! drain the received frames (never blocking; unknown, malformed and
//! wrong-node frames are counted and ignored), take at most one operator
//! request, run the control step ([`crate::control::ControlCore::step`]),
//! send the torque command (every tick: it also feeds the drive's watchdog),
//! the drive requests the step asked for, and telemetry at its lower rate.
//! It knows no clock: the real-time runner ([`crate::daemon::runner`]) calls
//! it after each absolute-deadline sleep, and simulated-time tests call it in
//! lock step with the plant. Nothing here allocates once constructed.
//!
//! # Frame order
//! The torque command always goes first, then clear-errors, controller mode and
//! limits, closed loop, idle. On a fault this makes the very next frame zero
//! torque, followed by axis idle. [`Controller::shutdown`] ends with zero torque,
//! so that is the daemon's last command on the bus.

use crate::can::cansimple::{
    self, AxisState, ControlMode, InputMode, Message, NodeId, ProtocolVersion,
};
use crate::can::clock::Overrun;
use crate::can::telemetry;
use crate::can::{BusError, BusEvent, CanBus, Frame, Rx};
use crate::can::{DurationNs, MonotonicNs};
use crate::config::{ConfigError, DaemonConfig};
use crate::control::core::IdleConfirmation;
use crate::control::core::{Command, ControlCore, DriveState, Heartbeat, StepOutput};
use crate::control::dynamics::{CrankDynamics, ModelDynamics};
use crate::control::estimator::{EncoderCountSample, EncoderSample};
use crate::control::fault::{FaultCode, LimitFlags};
use crate::control::histogram::Histogram;
use crate::control::params::ControlParams;
use crate::control::profile::{ProfileLimits, ProfileMode, TorqueProfile};
use crate::control::safety::SafetyState;
use crate::control::turns::TurnStats;
use crate::daemon::events::{EventSink, LogEvent};
use crate::daemon::handoff::{LoopCommand, LoopReply, LoopRequest};
use crate::daemon::status::{FrameCounters, Name, StatusCell, StatusSnapshot};
use crossbeam_channel::{Receiver, Sender};
use std::sync::Arc;

/// Most items drained from the bus per tick: a flood (garbage, a babbling node)
/// is worked off over several ticks instead of stalling one.
pub const MAX_RX_PER_TICK: usize = 256;
/// Most items [`Controller::catch_up`] works off before the first tick (a
/// receive queue holds a few hundred frames; more is a babbling bus).
pub const CATCH_UP_MAX_ITEMS: usize = 8192;
/// Profile boxes kept for later reclaim when the reclaim queue is full.
const RECLAIM_STASH: usize = 4;

/// How the controller talks to the drive.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DriveLink {
    /// The drive's node.
    pub node: NodeId,
    /// Its firmware generation.
    pub protocol: ProtocolVersion,
    /// Motor torque constant, N*m/A (for Set_Limits' current limit).
    pub torque_constant_nm_per_a: f64,
    /// The drive's velocity limit as a multiple of the daemon's overspeed threshold.
    pub vel_limit_margin: f64,
    /// `drive.vel_gain_nm_per_rad_s`, sent with Set_Vel_Gains (in turns) when arming.
    pub vel_gain_nm_per_rad_s: f64,
    /// `drive.vel_integrator_gain_nm_per_rad`, sent in the same frame.
    pub vel_integrator_gain_nm_per_rad: f64,
    /// The bus bitrate, bit/s (`bus.bitrate_bps`): an encoder frame's own time on the wire
    /// is taken off its arrival time ([`DriveLink::sampled_ns`]).
    pub bitrate_bps: u32,
}

impl DriveLink {
    /// The drive's Set_Limits for the daemon's limits, at the motor: the velocity limit
    /// `vel_limit_margin` times the overspeed threshold (so the drive's own limit never
    /// throttles torque mode below it), the current limit the torque limit through the
    /// gear and the torque constant.
    pub fn set_limits(&self, p: &ControlParams) -> cansimple::Limits {
        let vel_limit_rad_s = p.limits.speed_rad_s * p.encoder.gear_ratio * self.vel_limit_margin;
        let current_limit_a =
            p.limits.torque_nm / p.encoder.gear_ratio / self.torque_constant_nm_per_a;
        cansimple::Limits::from_si(vel_limit_rad_s, current_limit_a)
    }

    /// The drive's Set_Vel_Gains for the configured gains. The drive's torque-mode speed
    /// clamp uses vel_gain (controller.cpp:137-141): it gets the value the config was
    /// checked with (`DaemonConfig::validate`). SI to the drive's turns: per rad times
    /// 2 pi rad/turn.
    pub fn set_vel_gains(&self) -> Message {
        Message::SetVelGains {
            vel_gain_nm_per_turn_s: (self.vel_gain_nm_per_rad_s * cansimple::RAD_PER_TURN) as f32,
            vel_integrator_gain_nm_per_turn: (self.vel_integrator_gain_nm_per_rad
                * cansimple::RAD_PER_TURN) as f32,
        }
    }

    /// When the drive sampled what `frame` carries, from its arrival time `rx_ns`: the
    /// kernel (and the virtual bus) stamp a frame at its end, and the drive sampled it at
    /// least the frame's own nominal time (111 bit for 8 bytes: 111 us at 1 Mbit/s, 2 mrad
    /// of crank angle at 19 rad/s) before. Queueing behind other frames is not known here.
    pub fn sampled_ns(&self, frame: &Frame, rx_ns: u64) -> u64 {
        let bits = crate::can::vbus::frame_bits(frame, crate::can::vbus::BitStuffing::None);
        rx_ns.saturating_sub(bits as u64 * 1_000_000_000 / self.bitrate_bps.max(1) as u64)
    }

    /// The link the config's `[drive]` describes; a node id out of range is an error.
    pub fn from_config(cfg: &DaemonConfig) -> Result<DriveLink, ConfigError> {
        Ok(DriveLink {
            node: cfg.node_id()?,
            protocol: cfg.drive.protocol,
            torque_constant_nm_per_a: cfg.drive.torque_constant_nm_per_a,
            vel_limit_margin: cfg.drive.vel_limit_margin,
            bitrate_bps: cfg.bus.bitrate_bps,
            vel_gain_nm_per_rad_s: cfg.drive.vel_gain_nm_per_rad_s,
            vel_integrator_gain_nm_per_rad: cfg.drive.vel_integrator_gain_nm_per_rad,
        })
    }
}

impl Default for DriveLink {
    fn default() -> Self {
        DriveLink {
            node: NodeId::ZERO,
            protocol: ProtocolVersion::V0_6,
            torque_constant_nm_per_a: 8.27 / 270.0,
            vel_limit_margin: 1.5,
            bitrate_bps: 1_000_000,
            vel_gain_nm_per_rad_s: 1.0 / 6.0 / core::f64::consts::TAU,
            vel_integrator_gain_nm_per_rad: 1.0 / 3.0 / core::f64::consts::TAU,
        }
    }
}

/// Where the controller's hand-offs go (all optional: a simulated-time test may
/// run the controller bare).
#[derive(Default)]
pub struct Links {
    /// Operator requests in.
    pub requests: Option<Receiver<LoopRequest>>,
    /// Replies out.
    pub replies: Option<Sender<LoopReply>>,
    /// Status out.
    pub status: Option<Arc<StatusCell>>,
    /// Log events and profile reclaim out.
    pub events: Option<EventSink>,
}

/// What one tick did (for tests and the demo's recorder).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TickReport {
    /// The control step's decisions.
    pub step: StepOutput,
    /// The motor torque sent to the drive, N*m.
    pub motor_torque_nm: f64,
    /// Frames sent this tick.
    pub frames_sent: u32,
    /// Items drained from the bus this tick.
    pub items_received: u32,
}

/// The whole loop state: the control step plus the bus edge, counters and histograms.
pub struct Controller<D> {
    core: ControlCore<D>,
    link: DriveLink,
    links: Links,
    period_ns: u64,
    telemetry_every: u64,
    status_every: u64,
    ticks: u64,
    overruns: u64,
    frames: FrameCounters,
    jitter: Histogram,
    exec: Histogram,
    last_state: SafetyState,
    turns: TurnStats,
    log_dropped: u64,
    status_pending: bool,
    stash: [Option<Box<TorqueProfile>>; RECLAIM_STASH],
    last: Option<StepOutput>,
    injected: Option<Command>,
    stop_confirmation_logged: bool,
    last_fault_hint: Option<&'static str>,
}

fn axis_state(s: AxisState) -> DriveState {
    match s {
        AxisState::Idle => DriveState::Idle,
        AxisState::ClosedLoopControl => DriveState::ClosedLoop,
        other => DriveState::Other(other.into()),
    }
}

/// A placeholder profile moved into a box whose content the loop took (no heap).
fn placeholder_profile() -> TorqueProfile {
    TorqueProfile {
        name: heapless::String::new(),
        mode: ProfileMode::Constant { torque_nm: 0.0 },
        ramp_s: 0.0,
        limits: ProfileLimits {
            torque_nm: 0.0,
            speed_rad_s: 0.0,
        },
        content_hash: 0,
    }
}

impl Controller<ModelDynamics> {
    /// The controller a config describes: its model ([`DaemonConfig::model`]), drive link,
    /// rates and control parameters. Start-up only.
    pub fn from_config(
        cfg: &DaemonConfig,
        links: Links,
    ) -> Result<Controller<ModelDynamics>, ConfigError> {
        Controller::with_model(cfg, cfg.model()?, links)
    }
}

impl<D: CrankDynamics> Controller<D> {
    /// As [`Controller::from_config`] with the model given (e.g. one with identified
    /// friction, or a test's constant inertia).
    pub fn with_model(
        cfg: &DaemonConfig,
        model: D,
        links: Links,
    ) -> Result<Controller<D>, ConfigError> {
        Ok(Controller::new(
            cfg.control_params(),
            model,
            DriveLink::from_config(cfg)?,
            cfg.loop_.telemetry_hz,
            cfg.loop_.status_hz,
            links,
        ))
    }

    /// A controller at `rate_hz` (`params.period_s` must match), telemetry at
    /// `telemetry_hz` (0: none) and status at `status_hz`.
    pub fn new(
        params: ControlParams,
        model: D,
        link: DriveLink,
        telemetry_hz: u32,
        status_hz: u32,
        links: Links,
    ) -> Controller<D> {
        let period_ns = (params.period_s * 1e9).round().max(1.0) as u64;
        let rate_hz = (1e9 / period_ns as f64).round() as u64;
        let every = |hz: u32| {
            if hz == 0 {
                0
            } else {
                (rate_hz / hz as u64).max(1)
            }
        };
        Controller {
            stop_confirmation_logged: false,
            last_fault_hint: None,
            core: ControlCore::new(params, model),
            link,
            links,
            period_ns,
            telemetry_every: every(telemetry_hz),
            status_every: every(status_hz.max(1)),
            ticks: 0,
            overruns: 0,
            frames: FrameCounters::default(),
            jitter: Histogram::new(),
            exec: Histogram::new(),
            last_state: SafetyState::Idle,
            turns: TurnStats::new(),
            log_dropped: 0,
            status_pending: false,
            stash: [None, None, None, None],
            last: None,
            injected: None,
        }
    }

    /// The control step.
    pub fn core(&self) -> &ControlCore<D> {
        &self.core
    }
    /// Mutable control step (tests, start-up profile).
    pub fn core_mut(&mut self) -> &mut ControlCore<D> {
        &mut self.core
    }
    /// Loop period, ns.
    pub fn period_ns(&self) -> u64 {
        self.period_ns
    }
    /// Ticks run.
    pub fn ticks(&self) -> u64 {
        self.ticks
    }
    /// Deadlines missed.
    pub fn overruns(&self) -> u64 {
        self.overruns
    }
    /// Frame counters.
    pub fn frames(&self) -> FrameCounters {
        self.frames
    }
    /// Period jitter histogram (wake-up lateness), ns.
    pub fn jitter(&self) -> &Histogram {
        &self.jitter
    }
    /// Execution time histogram, ns.
    pub fn exec(&self) -> &Histogram {
        &self.exec
    }
    /// The drive setting the last latched fault most likely points at
    /// ([`crate::daemon::diagnose::missing_setting`]), if any.
    pub fn last_fault_hint(&self) -> Option<&'static str> {
        self.last_fault_hint
    }
    /// The last tick's step output.
    pub fn last_step(&self) -> Option<StepOutput> {
        self.last
    }

    /// Whether the drive confirmed the last axis-idle request; the first time it is
    /// decided (confirmed, or the bounded wait is over) it is logged. The runner ends
    /// a stop on it.
    pub fn stop_confirmation(&mut self, now_ns: u64) -> IdleConfirmation {
        let c = self.core.idle_confirmation(now_ns);
        if c != IdleConfirmation::Pending && !self.stop_confirmation_logged {
            self.stop_confirmation_logged = true;
            self.emit(LogEvent::StopConfirmation {
                t_ns: now_ns,
                confirmation: c,
            });
        }
        c
    }

    fn emit(&mut self, e: LogEvent) {
        if let Some(s) = &self.links.events {
            if !s.emit(e) {
                self.log_dropped += 1;
            }
        }
    }

    /// Hot path: account a tick's wake-up lateness and execution time (the runner calls it).
    pub fn account(&mut self, late: DurationNs, exec: DurationNs) {
        self.jitter.record(late.as_ns());
        self.exec.record(exec.as_ns());
    }

    /// Hot path: count the deadlines an overrun skipped (the runner re-anchored its
    /// schedule) at `now`.
    pub fn account_overrun(&mut self, now: MonotonicNs, overrun: &Overrun) {
        self.overruns += overrun.skipped;
        self.emit(LogEvent::Overrun {
            t_ns: now.as_ns(),
            late_ns: overrun.late.as_ns(),
            skipped: overrun.skipped,
        });
    }

    fn send<B: CanBus>(&mut self, bus: &mut B, frame: &Frame, now_ns: u64, sent: &mut u32) {
        match bus.try_send(frame) {
            Ok(()) => {
                self.frames.tx += 1;
                *sent += 1;
            }
            Err(BusError::TxQueueFull) => self.frames.tx_queue_full += 1,
            Err(BusError::BusOff) => {
                self.frames.tx_errors += 1;
                self.core.on_bus_fault(FaultCode::BusOff);
                self.emit(LogEvent::TxError {
                    t_ns: now_ns,
                    what: "bus-off",
                });
            }
            Err(_) => {
                self.frames.tx_errors += 1;
                self.core.on_bus_fault(FaultCode::BusError);
                self.emit(LogEvent::TxError {
                    t_ns: now_ns,
                    what: "bus I/O error",
                });
            }
        }
    }

    fn send_msg<B: CanBus>(&mut self, bus: &mut B, msg: &Message, now_ns: u64, sent: &mut u32) {
        // try_encode refuses a non-finite float: NaN never reaches the bus.
        match cansimple::try_encode(self.link.node, msg) {
            Ok(f) => self.send(bus, &f, now_ns, sent),
            Err(_) => {
                self.frames.tx_errors += 1;
                self.core.on_bus_fault(FaultCode::NonFinite);
            }
        }
    }

    /// Before the first tick: work off what queued on the bus while the daemon
    /// started, so the loop begins from the bus's present. Frames older than the
    /// encoder-silence window are dropped unread (counted as received), younger ones and bus events are handled as a tick's
    /// drain would. Returns the frames dropped.
    ///
    /// Why: the bus opens before the real-time set-up (mlockall of the whole
    /// process took 2.7 s in a starved TCG guest). A full receive queue then
    /// holds only the oldest frames (the kernel drops newer ones), and the first
    /// tick's drain of [`MAX_RX_PER_TICK`] of them saw nothing younger than the
    /// silence window: encoder_silent latched at boot under systemd
    /// (tests/systemd-vm). Bounded, so a babbling bus cannot hold the start.
    pub fn catch_up<B: CanBus>(&mut self, bus: &mut B, now_ns: u64) -> u32 {
        let p = self.core.params();
        let stale_ns = (p.faults.encoder_silent_periods as f64 * p.period_s * 1e9) as u64;
        let mut dropped = 0u32;
        for _ in 0..CATCH_UP_MAX_ITEMS {
            match bus.try_recv() {
                Ok(Some(Rx::Frame(r))) => {
                    self.frames.rx += 1;
                    if r.timestamp_ns.saturating_add(stale_ns) < now_ns {
                        dropped += 1;
                    } else {
                        self.on_frame(&r.frame, r.timestamp_ns);
                    }
                }
                Ok(Some(ev @ Rx::Event(_))) => {
                    self.frames.bus_events += 1;
                    self.on_event(ev, now_ns);
                }
                Ok(None) => break,
                // left for the first tick's drain, which turns it into a fault
                Err(_) => break,
            }
        }
        dropped
    }

    fn on_event(&mut self, item: Rx, now_ns: u64) {
        if let Rx::Event(ev) = item {
            match ev {
                BusEvent::BusOff => self.core.on_bus_fault(FaultCode::BusOff),
                BusEvent::ErrorPassive | BusEvent::NoAck => {
                    self.core.on_bus_fault(FaultCode::BusError)
                }
                _ => {}
            }
            self.emit(LogEvent::Bus {
                t_ns: now_ns,
                event: ev,
            });
        }
    }

    fn drain<B: CanBus>(&mut self, bus: &mut B, now_ns: u64) -> u32 {
        let mut n = 0u32;
        while (n as usize) < MAX_RX_PER_TICK {
            let item = match bus.try_recv() {
                Ok(Some(item)) => item,
                Ok(None) => break,
                Err(e) => {
                    let f = if matches!(e, BusError::BusOff) {
                        FaultCode::BusOff
                    } else {
                        FaultCode::BusError
                    };
                    self.core.on_bus_fault(f);
                    break;
                }
            };
            n += 1;
            match item {
                Rx::Frame(r) => {
                    self.frames.rx += 1;
                    self.on_frame(&r.frame, r.timestamp_ns);
                }
                ev @ Rx::Event(_) => {
                    self.frames.bus_events += 1;
                    self.on_event(ev, now_ns);
                }
            }
        }
        n
    }

    fn on_frame(&mut self, frame: &Frame, rx_ns: u64) {
        use cansimple::DecodeError;
        match cansimple::decode(frame, self.link.protocol) {
            Ok((node, msg)) => {
                if node != self.link.node {
                    self.frames.rx_wrong_node += 1;
                    return;
                }
                match msg {
                    // 0.5.x: the position from the exact counts, only the velocity from the
                    // estimates (their float32 position degrades with the drive's count);
                    // 0.6.x: both from the estimates (circular mapping, see the estimator).
                    Message::EncoderEstimates(e) if self.link.protocol == ProtocolVersion::V0_5 => {
                        self.frames.rx_encoder += 1;
                        let at = self.link.sampled_ns(frame, rx_ns);
                        self.core.on_encoder_velocity(e.vel_turns_s as f64, at);
                    }
                    Message::EncoderEstimates(e) => {
                        self.frames.rx_encoder += 1;
                        self.core.on_encoder(EncoderSample {
                            pos_turns: e.pos_turns as f64,
                            vel_turns_s: e.vel_turns_s as f64,
                            rx_ns: self.link.sampled_ns(frame, rx_ns),
                        });
                    }
                    Message::EncoderCount(c) => {
                        let sample = EncoderCountSample {
                            shadow_count: c.shadow_count,
                            count_in_cpr: c.count_in_cpr,
                            rx_ns: self.link.sampled_ns(frame, rx_ns),
                        };
                        match self.core.on_encoder_count(sample) {
                            Ok(()) => self.frames.rx_encoder += 1,
                            // count_in_cpr beyond encoder.cpr: not the drive's CPR.
                            Err(_) => self.frames.rx_malformed += 1,
                        }
                    }
                    Message::Heartbeat(h) => {
                        self.frames.rx_heartbeat += 1;
                        self.core.on_heartbeat(Heartbeat {
                            state: axis_state(h.axis_state),
                            axis_error: h.axis_error.bits(),
                            watchdog_only: h.axis_error
                                == cansimple::axis_error_v0_6::WATCHDOG_TIMER_EXPIRED,
                            rx_ns,
                        });
                    }
                    Message::HeartbeatV05(h) => {
                        self.frames.rx_heartbeat += 1;
                        self.core.on_heartbeat(Heartbeat {
                            state: axis_state(h.axis_state),
                            axis_error: h.axis_error.bits(),
                            watchdog_only: h.axis_error
                                == cansimple::axis_error_v0_5::WATCHDOG_TIMER_EXPIRED,
                            rx_ns,
                        });
                    }
                    _ => self.frames.rx_other += 1,
                }
            }
            Err(DecodeError::ExtendedId(_)) => {
                // Another vscreen's telemetry is known traffic; anything else is unknown.
                if telemetry::TelemetryKind::from_id(frame.id()).is_none() {
                    self.frames.rx_unknown += 1;
                } else {
                    self.frames.rx_other += 1;
                }
            }
            Err(DecodeError::UnknownCommand { .. }) | Err(DecodeError::NotInVersion { .. }) => {
                self.frames.rx_unknown += 1
            }
            Err(_) => self.frames.rx_malformed += 1,
        }
    }

    /// Give the control step `cmd` at the next tick (the runner's SIGTERM stop,
    /// the demo's start; tests). Takes precedence over a queued operator request.
    pub fn inject_command(&mut self, cmd: Command) {
        self.injected = Some(cmd);
    }

    fn take_request(&mut self, now_ns: u64) -> (Option<Command>, Option<u64>) {
        if let Some(c) = self.injected.take() {
            return (Some(c), None);
        }
        let Some(rx) = &self.links.requests else {
            return (None, None);
        };
        let Ok(req) = rx.try_recv() else {
            return (None, None);
        };
        match req.command {
            LoopCommand::Start => (Some(Command::Start), Some(req.id)),
            LoopCommand::Stop => (Some(Command::Stop), Some(req.id)),
            LoopCommand::FaultReset => (Some(Command::FaultReset), Some(req.id)),
            LoopCommand::ApplyProfile(mut boxed) => {
                let hash = boxed.content_hash;
                let profile = core::mem::replace(&mut *boxed, placeholder_profile());
                let (ok, message) = match self.core.apply_profile(profile, now_ns) {
                    Ok(m) => (true, m),
                    Err(e) => (false, profile_error_text(e)),
                };
                self.reclaim(boxed);
                self.reply(req.id, ok, message, now_ns);
                self.emit(LogEvent::Profile {
                    t_ns: now_ns,
                    hash,
                    ok,
                    message,
                });
                (None, None)
            }
        }
    }

    fn reclaim(&mut self, b: Box<TorqueProfile>) {
        let Some(sink) = &self.links.events else {
            // No logger (a bare test controller): keep it; dropped with the controller.
            if let Some(slot) = self.stash.iter_mut().find(|s| s.is_none()) {
                *slot = Some(b);
            } else {
                drop(b); // last resort: frees on this thread
            }
            return;
        };
        match sink.reclaim(b) {
            Ok(()) => {}
            Err(b) => {
                if let Some(slot) = self.stash.iter_mut().find(|s| s.is_none()) {
                    *slot = Some(b);
                } else {
                    drop(b); // the logger is gone or far behind: free here, once
                }
            }
        }
    }

    fn retry_reclaim(&mut self) {
        let Some(sink) = &self.links.events else {
            return;
        };
        for slot in self.stash.iter_mut() {
            if let Some(b) = slot.take() {
                if let Err(b) = sink.reclaim(b) {
                    *slot = Some(b);
                    return;
                }
            }
        }
    }

    fn reply(&mut self, id: u64, ok: bool, message: &'static str, _now_ns: u64) {
        if let Some(tx) = &self.links.replies {
            // The server waits with a timeout; a full queue means nobody is waiting.
            let _ = tx.try_send(LoopReply { id, ok, message });
        }
    }

    /// Hot path: one tick's work at `now_ns` on `bus`.
    pub fn tick<B: CanBus>(&mut self, now_ns: u64, bus: &mut B) -> TickReport {
        let items = self.drain(bus, now_ns);
        let (cmd, req_id) = self.take_request(now_ns);
        let step = self.core.step(now_ns, cmd);
        self.answer_request(&step, req_id, now_ns);

        let mut sent = 0u32;
        let motor_torque_nm = self.send_commands(bus, &step, now_ns, &mut sent);
        self.turns
            .update(now_ns, step.crank.q_rad, step.platform.acc_g);
        self.ticks += 1;
        if self.telemetry_every > 0 && self.ticks % self.telemetry_every == 0 {
            self.send_telemetry(bus, &step, motor_torque_nm, now_ns, &mut sent);
        }

        self.log_transitions(&step, now_ns);
        self.retry_reclaim();
        self.last = Some(step);
        self.publish_when_due(now_ns);
        TickReport {
            step,
            motor_torque_nm,
            frames_sent: sent,
            items_received: items,
        }
    }

    /// The step's answer to this tick's command: replied to the operator who sent it
    /// (an injected command has nobody waiting) and logged.
    fn answer_request(&mut self, step: &StepOutput, req_id: Option<u64>, now_ns: u64) {
        let Some((ok, message)) = step.reply else {
            return;
        };
        let id = req_id.unwrap_or(0);
        if req_id.is_some() {
            self.reply(id, ok, message, now_ns);
        }
        self.emit(LogEvent::Request {
            t_ns: now_ns,
            id,
            ok,
            message,
        });
    }

    /// The tick's frames to the drive, in the order the module doc gives: the torque
    /// command first (every tick), then the drive requests the step asked for.
    /// Returns the motor torque sent, N*m.
    fn send_commands<B: CanBus>(
        &mut self,
        bus: &mut B,
        step: &StepOutput,
        now_ns: u64,
        sent: &mut u32,
    ) -> f64 {
        let motor_torque_nm = self.core.params().encoder.motor_torque_nm(step.torque_nm);
        self.send_msg(
            bus,
            &Message::set_input_torque(motor_torque_nm),
            now_ns,
            sent,
        );
        let a = step.actions;
        if a.clear_errors {
            self.send_msg(bus, &Message::ClearErrors { identify: false }, now_ns, sent);
        }
        if a.configure {
            self.send_configuration(bus, now_ns, sent);
        }
        if a.closed_loop {
            self.send_msg(
                bus,
                &Message::SetAxisState(AxisState::ClosedLoopControl),
                now_ns,
                sent,
            );
        }
        if a.idle {
            self.send_msg(bus, &Message::SetAxisState(AxisState::Idle), now_ns, sent);
        }
        motor_torque_nm
    }

    /// Arming: torque control with passthrough input, the drive's limits and its
    /// velocity gains.
    fn send_configuration<B: CanBus>(&mut self, bus: &mut B, now_ns: u64, sent: &mut u32) {
        let limits = self.link.set_limits(self.core.params());
        self.send_msg(
            bus,
            &Message::SetControllerMode {
                control_mode: ControlMode::TorqueControl,
                input_mode: InputMode::Passthrough,
            },
            now_ns,
            sent,
        );
        self.send_msg(bus, &Message::SetLimits(limits), now_ns, sent);
        let gains = self.link.set_vel_gains();
        self.send_msg(bus, &gains, now_ns, sent);
    }

    /// Logs a state change and a new fault (with the drive setting it most likely
    /// points at), and a drive watchdog error the step cleared.
    fn log_transitions(&mut self, step: &StepOutput, now_ns: u64) {
        let before = self.last_state;
        if step.state != before {
            self.emit(LogEvent::State {
                t_ns: now_ns,
                from: before,
                to: step.state,
            });
            self.last_state = step.state;
        }
        if let Some(f) = step.new_fault {
            let hint = crate::daemon::diagnose::missing_setting(
                f,
                before,
                self.link.protocol,
                self.core.heartbeat(),
                self.core.estimator(),
            );
            self.last_fault_hint = hint;
            self.emit(LogEvent::Fault {
                t_ns: now_ns,
                fault: f,
                hint,
            });
        }
        if let Some(bits) = step.watchdog_cleared {
            self.emit(LogEvent::DriveWatchdogCleared {
                t_ns: now_ns,
                axis_error: bits,
                count: self.core.watchdog_clears(),
            });
        }
    }

    /// The tick count every tick; the status snapshot at the status rate, and on the
    /// next tick again when the last one could not be published.
    fn publish_when_due(&mut self, now_ns: u64) {
        if let Some(cell) = &self.links.status {
            cell.set_ticks(self.ticks);
        }
        if self.status_pending || self.ticks % self.status_every == 0 {
            self.status_pending = !self.publish(now_ns);
        }
    }

    fn send_telemetry<B: CanBus>(
        &mut self,
        bus: &mut B,
        s: &StepOutput,
        motor_torque_nm: f64,
        now_ns: u64,
        sent: &mut u32,
    ) {
        let p = &s.platform;
        let frames = telemetry::encode_platform(&telemetry::PlatformMotion {
            z_m: p.z_m,
            alpha_rad: p.alpha_rad,
            beta_rad: p.beta_rad,
            zd_m_s: p.z_m_s,
            alphad_rad_s: p.alpha_rad_s,
            betad_rad_s: p.beta_rad_s,
            peak_acc_g: self.turns.peak_acc_g(),
        });
        for f in &frames {
            self.send(bus, f, now_ns, sent);
        }
        let f = telemetry::encode_crank(&telemetry::CrankState {
            q_rad: s.crank.q_rad,
            qd_rad_s: s.crank.qd_rad_s,
            qdd_pred_rad_s2: s.qdd_pred_rad_s2,
            // The wire carries an angle residual: the speed residual times one period.
            residual_rad: s.residual_rad_s * self.period_ns as f64 * 1e-9,
        });
        self.send(bus, &f, now_ns, sent);
        let f = telemetry::encode_loop_state(&telemetry::LoopState {
            state_code: s.state.code(),
            fault_code: self.core.fault().map_or(0, |f| f.code()),
            // p99 of the cumulative histogram; at the telemetry rate only (a bucket scan).
            jitter_p99_us: self.jitter.quantile_ns(0.99) as f64 * 1e-3,
        });
        self.send(bus, &f, now_ns, sent);
        let f = telemetry::encode_loop_counters(&telemetry::LoopCounters {
            tick_count: self.ticks,
            overrun_count: self.overruns,
        });
        self.send(bus, &f, now_ns, sent);
        let limit = self
            .core
            .profile()
            .map_or(self.core.params().limits.torque_nm, |p| {
                p.limits.torque_nm.min(self.core.params().limits.torque_nm)
            });
        let f = telemetry::encode_torque(&telemetry::TorqueTelemetry {
            torque_command_nm: motor_torque_nm,
            torque_limit_nm: self.core.params().encoder.motor_torque_nm(limit).abs(),
        });
        self.send(bus, &f, now_ns, sent);
    }

    /// The status snapshot now (percentiles not filled: [`StatusCell::read`] does that).
    pub fn snapshot(&self, now_ns: u64) -> StatusSnapshot {
        let s = self.last;
        let hb = self.core.heartbeat();
        let (name, hash) = match self.core.profile() {
            Some(p) => (Name::new(p.name.as_str()), p.content_hash),
            None => (Name::default(), 0),
        };
        let crank = s.map(|s| s.crank).unwrap_or_default();
        StatusSnapshot {
            t_ns: now_ns,
            state: self.core.state(),
            fault: self.core.fault(),
            fault_history: *self.core.history(),
            profile_name: name,
            profile_hash: hash,
            crank_q_rad: crank.q_rad.rem_euclid(core::f64::consts::TAU),
            crank_speed_rad_s: crank.qd_rad_s,
            crank_hz: self.crank_hz(now_ns, crank.qd_rad_s),
            speed_ref_rad_s: s.and_then(|s| {
                if s.speed_ref_rad_s.is_finite() {
                    Some(s.speed_ref_rad_s)
                } else {
                    None
                }
            }),
            torque_nm: s.map_or(0.0, |s| s.torque_nm),
            platform: s.map(|s| s.platform).unwrap_or_default(),
            peak_acc_g: self.turns.peak_acc_g(),
            residual_rad_s: s.map_or(0.0, |s| s.residual_rad_s),
            limits: s.map_or(LimitFlags::none(), |s| s.limits).0,
            ticks: self.ticks,
            overruns: self.overruns,
            jitter: Default::default(),
            exec: Default::default(),
            frames: self.frames,
            drive_axis_state: hb.map_or(255, |h| match h.state {
                DriveState::Idle => AxisState::Idle.into(),
                DriveState::ClosedLoop => AxisState::ClosedLoopControl.into(),
                DriveState::Other(v) => v,
            }),
            drive_axis_error: hb.map_or(0, |h| h.axis_error),
            log_events_dropped: self.log_dropped,
        }
    }

    /// The crank (screen) frequency ([`TurnStats::crank_hz`]), Hz.
    fn crank_hz(&self, now_ns: u64, qd_rad_s: f64) -> f64 {
        self.turns.crank_hz(now_ns, qd_rad_s)
    }

    fn publish(&self, now_ns: u64) -> bool {
        match &self.links.status {
            Some(cell) => cell.try_publish(&self.snapshot(now_ns), &self.jitter, &self.exec),
            None => true,
        }
    }

    /// Leave the bus safely: axis idle, then zero torque as the very last command.
    /// Called by the runner on every exit path.
    pub fn shutdown<B: CanBus>(&mut self, bus: &mut B, now_ns: u64) {
        let mut sent = 0;
        self.send_msg(bus, &Message::set_input_torque(0.0), now_ns, &mut sent);
        self.send_msg(
            bus,
            &Message::SetAxisState(AxisState::Idle),
            now_ns,
            &mut sent,
        );
        self.send_msg(bus, &Message::set_input_torque(0.0), now_ns, &mut sent);
        let _ = self.publish(now_ns);
    }
}

fn profile_error_text(e: crate::control::profile::ProfileError) -> &'static str {
    use crate::control::profile::ProfileError as E;
    match e {
        E::NonFinite(_) => "profile refused: a number is not finite",
        E::LimitAboveDaemon(_) => "profile refused: a limit is not positive or exceeds the daemon's",
        E::BadTable => "profile refused: table empty, mismatched or angles not strictly increasing in [0, 2*pi)",
        E::TorqueAboveLimit => "profile refused: torque exceeds its torque limit",
        E::SpeedAboveLimit => "profile refused: target speed exceeds its speed limit",
        E::Negative(_) => "profile refused: a gain, a ramp or a hold time is negative",
        E::EmptySequence => "profile refused: the speed sequence has no steps",
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn set_limits_are_the_daemons_limits_at_the_motor_in_wire_units() {
        let mut p = DaemonConfig::default().control_params();
        p.limits.speed_rad_s = 60.0;
        p.limits.torque_nm = 0.5;
        p.encoder.gear_ratio = 2.0;
        let link = DriveLink {
            vel_limit_margin: 1.5,
            torque_constant_nm_per_a: 0.025,
            ..DriveLink::default()
        };
        let l = link.set_limits(&p);
        // 60 rad/s * 2 (gear) * 1.5 (margin) = 180 rad/s at the motor = 180 / 2 pi turn/s
        let want_turns_s = 180.0 / core::f64::consts::TAU;
        assert!(
            (f64::from(l.vel_limit_turns_s) - want_turns_s).abs() < 1e-4,
            "{l:?}"
        );
        // 0.5 N*m at the crank / 2 = 0.25 N*m at the motor, / 0.025 N*m/A = 10 A
        assert!((f64::from(l.current_limit_a) - 10.0).abs() < 1e-5, "{l:?}");
    }
}
