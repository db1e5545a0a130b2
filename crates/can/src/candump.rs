//! Capture and replay in can-utils' `candump -L` log format.
//!
//! `candump -L can0 > run.log` writes one frame per line:
//!
//! ```text
//! (1700000000.123456) can0 00E#0000003F          standard id: 3 hex digits, data in hex
//! (1700000000.123789) can0 029#R8                remote frame, DLC 8 (`029#R` for DLC 0)
//! (1700000000.124001) can0 1A5C0006#A0860100...  extended id: 8 hex digits
//! ```
//!
//! The same file can be replayed with `canplayer -I run.log`, decoded by `cantools decode`,
//! or loaded into SavvyCAN. [`CaptureWriter`] writes this format (buffered);
//! [`CaptureThread`] runs one on its own thread, draining a bus tap, so the real-time loop
//! never touches the file; [`CandumpReader`] reads a log back as `(timestamp_ns, iface,
//! Frame)` records and [`replay`] plays them onto a bus with the log's timing (into the plant
//! or a test); [`parse_line`] / [`parse_frame`] parse single lines or frame fields.
//!
//! Accepted on input beyond what candump writes: `.` separators between data bytes (cansend
//! syntax), lowercase hex, 1..=9 fractional digits in the timestamp, blank lines, and the
//! `_X` raw-DLC suffix of an 8-byte frame (ignored: a classic frame carries 8 bytes either
//! way). Refused with a typed error naming the line: CAN FD frames (`##`), error frames (an
//! id with `CAN_ERR_FLAG`), ids that do not fit 11/29 bits, odd hex digits, more than 8 bytes.

use crate::frame::{CanId, Frame};
use std::fmt::Write as _;
use std::io::{self, BufRead, BufWriter, Write};
use thiserror::Error;

/// What was wrong with a candump line.
#[derive(Clone, Debug, PartialEq, Eq, Error)]
#[non_exhaustive]
pub enum ParseErrorKind {
    /// The line does not start with `(seconds.fraction)`.
    #[error("missing or malformed timestamp `(sec.usec)`")]
    BadTimestamp,
    /// No interface name after the timestamp.
    #[error("missing interface name")]
    MissingInterface,
    /// No `id#data` field after the interface.
    #[error("missing `id#data` frame field")]
    MissingFrame,
    /// Extra fields after the frame.
    #[error("unexpected text after the frame: `{0}`")]
    Trailing(String),
    /// The id is not 3 (standard) or 8 (extended) hex digits, or not hex.
    #[error("bad CAN id `{0}` (3 hex digits standard, 8 extended)")]
    BadId(String),
    /// The id does not fit its format.
    #[error("CAN id {0:#x} out of range for its format")]
    IdOutOfRange(u32),
    /// An error frame (CAN_ERR_FLAG set in the id).
    #[error("error frame (id {0:#010x}) is not a data frame")]
    ErrorFrame(u32),
    /// A CAN FD frame (`id##flags data`).
    #[error("CAN FD frames are not supported (classic CAN only)")]
    CanFd,
    /// The data field is not hex byte pairs.
    #[error("bad data field `{0}` (hex byte pairs expected)")]
    BadData(String),
    /// More than 8 data bytes.
    #[error("{0} data bytes exceed the 8 of a classic frame")]
    TooLong(usize),
    /// A bad remote-frame length (`R` followed by something other than 0..8).
    #[error("bad remote frame length `{0}`")]
    BadRemoteLen(String),
}

/// A candump file could not be read.
#[derive(Debug, Error)]
#[non_exhaustive]
pub enum CandumpError {
    /// A line did not parse.
    #[error("candump line {line}: {kind}")]
    Parse {
        /// 1-based line number.
        line: usize,
        /// What was wrong.
        kind: ParseErrorKind,
    },
    /// Reading failed.
    #[error("candump line {line}: read error: {source}")]
    Io {
        /// 1-based line number being read.
        line: usize,
        /// The I/O error.
        #[source]
        source: io::Error,
    },
}

/// One frame read from a capture.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Record {
    /// Timestamp, ns since the Unix epoch (or whatever epoch the capture used).
    pub timestamp_ns: u64,
    /// Interface name as written (`can0`, `vcan0`, …).
    pub iface: String,
    /// The frame.
    pub frame: Frame,
}

fn hex_val(c: u8) -> Option<u8> {
    match c {
        b'0'..=b'9' => Some(c - b'0'),
        b'a'..=b'f' => Some(c - b'a' + 10),
        b'A'..=b'F' => Some(c - b'A' + 10),
        _ => None,
    }
}

fn parse_hex_u32(s: &str) -> Option<u32> {
    if s.is_empty() || s.len() > 8 {
        return None;
    }
    s.bytes()
        .try_fold(0u32, |acc, c| hex_val(c).map(|v| acc << 4 | v as u32))
}

/// Parse a frame field `id#data` (`123#DEADBEEF`, `123#R`, `123#R8`, `12345678#00`).
pub fn parse_frame(field: &str) -> Result<Frame, ParseErrorKind> {
    let (id_s, rest) = field
        .split_once('#')
        .ok_or_else(|| ParseErrorKind::BadId(field.to_string()))?;
    if rest.starts_with('#') {
        return Err(ParseErrorKind::CanFd);
    }
    let raw = parse_hex_u32(id_s).ok_or_else(|| ParseErrorKind::BadId(id_s.to_string()))?;
    let id = match id_s.len() {
        3 => CanId::Standard(raw as u16),
        8 => {
            if raw & 0x2000_0000 != 0 {
                return Err(ParseErrorKind::ErrorFrame(raw));
            }
            if raw > crate::frame::MAX_EXTENDED_ID {
                return Err(ParseErrorKind::IdOutOfRange(raw));
            }
            CanId::Extended(raw)
        }
        _ => return Err(ParseErrorKind::BadId(id_s.to_string())),
    };
    if raw > 0x7FF && !id.is_extended() {
        return Err(ParseErrorKind::IdOutOfRange(raw));
    }
    if let Some(len_s) = rest.strip_prefix(['R', 'r']) {
        let dlc = match len_s.as_bytes() {
            [] => 0,
            [c @ b'0'..=b'8'] => c - b'0',
            // 8 followed by a raw DLC 9..F: still an 8-byte request.
            [b'8', b'_', c] if hex_val(*c).is_some_and(|v| v > 8) => 8,
            _ => return Err(ParseErrorKind::BadRemoteLen(len_s.to_string())),
        };
        return Frame::remote(id, dlc).map_err(|_| ParseErrorKind::IdOutOfRange(raw));
    }
    let mut data = [0u8; 8];
    let mut n = 0usize;
    let bytes = rest.as_bytes();
    let mut i = 0usize;
    while i < bytes.len() {
        match bytes[i] {
            b'.' => {
                i += 1;
                continue;
            }
            b'_' if n == 8
                && bytes.len() == i + 2
                && hex_val(bytes[i + 1]).is_some_and(|v| v > 8) =>
            {
                break;
            }
            _ => {}
        }
        let (hi, lo) = match (
            bytes.get(i).copied().and_then(hex_val),
            bytes.get(i + 1).copied().and_then(hex_val),
        ) {
            (Some(h), Some(l)) => (h, l),
            _ => return Err(ParseErrorKind::BadData(rest.to_string())),
        };
        if n == 8 {
            let total = rest.bytes().filter(|c| c.is_ascii_hexdigit()).count() / 2;
            return Err(ParseErrorKind::TooLong(total));
        }
        data[n] = hi << 4 | lo;
        n += 1;
        i += 2;
    }
    Frame::new(id, &data[..n]).map_err(|_| ParseErrorKind::IdOutOfRange(raw))
}

fn parse_timestamp(s: &str) -> Option<u64> {
    let inner = s.strip_prefix('(')?.strip_suffix(')')?;
    let (sec, frac) = inner.split_once('.')?;
    if sec.is_empty() || frac.is_empty() || frac.len() > 9 {
        return None;
    }
    if !sec.bytes().all(|c| c.is_ascii_digit()) || !frac.bytes().all(|c| c.is_ascii_digit()) {
        return None;
    }
    let sec: u64 = sec.parse().ok()?;
    let mut frac_ns: u64 = frac.parse().ok()?;
    for _ in frac.len()..9 {
        frac_ns *= 10;
    }
    sec.checked_mul(1_000_000_000)?.checked_add(frac_ns)
}

/// Parse one `candump -L` line into (timestamp ns, interface, frame).
pub fn parse_line(line: &str) -> Result<(u64, &str, Frame), ParseErrorKind> {
    let mut it = line.split_ascii_whitespace();
    let ts = it
        .next()
        .and_then(parse_timestamp)
        .ok_or(ParseErrorKind::BadTimestamp)?;
    let iface = it.next().ok_or(ParseErrorKind::MissingInterface)?;
    let field = it.next().ok_or(ParseErrorKind::MissingFrame)?;
    let frame = parse_frame(field)?;
    if let Some(extra) = it.next() {
        return Err(ParseErrorKind::Trailing(extra.to_string()));
    }
    Ok((ts, iface, frame))
}

/// Write `frame` as a candump frame field (`123#DEADBEEF`) into `out`. No allocation.
pub fn write_frame_field<W: std::fmt::Write>(out: &mut W, frame: &Frame) -> std::fmt::Result {
    match frame.id() {
        CanId::Standard(id) => write!(out, "{id:03X}#")?,
        CanId::Extended(id) => write!(out, "{id:08X}#")?,
    }
    if frame.is_remote() {
        out.write_char('R')?;
        if frame.dlc() > 0 {
            write!(out, "{}", frame.dlc())?;
        }
        return Ok(());
    }
    for b in frame.data() {
        write!(out, "{b:02X}")?;
    }
    Ok(())
}

/// Format a whole `candump -L` line (without newline) into a `String` (for tests and tools;
/// the capture path uses [`CaptureWriter`], which does not allocate).
pub fn format_line(timestamp_ns: u64, iface: &str, frame: &Frame) -> String {
    let mut s = String::with_capacity(48);
    let _ = write!(
        s,
        "({}.{:06}) {} ",
        timestamp_ns / 1_000_000_000,
        (timestamp_ns % 1_000_000_000) / 1_000,
        iface
    );
    let _ = write_frame_field(&mut s, frame);
    s
}

/// Buffered `candump -L` writer for a capture thread. Timestamps are written with
/// microsecond resolution, as candump does.
pub struct CaptureWriter<W: Write> {
    out: BufWriter<W>,
    frames: u64,
}

impl CaptureWriter<std::fs::File> {
    /// Create (truncate) a capture file.
    pub fn create(path: &std::path::Path) -> io::Result<CaptureWriter<std::fs::File>> {
        Ok(CaptureWriter::new(std::fs::File::create(path)?))
    }
}

struct IoFmt<'a, W: Write> {
    w: &'a mut W,
    err: Option<io::Error>,
}

impl<W: Write> std::fmt::Write for IoFmt<'_, W> {
    fn write_str(&mut self, s: &str) -> std::fmt::Result {
        self.w.write_all(s.as_bytes()).map_err(|e| {
            self.err = Some(e);
            std::fmt::Error
        })
    }
}

impl<W: Write> CaptureWriter<W> {
    /// Wrap `inner` (64 KiB buffer).
    pub fn new(inner: W) -> CaptureWriter<W> {
        CaptureWriter {
            out: BufWriter::with_capacity(64 * 1024, inner),
            frames: 0,
        }
    }

    /// Append one frame. Buffered: call [`CaptureWriter::flush`] to push it out.
    pub fn write(&mut self, timestamp_ns: u64, iface: &str, frame: &Frame) -> io::Result<()> {
        write!(
            self.out,
            "({}.{:06}) {} ",
            timestamp_ns / 1_000_000_000,
            (timestamp_ns % 1_000_000_000) / 1_000,
            iface
        )?;
        let mut f = IoFmt {
            w: &mut self.out,
            err: None,
        };
        if write_frame_field(&mut f, frame).is_err() {
            return Err(f
                .err
                .unwrap_or_else(|| io::Error::other("formatting a CAN frame failed")));
        }
        self.out.write_all(b"\n")?;
        self.frames += 1;
        Ok(())
    }

    /// Frames written so far.
    pub fn frames(&self) -> u64 {
        self.frames
    }

    /// Flush the buffer to the underlying writer.
    pub fn flush(&mut self) -> io::Result<()> {
        self.out.flush()
    }

    /// Flush and return the underlying writer.
    pub fn into_inner(self) -> io::Result<W> {
        self.out.into_inner().map_err(|e| e.into_error())
    }
}

/// Reads a `candump -L` log, yielding [`Record`]s; errors name the 1-based line.
pub struct CandumpReader<R: BufRead> {
    input: R,
    line_no: usize,
    buf: String,
}

impl CandumpReader<io::BufReader<std::fs::File>> {
    /// Open a capture file.
    pub fn open(path: &std::path::Path) -> io::Result<Self> {
        Ok(CandumpReader::new(io::BufReader::new(std::fs::File::open(
            path,
        )?)))
    }
}

impl<R: BufRead> CandumpReader<R> {
    /// Read from `input`.
    pub fn new(input: R) -> CandumpReader<R> {
        CandumpReader {
            input,
            line_no: 0,
            buf: String::new(),
        }
    }

    /// The next record, `Ok(None)` at end of input. Blank lines are skipped.
    pub fn next_record(&mut self) -> Result<Option<Record>, CandumpError> {
        loop {
            self.buf.clear();
            self.line_no += 1;
            let n = self
                .input
                .read_line(&mut self.buf)
                .map_err(|source| CandumpError::Io {
                    line: self.line_no,
                    source,
                })?;
            if n == 0 {
                return Ok(None);
            }
            if self.buf.trim().is_empty() {
                continue;
            }
            return match parse_line(&self.buf) {
                Ok((timestamp_ns, iface, frame)) => Ok(Some(Record {
                    timestamp_ns,
                    iface: iface.to_string(),
                    frame,
                })),
                Err(kind) => Err(CandumpError::Parse {
                    line: self.line_no,
                    kind,
                }),
            };
        }
    }
}

impl<R: BufRead> Iterator for CandumpReader<R> {
    type Item = Result<Record, CandumpError>;
    fn next(&mut self) -> Option<Self::Item> {
        self.next_record().transpose()
    }
}

/// Why a replay stopped.
#[derive(Debug, Error)]
#[non_exhaustive]
pub enum ReplayError {
    /// The log could not be read.
    #[error(transparent)]
    Log(#[from] CandumpError),
    /// The bus refused a frame for a reason other than back-pressure.
    #[error("replay: bus error at log line {line}: {source}")]
    Bus {
        /// 1-based record number in the log.
        line: usize,
        /// The bus error.
        #[source]
        source: crate::bus::BusError,
    },
}

/// What a replay did.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct ReplayStats {
    /// Frames sent.
    pub sent: u64,
    /// Frames skipped because the bus reported back-pressure (TxQueueFull).
    pub skipped_tx_full: u64,
    /// Records skipped because their interface did not match the filter.
    pub skipped_iface: u64,
}

/// Replay a `candump -L` log onto `bus`, keeping the log's relative timing on `clock` (as
/// `canplayer` does): the first frame goes out now, each next one `t_i - t_0` later, waiting
/// with [`Clock::sleep_until`](crate::Clock::sleep_until) (a [`SimClock`](crate::SimClock)
/// jumps, so a replay in simulated time runs at once). `only_iface` keeps the records of one
/// interface. Back-pressure skips the frame and counts it; another bus error stops the replay.
pub fn replay<R, B, C>(
    reader: CandumpReader<R>,
    bus: &mut B,
    clock: &C,
    only_iface: Option<&str>,
) -> Result<ReplayStats, ReplayError>
where
    R: BufRead,
    B: crate::bus::CanBus + ?Sized,
    C: crate::clock::Clock + ?Sized,
{
    let mut stats = ReplayStats::default();
    let start = clock.now();
    let mut t0: Option<u64> = None;
    for (i, rec) in reader.enumerate() {
        let rec = rec?;
        if only_iface.is_some_and(|want| want != rec.iface) {
            stats.skipped_iface += 1;
            continue;
        }
        let first = *t0.get_or_insert(rec.timestamp_ns);
        let offset = crate::time::DurationNs::from_ns(rec.timestamp_ns.saturating_sub(first));
        clock.sleep_until(start + offset);
        match bus.try_send(&rec.frame) {
            Ok(()) => stats.sent += 1,
            Err(crate::bus::BusError::TxQueueFull) => stats.skipped_tx_full += 1,
            Err(source) => {
                return Err(ReplayError::Bus {
                    line: i + 1,
                    source,
                })
            }
        }
    }
    Ok(stats)
}

/// A background thread that drains a bus endpoint (typically a [`VirtualBus::tap`] or a
/// dedicated SocketCAN socket) into a [`CaptureWriter`], so the real-time loop never touches
/// the file. Bus events are not written (candump logs frames only).
///
/// [`VirtualBus::tap`]: crate::vbus::VirtualBus::tap
pub struct CaptureThread {
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    handle: Option<std::thread::JoinHandle<io::Result<u64>>>,
}

impl CaptureThread {
    /// Start capturing everything `bus` receives, labelled `iface`, into `writer`. The thread
    /// polls the bus and sleeps `idle_sleep` when nothing is waiting (1 ms is plenty: the
    /// endpoint's queue buffers meanwhile), and flushes whenever it goes idle.
    pub fn spawn<B, W>(
        mut bus: B,
        mut writer: CaptureWriter<W>,
        iface: String,
        idle_sleep: std::time::Duration,
    ) -> CaptureThread
    where
        B: crate::bus::CanBus + 'static,
        W: Write + Send + 'static,
    {
        use std::sync::atomic::Ordering;
        let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let stop2 = stop.clone();
        let handle = std::thread::spawn(move || -> io::Result<u64> {
            let mut dirty = false;
            loop {
                match bus.try_recv() {
                    Ok(Some(crate::bus::Rx::Frame(r))) => {
                        writer.write(r.timestamp_ns, &iface, &r.frame)?;
                        dirty = true;
                    }
                    Ok(Some(crate::bus::Rx::Event(_))) => {}
                    Ok(None) => {
                        if dirty {
                            writer.flush()?;
                            dirty = false;
                        }
                        if stop2.load(Ordering::Acquire) {
                            break;
                        }
                        std::thread::sleep(idle_sleep);
                    }
                    Err(e) => return Err(io::Error::other(e)),
                }
            }
            writer.flush()?;
            Ok(writer.frames())
        });
        CaptureThread {
            stop,
            handle: Some(handle),
        }
    }

    /// Drain what is queued, stop, flush, and return the number of frames written.
    pub fn stop(mut self) -> io::Result<u64> {
        self.stop.store(true, std::sync::atomic::Ordering::Release);
        match self.handle.take().map(|h| h.join()) {
            Some(Ok(r)) => r,
            Some(Err(_)) => Err(io::Error::other("capture thread panicked")),
            None => Ok(0),
        }
    }
}

impl Drop for CaptureThread {
    fn drop(&mut self) {
        self.stop.store(true, std::sync::atomic::Ordering::Release);
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const SAMPLE: &str = "(1700000000.123456) vcan0 123#DEADBEEF\n\
                          (1700000000.200000) vcan0 029#R8\n\
                          \n\
                          (1700000001.000001) can0 1A5C0006#0102030405060708\n\
                          (1700000001.5) can0 7FF#R\n\
                          (1700000002.000000) can0 00E#\n";

    #[test]
    fn reads_the_canonical_forms() {
        let recs: Vec<Record> = CandumpReader::new(SAMPLE.as_bytes())
            .collect::<Result<_, _>>()
            .unwrap();
        assert_eq!(recs.len(), 5);
        assert_eq!(recs[0].timestamp_ns, 1_700_000_000_123_456_000);
        assert_eq!(recs[0].iface, "vcan0");
        assert_eq!(
            recs[0].frame,
            Frame::new(CanId::Standard(0x123), &[0xDE, 0xAD, 0xBE, 0xEF]).unwrap()
        );
        assert_eq!(
            recs[1].frame,
            Frame::remote(CanId::Standard(0x029), 8).unwrap()
        );
        assert_eq!(recs[2].frame.id(), CanId::Extended(0x1A5C_0006));
        assert_eq!(recs[3].timestamp_ns, 1_700_000_001_500_000_000);
        assert_eq!(
            recs[3].frame,
            Frame::remote(CanId::Standard(0x7FF), 0).unwrap()
        );
        assert_eq!(recs[4].frame.data(), &[] as &[u8]);
    }

    #[test]
    fn writer_output_reads_back_identically() {
        let frames = [
            Frame::new(CanId::Standard(0x00E), &[0, 0, 0, 0x3F]).unwrap(),
            Frame::remote(CanId::Standard(0x029), 8).unwrap(),
            Frame::remote(CanId::Standard(0x001), 0).unwrap(),
            Frame::new(CanId::Extended(0x1A5C_0001), &[1, 2, 3, 4, 5, 6, 7, 8]).unwrap(),
            Frame::new(CanId::Standard(0x002), &[]).unwrap(),
        ];
        let mut w = CaptureWriter::new(Vec::new());
        for (i, f) in frames.iter().enumerate() {
            w.write(1_700_000_000_000_000_000 + i as u64 * 1_000, "vcan0", f)
                .unwrap();
        }
        assert_eq!(w.frames(), 5);
        let bytes = w.into_inner().unwrap();
        let text = String::from_utf8(bytes).unwrap();
        assert!(
            text.starts_with("(1700000000.000000) vcan0 00E#0000003F\n"),
            "{text}"
        );
        assert!(text.contains(" 029#R8\n") && text.contains(" 001#R\n"));
        assert!(text.contains(" 1A5C0001#0102030405060708\n"));
        let back: Vec<Record> = CandumpReader::new(text.as_bytes())
            .collect::<Result<_, _>>()
            .unwrap();
        for (i, (r, f)) in back.iter().zip(frames.iter()).enumerate() {
            assert_eq!(&r.frame, f);
            assert_eq!(r.timestamp_ns, 1_700_000_000_000_000_000 + i as u64 * 1_000);
        }
        assert_eq!(
            format_line(1_500_000_000, "can0", &frames[0]),
            "(1.500000) can0 00E#0000003F"
        );
    }

    #[test]
    fn errors_name_the_line_and_the_problem() {
        let bad = "(1.000000) can0 123#00\n(2.0) can0 12#00\n";
        let mut r = CandumpReader::new(bad.as_bytes());
        assert!(r.next_record().unwrap().is_some());
        match r.next_record() {
            Err(CandumpError::Parse { line: 2, kind }) => {
                assert_eq!(kind, ParseErrorKind::BadId("12".into()))
            }
            other => panic!("{other:?}"),
        }
        let cases: [(&str, ParseErrorKind); 9] = [
            ("can0 123#00", ParseErrorKind::BadTimestamp),
            ("(1.0)", ParseErrorKind::MissingInterface),
            ("(1.0) can0", ParseErrorKind::MissingFrame),
            ("(1.0) can0 123#0", ParseErrorKind::BadData("0".into())),
            ("(1.0) can0 123##1AB", ParseErrorKind::CanFd),
            ("(1.0) can0 800#00", ParseErrorKind::IdOutOfRange(0x800)),
            (
                "(1.0) can0 20000004#0000000000000000",
                ParseErrorKind::ErrorFrame(0x2000_0004),
            ),
            (
                "(1.0) can0 123#000000000000000000",
                ParseErrorKind::TooLong(9),
            ),
            ("(1.0) can0 123#00 x", ParseErrorKind::Trailing("x".into())),
        ];
        for (line, want) in cases {
            assert_eq!(parse_line(line).map(|_| ()), Err(want), "{line}");
        }
        let e = CandumpError::Parse {
            line: 7,
            kind: ParseErrorKind::CanFd,
        };
        assert!(e.to_string().contains("line 7"));
    }

    #[test]
    fn capture_thread_writes_what_the_tap_sees() {
        use crate::bus::CanBus;
        use crate::vbus::{VbusConfig, VirtualBus};
        let clock = crate::SimClock::new();
        clock.set_ns(1_700_000_000_000_000_000);
        let bus = VirtualBus::new(VbusConfig::default(), clock.clone());
        let mut a = bus.endpoint("loop");
        let path = std::env::temp_dir().join(format!("vscreen-capture-{}.log", std::process::id()));
        let cap = CaptureThread::spawn(
            bus.tap("capture"),
            CaptureWriter::create(&path).unwrap(),
            "vcan0".into(),
            std::time::Duration::from_millis(1),
        );
        for i in 0..100u16 {
            clock.advance_ns(1_000_000);
            a.try_send(&Frame::new(CanId::Standard(i), &[i as u8]).unwrap())
                .unwrap();
        }
        assert_eq!(cap.stop().unwrap(), 100);
        let recs: Vec<Record> = CandumpReader::open(&path)
            .unwrap()
            .collect::<Result<_, _>>()
            .unwrap();
        std::fs::remove_file(&path).ok();
        assert_eq!(recs.len(), 100);
        assert_eq!(
            recs[99].frame,
            Frame::new(CanId::Standard(99), &[99]).unwrap()
        );
        assert_eq!(recs[0].timestamp_ns, 1_700_000_000_001_000_000);
    }

    #[test]
    fn replay_keeps_relative_timing_in_simulated_time() {
        use crate::bus::{CanBus, Rx};
        use crate::vbus::{VbusConfig, VirtualBus};
        let log = "(100.000000) can0 00E#0000003F\n\
                   (100.000500) can1 009#R8\n\
                   (100.002000) can0 001#0000000008000000\n";
        let clock = crate::SimClock::new();
        clock.set_ns(5_000);
        let bus = VirtualBus::new(VbusConfig::default(), clock.clone());
        let mut player = bus.endpoint("player");
        let mut plant = bus.endpoint("plant");
        let stats = replay(
            CandumpReader::new(log.as_bytes()),
            &mut player,
            &clock,
            Some("can0"),
        )
        .unwrap();
        assert_eq!(
            stats,
            ReplayStats {
                sent: 2,
                skipped_tx_full: 0,
                skipped_iface: 1
            }
        );
        let mut ts = vec![];
        while let Some(Rx::Frame(r)) = plant.try_recv().unwrap() {
            ts.push(r.timestamp_ns);
        }
        assert_eq!(ts, vec![5_000, 5_000 + 2_000_000]);
        let bad = "(1.0) can0 00E#00\n(x) can0 00E#00\n";
        match replay(
            CandumpReader::new(bad.as_bytes()),
            &mut player,
            &clock,
            None,
        ) {
            Err(ReplayError::Log(CandumpError::Parse { line: 2, .. })) => {}
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn accepts_cansend_dots_and_raw_dlc_suffix() {
        assert_eq!(
            parse_frame("123#de.ad.be.ef").unwrap(),
            Frame::new(CanId::Standard(0x123), &[0xDE, 0xAD, 0xBE, 0xEF]).unwrap()
        );
        assert_eq!(parse_frame("123#0011223344556677_9").unwrap().dlc(), 8);
        assert_eq!(
            parse_frame("123#R8_A").unwrap(),
            Frame::remote(CanId::Standard(0x123), 8).unwrap()
        );
        assert!(parse_frame("123#R9").is_err());
    }
}
