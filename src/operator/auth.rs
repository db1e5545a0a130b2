//! Who may do what on the control socket.
//!
//! The kernel tells a Unix-socket server who is on the other end
//! (SO_PEERCRED: the peer's pid, uid and gid at connect time; SO_PEERGROUPS,
//! Linux 4.13+: its supplementary groups at connect time); nothing the client
//! sends can change that. Membership is decided on those credentials of the
//! connecting process, never on the user database: a process that dropped
//! its groups (`setpriv --clear-groups`) has dropped its rights, and one
//! given a group (`setpriv --groups vscreen-operator`) has it. Reading status needs membership of the
//! configured status group; changing anything (start, stop, fault reset,
//! profile apply) needs a privileged uid (root) or membership of the operator
//! group. An operator may also read. A policy without a status group lets
//! every local user who can reach the socket read status.

use std::ffi::{CStr, CString};
use std::io;
use std::os::fd::AsRawFd;
use std::os::unix::net::UnixStream;

/// The peer's credentials as the kernel reported them.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PeerCred {
    /// Process id.
    pub pid: i32,
    /// User id.
    pub uid: u32,
    /// Primary group id.
    pub gid: u32,
}

/// What a request needs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Access {
    /// Read status or the active profile.
    Read,
    /// Change the daemon's state or profile.
    Change,
}

/// Who may read and who may change.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct AccessPolicy {
    /// Users who may do anything (root: `[0]`).
    pub privileged_uids: Vec<u32>,
    /// Members may read status; `None`: anyone who can connect may.
    pub status_gid: Option<u32>,
    /// Members may change state and profile; `None`: only privileged uids.
    pub operator_gid: Option<u32>,
}

impl Default for AccessPolicy {
    fn default() -> Self {
        AccessPolicy {
            privileged_uids: vec![0],
            status_gid: None,
            operator_gid: None,
        }
    }
}

/// Why a request was refused.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum AuthError {
    /// Not in the status group (nor an operator).
    #[error("permission denied: uid {uid} may not read status (needs membership of group {gid})")]
    NotReader {
        /// The peer's uid.
        uid: u32,
        /// The required group.
        gid: u32,
    },
    /// Not an operator.
    #[error("permission denied: uid {uid} may not change the daemon (needs root or membership of the operator group{})", gid.map(|g| format!(" {g}")).unwrap_or_else(|| ", and none is configured".into()))]
    NotOperator {
        /// The peer's uid.
        uid: u32,
        /// The operator group, if configured.
        gid: Option<u32>,
    },
}

/// What a peer may do at most, decided once at accept, before anything it
/// sends is read.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum PeerClass {
    /// Neither read nor change: closed at once.
    Nobody,
    /// Read only (the status group, or anyone if no status group is set).
    Reader,
    /// Read and change (a privileged uid or the operator group); may use the
    /// connection slots kept for operators.
    Operator,
}

impl AccessPolicy {
    /// The most a peer may do (see [`PeerClass`]).
    pub fn class(&self, cred: &PeerCred, groups: &[u32]) -> PeerClass {
        if self.authorize(cred, groups, Access::Change).is_ok() {
            PeerClass::Operator
        } else if self.authorize(cred, groups, Access::Read).is_ok() {
            PeerClass::Reader
        } else {
            PeerClass::Nobody
        }
    }

    /// True for a uid that may do anything (root).
    pub fn is_privileged(&self, uid: u32) -> bool {
        self.privileged_uids.contains(&uid)
    }

    /// Decides whether a peer with `cred` and supplementary `groups` may
    /// perform a request needing `access`. Pure: the policy's core.
    pub fn authorize(
        &self,
        cred: &PeerCred,
        groups: &[u32],
        access: Access,
    ) -> Result<(), AuthError> {
        let member = |g: Option<u32>| g.is_some_and(|g| cred.gid == g || groups.contains(&g));
        let privileged = self.privileged_uids.contains(&cred.uid);
        let operator = privileged || member(self.operator_gid);
        match access {
            Access::Change if operator => Ok(()),
            Access::Change => Err(AuthError::NotOperator {
                uid: cred.uid,
                gid: self.operator_gid,
            }),
            Access::Read => match self.status_gid {
                None => Ok(()),
                Some(_) if operator || member(self.status_gid) => Ok(()),
                Some(gid) => Err(AuthError::NotReader { uid: cred.uid, gid }),
            },
        }
    }
}

/// The credentials of the process on the other end of `stream`.
pub fn peer_cred(stream: &UnixStream) -> io::Result<PeerCred> {
    let mut cred = libc::ucred {
        pid: 0,
        uid: 0,
        gid: 0,
    };
    let mut len = std::mem::size_of::<libc::ucred>() as libc::socklen_t;
    // SAFETY: `cred` and `len` are valid for writes of the sizes passed; the
    // fd is open for the lifetime of `stream`.
    let rc = unsafe {
        libc::getsockopt(
            stream.as_raw_fd(),
            libc::SOL_SOCKET,
            libc::SO_PEERCRED,
            (&mut cred as *mut libc::ucred).cast(),
            &mut len,
        )
    };
    if rc != 0 {
        return Err(io::Error::last_os_error());
    }
    Ok(PeerCred {
        pid: cred.pid,
        uid: cred.uid,
        gid: cred.gid,
    })
}

/// Most supplementary groups read from a peer (Linux's NGROUPS_MAX is 65536;
/// a process in more than 1024 groups is not an operator's CLI).
const MAX_PEER_GROUPS: usize = 1024;

/// The supplementary groups of the process on the other end of `stream`, as
/// they were when it connected (SO_PEERGROUPS, Linux 4.13+).
pub fn peer_groups(stream: &UnixStream) -> io::Result<Vec<u32>> {
    let mut buf: Vec<libc::gid_t> = vec![0; 64];
    loop {
        let mut len = (buf.len() * std::mem::size_of::<libc::gid_t>()) as libc::socklen_t;
        // SAFETY: `buf` is valid for writes of `len` bytes; the fd is open for
        // the lifetime of `stream`.
        let rc = unsafe {
            libc::getsockopt(
                stream.as_raw_fd(),
                libc::SOL_SOCKET,
                libc::SO_PEERGROUPS,
                buf.as_mut_ptr().cast(),
                &mut len,
            )
        };
        let n = len as usize / std::mem::size_of::<libc::gid_t>();
        if rc == 0 {
            buf.truncate(n.min(buf.len()));
            return Ok(buf);
        }
        let e = io::Error::last_os_error();
        // ERANGE: `len` now says how much room the list needs
        if e.raw_os_error() == Some(libc::ERANGE) && n > buf.len() && n <= MAX_PEER_GROUPS {
            buf.resize(n, 0);
            continue;
        }
        return Err(e);
    }
}

/// The supplementary groups of user `uid` in the user database, with `gid`
/// as the primary group; empty if the user is unknown. Not used to authorize
/// (see [`peer_groups`]); kept for tools that ask what a user's groups are.
pub fn groups_of(uid: u32, gid: u32) -> Vec<u32> {
    let Some(name) = user_name(uid) else {
        return Vec::new();
    };
    let Ok(cname) = CString::new(name) else {
        return Vec::new();
    };
    let mut n: libc::c_int = 64;
    loop {
        let mut buf: Vec<libc::gid_t> = vec![0; n as usize];
        let mut count = n;
        // SAFETY: `buf` holds `count` entries; getgrouplist writes at most that
        // many and updates `count`.
        let rc = unsafe { libc::getgrouplist(cname.as_ptr(), gid, buf.as_mut_ptr(), &mut count) };
        if rc >= 0 {
            buf.truncate(count.max(0) as usize);
            return buf;
        }
        if count <= n || n > 65536 {
            return Vec::new();
        }
        n = count;
    }
}

fn user_name(uid: u32) -> Option<String> {
    // SAFETY: `passwd` is a C struct of integers and raw pointers, for which all-zero
    // bytes are a valid value (null pointers); getpwuid_r overwrites it.
    let mut pwd: libc::passwd = unsafe { std::mem::zeroed() };
    let mut result: *mut libc::passwd = std::ptr::null_mut();
    let mut buf = vec![0 as libc::c_char; 16384];
    // SAFETY: all pointers are valid for the sizes passed; on success `result`
    // points at `pwd`, whose strings live in `buf`.
    let rc = unsafe { libc::getpwuid_r(uid, &mut pwd, buf.as_mut_ptr(), buf.len(), &mut result) };
    if rc != 0 || result.is_null() {
        return None;
    }
    // SAFETY: pw_name is a NUL-terminated string in `buf`.
    Some(
        unsafe { CStr::from_ptr(pwd.pw_name) }
            .to_string_lossy()
            .into_owned(),
    )
}

/// The uid of the user named `name`, if it exists.
pub fn user_id(name: &str) -> Option<u32> {
    let cname = CString::new(name).ok()?;
    // SAFETY: libc::passwd is plain old data (integers and pointers); all-zero is a valid value, and getpwnam_r fills it.
    let mut pwd: libc::passwd = unsafe { std::mem::zeroed() };
    let mut result: *mut libc::passwd = std::ptr::null_mut();
    let mut buf = vec![0 as libc::c_char; 16384];
    // SAFETY: as for getpwuid_r above.
    let rc = unsafe {
        libc::getpwnam_r(
            cname.as_ptr(),
            &mut pwd,
            buf.as_mut_ptr(),
            buf.len(),
            &mut result,
        )
    };
    if rc != 0 || result.is_null() {
        return None;
    }
    Some(pwd.pw_uid)
}

/// The gid of the group named `name`, if it exists.
pub fn group_id(name: &str) -> Option<u32> {
    let cname = CString::new(name).ok()?;
    // SAFETY: as for `passwd` in user_name: integers and raw pointers, all-zero is valid.
    let mut grp: libc::group = unsafe { std::mem::zeroed() };
    let mut result: *mut libc::group = std::ptr::null_mut();
    let mut buf = vec![0 as libc::c_char; 65536];
    // SAFETY: as for getpwuid_r above.
    let rc = unsafe {
        libc::getgrnam_r(
            cname.as_ptr(),
            &mut grp,
            buf.as_mut_ptr(),
            buf.len(),
            &mut result,
        )
    };
    if rc != 0 || result.is_null() {
        return None;
    }
    Some(grp.gr_gid)
}

#[cfg(test)]
mod tests {
    use super::*;

    const POLICY: AccessPolicy = AccessPolicy {
        privileged_uids: Vec::new(),
        status_gid: Some(100),
        operator_gid: Some(200),
    };

    fn cred(uid: u32, gid: u32) -> PeerCred {
        PeerCred { pid: 1, uid, gid }
    }

    #[test]
    fn root_may_do_anything() {
        let p = AccessPolicy {
            privileged_uids: vec![0],
            ..POLICY
        };
        assert_eq!(p.authorize(&cred(0, 0), &[], Access::Change), Ok(()));
        assert_eq!(p.authorize(&cred(0, 0), &[], Access::Read), Ok(()));
    }

    #[test]
    fn status_group_reads_but_does_not_change() {
        assert_eq!(
            POLICY.authorize(&cred(1000, 1000), &[100], Access::Read),
            Ok(())
        );
        assert_eq!(
            POLICY.authorize(&cred(1000, 100), &[], Access::Read),
            Ok(())
        );
        assert!(matches!(
            POLICY.authorize(&cred(1000, 1000), &[100], Access::Change),
            Err(AuthError::NotOperator {
                uid: 1000,
                gid: Some(200)
            })
        ));
    }

    #[test]
    fn operators_change_and_read() {
        assert_eq!(
            POLICY.authorize(&cred(1001, 1001), &[200], Access::Change),
            Ok(())
        );
        assert_eq!(
            POLICY.authorize(&cred(1001, 1001), &[200], Access::Read),
            Ok(())
        );
    }

    #[test]
    fn strangers_are_refused() {
        assert!(matches!(
            POLICY.authorize(&cred(1002, 1002), &[5, 6], Access::Read),
            Err(AuthError::NotReader {
                uid: 1002,
                gid: 100
            })
        ));
        let open = AccessPolicy {
            status_gid: None,
            ..POLICY
        };
        assert_eq!(open.authorize(&cred(1002, 1002), &[], Access::Read), Ok(()));
        let no_ops = AccessPolicy {
            operator_gid: None,
            ..POLICY
        };
        let e = no_ops
            .authorize(&cred(1002, 1002), &[200], Access::Change)
            .unwrap_err();
        assert!(e.to_string().contains("none is configured"), "{e}");
    }

    #[test]
    fn peer_cred_of_a_socketpair_is_ourselves() {
        let (a, _b) = UnixStream::pair().unwrap();
        let c = peer_cred(&a).unwrap();
        assert_eq!(c.pid as u32, std::process::id());
        // SAFETY: geteuid has no preconditions and cannot fail.
        assert_eq!(c.uid, unsafe { libc::geteuid() });
    }

    #[test]
    fn peer_groups_of_a_socketpair_are_ours() {
        let (a, _b) = UnixStream::pair().unwrap();
        let mut ours: Vec<u32> = {
            // SAFETY: getgroups(0, NULL) only returns the count; nothing is written.
            let n = unsafe { libc::getgroups(0, std::ptr::null_mut()) };
            let mut g = vec![0; n.max(0) as usize];
            // SAFETY: `g` holds `n` gid_t, the size passed, so getgroups writes within it.
            let n = unsafe { libc::getgroups(n, g.as_mut_ptr()) };
            g.truncate(n.max(0) as usize);
            g
        };
        let mut theirs = peer_groups(&a).unwrap();
        ours.sort_unstable();
        theirs.sort_unstable();
        assert_eq!(theirs, ours);
    }

    #[test]
    fn classes_follow_the_policy() {
        assert_eq!(POLICY.class(&cred(1, 1), &[200]), PeerClass::Operator);
        assert_eq!(POLICY.class(&cred(1, 100), &[]), PeerClass::Reader);
        assert_eq!(POLICY.class(&cred(1, 1), &[5]), PeerClass::Nobody);
    }

    #[test]
    fn root_group_resolves() {
        assert_eq!(group_id("root"), Some(0));
        assert_eq!(group_id("no-such-group-vscreen-test"), None);
        assert!(groups_of(0, 0).contains(&0));
    }
}
