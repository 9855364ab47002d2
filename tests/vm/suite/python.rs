//! The `can-bridge` roles against an independent CANopen stack: python `canopen` (with
//! python-can's SocketCAN interface) reading `can-bridge/drive.eds`, as the master of our
//! drive-sim and as the drives of our master.
//!
//! The scripts are `tests/vm/python/master.py` and `drives.py`; they print one
//! `PY-CHECK ok|FAIL <what>` line per check and a `PY-SUMMARY {json}` line with their
//! counts (`tests/vm/python/common.py`). The interpreter, the CANopen stack, the scripts
//! and the EDS come from the suite's `--tool` options (tests/tests/vcan.rs passes them;
//! natively and in the VM the paths are the same).

use std::path::PathBuf;
use std::process::Command;
use std::time::Duration;

use can_bridge::io::SocketCanBus;
use tests::vm::suite::{tool, CaseResult};

use crate::closed_loop::{count_before, wait_boot_up, Loop, Proc, Sides, SCENARIO};

/// The install command a missing tool's error names.
const INSTALL: &str = "apt-get install -y --no-install-recommends can-utils python3.11, then \
                       tests/vm/prepare.sh (fetches the wheels of tests/vm/python/requirements.txt)";

/// Path given as `--tool name=PATH`, which must exist.
fn existing_tool(name: &str) -> Result<PathBuf, String> {
    let path = tool(name)?;
    if path.exists() {
        Ok(path)
    } else {
        Err(format!(
            "{name} tool {} does not exist (install: {INSTALL})",
            path.display()
        ))
    }
}

/// A command running `tests/vm/python/<script>` with the CANopen stack on its path.
pub(crate) fn python(script: &str) -> Result<Command, String> {
    let python = existing_tool("python")?;
    let site = existing_tool("python-site")?;
    let scripts = existing_tool("python-scripts")?;
    let mut command = Command::new(python);
    command
        .arg(scripts.join(script))
        .env(
            "PYTHONPATH",
            format!("{}:{}", site.display(), scripts.display()),
        )
        .env("PYTHONDONTWRITEBYTECODE", "1")
        .env("PYTHONUNBUFFERED", "1");
    Ok(command)
}

/// The drive's EDS, `can-bridge/drive.eds`.
pub(crate) fn eds() -> Result<String, String> {
    Ok(existing_tool("eds")?.to_string_lossy().into_owned())
}

/// A can-utils program (`cangen`, `candump`, `canplayer`).
pub(crate) fn can_util(name: &str) -> Result<PathBuf, String> {
    let path = existing_tool("can-utils")?.join(name);
    if path.is_file() {
        Ok(path)
    } else {
        Err(format!(
            "{} does not exist (install: {INSTALL})",
            path.display()
        ))
    }
}

/// What a script reported: its failed checks and its summary.
pub(crate) struct PyReport {
    pub(crate) n_ok: usize,
    pub(crate) failed: Vec<String>,
    pub(crate) summary: serde_json::Value,
}

impl PyReport {
    pub(crate) fn parse(stdout: &str) -> Result<Self, String> {
        let n_ok = stdout
            .lines()
            .filter(|l| l.starts_with("PY-CHECK ok "))
            .count();
        let failed = stdout
            .lines()
            .filter_map(|l| l.strip_prefix("PY-CHECK FAIL "))
            .map(str::to_owned)
            .collect();
        let summary = stdout
            .lines()
            .rev()
            .find_map(|l| l.strip_prefix("PY-SUMMARY "))
            .ok_or("no PY-SUMMARY line: the script did not finish")?;
        let summary =
            serde_json::from_str(summary).map_err(|e| format!("PY-SUMMARY is not JSON: {e}"))?;
        Ok(Self {
            n_ok,
            failed,
            summary,
        })
    }

    /// `summary[a][b]...` as a number (0 if absent).
    pub(crate) fn count(&self, path: &[&str]) -> u64 {
        let mut value = &self.summary;
        for key in path {
            value = &value[*key];
        }
        value.as_u64().unwrap_or(0)
    }
}

/// A lockstep scenario of [`SCENARIO`]'s plant and controller with `n_cycles` at 1 kHz and
/// time for a master that takes its time (the python SDO and NMT phases under TCG) before
/// the first cycle: the lockstep timeout is also the drive-sim's watchdog.
pub(crate) fn lockstep_scenario(n_cycles: u64) -> String {
    SCENARIO
        .replace(
            "duration_s = 0.3",
            &format!("duration_s = {:.3}", n_cycles as f64 / 1000.0),
        )
        .replace("startup_timeout_s = 20.0", "startup_timeout_s = 60.0")
}

/// The python script's result, or an error with its failed checks and output.
fn script_report(
    name: &str,
    code: Option<i32>,
    stdout: &str,
    stderr: &str,
) -> Result<PyReport, String> {
    let tail = |text: &str| {
        let lines: Vec<&str> = text.lines().collect();
        lines[lines.len().saturating_sub(30)..].join("\n")
    };
    let report = PyReport::parse(stdout).map_err(|e| {
        format!(
            "{name} (exit {code:?}): {e}\n--- stdout\n{}\n--- stderr\n{}",
            tail(stdout),
            tail(stderr)
        )
    })?;
    if code != Some(0) || !report.failed.is_empty() {
        return Err(format!(
            "{name} exit {code:?}, {} checks failed:\n  {}\n--- stderr\n{}",
            report.failed.len(),
            report.failed.join("\n  "),
            tail(stderr)
        ));
    }
    Ok(report)
}

const MASTER_CYCLES: u64 = 100;

/// python `canopen` as the CANopen master of the drive-sim (with its plant-server, in
/// lockstep): boot, SDO upload of every EDS object and download of every writable one
/// with CiA 301 abort codes for bad ones, NMT states, the PDO mapping read back over SDO
/// against the EDS, the CiA 402 state machine (canopen's BaseNode402) with quick stop,
/// fault and fault reset, the drives' heartbeat production and consumption, then a
/// SYNC-driven exchange of TPDO1/TPDO2 and RPDO4/RPDO2 until the plant ends the run
/// (tests/vm/python/master.py). Every check passes, the plant runs all its cycles with
/// no fault, and the drive-sim counted exactly the frames the script sent it to drop.
pub fn python_canopen_master_runs_the_drive_sim_over_vcan() -> CaseResult {
    let eds = eds()?;
    let mut master = python("master.py")?;
    let mut bus = SocketCanBus::open("vcan0")?;
    let cycles = MASTER_CYCLES.to_string();
    master.args([
        "--iface",
        "vcan0",
        "--eds",
        &eds,
        "--nodes",
        "1,2",
        "--rate-hz",
        "1000",
        "--cycles",
        &cycles,
    ]);
    let mut run = Loop::start_sides(
        &lockstep_scenario(MASTER_CYCLES),
        "pymaster",
        &[],
        Sides::Plant,
    )?;
    wait_boot_up(&mut bus, &[1, 2], Duration::from_secs(60))?;
    run.add(
        Proc::start("python-master", master)?,
        Duration::from_secs(240),
    );
    let run = run.finish();
    let report = script_report(
        "master.py",
        run.exit_code_of("python-master"),
        run.stdout_of("python-master"),
        run.stderr_of("python-master"),
    )
    .map_err(|e| format!("{e}\n{}", run.transcript()))?;
    let plant = run.report()?;
    run.check(
        plant["cycles"].as_u64() == Some(MASTER_CYCLES) && plant["fault"].is_null(),
        "the plant did not run its cycles without a fault",
    )?;
    run.check_exit_codes()?;
    let drive_sim = run.stderr_of("drive-sim");
    let dropped = count_before(drive_sim, "frames dropped by the nodes");
    let expected = report.count(&["expected_drops"]);
    run.check(
        dropped == Some(expected),
        &format!(
            "the drive-sim dropped {dropped:?} frames; the script sent {expected} to be dropped"
        ),
    )?;
    let sent = |kind: &str| report.count(&["frames_sent", kind]);
    let received = |kind: &str| report.count(&["frames_received", kind]);
    println!(
        "python canopen master over vcan0: {} checks; {} SDO uploads, {} downloads, {} aborts; \
         {} NMT, {} SYNC, {} PDO frames sent, {} PDO received; {} cycles ({} SYNCs with counter, \
         {} velocities checked); {} EMCY, {} heartbeats received; drive-sim dropped {expected} \
         frames as expected; plant {} cycles in {:.1} s (script phases {})",
        report.n_ok,
        report.count(&["sdo_uploads"]),
        report.count(&["sdo_downloads"]),
        report.count(&["sdo_aborts"]),
        sent("nmt"),
        sent("sync"),
        sent("pdo"),
        received("pdo"),
        report.count(&["cycles"]),
        report.count(&["syncs_with_counter"]),
        report.count(&["velocities_checked"]),
        received("emcy"),
        received("heartbeat"),
        MASTER_CYCLES,
        run.loop_time.as_secs_f64(),
        report.summary["phase_s"],
    );
    let _ = std::fs::remove_dir_all(&run.dir);
    Ok(())
}

const DRIVE_CYCLES: u64 = 300;

/// python `canopen` LocalNodes as the two drives of our master role (with its controller,
/// in lockstep): the master boots them (reset communication, SDO configuration, NMT start,
/// shutdown, switch on, enable operation, checked in order by the drives), exchanges every
/// cycle (RPDO4 with the reference before RPDO2, none to a drive not enabled), and brings
/// node 2 back after it faults with an EMCY at its 100th enabled cycle (rising bit 7, then
/// enable). The drives are slow at first: their first NMT start takes 0.1 s (the heartbeat
/// says pre-operational meanwhile, and the SYNCs that come queue behind it), and each takes
/// 0.3 s to answer its first SYNC in operational. A master that took the answers to the
/// queued SYNCs for later ones' would see every later state that many SYNCs late (python
/// drives slow at first in a fresh VM failed the CI that way; the master counts answers in
/// lockstep since). The master exchanges all its cycles, counts the recovery, and every
/// process exits 0 (tests/vm/python/drives.py).
pub fn our_master_runs_python_canopen_drives_over_vcan() -> CaseResult {
    let eds = eds()?;
    let mut drives = python("drives.py")?;
    let cycles = DRIVE_CYCLES.to_string();
    drives.args([
        "--iface",
        "vcan0",
        "--eds",
        &eds,
        "--nodes",
        "1,2",
        "--cycles",
        &cycles,
        "--fault-node",
        "2",
        "--fault-at",
        "100",
        "--stall-on-start",
        "0.1",
        "--stall-first-sync",
        "0.3",
        "--idle-end",
        "2",
        "--timeout",
        "240",
    ]);
    let mut bus = SocketCanBus::open("vcan0")?;
    let drives = Proc::start("python-drives", drives)?;
    // The drives are up when they sent their boot-up; only then the master starts.
    wait_boot_up(&mut bus, &[1, 2], Duration::from_secs(60))?;
    let mut run = Loop::start_sides(
        &lockstep_scenario(DRIVE_CYCLES),
        "pydrives",
        &[],
        Sides::Controller,
    )?;
    run.add(drives, Duration::from_secs(60));
    let run = run.finish();
    let report = script_report(
        "drives.py",
        run.exit_code_of("python-drives"),
        run.stdout_of("python-drives"),
        run.stderr_of("python-drives"),
    )
    .map_err(|e| format!("{e}\n{}", run.transcript()))?;
    run.check_exit_codes()?;
    let (n_exchanged, n_incomplete, _) = run.master_counts();
    let master = run.stderr_of("master");
    let n_recoveries = count_before(master, "recoveries").unwrap_or(0);
    let n_dropped = count_before(master, "frames dropped").unwrap_or(u64::MAX);
    let n_unanswered = count_before(master, "boot SYNCs unanswered").unwrap_or(u64::MAX);
    let n_stale = count_before(master, "TPDOs of an earlier SYNC").unwrap_or(u64::MAX);
    let n_settled = count_before(master, "answer counts given up").unwrap_or(u64::MAX);
    run.check(
        n_exchanged == DRIVE_CYCLES && n_recoveries >= 1 && n_dropped == 0,
        &format!(
            "master: {n_exchanged} cycles exchanged (want {DRIVE_CYCLES}), {n_recoveries} recoveries \
             (want the fault reset), {n_dropped} frames dropped"
        ),
    )?;
    let per_node = |key: &str| {
        format!(
            "{}/{}",
            report.count(&[key, "1"]),
            report.count(&[key, "2"])
        )
    };
    println!(
        "our master with python canopen drives over vcan0: {} checks; {} SYNCs, RPDO2 {} and RPDO4 {} \
         (node 1/2) in {} enabled cycles, {} SDO writes, {} master heartbeats, {} fault recovered; \
         SYNCs before the master's first RPDO2 per enabled episode {}; master {n_exchanged} exchanged, \
         {n_incomplete} incomplete, {n_recoveries} recoveries, {n_unanswered} boot SYNCs unanswered, \
         {n_stale} TPDOs of an earlier SYNC, {n_settled} answer counts given up, in {:.1} s",
        report.n_ok,
        report.count(&["syncs"]),
        per_node("rpdo2"),
        per_node("rpdo4"),
        per_node("enabled_cycles"),
        report.count(&["sdo_writes"]),
        report.count(&["master_heartbeats"]),
        report.count(&["faults"]),
        report.summary["enabled_delays"],
        run.loop_time.as_secs_f64(),
    );
    let _ = std::fs::remove_dir_all(&run.dir);
    Ok(())
}
