//! `hil faults-peer`: the misbehaving processes the fault cases need, each a few lines over
//! the runtime: a controller that sends bad commands, a process that tries to publish
//! Commands on an instance it was not planned for, and one whose Command type has another
//! layout than ours under the same type name.

use std::time::Duration;

use anyhow::Context;
use runtime::iceoryx2::prelude::*;
use runtime::ipc::{create_node, HilServices};
use runtime::wait::{receive_next, WaitStrategy};
use runtime::wire::{self, Command};

/// What the peer does.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum PeerKind {
    /// Controller 1 on drives 0 and 1, answering every sample with NaN voltages.
    NanController,
    /// Controller 1 answering with infinite voltages.
    InfController,
    /// Controller 1 answering with 1e6 V (beyond any bus voltage).
    HugeController,
    /// Controller 1 owning drive 0 only, commanding drive 1 too.
    ForeignDriveController,
    /// Controller 1 answering correctly (0 V): the process of a "foreign publisher" case.
    ZeroController,
    /// Tries to add a Command publisher to a running instance.
    ForeignPublisher,
    /// Opens the Command service with a type of the same name and another size.
    LayoutMismatch,
}

/// `hil faults-peer` arguments.
#[derive(Debug, Clone, clap::Args)]
pub struct PeerArgs {
    /// What to do.
    #[arg(long)]
    pub kind: PeerKind,
    /// Instance to join.
    #[arg(long)]
    pub instance: String,
    /// How long to wait for the instance's services [s].
    #[arg(long, default_value_t = 10.0)]
    pub startup_s: f64,
}

/// A Command as a process with another build would define it: same type name, one more
/// field, so another size. iceoryx2 compares size and alignment and refuses to connect.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
#[type_name("gantry_hil::Command")]
struct OtherCommand {
    command: Command,
    extra: u64,
}

/// Runs the peer; exit code 0 when it did what it was meant to, errors otherwise (which is
/// what the refusal cases expect: their error line names the refusal).
pub fn run_peer(args: &PeerArgs) -> anyhow::Result<i32> {
    runtime::names::validate_instance(&args.instance)
        .map_err(|m| anyhow::anyhow!("--instance: {m}"))?;
    let startup = Duration::from_secs_f64(args.startup_s.clamp(0.1, 3600.0));
    let node = create_node::<ipc::Service>(&args.instance, "faults-peer")?;
    if args.kind == PeerKind::LayoutMismatch {
        // The stream of Commands (the recorders' copy): open to any process of the user,
        // so the one place a foreign layout can knock. The boards have no free port for it
        // (their entry's layout is checked too: runtime's board tests).
        let name = runtime::names::InstanceNames::new(&args.instance).command;
        let service_name = ServiceName::new(&name).map_err(|e| anyhow::anyhow!("{e:?}"))?;
        node.service_builder(&service_name)
            .publish_subscribe::<OtherCommand>()
            .open()
            .map_err(|e| anyhow::anyhow!("the Command service refuses our layout: {e:?}"))?;
        anyhow::bail!("the Command service accepted a Command of another layout");
    }
    let services = HilServices::<ipc::Service>::open(&node, &args.instance, startup)?;
    if args.kind == PeerKind::ForeignPublisher {
        // Controller 1's board: its writer slot is the planned controller's.
        services.command_poster(&node, 1)?;
        anyhow::bail!("a Command publisher the run did not plan for was accepted");
    }
    let mut rx = services.sample_reader()?;
    let mut tx = services.command_poster(&node, 1)?;
    loop {
        let deadline = runtime::clock::monotonic_ns() + startup.as_nanos() as u64;
        let sample = receive_next(&mut rx, WaitStrategy::Block, None, deadline)?
            .context("no sample from the plant")?;
        if sample.status & wire::SAMPLE_END_OF_RUN != 0 {
            return Ok(runtime::process::EXIT_OK);
        }
        let (mask, volts) = match args.kind {
            PeerKind::NanController => (0b11, f64::NAN),
            PeerKind::InfController => (0b11, f64::INFINITY),
            PeerKind::HugeController => (0b11, 1e6),
            PeerKind::ForeignDriveController => (0b11, 0.0),
            _ => (0b11, 0.0),
        };
        let command = Command {
            sample_seq: sample.seq,
            controller_id: 1,
            drive_mask: mask,
            uq_v: [volts; wire::MAX_DRIVES],
            reference_m: [f64::NAN; wire::MAX_ENCODERS],
            ..Command::default()
        };
        tx.post(&command)?;
    }
}
