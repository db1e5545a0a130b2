//! The operators' side against the real controller: the control socket server
//! in front of the daemon's `Controller` and the virtual prototype in
//! simulated time (`daemon::sim::SimRig`), stepped by a thread as fast as it
//! goes. An operator applies the default speed-hold profile, starts, switches
//! live to the second speed profile, has a bad profile refused, and stops,
//! all through the socket, and reads the result in `status`; after a restart
//! the last acknowledged profile is back, Idle.

use std::io::{BufRead, BufReader, Write};
use std::os::unix::net::UnixStream;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use crossbeam_channel::bounded;
use serde_json::{json, Value};
use vscreen::app::startup::attach;
use vscreen::daemon::controller::Links;
use vscreen::daemon::handoff::{LoopReply, LoopRequest};
use vscreen::daemon::sim::{daemon_config_for_sim, plant_config_for_daemon, SimRig};
use vscreen::daemon::status::StatusCell;
use vscreen::operator::profile_file::content_hash;

fn profile(name: &str) -> String {
    std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("profiles")
            .join(name),
    )
    .unwrap()
}

fn ask(sock: &Path, req: &Value) -> Value {
    let mut s = UnixStream::connect(sock).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    let req = json!({"version": vscreen::protocol::PROTOCOL_VERSION, "request": req});
    s.write_all(format!("{req}\n").as_bytes()).unwrap();
    let mut line = String::new();
    BufReader::new(s).read_line(&mut line).unwrap();
    vscreen::protocol::decode_reply(line.trim_end()).expect("a typed reply");
    let v: Value = serde_json::from_str(&line).unwrap();
    v["reply"].clone()
}

/// True for an answer that is not a refusal.
fn ok(r: &Value) -> bool {
    r["kind"].is_string() && r["kind"] != "refused"
}

fn hex(h: u64) -> String {
    format!("{h:016x}")
}

/// Polls `status` until `pred` holds (a wall-clock bound for a loaded machine;
/// the rig runs far faster than real time).
fn wait_status(sock: &Path, what: &str, pred: impl Fn(&Value) -> bool) -> Value {
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        let r = ask(sock, &json!({"cmd": "status"}));
        if pred(&r["status"]) {
            return r;
        }
        assert!(
            Instant::now() < deadline,
            "timed out waiting for {what}; last status {r}"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Running, the ramp done (the speed reference at the target), and the crank
/// within `tol_hz` of it.
fn held(s: &Value, target_hz: f64, tol_hz: f64) -> bool {
    let reference_hz = s["speed_ref_rad_s"]
        .as_f64()
        .map(|w| w / std::f64::consts::TAU);
    s["state"] == "running"
        && reference_hz.is_some_and(|r| (r - target_hz).abs() < 1e-6)
        && s["crank_hz"]
            .as_f64()
            .is_some_and(|f| (f - target_hz).abs() < tol_hz)
}

/// The rig on its own thread, published through `status`, answering on the
/// hand-off channels; stepped until `quit`.
fn start_rig(
    cfg: &vscreen::config::DaemonConfig,
    quit: &Arc<AtomicBool>,
) -> (std::thread::JoinHandle<()>, LoopParts) {
    let (req_tx, req_rx) = bounded::<LoopRequest>(4);
    let (rep_tx, rep_rx) = bounded::<LoopReply>(4);
    let status = Arc::new(StatusCell::new());
    let (cfg, st, quit) = (cfg.clone(), Arc::clone(&status), Arc::clone(quit));
    let t = std::thread::spawn(move || {
        let links = Links {
            requests: Some(req_rx),
            replies: Some(rep_tx),
            status: Some(st),
            events: None,
        };
        let mut rig = SimRig::new(
            &cfg,
            plant_config_for_daemon(),
            vscreen_plant::FaultPlan::none(),
            links,
        )
        .unwrap();
        while !quit.load(Ordering::SeqCst) {
            for _ in 0..100 {
                rig.step();
            }
            // as fast as it goes: simulated time runs far ahead of the wall
            // clock, so the server's 1 s loop timeout is never in question
            std::thread::yield_now();
        }
    });
    (
        t,
        LoopParts {
            requests: req_tx,
            replies: rep_rx,
            status,
        },
    )
}

struct LoopParts {
    requests: crossbeam_channel::Sender<LoopRequest>,
    replies: crossbeam_channel::Receiver<LoopReply>,
    status: Arc<StatusCell>,
}

#[test]
fn operator_drives_the_real_controller_through_the_socket() {
    let dir = std::env::temp_dir().join(format!("vscreen-live-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let sock: PathBuf = dir.join("control.sock");
    let mut cfg = daemon_config_for_sim(1000);
    cfg.operator.socket_path = sock.clone();
    cfg.operator.state_dir = dir.clone();

    let quit = Arc::new(AtomicBool::new(false));
    let (rig, parts) = start_rig(&cfg, &quit);
    // the start-up sequence `vscreen run` uses once its loop runs (no NOTIFY_SOCKET here: READY is a no-op)
    let side = attach(&cfg, parts.requests, parts.replies, parts.status).unwrap();
    assert!(side.watchdog.is_none(), "no WATCHDOG_USEC, no feeder");

    // apply while idle: stored for the next start
    let hold = profile("speed-hold.toml");
    let r = ask(
        &sock,
        &json!({"cmd": "profile-apply", "toml": hold, "file": "speed-hold.toml"}),
    );
    assert!(ok(&r), "{r}");
    assert!(r["message"].as_str().unwrap().contains("next start"), "{r}");
    let r = ask(&sock, &json!({"cmd": "start"}));
    assert!(ok(&r), "{r}");

    // the loop reports the profile's content hash as the server computed it
    let running = wait_status(&sock, "4 Hz held", |s| held(s, 4.0, 0.04));
    assert_eq!(running["status"]["profile_name"], "speed-hold-4hz");
    assert_eq!(
        running["status"]["profile_hash"],
        hex(content_hash(hold.as_bytes()))
    );
    assert_eq!(running["active_profile"]["name"], "speed-hold-4hz");
    // what an operator sees: `vscreen status`, human form
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_vscreen"))
        .args(["status", "--socket"])
        .arg(&sock)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let shown = String::from_utf8_lossy(&out.stdout);
    eprintln!("vscreen status:\n{shown}");
    for want in [
        "state:     running (latched fault: none)",
        "profile:   \"speed-hold-4hz\"",
        "crank:     ",
        "target 4.000 Hz",
        "platform:  z ",
        "loop:      ",
    ] {
        assert!(shown.contains(want), "missing {want:?} in:\n{shown}");
    }
    // the crank frequency is a mean over the last turn: just after the ramp it may
    // read 3.99x, so compare as a number with the hold tolerance, not as text.
    let crank_hz: f64 = shown
        .lines()
        .find_map(|l| l.strip_prefix("crank:"))
        .and_then(|rest| rest.split_whitespace().next())
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no crank frequency in:\n{shown}"));
    assert!(
        (crank_hz - 4.0).abs() < 0.04,
        "crank {crank_hz} Hz in:\n{shown}"
    );

    // a live switch to 5 Hz, bumpless, without leaving Running
    let fast = profile("speed-5hz.toml");
    let r = ask(&sock, &json!({"cmd": "profile-apply", "toml": fast}));
    assert!(ok(&r), "{r}");
    assert!(r["message"].as_str().unwrap().contains("bumplessly"), "{r}");
    wait_status(&sock, "5 Hz held", |s| held(s, 5.0, 0.05));

    // a profile above the daemon's limits is refused; 5 Hz keeps running
    let wide = fast.replace("torque_nm = 0.45", "torque_nm = 5.0");
    let r = ask(&sock, &json!({"cmd": "profile-apply", "toml": wide}));
    assert!(!ok(&r));
    assert!(
        r["message"]
            .as_str()
            .unwrap()
            .contains("above the daemon's limit"),
        "{r}"
    );
    let s = ask(&sock, &json!({"cmd": "status"}));
    assert_eq!(
        s["status"]["profile_hash"],
        hex(content_hash(fast.as_bytes()))
    );
    assert_eq!(s["status"]["state"], "running");
    assert_eq!(s["status"]["fault"], Value::Null);

    // stop: ramps to rest and idles
    assert!(ok(&ask(&sock, &json!({"cmd": "stop"}))));
    wait_status(&sock, "idle at rest", |s| s["state"] == "idle");
    assert_eq!(
        ask(&sock, &json!({"cmd": "profile-show"}))["profile"]["toml"],
        fast.as_str()
    );

    // restart the daemon: a fresh loop gets the last acknowledged profile back, Idle
    side.shutdown();
    quit.store(true, Ordering::SeqCst);
    rig.join().unwrap();
    let quit = Arc::new(AtomicBool::new(false));
    let (rig, parts) = start_rig(&cfg, &quit);
    let side = attach(&cfg, parts.requests, parts.replies, parts.status).unwrap();
    let s = wait_status(&sock, "the restored profile", |s| {
        s["profile_name"] == "speed-hold-5hz"
    });
    assert_eq!(s["status"]["state"], "idle", "no autostart configured");
    assert_eq!(
        s["status"]["profile_hash"],
        hex(content_hash(fast.as_bytes()))
    );
    assert_eq!(s["active_profile"]["applied_by_uid"], Value::Null);

    side.shutdown();
    quit.store(true, Ordering::SeqCst);
    rig.join().unwrap();
    let _ = std::fs::remove_dir_all(&dir);
}

/// Issue 12 item 3: the identification excitation is a profile like any other:
/// applied through the socket, its speed reference visits the steps' targets in
/// order, it ends holding the last one, `profile-show` gives its file back, and a
/// stop idles the axis.
#[test]
fn the_identify_sequence_is_applied_and_run_through_the_socket() {
    let dir = std::env::temp_dir().join(format!("vscreen-live-seq-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let sock: PathBuf = dir.join("control.sock");
    let mut cfg = daemon_config_for_sim(1000);
    cfg.operator.socket_path = sock.clone();
    cfg.operator.state_dir = dir.clone();
    let quit = Arc::new(AtomicBool::new(false));
    let (rig, parts) = start_rig(&cfg, &quit);
    let side = attach(&cfg, parts.requests, parts.replies, parts.status).unwrap();

    let text = profile("identify.toml");
    let r = ask(
        &sock,
        &json!({"cmd": "profile-apply", "toml": text, "file": "identify.toml"}),
    );
    assert!(ok(&r), "{r}");
    assert!(ok(&ask(&sock, &json!({"cmd": "start"}))));
    // The step targets in the file's order; the reference passes through each
    // (held 2 s of simulated time: many status polls at any host load).
    let targets = [1.0, 4.5, 2.0, 5.0, 1.5, 3.5, 2.5, 3.0];
    for (i, hz) in targets.iter().enumerate() {
        wait_status(&sock, &format!("step {i}: reference at {hz} Hz"), |s| {
            s["state"] == "running"
                && s["profile_name"] == "identify"
                && s["speed_ref_rad_s"]
                    .as_f64()
                    .is_some_and(|w| (w / std::f64::consts::TAU - hz).abs() < 1e-6)
        });
    }
    // then the last target is held, by the same speed loop
    wait_status(&sock, "3 Hz held at the end", |s| held(s, 3.0, 0.05));
    assert_eq!(
        ask(&sock, &json!({"cmd": "profile-show"}))["profile"]["toml"],
        text.as_str()
    );
    assert!(ok(&ask(&sock, &json!({"cmd": "stop"}))));
    let s = wait_status(&sock, "idle at rest", |s| s["state"] == "idle");
    assert_eq!(s["status"]["fault"], Value::Null, "{s}");
    side.shutdown();
    quit.store(true, Ordering::SeqCst);
    rig.join().unwrap();
    let _ = std::fs::remove_dir_all(&dir);
}
