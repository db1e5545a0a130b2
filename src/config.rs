//! The daemon's configuration file (`/etc/vscreen/vscreen.toml`).
//!
//! Every section and field has a default, so an empty file is a 1 kHz daemon on
//! `can0` driving node 0 (firmware 0.6.x) with the reference prototype's model.
//! Unknown fields are refused (a typo never silently falls back to a default),
//! and [`DaemonConfig::validate`] names the offending field by its TOML path.
//!
//! ```toml
//! [bus]
//! iface = "can0"            # or "virtual" (in-process bus, for tests)
//! bitrate_bps = 1000000     # for the bus budget only; the kernel sets the bitrate
//! encoder_msg_rate_ms = 1   # the drive's broadcast periods (set with odrivetool), for the
//! heartbeat_msg_rate_ms = 10  # bus budget: worst-case load above 80 % is refused
//! [drive]
//! node_id = 0
//! protocol = "0.6"          # "0.5" for ODrive v3.x boards
//! torque_constant_nm_per_a = 0.0306   # 8.27 / KV; maps the torque limit to Set_Limits' current
//! [loop]
//! rate_hz = 1000            # 100 ..= 4000
//! telemetry_hz = 100
//! [limits]
//! torque_nm = 0.5
//! slew_nm_s = 50.0
//! speed_rad_s = 60.0        # overspeed fault
//! [encoder]
//! gear_ratio = 1.0          # motor turns per crank turn
//! direction = 1
//! zero_offset_rad = 0.0
//! [faults]
//! encoder_silent_periods = 5
//! heartbeat_timeout_s = 0.3
//! residual_bound_rad_s = 0.5
//! residual_bound_per_rad_s = 0.05
//! load_bound_nm = 0.1
//! residual_persistence_s = 0.1
//! [rt]
//! sched_fifo_priority = 80  # 0: leave the scheduler alone
//! cpu_affinity = [1]
//! mlockall = true
//! [operator]
//! socket_path = "/run/vscreen/control.sock"
//! state_dir = "/var/lib/vscreen"
//! status_group = "vscreen-status"
//! operator_group = "vscreen-operator"
//! autostart = false
//! [model]
//! params_file = "/etc/vscreen/model.toml"   # vscreen_model::Params overrides; absent: reference
//! masses_kg = [0.013, 0.083, 0.065, 0.082, 0.044]   # inline overrides (vscreen identify writes these)
//! friction = { viscous_nm_per_rad_s = 2e-4, coulomb_nm = 4.5e-3 }
//! rotor_inertia_kg_m2 = 4e-5
//! torque_delay_s = 0.0      # command to effect on the measured speed (vscreen identify measures it)
//! ```

use crate::control::dynamics::ModelDynamics;
use crate::control::params::{
    ControlParams, EncoderConfig, FaultThresholds, ParamError, StopConfig,
};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use thiserror::Error;

pub mod bus_budget;

pub use crate::control::params::Limits;

/// Largest configuration file read, bytes (the example is ~3 KiB; a megabyte is a
/// wrong file).
pub const MAX_CONFIG_BYTES: u64 = 1 << 20;

/// Why a configuration was refused.
#[derive(Debug, Error)]
#[non_exhaustive]
pub enum ConfigError {
    /// The file is not a regular file, is a link, is too large, or could not be read.
    #[error("config {0}")]
    File(#[from] crate::safe_fs::SafeFsError),
    /// The TOML did not parse, or has an unknown or mistyped field (the message
    /// names the key, the line and the column).
    #[error("config {file}: {message}")]
    Toml {
        /// The file (or `<string>`).
        file: String,
        /// The parser's message.
        message: String,
    },
    /// `[model] params_file` could not be read as a regular, bounded file.
    #[error("model.params_file {}: {source}", path.display())]
    ModelParamsFile {
        /// The file.
        path: PathBuf,
        /// Why (the OS error, a link, not a regular file, too large).
        #[source]
        source: crate::safe_fs::SafeFsError,
    },
    /// `[model] params_file` did not parse, or describes a mechanism that cannot be built.
    #[error("model.params_file {}: {message}", path.display())]
    ModelParams {
        /// The file.
        path: PathBuf,
        /// The model's message (which field, why).
        message: String,
    },
    /// The reference prototype's model could not be built (a bug, not an operator's error).
    #[error("the reference prototype's model: {0}")]
    ReferenceModel(String),
    /// The speed loop could not be described from the model (its inertia).
    #[error("the speed loop's plant: {0}")]
    SpeedLoop(#[source] crate::control::stability::SpeedLoopError),
    /// The drive's node id is out of CANSimple's range.
    #[error("drive.node_id: {0}")]
    NodeId(#[from] crate::can::cansimple::NodeIdError),
    /// A control parameter is out of range.
    #[error("config {file}: {source}")]
    Param {
        /// The file.
        file: String,
        /// The field and what was expected.
        #[source]
        source: ParamError,
    },
    /// Another field is out of range.
    #[error("config {file}: {field} = {value}: {expected}")]
    Invalid {
        /// The file.
        file: String,
        /// TOML path of the field.
        field: &'static str,
        /// The value found, as text.
        value: String,
        /// What was expected.
        expected: &'static str,
    },
    /// The drive's torque-mode speed clamp would cut the torque limit at the top speed.
    #[error(
        "config {file}: drive.vel_gain_nm_per_rad_s = {vel_gain}: the drive clamps torque to \
         (vel_limit - |vel|) * vel_gain in torque mode (ODrive controller.cpp:137-141), which \
         leaves {available_nm:.4} N*m at the overspeed threshold, below the torque limit \
         {torque_nm:.4} N*m at the motor; set drive.vel_gain_nm_per_rad_s >= {needed:.5} \
         (the daemon sends it with Set_Vel_Gains when arming), or raise drive.vel_limit_margin"
    )]
    VelGainClamp {
        /// The file.
        file: String,
        /// The configured gain.
        vel_gain: f64,
        /// The smallest gain that leaves the torque limit.
        needed: f64,
        /// What the clamp leaves at the top speed, N*m at the motor.
        available_nm: f64,
        /// The torque limit at the motor, N*m.
        torque_nm: f64,
    },
    /// The schedule's worst-case bus load is above [`crate::config::bus_budget::LOAD_LIMIT_PERCENT`].
    #[error(
        "config {file}: bus load too high for a real wire, above 80 %: {breakdown}; \
         lower loop.rate_hz, loop.telemetry_hz or the drive's broadcast rates \
         (bus.encoder_msg_rate_ms, bus.heartbeat_msg_rate_ms), or raise bus.bitrate_bps"
    )]
    BusLoad {
        /// The file.
        file: String,
        /// Stream by stream, with the total.
        breakdown: String,
    },
}

/// Which CANSimple dialect the drive speaks: the codec's own enum, `"0.6"` (S1, Pro, Micro;
/// the default) or `"0.5"` (v3.x boards) in the file.
pub use crate::can::cansimple::ProtocolVersion;

/// `[bus]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct BusConfig {
    /// SocketCAN interface (`can0`, `vcan0`), or `virtual` for the in-process bus.
    pub iface: String,
    /// Bus bitrate, bit/s (for the bus budget; the interface's bitrate is set by
    /// systemd-networkd or `ip link`).
    pub bitrate_bps: u32,
    /// The drive's encoder broadcast period (`axis0.config.can.encoder_msg_rate_ms`), ms,
    /// 1..=1000, whole ms as on the drive: the encoder streams at 1 kHz at most, so a
    /// 4 kHz loop reads a fresh estimate every fourth tick. For the bus budget
    /// ([`crate::config::bus_budget`]).
    pub encoder_msg_rate_ms: u32,
    /// The drive's heartbeat period (`axis0.config.can.heartbeat_msg_rate_ms`), ms,
    /// 1..=1000. For the bus budget.
    pub heartbeat_msg_rate_ms: u32,
    /// Firmware 0.5.x only: the drive's Get_Encoder_Count period
    /// (`axis0.config.can.encoder_count_rate_ms`), ms, 1..=1000; the crank angle comes from
    /// these counts on 0.5.x. For the bus budget (ignored on 0.6.x, which has no such message).
    pub encoder_count_msg_rate_ms: u32,
}

impl Default for BusConfig {
    fn default() -> Self {
        BusConfig {
            iface: "can0".into(),
            bitrate_bps: 1_000_000,
            // The settings the README asks for on the drive.
            encoder_msg_rate_ms: 1,
            heartbeat_msg_rate_ms: 10,
            encoder_count_msg_rate_ms: 1,
        }
    }
}

/// `[drive]`: the ODrive axis.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct DriveSection {
    /// CANSimple node id (`axis0.config.can.node_id`), 0..=62 (dimensionless).
    pub node_id: u8,
    /// The drive's firmware generation, the CANSimple dialect: "0.6" (ODrive 0.6.x:
    /// S1, Pro, Micro) or "0.5" (ODrive 0.5.x: v3.x boards).
    #[schemars(with = "String")]
    pub protocol: ProtocolVersion,
    /// Motor torque constant, N*m/A (ODrive: 8.27 / KV). Used to send a current limit
    /// that matches the daemon's torque limit.
    pub torque_constant_nm_per_a: f64,
    /// The drive's own velocity limit is set to this multiple of the daemon's overspeed
    /// threshold (at the motor), so that the drive's torque-mode speed limiting never
    /// acts before the daemon's overspeed fault does (a dimensionless factor >= 1).
    pub vel_limit_margin: f64,
    /// The drive's `controller.config.vel_gain` in SI, N*m*s/rad (ODrive's N*m/(turn/s) is
    /// 2 pi times this), sent with Set_Vel_Gains (0x1B, in turns) when arming. In torque control ODrive clamps the torque to
    /// `(vel_limit - |vel|) * vel_gain` (fw-v0.5.6 `controller.cpp:137-141`, applied at
    /// `:388-393` with `enable_torque_mode_vel_limit`, on by default), so this gain and
    /// `vel_limit_margin` decide how much torque is left at the top speed; a config whose
    /// torque limit that clamp would cut is refused. Default ODrive's 1/6 N*m/(turn/s)
    /// (`controller.hpp:28`) = 0.02653 N*m per rad/s. Spelled `vel_gain_nm_s_per_rad` before
    /// the unit-suffix convention; that key still loads.
    #[serde(alias = "vel_gain_nm_s_per_rad")]
    pub vel_gain_nm_per_rad_s: f64,
    /// `controller.config.vel_integrator_gain` in SI, N*m/rad, sent in the same frame (not
    /// used in torque control). Default ODrive's 1/3 N*m/turn (`controller.hpp:30`).
    pub vel_integrator_gain_nm_per_rad: f64,
}

impl Default for DriveSection {
    fn default() -> Self {
        DriveSection {
            node_id: 0,
            protocol: ProtocolVersion::V0_6,
            // ODrive S1's onboard motor data: 8.27 / 270 KV.
            torque_constant_nm_per_a: 8.27 / 270.0,
            vel_limit_margin: 1.5,
            vel_gain_nm_per_rad_s: 1.0 / 6.0 / core::f64::consts::TAU,
            vel_integrator_gain_nm_per_rad: 1.0 / 3.0 / core::f64::consts::TAU,
        }
    }
}

/// `[loop]`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct LoopSection {
    /// Loop rate, Hz (100 ..= 4000).
    pub rate_hz: u32,
    /// Telemetry rate, Hz (at most the loop rate; 0 disables telemetry).
    pub telemetry_hz: u32,
    /// Status snapshot rate for the control socket and the watchdog, Hz.
    pub status_hz: u32,
}

impl Default for LoopSection {
    fn default() -> Self {
        LoopSection {
            rate_hz: 1000,
            telemetry_hz: 100,
            status_hz: 100,
        }
    }
}

/// `[rt]`: optional real-time setup; each item is reported when refused.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct RtConfig {
    /// SCHED_FIFO priority of the loop thread, 1..=99 (dimensionless); 0 leaves the
    /// scheduler alone.
    pub sched_fifo_priority: u8,
    /// CPUs the loop thread may run on (empty: any).
    pub cpu_affinity: Vec<usize>,
    /// Lock all memory (mlockall) so the loop never page-faults.
    pub mlockall: bool,
}

/// `[operator]`: the control socket and persistence.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct OperatorSection {
    /// Control socket path.
    pub socket_path: PathBuf,
    /// Where the active profile is persisted.
    pub state_dir: PathBuf,
    /// Group whose members may read status (absent: anyone who can connect).
    pub status_group: Option<String>,
    /// Group whose members may change state and profile (absent: root only).
    pub operator_group: Option<String>,
    /// Start the screen after a restart if a profile was restored.
    pub autostart: bool,
    /// A profile file to load at start when none is persisted (optional).
    pub default_profile: Option<PathBuf>,
}

impl Default for OperatorSection {
    fn default() -> Self {
        OperatorSection {
            socket_path: "/run/vscreen/control.sock".into(),
            state_dir: "/var/lib/vscreen".into(),
            status_group: None,
            operator_group: None,
            autostart: false,
            default_profile: None,
        }
    }
}

/// `[model]`: the controller's model of the mechanism.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct ModelSection {
    /// A `vscreen_model::Params` TOML file (overrides on the reference prototype);
    /// absent: the reference prototype.
    pub params_file: Option<PathBuf>,
    /// Rotor inertia reflected to the crank (`J_rotor * gear_ratio^2`), kg*m^2.
    pub rotor_inertia_kg_m2: f64,
    /// Inline link masses, kg (over `params_file` or the reference), e.g. as written by
    /// `vscreen identify`.
    pub masses_kg: Option<[f64; 5]>,
    /// Inline geometry (a partial table keeps the reference's other lengths).
    #[schemars(with = "Option<serde_json::Value>")]
    pub geometry: Option<vscreen_model::Geometry>,
    /// Inline gravity, m/s^2.
    pub gravity_m_s2: Option<f64>,
    /// Inline R1 friction.
    #[schemars(with = "Option<serde_json::Value>")]
    pub friction: Option<vscreen_model::Friction>,
    /// Inline material load.
    #[schemars(with = "Option<serde_json::Value>")]
    pub load: Option<vscreen_model::MaterialLoad>,
    /// Time from a torque command to its effect on the measured crank speed, s
    /// (0 to 3 loop periods; `vscreen identify` measures it). Default 0.
    pub torque_delay_s: f64,
}

/// The whole daemon configuration.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct DaemonConfig {
    /// The CAN bus.
    pub bus: BusConfig,
    /// The drive.
    pub drive: DriveSection,
    /// Loop and telemetry rates.
    #[serde(rename = "loop")]
    pub loop_: LoopSection,
    /// Limits the daemon enforces.
    pub limits: Limits,
    /// Encoder mapping.
    pub encoder: EncoderConfig,
    /// Fault thresholds.
    pub faults: FaultThresholds,
    /// Stopping behaviour.
    pub stop: StopConfig,
    /// Real-time setup.
    pub rt: RtConfig,
    /// Control socket and persistence.
    pub operator: OperatorSection,
    /// The controller's model.
    pub model: ModelSection,
}

impl DaemonConfig {
    /// Parse TOML text (`file` names it in errors), then validate.
    pub fn from_toml_str(file: &str, text: &str) -> Result<DaemonConfig, ConfigError> {
        let cfg: DaemonConfig = toml::from_str(text).map_err(|e| ConfigError::Toml {
            file: file.into(),
            message: e.to_string(),
        })?;
        cfg.validate(file)?;
        Ok(cfg)
    }

    /// Read, parse and validate a file.
    pub fn load(path: &Path) -> Result<DaemonConfig, ConfigError> {
        // read as a file (issue 10 item 5): not through a link, not a FIFO or a
        // device, and bounded
        let text = crate::safe_fs::read_text(path, MAX_CONFIG_BYTES, None)?;
        DaemonConfig::from_toml_str(&path.display().to_string(), &text)
    }

    /// The mechanism model: `[model] params_file`'s parameters, else the reference
    /// prototype's. Start-up only (reads the file).
    ///
    /// Inline fields of `[model]` (`masses_kg`, `geometry`, `gravity_m_s2`, `friction`,
    /// `load`) override the file's (or the reference's) values.
    pub fn mechanism_model(&self) -> Result<vscreen_model::Model, ConfigError> {
        let m = &self.model;
        let inline = m.masses_kg.is_some()
            || m.geometry.is_some()
            || m.gravity_m_s2.is_some()
            || m.friction.is_some()
            || m.load.is_some();
        let overlay = |mut p: vscreen_model::Params| {
            if let Some(v) = m.masses_kg {
                p.masses_kg = v;
            }
            if let Some(v) = m.geometry {
                p.geometry = v;
            }
            if let Some(v) = m.gravity_m_s2 {
                p.gravity_m_s2 = v;
            }
            if let Some(v) = m.friction {
                p.friction = v;
            }
            if m.load.is_some() {
                p.load = m.load;
            }
            p
        };
        let Some(path) = &self.model.params_file else {
            let p = overlay(vscreen_model::Params::reference());
            return vscreen_model::Model::new(p).map_err(|e| {
                if inline {
                    ConfigError::ModelParams {
                        path: "[model] (inline)".into(),
                        message: e.to_string(),
                    }
                } else {
                    ConfigError::ReferenceModel(e.to_string())
                }
            });
        };
        let text = crate::safe_fs::read_text(path, MAX_CONFIG_BYTES, None).map_err(|source| {
            ConfigError::ModelParamsFile {
                path: path.clone(),
                source,
            }
        })?;
        let bad = |message: String| ConfigError::ModelParams {
            path: path.clone(),
            message,
        };
        let params = vscreen_model::Params::from_toml_str(&text).map_err(|e| bad(e.to_string()))?;
        vscreen_model::Model::new(overlay(params)).map_err(|e| bad(e.to_string()))
    }

    /// The controller's model: [`DaemonConfig::mechanism_model`] plus the motor's rotor
    /// inertia at R1 (`[model] rotor_inertia_kg_m2`). Start-up only.
    pub fn model(&self) -> Result<ModelDynamics, ConfigError> {
        Ok(ModelDynamics::with_extra_inertia(
            self.mechanism_model()?,
            self.model.rotor_inertia_kg_m2,
        ))
    }

    /// The speed loop the profiles' and the stop's PI gains are judged against
    /// ([`crate::control::stability`]): the mechanism's inertia range over a turn plus
    /// the rotor, at `loop.rate_hz`. Builds the model (start-up and checks only).
    pub fn speed_loop(&self) -> Result<crate::control::stability::SpeedLoop, ConfigError> {
        crate::control::stability::SpeedLoop::from_model(
            &self.mechanism_model()?,
            self.model.rotor_inertia_kg_m2,
            f64::from(self.loop_.rate_hz),
        )
        .map_err(ConfigError::SpeedLoop)
    }

    /// The drive's CANSimple node id (an error, never a silent node 0, when out of range).
    pub fn node_id(&self) -> Result<crate::can::cansimple::NodeId, ConfigError> {
        Ok(crate::can::cansimple::NodeId::new(self.drive.node_id)?)
    }

    /// The control step's parameters.
    pub fn control_params(&self) -> ControlParams {
        ControlParams {
            period_s: 1.0 / self.loop_.rate_hz as f64,
            limits: self.limits,
            encoder: self.encoder,
            faults: self.faults,
            stop: self.stop,
            torque_delay_s: self.model.torque_delay_s,
        }
    }

    /// ODrive's torque-mode speed clamp at the top speed the daemon allows: the drive's
    /// velocity limit is `vel_limit_margin` times the overspeed threshold (both at the
    /// motor), so at the threshold `(margin - 1) * threshold * vel_gain` N*m are left
    /// (fw-v0.5.6 `controller.cpp:137-141`). `Some((vel_gain needed, N*m*s/rad; torque
    /// left, N*m))` when that is below the torque limit at the motor.
    pub fn torque_mode_clamp_cut(&self) -> Option<(f64, f64)> {
        let g = self.encoder.gear_ratio;
        let headroom_rad_s = (self.drive.vel_limit_margin - 1.0) * self.limits.speed_rad_s * g;
        let torque_motor_nm = self.limits.torque_nm / g;
        let left_nm = headroom_rad_s * self.drive.vel_gain_nm_per_rad_s;
        if left_nm < torque_motor_nm {
            Some((
                torque_motor_nm / headroom_rad_s.max(f64::MIN_POSITIVE),
                left_nm,
            ))
        } else {
            None
        }
    }

    /// Check every field; the error names the first bad one.
    pub fn validate(&self, file: &str) -> Result<(), ConfigError> {
        let invalid =
            |field: &'static str, value: String, expected: &'static str| ConfigError::Invalid {
                file: file.into(),
                field,
                value,
                expected,
            };
        if !(100..=4000).contains(&self.loop_.rate_hz) {
            return Err(invalid(
                "loop.rate_hz",
                self.loop_.rate_hz.to_string(),
                "100 ..= 4000 Hz",
            ));
        }
        if self.loop_.telemetry_hz > self.loop_.rate_hz {
            return Err(invalid(
                "loop.telemetry_hz",
                self.loop_.telemetry_hz.to_string(),
                "0 ..= loop.rate_hz",
            ));
        }
        if self.loop_.status_hz == 0 || self.loop_.status_hz > self.loop_.rate_hz {
            return Err(invalid(
                "loop.status_hz",
                self.loop_.status_hz.to_string(),
                "1 ..= loop.rate_hz",
            ));
        }
        if self.bus.iface.is_empty() || self.bus.iface.len() > 15 {
            return Err(invalid(
                "bus.iface",
                self.bus.iface.clone(),
                "an interface name of 1..=15 bytes, or \"virtual\"",
            ));
        }
        if !(10_000..=1_000_000).contains(&self.bus.bitrate_bps) {
            return Err(invalid(
                "bus.bitrate_bps",
                self.bus.bitrate_bps.to_string(),
                "10000 ..= 1000000 bit/s",
            ));
        }
        for (field, ms) in [
            ("bus.encoder_msg_rate_ms", self.bus.encoder_msg_rate_ms),
            (
                "bus.encoder_count_msg_rate_ms",
                self.bus.encoder_count_msg_rate_ms,
            ),
            ("bus.heartbeat_msg_rate_ms", self.bus.heartbeat_msg_rate_ms),
        ] {
            if !(1..=1000).contains(&ms) {
                return Err(invalid(field, ms.to_string(), "1 ..= 1000 ms"));
            }
        }
        // 63 (0x3F) is CANSimple's broadcast id.
        if self.drive.node_id > 62 {
            return Err(invalid(
                "drive.node_id",
                self.drive.node_id.to_string(),
                "0 ..= 62",
            ));
        }
        let kt = self.drive.torque_constant_nm_per_a;
        if !(kt.is_finite() && kt > 0.0) {
            return Err(invalid(
                "drive.torque_constant_nm_per_a",
                crate::numfmt::Num(kt).to_string(),
                "a positive torque constant, N*m/A",
            ));
        }
        let m = self.drive.vel_limit_margin;
        // above 100 the drive's own limit protects nothing, and 1e300 made
        // the velocity limit sent at start non-finite (issue 10 item 10)
        if !(m.is_finite() && (1.0..=100.0).contains(&m)) {
            return Err(invalid(
                "drive.vel_limit_margin",
                crate::numfmt::Num(m).to_string(),
                "a factor in 1 ..= 100",
            ));
        }
        // the current limit sent to the drive at start: no ODrive drives more
        // than 120 A, so 1000 A is a typo bound (1e300 N*m faulted non_finite)
        let amps = self.limits.torque_nm / self.drive.torque_constant_nm_per_a;
        if !(amps.is_finite() && amps <= 1000.0) {
            return Err(invalid(
                "limits.torque_nm",
                crate::numfmt::Num(self.limits.torque_nm).to_string(),
                "a torque whose current (limits.torque_nm / drive.torque_constant_nm_per_a) is at most 1000 A",
            ));
        }
        for (field, g) in [
            (
                "drive.vel_gain_nm_per_rad_s",
                self.drive.vel_gain_nm_per_rad_s,
            ),
            (
                "drive.vel_integrator_gain_nm_per_rad",
                self.drive.vel_integrator_gain_nm_per_rad,
            ),
        ] {
            if !(g.is_finite() && (0.0..=1e3).contains(&g)) {
                return Err(invalid(field, g.to_string(), "a gain in 0 ..= 1000"));
            }
        }
        if self.rt.sched_fifo_priority > 99 {
            return Err(invalid(
                "rt.sched_fifo_priority",
                self.rt.sched_fifo_priority.to_string(),
                "0 (off) ..= 99",
            ));
        }
        if let Some(cpu) = self.rt.cpu_affinity.iter().find(|&&c| c >= 1024) {
            return Err(invalid(
                "rt.cpu_affinity",
                cpu.to_string(),
                "CPU numbers below 1024",
            ));
        }
        let j = self.model.rotor_inertia_kg_m2;
        // the prototype's whole mechanism is ~1e-2 kg*m^2 at the crank; a
        // rotor of 1 kg*m^2 is a typo (1e300 faulted non_finite at start)
        if !(j.is_finite() && (0.0..=1.0).contains(&j)) {
            return Err(invalid(
                "model.rotor_inertia_kg_m2",
                crate::numfmt::Num(j).to_string(),
                "an inertia in 0 ..= 1 kg*m^2",
            ));
        }
        self.control_params()
            .validate()
            .map_err(|source| ConfigError::Param {
                file: file.into(),
                source,
            })?;
        // after the parameters: it divides by encoder.gear_ratio, whose bound should be
        // the message when that is the typo
        if let Some((needed, have)) = self.torque_mode_clamp_cut() {
            return Err(ConfigError::VelGainClamp {
                file: file.into(),
                vel_gain: self.drive.vel_gain_nm_per_rad_s,
                needed,
                available_nm: have,
                torque_nm: self.limits.torque_nm / self.encoder.gear_ratio,
            });
        }
        crate::config::bus_budget::check(self).map_err(|e| ConfigError::BusLoad {
            file: file.into(),
            breakdown: e.breakdown,
        })?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn empty_file_is_the_documented_default() {
        let c = DaemonConfig::from_toml_str("t", "").unwrap();
        assert_eq!(c.loop_.rate_hz, 1000);
        assert_eq!(c.loop_.telemetry_hz, 100);
        assert_eq!(c.faults.encoder_silent_periods, 5);
        assert_eq!(c.bus.iface, "can0");
    }

    #[test]
    fn module_doc_example_parses() {
        let doc = include_str!("config.rs");
        let start = doc.find("//! ```toml").unwrap();
        let end = start + doc[start..].find("//! ```\n").unwrap();
        let text: String = doc[start..end]
            .lines()
            .skip(1)
            .map(|l| l.trim_start_matches("//!").strip_prefix(' ').unwrap_or(""))
            .collect::<Vec<_>>()
            .join("\n");
        let c = DaemonConfig::from_toml_str("doc", &text).unwrap();
        assert_eq!(c.rt.sched_fifo_priority, 80);
        assert_eq!(c.model.rotor_inertia_kg_m2, 4e-5);
    }

    #[test]
    fn errors_name_the_field() {
        let e = DaemonConfig::from_toml_str("t", "[loop]\nrate_hz = 5000\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("loop.rate_hz"), "{e}");
        let e = DaemonConfig::from_toml_str("t", "[limits]\ntorque_nm = -1.0\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("limits.torque_nm"), "{e}");
        let e = DaemonConfig::from_toml_str("t", "[faults]\nencoder_silent = 3\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("encoder_silent"), "{e}");
        let e = DaemonConfig::from_toml_str("t", "[drive]\nnode_id = 63\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("drive.node_id"), "{e}");
        let e = DaemonConfig::from_toml_str("t", "[drive]\nprotocol = \"0.7\"\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("protocol"), "{e}");
        // the spellings the file names, into the codec's enum
        assert!(e.contains("0.6") && e.contains("0.5"), "{e}");
        let c = DaemonConfig::from_toml_str("t", "[drive]\nprotocol = \"0.5\"\n").unwrap();
        assert_eq!(c.drive.protocol, ProtocolVersion::V0_5);
        assert_eq!(
            DaemonConfig::default().drive.protocol,
            ProtocolVersion::V0_6
        );
        let e = DaemonConfig::from_toml_str("t", "[bus]\nencoder_msg_rate_ms = 0\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("bus.encoder_msg_rate_ms = 0"), "{e}");
    }

    #[test]
    fn a_schedule_the_wire_cannot_carry_is_refused() {
        // 4 kHz fits at 1 Mbit/s (61.85 %), not at 500 kbit/s (123.7 %).
        assert!(DaemonConfig::from_toml_str("t", "[loop]\nrate_hz = 4000\n").is_ok());
        let e = DaemonConfig::from_toml_str(
            "t",
            "[bus]\nbitrate_bps = 500000\n[loop]\nrate_hz = 4000\n",
        )
        .unwrap_err();
        assert!(matches!(e, ConfigError::BusLoad { .. }), "{e:?}");
        let e = e.to_string();
        assert!(e.contains("total 123.7 % of 500000 bit/s"), "{e}");
        assert!(e.contains("lower loop.rate_hz"), "{e}");
    }

    #[test]
    fn the_builders_refuse_what_they_cannot_build() {
        // a node id out of CANSimple's range is an error, never node 0
        let mut c = DaemonConfig::default();
        c.drive.node_id = 64;
        let e = c.node_id().unwrap_err().to_string();
        assert!(e.contains("drive.node_id") && e.contains("64"), "{e}");
        c.drive.node_id = 7;
        assert_eq!(c.node_id().unwrap().get(), 7);

        // the reference model by default, with the configured rotor inertia
        let mut c = DaemonConfig::default();
        c.model.rotor_inertia_kg_m2 = 3e-5;
        assert_eq!(c.model().unwrap().extra_inertia_kg_m2(), 3e-5);

        // a params file that is missing, or that does not parse, is named
        c.model.params_file = Some("/nonexistent/vscreen-model.toml".into());
        let e = c.model().unwrap_err().to_string();
        assert!(
            e.contains("model.params_file /nonexistent/vscreen-model.toml"),
            "{e}"
        );
        let path = std::env::temp_dir().join(format!("vscreen-model-{}.toml", std::process::id()));
        std::fs::write(&path, "no_such_field = 1\n").unwrap();
        c.model.params_file = Some(path.clone());
        let e = c.mechanism_model().unwrap_err();
        let _ = std::fs::remove_file(&path);
        assert!(matches!(e, ConfigError::ModelParams { .. }), "{e:?}");
        assert!(e.to_string().contains("no_such_field"), "{e}");
    }

    #[test]
    fn the_old_unit_spellings_still_load() {
        // N*m*s/rad was spelled "nm_s_per_rad"; the convention is "nm_per_rad_s"
        let c = DaemonConfig::from_toml_str("t", "[stop]\nkp_nm_s_per_rad = 0.031\n").unwrap();
        assert_eq!(c.control_params().stop.kp_nm_per_rad_s, 0.031);
        let p = vscreen_model::Params::from_toml_str("[friction]\nviscous_nm_s_per_rad = 2e-4\n")
            .unwrap();
        assert_eq!(p.friction.viscous_nm_per_rad_s, 2e-4);
        // N*m/s was also spelled "nm_per_s"
        let c = DaemonConfig::from_toml_str(
            "t",
            "[drive]\nvel_gain_nm_s_per_rad = 0.04\n[limits]\nslew_nm_per_s = 20.0\n\
             [stop]\nspeed_limit_gain_nm_s_per_rad = 0.07\n",
        )
        .unwrap();
        assert_eq!(c.drive.vel_gain_nm_per_rad_s, 0.04);
        let p = c.control_params();
        assert_eq!(p.limits.slew_nm_s, 20.0);
        assert_eq!(p.stop.speed_limit_gain_nm_per_rad_s, 0.07);
    }

    /// Issue 10 item 5 for the configuration: read as a file, with the same checks
    /// as profiles and the state file (a link to /dev/zero grew RSS until out of
    /// memory; a FIFO blocked the start for ever).
    #[test]
    fn the_config_is_read_as_a_regular_bounded_file() {
        let dir = std::env::temp_dir().join(format!("vscreen-cfg-file-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let link = dir.join("link.toml");
        std::os::unix::fs::symlink("/dev/zero", &link).unwrap();
        let fifo = dir.join("fifo.toml");
        let c = std::ffi::CString::new(fifo.to_str().unwrap()).unwrap();
        // SAFETY: a valid NUL-terminated path.
        assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
        let big = dir.join("big.toml");
        std::fs::write(&big, vec![b'#'; MAX_CONFIG_BYTES as usize + 1]).unwrap();
        for (path, want) in [
            (&link, "symbolic link"),
            (&fifo, "FIFO"),
            (&big, "limit"),
            (&dir, "directory"),
        ] {
            let e = DaemonConfig::load(path).unwrap_err().to_string();
            assert!(
                e.contains(want) && e.contains(&*path.to_string_lossy()),
                "{}: {e}",
                path.display()
            );
        }
        let ok = dir.join("ok.toml");
        std::fs::write(&ok, "[loop]\nrate_hz = 500\n").unwrap();
        assert_eq!(DaemonConfig::load(&ok).unwrap().loop_.rate_hz, 500);
        let _ = std::fs::remove_dir_all(&dir);
    }
}
