//! Progress on long work (issue 17): `vscreen simulate` on a long span draws a bar
//! with the rate and the time left when it runs on a terminal, and nothing when its
//! output goes to a pipe or with --json. The terminal is a real pseudo-terminal from
//! util-linux's `script` (under CI=true its absence is a failure).
use std::process::{Command, Output};

const EXE: &str = env!("CARGO_BIN_EXE_vscreen");
/// 200 000 Euler steps: long enough for several redraws, a second or two.
const LONG: &str = "simulate --t-end 2 --dt 1e-5";

mod support;

fn have_script() -> bool {
    let ok = Command::new("script").arg("--version").output().is_ok();
    support::require(ok, "util-linux `script` for the terminal test").is_ok()
}

/// Run `vscreen ARGS` with stdout and stderr on a pseudo-terminal; all it drew.
fn on_a_terminal(args: &str) -> String {
    let out: Output = Command::new("script")
        .args(["-q", "-e", "-c", &format!("{EXE} {args}"), "/dev/null"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

#[test]
fn a_long_simulation_on_a_terminal_shows_rate_and_time_left() {
    if !have_script() {
        return;
    }
    let drawn = on_a_terminal(LONG);
    assert!(drawn.contains("/200,000 steps"), "{drawn}");
    assert!(drawn.contains("/s |"), "no rate: {drawn}");
    assert!(drawn.contains(" left |"), "no time left: {drawn}");
    // the command's own output still follows
    assert!(drawn.contains("vscreen simulate: 200000 steps"), "{drawn}");
}

#[test]
fn json_on_a_terminal_draws_no_bar() {
    if !have_script() {
        return;
    }
    let drawn = on_a_terminal(&format!("{LONG} --json"));
    assert!(!drawn.contains("steps |"), "{drawn}");
    assert!(drawn.contains("\"steps\": 200000"), "{drawn}");
}

#[test]
fn not_a_terminal_draws_nothing() {
    let out = Command::new(EXE).args(LONG.split(' ')).output().unwrap();
    assert!(out.status.success());
    assert!(
        out.stderr.is_empty(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}
