//! The whole daemon (`vscreen run --iface virtual`, the in-process bus and
//! the virtual prototype) against crafted state files and bad start-up
//! settings: issue 10 items 4, 5 and 10, as the operator would meet them.

mod support;

use std::io::{BufRead, BufReader, Write};
use std::os::unix::net::UnixStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

fn temp_dir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("vscreen-dmn-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(&d, std::fs::Permissions::from_mode(0o755)).unwrap();
    d
}

fn config(dir: &Path, sock: &Path, state: &Path) -> PathBuf {
    let cfg = dir.join("vscreen.toml");
    std::fs::write(
        &cfg,
        format!(
            "[bus]\niface = \"virtual\"\n[operator]\nsocket_path = \"{}\"\nstate_dir = \"{}\"\n",
            sock.display(),
            state.display()
        ),
    )
    .unwrap();
    cfg
}

fn run_daemon(cfg: &Path) -> Child {
    Command::new(env!("CARGO_BIN_EXE_vscreen"))
        .args(["run", "--config"])
        .arg(cfg)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

fn status(sock: &Path) -> Option<serde_json::Value> {
    let mut s = UnixStream::connect(sock).ok()?;
    s.set_read_timeout(Some(Duration::from_secs(2))).ok()?;
    s.write_all(
        format!(
            "{{\"version\":{},\"request\":{{\"cmd\":\"status\"}}}}\n",
            vscreen::protocol::PROTOCOL_VERSION
        )
        .as_bytes(),
    )
    .ok()?;
    let mut line = String::new();
    BufReader::new(s).read_line(&mut line).ok()?;
    let v: serde_json::Value = serde_json::from_str(&line).ok()?;
    Some(v["reply"].clone())
}

fn rss_kib(pid: u32) -> u64 {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap_or_default();
    s.lines()
        .find(|l| l.starts_with("VmRSS:"))
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|n| n.parse().ok())
        .unwrap_or(0)
}

fn stop(mut child: Child) -> String {
    // SAFETY: kill has no memory preconditions; the pid is our own child, not yet reaped.
    unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
    let deadline = Instant::now() + Duration::from_secs(10);
    while child.try_wait().unwrap().is_none() {
        if Instant::now() > deadline {
            let _ = child.kill();
            panic!("the daemon did not end on SIGTERM within 10 s");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let mut err = String::new();
    use std::io::Read;
    child
        .stderr
        .take()
        .unwrap()
        .read_to_string(&mut err)
        .unwrap();
    err
}

/// Issue 10 items 4 and 5: a trailer whose length overflows (the daemon
/// panicked, exit 101), a link to /dev/zero (RSS grew ~400 MB/s until out of
/// memory) and a FIFO (the start blocked for ever, SIGTERM could not end it)
/// as the saved profile: each is refused with a clear error, and the daemon
/// comes up Idle and answers status within 5 s, under 64 MiB RSS.
#[test]
fn crafted_state_files_are_refused_and_the_daemon_comes_up_idle() {
    type Plant = fn(&Path);
    let cases: [(&str, Plant, &str); 3] = [
        (
            "overflow",
            |p| {
                std::fs::write(
                    p,
                    "# vscreen-active-profile v1 bytes=18446744073709551615 fnv1a64=0000000000000000\n",
                )
                .unwrap()
            },
            "trailer says 18446744073709551615 bytes",
        ),
        (
            "zero-link",
            |p| std::os::unix::fs::symlink("/dev/zero", p).unwrap(),
            "is a symbolic link",
        ),
        (
            "fifo",
            |p| {
                let c = std::ffi::CString::new(p.to_str().unwrap()).unwrap();
                // SAFETY: `c` is a NUL-terminated path that outlives the call.
                assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
            },
            "is a FIFO",
        ),
    ];
    for (tag, plant, want) in cases {
        let dir = temp_dir(tag);
        let state = dir.join("state");
        std::fs::create_dir(&state).unwrap();
        plant(&state.join("active-profile.toml"));
        let sock = dir.join("control.sock");
        let child = run_daemon(&config(&dir, &sock, &state));
        let t0 = Instant::now();
        let reply = loop {
            if let Some(r) = status(&sock) {
                break r;
            }
            assert!(
                t0.elapsed() < Duration::from_secs(5),
                "{tag}: no status within 5 s"
            );
            std::thread::sleep(Duration::from_millis(20));
        };
        let up = t0.elapsed();
        let rss = rss_kib(child.id());
        let err = stop(child);
        assert_eq!(reply["kind"], "status", "{tag}: {reply}");
        // Idle; or, on a host too loaded for the in-process plant, the
        // encoder-silence fault of item 3 (a timing matter, not this test's)
        let st = &reply["status"];
        assert!(
            st["state"] == "idle" || st["fault"]["name"] == "encoder_silent",
            "{tag}: {reply}"
        );
        assert!(reply["active_profile"].is_null(), "{tag}: {reply}");
        assert!(
            err.contains(want),
            "{tag}: the log does not say {want:?}:\n{err}"
        );
        assert!(rss < 64 * 1024, "{tag}: RSS {rss} KiB");
        eprintln!("{tag}: status after {up:?}, RSS {rss} KiB");
        let _ = std::fs::remove_dir_all(&dir);
    }
}

/// A user in neither group (nobody, as the flood of issue 10 item 3).
const STRANGER: u32 = 65534;

/// The helper: connects to `VSCREEN_FLOOD_SOCKET` as fast as it can for
/// `VSCREEN_FLOOD_S` seconds (run as uid 65534) and prints how many connects
/// the kernel accepted.
#[test]
#[ignore = "a helper process of the other tests"]
fn helper_stranger_floods() {
    let Ok(sock) = std::env::var("VSCREEN_FLOOD_SOCKET") else {
        return;
    };
    let secs: f64 = std::env::var("VSCREEN_FLOOD_S").unwrap().parse().unwrap();
    let t0 = Instant::now();
    let mut n = 0u64;
    while t0.elapsed().as_secs_f64() < secs {
        for _ in 0..1000 {
            if UnixStream::connect(&sock).is_ok() {
                n += 1;
            }
        }
    }
    println!("connects {n}");
}

/// Kills the daemon if the test panics before it is stopped (a failed run must not
/// leave a daemon ticking on the machine).
struct KillOnDrop(Option<Child>);

impl Drop for KillOnDrop {
    fn drop(&mut self) {
        if let Some(c) = self.0.as_mut() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

fn stranger_floods(sock: &Path, secs: f64) -> Child {
    support::helper_command(STRANGER, "helper_stranger_floods")
        .env("VSCREEN_FLOOD_SOCKET", sock)
        .env("VSCREEN_FLOOD_S", secs.to_string())
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap()
}

/// Issue 10 item 3: 2 runs of 3 of `vscreen run --iface virtual` with
/// `speed-5hz.toml` latched `encoder_silent` within 10 s, and a connection
/// flood from a user in neither group latched `axis_error 0x1000000` in 4 runs
/// of 4. Three runs of `VSCREEN_RUN_S` seconds each (default 5; `.ci/run` runs
/// the 15), with the shipped example's `[rt]` (the loop SCHED_FIFO 80, the
/// in-process plant just below it), as root with uid 65534 flooding the socket
/// with connects for the whole run: all still running, no fault.
#[test]
#[ignore = "timing on a shared host: run by .ci/run alone (VSCREEN_RUN_S=15 cargo nextest run --run-ignored all -E 'test(keeps_running)')"]
fn run_on_the_in_process_bus_keeps_running() {
    let secs: f64 = std::env::var("VSCREEN_RUN_S")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(5.0);
    let root = support::is_root();
    let _ = support::require(root, "root, to flood the socket as uid 65534");
    let profile = Path::new(env!("CARGO_MANIFEST_DIR")).join("profiles/speed-5hz.toml");
    for k in 0..3 {
        let dir = temp_dir(&format!("keep{k}"));
        let sock = dir.join("control.sock");
        let cfg = dir.join("vscreen.toml");
        // the shipped example's real-time settings (systemd/vscreen.toml.example: the
        // unit grants them), and readers and operators in group root, which the
        // stranger is not in
        std::fs::write(
            &cfg,
            format!(
                "[bus]\niface = \"virtual\"\n[rt]\nsched_fifo_priority = 80\nmlockall = true\n\
                 [operator]\nsocket_path = \"{}\"\nstate_dir = \"{}\"\n\
                 status_group = \"root\"\noperator_group = \"root\"\n",
                sock.display(),
                dir.join("state").display()
            ),
        )
        .unwrap();
        let mut child = KillOnDrop(Some(run_daemon(&cfg)));
        let t0 = Instant::now();
        while status(&sock).is_none() {
            assert!(t0.elapsed() < Duration::from_secs(10), "no socket");
            std::thread::sleep(Duration::from_millis(20));
        }
        // the worst case: a socket the stranger can reach (the daemon makes it 0660
        // for its status group), so each connect is accepted and refused by the daemon
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(&sock, std::fs::Permissions::from_mode(0o666)).unwrap();
        let cli = |args: &[&str]| {
            let out = Command::new(env!("CARGO_BIN_EXE_vscreen"))
                .args(args)
                .arg("--socket")
                .arg(&sock)
                .output()
                .unwrap();
            assert!(
                out.status.success(),
                "{args:?}: {}",
                String::from_utf8_lossy(&out.stderr)
            );
        };
        cli(&["profile", "apply", profile.to_str().unwrap()]);
        cli(&["start"]);
        let flood = root.then(|| KillOnDrop(Some(stranger_floods(&sock, secs))));
        let t1 = Instant::now();
        let (mut answered, mut asked) = (0u32, 0u32);
        while t1.elapsed() < Duration::from_secs_f64(secs) {
            // under the flood root's status may wait behind the stranger's connects in
            // the listen backlog (2 s timeout here); a fault latches, so the check
            // after the flood sees any the flood caused
            asked += 1;
            let Some(last) = status(&sock) else {
                continue;
            };
            answered += 1;
            assert!(
                last["status"]["fault"].is_null(),
                "run {k}: fault after {:?}: {}",
                t1.elapsed(),
                last["status"]
            );
            std::thread::sleep(Duration::from_millis(200));
        }
        let connects = flood.map(|mut f| {
            let out = f.0.take().unwrap().wait_with_output().unwrap();
            assert!(out.status.success(), "the flood helper failed");
            let text = String::from_utf8_lossy(&out.stdout);
            let n: u64 = text
                .lines()
                .find_map(|l| l.strip_prefix("connects "))
                .and_then(|n| n.trim().parse().ok())
                .unwrap_or_else(|| panic!("no count from the flood: {text}"));
            // the flood must have reached the daemon's accept, or it proves nothing
            assert!(n > 1000, "run {k}: the stranger connected only {n} times");
            n
        });
        // the run went on through the flood
        let last = status(&sock).expect("status after the flood");
        assert!(last["status"]["fault"].is_null(), "run {k}: {last}");
        assert_eq!(last["status"]["state"], "running", "run {k}: {last}");
        assert!(
            last["status"]["fault_history"]
                .as_array()
                .is_some_and(|h| h.is_empty()),
            "run {k}: {last}"
        );
        let tol = last["encoder_silent_s"].as_f64().unwrap();
        let err = stop(child.0.take().unwrap());
        eprintln!(
            "run {k}: running after {secs} s at {:.2} Hz, overruns {}, encoder tolerance {:.0} ms, \
             {} connects from uid {STRANGER} ({:.0}/s), root's status answered {answered} of {asked}",
            last["status"]["crank_hz"],
            last["status"]["overruns"],
            tol * 1e3,
            connects.unwrap_or(0),
            connects.unwrap_or(0) as f64 / secs
        );
        if root {
            assert!(
                err.contains("refused") && err.contains("connection(s) or request(s)"),
                "run {k}: the refused connects were not summarized:\n{err}"
            );
        }
        assert!(err.contains("in-process plant:"), "{err}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}

/// Issue 10 item 10: the state directory is created at start as the socket
/// directory is (every apply said "applied but not saved"), and a socket
/// path too long to bind ends the start with a message.
#[test]
fn the_state_directory_is_made_and_a_long_socket_path_ends_the_start() {
    let dir = temp_dir("dirs");
    let state = dir.join("var/lib/vscreen");
    let sock = dir.join("run/control.sock");
    let child = run_daemon(&config(&dir, &sock, &state));
    let t0 = Instant::now();
    while status(&sock).is_none() {
        assert!(t0.elapsed() < Duration::from_secs(10), "no socket");
        std::thread::sleep(Duration::from_millis(20));
    }
    assert!(state.is_dir(), "the state directory was not created");
    stop(child);
    let long = dir.join(format!("{}/control.sock", "d".repeat(120)));
    let out = Command::new(env!("CARGO_BIN_EXE_vscreen"))
        .args(["run", "--config"])
        .arg(config(&dir, &long, &state))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{err}");
    assert!(
        err.contains("longer than a Unix socket address holds"),
        "{err}"
    );
    // a state directory another user may write is refused (item 7)
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(&state, std::fs::Permissions::from_mode(0o777)).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_vscreen"))
        .args(["run", "--config"])
        .arg(config(&dir, &sock, &state))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{err}");
    assert!(
        err.contains("state directory") && err.contains("lets other users write it"),
        "{err}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
