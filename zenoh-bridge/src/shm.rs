//! The bridge's one contact with shared memory (`runtime::ipc`): the ports each side holds
//! on an iceoryx2 instance, behind four small types. The Zenoh code sees only wire values
//! (`Sample`, `Command`) and counts. iceoryx2 ports stay in the thread that made them, so
//! each type is made by the thread that uses it.
//!
//! - plant's host: [`PlantSamples`] (the Sample subscribers of the remote controllers) and
//!   [`PlantCommands`] (their Command publishers) on the plant's instance;
//! - controller's host: [`LocalInstance`] (the services, owned by the bridge with the
//!   remote controllers' port limits), [`LocalSamples`] (the Sample publisher) and
//!   [`LocalCommands`] (the Command subscriber) on the local instance.

use std::time::Duration;

use runtime::iceoryx2::node::Node;
use runtime::iceoryx2::prelude::ipc;
use runtime::ipc::{create_node, HilServices, IpcError, Receiver, Role, Sender, ServiceLimits};
use runtime::wait::{receive_next, WaitStrategy};
use runtime::wire::{Command, Sample};

type Service = ipc::Service;

/// Opened services of `instance` with a node of their own.
struct Joined {
    services: HilServices<Service>,
    _node: Node<Service>,
}

impl Joined {
    fn open(instance: &str, node_name: &str, startup: Duration) -> Result<Self, IpcError> {
        let node = create_node::<Service>(instance, node_name)?;
        let services = HilServices::open(&node, instance, startup)?;
        Ok(Self {
            services,
            _node: node,
        })
    }
}

/// On the plant's instance: one Sample subscriber per remote controller (so the plant's
/// port limits and start handshake count them as controllers).
pub struct PlantSamples {
    subscribers: Vec<Receiver<Service, Sample>>,
    _joined: Joined,
}

impl PlantSamples {
    /// Subscribes `n_remote` times on `instance`, waiting up to `startup` for its services.
    pub fn open(instance: &str, n_remote: usize, startup: Duration) -> Result<Self, IpcError> {
        let joined = Joined::open(instance, "zenoh-plant-samples", startup)?;
        let subscribers = (0..n_remote.max(1))
            .map(|_| joined.services.sample_subscriber())
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Self {
            subscribers,
            _joined: joined,
        })
    }

    /// The next Sample, waiting with `wait` until `deadline_ns`. All subscribers receive the
    /// same Samples: the first one's are returned, the others are emptied so that their
    /// buffers never fill.
    pub fn next(&self, wait: WaitStrategy, deadline_ns: u64) -> Result<Option<Sample>, IpcError> {
        let sample = receive_next(&self.subscribers[0], wait, None, deadline_ns)?;
        if sample.is_some() {
            for other in &self.subscribers[1..] {
                while other.try_receive()?.is_some() {}
            }
        }
        Ok(sample)
    }
}

/// On the plant's instance: the Command publisher of each remote controller id.
pub struct PlantCommands {
    publishers: Vec<(u32, Sender<Service, Command>)>,
    joined: Joined,
}

impl PlantCommands {
    /// One publisher per id in `ids` on `instance`.
    pub fn open(instance: &str, ids: &[u32], startup: Duration) -> Result<Self, IpcError> {
        let joined = Joined::open(instance, "zenoh-plant-commands", startup)?;
        let publishers = ids
            .iter()
            .map(|&id| Ok((id, joined.services.command_publisher()?)))
            .collect::<Result<Vec<_>, IpcError>>()?;
        Ok(Self { publishers, joined })
    }

    /// Publishes `command` through controller `id`'s publisher; `false` if this bridge does
    /// not stand for `id`.
    pub fn publish(&mut self, id: u32, command: &Command) -> Result<bool, IpcError> {
        let expected = self.joined.services.command_subscriber_count();
        match self.publishers.iter_mut().find(|(p, _)| *p == id) {
            Some((_, publisher)) => {
                publisher.send(command, expected)?;
                Ok(true)
            }
            None => Ok(false),
        }
    }
}

/// On the controller's host: the local instance's services, owned by the bridge, with
/// exactly the ports of `n_remote` controllers (no recorder, no monitor).
pub struct LocalInstance {
    joined: Joined,
}

impl LocalInstance {
    /// Creates the services of `local`.
    pub fn create(local: &str, n_remote: usize) -> Result<Self, IpcError> {
        let node = create_node::<Service>(local, "zenoh-controller-side")?;
        let services = HilServices::<Service>::join(
            &node,
            local,
            Role::Owner(ServiceLimits::for_run(n_remote, 0, 0)),
        )?;
        Ok(Self {
            joined: Joined {
                services,
                _node: node,
            },
        })
    }

    /// How many controllers have connected: the smaller of Command publishers and Sample
    /// subscribers.
    pub fn n_connected(&self) -> usize {
        let services = &self.joined.services;
        services
            .command_publisher_count()
            .min(services.sample_subscriber_count())
    }
}

/// On the local instance: the Sample publisher standing in for the plant.
pub struct LocalSamples {
    publisher: Sender<Service, Sample>,
    joined: Joined,
}

impl LocalSamples {
    /// Opens the publisher on `local`.
    pub fn open(local: &str, startup: Duration) -> Result<Self, IpcError> {
        let joined = Joined::open(local, "zenoh-controller-samples", startup)?;
        Ok(Self {
            publisher: joined.services.sample_publisher()?,
            joined,
        })
    }

    /// Publishes `sample` to every local controller.
    pub fn publish(&mut self, sample: &Sample) -> Result<(), IpcError> {
        let expected = self.joined.services.sample_subscriber_count();
        self.publisher.send(sample, expected)?;
        Ok(())
    }
}

/// On the local instance: the Command subscriber standing in for the plant.
pub struct LocalCommands {
    subscriber: Receiver<Service, Command>,
    _joined: Joined,
}

impl LocalCommands {
    /// Opens the subscriber on `local`.
    pub fn open(local: &str, startup: Duration) -> Result<Self, IpcError> {
        let joined = Joined::open(local, "zenoh-controller-commands", startup)?;
        Ok(Self {
            subscriber: joined.services.command_subscriber()?,
            _joined: joined,
        })
    }

    /// The next Command, blocking until `deadline_ns` at the latest.
    pub fn next(&self, deadline_ns: u64) -> Result<Option<Command>, IpcError> {
        receive_next(&self.subscriber, WaitStrategy::Block, None, deadline_ns)
    }
}

/// Removes what this process left of `instance` in shared memory.
pub fn leave(instance: &str) {
    runtime::ipc::leave_instance(instance);
}
