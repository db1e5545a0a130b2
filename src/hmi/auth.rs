//! Who may change the screen from the web page: a users file of argon2 hashes,
//! sessions behind an HttpOnly cookie, and a CSRF token per session.
//!
//! Viewing needs nothing; every change (start, stop, fault reset, profile
//! apply) needs a session. The page sends the session's CSRF token in the
//! `X-CSRF-Token` header of each change and the server compares it in constant
//! time, so another site that makes the browser post to the HMI (the cookie is
//! `SameSite=Strict` as well) cannot act with the operator's session.
//!
//! The users file holds one `name:PHC-hash` per line (`#` comments), made by
//! `vscreen hmi-passwd NAME`. Argon2id with the argon2 crate's defaults
//! (19 MiB, 2 passes): about 20-50 ms a check here, which is also what bounds
//! a password-guessing attack, besides the per-user lock-out below.

use std::collections::HashMap;
use std::io::Read;
use std::os::unix::fs::{MetadataExt, OpenOptionsExt};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use argon2::password_hash::rand_core::{OsRng, RngCore};
use argon2::password_hash::{PasswordHash, PasswordHasher, PasswordVerifier, SaltString};
use argon2::Argon2;

/// Largest users file read, bytes (a few hundred users).
pub const MAX_USERS_FILE_BYTES: u64 = 64 * 1024;
/// A session ends after this long without a request.
pub const SESSION_IDLE: Duration = Duration::from_secs(8 * 3600);
/// Most sessions held at once (the oldest is dropped past it).
pub const MAX_SESSIONS: usize = 64;
/// Failed logins for one name before it is locked for [`LOCKOUT`].
pub const MAX_FAILURES: u32 = 5;
/// How long a name stays locked after [`MAX_FAILURES`] failures.
pub const LOCKOUT: Duration = Duration::from_secs(60);
/// Longest password accepted, bytes (argon2 takes any length; a bound keeps a
/// 2 MB "password" from being hashed).
pub const MAX_PASSWORD_BYTES: usize = 1024;

/// What can be wrong with the users file or a login.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum AuthError {
    /// The file could not be opened or read.
    #[error("users file {}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// Not a regular file, too large, or writable by others.
    #[error("users file {}: {why}", path.display())]
    Unsafe {
        /// The file.
        path: PathBuf,
        /// What is wrong with it.
        why: String,
    },
    /// A line is not `name:hash`.
    #[error("users file line {line}: {why}")]
    Syntax {
        /// 1-based line number.
        line: usize,
        /// What is wrong.
        why: String,
    },
    /// A password could not be hashed.
    #[error("cannot hash the password: {0}")]
    Hash(String),
}

/// A valid user name: what the change record can hold verbatim.
pub fn valid_name(name: &str) -> bool {
    crate::protocol::valid_actor(name) && name.len() <= 32
}

/// The users allowed to log in.
#[derive(Debug, Default)]
pub struct Users {
    hashes: HashMap<String, String>,
}

impl Users {
    /// Parses a users file's text.
    pub fn parse(text: &str) -> Result<Users, AuthError> {
        let mut hashes = HashMap::new();
        for (k, raw) in text.lines().enumerate() {
            let line = raw.trim();
            if line.is_empty() || line.starts_with('#') {
                continue;
            }
            let err = |why: String| AuthError::Syntax { line: k + 1, why };
            let (name, hash) = line.split_once(':').ok_or_else(|| {
                err("expected NAME:HASH (make one with `vscreen hmi-passwd NAME`)".into())
            })?;
            if !valid_name(name) {
                return Err(err(format!(
                    "user name {name:?}: 1 to 32 characters of A-Z a-z 0-9 - _ . @"
                )));
            }
            let parsed = PasswordHash::new(hash)
                .map_err(|e| err(format!("hash of {name:?} is not a PHC string: {e}")))?;
            if !parsed.algorithm.as_str().starts_with("argon2") {
                return Err(err(format!(
                    "hash of {name:?} uses {}, only argon2 is accepted",
                    parsed.algorithm
                )));
            }
            if hashes.insert(name.to_string(), hash.to_string()).is_some() {
                return Err(err(format!("user {name:?} appears twice")));
            }
        }
        Ok(Users { hashes })
    }

    /// Reads a users file as a file: no symlink followed, no FIFO or device
    /// waited on, a regular file under [`MAX_USERS_FILE_BYTES`], not writable by
    /// group or others (whoever can write it can make themselves an operator).
    pub fn load(path: &Path) -> Result<Users, AuthError> {
        let io = |source| AuthError::Io {
            path: path.to_path_buf(),
            source,
        };
        let unsafe_ = |why: String| AuthError::Unsafe {
            path: path.to_path_buf(),
            why,
        };
        let f = std::fs::OpenOptions::new()
            .read(true)
            .custom_flags(libc::O_NOFOLLOW | libc::O_NONBLOCK | libc::O_CLOEXEC)
            .open(path)
            .map_err(io)?;
        let meta = f.metadata().map_err(io)?;
        if !meta.file_type().is_file() {
            return Err(unsafe_("not a regular file".into()));
        }
        if meta.len() > MAX_USERS_FILE_BYTES {
            return Err(unsafe_(format!(
                "{} bytes, more than the {MAX_USERS_FILE_BYTES} accepted",
                meta.len()
            )));
        }
        if meta.mode() & 0o022 != 0 {
            return Err(unsafe_(format!(
                "mode {:04o} lets group or others write it (chmod 0640)",
                meta.mode() & 0o7777
            )));
        }
        let mut text = String::new();
        f.take(MAX_USERS_FILE_BYTES + 1)
            .read_to_string(&mut text)
            .map_err(io)?;
        Users::parse(&text)
    }

    /// Number of users.
    pub fn len(&self) -> usize {
        self.hashes.len()
    }

    /// True if nobody can log in.
    pub fn is_empty(&self) -> bool {
        self.hashes.is_empty()
    }

    /// True if `password` is `name`'s. An unknown name costs as much as a
    /// known one (a dummy hash is checked), so timing does not tell which
    /// names exist.
    pub fn verify(&self, name: &str, password: &str) -> bool {
        if password.len() > MAX_PASSWORD_BYTES {
            return false;
        }
        let (hash, known) = match self.hashes.get(name) {
            Some(h) => (h.as_str(), true),
            None => (dummy_hash(), false),
        };
        let Ok(parsed) = PasswordHash::new(hash) else {
            return false;
        };
        let ok = Argon2::default()
            .verify_password(password.as_bytes(), &parsed)
            .is_ok();
        ok && known
    }
}

fn dummy_hash() -> &'static str {
    static DUMMY: std::sync::OnceLock<String> = std::sync::OnceLock::new();
    DUMMY.get_or_init(|| hash_password("not a password of anyone").unwrap_or_default())
}

/// The PHC string (argon2id, random salt) for `password`.
pub fn hash_password(password: &str) -> Result<String, AuthError> {
    let salt = SaltString::generate(&mut OsRng);
    Argon2::default()
        .hash_password(password.as_bytes(), &salt)
        .map(|h| h.to_string())
        .map_err(|e| AuthError::Hash(e.to_string()))
}

/// 32 random bytes as 64 hex digits (session ids and CSRF tokens).
pub fn random_token() -> String {
    let mut b = [0u8; 32];
    OsRng.fill_bytes(&mut b);
    b.iter().map(|x| format!("{x:02x}")).collect()
}

/// Compares two strings in time independent of where they differ.
pub fn constant_time_eq(a: &str, b: &str) -> bool {
    let (a, b) = (a.as_bytes(), b.as_bytes());
    if a.len() != b.len() {
        return false;
    }
    a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// A logged-in user.
#[derive(Clone, Debug)]
pub struct Session {
    /// The user's name.
    pub user: String,
    /// The token the page must send with each change.
    pub csrf: String,
    last_used: Instant,
}

/// Sessions and the login lock-out.
#[derive(Debug, Default)]
pub struct Sessions {
    by_id: HashMap<String, Session>,
    failures: HashMap<String, (u32, Instant)>,
}

/// Why a login was refused.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LoginRefused {
    /// Wrong name or password.
    BadCredentials,
    /// Too many failures for this name: try again later.
    LockedOut,
}

impl Sessions {
    /// Checks `name`/`password` and opens a session: `(session id, session)`.
    pub fn login(
        &mut self,
        users: &Users,
        name: &str,
        password: &str,
        now: Instant,
    ) -> Result<(String, Session), LoginRefused> {
        if let Some(&(n, since)) = self.failures.get(name) {
            if n >= MAX_FAILURES && now.duration_since(since) < LOCKOUT {
                return Err(LoginRefused::LockedOut);
            }
        }
        if !users.verify(name, password) {
            if valid_name(name) {
                // bounded: only names that could be users are remembered
                if self.failures.len() > 4 * MAX_SESSIONS {
                    self.failures.clear();
                }
                let e = self.failures.entry(name.to_string()).or_insert((0, now));
                if now.duration_since(e.1) >= LOCKOUT {
                    *e = (0, now);
                }
                e.0 += 1;
                e.1 = now;
            }
            return Err(LoginRefused::BadCredentials);
        }
        self.failures.remove(name);
        self.expire(now);
        if self.by_id.len() >= MAX_SESSIONS {
            if let Some(oldest) = self
                .by_id
                .iter()
                .min_by_key(|(_, s)| s.last_used)
                .map(|(k, _)| k.clone())
            {
                self.by_id.remove(&oldest);
            }
        }
        let id = random_token();
        let s = Session {
            user: name.to_string(),
            csrf: random_token(),
            last_used: now,
        };
        self.by_id.insert(id.clone(), s.clone());
        Ok((id, s))
    }

    /// The session `id`, if it exists and has not expired (touches it).
    pub fn get(&mut self, id: &str, now: Instant) -> Option<Session> {
        self.expire(now);
        let s = self.by_id.get_mut(id)?;
        s.last_used = now;
        Some(s.clone())
    }

    /// Ends the session `id`.
    pub fn logout(&mut self, id: &str) {
        self.by_id.remove(id);
    }

    fn expire(&mut self, now: Instant) {
        self.by_id
            .retain(|_, s| now.duration_since(s.last_used) < SESSION_IDLE);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn users() -> Users {
        let h = hash_password("correct horse").unwrap();
        Users::parse(&format!("# operators\nalice:{h}\n\n")).unwrap()
    }

    #[test]
    fn the_right_password_logs_in_and_others_do_not() {
        let u = users();
        assert!(u.verify("alice", "correct horse"));
        assert!(!u.verify("alice", "correct horsf"));
        assert!(!u.verify("bob", "correct horse"));
        assert!(!u.verify("alice", &"x".repeat(MAX_PASSWORD_BYTES + 1)));
    }

    #[test]
    fn bad_users_files_name_the_line() {
        let h = hash_password("pw").unwrap();
        for (text, want) in [
            ("alice".to_string(), "line 1: expected NAME:HASH"),
            (format!("\nbad name:{h}"), "line 2: user name"),
            (format!("a:{h}\na:{h}"), "appears twice"),
            ("a:plaintext".to_string(), "not a PHC string"),
            (
                "a:$pbkdf2-sha256$i=1000$c2FsdHNhbHQ$aGFzaGhhc2hoYXNoaGFzaA".to_string(),
                "only argon2",
            ),
        ] {
            let e = Users::parse(&text).unwrap_err().to_string();
            assert!(e.contains(want), "{text:?}: {e}");
        }
    }

    #[test]
    fn a_users_file_is_read_as_a_file() {
        use std::os::unix::fs::PermissionsExt;
        let dir = std::env::temp_dir().join(format!("vscreen-hmi-users-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let f = dir.join("users");
        std::fs::write(&f, format!("alice:{}\n", hash_password("pw").unwrap())).unwrap();
        std::fs::set_permissions(&f, std::fs::Permissions::from_mode(0o640)).unwrap();
        assert_eq!(Users::load(&f).unwrap().len(), 1);
        std::fs::set_permissions(&f, std::fs::Permissions::from_mode(0o666)).unwrap();
        assert!(Users::load(&f)
            .unwrap_err()
            .to_string()
            .contains("chmod 0640"));
        let link = dir.join("link");
        let _ = std::fs::remove_file(&link);
        std::os::unix::fs::symlink("/dev/zero", &link).unwrap();
        assert!(Users::load(&link).is_err(), "a symlink is not followed");
        let fifo = dir.join("fifo");
        let _ = std::fs::remove_file(&fifo);
        let c = std::ffi::CString::new(fifo.to_str().unwrap()).unwrap();
        // SAFETY: c is a valid NUL-terminated path; mkfifo only reads it.
        assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
        let e = Users::load(&fifo).unwrap_err().to_string();
        assert!(e.contains("not a regular file"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn sessions_lock_out_after_failures_and_expire() {
        let u = users();
        let mut s = Sessions::default();
        let t0 = Instant::now();
        for _ in 0..MAX_FAILURES {
            assert_eq!(
                s.login(&u, "alice", "wrong", t0).unwrap_err(),
                LoginRefused::BadCredentials
            );
        }
        // locked: even the right password is refused for a while
        assert_eq!(
            s.login(&u, "alice", "correct horse", t0).unwrap_err(),
            LoginRefused::LockedOut
        );
        let later = t0 + LOCKOUT;
        let (id, sess) = s.login(&u, "alice", "correct horse", later).unwrap();
        assert_eq!(sess.user, "alice");
        assert_eq!(sess.csrf.len(), 64);
        assert_ne!(sess.csrf, id);
        assert!(s.get(&id, later).is_some());
        assert!(s.get("not-a-session", later).is_none());
        assert!(
            s.get(&id, later + SESSION_IDLE).is_none(),
            "idle session expires"
        );
    }

    #[test]
    fn constant_time_eq_compares() {
        assert!(constant_time_eq("abc", "abc"));
        assert!(!constant_time_eq("abc", "abd"));
        assert!(!constant_time_eq("abc", "ab"));
    }
}
