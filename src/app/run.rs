//! `vscreen run`: the daemon.
//!
//! Opens the CAN interface from the config (`bus.iface`, or `--iface`), starts
//! the real-time loop on its own thread (with the config's SCHED_FIFO, affinity
//! and mlockall, each reported when refused), then the operators' side in the
//! one start-up order of [`crate::app::startup`]: once the loop ticks, the
//! control socket server (`crate::operator::server`, which restores the last
//! acknowledged profile and honours `autostart`), then READY=1 to systemd and
//! the watchdog, fed only while the loop keeps ticking. If that fails the loop
//! is stopped and the daemon exits non-zero without READY. SIGTERM: Stopping
//! (ramp to rest, axis idle), then exit; the last frame on the bus is zero torque.
//!
//! With `bus.iface = "virtual"` the daemon runs on the in-process bus against the
//! virtual prototype (for tests of the whole daemon without CAN).
//!
//! # Drive settings the daemon needs on a real ODrive
//! Set once with `odrivetool` (and `save_configuration()`), as for the virtual
//! prototype (`vscreen::daemon::sim::plant_config_for_daemon`). The README's table
//! ("Settings the real ODrive needs") has both firmware lines side by side with the
//! sources; in short (0.5.x name / 0.6.x name):
//! - `axis0.config.can.node_id` = `drive.node_id`; `odrv0.can.config.baud_rate` = 1 Mbit/s;
//! - encoder estimates every 1 ms: `axis0.config.can.encoder_rate_ms = 1` /
//!   `encoder_msg_rate_ms = 1` (the factory 10 ms trips the encoder-silent fault);
//! - 0.5.x only: `axis0.config.can.encoder_count_rate_ms = 1` (Get_Encoder_Count: the
//!   crank angle comes from its exact counts there) and `encoder.cpr` in vscreen.toml =
//!   `axis0.encoder.config.cpr`; 0.6.x instead: `axis0.pos_vel_mapper.config.circular =
//!   True` with `circular_output_range = encoder.gear_ratio` (unverified);
//! - heartbeat every 10 ms: `heartbeat_rate_ms = 10` / `heartbeat_msg_rate_ms = 10`;
//! - `axis0.config.enable_watchdog = True`, `watchdog_timeout = 0.05` s: the daemon
//!   sends a torque command every tick, so the drive stops on its own within 50 ms
//!   if the daemon or the bus dies;
//! - calibration kept: 0.5.x `axis0.motor.config.pre_calibrated = True` and
//!   `axis0.encoder.config.pre_calibrated = True` (an incremental encoder needs its
//!   index, `use_index = True` with `startup_encoder_index_search = True`, or
//!   `startup_encoder_offset_calibration = True`: fw-v0.5.6 forces the encoder's flag off
//!   at every boot otherwise, `encoder.cpp:130-137`); 0.6.x a saved full calibration
//!   (`motor.config.phase_resistance_valid`, `phase_inductance_valid`,
//!   `commutation_mapper.config.offset_valid`);
//! - set by the daemon when arming, both lines: Set_Controller_Mode(TORQUE_CONTROL,
//!   PASSTHROUGH); Set_Limits with a velocity limit `drive.vel_limit_margin` times its
//!   overspeed threshold and a current limit matching `limits.torque_nm` through
//!   `drive.torque_constant_nm_per_a`; Set_Vel_Gains with `drive.vel_gain_nm_per_rad_s`,
//!   because in torque mode the drive clamps torque to `(vel_limit - |vel|) x vel_gain`
//!   (fw-v0.5.6 `controller.cpp:137-141`): a config whose torque limit that clamp would
//!   cut at the overspeed threshold is refused at load.
//!
//! A fault at arming or start-up is logged with the setting it most likely points at
//! ([`crate::daemon::diagnose`]).

use crate::app::startup::attach;
use crate::can::socketcan_bus::SocketCanBus;
use crate::can::vbus::{VbusConfig, VirtualBus};
use crate::can::{CanBus, MonotonicClock};
use crate::config::DaemonConfig;
use crate::daemon::controller::{Controller, Links};
use crate::daemon::events::Logger;
use crate::daemon::handoff::{LoopReply, LoopRequest};
use crate::daemon::rt;
use crate::daemon::runner::{install_signal_handlers, run_loop, LoopExit, StopControl};
use crate::daemon::sim::plant_config_for_daemon;
use crate::daemon::status::StatusCell;
use anyhow::Context;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

/// Command-line arguments.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The daemon's configuration file.
    #[arg(long, value_name = "FILE", default_value = "/etc/vscreen/vscreen.toml")]
    pub config: PathBuf,
    /// CAN interface, overriding `bus.iface` ("virtual": in-process bus with the virtual prototype).
    #[arg(long)]
    pub iface: Option<String>,
}

/// Stack of the loop and the in-process plant threads. Under `mlockall` a stack is
/// locked in RAM whole, and the default 2 MiB each was most of the daemon's idle RSS
/// (issue 10 item 9). Measured (09:35 UTC, debug build, without mlockall, the smaps
/// Rss of each stack after running speed-hold, a live switch to a table and a stop):
/// at most 248 KiB used; 1 MiB leaves a margin of 4.
pub const THREAD_STACK_BYTES: usize = 1024 * 1024;

/// Most glibc malloc arenas (`M_ARENA_MAX`). glibc gives each new thread its own
/// arena, up to 8 per CPU; under `mlockall` every arena's pages stay locked. The
/// daemon's threads allocate little, outside the loop: two arenas are plenty.
pub const MALLOC_ARENAS: i32 = 2;

/// Bounds glibc's malloc arenas (before any thread starts).
fn limit_malloc_arenas() {
    #[cfg(target_env = "gnu")]
    // SAFETY: mallopt with a documented parameter, before other threads exist.
    if unsafe { libc::mallopt(libc::M_ARENA_MAX, MALLOC_ARENAS) } != 1 {
        log::warn!("mallopt(M_ARENA_MAX, {MALLOC_ARENAS}) refused");
    }
}

/// Capacity of the request and reply channels (a handful of operators).
pub const REQUEST_QUEUE_LEN: usize = 16;

fn run_on<B: CanBus + 'static>(
    cfg: DaemonConfig,
    bus: B,
    plant_stop: Option<Arc<AtomicBool>>,
) -> anyhow::Result<LoopExit> {
    let (req_tx, req_rx) = crossbeam_channel::bounded::<LoopRequest>(REQUEST_QUEUE_LEN);
    let (rep_tx, rep_rx) = crossbeam_channel::bounded::<LoopReply>(REQUEST_QUEUE_LEN);
    let status = Arc::new(StatusCell::new());
    let (logger, sink) = Logger::spawn().context("logger thread")?;
    let links = Links {
        requests: Some(req_rx),
        replies: Some(rep_tx),
        status: Some(status.clone()),
        events: Some(sink),
    };
    let mut ctl = Controller::from_config(&cfg, links)?;
    install_signal_handlers();
    let rt_cfg = cfg.rt.clone();
    let loop_stop = Arc::new(AtomicBool::new(false));
    let stop = StopControl {
        stop: Arc::clone(&loop_stop),
        watch_signals: true,
        ..StopControl::default()
    };
    let mut bus = bus;
    let loop_thread = std::thread::Builder::new()
        .name("vscreen-loop".into())
        .stack_size(THREAD_STACK_BYTES)
        .spawn(move || {
            rt::apply(&rt_cfg).log();
            let exit = run_loop(&MonotonicClock, &mut bus, &mut ctl, &stop, |_, _| {});
            drop(ctl); // closes the event sink: the logger drains and ends
            exit
        })?;

    // The one start-up sequence (`app::startup`): the loop ticks, then the
    // socket and the restore, then READY=1 and the watchdog.
    let side = match attach(&cfg, req_tx, rep_rx, Arc::clone(&status)) {
        Ok(side) => side,
        Err(e) => {
            // No READY: stop the loop (ramp to rest, zero torque) and exit
            // non-zero, so systemd reports the failure and restarts the service.
            log::error!("start-up failed: {e:#}; stopping the loop");
            loop_stop.store(true, Ordering::Relaxed);
            let _ = loop_thread.join();
            if let Some(p) = &plant_stop {
                p.store(true, Ordering::Relaxed);
            }
            logger.join();
            return Err(e.context("daemon start-up"));
        }
    };

    let exit = loop_thread
        .join()
        .map_err(|_| anyhow::anyhow!("loop thread panicked"))?;
    // STOPPING=1, then the socket and the watchdog feeder go
    side.shutdown();
    if let Some(p) = plant_stop {
        p.store(true, Ordering::Relaxed);
    }
    logger.join();
    let snap = status.read();
    log::info!(
        "loop ended in state {} after {} ticks, {} overruns; jitter p99 {:.1} us, max {:.1} us",
        exit.state.name(),
        exit.ticks,
        exit.overruns,
        snap.jitter.p99_ns as f64 * 1e-3,
        snap.jitter.max_ns as f64 * 1e-3
    );
    Ok(exit)
}

/// Run the command.
pub fn run(args: Args) -> anyhow::Result<()> {
    limit_malloc_arenas();
    let _ = crate::operator::journal::init(log::LevelFilter::Info);
    let mut cfg = DaemonConfig::load(&args.config)?;
    if let Some(iface) = args.iface {
        cfg.bus.iface = iface;
        cfg.validate(&args.config.display().to_string())?;
    }
    log::info!(
        "vscreen {} on {} (node {}), {} Hz",
        env!("CARGO_PKG_VERSION"),
        cfg.bus.iface,
        cfg.drive.node_id,
        cfg.loop_.rate_hz
    );
    let exit = if cfg.bus.iface == "virtual" {
        let clock = MonotonicClock;
        let vbus = VirtualBus::new(VbusConfig::with_bitrate(cfg.bus.bitrate_bps), clock);
        let bus = vbus.endpoint("vscreen");
        let mut plant =
            vscreen_plant::Plant::new(plant_config_for_daemon(), vbus.endpoint("plant"))
                .context("virtual prototype")?;
        plant.attach_vbus(vbus.clone());
        let stop = Arc::new(AtomicBool::new(false));
        let s = stop.clone();
        // The in-process plant gets the demo's treatment (issue 10 item 3): a
        // real-time thread just below the loop, so it is not starved by the
        // operators' side or a connection flood...
        let plant_prio = cfg.rt.sched_fifo_priority.saturating_sub(1);
        let (rt_tx, rt_rx) = crossbeam_channel::bounded(1);
        let plant_thread = std::thread::Builder::new()
            .name("vscreen-plant".into())
            .stack_size(THREAD_STACK_BYTES)
            .spawn(move || {
                let granted = plant_prio > 0
                    && matches!(
                        crate::daemon::rt::apply(&crate::config::RtConfig {
                            sched_fifo_priority: plant_prio,
                            cpu_affinity: vec![],
                            mlockall: false,
                        })
                        .sched_fifo,
                        Some(Ok(_))
                    );
                let _ = rt_tx.send(granted);
                vscreen_plant::run_realtime(&mut plant, &clock, &s, None);
            })?;
        let granted = rt_rx.recv_timeout(Duration::from_secs(1)).unwrap_or(false);
        // ...and a tolerance of encoder silence that fits a simulated drive
        // on a shared host (a plant thread preempted for 10-20 ms happens
        // there even with SCHED_FIFO), instead of the 5 periods that assume
        // a real drive: 25 ms with SCHED_FIFO, 100 ms without (the demo's).
        let silent_ms: u32 = if granted { 25 } else { 100 };
        let periods = (silent_ms * cfg.loop_.rate_hz).div_ceil(1000);
        if periods > cfg.faults.encoder_silent_periods {
            cfg.faults.encoder_silent_periods = periods;
        }
        log::info!(
            "in-process plant: {}; encoder silence tolerated for {} periods ({silent_ms} ms)",
            if granted {
                format!("SCHED_FIFO priority {plant_prio}")
            } else {
                "default scheduler (SCHED_FIFO not granted)".to_string()
            },
            cfg.faults.encoder_silent_periods
        );
        let exit = run_on(cfg, bus, Some(stop.clone()));
        stop.store(true, Ordering::Relaxed);
        let _ = plant_thread.join();
        exit?
    } else {
        let bus = SocketCanBus::open(&cfg.bus.iface)
            .with_context(|| format!("opening CAN interface {}", cfg.bus.iface))?;
        run_on(cfg, bus, None)?
    };
    if exit.forced {
        log::warn!("exit forced before the screen was at rest (zero torque sent)");
    }
    Ok(())
}
