//! Launching a run (`hil run`): resolves and validates a scenario, starts plant-server,
//! controller and recorder processes, supervises them, shows the progress display, and
//! returns the plant's report.
//!
//! Children are this same executable started with the hidden `plant-server` / `controller`
//! subcommands, so `cargo run --bin hil` is all a user builds. Each child gets
//! PR_SET_PDEATHSIG so it dies with the launcher; on Ctrl-C, a crashed child or a timeout the
//! launcher stops the rest (SIGTERM, then SIGKILL) and removes what dead processes left in
//! shared memory.
#![deny(missing_docs)]

use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use runtime::report::RunReport;
use runtime::scenario::{Mode, Scenario};

pub use crate::child::ChildCommand;
use crate::child::{describe, spawn, stop_all};
pub use crate::progress::Display;
use crate::progress::Progress;
pub use crate::resolve::{resolve_scenario, RunArgs, RunCommandArgs};

mod child;
pub mod progress;
mod resolve;

/// The outcome of `hil run`.
pub struct RunOutcome {
    /// The plant-server's report.
    pub report: RunReport,
    /// The working directory (scenario and report files).
    pub workdir: PathBuf,
    /// The figures of `--plot`, if asked for and the run ended with a report.
    pub plots: Option<anyhow::Result<plot::PlotOutcome>>,
}

/// Default supervision timeout: startup plus the expected wall time with a wide margin.
fn default_timeout_s(scenario: &Scenario) -> f64 {
    let startup = scenario.run.startup_timeout_s;
    match scenario.run.mode {
        Mode::Realtime => startup + 30.0 + 2.0 * scenario.run.duration_s,
        // Lockstep runs far above 1000 cycles/s even under emulation.
        Mode::Lockstep => startup + 60.0 + scenario.n_cycles() as f64 / 1000.0,
    }
}

/// How to run a resolved scenario, besides the scenario itself.
#[derive(Debug, Clone, Default)]
pub struct RunOptions {
    /// Give up after this many wall-clock seconds (default: from the scenario).
    pub timeout_s: Option<f64>,
    /// Keep the working directory (scenario, report) instead of removing it.
    pub keep_workdir: bool,
    /// Record the run to this MCAP file (a recorder child, started before the plant).
    pub record: Option<PathBuf>,
    /// Write the figures of the recording into this directory at the end; with `plot` but
    /// no `record`, the recording goes to the working directory.
    pub plot: Option<PathBuf>,
    /// Whether to show the progress display.
    pub display: Display,
}

impl RunOptions {
    /// The options of a benchmark: no progress display, so it never changes the figures.
    pub fn benchmark() -> Self {
        Self {
            display: Display::Never,
            ..Self::default()
        }
    }
}

/// Runs a resolved scenario: starts, supervises and stops the processes.
pub fn run_scenario(scenario: &Scenario, options: &RunOptions) -> anyhow::Result<RunOutcome> {
    run_scenario_with(scenario, options)
}

fn run_scenario_with(scenario: &Scenario, options: &RunOptions) -> anyhow::Result<RunOutcome> {
    let RunOptions {
        timeout_s,
        keep_workdir,
        record,
        plot,
        display,
    } = options;
    let (timeout_s, keep_workdir, display) = (*timeout_s, *keep_workdir, *display);
    let plot = plot.as_deref();
    if let Some(dir) = plot {
        plot::prepare_output_dir(dir, "--plot")?;
    }
    let stop = runtime::signals::install_stop_flag();
    let instance = scenario
        .run
        .instance
        .clone()
        .unwrap_or_else(|| runtime::names::unique_instance("run"));
    let workdir = std::env::temp_dir().join(format!("gantry-hil-{instance}"));
    std::fs::create_dir_all(&workdir)
        .with_context(|| format!("cannot create {}", workdir.display()))?;
    let scenario_path = workdir.join("scenario.toml");
    let report_path = workdir.join("report.json");
    let _ = std::fs::remove_file(&report_path);
    std::fs::write(&scenario_path, scenario.to_toml())
        .with_context(|| format!("cannot write {}", scenario_path.display()))?;
    let record = record
        .clone()
        .or_else(|| plot.map(|_| workdir.join("recording.mcap")));

    let result = supervise(
        scenario,
        &instance,
        &scenario_path,
        &report_path,
        timeout_s,
        stop,
        Observers {
            record: record.as_deref(),
            display,
        },
    );
    // Whatever happened, remove what dead processes of this instance left in shared memory.
    if let Err(e) = runtime::ipc::cleanup_instance(&instance) {
        eprintln!("hil: warning: {e}");
    }
    let report = result.and_then(|()| {
        let text = std::fs::read_to_string(&report_path).with_context(|| {
            format!(
                "plant-server finished without writing its report {}",
                report_path.display()
            )
        })?;
        serde_json::from_str::<RunReport>(&text).context("cannot parse the plant-server report")
    });
    let plots = match (&report, plot, &record) {
        (Ok(_), Some(dir), Some(file)) => Some(plot::plot_recording(file, dir, "--plot")),
        _ => None,
    };
    if !keep_workdir {
        let _ = std::fs::remove_dir_all(&workdir);
    }
    Ok(RunOutcome {
        report: report?,
        workdir,
        plots,
    })
}

/// What watches a run besides the plant and the controllers.
#[derive(Debug, Clone, Copy)]
struct Observers<'a> {
    /// Record the run to this MCAP file (a `hil record` child).
    record: Option<&'a Path>,
    /// Whether to show the progress display.
    display: Display,
}

fn supervise(
    scenario: &Scenario,
    instance: &str,
    scenario_path: &Path,
    report_path: &Path,
    timeout_s: Option<f64>,
    stop: &std::sync::atomic::AtomicBool,
    observers: Observers<'_>,
) -> anyhow::Result<()> {
    let Observers { record, display } = observers;
    // The recorder subscribes before the plant starts; the plant waits for it before cycle 0.
    let mut recorder = match record {
        Some(out) => Some(spawn(
            "recorder",
            &ChildCommand::Recorder(recording::recorder::RecordArgs {
                instance: instance.to_string(),
                out: out.to_path_buf(),
                scenario: Some(scenario_path.to_path_buf()),
            }),
        )?),
        None => None,
    };
    // On a terminal, a progress bar with live round-trip figures (one more telemetry
    // subscriber; the plant waits for it too). Dropped, and so cleared, when this returns.
    let progress = match display {
        Display::OnTerminal => Progress::start_on_terminal(
            instance,
            scenario.n_cycles(),
            scenario.run.mode == Mode::Realtime,
        ),
        Display::Never => None,
    };
    let mut children = vec![spawn(
        "plant-server",
        &ChildCommand::PlantServer(plant_server::cli::Args {
            scenario: Some(scenario_path.to_path_buf()),
            instance: Some(instance.to_string()),
            report_json: Some(report_path.to_path_buf()),
            json: false,
            expect_recorders: usize::from(recorder.is_some()),
            expect_monitors: usize::from(progress.is_some()),
        }),
    )?];
    for (idx, c) in scenario.controllers.iter().enumerate() {
        let role = format!("controller {} (law {})", c.id, c.law);
        match spawn(
            &role,
            &ChildCommand::Controller(controllers::cli::Args {
                scenario: Some(scenario_path.to_path_buf()),
                instance: Some(instance.to_string()),
                index: idx,
                law: None,
            }),
        ) {
            Ok(child) => children.push(child),
            Err(e) => {
                stop_all(&mut children);
                return Err(e);
            }
        }
    }

    let timeout = Duration::from_secs_f64(timeout_s.unwrap_or_else(|| default_timeout_s(scenario)));
    let started = Instant::now();
    let mut clean_exit_at: Option<Instant> = None;
    let outcome = loop {
        if stop.load(Ordering::Relaxed) {
            break Err(anyhow::anyhow!("interrupted: stopped all processes"));
        }
        if started.elapsed() > timeout {
            break Err(anyhow::anyhow!(
                "timeout: the run did not finish within {:.1} s; stopped all processes",
                timeout.as_secs_f64()
            ));
        }
        let plant_status = children[0].poll()?;
        let mut crashed = None;
        for child in children.iter_mut().skip(1) {
            if let Some(status) = child.poll()? {
                // A controller leaves with code 0 on the end-of-run sample, possibly a moment
                // before the plant-server is reaped; anything else while the plant runs is a
                // crash. A clean exit with the plant still running 2 s later is one too.
                let early_clean_exit = status.success()
                    && *clean_exit_at.get_or_insert_with(Instant::now) + Duration::from_secs(2)
                        < Instant::now();
                if plant_status.is_none() && (!status.success() || early_clean_exit) {
                    crashed = Some(format!(
                        "{} exited before the run ended ({})",
                        child.role,
                        describe(status)
                    ));
                    break;
                }
            }
        }
        if let Some(rec) = recorder.as_mut() {
            if let (Some(status), None) = (rec.poll()?, plant_status) {
                // Like a controller, the recorder leaves with code 0 after the end-of-run
                // sample, and on a loaded machine that can be before the plant-server is
                // reaped: only a failure, or a clean exit 2 s before the plant's, is a crash.
                let early_clean_exit = status.success()
                    && *clean_exit_at.get_or_insert_with(Instant::now) + Duration::from_secs(2)
                        < Instant::now();
                if !status.success() || early_clean_exit {
                    crashed.get_or_insert(format!(
                        "recorder exited before the run ended ({})",
                        describe(status)
                    ));
                }
            }
        }
        if let Some(message) = crashed {
            break Err(anyhow::anyhow!("{message}; stopped all processes"));
        }
        if let Some(status) = plant_status {
            // 0: run complete; 3: the plant ended the run with a fault (reported).
            if status.code() == Some(0) || status.code() == Some(3) {
                break Ok(());
            }
            break Err(anyhow::anyhow!(
                "plant-server failed ({}); stopped all processes",
                describe(status)
            ));
        }
        std::thread::sleep(Duration::from_millis(5));
    };

    // Controllers leave on the end-of-run sample; give them a moment, then stop them.
    let grace = Instant::now();
    while grace.elapsed() < Duration::from_secs(3) {
        let mut all_done = true;
        for child in children.iter_mut() {
            all_done &= child.poll()?.is_some();
        }
        if all_done {
            break;
        }
        if outcome.is_err() {
            break;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    stop_all(&mut children);
    if let Some(rec) = recorder.as_mut() {
        // The recorder leaves once it has drained the end of the run and closed the file.
        let drain = Instant::now();
        while outcome.is_ok() && rec.poll()?.is_none() && drain.elapsed() < RECORDER_DRAIN {
            std::thread::sleep(Duration::from_millis(5));
        }
        let finished = rec.status;
        stop_all(std::slice::from_mut(rec));
        if outcome.is_ok() {
            match finished {
                None => bail!(
                    "recorder did not finish within {} s after the run; stopped it",
                    RECORDER_DRAIN.as_secs()
                ),
                Some(status) if !status.success() => bail!(
                    "recorder failed ({}): the recording is incomplete",
                    describe(status)
                ),
                Some(_) => {}
            }
        }
    }
    if outcome.is_ok() {
        for child in &children[1..] {
            if let Some(status) = child.status {
                if !status.success() {
                    bail!(
                        "{} failed at the end of the run ({})",
                        child.role,
                        describe(status)
                    );
                }
            }
        }
    }
    outcome
}

/// How long the recorder may take after the plant finished to drain and close its file.
const RECORDER_DRAIN: Duration = Duration::from_secs(10);
