//! The recorder process (`hil record`): a subscriber that writes every Sample, Command and
//! Telemetry of a plant instance to an MCAP file Foxglove can open, and checks that nothing
//! was lost.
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
use std::path::PathBuf;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use anyhow::Context;
use runtime::iceoryx2::prelude::ipc;
use runtime::ipc::{HilServices, Receiver};
use runtime::scenario::Scenario;
use runtime::wire::{self, Command, RecorderProgress, Sample, Telemetry};

use crate::format::{
    end_of_run_event, event_kind, telemetry_events, CommandRecord, EventRecord, LatencyRecord,
    SampleRecord, TelemetryRecord, TopicCount, TOPIC_COMMAND, TOPIC_EVENTS, TOPIC_LATENCY,
    TOPIC_SAMPLE, TOPIC_TELEMETRY,
};
use crate::writer::Writer;

/// `hil record` arguments.
#[derive(Debug, Clone, PartialEq, Eq, clap::Args)]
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

impl RecordArgs {
    /// The command line that starts a recorder with these arguments (what follows
    /// `hil record`), for the launcher.
    pub fn to_args(&self) -> Vec<String> {
        runtime::process::Argv::new()
            .value("instance", &self.instance)
            .value("out", self.out.display())
            .option("scenario", self.scenario.as_ref().map(|p| p.display()))
            .finish()
    }
}

/// Sleep between polls when all buffers are empty: short against the 8192-message buffers
/// (0.8 s at 10 kHz), long enough not to take a core from the plant.
const POLL_SLEEP: Duration = Duration::from_micros(200);
/// After the end-of-run sample, the recorder keeps draining until no message came for this
/// long (late commands of a realtime run).
const QUIET_AFTER_END: Duration = Duration::from_millis(50);
/// Messages taken from one topic per polling round.
const MAX_PER_ROUND: usize = 1024;
/// Rounds the writer may be behind (each at most 3 x [`MAX_PER_ROUND`] messages, about 1 MB):
/// the recorder's memory is bounded; beyond it the drain waits, and so does a lockstep plant.
const QUEUE_BATCHES: usize = 8;
/// How often the recorder tells the plant its progress when nothing new came.
const PROGRESS_PERIOD: Duration = Duration::from_millis(10);
/// After SIGINT/SIGTERM, how long the recorder keeps taking what the plant still publishes
/// (its end-of-run sample) before it closes the file.
const STOP_DRAIN: Duration = Duration::from_secs(2);
/// Sequence gaps logged one per line; further ones are counted in the final line.
const MAX_LOGGED_GAPS: u64 = 10;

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
    /// Sequence gaps seen (the first [`MAX_LOGGED_GAPS`] are logged).
    n_gaps: u64,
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
    runtime::names::validate_instance(&args.instance)
        .map_err(|m| anyhow::anyhow!("--instance: {m}"))?;
    let result = record(&args);
    runtime::ipc::leave_instance(&args.instance);
    result
}

fn record(args: &RecordArgs) -> anyhow::Result<i32> {
    let stop = runtime::signals::install_stop_flag();
    let scenario_text = match &args.scenario {
        Some(path) => {
            let text = runtime::scenario::read_limited(path, runtime::scenario::MAX_SCENARIO_BYTES)
                .with_context(|| format!("cannot read scenario {}", path.display()))?;
            Scenario::parse(&text, &path.display().to_string())?;
            Some(text)
        }
        None => None,
    };
    let mut out = Writer::create(&args.out)?;
    if let Some(text) = &scenario_text {
        out.attach_scenario(text)?;
    }
    let scenario = scenario_text
        .as_deref()
        .map(|text| Scenario::parse(text, "scenario"))
        .transpose()?;

    let node = runtime::ipc::create_node::<ipc::Service>(&args.instance, "recorder")?;
    let startup_s = scenario.as_ref().map_or(20.0, |s| s.run.startup_timeout_s);
    let services = HilServices::<ipc::Service>::open(
        &node,
        &args.instance,
        Duration::from_secs_f64(startup_s),
    )?;
    let (sample_rx, command_rx, telemetry_rx) = services.recorder_subscribers()?;
    let mut progress_tx = services.progress_publisher()?;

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
    // stream. The queue to the writer is bounded (memory stays flat); when it is full the
    // drain stops, the progress the lockstep plant waits for stops with it, and the plant
    // waits instead of overflowing our shared-memory buffers.
    let (queue_tx, queue_rx) = std::sync::mpsc::sync_channel::<Vec<Received>>(QUEUE_BATCHES);
    let writer = std::thread::Builder::new()
        .name("recorder-writer".to_string())
        .spawn(move || -> anyhow::Result<(Writer, Tracker)> {
            for batch in queue_rx {
                for received in batch {
                    match received {
                        Received::Sample(s) => on_sample(&mut out, &mut tracker, &s)?,
                        Received::Command(c) => on_command(&mut out, &mut tracker, &c)?,
                        Received::Telemetry(t) => on_telemetry(&mut out, &mut tracker, &t)?,
                    }
                }
            }
            Ok((out, tracker))
        })
        .context("cannot start the recorder's writer thread")?;

    let mut progress = RecorderProgress {
        telemetry_taken: 0,
        pid: std::process::id(),
        reserved: 0,
    };
    let mut pending: Option<Vec<Received>> = None;
    let mut drain = Drain::default();
    let mut last_progress_at: Option<Instant> = None;
    let mut last_message_at = Instant::now();
    let mut stopped_at: Option<Instant> = None;
    let stopped_by_signal = loop {
        if stop.load(Ordering::Relaxed) {
            stopped_at.get_or_insert_with(Instant::now);
        }
        let batch = match pending.take() {
            Some(batch) => batch,
            None => drain.round(&sample_rx, &command_rx, &telemetry_rx)?,
        };
        let n_received = batch.len();
        let taken = drain.telemetry_taken;
        if n_received > 0 {
            match queue_tx.try_send(batch) {
                Ok(()) => progress.telemetry_taken = taken,
                Err(std::sync::mpsc::TrySendError::Full(batch)) => pending = Some(batch),
                // The writer stopped on an error; its result says which.
                Err(std::sync::mpsc::TrySendError::Disconnected(_)) => break false,
            }
            last_message_at = Instant::now();
        }
        // Progress after every hand-off, and every 10 ms anyway (a plant that started after
        // our last one still learns where we are).
        if last_progress_at.is_none_or(|at| at.elapsed() > PROGRESS_PERIOD) || n_received > 0 {
            progress_tx.send(&progress, 1)?;
            last_progress_at = Some(Instant::now());
        }
        if n_received == 0 || pending.is_some() {
            let quiet = last_message_at.elapsed() > QUIET_AFTER_END;
            if drain.end_of_run_seen && quiet && pending.is_none() {
                break false;
            }
            // Stopped by a signal: the plant ends its run too (it sends the end-of-run
            // sample); keep taking what it publishes for a while, then close the file.
            if stopped_at.is_some_and(|at| at.elapsed() > STOP_DRAIN) && pending.is_none() {
                break !drain.end_of_run_seen;
            }
            std::thread::sleep(POLL_SLEEP);
        }
    };
    drop(queue_tx);
    let (out, tracker) = writer
        .join()
        .map_err(|_| anyhow::anyhow!("the recorder's writer thread panicked"))??;
    finish(out, tracker, stopped_by_signal)
}

/// What the drain has taken out of shared memory.
#[derive(Default)]
struct Drain {
    end_of_run_seen: bool,
    /// The next telemetry sequence number (what the plant's back-pressure compares with).
    telemetry_taken: u64,
}

impl Drain {
    /// Takes up to [`MAX_PER_ROUND`] messages of each topic. Commands first, then samples:
    /// a command was sent after the sample it answers, so the writer sees that sample (and
    /// learns the period) first; per topic at most a round, so no topic waits for another.
    fn round(
        &mut self,
        sample_rx: &Receiver<ipc::Service, Sample>,
        command_rx: &Receiver<ipc::Service, Command>,
        telemetry_rx: &Receiver<ipc::Service, Telemetry>,
    ) -> anyhow::Result<Vec<Received>> {
        let mut commands = Vec::new();
        while commands.len() < MAX_PER_ROUND {
            let Some(c) = command_rx.try_receive()? else {
                break;
            };
            commands.push(Received::Command(c));
        }
        let mut round = Vec::with_capacity(commands.len() + 2 * MAX_PER_ROUND);
        for _ in 0..MAX_PER_ROUND {
            let Some(s) = sample_rx.try_receive()? else {
                break;
            };
            self.end_of_run_seen |= s.status & wire::SAMPLE_END_OF_RUN != 0;
            round.push(Received::Sample(s));
        }
        round.extend(commands);
        for _ in 0..MAX_PER_ROUND {
            let Some(t) = telemetry_rx.try_receive()? else {
                break;
            };
            self.telemetry_taken = self.telemetry_taken.max(t.seq + 1);
            round.push(Received::Telemetry(t));
        }
        Ok(round)
    }
}

/// A message taken out of shared memory, on its way to the writer thread.
enum Received {
    Sample(Sample),
    Command(Command),
    Telemetry(Telemetry),
}

/// Checks that `seq` is the next message of `topic`: a gap counts its messages as lost and
/// is written as a `sequence_gap` event at `(log time, publish time)`.
fn check_sequence(
    out: &mut Writer,
    topic: &'static str,
    (next_seq, count, n_gaps): (&mut u64, &mut TopicCount, &mut u64),
    seq: u64,
    (log_time_ns, publish_time_ns): (u64, u64),
) -> anyhow::Result<()> {
    if seq != *next_seq {
        let lost = seq.saturating_sub(*next_seq);
        count.lost += lost;
        let message = format!("{topic}: expected seq {next_seq}, got {seq} ({lost} lost)");
        *n_gaps += 1;
        if *n_gaps <= MAX_LOGGED_GAPS {
            eprintln!("recorder: {message}");
        }
        let event = EventRecord {
            seq,
            kind: event_kind::SEQUENCE_GAP.to_string(),
            message,
        };
        out.write(TOPIC_EVENTS, log_time_ns, publish_time_ns, &event)?;
    }
    *next_seq = seq + 1;
    Ok(())
}

fn on_sample(out: &mut Writer, tracker: &mut Tracker, s: &Sample) -> anyhow::Result<()> {
    if tracker.period_ns.is_none() && s.seq > 0 {
        tracker.period_ns = Some(s.sim_time_ns / s.seq);
    }
    let at = (s.sim_time_ns, s.publish_ns);
    let state = (
        &mut tracker.next_sample_seq,
        &mut tracker.samples,
        &mut tracker.n_gaps,
    );
    check_sequence(out, TOPIC_SAMPLE, state, s.seq, at)?;
    if s.status & wire::SAMPLE_END_OF_RUN != 0 {
        // Not a cycle: it only tells the controllers (and us) that the run is over.
        tracker.end_of_run_seq = Some(s.seq);
        let event = end_of_run_event(s);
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

fn on_command(out: &mut Writer, tracker: &mut Tracker, c: &Command) -> anyhow::Result<()> {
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

fn on_telemetry(out: &mut Writer, tracker: &mut Tracker, t: &Telemetry) -> anyhow::Result<()> {
    let at = (t.sim_time_ns, t.sample_publish_ns);
    let state = (
        &mut tracker.next_telemetry_seq,
        &mut tracker.telemetry,
        &mut tracker.n_gaps,
    );
    check_sequence(out, TOPIC_TELEMETRY, state, t.seq, at)?;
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
    for event in telemetry_events(t) {
        out.write(TOPIC_EVENTS, log_time, publish_time, &event)?;
    }
    Ok(())
}

/// Writes the counts, closes the file and prints `recorded N/N, lost L` per topic.
fn finish(out: Writer, mut tracker: Tracker, stopped_by_signal: bool) -> anyhow::Result<i32> {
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
    out.finish(metadata)?;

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
    if tracker.n_gaps > MAX_LOGGED_GAPS {
        eprintln!(
            "recorder: {} sequence gaps in all ({} logged)",
            tracker.n_gaps, MAX_LOGGED_GAPS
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

    #[test]
    fn recorder_counts_a_sequence_gap_as_lost_and_exits_non_zero() {
        let path = std::env::temp_dir().join(format!("rec-gap-{}.mcap", std::process::id()));
        let mut out = Writer::create(&path).unwrap();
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
        assert_eq!(finish(out, tracker, false).unwrap(), 1);
        let _ = std::fs::remove_file(&path);
    }
}
