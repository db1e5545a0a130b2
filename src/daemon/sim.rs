//! Controller and virtual prototype in lock step on simulated time.
//!
//! [`SimRig`] puts a [`Controller`] and a [`vscreen_plant::Plant`] on one
//! in-process bus driven by a [`SimClock`]: each [`SimRig::step`] advances the
//! clock by one loop period, lets the plant run its service ticks up to that
//! time (it reads the commands of the previous tick and broadcasts its encoder
//! estimate), then runs one controller tick. The same code as in real time, only
//! the clock differs, so a 60 s scenario runs in a fraction of a second and is
//! deterministic. Tests, the tick benchmark and `vscreen demo --sim` use it.

use crate::can::vbus::{VbusConfig, VbusEndpoint, VirtualBus};
use crate::can::{CanBus, Clock, SimClock};
use crate::config::DaemonConfig;
use crate::control::dynamics::ModelDynamics;
use crate::daemon::controller::{Controller, Links, TickReport};
use vscreen_plant::config::ProtocolVersion;
use vscreen_plant::{FaultPlan, Plant, PlantConfig};

/// The drive settings the daemon needs on the virtual prototype, as on a real
/// ODrive (see `crate::app::run`): encoder estimates every 1 ms, heartbeat
/// every 10 ms, watchdog on at 50 ms. Everything else is the plant's default
/// (torque mode's velocity limit stays at ODrive's default until the daemon's
/// Set_Limits raises it). The mechanism is the reference *drawing* (the controller's
/// twin, [`PlantConfig::drawing`]); the machine as built is
/// [`as_built_plant_config_for_daemon`].
pub fn plant_config_for_daemon() -> PlantConfig {
    with_daemon_drive_settings(PlantConfig::drawing())
}

/// The prototype as built ([`PlantConfig::default`]: its own masses, inertias, joint
/// friction, motor and coupling) with the drive settings the daemon needs.
pub fn as_built_plant_config_for_daemon() -> PlantConfig {
    with_daemon_drive_settings(PlantConfig::default())
}

/// Set on `p` what the daemon needs of the drive (see [`plant_config_for_daemon`]).
pub fn with_daemon_drive_settings(mut p: PlantConfig) -> PlantConfig {
    p.can.encoder_msg_rate_ms = 1;
    p.can.heartbeat_msg_rate_ms = 10;
    p.drive.enable_watchdog = true;
    p.drive.watchdog_timeout_s = 0.05;
    // 0.6.x: Pos_Estimate in [0, 1) turn (one crank turn, direct drive), so its
    // float32 keeps its resolution however long the drive has run (see
    // `control::estimator`). 0.5.x has no such mapping on CAN and ignores it.
    p.encoder.circular_range_turns = 1.0;
    let protocol = p.can.protocol;
    with_protocol(p, protocol)
}

/// `p` speaking firmware `protocol`, with what the daemon needs of that firmware line: on
/// 0.5.x Get_Encoder_Count every 1 ms (`axis0.config.can.encoder_count_rate_ms = 1`: the
/// crank angle comes from its exact counts); 0.6.x has no such message.
pub fn with_protocol(mut p: PlantConfig, protocol: ProtocolVersion) -> PlantConfig {
    p.can.protocol = protocol;
    p.can.encoder_count_msg_rate_ms = match protocol {
        ProtocolVersion::V0_5 => 1,
        _ => 0,
    };
    p
}

/// The daemon configuration the rig and the demo use: the defaults, on the virtual
/// bus, with the motor's rotor inertia known to the model.
pub fn daemon_config_for_sim(rate_hz: u32) -> DaemonConfig {
    let mut c = DaemonConfig::default();
    c.bus.iface = "virtual".into();
    c.loop_.rate_hz = rate_hz;
    c.loop_.telemetry_hz = 100.min(rate_hz);
    c.loop_.status_hz = 100.min(rate_hz);
    // The plant's motor: 4e-5 kg*m^2 of rotor, direct drive, a 16384-count encoder.
    c.model.rotor_inertia_kg_m2 = 4.0e-5;
    c.encoder.cpr = vscreen_plant::config::EncoderConfig::default().cpr;
    // The drive broadcasts its encoder every 1 ms whatever the loop rate: allow
    // 5 encoder periods of silence, counted in loop periods.
    c.faults.encoder_silent_periods = 5 * (rate_hz / 1000).max(1);
    c
}

/// Controller + plant on a simulated clock.
pub struct SimRig {
    /// The simulated clock.
    pub clock: SimClock,
    /// The bus.
    pub vbus: VirtualBus,
    /// The virtual prototype.
    pub plant: Plant<VbusEndpoint>,
    /// The controller under test.
    pub ctl: Controller<ModelDynamics>,
    /// The controller's endpoint.
    pub bus: VbusEndpoint,
    /// A tap that sees every frame (tests read what went on the bus).
    pub tap: VbusEndpoint,
}

impl SimRig {
    /// A rig with `cfg` for the daemon, `plant_cfg` and `faults` for the plant.
    pub fn new(
        cfg: &DaemonConfig,
        plant_cfg: PlantConfig,
        faults: FaultPlan,
        links: Links,
    ) -> anyhow::Result<SimRig> {
        SimRig::with_model(cfg, cfg.model()?, plant_cfg, faults, links)
    }

    /// As [`SimRig::new`] with the controller's model given (e.g. with identified friction).
    pub fn with_model(
        cfg: &DaemonConfig,
        model: ModelDynamics,
        plant_cfg: PlantConfig,
        faults: FaultPlan,
        links: Links,
    ) -> anyhow::Result<SimRig> {
        cfg.validate("sim")?;
        let clock = SimClock::new();
        let vbus = VirtualBus::new(VbusConfig::default(), clock.clone());
        let bus = vbus.endpoint("vscreen");
        let tap = vbus.tap("tap");
        let mut plant = Plant::with_faults(plant_cfg, vbus.endpoint("plant"), faults)?;
        plant.attach_vbus(vbus.clone());
        let ctl = Controller::with_model(cfg, model, links)?;
        Ok(SimRig {
            clock,
            vbus,
            plant,
            ctl,
            bus,
            tap,
        })
    }

    /// Default rig at `rate_hz`: default daemon config for the sim, the plant as the
    /// daemon needs it, no faults.
    pub fn default_at(rate_hz: u32) -> anyhow::Result<SimRig> {
        SimRig::new(
            &daemon_config_for_sim(rate_hz),
            plant_config_for_daemon(),
            FaultPlan::none(),
            Links::default(),
        )
    }

    /// Hot path: one loop period: the plant up to the new time, then one controller tick.
    pub fn step(&mut self) -> TickReport {
        self.clock.advance_ns(self.ctl.period_ns());
        let now = self.clock.now_ns();
        self.plant.advance_to(now);
        self.ctl.tick(now, &mut self.bus)
    }

    /// Run `seconds`, calling `f` after every tick with the report and the plant.
    pub fn run_for<F: FnMut(&TickReport, &Plant<VbusEndpoint>)>(&mut self, seconds: f64, mut f: F) {
        let n = (seconds * 1e9 / self.ctl.period_ns() as f64).round() as u64;
        for _ in 0..n {
            let r = self.step();
            f(&r, &self.plant);
        }
    }

    /// Drain and return the frames the tap saw since the last call.
    pub fn tapped(&mut self) -> Vec<crate::can::Received> {
        let mut v = Vec::new();
        while let Ok(Some(item)) = self.tap.try_recv() {
            if let crate::can::Rx::Frame(r) = item {
                v.push(r);
            }
        }
        v
    }
}
