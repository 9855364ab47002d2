//! Data-driven estimate of the dynamic decoupling controller `K_2(s)` (seed 003, eqs.
//! (24)-(36)) from one closed-loop excitation experiment, and that experiment run in-process
//! on the `stage3` model with `K_0`.
//!
//! [`estimate`] is a pure function of recorded data (measured positions `y(k)` and motor
//! commands `f_c(k)`, sampled at the controller rate). Per motor `i` it solves the linear
//! least squares of eqs. (32)-(34),
//!
//! `T^i = Phi^i Omega^i`, `Omega^i = [-theta3_i1..m, theta2_i1..3, theta1_i1..3, theta0_i1..3]`,
//!
//! and then eq. (35) for `tau2_i` (`~ alpha_i beta_i`) and `tau1_i` (`~ alpha_i + beta_i`).
//! With `m = 2` there are 11 unknowns per motor. Columns are scaled to unit RMS and the
//! system is solved by SVD (the `y_v^2 f_c` column is about 1e-8 of `f_c`).
//!
//! Departures, and why:
//!
//! * Eqs. (22), (29) take `u~ = D~^-1 y` with `D~ = D = D_0 / s^2`, so `q_j^2 = s^2/L u~`
//!   is `s^4 y / (d_j L)`: improper, it cannot be computed from data. The controller of
//!   eq. (21) contains the Q filter, so the decoupled plant it can achieve is `D Q`, not `D`;
//!   with `D~ = D Q` the identity behind eq. (28) is exact,
//!   `g_i(y_v) f_c,i = (alpha beta s^2 + (alpha + beta) s + 1) sum_j k_ij s^2 y_j / d_j`
//!   (Padé-1 delay), but still improper. We filter both sides by `Q(s)^2 = 1/L(s)^2`, a
//!   common prefilter as in VRFT (a prefilter changes only the frequency weighting, not the
//!   exact-fit solution). So `h_i,j` becomes `Q^2 [y_v,i^j f_c,i]` and
//!   `q_j^k = s^(k+2) Q^2 y_j / d_j` (relative degree 2, 1 and 0 for k = 0, 1, 2: proper).
//! * Eq. (35) prints `[(eta^0)^T eta^01]^-1`; we read `eta^01` as `eta^0` (projection of
//!   `eta^2 = alpha beta eta^0` onto `eta^0`).
//! * The commands are held over the sample interval (they reach the plant `command_latency_s`
//!   after their sample), the positions are point samples: the filters integrate the held
//!   commands exactly as held and interpolate the positions by cubics, so the estimate
//!   describes the continuous motor (the zero-order hold's half-sample delay is the same for
//!   every motor and does not couple the DoFs).
//!
//! What it estimates on the simulated stage: `stage3` applies each delay exactly, so
//! `tau1 ~ alpha + beta` and `tau2 ~ alpha beta` of Table 2; `hil reproduce seed003` prints
//! the estimates next to Table 4 and the true values.

use models::stage3::{motor_displacements_m, Stage3, Stage3Options, Stage3Params};
use models::Plant;
use nalgebra::{DMatrix, DVector, Vector3};

use super::{
    desired_decoupled_gains, DecoupledLaw, DynamicDecouplerParams, LoopDesign, GAIN_POLY_ORDER,
    SEED_Q_FILTER_DEN,
};
use crate::law::{ControlInput, ControlLaw, ControlOutput, ReferencePoint};

/// Unknowns per motor: `m` polynomial ratios and 3 x 3 filter/matrix parameters (eq. (32)).
pub const N_UNKNOWNS: usize = GAIN_POLY_ORDER + 9;

/// Recorded data of one closed-loop experiment, one entry per controller sample.
#[derive(Debug, Clone, PartialEq)]
pub struct ExperimentData {
    /// Controller period \[s\].
    pub period_s: f64,
    /// Delay from a sample to its command reaching the motors \[s\].
    pub command_latency_s: f64,
    /// Measured `(z, theta_x, theta_y)` at each sample \[m, rad\].
    pub positions: Vec<[f64; 3]>,
    /// Motor commands `f_c` computed from each sample.
    pub commands: Vec<[f64; 3]>,
}

/// What the estimator needs to know of the stage: the "minimal model information".
#[derive(Debug, Clone, PartialEq)]
pub struct EstimatorConfig {
    /// Desired decoupled gains `d_j` (`D_0` of eq. (39)).
    pub desired_gains: [f64; 3],
    /// Motor positions `(x_i, y_i)` \[m\], to compute the motor displacements `y_v`.
    pub motor_xy_m: [[f64; 2]; 3],
    /// `L(s)` of the Q filter, `[c2, c1, c0]` (eq. (41)).
    pub q_filter_den: [f64; 3],
}

impl EstimatorConfig {
    /// Seed 003's choice: `D~ = D` of eq. (39) from `params`, its geometry, Q of eq. (41).
    pub fn seed003(params: &Stage3Params) -> Self {
        let d = desired_decoupled_gains(params);
        Self {
            desired_gains: [d[0], d[1], d[2]],
            motor_xy_m: params.motor_xy_m,
            q_filter_den: SEED_Q_FILTER_DEN,
        }
    }
}

/// The estimate for one motor.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MotorEstimate {
    /// `Omega^i` of eq. (32), as solved by eq. (34).
    pub omega: [f64; N_UNKNOWNS],
    /// `tau2_i` of eq. (35) \[s^2\].
    pub tau2_s2: f64,
    /// `tau1_i` of eq. (35) \[s\].
    pub tau1_s: f64,
    /// `theta0_i1..3`.
    pub theta0: [f64; 3],
    /// `theta3_i1..m`.
    pub gain_poly: [f64; GAIN_POLY_ORDER],
    /// `|T - Phi Omega| / |T|`.
    pub relative_residual: f64,
}

/// The estimate of `K_2(s)`.
#[derive(Debug, Clone, PartialEq)]
pub struct DecouplerEstimate {
    /// Per motor.
    pub motors: [MotorEstimate; 3],
    /// The Q filter used.
    pub q_filter_den: [f64; 3],
    /// Samples used in the least squares.
    pub n_samples: usize,
}

impl DecouplerEstimate {
    /// The parameters of the `decoupled-k2` law.
    pub fn params(&self) -> DynamicDecouplerParams {
        DynamicDecouplerParams {
            tau2_s2: self.motors.map(|m| m.tau2_s2),
            tau1_s: self.motors.map(|m| m.tau1_s),
            theta0: self.motors.map(|m| m.theta0),
            gain_poly: self.motors.map(|m| m.gain_poly),
            q_filter_den: self.q_filter_den,
        }
    }
}

/// Why the estimate could not be computed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum EstimateError {
    /// Positions and commands differ in length, or there are too few samples.
    #[error(
        "need at least {needed} samples of positions and commands (got {positions} and {commands})"
    )]
    Length {
        /// Minimum number of samples.
        needed: usize,
        /// Position samples.
        positions: usize,
        /// Command samples.
        commands: usize,
    },
    /// The period or the latency is not usable.
    #[error("period must be > 0 and latency in [0, period) (got {period_s} s, {latency_s} s)")]
    Timing {
        /// Period \[s\].
        period_s: f64,
        /// Latency \[s\].
        latency_s: f64,
    },
    /// A regressor is identically zero: the experiment did not excite it.
    #[error("motor {motor}: regressor {column} is zero; the experiment does not excite it")]
    NotExcited {
        /// Motor index.
        motor: usize,
        /// Column of `Phi`.
        column: usize,
    },
    /// The least squares gave a non-finite result.
    #[error("motor {motor}: least squares failed (singular regressor matrix)")]
    Singular {
        /// Motor index.
        motor: usize,
    },
}

/// `1 / L(s)^2` as a 4th-order companion-form system; `L` given as `[c2, c1, c0]`.
struct QSquared {
    /// Coefficients of `L^2 = a4 s^4 + a3 s^3 + a2 s^2 + a1 s + a0`, as `[a4, a3, a2, a1, a0]`.
    a: [f64; 5],
}

impl QSquared {
    fn new(l: [f64; 3]) -> Self {
        let [c2, c1, c0] = l;
        Self {
            a: [
                c2 * c2,
                2.0 * c2 * c1,
                c1 * c1 + 2.0 * c2 * c0,
                2.0 * c1 * c0,
                c0 * c0,
            ],
        }
    }

    /// `s^4 w` for the state `(w, w', w'', w''')` and input `u`.
    fn fourth(&self, x: &[f64; 4], u: f64) -> f64 {
        let [a4, a3, a2, a1, a0] = self.a;
        (u - a3 * x[3] - a2 * x[2] - a1 * x[1] - a0 * x[0]) / a4
    }

    fn derivative(&self, x: &[f64; 4], u: f64) -> [f64; 4] {
        [x[1], x[2], x[3], self.fourth(x, u)]
    }

    /// One RK4 step of length `h` with the input `u(tau)`, `tau` in `[0, h]`.
    fn rk4(&self, x: &mut [f64; 4], h: f64, u: impl Fn(f64) -> f64) {
        let add = |x: &[f64; 4], k: &[f64; 4], s: f64| {
            [
                x[0] + s * k[0],
                x[1] + s * k[1],
                x[2] + s * k[2],
                x[3] + s * k[3],
            ]
        };
        let k1 = self.derivative(x, u(0.0));
        let k2 = self.derivative(&add(x, &k1, 0.5 * h), u(0.5 * h));
        let k3 = self.derivative(&add(x, &k2, 0.5 * h), u(0.5 * h));
        let k4 = self.derivative(&add(x, &k3, h), u(h));
        for idx in 0..4 {
            x[idx] += h / 6.0 * (k1[idx] + 2.0 * k2[idx] + 2.0 * k3[idx] + k4[idx]);
        }
    }
}

/// RK4 substeps per integration piece.
const SUBSTEPS: usize = 4;

/// `(s^2, s^3, s^4) Q^2 y` at each sample, `y` interpolated between samples by a
/// Catmull-Rom cubic. (A linear interpolation would put impulses into `y''`, and the
/// `s^4 Q^2` regressor sampled right at them is biased by a fraction of the impulse response
/// of `s^2 Q^2`, whose slope at 0 is `1/c2^2 = 2e10 1/s^2`.)
fn filter_positions(q2: &QSquared, y: &[f64], period_s: f64) -> Vec<[f64; 3]> {
    let mut x = [0.0; 4];
    let mut out = Vec::with_capacity(y.len());
    let h = period_s / SUBSTEPS as f64;
    let at = |k: isize| y[k.clamp(0, y.len() as isize - 1) as usize];
    for (k, &y_k) in y.iter().enumerate() {
        out.push([x[2], x[3], q2.fourth(&x, y_k)]);
        let ki = k as isize;
        let (p0, p1, p2, p3) = (at(ki - 1), at(ki), at(ki + 1), at(ki + 2));
        let cubic = |u: f64| {
            0.5 * (2.0 * p1
                + (p2 - p0) * u
                + (2.0 * p0 - 5.0 * p1 + 4.0 * p2 - p3) * u * u
                + (3.0 * (p1 - p2) + p3 - p0) * u * u * u)
        };
        for sub in 0..SUBSTEPS {
            let t0 = sub as f64 * h;
            q2.rk4(&mut x, h, |tau| cubic((t0 + tau) / period_s));
        }
    }
    out
}

/// `Q^2 u` at each sample for a command held from `latency_s` after its sample (the held
/// signal enters only the `Q^2` output, relative degree 4, so its steps do no harm).
fn filter_held(q2: &QSquared, u: &[f64], period_s: f64, latency_s: f64) -> Vec<f64> {
    let mut x = [0.0; 4];
    let mut out = Vec::with_capacity(u.len());
    for k in 0..u.len() {
        out.push(x[0]);
        let previous = if k == 0 { 0.0 } else { u[k - 1] };
        for (value, length) in [(previous, latency_s), (u[k], period_s - latency_s)] {
            if length <= 0.0 {
                continue;
            }
            let h = length / SUBSTEPS as f64;
            for _ in 0..SUBSTEPS {
                q2.rk4(&mut x, h, |_| value);
            }
        }
    }
    out
}

/// Estimates `K_2(s)` from `data` (seed 003, eqs. (24)-(36), with the departures in the
/// module docs).
pub fn estimate(
    data: &ExperimentData,
    config: &EstimatorConfig,
) -> Result<DecouplerEstimate, EstimateError> {
    let n = data.positions.len();
    let needed = 4 * N_UNKNOWNS;
    if n != data.commands.len() || n < needed {
        return Err(EstimateError::Length {
            needed,
            positions: n,
            commands: data.commands.len(),
        });
    }
    let (period_s, latency_s) = (data.period_s, data.command_latency_s);
    if !(period_s.is_finite() && period_s > 0.0 && latency_s >= 0.0 && latency_s < period_s) {
        return Err(EstimateError::Timing {
            period_s,
            latency_s,
        });
    }
    let q2 = QSquared::new(config.q_filter_den);
    // q_j^k(t) = s^(k+2) Q^2 y_j / d_j, k = 0, 1, 2 (eq. (29) with the prefilter).
    let q: Vec<Vec<[f64; 3]>> = (0..3)
        .map(|axis_idx| {
            let y: Vec<f64> = data.positions.iter().map(|p| p[axis_idx]).collect();
            let d = config.desired_gains[axis_idx];
            filter_positions(&q2, &y, period_s)
                .into_iter()
                .map(|v| [v[0] / d, v[1] / d, v[2] / d])
                .collect()
        })
        .collect();
    let geometry = Stage3Params {
        motor_xy_m: config.motor_xy_m,
        ..Stage3Params::table1()
    };
    let y_v: Vec<Vector3<f64>> = data
        .positions
        .iter()
        .map(|p| motor_displacements_m(&geometry, &Vector3::new(p[0], p[1], p[2])))
        .collect();

    // The interpolation of the last two intervals lacks its right neighbours: drop them.
    let n_rows = n - 3;
    let mut motors = Vec::with_capacity(3);
    for motor_idx in 0..3 {
        // h_i,j = y_v,i^j f_c,i, j = 0..m (eq. (29)), prefiltered.
        let h: Vec<Vec<f64>> = (0..=GAIN_POLY_ORDER)
            .map(|power| {
                let raw: Vec<f64> = y_v
                    .iter()
                    .zip(&data.commands)
                    .map(|(y, c)| y[motor_idx].powi(power as i32) * c[motor_idx])
                    .collect();
                filter_held(&q2, &raw, period_s, latency_s)
            })
            .collect();
        // eq. (32): T^i and Phi^i.
        let target = DVector::from_column_slice(&h[0][..n_rows]);
        let mut phi = DMatrix::<f64>::zeros(n_rows, N_UNKNOWNS);
        for k in 0..n_rows {
            for power in 1..=GAIN_POLY_ORDER {
                phi[(k, power - 1)] = h[power][k];
            }
            for axis_idx in 0..3 {
                phi[(k, GAIN_POLY_ORDER + axis_idx)] = q[axis_idx][k][2];
                phi[(k, GAIN_POLY_ORDER + 3 + axis_idx)] = q[axis_idx][k][1];
                phi[(k, GAIN_POLY_ORDER + 6 + axis_idx)] = q[axis_idx][k][0];
            }
        }
        let mut scale = [0.0; N_UNKNOWNS];
        for (column, s) in scale.iter_mut().enumerate() {
            *s = (phi.column(column).norm_squared() / n_rows as f64).sqrt();
            if !(*s > 0.0 && s.is_finite()) {
                return Err(EstimateError::NotExcited {
                    motor: motor_idx,
                    column,
                });
            }
            phi.column_mut(column).unscale_mut(*s);
        }
        // eq. (34), by SVD on the scaled columns.
        let solution = phi
            .clone()
            .svd(true, true)
            .solve(&target, 1e-12)
            .map_err(|_| EstimateError::Singular { motor: motor_idx })?;
        let residual = (&target - &phi * &solution).norm() / target.norm();
        let mut omega = [0.0; N_UNKNOWNS];
        for column in 0..N_UNKNOWNS {
            omega[column] = solution[column] / scale[column];
        }
        if !(omega.iter().all(|v| v.is_finite()) && residual.is_finite()) {
            return Err(EstimateError::Singular { motor: motor_idx });
        }
        let mut gain_poly = [0.0; GAIN_POLY_ORDER];
        for (j, g) in gain_poly.iter_mut().enumerate() {
            *g = -omega[j];
        }
        let eta2 = Vector3::from_column_slice(&omega[GAIN_POLY_ORDER..GAIN_POLY_ORDER + 3]);
        let eta1 = Vector3::from_column_slice(&omega[GAIN_POLY_ORDER + 3..GAIN_POLY_ORDER + 6]);
        let eta0 = Vector3::from_column_slice(&omega[GAIN_POLY_ORDER + 6..GAIN_POLY_ORDER + 9]);
        // eq. (35).
        let norm0 = eta0.norm_squared();
        motors.push(MotorEstimate {
            omega,
            tau2_s2: eta0.dot(&eta2) / norm0,
            tau1_s: eta0.dot(&eta1) / norm0,
            theta0: [eta0[0], eta0[1], eta0[2]],
            gain_poly,
            relative_residual: residual,
        });
    }
    Ok(DecouplerEstimate {
        motors: [motors[0], motors[1], motors[2]],
        q_filter_den: config.q_filter_den,
        n_samples: n_rows,
    })
}

/// Settings of the in-process excitation experiment.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ExcitationConfig {
    /// Controller rate \[Hz\]; seed 003 uses 0.2 ms steps.
    pub rate_hz: f64,
    /// Length of the experiment \[s\]; seed 003 simulates 1 s (5000 samples).
    pub duration_s: f64,
    /// Encoder resolution \[m or rad per count\].
    pub encoder_resolution_m: f64,
    /// Sample-to-command delay, as the plant-server's lockstep `virtual_latency_us` \[s\].
    pub command_latency_s: f64,
    /// RK4 substeps per plant interval.
    pub substeps: u32,
}

impl Default for ExcitationConfig {
    fn default() -> Self {
        Self {
            rate_hz: 5000.0,
            duration_s: 1.0,
            encoder_resolution_m: 1e-9,
            command_latency_s: 20e-6,
            substeps: 4,
        }
    }
}

/// Reference of the excitation experiment per DoF: `(amplitude [m or rad], frequency \[Hz\])`
/// sine components with distinct frequencies per DoF, from 1.3 Hz (large, to move the
/// motors over the force-constant curve) to 173 Hz (to separate the `s^2`, `s^3` and `s^4`
/// regressors, i.e. the lag and delay parameters).
pub const EXCITATION: [[(f64, f64); 5]; 3] = [
    [
        (150e-6, 1.3),
        (30e-6, 7.1),
        (20e-6, 23.0),
        (10e-6, 61.0),
        (10e-6, 137.0),
    ],
    [
        (600e-6, 1.7),
        (60e-6, 9.7),
        (30e-6, 29.0),
        (15e-6, 71.0),
        (10e-6, 151.0),
    ],
    [
        (600e-6, 2.3),
        (60e-6, 12.1),
        (30e-6, 37.0),
        (15e-6, 89.0),
        (10e-6, 173.0),
    ],
];

/// Runs the excitation experiment in-process: the `stage3` model with `plant_params` under
/// the `decoupled-k0` law (default loop design, `nominal_force_constant`), the reference
/// [`EXCITATION`], sampled and commanded as the plant-server does in lockstep (encoder
/// quantisation, the command applied `command_latency_s` after its sample).
pub fn run_excitation_experiment(
    plant_params: &Stage3Params,
    nominal_force_constant: f64,
    config: &ExcitationConfig,
) -> Result<ExperimentData, models::ModelError> {
    run_excitation_experiment_with(plant_params, plant_params, nominal_force_constant, config)
}

/// [`run_excitation_experiment`] with a controller whose nominal model (`law_params`: the
/// loop design's desired plant and `K_0`'s lengths) differs from the simulated plant
/// (`plant_params`).
pub fn run_excitation_experiment_with(
    plant_params: &Stage3Params,
    law_params: &Stage3Params,
    nominal_force_constant: f64,
    config: &ExcitationConfig,
) -> Result<ExperimentData, models::ModelError> {
    let period_s = 1.0 / config.rate_hz;
    let mut plant = Stage3::new(
        plant_params.clone(),
        Stage3Options {
            substeps: config.substeps,
        },
    )?;
    let mut law = DecoupledLaw::new_static(
        "decoupled-k0",
        &LoopDesign::default(),
        law_params,
        law_params.nominal_decoupling(),
        nominal_force_constant,
        period_s,
    );
    let n_samples = (config.duration_s * config.rate_hz).round() as usize;
    let mut data = ExperimentData {
        period_s,
        command_latency_s: config.command_latency_s,
        positions: Vec::with_capacity(n_samples),
        commands: Vec::with_capacity(n_samples),
    };
    let mut previous = models::DriveVoltages::default();
    let mut reference = ReferencePoint::default();
    let mut output = ControlOutput::default();
    let mut true_positions = [0.0; 3];
    for k in 0..n_samples {
        let time_s = k as f64 * period_s;
        plant.encoder_positions_m(&mut true_positions);
        let counts = true_positions.map(|p| (p / config.encoder_resolution_m).round() as i64);
        for (axis_idx, components) in EXCITATION.iter().enumerate() {
            reference.position_m[axis_idx] = components
                .iter()
                .map(|(amplitude, hz)| amplitude * (2.0 * std::f64::consts::PI * hz * time_s).sin())
                .sum();
        }
        let input = ControlInput {
            time_s,
            period_s,
            encoder_counts: &counts,
            encoder_resolution_m: config.encoder_resolution_m,
            current_d_a: &[0.0; 3],
            current_q_a: &[0.0; 3],
            reference: &reference,
        };
        law.step(&input, &mut output);
        let voltages = models::DriveVoltages {
            uq_v: output.uq_v,
            ..models::DriveVoltages::default()
        };
        if config.command_latency_s > 0.0 {
            plant.advance(&previous, config.command_latency_s);
        }
        plant.advance(&voltages, period_s - config.command_latency_s);
        previous = voltages;
        data.positions
            .push(counts.map(|c| c as f64 * config.encoder_resolution_m));
        data.commands
            .push([output.uq_v[0], output.uq_v[1], output.uq_v[2]]);
    }
    Ok(data)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn prefilter_derivatives_of_a_polynomial_settle_to_the_exact_values() {
        // y = t^3: Q^2 has unit DC gain, so after the transient s^2 Q^2 y -> 6 (t - lag) etc.
        // Check s^4 Q^2 y -> 0 and s^3 Q^2 y -> 6.
        let q2 = QSquared::new(SEED_Q_FILTER_DEN);
        let period = 2e-4;
        let y: Vec<f64> = (0..10_000).map(|k| (k as f64 * period).powi(3)).collect();
        let out = filter_positions(&q2, &y, period);
        // The last samples see the interpolation's end condition; look a little earlier.
        let last = out[out.len() - 10];
        assert!((last[1] - 6.0).abs() < 1e-4, "{last:?}");
        // Round-off in a state of size 8 is amplified by 1/c2^2 = 2e10.
        assert!(last[2].abs() < 1e-2, "{last:?}");
    }

    #[test]
    fn held_filter_has_unit_dc_gain() {
        let q2 = QSquared::new(SEED_Q_FILTER_DEN);
        let out = filter_held(&q2, &[2.5; 5000], 2e-4, 2e-5);
        assert!((out[4999] - 2.5).abs() < 1e-9, "{}", out[4999]);
    }
}
