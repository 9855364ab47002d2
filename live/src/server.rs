//! The Foxglove side: a WebSocket server with one channel per recording topic, each with the
//! recording's JSON schema, and the frames of [`crate::frame`] logged on them.

use std::sync::Arc;

use foxglove::{ChannelBuilder, Context, PartialMetadata, RawChannel, Schema, WebSocketServer};
use recording::format::{self, CommandRecord, LatencyRecord, SampleRecord, TelemetryRecord};
use serde::Serialize;

use crate::frame::Frame;

/// Why the live view cannot serve.
#[derive(Debug, thiserror::Error)]
pub enum LiveError {
    /// The address is not HOST:PORT.
    #[error(transparent)]
    Address(#[from] launch::remote::LiveAddrError),
    /// The Foxglove SDK failed (the port is taken, ...).
    #[error("cannot serve the live view on {addr}: {message}")]
    Server {
        /// Address.
        addr: String,
        /// The SDK's error.
        message: String,
    },
}

/// The server and its channels.
pub struct LiveServer {
    handle: Option<foxglove::WebSocketServerHandle>,
    /// Channels in the order of `recording::format::TOPICS`.
    channels: Vec<Arc<RawChannel>>,
    /// Messages logged (to subscribed clients).
    pub n_logged: u64,
    /// The cycle period in simulated time, from the first sample after cycle 0 (a frame
    /// may hold commands whose sample came in an earlier frame).
    period_ns: Option<u64>,
    /// The SDK's context: the server and the channels hold only weak references to it.
    _context: Arc<Context>,
}

impl LiveServer {
    /// Starts the server on `addr` (`HOST:PORT`, port 0 for any free one).
    pub fn start(addr: &str) -> Result<Self, LiveError> {
        let (host, port) = launch::remote::split_live_addr(addr)?;
        let context = Context::new();
        let channels = format::channels()
            .into_iter()
            .map(|channel| {
                ChannelBuilder::new(channel.topic)
                    .message_encoding("json")
                    .schema(Schema::new(
                        channel.schema_name,
                        "jsonschema",
                        channel.schema,
                    ))
                    .context(&context)
                    .build_raw()
                    .map_err(|e| LiveError::Server {
                        addr: addr.to_string(),
                        message: format!("channel {}: {e}", channel.topic),
                    })
            })
            .collect::<Result<Vec<_>, _>>()?;
        let handle = WebSocketServer::new()
            .name("gantry-hil")
            .bind(host, port)
            .context(&context)
            .start_blocking()
            .map_err(|e| LiveError::Server {
                addr: addr.to_string(),
                message: e.to_string(),
            })?;
        Ok(Self {
            handle: Some(handle),
            channels,
            n_logged: 0,
            period_ns: None,
            _context: context,
        })
    }

    /// The port it serves on.
    pub fn port(&self) -> u16 {
        self.handle.as_ref().map_or(0, |h| h.port())
    }

    fn channel(&self, topic: &str) -> &Arc<RawChannel> {
        let idx = format::TOPICS
            .iter()
            .position(|t| *t == topic)
            .expect("every topic has a channel");
        &self.channels[idx]
    }

    fn log(&mut self, topic: &str, log_time_ns: u64, record: &impl Serialize) {
        let channel = Arc::clone(self.channel(topic));
        // Nobody subscribed: nothing to serialize.
        if !channel.has_sinks() {
            return;
        }
        let json = serde_json::to_vec(record).expect("records serialize");
        channel.log_with_meta(
            &json,
            PartialMetadata {
                log_time: Some(log_time_ns),
            },
        );
        self.n_logged += 1;
    }

    /// Logs a frame on the channels, with the recording's log times (simulated time).
    pub fn send(&mut self, frame: &Frame) {
        if let Some(sample) = &frame.sample {
            self.log(
                format::TOPIC_SAMPLE,
                sample.sim_time_ns,
                &SampleRecord::new(sample),
            );
        }
        if let Some(sample) = frame.sample.filter(|s| s.seq > 0) {
            self.period_ns
                .get_or_insert(sample.sim_time_ns / sample.seq);
        }
        for command in &frame.commands {
            // As the recorder: a command is logged at its sample's time.
            self.log(
                format::TOPIC_COMMAND,
                command.sample_seq * self.period_ns.unwrap_or(0),
                &CommandRecord::new(command),
            );
        }
        if let Some(telemetry) = &frame.telemetry {
            self.log(
                format::TOPIC_TELEMETRY,
                telemetry.sim_time_ns,
                &TelemetryRecord::new(telemetry),
            );
            self.log(
                format::TOPIC_LATENCY,
                telemetry.sim_time_ns,
                &LatencyRecord::new(telemetry),
            );
        }
        for (log_time_ns, event) in &frame.events {
            self.log(format::TOPIC_EVENTS, *log_time_ns, event);
        }
    }

    /// Connected clients.
    pub fn client_count(&self) -> usize {
        self.handle.as_ref().map_or(0, |h| h.client_count())
    }
}

impl Drop for LiveServer {
    fn drop(&mut self) {
        if let Some(handle) = self.handle.take() {
            handle.stop().wait_blocking();
        }
    }
}
