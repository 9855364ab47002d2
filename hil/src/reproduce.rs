//! `hil reproduce`: re-runs the seeds' comparison experiments as real processes and prints
//! the tables the papers report (computed from our runs, never typed in).

use anyhow::Context;
use runtime::scenario::{Mode, Scenario};
use serde::Serialize;

use crate::launcher::run_scenario;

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
            let outcome = run_scenario(&scenario, None, false)
                .with_context(|| format!("seed000 run: law {law}, load {load}"))?;
            let r = outcome.report;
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

/// DoF names of seed 003 and the units its Table 5 uses for them.
const SEED003_DOFS: [(&str, &str); 3] = [("z", "um"), ("theta_x", "urad"), ("theta_y", "urad")];

/// Decoupling methods of seed 003, Section 4: `M_0`, `M_1`, `M_2`.
pub const SEED003_METHODS: [(&str, &str); 3] = [
    ("K0", "decoupled-k0"),
    ("K1", "decoupled-k1"),
    ("K2", "decoupled-k2"),
];

/// Cross-talk of one step experiment (seed 003, Table 5): max |e_j| of the DoFs that
/// track zero while DoF `excited` steps; `None` for the excited DoF.
#[derive(Debug, Clone, Serialize)]
pub struct Seed003CrossTalk {
    /// Excited DoF (`z`, `theta_x`, `theta_y`).
    pub excited: &'static str,
    /// Max |e_z| [um].
    pub e_z_um: Option<f64>,
    /// Max |e_theta_x| [urad].
    pub e_theta_x_urad: Option<f64>,
    /// Max |e_theta_y| [urad].
    pub e_theta_y_urad: Option<f64>,
}

/// One decoupling method's results.
#[derive(Debug, Clone, Serialize)]
pub struct Seed003Method {
    /// `K0`, `K1` or `K2`.
    pub method: &'static str,
    /// Law run.
    pub law: &'static str,
    /// Eq. (42) with `W = 1`: the sum of the six cross-talk maxima (um and urad).
    pub sac: f64,
    /// Per excited DoF.
    pub cross_talk: Vec<Seed003CrossTalk>,
}

/// The estimate of `K_2(s)` for one motor next to the true values of Table 2.
#[derive(Debug, Clone, Serialize)]
pub struct Seed003Estimate {
    /// Motor (1-based, as in the seed).
    pub motor: usize,
    /// Estimated `tau2` [s^2].
    pub tau2: f64,
    /// Estimated `tau1` [s].
    pub tau1: f64,
    /// True `alpha_i beta_i` [s^2].
    pub alpha_beta: f64,
    /// True `alpha_i + beta_i` [s].
    pub alpha_plus_beta: f64,
    /// Estimated `theta0_i1..3`.
    pub theta0: [f64; 3],
    /// What `theta0` would be exactly: row `i` of `K_1 / g_i(0)`.
    pub theta0_exact: [f64; 3],
    /// Estimated `gamma_1 / gamma_0` and `gamma_2 / gamma_0` (m = 2).
    pub gain_poly: [f64; 2],
    /// The Table 3 ratios `alpha_1 / alpha_0`, `alpha_2 / alpha_0` of the simulated motor.
    pub gain_poly_true: [f64; 2],
    /// Relative residual of the least squares.
    pub relative_residual: f64,
}

/// Seed 003's comparison.
#[derive(Debug, Clone, Serialize)]
pub struct Seed003Table {
    /// Experiment description.
    pub experiment: &'static str,
    /// Per method.
    pub methods: Vec<Seed003Method>,
    /// Per motor.
    pub estimates: Vec<Seed003Estimate>,
    /// `1 - SAC(K2) / SAC(K0)` and `1 - SAC(K2) / SAC(K1)`.
    pub sac_improvement_of_k2_over_k0_k1: [f64; 2],
}

/// Scenario of one seed 003 step experiment: 100 um or 100 urad on DoF `excited`.
fn seed003_scenario(rate_hz: f64, excited: usize, law: &str) -> anyhow::Result<Scenario> {
    let mut amplitude = [0.0; 3];
    amplitude[excited] = 1e-4;
    let text = format!(
        r#"
[run]
mode = "lockstep"
rate_hz = {rate_hz:?}
duration_s = 1.0
seed = 1
virtual_latency_us = 20.0

[plant]
model = "stage3"
substeps = 4
encoder_resolution_m = 1e-9
current_noise_a = 0.0

[reference]
kind = "step"
amplitude = [{:?}, {:?}, {:?}]
start_s = 0.1

[[controller]]
id = 1
law = "{law}"
drives = [0, 1, 2]
"#,
        amplitude[0], amplitude[1], amplitude[2]
    );
    Ok(Scenario::parse(&text, "seed003 experiment")?)
}

/// Seed 003, Section 4: the excitation experiment with `K_0` (in-process, the data-driven
/// estimate of `K_2(s)`), then the three step experiments per method as real processes.
pub fn seed003(rate_hz: f64) -> anyhow::Result<Seed003Table> {
    use controllers::decoupling::estimate::{
        estimate, run_excitation_experiment, EstimatorConfig, ExcitationConfig,
    };
    use controllers::decoupling::{ideal_static_matrix, DEFAULT_NOMINAL_FORCE_CONSTANT};
    use models::stage3::Stage3Params;

    let params = Stage3Params::table1();
    let excitation = ExcitationConfig {
        rate_hz,
        ..ExcitationConfig::default()
    };
    let data = run_excitation_experiment(&params, DEFAULT_NOMINAL_FORCE_CONSTANT, &excitation)
        .context("seed003 excitation experiment")?;
    let estimated =
        estimate(&data, &EstimatorConfig::seed003(&params)).context("seed003 estimate of K2(s)")?;
    let k2 = estimated.params();
    let k1 = ideal_static_matrix(&params).context("seed003: P_0 is singular")?;
    let estimates = (0..3)
        .map(|motor_idx| {
            let (alpha, beta) = (
                params.lag_time_constant_s[motor_idx],
                params.delay_s[motor_idx],
            );
            let poly = params.force_constant_poly_n_per_m_pow[motor_idx];
            let m = &estimated.motors[motor_idx];
            Seed003Estimate {
                motor: motor_idx + 1,
                tau2: m.tau2_s2,
                tau1: m.tau1_s,
                alpha_beta: alpha * beta,
                alpha_plus_beta: alpha + beta,
                theta0: m.theta0,
                theta0_exact: [0, 1, 2].map(|col| k1[(motor_idx, col)] / poly[0]),
                gain_poly: m.gain_poly,
                gain_poly_true: [poly[1] / poly[0], poly[2] / poly[0]],
                relative_residual: m.relative_residual,
            }
        })
        .collect();

    let array = |values: &[f64]| {
        toml::Value::Array(values.iter().map(|v| toml::Value::Float(*v)).collect())
    };
    let mut methods = Vec::new();
    for (method, law) in SEED003_METHODS {
        let mut cross_talk = Vec::new();
        let mut sac = 0.0;
        for (excited, (excited_name, _)) in SEED003_DOFS.iter().enumerate() {
            let mut scenario = seed003_scenario(rate_hz, excited, law)?;
            if law == "decoupled-k2" {
                let p = &mut scenario.controllers[0].params;
                p.insert("tau2".into(), array(&k2.tau2_s2));
                p.insert("tau1".into(), array(&k2.tau1_s));
                p.insert(
                    "theta0".into(),
                    toml::Value::Array(k2.theta0.iter().map(|row| array(&row[..])).collect()),
                );
                p.insert(
                    "gain_poly".into(),
                    toml::Value::Array(k2.gain_poly.iter().map(|row| array(&row[..])).collect()),
                );
            }
            scenario
                .validate("seed003 experiment")
                .context("seed003 experiment scenario")?;
            let outcome = run_scenario(&scenario, None, false)
                .with_context(|| format!("seed003 run: {method}, step on {excited_name}"))?;
            let r = outcome.report;
            // Table 5's units: um for z, urad for the angles.
            let max_um = |axis: usize| -> Option<f64> {
                (axis != excited).then(|| r.max_tracking_error_m[axis].unwrap_or(f64::NAN) * 1e6)
            };
            let row = Seed003CrossTalk {
                excited: excited_name,
                e_z_um: max_um(0),
                e_theta_x_urad: max_um(1),
                e_theta_y_urad: max_um(2),
            };
            sac += [row.e_z_um, row.e_theta_x_urad, row.e_theta_y_urad]
                .iter()
                .flatten()
                .sum::<f64>();
            cross_talk.push(row);
        }
        methods.push(Seed003Method {
            method,
            law,
            sac,
            cross_talk,
        });
    }
    let sac_k2 = methods[2].sac;
    let improvement = [1.0 - sac_k2 / methods[0].sac, 1.0 - sac_k2 / methods[1].sac];
    Ok(Seed003Table {
        experiment: "seed 003: 100 um / 100 urad steps on stage3, 5 kHz lockstep, 1 nm encoders",
        methods,
        estimates,
        sac_improvement_of_k2_over_k0_k1: improvement,
    })
}

impl Seed003Table {
    /// Markdown tables: cross-talk (Table 5), SAC (eq. (42)), estimates (Table 4 vs Table 2).
    pub fn render_markdown(&self) -> String {
        let cell = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.4}"));
        let mut out = format!("{}\n\n", self.experiment);
        out.push_str("Cross-talk: max |e_j| while DoF i steps (Table 5)\n\n");
        out.push_str("| method | excited | e_z [um] | e_theta_x [urad] | e_theta_y [urad] |\n");
        out.push_str("| --- | --- | --- | --- | --- |\n");
        for m in &self.methods {
            for c in &m.cross_talk {
                out.push_str(&format!(
                    "| {} | {} | {} | {} | {} |\n",
                    m.method,
                    c.excited,
                    cell(c.e_z_um),
                    cell(c.e_theta_x_urad),
                    cell(c.e_theta_y_urad)
                ));
            }
        }
        out.push_str("\nSAC, eq. (42), W = 1\n\n| method | SAC |\n| --- | --- |\n");
        for m in &self.methods {
            out.push_str(&format!("| {} | {:.4} |\n", m.method, m.sac));
        }
        out.push_str(&format!(
            "\nK2 improvement: {:.1} % over K0, {:.1} % over K1\n",
            100.0 * self.sac_improvement_of_k2_over_k0_k1[0],
            100.0 * self.sac_improvement_of_k2_over_k0_k1[1]
        ));
        out.push_str(
            "\nEstimated K2(s) (eqs. (24)-(36), m = 2, one excitation experiment with K0)\n\n",
        );
        out.push_str(
            "| motor | tau2 [s^2] | alpha*beta | tau1 [s] | alpha+beta | theta0 | theta0 exact (K1/g) | gamma1/gamma0, gamma2/gamma0 | true |\n",
        );
        out.push_str("| --- | --- | --- | --- | --- | --- | --- | --- | --- |\n");
        for e in &self.estimates {
            out.push_str(&format!(
                "| {} | {:.4e} | {:.4e} | {:.4e} | {:.4e} | {:.5?} | {:.5?} | {:.4?} | {:.4?} |\n",
                e.motor,
                e.tau2,
                e.alpha_beta,
                e.tau1,
                e.alpha_plus_beta,
                e.theta0,
                e.theta0_exact,
                e.gain_poly,
                e.gain_poly_true
            ));
        }
        out
    }
}

/// One seed 002 setpoint: a jerk-limited move of the beam (`x1 = x2`) and of the head.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Seed002Setpoint {
    /// Name.
    pub name: &'static str,
    /// Beam travel (both rail encoders) [m].
    pub x_m: f64,
    /// Head travel along the beam [m].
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
    /// From the process run's report: max tracking error of `x1`, `x2`, `y` [mm].
    pub process_max_tracking_error_mm: [f64; 3],
    /// From the process run's report: max |x1 - x2| [mm].
    pub process_max_sync_error_mm: f64,
    /// In-process run (same law, plant and reference): max |x_k - x_k^d| of the 12 states
    /// in the order of `state_names`.
    pub in_process_max_state_error: [f64; 12],
    /// In-process run: peak |u_d|, |u_q| per drive [V].
    pub in_process_peak_voltage_v: [[f64; 2]; 3],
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
        let text = format!(
            "[run]\nmode = \"lockstep\"\nrate_hz = {rate_hz:?}\nduration_s = {duration_s:?}\n\
             seed = 1\nvirtual_latency_us = 20.0\n\n\
             [plant]\nmodel = \"hgantry12\"\nsubsteps = 4\nencoder_resolution_m = 1e-7\n\
             current_noise_a = 0.002\n\n[reference]\n{reference}\n\
             [[controller]]\nid = 1\nlaw = \"flatness\"\ndrives = [0, 1, 2]\n"
        );
        let scenario = Scenario::parse(&text, "seed002 experiment")?;
        scenario
            .validate("seed002 experiment")
            .context("seed002 experiment scenario")?;
        let outcome = run_scenario(&scenario, None, false)
            .with_context(|| format!("seed002 run: {}", setpoint.name))?;
        let r = outcome.report;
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
    let plant = models::build("hgantry12", &models::BuildOptions::default())?;
    Ok(Seed002Table {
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
