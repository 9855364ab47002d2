//! `hil sweep` end to end: the built `hil` binary runs a tiny seeded sweep as real process
//! pairs and prints its JSON summary.
//!
//! The sweep starts its runs through `launch::run_scenario`, which re-executes the running
//! binary as the plant-server and controller, so it cannot run inside this test process:
//! the test builds and spawns `target/<profile>/hil` as `tests/src/lib.rs` does.

use std::path::{Path, PathBuf};
use std::process::Command;

/// `target/<profile>/hil`, built (or brought up to date) for this test's profile.
fn hil_bin() -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    let profile_dir = exe
        .parent()
        .and_then(Path::parent)
        .expect("test executable lives in target/<profile>/deps");
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".to_string());
    let mut build = Command::new(cargo);
    build.args(["build", "--quiet", "-p", "hil", "--bin", "hil"]);
    if profile_dir.file_name().and_then(|n| n.to_str()) == Some("release") {
        build.arg("--release");
    }
    assert!(
        build.status().expect("run cargo build").success(),
        "cargo build -p hil failed"
    );
    profile_dir.join("hil")
}

#[test]
fn a_seeded_random_sweep_runs_every_law_on_every_plant_and_reports_json() {
    let out = Command::new(hil_bin())
        .args([
            "sweep",
            "--random",
            "2",
            "--seed",
            "7",
            "--laws",
            "gslqr,gslqr-ff",
            "--mass",
            "0.9:1.1",
            "--friction-n",
            "0:3",
            "--duration-s",
            "0.3",
            "--json",
        ])
        .output()
        .expect("start hil sweep");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "hil sweep failed: {stderr}");
    let summary: serde_json::Value =
        serde_json::from_slice(&out.stdout).expect("hil sweep --json prints JSON");
    let runs = summary["runs"].as_array().expect("runs");
    assert_eq!(runs.len(), 4, "2 plants x 2 laws");
    for run in runs {
        let mass = run["perturbation"]["mass"].as_f64().unwrap();
        let friction = run["perturbation"]["friction_n"].as_f64().unwrap();
        assert!(
            (0.9..=1.1).contains(&mass) && (0.0..=3.0).contains(&friction),
            "{run}"
        );
        assert!(run["fault"].is_null(), "{run}");
        assert!(run["max_sync_error_mm"].as_f64().unwrap() > 0.0, "{run}");
    }
    let laws = summary["laws"].as_array().expect("laws");
    assert_eq!(laws.len(), 2);
    for law in laws {
        assert_eq!(law["n_runs"], 2, "{law}");
        let sync = law["sync_error_mm"].as_array().unwrap();
        let (p50, worst) = (sync[0].as_f64().unwrap(), sync[2].as_f64().unwrap());
        assert!(p50 <= worst, "{law}");
    }
    assert!(summary["runs_per_s"].as_f64().unwrap() > 0.0);
    // The same seed draws the same plants.
    let again = Command::new(hil_bin())
        .args([
            "sweep",
            "--random",
            "2",
            "--seed",
            "7",
            "--laws",
            "gslqr",
            "--mass",
            "0.9:1.1",
            "--friction-n",
            "0:3",
            "--duration-s",
            "0.3",
            "--json",
        ])
        .output()
        .expect("start hil sweep");
    let again: serde_json::Value = serde_json::from_slice(&again.stdout).unwrap();
    assert_eq!(again["runs"][0]["perturbation"], runs[0]["perturbation"]);
}
