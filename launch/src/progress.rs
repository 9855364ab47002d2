//! The progress display of `hil run` (and of `hil reproduce`, which runs through the same
//! launcher; benchmarks run without it): on a terminal, a bar of cycles done out of the
//! total and live cyclictest-style lines of the round trip and, in realtime mode, the tick
//! lateness.
//! When stderr is not a terminal nothing is created and nothing is printed.
//!
//! The figures come from the plant's Telemetry topic, read by one more subscriber in a
//! thread of the launcher. It gets the deepest buffer (`runtime::ipc::MAX_SUBSCRIBER_BUFFER`:
//! 24 ms at 335 000 lockstep cycles/s, the fastest run measured here) and the thread drains
//! it every [`DRAIN_PERIOD`], ten times more often than the buffer needs. A launcher kept
//! off the CPU for longer loses display updates, nothing else: the plant does not count a
//! monitor among the subscribers a Telemetry publish must reach (`--expect-monitors`), so
//! the report's undelivered messages stay about data consumers. It has no event listener, so the plant's send costs one more slot write and no wake-up.
//! The plant waits for it before cycle 0 (`plant-server --expect-monitors 1`), so the
//! counts start at the first cycle.

use std::io::IsTerminal;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use anyhow::Context;
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use runtime::iceoryx2::service::ipc;
use runtime::ipc::{create_node, HilServices};
use runtime::wire::{Telemetry, TELEMETRY_DEADLINE_MISS};

/// How often the thread empties the telemetry buffer.
pub const DRAIN_PERIOD: Duration = Duration::from_millis(2);
/// How often the bar and the lines are redrawn.
const REDRAW_PERIOD: Duration = Duration::from_millis(100);

/// Running figures of one quantity, as cyclictest prints them: count, minimum, the latest
/// value ("Act"), average and maximum.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct LiveStats {
    /// Values recorded.
    pub count: u64,
    min_ns: u64,
    act_ns: u64,
    max_ns: u64,
    sum_ns: u128,
}

impl LiveStats {
    /// Records one value [ns]; negative values (a tick that started early) count as 0.
    pub fn record(&mut self, value_ns: i64) {
        let v = value_ns.max(0) as u64;
        self.min_ns = if self.count == 0 {
            v
        } else {
            self.min_ns.min(v)
        };
        self.max_ns = self.max_ns.max(v);
        self.act_ns = v;
        self.sum_ns += u128::from(v);
        self.count += 1;
    }

    /// Average [ns], 0 before the first value.
    pub fn avg_ns(&self) -> f64 {
        if self.count == 0 {
            0.0
        } else {
            self.sum_ns as f64 / self.count as f64
        }
    }

    /// One line in the style of cyclictest:
    /// `round trip    C:   123456 Min    1.2 Act    2.3 Avg    2.0 Max    40.1 us`
    /// (at most 79 columns while Min, Act and Avg stay below 100 ms and Max below 10 s, so
    /// it fits an 80-column terminal).
    pub fn line(&self, label: &str) -> String {
        let us = |v: f64| v / 1000.0;
        format!(
            "{label:<13} C: {:>8} Min {:>6.1} Act {:>6.1} Avg {:>6.1} Max {:>10.1} us",
            self.count,
            us(self.min_ns as f64),
            us(self.act_ns as f64),
            us(self.avg_ns()),
            us(self.max_ns as f64)
        )
    }
}

/// What the display accumulates from the telemetry.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct LiveFigures {
    /// Cycles done: the last telemetry sequence number seen, plus one.
    pub cycles_done: u64,
    /// Sample publish -> the plant has the command that answers it.
    pub round_trip: LiveStats,
    /// How late each cycle started (realtime mode).
    pub tick_lateness: LiveStats,
}

impl LiveFigures {
    /// Takes one cycle's telemetry record into account. Like the run report, the round
    /// trip counts only cycles whose commands all arrived before the deadline.
    pub fn record(&mut self, telemetry: &Telemetry, realtime: bool) {
        self.cycles_done = telemetry.seq + 1;
        let missed = telemetry.flags & TELEMETRY_DEADLINE_MISS != 0;
        if !missed && telemetry.command_arrival_ns != 0 {
            self.round_trip
                .record(telemetry.command_arrival_ns as i64 - telemetry.sample_publish_ns as i64);
        }
        if realtime {
            self.tick_lateness.record(telemetry.tick_lateness_ns);
        }
    }

    /// The lines under the bar.
    pub fn lines(&self, realtime: bool) -> String {
        let mut text = self.round_trip.line("round trip");
        if realtime {
            text.push('\n');
            text.push_str(&self.tick_lateness.line("tick lateness"));
        }
        text
    }
}

/// Whether a run shows the progress display.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Display {
    /// When stderr is a terminal (`hil run`, `hil reproduce`).
    #[default]
    OnTerminal,
    /// Never: benchmarks, whose figures one more subscriber and thread would change.
    Never,
}

/// The running display; dropping it stops the thread and clears the bar.
pub struct Progress {
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<anyhow::Result<()>>>,
}

impl Progress {
    /// Starts the display for a run of `n_cycles` cycles of `instance` if stderr is a
    /// terminal; `None` otherwise, or if the telemetry subscriber cannot be created (with a
    /// warning: the run itself does not depend on it).
    pub fn start_on_terminal(
        instance: &str,
        n_cycles: u64,
        realtime: bool,
        startup: Duration,
    ) -> Option<Self> {
        if !Self::wanted(Display::OnTerminal) {
            return None;
        }
        match Self::start(instance, n_cycles, realtime, startup) {
            Ok(progress) => Some(progress),
            Err(e) => {
                eprintln!(
                    "hil: warning: no progress display: {}",
                    runtime::describe_error(e.as_ref())
                );
                None
            }
        }
    }

    /// Whether a display with this setting would be shown (stderr is a terminal).
    pub fn wanted(display: Display) -> bool {
        display == Display::OnTerminal && std::io::stderr().is_terminal()
    }

    fn start(
        instance: &str,
        n_cycles: u64,
        realtime: bool,
        startup: Duration,
    ) -> anyhow::Result<Self> {
        let stop = Arc::new(AtomicBool::new(false));
        let (ready_tx, ready_rx) = mpsc::channel::<anyhow::Result<()>>();
        let thread_stop = Arc::clone(&stop);
        let instance = instance.to_string();
        let thread = std::thread::Builder::new()
            .name("progress".into())
            .spawn(move || {
                display(
                    &instance,
                    (n_cycles, realtime, startup),
                    &thread_stop,
                    ready_tx,
                )
            })
            .context("cannot start the progress thread")?;
        // iceoryx2 ports stay in the thread that created them; wait until it has subscribed,
        // since the plant will wait for this subscriber before its first cycle.
        match ready_rx.recv() {
            Ok(Ok(())) => Ok(Self {
                stop,
                thread: Some(thread),
            }),
            Ok(Err(e)) => {
                let _ = thread.join();
                Err(e)
            }
            Err(_) => {
                let result = thread.join();
                match result {
                    Ok(Err(e)) => Err(e),
                    _ => Err(anyhow::anyhow!(
                        "the progress thread ended before subscribing"
                    )),
                }
            }
        }
    }
}

impl Drop for Progress {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(thread) = self.thread.take() {
            match thread.join() {
                Ok(Ok(())) => {}
                Ok(Err(e)) => eprintln!(
                    "hil: warning: progress display: {}",
                    runtime::describe_error(e.as_ref())
                ),
                Err(_) => eprintln!("hil: warning: the progress display panicked"),
            }
        }
    }
}

/// The thread: subscribe, then drain and redraw until stopped.
fn display(
    instance: &str,
    (n_cycles, realtime, startup): (u64, bool, Duration),
    stop: &AtomicBool,
    ready: mpsc::Sender<anyhow::Result<()>>,
) -> anyhow::Result<()> {
    let subscribed = (|| -> anyhow::Result<_> {
        let node = create_node::<ipc::Service>(instance, "progress")?;
        let services = HilServices::open(&node, instance, startup)?;
        let receiver = services.telemetry_monitor()?;
        Ok((receiver, services, node))
    })();
    let (receiver, _services, _node) = match subscribed {
        Ok(ports) => {
            let _ = ready.send(Ok(()));
            ports
        }
        Err(e) => {
            let _ = ready.send(Err(e));
            return Ok(());
        }
    };
    let bar = ProgressBar::with_draw_target(Some(n_cycles), ProgressDrawTarget::stderr());
    bar.set_style(
        ProgressStyle::with_template(
            "{bar:30.cyan/blue} {pos}/{len} cycles {prefix} eta {eta}\n{msg}",
        )
        .expect("the progress template is valid")
        .progress_chars("=> "),
    );
    let mut figures = LiveFigures::default();
    let mut first_record_at: Option<Instant> = None;
    let mut last_draw = Instant::now();
    bar.set_message(figures.lines(realtime));
    loop {
        let stopping = stop.load(Ordering::Relaxed);
        let mut n_drained = 0u64;
        // After the plant has gone the topic may report errors; what was shown stays shown.
        while let Ok(Some(telemetry)) = receiver.try_receive() {
            first_record_at.get_or_insert_with(Instant::now);
            figures.record(&telemetry, realtime);
            n_drained += 1;
        }
        if last_draw.elapsed() >= REDRAW_PERIOD {
            bar.set_position(figures.cycles_done);
            if let Some(first) = first_record_at {
                let elapsed_s = first.elapsed().as_secs_f64().max(1e-3);
                bar.set_prefix(format!("{:.0}/s", figures.cycles_done as f64 / elapsed_s));
            }
            bar.set_message(figures.lines(realtime));
            last_draw = Instant::now();
        }
        if stopping && n_drained == 0 {
            break;
        }
        std::thread::sleep(DRAIN_PERIOD);
    }
    bar.finish_and_clear();
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn telemetry(seq: u64, publish_ns: u64, arrival_ns: u64, lateness_ns: i64) -> Telemetry {
        Telemetry {
            seq,
            sample_publish_ns: publish_ns,
            command_arrival_ns: arrival_ns,
            tick_lateness_ns: lateness_ns,
            ..Telemetry::default()
        }
    }

    fn missed(mut telemetry: Telemetry) -> Telemetry {
        telemetry.flags |= TELEMETRY_DEADLINE_MISS;
        telemetry
    }

    #[test]
    fn live_stats_keep_min_act_avg_max_like_cyclictest() {
        let mut stats = LiveStats::default();
        assert_eq!(
            stats.line("round trip"),
            "round trip    C:        0 Min    0.0 Act    0.0 Avg    0.0 Max        0.0 us"
        );
        for v in [2_000, 1_200, 40_100, 2_300] {
            stats.record(v);
        }
        assert_eq!(stats.count, 4);
        assert_eq!(stats.avg_ns(), 11_400.0);
        assert_eq!(
            stats.line("round trip"),
            "round trip    C:        4 Min    1.2 Act    2.3 Avg   11.4 Max       40.1 us"
        );
        stats.record(-500);
        assert!(stats.line("x").contains("Min    0.0 Act    0.0"));
        // Up to 100 ms for Min, Act and Avg and 10 s for Max, a line fits 80 columns.
        let widest = LiveStats {
            count: 99_999_999,
            min_ns: 99_999_000,
            act_ns: 99_999_000,
            max_ns: 9_999_999_000,
            sum_ns: 99_999_000 * 99_999_999,
        };
        let line = widest.line("tick lateness");
        assert_eq!(line.len(), 79, "{line}");
    }

    #[test]
    fn figures_count_cycles_and_leave_missed_ones_out_of_the_round_trip() {
        let mut figures = LiveFigures::default();
        figures.record(&telemetry(0, 1_000, 3_000, 500), true);
        // Cycle 1 missed its deadline although one of two controllers answered in time.
        figures.record(&missed(telemetry(1, 11_000, 95_000, 700)), true);
        // Cycle 2 had no answer at all; cycle 3 was fine.
        figures.record(&missed(telemetry(2, 21_000, 0, 100)), true);
        figures.record(&telemetry(3, 31_000, 32_000, -10), true);
        assert_eq!(figures.cycles_done, 4);
        assert_eq!(figures.round_trip.count, 2);
        assert_eq!(figures.round_trip.max_ns, 2_000);
        assert_eq!(figures.tick_lateness.count, 4);
        assert_eq!(figures.tick_lateness.max_ns, 700);
        let lines = figures.lines(true);
        assert!(lines.starts_with("round trip    C:        2"), "{lines}");
        assert!(
            lines.contains("\ntick lateness C:        4 Min    0.0"),
            "{lines}"
        );
        // Lockstep shows the round trip only and keeps no tick lateness.
        let mut lockstep = LiveFigures::default();
        lockstep.record(&telemetry(0, 1_000, 3_000, 0), false);
        assert_eq!(lockstep.lines(false).lines().count(), 1);
        assert_eq!(lockstep.tick_lateness.count, 0);
    }
}
