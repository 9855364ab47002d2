//! Figures end to end: `hil run --plot DIR` (recording into the run's working directory) and
//! `hil plot FILE -o DIR` on a `hil run --record` file write every PNG; each is decoded and
//! checked for size, content and trace colours. Bad input gives an error naming the file or
//! flag, a non-zero exit code and no panic.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use recording::format::TOPIC_EVENTS;
use tests::{hil, hil_fails, hil_ok, instance, leftover_files};

/// Every figure of a gantry6 run (two synchronized drives), with the colour of its first
/// trace (`plot::TRACE_COLORS`: axis 1 / drive 1 blue, the sync error red).
const FIGURES: [(&str, [u8; 3]); 6] = [
    ("positions.png", [31, 119, 180]),
    ("sync_error.png", [214, 39, 40]),
    ("voltages.png", [31, 119, 180]),
    ("currents.png", [31, 119, 180]),
    ("latency_hist.png", [31, 119, 180]),
    ("tick_lateness.png", [31, 119, 180]),
];

fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(name);
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

/// Decodes an RGB PNG: (width, height, pixels).
fn decode(path: &Path) -> (u32, u32, Vec<[u8; 3]>) {
    let file = std::fs::File::open(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let decoder = png::Decoder::new(std::io::BufReader::new(file));
    let mut reader = decoder.read_info().expect("a PNG header");
    let mut buf = vec![0; reader.output_buffer_size()];
    let info = reader.next_frame(&mut buf).expect("PNG image data");
    assert_eq!(
        info.color_type,
        png::ColorType::Rgb,
        "{} is not RGB",
        path.display()
    );
    let pixels = buf[..info.buffer_size()]
        .chunks_exact(3)
        .map(|p| [p[0], p[1], p[2]])
        .collect();
    (info.width, info.height, pixels)
}

/// Checks every figure in `dir`: 1200 x 800, mostly white but with axes, text and traces in
/// several colours, and at least a trace's worth of pixels in the first trace's colour.
fn check_figures(dir: &Path) -> BTreeMap<String, Vec<u8>> {
    let mut bytes = BTreeMap::new();
    for (name, trace_rgb) in FIGURES {
        let path = dir.join(name);
        let (width, height, pixels) = decode(&path);
        assert_eq!((width, height), (1200, 800), "{name}");
        let white = pixels.iter().filter(|p| **p == [255, 255, 255]).count();
        let n = pixels.len();
        assert!(
            white < n * 98 / 100,
            "{name} is blank: {white} of {n} white"
        );
        assert!(
            white > n / 4,
            "{name} is not a plot on white: {white} of {n} white"
        );
        let distinct: BTreeSet<[u8; 3]> = pixels.iter().copied().collect();
        assert!(distinct.len() >= 6, "{name} has {} colours", distinct.len());
        // More than a legend swatch: the trace itself spans the plot.
        let trace = pixels.iter().filter(|p| **p == trace_rgb).count();
        assert!(
            trace > 1000,
            "{name}: {trace} pixels of trace colour {trace_rgb:?}"
        );
        bytes.insert(name.to_string(), std::fs::read(&path).unwrap());
    }
    bytes
}

fn written_lines(output: &str) -> Vec<&str> {
    output
        .lines()
        .filter(|l| l.contains("plot: wrote "))
        .collect()
}

#[test]
fn run_with_plot_and_plot_of_its_recording_write_the_same_legible_figures() {
    // `hil run --plot DIR` without --record: the recording goes to the working directory.
    let inst = instance("plot-run");
    let run_dir = temp_dir(&format!("{inst}-run"));
    let out = hil(&[
        "run",
        "--duration-s",
        "0.3",
        "--mode",
        "lockstep",
        "--plot",
        run_dir.to_str().unwrap(),
        "--instance",
        &inst,
    ]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "hil run --plot failed: {stderr}");
    assert_eq!(written_lines(&stderr).len(), FIGURES.len(), "{stderr}");
    for (name, _) in FIGURES {
        let line = format!("plot: wrote {}", run_dir.join(name).display());
        assert!(stderr.contains(&line), "no `{line}` in {stderr}");
    }
    assert!(leftover_files(&inst).is_empty());
    let from_run = check_figures(&run_dir);

    // The same scenario recorded to a file, then `hil plot`: lockstep runs are identical
    // except wall-clock timestamps, so every figure but the two latency ones is identical.
    let inst = instance("plot-file");
    let file = std::env::temp_dir().join(format!("{inst}.mcap"));
    hil_ok(&[
        "run",
        "--duration-s",
        "0.3",
        "--mode",
        "lockstep",
        "--record",
        file.to_str().unwrap(),
        "--instance",
        &inst,
    ]);
    let plot_dir = temp_dir(&format!("{inst}-plot"));
    let out = hil(&[
        "plot",
        file.to_str().unwrap(),
        "-o",
        plot_dir.to_str().unwrap(),
    ]);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "hil plot failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(written_lines(&stdout).len(), FIGURES.len(), "{stdout}");
    let from_file = check_figures(&plot_dir);
    for name in [
        "positions.png",
        "sync_error.png",
        "voltages.png",
        "currents.png",
    ] {
        assert!(
            from_run[name] == from_file[name],
            "{name} differs between two lockstep runs of the same scenario"
        );
    }
    let _ = std::fs::remove_file(&file);
    let _ = std::fs::remove_dir_all(&run_dir);
    let _ = std::fs::remove_dir_all(&plot_dir);
}

/// Runs `hil args`, expects a non-zero exit without a panic, returns stderr.
#[test]
fn plot_of_bad_input_is_an_error_naming_the_file_or_flag() {
    let base = temp_dir(&instance("plot-bad"));
    std::fs::create_dir_all(&base).unwrap();
    let out_dir = base.join("out");
    let out_arg = out_dir.to_str().unwrap();

    let missing = base.join("missing.mcap");
    let stderr = hil_fails(&["plot", missing.to_str().unwrap(), "-o", out_arg]);
    assert!(
        stderr.contains(&format!("cannot read {}", missing.display())),
        "{stderr}"
    );

    let not_mcap = base.join("notes.mcap");
    std::fs::write(&not_mcap, "not an MCAP file\n").unwrap();
    let stderr = hil_fails(&["plot", not_mcap.to_str().unwrap(), "-o", out_arg]);
    assert!(
        stderr.contains(&format!(
            "{} is not a readable MCAP file",
            not_mcap.display()
        )),
        "{stderr}"
    );

    // A well-formed MCAP file with only an /events channel.
    let events_only = base.join("events-only.mcap");
    {
        let file = std::fs::File::create(&events_only).unwrap();
        let mut writer = mcap::Writer::new(std::io::BufWriter::new(file)).unwrap();
        let schema = writer
            .add_schema("gantry_hil.Event", "jsonschema", b"{}")
            .unwrap();
        let channel = writer
            .add_channel(schema, TOPIC_EVENTS, "json", &BTreeMap::new())
            .unwrap();
        let header = mcap::records::MessageHeader {
            channel_id: channel,
            sequence: 1,
            log_time: 0,
            publish_time: 0,
        };
        let event = br#"{"seq":0,"kind":"end_of_run","message":"end of run after 0 cycles"}"#;
        writer.write_to_known_channel(&header, event).unwrap();
        writer.finish().unwrap();
    }
    let stderr = hil_fails(&["plot", events_only.to_str().unwrap(), "-o", out_arg]);
    assert!(
        stderr.contains(&events_only.display().to_string())
            && stderr.contains("no messages on /telemetry, /sample, /latency"),
        "{stderr}"
    );

    // An output directory that cannot be created: its parent is a regular file. `hil run
    // --plot` checks it before it starts any process.
    let blocked = not_mcap.join("figures");
    let stderr = hil_fails(&[
        "run",
        "--duration-s",
        "0.01",
        "--plot",
        blocked.to_str().unwrap(),
    ]);
    assert!(
        stderr.contains(&format!(
            "--plot {}: cannot create the directory",
            blocked.display()
        )),
        "{stderr}"
    );
    let inst = instance("plot-bad-dir");
    let valid = base.join("valid.mcap");
    hil_ok(&[
        "run",
        "--duration-s",
        "0.01",
        "--record",
        valid.to_str().unwrap(),
        "--instance",
        &inst,
    ]);
    let stderr = hil_fails(&[
        "plot",
        valid.to_str().unwrap(),
        "-o",
        blocked.to_str().unwrap(),
    ]);
    assert!(
        stderr.contains(&format!(
            "-o/--out {}: cannot create the directory",
            blocked.display()
        )),
        "{stderr}"
    );
    assert!(!out_dir.exists(), "figures were written for bad input");
    let _ = std::fs::remove_dir_all(&base);
}
