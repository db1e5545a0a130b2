//! Issue 10 item 9: the daemon's memory stays bounded under connection churn.
//! VmRSS grew from 15 to 52 MB after ~2.5M connections (a thread per connection,
//! each with its own stack and malloc arena, locked in RAM by mlockall). The whole
//! daemon (`vscreen run` on the in-process bus, `mlockall = true`) is measured
//! after a warm-up and again after a counted number of connections: status
//! requests from the test's own user (served by the pool, all 16 slots at once)
//! and, as root, connects from uid 65534 (refused at accept). The judgement is on
//! counts and RSS, never on a rate.

use std::io::{BufRead, BufReader, Write};
use std::os::unix::net::UnixStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

mod support;

const STRANGER: u32 = 65534;

fn vm_rss_kib(pid: u32) -> u64 {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    s.lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        .unwrap()
}

fn status(sock: &Path) -> bool {
    let Ok(mut s) = UnixStream::connect(sock) else {
        return false;
    };
    let _ = s.set_read_timeout(Some(Duration::from_secs(10)));
    let req = format!(
        "{{\"version\":{},\"request\":{{\"cmd\":\"status\"}}}}\n",
        vscreen::protocol::PROTOCOL_VERSION
    );
    if s.write_all(req.as_bytes()).is_err() {
        return false;
    }
    let mut line = String::new();
    BufReader::new(s).read_line(&mut line).is_ok() && line.contains("\"status\"")
}

/// `n` status requests on `threads` connections at once; returns how many were
/// answered (the others found every slot taken: a refusal, also a connection).
fn statuses(sock: &Path, n: usize, threads: usize) -> usize {
    let per = n / threads;
    let hs: Vec<_> = (0..threads)
        .map(|_| {
            let sock = sock.to_path_buf();
            std::thread::spawn(move || (0..per).filter(|_| status(&sock)).count())
        })
        .collect();
    hs.into_iter().map(|h| h.join().unwrap()).sum()
}

/// The helper: `VSCREEN_FLOOD_N` connects to `VSCREEN_FLOOD_SOCKET` (run as uid 65534).
#[test]
#[ignore = "a helper process of the other tests"]
fn helper_stranger_connects() {
    let Ok(sock) = std::env::var("VSCREEN_FLOOD_SOCKET") else {
        return;
    };
    let n: u64 = std::env::var("VSCREEN_FLOOD_N").unwrap().parse().unwrap();
    let mut done = 0;
    while done < n {
        if UnixStream::connect(&sock).is_ok() {
            done += 1;
        }
    }
}

fn stranger_connects(sock: &Path, n: u64) -> Child {
    support::helper_command(STRANGER, "helper_stranger_connects")
        .env("VSCREEN_FLOOD_SOCKET", sock)
        .env("VSCREEN_FLOOD_N", n.to_string())
        .stdout(Stdio::null())
        .spawn()
        .unwrap()
}

#[test]
fn memory_stays_bounded_after_many_connections() {
    let root = support::is_root();
    let dir: PathBuf = std::env::temp_dir().join(format!("vscreen-mem-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    use std::os::unix::fs::PermissionsExt;
    // the stranger must reach the socket: a traversable directory
    std::fs::set_permissions(&dir, std::fs::Permissions::from_mode(0o755)).unwrap();
    let sock = dir.join("s.sock");
    let cfg = dir.join("vscreen.toml");
    std::fs::write(
        &cfg,
        format!(
            "[bus]\niface = \"virtual\"\n[rt]\nmlockall = true\n[operator]\n\
             socket_path = \"{}\"\nstate_dir = \"{}\"\n",
            sock.display(),
            dir.join("state").display()
        ),
    )
    .unwrap();
    let mut daemon = Command::new(env!("CARGO_BIN_EXE_vscreen"))
        .args(["run", "--config"])
        .arg(&cfg)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let pid = daemon.id();
    let t0 = Instant::now();
    while !status(&sock) {
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "the daemon never answered"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    let idle = vm_rss_kib(pid);
    // warm-up: every pool thread and its allocations exist after this
    assert!(statuses(&sock, 2_000, 16) > 0);
    if root {
        assert!(stranger_connects(&sock, 2_000).wait().unwrap().success());
    }
    let before = vm_rss_kib(pid);
    // the counted churn
    let n_strangers = if root { 200_000 } else { 0 };
    let flood = root.then(|| stranger_connects(&sock, n_strangers));
    let answered = statuses(&sock, 20_000, 16);
    if let Some(mut f) = flood {
        assert!(f.wait().unwrap().success());
    }
    let after = vm_rss_kib(pid);
    eprintln!(
        "daemon VmRSS: {idle} KiB idle, {before} KiB after the warm-up, {after} KiB after 20,000 status \
         requests ({answered} answered) and {n_strangers} refused connects (mlockall, debug build)"
    );
    let _ = support::require(root, "root, to connect as uid 65534");
    assert!(status(&sock), "the daemon still answers");
    // SAFETY: signalling our own child.
    unsafe { libc::kill(pid as i32, libc::SIGTERM) };
    let _ = daemon.wait();
    let _ = std::fs::remove_dir_all(&dir);
    // bounded: the churn adds less than 1 MiB (it grew by tens of MB before)
    assert!(
        after <= before + 1024,
        "VmRSS grew from {before} to {after} KiB"
    );
}
