//! Frame logs in candump's log format, `(1700000000.123456) vcan0 123#DEADBEEF`.
//!
//! Lines written here replay with can-utils (`canplayer -I file.log`), and logs written
//! by `candump -l` parse here. Only CAN 2.0A data frames are represented; a log line with
//! an extended id, a remote request or a CAN FD frame is reported as unsupported (never
//! a panic). Timestamps have microsecond resolution, as in candump.
//!
//! ```
//! use can_bridge::frame::CanFrame;
//! use can_bridge::log::{parse_line, write_line};
//! let frame = CanFrame::new(0x123, &[0xDE, 0xAD, 0xBE, 0xEF]).unwrap();
//! let mut line = Vec::new();
//! write_line(&mut line, 1_700_000_000_123_456_000, "vcan0", &frame).unwrap();
//! assert_eq!(line, b"(1700000000.123456) vcan0 123#DEADBEEF\n");
//! let record = parse_line("(1700000000.123456) vcan0 123#DEADBEEF").unwrap();
//! assert_eq!((record.timestamp_ns, record.iface, record.frame), (1_700_000_000_123_456_000, "vcan0", frame));
//! ```

use std::io;

use crate::frame::{CanFrame, MAX_DATA_LEN};

/// Writes one log line (with newline). `timestamp_ns` is truncated to microseconds.
/// Does not allocate: formats straight into `out`.
pub fn write_line(
    out: &mut impl io::Write,
    timestamp_ns: u64,
    iface: &str,
    frame: &CanFrame,
) -> io::Result<()> {
    let secs = timestamp_ns / 1_000_000_000;
    let micros = (timestamp_ns % 1_000_000_000) / 1_000;
    writeln!(out, "({secs:010}.{micros:06}) {iface} {frame}")
}

/// One parsed log line.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LogRecord<'a> {
    /// Timestamp \[ns\].
    pub timestamp_ns: u64,
    /// Interface name as logged.
    pub iface: &'a str,
    /// The frame.
    pub frame: CanFrame,
}

/// Why a log line does not parse.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum LogParseError {
    /// The line does not start with `(seconds.fraction)`.
    #[error("expected a timestamp like (1700000000.123456)")]
    BadTimestamp,
    /// No interface name after the timestamp.
    #[error("expected an interface name after the timestamp")]
    MissingInterface,
    /// No `ID#DATA` after the interface.
    #[error("expected a frame like 123#DEADBEEF after the interface")]
    MissingFrame,
    /// The identifier is not hexadecimal or has the wrong number of digits.
    #[error("frame identifier is not 3 hex digits (CAN 2.0A)")]
    BadId,
    /// An extended (29-bit) identifier.
    #[error("extended (29-bit) frames are not supported")]
    ExtendedId,
    /// A remote transmission request (`123#R`).
    #[error("remote frames are not supported")]
    Remote,
    /// A CAN FD frame (`123##0...`).
    #[error("CAN FD frames are not supported")]
    CanFd,
    /// Data is not an even number of hex digits.
    #[error("frame data is not pairs of hex digits")]
    BadData,
    /// More than 8 data bytes.
    #[error("frame data has more than 8 bytes")]
    TooLong,
}

fn hex_digit(byte: u8) -> Option<u8> {
    match byte {
        b'0'..=b'9' => Some(byte - b'0'),
        b'a'..=b'f' => Some(byte - b'a' + 10),
        b'A'..=b'F' => Some(byte - b'A' + 10),
        _ => None,
    }
}

fn parse_timestamp(text: &str) -> Option<u64> {
    let inner = text.strip_prefix('(')?.strip_suffix(')')?;
    let (secs, fraction) = inner.split_once('.')?;
    if secs.is_empty()
        || fraction.is_empty()
        || fraction.len() > 9
        || !secs.bytes().all(|b| b.is_ascii_digit())
        || !fraction.bytes().all(|b| b.is_ascii_digit())
    {
        return None;
    }
    let secs: u64 = secs.parse().ok()?;
    let mut fraction_ns: u64 = fraction.parse().ok()?;
    for _ in fraction.len()..9 {
        fraction_ns *= 10;
    }
    secs.checked_mul(1_000_000_000)?.checked_add(fraction_ns)
}

/// Parses one log line (without its newline). Text after the frame (e.g. candump's
/// direction flag) is ignored.
pub fn parse_line(line: &str) -> Result<LogRecord<'_>, LogParseError> {
    let mut fields = line.split_ascii_whitespace();
    let timestamp_ns = fields
        .next()
        .and_then(parse_timestamp)
        .ok_or(LogParseError::BadTimestamp)?;
    let iface = fields.next().ok_or(LogParseError::MissingInterface)?;
    let frame_text = fields.next().ok_or(LogParseError::MissingFrame)?;
    let (id_text, data_text) = frame_text
        .split_once('#')
        .ok_or(LogParseError::MissingFrame)?;
    if id_text.len() == 8 {
        return Err(LogParseError::ExtendedId);
    }
    if id_text.len() != 3 {
        return Err(LogParseError::BadId);
    }
    let mut id: u16 = 0;
    for byte in id_text.bytes() {
        id = id << 4 | u16::from(hex_digit(byte).ok_or(LogParseError::BadId)?);
    }
    if data_text.starts_with('#') {
        return Err(LogParseError::CanFd);
    }
    if data_text.starts_with(['R', 'r']) {
        return Err(LogParseError::Remote);
    }
    // A classic frame with a DLC above 8 is logged as `data_X`; the payload is 8 bytes.
    let data_text = data_text.split_once('_').map_or(data_text, |(d, _)| d);
    let digits = data_text.as_bytes();
    if digits.len() % 2 != 0 {
        return Err(LogParseError::BadData);
    }
    if digits.len() / 2 > MAX_DATA_LEN {
        return Err(LogParseError::TooLong);
    }
    let mut data = [0u8; MAX_DATA_LEN];
    for (slot, pair) in data.iter_mut().zip(digits.chunks_exact(2)) {
        let high = hex_digit(pair[0]).ok_or(LogParseError::BadData)?;
        let low = hex_digit(pair[1]).ok_or(LogParseError::BadData)?;
        *slot = high << 4 | low;
    }
    let frame = CanFrame::new(id, &data[..digits.len() / 2]).map_err(|_| LogParseError::BadId)?;
    Ok(LogRecord {
        timestamp_ns,
        iface,
        frame,
    })
}

/// A log read line by line; errors name the line.
#[derive(Debug)]
pub struct LogReader<R> {
    input: R,
    line: String,
    line_number: usize,
}

/// Why reading a log failed.
#[derive(Debug, thiserror::Error)]
pub enum LogReadError {
    /// The input could not be read.
    #[error("reading frame log failed at line {line_number}: {source}")]
    Io {
        /// Line being read (1-based).
        line_number: usize,
        /// Cause.
        source: io::Error,
    },
    /// A line does not parse.
    #[error("frame log line {line_number}: {source}")]
    Parse {
        /// Line (1-based).
        line_number: usize,
        /// Cause.
        source: LogParseError,
    },
}

/// An owned log record, as returned by [`LogReader`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct OwnedLogRecord {
    /// Timestamp \[ns\].
    pub timestamp_ns: u64,
    /// Interface name.
    pub iface: String,
    /// The frame.
    pub frame: CanFrame,
}

impl<R: io::BufRead> LogReader<R> {
    /// Reads records from `input`.
    pub fn new(input: R) -> Self {
        Self {
            input,
            line: String::new(),
            line_number: 0,
        }
    }
}

impl<R: io::BufRead> Iterator for LogReader<R> {
    type Item = Result<OwnedLogRecord, LogReadError>;

    /// The next record; blank lines are skipped.
    fn next(&mut self) -> Option<Self::Item> {
        loop {
            self.line.clear();
            self.line_number += 1;
            let line_number = self.line_number;
            match self.input.read_line(&mut self.line) {
                Ok(0) => return None,
                Ok(_) => {}
                Err(source) => {
                    return Some(Err(LogReadError::Io {
                        line_number,
                        source,
                    }))
                }
            }
            let text = self.line.trim();
            if text.is_empty() {
                continue;
            }
            return Some(
                parse_line(text)
                    .map(|r| OwnedLogRecord {
                        timestamp_ns: r.timestamp_ns,
                        iface: r.iface.to_owned(),
                        frame: r.frame,
                    })
                    .map_err(|source| LogReadError::Parse {
                        line_number,
                        source,
                    }),
            );
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn candump_lines_of_other_kinds_are_rejected_by_name() {
        let cases = [
            ("(1.000001) can0 12345678#00", LogParseError::ExtendedId),
            ("(1.000001) can0 123#R", LogParseError::Remote),
            ("(1.000001) can0 123##0112233", LogParseError::CanFd),
            ("(1.000001) can0 123#ABC", LogParseError::BadData),
            (
                "(1.000001) can0 123#001122334455667788",
                LogParseError::TooLong,
            ),
            ("1.000001 can0 123#00", LogParseError::BadTimestamp),
            ("(1.000001)", LogParseError::MissingInterface),
            ("(1.000001) can0", LogParseError::MissingFrame),
            ("(1.000001) can0 1G3#00", LogParseError::BadId),
        ];
        for (line, expected) in cases {
            assert_eq!(parse_line(line), Err(expected), "{line}");
        }
        // Direction flag and len8_dlc suffix of newer candump versions are accepted.
        let record = parse_line("(0000000001.500000) can0 205#0102030405060708_9 R").unwrap();
        assert_eq!(record.timestamp_ns, 1_500_000_000);
        assert_eq!(record.frame.dlc(), 8);
    }

    #[test]
    fn reader_names_the_bad_line() {
        let text = "(1.000000) vcan0 080#\n\n(2.000000) vcan0 zzz#00\n";
        let mut reader = LogReader::new(text.as_bytes());
        let first = reader.next().unwrap().unwrap();
        assert_eq!(first.frame, CanFrame::new(0x080, &[]).unwrap());
        let err = reader.next().unwrap().unwrap_err();
        assert!(err.to_string().contains("line 3"), "{err}");
        assert!(reader.next().is_none());
    }
}
