//! Shipped profiles check clean, `vscreen profile check` reports located
//! errors, and the persisted active profile survives torn writes: every
//! truncation, a corrupted byte, or a leftover temporary file never yields a
//! wrong profile.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};

use vscreen::config::Limits;
use vscreen::control::stability::{Judge, SpeedLoop};
use vscreen::operator::model_adapter::reference_model;
use vscreen::operator::persist::{self, PersistError};
use vscreen::operator::profile_file::parse_profile;

/// The speed loop an empty daemon configuration has (reference model, 1 kHz).
fn judge() -> &'static Judge {
    static J: std::sync::OnceLock<Judge> = std::sync::OnceLock::new();
    J.get_or_init(|| Judge::new(&SpeedLoop::reference()))
}

fn profiles_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("profiles")
}

fn shipped() -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(profiles_dir())
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "toml"))
        .collect();
    v.sort();
    v
}

static N: AtomicUsize = AtomicUsize::new(0);
fn temp_dir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!(
        "vscreen-prof-{tag}-{}-{}",
        std::process::id(),
        N.fetch_add(1, Ordering::SeqCst)
    ));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

#[test]
fn every_shipped_profile_checks_clean() {
    let files = shipped();
    let names: Vec<String> = files
        .iter()
        .map(|p| p.file_name().unwrap().to_string_lossy().into_owned())
        .collect();
    for want in [
        "constant.toml",
        "speed-hold.toml",
        "speed-5hz.toml",
        "table-3hz.toml",
    ] {
        assert!(
            names.iter().any(|n| n == want),
            "missing shipped profile {want}"
        );
    }
    let model = reference_model().unwrap();
    for f in &files {
        let text = std::fs::read_to_string(f).unwrap();
        if let Err(e) = parse_profile(
            &f.display().to_string(),
            &text,
            &Limits::default(),
            model.as_ref(),
            judge(),
        ) {
            panic!("shipped profile refused:\n{e}");
        }
    }
}

/// The shipped profiles also pass against the shipped daemon configuration (what the
/// package installs as /etc/vscreen/vscreen.toml), whose loop judges their gains.
#[test]
fn every_shipped_profile_passes_against_the_shipped_config() {
    let exe = env!("CARGO_BIN_EXE_vscreen");
    let cfg = Path::new(env!("CARGO_MANIFEST_DIR")).join("systemd/vscreen.toml.example");
    let out = std::process::Command::new(exe)
        .args(["profile", "check", "--config"])
        .arg(&cfg)
        .args(shipped())
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // it says what it judged against
    assert!(stdout.contains("vscreen.toml.example"), "{stdout}");
    assert!(stdout.contains("1000 Hz loop"), "{stdout}");
}

/// Issue 10 item 6, through the real CLI: `kp = 3.0` with `ramp_s = 0` at 5 Hz, and
/// kp = ki = f64::MAX, are refused with the field, the bound and the loop named; the
/// bound follows the configuration's loop rate (a 100 Hz loop refuses even the
/// shipped gains, which a 1 kHz loop accepts).
#[test]
fn typo_gains_are_refused_naming_the_bound_and_the_loop() {
    let exe = env!("CARGO_BIN_EXE_vscreen");
    let dir = temp_dir("gains");
    let good = std::fs::read_to_string(profiles_dir().join("speed-5hz.toml")).unwrap();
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
    let check = |cfg: &str, text: &str| {
        let f = dir.join("p.toml");
        std::fs::write(&f, text).unwrap();
        let out = std::process::Command::new(exe)
            .args(["profile", "check", "--config", cfg])
            .arg(&f)
            .output()
            .unwrap();
        (
            out.status.success(),
            String::from_utf8_lossy(&out.stdout).into_owned()
                + &String::from_utf8_lossy(&out.stderr),
        )
    };
    for (text, what) in [(&typo, "kp 3"), (&max, "f64::MAX")] {
        assert_ne!(text, &good, "{what}: the replacement must apply");
        let (ok, out) = check("/nonexistent/vscreen.toml", text);
        assert!(!ok, "{what}: {out}");
        for want in [
            "speed.kp_nm_per_rad_s",
            "above the bound",
            "N*m*s/rad",
            "1000 Hz loop",
        ] {
            assert!(out.contains(want), "{what}: no {want:?} in {out}");
        }
    }
    assert!(check("/nonexistent/vscreen.toml", &good).0);
    let slow = dir.join("slow.toml");
    std::fs::write(
        &slow,
        "[loop]\nrate_hz = 100\ntelemetry_hz = 10\nstatus_hz = 10\n",
    )
    .unwrap();
    let (ok, out) = check(slow.to_str().unwrap(), &good);
    assert!(
        !ok && out.contains("100 Hz loop") && out.contains("slow.toml"),
        "{out}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn cli_check_passes_shipped_and_locates_errors() {
    let exe = env!("CARGO_BIN_EXE_vscreen");
    let out = std::process::Command::new(exe)
        .args(["profile", "check", "--config", "/nonexistent/vscreen.toml"])
        .args(shipped())
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(
        String::from_utf8_lossy(&out.stdout)
            .matches(": ok: ")
            .count(),
        shipped().len()
    );

    let dir = temp_dir("cli");
    let bad = dir.join("fast.toml");
    let text = std::fs::read_to_string(profiles_dir().join("speed-5hz.toml")).unwrap();
    std::fs::write(&bad, text.replace("target_hz = 5.0", "target_hz = 9.0")).unwrap();
    let out = std::process::Command::new(exe)
        .args(["profile", "check", "--config", "/nonexistent/vscreen.toml"])
        .arg(&bad)
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    // 9 Hz is 56.5 rad/s: over the profile's speed limit, and the model says
    // the drive cannot hold it within the torque limit
    assert!(
        err.contains(&format!("{}:10:13: field `speed.target_hz`", bad.display())),
        "{err}"
    );
    assert!(err.contains("above the speed limit 40 rad/s"), "{err}");
    assert!(
        err.contains("needs up to") && err.contains("above the torque limit 0.45 N*m"),
        "{err}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn every_truncated_save_is_refused_never_a_wrong_profile() {
    let dir = temp_dir("trunc");
    let model = reference_model().unwrap();
    let limits = Limits::default();
    let text = std::fs::read_to_string(profiles_dir().join("table-3hz.toml")).unwrap();
    let path = persist::save_active(&dir, &text).unwrap();
    let whole = std::fs::read(&path).unwrap();
    let expected = persist::load_active(&dir, &limits, model.as_ref(), judge())
        .unwrap()
        .unwrap();
    assert_eq!(expected.text, text);
    for k in 0..whole.len() {
        std::fs::write(&path, &whole[..k]).unwrap();
        match persist::load_active(&dir, &limits, model.as_ref(), judge()) {
            Err(PersistError::Torn { .. }) => {}
            Err(e) => panic!("truncation at {k}: unexpected error kind {e}"),
            Ok(r) => panic!(
                "truncation at {k} of {} accepted as {:?}",
                whole.len(),
                r.map(|r| r.text)
            ),
        }
    }
    // garbage
    std::fs::write(&path, b"\x00\xff garbage\n").unwrap();
    let e = persist::load_active(&dir, &limits, model.as_ref(), judge()).unwrap_err();
    assert!(
        e.to_string()
            .contains("refusing a torn or foreign active-profile file"),
        "{e}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_power_cut_mid_save_keeps_the_old_profile() {
    let dir = temp_dir("cut");
    let model = reference_model().unwrap();
    let limits = Limits::default();
    let old = std::fs::read_to_string(profiles_dir().join("speed-hold.toml")).unwrap();
    let new = std::fs::read_to_string(profiles_dir().join("speed-5hz.toml")).unwrap();
    persist::save_active(&dir, &old).unwrap();
    // the new profile's temporary file, cut short by the power cut before rename
    let encoded = persist::encode(&new).unwrap();
    let tmp = dir.join(".active-profile.toml.tmp.4242");
    std::fs::write(&tmp, &encoded.as_bytes()[..encoded.len() / 3]).unwrap();
    let r = persist::load_active(&dir, &limits, model.as_ref(), judge())
        .unwrap()
        .unwrap();
    assert_eq!(r.text, old);
    assert!(!tmp.exists(), "leftover temporary file removed");
    // a completed save replaces it whole
    persist::save_active(&dir, &new).unwrap();
    assert_eq!(
        persist::load_active(&dir, &limits, model.as_ref(), judge())
            .unwrap()
            .unwrap()
            .text,
        new
    );
    let leftovers: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(
        leftovers,
        [std::ffi::OsString::from(persist::ACTIVE_PROFILE_FILE)]
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_saved_profile_outside_tightened_limits_is_refused_whole() {
    let dir = temp_dir("limits");
    let model = reference_model().unwrap();
    let text = std::fs::read_to_string(profiles_dir().join("speed-5hz.toml")).unwrap();
    persist::save_active(&dir, &text).unwrap();
    // the daemon's torque limit was lowered below the profile's since it was applied
    let tight = Limits {
        torque_nm: 0.3,
        ..Limits::default()
    };
    let e = persist::load_active(&dir, &tight, model.as_ref(), judge()).unwrap_err();
    assert!(matches!(e, PersistError::Invalid(_)), "{e}");
    assert!(e.to_string().contains("limits.torque_nm"), "{e}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn no_saved_profile_is_none_not_an_error() {
    let dir = temp_dir("none");
    let model = reference_model().unwrap();
    assert!(
        persist::load_active(&dir, &Limits::default(), model.as_ref(), judge())
            .unwrap()
            .is_none()
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn client_commands_without_a_daemon_say_what_to_check() {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_vscreen"))
        .args(["status", "--socket", "/nonexistent/vscreen/control.sock"])
        .env_remove("RUST_BACKTRACE")
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("cannot connect to the daemon at /nonexistent/vscreen/control.sock"),
        "{err}"
    );
    assert!(err.contains("is the daemon running?"), "{err}");
}

#[test]
fn the_saved_active_profile_still_checks_as_a_profile_file() {
    // the trailer is a TOML comment: an operator can `vscreen profile check` it
    let dir = temp_dir("recheck");
    let text = std::fs::read_to_string(profiles_dir().join("speed-hold.toml")).unwrap();
    let path = persist::save_active(&dir, &text).unwrap();
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_vscreen"))
        .args(["profile", "check", "--config", "/nonexistent/vscreen.toml"])
        .arg(&path)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(String::from_utf8_lossy(&out.stdout).contains("\"speed-hold-4hz\""));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_profile_with_the_old_gain_spelling_still_loads() {
    // before the unit-suffix convention the speed gain was `kp_nm_s_per_rad`
    let text = std::fs::read_to_string(
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("profiles/speed-hold.toml"),
    )
    .unwrap();
    assert!(text.contains("kp_nm_per_rad_s"));
    let old = text.replace("kp_nm_per_rad_s", "kp_nm_s_per_rad");
    let model = reference_model().unwrap();
    let new = parse_profile("new", &text, &Limits::default(), model.as_ref(), judge()).unwrap();
    let old = parse_profile("old", &old, &Limits::default(), model.as_ref(), judge()).unwrap();
    // the same profile (only the content hash of the differing text differs)
    assert_eq!(
        format!("{:?}", new.profile.mode),
        format!("{:?}", old.profile.mode)
    );
    assert!(format!("{:?}", old.profile.mode).contains("kp_nm_per_rad_s: 0.02"));
}

/// Issue 10 item 12: `vscreen status >/dev/full`, `profile check` and
/// friends panicked on a write error, and `| head -1` on a broken pipe.
/// Now: exit 1 with a message on a full disk, quietly on a closed pipe.
#[test]
fn the_cli_handles_write_errors_like_a_unix_tool() {
    let exe = env!("CARGO_BIN_EXE_vscreen");
    let profile = Path::new(env!("CARGO_MANIFEST_DIR")).join("profiles/speed-5hz.toml");
    let full = std::fs::OpenOptions::new()
        .write(true)
        .open("/dev/full")
        .unwrap();
    let out = std::process::Command::new(exe)
        .args(["profile", "check"])
        .arg(&profile)
        .args(["--config", "/nonexistent/vscreen.toml"])
        .stdout(full)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(
        err.contains("writing to standard output") && err.contains("No space left"),
        "{err}"
    );
    assert!(!err.contains("panicked"), "{err}");
    // a reader that closed its end before we wrote
    let (reader, writer) = {
        let mut fds = [0; 2];
        // SAFETY: `fds` has room for the two descriptors pipe writes.
        assert_eq!(unsafe { libc::pipe(fds.as_mut_ptr()) }, 0);
        use std::os::fd::FromRawFd;
        // SAFETY: both descriptors were just opened by pipe and are owned by nothing else.
        unsafe {
            (
                std::fs::File::from_raw_fd(fds[0]),
                std::fs::File::from_raw_fd(fds[1]),
            )
        }
    };
    drop(reader);
    let out = std::process::Command::new(exe)
        .args(["profile", "check"])
        .arg(&profile)
        .args(["--config", "/nonexistent/vscreen.toml"])
        .stdout(writer)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{:?}: {err}", out.status);
    assert!(err.is_empty(), "not quiet: {err}");
}

/// Issue 10 item 13: a 104 KB profile passed `check` and `apply` refused it
/// ("request line over 65536 bytes"). One limit now, named in both.
#[test]
fn one_profile_size_limit_named_by_check_and_apply() {
    let exe = env!("CARGO_BIN_EXE_vscreen");
    let dir = std::env::temp_dir().join(format!("vscreen-big-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let big = dir.join("big.toml");
    let mut text = String::from(
        "name = \"big\"\nmode = \"constant\"\nramp_s = 1\n[constant]\ntorque_nm = 0.01\n",
    );
    while text.len() < 104_000 {
        text.push_str("# padding padding padding padding padding padding padding padding\n");
    }
    std::fs::write(&big, &text).unwrap();
    let limit = vscreen::protocol::MAX_PROFILE_BYTES;
    for (args, extra) in [
        (
            &["profile", "check"][..],
            ["--config", "/nonexistent/vscreen.toml"],
        ),
        (
            &["profile", "apply"][..],
            ["--socket", "/nonexistent/control.sock"],
        ),
    ] {
        let out = std::process::Command::new(exe)
            .args(args)
            .arg(&big)
            .args(extra)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{args:?}: {err}");
        assert!(
            err.contains(&format!("over the limit of {limit} bytes")),
            "{args:?}: {err}"
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// Issue 10 item 10: values that make every start fail are refused by
/// `vscreen config check`, naming the field.
#[test]
fn config_check_names_what_would_make_every_start_fail() {
    let exe = env!("CARGO_BIN_EXE_vscreen");
    let dir = std::env::temp_dir().join(format!("vscreen-cfgchk-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let f = dir.join("c.toml");
    for (text, field) in [
        (
            "[drive]\nvel_limit_margin = 1e300\n",
            "drive.vel_limit_margin",
        ),
        ("[limits]\ntorque_nm = 1e300\n", "limits.torque_nm"),
        (
            "[model]\nrotor_inertia_kg_m2 = 1e300\n",
            "model.rotor_inertia_kg_m2",
        ),
    ] {
        std::fs::write(&f, text).unwrap();
        let out = std::process::Command::new(exe)
            .args(["config", "check"])
            .arg(&f)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(1), "{text}: {err}");
        assert!(err.contains(field), "{text}: {err}");
    }
    std::fs::write(&f, "[limits]\ntorque_nm = 0.5\n").unwrap();
    let out = std::process::Command::new(exe)
        .args(["config", "check"])
        .arg(&f)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(String::from_utf8_lossy(&out.stdout).contains(": ok: CAN on can0"));
    let _ = std::fs::remove_dir_all(&dir);
}
