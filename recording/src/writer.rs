//! Writing a recording: an MCAP file with zstd chunks, one channel per topic of
//! [`crate::format`], the scenario as an attachment and the recorder's counts as metadata.

use std::collections::BTreeMap;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use anyhow::Context;
use serde::Serialize;

use crate::format::{channels, RECORDING_METADATA, SCENARIO_ATTACHMENT};

/// An MCAP file being written.
pub struct Writer {
    writer: mcap::Writer<BufWriter<std::fs::File>>,
    path: PathBuf,
    channel_ids: BTreeMap<&'static str, u16>,
    sequence: BTreeMap<&'static str, u32>,
    buf: Vec<u8>,
}

impl Writer {
    /// Creates `path` and writes the schemas and channels of every topic.
    pub fn create(path: &Path) -> anyhow::Result<Self> {
        let file = std::fs::File::create(path)
            .with_context(|| format!("cannot create {}", path.display()))?;
        let mut writer = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            // Compress on this thread: the recorder must not take cores from the plant.
            .compression_threads(0)
            .create(BufWriter::new(file))
            .with_context(|| format!("cannot start MCAP file {}", path.display()))?;
        let mut channel_ids = BTreeMap::new();
        for channel in channels() {
            let schema_id =
                writer.add_schema(channel.schema_name, "jsonschema", &channel.schema)?;
            let channel_id =
                writer.add_channel(schema_id, channel.topic, "json", &BTreeMap::new())?;
            channel_ids.insert(channel.topic, channel_id);
        }
        Ok(Self {
            writer,
            path: path.to_path_buf(),
            channel_ids,
            sequence: BTreeMap::new(),
            buf: Vec::with_capacity(1024),
        })
    }

    /// Stores the resolved scenario (TOML) as the attachment `scenario.toml`.
    pub fn attach_scenario(&mut self, scenario_toml: &str) -> anyhow::Result<()> {
        self.writer.attach(&mcap::Attachment {
            log_time: 0,
            create_time: 0,
            name: SCENARIO_ATTACHMENT.to_string(),
            media_type: "application/toml".to_string(),
            data: std::borrow::Cow::Borrowed(scenario_toml.as_bytes()),
        })?;
        Ok(())
    }

    /// Writes one message on `topic` (one of [`crate::format::TOPICS`]).
    pub fn write<T: Serialize>(
        &mut self,
        topic: &'static str,
        log_time_ns: u64,
        publish_time_ns: u64,
        message: &T,
    ) -> anyhow::Result<()> {
        self.buf.clear();
        serde_json::to_writer(&mut self.buf, message)?;
        let sequence = self.sequence.entry(topic).or_insert(0);
        *sequence = sequence.wrapping_add(1);
        let header = mcap::records::MessageHeader {
            channel_id: self.channel_ids[topic],
            sequence: *sequence,
            log_time: log_time_ns,
            publish_time: publish_time_ns,
        };
        self.writer.write_to_known_channel(&header, &self.buf)?;
        Ok(())
    }

    /// Writes the metadata record `recording`, then the summary and index, and flushes.
    pub fn finish(mut self, metadata: BTreeMap<String, String>) -> anyhow::Result<()> {
        self.writer.write_metadata(&mcap::records::Metadata {
            name: RECORDING_METADATA.to_string(),
            metadata,
        })?;
        self.writer
            .finish()
            .with_context(|| format!("cannot finish {}", self.path.display()))?;
        let mut inner = self.writer.into_inner();
        inner
            .flush()
            .with_context(|| format!("cannot write {}", self.path.display()))?;
        Ok(())
    }
}
