//! Reading a recording written by the recorder: one reader for `hil inspect`, `hil replay`
//! and `hil plot`, streaming every message in file order.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{bail, Context};
use mcap::records::Record;
use mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};
use mcap::McapError;

use crate::format::{
    parse, CommandRecord, EventRecord, LatencyRecord, SampleRecord, TelemetryRecord,
    RECORDING_METADATA, SCENARIO_ATTACHMENT, TOPIC_COMMAND, TOPIC_EVENTS, TOPIC_LATENCY,
    TOPIC_SAMPLE, TOPIC_TELEMETRY,
};

/// Everything in a recording, each topic in file order.
#[derive(Debug, Default)]
pub struct Recording {
    /// `/sample` records.
    pub samples: Vec<SampleRecord>,
    /// `/command` records.
    pub commands: Vec<CommandRecord>,
    /// `/telemetry` records.
    pub telemetry: Vec<TelemetryRecord>,
    /// `/latency` records.
    pub latency: Vec<LatencyRecord>,
    /// `/events` records.
    pub events: Vec<EventRecord>,
    /// Messages per topic.
    pub message_counts: BTreeMap<String, u64>,
    /// Earliest log time [ns].
    pub first_log_time_ns: Option<u64>,
    /// Latest log time [ns].
    pub last_log_time_ns: Option<u64>,
    /// The resolved scenario (attachment `scenario.toml`), if stored.
    pub scenario: Option<String>,
    /// The recorder's counts (metadata record `recording`).
    pub metadata: BTreeMap<String, String>,
    /// Whether the file is whole, or how much of it was recovered.
    pub integrity: Integrity,
}

/// What a recording holds besides its messages.
#[derive(Debug, Default)]
pub struct RecordingExtras {
    /// The resolved scenario (attachment `scenario.toml`), if stored.
    pub scenario: Option<String>,
    /// The recorder's counts (metadata record `recording`).
    pub metadata: BTreeMap<String, String>,
    /// Whether the file is whole, or how much of a cut-off one was recovered.
    pub integrity: Integrity,
}

/// How much of a recording could be read.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct Integrity {
    /// The file ends with its summary, index and footer, and every CRC matched.
    pub complete: bool,
    /// Size of the file [bytes].
    pub file_bytes: u64,
    /// Chunks read (each checked against its CRC before any of its messages was used).
    pub chunks: u64,
    /// Messages recovered.
    pub messages: u64,
    /// For a cut-off file (kill -9, power loss, a full disk): where reading stopped and why.
    /// Everything up to the last complete chunk was recovered.
    pub cut_off: Option<String>,
}

/// Largest recording read [bytes] (it is read into memory; a longer run is split or
/// recorded with decimation).
pub const MAX_RECORDING_BYTES: u64 = 64 << 30;
/// Largest single record (a chunk) [bytes]: the writer's chunks are far smaller.
const MAX_RECORD_BYTES: usize = 256 << 20;

/// Reads an MCAP file written by the recorder: calls `on_message(topic, log_time_ns, data)`
/// for every message in file order, then returns the stored scenario, the metadata and the
/// file's integrity. The one reader of `hil inspect`, `hil replay` and `hil plot`.
///
/// Every CRC the format has is checked: each chunk before any of its messages is used, the
/// data section, and the summary section (the index). A mismatch is an error naming the
/// damage. A file that ends early (the recorder was killed) is read up to its last complete
/// chunk; [`Integrity::cut_off`] says so.
pub fn read_recording(
    path: &Path,
    mut on_message: impl FnMut(&str, u64, &[u8]) -> anyhow::Result<()>,
) -> anyhow::Result<RecordingExtras> {
    let meta =
        std::fs::metadata(path).with_context(|| format!("cannot read {}", path.display()))?;
    if !meta.is_file() {
        bail!("{} is not a regular file", path.display());
    }
    if meta.len() > MAX_RECORDING_BYTES {
        bail!(
            "{} has {} bytes; recordings of at most {MAX_RECORDING_BYTES} bytes are read",
            path.display(),
            meta.len()
        );
    }
    let data = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    let not_mcap = || format!("{} is not a readable MCAP file", path.display());
    if data.len() < mcap::MAGIC.len() || data[..mcap::MAGIC.len()] != mcap::MAGIC[..] {
        bail!("{}: no MCAP magic at the start", not_mcap());
    }
    let mut extras = RecordingExtras::default();
    extras.integrity.file_bytes = data.len() as u64;
    let mut reader = LinearReader::new_with_options(
        LinearReaderOptions::default()
            .with_prevalidate_chunk_crcs(true)
            .with_validate_data_section_crc(true)
            .with_validate_summary_section_crc(true)
            .with_record_length_limit(MAX_RECORD_BYTES),
    );
    let mut topics: BTreeMap<u16, String> = BTreeMap::new();
    let mut pos = 0usize;
    let mut in_chunk_messages = 0u64;
    let mut footer_seen = false;
    while let Some(event) = reader.next_event() {
        let event = match event {
            Ok(event) => event,
            Err(McapError::UnexpectedEof | McapError::UnexpectedEoc) => {
                extras.integrity.cut_off = Some(format!(
                    "the file ends in the middle of a record after {pos} bytes \
                     (recorder killed or disk full): read up to the last complete chunk"
                ));
                break;
            }
            Err(e) => {
                return Err(anyhow::Error::new(e).context(format!(
                    "{} is damaged (a CRC or a record does not match)",
                    path.display()
                )))
            }
        };
        match event {
            LinearReadEvent::ReadRequest(n) => {
                let n = n.min(data.len() - pos);
                reader.insert(n).copy_from_slice(&data[pos..pos + n]);
                reader.notify_read(n);
                pos += n;
            }
            LinearReadEvent::Record { data: body, opcode } => {
                let record = mcap::parse_record(opcode, body).with_context(not_mcap)?;
                match record {
                    Record::Channel(channel) => {
                        topics.insert(channel.id, channel.topic);
                    }
                    Record::Message { header, data } => {
                        let topic = topics.get(&header.channel_id).with_context(|| {
                            format!(
                                "{}: message on unknown channel {}",
                                not_mcap(),
                                header.channel_id
                            )
                        })?;
                        on_message(topic, header.log_time, &data)
                            .with_context(|| path.display().to_string())?;
                        extras.integrity.messages += 1;
                        in_chunk_messages += 1;
                    }
                    Record::ChunkIndex(_) | Record::MessageIndex(_) => {}
                    Record::Attachment { header, data, .. }
                        if header.name == SCENARIO_ATTACHMENT =>
                    {
                        extras.scenario =
                            Some(String::from_utf8(data.into_owned()).with_context(|| {
                                format!("{}: the scenario attachment is not UTF-8", path.display())
                            })?);
                    }
                    Record::Metadata(metadata) if metadata.name == RECORDING_METADATA => {
                        extras.metadata = metadata.metadata;
                    }
                    Record::Footer(_) => footer_seen = true,
                    _ => {}
                }
                if opcode == mcap::records::op::MESSAGE_INDEX && in_chunk_messages > 0 {
                    // The message indexes follow the chunk they index.
                    extras.integrity.chunks += 1;
                    in_chunk_messages = 0;
                }
            }
        }
    }
    if in_chunk_messages > 0 {
        extras.integrity.chunks += 1;
    }
    extras.integrity.complete = footer_seen && extras.integrity.cut_off.is_none();
    if !footer_seen && extras.integrity.cut_off.is_none() {
        extras.integrity.cut_off = Some(format!(
            "the file ends after {pos} bytes without its summary and footer"
        ));
    }
    Ok(extras)
}

/// Reads a whole recording into memory.
pub fn load(path: &Path) -> anyhow::Result<Recording> {
    let mut rec = Recording::default();
    let extras = read_recording(path, |topic, log_time, data| {
        *rec.message_counts.entry(topic.to_string()).or_insert(0) += 1;
        rec.first_log_time_ns = Some(rec.first_log_time_ns.map_or(log_time, |t| t.min(log_time)));
        rec.last_log_time_ns = Some(rec.last_log_time_ns.map_or(log_time, |t| t.max(log_time)));
        match topic {
            TOPIC_SAMPLE => rec.samples.push(parse(topic, data)?),
            TOPIC_COMMAND => rec.commands.push(parse(topic, data)?),
            TOPIC_TELEMETRY => rec.telemetry.push(parse(topic, data)?),
            TOPIC_LATENCY => rec.latency.push(parse(topic, data)?),
            TOPIC_EVENTS => rec.events.push(parse(topic, data)?),
            _ => {}
        }
        Ok(())
    })?;
    rec.scenario = extras.scenario;
    rec.metadata = extras.metadata;
    rec.integrity = extras.integrity;
    Ok(rec)
}
