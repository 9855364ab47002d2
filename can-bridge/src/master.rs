//! The NMT master on the controller's side, pure: boots drives, runs the cycle.
//!
//! Per cycle the caller does, in this order:
//! 1. [`Master::begin_cycle`]: SYNC, master heartbeat, boot steps and timeouts;
//! 2. feed received frames to [`Master::on_frame`] until [`Master::cycle_complete`] (or a
//!    deadline): TPDOs become [`NodeMeasurement`]s;
//! 3. [`Master::set_voltage`] per drive, then [`Master::send_commands`]: RPDO2 per drive.
//!
//! Boot of each node (see `docs/can.md`): NMT reset communication → boot-up → SDO writes
//! (0x1017 heartbeat period, 0x1016:1 consumer of the master's heartbeat, 0x6060 mode) →
//! NMT start → controlwords over RPDO1 following the statusword in TPDO1 (fault reset if
//! needed, shutdown, switch on, enable operation) → operation enabled. Each step is
//! retried after [`MasterConfig::step_timeout_ns`]; after [`MasterConfig::max_retries`]
//! the node is [`NodePhase::Failed`]. A node whose drive faults, sends an EMCY, reboots
//! unexpectedly or whose heartbeat times out stops receiving voltages and waits for
//! [`Master::recover`], which repeats the boot (NMT and fault reset).
//!
//! TPDOs do not say which SYNC they answer. By default those that arrive after a SYNC are
//! its cycle's; with [`MasterConfig::count_answers`] (lockstep) the master counts the
//! SYNCs each drive owes an answer since its NMT start, so a drive that had SYNCs queued
//! is not taken to answer the current one with an earlier one's state.

use core::fmt;

use crate::cia402::{PowerState, CONTROLWORD_FAULT_RESET};
use crate::diag::DropCounters;
use crate::drive::VoltageCommand;
use crate::frame::{
    AbortCode, CanFrame, Emergency, FrameError, Message, NmtCommand, NmtState, NmtTarget, NodeId,
    RxPdo, SdoRequest, SdoResponse, TxPdo, MAX_SYNC_COUNTER,
};
use crate::od::{consumer_heartbeat_raw, index, MODE_DIRECT_VOLTAGE};
use crate::ring::Ring;
use crate::units::Scaling;

/// Most drives one master handles (the plant's `MAX_DRIVES`).
pub const MAX_NODES: usize = 4;

/// Settings of the master.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MasterConfig {
    /// The master's own node id (its heartbeat COB-ID is `0x700 + id`).
    pub node_id: NodeId,
    nodes: [Option<NodeId>; MAX_NODES],
    /// Master heartbeat period \[ms\]; 0 = none.
    pub heartbeat_period_ms: u16,
    /// Heartbeat period written to each drive's 0x1017 \[ms\].
    pub node_heartbeat_period_ms: u16,
    /// A drive is lost when its heartbeat is absent this long \[ms\]; 0 = not monitored.
    pub node_heartbeat_timeout_ms: u16,
    /// Timeout written to each drive's 0x1016:1 for the master's heartbeat \[ms\].
    pub drive_consumer_timeout_ms: u16,
    /// SYNC counter overflow value (2..=240); `None` sends SYNC without a counter.
    pub sync_counter_overflow: Option<u8>,
    /// A boot step without progress for this long is retried \[ns\].
    pub step_timeout_ns: u64,
    /// Retries per step before the node fails.
    pub max_retries: u8,
    /// Process data scaling (must match the drives').
    pub scaling: Scaling,
    /// Attribute each TPDO to the SYNC it answers by counting (lockstep): a drive answers
    /// every SYNC after its NMT start, in order, so while it owes answers to earlier SYNCs
    /// (it had SYNCs queued while it was slow) its TPDOs are not this cycle's. A count
    /// that a never-answered SYNC left one too high is given up once the drive is quiet
    /// for [`answer_quiet_ns`](Self::answer_quiet_ns) after such an answer. Off (the
    /// default, realtime): the TPDOs after a SYNC are its cycle's, the latest data a
    /// master has.
    pub count_answers: bool,
    /// How long a drive that still owes answers must be quiet after an answer to an
    /// earlier SYNC before they are given up \[ns\]: longer than a slow drive stalls while
    /// it works off its queue (python drives on an emulated machine, both in one thread,
    /// were quiet 0.3 s in the middle of it: with 50 ms the master gave up 20 answers still
    /// to come). Only a SYNC that never gets an answer costs this wait, once.
    pub answer_quiet_ns: u64,
}

/// Why a [`MasterConfig`] is refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum MasterConfigError {
    /// No drives given.
    #[error("the CAN master needs at least one drive node")]
    NoNodes,
    /// More than [`MAX_NODES`] drives.
    #[error("the CAN master handles at most {MAX_NODES} drive nodes, {n_nodes} given")]
    TooManyNodes {
        /// Number given.
        n_nodes: usize,
    },
    /// The same node id twice.
    #[error("drive node id {node} is given twice")]
    DuplicateNode {
        /// The repeated id.
        node: NodeId,
    },
    /// A drive uses the master's own node id.
    #[error("drive node id {node} is the master's own node id")]
    NodeIsMaster {
        /// The id.
        node: NodeId,
    },
}

impl MasterConfig {
    /// A master (node id 127) for `nodes`, with defaults: heartbeats every 50 ms with
    /// 150 ms timeouts both ways, SYNC without counter, 50 ms step timeout, 5 retries,
    /// answers not counted (1 s of quiet to give them up when counted).
    pub fn new(nodes: &[NodeId]) -> Result<Self, MasterConfigError> {
        if nodes.is_empty() {
            return Err(MasterConfigError::NoNodes);
        }
        if nodes.len() > MAX_NODES {
            return Err(MasterConfigError::TooManyNodes {
                n_nodes: nodes.len(),
            });
        }
        let mut slots = [None; MAX_NODES];
        for (idx, node) in nodes.iter().enumerate() {
            if nodes[..idx].contains(node) {
                return Err(MasterConfigError::DuplicateNode { node: *node });
            }
            if *node == NodeId::MASTER_DEFAULT {
                return Err(MasterConfigError::NodeIsMaster { node: *node });
            }
            slots[idx] = Some(*node);
        }
        Ok(Self {
            node_id: NodeId::MASTER_DEFAULT,
            nodes: slots,
            heartbeat_period_ms: 50,
            node_heartbeat_period_ms: 50,
            node_heartbeat_timeout_ms: 150,
            drive_consumer_timeout_ms: 150,
            sync_counter_overflow: None,
            step_timeout_ns: 50_000_000,
            max_retries: 5,
            scaling: Scaling::default(),
            count_answers: false,
            answer_quiet_ns: 1_000_000_000,
        })
    }

    /// The drive nodes, in drive index order.
    pub fn nodes(&self) -> impl Iterator<Item = NodeId> + '_ {
        self.nodes.iter().flatten().copied()
    }

    /// Number of drive nodes.
    pub fn n_nodes(&self) -> usize {
        self.nodes.iter().flatten().count()
    }
}

/// Where a node is in its life cycle, as the master sees it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum NodePhase {
    /// NMT reset communication sent; waiting for the boot-up message.
    WaitBootUp,
    /// SDO configuration step `step` in flight.
    Configuring {
        /// Index into the configuration list.
        step: u8,
    },
    /// NMT started; walking the power state machine with controlwords.
    Enabling,
    /// Operation enabled: receives voltages every cycle.
    OperationEnabled,
    /// The drive faulted, sent an EMCY, or rebooted: waits for [`Master::recover`].
    Faulted,
    /// Heartbeat timed out: waits for [`Master::recover`].
    Lost,
    /// A boot step failed (SDO abort or retries exhausted): waits for [`Master::recover`].
    Failed,
}

/// What the master reports for the log.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MasterEvent {
    /// A node sent its boot-up message.
    BootUp {
        /// The node.
        node: NodeId,
    },
    /// A node was configured and started.
    Started {
        /// The node.
        node: NodeId,
    },
    /// A node reached operation enabled.
    Enabled {
        /// The node.
        node: NodeId,
    },
    /// A node's heartbeat timed out.
    Lost {
        /// The node.
        node: NodeId,
    },
    /// A node left operation enabled (or rebooted) on its own.
    Faulted {
        /// The node.
        node: NodeId,
        /// Its power state, if known.
        state: Option<PowerState>,
    },
    /// A node sent an EMCY.
    Emergency {
        /// The node.
        node: NodeId,
        /// Payload.
        emcy: Emergency,
    },
    /// A configuration write was refused.
    SdoAborted {
        /// The node.
        node: NodeId,
        /// Object index.
        index: u16,
        /// Sub-index.
        sub: u8,
        /// Abort code.
        code: AbortCode,
    },
    /// A boot step ran out of retries.
    BootFailed {
        /// The node.
        node: NodeId,
        /// The phase that failed.
        phase: NodePhase,
    },
    /// A node was quiet for [`MasterConfig::answer_quiet_ns`] while it still owed answers
    /// to earlier SYNCs ([`MasterConfig::count_answers`]): those are given up, its last
    /// TPDOs taken for this cycle's.
    AnswersGivenUp {
        /// The node.
        node: NodeId,
        /// The master cycle.
        cycle: u64,
        /// TPDO1 and TPDO2 answers it owed.
        owed: [u32; 2],
    },
}

impl fmt::Display for MasterEvent {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::BootUp { node } => write!(f, "node {node}: boot-up"),
            Self::Started { node } => write!(f, "node {node}: configured, NMT started"),
            Self::Enabled { node } => write!(f, "node {node}: operation enabled"),
            Self::Lost { node } => write!(f, "node {node}: heartbeat lost, voltages stopped"),
            Self::Faulted { node, state } => match state {
                Some(state) => write!(f, "node {node}: left operation enabled, now {state}"),
                None => write!(f, "node {node}: left operation enabled"),
            },
            Self::Emergency { node, emcy } => write!(
                f,
                "node {node}: EMCY {:#06x}, error register {:#04x}",
                emcy.error_code, emcy.error_register
            ),
            Self::SdoAborted {
                node,
                index,
                sub,
                code,
            } => write!(
                f,
                "node {node}: SDO write {index:#06x}:{sub} aborted: {code}"
            ),
            Self::AnswersGivenUp { node, cycle, owed } => write!(
                f,
                "node {node}: quiet in cycle {cycle} while it owed {} TPDO1 and {} TPDO2 of earlier SYNCs: given up (a SYNC it never answered)",
                owed[0], owed[1]
            ),
            Self::BootFailed { node, phase } => {
                write!(f, "node {node}: boot failed in {phase:?} after retries")
            }
        }
    }
}

/// The latest process data of one drive.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct NodeMeasurement {
    /// Position \[counts\], unwrapped from the 32-bit 0x6064 into 64 bits.
    pub position_counts: i64,
    /// Velocity [counts/s].
    pub velocity_counts_per_s: i32,
    /// d-axis current \[A\].
    pub current_d_a: f64,
    /// q-axis current \[A\].
    pub current_q_a: f64,
    /// Statusword.
    pub statusword: u16,
    /// Error code 0x603F (TPDO3).
    pub error_code: u16,
    /// Mode of operation display (TPDO3).
    pub mode_display: i8,
    /// Master cycle ([`Master::cycle`]) in which TPDO1 last arrived; 0 = never.
    pub status_cycle: u64,
    /// Master cycle in which TPDO2 last arrived; 0 = never.
    pub current_cycle: u64,
}

#[derive(Debug, Clone, Copy)]
struct Slot {
    node: NodeId,
    phase: NodePhase,
    step_since_ns: u64,
    retries: u8,
    last_heartbeat_ns: Option<u64>,
    controlword: u16,
    command_mv: (i32, i32),
    /// Target position for RPDO4 \[counts\]; `None`: not sent.
    target_counts: Option<i32>,
    measurement: NodeMeasurement,
    last_raw_position: Option<i32>,
    /// NMT state as last seen (heartbeat, PDOs, NMT start sent, EMCY of a
    /// communication fault); `None` after a reset until the next heartbeat.
    nmt: Option<NmtState>,
    /// Answers owed ([`MasterConfig::count_answers`]): TPDO1 and TPDO2 per SYNC sent since
    /// the NMT start, less those received; `None` when not counting (before the start).
    owed: Option<[u32; 2]>,
    /// Whether a TPDO1 (TPDO2) came in this cycle that answered an earlier SYNC.
    stale_this_cycle: [bool; 2],
    /// When the last TPDO1 or TPDO2 came \[ns\].
    last_pdo_ns: u64,
}

impl Slot {
    /// The NMT start goes out: from the next SYNC on the drive answers every one. A
    /// repeated start keeps the count: a drive slow to take the first one (its heartbeat
    /// still says pre-operational) answers every SYNC after it all the same.
    fn start_counting(&mut self, count_answers: bool) {
        if count_answers && self.owed.is_none() {
            self.owed = Some([0; 2]);
            self.stale_this_cycle = [false; 2];
        }
    }

    /// Whether [`Master::settle_answers`] may give up this drive's owed answers once it
    /// is quiet: it answered an earlier SYNC in this cycle and still owes one.
    fn settles(&self) -> bool {
        self.owed
            .is_some_and(|owed| (0..2).any(|k| self.stale_this_cycle[k] && owed[k] > 0))
    }
}

/// How the counted TPDO kinds index [`Slot::owed`].
const OWED_STATUS: usize = 0;
const OWED_CURRENT: usize = 1;

/// The SDO writes of the configuration phase: (index, sub, value, size).
fn config_steps(config: &MasterConfig) -> [(u16, u8, u32, u8); 3] {
    [
        (
            index::PRODUCER_HEARTBEAT,
            0,
            u32::from(config.node_heartbeat_period_ms),
            2,
        ),
        (
            index::CONSUMER_HEARTBEAT,
            1,
            consumer_heartbeat_raw(Some((config.node_id, config.drive_consumer_timeout_ms))),
            4,
        ),
        (
            index::MODES_OF_OPERATION,
            0,
            u32::from(MODE_DIRECT_VOLTAGE as u8),
            1,
        ),
    ]
}

const TX_CAPACITY: usize = 64;
const EVENT_CAPACITY: usize = 32;

/// The CANopen master for up to [`MAX_NODES`] drives.
#[derive(Debug, Clone)]
pub struct Master {
    config: MasterConfig,
    slots: [Option<Slot>; MAX_NODES],
    cycle: u64,
    /// Which drives sent process data at this cycle's SYNC ([`Master::sends_tpdos`]).
    tpdos_expected: [bool; MAX_NODES],
    sync_counter: u8,
    next_heartbeat_ns: Option<u64>,
    started: bool,
    tx: Ring<CanFrame, TX_CAPACITY>,
    events: Ring<MasterEvent, EVENT_CAPACITY>,
    counters: DropCounters,
    n_stale: u64,
    n_settled: u64,
}

impl Master {
    /// A master; nothing is sent before the first [`begin_cycle`](Self::begin_cycle).
    pub fn new(config: MasterConfig) -> Self {
        let mut slots = [None; MAX_NODES];
        for (slot, node) in slots.iter_mut().zip(config.nodes.iter()) {
            *slot = node.map(|node| Slot {
                node,
                phase: NodePhase::WaitBootUp,
                step_since_ns: 0,
                retries: 0,
                last_heartbeat_ns: None,
                controlword: 0,
                command_mv: (0, 0),
                target_counts: None,
                measurement: NodeMeasurement::default(),
                last_raw_position: None,
                nmt: None,
                owed: None,
                stale_this_cycle: [false; 2],
                last_pdo_ns: 0,
            });
        }
        Self {
            config,
            slots,
            cycle: 0,
            tpdos_expected: [false; MAX_NODES],
            sync_counter: 0,
            next_heartbeat_ns: None,
            started: false,
            tx: Ring::new(),
            events: Ring::new(),
            counters: DropCounters::default(),
            n_stale: 0,
            n_settled: 0,
        }
    }

    /// The settings.
    pub fn config(&self) -> &MasterConfig {
        &self.config
    }

    /// Number of SYNCs sent so far (the present cycle's number).
    pub fn cycle(&self) -> u64 {
        self.cycle
    }

    /// Dropped-frame counters.
    pub fn counters(&self) -> &DropCounters {
        &self.counters
    }

    /// Takes the oldest queued event (for the log).
    pub fn pop_event(&mut self) -> Option<MasterEvent> {
        self.events.pop()
    }

    /// Phase of drive `drive_idx`, `None` past the configured drives.
    pub fn phase(&self, drive_idx: usize) -> Option<NodePhase> {
        self.slot(drive_idx).map(|s| s.phase)
    }

    /// Latest process data of drive `drive_idx`.
    pub fn measurement(&self, drive_idx: usize) -> Option<&NodeMeasurement> {
        self.slot(drive_idx).map(|s| &s.measurement)
    }

    /// NMT state of drive `drive_idx` as last seen on the bus, `None` if unknown.
    pub fn nmt_state(&self, drive_idx: usize) -> Option<NmtState> {
        self.slot(drive_idx).and_then(|s| s.nmt)
    }

    /// Whether drive `drive_idx` sends process data at each SYNC: NMT operational and
    /// started (enabling, enabled, or faulted while still operational).
    pub fn sends_tpdos(&self, drive_idx: usize) -> bool {
        self.slot(drive_idx).is_some_and(|s| {
            s.nmt == Some(NmtState::Operational)
                && matches!(
                    s.phase,
                    NodePhase::Enabling | NodePhase::OperationEnabled | NodePhase::Faulted
                )
        })
    }

    /// Whether every drive that sent process data at this cycle's SYNC and still does
    /// ([`sends_tpdos`](Self::sends_tpdos)) delivered its TPDO1 and TPDO2 after the SYNC,
    /// and at least one did (a drive NMT-started during the cycle answers the next). Unlike
    /// [`cycle_complete`](Self::cycle_complete) a cycle with a faulted or recovering
    /// drive counts: its measurement is there, its voltage is zero.
    pub fn cycle_measured(&self) -> bool {
        let mut n_measured = 0;
        for (idx, slot) in self.slots.iter().enumerate() {
            let Some(slot) = slot else { continue };
            let fresh = slot.measurement.status_cycle == self.cycle
                && slot.measurement.current_cycle == self.cycle;
            if fresh {
                n_measured += 1;
            } else if self.tpdos_expected[idx] && self.sends_tpdos(idx) {
                return false;
            }
        }
        self.cycle > 0 && n_measured > 0
    }

    /// Whether every drive is operation enabled.
    pub fn all_enabled(&self) -> bool {
        self.slots
            .iter()
            .flatten()
            .all(|s| s.phase == NodePhase::OperationEnabled)
    }

    /// Whether every drive is operation enabled and both its TPDO1 and TPDO2 arrived
    /// after this cycle's SYNC.
    pub fn cycle_complete(&self) -> bool {
        self.cycle > 0
            && self.slots.iter().flatten().all(|s| {
                s.phase == NodePhase::OperationEnabled
                    && s.measurement.status_cycle == self.cycle
                    && s.measurement.current_cycle == self.cycle
            })
    }

    /// Sets the voltage for drive `drive_idx`, sent by the next
    /// [`send_commands`](Self::send_commands). Saturates at the 32-bit mV range; NaN
    /// becomes zero.
    pub fn set_voltage(&mut self, drive_idx: usize, command: VoltageCommand) {
        if let Some(slot) = self.slot_mut(drive_idx) {
            slot.command_mv = (
                Scaling::volts_to_mv(command.ud_v),
                Scaling::volts_to_mv(command.uq_v),
            );
        }
    }

    /// Sets the target position 0x607A of drive `drive_idx` (the controller's reference
    /// for its axis), sent as RPDO4 before the voltage by the next
    /// [`send_commands`](Self::send_commands); NaN sends none.
    pub fn set_target_position(&mut self, drive_idx: usize, position_m: f64) {
        let scaling = self.config.scaling;
        if let Some(slot) = self.slot_mut(drive_idx) {
            slot.target_counts = scaling.metres_to_bus(position_m);
        }
    }

    /// Restarts the boot of drive `drive_idx` (NMT reset communication, configuration,
    /// NMT start, fault reset, enable).
    pub fn recover(&mut self, drive_idx: usize, now_ns: u64) {
        let Some(slot) = self.slot_mut(drive_idx) else {
            return;
        };
        let node = slot.node;
        enter(slot, NodePhase::WaitBootUp, now_ns);
        slot.retries = 0;
        slot.last_heartbeat_ns = None;
        slot.nmt = None;
        self.tx.push(nmt(NmtCommand::ResetCommunication, node));
    }

    /// Recovers a [`NodePhase::Faulted`] drive that is still NMT operational without a
    /// reboot: back to enabling, where the next statusword gets a fault reset (rising
    /// bit 7) or the controlwords that lead to operation enabled. Its TPDOs keep coming,
    /// so the cycle goes on meanwhile. Returns `false` (and does nothing) if the drive is
    /// not faulted or not operational; use [`recover`](Self::recover) then.
    pub fn reset_fault(&mut self, drive_idx: usize, now_ns: u64) -> bool {
        let Some(slot) = self.slot_mut(drive_idx) else {
            return false;
        };
        if slot.phase != NodePhase::Faulted || slot.nmt != Some(NmtState::Operational) {
            return false;
        }
        enter(slot, NodePhase::Enabling, now_ns);
        // Without the reset bit, so the fault reset is a rising edge.
        slot.controlword = 0;
        true
    }

    /// Starts a cycle at `now_ns`: SYNC, then heartbeat, boot steps and timeouts.
    pub fn begin_cycle(&mut self, now_ns: u64, out: &mut impl FnMut(CanFrame)) {
        if !self.started {
            self.started = true;
            for slot in self.slots.iter_mut().flatten() {
                enter(slot, NodePhase::WaitBootUp, now_ns);
                self.tx.push(nmt(NmtCommand::ResetCommunication, slot.node));
            }
            let period_ns = u64::from(self.config.heartbeat_period_ms) * 1_000_000;
            self.next_heartbeat_ns = (period_ns > 0).then_some(now_ns);
        }
        self.settle_answers(now_ns);
        self.cycle = self.cycle.wrapping_add(1);
        for idx in 0..MAX_NODES {
            self.tpdos_expected[idx] = self.sends_tpdos(idx);
        }
        for slot in self.slots.iter_mut().flatten() {
            slot.stale_this_cycle = [false; 2];
            if let Some(owed) = slot.owed.as_mut() {
                // Whatever the master believes of the drive meanwhile (a heartbeat sent
                // before it took the NMT start says pre-operational): the bus's order has
                // the start before this SYNC, so the drive answers it.
                for n in owed.iter_mut() {
                    *n = n.saturating_add(1);
                }
            }
        }
        let counter = self.config.sync_counter_overflow.map(|overflow| {
            let overflow = overflow.clamp(2, MAX_SYNC_COUNTER);
            self.sync_counter = if self.sync_counter >= overflow {
                1
            } else {
                self.sync_counter + 1
            };
            self.sync_counter
        });
        out(Message::Sync { counter }.encode());
        self.heartbeat_if_due(now_ns);
        for slot_idx in 0..MAX_NODES {
            self.run_timers(slot_idx, now_ns);
        }
        while let Some(frame) = self.tx.pop() {
            out(frame);
        }
    }

    /// Sends this cycle's RPDOs to the drives in operation enabled: the target position
    /// (RPDO4, if set) first, so it is there when the voltage (RPDO2) completes the cycle.
    pub fn send_commands(&mut self, out: &mut impl FnMut(CanFrame)) {
        for slot in self.slots.iter().flatten() {
            if slot.phase == NodePhase::OperationEnabled {
                if let Some(target_position_counts) = slot.target_counts {
                    out(Message::Rpdo {
                        node: slot.node,
                        pdo: RxPdo::TargetPosition {
                            target_position_counts,
                        },
                    }
                    .encode());
                }
                out(Message::Rpdo {
                    node: slot.node,
                    pdo: RxPdo::Voltage {
                        ud_mv: slot.command_mv.0,
                        uq_mv: slot.command_mv.1,
                    },
                }
                .encode());
            }
        }
        while let Some(frame) = self.tx.pop() {
            out(frame);
        }
    }

    /// Runs what is due at `now_ns` between cycles, the master's heartbeat, and hands the
    /// queued frames to `out`. Call it while a cycle waits (for TPDOs, for the controller):
    /// the heartbeat keeps its period however long a cycle takes (CiA 301 7.2.8.3.2.1), so
    /// the drives' consumers do not take a slow cycle for a lost master.
    pub fn poll(&mut self, now_ns: u64, out: &mut impl FnMut(CanFrame)) {
        if self.started {
            self.heartbeat_if_due(now_ns);
        }
        self.settle_answers(now_ns);
        self.flush(out);
    }

    /// When [`poll`](Self::poll) next has something to do on its own (the master's
    /// heartbeat, settling a drive's count of owed answers), `None` if never: how long a
    /// caller waiting for frames may sleep.
    pub fn next_due_ns(&self) -> Option<u64> {
        let settles = self
            .slots
            .iter()
            .flatten()
            .filter(|s| s.settles())
            .map(|s| {
                s.last_pdo_ns
                    .saturating_add(self.config.answer_quiet_ns)
                    .saturating_add(1)
            });
        let heartbeat = self.next_heartbeat_ns.filter(|_| self.started);
        heartbeat.into_iter().chain(settles).min()
    }

    /// A drive that answered an earlier SYNC in this cycle and then nothing for
    /// [`MasterConfig::answer_quiet_ns`] owes nothing more: some SYNC went unanswered (lost,
    /// or replaced while a drive-sim held it). Its last TPDOs are this cycle's after all.
    fn settle_answers(&mut self, now_ns: u64) {
        let cycle = self.cycle;
        let quiet_ns = self.config.answer_quiet_ns;
        for slot in self.slots.iter_mut().flatten() {
            if !slot.settles() || now_ns.saturating_sub(slot.last_pdo_ns) <= quiet_ns {
                continue;
            }
            let owed = slot.owed.replace([0; 2]).unwrap_or_default();
            let node = slot.node;
            self.events
                .push_overwrite(MasterEvent::AnswersGivenUp { node, cycle, owed });
            if slot.stale_this_cycle[OWED_STATUS] {
                slot.measurement.status_cycle = cycle;
            }
            if slot.stale_this_cycle[OWED_CURRENT] {
                slot.measurement.current_cycle = cycle;
            }
            slot.stale_this_cycle = [false; 2];
            self.n_settled = self.n_settled.saturating_add(1);
        }
    }

    /// Answers to earlier SYNCs received so far (their TPDOs not taken for the cycle in
    /// which they came; [`MasterConfig::count_answers`]).
    pub fn n_stale_answers(&self) -> u64 {
        self.n_stale
    }

    /// How often a drive's count of owed answers was given up (a SYNC it never answered).
    pub fn n_settled(&self) -> u64 {
        self.n_settled
    }

    /// Queues the master's heartbeat if its period is due at `now_ns`.
    fn heartbeat_if_due(&mut self, now_ns: u64) {
        let Some(next) = self.next_heartbeat_ns else {
            return;
        };
        if now_ns < next {
            return;
        }
        let period_ns = u64::from(self.config.heartbeat_period_ms) * 1_000_000;
        self.tx.push(
            Message::Heartbeat {
                node: self.config.node_id,
                state: NmtState::Operational,
            }
            .encode(),
        );
        // Keep the phase, but never queue a burst after a long pause.
        let mut next = next.saturating_add(period_ns);
        if next <= now_ns {
            next = now_ns.saturating_add(period_ns);
        }
        self.next_heartbeat_ns = Some(next);
    }

    /// Hands frames queued by [`on_frame`](Self::on_frame) (boot steps) to `out`.
    pub fn flush(&mut self, out: &mut impl FnMut(CanFrame)) {
        while let Some(frame) = self.tx.pop() {
            out(frame);
        }
    }

    /// Processes one received frame. Frames of unknown nodes and master-to-node frames
    /// are ignored; malformed frames are counted and returned as errors. Frames it
    /// answers are queued for the next [`flush`](Self::flush), `send_commands` or
    /// `begin_cycle`.
    pub fn on_frame(&mut self, frame: &CanFrame, now_ns: u64) -> Result<(), FrameError> {
        let message = match Message::decode(frame) {
            Ok(message) => message,
            Err(err) => {
                self.counters.record(err.reason());
                return Err(err);
            }
        };
        match message {
            Message::Heartbeat { node, state } => self.on_heartbeat(node, state, now_ns),
            Message::Tpdo { node, pdo } => self.on_tpdo(node, pdo, now_ns),
            Message::Emcy { node, emcy } => {
                if let Some(slot_idx) = self.slot_of(node) {
                    self.events
                        .push_overwrite(MasterEvent::Emergency { node, emcy });
                    if emcy.error_code != 0 {
                        // A communication fault takes the drive to pre-operational.
                        if emcy.error_register & crate::drive::error_register::COMMUNICATION != 0 {
                            if let Some(slot) = self.slots[slot_idx].as_mut() {
                                slot.nmt = Some(NmtState::PreOperational);
                            }
                        }
                        self.fault(slot_idx, None);
                    }
                }
            }
            Message::SdoResponse { node, response } => self.on_sdo(node, response, now_ns),
            _ => {}
        }
        Ok(())
    }

    fn slot(&self, drive_idx: usize) -> Option<&Slot> {
        self.slots.get(drive_idx).and_then(Option::as_ref)
    }

    fn slot_mut(&mut self, drive_idx: usize) -> Option<&mut Slot> {
        self.slots.get_mut(drive_idx).and_then(Option::as_mut)
    }

    fn slot_of(&self, node: NodeId) -> Option<usize> {
        self.slots
            .iter()
            .position(|s| s.is_some_and(|s| s.node == node))
    }

    fn fault(&mut self, slot_idx: usize, state: Option<PowerState>) {
        let Some(slot) = self.slots[slot_idx].as_mut() else {
            return;
        };
        if matches!(
            slot.phase,
            NodePhase::Enabling | NodePhase::OperationEnabled
        ) {
            slot.phase = NodePhase::Faulted;
            let node = slot.node;
            self.events
                .push_overwrite(MasterEvent::Faulted { node, state });
        }
    }

    fn on_heartbeat(&mut self, node: NodeId, state: NmtState, now_ns: u64) {
        let Some(slot_idx) = self.slot_of(node) else {
            return;
        };
        let steps = config_steps(&self.config);
        let Some(slot) = self.slots[slot_idx].as_mut() else {
            return;
        };
        slot.last_heartbeat_ns = Some(now_ns);
        slot.nmt = Some(if state == NmtState::BootUp {
            NmtState::PreOperational
        } else {
            state
        });
        if state != NmtState::BootUp {
            // An enabled drive that reports it left operational (stopped by someone else,
            // or locally) gets no more PDOs through: it needs a recovery.
            if slot.phase == NodePhase::OperationEnabled && state != NmtState::Operational {
                self.fault(slot_idx, None);
            }
            return;
        }
        self.events.push_overwrite(MasterEvent::BootUp { node });
        match slot.phase {
            NodePhase::WaitBootUp | NodePhase::Configuring { .. } => {
                enter(slot, NodePhase::Configuring { step: 0 }, now_ns);
                self.tx.push(sdo_write(node, steps[0]));
            }
            NodePhase::Enabling | NodePhase::OperationEnabled => {
                self.fault(slot_idx, None);
            }
            NodePhase::Faulted | NodePhase::Lost | NodePhase::Failed => {}
        }
    }

    fn on_sdo(&mut self, node: NodeId, response: SdoResponse, now_ns: u64) {
        let Some(slot_idx) = self.slot_of(node) else {
            return;
        };
        let steps = config_steps(&self.config);
        let count_answers = self.config.count_answers;
        let Some(slot) = self.slots[slot_idx].as_mut() else {
            return;
        };
        let NodePhase::Configuring { step } = slot.phase else {
            return;
        };
        let Some(&(want_index, want_sub, _, _)) = steps.get(usize::from(step)) else {
            return;
        };
        match response {
            SdoResponse::DownloadAck { index, sub } if (index, sub) == (want_index, want_sub) => {
                let next = step + 1;
                slot.retries = 0;
                if let Some(&next_step) = steps.get(usize::from(next)) {
                    enter(slot, NodePhase::Configuring { step: next }, now_ns);
                    self.tx.push(sdo_write(node, next_step));
                } else {
                    enter(slot, NodePhase::Enabling, now_ns);
                    // Start from a controlword without the reset bit, so the first fault
                    // reset (if needed) is a rising edge.
                    slot.controlword = 0;
                    slot.last_heartbeat_ns = Some(now_ns);
                    slot.nmt = Some(NmtState::Operational);
                    slot.start_counting(count_answers);
                    self.tx.push(nmt(NmtCommand::Start, node));
                    self.events.push_overwrite(MasterEvent::Started { node });
                }
            }
            SdoResponse::Abort { index, sub, code } if (index, sub) == (want_index, want_sub) => {
                slot.phase = NodePhase::Failed;
                self.events.push_overwrite(MasterEvent::SdoAborted {
                    node,
                    index,
                    sub,
                    code,
                });
            }
            _ => {}
        }
    }

    fn on_tpdo(&mut self, node: NodeId, pdo: TxPdo, now_ns: u64) {
        let Some(slot_idx) = self.slot_of(node) else {
            return;
        };
        let scaling = self.config.scaling;
        let cycle = self.cycle;
        let Some(slot) = self.slots[slot_idx].as_mut() else {
            return;
        };
        // PDOs are only sent in NMT operational.
        slot.nmt = Some(NmtState::Operational);
        let counted = match pdo {
            TxPdo::StatusPosition { .. } => Some(OWED_STATUS),
            TxPdo::VelocityCurrent { .. } => Some(OWED_CURRENT),
            TxPdo::ModeError { .. } => None,
        };
        // Whether this TPDO answers this cycle's SYNC (not an earlier one still owed).
        let this_cycle = match (counted, slot.owed.as_mut()) {
            (Some(kind), Some(owed)) => {
                slot.last_pdo_ns = now_ns;
                let current = owed[kind] <= 1;
                owed[kind] = owed[kind].saturating_sub(1);
                if !current {
                    slot.stale_this_cycle[kind] = true;
                    self.n_stale = self.n_stale.saturating_add(1);
                }
                current
            }
            _ => true,
        };
        let cycle_of = |last: u64| if this_cycle { cycle } else { last };
        match pdo {
            TxPdo::StatusPosition {
                statusword,
                position_counts,
            } => {
                let m = &mut slot.measurement;
                m.position_counts = match slot.last_raw_position {
                    None => i64::from(position_counts),
                    Some(prev) => m.position_counts + i64::from(position_counts.wrapping_sub(prev)),
                };
                slot.last_raw_position = Some(position_counts);
                m.statusword = statusword;
                m.status_cycle = cycle_of(m.status_cycle);
                self.on_statusword(slot_idx, statusword, now_ns);
            }
            TxPdo::VelocityCurrent {
                velocity_counts_per_s,
                current_d_permille,
                current_q_permille,
            } => {
                let m = &mut slot.measurement;
                m.velocity_counts_per_s = velocity_counts_per_s;
                m.current_d_a = scaling.permille_to_current_a(current_d_permille);
                m.current_q_a = scaling.permille_to_current_a(current_q_permille);
                m.current_cycle = cycle_of(m.current_cycle);
            }
            TxPdo::ModeError {
                mode_display,
                error_code,
            } => {
                slot.measurement.mode_display = mode_display;
                slot.measurement.error_code = error_code;
            }
        }
    }

    fn on_statusword(&mut self, slot_idx: usize, statusword: u16, now_ns: u64) {
        let state = PowerState::from_statusword(statusword);
        let Some(slot) = self.slots[slot_idx].as_mut() else {
            return;
        };
        match slot.phase {
            NodePhase::Enabling => {
                if state == Some(PowerState::OperationEnabled) {
                    enter(slot, NodePhase::OperationEnabled, now_ns);
                    let node = slot.node;
                    self.events.push_overwrite(MasterEvent::Enabled { node });
                    return;
                }
                let Some(state) = state else { return };
                let next = next_controlword(state, slot.controlword);
                if let Some(controlword) = next {
                    if controlword != slot.controlword {
                        slot.controlword = controlword;
                        slot.step_since_ns = now_ns;
                        slot.retries = 0;
                        self.tx.push(controlword_frame(slot.node, controlword));
                    }
                }
            }
            NodePhase::OperationEnabled if state != Some(PowerState::OperationEnabled) => {
                self.fault(slot_idx, state);
            }
            _ => {}
        }
    }

    fn run_timers(&mut self, slot_idx: usize, now_ns: u64) {
        let steps = config_steps(&self.config);
        let step_timeout_ns = self.config.step_timeout_ns;
        let max_retries = self.config.max_retries;
        let count_answers = self.config.count_answers;
        let hb_timeout_ns = u64::from(self.config.node_heartbeat_timeout_ms) * 1_000_000;
        let Some(slot) = self.slots[slot_idx].as_mut() else {
            return;
        };
        let node = slot.node;
        let monitored = matches!(
            slot.phase,
            NodePhase::Enabling | NodePhase::OperationEnabled | NodePhase::Faulted
        );
        if monitored && hb_timeout_ns > 0 {
            if let Some(last) = slot.last_heartbeat_ns {
                if now_ns.saturating_sub(last) > hb_timeout_ns {
                    slot.phase = NodePhase::Lost;
                    self.events.push_overwrite(MasterEvent::Lost { node });
                    return;
                }
            }
        }
        let retry_due = now_ns.saturating_sub(slot.step_since_ns) > step_timeout_ns;
        let retried = matches!(
            slot.phase,
            NodePhase::WaitBootUp | NodePhase::Configuring { .. } | NodePhase::Enabling
        );
        if !retry_due || !retried {
            return;
        }
        if slot.retries >= max_retries {
            let phase = slot.phase;
            slot.phase = NodePhase::Failed;
            self.events
                .push_overwrite(MasterEvent::BootFailed { node, phase });
            return;
        }
        let frame = match slot.phase {
            NodePhase::WaitBootUp => nmt(NmtCommand::ResetCommunication, node),
            NodePhase::Configuring { step } => match steps.get(usize::from(step)) {
                Some(&write) => sdo_write(node, write),
                None => return,
            },
            NodePhase::Enabling => {
                // A held reset bit cannot reset twice: drop it so the next statusword
                // produces a fresh rising edge.
                if slot.controlword & CONTROLWORD_FAULT_RESET != 0 {
                    slot.controlword &= !CONTROLWORD_FAULT_RESET;
                }
                // Without TPDOs the NMT start may have been lost: repeat it too.
                slot.start_counting(count_answers);
                self.tx.push(nmt(NmtCommand::Start, node));
                controlword_frame(node, slot.controlword)
            }
            _ => return,
        };
        slot.retries += 1;
        slot.step_since_ns = now_ns;
        self.tx.push(frame);
    }
}

fn enter(slot: &mut Slot, phase: NodePhase, now_ns: u64) {
    slot.phase = phase;
    slot.step_since_ns = now_ns;
    slot.retries = 0;
    if matches!(phase, NodePhase::WaitBootUp | NodePhase::Configuring { .. }) {
        // Rebooting: pre-operational, it answers no SYNC until its next NMT start.
        slot.owed = None;
        slot.stale_this_cycle = [false; 2];
    }
    if phase != NodePhase::OperationEnabled {
        slot.command_mv = (0, 0);
        slot.target_counts = None;
    }
}

/// The controlword that moves a drive in `state` towards operation enabled, given the one
/// sent last; `None` while the drive is busy (fault reaction, initialising).
pub const fn next_controlword(state: PowerState, last: u16) -> Option<u16> {
    match state {
        PowerState::Fault => Some(if last & CONTROLWORD_FAULT_RESET != 0 {
            last
        } else {
            CONTROLWORD_FAULT_RESET
        }),
        PowerState::SwitchOnDisabled => Some(0x0006),
        PowerState::ReadyToSwitchOn => Some(0x0007),
        PowerState::SwitchedOn | PowerState::OperationEnabled => Some(0x000F),
        PowerState::QuickStopActive => Some(0x0000),
        PowerState::FaultReactionActive | PowerState::NotReadyToSwitchOn => None,
    }
}

fn nmt(command: NmtCommand, node: NodeId) -> CanFrame {
    Message::Nmt {
        command,
        target: NmtTarget::Node(node),
    }
    .encode()
}

fn controlword_frame(node: NodeId, controlword: u16) -> CanFrame {
    Message::Rpdo {
        node,
        pdo: RxPdo::Controlword { controlword },
    }
    .encode()
}

fn sdo_write(node: NodeId, (index, sub, value, size): (u16, u8, u32, u8)) -> CanFrame {
    Message::SdoRequest {
        node,
        request: SdoRequest::Download {
            index,
            sub,
            data: value.to_le_bytes(),
            size: Some(size),
        },
    }
    .encode()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ids(raw: &[u8]) -> Vec<NodeId> {
        raw.iter().map(|r| NodeId::new(*r).unwrap()).collect()
    }

    #[test]
    fn config_rejects_duplicate_master_and_too_many_nodes() {
        assert_eq!(MasterConfig::new(&[]), Err(MasterConfigError::NoNodes));
        assert!(matches!(
            MasterConfig::new(&ids(&[1, 2, 1])),
            Err(MasterConfigError::DuplicateNode { .. })
        ));
        assert!(matches!(
            MasterConfig::new(&ids(&[127])),
            Err(MasterConfigError::NodeIsMaster { .. })
        ));
        assert!(matches!(
            MasterConfig::new(&ids(&[1, 2, 3, 4, 5])),
            Err(MasterConfigError::TooManyNodes { n_nodes: 5 })
        ));
        assert_eq!(MasterConfig::new(&ids(&[1, 2])).unwrap().n_nodes(), 2);
    }

    #[test]
    fn position_is_unwrapped_across_the_32_bit_boundary() {
        let mut master = Master::new(MasterConfig::new(&ids(&[1])).unwrap());
        let node = NodeId::new(1).unwrap();
        for raw in [i32::MAX - 1, i32::MIN + 1, i32::MIN + 5] {
            let frame = Message::Tpdo {
                node,
                pdo: TxPdo::StatusPosition {
                    statusword: 0x0240,
                    position_counts: raw,
                },
            }
            .encode();
            master.on_frame(&frame, 0).unwrap();
        }
        assert_eq!(
            master.measurement(0).unwrap().position_counts,
            i64::from(i32::MAX) + 6
        );
    }

    #[test]
    fn sync_counter_runs_from_1_to_the_overflow_value() {
        let mut config = MasterConfig::new(&ids(&[1])).unwrap();
        config.sync_counter_overflow = Some(3);
        config.heartbeat_period_ms = 0;
        let mut master = Master::new(config);
        let mut counters = Vec::new();
        for cycle in 0..5 {
            master.begin_cycle(cycle, &mut |frame| {
                if let Ok(Message::Sync { counter }) = Message::decode(&frame) {
                    counters.push(counter);
                }
            });
        }
        assert_eq!(counters, [Some(1), Some(2), Some(3), Some(1), Some(2)]);
    }
}
