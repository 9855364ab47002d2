//! The run report: tracking accuracy, synchronization, latency and deadline misses.
//!
//! The plant-server fills it (it alone knows the true state and every timestamp) and writes
//! it as JSON; the launcher prints it as text or passes the JSON on. The JSON keys are stable
//! and documented in the README.

use serde::{Deserialize, Serialize};

use crate::stats::Percentiles;

/// Everything `hil run` reports about one run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunReport {
    /// Plant instance name.
    pub instance: String,
    /// Plant model.
    pub model: String,
    /// Law of each controller, in scenario order.
    pub laws: Vec<String>,
    /// `realtime` or `lockstep`.
    pub mode: String,
    /// Cycle rate [Hz].
    pub rate_hz: f64,
    /// Cycles run.
    pub cycles: u64,
    /// Simulated time covered [s].
    pub simulated_s: f64,
    /// Wall-clock time of the cycle loop [s].
    pub wall_s: f64,
    /// Cycles per wall-clock second.
    pub cycles_per_s: f64,
    /// Names of the encoder axes, in the order of the per-axis arrays.
    pub axes: Vec<String>,
    /// Maximum |position - reference| per axis [m]; null for an axis no controller tracks.
    pub max_tracking_error_m: Vec<Option<f64>>,
    /// RMS of position - reference per axis [m]; null for an axis no controller tracks.
    pub rms_tracking_error_m: Vec<Option<f64>>,
    /// Maximum |y1 - y2| over the run [mm] (dual-drive plants; null otherwise).
    pub max_sync_error_mm: Option<f64>,
    /// Final true position per axis [m].
    pub final_position_m: Vec<f64>,
    /// Cycles whose command did not arrive before the deadline.
    pub deadline_misses: u64,
    /// Of the deadline misses, those whose tick itself woke after the command deadline
    /// (realtime): the machine's timer alone explains them, by the criterion `hil bench
    /// loop`'s baseline counts its misses with. The others woke in time and the command still
    /// came late (IPC, the controller, or the controller's CPU being taken).
    #[serde(default)]
    pub late_tick_misses: u64,
    /// Runs of consecutive deadline misses (`runtime::stats::MissRuns`): few long runs are
    /// a CPU of the loop taken for milliseconds, many short ones a slow path.
    #[serde(default)]
    pub miss_runs: u64,
    /// The longest run of consecutive deadline misses [cycles].
    #[serde(default)]
    pub longest_miss_run: u64,
    /// Commands that arrived after their cycle was over (counted, then held as "last").
    pub late_commands: u64,
    /// Commands a controller posted that the plant never read: the same controller posted a
    /// newer one before the plant looked (its command board holds the latest only).
    #[serde(default)]
    pub overwritten_commands: u64,
    /// Commands rejected (drive not owned, non-finite voltage).
    pub rejected_commands: u64,
    /// Cycles in which a voltage was clipped at the bus voltage.
    pub saturated_cycles: u64,
    /// Publishes that did not reach every subscriber (a full buffer).
    pub undelivered_messages: u64,
    /// Commands from processes the run did not plan for (rejected).
    #[serde(default)]
    pub foreign_commands: u64,
    /// Who sent them: one line per sender.
    #[serde(default)]
    pub foreign_publishers: Vec<String>,
    /// Why the run stopped early, if it did.
    pub fault: Option<String>,
    /// Sample publish -> plant receives the command answering it.
    pub round_trip_ns: Percentiles,
    /// Sample publish -> controller receive.
    pub sample_latency_ns: Percentiles,
    /// Controller compute time (receive -> send).
    pub compute_ns: Percentiles,
    /// Controller send -> plant receive.
    pub command_latency_ns: Percentiles,
    /// Tick lateness (realtime mode).
    pub tick_lateness_ns: Percentiles,
}

impl RunReport {
    /// The cycles measured against a deadline: in lockstep every cycle; in realtime those on
    /// the clock, each of which records its tick lateness once (cycle 0 under
    /// `run.start = "first-answer"` starts the clock and is in no timing figure).
    pub fn timed_cycles(&self) -> u64 {
        if self.mode == "realtime" {
            self.tick_lateness_ns.count
        } else {
            self.cycles
        }
    }

    /// Human-readable rendering.
    pub fn render_text(&self) -> String {
        let mut out = String::new();
        let mut line = |s: String| {
            out.push_str(&s);
            out.push('\n');
        };
        line(format!(
            "gantry-hil run {}: {} with {} | {} at {} Hz",
            self.instance,
            self.model,
            self.laws.join(", "),
            self.mode,
            self.rate_hz
        ));
        line(format!(
            "cycles {}  simulated {:.3} s  wall {:.3} s  ({:.0} cycles/s)",
            self.cycles, self.simulated_s, self.wall_s, self.cycles_per_s
        ));
        line("tracking error per axis:".to_string());
        for (idx, axis) in self.axes.iter().enumerate() {
            let errors = match (
                self.max_tracking_error_m[idx],
                self.rms_tracking_error_m[idx],
            ) {
                (Some(max), Some(rms)) => {
                    format!("max {:>12.3} um   rms {:>12.3} um", max * 1e6, rms * 1e6)
                }
                _ => format!("{:<36}", "(not tracked)"),
            };
            line(format!(
                "  {:<10} {}   final position {:.6}",
                axis, errors, self.final_position_m[idx]
            ));
        }
        if let Some(sync) = self.max_sync_error_mm {
            line(format!("max |y1 - y2| synchronization error: {sync:.6} mm"));
        }
        line(format!(
            "deadline misses {} ({} woken past the deadline; in {} runs, longest {})  late commands {}  overwritten commands {}  rejected commands {}  saturated cycles {}  undelivered messages {}",
            self.deadline_misses,
            self.late_tick_misses,
            self.miss_runs,
            self.longest_miss_run,
            self.late_commands,
            self.overwritten_commands,
            self.rejected_commands,
            self.saturated_cycles,
            self.undelivered_messages
        ));
        if self.foreign_commands > 0 {
            line(format!(
                "foreign commands {} (rejected) from: {}",
                self.foreign_commands,
                self.foreign_publishers.join("; ")
            ));
        }
        let timed = self.timed_cycles();
        line(format!(
            "samples {}/{}, lost {}{}",
            self.round_trip_ns.count,
            timed,
            timed.saturating_sub(self.round_trip_ns.count),
            if timed < self.cycles {
                " (cycle 0 started the clock: run.start = \"first-answer\")"
            } else {
                ""
            }
        ));
        for (name, p) in [
            ("round trip", &self.round_trip_ns),
            ("sample latency", &self.sample_latency_ns),
            ("compute", &self.compute_ns),
            ("command latency", &self.command_latency_ns),
            ("tick lateness", &self.tick_lateness_ns),
        ] {
            if p.count > 0 {
                line(format!("  {:<16} {}", name, p.line_us()));
            }
        }
        if let Some(fault) = &self.fault {
            line(format!("FAULT: {fault}"));
        }
        out
    }
}

/// Prints a command's result on stdout: as pretty JSON with `json`, else as `render` makes
/// it (the one printer of the tables of `hil reproduce` and `hil bench`).
pub fn print_table<T: Serialize>(
    table: &T,
    json: bool,
    render: impl FnOnce(&T) -> String,
) -> Result<(), serde_json::Error> {
    if json {
        println!("{}", serde_json::to_string_pretty(table)?);
    } else {
        print!("{}", render(table));
    }
    Ok(())
}
