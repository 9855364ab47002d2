//! A simulated CiA 402 drive as one CANopen node, pure: frames and time in, frames out.
//!
//! [`DriveNode`] owns the node's object dictionary, NMT state, power state machine,
//! heartbeat producer, and the three watchdogs (master heartbeat, SYNC, RPDO). It knows
//! nothing of sockets or clocks: the caller feeds received frames with
//! [`DriveNode::on_frame`] and calls [`DriveNode::poll`] after each batch (and at least
//! once per cycle) to run timers and collect the frames to send.
//!
//! Fault reaction (all three watchdogs and [`DriveNode::raise_external_fault`]): the power
//! state machine enters fault reaction active (voltage forced to zero), an EMCY frame is
//! sent, a [`DriveEvent::Fault`] is queued for the log, and for communication faults a
//! node in NMT operational drops to pre-operational (CiA 301 0x1029 default behaviour).
//! Recovery: NMT start, then a controlword with a rising bit 7 (fault reset).
//!
//! ```
//! use can_bridge::drive::{DriveConfig, DriveNode};
//! use can_bridge::frame::{Message, NmtState, NodeId};
//! let mut drive = DriveNode::new(DriveConfig::new(NodeId::new(1).unwrap()), 0);
//! let mut sent = Vec::new();
//! drive.poll(0, &mut |frame| sent.push(frame));
//! let boot_up = Message::decode(&sent[0]).unwrap();
//! assert_eq!(boot_up, Message::Heartbeat { node: NodeId::new(1).unwrap(), state: NmtState::BootUp });
//! assert_eq!(drive.voltage_command().ud_v, 0.0);
//! ```

use core::fmt;

use crate::cia402::{
    PowerState, PowerStateMachine, QuickStopOption, StateMachineConfig, Transition,
    STATUSWORD_INTERNAL_LIMIT, STATUSWORD_REMOTE, STATUSWORD_WARNING,
};
use crate::diag::DropCounters;
use crate::frame::{
    emcy_code, AbortCode, CanFrame, Emergency, FrameError, FrameErrorKind, Message, NmtCommand,
    NmtState, NodeId, RxPdo, SdoRequest, SdoResponse, TxPdo,
};
use crate::od::{index, DeviceParams, ObjectDictionary};
use crate::ring::Ring;
use crate::units::Scaling;

/// Statusword bits the simulation may set through [`DriveMeasurement::status_flags`]:
/// warning (7), manufacturer (8, 14, 15), internal limit active (11).
pub const STATUS_FLAGS_MASK: u16 =
    STATUSWORD_WARNING | (1 << 8) | STATUSWORD_INTERNAL_LIMIT | 0xC000;

/// Error register 0x1001 bits.
pub mod error_register {
    /// Generic error.
    pub const GENERIC: u8 = 0x01;
    /// Communication error (overrun, error state, heartbeat).
    pub const COMMUNICATION: u8 = 0x10;
}

/// Settings of one simulated drive.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DriveConfig {
    /// Object dictionary defaults and limits.
    pub device: DeviceParams,
    /// Fault if no SYNC arrives for this long while NMT operational \[ns\]; 0 = off.
    pub sync_timeout_ns: u64,
    /// Fault if no RPDO2 (voltage) arrives for this long while operation enabled \[ns\];
    /// 0 = off.
    pub rpdo_timeout_ns: u64,
    /// How long quick stop / fault reaction hold zero voltage before moving on \[ns\].
    pub stop_hold_ns: u64,
}

impl DriveConfig {
    /// Defaults for node `node_id`: see [`DeviceParams::new`]; SYNC and RPDO timeouts
    /// 20 ms; stop hold 10 ms.
    pub const fn new(node_id: NodeId) -> Self {
        Self {
            device: DeviceParams::new(node_id),
            sync_timeout_ns: 20_000_000,
            rpdo_timeout_ns: 20_000_000,
            stop_hold_ns: 10_000_000,
        }
    }
}

/// What the simulated motor measures, sent in the TPDOs at each SYNC.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct DriveMeasurement {
    /// Encoder position \[counts\]; sent as the low 32 bits (0x6064 is INTEGER32), the
    /// master unwraps.
    pub position_counts: i64,
    /// Velocity [counts/s].
    pub velocity_counts_per_s: f64,
    /// d-axis current \[A\].
    pub current_d_a: f64,
    /// q-axis current \[A\].
    pub current_q_a: f64,
    /// Extra statusword bits, masked by [`STATUS_FLAGS_MASK`] (e.g. bit 11 when the
    /// plant clipped the voltage).
    pub status_flags: u16,
}

/// The voltage the drive applies to its motor.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct VoltageCommand {
    /// d-axis voltage \[V\].
    pub ud_v: f64,
    /// q-axis voltage \[V\].
    pub uq_v: f64,
}

/// Why the drive faulted.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum FaultCause {
    /// The master's heartbeat stopped (consumer heartbeat 0x1016 timed out).
    HeartbeatLoss {
        /// The monitored master.
        master: NodeId,
    },
    /// No SYNC within the SYNC timeout while operational.
    SyncLoss,
    /// No voltage RPDO within the RPDO timeout while operation enabled.
    RpdoTimeout,
    /// Raised by the simulation (e.g. the plant's fault stop).
    External {
        /// EMCY error code to report.
        error_code: u16,
    },
}

impl FaultCause {
    /// The EMCY / 0x603F error code.
    pub const fn error_code(self) -> u16 {
        match self {
            Self::HeartbeatLoss { .. } => emcy_code::HEARTBEAT,
            Self::SyncLoss => emcy_code::SYNC_LOSS,
            Self::RpdoTimeout => emcy_code::RPDO_TIMEOUT,
            Self::External { error_code } => error_code,
        }
    }

    /// Whether it is a communication fault (error register bit 4, NMT to pre-op).
    pub const fn is_communication(self) -> bool {
        !matches!(self, Self::External { .. })
    }
}

impl fmt::Display for FaultCause {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::HeartbeatLoss { master } => write!(f, "heartbeat of master {master} lost"),
            Self::SyncLoss => f.write_str("SYNC lost"),
            Self::RpdoTimeout => f.write_str("RPDO timeout"),
            Self::External { error_code } => write!(f, "external fault {error_code:#06x}"),
        }
    }
}

/// Something a log line should report.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DriveEvent {
    /// The node (re)booted and sent its boot-up message.
    BootUp,
    /// NMT state changed.
    NmtChanged {
        /// Before.
        from: NmtState,
        /// After.
        to: NmtState,
    },
    /// Power state changed.
    PowerChanged(Transition),
    /// A fault reaction started.
    Fault {
        /// Why.
        cause: FaultCause,
        /// When \[ns\].
        at_ns: u64,
    },
    /// A fault reset cleared the fault.
    FaultReset,
}

impl fmt::Display for DriveEvent {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::BootUp => f.write_str("boot-up"),
            Self::NmtChanged { from, to } => write!(f, "NMT {from} -> {to}"),
            Self::PowerChanged(t) => write!(f, "CiA 402 {} -> {} (transition {})", t.from, t.to, t.number),
            Self::Fault { cause, at_ns } => write!(
                f,
                "fault at {at_ns} ns: {cause}; fault reaction: quick stop, voltage zero, EMCY {:#06x}",
                cause.error_code()
            ),
            Self::FaultReset => f.write_str("fault reset"),
        }
    }
}

const TX_CAPACITY: usize = 32;
const EVENT_CAPACITY: usize = 16;

/// One simulated drive on the bus.
#[derive(Debug, Clone)]
pub struct DriveNode {
    config: DriveConfig,
    od: ObjectDictionary,
    nmt: NmtState,
    power: PowerStateMachine,
    tx: Ring<CanFrame, TX_CAPACITY>,
    events: Ring<DriveEvent, EVENT_CAPACITY>,
    next_heartbeat_ns: Option<u64>,
    /// Last master heartbeat; `None` until the first one (monitoring starts then).
    consumer_last_ns: Option<u64>,
    /// Last SYNC, armed on entering operational.
    sync_last_ns: Option<u64>,
    /// Last voltage RPDO, armed on entering operation enabled.
    rpdo_last_ns: Option<u64>,
    voltage_mv: (i32, i32),
    target_torque_permille: i16,
    measurement: DriveMeasurement,
    last_tpdo3: Option<(i8, u16)>,
    counters: DropCounters,
    n_syncs: u64,
    n_voltage_rpdos: u64,
    n_target_rpdos: u64,
}

impl DriveNode {
    /// A node that has just been powered: the boot-up message is queued for the first
    /// [`poll`](Self::poll).
    pub fn new(config: DriveConfig, now_ns: u64) -> Self {
        let od = ObjectDictionary::new(&config.device);
        let power = PowerStateMachine::new(StateMachineConfig {
            quick_stop_option: config.device.quick_stop_option,
            stop_hold_ns: config.stop_hold_ns,
        });
        let mut node = Self {
            config,
            od,
            nmt: NmtState::BootUp,
            power,
            tx: Ring::new(),
            events: Ring::new(),
            next_heartbeat_ns: None,
            consumer_last_ns: None,
            sync_last_ns: None,
            rpdo_last_ns: None,
            voltage_mv: (0, 0),
            target_torque_permille: 0,
            measurement: DriveMeasurement::default(),
            last_tpdo3: None,
            counters: DropCounters::default(),
            n_syncs: 0,
            n_voltage_rpdos: 0,
            n_target_rpdos: 0,
        };
        node.boot(now_ns);
        node
    }

    /// Node id.
    pub fn node_id(&self) -> NodeId {
        self.config.device.node_id
    }

    /// NMT state.
    pub fn nmt_state(&self) -> NmtState {
        self.nmt
    }

    /// CiA 402 power state.
    pub fn power_state(&self) -> PowerState {
        self.power.state()
    }

    /// The statusword as sent in TPDO1.
    pub fn statusword(&self) -> u16 {
        self.power.statusword()
            | STATUSWORD_REMOTE
            | (self.measurement.status_flags & STATUS_FLAGS_MASK)
    }

    /// The object dictionary.
    pub fn od(&self) -> &ObjectDictionary {
        &self.od
    }

    /// Dropped-frame counters.
    pub fn counters(&self) -> &DropCounters {
        &self.counters
    }

    /// Frames lost because the transmit queue was full (poll not called often enough).
    pub fn tx_overflows(&self) -> u64 {
        self.tx.overflows()
    }

    /// SYNCs processed while operational.
    pub fn n_syncs(&self) -> u64 {
        self.n_syncs
    }

    /// Voltage RPDOs accepted; the drive-sim role forwards a Command when it changes.
    pub fn n_voltage_rpdos(&self) -> u64 {
        self.n_voltage_rpdos
    }

    /// Target position RPDOs (RPDO4, 0x607A) accepted.
    pub fn n_target_rpdos(&self) -> u64 {
        self.n_target_rpdos
    }

    /// Target position 0x607A \[counts\]: the last one received (the master carries the
    /// controller's reference in it; the direct voltage mode does not use it).
    pub fn target_position_counts(&self) -> i32 {
        self.od.get(index::TARGET_POSITION, 0).unwrap_or(0) as i32
    }

    /// The voltage to apply: the last command, or zero unless NMT operational and
    /// operation enabled.
    pub fn voltage_command(&self) -> VoltageCommand {
        if self.output_enabled() {
            VoltageCommand {
                ud_v: Scaling::mv_to_volts(self.voltage_mv.0),
                uq_v: Scaling::mv_to_volts(self.voltage_mv.1),
            }
        } else {
            VoltageCommand::default()
        }
    }

    /// Whether the drive applies its voltage command now (NMT operational and operation
    /// enabled); otherwise [`voltage_command`](Self::voltage_command) is zero.
    pub fn output_enabled(&self) -> bool {
        self.nmt == NmtState::Operational && self.power.output_enabled()
    }

    /// Target torque 0x6071 [‰] (stored only: the direct voltage mode does not use it).
    pub fn target_torque_permille(&self) -> i16 {
        self.target_torque_permille
    }

    /// Sets what the next SYNC's TPDOs report.
    pub fn set_measurement(&mut self, measurement: DriveMeasurement) {
        self.measurement = measurement;
    }

    /// Takes the oldest queued event (for the log).
    pub fn pop_event(&mut self) -> Option<DriveEvent> {
        self.events.pop()
    }

    /// Starts the fault reaction for a fault detected by the simulation.
    pub fn raise_external_fault(&mut self, error_code: u16, now_ns: u64) {
        self.raise_fault(FaultCause::External { error_code }, now_ns);
    }

    /// Processes one received frame. Frames for other nodes are ignored (`Ok`); frames
    /// that are malformed or not accepted now are counted and returned as errors.
    pub fn on_frame(&mut self, frame: &CanFrame, now_ns: u64) -> Result<(), FrameError> {
        let result = self.dispatch(frame, now_ns);
        if let Err(err) = &result {
            self.counters.record(err.reason());
        }
        result
    }

    fn dispatch(&mut self, frame: &CanFrame, now_ns: u64) -> Result<(), FrameError> {
        let me = self.node_id();
        match Message::decode(frame)? {
            Message::Nmt { command, target } if target.addresses(me) => {
                self.nmt_command(command, now_ns);
                Ok(())
            }
            Message::Sync { .. } => {
                if self.nmt == NmtState::Operational {
                    self.on_sync(now_ns);
                }
                Ok(())
            }
            Message::Heartbeat { node, .. } => {
                if self.consumer().is_some_and(|(master, _)| master == node) {
                    self.consumer_last_ns = Some(now_ns);
                }
                Ok(())
            }
            Message::SdoRequest { node, request } if node == me => {
                if self.nmt == NmtState::Stopped {
                    return Err(FrameError::new(
                        frame,
                        FrameErrorKind::WrongNmtState {
                            object: "SDO request",
                            state: self.nmt,
                        },
                    ));
                }
                if let Some(response) = self.on_sdo(request, now_ns) {
                    self.tx
                        .push(Message::SdoResponse { node: me, response }.encode());
                }
                Ok(())
            }
            Message::Rpdo { node, pdo } if node == me => {
                if self.nmt != NmtState::Operational {
                    return Err(FrameError::new(
                        frame,
                        FrameErrorKind::WrongNmtState {
                            object: "RPDO",
                            state: self.nmt,
                        },
                    ));
                }
                self.on_rpdo(pdo, now_ns)
                    .map_err(|kind| FrameError::new(frame, kind))
            }
            _ => Ok(()),
        }
    }

    /// Runs the timers due at `now_ns` and hands every queued frame to `out`.
    pub fn poll(&mut self, now_ns: u64, out: &mut impl FnMut(CanFrame)) {
        if let Some(transition) = self.power.poll(now_ns) {
            self.on_transition(transition, now_ns);
        }
        if let (Some(last), Some((master, timeout_ms))) = (self.consumer_last_ns, self.consumer()) {
            if now_ns.saturating_sub(last) > u64::from(timeout_ms) * 1_000_000 {
                // Monitoring restarts with the next heartbeat (CiA 301 7.2.8.3.2.1).
                self.consumer_last_ns = None;
                self.raise_fault(FaultCause::HeartbeatLoss { master }, now_ns);
            }
        }
        if let Some(last) = self.sync_last_ns {
            if self.config.sync_timeout_ns > 0
                && now_ns.saturating_sub(last) > self.config.sync_timeout_ns
            {
                self.sync_last_ns = None;
                self.raise_fault(FaultCause::SyncLoss, now_ns);
            }
        }
        if let Some(last) = self.rpdo_last_ns {
            if self.config.rpdo_timeout_ns > 0
                && now_ns.saturating_sub(last) > self.config.rpdo_timeout_ns
            {
                self.rpdo_last_ns = None;
                self.raise_fault(FaultCause::RpdoTimeout, now_ns);
            }
        }
        if let Some(next) = self.next_heartbeat_ns {
            if now_ns >= next {
                let period_ns = self.heartbeat_period_ns();
                self.tx.push(
                    Message::Heartbeat {
                        node: self.node_id(),
                        state: self.nmt,
                    }
                    .encode(),
                );
                // Keep the phase, but never queue a burst after a long pause.
                let mut next = next.saturating_add(period_ns);
                if next <= now_ns {
                    next = now_ns.saturating_add(period_ns);
                }
                self.next_heartbeat_ns = (period_ns > 0).then_some(next);
            }
        }
        while let Some(frame) = self.tx.pop() {
            out(frame);
        }
    }

    fn heartbeat_period_ns(&self) -> u64 {
        let ms = self.od.get(index::PRODUCER_HEARTBEAT, 0).unwrap_or(0);
        u64::try_from(ms).unwrap_or(0) * 1_000_000
    }

    /// The monitored master and timeout from 0x1016:1, if monitoring is configured.
    fn consumer(&self) -> Option<(NodeId, u16)> {
        let raw = self.od.get(index::CONSUMER_HEARTBEAT, 1).unwrap_or(0) as u32;
        let node = NodeId::new(((raw >> 16) & 0xFF) as u8).ok()?;
        let time_ms = (raw & 0xFFFF) as u16;
        (time_ms > 0).then_some((node, time_ms))
    }

    fn boot(&mut self, now_ns: u64) {
        self.push_event(DriveEvent::BootUp);
        self.tx.push(
            Message::Heartbeat {
                node: self.node_id(),
                state: NmtState::BootUp,
            }
            .encode(),
        );
        self.consumer_last_ns = None;
        self.sync_last_ns = None;
        self.rpdo_last_ns = None;
        let period_ns = self.heartbeat_period_ns();
        self.next_heartbeat_ns = (period_ns > 0).then(|| now_ns.saturating_add(period_ns));
        let from = self.nmt;
        self.nmt = NmtState::PreOperational;
        self.push_event(DriveEvent::NmtChanged {
            from,
            to: NmtState::PreOperational,
        });
    }

    fn set_nmt(&mut self, to: NmtState, now_ns: u64) {
        let from = self.nmt;
        if from == to {
            return;
        }
        self.nmt = to;
        self.push_event(DriveEvent::NmtChanged { from, to });
        if from == NmtState::Operational {
            self.sync_last_ns = None;
            // CiA 402 0x6007 "abort connection" option 3: quick stop.
            if let Some(transition) = self.power.quick_stop(now_ns) {
                self.on_transition(transition, now_ns);
            }
        }
        if to == NmtState::Operational {
            self.sync_last_ns = Some(now_ns);
            self.last_tpdo3 = None;
        }
    }

    fn nmt_command(&mut self, command: NmtCommand, now_ns: u64) {
        match command {
            NmtCommand::Start => self.set_nmt(NmtState::Operational, now_ns),
            NmtCommand::Stop => self.set_nmt(NmtState::Stopped, now_ns),
            NmtCommand::EnterPreOperational => self.set_nmt(NmtState::PreOperational, now_ns),
            NmtCommand::ResetNode => {
                self.set_nmt(NmtState::PreOperational, now_ns);
                self.od.reset_all();
                self.power.reset();
                self.power
                    .set_quick_stop_option(self.config.device.quick_stop_option);
                self.voltage_mv = (0, 0);
                self.target_torque_permille = 0;
                self.nmt = NmtState::BootUp;
                self.boot(now_ns);
            }
            NmtCommand::ResetCommunication => {
                self.set_nmt(NmtState::PreOperational, now_ns);
                self.od.reset_communication();
                self.nmt = NmtState::BootUp;
                self.boot(now_ns);
            }
        }
    }

    fn on_sync(&mut self, now_ns: u64) {
        self.sync_last_ns = Some(now_ns);
        self.n_syncs = self.n_syncs.wrapping_add(1);
        let node = self.node_id();
        let scaling = self.config.device.scaling;
        let m = self.measurement;
        self.tx.push(
            Message::Tpdo {
                node,
                pdo: TxPdo::StatusPosition {
                    statusword: self.statusword(),
                    // 0x6064 is 32 bits: send the low half, the master unwraps.
                    position_counts: m.position_counts as i32,
                },
            }
            .encode(),
        );
        self.tx.push(
            Message::Tpdo {
                node,
                pdo: TxPdo::VelocityCurrent {
                    velocity_counts_per_s: Scaling::velocity_to_bus(m.velocity_counts_per_s),
                    current_d_permille: scaling.current_a_to_permille(m.current_d_a),
                    current_q_permille: scaling.current_a_to_permille(m.current_q_a),
                },
            }
            .encode(),
        );
        let mode = self
            .od
            .get(index::MODES_OF_OPERATION_DISPLAY, 0)
            .unwrap_or(0) as i8;
        let error_code = self.od.get(index::ERROR_CODE, 0).unwrap_or(0) as u16;
        if self.last_tpdo3 != Some((mode, error_code)) {
            self.last_tpdo3 = Some((mode, error_code));
            self.tx.push(
                Message::Tpdo {
                    node,
                    pdo: TxPdo::ModeError {
                        mode_display: mode,
                        error_code,
                    },
                }
                .encode(),
            );
        }
    }

    fn on_rpdo(&mut self, pdo: RxPdo, now_ns: u64) -> Result<(), FrameErrorKind> {
        let range = |od: &ObjectDictionary, idx, sub, field, value: i64| {
            od.check_value(idx, sub, value)
                .map_err(|_| FrameErrorKind::OutOfRange { field, value })
        };
        match pdo {
            RxPdo::Controlword { controlword } => {
                self.apply_controlword(controlword, now_ns);
            }
            RxPdo::Voltage { ud_mv, uq_mv } => {
                range(
                    &self.od,
                    index::VOLTAGE_COMMAND,
                    1,
                    "ud [mV]",
                    i64::from(ud_mv),
                )?;
                range(
                    &self.od,
                    index::VOLTAGE_COMMAND,
                    2,
                    "uq [mV]",
                    i64::from(uq_mv),
                )?;
                self.set_voltage(ud_mv, uq_mv);
                self.n_voltage_rpdos = self.n_voltage_rpdos.wrapping_add(1);
                if self.rpdo_last_ns.is_some() {
                    self.rpdo_last_ns = Some(now_ns);
                }
            }
            RxPdo::TorqueMode {
                target_torque_permille,
                mode,
            } => {
                let torque = i64::from(target_torque_permille);
                range(
                    &self.od,
                    index::TARGET_TORQUE,
                    0,
                    "target torque [permille]",
                    torque,
                )?;
                range(
                    &self.od,
                    index::MODES_OF_OPERATION,
                    0,
                    "mode of operation",
                    i64::from(mode),
                )?;
                self.target_torque_permille = target_torque_permille;
                self.od.set(index::TARGET_TORQUE, 0, torque);
                self.od.set(index::MODES_OF_OPERATION, 0, i64::from(mode));
                self.od
                    .set(index::MODES_OF_OPERATION_DISPLAY, 0, i64::from(mode));
            }
            RxPdo::TargetPosition {
                target_position_counts,
            } => {
                self.od
                    .set(index::TARGET_POSITION, 0, i64::from(target_position_counts));
                self.n_target_rpdos = self.n_target_rpdos.wrapping_add(1);
            }
        }
        Ok(())
    }

    fn set_voltage(&mut self, ud_mv: i32, uq_mv: i32) {
        self.voltage_mv = (ud_mv, uq_mv);
        self.od.set(index::VOLTAGE_COMMAND, 1, i64::from(ud_mv));
        self.od.set(index::VOLTAGE_COMMAND, 2, i64::from(uq_mv));
    }

    /// Serves one SDO request; `None` for requests that get no answer (an abort).
    fn on_sdo(&mut self, request: SdoRequest, now_ns: u64) -> Option<SdoResponse> {
        let response = match request {
            SdoRequest::Upload { index, sub } => {
                self.refresh_live_objects();
                match self.od.read(index, sub) {
                    Ok((raw, size)) => {
                        let mut data = raw.to_le_bytes();
                        for byte in &mut data[usize::from(size)..] {
                            *byte = 0;
                        }
                        SdoResponse::Upload {
                            index,
                            sub,
                            data,
                            size,
                        }
                    }
                    Err(code) => SdoResponse::Abort { index, sub, code },
                }
            }
            SdoRequest::Download {
                index,
                sub,
                data,
                size,
            } => match self.od.write(index, sub, &data, size) {
                Ok(value) => {
                    self.after_download(index, sub, value, now_ns);
                    SdoResponse::DownloadAck { index, sub }
                }
                Err(code) => SdoResponse::Abort { index, sub, code },
            },
            // Expedited transfers are complete in one frame, so there is nothing to
            // abort; CiA 301 sends no answer to an abort.
            SdoRequest::Abort { .. } => return None,
            SdoRequest::Unsupported { index, sub, .. } => SdoResponse::Abort {
                index,
                sub,
                code: AbortCode::UNKNOWN_COMMAND,
            },
        };
        Some(response)
    }

    /// Side effects of an accepted SDO download.
    fn after_download(&mut self, idx: u16, sub: u8, value: i64, now_ns: u64) {
        match (idx, sub) {
            (index::CONTROLWORD, 0) => self.apply_controlword(value as u16, now_ns),
            (index::PRODUCER_HEARTBEAT, 0) => {
                let period_ns = self.heartbeat_period_ns();
                self.next_heartbeat_ns = (period_ns > 0).then(|| now_ns.saturating_add(period_ns));
            }
            (index::CONSUMER_HEARTBEAT, 1) => self.consumer_last_ns = None,
            (index::VOLTAGE_COMMAND, 1) => self.voltage_mv.0 = value as i32,
            (index::VOLTAGE_COMMAND, 2) => self.voltage_mv.1 = value as i32,
            (index::TARGET_TORQUE, 0) => self.target_torque_permille = value as i16,
            (index::SIMULATED_FAULT, 0) => {
                self.od.set(index::SIMULATED_FAULT, 0, 0);
                if value != 0 {
                    self.raise_external_fault(value as u16, now_ns);
                }
            }
            (index::QUICK_STOP_OPTION, 0) => {
                if let Some(option) = QuickStopOption::from_code(value as i16) {
                    self.power.set_quick_stop_option(option);
                }
            }
            (index::MODES_OF_OPERATION, 0) => {
                self.od.set(index::MODES_OF_OPERATION_DISPLAY, 0, value);
            }
            _ => {}
        }
    }

    fn refresh_live_objects(&mut self) {
        let scaling = self.config.device.scaling;
        let m = self.measurement;
        let statusword = self.statusword();
        self.od.set(index::STATUSWORD, 0, i64::from(statusword));
        self.od.set(
            index::POSITION_ACTUAL,
            0,
            i64::from(m.position_counts as i32),
        );
        self.od.set(
            index::VELOCITY_ACTUAL,
            0,
            i64::from(Scaling::velocity_to_bus(m.velocity_counts_per_s)),
        );
        self.od.set(
            index::CURRENT_ACTUAL_DQ,
            1,
            i64::from(scaling.current_a_to_permille(m.current_d_a)),
        );
        self.od.set(
            index::CURRENT_ACTUAL_DQ,
            2,
            i64::from(scaling.current_a_to_permille(m.current_q_a)),
        );
    }

    fn apply_controlword(&mut self, controlword: u16, now_ns: u64) {
        self.od.set(index::CONTROLWORD, 0, i64::from(controlword));
        if let Some(transition) = self.power.on_controlword(controlword, now_ns) {
            self.on_transition(transition, now_ns);
        }
    }

    fn on_transition(&mut self, transition: Transition, now_ns: u64) {
        self.push_event(DriveEvent::PowerChanged(transition));
        if transition.to == PowerState::OperationEnabled {
            // Start from zero voltage and arm the RPDO watchdog.
            self.set_voltage(0, 0);
            self.rpdo_last_ns = Some(now_ns);
        }
        if transition.from == PowerState::OperationEnabled {
            self.set_voltage(0, 0);
            self.rpdo_last_ns = None;
        }
        if transition.number == 15 {
            self.od.set(index::ERROR_REGISTER, 0, 0);
            self.od.set(index::ERROR_CODE, 0, 0);
            self.push_event(DriveEvent::FaultReset);
            self.send_emcy(emcy_code::NO_ERROR, [0; 5]);
        }
    }

    fn raise_fault(&mut self, cause: FaultCause, now_ns: u64) {
        let code = cause.error_code();
        let mut register = error_register::GENERIC;
        if cause.is_communication() {
            register |= error_register::COMMUNICATION;
        }
        self.od.set(index::ERROR_REGISTER, 0, i64::from(register));
        self.od.set(index::ERROR_CODE, 0, i64::from(code));
        if let Some(transition) = self.power.on_fault(now_ns) {
            self.on_transition(transition, now_ns);
        }
        // Manufacturer bytes: [cause detail, 0, 0, 0, 0]; the detail is
        // the lost master's node id for a heartbeat loss.
        let detail = match cause {
            FaultCause::HeartbeatLoss { master } => master.get(),
            _ => 0,
        };
        self.send_emcy(code, [detail, 0, 0, 0, 0]);
        self.push_event(DriveEvent::Fault {
            cause,
            at_ns: now_ns,
        });
        if cause.is_communication() && self.nmt == NmtState::Operational {
            self.set_nmt(NmtState::PreOperational, now_ns);
        }
    }

    fn send_emcy(&mut self, error_code: u16, manufacturer: [u8; 5]) {
        // CiA 301: no EMCY in stopped.
        if self.nmt == NmtState::Stopped {
            return;
        }
        let error_register = self.od.get(index::ERROR_REGISTER, 0).unwrap_or(0) as u8;
        self.tx.push(
            Message::Emcy {
                node: self.node_id(),
                emcy: Emergency {
                    error_code,
                    error_register,
                    manufacturer,
                },
            }
            .encode(),
        );
    }

    fn push_event(&mut self, event: DriveEvent) {
        self.events.push_overwrite(event);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frame::NmtTarget;

    const NODE: NodeId = match NodeId::new(6) {
        Ok(node) => node,
        Err(_) => NodeId::MASTER_DEFAULT,
    };

    fn frames_of(drive: &mut DriveNode, now_ns: u64) -> Vec<Message> {
        let mut out = Vec::new();
        drive.poll(now_ns, &mut |f| out.push(Message::decode(&f).unwrap()));
        out
    }

    fn nmt_frame(command: NmtCommand) -> CanFrame {
        Message::Nmt {
            command,
            target: NmtTarget::Node(NODE),
        }
        .encode()
    }

    fn enabled(now_ns: u64) -> DriveNode {
        let mut drive = DriveNode::new(DriveConfig::new(NODE), now_ns);
        frames_of(&mut drive, now_ns);
        drive
            .on_frame(&nmt_frame(NmtCommand::Start), now_ns)
            .unwrap();
        for controlword in [0x06, 0x07, 0x0F] {
            let frame = Message::Rpdo {
                node: NODE,
                pdo: RxPdo::Controlword { controlword },
            }
            .encode();
            drive.on_frame(&frame, now_ns).unwrap();
        }
        assert_eq!(drive.power_state(), PowerState::OperationEnabled);
        drive
    }

    #[test]
    fn heartbeat_producer_follows_0x1017() {
        let mut drive = DriveNode::new(DriveConfig::new(NODE), 0);
        let boot = frames_of(&mut drive, 0);
        assert_eq!(
            boot,
            [Message::Heartbeat {
                node: NODE,
                state: NmtState::BootUp
            }]
        );
        assert!(frames_of(&mut drive, 99_999_999).is_empty());
        assert_eq!(
            frames_of(&mut drive, 100_000_000),
            [Message::Heartbeat {
                node: NODE,
                state: NmtState::PreOperational
            }]
        );
        // After a long pause one heartbeat, not a burst.
        assert_eq!(frames_of(&mut drive, 1_000_000_000).len(), 1);
    }

    #[test]
    fn external_fault_sends_its_emcy_and_keeps_nmt_state() {
        let mut drive = enabled(0);
        drive.raise_external_fault(0x5000, 1_000);
        let out = frames_of(&mut drive, 1_000);
        assert!(out.contains(&Message::Emcy {
            node: NODE,
            emcy: Emergency {
                error_code: 0x5000,
                error_register: error_register::GENERIC,
                manufacturer: [0; 5],
            }
        }));
        assert_eq!(drive.nmt_state(), NmtState::Operational);
        assert_eq!(drive.power_state(), PowerState::FaultReactionActive);
        assert_eq!(drive.od().get(index::ERROR_CODE, 0), Some(0x5000));
    }

    #[test]
    fn reset_node_clears_a_fault_but_reset_communication_does_not() {
        let mut drive = enabled(0);
        drive.raise_external_fault(0x5000, 0);
        frames_of(&mut drive, 20_000_000);
        assert_eq!(drive.power_state(), PowerState::Fault);
        drive
            .on_frame(&nmt_frame(NmtCommand::ResetCommunication), 20_000_000)
            .unwrap();
        let out = frames_of(&mut drive, 20_000_000);
        assert!(out.contains(&Message::Heartbeat {
            node: NODE,
            state: NmtState::BootUp
        }));
        assert_eq!(drive.power_state(), PowerState::Fault);
        drive
            .on_frame(&nmt_frame(NmtCommand::ResetNode), 21_000_000)
            .unwrap();
        frames_of(&mut drive, 21_000_000);
        assert_eq!(drive.power_state(), PowerState::SwitchOnDisabled);
        assert_eq!(drive.nmt_state(), NmtState::PreOperational);
        assert_eq!(drive.od().get(index::ERROR_REGISTER, 0), Some(0));
    }

    #[test]
    fn voltage_is_zero_until_enabled_and_resets_on_enable() {
        let mut drive = DriveNode::new(DriveConfig::new(NODE), 0);
        frames_of(&mut drive, 0);
        drive.on_frame(&nmt_frame(NmtCommand::Start), 0).unwrap();
        let volts = Message::Rpdo {
            node: NODE,
            pdo: RxPdo::Voltage {
                ud_mv: 1_000,
                uq_mv: 2_000,
            },
        }
        .encode();
        drive.on_frame(&volts, 0).unwrap();
        assert_eq!(drive.voltage_command(), VoltageCommand::default());
        let mut drive = enabled(0);
        assert_eq!(drive.voltage_command(), VoltageCommand::default());
        drive.on_frame(&volts, 0).unwrap();
        assert_eq!(
            drive.voltage_command(),
            VoltageCommand {
                ud_v: 1.0,
                uq_v: 2.0
            }
        );
    }
}
