//! Put your own controller in the loop: the controller side of a gantry-hil instance.
//!
//! A controller connects to a running instance as controller `id` owning some drives,
//! takes the newest Sample from the plant's sample board, and posts the Command that answers
//! it on its own command board (shared memory, latest value: one 136-byte copy each way, no
//! serialization). The SDK fills in what the plant checks (the sample's sequence number
//! echoed, the receive and send timestamps, the controller id and the drive mask), and
//! counts the samples it skipped because a newer one had replaced them.
//!
//! ```no_run
//! use hil_sdk::{Config, Controller};
//!
//! // `hil run` starts the program with GANTRY_HIL_* variables (see [`Config::from_env`]).
//! let mut controller = Controller::connect(Config::from_env()?)?;
//! let resolution_m = controller.config().encoder_resolution_m;
//! let summary = controller.run(|sample, command| {
//!     let y1_m = sample.encoder_counts[0] as f64 * resolution_m;
//!     command.uq_v[0] = 200.0 * (0.001 - y1_m);
//! })?;
//! eprintln!("answered {} samples", summary.n_answered);
//! # Ok::<(), hil_sdk::SdkError>(())
//! ```
//!
//! The C API over the same code is the `hil-sdk-c` package in `sdk/c/` (`libgantry_hil`,
//! header `sdk/include/gantry_hil.h`); the
//! Python package in `sdk/python/` speaks the same wire types through the iceoryx2 Python
//! bindings.
#![deny(missing_docs)]

pub mod config;

use std::time::Duration;

use runtime::clock::monotonic_ns;
use runtime::iceoryx2::prelude::ipc;
use runtime::ipc::{BoardReader, CommandPoster, HilService, HilServices, IpcError};
use runtime::scenario::Mode;
use runtime::wait::receive_next;
pub use runtime::wire::{Command, Sample, MAX_DRIVES, MAX_ENCODERS};
use runtime::wire::{PostedSample, SAMPLE_END_OF_RUN, SAMPLE_FAULT};

pub use config::{Config, ConfigError};

/// Why a controller cannot go on.
#[derive(Debug, thiserror::Error)]
pub enum SdkError {
    /// The configuration is incomplete or invalid.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// Shared memory failed (no plant serves the instance, a wire-layout mismatch, ...).
    #[error(transparent)]
    Ipc(#[from] IpcError),
    /// The plant stopped sending samples.
    #[error("no sample from the plant-server of instance {instance:?} for {timeout_s} s")]
    PlantSilent {
        /// Instance.
        instance: String,
        /// How long it waited [s].
        timeout_s: f64,
    },
    /// A command was sent with no sample to answer.
    #[error("no sample to answer: call next_sample() first (each sample is answered once)")]
    NoSample,
}

/// What [`Controller::next_sample`] got.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Next {
    /// The sample to answer.
    Sample(Sample),
    /// The plant ended the run (`fault`: with a fault); the controller should exit.
    EndOfRun {
        /// Whether the plant ended the run with a fault.
        fault: bool,
    },
}

/// What a controller did, for its exit message.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Summary {
    /// Samples answered.
    pub n_answered: u64,
    /// Samples skipped because a newer one was already waiting (a late controller).
    pub n_skipped: u64,
    /// Whether the plant ended the run with a fault.
    pub fault: bool,
}

/// The values of a Command the controller writes; the SDK fills in the rest.
#[derive(Debug)]
pub struct CommandValues<'a> {
    /// d-axis voltage per drive [V] (only the drives the controller owns are applied).
    pub ud_v: &'a mut [f64; MAX_DRIVES],
    /// q-axis voltage per drive [V].
    pub uq_v: &'a mut [f64; MAX_DRIVES],
    /// The reference tracked per encoder channel [m or rad] (NaN: none), for the report.
    pub reference_m: &'a mut [f64; MAX_ENCODERS],
}

/// A controller connected to an instance.
pub struct Controller<S: HilService = ipc::Service> {
    config: Config,
    // Ports first: fields drop in order, ports before their services and node.
    rx: BoardReader<S, PostedSample>,
    tx: CommandPoster<S>,
    _services: HilServices<S>,
    _node: runtime::iceoryx2::node::Node<S>,
    /// The sample to answer and when it was received.
    current: Option<(Sample, u64)>,
    expected_ns: Option<u64>,
    last_sample_ns: u64,
    summary: Summary,
}

impl Controller<ipc::Service> {
    /// Connects to the instance of `config` (between processes), waiting up to the startup
    /// timeout for its plant-server.
    pub fn connect(config: Config) -> Result<Self, SdkError> {
        Self::connect_with(config)
    }
}

impl<S: HilService> Controller<S> {
    /// [`Controller::connect`] over any iceoryx2 service variant (`local::Service` for
    /// in-process tests).
    pub fn connect_with(config: Config) -> Result<Self, SdkError> {
        config.check()?;
        let node_name = format!("controller-{}", config.controller_id);
        let node = runtime::ipc::create_node::<S>(&config.instance, &node_name)?;
        let services = HilServices::<S>::open(&node, &config.instance, config.startup_timeout)?;
        Ok(Self {
            rx: services.sample_reader()?,
            tx: services.command_poster(&node, config.controller_id)?,
            _services: services,
            _node: node,
            current: None,
            expected_ns: None,
            last_sample_ns: monotonic_ns(),
            summary: Summary::default(),
            config,
        })
    }

    /// The configuration it connected with.
    pub fn config(&self) -> &Config {
        &self.config
    }

    /// What it did so far.
    pub fn summary(&self) -> Summary {
        self.summary
    }

    /// How long since the last sample (or the connection).
    pub fn silent_for(&self) -> Duration {
        Duration::from_nanos(monotonic_ns().saturating_sub(self.last_sample_ns))
    }

    /// An error once the plant has posted nothing for longer than
    /// [`Config::plant_silence_limit`] (counted from the last sample, or the connection): the
    /// rule [`Controller::next_sample`] applies, for a loop of one's own around
    /// [`Controller::next_sample_timeout`].
    pub fn check_plant_alive(&self) -> Result<(), SdkError> {
        let limit = self.config.plant_silence_limit();
        if self.silent_for() > limit {
            return Err(SdkError::PlantSilent {
                instance: self.config.instance.clone(),
                timeout_s: limit.as_secs_f64(),
            });
        }
        Ok(())
    }

    /// Waits for the next sample with the configured wait strategy: the newest one (older
    /// ones still waiting are skipped and counted), or the end of the run. Gives up with
    /// [`SdkError::PlantSilent`] after [`Config::plant_silence_limit`] without a sample.
    pub fn next_sample(&mut self) -> Result<Next, SdkError> {
        loop {
            if let Some(next) = self.next_sample_timeout(Duration::from_millis(100))? {
                return Ok(next);
            }
            self.check_plant_alive()?;
        }
    }

    /// [`Controller::next_sample`], giving up after `timeout` (`Ok(None)`).
    pub fn next_sample_timeout(&mut self, timeout: Duration) -> Result<Option<Next>, SdkError> {
        let deadline = monotonic_ns().saturating_add(timeout.as_nanos() as u64);
        let Some(sample) =
            receive_next(&mut self.rx, self.config.wait, self.expected_ns, deadline)?
        else {
            return Ok(None);
        };
        // The board holds the newest sample only: the ones posted since the last taken were
        // skipped, and counted.
        self.summary.n_skipped = self.rx.n_skipped;
        let rx_ns = monotonic_ns();
        self.last_sample_ns = rx_ns;
        if sample.status & SAMPLE_END_OF_RUN != 0 {
            self.current = None;
            self.summary.fault = sample.status & SAMPLE_FAULT != 0;
            return Ok(Some(Next::EndOfRun {
                fault: self.summary.fault,
            }));
        }
        if self.config.mode == Mode::Realtime {
            self.expected_ns = Some(sample.publish_ns + self.config.period_ns());
        }
        self.current = Some((sample, rx_ns));
        Ok(Some(Next::Sample(sample)))
    }

    /// Posts the Command answering the last sample. `fill` writes the voltages (and the
    /// reference); the SDK sets the echoed sequence number, the timestamps, the controller
    /// id and the drive mask.
    pub fn send_with(&mut self, fill: impl FnOnce(CommandValues<'_>)) -> Result<(), SdkError> {
        let (sample, rx_ns) = self.current.take().ok_or(SdkError::NoSample)?;
        let (controller_id, drive_mask) = (self.config.controller_id, self.config.drive_mask());
        self.tx.post_with(|command| {
            command.reference_m = [f64::NAN; MAX_ENCODERS];
            fill(CommandValues {
                ud_v: &mut command.ud_v,
                uq_v: &mut command.uq_v,
                reference_m: &mut command.reference_m,
            });
            command.sample_seq = sample.seq;
            command.controller_id = controller_id;
            command.drive_mask = drive_mask;
            command.rx_ns = rx_ns;
            command.tx_ns = monotonic_ns();
        })?;
        self.summary.n_answered += 1;
        Ok(())
    }

    /// Runs `step` for every sample until the end of the run: the common case.
    pub fn run(
        mut self,
        mut step: impl FnMut(&Sample, CommandValues<'_>),
    ) -> Result<Summary, SdkError> {
        loop {
            match self.next_sample()? {
                Next::Sample(sample) => self.send_with(|values| step(&sample, values))?,
                Next::EndOfRun { .. } => return Ok(self.summary),
            }
        }
    }
}
