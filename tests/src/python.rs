//! Python environments of the tests: virtual environments under `target/` with the pinned
//! packages of a requirements file. [`python`] is the integration tests' one
//! (`tests/python/requirements.txt` in `target/py-venv`); other crates' tests name their own
//! with [`Env`] (hiltest: python-control and junitparser in `target/py-venv-hiltest`).
//!
//! Made on first use by `tests/python/setup.sh REQUIREMENTS VENV` (`python3 -m venv`,
//! `pip install -r`), once per requirements file: a stamp holds the requirements it was made
//! from. With `CI=true` nothing is installed here (`.ci/run` runs the same script first); a
//! missing environment then fails the test with the command to run, never skips it.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::Mutex;

/// A Python environment: a requirements file and the venv made from it.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct Env {
    /// The pinned requirements.
    pub requirements: PathBuf,
    /// Where the venv lives.
    pub venv: PathBuf,
}

fn workspace() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

impl Env {
    /// The environment of `requirements` (relative to the workspace root) in
    /// `target/<venv_name>`.
    pub fn new(requirements: &str, venv_name: &str) -> Self {
        Self {
            requirements: workspace().join(requirements),
            venv: workspace().join("target").join(venv_name),
        }
    }

    /// The integration tests' environment: `tests/python/requirements.txt` in
    /// `target/py-venv`.
    pub fn integration() -> Self {
        Self::new("tests/python/requirements.txt", "py-venv")
    }

    /// The command that makes the environment (what `.ci/run` runs).
    pub fn setup_command(&self) -> String {
        format!(
            "sh {} {} {}",
            workspace().join("tests/python/setup.sh").display(),
            self.requirements.display(),
            self.venv.display()
        )
    }

    /// The environment's `python`, made if needed. Panics (failing the test) with the setup
    /// command when it cannot be made.
    pub fn python(&self) -> PathBuf {
        static READY: Mutex<Option<HashMap<Env, Result<PathBuf, String>>>> = Mutex::new(None);
        let mut ready = READY.lock().unwrap_or_else(|p| p.into_inner());
        ready
            .get_or_insert_with(HashMap::new)
            .entry(self.clone())
            .or_insert_with(|| self.prepare())
            .clone()
            .unwrap_or_else(|e| panic!("{e}"))
    }

    fn is_ready(&self, wanted: &str) -> bool {
        std::fs::read_to_string(self.venv.join("requirements.stamp"))
            .ok()
            .as_deref()
            == Some(wanted)
    }

    fn prepare(&self) -> Result<PathBuf, String> {
        let python = self.venv.join("bin/python");
        let wanted = std::fs::read_to_string(&self.requirements)
            .map_err(|e| format!("cannot read {}: {e}", self.requirements.display()))?;
        if self.is_ready(&wanted) {
            return Ok(python);
        }
        if std::env::var("CI").as_deref() == Ok("true") {
            return Err(format!(
                "the Python test environment {} is missing or stale; .ci/run makes it: {}",
                self.venv.display(),
                self.setup_command()
            ));
        }
        // Several test binaries may get here at once: one makes it under a lock.
        let _ = std::fs::create_dir_all(self.venv.parent().unwrap_or(Path::new(".")));
        let lock_path = self.venv.with_extension("lock");
        let lock = std::fs::File::create(&lock_path)
            .map_err(|e| format!("cannot create {}: {e}", lock_path.display()))?;
        use std::os::fd::AsRawFd;
        // SAFETY: flock on a descriptor we own, released when it is closed.
        unsafe { libc::flock(lock.as_raw_fd(), libc::LOCK_EX) };
        if self.is_ready(&wanted) {
            return Ok(python);
        }
        let status = Command::new("sh")
            .args(["-c", &self.setup_command()])
            .status()
            .map_err(|e| format!("cannot run {}: {e}", self.setup_command()))?;
        if !status.success() {
            return Err(format!(
                "making the Python test environment failed: {}",
                self.setup_command()
            ));
        }
        Ok(python)
    }

    /// Runs `python -c SCRIPT ARGS...` with `stdin` as its standard input: (success,
    /// stdout, stderr).
    pub fn run(&self, script: &str, args: &[&str], stdin: &str) -> (bool, String, String) {
        use std::io::Write as _;
        let mut child = Command::new(self.python())
            .arg("-c")
            .arg(script)
            .args(args)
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
}

/// The integration tests' `python` ([`Env::integration`]), made if needed.
pub fn python() -> PathBuf {
    Env::integration().python()
}

/// Runs `python -c SCRIPT ARGS...` in the integration tests' environment; returns
/// (success, stdout, stderr).
pub fn run(script: &str, args: &[&str]) -> (bool, String, String) {
    Env::integration().run(script, args, "")
}
