//! Operator commands: `vscreen status`, `start`, `stop`, `fault-reset` and
//! `profile check|apply|show`.
//!
//! `profile check` works on a file alone (no daemon needed); the others talk
//! to the running daemon over its control socket (`--socket PATH`, default
//! `/run/vscreen/control.sock`).

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use crate::protocol::{Command as Req, FaultInfo, Latency, Response, StatusReply};
use anyhow::{bail, Context};

use super::client::{self, DEFAULT_SOCKET};
use super::profile_file::{parse_profile, InverseDynamics};
use crate::config::{DaemonConfig, Limits};
use crate::control::stability::{Judge, SpeedLoop};

/// How the client reaches the daemon.
#[derive(clap::Args, Debug, Clone)]
pub struct Conn {
    /// The daemon's control socket.
    #[arg(long, value_name = "PATH", default_value = DEFAULT_SOCKET)]
    pub socket: PathBuf,
    /// Seconds to wait for the daemon's answer.
    #[arg(long, value_name = "S", default_value_t = 10.0)]
    pub timeout_s: f64,
}

/// Operator subcommands (flattened into `vscreen`'s).
#[derive(clap::Subcommand, Debug)]
pub enum Command {
    /// Print the daemon's state, active profile, crank frequency, predicted
    /// platform motion, faults and loop jitter.
    Status {
        /// Print the raw JSON instead of the human form.
        #[arg(long)]
        json: bool,
        /// How to reach the daemon.
        #[command(flatten)]
        conn: Conn,
    },
    /// Start the screen (Idle -> Arming -> Running) with the active profile.
    Start {
        /// How to reach the daemon.
        #[command(flatten)]
        conn: Conn,
    },
    /// Stop the screen (ramp to rest, then axis idle).
    Stop {
        /// How to reach the daemon.
        #[command(flatten)]
        conn: Conn,
    },
    /// Clear a latched fault (and the drive's errors); the screen stays Idle.
    FaultReset {
        /// How to reach the daemon.
        #[command(flatten)]
        conn: Conn,
    },
    /// Check, apply or show torque profiles.
    #[command(subcommand)]
    Profile(ProfileCommand),
    /// Check daemon configuration files.
    #[command(subcommand)]
    Config(ConfigCommand),
}

/// `vscreen config ...`.
#[derive(clap::Subcommand, Debug)]
pub enum ConfigCommand {
    /// Validate a daemon configuration without starting anything: every
    /// field the daemon's start would refuse is named (exit 1), including
    /// values that make every start fail.
    Check {
        /// The configuration file (TOML).
        file: PathBuf,
    },
}

/// `vscreen profile ...`.
#[derive(clap::Subcommand, Debug)]
pub enum ProfileCommand {
    /// Validate profile files without any daemon (errors name file, line, field).
    Check {
        /// Profile files (TOML).
        #[arg(required = true)]
        files: Vec<PathBuf>,
        /// Daemon configuration whose limits the profile must respect
        /// (the built-in defaults if the file does not exist).
        #[arg(long, value_name = "PATH", default_value = "/etc/vscreen/vscreen.toml")]
        config: PathBuf,
    },
    /// Send a profile to the running daemon, which validates it again and
    /// switches bumplessly; a refused profile leaves the running one untouched.
    Apply {
        /// Profile file (TOML).
        file: PathBuf,
        /// How to reach the daemon.
        #[command(flatten)]
        conn: Conn,
    },
    /// Print the active profile.
    Show {
        /// Print JSON instead of the TOML.
        #[arg(long)]
        json: bool,
        /// How to reach the daemon.
        #[command(flatten)]
        conn: Conn,
    },
}

/// `println!` that returns the write error instead of panicking
/// (`vscreen status >/dev/full`, `| head -1`): the caller adds context and
/// `main` exits 1 with a message, or quietly on a broken pipe.
macro_rules! outln {
    ($($t:tt)*) => {{
        use std::io::Write as _;
        writeln!(std::io::stdout().lock(), $($t)*).context("writing to standard output")?
    }};
}

/// `print!` likewise.
macro_rules! out {
    ($($t:tt)*) => {{
        use std::io::Write as _;
        write!(std::io::stdout().lock(), $($t)*).context("writing to standard output")?
    }};
}

/// Flushes standard output, so a write error is seen here, not lost at exit.
fn flush_stdout() -> anyhow::Result<()> {
    use std::io::Write as _;
    std::io::stdout()
        .lock()
        .flush()
        .context("writing to standard output")
}

/// True if `e` is a write to a closed pipe (`vscreen ... | head -1`): a
/// Unix tool then ends quietly.
pub fn is_broken_pipe(e: &anyhow::Error) -> bool {
    e.chain().any(|c| {
        c.downcast_ref::<std::io::Error>()
            .is_some_and(|io| io.kind() == std::io::ErrorKind::BrokenPipe)
    })
}

/// Run an operator command.
pub fn run(cmd: Command) -> anyhow::Result<()> {
    run_inner(cmd)?;
    flush_stdout()
}

fn run_inner(cmd: Command) -> anyhow::Result<()> {
    match cmd {
        Command::Status { json, conn } => {
            let reply = ask(&conn, &Req::Status {})?;
            let Response::Status(st) = reply else {
                return unexpected("status", &reply);
            };
            if json {
                outln!("{}", serde_json::to_string_pretty(&st)?);
            } else {
                out!("{}", render_status(&st));
            }
            Ok(())
        }
        Command::Start { conn } => simple(&conn, Req::Start {}),
        Command::Stop { conn } => simple(&conn, Req::Stop {}),
        Command::FaultReset { conn } => simple(&conn, Req::FaultReset {}),
        Command::Profile(ProfileCommand::Check { files, config }) => check(&files, &config),
        Command::Config(ConfigCommand::Check { file }) => {
            let cfg = DaemonConfig::load(&file)?;
            // the model the daemon builds from it must build too
            super::model_adapter::model_from_config(&cfg)
                .with_context(|| format!("{}: the mechanism model", file.display()))?;
            outln!(
                "{}: ok: {} on {} (node {}), {} Hz",
                file.display(),
                if cfg.bus.iface == "virtual" {
                    "the in-process bus"
                } else {
                    "CAN"
                },
                cfg.bus.iface,
                cfg.drive.node_id,
                cfg.loop_.rate_hz
            );
            Ok(())
        }
        Command::Profile(ProfileCommand::Apply { file, conn }) => {
            // the one profile size limit, the same in check, apply and the daemon
            let text =
                super::safe_fs::read_text(&file, crate::protocol::MAX_PROFILE_BYTES as u64, None)
                    .context("reading the profile")?;
            let name = file.display().to_string();
            let reply = ask(
                &conn,
                &Req::ProfileApply {
                    toml: text,
                    file: Some(name),
                },
            )?;
            let Response::Applied {
                message,
                profile,
                warning,
                ..
            } = reply
            else {
                return unexpected("profile-apply", &reply);
            };
            outln!("applied {}", profile.summary);
            outln!("daemon: {message}");
            if let Some(w) = warning {
                eprintln!("warning: {w}");
            }
            Ok(())
        }
        Command::Profile(ProfileCommand::Show { json, conn }) => {
            let reply = ask(&conn, &Req::ProfileShow {})?;
            let Response::Profile { profile } = reply else {
                return unexpected("profile-show", &reply);
            };
            if json {
                outln!("{}", serde_json::to_string_pretty(&profile)?);
            } else if let Some(p) = profile {
                let who = p
                    .applied_by_uid
                    .map_or("restored at start-up".into(), |u| format!("uid {u}"));
                outln!(
                    "# active: {} (hash {}, applied by {who})",
                    p.summary,
                    p.hash
                );
                out!("{}", p.toml.as_deref().unwrap_or(""));
            } else {
                outln!("no active profile");
            }
            Ok(())
        }
    }
}

/// The whole context chain of `e` on one line (which file, field or
/// interface, then why), each cause once: a library error that shows its
/// source in its own text (`"read x: Is a directory (os error 21)"`) is not
/// followed by that source again.
pub fn error_chain(e: &anyhow::Error) -> String {
    let mut out = String::new();
    for cause in e.chain() {
        let text = cause.to_string();
        if out.contains(text.as_str()) {
            continue;
        }
        if !out.is_empty() {
            out.push_str(": ");
        }
        out.push_str(&text);
    }
    out
}

fn unexpected(what: &str, reply: &Response) -> anyhow::Result<()> {
    bail!("the daemon answered {what} with an unexpected reply: {reply:?}")
}

fn ask(conn: &Conn, req: &Req) -> anyhow::Result<Response> {
    if !(conn.timeout_s.is_finite() && conn.timeout_s > 0.0 && conn.timeout_s <= 3600.0) {
        bail!(
            "--timeout-s {}: expected a number of seconds in (0, 3600]",
            conn.timeout_s
        );
    }
    let reply = client::request(&conn.socket, req, Duration::from_secs_f64(conn.timeout_s))?;
    if let Response::Refused { message, .. } = reply {
        bail!("{message}");
    }
    Ok(reply)
}

fn simple(conn: &Conn, req: Req) -> anyhow::Result<()> {
    let reply = ask(conn, &req)?;
    let Response::Done { message } = reply else {
        return unexpected(req.name(), &reply);
    };
    outln!("{message}");
    Ok(())
}

/// What `profile check` validates against: the daemon's limits, model and speed loop.
pub struct CheckContext {
    /// The daemon's limits.
    pub limits: Limits,
    /// The mechanism model (speed-hold targets).
    pub model: Arc<dyn InverseDynamics + Send + Sync>,
    /// The speed loop (the PI gains' stability).
    pub judge: Judge,
    /// Where they came from, in words.
    pub source: String,
}

/// The context `profile check` validates against: the daemon's configuration if
/// `config` exists, else the built-in defaults (an empty configuration's).
pub fn check_context(config: &Path) -> anyhow::Result<CheckContext> {
    if !config.exists() {
        let model = super::model_adapter::reference_model()?;
        let source = format!(
            "built-in default limits, the reference model and a 1 kHz loop ({} not found)",
            config.display()
        );
        return Ok(CheckContext {
            limits: Limits::default(),
            model,
            judge: Judge::new(&SpeedLoop::reference()),
            source,
        });
    }
    let cfg = DaemonConfig::load(config)?;
    let model = super::model_adapter::model_from_config(&cfg)?;
    let speed_loop = cfg
        .speed_loop()
        .with_context(|| format!("{}: the speed loop", config.display()))?;
    Ok(CheckContext {
        limits: cfg.limits,
        model,
        judge: Judge::new(&speed_loop),
        source: format!("the limits, model and loop of {}", config.display()),
    })
}

fn check(files: &[PathBuf], config: &Path) -> anyhow::Result<()> {
    let ctx = check_context(config)?;
    outln!(
        "checking against {}: torque {} N*m, speed {} rad/s; speed-loop gains judged on {}",
        ctx.source,
        ctx.limits.torque_nm,
        ctx.limits.speed_rad_s,
        ctx.judge.speed_loop().describe()
    );
    let mut failed = 0;
    for f in files {
        let name = f.display().to_string();
        let text =
            match super::safe_fs::read_text(f, crate::protocol::MAX_PROFILE_BYTES as u64, None) {
                Ok(t) => t,
                Err(e) => {
                    eprintln!("{e}");
                    failed += 1;
                    continue;
                }
            };
        match parse_profile(&name, &text, &ctx.limits, ctx.model.as_ref(), &ctx.judge) {
            Ok(c) => outln!("{name}: ok: {}", c.summary()),
            Err(e) => {
                eprintln!("{e}");
                failed += 1;
            }
        }
    }
    if failed > 0 {
        bail!("{failed} of {} profile file(s) refused", files.len());
    }
    Ok(())
}

fn fmt_opt(x: Option<f64>, scale: f64, digits: usize, unit: &str) -> String {
    x.map_or_else(
        || "-".into(),
        |x| format!("{:.*} {unit}", digits, x * scale),
    )
}

fn us(ns: u64) -> String {
    format!("{:.1} us", ns as f64 * 1e-3)
}

fn fault_text(f: &FaultInfo) -> String {
    match f.axis_error {
        Some(bits) => format!(
            "{} 0x{bits:x} ({})",
            f.name,
            if f.axis_error_names.is_empty() {
                "no bits".to_string()
            } else {
                f.axis_error_names.join(" | ")
            }
        ),
        None => f.name.clone(),
    }
}

/// The human form of a status reply: the state, the active profile, the
/// crank, the platform's predicted motion, faults, the loop's timing and the
/// bus counters, one topic per line.
pub fn render_status(reply: &StatusReply) -> String {
    let mut out = String::new();
    let st = &reply.status;
    let fault = st.fault.as_ref().map_or("none".into(), fault_text);
    out.push_str(&format!(
        "state:     {} (latched fault: {fault})\n",
        st.state
    ));
    match &reply.active_profile {
        Some(p) => {
            let who = p
                .applied_by_uid
                .map_or("restored at start".into(), |u| format!("uid {u}"));
            out.push_str(&format!("profile:   {} (applied by {who})\n", p.summary));
        }
        None => out.push_str("profile:   none active\n"),
    }
    let target = st.speed_ref_rad_s.map_or(String::new(), |w| {
        format!(", target {:.3} Hz", w / std::f64::consts::TAU)
    });
    let deg = 180.0 / std::f64::consts::PI;
    out.push_str(&format!(
        "crank:     {}{target}, {}, angle {}, torque {}\n",
        fmt_opt(Some(st.crank_hz), 1.0, 3, "Hz"),
        fmt_opt(Some(st.crank_speed_rad_s), 1.0, 2, "rad/s"),
        fmt_opt(Some(st.crank_q_rad), deg, 1, "deg"),
        fmt_opt(Some(st.torque_nm), 1.0, 4, "N*m"),
    ));
    let pf = &st.platform;
    out.push_str(&format!(
        "platform:  z {} ({}, {}), alpha {}, beta {}, acceleration {} (peak over the last turn {})\n",
        fmt_opt(Some(pf.z_m), 1e3, 2, "mm"),
        fmt_opt(Some(pf.z_m_s), 1e3, 1, "mm/s"),
        fmt_opt(Some(pf.z_m_s2), 1.0, 2, "m/s^2"),
        fmt_opt(Some(pf.alpha_rad), deg, 2, "deg"),
        fmt_opt(Some(pf.beta_rad), deg, 2, "deg"),
        fmt_opt(Some(pf.acc_g), 1.0, 3, "g"),
        fmt_opt(Some(st.peak_acc_g), 1.0, 3, "g"),
    ));
    out.push_str(&format!(
        "model:     residual {} (measured - predicted crank speed)\n",
        fmt_opt(Some(st.residual_rad_s), 1.0, 3, "rad/s")
    ));
    if st.fault_history.is_empty() {
        out.push_str("faults:    none recorded\n");
    } else {
        let items: Vec<String> = st
            .fault_history
            .iter()
            .map(|r| format!("{} at {:.3} s", fault_text(&r.fault), r.t_ns as f64 * 1e-9))
            .collect();
        out.push_str(&format!("faults:    {}\n", items.join("; ")));
    }
    let (j, e): (&Latency, &Latency) = (&st.jitter, &st.exec);
    out.push_str(&format!(
        "loop:      {} ticks, {} overruns; jitter p50 {} p99 {} p99.9 {} max {}; tick work p99 {} max {}\n",
        st.ticks, st.overruns,
        us(j.p50_ns), us(j.p99_ns), us(j.p999_ns), us(j.max_ns),
        us(e.p99_ns), us(e.max_ns),
    ));
    let f = &st.frames;
    out.push_str(&format!(
        "bus:       tx {} rx {} (unknown {}, malformed {}, wrong node {}), tx queue full {}, tx errors {}, bus events {}\n",
        f.tx, f.rx, f.rx_unknown, f.rx_malformed, f.rx_wrong_node, f.tx_queue_full, f.tx_errors, f.bus_events,
    ));
    if let Some(state) = st.drive_axis_state {
        let names = if st.drive_axis_error_names.is_empty() {
            String::new()
        } else {
            format!(" ({})", st.drive_axis_error_names.join(" | "))
        };
        out.push_str(&format!(
            "drive:     axis state {state}, axis error 0x{:x}{names}\n",
            st.drive_axis_error
        ));
    }
    out.push_str(&format!(
        "socket:    {} client(s) connected; log events dropped {}\n",
        reply.clients, st.log_events_dropped
    ));
    out.push_str(&format!(
        "tolerance: encoder silence {:.1} ms before a fault\n",
        reply.encoder_silent_s * 1e3
    ));
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::can::cansimple::ProtocolVersion;
    use crate::control::fault::FaultCode;
    use crate::daemon::status::{Name, StatusSnapshot};
    use crate::protocol::{LoopStatus, ProfileInfo};

    fn reply_with(snap: &StatusSnapshot) -> StatusReply {
        StatusReply {
            status: LoopStatus::from_snapshot(snap, ProtocolVersion::V0_6),
            active_profile: Some(ProfileInfo {
                name: "speed-hold-4hz".into(),
                hash: "0".repeat(16),
                applied_by_uid: Some(1000),
                applied_at_unix_s: 0,
                summary: "\"speed-hold-4hz\": speed-hold 4 Hz".into(),
                toml: None,
            }),
            clients: 1,
            encoder_silent_s: 0.025,
        }
    }

    #[test]
    fn status_renders_the_loops_real_snapshot() {
        let mut snap = StatusSnapshot {
            crank_hz: 4.0,
            crank_speed_rad_s: std::f64::consts::TAU * 4.0,
            speed_ref_rad_s: Some(std::f64::consts::TAU * 4.0),
            torque_nm: 0.1234,
            peak_acc_g: 2.5,
            ticks: 1234,
            profile_name: Name::new("speed-hold-4hz"),
            ..StatusSnapshot::default()
        };
        snap.platform.z_m = 0.0123;
        snap.jitter.p99_ns = 35_000;
        let text = render_status(&reply_with(&snap));
        for want in [
            "state:     idle (latched fault: none)",
            "profile:   \"speed-hold-4hz\": speed-hold 4 Hz (applied by uid 1000)",
            "crank:     4.000 Hz, target 4.000 Hz, 25.13 rad/s",
            "torque 0.1234 N*m",
            "platform:  z 12.30 mm",
            "peak over the last turn 2.500 g",
            "faults:    none recorded",
            "loop:      1234 ticks, 0 overruns; jitter p50 0.0 us p99 35.0 us",
            "bus:       tx 0 rx 0",
            "socket:    1 client(s)",
            "tolerance: encoder silence 25.0 ms before a fault",
        ] {
            assert!(text.contains(want), "missing {want:?} in:\n{text}");
        }
    }

    /// Issue 10 item 13: "Is a directory (os error 21): Is a directory (os
    /// error 21)".
    #[test]
    fn error_chains_show_each_cause_once() {
        let io = std::io::Error::from_raw_os_error(21);
        let e = anyhow::Error::new(crate::operator::client::ClientError::Io {
            path: "/x".into(),
            source: io,
        })
        .context("asking the daemon");
        let text = error_chain(&e);
        assert_eq!(text.matches("os error 21").count(), 1, "{text}");
        assert!(
            text.starts_with("asking the daemon: talking to the daemon at /x"),
            "{text}"
        );
    }

    /// Issue 10 item 13: a latched axis error was shown as
    /// `{"axis_error":16777216}`; its bits are named now.
    #[test]
    fn axis_errors_are_shown_with_their_bit_names() {
        let mut snap = StatusSnapshot {
            fault: Some(FaultCode::AxisError(0x100_0000)),
            drive_axis_state: 8,
            drive_axis_error: 0x100_0000,
            ..StatusSnapshot::default()
        };
        snap.fault_history
            .push(FaultCode::AxisError(0x100_0000), 2_500_000_000);
        let text = render_status(&reply_with(&snap));
        for want in [
            "latched fault: axis_error 0x1000000 (WATCHDOG_TIMER_EXPIRED)",
            "faults:    axis_error 0x1000000 (WATCHDOG_TIMER_EXPIRED) at 2.500 s",
            "drive:     axis state 8, axis error 0x1000000 (WATCHDOG_TIMER_EXPIRED)",
        ] {
            assert!(text.contains(want), "missing {want:?} in:\n{text}");
        }
        assert!(!text.contains("16777216"), "{text}");
    }
}
