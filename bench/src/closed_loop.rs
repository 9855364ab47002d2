//! `hil bench loop`: the full closed loop (plant-server and controller processes, as
//! `hil run` starts them) in realtime mode at several rates, plus lockstep throughput.
//!
//! Per rate it paces the same number of ticks with the plant's pacing alone (the
//! baseline, `baseline.rs`: no IPC, no plant, like cyclictest), the same on every CPU of the
//! loop, and runs the loop, in rounds (`--rounds`) whose order turns, so that all three see
//! the same machine as it changes; the tables pool the rounds and list each. It prints, in
//! the style of cyclictest, how many cycles were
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
/// Longest realtime run per rate and round [s]: a baseline at 20 kHz keeps 96 MB per CPU.
const MAX_DURATION_S: f64 = 600.0;
/// Most rounds per rate.
const MAX_ROUNDS: usize = 100;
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
    /// Rounds per rate: each round runs the baseline, the baseline on the loop's CPUs and
    /// the loop once, in an order that turns from round to round; the tables pool the
    /// rounds (miss counts summed) and list each round's ratio.
    #[arg(long, default_value_t = 3)]
    pub rounds: usize,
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

/// One realtime rate, its rounds pooled: counts and rates are sums over the rounds;
/// lateness and round-trip percentiles are the median of the rounds' (maxima the largest).
#[derive(Debug, Clone, Serialize)]
struct LoopRow {
    rate_hz: f64,
    /// Cycles on the clock (`RunReport::timed_cycles`), all rounds.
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
    /// The first fault of a round, with the round.
    fault: Option<String>,
    /// The plant's pacing alone at this rate, its rounds pooled like the loop's.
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
    /// Each round on its own.
    rounds: Vec<RoundRow>,
}

/// One round of a rate: the miss rates of its three runs.
#[derive(Debug, Clone, Serialize)]
struct RoundRow {
    miss_rate: f64,
    baseline_miss_rate: f64,
    baseline_loop_cpus_miss_rate: f64,
    /// Loop / baseline; `None` when the baseline missed nothing.
    miss_rate_ratio: Option<f64>,
    /// Loop / baseline on the loop's CPUs; `None` when it missed nothing.
    loop_cpus_miss_rate_ratio: Option<f64>,
}

#[derive(Debug, Clone, Serialize)]
struct LoopTable {
    duration_s: f64,
    /// Rounds per rate (`--rounds`).
    rounds: usize,
    /// What the machine offers for real-time runs.
    rt_check: runtime::clock::RtAvailability,
    /// `/proc/loadavg` before the first and after the last run.
    load_average_start: String,
    load_average_end: String,
    /// CPU the plant (and the baseline) is pinned to.
    plant_cpu: Option<usize>,
    /// `run.rt.fifo_priority` of the plant and the baseline.
    fifo_priority: Option<i32>,
    /// The controller's wait strategy in the realtime runs, as resolved on this machine
    /// (with the rates of each when `auto` resolves differently between them).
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
    if !(args.duration_s.is_finite() && args.duration_s > 0.0 && args.duration_s <= MAX_DURATION_S)
    {
        anyhow::bail!(
            "--duration-s: must be a positive number of seconds, at most {MAX_DURATION_S} \
             (got {}; the baseline keeps every tick's lateness, 8 bytes per tick and CPU)",
            args.duration_s
        );
    }
    if !(1..=MAX_ROUNDS).contains(&args.rounds) {
        anyhow::bail!("--rounds: must be 1 to {MAX_ROUNDS} (got {})", args.rounds);
    }
    Ok(())
}

/// Loop / baseline miss rates: `None` when the baseline missed nothing (then the loop meets
/// the target only by missing nothing either).
fn miss_ratio(loop_rate: f64, baseline_rate: f64) -> (Option<f64>, bool) {
    let ratio = (baseline_rate > 0.0).then(|| loop_rate / baseline_rate);
    (ratio, loop_rate <= MAX_MISS_RATIO * baseline_rate)
}

/// The median of `values` ([`median`]; `0` for none), for percentiles pooled over rounds.
fn median_u64(values: impl IntoIterator<Item = u64>) -> u64 {
    let mut values: Vec<f64> = values.into_iter().map(|v| v as f64).collect();
    // Nanoseconds are exact in an f64; the median of none (NaN) casts to 0.
    median(&mut values) as u64
}

/// The rounds of a baseline as one row: counts summed, the longest run the longest,
/// percentiles the median of the rounds' (the maximum the largest), each warning once.
fn pool_baseline(rounds: &[BaselineRow]) -> BaselineRow {
    let cycles: u64 = rounds.iter().map(|r| r.cycles).sum();
    let deadline_misses: u64 = rounds.iter().map(|r| r.deadline_misses).sum();
    let mut rt_warnings: Vec<String> = Vec::new();
    for warning in rounds.iter().flat_map(|r| &r.rt_warnings) {
        if !rt_warnings.contains(warning) {
            rt_warnings.push(warning.clone());
        }
    }
    BaselineRow {
        cycles,
        deadline_misses,
        miss_rate: deadline_misses as f64 / cycles.max(1) as f64,
        miss_runs: rounds.iter().map(|r| r.miss_runs).sum(),
        longest_miss_run: rounds.iter().map(|r| r.longest_miss_run).max().unwrap_or(0),
        tick_lateness_p50_ns: median_u64(rounds.iter().map(|r| r.tick_lateness_p50_ns)),
        tick_lateness_p99_ns: median_u64(rounds.iter().map(|r| r.tick_lateness_p99_ns)),
        tick_lateness_p999_ns: median_u64(rounds.iter().map(|r| r.tick_lateness_p999_ns)),
        tick_lateness_max_ns: rounds
            .iter()
            .map(|r| r.tick_lateness_max_ns)
            .max()
            .unwrap_or(0),
        cpus: rounds.first().map(|r| r.cpus.clone()).unwrap_or_default(),
        rt_warnings,
    }
}

/// Percentiles of several rounds: the median of the rounds' (the maximum the largest).
struct Pooled {
    p50: u64,
    p99: u64,
    p999: u64,
    max: u64,
}

impl Pooled {
    fn of<'a>(rounds: impl Iterator<Item = &'a runtime::stats::Percentiles>) -> Self {
        let rounds: Vec<_> = rounds.collect();
        let median =
            |f: fn(&runtime::stats::Percentiles) -> u64| median_u64(rounds.iter().map(|p| f(p)));
        Self {
            p50: median(|p| p.p50),
            p99: median(|p| p.p99),
            p999: median(|p| p.p999),
            max: rounds.iter().map(|p| p.max).max().unwrap_or(0),
        }
    }
}

/// A rate's row from its rounds (the three lists are as long as each other).
fn loop_row(rate_hz: f64, runs: RateRuns) -> LoopRow {
    let reports = &runs.loops;
    let rounds: Vec<RoundRow> = reports
        .iter()
        .zip(&runs.baseline)
        .zip(&runs.baseline_loop_cpus)
        .map(|((report, base), base_all)| {
            let miss_rate = report.deadline_misses as f64 / report.timed_cycles().max(1) as f64;
            RoundRow {
                miss_rate,
                baseline_miss_rate: base.miss_rate,
                baseline_loop_cpus_miss_rate: base_all.miss_rate,
                miss_rate_ratio: miss_ratio(miss_rate, base.miss_rate).0,
                loop_cpus_miss_rate_ratio: miss_ratio(miss_rate, base_all.miss_rate).0,
            }
        })
        .collect();
    let sum = |f: fn(&RunReport) -> u64| reports.iter().map(f).sum::<u64>();
    let timed = sum(RunReport::timed_cycles);
    let samples = sum(|r| r.round_trip_ns.count);
    let deadline_misses = sum(|r| r.deadline_misses);
    let late_tick_misses = sum(|r| r.late_tick_misses);
    let per_cycle = |n: u64| n as f64 / timed.max(1) as f64;
    let miss_rate = per_cycle(deadline_misses);
    let late = Pooled::of(reports.iter().map(|r| &r.tick_lateness_ns));
    let rtt = Pooled::of(reports.iter().map(|r| &r.round_trip_ns));
    let baseline = pool_baseline(&runs.baseline);
    let baseline_loop_cpus = pool_baseline(&runs.baseline_loop_cpus);
    let (miss_rate_ratio, meets_miss_ratio) = miss_ratio(miss_rate, baseline.miss_rate);
    let (loop_cpus_miss_rate_ratio, meets_loop_cpus_miss_ratio) =
        miss_ratio(miss_rate, baseline_loop_cpus.miss_rate);
    LoopRow {
        rate_hz,
        cycles: timed,
        samples,
        lost: timed.saturating_sub(samples),
        deadline_misses,
        late_tick_misses,
        late_commands: sum(|r| r.late_commands),
        miss_rate,
        miss_runs: sum(|r| r.miss_runs),
        longest_miss_run: reports
            .iter()
            .map(|r| r.longest_miss_run)
            .max()
            .unwrap_or(0),
        late_tick_miss_rate: per_cycle(late_tick_misses),
        answer_miss_rate: per_cycle(deadline_misses - late_tick_misses),
        tick_lateness_p50_ns: late.p50,
        tick_lateness_p99_ns: late.p99,
        tick_lateness_p999_ns: late.p999,
        tick_lateness_max_ns: late.max,
        round_trip_p50_ns: rtt.p50,
        round_trip_p99_ns: rtt.p99,
        round_trip_p999_ns: rtt.p999,
        round_trip_max_ns: rtt.max,
        fault: reports
            .iter()
            .enumerate()
            .find_map(|(i, r)| r.fault.as_ref().map(|f| format!("round {}: {f}", i + 1))),
        miss_rate_ratio,
        meets_miss_ratio,
        tick_lateness_p999_ratio: late.p999 as f64 / baseline.tick_lateness_p999_ns.max(1) as f64,
        baseline,
        baseline_loop_cpus,
        loop_cpus_miss_rate_ratio,
        meets_loop_cpus_miss_ratio,
        rounds,
    }
}

/// The three runs of a rate, in the order of round `round` (rotated, so that over three
/// rounds each takes each place once and none always follows the same one).
fn round_order(round: usize) -> [RunKind; 3] {
    let kinds = [RunKind::Baseline, RunKind::BaselineLoopCpus, RunKind::Loop];
    core::array::from_fn(|i| kinds[(i + round) % 3])
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum RunKind {
    Baseline,
    BaselineLoopCpus,
    Loop,
}

/// What the rounds of one rate measured.
#[derive(Default)]
struct RateRuns {
    baseline: Vec<BaselineRow>,
    baseline_loop_cpus: Vec<BaselineRow>,
    loops: Vec<RunReport>,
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
    let mut controller_wait: Vec<(String, Vec<f64>)> = Vec::new();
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
        // `auto` may resolve differently per rate (under SCHED_FIFO with RT throttling).
        let wait = scenario
            .controller_wait(0, runtime::clock::online_cpus())
            .to_string();
        match controller_wait.iter_mut().find(|(w, _)| *w == wait) {
            Some((_, rates)) => rates.push(rate_hz),
            None => controller_wait.push((wait, vec![rate_hz])),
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
        let loop_roles: Vec<Role> = std::iter::once(Role::Plant)
            .chain((0..scenario.controllers.len()).map(Role::Controller))
            .collect();
        let mut runs = RateRuns::default();
        for round in 0..args.rounds {
            for kind in round_order(round) {
                let what = match kind {
                    RunKind::Baseline => "baseline (pacing alone)".to_string(),
                    RunKind::BaselineLoopCpus => format!(
                        "baseline on every CPU of the loop ({} threads)",
                        loop_roles.len()
                    ),
                    RunKind::Loop => "realtime".to_string(),
                };
                if !args.json {
                    eprintln!(
                        "hil bench loop: round {} of {}: {what} {rate_hz} Hz for {} s",
                        round + 1,
                        args.rounds,
                        args.duration_s
                    );
                }
                let context = || format!("{what} at {rate_hz} Hz, round {}", round + 1);
                match kind {
                    RunKind::Baseline => runs
                        .baseline
                        .push(baseline_of(vec![Role::Plant]).with_context(context)?),
                    RunKind::BaselineLoopCpus => runs
                        .baseline_loop_cpus
                        .push(baseline_of(loop_roles.clone()).with_context(context)?),
                    RunKind::Loop => runs.loops.push(run_once(&scenario).with_context(context)?),
                }
            }
        }
        let row = loop_row(rate_hz, runs);
        if !args.json {
            for warning in row
                .baseline
                .rt_warnings
                .iter()
                .chain(&row.baseline_loop_cpus.rt_warnings)
            {
                eprintln!("hil bench loop: baseline: warning: {warning}");
            }
        }
        rows.push(row);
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
        rounds: args.rounds,
        rt_check,
        load_average_start,
        load_average_end: load_average(),
        plant_cpu: runtime::clock::role_cpu(&plant_rt, runtime::clock::Role::Plant),
        fifo_priority: plant_rt.fifo_priority,
        controller_wait: wait_text(&controller_wait),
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
        "Closed loop (default scenario, realtime, {} round{} of {} s per rate; us). Each \
         round runs the loop and both baselines once, in an order that turns from round to \
         round; the tables pool the rounds: counts summed, percentiles the median of the \
         rounds' (max the largest)\n\n",
        table.rounds,
        if table.rounds == 1 { "" } else { "s" },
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
    if table.rounds > 1 {
        out.push_str("\nEach round (miss rates; ratio: loop / baseline)\n\n");
        let mut each = MarkdownTable::new(&[
            "rate Hz",
            "round",
            "loop",
            "baseline",
            "ratio",
            "baseline loop CPUs",
            "ratio",
        ]);
        for row in &table.rows {
            for (i, round) in row.rounds.iter().enumerate() {
                each.row([
                    format!("{:.0}", row.rate_hz),
                    (i + 1).to_string(),
                    format!("{:.1e}", round.miss_rate),
                    format!("{:.1e}", round.baseline_miss_rate),
                    ratio_text(round.miss_rate_ratio, round.miss_rate),
                    format!("{:.1e}", round.baseline_loop_cpus_miss_rate),
                    ratio_text(round.loop_cpus_miss_rate_ratio, round.miss_rate),
                ]);
            }
        }
        out.push_str(&each.into_text());
    }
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

/// The controller's wait strategies and the rates each was resolved for, e.g.
/// `predictive:150:300 at 1000, 5000 Hz; predictive:40:300 at 10000, 20000 Hz` (one alone:
/// just its name).
fn wait_text(waits: &[(String, Vec<f64>)]) -> String {
    match waits {
        [(wait, _)] => wait.clone(),
        _ => waits
            .iter()
            .map(|(wait, rates)| {
                let rates: Vec<String> = rates.iter().map(|r| format!("{r:.0}")).collect();
                format!("{wait} at {} Hz", rates.join(", "))
            })
            .collect::<Vec<_>>()
            .join("; "),
    }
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
            rounds: 3,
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
        let error = validate(&args(vec![1000.0], 601.0))
            .unwrap_err()
            .to_string();
        assert!(error.starts_with("--duration-s"), "{error}");
        for rounds in [0, 101] {
            let mut bad_rounds = args(vec![1000.0], 2.0);
            bad_rounds.rounds = rounds;
            let error = validate(&bad_rounds).unwrap_err().to_string();
            assert!(error.starts_with("--rounds"), "{error}");
        }
    }

    #[test]
    fn the_wait_is_named_with_its_rates_only_when_it_differs_between_them() {
        let one = vec![("predictive:150:300".to_string(), vec![1000.0, 5000.0])];
        assert_eq!(wait_text(&one), "predictive:150:300");
        let two = vec![
            ("predictive:150:300".to_string(), vec![1000.0, 5000.0]),
            ("predictive:40:300".to_string(), vec![10000.0]),
        ];
        assert_eq!(
            wait_text(&two),
            "predictive:150:300 at 1000, 5000 Hz; predictive:40:300 at 10000 Hz"
        );
    }

    #[test]
    fn over_three_rounds_each_run_takes_each_place_once() {
        let orders: Vec<[RunKind; 3]> = (0..3).map(round_order).collect();
        for place in 0..3 {
            let mut kinds: Vec<RunKind> = orders.iter().map(|o| o[place]).collect();
            kinds.dedup();
            assert_eq!(kinds.len(), 3, "{orders:?}");
        }
        for order in &orders {
            for kind in [RunKind::Baseline, RunKind::BaselineLoopCpus, RunKind::Loop] {
                assert!(order.contains(&kind), "{order:?}");
            }
        }
        assert_eq!(round_order(3), round_order(0));
    }

    fn baseline_row(cycles: u64, misses: u64, runs: u64, longest: u64, p999: u64) -> BaselineRow {
        BaselineRow {
            cycles,
            deadline_misses: misses,
            miss_rate: misses as f64 / cycles as f64,
            miss_runs: runs,
            longest_miss_run: longest,
            tick_lateness_p50_ns: 100,
            tick_lateness_p99_ns: 1_000,
            tick_lateness_p999_ns: p999,
            tick_lateness_max_ns: 10 * p999,
            cpus: vec![Some(0), Some(1)],
            rt_warnings: vec!["no SCHED_FIFO".to_string()],
        }
    }

    #[test]
    fn pooled_rounds_sum_their_counts_and_take_the_median_percentile() {
        let pooled = pool_baseline(&[
            baseline_row(1000, 0, 0, 0, 5_000),
            baseline_row(1000, 30, 2, 25, 90_000),
            baseline_row(1000, 6, 3, 2, 20_000),
        ]);
        assert_eq!((pooled.cycles, pooled.deadline_misses), (3000, 36));
        assert!((pooled.miss_rate - 0.012).abs() < 1e-12);
        assert_eq!((pooled.miss_runs, pooled.longest_miss_run), (5, 25));
        assert_eq!(pooled.tick_lateness_p999_ns, 20_000);
        assert_eq!(pooled.tick_lateness_max_ns, 900_000);
        assert_eq!(
            pooled.rt_warnings,
            vec!["no SCHED_FIFO"],
            "each warning once"
        );
        assert_eq!(median_u64([4, 1, 3, 2]), 2);
        assert_eq!(median_u64([]), 0);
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
