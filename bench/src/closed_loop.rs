//! `hil bench loop`: the full closed loop (plant-server and controller processes, as
//! `hil run` starts them) in realtime mode at several rates, plus lockstep throughput.
//!
//! Per rate it prints, in the style of cyclictest, how many cycles were answered
//! (`samples N/N, lost L`), the deadline-miss rate, tick lateness and round-trip
//! percentiles, and finally the highest rate whose miss rate stayed below 1e-4.

use anyhow::Context;
use runtime::report::RunReport;
use runtime::scenario::Mode;
use serde::Serialize;

use crate::harness::table::{us, MarkdownTable};
use launch::{resolve_scenario, run_scenario, RunArgs, RunOptions};

/// A miss rate below this counts as holding the rate.
const MAX_MISS_RATE: f64 = 1e-4;

/// `hil bench loop` arguments.
#[derive(Debug, Clone, clap::Args)]
pub struct LoopArgs {
    /// Realtime cycle rates to run [Hz], comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "1000,5000,10000,20000")]
    pub rates_hz: Vec<f64>,
    /// Simulated (and wall-clock) duration of each realtime run [s].
    #[arg(long, default_value_t = 2.0)]
    pub duration_s: f64,
    /// Print JSON (`rows` per realtime rate, `lockstep_cycles_per_s`, `max_rate_hz`).
    #[arg(long)]
    pub json: bool,
}

/// One realtime rate.
#[derive(Debug, Clone, Serialize)]
struct LoopRow {
    rate_hz: f64,
    cycles: u64,
    /// Cycles whose round trip was measured (a command answered the sample).
    samples: u64,
    /// Cycles without a measured round trip.
    lost: u64,
    deadline_misses: u64,
    late_commands: u64,
    miss_rate: f64,
    tick_lateness_p50_ns: u64,
    tick_lateness_p99_ns: u64,
    tick_lateness_p999_ns: u64,
    tick_lateness_max_ns: u64,
    round_trip_p50_ns: u64,
    round_trip_p99_ns: u64,
    round_trip_p999_ns: u64,
    round_trip_max_ns: u64,
    fault: Option<String>,
}

#[derive(Debug, Clone, Serialize)]
struct LoopTable {
    duration_s: f64,
    rows: Vec<LoopRow>,
    /// Highest measured rate with a miss rate below 1e-4 and no fault.
    max_rate_hz: Option<f64>,
    lockstep_rate_hz: f64,
    lockstep_cycles: u64,
    lockstep_cycles_per_s: f64,
}

fn run_once(mode: Mode, rate_hz: Option<f64>, duration_s: f64) -> anyhow::Result<RunReport> {
    let args = RunArgs {
        scenario: None,
        plant: None,
        controller: None,
        rate_hz,
        duration_s: Some(duration_s),
        mode: Some(mode),
        load_position_m: None,
        instance: None,
        timeout_s: None,
        json: false,
        keep_workdir: false,
        attach: Vec::new(),
        remote: Vec::new(),
        zenoh_listen: Vec::new(),
        zenoh_connect: Vec::new(),
    };
    let scenario = resolve_scenario(&args)?;
    run_scenario(&scenario, &RunOptions::benchmark())?.into_report()
}

/// `hil bench loop`.
pub fn run_loop(args: &LoopArgs) -> anyhow::Result<i32> {
    let mut rows = Vec::new();
    for &rate_hz in &args.rates_hz {
        if !args.json {
            eprintln!(
                "hil bench loop: realtime {rate_hz} Hz for {} s",
                args.duration_s
            );
        }
        let report = run_once(Mode::Realtime, Some(rate_hz), args.duration_s)
            .with_context(|| format!("realtime run at {rate_hz} Hz"))?;
        let (rtt, late) = (report.round_trip_ns, report.tick_lateness_ns);
        rows.push(LoopRow {
            rate_hz,
            cycles: report.cycles,
            samples: rtt.count,
            lost: report.cycles.saturating_sub(rtt.count),
            deadline_misses: report.deadline_misses,
            late_commands: report.late_commands,
            miss_rate: report.deadline_misses as f64 / report.cycles.max(1) as f64,
            tick_lateness_p50_ns: late.p50,
            tick_lateness_p99_ns: late.p99,
            tick_lateness_p999_ns: late.p999,
            tick_lateness_max_ns: late.max,
            round_trip_p50_ns: rtt.p50,
            round_trip_p99_ns: rtt.p99,
            round_trip_p999_ns: rtt.p999,
            round_trip_max_ns: rtt.max,
            fault: report.fault.clone(),
        });
    }
    if !args.json {
        eprintln!(
            "hil bench loop: lockstep for {} s simulated",
            args.duration_s
        );
    }
    let lockstep = run_once(Mode::Lockstep, None, args.duration_s).context("lockstep run")?;
    let max_rate_hz = rows
        .iter()
        .filter(|r| r.fault.is_none() && r.cycles > 0 && r.miss_rate < MAX_MISS_RATE)
        .map(|r| r.rate_hz)
        .reduce(f64::max);
    let table = LoopTable {
        duration_s: args.duration_s,
        rows,
        max_rate_hz,
        lockstep_rate_hz: lockstep.rate_hz,
        lockstep_cycles: lockstep.cycles,
        lockstep_cycles_per_s: lockstep.cycles_per_s,
    };
    runtime::report::print_table(&table, args.json, render)?;
    Ok(0)
}

fn render(table: &LoopTable) -> String {
    let mut out = format!(
        "Closed loop (default scenario, realtime, {} s per rate; us)\n\n",
        table.duration_s
    );
    for row in &table.rows {
        out.push_str(&format!(
            "{:>6.0} Hz: samples {}/{}, lost {}, deadline misses {} (rate {:.1e}){}\n",
            row.rate_hz,
            row.samples,
            row.cycles,
            row.lost,
            row.deadline_misses,
            row.miss_rate,
            row.fault
                .as_ref()
                .map_or(String::new(), |f| format!(", FAULT: {f}"))
        ));
    }
    let mut rates = MarkdownTable::new(&[
        "rate Hz",
        "miss rate",
        "late cmds",
        "lateness p50",
        "p99",
        "p99.9",
        "max",
        "round trip p50",
        "p99",
        "p99.9",
        "max",
    ]);
    for row in &table.rows {
        rates.row([
            format!("{:.0}", row.rate_hz),
            format!("{:.1e}", row.miss_rate),
            row.late_commands.to_string(),
            us(row.tick_lateness_p50_ns),
            us(row.tick_lateness_p99_ns),
            us(row.tick_lateness_p999_ns),
            us(row.tick_lateness_max_ns),
            us(row.round_trip_p50_ns),
            us(row.round_trip_p99_ns),
            us(row.round_trip_p999_ns),
            us(row.round_trip_max_ns),
        ]);
    }
    out.push('\n');
    out.push_str(&rates.into_text());
    out.push_str(&format!(
        "\nhighest rate with miss rate < {MAX_MISS_RATE:.0e}: {}\n",
        table
            .max_rate_hz
            .map_or("none".to_string(), |r| format!("{r:.0} Hz"))
    ));
    out.push_str(&format!(
        "lockstep at {:.0} Hz: {} cycles, {:.0} cycles/s\n",
        table.lockstep_rate_hz, table.lockstep_cycles, table.lockstep_cycles_per_s
    ));
    out
}
