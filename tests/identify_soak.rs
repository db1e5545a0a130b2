//! Issue 12 item 5: no false residual trip in a simulated hour with the fitted model.
//! The as-built default prototype is learned as at commissioning (the shipped
//! `profiles/identify.toml` captured with the residual fault relaxed, `vscreen
//! identify`), then the fitted config, with the residual thresholds and the torque
//! delay identify derived, holds 3 Hz for one simulated hour. Too long for a debug
//! build, so `#[ignore]`d in the everyday suite and run by `.ci/run` in release:
//! `cargo test --release -p vscreen --test identify_soak -- --ignored`.
//! `VSCREEN_SOAK_SECONDS` shortens the hold for a quick local check.

use std::path::{Path, PathBuf};
use std::process::Command;

const BIN: &str = env!("CARGO_BIN_EXE_vscreen");

const RELAXED: &str = "[bus]\niface = \"virtual\"\n[model]\nrotor_inertia_kg_m2 = 4e-5\n[faults]\nresidual_bound_rad_s = 20.0\nload_bound_nm = 0.3\n";

fn run(args: &[&str]) -> String {
    let out = Command::new(BIN).args(args).output().unwrap();
    assert!(
        out.status.success(),
        "vscreen {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

fn p(path: &Path) -> &str {
    path.to_str().unwrap()
}

#[test]
#[ignore = "one simulated hour: run in release (.ci/run does)"]
fn an_hour_on_the_fitted_model_without_a_false_trip() {
    let seconds = std::env::var("VSCREEN_SOAK_SECONDS").unwrap_or_else(|_| "3600".into());
    let d = std::env::temp_dir().join(format!("vscreen-identify-soak-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    let plant = d.join("plant.toml");
    std::fs::write(&plant, "").unwrap(); // the as-built default
    let relaxed = d.join("relaxed.toml");
    std::fs::write(&relaxed, RELAXED).unwrap();
    let cap = d.join("cap.log");
    let profile: PathBuf = Path::new(env!("CARGO_MANIFEST_DIR")).join("profiles/identify.toml");
    run(&[
        "demo",
        "--simulated",
        "--quiet",
        "--json",
        "--seconds",
        "32",
        "--plant-config",
        p(&plant),
        "--config",
        p(&relaxed),
        "--profile",
        p(&profile),
        "--capture",
        p(&cap),
    ]);
    let fitted = d.join("fitted.toml");
    let report: serde_json::Value = serde_json::from_str(&run(&[
        "identify",
        "--capture",
        p(&cap),
        "--config",
        p(&relaxed),
        "--out",
        p(&fitted),
        "--json",
    ]))
    .unwrap();
    let s: serde_json::Value = serde_json::from_str(&run(&[
        "demo",
        "--simulated",
        "--quiet",
        "--json",
        "--seconds",
        &seconds,
        "--plant-config",
        p(&plant),
        "--config",
        p(&fitted),
    ]))
    .unwrap();
    eprintln!(
        "identify soak: {} s simulated in {} s wall; bound {} rad/s, delay {} s; tracking RMS {} %; residual {}; faults {}",
        s["duration_s"], s["wall_s"], report["residual_bound_rad_s"], report["torque_delay_s"],
        s["tracking_rms_percent"], s["residual"], s["faults"]
    );
    // Judged on simulated time only: nothing here depends on the host's load.
    assert!(
        s["faults"].as_array().unwrap().is_empty(),
        "faults: {}",
        s["faults"]
    );
    assert_eq!(s["final_state"], "idle", "{s}");
    let secs: f64 = seconds.parse().unwrap();
    assert!(s["duration_s"].as_f64().unwrap() >= secs - 5.0, "{s}");
    assert!(s["tracking_rms_percent"].as_f64().unwrap() <= 0.5, "{s}");
    // the residual stayed far below the bound identify wrote for this speed (3 Hz):
    // scheduled on the speed, interpolated as the daemon does
    let points: Vec<[f64; 2]> =
        serde_json::from_value(report["residual_bound_by_speed"].clone()).unwrap();
    let schedule = vscreen::control::SpeedSchedule::new(&points).unwrap();
    let bound = schedule
        .at(3.0 * std::f64::consts::TAU)
        .unwrap_or(report["residual_bound_rad_s"].as_f64().unwrap());
    eprintln!("bound at 3 Hz: {bound} rad/s");
    assert!(
        s["residual"]["rms_rad_s"].as_f64().unwrap() < bound / 3.0,
        "{s}"
    );
    let _ = std::fs::remove_dir_all(&d);
}
