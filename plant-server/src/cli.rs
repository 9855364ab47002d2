//! The `plant-server` command line.

use std::path::PathBuf;

use clap::Parser;
use runtime::iceoryx2::prelude::ipc;
use runtime::process::Argv;
use runtime::scenario::Scenario;

use crate::server::{self, ServerOptions};

/// Steps a plant model and serves Samples/Commands over shared memory.
#[derive(Debug, Clone, PartialEq, Eq, Parser)]
#[command(name = "plant-server", version)]
pub struct Args {
    /// Scenario file; the built-in default scenario if absent.
    #[arg(long)]
    pub scenario: Option<PathBuf>,
    /// Plant instance name (service prefix); from the scenario, else "default".
    #[arg(long)]
    pub instance: Option<String>,
    /// Write the run report as JSON to this file.
    #[arg(long)]
    pub report_json: Option<PathBuf>,
    /// Print the report as JSON on stdout instead of text.
    #[arg(long)]
    pub json: bool,
    /// Recorders that must connect before the first cycle.
    #[arg(long, default_value_t = 0)]
    pub expect_recorders: usize,
    /// Telemetry-only subscribers (a progress display) that must connect before the first
    /// cycle.
    #[arg(long, default_value_t = 0)]
    pub expect_monitors: usize,
    /// Pids of the command publishers the launcher started (comma-separated); a command
    /// publisher of another process is foreign. Empty: whoever is connected at the start.
    #[arg(long, value_delimiter = ',')]
    pub expect_pids: Vec<u32>,
}

impl Args {
    /// The command line that starts a plant-server with these arguments (what follows the
    /// program or subcommand name): the launcher builds an `Args` and spawns a child from
    /// it, so parent and child share one typed definition.
    pub fn to_args(&self) -> Vec<String> {
        Argv::new()
            .option("scenario", self.scenario.as_ref().map(|p| p.display()))
            .option("instance", self.instance.as_ref())
            .option(
                "report-json",
                self.report_json.as_ref().map(|p| p.display()),
            )
            .flag("json", self.json)
            .value("expect-recorders", self.expect_recorders)
            .value("expect-monitors", self.expect_monitors)
            .list("expect-pids", &self.expect_pids)
            .finish()
    }
}

/// Runs the plant-server; returns the process exit code.
pub fn main_with(args: Args) -> anyhow::Result<i32> {
    let stop = runtime::signals::install_stop_flag();
    let scenario = Scenario::load(args.scenario.as_deref())?;
    let instance = scenario
        .instance(args.instance.as_deref())
        .map_err(anyhow::Error::msg)?;
    for warning in runtime::clock::apply_rt(&scenario.run.rt, runtime::clock::Role::Plant) {
        eprintln!("plant-server: warning: {warning}");
    }
    if scenario.run.mode == runtime::scenario::Mode::Realtime {
        // What a realtime loop needs from the machine, once, in one line.
        let rt = runtime::clock::check_rt();
        if let Some(warning) = rt.warning() {
            eprintln!("plant-server: warning: {warning}");
        }
        let n_cpus = runtime::clock::online_cpus();
        for warning in scenario.wait_warnings(n_cpus, rt.rt_throttle) {
            eprintln!("plant-server: warning: {warning}");
        }
    }
    let options = ServerOptions {
        instance,
        expect_recorders: args.expect_recorders,
        expect_monitors: args.expect_monitors,
        expect_pids: args.expect_pids.clone(),
    };
    let result = server::run::<ipc::Service>(&scenario, &options, stop);
    runtime::ipc::leave_instance(&options.instance);
    let report = result?;
    let json = serde_json::to_string_pretty(&report)?;
    if let Some(path) = &args.report_json {
        std::fs::write(path, &json)
            .map_err(|e| anyhow::anyhow!("cannot write report {}: {e}", path.display()))?;
    } else if args.json {
        println!("{json}");
    } else {
        print!("{}", report.render_text());
    }
    Ok(if report.fault.is_some() {
        runtime::process::EXIT_FAULT
    } else {
        runtime::process::EXIT_OK
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_command_line_of_a_child_parses_back_to_the_same_arguments() {
        let args = Args {
            scenario: Some(PathBuf::from("/tmp/run dir/scenario.toml")),
            instance: Some("run-1".to_string()),
            report_json: Some(PathBuf::from("/tmp/r.json")),
            json: true,
            expect_recorders: 1,
            expect_monitors: 2,
            expect_pids: vec![12, 345],
        };
        let argv = std::iter::once("plant-server".to_string()).chain(args.to_args());
        assert_eq!(Args::try_parse_from(argv).unwrap(), args);
        let bare = Args::try_parse_from(["plant-server"]).unwrap();
        let argv = std::iter::once("plant-server".to_string()).chain(bare.to_args());
        assert_eq!(Args::try_parse_from(argv).unwrap(), bare);
    }
}
