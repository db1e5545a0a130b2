//! Operator commands: `vscreen status`, `start`, `stop`, `fault-reset` and
//! `profile check|apply|show`.
//!
//! `profile check` works on a file alone (no daemon needed); the others talk
//! to the running daemon over its control socket (`--socket PATH`, default
//! `/run/vscreen/control.sock`).

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use anyhow::{bail, Context};
use serde_json::{json, Value};

use super::client::{self, DEFAULT_SOCKET};
use super::profile_file::{parse_profile, InverseDynamics};
use crate::daemon::config::{DaemonConfig, Limits};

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

/// Run an operator command.
pub fn run(cmd: Command) -> anyhow::Result<()> {
    match cmd {
        Command::Status { json, conn } => {
            let reply = ask(&conn, &json!({"cmd": "status"}))?;
            if json {
                println!("{}", serde_json::to_string_pretty(&reply)?);
            } else {
                print!("{}", render_status(&reply));
            }
            Ok(())
        }
        Command::Start { conn } => simple(&conn, "start"),
        Command::Stop { conn } => simple(&conn, "stop"),
        Command::FaultReset { conn } => simple(&conn, "fault-reset"),
        Command::Profile(ProfileCommand::Check { files, config }) => check(&files, &config),
        Command::Profile(ProfileCommand::Apply { file, conn }) => {
            let text = std::fs::read_to_string(&file)
                .with_context(|| format!("reading profile {}", file.display()))?;
            let name = file.display().to_string();
            let reply = ask(
                &conn,
                &json!({"cmd": "profile-apply", "toml": text, "file": name}),
            )?;
            let summary = reply["profile"]["summary"].as_str().unwrap_or("");
            println!("applied {summary}");
            if let Some(m) = reply["message"].as_str() {
                println!("daemon: {m}");
            }
            if let Some(w) = reply["warning"].as_str() {
                eprintln!("warning: {w}");
            }
            Ok(())
        }
        Command::Profile(ProfileCommand::Show { json, conn }) => {
            let reply = ask(&conn, &json!({"cmd": "profile-show"}))?;
            let p = &reply["profile"];
            if json {
                println!("{}", serde_json::to_string_pretty(p)?);
            } else if p.is_null() {
                println!("no active profile");
            } else {
                let who = p["applied_by_uid"]
                    .as_u64()
                    .map_or("restored at start-up".into(), |u| format!("uid {u}"));
                println!(
                    "# active: {} (hash {}, applied by {who})",
                    p["summary"].as_str().unwrap_or("?"),
                    p["hash"].as_str().unwrap_or("?")
                );
                print!("{}", p["toml"].as_str().unwrap_or(""));
            }
            Ok(())
        }
    }
}

fn ask(conn: &Conn, req: &Value) -> anyhow::Result<Value> {
    if !(conn.timeout_s.is_finite() && conn.timeout_s > 0.0 && conn.timeout_s <= 3600.0) {
        bail!(
            "--timeout-s {}: expected a number of seconds in (0, 3600]",
            conn.timeout_s
        );
    }
    let reply = client::request(&conn.socket, req, Duration::from_secs_f64(conn.timeout_s))?;
    if reply["ok"].as_bool() != Some(true) {
        bail!(
            "{}",
            reply["error"]
                .as_str()
                .unwrap_or("the daemon refused without saying why")
        );
    }
    Ok(reply)
}

fn simple(conn: &Conn, cmd: &str) -> anyhow::Result<()> {
    let reply = ask(conn, &json!({"cmd": cmd}))?;
    println!("{}", reply["message"].as_str().unwrap_or("ok"));
    Ok(())
}

/// The limits and model `profile check` validates against: the daemon's
/// configuration if `config` exists, else the built-in defaults.
pub fn check_context(
    config: &Path,
) -> anyhow::Result<(Limits, Arc<dyn InverseDynamics + Send + Sync>, String)> {
    if !config.exists() {
        let model = super::model_adapter::reference_model()?;
        let why = format!(
            "built-in default limits and the reference model ({} not found)",
            config.display()
        );
        return Ok((Limits::default(), model, why));
    }
    let cfg = DaemonConfig::load(config)?;
    let model = super::model_adapter::model_from_config(&cfg)?;
    Ok((
        cfg.limits,
        model,
        format!("the limits and model of {}", config.display()),
    ))
}

fn check(files: &[PathBuf], config: &Path) -> anyhow::Result<()> {
    let (limits, model, source) = check_context(config)?;
    let mut failed = 0;
    for f in files {
        let name = f.display().to_string();
        let text = match std::fs::read_to_string(f) {
            Ok(t) => t,
            Err(e) => {
                eprintln!("{name}: cannot read: {e}");
                failed += 1;
                continue;
            }
        };
        match parse_profile(&name, &text, &limits, model.as_ref()) {
            Ok(c) => println!("{name}: ok: {}", c.summary()),
            Err(e) => {
                eprintln!("{e}");
                failed += 1;
            }
        }
    }
    println!(
        "(checked against {source}: torque {} N*m, speed {} rad/s)",
        limits.torque_nm, limits.speed_rad_s
    );
    if failed > 0 {
        bail!("{failed} of {} profile file(s) refused", files.len());
    }
    Ok(())
}

/// The human form of a status reply: known sections first, in the order an
/// operator reads them, then every field of the loop's status as indented
/// `key: value` lines (so nothing the daemon reports is hidden).
pub fn render_status(reply: &Value) -> String {
    let mut out = String::new();
    let st = &reply["status"];
    match reply["active_profile"].as_object() {
        Some(p) => {
            let who = p
                .get("applied_by_uid")
                .and_then(Value::as_u64)
                .map_or("restored".into(), |u| format!("uid {u}"));
            out.push_str(&format!(
                "profile: {} (by {who})\n",
                p.get("summary").and_then(Value::as_str).unwrap_or("?")
            ));
        }
        None => out.push_str("profile: none active\n"),
    }
    render_value(&mut out, st, 0);
    out
}

fn render_value(out: &mut String, v: &Value, indent: usize) {
    let pad = "  ".repeat(indent);
    match v {
        Value::Object(m) => {
            for (k, val) in m {
                match val {
                    Value::Object(_) => {
                        out.push_str(&format!("{pad}{}:\n", k.replace('_', " ")));
                        render_value(out, val, indent + 1);
                    }
                    Value::Array(a) if a.iter().any(|x| x.is_object()) => {
                        out.push_str(&format!(
                            "{pad}{}:{}\n",
                            k.replace('_', " "),
                            if a.is_empty() { " none" } else { "" }
                        ));
                        for item in a {
                            out.push_str(&format!("{pad}  -\n"));
                            render_value(out, item, indent + 2);
                        }
                    }
                    _ => out.push_str(&format!("{pad}{}: {}\n", k.replace('_', " "), scalar(val))),
                }
            }
        }
        other => out.push_str(&format!("{pad}{}\n", scalar(other))),
    }
}

fn scalar(v: &Value) -> String {
    match v {
        Value::Null => "-".into(),
        Value::String(s) => s.clone(),
        Value::Number(n) => match n.as_f64() {
            Some(x) if n.is_f64() => format!("{}", (x * 1e6).round() / 1e6),
            _ => n.to_string(),
        },
        Value::Array(a) if a.is_empty() => "none".into(),
        Value::Array(a) => a.iter().map(scalar).collect::<Vec<_>>().join(", "),
        other => other.to_string(),
    }
}
