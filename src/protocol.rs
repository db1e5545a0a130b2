//! # The control socket's protocol, typed
//!
//! Every client of the running daemon (the `vscreen` CLI, the operators' web
//! page, a monitoring script) speaks this protocol over the daemon's Unix
//! stream socket (`/run/vscreen/control.sock`): one JSON object per line each
//! way, one reply per request, in order. This module is the protocol's only
//! definition: the server decodes [`Request`]s and encodes [`Reply`]s with it,
//! and clients do the reverse. It does no I/O.
//!
//! ## On the wire
//!
//! ```text
//! -> {"version":2,"request":{"cmd":"status"}}
//! <- {"version":2,"reply":{"kind":"status","status":{..},"active_profile":null,"clients":1}}
//! -> {"version":2,"request":{"cmd":"profile-apply","toml":"..","file":"a.toml"}}
//! <- {"version":2,"reply":{"kind":"refused","reason":"profile-refused","message":".."}}
//! ```
//!
//! | request (`cmd`) | needs | reply (`kind`) |
//! | --- | --- | --- |
//! | `status` | read | `status` ([`StatusReply`]) |
//! | `profile-show` | read | `profile` (the active profile with its TOML, or `null`) |
//! | `start`, `stop`, `fault-reset` | change | `done` (the loop's message) |
//! | `profile-apply` (`toml`, optional `file`) | change | `applied` |
//! | any, refused | | `refused` (a [`Refusal`] reason and a message) |
//!
//! "read" is root, the daemon's user, the status group and the operator group;
//! "change" is root and the operator group (see [`crate::operator::auth`]).
//!
//! ## Strictness
//!
//! Requests and replies are tagged enums (`cmd`, `kind`); unknown fields,
//! unknown commands and duplicate keys (`{"cmd":"status","cmd":"start"}`) are
//! refused, never guessed at. Every message carries [`PROTOCOL_VERSION`]: when
//! the shapes here change, the version goes up, and a client and a daemon of
//! different versions say so ([`ProtocolError::VersionMismatch`]) instead of
//! misreading each other. A request in the format before versions existed
//! (`{"cmd":"status"}`) is recognised and named as such.
//!
//! A line is at most [`MAX_LINE_BYTES`] bytes, in both directions; that one
//! limit also bounds a profile's TOML text (which must fit in a request).

use serde::{Deserialize, Serialize};

use crate::can::cansimple::{AxisError, ProtocolVersion};
use crate::control::fault::FaultCode;
use crate::daemon::status::StatusSnapshot;

/// The protocol's version. Raise it whenever a type in this module changes
/// shape (a field added, renamed or removed, a variant added).
pub const PROTOCOL_VERSION: u32 = 2;

/// Longest line accepted on the socket, either way, bytes (64 KiB; a
/// 256-point table profile is about 4 KiB). A profile file's text must fit in
/// a request line with its JSON escaping, see [`MAX_PROFILE_BYTES`].
pub const MAX_LINE_BYTES: usize = 64 * 1024;

/// Longest profile file accepted anywhere (`profile check`, `profile apply`,
/// the daemon's state and default profile files), bytes. Half the line
/// limit: JSON escaping at most doubles a text of newlines and quotes plus
/// the envelope's few dozen bytes (control characters, which escape to six
/// bytes, are refused in profiles anyway).
pub const MAX_PROFILE_BYTES: usize = MAX_LINE_BYTES / 2 - 256;

/// One request: the envelope with the protocol version.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Request {
    /// The client's [`PROTOCOL_VERSION`].
    pub version: u32,
    /// What the client asks.
    pub request: Command,
    /// The person a front end acts for (the operators' web page sends its
    /// logged-in user's name). Recorded in the change record beside the peer's
    /// uid; it grants nothing: authorization is the connecting process's.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub on_behalf_of: Option<String>,
}

/// Longest `on_behalf_of` name, bytes.
pub const MAX_ACTOR_BYTES: usize = 64;

/// What a client asks the daemon.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "cmd", rename_all = "kebab-case", deny_unknown_fields)]
pub enum Command {
    /// The loop's status, the active profile and the connection count (read).
    Status {},
    /// The active profile with its TOML text (read).
    ProfileShow {},
    /// Start the screen with the active profile: Idle -> Arming -> Running (change).
    Start {},
    /// Stop the screen: ramp to rest, then axis idle (change).
    Stop {},
    /// Clear a latched fault and the drive's errors; the screen stays Idle (change).
    FaultReset {},
    /// Validate a profile and switch to it bumplessly (change). A refused
    /// profile leaves the running one untouched.
    ProfileApply {
        /// The profile file's text (TOML), at most [`MAX_PROFILE_BYTES`].
        toml: String,
        /// The file's name, used only to label error messages.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        file: Option<String>,
    },
}

impl Command {
    /// The command as spelled on the wire (`"profile-apply"`).
    pub fn name(&self) -> &'static str {
        match self {
            Command::Status {} => "status",
            Command::ProfileShow {} => "profile-show",
            Command::Start {} => "start",
            Command::Stop {} => "stop",
            Command::FaultReset {} => "fault-reset",
            Command::ProfileApply { .. } => "profile-apply",
        }
    }

    /// True if the command changes the daemon's state (needs the operator
    /// group); false if it only reads.
    pub fn changes_state(&self) -> bool {
        !matches!(self, Command::Status {} | Command::ProfileShow {})
    }
}

/// One reply: the envelope with the protocol version.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Reply {
    /// The daemon's [`PROTOCOL_VERSION`].
    pub version: u32,
    /// The answer.
    pub reply: Response,
}

/// The daemon's answer to one request.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case", deny_unknown_fields)]
pub enum Response {
    /// The answer to `status`.
    Status(Box<StatusReply>),
    /// The answer to `profile-show`.
    Profile {
        /// The active profile with its `toml`, or `None` if there is none.
        profile: Option<ProfileInfo>,
    },
    /// `start`, `stop` or `fault-reset` was done.
    Done {
        /// The loop's message ("starting: arming the drive").
        message: String,
    },
    /// A profile was applied.
    Applied {
        /// The loop's message.
        message: String,
        /// The profile now active (without its TOML).
        profile: ProfileInfo,
        /// Saved for the next restart.
        persisted: bool,
        /// Why it was not saved, if it was not.
        warning: Option<String>,
    },
    /// The request was refused; nothing changed.
    Refused {
        /// Why, as a machine-readable reason.
        reason: Refusal,
        /// Why, for a person: names the field, the limit or the group.
        message: String,
    },
}

impl Response {
    /// A refusal.
    pub fn refused(reason: Refusal, message: impl Into<String>) -> Response {
        Response::Refused {
            reason,
            message: message.into(),
        }
    }
}

/// Why a request was refused.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
#[non_exhaustive]
pub enum Refusal {
    /// Not JSON, not UTF-8, an unknown command or field, a duplicate key.
    BadRequest,
    /// The client speaks another protocol version.
    VersionMismatch,
    /// The peer may not do this (not in the needed group).
    NotAuthorized,
    /// The daemon serves no more connections now (for this user or at all).
    TooManyClients,
    /// A line over [`MAX_LINE_BYTES`].
    LineTooLong,
    /// No complete request line within the deadline.
    Timeout,
    /// The profile did not validate (the message names file, line and field).
    ProfileRefused,
    /// The control loop refused the command (e.g. start without a profile).
    LoopRefused,
    /// The control loop did not answer in time or has stopped.
    LoopUnavailable,
}

/// A profile the daemon runs, as the loop acknowledged it.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProfileInfo {
    /// The profile's name.
    pub name: String,
    /// Its content hash (FNV-1a 64 of the file's bytes), 16 hex digits.
    pub hash: String,
    /// Who applied it; `None`: restored or loaded at start-up.
    pub applied_by_uid: Option<u32>,
    /// When, s since the Unix epoch.
    pub applied_at_unix_s: u64,
    /// One line for a person ("\"speed-5hz\": speed-hold 5 Hz ...").
    pub summary: String,
    /// The file's text (only in `profile-show`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub toml: Option<String>,
}

/// The answer to `status`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StatusReply {
    /// The loop's status.
    pub status: LoopStatus,
    /// The active profile (without its TOML).
    pub active_profile: Option<ProfileInfo>,
    /// Connections the socket serves now.
    pub clients: u32,
    /// How long the loop tolerates silence from the encoder before it
    /// latches `encoder_silent`, s (longer on the in-process bus, whose
    /// simulated drive shares the host with everything else).
    pub encoder_silent_s: f64,
}

/// A fault as reported on the socket.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FaultInfo {
    /// Its stable name (`"axis_error"`, `"encoder_silent"`, ..).
    pub name: String,
    /// Its stable numeric code (as in the CAN telemetry).
    pub code: u8,
    /// For `axis_error`: the drive's error bits.
    pub axis_error: Option<u32>,
    /// For `axis_error`: the names of those bits for the configured firmware
    /// (`"UNKNOWN"` for a bit the firmware's table does not have).
    #[serde(default)]
    pub axis_error_names: Vec<String>,
}

/// One entry of the fault history.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FaultEntry {
    /// The fault.
    pub fault: FaultInfo,
    /// When it latched, loop clock ns.
    pub t_ns: u64,
}

/// The platform's motion as the model predicts it.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Platform {
    /// Platform centre of mass height, m.
    pub z_m: f64,
    /// Its rate, m/s.
    pub z_m_s: f64,
    /// Its acceleration, m/s^2.
    pub z_m_s2: f64,
    /// Rotation about x, rad.
    pub alpha_rad: f64,
    /// Its rate, rad/s.
    pub alpha_rad_s: f64,
    /// Its acceleration, rad/s^2.
    pub alpha_rad_s2: f64,
    /// Rotation about the hinge R5, rad.
    pub beta_rad: f64,
    /// Its rate, rad/s.
    pub beta_rad_s: f64,
    /// Its acceleration, rad/s^2.
    pub beta_rad_s2: f64,
    /// Magnitude of the platform centre's acceleration, g.
    pub acc_g: f64,
}

/// A latency distribution, ns.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Latency {
    /// Samples.
    pub count: u64,
    /// Median, ns.
    pub p50_ns: u64,
    /// 99th percentile, ns.
    pub p99_ns: u64,
    /// 99.9th percentile, ns.
    pub p999_ns: u64,
    /// Largest, ns.
    pub max_ns: u64,
    /// Mean, ns.
    pub mean_ns: u64,
    /// Sum of all samples, ns.
    pub sum_ns: u64,
    /// Samples at or below each bound of [`LATENCY_LE_BOUNDS_NS`], cumulative
    /// (a Prometheus histogram's buckets; the last bound is +Inf).
    pub le_counts: [u64; LATENCY_LE_BOUNDS_NS.len()],
}

/// Upper bounds of [`Latency::le_counts`], ns (the last, `u64::MAX`, is +Inf).
pub const LATENCY_LE_BOUNDS_NS: [u64; 14] = crate::control::histogram::LE_BOUNDS_NS;

/// The loop's bus counters.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Frames {
    /// Frames sent.
    pub tx: u64,
    /// Frames received.
    pub rx: u64,
    /// Encoder estimates received from our node.
    pub rx_encoder: u64,
    /// Heartbeats received from our node.
    pub rx_heartbeat: u64,
    /// Frames on unknown identifiers.
    pub rx_unknown: u64,
    /// CANSimple frames that did not decode.
    pub rx_malformed: u64,
    /// Valid frames from or for another node.
    pub rx_wrong_node: u64,
    /// Other valid frames of our node.
    pub rx_other: u64,
    /// Sends refused for back-pressure.
    pub tx_queue_full: u64,
    /// Sends that failed otherwise.
    pub tx_errors: u64,
    /// Bus error events seen.
    pub bus_events: u64,
}

/// The loop's status at one instant (SI units; see
/// [`crate::daemon::status::StatusSnapshot`], which this mirrors).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LoopStatus {
    /// Loop clock time, ns.
    pub t_ns: u64,
    /// Safety state: `idle`, `arming`, `running`, `stopping`, `fault`.
    pub state: String,
    /// The latched fault.
    pub fault: Option<FaultInfo>,
    /// The last few faults, oldest first.
    pub fault_history: Vec<FaultEntry>,
    /// Active profile's name in the loop (empty: none).
    pub profile_name: String,
    /// Active profile's content hash, 16 hex digits.
    pub profile_hash: String,
    /// Crank angle, rad in [0, 2 pi).
    pub crank_q_rad: f64,
    /// Crank speed, rad/s.
    pub crank_speed_rad_s: f64,
    /// Crank (= screen) frequency over the last turn, Hz.
    pub crank_hz: f64,
    /// Speed reference, rad/s (`None` outside speed modes).
    pub speed_ref_rad_s: Option<f64>,
    /// Torque commanded at R1, N*m.
    pub torque_nm: f64,
    /// Predicted platform motion.
    pub platform: Platform,
    /// Peak predicted platform acceleration over the last turn, g.
    pub peak_acc_g: f64,
    /// Measured minus predicted crank speed, rad/s.
    pub residual_rad_s: f64,
    /// Limit flags of the last tick (bits, see `control::fault::LimitFlags`).
    pub limits: u8,
    /// Ticks run.
    pub ticks: u64,
    /// Deadlines missed.
    pub overruns: u64,
    /// Period jitter (wake-up lateness).
    pub jitter: Latency,
    /// Tick execution time.
    pub exec: Latency,
    /// Bus counters.
    pub frames: Frames,
    /// The drive's last axis state (CANSimple number; `None`: none reported yet).
    pub drive_axis_state: Option<u8>,
    /// The drive's last axis error bits.
    pub drive_axis_error: u32,
    /// Names of those bits for the configured firmware.
    #[serde(default)]
    pub drive_axis_error_names: Vec<String>,
    /// Log events dropped because the logger's queue was full.
    pub log_events_dropped: u64,
}

impl FaultInfo {
    /// The wire form of a latched fault; `firmware` names the axis error bits.
    pub fn from_code(f: FaultCode, firmware: ProtocolVersion) -> FaultInfo {
        let bits = match f {
            FaultCode::AxisError(b) => Some(b),
            _ => None,
        };
        FaultInfo {
            name: f.name().to_string(),
            code: f.code(),
            axis_error: bits,
            axis_error_names: bits.map_or_else(Vec::new, |b| bit_names(b, firmware)),
        }
    }
}

fn bit_names(bits: u32, firmware: ProtocolVersion) -> Vec<String> {
    AxisError(bits)
        .names(firmware)
        .map(str::to_string)
        .collect()
}

impl LoopStatus {
    /// The wire form of the loop's snapshot; `firmware` names the drive's
    /// axis error bits (the tables differ between ODrive 0.5 and 0.6).
    pub fn from_snapshot(s: &StatusSnapshot, firmware: ProtocolVersion) -> LoopStatus {
        let lat = |p: &crate::control::histogram::Percentiles| Latency {
            count: p.count,
            p50_ns: p.p50_ns,
            p99_ns: p.p99_ns,
            p999_ns: p.p999_ns,
            max_ns: p.max_ns,
            mean_ns: p.mean_ns,
            sum_ns: p.sum_ns,
            le_counts: p.le_counts,
        };
        let pm = &s.platform;
        let f = &s.frames;
        LoopStatus {
            t_ns: s.t_ns,
            state: s.state.name().to_string(),
            fault: s.fault.map(|c| FaultInfo::from_code(c, firmware)),
            fault_history: s
                .fault_history
                .iter()
                .map(|r| FaultEntry {
                    fault: FaultInfo::from_code(r.fault, firmware),
                    t_ns: r.t_ns,
                })
                .collect(),
            profile_name: s.profile_name.as_str().to_string(),
            profile_hash: format!("{:016x}", s.profile_hash),
            crank_q_rad: s.crank_q_rad,
            crank_speed_rad_s: s.crank_speed_rad_s,
            crank_hz: s.crank_hz,
            speed_ref_rad_s: s.speed_ref_rad_s,
            torque_nm: s.torque_nm,
            platform: Platform {
                z_m: pm.z_m,
                z_m_s: pm.z_m_s,
                z_m_s2: pm.z_m_s2,
                alpha_rad: pm.alpha_rad,
                alpha_rad_s: pm.alpha_rad_s,
                alpha_rad_s2: pm.alpha_rad_s2,
                beta_rad: pm.beta_rad,
                beta_rad_s: pm.beta_rad_s,
                beta_rad_s2: pm.beta_rad_s2,
                acc_g: pm.acc_g,
            },
            peak_acc_g: s.peak_acc_g,
            residual_rad_s: s.residual_rad_s,
            limits: s.limits,
            ticks: s.ticks,
            overruns: s.overruns,
            jitter: lat(&s.jitter),
            exec: lat(&s.exec),
            frames: Frames {
                tx: f.tx,
                rx: f.rx,
                rx_encoder: f.rx_encoder,
                rx_heartbeat: f.rx_heartbeat,
                rx_unknown: f.rx_unknown,
                rx_malformed: f.rx_malformed,
                rx_wrong_node: f.rx_wrong_node,
                rx_other: f.rx_other,
                tx_queue_full: f.tx_queue_full,
                tx_errors: f.tx_errors,
                bus_events: f.bus_events,
            },
            // 255 is the snapshot's "nothing reported yet"
            drive_axis_state: (s.drive_axis_state != 255).then_some(s.drive_axis_state),
            drive_axis_error: s.drive_axis_error,
            drive_axis_error_names: bit_names(s.drive_axis_error, firmware),
            log_events_dropped: s.log_events_dropped,
        }
    }
}

/// Why a line could not be understood.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum ProtocolError {
    /// The line is not valid JSON or not this protocol's shape.
    #[error("{what}: {detail}")]
    Malformed {
        /// "request" or "reply".
        what: &'static str,
        /// serde's message (names the field, line and column).
        detail: String,
    },
    /// The other side speaks another protocol version.
    #[error("protocol version mismatch: {}", mismatch_text(*.ours, *.theirs, .peer))]
    VersionMismatch {
        /// Our [`PROTOCOL_VERSION`].
        ours: u32,
        /// Theirs (`None`: a peer from before protocol versions).
        theirs: Option<u64>,
        /// "client" or "daemon".
        peer: &'static str,
    },
}

impl ProtocolError {
    /// The [`Refusal`] a server answers this error with.
    pub fn refusal(&self) -> Refusal {
        match self {
            ProtocolError::Malformed { .. } => Refusal::BadRequest,
            ProtocolError::VersionMismatch { .. } => Refusal::VersionMismatch,
        }
    }
}

fn mismatch_text(ours: u32, theirs: Option<u64>, peer: &str) -> String {
    let me = if peer == "client" { "daemon" } else { "client" };
    match theirs {
        None => format!(
            "the {peer} speaks the unversioned protocol of vscreen before protocol version 1, \
             this {me} speaks version {ours}: upgrade the {peer} (install the same vscreen on both sides)"
        ),
        Some(v) => format!(
            "the {peer} speaks protocol version {v}, this {me} speaks version {ours}: \
             use a vscreen {peer} of the same version as the {me}"
        ),
    }
}

/// Finds a message's `version` field without caring about the rest, so a
/// peer of another version is told that, not that its fields are unknown.
#[derive(Deserialize)]
struct Probe {
    #[serde(default)]
    version: Option<serde::de::IgnoredAny>,
}

#[derive(Deserialize)]
struct ProbeNumber {
    version: u64,
}

fn probe_version(line: &str) -> Option<Option<u64>> {
    let p: Probe = serde_json::from_str(line).ok()?;
    match p.version {
        None => Some(None),
        Some(_) => serde_json::from_str::<ProbeNumber>(line)
            .ok()
            .map(|n| Some(n.version)),
    }
}

fn decode<T: serde::de::DeserializeOwned>(
    line: &str,
    what: &'static str,
    peer: &'static str,
    version_of: impl Fn(&T) -> u32,
    legacy_key: &str,
) -> Result<T, ProtocolError> {
    // serde would read a struct from an array too (`[1,{"cmd":"stop"}]`):
    // only the documented object form is this protocol
    if !line.trim_start().starts_with('{') {
        return Err(ProtocolError::Malformed {
            what,
            detail: format!(
                "expected a JSON object like {{\"version\":{PROTOCOL_VERSION},\"{}\":{{..}}}}",
                if what.ends_with("request") {
                    "request"
                } else {
                    "reply"
                }
            ),
        });
    }
    match serde_json::from_str::<T>(line) {
        Ok(msg) if version_of(&msg) == PROTOCOL_VERSION => Ok(msg),
        Ok(msg) => Err(ProtocolError::VersionMismatch {
            ours: PROTOCOL_VERSION,
            theirs: Some(u64::from(version_of(&msg))),
            peer,
        }),
        Err(e) => match probe_version(line) {
            Some(Some(v)) if v != u64::from(PROTOCOL_VERSION) => {
                Err(ProtocolError::VersionMismatch {
                    ours: PROTOCOL_VERSION,
                    theirs: Some(v),
                    peer,
                })
            }
            // an object without a version but with the old format's key
            Some(None) if has_key(line, legacy_key) => Err(ProtocolError::VersionMismatch {
                ours: PROTOCOL_VERSION,
                theirs: None,
                peer,
            }),
            _ => Err(ProtocolError::Malformed {
                what,
                detail: e.to_string(),
            }),
        },
    }
}

fn has_key(line: &str, key: &str) -> bool {
    serde_json::from_str::<serde_json::Map<String, serde_json::Value>>(line)
        .is_ok_and(|m| m.contains_key(key))
}

/// Decodes one request line (without its newline). Refuses malformed JSON,
/// unknown commands and fields, duplicate keys and other versions.
pub fn decode_request(line: &str) -> Result<Command, ProtocolError> {
    decode_request_envelope(line).map(|r| r.request)
}

/// Decodes one request line with its envelope (the `on_behalf_of` name too).
/// A name that is empty, longer than [`MAX_ACTOR_BYTES`] or not printable
/// ASCII-alphanumeric, `-`, `_`, `.` or `@` is refused (it goes into the
/// change record and the journal verbatim).
pub fn decode_request_envelope(line: &str) -> Result<Request, ProtocolError> {
    let r = decode::<Request>(line, "malformed request", "client", |r| r.version, "cmd")?;
    if let Some(name) = &r.on_behalf_of {
        if !valid_actor(name) {
            return Err(ProtocolError::Malformed {
                what: "malformed request",
                detail: format!(
                    "on_behalf_of must be 1 to {MAX_ACTOR_BYTES} characters of A-Z a-z 0-9 - _ . @"
                ),
            });
        }
    }
    Ok(r)
}

/// True for a name a front end may put in `on_behalf_of`.
pub fn valid_actor(name: &str) -> bool {
    !name.is_empty()
        && name.len() <= MAX_ACTOR_BYTES
        && name
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || matches!(b, b'-' | b'_' | b'.' | b'@'))
}

/// Decodes one reply line (without its newline).
pub fn decode_reply(line: &str) -> Result<Response, ProtocolError> {
    decode::<Reply>(line, "malformed reply", "daemon", |r| r.version, "ok").map(|r| r.reply)
}

/// One request line for `command`, with its newline.
pub fn encode_request(command: &Command) -> String {
    encode_request_for(command, None)
}

/// One request line for `command` made on behalf of the person `actor`.
pub fn encode_request_for(command: &Command, actor: Option<&str>) -> String {
    encode(&Request {
        version: PROTOCOL_VERSION,
        request: command.clone(),
        on_behalf_of: actor.map(str::to_string),
    })
}

/// One reply line for `response`, with its newline.
pub fn encode_reply(response: &Response) -> String {
    encode(&Reply {
        version: PROTOCOL_VERSION,
        reply: response.clone(),
    })
}

fn encode<T: Serialize>(msg: &T) -> String {
    // these types hold only strings, numbers, options and vectors: serde_json
    // cannot fail on them (non-finite floats become null, which decodes as an
    // error on the other side rather than as a wrong number)
    let mut line = serde_json::to_string(msg).unwrap_or_else(|e| {
        format!(
            "{{\"version\":{PROTOCOL_VERSION},\"reply\":{{\"kind\":\"refused\",\"reason\":\"bad-request\",\"message\":\"cannot encode: {}\"}}}}",
            e.to_string().replace(['"', '\\'], "'")
        )
    });
    line.push('\n');
    line
}

#[cfg(test)]
mod tests {
    use super::*;

    fn req(line: &str) -> Result<Command, ProtocolError> {
        decode_request(line)
    }

    #[test]
    fn requests_round_trip_and_read_as_documented() {
        let cmds = [
            Command::Status {},
            Command::ProfileShow {},
            Command::Start {},
            Command::Stop {},
            Command::FaultReset {},
            Command::ProfileApply {
                toml: "name = \"x\"\n".into(),
                file: Some("a.toml".into()),
            },
            Command::ProfileApply {
                toml: String::new(),
                file: None,
            },
        ];
        for c in cmds {
            let line = encode_request(&c);
            assert!(line.ends_with('\n') && !line[..line.len() - 1].contains('\n'));
            assert_eq!(req(line.trim_end()).unwrap(), c, "{line}");
        }
        assert_eq!(
            encode_request(&Command::Status {}),
            "{\"version\":2,\"request\":{\"cmd\":\"status\"}}\n"
        );
        assert_eq!(
            req(r#"{"version":2,"request":{"cmd":"fault-reset"}}"#).unwrap(),
            Command::FaultReset {}
        );
    }

    /// Issue 10 item 13: `{"cmd":"status","cmd":"start"}` ran start.
    #[test]
    fn duplicate_keys_are_refused_at_every_level() {
        for line in [
            r#"{"version":2,"request":{"cmd":"status","cmd":"start"}}"#,
            r#"{"version":2,"version":2,"request":{"cmd":"status"}}"#,
            r#"{"version":2,"request":{"cmd":"stop"},"request":{"cmd":"start"}}"#,
            r#"{"version":2,"request":{"cmd":"profile-apply","toml":"a","toml":"b"}}"#,
        ] {
            let e = req(line).unwrap_err();
            assert!(e.to_string().contains("duplicate field"), "{line}: {e}");
            assert_eq!(e.refusal(), Refusal::BadRequest);
        }
    }

    #[test]
    fn unknown_commands_and_fields_are_refused_by_name() {
        let cases = [
            (r#"{"version":2,"request":{"cmd":"reboot"}}"#, "reboot"),
            (
                r#"{"version":2,"request":{"cmd":"stop","force":true}}"#,
                "force",
            ),
            (r#"{"version":2,"request":{"cmd":"status"},"x":1}"#, "x"),
            (
                r#"{"version":2,"request":{"cmd":"profile-apply","toml":"","fil":"a"}}"#,
                "fil",
            ),
            (r#"{"version":2,"request":{"cmd":"profile-apply"}}"#, "toml"),
            (r#"{"version":2,"request":{"cmd":7}}"#, "variant identifier"),
            (r#"{"version":2,"request":{}}"#, "cmd"),
            (r#"{"version":2}"#, "request"),
            (r#"[1,2]"#, "expected a JSON object"),
            (r#"[1,{"cmd":"stop"}]"#, "expected a JSON object"),
            ("not json", "expected"),
        ];
        for (line, word) in cases {
            let e = req(line).unwrap_err().to_string();
            assert!(e.contains(word), "{line}: {e}");
            assert!(e.starts_with("malformed request"), "{line}: {e}");
        }
    }

    #[test]
    fn other_versions_are_named_not_misread() {
        // a newer client with a shape we do not know: the version is what is wrong
        let e = req(r#"{"version":3,"request":{"cmd":"status","verbose":true}}"#).unwrap_err();
        assert_eq!(
            e,
            ProtocolError::VersionMismatch {
                ours: 2,
                theirs: Some(3),
                peer: "client"
            }
        );
        assert!(e.to_string().contains("version 3"), "{e}");
        // a well-formed request of another version
        let e = req(r#"{"version":0,"request":{"cmd":"status"}}"#).unwrap_err();
        assert_eq!(e.refusal(), Refusal::VersionMismatch);
        // the CLI from before versions
        let e = req(r#"{"cmd":"stop"}"#).unwrap_err();
        assert!(
            e.to_string().contains("unversioned protocol")
                && e.to_string().contains("upgrade the client"),
            "{e}"
        );
        // and a daemon from before versions, as the new client sees it
        let e = decode_reply(r#"{"ok":false,"error":"missing string field \"cmd\""}"#).unwrap_err();
        assert!(
            e.to_string().contains("the daemon speaks the unversioned"),
            "{e}"
        );
        let e = decode_reply(r#"{"version":3,"reply":{"kind":"new"}}"#).unwrap_err();
        assert!(
            e.to_string()
                .contains("the daemon speaks protocol version 3"),
            "{e}"
        );
    }

    #[test]
    fn replies_round_trip() {
        let info = ProfileInfo {
            name: "p".into(),
            hash: "0123456789abcdef".into(),
            applied_by_uid: Some(0),
            applied_at_unix_s: 5,
            summary: "s".into(),
            toml: None,
        };
        let replies = [
            Response::Done {
                message: "ok".into(),
            },
            Response::Profile { profile: None },
            Response::Profile {
                profile: Some(ProfileInfo {
                    toml: Some("t".into()),
                    ..info.clone()
                }),
            },
            Response::Applied {
                message: "m".into(),
                profile: info,
                persisted: false,
                warning: Some("w".into()),
            },
            Response::refused(Refusal::NotAuthorized, "no"),
        ];
        for r in replies {
            let line = encode_reply(&r);
            assert_eq!(decode_reply(line.trim_end()).unwrap(), r, "{line}");
        }
        let line = encode_reply(&Response::refused(Refusal::LineTooLong, "long"));
        assert_eq!(
            line,
            "{\"version\":2,\"reply\":{\"kind\":\"refused\",\"reason\":\"line-too-long\",\"message\":\"long\"}}\n"
        );
    }

    #[test]
    fn the_profile_limit_fits_in_a_line() {
        // the worst a profile of MAX_PROFILE_BYTES becomes on the wire: every
        // byte a quote or a newline (2 bytes escaped)
        let text = "\"".repeat(MAX_PROFILE_BYTES);
        let line = encode_request(&Command::ProfileApply {
            toml: text,
            file: Some("f".repeat(256)),
        });
        assert!(line.len() <= MAX_LINE_BYTES, "{}", line.len());
    }

    /// A field added to the loop's snapshot must be added to the wire status
    /// too (and the protocol version raised), or clients would never see it.
    #[test]
    fn the_wire_status_mirrors_every_snapshot_field() {
        let snap = StatusSnapshot::default();
        let inner = serde_json::to_value(snap).unwrap();
        let wire =
            serde_json::to_value(LoopStatus::from_snapshot(&snap, ProtocolVersion::V0_6)).unwrap();
        for (k, v) in inner.as_object().unwrap() {
            let w = &wire[k.as_str()];
            assert!(
                !w.is_null() || v.is_null() || k == "drive_axis_state",
                "wire status lacks {k}"
            );
            if let (Some(a), Some(b)) = (v.as_object(), w.as_object()) {
                for kk in a.keys() {
                    assert!(b.contains_key(kk), "wire status lacks {k}.{kk}");
                }
            }
        }
    }

    /// Issue 10 item 13: the human status printed `{"axis_error":16777216}`.
    #[test]
    fn axis_error_bits_are_named_for_the_firmware() {
        let f = FaultInfo::from_code(
            FaultCode::AxisError(0x0100_0000 | 0x8),
            ProtocolVersion::V0_6,
        );
        assert_eq!(f.name, "axis_error");
        assert_eq!(f.axis_error, Some(0x0100_0008));
        assert_eq!(f.axis_error_names.len(), 2);
        assert!(
            f.axis_error_names.contains(&"MISSING_ESTIMATE".to_string()),
            "{f:?}"
        );
        let f = FaultInfo::from_code(FaultCode::Overspeed, ProtocolVersion::V0_6);
        assert_eq!((f.axis_error, f.axis_error_names.len()), (None, 0));
    }
}
