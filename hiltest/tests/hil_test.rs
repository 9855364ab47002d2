//! `hil test` end to end: the built `hil` runs the shipped `scenarios/tests` set and writes
//! JUnit XML that an independent parser (the `junitparser` Python package) reads; a
//! deliberately broken controller parameter fails the expectation it should, with measured
//! vs limit; a bad expectation stops everything before any process starts.

mod common;

use common::{hil, hil_bin, repo, run_python, serial};

/// Reads a JUnit file with junitparser: one JSON object per testcase.
const READ_JUNIT: &str = r#"
import json, sys
from junitparser import JUnitXml, Failure, Error
xml = JUnitXml.fromfile(sys.stdin.read().strip())
cases = []
for suite in xml:
    for case in suite:
        cases.append({
            "suite": suite.name, "name": case.name, "classname": case.classname,
            "time": case.time,
            "failures": [r.message for r in case.result if isinstance(r, Failure)],
            "errors": [r.message for r in case.result if isinstance(r, Error)],
        })
print(json.dumps({"tests": xml.tests, "failures": xml.failures, "errors": xml.errors, "cases": cases}))
"#;

fn read_junit(path: &std::path::Path) -> serde_json::Value {
    let (ok, stdout, stderr) = run_python(READ_JUNIT, &path.display().to_string());
    assert!(
        ok,
        "junitparser could not read {}: {stderr}",
        path.display()
    );
    serde_json::from_str(&stdout).expect("the reader prints JSON")
}

fn scenario_files(dir: &std::path::Path) -> Vec<String> {
    let mut names = Vec::new();
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.is_dir() {
            let sub = path.file_name().unwrap().to_string_lossy().into_owned();
            names.extend(
                scenario_files(&path)
                    .into_iter()
                    .map(|n| format!("{sub}/{n}")),
            );
        } else if path.extension().is_some_and(|e| e == "toml") {
            names.push(path.file_stem().unwrap().to_string_lossy().into_owned());
        }
    }
    names
}

#[test]
fn the_shipped_scenarios_pass_and_their_junit_file_reads_in_junitparser() {
    let _machine = serial();
    let dir = tempfile::tempdir().unwrap();
    let junit = dir.path().join("reports/junit.xml");
    let (code, stdout, stderr) = hil(&[
        "test",
        "scenarios/tests",
        "--junit",
        junit.to_str().unwrap(),
    ]);
    assert_eq!(
        code, 0,
        "hil test scenarios/tests failed:\n{stdout}\n{stderr}"
    );
    assert!(stdout.contains("every expectation held"), "{stdout}");
    let expected = scenario_files(&repo().join("scenarios/tests"));
    assert!(expected.len() >= 8, "{expected:?}");
    let report = read_junit(&junit);
    assert_eq!(report["tests"], expected.len(), "{report}");
    assert_eq!(report["failures"], 0, "{report}");
    assert_eq!(report["errors"], 0, "{report}");
    let cases = report["cases"].as_array().unwrap();
    for name in &expected {
        let (classname, stem) = match name.rsplit_once('/') {
            Some((dir, stem)) => (format!("hil test.{dir}"), stem),
            None => ("hil test".to_string(), name.as_str()),
        };
        let case = cases
            .iter()
            .find(|c| c["name"] == stem && c["classname"] == classname.as_str())
            .unwrap_or_else(|| panic!("no testcase for {name} in {report}"));
        assert!(case["failures"].as_array().unwrap().is_empty(), "{case}");
        assert!(case["time"].as_f64().unwrap() > 0.0, "{case}");
    }
    // The table has a row per expectation with the measured value and the limit.
    let row = stdout
        .lines()
        .find(|l| l.starts_with("| seed000/gslqr | max_sync_error_mm <= 0.98 | "))
        .unwrap_or_else(|| panic!("no row for seed000/gslqr's sync error:\n{stdout}"));
    let cells: Vec<&str> = row.split('|').map(str::trim).collect();
    let measured_mm: f64 = cells[3].strip_suffix(" mm").unwrap().parse().unwrap();
    assert!(measured_mm > 0.0 && measured_mm <= 0.98, "{row}");
    assert_eq!(&cells[4..6], ["<= 0.98 mm", "pass"], "{row}");
}

#[test]
fn a_broken_controller_parameter_fails_the_right_expectation_with_measured_and_limit() {
    let _machine = serial();
    let dir = tempfile::tempdir().unwrap();
    // GSLQR with an input weight 100 times the seed's: the beam follows the step too slowly.
    let good = std::fs::read_to_string(repo().join("scenarios/tests/seed000/gslqr.toml")).unwrap();
    assert!(good.contains("\nr = 0.02\n"));
    let broken = good.replace("\nr = 0.02\n", "\nr = 2.0\n");
    std::fs::write(dir.path().join("gslqr-slow.toml"), broken).unwrap();
    std::fs::write(dir.path().join("gslqr.toml"), good).unwrap();
    let junit = dir.path().join("junit.xml");
    let kept = dir.path().join("failures");
    let (code, stdout, stderr) = hil(&[
        "test",
        dir.path().to_str().unwrap(),
        "--json",
        "--junit",
        junit.to_str().unwrap(),
        "--record-failures",
        kept.to_str().unwrap(),
    ]);
    assert_eq!(
        code, 1,
        "a broken expectation must fail hil test:\n{stdout}\n{stderr}"
    );
    let summary: serde_json::Value = serde_json::from_str(&stdout).expect("--json prints JSON");
    let cases = summary["cases"].as_array().unwrap();
    let slow = cases.iter().find(|c| c["name"] == "gslqr-slow").unwrap();
    let good = cases.iter().find(|c| c["name"] == "gslqr").unwrap();
    assert_eq!(good["passed"], true, "{good}");
    assert_eq!(slow["passed"], false, "{slow}");
    let failed: Vec<&str> = slow["checks"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|c| c["passed"] == false)
        .map(|c| c["metric"].as_str().unwrap())
        .collect();
    // Slower tracking: the tracking error, the rise and the settling break; the
    // synchronization (which the weights on the sync states hold) and the counts do not.
    for metric in [
        "rms_tracking_error_m",
        "rise_time_s",
        "settling_time_s",
        "steady_state_error_m",
    ] {
        assert!(
            failed.contains(&metric),
            "{metric} did not fail: {failed:?}"
        );
    }
    for metric in [
        "max_sync_error_mm",
        "deadline_misses",
        "saturated_cycles",
        "rejected_commands",
    ] {
        assert!(!failed.contains(&metric), "{metric} failed: {failed:?}");
    }
    let rms = slow["checks"]
        .as_array()
        .unwrap()
        .iter()
        .find(|c| c["metric"] == "rms_tracking_error_m")
        .unwrap();
    assert!(rms["measured"].as_f64().unwrap() > 0.044, "{rms}");
    // JUnit: one testcase per scenario, one failure per broken expectation, saying
    // measured vs limit.
    let report = read_junit(&junit);
    assert_eq!(report["tests"], 2, "{report}");
    assert_eq!(report["failures"], 1, "{report}");
    let case = report["cases"]
        .as_array()
        .unwrap()
        .iter()
        .find(|c| c["name"] == "gslqr-slow")
        .unwrap();
    let messages: Vec<&str> = case["failures"]
        .as_array()
        .unwrap()
        .iter()
        .map(|m| m.as_str().unwrap())
        .collect();
    assert_eq!(messages.len(), failed.len(), "{messages:?}");
    let rms_message = messages
        .iter()
        .find(|m| m.starts_with("rms_tracking_error_m <= 0.044"))
        .unwrap_or_else(|| panic!("{messages:?}"));
    assert!(rms_message.contains("measured 0.0"), "{rms_message}");
    assert!(rms_message.contains(", limit <= 0.044 m"), "{rms_message}");
    let rise_message = messages
        .iter()
        .find(|m| m.starts_with("rise_time_s"))
        .unwrap();
    assert!(
        rise_message.contains("never reaches the upper rise limit"),
        "{rise_message}"
    );
    // --record-failures kept the failed run only: its recording, figures, scenario, report.
    let out = kept.join("gslqr-slow");
    for file in [
        "recording.mcap",
        "scenario.toml",
        "report.json",
        "failures.txt",
    ] {
        assert!(
            out.join(file).is_file(),
            "{file} not kept in {}",
            out.display()
        );
    }
    let n_png = std::fs::read_dir(out.join("plots"))
        .unwrap()
        .filter(|e| {
            e.as_ref()
                .unwrap()
                .path()
                .extension()
                .is_some_and(|x| x == "png")
        })
        .count();
    assert!(n_png >= 3, "{n_png} figures kept");
    assert!(
        !kept.join("gslqr").exists(),
        "a passing scenario's recording was kept"
    );
}

#[test]
fn a_bad_expectation_is_an_error_naming_the_file_and_field_before_anything_runs() {
    let _machine = serial();
    let dir = tempfile::tempdir().unwrap();
    let base = std::fs::read_to_string(repo().join("scenarios/tests/seed000/gslqr.toml")).unwrap();
    let cases = [
        (
            "metric",
            "metric = \"overshot_percent\"\nop = \"<\"\nlimit = 1\n",
            "expect[11].metric",
        ),
        (
            "axis",
            "metric = \"rise_time_s\"\naxis = \"y3\"\nop = \"<\"\nlimit = 1\n",
            "expect[11].axis",
        ),
        (
            "window",
            "metric = \"rise_time_s\"\nwindow_s = [1.0, 9.0]\nop = \"<\"\nlimit = 1\n",
            "expect[11].window_s",
        ),
    ];
    hil_bin();
    for (what, entry, field) in cases {
        let path = dir.path().join(format!("bad-{what}.toml"));
        std::fs::write(&path, format!("{base}\n[[expect]]\n{entry}")).unwrap();
        let junit = dir.path().join(format!("{what}.xml"));
        let started = std::time::Instant::now();
        let (code, stdout, stderr) = hil(&[
            "test",
            path.to_str().unwrap(),
            "--junit",
            junit.to_str().unwrap(),
        ]);
        assert_eq!(code, 1, "{stdout}{stderr}");
        let line = stderr
            .lines()
            .find(|l| l.starts_with("hil test: error:"))
            .unwrap_or("");
        assert!(line.contains(path.to_str().unwrap()), "{stderr}");
        assert!(line.contains(field), "{field} not in {stderr}");
        assert!(!stderr.contains("panicked"), "{stderr}");
        assert!(!junit.exists(), "nothing ran, yet a JUnit file was written");
        // Nothing started: no recorder line, and no three-second run.
        assert!(!stderr.contains("recorder:"), "{stderr}");
        assert!(started.elapsed().as_secs_f64() < 5.0);
    }
}

#[test]
fn filter_selects_scenarios_by_name_and_an_empty_selection_is_an_error() {
    let _machine = serial();
    let (code, stdout, stderr) = hil(&["test", "scenarios/tests", "--filter", "faults/", "--json"]);
    assert_eq!(code, 0, "{stdout}{stderr}");
    let summary: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    let names: Vec<&str> = summary["cases"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c["name"].as_str().unwrap())
        .collect();
    assert_eq!(names, ["faults/late-controller"]);
    // The late controller: deadline misses and the fault stop, both expected.
    let case = &summary["cases"][0];
    assert!(
        case["report"]["deadline_misses"].as_u64().unwrap() >= 20,
        "{case}"
    );
    assert!(
        case["report"]["fault"]
            .as_str()
            .unwrap()
            .contains("deadline misses"),
        "{case}"
    );
    let (code, _, stderr) = hil(&["test", "scenarios/tests", "--filter", "no-such-scenario"]);
    assert_eq!(code, 1);
    assert!(
        stderr.contains("no scenario files") && stderr.contains("--filter no-such-scenario"),
        "{stderr}"
    );
}
