//! iceoryx2 services of one plant instance, configured so that a recorder, a CAN bridge and
//! several controllers fit without silent drops.
//!
//! Every process opens the services through [`HilServices::open`], so all of them agree on the
//! quality-of-service settings and whichever process comes first creates them. The type is
//! generic over the iceoryx2 service variant: `ipc::Service` between processes,
//! `local::Service` for in-process tests.

use core::time::Duration;

use iceoryx2::node::NodeView;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::prelude::*;
use iceoryx2::service::builder::blackboard::{BlackboardCreateError, BlackboardOpenError};
use iceoryx2::service::builder::event::{EventCreateError, EventOpenError};
use iceoryx2::service::builder::publish_subscribe::{
    PublishSubscribeCreateError, PublishSubscribeOpenError,
};
use iceoryx2::service::port_factory::{blackboard, event, publish_subscribe};

use crate::names::InstanceNames;
use crate::wire::{
    Command, Posted, PostedCommand, PostedProgress, PostedSample, RecorderProgress, Sample,
    Telemetry,
};
use lane::Lane;

mod board;
mod lane;
mod stream;

pub use board::{BoardReader, BoardWriter, CommandBoards, CommandPoster, Posting, SamplePoster};
pub use lane::{lane_file_name, LANE_MAGIC, LANE_SEQ_OFFSET, LANE_VALUE_OFFSET};

/// An iceoryx2 service kind whose event listeners wait on a file descriptor: what the
/// control path needs to block for a bounded time with a high-resolution timeout
/// (`board::block_on`). Both kinds the runtime uses are: `ipc` (between processes) and
/// `local` (one process, in tests).
pub trait HilService: Service {
    /// The descriptor `listener` waits on: readable while a notification is pending.
    fn listener_fd(listener: &Listener<Self>) -> i32;
}

impl HilService for iceoryx2::service::ipc::Service {
    fn listener_fd(listener: &Listener<Self>) -> i32 {
        // SAFETY: only read as a number, for ppoll; the listener keeps it open for as long
        // as it lives, and the caller holds the listener while it waits.
        unsafe { listener.file_descriptor().native_handle() }
    }
}

impl HilService for iceoryx2::service::local::Service {
    fn listener_fd(listener: &Listener<Self>) -> i32 {
        // SAFETY: as for the ipc service.
        unsafe { listener.file_descriptor().native_handle() }
    }
}
pub use stream::{Receiver, Sender};

/// Most processes that may attach to one instance (plant, controllers, bridges, recorder, bench).
pub const MAX_NODES: usize = 16;
/// Most subscribers per topic (controllers, CAN bridge, recorder, inspectors).
pub const MAX_SUBSCRIBERS: usize = 8;
/// Deepest buffer a subscriber may ask for: a recorder keeps this many messages of slack
/// (0.8 s at 10 kHz) before the plant sees a failed delivery.
pub const MAX_SUBSCRIBER_BUFFER: usize = 8192;
/// Buffer of the lockstep plant's subscriber of recorder progress: it drains it every cycle.
pub const PROGRESS_SUBSCRIBER_BUFFER: usize = 256;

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
    /// A process asked for the command board of a controller id the run did not plan.
    #[error("instance {instance:?} has no command board for controller {controller_id}: the run did not plan that controller id")]
    UnplannedController {
        /// Instance.
        instance: String,
        /// The id asked for.
        controller_id: u32,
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
pub fn create_node<S: HilService>(instance: &str, node_name: &str) -> Result<Node<S>, IpcError> {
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
        lane::remove_lanes(instance);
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

/// The receivers of a monitor that shows the whole run (the live view): samples, commands.
pub type StreamMonitors<S> = (Receiver<S, Sample>, Receiver<S, Command>);

/// The services of one plant instance.
///
/// The control path is on boards (latest value only; an iceoryx2 blackboard for the ports
/// and a lane for the value): the sample board, which the plant writes and the controllers
/// read, and one command board per controller id, which that controller writes and the
/// plant reads; an event per direction wakes a blocked reader. Everything that must reach
/// a recorder is on streams (publish-subscribe with deep buffers): the Samples, the
/// Commands the plant received, Telemetry, and the recorders' progress.
pub struct HilServices<S: HilService> {
    /// Names of the services.
    pub names: InstanceNames,
    /// The owner's command boards, by controller id (empty for a participant, which opens
    /// the board of its id when it asks for a command poster).
    command_boards: Vec<(u32, blackboard::PortFactory<S, u64>)>,
    sample_board: blackboard::PortFactory<S, u64>,
    sample: publish_subscribe::PortFactory<S, Sample, ()>,
    command: publish_subscribe::PortFactory<S, Command, ()>,
    telemetry: publish_subscribe::PortFactory<S, Telemetry, ()>,
    progress: publish_subscribe::PortFactory<S, RecorderProgress, ()>,
    sample_ready: event::PortFactory<S>,
    command_ready: event::PortFactory<S>,
    run_progress: blackboard::PortFactory<S, u64>,
    /// The owner's lanes of its boards (a participant has none): removed when it drops.
    _lanes: Vec<Lane>,
}

/// Readers the progress board allows: the launcher's display and a few tools.
pub const RUN_PROGRESS_READERS: usize = 4;

/// How many ports of each kind the owner of an instance allows when it creates the services:
/// exactly what the run needs, so that a process the run did not plan for cannot post
/// Commands (a command board has one writer: the planned controller's; a board of an id the
/// run did not plan does not exist; a slot a foreign process takes first leaves a planned
/// process without one, which fails the run loudly).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ServiceLimits {
    /// The controller ids (or those of the CAN drive-sims standing in for them): one
    /// command board each, and one sample-board reader each.
    pub controller_ids: Vec<u32>,
    /// Recorders: subscribers of every stream, publishers of recorder progress.
    pub recorders: usize,
    /// Monitors (progress display, live view): subscribers of the streams.
    pub monitors: usize,
}

impl ServiceLimits {
    /// The limits of a plant with the controllers `controller_ids`, `n_recorders` recorders
    /// and `n_monitors` monitors.
    pub fn for_run(controller_ids: Vec<u32>, n_recorders: usize, n_monitors: usize) -> Self {
        Self {
            controller_ids,
            recorders: n_recorders,
            monitors: n_monitors,
        }
    }

    fn stream_subscribers(&self) -> usize {
        (self.recorders + self.monitors).max(1)
    }
}

/// How a process takes part in an instance's services.
#[derive(Debug, Clone, PartialEq)]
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

fn pubsub<S: HilService, T: core::fmt::Debug + ZeroCopySend>(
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

fn events<S: HilService>(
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

/// The key of the one entry of a board.
const BOARD_KEY: u64 = 0;

/// Creates (with `max_readers`) or opens a board: a blackboard with one entry, of type `P`.
fn board_service<S: HilService, P: Posted>(
    node: &Node<S>,
    name: &str,
    max_readers: Option<usize>,
) -> Result<(blackboard::PortFactory<S, u64>, Option<Lane>), Attempt> {
    let service = service_name(name).map_err(Attempt::Failed)?;
    match max_readers {
        Some(max_readers) => {
            let board = node
                .service_builder(&service)
                .blackboard_creator::<u64>()
                .max_readers(max_readers)
                .max_nodes(MAX_NODES)
                .add::<P>(BOARD_KEY, P::default())
                .create()
                .map_err(|e| match e {
                    BlackboardCreateError::AlreadyExists
                    | BlackboardCreateError::IsBeingCreatedByAnotherInstance => Attempt::Exists,
                    e => Attempt::failed(name, e),
                })?;
            // The board is ours, so a lane of that name is a dead run's: replaced.
            let lane = Lane::create::<P>(name).map_err(Attempt::Failed)?;
            Ok((board, Some(lane)))
        }
        None => {
            let board = node
                .service_builder(&service)
                .blackboard_opener::<u64>()
                .open()
                .map_err(|e| match e {
                    BlackboardOpenError::DoesNotExist
                    | BlackboardOpenError::InsufficientPermissions
                    | BlackboardOpenError::ServiceInCorruptedState => Attempt::Missing,
                    BlackboardOpenError::IncompatibleKeys => {
                        Attempt::Failed(IpcError::WireLayout {
                            service: name.to_string(),
                        })
                    }
                    e => Attempt::failed(name, e),
                })?;
            // The owner creates the lane right after the board: until it is ready, the
            // board is not there for a participant either.
            match Lane::open::<P>(name, false).map_err(Attempt::Failed)? {
                Some(_) => Ok((board, None)),
                None => Err(Attempt::Missing),
            }
        }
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
pub fn reap_dead_nodes<S: HilService>(node: &Node<S>) -> Vec<DeadNode> {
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

/// A participant found a service of `instance` missing: waits 10 ms for its owner to
/// create it, or fails when `deadline_ns` has passed (waiting since `started_ns`).
fn wait_for_owner(instance: &str, started_ns: u64, deadline_ns: u64) -> Result<(), IpcError> {
    let now = crate::clock::monotonic_ns();
    if now >= deadline_ns {
        return Err(IpcError::NotServed {
            instance: instance.to_string(),
            waited_s: (now - started_ns) as f64 * 1e-9,
        });
    }
    std::thread::sleep(Duration::from_millis(10));
    Ok(())
}

/// A reader of `instance`'s progress board alone (a display), waiting up to `timeout` for
/// the plant to create it: one service opened, not the instance's every one.
pub fn open_run_progress_reader<S: HilService>(
    node: &Node<S>,
    instance: &str,
    timeout: Duration,
) -> Result<BoardReader<S, PostedProgress>, IpcError> {
    let names = InstanceNames::new(instance);
    let started_ns = crate::clock::monotonic_ns();
    let deadline_ns =
        started_ns.saturating_add(u64::try_from(timeout.as_nanos()).unwrap_or(u64::MAX));
    loop {
        match board_service::<S, PostedProgress>(node, &names.run_progress, None) {
            Ok((board, _)) => return BoardReader::new(&board, &names.run_progress, None),
            Err(Attempt::Missing) => wait_for_owner(instance, started_ns, deadline_ns)?,
            Err(Attempt::Failed(e)) => return Err(e),
            Err(Attempt::Exists) => unreachable!("an opener never finds a service existing"),
        }
    }
}

impl<S: HilService> HilServices<S> {
    /// Creates (owner) or opens (participant) all services of `instance`. An owner that finds
    /// them existing removes what dead processes left and tries again once; if a live process
    /// still holds them the instance is in use. A participant retries every 10 ms until the
    /// owner has created them or the deadline passes.
    pub fn join(node: &Node<S>, instance: &str, role: Role) -> Result<Self, IpcError> {
        let started_ns = crate::clock::monotonic_ns();
        let mut cleaned = false;
        loop {
            match Self::attempt(node, instance, &role) {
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
                    wait_for_owner(instance, started_ns, deadline_ns)?;
                }
            }
        }
    }

    fn attempt(node: &Node<S>, instance: &str, role: &Role) -> Result<Self, Attempt> {
        let names = InstanceNames::new(instance);
        let limits = match role {
            Role::Owner(limits) => Some(limits),
            Role::Participant { .. } => None,
        };
        // The command boards first: a participant that finds the other services finds them.
        let mut command_boards = Vec::new();
        let mut lanes = Vec::new();
        if let Some(l) = limits {
            for &id in &l.controller_ids {
                let (board, lane) =
                    board_service::<S, PostedCommand>(node, &names.command_board(id), Some(1))?;
                command_boards.push((id, board));
                lanes.extend(lane);
            }
        }
        let (sample_board, lane) = board_service::<S, PostedSample>(
            node,
            &names.sample_board,
            limits.map(|l| l.controller_ids.len().max(1)),
        )?;
        lanes.extend(lane);
        let streams = limits.map(|l| l.stream_subscribers());
        let max = |publishers: usize| streams.map(|subscribers| (publishers, subscribers));
        Ok(Self {
            command_boards,
            sample_board,
            sample: pubsub(node, &names.sample, max(1))?,
            command: pubsub(node, &names.command, max(1))?,
            telemetry: pubsub(node, &names.telemetry, max(1))?,
            progress: pubsub(
                node,
                &names.recorder_progress,
                limits.map(|l| (l.recorders.max(1), 1)),
            )?,
            sample_ready: events(node, &names.sample_ready, limits.map(|_| 1))?,
            command_ready: events(
                node,
                &names.command_ready,
                limits.map(|l| l.controller_ids.len().max(1)),
            )?,
            run_progress: {
                let (board, lane) = board_service::<S, PostedProgress>(
                    node,
                    &names.run_progress,
                    limits.map(|_| RUN_PROGRESS_READERS),
                )?;
                lanes.extend(lane);
                board
            },
            names,
            _lanes: lanes,
        })
    }

    /// The owner's services with generous stream limits, for tools and tests that make an
    /// instance of their own: a command board for each of `controller_ids`.
    pub fn create(
        node: &Node<S>,
        instance: &str,
        controller_ids: &[u32],
    ) -> Result<Self, IpcError> {
        Self::join(
            node,
            instance,
            Role::Owner(ServiceLimits::for_run(controller_ids.to_vec(), 2, 2)),
        )
    }

    /// A participant's services, waiting up to `timeout` for the owner to create them.
    pub fn open(node: &Node<S>, instance: &str, timeout: Duration) -> Result<Self, IpcError> {
        let deadline_ns = crate::clock::monotonic_ns()
            .saturating_add(u64::try_from(timeout.as_nanos()).unwrap_or(u64::MAX));
        Self::join(node, instance, Role::Participant { deadline_ns })
    }

    /// The poster of Samples (the plant-server, or a CAN master bridge): writes the sample
    /// board, wakes blocked controllers, and streams every Sample to the recorders.
    pub fn sample_poster(&self) -> Result<SamplePoster<S>, IpcError> {
        Ok(SamplePoster {
            board: BoardWriter::new(&self.sample_board, &self.names.sample_board)?,
            notifier: notifier(&self.sample_ready, &self.names.sample_ready)?,
            stream: Sender::new(&self.sample, &self.names.sample)?,
        })
    }

    /// A controller's reader of the sample board, with a listener to block on.
    pub fn sample_reader(&self) -> Result<BoardReader<S, PostedSample>, IpcError> {
        BoardReader::new(
            &self.sample_board,
            &self.names.sample_board,
            Some(listener(&self.sample_ready, &self.names.sample_ready)?),
        )
    }

    /// The poster of controller `controller_id`'s Commands: the writer of its command board
    /// (one per board: a second process asking for the same id is refused) and a notifier
    /// that wakes a blocked plant. An id the run did not plan has no board: an error that
    /// says so.
    pub fn command_poster(
        &self,
        node: &Node<S>,
        controller_id: u32,
    ) -> Result<CommandPoster<S>, IpcError> {
        let name = self.names.command_board(controller_id);
        let board = self.open_command_board(node, controller_id)?;
        Ok(CommandPoster {
            writer: BoardWriter::new(&board, &name)?,
            notifier: notifier(&self.command_ready, &self.names.command_ready)?,
            controller_id,
            _board: board,
        })
    }

    /// Opens the command board of `controller_id` for a port of its own (the owner too: a
    /// port must own its service); an id the run did not plan has none.
    fn open_command_board(
        &self,
        node: &Node<S>,
        controller_id: u32,
    ) -> Result<blackboard::PortFactory<S, u64>, IpcError> {
        let name = self.names.command_board(controller_id);
        board_service::<S, PostedCommand>(node, &name, None)
            .map(|(board, _)| board)
            .map_err(|e| match e {
                Attempt::Missing | Attempt::Exists => IpcError::UnplannedController {
                    instance: self.names.instance.clone(),
                    controller_id,
                },
                Attempt::Failed(e) => e,
            })
    }

    /// The owner's reader of every command board (the plant, or a CAN master), with a
    /// listener to block on.
    pub fn command_reader(&self, node: &Node<S>) -> Result<CommandBoards<S>, IpcError> {
        let boards = self
            .command_boards
            .iter()
            .map(|(id, _)| Ok((*id, self.open_command_board(node, *id)?)))
            .collect::<Result<Vec<_>, IpcError>>()?;
        CommandBoards::new(
            boards,
            &self.names,
            listener(&self.command_ready, &self.names.command_ready)?,
        )
    }

    /// The writer of the progress board (the plant-server): the run's figures for displays.
    pub fn run_progress_poster(&self) -> Result<BoardWriter<S, PostedProgress>, IpcError> {
        BoardWriter::new(&self.run_progress, &self.names.run_progress)
    }

    /// A reader of the progress board (a display), polled: it has no event.
    pub fn run_progress_reader(&self) -> Result<BoardReader<S, PostedProgress>, IpcError> {
        BoardReader::new(&self.run_progress, &self.names.run_progress, None)
    }

    /// The publisher of the stream of Commands the plant received (the plant-server).
    pub fn command_stream(&self) -> Result<Sender<S, Command>, IpcError> {
        Sender::new(&self.command, &self.names.command)
    }

    /// Publisher of Telemetry (the plant-server).
    pub fn telemetry_publisher(&self) -> Result<Sender<S, Telemetry>, IpcError> {
        Sender::new(&self.telemetry, &self.names.telemetry)
    }

    /// Recorder-side subscribers: deep buffers on the three streams.
    pub fn recorder_subscribers(&self) -> Result<RecorderReceivers<S>, IpcError> {
        Ok((
            Receiver::new(&self.sample, &self.names.sample, MAX_SUBSCRIBER_BUFFER)?,
            Receiver::new(&self.command, &self.names.command, MAX_SUBSCRIBER_BUFFER)?,
            Receiver::new(
                &self.telemetry,
                &self.names.telemetry,
                MAX_SUBSCRIBER_BUFFER,
            )?,
        ))
    }

    /// A telemetry subscriber for a monitor (a progress display): the deepest buffer. Its
    /// owner should drain it at least every `MAX_SUBSCRIBER_BUFFER` cycles, else it misses
    /// updates (the plant does not count monitors as undelivered).
    pub fn telemetry_monitor(&self) -> Result<Receiver<S, Telemetry>, IpcError> {
        Receiver::new(
            &self.telemetry,
            &self.names.telemetry,
            MAX_SUBSCRIBER_BUFFER,
        )
    }

    /// The Sample and Command streams for a monitor that shows the whole run (the live
    /// view), with the deepest buffers. Like [`HilServices::telemetry_monitor`] the plant
    /// does not count them among the subscribers a message must reach (it expects at most
    /// its recorders there): a monitor that falls behind misses display updates, no
    /// delivery. Open them after the plant's start handshake, which counts the sample
    /// stream's subscribers as recorders.
    pub fn stream_monitors(&self) -> Result<StreamMonitors<S>, IpcError> {
        Ok((
            Receiver::new(&self.sample, &self.names.sample, MAX_SUBSCRIBER_BUFFER)?,
            Receiver::new(&self.command, &self.names.command, MAX_SUBSCRIBER_BUFFER)?,
        ))
    }

    /// Publisher of a recorder's progress (the recorder).
    pub fn progress_publisher(&self) -> Result<Sender<S, RecorderProgress>, IpcError> {
        Sender::new(&self.progress, &self.names.recorder_progress)
    }

    /// Subscriber of the recorders' progress (the lockstep plant, which waits for it).
    pub fn progress_subscriber(&self) -> Result<Receiver<S, RecorderProgress>, IpcError> {
        Receiver::new(
            &self.progress,
            &self.names.recorder_progress,
            PROGRESS_SUBSCRIBER_BUFFER,
        )
    }

    /// Number of recorders connected (publishers of recorder progress).
    pub fn recorder_count(&self) -> usize {
        self.progress.dynamic_config().number_of_publishers()
    }

    /// Number of subscribers currently connected to the telemetry stream.
    pub fn telemetry_subscriber_count(&self) -> usize {
        self.telemetry.dynamic_config().number_of_subscribers()
    }

    /// Number of subscribers currently connected to the command stream (recorders and
    /// monitors).
    pub fn command_stream_subscriber_count(&self) -> usize {
        self.command.dynamic_config().number_of_subscribers()
    }

    /// Number of subscribers currently connected to the sample stream (recorders and
    /// monitors).
    pub fn sample_stream_subscriber_count(&self) -> usize {
        self.sample.dynamic_config().number_of_subscribers()
    }

    /// Number of command-board writers connected now, over the owner's boards (the
    /// controllers, or the CAN drive-sims standing in for them). A participant has no boards
    /// and sees 0.
    pub fn command_writer_count(&self) -> usize {
        self.command_boards
            .iter()
            .map(|(_, board)| board.dynamic_config().number_of_writers())
            .sum()
    }

    /// The command-board writers connected now: the start handshake of the plant.
    pub fn command_writers(&self) -> Vec<PublisherInfo> {
        let mut writers = Vec::new();
        for (id, board) in &self.command_boards {
            writers.extend(
                board_writers::<S>(board)
                    .into_iter()
                    .map(|(publisher_id, pid)| PublisherInfo {
                        publisher_id,
                        pid,
                        board: Some(*id),
                    }),
            );
        }
        writers
    }

    /// Number of readers of the sample board connected now (the controllers).
    pub fn sample_reader_count(&self) -> usize {
        self.sample_board.dynamic_config().number_of_readers()
    }

    /// Number of writers of the sample board connected now (the plant).
    pub fn sample_writer_count(&self) -> usize {
        self.sample_board.dynamic_config().number_of_writers()
    }
}

/// The writers of a board: port id and pid of its node.
fn board_writers<S: HilService>(
    board: &blackboard::PortFactory<S, u64>,
) -> Vec<(u128, Option<u32>)> {
    let mut writers = Vec::new();
    board.dynamic_config().list_writers(|details| {
        writers.push((
            details.writer_id.value(),
            details.node_id.pid::<S>().ok().map(|p| p.value() as u32),
        ));
        CallbackProgression::Continue
    });
    writers
}

fn notifier<S: HilService>(
    ready: &event::PortFactory<S>,
    service: &str,
) -> Result<Notifier<S>, IpcError> {
    ready
        .notifier_builder()
        .create()
        .map_err(|e| IpcError::Port {
            port: "notifier",
            service: service.to_string(),
            source: Box::new(e),
        })
}

fn listener<S: HilService>(
    ready: &event::PortFactory<S>,
    service: &str,
) -> Result<Listener<S>, IpcError> {
    ready
        .listener_builder()
        .create()
        .map_err(|e| IpcError::Port {
            port: "listener",
            service: service.to_string(),
            source: Box::new(e),
        })
}

/// Where a received value came from: iceoryx2's ids of the writing port and node, and the
/// pid of the node's process.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Origin {
    /// The publisher or board writer port (`UniquePublisherId`, `UniqueWriterId`).
    pub publisher_id: u128,
    /// The publishing node (`UniqueNodeId`); 0 when not known.
    pub node_id: u128,
    /// Process id of the publishing node, if iceoryx2 can tell.
    pub pid: Option<u32>,
    /// The controller id of the command board the value was read from; `None` on a stream.
    pub board: Option<u32>,
}

impl Origin {
    /// A value whose writer is not known (the sample board's, or a writer that left before
    /// it was looked up), read from `board`.
    pub fn unknown(board: Option<u32>) -> Self {
        Self {
            publisher_id: 0,
            node_id: 0,
            pid: None,
            board,
        }
    }
}

/// A publisher or board writer connected to a service.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PublisherInfo {
    /// Its port id, as in the [`Origin`] of its values.
    pub publisher_id: u128,
    /// Process id of its node, if iceoryx2 can tell.
    pub pid: Option<u32>,
    /// The controller id of its command board; `None` on a stream.
    pub board: Option<u32>,
}

/// The instance part of a service name `hil/<instance>/<topic>`.
fn instance_of(service: &str) -> &str {
    service.split('/').nth(1).unwrap_or(service)
}

/// What a control loop receives from: the next value, and an event to block on.
pub trait Inbox {
    /// What it receives.
    type Item;
    /// Takes the next new value, if any, without blocking.
    fn try_take(&mut self) -> Result<Option<(Self::Item, Origin)>, IpcError>;
    /// Blocks until a writer notifies or `timeout` passes; returns at once if notifications
    /// are pending. Without a listener this sleeps for `timeout`.
    fn block(&self, timeout: Duration) -> Result<(), IpcError>;
    /// Consumes pending notifications without blocking, so that a later `block` waits for a
    /// new one instead of returning at once for a value already taken.
    fn drain_notifications(&self) -> Result<(), IpcError>;
    /// The descriptor its event makes readable (`None` without a listener), for a caller
    /// that waits on it together with others (the CAN bridges: the bus socket and the
    /// plant's event in one `ppoll`); after it was readable, [`drain_notifications`]
    /// (Self::drain_notifications).
    fn wake_fd(&self) -> Option<i32>;
    /// Whether it can block on an event.
    fn has_listener(&self) -> bool {
        self.wake_fd().is_some()
    }
}
