//! The recording of a run: the MCAP format (topics, records, derived JSON schemas), the
//! recorder process that writes it, the one reader, `hil inspect`'s summary and
//! `hil replay`.
//!
//! - [`format`]: topic names, record types, channel schemas; the one definition every tool
//!   and test imports.
//! - [`writer`]: an MCAP file being written.
//! - [`recorder`]: the recorder process (`hil record`): zero-copy subscriber, sequence checks,
//!   counts of what was lost.
//! - [`reader`]: reads a recording, message by message or whole.
//! - [`inspect`]: the summary of a recording.
//! - [`replay`]: re-runs the lockstep plant on the recorded commands through
//!   `plant_server::cycle` and compares bit for bit.
#![deny(missing_docs)]

pub mod format;
pub mod inspect;
pub mod reader;
pub mod recorder;
pub mod replay;
pub mod writer;
