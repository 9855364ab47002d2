//! HIL test automation: the `[[expect]]` entries of a scenario (a metric, a comparison and a
//! limit, per axis and over a window), step-response metrics with the definitions of
//! python-control's `step_info` and MATLAB's `stepinfo`, the `hil test` runner (every
//! scenario in its own instance, lockstep ones in parallel) with its table, JSON and JUnit
//! output, and a small API for `#[test]` functions in a user's crate.
//!
//! From a Rust test (`hiltest/tests/rust_api.rs` does this, and the README shows it):
//!
//! ```no_run
//! #[test]
//! fn the_k1_decoupling_steps_z_without_cross_talk() {
//!     let options = hiltest::TestOptions::default();
//!     let result = hiltest::run_file("scenarios/tests/seed003/decoupled-k1.toml", &options).unwrap();
//!     result.assert_passed();
//! }
//! ```
//!
//! The test binary is not `hil`: [`run_file`] starts the `hil` executable found next to it
//! (`target/<profile>/hil`, see [`locate_hil`]) unless [`TestOptions::hil_exe`] names one.

#![deny(missing_docs)]

pub mod cli;
pub mod expect;
pub mod measure;
pub mod output;
pub mod peer;
pub mod runner;
pub mod step;

use std::path::{Path, PathBuf};

pub use crate::runner::{
    discover, run_cases, CaseResult, CheckResult, LoadError, RunError, TestCase, TestOptions,
    TestSummary,
};

/// Why a scenario could not be tested from a Rust test.
#[derive(Debug, thiserror::Error)]
pub enum TestError {
    /// The scenario or its expectations are invalid, or the file cannot be read.
    #[error(transparent)]
    Load(#[from] LoadError),
    /// The runs could not be set up.
    #[error(transparent)]
    Run(#[from] RunError),
    /// No `hil` executable to start the processes.
    #[error("cannot find the hil executable: {0}")]
    NoHil(String),
}

/// Loads every scenario below `paths` (only names containing one of `filters`, if any),
/// validating each with its expectations; every invalid file is reported, nothing runs.
pub fn load_cases(paths: &[PathBuf], filters: &[String]) -> Result<Vec<TestCase>, LoadError> {
    let mut cases = Vec::new();
    let mut errors = Vec::new();
    for (path, name) in discover(paths, filters)? {
        match TestCase::load(&path, &name) {
            Ok(case) => cases.push(case),
            Err(e) => errors.push(e.to_string()),
        }
    }
    match errors.len() {
        0 => Ok(cases),
        _ => Err(LoadError::Invalid(errors)),
    }
}

/// Runs one scenario file and checks its expectations: what a `#[test]` function calls.
/// `Err` when nothing could run; a failed run or broken expectation is in the result
/// ([`CaseResult::assert_passed`] panics with every broken expectation).
pub fn run_file(path: impl AsRef<Path>, options: &TestOptions) -> Result<CaseResult, TestError> {
    let path = path.as_ref();
    let name = path
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    let case = TestCase::load(path, &name)?;
    let mut options = options.clone();
    if options.hil_exe.is_none() {
        options.hil_exe = Some(locate_hil().map_err(TestError::NoHil)?);
    }
    let summary = run_cases(std::slice::from_ref(&case), &options)?;
    Ok(summary
        .cases
        .into_iter()
        .next()
        .expect("one case run, one result"))
}

/// The `hil` executable for a program that is not `hil` itself: this one if it is `hil`,
/// else `hil` in this executable's directory or the one above it (a test binary lives in
/// `target/<profile>/deps`, `hil` in `target/<profile>`), else `hil` on `PATH` (an installed
/// one). Build it first (`cargo build -p hil`); the error says where it looked.
pub fn locate_hil() -> Result<PathBuf, String> {
    let exe = std::env::current_exe().map_err(|e| format!("no path of this executable: {e}"))?;
    if exe.file_stem().is_some_and(|s| s == "hil") {
        return Ok(exe);
    }
    let mut looked = Vec::new();
    for dir in exe.ancestors().skip(1).take(2) {
        let candidate = dir.join("hil");
        if candidate.is_file() {
            return Ok(candidate);
        }
        looked.push(candidate.display().to_string());
    }
    if let Some(path) = std::env::var_os("PATH") {
        if let Some(found) = std::env::split_paths(&path)
            .map(|dir| dir.join("hil"))
            .find(|candidate| candidate.is_file())
        {
            return Ok(found);
        }
        looked.push("PATH".to_string());
    }
    Err(format!(
        "not at {} (build it with `cargo build -p hil`, or set TestOptions::hil_exe)",
        looked.join(" or ")
    ))
}
