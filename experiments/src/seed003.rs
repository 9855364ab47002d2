//! Seed 003 (3-DoF stage, data-driven dynamic decoupling): Tables 4 and 5, eq. (42), our
//! runs next to the paper's values.

use anyhow::Context;
use launch::{run_scenario, RunOptions};
use runtime::scenario::Scenario;
use serde::Serialize;

use crate::perturb::{scratch_dir, Perturbation};

/// DoF names of seed 003 and the units its Table 5 uses for them.
const SEED003_DOFS: [(&str, &str); 3] = [("z", "um"), ("theta_x", "urad"), ("theta_y", "urad")];

/// Seed 003, Table 5: max cross-talk per method (K0, K1, K2), excited DoF (z, theta_x,
/// theta_y) and DoF (z, theta_x, theta_y), in um and urad; `NaN` on the excited DoF.
const PAPER_TABLE5: [[[f64; 3]; 3]; 3] = [
    [
        [f64::NAN, 47.53, 62.87],
        [0.6832, f64::NAN, 6.056],
        [1.430, 9.417, f64::NAN],
    ],
    [
        [f64::NAN, 13.58, 5.096],
        [0.3564, f64::NAN, 5.220],
        [0.5249, 2.902, f64::NAN],
    ],
    [
        [f64::NAN, 0.07180, 0.1148],
        [0.003698, f64::NAN, 0.02546],
        [0.007016, 0.03507, f64::NAN],
    ],
];

/// Seed 003, eq. (43): SAC of K0, K1, K2 in m and rad as printed.
const PAPER_SAC: [f64; 3] = [1.2799e-4, 2.7684e-5, 2.5791e-7];

/// Seed 003, Table 4, per motor: `tau2`, `tau1`, the row of `theta0`, and
/// `(theta3_1, theta3_2)` (Table 4 labels the last two `theta^0_{i,1}`, `theta^0_{i,2}`).
const PAPER_TABLE4: [(f64, f64, [f64; 3], [f64; 2]); 3] = [
    (
        4.159e-7,
        0.002198,
        [0.4718, -4.9611, -0.6164],
        [-8.4778, -30_359.0],
    ),
    (
        1.909e-7,
        0.0019,
        [0.3421, 2.2755, -5.3083],
        [-9.7282, -41_652.0],
    ),
    (
        6.698e-7,
        0.002393,
        [0.2033, 3.0487, 5.2963],
        [-12.7135, -21_208.0],
    ),
];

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
    /// Max |e_z| \[um\].
    pub e_z_um: Option<f64>,
    /// Max |e_theta_x| \[urad\].
    pub e_theta_x_urad: Option<f64>,
    /// Max |e_theta_y| \[urad\].
    pub e_theta_y_urad: Option<f64>,
    /// The paper's Table 5 values of the same three cells (um, urad, urad).
    pub paper: [Option<f64>; 3],
}

impl Seed003CrossTalk {
    fn ours(&self) -> [Option<f64>; 3] {
        [self.e_z_um, self.e_theta_x_urad, self.e_theta_y_urad]
    }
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
    /// The paper's SAC (eq. (43)) in the same units (um and urad).
    pub paper_sac: f64,
    /// Per excited DoF.
    pub cross_talk: Vec<Seed003CrossTalk>,
}

/// The estimate of `K_2(s)` for one motor next to the true values of Table 2.
#[derive(Debug, Clone, Serialize)]
pub struct Seed003Estimate {
    /// Motor (1-based, as in the seed).
    pub motor: usize,
    /// Estimated `tau2` \[s^2\].
    pub tau2: f64,
    /// Estimated `tau1` \[s\].
    pub tau1: f64,
    /// True `alpha_i beta_i` \[s^2\].
    pub alpha_beta: f64,
    /// True `alpha_i + beta_i` \[s\].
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
    /// `gamma_0` of this motor (Table 3's coefficient 0): `theta0 = k_ij / gamma_0` (eq. (29)).
    pub gamma0: f64,
    /// Ours times `gamma_0`: `theta0` on the scale of `K_1` (to compare with Table 4).
    pub theta0_times_gamma0: [f64; 3],
    /// Row `i` of the ideal static matrix `K_1` (eq. (40) with our plant).
    pub k1_row: [f64; 3],
    /// The paper's Table 4 row: `tau2`, `tau1`, `theta0`, `(theta3_1, theta3_2)`.
    pub paper_tau2: f64,
    /// See `paper_tau2`.
    pub paper_tau1: f64,
    /// See `paper_tau2`.
    pub paper_theta0: [f64; 3],
    /// See `paper_tau2`.
    pub paper_gain_poly: [f64; 2],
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
    /// The paper's measure ("at least 99.46 % and 97.75 %"): the smallest element-wise
    /// improvement `1 - e(K2) / e(K0)` and `1 - e(K2) / e(K1)` over the six cross-talk cells.
    pub elementwise_improvement_of_k2_over_k0_k1: [f64; 2],
    /// The same from the paper's Table 5.
    pub paper_elementwise_improvement: [f64; 2],
    /// The same SAC ratios from the paper's eq. (43).
    pub paper_sac_improvement: [f64; 2],
    /// The mismatch of the robustness row.
    pub mismatch: String,
    /// SAC of K0, K1, K2 on the mismatched plant (K2 estimated on it, K1 from Table 1).
    pub mismatch_sac: Vec<f64>,
}

/// Smallest element-wise improvement of `better` over `worse` (Table 5 cells).
fn elementwise_improvement(better: &[[f64; 3]; 3], worse: &[[f64; 3]; 3]) -> f64 {
    let mut least = f64::INFINITY;
    for (better_row, worse_row) in better.iter().zip(worse) {
        for (b, w) in better_row.iter().zip(worse_row) {
            if b.is_finite() && w.is_finite() {
                least = least.min(1.0 - b / w);
            }
        }
    }
    least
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
        estimate, run_excitation_experiment, run_excitation_experiment_with, EstimatorConfig,
        ExcitationConfig,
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
            let paper = PAPER_TABLE4[motor_idx];
            let k1_row = [0, 1, 2].map(|col| k1[(motor_idx, col)]);
            Seed003Estimate {
                gamma0: poly[0],
                theta0_times_gamma0: m.theta0.map(|t| t * poly[0]),
                k1_row,
                paper_tau2: paper.0,
                paper_tau1: paper.1,
                paper_theta0: paper.2,
                paper_gain_poly: paper.3,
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

    let (methods, matrices): (Vec<_>, Vec<_>) =
        run_methods(rate_hz, &k2, Perturbation::NONE, None)?
            .into_iter()
            .unzip();

    // The plant that is not the laws' model: K1 from the nominal (Table 1) rigid body, K2
    // estimated again from one excitation experiment on the mismatched plant.
    let dir = scratch_dir("seed003");
    let mismatched = Perturbation::MISMATCH.stage3_params()?;
    let data = run_excitation_experiment_with(
        &mismatched,
        &params,
        DEFAULT_NOMINAL_FORCE_CONSTANT,
        &excitation,
    )
    .context("seed003 excitation experiment, mismatched plant")?;
    let k2_mismatch = estimate(&data, &EstimatorConfig::seed003(&params))
        .context("seed003 estimate of K2(s), mismatched plant")?
        .params();
    let mismatch_sac = run_methods(rate_hz, &k2_mismatch, Perturbation::MISMATCH, Some(&dir))?
        .iter()
        .map(|(method, _)| method.sac)
        .collect();
    let _ = std::fs::remove_dir_all(&dir);
    let sac_k2 = methods[2].sac;
    let improvement = [1.0 - sac_k2 / methods[0].sac, 1.0 - sac_k2 / methods[1].sac];
    Ok(Seed003Table {
        experiment: "seed 003: 100 um / 100 urad steps on stage3, 5 kHz lockstep, 1 nm encoders",
        methods,
        estimates,
        sac_improvement_of_k2_over_k0_k1: improvement,
        elementwise_improvement_of_k2_over_k0_k1: [
            elementwise_improvement(&matrices[2], &matrices[0]),
            elementwise_improvement(&matrices[2], &matrices[1]),
        ],
        paper_elementwise_improvement: [
            elementwise_improvement(&PAPER_TABLE5[2], &PAPER_TABLE5[0]),
            elementwise_improvement(&PAPER_TABLE5[2], &PAPER_TABLE5[1]),
        ],
        paper_sac_improvement: [
            1.0 - PAPER_SAC[2] / PAPER_SAC[0],
            1.0 - PAPER_SAC[2] / PAPER_SAC[1],
        ],
        mismatch: format!(
            "mass and inertias x{:.2}, force constant x{:.2}",
            Perturbation::MISMATCH.mass,
            Perturbation::MISMATCH.force_constant
        ),
        mismatch_sac,
    })
}

/// The three step experiments of every method as process runs, with `k2` for `K_2(s)`, on
/// the plant `perturbation` makes (parameter files in `dir`); per method its row and its
/// cross-talk matrix (excited DoF x DoF, `NaN` on the diagonal).
fn run_methods(
    rate_hz: f64,
    k2: &controllers::decoupling::DynamicDecouplerParams,
    perturbation: Perturbation,
    dir: Option<&std::path::Path>,
) -> anyhow::Result<Vec<(Seed003Method, [[f64; 3]; 3])>> {
    let array = |values: &[f64]| {
        toml::Value::Array(values.iter().map(|v| toml::Value::Float(*v)).collect())
    };
    let mut methods = Vec::new();
    for (method_idx, (method, law)) in SEED003_METHODS.into_iter().enumerate() {
        let mut matrix = [[f64::NAN; 3]; 3];
        let mut cross_talk = Vec::new();
        let mut sac = 0.0;
        for (excited, (excited_name, _)) in SEED003_DOFS.iter().enumerate() {
            let mut scenario = seed003_scenario(rate_hz, excited, law)?;
            if let Some(dir) = dir {
                perturbation.apply(&mut scenario, dir, "seed003")?;
            }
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
            let paper_row = PAPER_TABLE5[method_idx][excited];
            let row = Seed003CrossTalk {
                excited: excited_name,
                e_z_um: max_um(0),
                e_theta_x_urad: max_um(1),
                e_theta_y_urad: max_um(2),
                paper: paper_row.map(|v| v.is_finite().then_some(v)),
            };
            for (dof, value) in row.ours().iter().enumerate() {
                matrix[excited][dof] = value.unwrap_or(f64::NAN);
            }
            sac += [row.e_z_um, row.e_theta_x_urad, row.e_theta_y_urad]
                .iter()
                .flatten()
                .sum::<f64>();
            cross_talk.push(row);
        }
        methods.push((
            Seed003Method {
                method,
                law,
                sac,
                paper_sac: PAPER_SAC[method_idx] * 1e6,
                cross_talk,
            },
            matrix,
        ));
    }
    Ok(methods)
}

impl Seed003Table {
    /// Markdown tables: cross-talk (Table 5), SAC (eq. (42)) and the improvements, estimates
    /// (Table 4 and Table 2), each next to the paper's.
    pub fn render_markdown(&self) -> String {
        let cell = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.4}"));
        let mut out = format!("{}\n\n", self.experiment);
        out.push_str(
            "Cross-talk: max |e_j| while DoF i steps, paper (Table 5) / ours. Our feedback C(s) is \
             our own design (the paper gives none), so absolute cross-talk differs; the ratios \
             between methods are what compares.\n\n",
        );
        out.push_str("| method | excited | e_z [um] | e_theta_x [urad] | e_theta_y [urad] |\n");
        out.push_str("| --- | --- | --- | --- | --- |\n");
        for m in &self.methods {
            for c in &m.cross_talk {
                let pair = |dof: usize| match (c.paper[dof], c.ours()[dof]) {
                    (None, None) => "-".to_string(),
                    (paper, ours) => format!("{} / {}", cell(paper), cell(ours)),
                };
                out.push_str(&format!(
                    "| {} | {} | {} | {} | {} |\n",
                    m.method,
                    c.excited,
                    pair(0),
                    pair(1),
                    pair(2)
                ));
            }
        }
        out.push_str(
            "\nSAC, eq. (42), W = 1, in um and urad (the paper's eq. (43) prints m and rad: \
             1.2799e-4 is 127.99 here)\n\n| method | paper | ours |\n| --- | --- | --- |\n",
        );
        for m in &self.methods {
            out.push_str(&format!(
                "| {} | {:.4} | {:.4} |\n",
                m.method, m.paper_sac, m.sac
            ));
        }
        out.push_str(&format!(
            "\nRobustness: SAC on the plant with {} (no friction or resistance: voice coils \
             without guides, force commands), the laws on Table 1; K1 from Table 1's rigid \
             body, K2 estimated again from an excitation experiment on that plant\n\n\
             | method | SAC nominal | SAC mismatch |\n| --- | --- | --- |\n",
            self.mismatch
        ));
        for (m, sac) in self.methods.iter().zip(&self.mismatch_sac) {
            out.push_str(&format!("| {} | {:.4} | {:.4} |\n", m.method, m.sac, sac));
        }
        out.push_str(&format!(
            "\n| improvement of K2 | over K0 | over K1 |\n| --- | --- | --- |\n\
             | paper, smallest element-wise (\"at least 99.46 % and 97.75 %\") | {:.2} % | {:.2} % |\n\
             | ours, smallest element-wise | {:.2} % | {:.2} % |\n\
             | paper, SAC ratio | {:.2} % | {:.2} % |\n\
             | ours, SAC ratio | {:.2} % | {:.2} % |\n",
            100.0 * self.paper_elementwise_improvement[0],
            100.0 * self.paper_elementwise_improvement[1],
            100.0 * self.elementwise_improvement_of_k2_over_k0_k1[0],
            100.0 * self.elementwise_improvement_of_k2_over_k0_k1[1],
            100.0 * self.paper_sac_improvement[0],
            100.0 * self.paper_sac_improvement[1],
            100.0 * self.sac_improvement_of_k2_over_k0_k1[0],
            100.0 * self.sac_improvement_of_k2_over_k0_k1[1],
        ));
        out.push_str(
            "\nEstimated K2(s) (eqs. (24)-(36), m = 2, one excitation experiment with K0): Table 4, \
             ours, and the true values of our plant (Table 2, Table 3, K1)\n\n",
        );
        out.push_str("| motor | quantity | paper (Table 4) | ours | true | ours - paper |\n");
        out.push_str("| --- | --- | --- | --- | --- | --- |\n");
        for e in &self.estimates {
            let rows: [(&str, f64, f64, f64); 4] = [
                (
                    "tau2 ~ alpha beta [s^2]",
                    e.paper_tau2,
                    e.tau2,
                    e.alpha_beta,
                ),
                (
                    "tau1 ~ alpha + beta [s]",
                    e.paper_tau1,
                    e.tau1,
                    e.alpha_plus_beta,
                ),
                (
                    "theta3_1 = gamma1/gamma0",
                    e.paper_gain_poly[0],
                    e.gain_poly[0],
                    e.gain_poly_true[0],
                ),
                (
                    "theta3_2 = gamma2/gamma0",
                    e.paper_gain_poly[1],
                    e.gain_poly[1],
                    e.gain_poly_true[1],
                ),
            ];
            for (name, paper, ours, truth) in rows {
                out.push_str(&format!(
                    "| {} | {name} | {paper:.4e} | {ours:.4e} | {truth:.4e} | {:+.2e} |\n",
                    e.motor,
                    ours - paper
                ));
            }
            out.push_str(&format!(
                "| {} | theta0 row x gamma0 ({:.2}) | {:.4?} | {:.4?} | K1 row {:.4?} | - |\n",
                e.motor, e.gamma0, e.paper_theta0, e.theta0_times_gamma0, e.k1_row
            ));
        }
        out.push_str(
            "\ntheta0: eq. (29) defines theta0_ij = k_ij / gamma0_i, and our motors have Table 3's \
             gamma0 = 11.05-11.54 N per command unit, so our theta0 is K1 / gamma0 (about 0.04); \
             the paper's Table 4 theta0 is close to K1 itself (0.47 against K1's 0.45), as if its \
             simulated force constant were normalised to about 1. Shown here as ours x gamma0, on \
             K1's scale. The paper's K1 (eq. (40)) is computed from its plant; ours from eq. (7) \
             with Table 1 (the same numbers, see docs/models.md for the P21 sign).\n",
        );
        out
    }
}
