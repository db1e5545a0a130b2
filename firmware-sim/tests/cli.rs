//! The `vscreen-plant` binary's edges: clear errors for bad input. (Running it on a real
//! vcan0 is the VM test's job: this machine has no kernel CAN.)

use std::process::Command;

fn run(args: &[&str]) -> (i32, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_vscreen-plant"))
        .args(args)
        .output()
        .unwrap();
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn missing_interface_is_a_clear_error() {
    let (code, err) = run(&["--iface", "nosuchcan7", "--seconds", "0.1"]);
    assert_eq!(code, 2);
    assert!(
        err.contains("nosuchcan7") && err.contains("ip link add"),
        "{err}"
    );
}

#[test]
fn bad_fault_spec_names_itself() {
    let (code, err) = run(&["--fault", "melt@1"]);
    assert_eq!(code, 2);
    assert!(
        err.contains("melt@1") && err.contains("unknown kind"),
        "{err}"
    );
    let (_, err) = run(&["--drop-rate", "1.5"]);
    assert!(
        err.contains("--drop-rate") && err.contains("probability"),
        "{err}"
    );
}

#[test]
fn bad_config_names_file_and_field() {
    let path = std::env::temp_dir().join(format!("vscreen-plant-cli-{}.toml", std::process::id()));
    std::fs::write(&path, "[drive]\ncurrent_limit_a = -3.0\n").unwrap();
    let (code, err) = run(&["--config", path.to_str().unwrap()]);
    std::fs::remove_file(&path).ok();
    assert_eq!(code, 2);
    assert!(
        err.contains("drive.current_limit_a") && err.contains(path.to_str().unwrap()),
        "{err}"
    );
    let (_, err) = run(&["--node", "64"]);
    assert!(err.contains("can.node_id"), "{err}");
}
