//! The client side of the control socket, used by `vscreen status`, `start`,
//! `stop`, `fault-reset` and `profile apply/show`.

use std::io::{self, BufRead, BufReader, Read, Write};
use std::os::unix::net::UnixStream;
use std::path::{Path, PathBuf};
use std::time::Duration;

use serde_json::Value;

/// The default socket path (systemd's RuntimeDirectory=vscreen).
pub const DEFAULT_SOCKET: &str = "/run/vscreen/control.sock";

/// Longest reply accepted, bytes (a status with full histograms is a few KiB).
const MAX_REPLY_BYTES: u64 = 1024 * 1024;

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
    /// The daemon closed the connection without answering.
    #[error("the daemon at {} closed the connection without an answer", .0.display())]
    NoReply(PathBuf),
    /// The reply was not JSON.
    #[error("the daemon's reply is not JSON: {0}")]
    BadReply(String),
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

/// Sends one request and returns the daemon's reply object.
pub fn request(socket: &Path, req: &Value, timeout: Duration) -> Result<Value, ClientError> {
    let connect = |source| ClientError::Connect {
        path: socket.to_path_buf(),
        source,
    };
    let io_err = |source| ClientError::Io {
        path: socket.to_path_buf(),
        source,
    };
    let mut stream = UnixStream::connect(socket).map_err(connect)?;
    stream.set_read_timeout(Some(timeout)).map_err(io_err)?;
    stream.set_write_timeout(Some(timeout)).map_err(io_err)?;
    let mut line = req.to_string();
    line.push('\n');
    stream.write_all(line.as_bytes()).map_err(io_err)?;
    let mut reader = BufReader::new(stream.take(MAX_REPLY_BYTES));
    let mut reply = String::new();
    let n = reader.read_line(&mut reply).map_err(io_err)?;
    if n == 0 {
        return Err(ClientError::NoReply(socket.to_path_buf()));
    }
    serde_json::from_str(&reply).map_err(|e| ClientError::BadReply(e.to_string()))
}
