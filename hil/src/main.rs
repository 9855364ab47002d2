//! `hil`: the gantry-hil launcher. A thin main over the launcher module and the crates'
//! command-line entry points.

mod bench;
mod inspect;
mod launcher;
mod plot;
mod progress;
mod record;
mod reproduce;

use clap::{Parser, Subcommand};

/// gantry-hil: shared-memory hardware-in-the-loop runtime for dual-drive gantry stages.
#[derive(Debug, Parser)]
#[command(name = "hil", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Commands,
}

#[derive(Debug, Subcommand)]
enum Commands {
    /// Run a scenario: plant-server and controller processes, then print the report.
    Run(launcher::RunCommandArgs),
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
    /// Benchmarks that print tables.
    Bench {
        #[command(subcommand)]
        what: BenchCommand,
    },
    /// Record an instance's samples, commands and telemetry to an MCAP file.
    Record(record::RecordArgs),
    /// Summarize a recording: duration, messages, sequence gaps, deadline misses, latency.
    Inspect(inspect::InspectArgs),
    /// Draw a recording as PNG figures: positions, synchronization error, voltages,
    /// currents, latency histogram, tick lateness.
    Plot(plot::PlotArgs),
    /// Re-run the plant of a lockstep recording on its commands and check it reproduces the
    /// recorded samples bit for bit.
    Replay(inspect::ReplayArgs),
    /// The plant-server process (started by `hil run`).
    #[command(name = "plant-server")]
    PlantServer(plant_server::cli::Args),
    /// A controller process (started by `hil run`).
    Controller(controllers::cli::Args),
    /// A CAN bus bridge: `--role drive-sim` (the plant's drives as CiA 402 nodes) or
    /// `--role master` (CANopen master for a controller process).
    #[command(name = "can-bridge")]
    CanBridge(can_bridge::cli::Args),
}

#[derive(Debug, Subcommand)]
enum ReproduceCommand {
    /// Seed 000 Tables 2 and 3: max |y1 - y2| of gslqr, thrust-allocation and gslqr-ff on the
    /// step command (34), load near Y1 and near Y2.
    Seed000 {
        /// Cycle rate [Hz].
        #[arg(long, default_value_t = 10_000.0)]
        rate_hz: f64,
        /// Print JSON (`rows`: load, l1_m, law, max_sync_error_mm, ...).
        #[arg(long)]
        json: bool,
    },
    /// Seed 002: flatness-based control in successive loops on hgantry12 tracking a set of
    /// setpoints: max tracking errors of the 12 states and peak voltages.
    Seed002 {
        /// Cycle rate [Hz].
        #[arg(long, default_value_t = 10_000.0)]
        rate_hz: f64,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
    /// Seed 003 Tables 4, 5 and eq. (42): cross-talk and SAC of the static (K0, K1) and the
    /// estimated dynamic (K2) decoupling on stage3, and the K2 estimates.
    Seed003 {
        /// Cycle rate [Hz]; the seed uses 0.2 ms steps.
        #[arg(long, default_value_t = 5_000.0)]
        rate_hz: f64,
        /// Print JSON (`methods`: method, sac, cross_talk; `estimates`: tau2, tau1, ...).
        #[arg(long)]
        json: bool,
    },
}

#[derive(Debug, Subcommand)]
enum BenchCommand {
    /// ns per RK4 step of each plant model.
    Model {
        /// Steps per model.
        #[arg(long, default_value_t = 200_000)]
        steps: u32,
    },
    /// Round trip of a Sample and a Command between two processes over each transport.
    Transport(bench::TransportArgs),
    /// The closed loop at several realtime rates, and lockstep throughput.
    Loop(bench::LoopArgs),
    /// Round trip of a CANopen bus cycle over SocketCAN (SYNC to the last TPDO, and the
    /// full cycle) next to the shared-memory round trip, in one run.
    Can(bench::CanArgs),
    /// Round trip and CPU against the number of controller processes and the payload size.
    Scaling(bench::ScalingArgs),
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
    let cli = Cli::parse();
    let code = match cli.command {
        Commands::Run(args) => run(args),
        Commands::Design { law } => design(law),
        Commands::Reproduce { seed } => exit_code("hil reproduce", reproduce(seed)),
        Commands::Bench { what } => exit_code("hil bench", bench(what)),
        Commands::PlantServer(args) => {
            exit_code("plant-server", plant_server::cli::main_with(args))
        }
        Commands::Controller(args) => exit_code("controller", controllers::cli::main_with(args)),
        Commands::CanBridge(args) => exit_code("can-bridge", can_bridge::cli::main_with(args)),
        Commands::Record(args) => exit_code("recorder", record::main_with(args)),
        Commands::Inspect(args) => exit_code("hil inspect", inspect::inspect(&args)),
        Commands::Replay(args) => exit_code("hil replay", inspect::replay(&args)),
        Commands::Plot(args) => exit_code("hil plot", plot::main_with(&args)),
    };
    std::process::exit(code);
}

fn exit_code(role: &str, result: anyhow::Result<i32>) -> i32 {
    match result {
        Ok(code) => code,
        Err(e) => {
            eprintln!("{role}: error: {}", runtime::describe_error(e.as_ref()));
            2
        }
    }
}

fn run(command: launcher::RunCommandArgs) -> i32 {
    let args = command.run;
    let result = launcher::resolve_scenario(&args).and_then(|scenario| {
        launcher::run_scenario_recorded(
            &scenario,
            args.timeout_s,
            args.keep_workdir,
            command.record.as_deref(),
            command.plot.as_deref(),
        )
    });
    match result {
        Ok(outcome) => {
            if args.json {
                match serde_json::to_string_pretty(&outcome.report) {
                    Ok(json) => println!("{json}"),
                    Err(e) => {
                        eprintln!("hil: error: {e}");
                        return 1;
                    }
                }
            } else {
                print!("{}", outcome.report.render_text());
            }
            if args.keep_workdir {
                eprintln!(
                    "hil: working directory kept at {}",
                    outcome.workdir.display()
                );
            }
            if let Some(plots) = outcome.plots {
                match plots {
                    Ok(plots) => plots
                        .lines()
                        .iter()
                        .for_each(|l| eprintln!("hil: plot: {l}")),
                    Err(e) => {
                        eprintln!("hil: error: {}", runtime::describe_error(e.as_ref()));
                        return 1;
                    }
                }
            }
            if outcome.report.fault.is_some() {
                3
            } else {
                0
            }
        }
        Err(e) => {
            eprintln!("hil: error: {}", runtime::describe_error(e.as_ref()));
            1
        }
    }
}

fn design(law: DesignCommand) -> i32 {
    match law {
        DesignCommand::Gslqr(args) => match design_gslqr(&args) {
            Ok(()) => 0,
            Err(e) => {
                eprintln!(
                    "hil design gslqr: error: {}",
                    runtime::describe_error(e.as_ref())
                );
                1
            }
        },
    }
}

fn design_gslqr(args: &DesignGslqrArgs) -> anyhow::Result<()> {
    let q_diag = controllers::gslqr::parse_q_diag(&args.q)?;
    let request = controllers::gslqr::GslqrDesignRequest {
        l1_m: args.l1,
        l2_m: args.l2,
        q_diag,
        r: args.r,
    };
    let design = controllers::gslqr::design_gslqr_report(
        &models::gantry6::Gantry6Params::table1(),
        &request,
    )?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&design)?);
    } else {
        println!(
            "GSLQR gain K (u = -K eps), gantry6, l1 = {:.4} m, l2 = {:.4} m, Q = diag({:?}), R = {} I",
            design.l1_m, design.l2_m, design.q_diag, design.r
        );
        println!("state order: {}", design.state.join(", "));
        for (drive_idx, row) in design.k.iter().enumerate() {
            let cells: Vec<String> = row.iter().map(|v| format!("{v:>12.4}")).collect();
            println!("  u{} : {}", drive_idx + 1, cells.join(" "));
        }
        println!("closed-loop poles (1/s):");
        for [re, im] in &design.closed_loop_poles {
            println!("  {re:>12.3} {im:+12.3}i");
        }
        println!(
            "relative CARE residual: {:.2e}",
            design.care_relative_residual
        );
    }
    Ok(())
}

/// Prints a command's result: as pretty JSON with `--json`, else as `render` makes it.
pub(crate) fn print_table<T: serde::Serialize>(
    table: &T,
    json: bool,
    render: impl FnOnce(&T) -> String,
) -> anyhow::Result<()> {
    if json {
        println!("{}", serde_json::to_string_pretty(table)?);
    } else {
        print!("{}", render(table));
    }
    Ok(())
}

fn reproduce(seed: ReproduceCommand) -> anyhow::Result<i32> {
    match seed {
        ReproduceCommand::Seed000 { rate_hz, json } => {
            print_table(&reproduce::seed000(rate_hz)?, json, |t| t.render_markdown())?;
        }
        ReproduceCommand::Seed002 { rate_hz, json } => {
            print_table(&reproduce::seed002(rate_hz)?, json, |t| t.render_markdown())?;
        }
        ReproduceCommand::Seed003 { rate_hz, json } => {
            print_table(&reproduce::seed003(rate_hz)?, json, |t| t.render_markdown())?;
        }
    }
    Ok(0)
}

fn bench(what: BenchCommand) -> anyhow::Result<i32> {
    match what {
        BenchCommand::Transport(args) => return bench::run_transport(&args),
        BenchCommand::Loop(args) => return bench::run_loop(&args),
        BenchCommand::Peer(args) => return bench::run_peer(&args),
        BenchCommand::Can(args) => return bench::run_can(&args),
        BenchCommand::CanPeer(args) => return bench::run_can_peer(&args),
        BenchCommand::Scaling(args) => return bench::run_scaling(&args),
        BenchCommand::PayloadPeer(args) => return bench::run_payload_peer(&args),
        BenchCommand::Model { steps } => {
            println!("| model | ns per RK4 step | % of a core at 20 kHz x 4 substeps |");
            println!("| --- | --- | --- |");
            for model in models::MODEL_NAMES {
                let ns = models::bench_ns_per_step(model, steps)?;
                println!(
                    "| {model} | {ns:.1} | {:.2} |",
                    ns * 4.0 * 20_000.0 / 1e9 * 100.0
                );
            }
        }
    }
    Ok(0)
}
