//! Recording end to end: `hil run --record` writes an MCAP file through a real `hil record`
//! subscriber process, `hil inspect` reads it back, and `hil replay` re-runs the plant on it.

use std::path::{Path, PathBuf};

use recording::format::{TOPIC_COMMAND, TOPIC_LATENCY, TOPIC_SAMPLE, TOPIC_TELEMETRY};
use tests::{hil, hil_ok, instance, json, leftover_files};

fn recording_path(inst: &str) -> PathBuf {
    std::env::temp_dir().join(format!("{inst}.mcap"))
}

/// `hil run --duration-s 0.5 --record FILE` (lockstep at 10 kHz); returns the file.
fn record_run(tag: &str) -> PathBuf {
    let inst = instance(tag);
    let path = recording_path(&inst);
    let out = hil(&[
        "run",
        "--duration-s",
        "0.5",
        "--record",
        path.to_str().unwrap(),
        "--instance",
        &inst,
    ]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "hil run --record failed: {stderr}");
    assert!(path.exists(), "{} was not written", path.display());
    for topic in [TOPIC_SAMPLE, TOPIC_TELEMETRY, TOPIC_COMMAND] {
        assert!(
            stderr.contains(&format!("{topic}: recorded 5000/5000, lost 0")),
            "recorder did not report {topic} complete: {stderr}"
        );
    }
    assert!(
        leftover_files(&inst).is_empty(),
        "shared memory left behind: {:?}",
        leftover_files(&inst)
    );
    path
}

/// One JSON object per message of `topic`, as `hil inspect --dump` prints them.
fn dump(path: &Path, topic: &str) -> Vec<serde_json::Value> {
    let out = hil_ok(&["inspect", path.to_str().unwrap(), "--dump", topic]);
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(|line| serde_json::from_str(line).expect("one JSON object per line"))
        .collect()
}

/// The message without its wall-clock timestamps: what must be identical between runs.
fn without_timestamps(mut message: serde_json::Value) -> serde_json::Value {
    let object = message.as_object_mut().expect("messages are JSON objects");
    for key in [
        "publish_ns",
        "sample_publish_ns",
        "command_arrival_ns",
        "controller_rx_ns",
        "controller_tx_ns",
        "rx_ns",
        "tx_ns",
        "compute_ns",
    ] {
        object.remove(key);
    }
    message
}

#[test]
fn recorded_run_has_every_sample_and_telemetry_message_and_nothing_lost() {
    let path = record_run("rec-full");
    let out = hil(&["inspect", "--json", path.to_str().unwrap()]);
    assert!(out.status.success());
    let summary = json(&out);
    assert_eq!(summary["samples"], 5000, "{summary}");
    assert_eq!(summary["telemetry"], 5000, "{summary}");
    assert_eq!(summary["commands"], 5000, "{summary}");
    assert_eq!(summary["messages"][TOPIC_SAMPLE], 5000);
    assert_eq!(summary["messages"][TOPIC_LATENCY], 5000);
    assert_eq!(summary["lost"], 0);
    for topic in [TOPIC_SAMPLE, TOPIC_TELEMETRY, TOPIC_COMMAND] {
        assert_eq!(summary["sequence_gaps"][topic], 0, "{topic} has gaps");
    }
    assert_eq!(summary["end_of_run"], true);
    assert_eq!(summary["has_scenario"], true);
    assert_eq!(summary["deadline_misses"], 0);
    assert_eq!(summary["latency_ns"]["round_trip_ns"]["count"], 5000);
    assert!(
        summary["latency_ns"]["round_trip_ns"]["p50"]
            .as_u64()
            .unwrap()
            > 0
    );
    // Log time is simulated time: cycle 0 at 0 s, the end-of-run event after 5000 cycles.
    let duration_s = summary["duration_s"].as_f64().unwrap();
    assert!((duration_s - 0.5).abs() < 1e-9, "duration {duration_s} s");
    let _ = std::fs::remove_file(&path);
}

#[test]
fn two_lockstep_recordings_of_the_same_scenario_are_identical_except_timestamps() {
    let a = record_run("rec-det-a");
    let b = record_run("rec-det-b");
    for topic in [TOPIC_SAMPLE, TOPIC_TELEMETRY, TOPIC_COMMAND] {
        let (msgs_a, msgs_b) = (dump(&a, topic), dump(&b, topic));
        assert_eq!(msgs_a.len(), 5000, "{topic}");
        assert_eq!(msgs_a.len(), msgs_b.len(), "{topic}");
        for (idx, (ma, mb)) in msgs_a.into_iter().zip(msgs_b).enumerate() {
            let (ma, mb) = (without_timestamps(ma), without_timestamps(mb));
            assert_eq!(
                ma, mb,
                "{topic} message {idx} differs between two lockstep runs"
            );
        }
    }
    // The comparison is not vacuous: the deterministic fields are there and move.
    let telemetry = dump(&a, TOPIC_TELEMETRY);
    assert!(telemetry[4999]["seq"] == 4999 && telemetry[4999]["state"].is_array());
    assert_ne!(
        telemetry[10]["applied_uq_v"],
        telemetry[4000]["applied_uq_v"]
    );
    let _ = std::fs::remove_file(&a);
    let _ = std::fs::remove_file(&b);
}

#[test]
fn replay_of_a_lockstep_recording_reproduces_the_recorded_samples_bit_for_bit() {
    let path = record_run("rec-replay");
    let out = hil(&["replay", "--json", path.to_str().unwrap()]);
    let result = json(&out);
    assert!(out.status.success(), "replay failed: {result}");
    assert_eq!(result["identical"], true, "{result}");
    assert_eq!(result["cycles"], 5000);
    let _ = std::fs::remove_file(&path);
}

#[test]
fn recorder_that_cannot_write_its_file_fails_the_run_naming_the_recorder() {
    let inst = instance("rec-fail");
    let path = std::env::temp_dir()
        .join(format!("{inst}-missing-dir"))
        .join("x.mcap");
    let out = hil(&[
        "run",
        "--duration-s",
        "0.1",
        "--record",
        path.to_str().unwrap(),
        "--instance",
        &inst,
    ]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "run succeeded without its recorder");
    assert!(
        stderr.contains("recorder"),
        "error does not name the recorder: {stderr}"
    );
    assert!(
        leftover_files(&inst).is_empty(),
        "shared memory left behind: {:?}",
        leftover_files(&inst)
    );
}

/// Counts the messages of an MCAP file with the Python `mcap` package (an independent
/// reader), every CRC checked, stopping where a cut-off file ends: (messages, error).
const PY_COUNT: &str = r#"
import sys
from mcap.stream_reader import StreamReader
from mcap.records import Message
n = 0
error = ""
try:
    with open(sys.argv[1], "rb") as f:
        for record in StreamReader(f, validate_crcs=True).records:
            if isinstance(record, Message):
                n += 1
except Exception as e:
    error = type(e).__name__
print(n, error)
"#;

fn python_count(path: &Path) -> (u64, String) {
    let (ok, stdout, stderr) = tests::python::run(PY_COUNT, &[path.to_str().unwrap()]);
    assert!(ok, "python mcap reader failed: {stderr}");
    let mut words = stdout.split_whitespace();
    let n = words.next().and_then(|w| w.parse().ok()).expect("a count");
    (n, words.next().unwrap_or("").to_string())
}

#[test]
fn recordings_read_the_same_in_the_python_mcap_reader_whole_and_cut_off() {
    let path = record_run("pymcap");
    let summary = json(&hil_ok(&["inspect", path.to_str().unwrap(), "--json"]));
    let ours = summary["integrity"]["messages"].as_u64().unwrap();
    assert_eq!(summary["integrity"]["complete"], true);
    assert_eq!(python_count(&path), (ours, String::new()));

    // Cut off as by kill -9 or a full disk: both readers recover the same complete chunks.
    let bytes = std::fs::read(&path).unwrap();
    let cut = path.with_extension("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() * 6 / 10]).unwrap();
    let out = hil_ok(&["inspect", cut.to_str().unwrap(), "--json"]);
    let summary = json(&out);
    let recovered = summary["integrity"]["messages"].as_u64().unwrap();
    assert_eq!(summary["integrity"]["complete"], false);
    assert!(summary["integrity"]["cut_off"].is_string());
    assert!(recovered > 0 && recovered < ours, "{recovered} of {ours}");
    let (theirs, error) = python_count(&cut);
    assert_eq!(theirs, recovered, "python stopped with {error}");
    assert!(
        !error.is_empty(),
        "python read a cut-off file without noticing"
    );
    let text =
        String::from_utf8_lossy(&hil_ok(&["inspect", cut.to_str().unwrap()]).stdout).into_owned();
    assert!(
        text.contains("CUT OFF") && text.contains("recovered"),
        "{text}"
    );

    // One flipped byte in the index (summary section) is found by its CRC.
    let mut damaged = bytes.clone();
    let at = bytes.len() - 200;
    damaged[at] ^= 0x40;
    let bad = path.with_extension("bad.mcap");
    std::fs::write(&bad, &damaged).unwrap();
    for command in ["inspect", "replay"] {
        let stderr = tests::hil_fails(&[command, bad.to_str().unwrap()]);
        assert!(
            stderr.contains("damaged") && stderr.contains("CRC"),
            "{command}: {stderr}"
        );
    }
    for p in [path, cut, bad] {
        let _ = std::fs::remove_file(p);
    }
}
