//! The live view end to end: `hil run --live` serves a real run, and an independent Foxglove
//! WebSocket client (Python `websockets`, `foxglove_client.py`) connects during it,
//! subscribes, decodes the messages and checks them against the run's own recording; a
//! viewer that stalls, and a live view that stalls, cost the plant no deliveries.

use std::collections::BTreeMap;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdout, Command, Stdio};
use std::time::{Duration, Instant};

use recording::format::{self, TOPICS};
use serde_json::Value;
use tests::{hil_bin, hil_fails, instance, leftover_files};

/// Messages per second and channel the live view sends by default (`launch::remote`).
const RATE_HZ: f64 = 50.0;

fn free_port() -> u16 {
    let listener = std::net::TcpListener::bind("127.0.0.1:0").expect("a free port");
    listener.local_addr().expect("its address").port()
}

fn client_script() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/foxglove_client.py")
}

/// A started Python client and its stdout, read past its `ready` line.
struct Client {
    child: Child,
    stdout: BufReader<ChildStdout>,
}

/// Starts the Python client on `port` with `extra` arguments and waits until it is ready
/// to connect (it retries until the server is up), so that the run it watches may start:
/// on a loaded machine Python's start-up alone has outlasted a 3 s run.
fn start_client(port: u16, extra: &[&str]) -> Client {
    let mut child = Command::new(tests::python::python())
        .arg(client_script())
        .arg(format!("ws://127.0.0.1:{port}"))
        .args(extra)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start the Python Foxglove client");
    let mut stdout = BufReader::new(child.stdout.take().expect("a piped stdout"));
    let mut line = String::new();
    let n = stdout
        .read_line(&mut line)
        .expect("read the client's stdout");
    if n == 0
        || serde_json::from_str::<Value>(&line).ok() != Some(serde_json::json!({"ready": true}))
    {
        let out = child.wait_with_output().expect("wait for the client");
        panic!(
            "the client did not start: printed {line:?}, {}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
    Client { child, stdout }
}

/// What a client printed: the advertised channels and the messages, in order.
#[derive(Debug, Default)]
struct Seen {
    channels: Vec<Value>,
    messages: Vec<(String, u64, Value)>,
    closed: String,
}

fn finish_client(client: Client) -> Seen {
    let Client { child, stdout } = client;
    let lines: Vec<String> = stdout.lines().map_while(Result::ok).collect();
    let out = child.wait_with_output().expect("wait for the client");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "the client failed: {stderr}");
    let mut seen = Seen::default();
    for line in &lines {
        let value: Value = serde_json::from_str(line).expect("the client prints JSON lines");
        if let Some(channels) = value.get("advertise") {
            seen.channels = channels.as_array().expect("a list").clone();
        } else if let Some(reason) = value.get("closed") {
            seen.closed = reason.as_str().unwrap_or_default().to_string();
        } else {
            seen.messages.push((
                value["topic"].as_str().expect("a topic").to_string(),
                value["log_time"].as_u64().expect("a log time"),
                value["message"].clone(),
            ));
        }
    }
    seen
}

fn run_args<'a>(inst: &'a str, live: &'a str, extra: &[&'a str]) -> Vec<&'a str> {
    let mut args = vec!["run", "--instance", inst, "--live", live];
    args.extend_from_slice(extra);
    args
}

fn to_value<T: serde::Serialize>(record: &T) -> Value {
    serde_json::to_value(record).expect("records serialize")
}

#[test]
fn a_viewer_that_connects_during_the_run_sees_the_recordings_channels_and_its_messages() {
    let inst = instance("live");
    let dir = tempfile::tempdir().expect("a temporary directory");
    let mcap = dir.path().join("run.mcap");
    let port = free_port();
    let live = format!("127.0.0.1:{port}");
    let mcap_arg = mcap.display().to_string();
    let args = run_args(
        &inst,
        &live,
        &[
            "--mode",
            "realtime",
            "--rate-hz",
            "1000",
            "--duration-s",
            "3",
            "--record",
            &mcap_arg,
        ],
    );
    // Two viewers during the run: one that reads everything, one that reads nothing for
    // two seconds (its WebSocket queue fills; the plant must not notice).
    let viewer = start_client(port, &["--timeout", "60"]);
    let stalled = start_client(port, &["--timeout", "60", "--stall", "2"]);
    let run = Command::new(hil_bin())
        .args(&args)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start hil run");
    let out = run.wait_with_output().expect("wait for hil run");
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "hil run failed: {stderr}");
    assert!(
        stdout.contains("undelivered messages 0"),
        "the live view and its viewers must cost no deliveries: {stdout}"
    );
    assert!(
        stderr.contains(&format!("live on ws://127.0.0.1:{port}")),
        "the live view says where it serves: {stderr}"
    );
    let seen = finish_client(viewer);
    let stalled = finish_client(stalled);
    assert!(leftover_files(&inst).is_empty());

    // The channels are the recording's: topics, schema names and JSON schemas.
    let recorded_channels = format::channels();
    let topics: Vec<&str> = seen
        .channels
        .iter()
        .map(|c| c["topic"].as_str().expect("a topic"))
        .collect();
    assert_eq!(topics.len(), TOPICS.len(), "{topics:?}");
    for channel in &recorded_channels {
        let live = seen
            .channels
            .iter()
            .find(|c| c["topic"] == channel.topic)
            .unwrap_or_else(|| panic!("{} is not advertised: {topics:?}", channel.topic));
        assert_eq!(live["encoding"], "json");
        assert_eq!(live["schemaEncoding"], "jsonschema");
        assert_eq!(live["schemaName"], channel.schema_name);
        let schema: Value =
            serde_json::from_str(live["schema"].as_str().expect("a schema")).expect("JSON");
        let recorded: Value = serde_json::from_slice(&channel.schema).expect("JSON");
        assert_eq!(schema, recorded, "the schema of {}", channel.topic);
    }

    // Every message is the recording's record of the same cycle, at the same log time.
    let rec = recording::reader::load(&mcap).expect("the run's recording");
    let samples: BTreeMap<u64, Value> = rec.samples.iter().map(|s| (s.seq, to_value(s))).collect();
    let sample_time: BTreeMap<u64, u64> =
        rec.samples.iter().map(|s| (s.seq, s.sim_time_ns)).collect();
    let telemetry: BTreeMap<u64, Value> =
        rec.telemetry.iter().map(|t| (t.seq, to_value(t))).collect();
    let latency: BTreeMap<u64, Value> = rec.latency.iter().map(|l| (l.seq, to_value(l))).collect();
    let commands: BTreeMap<(u32, u64), Value> = rec
        .commands
        .iter()
        .map(|c| ((c.controller_id, c.sample_seq), to_value(c)))
        .collect();
    let mut counts: BTreeMap<&str, usize> = BTreeMap::new();
    let mut last_seq: BTreeMap<String, u64> = BTreeMap::new();
    for (topic, log_time, message) in &seen.messages {
        *counts
            .entry(TOPICS.iter().find(|t| *t == topic).expect("a known topic"))
            .or_default() += 1;
        let (recorded, seq) = match topic.as_str() {
            format::TOPIC_SAMPLE => {
                let seq = message["seq"].as_u64().expect("seq");
                assert_eq!(*log_time, sample_time[&seq], "log time is simulated time");
                (samples.get(&seq), seq)
            }
            format::TOPIC_TELEMETRY => {
                let seq = message["seq"].as_u64().expect("seq");
                (telemetry.get(&seq), seq)
            }
            format::TOPIC_LATENCY => {
                let seq = message["seq"].as_u64().expect("seq");
                (latency.get(&seq), seq)
            }
            format::TOPIC_COMMAND => {
                let id = message["controller_id"].as_u64().expect("id") as u32;
                let seq = message["sample_seq"].as_u64().expect("sample_seq");
                assert_eq!(
                    *log_time, sample_time[&seq],
                    "a command at its sample's time"
                );
                (commands.get(&(id, seq)), seq * 16 + u64::from(id))
            }
            _ => {
                let recorded = rec
                    .events
                    .iter()
                    .find(|e| e.kind == message["kind"] && e.seq == message["seq"]);
                (
                    None,
                    recorded
                        .map(|e| {
                            assert_eq!(&to_value(e), message);
                            e.seq
                        })
                        .unwrap_or_else(|| panic!("event {message} is not in the recording")),
                )
            }
        };
        if let Some(recorded) = recorded {
            assert_eq!(
                message, recorded,
                "{topic} message differs from the recording"
            );
        } else if topic != format::TOPIC_EVENTS {
            panic!("{topic} message {message} is not in the recording");
        }
        if topic != format::TOPIC_EVENTS {
            // The latest of each display period: always a newer cycle.
            if let Some(previous) = last_seq.insert(topic.clone(), seq) {
                assert!(seq > previous, "{topic}: {seq} after {previous}");
            }
        }
    }
    assert_eq!(seen.closed, "end_of_run", "{seen:?}");
    assert!(
        rec.events
            .iter()
            .any(|e| e.kind == format::event_kind::END_OF_RUN),
        "the recording ends the run"
    );

    // Decimated to the display rate: 3 s of 1000 cycles per second at 50 per second are
    // about 150 messages per channel, far fewer than the 3000 cycles.
    let n_cycles = rec.telemetry.len();
    let bound = (RATE_HZ * 3.0 * 1.5) as usize + 10;
    for topic in [
        format::TOPIC_SAMPLE,
        format::TOPIC_COMMAND,
        format::TOPIC_TELEMETRY,
        format::TOPIC_LATENCY,
    ] {
        let n = counts.get(topic).copied().unwrap_or(0);
        assert!(
            (30..=bound).contains(&n),
            "{topic}: {n} messages for {n_cycles} cycles, expected 30..={bound} at {RATE_HZ} Hz"
        );
    }
    // The stalled viewer was served too, and left on its own.
    assert!(!stalled.channels.is_empty(), "{stalled:?}");
}

/// Pid of the `hil-live` process watching `inst`.
fn live_view_pid(inst: &str) -> Option<i32> {
    for entry in std::fs::read_dir("/proc").ok()? {
        let Ok(entry) = entry else { continue };
        let Ok(pid) = entry.file_name().to_string_lossy().parse::<i32>() else {
            continue;
        };
        let Ok(cmdline) = std::fs::read(entry.path().join("cmdline")) else {
            continue;
        };
        let args: Vec<String> = cmdline
            .split(|b| *b == 0)
            .map(|a| String::from_utf8_lossy(a).into_owned())
            .collect();
        if args.first().is_some_and(|a| a.ends_with("/hil-live")) && args.iter().any(|a| a == inst)
        {
            return Some(pid);
        }
    }
    None
}

#[test]
fn a_stopped_live_view_misses_display_updates_and_costs_the_plant_no_deliveries() {
    let inst = instance("live-stop");
    let port = free_port();
    let live = format!("127.0.0.1:{port}");
    // 8 s at 2 kHz in realtime: the 5 s the view is stopped are 10000 cycles, more than
    // its buffers hold (`runtime::ipc::MAX_SUBSCRIBER_BUFFER`, 8192).
    let args = run_args(
        &inst,
        &live,
        &[
            "--mode",
            "realtime",
            "--rate-hz",
            "2000",
            "--duration-s",
            "8",
        ],
    );
    let mut run = Command::new(hil_bin())
        .args(&args)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start hil run");
    let stderr = run.stderr.take().expect("stderr");
    let (lines_tx, lines_rx) = std::sync::mpsc::channel::<String>();
    let reader = std::thread::spawn(move || {
        for line in BufReader::new(stderr).lines().map_while(Result::ok) {
            let _ = lines_tx.send(line);
        }
    });
    let mut text = String::new();
    let give_up = Instant::now() + Duration::from_secs(60);
    while !text.contains("hil-live: joined instance") {
        match lines_rx.recv_timeout(Duration::from_secs(1)) {
            Ok(line) => text += &(line + "\n"),
            Err(_) => assert!(Instant::now() < give_up, "no live view: {text}"),
        }
    }
    let pid = live_view_pid(&inst).expect("the hil-live process");
    // SAFETY: signals to a process of this test's own run.
    unsafe { libc::kill(pid, libc::SIGSTOP) };
    std::thread::sleep(Duration::from_secs(5));
    unsafe { libc::kill(pid, libc::SIGCONT) };
    let out = run.wait_with_output().expect("wait for hil run");
    reader.join().expect("the stderr reader");
    text.extend(lines_rx.try_iter().map(|l| l + "\n"));
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "hil run failed: {text}");
    assert!(stdout.contains("samples "), "no report: {stdout}");
    assert!(
        stdout.contains("undelivered messages 0"),
        "a stopped live view must cost no deliveries: {stdout}"
    );
    // It did fall behind: it says how many cycles it did not see.
    let missed: u64 = text
        .lines()
        .find_map(|l| {
            l.split(" cycles not seen")
                .next()
                .filter(|_| l.contains("not seen"))
        })
        .and_then(|head| head.rsplit(' ').next()?.parse().ok())
        .unwrap_or_else(|| panic!("no count of missed cycles: {text}"));
    assert!(
        missed > 0,
        "the view was stopped for 5 s and missed nothing: {text}"
    );
    assert!(leftover_files(&inst).is_empty());
}

#[test]
fn a_live_address_that_is_not_host_and_port_is_a_clear_error() {
    let inst = instance("live-bad");
    let stderr = hil_fails(&["run", "--instance", &inst, "--live", "nonsense"]);
    assert!(
        stderr.contains("--live") && stderr.contains("HOST:PORT"),
        "{stderr}"
    );
    assert!(leftover_files(&inst).is_empty());
}
