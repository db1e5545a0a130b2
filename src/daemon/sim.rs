//! Controller and virtual prototype in lock step on simulated time.
//!
//! [`SimRig`] puts a [`Controller`] and a [`vscreen_plant::Plant`] on one
//! in-process bus driven by a [`SimClock`]: each [`SimRig::step`] advances the
//! clock by one loop period, lets the plant run its service ticks up to that
//! time (it reads the commands of the previous tick and broadcasts its encoder
//! estimate), then runs one controller tick. The same code as in real time, only
//! the clock differs, so a 60 s scenario runs in a fraction of a second and is
//! deterministic. Tests, the tick benchmark and `vscreen demo --sim` use it.

use crate::can::cansimple::NodeId;
use crate::can::vbus::{VbusConfig, VbusEndpoint, VirtualBus};
use crate::can::{CanBus, Clock, SimClock};
use crate::config::DaemonConfig;
use crate::control::dynamics::ModelDynamics;
use crate::control::params::ControlParams;
use crate::daemon::controller::{Controller, DriveLink, Links, TickReport};
use vscreen_plant::{FaultPlan, Plant, PlantConfig};

/// The drive settings the daemon needs on the virtual prototype, as on a real
/// ODrive (see `crate::app::run`): encoder estimates every 1 ms, heartbeat
/// every 10 ms, watchdog on at 50 ms. Everything else is the plant's default
/// (torque mode's velocity limit stays at ODrive's default until the daemon's
/// Set_Limits raises it).
pub fn plant_config_for_daemon() -> PlantConfig {
    let mut p = PlantConfig::default();
    p.can.encoder_msg_rate_ms = 1;
    p.can.heartbeat_msg_rate_ms = 10;
    p.drive.enable_watchdog = true;
    p.drive.watchdog_timeout_s = 0.05;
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
    // The plant's motor: 4e-5 kg*m^2 of rotor, direct drive.
    c.model.rotor_inertia_kg_m2 = 4.0e-5;
    // The drive broadcasts its encoder every 1 ms whatever the loop rate: allow
    // 5 encoder periods of silence, counted in loop periods.
    c.faults.encoder_silent_periods = 5 * (rate_hz / 1000).max(1);
    c
}

/// The drive link a config describes.
pub fn drive_link(cfg: &DaemonConfig) -> DriveLink {
    DriveLink {
        node: NodeId::new(cfg.drive.node_id).unwrap_or(NodeId::ZERO),
        protocol: cfg.drive.protocol,
        torque_constant_nm_per_a: cfg.drive.torque_constant_nm_per_a,
        vel_limit_margin: cfg.drive.vel_limit_margin,
    }
}

/// Build the controller's model from the config (reference prototype unless a
/// params file is given).
pub fn model_for(cfg: &DaemonConfig) -> anyhow::Result<ModelDynamics> {
    let params = match &cfg.model.params_file {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .map_err(|e| anyhow::anyhow!("model.params_file {}: {e}", path.display()))?;
            vscreen_model::Params::from_toml_str(&text)
                .map_err(|e| anyhow::anyhow!("model.params_file {}: {e}", path.display()))?
        }
        None => vscreen_model::Params::reference(),
    };
    let model =
        vscreen_model::Model::new(params).map_err(|e| anyhow::anyhow!("controller model: {e}"))?;
    Ok(ModelDynamics::with_extra_inertia(
        model,
        cfg.model.rotor_inertia_kg_m2,
    ))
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
        let model = model_for(cfg)?;
        SimRig::with_model(cfg, model, plant_cfg, faults, links)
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
        let params: ControlParams = cfg.control_params();
        let ctl = Controller::new(
            params,
            model,
            drive_link(cfg),
            cfg.loop_.telemetry_hz,
            cfg.loop_.status_hz,
            links,
        );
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
