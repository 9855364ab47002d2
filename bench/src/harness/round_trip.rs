//! The measuring loop every benchmark shares ([`record_round_trips`]) and the Sample ->
//! Command ping-pong over an [`Endpoint`] on both sides ([`ping_pong`], [`pong`]).

use anyhow::bail;
use runtime::clock::{monotonic_ns, process_cpu_ns};
use runtime::stats::{LatencyHistogram, Percentiles};
use runtime::wire::{Command, Sample, SAMPLE_END_OF_RUN};

use super::endpoint::Endpoint;
use super::peer::{serve, Answering, Peer};

/// What the measuring process saw of the recorded round trips.
pub(crate) struct Recorded {
    /// Every recorded round trip.
    pub(crate) histogram: LatencyHistogram,
    /// This process's CPU time over the recorded round trips [ns].
    pub(crate) cpu_ns: u64,
    /// Wall time of the recorded round trips [ns].
    pub(crate) wall_ns: u64,
}

/// Runs `warmup + iterations` round trips one after the other, `round_trip(seq, start_ns)`
/// each, and records the last `iterations`: the time each took, and this process's CPU and
/// wall time over them. Allocates nothing per round trip.
pub(crate) fn record_round_trips(
    warmup: u64,
    iterations: u64,
    mut round_trip: impl FnMut(u64, u64) -> anyhow::Result<()>,
) -> anyhow::Result<Recorded> {
    let mut histogram = LatencyHistogram::new();
    let (mut cpu_start_ns, mut wall_start_ns) = (0, 0);
    for seq in 0..warmup + iterations {
        if seq == warmup {
            cpu_start_ns = process_cpu_ns();
            wall_start_ns = monotonic_ns();
        }
        let start_ns = monotonic_ns();
        round_trip(seq, start_ns)?;
        if seq >= warmup {
            histogram.record((monotonic_ns() - start_ns) as i64);
        }
    }
    let wall_ns = monotonic_ns() - wall_start_ns;
    let cpu_ns = process_cpu_ns() - cpu_start_ns;
    Ok(Recorded {
        histogram,
        cpu_ns,
        wall_ns,
    })
}

/// What one row measured, with the peers' CPU time.
pub(crate) struct Measured {
    /// Every recorded round trip.
    pub(crate) histogram: LatencyHistogram,
    pub(crate) cpu_parent_ns: u64,
    /// CPU time of all peers over the recorded round trips [ns].
    pub(crate) cpu_peer_ns: u64,
    pub(crate) wall_ns: u64,
}

impl Measured {
    /// Adds the peers' CPU time to what the measuring process recorded.
    pub(crate) fn new(recorded: Recorded, cpu_peer_ns: u64) -> Self {
        Self {
            histogram: recorded.histogram,
            cpu_parent_ns: recorded.cpu_ns,
            cpu_peer_ns,
            wall_ns: recorded.wall_ns,
        }
    }

    /// Percentiles of the recorded round trips.
    pub(crate) fn round_trip(&self) -> Percentiles {
        self.histogram.summary()
    }

    /// CPU time of every process over the recorded round trips [ns].
    pub(crate) fn cpu_ns(&self) -> u64 {
        self.cpu_parent_ns + self.cpu_peer_ns
    }
}

/// Sends `warmup + iterations` Samples one at a time to `peers` that each answer every
/// Sample with a Command ([`pong`]); a round trip ends with the last answer. Records the
/// last `iterations` round trips, then sends the end-of-run Sample and reads every peer's
/// CPU time (the peers are still to be finished).
pub(crate) fn ping_pong<E: Endpoint<Sample, Command>>(
    endpoint: &mut E,
    peers: &mut [Peer],
    warmup: u64,
    iterations: u64,
) -> anyhow::Result<Measured> {
    let n_peers = peers.len();
    let mut sample = Sample {
        n_encoders: 2,
        n_drives: 2,
        ..Sample::default()
    };
    let recorded = record_round_trips(warmup, iterations, |seq, start_ns| {
        sample.seq = seq;
        sample.publish_ns = start_ns;
        endpoint.send(&sample)?;
        let mut n_answers = 0;
        while n_answers < n_peers {
            let command = endpoint.receive()?;
            match command.sample_seq.cmp(&seq) {
                std::cmp::Ordering::Equal => n_answers += 1,
                std::cmp::Ordering::Greater => bail!(
                    "got an answer to sample {} before sending it",
                    command.sample_seq
                ),
                // A late answer to an earlier sample.
                std::cmp::Ordering::Less => {}
            }
        }
        Ok(())
    })?;
    sample.seq = warmup + iterations;
    sample.status = SAMPLE_END_OF_RUN;
    endpoint.send(&sample)?;
    let mut cpu_peer_ns = 0;
    for peer in peers {
        cpu_peer_ns += peer.cpu_ns()?;
    }
    Ok(Measured::new(recorded, cpu_peer_ns))
}

/// An [`Endpoint`] answering each Sample with a Command of the same sequence number.
struct CommandAnswers<E> {
    endpoint: E,
    command: Command,
}

impl<E: Endpoint<Command, Sample>> Answering for CommandAnswers<E> {
    fn next(&mut self) -> anyhow::Result<Option<u64>> {
        let sample = self.endpoint.receive()?;
        Ok((sample.status & SAMPLE_END_OF_RUN == 0).then_some(sample.seq))
    }

    fn answer(&mut self, seq: u64) -> anyhow::Result<()> {
        self.command.sample_seq = seq;
        self.endpoint.send(&self.command)
    }
}

/// The peer's side of [`ping_pong`]: says `ready {info}`, answers every Sample with a
/// Command until the end-of-run Sample, then reports its CPU time.
pub(crate) fn pong<E: Endpoint<Command, Sample>>(
    endpoint: E,
    warmup: u64,
    info: &str,
) -> anyhow::Result<i32> {
    let mut answers = CommandAnswers {
        endpoint,
        command: Command {
            controller_id: 1,
            drive_mask: 0b11,
            ..Command::default()
        },
    };
    serve(&mut answers, warmup, info)
}
