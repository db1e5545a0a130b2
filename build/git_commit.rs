//! Which git commit a build comes from, for `vscreen --version`.
//!
//! Shared by `build.rs` (which runs it) and `tests/version.rs` (which tests it). The
//! sources, in order: `VSCREEN_GIT_COMMIT` in the environment (a packager who knows
//! better), `git rev-parse HEAD` in a checkout, then the two ways a source tarball
//! carries it without `.git`: `build/commit.txt` after `git archive` substituted its
//! `$Format:%H$` (`.gitattributes`: export-subst), and `.cargo_vcs_info.json`, which
//! `cargo package` writes into a crate tarball.

/// A full or abbreviated hexadecimal object name (7..=64 digits), as it came.
pub fn clean_hash(s: &str) -> Option<String> {
    let s = s.trim();
    let ok = (7..=64).contains(&s.len()) && s.bytes().all(|b| b.is_ascii_hexdigit());
    ok.then(|| s.to_ascii_lowercase())
}

/// `build/commit.txt`: a hash once `git archive` substituted it, else (`$Format:%H$`
/// in a checkout) nothing.
pub fn from_export_subst(text: &str) -> Option<String> {
    clean_hash(
        text.lines()
            .find(|l| !l.trim().is_empty() && !l.starts_with('#'))?,
    )
}

/// `.cargo_vcs_info.json`: `{"git": {"sha1": "..."}, "path_in_vcs": ""}`. Read with a
/// plain search to keep the build script free of dependencies.
pub fn from_cargo_vcs_info(json: &str) -> Option<String> {
    let at = json.find("\"sha1\"")? + "\"sha1\"".len();
    let rest = json[at..].trim_start().strip_prefix(':')?.trim_start();
    let rest = rest.strip_prefix('"')?;
    clean_hash(&rest[..rest.find('"')?])
}
