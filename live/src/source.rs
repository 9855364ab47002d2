//! The live view's one contact with the instance's shared memory (`runtime::ipc`): passive
//! monitors of the recorder streams (publish-subscribe), on which the plant streams every
//! Sample it posts, every Command it received, and Telemetry. The view never touches the
//! control path's boards: it takes no board reader or writer slot and nothing waits for
//! it inside the cycle. Everything else in this crate sees only [`Frame`]s.
//!
//! Before the run starts the view holds only a Telemetry monitor, like the progress
//! display: the plant waits for it (`--expect-monitors`) and then never counts it among
//! the subscribers a message must reach. The Sample and Command monitors
//! (`HilServices::stream_monitors`) are opened once the first Telemetry record has
//! arrived, so they never take part in the plant's start handshake either (it counts the
//! sample stream's subscribers as recorders); the plant counts at most its recorders as
//! the subscribers a streamed message must reach. All three have the deepest buffer and no
//! event listener: a view that falls behind loses display updates when its buffers are
//! full, never a delivery to anyone else, and says how many cycles it did not see.

use std::time::Duration;

use runtime::iceoryx2::prelude::ipc;
use runtime::ipc::{create_node, HilServices, IpcError, Receiver};
use runtime::wire::{Command, Sample, Telemetry};

use crate::frame::Frame;

/// The monitors of one instance.
pub struct Source {
    // Field order is drop order: ports before the services, the services before the node.
    telemetry: Receiver<ipc::Service, Telemetry>,
    streams: Option<(
        Receiver<ipc::Service, Sample>,
        Receiver<ipc::Service, Command>,
    )>,
    services: HilServices<ipc::Service>,
    _node: runtime::iceoryx2::node::Node<ipc::Service>,
    plant_seen: bool,
    /// Telemetry records received.
    pub n_telemetry: u64,
}

impl Source {
    /// Joins `instance` as a Telemetry monitor, waiting up to `startup` for its services.
    pub fn open(instance: &str, startup: Duration) -> Result<Self, IpcError> {
        let node = create_node::<ipc::Service>(instance, "live")?;
        let services = HilServices::open(&node, instance, startup)?;
        let telemetry = services.telemetry_monitor()?;
        Ok(Self {
            telemetry,
            streams: None,
            services,
            _node: node,
            plant_seen: false,
            n_telemetry: 0,
        })
    }

    /// Takes everything that arrived into `frame`; returns how many messages that was.
    /// Receive errors (the plant has gone and its service with it) end the drain: what was
    /// received stays received.
    pub fn drain(&mut self, frame: &mut Frame) -> Result<u64, IpcError> {
        let mut n_drained = 0u64;
        if let Some((samples, commands)) = &self.streams {
            while let Ok(Some(sample)) = samples.try_receive() {
                frame.on_sample(&sample);
                n_drained += 1;
            }
            while let Ok(Some(command)) = commands.try_receive() {
                frame.on_command(&command);
                n_drained += 1;
            }
        }
        while let Ok(Some(record)) = self.telemetry.try_receive() {
            frame.on_telemetry(&record);
            self.n_telemetry += 1;
            n_drained += 1;
        }
        if self.streams.is_none() && frame.telemetry.is_some() {
            // The run has started: now the streams (see the module doc).
            self.streams = Some(self.services.stream_monitors()?);
        }
        Ok(n_drained)
    }

    /// Whether the plant has left: its sample-board writer was there and is no more.
    pub fn plant_gone(&mut self) -> bool {
        let present = self.services.sample_writer_count() > 0;
        self.plant_seen |= present;
        self.plant_seen && !present
    }
}
