//! The control socket server against a fake loop: every request answered,
//! authorization by peer credentials, bad clients dropped, profiles applied,
//! persisted and restored, and the loop never blocked.

use std::io::{BufRead, BufReader, Read, Write};
use std::os::unix::net::UnixStream;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

mod support;

use crossbeam_channel::bounded;
use serde_json::{json, Value};
use vscreen::config::Limits;
use vscreen::control::profile::TorqueProfile;
use vscreen::control::safety::SafetyState;
use vscreen::daemon::handoff::StatusSource;
use vscreen::daemon::handoff::{LoopCommand, LoopReply, LoopRequest};
use vscreen::daemon::status::StatusSnapshot;
use vscreen::operator::auth::AccessPolicy;
use vscreen::operator::model_adapter::reference_model;
use vscreen::operator::persist;
use vscreen::operator::server::{spawn, LoopHandle, ServerConfig, ServerHandle};
use vscreen::protocol;

static DIR_COUNTER: AtomicUsize = AtomicUsize::new(0);

/// A fresh directory under /tmp, world-traversable (the uid-switch test's
/// client must reach the socket).
fn temp_dir(tag: &str) -> PathBuf {
    let n = DIR_COUNTER.fetch_add(1, Ordering::SeqCst);
    let d = std::env::temp_dir().join(format!("vscreen-op-{tag}-{}-{n}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(&d, std::fs::Permissions::from_mode(0o755)).unwrap();
    d
}

/// What the fake loop saw and how it behaves.
#[derive(Default)]
struct FakeLoopState {
    applied: Mutex<Vec<TorqueProfile>>,
    commands: Mutex<Vec<&'static str>>,
    /// Stop answering, as a stalled loop would.
    stalled: AtomicBool,
    stop: AtomicBool,
}

/// The loop's real status type, as the daemon's status cell would give it.
struct FakeStatus;
impl StatusSource for FakeStatus {
    fn snapshot(&self) -> StatusSnapshot {
        StatusSnapshot {
            state: SafetyState::Running,
            crank_hz: 4.01,
            ..StatusSnapshot::default()
        }
    }
}

/// A thread that answers requests the way the loop does (and refuses
/// profiles whose name starts with "refuse"): at its own pace,
/// never blocking on the server (try_recv, bounded replies with try_send).
fn fake_loop(state: Arc<FakeLoopState>) -> LoopHandle {
    let (req_tx, req_rx) = bounded::<LoopRequest>(4);
    let (rep_tx, rep_rx) = bounded::<LoopReply>(4);
    std::thread::spawn(move || {
        while !state.stop.load(Ordering::SeqCst) {
            std::thread::sleep(Duration::from_millis(1));
            if state.stalled.load(Ordering::SeqCst) {
                continue;
            }
            let Ok(req) = req_rx.try_recv() else { continue };
            let (ok, message, name) = match req.command {
                LoopCommand::Start => (true, "arming", "start"),
                LoopCommand::Stop => (true, "stopping", "stop"),
                LoopCommand::FaultReset => (false, "no fault latched", "fault-reset"),
                LoopCommand::ApplyProfile(p) => {
                    if p.name.starts_with("refuse") {
                        (false, "profile refused by the loop", "apply")
                    } else {
                        state.applied.lock().unwrap().push(*p);
                        (true, "switching at the next tick", "apply")
                    }
                }
                #[allow(unreachable_patterns)] // the contract may grow commands
                _ => (false, "unknown", "other"),
            };
            state.commands.lock().unwrap().push(name);
            let _ = rep_tx.try_send(LoopReply {
                id: req.id,
                ok,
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
    state: Arc<FakeLoopState>,
    server: Option<ServerHandle>,
}

impl Fixture {
    fn socket(&self) -> PathBuf {
        self.dir.join("control.sock")
    }
    fn server(&self) -> &ServerHandle {
        self.server.as_ref().unwrap()
    }
}

impl Drop for Fixture {
    fn drop(&mut self) {
        self.state.stop.store(true, Ordering::SeqCst);
        if let Some(s) = self.server.take() {
            s.shutdown();
        }
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

fn config(dir: &Path) -> ServerConfig {
    let mut cfg = ServerConfig::new(
        dir.join("control.sock"),
        dir.to_path_buf(),
        Limits::default(),
        reference_model().unwrap(),
    );
    cfg.io_timeout = Duration::from_millis(400);
    cfg.loop_timeout = Duration::from_millis(300);
    cfg.max_clients = 4;
    cfg.reserved_slots = 1;
    cfg
}

fn start(tag: &str, tweak: impl FnOnce(&mut ServerConfig)) -> Fixture {
    let dir = temp_dir(tag);
    let state = Arc::new(FakeLoopState::default());
    let mut cfg = config(&dir);
    tweak(&mut cfg);
    let server = spawn(cfg, fake_loop(Arc::clone(&state))).unwrap();
    Fixture {
        dir,
        state,
        server: Some(server),
    }
}

struct Conn {
    w: UnixStream,
    r: BufReader<UnixStream>,
}

impl Conn {
    fn open(path: &Path) -> Conn {
        let w = UnixStream::connect(path).unwrap();
        w.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
        let r = BufReader::new(w.try_clone().unwrap());
        Conn { w, r }
    }
    fn send_raw(&mut self, line: &str) {
        self.w.write_all(line.as_bytes()).unwrap();
    }
    /// The next reply's `reply` object, checked to be a typed reply of our
    /// protocol version.
    fn read(&mut self) -> Option<Value> {
        let mut s = String::new();
        match self.r.read_line(&mut s) {
            Ok(0) | Err(_) => None,
            Ok(_) => {
                let typed = protocol::decode_reply(s.trim_end());
                assert!(typed.is_ok(), "not a typed reply: {s}: {typed:?}");
                let v: Value = serde_json::from_str(&s).expect("reply is JSON");
                assert_eq!(v["version"], protocol::PROTOCOL_VERSION, "{s}");
                Some(v["reply"].clone())
            }
        }
    }
    /// Sends `req` (`{"cmd":..}`) in the versioned envelope, as every client does.
    fn ask(&mut self, req: &Value) -> Value {
        self.send_raw(&format!("{}\n", envelope(req)));
        self.read().expect("an answer")
    }
    /// True if the server closed the connection (EOF on read).
    fn closed(&mut self) -> bool {
        let mut buf = [0u8; 1];
        matches!(self.r.read(&mut buf), Ok(0))
    }
}

fn envelope(req: &Value) -> Value {
    json!({"version": protocol::PROTOCOL_VERSION, "request": req})
}

/// True for an answer that is not a refusal.
fn ok(r: &Value) -> bool {
    r["kind"].is_string() && r["kind"] != "refused"
}

fn profile_text(name: &str) -> String {
    std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("profiles")
            .join(name),
    )
    .unwrap()
}

fn apply_req(text: &str) -> Value {
    json!({"cmd": "profile-apply", "toml": text, "file": "test.toml"})
}

fn wait_until(what: &str, mut cond: impl FnMut() -> bool) {
    // a bound, not a speed target: generous for a loaded shared machine
    let deadline = Instant::now() + Duration::from_secs(10);
    while !cond() {
        assert!(Instant::now() < deadline, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(10));
    }
}

#[test]
fn status_and_show_answer_on_one_connection() {
    let f = start("status", |_| {});
    let mut c = Conn::open(&f.socket());
    let r = c.ask(&json!({"cmd": "status"}));
    assert!(ok(&r));
    assert_eq!(r["status"]["state"], "running");
    assert_eq!(r["status"]["crank_hz"], 4.01);
    assert!(r["active_profile"].is_null());
    let r = c.ask(&json!({"cmd": "profile-show"}));
    assert_eq!(r, json!({"kind": "profile", "profile": null}));
}

#[test]
fn apply_persists_logs_and_shows_the_profile() {
    let f = start("apply", |_| {});
    let text = profile_text("speed-hold.toml");
    let mut c = Conn::open(&f.socket());
    let r = c.ask(&apply_req(&text));
    assert!(ok(&r), "{r}");
    assert_eq!(r["persisted"], true);
    assert_eq!(r["message"], "switching at the next tick");
    let hash = format!(
        "{:016x}",
        vscreen::operator::profile_file::content_hash(text.as_bytes())
    );
    assert_eq!(r["profile"]["hash"], hash.as_str());
    // the loop got exactly this profile, in SI
    let applied = f.state.applied.lock().unwrap().clone();
    assert_eq!(applied.len(), 1);
    assert_eq!(applied[0].name.as_str(), "speed-hold-4hz");
    // show returns the text byte for byte
    let r = c.ask(&json!({"cmd": "profile-show"}));
    assert_eq!(r["profile"]["toml"], text.as_str());
    // SAFETY: geteuid has no preconditions and cannot fail.
    assert_eq!(r["profile"]["applied_by_uid"], unsafe { libc::geteuid() });
    // saved whole, and restorable
    let restored = persist::load_active(
        &f.dir,
        &Limits::default(),
        reference_model().unwrap().as_ref(),
        &vscreen::control::stability::Judge::new(
            &vscreen::control::stability::SpeedLoop::reference(),
        ),
    )
    .unwrap()
    .unwrap();
    assert_eq!(restored.text, text);
    // the change log names the uid and the hash
    let log = std::fs::read_to_string(f.dir.join(persist::CHANGE_LOG_FILE)).unwrap();
    let last: Value = serde_json::from_str(log.lines().last().unwrap()).unwrap();
    // SAFETY: geteuid has no preconditions and cannot fail.
    assert_eq!(last["uid"], unsafe { libc::geteuid() });
    assert_eq!(last["hash"], hash.as_str());
    assert_eq!(last["change"], "profile-apply");
}

#[test]
fn refused_profile_leaves_the_running_one_untouched() {
    let f = start("refuse", |_| {});
    let good = profile_text("speed-hold.toml");
    let mut c = Conn::open(&f.socket());
    assert!(ok(&c.ask(&apply_req(&good))));
    let saved = std::fs::read(f.dir.join(persist::ACTIVE_PROFILE_FILE)).unwrap();

    // refused by the server's validation: file, line and field in the error
    let bad = good.replace("target_hz = 4.0", "target_hz = nan");
    let r = c.ask(&apply_req(&bad));
    assert!(!ok(&r));
    let err = r["message"].as_str().unwrap();
    assert!(
        err.contains("test.toml:12:") && err.contains("speed.target_hz"),
        "{err}"
    );

    // refused by the loop itself
    let loop_refuses = good.replace("name = \"speed-hold-4hz\"", "name = \"refuse-me\"");
    let r = c.ask(&apply_req(&loop_refuses));
    assert!(!ok(&r));
    assert!(
        r["message"].as_str().unwrap().contains("loop refused"),
        "{r}"
    );

    // the running profile, the saved file and the loop's profile are unchanged
    assert_eq!(f.state.applied.lock().unwrap().len(), 1);
    assert_eq!(
        c.ask(&json!({"cmd": "profile-show"}))["profile"]["toml"],
        good.as_str()
    );
    assert_eq!(
        std::fs::read(f.dir.join(persist::ACTIVE_PROFILE_FILE)).unwrap(),
        saved
    );
    // and the refusals are in the change log
    let log = std::fs::read_to_string(f.dir.join(persist::CHANGE_LOG_FILE)).unwrap();
    assert_eq!(
        log.lines().filter(|l| l.contains("\"ok\":false")).count(),
        2,
        "{log}"
    );
}

/// Issue 10 item 6: a live switch to a 5 Hz speed-hold with `kp = 3.0` (100x the
/// shipped gain) and `ramp_s = 0` faulted within a second, and so did kp = ki =
/// f64::MAX. The server refuses both, naming the gain and its bound for its loop, and
/// the running profile stays.
#[test]
fn gains_that_would_trip_the_screen_are_refused_naming_the_bound() {
    let f = start("gains", |_| {});
    let good = profile_text("speed-5hz.toml");
    let mut c = Conn::open(&f.socket());
    assert!(ok(&c.ask(&apply_req(&good))));
    let typo = good
        .replace("ramp_s = 3.0", "ramp_s = 0")
        .replace("kp_nm_per_rad_s = 0.02", "kp_nm_per_rad_s = 3.0");
    let max = good
        .replace(
            "kp_nm_per_rad_s = 0.02",
            "kp_nm_per_rad_s = 1.7976931348623157e308",
        )
        .replace(
            "ki_nm_per_rad = 0.2",
            "ki_nm_per_rad = 1.7976931348623157e308",
        );
    for (bad, what) in [(typo, "kp 3"), (max, "kp = ki = f64::MAX")] {
        assert_ne!(bad, good, "{what}: the replacement must apply");
        let r = c.ask(&apply_req(&bad));
        assert!(!ok(&r), "{what}: {r}");
        let err = r["message"].as_str().unwrap();
        for want in [
            "speed.kp_nm_per_rad_s",
            "above the bound",
            "1000 Hz loop",
            "J = ",
        ] {
            assert!(err.contains(want), "{what}: no {want:?} in {err}");
        }
    }
    assert_eq!(f.state.applied.lock().unwrap().len(), 1);
    assert_eq!(
        c.ask(&json!({"cmd": "profile-show"}))["profile"]["toml"],
        good.as_str()
    );
}

#[test]
fn live_switch_between_two_speed_profiles() {
    let f = start("switch", |_| {});
    let mut c = Conn::open(&f.socket());
    assert!(ok(&c.ask(&apply_req(&profile_text("speed-hold.toml")))));
    assert_eq!(c.ask(&json!({"cmd": "start"}))["message"], "arming");
    assert!(ok(&c.ask(&apply_req(&profile_text("speed-5hz.toml")))));
    let names: Vec<String> = f
        .state
        .applied
        .lock()
        .unwrap()
        .iter()
        .map(|p| p.name.to_string())
        .collect();
    assert_eq!(names, ["speed-hold-4hz", "speed-hold-5hz"]);
    assert_eq!(
        c.ask(&json!({"cmd": "status"}))["active_profile"]["name"],
        "speed-hold-5hz"
    );
}

#[test]
fn bad_requests_get_clear_errors_and_the_connection_lives_on() {
    let f = start("bad", |_| {});
    let mut c = Conn::open(&f.socket());
    let cases = [
        ("{not json", "malformed request"),
        ("[1,2]", "malformed request"),
        (
            "{\"version\":2,\"request\":{\"command\":\"status\"}}",
            "missing field `cmd`",
        ),
        (
            "{\"version\":2,\"request\":{\"cmd\":\"reboot\"}}",
            "unknown variant `reboot`",
        ),
        (
            "{\"version\":2,\"request\":{\"cmd\":\"status\",\"x\":1}}",
            "unknown field `x`",
        ),
        (
            "{\"version\":2,\"request\":{\"cmd\":\"profile-apply\"}}",
            "missing field `toml`",
        ),
        (
            "{\"version\":2,\"request\":{\"cmd\":\"profile-apply\",\"toml\":\"mode = 3\"}}",
            "profile refused",
        ),
        // issue 10 item 13: the second "cmd" used to win and run start
        (
            "{\"version\":2,\"request\":{\"cmd\":\"status\",\"cmd\":\"start\"}}",
            "duplicate field `cmd`",
        ),
        // the CLI from before protocol versions is told so
        ("{\"cmd\":\"stop\"}", "unversioned protocol"),
        (
            "{\"version\":3,\"request\":{\"cmd\":\"stop\"}}",
            "the client speaks protocol version 3",
        ),
    ];
    for (line, want) in cases {
        c.send_raw(&format!("{line}\n"));
        let r = c.read().expect("answered");
        assert!(!ok(&r), "{line}");
        assert!(r["message"].as_str().unwrap().contains(want), "{line}: {r}");
    }
    assert!(
        f.state.commands.lock().unwrap().is_empty(),
        "a refused request reached the loop"
    );
    // invalid UTF-8 is answered too
    c.w.write_all(b"\xff\xfe\n").unwrap();
    assert!(c.read().unwrap()["message"]
        .as_str()
        .unwrap()
        .contains("UTF-8"));
    assert!(ok(&c.ask(&json!({"cmd": "status"}))));
}

#[test]
fn a_line_over_64_kib_is_refused_and_the_connection_closed() {
    let f = start("long", |_| {});
    let mut c = Conn::open(&f.socket());
    let big = format!(
        "{{\"version\":2,\"request\":{{\"cmd\":\"profile-apply\",\"toml\":\"{}\"}}}}\n",
        "x".repeat(70 * 1024)
    );
    // the server may close before reading it all; a broken pipe here is fine
    let _ = c.w.write_all(big.as_bytes());
    let r = c.read().expect("a refusal before closing");
    assert!(
        r["message"].as_str().unwrap().contains("over 65536 bytes"),
        "{r}"
    );
    assert!(c.closed());
    // exactly 64 KiB of line is still served (here: refused as a profile, but answered)
    let mut c = Conn::open(&f.socket());
    let pad = 64 * 1024 - "{\"version\":2,\"request\":{\"cmd\":\"status\",\"\":\"\"}}".len();
    let line = format!(
        "{{\"version\":2,\"request\":{{\"cmd\":\"status\",\"{}\":\"\"}}}}\n",
        "k".repeat(pad)
    );
    c.send_raw(&line);
    assert!(c.read().unwrap()["message"]
        .as_str()
        .unwrap()
        .contains("unknown field"));
}

#[test]
fn idle_and_trickling_clients_are_dropped() {
    let f = start("idle", |_| {});
    let mut idle = Conn::open(&f.socket());
    let r = idle.read().expect("a timeout notice");
    assert!(
        r["message"]
            .as_str()
            .unwrap()
            .contains("no complete request"),
        "{r}"
    );
    assert!(idle.closed());
    // one byte every 100 ms never completes a line within the 400 ms timeout
    let mut slow = Conn::open(&f.socket());
    for b in b"{\"cmd\":" {
        if slow.w.write_all(&[*b]).is_err() {
            break;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    let r = slow.read().expect("a timeout notice");
    assert!(
        r["message"]
            .as_str()
            .unwrap()
            .contains("no complete request"),
        "{r}"
    );
    wait_until("both clients released", || f.server().clients() == 0);
}

#[test]
fn a_client_that_never_reads_is_dropped() {
    let f = start("noread", |_| {});
    let w = UnixStream::connect(f.socket()).unwrap();
    w.set_write_timeout(Some(Duration::from_secs(5))).unwrap();
    // requests whose replies fill the socket buffers; we never read them
    let req = "{\"version\":2,\"request\":{\"cmd\":\"status\"}}\n".repeat(512);
    for _ in 0..200 {
        if (&w).write_all(req.as_bytes()).is_err() {
            break; // the server gave up on us and closed
        }
        if f.server().clients() == 0 {
            break;
        }
    }
    wait_until("the non-reading client dropped", || {
        f.server().clients() == 0
    });
    // the server still serves others
    assert!(ok(&Conn::open(&f.socket()).ask(&json!({"cmd": "status"}))));
}

#[test]
fn extra_clients_over_the_limit_get_an_error() {
    let f = start("many", |c| c.io_timeout = Duration::from_secs(5));
    let mut held: Vec<Conn> = (0..4).map(|_| Conn::open(&f.socket())).collect();
    for c in &mut held {
        assert!(ok(&c.ask(&json!({"cmd": "status"}))));
    }
    let mut extra = Conn::open(&f.socket());
    let r = extra.read().expect("a refusal");
    assert!(
        r["message"]
            .as_str()
            .unwrap()
            .contains("too many clients (limit 4)"),
        "{r}"
    );
    assert!(extra.closed());
    drop(held.pop());
    wait_until("a slot freed", || f.server().clients() == 3);
    assert!(ok(&Conn::open(&f.socket()).ask(&json!({"cmd": "status"}))));
}

#[test]
fn a_stalled_loop_gets_a_timeout_answer_not_a_hang() {
    let f = start("stall", |_| {});
    f.state.stalled.store(true, Ordering::SeqCst);
    let mut c = Conn::open(&f.socket());
    let r = c.ask(&json!({"cmd": "start"}));
    assert!(!ok(&r));
    assert!(
        r["message"].as_str().unwrap().contains("did not answer"),
        "{r}"
    );
    // status does not need the loop's answer: still served
    assert!(ok(&c.ask(&json!({"cmd": "status"}))));
    // a reply that arrives late is not mistaken for the next request's
    f.state.stalled.store(false, Ordering::SeqCst);
    std::thread::sleep(Duration::from_millis(50));
    let r = c.ask(&json!({"cmd": "fault-reset"}));
    assert_eq!(r["message"], "no fault latched", "{r}");
}

#[test]
fn authorization_by_peer_credentials() {
    // SAFETY: geteuid and getegid have no preconditions and cannot fail.
    let (uid, gid) = unsafe { (libc::geteuid(), libc::getegid()) };
    let other_gid = gid.wrapping_add(4242);
    // not privileged, not in the status group: nothing allowed
    let f = start("auth1", |c| {
        c.access = AccessPolicy {
            privileged_uids: vec![],
            status_gid: Some(other_gid),
            operator_gid: None,
        }
    });
    // issue 10 item 1: refused at accept, before it has sent anything (so it
    // cannot hold a slot): one refusal line, then the connection is closed
    let mut c = Conn::open(&f.socket());
    let r = c.read().expect("a refusal at accept");
    assert_eq!(r["reason"], "not-authorized", "{r}");
    assert!(
        r["message"]
            .as_str()
            .unwrap()
            .contains(&format!("uid {uid} may not read status")),
        "{r}"
    );
    assert!(c.closed());
    assert_eq!(f.server().clients(), 0);
    assert_eq!(f.server().pool_threads(), 0, "a stranger got a thread");
    assert!(f.state.applied.lock().unwrap().is_empty());
    // issue 10 item 2: refusals are not changes; nothing in the change log
    assert!(!f.dir.join(persist::CHANGE_LOG_FILE).exists());
    drop(f);
    // in the status group: may read, may not change
    let f = start("auth2", |c| {
        c.access = AccessPolicy {
            privileged_uids: vec![],
            status_gid: Some(gid),
            operator_gid: Some(other_gid),
        }
    });
    let mut c = Conn::open(&f.socket());
    assert!(ok(&c.ask(&json!({"cmd": "status"}))));
    assert!(ok(&c.ask(&json!({"cmd": "profile-show"}))));
    for cmd in ["start", "stop", "fault-reset"] {
        let r = c.ask(&json!({"cmd": cmd}));
        assert!(
            r["message"].as_str().unwrap().contains("may not change"),
            "{cmd}: {r}"
        );
    }
    assert!(
        f.state.commands.lock().unwrap().is_empty(),
        "the loop saw a refused command"
    );
    assert!(!f.dir.join(persist::CHANGE_LOG_FILE).exists());
    drop(f);
    // in the operator group: may change
    let f = start("auth3", |c| {
        c.access = AccessPolicy {
            privileged_uids: vec![],
            status_gid: Some(other_gid),
            operator_gid: Some(gid),
        }
    });
    let mut c = Conn::open(&f.socket());
    assert!(ok(&c.ask(&json!({"cmd": "start"}))));
    assert!(ok(&c.ask(&json!({"cmd": "status"}))));
}

/// The real thing: a client process running as another user (nobody) is
/// refused changes, while root is allowed. Needs root to switch uid.
#[test]
fn another_user_is_refused_through_the_cli() {
    if support::require(
        support::is_root(),
        "needs root to run the client as another uid (.ci/run runs as root)",
    )
    .is_err()
    {
        return;
    }
    let f = start("cli", |c| {
        c.access = AccessPolicy {
            privileged_uids: vec![0],
            status_gid: None,
            operator_gid: None,
        }
    });
    // A copy of the binary in a directory anyone may enter, so that uid 65534 can run
    // it wherever the checkout lives (a CI checkout under /root is not traversable).
    let exe_dir = std::env::temp_dir().join(format!("vscreen-cli-uid-{}", std::process::id()));
    std::fs::create_dir_all(&exe_dir).unwrap();
    let exe_copy = exe_dir.join("vscreen");
    std::fs::copy(env!("CARGO_BIN_EXE_vscreen"), &exe_copy).unwrap();
    {
        use std::os::unix::fs::PermissionsExt;
        for p in [&exe_dir, &exe_copy] {
            std::fs::set_permissions(p, std::fs::Permissions::from_mode(0o755)).unwrap();
        }
    }
    let exe = exe_copy.to_str().unwrap();
    let sock = f.socket();
    let run_as = |uid: Option<u32>, args: &[&str]| {
        use std::os::unix::process::CommandExt;
        let mut cmd = std::process::Command::new(exe);
        cmd.args(args)
            .arg("--socket")
            .arg(&sock)
            .env_remove("RUST_BACKTRACE")
            .env_remove("RUST_LIB_BACKTRACE");
        if let Some(u) = uid {
            cmd.uid(u).gid(65534);
        }
        cmd.output().unwrap()
    };
    // nobody must be able to execute the copy (not so if the temp dir is mounted noexec)
    let probe = {
        use std::os::unix::process::CommandExt;
        std::process::Command::new(exe)
            .arg("--version")
            .uid(65534)
            .gid(65534)
            .output()
    };
    let runnable = matches!(&probe, Ok(o) if o.status.success());
    if support::require(
        runnable,
        &format!(
            "uid 65534 cannot run {exe} here ({probe:?}): the temp dir must allow others to \
             execute (the policy itself is covered by authorization_by_peer_credentials)"
        ),
    )
    .is_err()
    {
        return;
    }
    let out = run_as(Some(65534), &["start"]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("uid 65534 may not change"), "{err}");
    let out = run_as(Some(65534), &["status"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let shown = String::from_utf8_lossy(&out.stdout);
    assert!(
        shown.contains("state:     running") && shown.contains("profile:   none active"),
        "{shown}"
    );
    let file = Path::new(env!("CARGO_MANIFEST_DIR")).join("profiles/speed-5hz.toml");
    let out = run_as(None, &["profile", "apply", file.to_str().unwrap()]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(String::from_utf8_lossy(&out.stdout).contains("speed-hold-5hz"));
    let out = run_as(Some(65534), &["profile", "show"]);
    assert!(String::from_utf8_lossy(&out.stdout).contains("target_hz = 5.0"));
    let log = std::fs::read_to_string(f.dir.join(persist::CHANGE_LOG_FILE)).unwrap();
    assert!(
        log.lines()
            .any(|l| l.contains("\"uid\":0") && l.contains("\"ok\":true")),
        "{log}"
    );
    let _ = std::fs::remove_dir_all(&exe_dir);
}

#[test]
fn restart_restores_the_saved_profile_and_autostarts() {
    let dir = temp_dir("restore");
    let text = profile_text("speed-5hz.toml");
    persist::save_active(&dir, &text).unwrap();
    let state = Arc::new(FakeLoopState::default());
    let mut cfg = config(&dir);
    cfg.autostart = true;
    let server = spawn(cfg, fake_loop(Arc::clone(&state))).unwrap();
    assert_eq!(
        state.applied.lock().unwrap()[0].name.as_str(),
        "speed-hold-5hz"
    );
    assert_eq!(*state.commands.lock().unwrap(), ["apply", "start"]);
    let shown = server.active_profile().unwrap();
    assert_eq!(shown.toml, text);
    assert_eq!(shown.applied_by_uid, None);
    let f = Fixture {
        dir,
        state,
        server: Some(server),
    };
    drop(f);
}

#[test]
fn restart_with_a_torn_file_starts_idle_without_a_profile() {
    let dir = temp_dir("torn");
    let text = profile_text("speed-5hz.toml");
    let data = persist::encode(&text).unwrap();
    std::fs::write(
        dir.join(persist::ACTIVE_PROFILE_FILE),
        &data.as_bytes()[..data.len() / 2],
    )
    .unwrap();
    let state = Arc::new(FakeLoopState::default());
    let mut cfg = config(&dir);
    cfg.autostart = true;
    let server = spawn(cfg, fake_loop(Arc::clone(&state))).unwrap();
    assert!(server.active_profile().is_none());
    assert!(
        state.commands.lock().unwrap().is_empty(),
        "nothing applied, no autostart"
    );
    let f = Fixture {
        dir,
        state,
        server: Some(server),
    };
    drop(f);
}

#[test]
fn a_stale_socket_is_replaced_and_a_live_one_is_not() {
    let f = start("stale", |_| {});
    // a second server on the same path refuses to steal it
    let state = Arc::new(FakeLoopState::default());
    let err = spawn(config(&f.dir), fake_loop(state))
        .err()
        .expect("refused");
    assert!(err.to_string().contains("already listening"), "{err}");
    // a socket file nobody listens on is replaced
    let dir = temp_dir("stale2");
    let path = dir.join("control.sock");
    drop(std::os::unix::net::UnixListener::bind(&path).unwrap());
    let state = Arc::new(FakeLoopState::default());
    let server = spawn(config(&dir), fake_loop(Arc::clone(&state))).unwrap();
    assert!(ok(&Conn::open(&path).ask(&json!({"cmd": "status"}))));
    drop(Fixture {
        dir: dir.clone(),
        state,
        server: Some(server),
    });
    // a regular file in the way is never deleted
    let dir = temp_dir("stale3");
    std::fs::write(dir.join("control.sock"), b"not a socket").unwrap();
    let err = spawn(config(&dir), fake_loop(Arc::new(FakeLoopState::default())))
        .err()
        .expect("refused");
    assert!(err.to_string().contains("not a socket"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn the_default_profile_applies_only_when_nothing_was_saved() {
    let default = Path::new(env!("CARGO_MANIFEST_DIR")).join("profiles/speed-hold.toml");
    // nothing saved: the default profile is applied (and not claimed as saved)
    let dir = temp_dir("default");
    let state = Arc::new(FakeLoopState::default());
    let mut cfg = config(&dir);
    cfg.default_profile = Some(default.clone());
    let server = spawn(cfg, fake_loop(Arc::clone(&state))).unwrap();
    assert_eq!(server.active_profile().unwrap().name, "speed-hold-4hz");
    assert!(!dir.join(persist::ACTIVE_PROFILE_FILE).exists());
    drop(Fixture {
        dir,
        state,
        server: Some(server),
    });
    // a torn saved file: Idle without a profile, the default is not substituted
    let dir = temp_dir("default-torn");
    std::fs::write(dir.join(persist::ACTIVE_PROFILE_FILE), b"name = \"half").unwrap();
    let state = Arc::new(FakeLoopState::default());
    let mut cfg = config(&dir);
    cfg.default_profile = Some(default);
    let server = spawn(cfg, fake_loop(Arc::clone(&state))).unwrap();
    assert!(server.active_profile().is_none());
    assert!(state.applied.lock().unwrap().is_empty());
    drop(Fixture {
        dir,
        state,
        server: Some(server),
    });
}

#[test]
fn server_config_from_the_daemon_config_resolves_groups() {
    use vscreen::config::DaemonConfig;
    let text =
        "[operator]\nsocket_path = \"/tmp/x.sock\"\nstatus_group = \"root\"\nautostart = true\n";
    let d = DaemonConfig::from_toml_str("vscreen.toml", text).unwrap();
    let s = ServerConfig::from_daemon(&d, reference_model().unwrap()).unwrap();
    assert_eq!(s.access.status_gid, Some(0));
    assert_eq!(s.access.operator_gid, None);
    assert_eq!(s.socket_path, Path::new("/tmp/x.sock"));
    assert!(s.autostart);
    let d = DaemonConfig::from_toml_str(
        "t",
        "[operator]\noperator_group = \"no-such-group-vscreen\"\n",
    )
    .unwrap();
    let e = ServerConfig::from_daemon(&d, reference_model().unwrap())
        .err()
        .unwrap();
    assert!(
        e.to_string()
            .contains("operator.operator_group = \"no-such-group-vscreen\": no such group"),
        "{e}"
    );
}

/// Regression guard for the client threads' small stacks: the deepest JSON
/// and TOML nesting a 64 KiB line can carry is refused by the parsers' depth
/// limits, on the client thread's stack, without overflowing it.
#[test]
fn deeply_nested_input_is_refused_not_a_crash() {
    let f = start("deep", |_| {});
    let mut c = Conn::open(&f.socket());
    let n = 30_000;
    let json_bomb = format!(
        // buffered whole before the tag is looked at: the deepest parse
        "{{\"version\":2,\"request\":{{\"cmd\":\"status\",\"x\":{}{}}}}}\n",
        "[".repeat(n),
        "]".repeat(n)
    );
    c.send_raw(&json_bomb);
    let r = c.read().unwrap();
    assert!(
        r["message"]
            .as_str()
            .unwrap()
            .contains("recursion limit exceeded"),
        "{r}"
    );
    for toml in [
        format!(
            "name = \"x\"\nmode = \"constant\"\nramp_s = 1\nx = {}{}\n",
            "[".repeat(n / 2),
            "]".repeat(n / 2)
        ),
        // under the one profile size limit, still far past toml's depth limit
        format!("a = {}1{}\n", "{ b = ".repeat(4000), " }".repeat(4000)),
    ] {
        let r = c.ask(&json!({"cmd": "profile-apply", "toml": toml, "file": "deep\ntoml"}));
        let err = r["message"].as_str().unwrap();
        assert!(err.contains("recurs"), "{err}");
        assert!(err.starts_with("profile refused:\ndeep?toml:"), "{err}");
    }
    assert!(ok(&c.ask(&json!({"cmd": "status"}))));
}

#[test]
fn shutdown_does_not_depend_on_the_socket_file() {
    let mut f = start("gone", |_| {});
    // someone removed the socket file; shutdown must still return promptly
    std::fs::remove_file(f.socket()).unwrap();
    let t0 = Instant::now();
    f.server.take().unwrap().shutdown();
    assert!(
        t0.elapsed() < Duration::from_secs(5),
        "shutdown hung for {:?}",
        t0.elapsed()
    );
}

/// Found by the VM test: run by hand (no systemd RuntimeDirectory=), the daemon
/// found no /run/vscreen and came up without its control socket. The server now
/// makes the socket's directory.
#[test]
fn the_socket_directory_is_created_when_missing() {
    let f = start("mkdir", |cfg| {
        cfg.socket_path = cfg.state_dir.join("run/vscreen/control.sock");
    });
    let sock = f.dir.join("run/vscreen/control.sock");
    let mut c = Conn::open(&sock);
    let r = c.ask(&json!({"cmd": "status"}));
    assert!(ok(&r), "{r}");
}
