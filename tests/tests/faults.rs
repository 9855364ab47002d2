//! The fault-injection suite: `hil faults --json` runs every case against the real
//! processes (kills, stops, Ctrl-C, a second run, foreign publishers, bad commands, a full
//! disk, a wire-layout mismatch); every fault must be detected, nothing lost silently, and
//! each case must end with the exit code and reaction it requires (`faults` crate docs).

use tests::{hil, json};

#[test]
fn every_injected_fault_is_detected_and_handled_as_its_case_requires() {
    let out = hil(&["faults", "--json"]);
    let table = json(&out);
    let rows = table["rows"].as_array().expect("rows");
    assert_eq!(rows.len(), 20, "{table:#}");
    let mut failures = Vec::new();
    for row in rows {
        let ok = row["ok"] == true && row["detected"] == true && row["lost"] == "0";
        if !ok {
            failures.push(format!("{row}"));
        }
    }
    assert!(
        failures.is_empty(),
        "cases that did not behave:\n{}\nstderr:\n{}",
        failures.join("\n"),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(out.status.success());
}
