//! `hil bench loop`: the full closed loop (plant-server and controller processes, as
//! `hil run` starts them) in realtime mode at several rates, plus lockstep throughput.
//!
//! Per rate it first paces the same number of ticks with the plant's pacing alone (the
//! baseline, `baseline.rs`: no IPC, no plant, like cyclictest), then runs the loop, so both
//! see the same machine. It prints, in the style of cyclictest, how many cycles were
//! answered (`samples N/N, lost L`), the deadline-miss rate, tick lateness and round-trip
//! percentiles, the loop's miss rate and lateness next to the baseline's with their ratio,
//! and finally the highest rate whose miss rate stayed below 1e-4. It starts with
//! `runtime::clock::check_rt`: what the machine offers for real-time runs.

use anyhow::Context;
use runtime::clock::Role;
use runtime::report::RunReport;
use runtime::scenario::Mode;
use serde::Serialize;

use crate::baseline::{run_baseline, BaselineConfig, BaselineRow};
use crate::harness::table::{load_average, us, MarkdownTable};
use launch::{resolve_scenario, run_scenario, Display, RunArgs, RunOptions};

/// A miss rate below this counts as holding the rate.
const MAX_MISS_RATE: f64 = 1e-4;
/// The loop meets its target when its miss rate is at most this many times the baseline's.
const MAX_MISS_RATIO: f64 = 1.2;

/// `hil bench loop` arguments.
#[derive(Debug, Clone, clap::Args)]
pub struct LoopArgs {
    /// Realtime cycle rates to run [Hz], comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "1000,5000,10000,20000")]
    pub rates_hz: Vec<f64>,
    /// Simulated (and wall-clock) duration of each realtime run [s].
    #[arg(long, default_value_t = 2.0)]
    pub duration_s: f64,
    /// The controller's wait strategy in the realtime runs (`run.controller_wait`: `auto`,
    /// `spin`, `block`, `spin-then-block[:US]`, `predictive[:GUARD_US[:SPIN_US]]`); the default
    /// scenario's (`auto`) if absent.
    #[arg(long, value_parser = runtime::scenario::ControllerWait::parse)]
    pub controller_wait: Option<runtime::scenario::ControllerWait>,
    /// SCHED_FIFO priority (1..=99) of the plant, the controller and the baseline in the
    /// realtime runs (`run.rt.fifo_priority`); the normal scheduler if absent.
    #[arg(long, value_parser = clap::value_parser!(i32).range(1..=99))]
    pub fifo_priority: Option<i32>,
    /// Pairs of lockstep runs without and with the progress display, alternating, that
    /// measure what the display costs (0: not measured).
    #[arg(long, default_value_t = 5)]
    pub display_pairs: usize,
    /// Simulated duration of each of those lockstep runs [s] (60 s is 600 000 cycles at the
    /// default 10 kHz, about 2 s of wall time here).
    #[arg(long, default_value_t = 60.0)]
    pub display_duration_s: f64,
    /// Print JSON (`rows` per realtime rate with its `baseline` and `miss_rate_ratio`,
    /// `rt_check`, `lockstep_cycles_per_s`, `max_rate_hz`, `display`).
    #[arg(long)]
    pub json: bool,
}

/// What the progress display costs the lockstep rate, from pairs of runs without and with
/// it, alternating (so a drift of the machine's load hits both alike).
#[derive(Debug, Clone, Serialize)]
struct DisplayCost {
    /// Cycles per run.
    cycles: u64,
    /// Lockstep cycles/s of each run without the display.
    without_cycles_per_s: Vec<f64>,
    /// Lockstep cycles/s of each run with the display (drawn into a discarding terminal).
    with_cycles_per_s: Vec<f64>,
    /// Median over the pairs of 1 - with / without [%].
    median_cost_percent: f64,
    /// The goal: a cost below this [%].
    goal_percent: f64,
}

/// The display may cost at most this much of the lockstep rate [%].
const DISPLAY_COST_GOAL_PERCENT: f64 = 2.0;

fn median(values: &mut [f64]) -> f64 {
    values.sort_by(f64::total_cmp);
    let n = values.len();
    if n == 0 {
        f64::NAN
    } else if n % 2 == 1 {
        values[n / 2]
    } else {
        0.5 * (values[n / 2 - 1] + values[n / 2])
    }
}

/// Runs `pairs` pairs of lockstep runs, without then with the progress display.
fn measure_display_cost(pairs: usize, duration_s: f64, quiet: bool) -> anyhow::Result<DisplayCost> {
    let scenario = scenario_for(Mode::Lockstep, None, duration_s)?;
    let mut without = Vec::with_capacity(pairs);
    let mut with = Vec::with_capacity(pairs);
    for pair in 0..pairs {
        if !quiet {
            eprintln!(
                "hil bench loop: progress display cost, pair {} of {pairs}",
                pair + 1
            );
        }
        for (display, into) in [
            (Display::Never, &mut without),
            (Display::Discarded, &mut with),
        ] {
            let options = RunOptions {
                display,
                ..RunOptions::benchmark()
            };
            let report = run_scenario(&scenario, &options)?.into_report()?;
            if let Some(fault) = &report.fault {
                anyhow::bail!("lockstep run (display {display:?}) ended with a fault: {fault}");
            }
            into.push(report.cycles_per_s);
        }
    }
    let mut costs: Vec<f64> = without
        .iter()
        .zip(&with)
        .map(|(off, on)| 100.0 * (1.0 - on / off))
        .collect();
    Ok(DisplayCost {
        cycles: scenario.n_cycles(),
        median_cost_percent: median(&mut costs),
        without_cycles_per_s: without,
        with_cycles_per_s: with,
        goal_percent: DISPLAY_COST_GOAL_PERCENT,
    })
}

/// One realtime rate.
#[derive(Debug, Clone, Serialize)]
struct LoopRow {
    rate_hz: f64,
    /// Cycles on the clock (`RunReport::timed_cycles`).
    cycles: u64,
    /// Cycles whose round trip was measured (a command answered the sample).
    samples: u64,
    /// Cycles without a measured round trip.
    lost: u64,
    deadline_misses: u64,
    /// Of the misses, those whose tick woke after the command deadline (the timer's, by the
    /// baseline's criterion: `RunReport::late_tick_misses`).
    late_tick_misses: u64,
    late_commands: u64,
    miss_rate: f64,
    /// Runs of consecutive misses (`RunReport::miss_runs`) and the longest.
    miss_runs: u64,
    longest_miss_run: u64,
    /// `late_tick_misses` per cycle: the loop's wake-ups as the baseline counts its own.
    late_tick_miss_rate: f64,
    /// The other misses per cycle: the plant woke in time and the command came late (IPC,
    /// the controller, or its CPU taken).
    answer_miss_rate: f64,
    tick_lateness_p50_ns: u64,
    tick_lateness_p99_ns: u64,
    tick_lateness_p999_ns: u64,
    tick_lateness_max_ns: u64,
    round_trip_p50_ns: u64,
    round_trip_p99_ns: u64,
    round_trip_p999_ns: u64,
    round_trip_max_ns: u64,
    fault: Option<String>,
    /// The plant's pacing alone at this rate, measured just before the loop.
    baseline: BaselineRow,
    /// Loop miss rate / baseline miss rate; `None` when the baseline missed nothing.
    miss_rate_ratio: Option<f64>,
    /// Loop miss rate at most [`MAX_MISS_RATIO`] times the baseline's.
    meets_miss_ratio: bool,
    /// Loop tick lateness p99.9 / baseline p99.9.
    tick_lateness_p999_ratio: f64,
    /// The same pacing on every CPU of the loop at once (the plant's and each
    /// controller's, one thread each), measured between the plant-CPU baseline and the
    /// loop: a tick is missed when any of them woke past the deadline.
    baseline_loop_cpus: BaselineRow,
    /// Loop miss rate / `baseline_loop_cpus` miss rate; `None` when it missed nothing.
    loop_cpus_miss_rate_ratio: Option<f64>,
    /// Loop miss rate at most [`MAX_MISS_RATIO`] times `baseline_loop_cpus`'.
    meets_loop_cpus_miss_ratio: bool,
}

#[derive(Debug, Clone, Serialize)]
struct LoopTable {
    duration_s: f64,
    /// What the machine offers for real-time runs.
    rt_check: runtime::clock::RtAvailability,
    /// `/proc/loadavg` before the first and after the last run.
    load_average_start: String,
    load_average_end: String,
    /// CPU the plant (and the baseline) is pinned to.
    plant_cpu: Option<usize>,
    /// `run.rt.fifo_priority` of the plant and the baseline.
    fifo_priority: Option<i32>,
    /// The controller's wait strategy in the realtime runs, as resolved on this machine.
    controller_wait: String,
    max_miss_ratio: f64,
    rows: Vec<LoopRow>,
    /// Highest measured rate with a miss rate below 1e-4 and no fault.
    max_rate_hz: Option<f64>,
    lockstep_rate_hz: f64,
    lockstep_cycles: u64,
    lockstep_cycles_per_s: f64,
    /// What the progress display costs the lockstep rate (`--display-pairs 0`: `None`).
    display: Option<DisplayCost>,
}

fn scenario_for(
    mode: Mode,
    rate_hz: Option<f64>,
    duration_s: f64,
) -> anyhow::Result<runtime::scenario::Scenario> {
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
    resolve_scenario(&args)
}

fn run_once(scenario: &runtime::scenario::Scenario) -> anyhow::Result<RunReport> {
    run_scenario(scenario, &RunOptions::benchmark())?.into_report()
}

/// Checks the flags before anything runs.
fn validate(args: &LoopArgs) -> anyhow::Result<()> {
    if args.rates_hz.is_empty() {
        anyhow::bail!("--rates-hz: give at least one rate");
    }
    if let Some(bad) = args
        .rates_hz
        .iter()
        .find(|r| !(r.is_finite() && **r > 0.0 && **r <= 1e6))
    {
        anyhow::bail!("--rates-hz: every rate must be in (0, 1000000] Hz (got {bad})");
    }
    if !(args.display_duration_s.is_finite() && args.display_duration_s > 0.0) {
        anyhow::bail!(
            "--display-duration-s: must be a positive number of seconds (got {})",
            args.display_duration_s
        );
    }
    if !(args.duration_s.is_finite() && args.duration_s > 0.0) {
        anyhow::bail!(
            "--duration-s: must be a positive number of seconds (got {})",
            args.duration_s
        );
    }
    Ok(())
}

/// Loop / baseline miss rates: `None` when the baseline missed nothing (then the loop meets
/// the target only by missing nothing either).
fn miss_ratio(loop_rate: f64, baseline_rate: f64) -> (Option<f64>, bool) {
    let ratio = (baseline_rate > 0.0).then(|| loop_rate / baseline_rate);
    (ratio, loop_rate <= MAX_MISS_RATIO * baseline_rate)
}

/// `hil bench loop`.
pub fn run_loop(args: &LoopArgs) -> anyhow::Result<i32> {
    validate(args)?;
    let rt_check = runtime::clock::check_rt();
    let load_average_start = load_average();
    if !args.json {
        eprintln!("hil bench loop: rt check: {}", rt_check.summary_line());
        if let Some(warning) = rt_check.warning() {
            eprintln!("hil bench loop: warning: {warning}");
        }
        eprintln!("hil bench loop: load average {load_average_start}");
    }
    let mut rows = Vec::new();
    let mut plant_rt = None;
    let mut controller_wait = None;
    for &rate_hz in &args.rates_hz {
        let mut scenario = scenario_for(Mode::Realtime, Some(rate_hz), args.duration_s)
            .with_context(|| format!("scenario at {rate_hz} Hz"))?;
        if let Some(wait) = args.controller_wait {
            scenario.run.controller_wait = wait;
        }
        if let Some(priority) = args.fifo_priority {
            scenario.run.rt.fifo_priority = Some(priority);
        }
        let run = &scenario.run;
        plant_rt.get_or_insert_with(|| run.rt.clone());
        controller_wait.get_or_insert_with(|| {
            scenario
                .controller_wait(0, runtime::clock::online_cpus())
                .to_string()
        });
        if !args.json {
            eprintln!(
                "hil bench loop: baseline (pacing alone) {rate_hz} Hz for {} s",
                args.duration_s
            );
        }
        let baseline_of = |roles: Vec<Role>| {
            run_baseline(&BaselineConfig {
                rate_hz,
                n_cycles: scenario.n_cycles(),
                spin_tail_us: run.spin_tail_us,
                deadline_fraction: run.deadline_fraction,
                rt: run.rt.clone(),
                roles,
            })
        };
        let baseline =
            baseline_of(vec![Role::Plant]).with_context(|| format!("baseline at {rate_hz} Hz"))?;
        let loop_roles: Vec<Role> = std::iter::once(Role::Plant)
            .chain((0..scenario.controllers.len()).map(Role::Controller))
            .collect();
        if !args.json {
            eprintln!(
                "hil bench loop: baseline on every CPU of the loop ({} threads) {rate_hz} Hz \
                 for {} s",
                loop_roles.len(),
                args.duration_s
            );
        }
        let baseline_loop_cpus = baseline_of(loop_roles)
            .with_context(|| format!("baseline on the loop's CPUs at {rate_hz} Hz"))?;
        if !args.json {
            for warning in &baseline.rt_warnings {
                eprintln!("hil bench loop: baseline: warning: {warning}");
            }
            eprintln!(
                "hil bench loop: realtime {rate_hz} Hz for {} s",
                args.duration_s
            );
        }
        let report =
            run_once(&scenario).with_context(|| format!("realtime run at {rate_hz} Hz"))?;
        let (rtt, late) = (report.round_trip_ns, report.tick_lateness_ns);
        let timed = report.timed_cycles();
        let per_cycle = |n: u64| n as f64 / timed.max(1) as f64;
        let miss_rate = per_cycle(report.deadline_misses);
        let (miss_rate_ratio, meets_miss_ratio) = miss_ratio(miss_rate, baseline.miss_rate);
        let (loop_cpus_miss_rate_ratio, meets_loop_cpus_miss_ratio) =
            miss_ratio(miss_rate, baseline_loop_cpus.miss_rate);
        rows.push(LoopRow {
            rate_hz,
            cycles: timed,
            samples: rtt.count,
            lost: timed.saturating_sub(rtt.count),
            deadline_misses: report.deadline_misses,
            late_tick_misses: report.late_tick_misses,
            late_commands: report.late_commands,
            miss_rate,
            miss_runs: report.miss_runs,
            longest_miss_run: report.longest_miss_run,
            late_tick_miss_rate: per_cycle(report.late_tick_misses),
            answer_miss_rate: per_cycle(report.deadline_misses - report.late_tick_misses),
            tick_lateness_p50_ns: late.p50,
            tick_lateness_p99_ns: late.p99,
            tick_lateness_p999_ns: late.p999,
            tick_lateness_max_ns: late.max,
            round_trip_p50_ns: rtt.p50,
            round_trip_p99_ns: rtt.p99,
            round_trip_p999_ns: rtt.p999,
            round_trip_max_ns: rtt.max,
            fault: report.fault.clone(),
            miss_rate_ratio,
            meets_miss_ratio,
            tick_lateness_p999_ratio: late.p999 as f64
                / baseline.tick_lateness_p999_ns.max(1) as f64,
            baseline,
            baseline_loop_cpus,
            loop_cpus_miss_rate_ratio,
            meets_loop_cpus_miss_ratio,
        });
    }
    if !args.json {
        eprintln!(
            "hil bench loop: lockstep for {} s simulated",
            args.duration_s
        );
    }
    let lockstep = scenario_for(Mode::Lockstep, None, args.duration_s)
        .and_then(|scenario| run_once(&scenario))
        .context("lockstep run")?;
    let display = (args.display_pairs > 0)
        .then(|| measure_display_cost(args.display_pairs, args.display_duration_s, args.json))
        .transpose()
        .context("progress display cost")?;
    let plant_rt = plant_rt.unwrap_or_default();
    let max_rate_hz = rows
        .iter()
        .filter(|r| r.fault.is_none() && r.cycles > 0 && r.miss_rate < MAX_MISS_RATE)
        .map(|r| r.rate_hz)
        .reduce(f64::max);
    let table = LoopTable {
        duration_s: args.duration_s,
        rt_check,
        load_average_start,
        load_average_end: load_average(),
        plant_cpu: runtime::clock::role_cpu(&plant_rt, runtime::clock::Role::Plant),
        fifo_priority: plant_rt.fifo_priority,
        controller_wait: controller_wait.unwrap_or_default(),
        max_miss_ratio: MAX_MISS_RATIO,
        rows,
        max_rate_hz,
        lockstep_rate_hz: lockstep.rate_hz,
        lockstep_cycles: lockstep.cycles,
        lockstep_cycles_per_s: lockstep.cycles_per_s,
        display,
    };
    runtime::report::print_table(&table, args.json, render)?;
    Ok(0)
}

fn render(table: &LoopTable) -> String {
    let mut out = format!(
        "Closed loop (default scenario, realtime, {} s per rate; us)\n\n",
        table.duration_s
    );
    out.push_str(&format!(
        "rt check: {}\nplant and baseline: CPU {}, {}; controller wait {}; load average {} at \
         start, {} at end\n\n",
        table.rt_check.summary_line(),
        table
            .plant_cpu
            .map_or("not pinned".to_string(), |c| c.to_string()),
        table
            .fifo_priority
            .map_or("normal scheduler".to_string(), |p| format!(
                "SCHED_FIFO {p}"
            )),
        table.controller_wait,
        table.load_average_start,
        table.load_average_end
    ));
    for row in &table.rows {
        out.push_str(&format!(
            "{:>6.0} Hz: samples {}/{}, lost {}, deadline misses {} (rate {:.1e}; {} woken past the deadline){}\n",
            row.rate_hz,
            row.samples,
            row.cycles,
            row.lost,
            row.deadline_misses,
            row.miss_rate,
            row.late_tick_misses,
            row.fault
                .as_ref()
                .map_or(String::new(), |f| format!(", FAULT: {f}"))
        ));
    }
    let mut rates = MarkdownTable::new(&[
        "rate Hz",
        "miss rate",
        "miss runs (longest)",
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
            runs_text(row.miss_runs, row.longest_miss_run),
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
        "\nLoop against the baseline (the plant's pacing alone, same run; loop / baseline; \
         target: miss rate at most {}x the baseline's). The loop's misses split in two: \
         `tick late`, the plant woke after the command deadline (what the baseline counts, \
         so the machine's timer as the loop's load leaves it), and `answer late`, the plant \
         woke in time and the command did not (IPC, the controller, its CPU taken)\n\n",
        table.max_miss_ratio
    ));
    let mut against = MarkdownTable::new(&[
        "rate Hz",
        "miss rate loop",
        "tick late",
        "answer late",
        "baseline",
        "baseline runs (longest)",
        "ratio",
        "meets",
        "lateness p50",
        "p99",
        "p99.9",
        "max",
        "p99.9 ratio",
    ]);
    for row in &table.rows {
        let base = &row.baseline;
        against.row([
            format!("{:.0}", row.rate_hz),
            format!("{:.1e}", row.miss_rate),
            format!("{:.1e}", row.late_tick_miss_rate),
            format!("{:.1e}", row.answer_miss_rate),
            format!("{:.1e}", base.miss_rate),
            runs_text(base.miss_runs, base.longest_miss_run),
            ratio_text(row.miss_rate_ratio, row.miss_rate),
            yes_no(row.meets_miss_ratio),
            pair_us(row.tick_lateness_p50_ns, base.tick_lateness_p50_ns),
            pair_us(row.tick_lateness_p99_ns, base.tick_lateness_p99_ns),
            pair_us(row.tick_lateness_p999_ns, base.tick_lateness_p999_ns),
            pair_us(row.tick_lateness_max_ns, base.tick_lateness_max_ns),
            format!("{:.2}", row.tick_lateness_p999_ratio),
        ]);
    }
    out.push_str(&against.into_text());
    out.push_str(
        "\nLoop against the baseline on every CPU of the loop (the same pacing on the plant's \
         and each controller's CPU at once, one thread each, same run; a tick is missed when \
         any of them woke past the deadline, as the loop misses it when its plant or a \
         controller is held off its CPU)\n\n",
    );
    let mut against_all = MarkdownTable::new(&[
        "rate Hz",
        "miss rate loop",
        "baseline loop CPUs",
        "runs (longest)",
        "CPUs",
        "ratio",
        "meets",
        "lateness p99.9",
        "max",
    ]);
    for row in &table.rows {
        let base = &row.baseline_loop_cpus;
        against_all.row([
            format!("{:.0}", row.rate_hz),
            format!("{:.1e}", row.miss_rate),
            format!("{:.1e}", base.miss_rate),
            runs_text(base.miss_runs, base.longest_miss_run),
            base.cpus
                .iter()
                .map(|c| c.map_or("-".to_string(), |c| c.to_string()))
                .collect::<Vec<_>>()
                .join(","),
            ratio_text(row.loop_cpus_miss_rate_ratio, row.miss_rate),
            yes_no(row.meets_loop_cpus_miss_ratio),
            pair_us(row.tick_lateness_p999_ns, base.tick_lateness_p999_ns),
            pair_us(row.tick_lateness_max_ns, base.tick_lateness_max_ns),
        ]);
    }
    out.push_str(&against_all.into_text());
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
    if let Some(d) = &table.display {
        let list = |v: &[f64]| {
            v.iter()
                .map(|r| format!("{r:.0}"))
                .collect::<Vec<_>>()
                .join(", ")
        };
        out.push_str(&format!(
            "progress display: {} pairs of lockstep runs ({} cycles each, alternating), \
             cycles/s without [{}], with [{}]; cost {:.1} % (median of the pairs; goal below \
             {} %: {})\n",
            d.with_cycles_per_s.len(),
            d.cycles,
            list(&d.without_cycles_per_s),
            list(&d.with_cycles_per_s),
            d.median_cost_percent,
            d.goal_percent,
            if d.median_cost_percent < d.goal_percent {
                "met"
            } else {
                "NOT met"
            }
        ));
    }
    out
}

/// Runs of consecutive misses and the longest, e.g. `12 (40)`.
fn runs_text(runs: u64, longest: u64) -> String {
    format!("{runs} ({longest})")
}

/// `loop / baseline` in microseconds.
fn pair_us(loop_ns: u64, baseline_ns: u64) -> String {
    format!("{} / {}", us(loop_ns), us(baseline_ns))
}

/// A loop / baseline miss-rate ratio for the tables.
fn ratio_text(ratio: Option<f64>, loop_miss_rate: f64) -> String {
    match ratio {
        Some(r) => format!("{r:.2}"),
        None if loop_miss_rate == 0.0 => "- (both 0)".to_string(),
        None => "inf (baseline 0)".to_string(),
    }
}

fn yes_no(yes: bool) -> String {
    if yes { "yes" } else { "no" }.to_string()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn args(rates_hz: Vec<f64>, duration_s: f64) -> LoopArgs {
        LoopArgs {
            rates_hz,
            duration_s,
            controller_wait: None,
            fifo_priority: None,
            display_pairs: 0,
            display_duration_s: 1.0,
            json: false,
        }
    }

    #[test]
    fn bad_rates_and_durations_are_refused_naming_the_flag() {
        for bad in [vec![], vec![1000.0, 0.0], vec![f64::NAN], vec![-5.0]] {
            let error = validate(&args(bad, 2.0)).unwrap_err().to_string();
            assert!(error.starts_with("--rates-hz"), "{error}");
        }
        let error = validate(&args(vec![1000.0], 0.0)).unwrap_err().to_string();
        assert!(error.starts_with("--duration-s"), "{error}");
        assert!(validate(&args(vec![1000.0, 20000.0], 2.0)).is_ok());
        let mut bad_display = args(vec![1000.0], 2.0);
        bad_display.display_duration_s = f64::INFINITY;
        let error = validate(&bad_display).unwrap_err().to_string();
        assert!(error.starts_with("--display-duration-s"), "{error}");
    }

    #[test]
    fn the_median_of_an_even_count_is_the_mean_of_the_middle_two() {
        assert_eq!(median(&mut [3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(&mut [4.0, 1.0, 3.0, 2.0]), 2.5);
        assert!(median(&mut []).is_nan());
    }

    #[test]
    fn loop_meets_the_target_only_within_1_2_times_the_baseline_miss_rate() {
        assert!(miss_ratio(0.0119, 0.01).1);
        assert!(!miss_ratio(0.0121, 0.01).1);
        let (ratio, meets) = miss_ratio(0.05, 0.01);
        assert!(!meets && (ratio.unwrap() - 5.0).abs() < 1e-9);
        // The baseline missed nothing: only a loop that missed nothing meets the target.
        assert_eq!(miss_ratio(0.0, 0.0), (None, true));
        assert_eq!(miss_ratio(1e-4, 0.0), (None, false));
    }
}
