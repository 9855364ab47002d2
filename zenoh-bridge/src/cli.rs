//! The `hil-zenoh` command line (also `hil bridge zenoh ...`, which runs this program).

use std::path::PathBuf;
use std::time::Duration;

use clap::{Parser, Subcommand};
use runtime::scenario::Scenario;
use runtime::wait::WaitStrategy;

use crate::controller_side::{self, ControllerSideOptions};
use crate::plant_side::{self, PlantSideOptions};
use crate::session::SessionConfig;

/// The Zenoh bridge of gantry-hil: the loop across hosts.
#[derive(Debug, Parser)]
#[command(name = "hil-zenoh", version)]
pub struct Cli {
    /// Which side of the bridge.
    #[command(subcommand)]
    pub side: Side,
}

/// The two sides.
#[derive(Debug, Subcommand)]
pub enum Side {
    /// On the plant's host: joins the plant's instance for the scenario's [remote]
    /// controllers (`hil run` starts it for a scenario with remote controllers).
    Plant {
        /// Scenario and instance.
        #[command(flatten)]
        args: launch::remote::ZenohPlantArgs,
        /// Zenoh settings, overriding the scenario's [remote] section.
        #[command(flatten)]
        zenoh: ZenohFlags,
        /// How the bridge waits for Samples.
        #[arg(long, default_value = "block", value_parser = WaitStrategy::parse)]
        wait: WaitStrategy,
    },
    /// On the controller's host: fetches the scenario from the plant side, starts the
    /// remote controllers on a local instance and carries their Samples and Commands.
    Controller {
        /// The plant's instance; by default the one plant side that answers.
        #[arg(long)]
        instance: Option<String>,
        /// The local instance the controllers join (default `<instance>-zenoh`).
        #[arg(long)]
        local_instance: Option<String>,
        /// How long to look for the plant side [s].
        #[arg(long, default_value_t = 20.0)]
        startup_timeout_s: f64,
        /// Start no controller: print what to run for each (your own program, under a
        /// debugger) and wait for them.
        #[arg(long)]
        attach: bool,
        /// Zenoh settings.
        #[command(flatten)]
        zenoh: ZenohFlags,
    },
}

/// Zenoh session settings from the command line.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct ZenohFlags {
    /// Zenoh mode: peer (default) or client (through a Zenoh router).
    #[arg(long)]
    pub mode: Option<String>,
    /// Listen on this endpoint (`tcp/0.0.0.0:7447`); repeatable.
    #[arg(long, value_name = "ENDPOINT")]
    pub listen: Vec<String>,
    /// Connect to this endpoint (`tcp/PLANT_HOST:7447`); repeatable.
    #[arg(long, value_name = "ENDPOINT")]
    pub connect: Vec<String>,
    /// Find the other side by Zenoh's multicast scouting on the LAN.
    #[arg(long)]
    pub multicast_scouting: bool,
    /// Zenoh's default unicast transport instead of its low-latency one.
    #[arg(long)]
    pub no_lowlatency: bool,
    /// A Zenoh JSON5 configuration file, applied before everything else.
    #[arg(long, value_name = "FILE")]
    pub zenoh_config: Option<PathBuf>,
}

impl ZenohFlags {
    /// `base` with what these flags set.
    pub fn over(&self, mut base: SessionConfig) -> SessionConfig {
        if let Some(mode) = &self.mode {
            base.mode = mode.clone();
        }
        if !self.listen.is_empty() {
            base.listen = self.listen.clone();
        }
        if !self.connect.is_empty() {
            base.connect = self.connect.clone();
        }
        base.multicast_scouting |= self.multicast_scouting;
        base.lowlatency &= !self.no_lowlatency;
        base.file = self.zenoh_config.clone().or(base.file);
        base
    }
}

/// Runs a side; returns the process exit code.
pub fn main_with(cli: Cli) -> anyhow::Result<i32> {
    let stop = runtime::signals::install_stop_flag();
    match cli.side {
        Side::Plant { args, zenoh, wait } => {
            let scenario = Scenario::load(Some(&args.scenario))?;
            let remote = scenario.remote.clone().ok_or_else(|| {
                anyhow::anyhow!(
                    "{}: the scenario has no [remote] section: no controller runs on another host",
                    args.scenario.display()
                )
            })?;
            let session = zenoh.over(SessionConfig::plant_side(&remote)).open()?;
            let options = PlantSideOptions {
                instance: args.instance.clone(),
                scenario,
                wait,
            };
            let result = plant_side::run(&options, &session, stop);
            crate::shm::leave(&args.instance);
            let summary = result?;
            eprintln!(
                "hil-zenoh plant: {} samples out ({} replaced on the board before the bridge took them), {} commands in, {} dropped",
                summary.n_samples, summary.n_skipped, summary.n_commands, summary.n_dropped
            );
        }
        Side::Controller {
            instance,
            local_instance,
            startup_timeout_s,
            attach,
            zenoh,
        } => {
            let config = zenoh.over(SessionConfig {
                mode: "peer".into(),
                listen: Vec::new(),
                connect: Vec::new(),
                multicast_scouting: false,
                lowlatency: true,
                file: None,
            });
            if config.listen.is_empty() && config.connect.is_empty() && !config.multicast_scouting {
                anyhow::bail!(
                    "give --connect tcp/PLANT_HOST:7447 (or --listen ENDPOINT, or --multicast-scouting): \
                     otherwise this side cannot find the plant side"
                );
            }
            if !(startup_timeout_s.is_finite()
                && startup_timeout_s > 0.0
                && startup_timeout_s <= runtime::scenario::MAX_STARTUP_TIMEOUT_S)
            {
                anyhow::bail!(
                    "--startup-timeout-s must be in (0, {}] (got {startup_timeout_s})",
                    runtime::scenario::MAX_STARTUP_TIMEOUT_S
                );
            }
            let session = config.open()?;
            let options = ControllerSideOptions {
                instance,
                local_instance,
                startup_timeout: Duration::from_secs_f64(startup_timeout_s),
                attach,
            };
            let summary = controller_side::run(&options, &session, stop)?;
            eprintln!(
                "hil-zenoh controller: {} samples in, {} commands out ({} replaced on the boards before the bridge took them)",
                summary.n_samples, summary.n_commands, summary.n_overwritten
            );
        }
    }
    Ok(runtime::process::EXIT_OK)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_plant_side_command_line_of_the_launcher_parses_here() {
        let args = launch::remote::ZenohPlantArgs {
            scenario: PathBuf::from("/tmp/run dir/scenario.toml"),
            instance: "run-3".into(),
        };
        let argv = std::iter::once("hil-zenoh".to_string()).chain(args.argv());
        match Cli::try_parse_from(argv).unwrap().side {
            Side::Plant { args: parsed, .. } => assert_eq!(parsed, args),
            other => panic!("parsed as {other:?}"),
        }
    }
}
