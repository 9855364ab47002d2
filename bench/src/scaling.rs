//! `hil bench scaling`: how the round trip and the CPU cost grow with the number of
//! controller processes and with the payload size.
//!
//! Part 1, controllers: one process publishes a Sample through our runtime's real path
//! (`HilServices`: the sample board, a command board per controller, `wait::receive_next` with
//! the `--wait` strategy) and N `hil bench peer` processes (the controllers) each answer it with a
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
use runtime::stats::LatencyHistogram;
use serde::Serialize;

use crate::harness::endpoint::{HilParent, RECEIVE_TIMEOUT_NS};
use crate::harness::peer::{serve, Answering, Peer};
use crate::harness::raw::{RawPorts, RawQos};
use crate::harness::round_trip::{ping_pong, record_round_trips, Measured};
use crate::harness::table::{load_average, us, Latency, MarkdownTable};
use crate::transport::{spawn_peer, Transport};

/// Payload sizes the benchmark is compiled for [bytes] (iceoryx2 payloads are fixed-size
/// types, one instantiation per size).
pub const PAYLOAD_SIZES: [usize; 5] = [128, 1024, 8192, 65536, 524288];

/// Most controller processes (listeners of the sample event: `runtime::ipc::MAX_SUBSCRIBERS`).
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
    /// `hil bench transport`. Default: for each number of controllers, what the default
    /// `run.controller_wait = "auto"` picks on this machine (`hil-predictive` when the plant
    /// and every controller have a CPU, `hil-block` otherwise).
    #[arg(long)]
    pub wait: Option<Transport>,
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
    payload.fill(fill_byte(seq));
    stamp_payload(payload, seq);
}

/// The byte every payload byte of message `seq` holds, but for the stamps.
fn fill_byte(seq: u64) -> u8 {
    seq as u8
}

/// Writes the sequence number at the head and at the tail of a filled payload.
fn stamp_payload(payload: &mut [u8], seq: u64) {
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

/// iceoryx2 with a `[u8; N]` payload, written and read in place in shared memory, at most
/// one message in flight per direction ([`RawQos::OneInFlight`]).
struct ZeroCopyEndpoint<const N: usize> {
    ports: RawPorts<[u8; N], [u8; N]>,
}

impl<const N: usize> ZeroCopyEndpoint<N> {
    fn open(instance: &str, node_name: &str, tx: &str, rx: &str) -> anyhow::Result<Self> {
        let ports = RawPorts::open(instance, node_name, tx, rx, RawQos::OneInFlight)?;
        Ok(Self { ports })
    }
}

impl<const N: usize> PayloadEndpoint for ZeroCopyEndpoint<N> {
    fn send(&mut self, seq: u64) -> anyhow::Result<()> {
        let mut sample = self.ports.loan()?;
        // Written in place in shared memory: no copy of the payload on either side.
        let payload: *mut [u8; N] = sample.payload_mut().as_mut_ptr();
        // SAFETY: the loaned slot holds N bytes that only this publisher may write until it
        // is sent. `write_bytes` initialises all of them (the fill of `fill_payload`), so the
        // reference `stamp_payload` gets points to initialised bytes and `assume_init`
        // holds.
        let sample = unsafe {
            payload.cast::<u8>().write_bytes(fill_byte(seq), N);
            stamp_payload(&mut *payload, seq);
            sample.assume_init()
        };
        self.ports
            .send(sample, || format!("iceoryx2 ({N} bytes), message {seq}"))
    }

    fn receive(&mut self) -> anyhow::Result<u64> {
        self.ports.poll(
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

fn ping_payload(
    endpoint: &mut dyn PayloadEndpoint,
    mut peer: Peer,
    warmup: u64,
    iterations: u64,
) -> anyhow::Result<Measured> {
    let recorded = record_round_trips(warmup, iterations, |seq, _start_ns| {
        endpoint.send(seq)?;
        let answer = endpoint.receive()?;
        if answer != seq {
            bail!("sent payload {seq}, got {answer} back");
        }
        Ok(())
    })?;
    endpoint.send(END_OF_RUN_SEQ)?;
    let cpu_peer_ns = peer.cpu_ns()?;
    peer.finish()?;
    Ok(Measured::new(recorded, cpu_peer_ns))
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
    let result = HilParent::open(&instance, strategy, n_controllers).and_then(|mut endpoint| {
        let mut peers = Vec::with_capacity(n_controllers);
        for _ in 0..n_controllers {
            let mut peer = spawn_peer(wait, &instance, warmup, None)?;
            peer.expect_line("ready")?;
            peers.push(peer);
        }
        let measured = ping_pong(&mut endpoint, &mut peers, warmup, iterations)?;
        for peer in peers {
            peer.finish()?;
        }
        Ok(measured)
    });
    runtime::ipc::cleanup_instance(&instance)?;
    result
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

/// A payload endpoint echoing every payload until the end-of-run sequence number.
struct Echo<'a>(&'a mut dyn PayloadEndpoint);

impl Answering for Echo<'_> {
    fn next(&mut self) -> anyhow::Result<Option<u64>> {
        let seq = self.0.receive()?;
        Ok((seq != END_OF_RUN_SEQ).then_some(seq))
    }

    fn answer(&mut self, seq: u64) -> anyhow::Result<()> {
        self.0.send(seq)
    }
}

fn echo(endpoint: &mut dyn PayloadEndpoint, warmup: u64) -> anyhow::Result<i32> {
    serve(&mut Echo(endpoint), warmup, "")
}

// ---------------------------------------------------------------------------------------
// The table.

/// Percentiles and CPU of one row.
#[derive(Debug, Clone, Serialize)]
struct Figures {
    samples: u64,
    #[serde(flatten)]
    latency: Latency,
    /// CPU time of all processes over the recorded round trips [s].
    cpu_s: f64,
    /// Wall time of the recorded round trips [s].
    wall_s: f64,
    /// CPU time per round trip, all processes [ns].
    cpu_ns_per_round_trip: f64,
}

impl Figures {
    fn new(measured: &Measured) -> Self {
        let p = measured.round_trip();
        let cpu_ns = measured.cpu_ns();
        Self {
            samples: p.count,
            latency: Latency::new(&p),
            cpu_s: cpu_ns as f64 / 1e9,
            wall_s: measured.wall_ns as f64 / 1e9,
            cpu_ns_per_round_trip: cpu_ns as f64 / p.count.max(1) as f64,
        }
    }

    /// The cells under `p50 | p90 | p99 | p99.9 | max | avg | CPU s | CPU cores | CPU us/rt`.
    fn cells(&self) -> impl Iterator<Item = String> {
        self.latency.cells().into_iter().chain([
            us(self.latency.mean_ns as u64),
            format!("{:.3}", self.cpu_s),
            format!("{:.2}", self.cpu_s / self.wall_s.max(1e-9)),
            format!("{:.2}", self.cpu_ns_per_round_trip / 1000.0),
        ])
    }
}

/// The columns [`Figures::cells`] fills.
const FIGURE_COLUMNS: [&str; 9] = [
    "p50",
    "p90",
    "p99",
    "p99.9",
    "max",
    "avg",
    "CPU s",
    "CPU cores",
    "CPU us/rt",
];

/// One row of the controller table.
#[derive(Debug, Clone, Serialize)]
struct ControllerRow {
    n_controllers: usize,
    /// Processes: the publisher plus the controllers.
    n_processes: usize,
    /// The `hil-*` transport (wait strategy) of this row.
    wait: &'static str,
    /// A one-controller row measured only as the reference of rows with its wait strategy
    /// (not one of `--controllers`).
    reference: bool,
    #[serde(flatten)]
    figures: Figures,
    /// p50 divided by the p50 of one controller with the same wait strategy.
    p50_over_one: f64,
    /// p50 at most N times the one-controller p50 with the same wait: linear growth or less.
    at_most_linear: bool,
}

/// The wait strategy (as a `hil-*` transport) for `n_controllers` controllers: `--wait`, or
/// what `run.controller_wait = "auto"` picks on `n_cpus` CPUs.
fn wait_for(wait: Option<Transport>, n_controllers: usize, n_cpus: usize) -> Transport {
    wait.unwrap_or(
        match runtime::scenario::ControllerWait::Auto.resolve(n_controllers, n_cpus) {
            runtime::wait::WaitStrategy::Block => Transport::HilBlock,
            _ => Transport::HilPredictive,
        },
    )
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
    if let Some(wait) = args.wait.filter(|w| w.wait_strategy().is_none()) {
        bail!(
            "--wait: {} is not one of hil-spin, hil-spin-then-block, hil-block, hil-predictive",
            wait.name()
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
    let load_average = load_average();

    let n_cpus = runtime::clock::online_cpus();
    // Every wait strategy a row uses needs a one-controller row with it, the reference of
    // its growth: measured first (marked as reference) unless `--controllers` has it.
    let mut plan: Vec<(usize, Transport, bool)> = Vec::new();
    for &n in &args.controllers {
        let wait = wait_for(args.wait, n, n_cpus);
        let has_reference = args
            .controllers
            .iter()
            .any(|&m| m == 1 && wait_for(args.wait, 1, n_cpus) == wait);
        if !has_reference && !plan.iter().any(|&(m, w, _)| m == 1 && w == wait) {
            plan.push((1, wait, true));
        }
        plan.push((n, wait, false));
    }
    let mut controllers: Vec<ControllerRow> = Vec::new();
    for (n, wait, reference) in plan {
        progress(format!("{n} controller processes, {}", wait.name()));
        let measured = measure_fan_out(wait, n, warmup, iterations)
            .with_context(|| format!("{n} controller processes, {}", wait.name()))?;
        controllers.push(ControllerRow {
            n_controllers: n,
            n_processes: n + 1,
            wait: wait.name(),
            reference,
            figures: Figures::new(&measured),
            p50_over_one: 0.0,
            at_most_linear: false,
        });
    }
    let one_p50: Vec<(&'static str, u64)> = controllers
        .iter()
        .filter(|r| r.n_controllers == 1)
        .map(|r| (r.wait, r.figures.latency.p50_ns.max(1)))
        .collect();
    for row in &mut controllers {
        let one = one_p50
            .iter()
            .find(|(wait, _)| *wait == row.wait)
            .map_or(1, |&(_, p50)| p50);
        row.p50_over_one = row.figures.latency.p50_ns as f64 / one as f64;
        row.at_most_linear = row.p50_over_one <= row.n_controllers as f64;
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
                p50_minus_fill_ns: figures.latency.p50_ns.saturating_sub(2 * fill_ns),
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
            .map_or(1, |r| r.figures.latency.p50_ns.max(1))
    };
    let smallest_p50 = [smallest("iceoryx2"), smallest("uds")];
    for row in &mut payload {
        let base = smallest_p50[usize::from(row.transport == "uds")];
        row.p50_over_smallest = row.figures.latency.p50_ns as f64 / base as f64;
    }

    let table = ScalingTable {
        iterations,
        warmup,
        wait: match args.wait {
            Some(wait) => wait.name().to_string(),
            None => format!("auto (what run.controller_wait = \"auto\" picks on {n_cpus} CPUs)"),
        },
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
        let columns = [
            &["controllers", "processes", "wait"][..],
            &FIGURE_COLUMNS,
            &["p50 / one", "at most linear"],
        ];
        let mut rows = MarkdownTable::new(&columns.concat());
        for row in &table.controllers {
            let n = if row.reference {
                format!("{} (reference)", row.n_controllers)
            } else {
                row.n_controllers.to_string()
            };
            rows.row(
                [n, row.n_processes.to_string(), row.wait.to_string()]
                    .into_iter()
                    .chain(row.figures.cells())
                    .chain([
                        format!("{:.2}", row.p50_over_one),
                        if row.at_most_linear { "yes" } else { "no" }.to_string(),
                    ]),
            );
        }
        out.push_str(&rows.into_text());
        out.push_str(
            "\np50 / one = p50 over the p50 of one controller with the same wait; at most linear \
             = p50 / one <= N (the goal)\n",
        );
    }
    if !table.payload.is_empty() {
        out.push_str(
            "\nPayload size: ping-pong of a byte array between two processes, same size both \
             ways;\niceoryx2 written and read in place (zero-copy, busy polling) vs a Unix \
             stream socket (copies, blocking)\n\n",
        );
        let columns = [
            &["bytes", "transport"][..],
            &FIGURE_COLUMNS,
            &["p50 / smallest", "write", "p50 - 2 writes"],
        ];
        let mut rows = MarkdownTable::new(&columns.concat());
        for row in &table.payload {
            rows.row(
                [row.bytes.to_string(), row.transport.to_string()]
                    .into_iter()
                    .chain(row.figures.cells())
                    .chain([
                        format!("{:.2}", row.p50_over_smallest),
                        us(row.fill_ns),
                        us(row.p50_minus_fill_ns),
                    ]),
            );
        }
        out.push_str(&rows.into_text());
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
    fn auto_waits_spin_while_every_process_has_a_cpu_and_block_beyond() {
        assert_eq!(wait_for(None, 1, 2), Transport::HilPredictive);
        assert_eq!(wait_for(None, 2, 2), Transport::HilBlock);
        assert_eq!(wait_for(None, 4, 8), Transport::HilPredictive);
        assert_eq!(wait_for(Some(Transport::HilSpin), 4, 2), Transport::HilSpin);
    }

    #[test]
    fn bad_flags_are_errors_naming_the_flag() {
        let args = |controllers: Vec<usize>, bytes: Vec<usize>| ScalingArgs {
            iterations: 10,
            warmup: 0,
            controllers,
            wait: None,
            bytes,
            json: false,
        };
        let message = |a: ScalingArgs| validate(&a).unwrap_err().to_string();
        assert!(message(args(vec![0], vec![128])).contains("--controllers"));
        assert!(message(args(vec![1, 99], vec![128])).contains("--controllers"));
        assert!(message(args(vec![1], vec![100])).contains("--bytes"));
        assert!(validate(&args(vec![1, 2, 4], PAYLOAD_SIZES.to_vec())).is_ok());
        let mut uds_wait = args(vec![1], vec![128]);
        uds_wait.wait = Some(Transport::Uds);
        assert!(message(uds_wait).contains("--wait"));
    }
}
