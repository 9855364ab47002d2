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

use tests::vm::suite::CaseResult;

/// Seed 000's gantry in lockstep at 1 kHz for 0.3 s, with a 1 mm step on both drives
/// from t = 0 (the default scenario's step (34) starts at 1 s).
const SCENARIO: &str = r#"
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

const STEP_M: f64 = 0.001;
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
struct Proc {
    name: &'static str,
    child: Child,
}

impl Proc {
    fn spawn(name: &'static str, hil: &PathBuf, args: &[&str]) -> Result<Self, String> {
        let child = Command::new(hil)
            .args(args)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .map_err(|e| format!("start {name}: {e}"))?;
        Ok(Self { name, child })
    }

    /// Waits up to `timeout`; kills the process if it does not end. Returns exit code,
    /// stdout, stderr.
    fn finish(mut self, timeout: Duration) -> (Option<i32>, String, String) {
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

/// Plant, drive-sim, master and controller close the loop over vcan0 in lockstep: the plant
/// runs all 300 cycles with no deadline miss, no late or rejected command and no fault,
/// both drives move toward the 1 mm step, every process exits 0, and the drive-sim's
/// candump log holds the cyclic traffic.
pub fn closed_loop_over_can() -> CaseResult {
    let hil = hil_path()?;
    let tag = format!("{}-{:x}", std::process::id(), rand_tag());
    let plant_instance = format!("canloop-{tag}");
    let bus_instance = format!("canloop-{tag}-bus");
    let dir = std::env::temp_dir().join(format!("gantry-canloop-{tag}"));
    std::fs::create_dir_all(&dir)?;
    let scenario = dir.join("scenario.toml");
    std::fs::write(&scenario, SCENARIO)?;
    let scenario = scenario.to_string_lossy().into_owned();
    let log = dir.join("drive-sim.log").to_string_lossy().into_owned();

    let started = Instant::now();
    let plant = Proc::spawn(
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
    )?;
    let drive_sim = Proc::spawn(
        "drive-sim",
        &hil,
        &[
            "can-bridge",
            "--role",
            "drive-sim",
            "--iface",
            "vcan0",
            "--instance",
            &plant_instance,
            "--scenario",
            &scenario,
            "--log",
            &log,
        ],
    )?;
    let master = Proc::spawn(
        "master",
        &hil,
        &[
            "can-bridge",
            "--role",
            "master",
            "--iface",
            "vcan0",
            "--instance",
            &bus_instance,
            "--scenario",
            &scenario,
        ],
    )?;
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

    let (plant_code, report, plant_err) = plant.finish(Duration::from_secs(120));
    let loop_time = started.elapsed();
    let mut others = Vec::new();
    for p in [drive_sim, master, controller] {
        let name = p.name;
        let (code, out, err) = p.finish(Duration::from_secs(10));
        others.push((name, code, out, err));
    }
    let transcript = || {
        let mut t = format!("plant-server exit {plant_code:?}\n{report}\n{plant_err}\n");
        for (name, code, out, err) in &others {
            t.push_str(&format!("--- {name} exit {code:?}\n{out}{err}\n"));
        }
        t
    };
    if plant_code != Some(0) {
        return Err(format!("plant-server failed\n{}", transcript()).into());
    }
    let report: serde_json::Value = serde_json::from_str(&report)
        .map_err(|e| format!("plant report is not JSON: {e}\n{}", transcript()))?;
    let field = |name: &str| report.get(name).cloned().unwrap_or(serde_json::Value::Null);
    let check = |ok: bool, what: &str| -> CaseResult {
        if ok {
            Ok(())
        } else {
            Err(format!("{what}\n{}", transcript()).into())
        }
    };
    check(field("cycles").as_u64() == Some(N_CYCLES), "cycles")?;
    check(
        field("deadline_misses").as_u64() == Some(0),
        "deadline misses",
    )?;
    check(field("late_commands").as_u64() == Some(0), "late commands")?;
    check(
        field("rejected_commands").as_u64() == Some(0),
        "rejected commands",
    )?;
    check(field("fault").is_null(), "plant fault")?;
    let final_m: Vec<f64> = field("final_position_m")
        .as_array()
        .map(|a| a.iter().filter_map(serde_json::Value::as_f64).collect())
        .unwrap_or_default();
    check(
        final_m.len() == 2
            && final_m
                .iter()
                .all(|y| *y > 0.2 * STEP_M && *y < 2.0 * STEP_M),
        &format!("y1/y2 = {final_m:?} m did not move toward the {STEP_M} m step"),
    )?;
    for (name, code, _, _) in &others {
        check(*code == Some(0), &format!("{name} exit code {code:?}"))?;
    }
    let log_text = std::fs::read_to_string(&log)?;
    let n_sync = log_text.lines().filter(|l| l.ends_with(" 080#")).count() as u64;
    let n_rpdo2 = log_text.lines().filter(|l| l.contains(" 301#")).count() as u64;
    check(
        n_sync >= N_CYCLES && n_rpdo2 >= N_CYCLES,
        &format!("candump log has {n_sync} SYNCs and {n_rpdo2} RPDO2 of node 1"),
    )?;
    println!(
        "closed loop over vcan0: {N_CYCLES} cycles in {:.2} s wall ({:.0} cycles/s), y = {final_m:?} m, \
         plant round trip {}",
        loop_time.as_secs_f64(),
        N_CYCLES as f64 / loop_time.as_secs_f64(),
        report["round_trip_ns"]
    );
    let _ = std::fs::remove_dir_all(&dir);
    Ok(())
}

fn rand_tag() -> u32 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.subsec_nanos())
        .unwrap_or(0)
}
