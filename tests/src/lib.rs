//! Helpers shared by the integration tests: locating the `hil` binary, running it, and
//! checking that a run left nothing behind in shared memory.
pub mod python;
pub mod sdk;
pub mod vm;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::{PoisonError, RwLock, RwLockReadGuard, RwLockWriteGuard};

/// Path of the `hil` executable of this cargo invocation's profile, built (or brought up
/// to date) once per test process: `cargo test -p tests` alone does not rebuild binaries of
/// other packages, and a stale `hil` would test old code.
pub fn hil_bin() -> PathBuf {
    static BUILT: std::sync::OnceLock<PathBuf> = std::sync::OnceLock::new();
    BUILT
        .get_or_init(|| {
            let exe = std::env::current_exe().expect("test executable path");
            // target/<profile>/deps/<test> -> target/<profile>/hil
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
            let status = build.status().expect("run cargo build for hil");
            assert!(status.success(), "cargo build -p hil failed");
            profile_dir.join("hil")
        })
        .clone()
}

/// Runs `hil` with `args` to completion.
pub fn hil(args: &[&str]) -> Output {
    Command::new(hil_bin())
        .args(args)
        .output()
        .expect("start hil")
}

/// Runs `hil` with `args`, which must succeed; the panic message carries its stderr.
pub fn hil_ok(args: &[&str]) -> Output {
    let out = hil(args);
    assert!(
        out.status.success(),
        "hil {args:?} failed ({}): {}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// Runs `hil` with `args`, which must fail with an error, not a panic; returns its stderr.
pub fn hil_fails(args: &[&str]) -> String {
    let out = hil(args);
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(!out.status.success(), "hil {args:?} succeeded: {stderr}");
    assert!(
        !stderr.contains("panicked"),
        "hil {args:?} panicked: {stderr}"
    );
    stderr
}

/// A unique instance name for one test.
pub fn instance(test: &str) -> String {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.subsec_nanos())
        .unwrap_or(0);
    format!("t-{test}-{}-{nanos:x}", std::process::id())
}

/// Files iceoryx2 left for `instance` in /dev/shm and its socket/config directory.
pub fn leftover_files(instance: &str) -> Vec<PathBuf> {
    let prefix = format!("iox2_hil_{instance}_");
    let mut found = Vec::new();
    for dir in [
        "/dev/shm",
        "/tmp/iceoryx2",
        "/tmp/iceoryx2/nodes",
        "/tmp/iceoryx2/services",
    ] {
        collect(Path::new(dir), &prefix, &mut found, 0);
    }
    found
}

fn collect(dir: &Path, prefix: &str, found: &mut Vec<PathBuf>, depth: usize) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for entry in entries.flatten() {
        let path = entry.path();
        if entry.file_name().to_string_lossy().contains(prefix) {
            found.push(path.clone());
        }
        if depth < 3 && path.is_dir() {
            collect(&path, prefix, found, depth + 1);
        }
    }
}

/// Parses stdout as JSON, with the process output in the panic message if it is not.
pub fn json(output: &Output) -> serde_json::Value {
    serde_json::from_slice(&output.stdout).unwrap_or_else(|e| {
        panic!(
            "stdout is not JSON ({e}); status {:?}\nstdout:\n{}\nstderr:\n{}",
            output.status,
            String::from_utf8_lossy(&output.stdout),
            String::from_utf8_lossy(&output.stderr)
        )
    })
}

/// Direct children of process `pid` (from /proc).
pub fn children_of(pid: u32) -> Vec<u32> {
    std::fs::read_to_string(format!("/proc/{pid}/task/{pid}/children"))
        .unwrap_or_default()
        .split_whitespace()
        .filter_map(|s| s.parse().ok())
        .collect()
}

/// Command line of process `pid`, arguments joined by spaces.
pub fn cmdline(pid: u32) -> String {
    std::fs::read(format!("/proc/{pid}/cmdline"))
        .map(|b| {
            b.split(|c| *c == 0)
                .map(|s| String::from_utf8_lossy(s).into_owned())
                .collect::<Vec<_>>()
                .join(" ")
        })
        .unwrap_or_default()
}

/// Whether process `pid` still exists (and is not a zombie).
pub fn alive(pid: u32) -> bool {
    match std::fs::read_to_string(format!("/proc/{pid}/stat")) {
        Ok(stat) => !stat
            .rsplit(')')
            .next()
            .map(|rest| rest.trim_start().starts_with('Z'))
            .unwrap_or(false),
        Err(_) => false,
    }
}

/// The tests of one binary run in parallel threads; on two cores a realtime loop then shares
/// its CPUs with whole other runs and misses deadlines that are not its own. A test whose
/// assertions depend on timing holds [`machine_alone`]; the other tests of its binary hold
/// [`machine_shared`], so none runs beside it.
static MACHINE: RwLock<()> = RwLock::new(());

/// The machine to this test alone (no other test of this binary holding
/// [`machine_shared`] runs meanwhile).
pub fn machine_alone() -> RwLockWriteGuard<'static, ()> {
    MACHINE.write().unwrap_or_else(PoisonError::into_inner)
}

/// A share of the machine: runs beside other shared tests, never beside a
/// [`machine_alone`] one.
pub fn machine_shared() -> RwLockReadGuard<'static, ()> {
    MACHINE.read().unwrap_or_else(PoisonError::into_inner)
}
