//! The control socket server: the operators' way into the running daemon.
//!
//! A Unix stream socket in the runtime directory (`/run/vscreen/control.sock`
//! by default). Each request is one JSON object on one line, and each gets
//! exactly one JSON line back, as [`crate::protocol`] defines them (typed,
//! versioned, unknown fields and duplicate keys refused). Refusals are
//! answered too (a `refused` reply with a reason and a message).
//!
//! Who may connect at all is decided at accept, before a byte is read: the
//! peer's uid, gid and groups come from the kernel (SO_PEERCRED,
//! SO_PEERGROUPS), and a peer that may neither read nor change is closed at
//! once (one refusal line, written without waiting). So no stranger can hold
//! a connection slot. The slots themselves are bounded three ways:
//! `max_clients` in all, `reserved_slots` of which only operators (root, the
//! operator group) may take, and `per_uid_limit` per unprivileged uid. A
//! client must send its first line within `first_line_timeout` and each later
//! one within `io_timeout`; a line over [`MAX_LINE_BYTES`] is refused and the
//! connection closed; a client that does not read its replies is dropped.
//! Connections are served by a pool of at most `max_clients` threads that
//! live as long as the server (no thread is created per connection, so a
//! flood of connects costs no memory). Refusals are counted and summarized
//! in the log at most once a second; only authorized changes go into the
//! change log. The real-time loop never waits on any of this: requests reach
//! it over a bounded channel with `send_timeout`, and it answers at a tick
//! boundary; the server waits for the answer, the loop does not wait.
//!
//! A profile apply is validated here (with file, line and field in the
//! errors), then by the loop again; only a profile the loop acknowledged is
//! persisted (see [`super::persist`]) and becomes the one `profile-show`
//! reports. A refused profile leaves the running one untouched.

use std::collections::HashMap;
use std::io::{self, BufRead, BufReader, Write};
use std::os::fd::AsRawFd;
use std::os::unix::fs::{FileTypeExt, PermissionsExt};
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU32, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use crossbeam_channel::{Receiver, RecvTimeoutError, SendTimeoutError, Sender};

use super::auth::{group_id, peer_cred, peer_groups, Access, AccessPolicy, PeerClass, PeerCred};
use super::persist;
use super::profile_file::{parse_profile, InverseDynamics};
use crate::can::cansimple::ProtocolVersion;
use crate::config::{DaemonConfig, Limits};
use crate::control::stability::{Judge, SpeedLoop};
use crate::daemon::handoff::{LoopCommand, LoopReply, LoopRequest, StatusSource};
use crate::protocol::{
    decode_request_envelope, encode_reply, Command, LoopStatus, ProfileInfo, Refusal, Response,
    StatusReply,
};

pub use crate::protocol::MAX_LINE_BYTES;

/// Stack of a client thread. Under `mlockall` every thread's stack is locked
/// in RAM, so the default 2 MiB each would cost 32 MiB at the client limit.
/// The deepest input the parsers accept (serde_json and toml both stop
/// recursing at a fixed depth) needs between 512 and 640 KiB in a debug build
/// (measured with the `deeply_nested_input_is_refused_not_a_crash` test: it
/// overflows at 512 KiB, passes at 640 KiB); 1 MiB leaves a margin of 1.6.
pub const CLIENT_STACK_BYTES: usize = 1024 * 1024;

/// The server's side of the hand-off to the real-time loop.
pub struct LoopHandle {
    /// Requests to the loop (bounded; the server sends with a timeout).
    pub requests: Sender<LoopRequest>,
    /// The loop's replies, matched by id.
    pub replies: Receiver<LoopReply>,
    /// The loop's status.
    pub status: Arc<dyn StatusSource>,
}

/// How the server runs.
#[derive(Clone)]
pub struct ServerConfig {
    /// The socket's path (`/run/vscreen/control.sock`).
    pub socket_path: PathBuf,
    /// The socket file's permission bits: 0o660 with `socket_group` set (as
    /// systemd's own sockets are), so users in neither group cannot even
    /// connect; 0o666 without (then authorization at accept is all there is).
    pub socket_mode: u32,
    /// The socket file's group (the status group); `None`: left as created.
    pub socket_group: Option<u32>,
    /// Where the active profile and the change log live (`/var/lib/vscreen`).
    pub state_dir: PathBuf,
    /// Who may read and who may change.
    pub access: AccessPolicy,
    /// The daemon's limits, which profiles may only tighten.
    pub limits: Limits,
    /// The model that checks speed-hold targets.
    pub model: Arc<dyn InverseDynamics + Send + Sync>,
    /// The daemon's speed loop, which judges speed profiles' PI gains (default: the
    /// reference prototype's at 1 kHz; [`ServerConfig::from_daemon`]: the config's).
    pub speed_loop: Arc<Judge>,
    /// The loop's tolerance of encoder silence, s (reported in `status`).
    pub encoder_silent_s: f64,
    /// The drive's firmware generation, which names its axis error bits in
    /// `status` (the config's `drive.protocol`).
    pub firmware: ProtocolVersion,
    /// Most connections served at once (16: a handful of operators and
    /// monitoring scripts; each is a pooled thread with a
    /// [`CLIENT_STACK_BYTES`] stack).
    pub max_clients: usize,
    /// Of those, slots only operators (root, the operator group) may take,
    /// so readers filling theirs cannot keep an operator out (4).
    pub reserved_slots: usize,
    /// Most connections one unprivileged uid may hold at once (4: a CLI, a
    /// monitor, a web page and a spare).
    pub per_uid_limit: usize,
    /// A client must send its first complete line this soon after connecting
    /// (2 s: a CLI sends at once; a connection that says nothing is dropped
    /// long before the operator's own command would time out).
    pub first_line_timeout: Duration,
    /// A connection idle this long, or whose reply cannot be written in this
    /// time, is dropped (10 s: ample for a human-driven CLI).
    pub io_timeout: Duration,
    /// How long to wait for the loop's answer (1 s is a thousand ticks at
    /// 1 kHz: a loop that does not answer in that time is not running).
    pub loop_timeout: Duration,
    /// Restore the persisted active profile at start-up.
    pub restore_profile: bool,
    /// After restoring a profile, start the screen (the config's `autostart`).
    pub autostart: bool,
    /// A profile file applied at start-up when none was saved (the config's
    /// `operator.default_profile`). Not used when the saved file is torn: an
    /// unreadable saved profile leaves the daemon Idle without a profile.
    pub default_profile: Option<PathBuf>,
}

impl ServerConfig {
    /// A configuration with the documented defaults for everything but the paths.
    pub fn new(
        socket_path: PathBuf,
        state_dir: PathBuf,
        limits: Limits,
        model: Arc<dyn InverseDynamics + Send + Sync>,
    ) -> Self {
        ServerConfig {
            socket_path,
            socket_mode: 0o666,
            socket_group: None,
            state_dir,
            access: AccessPolicy::default(),
            limits,
            model,
            speed_loop: Arc::new(Judge::new(&SpeedLoop::reference())),
            firmware: ProtocolVersion::V0_6,
            encoder_silent_s: 0.005,
            max_clients: 16,
            reserved_slots: 4,
            per_uid_limit: 4,
            first_line_timeout: Duration::from_secs(2),
            io_timeout: Duration::from_secs(10),
            loop_timeout: Duration::from_secs(1),
            restore_profile: true,
            autostart: false,
            default_profile: None,
        }
    }
}

impl ServerConfig {
    /// The server's configuration from the daemon's `[operator]` and
    /// `[limits]` sections, with the configured group names resolved to gids.
    pub fn from_daemon(
        cfg: &DaemonConfig,
        model: Arc<dyn InverseDynamics + Send + Sync>,
    ) -> Result<ServerConfig, ServerError> {
        let op = &cfg.operator;
        let gid = |field: &'static str, name: &Option<String>| match name {
            None => Ok(None),
            Some(n) => group_id(n)
                .map(Some)
                .ok_or_else(|| ServerError::UnknownGroup {
                    field,
                    name: n.clone(),
                }),
        };
        let mut s = ServerConfig::new(
            op.socket_path.clone(),
            op.state_dir.clone(),
            cfg.limits,
            model,
        );
        // with a status group, only its members (and the operators, who are
        // members too: see systemd/sysusers.d) can open the socket at all
        let status_gid = gid("operator.status_group", &op.status_group)?;
        if let Some(g) = status_gid {
            s.socket_mode = 0o660;
            s.socket_group = Some(g);
        }
        s.access = AccessPolicy {
            privileged_uids: vec![0],
            status_gid: gid("operator.status_group", &op.status_group)?,
            operator_gid: gid("operator.operator_group", &op.operator_group)?,
        };
        s.speed_loop = Arc::new(Judge::new(
            &cfg.speed_loop().map_err(ServerError::SpeedLoop)?,
        ));
        s.firmware = cfg.drive.protocol;
        s.encoder_silent_s =
            f64::from(cfg.faults.encoder_silent_periods) / f64::from(cfg.loop_.rate_hz.max(1));
        s.autostart = op.autostart;
        s.default_profile = op.default_profile.clone();
        Ok(s)
    }
}

/// Why the server could not start.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ServerError {
    /// Another daemon already answers on the socket.
    #[error("{}: another daemon is already listening on this socket", .0.display())]
    AlreadyRunning(PathBuf),
    /// Something that is not a socket is in the way.
    #[error("{}: exists and is not a socket; refusing to replace it", .0.display())]
    NotASocket(PathBuf),
    /// The speed loop that judges profiles' gains could not be described.
    #[error("{0}")]
    SpeedLoop(#[source] crate::config::ConfigError),
    /// A configured group does not exist.
    #[error("config {field} = \"{name}\": no such group (create it, e.g. with systemd-sysusers, or remove the setting)")]
    UnknownGroup {
        /// The config field.
        field: &'static str,
        /// The group name.
        name: String,
    },
    /// The socket's path does not fit in a Unix socket address.
    #[error("control socket {}: the path is {len} bytes, longer than a Unix socket address holds ({max}); choose a shorter operator.socket_path", path.display())]
    PathTooLong {
        /// The path.
        path: PathBuf,
        /// Its length, bytes.
        len: usize,
        /// The most that fits.
        max: usize,
    },
    /// The socket's or the state's directory is not private to the daemon.
    #[error("{what} directory: {source}")]
    Directory {
        /// "socket" or "state".
        what: &'static str,
        /// What is wrong with it.
        source: super::safe_fs::SafeFsError,
    },
    /// Binding or preparing the socket failed.
    #[error("control socket {}: {op}: {source}", path.display())]
    Io {
        /// What was being done.
        op: &'static str,
        /// The socket path.
        path: PathBuf,
        /// The OS error.
        source: io::Error,
    },
}

/// The profile the daemon is running, as acknowledged by the loop.
#[derive(Clone, Debug, PartialEq)]
pub struct ActiveProfile {
    /// Its name.
    pub name: String,
    /// Its content hash.
    pub content_hash: u64,
    /// Its TOML text.
    pub toml: String,
    /// Who applied it (None: restored at start-up).
    pub applied_by_uid: Option<u32>,
    /// When, s since the Unix epoch.
    pub applied_at_unix_s: u64,
    /// One-line human description.
    pub summary: String,
}

impl ActiveProfile {
    /// Its wire form, with or without the TOML text.
    pub fn info(&self, with_toml: bool) -> ProfileInfo {
        ProfileInfo {
            name: self.name.clone(),
            hash: format!("{:016x}", self.content_hash),
            applied_by_uid: self.applied_by_uid,
            applied_at_unix_s: self.applied_at_unix_s,
            summary: self.summary.clone(),
            toml: with_toml.then(|| self.toml.clone()),
        }
    }
}

struct LoopPort {
    requests: Sender<LoopRequest>,
    replies: Receiver<LoopReply>,
    next_id: u64,
}

struct Shared {
    cfg: ServerConfig,
    /// Held for a whole exchange with the loop (and an apply's persist), so
    /// replies match requests and the saved profile is the last acknowledged.
    port: Mutex<LoopPort>,
    status: Arc<dyn StatusSource>,
    active: Mutex<Option<ActiveProfile>>,
    slots: Mutex<Slots>,
    refusals: RefusalLog,
    pool: (Sender<Job>, Receiver<Job>),
    workers: AtomicUsize,
    shutdown: AtomicBool,
}

/// Connections in service, in all and per uid.
#[derive(Default)]
struct Slots {
    total: usize,
    /// At most `max_clients` entries (removed when their count falls to 0).
    per_uid: HashMap<u32, usize>,
}

/// Refused connections and requests, counted and summarized in the log at
/// most once a second (a flood of refusals must not become a flood of log).
struct RefusalLog {
    count: AtomicU64,
    last_uid: AtomicU32,
    last_summary: Mutex<Instant>,
}

impl RefusalLog {
    fn new() -> RefusalLog {
        RefusalLog {
            count: AtomicU64::new(0),
            last_uid: AtomicU32::new(0),
            last_summary: Mutex::new(Instant::now()),
        }
    }

    fn count(&self, uid: u32) {
        self.count.fetch_add(1, Ordering::Relaxed);
        self.last_uid.store(uid, Ordering::Relaxed);
    }

    /// Logs the refusals since the last summary, if any, and if a second has passed.
    fn summarize(&self) {
        let mut last = lock(&self.last_summary);
        let dt = last.elapsed();
        if dt < REFUSAL_SUMMARY_INTERVAL || self.count.load(Ordering::Relaxed) == 0 {
            return;
        }
        let n = self.count.swap(0, Ordering::Relaxed);
        *last = Instant::now();
        log::warn!(
            "control socket: refused {n} connection(s) or request(s) in the last {:.1} s (the last from uid {})",
            dt.as_secs_f64(),
            self.last_uid.load(Ordering::Relaxed)
        );
    }
}

/// At most one refusal summary per this interval.
const REFUSAL_SUMMARY_INTERVAL: Duration = Duration::from_secs(1);

/// An admitted connection, waiting for a pool thread.
struct Job {
    stream: UnixStream,
    cred: PeerCred,
    groups: Vec<u32>,
    /// Released when the job is done (or dropped unserved).
    _slot: ClientSlot,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    // a panicked client thread must not take the server down with it
    m.lock().unwrap_or_else(|p| p.into_inner())
}

fn now_unix_s() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_secs())
}

/// A running server; dropping it (or [`ServerHandle::shutdown`]) stops it and
/// removes the socket file.
pub struct ServerHandle {
    shared: Arc<Shared>,
    accept: Option<JoinHandle<()>>,
}

impl ServerHandle {
    /// The socket's path.
    pub fn socket_path(&self) -> &Path {
        &self.shared.cfg.socket_path
    }

    /// The active profile, if any.
    pub fn active_profile(&self) -> Option<ActiveProfile> {
        lock(&self.shared.active).clone()
    }

    /// Connections being served now.
    pub fn clients(&self) -> usize {
        lock(&self.shared.slots).total
    }

    /// Threads in the connection pool (at most `max_clients`; they live as
    /// long as the server).
    pub fn pool_threads(&self) -> usize {
        self.shared.workers.load(Ordering::Relaxed)
    }

    /// Stops accepting, removes the socket file and waits for the accept
    /// thread (client threads end at their next timeout or request).
    pub fn shutdown(mut self) {
        self.stop();
    }

    fn stop(&mut self) {
        if self.shared.shutdown.swap(true, Ordering::SeqCst) {
            return;
        }
        // the accept thread sees the flag within one poll interval
        if let Some(t) = self.accept.take() {
            let _ = t.join();
        }
        let _ = std::fs::remove_file(&self.shared.cfg.socket_path);
    }
}

impl Drop for ServerHandle {
    fn drop(&mut self) {
        self.stop();
    }
}

/// Binds the control socket and serves it on its own threads. If
/// `cfg.restore_profile`, first restores the persisted active profile (a torn
/// or invalid file is logged and the daemon stays without a profile), then,
/// if `cfg.autostart` and a profile is active, starts the screen.
pub fn spawn(cfg: ServerConfig, lp: LoopHandle) -> Result<ServerHandle, ServerError> {
    // both directories are made if missing (systemd's RuntimeDirectory= and
    // StateDirectory= make them in production; a bench or a VM has nobody)
    // and must be ours alone: another user able to write them could plant
    // links or a fake socket (issue 10 items 7 and 10)
    // SAFETY: geteuid cannot fail.
    let me = unsafe { libc::geteuid() };
    if let Some(dir) = cfg
        .socket_path
        .parent()
        .filter(|d| !d.as_os_str().is_empty())
    {
        super::safe_fs::check_private_dir(dir, me, 0o755).map_err(|source| {
            ServerError::Directory {
                what: "socket",
                source,
            }
        })?;
    }
    super::safe_fs::check_private_dir(&cfg.state_dir, me, 0o750).map_err(|source| {
        ServerError::Directory {
            what: "state",
            source,
        }
    })?;
    let listener = bind(&cfg.socket_path, cfg.socket_mode, cfg.socket_group)?;
    let shared = Arc::new(Shared {
        port: Mutex::new(LoopPort {
            requests: lp.requests,
            replies: lp.replies,
            next_id: 1,
        }),
        status: lp.status,
        active: Mutex::new(None),
        slots: Mutex::new(Slots::default()),
        refusals: RefusalLog::new(),
        pool: crossbeam_channel::bounded(cfg.max_clients.max(1)),
        workers: AtomicUsize::new(0),
        shutdown: AtomicBool::new(false),
        cfg,
    });
    if shared.cfg.restore_profile {
        restore(&shared);
    }
    let s = Arc::clone(&shared);
    let accept = std::thread::Builder::new()
        .name("vscreen-ctl".into())
        // accepting does no parsing: a small stack (locked in RAM under mlockall)
        .stack_size(256 * 1024)
        .spawn(move || accept_loop(listener, s))
        .map_err(|source| ServerError::Io {
            op: "spawn accept thread",
            path: shared.cfg.socket_path.clone(),
            source,
        })?;
    log::info!(
        "control socket listening on {}",
        shared.cfg.socket_path.display()
    );
    Ok(ServerHandle {
        shared,
        accept: Some(accept),
    })
}

/// Longest socket path, bytes: `sun_path` is 108 bytes with its NUL.
pub const MAX_SOCKET_PATH_BYTES: usize = 107;

fn bind(path: &Path, mode: u32, group: Option<u32>) -> Result<UnixListener, ServerError> {
    let len = path.as_os_str().len();
    if len > MAX_SOCKET_PATH_BYTES {
        return Err(ServerError::PathTooLong {
            path: path.to_path_buf(),
            len,
            max: MAX_SOCKET_PATH_BYTES,
        });
    }
    let io = |op| {
        move |source| ServerError::Io {
            op,
            path: path.to_path_buf(),
            source,
        }
    };
    if let Ok(meta) = std::fs::symlink_metadata(path) {
        if !meta.file_type().is_socket() {
            return Err(ServerError::NotASocket(path.to_path_buf()));
        }
        if UnixStream::connect(path).is_ok() {
            return Err(ServerError::AlreadyRunning(path.to_path_buf()));
        }
        // a socket nobody answers on: left by a daemon that died
        std::fs::remove_file(path).map_err(io("remove stale socket"))?;
    }
    let listener = UnixListener::bind(path).map_err(io("bind"))?;
    if let Some(g) = group {
        std::os::unix::fs::lchown(path, None, Some(g)).map_err(io("set the socket's group"))?;
    }
    std::fs::set_permissions(path, std::fs::Permissions::from_mode(mode))
        .map_err(io("set permissions"))?;
    Ok(listener)
}

fn restore(shared: &Shared) {
    let cfg = &shared.cfg;
    let restored = match persist::load_active(
        &cfg.state_dir,
        &cfg.limits,
        cfg.model.as_ref(),
        &cfg.speed_loop,
    ) {
        Ok(Some(r)) => Some((r.checked, r.text, r.path.display().to_string())),
        Ok(None) => match &cfg.default_profile {
            None => {
                log::info!(
                    "no saved profile in {}: starting Idle without a profile",
                    cfg.state_dir.display()
                );
                None
            }
            Some(path) => match super::safe_fs::read_text(
                path,
                crate::protocol::MAX_PROFILE_BYTES as u64,
                None,
            ) {
                Err(e) => {
                    log::error!("default profile: {e}; starting Idle without a profile");
                    None
                }
                Ok(text) => match parse_profile(
                    &path.display().to_string(),
                    &text,
                    &cfg.limits,
                    cfg.model.as_ref(),
                    &cfg.speed_loop,
                ) {
                    Ok(c) => Some((c, text, format!("default profile {}", path.display()))),
                    Err(e) => {
                        log::error!(
                            "default profile refused:\n{e}\nstarting Idle without a profile"
                        );
                        None
                    }
                },
            },
        },
        Err(e) => {
            log::error!("{e}; starting Idle without a profile");
            None
        }
    };
    if let Some((checked, text, source)) = restored {
        let summary = checked.summary();
        let name = checked.profile.name.to_string();
        let hash = checked.profile.content_hash;
        match ask_loop(shared, LoopCommand::ApplyProfile(Box::new(checked.profile))) {
            Ok(reply) if reply.ok => {
                log::info!("restored profile {summary} from {source}");
                *lock(&shared.active) = Some(ActiveProfile {
                    name,
                    content_hash: hash,
                    toml: text,
                    applied_by_uid: None,
                    applied_at_unix_s: now_unix_s(),
                    summary,
                });
                if cfg.autostart {
                    match ask_loop(shared, LoopCommand::Start) {
                        Ok(reply) if reply.ok => log::info!("autostart: {}", reply.message),
                        Ok(reply) => {
                            log::error!("autostart refused by the loop: {}", reply.message)
                        }
                        Err(e) => log::error!("autostart: {e}"),
                    }
                }
            }
            Ok(reply) => log::error!(
                "loop refused the profile {summary} from {source}: {}; starting Idle",
                reply.message
            ),
            Err(e) => log::error!("restoring the profile from {source}: {e}; starting Idle"),
        }
    }
    if cfg.autostart && lock(&shared.active).is_none() {
        log::warn!("autostart is set but there is no active profile: staying Idle");
    }
}

/// Why the loop gave no reply to a request.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum LoopUnavailable {
    /// The request queue stayed full for the whole timeout.
    #[error("the control loop is not taking requests (queue full for {0:?})")]
    QueueFull(Duration),
    /// No reply within the timeout (the request may still take effect).
    #[error("the control loop did not answer within {0:?}; the request may still take effect, check status")]
    NoAnswer(Duration),
    /// The loop's channels are closed.
    #[error("the control loop has stopped")]
    Stopped,
}

/// Sends `command` to the loop and waits for its reply, bounded in time.
fn ask_loop(shared: &Shared, command: LoopCommand) -> Result<LoopReply, LoopUnavailable> {
    let mut port = lock(&shared.port);
    ask_loop_locked(&mut port, shared.cfg.loop_timeout, command)
}

fn ask_loop_locked(
    port: &mut LoopPort,
    timeout: Duration,
    command: LoopCommand,
) -> Result<LoopReply, LoopUnavailable> {
    // replies to earlier requests that timed out are stale now
    while port.replies.try_recv().is_ok() {}
    let id = port.next_id;
    port.next_id += 1;
    let deadline = Instant::now() + timeout;
    match port
        .requests
        .send_timeout(LoopRequest { id, command }, timeout)
    {
        Ok(()) => {}
        Err(SendTimeoutError::Timeout(_)) => return Err(LoopUnavailable::QueueFull(timeout)),
        Err(SendTimeoutError::Disconnected(_)) => return Err(LoopUnavailable::Stopped),
    }
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        match port.replies.recv_timeout(left) {
            Ok(r) if r.id == id => return Ok(r),
            Ok(_) => continue,
            Err(RecvTimeoutError::Timeout) => return Err(LoopUnavailable::NoAnswer(timeout)),
            Err(RecvTimeoutError::Disconnected) => return Err(LoopUnavailable::Stopped),
        }
    }
}

/// How often the accept thread looks at the shutdown flag: the bound on how
/// long [`ServerHandle::shutdown`] takes (it never depends on waking a
/// blocking accept through a socket file that someone may have removed).
const ACCEPT_POLL_MS: i32 = 100;

/// Waits until `listener` has a connection pending or the poll interval ends.
fn wait_readable(listener: &UnixListener) {
    let mut pfd = libc::pollfd {
        fd: listener.as_raw_fd(),
        events: libc::POLLIN,
        revents: 0,
    };
    // SAFETY: one valid pollfd, for the duration of the call.
    unsafe { libc::poll(&mut pfd, 1, ACCEPT_POLL_MS) };
}

fn accept_loop(listener: UnixListener, shared: Arc<Shared>) {
    if let Err(e) = listener.set_nonblocking(true) {
        log::error!("control socket: cannot poll the listener ({e}); not serving");
        return;
    }
    while !shared.shutdown.load(Ordering::SeqCst) {
        wait_readable(&listener);
        // every pass, not only after an accept: refused requests on a connection
        // admitted earlier are summarized even when nobody connects any more
        shared.refusals.summarize();
        let stream = match listener.accept() {
            Ok((s, _)) => match s.set_nonblocking(false) {
                Ok(()) => s,
                Err(e) => {
                    log::warn!("control socket: {e}; dropping a connection");
                    continue;
                }
            },
            Err(e) if e.kind() == io::ErrorKind::WouldBlock => continue,
            Err(e) if e.kind() == io::ErrorKind::Interrupted => continue,
            Err(e) => {
                // EMFILE and friends: back off instead of spinning
                log::warn!("control socket accept: {e}");
                std::thread::sleep(Duration::from_millis(50));
                continue;
            }
        };
        admit(stream, &shared);
    }
}

/// Writes one refusal line without waiting (the peer may not be reading)
/// and closes the connection.
fn refuse_now(stream: UnixStream, reason: Refusal, msg: &str) {
    if stream.set_nonblocking(true).is_ok() {
        let _ = (&stream).write_all(encode_reply(&refusal(reason, msg)).as_bytes());
    }
}

/// Identifies the peer and gives it a slot and a pool thread, or closes it.
/// Runs on the accept thread: nothing here waits on the peer.
fn admit(stream: UnixStream, shared: &Arc<Shared>) {
    let cfg = &shared.cfg;
    let Ok(cred) = peer_cred(&stream) else {
        shared.refusals.count(u32::MAX);
        return;
    };
    let groups = match peer_groups(&stream) {
        Ok(g) => g,
        Err(e) => {
            // without the peer's groups only a privileged uid can be trusted
            if !cfg.access.is_privileged(cred.uid) {
                shared.refusals.count(cred.uid);
                refuse_now(
                    stream,
                    Refusal::NotAuthorized,
                    &format!("cannot read your groups (SO_PEERGROUPS: {e})"),
                );
                return;
            }
            Vec::new()
        }
    };
    let class = cfg.access.class(&cred, &groups);
    if class == PeerClass::Nobody {
        shared.refusals.count(cred.uid);
        let why = cfg
            .access
            .authorize(&cred, &groups, Access::Read)
            .err()
            .map_or_else(|| "permission denied".to_string(), |e| e.to_string());
        refuse_now(stream, Refusal::NotAuthorized, &why);
        return;
    }
    let privileged = cfg.access.is_privileged(cred.uid);
    let refused = {
        let mut slots = lock(&shared.slots);
        let general = cfg.max_clients.saturating_sub(cfg.reserved_slots);
        let mine = slots.per_uid.get(&cred.uid).copied().unwrap_or(0);
        let why = if slots.total >= cfg.max_clients {
            Some(format!(
                "too many clients (limit {}); try again later",
                cfg.max_clients
            ))
        } else if class == PeerClass::Reader && slots.total >= general {
            Some(format!(
                "too many clients (limit {general} for readers; {} kept for operators); try again later",
                cfg.reserved_slots
            ))
        } else if !privileged && mine >= cfg.per_uid_limit {
            Some(format!(
                "too many connections from uid {} (limit {} per user); close one first",
                cred.uid, cfg.per_uid_limit
            ))
        } else {
            slots.total += 1;
            *slots.per_uid.entry(cred.uid).or_insert(0) += 1;
            None
        };
        why.map(|w| (w, slots.total))
    };
    if let Some((why, _)) = refused {
        shared.refusals.count(cred.uid);
        refuse_now(stream, Refusal::TooManyClients, &why);
        return;
    }
    let job = Job {
        stream,
        cred,
        groups,
        _slot: ClientSlot {
            shared: Arc::clone(shared),
            uid: cred.uid,
        },
    };
    // one pool thread per slot in use at most; they never exit before the server
    let in_use = lock(&shared.slots).total;
    while shared.workers.load(Ordering::SeqCst) < in_use {
        let s = Arc::clone(shared);
        let spawned = std::thread::Builder::new()
            .name("vscreen-ctl-client".into())
            .stack_size(CLIENT_STACK_BYTES)
            .spawn(move || worker(&s));
        match spawned {
            Ok(_) => {
                shared.workers.fetch_add(1, Ordering::SeqCst);
            }
            Err(e) => {
                log::error!("control socket: cannot start a client thread: {e}");
                break;
            }
        }
    }
    // the channel holds max_clients jobs and at most max_clients are admitted
    if let Err(e) = shared.pool.0.try_send(job) {
        log::error!("control socket: no room to serve a connection ({e})");
    }
}

/// A pool thread: serves admitted connections one after another until the
/// server shuts down.
fn worker(shared: &Shared) {
    let rx = shared.pool.1.clone();
    loop {
        match rx.recv_timeout(Duration::from_millis(ACCEPT_POLL_MS as u64)) {
            Ok(job) => {
                serve_client(&job.stream, &job.cred, &job.groups, shared);
                drop(job);
            }
            Err(RecvTimeoutError::Timeout) => {
                if shared.shutdown.load(Ordering::SeqCst) {
                    return;
                }
            }
            Err(RecvTimeoutError::Disconnected) => return,
        }
    }
}

/// One counted connection; releases its slot when dropped.
struct ClientSlot {
    shared: Arc<Shared>,
    uid: u32,
}

impl Drop for ClientSlot {
    fn drop(&mut self) {
        let mut slots = lock(&self.shared.slots);
        slots.total = slots.total.saturating_sub(1);
        if let Some(n) = slots.per_uid.get_mut(&self.uid) {
            *n -= 1;
            if *n == 0 {
                slots.per_uid.remove(&self.uid);
            }
        }
    }
}

fn refusal(reason: Refusal, msg: &str) -> Response {
    Response::refused(reason, msg)
}

fn write_reply(mut stream: &UnixStream, r: &Response) -> io::Result<()> {
    stream.write_all(encode_reply(r).as_bytes())?;
    stream.flush()
}

/// How reading one request line ended.
enum Line {
    /// A complete line (without its newline).
    Text(String),
    /// The client closed the connection.
    Eof,
    /// Over the size limit.
    TooLong,
    /// Idle or trickling past the timeout.
    TimedOut,
    /// Not UTF-8.
    NotUtf8,
    /// Another I/O error.
    Failed(io::Error),
}

/// Reads one line of at most `max` bytes, all of it within `timeout`.
fn read_line(reader: &mut BufReader<UnixStream>, max: usize, timeout: Duration) -> Line {
    let deadline = Instant::now() + timeout;
    let mut buf = Vec::new();
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        if left.is_zero() {
            return Line::TimedOut;
        }
        if let Err(e) = reader.get_ref().set_read_timeout(Some(left)) {
            return Line::Failed(e);
        }
        let chunk = match reader.fill_buf() {
            Ok(c) => c,
            Err(e)
                if matches!(
                    e.kind(),
                    io::ErrorKind::WouldBlock | io::ErrorKind::TimedOut
                ) =>
            {
                return Line::TimedOut
            }
            Err(e) if e.kind() == io::ErrorKind::Interrupted => continue,
            Err(e) => return Line::Failed(e),
        };
        if chunk.is_empty() {
            return Line::Eof;
        }
        if let Some(i) = chunk.iter().position(|&b| b == b'\n') {
            if buf.len() + i > max {
                return Line::TooLong;
            }
            buf.extend_from_slice(&chunk[..i]);
            reader.consume(i + 1);
            return match String::from_utf8(buf) {
                Ok(s) => Line::Text(s),
                Err(_) => Line::NotUtf8,
            };
        }
        let n = chunk.len();
        if buf.len() + n > max {
            return Line::TooLong;
        }
        buf.extend_from_slice(chunk);
        reader.consume(n);
    }
}

fn serve_client(stream: &UnixStream, cred: &PeerCred, groups: &[u32], shared: &Shared) {
    let cfg = &shared.cfg;
    let cred = *cred;
    if stream.set_write_timeout(Some(cfg.io_timeout)).is_err() {
        return;
    }
    let Ok(read_half) = stream.try_clone() else {
        return;
    };
    let mut reader = BufReader::with_capacity(8192, read_half);
    let mut timeout = cfg.first_line_timeout.min(cfg.io_timeout);
    loop {
        let reply = match read_line(&mut reader, MAX_LINE_BYTES, timeout) {
            Line::Text(t) if t.trim().is_empty() => continue,
            Line::Text(t) => {
                timeout = cfg.io_timeout;
                handle_line(shared, &cred, groups, &t)
            }
            Line::Eof => return,
            Line::TooLong => {
                log::warn!(
                    "control socket: uid {} sent a line over {MAX_LINE_BYTES} bytes; closing",
                    cred.uid
                );
                let _ = write_reply(
                    stream,
                    &refusal(
                        Refusal::LineTooLong,
                        &format!("request line over {MAX_LINE_BYTES} bytes (the protocol's line limit); closing"),
                    ),
                );
                return;
            }
            Line::TimedOut => {
                log::info!(
                    "control socket: uid {} idle for {timeout:?}; closing",
                    cred.uid,
                );
                let _ = write_reply(
                    stream,
                    &refusal(
                        Refusal::Timeout,
                        &format!("no complete request within {timeout:?}; closing"),
                    ),
                );
                return;
            }
            Line::NotUtf8 => refusal(Refusal::BadRequest, "request is not UTF-8"),
            Line::Failed(e) => {
                log::info!("control socket: uid {}: {e}; closing", cred.uid);
                return;
            }
        };
        if let Err(e) = write_reply(stream, &reply) {
            // a client that does not read its replies is dropped here
            log::info!(
                "control socket: cannot answer uid {} ({e}); closing",
                cred.uid
            );
            return;
        }
        if shared.shutdown.load(Ordering::SeqCst) {
            return;
        }
    }
}

/// Answers one request line (parsed, authorized, executed).
fn handle_line(shared: &Shared, cred: &PeerCred, groups: &[u32], line: &str) -> Response {
    let (cmd, on_behalf_of) = match decode_request_envelope(line) {
        Ok(r) => (r.request, r.on_behalf_of),
        Err(e) => return refusal(e.refusal(), &e.to_string()),
    };
    let who = Who {
        cred: *cred,
        on_behalf_of: on_behalf_of.as_deref(),
    };
    let cred = &who;
    let access = if cmd.changes_state() {
        Access::Change
    } else {
        Access::Read
    };
    if let Err(e) = shared.cfg.access.authorize(cred, groups, access) {
        // counted, not logged one by one, and never in the change log: only
        // authorized changes go there, so refusals cannot push them out
        shared.refusals.count(cred.uid);
        return refusal(Refusal::NotAuthorized, &e.to_string());
    }
    match cmd {
        Command::Status {} => status(shared),
        Command::ProfileShow {} => Response::Profile {
            profile: lock(&shared.active).as_ref().map(|p| p.info(true)),
        },
        Command::Start {} => simple(shared, cred, "start", LoopCommand::Start),
        Command::Stop {} => simple(shared, cred, "stop", LoopCommand::Stop),
        Command::FaultReset {} => simple(shared, cred, "fault-reset", LoopCommand::FaultReset),
        Command::ProfileApply { toml, file } => {
            // the client's file name only labels messages: no control
            // characters (they would forge log lines), bounded length
            let file: String = file
                .as_deref()
                .unwrap_or("<request>")
                .chars()
                .map(|c| if c.is_control() { '?' } else { c })
                .take(256)
                .collect();
            apply(shared, cred, &file, &toml)
        }
    }
}

fn status(shared: &Shared) -> Response {
    let snap = shared.status.snapshot();
    Response::Status(Box::new(StatusReply {
        status: LoopStatus::from_snapshot(&snap, shared.cfg.firmware),
        active_profile: lock(&shared.active).as_ref().map(|p| p.info(false)),
        clients: u32::try_from(lock(&shared.slots).total).unwrap_or(u32::MAX),
        encoder_silent_s: shared.cfg.encoder_silent_s,
    }))
}

/// Who asked: the connecting process, and the person a front end (the
/// operators' web page) says it acts for. Only the process is authorized; the
/// name goes into the change record so it says which operator did what.
struct Who<'a> {
    cred: PeerCred,
    on_behalf_of: Option<&'a str>,
}

impl std::ops::Deref for Who<'_> {
    type Target = PeerCred;
    fn deref(&self) -> &PeerCred {
        &self.cred
    }
}

fn change_record(
    cred: &Who<'_>,
    what: &str,
    ok: bool,
    detail: &str,
    hash: Option<u64>,
) -> serde_json::Value {
    // bounded, so the change log's rotation keeps at least
    // persist::CHANGES_KEPT records (a refused profile's errors can be long;
    // the whole text went back to the client that sent it)
    let detail: String = detail
        .chars()
        .take(persist::CHANGE_DETAIL_MAX_CHARS)
        .collect();
    serde_json::json!({
        "time_unix_s": now_unix_s(),
        "uid": cred.uid,
        "pid": cred.pid,
        "on_behalf_of": cred.on_behalf_of,
        "change": what,
        "ok": ok,
        "detail": detail,
        "hash": hash.map(|h| format!("{h:016x}")),
    })
}

fn log_change(shared: &Shared, record: &serde_json::Value) {
    log::info!("change: {record}");
    if let Err(e) = persist::append_change(&shared.cfg.state_dir, record) {
        log::warn!("{e}");
    }
}

fn simple(shared: &Shared, cred: &Who<'_>, what: &str, command: LoopCommand) -> Response {
    let reply = match ask_loop(shared, command) {
        Ok(r) => r,
        Err(e) => {
            let e = e.to_string();
            log_change(shared, &change_record(cred, what, false, &e, None));
            return refusal(Refusal::LoopUnavailable, &e);
        }
    };
    log_change(
        shared,
        &change_record(cred, what, reply.ok, reply.message, None),
    );
    if reply.ok {
        Response::Done {
            message: reply.message.to_string(),
        }
    } else {
        refusal(Refusal::LoopRefused, reply.message)
    }
}

fn apply(shared: &Shared, cred: &Who<'_>, file: &str, text: &str) -> Response {
    let cfg = &shared.cfg;
    if text.len() > crate::protocol::MAX_PROFILE_BYTES {
        return refusal(
            Refusal::ProfileRefused,
            &format!(
                "profile refused: {} bytes, over the limit of {} bytes",
                text.len(),
                crate::protocol::MAX_PROFILE_BYTES
            ),
        );
    }
    let hash = super::profile_file::content_hash(text.as_bytes());
    let checked = match parse_profile(file, text, &cfg.limits, cfg.model.as_ref(), &cfg.speed_loop)
    {
        Ok(c) => c,
        Err(errors) => {
            let msg = format!("profile refused:\n{errors}");
            log_change(
                shared,
                &change_record(cred, "profile-apply", false, &msg, Some(hash)),
            );
            return refusal(Refusal::ProfileRefused, &msg);
        }
    };
    if text.contains(persist::TRAILER_MARKER) {
        return refusal(
            Refusal::ProfileRefused,
            &format!(
                "profile refused: it contains the reserved line prefix \"{}\"",
                persist::TRAILER_MARKER
            ),
        );
    }
    let summary = checked.summary();
    let name = checked.profile.name.to_string();
    // one apply at a time from acknowledgement to persistence, so the saved
    // file is always the profile the loop acknowledged last
    let mut port = lock(&shared.port);
    let reply = match ask_loop_locked(
        &mut port,
        cfg.loop_timeout,
        LoopCommand::ApplyProfile(Box::new(checked.profile)),
    ) {
        Ok(r) => r,
        Err(e) => {
            let e = e.to_string();
            log_change(
                shared,
                &change_record(cred, "profile-apply", false, &e, Some(hash)),
            );
            return refusal(Refusal::LoopUnavailable, &e);
        }
    };
    if !reply.ok {
        let msg = format!("the control loop refused the profile: {}", reply.message);
        log_change(
            shared,
            &change_record(cred, "profile-apply", false, &msg, Some(hash)),
        );
        return refusal(Refusal::LoopRefused, &msg);
    }
    let persisted = persist::save_active(&cfg.state_dir, text);
    let active = ActiveProfile {
        name,
        content_hash: hash,
        toml: text.to_string(),
        applied_by_uid: Some(cred.uid),
        applied_at_unix_s: now_unix_s(),
        summary: summary.clone(),
    };
    let profile = active.info(false);
    *lock(&shared.active) = Some(active);
    drop(port);
    let detail = format!("{summary}: {}", reply.message);
    log_change(
        shared,
        &change_record(cred, "profile-apply", true, &detail, Some(hash)),
    );
    let (persisted, warning) = match persisted {
        Ok(_) => (true, None),
        Err(e) => {
            log::error!("profile applied but not saved: {e}");
            (
                false,
                Some(format!("applied, but not saved for the next restart: {e}")),
            )
        }
    };
    Response::Applied {
        message: reply.message.to_string(),
        profile,
        persisted,
        warning,
    }
}
