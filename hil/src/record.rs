//! `hil record`: a subscriber process that writes every Sample, Command and Telemetry of a
//! plant instance to an MCAP file Foxglove can open, and checks that nothing was lost.
//!
//! The recorder is one more zero-copy subscriber: it opens the instance's services with the
//! deep recorder buffers (`HilServices::recorder_subscribers`) and has no event listener, so
//! it polls with short sleeps. The plant never waits for it; if it falls more than a buffer
//! behind, the plant counts an undelivered message and the recorder sees a sequence gap.
//!
//! Channels (message encoding `json`, schema encoding `jsonschema`, SI units in the names):
//! `/sample`, `/command`, `/telemetry`, `/latency` (per cycle, from the Telemetry timestamps)
//! and `/events` (deadline misses, faults, saturation, rejected commands, sequence gaps, end
//! of run). **Log time is the simulated time** (`sim_time_ns` of the cycle; for a command the
//! simulated time of the sample it answers), so two lockstep recordings line up exactly;
//! **publish time is CLOCK_MONOTONIC** when the message was published (sample publish,
//! command send). The resolved scenario is stored as the attachment `scenario.toml`, the
//! per-topic counts as the metadata record `recording`.

use std::collections::{BTreeMap, BTreeSet};
use std::io::{BufWriter, Write};
use std::path::PathBuf;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Context;
use runtime::iceoryx2::prelude::ipc;
use runtime::ipc::HilServices;
use runtime::scenario::Scenario;
use runtime::wire::{self, Command, Sample, Telemetry};
use serde::{Deserialize, Serialize};

/// `hil record` arguments.
#[derive(Debug, Clone, clap::Args)]
pub struct RecordArgs {
    /// Plant instance to record.
    #[arg(long)]
    pub instance: String,
    /// Output file (MCAP).
    #[arg(long)]
    pub out: PathBuf,
    /// Resolved scenario of the run, stored in the file (needed by `hil replay`).
    #[arg(long)]
    pub scenario: Option<PathBuf>,
}

/// Topic of the Samples.
pub const TOPIC_SAMPLE: &str = "/sample";
/// Topic of the Commands.
pub const TOPIC_COMMAND: &str = "/command";
/// Topic of the Telemetry.
pub const TOPIC_TELEMETRY: &str = "/telemetry";
/// Topic of the per-cycle latencies.
pub const TOPIC_LATENCY: &str = "/latency";
/// Topic of the events.
pub const TOPIC_EVENTS: &str = "/events";
/// Name of the attachment holding the resolved scenario.
pub const SCENARIO_ATTACHMENT: &str = "scenario.toml";
/// Name of the metadata record with the recorder's counts.
pub const RECORDING_METADATA: &str = "recording";

/// Sleep between polls when all buffers are empty: short against the 8192-message buffers
/// (0.8 s at 10 kHz), long enough not to take a core from the plant.
const POLL_SLEEP: Duration = Duration::from_micros(200);
/// After the end-of-run sample, the recorder keeps draining until no message came for this
/// long (late commands of a realtime run).
const QUIET_AFTER_END: Duration = Duration::from_millis(50);
/// Messages taken from one topic per polling round.
const MAX_PER_ROUND: usize = 1024;
/// Messages the writer may be behind (about 350 MB); beyond it the recorder stops draining,
/// the shared-memory buffers fill, and what the plant cannot deliver is counted as lost.
const MAX_BACKLOG: usize = 1 << 20;

/// Serializes non-finite numbers as `null` and reads `null` back as NaN: JSON has no NaN, and
/// the references of axes a controller does not track are NaN.
mod finite_or_null {
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(values: &[f64], serializer: S) -> Result<S::Ok, S::Error> {
        serializer.collect_seq(values.iter().map(|v| v.is_finite().then_some(*v)))
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(deserializer: D) -> Result<Vec<f64>, D::Error> {
        let values = Vec::<Option<f64>>::deserialize(deserializer)?;
        Ok(values.into_iter().map(|v| v.unwrap_or(f64::NAN)).collect())
    }
}

/// A Sample as recorded on `/sample`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SampleRecord {
    /// Cycle sequence number.
    pub seq: u64,
    /// Simulated time [ns].
    pub sim_time_ns: u64,
    /// CLOCK_MONOTONIC at publish [ns].
    pub publish_ns: u64,
    /// Encoder counts, one per encoder channel.
    pub encoder_counts: Vec<i64>,
    /// Measured d-axis currents per drive [A].
    #[serde(with = "finite_or_null")]
    pub current_d_a: Vec<f64>,
    /// Measured q-axis currents per drive [A].
    #[serde(with = "finite_or_null")]
    pub current_q_a: Vec<f64>,
    /// Status flags (`SAMPLE_*`).
    pub status: u32,
    /// `SAMPLE_FAULT`.
    pub fault: bool,
    /// `SAMPLE_SATURATED`.
    pub saturated: bool,
    /// `SAMPLE_PREV_DEADLINE_MISSED`.
    pub prev_deadline_missed: bool,
}

impl SampleRecord {
    fn new(s: &Sample) -> Self {
        let n_enc = (s.n_encoders as usize).min(wire::MAX_ENCODERS);
        let n_drives = (s.n_drives as usize).min(wire::MAX_DRIVES);
        Self {
            seq: s.seq,
            sim_time_ns: s.sim_time_ns,
            publish_ns: s.publish_ns,
            encoder_counts: s.encoder_counts[..n_enc].to_vec(),
            current_d_a: s.current_d_a[..n_drives].to_vec(),
            current_q_a: s.current_q_a[..n_drives].to_vec(),
            status: s.status,
            fault: s.status & wire::SAMPLE_FAULT != 0,
            saturated: s.status & wire::SAMPLE_SATURATED != 0,
            prev_deadline_missed: s.status & wire::SAMPLE_PREV_DEADLINE_MISSED != 0,
        }
    }
}

/// A Command as recorded on `/command`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CommandRecord {
    /// Sequence number of the sample answered.
    pub sample_seq: u64,
    /// Sending controller.
    pub controller_id: u32,
    /// Bit i set: the command sets drive i.
    pub drive_mask: u32,
    /// CLOCK_MONOTONIC when the controller received the sample [ns].
    pub rx_ns: u64,
    /// CLOCK_MONOTONIC when the controller sent the command [ns].
    pub tx_ns: u64,
    /// Controller compute time, `tx_ns - rx_ns` [ns].
    pub compute_ns: i64,
    /// d-axis voltages, all drive slots [V].
    #[serde(with = "finite_or_null")]
    pub ud_v: Vec<f64>,
    /// q-axis voltages, all drive slots [V].
    #[serde(with = "finite_or_null")]
    pub uq_v: Vec<f64>,
    /// Reference per encoder channel [m or rad]; null for axes not tracked.
    #[serde(with = "finite_or_null")]
    pub reference_m: Vec<f64>,
}

impl CommandRecord {
    fn new(c: &Command) -> Self {
        Self {
            sample_seq: c.sample_seq,
            controller_id: c.controller_id,
            drive_mask: c.drive_mask,
            rx_ns: c.rx_ns,
            tx_ns: c.tx_ns,
            compute_ns: c.tx_ns as i64 - c.rx_ns as i64,
            ud_v: c.ud_v.to_vec(),
            uq_v: c.uq_v.to_vec(),
            reference_m: c.reference_m.to_vec(),
        }
    }

    /// The wire command again (NaN where the recording has null).
    pub fn to_wire(&self) -> Command {
        let mut c = Command {
            sample_seq: self.sample_seq,
            rx_ns: self.rx_ns,
            tx_ns: self.tx_ns,
            controller_id: self.controller_id,
            drive_mask: self.drive_mask,
            ..Command::default()
        };
        copy_into(&mut c.ud_v, &self.ud_v);
        copy_into(&mut c.uq_v, &self.uq_v);
        copy_into(&mut c.reference_m, &self.reference_m);
        c
    }
}

fn copy_into(dst: &mut [f64], src: &[f64]) {
    for (d, s) in dst.iter_mut().zip(src) {
        *d = *s;
    }
}

/// A Telemetry record as recorded on `/telemetry`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TelemetryRecord {
    /// Cycle sequence number.
    pub seq: u64,
    /// Simulated time at the start of the cycle [ns].
    pub sim_time_ns: u64,
    /// CLOCK_MONOTONIC when the sample was published [ns].
    pub sample_publish_ns: u64,
    /// CLOCK_MONOTONIC when the last command needed arrived [ns], 0 if none.
    pub command_arrival_ns: u64,
    /// Controller receive timestamp of that command [ns], 0 if none.
    pub controller_rx_ns: u64,
    /// Controller send timestamp of that command [ns], 0 if none.
    pub controller_tx_ns: u64,
    /// Cycle start minus its due time [ns] (0 in lockstep).
    pub tick_lateness_ns: i64,
    /// True plant state at the start of the cycle (SI units).
    #[serde(with = "finite_or_null")]
    pub state: Vec<f64>,
    /// True encoder positions at the start of the cycle [m or rad].
    #[serde(with = "finite_or_null")]
    pub position_m: Vec<f64>,
    /// Reference echoed by the controllers [m or rad]; null where none.
    #[serde(with = "finite_or_null")]
    pub reference_m: Vec<f64>,
    /// d-axis voltage applied after this cycle's command, saturated [V].
    #[serde(with = "finite_or_null")]
    pub applied_ud_v: Vec<f64>,
    /// q-axis voltage applied after this cycle's command, saturated [V].
    #[serde(with = "finite_or_null")]
    pub applied_uq_v: Vec<f64>,
    /// Flags (`TELEMETRY_*`).
    pub flags: u32,
}

impl TelemetryRecord {
    fn new(t: &Telemetry) -> Self {
        let n_states = (t.n_states as usize).min(wire::MAX_STATES);
        let n_enc = (t.n_encoders as usize).min(wire::MAX_ENCODERS);
        let n_drives = (t.n_drives as usize).min(wire::MAX_DRIVES);
        Self {
            seq: t.seq,
            sim_time_ns: t.sim_time_ns,
            sample_publish_ns: t.sample_publish_ns,
            command_arrival_ns: t.command_arrival_ns,
            controller_rx_ns: t.controller_rx_ns,
            controller_tx_ns: t.controller_tx_ns,
            tick_lateness_ns: t.tick_lateness_ns,
            state: t.state[..n_states].to_vec(),
            position_m: t.position_m[..n_enc].to_vec(),
            reference_m: t.reference_m[..n_enc].to_vec(),
            applied_ud_v: t.applied_ud_v[..n_drives].to_vec(),
            applied_uq_v: t.applied_uq_v[..n_drives].to_vec(),
            flags: t.flags,
        }
    }
}

/// Per-cycle latencies on `/latency`, from the Telemetry timestamps [ns]; null when the cycle
/// was not answered in time.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LatencyRecord {
    /// Cycle sequence number.
    pub seq: u64,
    /// Sample publish -> plant receives the last command answering it.
    pub round_trip_ns: Option<i64>,
    /// Sample publish -> controller receive.
    pub sample_latency_ns: Option<i64>,
    /// Controller receive -> controller send.
    pub compute_ns: Option<i64>,
    /// Controller send -> plant receive.
    pub command_latency_ns: Option<i64>,
    /// Cycle start minus its due time (0 in lockstep).
    pub tick_lateness_ns: i64,
}

impl LatencyRecord {
    fn new(t: &Telemetry) -> Self {
        // As the plant-server's statistics: only cycles answered in time.
        let answered = t.command_arrival_ns != 0 && t.flags & wire::TELEMETRY_DEADLINE_MISS == 0;
        let diff = |a: u64, b: u64| answered.then_some(a as i64 - b as i64);
        Self {
            seq: t.seq,
            round_trip_ns: diff(t.command_arrival_ns, t.sample_publish_ns),
            sample_latency_ns: diff(t.controller_rx_ns, t.sample_publish_ns),
            compute_ns: diff(t.controller_tx_ns, t.controller_rx_ns),
            command_latency_ns: diff(t.command_arrival_ns, t.controller_tx_ns),
            tick_lateness_ns: t.tick_lateness_ns,
        }
    }
}

/// Kinds of `/events`.
pub mod event_kind {
    /// The command for the cycle missed its deadline.
    pub const DEADLINE_MISS: &str = "deadline_miss";
    /// The plant went into fault stop.
    pub const FAULT: &str = "fault";
    /// A voltage was clipped at the bus voltage.
    pub const SATURATION: &str = "saturation";
    /// A command was rejected.
    pub const REJECTED_COMMAND: &str = "rejected_command";
    /// The recorder saw a gap in a topic's sequence numbers: messages were lost.
    pub const SEQUENCE_GAP: &str = "sequence_gap";
    /// The plant's end-of-run sample.
    pub const END_OF_RUN: &str = "end_of_run";
}

/// One `/events` message.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EventRecord {
    /// Cycle sequence number the event belongs to.
    pub seq: u64,
    /// One of [`event_kind`].
    pub kind: String,
    /// Human-readable description.
    pub message: String,
}

/// Counts of one topic, as printed and stored in the `recording` metadata.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct TopicCount {
    /// Messages written.
    pub recorded: u64,
    /// Messages the sequence numbers say were published but never arrived.
    pub lost: u64,
}

fn integer() -> serde_json::Value {
    serde_json::json!({ "type": "integer" })
}

fn numbers() -> serde_json::Value {
    serde_json::json!({ "type": "array", "items": { "type": ["number", "null"] } })
}

fn object(title: &str, fields: &[(&str, serde_json::Value)]) -> Vec<u8> {
    let properties: serde_json::Map<String, serde_json::Value> = fields
        .iter()
        .map(|(name, schema)| (name.to_string(), schema.clone()))
        .collect();
    serde_json::to_vec(&serde_json::json!({
        "title": title,
        "type": "object",
        "properties": properties,
    }))
    .expect("a JSON value serializes")
}

/// JSON schemas of the channels: (topic, schema name, schema).
fn schemas() -> Vec<(&'static str, &'static str, Vec<u8>)> {
    let boolean = serde_json::json!({ "type": "boolean" });
    let string = serde_json::json!({ "type": "string" });
    let nullable_integer = serde_json::json!({ "type": ["integer", "null"] });
    let integers = serde_json::json!({ "type": "array", "items": { "type": "integer" } });
    vec![
        (
            TOPIC_SAMPLE,
            "gantry_hil.Sample",
            object(
                "gantry_hil.Sample",
                &[
                    ("seq", integer()),
                    ("sim_time_ns", integer()),
                    ("publish_ns", integer()),
                    ("encoder_counts", integers),
                    ("current_d_a", numbers()),
                    ("current_q_a", numbers()),
                    ("status", integer()),
                    ("fault", boolean.clone()),
                    ("saturated", boolean.clone()),
                    ("prev_deadline_missed", boolean),
                ],
            ),
        ),
        (
            TOPIC_COMMAND,
            "gantry_hil.Command",
            object(
                "gantry_hil.Command",
                &[
                    ("sample_seq", integer()),
                    ("controller_id", integer()),
                    ("drive_mask", integer()),
                    ("rx_ns", integer()),
                    ("tx_ns", integer()),
                    ("compute_ns", integer()),
                    ("ud_v", numbers()),
                    ("uq_v", numbers()),
                    ("reference_m", numbers()),
                ],
            ),
        ),
        (
            TOPIC_TELEMETRY,
            "gantry_hil.Telemetry",
            object(
                "gantry_hil.Telemetry",
                &[
                    ("seq", integer()),
                    ("sim_time_ns", integer()),
                    ("sample_publish_ns", integer()),
                    ("command_arrival_ns", integer()),
                    ("controller_rx_ns", integer()),
                    ("controller_tx_ns", integer()),
                    ("tick_lateness_ns", integer()),
                    ("state", numbers()),
                    ("position_m", numbers()),
                    ("reference_m", numbers()),
                    ("applied_ud_v", numbers()),
                    ("applied_uq_v", numbers()),
                    ("flags", integer()),
                ],
            ),
        ),
        (
            TOPIC_LATENCY,
            "gantry_hil.Latency",
            object(
                "gantry_hil.Latency",
                &[
                    ("seq", integer()),
                    ("round_trip_ns", nullable_integer.clone()),
                    ("sample_latency_ns", nullable_integer.clone()),
                    ("compute_ns", nullable_integer.clone()),
                    ("command_latency_ns", nullable_integer),
                    ("tick_lateness_ns", integer()),
                ],
            ),
        ),
        (
            TOPIC_EVENTS,
            "gantry_hil.Event",
            object(
                "gantry_hil.Event",
                &[
                    ("seq", integer()),
                    ("kind", string.clone()),
                    ("message", string),
                ],
            ),
        ),
    ]
}

/// The MCAP file being written: one channel per topic.
struct McapOut {
    writer: mcap::Writer<BufWriter<std::fs::File>>,
    channel_ids: BTreeMap<&'static str, u16>,
    sequence: BTreeMap<&'static str, u32>,
    buf: Vec<u8>,
}

impl McapOut {
    fn create(path: &std::path::Path) -> anyhow::Result<Self> {
        let file = std::fs::File::create(path)
            .with_context(|| format!("cannot create {}", path.display()))?;
        let mut writer = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            // Compress on this thread: the recorder must not take cores from the plant.
            .compression_threads(0)
            .create(BufWriter::new(file))
            .with_context(|| format!("cannot start MCAP file {}", path.display()))?;
        let mut channel_ids = BTreeMap::new();
        for (topic, name, schema) in schemas() {
            let schema_id = writer.add_schema(name, "jsonschema", &schema)?;
            let channel_id = writer.add_channel(schema_id, topic, "json", &BTreeMap::new())?;
            channel_ids.insert(topic, channel_id);
        }
        Ok(Self {
            writer,
            channel_ids,
            sequence: BTreeMap::new(),
            buf: Vec::with_capacity(1024),
        })
    }

    fn write<T: Serialize>(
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
}

/// Sequence-number bookkeeping for the whole recording.
#[derive(Default)]
struct Tracker {
    next_sample_seq: u64,
    next_telemetry_seq: u64,
    /// Per controller: the next sample sequence number expected.
    next_command_seq: BTreeMap<u32, u64>,
    /// (controller, sample_seq) a controller did not answer; lost unless that cycle shows a
    /// deadline miss (a realtime controller may skip a stale sample).
    command_holes: BTreeSet<(u32, u64)>,
    /// Cycles with the deadline-miss flag.
    miss_cycles: BTreeSet<u64>,
    samples: TopicCount,
    telemetry: TopicCount,
    commands: TopicCount,
    n_skipped_commands: u64,
    end_of_run_seq: Option<u64>,
    period_ns: Option<u64>,
}

impl Tracker {
    fn command_lost(&self) -> u64 {
        self.command_holes
            .iter()
            .filter(|(_, seq)| !self.miss_cycles.contains(seq))
            .count() as u64
    }
}

/// Runs the recorder until the end-of-run sample has been seen and everything is drained, or
/// until SIGINT/SIGTERM. Exit code 0 if nothing was lost, 1 otherwise.
pub fn main_with(args: RecordArgs) -> anyhow::Result<i32> {
    let stop = runtime::signals::install_stop_flag();
    runtime::names::validate_instance(&args.instance)
        .map_err(|m| anyhow::anyhow!("--instance: {m}"))?;
    let scenario_text = match &args.scenario {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("cannot read scenario {}", path.display()))?;
            Scenario::parse(&text, &path.display().to_string())?;
            Some(text)
        }
        None => None,
    };
    let mut out = McapOut::create(&args.out)?;
    if let Some(text) = &scenario_text {
        out.writer.attach(&mcap::Attachment {
            log_time: 0,
            create_time: 0,
            name: SCENARIO_ATTACHMENT.to_string(),
            media_type: "application/toml".to_string(),
            data: std::borrow::Cow::Borrowed(text.as_bytes()),
        })?;
    }
    let scenario = scenario_text
        .as_deref()
        .map(|text| Scenario::parse(text, "scenario"))
        .transpose()?;

    let node = runtime::ipc::create_node::<ipc::Service>(&args.instance, "recorder")?;
    let services = HilServices::<ipc::Service>::open(&node, &args.instance)?;
    let (sample_rx, command_rx, telemetry_rx) = services.recorder_subscribers()?;

    let mut tracker = Tracker {
        period_ns: scenario
            .as_ref()
            .map(|s| runtime::clock::period_ns(s.run.rate_hz)),
        ..Tracker::default()
    };
    if let Some(s) = &scenario {
        for c in &s.controllers {
            tracker.next_command_seq.insert(c.id, 0);
        }
    }
    // Draining (a copy out of shared memory) is far faster than writing JSON into a zstd
    // stream, so a lockstep plant that outruns the writer fills this in-memory queue instead
    // of the shared-memory buffers.
    let (queue_tx, queue_rx) = std::sync::mpsc::channel::<Received>();
    let backlog = Arc::new(AtomicUsize::new(0));
    let writer_backlog = Arc::clone(&backlog);
    let writer = std::thread::Builder::new()
        .name("recorder-writer".to_string())
        .spawn(move || -> anyhow::Result<(McapOut, Tracker)> {
            for received in queue_rx {
                writer_backlog.fetch_sub(1, Ordering::Relaxed);
                match received {
                    Received::Sample(s) => on_sample(&mut out, &mut tracker, &s)?,
                    Received::Command(c) => on_command(&mut out, &mut tracker, &c)?,
                    Received::Telemetry(t) => on_telemetry(&mut out, &mut tracker, &t)?,
                }
            }
            Ok((out, tracker))
        })
        .context("cannot start the recorder's writer thread")?;

    let mut commands = Vec::with_capacity(MAX_PER_ROUND);
    let mut end_of_run_seen = false;
    let mut last_message_at = Instant::now();
    let stopped_by_signal = loop {
        let mut round = Vec::with_capacity(3 * MAX_PER_ROUND);
        if backlog.load(Ordering::Relaxed) < MAX_BACKLOG {
            // Commands first, then samples: a command was sent after the sample it answers,
            // so the writer sees that sample (and learns the period) first. At most
            // MAX_PER_ROUND per topic, so that no topic waits while another is drained.
            while commands.len() < MAX_PER_ROUND {
                let Some(c) = command_rx.try_receive()? else {
                    break;
                };
                commands.push(c);
            }
            for _ in 0..MAX_PER_ROUND {
                let Some(s) = sample_rx.try_receive()? else {
                    break;
                };
                end_of_run_seen |= s.status & wire::SAMPLE_END_OF_RUN != 0;
                round.push(Received::Sample(s));
            }
            round.extend(commands.drain(..).map(Received::Command));
            for _ in 0..MAX_PER_ROUND {
                let Some(t) = telemetry_rx.try_receive()? else {
                    break;
                };
                round.push(Received::Telemetry(t));
            }
        }
        let n_received = round.len();
        backlog.fetch_add(n_received, Ordering::Relaxed);
        if round.into_iter().any(|r| queue_tx.send(r).is_err()) {
            // The writer stopped on an error; its result says which.
            break false;
        }
        if n_received > 0 {
            last_message_at = Instant::now();
        } else {
            if end_of_run_seen && last_message_at.elapsed() > QUIET_AFTER_END {
                break false;
            }
            if stop.load(Ordering::Relaxed) {
                break true;
            }
            std::thread::sleep(POLL_SLEEP);
        }
    };
    drop(queue_tx);
    let (out, tracker) = writer
        .join()
        .map_err(|_| anyhow::anyhow!("the recorder's writer thread panicked"))??;
    finish(out, tracker, stopped_by_signal, &args.out)
}

/// A message taken out of shared memory, on its way to the writer thread.
enum Received {
    Sample(Sample),
    Command(Command),
    Telemetry(Telemetry),
}

fn on_sample(out: &mut McapOut, tracker: &mut Tracker, s: &Sample) -> anyhow::Result<()> {
    if tracker.period_ns.is_none() && s.seq > 0 {
        tracker.period_ns = Some(s.sim_time_ns / s.seq);
    }
    if s.seq != tracker.next_sample_seq {
        let lost = s.seq.saturating_sub(tracker.next_sample_seq);
        tracker.samples.lost += lost;
        let message = format!(
            "{TOPIC_SAMPLE}: expected seq {}, got {} ({lost} lost)",
            tracker.next_sample_seq, s.seq
        );
        eprintln!("recorder: {message}");
        let event = EventRecord {
            seq: s.seq,
            kind: event_kind::SEQUENCE_GAP.to_string(),
            message,
        };
        out.write(TOPIC_EVENTS, s.sim_time_ns, s.publish_ns, &event)?;
    }
    tracker.next_sample_seq = s.seq + 1;
    if s.status & wire::SAMPLE_END_OF_RUN != 0 {
        // Not a cycle: it only tells the controllers (and us) that the run is over.
        tracker.end_of_run_seq = Some(s.seq);
        let event = EventRecord {
            seq: s.seq,
            kind: event_kind::END_OF_RUN.to_string(),
            message: format!(
                "end of run after {} cycles{}",
                s.seq,
                if s.status & wire::SAMPLE_FAULT != 0 {
                    " (fault)"
                } else {
                    ""
                }
            ),
        };
        return out.write(TOPIC_EVENTS, s.sim_time_ns, s.publish_ns, &event);
    }
    tracker.samples.recorded += 1;
    out.write(
        TOPIC_SAMPLE,
        s.sim_time_ns,
        s.publish_ns,
        &SampleRecord::new(s),
    )
}

fn on_command(out: &mut McapOut, tracker: &mut Tracker, c: &Command) -> anyhow::Result<()> {
    let next = tracker.next_command_seq.entry(c.controller_id).or_insert(0);
    if c.sample_seq > *next {
        for seq in *next..c.sample_seq {
            tracker.command_holes.insert((c.controller_id, seq));
        }
    }
    *next = (*next).max(c.sample_seq + 1);
    tracker.commands.recorded += 1;
    let log_time = c.sample_seq * tracker.period_ns.unwrap_or(0);
    out.write(TOPIC_COMMAND, log_time, c.tx_ns, &CommandRecord::new(c))
}

fn on_telemetry(out: &mut McapOut, tracker: &mut Tracker, t: &Telemetry) -> anyhow::Result<()> {
    if t.seq != tracker.next_telemetry_seq {
        let lost = t.seq.saturating_sub(tracker.next_telemetry_seq);
        tracker.telemetry.lost += lost;
        let message = format!(
            "{TOPIC_TELEMETRY}: expected seq {}, got {} ({lost} lost)",
            tracker.next_telemetry_seq, t.seq
        );
        eprintln!("recorder: {message}");
        let event = EventRecord {
            seq: t.seq,
            kind: event_kind::SEQUENCE_GAP.to_string(),
            message,
        };
        out.write(TOPIC_EVENTS, t.sim_time_ns, t.sample_publish_ns, &event)?;
    }
    tracker.next_telemetry_seq = t.seq + 1;
    tracker.telemetry.recorded += 1;
    let (log_time, publish_time) = (t.sim_time_ns, t.sample_publish_ns);
    out.write(
        TOPIC_TELEMETRY,
        log_time,
        publish_time,
        &TelemetryRecord::new(t),
    )?;
    out.write(
        TOPIC_LATENCY,
        log_time,
        publish_time,
        &LatencyRecord::new(t),
    )?;
    if t.flags & wire::TELEMETRY_DEADLINE_MISS != 0 {
        tracker.miss_cycles.insert(t.seq);
    }
    let events = [
        (
            wire::TELEMETRY_DEADLINE_MISS,
            event_kind::DEADLINE_MISS,
            "the command for this cycle missed its deadline",
        ),
        (
            wire::TELEMETRY_FAULT,
            event_kind::FAULT,
            "the plant is in fault stop",
        ),
        (
            wire::TELEMETRY_SATURATED,
            event_kind::SATURATION,
            "a drive voltage was clipped at the bus voltage",
        ),
        (
            wire::TELEMETRY_REJECTED,
            event_kind::REJECTED_COMMAND,
            "a command was rejected (see the plant-server log)",
        ),
    ];
    for (flag, kind, text) in events {
        if t.flags & flag != 0 {
            let event = EventRecord {
                seq: t.seq,
                kind: kind.to_string(),
                message: format!("cycle {}: {text}", t.seq),
            };
            out.write(TOPIC_EVENTS, log_time, publish_time, &event)?;
        }
    }
    Ok(())
}

/// Writes the counts, closes the file and prints `recorded N/N, lost L` per topic.
fn finish(
    mut out: McapOut,
    mut tracker: Tracker,
    stopped_by_signal: bool,
    path: &std::path::Path,
) -> anyhow::Result<i32> {
    // Messages published after the last one received (cut off at the end) are lost too.
    if let Some(end) = tracker.end_of_run_seq {
        tracker.telemetry.lost += end.saturating_sub(tracker.next_telemetry_seq);
        let controllers: Vec<(u32, u64)> = tracker
            .next_command_seq
            .iter()
            .map(|(id, next)| (*id, *next))
            .collect();
        for (id, next) in controllers {
            for seq in next..end {
                tracker.command_holes.insert((id, seq));
            }
        }
    }
    tracker.commands.lost = tracker.command_lost();
    tracker.n_skipped_commands = tracker.command_holes.len() as u64 - tracker.commands.lost;
    let topics = [
        (TOPIC_SAMPLE, tracker.samples),
        (TOPIC_COMMAND, tracker.commands),
        (TOPIC_TELEMETRY, tracker.telemetry),
    ];
    let mut metadata = BTreeMap::new();
    for (topic, count) in &topics {
        let key = topic.trim_start_matches('/');
        metadata.insert(format!("{key}.recorded"), count.recorded.to_string());
        metadata.insert(format!("{key}.lost"), count.lost.to_string());
    }
    metadata.insert(
        "command.skipped_by_controllers".to_string(),
        tracker.n_skipped_commands.to_string(),
    );
    metadata.insert(
        "end_of_run_seq".to_string(),
        tracker
            .end_of_run_seq
            .map(|s| s.to_string())
            .unwrap_or_default(),
    );
    metadata.insert(
        "log_time".to_string(),
        "simulated time [ns]; publish_time is CLOCK_MONOTONIC [ns]".to_string(),
    );
    out.writer.write_metadata(&mcap::records::Metadata {
        name: RECORDING_METADATA.to_string(),
        metadata,
    })?;
    out.writer
        .finish()
        .with_context(|| format!("cannot finish {}", path.display()))?;
    let mut inner = out.writer.into_inner();
    inner
        .flush()
        .with_context(|| format!("cannot write {}", path.display()))?;

    let mut n_lost = 0;
    for (topic, count) in &topics {
        eprintln!(
            "recorder: {topic}: recorded {}/{}, lost {}",
            count.recorded,
            count.recorded + count.lost,
            count.lost
        );
        n_lost += count.lost;
    }
    if tracker.n_skipped_commands > 0 {
        eprintln!(
            "recorder: {TOPIC_COMMAND}: {} samples not answered by a controller (deadline misses, not lost)",
            tracker.n_skipped_commands
        );
    }
    if stopped_by_signal && tracker.end_of_run_seq.is_none() {
        eprintln!("recorder: stopped by signal before the end of the run");
    }
    Ok(if n_lost > 0 { 1 } else { 0 })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn keys(value: &serde_json::Value) -> BTreeSet<String> {
        value.as_object().unwrap().keys().cloned().collect()
    }

    #[test]
    fn every_recorded_field_is_described_in_its_channel_schema() {
        let telemetry = Telemetry {
            n_states: 6,
            n_encoders: 2,
            n_drives: 2,
            ..Telemetry::default()
        };
        let records = [
            (
                TOPIC_SAMPLE,
                serde_json::to_value(SampleRecord::new(&Sample::default())).unwrap(),
            ),
            (
                TOPIC_COMMAND,
                serde_json::to_value(CommandRecord::new(&Command::default())).unwrap(),
            ),
            (
                TOPIC_TELEMETRY,
                serde_json::to_value(TelemetryRecord::new(&telemetry)).unwrap(),
            ),
            (
                TOPIC_LATENCY,
                serde_json::to_value(LatencyRecord::new(&telemetry)).unwrap(),
            ),
            (
                TOPIC_EVENTS,
                serde_json::to_value(EventRecord {
                    seq: 0,
                    kind: event_kind::FAULT.to_string(),
                    message: String::new(),
                })
                .unwrap(),
            ),
        ];
        let schemas = schemas();
        assert_eq!(schemas.len(), records.len());
        for (topic, record) in records {
            let (_, _, schema) = schemas.iter().find(|(t, _, _)| *t == topic).unwrap();
            let schema: serde_json::Value = serde_json::from_slice(schema).unwrap();
            assert_eq!(keys(&schema["properties"]), keys(&record), "{topic}");
        }
    }

    #[test]
    fn numbers_survive_json_bit_for_bit_and_non_finite_ones_become_null() {
        let mut command = Command::default();
        command.ud_v[0] = 0.1 + 0.2;
        command.uq_v[1] = -0.000_375_277_824_399_183_55;
        command.reference_m[2] = f64::NAN;
        command.reference_m[3] = f64::INFINITY;
        let json = serde_json::to_string(&CommandRecord::new(&command)).unwrap();
        assert!(
            json.contains("\"reference_m\":[0.0,0.0,null,null]"),
            "{json}"
        );
        let back: CommandRecord = serde_json::from_str(&json).unwrap();
        let wire = back.to_wire();
        assert_eq!(wire.ud_v[0].to_bits(), command.ud_v[0].to_bits());
        assert_eq!(wire.uq_v[1].to_bits(), command.uq_v[1].to_bits());
        assert!(wire.reference_m[2].is_nan() && wire.reference_m[3].is_nan());
    }

    #[test]
    fn recorder_counts_a_sequence_gap_as_lost_and_exits_non_zero() {
        let path = std::env::temp_dir().join(format!("rec-gap-{}.mcap", std::process::id()));
        let mut out = McapOut::create(&path).unwrap();
        let mut tracker = Tracker::default();
        for seq in [0u64, 1, 2, 5, 6] {
            let sample = Sample {
                seq,
                sim_time_ns: seq * 100_000,
                ..Sample::default()
            };
            on_sample(&mut out, &mut tracker, &sample).unwrap();
            let telemetry = Telemetry {
                seq,
                sim_time_ns: seq * 100_000,
                ..Telemetry::default()
            };
            on_telemetry(&mut out, &mut tracker, &telemetry).unwrap();
        }
        let end = Sample {
            seq: 7,
            status: wire::SAMPLE_END_OF_RUN,
            ..Sample::default()
        };
        on_sample(&mut out, &mut tracker, &end).unwrap();
        assert_eq!(tracker.samples.lost, 2);
        assert_eq!(tracker.telemetry.lost, 2);
        assert_eq!(finish(out, tracker, false, &path).unwrap(), 1);
        let _ = std::fs::remove_file(&path);
    }
}
