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
use vscreen::can::Clock;
use vscreen::daemon::controller::Links;
use vscreen::daemon::handoff::{LoopReply, LoopRequest};
use vscreen::daemon::sim::{daemon_config_for_sim, plant_config_for_daemon, SimRig};
use vscreen::daemon::status::StatusCell;

struct Rig {
    quit: Arc<AtomicBool>,
    /// While set, the plant is not stepped (the drive falls silent) and the
    /// controller ticks on: the daemon latches `encoder_silent` at rest.
    pause_plant: Arc<AtomicBool>,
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
    let pause_plant = Arc::new(AtomicBool::new(false));
    let (c2, st, q) = (cfg.clone(), Arc::clone(&status), Arc::clone(&quit));
    let pp = Arc::clone(&pause_plant);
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
                if pp.load(Ordering::SeqCst) {
                    rig.clock.advance_ns(rig.ctl.period_ns());
                    let now = rig.clock.now_ns();
                    let _ = rig.ctl.tick(now, &mut rig.bus);
                } else {
                    rig.step();
                }
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    });
    let side = attach(&cfg, req_tx, rep_rx, status).unwrap();
    (
        Rig {
            quit,
            pause_plant,
            thread: Some(thread),
        },
        side,
        sock,
    )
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

/// Waits until `pred` holds of the HMI's status; a timeout names the last one.
fn wait_status(a: &ureq::Agent, base: &str, what: &str, pred: impl Fn(&Value) -> bool) -> Value {
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        let s = status(a, base);
        if pred(&s) {
            return s;
        }
        assert!(
            Instant::now() < deadline,
            "timed out waiting for {what}; the last status: {s}"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

#[test]
fn operator_runs_the_screen_from_the_page() {
    let dir = std::env::temp_dir().join(format!("vscreen-hmi-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let (rig, side, sock) = start_daemon(&dir);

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

    // /events: live updates with the status moving on and the plot's history,
    // at the 10 Hz or more. Counted over 3 s, not 20 events: a poll
    // the loaded host delays by 100 ms then weighs 1/60 of the count, not 1/20
    // (the HMI polls at POLL_HZ = 20, twice the bound)
    let mut r = a.get(&format!("{base}/events")).call().unwrap();
    assert_eq!(
        r.headers().get("content-type").unwrap().to_str().unwrap(),
        "text/event-stream"
    );
    let mut lines = BufReader::new(r.body_mut().as_reader()).lines();
    let mut ticks = Vec::new();
    let mut first_at = None;
    let window = Duration::from_secs(3);
    let mut span = Duration::ZERO;
    while span < window {
        let line = lines.next().expect("the stream goes on").unwrap();
        if let Some(data) = line.strip_prefix("data: ") {
            // the first event is the latest state, sent at once on connect:
            // the window runs from it
            let at = *first_at.get_or_insert_with(Instant::now);
            span = at.elapsed();
            let v: Value = serde_json::from_str(data).unwrap();
            ticks.push(v["status"]["ticks"].as_u64().unwrap());
            assert!(v["history"]["z_mm"].as_array().unwrap().len() > 1);
        }
    }
    let rate_hz = (ticks.len() - 1) as f64 / span.as_secs_f64();
    eprintln!(
        "/events: {} updates in {:.2} s, {rate_hz:.1} Hz (poll rate {} Hz)",
        ticks.len(),
        span.as_secs_f64(),
        vscreen::hmi::POLL_HZ
    );
    assert!(
        rate_hz >= 10.0,
        "/events delivered {rate_hz:.1} updates/s over {span:?}; the issue asks for 10 or more"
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

    // a real fault, shown by name with its history, and reset from the page:
    // the drive falls silent (the plant is not stepped) while the screen is
    // at rest, and the daemon latches `encoder_silent`; the drive talks again
    rig.pause_plant.store(true, Ordering::SeqCst);
    let s = wait_status(&a, &base, "the encoder_silent fault", |s| {
        s["status"]["state"] == "fault"
    });
    rig.pause_plant.store(false, Ordering::SeqCst);
    assert_eq!(s["status"]["fault"]["name"], "encoder_silent", "{s}");
    let history = s["status"]["fault_history"].as_array().unwrap();
    assert!(
        history
            .iter()
            .any(|e| e["fault"]["name"] == "encoder_silent" && e["t_ns"].as_u64() > Some(0)),
        "the fault history has the fault with its time: {history:?}"
    );
    wait_until("the fault counted by kind", || {
        status(&a, &base)["faults_total"]["encoder_silent"].as_u64() >= Some(1)
    });
    let (_, m) = get(&a, &format!("{base}/metrics"));
    assert!(
        m.lines()
            .any(|l| l.starts_with("vscreen_faults_total{kind=\"encoder_silent\"} 1")),
        "{m}"
    );
    // fault reset needs a login as every change does; the fault stays latched
    let (code, r, _) = post(
        &a,
        &format!("{base}/api/command/fault-reset"),
        None,
        None,
        &json!({}),
    );
    assert_eq!(code, 401, "{r}");
    let (code, _, _) = post(
        &a,
        &format!("{base}/api/command/fault-reset"),
        Some(&session),
        None,
        &json!({}),
    );
    assert_eq!(code, 403, "fault reset without the CSRF token");
    std::thread::sleep(Duration::from_millis(200));
    assert_eq!(status(&a, &base)["status"]["state"], "fault");
    let (code, r, _) = post(
        &a,
        &format!("{base}/api/command/fault-reset"),
        Some(&session),
        Some(&csrf),
        &json!({}),
    );
    assert_eq!(code, 200, "{r}");
    assert!(
        r["message"].as_str().unwrap().contains("fault reset"),
        "{r}"
    );
    wait_until("idle after the reset", || {
        let s = status(&a, &base);
        s["status"]["state"] == "idle" && s["status"]["fault"].is_null()
    });
    // the reset holds (the drive talks again), and the history keeps the
    // fault (the page's list)
    std::thread::sleep(Duration::from_millis(500));
    let s = status(&a, &base);
    assert_eq!(s["status"]["state"], "idle", "{s}");
    assert!(
        s["status"]["fault_history"]
            .as_array()
            .unwrap()
            .iter()
            .any(|e| e["fault"]["name"] == "encoder_silent"),
        "{s}"
    );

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
    for w in ["profile-apply", "start", "stop", "fault-reset"] {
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
