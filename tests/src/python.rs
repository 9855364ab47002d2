//! The Python environment of the integration tests: a virtual environment under
//! `target/py-venv` with the pinned packages of `tests/python/requirements.txt`.
//!
//! Made on first use (`python3 -m venv`, `pip install -r`), once per requirements file: a
//! stamp holds the requirements it was made from. With `CI=true` nothing is installed here
//! (`.ci/run` does it first); a missing environment then fails the test with the command to
//! run, never skips it.

use std::path::{Path, PathBuf};
use std::process::Command;

/// The requirements file.
pub fn requirements() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("python/requirements.txt")
}

/// Where the environment lives: `<workspace>/target/py-venv`.
pub fn venv_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../target/py-venv")
}

/// The command that makes the environment (what `.ci/run` runs).
pub fn setup_command() -> String {
    format!(
        "sh {}",
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("python/setup.sh")
            .display()
    )
}

/// The environment's `python`, made if needed. Panics (failing the test) with the setup
/// command when it cannot be made.
pub fn python() -> PathBuf {
    static READY: std::sync::OnceLock<Result<PathBuf, String>> = std::sync::OnceLock::new();
    READY
        .get_or_init(prepare)
        .clone()
        .unwrap_or_else(|e| panic!("{e}"))
}

fn prepare() -> Result<PathBuf, String> {
    let venv = venv_dir();
    let python = venv.join("bin/python");
    let stamp = venv.join("requirements.stamp");
    let wanted = std::fs::read_to_string(requirements())
        .map_err(|e| format!("cannot read {}: {e}", requirements().display()))?;
    if std::fs::read_to_string(&stamp).ok().as_deref() == Some(wanted.as_str()) {
        return Ok(python);
    }
    if std::env::var("CI").as_deref() == Ok("true") {
        return Err(format!(
            "the Python test environment {} is missing or stale; .ci/run makes it: {}",
            venv.display(),
            setup_command()
        ));
    }
    // Several test binaries may get here at once: one makes it under a lock.
    let _ = std::fs::create_dir_all(venv.parent().unwrap_or(Path::new(".")));
    let lock_path = venv.with_extension("lock");
    let lock = std::fs::File::create(&lock_path)
        .map_err(|e| format!("cannot create {}: {e}", lock_path.display()))?;
    use std::os::fd::AsRawFd;
    // SAFETY: flock on a descriptor we own.
    unsafe { libc::flock(lock.as_raw_fd(), libc::LOCK_EX) };
    if std::fs::read_to_string(&stamp).ok().as_deref() == Some(wanted.as_str()) {
        return Ok(python);
    }
    let status = Command::new("sh")
        .args(["-c", &setup_command()])
        .status()
        .map_err(|e| format!("cannot run {}: {e}", setup_command()))?;
    if !status.success() {
        return Err(format!(
            "making the Python test environment failed: {}",
            setup_command()
        ));
    }
    Ok(python)
}

/// Runs `python -c SCRIPT ARGS...` in the environment; returns (success, stdout, stderr).
pub fn run(script: &str, args: &[&str]) -> (bool, String, String) {
    let out = Command::new(python())
        .arg("-c")
        .arg(script)
        .args(args)
        .output()
        .expect("run python");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}
