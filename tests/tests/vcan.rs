//! Runs the `vcan-suite` binary on real vcan: natively when this kernel has vcan, otherwise in a qemu VM.
//!
//! One VM boot runs three commands: the whole suite, the suite asked for a
//! case that does not exist (must exit non-zero: proves that exit codes cross
//! the VM boundary and that an empty selection is not a pass), and one case
//! alone. Set `GANTRY_VCAN_MODE=vm` to force the VM on a kernel with vcan. The `hil`
//! binary (built if missing or stale) goes along for the closed loop over CAN, and so do
//! the independent CAN tools the suite runs against it (`tests/vm/prepare.sh
//! --tools-only`: can-utils, Debian's python3.11 with the `canopen` and `python-can`
//! wheels, the scripts of tests/vm/python and can-bridge/drive.eds), each at its host path
//! so the suite's `--tool` options name the same files natively and in the VM.

use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

use tests::vm::{self, suite, VmCommand, VmSpec};

const SUITE: &str = env!("CARGO_BIN_EXE_vcan-suite");

fn listed_cases() -> Vec<String> {
    let out = Command::new(SUITE)
        .arg("--list")
        .output()
        .expect("run vcan-suite --list");
    assert!(out.status.success(), "vcan-suite --list failed: {out:?}");
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(str::to_owned)
        .collect()
}

#[test]
fn vcan_suite_passes_on_real_vcan() {
    let started = Instant::now();
    let expected = listed_cases();
    assert!(
        expected.len() >= 4,
        "vcan-suite lists too few cases: {expected:?}"
    );
    let vm_exe = format!("{}/vcan-suite", vm::VM_BIN_DIR);
    // A missing tool fails here, with the command that installs it.
    let tools = vm::prepare_tools().unwrap_or_else(|e| panic!("{e}"));
    let repo = Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("tests/ is in the workspace");
    let scripts = repo.join("tests/vm/python");
    let eds = repo.join("can-bridge/drive.eds");
    let as_str = |p: &Path| p.to_string_lossy().into_owned();
    let tool_args: Vec<String> = [
        ("python", as_str(&tools.python)),
        ("python-site", as_str(&tools.python_site)),
        ("python-scripts", as_str(&scripts)),
        ("eds", as_str(&eds)),
        ("can-utils", as_str(&tools.can_utils)),
    ]
    .iter()
    .flat_map(|(name, path)| [suite::TOOL_OPTION.to_owned(), format!("{name}={path}")])
    .collect();
    let tool_refs: Vec<&str> = tool_args.iter().map(String::as_str).collect();
    // The closed-loop case runs the `hil` binary, which it finds next to itself.
    let spec = VmSpec::new(Duration::from_secs(600))
        .executable("suite", Path::new(SUITE), &tool_refs)
        .file(&format!("{}/hil", vm::VM_BIN_DIR), tests::hil_bin())
        .tools(&tools)
        .tree(&as_str(&scripts), &scripts)
        .file(&as_str(&eds), &eds)
        .command(VmCommand::new(
            "no-such-case",
            &[&vm_exe, "--exact", "no_such_case"],
        ))
        .command(VmCommand::new(
            "one-case",
            &[&vm_exe, "--exact", "missing_interface_is_enodev"],
        ));

    let outcome = vm::run_on_vcan(&spec).unwrap_or_else(|e| panic!("{e}"));
    let out = outcome.output_of("suite");
    let cases = suite::parse(&out);
    println!(
        "vcan suite ran {:?}: {} cases, boot {:?}, run {:?}, test total {:?}",
        outcome.mode,
        cases.len(),
        outcome.boot_time,
        outcome.elapsed,
        started.elapsed()
    );
    // The cases print their measurements (boot time, latencies, loop rate).
    println!("--- suite output ---\n{out}");
    for c in &cases {
        println!(
            "  {} {} {}",
            if c.passed { "ok    " } else { "FAILED" },
            c.name,
            c.detail
        );
    }

    // The whole output is printed above; the message names only the failed cases, so it is
    // the last thing a truncated log (the tail of a CI run) shows.
    let failed: Vec<_> = cases.iter().filter(|c| !c.passed).collect();
    assert!(failed.is_empty(), "vcan cases failed: {failed:#?}");
    for name in &expected {
        assert!(
            cases.iter().any(|c| &c.name == name && c.passed),
            "case {name} did not report ok\n--- output ---\n{out}"
        );
    }
    assert_eq!(cases.len(), expected.len(), "unexpected case lines\n{out}");
    assert_eq!(
        outcome.exit_code("suite"),
        Some(0),
        "suite exit code\n{out}"
    );

    assert_eq!(
        outcome.exit_code("no-such-case"),
        Some(1),
        "an empty selection must fail\n{}",
        outcome.output_of("no-such-case")
    );
    let one = suite::parse(&outcome.output_of("one-case"));
    assert_eq!(one.len(), 1, "{one:?}");
    assert!(one[0].passed, "{one:?}");
    assert_eq!(outcome.exit_code("one-case"), Some(0));
}
