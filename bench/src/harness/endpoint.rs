//! One side of a Sample/Command transport ([`Endpoint`]), and the endpoint on our
//! runtime's real path ([`HilEndpoint`]) that the transport, scaling and CAN benchmarks all
//! measure.

use anyhow::{anyhow, bail};
use runtime::clock::monotonic_ns;
use runtime::iceoryx2::prelude::*;
use runtime::iceoryx2::service::ipc;
use runtime::ipc::{create_node, HilServices, Receiver, Sender};
use runtime::wait::{receive_next, WaitStrategy};
use runtime::wire::{Command, Sample};

/// A receive that sees nothing for this long fails the benchmark [ns].
pub(crate) const RECEIVE_TIMEOUT_NS: u64 = 5_000_000_000;

/// One side of a transport, sending `Tx` and receiving `Rx`.
pub(crate) trait Endpoint<Tx, Rx> {
    /// Sends one message.
    fn send(&mut self, value: &Tx) -> anyhow::Result<()>;
    /// Waits for the next message (at most [`RECEIVE_TIMEOUT_NS`]).
    fn receive(&mut self) -> anyhow::Result<Rx>;
    /// Completes the connection with what the peer printed after `ready`.
    fn connect_peer(&mut self, _ready: &str) -> anyhow::Result<()> {
        Ok(())
    }
}

/// The wait strategy a single controller uses unless a scenario says otherwise (the
/// default scenario's one controller on at least two CPUs, as the benchmarks measure).
pub(crate) fn default_controller_wait() -> WaitStrategy {
    runtime::scenario::Scenario::default_scenario().controller_wait(0, 2)
}

/// How long a peer waits for the measuring side's services.
const PEER_STARTUP: std::time::Duration = std::time::Duration::from_secs(10);

/// Our runtime's path: `HilServices`, `Sender::send`, `wait::receive_next`.
pub(crate) struct HilEndpoint<Tx, Rx>
where
    Tx: core::fmt::Debug + ZeroCopySend + Copy + 'static,
    Rx: core::fmt::Debug + ZeroCopySend + Copy + 'static,
{
    // Ports first: fields drop in order, ports before their services and node.
    sender: Sender<ipc::Service, Tx>,
    receiver: Receiver<ipc::Service, Rx>,
    strategy: WaitStrategy,
    /// Subscribers every send must reach (the peers).
    n_receivers: usize,
    _services: HilServices<ipc::Service>,
    _node: Node<ipc::Service>,
}

/// The ports a side of the ping-pong opens on the instance's services.
type Ports<Tx, Rx> = (Sender<ipc::Service, Tx>, Receiver<ipc::Service, Rx>);

impl<Tx, Rx> HilEndpoint<Tx, Rx>
where
    Tx: core::fmt::Debug + ZeroCopySend + Copy + 'static,
    Rx: core::fmt::Debug + ZeroCopySend + Copy + 'static,
{
    fn open(
        instance: &str,
        node_name: &str,
        (strategy, owner): (WaitStrategy, bool),
        ports: impl FnOnce(&HilServices<ipc::Service>) -> anyhow::Result<Ports<Tx, Rx>>,
    ) -> anyhow::Result<Self> {
        let node = create_node::<ipc::Service>(instance, node_name)?;
        // The measuring side stands in for the plant: it owns the services; the peer waits
        // for them.
        let services = if owner {
            HilServices::create(&node, instance)?
        } else {
            HilServices::open(&node, instance, PEER_STARTUP)?
        };
        let (sender, receiver) = ports(&services)?;
        Ok(Self {
            sender,
            receiver,
            strategy,
            n_receivers: 1,
            _services: services,
            _node: node,
        })
    }

    /// Every send must reach `n_receivers` subscribers (fan-out to several peers).
    pub(crate) fn with_receivers(mut self, n_receivers: usize) -> Self {
        self.n_receivers = n_receivers;
        self
    }
}

impl HilEndpoint<Sample, Command> {
    /// The measuring side: publishes Samples, receives Commands.
    pub(crate) fn parent(instance: &str, strategy: WaitStrategy) -> anyhow::Result<Self> {
        Self::open(instance, "bench-ping", (strategy, true), |services| {
            Ok((services.sample_publisher()?, services.command_subscriber()?))
        })
    }
}

impl HilEndpoint<Command, Sample> {
    /// The answering side: receives Samples, publishes Commands.
    pub(crate) fn peer(instance: &str, strategy: WaitStrategy) -> anyhow::Result<Self> {
        Self::open(instance, "bench-pong", (strategy, false), |services| {
            Ok((services.command_publisher()?, services.sample_subscriber()?))
        })
    }
}

impl<Tx, Rx> Endpoint<Tx, Rx> for HilEndpoint<Tx, Rx>
where
    Tx: core::fmt::Debug + ZeroCopySend + Copy + 'static,
    Rx: core::fmt::Debug + ZeroCopySend + Copy + 'static,
{
    fn send(&mut self, value: &Tx) -> anyhow::Result<()> {
        let delivered = self.sender.send(value, self.n_receivers)?;
        if delivered < self.n_receivers {
            bail!(
                "{}: only {delivered} of {} peers got the message",
                self.sender.service(),
                self.n_receivers
            );
        }
        Ok(())
    }

    fn receive(&mut self) -> anyhow::Result<Rx> {
        receive_next(
            &self.receiver,
            self.strategy,
            None,
            monotonic_ns() + RECEIVE_TIMEOUT_NS,
        )?
        .ok_or_else(|| {
            anyhow!(
                "{}: no message within {} s",
                self.receiver.service(),
                RECEIVE_TIMEOUT_NS / 1_000_000_000
            )
        })
    }
}
