//! Plain iceoryx2 ports without our runtime on top, busy polling: one publisher and one
//! subscriber per side, used by the `iceoryx2-poll` transport row and the zero-copy payload
//! rows of the scaling benchmark.

use std::mem::MaybeUninit;

use anyhow::{anyhow, bail};
use runtime::iceoryx2::port::publisher::Publisher;
use runtime::iceoryx2::port::subscriber::Subscriber;
use runtime::iceoryx2::prelude::*;
use runtime::iceoryx2::sample_mut::SampleMut;
use runtime::iceoryx2::sample_mut_uninit::SampleMutUninit;
use runtime::iceoryx2::service::ipc;
use runtime::iceoryx2::service::port_factory::publish_subscribe::PortFactory;
use runtime::ipc::create_node;

use super::endpoint::poll_until;

/// How the services and ports are configured.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum RawQos {
    /// iceoryx2's defaults.
    Defaults,
    /// One publisher, one subscriber and at most one message in flight per direction, so
    /// buffers of 2 never overflow; safe overflow is off, so a message that could not be
    /// delivered shows as a failed send, never as a silent overwrite.
    OneInFlight,
}

/// A publisher of `Tx` on one service and a subscriber of `Rx` on another.
pub(crate) struct RawPorts<Tx, Rx>
where
    Tx: core::fmt::Debug + ZeroCopySend + 'static,
    Rx: core::fmt::Debug + ZeroCopySend + 'static,
{
    // Ports first: fields drop in order, ports before their services and node.
    publisher: Publisher<ipc::Service, Tx, ()>,
    subscriber: Subscriber<ipc::Service, Rx, ()>,
    _tx_service: PortFactory<ipc::Service, Tx, ()>,
    _rx_service: PortFactory<ipc::Service, Rx, ()>,
    _node: Node<ipc::Service>,
}

fn open_service<T>(
    node: &Node<ipc::Service>,
    name: &str,
    qos: RawQos,
) -> anyhow::Result<PortFactory<ipc::Service, T, ()>>
where
    T: core::fmt::Debug + ZeroCopySend + 'static,
{
    let service_name =
        ServiceName::new(name).map_err(|e| anyhow!("invalid service name {name:?}: {e:?}"))?;
    let builder = node.service_builder(&service_name).publish_subscribe::<T>();
    let builder = match qos {
        RawQos::Defaults => builder,
        RawQos::OneInFlight => builder
            .max_publishers(1)
            .max_subscribers(1)
            .max_nodes(2)
            .subscriber_max_buffer_size(2)
            .subscriber_max_borrowed_samples(1)
            .history_size(0)
            .enable_safe_overflow(false),
    };
    builder.open_or_create().map_err(|e| {
        anyhow!(
            "cannot open service {name:?} ({} bytes): {e:?}",
            size_of::<T>()
        )
    })
}

impl<Tx, Rx> RawPorts<Tx, Rx>
where
    Tx: core::fmt::Debug + ZeroCopySend + 'static,
    Rx: core::fmt::Debug + ZeroCopySend + 'static,
{
    /// Opens (or creates) both services of `instance` and this side's ports.
    pub(crate) fn open(
        instance: &str,
        node_name: &str,
        tx_service: &str,
        rx_service: &str,
        qos: RawQos,
    ) -> anyhow::Result<Self> {
        let node = create_node::<ipc::Service>(instance, node_name)?;
        let tx = open_service::<Tx>(&node, tx_service, qos)?;
        let rx = open_service::<Rx>(&node, rx_service, qos)?;
        let publisher = tx.publisher_builder();
        let publisher = match qos {
            RawQos::Defaults => publisher,
            RawQos::OneInFlight => publisher
                .max_loaned_samples(1)
                .backpressure_strategy(BackpressureStrategy::DiscardData),
        };
        let subscriber = rx.subscriber_builder();
        let subscriber = match qos {
            RawQos::Defaults => subscriber,
            RawQos::OneInFlight => subscriber.buffer_size(2),
        };
        Ok(Self {
            publisher: publisher
                .create()
                .map_err(|e| anyhow!("cannot create a publisher on {tx_service:?}: {e:?}"))?,
            subscriber: subscriber
                .create()
                .map_err(|e| anyhow!("cannot create a subscriber on {rx_service:?}: {e:?}"))?,
            _tx_service: tx,
            _rx_service: rx,
            _node: node,
        })
    }

    /// Loans a slot for the next message, to be written in place.
    pub(crate) fn loan(
        &self,
    ) -> anyhow::Result<SampleMutUninit<ipc::Service, MaybeUninit<Tx>, ()>> {
        self.publisher
            .loan_uninit()
            .map_err(|e| anyhow!("iceoryx2 loan failed: {e:?}"))
    }

    /// Sends a written slot; an error naming `what()` if the peer did not get it.
    pub(crate) fn send(
        &self,
        sample: SampleMut<ipc::Service, Tx, ()>,
        what: impl Fn() -> String,
    ) -> anyhow::Result<()> {
        let delivered = sample
            .send()
            .map_err(|e| anyhow!("iceoryx2 send failed: {e:?}"))?;
        if delivered < 1 {
            bail!("{}: the peer did not get the message", what());
        }
        Ok(())
    }

    /// Busy-polls until a message arrives and returns `take(payload)`, read in place; an
    /// error naming `what()` after [`super::endpoint::RECEIVE_TIMEOUT_NS`] (the name is built only then: no
    /// allocation while measuring).
    pub(crate) fn poll<R>(
        &self,
        what: impl Fn() -> String,
        take: impl Fn(&Rx) -> anyhow::Result<R>,
    ) -> anyhow::Result<R> {
        poll_until(&what, || {
            match self
                .subscriber
                .receive()
                .map_err(|e| anyhow!("{} receive failed: {e:?}", what()))?
            {
                Some(sample) => take(sample.payload()).map(Some),
                None => Ok(None),
            }
        })
    }
}
