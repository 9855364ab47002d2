//! The baseline of `hil bench loop`: the plant-server's pacing alone, with no IPC and no
//! plant, like cyclictest. Same [`Pacer`] (absolute deadlines, sleep then spin
//! `run.spin_tail_us`), same `apply_rt` settings and CPU as the plant role, and the same
//! miss criterion: a wake-up later than `run.deadline_fraction` of the period is past the
//! moment by which the plant wants the command, so the plant would count a miss.

use runtime::clock::{apply_rt, period_ns, role_cpu, Pacer, Role, RtConfig};
use runtime::stats::LatencyHistogram;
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
    /// `run.rt`, applied as to the plant.
    pub rt: RtConfig,
}

/// One baseline run.
#[derive(Debug, Clone, Serialize)]
pub struct BaselineRow {
    /// Ticks paced.
    pub cycles: u64,
    /// Ticks woken later than `deadline_fraction` of the period.
    pub deadline_misses: u64,
    /// `deadline_misses / cycles`.
    pub miss_rate: f64,
    /// Tick lateness percentiles [ns].
    pub tick_lateness_p50_ns: u64,
    /// 99th percentile [ns].
    pub tick_lateness_p99_ns: u64,
    /// 99.9th percentile [ns].
    pub tick_lateness_p999_ns: u64,
    /// Maximum [ns].
    pub tick_lateness_max_ns: u64,
    /// CPU the pacing thread was pinned to (the plant's).
    pub cpu: Option<usize>,
    /// What `apply_rt` could not set.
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

/// Paces `config.n_cycles` ticks on a thread of its own (SCHED_FIFO and affinity are per
/// thread, so the bench process and the children it starts later keep theirs).
pub fn run_baseline(config: &BaselineConfig) -> anyhow::Result<BaselineRow> {
    let config = config.clone();
    std::thread::Builder::new()
        .name("bench-baseline".into())
        .spawn(move || pace(&config))
        .map_err(|e| anyhow::anyhow!("cannot start the baseline thread: {e}"))?
        .join()
        .map_err(|_| anyhow::anyhow!("the baseline thread panicked"))
}

fn pace(config: &BaselineConfig) -> BaselineRow {
    let rt_warnings = apply_rt(&config.rt, Role::Plant);
    let threshold_ns = miss_threshold_ns(config.rate_hz, config.deadline_fraction);
    let mut lateness = LatencyHistogram::new();
    let mut deadline_misses = 0u64;
    let start_ns = runtime::clock::monotonic_ns() + 2_000_000;
    let mut pacer = Pacer::new(
        start_ns,
        period_ns(config.rate_hz),
        config.spin_tail_us * 1000,
    );
    for _ in 0..config.n_cycles {
        let (_, late_ns) = pacer.wait_next();
        lateness.record(late_ns);
        deadline_misses += count_misses([late_ns], threshold_ns);
    }
    if config.rt.mlockall {
        // SAFETY: munlockall takes no arguments; the loop that follows locks its own memory.
        unsafe { libc::munlockall() };
    }
    let summary = lateness.summary();
    BaselineRow {
        cycles: config.n_cycles,
        deadline_misses,
        miss_rate: deadline_misses as f64 / config.n_cycles.max(1) as f64,
        tick_lateness_p50_ns: summary.p50,
        tick_lateness_p99_ns: summary.p99,
        tick_lateness_p999_ns: summary.p999,
        tick_lateness_max_ns: summary.max,
        cpu: role_cpu(&config.rt, Role::Plant),
        rt_warnings,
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
        };
        let row = run_baseline(&config).unwrap();
        assert_eq!(row.cycles, 20);
        assert!(row.deadline_misses <= 20);
        assert_eq!(row.cpu, None);
        assert!(row.tick_lateness_p50_ns <= row.tick_lateness_max_ns);
    }
}
