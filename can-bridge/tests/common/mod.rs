//! Test rig: one master and its simulated drives on an in-memory bus, cycle by cycle.

#![allow(dead_code)]

use can_bridge::bus::{EndpointId, LoopbackBus};
use can_bridge::drive::{DriveConfig, DriveMeasurement, DriveNode, VoltageCommand};
use can_bridge::frame::{CanFrame, NodeId};
use can_bridge::master::{Master, MasterConfig};

/// Endpoint 0 is the master, endpoint `i + 1` drive `i`.
pub struct Rig {
    pub bus: LoopbackBus,
    pub master: Master,
    pub drives: Vec<DriveNode>,
    pub now_ns: u64,
    pub period_ns: u64,
    /// Frames for which this returns true are lost on the bus (fault injection).
    pub drop_frame: fn(&CanFrame) -> bool,
    /// Every frame that reached the bus, with its send time.
    pub trace: Vec<(u64, CanFrame)>,
    /// Whether the master sends voltage RPDOs each cycle.
    pub send_commands: bool,
    pub keep_trace: bool,
}

pub fn node(raw: u8) -> NodeId {
    NodeId::new(raw).unwrap()
}

fn keep_all(_: &CanFrame) -> bool {
    false
}

impl Rig {
    pub fn new(node_ids: &[u8], bus: LoopbackBus) -> Self {
        let ids: Vec<NodeId> = node_ids.iter().map(|r| node(*r)).collect();
        let master = Master::new(MasterConfig::new(&ids).unwrap());
        let drives = ids
            .iter()
            .map(|id| DriveNode::new(DriveConfig::new(*id), 0))
            .collect();
        Self::with_parts(master, drives, bus)
    }

    pub fn with_parts(master: Master, drives: Vec<DriveNode>, bus: LoopbackBus) -> Self {
        Self {
            bus,
            master,
            drives,
            now_ns: 0,
            period_ns: 1_000_000,
            drop_frame: keep_all,
            trace: Vec::with_capacity(1 << 16),
            send_commands: true,
            keep_trace: true,
        }
    }

    /// Moves frames between endpoints until the bus is quiet at `now_ns` (with timing,
    /// time advances to the end of each transmission, capped at the cycle end).
    fn pump(&mut self, cycle_end_ns: u64) {
        loop {
            let Self {
                bus,
                master,
                drives,
                now_ns,
                drop_frame,
                trace,
                keep_trace,
                ..
            } = self;
            let now = *now_ns;
            let mut delivered = 0usize;
            // Deliver everything due.
            let mut pending: [Option<(EndpointId, CanFrame)>; 64] = [None; 64];
            let mut n_pending = 0;
            bus.deliver(now, |from, frame| {
                if n_pending < pending.len() {
                    pending[n_pending] = Some((from, *frame));
                    n_pending += 1;
                }
            });
            for (from, frame) in pending[..n_pending].iter().flatten() {
                delivered += 1;
                if *from != EndpointId(0) {
                    let _ = master.on_frame(frame, now);
                }
                for (drive_idx, drive) in drives.iter_mut().enumerate() {
                    if *from != EndpointId(drive_idx + 1) {
                        let _ = drive.on_frame(frame, now);
                    }
                }
            }
            let mut send = |from: usize, frame: CanFrame| {
                if *keep_trace {
                    trace.push((now, frame));
                }
                if !drop_frame(&frame) {
                    bus.send(EndpointId(from), frame, now);
                }
            };
            for (drive_idx, drive) in drives.iter_mut().enumerate() {
                drive.poll(now, &mut |frame| send(drive_idx + 1, frame));
            }
            master.flush(&mut |frame| send(0, frame));
            if delivered == 0 && bus.n_in_flight() == 0 {
                return;
            }
            if delivered == 0 {
                // Frames still on the wire: advance to when the next one lands.
                let next = bus.busy_until_ns().min(cycle_end_ns);
                if next <= *now_ns {
                    return;
                }
                *now_ns = next;
            }
        }
    }

    /// One cycle: SYNC, TPDOs, voltage RPDOs.
    pub fn cycle(&mut self, voltages: &[VoltageCommand]) {
        let start = self.now_ns;
        let cycle_end = start + self.period_ns;
        {
            let Self {
                bus,
                master,
                trace,
                drop_frame,
                keep_trace,
                ..
            } = self;
            master.begin_cycle(start, &mut |frame| {
                if *keep_trace {
                    trace.push((start, frame));
                }
                if !drop_frame(&frame) {
                    bus.send(EndpointId(0), frame, start);
                }
            });
        }
        self.pump(cycle_end);
        for (drive_idx, voltage) in voltages.iter().enumerate() {
            self.master.set_voltage(drive_idx, *voltage);
        }
        if self.send_commands {
            let now = self.now_ns;
            let Self {
                bus,
                master,
                trace,
                drop_frame,
                keep_trace,
                ..
            } = self;
            master.send_commands(&mut |frame| {
                if *keep_trace {
                    trace.push((now, frame));
                }
                if !drop_frame(&frame) {
                    bus.send(EndpointId(0), frame, now);
                }
            });
        }
        self.pump(cycle_end);
        self.now_ns = cycle_end;
    }

    /// Runs cycles with zero voltage until every drive is operation enabled or
    /// `max_cycles` pass; returns the number of cycles.
    pub fn boot(&mut self, max_cycles: usize) -> usize {
        let zero = vec![VoltageCommand::default(); self.drives.len()];
        for n in 0..max_cycles {
            if self.master.all_enabled() {
                return n;
            }
            self.cycle(&zero);
        }
        max_cycles
    }

    pub fn set_measurement(&mut self, drive_idx: usize, m: DriveMeasurement) {
        self.drives[drive_idx].set_measurement(m);
    }
}
