//! A seqlock inside iceoryx2 shared memory, as a transport: the `iceoryx2-chunk-seqlock` row of
//! `hil bench transport`, which measures what a control path on iceoryx2 could reach
//! beyond its blackboard.
//!
//! Each side publishes exactly one chunk on its own publish-subscribe service: a seqlock
//! slot ([`Slot`], only atomics). The other side receives that chunk once and holds it for
//! the whole run, so iceoryx2 never returns it to the publisher's pool; from then on the
//! publisher writes its messages into the slot through a pointer it kept from the loan, and
//! the subscriber reads them with the seqlock's atomic loads (on a mapping iceoryx2 gives it
//! read-only: atomic loads of lock-free `AtomicU64`s are allowed there). iceoryx2 still does
//! what it does for the other rows: service discovery, the chunk's memory, the nodes that
//! dead-node detection would look at; per message there is no loan, send, queue or
//! generation counter, only the seqlock's stores and loads.
//!
//! # Why this is sound
//!
//! The slot is atomics only (see `crate::seqlock`), so the two processes' accesses are
//! atomic however they interleave. The subscriber never forms a reference to anything but
//! the slot's atomics. The chunk stays valid for the publisher while a subscriber holds it:
//! iceoryx2 reclaims a chunk only when every subscriber has released it, and the endpoint
//! drops the received sample (its own hold) before its ports and node. What this relies on
//! beyond iceoryx2's contract: that a sent chunk stays mapped read-write in its
//! publisher (iceoryx2 hands out `SampleMut` only before the send). That is why this is a
//! benchmark row, not the runtime's control path.

use std::ptr::NonNull;

use anyhow::{anyhow, bail};
use bytemuck::Pod;
use runtime::clock::monotonic_ns;
use runtime::iceoryx2::port::publisher::Publisher;
use runtime::iceoryx2::port::subscriber::Subscriber;
use runtime::iceoryx2::prelude::*;
use runtime::iceoryx2::sample::Sample as Received;
use runtime::iceoryx2::service::ipc;
use runtime::iceoryx2::service::port_factory::publish_subscribe::PortFactory;
use runtime::iceoryx2::service::port_factory::PortFactory as _;
use runtime::ipc::create_node;
use runtime::wire::{Command, Sample};

use crate::harness::endpoint::{poll_until, Endpoint, RECEIVE_TIMEOUT_NS};
use crate::seqlock::{read_message, write_message, Slot, PAYLOAD_WORDS};

/// Service of the parent's slot.
const PARENT_SERVICE: &str = "bench/chunk-seqlock/parent";
/// Service of the peer's slot.
const PEER_SERVICE: &str = "bench/chunk-seqlock/peer";

/// The chunk: one seqlock slot.
#[derive(Debug)]
#[repr(C)]
pub(crate) struct SlotChunk(Slot);

// SAFETY: a `SlotChunk` is atomics only, of fixed size, with no pointer, handle or
// heap memory: its bytes mean the same in every process that maps them.
unsafe impl ZeroCopySend for SlotChunk {}

/// One side of the chunk-seqlock ping-pong, sending `Tx` and receiving `Rx`.
pub(crate) struct ChunkSeqlockEndpoint<Tx, Rx> {
    // The received chunk first: fields drop in order, our hold on the peer's chunk before
    // the subscriber, the ports before their services and node.
    rx: Option<Received<ipc::Service, SlotChunk, ()>>,
    /// Our slot, in our publisher's data segment; `None` until the chunk is sent.
    tx: Option<NonNull<Slot>>,
    tx_seq: u64,
    rx_seq: u64,
    publisher: Publisher<ipc::Service, SlotChunk, ()>,
    subscriber: Subscriber<ipc::Service, SlotChunk, ()>,
    tx_service: PortFactory<ipc::Service, SlotChunk, ()>,
    _rx_service: PortFactory<ipc::Service, SlotChunk, ()>,
    _node: Node<ipc::Service>,
    _types: std::marker::PhantomData<(Tx, Rx)>,
}

fn service(
    node: &Node<ipc::Service>,
    name: &str,
) -> anyhow::Result<PortFactory<ipc::Service, SlotChunk, ()>> {
    let service_name =
        ServiceName::new(name).map_err(|e| anyhow!("invalid service name {name:?}: {e:?}"))?;
    node.service_builder(&service_name)
        .publish_subscribe::<SlotChunk>()
        .max_publishers(1)
        .max_subscribers(1)
        .subscriber_max_buffer_size(1)
        .history_size(0)
        .enable_safe_overflow(false)
        .open_or_create()
        .map_err(|e| anyhow!("cannot open or create {name:?}: {e:?}"))
}

impl<Tx: Pod, Rx: Pod> ChunkSeqlockEndpoint<Tx, Rx> {
    fn open(instance: &str, node_name: &str, tx_name: &str, rx_name: &str) -> anyhow::Result<Self> {
        if size_of::<Tx>() > PAYLOAD_WORDS * 8 || size_of::<Rx>() > PAYLOAD_WORDS * 8 {
            bail!("seqlock slots hold at most {} bytes", PAYLOAD_WORDS * 8);
        }
        let node = create_node::<ipc::Service>(instance, node_name)?;
        let tx_service = service(&node, tx_name)?;
        let rx_service = service(&node, rx_name)?;
        let publisher = tx_service
            .publisher_builder()
            .max_loaned_samples(1)
            .create()
            .map_err(|e| anyhow!("cannot create the publisher of {tx_name:?}: {e:?}"))?;
        let subscriber = rx_service
            .subscriber_builder()
            .create()
            .map_err(|e| anyhow!("cannot create the subscriber of {rx_name:?}: {e:?}"))?;
        Ok(Self {
            rx: None,
            tx: None,
            tx_seq: 0,
            rx_seq: 0,
            publisher,
            subscriber,
            tx_service,
            _rx_service: rx_service,
            _node: node,
            _types: std::marker::PhantomData,
        })
    }

    /// Our slot: on first use, waits for the other side's subscriber and sends it the chunk.
    fn tx_slot(&mut self) -> anyhow::Result<&Slot> {
        if self.tx.is_none() {
            let give_up = monotonic_ns() + RECEIVE_TIMEOUT_NS;
            while self.tx_service.dynamic_config().number_of_subscribers() == 0 {
                if monotonic_ns() > give_up {
                    bail!("chunk seqlock: the other side did not subscribe within 5 s");
                }
                std::thread::sleep(std::time::Duration::from_millis(1));
            }
            let mut chunk = self
                .publisher
                .loan_uninit()
                .map_err(|e| anyhow!("chunk seqlock: cannot loan the chunk: {e:?}"))?;
            let slot = NonNull::from(&chunk.payload_mut().write(SlotChunk(Slot::new())).0);
            // SAFETY: the payload was written just above.
            let chunk = unsafe { chunk.assume_init() };
            let delivered = chunk
                .send()
                .map_err(|e| anyhow!("chunk seqlock: cannot send the chunk: {e:?}"))?;
            if delivered != 1 {
                bail!("chunk seqlock: the chunk reached {delivered} subscribers, not 1");
            }
            self.tx = Some(slot);
        }
        let slot = self.tx.expect("set above");
        // SAFETY: the chunk lies in our publisher's data segment, mapped read-write for as
        // long as the publisher lives (as long as `self`), and the subscriber holding it
        // keeps iceoryx2 from reusing it; the slot is atomics only, so a shared reference
        // to it while the other process loads from it is allowed.
        Ok(unsafe { slot.as_ref() })
    }

    /// The other side's slot: on first use, waits for its chunk and keeps it.
    fn rx_slot(&mut self) -> anyhow::Result<&Slot> {
        if self.rx.is_none() {
            let subscriber = &self.subscriber;
            let chunk = poll_until(
                || "chunk seqlock: the other side's chunk".to_string(),
                || {
                    subscriber
                        .receive()
                        .map_err(|e| anyhow!("chunk seqlock: cannot receive the chunk: {e:?}"))
                },
            )?;
            self.rx = Some(chunk);
        }
        Ok(&self.rx.as_ref().expect("set above").payload().0)
    }
}

impl ChunkSeqlockEndpoint<Sample, Command> {
    /// The measuring side.
    pub(crate) fn parent(instance: &str) -> anyhow::Result<Self> {
        Self::open(instance, "bench-ping", PARENT_SERVICE, PEER_SERVICE)
    }
}

impl ChunkSeqlockEndpoint<Command, Sample> {
    /// The answering side.
    pub(crate) fn peer(instance: &str) -> anyhow::Result<Self> {
        Self::open(instance, "bench-pong", PEER_SERVICE, PARENT_SERVICE)
    }
}

impl<Tx: Pod, Rx: Pod> Endpoint<Tx, Rx> for ChunkSeqlockEndpoint<Tx, Rx> {
    fn send(&mut self, value: &Tx) -> anyhow::Result<()> {
        let seq = self.tx_seq;
        self.tx_seq = write_message(self.tx_slot()?, seq, value);
        Ok(())
    }

    fn receive(&mut self) -> anyhow::Result<Rx> {
        let newer_than = self.rx_seq;
        let slot = self.rx_slot()?;
        let (value, seq) = poll_until(
            || "chunk seqlock".to_string(),
            || Ok(read_message(slot, newer_than)),
        )?;
        self.rx_seq = seq;
        Ok(value)
    }
}
