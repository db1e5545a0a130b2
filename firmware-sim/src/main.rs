//! `vscreen-plant`: the virtual prototype as a process on a real (v)CAN interface.
//!
//! ```text
//! vscreen-plant --iface vcan0 --node 0 --encoder-period-ms 1 --seconds 30 --json
//! vscreen-plant --config plant.toml --fault encoder-freeze@5.0 --drop-rate 0.01 --garbage-rate 10
//! ```
//!
//! Runs an ODrive-like axis (CANSimple) on a simulated screen in real time until
//! `--seconds` have passed or SIGTERM/SIGINT arrives, then prints a summary (`--json`:
//! one JSON object on stdout). Bus-off on SocketCAN: the plant stops transmitting and
//! receiving (it cannot force the kernel's controller off the bus); the peers see silence.

use anyhow::{bail, Context, Result};
use clap::Parser;
use serde::Serialize;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use vscreen_can::socketcan_bus::SocketCanBus;
use vscreen_can::{CanBus, MonotonicClock};
use vscreen_plant::{
    run_realtime, Fault, FaultKind, FaultPlan, Plant, PlantConfig, PlantStats, RealtimeStats,
};

/// Command line.
#[derive(Parser, Debug)]
#[command(
    name = "vscreen-plant",
    version,
    long_version = long_version(),
    about = "Virtual prototype: an ODrive-like drive (CANSimple) on a simulated vibrating screen"
)]
struct Cli {
    /// SocketCAN interface (e.g. vcan0, can0).
    #[arg(long, default_value = "vcan0")]
    iface: String,
    /// CANSimple node id (0..=63); overrides the config file.
    #[arg(long)]
    node: Option<u8>,
    /// Plant configuration (TOML); defaults to the prototype as built on a factory ODrive.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Encoder estimates period, ms (1 for a 1 kHz master); overrides the config.
    #[arg(long)]
    encoder_period_ms: Option<u32>,
    /// Heartbeat period, ms; overrides the config.
    #[arg(long)]
    heartbeat_period_ms: Option<u32>,
    /// Enable the axis watchdog with this timeout, s; overrides the config.
    #[arg(long)]
    watchdog_s: Option<f64>,
    /// Fault to inject, `KIND[=VALUE]@TIME_S` (repeatable), e.g. `encoder-freeze@5.0`,
    /// `jam=0.5@3`, `broken-strut@2`, `over-current@4`, `silent@6`, `bus-off@8`.
    #[arg(long = "fault", value_name = "SPEC")]
    faults: Vec<String>,
    /// Drop received and transmitted frames with this probability, from t = 0.
    #[arg(long)]
    drop_rate: Option<f64>,
    /// Delay every transmitted frame by this many ms, from t = 0.
    #[arg(long)]
    delay_ms: Option<f64>,
    /// Send garbage frames on random ids at this rate (frames/s), from t = 0.
    #[arg(long)]
    garbage_rate: Option<f64>,
    /// Seed for noise and random faults; overrides the config.
    #[arg(long)]
    seed: Option<u64>,
    /// Run this long, s (default: until SIGTERM/SIGINT).
    #[arg(long)]
    seconds: Option<f64>,
    /// Print the summary as JSON on stdout.
    #[arg(long)]
    json: bool,
    /// Run the service loop under SCHED_FIFO at this priority (1..=99) and lock memory;
    /// needs CAP_SYS_NICE / CAP_IPC_LOCK (root). Default: normal scheduling.
    #[arg(long, value_parser = clap::value_parser!(i32).range(1..=99))]
    rt_priority: Option<i32>,
    /// Write this binary's man page and shell completions into DIR and exit (used by
    /// the package build, `debian/build.sh`; hidden: not a plant option).
    #[arg(long, value_name = "DIR", hide = true)]
    generate_docs: Option<PathBuf>,
}

/// `vscreen-plant --version`: the version and the CANSimple dialects the plant's drive
/// can speak (`[drive] protocol` in its config).
fn long_version() -> &'static str {
    static TEXT: std::sync::OnceLock<String> = std::sync::OnceLock::new();
    TEXT.get_or_init(|| {
        let dialects: Vec<&str> = vscreen_can::cansimple::ProtocolVersion::ALL
            .iter()
            .map(|p| p.describe())
            .collect();
        format!(
            "{}\nCANSimple dialects: {}",
            env!("CARGO_PKG_VERSION"),
            dialects.join("; ")
        )
    })
}

/// The man page `vscreen-plant.1` and bash, zsh and fish completions, from this
/// binary's own clap definition (so the package's copies cannot drift from it).
fn generate_docs(dir: &std::path::Path) -> Result<()> {
    use clap::CommandFactory;
    use clap_complete::Shell;
    let mut cmd = Cli::command();
    let man = dir.join("man/man1");
    std::fs::create_dir_all(&man).with_context(|| format!("creating {}", man.display()))?;
    let source = format!("vscreen-plant {}", env!("CARGO_PKG_VERSION"));
    clap_mangen::Man::new(cmd.clone())
        .source(source)
        .manual("vscreen manual")
        .generate_to(&man)
        .with_context(|| format!("writing the man page into {}", man.display()))?;
    for (shell, file) in [
        (Shell::Bash, "vscreen-plant"),
        (Shell::Zsh, "_vscreen-plant"),
        (Shell::Fish, "vscreen-plant.fish"),
    ] {
        let out = dir.join("completions").join(shell.to_string());
        std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
        let mut text = Vec::new();
        clap_complete::generate(shell, &mut cmd, "vscreen-plant", &mut text);
        std::fs::write(out.join(file), text)
            .with_context(|| format!("writing {}", out.join(file).display()))?;
    }
    Ok(())
}

/// SCHED_FIFO at `prio` and mlockall, so the 1 kHz loop is not preempted by ordinary
/// processes nor stalled by page faults.
fn go_realtime(prio: i32) -> Result<()> {
    let param = libc::sched_param {
        sched_priority: prio,
    };
    // SAFETY: plain syscalls on the calling thread with a valid parameter struct.
    let rc = unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) };
    if rc != 0 {
        bail!(
            "--rt-priority {prio}: sched_setscheduler(SCHED_FIFO) failed: {} (needs root or CAP_SYS_NICE)",
            std::io::Error::last_os_error()
        );
    }
    // SAFETY: as above.
    if unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) } != 0 {
        log::warn!(
            "mlockall failed: {} (continuing unlocked)",
            std::io::Error::last_os_error()
        );
    }
    Ok(())
}

static STOP: AtomicBool = AtomicBool::new(false);

extern "C" fn on_signal(_sig: libc::c_int) {
    // Only an atomic store: async-signal-safe.
    STOP.store(true, Ordering::SeqCst);
}

fn install_signal_handlers() {
    let handler = on_signal as extern "C" fn(libc::c_int) as libc::sighandler_t;
    // SAFETY: installing a handler that only stores to an atomic.
    unsafe {
        libc::signal(libc::SIGTERM, handler);
        libc::signal(libc::SIGINT, handler);
    }
}

/// Minimal stderr logger (the binary's edge; the library only uses the `log` facade).
struct StderrLogger;

impl log::Log for StderrLogger {
    fn enabled(&self, m: &log::Metadata) -> bool {
        m.level() <= log::Level::Info
    }
    fn log(&self, r: &log::Record) {
        if self.enabled(r.metadata()) {
            eprintln!("vscreen-plant: {}: {}", r.level(), r.args());
        }
    }
    fn flush(&self) {}
}

static LOGGER: StderrLogger = StderrLogger;

#[derive(Serialize)]
struct Summary {
    iface: String,
    node: u8,
    seconds: f64,
    axis_state: u8,
    active_errors: u32,
    q_rad: f64,
    qd_rad_s: f64,
    strut_broken: bool,
    plant: PlantStats,
    realtime: RealtimeStats,
    bus_tx_frames: u64,
    bus_rx_frames: u64,
    bus_tx_queue_full: u64,
    bus_rx_dropped: u64,
}

fn build_config(cli: &Cli) -> Result<PlantConfig> {
    let mut cfg = match &cli.config {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("reading plant config {}", path.display()))?;
            PlantConfig::from_toml_str(&text)
                .with_context(|| format!("in plant config {}", path.display()))?
        }
        None => PlantConfig::default(),
    };
    if let Some(n) = cli.node {
        cfg.can.node_id = n;
    }
    if let Some(ms) = cli.encoder_period_ms {
        cfg.can.encoder_msg_rate_ms = ms;
    }
    if let Some(ms) = cli.heartbeat_period_ms {
        cfg.can.heartbeat_msg_rate_ms = ms;
    }
    if let Some(t) = cli.watchdog_s {
        cfg.drive.enable_watchdog = true;
        cfg.drive.watchdog_timeout_s = t;
    }
    if let Some(s) = cli.seed {
        cfg.encoder.seed = s;
    }
    cfg.validate().context(
        "command-line settings (--node, --encoder-period-ms, --heartbeat-period-ms, --watchdog-s)",
    )?;
    Ok(cfg)
}

fn build_faults(cli: &Cli) -> Result<FaultPlan> {
    let mut plan = FaultPlan::none();
    let mut push = |kind: FaultKind, flag: &str| {
        plan.push(Fault { at_s: 0.0, kind })
            .with_context(|| format!("--{flag}"))
    };
    if let Some(p) = cli.drop_rate {
        push(FaultKind::DropRx { probability: p }, "drop-rate")?;
        push(FaultKind::DropTx { probability: p }, "drop-rate")?;
    }
    if let Some(ms) = cli.delay_ms {
        push(FaultKind::DelayTx { delay_s: ms * 1e-3 }, "delay-ms")?;
    }
    if let Some(hz) = cli.garbage_rate {
        push(FaultKind::Garbage { rate_hz: hz }, "garbage-rate")?;
    }
    for spec in &cli.faults {
        let f = Fault::parse(spec).with_context(|| format!("--fault {spec}"))?;
        plan.push(f).with_context(|| format!("--fault {spec}"))?;
    }
    Ok(plan)
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            // `{:#}`: the whole context chain on one line, no backtrace.
            eprintln!("vscreen-plant: error: {e:#}");
            std::process::ExitCode::from(2)
        }
    }
}

fn run(cli: Cli) -> Result<()> {
    if let Some(dir) = &cli.generate_docs {
        return generate_docs(dir);
    }
    let _ = log::set_logger(&LOGGER).map(|()| log::set_max_level(log::LevelFilter::Info));
    if let Some(s) = cli.seconds {
        if !(s.is_finite() && s >= 0.0) {
            bail!("--seconds {s}: expected a finite number of seconds >= 0");
        }
    }
    let cfg = build_config(&cli)?;
    let faults = build_faults(&cli)?;
    let bus = SocketCanBus::open(&cli.iface).with_context(|| {
        format!(
            "opening CAN interface {iface} (does it exist and is it up? for a virtual one: \
             `ip link add dev {iface} type vcan && ip link set up {iface}`)",
            iface = cli.iface
        )
    })?;
    let node = cfg.can.node_id;
    let mut plant = Plant::with_faults(cfg, bus, faults).context("building the plant")?;
    install_signal_handlers();
    if let Some(p) = cli.rt_priority {
        go_realtime(p)?;
    }
    log::info!(
        "node {node} on {} (encoder every {} ms, heartbeat every {} ms){}",
        cli.iface,
        plant.config().can.encoder_msg_rate_ms,
        plant.config().can.heartbeat_msg_rate_ms,
        cli.seconds
            .map(|s| format!(", for {s} s"))
            .unwrap_or_default()
    );
    // Under systemd (vscreen-plant.service, Type=notify): the drive is "powered"
    // once its model is built and the bus open, so a controller ordered after it
    // finds encoder estimates coming (building the model checks a full turn of the
    // mechanism, seconds under emulation). Outside systemd (no NOTIFY_SOCKET) this
    // does nothing; a failure to notify is logged, never fatal for a simulator.
    if let Err(e) = sd_notify::notify(&[sd_notify::NotifyState::Ready]) {
        log::warn!("sd_notify READY: {e}");
    }
    let rt = run_realtime(&mut plant, &MonotonicClock, &STOP, cli.seconds);
    let bus = plant.bus().stats();
    let summary = Summary {
        iface: cli.iface.clone(),
        node,
        seconds: plant.time_s(),
        axis_state: plant.drive().state().into(),
        active_errors: match plant.config().can.protocol {
            vscreen_plant::config::ProtocolVersion::V0_5 => plant.drive().errors().to_bits_v05(),
            vscreen_plant::config::ProtocolVersion::V0_6 => plant.drive().errors().to_bits_v06(),
        },
        q_rad: plant.mechanism().q_rad(),
        qd_rad_s: plant.mechanism().qd_rad_s(),
        strut_broken: plant.mechanism().strut_broken(),
        plant: plant.stats(),
        realtime: rt,
        bus_tx_frames: bus.tx_frames,
        bus_rx_frames: bus.rx_frames,
        bus_tx_queue_full: bus.tx_queue_full,
        bus_rx_dropped: bus.rx_dropped,
    };
    if cli.json {
        println!(
            "{}",
            serde_json::to_string(&summary).context("serializing the summary")?
        );
    } else {
        eprintln!(
            "vscreen-plant: ran {:.3} s: {} ticks, tx {} rx {} frames, {} overruns (worst wake-up {:.0} us late), axis state {}, errors {:#x}",
            summary.seconds,
            summary.plant.ticks,
            summary.plant.tx_frames,
            summary.plant.rx_frames,
            rt.overruns,
            rt.max_late_us,
            summary.axis_state,
            summary.active_errors
        );
    }
    Ok(())
}
