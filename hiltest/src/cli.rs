//! `hil test [PATHS...]`: loads every scenario below the paths (all of them validated before
//! anything runs), runs them, prints the table (or JSON), writes JUnit XML, and returns exit
//! code 0 only if every expectation of every scenario held.

use std::io::IsTerminal as _;
use std::path::PathBuf;

use anyhow::Context as _;

use crate::runner::TestOptions;

/// Runs scenario files and checks their `[[expect]]` entries.
#[derive(Debug, Clone, clap::Args)]
pub struct TestArgs {
    /// Scenario files, or directories searched for `*.toml` (recursively).
    #[arg(default_value = "scenarios/tests")]
    pub paths: Vec<PathBuf>,
    /// Write a JUnit XML report here (one testcase per scenario, one failure per broken
    /// expectation).
    #[arg(long, value_name = "FILE")]
    pub junit: Option<PathBuf>,
    /// Print the results as JSON instead of the table.
    #[arg(long)]
    pub json: bool,
    /// Only scenarios whose name (path below the directory, without `.toml`) contains
    /// this text; repeat or separate with commas for several.
    #[arg(long, value_delimiter = ',')]
    pub filter: Vec<String>,
    /// Keep the MCAP recording, plots, scenario and report of each failed scenario in
    /// `DIR/<scenario>/` (every run is recorded then).
    #[arg(long, value_name = "DIR")]
    pub record_failures: Option<PathBuf>,
    /// Lockstep scenarios run at once; 0: one per CPU.
    #[arg(long, default_value_t = 0)]
    pub jobs: usize,
    /// Supervision timeout of each run in seconds; the scenario's own otherwise.
    #[arg(long)]
    pub timeout_s: Option<f64>,
}

/// `hil test`: returns the exit code (0: every expectation held, 1: one did not or a run
/// failed).
pub fn main_with(args: &TestArgs) -> anyhow::Result<i32> {
    if let Some(t) = args.timeout_s {
        if !(t.is_finite() && t > 0.0) {
            anyhow::bail!("--timeout-s must be a positive number of seconds (got {t})");
        }
    }
    let cases = crate::load_cases(&args.paths, &args.filter)?;
    let options = TestOptions {
        jobs: args.jobs,
        hil_exe: None,
        record_failures: args.record_failures.clone(),
        progress: std::io::stderr().is_terminal(),
        timeout_s: args.timeout_s,
    };
    let summary = crate::run_cases(&cases, &options)?;
    if let Some(path) = &args.junit {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).with_context(|| {
                format!(
                    "--junit {}: cannot create {}",
                    path.display(),
                    dir.display()
                )
            })?;
        }
        std::fs::write(path, summary.to_junit())
            .with_context(|| format!("--junit {}: cannot write it", path.display()))?;
    }
    runtime::report::print_table(&summary, args.json, crate::TestSummary::render_table)?;
    Ok(if summary.passed() {
        runtime::process::EXIT_OK
    } else {
        runtime::process::EXIT_ERROR
    })
}
