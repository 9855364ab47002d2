//! What the hiltest integration tests share: the built `hil` (and the SDK example it
//! starts), the repository root, and the Python environment with python-control and
//! junitparser. The building and the environments are the `tests` crate's.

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
    tests::sdk::rust_pd();
    tests::hil_bin()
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

/// Runs `python -c SCRIPT` with `stdin` as its standard input in target/py-venv-hiltest
/// (hiltest/tests/python/requirements.txt): (success, stdout, stderr).
pub fn run_python(script: &str, stdin: &str) -> (bool, String, String) {
    tests::python::Env::new("hiltest/tests/python/requirements.txt", "py-venv-hiltest").run(
        script,
        &[],
        stdin,
    )
}
