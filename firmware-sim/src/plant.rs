//! The plant: [`Drive`] + [`Mechanism`] + [`Encoder`] behind one CAN bus endpoint.
//!
//! Time is the caller's. [`Plant::advance_to`] runs every service tick due up to `now_ns`
//! (the same call in simulated time, with a [`vscreen_can::SimClock`] a test advances, and
//! in real time from [`run_realtime`]), so a simulated run is deterministic: same
//! configuration, same fault plan, same master frames → same bus traffic.
//!
//! One service tick (default every 1 ms) at time `t`:
//! 1. integrate the mechanism from the previous tick to `t` in substeps (RK4, 10 of 100 µs
//!    as built, 4 of 250 µs for the drawing: rates chosen by accuracy in
//!    `tests/substep_accuracy.rs` and [`crate::config::SimConfig::substep_hz`]) under the
//!    torque held since the previous tick, updating the encoder PLL at least at ODrive's
//!    8 kHz control rate ([`PLL_MIN_RATE_HZ`]) on the angle interpolated linearly within
//!    each substep (error ~h²·q̈/8 < 1e-5 rad, far below one encoder count);
//! 2. apply faults due at `t`, select the material load in force;
//! 3. drain the bus: decode each frame, hand the ones addressed to this node to the drive
//!    (every one feeds the watchdog), answer RTR requests at once;
//! 4. service the drive (reboot, watchdog, overspeed) and take its new torque;
//! 5. send the cyclic messages that are due (heartbeat, encoder estimates, ...), on an
//!    absolute schedule (`next += period`), so the rates do not drift.

use crate::config::{DriveConfig, PlantConfig};
use crate::drive::{Command, Drive, DriveErrors, Sensors};
use crate::encoder::Encoder;
use crate::fault::{FaultKind, FaultPlan, JAM_RAMP_S};
use crate::mechanism::{Mechanism, MechanismError};
use crate::prng::SplitMix64;
use serde::Serialize;
use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, Ordering};
use thiserror::Error;
use vscreen_can::cansimple::{
    self, AxisError, CmdId, EncoderCount, EncoderEstimates, Heartbeat, HeartbeatV05, Message,
    NodeId, ProtocolVersion, RebootAction, Version,
};
use vscreen_can::{BusEvent, CanBus, CanId, Clock, Deadlines, DurationNs, Frame, Rx};

/// The encoder PLL runs at least this often, Hz: ODrive updates its estimator in its
/// 8 kHz control loop, so the simulated PLL's dynamics (and its discrete-time stability,
/// `encoder.bandwidth_rad_s <= 0.5 * rate`) do not depend on the mechanism's substep.
pub const PLL_MIN_RATE_HZ: u32 = 8000;

/// PLL updates per mechanism substep at `substep_hz`: enough to reach [`PLL_MIN_RATE_HZ`].
pub const fn pll_updates_per_substep(substep_hz: u32) -> u32 {
    let n = PLL_MIN_RATE_HZ.div_ceil(if substep_hz == 0 { 1 } else { substep_hz });
    if n == 0 {
        1
    } else {
        n
    }
}

/// Capacity of each delay queue (transmit, receive), frames. Allocated once; a delay fault that
/// would hold more frames drops the excess (counted), as a full driver queue would.
pub const TX_DELAY_QUEUE_LEN: usize = 4096;

/// Most items drained from the bus in one tick; the rest wait for the next tick, so a
/// flood (garbage, a babbling node) cannot stall the physics.
pub const MAX_RX_PER_TICK: usize = 512;

/// Firmware version the simulated drive reports in Get_Version (0.6.11 on an S1, hw 4.4.58).
pub const REPORTED_VERSION: Version = Version {
    protocol_version: 2,
    hw_version_major: 4,
    hw_version_minor: 4,
    hw_version_variant: 58,
    fw_version_major: 0,
    fw_version_minor: 6,
    fw_version_revision: 11,
    fw_version_unreleased: 0,
};

/// Why a plant could not be built.
#[derive(Debug, Error)]
#[non_exhaustive]
pub enum PlantError {
    /// The configuration was refused.
    #[error(transparent)]
    Config(#[from] crate::config::PlantConfigError),
    /// The mechanism could not be built.
    #[error(transparent)]
    Mechanism(#[from] MechanismError),
    /// The fault plan was refused.
    #[error(transparent)]
    Fault(#[from] crate::fault::FaultError),
}

/// What the plant counted. All counters since start.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct PlantStats {
    /// Plant time reached, s.
    pub sim_time_s: f64,
    /// Service ticks run.
    pub ticks: u64,
    /// Frames read from the bus.
    pub rx_frames: u64,
    /// Received frames addressed to this node and decoded.
    pub rx_for_node: u64,
    /// Received frames for this node that did not decode (bad DLC, unknown command, ...).
    pub rx_decode_errors: u64,
    /// Received frames for other nodes or not CANSimple (ignored).
    pub rx_ignored: u64,
    /// Received frames thrown away by a drop fault.
    pub rx_dropped_fault: u64,
    /// Frames handed to the bus.
    pub tx_frames: u64,
    /// Frames thrown away by a drop fault.
    pub tx_dropped_fault: u64,
    /// Frames not sent because the node was silent, bus-off or rebooting.
    pub tx_suppressed: u64,
    /// Frames refused by the bus (back-pressure, bus-off, closed).
    pub tx_bus_errors: u64,
    /// Frames lost because a delay queue (tx or rx) was full.
    pub tx_delay_overflow: u64,
    /// Garbage frames sent.
    pub garbage_sent: u64,
    /// RTR requests answered.
    pub rtr_answered: u64,
    /// Bus events seen (bus-off, error-passive, ...).
    pub bus_events: u64,
    /// Errors reading the bus.
    pub rx_bus_errors: u64,
    /// Mechanism failures (non-finite state or model error): the mechanism is frozen after one.
    pub mechanism_failures: u64,
}

/// Live fault state (what the plan has switched on so far).
#[derive(Clone, Copy, Debug, Default)]
struct FaultState {
    drop_rx_p: f64,
    drop_tx_p: f64,
    delay_tx_ns: u64,
    delay_rx_ns: u64,
    silent: bool,
    bus_off: bool,
    garbage_period_ns: u64,
    next_garbage_ns: u64,
    jam_target_nm: f64,
    jam_start_ns: u64,
    jam_from_nm: f64,
    undervoltage: bool,
}

/// One periodic message schedule.
#[derive(Clone, Copy, Debug)]
struct Cyclic {
    period_ns: u64,
    next_ns: u64,
}

impl Cyclic {
    fn new(rate_ms: u32) -> Cyclic {
        Cyclic {
            period_ns: rate_ms as u64 * 1_000_000,
            next_ns: 0,
        }
    }
    /// True if due at `t`; advances the absolute schedule (skipping missed slots).
    fn due(&mut self, t: u64) -> bool {
        if self.period_ns == 0 || t < self.next_ns {
            return false;
        }
        self.next_ns += self.period_ns;
        if self.next_ns <= t {
            self.next_ns = t + self.period_ns;
        }
        true
    }
}

/// Hook called with a bus event to inject on the whole bus (the virtual bus's
/// `inject_event`); on SocketCAN there is none: bus-off just silences the plant.
pub type BusEventHook = Box<dyn FnMut(BusEvent) + Send>;

/// The virtual prototype on a bus.
pub struct Plant<B: CanBus> {
    cfg: PlantConfig,
    node: NodeId,
    version: ProtocolVersion,
    bus: B,
    drive: Drive,
    mech: Mechanism,
    encoder: Encoder,
    faults: FaultPlan,
    next_fault: usize,
    fs: FaultState,
    rng: SplitMix64,
    epoch_ns: u64,
    tick_ns: u64,
    substeps: u32,
    substep_s: f64,
    /// PLL updates per substep ([`pll_updates_per_substep`]).
    pll_updates: u32,
    /// Plant time of the next tick, ns since epoch.
    next_tick_ns: u64,
    ticks: u64,
    torque_nm: f64,
    bus_voltage_v: f64,
    heartbeat: Cyclic,
    encoder_msg: Cyclic,
    iq_msg: Cyclic,
    torques_msg: Cyclic,
    bus_msg: Cyclic,
    error_msg: Cyclic,
    encoder_count_msg: Cyclic,
    delayed: VecDeque<(u64, Frame)>,
    rx_delayed: VecDeque<(u64, Frame)>,
    stats: PlantStats,
    bus_event_hook: Option<BusEventHook>,
    mechanism_failed: bool,
    last_bus_event: Option<BusEvent>,
    undervoltage_low: bool,
}

impl<B: CanBus> std::fmt::Debug for Plant<B> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Plant")
            .field("node", &self.node)
            .field("t_s", &self.time_s())
            .field("state", &self.drive.state())
            .finish_non_exhaustive()
    }
}

impl<B: CanBus> Plant<B> {
    /// A plant with no faults, its clock epoch at 0 ns (simulated time from 0).
    pub fn new(cfg: PlantConfig, bus: B) -> Result<Plant<B>, PlantError> {
        Plant::with_faults(cfg, bus, FaultPlan::none())
    }

    /// A plant with a fault plan.
    pub fn with_faults(
        cfg: PlantConfig,
        bus: B,
        faults: FaultPlan,
    ) -> Result<Plant<B>, PlantError> {
        cfg.validate()?;
        for f in faults.faults() {
            f.validate()?;
        }
        let mech = Mechanism::new(&cfg)?;
        let e = cfg.encoder;
        let encoder = Encoder::new(
            e.cpr,
            e.bandwidth_rad_s,
            e.noise_counts_std.hypot(cfg.build.encoder.noise_counts_std),
            e.seed,
            cfg.sim.q0_rad,
        )
        .with_start_turns(e.start_turns);
        let node =
            NodeId::new(cfg.can.node_id).map_err(|_| crate::config::PlantConfigError::Invalid {
                field: "can.node_id".into(),
                value: cfg.can.node_id.to_string(),
                expected: "0..=63",
            })?;
        let version = cfg.can.protocol;
        let tick_ns = 1_000_000_000 / cfg.sim.service_hz as u64;
        let substeps = cfg.sim.substep_hz / cfg.sim.service_hz;
        let c = cfg.can;
        Ok(Plant {
            node,
            version,
            bus,
            drive: Drive::new(DriveConfig {
                // The firmware line decides where the watchdog is checked (see the field).
                watchdog_checked_in_every_state: Some(
                    cfg.drive
                        .watchdog_checked_in_every_state
                        .unwrap_or(cfg.can.protocol == ProtocolVersion::V0_5),
                ),
                ..cfg.drive
            }),
            mech,
            encoder,
            faults,
            next_fault: 0,
            fs: FaultState::default(),
            // A different stream from the encoder noise, derived from the same seed.
            rng: SplitMix64::new(e.seed ^ 0xFA17_FA17_FA17_FA17),
            epoch_ns: 0,
            tick_ns,
            substeps,
            substep_s: 1.0 / cfg.sim.substep_hz as f64,
            pll_updates: pll_updates_per_substep(cfg.sim.substep_hz),
            next_tick_ns: 0,
            ticks: 0,
            torque_nm: 0.0,
            bus_voltage_v: cfg.drive.bus_voltage_v,
            heartbeat: Cyclic::new(c.heartbeat_msg_rate_ms),
            encoder_msg: Cyclic::new(c.encoder_msg_rate_ms),
            iq_msg: Cyclic::new(c.iq_msg_rate_ms),
            torques_msg: Cyclic::new(c.torques_msg_rate_ms),
            bus_msg: Cyclic::new(c.bus_voltage_msg_rate_ms),
            error_msg: Cyclic::new(c.error_msg_rate_ms),
            encoder_count_msg: Cyclic::new(c.encoder_count_msg_rate_ms),
            delayed: VecDeque::with_capacity(TX_DELAY_QUEUE_LEN),
            rx_delayed: VecDeque::with_capacity(TX_DELAY_QUEUE_LEN),
            stats: PlantStats::default(),
            bus_event_hook: None,
            mechanism_failed: false,
            last_bus_event: None,
            undervoltage_low: false,
            cfg,
        })
    }

    /// Set the clock time that is plant time 0 (call before the first `advance_to`; the
    /// real-time runner sets it to the clock's time at start).
    pub fn set_epoch_ns(&mut self, epoch_ns: u64) {
        self.epoch_ns = epoch_ns;
    }

    /// Install the hook through which bus-off / restart faults reach the whole bus.
    pub fn set_bus_event_hook(&mut self, hook: BusEventHook) {
        self.bus_event_hook = Some(hook);
    }

    /// Convenience: route bus faults to a [`vscreen_can::VirtualBus`].
    pub fn attach_vbus(&mut self, vbus: vscreen_can::VirtualBus) {
        self.set_bus_event_hook(Box::new(move |ev| vbus.inject_event(ev)));
    }

    /// Run every service tick due up to clock time `now_ns`.
    pub fn advance_to(&mut self, now_ns: u64) {
        let t_rel = now_ns.saturating_sub(self.epoch_ns);
        while self.next_tick_ns <= t_rel {
            let t = self.next_tick_ns;
            if self.ticks > 0 {
                self.integrate();
            }
            self.service(t);
            self.ticks += 1;
            self.next_tick_ns += self.tick_ns;
        }
        self.stats.ticks = self.ticks;
        self.stats.sim_time_s = self.time_s();
    }

    /// Plant time of the last tick run, s.
    pub fn time_s(&self) -> f64 {
        if self.ticks == 0 {
            0.0
        } else {
            (self.next_tick_ns - self.tick_ns) as f64 * 1e-9
        }
    }

    /// The clock time that is plant time 0, ns (its service deadlines are multiples of
    /// [`Plant::tick_ns`] after it).
    pub fn epoch_ns(&self) -> u64 {
        self.epoch_ns
    }

    /// Service period, ns.
    pub fn tick_ns(&self) -> u64 {
        self.tick_ns
    }

    /// The drive (state, errors, limits).
    pub fn drive(&self) -> &Drive {
        &self.drive
    }
    /// The mechanism (true crank state).
    pub fn mechanism(&self) -> &Mechanism {
        &self.mech
    }
    /// The encoder and estimator.
    pub fn encoder(&self) -> &Encoder {
        &self.encoder
    }
    /// The configuration.
    pub fn config(&self) -> &PlantConfig {
        &self.cfg
    }
    /// Counters.
    pub fn stats(&self) -> PlantStats {
        self.stats
    }
    /// The bus endpoint.
    pub fn bus(&self) -> &B {
        &self.bus
    }
    /// Torque applied to the mechanism over the present tick, N·m.
    pub fn torque_nm(&self) -> f64 {
        self.torque_nm
    }
    /// DC bus voltage, V.
    pub fn bus_voltage_v(&self) -> f64 {
        self.bus_voltage_v
    }
    /// The last bus event the plant's endpoint reported.
    pub fn last_bus_event(&self) -> Option<BusEvent> {
        self.last_bus_event
    }

    fn integrate(&mut self) {
        if self.mechanism_failed {
            return;
        }
        let k = self.pll_updates;
        let dt_pll = self.substep_s / k as f64;
        for _ in 0..self.substeps {
            let a0 = self.mech.encoder_angle_rad();
            if let Err(e) = self.mech.step(self.torque_nm, self.substep_s) {
                // A failed model is a broken plant: freeze it, trip the drive, say so once.
                log::error!("plant mechanism failed: {e}");
                self.stats.mechanism_failures += 1;
                self.mechanism_failed = true;
                self.drive.raise(DriveErrors::OVER_CURRENT);
                return;
            }
            let a1 = self.mech.encoder_angle_rad();
            for j in 1..=k {
                let a = a0 + (a1 - a0) * (j as f64 / k as f64);
                self.encoder.update(a, dt_pll);
            }
        }
    }

    fn apply_faults(&mut self, t: u64) {
        while let Some(f) = self.faults.faults().get(self.next_fault).copied() {
            if (f.at_s * 1e9) as u64 > t {
                break;
            }
            self.next_fault += 1;
            log::info!("plant fault at {:.3} s: {:?}", t as f64 * 1e-9, f.kind);
            match f.kind {
                FaultKind::DropRx { probability } => self.fs.drop_rx_p = probability,
                FaultKind::DropTx { probability } => self.fs.drop_tx_p = probability,
                FaultKind::DelayTx { delay_s } => self.fs.delay_tx_ns = (delay_s * 1e9) as u64,
                FaultKind::DelayRx { delay_s } => self.fs.delay_rx_ns = (delay_s * 1e9) as u64,
                FaultKind::EncoderFreeze => self.encoder.set_frozen(true),
                FaultKind::EncoderResume => self.encoder.set_frozen(false),
                FaultKind::Silent => self.fs.silent = true,
                FaultKind::Resume => self.fs.silent = false,
                FaultKind::OverCurrent => self.drive.raise(DriveErrors::OVER_CURRENT),
                FaultKind::UnderVoltage => self.fs.undervoltage = true,
                FaultKind::Jam { friction_nm } => {
                    self.fs.jam_from_nm = self.mech.jam_friction_nm();
                    self.fs.jam_target_nm = friction_nm;
                    self.fs.jam_start_ns = t;
                }
                FaultKind::BrokenStrut => self.mech.break_strut(),
                FaultKind::Garbage { rate_hz } => {
                    self.fs.garbage_period_ns = if rate_hz > 0.0 {
                        (1e9 / rate_hz) as u64
                    } else {
                        0
                    };
                    self.fs.next_garbage_ns = t;
                }
                FaultKind::BusOff => {
                    self.fs.bus_off = true;
                    if let Some(h) = self.bus_event_hook.as_mut() {
                        h(BusEvent::BusOff);
                    }
                }
                FaultKind::BusRestart => {
                    self.fs.bus_off = false;
                    if let Some(h) = self.bus_event_hook.as_mut() {
                        h(BusEvent::Restarted);
                    }
                }
            }
        }
    }

    fn sensors(&self) -> Sensors {
        Sensors {
            pos_estimate_turns: self.encoder.pos_estimate_turns(),
            vel_estimate_turn_s: self.encoder.vel_estimate_turn_s(),
            bus_voltage_v: self.bus_voltage_v,
            shaft_speed_rad_s: self.mech.rotor_rad_s(),
        }
    }

    fn service(&mut self, t: u64) {
        self.apply_faults(t);
        let t_s = t as f64 * 1e-9;
        self.mech.set_time(t_s);
        if self.fs.jam_target_nm != self.mech.jam_friction_nm() {
            let ramp = ((t - self.fs.jam_start_ns) as f64 * 1e-9 / JAM_RAMP_S).min(1.0);
            self.mech.set_jam_friction_nm(
                self.fs.jam_from_nm + ramp * (self.fs.jam_target_nm - self.fs.jam_from_nm),
            );
        }
        // Under-voltage: the supply sags to a third of nominal (a tripped PSU, a flat pack),
        // and at least 10 % below the trip level so that it trips whatever the config.
        self.bus_voltage_v = if self.fs.undervoltage {
            (self.cfg.drive.bus_voltage_v / 3.0).min(0.9 * self.cfg.drive.undervoltage_trip_v)
        } else {
            self.cfg.drive.bus_voltage_v
        };
        let low = self.bus_voltage_v < self.cfg.drive.undervoltage_trip_v;
        if low != self.undervoltage_low {
            self.undervoltage_low = low;
            self.drive.set_undervoltage(low);
        }
        self.flush_delayed(t);
        self.receive(t);
        let sensors = self.sensors();
        let dt_s = self.tick_ns as f64 * 1e-9;
        self.torque_nm = self.drive.service(t, dt_s, &sensors);
        self.send_cyclic(t);
        self.send_garbage(t);
    }

    /// True if the node may transmit now.
    fn can_transmit(&self) -> bool {
        !(self.fs.silent || self.fs.bus_off || self.drive.is_rebooting())
    }

    fn flush_delayed(&mut self, t: u64) {
        while let Some(&(release, frame)) = self.delayed.front() {
            if release > t {
                break;
            }
            self.delayed.pop_front();
            self.put_on_bus(&frame);
        }
    }

    fn put_on_bus(&mut self, frame: &Frame) {
        if !self.can_transmit() {
            self.stats.tx_suppressed += 1;
            return;
        }
        match self.bus.try_send(frame) {
            Ok(()) => self.stats.tx_frames += 1,
            Err(_) => self.stats.tx_bus_errors += 1,
        }
    }

    /// Transmit through the fault filters (silence, drop, delay).
    fn transmit(&mut self, t: u64, msg: &Message) {
        if !self.can_transmit() {
            self.stats.tx_suppressed += 1;
            return;
        }
        if self.fs.drop_tx_p > 0.0 && self.rng.chance(self.fs.drop_tx_p) {
            self.stats.tx_dropped_fault += 1;
            return;
        }
        let frame = cansimple::encode(self.node, msg);
        if self.fs.delay_tx_ns > 0 {
            if self.delayed.len() >= TX_DELAY_QUEUE_LEN {
                self.stats.tx_delay_overflow += 1;
            } else {
                self.delayed.push_back((t + self.fs.delay_tx_ns, frame));
            }
            return;
        }
        self.put_on_bus(&frame);
    }

    fn receive(&mut self, t: u64) {
        while let Some(&(release, frame)) = self.rx_delayed.front() {
            if release > t {
                break;
            }
            self.rx_delayed.pop_front();
            self.handle_frame(t, &frame);
        }
        for _ in 0..MAX_RX_PER_TICK {
            let item = match self.bus.try_recv() {
                Ok(Some(item)) => item,
                Ok(None) => break,
                Err(_) => {
                    self.stats.rx_bus_errors += 1;
                    break;
                }
            };
            let frame = match item {
                Rx::Event(ev) => {
                    self.stats.bus_events += 1;
                    self.last_bus_event = Some(ev);
                    continue;
                }
                Rx::Frame(r) => r.frame,
            };
            self.stats.rx_frames += 1;
            // A bus-off controller hears nothing.
            if self.fs.bus_off {
                self.stats.rx_dropped_fault += 1;
                continue;
            }
            if self.fs.drop_rx_p > 0.0 && self.rng.chance(self.fs.drop_rx_p) {
                self.stats.rx_dropped_fault += 1;
                continue;
            }
            if self.fs.delay_rx_ns > 0 {
                if self.rx_delayed.len() >= TX_DELAY_QUEUE_LEN {
                    self.stats.tx_delay_overflow += 1;
                } else {
                    self.rx_delayed.push_back((t + self.fs.delay_rx_ns, frame));
                }
                continue;
            }
            self.handle_frame(t, &frame);
        }
    }

    fn handle_frame(&mut self, t: u64, frame: &Frame) {
        let CanId::Standard(raw) = frame.id() else {
            self.stats.rx_ignored += 1;
            return;
        };
        if cansimple::split_id(raw).0 != self.node {
            self.stats.rx_ignored += 1;
            return;
        }
        let msg = match cansimple::decode(frame, self.version) {
            Ok((_, m)) => m,
            Err(_) => {
                // ODrive feeds the watchdog for any frame on its node id, even one it cannot parse.
                self.stats.rx_decode_errors += 1;
                self.drive.handle(t, Command::Other);
                return;
            }
        };
        self.stats.rx_for_node += 1;
        let cmd = match msg {
            Message::SetAxisState(s) => Command::SetAxisState(s),
            Message::SetControllerMode {
                control_mode,
                input_mode,
            } => Command::SetControllerMode {
                control_mode,
                input_mode,
            },
            Message::SetInputTorque { torque_nm } => Command::SetInputTorque(torque_nm as f64),
            Message::SetLimits(l) => Command::SetLimits {
                vel_limit_turn_s: l.vel_limit_turns_s as f64,
                current_limit_a: l.current_limit_a as f64,
            },
            Message::Estop => Command::Estop,
            Message::ClearErrors { .. } => Command::ClearErrors,
            // Save/erase configuration also reboot on ODrive. DFU (0.6 Enter_DFU_Mode) is
            // not emulated beyond what the master sees: the node leaves the bus, as a reboot.
            Message::Reboot(
                RebootAction::Reboot
                | RebootAction::SaveConfiguration
                | RebootAction::EraseConfiguration,
            )
            | Message::EnterDfuMode => Command::Reboot,
            Message::SetVelGains {
                vel_gain_nm_per_turn_s,
                ..
            } => Command::SetVelGain(vel_gain_nm_per_turn_s as f64),
            _ => Command::Other,
        };
        let seen = self.drive.handle(t, cmd);
        if seen {
            if let Message::Request(c) = msg {
                // fw-v0.5.6 does nothing with a frame on the heartbeat id, RTR or not
                // (`can_simple.cpp:66-68`); it only fed the watchdog (`:60`).
                if c == CmdId::Heartbeat && self.version == ProtocolVersion::V0_5 {
                    return;
                }
                if let Some(reply) = self.reply_for(c) {
                    self.stats.rtr_answered += 1;
                    self.transmit(t, &reply);
                }
            }
        }
    }

    /// Pos_Estimate as the drive sends it: its float32 (so it degrades with the count
    /// as ODrive's does), modulo the circular range when that mapping is on.
    fn wire_pos_estimate_turns(&self) -> f32 {
        let pos = self.encoder.pos_estimate_turns();
        let range = self.cfg.encoder.circular_range_turns;
        // fw-v0.5.6 sends `pos_estimate_linear` whatever `circular_setpoints` says
        // (`can_simple.cpp` get_encoder_estimates_callback): no circular CAN value there.
        if range > 0.0 && self.version != ProtocolVersion::V0_5 {
            // f32 rounding can land exactly on the range: keep it in [0, range).
            let w = pos.rem_euclid(range) as f32;
            if w as f64 >= range {
                0.0
            } else {
                w
            }
        } else {
            pos as f32
        }
    }

    fn axis_error(&self, e: DriveErrors) -> AxisError {
        match self.version {
            ProtocolVersion::V0_5 => AxisError(e.to_bits_v05()),
            _ => AxisError(e.to_bits_v06()),
        }
    }

    /// The message answering (or broadcasting) `cmd`, as the drive would send it now.
    fn reply_for(&self, cmd: CmdId) -> Option<Message> {
        let d = &self.drive;
        Some(match cmd {
            CmdId::GetVersion => Message::Version(REPORTED_VERSION),
            CmdId::Heartbeat => match self.version {
                ProtocolVersion::V0_5 => Message::HeartbeatV05(HeartbeatV05 {
                    axis_error: self.axis_error(d.errors()),
                    axis_state: self.drive.state(),
                    motor_error_flag: d.errors().contains(DriveErrors::OVER_CURRENT),
                    encoder_error_flag: false,
                    controller_error_flag: d
                        .errors()
                        .contains(DriveErrors::VELOCITY_LIMIT_VIOLATION),
                    trajectory_done: true,
                }),
                _ => Message::Heartbeat(Heartbeat {
                    axis_error: self.axis_error(d.errors()),
                    axis_state: self.drive.state(),
                    procedure_result: d.procedure_result() as u8,
                    trajectory_done: true,
                }),
            },
            CmdId::GetError => match self.version {
                ProtocolVersion::V0_5 => Message::MotorErrorV05 {
                    // 0.5.x MotorError CURRENT_LIMIT_VIOLATION.
                    motor_error: if d.errors().contains(DriveErrors::OVER_CURRENT) {
                        0x1000
                    } else {
                        0
                    },
                },
                _ => Message::Error {
                    active_errors: self.axis_error(d.errors()),
                    disarm_reason: self.axis_error(d.disarm_reason()),
                },
            },
            CmdId::GetEncoderEstimates => Message::EncoderEstimates(EncoderEstimates {
                pos_turns: self.wire_pos_estimate_turns(),
                vel_turns_s: self.encoder.vel_estimate_turn_s() as f32,
            }),
            // fw-v0.5.6 `can_simple.cpp:262-272`: the raw counts, exact integers.
            CmdId::GetEncoderCount => Message::EncoderCount(EncoderCount {
                shadow_count: self.encoder.shadow_count(),
                count_in_cpr: self.encoder.count_in_cpr(),
            }),
            CmdId::GetIq => {
                let iq = d.iq_a() as f32;
                Message::Iq {
                    iq_setpoint_a: iq,
                    iq_measured_a: iq,
                }
            }
            CmdId::GetBusVoltageCurrent => Message::BusVoltageCurrent {
                bus_voltage_v: self.bus_voltage_v as f32,
                bus_current_a: d.bus_current_a(&self.sensors()) as f32,
            },
            CmdId::GetTorques => Message::Torques {
                torque_target_nm: d.torque_setpoint_nm() as f32,
                torque_estimate_nm: d.torque_output_nm() as f32,
            },
            _ => return None,
        })
    }

    fn send_cyclic(&mut self, t: u64) {
        if self.drive.is_rebooting() {
            return;
        }
        // The counts right after the estimates, as fw-v0.5.6's `service_stack` list
        // has them in one pass (`can_simple.cpp:409-420`): the master pairs them.
        let pairs = [
            (0usize, CmdId::Heartbeat),
            (1, CmdId::GetEncoderEstimates),
            (6, CmdId::GetEncoderCount),
            (2, CmdId::GetIq),
            (3, CmdId::GetTorques),
            (4, CmdId::GetBusVoltageCurrent),
            (5, CmdId::GetError),
        ];
        for (i, cmd) in pairs {
            let sched = match i {
                0 => &mut self.heartbeat,
                1 => &mut self.encoder_msg,
                2 => &mut self.iq_msg,
                3 => &mut self.torques_msg,
                4 => &mut self.bus_msg,
                5 => &mut self.error_msg,
                _ => &mut self.encoder_count_msg,
            };
            if !sched.due(t) || !cmd.exists_in(self.version) {
                continue;
            }
            if let Some(m) = self.reply_for(cmd) {
                self.transmit(t, &m);
            }
        }
    }

    fn send_garbage(&mut self, t: u64) {
        if self.fs.garbage_period_ns == 0 {
            return;
        }
        while self.fs.next_garbage_ns <= t {
            self.fs.next_garbage_ns += self.fs.garbage_period_ns;
            let id = self.rng.below(0x800) as u16;
            let len = self.rng.below(9) as usize;
            let bytes = self.rng.next_u64().to_le_bytes();
            if let Ok(frame) = Frame::new(CanId::Standard(id), &bytes[..len]) {
                self.stats.garbage_sent += 1;
                // Garbage bypasses drop/delay but not silence: a silent node sends nothing.
                self.put_on_bus(&frame);
            }
        }
    }
}

/// What the real-time runner measured.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct RealtimeStats {
    /// Service deadlines met or run late.
    pub periods: u64,
    /// Deadlines missed: a service ended at or after the next deadline (the one overrun
    /// rule of [`vscreen_can::Deadlines`]). The plant's simulated time never falls
    /// behind: the next service runs every tick due; the phase is kept.
    pub overruns: u64,
    /// Worst lateness of a wake-up, µs.
    pub max_late_us: f64,
    /// Mean lateness of a wake-up, µs.
    pub mean_late_us: f64,
}

/// Run `plant` in real time on `clock` until `stop` is set or `max_s` seconds have
/// passed (None: until stopped). Absolute deadlines `start + k·period`
/// ([`vscreen_can::Deadlines`]): sleep error does not accumulate; a late wake-up runs
/// every tick due, so simulated time never drifts from the clock.
pub fn run_realtime<B: CanBus, C: Clock>(
    plant: &mut Plant<B>,
    clock: &C,
    stop: &AtomicBool,
    max_s: Option<f64>,
) -> RealtimeStats {
    run_realtime_with(plant, clock, stop, max_s, |_| {})
}

/// As [`run_realtime`], calling `after_service` with the plant after each service (the
/// demo publishes the true crank state from there).
pub fn run_realtime_with<B: CanBus, C: Clock, F: FnMut(&Plant<B>)>(
    plant: &mut Plant<B>,
    clock: &C,
    stop: &AtomicBool,
    max_s: Option<f64>,
    mut after_service: F,
) -> RealtimeStats {
    let start = clock.now();
    plant.set_epoch_ns(start.as_ns());
    let mut deadlines = Deadlines::starting_at(start, DurationNs::from_ns(plant.tick_ns()));
    let end = max_s.map(|s| start + DurationNs::from_secs_f64(s));
    let mut stats = RealtimeStats::default();
    let mut late_sum_ns = 0.0;
    while !stop.load(Ordering::Relaxed) {
        if end.is_some_and(|e| deadlines.next() > e) {
            break;
        }
        let wake = deadlines.wait(clock);
        let late_ns = wake.late.as_ns() as f64;
        late_sum_ns += late_ns;
        stats.max_late_us = stats.max_late_us.max(late_ns * 1e-3);
        // Never run past the end: a late last wake-up must not add ticks beyond `max_s`.
        plant.advance_to(end.map_or(wake.wake, |e| wake.wake.min(e)).as_ns());
        after_service(plant);
        stats.periods += 1;
        if deadlines.complete(clock.now()).is_some() {
            stats.overruns += 1;
        }
    }
    // An overrun that skipped the last deadline before `max_s` ended the loop with
    // the plant short of it (500 of 501 ticks on a loaded host): serve what is due.
    if let Some(e) = end {
        if !stop.load(Ordering::Relaxed) {
            let before = plant.stats().ticks;
            plant.advance_to(e.as_ns());
            if plant.stats().ticks != before {
                after_service(plant);
            }
        }
    }
    if stats.periods > 0 {
        stats.mean_late_us = late_sum_ns / stats.periods as f64 * 1e-3;
    }
    stats
}

/// Run a plant in real time on its own thread (the in-process demo's use). Returns the
/// plant and the runner's statistics when `stop` is set or `max_s` has passed.
pub fn spawn_realtime<B, C>(
    mut plant: Plant<B>,
    clock: C,
    stop: std::sync::Arc<AtomicBool>,
    max_s: Option<f64>,
) -> std::io::Result<std::thread::JoinHandle<(Plant<B>, RealtimeStats)>>
where
    B: CanBus + 'static,
    C: Clock + 'static,
{
    std::thread::Builder::new()
        .name("vscreen-plant".into())
        .spawn(move || {
            let stats = run_realtime(&mut plant, &clock, &stop, max_s);
            (plant, stats)
        })
}
