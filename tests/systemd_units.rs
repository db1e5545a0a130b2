//! The systemd files: the unit verifies and scores an exposure of at most 2.0
//! with `systemd-analyze security --offline=yes` (skipped, with the reason
//! printed, where systemd-analyze is not installed; a failure under `CI=true`,
//! whose `.ci/run` installs it); the unit, sysusers.d,
//! tmpfiles.d, the example config and the networkd files agree with each
//! other and with the daemon's defaults.

use std::path::{Path, PathBuf};
use std::process::Command;

mod support;

use vscreen::config::DaemonConfig;

/// The units shipped in systemd/.
const UNITS: [&str; 2] = ["vscreen", "vscreen-hmi"];

fn systemd_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("systemd")
}

fn read(rel: &str) -> String {
    std::fs::read_to_string(systemd_dir().join(rel))
        .unwrap_or_else(|e| panic!("systemd/{rel}: {e}"))
}

fn have(tool: &str) -> bool {
    Command::new(tool)
        .arg("--version")
        .output()
        .is_ok_and(|o| o.status.success())
}

/// `key=value` lines of an INI-style systemd file, in order (comments dropped).
fn directives(text: &str) -> Vec<(String, String)> {
    text.lines()
        .map(str::trim)
        .filter(|l| !l.is_empty() && !l.starts_with('#') && !l.starts_with('['))
        .filter_map(|l| l.split_once('='))
        .map(|(k, v)| (k.trim().to_string(), v.trim().to_string()))
        .collect()
}

fn values<'a>(d: &'a [(String, String)], key: &str) -> Vec<&'a str> {
    d.iter()
        .filter(|(k, _)| k == key)
        .map(|(_, v)| v.as_str())
        .collect()
}

/// The unit in a temporary directory with ExecStart pointing at the built
/// binary (verify checks that the executable exists).
fn unit_for_analysis(name: &str) -> (PathBuf, PathBuf) {
    let dir = std::env::temp_dir().join(format!(
        "vscreen-unit-{}-{:?}",
        std::process::id(),
        std::thread::current().id()
    ));
    std::fs::create_dir_all(&dir).unwrap();
    let text =
        read(&format!("{name}.service")).replace("/usr/bin/vscreen", env!("CARGO_BIN_EXE_vscreen"));
    let path = dir.join(format!("{name}.service"));
    std::fs::write(&path, text).unwrap();
    (dir, path)
}

#[test]
fn unit_verifies_cleanly() {
    if support::require(
        have("systemd-analyze"),
        "systemd-analyze is not installed (apt-get install systemd)",
    )
    .is_err()
    {
        return;
    }
    for name in UNITS {
        let (dir, unit) = unit_for_analysis(name);
        let out = Command::new("systemd-analyze")
            .arg("verify")
            .arg(&unit)
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(
            out.status.success(),
            "systemd-analyze verify failed:\n{stderr}"
        );
        let complaints: Vec<&str> = stderr
            .lines()
            .filter(|l| l.contains(&format!("{name}.service")))
            .collect();
        assert!(
            complaints.is_empty(),
            "systemd-analyze verify complains about {name}.service:\n{stderr}"
        );
        let _ = std::fs::remove_dir_all(dir);
    }
}

#[test]
fn security_exposure_is_at_most_2_0() {
    if support::require(
        have("systemd-analyze"),
        "systemd-analyze is not installed (apt-get install systemd)",
    )
    .is_err()
    {
        return;
    }
    for name in UNITS {
        let (dir, unit) = unit_for_analysis(name);
        let out = Command::new("systemd-analyze")
            .args(["security", "--offline=yes", "--no-pager"])
            .arg(&unit)
            .output()
            .unwrap();
        let stdout = String::from_utf8_lossy(&out.stdout);
        let line = stdout
            .lines()
            .find(|l| l.contains(&format!("Overall exposure level for {name}.service:")))
            .unwrap_or_else(|| {
                panic!(
                    "no exposure line:\n{stdout}\n{}",
                    String::from_utf8_lossy(&out.stderr)
                )
            });
        let score: f64 = line
            .split(':')
            .nth(1)
            .and_then(|s| s.split_whitespace().next())
            .and_then(|s| s.parse().ok())
            .unwrap_or_else(|| panic!("unparsable exposure line {line:?}"));
        eprintln!("systemd-analyze security: {line}");
        assert!(score <= 2.0, "exposure {score} > 2.0:\n{stdout}");
        // systemd's own gate agrees (threshold in tenths)
        let gate = Command::new("systemd-analyze")
            .args(["security", "--offline=yes", "--no-pager", "--threshold=20"])
            .arg(&unit)
            .output()
            .unwrap();
        assert!(gate.status.success(), "--threshold=20 failed for {name}");
        let _ = std::fs::remove_dir_all(dir);
    }
}

#[test]
fn hmi_unit_runs_as_its_own_user_in_vscreen_status() {
    let d = directives(&read("vscreen-hmi.service"));
    let one = |k: &str| -> String {
        let v = values(&d, k);
        assert_eq!(v.len(), 1, "{k}= should appear once, found {v:?}");
        v[0].to_string()
    };
    assert_eq!(one("User"), "vscreen-hmi");
    assert_eq!(one("SupplementaryGroups"), "vscreen-status");
    assert_eq!(one("RestrictAddressFamilies"), "AF_UNIX AF_INET AF_INET6");
    assert_eq!(one("CapabilityBoundingSet"), "");
    assert_eq!(one("NoNewPrivileges"), "yes");
    assert_eq!(one("RestrictRealtime"), "yes");
    let exec = one("ExecStart");
    // the daemon's socket where vscreen.service creates it, the users file in
    // its configuration directory
    let daemon = directives(&read("vscreen.service"));
    let runtime = values(&daemon, "RuntimeDirectory")[0];
    let config_dir = values(&daemon, "ConfigurationDirectory")[0];
    assert!(exec.starts_with("/usr/bin/vscreen hmi "), "{exec}");
    assert!(
        exec.contains(&format!("--socket /run/{runtime}/control.sock")),
        "{exec}"
    );
    assert!(
        exec.contains(&format!("--users /etc/{config_dir}/hmi-users")),
        "{exec}"
    );
    // sysusers.d creates the user and puts it in vscreen-status
    let sysusers = read("sysusers.d/vscreen.conf");
    let lines: Vec<Vec<&str>> = sysusers
        .lines()
        .filter(|l| !l.trim_start().starts_with('#'))
        .map(|l| l.split_whitespace().collect())
        .collect();
    assert!(lines
        .iter()
        .any(|e| e.len() >= 2 && e[0] == "u" && e[1] == "vscreen-hmi"));
    assert!(lines
        .iter()
        .any(|e| e.len() >= 3 && e[0] == "m" && e[1] == "vscreen-hmi" && e[2] == "vscreen-status"));
    // shipped, not enabled (the deb's metadata names it with enable = false)
    let cargo =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("Cargo.toml")).unwrap();
    let line = cargo
        .lines()
        .find(|l| l.contains("unit-name = \"vscreen-hmi\""))
        .expect("vscreen-hmi in [package.metadata.deb] systemd-units");
    assert!(line.contains("enable = false"), "{line}");
}

#[test]
fn unit_has_what_the_issue_requires() {
    let d = directives(&read("vscreen.service"));
    let one = |k: &str| -> String {
        let v = values(&d, k);
        assert_eq!(v.len(), 1, "{k}= should appear once, found {v:?}");
        v[0].to_string()
    };
    assert_eq!(one("Type"), "notify");
    assert_eq!(one("NotifyAccess"), "main");
    assert!(one("WatchdogSec").ends_with('s'));
    assert_eq!(one("Restart"), "on-failure");
    assert_eq!(one("RuntimeDirectory"), "vscreen");
    assert_eq!(one("StateDirectory"), "vscreen");
    assert_eq!(one("ConfigurationDirectory"), "vscreen");
    assert_eq!(one("CPUSchedulingPolicy"), "fifo");
    let prio: u32 = one("CPUSchedulingPriority").parse().unwrap();
    let rtprio: u32 = one("LimitRTPRIO").parse().unwrap();
    assert!(prio >= 1 && prio <= rtprio);
    assert_eq!(one("User"), "vscreen");
    assert_eq!(one("RestrictAddressFamilies"), "AF_CAN AF_UNIX");
    assert_eq!(one("CapabilityBoundingSet"), "");
    assert_eq!(one("ProtectSystem"), "strict");
    assert_eq!(one("NoNewPrivileges"), "yes");
    assert!(values(&d, "SystemCallFilter").contains(&"@system-service"));
    // not running as root, and no privilege through the back door
    assert!(values(&d, "AmbientCapabilities")
        .iter()
        .all(|v| v.is_empty()));
    // the example config's [rt] priority is within what the unit grants
    let cfg =
        DaemonConfig::from_toml_str("vscreen.toml.example", &read("vscreen.toml.example")).unwrap();
    assert!(u32::from(cfg.rt.sched_fifo_priority) <= rtprio);
    if cfg.rt.mlockall {
        assert_eq!(one("LimitMEMLOCK"), "infinity");
    }
}

#[test]
fn files_agree_with_each_other_and_the_daemon_defaults() {
    let unit = directives(&read("vscreen.service"));
    let runtime = values(&unit, "RuntimeDirectory")[0];
    let state = values(&unit, "StateDirectory")[0];
    let config_dir = values(&unit, "ConfigurationDirectory")[0];
    // the daemon's defaults live where the unit creates its directories
    let defaults = DaemonConfig::default();
    assert_eq!(
        defaults.operator.socket_path,
        Path::new("/run").join(runtime).join("control.sock")
    );
    assert_eq!(
        defaults.operator.state_dir,
        Path::new("/var/lib").join(state)
    );
    assert_eq!(
        vscreen::operator::client::DEFAULT_SOCKET,
        defaults.operator.socket_path.to_str().unwrap()
    );
    assert!(values(&unit, "ExecStart")[0].contains(&format!("/etc/{config_dir}/vscreen.toml")));
    // and so does the example config
    let example =
        DaemonConfig::from_toml_str("vscreen.toml.example", &read("vscreen.toml.example")).unwrap();
    assert_eq!(example.operator.socket_path, defaults.operator.socket_path);
    assert_eq!(example.operator.state_dir, defaults.operator.state_dir);
    // the user and the groups it names are created by sysusers.d
    let sysusers = read("sysusers.d/vscreen.conf");
    let entries: Vec<Vec<&str>> = sysusers
        .lines()
        .filter(|l| !l.trim().is_empty() && !l.trim_start().starts_with('#'))
        .map(|l| l.split_whitespace().collect())
        .collect();
    let has = |kind: &str, name: &str| {
        entries
            .iter()
            .any(|e| e.len() >= 2 && e[0] == kind && e[1] == name)
    };
    assert!(has("u", values(&unit, "User")[0]));
    for g in [
        &example.operator.status_group,
        &example.operator.operator_group,
    ]
    .into_iter()
    .flatten()
    {
        assert!(
            has("g", g),
            "group {g} of the example config is not in sysusers.d"
        );
    }
    // the default profile the example names is shipped
    let default_profile = example.operator.default_profile.unwrap();
    let shipped = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("profiles")
        .join(default_profile.file_name().unwrap());
    assert!(
        shipped.exists(),
        "{} not shipped under profiles/",
        shipped.display()
    );
}

#[test]
fn networkd_files_bring_up_can0_at_1_mbit_and_a_vcan0() {
    let can = directives(&read("network/80-can0.network"));
    assert_eq!(values(&can, "Name"), ["can0"]);
    assert_eq!(values(&can, "BitRate"), ["1M"]);
    assert_eq!(values(&can, "RestartSec").len(), 1);
    let link = directives(&read("network/80-can0.link"));
    assert_eq!(values(&link, "OriginalName"), ["can0"]);
    let netdev = directives(&read("network/80-vcan0.netdev"));
    assert_eq!(values(&netdev, "Kind"), ["vcan"]);
    assert_eq!(values(&netdev, "Name"), ["vcan0"]);
    assert_eq!(
        values(&directives(&read("network/80-vcan0.network")), "Name"),
        ["vcan0"]
    );
}

#[test]
fn sysusers_and_tmpfiles_apply_to_a_scratch_root() {
    let root = std::env::temp_dir().join(format!("vscreen-sysroot-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    std::fs::create_dir_all(root.join("etc")).unwrap();
    if support::require(
        have("systemd-sysusers"),
        "sysusers: systemd-sysusers is not installed (apt-get install systemd)",
    )
    .is_ok()
    {
        let out = Command::new("systemd-sysusers")
            .arg("--dry-run")
            .arg(format!("--root={}", root.display()))
            .arg(systemd_dir().join("sysusers.d/vscreen.conf"))
            .output()
            .unwrap();
        let text = format!(
            "{}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
        assert!(out.status.success(), "{text}");
        for want in [
            "user 'vscreen'",
            "group 'vscreen-status'",
            "group 'vscreen-operator'",
        ] {
            assert!(
                text.contains(want),
                "sysusers would not create {want}:\n{text}"
            );
        }
    }
    if support::require(
        have("systemd-tmpfiles"),
        "tmpfiles: systemd-tmpfiles is not installed (apt-get install systemd)",
    )
    .is_ok()
    {
        let out = Command::new("systemd-tmpfiles")
            .arg(format!("--root={}", root.display()))
            .args(["--create", "--remove"])
            .arg(systemd_dir().join("tmpfiles.d/vscreen.conf"))
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        assert!(root.join("etc/vscreen/profiles").is_dir());
    }
    let _ = std::fs::remove_dir_all(&root);
}
