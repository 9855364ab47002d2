//! CANopen over a real vcan bus: the `can-bridge` master and simulated drives on `SocketCanBus`.
//!
//! The same `Master` and `DriveNode` as the in-memory loopback tests, but every frame goes
//! through the kernel: the master and the drives each own a raw socket on `vcan0`, time is
//! the monotonic clock, and nothing is simulated about the bus.

use std::time::{Duration, Instant};

use can_bridge::bus::CanTransport;
use can_bridge::cia402::PowerState;
use can_bridge::diag::{DropCounters, DropReason};
use can_bridge::drive::{
    DriveConfig, DriveEvent, DriveMeasurement, DriveNode, FaultCause, VoltageCommand,
};
use can_bridge::frame::{emcy_code, CanFrame, Message, NmtState, NodeId};
use can_bridge::io::{RecvError, SendError, SendOrRecvError, SocketCanBus};
use can_bridge::master::{Master, MasterConfig, MasterEvent, NodePhase};
use tests::vm::suite::CaseResult;

const IFACE: &str = "vcan0";
const NODES: [u8; 2] = [1, 2];

/// Sends `frame`, retrying while the transmit queue is full (a burst on vcan).
fn send(bus: &mut SocketCanBus, frame: &CanFrame) -> Result<(), String> {
    for _ in 0..1000 {
        match bus.send(frame) {
            Ok(()) => return Ok(()),
            Err(SendOrRecvError::Send(SendError::QueueFull { .. })) => {
                std::thread::sleep(Duration::from_micros(20));
            }
            Err(e) => return Err(e.to_string()),
        }
    }
    Err(format!("{}: transmit queue stayed full", bus.iface()))
}

/// A master and its drives on two sockets of the same vcan interface.
struct VcanRig {
    master_bus: SocketCanBus,
    drive_bus: SocketCanBus,
    master: Master,
    drives: Vec<DriveNode>,
    start: Instant,
    /// Frames the drive side dropped at the transport (extended, remote).
    drive_unsupported: DropCounters,
    /// When the master last sent its heartbeat \[ns\].
    last_master_heartbeat_ns: Option<u64>,
    /// Every frame the master side received, with its time (for EMCY checks).
    master_rx: Vec<(u64, CanFrame)>,
    /// Drive events, with the drive index.
    drive_events: Vec<(usize, DriveEvent)>,
    master_events: Vec<MasterEvent>,
}

impl VcanRig {
    fn new() -> Result<Self, String> {
        let ids: Vec<NodeId> = NODES
            .iter()
            .map(|n| NodeId::new(*n).map_err(|e| e.to_string()))
            .collect::<Result<_, _>>()?;
        let master = Master::new(MasterConfig::new(&ids).map_err(|e| e.to_string())?);
        let master_bus = SocketCanBus::open(IFACE).map_err(|e| e.to_string())?;
        let drive_bus = SocketCanBus::open(IFACE).map_err(|e| e.to_string())?;
        let mut rig = Self {
            master_bus,
            drive_bus,
            master,
            drives: Vec::new(),
            start: Instant::now(),
            drive_unsupported: DropCounters::default(),
            last_master_heartbeat_ns: None,
            master_rx: Vec::new(),
            drive_events: Vec::new(),
            master_events: Vec::new(),
        };
        rig.drain()?;
        let now = rig.now_ns();
        rig.drives = ids
            .iter()
            .map(|id| {
                let mut config = DriveConfig::new(*id);
                // The emulated VM (TCG) stalls a process for up to ~15 ms now and then;
                // the 20 ms default SYNC/RPDO watchdogs would turn that into a fault.
                // These cases are about the bus, so the watchdogs get slack.
                config.sync_timeout_ns = 100_000_000;
                config.rpdo_timeout_ns = 100_000_000;
                DriveNode::new(config, now)
            })
            .collect();
        Ok(rig)
    }

    fn now_ns(&self) -> u64 {
        self.start.elapsed().as_nanos() as u64
    }

    /// Drops what earlier cases left queued on the sockets.
    fn drain(&mut self) -> Result<(), String> {
        std::thread::sleep(Duration::from_millis(5));
        for bus in [&mut self.master_bus, &mut self.drive_bus] {
            loop {
                match bus.recv() {
                    Ok(Some(_)) | Err(SendOrRecvError::Recv(RecvError::Unsupported { .. })) => {}
                    Ok(None) => break,
                    Err(e) => return Err(e.to_string()),
                }
            }
        }
        Ok(())
    }

    fn master_send(&mut self, frame: &CanFrame, now_ns: u64) -> Result<(), String> {
        if frame.id() == 0x700 + u16::from(self.master.config().node_id.get()) {
            self.last_master_heartbeat_ns = Some(now_ns);
        }
        send(&mut self.master_bus, frame)
    }

    /// Moves frames until neither side has anything to read; true if anything moved.
    fn pump(&mut self) -> Result<bool, String> {
        let mut moved = false;
        loop {
            let mut progress = false;
            let now = self.now_ns();
            match self.drive_bus.recv() {
                Ok(Some(frame)) => {
                    progress = true;
                    for drive in &mut self.drives {
                        let _ = drive.on_frame(&frame, now);
                    }
                }
                Ok(None) => {}
                Err(SendOrRecvError::Recv(RecvError::Unsupported { .. })) => {
                    progress = true;
                    self.drive_unsupported.record(DropReason::UnsupportedFormat);
                }
                Err(e) => return Err(e.to_string()),
            }
            let mut out = Vec::new();
            for (drive_idx, drive) in self.drives.iter_mut().enumerate() {
                drive.poll(now, &mut |frame| out.push(frame));
                while let Some(event) = drive.pop_event() {
                    self.drive_events.push((drive_idx, event));
                }
            }
            for frame in &out {
                send(&mut self.drive_bus, frame)?;
            }
            match self.master_bus.recv() {
                Ok(Some(frame)) => {
                    progress = true;
                    self.master_rx.push((now, frame));
                    let _ = self.master.on_frame(&frame, now);
                }
                Ok(None) => {}
                Err(SendOrRecvError::Recv(RecvError::Unsupported { .. })) => progress = true,
                Err(e) => return Err(e.to_string()),
            }
            let mut out = Vec::new();
            self.master.flush(&mut |frame| out.push(frame));
            for frame in &out {
                self.master_send(frame, now)?;
            }
            while let Some(event) = self.master.pop_event() {
                self.master_events.push(event);
            }
            if !progress {
                return Ok(moved);
            }
            moved = true;
        }
    }

    /// Pumps for `duration`, sleeping briefly when the bus is idle.
    fn pump_for(&mut self, duration: Duration) -> Result<(), String> {
        let end = Instant::now() + duration;
        while Instant::now() < end {
            if !self.pump()? {
                std::thread::sleep(Duration::from_micros(50));
            }
        }
        Ok(())
    }

    /// One cycle: SYNC, wait (at most `max_wait`) until every TPDO arrived, send `voltages`
    /// (to the enabled drives, also when the cycle is incomplete: a real master must keep
    /// the others' RPDO watchdogs fed), and if complete wait until every drive took its
    /// voltage RPDO. Returns whether the cycle completed.
    fn cycle(&mut self, voltages: &[(f64, f64)], max_wait: Duration) -> Result<bool, String> {
        let rpdos_before: Vec<u64> = self.drives.iter().map(|d| d.n_voltage_rpdos()).collect();
        let now = self.now_ns();
        let mut out = Vec::new();
        self.master.begin_cycle(now, &mut |frame| out.push(frame));
        for frame in &out {
            self.master_send(frame, now)?;
        }
        let give_up = Instant::now() + max_wait;
        while !self.master.cycle_complete() && Instant::now() < give_up {
            if !self.pump()? {
                std::thread::sleep(Duration::from_micros(20));
            }
        }
        let complete = self.master.cycle_complete();
        for (drive_idx, (ud_v, uq_v)) in voltages.iter().enumerate() {
            self.master.set_voltage(drive_idx, volts(*ud_v, *uq_v));
        }
        let mut out = Vec::new();
        self.master.send_commands(&mut |frame| out.push(frame));
        let now = self.now_ns();
        for frame in &out {
            self.master_send(frame, now)?;
        }
        if !complete {
            return Ok(false);
        }
        loop {
            self.pump()?;
            let all_taken = self
                .drives
                .iter()
                .zip(&rpdos_before)
                .all(|(d, before)| d.n_voltage_rpdos() > *before);
            if all_taken {
                return Ok(true);
            }
            if Instant::now() > give_up {
                return Ok(false);
            }
            std::thread::sleep(Duration::from_micros(20));
        }
    }

    /// Keeps cycling (SYNC and zero voltages every millisecond) for `duration`, so that no
    /// watchdog of a healthy drive fires while a case waits.
    fn idle_cycles(&mut self, duration: Duration) -> Result<(), String> {
        let end = Instant::now() + duration;
        let zero = vec![(0.0, 0.0); self.drives.len()];
        while Instant::now() < end {
            self.cycle(&zero, Duration::from_millis(1))?;
            self.pump_for(Duration::from_millis(1))?;
        }
        Ok(())
    }

    /// The faults the drives reported, for error messages.
    fn faults(&self) -> Vec<String> {
        self.drive_events
            .iter()
            .filter(|(_, e)| matches!(e, DriveEvent::Fault { .. }))
            .map(|(i, e)| format!("drive {i}: {e}"))
            .collect()
    }

    /// Cycles with zero voltage (1 ms apart) until every drive is operation enabled.
    fn boot(&mut self, limit: Duration) -> Result<Duration, String> {
        let started = Instant::now();
        let zero = vec![(0.0, 0.0); self.drives.len()];
        while !self.master.all_enabled() {
            if started.elapsed() > limit {
                let phases: Vec<_> = (0..self.drives.len())
                    .map(|i| self.master.phase(i))
                    .collect();
                return Err(format!(
                    "drives not operation enabled after {limit:?}: master phases {phases:?}, \
                     drive states {:?}, master events {:?}",
                    self.drives
                        .iter()
                        .map(|d| (d.nmt_state(), d.power_state()))
                        .collect::<Vec<_>>(),
                    self.master_events
                ));
            }
            self.cycle(&zero, Duration::from_millis(1))?;
            self.pump_for(Duration::from_millis(1))?;
        }
        Ok(started.elapsed())
    }
}

fn volts(ud_v: f64, uq_v: f64) -> VoltageCommand {
    VoltageCommand { ud_v, uq_v }
}

fn ensure(ok: bool, message: impl FnOnce() -> String) -> CaseResult {
    if ok {
        Ok(())
    } else {
        Err(message().into())
    }
}

/// The power transitions (CiA 402 numbers) drive `drive_idx` went through.
fn transitions(rig: &VcanRig, drive_idx: usize) -> Vec<u8> {
    rig.drive_events
        .iter()
        .filter(|(i, _)| *i == drive_idx)
        .filter_map(|(_, e)| match e {
            DriveEvent::PowerChanged(t) => Some(t.number),
            _ => None,
        })
        .collect()
}

/// Boot over the real bus: reset communication, boot-up, SDO configuration, NMT start,
/// shutdown → switch on → enable operation; then an external fault on drive 2 is seen by
/// the master, and `Master::recover` brings it back through fault reset (transition 15).
pub fn canopen_boot_and_state_machine_over_vcan() -> CaseResult {
    let mut rig = VcanRig::new()?;
    let boot_time = rig.boot(Duration::from_secs(2))?;
    for (drive_idx, drive) in rig.drives.iter().enumerate() {
        ensure(drive.nmt_state() == NmtState::Operational, || {
            format!("drive {drive_idx} NMT {}", drive.nmt_state())
        })?;
        ensure(drive.power_state() == PowerState::OperationEnabled, || {
            format!("drive {drive_idx} power {}", drive.power_state())
        })?;
        // Configured by the master's SDO writes: 50 ms heartbeat, master 127 at 150 ms.
        ensure(drive.od().get(0x1017, 0) == Some(50), || {
            format!("0x1017 = {:?}", drive.od().get(0x1017, 0))
        })?;
        ensure(drive.od().get(0x1016, 1) == Some(0x7F_0096), || {
            format!("0x1016:1 = {:#x?}", drive.od().get(0x1016, 1))
        })?;
        let t = transitions(&rig, drive_idx);
        // 1 (not ready -> switch on disabled) after power-up, then 2, 3, 4.
        ensure(t.ends_with(&[2, 3, 4]), || {
            format!("drive {drive_idx} transitions {t:?}, want ... 2, 3, 4")
        })?;
    }
    for node in NODES {
        let node = NodeId::new(node).map_err(|e| e.to_string())?;
        for want in [
            MasterEvent::BootUp { node },
            MasterEvent::Started { node },
            MasterEvent::Enabled { node },
        ] {
            ensure(rig.master_events.contains(&want), || {
                format!("master events {:?} lack {want:?}", rig.master_events)
            })?;
        }
    }
    println!("boot of {} drives over {IFACE}: {boot_time:?}", NODES.len());

    // Fault on drive 2 (index 1): EMCY on the bus, the master stops its voltages.
    let now = rig.now_ns();
    rig.drives[1].raise_external_fault(0x5000, now);
    let zero = [(0.0, 0.0); 2];
    let give_up = Instant::now() + Duration::from_secs(1);
    while rig.master.phase(1) != Some(NodePhase::Faulted) {
        ensure(Instant::now() < give_up, || {
            format!("master phase of drive 2: {:?}", rig.master.phase(1))
        })?;
        rig.cycle(&zero, Duration::from_millis(1))?;
        rig.pump_for(Duration::from_millis(1))?;
    }
    ensure(
        rig.master.phase(0) == Some(NodePhase::OperationEnabled),
        || format!("drive 1 disturbed: {:?}", rig.master.phase(0)),
    )?;
    let emcy_seen = rig.master_rx.iter().any(|(_, f)| {
        matches!(Message::decode(f), Ok(Message::Emcy { node, emcy })
            if node.get() == 2 && emcy.error_code == 0x5000)
    });
    ensure(emcy_seen, || "no EMCY 0x5000 from node 2 on the bus".into())?;
    // Let the fault reaction end (stop hold 10 ms), then recover.
    rig.idle_cycles(Duration::from_millis(20))?;
    ensure(rig.drives[1].power_state() == PowerState::Fault, || {
        format!("drive 2 power {}", rig.drives[1].power_state())
    })?;
    let now = rig.now_ns();
    rig.master.recover(1, now);
    rig.boot(Duration::from_secs(2))?;
    let t = transitions(&rig, 1);
    ensure(
        t.contains(&13) && t.contains(&14) && t.contains(&15),
        || format!("drive 2 transitions {t:?}, want 13 (fault), 14, 15 (fault reset)"),
    )?;
    ensure(rig.drives[1].od().get(0x603F, 0) == Some(0), || {
        "error code not cleared by fault reset".into()
    })?;
    Ok(())
}

/// 300 cycles of SYNC → TPDO1/TPDO2 → RPDO2 over vcan: every cycle completes, the master
/// reads exactly what each drive measured before the SYNC (position to the count, currents
/// to the per-mille resolution), and each drive applies exactly the commanded voltage.
pub fn canopen_cyclic_exchange_over_vcan() -> CaseResult {
    let mut rig = VcanRig::new()?;
    rig.boot(Duration::from_secs(2))?;
    let n_cycles = 300u32;
    let mut n_incomplete = 0u32;
    let mut round_trips_us = Vec::with_capacity(n_cycles as usize);
    let period = Duration::from_millis(1);
    let mut next = Instant::now();
    for cycle in 0..n_cycles {
        let c = f64::from(cycle);
        let measurements: Vec<DriveMeasurement> = (0..rig.drives.len())
            .map(|i| DriveMeasurement {
                // Crosses the 32-bit boundary of 0x6064 half-way: the master unwraps.
                position_counts: i64::from(i32::MAX) - 150_000
                    + i64::from(cycle) * 1_000
                    + i as i64,
                velocity_counts_per_s: 1e6,
                current_d_a: 0.01 * c,
                current_q_a: -0.02 * c + i as f64,
                status_flags: 0,
            })
            .collect();
        for (drive, m) in rig.drives.iter_mut().zip(&measurements) {
            drive.set_measurement(*m);
        }
        let voltages: Vec<(f64, f64)> = (0..rig.drives.len())
            .map(|i| (0.001 * c, -0.5 + 0.25 * i as f64))
            .collect();
        let started = Instant::now();
        if !rig.cycle(&voltages, Duration::from_millis(50))? {
            n_incomplete += 1;
            continue;
        }
        round_trips_us.push(started.elapsed().as_micros() as u64);
        for (drive_idx, m) in measurements.iter().enumerate() {
            let got = rig.master.measurement(drive_idx).ok_or("no measurement")?;
            ensure(got.position_counts == m.position_counts, || {
                format!(
                    "cycle {cycle} drive {drive_idx}: position {} want {}",
                    got.position_counts, m.position_counts
                )
            })?;
            ensure(
                (got.current_d_a - m.current_d_a).abs() <= 0.0051
                    && (got.current_q_a - m.current_q_a).abs() <= 0.0051,
                || format!("cycle {cycle} drive {drive_idx}: currents {got:?} want {m:?}"),
            )?;
            let applied = rig.drives[drive_idx].voltage_command();
            let (ud_v, uq_v) = voltages[drive_idx];
            ensure(
                (applied.ud_v - ud_v).abs() < 1e-9 + 0.0005
                    && (applied.uq_v - uq_v).abs() < 1e-9 + 0.0005,
                || {
                    format!(
                        "cycle {cycle} drive {drive_idx}: applied {applied:?} want {voltages:?}"
                    )
                },
            )?;
        }
        next += period;
        if let Some(wait) = next.checked_duration_since(Instant::now()) {
            rig.pump_for(wait)?;
        } else {
            next = Instant::now();
        }
    }
    ensure(n_incomplete == 0, || {
        format!("{n_incomplete} of {n_cycles} cycles did not complete within 50 ms")
    })?;
    round_trips_us.sort_unstable();
    let median = round_trips_us[round_trips_us.len() / 2];
    let max = round_trips_us.last().copied().unwrap_or(0);
    println!(
        "cyclic exchange over {IFACE}: {n_cycles} cycles, SYNC to RPDO applied median {median} us, max {max} us"
    );
    for (drive_idx, drive) in rig.drives.iter().enumerate() {
        ensure(drive.counters().total() == 0, || {
            format!("drive {drive_idx} dropped frames: {:?}", drive.counters())
        })?;
    }
    ensure(rig.master.counters().total() == 0, || {
        format!("master dropped frames: {:?}", rig.master.counters())
    })?;
    Ok(())
}

/// The master process stops (no more heartbeats, SYNCs or RPDOs): each drive detects the
/// loss of the master's heartbeat 150 ms after the last one (0x1016:1 as configured),
/// zeroes its voltage, sends EMCY 0x8130 with the master's node id and drops to
/// pre-operational, and ends in fault after the stop hold.
pub fn canopen_heartbeat_loss_faults_drives_over_vcan() -> CaseResult {
    let mut rig = VcanRig::new()?;
    rig.boot(Duration::from_secs(2))?;
    // A master that dies stops SYNC and RPDOs too, and the (shorter) SYNC/RPDO watchdogs
    // would fire first; this case is about the heartbeat consumer, so the master keeps
    // its cycle going and only its heartbeat frames stop reaching the bus.
    let voltages = [(1.0, 2.0), (3.0, 4.0)];
    // Monitoring starts with the first master heartbeat after the 0x1016 write, so run
    // until one was sent after the boot (50 ms period), and a few cycles more.
    let enabled_ns = rig.now_ns();
    let mut n_after = 0;
    while n_after < 5 {
        rig.cycle(&voltages, Duration::from_millis(50))?;
        rig.pump_for(Duration::from_millis(1))?;
        if rig.last_master_heartbeat_ns > Some(enabled_ns) {
            n_after += 1;
        }
    }
    let heartbeat_cob = 0x700 + u16::from(rig.master.config().node_id.get());
    let last_heartbeat_ns = rig
        .last_master_heartbeat_ns
        .ok_or("the master never sent a heartbeat")?;
    // From now on the master's heartbeat frames are not sent; everything else is.
    let give_up = Instant::now() + Duration::from_secs(1);
    let mut fault_at_ns = None;
    while fault_at_ns.is_none() {
        ensure(Instant::now() < give_up, || {
            format!(
                "no heartbeat-loss fault within 1 s: events {:?}",
                rig.drive_events
            )
        })?;
        let now = rig.now_ns();
        let mut out = Vec::new();
        rig.master.begin_cycle(now, &mut |frame| out.push(frame));
        for (drive_idx, (ud_v, uq_v)) in voltages.iter().enumerate() {
            rig.master.set_voltage(drive_idx, volts(*ud_v, *uq_v));
        }
        rig.master.send_commands(&mut |frame| out.push(frame));
        for frame in out.iter().filter(|f| f.id() != heartbeat_cob) {
            send(&mut rig.master_bus, frame)?;
        }
        rig.pump_for(Duration::from_millis(1))?;
        fault_at_ns = rig.drive_events.iter().find_map(|(_, e)| match e {
            DriveEvent::Fault {
                cause: FaultCause::HeartbeatLoss { .. },
                at_ns,
            } => Some(*at_ns),
            _ => None,
        });
    }
    let fault_at_ns = fault_at_ns.unwrap_or(0);
    let latency_ms = fault_at_ns.saturating_sub(last_heartbeat_ns) as f64 * 1e-6;
    println!("heartbeat loss over {IFACE}: detected {latency_ms:.2} ms after the last heartbeat");
    ensure((150.0..=200.0).contains(&latency_ms), || {
        format!("detected {latency_ms:.2} ms after the last heartbeat, want 150..=200")
    })?;
    rig.pump_for(Duration::from_millis(30))?;
    for (drive_idx, drive) in rig.drives.iter().enumerate() {
        ensure(drive.voltage_command().ud_v == 0.0, || {
            format!(
                "drive {drive_idx} still applies {:?}",
                drive.voltage_command()
            )
        })?;
        ensure(drive.nmt_state() == NmtState::PreOperational, || {
            format!("drive {drive_idx} NMT {}", drive.nmt_state())
        })?;
        ensure(drive.power_state() == PowerState::Fault, || {
            format!("drive {drive_idx} power {}", drive.power_state())
        })?;
        let node = drive.node_id();
        let emcy = rig.master_rx.iter().any(|(_, f)| {
            matches!(Message::decode(f), Ok(Message::Emcy { node: n, emcy })
                if n == node && emcy.error_code == emcy_code::HEARTBEAT
                    && emcy.manufacturer[0] == 0x7F)
        });
        ensure(emcy, || {
            format!("no EMCY 0x8130 (master 0x7F) from node {node} on the bus")
        })?;
    }
    Ok(())
}

/// Garbage frames written with a raw socketcan socket while the cyclic exchange runs: every
/// one is counted under its reason by each drive (extended and remote frames by the
/// transport), nothing panics, and the exchange goes on without losing a cycle.
pub fn canopen_malformed_frame_flood_is_counted_over_vcan() -> CaseResult {
    use socketcan::{
        CanFrame as RawFrame, CanSocket, EmbeddedFrame, ExtendedId, Socket, StandardId,
    };

    let mut rig = VcanRig::new()?;
    rig.boot(Duration::from_secs(2))?;
    let flooder = CanSocket::open(IFACE)?;
    let std_frame = |id: u16, data: &[u8]| -> Result<RawFrame, String> {
        let id = StandardId::new(id).ok_or("id")?;
        RawFrame::new(id, data).ok_or_else(|| "frame".to_string())
    };
    // (frame, reason each drive counts; None = dropped by the transport)
    let garbage: Vec<(RawFrame, Option<DropReason>)> = vec![
        (std_frame(0x100, &[0; 8])?, Some(DropReason::UnknownCobId)), // TIME
        (std_frame(0x305, &[1, 2, 3])?, Some(DropReason::WrongDlc)),  // RPDO2, DLC 3
        (std_frame(0x000, &[1])?, Some(DropReason::WrongDlc)),        // NMT, DLC 1
        (std_frame(0x080, &[0])?, Some(DropReason::OutOfRange)),      // SYNC counter 0
        (std_frame(0x000, &[0x99, 5])?, Some(DropReason::OutOfRange)), // NMT command 0x99
        (std_frame(0x485, &[0; 8])?, Some(DropReason::NotMapped)),    // TPDO4
        (
            RawFrame::new(ExtendedId::new(0x0123_4567).ok_or("id")?, &[1, 2]).ok_or("frame")?,
            None,
        ),
        (
            RawFrame::new_remote(StandardId::new(0x705).ok_or("id")?, 1).ok_or("frame")?,
            None,
        ),
    ];
    let before: Vec<DropCounters> = rig.drives.iter().map(|d| *d.counters()).collect();
    let n_rounds = 250u64; // 2000 frames, 8 per cycle
    let zero = [(0.0, 0.0); 2];
    let mut n_incomplete = 0;
    for _ in 0..n_rounds {
        for (frame, _) in &garbage {
            let mut tries = 0;
            while let Err(e) = flooder.write_frame(frame) {
                tries += 1;
                if tries > 1000 {
                    return Err(format!("flood write: {e}").into());
                }
                std::thread::sleep(Duration::from_micros(20));
            }
        }
        if !rig.cycle(&zero, Duration::from_millis(50))? {
            n_incomplete += 1;
        }
    }
    rig.idle_cycles(Duration::from_millis(20))?;
    let n_sent = |reason: Option<DropReason>| {
        garbage.iter().filter(|(_, r)| *r == reason).count() as u64 * n_rounds
    };
    for (drive_idx, drive) in rig.drives.iter().enumerate() {
        for reason in DropReason::ALL {
            if reason == DropReason::UnsupportedFormat {
                continue;
            }
            let want = n_sent(Some(reason));
            let got = drive.counters().get(reason) - before[drive_idx].get(reason);
            ensure(got == want, || {
                format!(
                    "drive {drive_idx}: {} counted {got}, sent {want}",
                    reason.name()
                )
            })?;
        }
        ensure(drive.power_state() == PowerState::OperationEnabled, || {
            format!(
                "drive {drive_idx} power {} after the flood; faults {:?}",
                drive.power_state(),
                rig.faults()
            )
        })?;
    }
    let unsupported = rig.drive_unsupported.get(DropReason::UnsupportedFormat);
    ensure(unsupported == n_sent(None), || {
        format!(
            "transport counted {unsupported} unsupported frames, sent {}",
            n_sent(None)
        )
    })?;
    ensure(rig.master.all_enabled(), || {
        "master lost a drive during the flood".into()
    })?;
    ensure(n_incomplete == 0, || {
        format!("{n_incomplete} of {n_rounds} cycles incomplete during the flood")
    })?;
    println!(
        "flood over {IFACE}: {} garbage frames, all counted per reason by both drives",
        garbage.len() as u64 * n_rounds
    );
    Ok(())
}
