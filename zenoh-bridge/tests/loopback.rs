//! The loop across hosts on loopback: `hil run --remote 1` on the "plant host" and
//! `hil-zenoh controller` on the "controller host", two Zenoh peers on 127.0.0.1 with
//! multicast scouting off (nothing else on the network). Lockstep is bit-identical to the
//! local run; realtime completes and reports the round trip; a controller side that
//! disappears or stalls is detected by the plant and handled by its miss policy.

use std::path::Path;
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

use recording::reader::Recording;
use tests::{hil_bin, instance, json, leftover_files};

const BRIDGE: &str = env!("CARGO_BIN_EXE_hil-zenoh");

fn free_port() -> u16 {
    let listener = std::net::TcpListener::bind("127.0.0.1:0").expect("a free port");
    listener.local_addr().expect("its address").port()
}

/// `hil run` with controller 1 remote, listening on `port`.
fn start_remote_run(inst: &str, port: u16, extra: &[&str]) -> Child {
    Command::new(hil_bin())
        .args(["run", "--instance", inst, "--remote", "1", "--json"])
        .arg(format!("--zenoh-listen=tcp/127.0.0.1:{port}"))
        .args(extra)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start hil run")
}

/// The controller side, connecting to `port`.
fn start_controller_side(inst: &str, port: u16) -> Child {
    Command::new(BRIDGE)
        .args(["controller", "--instance", inst])
        .arg(format!("--connect=tcp/127.0.0.1:{port}"))
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start hil-zenoh controller")
}

fn text(out: &Output) -> String {
    format!(
        "status {:?}\nstdout:\n{}\nstderr:\n{}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    )
}

/// Runs the default scenario with `extra`, controller 1 through Zenoh; returns the outputs
/// of `hil run` and of the controller side.
fn remote_run(inst: &str, extra: &[&str]) -> (Output, Output) {
    let port = free_port();
    let run = start_remote_run(inst, port, extra);
    let side = start_controller_side(inst, port);
    let run = run.wait_with_output().expect("wait for hil run");
    let side = side
        .wait_with_output()
        .expect("wait for the controller side");
    (run, side)
}

fn bits(values: &[f64]) -> Vec<u64> {
    values.iter().map(|v| v.to_bits()).collect()
}

/// Everything of a recording that the physics and the laws determine, as bits (no
/// timestamps of the wall clock).
fn physics(rec: &Recording) -> Vec<(u64, Vec<u64>)> {
    let mut out = Vec::new();
    for t in &rec.telemetry {
        out.push((t.seq, bits(&t.state)));
        out.push((t.seq, bits(&t.position_m)));
        out.push((t.seq, bits(&t.applied_ud_v)));
        out.push((t.seq, bits(&t.applied_uq_v)));
        out.push((t.seq, vec![u64::from(t.flags), t.sim_time_ns]));
    }
    for s in &rec.samples {
        out.push((s.seq, s.encoder_counts.iter().map(|c| *c as u64).collect()));
        out.push((s.seq, bits(&s.current_q_a)));
        out.push((s.seq, vec![u64::from(s.status)]));
    }
    for c in &rec.commands {
        out.push((c.sample_seq, bits(&c.uq_v)));
        out.push((c.sample_seq, bits(&c.ud_v)));
        out.push((c.sample_seq, bits(&c.reference_m)));
        out.push((
            c.sample_seq,
            vec![u64::from(c.controller_id), u64::from(c.drive_mask)],
        ));
    }
    out
}

#[test]
fn lockstep_over_zenoh_on_loopback_is_bit_identical_to_the_local_run() {
    let dir = tempfile::tempdir().expect("a temporary directory");
    let (local_mcap, remote_mcap) = (
        dir.path().join("local.mcap"),
        dir.path().join("remote.mcap"),
    );
    let args = |mcap: &Path| {
        vec![
            "--mode".to_string(),
            "lockstep".to_string(),
            "--duration-s".to_string(),
            "0.3".to_string(),
            "--record".to_string(),
            mcap.display().to_string(),
        ]
    };
    let local_inst = instance("zl-local");
    let local = Command::new(hil_bin())
        .args(["run", "--instance", &local_inst, "--json"])
        .args(args(&local_mcap))
        .output()
        .expect("run hil");
    assert!(local.status.success(), "{}", text(&local));

    let inst = instance("zl-remote");
    let remote_args = args(&remote_mcap);
    let remote_args: Vec<&str> = remote_args.iter().map(String::as_str).collect();
    let (run, side) = remote_run(&inst, &remote_args);
    assert!(run.status.success(), "{}", text(&run));
    assert!(side.status.success(), "controller side: {}", text(&side));
    let (local_report, remote_report) = (json(&local), json(&run));
    assert_eq!(remote_report["cycles"], local_report["cycles"]);
    assert_eq!(
        remote_report["final_position_m"],
        local_report["final_position_m"]
    );
    assert_eq!(remote_report["deadline_misses"], 0);
    assert_eq!(remote_report["undelivered_messages"], 0);

    let local_rec = recording::reader::load(&local_mcap).expect("the local recording");
    let remote_rec = recording::reader::load(&remote_mcap).expect("the remote recording");
    assert_eq!(remote_rec.telemetry.len(), local_rec.telemetry.len());
    assert_eq!(remote_rec.commands.len(), local_rec.commands.len());
    assert!(
        local_rec.telemetry.len() >= 3000,
        "{}",
        local_rec.telemetry.len()
    );
    let (a, b) = (physics(&local_rec), physics(&remote_rec));
    assert_eq!(a.len(), b.len());
    if let Some((l, r)) = a.iter().zip(&b).find(|(l, r)| l != r) {
        panic!(
            "the remote run differs from the local one at cycle {}: {l:?} vs {r:?}",
            l.0
        );
    }
    assert!(leftover_files(&inst).is_empty());
    assert!(leftover_files(&format!("{inst}-zenoh")).is_empty());
}

/// A `hil run --json` report field.
fn counter(report: &serde_json::Value, key: &str) -> u64 {
    report[key]
        .as_u64()
        .unwrap_or_else(|| panic!("no {key} in {report}"))
}

#[test]
fn realtime_over_zenoh_on_loopback_completes_and_reports_the_round_trip() {
    let inst = instance("zr");
    let (run, side) = remote_run(
        &inst,
        &[
            "--mode",
            "realtime",
            "--rate-hz",
            "1000",
            "--duration-s",
            "2",
        ],
    );
    assert!(run.status.success(), "{}", text(&run));
    assert!(side.status.success(), "controller side: {}", text(&side));
    let report = json(&run);
    assert_eq!(counter(&report, "cycles"), 2000);
    assert_eq!(counter(&report, "undelivered_messages"), 0);
    // The round trip through both bridges is measured for the cycles answered in time; the
    // clock starts at the answer to cycle 0 (`run.start = "first-answer"`), which counts in
    // neither figure.
    let answered = counter(&report["round_trip_ns"], "count");
    assert_eq!(
        answered + counter(&report, "deadline_misses"),
        1999,
        "{report}"
    );
    assert!(answered > 0, "{report}");
    assert!(leftover_files(&inst).is_empty());
}

/// Waits until the controller side says its controllers are connected.
fn wait_connected(side: &mut Child) -> std::sync::mpsc::Receiver<String> {
    use std::io::{BufRead, BufReader};
    let stderr = side.stderr.take().expect("stderr");
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(stderr).lines().map_while(Result::ok) {
            let _ = tx.send(line);
        }
    });
    let give_up = Instant::now() + Duration::from_secs(60);
    let mut seen = String::new();
    loop {
        match rx.recv_timeout(Duration::from_secs(1)) {
            Ok(line) if line.contains("connected on") => return rx,
            Ok(line) => seen += &(line + "\n"),
            Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {
                assert!(Instant::now() < give_up, "never connected: {seen}")
            }
            Err(e) => panic!("the controller side ended: {e}: {seen}"),
        }
    }
}

/// A realtime run at 1 kHz for `duration_s` with controller 1 remote, once its controller
/// side is connected and has run for 0.5 s: (`hil run`, the controller side).
fn realtime_remote_run(inst: &str, duration_s: &str) -> (Child, Child) {
    let port = free_port();
    let run = start_remote_run(
        inst,
        port,
        &[
            "--mode",
            "realtime",
            "--rate-hz",
            "1000",
            "--duration-s",
            duration_s,
        ],
    );
    let mut side = start_controller_side(inst, port);
    let _lines = wait_connected(&mut side);
    std::thread::sleep(Duration::from_millis(500));
    (run, side)
}

#[test]
fn a_remote_controller_that_disappears_ends_the_run_with_a_fault_naming_it() {
    let inst = instance("zk");
    let (run, mut side) = realtime_remote_run(&inst, "30");
    let killed_at = Instant::now();
    side.kill().expect("kill the controller side");
    side.wait().expect("reap it");
    let out = run.wait_with_output().expect("wait for hil run");
    let detected_in = killed_at.elapsed();
    let all = text(&out);
    assert!(!out.status.success(), "{all}");
    assert!(
        all.contains("remote controller 1 disappeared"),
        "the error names the remote controller: {all}"
    );
    assert!(
        detected_in < Duration::from_secs(10),
        "a 30 s run ended {detected_in:?} after the kill: {all}"
    );
    // Until the run ended, the plant missed the deadlines and held the last voltages.
    let report = json(&out);
    assert!(counter(&report, "deadline_misses") > 0, "{report}");
    assert!(counter(&report, "cycles") < 30_000, "{report}");
    assert!(leftover_files(&inst).is_empty());
}

#[test]
fn a_stalled_link_is_a_run_of_deadline_misses_under_the_miss_policy() {
    let inst = instance("zs");
    let (run, mut side) = realtime_remote_run(&inst, "6");
    let pid = side.id() as i32;
    // SAFETY: signals to our own child.
    unsafe { libc::kill(pid, libc::SIGSTOP) };
    std::thread::sleep(Duration::from_millis(1500));
    unsafe { libc::kill(pid, libc::SIGCONT) };
    let out = run.wait_with_output().expect("wait for hil run");
    let _ = side.kill();
    let _ = side.wait();
    // 1.5 s without a command at 1 kHz: every cycle misses its deadline and holds the last
    // voltages (run.miss_policy = "hold-last") until the 1000th consecutive miss stops the
    // plant with a fault (run.fault_after_misses), the same as for a local controller.
    assert_eq!(out.status.code(), Some(3), "{}", text(&out));
    let report = json(&out);
    let fault = report["fault"].as_str().unwrap_or_default();
    assert!(
        fault.contains("1000 consecutive deadline misses"),
        "{report}"
    );
    assert!(counter(&report, "deadline_misses") >= 1000, "{report}");
    assert!(counter(&report, "cycles") < 6000, "{report}");
    assert!(counter(&report["round_trip_ns"], "count") > 0, "{report}");
    assert!(leftover_files(&inst).is_empty());
}
