//! Issue 10's attacks on the control socket, each kept as a test that
//! reproduces it: a hostile local user (uid 65534, or a throwaway user made
//! with useradd) against the real server on a fake loop.
//!
//! These need root (to run the attacker as another uid, and `useradd`,
//! `groupadd`, `setpriv`). Without them a test says why and returns; under
//! `CI=true` it fails instead, so CI never passes without running them.
//! `VSCREEN_ATTACK_S` sets how long the lock-out attack lasts (default 6 s;
//! the acceptance run is 15).

use std::io::{BufRead, BufReader, Read, Write};
use std::os::unix::net::UnixStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use crossbeam_channel::bounded;
use vscreen::config::Limits;
use vscreen::control::safety::SafetyState;
use vscreen::daemon::handoff::{LoopCommand, LoopReply, LoopRequest, StatusSource};
use vscreen::daemon::status::StatusSnapshot;
use vscreen::operator::auth::AccessPolicy;
use vscreen::operator::model_adapter::reference_model;
use vscreen::operator::persist;
use vscreen::operator::server::{spawn, LoopHandle, ServerConfig, ServerHandle};

const STRANGER: u32 = 65534;
/// Gids no real user has, for policies the attacker is not in.
const STATUS_GID: u32 = 42_4243;
const OPERATOR_GID: u32 = 42_4242;

mod support;

/// Returns false (after saying why) if the test cannot run here; panics
/// instead under CI=true (the shared rule of `tests/support`).
fn can_run(what: &str, ok: bool) -> bool {
    support::require(ok, &format!("this test needs {what}")).is_ok()
}

fn have(tool: &str) -> bool {
    Command::new("sh")
        .args(["-c", &format!("command -v {tool}")])
        .output()
        .is_ok_and(|o| o.status.success())
}

fn is_root() -> bool {
    // SAFETY: geteuid has no preconditions and cannot fail.
    unsafe { libc::geteuid() == 0 }
}

/// A process of this test binary running `helper` as `uid` (groups cleared).
fn helper_as(uid: u32, helper: &str, env: &[(&str, String)]) -> Option<Child> {
    let mut cmd = support::helper_command(uid, helper);
    cmd.env("VSCREEN_ATTACK_HELPER", helper)
        .stdout(Stdio::null())
        .stderr(Stdio::inherit());
    for (k, v) in env {
        cmd.env(k, v);
    }
    cmd.spawn().ok()
}

static DIR_COUNTER: AtomicUsize = AtomicUsize::new(0);

fn temp_dir(tag: &str) -> PathBuf {
    let n = DIR_COUNTER.fetch_add(1, Ordering::SeqCst);
    let d = std::env::temp_dir().join(format!("vscreen-atk-{tag}-{}-{n}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(&d, std::fs::Permissions::from_mode(0o755)).unwrap();
    d
}

struct FakeStatus;
impl StatusSource for FakeStatus {
    fn snapshot(&self) -> StatusSnapshot {
        StatusSnapshot {
            state: SafetyState::Running,
            ..StatusSnapshot::default()
        }
    }
}

/// A loop that acknowledges everything at its own pace.
fn fake_loop(stop: Arc<AtomicBool>, seen: Arc<AtomicU64>) -> LoopHandle {
    let (req_tx, req_rx) = bounded::<LoopRequest>(4);
    let (rep_tx, rep_rx) = bounded::<LoopReply>(4);
    std::thread::spawn(move || {
        while !stop.load(Ordering::SeqCst) {
            let Ok(req) = req_rx.recv_timeout(Duration::from_millis(50)) else {
                continue;
            };
            seen.fetch_add(1, Ordering::SeqCst);
            let message = match req.command {
                LoopCommand::ApplyProfile(_) => "switching at the next tick",
                _ => "done",
            };
            let _ = rep_tx.try_send(LoopReply {
                id: req.id,
                ok: true,
                message,
            });
        }
    });
    LoopHandle {
        requests: req_tx,
        replies: rep_rx,
        status: Arc::new(FakeStatus),
    }
}

struct Fixture {
    dir: PathBuf,
    stop: Arc<AtomicBool>,
    seen: Arc<AtomicU64>,
    server: Option<ServerHandle>,
}

impl Fixture {
    fn socket(&self) -> PathBuf {
        self.dir.join("control.sock")
    }
}

impl Drop for Fixture {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(s) = self.server.take() {
            s.shutdown();
        }
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

fn start_in(dir: PathBuf, access: AccessPolicy) -> Fixture {
    let mut cfg = ServerConfig::new(
        dir.join("control.sock"),
        dir.clone(),
        Limits::default(),
        reference_model().unwrap(),
    );
    cfg.access = access;
    let stop = Arc::new(AtomicBool::new(false));
    let seen = Arc::new(AtomicU64::new(0));
    let server = spawn(cfg, fake_loop(Arc::clone(&stop), Arc::clone(&seen))).unwrap();
    Fixture {
        dir,
        stop,
        seen,
        server: Some(server),
    }
}

fn strict_policy() -> AccessPolicy {
    AccessPolicy {
        privileged_uids: vec![0],
        status_gid: Some(STATUS_GID),
        operator_gid: Some(OPERATOR_GID),
    }
}

fn vscreen(args: &[&str], sock: &Path) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_vscreen"));
    c.args(args).arg("--socket").arg(sock);
    c
}

/// The attacker: holds `VSCREEN_ATTACK_CONNS` connections to the socket and
/// reconnects as soon as one is dropped, for `VSCREEN_ATTACK_S` seconds;
/// prints how many connects it made. Runs only as a helper process.
#[test]
#[ignore = "a helper process of the other tests"]
fn helper_hold_connections() {
    if std::env::var("VSCREEN_ATTACK_HELPER").as_deref() != Ok("helper_hold_connections") {
        return;
    }
    let sock = PathBuf::from(std::env::var("VSCREEN_ATTACK_SOCKET").unwrap());
    let n: usize = std::env::var("VSCREEN_ATTACK_CONNS")
        .unwrap()
        .parse()
        .unwrap();
    let secs: f64 = std::env::var("VSCREEN_ATTACK_S").unwrap().parse().unwrap();
    let end = Instant::now() + Duration::from_secs_f64(secs);
    let mut held: Vec<Option<UnixStream>> = (0..n).map(|_| None).collect();
    let mut connects = 0u64;
    let mut buf = [0u8; 4096];
    while Instant::now() < end {
        for slot in held.iter_mut() {
            // a refusal line or EOF: dropped by the server; WouldBlock: held
            let dead = match slot {
                None => true,
                Some(s) => {
                    !matches!(s.read(&mut buf), Err(e) if e.kind() == std::io::ErrorKind::WouldBlock)
                }
            };
            if dead {
                *slot = UnixStream::connect(&sock).ok().inspect(|s| {
                    connects += 1;
                    let _ = s.set_nonblocking(true);
                });
            }
        }
        std::thread::sleep(Duration::from_micros(200));
    }
    eprintln!("attacker: {connects} connects");
}

/// Issue 10 item 1: 16 idle connections from a user in neither group filled
/// every slot, and root's `vscreen stop` failed 9 times of 9 for 30 s. Now a
/// stranger is closed at accept and root is answered at once.
#[test]
fn a_stranger_holding_64_connections_cannot_lock_root_out() {
    if !can_run("root (to run the attacker as uid 65534)", is_root()) {
        return;
    }
    let f = start_in(temp_dir("lockout"), strict_policy());
    let secs: f64 = std::env::var("VSCREEN_ATTACK_S")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(6.0);
    let mut attacker = helper_as(
        STRANGER,
        "helper_hold_connections",
        &[
            ("VSCREEN_ATTACK_SOCKET", f.socket().display().to_string()),
            ("VSCREEN_ATTACK_CONNS", "64".into()),
            ("VSCREEN_ATTACK_S", secs.to_string()),
        ],
    )
    .expect("start the attacker");
    std::thread::sleep(Duration::from_millis(500));
    let t_end = Instant::now() + Duration::from_secs_f64(secs - 1.0);
    let mut worst = Duration::ZERO;
    let mut tries = 0;
    while tries < 6 {
        for args in [&["status"][..], &["stop"][..]] {
            let t0 = Instant::now();
            let out = vscreen(args, &f.socket())
                .args(["--timeout-s", "3"])
                .output()
                .unwrap();
            let dt = t0.elapsed();
            worst = worst.max(dt);
            assert!(
                out.status.success() && dt < Duration::from_secs(3),
                "root's `vscreen {}` during the attack, try {}: {dt:?}, {}",
                args[0],
                tries + 1,
                String::from_utf8_lossy(&out.stderr)
            );
        }
        tries += 1;
        if tries < 6 {
            let left = t_end.saturating_duration_since(Instant::now());
            std::thread::sleep(left / (6 - tries));
        }
    }
    let still_attacking = attacker.try_wait().unwrap().is_none();
    let _ = attacker.wait();
    assert!(
        still_attacking,
        "the attacker ended before root's tries did"
    );
    eprintln!("6 of 6 status and stop answered during a {secs} s attack; slowest {worst:?}");
    assert!(
        f.seen.load(Ordering::SeqCst) >= 6,
        "root's stops reached the loop"
    );
}

/// A process of ours in a group it is given and one that dropped its groups.
fn setpriv(uid: &str, groups: &[&str], args: &[&str], sock: &Path) -> std::process::Output {
    let mut c = Command::new("setpriv");
    c.args(["--reuid", uid, "--regid", "65534"]);
    if groups.is_empty() {
        c.arg("--clear-groups");
    } else {
        c.args(["--groups", &groups.join(",")]);
    }
    c.arg("--")
        .arg(env!("CARGO_BIN_EXE_vscreen"))
        .args(args)
        .arg("--socket")
        .arg(sock);
    c.output().unwrap()
}

/// A throwaway user and group, removed on drop.
struct Throwaway {
    user: String,
    group: String,
}

impl Throwaway {
    fn create() -> Throwaway {
        let tag = format!("vst{}", std::process::id() % 100_000);
        let t = Throwaway {
            user: format!("{tag}u"),
            group: format!("{tag}g"),
        };
        let ok = |c: &mut Command| c.status().is_ok_and(|s| s.success());
        assert!(ok(Command::new("groupadd").arg(&t.group)), "groupadd");
        assert!(
            ok(Command::new("useradd").args([
                "-M",
                "-N",
                "-s",
                "/usr/sbin/nologin",
                "-G",
                &t.group,
                &t.user
            ])),
            "useradd"
        );
        t
    }
    fn gid(&self) -> u32 {
        vscreen::operator::auth::group_id(&self.group).unwrap()
    }
}

impl Drop for Throwaway {
    fn drop(&mut self) {
        let _ = Command::new("userdel").arg(&self.user).status();
        let _ = Command::new("groupdel").arg(&self.group).status();
    }
}

/// Issue 10 item 8: `setpriv --reuid OP --clear-groups -- vscreen stop` was
/// allowed (the user database says OP is an operator) and `setpriv --reuid U
/// --groups vscreen-operator -- vscreen stop` was denied. The connecting
/// process's own groups (SO_PEERGROUPS) decide now.
#[test]
fn authorization_follows_the_peers_real_groups_not_the_user_database() {
    let tools = is_root()
        && ["setpriv", "useradd", "groupadd", "userdel"]
            .iter()
            .all(|t| have(t));
    if !can_run("root, setpriv, useradd, groupadd and userdel", tools) {
        return;
    }
    let op = Throwaway::create();
    let policy = AccessPolicy {
        privileged_uids: vec![0],
        status_gid: Some(STATUS_GID),
        operator_gid: Some(op.gid()),
    };
    let f = start_in(temp_dir("groups"), policy);
    // an operator by the user database, but the process dropped its groups
    let out = setpriv(&op.user, &[], &["stop"], &f.socket());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "allowed with cleared groups: {err}");
    assert!(err.contains("may not read status"), "{err}");
    // a user the database knows nothing about, given the operator group
    let gid = op.gid().to_string();
    let out = setpriv(&STRANGER.to_string(), &[&gid], &["stop"], &f.socket());
    assert!(
        out.status.success(),
        "denied with the operator group: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    // and the real operator, with the groups the database gives
    let out = setpriv(&op.user, &[&gid], &["status"], &f.socket());
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// `vscreen hmi` running as uid 65534 with only `groups` (numeric gids), on
/// the fixture's socket; killed on drop.
struct HmiAs {
    child: Child,
    base: String,
}

impl HmiAs {
    fn start(f: &Fixture, groups: &[u32]) -> HmiAs {
        let list: Vec<String> = groups.iter().map(u32::to_string).collect();
        let mut child = Command::new("setpriv")
            .args([
                "--reuid",
                &STRANGER.to_string(),
                "--regid",
                &STRANGER.to_string(),
            ])
            .args(["--groups", &list.join(",")])
            .arg("--")
            .arg(env!("CARGO_BIN_EXE_vscreen"))
            .arg("hmi")
            .arg("--socket")
            .arg(f.socket())
            .args(["--listen", "127.0.0.1:0", "--users"])
            .arg(f.dir.join("hmi-users"))
            .arg("--profiles-dir")
            .arg(f.dir.join("profiles"))
            .arg("--config")
            .arg(f.dir.join("no-such-config.toml"))
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("setpriv ... vscreen hmi");
        // "vscreen hmi: serving http://127.0.0.1:PORT" once it listens
        let mut line = String::new();
        BufReader::new(child.stdout.take().unwrap())
            .read_line(&mut line)
            .unwrap();
        let base = line
            .trim()
            .strip_prefix("vscreen hmi: serving ")
            .unwrap_or_else(|| panic!("the HMI did not start: {line:?}"))
            .to_string();
        HmiAs { child, base }
    }

    fn agent() -> ureq::Agent {
        ureq::Agent::config_builder()
            .http_status_as_error(false)
            // a fresh connection per request: a pooled one the server closed
            // (after a refusal that left the request body unread) failed a
            // later request with "Peer disconnected" once
            .max_idle_connections(0)
            .build()
            .into()
    }

    fn status(&self) -> serde_json::Value {
        let mut r = Self::agent()
            .get(&format!("{}/api/status", self.base))
            .call()
            .unwrap();
        serde_json::from_str(&r.body_mut().read_to_string().unwrap()).unwrap()
    }

    /// POSTs `body` to `path` (with the session and its CSRF token, if given):
    /// (HTTP status, JSON answer, the session cookie set).
    fn post(
        &self,
        path: &str,
        session: Option<(&str, &str)>,
        body: serde_json::Value,
    ) -> (u16, serde_json::Value, Option<String>) {
        let mut req = Self::agent()
            .post(&format!("{}{path}", self.base))
            .header("content-type", "application/json");
        if let Some((cookie, csrf)) = session {
            req = req
                .header("cookie", &format!("vscreen_session={cookie}"))
                .header("x-csrf-token", csrf);
        }
        let mut r = req.send(body.to_string()).unwrap();
        let cookie = r
            .headers()
            .get("set-cookie")
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.split(';').next())
            .and_then(|v| v.strip_prefix("vscreen_session="))
            .map(str::to_string);
        let code = r.status().as_u16();
        let v = serde_json::from_str(&r.body_mut().read_to_string().unwrap()).unwrap();
        (code, v, cookie)
    }

    /// Logs alice in: (session cookie, CSRF token).
    fn login(&self) -> (String, String) {
        let (code, r, cookie) = self.post(
            "/api/login",
            None,
            serde_json::json!({"user": "alice", "password": "s3cret-pass"}),
        );
        assert_eq!(code, 200, "{r}");
        (
            cookie.expect("a session cookie"),
            r["csrf"].as_str().unwrap().to_string(),
        )
    }

    fn wait_up(&self) {
        let deadline = Instant::now() + Duration::from_secs(30);
        while self.status()["up"] != true {
            assert!(
                Instant::now() < deadline,
                "the HMI never saw the daemon: {}",
                self.status()
            );
            std::thread::sleep(Duration::from_millis(50));
        }
    }
}

impl Drop for HmiAs {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn changes_by_alice(f: &Fixture) -> Vec<String> {
    std::fs::read_to_string(f.dir.join("changes.log"))
        .unwrap_or_default()
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter(|v| v["on_behalf_of"] == "alice")
        .filter_map(|v| v["change"].as_str().map(str::to_string))
        .collect()
}

/// Issue 15 item 1: the daemon authorizes the HMI by its own process's
/// groups; the name of the person logged in to the page (`on_behalf_of`) is
/// only recorded and raises nothing. An HMI whose user is only in the status
/// group shows the daemon but every change a logged-in operator makes on the
/// page is refused by the daemon and never reaches the loop; the same HMI
/// given the operator group as well gets them through, named in the record.
#[test]
fn an_hmi_in_the_status_group_only_cannot_change_anything_for_its_users() {
    if !can_run("root and setpriv", is_root() && have("setpriv")) {
        return;
    }
    let f = start_in(temp_dir("hmi"), strict_policy());
    let hash = vscreen::hmi::auth::hash_password("s3cret-pass").unwrap();
    std::fs::write(f.dir.join("hmi-users"), format!("alice:{hash}\n")).unwrap();
    std::fs::create_dir_all(f.dir.join("profiles")).unwrap();
    std::fs::copy(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("profiles/speed-hold.toml"),
        f.dir.join("profiles/speed-hold.toml"),
    )
    .unwrap();

    let viewer = HmiAs::start(&f, &[STATUS_GID]);
    viewer.wait_up();
    assert_eq!(
        viewer.status()["status"]["state"],
        "running",
        "status is shown"
    );
    let session = viewer.login();
    let s = (session.0.as_str(), session.1.as_str());
    for (path, body) in [
        ("/api/command/start", serde_json::json!({})),
        ("/api/command/stop", serde_json::json!({})),
        ("/api/command/fault-reset", serde_json::json!({})),
        (
            "/api/profile/apply",
            serde_json::json!({"name": "speed-hold.toml"}),
        ),
    ] {
        let (code, r, _) = viewer.post(path, Some(s), body);
        let msg = r["message"].as_str().unwrap_or_default();
        assert_eq!(code, 409, "{path} by a status-only HMI: {r}");
        assert!(
            msg.contains("the daemon refused") && msg.contains("may not change the daemon"),
            "{path}: {msg}"
        );
    }
    assert_eq!(
        f.seen.load(Ordering::SeqCst),
        0,
        "a refused change reached the loop"
    );
    assert!(
        changes_by_alice(&f).is_empty(),
        "refusals are not changes: {:?}",
        changes_by_alice(&f)
    );
    drop(viewer);

    // the control: the same HMI with the operator group too gets through
    let operator = HmiAs::start(&f, &[STATUS_GID, OPERATOR_GID]);
    operator.wait_up();
    let session = operator.login();
    let (code, r, _) = operator.post(
        "/api/command/stop",
        Some((&session.0, &session.1)),
        serde_json::json!({}),
    );
    assert_eq!(code, 200, "stop by an HMI in the operator group: {r}");
    assert_eq!(
        f.seen.load(Ordering::SeqCst),
        1,
        "the stop reached the loop"
    );
    assert_eq!(changes_by_alice(&f), ["stop"]);
}

/// Counts what the server logs (the daemon's journal in production).
struct ByteLogger {
    bytes: AtomicU64,
    lines: Mutex<Vec<String>>,
}

impl log::Log for ByteLogger {
    fn enabled(&self, _: &log::Metadata) -> bool {
        true
    }
    fn log(&self, record: &log::Record) {
        let line = format!("{}", record.args());
        self.bytes
            .fetch_add(line.len() as u64 + 1, Ordering::Relaxed);
        let mut l = self.lines.lock().unwrap();
        if l.len() < 1000 {
            l.push(line);
        }
    }
    fn flush(&self) {}
}

static LOGGER: ByteLogger = ByteLogger {
    bytes: AtomicU64::new(0),
    lines: Mutex::new(Vec::new()),
};

/// The attacker of item 2: connects and closes as fast as it can (each
/// connection is refused at accept), for `VSCREEN_ATTACK_S` seconds.
#[test]
#[ignore = "a helper process of the other tests"]
fn helper_connect_flood() {
    if std::env::var("VSCREEN_ATTACK_HELPER").as_deref() != Ok("helper_connect_flood") {
        return;
    }
    let sock = PathBuf::from(std::env::var("VSCREEN_ATTACK_SOCKET").unwrap());
    let secs: f64 = std::env::var("VSCREEN_ATTACK_S").unwrap().parse().unwrap();
    let end = Instant::now() + Duration::from_secs_f64(secs);
    let mut n = 0u64;
    while Instant::now() < end {
        if let Ok(mut s) = UnixStream::connect(&sock) {
            let _ = s.write_all(
                vscreen::protocol::encode_request(&vscreen::protocol::Command::Stop {}).as_bytes(),
            );
            n += 1;
        }
    }
    eprintln!("flood: {n} connects in {secs} s");
}

/// Issue 10 item 2: 10,000 refused `stop`s rotated root's profile-apply
/// record out of the change log in 0.2 s, and refused connections wrote
/// 110 MB of log in 30 s. Now refusals are counted, summarized at most once
/// a second, and never written to the change log.
#[test]
fn refusals_cannot_erase_the_change_record_or_flood_the_log() {
    let _ = log::set_logger(&LOGGER);
    log::set_max_level(log::LevelFilter::Info);
    let dir = temp_dir("record");
    // SAFETY: geteuid and getegid have no preconditions and cannot fail.
    let me = unsafe { libc::geteuid() };
    // SAFETY: as geteuid.
    let gid = unsafe { libc::getegid() };
    // an operator applies a profile
    let text = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("profiles/speed-5hz.toml"),
    )
    .unwrap();
    {
        let f = start_in(
            dir.clone(),
            AccessPolicy {
                privileged_uids: vec![me],
                status_gid: None,
                operator_gid: None,
            },
        );
        let file = f.dir.join("p.toml");
        std::fs::write(&file, &text).unwrap();
        let out = vscreen(&["profile", "apply", file.to_str().unwrap()], &f.socket())
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let mut f = f;
        f.server.take().unwrap().shutdown();
        f.dir = temp_dir("record-unused");
    }
    let record_of = |dir: &Path| -> usize {
        [persist::CHANGE_LOG_FILE, "changes.log.1"]
            .iter()
            .filter_map(|n| std::fs::read_to_string(dir.join(n)).ok())
            .flat_map(|t| t.lines().map(str::to_string).collect::<Vec<_>>())
            .filter(|l| l.contains("\"change\":\"profile-apply\"") && l.contains("\"ok\":true"))
            .count()
    };
    assert_eq!(record_of(&dir), 1);
    // now a reader (status group, not operator) sends refused stops for 20 s (the
    // issue's acceptance), at least 10,000 of them
    let f = start_in(
        dir.clone(),
        AccessPolicy {
            privileged_uids: vec![],
            status_gid: Some(gid),
            operator_gid: Some(OPERATOR_GID),
        },
    );
    let log0 = LOGGER.bytes.load(Ordering::Relaxed);
    let t0 = Instant::now();
    let mut s = UnixStream::connect(f.socket()).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    let mut r = BufReader::new(s.try_clone().unwrap());
    let mut line = String::new();
    let mut k = 0u64;
    while k < 10_000 || t0.elapsed() < Duration::from_secs(20) {
        k += 1;
        s.write_all(
            vscreen::protocol::encode_request(&vscreen::protocol::Command::Stop {}).as_bytes(),
        )
        .unwrap();
        line.clear();
        r.read_line(&mut line).unwrap();
        assert!(line.contains("not-authorized"), "request {k}: {line}");
    }
    drop((s, r));
    let refused_stops = k;
    // summarized by the accept thread within a second even though nobody connects
    // after the reader (the summary once ran only after an accept)
    std::thread::sleep(Duration::from_millis(1500));
    let summaries = || {
        LOGGER
            .lines
            .lock()
            .unwrap()
            .iter()
            .filter(|l| l.contains("refused") && l.contains("connection(s) or request(s)"))
            .count()
    };
    assert!(
        summaries() >= 1,
        "{refused_stops} refused requests on one connection were not summarized"
    );
    // and, if we can, a stranger floods connections for a few seconds
    let mut flood_s = 0.0;
    if is_root() {
        flood_s = 3.0;
        let mut flood = helper_as(
            STRANGER,
            "helper_connect_flood",
            &[
                ("VSCREEN_ATTACK_SOCKET", f.socket().display().to_string()),
                ("VSCREEN_ATTACK_S", flood_s.to_string()),
            ],
        )
        .expect("start the flood");
        let _ = flood.wait();
    } else {
        let _ = support::require(false, "the connection flood needs root to run as uid 65534");
    }
    // the summary of the last refusals is written by the accept thread
    std::thread::sleep(Duration::from_millis(1200));
    let elapsed = t0.elapsed().as_secs_f64();
    let logged = LOGGER.bytes.load(Ordering::Relaxed) - log0;
    assert_eq!(record_of(&dir), 1, "the apply record is gone");
    // the one request the loop saw is the restore of the saved profile at start
    assert_eq!(
        f.seen.load(Ordering::SeqCst),
        1,
        "a refused stop reached the loop"
    );
    // at most one summary line (~130 bytes) per second, plus a little slack
    let bound = (elapsed.ceil() as u64 + 2) * 200;
    assert!(
        logged <= bound,
        "{logged} bytes of log in {elapsed:.1} s (bound {bound}): {:?}",
        LOGGER
            .lines
            .lock()
            .unwrap()
            .iter()
            .rev()
            .take(5)
            .collect::<Vec<_>>()
    );
    assert!(summaries() >= 1, "refusals were not summarized at all");
    eprintln!(
        "{refused_stops} refused stops + {flood_s} s of refused connects: {logged} bytes of log over {elapsed:.1} s, record kept"
    );
}

/// The fake server of item 7: listens as uid 65534 on a socket in a
/// directory it can write, and records whatever it is sent.
#[test]
#[ignore = "a helper process of the other tests"]
fn helper_fake_server() {
    if std::env::var("VSCREEN_ATTACK_HELPER").as_deref() != Ok("helper_fake_server") {
        return;
    }
    let sock = PathBuf::from(std::env::var("VSCREEN_ATTACK_SOCKET").unwrap());
    let out = PathBuf::from(std::env::var("VSCREEN_ATTACK_OUT").unwrap());
    let l = std::os::unix::net::UnixListener::bind(&sock).unwrap();
    let end = Instant::now() + Duration::from_secs(10);
    l.set_nonblocking(true).unwrap();
    while Instant::now() < end {
        if let Ok((s, _)) = l.accept() {
            s.set_nonblocking(false).unwrap();
            s.set_read_timeout(Some(Duration::from_secs(1))).unwrap();
            let mut line = String::new();
            let _ = BufReader::new(s).read_line(&mut line);
            std::fs::write(&out, line).unwrap();
            return;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// Issue 10 item 7: a user who can write the socket directory stood in a
/// fake server that captured root's `profile apply`. The client checks the
/// server's uid before it sends anything.
#[test]
fn the_cli_sends_nothing_to_a_server_of_another_user() {
    if !can_run("root (to run the fake server as uid 65534)", is_root()) {
        return;
    }
    let dir = temp_dir("fake");
    // a directory the stranger may write, as in the attack
    let rundir = dir.join("run");
    std::fs::create_dir(&rundir).unwrap();
    std::os::unix::fs::chown(&rundir, Some(STRANGER), Some(STRANGER)).unwrap();
    let sock = rundir.join("control.sock");
    let captured = rundir.join("captured");
    let mut fake = helper_as(
        STRANGER,
        "helper_fake_server",
        &[
            ("VSCREEN_ATTACK_SOCKET", sock.display().to_string()),
            ("VSCREEN_ATTACK_OUT", captured.display().to_string()),
        ],
    )
    .expect("start the fake server");
    let t0 = Instant::now();
    while !sock.exists() {
        assert!(
            t0.elapsed() < Duration::from_secs(5),
            "the fake server did not bind"
        );
        std::thread::sleep(Duration::from_millis(10));
    }
    let file = Path::new(env!("CARGO_MANIFEST_DIR")).join("profiles/speed-5hz.toml");
    let out = vscreen(&["profile", "apply", file.to_str().unwrap()], &sock)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    let _ = fake.wait();
    assert!(!out.status.success(), "{err}");
    assert!(
        err.contains(&format!("the process answering is uid {STRANGER}")),
        "{err}"
    );
    let got = std::fs::read_to_string(&captured).unwrap_or_default();
    assert!(got.is_empty(), "the fake server captured: {got}");
    let _ = std::fs::remove_dir_all(&dir);
}
