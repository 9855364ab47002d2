//! `hil bench sdk`: the closed-loop round trip of a controller written with each SDK (the
//! PD examples in Rust, C and Python) next to the built-in controller, in one run, in
//! lockstep (the exchange as fast as it goes) and in realtime at 1 kHz.
//!
//! Each row is a `hil run` of the default plant (gantry6, 10 kHz) with the controller
//! replaced; the figures are the plant's round-trip percentiles (sample publish to the
//! command's arrival), so they include the controller's compute time and its language's
//! overhead in taking the sample and publishing the command.

use std::path::PathBuf;

use anyhow::{bail, Context};
use runtime::report::RunReport;
use runtime::scenario::{Mode, Scenario};
use serde::Serialize;

use crate::harness::table::{load_average, us, MarkdownTable};
use launch::{run_scenario, RunOptions};

/// `hil bench sdk` arguments.
#[derive(Debug, Clone, clap::Args)]
pub struct SdkArgs {
    /// Lockstep cycles per row.
    #[arg(long, default_value_t = 20_000)]
    pub cycles: u64,
    /// Realtime seconds per row (at 1 kHz); 0 skips the realtime rows.
    #[arg(long, default_value_t = 3.0)]
    pub realtime_s: f64,
    /// The Rust example (`cargo build --release -p pd-controller`); next to `hil` by default.
    #[arg(long)]
    pub rust: Option<PathBuf>,
    /// The C example (built as examples/c/pd_controller.c says); next to `hil` by default.
    #[arg(long)]
    pub c: Option<PathBuf>,
    /// The Python with the SDK installed (`pip install ./sdk/python`); `python3` with
    /// `sdk/python` on its path by default.
    #[arg(long)]
    pub python: Option<PathBuf>,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
}

/// One controller in one mode.
#[derive(Debug, Clone, Serialize)]
struct SdkRow {
    controller: String,
    mode: String,
    cycles: u64,
    answered: u64,
    deadline_misses: u64,
    cycles_per_s: f64,
    round_trip_p50_ns: u64,
    round_trip_p99_ns: u64,
    round_trip_p999_ns: u64,
    compute_p50_ns: u64,
}

#[derive(Debug, Clone, Serialize)]
struct SdkTable {
    load_average: String,
    rows: Vec<SdkRow>,
}

/// A user's controller program: its command line and extra environment.
struct Program {
    command: Vec<String>,
    env: Vec<(String, String)>,
}

/// The controllers of the table: name, and the program (none: the built-in controller).
fn controllers(args: &SdkArgs) -> anyhow::Result<Vec<(String, Option<Program>)>> {
    let exe_dir = std::env::current_exe()
        .context("cannot find the hil executable")?
        .parent()
        .map(PathBuf::from)
        .unwrap_or_default();
    let found = |given: &Option<PathBuf>, name: &str, how: &str| -> anyhow::Result<String> {
        let path = given.clone().unwrap_or_else(|| exe_dir.join(name));
        if !path.exists() {
            bail!(
                "{} does not exist: build it with `{how}` or pass its path",
                path.display()
            );
        }
        Ok(path.display().to_string())
    };
    let rust = found(
        &args.rust,
        "pd-controller",
        "cargo build --release -p pd-controller",
    )?;
    let c = found(
        &args.c,
        "pd_controller_c",
        "the cc line in examples/c/pd_controller.c",
    )?;
    let python = args
        .python
        .as_ref()
        .map_or("python3".to_string(), |p| p.display().to_string());
    // The repository's SDK first on the path (an installed one is the same code).
    let python_env = vec![("PYTHONPATH".to_string(), "sdk/python".to_string())];
    Ok(vec![
        ("built-in (gslqr)".to_string(), None),
        (
            "Rust SDK (PD)".to_string(),
            Some(Program {
                command: vec![rust],
                env: Vec::new(),
            }),
        ),
        (
            "C API (PD)".to_string(),
            Some(Program {
                command: vec![c],
                env: Vec::new(),
            }),
        ),
        (
            "Python SDK (PD)".to_string(),
            Some(Program {
                command: vec![python, "examples/python/pd_controller.py".to_string()],
                env: python_env,
            }),
        ),
    ])
}

fn run_row(
    name: &str,
    external: &Option<Program>,
    mode: Mode,
    rate_hz: f64,
    duration_s: f64,
) -> anyhow::Result<SdkRow> {
    let mut scenario = Scenario::default_scenario();
    scenario.run.mode = mode;
    scenario.run.rate_hz = rate_hz;
    scenario.run.duration_s = duration_s;
    if let Some(program) = external {
        let c = &mut scenario.controllers[0];
        c.law = runtime::scenario::EXTERNAL_LAW.to_string();
        c.params = toml::Table::new();
        c.command = program.command.clone();
        c.env = program.env.iter().cloned().collect();
    }
    scenario.validate("hil bench sdk")?;
    let report: RunReport = run_scenario(&scenario, &RunOptions::benchmark())
        .and_then(|o| o.into_report())
        .with_context(|| format!("{name}, {mode}"))?;
    Ok(SdkRow {
        controller: name.to_string(),
        mode: mode.to_string(),
        cycles: report.cycles,
        answered: report.round_trip_ns.count,
        deadline_misses: report.deadline_misses,
        cycles_per_s: report.cycles_per_s,
        round_trip_p50_ns: report.round_trip_ns.p50,
        round_trip_p99_ns: report.round_trip_ns.p99,
        round_trip_p999_ns: report.round_trip_ns.p999,
        compute_p50_ns: report.compute_ns.p50,
    })
}

/// `hil bench sdk`.
pub fn run_sdk(args: &SdkArgs) -> anyhow::Result<i32> {
    if args.cycles == 0 || args.cycles > 100_000_000 {
        bail!("--cycles must be in 1..=100000000 (got {})", args.cycles);
    }
    if !(args.realtime_s.is_finite() && (0.0..=3600.0).contains(&args.realtime_s)) {
        bail!(
            "--realtime-s must be in [0, 3600] (got {})",
            args.realtime_s
        );
    }
    let controllers = controllers(args)?;
    let load = load_average();
    let mut rows = Vec::new();
    for (name, external) in &controllers {
        if !args.json {
            eprintln!("bench sdk: {name}, lockstep ...");
        }
        rows.push(run_row(
            name,
            external,
            Mode::Lockstep,
            10_000.0,
            args.cycles as f64 / 10_000.0,
        )?);
    }
    if args.realtime_s > 0.0 {
        for (name, external) in &controllers {
            if !args.json {
                eprintln!("bench sdk: {name}, realtime 1 kHz ...");
            }
            rows.push(run_row(
                name,
                external,
                Mode::Realtime,
                1_000.0,
                args.realtime_s,
            )?);
        }
    }
    let table = SdkTable {
        load_average: load,
        rows,
    };
    runtime::report::print_table(&table, args.json, render)?;
    Ok(runtime::process::EXIT_OK)
}

fn render(table: &SdkTable) -> String {
    let mut out = format!(
        "Controllers of each SDK in the loop (gantry6; round trip sample publish -> command \
         arrival, us; load average {})\n\n",
        table.load_average
    );
    let mut t = MarkdownTable::new(&[
        "controller",
        "mode",
        "answered",
        "misses",
        "cycles/s",
        "p50",
        "p99",
        "p99.9",
        "compute p50",
    ]);
    for r in &table.rows {
        t.row([
            r.controller.clone(),
            r.mode.clone(),
            format!("{}/{}", r.answered, r.cycles),
            r.deadline_misses.to_string(),
            format!("{:.0}", r.cycles_per_s),
            us(r.round_trip_p50_ns),
            us(r.round_trip_p99_ns),
            us(r.round_trip_p999_ns),
            us(r.compute_p50_ns),
        ]);
    }
    out.push_str(&t.into_text());
    out
}
