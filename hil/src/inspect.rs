//! Reading recordings: `hil inspect` (summary of an MCAP file written by `hil record`) and
//! `hil replay` (re-runs the plant on the recorded commands and checks that it reproduces
//! the recorded samples bit for bit).

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use models::{DriveVoltages, MAX_DRIVES};
use plant_server::io::{saturate, Sensors};
use runtime::scenario::{Mode, Scenario};
use runtime::stats::{LatencyHistogram, Percentiles};
use runtime::wire;
use serde::Serialize;

use crate::record::{
    CommandRecord, EventRecord, LatencyRecord, SampleRecord, TelemetryRecord, RECORDING_METADATA,
    SCENARIO_ATTACHMENT, TOPIC_COMMAND, TOPIC_EVENTS, TOPIC_LATENCY, TOPIC_SAMPLE, TOPIC_TELEMETRY,
};

/// `hil inspect` arguments.
#[derive(Debug, Clone, clap::Args)]
pub struct InspectArgs {
    /// Recording (MCAP) written by `hil record` or `hil run --record`.
    pub file: PathBuf,
    /// Print the summary as one JSON object.
    #[arg(long)]
    pub json: bool,
    /// Instead of the summary, print every message of this topic (e.g. /sample) as one JSON
    /// object per line.
    #[arg(long)]
    pub dump: Option<String>,
}

/// `hil replay` arguments.
#[derive(Debug, Clone, clap::Args)]
pub struct ReplayArgs {
    /// Recording (MCAP) of a lockstep run, with its scenario.
    pub file: PathBuf,
    /// Print the result as one JSON object.
    #[arg(long)]
    pub json: bool,
}

/// Everything in a recording, each topic in file order.
#[derive(Default)]
struct Recording {
    samples: Vec<SampleRecord>,
    commands: Vec<CommandRecord>,
    telemetry: Vec<TelemetryRecord>,
    latency: Vec<LatencyRecord>,
    events: Vec<EventRecord>,
    message_counts: BTreeMap<String, u64>,
    first_log_time_ns: Option<u64>,
    last_log_time_ns: Option<u64>,
    scenario: Option<String>,
    metadata: BTreeMap<String, String>,
}

/// Parses one JSON message of `topic`.
pub(crate) fn parse<T: serde::de::DeserializeOwned>(topic: &str, data: &[u8]) -> anyhow::Result<T> {
    serde_json::from_slice(data).with_context(|| format!("malformed message on {topic}"))
}

/// What a recording holds besides its messages.
#[derive(Debug, Default)]
pub(crate) struct RecordingExtras {
    /// The resolved scenario (attachment `scenario.toml`), if stored.
    pub scenario: Option<String>,
    /// The recorder's counts (metadata record `recording`).
    pub metadata: BTreeMap<String, String>,
}

/// Reads an MCAP file written by `hil record`: calls `on_message(topic, log_time_ns, data)`
/// for every message in file order, then returns the stored scenario and metadata. The one
/// reader of `hil inspect`, `hil replay` and `hil plot`.
pub(crate) fn read_recording(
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

fn load(path: &Path) -> anyhow::Result<Recording> {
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

/// Latency percentiles of a recording [ns].
#[derive(Debug, Clone, Serialize)]
pub struct LatencyPercentiles {
    /// Sample publish -> plant receives the command.
    pub round_trip_ns: Percentiles,
    /// Sample publish -> controller receive.
    pub sample_latency_ns: Percentiles,
    /// Controller compute time.
    pub compute_ns: Percentiles,
    /// Controller send -> plant receive.
    pub command_latency_ns: Percentiles,
    /// Cycle start minus due time (0 in lockstep).
    pub tick_lateness_ns: Percentiles,
}

/// What `hil inspect` reports.
#[derive(Debug, Clone, Serialize)]
pub struct Inspection {
    /// The file.
    pub file: String,
    /// Simulated time from the first to the last message [s] (log times are simulated time;
    /// the end-of-run event is at cycles x period).
    pub duration_s: f64,
    /// Wall-clock time from the first to the last sample's publish time [s].
    pub wall_duration_s: f64,
    /// Messages per channel.
    pub messages: BTreeMap<String, u64>,
    /// Cycles recorded (`/sample` messages).
    pub samples: u64,
    /// `/telemetry` messages.
    pub telemetry: u64,
    /// `/command` messages.
    pub commands: u64,
    /// Messages missing according to the sequence numbers in the file, per topic.
    pub sequence_gaps: BTreeMap<String, u64>,
    /// Messages lost: the larger of what the recorder reported (all topics) and the gaps
    /// found here.
    pub lost: u64,
    /// Whether the recording ends with the plant's end-of-run sample.
    pub end_of_run: bool,
    /// Whether the resolved scenario is stored (needed for `hil replay`).
    pub has_scenario: bool,
    /// Cycles whose command missed its deadline.
    pub deadline_misses: u64,
    /// Cycles in fault stop.
    pub fault_cycles: u64,
    /// Cycles with a voltage clipped at the bus voltage.
    pub saturated_cycles: u64,
    /// Cycles with a rejected command.
    pub rejected_cycles: u64,
    /// Latency percentiles over the answered cycles.
    pub latency_ns: LatencyPercentiles,
    /// The recorder's own counts (metadata record `recording`).
    pub recorder: BTreeMap<String, String>,
}

/// Missing sequence numbers in an ascending series starting at 0.
fn gaps(seqs: impl Iterator<Item = u64>) -> u64 {
    let mut next = 0u64;
    let mut missing = 0u64;
    for seq in seqs {
        missing += seq.saturating_sub(next);
        next = next.max(seq + 1);
    }
    missing
}

fn inspection(path: &Path, rec: &Recording) -> Inspection {
    let flag_count =
        |flag: u32| rec.telemetry.iter().filter(|t| t.flags & flag != 0).count() as u64;
    let miss_cycles: BTreeSet<u64> = rec
        .telemetry
        .iter()
        .filter(|t| t.flags & wire::TELEMETRY_DEADLINE_MISS != 0)
        .map(|t| t.seq)
        .collect();
    // A controller may skip a sample only in a cycle that missed its deadline.
    let mut command_seqs: BTreeMap<u32, Vec<u64>> = BTreeMap::new();
    for c in &rec.commands {
        command_seqs
            .entry(c.controller_id)
            .or_default()
            .push(c.sample_seq);
    }
    let mut command_gaps = 0u64;
    for seqs in command_seqs.values() {
        let mut next = 0u64;
        for &seq in seqs {
            command_gaps += (next..seq).filter(|s| !miss_cycles.contains(s)).count() as u64;
            next = next.max(seq + 1);
        }
    }
    let mut sequence_gaps = BTreeMap::new();
    sequence_gaps.insert(
        TOPIC_SAMPLE.to_string(),
        gaps(rec.samples.iter().map(|s| s.seq)),
    );
    sequence_gaps.insert(
        TOPIC_TELEMETRY.to_string(),
        gaps(rec.telemetry.iter().map(|t| t.seq)),
    );
    sequence_gaps.insert(TOPIC_COMMAND.to_string(), command_gaps);
    let recorder_lost: u64 = rec
        .metadata
        .iter()
        .filter(|(k, _)| k.ends_with(".lost"))
        .filter_map(|(_, v)| v.parse::<u64>().ok())
        .sum();
    let mut histograms: [LatencyHistogram; 5] = Default::default();
    for l in &rec.latency {
        let values = [
            l.round_trip_ns,
            l.sample_latency_ns,
            l.compute_ns,
            l.command_latency_ns,
            Some(l.tick_lateness_ns),
        ];
        for (h, v) in histograms.iter_mut().zip(values) {
            if let Some(v) = v {
                h.record(v);
            }
        }
    }
    let [round_trip, sample_latency, compute, command_latency, tick_lateness] =
        histograms.map(|h| h.summary());
    let wall_duration_s = match (rec.samples.first(), rec.samples.last()) {
        (Some(a), Some(b)) => b.publish_ns.saturating_sub(a.publish_ns) as f64 * 1e-9,
        _ => 0.0,
    };
    Inspection {
        file: path.display().to_string(),
        duration_s: match (rec.first_log_time_ns, rec.last_log_time_ns) {
            (Some(a), Some(b)) => (b - a) as f64 * 1e-9,
            _ => 0.0,
        },
        wall_duration_s,
        messages: rec.message_counts.clone(),
        samples: rec.samples.len() as u64,
        telemetry: rec.telemetry.len() as u64,
        commands: rec.commands.len() as u64,
        lost: recorder_lost.max(sequence_gaps.values().sum()),
        sequence_gaps,
        end_of_run: rec
            .events
            .iter()
            .any(|e| e.kind == crate::record::event_kind::END_OF_RUN),
        has_scenario: rec.scenario.is_some(),
        deadline_misses: flag_count(wire::TELEMETRY_DEADLINE_MISS),
        fault_cycles: flag_count(wire::TELEMETRY_FAULT),
        saturated_cycles: flag_count(wire::TELEMETRY_SATURATED),
        rejected_cycles: flag_count(wire::TELEMETRY_REJECTED),
        latency_ns: LatencyPercentiles {
            round_trip_ns: round_trip,
            sample_latency_ns: sample_latency,
            compute_ns: compute,
            command_latency_ns: command_latency,
            tick_lateness_ns: tick_lateness,
        },
        recorder: rec.metadata.clone(),
    }
}

/// `hil inspect`: prints the summary (or the messages of one topic); exit code 0.
pub fn inspect(args: &InspectArgs) -> anyhow::Result<i32> {
    let rec = load(&args.file)?;
    if let Some(topic) = &args.dump {
        fn dump<T: Serialize>(items: &[T]) -> anyhow::Result<()> {
            use std::io::Write;
            let mut stdout = std::io::BufWriter::new(std::io::stdout().lock());
            for item in items {
                serde_json::to_writer(&mut stdout, item)?;
                writeln!(stdout)?;
            }
            stdout.flush()?;
            Ok(())
        }
        match topic.as_str() {
            TOPIC_SAMPLE => dump(&rec.samples)?,
            TOPIC_COMMAND => dump(&rec.commands)?,
            TOPIC_TELEMETRY => dump(&rec.telemetry)?,
            TOPIC_LATENCY => dump(&rec.latency)?,
            TOPIC_EVENTS => dump(&rec.events)?,
            other => bail!(
                "--dump {other}: no such topic; topics are {TOPIC_SAMPLE}, {TOPIC_COMMAND}, \
                 {TOPIC_TELEMETRY}, {TOPIC_LATENCY}, {TOPIC_EVENTS}"
            ),
        }
        return Ok(0);
    }
    let summary = inspection(&args.file, &rec);
    if args.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
        return Ok(0);
    }
    println!("{}", summary.file);
    println!(
        "  duration      {:.4} s simulated, {:.3} s wall{}",
        summary.duration_s,
        summary.wall_duration_s,
        if summary.end_of_run {
            ""
        } else {
            " (no end-of-run sample: the recording was cut off)"
        }
    );
    for (topic, n) in &summary.messages {
        let gaps = summary
            .sequence_gaps
            .get(topic)
            .map(|g| format!(", {g} missing"))
            .unwrap_or_default();
        println!("  {topic:<12}  {n:>9} messages{gaps}");
    }
    println!("  lost          {}", summary.lost);
    println!(
        "  cycles        {} deadline misses, {} in fault, {} saturated, {} with rejected commands",
        summary.deadline_misses,
        summary.fault_cycles,
        summary.saturated_cycles,
        summary.rejected_cycles
    );
    let l = &summary.latency_ns;
    for (name, p) in [
        ("round trip", &l.round_trip_ns),
        ("sample", &l.sample_latency_ns),
        ("compute", &l.compute_ns),
        ("command", &l.command_latency_ns),
        ("tick late", &l.tick_lateness_ns),
    ] {
        println!("  {name:<12}  {}", p.line_us());
    }
    println!(
        "  scenario      {}",
        if summary.has_scenario {
            "stored (hil replay can re-run it)"
        } else {
            "not stored"
        }
    );
    Ok(0)
}

/// What `hil replay` reports.
#[derive(Debug, Clone, Serialize)]
pub struct ReplayOutcome {
    /// The file.
    pub file: String,
    /// Cycles reproduced identically (before the first mismatch, if any).
    pub cycles: u64,
    /// Whether every compared value matched bit for bit.
    pub identical: bool,
    /// The first difference, if any.
    pub first_mismatch: Option<String>,
}

fn same_bits(a: &[f64], b: &[f64]) -> bool {
    a.len() == b.len()
        && a.iter()
            .zip(b)
            .all(|(x, y)| x.to_bits() == y.to_bits() || (x.is_nan() && y.is_nan()))
}

/// Re-runs the plant of a lockstep recording on its recorded commands, exactly as the
/// plant-server's lockstep cycle does (same sensors and seed, commands applied at the
/// virtual latency, piecewise integration, saturation), and compares every recorded
/// Sample (encoder counts, currents) and Telemetry (state, applied voltages) bit for bit.
fn replay_recording(path: &Path, rec: &Recording) -> anyhow::Result<ReplayOutcome> {
    let text = rec.scenario.as_deref().with_context(|| {
        format!(
            "{} has no stored scenario; record with `hil run --record` or `hil record --scenario`",
            path.display()
        )
    })?;
    let scenario = Scenario::parse(text, &format!("scenario stored in {}", path.display()))?;
    if scenario.run.mode != Mode::Lockstep {
        bail!(
            "{} is a {} recording; only lockstep runs can be replayed (the arrival times of a \
             realtime run's commands are not recorded exactly)",
            path.display(),
            scenario.run.mode
        );
    }
    let mut plant = plant_server::server::build_plant(&scenario)?;
    let info = plant.info().clone();
    let mut sensors = Sensors::new(&scenario.plant, scenario.run.seed);
    let period = runtime::clock::period_ns(scenario.run.rate_hz);
    let virtual_latency_ns = (scenario.run.virtual_latency_us * 1000.0).round() as u64;
    let owned: BTreeMap<u32, u32> = scenario
        .controllers
        .iter()
        .map(|c| (c.id, c.drive_mask()))
        .collect();
    let mut commands: BTreeMap<u64, Vec<&CommandRecord>> = BTreeMap::new();
    for c in &rec.commands {
        commands.entry(c.sample_seq).or_default().push(c);
    }
    let telemetry: BTreeMap<u64, &TelemetryRecord> =
        rec.telemetry.iter().map(|t| (t.seq, t)).collect();

    let mut applied = DriveVoltages::default();
    let mut cycles = 0u64;
    let mismatch = |cycles: u64, message: String| ReplayOutcome {
        file: path.display().to_string(),
        cycles,
        identical: false,
        first_mismatch: Some(message),
    };
    for (expected_seq, sample) in rec.samples.iter().enumerate() {
        let seq = sample.seq;
        if seq != expected_seq as u64 {
            return Ok(mismatch(
                cycles,
                format!("sample {expected_seq} is missing from the recording"),
            ));
        }
        let Some(tel) = telemetry.get(&seq) else {
            return Ok(mismatch(
                cycles,
                format!("telemetry {seq} is missing from the recording"),
            ));
        };
        let m = match sensors.measure(plant.as_ref()) {
            Ok(m) => m,
            Err(e) => return Ok(mismatch(cycles, format!("cycle {seq}: {e}"))),
        };
        let n_enc = info.n_encoders;
        let n_drives = info.n_drives;
        if m.encoder_counts[..n_enc] != sample.encoder_counts[..] {
            return Ok(mismatch(
                cycles,
                format!(
                    "cycle {seq}: encoder counts {:?}, recorded {:?}",
                    &m.encoder_counts[..n_enc],
                    sample.encoder_counts
                ),
            ));
        }
        if !same_bits(&m.current_d_a[..n_drives], &sample.current_d_a)
            || !same_bits(&m.current_q_a[..n_drives], &sample.current_q_a)
        {
            return Ok(mismatch(
                cycles,
                format!(
                    "cycle {seq}: currents d {:?} q {:?}, recorded d {:?} q {:?}",
                    &m.current_d_a[..n_drives],
                    &m.current_q_a[..n_drives],
                    sample.current_d_a,
                    sample.current_q_a
                ),
            ));
        }
        if !same_bits(plant.state(), &tel.state) {
            return Ok(mismatch(
                cycles,
                format!(
                    "cycle {seq}: state {:?}, recorded {:?}",
                    plant.state(),
                    tel.state
                ),
            ));
        }
        if tel.flags & wire::TELEMETRY_FAULT != 0 {
            // The plant stops in the fault cycle without integrating it.
            cycles += 1;
            break;
        }
        // Arrivals of this cycle, as the lockstep plant-server sees them: every valid command
        // answering this sample, at the virtual latency. Their drive masks are disjoint, so
        // their order does not matter.
        let mut arrivals: Vec<(u32, [f64; MAX_DRIVES], [f64; MAX_DRIVES])> = Vec::new();
        for c in commands.get(&seq).into_iter().flatten() {
            let cmd = c.to_wire();
            let owned_mask = owned.get(&cmd.controller_id).copied().unwrap_or(0);
            if cmd.validate(owned_mask, n_drives).is_ok() {
                arrivals.push((cmd.drive_mask, cmd.ud_v, cmd.uq_v));
            }
        }
        let mut t_ns = 0u64;
        let mut clipped = false;
        for (mask, ud_v, uq_v) in &arrivals {
            let at = virtual_latency_ns.min(period);
            if at > t_ns {
                let mut v = applied;
                clipped |= saturate(&mut v, n_drives, scenario.plant.bus_voltage_v);
                plant.advance(&v, (at - t_ns) as f64 * 1e-9);
                t_ns = at;
            }
            for d in 0..MAX_DRIVES {
                if mask & (1 << d) != 0 {
                    applied.ud_v[d] = ud_v[d];
                    applied.uq_v[d] = uq_v[d];
                }
            }
        }
        let mut v = applied;
        clipped |= saturate(&mut v, n_drives, scenario.plant.bus_voltage_v);
        if period > t_ns {
            plant.advance(&v, (period - t_ns) as f64 * 1e-9);
        }
        if !same_bits(&v.ud_v[..n_drives], &tel.applied_ud_v)
            || !same_bits(&v.uq_v[..n_drives], &tel.applied_uq_v)
        {
            return Ok(mismatch(
                cycles,
                format!(
                    "cycle {seq}: applied ud {:?} uq {:?}, recorded ud {:?} uq {:?}",
                    &v.ud_v[..n_drives],
                    &v.uq_v[..n_drives],
                    tel.applied_ud_v,
                    tel.applied_uq_v
                ),
            ));
        }
        let recorded_clipped = tel.flags & wire::TELEMETRY_SATURATED != 0;
        if clipped != recorded_clipped {
            return Ok(mismatch(
                cycles,
                format!("cycle {seq}: saturation {clipped}, recorded {recorded_clipped}"),
            ));
        }
        cycles += 1;
    }
    if rec.samples.is_empty() {
        bail!("{} has no samples", path.display());
    }
    Ok(ReplayOutcome {
        file: path.display().to_string(),
        cycles,
        identical: true,
        first_mismatch: None,
    })
}

/// `hil replay`: exit code 0 if the re-run reproduces the recording bit for bit, 1 if not.
pub fn replay(args: &ReplayArgs) -> anyhow::Result<i32> {
    let rec = load(&args.file)?;
    let outcome = replay_recording(&args.file, &rec)?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&outcome)?);
    } else if outcome.identical {
        println!(
            "replay: {} cycles of {} reproduced bit for bit",
            outcome.cycles, outcome.file
        );
    } else {
        println!(
            "replay: {} differs: {}",
            outcome.file,
            outcome.first_mismatch.as_deref().unwrap_or("?")
        );
    }
    Ok(if outcome.identical { 0 } else { 1 })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A lockstep run of the default scenario in which every controller commands a constant
    /// 1 V on its drives, written down independently of `replay_recording`: the previous
    /// voltages until the virtual latency, the new ones for the rest of the cycle.
    fn constant_voltage_recording(n_cycles: u64) -> Recording {
        let scenario = Scenario::default_scenario();
        let mut plant = plant_server::server::build_plant(&scenario).unwrap();
        let info = plant.info().clone();
        let (n_enc, n_drives) = (info.n_encoders, info.n_drives);
        let mut sensors = Sensors::new(&scenario.plant, scenario.run.seed);
        let period = runtime::clock::period_ns(scenario.run.rate_hz);
        let latency = ((scenario.run.virtual_latency_us * 1000.0).round() as u64).min(period);
        let mut commanded = DriveVoltages::default();
        for d in 0..n_drives {
            commanded.uq_v[d] = 1.0;
        }
        let mut rec = Recording {
            scenario: Some(scenario.to_toml()),
            ..Recording::default()
        };
        let mut previous = DriveVoltages::default();
        for seq in 0..n_cycles {
            let m = sensors.measure(plant.as_ref()).unwrap();
            rec.samples.push(SampleRecord {
                seq,
                sim_time_ns: seq * period,
                publish_ns: 0,
                encoder_counts: m.encoder_counts[..n_enc].to_vec(),
                current_d_a: m.current_d_a[..n_drives].to_vec(),
                current_q_a: m.current_q_a[..n_drives].to_vec(),
                status: 0,
                fault: false,
                saturated: false,
                prev_deadline_missed: false,
            });
            rec.telemetry.push(TelemetryRecord {
                seq,
                sim_time_ns: seq * period,
                sample_publish_ns: 0,
                command_arrival_ns: 0,
                controller_rx_ns: 0,
                controller_tx_ns: 0,
                tick_lateness_ns: 0,
                state: plant.state().to_vec(),
                position_m: vec![0.0; n_enc],
                reference_m: vec![0.0; n_enc],
                applied_ud_v: commanded.ud_v[..n_drives].to_vec(),
                applied_uq_v: commanded.uq_v[..n_drives].to_vec(),
                flags: 0,
            });
            for c in &scenario.controllers {
                let mut ud_v = vec![0.0; MAX_DRIVES];
                let mut uq_v = vec![0.0; MAX_DRIVES];
                for &d in &c.drives {
                    ud_v[d] = commanded.ud_v[d];
                    uq_v[d] = commanded.uq_v[d];
                }
                rec.commands.push(CommandRecord {
                    sample_seq: seq,
                    controller_id: c.id,
                    drive_mask: c.drive_mask(),
                    rx_ns: 0,
                    tx_ns: 0,
                    compute_ns: 0,
                    ud_v,
                    uq_v,
                    reference_m: vec![f64::NAN; wire::MAX_ENCODERS],
                });
            }
            if latency > 0 {
                plant.advance(&previous, latency as f64 * 1e-9);
            }
            if period > latency {
                plant.advance(&commanded, (period - latency) as f64 * 1e-9);
            }
            previous = commanded;
        }
        rec
    }

    #[test]
    fn replay_reproduces_a_recording_and_finds_a_one_ulp_difference_in_a_current() {
        let path = Path::new("synthetic.mcap");
        let mut rec = constant_voltage_recording(50);
        let outcome = replay_recording(path, &rec).unwrap();
        assert!(outcome.identical, "{:?}", outcome.first_mismatch);
        assert_eq!(outcome.cycles, 50);
        // The plant moved, so the comparison covers more than a state at rest.
        assert_ne!(rec.telemetry[49].state, rec.telemetry[0].state);

        let current = &mut rec.samples[37].current_q_a[1];
        *current = f64::from_bits(current.to_bits() + 1);
        let outcome = replay_recording(path, &rec).unwrap();
        assert!(!outcome.identical);
        assert_eq!(outcome.cycles, 37);
        let mismatch = outcome.first_mismatch.unwrap();
        assert!(mismatch.starts_with("cycle 37: currents"), "{mismatch}");
    }

    #[test]
    fn a_missing_cycle_is_a_sequence_gap() {
        assert_eq!(gaps([0, 1, 2, 3].into_iter()), 0);
        assert_eq!(gaps([0, 1, 4, 5].into_iter()), 2);
        assert_eq!(gaps([2, 3].into_iter()), 2);
    }
}
