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
//! - `hil-*`: our runtime's path (`HilServices`, `Sender::send`, `wait::receive_next`) with
//!   one wait strategy on both sides. Ping-pong has no period, so the predictive strategy
//!   gets no expected arrival and behaves as spin-then-block with its spin budget.
//! - `iceoryx2-poll`: a plain iceoryx2 publisher and subscriber per direction, busy polling,
//!   no event notifier.
//! - `uds`: a blocking Unix datagram socket pair (named sockets).
//! - `udp`: blocking UDP sockets on 127.0.0.1.
//! - `seqlock`: two cache-line slots in a shared file, busy polling a sequence counter.

use std::io::{BufRead, BufReader, Write};
use std::net::UdpSocket;
use std::os::unix::net::UnixDatagram;
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdout, Stdio};
use std::time::Duration;

use anyhow::{anyhow, bail, Context};
use runtime::clock::monotonic_ns;
use runtime::iceoryx2::port::publisher::Publisher;
use runtime::iceoryx2::port::subscriber::Subscriber;
use runtime::iceoryx2::prelude::*;
use runtime::iceoryx2::service::ipc;
use runtime::iceoryx2::service::port_factory::publish_subscribe::PortFactory;
use runtime::ipc::{create_node, HilServices, Receiver, Sender};
use runtime::stats::{LatencyHistogram, Percentiles};
use runtime::wait::{receive_next, WaitStrategy};
use runtime::wire::{Command, Sample, SAMPLE_END_OF_RUN};
use serde::Serialize;

use super::seqlock::{SeqlockEndpoint, Side};
use super::{process_cpu_ns, us};

/// How long a peer waits for the measuring side's services.
const PEER_STARTUP: Duration = Duration::from_secs(10);

/// A receive that sees nothing for this long fails the benchmark [ns].
pub const RECEIVE_TIMEOUT_NS: u64 = 5_000_000_000;

/// `hil bench transport` arguments.
#[derive(Debug, Clone, clap::Args)]
pub struct TransportArgs {
    /// Recorded round trips per transport.
    #[arg(long, default_value_t = 20_000)]
    pub iterations: u64,
    /// Round trips per transport before recording starts.
    #[arg(long, default_value_t = 2_000)]
    pub warmup: u64,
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
}

const ALL_TRANSPORTS: [Transport; 8] = [
    Transport::Seqlock,
    Transport::Iceoryx2Poll,
    Transport::HilSpin,
    Transport::HilSpinThenBlock,
    Transport::HilBlock,
    Transport::HilPredictive,
    Transport::Uds,
    Transport::Udp,
];

impl Transport {
    /// Name in tables and on the command line.
    pub(super) fn name(self) -> &'static str {
        match self {
            Self::Seqlock => "seqlock",
            Self::Iceoryx2Poll => "iceoryx2-poll",
            Self::HilSpin => "hil-spin",
            Self::HilSpinThenBlock => "hil-spin-then-block",
            Self::HilBlock => "hil-block",
            Self::HilPredictive => "hil-predictive",
            Self::Uds => "uds",
            Self::Udp => "udp",
        }
    }

    /// The wait strategy of a `hil-*` row.
    pub(super) fn wait_strategy(self) -> Option<WaitStrategy> {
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

/// The wait strategy a single controller uses unless a scenario says otherwise (the
/// default scenario's one controller on at least two CPUs, as the benchmarks measure).
pub(super) fn default_controller_wait() -> WaitStrategy {
    runtime::scenario::Scenario::default_scenario().controller_wait(0, 2)
}

/// Marker for wire types that may be copied as raw bytes.
///
/// # Safety
/// The type must be `#[repr(C)]` without padding bytes, and every bit pattern of its size
/// must be a valid value.
pub unsafe trait Pod: Copy + 'static {}

// SAFETY: `#[repr(C)]`, 128 bytes of u64/i64/f64 fields followed by u32 + u16 + u16 (no
// padding, size asserted in runtime::wire); every bit pattern is a valid integer or float.
unsafe impl Pod for Sample {}
// SAFETY: `#[repr(C)]`, 128 bytes of u64/f64 fields followed by two u32 (no padding, size
// asserted in runtime::wire); every bit pattern is a valid integer or float.
unsafe impl Pod for Command {}

fn bytes_of<T: Pod>(value: &T) -> &[u8] {
    // SAFETY: `T: Pod` has no padding, so all `size_of::<T>()` bytes are initialised.
    unsafe { std::slice::from_raw_parts((value as *const T).cast::<u8>(), size_of::<T>()) }
}

fn from_bytes<T: Pod>(bytes: &[u8]) -> anyhow::Result<T> {
    if bytes.len() != size_of::<T>() {
        bail!(
            "received {} bytes, expected a {}-byte message",
            bytes.len(),
            size_of::<T>()
        );
    }
    // SAFETY: the length matches and any bit pattern is a valid `T: Pod`; unaligned read.
    Ok(unsafe { std::ptr::read_unaligned(bytes.as_ptr().cast::<T>()) })
}

/// One side of a transport, sending `Tx` and receiving `Rx`.
pub trait Endpoint<Tx, Rx> {
    /// Sends one message.
    fn send(&mut self, value: &Tx) -> anyhow::Result<()>;
    /// Waits for the next message (at most [`RECEIVE_TIMEOUT_NS`]).
    fn receive(&mut self) -> anyhow::Result<Rx>;
    /// Completes the connection with what the peer printed after `ready`.
    fn connect_peer(&mut self, _ready: &str) -> anyhow::Result<()> {
        Ok(())
    }
}

// ---------------------------------------------------------------------------------------
// Our runtime's path.

pub(super) struct HilEndpoint<Tx, Rx>
where
    Tx: core::fmt::Debug + ZeroCopySend + Copy + 'static,
    Rx: core::fmt::Debug + ZeroCopySend + Copy + 'static,
{
    // Ports first: fields drop in order, ports before their services and node.
    sender: Sender<ipc::Service, Tx>,
    receiver: Receiver<ipc::Service, Rx>,
    strategy: WaitStrategy,
    /// Subscribers every send must reach (the peers).
    n_receivers: usize,
    _services: HilServices<ipc::Service>,
    _node: Node<ipc::Service>,
}

/// The measuring side of a `hil-*` row: publishes Samples, receives Commands.
pub(super) fn hil_parent(
    instance: &str,
    strategy: WaitStrategy,
) -> anyhow::Result<HilEndpoint<Sample, Command>> {
    let node = create_node::<ipc::Service>(instance, "bench-ping")?;
    // The measuring side stands in for the plant: it owns the services.
    let services = HilServices::create(&node, instance)?;
    Ok(HilEndpoint {
        sender: services.sample_publisher()?,
        receiver: services.command_subscriber()?,
        strategy,
        n_receivers: 1,
        _services: services,
        _node: node,
    })
}

pub(super) fn hil_peer(
    instance: &str,
    strategy: WaitStrategy,
) -> anyhow::Result<HilEndpoint<Command, Sample>> {
    let node = create_node::<ipc::Service>(instance, "bench-pong")?;
    let services = HilServices::open(&node, instance, PEER_STARTUP)?;
    Ok(HilEndpoint {
        sender: services.command_publisher()?,
        receiver: services.sample_subscriber()?,
        strategy,
        n_receivers: 1,
        _services: services,
        _node: node,
    })
}

impl<Tx, Rx> HilEndpoint<Tx, Rx>
where
    Tx: core::fmt::Debug + ZeroCopySend + Copy + 'static,
    Rx: core::fmt::Debug + ZeroCopySend + Copy + 'static,
{
    /// Every send must reach `n_receivers` subscribers (fan-out to several peers).
    pub(super) fn with_receivers(mut self, n_receivers: usize) -> Self {
        self.n_receivers = n_receivers;
        self
    }
}

impl<Tx, Rx> Endpoint<Tx, Rx> for HilEndpoint<Tx, Rx>
where
    Tx: core::fmt::Debug + ZeroCopySend + Copy + 'static,
    Rx: core::fmt::Debug + ZeroCopySend + Copy + 'static,
{
    fn send(&mut self, value: &Tx) -> anyhow::Result<()> {
        let delivered = self.sender.send(value, self.n_receivers)?;
        if delivered < self.n_receivers {
            bail!(
                "{}: only {delivered} of {} peers got the message",
                self.sender.service(),
                self.n_receivers
            );
        }
        Ok(())
    }

    fn receive(&mut self) -> anyhow::Result<Rx> {
        receive_next(
            &self.receiver,
            self.strategy,
            None,
            monotonic_ns() + RECEIVE_TIMEOUT_NS,
        )?
        .ok_or_else(|| anyhow!("{}: no message within 5 s", self.receiver.service()))
    }
}

// ---------------------------------------------------------------------------------------
// Raw iceoryx2, busy polling.

const RAW_SAMPLE_SERVICE: &str = "bench/raw/sample";
const RAW_COMMAND_SERVICE: &str = "bench/raw/command";

struct RawEndpoint<Tx, Rx>
where
    Tx: core::fmt::Debug + ZeroCopySend + Copy + 'static,
    Rx: core::fmt::Debug + ZeroCopySend + Copy + 'static,
{
    publisher: Publisher<ipc::Service, Tx, ()>,
    subscriber: Subscriber<ipc::Service, Rx, ()>,
    _tx_service: PortFactory<ipc::Service, Tx, ()>,
    _rx_service: PortFactory<ipc::Service, Rx, ()>,
    _node: Node<ipc::Service>,
}

fn raw_endpoint<Tx, Rx>(
    instance: &str,
    node_name: &str,
    tx_service: &str,
    rx_service: &str,
) -> anyhow::Result<RawEndpoint<Tx, Rx>>
where
    Tx: core::fmt::Debug + ZeroCopySend + Copy + 'static,
    Rx: core::fmt::Debug + ZeroCopySend + Copy + 'static,
{
    let node = create_node::<ipc::Service>(instance, node_name)?;
    let name = |text: &str| {
        ServiceName::new(text).map_err(|e| anyhow!("invalid service name {text:?}: {e:?}"))
    };
    let tx = node
        .service_builder(&name(tx_service)?)
        .publish_subscribe::<Tx>()
        .open_or_create()
        .map_err(|e| anyhow!("cannot open service {tx_service:?}: {e:?}"))?;
    let rx = node
        .service_builder(&name(rx_service)?)
        .publish_subscribe::<Rx>()
        .open_or_create()
        .map_err(|e| anyhow!("cannot open service {rx_service:?}: {e:?}"))?;
    Ok(RawEndpoint {
        publisher: tx
            .publisher_builder()
            .create()
            .map_err(|e| anyhow!("cannot create a publisher on {tx_service:?}: {e:?}"))?,
        subscriber: rx
            .subscriber_builder()
            .create()
            .map_err(|e| anyhow!("cannot create a subscriber on {rx_service:?}: {e:?}"))?,
        _tx_service: tx,
        _rx_service: rx,
        _node: node,
    })
}

impl<Tx, Rx> Endpoint<Tx, Rx> for RawEndpoint<Tx, Rx>
where
    Tx: core::fmt::Debug + ZeroCopySend + Copy + 'static,
    Rx: core::fmt::Debug + ZeroCopySend + Copy + 'static,
{
    fn send(&mut self, value: &Tx) -> anyhow::Result<()> {
        let sample = self
            .publisher
            .loan_uninit()
            .map_err(|e| anyhow!("iceoryx2 loan failed: {e:?}"))?;
        let delivered = sample
            .write_payload(*value)
            .send()
            .map_err(|e| anyhow!("iceoryx2 send failed: {e:?}"))?;
        if delivered < 1 {
            bail!("iceoryx2: the peer did not get the message");
        }
        Ok(())
    }

    fn receive(&mut self) -> anyhow::Result<Rx> {
        poll_iceoryx2(
            &self.subscriber,
            || "iceoryx2".to_string(),
            |payload| Ok(*payload),
        )
    }
}

/// Busy-polls `subscriber` until a message arrives and returns `take(payload)`; an error
/// naming `what()` after [`RECEIVE_TIMEOUT_NS`] (built only then: no allocation while
/// measuring).
pub(super) fn poll_iceoryx2<T, R>(
    subscriber: &Subscriber<ipc::Service, T, ()>,
    what: impl Fn() -> String,
    take: impl Fn(&T) -> anyhow::Result<R>,
) -> anyhow::Result<R>
where
    T: core::fmt::Debug + ZeroCopySend + 'static,
{
    let give_up_ns = monotonic_ns() + RECEIVE_TIMEOUT_NS;
    let mut n_polls = 0u32;
    loop {
        if let Some(sample) = subscriber
            .receive()
            .map_err(|e| anyhow!("{} receive failed: {e:?}", what()))?
        {
            return take(sample.payload());
        }
        n_polls = n_polls.wrapping_add(1);
        if n_polls & 1023 == 0 && monotonic_ns() > give_up_ns {
            bail!(
                "{}: no message within {} s",
                what(),
                RECEIVE_TIMEOUT_NS / 1_000_000_000
            );
        }
        std::hint::spin_loop();
    }
}

// ---------------------------------------------------------------------------------------
// Sockets.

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

impl<Tx: Pod, Rx: Pod> Endpoint<Tx, Rx> for UdsEndpoint {
    fn send(&mut self, value: &Tx) -> anyhow::Result<()> {
        self.socket.send(bytes_of(value)).context("uds send")?;
        Ok(())
    }

    fn receive(&mut self) -> anyhow::Result<Rx> {
        let mut buf = [0u8; 256];
        let n = self.socket.recv(&mut buf).context("uds receive")?;
        from_bytes(&buf[..n])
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

impl<Tx: Pod, Rx: Pod> Endpoint<Tx, Rx> for UdpEndpoint {
    fn send(&mut self, value: &Tx) -> anyhow::Result<()> {
        self.socket.send(bytes_of(value)).context("udp send")?;
        Ok(())
    }

    fn receive(&mut self) -> anyhow::Result<Rx> {
        let mut buf = [0u8; 256];
        let n = self.socket.recv(&mut buf).context("udp receive")?;
        from_bytes(&buf[..n])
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
        Transport::Iceoryx2Poll => pong(
            raw_endpoint::<Command, Sample>(
                rendezvous,
                "bench-pong",
                RAW_COMMAND_SERVICE,
                RAW_SAMPLE_SERVICE,
            )?,
            args.warmup,
            "",
        ),
        Transport::HilSpin
        | Transport::HilSpinThenBlock
        | Transport::HilBlock
        | Transport::HilPredictive => {
            let strategy = args
                .transport
                .wait_strategy()
                .expect("hil rows have a wait strategy");
            pong(hil_peer(rendezvous, strategy)?, args.warmup, "")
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
    }
}

pub(super) fn pong<E: Endpoint<Command, Sample>>(
    mut endpoint: E,
    warmup: u64,
    ready: &str,
) -> anyhow::Result<i32> {
    let mut out = std::io::stdout().lock();
    writeln!(out, "ready {ready}")?;
    out.flush()?;
    let mut cpu_start_ns = None;
    let mut command = Command {
        controller_id: 1,
        drive_mask: 0b11,
        ..Command::default()
    };
    loop {
        let sample = endpoint.receive()?;
        if sample.status & SAMPLE_END_OF_RUN != 0 {
            break;
        }
        if sample.seq == warmup {
            cpu_start_ns = Some(process_cpu_ns());
        }
        command.sample_seq = sample.seq;
        endpoint.send(&command)?;
    }
    let cpu_ns = cpu_start_ns.map_or(0, |start| process_cpu_ns() - start);
    writeln!(out, "cpu_ns {cpu_ns}")?;
    out.flush()?;
    Ok(0)
}

// ---------------------------------------------------------------------------------------
// The measuring process.

/// The peer process; killed and reaped if dropped before it finished.
pub(super) struct Peer {
    child: Child,
    stdout: BufReader<ChildStdout>,
    finished: bool,
}

impl Peer {
    /// Starts `hil bench peer` answering on `transport`.
    pub(super) fn spawn(
        transport: Transport,
        rendezvous: &str,
        warmup: u64,
        cpu: Option<usize>,
    ) -> anyhow::Result<Self> {
        let mut args = vec![
            "bench".to_string(),
            "peer".to_string(),
            format!("--transport={}", transport.name()),
            format!("--rendezvous={rendezvous}"),
            format!("--warmup={warmup}"),
        ];
        args.extend(cpu.map(|cpu| format!("--cpu={cpu}")));
        Self::start(&args)
    }

    /// Starts this executable with `args` (a hidden `hil bench ...` peer subcommand), its
    /// stdout piped back for the `ready` / `cpu_ns` lines.
    pub(super) fn start(args: &[String]) -> anyhow::Result<Self> {
        use std::os::unix::process::CommandExt;
        let exe = std::env::current_exe().context("cannot find the hil executable")?;
        let mut command = std::process::Command::new(&exe);
        command
            .args(args)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit());
        // SAFETY: prctl is async-signal-safe; the closure allocates nothing.
        unsafe {
            command.pre_exec(|| {
                libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
                Ok(())
            });
        }
        let mut child = command
            .spawn()
            .with_context(|| format!("cannot start the bench peer ({})", exe.display()))?;
        let stdout = BufReader::new(child.stdout.take().expect("stdout is piped"));
        Ok(Self {
            child,
            stdout,
            finished: false,
        })
    }

    /// Reads the next line and returns what follows `key`.
    pub(super) fn expect_line(&mut self, key: &str) -> anyhow::Result<String> {
        let mut line = String::new();
        self.stdout.read_line(&mut line)?;
        match line.strip_prefix(key) {
            Some(rest) => Ok(rest.trim().to_string()),
            None => bail!("bench peer exited or said {line:?} instead of {key:?}"),
        }
    }

    /// Reads the `cpu_ns` line the peer prints after a measured part [ns].
    pub(super) fn cpu_ns(&mut self) -> anyhow::Result<u64> {
        let cpu = self.expect_line("cpu_ns ")?;
        cpu.parse::<u64>()
            .with_context(|| format!("bench peer sent CPU time {cpu:?}"))
    }

    /// Reads the peer's last `cpu_ns` line and waits for its exit.
    pub(super) fn cpu_and_finish(mut self) -> anyhow::Result<u64> {
        let cpu = self.cpu_ns()?;
        self.finish()?;
        Ok(cpu)
    }

    /// Waits for the peer's exit.
    pub(super) fn finish(mut self) -> anyhow::Result<()> {
        let status = self.child.wait()?;
        self.finished = true;
        if !status.success() {
            bail!("bench peer failed ({status})");
        }
        Ok(())
    }
}

impl Drop for Peer {
    fn drop(&mut self) {
        if !self.finished {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

/// What one transport measured.
pub(super) struct Measured {
    pub(super) round_trip: Percentiles,
    pub(super) cpu_parent_ns: u64,
    pub(super) cpu_peer_ns: u64,
    pub(super) wall_ns: u64,
}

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
    let mut peer = Peer::spawn(transport, rendezvous, plan.warmup, plan.peer_cpu)?;
    let ready = peer.expect_line("ready")?;
    endpoint.connect_peer(&ready)?;
    let measured = ping_pong(&mut endpoint, &mut peer, plan.warmup, plan.iterations)?;
    peer.finish()?;
    Ok(measured)
}

/// Sends `warmup + iterations` Samples one at a time to a peer that answers each with a
/// Command (`pong`), records the last `iterations` round trips, then sends the end-of-run
/// Sample and reads the peer's CPU time.
pub(super) fn ping_pong<E: Endpoint<Sample, Command>>(
    endpoint: &mut E,
    peer: &mut Peer,
    warmup: u64,
    iterations: u64,
) -> anyhow::Result<Measured> {
    let mut histogram = LatencyHistogram::new();
    let mut sample = Sample {
        n_encoders: 2,
        n_drives: 2,
        ..Sample::default()
    };
    let mut cpu_start_ns = 0;
    let mut wall_start_ns = 0;
    for seq in 0..warmup + iterations {
        if seq == warmup {
            cpu_start_ns = process_cpu_ns();
            wall_start_ns = monotonic_ns();
        }
        let start_ns = monotonic_ns();
        sample.seq = seq;
        sample.publish_ns = start_ns;
        endpoint.send(&sample)?;
        loop {
            let command = endpoint.receive()?;
            if command.sample_seq == seq {
                break;
            }
            if command.sample_seq > seq {
                bail!(
                    "got an answer to sample {} before sending it",
                    command.sample_seq
                );
            }
        }
        if seq >= warmup {
            histogram.record((monotonic_ns() - start_ns) as i64);
        }
    }
    let wall_ns = monotonic_ns() - wall_start_ns;
    let cpu_parent_ns = process_cpu_ns() - cpu_start_ns;
    sample.seq = warmup + iterations;
    sample.status = SAMPLE_END_OF_RUN;
    endpoint.send(&sample)?;
    let cpu_peer_ns = peer.cpu_ns()?;
    Ok(Measured {
        round_trip: histogram.summary(),
        cpu_parent_ns,
        cpu_peer_ns,
        wall_ns,
    })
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
        Transport::Iceoryx2Poll => {
            let result = raw_endpoint::<Sample, Command>(
                &instance,
                "bench-ping",
                RAW_SAMPLE_SERVICE,
                RAW_COMMAND_SERVICE,
            )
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
            let result = hil_parent(&instance, strategy)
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
    }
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
    min_ns: u64,
    p50_ns: u64,
    p90_ns: u64,
    p99_ns: u64,
    p999_ns: u64,
    max_ns: u64,
    mean_ns: f64,
    /// CPU time of both processes over the recorded round trips [s].
    cpu_s: f64,
    cpu_parent_s: f64,
    cpu_peer_s: f64,
    /// Wall time of the recorded round trips [s].
    wall_s: f64,
    /// CPU time per round trip, both processes [ns].
    cpu_ns_per_round_trip: f64,
    /// p50 divided by the seqlock's p50.
    p50_over_seqlock: Option<f64>,
    /// p99.9 divided by the Unix socket's p99.9.
    p999_over_uds: Option<f64>,
}

#[derive(Debug, Clone, Serialize)]
struct TransportTable {
    iterations: u64,
    warmup: u64,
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
    let peer_cpu = match args.pin.as_slice() {
        [] => None,
        [parent_cpu, peer_cpu] => {
            pin_to_cpu(*parent_cpu)?;
            Some(*peer_cpu)
        }
        _ => bail!("--pin takes two CPUs: PARENT,PEER"),
    };
    let plan = Plan {
        warmup: args.warmup,
        iterations: args.iterations,
        peer_cpu,
    };
    let load_average = super::load_average();
    let transports: Vec<Transport> = ALL_TRANSPORTS
        .into_iter()
        .filter(|t| args.only.is_empty() || args.only.contains(t))
        .collect();
    let default_wait = default_controller_wait();
    let mut rows = Vec::new();
    for transport in transports {
        if !args.json {
            eprintln!(
                "hil bench transport: {} ({} + {} round trips)",
                transport.name(),
                args.warmup,
                args.iterations
            );
        }
        let measured =
            measure(transport, plan).with_context(|| format!("transport {}", transport.name()))?;
        let wait = transport.wait_strategy();
        let p = measured.round_trip;
        let cpu_ns = measured.cpu_parent_ns + measured.cpu_peer_ns;
        rows.push(TransportRow {
            transport: transport.name(),
            wait: wait.map(|w| w.to_string()),
            default: wait.is_some_and(|w| {
                std::mem::discriminant(&w) == std::mem::discriminant(&default_wait)
            }),
            samples: p.count,
            min_ns: p.min,
            p50_ns: p.p50,
            p90_ns: p.p90,
            p99_ns: p.p99,
            p999_ns: p.p999,
            max_ns: p.max,
            mean_ns: p.mean,
            cpu_s: cpu_ns as f64 / 1e9,
            cpu_parent_s: measured.cpu_parent_ns as f64 / 1e9,
            cpu_peer_s: measured.cpu_peer_ns as f64 / 1e9,
            wall_s: measured.wall_ns as f64 / 1e9,
            cpu_ns_per_round_trip: cpu_ns as f64 / p.count.max(1) as f64,
            p50_over_seqlock: None,
            p999_over_uds: None,
        });
    }
    let find = |name: &str| rows.iter().find(|r| r.transport == name).cloned();
    let (seqlock, uds) = (find("seqlock"), find("uds"));
    for row in &mut rows {
        row.p50_over_seqlock = seqlock
            .as_ref()
            .map(|s| row.p50_ns as f64 / s.p50_ns.max(1) as f64);
        row.p999_over_uds = uds
            .as_ref()
            .map(|u| row.p999_ns as f64 / u.p999_ns.max(1) as f64);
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
        pin: args.pin.clone(),
        load_average,
        best_p50_wait: best_by(|r| r.p50_ns),
        best_p999_wait: best_by(|r| r.p999_ns),
        rows,
    };
    runtime::report::print_table(&table, args.json, render)?;
    Ok(0)
}

fn render(table: &TransportTable) -> String {
    let ratio = |r: Option<f64>| r.map_or("-".to_string(), |r| format!("{r:.1}"));
    let mut out = format!(
        "Round trip Sample -> Command between two processes, {} recorded after {} warm-up \
         (us; CPU = both processes over the recorded part, cores = CPU s / wall s)\n\
         load average at start {}; {}\n\n",
        table.iterations,
        table.warmup,
        table.load_average,
        match table.pin.as_slice() {
            [a, b] => format!("measuring process on CPU {a}, peer on CPU {b}"),
            _ => "not pinned".to_string(),
        }
    );
    out.push_str(
        "| transport | wait | p50 | p90 | p99 | p99.9 | max | CPU s | CPU cores | CPU us/rt | p50 / seqlock | p99.9 / uds |\n",
    );
    out.push_str("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |\n");
    for row in &table.rows {
        let wait = match (&row.wait, row.default) {
            (Some(w), true) => format!("{w} (default)"),
            (Some(w), false) => w.clone(),
            (None, _) => "-".to_string(),
        };
        out.push_str(&format!(
            "| {} | {} | {} | {} | {} | {} | {} | {:.3} | {:.2} | {:.2} | {} | {} |\n",
            row.transport,
            wait,
            us(row.p50_ns),
            us(row.p90_ns),
            us(row.p99_ns),
            us(row.p999_ns),
            us(row.max_ns),
            row.cpu_s,
            row.cpu_s / row.wall_s.max(1e-9),
            row.cpu_ns_per_round_trip / 1000.0,
            ratio(row.p50_over_seqlock),
            ratio(row.p999_over_uds),
        ));
    }
    if let (Some(p50), Some(p999)) = (&table.best_p50_wait, &table.best_p999_wait) {
        out.push_str(&format!(
            "\nbest hil wait strategy here: p50 {p50}, p99.9 {p999}\n"
        ));
    }
    out
}

/// Pins the calling thread (the whole process when single-threaded) to `cpu`.
pub(super) fn pin_to_cpu(cpu: usize) -> anyhow::Result<()> {
    // SAFETY: a zeroed cpu_set_t is a valid empty set; CPU_SET and sched_setaffinity get a
    // valid pointer to it and its size.
    let rc = unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        libc::CPU_SET(cpu, &mut set);
        libc::sched_setaffinity(0, size_of::<libc::cpu_set_t>(), &set)
    };
    if rc != 0 {
        bail!(
            "cannot pin to CPU {cpu}: {}",
            std::io::Error::last_os_error()
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wire_messages_survive_the_byte_copy_sockets_use() {
        let sample = Sample {
            seq: 7,
            publish_ns: 11,
            encoder_counts: [1, -2, 3, -4],
            current_q_a: [0.5, -0.25, f64::MAX, 0.0],
            status: SAMPLE_END_OF_RUN,
            n_encoders: 2,
            n_drives: 2,
            ..Sample::default()
        };
        assert_eq!(from_bytes::<Sample>(bytes_of(&sample)).unwrap(), sample);
        assert!(from_bytes::<Command>(&[0u8; 12])
            .unwrap_err()
            .to_string()
            .contains("12 bytes"));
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
