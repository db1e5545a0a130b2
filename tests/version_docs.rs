//! `vscreen --version` (version, commit, CANSimple dialects) and the man pages and
//! completions `vscreen generate-docs` writes for the Debian package (issue 17).
//!
//! The commit must be the one the tree is at (`git rev-parse HEAD`), and a source
//! tarball without `.git` must still tell it: `git archive` substitutes
//! `build/commit.txt` (export-subst), `cargo package` writes `.cargo_vcs_info.json`;
//! the build script's parsers of both are tested here on what those tools write.
use std::path::PathBuf;
use std::process::Command;

#[path = "../build/git_commit.rs"]
mod git_commit;

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn vscreen(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_vscreen"))
        .args(args)
        .output()
        .expect("vscreen runs")
}

/// `git rev-parse HEAD` of the source tree, if it is a git checkout with git installed.
/// Under CI=true the tree is a clone: not finding it is a failure there.
fn head() -> Option<String> {
    let out = Command::new("git")
        .arg("-C")
        .arg(repo())
        .args(["rev-parse", "HEAD"])
        .output();
    match out {
        Ok(o) if o.status.success() => Some(String::from_utf8_lossy(&o.stdout).trim().into()),
        _ if std::env::var("CI").as_deref() == Ok("true") => {
            panic!("CI=true but the source tree is not a git checkout with git installed")
        }
        _ => {
            eprintln!("skipped: not a git checkout (or git missing)");
            None
        }
    }
}

#[test]
fn version_names_the_version_the_commit_and_the_dialects() {
    let out = vscreen(&["--version"]);
    assert!(out.status.success());
    let text = String::from_utf8(out.stdout).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(
        lines[0],
        format!("vscreen {}", env!("CARGO_PKG_VERSION")),
        "{text}"
    );
    if let Some(head) = head() {
        assert_eq!(lines[1], format!("commit {head}"), "{text}");
    }
    let dialects = lines
        .iter()
        .find_map(|l| l.strip_prefix("CANSimple dialects: "))
        .unwrap_or_else(|| panic!("no dialects line:\n{text}"));
    let names: Vec<&str> = dialects
        .split("; ")
        .map(|d| d.split(' ').next().unwrap())
        .collect();
    assert_eq!(names, ["0.6", "0.5"], "{text}");
    // -V stays the one-line form scripts parse
    let short = String::from_utf8(vscreen(&["-V"]).stdout).unwrap();
    assert_eq!(
        short.trim(),
        format!("vscreen {}", env!("CARGO_PKG_VERSION"))
    );
}

#[test]
fn the_commit_parsers_read_what_git_archive_and_cargo_package_write() {
    let sha = "a2264123176214c5e562bf0ab1f051a955eec2f3";
    // build/commit.txt in a checkout: not substituted, so no commit from it
    let committed = std::fs::read_to_string(repo().join("build/commit.txt")).unwrap();
    assert_eq!(git_commit::from_export_subst(&committed), None);
    assert_eq!(
        git_commit::from_export_subst(&committed.replace("$Format:%H$", sha)),
        Some(sha.into())
    );
    // the shape cargo package writes
    let vcs =
        format!("{{\n  \"git\": {{\n    \"sha1\": \"{sha}\"\n  }},\n  \"path_in_vcs\": \"\"\n}}");
    assert_eq!(git_commit::from_cargo_vcs_info(&vcs), Some(sha.into()));
    assert_eq!(git_commit::from_cargo_vcs_info("{\"git\":{}}"), None);
    assert_eq!(git_commit::clean_hash("not-a-hash"), None);
    assert_eq!(git_commit::clean_hash("ABCDEF1"), Some("abcdef1".into()));
}

/// A `git archive` of HEAD carries the commit in build/commit.txt (export-subst in
/// .gitattributes), so a tarball build names it.
#[test]
fn git_archive_substitutes_the_commit() {
    let Some(head) = head() else { return };
    let out = Command::new("git")
        .arg("-C")
        .arg(repo())
        .args(["archive", "--format=tar", "HEAD", "build/commit.txt"])
        .output()
        .unwrap();
    if !out.status.success() {
        // HEAD predates build/commit.txt (a test run on uncommitted work)
        let msg = String::from_utf8_lossy(&out.stderr);
        assert!(
            std::env::var("CI").as_deref() != Ok("true"),
            "git archive failed: {msg}"
        );
        eprintln!("skipped: HEAD has no build/commit.txt yet: {msg}");
        return;
    }
    // the file's lines inside the tar stream: the comment, then the substituted hash
    let tar = String::from_utf8_lossy(&out.stdout);
    assert!(tar.lines().any(|l| l.trim() == head), "{tar}");
    assert!(!tar.contains("$Format"), "{tar}");
}

fn generate_docs() -> PathBuf {
    let dir = std::env::temp_dir().join(format!("vscreen-docs-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let out = vscreen(&["generate-docs", dir.to_str().unwrap()]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    dir
}

/// The subcommands `vscreen --help` lists, and those of `vscreen profile --help`.
fn listed_subcommands(args: &[&str]) -> Vec<String> {
    let help = String::from_utf8(vscreen(args).stdout).unwrap();
    help.lines()
        .skip_while(|l| !l.starts_with("Commands:"))
        .skip(1)
        .take_while(|l| !l.trim().is_empty())
        .filter_map(|l| l.split_whitespace().next())
        .filter(|c| *c != "help")
        .map(String::from)
        .collect()
}

#[test]
fn every_subcommand_has_a_man_page_naming_its_options() {
    let dir = generate_docs();
    let man1 = dir.join("man/man1");
    let page = |name: &str| {
        let p = man1.join(format!("{name}.1"));
        std::fs::read_to_string(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
    };
    let top = listed_subcommands(&["--help"]);
    assert!(top.len() >= 10, "{top:?}");
    for sub in &top {
        let text = page(&format!("vscreen-{sub}"));
        assert!(text.starts_with(".ie"), "vscreen-{sub}.1 is not roff");
        assert!(
            text.contains(&format!(".TH vscreen-{sub} 1")),
            "vscreen-{sub}.1"
        );
    }
    for sub in listed_subcommands(&["profile", "--help"]) {
        page(&format!("vscreen-profile-{sub}"));
    }
    // the pages carry the options clap parses, e.g. vscreen run --config
    assert!(page("vscreen-run").contains("config"));
    assert!(page("vscreen").contains("vscreen\\-run(1)"));
    // the hidden generator documents nobody
    assert!(!man1.join("vscreen-generate-docs.1").exists());
    for f in [
        "completions/bash/vscreen",
        "completions/zsh/_vscreen",
        "completions/fish/vscreen.fish",
    ] {
        let text = std::fs::read_to_string(dir.join(f)).unwrap();
        for sub in &top {
            assert!(text.contains(sub.as_str()), "{f} lacks {sub}");
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn generate_docs_names_an_unwritable_directory() {
    let out = vscreen(&["generate-docs", "/proc/vscreen-no-such-dir"]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("/proc/vscreen-no-such-dir"), "{err}");
}

/// vscreen.toml(5) comes from the configuration's own types; a field without a doc
/// comment, or a number whose key names no unit and whose doc does not say it has
/// none, fails here, so the page cannot fall behind the structs that parse the file.
#[test]
fn every_config_field_is_documented_with_unit_and_default() {
    use vscreen::tools::docs::config_fields;
    let fields = config_fields();
    // each table's fields as the defaults serialize them: the page lists every one
    let defaults = toml::Value::try_from(vscreen::config::DaemonConfig::default()).unwrap();
    let mut serialized = 0;
    for (section, table) in defaults.as_table().unwrap() {
        for key in table.as_table().unwrap().keys() {
            serialized += 1;
            assert!(
                fields
                    .iter()
                    .any(|f| &f.section == section && &f.key == key),
                "[{section}] {key} is not on the page"
            );
        }
    }
    assert!(
        fields.len() >= serialized && serialized >= 30,
        "{serialized}"
    );
    for f in &fields {
        let path = format!("{}.{}", f.section, f.key);
        assert!(!f.doc.is_empty(), "{path} has no doc comment");
        let numeric = f.kind.starts_with("integer") || f.kind.starts_with("number");
        if numeric && f.unit.is_none() {
            assert!(
                f.doc.contains("dimensionless"),
                "{path}: a number whose key names no unit must say it is dimensionless: {:?}",
                f.doc
            );
        }
        assert!(!f.default.is_empty(), "{path}");
    }
    // spot checks against the defaults in the source
    let get = |s: &str, k: &str| {
        fields
            .iter()
            .find(|f| f.section == s && f.key == k)
            .unwrap()
    };
    assert_eq!(get("loop", "rate_hz").default, "1000");
    assert_eq!(get("loop", "rate_hz").unit, Some("Hz"));
    assert_eq!(get("bus", "iface").default, "\"can0\"");
    assert_eq!(get("drive", "protocol").default, "\"0.6\"");
    assert_eq!(get("limits", "torque_nm").unit, Some("N*m"));
    assert_eq!(get("operator", "default_profile").default, "(none)");
}

#[test]
fn the_config_page_is_installed_by_generate_docs_and_names_every_field() {
    let dir = generate_docs();
    let page = std::fs::read_to_string(dir.join("man/man5/vscreen.toml.5")).unwrap();
    assert!(page.contains(".TH vscreen.toml 5"), "{}", &page[..200]);
    for f in vscreen::tools::docs::config_fields() {
        assert!(page.contains(&format!("[{}]", f.section)), "{}", f.section);
        assert!(
            page.contains(&f.key),
            "{}.{} not on the page",
            f.section,
            f.key
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}
