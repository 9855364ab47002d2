//! The drive-sim role: each simulated motor of a plant-server instance as a CANopen drive.
//!
//! Per SYNC: the latest Sample goes out as TPDOs (position, velocity derived from the
//! encoder, currents, statusword); once the voltage RPDOs that answer the cycle have
//! arrived ([`CycleAnswer`]: a faulted node answers zero voltage instead), one Command
//! with all of them and each node's target position as the reference of its axis is
//! published into the plant's shared memory, answering the Sample the TPDOs carried, with
//! the id and drive mask of the scenario's controller this bridge replaces.
//!
//! The plant answers a Command with the next Sample. A SYNC that arrives before it (the
//! Sample of the TPDOs was already answered) is held until the new Sample is there: in
//! lockstep without limit, in realtime for at most half a period. So in lockstep each bus
//! cycle answers exactly one plant cycle.

use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use runtime::clock::monotonic_ns;
use runtime::iceoryx2::prelude::ipc;
use runtime::ipc::{BoardReader, CommandPoster, HilServices, Inbox};
use runtime::wire::{self, Command, PostedSample, Sample, MAX_DRIVES, MAX_ENCODERS};

use super::{BusPlan, BusPort, RoleError};
use crate::drive::{DriveConfig, DriveMeasurement, DriveNode};
use crate::frame::{cob, CanFrame, Message};
use crate::master::MAX_NODES;

/// The longest the drive-sim sleeps between looks at its nodes' timers (heartbeat, SYNC and
/// RPDO watchdogs, power-state reactions), when no frame and no Sample wakes it.
const NODE_POLL_NS: u64 = 1_000_000;

/// What a drive-sim run did.
#[derive(Debug, Clone, Default)]
pub struct DriveSimSummary {
    /// Commands in which at least one node answered zero voltage because it was not
    /// operation enabled at the SYNC (fault reaction, recovery) after the run started.
    pub n_fault_commands: u64,
    /// SYNCs handed to the nodes.
    pub n_syncs: u64,
    /// Commands published.
    pub n_commands: u64,
    /// SYNCs that went out with an already answered Sample (realtime: the plant was late).
    pub n_stale_syncs: u64,
    /// Frames the nodes dropped (malformed or not accepted), summed over nodes.
    pub n_dropped: u64,
    /// Frames handed to the nodes ahead of a held SYNC they came behind, because
    /// [`MAX_DEFERRED`] were already waiting for it (the bus order lost, counted).
    pub n_ahead_of_sync: u64,
    /// Whether the plant ended the run with a fault.
    pub plant_fault: bool,
}

struct Bridge<'a> {
    plan: &'a BusPlan,
    port: BusPort,
    nodes: Vec<DriveNode>,
    sample_rx: BoardReader<ipc::Service, PostedSample>,
    command_tx: CommandPoster<ipc::Service>,
    _services: HilServices<ipc::Service>,
    latest: Option<Sample>,
    answered_seq: Option<u64>,
    /// Which SYNCs start a cycle, and the one waiting for a fresh Sample.
    sync_gate: SyncGate,
    /// The present bus cycle; `None` once answered.
    cycle: Option<BusCycle>,
    /// Whether a Command was published: from then on a node that is not operation
    /// enabled at a SYNC answers zero voltage instead of holding the plant.
    started: bool,
    /// Nodes answering zero voltage for a fault (for one log line per episode).
    faulted: [bool; MAX_DRIVES],
    /// Velocity of each node's axis from successive Samples.
    velocity: [EncoderVelocity; MAX_NODES],
    /// Frames received behind a held SYNC, for the nodes once it went to them (capacity
    /// [`MAX_DEFERRED`], allocated once).
    deferred: Vec<CanFrame>,
    summary: DriveSimSummary,
}

/// Frames kept behind a held SYNC: a fully loaded 1 Mbit/s bus for half a second (about
/// 8000 frames/s), far longer than a lockstep plant on an emulated machine holds one (the
/// CI's VM took about 33 ms per cycle in the cangen flood case). One more goes to the
/// nodes at once, ahead of the SYNC, counted: the SYNC itself is never released early for
/// it, since a SYNC answered with the previous Sample would break the lockstep cycle count
/// (the cangen flood case once ended a run that way with a limit of 64).
const MAX_DEFERRED: usize = 4096;

/// Velocity actual 0x606C of one drive, derived as a drive does from its encoder: the
/// change in encoder counts between successive Samples over the change in their
/// `sim_time_ns`, in counts/s. The first Sample gives 0; a repeated Sample (a SYNC with no
/// new plant cycle) keeps the last value; a skipped one is spanned by its real time step.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct EncoderVelocity {
    /// (seq, sim_time_ns, counts) of the last Sample.
    last: Option<(u64, u64, i64)>,
    velocity_counts_per_s: f64,
}

impl EncoderVelocity {
    /// Takes one Sample's encoder reading; returns the velocity \[counts/s\].
    pub fn update(&mut self, seq: u64, sim_time_ns: u64, counts: i64) -> f64 {
        match self.last {
            Some((last_seq, _, _)) if last_seq == seq => return self.velocity_counts_per_s,
            Some((_, last_ns, last_counts)) if sim_time_ns > last_ns => {
                let delta_counts = counts.wrapping_sub(last_counts) as f64;
                self.velocity_counts_per_s = delta_counts * 1e9 / (sim_time_ns - last_ns) as f64;
            }
            // First Sample, or time did not advance (a new run): no velocity yet.
            _ => self.velocity_counts_per_s = 0.0,
        }
        self.last = Some((seq, sim_time_ns, counts));
        self.velocity_counts_per_s
    }

    /// The last velocity \[counts/s\].
    pub fn counts_per_s(&self) -> f64 {
        self.velocity_counts_per_s
    }
}

/// One bus cycle as the drive-sim sees it.
#[derive(Debug, Clone, Copy)]
struct BusCycle {
    /// The Sample its TPDOs carried.
    sample: Sample,
    /// When its SYNC arrived \[ns\].
    sync_ns: u64,
    /// Which RPDOs answer it.
    answer: CycleAnswer,
}

/// The drive-sim's rule for when a bus cycle is answered, i.e. when its Command goes to
/// the plant: once every voltage RPDO that answers the cycle arrived.
///
/// Before the run started (no Command published yet: boot) that is every node's, so the
/// plant waits at its first Sample until all drives are enabled. From then on it is the
/// RPDO of each node that was operation enabled at the SYNC and still is: a node in fault
/// reaction, fault or recovery gets no voltages from the master, and the Command carries
/// zero voltage for it (the fault reaction) instead of stalling the plant. With every
/// node faulted the cycle is answered at its SYNC.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CycleAnswer {
    started: bool,
    rpdos: [u64; MAX_NODES],
    targets: [u64; MAX_NODES],
    needs_rpdo: [bool; MAX_NODES],
}

impl CycleAnswer {
    /// The cycle whose SYNC `nodes` (at most [`MAX_NODES`]) just received; `started`:
    /// whether a Command was published before.
    pub fn at_sync(nodes: &[DriveNode], started: bool) -> Self {
        let mut answer = Self {
            started,
            rpdos: [0; MAX_NODES],
            targets: [0; MAX_NODES],
            needs_rpdo: [false; MAX_NODES],
        };
        for (idx, node) in nodes.iter().enumerate().take(MAX_NODES) {
            answer.rpdos[idx] = node.n_voltage_rpdos();
            answer.targets[idx] = node.n_target_rpdos();
            answer.needs_rpdo[idx] = !started || node.output_enabled();
        }
        answer
    }

    /// Whether node `node_idx`'s voltage RPDO answers the cycle (as of the SYNC).
    pub fn needs_rpdo(&self, node_idx: usize) -> bool {
        self.needs_rpdo.get(node_idx).copied().unwrap_or(false)
    }

    /// Whether `node` is answered with zero voltage because of a fault (the run started
    /// and it does not apply voltage).
    pub fn faulted(&self, node: &DriveNode) -> bool {
        self.started && !node.output_enabled()
    }

    /// The target position 0x607A `node` (index `node_idx`) received in this cycle
    /// \[counts\]; `None` if none came (the reference is not known then).
    pub fn target_counts(&self, node_idx: usize, node: &DriveNode) -> Option<i32> {
        let at_sync = self.targets.get(node_idx).copied()?;
        (node.n_target_rpdos() > at_sync).then(|| node.target_position_counts())
    }

    /// Whether the cycle can be answered now.
    pub fn complete(&self, nodes: &[DriveNode]) -> bool {
        nodes.iter().enumerate().take(MAX_NODES).all(|(idx, node)| {
            !self.needs_rpdo[idx] || node.n_voltage_rpdos() > self.rpdos[idx] || self.faulted(node)
        })
    }
}

/// The drive-sim's rule for SYNCs: which received frames start a bus cycle, and when.
///
/// A SYNC that finds the plant's latest Sample unanswered starts its cycle at once. One that
/// comes before the plant's next Sample is held until that Sample is there (in realtime for
/// at most half a period); a newer SYNC replaces a held one (the plant missed a whole
/// cycle: the earlier one is stale). A held SYNC's cycle is answered by the RPDOs that
/// arrive after the SYNC, also those that arrive while it is held: a master that sends its
/// RPDOs right after the SYNC, without waiting for the TPDOs (as a cyclic PLC master does,
/// or a replayed log), must not lose them to a slow plant. The nodes see the frames in the
/// bus's order all the same: the bridge keeps what arrives behind a held SYNC until the
/// SYNC went to them (`Bridge::deferred`), so a controlword that came after the SYNC is not
/// in that SYNC's statusword, whether the plant was quick or slow (a candump log replayed
/// into the drive-sim once answered differently for that alone). Holding never waits on
/// itself: a SYNC is held only when the plant has the Command for its latest Sample, so
/// its next Sample comes without the frames kept back. Only a frame that decodes as a
/// SYNC counts: a malformed frame on the SYNC COB-ID (a DLC above 1, counter 0 or above
/// 240) starts no cycle and never replaces a held SYNC, which would leave the cycle without
/// TPDOs; it goes to the nodes, which count and drop it like any malformed frame.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SyncGate {
    /// The held SYNC, when it arrived \[ns\], and what answers its cycle as of then.
    held: Option<(CanFrame, u64, CycleAnswer)>,
}

/// What [`SyncGate::on_frame`] makes of a received frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SyncStep {
    /// Not a SYNC (perhaps a malformed frame on its COB-ID): the nodes take it.
    ToNodes,
    /// A SYNC that starts its cycle now.
    Start,
    /// A SYNC held until the plant's next Sample.
    Held,
    /// A SYNC held in place of an earlier held one, which is dropped (stale).
    Replaced,
}

impl SyncGate {
    /// Classifies `frame`, received at `now_ns`; `fresh`: whether the plant's latest Sample
    /// is still unanswered. A SYNC that is held takes its [`CycleAnswer`] from `nodes` now
    /// (`started`: whether a Command was published before).
    pub fn on_frame(
        &mut self,
        frame: &CanFrame,
        now_ns: u64,
        fresh: bool,
        nodes: &[DriveNode],
        started: bool,
    ) -> SyncStep {
        let is_sync =
            frame.id() == cob::SYNC && matches!(Message::decode(frame), Ok(Message::Sync { .. }));
        if !is_sync {
            return SyncStep::ToNodes;
        }
        if fresh {
            return SyncStep::Start;
        }
        let answer = CycleAnswer::at_sync(nodes, started);
        match self.held.replace((*frame, now_ns, answer)) {
            Some(_) => SyncStep::Replaced,
            None => SyncStep::Held,
        }
    }

    /// Whether a SYNC is held.
    pub fn holding(&self) -> bool {
        self.held.is_some()
    }

    /// When the held SYNC goes out without the plant's Sample (`None`: no SYNC held, or no
    /// limit): just past `max_hold_ns` after it arrived, as [`release`](Self::release) counts.
    pub fn release_due_ns(&self, max_hold_ns: Option<u64>) -> Option<u64> {
        let (_, since_ns, _) = self.held.as_ref()?;
        max_hold_ns.map(|max_ns| since_ns.saturating_add(max_ns).saturating_add(1))
    }

    /// The held SYNC and what answers its cycle, if it may start the cycle at `now_ns`: the
    /// plant's Sample is `fresh`, or the SYNC waited longer than `max_hold_ns` (`None`: no
    /// limit, as in lockstep).
    pub fn release(
        &mut self,
        now_ns: u64,
        fresh: bool,
        max_hold_ns: Option<u64>,
    ) -> Option<(CanFrame, CycleAnswer)> {
        let (sync, since_ns, answer) = self.held?;
        let waited_too_long =
            max_hold_ns.is_some_and(|max_ns| now_ns.saturating_sub(since_ns) > max_ns);
        if fresh || waited_too_long {
            self.held = None;
            Some((sync, answer))
        } else {
            None
        }
    }
}

/// Runs the drive-sim until the plant's end-of-run Sample or `stop`.
pub fn run(
    plan: &BusPlan,
    iface: &str,
    instance: &str,
    log: Option<&Path>,
    bitrate_bps: u32,
    stop: &AtomicBool,
) -> Result<DriveSimSummary, RoleError> {
    // The bus first: a wrong interface fails at once, not after the wait for the plant.
    let port = BusPort::open(
        iface,
        "can-bridge drive-sim",
        log,
        bitrate_bps,
        plan.emulate_bitrate,
    )?;
    let node = runtime::ipc::create_node::<ipc::Service>(instance, "can-drive-sim")?;
    let startup = std::time::Duration::from_nanos(plan.startup_timeout_ns);
    let services = HilServices::<ipc::Service>::open(&node, instance, startup)?;
    let mut sample_rx = services.sample_reader()?;
    let command_tx = services.command_poster(&node, plan.controller_id)?;

    // The nodes power up when the plant is there, so the master's boot finds a plant. The
    // plant posts its first Sample once every other process connected, which may take it
    // its startup timeout: the drive-sim outwaits it by the controllers' rule.
    let first_limit = runtime::scenario::plant_silence_limit(startup);
    let give_up = monotonic_ns().saturating_add(first_limit.as_nanos() as u64);
    let first = loop {
        if let Some(sample) = sample_rx.try_receive() {
            break sample;
        }
        if stop.load(Ordering::Relaxed) {
            return Ok(DriveSimSummary::default());
        }
        if monotonic_ns() > give_up {
            return Err(RoleError::Timeout(format!(
                "no Sample from the plant-server of instance {instance:?} within {} s",
                first_limit.as_secs_f64()
            )));
        }
        sample_rx.block(Duration::from_millis(20))?;
    };
    // Lockstep has no wall-clock cycle: the watchdogs only catch a master that is gone.
    // Clocked by the bus, SYNC comes every period: realtime watchdogs.
    let watchdog_ns = if plan.unpaced() {
        u64::from(plan.lockstep_watchdog_ms())
    } else {
        u64::from(plan.realtime_watchdog_ms())
    } * 1_000_000;
    let now = monotonic_ns();
    let nodes = plan
        .nodes
        .iter()
        .map(|&id| {
            let mut config = DriveConfig::new(id);
            config.device.scaling = plan.scaling;
            config.device.max_voltage_mv = plan.max_voltage_mv;
            config.sync_timeout_ns = watchdog_ns;
            config.rpdo_timeout_ns = watchdog_ns;
            DriveNode::new(config, now)
        })
        .collect();
    let mut bridge = Bridge {
        plan,
        port,
        nodes,
        sample_rx,
        command_tx,
        _services: services,
        latest: Some(first),
        answered_seq: None,
        sync_gate: SyncGate::default(),
        cycle: None,
        started: false,
        faulted: [false; MAX_DRIVES],
        velocity: [EncoderVelocity::default(); MAX_NODES],
        deferred: Vec::with_capacity(MAX_DEFERRED),
        summary: DriveSimSummary::default(),
    };
    let result = bridge.run(stop);
    bridge.port.finish()?;
    eprintln!(
        "can-bridge drive-sim: {} SYNCs, {} commands, {} with zero voltage for faulted nodes, {} stale SYNCs, {} frames dropped by the nodes, {} ahead of a held SYNC; {}",
        bridge.summary.n_syncs,
        bridge.summary.n_commands,
        bridge.summary.n_fault_commands,
        bridge.summary.n_stale_syncs,
        bridge.summary.n_dropped,
        bridge.summary.n_ahead_of_sync,
        bridge.port.summary(bitrate_bps)
    );
    result.map(|()| bridge.summary)
}

impl Bridge<'_> {
    fn run(&mut self, stop: &AtomicBool) -> Result<(), RoleError> {
        self.poll_nodes(monotonic_ns())?;
        loop {
            if stop.load(Ordering::Relaxed) {
                return Ok(());
            }
            // Newest Sample first: a held SYNC may go out now.
            if let Some(sample) = self.sample_rx.try_receive() {
                if sample.status & wire::SAMPLE_END_OF_RUN != 0 {
                    self.summary.plant_fault = sample.status & wire::SAMPLE_FAULT != 0;
                    return self.announce_end();
                }
                self.latest = Some(sample);
            }
            let now = monotonic_ns();
            // In realtime a held SYNC waits at most half a period for the plant.
            let max_hold_ns = (!self.plan.lockstep).then_some(self.plan.period_ns / 2);
            self.release_held(now, max_hold_ns)?;
            // Sleep until a frame, the plant's next Sample, the end of a held SYNC's wait,
            // or the nodes' next look at their timers, whichever comes first.
            let wake_ns = self
                .sync_gate
                .release_due_ns(max_hold_ns)
                .unwrap_or(u64::MAX)
                .min(now + NODE_POLL_NS);
            let ready = self.port.wait(
                self.sample_rx.wake_fd(),
                Duration::from_nanos(wake_ns.saturating_sub(now)),
            )?;
            if ready.other {
                self.sample_rx.drain_notifications()?;
            }
            if ready.bus {
                if let Some(frame) = self.port.recv(Duration::ZERO, monotonic_ns())? {
                    self.on_frame(&frame, monotonic_ns())?;
                }
            }
            let now = monotonic_ns();
            self.poll_nodes(now)?;
            // A node may have faulted since the SYNC: its RPDO no longer comes.
            self.maybe_answer(now)?;
            self.check_stopped()?;
        }
    }

    /// After the run started, every node NMT-stopped means the master gave up: the run
    /// cannot go on, and holding the plant would only stall it.
    fn check_stopped(&mut self) -> Result<(), RoleError> {
        if self.started
            && self
                .nodes
                .iter()
                .all(|n| n.nmt_state() == crate::frame::NmtState::Stopped)
        {
            // Heartbeats saying so at once, so the master ends too instead of waiting.
            self.announce_end()?;
            return Err(RoleError::DriveFault(
                "can-bridge drive-sim: the master stopped every node (NMT stop): \
                 a drive fault could not be recovered, the run ends"
                    .into(),
            ));
        }
        Ok(())
    }

    /// The plant ended the run: every node reports NMT stopped in a heartbeat at once,
    /// which tells the master (whose cycle count may differ in realtime) that the run is
    /// over.
    fn announce_end(&mut self) -> Result<(), RoleError> {
        for idx in 0..self.nodes.len() {
            let heartbeat = crate::frame::Message::Heartbeat {
                node: self.nodes[idx].node_id(),
                state: crate::frame::NmtState::Stopped,
            }
            .encode();
            self.port.send(&heartbeat)?;
        }
        Ok(())
    }

    /// Whether the latest Sample has not been answered yet.
    fn fresh(&self) -> bool {
        match (self.latest, self.answered_seq) {
            (Some(sample), Some(answered)) => sample.seq > answered,
            (Some(_), None) => true,
            (None, _) => false,
        }
    }

    fn on_frame(&mut self, frame: &CanFrame, now: u64) -> Result<(), RoleError> {
        let fresh = self.fresh();
        match self
            .sync_gate
            .on_frame(frame, now, fresh, &self.nodes, self.started)
        {
            SyncStep::Start => return self.feed_sync(frame, now, None),
            SyncStep::Held => return Ok(()),
            SyncStep::Replaced => {
                // The replaced SYNC never reaches the nodes; what came after it precedes
                // the new one.
                self.summary.n_stale_syncs += 1;
                return self.apply_deferred(now);
            }
            SyncStep::ToNodes => {}
        }
        if self.sync_gate.holding() {
            // The nodes see the bus in its order: a frame behind the held SYNC (a
            // controlword, an SDO request) waits for it, so the SYNC's TPDOs show the state
            // at the SYNC, however long the plant takes.
            if self.deferred.len() < MAX_DEFERRED {
                self.deferred.push(*frame);
                return Ok(());
            }
            self.summary.n_ahead_of_sync += 1;
        }
        self.hand_to_nodes(frame, now)
    }

    /// Starts the held SYNC's cycle if [`SyncGate::release`] lets it go (the plant's Sample
    /// is there, or `max_hold_ns` passed), then hands the nodes what came behind it.
    fn release_held(&mut self, now: u64, max_hold_ns: Option<u64>) -> Result<(), RoleError> {
        let fresh = self.fresh();
        if let Some((sync, answer)) = self.sync_gate.release(now, fresh, max_hold_ns) {
            self.feed_sync(&sync, now, Some(answer))?;
            self.apply_deferred(now)?;
        }
        Ok(())
    }

    /// Hands a frame other than a cycle's SYNC to every node.
    fn hand_to_nodes(&mut self, frame: &CanFrame, now: u64) -> Result<(), RoleError> {
        for node_idx in 0..self.nodes.len() {
            if let Err(err) = self.nodes[node_idx].on_frame(frame, now) {
                self.summary.n_dropped += 1;
                self.port.warn_dropped(&err, now);
            }
        }
        self.maybe_answer(now)
    }

    /// Hands the frames kept behind a SYNC that went out (or was replaced) to the nodes, in
    /// the order they came.
    fn apply_deferred(&mut self, now: u64) -> Result<(), RoleError> {
        for idx in 0..self.deferred.len() {
            let frame = self.deferred[idx];
            self.hand_to_nodes(&frame, now)?;
        }
        self.deferred.clear();
        Ok(())
    }

    /// Hands a SYNC to the nodes with the latest Sample as their measurement; `held`: what
    /// answers its cycle, taken when it arrived (see [`SyncGate`]), else as of now.
    fn feed_sync(
        &mut self,
        sync: &CanFrame,
        now: u64,
        held: Option<CycleAnswer>,
    ) -> Result<(), RoleError> {
        let sample = self.latest.unwrap_or_default();
        if !self.fresh() {
            self.summary.n_stale_syncs += 1;
        }
        for (node_idx, node) in self.nodes.iter_mut().enumerate() {
            let drive = self.plan.drives[node_idx];
            let position_counts = if drive < MAX_ENCODERS {
                sample.encoder_counts[drive]
            } else {
                0
            };
            // The Sample carries no velocity: differentiate the encoder, as a drive does.
            let velocity_counts_per_s = self.velocity.get_mut(node_idx).map_or(0.0, |v| {
                v.update(sample.seq, sample.sim_time_ns, position_counts)
            });
            let measurement = DriveMeasurement {
                position_counts,
                velocity_counts_per_s,
                current_d_a: sample.current_d_a.get(drive).copied().unwrap_or(0.0),
                current_q_a: sample.current_q_a.get(drive).copied().unwrap_or(0.0),
                status_flags: if sample.status & wire::SAMPLE_SATURATED != 0 {
                    crate::cia402::STATUSWORD_INTERNAL_LIMIT
                } else {
                    0
                },
            };
            node.set_measurement(measurement);
            if let Err(err) = node.on_frame(sync, now) {
                self.summary.n_dropped += 1;
                self.port.warn_dropped(&err, now);
            }
        }
        self.summary.n_syncs += 1;
        self.cycle = Some(BusCycle {
            sample,
            sync_ns: now,
            answer: held.unwrap_or_else(|| CycleAnswer::at_sync(&self.nodes, self.started)),
        });
        self.port.end_cycle(self.plan.period_ns);
        self.poll_nodes(now)
    }

    /// Publishes the Command once every node's voltage RPDO of this cycle has arrived.
    fn maybe_answer(&mut self, now: u64) -> Result<(), RoleError> {
        let Some(BusCycle {
            sample,
            sync_ns,
            answer,
        }) = self.cycle
        else {
            return Ok(());
        };
        if !answer.complete(&self.nodes) || self.latest.is_none() {
            return Ok(());
        }
        let mut command = Command {
            sample_seq: sample.seq,
            rx_ns: sync_ns,
            tx_ns: 0,
            reference_m: [f64::NAN; MAX_ENCODERS],
            controller_id: self.plan.controller_id,
            drive_mask: self.plan.drive_mask,
            ..Command::default()
        };
        let mut any_faulted = false;
        for (node_idx, node) in self.nodes.iter().enumerate() {
            let drive = self.plan.drives[node_idx];
            let voltage = node.voltage_command();
            command.ud_v[drive] = voltage.ud_v;
            command.uq_v[drive] = voltage.uq_v;
            // The reference of drive d's axis came as its target position.
            if let (Some(counts), Some(reference)) = (
                answer.target_counts(node_idx, node),
                command.reference_m.get_mut(drive),
            ) {
                *reference = self.plan.scaling.counts_to_metres(i64::from(counts));
            }
            let faulted = answer.faulted(node);
            any_faulted |= faulted;
            if faulted != self.faulted[node_idx] {
                self.faulted[node_idx] = faulted;
                if faulted {
                    eprintln!(
                        "can-bridge drive-sim: node {} not operation enabled ({}): answering the plant with zero voltage from sample {}",
                        node.node_id(),
                        node.power_state(),
                        sample.seq
                    );
                } else {
                    eprintln!(
                        "can-bridge drive-sim: node {} operation enabled again at sample {}",
                        node.node_id(),
                        sample.seq
                    );
                }
            }
        }
        if any_faulted {
            self.summary.n_fault_commands += 1;
        }
        command.tx_ns = monotonic_ns().max(now);
        self.command_tx.post(&command)?;
        self.answered_seq = Some(sample.seq);
        self.started = true;
        self.cycle = None;
        self.summary.n_commands += 1;
        Ok(())
    }

    fn poll_nodes(&mut self, now: u64) -> Result<(), RoleError> {
        let mut out: [Option<CanFrame>; 64] = [None; 64];
        for node_idx in 0..self.nodes.len() {
            let mut n_out = 0;
            let node = &mut self.nodes[node_idx];
            node.poll(now, &mut |frame| {
                if n_out < out.len() {
                    out[n_out] = Some(frame);
                    n_out += 1;
                }
            });
            while let Some(event) = node.pop_event() {
                eprintln!("can-bridge drive-sim: node {}: {event}", node.node_id());
            }
            for frame in out[..n_out].iter().flatten() {
                self.port.send(frame)?;
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sync_gate_holds_a_sync_until_the_sample_is_fresh_and_counts_a_replaced_one_stale() {
        let sync = Message::Sync { counter: None }.encode();
        let newer = Message::Sync { counter: Some(7) }.encode();
        let mut gate = SyncGate::default();
        let released =
            |gate: &mut SyncGate, now, fresh, max| gate.release(now, fresh, max).map(|r| r.0);
        assert_eq!(gate.on_frame(&sync, 0, true, &[], false), SyncStep::Start);
        assert!(!gate.holding());
        assert_eq!(gate.on_frame(&sync, 10, false, &[], false), SyncStep::Held);
        assert_eq!(
            gate.on_frame(&newer, 20, false, &[], false),
            SyncStep::Replaced
        );
        // Lockstep: no limit; realtime: at most the given hold, due when a sleep until
        // `release_due_ns` ends (the held SYNC came at 20).
        assert_eq!(released(&mut gate, 1_000_000_000, false, None), None);
        assert_eq!(gate.release_due_ns(None), None);
        assert_eq!(gate.release_due_ns(Some(2_000)), Some(2_021));
        assert_eq!(released(&mut gate, 1_000, false, Some(2_000)), None);
        assert_eq!(released(&mut gate, 2_020, false, Some(2_000)), None);
        assert_eq!(released(&mut gate, 2_021, false, Some(2_000)), Some(newer));
        assert_eq!(gate.release_due_ns(Some(2_000)), None, "nothing held");
        assert!(!gate.holding());
        assert_eq!(gate.on_frame(&sync, 30, false, &[], false), SyncStep::Held);
        assert_eq!(released(&mut gate, 31, true, None), Some(sync));
    }

    #[test]
    fn sync_gate_passes_malformed_frames_on_the_sync_cob_id_to_the_nodes() {
        let mut gate = SyncGate::default();
        let sync = Message::Sync { counter: None }.encode();
        assert_eq!(gate.on_frame(&sync, 0, false, &[], false), SyncStep::Held);
        for bad in [&[1u8, 2][..], &[0], &[241], &[0; 8]] {
            let frame = CanFrame::new(cob::SYNC, bad).unwrap();
            assert_eq!(
                gate.on_frame(&frame, 1, false, &[], false),
                SyncStep::ToNodes,
                "{frame}"
            );
            assert_eq!(
                gate.on_frame(&frame, 1, true, &[], false),
                SyncStep::ToNodes,
                "{frame}"
            );
        }
        assert_eq!(gate.release(2, true, None).map(|r| r.0), Some(sync));
    }

    #[test]
    fn encoder_velocity_is_counts_over_sim_time_between_samples() {
        let mut v = EncoderVelocity::default();
        // 1 kHz samples, 0.25 m/s at 10^7 counts/m = 2 500 counts per sample.
        assert_eq!(v.update(0, 0, 1_000), 0.0, "first sample: no velocity yet");
        assert_eq!(v.update(1, 1_000_000, 3_500), 2_500_000.0);
        // The same Sample again (a SYNC without a new plant cycle) keeps the value.
        assert_eq!(v.update(1, 1_000_000, 3_500), 2_500_000.0);
        // A skipped Sample: two periods, 3 000 counts backwards.
        assert_eq!(v.update(3, 3_000_000, 500), -1_500_000.0);
        assert_eq!(v.counts_per_s(), -1_500_000.0);
        // Standing still.
        assert_eq!(v.update(4, 4_000_000, 500), 0.0);
        // Time going backwards (a new run) restarts the estimate.
        assert_eq!(v.update(0, 0, 9_999), 0.0);
        assert_eq!(v.update(1, 100_000, 10_000), 10_000.0);
    }
}
