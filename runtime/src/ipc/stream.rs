//! Streams (iceoryx2 publish-subscribe): every message reaches every subscriber, in order,
//! through a deep buffer. The plant streams Samples, the Commands it received and Telemetry
//! to recorders, recorders stream their progress back; the control path uses boards
//! ([`super::board`]) instead.

use core::time::Duration;

use iceoryx2::port::publisher::{Publisher, PublisherCreateError};
use iceoryx2::port::subscriber::{Subscriber, SubscriberCreateError};
use iceoryx2::prelude::*;
use iceoryx2::service::header::publish_subscribe::Header;
use iceoryx2::service::port_factory::publish_subscribe;

use super::{instance_of, live_nodes, Inbox, Iox2Error, IpcError, Origin};

/// A publisher of a stream.
pub struct Sender<S: Service, T: core::fmt::Debug + ZeroCopySend + 'static> {
    publisher: Publisher<S, T, ()>,
    service: String,
    /// Deliveries that did not reach every connected subscriber (a full buffer).
    pub n_undelivered: u64,
}

impl<S: Service, T: core::fmt::Debug + ZeroCopySend + Copy + 'static> Sender<S, T> {
    pub(super) fn new(
        topic: &publish_subscribe::PortFactory<S, T, ()>,
        service: &str,
    ) -> Result<Self, IpcError> {
        let publisher = topic
            .publisher_builder()
            .max_loaned_samples(2)
            .backpressure_strategy(BackpressureStrategy::DiscardData)
            .create()
            .map_err(|e| match e {
                PublisherCreateError::ExceedsMaxSupportedPublishers => IpcError::PortsExhausted {
                    port: "publisher",
                    service: service.to_string(),
                    max: topic.static_config().max_publishers(),
                    holders: live_nodes(instance_of(service)),
                },
                e => IpcError::Port {
                    port: "publisher",
                    service: service.to_string(),
                    source: Box::new(e),
                },
            })?;
        Ok(Self {
            publisher,
            service: service.to_string(),
            n_undelivered: 0,
        })
    }

    /// Publishes `value` into shared memory. `expected_receivers` is how many subscribers
    /// must get it; fewer is counted in `n_undelivered` (never silently lost).
    pub fn send(&mut self, value: &T, expected_receivers: usize) -> Result<usize, IpcError> {
        let sample = self
            .publisher
            .loan_uninit()
            .map_err(|e| self.transfer_error("loan", Box::new(e)))?;
        let sample = sample.write_payload(*value);
        let delivered = sample
            .send()
            .map_err(|e| self.transfer_error("send", Box::new(e)))?;
        if delivered < expected_receivers {
            self.n_undelivered += 1;
        }
        Ok(delivered)
    }

    /// Service name.
    pub fn service(&self) -> &str {
        &self.service
    }

    fn transfer_error(&self, op: &'static str, source: Iox2Error) -> IpcError {
        IpcError::Transfer {
            op,
            service: self.service.clone(),
            source,
        }
    }
}

/// A subscriber of a stream. It has no event to block on: its owner polls it (a recorder
/// drains it in batches).
pub struct Receiver<S: Service, T: core::fmt::Debug + ZeroCopySend + 'static> {
    subscriber: Subscriber<S, T, ()>,
    service: String,
}

impl<S: Service, T: core::fmt::Debug + ZeroCopySend + Copy + 'static> Receiver<S, T> {
    pub(super) fn new(
        topic: &publish_subscribe::PortFactory<S, T, ()>,
        service: &str,
        buffer: usize,
    ) -> Result<Self, IpcError> {
        let subscriber = topic
            .subscriber_builder()
            .buffer_size(buffer)
            .create()
            .map_err(|e| match e {
                SubscriberCreateError::ExceedsMaxSupportedSubscribers => IpcError::PortsExhausted {
                    port: "subscriber",
                    service: service.to_string(),
                    max: topic.static_config().max_subscribers(),
                    holders: live_nodes(instance_of(service)),
                },
                e => IpcError::Port {
                    port: "subscriber",
                    service: service.to_string(),
                    source: Box::new(e),
                },
            })?;
        Ok(Self {
            subscriber,
            service: service.to_string(),
        })
    }

    /// Takes the oldest unread message, if any, without blocking.
    pub fn try_receive(&self) -> Result<Option<T>, IpcError> {
        Ok(self.try_receive_from()?.map(|(value, _)| value))
    }

    /// [`Receiver::try_receive`], with where the message came from.
    pub fn try_receive_from(&self) -> Result<Option<(T, Origin)>, IpcError> {
        match self.subscriber.receive() {
            Ok(Some(sample)) => {
                let origin = origin_of::<S>(sample.header());
                Ok(Some((*sample.payload(), origin)))
            }
            Ok(None) => Ok(None),
            Err(e) => Err(IpcError::Transfer {
                op: "receive",
                service: self.service.clone(),
                source: Box::new(e),
            }),
        }
    }

    /// Service name.
    pub fn service(&self) -> &str {
        &self.service
    }
}

fn origin_of<S: Service>(header: &Header) -> Origin {
    let node = header.node_id();
    Origin {
        publisher_id: header.publisher_id().value(),
        node_id: node.value(),
        pid: node.pid::<S>().ok().map(|pid| pid.value() as u32),
        board: None,
    }
}

impl<S: Service, T: core::fmt::Debug + ZeroCopySend + Copy + 'static> Inbox for Receiver<S, T> {
    type Item = T;

    fn try_take(&mut self) -> Result<Option<(T, Origin)>, IpcError> {
        self.try_receive_from()
    }

    /// A stream has no event: this sleeps for `timeout`.
    fn block(&self, timeout: Duration) -> Result<(), IpcError> {
        std::thread::sleep(timeout);
        Ok(())
    }

    fn drain_notifications(&self) -> Result<(), IpcError> {
        Ok(())
    }

    fn wake_fd(&self) -> Option<i32> {
        None
    }
}
