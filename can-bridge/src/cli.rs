//! The `can-bridge` command line: `hil can-bridge --role drive-sim|master ...`.

use std::path::PathBuf;

use clap::{Parser, ValueEnum};
use runtime::scenario::Scenario;

use crate::role::{self, BusPlan};

/// Which side of the bus this process is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Role {
    /// Presents each simulated motor of the plant-server instance as a CiA 402 drive node.
    DriveSim,
    /// CANopen master toward the drives; serves Samples/Commands in its own instance.
    Master,
}

/// Bridges a CANopen CiA 402 bus and shared memory.
#[derive(Debug, Clone, PartialEq, Eq, Parser)]
#[command(name = "can-bridge", version)]
pub struct Args {
    /// drive-sim: the drives of a plant-server; master: the controller's side.
    #[arg(long, value_enum)]
    pub role: Role,
    /// CAN interface (SocketCAN), e.g. vcan0 or can0.
    #[arg(long, default_value = "vcan0")]
    pub iface: String,
    /// Instance whose shared memory this bridge serves: the plant-server's (drive-sim), or
    /// the one the controller process uses (master, e.g. NAME-bus).
    #[arg(long)]
    pub instance: String,
    /// Scenario file (cycle rate, mode, drives, scaling); the built-in default if absent.
    #[arg(long)]
    pub scenario: Option<PathBuf>,
    /// Which `[[controller]]` of the scenario the bus replaces (its drives become nodes).
    #[arg(long, default_value_t = 0)]
    pub controller_index: usize,
    /// Write every frame sent and received to this file (candump log format).
    #[arg(long)]
    pub log: Option<PathBuf>,
    /// Bus bitrate [bit/s], for the bus load statistics and the cycle budget check.
    #[arg(long, default_value_t = 1_000_000)]
    pub bitrate: u32,
    /// Delay each frame sent by its frame time at --bitrate behind the frames before it
    /// (sent or received), as a real bus would; for vcan, which has no timing.
    #[arg(long)]
    pub emulate_bitrate: bool,
    /// The bus is the clock: the master sends SYNC every period of `run.rate_hz` in realtime
    /// while the plant runs in lockstep (`run.mode = "lockstep"`) and steps once per bus
    /// cycle, as a plant behind drives under a real CANopen master. Give it to both roles.
    #[arg(long)]
    pub bus_clock: bool,
}

impl Args {
    /// The command line that parses back into these arguments (a launcher starting a bridge
    /// as its child).
    pub fn to_args(&self) -> Vec<String> {
        let role = self
            .role
            .to_possible_value()
            .expect("every role has a name")
            .get_name()
            .to_string();
        runtime::process::Argv::new()
            .value("role", role)
            .value("iface", &self.iface)
            .value("instance", &self.instance)
            .option("scenario", self.scenario.as_ref().map(|p| p.display()))
            .value("controller-index", self.controller_index)
            .option("log", self.log.as_ref().map(|p| p.display()))
            .value("bitrate", self.bitrate)
            .flag("emulate-bitrate", self.emulate_bitrate)
            .flag("bus-clock", self.bus_clock)
            .finish()
    }
}

/// Runs the bridge; returns the process exit code (3: the run ended with a plant fault).
pub fn main_with(args: Args) -> anyhow::Result<i32> {
    let stop = runtime::signals::install_stop_flag();
    let scenario = match &args.scenario {
        Some(path) => Scenario::from_file(path)?,
        None => Scenario::default_scenario(),
    };
    runtime::names::validate_instance(&args.instance)
        .map_err(|m| anyhow::anyhow!("--instance: {m}"))?;
    if args.bitrate == 0 {
        anyhow::bail!("--bitrate must be > 0");
    }
    let mut plan = BusPlan::new(&scenario, args.controller_index)?;
    plan.emulate_bitrate = args.emulate_bitrate;
    if args.bus_clock && !plan.lockstep {
        anyhow::bail!(
            "--bus-clock: the plant must run in lockstep (run.mode = \"lockstep\") to be clocked by the bus; the scenario says realtime"
        );
    }
    plan.bus_clock = args.bus_clock;
    let (bits, budget_ns) = plan.cycle_budget(crate::timing::BusTiming::new(args.bitrate));
    if budget_ns > plan.period_ns {
        eprintln!(
            "can-bridge: warning: a cycle needs up to {bits} bits ({} us at {} bit/s), more than the period of {} us; a real bus cannot keep up",
            budget_ns / 1000,
            args.bitrate,
            plan.period_ns / 1000
        );
    }
    for warning in runtime::clock::apply_rt(&scenario.run.rt, runtime::clock::Role::Other) {
        eprintln!("can-bridge: warning: {warning}");
    }
    let log = args.log.as_deref();
    match args.role {
        Role::DriveSim => {
            let summary =
                role::drive_sim::run(&plan, &args.iface, &args.instance, log, args.bitrate, stop)?;
            Ok(if summary.plant_fault { 3 } else { 0 })
        }
        Role::Master => {
            role::master::run(&plan, &args.iface, &args.instance, log, args.bitrate, stop)?;
            Ok(0)
        }
    }
}
