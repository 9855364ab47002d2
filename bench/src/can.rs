//! `hil bench can`: round-trip latency of a CANopen bus cycle over SocketCAN (vcan) next
//! to the shared-memory round trip measured between the same two processes in the same run.
//!
//! The measuring process opens the CAN interface, then spawns this executable again as
//! `hil bench can-peer` (the pattern of `hil bench transport`). The peer first answers
//! Samples with Commands over our runtime's default path (`HilServices`, the default
//! controller wait strategy: the `shm` row, measured by the same code as `hil bench
//! transport`), then runs `--nodes` real [`DriveNode`]s on one socket of the interface.
//! The measuring process boots them with the real [`Master`] to operation enabled, then
//! runs `warmup + cycles` bus cycles back to back, each:
//!
//! 1. SYNC (with the master's heartbeat when it is due), then every node's TPDO1 and
//!    TPDO2 until [`Master::cycle_complete`]: row `vcan-sync-tpdo`;
//! 2. the voltage RPDO2 of every node (a different uq each cycle), then an SDO upload of
//!    the last node's 0x2000:2 (voltage command uq). The peer handles its nodes' frames in
//!    arrival order on one socket, so the answer comes after every node took its RPDO, and
//!    its value proves the RPDO of this cycle was applied: row `vcan-full-cycle` (SYNC ->
//!    TPDOs -> RPDOs -> read-back).
//!
//! The `wire-*` rows are computed, not measured: the time the frames of each cycle (every
//! frame sent and received in it, with exact stuff bits as can-utils' `canframelen`) take
//! on a real bus at `--bitrate`. vcan itself has no bit timing.
//!
//! The measured part of the bus cycles is framed by an NMT start to all nodes (a no-op for
//! operational nodes; the peer starts its CPU clock there) and ends with an NMT stop to all
//! nodes (the peer prints its CPU time and exits). A cycle whose TPDOs or read-back do not
//! arrive within [`CYCLE_TIMEOUT_NS`] counts as lost; its late frames are drained before
//! the next SYNC.

use std::path::Path;
use std::time::Duration;

use anyhow::{anyhow, bail, Context};
use can_bridge::drive::{DriveConfig, DriveNode, VoltageCommand};
use can_bridge::frame::{
    CanFrame, Message, NmtCommand, NmtState, NmtTarget, NodeId, SdoRequest, SdoResponse,
};
use can_bridge::io::{RecvError, SocketCanBus};
use can_bridge::master::{Master, MasterConfig, MasterEvent, MAX_NODES};
use can_bridge::od::index;
use can_bridge::timing::{frame_bits, BusTiming, Stuffing};
use runtime::clock::{monotonic_ns, process_cpu_ns};
use runtime::stats::{LatencyHistogram, Percentiles};
use serde::Serialize;

use crate::harness::endpoint::{default_controller_wait, HilParent, HilPeer};
use crate::harness::peer::{Peer, ToParent};
use crate::harness::round_trip::{ping_pong, pong, Measured};
use crate::harness::table::{load_average, Latency, MarkdownTable};

/// A bus cycle whose answers take longer than this is lost [ns] (the TCG VM stalls a
/// process for tens of milliseconds now and then).
pub const CYCLE_TIMEOUT_NS: u64 = 1_000_000_000;
/// The nodes must reach operation enabled within this time [ns].
const BOOT_TIMEOUT_NS: u64 = 30_000_000_000;
/// Boot cycles are paced at this period [ns].
const BOOT_PERIOD_NS: u64 = 2_000_000;
/// Heartbeat and watchdog timeouts of master and drives [ms]: generous, since the cycles
/// run back to back and an emulated VM stalls now and then.
const WATCHDOG_MS: u16 = 2_000;
/// The peer gives up when the bus is silent this long [ns].
const PEER_SILENCE_NS: u64 = 60_000_000_000;

/// `hil bench can` arguments.
#[derive(Debug, Clone, clap::Args)]
pub struct CanArgs {
    /// CAN interface (vcan or real; must exist and be up).
    #[arg(long, default_value = "vcan0")]
    pub iface: String,
    /// Drive nodes (1 to 4), node ids 1..=N.
    #[arg(long, default_value_t = 2)]
    pub nodes: usize,
    /// Recorded bus cycles, and recorded shared-memory round trips.
    #[arg(long, default_value_t = 2_000)]
    pub cycles: u64,
    /// Cycles and round trips before recording starts.
    #[arg(long, default_value_t = 200)]
    pub warmup: u64,
    /// Bitrate of the real bus the computed `wire-*` rows assume [bit/s].
    #[arg(long, default_value_t = 1_000_000)]
    pub bitrate: u32,
    /// Print JSON (`rows`: transport, measured, samples, lost, p50_ns, p90_ns, p99_ns,
    /// p999_ns, max_ns, cpu_s, p50_over_shm, ...).
    #[arg(long)]
    pub json: bool,
}

/// `hil bench can-peer` arguments (the answering process, started by `hil bench can`).
#[derive(Debug, Clone, clap::Args)]
pub struct CanPeerArgs {
    /// CAN interface of the drive nodes.
    #[arg(long)]
    pub iface: String,
    /// Drive nodes, node ids 1..=N.
    #[arg(long)]
    pub nodes: usize,
    /// Instance name of the shared-memory round trips.
    #[arg(long)]
    pub instance: String,
    /// Shared-memory round trips before the measured part.
    #[arg(long)]
    pub warmup: u64,
}

fn validate(args: &CanArgs) -> anyhow::Result<Vec<NodeId>> {
    if !(1..=MAX_NODES).contains(&args.nodes) {
        bail!("--nodes must be 1 to {MAX_NODES} (got {})", args.nodes);
    }
    if args.cycles == 0 {
        bail!("--cycles must be at least 1");
    }
    if !(1..=1_000_000).contains(&args.bitrate) {
        bail!(
            "--bitrate must be 1 to 1000000 bit/s, classic CAN (got {})",
            args.bitrate
        );
    }
    node_ids(args.nodes)
}

fn node_ids(n_nodes: usize) -> anyhow::Result<Vec<NodeId>> {
    (1..=n_nodes)
        .map(|raw| {
            NodeId::new(raw as u8).map_err(|e| anyhow!("--nodes {n_nodes}: node id {raw}: {e}"))
        })
        .collect()
}

/// Whether this kernel has SocketCAN at all (the `can` module registers /proc/net/can).
fn kernel_has_can() -> bool {
    Path::new("/proc/net/can").exists() || Path::new("/sys/module/can").exists()
}

/// Opens `iface`, with a hint to use the VM when this kernel has no CAN.
fn open_bus(iface: &str) -> anyhow::Result<SocketCanBus> {
    SocketCanBus::open(iface).map_err(|e| {
        let hint = if kernel_has_can() {
            String::new()
        } else {
            format!(
                "; this kernel has no CAN support: run the benchmark inside the vcan VM with \
                 `tests/vm/bench-can.sh --iface {iface} ...` (same arguments)"
            )
        };
        anyhow!("--iface {iface}: {e}{hint}")
    })
}

/// One socket on the bus, counting the wire bits of the frames of the present cycle.
struct BenchBus {
    bus: SocketCanBus,
    /// Bits of the frames sent and received since [`BenchBus::start_cycle`].
    cycle_bits: u64,
    /// Frames dropped at the transport (extended, remote, error frames).
    n_unsupported: u64,
}

impl BenchBus {
    fn new(bus: SocketCanBus) -> Self {
        Self {
            bus,
            cycle_bits: 0,
            n_unsupported: 0,
        }
    }

    fn start_cycle(&mut self) {
        self.cycle_bits = 0;
    }

    /// Sends `frame`; a full transmit queue is retried for up to 10 ms.
    fn send(&mut self, frame: &CanFrame) -> anyhow::Result<()> {
        self.bus.send_retrying(frame)?;
        self.cycle_bits += u64::from(frame_bits(frame, Stuffing::Exact));
        Ok(())
    }

    /// Waits at most `timeout` for a frame; unsupported frames are counted and skipped.
    fn recv(&mut self, timeout: Duration) -> anyhow::Result<Option<CanFrame>> {
        loop {
            match self.bus.recv_timeout(timeout) {
                Ok(Some(frame)) => {
                    self.cycle_bits += u64::from(frame_bits(&frame, Stuffing::Exact));
                    return Ok(Some(frame));
                }
                Ok(None) => return Ok(None),
                Err(RecvError::Unsupported { .. }) => self.n_unsupported += 1,
                Err(e) => return Err(e.into()),
            }
        }
    }

    /// Reads and discards whatever is queued on the socket.
    fn drain(&mut self) -> anyhow::Result<()> {
        while self.recv(Duration::ZERO)?.is_some() {}
        Ok(())
    }
}

/// Time left until `deadline_ns`, at least 1 µs (a zero timeout would not wait).
fn until(deadline_ns: u64) -> Duration {
    Duration::from_nanos(deadline_ns.saturating_sub(monotonic_ns()).max(1_000))
}

/// The master side of the bus cycles.
struct MasterRig {
    bus: BenchBus,
    master: Master,
    out: Vec<CanFrame>,
}

impl MasterRig {
    fn new(bus: BenchBus, nodes: &[NodeId]) -> anyhow::Result<Self> {
        let mut config = MasterConfig::new(nodes)?;
        config.node_heartbeat_timeout_ms = WATCHDOG_MS;
        config.drive_consumer_timeout_ms = WATCHDOG_MS;
        config.step_timeout_ns = 200_000_000;
        Ok(Self {
            bus,
            master: Master::new(config),
            out: Vec::with_capacity(64),
        })
    }

    /// Sends what the master queued in `self.out`.
    fn send_out(&mut self) -> anyhow::Result<()> {
        for frame_idx in 0..self.out.len() {
            let frame = self.out[frame_idx];
            self.bus.send(&frame)?;
        }
        self.out.clear();
        Ok(())
    }

    /// Feeds a received frame to the master and sends what it answers (boot steps).
    fn on_frame(&mut self, frame: &CanFrame) -> anyhow::Result<()> {
        // Malformed frames are counted by the master; the bench goes on.
        let _ = self.master.on_frame(frame, monotonic_ns());
        let out = &mut self.out;
        self.master.flush(&mut |frame| out.push(frame));
        self.send_out()
    }

    fn begin_cycle(&mut self) -> anyhow::Result<u64> {
        let out = &mut self.out;
        let sync_ns = monotonic_ns();
        self.master
            .begin_cycle(sync_ns, &mut |frame| out.push(frame));
        self.send_out()?;
        Ok(sync_ns)
    }

    fn send_commands(&mut self) -> anyhow::Result<()> {
        let out = &mut self.out;
        self.master.send_commands(&mut |frame| out.push(frame));
        self.send_out()
    }

    /// Fails on an event that means a node left operation (during the measured cycles).
    fn check_events(&mut self, booting: bool) -> anyhow::Result<()> {
        while let Some(event) = self.master.pop_event() {
            let fatal = match event {
                // (Given-up answers, only when counting: a round trip paired wrongly.)
                MasterEvent::BootFailed { .. }
                | MasterEvent::SdoAborted { .. }
                | MasterEvent::Lost { .. }
                | MasterEvent::AnswersGivenUp { .. } => true,
                MasterEvent::Faulted { .. } | MasterEvent::Emergency { .. } => !booting,
                MasterEvent::BootUp { .. }
                | MasterEvent::Started { .. }
                | MasterEvent::Enabled { .. } => false,
            };
            if fatal {
                bail!("CAN master: {event}");
            }
        }
        Ok(())
    }

    /// Boots the nodes to operation enabled, with boot cycles every [`BOOT_PERIOD_NS`].
    fn boot(&mut self) -> anyhow::Result<()> {
        let give_up_ns = monotonic_ns() + BOOT_TIMEOUT_NS;
        while !self.master.all_enabled() {
            let cycle_end_ns = self.begin_cycle()? + BOOT_PERIOD_NS;
            while monotonic_ns() < cycle_end_ns {
                if let Some(frame) = self.bus.recv(until(cycle_end_ns))? {
                    self.on_frame(&frame)?;
                }
            }
            self.send_commands()?;
            self.check_events(true)?;
            if monotonic_ns() > give_up_ns {
                let phases: Vec<String> = (0..self.master.config().n_nodes())
                    .filter_map(|idx| self.master.phase(idx).map(|p| format!("{p:?}")))
                    .collect();
                bail!(
                    "the drive nodes did not reach operation enabled within {} s (phases: {})",
                    BOOT_TIMEOUT_NS / 1_000_000_000,
                    phases.join(", ")
                );
            }
        }
        Ok(())
    }

    /// Receives until `done` or `deadline_ns`; returns when `done` became true.
    fn receive_until(
        &mut self,
        deadline_ns: u64,
        mut done: impl FnMut(&Master, &CanFrame) -> bool,
    ) -> anyhow::Result<Option<u64>> {
        loop {
            let now_ns = monotonic_ns();
            if now_ns > deadline_ns {
                return Ok(None);
            }
            if let Some(frame) = self.bus.recv(until(deadline_ns))? {
                let _ = self.master.on_frame(&frame, monotonic_ns());
                if done(&self.master, &frame) {
                    return Ok(Some(monotonic_ns()));
                }
            }
        }
    }

    /// Lets late frames of a lost cycle arrive and feeds them to the master.
    fn settle(&mut self) -> anyhow::Result<()> {
        let end_ns = monotonic_ns() + 100_000_000;
        while monotonic_ns() < end_ns {
            if let Some(frame) = self.bus.recv(until(end_ns))? {
                self.on_frame(&frame)?;
            }
        }
        Ok(())
    }

    fn nmt_all(&mut self, command: NmtCommand) -> anyhow::Result<()> {
        let frame = Message::Nmt {
            command,
            target: NmtTarget::All,
        }
        .encode();
        self.bus.send(&frame)
    }
}

/// What the bus cycles measured.
struct CanMeasured {
    sync_tpdo: LatencyHistogram,
    full_cycle: LatencyHistogram,
    wire_sync_tpdo: LatencyHistogram,
    wire_full_cycle: LatencyHistogram,
    lost_sync_tpdo: u64,
    lost_full_cycle: u64,
    cpu_bench_ns: u64,
    cpu_peer_ns: u64,
    /// Mean bits on the wire per recorded full cycle.
    bits_per_full_cycle: f64,
}

/// The uq voltage sent in cycle `cycle_idx` [mV]: changes every cycle (so the read-back
/// proves the RPDO of this cycle arrived) and stays far below any voltage limit.
fn cycle_uq_mv(cycle_idx: u64) -> i32 {
    1_000 + (cycle_idx % 1_000) as i32
}

fn run_cycles(
    rig: &mut MasterRig,
    timing: BusTiming,
    warmup: u64,
    cycles: u64,
    peer: &mut Peer,
) -> anyhow::Result<CanMeasured> {
    let n_nodes = rig.master.config().n_nodes();
    let last_node = rig
        .master
        .config()
        .nodes()
        .last()
        .ok_or_else(|| anyhow!("no drive nodes"))?;
    let read_back = Message::SdoRequest {
        node: last_node,
        request: SdoRequest::Upload {
            index: index::VOLTAGE_COMMAND,
            sub: 2,
        },
    }
    .encode();
    let mut measured = CanMeasured {
        sync_tpdo: LatencyHistogram::new(),
        full_cycle: LatencyHistogram::new(),
        wire_sync_tpdo: LatencyHistogram::new(),
        wire_full_cycle: LatencyHistogram::new(),
        lost_sync_tpdo: 0,
        lost_full_cycle: 0,
        cpu_bench_ns: 0,
        cpu_peer_ns: 0,
        bits_per_full_cycle: 0.0,
    };
    let mut cpu_start_ns = 0;
    let mut sum_full_cycle_bits = 0u64;
    for cycle_idx in 0..warmup + cycles {
        let recorded = cycle_idx >= warmup;
        if cycle_idx == warmup {
            rig.nmt_all(NmtCommand::Start)?;
            cpu_start_ns = process_cpu_ns();
        }
        let uq_mv = cycle_uq_mv(cycle_idx);
        for drive_idx in 0..n_nodes {
            rig.master.set_voltage(
                drive_idx,
                VoltageCommand {
                    ud_v: 0.0,
                    uq_v: f64::from(uq_mv) / 1000.0,
                },
            );
        }
        rig.bus.start_cycle();
        let sync_ns = rig.begin_cycle()?;
        let give_up_ns = sync_ns + CYCLE_TIMEOUT_NS;
        let tpdo_ns = if rig.master.cycle_complete() {
            Some(monotonic_ns())
        } else {
            rig.receive_until(give_up_ns, |master, _| master.cycle_complete())?
        };
        let Some(tpdo_ns) = tpdo_ns else {
            if recorded {
                measured.lost_sync_tpdo += 1;
                measured.lost_full_cycle += 1;
            }
            rig.settle()?;
            rig.check_events(false)?;
            continue;
        };
        let tpdo_bits = rig.bus.cycle_bits;
        rig.send_commands()?;
        rig.bus.send(&read_back)?;
        let mut read_value = None;
        let ack_ns = rig.receive_until(give_up_ns, |_, frame| match Message::decode(frame) {
            Ok(Message::SdoResponse {
                node,
                response:
                    SdoResponse::Upload {
                        index: index::VOLTAGE_COMMAND,
                        sub: 2,
                        data,
                        ..
                    },
            }) if node == last_node => {
                read_value = Some(i32::from_le_bytes(data));
                true
            }
            _ => false,
        })?;
        rig.check_events(false)?;
        if recorded {
            measured.sync_tpdo.record((tpdo_ns - sync_ns) as i64);
            measured
                .wire_sync_tpdo
                .record(timing.bits_time_ns(tpdo_bits) as i64);
        }
        match (ack_ns, read_value) {
            (Some(ack_ns), Some(value)) => {
                if value != uq_mv {
                    bail!(
                        "node {last_node} reports uq = {value} mV after the RPDO of cycle \
                         {cycle_idx}, which sent {uq_mv} mV"
                    );
                }
                if recorded {
                    measured.full_cycle.record((ack_ns - sync_ns) as i64);
                    measured
                        .wire_full_cycle
                        .record(timing.bits_time_ns(rig.bus.cycle_bits) as i64);
                    sum_full_cycle_bits += rig.bus.cycle_bits;
                }
            }
            _ => {
                if recorded {
                    measured.lost_full_cycle += 1;
                }
                rig.settle()?;
            }
        }
    }
    measured.cpu_bench_ns = process_cpu_ns() - cpu_start_ns;
    rig.nmt_all(NmtCommand::Stop)?;
    measured.cpu_peer_ns = peer.cpu_ns()?;
    measured.bits_per_full_cycle =
        sum_full_cycle_bits as f64 / measured.full_cycle.len().max(1) as f64;
    Ok(measured)
}

/// One row of the table.
#[derive(Debug, Clone, Serialize)]
struct CanRow {
    /// Stable key: `shm`, `vcan-sync-tpdo`, `vcan-full-cycle`, `wire-sync-tpdo`,
    /// `wire-full-cycle`.
    transport: &'static str,
    /// What the row times.
    label: String,
    /// Measured (true) or computed from the frames' bit lengths (false).
    measured: bool,
    /// Cycles (round trips) that were to be recorded.
    cycles: u64,
    /// Recorded values.
    samples: u64,
    /// Cycles whose answers did not arrive within the cycle timeout.
    lost: u64,
    #[serde(flatten)]
    latency: Latency,
    /// CPU time of both processes over the recorded part [s]; the two vcan rows share one
    /// measured part; `None` for computed rows.
    cpu_s: Option<f64>,
    /// p50 divided by the shared-memory p50.
    p50_over_shm: f64,
}

#[derive(Debug, Clone, Serialize)]
struct CanTable {
    iface: String,
    nodes: usize,
    cycles: u64,
    warmup: u64,
    bitrate_bps: u32,
    /// Wait strategy of the shared-memory round trips.
    shm_wait: String,
    /// /proc/loadavg (1, 5, 15 min) when the run started.
    load_average: String,
    /// Mean bits on the wire per full bus cycle (exact stuffing).
    bits_per_full_cycle: f64,
    /// Frames the bench's socket dropped (extended, remote, error frames).
    unsupported_frames: u64,
    rows: Vec<CanRow>,
}

fn row(
    transport: &'static str,
    label: String,
    measured: bool,
    cycles: u64,
    lost: u64,
    p: &Percentiles,
    cpu_s: Option<f64>,
) -> CanRow {
    CanRow {
        transport,
        label,
        measured,
        cycles,
        samples: p.count,
        lost,
        latency: Latency::new(p),
        cpu_s,
        p50_over_shm: 0.0,
    }
}

/// `hil bench can`.
pub fn run_can(args: &CanArgs) -> anyhow::Result<i32> {
    let nodes = validate(args)?;
    let timing = BusTiming::new(args.bitrate);
    let mut bus = BenchBus::new(open_bus(&args.iface)?);
    bus.drain()?;
    let load_average = load_average();
    let instance = runtime::names::unique_instance("bench-can");
    let shm_wait = default_controller_wait();
    let result = (|| -> anyhow::Result<(Measured, CanMeasured, MasterRig)> {
        let mut endpoint = HilParent::open(&instance, shm_wait, 1)?;
        let mut peer = Peer::start(&[
            "bench".to_string(),
            "can-peer".to_string(),
            format!("--iface={}", args.iface),
            format!("--nodes={}", args.nodes),
            format!("--instance={instance}"),
            format!("--warmup={}", args.warmup),
        ])?;
        peer.expect_line("ready")?;
        if !args.json {
            eprintln!(
                "hil bench can: shared memory, {} + {} round trips",
                args.warmup, args.cycles
            );
        }
        let shm = ping_pong(
            &mut endpoint,
            std::slice::from_mut(&mut peer),
            args.warmup,
            args.cycles,
        )
        .context("shared-memory round trips")?;
        peer.expect_line("ready")?;
        if !args.json {
            eprintln!(
                "hil bench can: booting {} node(s) on {}, then {} + {} bus cycles",
                args.nodes, args.iface, args.warmup, args.cycles
            );
        }
        let mut rig = MasterRig::new(bus, &nodes)?;
        rig.boot()?;
        let can = run_cycles(&mut rig, timing, args.warmup, args.cycles, &mut peer)
            .context("bus cycles")?;
        peer.finish()?;
        Ok((shm, can, rig))
    })();
    runtime::ipc::cleanup_instance(&instance)?;
    let (shm, can, rig) = result?;

    let cycles = args.cycles;
    let shm_cpu_s = shm.cpu_ns() as f64 / 1e9;
    let can_cpu_s = (can.cpu_bench_ns + can.cpu_peer_ns) as f64 / 1e9;
    let bitrate = format_bitrate(args.bitrate);
    let mut rows = vec![
        row(
            "shm",
            format!("shm Sample -> Command ({shm_wait})"),
            true,
            cycles,
            cycles - shm.round_trip().count,
            &shm.round_trip(),
            Some(shm_cpu_s),
        ),
        row(
            "vcan-sync-tpdo",
            "vcan SYNC -> last TPDO".to_string(),
            true,
            cycles,
            can.lost_sync_tpdo,
            &can.sync_tpdo.summary(),
            Some(can_cpu_s),
        ),
        row(
            "vcan-full-cycle",
            "vcan SYNC -> TPDOs -> RPDOs -> read-back".to_string(),
            true,
            cycles,
            can.lost_full_cycle,
            &can.full_cycle.summary(),
            Some(can_cpu_s),
        ),
        row(
            "wire-sync-tpdo",
            format!("wire time SYNC -> last TPDO at {bitrate} (computed)"),
            false,
            cycles,
            can.lost_sync_tpdo,
            &can.wire_sync_tpdo.summary(),
            None,
        ),
        row(
            "wire-full-cycle",
            format!("wire time full cycle at {bitrate} (computed)"),
            false,
            cycles,
            can.lost_full_cycle,
            &can.wire_full_cycle.summary(),
            None,
        ),
    ];
    let shm_p50 = rows[0].latency.p50_ns.max(1) as f64;
    for r in &mut rows {
        r.p50_over_shm = r.latency.p50_ns as f64 / shm_p50;
    }
    let table = CanTable {
        iface: args.iface.clone(),
        nodes: args.nodes,
        cycles,
        warmup: args.warmup,
        bitrate_bps: args.bitrate,
        shm_wait: shm_wait.to_string(),
        load_average,
        bits_per_full_cycle: can.bits_per_full_cycle,
        unsupported_frames: rig.bus.n_unsupported,
        rows,
    };
    runtime::report::print_table(&table, args.json, render)?;
    Ok(0)
}

fn format_bitrate(bitrate_bps: u32) -> String {
    if bitrate_bps.is_multiple_of(1_000_000) {
        format!("{} Mbit/s", bitrate_bps / 1_000_000)
    } else if bitrate_bps.is_multiple_of(1_000) {
        format!("{} kbit/s", bitrate_bps / 1_000)
    } else {
        format!("{bitrate_bps} bit/s")
    }
}

fn render(table: &CanTable) -> String {
    let mut out = format!(
        "CAN bus cycle over {} with {} drive node(s) next to the shared-memory round trip, \
         same two processes, {} recorded after {} warm-up (us; CPU = both processes over \
         the recorded part, shared by the two vcan rows)\n\
         load average at start {}; {:.0} bits on the wire per full cycle\n\n",
        table.iface,
        table.nodes,
        table.cycles,
        table.warmup,
        table.load_average,
        table.bits_per_full_cycle,
    );
    let mut rows = MarkdownTable::new(&[
        "round trip",
        "p50",
        "p90",
        "p99",
        "p99.9",
        "max",
        "samples",
        "lost",
        "CPU s",
        "p50 / shm",
    ]);
    for r in &table.rows {
        rows.row(
            [r.label.clone()]
                .into_iter()
                .chain(r.latency.cells())
                .chain([
                    format!("{}/{}", r.samples, r.cycles),
                    r.lost.to_string(),
                    r.cpu_s.map_or("-".to_string(), |cpu| format!("{cpu:.3}")),
                    format!("{:.1}", r.p50_over_shm),
                ]),
        );
    }
    out.push_str(&rows.into_text());
    out
}

// ---------------------------------------------------------------------------------------
// The answering process.

/// `hil bench can-peer`: answers the shared-memory round trips, then runs the drive nodes
/// on the bus until the NMT stop to all nodes.
pub fn run_can_peer(args: &CanPeerArgs) -> anyhow::Result<i32> {
    let ids = node_ids(args.nodes)?;
    let mut bus = open_bus(&args.iface)?;
    pong(
        HilPeer::open(&args.instance, default_controller_wait())?,
        args.warmup,
        "",
    )?;
    let now_ns = monotonic_ns();
    let mut nodes: Vec<DriveNode> = ids
        .iter()
        .map(|&id| {
            let mut config = DriveConfig::new(id);
            config.sync_timeout_ns = u64::from(WATCHDOG_MS) * 1_000_000;
            config.rpdo_timeout_ns = u64::from(WATCHDOG_MS) * 1_000_000;
            DriveNode::new(config, now_ns)
        })
        .collect();
    // Stale frames from before the nodes existed are not theirs.
    while bus.recv_timeout(Duration::ZERO).ok().flatten().is_some() {}
    let mut to_parent = ToParent::new();
    to_parent.ready("")?;

    let mut out: Vec<CanFrame> = Vec::with_capacity(64);
    let mut cpu_start_ns = None;
    let mut n_dropped = 0u64;
    let mut was_operational = false;
    let mut last_frame_ns = monotonic_ns();
    let mut peer_bus = BenchBus::new(bus);
    loop {
        let got = peer_bus.recv(Duration::from_millis(1))?;
        let now_ns = monotonic_ns();
        if let Some(frame) = got {
            last_frame_ns = now_ns;
            if was_operational && cpu_start_ns.is_none() && is_nmt_all(&frame, NmtCommand::Start) {
                cpu_start_ns = Some(process_cpu_ns());
            }
            for node in &mut nodes {
                if node.on_frame(&frame, now_ns).is_err() {
                    n_dropped += 1;
                }
            }
        } else if now_ns - last_frame_ns > PEER_SILENCE_NS {
            bail!(
                "bench can-peer: no frame on {} for {} s",
                args.iface,
                PEER_SILENCE_NS / 1_000_000_000
            );
        }
        for node in &mut nodes {
            node.poll(now_ns, &mut |frame| out.push(frame));
            while node.pop_event().is_some() {}
        }
        for frame in &out {
            peer_bus.send(frame)?;
        }
        out.clear();
        was_operational |= nodes.iter().all(|n| n.nmt_state() == NmtState::Operational);
        if was_operational && nodes.iter().all(|n| n.nmt_state() == NmtState::Stopped) {
            break;
        }
    }
    let cpu_ns = cpu_start_ns.map_or(0, |start| process_cpu_ns() - start);
    if n_dropped > 0 {
        eprintln!("hil bench can-peer: the drive nodes dropped {n_dropped} frame(s)");
    }
    to_parent.cpu_ns(cpu_ns)?;
    Ok(0)
}

fn is_nmt_all(frame: &CanFrame, command: NmtCommand) -> bool {
    matches!(
        Message::decode(frame),
        Ok(Message::Nmt { command: c, target: NmtTarget::All }) if c == command
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn args() -> CanArgs {
        CanArgs {
            iface: "vcan0".to_string(),
            nodes: 2,
            cycles: 10,
            warmup: 0,
            bitrate: 1_000_000,
            json: false,
        }
    }

    #[test]
    fn bad_flags_are_named_in_the_error() {
        type Change = fn(&mut CanArgs);
        let cases: [(Change, &str); 4] = [
            (|a| a.nodes = 0, "--nodes must be 1 to 4 (got 0)"),
            (|a| a.nodes = 5, "--nodes must be 1 to 4 (got 5)"),
            (|a| a.cycles = 0, "--cycles must be at least 1"),
            (|a| a.bitrate = 2_000_000, "--bitrate must be 1 to 1000000"),
        ];
        for (change, message) in cases {
            let mut bad = args();
            change(&mut bad);
            let err = validate(&bad).unwrap_err().to_string();
            assert!(err.contains(message), "{err}");
        }
        assert_eq!(validate(&args()).unwrap().len(), 2);
    }

    #[test]
    fn a_missing_interface_is_named_and_hints_at_the_vm_without_can() {
        let err = open_bus("ghnocan7").unwrap_err().to_string();
        assert!(err.contains("--iface ghnocan7"), "{err}");
        assert!(err.contains("ghnocan7 does not exist"), "{err}");
        assert_eq!(
            err.contains("tests/vm/bench-can.sh"),
            !kernel_has_can(),
            "{err}"
        );
    }

    #[test]
    fn the_table_shows_recorded_of_requested_cycles_and_no_cpu_for_computed_rows() {
        let p = Percentiles {
            count: 9,
            min: 900,
            p50: 1_000,
            p90: 2_000,
            p99: 3_000,
            p999: 4_000,
            max: 5_000,
            mean: 1_500.0,
        };
        let table = CanTable {
            iface: "vcan0".to_string(),
            nodes: 2,
            cycles: 10,
            warmup: 0,
            bitrate_bps: 1_000_000,
            shm_wait: "block".to_string(),
            load_average: String::new(),
            bits_per_full_cycle: 500.0,
            unsupported_frames: 0,
            rows: vec![
                row("shm", "shm".to_string(), true, 10, 1, &p, Some(0.25)),
                row("wire-sync-tpdo", "wire".to_string(), false, 10, 1, &p, None),
            ],
        };
        let text = render(&table);
        assert!(text.contains(
            "| round trip | p50 | p90 | p99 | p99.9 | max | samples | lost | CPU s | p50 / shm |\n\
             | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |\n"
        ));
        assert!(text.contains("| shm | 1.0 | 2.0 | 3.0 | 4.0 | 5.0 | 9/10 | 1 | 0.250 | 0.0 |\n"));
        assert!(text.contains("| wire | 1.0 | 2.0 | 3.0 | 4.0 | 5.0 | 9/10 | 1 | - | 0.0 |\n"));
    }

    #[test]
    fn the_read_back_voltage_changes_every_cycle_within_limits() {
        for cycle_idx in 0..5_000u64 {
            let uq_mv = cycle_uq_mv(cycle_idx);
            assert_ne!(uq_mv, cycle_uq_mv(cycle_idx + 1));
            assert!((1_000..2_000).contains(&uq_mv));
        }
    }
}
