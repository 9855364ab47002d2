//! Launching a run (`hil run`): resolves and validates a scenario, starts plant-server,
//! controller and recorder processes, supervises them, shows the progress display, and
//! returns the plant's report.
//!
//! Children are this same executable started with the hidden `plant-server` / `controller`
//! subcommands, so `cargo run --bin hil` is all a user builds. Each child gets
//! PR_SET_PDEATHSIG so it dies with the launcher; on Ctrl-C, a crashed child or a timeout the
//! launcher stops the rest (SIGTERM, then SIGKILL) and removes what dead processes left in
//! shared memory.

use std::path::{Path, PathBuf};
use std::process::{Child, ExitStatus, Stdio};
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use runtime::report::RunReport;
use runtime::scenario::{Mode, Scenario};

pub use crate::progress::Display;
use crate::progress::Progress;

pub mod progress;

/// `hil run` arguments.
#[derive(Debug, Clone, clap::Args)]
pub struct RunArgs {
    /// Scenario file (TOML); the built-in default scenario if absent.
    #[arg(long)]
    pub scenario: Option<PathBuf>,
    /// Plant model, overriding the scenario (gantry6, ...).
    #[arg(long)]
    pub plant: Option<String>,
    /// Control law of every controller, overriding the scenario (gslqr, ...).
    #[arg(long)]
    pub controller: Option<String>,
    /// Cycle rate [Hz], overriding the scenario.
    #[arg(long)]
    pub rate_hz: Option<f64>,
    /// Simulated duration [s], overriding the scenario.
    #[arg(long)]
    pub duration_s: Option<f64>,
    /// realtime or lockstep, overriding the scenario.
    #[arg(long)]
    pub mode: Option<Mode>,
    /// Load position along the beam [m], overriding the scenario.
    #[arg(long)]
    pub load_position_m: Option<f64>,
    /// Instance name (service prefix); unique by default.
    #[arg(long)]
    pub instance: Option<String>,
    /// Give up after this many wall-clock seconds (default: from the scenario).
    #[arg(long)]
    pub timeout_s: Option<f64>,
    /// Print the report as one JSON object.
    #[arg(long)]
    pub json: bool,
    /// Keep the working directory (scenario, report) and print its path.
    #[arg(long)]
    pub keep_workdir: bool,
}

/// `hil run` arguments: the scenario ([`RunArgs`]) plus where to record the run.
#[derive(Debug, Clone, clap::Args)]
pub struct RunCommandArgs {
    /// The run.
    #[command(flatten)]
    pub run: RunArgs,
    /// Record the run to this MCAP file (a `hil record` child, started before the plant).
    #[arg(long)]
    pub record: Option<PathBuf>,
    /// At the end of the run, write the figures of `hil plot` into DIR (from the --record
    /// file, or from a recording in the working directory if --record is not given).
    #[arg(long, value_name = "DIR")]
    pub plot: Option<PathBuf>,
}

/// Loads the scenario and applies the command-line overrides, then validates everything,
/// including the model and the laws, before any process starts.
pub fn resolve_scenario(args: &RunArgs) -> anyhow::Result<Scenario> {
    let (mut scenario, origin) = match &args.scenario {
        Some(path) => (Scenario::from_file(path)?, path.display().to_string()),
        None => (
            Scenario::default_scenario(),
            "built-in default scenario".to_string(),
        ),
    };
    if let Some(plant) = &args.plant {
        scenario.plant.model = plant.clone();
    }
    if let Some(law) = &args.controller {
        for c in &mut scenario.controllers {
            c.law = law.clone();
        }
    }
    if let Some(rate) = args.rate_hz {
        scenario.run.rate_hz = rate;
    }
    if let Some(duration) = args.duration_s {
        scenario.run.duration_s = duration;
    }
    if let Some(mode) = args.mode {
        scenario.run.mode = mode;
    }
    if let Some(pos) = args.load_position_m {
        scenario.plant.load_position_m = Some(pos);
    }
    if let Some(instance) = &args.instance {
        scenario.run.instance = Some(instance.clone());
    }
    let origin = if args_override_anything(args) {
        format!("{origin} with command-line overrides")
    } else {
        origin
    };
    scenario.validate(&origin)?;
    plant_server::server::build_plant(&scenario).with_context(|| origin.clone())?;
    for idx in 0..scenario.controllers.len() {
        controllers::process::build_for_scenario(&scenario, idx).with_context(|| origin.clone())?;
    }
    Ok(scenario)
}

fn args_override_anything(args: &RunArgs) -> bool {
    args.plant.is_some()
        || args.controller.is_some()
        || args.rate_hz.is_some()
        || args.duration_s.is_some()
        || args.mode.is_some()
        || args.load_position_m.is_some()
}

/// A supervised child process.
struct Supervised {
    role: String,
    child: Child,
    status: Option<ExitStatus>,
}

impl Supervised {
    fn poll(&mut self) -> anyhow::Result<Option<ExitStatus>> {
        if self.status.is_none() {
            self.status = self
                .child
                .try_wait()
                .with_context(|| format!("cannot wait for {}", self.role))?;
        }
        Ok(self.status)
    }

    fn signal(&self, signal: libc::c_int) {
        if self.status.is_none() {
            // SAFETY: kill with a pid we spawned and have not reaped yet.
            unsafe { libc::kill(self.child.id() as libc::pid_t, signal) };
        }
    }
}

fn describe(status: ExitStatus) -> String {
    use std::os::unix::process::ExitStatusExt;
    match (status.code(), status.signal()) {
        (Some(code), _) => format!("exit code {code}"),
        (None, Some(sig)) => format!("signal {sig} ({})", signal_name(sig)),
        _ => "unknown status".to_string(),
    }
}

fn signal_name(sig: i32) -> &'static str {
    match sig {
        libc::SIGKILL => "SIGKILL",
        libc::SIGTERM => "SIGTERM",
        libc::SIGINT => "SIGINT",
        libc::SIGSEGV => "SIGSEGV",
        libc::SIGABRT => "SIGABRT",
        libc::SIGBUS => "SIGBUS",
        libc::SIGFPE => "SIGFPE",
        _ => "other",
    }
}

/// A child process of a run, with its typed arguments. The host binary (`hil`) must route
/// [`ChildCommand::subcommand`] to the crate's entry point with these arguments; a test of
/// the `hil` binary parses every child's command line back with its own parser.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ChildCommand {
    /// `hil plant-server`.
    PlantServer(plant_server::cli::Args),
    /// `hil controller`.
    Controller(controllers::cli::Args),
    /// `hil record`.
    Recorder(recording::recorder::RecordArgs),
}

impl ChildCommand {
    /// The subcommand of the host binary that runs this child.
    pub fn subcommand(&self) -> &'static str {
        match self {
            Self::PlantServer(_) => "plant-server",
            Self::Controller(_) => "controller",
            Self::Recorder(_) => "record",
        }
    }

    /// The whole argument list: subcommand, then its arguments.
    pub fn argv(&self) -> Vec<String> {
        let mut argv = vec![self.subcommand().to_string()];
        argv.extend(match self {
            Self::PlantServer(args) => args.to_args(),
            Self::Controller(args) => args.to_args(),
            Self::Recorder(args) => args.to_args(),
        });
        argv
    }
}

/// Starts `command` as a child of this executable that dies with the launcher.
fn spawn(role: &str, command: &ChildCommand) -> anyhow::Result<Supervised> {
    let exe = std::env::current_exe().context("cannot find the hil executable")?;
    let mut process = std::process::Command::new(&exe);
    process
        .args(command.argv())
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::inherit());
    runtime::process::die_with_parent(&mut process);
    let child = process
        .spawn()
        .with_context(|| format!("cannot start {role} ({})", exe.display()))?;
    Ok(Supervised {
        role: role.to_string(),
        child,
        status: None,
    })
}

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
    run_scenario_with(
        scenario,
        options.timeout_s,
        options.keep_workdir,
        options.record.as_deref(),
        options.plot.as_deref(),
        options.display,
    )
}

fn run_scenario_with(
    scenario: &Scenario,
    timeout_s: Option<f64>,
    keep_workdir: bool,
    record: Option<&Path>,
    plot: Option<&Path>,
    display: Display,
) -> anyhow::Result<RunOutcome> {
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
        .map(Path::to_path_buf)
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

/// SIGTERM every running child, wait up to 2 s, then SIGKILL and reap.
fn stop_all(children: &mut [Supervised]) {
    for child in children.iter() {
        child.signal(libc::SIGTERM);
    }
    let started = Instant::now();
    while started.elapsed() < Duration::from_secs(2) {
        let mut running = 0;
        for child in children.iter_mut() {
            if matches!(child.poll(), Ok(None)) {
                running += 1;
            }
        }
        if running == 0 {
            return;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    for child in children.iter_mut() {
        if child.status.is_none() {
            let _ = child.child.kill();
            child.status = child.child.wait().ok();
        }
    }
}
