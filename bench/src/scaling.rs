//! `hil bench scaling`: how the round trip and the CPU cost grow with the number of
//! controller processes and with the payload size.
//!
//! Part 1, controllers: one process publishes a Sample through our runtime's real path
//! (`HilServices`, `Sender::send`, `wait::receive_next` with the `--wait` strategy) and N `hil bench peer` processes (the controllers) each answer it with a
//! Command. The round trip ends when all N answers have arrived. This is a fan-out
//! ping-pong, not `hil run`: the scenario format gives each controller its own drives and the
//! plants have two or three drives, so four controllers on one plant cannot be expressed.
//!
//! Part 2, payload size: a ping-pong of a fixed-size byte array between two processes, once
//! over iceoryx2 (the sender writes the payload in place in shared memory, the receiver reads
//! it in place; both busy poll) and once over a Unix stream socket (the sender writes the
//! same bytes into its buffer, the kernel copies them twice). Both sides stamp the sequence
//! number at the head and the tail of every payload and check both on arrival.
//!
//! CPU time is CLOCK_PROCESS_CPUTIME_ID of every process over the recorded round trips; the
//! peers print theirs on their stdout at the end.

use std::io::{Read, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::Path;
use std::time::Duration;

use anyhow::{anyhow, bail, Context};
use runtime::clock::monotonic_ns;
use runtime::iceoryx2::port::publisher::Publisher;
use runtime::iceoryx2::port::subscriber::Subscriber;
use runtime::iceoryx2::prelude::*;
use runtime::iceoryx2::service::ipc;
use runtime::iceoryx2::service::port_factory::publish_subscribe::PortFactory;
use runtime::ipc::create_node;
use runtime::stats::{LatencyHistogram, Percentiles};
use runtime::wire::{Sample, SAMPLE_END_OF_RUN};
use serde::Serialize;

use super::transport::{hil_parent, poll_iceoryx2, Endpoint, Peer, Transport, RECEIVE_TIMEOUT_NS};
use super::{process_cpu_ns, us};

/// Payload sizes the benchmark is compiled for [bytes] (iceoryx2 payloads are fixed-size
/// types, one instantiation per size).
pub const PAYLOAD_SIZES: [usize; 5] = [128, 1024, 8192, 65536, 524288];

/// Most controller processes: the sample topic has room for `runtime::ipc::MAX_SUBSCRIBERS`.
const MAX_CONTROLLERS: usize = runtime::ipc::MAX_SUBSCRIBERS;

/// `hil bench scaling` arguments.
#[derive(Debug, Clone, clap::Args)]
pub struct ScalingArgs {
    /// Recorded round trips per row.
    #[arg(long, default_value_t = 10_000)]
    pub iterations: u64,
    /// Round trips per row before recording starts.
    #[arg(long, default_value_t = 1_000)]
    pub warmup: u64,
    /// Numbers of controller processes, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "1,2,4")]
    pub controllers: Vec<usize>,
    /// Wait strategy of the publisher and the controllers: one of the `hil-*` transports of
    /// `hil bench transport` (`hil-predictive` is what `run.controller_wait = "auto"` picks
    /// when every process has a CPU, `hil-block` what it picks otherwise).
    #[arg(long, default_value = "hil-predictive")]
    pub wait: Transport,
    /// Payload sizes [bytes], comma-separated, each one of 128, 1024, 8192, 65536, 524288.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "128,1024,8192,65536,524288"
    )]
    pub bytes: Vec<usize>,
    /// Print JSON (`controllers` rows: n_controllers, p50_ns, ..., cpu_s; `payload` rows:
    /// bytes, transport, p50_ns, ..., cpu_s).
    #[arg(long)]
    pub json: bool,
}

/// How a payload travels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum PayloadTransport {
    /// iceoryx2 publish/subscribe, payload written and read in place, busy polling.
    Iceoryx2,
    /// A Unix stream socket, blocking (two copies through the kernel).
    Uds,
}

impl PayloadTransport {
    fn name(self) -> &'static str {
        match self {
            Self::Iceoryx2 => "iceoryx2",
            Self::Uds => "uds",
        }
    }
}

/// `hil bench payload-peer` arguments (the echoing process of the payload rows).
#[derive(Debug, Clone, clap::Args)]
pub struct PayloadPeerArgs {
    /// Transport to answer on.
    #[arg(long)]
    pub transport: PayloadTransport,
    /// Payload size [bytes].
    #[arg(long)]
    pub bytes: usize,
    /// An instance name (iceoryx2) or a socket path (uds).
    #[arg(long)]
    pub rendezvous: String,
    /// Round trips before the measured part (the peer starts its CPU clock after them).
    #[arg(long)]
    pub warmup: u64,
}

/// The sequence number that ends a payload ping-pong.
const END_OF_RUN_SEQ: u64 = u64::MAX;

// ---------------------------------------------------------------------------------------
// Payloads.

/// Writes a whole payload: every byte (as a producer would), then the sequence number at
/// the head and at the tail, so the receiver can check that all of it arrived.
fn fill_payload(payload: &mut [u8], seq: u64) {
    payload.fill(seq as u8);
    let n = payload.len();
    payload[..8].copy_from_slice(&seq.to_le_bytes());
    payload[n - 8..].copy_from_slice(&seq.to_le_bytes());
}

/// The sequence number of a received payload; an error if head and tail disagree.
fn payload_seq(payload: &[u8]) -> anyhow::Result<u64> {
    let n = payload.len();
    let head = u64::from_le_bytes(payload[..8].try_into().expect("8 bytes"));
    let tail = u64::from_le_bytes(payload[n - 8..].try_into().expect("8 bytes"));
    if head != tail {
        bail!("torn payload of {n} bytes: head says {head}, tail says {tail}");
    }
    Ok(head)
}

/// Median time to write a payload of `n_bytes` with [`fill_payload`] [ns].
fn median_fill_ns(n_bytes: usize) -> u64 {
    let mut payload = vec![0u8; n_bytes];
    let mut histogram = LatencyHistogram::new();
    for seq in 0..1000u64 {
        let start_ns = monotonic_ns();
        fill_payload(std::hint::black_box(&mut payload), seq);
        histogram.record((monotonic_ns() - start_ns) as i64);
    }
    histogram.summary().p50
}

/// One side of a payload ping-pong.
trait PayloadEndpoint {
    fn send(&mut self, seq: u64) -> anyhow::Result<()>;
    fn receive(&mut self) -> anyhow::Result<u64>;
}

const PING_SERVICE: &str = "bench/payload/ping";
const PONG_SERVICE: &str = "bench/payload/pong";

/// iceoryx2 with a `[u8; N]` payload. One publisher and one subscriber per direction and at
/// most one message in flight, so buffers of 2 never overflow; safe overflow is off, so a
/// message that could not be delivered would show as a failed send, never as a silent
/// overwrite.
struct ZeroCopyEndpoint<const N: usize> {
    // Ports first: fields drop in order, ports before their services and node.
    publisher: Publisher<ipc::Service, [u8; N], ()>,
    subscriber: Subscriber<ipc::Service, [u8; N], ()>,
    _tx_service: PortFactory<ipc::Service, [u8; N], ()>,
    _rx_service: PortFactory<ipc::Service, [u8; N], ()>,
    _node: Node<ipc::Service>,
}

fn payload_service<const N: usize>(
    node: &Node<ipc::Service>,
    name: &str,
) -> anyhow::Result<PortFactory<ipc::Service, [u8; N], ()>> {
    let service_name =
        ServiceName::new(name).map_err(|e| anyhow!("invalid service name {name:?}: {e:?}"))?;
    node.service_builder(&service_name)
        .publish_subscribe::<[u8; N]>()
        .max_publishers(1)
        .max_subscribers(1)
        .max_nodes(2)
        .subscriber_max_buffer_size(2)
        .subscriber_max_borrowed_samples(1)
        .history_size(0)
        .enable_safe_overflow(false)
        .open_or_create()
        .map_err(|e| anyhow!("cannot open service {name:?} ({N} bytes): {e:?}"))
}

impl<const N: usize> ZeroCopyEndpoint<N> {
    fn open(instance: &str, node_name: &str, tx: &str, rx: &str) -> anyhow::Result<Self> {
        let node = create_node::<ipc::Service>(instance, node_name)?;
        let tx_service = payload_service::<N>(&node, tx)?;
        let rx_service = payload_service::<N>(&node, rx)?;
        Ok(Self {
            publisher: tx_service
                .publisher_builder()
                .max_loaned_samples(1)
                .backpressure_strategy(BackpressureStrategy::DiscardData)
                .create()
                .map_err(|e| anyhow!("cannot create a publisher on {tx:?}: {e:?}"))?,
            subscriber: rx_service
                .subscriber_builder()
                .buffer_size(2)
                .create()
                .map_err(|e| anyhow!("cannot create a subscriber on {rx:?}: {e:?}"))?,
            _tx_service: tx_service,
            _rx_service: rx_service,
            _node: node,
        })
    }
}

impl<const N: usize> PayloadEndpoint for ZeroCopyEndpoint<N> {
    fn send(&mut self, seq: u64) -> anyhow::Result<()> {
        let mut sample = self
            .publisher
            .loan_uninit()
            .map_err(|e| anyhow!("iceoryx2 loan failed: {e:?}"))?;
        // Written in place in shared memory: no copy of the payload on either side.
        let payload = sample.payload_mut().as_mut_ptr().cast::<u8>();
        // SAFETY: the loaned slot holds N bytes that only this publisher may write until it
        // is sent; `fill_payload` initialises all of them, so `assume_init` holds.
        let sample = unsafe {
            fill_payload(std::slice::from_raw_parts_mut(payload, N), seq);
            sample.assume_init()
        };
        let delivered = sample
            .send()
            .map_err(|e| anyhow!("iceoryx2 send failed: {e:?}"))?;
        if delivered < 1 {
            bail!("iceoryx2 ({N} bytes): the peer did not get message {seq}");
        }
        Ok(())
    }

    fn receive(&mut self) -> anyhow::Result<u64> {
        poll_iceoryx2(
            &self.subscriber,
            || format!("iceoryx2 ({N} bytes)"),
            |payload: &[u8; N]| payload_seq(payload),
        )
    }
}

/// A Unix stream socket: the payload is built in a user buffer and copied into and out of
/// the kernel.
struct UdsStreamEndpoint {
    stream: UnixStream,
    tx: Vec<u8>,
    rx: Vec<u8>,
}

impl UdsStreamEndpoint {
    fn new(stream: UnixStream, n_bytes: usize) -> anyhow::Result<Self> {
        stream.set_read_timeout(Some(Duration::from_nanos(RECEIVE_TIMEOUT_NS)))?;
        Ok(Self {
            stream,
            tx: vec![0; n_bytes],
            rx: vec![0; n_bytes],
        })
    }
}

impl PayloadEndpoint for UdsStreamEndpoint {
    fn send(&mut self, seq: u64) -> anyhow::Result<()> {
        fill_payload(&mut self.tx, seq);
        self.stream.write_all(&self.tx).context("uds send")
    }

    fn receive(&mut self) -> anyhow::Result<u64> {
        self.stream
            .read_exact(&mut self.rx)
            .context("uds receive")?;
        payload_seq(&self.rx)
    }
}

// ---------------------------------------------------------------------------------------
// Measuring.

/// What one row measured.
struct Measured {
    round_trip: Percentiles,
    cpu_ns: u64,
    wall_ns: u64,
}

fn ping_payload(
    endpoint: &mut dyn PayloadEndpoint,
    peer: Peer,
    warmup: u64,
    iterations: u64,
) -> anyhow::Result<Measured> {
    let mut histogram = LatencyHistogram::new();
    let (mut cpu_start_ns, mut wall_start_ns) = (0, 0);
    for seq in 0..warmup + iterations {
        if seq == warmup {
            cpu_start_ns = process_cpu_ns();
            wall_start_ns = monotonic_ns();
        }
        let start_ns = monotonic_ns();
        endpoint.send(seq)?;
        let answer = endpoint.receive()?;
        if answer != seq {
            bail!("sent payload {seq}, got {answer} back");
        }
        if seq >= warmup {
            histogram.record((monotonic_ns() - start_ns) as i64);
        }
    }
    let wall_ns = monotonic_ns() - wall_start_ns;
    let cpu_parent_ns = process_cpu_ns() - cpu_start_ns;
    endpoint.send(END_OF_RUN_SEQ)?;
    let cpu_peer_ns = peer.cpu_and_finish()?;
    Ok(Measured {
        round_trip: histogram.summary(),
        cpu_ns: cpu_parent_ns + cpu_peer_ns,
        wall_ns,
    })
}

fn payload_peer_args(
    transport: PayloadTransport,
    n_bytes: usize,
    rendezvous: &str,
    warmup: u64,
) -> Vec<String> {
    vec![
        "bench".into(),
        "payload-peer".into(),
        "--transport".into(),
        transport.name().into(),
        "--bytes".into(),
        n_bytes.to_string(),
        "--rendezvous".into(),
        rendezvous.into(),
        "--warmup".into(),
        warmup.to_string(),
    ]
}

fn measure_zero_copy<const N: usize>(warmup: u64, iterations: u64) -> anyhow::Result<Measured> {
    let instance = runtime::names::unique_instance("bench");
    let result = ZeroCopyEndpoint::<N>::open(&instance, "bench-ping", PING_SERVICE, PONG_SERVICE)
        .and_then(|mut endpoint| {
            let mut peer = Peer::start(&payload_peer_args(
                PayloadTransport::Iceoryx2,
                N,
                &instance,
                warmup,
            ))?;
            peer.expect_line("ready")?;
            ping_payload(&mut endpoint, peer, warmup, iterations)
        });
    runtime::ipc::cleanup_instance(&instance)?;
    result
}

fn measure_uds(n_bytes: usize, warmup: u64, iterations: u64) -> anyhow::Result<Measured> {
    let instance = runtime::names::unique_instance("bench");
    let dir = std::env::temp_dir().join(format!("gantry-hil-{instance}"));
    std::fs::create_dir_all(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let path = dir.join("payload.sock");
    let result = (|| {
        let listener =
            UnixListener::bind(&path).with_context(|| format!("cannot bind {}", path.display()))?;
        let mut peer = Peer::start(&payload_peer_args(
            PayloadTransport::Uds,
            n_bytes,
            &path.display().to_string(),
            warmup,
        ))?;
        // The peer connects before it says ready; the listener's backlog holds it.
        peer.expect_line("ready")?;
        let (stream, _) = listener.accept().context("uds accept")?;
        let mut endpoint = UdsStreamEndpoint::new(stream, n_bytes)?;
        ping_payload(&mut endpoint, peer, warmup, iterations)
    })();
    let _ = std::fs::remove_dir_all(&dir);
    result
}

/// Calls `$body` with the const `N` equal to the runtime size `$bytes`.
macro_rules! with_payload_size {
    ($bytes:expr, $body:ident ( $($arg:expr),* )) => {
        match $bytes {
            128 => $body::<128>($($arg),*),
            1024 => $body::<1024>($($arg),*),
            8192 => $body::<8192>($($arg),*),
            65536 => $body::<65536>($($arg),*),
            524288 => $body::<524288>($($arg),*),
            other => Err(anyhow!(
                "--bytes: {other} is not one of {PAYLOAD_SIZES:?}"
            )),
        }
    };
}

fn measure_fan_out(
    wait: Transport,
    n_controllers: usize,
    warmup: u64,
    iterations: u64,
) -> anyhow::Result<Measured> {
    let instance = runtime::names::unique_instance("bench");
    let strategy = wait
        .wait_strategy()
        .ok_or_else(|| anyhow!("--wait: {} is not a hil-* transport", wait.name()))?;
    let result = hil_parent(&instance, strategy).and_then(|endpoint| {
        let mut endpoint = endpoint.with_receivers(n_controllers);
        let mut peers = Vec::with_capacity(n_controllers);
        for _ in 0..n_controllers {
            let mut peer = Peer::spawn(wait, &instance, warmup, None)?;
            peer.expect_line("ready")?;
            peers.push(peer);
        }
        fan_out(&mut endpoint, peers, warmup, iterations)
    });
    runtime::ipc::cleanup_instance(&instance)?;
    result
}

fn fan_out<E: Endpoint<Sample, runtime::wire::Command>>(
    endpoint: &mut E,
    peers: Vec<Peer>,
    warmup: u64,
    iterations: u64,
) -> anyhow::Result<Measured> {
    let n_controllers = peers.len();
    let mut histogram = LatencyHistogram::new();
    let mut sample = Sample {
        n_encoders: 2,
        n_drives: 2,
        ..Sample::default()
    };
    let (mut cpu_start_ns, mut wall_start_ns) = (0, 0);
    for seq in 0..warmup + iterations {
        if seq == warmup {
            cpu_start_ns = process_cpu_ns();
            wall_start_ns = monotonic_ns();
        }
        let start_ns = monotonic_ns();
        sample.seq = seq;
        sample.publish_ns = start_ns;
        endpoint.send(&sample)?;
        // Every peer answers each Sample once; the round trip ends with the last answer.
        let mut n_answers = 0;
        while n_answers < n_controllers {
            let command = endpoint.receive()?;
            match command.sample_seq.cmp(&seq) {
                std::cmp::Ordering::Equal => n_answers += 1,
                std::cmp::Ordering::Greater => bail!(
                    "got an answer to sample {} before sending it",
                    command.sample_seq
                ),
                std::cmp::Ordering::Less => {}
            }
        }
        if seq >= warmup {
            histogram.record((monotonic_ns() - start_ns) as i64);
        }
    }
    let wall_ns = monotonic_ns() - wall_start_ns;
    let mut cpu_ns = process_cpu_ns() - cpu_start_ns;
    sample.seq = warmup + iterations;
    sample.status = SAMPLE_END_OF_RUN;
    endpoint.send(&sample)?;
    for peer in peers {
        cpu_ns += peer.cpu_and_finish()?;
    }
    Ok(Measured {
        round_trip: histogram.summary(),
        cpu_ns,
        wall_ns,
    })
}

// ---------------------------------------------------------------------------------------
// The echoing process of the payload rows.

/// `hil bench payload-peer`: echoes every payload until the end-of-run sequence number.
pub fn run_payload_peer(args: &PayloadPeerArgs) -> anyhow::Result<i32> {
    match args.transport {
        PayloadTransport::Iceoryx2 => with_payload_size!(args.bytes, zero_copy_peer(args)),
        PayloadTransport::Uds => {
            let stream = UnixStream::connect(Path::new(&args.rendezvous))
                .with_context(|| format!("cannot connect to {}", args.rendezvous))?;
            let mut endpoint = UdsStreamEndpoint::new(stream, args.bytes)?;
            echo(&mut endpoint, args.warmup)
        }
    }
}

fn zero_copy_peer<const N: usize>(args: &PayloadPeerArgs) -> anyhow::Result<i32> {
    let mut endpoint =
        ZeroCopyEndpoint::<N>::open(&args.rendezvous, "bench-pong", PONG_SERVICE, PING_SERVICE)?;
    echo(&mut endpoint, args.warmup)
}

fn echo(endpoint: &mut dyn PayloadEndpoint, warmup: u64) -> anyhow::Result<i32> {
    let mut out = std::io::stdout().lock();
    writeln!(out, "ready")?;
    out.flush()?;
    let mut cpu_start_ns = None;
    loop {
        let seq = endpoint.receive()?;
        if seq == END_OF_RUN_SEQ {
            break;
        }
        if seq == warmup {
            cpu_start_ns = Some(process_cpu_ns());
        }
        endpoint.send(seq)?;
    }
    let cpu_ns = cpu_start_ns.map_or(0, |start| process_cpu_ns() - start);
    writeln!(out, "cpu_ns {cpu_ns}")?;
    out.flush()?;
    Ok(0)
}

// ---------------------------------------------------------------------------------------
// The table.

/// Percentiles and CPU of one row.
#[derive(Debug, Clone, Serialize)]
struct Figures {
    samples: u64,
    min_ns: u64,
    p50_ns: u64,
    p90_ns: u64,
    p99_ns: u64,
    p999_ns: u64,
    max_ns: u64,
    mean_ns: f64,
    /// CPU time of all processes over the recorded round trips [s].
    cpu_s: f64,
    /// Wall time of the recorded round trips [s].
    wall_s: f64,
    /// CPU time per round trip, all processes [ns].
    cpu_ns_per_round_trip: f64,
}

impl Figures {
    fn new(measured: &Measured) -> Self {
        let p = measured.round_trip;
        Self {
            samples: p.count,
            min_ns: p.min,
            p50_ns: p.p50,
            p90_ns: p.p90,
            p99_ns: p.p99,
            p999_ns: p.p999,
            max_ns: p.max,
            mean_ns: p.mean,
            cpu_s: measured.cpu_ns as f64 / 1e9,
            wall_s: measured.wall_ns as f64 / 1e9,
            cpu_ns_per_round_trip: measured.cpu_ns as f64 / p.count.max(1) as f64,
        }
    }

    fn cells(&self) -> String {
        format!(
            "{} | {} | {} | {} | {} | {} | {:.3} | {:.2} | {:.2}",
            us(self.p50_ns),
            us(self.p90_ns),
            us(self.p99_ns),
            us(self.p999_ns),
            us(self.max_ns),
            us(self.mean_ns as u64),
            self.cpu_s,
            self.cpu_s / self.wall_s.max(1e-9),
            self.cpu_ns_per_round_trip / 1000.0,
        )
    }
}

/// One row of the controller table.
#[derive(Debug, Clone, Serialize)]
struct ControllerRow {
    n_controllers: usize,
    /// Processes: the publisher plus the controllers.
    n_processes: usize,
    #[serde(flatten)]
    figures: Figures,
    /// p50 divided by the p50 of the first row (usually one controller).
    p50_over_first: f64,
}

/// One row of the payload table.
#[derive(Debug, Clone, Serialize)]
struct PayloadRow {
    bytes: usize,
    transport: &'static str,
    #[serde(flatten)]
    figures: Figures,
    /// Median time to write one payload of this size in this process (what every producer
    /// pays, whatever the transport; a round trip writes two) [ns].
    fill_ns: u64,
    /// p50 minus two payload writes: what the transport itself costs [ns].
    p50_minus_fill_ns: u64,
    /// p50 divided by the same transport's p50 at the smallest size measured.
    p50_over_smallest: f64,
}

#[derive(Debug, Clone, Serialize)]
struct ScalingTable {
    iterations: u64,
    warmup: u64,
    /// Wait strategy of the publisher and the controllers.
    wait: String,
    /// /proc/loadavg (1, 5, 15 min) when the run started: other load skews every row.
    load_average: String,
    controllers: Vec<ControllerRow>,
    payload: Vec<PayloadRow>,
}

fn validate(args: &ScalingArgs) -> anyhow::Result<()> {
    if args.iterations == 0 {
        bail!("--iterations must be at least 1");
    }
    if let Some(n) = args
        .controllers
        .iter()
        .find(|&&n| n == 0 || n > MAX_CONTROLLERS)
    {
        bail!("--controllers: {n} is outside 1..={MAX_CONTROLLERS}");
    }
    if args.wait.wait_strategy().is_none() {
        bail!(
            "--wait: {} is not one of hil-spin, hil-spin-then-block, hil-block, hil-predictive",
            args.wait.name()
        );
    }
    if let Some(n) = args.bytes.iter().find(|n| !PAYLOAD_SIZES.contains(n)) {
        bail!("--bytes: {n} is not one of {PAYLOAD_SIZES:?}");
    }
    Ok(())
}

/// `hil bench scaling`.
pub fn run_scaling(args: &ScalingArgs) -> anyhow::Result<i32> {
    validate(args)?;
    let (warmup, iterations) = (args.warmup, args.iterations);
    let progress = |what: String| {
        if !args.json {
            eprintln!("hil bench scaling: {what} ({warmup} + {iterations} round trips)");
        }
    };
    let load_average = super::load_average();

    let mut controllers = Vec::new();
    for &n in &args.controllers {
        progress(format!("{n} controller processes"));
        let measured = measure_fan_out(args.wait, n, warmup, iterations)
            .with_context(|| format!("{n} controller processes"))?;
        controllers.push(ControllerRow {
            n_controllers: n,
            n_processes: n + 1,
            figures: Figures::new(&measured),
            p50_over_first: 0.0,
        });
    }
    let first_p50 = controllers.first().map_or(1, |r| r.figures.p50_ns.max(1));
    for row in &mut controllers {
        row.p50_over_first = row.figures.p50_ns as f64 / first_p50 as f64;
    }

    let mut payload = Vec::new();
    for &n_bytes in &args.bytes {
        let fill_ns = median_fill_ns(n_bytes);
        for transport in [PayloadTransport::Iceoryx2, PayloadTransport::Uds] {
            progress(format!("{n_bytes} B over {}", transport.name()));
            let measured = match transport {
                PayloadTransport::Iceoryx2 => {
                    with_payload_size!(n_bytes, measure_zero_copy(warmup, iterations))
                }
                PayloadTransport::Uds => measure_uds(n_bytes, warmup, iterations),
            }
            .with_context(|| format!("{n_bytes} B over {}", transport.name()))?;
            let figures = Figures::new(&measured);
            payload.push(PayloadRow {
                bytes: n_bytes,
                transport: transport.name(),
                fill_ns,
                p50_minus_fill_ns: figures.p50_ns.saturating_sub(2 * fill_ns),
                figures,
                p50_over_smallest: 0.0,
            });
        }
    }
    let smallest = |transport: &str| {
        payload
            .iter()
            .filter(|r| r.transport == transport)
            .min_by_key(|r| r.bytes)
            .map_or(1, |r| r.figures.p50_ns.max(1))
    };
    let smallest_p50 = [smallest("iceoryx2"), smallest("uds")];
    for row in &mut payload {
        let base = smallest_p50[usize::from(row.transport == "uds")];
        row.p50_over_smallest = row.figures.p50_ns as f64 / base as f64;
    }

    let table = ScalingTable {
        iterations,
        warmup,
        wait: args
            .wait
            .wait_strategy()
            .map(|w| w.to_string())
            .unwrap_or_default(),
        load_average,
        controllers,
        payload,
    };
    runtime::report::print_table(&table, args.json, render)?;
    Ok(0)
}

fn render(table: &ScalingTable) -> String {
    let mut out = format!(
        "Scaling, {} round trips recorded per row after {} warm-up; load average at start {}; \
         not pinned\n(us; CPU = all processes over the recorded part, cores = CPU s / wall s)\n",
        table.iterations, table.warmup, table.load_average
    );
    if !table.controllers.is_empty() {
        out.push_str(&format!(
            "\nControllers: one process publishes a Sample, N controller processes each answer \
             with a Command\n(our runtime's path, wait {}); round trip = until all N answers \
             arrived\n\n",
            table.wait
        ));
        out.push_str(
            "| controllers | processes | p50 | p90 | p99 | p99.9 | max | avg | CPU s | CPU cores | CPU us/rt | p50 / first |\n",
        );
        out.push_str("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |\n");
        for row in &table.controllers {
            out.push_str(&format!(
                "| {} | {} | {} | {:.2} |\n",
                row.n_controllers,
                row.n_processes,
                row.figures.cells(),
                row.p50_over_first
            ));
        }
    }
    if !table.payload.is_empty() {
        out.push_str(
            "\nPayload size: ping-pong of a byte array between two processes, same size both \
             ways;\niceoryx2 written and read in place (zero-copy, busy polling) vs a Unix \
             stream socket (copies, blocking)\n\n",
        );
        out.push_str(
            "| bytes | transport | p50 | p90 | p99 | p99.9 | max | avg | CPU s | CPU cores | CPU us/rt | p50 / smallest | write | p50 - 2 writes |\n",
        );
        out.push_str("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |\n");
        for row in &table.payload {
            out.push_str(&format!(
                "| {} | {} | {} | {:.2} | {} | {} |\n",
                row.bytes,
                row.transport,
                row.figures.cells(),
                row.p50_over_smallest,
                us(row.fill_ns),
                us(row.p50_minus_fill_ns)
            ));
        }
        out.push_str(
            "\nwrite = median time to write one payload in this process (both sides write one \
             per round trip, whatever the transport);\np50 - 2 writes = what the transport \
             itself adds\n",
        );
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_payload_carries_its_sequence_number_at_both_ends() {
        for n in PAYLOAD_SIZES {
            let mut payload = vec![0u8; n];
            fill_payload(&mut payload, 0x0123_4567_89ab_cdef);
            assert_eq!(payload_seq(&payload).unwrap(), 0x0123_4567_89ab_cdef);
            assert!(payload[8..n - 8].iter().all(|&b| b == 0xef));
        }
    }

    #[test]
    fn a_torn_payload_is_an_error_naming_both_ends() {
        let mut payload = vec![0u8; 1024];
        fill_payload(&mut payload, 7);
        payload[1020] = 9;
        let message = payload_seq(&payload).unwrap_err().to_string();
        assert!(message.contains("1024 bytes"), "{message}");
        assert!(message.contains("head says 7"), "{message}");
    }

    #[test]
    fn bad_flags_are_errors_naming_the_flag() {
        let args = |controllers: Vec<usize>, bytes: Vec<usize>| ScalingArgs {
            iterations: 10,
            warmup: 0,
            controllers,
            wait: Transport::HilPredictive,
            bytes,
            json: false,
        };
        let message = |a: ScalingArgs| validate(&a).unwrap_err().to_string();
        assert!(message(args(vec![0], vec![128])).contains("--controllers"));
        assert!(message(args(vec![1, 99], vec![128])).contains("--controllers"));
        assert!(message(args(vec![1], vec![100])).contains("--bytes"));
        assert!(validate(&args(vec![1, 2, 4], PAYLOAD_SIZES.to_vec())).is_ok());
        let mut uds_wait = args(vec![1], vec![128]);
        uds_wait.wait = Transport::Uds;
        assert!(message(uds_wait).contains("--wait"));
    }
}
