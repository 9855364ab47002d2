//! The progress display of `hil run` (and of `hil reproduce`, which runs through the same
//! launcher; benchmarks run without it): on a terminal, a bar of cycles done out of the
//! total and live cyclictest-style lines of the round trip and, in realtime mode, the tick
//! lateness.
//! When stderr is not a terminal nothing is created and nothing is printed.
//!
//! The figures are the plant's: it keeps them over every cycle (`wire::RunProgress`) and
//! posts them on the instance's progress board every 5 ms of wall time. A thread of the
//! launcher reads that board at each redraw (ten times a second). So the display costs the
//! run one board update per 5 ms, no per-cycle message and no subscriber: the plant does not
//! wait for it and cannot be slowed by it, and a launcher kept off the CPU only redraws
//! later.

use std::io::IsTerminal;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;

use anyhow::Context;
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle, TermLike};
use runtime::clock::monotonic_ns;
use runtime::iceoryx2::service::ipc;
use runtime::ipc::{create_node, open_run_progress_reader};
use runtime::wire::{LiveStats, RunProgress};

/// How often the bar and the lines are redrawn (and the progress board read). Between
/// redraws the thread sleeps (parked: dropping the display unparks it), so it wakes ten
/// times a second and no more on the loop's CPUs.
const REDRAW_PERIOD: Duration = Duration::from_millis(100);

/// One line in the style of cyclictest:
/// `round trip    C:   123456 Min    1.2 Act    2.3 Avg    2.0 Max    40.1 us`
/// (at most 79 columns while Min, Act and Avg stay below 100 ms and Max below 10 s, so it
/// fits an 80-column terminal).
pub fn stats_line(stats: &LiveStats, label: &str) -> String {
    let us = |v: f64| v / 1000.0;
    format!(
        "{label:<13} C: {:>8} Min {:>6.1} Act {:>6.1} Avg {:>6.1} Max {:>10.1} us",
        stats.count,
        us(stats.min_ns as f64),
        us(stats.act_ns as f64),
        us(stats.avg_ns()),
        us(stats.max_ns as f64)
    )
}

/// The lines under the bar.
pub fn figures_lines(figures: &RunProgress, realtime: bool) -> String {
    let mut text = stats_line(&figures.round_trip, "round trip");
    if realtime {
        text.push('\n');
        text.push_str(&stats_line(&figures.tick_lateness, "tick lateness"));
    }
    text
}

/// The cycle rate since the first cycle [cycles/s], if a cycle has started.
fn cycle_rate(figures: &RunProgress) -> Option<f64> {
    (figures.started_ns != 0 && figures.posted_ns > figures.started_ns).then(|| {
        figures.cycles_done as f64 / ((figures.posted_ns - figures.started_ns) as f64 * 1e-9)
    })
}

/// Whether a run shows the progress display.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Display {
    /// When stderr is a terminal (`hil run`, `hil reproduce`).
    #[default]
    OnTerminal,
    /// Never: benchmarks, whose figures a display would change.
    Never,
    /// Always, drawn into a terminal that discards what it is given: everything the display
    /// does except the terminal's own rendering (`hil bench loop` measures its cost so).
    Discarded,
}

/// A terminal that takes what the bar draws and throws it away (80 columns).
#[derive(Debug)]
struct DiscardingTerminal;

impl TermLike for DiscardingTerminal {
    fn width(&self) -> u16 {
        80
    }
    fn move_cursor_up(&self, _: usize) -> std::io::Result<()> {
        Ok(())
    }
    fn move_cursor_down(&self, _: usize) -> std::io::Result<()> {
        Ok(())
    }
    fn move_cursor_right(&self, _: usize) -> std::io::Result<()> {
        Ok(())
    }
    fn move_cursor_left(&self, _: usize) -> std::io::Result<()> {
        Ok(())
    }
    fn write_line(&self, s: &str) -> std::io::Result<()> {
        std::hint::black_box(s);
        Ok(())
    }
    fn write_str(&self, s: &str) -> std::io::Result<()> {
        std::hint::black_box(s);
        Ok(())
    }
    fn clear_line(&self) -> std::io::Result<()> {
        Ok(())
    }
    fn flush(&self) -> std::io::Result<()> {
        Ok(())
    }
}

/// The running display; dropping it stops the thread and clears the bar.
pub struct Progress {
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<anyhow::Result<()>>>,
}

impl Progress {
    /// Starts the display for a run of `instance` if `display` wants one (on a terminal:
    /// if stderr is one); `None` otherwise, or if the progress board cannot be read (with a
    /// warning: the run itself does not depend on it).
    pub fn start(
        display: Display,
        instance: &str,
        n_cycles: u64,
        realtime: bool,
        startup: Duration,
    ) -> Option<Self> {
        let target = match display {
            Display::Never => return None,
            Display::OnTerminal if !std::io::stderr().is_terminal() => return None,
            Display::OnTerminal => ProgressDrawTarget::stderr(),
            Display::Discarded => ProgressDrawTarget::term_like(Box::new(DiscardingTerminal)),
        };
        match Self::spawn(instance, (n_cycles, realtime, startup), target) {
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

    fn spawn(
        instance: &str,
        run: (u64, bool, Duration),
        target: ProgressDrawTarget,
    ) -> anyhow::Result<Self> {
        let stop = Arc::new(AtomicBool::new(false));
        let (ready_tx, ready_rx) = mpsc::channel::<anyhow::Result<()>>();
        let thread_stop = Arc::clone(&stop);
        let instance = instance.to_string();
        let thread = std::thread::Builder::new()
            .name("progress".into())
            .spawn(move || display(&instance, run, target, &thread_stop, ready_tx))
            .context("cannot start the progress thread")?;
        // iceoryx2 ports stay in the thread that created them; wait until it has its reader,
        // so that a failure to open the board is reported here.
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
                        "the progress thread ended before it read the progress board"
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
            thread.thread().unpark();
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

/// The thread: open the progress board, then read it and redraw until stopped.
fn display(
    instance: &str,
    (n_cycles, realtime, startup): (u64, bool, Duration),
    target: ProgressDrawTarget,
    stop: &AtomicBool,
    ready: mpsc::Sender<anyhow::Result<()>>,
) -> anyhow::Result<()> {
    let opened = (|| -> anyhow::Result<_> {
        let node = create_node::<ipc::Service>(instance, "progress")?;
        let reader = open_run_progress_reader(&node, instance, startup)?;
        Ok((reader, node))
    })();
    let (mut reader, _node) = match opened {
        Ok(ports) => {
            let _ = ready.send(Ok(()));
            ports
        }
        Err(e) => {
            let _ = ready.send(Err(e));
            return Ok(());
        }
    };
    let bar = ProgressBar::with_draw_target(Some(n_cycles), target);
    bar.set_style(
        ProgressStyle::with_template(
            "{bar:30.cyan/blue} {pos}/{len} cycles {prefix} eta {eta}\n{msg}",
        )
        .expect("the progress template is valid")
        .progress_chars("=> "),
    );
    let mut figures = RunProgress::default();
    bar.set_message(figures_lines(&figures, realtime));
    let mut next_draw_ns = monotonic_ns();
    while !stop.load(Ordering::Relaxed) {
        if monotonic_ns() >= next_draw_ns {
            if let Some(latest) = reader.try_receive() {
                figures = latest;
                bar.set_position(figures.cycles_done);
                if let Some(rate) = cycle_rate(&figures) {
                    bar.set_prefix(format!("{rate:.0}/s"));
                }
                bar.set_message(figures_lines(&figures, realtime));
            }
            next_draw_ns = monotonic_ns() + REDRAW_PERIOD.as_nanos() as u64;
        }
        std::thread::park_timeout(Duration::from_nanos(
            next_draw_ns.saturating_sub(monotonic_ns()),
        ));
    }
    bar.finish_and_clear();
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    use runtime::wire::{Telemetry, TELEMETRY_DEADLINE_MISS};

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
            stats_line(&stats, "round trip"),
            "round trip    C:        0 Min    0.0 Act    0.0 Avg    0.0 Max        0.0 us"
        );
        for v in [2_000, 1_200, 40_100, 2_300] {
            stats.record(v);
        }
        assert_eq!(stats.count, 4);
        assert_eq!(stats.avg_ns(), 11_400.0);
        assert_eq!(
            stats_line(&stats, "round trip"),
            "round trip    C:        4 Min    1.2 Act    2.3 Avg   11.4 Max       40.1 us"
        );
        stats.record(-500);
        assert!(stats_line(&stats, "x").contains("Min    0.0 Act    0.0"));
        // Up to 100 ms for Min, Act and Avg and 10 s for Max, a line fits 80 columns.
        let widest = LiveStats {
            count: 99_999_999,
            min_ns: 99_999_000,
            act_ns: 99_999_000,
            max_ns: 9_999_999_000,
            sum_ns: 99_999_000 * 99_999_999,
        };
        let line = stats_line(&widest, "tick lateness");
        assert_eq!(line.len(), 79, "{line}");
    }

    #[test]
    fn figures_count_cycles_and_leave_missed_ones_out_of_the_round_trip() {
        let mut figures = RunProgress::default();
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
        assert_eq!(cycle_rate(&figures), None, "no cycle started");
        figures.started_ns = 1_000_000_000;
        figures.posted_ns = 1_002_000_000;
        assert_eq!(cycle_rate(&figures), Some(2_000.0), "4 cycles in 2 ms");
        let lines = figures_lines(&figures, true);
        assert!(lines.starts_with("round trip    C:        2"), "{lines}");
        assert!(
            lines.contains("\ntick lateness C:        4 Min    0.0"),
            "{lines}"
        );
        // Lockstep shows the round trip only and keeps no tick lateness.
        let mut lockstep = RunProgress::default();
        lockstep.record(&telemetry(0, 1_000, 3_000, 0), false);
        assert_eq!(figures_lines(&lockstep, false).lines().count(), 1);
        assert_eq!(lockstep.tick_lateness.count, 0);
    }
}
