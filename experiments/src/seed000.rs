//! Seed 000 (dual-drive gantry, GSLQR, thrust allocation, force feed-forward): Tables 2 and 3,
//! our runs next to the paper's values.

use anyhow::Context;
use controllers::gslqr::{design_gslqr, GslqrOptions, SEED_Q_DIAG, SEED_R};
use controllers::gslqr_ff::{
    CouplingModel, FfAcceleration, FfConversion, FfOptions, GslqrFf, SEED_FF_GAIN,
};
use launch::{run_scenario, RunOptions};
use models::gantry6::Gantry6Params;
use runtime::scenario::{Mode, Scenario};
use serde::Serialize;

use crate::in_process::run_law_in_process;
use crate::perturb::{scratch_dir, Perturbation};

/// One row of the seed 000 table.
#[derive(Debug, Clone, Serialize)]
pub struct Seed000Row {
    /// `near_y1` or `near_y2`.
    pub load: &'static str,
    /// Distance of the load centroid from Y1 \[m\].
    pub l1_m: f64,
    /// `nominal` (the plant is Table 1) or `mismatch` ([`Perturbation::MISMATCH`]; the law
    /// still designs from Table 1).
    pub case: &'static str,
    /// Law, with its option (`gslqr + integral`).
    pub law: &'static str,
    /// The paper's Algo number (1, 2, 3) for the laws it compares; `None` for ours.
    pub paper_algo: Option<u8>,
    /// The paper's max |y1 - y2| (Table 2 or 3) \[mm\].
    pub paper_max_sync_error_mm: Option<f64>,
    /// Ours: max |y1 - y2| over the step experiment \[mm\].
    pub max_sync_error_mm: f64,
    /// Ours minus the paper's \[mm\].
    pub difference_mm: Option<f64>,
    /// Why ours differs, when it differs by more than 10 %.
    pub reason: Option<&'static str>,
    /// Max tracking error of Y1 and Y2 \[mm\].
    pub max_tracking_error_mm: [f64; 2],
    /// Cycles in which the plant limited a voltage to its dq circle.
    pub saturated_cycles: u64,
}

/// The reduction of the proposed law's max |y1 - y2| against a baseline, ours and the
/// paper's (seed 000, Section 3: "about 70 % and 60 %").
#[derive(Debug, Clone, Serialize)]
pub struct Seed000Reduction {
    /// `near_y1` or `near_y2`.
    pub load: &'static str,
    /// The baseline (`gslqr` or `thrust-allocation`).
    pub against: &'static str,
    /// `1 - proposed / baseline`, ours.
    pub ours: f64,
    /// The same from Tables 2 and 3.
    pub paper: f64,
}

/// The feed-forward voltage of `gslqr-ff` measured in-process (same cycle, sensors and
/// noise as the process runs): how noisy the acceleration estimate makes it.
#[derive(Debug, Clone, Serialize)]
pub struct Seed000FeedForward {
    /// Acceleration source (`observer, 100 Hz` or `model`).
    pub acceleration: &'static str,
    /// RMS of `u_ff` at standstill, 2.5-3.0 s (after the step back has settled) \[V\].
    pub standstill_rms_v: [f64; 2],
    /// Peak `|u_ff|` over the run \[V\].
    pub peak_v: [f64; 2],
    /// Max |y1 - y2| of this in-process run \[mm\].
    pub max_sync_error_mm: f64,
}

/// The seed 000 table.
#[derive(Debug, Clone, Serialize)]
pub struct Seed000Table {
    /// Experiment description.
    pub experiment: &'static str,
    /// Rows: per load position and law.
    pub rows: Vec<Seed000Row>,
    /// The proposed law's reductions against both baselines.
    pub reductions: Vec<Seed000Reduction>,
    /// The feed-forward's noise, near Y1.
    pub feedforward: Vec<Seed000FeedForward>,
    /// Diagnostic: max |y1 - y2| \[mm\] of GSLQR + 0.13 f_bc on the linear model fed the true
    /// state and the true accelerations, sampled at 100 kHz, per load (`near_y1`,
    /// `near_y2`): what the law as printed gives without any estimator or sensor.
    pub ideal_feedforward_sync_mm: Vec<(&'static str, f64)>,
}

/// GSLQR + `0.13 f_bc` (paper form) on seed 000's linear model with the true state and the
/// true accelerations `y'' = rows 3-4 of (A x)`, at 100 kHz with 4 RK4 substeps, for the
/// step (34); returns max |y1 - y2| \[m\]. Not a law a controller could run (it reads the
/// plant): a diagnostic of how far the law as printed can go.
fn ideal_feedforward_sync_m(l1_m: f64) -> anyhow::Result<f64> {
    use controllers::reference::{ReferenceConfig, ReferencePoint};
    use nalgebra::{SVector, Vector2};
    let params = Gantry6Params::table1();
    let (a, b) = models::gantry6::linear_matrices(&params, l1_m);
    let k = design_gslqr(&params, l1_m, SEED_Q_DIAG, SEED_R)?;
    let coupling = CouplingModel::new(&params, l1_m);
    let table: toml::Table = toml::from_str("kind = \"step34\"")?;
    let reference = ReferenceConfig::from_table(&table)?.build()?;
    let period_s: f64 = 1e-5;
    let mut x = SVector::<f64, 6>::zeros();
    let mut point = ReferencePoint::default();
    let mut max_sync_m = 0.0f64;
    for step_idx in 0..(3.0 / period_s).round() as usize {
        reference.evaluate(step_idx as f64 * period_s, &mut point);
        let yd_m = point.position_m[0];
        let eps = [x[0] - yd_m, x[1] - yd_m, x[2], x[3], x[4], x[5]];
        let mut u = Vector2::<f64>::zeros();
        for drive_idx in 0..2 {
            u[drive_idx] = -(0..6).map(|j| k[(drive_idx, j)] * eps[j]).sum::<f64>();
        }
        // The inputs do not enter y'' (B acts on the currents only).
        let x_dot = a * x;
        let f_bc = coupling.coupling_forces_n([x[0], x[1]], [x_dot[2], x_dot[3]]);
        u[0] += SEED_FF_GAIN * f_bc[0];
        u[1] += SEED_FF_GAIN * f_bc[1];
        x = models::rk4::rk4_substeps(&x, 0.0, period_s, 4, |_t, x| a * x + b * u);
        max_sync_m = max_sync_m.max((x[0] - x[1]).abs());
    }
    Ok(max_sync_m)
}

/// Laws compared in seed 000, Tables 2 and 3 (Algo (1), (2), (3)), then our variants:
/// `(label, law, extra parameters)`.
pub const SEED000_LAWS: [(&str, &str, &str); 6] = [
    ("gslqr", "gslqr", ""),
    ("thrust-allocation", "thrust-allocation", ""),
    ("gslqr-ff", "gslqr-ff", ""),
    ("gslqr-ff-physical", "gslqr-ff-physical", ""),
    ("thrust-allocation-pid", "thrust-allocation-pid", ""),
    ("gslqr + integral", "gslqr", "integral_weight = 4898.0"),
];

/// The laws run again on the mismatched plant.
const MISMATCH_LAWS: [&str; 4] = ["gslqr", "gslqr + integral", "thrust-allocation", "gslqr-ff"];

/// Tables 2 (near Y1) and 3 (near Y2): max |y1 - y2| \[mm\] of Algo (1), (2), (3).
const PAPER_MAX_SYNC_MM: [(&str, f64, [f64; 3]); 2] = [
    ("near_y1", 0.2, [0.76, 0.54, 0.22]),
    ("near_y2", 0.5, [0.39, 0.26, 0.11]),
];

/// The one-line reason of a difference from the paper, per law.
fn reason(law: &str) -> &'static str {
    match law {
        "gslqr" => {
            "the paper's simulation setup (solver, sampling, velocity source) is not stated; \
             ours samples at 10 kHz, 0.1 um encoders, 300 Hz velocity observers"
        }
        "thrust-allocation" => {
            "ref. [1]'s ARC loop is not given; the paper's ratio applied to GSLQR's total \
             voltage leaves no differential feedback, only K_alpha holds the beam"
        }
        "gslqr-ff" => {
            "not our estimate of y'': fed the true state and accelerations at 100 kHz the law \
             gives the same (diagnostic below); the paper's setup is not published in more \
             detail"
        }
        _ => "not in the paper",
    }
}

fn scenario_for(rate_hz: f64, l1_m: f64, law: &str, extra: &str) -> anyhow::Result<Scenario> {
    let mut scenario = Scenario::default_scenario();
    scenario.run.mode = Mode::Lockstep;
    scenario.run.rate_hz = rate_hz;
    scenario.run.duration_s = 3.0;
    scenario.plant.load_position_m = Some(l1_m);
    let c = &mut scenario.controllers[0];
    c.law = law.to_string();
    if law == "thrust-allocation-pid" {
        c.params = toml::Table::new();
    }
    if law.starts_with("gslqr-ff") {
        c.params
            .insert("ff_gain".into(), toml::Value::Float(SEED_FF_GAIN));
    }
    let extra: toml::Table = toml::from_str(extra).context("seed000 law parameters")?;
    c.params.extend(extra);
    scenario
        .validate("seed000 experiment")
        .context("seed000 experiment scenario")?;
    Ok(scenario)
}

/// The in-process feed-forward measurement near Y1 for one acceleration source.
fn feedforward_noise(
    rate_hz: f64,
    acceleration: FfAcceleration,
    name: &'static str,
) -> anyhow::Result<Seed000FeedForward> {
    let l1_m = 0.2;
    let scenario = scenario_for(rate_hz, l1_m, "gslqr-ff", "")?;
    let params = Gantry6Params::table1();
    let k = design_gslqr(&params, l1_m, SEED_Q_DIAG, SEED_R)?;
    let mut law = GslqrFf::new(
        k,
        GslqrOptions::default(),
        CouplingModel::new(&params, l1_m),
        FfOptions {
            gain: SEED_FF_GAIN,
            conversion: FfConversion::Paper,
            acceleration,
            observer_bandwidth_hz: controllers::gslqr_ff::DEFAULT_FF_OBSERVER_BANDWIDTH_HZ,
        },
    );
    let mut sum_sq = [0.0; 2];
    let mut n_standstill = 0u32;
    let mut peak_v = [0.0f64; 2];
    let mut max_sync_m = 0.0f64;
    run_law_in_process(&scenario, &mut law, |view| {
        let u_ff = view.law.last_feedforward_v();
        let state = view.plant.state();
        max_sync_m = max_sync_m.max((state[0] - state[1]).abs());
        for drive_idx in 0..2 {
            peak_v[drive_idx] = peak_v[drive_idx].max(u_ff[drive_idx].abs());
            if view.time_s >= 2.5 {
                sum_sq[drive_idx] += u_ff[drive_idx] * u_ff[drive_idx];
            }
        }
        if view.time_s >= 2.5 {
            n_standstill += 1;
        }
    })?;
    let n = f64::from(n_standstill.max(1));
    Ok(Seed000FeedForward {
        acceleration: name,
        standstill_rms_v: [(sum_sq[0] / n).sqrt(), (sum_sq[1] / n).sqrt()],
        peak_v,
        max_sync_error_mm: max_sync_m * 1e3,
    })
}

/// Seed 000, Section 3: step command (34) on gantry6, load near Y1 (l1 = 0.2 m) and near Y2
/// (l1 = 0.5 m), Q = diag(500, 500, 1, 1, 0.1, 0.1), R = 0.02, FF gain 0.13.
pub fn seed000(rate_hz: f64) -> anyhow::Result<Seed000Table> {
    let mut rows = Vec::new();
    let mut reductions = Vec::new();
    let dir = scratch_dir("seed000");
    for (load, l1_m, paper) in PAPER_MAX_SYNC_MM {
        let mut ours_by_algo = [f64::NAN; 3];
        let runs = SEED000_LAWS
            .iter()
            .map(|entry| ("nominal", Perturbation::NONE, entry))
            .chain(
                SEED000_LAWS
                    .iter()
                    .filter(|(label, ..)| MISMATCH_LAWS.contains(label))
                    .map(|entry| ("mismatch", Perturbation::MISMATCH, entry)),
            );
        for (case, perturbation, &(label, law, extra)) in runs {
            let mut scenario = scenario_for(rate_hz, l1_m, law, extra)?;
            perturbation.apply(&mut scenario, &dir, load)?;
            let outcome = run_scenario(&scenario, &RunOptions::default())
                .with_context(|| format!("seed000 run: {label}, load {load}, {case}"))?;
            let r = outcome.into_report()?;
            let ours = r.max_sync_error_mm.unwrap_or(f64::NAN);
            let paper_algo = SEED000_LAWS[..3]
                .iter()
                .position(|(name, ..)| *name == label && case == "nominal")
                .map(|idx| idx as u8 + 1);
            let paper_mm = paper_algo.map(|algo| paper[usize::from(algo) - 1]);
            if let Some(algo) = paper_algo {
                ours_by_algo[usize::from(algo) - 1] = ours;
            }
            let differs = paper_mm.is_some_and(|p| ((ours - p) / p).abs() > 0.1);
            rows.push(Seed000Row {
                load,
                l1_m,
                case,
                law: label,
                paper_algo,
                paper_max_sync_error_mm: paper_mm,
                max_sync_error_mm: ours,
                difference_mm: paper_mm.map(|p| ours - p),
                reason: differs.then(|| reason(label)),
                max_tracking_error_mm: [
                    r.max_tracking_error_m[0].unwrap_or(f64::NAN) * 1e3,
                    r.max_tracking_error_m[1].unwrap_or(f64::NAN) * 1e3,
                ],
                saturated_cycles: r.saturated_cycles,
            });
        }
        for (against, idx) in [("gslqr", 0), ("thrust-allocation", 1)] {
            reductions.push(Seed000Reduction {
                load,
                against,
                ours: 1.0 - ours_by_algo[2] / ours_by_algo[idx],
                paper: 1.0 - paper[2] / paper[idx],
            });
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
    let feedforward = vec![
        feedforward_noise(rate_hz, FfAcceleration::Observer, "observer, 100 Hz")?,
        feedforward_noise(rate_hz, FfAcceleration::Model, "model")?,
    ];
    let ideal_feedforward_sync_mm = vec![
        ("near_y1", ideal_feedforward_sync_m(0.2)? * 1e3),
        ("near_y2", ideal_feedforward_sync_m(0.5)? * 1e3),
    ];
    Ok(Seed000Table {
        ideal_feedforward_sync_mm,
        experiment: "seed 000: step command (34) on gantry6, 10 kHz lockstep, Table 1, \
                     Q = diag(500, 500, 1, 1, 0.1, 0.1), R = 0.02, FF gain 0.13; mismatch: the \
                     plant with mass x1.2, k_t x0.95, R x1.2 and 5 N Coulomb friction per rail, \
                     the laws on Table 1",
        rows,
        reductions,
        feedforward,
    })
}

fn cell(value: Option<f64>, decimals: usize) -> String {
    value.map_or("-".to_string(), |v| format!("{v:.decimals$}"))
}

impl Seed000Table {
    /// Markdown tables as in the README.
    pub fn render_markdown(&self) -> String {
        let mut out = format!("{}\n\n", self.experiment);
        out.push_str(
            "| load | l1 [m] | plant | law | paper max \\|y1 - y2\\| [mm] | ours [mm] | ours - paper [mm] | max tracking error Y1 / Y2 [mm] | why ours differs |\n",
        );
        out.push_str("| --- | --- | --- | --- | --- | --- | --- | --- | --- |\n");
        for r in &self.rows {
            let law = match r.paper_algo {
                Some(algo) => format!("{} (Algo ({algo}))", r.law),
                None => r.law.to_string(),
            };
            out.push_str(&format!(
                "| {} | {} | {} | {} | {} | {:.3} | {} | {:.2} / {:.2} | {} |\n",
                r.load,
                r.l1_m,
                r.case,
                law,
                cell(r.paper_max_sync_error_mm, 2),
                r.max_sync_error_mm,
                cell(r.difference_mm, 3),
                r.max_tracking_error_mm[0],
                r.max_tracking_error_mm[1],
                r.reason.unwrap_or("-"),
            ));
        }
        out.push_str(
            "\nReduction of max |y1 - y2| by the proposed law (gslqr-ff), 1 - proposed / baseline \
             (the paper: \"about 70 % and 60 %\")\n\n",
        );
        out.push_str("| load | against | paper | ours |\n| --- | --- | --- | --- |\n");
        for r in &self.reductions {
            out.push_str(&format!(
                "| {} | {} | {:.0} % | {:.0} % |\n",
                r.load,
                r.against,
                100.0 * r.paper,
                100.0 * r.ours
            ));
        }
        out.push_str(
            "\nFeed-forward voltage of gslqr-ff (paper form, 0.13 V/N), near Y1, in-process with the \
             plant-server's cycle and sensors\n\n",
        );
        out.push_str(
            "| accelerations from | u_ff rms at standstill Y1 / Y2 [V] | peak \\|u_ff\\| Y1 / Y2 [V] | max \\|y1 - y2\\| [mm] |\n| --- | --- | --- | --- |\n",
        );
        for f in &self.feedforward {
            out.push_str(&format!(
                "| {} | {:.3} / {:.3} | {:.2} / {:.2} | {:.3} |\n",
                f.acceleration,
                f.standstill_rms_v[0],
                f.standstill_rms_v[1],
                f.peak_v[0],
                f.peak_v[1],
                f.max_sync_error_mm
            ));
        }
        out.push_str(
            "\nDiagnostic: gslqr-ff as printed (eq. (30) + 0.13 V/N x f_bc) on the linear model fed \
             the true state and true accelerations, 100 kHz, no sensors: max |y1 - y2| ",
        );
        let cells: Vec<String> = self
            .ideal_feedforward_sync_mm
            .iter()
            .map(|(load, mm)| format!("{mm:.3} mm {load}"))
            .collect();
        out.push_str(&cells.join(", "));
        out.push_str(" (paper: 0.22 and 0.11 mm)\n");
        out
    }
}
