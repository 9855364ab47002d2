//! The bridge's one contact with shared memory (`runtime::ipc`): the ports each side holds
//! on an iceoryx2 instance, behind four small types. The Zenoh code sees only wire values
//! (`Sample`, `Command`) and counts. iceoryx2 ports stay in the thread that made them, so
//! each type is made by the thread that uses it.
//!
//! - plant's host: the bridge is the remote controllers towards the plant, as the SDK's
//!   `Controller` is: [`PlantSamples`] (a reader of the sample board per remote controller)
//!   and [`PlantCommands`] (the writer of each remote controller's command board) on the
//!   plant's instance;
//! - controller's host: the bridge is the plant towards the local controllers, as the
//!   plant-server is: [`LocalCommands`] owns the local instance (with a command board per
//!   remote controller id) and reads every command board, [`LocalSamples`] writes the
//!   sample board.

use std::time::Duration;

use runtime::iceoryx2::node::Node;
use runtime::iceoryx2::prelude::ipc;
use runtime::ipc::{
    create_node, BoardReader, CommandBoards, CommandPoster, HilServices, IpcError, Role,
    SamplePoster, ServiceLimits,
};
use runtime::wait::{receive_next, WaitStrategy};
use runtime::wire::{Command, PostedSample, Sample};

type Service = ipc::Service;

/// Opened services of `instance` with a node of their own.
struct Joined {
    services: HilServices<Service>,
    node: Node<Service>,
}

impl Joined {
    fn open(instance: &str, node_name: &str, startup: Duration) -> Result<Self, IpcError> {
        let node = create_node::<Service>(instance, node_name)?;
        let services = HilServices::open(&node, instance, startup)?;
        Ok(Self { services, node })
    }
}

/// On the plant's instance: one sample-board reader per remote controller, so that the
/// plant's reader limit and start handshake count them as the controllers they stand for.
pub struct PlantSamples {
    // Ports first: fields drop in order, ports before their services and node.
    readers: Vec<BoardReader<Service, PostedSample>>,
    _joined: Joined,
}

impl PlantSamples {
    /// Opens `n_remote` readers on `instance`, waiting up to `startup` for its services.
    pub fn open(instance: &str, n_remote: usize, startup: Duration) -> Result<Self, IpcError> {
        let joined = Joined::open(instance, "zenoh-plant-samples", startup)?;
        let readers = (0..n_remote.max(1))
            .map(|_| joined.services.sample_reader())
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Self {
            readers,
            _joined: joined,
        })
    }

    /// The next Sample, waiting with `wait` until `deadline_ns`. Every reader sees the same
    /// board: the first one takes, the others only hold their slots.
    pub fn next(
        &mut self,
        wait: WaitStrategy,
        deadline_ns: u64,
    ) -> Result<Option<Sample>, IpcError> {
        receive_next(&mut self.readers[0], wait, None, deadline_ns)
    }

    /// Samples the plant posted that the bridge never took: a newer one had replaced them
    /// (the bridge was late).
    pub fn n_skipped(&self) -> u64 {
        self.readers[0].n_skipped
    }
}

/// On the plant's instance: the writer of each remote controller's command board.
pub struct PlantCommands {
    // Ports first: fields drop in order, ports before their services and node.
    posters: Vec<CommandPoster<Service>>,
    _joined: Joined,
}

impl PlantCommands {
    /// Takes the command board of every id in `ids` on `instance`; an id the plant did not
    /// plan, or whose board another process writes, is an error.
    pub fn open(instance: &str, ids: &[u32], startup: Duration) -> Result<Self, IpcError> {
        let joined = Joined::open(instance, "zenoh-plant-commands", startup)?;
        let posters = ids
            .iter()
            .map(|&id| joined.services.command_poster(&joined.node, id))
            .collect::<Result<Vec<_>, IpcError>>()?;
        Ok(Self {
            posters,
            _joined: joined,
        })
    }

    /// Posts `command` on controller `id`'s board; `false` if this bridge does not stand for
    /// `id`.
    pub fn post(&mut self, id: u32, command: &Command) -> Result<bool, IpcError> {
        match self.posters.iter_mut().find(|p| p.controller_id() == id) {
            Some(poster) => {
                poster.post(command)?;
                Ok(true)
            }
            None => Ok(false),
        }
    }
}

/// On the controller's host: the local instance, owned by the bridge with exactly the
/// command boards of the remote controllers (no recorder, no monitor), and the reader of
/// every command board, as the plant-server reads them.
pub struct LocalCommands {
    // Ports first: fields drop in order, ports before their services and node.
    boards: CommandBoards<Service>,
    joined: Joined,
}

impl LocalCommands {
    /// Creates the services of `local` with a command board for each of `ids`.
    pub fn create(local: &str, ids: &[u32]) -> Result<Self, IpcError> {
        let node = create_node::<Service>(local, "zenoh-controller-side")?;
        let services = HilServices::<Service>::join(
            &node,
            local,
            Role::Owner(ServiceLimits::for_run(ids.to_vec(), 0, 0)),
        )?;
        Ok(Self {
            boards: services.command_reader(&node)?,
            joined: Joined { services, node },
        })
    }

    /// How many local controllers have connected: the smaller of command-board writers and
    /// sample-board readers.
    pub fn n_connected(&self) -> usize {
        let services = &self.joined.services;
        services
            .command_writer_count()
            .min(services.sample_reader_count())
    }

    /// The next new Command of any board, blocking until `deadline_ns` at the latest.
    pub fn next(&mut self, deadline_ns: u64) -> Result<Option<Command>, IpcError> {
        receive_next(&mut self.boards, WaitStrategy::Block, None, deadline_ns)
    }

    /// Commands a local controller posted that the bridge never took: a newer one from the
    /// same controller had replaced them.
    pub fn n_overwritten(&self) -> u64 {
        self.boards.n_overwritten()
    }
}

/// On the local instance: the sample-board writer standing in for the plant.
pub struct LocalSamples {
    // Ports first: fields drop in order, ports before their services and node.
    poster: SamplePoster<Service>,
    joined: Joined,
}

impl LocalSamples {
    /// Opens the writer on `local` (created by [`LocalCommands::create`]).
    pub fn open(local: &str, startup: Duration) -> Result<Self, IpcError> {
        let joined = Joined::open(local, "zenoh-controller-samples", startup)?;
        Ok(Self {
            poster: joined.services.sample_poster()?,
            joined,
        })
    }

    /// Posts `sample` for the local controllers (and streams it to whoever subscribed to
    /// the local sample stream, which nothing plans).
    pub fn post(&mut self, sample: &Sample) -> Result<(), IpcError> {
        let subscribers = self.joined.services.sample_stream_subscriber_count();
        self.poster.post(sample, subscribers)
    }
}

/// Removes what this process left of `instance` in shared memory.
pub fn leave(instance: &str) {
    runtime::ipc::leave_instance(instance);
}
