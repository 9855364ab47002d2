//! The `plant-server` command line.

use std::path::PathBuf;

use clap::Parser;
use runtime::iceoryx2::prelude::ipc;
use runtime::scenario::Scenario;

use crate::server::{self, ServerOptions};

/// Steps a plant model and serves Samples/Commands over shared memory.
#[derive(Debug, Parser)]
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
}

/// Runs the plant-server; returns the process exit code.
pub fn main_with(args: Args) -> anyhow::Result<i32> {
    let stop = runtime::signals::install_stop_flag();
    let scenario = match &args.scenario {
        Some(path) => Scenario::from_file(path)?,
        None => Scenario::default_scenario(),
    };
    let instance = args
        .instance
        .clone()
        .or_else(|| scenario.run.instance.clone())
        .unwrap_or_else(|| "default".to_string());
    runtime::names::validate_instance(&instance).map_err(|m| anyhow::anyhow!("--instance: {m}"))?;
    for warning in runtime::clock::apply_rt(&scenario.run.rt, runtime::clock::Role::Plant) {
        eprintln!("plant-server: warning: {warning}");
    }
    let options = ServerOptions {
        instance,
        expect_recorders: args.expect_recorders,
        expect_monitors: args.expect_monitors,
    };
    let report = server::run::<ipc::Service>(&scenario, &options, stop)?;
    let json = serde_json::to_string_pretty(&report)?;
    if let Some(path) = &args.report_json {
        std::fs::write(path, &json)
            .map_err(|e| anyhow::anyhow!("cannot write report {}: {e}", path.display()))?;
    } else if args.json {
        println!("{json}");
    } else {
        print!("{}", report.render_text());
    }
    Ok(if report.fault.is_some() { 3 } else { 0 })
}
