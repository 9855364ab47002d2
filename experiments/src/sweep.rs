//! `hil sweep`: many lockstep runs of the seed laws on plants perturbed away from the laws'
//! nominal model, a process pair per CPU at a time, summarised per law (worst and
//! percentile errors), with the measured runs per second.
//!
//! Each run is a real plant-server and controller pair started by `launch::run_scenario`;
//! the plant is a [`Perturbation`] of the seed's parameters (a parameter file), the laws
//! design from the seed's parameters (`[nominal]`). Perturbations come from a grid over the
//! ranges or from seeded uniform draws. Worker `w` pins its pair to CPU `w` (both processes
//! wait by blocking, so they share the core without spinning against each other).
//!
//! ```no_run
//! let config = experiments::sweep::SweepConfig::default();
//! let summary = experiments::sweep::run_sweep(&config).unwrap();
//! println!("{}", summary.render_markdown());
//! ```

use std::path::PathBuf;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;
use std::time::Instant;

use launch::{run_scenario, RunOptions};
use rand::{Rng, SeedableRng};
use runtime::scenario::{Mode, Scenario};
use runtime::wait::WaitStrategy;
use serde::Serialize;

use crate::perturb::{scratch_dir, Perturbation};

/// A closed range of one perturbation factor (or the friction in newtons).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Range {
    /// Lower end.
    pub low: f64,
    /// Upper end.
    pub high: f64,
}

impl Range {
    /// `low:high` or a single value.
    pub fn parse(text: &str) -> Result<Self, SweepError> {
        let bad = || SweepError::BadRange(text.to_string());
        let (low, high) = match text.split_once(':') {
            Some((low, high)) => (
                low.trim().parse().map_err(|_| bad())?,
                high.trim().parse().map_err(|_| bad())?,
            ),
            None => {
                let value: f64 = text.trim().parse().map_err(|_| bad())?;
                (value, value)
            }
        };
        if !(f64::is_finite(low) && f64::is_finite(high) && low <= high && low >= 0.0) {
            return Err(bad());
        }
        Ok(Self { low, high })
    }

    /// `levels` evenly spaced values from `low` to `high` (one value if they are equal).
    fn grid(&self, levels: usize) -> Vec<f64> {
        if self.low == self.high || levels < 2 {
            return vec![0.5 * (self.low + self.high)];
        }
        (0..levels)
            .map(|idx| self.low + (self.high - self.low) * idx as f64 / (levels - 1) as f64)
            .collect()
    }
}

/// How the perturbations are chosen.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Sampling {
    /// Every combination of `levels` values per range.
    Grid {
        /// Values per range.
        levels: usize,
    },
    /// `n` uniform draws from the ranges with a seeded generator (ChaCha8).
    Random {
        /// Number of perturbations.
        n: usize,
        /// Generator seed.
        seed: u64,
    },
}

/// What `hil sweep` runs.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SweepConfig {
    /// Plant model: `gantry6` (seed 000's step (34), `l1 = 0.2 m`) or `hgantry12` (seed
    /// 002's jerk-limited `x +0.2 m` move).
    pub model: String,
    /// Laws, each `name` or `name+integral`; empty: the model's seed laws.
    pub laws: Vec<String>,
    /// Perturbation choice.
    pub sampling: Sampling,
    /// Factor on the masses.
    pub mass: Range,
    /// Factor on the force constants.
    pub force_constant: Range,
    /// Factor on the resistances.
    pub resistance: Range,
    /// Coulomb friction per mover \[N\].
    pub friction_n: Range,
    /// Simulated length of each run \[s\].
    pub duration_s: f64,
    /// Cycle rate \[Hz\].
    pub rate_hz: f64,
    /// Concurrent process pairs; 0: one per CPU.
    pub workers: usize,
    /// Show a progress bar on stderr when it is a terminal.
    pub progress: bool,
}

impl Default for SweepConfig {
    /// Seed 000's gantry, its laws, a 3-level grid over mass 0.8-1.2, k_t 0.95-1.05,
    /// R 0.8-1.2 and 0-5 N of friction (81 plants).
    fn default() -> Self {
        Self {
            model: "gantry6".to_string(),
            laws: Vec::new(),
            sampling: Sampling::Grid { levels: 3 },
            mass: Range {
                low: 0.8,
                high: 1.2,
            },
            force_constant: Range {
                low: 0.95,
                high: 1.05,
            },
            resistance: Range {
                low: 0.8,
                high: 1.2,
            },
            friction_n: Range {
                low: 0.0,
                high: 5.0,
            },
            duration_s: 3.0,
            rate_hz: 10_000.0,
            workers: 0,
            progress: true,
        }
    }
}

/// Why a sweep could not run.
#[derive(Debug, thiserror::Error)]
pub enum SweepError {
    /// A range is not `low:high` with `0 <= low <= high`.
    #[error("range {0:?} must be LOW:HIGH or a single value, finite, 0 <= LOW <= HIGH")]
    BadRange(String),
    /// The model has no sweep scenario.
    #[error("model {0:?} cannot be swept (gantry6 or hgantry12)")]
    UnknownModel(String),
    /// The sweep would make no run.
    #[error("the sweep has no run (no law or no perturbation)")]
    Empty,
    /// A law spec is not a law of the model.
    #[error("law {0:?}")]
    Law(String, #[source] BoxError),
    /// Building or running a scenario failed.
    #[error("{what}")]
    Run {
        /// Which run.
        what: String,
        /// Why.
        #[source]
        source: BoxError,
    },
}

/// The cause of a [`SweepError`].
pub type BoxError = Box<dyn std::error::Error + Send + Sync>;

/// One run of a sweep.
#[derive(Debug, Clone, Serialize)]
pub struct SweepRun {
    /// Law spec.
    pub law: String,
    /// The plant.
    pub perturbation: Perturbation,
    /// RMS tracking error, the largest over the encoder axes \[mm\] (the max would be the
    /// step itself for seed 000's step command).
    pub rms_tracking_error_mm: f64,
    /// Max |y1 - y2| \[mm\].
    pub max_sync_error_mm: f64,
    /// The plant's fault, if it ended the run early (diverged).
    pub fault: Option<String>,
}

/// Per-law statistics over the runs (percentiles by nearest rank).
#[derive(Debug, Clone, Serialize)]
pub struct SweepLawSummary {
    /// Law spec.
    pub law: String,
    /// Runs.
    pub n_runs: usize,
    /// Runs that ended with a plant fault.
    pub n_faults: usize,
    /// Median, 90th percentile and worst of the RMS tracking error \[mm\].
    pub rms_tracking_error_mm: [f64; 3],
    /// Median, 90th percentile and worst of max |y1 - y2| \[mm\].
    pub sync_error_mm: [f64; 3],
    /// The perturbation of the worst max |y1 - y2|.
    pub worst: Option<Perturbation>,
}

/// A finished sweep.
#[derive(Debug, Clone, Serialize)]
pub struct SweepSummary {
    /// What ran.
    pub config: SweepConfig,
    /// Process pairs run at once.
    pub workers: usize,
    /// Every run.
    pub runs: Vec<SweepRun>,
    /// Per law.
    pub laws: Vec<SweepLawSummary>,
    /// Wall time of the whole sweep \[s\].
    pub wall_s: f64,
    /// Measured runs per second.
    pub runs_per_s: f64,
}

/// The laws of `model` swept when none are named.
fn default_laws(model: &str) -> Vec<String> {
    let laws: &[&str] = match model {
        "hgantry12" => &["flatness", "flatness+integral"],
        _ => &["gslqr", "gslqr+integral", "thrust-allocation", "gslqr-ff"],
    };
    laws.iter().map(|law| law.to_string()).collect()
}

/// The scenario of one run (without the perturbation).
fn base_scenario(config: &SweepConfig, law: &str) -> Result<Scenario, SweepError> {
    let (name, integral) = match law.strip_suffix("+integral") {
        Some(name) => (name, true),
        None => (law, false),
    };
    let text = match config.model.as_str() {
        "gantry6" => {
            let integral = if integral {
                "integral_weight = 4898.0\n"
            } else {
                ""
            };
            format!(
                "[plant]\nmodel = \"gantry6\"\nload_position_m = 0.2\ncurrent_noise_a = 0.002\n\n\
                 [reference]\nkind = \"step34\"\n\n\
                 [[controller]]\nid = 1\nlaw = \"{name}\"\ndrives = [0, 1]\n{integral}"
            )
        }
        "hgantry12" => {
            let integral = if integral { "integral = true\n" } else { "" };
            format!(
                "[plant]\nmodel = \"hgantry12\"\ncurrent_noise_a = 0.002\n\n\
                 [reference]\nkind = \"jerk-limited\"\ndistance = [0.2, 0.2, 0.0]\nstart_s = 0.1\n\
                 max_velocity_m_s = 0.5\nmax_acceleration_m_s2 = 5.0\nmax_jerk_m_s3 = 100.0\n\n\
                 [[controller]]\nid = 1\nlaw = \"{name}\"\ndrives = [0, 1, 2]\n{integral}"
            )
        }
        other => return Err(SweepError::UnknownModel(other.to_string())),
    };
    let run = format!(
        "[run]\nmode = \"lockstep\"\nrate_hz = {:?}\nduration_s = {:?}\nseed = 1\n\
         plant_wait = \"block\"\ncontroller_wait = \"block\"\nrt = {{ pin = false }}\n\n",
        config.rate_hz, config.duration_s
    );
    let scenario = Scenario::parse(&format!("{run}{text}"), "sweep scenario")
        .map_err(|e| SweepError::Law(law.to_string(), e.into()))?;
    // The laws are checked now, not in the middle of the sweep.
    controllers::process::build_for_scenario(&scenario, 0)
        .map_err(|e| SweepError::Law(law.to_string(), e.into()))?;
    Ok(scenario)
}

/// The perturbations of a config.
pub fn perturbations(config: &SweepConfig) -> Vec<Perturbation> {
    match config.sampling {
        Sampling::Grid { levels } => {
            let mut out = Vec::new();
            for mass in config.mass.grid(levels) {
                for force_constant in config.force_constant.grid(levels) {
                    for resistance in config.resistance.grid(levels) {
                        for friction_n in config.friction_n.grid(levels) {
                            out.push(Perturbation {
                                mass,
                                force_constant,
                                resistance,
                                friction_n,
                            });
                        }
                    }
                }
            }
            out
        }
        Sampling::Random { n, seed } => {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
            let mut draw = |range: Range| {
                if range.low == range.high {
                    range.low
                } else {
                    rng.gen_range(range.low..=range.high)
                }
            };
            (0..n)
                .map(|_| Perturbation {
                    mass: draw(config.mass),
                    force_constant: draw(config.force_constant),
                    resistance: draw(config.resistance),
                    friction_n: draw(config.friction_n),
                })
                .collect()
        }
    }
}

/// Runs the sweep: every law on every perturbation.
pub fn run_sweep(config: &SweepConfig) -> Result<SweepSummary, SweepError> {
    let laws = if config.laws.is_empty() {
        default_laws(&config.model)
    } else {
        config.laws.clone()
    };
    let scenarios = laws
        .iter()
        .map(|law| base_scenario(config, law))
        .collect::<Result<Vec<_>, _>>()?;
    let plants = perturbations(config);
    let jobs: Vec<(usize, Perturbation)> = (0..laws.len())
        .flat_map(|law_idx| plants.iter().map(move |p| (law_idx, *p)))
        .collect();
    if jobs.is_empty() {
        return Err(SweepError::Empty);
    }
    let n_cpus = runtime::clock::online_cpus().max(1);
    let workers = if config.workers == 0 {
        n_cpus
    } else {
        config.workers
    }
    .min(jobs.len());
    let dir = scratch_dir("sweep");
    let bar = if config.progress {
        indicatif::ProgressBar::new(jobs.len() as u64)
    } else {
        indicatif::ProgressBar::hidden()
    };
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{bar:30} {pos}/{len} runs {per_sec} eta {eta} {msg}",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let next_job = AtomicUsize::new(0);
    let results: Mutex<Vec<Option<Result<SweepRun, SweepError>>>> =
        Mutex::new((0..jobs.len()).map(|_| None).collect());
    let started = Instant::now();
    std::thread::scope(|scope| {
        for worker_idx in 0..workers {
            let (jobs, scenarios, laws, dir, bar) = (&jobs, &scenarios, &laws, &dir, &bar);
            let (next_job, results) = (&next_job, &results);
            scope.spawn(move || loop {
                let job_idx = next_job.fetch_add(1, Ordering::Relaxed);
                let Some(&(law_idx, perturbation)) = jobs.get(job_idx) else {
                    return;
                };
                let outcome = run_one(
                    &scenarios[law_idx],
                    &laws[law_idx],
                    perturbation,
                    dir,
                    job_idx,
                    worker_idx % n_cpus,
                );
                if let Ok(mut slots) = results.lock() {
                    slots[job_idx] = Some(outcome);
                }
                bar.inc(1);
            });
        }
    });
    bar.finish_and_clear();
    let wall_s = started.elapsed().as_secs_f64();
    let _ = std::fs::remove_dir_all(&dir);
    let mut runs = Vec::with_capacity(jobs.len());
    for slot in results.into_inner().unwrap_or_default() {
        match slot {
            Some(Ok(run)) => runs.push(run),
            Some(Err(e)) => return Err(e),
            None => return Err(SweepError::Empty),
        }
    }
    let summaries = laws
        .iter()
        .map(|law| summarise(law, runs.iter().filter(|r| &r.law == law)))
        .collect();
    Ok(SweepSummary {
        config: config.clone(),
        workers,
        runs_per_s: jobs.len() as f64 / wall_s,
        runs,
        laws: summaries,
        wall_s,
    })
}

fn run_one(
    base: &Scenario,
    law: &str,
    perturbation: Perturbation,
    dir: &std::path::Path,
    job_idx: usize,
    cpu: usize,
) -> Result<SweepRun, SweepError> {
    let what = || format!("sweep run {job_idx}: {law} on {}", perturbation.describe());
    let mut scenario = base.clone();
    scenario.run.mode = Mode::Lockstep;
    scenario.run.instance = Some(format!("sweep-{}-{job_idx}", std::process::id()));
    scenario.run.plant_wait = WaitStrategy::Block;
    scenario.run.rt.cpu = Some(cpu);
    let dir: PathBuf = dir.join(format!("job-{job_idx}"));
    perturbation
        .apply(&mut scenario, &dir, "plant")
        .map_err(|source| SweepError::Run {
            what: what(),
            source: source.into(),
        })?;
    let outcome =
        run_scenario(&scenario, &RunOptions::benchmark()).map_err(|source| SweepError::Run {
            what: what(),
            source: source.into(),
        })?;
    let r = outcome.into_report().map_err(|source| SweepError::Run {
        what: what(),
        source: source.into(),
    })?;
    let rms_tracking_m = r
        .rms_tracking_error_m
        .iter()
        .flatten()
        .fold(0.0_f64, |worst, e| worst.max(*e));
    Ok(SweepRun {
        law: law.to_string(),
        perturbation,
        rms_tracking_error_mm: rms_tracking_m * 1e3,
        max_sync_error_mm: r.max_sync_error_mm.unwrap_or(f64::NAN),
        fault: r.fault,
    })
}

/// Nearest-rank percentile `p` (0..=1) of sorted values.
fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let rank = ((p * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len());
    sorted[rank - 1]
}

fn summarise<'a>(law: &str, runs: impl Iterator<Item = &'a SweepRun>) -> SweepLawSummary {
    let runs: Vec<&SweepRun> = runs.collect();
    let stats = |values: Vec<f64>| {
        let mut sorted: Vec<f64> = values.into_iter().filter(|v| !v.is_nan()).collect();
        sorted.sort_by(f64::total_cmp);
        [
            percentile(&sorted, 0.5),
            percentile(&sorted, 0.9),
            sorted.last().copied().unwrap_or(f64::NAN),
        ]
    };
    let worst = runs
        .iter()
        .max_by(|a, b| a.max_sync_error_mm.total_cmp(&b.max_sync_error_mm))
        .map(|r| r.perturbation);
    SweepLawSummary {
        law: law.to_string(),
        n_runs: runs.len(),
        n_faults: runs.iter().filter(|r| r.fault.is_some()).count(),
        rms_tracking_error_mm: stats(runs.iter().map(|r| r.rms_tracking_error_mm).collect()),
        sync_error_mm: stats(runs.iter().map(|r| r.max_sync_error_mm).collect()),
        worst,
    }
}

impl SweepSummary {
    /// The summary table.
    pub fn render_markdown(&self) -> String {
        let mut out = format!(
            "sweep: {} runs on {} ({} plants x {} laws), {} process pairs at a time: {:.1} s, \
             {:.2} runs/s\n\n",
            self.runs.len(),
            self.config.model,
            self.runs.len() / self.laws.len().max(1),
            self.laws.len(),
            self.workers,
            self.wall_s,
            self.runs_per_s
        );
        out.push_str(
            "| law | runs | faults | rms tracking error p50 / p90 / worst [mm] | max \\|y1 - y2\\| p50 / p90 / worst [mm] | plant of the worst \\|y1 - y2\\| |\n",
        );
        out.push_str("| --- | --- | --- | --- | --- | --- |\n");
        for law in &self.laws {
            let t = law.rms_tracking_error_mm;
            let s = law.sync_error_mm;
            out.push_str(&format!(
                "| {} | {} | {} | {:.4} / {:.4} / {:.4} | {:.4} / {:.4} / {:.4} | {} |\n",
                law.law,
                law.n_runs,
                law.n_faults,
                t[0],
                t[1],
                t[2],
                s[0],
                s[1],
                s[2],
                law.worst.map_or("-".to_string(), |p| p.describe())
            ));
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_grid_has_every_combination_and_random_draws_are_seeded_and_in_range() {
        let config = SweepConfig {
            sampling: Sampling::Grid { levels: 2 },
            friction_n: Range {
                low: 5.0,
                high: 5.0,
            },
            ..SweepConfig::default()
        };
        let grid = perturbations(&config);
        assert_eq!(grid.len(), 8);
        assert!(grid.iter().all(|p| p.friction_n == 5.0));
        assert!(grid.iter().any(|p| p.mass == 0.8) && grid.iter().any(|p| p.mass == 1.2));
        let random = SweepConfig {
            sampling: Sampling::Random { n: 20, seed: 3 },
            ..SweepConfig::default()
        };
        let draws = perturbations(&random);
        assert_eq!(draws, perturbations(&random));
        assert!(draws
            .iter()
            .all(|p| (0.8..=1.2).contains(&p.mass) && (0.0..=5.0).contains(&p.friction_n)));
    }

    #[test]
    fn percentiles_are_nearest_rank_and_ranges_parse() {
        let sorted = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0, 10.0];
        assert_eq!(percentile(&sorted, 0.5), 5.0);
        assert_eq!(percentile(&sorted, 0.9), 9.0);
        assert_eq!(percentile(&sorted, 1.0), 10.0);
        assert_eq!(
            Range::parse("0.8:1.2").unwrap(),
            Range {
                low: 0.8,
                high: 1.2
            }
        );
        assert_eq!(
            Range::parse("5").unwrap(),
            Range {
                low: 5.0,
                high: 5.0
            }
        );
        assert!(Range::parse("1.2:0.8").is_err());
        assert!(Range::parse("x").is_err());
    }

    #[test]
    fn an_unknown_law_or_model_is_refused_before_any_run() {
        let config = SweepConfig {
            laws: vec!["gslqr-typo".to_string()],
            ..SweepConfig::default()
        };
        assert!(matches!(run_sweep(&config), Err(SweepError::Law(..))));
        let config = SweepConfig {
            model: "stage3".to_string(),
            ..SweepConfig::default()
        };
        assert!(matches!(
            run_sweep(&config),
            Err(SweepError::UnknownModel(_))
        ));
    }
}
