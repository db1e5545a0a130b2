//! The plant's configuration (`plant.toml`): what one would set on a real ODrive with
//! `odrivetool` before putting it on the bus, plus the simulated mechanism behind it.
//!
//! Every section and field has a default (`#[serde(default)]`), so an empty file is the
//! reference prototype on a drive with ODrive's factory settings; an unknown field is
//! refused (`deny_unknown_fields`) so that a typo never silently falls back to a default,
//! and [`PlantConfig::validate`] names the offending field by its TOML path.
//!
//! ```toml
//! [can]
//! node_id = 0
//! encoder_msg_rate_ms = 1      # a 1 kHz master needs estimates every 1 ms
//! [drive]
//! enable_watchdog = true
//! watchdog_timeout_s = 0.05
//! vel_limit_turn_s = 10.0
//! [model]                       # the plant's own mechanism (vscreen_model::Params)
//! masses_kg = [0.013, 0.083, 0.065, 0.090, 0.044]
//! [model.friction]
//! coulomb_nm = 0.002
//! [[load_schedule]]             # material arriving on the screen
//! at_s = 2.0
//! mass_kg = 0.05
//! ```

use crate::build::BuildConfig;
use serde::{Deserialize, Serialize};
use thiserror::Error;
use vscreen_model::Params;

/// Why a plant configuration was refused. Each variant names the field (TOML path).
#[derive(Debug, Clone, PartialEq, Error)]
#[non_exhaustive]
pub enum PlantConfigError {
    /// The TOML did not parse, or has an unknown or mistyped field (the `toml` crate's
    /// message names the key, the line and the column).
    #[error("plant config: {0}")]
    Toml(String),
    /// A field's value is not acceptable.
    #[error("plant config: {field} = {value}: {expected}")]
    Invalid {
        /// TOML path of the field, e.g. `drive.watchdog_timeout_s`.
        field: String,
        /// The value found, as text.
        value: String,
        /// What is expected, in words.
        expected: &'static str,
    },
    /// The `[model]` section was refused by the model crate (its message names the field).
    #[error("plant config: model.{0}")]
    Model(String),
}

impl PlantConfigError {
    fn invalid(field: &str, value: impl ToString, expected: &'static str) -> PlantConfigError {
        PlantConfigError::Invalid {
            field: field.to_string(),
            value: value.to_string(),
            expected,
        }
    }
}

/// Which CANSimple dialect the drive speaks: the codec's own enum, `"0.6"` (S1, Pro, Micro:
/// heartbeat with procedure result and trajectory-done, 0.6 error bits) or `"0.5"` (v3.x
/// boards: the older heartbeat and axis error bits) in the file.
pub use vscreen_can::cansimple::ProtocolVersion;

/// CAN settings (`axis0.config.can.*` on an ODrive). Rates in ms; 0 disables a message.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CanConfig {
    /// CANSimple node id, 0..=63 (ODrive default 0).
    pub node_id: u8,
    /// Protocol dialect (default "0.6").
    pub protocol: ProtocolVersion,
    /// Heartbeat period, ms. ODrive default 100.
    pub heartbeat_msg_rate_ms: u32,
    /// Encoder estimates period, ms. ODrive default 10; set 1 for a 1 kHz master.
    pub encoder_msg_rate_ms: u32,
    /// Get_Iq broadcast period, ms (default 0: off, as on ODrive).
    pub iq_msg_rate_ms: u32,
    /// Get_Torques broadcast period, ms (default 0: off).
    pub torques_msg_rate_ms: u32,
    /// Get_Bus_Voltage_Current broadcast period, ms (default 0: off).
    pub bus_voltage_msg_rate_ms: u32,
    /// Get_Error broadcast period, ms (default 0: off).
    pub error_msg_rate_ms: u32,
    /// Get_Encoder_Count (0x0A) broadcast period, ms, firmware 0.5.x only
    /// (`axis0.config.can.encoder_count_rate_ms`, default 0: off, fw-v0.5.6 `axis.hpp:63`,
    /// sent from `can_simple.cpp:416`). 0.6.x has no such message: non-zero is refused there.
    pub encoder_count_msg_rate_ms: u32,
}

impl Default for CanConfig {
    fn default() -> Self {
        CanConfig {
            node_id: 0,
            protocol: ProtocolVersion::V0_6,
            heartbeat_msg_rate_ms: 100,
            encoder_msg_rate_ms: 10,
            iq_msg_rate_ms: 0,
            torques_msg_rate_ms: 0,
            bus_voltage_msg_rate_ms: 0,
            error_msg_rate_ms: 0,
            encoder_count_msg_rate_ms: 0,
        }
    }
}

/// Input mode at power-up (`controller.config.input_mode`); the master may change it with
/// Set_Controller_Mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum InputModeConfig {
    /// `input_torque` is the torque setpoint.
    #[default]
    Passthrough,
    /// The setpoint slews toward `input_torque` at `torque_ramp_rate_nm_s`.
    TorqueRamp,
}

/// Drive settings (`axis0.controller.config.*`, `axis0.config.*`, motor current limit).
/// Defaults are ODrive's factory defaults where ODrive has one, so a master that forgets
/// a setting meets what it would meet on the bench.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DriveConfig {
    /// Motor torque constant, N·m/A (8.27 / KV). Default 0.0306 (a 270 KV outrunner,
    /// like ODrive's D5065).
    pub torque_constant_nm_per_a: f64,
    /// Motor current limit, A (ODrive `current_soft_max`, default 10). The torque limit is
    /// `current_limit_a * torque_constant_nm_per_a`.
    pub current_limit_a: f64,
    /// Velocity limit, turn/s. ODrive default 2 (slow, on purpose: a safety default).
    pub vel_limit_turn_s: f64,
    /// Velocity gain, N·m per turn/s. ODrive default 1/6. In torque mode it sets how hard
    /// the torque is cut as the speed reaches `vel_limit`. Spelled `vel_gain_nm_s_per_turn`
    /// before the unit-suffix convention; that key still loads.
    #[serde(alias = "vel_gain_nm_s_per_turn")]
    pub vel_gain_nm_per_turn_s: f64,
    /// Limit speed in torque mode (ODrive default true): the torque is clamped to
    /// `[(-vel_limit - vel) * vel_gain, (vel_limit - vel) * vel_gain]`.
    pub enable_torque_mode_vel_limit: bool,
    /// Raise VELOCITY_LIMIT_VIOLATION when |vel| > `vel_limit_tolerance * vel_limit`
    /// (ODrive default true).
    pub enable_overspeed_error: bool,
    /// Overspeed trip factor (ODrive default 1.2).
    pub vel_limit_tolerance: f64,
    /// Slew rate of TORQUE_RAMP input mode, N·m/s (ODrive default 0.01).
    pub torque_ramp_rate_nm_s: f64,
    /// Input mode at power-up.
    pub input_mode: InputModeConfig,
    /// Axis watchdog enabled (ODrive default false).
    pub enable_watchdog: bool,
    /// Watchdog timeout, s (must be > 0 when the watchdog is enabled). Default 0.1.
    pub watchdog_timeout_s: f64,
    /// Check the watchdog in every axis state, IDLE included, not only in closed loop.
    /// fw-v0.5.6 does (`Firmware/MotorControl/main.cpp:416` calls `watchdog_check()`
    /// for every axis on every control loop, `axis.cpp:171-181` latches
    /// WATCHDOG_TIMER_EXPIRED when it has counted down; `axis.cpp:80` feeds it once at
    /// boot), so a 0.5.x drive that no master talks to for `watchdog_timeout_s` after
    /// boot sits in IDLE with the error latched. Unset: the firmware's behaviour
    /// (0.5.x: true, and false is refused; 0.6.x: false, unverified as the 0.6
    /// firmware is closed, so settable).
    pub watchdog_checked_in_every_state: Option<bool>,
    /// Motor and encoder calibrated at power-up (what `pre_calibrated = True` gives a real
    /// drive; default true). False: a closed-loop request is refused until a calibration
    /// request has run, as on a drive whose pre-calibration flags are off (on fw-v0.5.6 an
    /// incremental encoder without index has them forced off at every boot,
    /// `encoder.cpp:130-137`). See [`crate::drive`] for what each firmware line reports.
    pub calibrated: bool,
    /// Time a Reboot takes before the node is back (IDLE, errors cleared), s. Default 0.5:
    /// an ODrive S1 is back on the bus in roughly half a second.
    pub reboot_time_s: f64,
    /// Nominal DC bus voltage, V. Default 24.
    pub bus_voltage_v: f64,
    /// Motor phase resistance, Ω, for the bus-current estimate (I²R losses). Default 0.04.
    pub phase_resistance_ohm: f64,
    /// DC bus under-voltage trip level, V (ODrive S1 default 10.5).
    pub undervoltage_trip_v: f64,
}

impl Default for DriveConfig {
    fn default() -> Self {
        DriveConfig {
            torque_constant_nm_per_a: 8.27 / 270.0,
            current_limit_a: 10.0,
            vel_limit_turn_s: 2.0,
            vel_gain_nm_per_turn_s: 1.0 / 6.0,
            enable_torque_mode_vel_limit: true,
            enable_overspeed_error: true,
            vel_limit_tolerance: 1.2,
            torque_ramp_rate_nm_s: 0.01,
            input_mode: InputModeConfig::Passthrough,
            enable_watchdog: false,
            watchdog_timeout_s: 0.1,
            watchdog_checked_in_every_state: None,
            calibrated: true,
            reboot_time_s: 0.5,
            bus_voltage_v: 24.0,
            phase_resistance_ohm: 0.04,
            undervoltage_trip_v: 10.5,
        }
    }
}

/// The motor's mechanical side.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MotorConfig {
    /// Rotor inertia reflected to R1, kg·m² (rotor inertia × gear ratio²; direct drive
    /// here). Default 4e-5: a ~60 g magnet ring at 25 mm radius. The controller's model
    /// does not know it unless told: one of the deliberate mismatches.
    pub rotor_inertia_kg_m2: f64,
}

impl Default for MotorConfig {
    fn default() -> Self {
        MotorConfig {
            rotor_inertia_kg_m2: 4.0e-5,
        }
    }
}

/// The crank encoder and the drive's estimator.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EncoderConfig {
    /// Counts per revolution. Default 16384 (14-bit magnetic encoder, as on ODrive S1's
    /// onboard encoder).
    pub cpr: u32,
    /// PLL bandwidth, rad/s (ODrive `encoder.config.bandwidth`, default 1000).
    pub bandwidth_rad_s: f64,
    /// Gaussian position noise, standard deviation in counts. Default 0 (noise-free).
    pub noise_counts_std: f64,
    /// Seed for the noise and for random faults (drops, garbage). Default 1.
    pub seed: u64,
    /// Whole turns the drive had counted before the simulation starts (a drive that
    /// has run for weeks: 5 Hz for 39 days is 2^24 turns). Its float32 Pos_Estimate
    /// starts there and degrades as ODrive's does. Default 0.
    pub start_turns: f64,
    /// The drive's circular position mapping, turns (0: off, ODrive's default, the
    /// Pos_Estimate is linear). On 0.6.x this is `axis0.pos_vel_mapper.config.circular
    /// = True` with `circular_output_range`: Pos_Estimate is then sent modulo this
    /// range, in `[0, range)`, so its float32 keeps its resolution. Default 0.
    pub circular_range_turns: f64,
}

impl Default for EncoderConfig {
    fn default() -> Self {
        EncoderConfig {
            cpr: 16384,
            bandwidth_rad_s: 1000.0,
            noise_counts_std: 0.0,
            seed: 1,
            start_turns: 0.0,
            circular_range_turns: 0.0,
        }
    }
}

/// Simulation rates and the initial state.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SimConfig {
    /// RK4 substep rate, Hz, chosen by accuracy for each plant (`tests/substep_accuracy.rs`).
    /// Default 10000 for the prototype as built: fourth order (the current loop's output
    /// is taken at each RK4 stage's time), 9.0e-7 rad from a 40 kHz run over a minute at
    /// 10 kHz and 2.1e-5 rad at 5 kHz, where the 400 Hz compliant coupling decides. 4000 for [`PlantConfig::drawing`] (rigid, what the demo runs): the coarsest rate
    /// within 1e-6 rad and 1e-6 rad/s of a 10 kHz run over a simulated minute (2 kHz misses
    /// the speed bound by 6x). The encoder PLL runs at least at 8 kHz whatever this is
    /// ([`crate::plant::PLL_MIN_RATE_HZ`]).
    pub substep_hz: u32,
    /// Service rate, Hz: how often the drive reads the bus, updates its state machine and
    /// torque, and may transmit. Default 1000 (so a 1 ms encoder period is honoured).
    /// Must divide `substep_hz`.
    pub service_hz: u32,
    /// Initial crank angle, rad. Default 1.2 (the paper's drive case).
    pub q0_rad: f64,
    /// Initial crank speed, rad/s. Default 0 (a screen at rest).
    pub qd0_rad_s: f64,
}

impl Default for SimConfig {
    fn default() -> Self {
        SimConfig {
            substep_hz: 10_000,
            service_hz: 1_000,
            q0_rad: 1.2,
            qd0_rad_s: 0.0,
        }
    }
}

/// From `at_s` on, this much material is on the platform (replacing the previous step).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LoadStep {
    /// Plant time, s.
    pub at_s: f64,
    /// Material mass, kg (placed as `model.load.offset_m` says, at the plate's centre by default).
    pub mass_kg: f64,
}

/// The whole plant configuration.
///
/// Its default is the prototype **as built** (masses [`crate::build::AS_BUILT_MASSES_KG`],
/// the `[build]` deviations of [`BuildConfig::default`]); [`PlantConfig::drawing`] is the
/// reference drawing, the controller's own twin.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PlantConfig {
    /// CAN node settings.
    pub can: CanConfig,
    /// Drive settings.
    pub drive: DriveConfig,
    /// Motor mechanics.
    pub motor: MotorConfig,
    /// Encoder and estimator.
    pub encoder: EncoderConfig,
    /// Simulation rates and initial state.
    pub sim: SimConfig,
    /// The plant's own mechanism parameters (may differ from the controller's on
    /// purpose). Default: the reference prototype's geometry with the as-built masses.
    pub model: Params,
    /// How the machine as built differs from its drawing (inertias, joint friction,
    /// motor torque, coupling, encoder mounting).
    pub build: BuildConfig,
    /// Material load over time (empty: whatever `model.load` says throughout).
    pub load_schedule: Vec<LoadStep>,
}

impl Default for PlantConfig {
    fn default() -> Self {
        let mut model = Params::reference();
        model.masses_kg = crate::build::AS_BUILT_MASSES_KG;
        PlantConfig {
            can: CanConfig::default(),
            drive: DriveConfig::default(),
            motor: MotorConfig::default(),
            encoder: EncoderConfig::default(),
            sim: SimConfig::default(),
            model,
            build: BuildConfig::default(),
            load_schedule: Vec::new(),
        }
    }
}

fn finite_in(
    field: &str,
    v: f64,
    lo: f64,
    hi: f64,
    expected: &'static str,
) -> Result<(), PlantConfigError> {
    if v.is_finite() && v >= lo && v <= hi {
        Ok(())
    } else {
        Err(PlantConfigError::invalid(field, v, expected))
    }
}

impl PlantConfig {
    /// The reference drawing: the reference prototype's parameters, every `[build]`
    /// deviation off (rigid shaft, ideal motor, frictionless joints, centred encoder).
    pub fn drawing() -> PlantConfig {
        PlantConfig {
            model: Params::reference(),
            build: BuildConfig::drawing(),
            // Rigid and smooth: RK4's fourth order holds, and 4 kHz is within 1e-6 of
            // 10 kHz over a minute (SimConfig::substep_hz).
            sim: SimConfig {
                substep_hz: 4_000,
                ..SimConfig::default()
            },
            ..PlantConfig::default()
        }
    }

    /// Parse and validate a TOML text.
    pub fn from_toml_str(text: &str) -> Result<PlantConfig, PlantConfigError> {
        let cfg: PlantConfig =
            toml::from_str(text).map_err(|e| PlantConfigError::Toml(e.to_string()))?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Check every field; the error names the first bad one.
    pub fn validate(&self) -> Result<(), PlantConfigError> {
        let c = &self.can;
        if c.node_id > 63 {
            return Err(PlantConfigError::invalid(
                "can.node_id",
                c.node_id,
                "0..=63 (6 bits of the CANSimple id)",
            ));
        }
        let rates = [
            ("can.heartbeat_msg_rate_ms", c.heartbeat_msg_rate_ms),
            ("can.encoder_msg_rate_ms", c.encoder_msg_rate_ms),
            ("can.iq_msg_rate_ms", c.iq_msg_rate_ms),
            ("can.torques_msg_rate_ms", c.torques_msg_rate_ms),
            ("can.bus_voltage_msg_rate_ms", c.bus_voltage_msg_rate_ms),
            ("can.error_msg_rate_ms", c.error_msg_rate_ms),
            ("can.encoder_count_msg_rate_ms", c.encoder_count_msg_rate_ms),
        ];
        for (f, r) in rates {
            if r > 60_000 {
                return Err(PlantConfigError::invalid(f, r, "0 (off) ..= 60000 ms"));
            }
        }
        if c.protocol == ProtocolVersion::V0_6 && c.encoder_count_msg_rate_ms != 0 {
            return Err(PlantConfigError::invalid(
                "can.encoder_count_msg_rate_ms",
                c.encoder_count_msg_rate_ms,
                "0 with protocol 0.6 (Get_Encoder_Count exists in firmware 0.5.x only)",
            ));
        }
        let d = &self.drive;
        finite_in(
            "drive.torque_constant_nm_per_a",
            d.torque_constant_nm_per_a,
            1e-6,
            100.0,
            "a torque constant > 0 N*m/A",
        )?;
        finite_in(
            "drive.current_limit_a",
            d.current_limit_a,
            0.0,
            1e4,
            "0..=10000 A",
        )?;
        finite_in(
            "drive.vel_limit_turn_s",
            d.vel_limit_turn_s,
            0.0,
            1e4,
            "0..=10000 turn/s",
        )?;
        finite_in(
            "drive.vel_gain_nm_per_turn_s",
            d.vel_gain_nm_per_turn_s,
            0.0,
            1e4,
            ">= 0 N*m/(turn/s)",
        )?;
        finite_in(
            "drive.vel_limit_tolerance",
            d.vel_limit_tolerance,
            1.0,
            100.0,
            "a factor >= 1",
        )?;
        finite_in(
            "drive.torque_ramp_rate_nm_s",
            d.torque_ramp_rate_nm_s,
            0.0,
            1e6,
            ">= 0 N*m/s",
        )?;
        finite_in(
            "drive.watchdog_timeout_s",
            d.watchdog_timeout_s,
            0.0,
            3600.0,
            "0..=3600 s",
        )?;
        if d.enable_watchdog && d.watchdog_timeout_s <= 0.0 {
            return Err(PlantConfigError::invalid(
                "drive.watchdog_timeout_s",
                d.watchdog_timeout_s,
                "> 0 s when drive.enable_watchdog is true",
            ));
        }
        if c.protocol == ProtocolVersion::V0_5 && d.watchdog_checked_in_every_state == Some(false) {
            return Err(PlantConfigError::invalid(
                "drive.watchdog_checked_in_every_state",
                false,
                "true or unset with can.protocol = \"0.5\" (fw-v0.5.6 main.cpp:416 checks the watchdog in every state)",
            ));
        }
        finite_in(
            "drive.reboot_time_s",
            d.reboot_time_s,
            0.0,
            60.0,
            "0..=60 s",
        )?;
        finite_in(
            "drive.bus_voltage_v",
            d.bus_voltage_v,
            1.0,
            1000.0,
            "1..=1000 V",
        )?;
        finite_in(
            "drive.phase_resistance_ohm",
            d.phase_resistance_ohm,
            0.0,
            100.0,
            "0..=100 ohm",
        )?;
        finite_in(
            "drive.undervoltage_trip_v",
            d.undervoltage_trip_v,
            0.0,
            d.bus_voltage_v,
            "0 ..= drive.bus_voltage_v",
        )?;
        finite_in(
            "motor.rotor_inertia_kg_m2",
            self.motor.rotor_inertia_kg_m2,
            0.0,
            10.0,
            "0..=10 kg*m^2",
        )?;
        let e = &self.encoder;
        if !(e.start_turns.is_finite()
            && e.start_turns.fract() == 0.0
            && e.start_turns.abs() <= 1e12)
        {
            return Err(PlantConfigError::invalid(
                "encoder.start_turns",
                e.start_turns,
                "a whole number of turns, |n| <= 1e12 (the crank's zero stays where it was calibrated)",
            ));
        }
        if !(e.circular_range_turns.is_finite() && (0.0..=1e6).contains(&e.circular_range_turns)) {
            return Err(PlantConfigError::invalid(
                "encoder.circular_range_turns",
                e.circular_range_turns,
                "0 (linear) or a range > 0 turns",
            ));
        }
        if !(4..=(1 << 24)).contains(&e.cpr) {
            return Err(PlantConfigError::invalid(
                "encoder.cpr",
                e.cpr,
                "4..=16777216 counts per revolution",
            ));
        }
        finite_in(
            "encoder.bandwidth_rad_s",
            e.bandwidth_rad_s,
            1.0,
            1e5,
            "1..=100000 rad/s",
        )?;
        finite_in(
            "encoder.noise_counts_std",
            e.noise_counts_std,
            0.0,
            1e6,
            ">= 0 counts",
        )?;
        let s = &self.sim;
        if !(100..=1_000_000).contains(&s.substep_hz) {
            return Err(PlantConfigError::invalid(
                "sim.substep_hz",
                s.substep_hz,
                "100..=1000000 Hz",
            ));
        }
        if s.service_hz == 0 || s.service_hz > s.substep_hz || s.substep_hz % s.service_hz != 0 {
            return Err(PlantConfigError::invalid(
                "sim.service_hz",
                s.service_hz,
                "a divisor of sim.substep_hz, > 0",
            ));
        }
        if 1_000_000_000 % s.service_hz != 0 || 1_000_000_000 % s.substep_hz != 0 {
            return Err(PlantConfigError::invalid(
                "sim.service_hz",
                s.service_hz,
                "rates whose period is a whole number of ns",
            ));
        }
        // The PLL is stepped at pll_hz (>= 8 kHz, a whole number of times per substep). Its
        // discrete update is stable only for bw*dt < 2*sqrt(2) - 2 = 0.83 (Jury test on
        // the critically damped loop, kp = 2 bw, ki = bw^2); found by the VM test, where
        // 1000 rad/s stepped at 500 Hz put -inf speeds on the bus. Keep a margin: bw*dt <= 0.5.
        let pll_hz =
            s.substep_hz as f64 * crate::plant::pll_updates_per_substep(s.substep_hz) as f64;
        if e.bandwidth_rad_s > 0.5 * pll_hz {
            return Err(PlantConfigError::invalid(
                "encoder.bandwidth_rad_s",
                e.bandwidth_rad_s,
                "at most 0.5 * the PLL rate (sim.substep_hz times ceil(8000 / sim.substep_hz)); the PLL's discrete update is unstable above 0.83 * its rate",
            ));
        }
        finite_in("sim.q0_rad", s.q0_rad, -1e6, 1e6, "a finite angle")?;
        finite_in("sim.qd0_rad_s", s.qd0_rad_s, -1e4, 1e4, "a finite speed")?;
        self.model
            .validate()
            .map_err(|e| PlantConfigError::Model(e.to_string()))?;
        self.build.validate()?;
        // The coupling's resonance must be resolved by the RK4 substep: the rotor on the
        // spring rings at sqrt(k / J_r) or a little above (the crank is much heavier);
        // keep omega * dt <= 0.5 (RK4 is stable to 2.8, accurate well below 1).
        let k = self.build.coupling.stiffness_nm_per_rad;
        let j = self.motor.rotor_inertia_kg_m2;
        if k > 0.0 && j > 0.0 && (k / j).sqrt() > 0.5 * s.substep_hz as f64 {
            return Err(PlantConfigError::invalid(
                "build.coupling.stiffness_nm_per_rad",
                k,
                "a coupling resonance sqrt(k / motor.rotor_inertia_kg_m2) at most 0.5 * sim.substep_hz rad/s (raise sim.substep_hz or use 0 for a rigid shaft)",
            ));
        }
        for (i, l) in self.load_schedule.iter().enumerate() {
            finite_in(
                &format!("load_schedule[{i}].at_s"),
                l.at_s,
                0.0,
                1e9,
                ">= 0 s",
            )?;
            finite_in(
                &format!("load_schedule[{i}].mass_kg"),
                l.mass_kg,
                0.0,
                1e3,
                "0..=1000 kg",
            )?;
        }
        Ok(())
    }

    /// Torque limit implied by the current limit, N·m.
    pub fn torque_limit_nm(&self) -> f64 {
        self.drive.current_limit_a * self.drive.torque_constant_nm_per_a
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn empty_file_is_the_default() {
        let c = PlantConfig::from_toml_str("").unwrap();
        assert_eq!(c, PlantConfig::default());
        assert_eq!(c.can.heartbeat_msg_rate_ms, 100);
        assert_eq!(c.can.encoder_msg_rate_ms, 10);
        assert_eq!(c.encoder.cpr, 16384);
        // As built: the drawing's geometry, not its masses.
        assert_eq!(c.model.geometry, Params::reference().geometry);
        assert_ne!(c.model.masses_kg, Params::reference().masses_kg);
        assert_ne!(c.build, BuildConfig::drawing());
    }

    #[test]
    fn the_old_vel_gain_spelling_still_loads() {
        // N*m per turn/s was spelled "nm_s_per_turn"; the convention is "nm_per_turn_s"
        let c = PlantConfig::from_toml_str("[drive]\nvel_gain_nm_s_per_turn = 0.25\n").unwrap();
        assert_eq!(c.drive.vel_gain_nm_per_turn_s, 0.25);
    }

    #[test]
    fn example_in_docs_parses() {
        let text = "[can]\nnode_id = 3\nencoder_msg_rate_ms = 1\nprotocol = \"0.5\"\n[drive]\nenable_watchdog = true\nwatchdog_timeout_s = 0.05\ninput_mode = \"torque_ramp\"\n[model]\nmasses_kg = [0.013, 0.083, 0.065, 0.090, 0.044]\n[model.friction]\ncoulomb_nm = 0.002\n[[load_schedule]]\nat_s = 2.0\nmass_kg = 0.05\n";
        let c = PlantConfig::from_toml_str(text).unwrap();
        assert_eq!(c.can.node_id, 3);
        assert_eq!(c.can.protocol, ProtocolVersion::V0_5);
        assert_eq!(c.drive.input_mode, InputModeConfig::TorqueRamp);
        assert_eq!(c.model.friction.coulomb_nm, 0.002);
        assert_eq!(
            c.load_schedule,
            vec![LoadStep {
                at_s: 2.0,
                mass_kg: 0.05
            }]
        );
    }

    #[test]
    fn errors_name_the_field() {
        let cases = [
            ("[can]\nnode_id = 64", "can.node_id"),
            (
                "[drive]\nenable_watchdog = true\nwatchdog_timeout_s = 0.0",
                "drive.watchdog_timeout_s",
            ),
            ("[drive]\ncurrent_limit_a = -1.0", "drive.current_limit_a"),
            ("[encoder]\ncpr = 2", "encoder.cpr"),
            ("[sim]\nservice_hz = 3000", "sim.service_hz"),
            (
                "[encoder]\nbandwidth_rad_s = 5001.0",
                "encoder.bandwidth_rad_s",
            ),
            (
                "[motor]\nrotor_inertia_kg_m2 = nan",
                "motor.rotor_inertia_kg_m2",
            ),
            (
                "[[load_schedule]]\nat_s = 1.0\nmass_kg = -2.0",
                "load_schedule[0].mass_kg",
            ),
            (
                "[model]\nmasses_kg = [0.013, 0.083, 0.0, 0.082, 0.044]",
                "masses_kg[2]",
            ),
            ("[drive]\nvel_limt_turn_s = 3.0", "vel_limt_turn_s"),
            (
                "[build.friction.r3]\ncoulomb_nm = 0.01\nstatic_nm = 0.005",
                "build.friction.r3.static_nm",
            ),
            ("[build.torque]\nkt_ratio = 0.0", "build.torque.kt_ratio"),
            (
                "[build]\ninertia_scale = [1.0, 1.0, -1.0, 1.0, 1.0]",
                "build.inertia_scale[2]",
            ),
            (
                "[sim]\nsubstep_hz = 1000\nservice_hz = 1000\n[encoder]\nbandwidth_rad_s = 400.0",
                "build.coupling.stiffness_nm_per_rad",
            ),
        ];
        for (text, field) in cases {
            let e = PlantConfig::from_toml_str(text).unwrap_err().to_string();
            assert!(e.contains(field), "{text}: {e}");
        }
    }
}

#[cfg(test)]
mod example_file {
    use super::*;

    /// The example shipped next to the crate must stay valid.
    #[test]
    fn plant_example_toml_parses() {
        let text = include_str!("../plant.example.toml");
        let c = PlantConfig::from_toml_str(text).unwrap();
        assert_eq!(
            c.build,
            BuildConfig::default(),
            "the example shows the defaults"
        );
        assert_eq!(c.can.encoder_msg_rate_ms, 1);
        assert!(c.drive.enable_watchdog);
        assert_eq!(c.load_schedule.len(), 2);
    }
}
