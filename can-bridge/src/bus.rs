//! Transports: the [`CanTransport`] trait and an in-memory [`LoopbackBus`].
//!
//! The loopback bus is a shared medium for any number of in-process endpoints (a master
//! and its drives in tests, or lockstep runs): every frame sent reaches every other
//! endpoint, in send order. With a [`BusTiming`] it also emulates the wire: a frame is
//! delivered when the bus has finished transmitting it (frames queue behind each other),
//! and the load of each cycle is measured. Arbitration by identifier is not modelled:
//! frames leave in the order they were sent.

use std::collections::VecDeque;

use crate::frame::CanFrame;
use crate::timing::{BusLoadMeter, BusTiming, CycleLoad};

/// A way to send and receive frames; implemented by [`crate::io::SocketCanBus`] and by
/// [`LoopbackPort`].
pub trait CanTransport {
    /// What can go wrong.
    type Error;
    /// Sends one frame.
    fn send(&mut self, frame: &CanFrame) -> Result<(), Self::Error>;
    /// Receives one frame if one is waiting; `Ok(None)` if none is.
    fn recv(&mut self) -> Result<Option<CanFrame>, Self::Error>;
}

/// Identifies an endpoint on a [`LoopbackBus`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct EndpointId(pub usize);

#[derive(Debug, Clone, Copy)]
struct InFlight {
    from: EndpointId,
    deliver_at_ns: u64,
    frame: CanFrame,
}

/// An in-memory CAN bus.
#[derive(Debug)]
pub struct LoopbackBus {
    in_flight: VecDeque<InFlight>,
    timing: Option<BusTiming>,
    busy_until_ns: u64,
    meter: Option<BusLoadMeter>,
    n_sent: u64,
}

impl LoopbackBus {
    /// A bus that delivers instantly.
    pub fn new() -> Self {
        Self {
            in_flight: VecDeque::with_capacity(256),
            timing: None,
            busy_until_ns: 0,
            meter: None,
            n_sent: 0,
        }
    }

    /// A bus that delivers each frame after its transmission time at `timing`'s bitrate
    /// and measures the load.
    pub fn with_timing(timing: BusTiming) -> Self {
        Self {
            timing: Some(timing),
            meter: Some(BusLoadMeter::new(timing)),
            ..Self::new()
        }
    }

    /// Puts `frame` on the bus at `now_ns`.
    pub fn send(&mut self, from: EndpointId, frame: CanFrame, now_ns: u64) {
        let deliver_at_ns = match self.timing {
            None => now_ns,
            Some(timing) => {
                let start = now_ns.max(self.busy_until_ns);
                self.busy_until_ns = start.saturating_add(timing.frame_time_ns(&frame));
                self.busy_until_ns
            }
        };
        if let Some(meter) = &mut self.meter {
            meter.add(&frame);
        }
        self.n_sent = self.n_sent.saturating_add(1);
        self.in_flight.push_back(InFlight {
            from,
            deliver_at_ns,
            frame,
        });
    }

    /// Delivers every frame whose transmission has ended by `now_ns`, as
    /// `(sender, frame)`; receivers skip their own frames.
    pub fn deliver(&mut self, now_ns: u64, mut sink: impl FnMut(EndpointId, &CanFrame)) {
        while let Some(first) = self.in_flight.front() {
            if first.deliver_at_ns > now_ns {
                break;
            }
            let InFlight { from, frame, .. } = *first;
            self.in_flight.pop_front();
            sink(from, &frame);
        }
    }

    /// Frames sent but not yet delivered.
    pub fn n_in_flight(&self) -> usize {
        self.in_flight.len()
    }

    /// Frames sent so far.
    pub fn n_sent(&self) -> u64 {
        self.n_sent
    }

    /// When the last queued frame will have left the bus \[ns\] (0 without timing).
    pub fn busy_until_ns(&self) -> u64 {
        self.busy_until_ns
    }

    /// Ends a cycle of `period_ns` and returns its load; `None` without timing.
    pub fn end_cycle(&mut self, period_ns: u64) -> Option<CycleLoad> {
        self.meter.as_mut().map(|m| m.end_cycle(period_ns))
    }
}

impl Default for LoopbackBus {
    fn default() -> Self {
        Self::new()
    }
}

/// One endpoint's view of a bus shared by queues: what it sends goes to `outbox`, what
/// others sent arrives in `inbox`. The test harness moves frames between ports; this
/// gives [`CanTransport`] conformance tests an in-memory backend.
#[derive(Debug, Default)]
pub struct LoopbackPort {
    /// Frames received, oldest first.
    pub inbox: VecDeque<CanFrame>,
    /// Frames sent, oldest first.
    pub outbox: VecDeque<CanFrame>,
}

impl CanTransport for LoopbackPort {
    type Error = core::convert::Infallible;

    fn send(&mut self, frame: &CanFrame) -> Result<(), Self::Error> {
        self.outbox.push_back(*frame);
        Ok(())
    }

    fn recv(&mut self) -> Result<Option<CanFrame>, Self::Error> {
        Ok(self.inbox.pop_front())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::timing::Stuffing;

    #[test]
    fn timed_bus_delivers_frames_back_to_back_at_the_bitrate() {
        let mut bus = LoopbackBus::with_timing(BusTiming {
            bitrate_bps: 500_000,
            stuffing: Stuffing::None,
        });
        let frame = CanFrame::new(0x181, &[0; 8]).unwrap(); // 111 bits = 222 µs
        bus.send(EndpointId(0), frame, 0);
        bus.send(EndpointId(1), frame, 0);
        let mut got = Vec::new();
        bus.deliver(221_999, |from, _| got.push(from));
        assert!(got.is_empty());
        bus.deliver(222_000, |from, _| got.push(from));
        assert_eq!(got, [EndpointId(0)]);
        bus.deliver(444_000, |from, _| got.push(from));
        assert_eq!(got, [EndpointId(0), EndpointId(1)]);
        let load = bus.end_cycle(1_000_000).unwrap();
        assert!((load.load - 0.444).abs() < 1e-9);
    }
}
