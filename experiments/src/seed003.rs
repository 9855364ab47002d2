//! Seed 003 (3-DoF stage, data-driven dynamic decoupling): Tables 4 and 5, eq. (42).

use anyhow::Context;
use launch::{run_scenario, RunOptions};
use runtime::scenario::Scenario;
use serde::Serialize;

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
            let outcome = run_scenario(&scenario, &RunOptions::default())
                .with_context(|| format!("seed003 run: {method}, step on {excited_name}"))?;
            let r = outcome.into_report()?;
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
