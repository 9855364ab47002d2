//! Reading a recording written by the recorder: one reader for `hil inspect`, `hil replay`
//! and `hil plot`, streaming every message in file order.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::Context;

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
}

/// What a recording holds besides its messages.
#[derive(Debug, Default)]
pub struct RecordingExtras {
    /// The resolved scenario (attachment `scenario.toml`), if stored.
    pub scenario: Option<String>,
    /// The recorder's counts (metadata record `recording`).
    pub metadata: BTreeMap<String, String>,
}

/// Reads an MCAP file written by `hil record`: calls `on_message(topic, log_time_ns, data)`
/// for every message in file order, then returns the stored scenario and metadata. The one
/// reader of `hil inspect`, `hil replay` and `hil plot`.
pub fn read_recording(
    path: &Path,
    mut on_message: impl FnMut(&str, u64, &[u8]) -> anyhow::Result<()>,
) -> anyhow::Result<RecordingExtras> {
    let data = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    let what = || format!("{} is not a readable MCAP file", path.display());
    let mut extras = RecordingExtras::default();
    for message in mcap::MessageStream::new(&data).with_context(what)? {
        let message = message.with_context(what)?;
        on_message(&message.channel.topic, message.log_time, &message.data)
            .with_context(|| path.display().to_string())?;
    }
    if let Some(summary) = mcap::Summary::read(&data).with_context(what)? {
        for index in &summary.attachment_indexes {
            if index.name == SCENARIO_ATTACHMENT {
                let attachment = mcap::read::attachment(&data, index).with_context(what)?;
                extras.scenario = Some(
                    String::from_utf8(attachment.data.into_owned()).with_context(|| {
                        format!("{}: the scenario attachment is not UTF-8", path.display())
                    })?,
                );
            }
        }
        for index in &summary.metadata_indexes {
            if index.name == RECORDING_METADATA {
                extras.metadata = mcap::read::metadata(&data, index)
                    .with_context(what)?
                    .metadata;
            }
        }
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
    Ok(rec)
}
