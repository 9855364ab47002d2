//! Your own controller in the loop: the PD example written with the Rust SDK, the C API
//! and the Python SDK, each launched by `hil run` and attached by hand, in lockstep and
//! realtime; the three give bit-identical lockstep runs; the Python structures have the
//! Rust wire layout; bad controller settings give one clear line each.

use std::io::{BufRead, BufReader};
use std::path::PathBuf;
use std::process::{Command, Stdio};

use tests::{hil, hil_bin, hil_ok, instance, json};

const LANGS: [&str; 3] = ["rust", "c", "python"];

fn scenario_file(tag: &str, text: &str) -> PathBuf {
    let path = std::env::temp_dir().join(format!("{}.toml", instance(tag)));
    std::fs::write(&path, text).unwrap();
    path
}

/// `hil run --json` of the example of `lang` with extra flags; the report.
fn run_example(lang: &str, extra: &[&str]) -> serde_json::Value {
    let path = scenario_file(&format!("sdk-{lang}"), &tests::sdk::example_scenario(lang));
    let mut args = vec!["run", "--json", "--scenario", path.to_str().unwrap()];
    args.extend_from_slice(extra);
    let out = hil_ok(&args);
    let _ = std::fs::remove_file(&path);
    json(&out)
}

#[test]
fn the_same_pd_law_in_rust_c_and_python_gives_bit_identical_lockstep_runs() {
    let _machine = tests::machine_shared();
    let mut telemetry = Vec::new();
    for lang in LANGS {
        let file = std::env::temp_dir().join(format!("{}.mcap", instance(lang)));
        let report = run_example(
            lang,
            &["--duration-s", "0.3", "--record", file.to_str().unwrap()],
        );
        assert_eq!(report["cycles"], 3000, "{lang}: {report:#}");
        assert_eq!(report["rejected_commands"], 0, "{lang}");
        assert_eq!(report["laws"], serde_json::json!(["external"]));
        // The step is tracked: it moved, and towards 1 mm.
        let y = report["final_position_m"][0].as_f64().unwrap();
        assert!((0.5e-3..1.5e-3).contains(&y), "{lang}: y1 = {y}");
        let out = hil_ok(&["inspect", file.to_str().unwrap(), "--dump", "/telemetry"]);
        let states: Vec<String> = String::from_utf8_lossy(&out.stdout)
            .lines()
            .map(|line| {
                let t: serde_json::Value = serde_json::from_str(line).unwrap();
                format!("{} {} {}", t["state"], t["applied_uq_v"], t["applied_ud_v"])
            })
            .collect();
        assert_eq!(states.len(), 3000, "{lang}");
        telemetry.push((lang, states, report));
        let _ = std::fs::remove_file(&file);
    }
    let (_, rust, rust_report) = &telemetry[0];
    for (lang, states, report) in &telemetry[1..] {
        let first_difference = rust.iter().zip(states).position(|(a, b)| a != b);
        assert_eq!(first_difference, None, "{lang} differs from rust");
        assert_eq!(report["final_position_m"], rust_report["final_position_m"]);
        assert_eq!(
            report["max_sync_error_mm"],
            rust_report["max_sync_error_mm"]
        );
    }
}

#[test]
fn every_sdk_controller_keeps_a_realtime_loop_at_1_khz() {
    let _machine = tests::machine_alone();
    for lang in LANGS {
        let report = run_example(
            lang,
            &[
                "--mode",
                "realtime",
                "--rate-hz",
                "1000",
                "--duration-s",
                "1",
            ],
        );
        let cycles = report["cycles"].as_u64().unwrap();
        let answered = report["round_trip_ns"]["count"].as_u64().unwrap();
        assert_eq!(cycles, 1000, "{lang}: {report:#}");
        // A loaded CI machine misses a few deadlines; the loop must still be answered.
        assert!(answered >= 800, "{lang}: {answered} of {cycles} answered");
        assert_eq!(report["fault"], serde_json::Value::Null, "{lang}");
    }
}

/// Starts `hil run --attach 1`, reads the line it prints for the user, and starts the
/// controller with exactly those variables (as a user would paste them).
fn run_attached(lang: &str, program: &[String], extra_env: &[(&str, String)]) {
    let path = scenario_file(
        &format!("attach-{lang}"),
        &tests::sdk::example_scenario(lang),
    );
    let mut run = Command::new(hil_bin())
        .args([
            "run",
            "--json",
            "--duration-s",
            "0.2",
            "--attach",
            "1",
            "--scenario",
        ])
        .arg(&path)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut stderr = BufReader::new(run.stderr.take().unwrap());
    let mut printed = String::new();
    let mut line = String::new();
    while stderr.read_line(&mut line).unwrap() > 0 {
        printed.push_str(&line);
        if line.contains("<your controller>") {
            break;
        }
        line.clear();
    }
    assert!(printed.contains("is attached"), "{printed}");
    let vars: Vec<(String, String)> = line
        .split_whitespace()
        .filter_map(|word| word.split_once('='))
        .map(|(k, v)| (k.to_string(), v.trim_matches('\'').to_string()))
        .collect();
    assert!(
        vars.iter().any(|(k, _)| k == "GANTRY_HIL_INSTANCE"),
        "{line}"
    );
    let controller = Command::new(&program[0])
        .args(&program[1..])
        .envs(vars)
        .envs(extra_env.iter().map(|(k, v)| (*k, v.as_str())))
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .unwrap();
    let out = run.wait_with_output().unwrap();
    assert!(
        controller.success(),
        "{lang}: the attached controller failed"
    );
    assert!(out.status.success(), "{lang}: hil run --attach failed");
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(report["cycles"], 2000, "{lang}: {report:#}");
    let _ = std::fs::remove_file(&path);
}

#[test]
fn every_sdk_controller_runs_attached_from_the_printed_command() {
    let _machine = tests::machine_shared();
    run_attached("rust", &[tests::sdk::rust_pd().display().to_string()], &[]);
    run_attached("c", &[tests::sdk::c_pd().display().to_string()], &[]);
    let (python, script, sdk) = tests::sdk::python_pd();
    run_attached(
        "python",
        &[python.display().to_string(), script.display().to_string()],
        &[("PYTHONPATH", sdk.display().to_string())],
    );
}

#[test]
fn the_python_structures_have_the_rust_wire_layout() {
    let _machine = tests::machine_shared();
    let rust = json(&hil_ok(&["wire-layout", "--json"]));
    let py: serde_json::Value = serde_json::from_str(&python_sdk_prints(
        "import json, gantry_hil; print(json.dumps(gantry_hil.layout()))",
    ))
    .unwrap();
    let types = rust.as_array().unwrap();
    assert_eq!(
        types.len(),
        4,
        "Sample, Command, PostedSample, PostedCommand"
    );
    for t in types {
        let name = t["type_name"].as_str().unwrap();
        let mirror = &py[name];
        assert_eq!(mirror["size"], t["size"], "{name}");
        assert_eq!(mirror["align"], t["align"], "{name}");
        for field in t["fields"].as_array().unwrap() {
            let (field_name, offset) = (field[0].as_str().unwrap(), &field[1]);
            assert_eq!(&mirror["fields"][field_name], offset, "{name}.{field_name}");
        }
        assert_eq!(
            mirror["fields"].as_object().unwrap().len(),
            t["fields"].as_array().unwrap().len(),
            "{name}"
        );
    }
}

/// What the Python `code` prints with the repository's SDK on its path (it must succeed).
fn python_sdk_prints(code: &str) -> String {
    let (python, _, sdk) = tests::sdk::python_pd();
    let out = Command::new(python)
        .args(["-c", code])
        .env("PYTHONPATH", sdk)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

#[test]
fn the_python_sdk_gives_up_on_a_silent_plant_when_the_rust_one_does() {
    for startup_s in [0.25, 2.0, 20.0] {
        let py: f64 = python_sdk_prints(&format!(
            "import gantry_hil.controller as c; print(repr(c.Config(instance='x', \
             controller_id=1, drives=[0], startup_timeout_s={startup_s}).plant_silence_limit_s()))"
        ))
        .trim()
        .parse()
        .unwrap();
        let rust =
            runtime::scenario::plant_silence_limit(std::time::Duration::from_secs_f64(startup_s));
        assert_eq!(py, rust.as_secs_f64(), "startup timeout {startup_s} s");
    }
}

#[test]
fn the_python_sdk_refuses_a_machine_whose_loads_and_stores_may_reorder() {
    // Its lanes are seqlocks read and written with plain ctypes accesses: sound on x86-64
    // only. Told it runs on aarch64, it must refuse before it connects, naming the machine.
    let out = python_sdk_prints(
        "import gantry_hil.controller as c\n\
         c.platform.machine = lambda: 'aarch64'\n\
         try:\n    c.Controller(c.Config(instance='never-served', controller_id=1, drives=[0]))\n\
         except c.HilError as e:\n    print(e)\n",
    );
    assert!(out.contains("'aarch64'"), "{out}");
    assert!(out.contains("x86-64"), "{out}");
}

/// `hil run --attach 1` with the controller started by hand with `vars` changed.
fn attached_with(tag: &str, change: &[(&str, &str)]) -> (String, String) {
    let path = scenario_file(tag, &tests::sdk::example_scenario("rust"));
    let mut run = Command::new(hil_bin())
        .args(["run", "--duration-s", "0.05", "--attach", "1", "--scenario"])
        .arg(&path)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut stderr = BufReader::new(run.stderr.take().unwrap());
    let mut line = String::new();
    while stderr.read_line(&mut line).unwrap() > 0 && !line.contains("<your controller>") {
        line.clear();
    }
    let mut vars: Vec<(String, String)> = line
        .split_whitespace()
        .filter_map(|word| word.split_once('='))
        .map(|(k, v)| (k.to_string(), v.trim_matches('\'').to_string()))
        .collect();
    for (k, v) in change {
        vars.retain(|(name, _)| name != k);
        vars.push((k.to_string(), v.to_string()));
    }
    let controller = Command::new(tests::sdk::rust_pd())
        .envs(vars)
        .env("GANTRY_HIL_STARTUP_TIMEOUT_S", "2")
        .output()
        .unwrap();
    let _ = run.kill();
    let mut rest = String::new();
    let _ = std::io::Read::read_to_string(&mut stderr, &mut rest);
    let _ = run.wait();
    let _ = std::fs::remove_file(&path);
    (
        rest,
        String::from_utf8_lossy(&controller.stderr).into_owned(),
    )
}

#[test]
fn a_wrong_controller_id_or_drive_or_layout_gives_one_clear_line() {
    let _machine = tests::machine_shared();
    // An id the run did not plan has no command board: the controller cannot connect.
    let (_, controller) = attached_with("unknown-id", &[("GANTRY_HIL_CONTROLLER_ID", "9")]);
    assert!(
        controller.contains("no command board for controller 9")
            && controller.contains("did not plan that controller id"),
        "{controller}"
    );
    let (plant, _) = attached_with("foreign-drive", &[("GANTRY_HIL_DRIVES", "0,1,2")]);
    assert!(plant.contains("drive 2"), "{plant}");
    let (_, controller) = attached_with("bad-drives", &[("GANTRY_HIL_DRIVES", "0,x")]);
    assert!(controller.contains("GANTRY_HIL_DRIVES"), "{controller}");

    // A Python Command of another size than the instance's: refused naming the layout.
    let inst = instance("layout");
    let mut run = Command::new(hil_bin())
        .args([
            "run",
            "--duration-s",
            "0.05",
            "--attach",
            "1",
            "--instance",
            &inst,
        ])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let (python, _, sdk) = tests::sdk::python_pd();
    let script = format!(
        r#"
import ctypes, gantry_hil, gantry_hil.controller as c, gantry_hil.wire as w
class Wrong(ctypes.Structure):
    _fields_ = w.PostedCommand._fields_ + [("extra", ctypes.c_uint64)]
    @staticmethod
    def type_name(): return "gantry_hil::PostedCommand"
c.PostedCommand = Wrong
cfg = c.Config(instance="{inst}", controller_id=1, drives=[0, 1], startup_timeout_s=10.0)
try:
    c.Controller(cfg)
    print("accepted")
except gantry_hil.WireLayoutMismatch as e:
    print(e)
"#
    );
    let out = Command::new(python)
        .args(["-c", &script])
        .env("PYTHONPATH", sdk)
        .output()
        .unwrap();
    let _ = run.kill();
    let _ = run.wait();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        text.contains("wire layout mismatch"),
        "{text}{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn a_controller_command_that_does_not_exist_fails_the_run_naming_it() {
    let _machine = tests::machine_shared();
    let text = tests::sdk::example_scenario("rust").replace(
        &format!("{:?}", tests::sdk::rust_pd().display().to_string()),
        "\"/nonexistent/controller\"",
    );
    let path = scenario_file("missing-program", &text);
    let out = hil(&["run", "--scenario", path.to_str().unwrap()]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    assert!(stderr.contains("/nonexistent/controller"), "{stderr}");
    let _ = std::fs::remove_file(&path);
}

#[test]
fn bench_sdk_measures_every_sdk_next_to_the_built_in_controller() {
    let _machine = tests::machine_alone();
    let (python, _, _) = tests::sdk::python_pd();
    let repo = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let out = Command::new(hil_bin())
        .current_dir(&repo)
        .args([
            "bench",
            "sdk",
            "--json",
            "--cycles",
            "500",
            "--realtime-s",
            "0.2",
        ])
        .arg("--rust")
        .arg(tests::sdk::rust_pd())
        .arg("--c")
        .arg(tests::sdk::c_pd())
        .arg("--python")
        .arg(python)
        .output()
        .unwrap();
    let table = json(&out);
    let rows = table["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 8, "{table:#}");
    for row in rows {
        let (answered, cycles) = (
            row["answered"].as_u64().unwrap(),
            row["cycles"].as_u64().unwrap(),
        );
        if row["mode"] == "lockstep" {
            assert_eq!(answered, cycles, "{row}");
        } else {
            // How many realtime deadlines a shared machine misses is timing, not checked;
            // that the loop ran, and that each timed cycle was answered or counted as a
            // miss, is (cycle 0 arms the clock under `run.start = "first-answer"`: it has
            // no timed round trip).
            let misses = row["deadline_misses"].as_u64().unwrap();
            assert!(answered > 0 && answered < cycles, "{row}");
            assert!(answered + misses + 1 >= cycles && misses < cycles, "{row}");
        }
        assert!(row["round_trip_p50_ns"].as_u64().unwrap() > 0, "{row}");
    }
    let names: Vec<&str> = rows
        .iter()
        .map(|r| r["controller"].as_str().unwrap())
        .collect();
    assert!(names.contains(&"Python SDK (PD)") && names.contains(&"built-in (gslqr)"));
}
