//! iceoryx2's blackboard (latest value per key in shared memory) as a ping-pong transport:
//! one service per direction, one entry each, one writer each; the reader busy-polls the
//! entry's generation (`is_up_to_date`, one atomic load) and copies the value out only when
//! it changed, then compares the payload's sequence number (a generation change can be
//! spurious).

use anyhow::anyhow;
use runtime::clock::monotonic_ns;
use runtime::iceoryx2::port::reader::{BlackboardValue, EntryHandle, Reader};
use runtime::iceoryx2::port::writer::{EntryHandleMut, Writer};
use runtime::iceoryx2::prelude::*;
use runtime::iceoryx2::service::ipc;
use runtime::iceoryx2::service::port_factory::blackboard::PortFactory;
use runtime::ipc::create_node;
use runtime::wire::{Command, Sample};

use super::endpoint::{poll_until, Endpoint, RECEIVE_TIMEOUT_NS};

/// The key of the one entry of each service.
const KEY: u64 = 0;
/// Service of the parent's messages.
const PARENT_SERVICE: &str = "bench/blackboard/parent";
/// Service of the peer's messages.
const PEER_SERVICE: &str = "bench/blackboard/peer";

/// A message with a sequence number: what tells a new value from a spurious generation change.
pub(crate) trait Sequenced:
    Copy + Default + core::fmt::Debug + ZeroCopySend + 'static
{
    /// Its sequence number.
    fn seq(&self) -> u64;
}

impl Sequenced for Sample {
    fn seq(&self) -> u64 {
        self.seq
    }
}

impl Sequenced for Command {
    fn seq(&self) -> u64 {
        self.sample_seq
    }
}

/// One side of the blackboard ping-pong.
pub(crate) struct BlackboardEndpoint<Tx: Sequenced, Rx: Sequenced> {
    // Entry handles first: they borrow the ports' shared state and drop before them.
    tx_entry: EntryHandleMut<ipc::Service, u64, Tx>,
    rx_entry: EntryHandle<ipc::Service, u64, Rx>,
    /// The last value read, with the generation it was read at.
    latest: BlackboardValue<Rx>,
    last_rx: Option<u64>,
    _writer: Writer<ipc::Service, u64>,
    _reader: Reader<ipc::Service, u64>,
    _tx_service: PortFactory<ipc::Service, u64>,
    _rx_service: PortFactory<ipc::Service, u64>,
    _node: Node<ipc::Service>,
}

fn name(text: &str) -> anyhow::Result<ServiceName> {
    ServiceName::new(text).map_err(|e| anyhow!("invalid service name {text:?}: {e:?}"))
}

fn create<T: Sequenced>(
    node: &Node<ipc::Service>,
    service: &str,
) -> anyhow::Result<PortFactory<ipc::Service, u64>> {
    node.service_builder(&name(service)?)
        .blackboard_creator::<u64>()
        .max_readers(1)
        .max_nodes(2)
        .add::<T>(KEY, T::default())
        .create()
        .map_err(|e| anyhow!("cannot create blackboard {service:?}: {e:?}"))
}

fn open(
    node: &Node<ipc::Service>,
    service: &str,
) -> anyhow::Result<PortFactory<ipc::Service, u64>> {
    let deadline = monotonic_ns() + RECEIVE_TIMEOUT_NS;
    loop {
        match node
            .service_builder(&name(service)?)
            .blackboard_opener::<u64>()
            .open()
        {
            Ok(service) => return Ok(service),
            Err(e) if monotonic_ns() > deadline => {
                return Err(anyhow!("cannot open blackboard {service:?}: {e:?}"))
            }
            Err(_) => std::thread::sleep(std::time::Duration::from_millis(5)),
        }
    }
}

impl<Tx: Sequenced, Rx: Sequenced> BlackboardEndpoint<Tx, Rx> {
    fn with(
        node: Node<ipc::Service>,
        tx_service: PortFactory<ipc::Service, u64>,
        rx_service: PortFactory<ipc::Service, u64>,
    ) -> anyhow::Result<Self> {
        let writer = tx_service
            .writer_builder()
            .create()
            .map_err(|e| anyhow!("cannot create a blackboard writer: {e:?}"))?;
        let reader = rx_service
            .reader_builder()
            .create()
            .map_err(|e| anyhow!("cannot create a blackboard reader: {e:?}"))?;
        let rx_entry = reader
            .entry::<Rx>(&KEY)
            .map_err(|e| anyhow!("cannot read the blackboard entry: {e:?}"))?;
        Ok(Self {
            tx_entry: writer
                .entry::<Tx>(&KEY)
                .map_err(|e| anyhow!("cannot take the blackboard entry: {e:?}"))?,
            latest: rx_entry.get(),
            rx_entry,
            last_rx: None,
            _writer: writer,
            _reader: reader,
            _tx_service: tx_service,
            _rx_service: rx_service,
            _node: node,
        })
    }
}

impl BlackboardEndpoint<Sample, Command> {
    /// The measuring side: creates both blackboards.
    pub(crate) fn parent(instance: &str) -> anyhow::Result<Self> {
        let node = create_node::<ipc::Service>(instance, "bench-ping")?;
        let tx = create::<Sample>(&node, PARENT_SERVICE)?;
        let rx = create::<Command>(&node, PEER_SERVICE)?;
        Self::with(node, tx, rx)
    }
}

impl BlackboardEndpoint<Command, Sample> {
    /// The answering side: opens them.
    pub(crate) fn peer(instance: &str) -> anyhow::Result<Self> {
        let node = create_node::<ipc::Service>(instance, "bench-pong")?;
        let tx = open(&node, PEER_SERVICE)?;
        let rx = open(&node, PARENT_SERVICE)?;
        Self::with(node, tx, rx)
    }
}

impl<Tx: Sequenced, Rx: Sequenced> Endpoint<Tx, Rx> for BlackboardEndpoint<Tx, Rx> {
    fn send(&mut self, value: &Tx) -> anyhow::Result<()> {
        self.tx_entry.update_with_copy(*value);
        Ok(())
    }

    fn receive(&mut self) -> anyhow::Result<Rx> {
        poll_until(
            || "blackboard".to_string(),
            || {
                // One atomic load per poll; the 128 bytes are copied only when it moved.
                if !self.rx_entry.is_up_to_date(&self.latest) {
                    self.latest = self.rx_entry.get();
                    let seq = self.latest.seq();
                    if self.last_rx != Some(seq) {
                        self.last_rx = Some(seq);
                        return Ok(Some(*self.latest));
                    }
                }
                Ok(None)
            },
        )
    }
}
