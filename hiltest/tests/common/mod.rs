//! What the hiltest integration tests share: the built `hil` (and the SDK example it
//! starts), the repository root, and the Python environment with python-control and
//! junitparser.

#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::Command;

/// The repository root.
pub fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// `target/<profile>/hil`, built (or brought up to date) with the SDK example
/// `pd-controller` that `scenarios/tests/sdk/` starts next to it.
pub fn hil_bin() -> PathBuf {
    static BUILT: std::sync::OnceLock<PathBuf> = std::sync::OnceLock::new();
    BUILT
        .get_or_init(|| {
            let exe = std::env::current_exe().expect("test executable path");
            let profile_dir = exe
                .parent()
                .and_then(Path::parent)
                .expect("test executable lives in target/<profile>/deps")
                .to_path_buf();
            let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".to_string());
            let mut build = Command::new(cargo);
            build.args(["build", "--quiet", "-p", "hil", "-p", "pd-controller"]);
            if profile_dir.file_name().and_then(|n| n.to_str()) == Some("release") {
                build.arg("--release");
            }
            assert!(
                build.status().expect("run cargo build").success(),
                "cargo build -p hil -p pd-controller failed"
            );
            profile_dir.join("hil")
        })
        .clone()
}

/// Holds the machine for one test: each `hil test` already runs a run per CPU, and several
/// at once on a loaded machine starve iceoryx2's service creation (`HangsInCreation`).
pub fn serial() -> std::sync::MutexGuard<'static, ()> {
    static LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());
    LOCK.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// Runs `hil ARGS` in the repository root: (exit code, stdout, stderr).
pub fn hil(args: &[&str]) -> (i32, String, String) {
    let out = Command::new(hil_bin())
        .args(args)
        .current_dir(repo())
        .output()
        .expect("start hil");
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// The environment's `python` (target/py-venv-hiltest, made by
/// hiltest/tests/python/setup.sh on first use; with CI=true, .ci/run made it and a missing
/// one fails the test with the command to run, never skips it).
pub fn python() -> PathBuf {
    static READY: std::sync::OnceLock<Result<PathBuf, String>> = std::sync::OnceLock::new();
    READY
        .get_or_init(prepare_python)
        .clone()
        .unwrap_or_else(|e| panic!("{e}"))
}

fn prepare_python() -> Result<PathBuf, String> {
    let here = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/python");
    let venv = repo().join("target/py-venv-hiltest");
    let python = venv.join("bin/python");
    let setup = format!("sh {}", here.join("setup.sh").display());
    let wanted = std::fs::read_to_string(here.join("requirements.txt"))
        .map_err(|e| format!("cannot read the requirements: {e}"))?;
    let stamp = venv.join("requirements.stamp");
    let ready = || std::fs::read_to_string(&stamp).ok().as_deref() == Some(wanted.as_str());
    if ready() {
        return Ok(python);
    }
    if std::env::var("CI").as_deref() == Ok("true") {
        return Err(format!(
            "the Python environment {} is missing or stale; .ci/run makes it: {setup}",
            venv.display()
        ));
    }
    // Several test binaries may get here at once: one makes it under a lock.
    let _ = std::fs::create_dir_all(repo().join("target"));
    let lock_path = venv.with_extension("lock");
    let lock = std::fs::File::create(&lock_path)
        .map_err(|e| format!("cannot create {}: {e}", lock_path.display()))?;
    use std::os::fd::AsRawFd;
    // SAFETY: flock on a descriptor we own, released when it is closed.
    unsafe { libc::flock(lock.as_raw_fd(), libc::LOCK_EX) };
    if ready() {
        return Ok(python);
    }
    let ok = Command::new("sh")
        .args(["-c", &setup])
        .status()
        .map_err(|e| format!("cannot run {setup}: {e}"))?
        .success();
    if ok {
        Ok(python)
    } else {
        Err(format!("making the Python environment failed: {setup}"))
    }
}

/// Runs `python -c SCRIPT` with `stdin` as its standard input: (success, stdout, stderr).
pub fn run_python(script: &str, stdin: &str) -> (bool, String, String) {
    use std::io::Write as _;
    let mut child = Command::new(python())
        .arg("-c")
        .arg(script)
        .stdin(std::process::Stdio::piped())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("start python");
    child
        .stdin
        .take()
        .expect("stdin")
        .write_all(stdin.as_bytes())
        .expect("write to python");
    let out = child.wait_with_output().expect("python");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}
