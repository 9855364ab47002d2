//! `hil soak`: long recorded runs that show memory stays flat and nothing is lost: a
//! lockstep run of many cycles and a realtime run of many minutes, each with a recorder,
//! the resident memory of every process sampled every second.

use std::path::Path;
use std::time::{Duration, Instant};

use anyhow::Context;
use runtime::scenario::Mode;
use serde::Serialize;

use crate::{children_of, cmdline, scenario, Env};

/// `hil soak` arguments.
#[derive(Debug, Clone, clap::Args)]
pub struct SoakArgs {
    /// Cycles of the lockstep run (at 10 kHz); 0 skips it.
    #[arg(long, default_value_t = 10_000_000)]
    pub lockstep_cycles: u64,
    /// Wall-clock seconds of the realtime run (at 1 kHz); 0 skips it.
    #[arg(long, default_value_t = 600)]
    pub realtime_s: u64,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
}

/// Resident memory of one process over a run [MiB].
#[derive(Debug, Clone, Serialize)]
pub struct Memory {
    /// The process (`plant-server`, `controller`, `record`, `hil run`).
    pub process: String,
    /// After the first 10 % of the run.
    pub early_mib: f64,
    /// Largest sample.
    pub peak_mib: f64,
    /// Last sample.
    pub last_mib: f64,
}

/// One soak run.
#[derive(Debug, Clone, Serialize)]
pub struct SoakRow {
    /// `lockstep` or `realtime`.
    pub mode: &'static str,
    /// Cycles the plant ran.
    pub cycles: u64,
    /// Wall-clock time [s].
    pub wall_s: f64,
    /// Messages recorded (all topics).
    pub recorded: u64,
    /// Messages the recorder reported lost (all topics).
    pub lost: u64,
    /// The plant's count of publishes that did not reach every subscriber.
    pub undelivered: u64,
    /// Deadline misses (realtime).
    pub deadline_misses: u64,
    /// Resident memory per process.
    pub memory: Vec<Memory>,
    /// Exit code of `hil run`.
    pub exit: i32,
}

/// The table of `hil soak`.
#[derive(Debug, Clone, Serialize)]
pub struct SoakTable {
    /// One row per run.
    pub rows: Vec<SoakRow>,
}

impl SoakTable {
    /// The table as Markdown.
    pub fn render_markdown(&self) -> String {
        let mut out = String::from(
            "| run | cycles | wall [s] | recorded | lost | undelivered | misses | RSS early / peak / last [MiB] | exit |\n\
             | --- | --- | --- | --- | --- | --- | --- | --- | --- |\n",
        );
        for r in &self.rows {
            let memory: Vec<String> = r
                .memory
                .iter()
                .map(|m| {
                    format!(
                        "{} {:.1} / {:.1} / {:.1}",
                        m.process, m.early_mib, m.peak_mib, m.last_mib
                    )
                })
                .collect();
            out.push_str(&format!(
                "| {} | {} | {:.0} | {} | {} | {} | {} | {} | {} |\n",
                r.mode,
                r.cycles,
                r.wall_s,
                r.recorded,
                r.lost,
                r.undelivered,
                r.deadline_misses,
                memory.join("; "),
                r.exit
            ));
        }
        out
    }
}

/// `hil soak`: runs the two soaks and prints the table; exit code 0 if nothing was lost
/// and both runs completed.
pub fn run_soak(args: &SoakArgs) -> anyhow::Result<i32> {
    let env = Env::new()?;
    let mut rows = Vec::new();
    if args.lockstep_cycles > 0 {
        let rate_hz = 10_000.0;
        let s = scenario(
            Mode::Lockstep,
            rate_hz,
            args.lockstep_cycles as f64 / rate_hz,
        );
        rows.push(soak(&env, "soak-lockstep", &s, Mode::Lockstep)?);
    }
    if args.realtime_s > 0 {
        let s = scenario(Mode::Realtime, 1_000.0, args.realtime_s as f64);
        rows.push(soak(&env, "soak-realtime", &s, Mode::Realtime)?);
    }
    let table = SoakTable { rows };
    runtime::report::print_table(&table, args.json, SoakTable::render_markdown)?;
    // Nothing recorded may be lost, and lockstep (which waits for everyone) may not miss a
    // delivery; a realtime plant counts what a preempted controller missed, as it should.
    let clean = table
        .rows
        .iter()
        .all(|r| r.lost == 0 && r.exit == 0 && (r.mode != "lockstep" || r.undelivered == 0));
    Ok(if clean {
        runtime::process::EXIT_OK
    } else {
        runtime::process::EXIT_ERROR
    })
}

fn soak(
    env: &Env,
    name: &str,
    s: &runtime::scenario::Scenario,
    mode: Mode,
) -> anyhow::Result<SoakRow> {
    let file = env.path(&format!("{name}.mcap"));
    let file_text = file.to_string_lossy().into_owned();
    let started = Instant::now();
    let run = crate::start_run(env, name, s, &["--record", &file_text])?;
    let mut samples: Vec<(Duration, Vec<(String, f64)>)> = Vec::new();
    let mut proc = run;
    let ended = loop {
        if let Some(status) = proc.child.try_wait()? {
            let _ = status;
            break proc.wait(Duration::from_secs(5))?;
        }
        samples.push((started.elapsed(), rss_of_tree(proc.pid())));
        std::thread::sleep(Duration::from_secs(1));
    };
    let report = ended
        .report()
        .with_context(|| format!("{name}: no report: {}", ended.stderr))?;
    let (recorded, lost) = recorder_counts(&file)?;
    let _ = std::fs::remove_file(&file);
    Ok(SoakRow {
        mode: crate::mode_name(mode),
        cycles: report["cycles"].as_u64().unwrap_or(0),
        wall_s: started.elapsed().as_secs_f64(),
        recorded,
        lost,
        undelivered: report["undelivered_messages"].as_u64().unwrap_or(0),
        deadline_misses: report["deadline_misses"].as_u64().unwrap_or(0),
        memory: memory_summary(&samples),
        exit: ended.code.unwrap_or(-1),
    })
}

/// The recorder's counts from the file's metadata: messages recorded and lost.
fn recorder_counts(path: &Path) -> anyhow::Result<(u64, u64)> {
    let extras = recording::reader::read_recording(path, |_, _, _| Ok(()))?;
    let sum = |suffix: &str| -> u64 {
        extras
            .metadata
            .iter()
            .filter(|(k, _)| k.ends_with(suffix))
            .filter_map(|(_, v)| v.parse::<u64>().ok())
            .sum()
    };
    Ok((extras.integrity.messages, sum(".lost")))
}

/// Resident memory of `pid` and its descendants [MiB], named by their role.
fn rss_of_tree(pid: u32) -> Vec<(String, f64)> {
    let mut out = vec![("hil run".to_string(), rss_mib(pid))];
    for child in children_of(pid) {
        let line = cmdline(child);
        let role = ["plant-server", "controller", "record"]
            .into_iter()
            .find(|r| line.split_whitespace().any(|w| w == *r))
            .unwrap_or("other");
        out.push((role.to_string(), rss_mib(child)));
    }
    out
}

fn rss_mib(pid: u32) -> f64 {
    std::fs::read_to_string(format!("/proc/{pid}/status"))
        .ok()
        .and_then(|status| {
            status
                .lines()
                .find(|l| l.starts_with("VmRSS:"))
                .and_then(|l| l.split_whitespace().nth(1))
                .and_then(|kb| kb.parse::<f64>().ok())
        })
        .map_or(0.0, |kb| kb / 1024.0)
}

fn memory_summary(samples: &[(Duration, Vec<(String, f64)>)]) -> Vec<Memory> {
    let mut processes: Vec<String> = Vec::new();
    for (_, s) in samples {
        for (name, _) in s {
            if !processes.contains(name) {
                processes.push(name.clone());
            }
        }
    }
    let early_idx = samples.len() / 10;
    processes
        .into_iter()
        .map(|process| {
            let series: Vec<f64> = samples
                .iter()
                .filter_map(|(_, s)| s.iter().find(|(n, _)| *n == process).map(|(_, v)| *v))
                .filter(|v| *v > 0.0)
                .collect();
            Memory {
                early_mib: series
                    .get(early_idx.min(series.len().saturating_sub(1)))
                    .copied()
                    .unwrap_or(0.0),
                peak_mib: series.iter().copied().fold(0.0, f64::max),
                last_mib: series.last().copied().unwrap_or(0.0),
                process,
            }
        })
        .collect()
}
