//! The `controller` command line.

use std::path::PathBuf;

use clap::Parser;
use runtime::iceoryx2::prelude::ipc;
use runtime::process::Argv;
use runtime::scenario::Scenario;

/// Runs one controller of a scenario as a process.
#[derive(Debug, Clone, PartialEq, Eq, Parser)]
#[command(name = "controller", version)]
pub struct Args {
    /// Scenario file; the built-in default scenario if absent.
    #[arg(long)]
    pub scenario: Option<PathBuf>,
    /// Plant instance name (service prefix); from the scenario, else "default".
    #[arg(long)]
    pub instance: Option<String>,
    /// Which `[[controller]]` of the scenario this process runs (0-based).
    #[arg(long, default_value_t = 0)]
    pub index: usize,
    /// Law, overriding the scenario's (`--law gslqr`).
    #[arg(long)]
    pub law: Option<String>,
}

impl Args {
    /// The command line that starts a controller with these arguments (what follows the
    /// program or subcommand name), for the launcher.
    pub fn to_args(&self) -> Vec<String> {
        Argv::new()
            .option("scenario", self.scenario.as_ref().map(|p| p.display()))
            .option("instance", self.instance.as_ref())
            .value("index", self.index)
            .option("law", self.law.as_ref())
            .finish()
    }
}

/// Runs the controller; returns the process exit code.
pub fn main_with(args: Args) -> anyhow::Result<i32> {
    let stop = runtime::signals::install_stop_flag();
    let mut scenario = Scenario::load(args.scenario.as_deref())?;
    if let Some(law) = &args.law {
        let n = scenario.controllers.len();
        let c = scenario.controllers.get_mut(args.index).ok_or_else(|| {
            anyhow::anyhow!("--index {}: the scenario has {n} controller(s)", args.index)
        })?;
        c.law = law.clone();
    }
    let instance = scenario
        .instance(args.instance.as_deref())
        .map_err(anyhow::Error::msg)?;
    for warning in runtime::clock::apply_rt(
        &scenario.run.rt,
        runtime::clock::Role::Controller(args.index),
    ) {
        eprintln!("controller: warning: {warning}");
    }
    let result = crate::process::run::<ipc::Service>(&scenario, &instance, args.index, stop);
    runtime::ipc::leave_instance(&instance);
    let summary = result?;
    if summary.n_skipped > 0 {
        eprintln!(
            "controller {}: answered {} samples, skipped {} stale ones",
            args.index, summary.n_answered, summary.n_skipped
        );
    }
    Ok(runtime::process::EXIT_OK)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_command_line_of_a_child_parses_back_to_the_same_arguments() {
        let args = Args {
            scenario: Some(PathBuf::from("/tmp/s.toml")),
            instance: Some("i".to_string()),
            index: 3,
            law: Some("pid".to_string()),
        };
        let argv = std::iter::once("controller".to_string()).chain(args.to_args());
        assert_eq!(Args::try_parse_from(argv).unwrap(), args);
    }
}
