//! Seed 002 (H-type gantry, flatness-based control in successive loops).

use anyhow::Context;
use launch::{run_scenario, RunOptions};
use runtime::scenario::Scenario;
use serde::Serialize;

use crate::perturb::{scratch_dir, Perturbation};

/// One seed 002 setpoint: a jerk-limited move of the beam (`x1 = x2`) and of the head.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Seed002Setpoint {
    /// Name.
    pub name: &'static str,
    /// Beam travel (both rail encoders) \[m\].
    pub x_m: f64,
    /// Head travel along the beam \[m\].
    pub y_m: f64,
}

/// The setpoints of `hil reproduce seed002` (seed 002 shows six; it prints no numbers for
/// them, so these are ours: single-axis and combined moves, both directions).
pub const SEED002_SETPOINTS: [Seed002Setpoint; 4] = [
    Seed002Setpoint {
        name: "x +0.2 m",
        x_m: 0.2,
        y_m: 0.0,
    },
    Seed002Setpoint {
        name: "y +0.2 m",
        x_m: 0.0,
        y_m: 0.2,
    },
    Seed002Setpoint {
        name: "x +0.3 m, y -0.25 m",
        x_m: 0.3,
        y_m: -0.25,
    },
    Seed002Setpoint {
        name: "x -0.1 m, y +0.3 m",
        x_m: -0.1,
        y_m: 0.3,
    },
];

/// One seed 002 row.
#[derive(Debug, Clone, Serialize)]
pub struct Seed002Row {
    /// The setpoint.
    pub setpoint: Seed002Setpoint,
    /// From the process run's report: max tracking error of `x1`, `x2`, `y` \[mm\].
    pub process_max_tracking_error_mm: [f64; 3],
    /// From the process run's report: max |x1 - x2| \[mm\].
    pub process_max_sync_error_mm: f64,
    /// In-process run (same law, plant and reference): max |x_k - x_k^d| of the 12 states
    /// in the order of `state_names`.
    pub in_process_max_state_error: [f64; 12],
    /// In-process run: peak |u_d|, |u_q| per drive \[V\].
    pub in_process_peak_voltage_v: [[f64; 2]; 3],
}

/// A process run of the robustness table: a law option on the nominal or mismatched plant.
#[derive(Debug, Clone, Serialize)]
pub struct Seed002Robustness {
    /// Setpoint name.
    pub setpoint: &'static str,
    /// `nominal` or `mismatch`.
    pub plant: &'static str,
    /// `flatness` or `flatness + integral`.
    pub law: &'static str,
    /// Max tracking error of `x1`, `x2`, `y` \[mm\].
    pub max_tracking_error_mm: [f64; 3],
    /// Max |x1 - x2| \[mm\].
    pub max_sync_error_mm: f64,
}

/// The seed 002 table.
#[derive(Debug, Clone, Serialize)]
pub struct Seed002Table {
    /// Experiment description.
    pub experiment: &'static str,
    /// State names (seed 002, eq. (33)) with units.
    pub state_names: Vec<&'static str>,
    /// Per setpoint.
    pub rows: Vec<Seed002Row>,
    /// The plant that is not the law's model, with and without integral action.
    pub robustness: Vec<Seed002Robustness>,
    /// What the mismatch is.
    pub mismatch: String,
}

fn seed002_scenario(
    rate_hz: f64,
    duration_s: f64,
    reference: &str,
    law_params: &str,
) -> anyhow::Result<Scenario> {
    let text = format!(
        "[run]\nmode = \"lockstep\"\nrate_hz = {rate_hz:?}\nduration_s = {duration_s:?}\n\
         seed = 1\nvirtual_latency_us = 20.0\n\n\
         [plant]\nmodel = \"hgantry12\"\nsubsteps = 4\nencoder_resolution_m = 1e-7\n\
         current_noise_a = 0.002\n\n[reference]\n{reference}\n\
         [[controller]]\nid = 1\nlaw = \"flatness\"\ndrives = [0, 1, 2]\n{law_params}\n"
    );
    let scenario = Scenario::parse(&text, "seed002 experiment")?;
    Ok(scenario)
}

fn seed002_reference(setpoint: &Seed002Setpoint) -> String {
    format!(
        "kind = \"jerk-limited\"\ndistance = [{:?}, {:?}, {:?}]\nstart_s = 0.1\n\
         max_velocity_m_s = 0.5\nmax_acceleration_m_s2 = 5.0\nmax_jerk_m_s3 = 100.0\n",
        setpoint.x_m, setpoint.x_m, setpoint.y_m
    )
}

/// Runs the flatness law on hgantry12 in-process (plant from `models::build`, the law
/// directly), sampled as the plant-server does in lockstep (1e-7 m encoder counts, the
/// command 20 us after its sample, no current noise), and returns the max error of each
/// state against its setpoint and the peak voltages.
fn seed002_in_process(
    rate_hz: f64,
    duration_s: f64,
    reference_toml: &str,
) -> anyhow::Result<([f64; 12], [[f64; 2]; 3])> {
    use controllers::flatness::{Flatness, FlatnessGains};
    use controllers::law::{ControlInput, ControlLaw, ControlOutput};
    use controllers::reference::{ReferenceConfig, ReferencePoint};

    let period_s = 1.0 / rate_hz;
    let latency_s = 20e-6;
    let resolution_m = 1e-7;
    let mut plant = models::build("hgantry12", &models::BuildOptions::default())?;
    let params = models::hgantry12::Hgantry12Params::table1();
    let length_m = params.beam_length_m;
    let mut law = Flatness::new(params, FlatnessGains::default());
    let table: toml::Table = toml::from_str(reference_toml)?;
    let reference = ReferenceConfig::from_table(&table)?.build()?;
    let mut point = ReferencePoint::default();
    let mut output = ControlOutput::default();
    let mut previous = models::DriveVoltages::default();
    let (mut encoders, mut id, mut iq) = ([0.0; 3], [0.0; 3], [0.0; 3]);
    let mut max_error = [0.0f64; 12];
    let mut peak = [[0.0f64; 2]; 3];
    let n_cycles = (duration_s * rate_hz).round() as usize;
    for k in 0..n_cycles {
        let time_s = k as f64 * period_s;
        plant.encoder_positions_m(&mut encoders);
        plant.motor_currents_a(&mut id, &mut iq);
        let counts = encoders.map(|p| (p / resolution_m).round() as i64);
        reference.evaluate(time_s, &mut point);
        let input = ControlInput {
            time_s,
            period_s,
            encoder_counts: &counts,
            encoder_resolution_m: resolution_m,
            current_d_a: &id,
            current_q_a: &iq,
            reference: &point,
        };
        law.step(&input, &mut output);
        // Setpoints: q and q' from the reference; i_d* = 0, i_q* as the law computed it.
        let r = &point;
        let theta_ref = ((r.position_m[0] - r.position_m[1]) / length_m).asin();
        let setpoint = [
            0.5 * (r.position_m[0] + r.position_m[1]),
            theta_ref,
            r.position_m[2],
            0.5 * (r.velocity_m_s[0] + r.velocity_m_s[1]),
            (r.velocity_m_s[0] - r.velocity_m_s[1]) / (length_m * theta_ref.cos()),
            r.velocity_m_s[2],
            0.0,
            law.internals().current_q_setpoint_a[0],
            0.0,
            law.internals().current_q_setpoint_a[1],
            0.0,
            law.internals().current_q_setpoint_a[2],
        ];
        for (state_idx, (x, x_d)) in plant.state().iter().zip(setpoint).enumerate() {
            max_error[state_idx] = max_error[state_idx].max((x - x_d).abs());
        }
        for (drive_idx, drive_peak) in peak.iter_mut().enumerate() {
            drive_peak[0] = drive_peak[0].max(output.ud_v[drive_idx].abs());
            drive_peak[1] = drive_peak[1].max(output.uq_v[drive_idx].abs());
        }
        let voltages = models::DriveVoltages {
            ud_v: output.ud_v,
            uq_v: output.uq_v,
        };
        plant.advance(&previous, latency_s);
        plant.advance(&voltages, period_s - latency_s);
        previous = voltages;
    }
    Ok((max_error, peak))
}

/// Seed 002, Section 5: flatness-based control in successive loops on hgantry12, each
/// setpoint of [`SEED002_SETPOINTS`] run as real processes (report: encoder-axis errors) and
/// in-process (all 12 states and the voltages).
pub fn seed002(rate_hz: f64) -> anyhow::Result<Seed002Table> {
    let duration_s = 2.0;
    let mut rows = Vec::new();
    for setpoint in SEED002_SETPOINTS {
        let reference = seed002_reference(&setpoint);
        let scenario = seed002_scenario(rate_hz, duration_s, &reference, "")?;
        scenario
            .validate("seed002 experiment")
            .context("seed002 experiment scenario")?;
        let outcome = run_scenario(&scenario, &RunOptions::default())
            .with_context(|| format!("seed002 run: {}", setpoint.name))?;
        let r = outcome.into_report()?;
        let (max_state_error, peak_voltage) =
            seed002_in_process(rate_hz, duration_s, &reference)
                .with_context(|| format!("seed002 in-process run: {}", setpoint.name))?;
        rows.push(Seed002Row {
            setpoint,
            process_max_tracking_error_mm: [0, 1, 2]
                .map(|axis| r.max_tracking_error_m[axis].unwrap_or(f64::NAN) * 1e3),
            process_max_sync_error_mm: r.max_sync_error_mm.unwrap_or(f64::NAN),
            in_process_max_state_error: max_state_error,
            in_process_peak_voltage_v: peak_voltage,
        });
    }
    let dir = scratch_dir("seed002");
    let mut robustness = Vec::new();
    for setpoint in SEED002_SETPOINTS {
        let reference = seed002_reference(&setpoint);
        for (plant_name, perturbation) in [
            ("nominal", Perturbation::NONE),
            ("mismatch", Perturbation::MISMATCH),
        ] {
            for (law, law_params) in [("flatness", ""), ("flatness + integral", "integral = true")]
            {
                let mut scenario = seed002_scenario(rate_hz, duration_s, &reference, law_params)?;
                perturbation.apply(&mut scenario, &dir, "seed002")?;
                let r = run_scenario(&scenario, &RunOptions::default())
                    .with_context(|| {
                        format!("seed002 run: {}, {plant_name}, {law}", setpoint.name)
                    })?
                    .into_report()?;
                robustness.push(Seed002Robustness {
                    setpoint: setpoint.name,
                    plant: plant_name,
                    law,
                    max_tracking_error_mm: [0, 1, 2]
                        .map(|axis| r.max_tracking_error_m[axis].unwrap_or(f64::NAN) * 1e3),
                    max_sync_error_mm: r.max_sync_error_mm.unwrap_or(f64::NAN),
                });
            }
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
    let plant = models::build("hgantry12", &models::BuildOptions::default())?;
    Ok(Seed002Table {
        robustness,
        mismatch: Perturbation::MISMATCH.describe(),
        experiment: "seed 002: flatness-based control in successive loops on hgantry12, \
                     jerk-limited moves (0.5 m/s, 5 m/s^2, 100 m/s^3), 10 kHz lockstep",
        state_names: plant.info().state_names.to_vec(),
        rows,
    })
}

impl Seed002Table {
    /// Markdown tables.
    pub fn render_markdown(&self) -> String {
        let mut out = format!("{}\n\n", self.experiment);
        out.push_str(
            "Seed 002 prints no numbers for its simulations (Figures 3-18 are plots, with the \
             states estimated by an H-infinity Kalman filter we do not implement), so these \
             tables have no paper column; the setpoints are ours.\n\n",
        );
        out.push_str("Process runs (plant-server report, encoder axes)\n\n");
        out.push_str(
            "| setpoint | max error x1 [mm] | x2 [mm] | y [mm] | max \\|x1 - x2\\| [mm] |\n",
        );
        out.push_str("| --- | --- | --- | --- | --- |\n");
        for r in &self.rows {
            let e = r.process_max_tracking_error_mm;
            out.push_str(&format!(
                "| {} | {:.4} | {:.4} | {:.4} | {:.4} |\n",
                r.setpoint.name, e[0], e[1], e[2], r.process_max_sync_error_mm
            ));
        }
        out.push_str(
            "\nIn-process runs (same law, plant and reference; no current noise): max |x_k - x_k^d|\n\n",
        );
        out.push_str("| state |");
        for r in &self.rows {
            out.push_str(&format!(" {} |", r.setpoint.name));
        }
        out.push_str("\n| --- |");
        for _ in &self.rows {
            out.push_str(" --- |");
        }
        out.push('\n');
        for (state_idx, name) in self.state_names.iter().enumerate() {
            out.push_str(&format!("| {name} |"));
            for r in &self.rows {
                out.push_str(&format!(
                    " {:.3e} |",
                    r.in_process_max_state_error[state_idx]
                ));
            }
            out.push('\n');
        }
        out.push_str(&format!(
            "\nRobustness, process runs: the plant `nominal` (the law's model) or `mismatch` \
             ({} on every mover), the law on the defaults of Table 1\n\n",
            self.mismatch
        ));
        out.push_str(
            "| setpoint | plant | law | max error x1 [mm] | x2 [mm] | y [mm] | max \\|x1 - x2\\| [mm] |\n",
        );
        out.push_str("| --- | --- | --- | --- | --- | --- | --- |\n");
        for r in &self.robustness {
            let e = r.max_tracking_error_mm;
            out.push_str(&format!(
                "| {} | {} | {} | {:.4} | {:.4} | {:.4} | {:.4} |\n",
                r.setpoint, r.plant, r.law, e[0], e[1], e[2], r.max_sync_error_mm
            ));
        }
        out.push_str("\nPeak voltages, in-process [V] (u_d / u_q per drive X1, X2, head)\n\n");
        out.push_str("| setpoint | X1 | X2 | head |\n| --- | --- | --- | --- |\n");
        for r in &self.rows {
            let v = r.in_process_peak_voltage_v;
            out.push_str(&format!(
                "| {} | {:.2} / {:.2} | {:.2} / {:.2} | {:.2} / {:.2} |\n",
                r.setpoint.name, v[0][0], v[0][1], v[1][0], v[1][1], v[2][0], v[2][1]
            ));
        }
        out
    }
}
