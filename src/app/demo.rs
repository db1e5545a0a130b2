//! `vscreen demo`: the daemon and the virtual prototype together on the
//! in-process bus, in real time or (`--simulated`) in lock-step simulated time.
//! Needs no CAN hardware and no vcan.
//!
//! In real time:
//! Threads: the plant (a simulated ODrive on the simulated screen, serviced every
//! 1 ms on absolute deadlines), the control loop (the same [`Controller`] and
//! [`run_loop`] as `vscreen run`, on the monotonic clock), the logger, a progress
//! line on stderr, and with `--capture` a thread writing every frame on the bus in
//! `candump -L` format. The default profile is a speed-hold at 3 Hz: ramp up over
//! 3 s, hold, then a stop ramps down to rest and idles the axis.
//!
//! With `--simulated` one thread runs the same [`Controller`] through the same
//! [`run_loop`] on a [`SimClock`]: before each tick the plant is advanced to the
//! tick's time (as [`crate::daemon::sim::SimRig`] does), so a simulated day takes
//! as long as the CPU needs for it, and the run is deterministic. The summary is
//! the same, plus `wall_s` and `real_time_factor`; jitter and tick execution time
//! are zero there (simulated time does not pass during a tick).

use crate::can::candump::CaptureWriter;
use crate::can::vbus::{VbusConfig, VirtualBus};
use crate::can::{CanBus, Clock, MonotonicClock, Rx, SimClock};
use crate::config::DaemonConfig;
use crate::control::core::Command;
use crate::control::dynamics::ModelDynamics;
use crate::control::fault::FaultRecord;
use crate::control::histogram::Percentiles;
use crate::control::profile::{ProfileLimits, ProfileMode, TorqueProfile};
use crate::control::safety::SafetyState;
use crate::daemon::controller::{Controller, Links, TickReport};
use crate::daemon::events::Logger;
use crate::daemon::rt;
use crate::daemon::runner::{install_signal_handlers, run_loop_with, LoopExit, StopControl};
use crate::daemon::sim::{daemon_config_for_sim, plant_config_for_daemon};
use crate::daemon::status::StatusCell;
use anyhow::Context;
use serde::Serialize;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;
use vscreen_plant::{Plant, PlantConfig};

/// Command-line arguments.
#[derive(clap::Args, Debug, Clone)]
pub struct Args {
    /// Length of the run, s (ramp up, hold, ramp down).
    #[arg(long, default_value_t = 20.0)]
    pub seconds: f64,
    /// Print the summary as JSON on stdout.
    #[arg(long)]
    pub json: bool,
    /// Write SVG plots of the run into this directory.
    #[arg(long, value_name = "DIR")]
    pub plot: Option<PathBuf>,
    /// Record every frame on the bus in candump -L format.
    #[arg(long, value_name = "FILE")]
    pub capture: Option<PathBuf>,
    /// Control loop rate, Hz (100 ..= 4000).
    #[arg(long, default_value_t = 1000)]
    pub rate_hz: u32,
    /// Screen (crank) frequency to hold, Hz.
    #[arg(long, default_value_t = 3.0)]
    pub target_hz: f64,
    /// No live progress line.
    #[arg(long)]
    pub quiet: bool,
    /// Do not ask for SCHED_FIFO. By default the loop (priority 50) and the plant
    /// (49) threads ask for it, and the summary says whether it was granted.
    #[arg(long)]
    pub no_rt: bool,
    /// Do not give the loop and the plant a CPU each, nor start the loop half a period
    /// off the plant's service (both on by default with SCHED_FIFO and two CPUs; the
    /// summary's `rt` says what was done). For comparing what the split buys.
    #[arg(long)]
    pub no_pin: bool,
    /// Do not lock the process's memory. By default, when SCHED_FIFO is granted, the
    /// demo locks what it touches for the run (mlockall, MCL_ONFAULT; `cyclictest -m`
    /// locks too) and pre-faults the loop's stack, so that no tick waits on a page
    /// fault; the summary's `loop_page_faults_after_warmup` counts what faulted anyway.
    #[arg(long)]
    pub no_mlock: bool,
    /// Run in lock-step simulated time, as fast as the CPU allows (one thread, no
    /// sleeping, deterministic); the summary adds wall_s and real_time_factor.
    #[arg(long)]
    pub simulated: bool,
    /// The CANSimple dialect of the whole stack: the daemon speaks it and the virtual
    /// drive behaves as that firmware line does (0.5: fw-v0.5.6, watchdog checked in
    /// every state; 0.6: 0.6.x).
    #[arg(long, default_value = "0.6", value_parser = ["0.5", "0.6"])]
    pub protocol: String,
    /// Whole turns the virtual drive had already counted when the demo starts (a
    /// drive that has run for weeks: 1e7 turns is 23 days at 5 Hz); its float32
    /// Pos_Estimate has degraded to match.
    #[arg(long, default_value_t = 0.0, value_name = "N")]
    pub drive_start_turns: f64,
    /// The virtual machine to run (a `plant.toml`; the drive settings the daemon needs,
    /// encoder 1 ms, heartbeat 10 ms, watchdog 50 ms, are set on top as a commissioned
    /// ODrive has them). Default: the demo's mildly mismatched drawing.
    #[arg(long, value_name = "FILE")]
    pub plant_config: Option<PathBuf>,
    /// The daemon's config (vscreen.toml: its [model], [limits], [faults], [loop]); the
    /// bus is the in-process one whatever it says. Default: the simulation defaults.
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Run this profile file instead of the speed-hold at --target-hz (a speed
    /// profile's target replaces --target-hz for the tracking figures).
    #[arg(long, value_name = "FILE")]
    pub profile: Option<PathBuf>,
}

impl Default for Args {
    fn default() -> Self {
        Args {
            seconds: 20.0,
            json: false,
            plot: None,
            capture: None,
            rate_hz: 1000,
            target_hz: 3.0,
            quiet: true,
            no_rt: false,
            no_pin: false,
            no_mlock: false,
            simulated: false,
            protocol: "0.6".into(),
            drive_start_turns: 0.0,
            plant_config: None,
            config: None,
            profile: None,
        }
    }
}

/// The demo's summary.
#[derive(Clone, Debug, Serialize)]
pub struct DemoSummary {
    /// Wall time the loop ran, s.
    pub duration_s: f64,
    /// Loop rate, Hz.
    pub rate_hz: u32,
    /// Ticks run.
    pub ticks: u64,
    /// Ticks the schedule called for over the run.
    pub expected_ticks: u64,
    /// Deadlines missed.
    pub overruns: u64,
    /// Target crank frequency, Hz.
    pub target_hz: f64,
    /// RMS of (plant crank speed - target) over the hold phase, % of target.
    pub tracking_rms_percent: f64,
    /// Same, rad/s.
    pub tracking_rms_rad_s: f64,
    /// Largest |plant speed - target| during the hold, rad/s.
    pub tracking_max_rad_s: f64,
    /// The model residual (measured minus predicted crank speed) over the hold.
    pub residual: ResidualStats,
    /// Torque commanded, smallest and largest, N*m.
    pub torque_min_nm: f64,
    /// Largest torque commanded, N*m.
    pub torque_max_nm: f64,
    /// Peak predicted platform acceleration, g.
    pub peak_acc_g: f64,
    /// Period jitter (wake-up lateness), ns.
    pub jitter: Percentiles,
    /// Execution time of a tick, ns.
    pub exec: Percentiles,
    /// Faults latched during the run.
    pub faults: Vec<FaultRecord>,
    /// State at the end.
    pub final_state: SafetyState,
    /// Whether the drive's heartbeat confirmed IDLE after the stop's idle request,
    /// within `stop.confirm_timeout_s` (null: the run did not end through a stop).
    pub stop_confirmed: Option<bool>,
    /// Frames the controller sent.
    pub frames_tx: u64,
    /// Frames the controller received.
    pub frames_rx: u64,
    /// Unknown / malformed / wrong-node frames received.
    pub frames_rejected: u64,
    /// Bus load while the loop ran, % of the bitrate (worst-case bit stuffing, as `config::bus_budget` plans it).
    pub bus_load_percent: f64,
    /// Frames written to the capture file.
    pub captured_frames: u64,
    /// Page faults (minor + major) of the loop's thread after its first
    /// [`LOOP_WARMUP_S`] until the loop ended (real time only): 0 when memory is
    /// locked, as nothing in a tick allocates or touches a page for the first time.
    pub loop_page_faults_after_warmup: Option<u64>,
    /// Resident memory of the process at the end (VmRSS), KiB.
    pub rss_kib: u64,
    /// Peak resident memory of the process (VmHWM), KiB: what the run needed at most.
    pub rss_peak_kib: u64,
    /// Real-time setup report (empty when not asked for).
    pub rt: Vec<String>,
    /// The plant's counters.
    pub plant_ticks: u64,
    /// The CANSimple dialect, "0.5" or "0.6".
    pub protocol: String,
    /// Clear_Errors the daemon sent for the drive's watchdog error alone before
    /// arming (the drive had been up, unattended, before the daemon started).
    pub drive_watchdog_clears: u64,
    /// The drive's own count of watchdog expiries.
    pub drive_watchdog_expiries: u64,
    /// The turns the drive had counted when the demo started (`--drive-start-turns`).
    pub drive_start_turns: f64,
    /// The daemon's crank angle against the plant's true one, every tick of the hold.
    pub estimator: EstimatorSummary,
    /// Frames each side sent against what the other received or dropped, at the
    /// end with nothing left on the wire (simulated time only: in real time the
    /// plant's thread still sends while the counters are read).
    pub bus: Option<BusCounters>,
    /// The clock the run used: "monotonic" (real time) or "simulated".
    pub clock: &'static str,
    /// Wall-clock time the run took, s (the loop and its shutdown).
    pub wall_s: f64,
    /// Simulated (or real) seconds run per wall-clock second: about 1 in real
    /// time, as much as the CPU allows with `--simulated`.
    pub real_time_factor: f64,
}

/// Frames sent by each side and received or dropped by the other, from the two
/// endpoints' own counters.
#[derive(Clone, Copy, Debug, Serialize)]
pub struct BusCounters {
    /// Frames the daemon sent.
    pub daemon_tx: u64,
    /// Frames the daemon's endpoint received (all of them, the drive's broadcasts
    /// from before the daemon started included).
    pub daemon_rx: u64,
    /// Frames dropped because the daemon's receive queue was full.
    pub daemon_rx_dropped: u64,
    /// Frames the drive sent.
    pub drive_tx: u64,
    /// Frames the drive's endpoint received.
    pub drive_rx: u64,
    /// Frames dropped because the drive's receive queue was full.
    pub drive_rx_dropped: u64,
    /// daemon_tx = drive_rx + drive_rx_dropped and drive_tx = daemon_rx + daemon_rx_dropped.
    pub consistent: bool,
}

impl BusCounters {
    fn new(daemon: crate::can::BusStats, drive: crate::can::BusStats) -> BusCounters {
        BusCounters {
            daemon_tx: daemon.tx_frames,
            daemon_rx: daemon.rx_frames,
            daemon_rx_dropped: daemon.rx_dropped,
            drive_tx: drive.tx_frames,
            drive_rx: drive.rx_frames,
            drive_rx_dropped: drive.rx_dropped,
            consistent: daemon.tx_frames == drive.rx_frames + drive.rx_dropped
                && drive.tx_frames == daemon.rx_frames + daemon.rx_dropped,
        }
    }
}

/// The daemon's crank angle (its estimate, carried to the tick's time) against the
/// plant's true crank angle at that time, over every tick of the hold.
#[derive(Clone, Copy, Debug, Serialize)]
pub struct EstimatorSummary {
    /// Largest |angle error| (wrapped to [-pi, pi)), rad.
    pub angle_error_max_rad: f64,
    /// RMS angle error, rad.
    pub angle_error_rms_rad: f64,
    /// Ticks compared.
    pub samples: u64,
}

/// The model residual over the hold phase, per tick.
#[derive(Clone, Copy, Debug, Default, Serialize)]
pub struct ResidualStats {
    /// RMS, rad/s.
    pub rms_rad_s: f64,
    /// Largest |residual|, rad/s.
    pub max_rad_s: f64,
}

#[derive(Clone, Copy, Default)]
struct Sample {
    t_s: f64,
    speed_ref: f64,
    speed_est: f64,
    speed_plant: f64,
    torque: f64,
    z_mm: f64,
    alpha_deg: f64,
    beta_deg: f64,
    qdd_pred: f64,
    residual: f64,
    acc_g: f64,
}

fn f64_cell(v: f64) -> AtomicU64 {
    AtomicU64::new(v.to_bits())
}

/// Most samples kept for `--plot`: 100 Hz for ~3 min, evenly coarser beyond. At 88 B
/// a sample that is 1.7 MiB whatever the run's length (issue 14 item 5: the demo's RSS
/// stays under 10 MiB; the 200 000 kept before were 17 MiB and a day's soak read 21.5
/// MiB), and more points than an SVG chart a few thousand pixels wide can show.
const MAX_SAMPLES: usize = 20_000;

/// Which ticks the recorder keeps for the plots: every `decim`-th, at most `keep` of
/// them. Nothing without `--plot` (the samples serve only the plots); with it 100 Hz,
/// or evenly coarser so that the whole run (`seconds` plus the ramp-down and stop
/// margin) fits in [`MAX_SAMPLES`].
fn sample_plan(plot: bool, seconds: f64, rate_hz: u32) -> (u64, usize) {
    if !plot {
        return (u64::MAX, 0);
    }
    let at_100hz = ((seconds + 6.0) * 100.0) as u64 + 16;
    let keep = at_100hz.min(MAX_SAMPLES as u64);
    let decim = ((rate_hz / 100).max(1) as u64) * at_100hz.div_ceil(keep);
    (decim, keep as usize)
}

/// The loop's warm-up, s from its start: the page faults counted after it are the
/// summary's `loop_page_faults_after_warmup` (arming and the first ticks of the ramp
/// have run every path a tick takes by then; a stop's path is counted).
pub const LOOP_WARMUP_S: f64 = 1.0;

/// Longest `--seconds`, s: 31 days, longer than any soak (the README's is a day). Beyond
/// it a typo is likelier than a need, and the run's nanosecond deadlines (u64 from
/// f64) would overflow near 1.8e10 s (issue 10 item 11: 1e300 ran 0 s and printed
/// "RMS NaN").
pub const MAX_SECONDS: f64 = 31.0 * 86_400.0;

/// What the demo measures on every tick (both clocks): torque range, peak
/// acceleration, speed tracking over the hold, and the plot samples.
struct Recorder {
    t0_ns: u64,
    target_rad_s: f64,
    hold_from_s: f64,
    stop_at_s: f64,
    decim: u64,
    /// Most samples kept (0 without `--plot`).
    keep: usize,
    n: u64,
    torque_min_nm: f64,
    torque_max_nm: f64,
    peak_acc_g: f64,
    sq_sum: f64,
    count: u64,
    err_max_rad_s: f64,
    angle_sq_sum: f64,
    angle_err_max_rad: f64,
    res_sq_sum: f64,
    res_max_rad_s: f64,
    samples: Vec<Sample>,
}

impl Recorder {
    fn new(args: &Args, t0_ns: u64, ramp_s: f64, stop_at_s: f64) -> Recorder {
        let (decim, keep) = sample_plan(args.plot.is_some(), args.seconds, args.rate_hz);
        Recorder {
            t0_ns,
            target_rad_s: args.target_hz * core::f64::consts::TAU,
            hold_from_s: ramp_s + 1.0,
            stop_at_s,
            decim,
            keep,
            n: 0,
            torque_min_nm: f64::INFINITY,
            torque_max_nm: f64::NEG_INFINITY,
            peak_acc_g: 0.0,
            sq_sum: 0.0,
            count: 0,
            err_max_rad_s: 0.0,
            angle_sq_sum: 0.0,
            angle_err_max_rad: 0.0,
            res_sq_sum: 0.0,
            res_max_rad_s: 0.0,
            samples: Vec::with_capacity(keep),
        }
    }

    /// One tick: `q_plant`, `qd_plant` are the plant's true crank angle and speed at
    /// the tick's time.
    fn on_tick(&mut self, rep: &TickReport, t_ns: u64, q_plant: f64, qd_plant: f64) {
        self.n += 1;
        let s = &rep.step;
        if s.state == SafetyState::Running || s.state == SafetyState::Stopping {
            self.torque_min_nm = self.torque_min_nm.min(s.torque_nm);
            self.torque_max_nm = self.torque_max_nm.max(s.torque_nm);
        }
        self.peak_acc_g = self.peak_acc_g.max(s.platform.acc_g);
        let t_s = t_ns.saturating_sub(self.t0_ns) as f64 * 1e-9;
        if self.in_hold(s.state, t_s) {
            let e = qd_plant - self.target_rad_s;
            self.sq_sum += e * e;
            self.count += 1;
            self.err_max_rad_s = self.err_max_rad_s.max(e.abs());
            let tau = core::f64::consts::TAU;
            let a = (s.crank.q_rad - q_plant + 0.5 * tau).rem_euclid(tau) - 0.5 * tau;
            self.angle_sq_sum += a * a;
            self.angle_err_max_rad = self.angle_err_max_rad.max(a.abs());
            let r = s.residual_rad_s;
            self.res_sq_sum += r * r;
            self.res_max_rad_s = self.res_max_rad_s.max(r.abs());
        }
        if self.samples.len() < self.keep && self.n % self.decim == 0 {
            self.samples.push(Sample {
                t_s,
                speed_ref: s.speed_ref_rad_s,
                speed_est: s.crank.qd_rad_s,
                speed_plant: qd_plant,
                torque: s.torque_nm,
                z_mm: s.platform.z_m * 1e3,
                alpha_deg: s.platform.alpha_rad.to_degrees(),
                beta_deg: s.platform.beta_rad.to_degrees(),
                qdd_pred: s.qdd_pred_rad_s2,
                residual: s.residual_rad_s,
                acc_g: s.platform.acc_g,
            });
        }
    }

    /// The hold phase: after the ramp has settled, before the stop.
    fn in_hold(&self, state: SafetyState, t_s: f64) -> bool {
        state == SafetyState::Running && t_s >= self.hold_from_s && t_s < self.stop_at_s
    }

    fn estimator(&self) -> EstimatorSummary {
        EstimatorSummary {
            angle_error_max_rad: self.angle_err_max_rad,
            angle_error_rms_rad: if self.count > 0 {
                (self.angle_sq_sum / self.count as f64).sqrt()
            } else {
                f64::NAN
            },
            samples: self.count,
        }
    }

    fn rms_rad_s(&self) -> f64 {
        if self.count > 0 {
            (self.sq_sum / self.count as f64).sqrt()
        } else {
            f64::NAN
        }
    }
}

fn validate_args(args: &Args) -> anyhow::Result<()> {
    anyhow::ensure!(
        args.seconds.is_finite() && (3.0..=MAX_SECONDS).contains(&args.seconds),
        "--seconds {}: expected 3 ..= {MAX_SECONDS} s (31 days)",
        args.seconds
    );
    anyhow::ensure!(
        (100..=4000).contains(&args.rate_hz),
        "--rate-hz {}: expected 100 ..= 4000",
        args.rate_hz
    );
    anyhow::ensure!(
        args.drive_start_turns.is_finite()
            && args.drive_start_turns.fract() == 0.0
            && args.drive_start_turns.abs() <= 1e12,
        "--drive-start-turns {}: expected a whole number of turns, |N| <= 1e12",
        args.drive_start_turns
    );
    anyhow::ensure!(
        args.target_hz.is_finite() && args.target_hz > 0.0 && args.target_hz <= 6.0,
        "--target-hz {}: expected 0 < f <= 6 Hz (the drive's torque limit holds ~6 Hz)",
        args.target_hz
    );
    Ok(())
}

/// How long the virtual drive has been powered, unattended, when the daemon
/// starts, s: more than its watchdog timeout (0.05 s), as on a machine whose drive
/// booted before the controller (a 0.5.x drive then shows WATCHDOG_TIMER_EXPIRED).
pub const DRIVE_UP_BEFORE_DAEMON_S: f64 = 0.5;

/// `--protocol` (clap allows only "0.5" and "0.6"), for daemon and drive alike.
fn demo_protocol(args: &Args) -> crate::can::cansimple::ProtocolVersion {
    match args.protocol.as_str() {
        "0.5" => crate::can::cansimple::ProtocolVersion::V0_5,
        _ => crate::can::cansimple::ProtocolVersion::V0_6,
    }
}

/// The daemon's configuration for the demo (protocol from `--protocol`).
fn demo_daemon_config(args: &Args) -> anyhow::Result<DaemonConfig> {
    let mut cfg = match &args.config {
        Some(path) => {
            let mut c = DaemonConfig::load(path)?;
            c.bus.iface = "virtual".into();
            c
        }
        None => daemon_config_for_sim(args.rate_hz),
    };
    cfg.drive.protocol = demo_protocol(args);
    Ok(cfg)
}

/// The prototype as built differs from the model on purpose: a platform 5 %
/// heavier than drawn, and bearing friction the model does not know.
fn demo_plant_config(args: &Args) -> anyhow::Result<PlantConfig> {
    if let Some(path) = &args.plant_config {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("--plant-config {}", path.display()))?;
        let mut p = vscreen_plant::PlantConfig::from_toml_str(&text)
            .with_context(|| format!("--plant-config {}", path.display()))?;
        p = crate::daemon::sim::with_daemon_drive_settings(p);
        p = crate::daemon::sim::with_protocol(p, demo_protocol(args));
        if args.drive_start_turns != 0.0 {
            p.encoder.start_turns = args.drive_start_turns;
        }
        return Ok(p);
    }
    let mut plant_cfg =
        crate::daemon::sim::with_protocol(plant_config_for_daemon(), demo_protocol(args));
    plant_cfg.encoder.start_turns = args.drive_start_turns;
    plant_cfg.model.masses_kg[3] *= 1.05;
    plant_cfg.model.friction.coulomb_nm = 0.003;
    plant_cfg.model.friction.viscous_nm_per_rad_s = 1e-4;
    Ok(plant_cfg)
}

/// The controller with the demo's speed-hold profile applied; returns it with the ramp time, s.
fn demo_controller(
    args: &Args,
    cfg: &DaemonConfig,
    links: Links,
) -> anyhow::Result<(Controller<ModelDynamics>, f64)> {
    let mut ctl = Controller::from_config(cfg, links)?;
    let limits = ProfileLimits {
        torque_nm: cfg.limits.torque_nm,
        speed_rad_s: cfg.limits.speed_rad_s,
    };
    let ramp_s = 3.0f64.min(args.seconds / 4.0);
    let profile = match &args.profile {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("--profile {}", path.display()))?;
            let model = cfg.model().context("the controller's model")?;
            let judge =
                crate::control::stability::Judge::new(&cfg.speed_loop().context("the speed loop")?);
            let checked = crate::operator::profile_file::parse_profile(
                &path.display().to_string(),
                &text,
                &cfg.limits,
                &model,
                &judge,
            )
            .map_err(|e| anyhow::anyhow!("--profile {}: {e}", path.display()))?;
            let p = checked.profile;
            return apply_demo_profile(ctl, p);
        }
        None => TorqueProfile::speed_hold("demo speed-hold", args.target_hz, ramp_s, limits),
    };
    ctl.core_mut()
        .apply_profile(profile, 0)
        .map_err(|e| anyhow::anyhow!("demo profile: {e}"))?;
    Ok((ctl, ramp_s))
}

fn apply_demo_profile(
    mut ctl: Controller<ModelDynamics>,
    profile: TorqueProfile,
) -> anyhow::Result<(Controller<ModelDynamics>, f64)> {
    // A sequence's "ramp" is the whole sequence up to its last target's hold.
    let ramp_s = match &profile.mode {
        ProfileMode::Sequence { steps, .. } => {
            let n = steps.len();
            steps
                .iter()
                .enumerate()
                .map(|(i, s)| s.ramp_s + if i + 1 < n { s.hold_s } else { 0.0 })
                .sum()
        }
        _ => profile.ramp_s,
    };
    ctl.core_mut()
        .apply_profile(profile, 0)
        .map_err(|e| anyhow::anyhow!("demo profile: {e}"))?;
    Ok((ctl, ramp_s))
}

/// A speed profile file's target (a sequence's last one) replaces `--target-hz`
/// (tracking and stop timing).
fn effective_args(args: &Args) -> anyhow::Result<Args> {
    let mut a = args.clone();
    if let Some(path) = &args.config {
        a.rate_hz = DaemonConfig::load(path)?.loop_.rate_hz;
    }
    if let Some(path) = &args.profile {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("--profile {}", path.display()))?;
        let v: toml::Table = toml::from_str(&text)
            .map_err(|e| anyhow::anyhow!("--profile {}: {e}", path.display()))?;
        if let Some(t) = v
            .get("speed")
            .and_then(|s| s.get("target_hz"))
            .and_then(|t| t.as_float())
        {
            a.target_hz = t;
        }
        if let Some(t) = v
            .get("sequence")
            .and_then(|s| s.get("steps"))
            .and_then(|s| s.as_array())
            .and_then(|s| s.last())
            .and_then(|s| s.get("target_hz"))
            .and_then(|t| t.as_float().or(t.as_integer().map(|i| i as f64)))
        {
            a.target_hz = t;
        }
    }
    Ok(a)
}

/// When the demo's stop is requested, s after the start: late enough that the
/// ramp down to rest fits in `--seconds`.
fn demo_stop_at_s(args: &Args, cfg: &DaemonConfig, ramp_s: f64) -> f64 {
    let stop_ramp_s = args.target_hz * core::f64::consts::TAU / cfg.stop.decel_rad_s2;
    (args.seconds - stop_ramp_s - 0.7).max(ramp_s + 0.5)
}

/// Bus load while the loop ran (`t0..t_end`), percent: the bus's busy time over that
/// window, so the drive's traffic before the daemon starts does not dilute it. The bus
/// books each frame's worst-case stuffed length, so this is what
/// `config::bus_budget` plans (`tests/bus_budget.rs`).
fn loop_bus_load_percent(vbus: &VirtualBus, busy0_ns: u64, t0: u64, t_end: u64) -> f64 {
    let busy = vbus.load().busy_ns.saturating_sub(busy0_ns);
    100.0 * busy as f64 / t_end.saturating_sub(t0).max(1) as f64
}

/// Everything the summary is made from, whichever the clock.
struct RunOutcome<'a> {
    args: &'a Args,
    ctl: &'a Controller<ModelDynamics>,
    rec: &'a Recorder,
    bus_load_percent: f64,
    exit: LoopExit,
    duration_s: f64,
    wall_s: f64,
    clock: &'static str,
    captured: u64,
    rt_lines: Vec<String>,
    plant_ticks: u64,
    drive_watchdog_expiries: u64,
    bus: Option<BusCounters>,
    loop_page_faults_after_warmup: Option<u64>,
}

fn summarize(o: RunOutcome<'_>) -> DemoSummary {
    let frames = o.ctl.frames();
    let rms = o.rec.rms_rad_s();
    DemoSummary {
        duration_s: o.duration_s,
        rate_hz: o.args.rate_hz,
        ticks: o.exit.ticks,
        expected_ticks: (o.duration_s * 1e9) as u64 / o.ctl.period_ns(),
        overruns: o.exit.overruns,
        target_hz: o.args.target_hz,
        tracking_rms_percent: rms / o.rec.target_rad_s * 100.0,
        tracking_rms_rad_s: rms,
        tracking_max_rad_s: o.rec.err_max_rad_s,
        residual: ResidualStats {
            rms_rad_s: if o.rec.count > 0 {
                (o.rec.res_sq_sum / o.rec.count as f64).sqrt()
            } else {
                f64::NAN
            },
            max_rad_s: o.rec.res_max_rad_s,
        },
        torque_min_nm: if o.rec.torque_min_nm.is_finite() {
            o.rec.torque_min_nm
        } else {
            0.0
        },
        torque_max_nm: if o.rec.torque_max_nm.is_finite() {
            o.rec.torque_max_nm
        } else {
            0.0
        },
        peak_acc_g: o.rec.peak_acc_g,
        jitter: o.ctl.jitter().percentiles(),
        exec: o.ctl.exec().percentiles(),
        faults: o.ctl.core().history().iter().collect(),
        final_state: o.exit.state,
        stop_confirmed: o.exit.stop_confirmed,
        frames_tx: frames.tx,
        frames_rx: frames.rx,
        frames_rejected: frames.rx_unknown + frames.rx_malformed + frames.rx_wrong_node,
        bus_load_percent: o.bus_load_percent,
        captured_frames: o.captured,
        loop_page_faults_after_warmup: o.loop_page_faults_after_warmup,
        rss_kib: rt::vm_rss_kib().unwrap_or(0),
        rss_peak_kib: rt::vm_hwm_kib().unwrap_or(0),
        rt: o.rt_lines,
        plant_ticks: o.plant_ticks,
        protocol: o.args.protocol.clone(),
        drive_watchdog_clears: o.ctl.core().watchdog_clears(),
        drive_watchdog_expiries: o.drive_watchdog_expiries,
        drive_start_turns: o.args.drive_start_turns,
        estimator: o.rec.estimator(),
        bus: o.bus,
        clock: o.clock,
        wall_s: o.wall_s,
        real_time_factor: if o.wall_s > 0.0 {
            o.duration_s / o.wall_s
        } else {
            f64::INFINITY
        },
    }
}

/// The loop thread's real-time set-up, and the CPUs the loop and the plant will get.
struct LoopRt {
    rt_lines: Vec<String>,
    rt_granted: bool,
    /// Memory locked (unlock after the loop).
    locked: bool,
    /// `(loop CPU, plant CPU)` when SCHED_FIFO is asked for and two CPUs are allowed.
    cpus: Option<(usize, usize)>,
}

/// SCHED_FIFO 50 for the loop (this thread), unless `--no-rt`; then, unless
/// `--no-mlock`, the process's memory locked (before the other threads start, so that
/// their stacks, small for that reason, are locked too); which CPUs to split, read
/// before any thread is pinned (every thread spawned later inherits the mask).
fn loop_rt_setup(args: &Args) -> LoopRt {
    let mut rt_lines = Vec::new();
    let cpus = (!args.no_rt && !args.no_pin)
        .then(|| rt::split_cpus(&rt::allowed_cpus()))
        .flatten();
    if !args.no_rt {
        let r = rt::apply(&crate::config::RtConfig {
            sched_fifo_priority: 50,
            cpu_affinity: vec![],
            mlockall: false,
        });
        match &r.sched_fifo {
            Some(Ok(p)) => rt_lines.push(format!("loop: SCHED_FIFO priority {p}")),
            Some(Err(e)) => {
                rt_lines.push(format!("loop: SCHED_FIFO refused ({e}); default scheduler"))
            }
            None => {}
        }
    }
    let rt_granted = rt_lines.iter().any(|l| l.contains("SCHED_FIFO priority"));
    // Locked only with SCHED_FIFO: without it the loop's wake-ups are the scheduler's,
    // and a page fault is the least of its delays.
    let locked = rt_granted
        && !args.no_mlock
        && match rt::lock_memory() {
            Ok(()) => {
                rt_lines.push("memory: locked (mlockall on fault), loop stack pre-faulted".into());
                true
            }
            Err(e) => {
                rt_lines.push(format!("memory: not locked ({e})"));
                false
            }
        };
    LoopRt {
        rt_lines,
        rt_granted,
        locked,
        cpus,
    }
}

/// What the plant thread publishes for the recorder: its true crank state, when it was
/// serviced, and its deadlines' epoch (0 until its first service).
#[derive(Clone)]
struct PlantShared {
    q_rad: Arc<AtomicU64>,
    qd_rad_s: Arc<AtomicU64>,
    t_ns: Arc<AtomicU64>,
    epoch_ns: Arc<AtomicU64>,
}

impl Default for PlantShared {
    fn default() -> Self {
        PlantShared {
            q_rad: Arc::new(f64_cell(0.0)),
            qd_rad_s: Arc::new(f64_cell(0.0)),
            t_ns: Arc::new(AtomicU64::new(0)),
            epoch_ns: Arc::new(AtomicU64::new(0)),
        }
    }
}

/// What the plant thread returns: its statistics, the drive's watchdog expiries and
/// its real-time set-up.
type PlantThreadResult = (vscreen_plant::plant::PlantStats, u64, Option<rt::RtReport>);

/// The plant in real time on its own thread (SCHED_FIFO 49 and `cpu` when asked).
fn spawn_plant(
    mut plant: Plant<crate::can::vbus::VbusEndpoint>,
    clock: MonotonicClock,
    stop: Arc<AtomicBool>,
    shared: &PlantShared,
    want_rt: bool,
    cpu: Option<usize>,
) -> std::io::Result<std::thread::JoinHandle<PlantThreadResult>> {
    let sh = shared.clone();
    std::thread::Builder::new()
        .name("vscreen-plant".into())
        // locked in RAM whole under mlockall: the daemon's in-process plant's size
        .stack_size(crate::app::run::THREAD_STACK_BYTES)
        .spawn(move || {
            let rt_report = want_rt.then(|| {
                rt::apply(&crate::config::RtConfig {
                    sched_fifo_priority: 49,
                    // off the loop's CPU: a plant service never preempts a tick
                    cpu_affinity: cpu.into_iter().collect(),
                    mlockall: false,
                })
            });
            vscreen_plant::run_realtime_with(&mut plant, &clock, &stop, None, |p| {
                if sh.epoch_ns.load(Ordering::Relaxed) == 0 {
                    sh.epoch_ns.store(p.epoch_ns().max(1), Ordering::Release);
                }
                sh.q_rad
                    .store(p.mechanism().q_rad().to_bits(), Ordering::Relaxed);
                sh.qd_rad_s
                    .store(p.mechanism().qd_rad_s().to_bits(), Ordering::Relaxed);
                sh.t_ns.store(clock.now_ns(), Ordering::Release);
            });
            (
                plant.stats(),
                plant.drive().counters().watchdog_expiries,
                rt_report,
            )
        })
}

/// `--capture`: a thread draining a tap of the bus into a candump -L file (wall-clock
/// timestamps, as candump writes them); it returns the frames written.
fn spawn_capture(
    args: &Args,
    vbus: &VirtualBus,
    clock: MonotonicClock,
    stop: Arc<AtomicBool>,
) -> anyhow::Result<Option<std::thread::JoinHandle<std::io::Result<u64>>>> {
    let Some(path) = &args.capture else {
        return Ok(None);
    };
    let mut w =
        CaptureWriter::create(path).with_context(|| format!("--capture {}", path.display()))?;
    let mut tap = vbus.tap("capture");
    let wall0 = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap_or_default()
        .as_nanos() as u64;
    let mono0 = clock.now_ns();
    let h = std::thread::Builder::new()
        .name("vscreen-capture".into())
        // formats candump lines only: small, as it is locked in RAM under mlockall
        .stack_size(256 * 1024)
        .spawn(move || -> std::io::Result<u64> {
            crate::daemon::rt::reset_to_default_scheduler();
            let mut drain = |w: &mut CaptureWriter<std::fs::File>| -> std::io::Result<()> {
                while let Ok(Some(item)) = tap.try_recv() {
                    if let Rx::Frame(r) = item {
                        w.write(
                            wall0 + r.timestamp_ns.saturating_sub(mono0),
                            "vcan0",
                            &r.frame,
                        )?;
                    }
                }
                Ok(())
            };
            while !stop.load(Ordering::Relaxed) {
                drain(&mut w)?;
                std::thread::sleep(Duration::from_millis(2));
            }
            drain(&mut w)?;
            w.flush()?;
            Ok(w.frames())
        })?;
    Ok(Some(h))
}

/// The progress line on stderr, five times a second (none with `--quiet`).
fn spawn_progress(
    args: &Args,
    status: Arc<StatusCell>,
    clock: MonotonicClock,
    stop: Arc<AtomicBool>,
) -> std::io::Result<Option<std::thread::JoinHandle<()>>> {
    if args.quiet {
        return Ok(None);
    }
    let t0 = clock.now_ns();
    let h = std::thread::Builder::new()
        .name("vscreen-progress".into())
        // formats one line: small, as it is locked in RAM under mlockall
        .stack_size(256 * 1024)
        .spawn(move || {
            crate::daemon::rt::reset_to_default_scheduler();
            use std::io::Write;
            while !stop.load(Ordering::Relaxed) {
                std::thread::sleep(Duration::from_millis(200));
                let s = status.read();
                let mut e = std::io::stderr().lock();
                let _ = write!(
                    e,
                    "\r t {:6.1} s | crank {:5.2} Hz | screen {:5.2} g | jitter p99 {:6.1} us | {:<8}",
                    (clock.now_ns() - t0) as f64 * 1e-9,
                    s.crank_hz,
                    s.peak_acc_g,
                    s.jitter.p99_ns as f64 * 1e-3,
                    s.state.name()
                );
                let _ = e.flush();
            }
            let _ = writeln!(std::io::stderr());
        })?;
    Ok(Some(h))
}

/// The loop alone on its CPU, its deadlines half a loop period off the plant's, so that
/// the two never wake, lock the bus or send at once (issue 14: what the loop adds over a
/// bare SCHED_FIFO thread). Pinned only now, on the loop's own thread: the helper threads
/// spawned before keep the whole mask. Returns the loop's first deadline (None: as usual).
fn pin_and_phase_loop(
    cpus: Option<(usize, usize)>,
    plant_epoch_ns: u64,
    plant_tick_ns: u64,
    period_ns: u64,
    now_ns: u64,
    rt_lines: &mut Vec<String>,
) -> Option<crate::can::MonotonicNs> {
    let (loop_cpu, plant_cpu) = cpus?;
    let r = rt::apply(&crate::config::RtConfig {
        sched_fifo_priority: 0,
        cpu_affinity: vec![loop_cpu],
        mlockall: false,
    });
    match r.affinity {
        Some(Ok(())) => rt_lines.push(format!("loop: CPU {loop_cpu}, plant: CPU {plant_cpu}")),
        Some(Err(e)) => rt_lines.push(format!("loop: CPU affinity refused ({e})")),
        None => {}
    }
    if plant_epoch_ns == 0 {
        return None;
    }
    rt_lines.push(format!(
        "loop: deadlines {:.0} us after the plant's",
        (period_ns / 2) as f64 * 1e-3
    ));
    use crate::can::{DurationNs, MonotonicNs};
    Some(rt::half_period_phase(
        MonotonicNs::from_ns(plant_epoch_ns),
        DurationNs::from_ns(plant_tick_ns),
        DurationNs::from_ns(period_ns),
        MonotonicNs::from_ns(now_ns) + DurationNs::from_ns(period_ns),
    ))
}

/// Run the demo; returns the summary (the CLI prints it).
pub fn run_demo(args: &Args) -> anyhow::Result<DemoSummary> {
    validate_args(args)?;
    let args = &effective_args(args)?;
    if args.simulated {
        run_demo_simulated(args)
    } else {
        run_demo_realtime(args)
    }
}

/// The encoder silence the demo's daemon tolerates on a shared host.
///
/// The demo runs on whatever machine it is given, often a shared one: a plant thread
/// preempted for 10-20 ms happens there even with SCHED_FIFO (a VM's host steals CPU;
/// a bare SCHED_FIFO sleeper here has seen 21 ms), and far more without it. Tolerate
/// 50 ms of encoder silence with SCHED_FIFO (half the drive's 100 ms watchdog; 25 ms
/// latched encoder_silent once at load 25), 100 ms without, instead of the daemon's
/// 5 periods (a real controller on an RT-capable host keeps the default).
fn demo_encoder_silent_periods(rt_granted: bool, rate_hz: u32) -> u32 {
    let silent_ms = if rt_granted { 50 } else { 100 };
    (silent_ms * rate_hz).div_ceil(1000).max(5)
}

/// The demo in real time: the plant on its own thread, the loop on this one.
fn run_demo_realtime(args: &Args) -> anyhow::Result<DemoSummary> {
    let wall_start = std::time::Instant::now();
    let LoopRt {
        mut rt_lines,
        rt_granted,
        locked,
        cpus,
    } = loop_rt_setup(args);
    let mut cfg = demo_daemon_config(args)?;
    cfg.faults.encoder_silent_periods = demo_encoder_silent_periods(rt_granted, args.rate_hz);

    let clock = MonotonicClock;
    let mut vcfg = VbusConfig::with_bitrate(cfg.bus.bitrate_bps);
    vcfg.rx_queue_len = 8192;
    let vbus = VirtualBus::new(vcfg, clock);
    let mut ctl_bus = vbus.endpoint("vscreen");
    let mut plant = Plant::new(demo_plant_config(args)?, vbus.endpoint("plant"))
        .context("virtual prototype")?;
    plant.attach_vbus(vbus.clone());

    let (logger, sink) = Logger::spawn().context("logger thread")?;
    let status = Arc::new(StatusCell::new());
    let links = Links {
        requests: None,
        replies: None,
        status: Some(status.clone()),
        events: Some(sink),
    };
    let (mut ctl, ramp_s) = demo_controller(args, &cfg, links)?;

    let stop_all = Arc::new(AtomicBool::new(false));
    let shared = PlantShared::default();
    let plant_tick_ns = plant.tick_ns();

    // The plant: serviced on absolute 1 ms deadlines; publishes its true crank state.
    let plant_thread = spawn_plant(
        plant,
        clock,
        stop_all.clone(),
        &shared,
        !args.no_rt,
        cpus.map(|(_, p)| p),
    )?;

    let capture_thread = spawn_capture(args, &vbus, clock, stop_all.clone())?;

    let progress_thread = spawn_progress(args, status.clone(), clock, stop_all.clone())?;

    // The loop, on this thread, once the drive has been up for a while.
    std::thread::sleep(Duration::from_secs_f64(DRIVE_UP_BEFORE_DAEMON_S));
    discard_backlog(&mut ctl_bus);
    install_signal_handlers();
    let t0 = clock.now_ns();
    let bus_busy0_ns = vbus.load().busy_ns;
    let stop_at_s = demo_stop_at_s(args, &cfg, ramp_s);
    let stop = demo_stop_control(args, t0, stop_at_s);
    let mut rec = Recorder::new(args, t0, ramp_s, stop_at_s);
    let first_deadline = pin_and_phase_loop(
        cpus,
        shared.epoch_ns.load(Ordering::Acquire),
        plant_tick_ns,
        ctl.period_ns(),
        clock.now_ns(),
        &mut rt_lines,
    );
    // The stack a tick may reach, faulted in now (locked, when memory is).
    rt::prefault_stack();
    let warm_at_ns = t0 + (LOOP_WARMUP_S * 1e9) as u64;
    let mut faults_at_warm: Option<u64> = None;
    // Start at the first tick: Arming waits for the drive's heartbeat to confirm.
    ctl.inject_command(Command::Start);
    let exit = run_loop_with(
        &clock,
        &mut ctl_bus,
        &mut ctl,
        &stop,
        first_deadline,
        |_| {},
        |rep, t_ns| {
            if faults_at_warm.is_none() && t_ns >= warm_at_ns {
                faults_at_warm = rt::thread_page_faults();
            }
            // The plant thread published its state at its own last service tick: carry
            // its angle to the tick's time at its speed (the two threads are not in step).
            let at = shared.t_ns.load(Ordering::Acquire);
            let q = f64::from_bits(shared.q_rad.load(Ordering::Relaxed));
            let qd = f64::from_bits(shared.qd_rad_s.load(Ordering::Relaxed));
            let dt_s = (t_ns as f64 - at as f64) * 1e-9;
            rec.on_tick(rep, t_ns, q + qd * dt_s, qd)
        },
    );
    let t_end = clock.now_ns();
    let loop_page_faults_after_warmup = faults_at_warm
        .zip(rt::thread_page_faults())
        .map(|(a, b)| b.saturating_sub(a));
    if locked {
        // What follows (joins, the summary, the plots) may allocate freely.
        rt::unlock_memory();
    }
    stop_all.store(true, Ordering::Relaxed);
    let (plant_stats, drive_watchdog_expiries, plant_rt) = plant_thread
        .join()
        .map_err(|_| anyhow::anyhow!("plant thread panicked"))?;
    match plant_rt.and_then(|r| r.sched_fifo) {
        Some(Ok(p)) => rt_lines.push(format!("plant: SCHED_FIFO priority {p}")),
        Some(Err(e)) => rt_lines.push(format!(
            "plant: SCHED_FIFO refused ({e}); default scheduler"
        )),
        None => {}
    }
    let captured = match capture_thread {
        Some(h) => h
            .join()
            .map_err(|_| anyhow::anyhow!("capture thread panicked"))?
            .context("writing the capture")?,
        None => 0,
    };
    if let Some(h) = progress_thread {
        let _ = h.join();
    }

    let summary = summarize(RunOutcome {
        args,
        ctl: &ctl,
        rec: &rec,
        exit,
        duration_s: (t_end - t0) as f64 * 1e-9,
        bus_load_percent: loop_bus_load_percent(&vbus, bus_busy0_ns, t0, t_end),
        wall_s: wall_start.elapsed().as_secs_f64(),
        clock: "monotonic",
        captured,
        rt_lines,
        plant_ticks: plant_stats.ticks,
        drive_watchdog_expiries,
        bus: None,
        loop_page_faults_after_warmup,
    });
    drop(ctl);
    logger.join();
    if let Some(dir) = &args.plot {
        write_plots(dir, &rec.samples, rec.target_rad_s)
            .with_context(|| format!("--plot {}", dir.display()))?;
    }
    Ok(summary)
}

fn demo_stop_control(args: &Args, t0_ns: u64, stop_at_s: f64) -> StopControl {
    StopControl {
        stop: Arc::new(AtomicBool::new(false)),
        watch_signals: true,
        stop_at: Some(crate::can::MonotonicNs::from_ns(
            t0_ns + (stop_at_s * 1e9) as u64,
        )),
        hard_deadline: Some(crate::can::MonotonicNs::from_ns(
            t0_ns + ((args.seconds + 5.0) * 1e9) as u64,
        )),
    }
}

/// `vscreen demo --simulated`: the same controller, loop and plant as in real
/// time, on one thread and a [`SimClock`]. The loop's sleep jumps the clock to
/// the next deadline; just before each tick the plant is serviced up to it, so
/// the controller reads what the drive broadcast in the period that ended, as on
/// the real bus. The plant keeps its own 1 ms service ticks and RK4 substeps.
fn run_demo_simulated(args: &Args) -> anyhow::Result<DemoSummary> {
    let wall_start = std::time::Instant::now();
    // Simulated time has no preemption: the daemon's own encoder-silence
    // tolerance (5 encoder periods) applies unchanged.
    let cfg = demo_daemon_config(args)?;
    let clock = SimClock::new();
    let mut vcfg = VbusConfig::with_bitrate(cfg.bus.bitrate_bps);
    vcfg.rx_queue_len = 8192;
    let vbus = VirtualBus::new(vcfg, clock.clone());
    let mut ctl_bus = vbus.endpoint("vscreen");
    let mut plant = Plant::new(demo_plant_config(args)?, vbus.endpoint("plant"))
        .context("virtual prototype")?;
    plant.attach_vbus(vbus.clone());
    let mut capture = match &args.capture {
        Some(path) => Some((
            CaptureWriter::create(path).with_context(|| format!("--capture {}", path.display()))?,
            vbus.tap("capture"),
        )),
        None => None,
    };
    // candump -L stamps are wall-clock seconds: the simulated run is dated from its start.
    let wall0_ns = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap_or_default()
        .as_nanos() as u64;

    let (logger, sink) = Logger::spawn().context("logger thread")?;
    let status = Arc::new(StatusCell::new());
    let links = Links {
        requests: None,
        replies: None,
        status: Some(status.clone()),
        events: Some(sink),
    };
    let (mut ctl, ramp_s) = demo_controller(args, &cfg, links)?;

    // The drive has been up for a while when the daemon starts.
    while clock.now_ns() < (DRIVE_UP_BEFORE_DAEMON_S * 1e9) as u64 {
        clock.advance_ns(plant.tick_ns());
        plant.advance_to(clock.now_ns());
    }
    discard_backlog(&mut ctl_bus);
    install_signal_handlers();
    let t0 = clock.now_ns();
    let bus_busy0_ns = vbus.load().busy_ns;
    let stop_at_s = demo_stop_at_s(args, &cfg, ramp_s);
    let stop = demo_stop_control(args, t0, stop_at_s);
    let mut rec = Recorder::new(args, t0, ramp_s, stop_at_s);
    let plant_qd = std::cell::Cell::new(0.0f64);
    let plant_q = std::cell::Cell::new(0.0f64);
    let mut capture_err: Option<std::io::Error> = None;
    let mut progress = Progress::new(args);
    ctl.inject_command(Command::Start);
    let exit = run_loop_with(
        &clock,
        &mut ctl_bus,
        &mut ctl,
        &stop,
        None,
        |t_ns| {
            plant.advance_to(t_ns);
            plant_qd.set(plant.mechanism().qd_rad_s());
            plant_q.set(plant.mechanism().q_rad());
            if let Some((w, tap)) = capture.as_mut() {
                if let Err(e) = drain_capture(w, tap, wall0_ns) {
                    capture_err.get_or_insert(e);
                }
            }
        },
        |rep, t_ns| {
            rec.on_tick(rep, t_ns, plant_q.get(), plant_qd.get());
            progress.tick(t_ns, &status);
        },
    );
    progress.finish();
    let t_end = clock.now_ns();
    // The shutdown's last frames are still on the wire (the bus model delivers a
    // frame at its end of frame): let 5 ms of bus time pass, the plant serviced as
    // before (it reads them), then 5 ms more without it, and read what it sent, so
    // every frame sent is accounted for as received or dropped.
    for _ in 0..5 {
        clock.advance_ns(1_000_000);
        plant.advance_to(clock.now_ns());
        if let Some((w, tap)) = capture.as_mut() {
            drain_capture(w, tap, wall0_ns)?;
        }
    }
    clock.advance_ns(5_000_000);
    discard_backlog(&mut ctl_bus);
    let bus_counters = BusCounters::new(ctl_bus.stats(), plant.bus().stats());
    let captured = match capture.as_mut() {
        Some((w, tap)) => {
            drain_capture(w, tap, wall0_ns)?;
            if let Some(e) = capture_err {
                return Err(anyhow::Error::new(e).context("writing the capture"));
            }
            w.flush().context("writing the capture")?;
            w.frames()
        }
        None => 0,
    };
    let summary = summarize(RunOutcome {
        args,
        ctl: &ctl,
        rec: &rec,
        exit,
        duration_s: (t_end - t0) as f64 * 1e-9,
        bus_load_percent: loop_bus_load_percent(&vbus, bus_busy0_ns, t0, t_end),
        wall_s: wall_start.elapsed().as_secs_f64(),
        clock: "simulated",
        captured,
        rt_lines: vec!["simulated time: no real-time scheduling asked for".into()],
        plant_ticks: plant.stats().ticks,
        drive_watchdog_expiries: plant.drive().counters().watchdog_expiries,
        bus: Some(bus_counters),
        loop_page_faults_after_warmup: None,
    });
    drop(ctl);
    logger.join();
    if let Some(dir) = &args.plot {
        write_plots(dir, &rec.samples, rec.target_rad_s)
            .with_context(|| format!("--plot {}", dir.display()))?;
    }
    Ok(summary)
}

/// The daemon opens its socket when it starts: what the drive sent before that is
/// not queued for it (the demo's endpoint exists from the start, so drop it).
fn discard_backlog(bus: &mut crate::can::vbus::VbusEndpoint) {
    while let Ok(Some(_)) = bus.try_recv() {}
}

fn drain_capture(
    w: &mut CaptureWriter<std::fs::File>,
    tap: &mut crate::can::vbus::VbusEndpoint,
    wall0_ns: u64,
) -> std::io::Result<()> {
    while let Ok(Some(item)) = tap.try_recv() {
        if let Rx::Frame(r) = item {
            w.write(wall0_ns + r.timestamp_ns, "vcan0", &r.frame)?;
        }
    }
    Ok(())
}

/// The simulated run's progress bar (`tools::progress`: on a terminal only, never with
/// --quiet or --json): simulated seconds done of `--seconds`, the rate (simulated
/// seconds per wall second: the real-time factor), the time left, and the screen's
/// state, at most five times per wall second.
struct Progress {
    bar: crate::tools::progress::Progress,
    wall0: std::time::Instant,
    last_s: f64,
}

impl Progress {
    fn new(args: &Args) -> Progress {
        let show = crate::tools::progress::Progress::wanted(args.quiet || args.json);
        Progress {
            bar: crate::tools::progress::Progress::new(
                args.seconds.max(0.0).ceil() as u64,
                "s simulated",
                show,
            ),
            wall0: std::time::Instant::now(),
            last_s: 0.0,
        }
    }

    fn tick(&mut self, t_ns: u64, status: &StatusCell) {
        // Look at the wall clock only every 1024 ticks: it is the loop's hot path.
        if !self.bar.is_visible() || (t_ns / 1_000_000) % 1024 != 0 {
            return;
        }
        let wall_s = self.wall0.elapsed().as_secs_f64();
        if wall_s - self.last_s < 0.2 {
            return;
        }
        self.last_s = wall_s;
        let s = status.read();
        self.bar.set(t_ns / 1_000_000_000);
        self.bar.message(format!(
            "crank {:5.2} Hz | screen {:5.2} g | {}",
            s.crank_hz,
            s.peak_acc_g,
            s.state.name()
        ));
    }

    fn finish(&self) {
        self.bar.finish();
    }
}

fn write_plots(dir: &std::path::Path, s: &[Sample], target: f64) -> anyhow::Result<()> {
    use crate::tools::plot::{figure, Chart, Series};
    std::fs::create_dir_all(dir)?;
    let pts = |f: &dyn Fn(&Sample) -> f64| -> Vec<(f64, f64)> {
        s.iter()
            .filter(|x| f(x).is_finite())
            .map(|x| (x.t_s, f(x)))
            .collect()
    };
    let (reference, est, truth) = (
        pts(&|x| x.speed_ref),
        pts(&|x| x.speed_est),
        pts(&|x| x.speed_plant),
    );
    let tgt: Vec<(f64, f64)> = s.iter().map(|x| (x.t_s, target)).collect();
    figure(
        &dir.join("speed.svg"),
        "Crank speed against target",
        &[Chart {
            title: "crank speed",
            x_label: "t (s)",
            y_label: "rad/s",
            series: &[
                Series {
                    name: "target",
                    points: &tgt,
                },
                Series {
                    name: "reference (ramp)",
                    points: &reference,
                },
                Series {
                    name: "estimated (controller)",
                    points: &est,
                },
                Series {
                    name: "plant (true)",
                    points: &truth,
                },
            ],
        }],
    )?;
    let torque = pts(&|x| x.torque);
    figure(
        &dir.join("torque.svg"),
        "Torque at R1",
        &[Chart {
            title: "commanded torque",
            x_label: "t (s)",
            y_label: "N*m",
            series: &[Series {
                name: "torque",
                points: &torque,
            }],
        }],
    )?;
    let (z, a, b, g) = (
        pts(&|x| x.z_mm),
        pts(&|x| x.alpha_deg),
        pts(&|x| x.beta_deg),
        pts(&|x| x.acc_g),
    );
    figure(
        &dir.join("platform.svg"),
        "Predicted platform motion",
        &[
            Chart {
                title: "heave z",
                x_label: "t (s)",
                y_label: "mm",
                series: &[Series {
                    name: "z",
                    points: &z,
                }],
            },
            Chart {
                title: "rotation alpha (about x)",
                x_label: "t (s)",
                y_label: "deg",
                series: &[Series {
                    name: "alpha",
                    points: &a,
                }],
            },
            Chart {
                title: "rotation beta (about R5)",
                x_label: "t (s)",
                y_label: "deg",
                series: &[Series {
                    name: "beta",
                    points: &b,
                }],
            },
            Chart {
                title: "acceleration",
                x_label: "t (s)",
                y_label: "g",
                series: &[Series {
                    name: "|a|",
                    points: &g,
                }],
            },
        ],
    )?;
    let (qdd, res) = (pts(&|x| x.qdd_pred), pts(&|x| x.residual));
    figure(
        &dir.join("model.svg"),
        "Model prediction against the plant",
        &[
            Chart {
                title: "crank speed: controller estimate vs plant",
                x_label: "t (s)",
                y_label: "rad/s",
                series: &[
                    Series {
                        name: "estimated",
                        points: &est,
                    },
                    Series {
                        name: "plant (true)",
                        points: &truth,
                    },
                ],
            },
            Chart {
                title: "predicted crank acceleration",
                x_label: "t (s)",
                y_label: "rad/s^2",
                series: &[Series {
                    name: "qdd predicted",
                    points: &qdd,
                }],
            },
            Chart {
                title: "residual (measured - predicted speed)",
                x_label: "t (s)",
                y_label: "rad/s",
                series: &[Series {
                    name: "residual",
                    points: &res,
                }],
            },
        ],
    )?;
    Ok(())
}

fn us(ns: u64) -> f64 {
    ns as f64 * 1e-3
}

/// Run the command.
pub fn run(args: Args) -> anyhow::Result<()> {
    if crate::operator::journal::init(log::LevelFilter::Warn).is_err() {
        // A logger is already installed (tests): fine.
    }
    let s = run_demo(&args)?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&s)?);
        return Ok(());
    }
    println!(
        "vscreen demo: {:.1} s at {} Hz, speed-hold {} Hz on the virtual prototype",
        s.duration_s, s.rate_hz, s.target_hz
    );
    println!(
        "  clock         {}: {:.1} s of it in {:.2} s of wall time (x{:.1} real time)",
        s.clock, s.duration_s, s.wall_s, s.real_time_factor
    );
    println!(
        "  tracking      RMS {:.3} % of target ({:.3} rad/s), max {:.3} rad/s during the hold",
        s.tracking_rms_percent, s.tracking_rms_rad_s, s.tracking_max_rad_s
    );
    println!(
        "  torque        {:.4} .. {:.4} N*m; peak platform acceleration {:.2} g",
        s.torque_min_nm, s.torque_max_nm, s.peak_acc_g
    );
    println!(
        "  jitter        p50 {:.1} us, p99 {:.1} us, p99.9 {:.1} us, max {:.1} us",
        us(s.jitter.p50_ns),
        us(s.jitter.p99_ns),
        us(s.jitter.p999_ns),
        us(s.jitter.max_ns)
    );
    println!(
        "  tick exec     p50 {:.1} us, p99 {:.1} us, max {:.1} us",
        us(s.exec.p50_ns),
        us(s.exec.p99_ns),
        us(s.exec.max_ns)
    );
    println!(
        "  ticks         {} (expected {}), overruns {}",
        s.ticks, s.expected_ticks, s.overruns
    );
    match s.stop_confirmed {
        Some(true) => println!("  stop          confirmed: the drive's heartbeat reported IDLE"),
        Some(false) => println!(
            "  stop          NOT confirmed: no heartbeat reporting IDLE within the bounded wait"
        ),
        None => println!("  stop          the run did not end through a stop"),
    }
    if s.faults.is_empty() {
        println!("  faults        none; final state {}", s.final_state.name());
    } else {
        let names: Vec<&str> = s.faults.iter().map(|f| f.fault.name()).collect();
        println!(
            "  faults        {}; final state {}",
            names.join(", "),
            s.final_state.name()
        );
    }
    println!(
        "  frames        tx {}, rx {}, rejected {}",
        s.frames_tx, s.frames_rx, s.frames_rejected
    );
    println!("  bus load      {:.1} % of 1 Mbit/s", s.bus_load_percent);
    println!(
        "  memory        VmRSS {:.1} MiB, peak (VmHWM) {:.1} MiB",
        s.rss_kib as f64 / 1024.0,
        s.rss_peak_kib as f64 / 1024.0
    );
    if let Some(p) = &args.capture {
        println!(
            "  capture       {} frames in {}",
            s.captured_frames,
            p.display()
        );
    }
    if let Some(d) = &args.plot {
        println!(
            "  plots         {}/{{speed,torque,platform,model}}.svg",
            d.display()
        );
    }
    if let Some(n) = s.loop_page_faults_after_warmup {
        println!("  page faults   {n} on the loop's thread after its first {LOOP_WARMUP_S} s");
    }
    for l in &s.rt {
        println!("  real-time     {l}");
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn without_plot_nothing_is_kept_for_it() {
        let (_, keep) = sample_plan(false, 86_400.0, 1000);
        assert_eq!(keep, 0);
        let (_, keep) = sample_plan(false, 20.0, 4000);
        assert_eq!(keep, 0);
    }

    /// The plot's samples are bounded however long the run, and still span all of it:
    /// every `decim`-th tick of the run (seconds + 6 s of stop margin) fits in `keep`.
    #[test]
    fn plot_samples_are_bounded_and_span_the_run() {
        for (seconds, rate_hz) in [(20.0, 1000), (20.0, 4000), (3600.0, 1000), (86_400.0, 4000)] {
            let (decim, keep) = sample_plan(true, seconds, rate_hz);
            assert!(keep <= MAX_SAMPLES, "{seconds} s: {keep}");
            let ticks = ((seconds + 6.0) * rate_hz as f64) as u64;
            assert!(
                ticks / decim <= keep as u64,
                "{seconds} s at {rate_hz} Hz: {decim} {keep}"
            );
            // not coarser than needed: with half the stride it would not fit
            assert!(
                ticks / (decim / 2).max(1) + 1 >= keep as u64,
                "{seconds} s at {rate_hz} Hz"
            );
        }
        // a short run is sampled at 100 Hz
        assert_eq!(sample_plan(true, 20.0, 1000), (10, 2616));
    }
}
