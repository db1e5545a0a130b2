//! Issue 12 acceptance: the controller meets machines as built whose mismatch the fit
//! is not told, learns them with `vscreen identify` from a capture, and then runs on
//! the fitted model: friction within 25 % of the plant's, a residual that falls, no
//! false trip, jam and broken strut still caught within 200 ms. Everything in
//! simulated time through the real binary (`vscreen demo --simulated`).
//!
//! The capture is taken as at commissioning: the shipped excitation
//! `profiles/identify.toml` (a speed sequence: ramps up and down between holds at 1 to
//! 5 Hz), and as the model is not known yet, with a config whose residual fault is
//! relaxed (`RELAXED`); the fitted config then carries the thresholds the fit derived.

use std::path::{Path, PathBuf};
use std::process::Command;
use vscreen::can::Clock;
use vscreen::config::DaemonConfig;
use vscreen::control::core::Command as CoreCommand;
use vscreen::control::fault::FaultCode;
use vscreen::control::profile::{ProfileLimits, TorqueProfile};
use vscreen::daemon::controller::Links;
use vscreen::daemon::sim::{with_daemon_drive_settings, SimRig};
use vscreen::tools::identify::MAX_COND;
use vscreen_plant::mechanism::Mechanism;
use vscreen_plant::{Fault, FaultKind, FaultPlan, PlantConfig};

const BIN: &str = env!("CARGO_BIN_EXE_vscreen");

const RELAXED: &str = "[bus]\niface = \"virtual\"\n[model]\nrotor_inertia_kg_m2 = 4e-5\n[faults]\nresidual_bound_rad_s = 20.0\nload_bound_nm = 0.3\n";

fn dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("vscreen-identify-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn run(args: &[&str]) -> (bool, String, String) {
    let out = Command::new(BIN).args(args).output().unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// The shipped identification profile.
fn identify_profile() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("profiles/identify.toml")
}

/// Long enough for the identify sequence (25 s to its last target), 4 s of its final
/// 3 Hz hold and the stop.
const SEQUENCE_RUN_S: &str = "32";

fn demo(plant: &Path, config: &Path, seconds: &str, capture: Option<&Path>) -> serde_json::Value {
    demo_with(plant, config, seconds, capture, None)
}

fn demo_with(
    plant: &Path,
    config: &Path,
    seconds: &str,
    capture: Option<&Path>,
    profile: Option<&Path>,
) -> serde_json::Value {
    let mut a = vec![
        "demo",
        "--simulated",
        "--quiet",
        "--json",
        "--seconds",
        seconds,
        "--plant-config",
        plant.to_str().unwrap(),
        "--config",
        config.to_str().unwrap(),
    ];
    if let Some(c) = capture {
        a.push("--capture");
        a.push(c.to_str().unwrap());
    }
    if let Some(p) = profile {
        a.push("--profile");
        a.push(p.to_str().unwrap());
    }
    let (ok, out, err) = run(&a);
    assert!(ok, "demo failed: {err}");
    serde_json::from_str(&out).unwrap()
}

/// A small deterministic generator for the perturbed plants (not the plant's own).
struct Lcg(u64);
impl Lcg {
    fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        lo + (hi - lo) * ((self.0 >> 11) as f64 / (1u64 << 53) as f64)
    }
}

/// The as-built default perturbed at random as one build differs from the next:
/// masses ±10 %, inertias ±15 %, every joint's friction ×0.5..1.6 (Coulomb and
/// viscous apart) with its break-away 1.1..1.6x its Coulomb level and a Stribeck
/// speed of 0.02..0.2 rad/s; the torque constant 0.93..1.03, ripple 0.5..3 % and
/// cogging 1..4 mN*m at any phase, the current loop's bandwidth 1..2 kHz; the
/// coupling 150..500 N*m/rad (resonance ~310..560 Hz) with a damping ratio
/// 0.05..0.2; encoder noise 0.2..1.0 count and eccentricity 0.5..3 mrad at any
/// phase. The test never reads the values back except through the plant's own
/// equivalent friction.
fn perturbed_plant(seed: u64) -> PlantConfig {
    let mut r = Lcg(seed);
    let mut p = PlantConfig::default();
    for m in &mut p.model.masses_kg {
        *m *= r.uniform(0.9, 1.1);
    }
    for s in &mut p.build.inertia_scale {
        *s *= r.uniform(0.85, 1.15);
    }
    let f = &mut p.build.friction;
    for j in [
        &mut f.r1, &mut f.r2, &mut f.r3, &mut f.r4, &mut f.r5, &mut f.s6, &mut f.s7,
    ] {
        j.coulomb_nm *= r.uniform(0.5, 1.6);
        j.static_nm = j.coulomb_nm * r.uniform(1.1, 1.6);
        j.stribeck_rad_s = r.uniform(0.02, 0.2);
        j.viscous_nm_per_rad_s *= r.uniform(0.5, 1.6);
    }
    let tau = std::f64::consts::TAU;
    let t = &mut p.build.torque;
    t.kt_ratio = r.uniform(0.93, 1.03);
    t.ripple = r.uniform(0.005, 0.03);
    t.ripple_phase_rad = r.uniform(0.0, tau);
    t.cogging_nm = r.uniform(1e-3, 4e-3);
    t.cogging_phase_rad = r.uniform(0.0, tau);
    t.current_bandwidth_hz = r.uniform(1000.0, 2000.0);
    let c = &mut p.build.coupling;
    c.stiffness_nm_per_rad = r.uniform(150.0, 500.0);
    c.damping_ratio = r.uniform(0.05, 0.2);
    let e = &mut p.build.encoder;
    e.noise_counts_std = r.uniform(0.2, 1.0);
    e.eccentricity_rad = r.uniform(0.5e-3, 3e-3);
    e.eccentricity_phase_rad = r.uniform(0.0, tau);
    p.validate().unwrap();
    p
}

/// The whole acceptance on one plant: learned from the identify sequence, friction
/// within 25 %, the hold on the fitted model against the unfitted one, a jam and a
/// broken strut caught within 200 ms.
fn accept(name: &str, plant: &PlantConfig) {
    let learned = learn(name, plant);
    check_report(&learned.report);
    check_friction(plant, &learned.report);
    let d = dir(name);
    check_hold(&d.join("plant.toml"), &learned);
    let cfg = DaemonConfig::load(&learned.fitted).unwrap();
    check_detection(&cfg, plant);
    let _ = std::fs::remove_dir_all(d);
}

/// What identify reports on a good capture: the energy equations explained (R^2),
/// every parameter it fitted with a finite positive standard error, the inertia and
/// both friction coefficients among them, and the kept combinations each of unit
/// norm with the best determined first.
fn check_report(r: &serde_json::Value) {
    let r2 = r["r2"].as_f64().unwrap();
    assert!(r2 > 0.999, "R^2 {r2}");
    assert!(r2 > r["r2_base"].as_f64().unwrap());
    let params = r["params"].as_array().unwrap();
    for p in params.iter().filter(|p| p["fitted"] == true) {
        let (v, se) = (
            p["value"].as_f64().unwrap(),
            p["std_error"].as_f64().unwrap(),
        );
        assert!(se.is_finite() && se > 0.0, "{p}");
        assert!(se < 0.2 * v.abs(), "{} poorly determined: {p}", p["name"]);
    }
    for name in [
        "rotor_inertia_kg_m2",
        "friction.viscous_nm_per_rad_s",
        "friction.coulomb_nm",
    ] {
        assert!(
            params
                .iter()
                .any(|p| p["name"] == name && p["fitted"] == true),
            "{name} not fitted"
        );
    }
    let combos = r["identifiable"].as_array().unwrap();
    assert!(!combos.is_empty());
    assert_eq!(combos[0]["relative_singular_value"].as_f64(), Some(1.0));
    for c in combos {
        let s = c["relative_singular_value"].as_f64().unwrap();
        assert!((1.0 / MAX_COND..=1.0).contains(&s), "{c}");
        // weights above 0.1 are listed: their squares sum to at most 1
        let w2: f64 = c["weights"]
            .as_array()
            .unwrap()
            .iter()
            .map(|w| w[1].as_f64().unwrap().powi(2))
            .sum();
        assert!(w2 <= 1.0 + 1e-9 && w2 > 0.3, "{c}");
    }
}

struct Learned {
    fitted: PathBuf,
    report: serde_json::Value,
    base_demo: serde_json::Value,
}

/// Capture the identify sequence on the plant with the relaxed config, fit, and
/// return the fitted config (and the unfitted model's 12 s hold at 3 Hz, to compare).
fn learn(name: &str, plant: &PlantConfig) -> Learned {
    let d = dir(name);
    let plant_file = d.join("plant.toml");
    std::fs::write(&plant_file, toml::to_string(plant).unwrap()).unwrap();
    let relaxed = d.join("relaxed.toml");
    std::fs::write(&relaxed, RELAXED).unwrap();
    let cap = d.join("cap.log");
    let capture_run = demo_with(
        &plant_file,
        &relaxed,
        SEQUENCE_RUN_S,
        Some(&cap),
        Some(&identify_profile()),
    );
    assert!(
        capture_run["faults"].as_array().unwrap().is_empty(),
        "the identify run faulted: {}",
        capture_run["faults"]
    );
    let base_demo = demo(&plant_file, &relaxed, "12", None);
    let fitted = d.join("fitted.toml");
    let (ok, out, err) = run(&[
        "identify",
        "--capture",
        cap.to_str().unwrap(),
        "--config",
        relaxed.to_str().unwrap(),
        "--out",
        fitted.to_str().unwrap(),
        "--json",
    ]);
    assert!(ok, "identify failed: {err}");
    let report: serde_json::Value = serde_json::from_str(&out).unwrap();
    // The written file is a daemon config with the fitted model in it.
    let cfg = DaemonConfig::load(&fitted).unwrap();
    cfg.model().unwrap();
    Learned {
        fitted,
        report,
        base_demo,
    }
}

fn param(report: &serde_json::Value, name: &str) -> f64 {
    report["params"]
        .as_array()
        .unwrap()
        .iter()
        .find(|p| p["name"] == name)
        .unwrap()["value"]
        .as_f64()
        .unwrap()
}

/// Fitted friction against the plant's own equivalent crank friction (delivered
/// torque; the fit's is in commanded torque, the plant's divided by its kt_ratio,
/// a bias of a few percent the 25 % bound includes).
fn check_friction(plant: &PlantConfig, report: &serde_json::Value) {
    let (b, c) = Mechanism::new(plant)
        .unwrap()
        .equivalent_crank_friction()
        .unwrap();
    let fb = param(report, "friction.viscous_nm_per_rad_s");
    let fc = param(report, "friction.coulomb_nm");
    eprintln!(
        "friction: viscous fitted {fb:.4e} vs plant {b:.4e} ({:+.1} %), Coulomb fitted {fc:.4e} vs plant {c:.4e} ({:+.1} %); kt_ratio {}",
        (fb / b - 1.0) * 100.0,
        (fc / c - 1.0) * 100.0,
        plant.build.torque.kt_ratio
    );
    assert!((fb / b - 1.0).abs() <= 0.25, "viscous {fb} vs {b}");
    assert!((fc / c - 1.0).abs() <= 0.25, "Coulomb {fc} vs {c}");
}

/// The fitted model against the unfitted one on the same plant, holding 3 Hz.
fn check_hold(plant_file: &Path, learned: &Learned) {
    let r = &learned.report;
    let (mb, mf) = (
        r["monitor_rms_max_base_rad_s"].as_f64().unwrap(),
        r["monitor_rms_max_rad_s"].as_f64().unwrap(),
    );
    let fitted_demo = demo(plant_file, &learned.fitted, "12", None);
    let res = |d: &serde_json::Value| d["residual"]["rms_rad_s"].as_f64().unwrap();
    let (rb, rf) = (res(&learned.base_demo), res(&fitted_demo));
    let (tb, tf) = (
        learned.base_demo["tracking_rms_percent"].as_f64().unwrap(),
        fitted_demo["tracking_rms_percent"].as_f64().unwrap(),
    );
    eprintln!(
        "residual monitor RMS (0.1 s) on the capture: base {mb:.4} -> fitted {mf:.4} rad/s ({:.1}x); per-tick residual RMS over the hold: base {rb:.4} -> fitted {rf:.4} rad/s ({:.2}x); tracking {tb:.3} % -> {tf:.3} %; R^2 {} -> {}; torque delay {} s",
        mb / mf,
        rb / rf,
        r["r2_base"],
        r["r2"],
        r["torque_delay_s"]
    );
    assert!(
        fitted_demo["faults"].as_array().unwrap().is_empty(),
        "fitted run faulted: {}",
        fitted_demo["faults"]
    );
    assert!(mb / mf >= 3.0, "monitor RMS {mb} -> {mf}");
    // The virtual drive applies a command at its next 1 kHz service: at least one loop
    // period by construction; its current loop and encoder estimate add less than one
    // more (measured 1.75 ms).
    let delay_s = r["torque_delay_s"].as_f64().unwrap();
    assert!(
        (1e-3..2.5e-3).contains(&delay_s),
        "torque delay {delay_s} s"
    );
    // The 3x on the steady-state residual. It was 2.1-2.6x while the
    // prediction ignored the torque delay (a floor of 0.29 rad/s even on the exact
    // twin); with the delay identify measures, ~16x (08:59 UTC).
    assert!(rb / rf >= 3.0, "per-tick residual {rb} -> {rf}");
    // The 0.5 %: 0.8 % before the feedforward was taken at the angle where
    // the torque acts (the delay again); 0.14-0.2 % after.
    assert!(tf <= 0.5, "tracking {tb} -> {tf} %");
    assert!(tf < tb, "tracking {tb} -> {tf}");
}

/// How long after `at_s` the fitted controller latches a fault on this plant.
fn detection_s(cfg: &DaemonConfig, plant: &PlantConfig, kind: FaultKind) -> (f64, FaultCode) {
    let at_s = 3.0;
    let mut r = SimRig::new(
        cfg,
        with_daemon_drive_settings(plant.clone()),
        FaultPlan::new(vec![Fault { at_s, kind }]).unwrap(),
        Links::default(),
    )
    .unwrap();
    let limits = ProfileLimits {
        torque_nm: cfg.limits.torque_nm,
        speed_rad_s: cfg.limits.speed_rad_s,
    };
    r.run_for(0.05, |_, _| {});
    r.ctl
        .core_mut()
        .apply_profile(TorqueProfile::speed_hold("hold", 3.0, 1.0, limits), 0)
        .unwrap();
    r.ctl.inject_command(CoreCommand::Start);
    for _ in 0..10_000 {
        let rep = r.step();
        let t = r.clock.now_ns() as f64 * 1e-9;
        if let Some(f) = rep.step.new_fault {
            assert!(t >= at_s, "false trip at {t:.3} s: {f:?}");
            return (t - at_s, f);
        }
    }
    panic!("{kind:?} not detected");
}

/// The 200 ms for a jam and a broken strut, holding 3 Hz on the fitted config.
/// The strut took 239 ms while the bound was one number for every speed (3x the worst
/// healthy RMS anywhere in the capture, 0.54 rad/s, set at 1 and 5 Hz, 7x the healthy
/// level at 3 Hz): its first ~0.19 s give a residual of 0.2-0.4 rad/s, of one sign, and
/// only the platform's swing through afterwards crossed 0.54. The RMS filter's 0.1 s
/// cost ~10 ms of it (5 ms filter: 228 ms). With the bounds scheduled on the speed and
/// the mean checked as well as the RMS (`control::residual`), it is caught in the
/// first phase.
fn check_detection(cfg: &DaemonConfig, plant: &PlantConfig) {
    for kind in [FaultKind::Jam { friction_nm: 0.4 }, FaultKind::BrokenStrut] {
        let (dt, f) = detection_s(cfg, plant, kind);
        eprintln!("{kind:?}: {f:?} {:.0} ms after it began", dt * 1e3);
        assert!(dt <= 0.2, "{kind:?} took {dt} s");
    }
}

#[test]
fn the_as_built_prototype_is_learned_and_its_faults_still_caught() {
    accept("default", &PlantConfig::default());
}

#[test]
fn seeded_random_plants_are_learned_too() {
    for seed in [7u64, 1234] {
        accept(&format!("seed{seed}"), &perturbed_plant(seed));
    }
}

/// A plant the fit was never tuned on, through the same acceptance:
/// `VSCREEN_IDENTIFY_PLANT=plant.toml cargo test -p vscreen --test identify outside`.
/// Without it, a third seed, which no figure in the README was measured on.
#[test]
fn an_outside_plant_is_learned_too() {
    let plant = match std::env::var_os("VSCREEN_IDENTIFY_PLANT") {
        Some(path) => {
            let text = std::fs::read_to_string(&path)
                .unwrap_or_else(|e| panic!("VSCREEN_IDENTIFY_PLANT={path:?}: {e}"));
            let p = PlantConfig::from_toml_str(&text)
                .unwrap_or_else(|e| panic!("VSCREEN_IDENTIFY_PLANT={path:?}: {e}"));
            eprintln!("plant from VSCREEN_IDENTIFY_PLANT={path:?}");
            p
        }
        None => perturbed_plant(2026),
    };
    accept("outside", &plant);
}

/// Item 3: the identify sequence excites what the fit needs better than the demo's
/// speed-hold run with its ramps: the (inertia, viscous, Coulomb) columns' condition
/// number is much lower (measured 2026-12-15 08:30 UTC on the as-built default:
/// sequence 7.3, speed-hold run 20.4).
#[test]
fn the_identify_sequence_excites_better_than_a_speed_hold_run() {
    let d = dir("excite");
    let plant_file = d.join("plant.toml");
    std::fs::write(&plant_file, "").unwrap();
    let relaxed = d.join("relaxed.toml");
    std::fs::write(&relaxed, RELAXED).unwrap();
    let cond = |cap: &Path| -> f64 {
        let (ok, out, err) = run(&[
            "identify",
            "--capture",
            cap.to_str().unwrap(),
            "--config",
            relaxed.to_str().unwrap(),
            "--out",
            d.join("f.toml").to_str().unwrap(),
            "--json",
        ]);
        assert!(ok, "identify failed: {err}");
        let r: serde_json::Value = serde_json::from_str(&out).unwrap();
        r["cond_inertia_friction"].as_f64().unwrap()
    };
    let seq = d.join("seq.log");
    demo_with(
        &plant_file,
        &relaxed,
        SEQUENCE_RUN_S,
        Some(&seq),
        Some(&identify_profile()),
    );
    let hold = d.join("hold.log");
    demo(&plant_file, &relaxed, "20", Some(&hold));
    let (cs, ch) = (cond(&seq), cond(&hold));
    // --plot: measured against predicted torque over the crank angle, before and after
    let plots = d.join("plots");
    let (ok, _, err) = run(&[
        "identify",
        "--capture",
        seq.to_str().unwrap(),
        "--config",
        relaxed.to_str().unwrap(),
        "--out",
        d.join("f.toml").to_str().unwrap(),
        "--plot",
        plots.to_str().unwrap(),
    ]);
    assert!(ok, "identify --plot failed: {err}");
    for (file, title) in [
        ("torque-before.svg", "base model"),
        ("torque-after.svg", "fitted model"),
    ] {
        let svg = std::fs::read_to_string(plots.join(file)).unwrap();
        assert!(
            svg.starts_with("<svg") || svg.starts_with("<?xml"),
            "{file}: not SVG"
        );
        assert!(svg.trim_end().ends_with("</svg>"), "{file}: truncated");
        for want in [
            title,
            "measured (commanded)",
            "predicted",
            "crank angle (deg)",
        ] {
            assert!(svg.contains(want), "{file} lacks {want:?}");
        }
        // both series drawn: one polyline or path per series at least
        let lines = svg.matches("<polyline").count() + svg.matches("<path").count();
        assert!(lines >= 2, "{file}: {lines} lines drawn");
    }
    eprintln!("condition number (inertia, viscous, Coulomb): identify sequence {cs:.1}, speed-hold run {ch:.1}");
    assert!(cs < 10.0, "sequence {cs}");
    assert!(cs < 0.5 * ch, "sequence {cs} vs speed hold {ch}");
    let _ = std::fs::remove_dir_all(d);
}

/// A capture of the hold alone (one speed, no ramp) cannot tell inertia, viscous and
/// Coulomb friction apart: refused, saying why, and pointing to the shipped excitation.
#[test]
fn a_capture_at_one_speed_is_refused_saying_why() {
    let d = dir("onespeed");
    let plant_file = d.join("plant.toml");
    std::fs::write(&plant_file, "").unwrap();
    let relaxed = d.join("relaxed.toml");
    std::fs::write(&relaxed, RELAXED).unwrap();
    let cap = d.join("cap.log");
    demo(&plant_file, &relaxed, "20", Some(&cap));
    let text = std::fs::read_to_string(&cap).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    let t = |l: &str| -> f64 { l[1..l.find(')').unwrap()].parse().unwrap() };
    let t0 = t(lines[0]);
    let hold: Vec<&str> = lines
        .iter()
        .copied()
        .filter(|l| (6.0..14.0).contains(&(t(l) - t0)))
        .collect();
    let cut = d.join("hold.log");
    std::fs::write(&cut, hold.join("\n") + "\n").unwrap();
    let (ok, _, err) = run(&[
        "identify",
        "--capture",
        cut.to_str().unwrap(),
        "--config",
        relaxed.to_str().unwrap(),
        "--out",
        d.join("f.toml").to_str().unwrap(),
    ]);
    eprintln!("{err}");
    assert!(!ok);
    assert!(err.contains("does not excite enough"), "{err}");
    assert!(err.contains("condition number"), "{err}");
    assert!(err.contains("run profiles/identify.toml"), "{err}");
    assert!(
        identify_profile().exists(),
        "the refusal points to a file that is shipped"
    );
    assert!(
        !d.join("f.toml").exists(),
        "nothing written for a refused capture"
    );
    let _ = std::fs::remove_dir_all(d);
}
