//! The closed loop over a real CAN bus, as processes of the `hil` binary:
//! controller (instance B) → master bridge → vcan0 → drive-sim bridge → plant-server
//! (instance A) and back.
//!
//! The `hil` executable lies next to this suite's executable: in the VM both are in
//! `/opt/gantry/bin` (tests/tests/vcan.rs puts it there), natively both are in
//! `target/<profile>/`.

use std::io::Read;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use can_bridge::frame::{Message, NmtState};
use can_bridge::io::SocketCanBus;
use tests::vm::suite::CaseResult;

/// Seed 000's gantry in lockstep at 1 kHz for 0.3 s, with a 1 mm step on both drives
/// from t = 0 (the default scenario's step (34) starts at 1 s).
pub(crate) const SCENARIO: &str = r#"
[run]
mode = "lockstep"
rate_hz = 1000.0
duration_s = 0.3
seed = 1
virtual_latency_us = 20.0
startup_timeout_s = 20.0

[plant]
model = "gantry6"
substeps = 4
load_position_m = 0.2
encoder_resolution_m = 1e-7
current_noise_a = 0.002
bus_voltage_v = 300.0

[reference]
kind = "step"
amplitude = [0.001, 0.001]
start_s = 0.0

[[controller]]
id = 1
law = "gslqr"
drives = [0, 1]
q = [500.0, 500.0, 1.0, 1.0, 0.1, 0.1]
r = 0.02
"#;

/// The same loop in realtime at 200 Hz for 3 s. The law needs about that rate to be
/// stable (at 50 Hz the plant diverges); the emulated VM does not hold it with four
/// processes (its plant ticks are tens of ms late, most cycles miss their deadline), so
/// the case checks that the loop survives that and converges, not that it keeps time.
const REALTIME_HZ: f64 = 200.0;
const REALTIME_CYCLES: u64 = 600;

fn realtime_scenario() -> String {
    // Waits that sleep and no CPU pinning: spinning processes on the VM's two emulated
    // CPUs starve each other. The plant's clock starts when the bus is up
    // (`run.start = "first-answer"`); the emulated boot has taken over 20 s on a loaded host.
    SCENARIO
        .replace(
            "startup_timeout_s = 20.0",
            "startup_timeout_s = 60.0\nplant_wait = \"block\"\ncontroller_wait = \"block\"\n\
             spin_tail_us = 0\ndeadline_fraction = 0.95\nrt = { pin = false }",
        )
        .replace("mode = \"lockstep\"", "mode = \"realtime\"")
        .replace("rate_hz = 1000.0", &format!("rate_hz = {REALTIME_HZ:.1}"))
        .replace(
            "duration_s = 0.3",
            &format!("duration_s = {:.1}", REALTIME_CYCLES as f64 / REALTIME_HZ),
        )
}

pub(crate) const STEP_M: f64 = 0.001;
const N_CYCLES: u64 = 300;

pub(crate) fn hil_path() -> Result<PathBuf, String> {
    let exe = std::env::current_exe().map_err(|e| format!("current_exe: {e}"))?;
    let hil = exe.with_file_name("hil");
    if hil.is_file() {
        Ok(hil)
    } else {
        Err(format!(
            "{} not found next to {} (build it: cargo build -p hil)",
            hil.display(),
            exe.display()
        ))
    }
}

/// A child process whose output is collected.
pub(crate) struct Proc {
    pub(crate) name: &'static str,
    child: Child,
}

impl Proc {
    pub(crate) fn spawn(name: &'static str, hil: &PathBuf, args: &[&str]) -> Result<Self, String> {
        let mut command = Command::new(hil);
        command.args(args);
        Self::start(name, command)
    }

    /// Starts `command` with stdin closed and stdout and stderr collected.
    pub(crate) fn start(name: &'static str, mut command: Command) -> Result<Self, String> {
        let child = command
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .map_err(|e| format!("start {name} ({command:?}): {e}"))?;
        Ok(Self { name, child })
    }

    /// Asks the process to end (SIGTERM: candump then flushes its log), then
    /// [`finish`](Self::finish)es it.
    pub(crate) fn terminate(self, timeout: Duration) -> (Option<i32>, String, String) {
        if let Ok(pid) = i32::try_from(self.child.id()) {
            // SAFETY: kill(2) on our own child, which has not been waited for yet.
            unsafe {
                libc::kill(pid, libc::SIGTERM);
            }
        }
        self.finish(timeout)
    }

    /// Waits up to `timeout`; kills the process if it does not end. Returns exit code,
    /// stdout, stderr.
    pub(crate) fn finish(mut self, timeout: Duration) -> (Option<i32>, String, String) {
        let end = Instant::now() + timeout;
        let code = loop {
            match self.child.try_wait() {
                Ok(Some(status)) => break status.code(),
                Ok(None) if Instant::now() < end => std::thread::sleep(Duration::from_millis(20)),
                _ => {
                    let _ = self.child.kill();
                    let _ = self.child.wait();
                    break None;
                }
            }
        };
        let mut out = String::new();
        let mut err = String::new();
        if let Some(mut s) = self.child.stdout.take() {
            let _ = s.read_to_string(&mut out);
        }
        if let Some(mut s) = self.child.stderr.take() {
            let _ = s.read_to_string(&mut err);
        }
        (code, out, err)
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

/// Which processes of the loop [`Loop::start_sides`] starts.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Sides {
    /// Plant-server, drive-sim, master and controller.
    Both,
    /// Plant-server and drive-sim: another CANopen master drives the bus.
    Plant,
    /// Master and controller: other CANopen drives are on the bus.
    Controller,
}

/// The processes of one closed loop over vcan0 (or one side of it), started.
pub(crate) struct Loop {
    pub(crate) started: Instant,
    pub(crate) dir: PathBuf,
    /// The drive-sim's candump log (written with the plant side only).
    pub(crate) log: String,
    plant: Option<Proc>,
    /// With how long each may take to end once the plant has.
    others: Vec<(Proc, Duration)>,
}

/// What a finished loop left: exit codes, outputs, the plant's JSON report.
pub(crate) struct Finished {
    pub(crate) loop_time: Duration,
    plant_code: Option<i32>,
    pub(crate) report_text: String,
    plant_err: String,
    others: Vec<(&'static str, Option<i32>, String, String)>,
    pub(crate) log: String,
    pub(crate) dir: PathBuf,
}

impl Loop {
    /// Starts the whole loop; `bridge_args` go to both CAN roles.
    fn start(scenario_text: &str, name: &str, bridge_args: &[&str]) -> Result<Self, String> {
        Self::start_sides(scenario_text, name, bridge_args, Sides::Both)
    }

    /// Starts `sides` of the loop; `bridge_args` go to the CAN roles started.
    pub(crate) fn start_sides(
        scenario_text: &str,
        name: &str,
        bridge_args: &[&str],
        sides: Sides,
    ) -> Result<Self, String> {
        let hil = hil_path()?;
        let tag = format!("{}-{:x}", std::process::id(), rand_tag());
        let plant_instance = format!("{name}-{tag}");
        let bus_instance = format!("{name}-{tag}-bus");
        let dir = std::env::temp_dir().join(format!("gantry-{name}-{tag}"));
        std::fs::create_dir_all(&dir).map_err(|e| e.to_string())?;
        let scenario = dir.join("scenario.toml");
        std::fs::write(&scenario, scenario_text).map_err(|e| e.to_string())?;
        let scenario = scenario.to_string_lossy().into_owned();
        let log = dir.join("drive-sim.log").to_string_lossy().into_owned();
        let with = |args: &[&'static str]| -> Vec<String> {
            args.iter()
                .map(|a| a.to_string())
                .chain(bridge_args.iter().map(|a| a.to_string()))
                .collect()
        };

        let started = Instant::now();
        let mut plant = None;
        let mut others = Vec::new();
        if sides != Sides::Controller {
            plant = Some(Proc::spawn(
                "plant-server",
                &hil,
                &[
                    "plant-server",
                    "--scenario",
                    &scenario,
                    "--instance",
                    &plant_instance,
                    "--json",
                ],
            )?);
            let mut drive_sim_args =
                with(&["can-bridge", "--role", "drive-sim", "--iface", "vcan0"]);
            drive_sim_args.extend([
                "--instance".into(),
                plant_instance.clone(),
                "--scenario".into(),
                scenario.clone(),
                "--log".into(),
                log.clone(),
            ]);
            // With both sides, the master starts once the drive-sim's nodes are up (they
            // power up with the plant's first Sample): otherwise a slow plant start costs
            // boot restarts, and the boot cycles then fill the bus load statistics.
            let mut bus = (sides == Sides::Both)
                .then(|| SocketCanBus::open("vcan0"))
                .transpose()
                .map_err(|e| e.to_string())?;
            let drive_sim = Proc::spawn("drive-sim", &hil, &as_refs(&drive_sim_args))?;
            others.push((drive_sim, Duration::from_secs(10)));
            if let Some(bus) = bus.as_mut() {
                // Every scenario of this suite puts drives 0 and 1, nodes 1 and 2, on the bus.
                wait_boot_up(bus, &[1, 2], Duration::from_secs(60)).map_err(|e| e.to_string())?;
            }
        }
        if sides != Sides::Plant {
            let mut master_args = with(&["can-bridge", "--role", "master", "--iface", "vcan0"]);
            master_args.extend([
                "--instance".into(),
                bus_instance.clone(),
                "--scenario".into(),
                scenario.clone(),
            ]);
            let master = Proc::spawn("master", &hil, &as_refs(&master_args))?;
            let controller = Proc::spawn(
                "controller",
                &hil,
                &[
                    "controller",
                    "--scenario",
                    &scenario,
                    "--instance",
                    &bus_instance,
                ],
            )?;
            // Without a plant the master's run is what ends first.
            let master_limit = if plant.is_some() { 10 } else { 180 };
            others.push((master, Duration::from_secs(master_limit)));
            others.push((controller, Duration::from_secs(10)));
        }
        Ok(Self {
            started,
            dir,
            log,
            plant,
            others,
        })
    }

    /// Adds a process (an independent CAN peer, a frame generator) that ends with the loop:
    /// it may take `timeout` to do so after the processes before it ended.
    pub(crate) fn add(&mut self, process: Proc, timeout: Duration) {
        self.others.push((process, timeout));
    }

    pub(crate) fn finish(self) -> Finished {
        let (plant_code, report_text, plant_err) = match self.plant {
            Some(plant) => plant.finish(Duration::from_secs(240)),
            None => (None, String::new(), "(no plant-server in this run)".into()),
        };
        let mut loop_time = self.started.elapsed();
        let mut others = Vec::new();
        for (p, timeout) in self.others {
            let name = p.name;
            let (code, out, err) = p.finish(timeout);
            if name == "master" && plant_code.is_none() {
                // Without a plant the master's run is the loop's.
                loop_time = self.started.elapsed();
            }
            others.push((name, code, out, err));
        }
        Finished {
            loop_time,
            plant_code,
            report_text,
            plant_err,
            others,
            log: self.log,
            dir: self.dir,
        }
    }
}

impl Finished {
    pub(crate) fn transcript(&self) -> String {
        let mut t = format!(
            "plant-server exit {:?}\n{}\n{}\n",
            self.plant_code, self.report_text, self.plant_err
        );
        for (name, code, out, err) in &self.others {
            // The passed checks of the independent peers' scripts are noise here.
            let out: String = out
                .lines()
                .filter(|l| !l.starts_with("PY-CHECK ok "))
                .map(|l| format!("{l}\n"))
                .collect();
            t.push_str(&format!("--- {name} exit {code:?}\n{out}{err}\n"));
        }
        t
    }

    pub(crate) fn check(&self, ok: bool, what: &str) -> CaseResult {
        if ok {
            Ok(())
        } else {
            Err(format!("{what}\n{}", self.transcript()).into())
        }
    }

    pub(crate) fn report(&self) -> Result<serde_json::Value, String> {
        if self.plant_code != Some(0) {
            return Err(format!("plant-server failed\n{}", self.transcript()));
        }
        serde_json::from_str(&self.report_text)
            .map_err(|e| format!("plant report is not JSON: {e}\n{}", self.transcript()))
    }

    pub(crate) fn stderr_of(&self, name: &str) -> &str {
        self.others
            .iter()
            .find(|o| o.0 == name)
            .map_or("", |o| o.3.as_str())
    }

    pub(crate) fn stdout_of(&self, name: &str) -> &str {
        self.others
            .iter()
            .find(|o| o.0 == name)
            .map_or("", |o| o.2.as_str())
    }

    pub(crate) fn exit_code_of(&self, name: &str) -> Option<i32> {
        self.others.iter().find(|o| o.0 == name).and_then(|o| o.1)
    }

    /// Every process other than the plant exited with 0.
    pub(crate) fn check_exit_codes(&self) -> CaseResult {
        for (name, code, _, _) in &self.others {
            self.check(*code == Some(0), &format!("{name} exit code {code:?}"))?;
        }
        Ok(())
    }

    /// The master's summary: cycles exchanged, incomplete, late commands.
    pub(crate) fn master_counts(&self) -> (u64, u64, u64) {
        let master = self.stderr_of("master");
        (
            count_before(master, "cycles exchanged").unwrap_or(0),
            count_before(master, "incomplete").unwrap_or(u64::MAX),
            count_before(master, "late commands").unwrap_or(u64::MAX),
        )
    }

    /// Checks shared by the 200 Hz cases: `n_cycles` plant cycles, no fault, every process
    /// exit 0, both axes within 25 % of the step (3 s is long enough for it to settle).
    /// Returns the report and the final positions.
    fn check_settled(
        &self,
        n_cycles: u64,
    ) -> Result<(serde_json::Value, Vec<f64>), Box<dyn std::error::Error>> {
        let report = self.report()?;
        self.check(report["cycles"].as_u64() == Some(n_cycles), "cycles")?;
        self.check(report["fault"].is_null(), "plant fault")?;
        self.check_exit_codes()?;
        let final_m = numbers(&report, "final_position_m");
        self.check(
            final_m.len() == 2 && final_m.iter().all(|y| (y - STEP_M).abs() < 0.25 * STEP_M),
            &format!("y1/y2 = {final_m:?} m did not converge to the {STEP_M} m step"),
        )?;
        Ok((report, final_m))
    }

    /// Checks shared by the lockstep cases: all cycles, no miss, no late or rejected
    /// command, no fault, both axes toward the step, every process exit 0.
    /// `max_rms_m`: bound of the rms tracking error (a fault costs some cycles at zero
    /// voltage).
    pub(crate) fn check_lockstep_run(
        &self,
        n_cycles: u64,
        max_rms_m: f64,
    ) -> Result<Vec<f64>, Box<dyn std::error::Error>> {
        let report = self.report()?;
        let field = |name: &str| report.get(name).cloned().unwrap_or(serde_json::Value::Null);
        self.check(field("cycles").as_u64() == Some(n_cycles), "cycles")?;
        self.check(
            field("deadline_misses").as_u64() == Some(0),
            "deadline misses",
        )?;
        self.check(field("late_commands").as_u64() == Some(0), "late commands")?;
        self.check(
            field("rejected_commands").as_u64() == Some(0),
            "rejected commands",
        )?;
        self.check(field("fault").is_null(), "plant fault")?;
        let final_m: Vec<f64> = numbers(&report, "final_position_m");
        self.check(
            final_m.len() == 2
                && final_m
                    .iter()
                    .all(|y| *y > 0.2 * STEP_M && *y < 2.0 * STEP_M),
            &format!("y1/y2 = {final_m:?} m did not move toward the {STEP_M} m step"),
        )?;
        self.check_exit_codes()?;
        // The reference crossed the bus (0x607A): tracking errors are there, and no
        // larger than a step that the axes follow.
        let errors = |name: &str| -> Vec<f64> { numbers(&report, name) };
        let (max_err, rms_err) = (
            errors("max_tracking_error_m"),
            errors("rms_tracking_error_m"),
        );
        self.check(
            max_err.len() == 2
                && rms_err.len() == 2
                && max_err
                    .iter()
                    .all(|e| *e > 0.5 * STEP_M && *e <= 1.05 * STEP_M)
                && rms_err.iter().all(|e| *e > 0.0 && *e < max_rms_m),
            &format!(
                "tracking errors max {max_err:?} m, rms {rms_err:?} m: not carried or not small"
            ),
        )?;
        Ok(final_m)
    }
}

/// Sends `frame` on `bus` (a third socket on vcan0, opened before the loop started) once
/// the run is 100 SYNCs past node 1's first voltage RPDO2; returns when (since the loop
/// started), `None` if it never got there within 60 s.
fn inject_mid_run(
    mut bus: can_bridge::io::SocketCanBus,
    run: &Loop,
    frame: &can_bridge::frame::CanFrame,
) -> Result<Option<Duration>, Box<dyn std::error::Error>> {
    use can_bridge::bus::CanTransport;
    let give_up = Instant::now() + Duration::from_secs(60);
    let mut n_syncs_in_run = None::<u64>;
    while Instant::now() < give_up {
        let Some(received) = bus.recv_timeout(Duration::from_millis(50))? else {
            continue;
        };
        match (received.id(), n_syncs_in_run.as_mut()) {
            (0x301, None) => n_syncs_in_run = Some(0),
            (0x080, Some(n)) => {
                *n += 1;
                if *n == 100 {
                    bus.send(frame)
                        .map_err(|e| format!("send {frame:?}: {e}"))?;
                    return Ok(Some(run.started.elapsed()));
                }
            }
            _ => {}
        }
    }
    Ok(None)
}

/// Runs the lockstep [`SCENARIO`] loop as `name` and sends `message` from a third socket on
/// vcan0 once it is 100 cycles in (see [`inject_mid_run`]); returns the finished loop and
/// when `message` went out (since the loop started). `what` names it if it never did.
fn run_injecting(
    name: &str,
    message: &can_bridge::frame::Message,
    what: &str,
) -> Result<(Finished, Duration), Box<dyn std::error::Error>> {
    let bus = can_bridge::io::SocketCanBus::open("vcan0")?;
    let run = Loop::start(SCENARIO, name, &[])?;
    let injected_at = inject_mid_run(bus, &run, &message.encode())?;
    let run = run.finish();
    run.check(
        injected_at.is_some(),
        &format!("the run did not reach 100 cycles: no {what} sent"),
    )?;
    Ok((run, injected_at.unwrap_or_default()))
}

fn as_refs(args: &[String]) -> Vec<&str> {
    args.iter().map(String::as_str).collect()
}

/// Waits until each node of `nodes` sent its boot-up message on `bus`.
pub(crate) fn wait_boot_up(bus: &mut SocketCanBus, nodes: &[u8], timeout: Duration) -> CaseResult {
    let give_up = Instant::now() + timeout;
    let mut seen = vec![false; nodes.len()];
    while !seen.iter().all(|s| *s) {
        if Instant::now() > give_up {
            return Err(format!(
                "no boot-up from nodes {nodes:?} (seen {seen:?}) within {timeout:?}"
            )
            .into());
        }
        let Ok(Some(frame)) = bus.recv_timeout(Duration::from_millis(50)) else {
            continue;
        };
        if let Ok(Message::Heartbeat {
            node,
            state: NmtState::BootUp,
        }) = Message::decode(&frame)
        {
            if let Some(idx) = nodes.iter().position(|n| *n == node.get()) {
                seen[idx] = true;
            }
        }
    }
    Ok(())
}

/// The numbers of the report's array `name` (nulls and a missing key give fewer).
pub(crate) fn numbers(report: &serde_json::Value, name: &str) -> Vec<f64> {
    report
        .get(name)
        .and_then(serde_json::Value::as_array)
        .map(|a| a.iter().filter_map(serde_json::Value::as_f64).collect())
        .unwrap_or_default()
}

/// The number in `text` right before `suffix` (e.g. "12 recoveries"), if any.
pub(crate) fn count_before(text: &str, suffix: &str) -> Option<u64> {
    let at = text.find(suffix)?;
    text[..at]
        .trim_end()
        .rsplit(|c: char| !c.is_ascii_digit())
        .next()
        .and_then(|n| n.parse().ok())
}

/// Plant, drive-sim, master and controller close the loop over vcan0 in lockstep: the plant
/// runs all 300 cycles with no deadline miss, no late or rejected command and no fault,
/// both drives move toward the 1 mm step, every process exits 0, and the drive-sim's
/// candump log holds the cyclic traffic.
pub fn closed_loop_over_can() -> CaseResult {
    // Both roles emulate the 1 Mbit/s bus timing on vcan.
    let run = Loop::start(SCENARIO, "canloop", &["--emulate-bitrate"])?.finish();
    let final_m = run.check_lockstep_run(N_CYCLES, 0.9 * STEP_M)?;
    let report = run.report()?;
    let log_text = std::fs::read_to_string(&run.log)?;
    let n_sync = log_text.lines().filter(|l| l.ends_with(" 080#")).count() as u64;
    let n_rpdo2 = log_text.lines().filter(|l| l.contains(" 301#")).count() as u64;
    // The 1 mm reference as 0x607A: 10 000 counts, 10270000 little-endian.
    let n_rpdo4 = log_text
        .lines()
        .filter(|l| l.contains(" 501#10270000"))
        .count() as u64;
    run.check(
        n_sync >= N_CYCLES && n_rpdo2 >= N_CYCLES && n_rpdo4 >= N_CYCLES,
        &format!(
            "candump log has {n_sync} SYNCs, {n_rpdo2} RPDO2 and {n_rpdo4} RPDO4 (1 mm) of node 1"
        ),
    )?;
    // Bus load per cycle is reported (mean, p50, p99, max) with the emulated waits. A
    // cycle's frames (SYNC, two drives' TPDO1/TPDO2/RPDO2/RPDO4) take 915 bits, 92 % of
    // 1 ms; the heartbeats (50 ms of wall time) add up to ~18 % when lockstep cycles take
    // tens of ms of wall time, as in the VM.
    let mut loads = Vec::new();
    for role in ["drive-sim", "master"] {
        let err = run.stderr_of(role);
        let summary = err
            .lines()
            .rfind(|l| l.contains("bus load per cycle"))
            .unwrap_or_default();
        let p50 = summary
            .split("p50 ")
            .nth(1)
            .and_then(|t| t.split(' ').next())
            .and_then(|t| t.parse::<f64>().ok());
        run.check(
            summary.contains("emulated: frames waited")
                && summary.contains("p99")
                && p50.is_some_and(|p| (80.0..120.0).contains(&p)),
            &format!("{role} summary without emulated bus load: {summary:?}"),
        )?;
        let from = summary.find("bus load").unwrap_or(0);
        loads.push(format!("{role}: {}", &summary[from..]));
    }
    println!("closed loop over vcan0: bus {loads:?}");
    println!(
        "closed loop over vcan0: {N_CYCLES} cycles in {:.2} s wall ({:.0} cycles/s), y = {final_m:?} m, \
         tracking error max {} rms {} m, plant round trip {}",
        run.loop_time.as_secs_f64(),
        N_CYCLES as f64 / run.loop_time.as_secs_f64(),
        report["max_tracking_error_m"],
        report["rms_tracking_error_m"],
        report["round_trip_ns"]
    );
    let _ = std::fs::remove_dir_all(&run.dir);
    Ok(())
}

/// The CAN closed loop in realtime at 200 Hz: the plant runs all 600 cycles without a
/// fault, every process exits 0 (the master learns the end from the drives' NMT-stopped
/// heartbeats), both axes converge to the step, tracking errors are carried, the counts
/// agree (misses and late commands, one answer per Sample, at most one per cycle; a
/// master's late command one of its exchanged cycles), the master exchanges at least a
/// twentieth of the cycles and has no more incomplete ones than the plant has cycles. How
/// many are late is printed, not bounded: the plant and the master keep time on their own
/// clocks, so it depends on their phase, and the emulated VM's round trip (p50 about 2.8
/// ms) is as long as the 4.75 ms deadline at its p90. Measured with the waits that end on
/// time: 11-309 of 600 late, run to run. Counts, not timings, are asserted.
pub fn closed_loop_realtime_over_can() -> CaseResult {
    let run = Loop::start(&realtime_scenario(), "canrt", &[])?.finish();
    let (report, final_m) = run.check_settled(REALTIME_CYCLES)?;
    let count = |name: &str| report[name].as_u64().unwrap_or(u64::MAX);
    let rms: Vec<f64> = numbers(&report, "rms_tracking_error_m");
    run.check(
        rms.len() == 2 && rms.iter().all(|e| *e > 0.0 && *e < STEP_M),
        &format!("rms tracking errors {rms:?} m"),
    )?;
    let (misses, late, rejected) = (
        count("deadline_misses"),
        count("late_commands"),
        count("rejected_commands"),
    );
    let (n_exchanges, n_incomplete, n_master_late) = run.master_counts();
    // A master that kept cycling after the plant ended would pass the incomplete bound
    // within 3 s.
    run.check(
        late <= REALTIME_CYCLES
            && misses <= REALTIME_CYCLES
            && rejected == 0
            && n_incomplete <= REALTIME_CYCLES
            && n_master_late <= n_exchanges
            && n_exchanges >= REALTIME_CYCLES / 20,
        &format!(
            "plant: {misses} deadline misses, {late} late, {rejected} rejected commands; \
             master: {n_exchanges} exchanged, {n_incomplete} incomplete, {n_master_late} late \
             (want: at most {REALTIME_CYCLES} late and missed, none rejected, at most \
             {REALTIME_CYCLES} incomplete, at least {} exchanged)",
            REALTIME_CYCLES / 20
        ),
    )?;
    println!(
        "closed loop realtime over vcan0 at {REALTIME_HZ} Hz: {REALTIME_CYCLES} cycles in {:.2} s wall, \
         plant {misses} deadline misses, {late} late commands; master {n_exchanges} exchanged, \
         {n_incomplete} incomplete, {n_master_late} late; y = {final_m:?} m, rms tracking {rms:?} m, \
         plant round trip {}",
        run.loop_time.as_secs_f64(),
        report["round_trip_ns"]
    );
    let _ = std::fs::remove_dir_all(&run.dir);
    Ok(())
}

/// The bus as the clock (`--bus-clock`): the master sends SYNC every 5 ms in realtime and
/// the lockstep plant steps once per bus cycle, so Samples are fresh at each SYNC instead
/// of waiting for it on an unrelated clock. Every plant cycle is answered (no miss, no late
/// command) by a bus cycle, and the gantry converges.
pub fn closed_loop_bus_clocked_over_can() -> CaseResult {
    let scenario = realtime_scenario().replace("mode = \"realtime\"", "mode = \"lockstep\"");
    let run = Loop::start(&scenario, "canbc", &["--bus-clock"])?.finish();
    let (report, final_m) = run.check_settled(REALTIME_CYCLES)?;
    let (n_exchanges, n_incomplete, n_master_late) = run.master_counts();
    // Clocked by the bus, the plant has no deadline of its own: every plant cycle is
    // answered by the Command of its bus cycle, none is missed or late (a realtime plant on
    // its own clock misses most deadlines here, see closed_loop_realtime_over_can).
    let count = |name: &str| report[name].as_u64().unwrap_or(u64::MAX);
    let round_trips = report["round_trip_ns"]["count"].as_u64().unwrap_or(0);
    run.check(
        count("deadline_misses") == 0
            && count("late_commands") == 0
            && count("rejected_commands") == 0
            && round_trips == REALTIME_CYCLES,
        &format!(
            "plant: {} deadline misses, {} late, {} rejected, {round_trips} round trips",
            count("deadline_misses"),
            count("late_commands"),
            count("rejected_commands")
        ),
    )?;
    // How many bus cycles are exchanged rather than incomplete depends on how fast the
    // (emulated) machine runs a bus cycle, so it is printed, not bounded. What holds on any
    // machine: the master exchanged cycles, and every plant cycle was clocked by a bus
    // cycle that carried RPDOs (exchanged, or incomplete with the voltages held).
    run.check(
        n_exchanges > 0 && n_exchanges.saturating_add(n_incomplete) >= REALTIME_CYCLES,
        &format!(
            "master: {n_exchanges} exchanged, {n_incomplete} incomplete, {n_master_late} late"
        ),
    )?;
    println!(
        "closed loop clocked by the bus over vcan0 at {REALTIME_HZ} Hz: {REALTIME_CYCLES} plant cycles in {:.2} s wall; \
         master {n_exchanges} exchanged, {n_incomplete} incomplete, {n_master_late} late; y = {final_m:?} m, \
         rms tracking {}, plant round trip {}",
        run.loop_time.as_secs_f64(),
        report["rms_tracking_error_m"],
        report["round_trip_ns"]
    );
    let _ = std::fs::remove_dir_all(&run.dir);
    Ok(())
}

/// A drive fault in the middle of a lockstep run over vcan0 does not stall the plant: an
/// SDO write to node 1's simulated-fault object 0x2002 (from a third socket, once the run
/// is 100 cycles in) faults the drive; the drive-sim answers the plant with zero voltage
/// for it meanwhile (counted), the master logs the fault and fault-resets the node, and
/// the run completes all 300 cycles with no plant fault and both axes toward the step,
/// in bounded time.
pub fn drive_fault_mid_run_is_recovered_over_can() -> CaseResult {
    use can_bridge::frame::{Message, NodeId, SdoRequest};

    let request = Message::SdoRequest {
        node: NodeId::new(1)?,
        request: SdoRequest::Download {
            index: can_bridge::od::index::SIMULATED_FAULT,
            sub: 0,
            data: 0xFF01u32.to_le_bytes(),
            size: Some(2),
        },
    };
    let (run, injected_at) = run_injecting("canfault", &request, "fault (SDO write to 0x2002)")?;
    let final_m = run.check_lockstep_run(N_CYCLES, STEP_M)?;
    let drive_sim = run.stderr_of("drive-sim");
    let master = run.stderr_of("master");
    let n_zero = count_before(drive_sim, "with zero voltage for faulted nodes").unwrap_or(0);
    let n_recoveries = count_before(master, "recoveries").unwrap_or(0);
    let n_fault_cycles = count_before(master, "with a faulted drive").unwrap_or(0);
    run.check(
        drive_sim.contains("external fault 0xff01"),
        "drive-sim did not log the fault",
    )?;
    run.check(
        master.contains("EMCY 0xff01") && master.contains("fault reset"),
        "master did not log the EMCY and the fault reset",
    )?;
    run.check(
        (1..=50).contains(&n_zero) && n_recoveries >= 1 && n_fault_cycles >= 1,
        &format!(
            "{n_zero} zero-voltage commands, {n_recoveries} recoveries, {n_fault_cycles} fault cycles"
        ),
    )?;
    run.check(
        drive_sim.contains("operation enabled again"),
        "node 1 was not enabled again",
    )?;
    // Bounded: the unfaulted run takes ~13 s in the emulated VM; a stall would take the
    // 20 s lockstep timeout per cycle.
    run.check(
        run.loop_time < Duration::from_secs(90),
        &format!("run took {:?}", run.loop_time),
    )?;
    println!(
        "drive fault mid-run over vcan0: injected at {:.2} s, {N_CYCLES} cycles in {:.2} s wall, \
         {n_zero} zero-voltage commands, {n_fault_cycles} master cycles with a faulted drive, \
         {n_recoveries} recoveries, y = {final_m:?} m",
        injected_at.as_secs_f64(),
        run.loop_time.as_secs_f64(),
    );
    let _ = std::fs::remove_dir_all(&run.dir);
    Ok(())
}

/// A drive stopped by a third party in the middle of a lockstep run (NMT stop to node 1
/// from another socket, once the run is 100 cycles in): its heartbeat tells the master,
/// which reboots it (NMT reset communication, configuration, start, enable) while node 2
/// carries the cycle and the drive-sim answers zero voltage for node 1; the run completes
/// all 300 cycles with no plant fault.
pub fn stopped_drive_is_rebooted_mid_run_over_can() -> CaseResult {
    use can_bridge::frame::{Message, NmtCommand, NmtTarget, NodeId};

    let stop = Message::Nmt {
        command: NmtCommand::Stop,
        target: NmtTarget::Node(NodeId::new(1)?),
    };
    let (run, injected_at) = run_injecting("canstop", &stop, "NMT stop")?;
    let final_m = run.check_lockstep_run(N_CYCLES, STEP_M)?;
    let drive_sim = run.stderr_of("drive-sim");
    let master = run.stderr_of("master");
    let n_zero = count_before(drive_sim, "with zero voltage for faulted nodes").unwrap_or(0);
    let n_recoveries = count_before(master, "recoveries").unwrap_or(0);
    run.check(
        master.contains("rebooting node 1") && n_recoveries >= 1 && n_zero >= 1,
        &format!("no reboot of node 1: {n_recoveries} recoveries, {n_zero} zero-voltage commands"),
    )?;
    run.check(
        drive_sim.contains("node 1 operation enabled again"),
        "node 1 was not enabled again",
    )?;
    run.check(
        run.loop_time < Duration::from_secs(90),
        &format!("run took {:?}", run.loop_time),
    )?;
    println!(
        "drive stopped mid-run over vcan0: NMT stop at {:.2} s, {N_CYCLES} cycles in {:.2} s wall, \
         {n_zero} zero-voltage commands, {n_recoveries} recoveries, y = {final_m:?} m",
        injected_at.as_secs_f64(),
        run.loop_time.as_secs_f64(),
    );
    let _ = std::fs::remove_dir_all(&run.dir);
    Ok(())
}

/// When recovery is impossible the run ends promptly with a clear fault, never a stall
/// until the lockstep timeout: every drive is NMT-stopped by a third party mid-run (NMT
/// stop to all nodes), the drive-sim sees all its nodes stopped and exits with that
/// error, and the plant ends the run at once with a fault naming the unanswered sample
/// ("every command publisher ... has gone"), well before its 20 s lockstep timeout.
pub fn all_drives_stopped_mid_run_ends_the_run_with_a_fault_over_can() -> CaseResult {
    use can_bridge::frame::{Message, NmtCommand, NmtTarget};

    let stop = Message::Nmt {
        command: NmtCommand::Stop,
        target: NmtTarget::All,
    };
    let (run, injected_at) = run_injecting("canallstop", &stop, "NMT stop")?;
    let report: serde_json::Value = serde_json::from_str(&run.report_text)
        .map_err(|e| format!("plant report is not JSON: {e}\n{}", run.transcript()))?;
    let fault = report["fault"].as_str().unwrap_or_default().to_owned();
    let cycles = report["cycles"].as_u64().unwrap_or(0);
    run.check(
        fault.contains("every command publisher") && (100..N_CYCLES).contains(&cycles),
        &format!("plant fault {fault:?} after {cycles} cycles"),
    )?;
    let drive_sim_code = run.exit_code_of("drive-sim");
    run.check(
        drive_sim_code.is_some_and(|c| c != 0)
            && run.stderr_of("drive-sim").contains("stopped every node"),
        &format!("drive-sim exit {drive_sim_code:?} without the stop error"),
    )?;
    // Promptly: the plant checks for publishers every 100 ms; the lockstep timeout is 20 s.
    let after_stop = run.loop_time.saturating_sub(injected_at);
    // The master ends as well (the drive-sim's stopped heartbeats), without its timeout.
    let master_code = run.exit_code_of("master");
    run.check(
        master_code == Some(0)
            && run
                .stderr_of("master")
                .contains("every drive reports NMT stopped"),
        &format!("master exit {master_code:?}"),
    )?;
    run.check(
        after_stop < Duration::from_secs(10),
        &format!("run ended {after_stop:?} after the NMT stop"),
    )?;
    println!(
        "all drives stopped mid-run over vcan0: plant ended {:.2} s after the NMT stop, after {cycles} cycles, fault {fault:?}",
        after_stop.as_secs_f64()
    );
    let _ = std::fs::remove_dir_all(&run.dir);
    Ok(())
}

pub(crate) fn rand_tag() -> u32 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.subsec_nanos())
        .unwrap_or(0)
}
