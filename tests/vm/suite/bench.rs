//! `hil bench can` on real vcan: the benchmark's JSON is complete and consistent.
//!
//! The benchmark prints figures and asserts nothing on timing; this case checks what a
//! user reads: both the shared-memory and the vcan rows are there, every cycle was
//! recorded and none lost, the percentiles are ordered and no value is NaN.

use std::io::Read;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use tests::vm::suite::CaseResult;

use crate::closed_loop::hil_path;

const N_CYCLES: u64 = 300;

/// Rows every run must have, with whether they are measured (not computed).
const ROWS: [(&str, bool); 5] = [
    ("shm", true),
    ("vcan-sync-tpdo", true),
    ("vcan-full-cycle", true),
    ("wire-sync-tpdo", false),
    ("wire-full-cycle", false),
];

/// `hil bench can --json --cycles 300` with two nodes on vcan0: rows `shm`,
/// `vcan-sync-tpdo`, `vcan-full-cycle` and the computed wire rows, each with 300 of 300
/// samples, 0 lost, min <= p50 <= p90 <= p99 <= p99.9 <= max and finite numbers.
pub fn bench_can_reports_vcan_next_to_shm_round_trips() -> CaseResult {
    let hil = hil_path()?;
    let cycles = N_CYCLES.to_string();
    let mut child = Command::new(&hil)
        .args([
            "bench", "can", "--json", "--iface", "vcan0", "--cycles", &cycles,
        ])
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .map_err(|e| format!("start {}: {e}", hil.display()))?;
    let mut stdout = child.stdout.take().ok_or("stdout is piped")?;
    let reader = std::thread::spawn(move || {
        let mut text = String::new();
        let _ = stdout.read_to_string(&mut text);
        text
    });
    let end = Instant::now() + Duration::from_secs(300);
    let status = loop {
        if let Some(status) = child.try_wait()? {
            break status;
        }
        if Instant::now() > end {
            let _ = child.kill();
            let _ = child.wait();
            return Err("hil bench can did not finish within 300 s".into());
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    let out = reader.join().map_err(|_| "stdout reader panicked")?;
    let mut err = String::new();
    if let Some(mut stderr) = child.stderr.take() {
        let _ = stderr.read_to_string(&mut err);
    }
    if !status.success() {
        return Err(format!("hil bench can failed ({status})\n{err}\n{out}").into());
    }
    let table: serde_json::Value =
        serde_json::from_str(&out).map_err(|e| format!("bench JSON: {e}\n{out}"))?;
    let rows = table["rows"]
        .as_array()
        .ok_or_else(|| format!("no rows in\n{out}"))?;
    for (key, measured) in ROWS {
        let row = rows
            .iter()
            .find(|r| r["transport"] == key)
            .ok_or_else(|| format!("row {key} missing\n{out}"))?;
        check_row(key, measured, row).map_err(|e| format!("{e}\n{out}"))?;
    }
    let p50_us = |key: &str| {
        rows.iter()
            .find(|r| r["transport"] == key)
            .and_then(|r| r["p50_ns"].as_f64())
            .unwrap_or(f64::NAN)
            / 1000.0
    };
    println!(
        "bench can: p50 shm {:.1} us, vcan SYNC -> last TPDO {:.1} us, full cycle {:.1} us, \
         wire {:.1} us (computed); vcan / shm {:.1}",
        p50_us("shm"),
        p50_us("vcan-sync-tpdo"),
        p50_us("vcan-full-cycle"),
        p50_us("wire-sync-tpdo"),
        p50_us("vcan-sync-tpdo") / p50_us("shm"),
    );
    Ok(())
}

fn check_row(key: &str, measured: bool, row: &serde_json::Value) -> Result<(), String> {
    let number = |field: &str| {
        row[field]
            .as_f64()
            .filter(|v| v.is_finite())
            .ok_or_else(|| format!("row {key}: {field} is {} (not a finite number)", row[field]))
    };
    if row["measured"].as_bool() != Some(measured) {
        return Err(format!("row {key}: measured is {}", row["measured"]));
    }
    let samples = number("samples")?;
    let lost = number("lost")?;
    if samples != N_CYCLES as f64 || number("cycles")? != N_CYCLES as f64 || lost != 0.0 {
        return Err(format!(
            "row {key}: samples {samples}/{} lost {lost}, expected {N_CYCLES}/{N_CYCLES} lost 0",
            row["cycles"]
        ));
    }
    let fields = ["min_ns", "p50_ns", "p90_ns", "p99_ns", "p999_ns", "max_ns"];
    let mut values = Vec::new();
    for field in fields {
        values.push(number(field)?);
    }
    if values[0] <= 0.0 || values.windows(2).any(|w| w[0] > w[1]) {
        return Err(format!(
            "row {key}: percentiles out of order: {fields:?} = {values:?}"
        ));
    }
    number("mean_ns")?;
    number("p50_over_shm")?;
    if measured {
        number("cpu_s")?;
    } else if !row["cpu_s"].is_null() {
        return Err(format!("computed row {key} has CPU time {}", row["cpu_s"]));
    }
    Ok(())
}
