//! iceoryx2 services of one plant instance, configured so that a recorder, a CAN bridge and
//! several controllers fit without silent drops.
//!
//! Every process opens the services through [`HilServices::open`], so all of them agree on the
//! quality-of-service settings and whichever process comes first creates them. The type is
//! generic over the iceoryx2 service variant: `ipc::Service` between processes,
//! `local::Service` for in-process tests.

use core::time::Duration;

use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::{event, publish_subscribe};

use crate::names::InstanceNames;
use crate::wire::{Command, Sample, Telemetry};

/// Most processes that may attach to one instance (plant, controllers, bridges, recorder, bench).
pub const MAX_NODES: usize = 16;
/// Most subscribers per topic (controllers, CAN bridge, recorder, inspectors).
pub const MAX_SUBSCRIBERS: usize = 8;
/// Most command publishers (controllers and CAN master bridges).
pub const MAX_COMMAND_PUBLISHERS: usize = 8;
/// Deepest buffer a subscriber may ask for: a recorder keeps this many messages of slack
/// (0.8 s at 10 kHz) before the plant sees a failed delivery.
pub const MAX_SUBSCRIBER_BUFFER: usize = 8192;
/// Buffer of a control-path subscriber. It only needs the newest message, but with safe
/// overflow off a full buffer would lose the newest one; 256 messages (25 ms at 10 kHz) let a
/// preempted controller catch up, skip to the newest and count the ones it skipped.
pub const CONTROL_SUBSCRIBER_BUFFER: usize = 256;

/// iceoryx2's own error, kept as the typed source of an [`IpcError`].
pub type Iox2Error = Box<dyn std::error::Error + Send + Sync + 'static>;

/// A failure to set up or use a shared-memory service, naming the service; iceoryx2's error
/// is the source.
#[derive(Debug, thiserror::Error)]
pub enum IpcError {
    /// The iceoryx2 node could not be created.
    #[error("cannot create iceoryx2 node {node:?}")]
    Node {
        /// Node name.
        node: String,
        /// iceoryx2's error.
        source: Iox2Error,
    },
    /// A service could not be opened or created.
    #[error("cannot open or create service {service:?}")]
    Service {
        /// Service name.
        service: String,
        /// iceoryx2's error.
        source: Iox2Error,
    },
    /// A port (publisher, subscriber, notifier, listener) could not be created.
    #[error("cannot create {port} on service {service:?}")]
    Port {
        /// Port kind.
        port: &'static str,
        /// Service name.
        service: String,
        /// iceoryx2's error.
        source: Iox2Error,
    },
    /// Sending, receiving or waiting failed.
    #[error("{op} on service {service:?} failed")]
    Transfer {
        /// What was being done.
        op: &'static str,
        /// Service name.
        service: String,
        /// iceoryx2's error.
        source: Iox2Error,
    },
}

/// An iceoryx2 error that has only a `Debug` form (name and file-name validation), as a
/// source error with a sentence of our own.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
struct Invalid(String);

fn invalid(message: String) -> Iox2Error {
    Box::new(Invalid(message))
}

fn service_name(name: &str) -> Result<ServiceName, IpcError> {
    ServiceName::new(name).map_err(|e| IpcError::Service {
        service: name.to_string(),
        source: invalid(format!("invalid service name: {e:?}")),
    })
}

/// The iceoryx2 file prefix of an instance: every shared-memory and socket file of a run
/// starts with it, so runs are isolated and a test can check that none is left behind.
pub fn instance_prefix(instance: &str) -> String {
    format!("iox2_hil_{instance}_")
}

/// The iceoryx2 configuration every process of `instance` uses.
pub fn instance_config(instance: &str) -> Result<Config, IpcError> {
    let prefix = instance_prefix(instance);
    let mut config = Config::default();
    config.global.prefix = FileName::new(prefix.as_bytes()).map_err(|e| IpcError::Node {
        node: instance.to_string(),
        source: invalid(format!(
            "instance name gives an invalid file prefix {prefix:?}: {e:?}"
        )),
    })?;
    Ok(config)
}

/// Creates an iceoryx2 node for `instance`, named after the process role. Signal handling is
/// left to the process (children exit through their loops on SIGINT/SIGTERM).
pub fn create_node<S: Service>(instance: &str, node_name: &str) -> Result<Node<S>, IpcError> {
    let err = |source: Iox2Error| IpcError::Node {
        node: node_name.to_string(),
        source,
    };
    let config = instance_config(instance)?;
    let name =
        NodeName::new(node_name).map_err(|e| err(invalid(format!("invalid node name: {e:?}"))))?;
    NodeBuilder::new()
        .name(&name)
        .config(&config)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<S>()
        .map_err(|e| err(Box::new(e)))
}

/// Removes what the processes of `instance` left behind: the resources of crashed nodes
/// (shared memory, sockets) and, once no node of the instance is alive, the instance's
/// global management segment. Call after all processes of the run are gone.
pub fn cleanup_instance(instance: &str) -> Result<(), IpcError> {
    let config = instance_config(instance)?;
    let mut n_alive = 0usize;
    let result = Node::<iceoryx2::service::ipc::Service>::list(&config, |state| {
        match state {
            NodeState::Dead(view) => {
                let _ = view.try_remove_stale_resources();
            }
            _ => n_alive += 1,
        }
        CallbackProgression::Continue
    });
    result.map_err(|e| IpcError::Node {
        node: instance.to_string(),
        source: invalid(format!("cannot list nodes for cleanup: {e:?}")),
    })?;
    if n_alive == 0 {
        // SAFETY: the instance prefix makes this iceoryx2 domain private to one run, and no
        // node of it is alive, so no process uses the segment. The function is public but
        // doc-hidden in iceoryx2 0.10 (its `testing` module); there is no other API for it.
        let _ = unsafe {
            iceoryx2::testing::remove_global_mgmt_segment::<iceoryx2::service::ipc::Service>(
                &config,
            )
        };
    }
    Ok(())
}

/// The three deep-buffered receivers of a recorder: samples, commands, telemetry.
pub type RecorderReceivers<S> = (
    Receiver<S, Sample>,
    Receiver<S, Command>,
    Receiver<S, Telemetry>,
);

/// The services of one plant instance.
pub struct HilServices<S: Service> {
    /// Names of the services.
    pub names: InstanceNames,
    sample: publish_subscribe::PortFactory<S, Sample, ()>,
    command: publish_subscribe::PortFactory<S, Command, ()>,
    telemetry: publish_subscribe::PortFactory<S, Telemetry, ()>,
    sample_ready: event::PortFactory<S>,
    command_ready: event::PortFactory<S>,
}

fn pubsub<S: Service, T: core::fmt::Debug + ZeroCopySend>(
    node: &Node<S>,
    name: &str,
    max_publishers: usize,
) -> Result<publish_subscribe::PortFactory<S, T, ()>, IpcError> {
    node.service_builder(&service_name(name)?)
        .publish_subscribe::<T>()
        .max_publishers(max_publishers)
        .max_subscribers(MAX_SUBSCRIBERS)
        .max_nodes(MAX_NODES)
        .subscriber_max_buffer_size(MAX_SUBSCRIBER_BUFFER)
        .subscriber_max_borrowed_samples(2)
        .history_size(0)
        // No silent overwrite of unread messages: a full subscriber makes `send` report one
        // recipient fewer, which the sender counts.
        .enable_safe_overflow(false)
        .open_or_create()
        .map_err(|e| IpcError::Service {
            service: name.to_string(),
            source: Box::new(e),
        })
}

fn events<S: Service>(
    node: &Node<S>,
    name: &str,
    max_notifiers: usize,
) -> Result<event::PortFactory<S>, IpcError> {
    node.service_builder(&service_name(name)?)
        .event()
        .max_notifiers(max_notifiers)
        .max_listeners(MAX_SUBSCRIBERS)
        .max_nodes(MAX_NODES)
        .open_or_create()
        .map_err(|e| IpcError::Service {
            service: name.to_string(),
            source: Box::new(e),
        })
}

impl<S: Service> HilServices<S> {
    /// Opens (or creates) all services of `instance`.
    pub fn open(node: &Node<S>, instance: &str) -> Result<Self, IpcError> {
        let names = InstanceNames::new(instance);
        Ok(Self {
            sample: pubsub(node, &names.sample, 2)?,
            command: pubsub(node, &names.command, MAX_COMMAND_PUBLISHERS)?,
            telemetry: pubsub(node, &names.telemetry, 2)?,
            sample_ready: events(node, &names.sample_ready, 2)?,
            command_ready: events(node, &names.command_ready, MAX_COMMAND_PUBLISHERS)?,
            names,
        })
    }

    /// Publisher of Samples (the plant-server, or a CAN master bridge).
    pub fn sample_publisher(&self) -> Result<Sender<S, Sample>, IpcError> {
        Sender::new(&self.sample, &self.sample_ready, &self.names.sample)
    }

    /// Subscriber of Samples for a control loop (short buffer).
    pub fn sample_subscriber(&self) -> Result<Receiver<S, Sample>, IpcError> {
        Receiver::new(
            &self.sample,
            &self.sample_ready,
            &self.names.sample,
            CONTROL_SUBSCRIBER_BUFFER,
        )
    }

    /// Publisher of Commands (a controller).
    pub fn command_publisher(&self) -> Result<Sender<S, Command>, IpcError> {
        Sender::new(&self.command, &self.command_ready, &self.names.command)
    }

    /// Subscriber of Commands for the plant (short buffer).
    pub fn command_subscriber(&self) -> Result<Receiver<S, Command>, IpcError> {
        Receiver::new(
            &self.command,
            &self.command_ready,
            &self.names.command,
            CONTROL_SUBSCRIBER_BUFFER,
        )
    }

    /// Publisher of Telemetry (the plant-server).
    pub fn telemetry_publisher(&self) -> Result<Sender<S, Telemetry>, IpcError> {
        Sender::new_without_event(&self.telemetry, &self.names.telemetry)
    }

    /// Recorder-side subscribers: deep buffers on all three topics, no event listeners.
    pub fn recorder_subscribers(&self) -> Result<RecorderReceivers<S>, IpcError> {
        Ok((
            Receiver::new_without_event(&self.sample, &self.names.sample, MAX_SUBSCRIBER_BUFFER)?,
            Receiver::new_without_event(&self.command, &self.names.command, MAX_SUBSCRIBER_BUFFER)?,
            Receiver::new_without_event(
                &self.telemetry,
                &self.names.telemetry,
                MAX_SUBSCRIBER_BUFFER,
            )?,
        ))
    }

    /// A telemetry subscriber for a monitor (a progress display): the deepest buffer, no
    /// event listener. Its owner should drain it at least every `MAX_SUBSCRIBER_BUFFER`
    /// cycles, else it misses updates (the plant does not count monitors as undelivered).
    pub fn telemetry_monitor(&self) -> Result<Receiver<S, Telemetry>, IpcError> {
        Receiver::new_without_event(
            &self.telemetry,
            &self.names.telemetry,
            MAX_SUBSCRIBER_BUFFER,
        )
    }

    /// Number of subscribers currently connected to the telemetry topic.
    pub fn telemetry_subscriber_count(&self) -> usize {
        self.telemetry.dynamic_config().number_of_subscribers()
    }

    /// Number of subscribers currently connected to the command topic.
    pub fn command_subscriber_count(&self) -> usize {
        self.command.dynamic_config().number_of_subscribers()
    }

    /// Number of publishers currently connected to the command topic.
    pub fn command_publisher_count(&self) -> usize {
        self.command.dynamic_config().number_of_publishers()
    }

    /// Number of publishers currently connected to the sample topic.
    pub fn sample_publisher_count(&self) -> usize {
        self.sample.dynamic_config().number_of_publishers()
    }

    /// Number of subscribers currently connected to the sample topic.
    pub fn sample_subscriber_count(&self) -> usize {
        self.sample.dynamic_config().number_of_subscribers()
    }
}

/// A publisher plus the notifier that wakes blocked receivers.
pub struct Sender<S: Service, T: core::fmt::Debug + ZeroCopySend + 'static> {
    publisher: Publisher<S, T, ()>,
    notifier: Option<Notifier<S>>,
    service: String,
    /// Deliveries that did not reach every connected subscriber (a full buffer).
    pub n_undelivered: u64,
}

impl<S: Service, T: core::fmt::Debug + ZeroCopySend + Copy + 'static> Sender<S, T> {
    fn new(
        topic: &publish_subscribe::PortFactory<S, T, ()>,
        ready: &event::PortFactory<S>,
        service: &str,
    ) -> Result<Self, IpcError> {
        let mut sender = Self::new_without_event(topic, service)?;
        sender.notifier = Some(
            ready
                .notifier_builder()
                .create()
                .map_err(|e| IpcError::Port {
                    port: "notifier",
                    service: service.to_string(),
                    source: Box::new(e),
                })?,
        );
        Ok(sender)
    }

    fn new_without_event(
        topic: &publish_subscribe::PortFactory<S, T, ()>,
        service: &str,
    ) -> Result<Self, IpcError> {
        let publisher = topic
            .publisher_builder()
            .max_loaned_samples(2)
            .backpressure_strategy(BackpressureStrategy::DiscardData)
            .create()
            .map_err(|e| IpcError::Port {
                port: "publisher",
                service: service.to_string(),
                source: Box::new(e),
            })?;
        Ok(Self {
            publisher,
            notifier: None,
            service: service.to_string(),
            n_undelivered: 0,
        })
    }

    /// Publishes `value` into shared memory and wakes receivers that block.
    /// `expected_receivers` is how many subscribers must get it; fewer is counted in
    /// `n_undelivered` (never silently lost).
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
        if let Some(notifier) = &self.notifier {
            notifier
                .notify()
                .map_err(|e| self.transfer_error("notify", Box::new(e)))?;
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

/// A subscriber plus an optional listener to block on.
pub struct Receiver<S: Service, T: core::fmt::Debug + ZeroCopySend + 'static> {
    subscriber: Subscriber<S, T, ()>,
    listener: Option<Listener<S>>,
    service: String,
}

impl<S: Service, T: core::fmt::Debug + ZeroCopySend + Copy + 'static> Receiver<S, T> {
    fn new(
        topic: &publish_subscribe::PortFactory<S, T, ()>,
        ready: &event::PortFactory<S>,
        service: &str,
        buffer: usize,
    ) -> Result<Self, IpcError> {
        let mut receiver = Self::new_without_event(topic, service, buffer)?;
        receiver.listener =
            Some(
                ready
                    .listener_builder()
                    .create()
                    .map_err(|e| IpcError::Port {
                        port: "listener",
                        service: service.to_string(),
                        source: Box::new(e),
                    })?,
            );
        Ok(receiver)
    }

    fn new_without_event(
        topic: &publish_subscribe::PortFactory<S, T, ()>,
        service: &str,
        buffer: usize,
    ) -> Result<Self, IpcError> {
        let subscriber = topic
            .subscriber_builder()
            .buffer_size(buffer)
            .create()
            .map_err(|e| IpcError::Port {
                port: "subscriber",
                service: service.to_string(),
                source: Box::new(e),
            })?;
        Ok(Self {
            subscriber,
            listener: None,
            service: service.to_string(),
        })
    }

    /// Takes the oldest unread message, if any, without blocking.
    pub fn try_receive(&self) -> Result<Option<T>, IpcError> {
        match self.subscriber.receive() {
            Ok(Some(sample)) => Ok(Some(*sample.payload())),
            Ok(None) => Ok(None),
            Err(e) => Err(IpcError::Transfer {
                op: "receive",
                service: self.service.clone(),
                source: Box::new(e),
            }),
        }
    }

    /// Blocks until a sender notifies or `timeout` passes. Returns immediately if
    /// notifications are pending. Without a listener this sleeps for `timeout`.
    pub fn block(&self, timeout: Duration) -> Result<(), IpcError> {
        match &self.listener {
            Some(listener) => listener
                .timed_wait(|_| {}, timeout)
                .map(|_| ())
                .map_err(|e| IpcError::Transfer {
                    op: "wait",
                    service: self.service.clone(),
                    source: Box::new(e),
                }),
            None => {
                std::thread::sleep(timeout);
                Ok(())
            }
        }
    }

    /// Consumes pending notifications without blocking, so that a later `block` waits for a
    /// new one instead of returning at once for a message already received.
    pub fn drain_notifications(&self) -> Result<(), IpcError> {
        if let Some(listener) = &self.listener {
            listener.try_wait(|_| {}).map_err(|e| IpcError::Transfer {
                op: "wait",
                service: self.service.clone(),
                source: Box::new(e),
            })?;
        }
        Ok(())
    }

    /// Whether this receiver can block on events.
    pub fn has_listener(&self) -> bool {
        self.listener.is_some()
    }

    /// Service name.
    pub fn service(&self) -> &str {
        &self.service
    }
}
