//! iceoryx2 services of one plant instance, configured so that a recorder, a CAN bridge and
//! several controllers fit without silent drops.
//!
//! Every process opens the services through [`HilServices::open`], so all of them agree on the
//! quality-of-service settings and whichever process comes first creates them. The type is
//! generic over the iceoryx2 service variant: `ipc::Service` between processes,
//! `local::Service` for in-process tests.

use core::time::Duration;

use iceoryx2::node::NodeView;
use iceoryx2::port::listener::{Listener, ListenerWaitError};
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::publisher::PublisherCreateError;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::subscriber::SubscriberCreateError;
use iceoryx2::prelude::*;
use iceoryx2::service::builder::event::{EventCreateError, EventOpenError};
use iceoryx2::service::builder::publish_subscribe::{
    PublishSubscribeCreateError, PublishSubscribeOpenError,
};
use iceoryx2::service::header::payload_header::PayloadHeader;
use iceoryx2::service::port_factory::{event, publish_subscribe};

use crate::names::InstanceNames;
use crate::wire::{Command, RecorderProgress, Sample, Telemetry};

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
    /// The services of the instance exist already: another process owns the instance.
    #[error("instance {instance:?} is already in use{}", owner_text(owners))]
    InstanceInUse {
        /// Instance.
        instance: String,
        /// The live processes of the instance: node name and pid.
        owners: Vec<(String, u32)>,
    },
    /// Nobody created the instance's services within the wait.
    #[error("no plant-server serves instance {instance:?}: its services did not appear within {waited_s:.1} s")]
    NotServed {
        /// Instance.
        instance: String,
        /// How long we waited [s].
        waited_s: f64,
    },
    /// A port could not be created because every slot the owner planned for is taken: the run
    /// did not plan for this process, or a process it did not start took a slot.
    #[error(
        "cannot create {port} on service {service:?}: all {max} slots the run planned are taken{}",
        owner_text(holders)
    )]
    PortsExhausted {
        /// Port kind.
        port: &'static str,
        /// Service name.
        service: String,
        /// Slots.
        max: usize,
        /// The live processes of the instance: node name and pid.
        holders: Vec<(String, u32)>,
    },
    /// The service's payload type has another layout than this program's (another version
    /// of gantry-hil, or a binding whose structure does not match `runtime::wire`).
    #[error("wire layout mismatch on service {service:?}: its payload type has the same name but another size or alignment than this program's (`hil wire-layout` lists ours)")]
    WireLayout {
        /// Service name.
        service: String,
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

fn owner_text(owners: &[(String, u32)]) -> String {
    if owners.is_empty() {
        String::new()
    } else {
        let list: Vec<String> = owners
            .iter()
            .map(|(name, pid)| format!("{name} (pid {pid})"))
            .collect();
        format!(" by {}", list.join(", "))
    }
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
    let node = NodeBuilder::new()
        .name(&name)
        .config(&config)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<S>()
        .map_err(|e| err(Box::new(e)))?;
    restrict_instance_files(instance);
    Ok(node)
}

/// Takes group and other access away from the shared-memory files of `instance` that this
/// user owns. iceoryx2 0.10 creates its per-domain management segment in /dev/shm with mode
/// 0666 (every other file it creates is 0600 or 0640, its directories 0750); with the
/// instance's own prefix that segment belongs to one run, so no other user needs it.
fn restrict_instance_files(instance: &str) {
    use std::os::unix::fs::{MetadataExt, PermissionsExt};
    let prefix = instance_prefix(instance);
    // SAFETY: getuid has no preconditions and cannot fail.
    let uid = unsafe { libc::getuid() };
    let Ok(entries) = std::fs::read_dir("/dev/shm") else {
        return;
    };
    for entry in entries.flatten() {
        if !entry.file_name().to_string_lossy().starts_with(&prefix) {
            continue;
        }
        let Ok(meta) = entry.path().symlink_metadata() else {
            continue;
        };
        let mode = meta.permissions().mode() & 0o777;
        if meta.is_file() && meta.uid() == uid && mode & 0o077 != 0 {
            let _ = std::fs::set_permissions(
                entry.path(),
                std::fs::Permissions::from_mode(mode & 0o700),
            );
        }
    }
}

/// Called by every process of an instance on its way out: removes what dead processes
/// left and, if it is the last one, the instance's management segment (so that a run whose
/// launcher was killed leaves nothing in shared memory). Waits up to 200 ms for processes
/// that are leaving at the same moment.
pub fn leave_instance(instance: &str) {
    for _ in 0..20 {
        if matches!(cleanup_instance(instance), Ok(0)) {
            return;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// Removes what the processes of `instance` left behind: the resources of crashed nodes
/// (shared memory, sockets) and, once no node of the instance is alive, the instance's
/// global management segment. Call after all processes of the run are gone.
/// Returns how many nodes of the instance are still alive.
pub fn cleanup_instance(instance: &str) -> Result<usize, IpcError> {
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
    Ok(n_alive)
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
    progress: publish_subscribe::PortFactory<S, RecorderProgress, ()>,
    sample_ready: event::PortFactory<S>,
    command_ready: event::PortFactory<S>,
}

/// How many ports of each kind the owner of an instance allows when it creates the services:
/// exactly what the run needs, so that a process the run did not plan for cannot publish
/// Commands (its publisher is refused while the planned ones are connected, and a slot it
/// takes first leaves a planned process without one, which fails the run loudly).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ServiceLimits {
    /// Command publishers: the controllers (or the CAN drive-sims standing in for them).
    pub command_publishers: usize,
    /// Sample subscribers: the controllers (or drive-sims), the recorders and the monitors.
    pub sample_subscribers: usize,
    /// Command subscribers: the plant, the recorders and the monitors.
    pub command_subscribers: usize,
    /// Telemetry subscribers: the recorders and the monitors.
    pub telemetry_subscribers: usize,
    /// Recorders (publishers of recorder progress).
    pub recorders: usize,
}

impl ServiceLimits {
    /// The limits of a plant with `n_controllers` controllers, `n_recorders` recorders and
    /// `n_monitors` monitors. A monitor watches Telemetry (the progress display) or every
    /// topic (the live view), so each has a slot on every topic.
    pub fn for_run(n_controllers: usize, n_recorders: usize, n_monitors: usize) -> Self {
        Self {
            command_publishers: n_controllers.max(1),
            sample_subscribers: (n_controllers + n_recorders + n_monitors).max(1),
            command_subscribers: 1 + n_recorders + n_monitors,
            telemetry_subscribers: (n_recorders + n_monitors).max(1),
            recorders: n_recorders.max(1),
        }
    }
}

/// How a process takes part in an instance's services.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Role {
    /// The owner (the plant-server, or a CAN master standing in for it) creates the services
    /// with these limits; it fails if they exist and a live process holds them.
    Owner(ServiceLimits),
    /// Everyone else opens the services the owner created, waiting for them until
    /// `deadline_ns` (CLOCK_MONOTONIC).
    Participant {
        /// Give up at this time.
        deadline_ns: u64,
    },
}

fn pubsub<S: Service, T: core::fmt::Debug + ZeroCopySend>(
    node: &Node<S>,
    name: &str,
    limits: Option<(usize, usize)>,
) -> Result<publish_subscribe::PortFactory<S, T, ()>, Attempt> {
    let builder = node
        .service_builder(&service_name(name).map_err(Attempt::Failed)?)
        .publish_subscribe::<T>();
    match limits {
        Some((max_publishers, max_subscribers)) => builder
            .max_publishers(max_publishers)
            .max_subscribers(max_subscribers)
            .max_nodes(MAX_NODES)
            .subscriber_max_buffer_size(MAX_SUBSCRIBER_BUFFER)
            .subscriber_max_borrowed_samples(2)
            .history_size(0)
            // No silent overwrite of unread messages: a full subscriber makes `send` report
            // one recipient fewer, which the sender counts.
            .enable_safe_overflow(false)
            .create()
            .map_err(|e| match e {
                PublishSubscribeCreateError::AlreadyExists
                | PublishSubscribeCreateError::IsBeingCreatedByAnotherInstance => Attempt::Exists,
                e => Attempt::failed(name, e),
            }),
        None => builder.open().map_err(|e| match e {
            PublishSubscribeOpenError::DoesNotExist
            | PublishSubscribeOpenError::InsufficientPermissions
            | PublishSubscribeOpenError::ServiceInCorruptedState => Attempt::Missing,
            PublishSubscribeOpenError::IncompatibleTypes => Attempt::Failed(IpcError::WireLayout {
                service: name.to_string(),
            }),
            e => Attempt::failed(name, e),
        }),
    }
}

fn events<S: Service>(
    node: &Node<S>,
    name: &str,
    limits: Option<usize>,
) -> Result<event::PortFactory<S>, Attempt> {
    let builder = node
        .service_builder(&service_name(name).map_err(Attempt::Failed)?)
        .event();
    match limits {
        Some(max_notifiers) => builder
            .max_notifiers(max_notifiers)
            .max_listeners(MAX_SUBSCRIBERS)
            .max_nodes(MAX_NODES)
            .create()
            .map_err(|e| match e {
                EventCreateError::AlreadyExists
                | EventCreateError::IsBeingCreatedByAnotherInstance => Attempt::Exists,
                e => Attempt::failed(name, e),
            }),
        None => builder.open().map_err(|e| match e {
            EventOpenError::DoesNotExist
            | EventOpenError::InsufficientPermissions
            | EventOpenError::ServiceInCorruptedState => Attempt::Missing,
            e => Attempt::failed(name, e),
        }),
    }
}

/// The outcome of one attempt to create or open a service.
enum Attempt {
    /// The owner's create found the service already there.
    Exists,
    /// A participant's open found no service (yet).
    Missing,
    /// Anything else: final.
    Failed(IpcError),
}

impl Attempt {
    fn failed(service: &str, e: impl std::error::Error + Send + Sync + 'static) -> Self {
        Self::Failed(IpcError::Service {
            service: service.to_string(),
            source: Box::new(e),
        })
    }
}

/// The live processes of `instance`: node name and pid (for messages naming who holds it).
pub fn live_nodes(instance: &str) -> Vec<(String, u32)> {
    let Ok(config) = instance_config(instance) else {
        return Vec::new();
    };
    let mut live = Vec::new();
    let _ = Node::<iceoryx2::service::ipc::Service>::list(&config, |state| {
        if let NodeState::Alive(view) = state {
            if let Some(details) = view.details() {
                live.push((
                    details.name().to_string(),
                    details.process_id().value() as u32,
                ));
            }
        }
        CallbackProgression::Continue
    });
    live.sort();
    live
}

/// A process of the instance that died without cleaning up, found by [`reap_dead_nodes`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DeadNode {
    /// Node name (`controller-1`, `recorder`, ...).
    pub name: String,
    /// Its pid.
    pub pid: u32,
}

/// Finds the nodes of `instance` whose process died (iceoryx2's dead-node detection: the
/// node's monitor lock is free) and removes their resources, so their ports stop counting.
pub fn reap_dead_nodes<S: Service>(node: &Node<S>) -> Vec<DeadNode> {
    let mut dead = Vec::new();
    let _ = Node::<S>::list(node.config(), |state| {
        if let NodeState::Dead(view) = state {
            if let Some(details) = view.details() {
                dead.push(DeadNode {
                    name: details.name().to_string(),
                    pid: details.process_id().value() as u32,
                });
            }
            let _ = view.try_remove_stale_resources();
        }
        CallbackProgression::Continue
    });
    dead
}

impl<S: Service> HilServices<S> {
    /// Creates (owner) or opens (participant) all services of `instance`. An owner that finds
    /// them existing removes what dead processes left and tries again once; if a live process
    /// still holds them the instance is in use. A participant retries every 10 ms until the
    /// owner has created them or the deadline passes.
    pub fn join(node: &Node<S>, instance: &str, role: Role) -> Result<Self, IpcError> {
        let started_ns = crate::clock::monotonic_ns();
        let mut cleaned = false;
        loop {
            match Self::attempt(node, instance, role) {
                Ok(services) => return Ok(services),
                Err(Attempt::Failed(e)) => return Err(e),
                Err(Attempt::Exists) if !cleaned => {
                    node.try_cleanup_dead_nodes();
                    cleaned = true;
                }
                Err(Attempt::Exists) => {
                    return Err(IpcError::InstanceInUse {
                        instance: instance.to_string(),
                        owners: live_nodes(instance),
                    })
                }
                Err(Attempt::Missing) => {
                    let Role::Participant { deadline_ns } = role else {
                        unreachable!("an owner creates, it never finds a service missing");
                    };
                    let now = crate::clock::monotonic_ns();
                    if now >= deadline_ns {
                        return Err(IpcError::NotServed {
                            instance: instance.to_string(),
                            waited_s: (now - started_ns) as f64 * 1e-9,
                        });
                    }
                    std::thread::sleep(Duration::from_millis(10));
                }
            }
        }
    }

    fn attempt(node: &Node<S>, instance: &str, role: Role) -> Result<Self, Attempt> {
        let names = InstanceNames::new(instance);
        let limits = match role {
            Role::Owner(limits) => Some(limits),
            Role::Participant { .. } => None,
        };
        let max = |publishers: usize, subscribers: usize| limits.map(|_| (publishers, subscribers));
        let l = limits.unwrap_or(ServiceLimits::for_run(1, 0, 0));
        Ok(Self {
            sample: pubsub(node, &names.sample, max(1, l.sample_subscribers))?,
            command: pubsub(
                node,
                &names.command,
                max(l.command_publishers, l.command_subscribers),
            )?,
            telemetry: pubsub(node, &names.telemetry, max(1, l.telemetry_subscribers))?,
            progress: pubsub(node, &names.recorder_progress, max(l.recorders, 1))?,
            sample_ready: events(node, &names.sample_ready, limits.map(|_| 1))?,
            command_ready: events(
                node,
                &names.command_ready,
                limits.map(|l| l.command_publishers),
            )?,
            names,
        })
    }

    /// The owner's services with generous limits, for tools and tests that make an
    /// instance of their own.
    pub fn create(node: &Node<S>, instance: &str) -> Result<Self, IpcError> {
        Self::join(
            node,
            instance,
            Role::Owner(ServiceLimits::for_run(MAX_COMMAND_PUBLISHERS, 2, 2)),
        )
    }

    /// A participant's services, waiting up to `timeout` for the owner to create them.
    pub fn open(node: &Node<S>, instance: &str, timeout: Duration) -> Result<Self, IpcError> {
        let deadline_ns = crate::clock::monotonic_ns()
            .saturating_add(u64::try_from(timeout.as_nanos()).unwrap_or(u64::MAX));
        Self::join(node, instance, Role::Participant { deadline_ns })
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

    /// A sample subscriber for a monitor (the live view): like [`HilServices::telemetry_monitor`],
    /// the deepest buffer and no event listener; the plant does not count it as a consumer
    /// a Sample must reach.
    pub fn sample_monitor(&self) -> Result<Receiver<S, Sample>, IpcError> {
        Receiver::new_without_event(&self.sample, &self.names.sample, MAX_SUBSCRIBER_BUFFER)
    }

    /// A command subscriber for a monitor (the live view): the deepest buffer, no event
    /// listener.
    pub fn command_monitor(&self) -> Result<Receiver<S, Command>, IpcError> {
        Receiver::new_without_event(&self.command, &self.names.command, MAX_SUBSCRIBER_BUFFER)
    }

    /// Publisher of a recorder's progress (the recorder).
    pub fn progress_publisher(&self) -> Result<Sender<S, RecorderProgress>, IpcError> {
        Sender::new_without_event(&self.progress, &self.names.recorder_progress)
    }

    /// Subscriber of the recorders' progress (the lockstep plant, which waits for it).
    pub fn progress_subscriber(&self) -> Result<Receiver<S, RecorderProgress>, IpcError> {
        Receiver::new_without_event(
            &self.progress,
            &self.names.recorder_progress,
            CONTROL_SUBSCRIBER_BUFFER,
        )
    }

    /// Number of publishers currently connected to the command topic.
    pub fn recorder_count(&self) -> usize {
        self.progress.dynamic_config().number_of_publishers()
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

    /// The command publishers connected now: the start handshake of the plant.
    pub fn command_publishers(&self) -> Vec<PublisherInfo> {
        let mut publishers = Vec::new();
        self.command.dynamic_config().list_publishers(|details| {
            publishers.push(PublisherInfo {
                publisher_id: details.publisher_id.value(),
                pid: details.node_id.pid::<S>().ok().map(|p| p.value() as u32),
            });
            CallbackProgression::Continue
        });
        publishers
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
        self.after_send(delivered, expected_receivers)
    }

    /// Publishes a message written in place: `fill` gets the loaned shared-memory slot
    /// (initialized to `T::default()`) and writes it; nothing is copied afterwards.
    pub fn send_in_place(
        &mut self,
        expected_receivers: usize,
        fill: impl FnOnce(&mut T),
    ) -> Result<usize, IpcError>
    where
        T: Default,
    {
        let mut sample = self
            .publisher
            .loan()
            .map_err(|e| self.transfer_error("loan", Box::new(e)))?;
        fill(sample.payload_mut());
        let delivered = sample
            .send()
            .map_err(|e| self.transfer_error("send", Box::new(e)))?;
        self.after_send(delivered, expected_receivers)
    }

    fn after_send(
        &mut self,
        delivered: usize,
        expected_receivers: usize,
    ) -> Result<usize, IpcError> {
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

/// Where a received message came from: iceoryx2's ids of the publishing port and node, and
/// the pid of the node's process.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Origin {
    /// The publisher port (`UniquePublisherId`).
    pub publisher_id: u128,
    /// The publishing node (`UniqueNodeId`).
    pub node_id: u128,
    /// Process id of the publishing node, if iceoryx2 can tell.
    pub pid: Option<u32>,
}

/// A publisher connected to a service.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PublisherInfo {
    /// Its port id (`UniquePublisherId`), as in the [`Origin`] of its messages.
    pub publisher_id: u128,
    /// Process id of its node, if iceoryx2 can tell.
    pub pid: Option<u32>,
}

/// The instance part of a service name `hil/<instance>/<topic>`.
fn instance_of(service: &str) -> &str {
    service.split('/').nth(1).unwrap_or(service)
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
            listener: None,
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
                let header = sample.header();
                let node = header.node_id();
                let origin = Origin {
                    publisher_id: header.publisher_id().value(),
                    node_id: node.value(),
                    pid: node.pid::<S>().ok().map(|pid| pid.value() as u32),
                };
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

    /// Blocks until a sender notifies or `timeout` passes. Returns immediately if
    /// notifications are pending. Without a listener this sleeps for `timeout`.
    pub fn block(&self, timeout: Duration) -> Result<(), IpcError> {
        match &self.listener {
            // A signal (SIGCONT after a stop, a profiler's timer) interrupts the wait; that is
            // a spurious wake-up, not an error: the caller checks for a message and waits again.
            Some(listener) => match listener.timed_wait(|_| {}, timeout) {
                Ok(_) | Err(ListenerWaitError::InterruptSignal) => Ok(()),
                Err(e) => Err(IpcError::Transfer {
                    op: "wait",
                    service: self.service.clone(),
                    source: Box::new(e),
                }),
            },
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
            match listener.try_wait(|_| {}) {
                Ok(_) | Err(ListenerWaitError::InterruptSignal) => {}
                Err(e) => {
                    return Err(IpcError::Transfer {
                        op: "wait",
                        service: self.service.clone(),
                        source: Box::new(e),
                    })
                }
            }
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
