//! The baseline of `hil bench loop`: the plant-server's pacing alone, with no IPC and no
//! plant, like cyclictest. Same [`Pacer`] (absolute deadlines, sleep then spin
//! `run.spin_tail_us`), same `apply_rt` settings and CPU as the plant role, and the same
//! miss criterion: a wake-up later than `run.deadline_fraction` of the period is past the
//! moment by which the plant wants the command, so the plant would count a miss.
//!
//! It paces the plant's CPU alone (`roles = [Plant]`), or every CPU of the loop at once
//! (the plant's and each controller's, one thread per role, like cyclictest with a thread
//! per CPU): then a tick counts as missed when the wake-up on any of them was past the
//! deadline, because a loop whose plant or controller is held off its CPU at that moment
//! misses it too.

use runtime::clock::{apply_rt, period_ns, role_cpu, Pacer, Role, RtConfig};
use runtime::stats::{LatencyHistogram, MissRuns};
use serde::Serialize;

/// What the baseline paces, taken from the scenario the loop runs.
#[derive(Debug, Clone)]
pub struct BaselineConfig {
    /// Cycle rate [Hz].
    pub rate_hz: f64,
    /// Number of ticks (the loop's cycle count at this rate).
    pub n_cycles: u64,
    /// `run.spin_tail_us`.
    pub spin_tail_us: u64,
    /// `run.deadline_fraction`.
    pub deadline_fraction: f64,
    /// `run.rt`, applied to each paced thread as to its role.
    pub rt: RtConfig,
    /// The roles whose CPUs are paced, one thread each, on the same ticks.
    pub roles: Vec<Role>,
}

/// One baseline run.
#[derive(Debug, Clone, Serialize)]
pub struct BaselineRow {
    /// Ticks paced.
    pub cycles: u64,
    /// Ticks woken later than `deadline_fraction` of the period (on any paced CPU).
    pub deadline_misses: u64,
    /// `deadline_misses / cycles`.
    pub miss_rate: f64,
    /// Runs of consecutive missed ticks (`runtime::stats::MissRuns`).
    pub miss_runs: u64,
    /// The longest run of missed ticks.
    pub longest_miss_run: u64,
    /// Tick lateness percentiles [ns] (of each tick, the latest wake-up of its threads).
    pub tick_lateness_p50_ns: u64,
    /// 99th percentile [ns].
    pub tick_lateness_p99_ns: u64,
    /// 99.9th percentile [ns].
    pub tick_lateness_p999_ns: u64,
    /// Maximum [ns].
    pub tick_lateness_max_ns: u64,
    /// The CPU of each pacing thread (its role's; `None`: not pinned), plant first.
    pub cpus: Vec<Option<usize>>,
    /// What `apply_rt` could not set, per thread.
    pub rt_warnings: Vec<String>,
}

/// The tick counts as missed when it is later than this [ns] (the plant's command deadline
/// after the tick, `due + deadline_fraction * period`, as plant-server computes it).
pub fn miss_threshold_ns(rate_hz: f64, deadline_fraction: f64) -> u64 {
    (deadline_fraction * period_ns(rate_hz) as f64) as u64
}

/// Counts the ticks later than `threshold_ns` (`runtime::clock::woke_past_deadline`, the
/// plant's criterion for its `late_tick_misses`).
pub fn count_misses(lateness_ns: impl IntoIterator<Item = i64>, threshold_ns: u64) -> u64 {
    lateness_ns
        .into_iter()
        .filter(|&late| runtime::clock::woke_past_deadline(late, threshold_ns))
        .count() as u64
}

/// Paces `config.n_cycles` ticks on one thread per role (SCHED_FIFO and affinity are per
/// thread, so the bench process and the children it starts later keep theirs), every
/// thread on the same absolute ticks.
pub fn run_baseline(config: &BaselineConfig) -> anyhow::Result<BaselineRow> {
    anyhow::ensure!(
        !config.roles.is_empty(),
        "a baseline paces at least one role"
    );
    // Far enough ahead for every thread to start and apply its settings.
    let start_ns = runtime::clock::monotonic_ns() + 20_000_000;
    let threads = config
        .roles
        .iter()
        .enumerate()
        .map(|(i, &role)| {
            let config = config.clone();
            std::thread::Builder::new()
                .name(format!("bench-baseline-{i}"))
                .spawn(move || pace(&config, role, start_ns))
                .map_err(|e| anyhow::anyhow!("cannot start the baseline thread: {e}"))
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    let paced = threads
        .into_iter()
        .map(|t| {
            t.join()
                .map_err(|_| anyhow::anyhow!("a baseline thread panicked"))
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    if config.rt.mlockall {
        // Process-wide, so only once every thread is done. SAFETY: munlockall takes no
        // arguments; the loop that follows locks its own memory.
        unsafe { libc::munlockall() };
    }
    Ok(combine(config, paced))
}

/// What one pacing thread saw.
struct Paced {
    /// Lateness of each tick [ns].
    lateness_ns: Vec<i64>,
    cpu: Option<usize>,
    rt_warnings: Vec<String>,
}

fn pace(config: &BaselineConfig, role: Role, start_ns: u64) -> Paced {
    let rt_warnings = apply_rt(&config.rt, role);
    let mut lateness_ns = Vec::with_capacity(config.n_cycles as usize);
    let mut pacer = Pacer::new(
        start_ns,
        period_ns(config.rate_hz),
        config.spin_tail_us * 1000,
    );
    for _ in 0..config.n_cycles {
        let (_, late_ns) = pacer.wait_next();
        lateness_ns.push(late_ns);
    }
    Paced {
        lateness_ns,
        cpu: role_cpu(&config.rt, role),
        rt_warnings,
    }
}

/// Each tick's lateness is the latest of its threads'; a tick is missed when that is past
/// the deadline.
fn combine(config: &BaselineConfig, paced: Vec<Paced>) -> BaselineRow {
    let threshold_ns = miss_threshold_ns(config.rate_hz, config.deadline_fraction);
    let ticks = (0..config.n_cycles as usize).map(|k| {
        paced
            .iter()
            .map(|p| p.lateness_ns[k])
            .max()
            .expect("at least one thread")
    });
    let mut lateness = LatencyHistogram::new();
    let mut deadline_misses = 0u64;
    let mut runs = MissRuns::default();
    for late_ns in ticks {
        lateness.record(late_ns);
        let missed = count_misses([late_ns], threshold_ns);
        deadline_misses += missed;
        runs.record(missed > 0);
    }
    let summary = lateness.summary();
    BaselineRow {
        cycles: config.n_cycles,
        deadline_misses,
        miss_rate: deadline_misses as f64 / config.n_cycles.max(1) as f64,
        miss_runs: runs.runs(),
        longest_miss_run: runs.longest(),
        tick_lateness_p50_ns: summary.p50,
        tick_lateness_p99_ns: summary.p99,
        tick_lateness_p999_ns: summary.p999,
        tick_lateness_max_ns: summary.max,
        cpus: paced.iter().map(|p| p.cpu).collect(),
        rt_warnings: paced.into_iter().flat_map(|p| p.rt_warnings).collect(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_tick_counts_as_missed_only_past_the_plants_command_deadline() {
        // 10 kHz, deadline_fraction 0.8: the plant wants the command 80 us after the tick.
        let threshold = miss_threshold_ns(10_000.0, 0.8);
        assert_eq!(threshold, 80_000);
        assert_eq!(
            count_misses([0, 79_999, 80_000, 80_001, 500_000], threshold),
            2
        );
    }

    #[test]
    fn baseline_paces_every_tick_and_reports_the_plants_cpu() {
        let config = BaselineConfig {
            rate_hz: 1000.0,
            n_cycles: 20,
            spin_tail_us: 40,
            deadline_fraction: 0.8,
            rt: RtConfig {
                pin: false,
                ..RtConfig::default()
            },
            roles: vec![Role::Plant],
        };
        let row = run_baseline(&config).unwrap();
        assert_eq!(row.cycles, 20);
        assert!(row.deadline_misses <= 20);
        assert_eq!(row.cpus, vec![None]);
        assert!(row.tick_lateness_p50_ns <= row.tick_lateness_max_ns);
    }

    #[test]
    fn a_tick_of_several_cpus_is_as_late_as_its_latest_wake_up() {
        let config = BaselineConfig {
            rate_hz: 10_000.0,
            n_cycles: 4,
            spin_tail_us: 40,
            deadline_fraction: 0.8,
            rt: RtConfig::default(),
            roles: vec![Role::Plant, Role::Controller(0)],
        };
        let paced = |lateness_ns: Vec<i64>, cpu| Paced {
            lateness_ns,
            cpu: Some(cpu),
            rt_warnings: vec![format!("cpu {cpu}")],
        };
        // Tick 1 is late on the plant's CPU, tick 2 on the controller's, tick 3 on both.
        let row = combine(
            &config,
            vec![
                paced(vec![100, 90_000, 200, 85_000], 0),
                paced(vec![300, 100, 120_000, 81_000], 1),
            ],
        );
        assert_eq!(row.deadline_misses, 3);
        assert_eq!(row.miss_rate, 0.75);
        assert_eq!((row.miss_runs, row.longest_miss_run), (1, 3));
        assert_eq!(row.cpus, vec![Some(0), Some(1)]);
        assert_eq!(row.rt_warnings, vec!["cpu 0", "cpu 1"]);
        assert!(row.tick_lateness_max_ns >= 119_000, "{row:?}");
        assert!(row.tick_lateness_p50_ns >= 80_000, "{row:?}");
    }

    #[test]
    fn two_threads_pace_the_same_ticks_each_on_its_roles_cpu() {
        let config = BaselineConfig {
            rate_hz: 2000.0,
            n_cycles: 50,
            spin_tail_us: 40,
            deadline_fraction: 0.8,
            rt: RtConfig::default(),
            roles: vec![Role::Plant, Role::Controller(0)],
        };
        let row = run_baseline(&config).unwrap();
        assert_eq!(row.cycles, 50);
        let expected: Vec<Option<usize>> = [Role::Plant, Role::Controller(0)]
            .iter()
            .map(|&role| role_cpu(&config.rt, role))
            .collect();
        assert_eq!(row.cpus, expected);
    }
}
