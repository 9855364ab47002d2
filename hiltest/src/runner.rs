//! Finding scenario files, running them (each in its own instance, lockstep ones in
//! parallel, realtime ones alone), checking their expectations, and keeping what a failed
//! one recorded.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;
use std::time::Instant;

use launch::RunOptions;
use runtime::report::RunReport;
use runtime::scenario::{ControllerWait, Mode, Scenario};
use runtime::wait::WaitStrategy;
use serde::Serialize;

use crate::expect::{
    format_number, parse_expectations, Channels, Check, ExpectError, Expectation, NumericCheck,
};
use crate::measure::{measure, step_of_axis, targets, StepWindow, Trace};

/// A scenario file with its expectations, validated.
#[derive(Debug, Clone)]
pub struct TestCase {
    /// Its name in tables and JUnit: the path below the directory it was found in, without
    /// `.toml` (the file stem for a file given by name).
    pub name: String,
    /// The file.
    pub path: PathBuf,
    /// The resolved scenario (validated like `hil run` does, laws and model included).
    pub scenario: Scenario,
    /// Channel names of its plant.
    pub channels: Channels,
    /// Its `[[expect]]` entries.
    pub expectations: Vec<Expectation>,
}

/// Why scenario files could not be found or loaded; nothing has run.
#[derive(Debug, thiserror::Error)]
pub enum LoadError {
    /// A path does not exist or a directory cannot be read.
    #[error("cannot read {path}: {source}")]
    Read {
        /// The path.
        path: PathBuf,
        /// OS error.
        source: std::io::Error,
    },
    /// No scenario file under the paths (after `--filter`).
    #[error("no scenario files (*.toml) in {0}")]
    NoScenarios(String),
    /// A scenario is invalid (a field, the model, a law).
    #[error("{0}")]
    Scenario(String),
    /// An `[[expect]]` entry is invalid.
    #[error(transparent)]
    Expectation(#[from] ExpectError),
    /// Several files are invalid: one line each.
    #[error("{}", .0.join("\n"))]
    Invalid(Vec<String>),
}

impl TestCase {
    /// Loads and validates `path` (named `name`): the scenario as `hil run` resolves it,
    /// then its expectations.
    pub fn load(path: &Path, name: &str) -> Result<Self, LoadError> {
        let origin = path.display().to_string();
        let scenario = Scenario::from_file(path)
            .map_err(|e| LoadError::Scenario(runtime::describe_error(&e)))?;
        launch::validate_scenario(&scenario, &origin)
            .map_err(|e| LoadError::Scenario(runtime::describe_error(e.as_ref())))?;
        let plant = plant_server::server::build_plant(&scenario).map_err(|e| {
            LoadError::Scenario(format!("{origin}: {}", runtime::describe_error(&e)))
        })?;
        let info = plant.info();
        let channels = Channels {
            axes: info.encoder_names.iter().map(|n| n.to_string()).collect(),
            n_drives: info.n_drives,
            sync_pair: info.sync_pair,
        };
        let expectations = parse_expectations(&scenario, &channels, &origin)?;
        Ok(Self {
            name: name.to_string(),
            path: path.to_path_buf(),
            scenario,
            channels,
            expectations,
        })
    }

    /// Whether the run must be recorded to check the expectations.
    pub fn needs_recording(&self) -> bool {
        self.expectations.iter().any(Expectation::needs_recording)
    }
}

/// Every `*.toml` below `paths` (a file is taken as it is), sorted within each path, with
/// its name; only those whose name contains one of `filters` if any are given.
pub fn discover(
    paths: &[PathBuf],
    filters: &[String],
) -> Result<Vec<(PathBuf, String)>, LoadError> {
    let mut found = Vec::new();
    for root in paths {
        let meta = std::fs::metadata(root).map_err(|source| LoadError::Read {
            path: root.clone(),
            source,
        })?;
        if meta.is_file() {
            let name = root
                .file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_default();
            found.push((root.clone(), name));
            continue;
        }
        let mut files = Vec::new();
        walk(root, &mut files)?;
        files.sort();
        for file in files {
            let relative = file.strip_prefix(root).unwrap_or(&file).with_extension("");
            found.push((file.clone(), relative.to_string_lossy().into_owned()));
        }
    }
    found.retain(|(_, name)| {
        filters.is_empty() || filters.iter().any(|f| name.contains(f.as_str()))
    });
    if found.is_empty() {
        let paths: Vec<String> = paths.iter().map(|p| p.display().to_string()).collect();
        let filtered = if filters.is_empty() {
            String::new()
        } else {
            format!(" matching --filter {}", filters.join(", "))
        };
        return Err(LoadError::NoScenarios(format!(
            "{}{filtered}",
            paths.join(", ")
        )));
    }
    Ok(found)
}

fn walk(dir: &Path, files: &mut Vec<PathBuf>) -> Result<(), LoadError> {
    let entries = std::fs::read_dir(dir).map_err(|source| LoadError::Read {
        path: dir.to_path_buf(),
        source,
    })?;
    for entry in entries {
        let entry = entry.map_err(|source| LoadError::Read {
            path: dir.to_path_buf(),
            source,
        })?;
        let path = entry.path();
        if path.is_dir() {
            walk(&path, files)?;
        } else if path.extension().is_some_and(|e| e == "toml") {
            files.push(path);
        }
    }
    Ok(())
}

/// How to run the cases.
#[derive(Debug, Clone, Default)]
pub struct TestOptions {
    /// Lockstep scenarios run at once; 0: one per CPU.
    pub jobs: usize,
    /// The `hil` executable whose processes run the scenarios; this executable if `None`.
    pub hil_exe: Option<PathBuf>,
    /// Keep the recording, the figures, the resolved scenario and the report of each failed
    /// scenario in a directory of its own here (every run is then recorded).
    pub record_failures: Option<PathBuf>,
    /// Show a progress bar on a terminal.
    pub progress: bool,
    /// Supervision timeout of each run \[s\]; from its scenario if `None`.
    pub timeout_s: Option<f64>,
}

/// The result of one expectation.
#[derive(Debug, Clone, Serialize)]
pub struct CheckResult {
    /// The expectation as written (or its `name`).
    pub expectation: String,
    /// The metric (`fault` for a fault expectation, `run` for the implicit checks).
    pub metric: String,
    /// The axis or drive whose value is shown: the worst one.
    pub target: Option<String>,
    /// The measured value shown (the worst target's), if there is one.
    pub measured: Option<f64>,
    /// The unit of `measured` and the limit.
    pub unit: String,
    /// The comparison and the limit, e.g. `<= 1.2e-4 m`.
    pub limit: String,
    /// Whether it held (for every target).
    pub passed: bool,
    /// One line: measured vs limit, or why there is no value.
    pub message: String,
    /// Every target's value (or why it has none).
    pub values: Vec<TargetResult>,
    /// For step-response metrics: where the step was found, per target.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub steps: Vec<StepWindow>,
}

/// One target's value.
#[derive(Debug, Clone, Serialize)]
pub struct TargetResult {
    /// Axis or drive name (empty for a whole-run value).
    pub target: String,
    /// The value, if there is one.
    pub value: Option<f64>,
    /// Why there is none.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
    /// Whether the comparison held.
    pub passed: bool,
}

/// The result of one scenario.
#[derive(Debug, Clone, Serialize)]
pub struct CaseResult {
    /// Its name.
    pub name: String,
    /// The file.
    pub file: PathBuf,
    /// Realtime or lockstep.
    pub mode: String,
    /// Wall time of the run and the checks \[s\].
    pub duration_s: f64,
    /// Whether the run completed and every expectation held.
    pub passed: bool,
    /// Why the run failed (a crashed process, a timeout, no report), if it did.
    pub error: Option<String>,
    /// Every expectation's result, then the implicit ones that failed.
    pub checks: Vec<CheckResult>,
    /// The plant's report, if it wrote one.
    pub report: Option<RunReport>,
    /// Where `--record-failures` kept what it recorded.
    pub kept: Option<PathBuf>,
}

impl CaseResult {
    /// The result of the first expectation on `metric`.
    pub fn check(&self, metric: &str) -> Option<&CheckResult> {
        self.checks.iter().find(|c| c.metric == metric)
    }

    /// Panics with every broken expectation (and the run's error) if the scenario failed:
    /// what a `#[test]` function calls.
    #[track_caller]
    pub fn assert_passed(&self) {
        if !self.passed {
            let mut text = format!("scenario {} ({}) failed:\n", self.name, self.file.display());
            for line in self.failure_lines() {
                text.push_str(&format!("  {line}\n"));
            }
            panic!("{text}");
        }
    }

    /// One line per broken expectation (and the run's error).
    pub fn failure_lines(&self) -> Vec<String> {
        let mut lines: Vec<String> = self
            .error
            .iter()
            .map(|e| format!("run failed: {e}"))
            .collect();
        lines.extend(
            self.checks
                .iter()
                .filter(|c| !c.passed)
                .map(|c| c.message.clone()),
        );
        lines
    }
}

/// The result of `hil test`.
#[derive(Debug, Clone, Serialize)]
pub struct TestSummary {
    /// Every scenario, in the order found.
    pub cases: Vec<CaseResult>,
    /// Wall time \[s\].
    pub wall_s: f64,
    /// Lockstep scenarios run at once.
    pub jobs: usize,
}

impl TestSummary {
    /// Whether every scenario passed.
    pub fn passed(&self) -> bool {
        self.cases.iter().all(|c| c.passed)
    }

    /// The cases that failed.
    pub fn failed(&self) -> impl Iterator<Item = &CaseResult> {
        self.cases.iter().filter(|c| !c.passed)
    }

    /// Panics with every broken expectation if a scenario failed: the `cargo test` way.
    #[track_caller]
    pub fn assert_passed(&self) {
        if !self.passed() {
            let text: Vec<String> = self
                .failed()
                .map(|case| {
                    let lines: Vec<String> = case
                        .failure_lines()
                        .iter()
                        .map(|l| format!("  {l}\n"))
                        .collect();
                    format!(
                        "scenario {} ({}) failed:\n{}",
                        case.name,
                        case.file.display(),
                        lines.concat()
                    )
                })
                .collect();
            panic!("{}", text.concat());
        }
    }
}

/// Why the cases could not be run at all.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    /// The scratch directory for the recordings.
    #[error("cannot make a directory for the recordings: {0}")]
    Scratch(#[source] runtime::private::PrivateError),
    /// The `--record-failures` directory.
    #[error("--record-failures {path}: {source}")]
    RecordFailures {
        /// The directory.
        path: PathBuf,
        /// OS error.
        source: std::io::Error,
    },
}

/// Runs every case and checks its expectations: lockstep cases `options.jobs` at a time
/// (with more than one at a time, worker `w` puts its processes on CPU `w` with blocking
/// waits, as `hil sweep` does; lockstep results do not depend on it), then the realtime
/// ones one after the other, as written and with the machine to themselves.
pub fn run_cases(cases: &[TestCase], options: &TestOptions) -> Result<TestSummary, RunError> {
    if let Some(dir) = &options.record_failures {
        std::fs::create_dir_all(dir).map_err(|source| RunError::RecordFailures {
            path: dir.clone(),
            source,
        })?;
    }
    let scratch_instance = runtime::names::unique_instance("hiltest");
    // The lock keeps other runs from taking the scratch directory for a dead run's leftover.
    let _lock = runtime::private::InstanceLock::acquire(&scratch_instance, "hil test")
        .map_err(RunError::Scratch)?;
    let scratch =
        runtime::private::WorkDir::create(&scratch_instance).map_err(RunError::Scratch)?;
    let n_cpus = runtime::clock::online_cpus().max(1);
    let jobs = if options.jobs == 0 {
        n_cpus
    } else {
        options.jobs
    };
    let stop = runtime::signals::install_stop_flag();
    let bar = if options.progress {
        indicatif::ProgressBar::new(cases.len() as u64)
    } else {
        indicatif::ProgressBar::hidden()
    };
    bar.set_style(
        indicatif::ProgressStyle::with_template("{bar:30} {pos}/{len} scenarios {elapsed} {msg}")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let started = Instant::now();
    let results: Mutex<Vec<Option<CaseResult>>> = Mutex::new(cases.iter().map(|_| None).collect());
    let (lockstep, realtime): (Vec<usize>, Vec<usize>) =
        (0..cases.len()).partition(|&i| cases[i].scenario.run.mode == Mode::Lockstep);
    let finish = |idx: usize, result: CaseResult| {
        bar.set_message(format!(
            "{} {}",
            result.name,
            if result.passed { "ok" } else { "FAILED" }
        ));
        bar.inc(1);
        if let Ok(mut slots) = results.lock() {
            slots[idx] = Some(result);
        }
    };
    let next = AtomicUsize::new(0);
    let workers = jobs.min(lockstep.len()).max(1);
    std::thread::scope(|scope| {
        for worker in 0..workers {
            let (lockstep, next, finish, scratch) = (&lockstep, &next, &finish, &scratch);
            scope.spawn(move || loop {
                let Some(&idx) = lockstep.get(next.fetch_add(1, Ordering::Relaxed)) else {
                    return;
                };
                let cpu = (workers > 1).then_some(worker % n_cpus);
                let result = if stop.load(Ordering::Relaxed) {
                    interrupted(&cases[idx])
                } else {
                    run_case(&cases[idx], idx, cpu, scratch.path(), options)
                };
                finish(idx, result);
            });
        }
    });
    for idx in realtime {
        let result = if stop.load(Ordering::Relaxed) {
            interrupted(&cases[idx])
        } else {
            run_case(&cases[idx], idx, None, scratch.path(), options)
        };
        finish(idx, result);
    }
    bar.finish_and_clear();
    let cases = results
        .into_inner()
        .unwrap_or_default()
        .into_iter()
        .zip(cases)
        .map(|(slot, case)| slot.unwrap_or_else(|| interrupted(case)))
        .collect();
    Ok(TestSummary {
        cases,
        wall_s: started.elapsed().as_secs_f64(),
        jobs,
    })
}

fn interrupted(case: &TestCase) -> CaseResult {
    CaseResult {
        name: case.name.clone(),
        file: case.path.clone(),
        mode: case.scenario.run.mode.to_string(),
        duration_s: 0.0,
        passed: false,
        error: Some("not run: interrupted".to_string()),
        checks: Vec::new(),
        report: None,
        kept: None,
    }
}

/// The scenario as `hil test` runs it: its own instance; on `cpu` with blocking waits when
/// lockstep scenarios share the machine.
pub fn scenario_for_run(case: &TestCase, cpu: Option<usize>) -> Scenario {
    let mut scenario = case.scenario.clone();
    scenario.run.instance = None;
    if let Some(cpu) = cpu {
        if scenario.run.mode == Mode::Lockstep {
            scenario.run.rt.cpu = Some(cpu);
            scenario.run.plant_wait = WaitStrategy::Block;
            scenario.run.controller_wait = ControllerWait::Fixed(WaitStrategy::Block);
            for c in &mut scenario.controllers {
                c.wait = None;
            }
        }
    }
    scenario
}

fn run_case(
    case: &TestCase,
    idx: usize,
    cpu: Option<usize>,
    scratch: &Path,
    options: &TestOptions,
) -> CaseResult {
    let started = Instant::now();
    let scenario = scenario_for_run(case, cpu);
    let record = (case.needs_recording() || options.record_failures.is_some())
        .then(|| scratch.join(format!("case-{idx}.mcap")));
    let run_options = RunOptions {
        timeout_s: options.timeout_s,
        record: record.clone(),
        hil_exe: options.hil_exe.clone(),
        ..RunOptions::benchmark()
    };
    let mut result = CaseResult {
        name: case.name.clone(),
        file: case.path.clone(),
        mode: scenario.run.mode.to_string(),
        duration_s: 0.0,
        passed: false,
        error: None,
        checks: Vec::new(),
        report: None,
        kept: None,
    };
    match launch::run_scenario(&scenario, &run_options) {
        Err(e) => result.error = Some(runtime::describe_error(e.as_ref())),
        Ok(outcome) => {
            result.error = outcome
                .error
                .as_ref()
                .map(|e| runtime::describe_error(e.as_ref()));
            result.report = outcome.report;
        }
    }
    if let Some(report) = &result.report {
        let trace = match (&record, case.needs_recording()) {
            (Some(file), true) => match recording::reader::load(file) {
                Ok(recording) => Some(Trace::from_recording(recording)),
                Err(e) => {
                    result.error.get_or_insert_with(|| {
                        format!(
                            "cannot read the recording: {}",
                            runtime::describe_error(e.as_ref())
                        )
                    });
                    None
                }
            },
            _ => None,
        };
        result.checks = evaluate(case, report, trace.as_ref());
    } else if result.error.is_none() {
        result.error = Some("the run ended without a report".to_string());
    }
    result.passed = result.error.is_none() && result.checks.iter().all(|c| c.passed);
    if let (false, Some(dir), Some(file)) = (result.passed, &options.record_failures, &record) {
        result.kept = keep_failure(case, &scenario, &result, file, dir);
    }
    if let Some(file) = &record {
        let _ = std::fs::remove_file(file);
    }
    result.duration_s = started.elapsed().as_secs_f64();
    result
}

/// Checks every expectation of `case` on a run's `report` (and `trace`, if it recorded),
/// then the implicit one: a run that ends with a fault fails unless an expectation asks
/// for a fault.
pub fn evaluate(case: &TestCase, report: &RunReport, trace: Option<&Trace>) -> Vec<CheckResult> {
    let mut checks: Vec<CheckResult> = case
        .expectations
        .iter()
        .map(|e| match &e.check {
            Check::Numeric(n) => numeric(e, n, case, report, trace),
            Check::Fault { contains } => fault(e, contains, report),
        })
        .collect();
    let expects_fault = case
        .expectations
        .iter()
        .any(|e| matches!(e.check, Check::Fault { .. }));
    if let (Some(f), false) = (&report.fault, expects_fault) {
        checks.push(CheckResult {
            expectation: "no fault (implicit)".to_string(),
            metric: "fault".to_string(),
            target: None,
            measured: None,
            unit: String::new(),
            limit: "none".to_string(),
            passed: false,
            message: format!("the plant ended the run with a fault: {f}"),
            values: Vec::new(),
            steps: Vec::new(),
        });
    }
    checks
}

fn fault(e: &Expectation, contains: &str, report: &RunReport) -> CheckResult {
    let passed = report
        .fault
        .as_deref()
        .is_some_and(|f| f.contains(contains));
    let message = match &report.fault {
        Some(f) if passed => format!("{}: the run ended with the fault {f:?}", e.label),
        Some(f) => format!("{}: the run ended with another fault: {f:?}", e.label),
        None => format!("{}: the run ended without a fault", e.label),
    };
    CheckResult {
        expectation: e.label.clone(),
        metric: "fault".to_string(),
        target: None,
        measured: None,
        unit: String::new(),
        limit: if contains.is_empty() {
            "any fault".to_string()
        } else {
            format!("contains {contains:?}")
        },
        passed,
        message,
        values: Vec::new(),
        steps: Vec::new(),
    }
}

fn numeric(
    e: &Expectation,
    n: &NumericCheck,
    case: &TestCase,
    report: &RunReport,
    trace: Option<&Trace>,
) -> CheckResult {
    let unit = n.metric.unit();
    let with_unit = |v: f64| {
        if unit.is_empty() {
            format_number(v)
        } else {
            format!("{} {unit}", format_number(v))
        }
    };
    let limit = format!("{} {}", n.op.symbol(), with_unit(n.limit));
    let mut values = Vec::new();
    let mut steps = Vec::new();
    for idx in targets(n, &case.channels) {
        let target = case.channels.target_name(n.metric.per(), idx);
        let value = measure(n, idx, report, trace, &case.channels);
        if n.metric.is_step() {
            if let Some(Ok((_, w))) = trace.map(|t| step_of_axis(t, idx, n.window, n)) {
                steps.push(w);
            }
        }
        values.push(match value {
            Ok(v) => TargetResult {
                target,
                value: Some(v),
                error: None,
                passed: n.op.holds(v, n.limit),
            },
            Err(why) => TargetResult {
                target,
                value: None,
                error: Some(why),
                passed: false,
            },
        });
    }
    let passed = !values.is_empty() && values.iter().all(|v| v.passed);
    // Show the failing target (one without a value first), else the one closest to failing.
    let shown = values.iter().find(|v| v.value.is_none()).or_else(|| {
        values
            .iter()
            .filter_map(|v| v.value.map(|x| (v, n.op.margin(x, n.limit))))
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .map(|(v, _)| v)
    });
    let subject = |t: &TargetResult| {
        if t.target.is_empty() || n.target.is_some() {
            e.label.clone()
        } else {
            format!("{} ({})", e.label, t.target)
        }
    };
    let message = match shown {
        Some(t @ TargetResult { value: Some(v), .. }) => format!(
            "{}: measured {}, limit {limit}{}",
            subject(t),
            with_unit(*v),
            if passed { "" } else { ": FAILED" }
        ),
        Some(t) => format!(
            "{}: no value: {}",
            subject(t),
            t.error.as_deref().unwrap_or("unknown")
        ),
        None => format!("{}: nothing to measure", e.label),
    };
    CheckResult {
        expectation: e.label.clone(),
        metric: n.metric.name().to_string(),
        target: shown.map(|t| t.target.clone()).filter(|t| !t.is_empty()),
        measured: shown.and_then(|t| t.value),
        unit: unit.to_string(),
        limit,
        passed,
        message,
        values,
        steps,
    }
}

/// Copies what a failed run recorded into `dir/<name>/`: the recording, its figures, the
/// scenario as it ran and the report. Returns that directory.
fn keep_failure(
    case: &TestCase,
    scenario: &Scenario,
    result: &CaseResult,
    recording: &Path,
    dir: &Path,
) -> Option<PathBuf> {
    let out = dir.join(case.name.replace(['/', '\\'], "-"));
    let _ = std::fs::remove_dir_all(&out);
    std::fs::create_dir_all(&out).ok()?;
    if recording.is_file() {
        let _ = std::fs::copy(recording, out.join("recording.mcap"));
        let _ = plot::plot_recording(recording, &out.join("plots"), "--record-failures");
    }
    let _ = std::fs::write(out.join("scenario.toml"), scenario.to_toml());
    if let Some(report) = &result.report {
        if let Ok(json) = serde_json::to_string_pretty(report) {
            let _ = std::fs::write(out.join("report.json"), json);
        }
    }
    let _ = std::fs::write(
        out.join("failures.txt"),
        result.failure_lines().join("\n") + "\n",
    );
    Some(out)
}
