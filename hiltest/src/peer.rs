//! `hil test-peer late-controller`: a controller of the user's kind (an SDK program started
//! as `law = "external"`) that answers every sample late, for the fault scenarios of
//! `scenarios/tests/`: in realtime each of its commands misses its deadline, and the plant
//! must count the misses and end the run with its fault stop.

use std::time::Duration;

use hil_sdk::{Config, Controller};

/// `hil test-peer` arguments.
#[derive(Debug, Clone, clap::Args)]
pub struct PeerArgs {
    /// The misbehaving controller to be.
    #[command(subcommand)]
    pub kind: PeerKind,
}

/// What the peer does.
#[derive(Debug, Clone, clap::Subcommand)]
pub enum PeerKind {
    /// A PD controller on every drive it owns (1 mm setpoint) that sleeps before each
    /// answer.
    LateController {
        /// How long to sleep before answering a sample, in microseconds.
        #[arg(long)]
        delay_us: u64,
    },
}

/// Setpoint of every owned drive \[m\].
const SETPOINT_M: f64 = 1e-3;
/// Proportional gain \[V/m\].
const KP_V_PER_M: f64 = 1500.0;

/// Runs the peer with the `GANTRY_HIL_*` configuration `hil run` gives an external
/// controller; returns its exit code.
pub fn run_peer(args: &PeerArgs) -> anyhow::Result<i32> {
    match args.kind {
        PeerKind::LateController { delay_us } => {
            if delay_us == 0 || delay_us > 10_000_000 {
                anyhow::bail!("--delay-us must be in 1..=10000000 (got {delay_us})");
            }
            let config = Config::from_env()?;
            let drives = config.drives.clone();
            let resolution_m = config.encoder_resolution_m;
            let controller = Controller::connect(config)?;
            let delay = Duration::from_micros(delay_us);
            let summary = controller.run(|sample, command| {
                std::thread::sleep(delay);
                // Drive k moves encoder channel k on the gantries.
                for &drive in &drives {
                    if let (Some(counts), Some(uq_v), Some(reference_m)) = (
                        sample.encoder_counts.get(drive),
                        command.uq_v.get_mut(drive),
                        command.reference_m.get_mut(drive),
                    ) {
                        *uq_v = KP_V_PER_M * (SETPOINT_M - *counts as f64 * resolution_m);
                        *reference_m = SETPOINT_M;
                    }
                }
            })?;
            eprintln!(
                "late-controller: answered {} samples, skipped {}",
                summary.n_answered, summary.n_skipped
            );
            Ok(0)
        }
    }
}
