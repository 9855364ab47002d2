//! `hil bench transport`: round-trip latency and CPU cost of one Sample out and one Command
//! back between two processes, over every transport we could use, in one run.
//!
//! The measuring process spawns this executable again as `hil bench peer` (as `hil run`
//! spawns its children), waits for its `ready` line on a pipe, then sends `warmup +
//! iterations` Samples one at a time, each answered by a Command with the same sequence
//! number. Only the last `iterations` round trips are recorded. CPU time is each process's
//! CLOCK_PROCESS_CPUTIME_ID over the recorded part; the peer prints its share on the pipe
//! when the end-of-run Sample arrives.
//!
//! Rows:
//! - `hil-*`: our runtime's path (`HilServices`: the sample and command boards, `wait::receive_next`) with
//!   one wait strategy on both sides. Ping-pong has no period, so the predictive strategy
//!   gets no expected arrival and behaves as spin-then-block with its spin budget.
//! - `iceoryx2-poll`: a plain iceoryx2 publisher and subscriber per direction, busy polling,
//!   no event notifier.
//! - `iceoryx2-blackboard`: iceoryx2's blackboard, one per direction, busy polling.
//! - `iceoryx2-chunk-seqlock`: a seqlock in one iceoryx2 chunk per direction that the
//!   other side holds for the run (`crate::chunk_seqlock`), busy polling.
//! - `uds`: a blocking Unix datagram socket pair (named sockets).
//! - `udp`: blocking UDP sockets on 127.0.0.1.
//! - `seqlock`: two cache-line slots in a shared file, busy polling a sequence counter.
//! - `zenoh`: through the Zenoh bridges (`hil-zenoh`) on loopback, shared memory at either
//!   end (`crate::zenoh`); the CPU column counts the measuring process and the answering
//!   peer, not the two bridges.

use std::net::UdpSocket;
use std::os::unix::net::UnixDatagram;
use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::{bail, Context};
use bytemuck::Pod;
use runtime::iceoryx2::prelude::*;
use runtime::wait::WaitStrategy;
use runtime::wire::{as_bytes, from_bytes, Command, Sample};
use serde::Serialize;

use crate::chunk_seqlock::ChunkSeqlockEndpoint;
use crate::harness::blackboard::BlackboardEndpoint;
use crate::harness::endpoint::{
    default_controller_wait, Endpoint, HilParent, HilPeer, RECEIVE_TIMEOUT_NS,
};
use crate::harness::peer::{pin_to_cpu, Peer};
use crate::harness::raw::{RawPorts, RawQos};
use crate::harness::round_trip::{ping_pong, pong, Measured};
use crate::harness::table::{load_average, Latency, MarkdownTable};
use crate::seqlock::{SeqlockEndpoint, Side};
use runtime::stats::LatencyHistogram;

/// `hil bench transport` arguments.
#[derive(Debug, Clone, clap::Args)]
pub struct TransportArgs {
    /// Recorded round trips per transport.
    #[arg(long, default_value_t = 20_000)]
    pub iterations: u64,
    /// Round trips before each round's recording starts.
    #[arg(long, default_value_t = 2_000)]
    pub warmup: u64,
    /// Rounds: each row's round trips are measured in this many parts, the rows taking
    /// turns (round 1 of every row, then round 2 ...), so that a host whose speed drifts
    /// within seconds (a VM) slows every row alike and the ratios between rows hold.
    #[arg(long, default_value_t = 5)]
    pub rounds: u64,
    /// Pin the measuring process to CPU A and the peer to CPU B (`A,B`); by default the
    /// scheduler places both. Placement matters: a blocking wake-up tends to pull the woken
    /// process onto the waker's CPU, where a spinning receiver then waits for a sender that
    /// cannot run until the spin budget ends.
    #[arg(long, value_delimiter = ',', value_name = "A,B")]
    pub pin: Vec<usize>,
    /// Only these transports (comma-separated); all by default.
    #[arg(long, value_delimiter = ',')]
    pub only: Vec<Transport>,
    /// Print JSON (`rows`: transport, p50_ns, p90_ns, p99_ns, p999_ns, max_ns, cpu_s,
    /// default, ...).
    #[arg(long)]
    pub json: bool,
}

/// `hil bench peer` arguments (the answering process, started by `hil bench transport`).
#[derive(Debug, Clone, clap::Args)]
pub struct PeerArgs {
    /// Transport to answer on.
    #[arg(long)]
    pub transport: Transport,
    /// Where to meet the measuring process: an instance name (iceoryx2), a directory (Unix
    /// sockets), a UDP port, or a file (seqlock).
    #[arg(long)]
    pub rendezvous: String,
    /// Round trips before the measured part (the peer starts its CPU clock after them).
    #[arg(long)]
    pub warmup: u64,
    /// Pin the peer to this CPU.
    #[arg(long)]
    pub cpu: Option<usize>,
}

/// The transports compared, in the order they are measured and printed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Transport {
    /// Shared-memory seqlock, busy polling: the physical limit.
    Seqlock,
    /// Raw iceoryx2 publish/subscribe, busy polling.
    Iceoryx2Poll,
    /// Raw iceoryx2 publish/subscribe, busy polling, the smallest port configuration that
    /// loses nothing (one message in flight, buffers of 2, safe overflow off), written in place.
    Iceoryx2Small,
    /// iceoryx2's blackboard (latest value per key), busy polling the entry's generation.
    Iceoryx2Blackboard,
    /// A seqlock inside an iceoryx2 publish-subscribe chunk that the other side holds,
    /// busy polling: what iceoryx2's shared memory can carry beyond its blackboard.
    Iceoryx2ChunkSeqlock,
    /// Our runtime, wait strategy `spin`.
    HilSpin,
    /// Our runtime, wait strategy `spin-then-block:50`.
    HilSpinThenBlock,
    /// Our runtime, wait strategy `block`.
    HilBlock,
    /// Our runtime, the default controller wait strategy (predictive).
    HilPredictive,
    /// Unix datagram sockets, blocking.
    Uds,
    /// UDP on 127.0.0.1, blocking.
    Udp,
    /// Through both Zenoh bridges on 127.0.0.1 (`hil-zenoh`), shared memory at either end.
    Zenoh,
}

const ALL_TRANSPORTS: [Transport; 12] = [
    Transport::Seqlock,
    Transport::Iceoryx2Poll,
    Transport::Iceoryx2Small,
    Transport::Iceoryx2Blackboard,
    Transport::Iceoryx2ChunkSeqlock,
    Transport::HilSpin,
    Transport::HilSpinThenBlock,
    Transport::HilBlock,
    Transport::HilPredictive,
    Transport::Uds,
    Transport::Udp,
    Transport::Zenoh,
];

impl Transport {
    /// Name in tables and on the command line.
    pub(crate) fn name(self) -> &'static str {
        match self {
            Self::Seqlock => "seqlock",
            Self::Iceoryx2Poll => "iceoryx2-poll",
            Self::Iceoryx2Small => "iceoryx2-small",
            Self::Iceoryx2Blackboard => "iceoryx2-blackboard",
            Self::Iceoryx2ChunkSeqlock => "iceoryx2-chunk-seqlock",
            Self::HilSpin => "hil-spin",
            Self::HilSpinThenBlock => "hil-spin-then-block",
            Self::HilBlock => "hil-block",
            Self::HilPredictive => "hil-predictive",
            Self::Uds => "uds",
            Self::Udp => "udp",
            Self::Zenoh => "zenoh",
        }
    }

    /// The wait strategy of a `hil-*` row.
    pub(crate) fn wait_strategy(self) -> Option<WaitStrategy> {
        match self {
            Self::HilSpin => Some(WaitStrategy::Spin),
            Self::HilSpinThenBlock => Some(WaitStrategy::SpinThenBlock { spin_us: 50 }),
            Self::HilBlock => Some(WaitStrategy::Block),
            Self::HilPredictive => Some(match default_controller_wait() {
                predictive @ WaitStrategy::Predictive { .. } => predictive,
                _ => WaitStrategy::Predictive {
                    guard_us: 40,
                    spin_us: 80,
                },
            }),
            _ => None,
        }
    }
}

// ---------------------------------------------------------------------------------------
// Raw iceoryx2, busy polling.

const RAW_SAMPLE_SERVICE: &str = "bench/raw/sample";
const RAW_COMMAND_SERVICE: &str = "bench/raw/command";

/// Plain iceoryx2 (iceoryx2's default QoS, or the smallest one), the payload written into
/// the loaned slot and copied out.
struct RawEndpoint<Tx, Rx>
where
    Tx: core::fmt::Debug + ZeroCopySend + Copy + 'static,
    Rx: core::fmt::Debug + ZeroCopySend + Copy + 'static,
{
    ports: RawPorts<Tx, Rx>,
}

impl RawEndpoint<Sample, Command> {
    fn parent(instance: &str, qos: RawQos) -> anyhow::Result<Self> {
        let ports = RawPorts::open(
            instance,
            "bench-ping",
            RAW_SAMPLE_SERVICE,
            RAW_COMMAND_SERVICE,
            qos,
        )?;
        Ok(Self { ports })
    }
}

impl RawEndpoint<Command, Sample> {
    fn peer(instance: &str, qos: RawQos) -> anyhow::Result<Self> {
        let ports = RawPorts::open(
            instance,
            "bench-pong",
            RAW_COMMAND_SERVICE,
            RAW_SAMPLE_SERVICE,
            qos,
        )?;
        Ok(Self { ports })
    }
}

impl Transport {
    fn raw_qos(self) -> RawQos {
        match self {
            Self::Iceoryx2Small => RawQos::OneInFlight,
            _ => RawQos::Defaults,
        }
    }
}

impl<Tx, Rx> Endpoint<Tx, Rx> for RawEndpoint<Tx, Rx>
where
    Tx: core::fmt::Debug + ZeroCopySend + Copy + 'static,
    Rx: core::fmt::Debug + ZeroCopySend + Copy + 'static,
{
    fn send(&mut self, value: &Tx) -> anyhow::Result<()> {
        let sample = self.ports.loan()?.write_payload(*value);
        self.ports.send(sample, || "iceoryx2".to_string())
    }

    fn receive(&mut self) -> anyhow::Result<Rx> {
        self.ports
            .poll(|| "iceoryx2".to_string(), |payload| Ok(*payload))
    }
}

// ---------------------------------------------------------------------------------------
// Sockets.

/// A blocking socket carrying one message per datagram, as the message's bytes
/// (`runtime::wire::as_bytes`, no unsafe cast).
trait Datagrams {
    /// The transport's name in errors.
    const NAME: &'static str;
    fn send_datagram(&self, bytes: &[u8]) -> std::io::Result<usize>;
    fn recv_datagram(&self, buf: &mut [u8]) -> std::io::Result<usize>;
    /// Connects to the peer with what it printed after `ready`.
    fn connect_peer(&mut self, ready: &str) -> anyhow::Result<()>;
}

impl<S: Datagrams, Tx: Pod, Rx: Pod> Endpoint<Tx, Rx> for S {
    fn send(&mut self, value: &Tx) -> anyhow::Result<()> {
        self.send_datagram(as_bytes(value))
            .with_context(|| format!("{} send", S::NAME))?;
        Ok(())
    }

    fn receive(&mut self) -> anyhow::Result<Rx> {
        let mut buf = [0u8; 256];
        let n = self
            .recv_datagram(&mut buf)
            .with_context(|| format!("{} receive", S::NAME))?;
        Ok(from_bytes(&buf[..n])?)
    }

    fn connect_peer(&mut self, ready: &str) -> anyhow::Result<()> {
        Datagrams::connect_peer(self, ready)
    }
}

struct UdsEndpoint {
    socket: UnixDatagram,
    peer_path: PathBuf,
}

const UDS_PARENT: &str = "ping.sock";
const UDS_PEER: &str = "pong.sock";

impl UdsEndpoint {
    fn bind(dir: &Path, own: &str, peer: &str) -> anyhow::Result<Self> {
        let own_path = dir.join(own);
        let socket = UnixDatagram::bind(&own_path)
            .with_context(|| format!("cannot bind {}", own_path.display()))?;
        socket.set_read_timeout(Some(Duration::from_nanos(RECEIVE_TIMEOUT_NS)))?;
        Ok(Self {
            socket,
            peer_path: dir.join(peer),
        })
    }

    fn connect(&self) -> anyhow::Result<()> {
        self.socket
            .connect(&self.peer_path)
            .with_context(|| format!("cannot connect to {}", self.peer_path.display()))
    }
}

impl Datagrams for UdsEndpoint {
    const NAME: &'static str = "uds";

    fn send_datagram(&self, bytes: &[u8]) -> std::io::Result<usize> {
        self.socket.send(bytes)
    }

    fn recv_datagram(&self, buf: &mut [u8]) -> std::io::Result<usize> {
        self.socket.recv(buf)
    }

    fn connect_peer(&mut self, _ready: &str) -> anyhow::Result<()> {
        self.connect()
    }
}

struct UdpEndpoint {
    socket: UdpSocket,
}

impl UdpEndpoint {
    fn bind() -> anyhow::Result<Self> {
        let socket = UdpSocket::bind("127.0.0.1:0").context("cannot bind a UDP socket")?;
        socket.set_read_timeout(Some(Duration::from_nanos(RECEIVE_TIMEOUT_NS)))?;
        Ok(Self { socket })
    }

    fn port(&self) -> anyhow::Result<u16> {
        Ok(self.socket.local_addr()?.port())
    }

    fn connect(&self, port: u16) -> anyhow::Result<()> {
        self.socket
            .connect(("127.0.0.1", port))
            .with_context(|| format!("cannot connect to 127.0.0.1:{port}"))
    }
}

impl Datagrams for UdpEndpoint {
    const NAME: &'static str = "udp";

    fn send_datagram(&self, bytes: &[u8]) -> std::io::Result<usize> {
        self.socket.send(bytes)
    }

    fn recv_datagram(&self, buf: &mut [u8]) -> std::io::Result<usize> {
        self.socket.recv(buf)
    }

    fn connect_peer(&mut self, ready: &str) -> anyhow::Result<()> {
        let port = ready
            .trim()
            .parse::<u16>()
            .with_context(|| format!("peer sent no UDP port after ready: {ready:?}"))?;
        self.connect(port)
    }
}

// ---------------------------------------------------------------------------------------
// The answering process.

/// `hil bench peer`: answers every Sample with a Command until the end-of-run Sample.
pub fn run_peer(args: &PeerArgs) -> anyhow::Result<i32> {
    if let Some(cpu) = args.cpu {
        pin_to_cpu(cpu)?;
    }
    let rendezvous = args.rendezvous.as_str();
    match args.transport {
        Transport::Seqlock => pong(
            SeqlockEndpoint::<Command, Sample>::open(Path::new(rendezvous), Side::Peer)?,
            args.warmup,
            "",
        ),
        Transport::Iceoryx2Poll | Transport::Iceoryx2Small => pong(
            RawEndpoint::peer(rendezvous, args.transport.raw_qos())?,
            args.warmup,
            "",
        ),
        Transport::Iceoryx2Blackboard => {
            pong(BlackboardEndpoint::peer(rendezvous)?, args.warmup, "")
        }
        Transport::Iceoryx2ChunkSeqlock => {
            pong(ChunkSeqlockEndpoint::peer(rendezvous)?, args.warmup, "")
        }
        Transport::HilSpin
        | Transport::HilSpinThenBlock
        | Transport::HilBlock
        | Transport::HilPredictive => {
            let strategy = args
                .transport
                .wait_strategy()
                .expect("hil rows have a wait strategy");
            pong(HilPeer::open(rendezvous, strategy)?, args.warmup, "")
        }
        Transport::Uds => {
            let endpoint = UdsEndpoint::bind(Path::new(rendezvous), UDS_PEER, UDS_PARENT)?;
            endpoint.connect()?;
            pong(endpoint, args.warmup, "")
        }
        Transport::Udp => {
            let endpoint = UdpEndpoint::bind()?;
            let port = rendezvous
                .parse::<u16>()
                .with_context(|| format!("UDP rendezvous must be a port, got {rendezvous:?}"))?;
            endpoint.connect(port)?;
            let own_port = endpoint.port()?.to_string();
            pong(endpoint, args.warmup, &own_port)
        }
        Transport::Zenoh => bail!(
            "the zenoh row's far end is `hil-zenoh controller` with a hil-block peer, not this peer"
        ),
    }
}

/// Starts `hil bench peer` answering on `transport`.
pub(crate) fn spawn_peer(
    transport: Transport,
    rendezvous: &str,
    warmup: u64,
    cpu: Option<usize>,
) -> anyhow::Result<Peer> {
    let mut args = vec![
        "bench".to_string(),
        "peer".to_string(),
        format!("--transport={}", transport.name()),
        format!("--rendezvous={rendezvous}"),
        format!("--warmup={warmup}"),
    ];
    args.extend(cpu.map(|cpu| format!("--cpu={cpu}")));
    Peer::start(&args)
}

// ---------------------------------------------------------------------------------------
// The measuring process.

/// How one transport is measured.
#[derive(Debug, Clone, Copy)]
struct Plan {
    warmup: u64,
    iterations: u64,
    peer_cpu: Option<usize>,
}

fn ping<E: Endpoint<Sample, Command>>(
    mut endpoint: E,
    transport: Transport,
    rendezvous: &str,
    plan: Plan,
) -> anyhow::Result<Measured> {
    let mut peer = spawn_peer(transport, rendezvous, plan.warmup, plan.peer_cpu)?;
    let ready = peer.expect_line("ready")?;
    endpoint.connect_peer(&ready)?;
    let measured = ping_pong(
        &mut endpoint,
        std::slice::from_mut(&mut peer),
        plan.warmup,
        plan.iterations,
    )?;
    peer.finish()?;
    Ok(measured)
}

fn measure(transport: Transport, plan: Plan) -> anyhow::Result<Measured> {
    let instance = runtime::names::unique_instance("bench");
    match transport {
        Transport::Seqlock => {
            let path = PathBuf::from(format!("/dev/shm/gantry-hil-{instance}.seqlock"));
            let result = SeqlockEndpoint::<Sample, Command>::open(&path, Side::Parent)
                .and_then(|endpoint| ping(endpoint, transport, &path.display().to_string(), plan));
            let _ = std::fs::remove_file(&path);
            result
        }
        Transport::Iceoryx2Poll | Transport::Iceoryx2Small => {
            let result = RawEndpoint::parent(&instance, transport.raw_qos())
                .and_then(|endpoint| ping(endpoint, transport, &instance, plan));
            runtime::ipc::cleanup_instance(&instance)?;
            result
        }
        Transport::Iceoryx2Blackboard => {
            let result = BlackboardEndpoint::parent(&instance)
                .and_then(|endpoint| ping(endpoint, transport, &instance, plan));
            runtime::ipc::cleanup_instance(&instance)?;
            result
        }
        Transport::Iceoryx2ChunkSeqlock => {
            let result = ChunkSeqlockEndpoint::parent(&instance)
                .and_then(|endpoint| ping(endpoint, transport, &instance, plan));
            runtime::ipc::cleanup_instance(&instance)?;
            result
        }
        Transport::HilSpin
        | Transport::HilSpinThenBlock
        | Transport::HilBlock
        | Transport::HilPredictive => {
            let strategy = transport
                .wait_strategy()
                .expect("hil rows have a wait strategy");
            let result = HilParent::open(&instance, strategy, 1)
                .and_then(|endpoint| ping(endpoint, transport, &instance, plan));
            runtime::ipc::cleanup_instance(&instance)?;
            result
        }
        Transport::Uds => {
            let dir = std::env::temp_dir().join(format!("gantry-hil-{instance}"));
            std::fs::create_dir_all(&dir)
                .with_context(|| format!("cannot create {}", dir.display()))?;
            let result = UdsEndpoint::bind(&dir, UDS_PARENT, UDS_PEER)
                .and_then(|endpoint| ping(endpoint, transport, &dir.display().to_string(), plan));
            let _ = std::fs::remove_dir_all(&dir);
            result
        }
        Transport::Udp => {
            let endpoint = UdpEndpoint::bind()?;
            let port = endpoint.port()?.to_string();
            ping(endpoint, transport, &port, plan)
        }
        Transport::Zenoh => {
            let program = crate::zenoh::bridge_program()?;
            crate::zenoh::measure(&program, plan.warmup, plan.iterations, plan.peer_cpu)
        }
    }
}

/// What a row measured over the rounds so far.
struct RowRounds {
    transport: Transport,
    histogram: LatencyHistogram,
    /// Each round's median [ns].
    p50_ns: Vec<u64>,
    cpu_parent_ns: u64,
    cpu_peer_ns: u64,
    wall_ns: u64,
}

impl RowRounds {
    fn new(transport: Transport) -> Self {
        Self {
            transport,
            histogram: LatencyHistogram::new(),
            p50_ns: Vec::new(),
            cpu_parent_ns: 0,
            cpu_peer_ns: 0,
            wall_ns: 0,
        }
    }

    fn add(&mut self, measured: &Measured) {
        self.histogram.merge(&measured.histogram);
        self.p50_ns.push(measured.round_trip().p50);
        self.cpu_parent_ns += measured.cpu_parent_ns;
        self.cpu_peer_ns += measured.cpu_peer_ns;
        self.wall_ns += measured.wall_ns;
    }
}

/// The median of `values` (the mean of the middle two for an even count); `None` if empty.
fn median(values: &[f64]) -> Option<f64> {
    let mut sorted = values.to_vec();
    sorted.sort_by(f64::total_cmp);
    let n = sorted.len();
    match n {
        0 => None,
        _ if n % 2 == 1 => Some(sorted[n / 2]),
        _ => Some((sorted[n / 2 - 1] + sorted[n / 2]) / 2.0),
    }
}

/// Round trips recorded in round `round` of `rounds`: `iterations` shared out, the first
/// rounds taking one more when it does not divide.
fn round_share(iterations: u64, rounds: u64, round: u64) -> u64 {
    iterations / rounds + u64::from(round < iterations % rounds)
}

/// One row of the transport table.
#[derive(Debug, Clone, Serialize)]
struct TransportRow {
    transport: &'static str,
    /// Wait strategy of a `hil-*` row.
    wait: Option<String>,
    /// The row of the default controller wait strategy.
    default: bool,
    samples: u64,
    #[serde(flatten)]
    latency: Latency,
    /// CPU time of both processes over the recorded round trips [s].
    cpu_s: f64,
    cpu_parent_s: f64,
    cpu_peer_s: f64,
    /// Wall time of the recorded round trips [s].
    wall_s: f64,
    /// CPU time per round trip, both processes [ns].
    cpu_ns_per_round_trip: f64,
    /// Each round's median [ns].
    round_p50_ns: Vec<u64>,
    /// p50 divided by the seqlock's p50: the median over the rounds of that ratio within
    /// one round (a host that changed its speed between rounds skews pooled medians, not
    /// the ratios of one round).
    p50_over_seqlock: Option<f64>,
    /// The same ratio in each round (this row's median over the seqlock's of that round).
    p50_over_seqlock_rounds: Vec<f64>,
    /// p99.9 divided by the Unix socket's p99.9.
    p999_over_uds: Option<f64>,
}

#[derive(Debug, Clone, Serialize)]
struct TransportTable {
    iterations: u64,
    warmup: u64,
    rounds: u64,
    /// CPUs of the measuring process and the peer, if pinned.
    pin: Vec<usize>,
    /// /proc/loadavg (1, 5, 15 min) when the run started: other load skews every row.
    load_average: String,
    rows: Vec<TransportRow>,
    /// The hil wait strategy with the lowest median round trip.
    best_p50_wait: Option<String>,
    /// The hil wait strategy with the lowest p99.9 round trip.
    best_p999_wait: Option<String>,
}

/// `hil bench transport`.
pub fn run_transport(args: &TransportArgs) -> anyhow::Result<i32> {
    if args.iterations == 0 {
        bail!("--iterations must be at least 1");
    }
    if args.rounds == 0 || args.rounds > args.iterations {
        bail!(
            "--rounds must be between 1 and --iterations ({}), got {}",
            args.iterations,
            args.rounds
        );
    }
    let peer_cpu = match args.pin.as_slice() {
        [] => None,
        [parent_cpu, peer_cpu] => {
            pin_to_cpu(*parent_cpu)?;
            Some(*peer_cpu)
        }
        _ => bail!("--pin takes two CPUs: PARENT,PEER"),
    };
    let load_average = load_average();
    let mut measured_rows = Vec::new();
    for transport in ALL_TRANSPORTS
        .into_iter()
        .filter(|t| args.only.is_empty() || args.only.contains(t))
    {
        if transport == Transport::Zenoh && args.only.is_empty() {
            if let Err(missing) = crate::zenoh::bridge_program() {
                eprintln!("hil bench transport: zenoh row left out: {missing}");
                continue;
            }
        }
        measured_rows.push(RowRounds::new(transport));
    }
    for round in 0..args.rounds {
        let plan = Plan {
            warmup: args.warmup,
            iterations: round_share(args.iterations, args.rounds, round),
            peer_cpu,
        };
        for row in &mut measured_rows {
            let name = row.transport.name();
            if !args.json {
                eprintln!(
                    "hil bench transport: round {}/{}: {name} ({} + {} round trips)",
                    round + 1,
                    args.rounds,
                    plan.warmup,
                    plan.iterations
                );
            }
            let measured = measure(row.transport, plan)
                .with_context(|| format!("transport {name}, round {}", round + 1))?;
            if measured.histogram.len() != plan.iterations {
                bail!(
                    "transport {name}, round {}: {} round trips recorded, {} sent",
                    round + 1,
                    measured.histogram.len(),
                    plan.iterations
                );
            }
            row.add(&measured);
        }
    }
    let default_wait = default_controller_wait();
    let mut rows: Vec<TransportRow> = measured_rows
        .iter()
        .map(|row| {
            let wait = row.transport.wait_strategy();
            let p = row.histogram.summary();
            let cpu_ns = row.cpu_parent_ns + row.cpu_peer_ns;
            TransportRow {
                transport: row.transport.name(),
                wait: wait.map(|w| w.to_string()),
                default: wait.is_some_and(|w| {
                    std::mem::discriminant(&w) == std::mem::discriminant(&default_wait)
                }),
                samples: p.count,
                latency: Latency::new(&p),
                cpu_s: cpu_ns as f64 / 1e9,
                cpu_parent_s: row.cpu_parent_ns as f64 / 1e9,
                cpu_peer_s: row.cpu_peer_ns as f64 / 1e9,
                wall_s: row.wall_ns as f64 / 1e9,
                cpu_ns_per_round_trip: cpu_ns as f64 / p.count.max(1) as f64,
                round_p50_ns: row.p50_ns.clone(),
                p50_over_seqlock: None,
                p50_over_seqlock_rounds: Vec::new(),
                p999_over_uds: None,
            }
        })
        .collect();
    let find = |name: &str| rows.iter().find(|r| r.transport == name).cloned();
    let (seqlock, uds) = (find("seqlock"), find("uds"));
    for row in &mut rows {
        row.p50_over_seqlock_rounds = seqlock.as_ref().map_or_else(Vec::new, |s| {
            row.round_p50_ns
                .iter()
                .zip(&s.round_p50_ns)
                .map(|(&p50, &seqlock_p50)| p50 as f64 / seqlock_p50.max(1) as f64)
                .collect()
        });
        row.p50_over_seqlock = median(&row.p50_over_seqlock_rounds);
        row.p999_over_uds = uds
            .as_ref()
            .map(|u| row.latency.p999_ns as f64 / u.latency.p999_ns.max(1) as f64);
    }
    let best_by = |key: fn(&TransportRow) -> u64| {
        rows.iter()
            .filter(|r| r.wait.is_some())
            .min_by_key(|r| key(r))
            .and_then(|r| r.wait.clone())
    };
    let table = TransportTable {
        iterations: args.iterations,
        warmup: args.warmup,
        rounds: args.rounds,
        pin: args.pin.clone(),
        load_average,
        best_p50_wait: best_by(|r| r.latency.p50_ns),
        best_p999_wait: best_by(|r| r.latency.p999_ns),
        rows,
    };
    runtime::report::print_table(&table, args.json, render)?;
    Ok(0)
}

fn render(table: &TransportTable) -> String {
    let ratio = |r: Option<f64>| r.map_or("-".to_string(), |r| format!("{r:.2}"));
    let spread = |rounds: &[f64]| {
        let lowest = rounds.iter().copied().reduce(f64::min);
        let highest = rounds.iter().copied().reduce(f64::max);
        match (lowest, highest) {
            (Some(lo), Some(hi)) => format!("{lo:.2}-{hi:.2}"),
            _ => "-".to_string(),
        }
    };
    let mut out = format!(
        "Round trip Sample -> Command between two processes, {} recorded per row in {} rounds \
         taken in turn by every row, each after {} warm-up (us; CPU = both processes over the \
         recorded part, cores = CPU s / wall s; p50 / seqlock = the median over the rounds of \
         that ratio within one round, per round = its lowest and highest)\n\
         load average at start {}; {}\n\n",
        table.iterations,
        table.rounds,
        table.warmup,
        table.load_average,
        match table.pin.as_slice() {
            [a, b] => format!("measuring process on CPU {a}, peer on CPU {b}"),
            _ => "not pinned".to_string(),
        }
    );
    let mut rows = MarkdownTable::new(&[
        "transport",
        "wait",
        "p50",
        "p90",
        "p99",
        "p99.9",
        "max",
        "CPU s",
        "CPU cores",
        "CPU us/rt",
        "p50 / seqlock",
        "per round",
        "p99.9 / uds",
    ]);
    for row in &table.rows {
        let wait = match (&row.wait, row.default) {
            (Some(w), true) => format!("{w} (default)"),
            (Some(w), false) => w.clone(),
            (None, _) => "-".to_string(),
        };
        rows.row(
            [row.transport.to_string(), wait]
                .into_iter()
                .chain(row.latency.cells())
                .chain([
                    format!("{:.3}", row.cpu_s),
                    format!("{:.2}", row.cpu_s / row.wall_s.max(1e-9)),
                    format!("{:.2}", row.cpu_ns_per_round_trip / 1000.0),
                    ratio(row.p50_over_seqlock),
                    spread(&row.p50_over_seqlock_rounds),
                    ratio(row.p999_over_uds),
                ]),
        );
    }
    out.push_str(&rows.into_text());
    if let (Some(p50), Some(p999)) = (&table.best_p50_wait, &table.best_p999_wait) {
        out.push_str(&format!(
            "\nbest hil wait strategy here: p50 {p50}, p99.9 {p999}\n"
        ));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unix_sockets_carry_whole_messages_and_reject_short_datagrams() {
        let dir = std::env::temp_dir().join(runtime::names::unique_instance("bench-uds-test"));
        std::fs::create_dir_all(&dir).unwrap();
        let mut parent = UdsEndpoint::bind(&dir, UDS_PARENT, UDS_PEER).unwrap();
        let peer = UdsEndpoint::bind(&dir, UDS_PEER, UDS_PARENT).unwrap();
        peer.connect().unwrap();
        Endpoint::<Sample, Command>::connect_peer(&mut parent, "").unwrap();
        let mut peer = peer;
        let sample = Sample {
            seq: 7,
            publish_ns: 11,
            encoder_counts: [1, -2, 3, -4],
            current_q_a: [0.5, -0.25, f64::MAX, 0.0],
            status: runtime::wire::SAMPLE_END_OF_RUN,
            n_encoders: 2,
            n_drives: 2,
            ..Sample::default()
        };
        Endpoint::<Sample, Command>::send(&mut parent, &sample).unwrap();
        let received: Sample = Endpoint::<Command, Sample>::receive(&mut peer).unwrap();
        assert_eq!(received, sample);
        peer.socket.send(&[0u8; 12]).unwrap();
        let err = Endpoint::<Sample, Command>::receive(&mut parent)
            .unwrap_err()
            .to_string();
        std::fs::remove_dir_all(&dir).unwrap();
        assert!(err.contains("received 12 bytes"), "{err}");
    }

    #[test]
    fn rounds_share_the_round_trips_and_the_ratio_is_the_median_round() {
        let shares: Vec<u64> = (0..3).map(|r| round_share(301, 3, r)).collect();
        assert_eq!(shares, [101, 100, 100]);
        assert_eq!(shares.iter().sum::<u64>(), 301);
        assert_eq!(median(&[]), None);
        assert_eq!(median(&[3.0, 1.0, 2.0]), Some(2.0));
        assert_eq!(median(&[4.0, 1.0, 3.0, 2.0]), Some(2.5));
    }

    #[test]
    fn the_hil_rows_cover_every_wait_strategy_and_mark_the_default() {
        let strategies: Vec<WaitStrategy> = ALL_TRANSPORTS
            .iter()
            .filter_map(|t| t.wait_strategy())
            .collect();
        assert_eq!(strategies.len(), 4);
        let default = default_controller_wait();
        assert!(strategies
            .iter()
            .any(|s| std::mem::discriminant(s) == std::mem::discriminant(&default)));
    }
}
