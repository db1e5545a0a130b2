//! The client side of the control socket, used by `vscreen status`, `start`,
//! `stop`, `fault-reset` and `profile apply/show`.

use std::io::{self, BufRead, BufReader, Read, Write};
use std::os::unix::net::UnixStream;
use std::path::{Path, PathBuf};
use std::time::Duration;

use crate::protocol::{
    decode_reply, encode_request_for, Command, ProtocolError, Response, MAX_LINE_BYTES,
};

/// The default socket path (systemd's RuntimeDirectory=vscreen).
pub const DEFAULT_SOCKET: &str = "/run/vscreen/control.sock";

/// Longest reply accepted, bytes: the protocol's line limit and its newline.
const MAX_REPLY_BYTES: u64 = MAX_LINE_BYTES as u64 + 1;

/// What can go wrong talking to the daemon.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ClientError {
    /// Could not connect.
    #[error("cannot connect to the daemon at {}: {source}{}", path.display(), hint(source))]
    Connect {
        /// The socket path.
        path: PathBuf,
        /// The OS error.
        source: io::Error,
    },
    /// Sending or receiving failed.
    #[error("talking to the daemon at {}: {source}", path.display())]
    Io {
        /// The socket path.
        path: PathBuf,
        /// The OS error.
        source: io::Error,
    },
    /// The process answering on the socket is not root, the daemon's user
    /// or ourselves: it may be a fake server put there to capture requests.
    #[error("{}: the process answering is uid {uid}, not root, the `vscreen` user or you: refusing to send it anything (a fake server in a writable directory?)", path.display())]
    UntrustedServer {
        /// The socket path.
        path: PathBuf,
        /// The server's uid.
        uid: u32,
    },
    /// The daemon closed the connection without answering.
    #[error("the daemon at {} closed the connection without an answer", .0.display())]
    NoReply(PathBuf),
    /// The reply was not this protocol's (or another version's).
    #[error("the daemon at {}: {source}", path.display())]
    BadReply {
        /// The socket path.
        path: PathBuf,
        /// What was wrong.
        source: ProtocolError,
    },
}

fn hint(e: &io::Error) -> &'static str {
    match e.kind() {
        io::ErrorKind::NotFound | io::ErrorKind::ConnectionRefused => {
            " (is the daemon running? `systemctl status vscreen`; or pass --socket PATH)"
        }
        io::ErrorKind::PermissionDenied => {
            " (not allowed to open the socket: check its permissions)"
        }
        _ => "",
    }
}

/// The user the packaged daemon runs as (systemd/sysusers.d).
pub const DAEMON_USER: &str = "vscreen";

/// Root, the daemon's user, or the caller itself (a daemon you run yourself).
fn trusted_server(uid: u32) -> bool {
    // SAFETY: geteuid cannot fail.
    let me = unsafe { libc::geteuid() };
    uid == 0 || uid == me || super::auth::user_id(DAEMON_USER) == Some(uid)
}

/// Sends one request and returns the daemon's typed reply (a refusal is a
/// reply too: [`Response::Refused`]).
pub fn request(socket: &Path, cmd: &Command, timeout: Duration) -> Result<Response, ClientError> {
    request_for(socket, cmd, None, timeout)
}

/// As [`request`], made on behalf of the person `actor` (a front end's
/// logged-in user, recorded in the daemon's change record).
pub fn request_for(
    socket: &Path,
    cmd: &Command,
    actor: Option<&str>,
    timeout: Duration,
) -> Result<Response, ClientError> {
    let connect = |source| ClientError::Connect {
        path: socket.to_path_buf(),
        source,
    };
    let io_err = |source| ClientError::Io {
        path: socket.to_path_buf(),
        source,
    };
    let mut stream = UnixStream::connect(socket).map_err(connect)?;
    // issue 10 item 7: whoever can write the socket's directory could stand
    // in a server that captures a profile apply; check who answers first
    let server = super::auth::peer_cred(&stream).map_err(io_err)?;
    if !trusted_server(server.uid) {
        return Err(ClientError::UntrustedServer {
            path: socket.to_path_buf(),
            uid: server.uid,
        });
    }
    stream.set_read_timeout(Some(timeout)).map_err(io_err)?;
    stream.set_write_timeout(Some(timeout)).map_err(io_err)?;
    // a daemon that refuses us at accept answers and closes before reading:
    // then the write fails, but its answer is waiting to be read
    let written = stream.write_all(encode_request_for(cmd, actor).as_bytes());
    if let Err(e) = &written {
        if !matches!(
            e.kind(),
            io::ErrorKind::BrokenPipe | io::ErrorKind::ConnectionReset
        ) {
            return Err(io_err(written.unwrap_err()));
        }
    }
    let mut reader = BufReader::new(stream.take(MAX_REPLY_BYTES));
    let mut reply = String::new();
    let n = match (reader.read_line(&mut reply), written) {
        (Ok(n), _) if n > 0 => n,
        (_, Err(e)) => return Err(io_err(e)),
        (Ok(_), Ok(())) => return Err(ClientError::NoReply(socket.to_path_buf())),
        (Err(e), Ok(())) => return Err(io_err(e)),
    };
    debug_assert!(n > 0);
    decode_reply(reply.trim_end_matches('\n')).map_err(|source| ClientError::BadReply {
        path: socket.to_path_buf(),
        source,
    })
}
