//! `hil run` end to end: real plant-server and controller processes over shared memory.

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use tests::{
    alive, children_of, cmdline, hil_bin, hil_fails, hil_ok, instance, json, leftover_files,
};

fn f64_at(v: &serde_json::Value, path: &[&str]) -> f64 {
    let mut cur = v;
    for key in path {
        cur = &cur[*key];
    }
    cur.as_f64()
        .unwrap_or_else(|| panic!("{} is not a number in {v}", path.join(".")))
}

#[test]
fn lockstep_loop_tracks_the_step_and_two_runs_are_bit_identical() {
    let _machine = tests::machine_shared();
    let run = |tag: &str| {
        let inst = instance(tag);
        let out = hil_ok(&["run", "--json", "--duration-s", "1.9", "--instance", &inst]);
        assert!(
            leftover_files(&inst).is_empty(),
            "shared memory left behind: {:?}",
            leftover_files(&inst)
        );
        json(&out)
    };
    let a = run("det-a");
    let b = run("det-b");
    assert_eq!(a["cycles"], 19_000);
    assert_eq!(a["deadline_misses"], 0);
    assert_eq!(a["mode"], "lockstep");
    // The step of seed 000 eq. (34) goes to 0.1 m at t = 1 s. The seed's weights leave a
    // slow closed-loop pole at -3.1 rad/s, so 0.9 s later the drives are within 10 % of the
    // step, together.
    let y1 = a["final_position_m"][0].as_f64().unwrap();
    let y2 = a["final_position_m"][1].as_f64().unwrap();
    assert!((0.09..0.1005).contains(&y1), "y1 ends at {y1} m");
    assert!(
        (y1 - y2).abs() < 20e-6,
        "y1 {y1} and y2 {y2} apart at the end"
    );
    let sync = f64_at(&a, &["max_sync_error_mm"]);
    assert!(sync > 0.0 && sync < 5.0, "max sync error {sync} mm");
    let rms = a["rms_tracking_error_m"].as_array().unwrap();
    assert_eq!(rms.len(), 2);
    assert!(f64_at(&a, &["round_trip_ns", "p50"]) > 0.0);
    // Determinism: everything that does not depend on the wall clock is identical.
    for key in [
        "final_position_m",
        "max_tracking_error_m",
        "rms_tracking_error_m",
        "max_sync_error_mm",
        "saturated_cycles",
    ] {
        assert_eq!(a[key], b[key], "{key} differs between two lockstep runs");
    }
}

#[test]
fn realtime_mode_at_1khz_reports_latency_and_tick_lateness() {
    let _machine = tests::machine_alone();
    let inst = instance("rt");
    let out = hil_ok(&[
        "run",
        "--json",
        "--mode",
        "realtime",
        "--rate-hz",
        "1000",
        "--duration-s",
        "1.0",
        "--instance",
        &inst,
    ]);
    let r = json(&out);
    assert_eq!(r["mode"], "realtime");
    assert_eq!(r["cycles"], 1000);
    let answered = r["round_trip_ns"]["count"].as_u64().unwrap();
    let misses = r["deadline_misses"].as_u64().unwrap();
    // Cycle 0 starts the clock (`run.start = "first-answer"`) and is in no timing figure.
    assert_eq!(
        answered + misses,
        999,
        "every cycle on the clock is either answered or a miss"
    );
    assert!(
        r["late_tick_misses"].as_u64().unwrap() <= misses,
        "the misses woken past the deadline are among the misses"
    );
    for key in ["p50", "p90", "p99", "p999", "max"] {
        assert!(
            f64_at(&r, &["round_trip_ns", key]) > 0.0,
            "round_trip_ns.{key}"
        );
    }
    assert!(f64_at(&r, &["round_trip_ns", "p50"]) <= f64_at(&r, &["round_trip_ns", "max"]));
    assert_eq!(r["tick_lateness_ns"]["count"], 999);
    // Wall time of a 1 s realtime run is about 1 s (not lockstep speed).
    assert!(f64_at(&r, &["wall_s"]) > 0.9, "wall_s {}", r["wall_s"]);
    assert!(leftover_files(&inst).is_empty());
}

/// Starts a long realtime run and returns the launcher and its children once all are up.
/// The caller waits for the launcher (`wait_with_timeout`); if the children never start, the
/// launcher is killed before the panic.
#[allow(clippy::zombie_processes)]
fn start_long_run(inst: &str) -> (std::process::Child, Vec<u32>) {
    let child = Command::new(hil_bin())
        .args([
            "run",
            "--mode",
            "realtime",
            "--rate-hz",
            "1000",
            "--duration-s",
            "60",
            "--instance",
            inst,
        ])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start hil");
    let started = Instant::now();
    loop {
        let kids = children_of(child.id());
        if kids.len() == 2 && kids.iter().all(|&k| cmdline(k).contains("--instance")) {
            // Give the loop time to start cycling.
            std::thread::sleep(Duration::from_millis(500));
            return (child, kids);
        }
        assert!(
            started.elapsed() < Duration::from_secs(20),
            "children did not start"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn wait_with_timeout(child: std::process::Child, timeout: Duration) -> std::process::Output {
    let pid = child.id();
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let _ = tx.send(child.wait_with_output());
    });
    match rx.recv_timeout(timeout) {
        Ok(out) => out.expect("wait for hil"),
        Err(_) => {
            // SAFETY: killing the process we started.
            unsafe { libc::kill(pid as i32, libc::SIGKILL) };
            panic!("hil did not exit within {timeout:?}");
        }
    }
}

#[test]
fn killed_controller_is_reported_and_everything_is_cleaned_up() {
    let _machine = tests::machine_shared();
    let inst = instance("kill");
    let (child, kids) = start_long_run(&inst);
    let controller = *kids
        .iter()
        .find(|&&k| cmdline(k).contains(" controller "))
        .expect("a controller child");
    // SAFETY: killing a process of this test.
    unsafe { libc::kill(controller as i32, libc::SIGKILL) };
    let out = wait_with_timeout(child, Duration::from_secs(15));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "stderr: {stderr}");
    assert!(
        stderr
            .contains("controller 1 (law gslqr) exited before the run ended (signal 9 (SIGKILL))"),
        "stderr: {stderr}"
    );
    for kid in kids {
        assert!(!alive(kid), "child {kid} ({}) still runs", cmdline(kid));
    }
    assert!(
        leftover_files(&inst).is_empty(),
        "stale shared memory after a crash: {:?}",
        leftover_files(&inst)
    );
}

#[test]
fn ctrl_c_stops_all_processes() {
    let _machine = tests::machine_shared();
    let inst = instance("sigint");
    let (child, kids) = start_long_run(&inst);
    // SAFETY: signalling the process we started.
    unsafe { libc::kill(child.id() as i32, libc::SIGINT) };
    let out = wait_with_timeout(child, Duration::from_secs(15));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "stderr: {stderr}");
    assert!(stderr.contains("interrupted"), "stderr: {stderr}");
    for kid in kids {
        assert!(!alive(kid), "child {kid} still runs after Ctrl-C");
    }
    assert!(
        leftover_files(&inst).is_empty(),
        "{:?}",
        leftover_files(&inst)
    );
}

fn fails_naming(args: &[&str], needles: &[&str]) {
    let stderr = hil_fails(args);
    for needle in needles {
        assert!(
            stderr.contains(needle),
            "{args:?}: {needle:?} not in: {stderr}"
        );
    }
}

#[test]
fn bad_command_line_values_give_errors_naming_the_flag_or_field() {
    let _machine = tests::machine_shared();
    fails_naming(&["run", "--rate-hz=-5"], &["run.rate_hz", "> 0"]);
    fails_naming(&["run", "--rate-hz", "fast"], &["--rate-hz"]);
    fails_naming(&["run", "--duration-s", "NaN"], &["run.duration_s"]);
    fails_naming(&["run", "--mode", "warp"], &["--mode", "warp"]);
    fails_naming(&["run", "--plant", "gantry7"], &["gantry7"]);
    fails_naming(&["run", "--controller", "magic"], &["magic"]);
    fails_naming(&["run", "--instance", "../etc"], &["run.instance"]);
    fails_naming(
        &["run", "--scenario", "/nonexistent/x.toml"],
        &["/nonexistent/x.toml"],
    );
    fails_naming(&["design", "gslqr", "--l1", "0.2", "--l2", "0.5"], &["l2"]);
    fails_naming(&["design", "gslqr", "--q", "1,2,3"], &["6"]);
}

#[test]
fn bad_scenario_files_give_errors_naming_file_and_field() {
    let _machine = tests::machine_shared();
    let dir = std::env::temp_dir().join(format!("hil-bad-scenario-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let default = runtime_default_scenario();
    let cases = [
        ("substeps = 4", "substeps = 0", "plant.substeps"),
        (
            "bus_voltage_v = 300.0",
            "bus_voltage_v = -1.0",
            "plant.bus_voltage_v",
        ),
        ("seed = 1", "seed = 1\nturbo = true", "turbo"),
        ("r = 0.02", "r = -0.02", "r"),
        (
            "q = [500.0, 500.0, 1.0, 1.0, 0.1, 0.1]",
            "q = [500.0, 500.0]",
            "q",
        ),
        ("drives = [0, 1]", "drives = [0, 5]", "controller[0].drives"),
        ("kind = \"step34\"", "kind = \"zigzag\"", "zigzag"),
        ("rate_hz = 10000.0", "rate_hz = \"fast\"", "rate_hz"),
    ];
    for (idx, (from, to, field)) in cases.iter().enumerate() {
        assert!(default.contains(from), "{from}");
        let path = dir.join(format!("case{idx}.toml"));
        std::fs::write(&path, default.replacen(from, to, 1)).unwrap();
        let path_text = path.display().to_string();
        fails_naming(&["run", "--scenario", &path_text], &[&path_text, field]);
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_run_over_a_can_interface_that_does_not_exist_fails_before_it_starts_naming_it() {
    let _machine = tests::machine_shared();
    let dir = std::env::temp_dir().join(format!("hil-can-missing-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("can.toml");
    let text = format!(
        "{}\n[can]\ninterface = \"nocan9\"\n",
        runtime_default_scenario()
    );
    std::fs::write(&path, text).unwrap();
    let path_text = path.display().to_string();
    let stderr = hil_fails(&["run", "--scenario", &path_text]);
    assert!(stderr.contains("can.interface"), "{stderr}");
    assert!(stderr.contains("\"nocan9\""), "{stderr}");
    assert!(
        !stderr.contains("plant-server") && !stderr.contains("can-bridge"),
        "nothing may start: {stderr}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

fn runtime_default_scenario() -> String {
    std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../scenarios/default.toml"
    ))
    .expect("scenarios/default.toml")
}

#[test]
fn two_controller_processes_each_drive_their_own_motors() {
    let _machine = tests::machine_shared();
    // hgantry12: GSLQR synchronizes the two Y drives, a separate PID process holds the load
    // motor; each process commands only the drives it owns.
    let dir = std::env::temp_dir().join(format!("hil-two-ctrl-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("two.toml");
    std::fs::write(
        &path,
        r#"
[run]
mode = "lockstep"
rate_hz = 10000.0
duration_s = 1.5

[plant]
model = "hgantry12"
load_position_m = 0.4

[reference]
kind = "step"
amplitude = [0.01, 0.01, 0.0]
start_s = 0.2

[[controller]]
id = 1
law = "gslqr"
drives = [0, 1]

[[controller]]
id = 2
law = "pid"
drives = [2]
"#,
    )
    .unwrap();
    let inst = instance("two");
    let out = hil_ok(&[
        "run",
        "--json",
        "--scenario",
        path.to_str().unwrap(),
        "--instance",
        &inst,
    ]);
    let r = json(&out);
    assert_eq!(r["laws"], serde_json::json!(["gslqr", "pid"]));
    assert_eq!(r["axes"], serde_json::json!(["x1_m", "x2_m", "y_m"]));
    assert_eq!(r["rejected_commands"], 0);
    assert_eq!(r["deadline_misses"], 0);
    for axis in 0..2 {
        let x = r["final_position_m"][axis].as_f64().unwrap();
        assert!((x - 0.01).abs() < 0.5e-3, "x{axis} ends at {x} m");
    }
    // The load axis is tracked by the PID process and stays put.
    let y_err = r["max_tracking_error_m"][2].as_f64().expect("y is tracked");
    assert!(y_err < 1e-4, "load moved by {y_err} m");
    let _ = std::fs::remove_dir_all(&dir);
    assert!(leftover_files(&inst).is_empty());
}
