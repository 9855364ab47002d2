//! Fault injection (`hil faults`): runs the real processes, injects one fault per case
//! (signals, misbehaving peers, hostile files), and prints what happened: whether the fault
//! was detected, how fast, what the plant did, whether a sample was lost, the exit code.
//!
//! Each case states what must happen; a row that does not match fails the command (exit 1)
//! and the fault-injection test (`tests/tests/faults.rs`). Nothing here is timed against a
//! limit except where the behaviour itself is a timeout (a stalled process is given up on
//! after `run.startup_timeout_s`); detection times are printed, not asserted.
#![deny(missing_docs)]

mod peer;
mod soak;

use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Child, Stdio};
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use runtime::scenario::{Mode, Scenario};
use serde::Serialize;

pub use peer::{run_peer, PeerArgs, PeerKind};
pub use soak::{run_soak, SoakArgs, SoakTable};

/// `hil faults` arguments.
#[derive(Debug, Clone, clap::Args)]
pub struct FaultsArgs {
    /// Only these cases (comma-separated names, see the table); all by default.
    #[arg(long, value_delimiter = ',')]
    pub only: Vec<String>,
    /// Print JSON (`rows`: fault, mode, detected, detection_ms, reaction, lost, exit, ok).
    #[arg(long)]
    pub json: bool,
}

/// One row of the table.
#[derive(Debug, Clone, Serialize)]
pub struct Row {
    /// The case.
    pub fault: &'static str,
    /// `lockstep` or `realtime` (and how the processes ran).
    pub mode: &'static str,
    /// Whether the fault was noticed (by the plant, the launcher or the refusing service).
    pub detected: bool,
    /// From the injection to the reaction [ms], where it can be measured.
    pub detection_ms: Option<f64>,
    /// The same in cycles of the run (realtime), where meaningful.
    pub detection_cycles: Option<u64>,
    /// What the system did.
    pub reaction: String,
    /// Samples lost without being reported (always "0" when the row is ok).
    pub lost: String,
    /// Exit code of the process the user started (launcher or plant-server).
    pub exit: String,
    /// Whether everything matched what the case requires.
    pub ok: bool,
}

/// The table of `hil faults`.
#[derive(Debug, Clone, Serialize)]
pub struct FaultTable {
    /// The rows, in case order.
    pub rows: Vec<Row>,
}

impl FaultTable {
    /// The table as Markdown.
    pub fn render_markdown(&self) -> String {
        let mut out = String::from(
            "| fault | mode | detected | detection | reaction | lost | exit | ok |\n\
             | --- | --- | --- | --- | --- | --- | --- | --- |\n",
        );
        for r in &self.rows {
            let detection = match (r.detection_ms, r.detection_cycles) {
                (Some(ms), Some(cycles)) => format!("{ms:.0} ms ({cycles} cycles)"),
                (Some(ms), None) => format!("{ms:.0} ms"),
                _ => "-".to_string(),
            };
            out.push_str(&format!(
                "| {} | {} | {} | {} | {} | {} | {} | {} |\n",
                r.fault,
                r.mode,
                if r.detected { "yes" } else { "NO" },
                detection,
                r.reaction.replace('|', "/"),
                r.lost,
                r.exit,
                if r.ok { "yes" } else { "NO" }
            ));
        }
        out
    }
}

type Case = fn(&Env) -> anyhow::Result<Row>;

/// Every case, in the order of the table.
const CASES: &[(&str, Case)] = &[
    ("controller-kill", controller_kill_lockstep),
    ("controller-kill-realtime", controller_kill_realtime),
    ("controller-kill-plant-alone", controller_kill_plant_alone),
    ("plant-kill", plant_kill),
    ("launcher-kill", launcher_kill),
    ("controller-stall", controller_stall_lockstep),
    ("controller-stall-realtime", controller_stall_realtime),
    ("controller-stop-continue", controller_stop_continue),
    ("nan-command", |env| {
        bad_commands(env, PeerKind::NanController)
    }),
    ("inf-command", |env| {
        bad_commands(env, PeerKind::InfController)
    }),
    ("out-of-range-command", |env| {
        bad_commands(env, PeerKind::HugeController)
    }),
    ("foreign-drive-command", |env| {
        bad_commands(env, PeerKind::ForeignDriveController)
    }),
    ("foreign-publisher", foreign_publisher),
    ("foreign-publisher-at-start", foreign_publisher_at_start),
    ("second-run", second_run),
    ("recorder-kill", recorder_kill),
    ("recorder-stall", recorder_stall),
    ("ctrl-c", ctrl_c),
    ("disk-full", disk_full),
    ("wire-layout-mismatch", layout_mismatch),
];

/// The names of the cases.
pub fn case_names() -> Vec<&'static str> {
    CASES.iter().map(|(name, _)| *name).collect()
}

/// `hil faults`: runs the cases and prints the table; exit code 0 if every row is ok.
pub fn run_faults(args: &FaultsArgs) -> anyhow::Result<i32> {
    for name in &args.only {
        if !CASES.iter().any(|(case, _)| case == name) {
            bail!(
                "--only {name}: no such case; cases are {}",
                case_names().join(", ")
            );
        }
    }
    let env = Env::new()?;
    let mut rows = Vec::new();
    for (name, case) in CASES {
        if !args.only.is_empty() && !args.only.iter().any(|o| o == name) {
            continue;
        }
        if !args.json {
            eprintln!("faults: {name} ...");
        }
        let row = case(&env).with_context(|| format!("fault case {name}"))?;
        rows.push(Row { fault: name, ..row });
    }
    let table = FaultTable { rows };
    runtime::report::print_table(&table, args.json, FaultTable::render_markdown)?;
    Ok(if table.rows.iter().all(|r| r.ok) {
        runtime::process::EXIT_OK
    } else {
        runtime::process::EXIT_ERROR
    })
}

/// Where the cases keep their files, and the `hil` executable.
struct Env {
    exe: PathBuf,
    dir: tempfile::TempDir,
}

impl Env {
    fn new() -> anyhow::Result<Self> {
        Ok(Self {
            exe: std::env::current_exe().context("cannot find the hil executable")?,
            dir: tempfile::Builder::new()
                .prefix("gantry-hil-faults-")
                .tempdir()
                .context("cannot create a directory for the fault cases")?,
        })
    }

    /// Writes `scenario` to a file of the case.
    fn scenario_file(&self, name: &str, scenario: &Scenario) -> anyhow::Result<PathBuf> {
        let path = self.dir.path().join(format!("{name}.toml"));
        std::fs::write(&path, scenario.to_toml())
            .with_context(|| format!("cannot write {}", path.display()))?;
        Ok(path)
    }

    fn path(&self, name: &str) -> PathBuf {
        self.dir.path().join(name)
    }

    /// Starts `hil ARGS` with stdout and stderr captured.
    fn start(&self, args: &[&str]) -> anyhow::Result<Proc> {
        let mut command = std::process::Command::new(&self.exe);
        command
            .args(args)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped());
        runtime::process::die_with_parent(&mut command);
        // Its own process group, so that a Ctrl-C case can signal the run like a terminal.
        std::os::unix::process::CommandExt::process_group(&mut command, 0);
        let mut child = command.spawn().context("cannot start hil")?;
        let stdout = drain(child.stdout.take());
        let stderr = drain(child.stderr.take());
        Ok(Proc {
            child,
            stdout,
            stderr,
            started: Instant::now(),
        })
    }
}

/// Reads a pipe to its end in a thread, so the child never blocks on a full pipe.
fn drain(pipe: Option<impl Read + Send + 'static>) -> std::thread::JoinHandle<String> {
    std::thread::spawn(move || {
        let mut text = String::new();
        if let Some(mut pipe) = pipe {
            let _ = pipe.read_to_string(&mut text);
        }
        text
    })
}

/// A started `hil` process.
struct Proc {
    child: Child,
    stdout: std::thread::JoinHandle<String>,
    stderr: std::thread::JoinHandle<String>,
    started: Instant,
}

/// How a process ended.
struct Ended {
    code: Option<i32>,
    signal: Option<i32>,
    stdout: String,
    stderr: String,
    /// When it ended.
    at: Instant,
}

impl Ended {
    fn exit_text(&self) -> String {
        match (self.code, self.signal) {
            (Some(code), _) => code.to_string(),
            (None, Some(sig)) => format!("signal {sig}"),
            _ => "?".to_string(),
        }
    }

    /// The JSON report on stdout, if any.
    fn report(&self) -> Option<serde_json::Value> {
        serde_json::from_str(&self.stdout).ok()
    }

    fn fault(&self) -> String {
        self.report()
            .and_then(|r| r["fault"].as_str().map(str::to_string))
            .unwrap_or_default()
    }

    /// The last error line on stderr.
    fn error_line(&self) -> String {
        self.stderr
            .lines()
            .rev()
            .find(|l| l.contains("error"))
            .unwrap_or("")
            .to_string()
    }
}

impl Proc {
    fn pid(&self) -> u32 {
        self.child.id()
    }

    /// Waits for the end, at most `limit` (then kills it and says so).
    fn wait(mut self, limit: Duration) -> anyhow::Result<Ended> {
        let deadline = Instant::now() + limit;
        let status = loop {
            if let Some(status) = self.child.try_wait()? {
                break status;
            }
            if Instant::now() > deadline {
                let _ = self.child.kill();
                let _ = self.child.wait();
                bail!(
                    "hil did not end within {} s of its start; killed it",
                    limit.as_secs()
                );
            }
            std::thread::sleep(Duration::from_millis(2));
        };
        let at = Instant::now();
        use std::os::unix::process::ExitStatusExt;
        Ok(Ended {
            code: status.code(),
            signal: status.signal(),
            stdout: self.stdout.join().unwrap_or_default(),
            stderr: self.stderr.join().unwrap_or_default(),
            at,
        })
    }

    /// The descendant whose command line contains `word` (e.g. ` controller `), waiting for
    /// it to appear.
    fn descendant(&self, word: &str) -> anyhow::Result<u32> {
        let deadline = Instant::now() + Duration::from_secs(20);
        loop {
            if let Some(pid) = find_descendant(self.pid(), word) {
                return Ok(pid);
            }
            if Instant::now() > deadline {
                bail!("no process `{word}` started under pid {}", self.pid());
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }
}

fn children_of(pid: u32) -> Vec<u32> {
    std::fs::read_to_string(format!("/proc/{pid}/task/{pid}/children"))
        .unwrap_or_default()
        .split_whitespace()
        .filter_map(|s| s.parse().ok())
        .collect()
}

fn cmdline(pid: u32) -> String {
    std::fs::read(format!("/proc/{pid}/cmdline"))
        .map(|b| String::from_utf8_lossy(&b).replace('\0', " "))
        .unwrap_or_default()
}

fn find_descendant(pid: u32, word: &str) -> Option<u32> {
    for child in children_of(pid) {
        if format!(" {} ", cmdline(child)).contains(word) {
            return Some(child);
        }
        if let Some(found) = find_descendant(child, word) {
            return Some(found);
        }
    }
    None
}

fn signal(pid: u32, sig: libc::c_int) {
    // SAFETY: kill with a pid of a process this program found among its descendants.
    unsafe { libc::kill(pid as libc::pid_t, sig) };
}

fn alive(pid: u32) -> bool {
    std::fs::read_to_string(format!("/proc/{pid}/stat"))
        .map(|stat| {
            !stat
                .rsplit(')')
                .next()
                .is_some_and(|rest| rest.trim_start().starts_with('Z'))
        })
        .unwrap_or(false)
}

/// Shared-memory files of `instance` left in /dev/shm and iceoryx2's directories.
fn leftovers(instance: &str) -> usize {
    let prefix = runtime::ipc::instance_prefix(instance);
    let mut n = 0;
    for dir in ["/dev/shm", "/tmp/iceoryx2/nodes", "/tmp/iceoryx2/services"] {
        if let Ok(entries) = std::fs::read_dir(dir) {
            n += entries
                .flatten()
                .filter(|e| e.file_name().to_string_lossy().contains(&prefix))
                .count();
        }
    }
    n
}

fn instance(case: &str) -> String {
    runtime::names::unique_instance(&format!("fault-{case}"))
}

/// The default scenario (gantry6, GSLQR, 10 kHz) with a mode, a duration and a short
/// startup timeout, so stalls are given up on quickly.
fn scenario(mode: Mode, rate_hz: f64, duration_s: f64) -> Scenario {
    let mut s = Scenario::default_scenario();
    s.run.mode = mode;
    s.run.rate_hz = rate_hz;
    s.run.duration_s = duration_s;
    s.run.startup_timeout_s = 2.0;
    s
}

fn mode_name(mode: Mode) -> &'static str {
    match mode {
        Mode::Lockstep => "lockstep",
        Mode::Realtime => "realtime",
    }
}

/// `hil run --json` of `scenario`, plus extra flags.
fn start_run(env: &Env, name: &str, s: &Scenario, extra: &[&str]) -> anyhow::Result<Proc> {
    let file = env.scenario_file(name, s)?;
    let file = file.to_string_lossy().into_owned();
    let mut args = vec!["run", "--json", "--scenario", file.as_str()];
    args.extend_from_slice(extra);
    env.start(&args)
}

/// Waits until the run is `after` into its cycles (or at least started).
fn settle(after: Duration) {
    std::thread::sleep(after);
}

fn ms_between(a: Instant, b: Instant) -> f64 {
    b.saturating_duration_since(a).as_secs_f64() * 1e3
}

fn row(mode: Mode, detected: bool, reaction: String, exit: String, ok: bool) -> Row {
    Row {
        fault: "",
        mode: mode_name(mode),
        detected,
        detection_ms: None,
        detection_cycles: None,
        reaction,
        lost: "0".to_string(),
        exit,
        ok,
    }
}

fn with_detection(mut r: Row, ms: f64, rate_hz: Option<f64>) -> Row {
    r.detection_ms = Some(ms);
    r.detection_cycles = rate_hz.map(|hz| (ms * 1e-3 * hz).round() as u64);
    r
}

/// Kills the controller of a running `hil run`; the launcher must notice, have the plant
/// end the run with its report, and exit 1 naming the controller.
fn controller_kill(env: &Env, mode: Mode, rate_hz: f64) -> anyhow::Result<Row> {
    let s = scenario(mode, rate_hz, 600.0);
    let run = start_run(env, "controller-kill", &s, &[])?;
    let controller = run.descendant(" controller ")?;
    settle(Duration::from_millis(800));
    let injected = Instant::now();
    signal(controller, libc::SIGKILL);
    let ended = run.wait(Duration::from_secs(60))?;
    let error = ended.error_line();
    let detected = error.contains("controller 1") && error.contains("signal 9");
    let ok = detected && ended.code == Some(1) && ended.report().is_some();
    let r = row(
        mode,
        detected,
        format!(
            "launcher: {}; plant: {}",
            short(&error),
            short(&ended.fault())
        ),
        ended.exit_text(),
        ok,
    );
    let hz = (mode == Mode::Realtime).then_some(rate_hz);
    Ok(with_detection(r, ms_between(injected, ended.at), hz))
}

fn controller_kill_lockstep(env: &Env) -> anyhow::Result<Row> {
    controller_kill(env, Mode::Lockstep, 10_000.0)
}

fn controller_kill_realtime(env: &Env) -> anyhow::Result<Row> {
    controller_kill(env, Mode::Realtime, 1_000.0)
}

/// `plant-server` and `controller` started by hand (no launcher), lockstep: kill -9 of the
/// controller is found by iceoryx2's dead-node detection; the plant ends the run with a
/// fault naming it (exit 3) instead of waiting for the startup timeout.
fn controller_kill_plant_alone(env: &Env) -> anyhow::Result<Row> {
    let mut s = scenario(Mode::Lockstep, 10_000.0, 600.0);
    s.run.startup_timeout_s = 20.0;
    let inst = instance("alone");
    let file = env.scenario_file("alone", &s)?;
    let file = file.to_string_lossy().into_owned();
    let plant = env.start(&[
        "plant-server",
        "--json",
        "--scenario",
        &file,
        "--instance",
        &inst,
    ])?;
    let controller = env.start(&["controller", "--scenario", &file, "--instance", &inst])?;
    settle(Duration::from_millis(1500));
    let injected = Instant::now();
    signal(controller.pid(), libc::SIGKILL);
    let ended = plant.wait(Duration::from_secs(60))?;
    let _ = controller.wait(Duration::from_secs(5));
    let fault = ended.fault();
    let detected = fault.contains("died");
    let ok = detected && ended.code == Some(3);
    let r = row(
        Mode::Lockstep,
        detected,
        format!("plant: {}", short(&fault)),
        ended.exit_text(),
        ok,
    );
    let _ = runtime::ipc::cleanup_instance(&inst);
    Ok(with_detection(r, ms_between(injected, ended.at), None))
}

fn plant_kill(env: &Env) -> anyhow::Result<Row> {
    let s = scenario(Mode::Lockstep, 10_000.0, 600.0);
    let inst = instance("plant-kill");
    let run = start_run(env, "plant-kill", &s, &["--instance", &inst])?;
    let plant = run.descendant(" plant-server ")?;
    settle(Duration::from_millis(800));
    let injected = Instant::now();
    signal(plant, libc::SIGKILL);
    let ended = run.wait(Duration::from_secs(60))?;
    let error = ended.error_line();
    let detected = error.contains("plant-server failed");
    let files = leftovers(&inst);
    let ok = detected && ended.code == Some(1) && files == 0;
    let r = row(
        Mode::Lockstep,
        detected,
        format!(
            "launcher: {}; {files} shared-memory files left",
            short(&error)
        ),
        ended.exit_text(),
        ok,
    );
    Ok(with_detection(r, ms_between(injected, ended.at), None))
}

/// kill -9 of the launcher: every child must end (PR_SET_PDEATHSIG), releasing its shared
/// memory on its way out.
fn launcher_kill(env: &Env) -> anyhow::Result<Row> {
    let s = scenario(Mode::Lockstep, 10_000.0, 600.0);
    let inst = instance("launcher-kill");
    let run = start_run(env, "launcher-kill", &s, &["--instance", &inst])?;
    let plant = run.descendant(" plant-server ")?;
    let controller = run.descendant(" controller ")?;
    settle(Duration::from_millis(800));
    let injected = Instant::now();
    signal(run.pid(), libc::SIGKILL);
    let deadline = injected + Duration::from_secs(10);
    while (alive(plant) || alive(controller)) && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(2));
    }
    let gone_at = Instant::now();
    let ended = run.wait(Duration::from_secs(5))?;
    let children_gone = !alive(plant) && !alive(controller);
    // The children leave through their normal path; give the last one a moment to unlink.
    std::thread::sleep(Duration::from_millis(200));
    let files = leftovers(&inst);
    let _ = runtime::ipc::cleanup_instance(&inst);
    let ok = children_gone && files == 0;
    let r = row(
        Mode::Lockstep,
        children_gone,
        format!("plant and controller ended with it; {files} shared-memory files left"),
        ended.exit_text(),
        ok,
    );
    Ok(with_detection(r, ms_between(injected, gone_at), None))
}

/// SIGSTOP of the controller: the plant gives up waiting after the startup timeout
/// (lockstep) or after `run.fault_after_misses` misses (realtime), ends the run with a
/// fault, and `hil run` prints the report and exits 3 although it had to kill the stopped
/// controller.
fn controller_stall(env: &Env, mode: Mode, rate_hz: f64) -> anyhow::Result<Row> {
    let s = scenario(mode, rate_hz, 600.0);
    let run = start_run(env, "controller-stall", &s, &[])?;
    let controller = run.descendant(" controller ")?;
    settle(Duration::from_millis(800));
    let injected = Instant::now();
    signal(controller, libc::SIGSTOP);
    let ended = run.wait(Duration::from_secs(60))?;
    let fault = ended.fault();
    let detected = !fault.is_empty();
    let ok = detected && ended.code == Some(3);
    let r = row(
        mode,
        detected,
        format!("plant: {}", short(&fault)),
        ended.exit_text(),
        ok,
    );
    let hz = (mode == Mode::Realtime).then_some(rate_hz);
    Ok(with_detection(r, ms_between(injected, ended.at), hz))
}

fn controller_stall_lockstep(env: &Env) -> anyhow::Result<Row> {
    controller_stall(env, Mode::Lockstep, 10_000.0)
}

fn controller_stall_realtime(env: &Env) -> anyhow::Result<Row> {
    controller_stall(env, Mode::Realtime, 1_000.0)
}

/// A 0.3 s SIGSTOP/SIGCONT of a blocking controller in realtime: the interrupted wait is
/// retried, the run goes on (counting the missed deadlines) and completes.
fn controller_stop_continue(env: &Env) -> anyhow::Result<Row> {
    let mut s = scenario(Mode::Realtime, 1_000.0, 3.0);
    s.run.controller_wait =
        runtime::scenario::ControllerWait::Fixed(runtime::wait::WaitStrategy::Block);
    let run = start_run(env, "stop-continue", &s, &[])?;
    let controller = run.descendant(" controller ")?;
    settle(Duration::from_millis(1000));
    signal(controller, libc::SIGSTOP);
    std::thread::sleep(Duration::from_millis(300));
    signal(controller, libc::SIGCONT);
    let ended = run.wait(Duration::from_secs(60))?;
    let report = ended.report();
    let misses = report
        .as_ref()
        .and_then(|r| r["deadline_misses"].as_u64())
        .unwrap_or(0);
    let detected = misses > 0;
    let ok = detected && ended.code == Some(0);
    Ok(row(
        Mode::Realtime,
        detected,
        format!("{misses} deadline misses counted, the run completed"),
        ended.exit_text(),
        ok,
    ))
}

/// A controller that sends bad commands (plant-server with a `faults-peer` controller): NaN
/// and infinite voltages are rejected (counted, the cycle stays unanswered, the lockstep
/// plant gives up after the startup timeout); 1e6 V is clipped at the bus voltage (counted as
/// saturated); a command for a drive the controller does not own is rejected.
fn bad_commands(env: &Env, kind: PeerKind) -> anyhow::Result<Row> {
    let mut s = scenario(Mode::Lockstep, 10_000.0, 0.05);
    s.run.startup_timeout_s = 1.0;
    if kind == PeerKind::ForeignDriveController {
        s.controllers[0].law = "pid".to_string();
        s.controllers[0].params = toml::Table::new();
        s.controllers[0].drives = vec![0];
    }
    let inst = instance("bad");
    let file = env.scenario_file("bad", &s)?;
    let file = file.to_string_lossy().into_owned();
    let kind_name = format!("{kind:?}");
    let plant = env.start(&[
        "plant-server",
        "--json",
        "--scenario",
        &file,
        "--instance",
        &inst,
    ])?;
    let peer_kind = clap::ValueEnum::to_possible_value(&kind)
        .map(|v| v.get_name().to_string())
        .unwrap_or_default();
    let peer = env.start(&["faults-peer", "--kind", &peer_kind, "--instance", &inst])?;
    let ended = plant.wait(Duration::from_secs(60))?;
    let _ = peer.wait(Duration::from_secs(10));
    let _ = runtime::ipc::cleanup_instance(&inst);
    let report = ended.report().unwrap_or_default();
    let rejected = report["rejected_commands"].as_u64().unwrap_or(0);
    let saturated = report["saturated_cycles"].as_u64().unwrap_or(0);
    let cycles = report["cycles"].as_u64().unwrap_or(0);
    let fault = ended.fault();
    let (detected, ok, reaction) = if kind == PeerKind::HugeController {
        (
            saturated == cycles && cycles == 500,
            saturated == cycles && cycles == 500 && ended.code == Some(0),
            format!("clipped at the bus voltage: {saturated} of {cycles} cycles saturated"),
        )
    } else {
        (
            rejected > 0,
            rejected > 0 && ended.code == Some(3),
            format!(
                "{rejected} rejected ({kind_name}); plant: {}",
                short(&fault)
            ),
        )
    };
    Ok(row(
        Mode::Lockstep,
        detected,
        reaction,
        ended.exit_text(),
        ok,
    ))
}

/// A process that tries to publish Commands on a running instance: the service was created
/// with exactly the publishers the run needs, so it is refused at once; the run is not
/// disturbed.
fn foreign_publisher(env: &Env) -> anyhow::Result<Row> {
    // Realtime, so the run is still there when the peer comes, and completes.
    let s = scenario(Mode::Realtime, 1_000.0, 3.0);
    let inst = instance("foreign");
    let run = start_run(env, "foreign", &s, &["--instance", &inst])?;
    run.descendant(" controller ")?;
    settle(Duration::from_millis(800));
    let injected = Instant::now();
    let peer = env.start(&[
        "faults-peer",
        "--kind",
        "foreign-publisher",
        "--instance",
        &inst,
    ])?;
    let refused = peer.wait(Duration::from_secs(20))?;
    let ended = run.wait(Duration::from_secs(120))?;
    let refusal = refused.error_line();
    let detected = refused.code == Some(1) && refusal.contains("slots the run planned are taken");
    let foreign = ended
        .report()
        .and_then(|r| r["foreign_commands"].as_u64())
        .unwrap_or(u64::MAX);
    let ok = detected && ended.code == Some(0) && foreign == 0;
    let r = row(
        Mode::Realtime,
        detected,
        format!("publisher refused: {}; the run completed", short(&refusal)),
        ended.exit_text(),
        ok,
    );
    Ok(with_detection(r, ms_between(injected, refused.at), None))
}

/// A publisher connected before the run starts that the launcher did not start (plant
/// started with `--expect-pids` of another process): found at the start handshake, the run
/// ends at once with a fault naming its pid (`run.foreign_publisher = "fail"`).
fn foreign_publisher_at_start(env: &Env) -> anyhow::Result<Row> {
    let s = scenario(Mode::Lockstep, 10_000.0, 5.0);
    let inst = instance("foreign-start");
    let file = env.scenario_file("foreign-start", &s)?;
    let file = file.to_string_lossy().into_owned();
    let plant = env.start(&[
        "plant-server",
        "--json",
        "--scenario",
        &file,
        "--instance",
        &inst,
        "--expect-pids",
        "1",
    ])?;
    let peer = env.start(&[
        "faults-peer",
        "--kind",
        "zero-controller",
        "--instance",
        &inst,
    ])?;
    let ended = plant.wait(Duration::from_secs(60))?;
    let _ = peer.wait(Duration::from_secs(10));
    let _ = runtime::ipc::cleanup_instance(&inst);
    let fault = ended.fault();
    let detected = fault.contains("start handshake") && fault.contains(&peer_pid_text(&ended));
    let ok = detected && ended.code == Some(3);
    Ok(row(
        Mode::Lockstep,
        detected,
        format!("plant: {}", short(&fault)),
        ended.exit_text(),
        ok,
    ))
}

fn peer_pid_text(ended: &Ended) -> String {
    // The fault names "pid N"; any pid other than the expected 1 is the peer's.
    ended
        .report()
        .and_then(|r| r["foreign_publishers"][0].as_str().map(str::to_string))
        .and_then(|s| {
            s.split("pid ")
                .nth(1)
                .map(|rest| format!("pid {}", rest.split_whitespace().next().unwrap_or("")))
        })
        .unwrap_or_else(|| "pid".to_string())
}

/// A second `hil run` on an instance that is running fails at once naming the owner; the
/// first run is not disturbed.
fn second_run(env: &Env) -> anyhow::Result<Row> {
    let s = scenario(Mode::Realtime, 1_000.0, 3.0);
    let inst = instance("second");
    let first = start_run(env, "second-a", &s, &["--instance", &inst])?;
    first.descendant(" controller ")?;
    let injected = Instant::now();
    let second = start_run(env, "second-b", &s, &["--instance", &inst])?;
    let second = second.wait(Duration::from_secs(20))?;
    let first = first.wait(Duration::from_secs(120))?;
    let error = second.error_line();
    let owner = format!("hil run (pid {})", first_pid_hint(&error));
    let detected = error.contains("is in use by hil run (pid");
    let ok = detected && second.code == Some(1) && first.code == Some(0);
    let r = row(
        Mode::Realtime,
        detected,
        format!(
            "second run refused ({owner}); first completed with exit {}",
            first.exit_text()
        ),
        second.exit_text(),
        ok,
    );
    Ok(with_detection(r, ms_between(injected, second.at), None))
}

fn first_pid_hint(error: &str) -> String {
    error
        .split("(pid ")
        .nth(1)
        .and_then(|rest| rest.split(')').next())
        .unwrap_or("?")
        .to_string()
}

/// Reads a recording back with the one reader: whole, or recovered up to its last complete
/// chunk.
fn recording_state(path: &Path) -> String {
    match recording::reader::read_recording(path, |_, _, _| Ok(())) {
        Ok(extras) if extras.integrity.complete => format!(
            "recording complete ({} messages)",
            extras.integrity.messages
        ),
        Ok(extras) => format!(
            "recording cut off, {} messages recovered",
            extras.integrity.messages
        ),
        Err(e) => format!(
            "recording unreadable: {}",
            runtime::describe_error(e.as_ref())
        ),
    }
}

/// kill -9 of the recorder of a recorded lockstep run: the run is stopped with its report and
/// exit 1 naming the recorder; the file is read up to its last complete chunk.
fn recorder_kill(env: &Env) -> anyhow::Result<Row> {
    let s = scenario(Mode::Lockstep, 10_000.0, 600.0);
    let file = env.path("recorder-kill.mcap");
    let file_text = file.to_string_lossy().into_owned();
    let run = start_run(env, "recorder-kill", &s, &["--record", &file_text])?;
    let recorder = run.descendant(" record ")?;
    settle(Duration::from_millis(1500));
    let injected = Instant::now();
    signal(recorder, libc::SIGKILL);
    let ended = run.wait(Duration::from_secs(60))?;
    let error = ended.error_line();
    let state = recording_state(&file);
    let detected = error.contains("recorder") && error.contains("signal 9");
    let ok = detected && ended.code == Some(1) && state.contains("recovered");
    let r = row(
        Mode::Lockstep,
        detected,
        format!("launcher: {}; {state}", short(&error)),
        ended.exit_text(),
        ok,
    );
    let _ = std::fs::remove_file(&file);
    Ok(with_detection(r, ms_between(injected, ended.at), None))
}

/// SIGSTOP of the recorder: the lockstep plant waits for its progress (never overflowing
/// its buffers), gives up after the startup timeout with a fault; nothing was dropped.
fn recorder_stall(env: &Env) -> anyhow::Result<Row> {
    let s = scenario(Mode::Lockstep, 10_000.0, 600.0);
    let file = env.path("recorder-stall.mcap");
    let file_text = file.to_string_lossy().into_owned();
    let run = start_run(env, "recorder-stall", &s, &["--record", &file_text])?;
    let recorder = run.descendant(" record ")?;
    settle(Duration::from_millis(1500));
    let injected = Instant::now();
    signal(recorder, libc::SIGSTOP);
    let ended = run.wait(Duration::from_secs(60))?;
    let fault = ended.fault();
    let undelivered = ended
        .report()
        .and_then(|r| r["undelivered_messages"].as_u64())
        .unwrap_or(u64::MAX);
    // After the run the launcher continues the stopped recorder: it writes a whole file.
    let state = recording_state(&file);
    let detected = fault.contains("recorder made no progress");
    let ok = detected
        && undelivered == 0
        && ended.code == Some(3)
        && state.starts_with("recording complete");
    let mut r = row(
        Mode::Lockstep,
        detected,
        format!(
            "plant: {}; {undelivered} undelivered; {state}",
            short(&fault)
        ),
        ended.exit_text(),
        ok,
    );
    r.lost = undelivered.to_string();
    let _ = std::fs::remove_file(&file);
    Ok(with_detection(r, ms_between(injected, ended.at), None))
}

/// Ctrl-C (SIGINT to the run's process group, as a terminal sends it) during a recorded
/// lockstep run: every process leaves through its normal path, the report is printed, and
/// the recording is a whole, valid file.
fn ctrl_c(env: &Env) -> anyhow::Result<Row> {
    let s = scenario(Mode::Lockstep, 10_000.0, 600.0);
    let file = env.path("ctrl-c.mcap");
    let file_text = file.to_string_lossy().into_owned();
    let run = start_run(env, "ctrl-c", &s, &["--record", &file_text])?;
    run.descendant(" record ")?;
    settle(Duration::from_millis(2000));
    let injected = Instant::now();
    // SAFETY: killpg with the process group the run was started in (its own).
    unsafe { libc::killpg(run.pid() as libc::pid_t, libc::SIGINT) };
    let ended = run.wait(Duration::from_secs(60))?;
    let state = recording_state(&file);
    let report = ended.report();
    let detected = ended.error_line().contains("interrupted");
    let ok = detected && report.is_some() && state.starts_with("recording complete");
    let r = row(
        Mode::Lockstep,
        detected,
        format!("report printed ({}); {state}", short(&ended.fault())),
        ended.exit_text(),
        ok,
    );
    let _ = std::fs::remove_file(&file);
    Ok(with_detection(r, ms_between(injected, ended.at), None))
}

/// A recording to a full disk (`/dev/full`): the recorder's write fails, the run is stopped
/// with exit 1 naming the recorder and the cause.
fn disk_full(env: &Env) -> anyhow::Result<Row> {
    let s = scenario(Mode::Lockstep, 10_000.0, 60.0);
    let run = start_run(env, "disk-full", &s, &["--record", "/dev/full"])?;
    let started = run.started;
    let ended = run.wait(Duration::from_secs(60))?;
    let detected =
        ended.stderr.contains("No space left on device") && ended.error_line().contains("recorder");
    let ok = detected && ended.code == Some(1);
    let r = row(
        Mode::Lockstep,
        detected,
        format!("launcher: {}", short(&ended.error_line())),
        ended.exit_text(),
        ok,
    );
    Ok(with_detection(r, ms_between(started, ended.at), None))
}

/// A process whose Command has another layout (same type name, another size) cannot open
/// the service: iceoryx2 compares the type details; the run is not disturbed.
fn layout_mismatch(env: &Env) -> anyhow::Result<Row> {
    let s = scenario(Mode::Realtime, 1_000.0, 3.0);
    let inst = instance("layout");
    let run = start_run(env, "layout", &s, &["--instance", &inst])?;
    run.descendant(" controller ")?;
    settle(Duration::from_millis(800));
    let peer = env.start(&[
        "faults-peer",
        "--kind",
        "layout-mismatch",
        "--instance",
        &inst,
    ])?;
    let refused = peer.wait(Duration::from_secs(20))?;
    let ended = run.wait(Duration::from_secs(120))?;
    let refusal = refused.error_line();
    let detected = refused.code == Some(1) && refusal.contains("refuses our layout");
    let ok = detected && ended.code == Some(0);
    Ok(row(
        Mode::Realtime,
        detected,
        format!("refused: {}; the run completed", short(&refusal)),
        ended.exit_text(),
        ok,
    ))
}

/// The first 110 characters of a message, for a table cell.
fn short(text: &str) -> String {
    let text = text.trim().trim_start_matches("hil: error: ");
    if text.chars().count() > 110 {
        format!("{}...", text.chars().take(110).collect::<String>())
    } else {
        text.to_string()
    }
}
