//! `hil`: the gantry-hil command line. A thin main over the library crates: it parses the
//! arguments, calls the crate that does the work, and maps the result to an exit code (0 ok,
//! 1 error, 3 the plant ended the run with a fault).

use clap::Subcommand;
use runtime::process::{exit_code, EXIT_OK};

/// gantry-hil: shared-memory hardware-in-the-loop runtime for dual-drive gantry stages.
#[derive(Debug, clap::Parser)]
#[command(name = "hil", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Commands,
}

#[derive(Debug, Subcommand)]
enum Commands {
    /// Run a scenario: plant-server and controller processes, then print the report.
    Run(launch::RunCommandArgs),
    /// Design a controller and print its gains.
    Design {
        #[command(subcommand)]
        law: DesignCommand,
    },
    /// Re-run a seed's comparison experiment as real processes and print its table.
    Reproduce {
        #[command(subcommand)]
        seed: ReproduceCommand,
    },
    /// Run scenario files and check their `[[expect]]` entries: a table (or JSON), JUnit
    /// XML with --junit, exit code 0 only if every expectation held.
    Test(hiltest::cli::TestArgs),
    /// A misbehaving controller of the scenarios of `hil test` (started by `hil run`).
    #[command(name = "test-peer", hide = true)]
    TestPeer(hiltest::peer::PeerArgs),
    /// Many lockstep runs of the seed laws on plants perturbed away from their nominal
    /// model (grid or seeded random), one process pair per CPU; prints the worst and
    /// percentile errors per law and the runs per second.
    Sweep(SweepArgs),
    /// Benchmarks that print tables.
    Bench {
        #[command(subcommand)]
        what: BenchCommand,
    },
    /// Record an instance's samples, commands and telemetry to an MCAP file.
    Record(recording::recorder::RecordArgs),
    /// Summarize a recording: duration, messages, sequence gaps, deadline misses, latency.
    Inspect(recording::inspect::InspectArgs),
    /// Draw a recording as PNG figures: positions, synchronization error, voltages,
    /// currents, latency histogram, tick lateness.
    Plot(plot::PlotArgs),
    /// Re-run the plant of a lockstep recording on its commands and check it reproduces the
    /// recorded samples bit for bit.
    Replay(recording::replay::ReplayArgs),
    /// Sizes, alignments and field offsets of the wire types (Sample, Command) that a
    /// controller in another language mirrors.
    #[command(name = "wire-layout")]
    WireLayout {
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
    /// Fault injection: runs the real processes, injects a fault per case and prints what
    /// happened (detected, how fast, the plant's reaction, samples lost, exit code).
    Faults(faults::FaultsArgs),
    /// Long recorded runs (lockstep cycles, realtime minutes): resident memory of every
    /// process sampled, messages recorded and lost.
    Soak(faults::SoakArgs),
    /// A misbehaving process of `hil faults`.
    #[command(name = "faults-peer", hide = true)]
    FaultsPeer(faults::PeerArgs),
    /// The plant-server process (started by `hil run`).
    #[command(name = "plant-server")]
    PlantServer(plant_server::cli::Args),
    /// A controller process (started by `hil run`).
    Controller(controllers::cli::Args),
    /// A CAN bus bridge: `--role drive-sim` (the plant's drives as CiA 402 nodes) or
    /// `--role master` (CANopen master for a controller process).
    #[command(name = "can-bridge")]
    CanBridge(can_bridge::cli::Args),
    /// Bridges to other hosts.
    Bridge {
        #[command(subcommand)]
        to: BridgeCommand,
    },
}

#[derive(Debug, Subcommand)]
enum BridgeCommand {
    /// The loop across hosts over Zenoh: `hil bridge zenoh controller --connect
    /// tcp/PLANT_HOST:7447` on the controller's host runs the remote controllers of the
    /// `hil run` on the plant's host (`hil bridge zenoh --help` for everything). Runs the
    /// `hil-zenoh` program next to this one (`cargo build --release -p hil-zenoh`).
    #[command(disable_help_flag = true)]
    Zenoh {
        /// The arguments of `hil-zenoh`.
        #[arg(trailing_var_arg = true, allow_hyphen_values = true)]
        args: Vec<String>,
    },
}

#[derive(Debug, Subcommand)]
enum ReproduceCommand {
    /// Seed 000 Tables 2 and 3: max |y1 - y2| of gslqr, thrust-allocation and gslqr-ff on the
    /// step command (34), load near Y1 and near Y2.
    Seed000 {
        /// Cycle rate [Hz].
        #[arg(long, default_value_t = 10_000.0, value_parser = runtime::scenario::parse_rate_hz)]
        rate_hz: f64,
        /// Print JSON (`rows`: load, l1_m, law, max_sync_error_mm, ...).
        #[arg(long)]
        json: bool,
    },
    /// Seed 002: flatness-based control in successive loops on hgantry12 tracking a set of
    /// setpoints: max tracking errors of the 12 states and peak voltages.
    Seed002 {
        /// Cycle rate [Hz].
        #[arg(long, default_value_t = 10_000.0, value_parser = runtime::scenario::parse_rate_hz)]
        rate_hz: f64,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
    /// Seed 003 Tables 4, 5 and eq. (42): cross-talk and SAC of the static (K0, K1) and the
    /// estimated dynamic (K2) decoupling on stage3, and the K2 estimates.
    Seed003 {
        /// Cycle rate [Hz]; the seed uses 0.2 ms steps.
        #[arg(long, default_value_t = 5_000.0, value_parser = runtime::scenario::parse_rate_hz)]
        rate_hz: f64,
        /// Print JSON (`methods`: method, sac, cross_talk; `estimates`: tau2, tau1, ...).
        #[arg(long)]
        json: bool,
    },
}

#[derive(Debug, clap::Args)]
struct SweepArgs {
    /// Plant: gantry6 (seed 000's step (34), l1 = 0.2 m) or hgantry12 (seed 002's x move).
    #[arg(long, default_value = "gantry6")]
    plant: String,
    /// Laws, comma-separated, each NAME or NAME+integral; default: the plant's seed laws.
    #[arg(long, value_delimiter = ',')]
    laws: Vec<String>,
    /// Seeded random perturbations instead of the grid: this many draws.
    #[arg(long)]
    random: Option<usize>,
    /// Seed of the random draws.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Grid values per range (ends included).
    #[arg(long, default_value_t = 3)]
    levels: usize,
    /// Factor on the masses, LOW:HIGH or one value.
    #[arg(long, default_value = "0.8:1.2")]
    mass: String,
    /// Factor on the force (and back-EMF) constants.
    #[arg(long, default_value = "0.95:1.05")]
    force_constant: String,
    /// Factor on the coil resistances.
    #[arg(long, default_value = "0.8:1.2")]
    resistance: String,
    /// Coulomb friction per mover [N].
    #[arg(long, default_value = "0:5")]
    friction_n: String,
    /// Simulated length of each run [s].
    #[arg(long, default_value_t = 3.0)]
    duration_s: f64,
    /// Cycle rate [Hz].
    #[arg(long, default_value_t = 10_000.0)]
    rate_hz: f64,
    /// Concurrent process pairs; 0: one per CPU.
    #[arg(long, default_value_t = 0)]
    workers: usize,
    /// Print JSON (`laws`: per-law summary; `runs`: every run; `runs_per_s`).
    #[arg(long)]
    json: bool,
}

#[derive(Debug, Subcommand)]
enum BenchCommand {
    /// ns per RK4 step of each plant model.
    Model(bench::ModelArgs),
    /// Round trip of a Sample and a Command between two processes over each transport.
    Transport(bench::TransportArgs),
    /// The closed loop at several realtime rates, and lockstep throughput.
    Loop(bench::LoopArgs),
    /// Round trip of a CANopen bus cycle over SocketCAN (SYNC to the last TPDO, and the
    /// full cycle) next to the shared-memory round trip, in one run.
    Can(bench::CanArgs),
    /// Round trip and CPU against the number of controller processes and the payload size.
    Scaling(bench::ScalingArgs),
    /// Where a round trip goes: each step of iceoryx2 publish-subscribe and of the
    /// blackboard, timed.
    Breakdown(bench::BreakdownArgs),
    /// Round trip of a controller written with each SDK (Rust, C, Python) next to the
    /// built-in controller.
    Sdk(bench::SdkArgs),
    /// The answering process of `hil bench transport` and of the controller rows of
    /// `hil bench scaling`.
    #[command(hide = true)]
    Peer(bench::PeerArgs),
    /// The drive-node and shared-memory answering process of `hil bench can`.
    #[command(name = "can-peer", hide = true)]
    CanPeer(bench::CanPeerArgs),
    /// The echoing process of the payload rows of `hil bench scaling`.
    #[command(name = "payload-peer", hide = true)]
    PayloadPeer(bench::PayloadPeerArgs),
}

#[derive(Debug, Subcommand)]
enum DesignCommand {
    /// Seed 000 GSLQR: LQR on the synchronization error state of the gantry6 model.
    Gslqr(DesignGslqrArgs),
}

#[derive(Debug, clap::Args)]
struct DesignGslqrArgs {
    /// Distance of the load centroid from the Y1 motor [m].
    #[arg(long, default_value_t = 0.2)]
    l1: f64,
    /// Distance of the load centroid from the Y2 motor [m]; if given, l1 + l2 must equal the
    /// beam length (0.8 m).
    #[arg(long)]
    l2: Option<f64>,
    /// Diagonal of Q, six comma-separated weights.
    #[arg(long, default_value = "500,500,1,1,0.1,0.1")]
    q: String,
    /// Input weight r (R = r I).
    #[arg(long, default_value_t = 0.02)]
    r: f64,
    /// Print JSON (`k`: the 2x6 gain matrix as row-major rows).
    #[arg(long)]
    json: bool,
}

fn main() {
    let cli: Cli = runtime::process::parse_args();
    let code = match cli.command {
        Commands::Run(args) => run(args),
        Commands::Design { law } => exit_code("hil design", design(law)),
        Commands::Reproduce { seed } => exit_code("hil reproduce", reproduce(seed)),
        Commands::Sweep(args) => exit_code("hil sweep", sweep(args)),
        Commands::Test(args) => exit_code("hil test", hiltest::cli::main_with(&args)),
        Commands::TestPeer(args) => exit_code("test-peer", hiltest::peer::run_peer(&args)),
        Commands::Bench { what } => exit_code("hil bench", bench(what)),
        Commands::PlantServer(args) => {
            exit_code("plant-server", plant_server::cli::main_with(args))
        }
        Commands::Controller(args) => exit_code("controller", controllers::cli::main_with(args)),
        Commands::CanBridge(args) => exit_code("can-bridge", can_bridge::cli::main_with(args)),
        Commands::Bridge { to } => exit_code("hil bridge", bridge(to)),
        Commands::Record(args) => exit_code("recorder", recording::recorder::main_with(args)),
        Commands::Inspect(args) => exit_code("hil inspect", recording::inspect::inspect(&args)),
        Commands::Replay(args) => exit_code("hil replay", recording::replay::replay(&args)),
        Commands::Plot(args) => exit_code("hil plot", plot::main_with(&args)),
        Commands::Faults(args) => exit_code("hil faults", faults::run_faults(&args)),
        Commands::WireLayout { json } => exit_code("hil wire-layout", wire_layout(json)),
        Commands::Soak(args) => exit_code("hil soak", faults::run_soak(&args)),
        Commands::FaultsPeer(args) => exit_code("faults-peer", faults::run_peer(&args)),
    };
    std::process::exit(code);
}

fn run(command: launch::RunCommandArgs) -> i32 {
    let args = &command.run;
    let result = launch::resolve_scenario(args).and_then(|scenario| {
        let options = launch::RunOptions {
            timeout_s: args.timeout_s,
            keep_workdir: args.keep_workdir,
            record: command.record.clone(),
            plot: command.plot.clone(),
            display: launch::Display::OnTerminal,
            live: command.live.clone(),
            hil_exe: None,
        };
        launch::run_scenario(&scenario, &options)
    });
    match result {
        Ok(outcome) => outcome.print(args.json, args.keep_workdir),
        Err(e) => exit_code("hil", Err(e)),
    }
}

/// Runs a bridge program next to `hil` with the given arguments and takes its exit code.
fn bridge(to: BridgeCommand) -> anyhow::Result<i32> {
    let BridgeCommand::Zenoh { args } = to;
    let program = runtime::process::own_sibling_executable(
        launch::remote::ZENOH_PROGRAM,
        launch::remote::ZENOH_PROGRAM,
    )?;
    use std::os::unix::process::CommandExt;
    // exec: the bridge takes this process's place (its pid, its signals).
    let error = std::process::Command::new(&program).args(&args).exec();
    Err(anyhow::anyhow!("cannot run {}: {error}", program.display()))
}

fn design(law: DesignCommand) -> anyhow::Result<i32> {
    match law {
        DesignCommand::Gslqr(args) => {
            let request = controllers::gslqr::GslqrDesignRequest {
                l1_m: args.l1,
                l2_m: args.l2,
                q_diag: controllers::gslqr::parse_q_diag(&args.q)?,
                r: args.r,
            };
            let design = controllers::gslqr::design_gslqr_report(
                &models::gantry6::Gantry6Params::table1(),
                &request,
            )?;
            runtime::report::print_table(&design, args.json, |d| d.render_text())?;
        }
    }
    Ok(EXIT_OK)
}

fn wire_layout(json: bool) -> anyhow::Result<i32> {
    runtime::report::print_table(&runtime::wire::layouts(), json, |layouts| {
        let mut out = String::new();
        for l in layouts {
            out.push_str(&format!(
                "{} size {} align {}\n",
                l.type_name, l.size, l.align
            ));
            for (field, offset) in &l.fields {
                out.push_str(&format!("  {offset:>4} {field}\n"));
            }
        }
        out
    })?;
    Ok(EXIT_OK)
}

fn reproduce(seed: ReproduceCommand) -> anyhow::Result<i32> {
    use runtime::report::print_table;
    match seed {
        ReproduceCommand::Seed000 { rate_hz, json } => {
            print_table(&experiments::seed000(rate_hz)?, json, |t| {
                t.render_markdown()
            })?;
        }
        ReproduceCommand::Seed002 { rate_hz, json } => {
            print_table(&experiments::seed002(rate_hz)?, json, |t| {
                t.render_markdown()
            })?;
        }
        ReproduceCommand::Seed003 { rate_hz, json } => {
            print_table(&experiments::seed003(rate_hz)?, json, |t| {
                t.render_markdown()
            })?;
        }
    }
    Ok(EXIT_OK)
}

fn sweep(args: SweepArgs) -> anyhow::Result<i32> {
    use experiments::sweep::{run_sweep, Range, Sampling, SweepConfig};
    let config = SweepConfig {
        model: args.plant,
        laws: args.laws,
        sampling: match args.random {
            Some(n) => Sampling::Random { n, seed: args.seed },
            None => Sampling::Grid {
                levels: args.levels,
            },
        },
        mass: Range::parse(&args.mass)?,
        force_constant: Range::parse(&args.force_constant)?,
        resistance: Range::parse(&args.resistance)?,
        friction_n: Range::parse(&args.friction_n)?,
        duration_s: args.duration_s,
        rate_hz: args.rate_hz,
        workers: args.workers,
        progress: !args.json,
    };
    let summary = run_sweep(&config)?;
    runtime::report::print_table(&summary, args.json, |s| s.render_markdown())?;
    Ok(EXIT_OK)
}

fn bench(what: BenchCommand) -> anyhow::Result<i32> {
    match what {
        BenchCommand::Transport(args) => bench::run_transport(&args),
        BenchCommand::Loop(args) => bench::run_loop(&args),
        BenchCommand::Peer(args) => bench::run_peer(&args),
        BenchCommand::Can(args) => bench::run_can(&args),
        BenchCommand::CanPeer(args) => bench::run_can_peer(&args),
        BenchCommand::Scaling(args) => bench::run_scaling(&args),
        BenchCommand::PayloadPeer(args) => bench::run_payload_peer(&args),
        BenchCommand::Model(args) => bench::run_model(&args),
        BenchCommand::Sdk(args) => bench::run_sdk(&args),
        BenchCommand::Breakdown(args) => bench::run_breakdown(&args),
    }
}

#[cfg(test)]
mod tests {
    use std::path::PathBuf;

    use clap::Parser;
    use launch::ChildCommand;

    use super::*;

    #[test]
    fn every_child_the_launcher_starts_parses_with_this_binarys_command_line() {
        let scenario = Some(PathBuf::from("/tmp/run/scenario.toml"));
        let children = [
            ChildCommand::PlantServer(plant_server::cli::Args {
                scenario: scenario.clone(),
                instance: Some("run-7".to_string()),
                report_json: Some(PathBuf::from("/tmp/run/report.json")),
                json: false,
                expect_recorders: 1,
                expect_monitors: 1,
                expect_pids: vec![4711, 4712],
            }),
            ChildCommand::Controller(controllers::cli::Args {
                scenario: scenario.clone(),
                instance: Some("run-7".to_string()),
                index: 2,
                law: None,
            }),
            ChildCommand::Recorder(recording::recorder::RecordArgs {
                instance: "run-7".to_string(),
                out: PathBuf::from("/tmp/run/recording.mcap"),
                scenario: scenario.clone(),
            }),
            ChildCommand::CanBridge(can_bridge::cli::Args {
                role: can_bridge::cli::Role::Master,
                iface: "vcan3".to_string(),
                instance: "run-7-bus".to_string(),
                scenario: scenario.clone(),
                controller_index: 0,
                log: Some(PathBuf::from("/tmp/run/bus.log")),
                bitrate: 500_000,
                emulate_bitrate: true,
                bus_clock: false,
            }),
            ChildCommand::CanBridge(can_bridge::cli::Args {
                role: can_bridge::cli::Role::DriveSim,
                iface: "vcan0".to_string(),
                instance: "run-7".to_string(),
                scenario: None,
                controller_index: 1,
                log: None,
                bitrate: 1_000_000,
                emulate_bitrate: false,
                bus_clock: true,
            }),
        ];
        for child in children {
            let argv = std::iter::once("hil".to_string()).chain(child.argv());
            let parsed = Cli::try_parse_from(argv).unwrap().command;
            let back = match parsed {
                Commands::PlantServer(args) => ChildCommand::PlantServer(args),
                Commands::Controller(args) => ChildCommand::Controller(args),
                Commands::Record(args) => ChildCommand::Recorder(args),
                Commands::CanBridge(args) => ChildCommand::CanBridge(args),
                other => panic!("{child:?} parsed as {other:?}"),
            };
            assert_eq!(back, child);
        }
    }
}
