//! One side of a Sample/Command transport ([`Endpoint`]), and the endpoints on our
//! runtime's real path ([`HilParent`], [`HilPeer`]) that the transport, scaling and CAN
//! benchmarks all measure.

use anyhow::{anyhow, bail};
use runtime::clock::monotonic_ns;
use runtime::iceoryx2::prelude::*;
use runtime::iceoryx2::service::ipc;
use runtime::ipc::{
    create_node, BoardReader, CommandBoards, CommandPoster, HilServices, Inbox, IpcError,
    SamplePoster,
};
use runtime::wait::{receive_next, WaitStrategy};
use runtime::wire::{Command, PostedSample, Sample};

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

/// Busy-polls `try_receive` until it yields a value, with a pause between polls; after
/// [`RECEIVE_TIMEOUT_NS`] without one, an error naming `what` (built only then: nothing is
/// allocated while measuring). The clock is read once every 1024 polls, so a poll is the
/// transport's own check and nothing else.
pub(crate) fn poll_until<T>(
    what: impl Fn() -> String,
    mut try_receive: impl FnMut() -> anyhow::Result<Option<T>>,
) -> anyhow::Result<T> {
    let mut give_up_ns = None;
    let mut n_polls = 0u32;
    loop {
        if let Some(value) = try_receive()? {
            return Ok(value);
        }
        n_polls = n_polls.wrapping_add(1);
        if n_polls & 1023 != 0 {
            std::hint::spin_loop();
            continue;
        }
        // The timeout counts from the first check: a receive answered within 1024 polls
        // never reads the clock.
        let now = monotonic_ns();
        if now > *give_up_ns.get_or_insert(now + RECEIVE_TIMEOUT_NS) {
            bail!(
                "{}: no message within {} s",
                what(),
                RECEIVE_TIMEOUT_NS / 1_000_000_000
            );
        }
        std::hint::spin_loop();
    }
}

/// The wait strategy a single controller uses unless a scenario says otherwise (the
/// default scenario's one controller on at least two CPUs, as the benchmarks measure).
pub(crate) fn default_controller_wait() -> WaitStrategy {
    runtime::scenario::Scenario::default_scenario().controller_wait(0, 2)
}

/// How long a peer waits for the measuring side's services.
const PEER_STARTUP: std::time::Duration = std::time::Duration::from_secs(10);

/// The next value of `inbox` with `strategy`, or an error naming `what` after
/// [`RECEIVE_TIMEOUT_NS`] (counted from a coarse clock, so at most a scheduler tick less).
fn receive_within<I: Inbox>(
    inbox: &mut I,
    strategy: WaitStrategy,
    what: &str,
) -> anyhow::Result<I::Item> {
    // The coarse clock: reading the fine one before every receive was a cost the seqlock row
    // (whose `poll_until` reads no clock before 1024 polls) did not pay.
    let give_up_ns = runtime::clock::coarse_monotonic_ns() + RECEIVE_TIMEOUT_NS;
    receive_next(inbox, strategy, None, give_up_ns)?.ok_or_else(|| {
        anyhow!(
            "{what}: nothing received within {} s",
            RECEIVE_TIMEOUT_NS / 1_000_000_000
        )
    })
}

/// Our runtime's path on the measuring side, standing in for the plant: the sample board
/// (`SamplePoster::post`), every command board (`CommandBoards`), `wait::receive_next`.
pub(crate) struct HilParent {
    // Ports first: fields drop in order, ports before their services and node.
    poster: SamplePoster<ipc::Service>,
    reader: CommandBoards<ipc::Service>,
    strategy: WaitStrategy,
    services: HilServices<ipc::Service>,
    _node: Node<ipc::Service>,
}

impl HilParent {
    /// Owns the services of `instance` with a command board for each of `n_peers`
    /// answering processes (controller ids 1 to `n_peers`).
    pub(crate) fn open(
        instance: &str,
        strategy: WaitStrategy,
        n_peers: usize,
    ) -> anyhow::Result<Self> {
        let node = create_node::<ipc::Service>(instance, "bench-ping")?;
        let ids: Vec<u32> = (1..=n_peers as u32).collect();
        let services = HilServices::create(&node, instance, &ids)?;
        Ok(Self {
            poster: services.sample_poster()?,
            reader: services.command_reader(&node)?,
            strategy,
            services,
            _node: node,
        })
    }

    /// Command-board writers connected now (the answering processes, or a bridge standing
    /// in for them).
    pub(crate) fn command_writer_count(&self) -> usize {
        self.services.command_writer_count()
    }
}

impl Endpoint<Sample, Command> for HilParent {
    fn send(&mut self, value: &Sample) -> anyhow::Result<()> {
        // No recorder: nothing is streamed.
        self.poster.post(value, 0)?;
        Ok(())
    }

    fn receive(&mut self) -> anyhow::Result<Command> {
        let command = receive_within(&mut self.reader, self.strategy, "command boards")?;
        let overwritten = self.reader.n_overwritten();
        if overwritten > 0 {
            bail!("command boards: {overwritten} commands were overwritten before they were read");
        }
        Ok(command)
    }
}

/// Our runtime's path on the answering side, a controller: the sample board
/// (`BoardReader`), its own command board (`CommandPoster::post`), `wait::receive_next`.
pub(crate) struct HilPeer {
    // Ports first: fields drop in order, ports before their services and node.
    poster: CommandPoster<ipc::Service>,
    reader: BoardReader<ipc::Service, PostedSample>,
    strategy: WaitStrategy,
    _services: HilServices<ipc::Service>,
    _node: Node<ipc::Service>,
}

impl HilPeer {
    /// Opens the services of `instance` and takes the first command board whose writer
    /// slot is free (the measuring side made one per peer; peers start one after another).
    pub(crate) fn open(instance: &str, strategy: WaitStrategy) -> anyhow::Result<Self> {
        let node = create_node::<ipc::Service>(instance, "bench-pong")?;
        let services = HilServices::open(&node, instance, PEER_STARTUP)?;
        let mut id = 1;
        let poster = loop {
            match services.command_poster(&node, id) {
                Ok(poster) => break poster,
                Err(IpcError::PortsExhausted { .. }) => id += 1,
                Err(e) => return Err(e.into()),
            }
        };
        Ok(Self {
            poster,
            reader: services.sample_reader()?,
            strategy,
            _services: services,
            _node: node,
        })
    }
}

impl Endpoint<Command, Sample> for HilPeer {
    fn send(&mut self, value: &Command) -> anyhow::Result<()> {
        let id = self.poster.controller_id();
        self.poster.post(&Command {
            controller_id: id,
            ..*value
        })?;
        Ok(())
    }

    fn receive(&mut self) -> anyhow::Result<Sample> {
        let sample = receive_within(&mut self.reader, self.strategy, "sample board")?;
        if self.reader.n_skipped > 0 {
            bail!(
                "{}: {} samples were replaced before they were read",
                self.reader.service(),
                self.reader.n_skipped
            );
        }
        Ok(sample)
    }
}
