//! The recording format: topic names, the record written on each topic, the JSON schema
//! of each channel (derived from the record types), and the names of the attachment and
//! metadata record. The recorder, `hil inspect`, `hil plot`, `hil replay` and the tests all
//! import these; nothing else spells a topic name.
//!
//! Channels use message encoding `json` and schema encoding `jsonschema`, SI units in the
//! field names. Numbers are written so that they read back bit for bit (`serde_json` with
//! `float_roundtrip`); non-finite values are written as `null` and read back as NaN.

use runtime::wire::{self, Command, Sample, Telemetry};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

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

/// Serializes non-finite numbers as `null` and reads `null` back as NaN: JSON has no NaN, and
/// the references of axes a controller does not track are NaN.
pub(crate) mod finite_or_null {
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
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[schemars(title = "gantry_hil.Sample")]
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
    #[schemars(with = "Vec<Option<f64>>")]
    pub current_d_a: Vec<f64>,
    /// Measured q-axis currents per drive [A].
    #[serde(with = "finite_or_null")]
    #[schemars(with = "Vec<Option<f64>>")]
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
    /// The record of a wire Sample.
    pub fn new(s: &Sample) -> Self {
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
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[schemars(title = "gantry_hil.Command")]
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
    #[schemars(with = "Vec<Option<f64>>")]
    pub ud_v: Vec<f64>,
    /// q-axis voltages, all drive slots [V].
    #[serde(with = "finite_or_null")]
    #[schemars(with = "Vec<Option<f64>>")]
    pub uq_v: Vec<f64>,
    /// Reference per encoder channel [m or rad]; null for axes not tracked.
    #[serde(with = "finite_or_null")]
    #[schemars(with = "Vec<Option<f64>>")]
    pub reference_m: Vec<f64>,
}

impl CommandRecord {
    /// The record of a wire Command.
    pub fn new(c: &Command) -> Self {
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
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[schemars(title = "gantry_hil.Telemetry")]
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
    #[schemars(with = "Vec<Option<f64>>")]
    pub state: Vec<f64>,
    /// True encoder positions at the start of the cycle [m or rad].
    #[serde(with = "finite_or_null")]
    #[schemars(with = "Vec<Option<f64>>")]
    pub position_m: Vec<f64>,
    /// Reference echoed by the controllers [m or rad]; null where none.
    #[serde(with = "finite_or_null")]
    #[schemars(with = "Vec<Option<f64>>")]
    pub reference_m: Vec<f64>,
    /// d-axis voltage applied after this cycle's command, saturated [V].
    #[serde(with = "finite_or_null")]
    #[schemars(with = "Vec<Option<f64>>")]
    pub applied_ud_v: Vec<f64>,
    /// q-axis voltage applied after this cycle's command, saturated [V].
    #[serde(with = "finite_or_null")]
    #[schemars(with = "Vec<Option<f64>>")]
    pub applied_uq_v: Vec<f64>,
    /// Flags (`TELEMETRY_*`).
    pub flags: u32,
}

impl TelemetryRecord {
    /// The record of a wire Telemetry.
    pub fn new(t: &Telemetry) -> Self {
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
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[schemars(title = "gantry_hil.Latency")]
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
    /// The latencies of a cycle, from its Telemetry.
    pub fn new(t: &Telemetry) -> Self {
        // As the plant-server's statistics: only cycles answered in time, on the clock.
        let answered = t.command_arrival_ns != 0
            && t.flags & (wire::TELEMETRY_DEADLINE_MISS | wire::TELEMETRY_CLOCK_START) == 0;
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
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[schemars(title = "gantry_hil.Event")]
pub struct EventRecord {
    /// Cycle sequence number the event belongs to.
    pub seq: u64,
    /// One of [`event_kind`].
    pub kind: String,
    /// Human-readable description.
    pub message: String,
}

/// The events a telemetry record raises (on `/events`): one per flag among deadline miss,
/// fault, saturation and rejected command.
pub fn telemetry_events(t: &Telemetry) -> impl Iterator<Item = EventRecord> + '_ {
    const EVENTS: [(u32, &str, &str); 4] = [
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
    EVENTS
        .into_iter()
        .filter(|(flag, _, _)| t.flags & flag != 0)
        .map(|(_, kind, text)| EventRecord {
            seq: t.seq,
            kind: kind.to_string(),
            message: format!("cycle {}: {text}", t.seq),
        })
}

/// The event of the end-of-run sample (on `/events`).
pub fn end_of_run_event(s: &Sample) -> EventRecord {
    EventRecord {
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
    }
}

/// Counts of one topic, as printed and stored in the `recording` metadata.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct TopicCount {
    /// Messages written.
    pub recorded: u64,
    /// Messages the sequence numbers say were published but never arrived.
    pub lost: u64,
}

/// Every topic of a recording, in the order the channels are written.
pub const TOPICS: [&str; 5] = [
    TOPIC_SAMPLE,
    TOPIC_COMMAND,
    TOPIC_TELEMETRY,
    TOPIC_LATENCY,
    TOPIC_EVENTS,
];

/// One channel of the file: its topic, the name of its schema and the schema (JSON bytes).
#[derive(Debug, Clone, PartialEq)]
pub struct Channel {
    /// Topic, one of [`TOPICS`].
    pub topic: &'static str,
    /// Schema name (the schema's title).
    pub schema_name: &'static str,
    /// JSON schema derived from the record type.
    pub schema: Vec<u8>,
}

fn channel<T: JsonSchema>(topic: &'static str, schema_name: &'static str) -> Channel {
    let schema = schemars::schema_for!(T);
    Channel {
        topic,
        schema_name,
        schema: serde_json::to_vec(&schema).expect("a JSON schema serializes"),
    }
}

/// The channels of a recording with their derived JSON schemas.
pub fn channels() -> [Channel; 5] {
    [
        channel::<SampleRecord>(TOPIC_SAMPLE, "gantry_hil.Sample"),
        channel::<CommandRecord>(TOPIC_COMMAND, "gantry_hil.Command"),
        channel::<TelemetryRecord>(TOPIC_TELEMETRY, "gantry_hil.Telemetry"),
        channel::<LatencyRecord>(TOPIC_LATENCY, "gantry_hil.Latency"),
        channel::<EventRecord>(TOPIC_EVENTS, "gantry_hil.Event"),
    ]
}

/// Parses one JSON message of `topic`.
pub fn parse<T: serde::de::DeserializeOwned>(topic: &str, data: &[u8]) -> anyhow::Result<T> {
    use anyhow::Context;
    serde_json::from_slice(data).with_context(|| format!("malformed message on {topic}"))
}

#[cfg(test)]
mod tests {
    use std::collections::BTreeSet;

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
            serde_json::to_value(SampleRecord::new(&Sample::default())).unwrap(),
            serde_json::to_value(CommandRecord::new(&Command::default())).unwrap(),
            serde_json::to_value(TelemetryRecord::new(&telemetry)).unwrap(),
            serde_json::to_value(LatencyRecord::new(&telemetry)).unwrap(),
            serde_json::to_value(EventRecord {
                seq: 0,
                kind: event_kind::FAULT.to_string(),
                message: String::new(),
            })
            .unwrap(),
        ];
        for (channel, record) in channels().iter().zip(records) {
            let schema: serde_json::Value = serde_json::from_slice(&channel.schema).unwrap();
            assert_eq!(schema["title"], channel.schema_name, "{}", channel.topic);
            assert_eq!(schema["type"], "object", "{}", channel.topic);
            assert_eq!(
                keys(&schema["properties"]),
                keys(&record),
                "{}",
                channel.topic
            );
        }
        // Arrays of numbers that may be null (non-finite values) say so.
        let telemetry: serde_json::Value = serde_json::from_slice(&channels()[2].schema).unwrap();
        let items = &telemetry["properties"]["state"]["items"];
        let item_types = items["type"].as_array().cloned().unwrap_or_default();
        assert!(
            item_types.contains(&"number".into()) && item_types.contains(&"null".into())
                || items.get("anyOf").is_some(),
            "{items}"
        );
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
}
