//! Shared helpers of the integration tests (`mod support;` in a test file).
//!
//! [`require`]: a test that needs something the machine may lack (root, a systemd tool)
//! must not pass silently without it. Under `CI=true` (how `.ci/run` runs, on a machine
//! it provisions) a missing requirement is a failure that says what is missing and how
//! to get it; elsewhere the test is skipped with the same sentence on stderr.

// Each test binary uses its own subset of these helpers.
#![allow(dead_code)]

/// True when the tests run under CI (`CI=true`, as `.ci/run` sets it).
pub fn under_ci() -> bool {
    std::env::var("CI").is_ok_and(|v| v == "true" || v == "1")
}

/// `Ok(())` when `available`; otherwise, under CI, panics naming `what` (the test
/// fails), and elsewhere prints `skipped: {what}` and returns `Err(())` so the test can
/// return: `if support::require(have("x"), "x is not installed (apt-get install x)").is_err() { return; }`.
#[allow(clippy::result_unit_err)]
pub fn require(available: bool, what: &str) -> Result<(), ()> {
    if available {
        return Ok(());
    }
    if under_ci() {
        panic!("required under CI=true: {what}");
    }
    eprintln!("skipped: {what}");
    Err(())
}

/// Whether the test runs as root (effective uid 0).
pub fn is_root() -> bool {
    // SAFETY: geteuid has no preconditions and cannot fail.
    unsafe { libc::geteuid() == 0 }
}

/// This test binary re-run as `uid` (and gid `uid`) to run only the `#[ignore]`d
/// helper test `helper` (output not captured): how a test plays a stranger. The
/// caller adds the helper's environment and its stdio.
pub fn helper_command(uid: u32, helper: &str) -> std::process::Command {
    use std::os::unix::process::CommandExt;
    let mut cmd = std::process::Command::new(std::env::current_exe().unwrap());
    cmd.args([helper, "--exact", "--nocapture", "--include-ignored"])
        .uid(uid)
        .gid(uid);
    cmd
}
