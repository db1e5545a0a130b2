//! Logging that journald understands.
//!
//! Under systemd, a service's stderr is a stream into the journal, and
//! systemd says so by setting `JOURNAL_STREAM=<device>:<inode>` of that
//! stream. A line starting with `<N>` (sd-daemon(3): 3 error, 4 warning,
//! 6 info, 7 debug) is then stored with priority N, so `journalctl -p warning`
//! and the colouring work. Elsewhere (a terminal, a pipe) lines are plain:
//! `LEVEL target: message`.
//!
//! This is the process's `log` backend; the real-time loop never calls it
//! directly (it hands fixed-size events to a logger thread that does).

use std::io::Write;
use std::os::fd::AsRawFd;

/// The sd-daemon(3) priority of a `log` level.
pub fn priority(level: log::Level) -> u8 {
    match level {
        log::Level::Error => 3,
        log::Level::Warn => 4,
        log::Level::Info => 6,
        log::Level::Debug | log::Level::Trace => 7,
    }
}

/// One record as written: with a `<N>` prefix on every line for the journal
/// (a multi-line message becomes several journal entries, each with its
/// priority), or plain.
pub fn format_record(level: log::Level, target: &str, msg: &str, journal: bool) -> String {
    let mut out = String::with_capacity(msg.len() + 32);
    for (i, line) in msg.split('\n').enumerate() {
        if journal {
            out.push_str(&format!("<{}>", priority(level)));
        }
        if i == 0 {
            if journal {
                out.push_str(&format!("{target}: {line}\n"));
            } else {
                out.push_str(&format!("{level:<5} {target}: {line}\n"));
            }
        } else {
            out.push_str(&format!("  {line}\n"));
        }
    }
    out
}

/// Whether `journal_stream` (the `JOURNAL_STREAM` value) names the file
/// behind `fd` (systemd's own check: the variable may be inherited by a
/// process whose stderr was redirected since).
pub fn journal_stream_is(journal_stream: &str, fd: &impl AsRawFd) -> bool {
    let Some((dev, ino)) = journal_stream.split_once(':') else {
        return false;
    };
    let (Ok(dev), Ok(ino)) = (dev.parse::<u64>(), ino.parse::<u64>()) else {
        return false;
    };
    // SAFETY: `stat` is a C struct of integers, for which all-zero bytes are a valid
    // value; fstat overwrites it.
    let mut st: libc::stat = unsafe { std::mem::zeroed() };
    // SAFETY: `st` is valid for writes; fstat on any fd is memory-safe.
    if unsafe { libc::fstat(fd.as_raw_fd(), &mut st) } != 0 {
        return false;
    }
    st.st_dev as u64 == dev && st.st_ino as u64 == ino
}

/// The `log` backend on stderr.
pub struct StderrLogger {
    journal: bool,
    level: log::LevelFilter,
}

impl StderrLogger {
    /// A logger that writes journal priorities if stderr is the journal.
    pub fn new(level: log::LevelFilter) -> Self {
        let journal = std::env::var("JOURNAL_STREAM")
            .is_ok_and(|v| journal_stream_is(&v, &std::io::stderr()));
        StderrLogger { journal, level }
    }

    /// Whether records carry journal priorities.
    pub fn is_journal(&self) -> bool {
        self.journal
    }
}

impl log::Log for StderrLogger {
    fn enabled(&self, m: &log::Metadata<'_>) -> bool {
        m.level() <= self.level
    }

    fn log(&self, record: &log::Record<'_>) {
        if !self.enabled(record.metadata()) {
            return;
        }
        let text = format_record(
            record.level(),
            record.target(),
            &record.args().to_string(),
            self.journal,
        );
        // one write per record, so lines of concurrent threads do not interleave
        let _ = std::io::stderr().lock().write_all(text.as_bytes());
    }

    fn flush(&self) {
        let _ = std::io::stderr().flush();
    }
}

/// Installs the stderr/journal logger as the process's `log` backend.
pub fn init(level: log::LevelFilter) -> Result<(), log::SetLoggerError> {
    // leaked once: the logger lives as long as the process
    log::set_logger(Box::leak(Box::new(StderrLogger::new(level))))?;
    log::set_max_level(level);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn journal_lines_carry_priorities() {
        assert_eq!(
            format_record(log::Level::Error, "vscreen", "bus off", true),
            "<3>vscreen: bus off\n"
        );
        assert_eq!(
            format_record(log::Level::Warn, "t", "a\nb", true),
            "<4>t: a\n<4>  b\n"
        );
        assert_eq!(format_record(log::Level::Info, "t", "x", true), "<6>t: x\n");
        assert_eq!(
            format_record(log::Level::Trace, "t", "x", true),
            "<7>t: x\n"
        );
        assert_eq!(
            format_record(log::Level::Info, "t", "x", false),
            "INFO  t: x\n"
        );
    }

    #[test]
    fn journal_stream_must_match_the_fd() {
        let f = std::fs::File::open("/proc/self/exe").unwrap();
        // SAFETY: all-zero is a valid `stat`; `st` is valid for fstat's write.
        let mut st: libc::stat = unsafe { std::mem::zeroed() };
        // SAFETY: as above.
        assert_eq!(unsafe { libc::fstat(f.as_raw_fd(), &mut st) }, 0);
        let good = format!("{}:{}", st.st_dev, st.st_ino);
        assert!(journal_stream_is(&good, &f));
        assert!(!journal_stream_is(
            &format!("{}:{}", st.st_dev, st.st_ino + 1),
            &f
        ));
        assert!(!journal_stream_is("garbage", &f));
        assert!(!journal_stream_is("1:", &f));
    }
}
