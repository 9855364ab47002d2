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

    /// The master, the drives, and how a frame endpoint `from` sends at `now_ns` reaches
    /// the bus: traced if `keep_trace`, then lost if `drop_frame` says so.
    fn nodes_and_sender(
        &mut self,
        now_ns: u64,
    ) -> (
        &mut Master,
        &mut [DriveNode],
        impl FnMut(usize, CanFrame) + '_,
    ) {
        let Self {
            bus,
            master,
            drives,
            drop_frame,
            trace,
            keep_trace,
            ..
        } = self;
        let (keep_trace, drop_frame) = (*keep_trace, *drop_frame);
        let send = move |from: usize, frame: CanFrame| {
            if keep_trace {
                trace.push((now_ns, frame));
            }
            if !drop_frame(&frame) {
                bus.send(EndpointId(from), frame, now_ns);
            }
        };
        (master, drives, send)
    }

    /// Moves frames between endpoints until the bus is quiet at `now_ns` (with timing,
    /// time advances to the end of each transmission, capped at the cycle end).
    fn pump(&mut self, cycle_end_ns: u64) {
        loop {
            let now = self.now_ns;
            // Deliver everything due.
            let mut pending: [Option<(EndpointId, CanFrame)>; 64] = [None; 64];
            let mut n_pending = 0;
            self.bus.deliver(now, |from, frame| {
                if n_pending < pending.len() {
                    pending[n_pending] = Some((from, *frame));
                    n_pending += 1;
                }
            });
            {
                let (master, drives, mut send) = self.nodes_and_sender(now);
                for (from, frame) in pending[..n_pending].iter().flatten() {
                    if *from != EndpointId(0) {
                        let _ = master.on_frame(frame, now);
                    }
                    for (drive_idx, drive) in drives.iter_mut().enumerate() {
                        if *from != EndpointId(drive_idx + 1) {
                            let _ = drive.on_frame(frame, now);
                        }
                    }
                }
                for (drive_idx, drive) in drives.iter_mut().enumerate() {
                    drive.poll(now, &mut |frame| send(drive_idx + 1, frame));
                }
                master.flush(&mut |frame| send(0, frame));
            }
            let delivered = n_pending;
            if delivered == 0 && self.bus.n_in_flight() == 0 {
                return;
            }
            if delivered == 0 {
                // Frames still on the wire: advance to when the next one lands.
                let next = self.bus.busy_until_ns().min(cycle_end_ns);
                if next <= self.now_ns {
                    return;
                }
                self.now_ns = next;
            }
        }
    }

    /// One cycle: SYNC, TPDOs, voltage RPDOs.
    pub fn cycle(&mut self, voltages: &[VoltageCommand]) {
        let start = self.now_ns;
        let cycle_end = start + self.period_ns;
        {
            let (master, _, mut send) = self.nodes_and_sender(start);
            master.begin_cycle(start, &mut |frame| send(0, frame));
        }
        self.pump(cycle_end);
        for (drive_idx, voltage) in voltages.iter().enumerate() {
            self.master.set_voltage(drive_idx, *voltage);
        }
        if self.send_commands {
            let (master, _, mut send) = self.nodes_and_sender(self.now_ns);
            master.send_commands(&mut |frame| send(0, frame));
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
