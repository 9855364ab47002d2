//! `hil bench breakdown`: where a Sample/Command round trip goes, step by step, for
//! iceoryx2 publish-subscribe, the blackboard, our boards (the control path: values in
//! lanes) and the seqlock baseline, with CLOCK_MONOTONIC stamps around
//! each call (about 20 ns each, subtracted as the cost of an empty stamp pair).
//!
//! The two sides are two threads of one process pinned to CPU 0 and 1 (the same shared
//! memory and the same cache-line traffic between cores as two processes; one process
//! keeps the stamps in one place). The ping side stamps loan, write, send, the wait for the
//! answer (which contains the pong side's whole turn and both crossings), and the release
//! of the received sample; the pong side stamps its own steps. Each row is the median.

use std::sync::atomic::{AtomicBool, Ordering};

use anyhow::{anyhow, Context};
use runtime::clock::monotonic_ns;
use runtime::iceoryx2::prelude::*;
use runtime::iceoryx2::service::ipc;
use runtime::stats::LatencyHistogram;
use runtime::wire::{Command, Sample};
use serde::Serialize;

use crate::harness::table::MarkdownTable;

/// `hil bench breakdown` arguments.
#[derive(Debug, Clone, clap::Args)]
pub struct BreakdownArgs {
    /// Round trips measured (after as many again to warm up).
    #[arg(long, default_value_t = 20_000)]
    pub iterations: u64,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
}

/// The median of each step [ns].
#[derive(Debug, Clone, Serialize)]
struct Steps {
    transport: &'static str,
    /// (step, median ns).
    steps: Vec<(&'static str, u64)>,
}

#[derive(Debug, Clone, Serialize)]
struct BreakdownTable {
    stamp_cost_ns: u64,
    rows: Vec<Steps>,
}

/// Records step durations: `mark` closes the current step.
struct Stamps {
    names: &'static [&'static str],
    histograms: Vec<LatencyHistogram>,
    last_ns: u64,
    step: usize,
}

impl Stamps {
    fn new(names: &'static [&'static str]) -> Self {
        Self {
            names,
            histograms: names.iter().map(|_| LatencyHistogram::new()).collect(),
            last_ns: 0,
            step: 0,
        }
    }

    fn start(&mut self) {
        self.step = 0;
        self.last_ns = monotonic_ns();
    }

    fn mark(&mut self, record: bool) {
        let now = monotonic_ns();
        if record {
            self.histograms[self.step].record((now - self.last_ns) as i64);
        }
        self.step += 1;
        self.last_ns = monotonic_ns();
    }

    fn medians(&self, stamp_ns: u64) -> Vec<(&'static str, u64)> {
        self.names
            .iter()
            .zip(&self.histograms)
            .map(|(name, h)| (*name, h.summary().p50.saturating_sub(stamp_ns)))
            .collect()
    }
}

const PING_STEPS: &[&str] = &[
    "ping: loan",
    "ping: write 128 B",
    "ping: send",
    "ping: wait for the answer (pong turn + 2 crossings)",
    "ping: read and release",
];
const PONG_STEPS: &[&str] = &[
    "pong: read and release",
    "pong: loan",
    "pong: write 128 B",
    "pong: send",
];
const BB_PING_STEPS: &[&str] = &[
    "ping: write 128 B (update)",
    "ping: wait for the answer (pong turn + 2 crossings)",
    "ping: read 128 B",
];
const BB_PONG_STEPS: &[&str] = &["pong: read 128 B", "pong: write 128 B (update)"];
const BOARD_PING_STEPS: &[&str] = &[
    "ping: post (lane write, post count, notify)",
    "ping: wait for the answer (pong turn + 2 crossings), take included",
];
const BOARD_PONG_STEPS: &[&str] = &["pong: post (lane write, post count, notify)"];
const SEQLOCK_PING_STEPS: &[&str] = &[
    "ping: write 128 B",
    "ping: wait for the answer (pong turn + 2 crossings), read included",
];
const SEQLOCK_PONG_STEPS: &[&str] = &["pong: write 128 B"];

/// The rows of one path: the ping side's steps, then the pong side's.
fn both_sides(
    transport: &'static str,
    ping: &Stamps,
    stamp_ns: u64,
    pong: Vec<(&'static str, u64)>,
) -> Vec<Steps> {
    vec![
        Steps {
            transport,
            steps: ping.medians(stamp_ns),
        },
        Steps {
            transport,
            steps: pong,
        },
    ]
}

fn pin(cpu: usize) {
    // Best effort: unpinned the figures are noisier, not wrong.
    let _ = runtime::clock::pin_to_cpu(cpu);
}

/// Cost of an empty stamp pair [ns] (median).
fn stamp_cost_ns() -> u64 {
    let mut h = LatencyHistogram::new();
    for _ in 0..10_000 {
        let a = monotonic_ns();
        let b = monotonic_ns();
        h.record((b - a) as i64);
    }
    h.summary().p50
}

fn service_name(text: &str) -> anyhow::Result<ServiceName> {
    ServiceName::new(text).map_err(|e| anyhow!("invalid service name {text:?}: {e:?}"))
}

fn pubsub(iterations: u64, stamp_ns: u64) -> anyhow::Result<Vec<Steps>> {
    let instance = runtime::names::unique_instance("breakdown");
    let node = runtime::ipc::create_node::<ipc::Service>(&instance, "breakdown")?;
    let ping_service = node
        .service_builder(&service_name("b/sample")?)
        .publish_subscribe::<Sample>()
        .create()
        .map_err(|e| anyhow!("{e:?}"))?;
    let pong_service = node
        .service_builder(&service_name("b/command")?)
        .publish_subscribe::<Command>()
        .create()
        .map_err(|e| anyhow!("{e:?}"))?;
    let total = 2 * iterations;
    let ready = AtomicBool::new(false);
    let result = std::thread::scope(|scope| -> anyhow::Result<Vec<Steps>> {
        let pong = scope.spawn(|| -> anyhow::Result<Vec<(&'static str, u64)>> {
            pin(1);
            let subscriber = ping_service
                .subscriber_builder()
                .create()
                .map_err(|e| anyhow!("{e:?}"))?;
            let publisher = pong_service
                .publisher_builder()
                .create()
                .map_err(|e| anyhow!("{e:?}"))?;
            ready.store(true, Ordering::Release);
            let mut stamps = Stamps::new(PONG_STEPS);
            for k in 0..total {
                let sample = loop {
                    if let Some(s) = subscriber.receive().map_err(|e| anyhow!("{e:?}"))? {
                        break s;
                    }
                    std::hint::spin_loop();
                };
                let record = k >= iterations;
                stamps.start();
                let seq = sample.payload().seq;
                drop(sample);
                stamps.mark(record);
                let loan = publisher.loan_uninit().map_err(|e| anyhow!("{e:?}"))?;
                stamps.mark(record);
                let written = loan.write_payload(Command {
                    sample_seq: seq,
                    ..Command::default()
                });
                stamps.mark(record);
                written.send().map_err(|e| anyhow!("{e:?}"))?;
                stamps.mark(record);
            }
            Ok(stamps.medians(stamp_ns))
        });
        pin(0);
        let publisher = ping_service
            .publisher_builder()
            .create()
            .map_err(|e| anyhow!("{e:?}"))?;
        let subscriber = pong_service
            .subscriber_builder()
            .create()
            .map_err(|e| anyhow!("{e:?}"))?;
        while !ready.load(Ordering::Acquire) {
            std::hint::spin_loop();
        }
        let mut stamps = Stamps::new(PING_STEPS);
        for k in 0..total {
            let record = k >= iterations;
            stamps.start();
            let loan = publisher.loan_uninit().map_err(|e| anyhow!("{e:?}"))?;
            stamps.mark(record);
            let written = loan.write_payload(Sample {
                seq: k,
                ..Sample::default()
            });
            stamps.mark(record);
            written.send().map_err(|e| anyhow!("{e:?}"))?;
            stamps.mark(record);
            let answer = loop {
                if let Some(c) = subscriber.receive().map_err(|e| anyhow!("{e:?}"))? {
                    break c;
                }
                std::hint::spin_loop();
            };
            stamps.mark(record);
            let _ = answer.payload().sample_seq;
            drop(answer);
            stamps.mark(record);
        }
        let pong = pong
            .join()
            .map_err(|_| anyhow!("the pong thread panicked"))??;
        Ok(both_sides(
            "iceoryx2 publish-subscribe",
            &stamps,
            stamp_ns,
            pong,
        ))
    });
    let _ = runtime::ipc::cleanup_instance(&instance);
    result
}

fn blackboard(iterations: u64, stamp_ns: u64) -> anyhow::Result<Vec<Steps>> {
    let instance = runtime::names::unique_instance("breakdown");
    let node = runtime::ipc::create_node::<ipc::Service>(&instance, "breakdown")?;
    let ping_service = node
        .service_builder(&service_name("b/sample")?)
        .blackboard_creator::<u64>()
        .add::<Sample>(0, Sample::default())
        .create()
        .map_err(|e| anyhow!("{e:?}"))?;
    let pong_service = node
        .service_builder(&service_name("b/command")?)
        .blackboard_creator::<u64>()
        .add::<Command>(0, Command::default())
        .create()
        .map_err(|e| anyhow!("{e:?}"))?;
    let total = 2 * iterations;
    let ready = AtomicBool::new(false);
    let result = std::thread::scope(|scope| -> anyhow::Result<Vec<Steps>> {
        let pong = scope.spawn(|| -> anyhow::Result<Vec<(&'static str, u64)>> {
            pin(1);
            let reader = ping_service
                .reader_builder()
                .create()
                .map_err(|e| anyhow!("{e:?}"))?;
            let writer = pong_service
                .writer_builder()
                .create()
                .map_err(|e| anyhow!("{e:?}"))?;
            let entry = reader.entry::<Sample>(&0).map_err(|e| anyhow!("{e:?}"))?;
            let out = writer.entry::<Command>(&0).map_err(|e| anyhow!("{e:?}"))?;
            ready.store(true, Ordering::Release);
            let mut latest = entry.get();
            let mut stamps = Stamps::new(BB_PONG_STEPS);
            for k in 0..total {
                // The sample of this turn: seq k, written (publish_ns 1, not the default 0).
                loop {
                    if !entry.is_up_to_date(&latest) {
                        latest = entry.get();
                        if latest.seq == k && latest.publish_ns == 1 {
                            break;
                        }
                    }
                    std::hint::spin_loop();
                }
                let record = k >= iterations;
                stamps.start();
                latest = entry.get();
                let seq = latest.seq;
                stamps.mark(record);
                out.update_with_copy(Command {
                    sample_seq: seq,
                    rx_ns: 1,
                    ..Command::default()
                });
                stamps.mark(record);
            }
            Ok(stamps.medians(stamp_ns))
        });
        pin(0);
        let writer = ping_service
            .writer_builder()
            .create()
            .map_err(|e| anyhow!("{e:?}"))?;
        let reader = pong_service
            .reader_builder()
            .create()
            .map_err(|e| anyhow!("{e:?}"))?;
        let out = writer.entry::<Sample>(&0).map_err(|e| anyhow!("{e:?}"))?;
        let entry = reader.entry::<Command>(&0).map_err(|e| anyhow!("{e:?}"))?;
        while !ready.load(Ordering::Acquire) {
            std::hint::spin_loop();
        }
        let mut latest = entry.get();
        let mut stamps = Stamps::new(BB_PING_STEPS);
        for k in 0..total {
            let record = k >= iterations;
            stamps.start();
            out.update_with_copy(Sample {
                seq: k,
                publish_ns: 1,
                ..Sample::default()
            });
            stamps.mark(record);
            loop {
                if !entry.is_up_to_date(&latest) {
                    latest = entry.get();
                    if latest.sample_seq == k && latest.rx_ns == 1 {
                        break;
                    }
                }
                std::hint::spin_loop();
            }
            stamps.mark(record);
            let _ = entry.get().sample_seq;
            stamps.mark(record);
        }
        let pong = pong
            .join()
            .map_err(|_| anyhow!("the pong thread panicked"))??;
        Ok(both_sides("iceoryx2 blackboard", &stamps, stamp_ns, pong))
    });
    let _ = runtime::ipc::cleanup_instance(&instance);
    result
}

/// Our control path: the plant side posts on the sample board and takes from the command
/// boards, the controller side the other way round (`runtime::ipc` boards, values in lanes).
fn boards(iterations: u64, stamp_ns: u64) -> anyhow::Result<Vec<Steps>> {
    use runtime::ipc::{HilServices, Inbox};
    let instance = runtime::names::unique_instance("breakdown");
    let node = runtime::ipc::create_node::<ipc::Service>(&instance, "breakdown-ping")?;
    let services = HilServices::create(&node, &instance, &[1])?;
    let mut poster = services.sample_poster()?;
    let mut commands = services.command_reader(&node)?;
    let total = 2 * iterations;
    let ready = AtomicBool::new(false);
    let result = std::thread::scope(|scope| -> anyhow::Result<Vec<Steps>> {
        let pong = scope.spawn(|| -> anyhow::Result<Vec<(&'static str, u64)>> {
            pin(1);
            let node = runtime::ipc::create_node::<ipc::Service>(&instance, "breakdown-pong")?;
            let services = HilServices::open(&node, &instance, std::time::Duration::from_secs(10))?;
            let mut samples = services.sample_reader()?;
            let mut poster = services.command_poster(&node, 1)?;
            ready.store(true, Ordering::Release);
            let mut stamps = Stamps::new(BOARD_PONG_STEPS);
            for k in 0..total {
                let seq = loop {
                    if let Some((sample, _)) = samples.try_take()? {
                        if sample.seq == k {
                            break sample.seq;
                        }
                    }
                    std::hint::spin_loop();
                };
                let record = k >= iterations;
                stamps.start();
                poster.post(&Command {
                    sample_seq: seq,
                    controller_id: 1,
                    ..Command::default()
                })?;
                stamps.mark(record);
            }
            Ok(stamps.medians(stamp_ns))
        });
        pin(0);
        while !ready.load(Ordering::Acquire) {
            if pong.is_finished() {
                break;
            }
            std::hint::spin_loop();
        }
        let mut stamps = Stamps::new(BOARD_PING_STEPS);
        for k in 0..total {
            if pong.is_finished() {
                break;
            }
            let record = k >= iterations;
            stamps.start();
            poster.post(
                &Sample {
                    seq: k,
                    ..Sample::default()
                },
                0,
            )?;
            stamps.mark(record);
            let mut polls = 0u32;
            loop {
                if let Some((command, _)) = commands.try_take()? {
                    if command.sample_seq == k {
                        break;
                    }
                }
                polls = polls.wrapping_add(1);
                // A pong thread that failed answers no more: its error ends the run.
                if polls.is_multiple_of(4096) && pong.is_finished() {
                    break;
                }
                std::hint::spin_loop();
            }
            stamps.mark(record);
        }
        let pong = pong
            .join()
            .map_err(|_| anyhow!("the pong thread panicked"))??;
        Ok(both_sides("our boards (lanes)", &stamps, stamp_ns, pong))
    });
    let _ = runtime::ipc::cleanup_instance(&instance);
    result
}

/// The physical-limit baseline of `hil bench transport`: two seqlock slots
/// (`crate::seqlock`), here in this process's memory.
fn seqlock(iterations: u64, stamp_ns: u64) -> anyhow::Result<Vec<Steps>> {
    use crate::seqlock::{read_message, write_message, Slot};
    let (to_pong, to_ping) = (Slot::new(), Slot::new());
    let total = 2 * iterations;
    std::thread::scope(|scope| -> anyhow::Result<Vec<Steps>> {
        let pong = scope.spawn(|| -> Vec<(&'static str, u64)> {
            pin(1);
            let (mut rx_seq, mut tx_seq) = (0, 0);
            let mut stamps = Stamps::new(SEQLOCK_PONG_STEPS);
            for k in 0..total {
                let seq = loop {
                    if let Some((sample, seq)) = read_message::<Sample>(&to_pong, rx_seq) {
                        rx_seq = seq;
                        if sample.seq == k {
                            break sample.seq;
                        }
                    }
                    std::hint::spin_loop();
                };
                let record = k >= iterations;
                stamps.start();
                tx_seq = write_message(
                    &to_ping,
                    tx_seq,
                    &Command {
                        sample_seq: seq,
                        ..Command::default()
                    },
                );
                stamps.mark(record);
            }
            stamps.medians(stamp_ns)
        });
        pin(0);
        let (mut rx_seq, mut tx_seq) = (0, 0);
        let mut stamps = Stamps::new(SEQLOCK_PING_STEPS);
        for k in 0..total {
            let record = k >= iterations;
            stamps.start();
            tx_seq = write_message(
                &to_pong,
                tx_seq,
                &Sample {
                    seq: k,
                    ..Sample::default()
                },
            );
            stamps.mark(record);
            loop {
                if let Some((command, seq)) = read_message::<Command>(&to_ping, rx_seq) {
                    rx_seq = seq;
                    if command.sample_seq == k {
                        break;
                    }
                }
                std::hint::spin_loop();
            }
            stamps.mark(record);
        }
        let pong = pong
            .join()
            .map_err(|_| anyhow!("the pong thread panicked"))?;
        Ok(both_sides(
            "seqlock (the physical limit)",
            &stamps,
            stamp_ns,
            pong,
        ))
    })
}

/// `hil bench breakdown`.
pub fn run_breakdown(args: &BreakdownArgs) -> anyhow::Result<i32> {
    if args.iterations == 0 || args.iterations > 100_000_000 {
        anyhow::bail!(
            "--iterations must be in 1..=100000000 (got {})",
            args.iterations
        );
    }
    let stamp_ns = stamp_cost_ns();
    let mut rows = pubsub(args.iterations, stamp_ns).context("publish-subscribe")?;
    rows.extend(blackboard(args.iterations, stamp_ns).context("blackboard")?);
    rows.extend(boards(args.iterations, stamp_ns).context("our boards")?);
    rows.extend(seqlock(args.iterations, stamp_ns).context("seqlock")?);
    let table = BreakdownTable {
        stamp_cost_ns: stamp_ns,
        rows,
    };
    runtime::report::print_table(&table, args.json, |t| {
        let mut out = format!(
            "Round-trip steps, two threads pinned to CPU 0 and 1, median ns (a stamp pair, \
             {} ns, subtracted)\n\n",
            t.stamp_cost_ns
        );
        let mut md = MarkdownTable::new(&["transport", "step", "median ns"]);
        for row in &t.rows {
            for (step, ns) in &row.steps {
                md.row([row.transport.to_string(), step.to_string(), ns.to_string()]);
            }
        }
        out.push_str(&md.into_text());
        out
    })?;
    Ok(runtime::process::EXIT_OK)
}
