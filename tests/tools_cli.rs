//! The engineering tools from the outside: run the `vscreen` binary as a user would,
//! parse what it prints (JSON) and writes (CSV, SVG), and check it against the paper.
//!
//! Physical checks are the paper's, qualitatively (issue 2): under 0.05 N*m from
//! q0 = 1.2 rad, qd0 = 1 rad/s, q(0.15 s) lies in 2.3..2.7 rad; f_p with the Table 3
//! "before" masses lies in 0.30..0.40; the optimized f_p beats it by more than 50 %.
//! Bad input must exit non-zero, name the offending argument, and write nothing.
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use serde_json::Value;

fn vscreen(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_vscreen"))
        .args(args)
        .output()
        .expect("vscreen binary runs")
}

fn ok_json(args: &[&str]) -> Value {
    let out = vscreen(args);
    assert!(
        out.status.success(),
        "vscreen {args:?} failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
        panic!(
            "vscreen {args:?}: stdout is not JSON ({e}):\n{}",
            String::from_utf8_lossy(&out.stdout)
        )
    })
}

/// Run, expect failure, return stderr.
fn fails(args: &[&str]) -> String {
    let out = vscreen(args);
    assert!(
        !out.status.success(),
        "vscreen {args:?} should have failed, stdout:\n{}",
        String::from_utf8_lossy(&out.stdout)
    );
    String::from_utf8_lossy(&out.stderr).into_owned()
}

/// A fresh, empty scratch directory for one test.
fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("vscreen-tools-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// The text contents of an SVG's `<text>` elements (labels, ticks, legend entries).
fn svg_texts(svg: &str) -> Vec<String> {
    svg.split("<text")
        .skip(1)
        .filter_map(|t| {
            let body = &t[t.find('>')? + 1..];
            Some(body[..body.find("</text>")?].trim().to_owned())
        })
        .collect()
}

fn num(v: &Value, key: &str) -> f64 {
    v[key]
        .as_f64()
        .unwrap_or_else(|| panic!("{key} missing or not a number in {v}"))
}

fn masses(v: &Value) -> Vec<f64> {
    v["masses_g"]
        .as_array()
        .unwrap_or_else(|| panic!("masses_g missing in {v}"))
        .iter()
        .map(|m| m.as_f64().unwrap())
        .collect()
}

#[test]
fn simulate_paper_case_json_csv_and_figures() {
    let dir = scratch("simulate");
    let csv = dir.join("run.csv");
    let figs = dir.join("figs");
    let j = ok_json(&["simulate", "--json", "--out", s(&csv), "--plot", s(&figs)]);

    // The paper's case: crank from 1.2 rad to ~146 deg (2.55 rad) in 0.15 s.
    assert!((num(&j, "t_s") - 0.15).abs() < 1e-12, "{j}");
    let q = num(&j, "q_rad");
    assert!((2.3..2.7).contains(&q), "q(0.15 s) = {q} rad");
    assert!(
        num(&j, "qd_rad_s") > 1.0,
        "the crank accelerates under 0.05 N*m"
    );
    assert!(num(&j, "qdd_rad_s2").is_finite());
    assert_eq!(j["steps"], 1500);
    assert_eq!(j["run"]["method"], "euler");
    assert_eq!(num(&j["run"], "torque_nm"), 0.05);
    let pf = &j["platform"];
    for key in ["z_m", "alpha_rad", "beta_rad"] {
        assert!(num(pf, key).is_finite(), "platform.{key}");
    }
    // beta stays on the spec's branch, about -28 .. -20 deg.
    let beta_deg = num(pf, "beta_rad").to_degrees();
    assert!((-30.0..-18.0).contains(&beta_deg), "beta = {beta_deg} deg");
    assert_eq!(pf["acc_m_s2"].as_array().map(Vec::len), Some(3));
    assert!(
        j["config"]["params"]["masses_kg"].is_array(),
        "config used is reported"
    );

    // CSV: header with units, initial row + one row per step, last row = JSON state.
    let text = std::fs::read_to_string(&csv).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    for col in [
        "t_s",
        "q_rad",
        "qd_rad_s",
        "qdd_rad_s2",
        "com_x_m",
        "z_m",
        "alpha_rad",
        "beta_rad",
        "v_x_m_s",
        "a_z_m_s2",
        "omega_x_rad_s",
        "eps_z_rad_s2",
    ] {
        assert!(header.contains(&col), "CSV header lacks {col}: {header:?}");
    }
    let rows: Vec<Vec<f64>> = lines
        .map(|l| l.split(',').map(|c| c.parse::<f64>().unwrap()).collect())
        .collect();
    assert_eq!(rows.len(), 1501, "1500 steps + the initial row");
    assert!(rows.iter().all(|r| r.len() == header.len()));
    assert_eq!(rows[0][0], 0.0);
    assert_eq!(rows[0][1], 1.2);
    let last = rows.last().unwrap();
    assert_eq!(last[1], q, "CSV's last q equals the JSON's");
    // Time grows by dt each row.
    assert!(rows
        .windows(2)
        .all(|w| ((w[1][0] - w[0][0]) - 1e-4).abs() < 1e-12));

    // Figures: the paper's Figs. 2, 4-8, each a real SVG with labelled axes and legend.
    for (file, needles) in [
        (
            "fig2_crank.svg",
            &["q (deg)", "qd (rad/s)", "qdd (rad/s^2)", "t (s)"][..],
        ),
        (
            "fig4_displacement.svg",
            &["dx (mm)", "dy (mm)", "dz (mm)", "x", "y", "z"][..],
        ),
        ("fig5_velocity.svg", &["v (m/s)", "x", "y", "z"][..]),
        (
            "fig6_acceleration.svg",
            &["a (m/s^2)", "x", "y", "z", "t (s)"][..],
        ),
        (
            "fig7_angular_velocity.svg",
            &["omega (rad/s)", "x", "y", "z"][..],
        ),
        (
            "fig8_angular_acceleration.svg",
            &["epsilon (rad/s^2)", "x", "y", "z"][..],
        ),
    ] {
        let svg =
            std::fs::read_to_string(figs.join(file)).unwrap_or_else(|e| panic!("{file}: {e}"));
        assert!(svg.contains("<svg"), "{file} is not SVG");
        assert!(svg.contains("<polyline"), "{file} has no curve");
        let texts = svg_texts(&svg);
        for n in needles {
            assert!(
                texts.iter().any(|t| t == n),
                "{file} lacks the text {n:?}: {texts:?}"
            );
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn simulate_rk4_agrees_with_euler_on_the_paper_case() {
    let e = ok_json(&["simulate", "--json"]);
    let r = ok_json(&["simulate", "--json", "--method", "rk4"]);
    assert_eq!(r["run"]["method"], "rk4");
    let (qe, qr) = (num(&e, "q_rad"), num(&r, "q_rad"));
    assert!((qe - qr).abs() < 1e-2, "euler {qe} vs rk4 {qr}");
    assert_ne!(qe, qr, "the two schemes are really different");
}

#[test]
fn simulate_torque_in_nmm_equals_torque_in_nm() {
    let a = ok_json(&["simulate", "--json", "--t-end", "0.01"]);
    let b = ok_json(&[
        "simulate",
        "--json",
        "--t-end",
        "0.01",
        "--torque-nmm",
        "50",
    ]);
    assert_eq!(num(&a, "q_rad"), num(&b, "q_rad"));
    let c = ok_json(&["simulate", "--json", "--t-end", "0.01", "--torque", "0.1"]);
    assert!(num(&c, "qd_rad_s") > num(&a, "qd_rad_s"));
}

#[test]
fn simulate_human_table_names_units() {
    let out = vscreen(&["simulate", "--t-end", "0.01"]);
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    for n in ["rad/s^2", "rad/s", " m/s", "platform beta", "deg"] {
        assert!(text.contains(n), "table lacks {n:?}:\n{text}");
    }
}

#[test]
fn simulate_bad_arguments_are_named_and_write_nothing() {
    let dir = scratch("bad-sim");
    let csv = dir.join("run.csv");
    let figs = dir.join("figs");
    for (args, field) in [
        (&["--dt", "0"][..], "--dt"),
        (&["--dt", "-1e-4"][..], "--dt"),
        (&["--t-end", "0"][..], "--t-end"),
        (&["--t-end", "-0.1"][..], "--t-end"),
        (&["--q0", "nan"][..], "--q0"),
        (&["--qd0", "inf"][..], "--qd0"),
        (&["--torque", "abc"][..], "--torque"),
        (&["--method", "midpoint"][..], "--method"),
        (&["--t-end", "1e6", "--dt", "1e-6"][..], "--t-end"),
        (
            &["--config", "/nonexistent/vscreen.toml"][..],
            "/nonexistent/vscreen.toml",
        ),
    ] {
        let mut a = vec!["simulate", "--out", s(&csv), "--plot", s(&figs), "--json"];
        a.extend_from_slice(args);
        let err = fails(&a);
        assert!(
            err.contains(field),
            "{args:?}: error does not name {field}:\n{err}"
        );
        assert!(!csv.exists(), "{args:?}: a CSV was written");
        assert!(!figs.exists(), "{args:?}: the figure directory was created");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// Output is all or nothing: a run that fails leaves an earlier CSV as it was, and an
/// unwritable `--out` is an error that names it.
#[test]
fn failed_runs_leave_existing_files_untouched() {
    let dir = scratch("untouched");
    let csv = dir.join("run.csv");
    std::fs::write(&csv, "previous run\n").unwrap();
    let cfg = dir.join("open_loop.toml");
    std::fs::write(&cfg, "[geometry]\nl3_m = 0.01\n").unwrap();
    fails(&["simulate", "--out", s(&csv), "--config", s(&cfg)]);
    assert_eq!(std::fs::read_to_string(&csv).unwrap(), "previous run\n");
    let missing = dir.join("no/such/dir/run.csv");
    let err = fails(&["simulate", "--t-end", "0.001", "--out", s(&missing)]);
    assert!(err.contains("--out"), "{err}");
    // No temporary file is left behind either.
    let names: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(names.len(), 2, "{names:?}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// A valid `--config` really changes the mechanism and is reported in the JSON.
#[test]
fn config_file_is_applied_and_reported() {
    let dir = scratch("good-config");
    let friction = dir.join("friction.toml");
    std::fs::write(&friction, "[friction]\nviscous_nm_per_rad_s = 1e-3\n").unwrap();
    let free = ok_json(&["simulate", "--json"]);
    let damped = ok_json(&["simulate", "--json", "--config", s(&friction)]);
    assert!(
        num(&damped, "qd_rad_s") < num(&free, "qd_rad_s"),
        "friction slows the crank"
    );
    assert_eq!(damped["config"]["file"], s(&friction));
    assert_eq!(
        num(
            &damped["config"]["params"]["friction"],
            "viscous_nm_per_rad_s"
        ),
        1e-3
    );
    // Masses from the file are the efficiency's and the optimizer's "before" column.
    let heavy = dir.join("heavy_platform.toml");
    std::fs::write(&heavy, "masses_kg = [0.013, 0.083, 0.065, 0.122, 0.044]\n").unwrap();
    let e = ok_json(&["efficiency", "--json", "--config", s(&heavy)]);
    assert_eq!(masses(&e), vec![13.0, 83.0, 65.0, 122.0, 44.0]);
    let o = ok_json(&[
        "optimize",
        "--json",
        "--pop",
        "8",
        "--iters",
        "2",
        "--config",
        s(&heavy),
    ]);
    assert_eq!(masses(&o["before"]), vec![13.0, 83.0, 65.0, 122.0, 44.0]);
    assert!((num(&o["before"], "f_p") - num(&e, "f_p")).abs() < 1e-12);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn config_files_that_cannot_be_used_are_refused_by_name() {
    let dir = scratch("bad-config");
    let csv = dir.join("run.csv");
    let cases = [
        // A rocker too short to close the four-bar anywhere near the turn.
        (
            "short_rocker.toml",
            "[geometry]\nl3_m = 0.01\n",
            "cannot assemble",
        ),
        (
            "negative_mass.toml",
            "masses_kg = [0.013, -0.083, 0.065, 0.082, 0.044]\n",
            "masses_kg",
        ),
        ("typo.toml", "[geometry]\nl3 = 0.156\n", "l3"),
        ("not_toml.toml", "this is = = not toml", "line 1"),
    ];
    for (file, text, needle) in cases {
        let path = dir.join(file);
        std::fs::write(&path, text).unwrap();
        for cmd in ["simulate", "efficiency"] {
            let mut a = vec![cmd, "--json", "--config", s(&path)];
            if cmd == "simulate" {
                a.extend_from_slice(&["--out", s(&csv)]);
            }
            let err = fails(&a);
            assert!(
                err.contains(needle),
                "{cmd} {file}: error lacks {needle:?}:\n{err}"
            );
            assert!(
                err.contains(file),
                "{cmd} {file}: error does not name the file:\n{err}"
            );
        }
        assert!(!csv.exists());
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn efficiency_of_the_paper_masses() {
    let j = ok_json(&["efficiency", "--json"]);
    let f_p = num(&j, "f_p");
    assert!((0.30..0.40).contains(&f_p), "f_p = {f_p}");
    assert_eq!(masses(&j), vec![13.0, 83.0, 65.0, 82.0, 44.0]);
    let same = ok_json(&["efficiency", "--json", "--masses", "13,83,65,82,44"]);
    // Same masses, given in grams instead of the reference's kilograms.
    assert!((num(&same, "f_p") - f_p).abs() < 1e-12);
    // A heavier platform carries a larger share of the kinetic energy.
    let heavy = ok_json(&["efficiency", "--json", "--masses", "13,83,65,122,44"]);
    assert!(num(&heavy, "f_p") > f_p);
}

#[test]
fn efficiency_plot_shows_zeta_over_the_turn() {
    let dir = scratch("eff-plot");
    let out = vscreen(&["efficiency", "--plot", s(&dir)]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("f_p"), "{text}");
    let svg = std::fs::read_to_string(dir.join("zeta_p.svg")).unwrap();
    assert!(svg.contains("<svg") && svg.contains("<polyline"));
    assert!(svg.contains("q (deg)") && svg.contains("zeta_p"));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn efficiency_bad_masses_are_named() {
    for (m, needle) in [
        ("13,83,65,82", "got 4"),
        ("13,83,65,82,44,5", "got 6"),
        ("13,-83,65,82,44", "m2"),
        ("13,83,0,82,44", "m3"),
        ("13,83,65,nan,44", "m4"),
        ("13,83,65,82,x", "m5"),
    ] {
        let err = fails(&["efficiency", "--json", "--masses", m]);
        assert!(err.contains("--masses"), "{m}: {err}");
        assert!(err.contains(needle), "{m}: error lacks {needle:?}: {err}");
    }
}

#[test]
fn optimize_improves_f_p_within_bounds_and_writes_fig9() {
    let dir = scratch("optimize");
    let j = ok_json(&[
        "optimize",
        "--json",
        "--pop",
        "20",
        "--iters",
        "40",
        "--seed",
        "3",
        "--plot",
        s(&dir),
    ]);
    let before = &j["before"];
    let after = &j["after"];
    assert_eq!(masses(before), vec![13.0, 83.0, 65.0, 82.0, 44.0]);
    let (f0, f1) = (num(before, "f_p"), num(after, "f_p"));
    assert!((0.30..0.40).contains(&f0), "before f_p = {f0}");
    assert!(f1 > 1.5 * f0, "after f_p {f1} is not > 1.5 x before {f0}");
    let m = masses(after);
    assert_eq!(m.len(), 5);
    let bounds = [
        (7.0, 25.0),
        (44.0, 176.0),
        (33.0, 124.0),
        (21.0, 122.0),
        (22.0, 66.0),
    ];
    for (i, (mi, (lo, hi))) in m.iter().zip(bounds).enumerate() {
        assert!(
            (lo..=hi).contains(mi),
            "m{} = {mi} g outside {lo}..{hi}",
            i + 1
        );
    }
    let total: f64 = m.iter().sum();
    assert!(total >= 236.0 - 1e-9, "sum {total} g < m_min");
    // History: one best f_p per generation, never decreasing (DE keeps its best).
    let h: Vec<f64> = j["history"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    assert!(h.len() >= 40, "history has {} entries", h.len());
    assert!(h.windows(2).all(|w| w[1] >= w[0]), "history decreases");
    assert!((h.last().unwrap() - f1).abs() < 1e-12);
    let ex = &j["exact_optimum"];
    assert!(
        num(ex, "f_p") >= f1 - 1e-9,
        "DE beat the exact optimum: {ex}"
    );
    assert_eq!(masses(ex).len(), 5);
    let zeta = std::fs::read_to_string(dir.join("zeta_p_before_after.svg")).unwrap();
    assert!(
        zeta.contains("<polyline") && zeta.contains("before (f_p") && zeta.contains("after (f_p")
    );
    let svg = std::fs::read_to_string(dir.join("fig9_convergence.svg")).unwrap();
    assert!(svg.contains("<svg") && svg.contains("<polyline") && svg.contains("best f_p"));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn optimize_is_deterministic_under_a_seed() {
    let a = ok_json(&[
        "optimize", "--json", "--pop", "10", "--iters", "5", "--seed", "7",
    ]);
    let b = ok_json(&[
        "optimize", "--json", "--pop", "10", "--iters", "5", "--seed", "7",
    ]);
    assert_eq!(a["after"], b["after"]);
    assert_eq!(a["history"], b["history"]);
}

#[test]
fn optimize_prints_table3() {
    let out = vscreen(&["optimize", "--pop", "10", "--iters", "5"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8_lossy(&out.stdout);
    for n in [
        "m1/g",
        "m5/g",
        "f_p",
        "Before",
        "After",
        "Change (%)",
        "exact optimum",
    ] {
        assert!(text.contains(n), "Table 3 lacks {n:?}:\n{text}");
    }
}

#[test]
fn optimize_bad_arguments_are_named() {
    for (args, field) in [
        (&["--pop", "2"][..], "--pop"),
        (&["--pop", "-5"][..], "--pop"),
        (&["--iters", "0"][..], "--iters"),
        (&["--m-min", "nan"][..], "--m-min"),
        (&["--m-min", "-1"][..], "--m-min"),
        (&["--m-min", "1000"][..], "--m-min"),
        (&["--seed", "x"][..], "--seed"),
    ] {
        let mut a = vec!["optimize", "--json"];
        a.extend_from_slice(args);
        let err = fails(&a);
        assert!(
            err.contains(field),
            "{args:?}: error does not name {field}:\n{err}"
        );
    }
}

/// Runs `vscreen args` to completion and returns (success, stdout, stderr, the child's
/// peak RSS in KiB from wait4's rusage: this child only, not the test's other children).
fn run_measured(args: &[&str]) -> (bool, String, String, i64) {
    use std::io::Read as _;
    // reaped below by wait4 (for this child's own rusage), not by Child::wait
    #[allow(clippy::zombie_processes)]
    let mut child = Command::new(env!("CARGO_BIN_EXE_vscreen"))
        .args(args)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("vscreen binary runs");
    let mut out = child.stdout.take().unwrap();
    let mut err = child.stderr.take().unwrap();
    let t_out = std::thread::spawn(move || {
        let mut s = String::new();
        let _ = out.read_to_string(&mut s);
        s
    });
    let t_err = std::thread::spawn(move || {
        let mut s = String::new();
        let _ = err.read_to_string(&mut s);
        s
    });
    let mut status = 0;
    // SAFETY: an all-zero rusage is a valid value to be filled in.
    let mut ru: libc::rusage = unsafe { std::mem::zeroed() };
    // SAFETY: waits for our own child, by its pid, with valid pointers.
    let pid = unsafe { libc::wait4(child.id() as libc::pid_t, &mut status, 0, &mut ru) };
    assert_eq!(pid, child.id() as libc::pid_t, "wait4");
    let ok = libc::WIFEXITED(status) && libc::WEXITSTATUS(status) == 0;
    (
        ok,
        t_out.join().unwrap(),
        t_err.join().unwrap(),
        ru.ru_maxrss,
    )
}

/// Issue 10 item 11: `simulate --t-end 1000 --dt 1e-4` kept every sample (2.4 GB RSS)
/// with neither `--out` nor `--plot`. Memory no longer grows with the run: 1e6 steps
/// (380 MB of samples before) stay under 64 MiB as a summary, and 3e5 steps streaming the
/// CSV and drawing decimated figures (~300 MB before); the CSV still has every row, and the summary is the
/// same final state as a short run's last row.
#[test]
fn simulate_memory_does_not_grow_with_the_run() {
    let dir = scratch("sim-memory");
    let csv = dir.join("long.csv");
    let figs = dir.join("figs");
    let long = ["simulate", "--json", "--t-end", "10", "--dt", "1e-5"];
    let (ok, out, err, summary_kib) = run_measured(&long);
    assert!(ok, "{err}");
    let j: Value = serde_json::from_str(&out).unwrap();
    assert_eq!(j["steps"], 1_000_000);
    assert_eq!(num(&j, "t_s"), 10.0);
    // with files: 3e5 steps (the CSV is ~180 MB; kept whole, 300 MB of text and samples)
    let shorter = ["simulate", "--json", "--t-end", "3", "--dt", "1e-5"];
    let (ok, out_short, err, _) = run_measured(&shorter);
    assert!(ok, "{err}");
    let mut with_files = shorter.to_vec();
    with_files.extend_from_slice(&["--out", s(&csv), "--plot", s(&figs)]);
    let (ok, out2, err, files_kib) = run_measured(&with_files);
    assert!(ok, "{err}");
    // the same run, the same answer
    let j: Value = serde_json::from_str(&out_short).unwrap();
    let j2: Value = serde_json::from_str(&out2).unwrap();
    assert_eq!(j["q_rad"], j2["q_rad"]);
    eprintln!(
        "peak RSS: summary of 1e6 steps {summary_kib} KiB, 3e5 steps with files {files_kib} KiB"
    );
    for (what, kib) in [("summary", summary_kib), ("--out and --plot", files_kib)] {
        assert!(kib < 64 * 1024, "{what}: peak RSS {kib} KiB");
    }
    // every step in the CSV, the last row the summary's state
    let text = std::fs::read_to_string(&csv).unwrap();
    let rows: Vec<&str> = text.lines().collect();
    assert_eq!(rows.len(), 1 + 300_001);
    let last: Vec<f64> = rows[rows.len() - 1]
        .split(',')
        .map(|c| c.parse().unwrap())
        .collect();
    assert_eq!(last[1], num(&j, "q_rad"));
    // the figures were drawn (from the decimated samples)
    assert!(figs.join("fig2_crank.svg").exists());
    let _ = std::fs::remove_dir_all(&dir);
}

/// Issue 10 item 11: the typos each get a refusal naming the argument and the bound
/// (`--dt 1e9` reported 0 steps and the state at t = 0 with exit 0; `--q0 1e17` froze
/// q; `demo --seconds 1e300` ran 0 s and printed "RMS NaN", 1e7 aborted allocating).
#[test]
fn typos_in_the_tools_are_refused_naming_the_bound() {
    for (args, want) in [
        (
            &["simulate", "--dt", "1e9"][..],
            &["--dt", "--t-end", "longer"][..],
        ),
        (&["simulate", "--q0", "1e17"][..], &["--q0", "1e6"][..]),
        (&["simulate", "--q0", "-1e17"][..], &["--q0", "1e6"][..]),
        (
            &["demo", "--simulated", "--seconds", "1e300"][..],
            &["--seconds", "2678400"][..],
        ),
        (
            &["demo", "--simulated", "--seconds", "1e7"][..],
            &["--seconds", "2678400"][..],
        ),
    ] {
        let (ok, _, err, kib) = run_measured(args);
        assert!(!ok, "{args:?} should be refused");
        for w in want {
            assert!(err.contains(w), "{args:?}: no {w:?} in\n{err}");
        }
        assert!(!err.contains("panicked"), "{args:?}: {err}");
        assert!(kib < 64 * 1024, "{args:?}: peak RSS {kib} KiB");
    }
    // the edges that are fine still run: a step equal to the run, an angle of 1e6 rad
    let j = ok_json(&["simulate", "--json", "--t-end", "0.01", "--dt", "0.01"]);
    assert_eq!(j["steps"], 1);
    let j = ok_json(&["simulate", "--json", "--t-end", "0.01", "--q0", "1e6"]);
    assert!(num(&j, "q_rad") > 1e6, "{j}");
}
