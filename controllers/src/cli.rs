//! The `controller` command line.

use std::path::PathBuf;

use clap::Parser;
use runtime::iceoryx2::prelude::ipc;
use runtime::scenario::Scenario;

/// Runs one controller of a scenario as a process.
#[derive(Debug, Parser)]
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

/// Runs the controller; returns the process exit code.
pub fn main_with(args: Args) -> anyhow::Result<i32> {
    let stop = runtime::signals::install_stop_flag();
    let mut scenario = match &args.scenario {
        Some(path) => Scenario::from_file(path)?,
        None => Scenario::default_scenario(),
    };
    if let Some(law) = &args.law {
        let n = scenario.controllers.len();
        let c = scenario.controllers.get_mut(args.index).ok_or_else(|| {
            anyhow::anyhow!("--index {}: the scenario has {n} controller(s)", args.index)
        })?;
        c.law = law.clone();
    }
    let instance = args
        .instance
        .clone()
        .or_else(|| scenario.run.instance.clone())
        .unwrap_or_else(|| "default".to_string());
    runtime::names::validate_instance(&instance).map_err(|m| anyhow::anyhow!("--instance: {m}"))?;
    for warning in runtime::clock::apply_rt(
        &scenario.run.rt,
        runtime::clock::Role::Controller(args.index),
    ) {
        eprintln!("controller: warning: {warning}");
    }
    let summary = crate::process::run::<ipc::Service>(&scenario, &instance, args.index, stop)?;
    if summary.n_skipped > 0 {
        eprintln!(
            "controller {}: answered {} samples, skipped {} stale ones",
            args.index, summary.n_answered, summary.n_skipped
        );
    }
    Ok(0)
}
