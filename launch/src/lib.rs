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
use runtime::private::{InstanceLock, WorkDir};
use runtime::report::RunReport;
use runtime::scenario::{Mode, Scenario};

pub use crate::child::ChildCommand;
pub use crate::child::ExternalCommand;
use crate::child::{
    describe, spawn, spawn_external, spawn_program, stop_all, wait_for_change, Supervised,
};
pub use crate::progress::Display;
use crate::progress::Progress;
pub use crate::resolve::{resolve_scenario, validate_scenario, RunArgs, RunCommandArgs};

mod child;
pub mod progress;
pub mod remote;
mod resolve;

/// The outcome of `hil run`.
pub struct RunOutcome {
    /// The plant-server's report, if it wrote one (also when the run failed: a crashed
    /// controller, a timeout or Ctrl-C still leave the report of what ran).
    pub report: Option<RunReport>,
    /// Why the run failed, if it did (exit code 1); a fault the plant reported is not a
    /// failure of the run but its result (exit code 3).
    pub error: Option<anyhow::Error>,
    /// The working directory (scenario and report files); removed unless kept.
    pub workdir: PathBuf,
    /// The figures of `--plot`, if asked for and the run ended with a report.
    pub plots: Option<anyhow::Result<plot::PlotOutcome>>,
}

impl RunOutcome {
    /// The exit code of `hil run`: 1 if the run failed, else 3 if the plant ended it with a
    /// fault, else 0.
    pub fn exit_code(&self) -> i32 {
        if self.error.is_some() || matches!(self.plots, Some(Err(_))) {
            runtime::process::EXIT_ERROR
        } else if self.report.as_ref().is_some_and(|r| r.fault.is_some()) {
            runtime::process::EXIT_FAULT
        } else {
            runtime::process::EXIT_OK
        }
    }

    /// Prints what `hil run` prints: the report (text or JSON) on stdout, then on stderr the
    /// kept working directory, the figures and the error; returns the exit code.
    pub fn print(&self, json: bool, keep_workdir: bool) -> i32 {
        if let Some(report) = &self.report {
            if let Err(e) = runtime::report::print_table(report, json, |r| r.render_text()) {
                eprintln!("hil: error: {e}");
                return runtime::process::EXIT_ERROR;
            }
        }
        if keep_workdir {
            eprintln!("hil: working directory kept at {}", self.workdir.display());
        }
        match &self.plots {
            Some(Ok(plots)) => plots
                .lines()
                .iter()
                .for_each(|l| eprintln!("hil: plot: {l}")),
            Some(Err(e)) => eprintln!("hil: error: {}", runtime::describe_error(e.as_ref())),
            None => {}
        }
        if let Some(e) = &self.error {
            eprintln!("hil: error: {}", runtime::describe_error(e.as_ref()));
        }
        self.exit_code()
    }

    /// The report of a run that must have succeeded (benchmarks, experiments): the error,
    /// if any, else the report.
    pub fn into_report(self) -> anyhow::Result<RunReport> {
        if let Some(e) = self.error {
            return Err(e);
        }
        self.report
            .context("the run ended without a report from the plant-server")
    }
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

/// Longest supervision timeout `--timeout-s` takes [s] (a year: far beyond any run, far
/// below what a nanosecond clock can hold).
pub const MAX_TIMEOUT_S: f64 = 365.0 * 24.0 * 3600.0;

/// Checks a supervision timeout: finite, positive, at most [`MAX_TIMEOUT_S`].
pub fn check_timeout_s(value: f64) -> Result<f64, String> {
    if value.is_finite() && value > 0.0 && value <= MAX_TIMEOUT_S {
        Ok(value)
    } else {
        Err(format!(
            "must be a number of seconds in (0, {MAX_TIMEOUT_S}] (got {value})"
        ))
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
    /// Serve the run live over the Foxglove WebSocket protocol on this address (`hil-live`).
    pub live: Option<String>,
    /// The `hil` executable started as the plant-server, controller and recorder processes
    /// (its hidden subcommands); this executable if `None`. A program that is not `hil`
    /// itself (a test binary using `hiltest`) names the `hil` to start here.
    pub hil_exe: Option<PathBuf>,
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

/// Runs a resolved scenario: takes the instance, starts, supervises and stops the
/// processes. `Err` only when nothing could be started; once processes ran, what went
/// wrong is in [`RunOutcome::error`], next to the report.
pub fn run_scenario(scenario: &Scenario, options: &RunOptions) -> anyhow::Result<RunOutcome> {
    let timeout_s = match options.timeout_s {
        Some(t) => check_timeout_s(t).map_err(|m| anyhow::anyhow!("--timeout-s {m}"))?,
        None => default_timeout_s(scenario),
    };
    let plot = options.plot.as_deref();
    if let Some(dir) = plot {
        plot::prepare_output_dir(dir, "--plot")?;
    }
    if let Some(can) = &scenario.can {
        check_can_interface(&can.interface)?;
    }
    let hil_exe = match &options.hil_exe {
        Some(exe) => exe.clone(),
        None => std::env::current_exe().context("cannot find the hil executable")?,
    };
    let stop = runtime::signals::install_stop_flag();
    let instance = scenario
        .run
        .instance
        .clone()
        .unwrap_or_else(|| runtime::names::unique_instance("run"));
    // One run per instance: a second one fails here, before it starts anything.
    let _lock = InstanceLock::acquire(&instance, "hil run")?;
    runtime::private::remove_stale_workdirs(&instance);
    let mut workdir = WorkDir::create(&instance)?;
    let scenario_path = workdir.write_new("scenario.toml", scenario.to_toml().as_bytes())?;
    let report_path = workdir.path().join("report.json");
    let record = options
        .record
        .clone()
        .or_else(|| plot.map(|_| workdir.path().join("recording.mcap")));

    let error = supervise(
        scenario,
        &instance,
        RunFiles {
            scenario: &scenario_path,
            report: &report_path,
            hil_exe: &hil_exe,
        },
        Duration::from_secs_f64(timeout_s),
        stop,
        Observers {
            record: record.as_deref(),
            display: options.display,
            live: options.live.as_deref(),
        },
    )
    .err();
    // Whatever happened, remove what dead processes of this instance (and of the bus's, over
    // CAN) left in shared memory.
    let bus = scenario.can.as_ref().map(|_| bus_instance(&instance));
    for instance in std::iter::once(&instance).chain(bus.as_ref()) {
        if let Err(e) = runtime::ipc::cleanup_instance(instance) {
            eprintln!("hil: warning: {}", runtime::describe_error(&e));
        }
    }
    let report = read_report(&report_path);
    let (report, error) = match (report, error) {
        (Ok(report), error) => (Some(report), error),
        (Err(_), Some(error)) => (None, Some(error)),
        (Err(e), None) => (None, Some(e)),
    };
    let plots = match (&report, &error, plot, &record) {
        (Some(_), None, Some(dir), Some(file)) => Some(plot::plot_recording(file, dir, "--plot")),
        _ => None,
    };
    let workdir = if options.keep_workdir {
        workdir.keep()
    } else {
        workdir.path().to_path_buf()
    };
    Ok(RunOutcome {
        report,
        error,
        workdir,
        plots,
    })
}

/// A run over CAN needs its interface: checked before anything starts.
fn check_can_interface(interface: &str) -> anyhow::Result<()> {
    if Path::new("/sys/class/net").join(interface).exists() {
        return Ok(());
    }
    bail!(
        "can.interface: there is no network interface {interface:?} on this machine (a virtual \
         CAN bus: `ip link add dev {interface} type vcan && ip link set {interface} up`; the \
         kernel needs the vcan module)"
    )
}

fn read_report(path: &Path) -> anyhow::Result<RunReport> {
    let text = runtime::scenario::read_limited(path, MAX_REPORT_BYTES).with_context(|| {
        format!(
            "plant-server finished without writing its report {}",
            path.display()
        )
    })?;
    serde_json::from_str::<RunReport>(&text).context("cannot parse the plant-server report")
}

/// The plant-server's report is a few kB; anything beyond this is not a report.
const MAX_REPORT_BYTES: u64 = 16 << 20;

/// The files of a run: the resolved scenario the children read, the report the plant
/// writes, and the executable started as the children.
#[derive(Debug, Clone, Copy)]
struct RunFiles<'a> {
    /// The resolved scenario in the working directory.
    scenario: &'a Path,
    /// Where the plant writes its JSON report.
    report: &'a Path,
    /// The `hil` executable.
    hil_exe: &'a Path,
}

/// What watches a run besides the plant and the controllers.
#[derive(Debug, Clone, Copy)]
struct Observers<'a> {
    /// Record the run to this MCAP file (a `hil record` child).
    record: Option<&'a Path>,
    /// Whether to show the progress display.
    display: Display,
    /// Serve the run live on this address (a `hil-live` child).
    live: Option<&'a str>,
}

/// The instance the master bridge serves to the controllers of a run over CAN.
pub fn bus_instance(instance: &str) -> String {
    format!("{instance}-bus")
}

/// How long the plant-server may take to end its run and write its report once the
/// launcher asked it to (SIGTERM) [s].
const PLANT_STOP: Duration = Duration::from_secs(5);
/// How long a child that left cleanly (code 0) may precede the plant's exit.
const CLEAN_EXIT_GRACE: Duration = Duration::from_secs(2);
/// How long controllers may take to leave after the end-of-run sample.
const CONTROLLER_GRACE: Duration = Duration::from_secs(3);
/// How long the recorder may take after the plant finished to drain and close its file.
const RECORDER_DRAIN: Duration = Duration::from_secs(10);

/// Starts the run's processes and supervises them until the plant-server is gone. `Ok`:
/// the plant ended the run (completed or with a fault it reported) and every process left
/// as it should. On a crashed child, Ctrl-C or the timeout, the plant is asked to end the
/// run (SIGTERM: it writes its report of what ran) and the cause is returned. Processes the
/// launcher itself had to stop are not failures.
fn supervise(
    scenario: &Scenario,
    instance: &str,
    files: RunFiles<'_>,
    timeout: Duration,
    stop: &std::sync::atomic::AtomicBool,
    observers: Observers<'_>,
) -> anyhow::Result<()> {
    let RunFiles {
        scenario: scenario_path,
        report: report_path,
        hil_exe,
    } = files;
    let Observers {
        record,
        display,
        live,
    } = observers;
    // Programs outside `hil` are looked up first: a missing one fails before anything runs.
    let zenoh_program = match &scenario.remote {
        Some(_) => Some(runtime::process::sibling_executable(
            hil_exe,
            remote::ZENOH_PROGRAM,
            remote::ZENOH_PROGRAM,
        )?),
        None => None,
    };
    let live_program = match live {
        Some(addr) => Some({
            remote::split_live_addr(addr)?;
            runtime::process::sibling_executable(
                hil_exe,
                remote::LIVE_PROGRAM,
                remote::LIVE_PROGRAM,
            )?
        }),
        None => None,
    };
    // The recorder and the controllers start first and wait for the plant's services; the
    // plant is told their pids (only those may command), then waits for all of them.
    let mut recorder = match record {
        Some(out) => Some(spawn(
            hil_exe,
            "recorder",
            &ChildCommand::Recorder(recording::recorder::RecordArgs {
                instance: instance.to_string(),
                out: out.to_path_buf(),
                scenario: Some(scenario_path.to_path_buf()),
            }),
        )?),
        None => None,
    };
    let mut children: Vec<Supervised> = Vec::new();
    // Over CAN the controllers live in the master bridge's instance; the plant's only
    // command publisher is the drive-sim bridge.
    let controller_instance = match &scenario.can {
        Some(_) => bus_instance(instance),
        None => instance.to_string(),
    };
    let mut start = || -> anyhow::Result<()> {
        let mut bus_pids = Vec::new();
        if let Some(can) = &scenario.can {
            let bridge = |role, instance: &str| can_bridge::cli::Args {
                role,
                iface: can.interface.clone(),
                instance: instance.to_string(),
                scenario: Some(scenario_path.to_path_buf()),
                controller_index: 0,
                log: None,
                bitrate: can.bitrate,
                emulate_bitrate: can.emulate_bitrate,
                bus_clock: false,
            };
            let mut drive_sim = spawn(
                hil_exe,
                &format!("CAN drive-sim on {}", can.interface),
                &ChildCommand::CanBridge(bridge(can_bridge::cli::Role::DriveSim, instance)),
            )?;
            drive_sim.passes_plant_fault = true;
            bus_pids.push(drive_sim.child.id());
            children.push(drive_sim);
            children.push(spawn(
                hil_exe,
                &format!("CAN master on {}", can.interface),
                &ChildCommand::CanBridge(bridge(
                    can_bridge::cli::Role::Master,
                    &controller_instance,
                )),
            )?);
        }
        let mut attached = false;
        for (idx, c) in scenario.controllers.iter().enumerate() {
            let role = format!("controller {} (law {})", c.id, c.law);
            if scenario.is_remote(c.id) {
                continue;
            }
            if !c.is_external() {
                children.push(spawn(
                    hil_exe,
                    &role,
                    &ChildCommand::Controller(controllers::cli::Args {
                        scenario: Some(scenario_path.to_path_buf()),
                        instance: Some(controller_instance.clone()),
                        index: idx,
                        law: None,
                    }),
                )?);
                continue;
            }
            let mut config = hil_sdk::Config::for_scenario(scenario, idx, &controller_instance)
                .context("the controller is in the scenario")?;
            config.scenario = Some(scenario_path.to_path_buf());
            let cpu =
                runtime::clock::role_cpu(&scenario.run.rt, runtime::clock::Role::Controller(idx));
            let external = ExternalCommand::new(c, &config, cpu).with_hil_exe(hil_exe);
            if c.attach {
                attached = true;
                eprintln!(
                    "hil: controller {} is attached: the plant waits {} s for it; start it with\n  {}",
                    c.id,
                    scenario.run.startup_timeout_s,
                    external.shell_line("<your controller>")
                );
            } else {
                let role = format!("controller {} ({})", c.id, external.argv[0]);
                children.push(spawn_external(&role, &external)?);
            }
        }
        if let (Some(program), Some(remote)) = (&zenoh_program, &scenario.remote) {
            // The plant side of the Zenoh bridge publishes the remote controllers' Commands:
            // its pid is one the plant expects.
            let args = remote::ZenohPlantArgs {
                scenario: scenario_path.to_path_buf(),
                instance: instance.to_string(),
            };
            let role = format!("zenoh bridge for controller(s) {:?}", remote.controllers);
            children.push(spawn_program(&role, program, &args.argv())?);
        }
        // An attached controller's pid is not known: then the start handshake takes the
        // publishers connected at the start (the port limits leave no room for others).
        let expect_pids = if scenario.can.is_some() {
            bus_pids
        } else if attached {
            Vec::new()
        } else {
            children.iter().map(|c| c.child.id()).collect()
        };
        let mut n_monitors = 0;
        if let (Some(program), Some(addr)) = (&live_program, live) {
            let args = remote::LiveArgs {
                instance: instance.to_string(),
                addr: addr.to_string(),
                rate_hz: remote::DEFAULT_LIVE_RATE_HZ,
                startup_timeout_s: scenario.run.startup_timeout_s,
            };
            children.push(spawn_program("live view", program, &args.argv())?);
            n_monitors += 1;
        }
        children.insert(
            0,
            spawn(
                hil_exe,
                "plant-server",
                &ChildCommand::PlantServer(plant_server::cli::Args {
                    scenario: Some(scenario_path.to_path_buf()),
                    instance: Some(instance.to_string()),
                    report_json: Some(report_path.to_path_buf()),
                    json: false,
                    expect_recorders: usize::from(record.is_some()),
                    expect_monitors: n_monitors,
                    expect_pids,
                }),
            )?,
        );
        Ok(())
    };
    if let Err(e) = start() {
        children.extend(recorder.take());
        stop_all(&mut children);
        return Err(e);
    }
    // On a terminal, a progress bar with live round-trip figures (read from the plant's
    // progress board). Dropped, and so cleared, when this returns.
    let startup = Duration::from_secs_f64(scenario.run.startup_timeout_s);
    let progress = Progress::start(
        display,
        instance,
        scenario.n_cycles(),
        scenario.run.mode == Mode::Realtime,
        startup,
    );

    let started = Instant::now();
    let mut clean_exit_at: Option<Instant> = None;
    let failure = loop {
        if stop.load(Ordering::Relaxed) {
            break Some(anyhow::anyhow!("interrupted"));
        }
        if started.elapsed() > timeout {
            break Some(anyhow::anyhow!(
                "timeout: the run did not finish within {:.1} s",
                timeout.as_secs_f64()
            ));
        }
        if let Some(status) = children[0].poll()? {
            // 0: run complete; 3: the plant ended the run with a fault (reported).
            if status.code() == Some(runtime::process::EXIT_OK)
                || status.code() == Some(runtime::process::EXIT_FAULT)
            {
                break None;
            }
            break Some(anyhow::anyhow!(
                "plant-server failed ({})",
                describe(status)
            ));
        }
        // A controller or the recorder that leaves while the plant runs has crashed. They
        // leave with code 0 on the end-of-run sample, possibly a moment before the plant is
        // reaped: a clean exit counts only if the plant still runs 2 s later.
        let now = Instant::now();
        let crashed = children[1..]
            .iter_mut()
            .chain(recorder.iter_mut())
            .find_map(|child| match child.poll() {
                Ok(Some(status))
                    if !ends_cleanly(child, status)
                        || *clean_exit_at.get_or_insert(now) + CLEAN_EXIT_GRACE < now =>
                {
                    Some(format!(
                        "{} exited before the run ended ({})",
                        child.role,
                        describe(status)
                    ))
                }
                _ => None,
            });
        if let Some(message) = crashed {
            break Some(anyhow::anyhow!(message));
        }
        // Sleep until a child leaves, a stop is asked, the run's timeout or the end of a
        // clean exit's grace: nothing else changes what this loop decides.
        let mut next_look = (started + timeout).saturating_duration_since(now);
        if let Some(at) = clean_exit_at {
            next_look = next_look.min((at + CLEAN_EXIT_GRACE).saturating_duration_since(now));
        }
        wait_for_change(children.iter().chain(recorder.iter()), next_look);
    };
    drop(progress);

    if let Some(failure) = failure {
        // Ask the plant to end the run and write the report of what ran, then stop the rest.
        // The recorder gets its drain time: it closes a valid file with what it has.
        let plant = &mut children[0];
        plant.signal(libc::SIGTERM);
        wait_for_exit(std::slice::from_mut(plant), PLANT_STOP);
        children.extend(recorder.take().map(|mut r| {
            wait_for_exit(std::slice::from_mut(&mut r), RECORDER_DRAIN);
            r
        }));
        stop_all(&mut children);
        return Err(anyhow::anyhow!(
            "{}; {}",
            runtime::describe_error(failure.as_ref()),
            stopped_text(&children)
        ));
    }

    // Controllers leave on the end-of-run sample; give them a moment, then stop them (a
    // stopped or hung controller is not a failure of the run: the plant has reported).
    wait_for_exit(&mut children[1..], CONTROLLER_GRACE);
    let failed_controllers: Vec<String> = children[1..]
        .iter()
        .filter_map(|c| match c.status {
            Some(status) if !ends_cleanly(c, status) => Some(format!(
                "{} failed at the end of the run ({})",
                c.role,
                describe(status)
            )),
            _ => None,
        })
        .collect();
    stop_all(&mut children);
    if let Some(rec) = recorder.as_mut() {
        // The recorder leaves once it has drained the end of the run and closed the file; a
        // stopped one is continued so that it can (the run is over: it only writes).
        if rec.is_stopped() {
            rec.signal(libc::SIGCONT);
            rec.stopped_by_launcher = false;
        }
        wait_for_exit(std::slice::from_mut(rec), RECORDER_DRAIN);
        let finished = rec.status;
        stop_all(std::slice::from_mut(rec));
        match finished {
            None => bail!(
                "recorder did not finish within {} s after the run; stopped it: the recording \
                 may be cut off (`hil inspect` says how much was recovered)",
                RECORDER_DRAIN.as_secs()
            ),
            Some(status) if !status.success() => bail!(
                "recorder failed ({}): the recording is incomplete",
                describe(status)
            ),
            Some(_) => {}
        }
    }
    if let Some(first) = failed_controllers.into_iter().next() {
        bail!(first);
    }
    Ok(())
}

/// Whether a child's exit after the run is a clean one: success, or a CAN drive-sim that
/// passes the plant's fault on (exit code 3).
fn ends_cleanly(child: &Supervised, status: std::process::ExitStatus) -> bool {
    status.success()
        || (child.passes_plant_fault && status.code() == Some(runtime::process::EXIT_FAULT))
}

/// Polls `children` until each has exited or `limit` has passed.
/// A stopped child (SIGSTOP) does not count as leaving: the wait ends when every child
/// still running is stopped.
fn wait_for_exit(children: &mut [Supervised], limit: Duration) {
    let started = Instant::now();
    while started.elapsed() < limit {
        let mut leaving = false;
        for child in children.iter_mut() {
            leaving |= matches!(child.poll(), Ok(None)) && !child.is_stopped();
        }
        if !leaving {
            return;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
}

/// Which processes the launcher had to stop, for the error line.
fn stopped_text(children: &[Supervised]) -> String {
    let stopped: Vec<&str> = children
        .iter()
        .filter(|c| c.stopped_by_launcher)
        .map(|c| c.role.as_str())
        .collect();
    if stopped.is_empty() {
        "every other process had exited".to_string()
    } else {
        format!("the launcher stopped {}", stopped.join(", "))
    }
}
