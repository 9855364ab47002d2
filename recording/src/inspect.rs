//! `hil inspect`: the summary of a recording (duration, messages per channel, sequence gaps,
//! deadline misses, latency percentiles), or the messages of one topic as JSON lines.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use anyhow::bail;
use runtime::stats::{LatencyHistogram, Percentiles};
use runtime::wire;
use serde::Serialize;

use crate::format::{
    event_kind, TOPIC_COMMAND, TOPIC_EVENTS, TOPIC_LATENCY, TOPIC_SAMPLE, TOPIC_TELEMETRY,
};
use crate::reader::Recording;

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
    /// Whether the file is whole (summary, index and every CRC checked), or how much of a
    /// cut-off file was recovered.
    pub integrity: crate::reader::Integrity,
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

/// The summary of a recording.
pub fn inspection(path: &Path, rec: &Recording) -> Inspection {
    let flagged = |flag: u32| rec.telemetry.iter().filter(move |t| t.flags & flag != 0);
    let flag_count = |flag: u32| flagged(flag).count() as u64;
    let flagged_cycles = |flag: u32| flagged(flag).map(|t| t.seq).collect::<BTreeSet<u64>>();
    let miss_cycles = flagged_cycles(wire::TELEMETRY_DEADLINE_MISS);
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
    // The cycle answered before the realtime clock started counts in no timing figure.
    let off_clock = flagged_cycles(wire::TELEMETRY_CLOCK_START);
    let mut histograms: [LatencyHistogram; 5] = Default::default();
    for l in rec.latency.iter().filter(|l| !off_clock.contains(&l.seq)) {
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
        end_of_run: rec.events.iter().any(|e| e.kind == event_kind::END_OF_RUN),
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
        integrity: rec.integrity.clone(),
    }
}

/// `hil inspect`: prints the summary (or the messages of one topic); exit code 0.
pub fn inspect(args: &InspectArgs) -> anyhow::Result<i32> {
    let rec = crate::reader::load(&args.file)?;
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
    let integrity = &summary.integrity;
    match &integrity.cut_off {
        None => println!(
            "  file          complete: {} bytes, {} chunks, every CRC checked",
            integrity.file_bytes, integrity.chunks
        ),
        Some(why) => println!(
            "  file          CUT OFF: {why}; recovered {} messages in {} complete chunks of {} bytes",
            integrity.messages, integrity.chunks, integrity.file_bytes
        ),
    }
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_missing_cycle_is_a_sequence_gap() {
        assert_eq!(gaps([0, 1, 2, 3].into_iter()), 0);
        assert_eq!(gaps([0, 1, 4, 5].into_iter()), 2);
        assert_eq!(gaps([2, 3].into_iter()), 2);
    }
}
