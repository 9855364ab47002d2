//! `hil test` over a CAN bus: scenarios with a `[can]` section run the loop through the
//! drive-sim and master bridges on vcan0 (`hil run`'s CAN topology), their expectations are
//! checked, and the JUnit file says which held.

use std::time::Duration;

use tests::vm::suite::CaseResult;

use crate::closed_loop::{hil_path, rand_tag, Proc, SCENARIO, STEP_M};

/// The closed-loop case's scenario (lockstep, 300 cycles, a 1 mm step) over vcan0, with
/// `expect` appended.
fn can_scenario(expect: &str) -> String {
    // The master boots the drives once the drive-sim's nodes answer; in the emulated VM that
    // has taken more than the closed-loop case's 20 s (boot retries), so 90 s here.
    let scenario = SCENARIO.replace("startup_timeout_s = 20.0", "startup_timeout_s = 90.0");
    format!("{scenario}\n[can]\ninterface = \"vcan0\"\nemulate_bitrate = true\n\n{expect}")
}

/// Two scenarios over vcan0, one after the other: one whose expectations hold (no deadline
/// miss; both axes at least 0.45 mm into the 1 mm step after 0.3 s: lockstep over the bus
/// ends at 0.561 mm, as measured in the VM, deterministic) and one whose limit the step
/// cannot reach (2 mm). `hil
/// test` exits 1, prints both, and its JUnit file has a testcase for each with one failure,
/// saying measured against limit.
pub fn hil_test_runs_can_scenarios_with_junit() -> CaseResult {
    let hil = hil_path()?;
    let dir = std::env::temp_dir().join(format!("gantry-hil-test-can-{:x}", rand_tag()));
    let scenarios = dir.join("scenarios");
    std::fs::create_dir_all(&scenarios)?;
    let holds = format!(
        "[[expect]]\nmetric = \"deadline_misses\"\nop = \"==\"\nlimit = 0\n\n\
         [[expect]]\nmetric = \"final_position_m\"\nop = \">=\"\nlimit = {}\n",
        0.45 * STEP_M
    );
    let unreachable = format!(
        "[[expect]]\nmetric = \"final_position_m\"\naxis = \"y1\"\nop = \">=\"\nlimit = {}\n",
        2.0 * STEP_M
    );
    std::fs::write(scenarios.join("can-holds.toml"), can_scenario(&holds))?;
    std::fs::write(
        scenarios.join("can-unreachable.toml"),
        can_scenario(&unreachable),
    )?;
    let junit = dir.join("junit.xml");
    let (code, out, err) = Proc::spawn(
        "hil test",
        &hil,
        &[
            "test",
            &scenarios.to_string_lossy(),
            "--junit",
            &junit.to_string_lossy(),
            "--timeout-s",
            "300",
        ],
    )?
    .finish(Duration::from_secs(700));
    let transcript = format!("exit {code:?}\n--- stdout ---\n{out}\n--- stderr ---\n{err}");
    if code != Some(1) {
        return Err(
            format!("hil test should exit 1 (one expectation broken): {transcript}").into(),
        );
    }
    let xml = std::fs::read_to_string(&junit)
        .map_err(|e| format!("no JUnit file {}: {e}; {transcript}", junit.display()))?;
    let testcases = xml.matches("<testcase ").count();
    let failures: Vec<&str> = xml
        .split("<failure message=\"")
        .skip(1)
        .map(|rest| rest.split('"').next().unwrap_or_default())
        .collect();
    let ok = xml.contains("tests=\"2\" failures=\"1\" errors=\"0\"")
        && testcases == 2
        && failures.len() == 1
        && failures[0].contains("final_position_m")
        && failures[0].contains("limit");
    if !ok {
        return Err(format!(
            "JUnit: {testcases} testcases, failures {failures:?}:\n{xml}\n{transcript}"
        )
        .into());
    }
    for name in ["can-holds", "can-unreachable"] {
        if !out.contains(name) {
            return Err(format!("the table does not name {name}: {transcript}").into());
        }
    }
    println!(
        "hil test over vcan0: 2 scenarios, failure as expected: {}",
        failures[0]
    );
    let _ = std::fs::remove_dir_all(&dir);
    Ok(())
}
