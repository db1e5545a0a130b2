//! The operators' page over HTTP against the real controller: the daemon's
//! control socket in front of the `Controller` and the virtual prototype in
//! simulated time (as `tests/operator_live.rs`), and `vscreen hmi` started
//! in-process on a free port. Viewing needs nothing; changes need a login and
//! the session's CSRF token; every change reaches the daemon's change record
//! with the HMI user's name; a bad profile upload is refused with the located
//! message `profile check` gives. (The same page in a real browser, and a real
//! Prometheus scraping it: `tests/hmi/run.sh`.)

use std::io::{BufRead, BufReader};
use std::os::unix::fs::PermissionsExt;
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

struct Rig {
    quit: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Drop for Rig {
    fn drop(&mut self) {
        self.quit.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// The daemon's loop in simulated time, paced at about 2x real time so the
/// page sees a screen that moves at a believable rate.
fn start_daemon(dir: &Path) -> (Rig, vscreen::app::startup::OperatorSide, PathBuf) {
    let sock = dir.join("control.sock");
    let mut cfg = daemon_config_for_sim(1000);
    cfg.operator.socket_path = sock.clone();
    cfg.operator.state_dir = dir.join("state");
    std::fs::create_dir_all(&cfg.operator.state_dir).unwrap();
    let (req_tx, req_rx) = bounded::<LoopRequest>(4);
    let (rep_tx, rep_rx) = bounded::<LoopReply>(4);
    let status = Arc::new(StatusCell::new());
    let quit = Arc::new(AtomicBool::new(false));
    let (c2, st, q) = (cfg.clone(), Arc::clone(&status), Arc::clone(&quit));
    let thread = std::thread::spawn(move || {
        let links = Links {
            requests: Some(req_rx),
            replies: Some(rep_tx),
            status: Some(st),
            events: None,
        };
        let mut rig = SimRig::new(
            &c2,
            plant_config_for_daemon(),
            vscreen_plant::FaultPlan::none(),
            links,
        )
        .unwrap();
        while !q.load(Ordering::SeqCst) {
            for _ in 0..20 {
                rig.step();
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    });
    let side = attach(&cfg, req_tx, rep_rx, status).unwrap();
    (
        Rig {
            quit,
            thread: Some(thread),
        },
        side,
        sock,
    )
}

fn agent() -> ureq::Agent {
    ureq::Agent::config_builder()
        .http_status_as_error(false)
        .build()
        .into()
}

fn get(a: &ureq::Agent, url: &str) -> (u16, String) {
    let mut r = a.get(url).call().unwrap();
    (r.status().as_u16(), r.body_mut().read_to_string().unwrap())
}

fn post(
    a: &ureq::Agent,
    url: &str,
    cookie: Option<&str>,
    csrf: Option<&str>,
    body: &Value,
) -> (u16, Value, Option<String>) {
    let mut req = a.post(url).header("content-type", "application/json");
    if let Some(c) = cookie {
        req = req.header("cookie", &format!("vscreen_session={c}"));
    }
    if let Some(t) = csrf {
        req = req.header("x-csrf-token", t);
    }
    let mut r = req.send(body.to_string()).unwrap();
    let set_cookie = r
        .headers()
        .get("set-cookie")
        .and_then(|v| v.to_str().ok())
        .map(str::to_string);
    let code = r.status().as_u16();
    let text = r.body_mut().read_to_string().unwrap();
    (
        code,
        serde_json::from_str(&text).unwrap_or(json!({ "raw": text })),
        set_cookie,
    )
}

fn wait_until(what: &str, mut pred: impl FnMut() -> bool) {
    let deadline = Instant::now() + Duration::from_secs(60);
    while !pred() {
        assert!(Instant::now() < deadline, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn status(a: &ureq::Agent, base: &str) -> Value {
    serde_json::from_str(&get(a, &format!("{base}/api/status")).1).unwrap()
}

#[test]
fn operator_runs_the_screen_from_the_page() {
    let dir = std::env::temp_dir().join(format!("vscreen-hmi-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let (_rig, side, sock) = start_daemon(&dir);

    let users = dir.join("hmi-users");
    let hash = vscreen::hmi::auth::hash_password("s3cret-pass").unwrap();
    std::fs::write(&users, format!("alice:{hash}\n")).unwrap();
    std::fs::set_permissions(&users, std::fs::Permissions::from_mode(0o640)).unwrap();
    let hmi = vscreen::hmi::start(&vscreen::hmi::Args {
        socket: sock.clone(),
        listen: "127.0.0.1:0".parse().unwrap(),
        users,
        profiles_dir: Path::new(env!("CARGO_MANIFEST_DIR")).join("profiles"),
        config: dir.join("no-such-config.toml"),
    })
    .unwrap();
    let base = format!("http://{}", hmi.addr);
    let a = agent();

    // the page, its assets, and the marked live fields
    let (code, page) = get(&a, &format!("{base}/"));
    assert_eq!(code, 200);
    assert!(page.contains("data-field=\"crank_hz\""));
    let (code, js) = get(&a, &format!("{base}/assets/uPlot.iife.min.js"));
    assert_eq!(code, 200);
    assert!(js.len() > 40_000, "uPlot is served whole");
    assert_eq!(get(&a, &format!("{base}/assets/../Cargo.toml")).0, 404);

    wait_until("the HMI to see the daemon", || {
        status(&a, &base)["up"] == true
    });
    let s = status(&a, &base);
    assert_eq!(s["status"]["state"], "idle");

    // a change without a login is refused, and nothing happens
    let (code, r, _) = post(
        &a,
        &format!("{base}/api/command/start"),
        None,
        None,
        &json!({}),
    );
    assert_eq!(code, 401, "{r}");
    assert!(r["message"].as_str().unwrap().contains("log in"));
    // a wrong password is refused
    let (code, _, cookie) = post(
        &a,
        &format!("{base}/api/login"),
        None,
        None,
        &json!({"user": "alice", "password": "wrong"}),
    );
    assert_eq!(code, 401);
    assert!(cookie.is_none());
    // log in
    let (code, r, cookie) = post(
        &a,
        &format!("{base}/api/login"),
        None,
        None,
        &json!({"user": "alice", "password": "s3cret-pass"}),
    );
    assert_eq!(code, 200, "{r}");
    let cookie = cookie.expect("a session cookie");
    assert!(
        cookie.contains("HttpOnly") && cookie.contains("SameSite=Strict"),
        "{cookie}"
    );
    let session = cookie
        .split(';')
        .next()
        .unwrap()
        .strip_prefix("vscreen_session=")
        .unwrap()
        .to_string();
    let csrf = r["csrf"].as_str().unwrap().to_string();
    // the session without its CSRF token is not enough (another site's form post)
    let (code, _, _) = post(
        &a,
        &format!("{base}/api/command/start"),
        Some(&session),
        None,
        &json!({}),
    );
    assert_eq!(code, 403);
    let (code, _, _) = post(
        &a,
        &format!("{base}/api/command/start"),
        Some(&session),
        Some(&"0".repeat(64)),
        &json!({}),
    );
    assert_eq!(code, 403);
    assert_eq!(
        status(&a, &base)["status"]["state"],
        "idle",
        "refusals changed nothing"
    );

    // apply a shipped profile from the directory, then start
    let (code, r, _) = post(
        &a,
        &format!("{base}/api/profile/apply"),
        Some(&session),
        Some(&csrf),
        &json!({"name": "speed-hold.toml"}),
    );
    assert_eq!(code, 200, "{r}");
    let (code, r, _) = post(
        &a,
        &format!("{base}/api/command/start"),
        Some(&session),
        Some(&csrf),
        &json!({}),
    );
    assert_eq!(code, 200, "{r}");
    wait_until("running at the profile's 4 Hz", || {
        let s = status(&a, &base);
        s["status"]["state"] == "running"
            && s["status"]["crank_hz"]
                .as_f64()
                .is_some_and(|f| (f - 4.0).abs() < 0.2)
    });

    // /metrics shows the running screen
    let (code, m) = get(&a, &format!("{base}/metrics"));
    assert_eq!(code, 200);
    let metric = |name: &str| -> f64 {
        m.lines()
            .find(|l| l.starts_with(&format!("{name} ")))
            .and_then(|l| l.rsplit_once(' '))
            .and_then(|(_, v)| v.parse().ok())
            .unwrap_or_else(|| panic!("{name} not in\n{m}"))
    };
    assert_eq!(metric("vscreen_up"), 1.0);
    assert_eq!(metric("vscreen_state{state=\"running\"}"), 1.0);
    assert!((metric("vscreen_crank_hz") - 4.0).abs() < 0.2);
    assert!(metric("vscreen_ticks_total") > 0.0);
    assert!(metric("vscreen_frames_total{dir=\"tx\"}") > 0.0);
    assert_eq!(
        metric("vscreen_loop_jitter_seconds_bucket{le=\"+Inf\"}"),
        metric("vscreen_loop_jitter_seconds_count")
    );

    // /events: live updates with the status moving on and the plot's history
    let mut r = a.get(&format!("{base}/events")).call().unwrap();
    assert_eq!(
        r.headers().get("content-type").unwrap().to_str().unwrap(),
        "text/event-stream"
    );
    let mut lines = BufReader::new(r.body_mut().as_reader()).lines();
    let mut ticks = Vec::new();
    let t0 = Instant::now();
    while ticks.len() < 20 {
        let line = lines.next().expect("the stream goes on").unwrap();
        if let Some(data) = line.strip_prefix("data: ") {
            let v: Value = serde_json::from_str(data).unwrap();
            ticks.push(v["status"]["ticks"].as_u64().unwrap());
            assert!(v["history"]["z_mm"].as_array().unwrap().len() > 1);
        }
    }
    let rate_hz = 19.0 / t0.elapsed().as_secs_f64();
    eprintln!(
        "/events: 20 updates at {rate_hz:.1} Hz (poll rate {} Hz)",
        vscreen::hmi::POLL_HZ
    );
    assert!(
        ticks.windows(2).all(|w| w[1] >= w[0]) && ticks.last() > ticks.first(),
        "the loop's tick count moves on in the live updates: {ticks:?}"
    );
    drop(lines);

    // a bad upload is refused with the located message, and 4 Hz runs on
    let (code, r, _) = post(
        &a,
        &format!("{base}/api/profile/apply"),
        Some(&session),
        Some(&csrf),
        &json!({"toml": "name = \"x\"\nmode = \"speed\"\nramp_s = 1\n[speed]\ntarget_hz = 50\n", "file": "typo.toml"}),
    );
    assert_eq!(code, 422, "{r}");
    let msg = r["message"].as_str().unwrap();
    assert!(msg.starts_with("typo.toml:"), "{msg}");
    assert_eq!(status(&a, &base)["status"]["state"], "running");

    // stop
    let (code, r, _) = post(
        &a,
        &format!("{base}/api/command/stop"),
        Some(&session),
        Some(&csrf),
        &json!({}),
    );
    assert_eq!(code, 200, "{r}");
    wait_until("idle", || status(&a, &base)["status"]["state"] == "idle");

    // the daemon's change record names the HMI user for each change
    let log = std::fs::read_to_string(dir.join("state").join("changes.log")).unwrap();
    let by_alice: Vec<Value> = log
        .lines()
        .map(|l| serde_json::from_str::<Value>(l).unwrap())
        .filter(|v| v["on_behalf_of"] == "alice")
        .collect();
    let whats: Vec<&str> = by_alice
        .iter()
        .filter_map(|v| v["change"].as_str())
        .collect();
    for w in ["profile-apply", "start", "stop"] {
        assert!(
            whats.contains(&w),
            "{w} by alice not in the change record:\n{log}"
        );
    }

    // logout ends the session
    let (code, _, _) = post(
        &a,
        &format!("{base}/api/logout"),
        Some(&session),
        None,
        &json!({}),
    );
    assert_eq!(code, 200);
    let (code, _, _) = post(
        &a,
        &format!("{base}/api/command/start"),
        Some(&session),
        Some(&csrf),
        &json!({}),
    );
    assert_eq!(code, 401);

    hmi.stop().unwrap();
    side.shutdown();
    let _ = std::fs::remove_dir_all(&dir);
}
