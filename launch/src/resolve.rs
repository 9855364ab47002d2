//! The scenario of `hil run`: a file or the built-in default, command-line overrides, and
//! validation of everything (scenario fields, model, laws) before any process starts.

use std::path::PathBuf;

use anyhow::Context;
use runtime::scenario::{Mode, Scenario};

/// `hil run` arguments.
#[derive(Debug, Clone, clap::Args)]
pub struct RunArgs {
    /// Scenario file (TOML); the built-in default scenario if absent.
    #[arg(long)]
    pub scenario: Option<PathBuf>,
    /// Plant model, overriding the scenario (gantry6, ...).
    #[arg(long)]
    pub plant: Option<String>,
    /// Control law of every controller, overriding the scenario (gslqr, ...).
    #[arg(long)]
    pub controller: Option<String>,
    /// Cycle rate [Hz], overriding the scenario.
    #[arg(long)]
    pub rate_hz: Option<f64>,
    /// Simulated duration [s], overriding the scenario.
    #[arg(long)]
    pub duration_s: Option<f64>,
    /// realtime or lockstep, overriding the scenario.
    #[arg(long)]
    pub mode: Option<Mode>,
    /// Load position along the beam [m], overriding the scenario.
    #[arg(long)]
    pub load_position_m: Option<f64>,
    /// Instance name (service prefix); unique by default.
    #[arg(long)]
    pub instance: Option<String>,
    /// Give up after this many wall-clock seconds (default: from the scenario).
    #[arg(long)]
    pub timeout_s: Option<f64>,
    /// Print the report as one JSON object.
    #[arg(long)]
    pub json: bool,
    /// Keep the working directory (scenario, report) and print its path.
    #[arg(long)]
    pub keep_workdir: bool,
    /// Attach controller ID: you start it yourself (your own program, under a debugger);
    /// `hil run` prints the variables it needs and the plant waits for it. Repeatable.
    #[arg(long, value_name = "ID")]
    pub attach: Vec<u32>,
    /// Controller ID runs on another host through the Zenoh bridge (adds it to the
    /// scenario's [remote] section); there, run `hil bridge zenoh controller --connect
    /// tcp/THIS_HOST:7447`. Repeatable.
    #[arg(long, value_name = "ID")]
    pub remote: Vec<u32>,
    /// Zenoh endpoint the plant side listens on for remote controllers (replaces the
    /// scenario's remote.listen, default tcp/0.0.0.0:7447). Repeatable.
    #[arg(long, value_name = "ENDPOINT")]
    pub zenoh_listen: Vec<String>,
    /// Zenoh endpoint the plant side connects to (a router, or a listening controller side;
    /// replaces remote.connect). Repeatable.
    #[arg(long, value_name = "ENDPOINT")]
    pub zenoh_connect: Vec<String>,
}

/// `hil run` arguments: the scenario ([`RunArgs`]) plus where to record the run.
#[derive(Debug, Clone, clap::Args)]
pub struct RunCommandArgs {
    /// The run.
    #[command(flatten)]
    pub run: RunArgs,
    /// Record the run to this MCAP file (a `hil record` child, started before the plant).
    #[arg(long)]
    pub record: Option<PathBuf>,
    /// At the end of the run, write the figures of `hil plot` into DIR (from the --record
    /// file, or from a recording in the working directory if --record is not given).
    #[arg(long, value_name = "DIR")]
    pub plot: Option<PathBuf>,
    /// Serve the run live over the Foxglove WebSocket protocol on ADDR (default
    /// 127.0.0.1:8765; the `hil-live` program, built with `cargo build --release -p hil-live`).
    #[arg(long, value_name = "ADDR", num_args = 0..=1, default_missing_value = crate::remote::DEFAULT_LIVE_ADDR)]
    pub live: Option<String>,
}

/// Loads the scenario and applies the command-line overrides, then validates everything,
/// including the model and the laws, before any process starts.
pub fn resolve_scenario(args: &RunArgs) -> anyhow::Result<Scenario> {
    let (mut scenario, origin) = match &args.scenario {
        Some(path) => (Scenario::from_file(path)?, path.display().to_string()),
        None => (
            Scenario::default_scenario(),
            "built-in default scenario".to_string(),
        ),
    };
    if let Some(plant) = &args.plant {
        scenario.plant.model = plant.clone();
    }
    if let Some(law) = &args.controller {
        for c in &mut scenario.controllers {
            c.law = law.clone();
        }
    }
    if let Some(rate) = args.rate_hz {
        scenario.run.rate_hz = rate;
    }
    if let Some(duration) = args.duration_s {
        scenario.run.duration_s = duration;
    }
    if let Some(mode) = args.mode {
        scenario.run.mode = mode;
    }
    if let Some(pos) = args.load_position_m {
        scenario.plant.load_position_m = Some(pos);
    }
    if let Some(instance) = &args.instance {
        scenario.run.instance = Some(instance.clone());
    }
    for id in &args.attach {
        let known: Vec<String> = scenario
            .controllers
            .iter()
            .map(|c| c.id.to_string())
            .collect();
        let c = scenario
            .controllers
            .iter_mut()
            .find(|c| c.id == *id)
            .with_context(|| {
                format!(
                    "--attach {id}: the scenario has no controller {id} (its controllers: {})",
                    known.join(", ")
                )
            })?;
        c.law = runtime::scenario::EXTERNAL_LAW.to_string();
        c.params = toml::Table::new();
        c.command.clear();
        c.attach = true;
    }
    apply_remote_flags(&mut scenario, args);
    let origin = if args_override_anything(args) {
        format!("{origin} with command-line overrides")
    } else {
        origin
    };
    validate_scenario(&scenario, &origin)?;
    Ok(scenario)
}

/// Validates everything of a scenario before any process starts: its fields, the model
/// and the laws (built once here); `origin` names it in errors.
pub fn validate_scenario(scenario: &Scenario, origin: &str) -> anyhow::Result<()> {
    scenario.validate(origin)?;
    plant_server::server::build_plant(scenario).with_context(|| origin.to_string())?;
    for (idx, c) in scenario.controllers.iter().enumerate() {
        // The user's own programs are validated by starting them; ours are built here (a
        // remote one too: the controller side runs this very scenario).
        if !c.is_external() {
            controllers::process::build_for_scenario(scenario, idx)
                .with_context(|| origin.to_string())?;
        }
    }
    Ok(())
}

/// `--remote`, `--zenoh-listen`, `--zenoh-connect`: into the scenario's `[remote]` section.
fn apply_remote_flags(scenario: &mut Scenario, args: &RunArgs) {
    if args.remote.is_empty() && args.zenoh_listen.is_empty() && args.zenoh_connect.is_empty() {
        return;
    }
    let remote = scenario
        .remote
        .get_or_insert_with(|| runtime::scenario::RemoteConfig::new(Vec::new()));
    for id in &args.remote {
        if !remote.controllers.contains(id) {
            remote.controllers.push(*id);
        }
    }
    if !args.zenoh_listen.is_empty() {
        remote.listen = args.zenoh_listen.clone();
    }
    if !args.zenoh_connect.is_empty() {
        remote.connect = args.zenoh_connect.clone();
    }
}

fn args_override_anything(args: &RunArgs) -> bool {
    args.plant.is_some()
        || args.controller.is_some()
        || args.rate_hz.is_some()
        || args.duration_s.is_some()
        || args.mode.is_some()
        || args.load_position_m.is_some()
        || !args.attach.is_empty()
        || !args.remote.is_empty()
        || !args.zenoh_listen.is_empty()
        || !args.zenoh_connect.is_empty()
}
