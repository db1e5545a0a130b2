//! Build-time facts for `vscreen --version`: the git commit this binary is built from,
//! as `VSCREEN_GIT_COMMIT` (`unknown` when no source tells it).

#[path = "build/git_commit.rs"]
mod git_commit;

use std::path::{Path, PathBuf};
use std::process::Command;

fn git(dir: &Path, args: &[&str]) -> Option<String> {
    let out = Command::new("git")
        .arg("-C")
        .arg(dir)
        .args(args)
        .output()
        .ok()?;
    out.status
        .success()
        .then(|| String::from_utf8_lossy(&out.stdout).trim().to_string())
}

/// Rebuild when what the commit comes from changes, and only then (a build script
/// without rerun-if-changed lines would rerun on every file change of the package).
fn watch(path: &Path) {
    if path.exists() {
        println!("cargo:rerun-if-changed={}", path.display());
    }
}

fn from_git(root: &Path) -> Option<String> {
    let head = git(root, &["rev-parse", "HEAD"])?;
    let abs = |p: String| {
        let p = PathBuf::from(p);
        if p.is_absolute() {
            p
        } else {
            root.join(p)
        }
    };
    if let Some(git_dir) = git(root, &["rev-parse", "--git-dir"]).map(abs) {
        watch(&git_dir.join("HEAD"));
    }
    if let Some(common) = git(root, &["rev-parse", "--git-common-dir"]).map(abs) {
        watch(&common.join("packed-refs"));
        if let Some(r) = git(root, &["symbolic-ref", "-q", "HEAD"]) {
            watch(&common.join(r));
        }
    }
    git_commit::clean_hash(&head)
}

fn main() {
    let root = PathBuf::from(std::env::var("CARGO_MANIFEST_DIR").expect("cargo sets it"));
    println!("cargo:rerun-if-env-changed=VSCREEN_GIT_COMMIT");
    watch(&root.join("build/commit.txt"));
    watch(&root.join(".cargo_vcs_info.json"));
    let read = |p: &str| std::fs::read_to_string(root.join(p)).ok();
    let commit = std::env::var("VSCREEN_GIT_COMMIT")
        .ok()
        .and_then(|s| git_commit::clean_hash(&s))
        .or_else(|| from_git(&root))
        .or_else(|| read("build/commit.txt").and_then(|t| git_commit::from_export_subst(&t)))
        .or_else(|| read(".cargo_vcs_info.json").and_then(|t| git_commit::from_cargo_vcs_info(&t)))
        .unwrap_or_else(|| "unknown".into());
    println!("cargo:rustc-env=VSCREEN_GIT_COMMIT={commit}");
}
