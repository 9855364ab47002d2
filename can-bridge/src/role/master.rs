//! The master role: a CANopen NMT master between CiA 402 drives and a controller process.
//!
//! It is what a PC controller uses toward real amplifiers. It serves its own instance's
//! shared memory as a plant-server would: the drives' TPDOs of a cycle become one Sample,
//! and the Command a controller answers it with goes out as RPDOs. So an unmodified
//! `hil controller --instance NAME-bus` runs against the bus.
//!
//! Each cycle: SYNC (with heartbeat, boot steps), wait until every drive's TPDO1/TPDO2
//! arrived, publish the Sample, wait for the Command answering it, send the voltages. In
//! lockstep the next cycle starts at once and every wait is bounded only by the startup
//! timeout; in realtime cycles are paced by the period, the TPDOs must arrive within half
//! of it and the Command within `run.deadline_fraction` of it, else the last voltages are
//! held (counted). Drives that fault, reboot or go silent are recovered automatically.
//! With `--bus-clock` (a lockstep plant clocked by the bus) the master behaves as in
//! realtime: the plant then steps once per SYNC, a cycle later, whatever the bus carried.

use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use runtime::clock::monotonic_ns;
use runtime::iceoryx2::prelude::ipc;
use runtime::ipc::{CommandBoards, HilServices, Inbox, SamplePoster};
use runtime::wire::{self, Sample, MAX_DRIVES, MAX_ENCODERS};

use super::{BusPlan, BusPort, RoleError};
use crate::drive::VoltageCommand;
use crate::frame::NmtState;
use crate::master::{Master, MasterConfig, NodePhase};
use crate::units::Scaling;

/// Boot cycles are at least this long, so a fast lockstep loop does not flood the bus.
const MIN_BOOT_CYCLE_NS: u64 = 1_000_000;
/// Boot cycles in lockstep, where no period paces them, are at least this long. The SYNCs
/// of a cycle that waits for no drive (none started yet, or a slow one whose heartbeat
/// still says pre-operational) queue at a drive slower than one frame per millisecond
/// (python drives on an emulated machine): at 1 ms it answered SDO requests late, failed
/// boot steps, and once started answered SYNCs of long ago.
const MIN_LOCKSTEP_BOOT_CYCLE_NS: u64 = 5_000_000;
/// A drive in trouble is rebooted at most this often.
const RECOVER_INTERVAL_NS: u64 = 200_000_000;
/// A drive that reports NMT stopped is left alone this long before it is rebooted: the
/// drive-sim ends a run by stopping every node one heartbeat after the other, and
/// rebooting the first before the last arrived would hide the end of the run.
const STOP_GRACE_NS: u64 = 300_000_000;
/// Recoveries of one drive in a row that do not bring it back to operation enabled
/// before the master gives up and ends the run.
const MAX_RECOVERY_ATTEMPTS: u32 = 3;

/// What a master run did.
#[derive(Debug, Clone, Default)]
pub struct MasterSummary {
    /// Cycles in which a Sample was published and answered.
    pub n_exchanges: u64,
    /// Cycles in which not every TPDO arrived in time (boot excluded).
    pub n_incomplete: u64,
    /// Cycles whose Command did not arrive in time (realtime; the last voltages held).
    pub n_late_commands: u64,
    /// Recoveries of faulted or lost drives after the run started (fault resets and
    /// reboots).
    pub n_recoveries: u64,
    /// Boots restarted before the run started (a step that ran out of retries).
    pub n_boot_restarts: u64,
    /// Boot (or recovery) cycles whose SYNC a started drive did not answer in time (in
    /// lockstep: within the startup timeout, or before it reported it is not operational).
    pub n_unanswered_boot_syncs: u64,
    /// TPDOs that answered an earlier SYNC than their cycle's (lockstep counts answers,
    /// `MasterConfig::count_answers`): a drive that had SYNCs queued, caught up.
    pub n_stale_answers: u64,
    /// Times a drive's count of owed answers was given up (a SYNC it never answered).
    pub n_settled: u64,
    /// Cycles exchanged with at least one drive not operation enabled (its voltage zero,
    /// its measurement from its TPDOs).
    pub n_fault_cycles: u64,
    /// Frames the master dropped as malformed.
    pub n_dropped: u64,
}

struct Bridge<'a> {
    plan: &'a BusPlan,
    port: BusPort,
    master: Master,
    sample_tx: SamplePoster<ipc::Service>,
    command_rx: CommandBoards<ipc::Service>,
    services: HilServices<ipc::Service>,
    last_recover_ns: [u64; MAX_DRIVES],
    /// Since when each drive reports NMT stopped.
    stopped_since_ns: [Option<u64>; MAX_DRIVES],
    /// Recoveries per drive since it was last operation enabled.
    attempts: [u32; MAX_DRIVES],
    summary: MasterSummary,
}

/// Runs the master until the scenario's number of cycles is exchanged, or `stop`.
pub fn run(
    plan: &BusPlan,
    iface: &str,
    instance: &str,
    log: Option<&Path>,
    bitrate_bps: u32,
    stop: &AtomicBool,
) -> Result<MasterSummary, RoleError> {
    let node = runtime::ipc::create_node::<ipc::Service>(instance, "can-master")?;
    // The master stands in for the plant on its instance: it owns the services, with the
    // command board of the controller it bridges.
    let services = HilServices::<ipc::Service>::create(&node, instance, &[plan.controller_id])?;
    let sample_tx = services.sample_poster()?;
    let command_rx = services.command_reader(&node)?;
    let port = BusPort::open(
        iface,
        "can-bridge master",
        log,
        bitrate_bps,
        plan.emulate_bitrate,
    )?;
    let mut config = MasterConfig::new(&plan.nodes)
        .map_err(|e| RoleError::Scenario(format!("CAN master: {e}")))?;
    config.scaling = plan.scaling;
    if plan.unpaced() {
        // Lockstep has no wall-clock cycle, and a loaded (emulated) machine stalls a
        // process for longer than the 150 ms default now and then: the heartbeats then
        // only catch a side that is gone.
        let timeout_ms = plan.lockstep_watchdog_ms();
        config.node_heartbeat_timeout_ms = timeout_ms;
        config.drive_consumer_timeout_ms = timeout_ms;
        // One bus cycle per plant cycle: each TPDO must be its SYNC's.
        config.count_answers = true;
    } else {
        // Realtime: like the drives' SYNC and RPDO watchdogs, 20 periods, at least the
        // defaults.
        let timeout_ms = plan.realtime_watchdog_ms();
        config.node_heartbeat_timeout_ms = config.node_heartbeat_timeout_ms.max(timeout_ms);
        config.drive_consumer_timeout_ms = config.drive_consumer_timeout_ms.max(timeout_ms);
    }

    // The first Sample must reach the controller: wait until it is connected.
    let give_up = monotonic_ns().saturating_add(plan.startup_timeout_ns);
    while services.command_writer_count() < 1 || services.sample_reader_count() < 1 {
        if stop.load(Ordering::Relaxed) {
            return Ok(MasterSummary::default());
        }
        if monotonic_ns() > give_up {
            return Err(RoleError::Timeout(format!(
                "no controller connected to instance {instance:?} within {} s",
                plan.startup_timeout_ns as f64 * 1e-9
            )));
        }
        std::thread::sleep(Duration::from_millis(2));
    }

    let mut bridge = Bridge {
        plan,
        port,
        master: Master::new(config),
        sample_tx,
        command_rx,
        services,
        last_recover_ns: [0; MAX_DRIVES],
        stopped_since_ns: [None; MAX_DRIVES],
        attempts: [0; MAX_DRIVES],
        summary: MasterSummary::default(),
    };
    let result = bridge.run(stop);
    if result.is_err() && bridge.summary.n_exchanges > 0 {
        // Stop every drive: the drive-sim then ends the plant's run instead of waiting.
        let stop_all = crate::frame::Message::Nmt {
            command: crate::frame::NmtCommand::Stop,
            target: crate::frame::NmtTarget::All,
        }
        .encode();
        if let Err(e) = bridge.port.send(&stop_all) {
            eprintln!("can-bridge master: NMT stop to all nodes failed: {e}");
        }
    }

    // Tell the controller the run is over, whatever ended it.
    let mut last = bridge.sample(bridge.summary.n_exchanges);
    last.status |= wire::SAMPLE_END_OF_RUN;
    if result.is_err() {
        last.status |= wire::SAMPLE_FAULT;
    }
    let recorders = bridge.services.sample_stream_subscriber_count();
    let end_sent = bridge.sample_tx.post(&last, recorders);
    bridge.port.finish()?;
    bridge.summary.n_stale_answers = bridge.master.n_stale_answers();
    bridge.summary.n_settled = bridge.master.n_settled();
    eprintln!(
        "can-bridge master: {} cycles exchanged, {} with a faulted drive, {} incomplete, {} late commands, {} recoveries, {} boot restarts, {} boot SYNCs unanswered, {} TPDOs of an earlier SYNC, {} answer counts given up, {} frames dropped; {}",
        bridge.summary.n_exchanges,
        bridge.summary.n_fault_cycles,
        bridge.summary.n_incomplete,
        bridge.summary.n_late_commands,
        bridge.summary.n_recoveries,
        bridge.summary.n_boot_restarts,
        bridge.summary.n_unanswered_boot_syncs,
        bridge.summary.n_stale_answers,
        bridge.summary.n_settled,
        bridge.summary.n_dropped,
        bridge.port.summary(bitrate_bps)
    );
    result?;
    end_sent?;
    Ok(bridge.summary)
}

impl Bridge<'_> {
    fn run(&mut self, stop: &AtomicBool) -> Result<(), RoleError> {
        let period = self.plan.period_ns;
        let mut next_start = monotonic_ns();
        while self.summary.n_exchanges < self.plan.n_cycles {
            if stop.load(Ordering::Relaxed) {
                return Ok(());
            }
            if self.run_over() {
                eprintln!("can-bridge master: every drive reports NMT stopped: the run is over");
                return Ok(());
            }
            let start = monotonic_ns();
            let booting = !self.master.all_enabled();
            let mut out = Vec::with_capacity(16);
            self.master.begin_cycle(start, &mut |frame| out.push(frame));
            for frame in &out {
                self.port.send(frame)?;
            }
            self.log_events();

            // Every node NMT-started before this SYNC answers it; waiting for all of them
            // (not only in a complete cycle) keeps late TPDOs from being taken for the
            // next cycle's.
            let expected = self.started_nodes();
            let (tpdo_deadline, must_answer) = if self.plan.unpaced() && booting {
                // Lockstep has no wall-clock cycle in the boot either: the next SYNC
                // waits for the started drives' answers to this one, as long as in a
                // running lockstep cycle, but the boot goes on without them. A SYNC sent
                // before a drive answered the one before queues at the drive; the master
                // counts answers (`MasterConfig::count_answers`) to take the right one,
                // and this wait keeps such SYNCs few. A drive whose NMT start was lost
                // reports pre-operational in its next heartbeat and is no longer waited
                // for (the retry repeats the start).
                (start.saturating_add(self.plan.startup_timeout_ns), false)
            } else if self.plan.unpaced() {
                (start.saturating_add(self.plan.startup_timeout_ns), true)
            } else if booting {
                (start + period.max(MIN_BOOT_CYCLE_NS) / 2, false)
            } else {
                (start + period / 2, false)
            };
            if !self.wait_tpdos(tpdo_deadline, expected, must_answer)? && booting {
                self.summary.n_unanswered_boot_syncs += 1;
            }
            if self.run_over() {
                eprintln!("can-bridge master: every drive reports NMT stopped: the run is over");
                return Ok(());
            }
            let running = self.summary.n_exchanges > 0;
            let complete = self.master.cycle_complete();
            self.reset_faults(monotonic_ns())?;
            if running {
                // Drives that left operational or went silent: reboot (rate-limited).
                self.recover_failed(monotonic_ns())?;
            }
            if complete || (running && self.master.cycle_measured()) {
                if !complete {
                    self.summary.n_fault_cycles += 1;
                }
                self.exchange(start)?;
            } else if running && self.plan.unpaced() {
                // In lockstep each bus cycle answers one plant cycle; without any drive's
                // process data this one cannot be matched to the plant's.
                return Err(RoleError::DriveFault(format!(
                    "lockstep: no drive sends process data in bus cycle {} (faulted drives not operational: {})",
                    self.master.cycle(),
                    self.troubled_nodes()
                )));
            } else {
                if !booting {
                    self.summary.n_incomplete += 1;
                }
                // Keep the enabled drives' RPDO watchdogs fed (the voltages held). In
                // lockstep only while some drive is not enabled yet: RPDOs to all drives
                // would make the drive-sim answer a plant cycle with no controller output.
                if !self.plan.unpaced() || !self.master.all_enabled() {
                    let mut out = Vec::with_capacity(8);
                    self.master.send_commands(&mut |frame| out.push(frame));
                    for frame in &out {
                        self.port.send(frame)?;
                    }
                }
                if !running {
                    self.recover_failed(monotonic_ns())?;
                }
            }
            self.port.end_cycle(period);

            // Pacing: realtime by the period, boot by at least 1 ms (5 ms in lockstep),
            // lockstep not at all.
            let cycle_ns = if !self.master.all_enabled() {
                period.max(if self.plan.unpaced() {
                    MIN_LOCKSTEP_BOOT_CYCLE_NS
                } else {
                    MIN_BOOT_CYCLE_NS
                })
            } else if self.plan.unpaced() {
                0
            } else {
                period
            };
            let now = monotonic_ns();
            next_start = next_start.saturating_add(cycle_ns);
            if next_start.saturating_add(cycle_ns) < now {
                // More than a cycle behind: start again from now instead of bursting.
                next_start = now;
            }
            while monotonic_ns() < next_start {
                self.pump(next_start)?;
            }
        }
        Ok(())
    }

    /// Whether every drive reported NMT stopped after the run started: the drive-sim's way
    /// of saying the plant ended the run (in realtime the master exchanges fewer cycles
    /// than the plant runs; in lockstep the plant may have ended with a fault).
    fn run_over(&self) -> bool {
        self.summary.n_exchanges > 0
            && (0..self.plan.nodes.len())
                .all(|idx| self.master.nmt_state(idx) == Some(NmtState::Stopped))
    }

    /// Which nodes send TPDOs at this cycle's SYNC (NMT started: enabling, enabled, or
    /// faulted while operational).
    fn started_nodes(&self) -> [bool; MAX_DRIVES] {
        let mut started = [false; MAX_DRIVES];
        for (idx, flag) in started.iter_mut().enumerate().take(self.plan.nodes.len()) {
            *flag = self.master.sends_tpdos(idx);
        }
        started
    }

    /// Fault reset for every faulted drive that is still operational (its TPDOs go on),
    /// right away; gives up on a drive after [`MAX_RECOVERY_ATTEMPTS`] in a row.
    fn reset_faults(&mut self, now: u64) -> Result<(), RoleError> {
        for idx in 0..self.plan.nodes.len() {
            match self.master.phase(idx) {
                Some(NodePhase::OperationEnabled) => self.attempts[idx] = 0,
                Some(NodePhase::Faulted)
                    if self.master.nmt_state(idx) == Some(NmtState::Operational) =>
                {
                    self.count_attempt(idx)?;
                    self.master.reset_fault(idx, now);
                    eprintln!(
                        "can-bridge master: node {}: fault reset (recovery {} of {MAX_RECOVERY_ATTEMPTS}); its voltage is zero meanwhile",
                        self.plan.nodes[idx], self.attempts[idx]
                    );
                }
                _ => {}
            }
        }
        Ok(())
    }

    fn count_attempt(&mut self, idx: usize) -> Result<(), RoleError> {
        self.attempts[idx] += 1;
        self.summary.n_recoveries += 1;
        if self.attempts[idx] > MAX_RECOVERY_ATTEMPTS {
            return Err(RoleError::DriveFault(format!(
                "node {} did not recover after {MAX_RECOVERY_ATTEMPTS} attempts (last error code {:#06x})",
                self.plan.nodes[idx],
                self.master.measurement(idx).map_or(0, |m| m.error_code)
            )));
        }
        Ok(())
    }

    fn troubled_nodes(&self) -> String {
        let mut list = String::new();
        for idx in 0..self.plan.nodes.len() {
            let phase = self.master.phase(idx);
            if phase != Some(NodePhase::OperationEnabled) {
                if !list.is_empty() {
                    list.push_str(", ");
                }
                list.push_str(&format!("node {} {:?}", self.plan.nodes[idx], phase));
            }
        }
        list
    }

    /// Receives frames until each `expected` node's TPDO1 and TPDO2 of this cycle arrived
    /// (or it dropped out), or `deadline_ns`; then an error if they `must_answer` (the
    /// lockstep run). Whether they all arrived (`false`: the deadline passed).
    fn wait_tpdos(
        &mut self,
        deadline_ns: u64,
        expected: [bool; MAX_DRIVES],
        must_answer: bool,
    ) -> Result<bool, RoleError> {
        loop {
            let cycle = self.master.cycle();
            let all_in = (0..self.plan.nodes.len()).all(|idx| {
                !expected[idx]
                    || !self.master.sends_tpdos(idx)
                    || self
                        .master
                        .measurement(idx)
                        .is_some_and(|m| m.status_cycle == cycle && m.current_cycle == cycle)
            });
            if all_in || self.run_over() {
                return Ok(true);
            }
            let now = monotonic_ns();
            if now >= deadline_ns {
                if must_answer {
                    return Err(RoleError::Timeout(format!(
                        "lockstep: the drives' TPDOs of bus cycle {cycle} did not arrive within {} s",
                        self.plan.startup_timeout_ns as f64 * 1e-9
                    )));
                }
                return Ok(false);
            }
            self.pump(deadline_ns)?;
        }
    }

    /// How long to sleep at `now` waiting for something until `until_ns`: no later than
    /// the master's next heartbeat, which goes out on time however long a cycle takes.
    fn sleep_until(&self, now: u64, until_ns: u64) -> Duration {
        let wake = self
            .master
            .next_due_ns()
            .map_or(until_ns, |due| due.min(until_ns));
        Duration::from_nanos(wake.saturating_sub(now))
    }

    /// Processes frames until `until_ns` or the master's next heartbeat (returns after the
    /// first one), and sends what is due meanwhile (the heartbeat).
    fn pump(&mut self, until_ns: u64) -> Result<(), RoleError> {
        let now = monotonic_ns();
        let wait = self.sleep_until(now, until_ns);
        if let Some(frame) = self.port.recv(wait, now)? {
            let now = monotonic_ns();
            if let Err(err) = self.master.on_frame(&frame, now) {
                self.summary.n_dropped += 1;
                self.port.warn_dropped(&err, now);
            }
            // Drain what else is queued without waiting.
            while let Some(frame) = self.port.recv(Duration::ZERO, now)? {
                if let Err(err) = self.master.on_frame(&frame, now) {
                    self.summary.n_dropped += 1;
                    self.port.warn_dropped(&err, now);
                }
            }
            self.log_events();
        }
        self.poll_master()
    }

    /// Sends what the master has due or queued (heartbeat, answers to frames).
    fn poll_master(&mut self) -> Result<(), RoleError> {
        let mut out = Vec::with_capacity(8);
        self.master
            .poll(monotonic_ns(), &mut |frame| out.push(frame));
        for frame in &out {
            self.port.send(frame)?;
        }
        Ok(())
    }

    /// Publishes this cycle's Sample, waits for the controller's Command, sends RPDOs.
    fn exchange(&mut self, start: u64) -> Result<(), RoleError> {
        let seq = self.summary.n_exchanges;
        let sample = self.sample(seq);
        self.sample_tx
            .post(&sample, self.services.sample_stream_subscriber_count())?;
        let deadline = if self.plan.unpaced() {
            monotonic_ns().saturating_add(self.plan.startup_timeout_ns)
        } else {
            start + (self.plan.deadline_fraction * self.plan.period_ns as f64) as u64
        };
        let mut answer = None;
        while answer.is_none() {
            while let Some((command, _)) = self.command_rx.try_take()? {
                if command.sample_seq == seq {
                    answer = Some(command);
                }
            }
            if answer.is_some() {
                break;
            }
            let now = monotonic_ns();
            if now >= deadline {
                break;
            }
            // The controller answers within microseconds; received frames can wait, but
            // the heartbeat goes out on time however long it takes.
            self.poll_master()?;
            self.command_rx.block(self.sleep_until(now, deadline))?;
        }
        match answer {
            Some(command) => {
                for (node_idx, &drive) in self.plan.drives.iter().enumerate() {
                    if command.drive_mask & (1 << drive) == 0 {
                        continue;
                    }
                    let limit_v = Scaling::mv_to_volts(self.plan.max_voltage_mv);
                    let clamp = |v: f64| {
                        if v.is_finite() {
                            v.clamp(-limit_v, limit_v)
                        } else {
                            0.0
                        }
                    };
                    self.master.set_voltage(
                        node_idx,
                        VoltageCommand {
                            ud_v: clamp(command.ud_v[drive]),
                            uq_v: clamp(command.uq_v[drive]),
                        },
                    );
                    // Drive d carries axis (encoder) d: its reference goes out as 0x607A.
                    let reference_m = command.reference_m.get(drive).copied().unwrap_or(f64::NAN);
                    self.master.set_target_position(node_idx, reference_m);
                }
            }
            None if self.plan.unpaced() => {
                return Err(RoleError::Timeout(format!(
                    "lockstep: no Command for Sample {seq} within {} s",
                    self.plan.startup_timeout_ns as f64 * 1e-9
                )));
            }
            None => self.summary.n_late_commands += 1,
        }
        let mut out = Vec::with_capacity(8);
        self.master.send_commands(&mut |frame| out.push(frame));
        for frame in &out {
            self.port.send(frame)?;
        }
        self.summary.n_exchanges += 1;
        Ok(())
    }

    /// The Sample of the present measurements, numbered `seq`.
    fn sample(&self, seq: u64) -> Sample {
        let n_axes = self
            .plan
            .drives
            .iter()
            .map(|d| d + 1)
            .max()
            .unwrap_or(0)
            .min(MAX_DRIVES.min(MAX_ENCODERS));
        let mut sample = Sample {
            seq,
            sim_time_ns: seq.saturating_mul(self.plan.period_ns),
            publish_ns: monotonic_ns(),
            n_encoders: n_axes as u16,
            n_drives: n_axes as u16,
            ..Sample::default()
        };
        for (node_idx, &drive) in self.plan.drives.iter().enumerate() {
            let Some(m) = self.master.measurement(node_idx) else {
                continue;
            };
            if drive < n_axes {
                sample.encoder_counts[drive] = m.position_counts;
                sample.current_d_a[drive] = m.current_d_a;
                sample.current_q_a[drive] = m.current_q_a;
            }
            if m.statusword & crate::cia402::STATUSWORD_INTERNAL_LIMIT != 0 {
                sample.status |= wire::SAMPLE_SATURATED;
            }
        }
        sample
    }

    fn recover_failed(&mut self, now: u64) -> Result<(), RoleError> {
        let running = self.summary.n_exchanges > 0;
        for idx in 0..self.plan.nodes.len() {
            if self.master.nmt_state(idx) == Some(NmtState::Stopped) {
                let since = *self.stopped_since_ns[idx].get_or_insert(now);
                if now.saturating_sub(since) < STOP_GRACE_NS {
                    continue;
                }
            } else {
                self.stopped_since_ns[idx] = None;
            }
            let troubled = matches!(
                self.master.phase(idx),
                Some(NodePhase::Faulted | NodePhase::Lost | NodePhase::Failed)
            );
            if troubled && now.saturating_sub(self.last_recover_ns[idx]) > RECOVER_INTERVAL_NS {
                self.last_recover_ns[idx] = now;
                if running {
                    self.count_attempt(idx)?;
                } else {
                    self.summary.n_boot_restarts += 1;
                }
                self.master.recover(idx, now);
                eprintln!(
                    "can-bridge master: rebooting node {} (NMT reset communication)",
                    self.plan.nodes[idx]
                );
            }
        }
        Ok(())
    }

    fn log_events(&mut self) {
        while let Some(event) = self.master.pop_event() {
            eprintln!("can-bridge master: {event}");
        }
    }
}
