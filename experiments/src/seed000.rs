//! Seed 000 (dual-drive gantry, GSLQR, thrust allocation, force feed-forward): Tables 2 and 3.

use anyhow::Context;
use launch::{run_scenario, RunOptions};
use runtime::scenario::{Mode, Scenario};
use serde::Serialize;

/// One row of the seed 000 table.
#[derive(Debug, Clone, Serialize)]
pub struct Seed000Row {
    /// `near_y1` or `near_y2`.
    pub load: &'static str,
    /// Distance of the load centroid from Y1 [m].
    pub l1_m: f64,
    /// Law.
    pub law: &'static str,
    /// Max |y1 - y2| over the step experiment [mm].
    pub max_sync_error_mm: f64,
    /// Max tracking error of Y1 and Y2 [mm].
    pub max_tracking_error_mm: [f64; 2],
    /// Deadline misses (lockstep: always 0).
    pub deadline_misses: u64,
}

/// The seed 000 table.
#[derive(Debug, Clone, Serialize)]
pub struct Seed000Table {
    /// Experiment description.
    pub experiment: &'static str,
    /// Rows: per load position and law.
    pub rows: Vec<Seed000Row>,
}

/// Laws compared in seed 000, Tables 2 and 3 (Algo (1), (2), (3)).
pub const SEED000_LAWS: [&str; 3] = ["gslqr", "thrust-allocation", "gslqr-ff"];

/// Seed 000, Section 3: step command (34) on gantry6, load near Y1 (l1 = 0.2 m) and near Y2
/// (l1 = 0.5 m), Q = diag(500, 500, 1, 1, 0.1, 0.1), R = 0.02, FF gain 0.13.
pub fn seed000(rate_hz: f64) -> anyhow::Result<Seed000Table> {
    let mut rows = Vec::new();
    for (load, l1_m) in [("near_y1", 0.2), ("near_y2", 0.5)] {
        for law in SEED000_LAWS {
            let mut scenario = Scenario::default_scenario();
            scenario.run.mode = Mode::Lockstep;
            scenario.run.rate_hz = rate_hz;
            scenario.run.duration_s = 3.0;
            scenario.plant.load_position_m = Some(l1_m);
            let c = &mut scenario.controllers[0];
            c.law = law.to_string();
            if law == "thrust-allocation" {
                c.params = toml::Table::new();
            }
            if law == "gslqr-ff" {
                c.params.insert("ff_gain".into(), toml::Value::Float(0.13));
            }
            scenario
                .validate("seed000 experiment")
                .context("seed000 experiment scenario")?;
            let outcome = run_scenario(&scenario, &RunOptions::default())
                .with_context(|| format!("seed000 run: law {law}, load {load}"))?;
            let r = outcome.into_report()?;
            rows.push(Seed000Row {
                load,
                l1_m,
                law,
                max_sync_error_mm: r.max_sync_error_mm.unwrap_or(f64::NAN),
                max_tracking_error_mm: [
                    r.max_tracking_error_m[0].unwrap_or(f64::NAN) * 1e3,
                    r.max_tracking_error_m[1].unwrap_or(f64::NAN) * 1e3,
                ],
                deadline_misses: r.deadline_misses,
            });
        }
    }
    Ok(Seed000Table {
        experiment: "seed 000: step command (34) on gantry6, lockstep",
        rows,
    })
}

impl Seed000Table {
    /// Markdown table as in the README.
    pub fn render_markdown(&self) -> String {
        let mut out = format!("{}\n\n", self.experiment);
        out.push_str(
            "| load | l1 [m] | law | max \\|y1 - y2\\| [mm] | max tracking error Y1 / Y2 [mm] |\n",
        );
        out.push_str("| --- | --- | --- | --- | --- |\n");
        for r in &self.rows {
            out.push_str(&format!(
                "| {} | {} | {} | {:.6} | {:.4} / {:.4} |\n",
                r.load,
                r.l1_m,
                r.law,
                r.max_sync_error_mm,
                r.max_tracking_error_mm[0],
                r.max_tracking_error_mm[1]
            ));
        }
        out
    }
}
