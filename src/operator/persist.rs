//! The active profile, kept across restarts and power cuts.
//!
//! After every acknowledged `profile apply` the profile's text is saved under
//! the state directory (`/var/lib/vscreen/active-profile.toml` by default):
//! written to a temporary file in the same directory, fsynced, renamed over
//! the old file, and the directory fsynced, so that at any instant the path
//! holds either the old profile or the new one, complete.
//!
//! Rename is atomic only on a file system that honours the order of these
//! calls; to refuse anything torn regardless (an SD card that lied about a
//! flush, a hand edit gone wrong), the file ends with a trailer line that
//! records the profile's length and content hash:
//!
//! ```text
//! <the profile's TOML, byte for byte as applied>
//! # vscreen-active-profile v1 bytes=312 fnv1a64=5c3a0e7f1d2b9a44
//! ```
//!
//! The trailer is a TOML comment, so the file still checks with
//! `vscreen profile check`. A file whose trailer is missing, cut, or does not
//! match its body is refused with a clear error and never half-applied.
//!
//! Each change is also appended to `changes.log` (one JSON object per line:
//! time, peer uid, what changed, content hash) next to it, for audit.

use std::fs::{self, File, OpenOptions};
use std::io::{self, Write};
use std::path::{Path, PathBuf};

use super::profile_file::{
    content_hash, parse_profile, CheckedProfile, InverseDynamics, ProfileErrors,
};
use crate::config::Limits;

/// File name of the active profile under the state directory.
pub const ACTIVE_PROFILE_FILE: &str = "active-profile.toml";
/// File name of the change log under the state directory.
pub const CHANGE_LOG_FILE: &str = "changes.log";
/// Start of the trailer line; a profile containing it cannot be saved (it
/// could fake a trailer).
pub const TRAILER_MARKER: &str = "# vscreen-active-profile";
/// Prefix of temporary files, ignored (and removed) on load; the rest of the
/// name is random (see [`super::safe_fs::create_temp`]).
const TEMP_PREFIX: &str = ".active-profile.toml.tmp.";

/// Largest saved file read back: the largest profile any client can apply
/// ([`crate::protocol::MAX_PROFILE_BYTES`]) and its trailer line.
pub const MAX_STATE_FILE_BYTES: u64 = crate::protocol::MAX_PROFILE_BYTES as u64 + 128;

/// What can go wrong saving or loading the active profile.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum PersistError {
    /// A file system call failed.
    #[error("{op} {}: {source}", path.display())]
    Io {
        /// What was being done.
        op: &'static str,
        /// On which path.
        path: PathBuf,
        /// The OS error.
        source: io::Error,
    },
    /// The file is torn or not one this daemon wrote: refused whole.
    #[error("{}: refusing a torn or foreign active-profile file: {reason}", path.display())]
    Torn {
        /// The file.
        path: PathBuf,
        /// What was wrong.
        reason: TornReason,
    },
    /// Not a regular file of ours under the size limit (a link, a FIFO, a
    /// device, another user's file, too large).
    #[error("refusing the active-profile file: {0}")]
    NotAFile(#[from] super::safe_fs::SafeFsError),
    /// The file is whole but no longer validates (e.g. the daemon's limits
    /// were tightened since it was applied).
    #[error("saved profile no longer valid:\n{0}")]
    Invalid(ProfileErrors),
    /// The profile text contains the trailer marker.
    #[error("profile text contains the reserved line prefix \"{TRAILER_MARKER}\"")]
    ReservedMarker,
}

fn io_err<'a>(op: &'static str, path: &'a Path) -> impl FnOnce(io::Error) -> PersistError + 'a {
    move |source| PersistError::Io {
        op,
        path: path.to_path_buf(),
        source,
    }
}

/// The file's full bytes for a profile text: body, newline, trailer.
pub fn encode(profile_text: &str) -> Result<String, PersistError> {
    if profile_text.contains(TRAILER_MARKER) {
        return Err(PersistError::ReservedMarker);
    }
    let body = profile_text.as_bytes();
    Ok(format!(
        "{profile_text}\n{TRAILER_MARKER} v1 bytes={} fnv1a64={:016x}\n",
        body.len(),
        content_hash(body)
    ))
}

/// What is wrong with a saved file that is not whole.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum TornReason {
    /// Not UTF-8.
    #[error("not UTF-8 ({0})")]
    NotUtf8(String),
    /// No final newline.
    #[error("does not end with a complete trailer line")]
    NoFinalNewline,
    /// The last line is something else.
    #[error("last line is not the trailer (file cut short?)")]
    NoTrailer,
    /// The trailer's fields are wrong.
    #[error("malformed trailer \"{0}\"")]
    MalformedTrailer(String),
    /// The length does not parse.
    #[error("malformed length in trailer \"{0}\"")]
    MalformedLength(String),
    /// The hash does not parse.
    #[error("malformed hash in trailer \"{0}\"")]
    MalformedHash(String),
    /// The body's length differs from the trailer's.
    #[error("trailer says {said} bytes but the body has {found}")]
    LengthMismatch {
        /// What the trailer says (as written, any size).
        said: u64,
        /// What the body has.
        found: usize,
    },
    /// The body's hash differs from the trailer's.
    #[error("content hash does not match the trailer")]
    HashMismatch,
}

/// The profile text inside a saved file's bytes, if the file is whole.
/// Every number in the trailer is checked arithmetic: a crafted length
/// (`bytes=18446744073709551615`) is a mismatch, never an overflow.
pub fn decode(bytes: &[u8]) -> Result<&str, TornReason> {
    let text = std::str::from_utf8(bytes).map_err(|e| TornReason::NotUtf8(e.to_string()))?;
    let Some(without_nl) = text.strip_suffix('\n') else {
        return Err(TornReason::NoFinalNewline);
    };
    let trailer_start = without_nl.rfind('\n').map_or(0, |i| i + 1);
    let trailer = &without_nl[trailer_start..];
    let Some(fields) = trailer.strip_prefix(TRAILER_MARKER) else {
        return Err(TornReason::NoTrailer);
    };
    let mut parts = fields.split_ascii_whitespace();
    let (Some("v1"), Some(b), Some(h), None) =
        (parts.next(), parts.next(), parts.next(), parts.next())
    else {
        return Err(TornReason::MalformedTrailer(trailer.to_string()));
    };
    let said: u64 = b
        .strip_prefix("bytes=")
        .and_then(|s| s.parse().ok())
        .ok_or_else(|| TornReason::MalformedLength(trailer.to_string()))?;
    let hash = h
        .strip_prefix("fnv1a64=")
        .filter(|s| s.len() == 16)
        .and_then(|s| u64::from_str_radix(s, 16).ok())
        .ok_or_else(|| TornReason::MalformedHash(trailer.to_string()))?;
    // body, then exactly one newline, then the trailer
    let found = trailer_start.saturating_sub(1);
    let mismatch = TornReason::LengthMismatch { said, found };
    let bytes_n = usize::try_from(said).map_err(|_| mismatch.clone())?;
    if bytes_n.checked_add(1) != Some(trailer_start) || text.as_bytes().get(bytes_n) != Some(&b'\n')
    {
        return Err(mismatch);
    }
    let body = &text[..bytes_n];
    if content_hash(body.as_bytes()) != hash {
        return Err(TornReason::HashMismatch);
    }
    Ok(body)
}

/// Saves `profile_text` as the active profile under `state_dir`, atomically
/// and durably. Returns the path written.
pub fn save_active(state_dir: &Path, profile_text: &str) -> Result<PathBuf, PersistError> {
    let data = encode(profile_text)?;
    let path = state_dir.join(ACTIVE_PROFILE_FILE);
    // an unpredictable new name, never through a link (issue 10 item 7: a
    // link planted at the old `.tmp.<pid>` name was written through as root)
    let (mut f, tmp) = super::safe_fs::create_temp(state_dir, TEMP_PREFIX)?;
    {
        f.write_all(data.as_bytes())
            .map_err(io_err("write", &tmp))?;
        f.sync_all().map_err(io_err("fsync", &tmp))?;
    }
    if let Err(e) = fs::rename(&tmp, &path) {
        let _ = fs::remove_file(&tmp);
        return Err(io_err("rename to active profile", &path)(e));
    }
    // the rename itself is durable only once the directory is
    File::open(state_dir)
        .and_then(|d| d.sync_all())
        .map_err(io_err("fsync directory", state_dir))?;
    Ok(path)
}

/// A profile restored from the state directory.
#[derive(Debug, Clone)]
pub struct Restored {
    /// The validated profile.
    pub checked: CheckedProfile,
    /// Its TOML text (for `profile show` and re-saving).
    pub text: String,
    /// Where it came from.
    pub path: PathBuf,
}

/// Loads the last acknowledged profile from `state_dir`: `Ok(None)` if there
/// is none; an error if the file is torn, foreign or no longer valid against
/// `limits` (the caller then starts Idle without a profile and logs why).
/// Leftover temporary files from an interrupted save are removed.
pub fn load_active(
    state_dir: &Path,
    limits: &Limits,
    model: &dyn InverseDynamics,
    judge: &crate::control::stability::Judge,
) -> Result<Option<Restored>, PersistError> {
    remove_leftover_temps(state_dir);
    let path = state_dir.join(ACTIVE_PROFILE_FILE);
    // ours, a regular file, bounded (issue 10 item 5: a link to /dev/zero
    // grew RSS until out of memory, a FIFO blocked the start for ever)
    // SAFETY: geteuid cannot fail.
    let me = unsafe { libc::geteuid() };
    let bytes = match super::safe_fs::read_file(&path, MAX_STATE_FILE_BYTES, Some(me)) {
        Ok(b) => b,
        Err(super::safe_fs::SafeFsError::Io { source, .. })
            if source.kind() == io::ErrorKind::NotFound =>
        {
            return Ok(None)
        }
        Err(e) => return Err(e.into()),
    };
    let body = decode(&bytes).map_err(|reason| PersistError::Torn {
        path: path.clone(),
        reason,
    })?;
    let checked = parse_profile(&path.display().to_string(), body, limits, model, judge)
        .map_err(PersistError::Invalid)?;
    Ok(Some(Restored {
        checked,
        text: body.to_string(),
        path,
    }))
}

fn remove_leftover_temps(state_dir: &Path) {
    let Ok(entries) = fs::read_dir(state_dir) else {
        return;
    };
    for e in entries.flatten() {
        if e.file_name().to_string_lossy().starts_with(TEMP_PREFIX) {
            let p = e.path();
            match fs::remove_file(&p) {
                Ok(()) => log::info!(
                    "removed leftover temporary file {} of an interrupted save",
                    p.display()
                ),
                Err(err) => log::warn!(
                    "cannot remove leftover temporary file {}: {err}",
                    p.display()
                ),
            }
        }
    }
}

/// Longest `detail` of a change record, characters: with it a record is
/// under 1 KiB (up to 4 bytes a character, some 200 bytes of other fields),
/// so a rotated log of [`CHANGE_LOG_MAX_BYTES`] holds at least
/// [`CHANGES_KEPT`] records, and the live one more.
pub const CHANGE_DETAIL_MAX_CHARS: usize = 200;

/// Authorized changes the change log keeps whatever happens (the issue's
/// 1,000). Only authorized requests are recorded (refusals are counted in
/// the journal), so nobody else can push records out.
pub const CHANGES_KEPT: usize = 1000;

/// Size at which the change log is rotated to `changes.log.1` (the previous
/// `.1` is dropped): 1 MiB is some 5000 changes, years of operator activity,
/// and bounds the state directory on a small controller's flash.
pub const CHANGE_LOG_MAX_BYTES: u64 = 1024 * 1024;

/// Appends one JSON line to the change log under `state_dir`, rotating it
/// once it exceeds [`CHANGE_LOG_MAX_BYTES`].
pub fn append_change(state_dir: &Path, record: &serde_json::Value) -> Result<(), PersistError> {
    let path = state_dir.join(CHANGE_LOG_FILE);
    if fs::metadata(&path).is_ok_and(|m| m.len() >= CHANGE_LOG_MAX_BYTES) {
        let old = state_dir.join(format!("{CHANGE_LOG_FILE}.1"));
        fs::rename(&path, &old).map_err(io_err("rotate change log", &path))?;
    }
    let mut f = OpenOptions::new()
        .append(true)
        .create(true)
        .open(&path)
        .map_err(io_err("open change log", &path))?;
    let mut line = record.to_string();
    line.push('\n');
    f.write_all(line.as_bytes())
        .map_err(io_err("append to change log", &path))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn encode_decode_round_trip() {
        for text in ["", "a", "name = \"x\"\n", "no newline at end"] {
            let data = encode(text).unwrap();
            assert_eq!(decode(data.as_bytes()).unwrap(), text);
        }
    }

    #[test]
    fn every_truncation_is_refused() {
        let text = "name = \"x\"\nmode = \"constant\"\nramp_s = 1\n[constant]\ntorque_nm = 0.01\n";
        let data = encode(text).unwrap();
        for k in 0..data.len() {
            assert!(
                decode(&data.as_bytes()[..k]).is_err(),
                "truncation at {k} accepted"
            );
        }
    }

    #[test]
    fn a_flipped_byte_is_refused() {
        let data = encode("name = \"x\"\n").unwrap();
        for k in 0..data.len() {
            let mut b = data.clone().into_bytes();
            b[k] ^= 0x01;
            assert!(decode(&b).is_err(), "flip at {k} accepted");
        }
    }

    #[test]
    fn change_log_rotates_at_its_size_bound() {
        let dir = std::env::temp_dir().join(format!("vscreen-changelog-{}", std::process::id()));
        let _ = fs::remove_dir_all(&dir);
        fs::create_dir_all(&dir).unwrap();
        let big = serde_json::json!({"detail": "x".repeat(100_000)});
        for _ in 0..12 {
            append_change(&dir, &big).unwrap();
        }
        let main = fs::metadata(dir.join(CHANGE_LOG_FILE)).unwrap().len();
        let rotated = fs::metadata(dir.join(format!("{CHANGE_LOG_FILE}.1")))
            .unwrap()
            .len();
        assert!(
            main < CHANGE_LOG_MAX_BYTES && rotated >= CHANGE_LOG_MAX_BYTES,
            "{main} {rotated}"
        );
        let _ = fs::remove_dir_all(&dir);
    }

    /// Issue 10 item 2: whatever is appended, the last CHANGES_KEPT records
    /// survive rotation.
    #[test]
    fn rotation_keeps_the_last_thousand_changes() {
        let dir = std::env::temp_dir().join(format!("vscreen-changekeep-{}", std::process::id()));
        let _ = fs::remove_dir_all(&dir);
        fs::create_dir_all(&dir).unwrap();
        // the largest record the server writes: a detail of the maximum
        // length in 4-byte characters
        let detail = "\u{1F600}".repeat(CHANGE_DETAIL_MAX_CHARS);
        let n = 4 * CHANGES_KEPT;
        for k in 0..n {
            let rec = serde_json::json!({"time_unix_s": u64::MAX, "uid": u32::MAX, "pid": i32::MIN,
                "change": "profile-apply", "ok": true, "detail": detail, "hash": "0123456789abcdef", "k": k});
            append_change(&dir, &rec).unwrap();
        }
        let mut ks: Vec<usize> = Vec::new();
        for f in [format!("{CHANGE_LOG_FILE}.1"), CHANGE_LOG_FILE.to_string()] {
            for l in fs::read_to_string(dir.join(f)).unwrap_or_default().lines() {
                let v: serde_json::Value = serde_json::from_str(l).unwrap();
                ks.push(v["k"].as_u64().unwrap() as usize);
            }
        }
        assert!(ks.len() >= CHANGES_KEPT, "only {} kept", ks.len());
        // the newest ones, in order, none missing
        assert_eq!(ks.last(), Some(&(n - 1)));
        assert!(
            ks.windows(2).all(|w| w[1] == w[0] + 1),
            "a gap in the kept records"
        );
        let _ = fs::remove_dir_all(&dir);
    }

    /// Issue 10 item 4: `bytes=18446744073709551615` made `bytes_n + 1`
    /// wrap and the daemon panicked at start.
    #[test]
    fn a_crafted_length_is_a_mismatch_not_a_panic() {
        for n in [
            "18446744073709551615",
            "18446744073709551614",
            "99999999999999999999",
        ] {
            let data = format!("# vscreen-active-profile v1 bytes={n} fnv1a64=0000000000000000\n");
            let e = decode(data.as_bytes()).unwrap_err();
            assert!(
                matches!(
                    e,
                    TornReason::LengthMismatch { .. } | TornReason::MalformedLength(_)
                ),
                "{n}: {e}"
            );
        }
        let data = "x\n# vscreen-active-profile v1 bytes=5 fnv1a64=0000000000000000\n";
        assert!(matches!(
            decode(data.as_bytes()),
            Err(TornReason::LengthMismatch { said: 5, found: 1 })
        ));
    }

    /// Issue 10 item 7: with a state directory another user could write,
    /// the root daemon overwrote a root-owned 0600 file through a link named
    /// `.active-profile.toml.tmp.<pid>`.
    #[test]
    fn save_never_writes_through_a_planted_link() {
        let dir = std::env::temp_dir().join(format!("vscreen-plant-{}", std::process::id()));
        let _ = fs::remove_dir_all(&dir);
        fs::create_dir_all(&dir).unwrap();
        let victim = dir.join("victim");
        fs::write(&victim, "precious\n").unwrap();
        let planted = dir.join(format!("{TEMP_PREFIX}{}", std::process::id()));
        std::os::unix::fs::symlink(&victim, &planted).unwrap();
        save_active(&dir, "name = \"x\"\n").unwrap();
        assert_eq!(fs::read_to_string(&victim).unwrap(), "precious\n");
        let saved = fs::read(dir.join(ACTIVE_PROFILE_FILE)).unwrap();
        assert_eq!(decode(&saved).unwrap(), "name = \"x\"\n");
        let _ = fs::remove_dir_all(&dir);
    }

    #[test]
    fn reserved_marker_refused() {
        assert!(matches!(
            encode("# vscreen-active-profile v1 bytes=0 fnv1a64=0\n"),
            Err(PersistError::ReservedMarker)
        ));
    }
}
