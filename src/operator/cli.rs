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
use crate::config::{DaemonConfig, Limits};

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
    println!(
        "checking against {source}: torque {} N*m, speed {} rad/s",
        limits.torque_nm, limits.speed_rad_s
    );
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
    if failed > 0 {
        bail!("{failed} of {} profile file(s) refused", files.len());
    }
    Ok(())
}

/// Fields of the loop's status that [`render_status`] lays out itself; any
/// other field is listed after them, so nothing the daemon reports is hidden.
const KNOWN_STATUS_FIELDS: [&str; 24] = [
    "t_ns",
    "state",
    "fault",
    "fault_history",
    "profile_name",
    "profile_hash",
    "crank_q_rad",
    "crank_speed_rad_s",
    "crank_hz",
    "speed_ref_rad_s",
    "torque_nm",
    "platform",
    "peak_acc_g",
    "residual_rad_s",
    "limits",
    "ticks",
    "overruns",
    "jitter",
    "exec",
    "frames",
    "drive_axis_state",
    "drive_axis_error",
    "log_events_dropped",
    "clients",
];

fn num(v: &Value, key: &str) -> Option<f64> {
    v.get(key).and_then(Value::as_f64)
}

fn fmt_opt(x: Option<f64>, scale: f64, digits: usize, unit: &str) -> String {
    x.map_or_else(
        || "-".into(),
        |x| format!("{:.*} {unit}", digits, x * scale),
    )
}

fn us(p: &Value, key: &str) -> String {
    fmt_opt(num(p, key), 1e-3, 1, "us")
}

/// The human form of a status reply: the state, the active profile, the
/// crank, the platform's predicted motion, faults, the loop's timing and the
/// bus counters, one topic per line.
pub fn render_status(reply: &Value) -> String {
    let mut out = String::new();
    let st = &reply["status"];
    let state = st["state"].as_str().unwrap_or("unknown");
    let fault = match &st["fault"] {
        Value::Null => "none".to_string(),
        f => scalar(f),
    };
    out.push_str(&format!("state:     {state} (latched fault: {fault})\n"));
    match reply["active_profile"].as_object() {
        Some(p) => {
            let who = p
                .get("applied_by_uid")
                .and_then(Value::as_u64)
                .map_or("restored at start".into(), |u| format!("uid {u}"));
            out.push_str(&format!(
                "profile:   {} (applied by {who})\n",
                p.get("summary").and_then(Value::as_str).unwrap_or("?")
            ));
        }
        None => out.push_str("profile:   none active\n"),
    }
    if st.is_object() {
        let target = num(st, "speed_ref_rad_s").map_or(String::new(), |w| {
            format!(", target {:.3} Hz", w / std::f64::consts::TAU)
        });
        out.push_str(&format!(
            "crank:     {}{target}, {}, angle {}, torque {}\n",
            fmt_opt(num(st, "crank_hz"), 1.0, 3, "Hz"),
            fmt_opt(num(st, "crank_speed_rad_s"), 1.0, 2, "rad/s"),
            fmt_opt(
                num(st, "crank_q_rad"),
                180.0 / std::f64::consts::PI,
                1,
                "deg"
            ),
            fmt_opt(num(st, "torque_nm"), 1.0, 4, "N*m"),
        ));
        let pf = &st["platform"];
        let deg = 180.0 / std::f64::consts::PI;
        out.push_str(&format!(
            "platform:  z {} ({}, {}), alpha {}, beta {}, acceleration {} (peak over the last turn {})\n",
            fmt_opt(num(pf, "z_m"), 1e3, 2, "mm"),
            fmt_opt(num(pf, "z_m_s"), 1e3, 1, "mm/s"),
            fmt_opt(num(pf, "z_m_s2"), 1.0, 2, "m/s^2"),
            fmt_opt(num(pf, "alpha_rad"), deg, 2, "deg"),
            fmt_opt(num(pf, "beta_rad"), deg, 2, "deg"),
            fmt_opt(num(pf, "acc_g"), 1.0, 3, "g"),
            fmt_opt(num(st, "peak_acc_g"), 1.0, 3, "g"),
        ));
        out.push_str(&format!(
            "model:     residual {} (measured - predicted crank speed)\n",
            fmt_opt(num(st, "residual_rad_s"), 1.0, 3, "rad/s")
        ));
        match st["fault_history"].as_array() {
            Some(h) if !h.is_empty() => {
                let items: Vec<String> = h
                    .iter()
                    .map(|r| {
                        let t = num(r, "t_ns").map_or("?".into(), |t| format!("{:.3}", t * 1e-9));
                        format!("{} at {t} s", scalar(&r["fault"]))
                    })
                    .collect();
                out.push_str(&format!("faults:    {}\n", items.join("; ")));
            }
            _ => out.push_str("faults:    none recorded\n"),
        }
        let (j, e) = (&st["jitter"], &st["exec"]);
        out.push_str(&format!(
            "loop:      {} ticks, {} overruns; jitter p50 {} p99 {} p99.9 {} max {}; tick work p99 {} max {}\n",
            scalar(&st["ticks"]), scalar(&st["overruns"]),
            us(j, "p50_ns"), us(j, "p99_ns"), us(j, "p999_ns"), us(j, "max_ns"),
            us(e, "p99_ns"), us(e, "max_ns"),
        ));
        let f = &st["frames"];
        if f.is_object() {
            out.push_str(&format!(
                "bus:       tx {} rx {} (unknown {}, malformed {}, wrong node {}), tx queue full {}, tx errors {}, bus events {}\n",
                scalar(&f["tx"]), scalar(&f["rx"]), scalar(&f["rx_unknown"]), scalar(&f["rx_malformed"]),
                scalar(&f["rx_wrong_node"]), scalar(&f["tx_queue_full"]), scalar(&f["tx_errors"]), scalar(&f["bus_events"]),
            ));
        }
        if !st["drive_axis_state"].is_null() {
            let err = st["drive_axis_error"]
                .as_u64()
                .map_or("-".into(), |e| format!("0x{e:x}"));
            out.push_str(&format!(
                "drive:     axis state {}, axis error {err}\n",
                scalar(&st["drive_axis_state"])
            ));
        }
        // whatever else the daemon reports
        if let Some(m) = st.as_object() {
            let rest: serde_json::Map<String, Value> = m
                .iter()
                .filter(|(k, _)| !KNOWN_STATUS_FIELDS.contains(&k.as_str()))
                .map(|(k, v)| (k.clone(), v.clone()))
                .collect();
            if !rest.is_empty() {
                out.push_str("other:\n");
                render_value(&mut out, &Value::Object(rest), 1);
            }
        }
    }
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::daemon::status::{Name, StatusSnapshot};

    fn reply_with(snap: &StatusSnapshot) -> Value {
        json!({
            "ok": true,
            "status": serde_json::to_value(snap).unwrap(),
            "active_profile": {"summary": "\"speed-hold-4hz\": speed-hold 4 Hz", "applied_by_uid": 1000},
        })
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
        ] {
            assert!(text.contains(want), "missing {want:?} in:\n{text}");
        }
    }

    #[test]
    fn every_laid_out_field_exists_in_the_snapshot() {
        // a renamed snapshot field would silently vanish from the human form
        let v = serde_json::to_value(StatusSnapshot::default()).unwrap();
        for k in KNOWN_STATUS_FIELDS.iter().filter(|k| **k != "clients") {
            assert!(v.get(*k).is_some(), "status snapshot has no field {k}");
        }
    }

    #[test]
    fn unknown_fields_are_still_shown() {
        let reply = json!({"ok": true, "status": {"state": "running", "new_thing": {"x_m": 1.5}}, "active_profile": null});
        let text = render_status(&reply);
        assert!(text.contains("profile:   none active"), "{text}");
        assert!(
            text.contains("other:") && text.contains("new thing:") && text.contains("x m: 1.5"),
            "{text}"
        );
    }
}
