//! Per-cycle latency statistics in HDR histograms, and the percentile summaries reports print.
//!
//! Histograms are allocated once with fixed bounds (1 ns .. 10 s, 3 significant digits), so
//! recording in the cycle never allocates; values outside the bounds are clamped and counted.

use hdrhistogram::Histogram;
use serde::{Deserialize, Serialize};

/// Upper bound of every histogram [ns].
pub const MAX_TRACKED_NS: u64 = 10_000_000_000;

/// A latency histogram in nanoseconds.
#[derive(Debug, Clone)]
pub struct LatencyHistogram {
    histogram: Histogram<u64>,
    /// Values above [`MAX_TRACKED_NS`] (recorded as the maximum).
    pub n_clamped: u64,
}

impl Default for LatencyHistogram {
    fn default() -> Self {
        Self::new()
    }
}

impl LatencyHistogram {
    /// An empty histogram.
    pub fn new() -> Self {
        let mut histogram = Histogram::<u64>::new_with_bounds(1, MAX_TRACKED_NS, 3)
            .expect("static histogram bounds are valid");
        histogram.auto(false);
        Self {
            histogram,
            n_clamped: 0,
        }
    }

    /// Records one value [ns]; negative values count as 0.
    pub fn record(&mut self, value_ns: i64) {
        let v = value_ns.max(1) as u64;
        let v = if v > MAX_TRACKED_NS {
            self.n_clamped += 1;
            MAX_TRACKED_NS
        } else {
            v
        };
        // Cannot fail: `v` is within the bounds fixed at construction.
        let _ = self.histogram.record(v);
    }

    /// Number of recorded values.
    pub fn len(&self) -> u64 {
        self.histogram.len()
    }

    /// Whether nothing was recorded.
    pub fn is_empty(&self) -> bool {
        self.histogram.is_empty()
    }

    /// Adds all values of `other`.
    pub fn merge(&mut self, other: &LatencyHistogram) {
        let _ = self.histogram.add(&other.histogram);
        self.n_clamped += other.n_clamped;
    }

    /// Percentile summary.
    pub fn summary(&self) -> Percentiles {
        let h = &self.histogram;
        if h.is_empty() {
            return Percentiles::default();
        }
        Percentiles {
            count: h.len(),
            min: h.min(),
            p50: h.value_at_quantile(0.50),
            p90: h.value_at_quantile(0.90),
            p99: h.value_at_quantile(0.99),
            p999: h.value_at_quantile(0.999),
            max: h.max(),
            mean: h.mean(),
        }
    }
}

/// Runs of consecutive deadline misses: how many and the longest. A miss rate alone does not
/// say whether the misses are scattered (IPC, a slow controller) or come in runs (a CPU of
/// the loop taken for milliseconds: at 10 kHz a 2 ms stall is 20 misses in a row).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct MissRuns {
    runs: u64,
    longest: u64,
    current: u64,
}

impl MissRuns {
    /// Counts one cycle, missed or not.
    #[inline]
    pub fn record(&mut self, missed: bool) {
        if missed {
            if self.current == 0 {
                self.runs += 1;
            }
            self.current += 1;
            self.longest = self.longest.max(self.current);
        } else {
            self.current = 0;
        }
    }

    /// Runs of one or more misses so far.
    pub fn runs(&self) -> u64 {
        self.runs
    }

    /// The longest run so far [cycles].
    pub fn longest(&self) -> u64 {
        self.longest
    }

    /// Misses in a row up to the last cycle counted (0 when it was not missed).
    pub fn current(&self) -> u64 {
        self.current
    }
}

/// Percentiles of a latency distribution [ns].
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Percentiles {
    /// Number of values.
    pub count: u64,
    /// Minimum.
    pub min: u64,
    /// Median.
    pub p50: u64,
    /// 90th percentile.
    pub p90: u64,
    /// 99th percentile.
    pub p99: u64,
    /// 99.9th percentile.
    pub p999: u64,
    /// Maximum.
    pub max: u64,
    /// Mean.
    pub mean: f64,
}

impl Percentiles {
    /// One line in the style of cyclictest and rmw_iceoryx2's benchmark:
    /// `min/avg/p50/p90/p99/p99.9/max` in microseconds.
    pub fn line_us(&self) -> String {
        let us = |v: u64| v as f64 / 1000.0;
        format!(
            "min {:>8.1}  avg {:>8.1}  p50 {:>8.1}  p90 {:>8.1}  p99 {:>8.1}  p99.9 {:>8.1}  max {:>9.1} us",
            us(self.min),
            self.mean / 1000.0,
            us(self.p50),
            us(self.p90),
            us(self.p99),
            us(self.p999),
            us(self.max)
        )
    }
}

/// The latency figures a plant-server gathers per cycle.
#[derive(Debug, Clone, Default)]
pub struct CycleStats {
    /// Sample publish -> controller receive.
    pub sample_latency: LatencyHistogram,
    /// Controller receive -> controller send (compute time).
    pub compute: LatencyHistogram,
    /// Controller send -> plant receive.
    pub command_latency: LatencyHistogram,
    /// Sample publish -> plant receives the (last) command answering it.
    pub round_trip: LatencyHistogram,
    /// Actual start of a cycle minus its absolute due time (realtime mode).
    pub tick_lateness: LatencyHistogram,
}

impl CycleStats {
    /// Records one answered cycle from its four timestamps.
    pub fn record_exchange(&mut self, publish_ns: u64, rx_ns: u64, tx_ns: u64, arrival_ns: u64) {
        self.sample_latency.record(rx_ns as i64 - publish_ns as i64);
        self.compute.record(tx_ns as i64 - rx_ns as i64);
        self.command_latency
            .record(arrival_ns as i64 - tx_ns as i64);
        self.round_trip
            .record(arrival_ns as i64 - publish_ns as i64);
    }

    /// Summaries for the report.
    pub fn summary(&self) -> LatencySummary {
        LatencySummary {
            sample_latency_ns: self.sample_latency.summary(),
            compute_ns: self.compute.summary(),
            command_latency_ns: self.command_latency.summary(),
            round_trip_ns: self.round_trip.summary(),
            tick_lateness_ns: self.tick_lateness.summary(),
        }
    }
}

/// Percentile summaries of the per-cycle latencies.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct LatencySummary {
    /// Sample publish -> controller receive.
    pub sample_latency_ns: Percentiles,
    /// Controller compute time.
    pub compute_ns: Percentiles,
    /// Controller send -> plant receive.
    pub command_latency_ns: Percentiles,
    /// Round trip.
    pub round_trip_ns: Percentiles,
    /// Tick lateness.
    pub tick_lateness_ns: Percentiles,
}

#[cfg(test)]
mod tests {
    #[test]
    fn miss_runs_count_each_run_of_consecutive_misses_and_the_longest() {
        let mut runs = MissRuns::default();
        for missed in [
            false, true, true, false, true, false, false, true, true, true,
        ] {
            runs.record(missed);
        }
        assert_eq!((runs.runs(), runs.longest(), runs.current()), (3, 3, 3));
        runs.record(false);
        assert_eq!((runs.runs(), runs.longest(), runs.current()), (3, 3, 0));
        assert_eq!(MissRuns::default().runs(), 0);
    }

    use super::*;

    #[test]
    fn percentiles_follow_the_recorded_distribution() {
        let mut h = LatencyHistogram::new();
        for v in 1..=1000 {
            h.record(v * 1000);
        }
        let s = h.summary();
        assert_eq!(s.count, 1000);
        assert!((499_000..=501_000).contains(&s.p50), "p50 {}", s.p50);
        assert!((989_000..=991_000).contains(&s.p99), "p99 {}", s.p99);
        assert!(s.max >= 999_000);
    }

    #[test]
    fn the_report_line_gives_min_avg_percentiles_and_max_in_us() {
        let mut h = LatencyHistogram::new();
        for v in [1_000, 2_000, 3_000, 10_000] {
            h.record(v);
        }
        let line = h.summary().line_us();
        assert!(
            line.starts_with("min      1.0  avg      4.0  p50      2.0"),
            "{line}"
        );
        assert!(line.ends_with("max      10.0 us"), "{line}");
    }

    #[test]
    fn out_of_range_values_are_clamped_and_counted_not_lost() {
        let mut h = LatencyHistogram::new();
        h.record(-5);
        h.record(MAX_TRACKED_NS as i64 * 3);
        assert_eq!(h.len(), 2);
        assert_eq!(h.n_clamped, 1);
    }
}
