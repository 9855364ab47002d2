//! The two processes that move data between a CAN bus and shared memory.
//!
//! - [`drive_sim`]: presents each simulated motor of a plant-server instance as a CiA 402
//!   drive node; Samples become TPDOs, RPDO voltages become Commands.
//! - [`master`]: what a PC controller uses toward real amplifiers; it boots the nodes, sends
//!   SYNC, and publishes the drives' TPDOs as Samples into its own instance, so an
//!   unmodified controller process talks to it.
//!
//! Unlike the protocol modules these touch the clock, sockets and iceoryx2 (through
//! `runtime`); the protocol logic stays in [`crate::drive`] and [`crate::master`].
//!
//! Mapping between the shared-memory wire types and the bus: the drives of the scenario's
//! controller `--controller-index` (default 0) are the nodes; drive index `d` is node id
//! `d + 1` and carries encoder `d` (position) and the currents of drive `d`.

pub mod drive_sim;
pub mod master;

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::Path;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use runtime::scenario::Scenario;

use crate::bus::CanTransport;
use crate::diag::{DropReason, WarnLimiter};
use crate::frame::{CanFrame, FrameError, NodeId};
use crate::io::{Ready, RecvError, SendError, SendOrRecvError, SocketCanBus};
use crate::timing::{BusEmulator, BusLoadMeter, BusTiming, LoadStats};
use crate::units::Scaling;
use runtime::clock::monotonic_ns;

/// Why a role cannot start or had to stop.
#[derive(Debug, thiserror::Error)]
pub enum RoleError {
    /// The scenario does not fit the bus mapping.
    #[error("{0}")]
    Scenario(String),
    /// The CAN interface failed.
    #[error(transparent)]
    Open(#[from] crate::io::OpenError),
    /// Sending failed for good.
    #[error(transparent)]
    Send(#[from] SendError),
    /// Receiving failed for good.
    #[error(transparent)]
    Recv(RecvError),
    /// Shared memory failed.
    #[error(transparent)]
    Ipc(#[from] runtime::ipc::IpcError),
    /// The log file could not be written.
    #[error("CAN log {path}: {source}")]
    Log {
        /// The file.
        path: String,
        /// Cause.
        source: std::io::Error,
    },
    /// A peer did not show up or went silent.
    #[error("{0}")]
    Timeout(String),
    /// A drive fault could not be recovered: the run cannot go on.
    #[error("{0}")]
    DriveFault(String),
}

/// What both roles take from the scenario.
#[derive(Debug, Clone)]
pub struct BusPlan {
    /// Drive indices of the replaced controller, in node order.
    pub drives: Vec<usize>,
    /// Node id of each drive (`drive + 1`).
    pub nodes: Vec<NodeId>,
    /// The replaced controller's id (used in the Commands the drive-sim publishes).
    pub controller_id: u32,
    /// Its drive mask.
    pub drive_mask: u32,
    /// Scaling of positions and currents on the bus.
    pub scaling: Scaling,
    /// Voltage limit of the drives \[mV\] (the plant's DC bus voltage).
    pub max_voltage_mv: i32,
    /// Cycle period \[ns\].
    pub period_ns: u64,
    /// Whether the plant runs in lockstep (no wall-clock deadlines).
    pub lockstep: bool,
    /// Cycles in the run.
    pub n_cycles: u64,
    /// How long to wait for peers \[ns\].
    pub startup_timeout_ns: u64,
    /// Fraction of the period within which a command must be sent (realtime).
    pub deadline_fraction: f64,
    /// Whether the roles delay their frames by their frame time at the bitrate (for a
    /// bus without timing of its own, like vcan); off unless `--emulate-bitrate`.
    pub emulate_bitrate: bool,
    /// Whether the bus is the clock (`--bus-clock`): the master paces SYNC at the period in
    /// realtime while the plant runs in lockstep and steps once per bus cycle, as a plant
    /// behind drives under a real CANopen master would. Off unless asked for.
    pub bus_clock: bool,
}

impl BusPlan {
    /// The plan for controller `controller_index` of `scenario`.
    pub fn new(scenario: &Scenario, controller_index: usize) -> Result<Self, RoleError> {
        let controller = scenario.controllers.get(controller_index).ok_or_else(|| {
            RoleError::Scenario(format!(
                "--controller-index {controller_index}: the scenario has {} controller(s)",
                scenario.controllers.len()
            ))
        })?;
        if controller.drives.is_empty() || controller.drives.len() > crate::master::MAX_NODES {
            return Err(RoleError::Scenario(format!(
                "controller {} owns {} drives; a CAN bridge handles 1 to {}",
                controller.id,
                controller.drives.len(),
                crate::master::MAX_NODES
            )));
        }
        let mut nodes = Vec::with_capacity(controller.drives.len());
        for &drive in &controller.drives {
            let raw = u8::try_from(drive + 1).unwrap_or(0);
            let node = NodeId::new(raw).map_err(|e| {
                RoleError::Scenario(format!("drive {drive} has no CANopen node id: {e}"))
            })?;
            nodes.push(node);
        }
        let resolution_m = scenario.plant.encoder_resolution_m;
        let counts_per_m = (1.0 / resolution_m).round();
        if !(1.0..=f64::from(u32::MAX)).contains(&counts_per_m) {
            return Err(RoleError::Scenario(format!(
                "plant.encoder_resolution_m = {resolution_m} gives {counts_per_m} counts/m; \
                 object 0x2010 holds 1 to 2^32 - 1"
            )));
        }
        let defaults = crate::od::DeviceParams::new(NodeId::MASTER_DEFAULT).scaling;
        Ok(Self {
            drives: controller.drives.clone(),
            nodes,
            controller_id: controller.id,
            drive_mask: controller.drive_mask(),
            scaling: Scaling {
                counts_per_m: counts_per_m as u32,
                ..defaults
            },
            max_voltage_mv: Scaling::volts_to_mv(scenario.plant.bus_voltage_v),
            period_ns: runtime::clock::period_ns(scenario.run.rate_hz),
            lockstep: scenario.run.mode == runtime::scenario::Mode::Lockstep,
            n_cycles: scenario.n_cycles(),
            startup_timeout_ns: (scenario.run.startup_timeout_s * 1e9) as u64,
            deadline_fraction: scenario.run.deadline_fraction,
            emulate_bitrate: false,
            bus_clock: false,
        })
    }

    /// Whether the bus runs without wall-clock pacing: a lockstep plant that the bus does
    /// not clock. Then every wait is bounded only by the startup timeout.
    pub fn unpaced(&self) -> bool {
        self.lockstep && !self.bus_clock
    }

    /// Heartbeat and SYNC/RPDO watchdog timeout in lockstep \[ms\]: the startup timeout
    /// (at most 65 s), since a lockstep cycle has no wall-clock bound.
    pub fn lockstep_watchdog_ms(&self) -> u16 {
        u16::try_from(self.startup_timeout_ns / 1_000_000).unwrap_or(u16::MAX)
    }

    /// Watchdog timeouts in realtime \[ms\]: 20 periods (at least 20 ms), so a slow rate
    /// on a loaded machine does not fault the drives on every scheduling hiccup.
    pub fn realtime_watchdog_ms(&self) -> u16 {
        let ns = (20 * self.period_ns).max(20_000_000);
        u16::try_from(ns / 1_000_000).unwrap_or(u16::MAX)
    }

    /// Bits per cycle on the bus with worst-case stuffing (SYNC 53, per drive TPDO1 111,
    /// TPDO2 130, RPDO2 130, RPDO4 92), and their time at `timing`.
    pub fn cycle_budget(&self, timing: BusTiming) -> (u64, u64) {
        let bits = 53 + 463 * self.nodes.len() as u64;
        (bits, timing.bits_time_ns(bits))
    }
}

/// One socket on the bus plus what every role does with it: candump log, bus load,
/// dropped-frame counting with rate-limited warnings.
pub struct BusPort {
    bus: SocketCanBus,
    role: &'static str,
    log: Option<(BufWriter<File>, String)>,
    meter: BusLoadMeter,
    /// With `--emulate-bitrate`: the bus occupancy frames are delayed by.
    emulator: Option<BusEmulator>,
    limiter: WarnLimiter,
    /// Frames dropped at the transport (extended, remote, error).
    pub n_unsupported: u64,
    /// Frames sent.
    pub n_sent: u64,
    /// Frames received.
    pub n_received: u64,
    /// Per-cycle bus load.
    pub load: LoadStats,
    /// Time spent waiting for the emulated bus \[ns\].
    pub emulated_wait_ns: u64,
}

impl BusPort {
    /// Opens `iface`; with `log`, every frame sent and received is written there in
    /// candump's log format. With `emulate_bitrate` each frame sent waits until the
    /// emulated bus has carried it at `bitrate_bps` (see [`BusEmulator`]).
    pub fn open(
        iface: &str,
        role: &'static str,
        log: Option<&Path>,
        bitrate_bps: u32,
        emulate_bitrate: bool,
    ) -> Result<Self, RoleError> {
        let bus = SocketCanBus::open(iface)?;
        let log = match log {
            Some(path) => {
                let file = File::create(path).map_err(|source| RoleError::Log {
                    path: path.display().to_string(),
                    source,
                })?;
                Some((BufWriter::new(file), path.display().to_string()))
            }
            None => None,
        };
        Ok(Self {
            bus,
            role,
            log,
            meter: BusLoadMeter::new(BusTiming::new(bitrate_bps)),
            emulator: emulate_bitrate.then(|| BusEmulator::new(BusTiming::new(bitrate_bps))),
            limiter: WarnLimiter::default(),
            n_unsupported: 0,
            n_sent: 0,
            n_received: 0,
            load: LoadStats::default(),
            emulated_wait_ns: 0,
        })
    }

    fn log_frame(&mut self, frame: &CanFrame) -> Result<(), RoleError> {
        if let Some((out, path)) = &mut self.log {
            let wall_ns = SystemTime::now()
                .duration_since(UNIX_EPOCH)
                .map_or(0, |d| d.as_nanos() as u64);
            crate::log::write_line(out, wall_ns, self.bus.iface(), frame).map_err(|source| {
                RoleError::Log {
                    path: path.clone(),
                    source,
                }
            })?;
        }
        Ok(())
    }

    /// Sends `frame` (with bitrate emulation: once the emulated bus has carried it); a
    /// full transmit queue is retried for up to 10 ms.
    pub fn send(&mut self, frame: &CanFrame) -> Result<(), RoleError> {
        if let Some(emulator) = &mut self.emulator {
            let now = monotonic_ns();
            let done = emulator.send_done_ns(frame, now);
            self.emulated_wait_ns += done.saturating_sub(now);
            wait_until_ns(done);
        }
        match self.bus.send_retrying(frame) {
            Ok(()) => {}
            Err(SendOrRecvError::Send(e)) => return Err(e.into()),
            Err(SendOrRecvError::Recv(e)) => return Err(RoleError::Recv(e)),
        }
        self.n_sent += 1;
        self.meter.add(frame);
        self.log_frame(frame)
    }

    /// Receives one frame, waiting at most `timeout` (zero: do not wait). Unsupported
    /// frames are counted and skipped.
    pub fn recv(&mut self, timeout: Duration, now_ns: u64) -> Result<Option<CanFrame>, RoleError> {
        loop {
            let got = if timeout.is_zero() {
                self.bus.recv().map_err(|e| match e {
                    SendOrRecvError::Recv(e) => e,
                    SendOrRecvError::Send(e) => RecvError::Other {
                        iface: self.bus.iface().to_owned(),
                        source: std::io::Error::other(e.to_string()),
                    },
                })
            } else {
                self.bus.recv_timeout(timeout)
            };
            match got {
                Ok(Some(frame)) => {
                    if let Some(emulator) = &mut self.emulator {
                        emulator.received(&frame, monotonic_ns());
                    }
                    self.n_received += 1;
                    self.meter.add(&frame);
                    self.log_frame(&frame)?;
                    return Ok(Some(frame));
                }
                Ok(None) => return Ok(None),
                Err(RecvError::Unsupported { kind, raw_id }) => {
                    self.n_unsupported += 1;
                    if let Some(n) = self.limiter.check(DropReason::UnsupportedFormat, now_ns) {
                        eprintln!(
                            "{}: dropped {kind} frame with id {raw_id:#x} ({n} similar suppressed)",
                            self.role
                        );
                    }
                }
                Err(e) => return Err(RoleError::Recv(e)),
            }
        }
    }

    /// Waits up to `timeout` for a frame or for `also` (an iceoryx2 listener's descriptor)
    /// to be readable; reads nothing (then [`recv`](Self::recv) with a zero timeout).
    pub fn wait(&self, also: Option<i32>, timeout: Duration) -> Result<Ready, RoleError> {
        self.bus
            .wait_readable(also, timeout)
            .map_err(RoleError::Recv)
    }

    /// Warns (rate-limited) about a frame a node or the master dropped.
    pub fn warn_dropped(&mut self, err: &FrameError, now_ns: u64) {
        if let Some(n) = self.limiter.check(err.reason(), now_ns) {
            eprintln!("{}: {err} ({n} similar suppressed)", self.role);
        }
    }

    /// Ends a bus cycle of `period_ns` for the load statistics.
    pub fn end_cycle(&mut self, period_ns: u64) {
        let load = self.meter.end_cycle(period_ns).load;
        self.load.record(load);
    }

    /// Flushes the log.
    pub fn finish(&mut self) -> Result<(), RoleError> {
        if let Some((out, path)) = &mut self.log {
            out.flush().map_err(|source| RoleError::Log {
                path: path.clone(),
                source,
            })?;
        }
        Ok(())
    }

    /// A one-line summary for the end of a run: frame counts, per-cycle bus load (mean,
    /// p50, p99, max) and, with emulation, the time frames waited for the bus.
    pub fn summary(&self, bitrate_bps: u32) -> String {
        let emulated = if self.emulator.is_some() {
            format!(
                ", emulated: frames waited {:.1} ms for the bus",
                self.emulated_wait_ns as f64 * 1e-6
            )
        } else {
            String::new()
        };
        format!(
            "{} frames sent, {} received, {} unsupported dropped; bus load per cycle at {} bit/s: mean {:.1} %, p50 {:.1} %, p99 {:.1} %, max {:.1} %{emulated}",
            self.n_sent,
            self.n_received,
            self.n_unsupported,
            bitrate_bps,
            self.load.mean() * 100.0,
            self.load.quantile(0.5) * 100.0,
            self.load.quantile(0.99) * 100.0,
            self.load.max() * 100.0
        )
    }
}

/// Waits until `deadline_ns` on the monotonic clock: sleeps while more than 200 µs are
/// left, then spins (a frame time at 1 Mbit/s is ~50–130 µs, below sleep resolution).
fn wait_until_ns(deadline_ns: u64) {
    loop {
        let now = monotonic_ns();
        if now >= deadline_ns {
            return;
        }
        let left_ns = deadline_ns - now;
        if left_ns > 200_000 {
            std::thread::sleep(Duration::from_nanos(left_ns - 100_000));
        } else {
            std::hint::spin_loop();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_scenario_maps_drives_0_and_1_to_nodes_1_and_2() {
        let scenario = Scenario::default_scenario();
        let plan = BusPlan::new(&scenario, 0).unwrap();
        let raw: Vec<u8> = plan.nodes.iter().map(|n| n.get()).collect();
        assert_eq!(raw, [1, 2]);
        assert_eq!(plan.drives, [0, 1]);
        assert_eq!(plan.drive_mask, 0b11);
        assert_eq!(plan.scaling.counts_per_m, 10_000_000);
        assert_eq!(plan.max_voltage_mv, 300_000);
        assert!(plan.lockstep);
        // Two drives: 979 bits, 0.98 ms at 1 Mbit/s (docs/can.md), more than 10 kHz allows.
        let (bits, ns) = plan.cycle_budget(BusTiming::new(1_000_000));
        assert_eq!(bits, 979);
        // The same sum from the frames themselves.
        let worst = |dlc: usize| {
            let frame = CanFrame::new(0x100, &[0; 8][..dlc]).unwrap();
            u64::from(crate::timing::frame_bits(
                &frame,
                crate::timing::Stuffing::WorstCase,
            ))
        };
        assert_eq!(
            worst(0) + 2 * (worst(6) + worst(8) + worst(8) + worst(4)),
            979
        );
        assert!(ns > plan.period_ns);
        let err = BusPlan::new(&scenario, 3).unwrap_err().to_string();
        assert!(err.contains("--controller-index 3"), "{err}");
    }
}
