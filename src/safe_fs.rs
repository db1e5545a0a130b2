//! Files read as files, directories that are who they claim, temporary
//! files nobody can predict.
//!
//! Everything the daemon and the CLI read from outside (the saved profile,
//! a default profile, a profile to check or apply, a config) goes through
//! [`read_file`]: opened without following a symbolic link and without
//! blocking (a FIFO would otherwise block the open), then checked with
//! `fstat` on the opened descriptor (so nothing can be swapped in between):
//! a regular file, optionally owned by the expected user, no larger than a
//! stated limit, and read with that bound. A link to `/dev/zero`, a FIFO or a
//! 10 GB file is refused with a message that says which and why.
//!
//! The daemon's own directories (the socket's and the state's) are checked
//! at start with [`check_private_dir`]: a real directory (not a link), owned
//! by the daemon's user, writable by nobody else. Temporary files are made
//! with [`create_temp`]: an unpredictable name, `O_CREAT|O_EXCL|O_NOFOLLOW`,
//! so a link planted under any name is never written through.

use std::fs::File;
use std::io::{self, Read};
use std::os::unix::fs::{DirBuilderExt, MetadataExt, OpenOptionsExt, PermissionsExt};
use std::path::{Path, PathBuf};

/// Why a file or directory was refused.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum SafeFsError {
    /// The OS refused (not found, permission, ...).
    #[error("{}: {op}: {source}", path.display())]
    Io {
        /// The path.
        path: PathBuf,
        /// What was being done.
        op: &'static str,
        /// The OS error.
        #[source]
        source: io::Error,
    },
    /// A symbolic link where a file or directory was expected.
    #[error("{}: is a symbolic link; refusing to follow it", .0.display())]
    Symlink(PathBuf),
    /// Not a regular file (a device, a FIFO, a socket, a directory).
    #[error("{}: is {kind}, not a regular file", path.display())]
    NotRegular {
        /// The path.
        path: PathBuf,
        /// What it is.
        kind: &'static str,
    },
    /// Over the size limit.
    #[error("{}: {size} bytes, over the limit of {limit} bytes", path.display())]
    TooLarge {
        /// The path.
        path: PathBuf,
        /// Its size (or what was read before giving up).
        size: u64,
        /// The limit.
        limit: u64,
    },
    /// Owned by someone else than expected.
    #[error("{}: owned by uid {owner}, expected uid {expected}", path.display())]
    WrongOwner {
        /// The path.
        path: PathBuf,
        /// Its owner.
        owner: u32,
        /// Who should own it.
        expected: u32,
    },
    /// Writable by the group or by others.
    #[error("{}: mode {mode:04o} lets other users write it; make it writable by its owner alone (chmod go-w)", path.display())]
    OthersMayWrite {
        /// The path.
        path: PathBuf,
        /// Its permission bits.
        mode: u32,
    },
    /// Not a directory.
    #[error("{}: is not a directory", .0.display())]
    NotADirectory(PathBuf),
}

fn kind_of(mode: u32) -> &'static str {
    match mode & libc::S_IFMT {
        libc::S_IFDIR => "a directory",
        libc::S_IFCHR => "a character device",
        libc::S_IFBLK => "a block device",
        libc::S_IFIFO => "a FIFO",
        libc::S_IFSOCK => "a socket",
        libc::S_IFLNK => "a symbolic link",
        _ => "not a regular file",
    }
}

/// Reads `path` as a regular file of at most `limit` bytes (and, with
/// `owner`, owned by that uid). See the module doc.
pub fn read_file(path: &Path, limit: u64, owner: Option<u32>) -> Result<Vec<u8>, SafeFsError> {
    let io = |op| {
        move |source: io::Error| {
            if source.raw_os_error() == Some(libc::ELOOP) {
                SafeFsError::Symlink(path.to_path_buf())
            } else {
                SafeFsError::Io {
                    path: path.to_path_buf(),
                    op,
                    source,
                }
            }
        }
    };
    let f = std::fs::OpenOptions::new()
        .read(true)
        .custom_flags(libc::O_NOFOLLOW | libc::O_NONBLOCK | libc::O_NOCTTY)
        .open(path)
        .map_err(io("open"))?;
    let meta = f.metadata().map_err(io("fstat"))?;
    if !meta.file_type().is_file() {
        return Err(SafeFsError::NotRegular {
            path: path.to_path_buf(),
            kind: kind_of(meta.mode()),
        });
    }
    if let Some(expected) = owner {
        if meta.uid() != expected {
            return Err(SafeFsError::WrongOwner {
                path: path.to_path_buf(),
                owner: meta.uid(),
                expected,
            });
        }
    }
    if meta.len() > limit {
        return Err(SafeFsError::TooLarge {
            path: path.to_path_buf(),
            size: meta.len(),
            limit,
        });
    }
    // bounded even if the file grows after the fstat
    let mut buf = Vec::with_capacity(meta.len() as usize);
    f.take(limit + 1)
        .read_to_end(&mut buf)
        .map_err(io("read"))?;
    if buf.len() as u64 > limit {
        return Err(SafeFsError::TooLarge {
            path: path.to_path_buf(),
            size: buf.len() as u64,
            limit,
        });
    }
    Ok(buf)
}

/// [`read_file`] as UTF-8 text.
pub fn read_text(path: &Path, limit: u64, owner: Option<u32>) -> Result<String, SafeFsError> {
    let bytes = read_file(path, limit, owner)?;
    String::from_utf8(bytes).map_err(|e| SafeFsError::Io {
        path: path.to_path_buf(),
        op: "read as UTF-8",
        source: io::Error::new(io::ErrorKind::InvalidData, e.utf8_error()),
    })
}

/// Creates `dir` with `mode` (and its missing parents) if it does not
/// exist, then checks it is a real directory owned by `owner` and writable
/// by nobody else.
pub fn check_private_dir(dir: &Path, owner: u32, mode: u32) -> Result<(), SafeFsError> {
    let io = |op| {
        move |source| SafeFsError::Io {
            path: dir.to_path_buf(),
            op,
            source,
        }
    };
    match std::fs::symlink_metadata(dir) {
        Err(e) if e.kind() == io::ErrorKind::NotFound => {
            std::fs::DirBuilder::new()
                .mode(mode)
                .recursive(true)
                .create(dir)
                .map_err(io("create directory"))?;
        }
        Err(e) => return Err(io("stat")(e)),
        Ok(_) => {}
    }
    let meta = std::fs::symlink_metadata(dir).map_err(io("stat"))?;
    if meta.file_type().is_symlink() {
        return Err(SafeFsError::Symlink(dir.to_path_buf()));
    }
    if !meta.is_dir() {
        return Err(SafeFsError::NotADirectory(dir.to_path_buf()));
    }
    if meta.uid() != owner {
        return Err(SafeFsError::WrongOwner {
            path: dir.to_path_buf(),
            owner: meta.uid(),
            expected: owner,
        });
    }
    let mode = meta.permissions().mode() & 0o7777;
    if mode & 0o022 != 0 {
        return Err(SafeFsError::OthersMayWrite {
            path: dir.to_path_buf(),
            mode,
        });
    }
    Ok(())
}

/// 16 hex digits from the kernel's random source.
fn random_suffix() -> String {
    let mut b = [0u8; 8];
    // SAFETY: `b` is valid for 8 bytes of writes.
    let n = unsafe { libc::getrandom(b.as_mut_ptr().cast(), b.len(), 0) };
    if n != b.len() as isize {
        // no getrandom (very old kernel): time and pid, still never reused
        // in practice, and O_EXCL refuses a collision anyway
        let t = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos() as u64);
        b = (t ^ (u64::from(std::process::id()) << 40)).to_le_bytes();
    }
    b.iter().map(|x| format!("{x:02x}")).collect()
}

/// Creates a new file `dir/<prefix><random>` (mode 0o600) for writing,
/// refusing to follow a link or to open anything that exists already.
pub fn create_temp(dir: &Path, prefix: &str) -> Result<(File, PathBuf), SafeFsError> {
    let mut last = None;
    for _ in 0..8 {
        let path = dir.join(format!("{prefix}{}", random_suffix()));
        match std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .mode(0o600)
            .custom_flags(libc::O_NOFOLLOW)
            .open(&path)
        {
            Ok(f) => return Ok((f, path)),
            Err(e) if e.kind() == io::ErrorKind::AlreadyExists => last = Some(e),
            Err(e) => {
                return Err(SafeFsError::Io {
                    path,
                    op: "create temporary file",
                    source: e,
                })
            }
        }
    }
    Err(SafeFsError::Io {
        path: dir.to_path_buf(),
        op: "create temporary file (8 names taken)",
        source: last.unwrap_or_else(|| io::Error::other("name collision")),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tmp(tag: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("vscreen-safefs-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        std::fs::set_permissions(&d, std::fs::Permissions::from_mode(0o755)).unwrap();
        d
    }

    /// Issue 10 item 5: a link to /dev/zero grew RSS until out of memory; a
    /// FIFO blocked forever.
    #[test]
    fn links_devices_fifos_and_big_files_are_refused() {
        let d = tmp("read");
        let link = d.join("zero-link");
        std::os::unix::fs::symlink("/dev/zero", &link).unwrap();
        let e = read_file(&link, 1024, None).unwrap_err();
        assert!(matches!(e, SafeFsError::Symlink(_)), "{e}");
        let e = read_file(Path::new("/dev/zero"), 1024, None).unwrap_err();
        assert!(e.to_string().contains("a character device"), "{e}");
        let fifo = d.join("fifo");
        let c = std::ffi::CString::new(fifo.to_str().unwrap()).unwrap();
        // SAFETY: `c` is a NUL-terminated path that outlives the call.
        assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
        let t0 = std::time::Instant::now();
        let e = read_file(&fifo, 1024, None).unwrap_err();
        assert!(e.to_string().contains("a FIFO"), "{e}");
        assert!(t0.elapsed() < std::time::Duration::from_secs(1));
        let big = d.join("big");
        std::fs::write(&big, vec![b'x'; 2000]).unwrap();
        let e = read_file(&big, 1024, None).unwrap_err();
        assert!(
            e.to_string().contains("2000 bytes, over the limit of 1024"),
            "{e}"
        );
        assert_eq!(read_file(&big, 2000, None).unwrap().len(), 2000);
        let e = read_file(&d, 1024, None).unwrap_err();
        assert!(e.to_string().contains("a directory"), "{e}");
        // SAFETY: geteuid has no preconditions and cannot fail.
        let me = unsafe { libc::geteuid() };
        let e = read_file(&big, 4096, Some(me + 1)).unwrap_err();
        assert!(matches!(e, SafeFsError::WrongOwner { .. }), "{e}");
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn private_dirs_are_created_and_checked() {
        let d = tmp("dir");
        // SAFETY: geteuid has no preconditions and cannot fail.
        let me = unsafe { libc::geteuid() };
        let sub = d.join("state");
        check_private_dir(&sub, me, 0o750).unwrap();
        assert!(sub.is_dir());
        std::fs::set_permissions(&sub, std::fs::Permissions::from_mode(0o777)).unwrap();
        let e = check_private_dir(&sub, me, 0o750).unwrap_err();
        assert!(
            e.to_string()
                .contains("mode 0777 lets other users write it"),
            "{e}"
        );
        let link = d.join("link");
        std::os::unix::fs::symlink(&sub, &link).unwrap();
        assert!(matches!(
            check_private_dir(&link, me, 0o750),
            Err(SafeFsError::Symlink(_))
        ));
        assert!(matches!(
            check_private_dir(&d, me + 1, 0o750),
            Err(SafeFsError::WrongOwner { .. })
        ));
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn temp_files_are_new_and_unpredictable() {
        let d = tmp("temp");
        let (_, a) = create_temp(&d, ".t.").unwrap();
        let (_, b) = create_temp(&d, ".t.").unwrap();
        assert_ne!(a, b);
        let mode = std::fs::metadata(&a).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode, 0o600);
        let _ = std::fs::remove_dir_all(&d);
    }
}
