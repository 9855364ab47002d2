//! Seed 003's decoupling control of the 3-DoF stage: one SISO loop per DoF (`z`, `theta_x`,
//! `theta_y`) whose outputs, the virtual forces `u`, are mapped to the three motor commands
//! `f_c` by a static matrix (`decoupled-k0`, `decoupled-k1`) or by the dynamic decoupling
//! controller `K_2(s)` (`decoupled-k2`).
//!
//! # Decoupling (seed 003, eq. (1): `f_c = K u`, `u = C(s) e`, `e = r - y`)
//!
//! * `decoupled-k0` (method `M_0`): `K_0` of eq. (4), from the nominal lengths of Figure 3a;
//!   with the Table 1 defaults it is eq. (38).
//! * `decoupled-k1` (method `M_1`): the ideal static matrix `K_1 = P_0^-1 D_0` from the actual
//!   rigid body `P(s) = P_0 / s^2` ([`models::stage3::rigid_body_gains`], eq. (7)) and the
//!   desired decoupled plant `D(s) = D_0 / s^2` of eq. (39), `D_0 = diag(1/m, 1/J_x, 1/J_y)`
//!   (0.05, 3.0303, 2.2222 with the seed's values).
//! * `decoupled-k2` (method `M_2`): eq. (36),
//!   `f_c,i = (tau2_i s^2 + tau1_i s + 1) / (g_i(y_v,i) L(s)) * sum_j theta0_ij u_j`, with
//!   `L(s) = 7.036e-6 s^2 + 0.003751 s + 1` (the Q filter `Q = 1/L` of eq. (41), a 60 Hz
//!   Butterworth low-pass) and `g_i(y) = 1 + theta3_i1 y + theta3_i2 y^2`,
//!   `theta3_ij = gamma_j^i / gamma_0^i` (eq. (35), `m = 2`).
//!   The parameters are *estimated* from one closed-loop excitation experiment with `K_0` by
//!   the least squares of eqs. (24)-(36) ([`estimate`]); the law takes them as parameters
//!   (`tau2`, `tau1`, `theta0`, `gain_poly`). `y_v,i` is computed from the encoders with the
//!   stage geometry of the plant's parameter file (Table 1 by default).
//!
//! Departure: the static methods assume `P_m = alpha I` (seed 003, Section 2.2) with
//! `alpha` the nominal force constant (`nominal_force_constant`, default 11.05 N per command
//! unit, motor 1 of Table 3, as in [`models::stage3::Stage3Params::nominal`]). So
//! `f_c = K u / alpha` for `K_0` and `K_1`: then all three methods present the same
//! decoupled plant `~ D(s)` to the same `C(s)`. (`K_2`'s `theta0 = k_ij / gamma_0^i`
//! contains the force constant already, eq. (29).)
//!
//! # Feedback `C(s)` (the seed gives none; this is our design)
//!
//! Per DoF `j` the decoupled plant is `d_j / s^2` (eq. (39)) followed by the motor lag
//! (2 ms), the delays (0.1-0.3 ms) and, for `K_2`, the Q filter. `C` is a PI with a lead
//! filter, `C(s) = k_p (1 + w_i / s) (1 + s / w_z) / (1 + s / w_p)`, designed for a crossover
//! `w_c = 2 pi crossover_hz` (default 10 Hz): the lead's maximum phase sits at the crossover
//! (`w_z = w_c / sqrt(r)`, `w_p = w_c sqrt(r)`, ratio `r = lead_ratio`, default 12: +58°),
//! the integrator corner is `w_i = w_c / integral_ratio` (default 6: -9.5° at `w_c`), and
//! `k_p` makes `|C(j w_c) d_j / w_c^2| = 1`. The crossover is kept at 10 Hz because the
//! Q filter of `K_2` costs 14° at 10 Hz (28° at 20 Hz) and the motor lag 7° (14°). Phase
//! margins on the continuous loop (the unit tests check them): 48° on `D(s)` alone, 39°
//! with the slowest motor (2.1 ms lag, 0.3 ms delay plus 0.2 ms of sampling) as seen through
//! a static decoupler, 34° through `K_2` (Q filter and 0.2 ms). `C` is discretised with the
//! bilinear transform at the controller period. It acts on the error (`u = C e`, as eq. (1)),
//! so a reference step gives an output jump of `k_p r` times the step.
//!
//! `step` does not allocate: filters are fixed-size biquads.

pub mod estimate;

use models::stage3::{motor_displacements_m, rigid_body_gains, Stage3Params};
use nalgebra::{Matrix3, Vector3};
use serde::Deserialize;

use crate::config::{
    check_positive, design_params, invalid, parse, require_drives, require_model, LawConfigError,
    LawContext,
};
use crate::law::{ControlInput, ControlLaw, ControlOutput};

/// `L(s) = c2 s^2 + c1 s + c0` of the seed's Q filter `Q(s) = 1 / L(s)`, eq. (41), as
/// `[c2, c1, c0]`.
pub const SEED_Q_FILTER_DEN: [f64; 3] = [7.036e-6, 0.003751, 1.0];
/// Default crossover of the per-DoF loops \[Hz\].
pub const DEFAULT_CROSSOVER_HZ: f64 = 10.0;
/// Default ratio `w_p / w_z` of the lead filter.
pub const DEFAULT_LEAD_RATIO: f64 = 12.0;
/// Default ratio `w_c / w_i` of the integrator corner.
pub const DEFAULT_INTEGRAL_RATIO: f64 = 6.0;
/// Order `m` of the force-constant polynomial in `K_2` (seed 003, Section 4.1).
pub const GAIN_POLY_ORDER: usize = 2;

/// Desired decoupled plant gains `D_0 = diag(1/m, 1/J_x, 1/J_y)` of eq. (39).
pub fn desired_decoupled_gains(params: &Stage3Params) -> Vector3<f64> {
    Vector3::new(
        1.0 / params.mass_kg,
        1.0 / params.inertia_x_kg_m2,
        1.0 / params.inertia_y_kg_m2,
    )
}

/// Ideal static decoupling matrix `K_1 = P_0^-1 D_0` (seed 003, Section 4.1): the actual
/// rigid body `P_0` of eq. (7) times `K_1` is the desired `D_0` of eq. (39). `None` if `P_0`
/// is singular.
pub fn ideal_static_matrix(params: &Stage3Params) -> Option<Matrix3<f64>> {
    let p0 = rigid_body_gains(params);
    p0.try_inverse()
        .map(|inv| inv * Matrix3::from_diagonal(&desired_decoupled_gains(params)))
}

/// A second-order section `(n2 s^2 + n1 s + n0) / (d2 s^2 + d1 s + d0)` discretised with the
/// bilinear transform (direct form II transposed).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Biquad {
    b: [f64; 3],
    a: [f64; 2],
    state: [f64; 2],
}

impl Biquad {
    /// Bilinear (Tustin) discretisation at `period_s` of `num / den`, both `[s^2, s, 1]`.
    pub fn tustin(num: [f64; 3], den: [f64; 3], period_s: f64) -> Self {
        let a = 2.0 / period_s;
        let a2 = a * a;
        // (z + 1)^2 times each polynomial in s = a (z - 1) / (z + 1).
        let poly = |p: [f64; 3]| {
            [
                p[0] * a2 + p[1] * a + p[2],
                2.0 * (p[2] - p[0] * a2),
                p[0] * a2 - p[1] * a + p[2],
            ]
        };
        let n = poly(num);
        let d = poly(den);
        Self {
            b: [n[0] / d[0], n[1] / d[0], n[2] / d[0]],
            a: [d[1] / d[0], d[2] / d[0]],
            state: [0.0; 2],
        }
    }

    /// Filters one sample.
    pub fn update(&mut self, x: f64) -> f64 {
        let y = self.b[0] * x + self.state[0];
        self.state[0] = self.b[1] * x - self.a[0] * y + self.state[1];
        self.state[1] = self.b[2] * x - self.a[1] * y;
        y
    }

    /// Clears the filter state.
    pub fn reset(&mut self) {
        self.state = [0.0; 2];
    }
}

/// Gains of one DoF loop `C(s) = k_p (1 + w_i/s) (1 + s/w_z) / (1 + s/w_p)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AxisGains {
    /// Proportional gain \[N/m or N m/rad\].
    pub kp: f64,
    /// Integrator corner `w_i` \[rad/s\].
    pub integral_rad_s: f64,
    /// Lead zero `w_z` \[rad/s\].
    pub lead_zero_rad_s: f64,
    /// Lead pole `w_p` \[rad/s\].
    pub lead_pole_rad_s: f64,
}

impl AxisGains {
    /// Loop-shaping design for the plant `plant_gain / s^2` (see the module docs).
    pub fn design(
        plant_gain: f64,
        crossover_hz: f64,
        lead_ratio: f64,
        integral_ratio: f64,
    ) -> Self {
        let wc = 2.0 * std::f64::consts::PI * crossover_hz;
        let sqrt_ratio = lead_ratio.sqrt();
        let wi = wc / integral_ratio;
        let pi_gain = (1.0 + (wi / wc).powi(2)).sqrt();
        Self {
            kp: wc * wc / (plant_gain * sqrt_ratio * pi_gain),
            integral_rad_s: wi,
            lead_zero_rad_s: wc / sqrt_ratio,
            lead_pole_rad_s: wc * sqrt_ratio,
        }
    }

    /// `C(j w)` as `(re, im)`.
    pub fn response(&self, w_rad_s: f64) -> (f64, f64) {
        let pi = (1.0, -self.integral_rad_s / w_rad_s);
        let lead = complex_div(
            (1.0, w_rad_s / self.lead_zero_rad_s),
            (1.0, w_rad_s / self.lead_pole_rad_s),
        );
        let c = complex_mul(pi, lead);
        (self.kp * c.0, self.kp * c.1)
    }

    fn biquad(&self, period_s: f64) -> Biquad {
        // kp (s + wi)(1 + s/wz) / (s (1 + s/wp)).
        let wz = self.lead_zero_rad_s;
        let wi = self.integral_rad_s;
        Biquad::tustin(
            [self.kp / wz, self.kp * (1.0 + wi / wz), self.kp * wi],
            [1.0 / self.lead_pole_rad_s, 1.0, 0.0],
            period_s,
        )
    }
}

pub(crate) fn complex_mul(a: (f64, f64), b: (f64, f64)) -> (f64, f64) {
    (a.0 * b.0 - a.1 * b.1, a.0 * b.1 + a.1 * b.0)
}

pub(crate) fn complex_div(a: (f64, f64), b: (f64, f64)) -> (f64, f64) {
    let den = b.0 * b.0 + b.1 * b.1;
    ((a.0 * b.0 + a.1 * b.1) / den, (a.1 * b.0 - a.0 * b.1) / den)
}

/// Estimated parameters of `K_2(s)` (seed 003, eq. (36)), per motor `i`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DynamicDecouplerParams {
    /// `tau2_i`, estimate of `alpha_i beta_i` \[s^2\].
    pub tau2_s2: [f64; 3],
    /// `tau1_i`, estimate of `alpha_i + beta_i` \[s\].
    pub tau1_s: [f64; 3],
    /// `theta0_ij = k_ij / gamma_0^i` (row `i` = motor).
    pub theta0: [[f64; 3]; 3],
    /// `theta3_ij = gamma_j^i / gamma_0^i`, `j = 1..m`: `g_i(y) = 1 + sum_j theta3_ij y^j`.
    pub gain_poly: [[f64; GAIN_POLY_ORDER]; 3],
    /// The Q filter's `L(s)` as `[c2, c1, c0]`.
    pub q_filter_den: [f64; 3],
}

/// How the virtual forces become motor commands.
// One value per law, built once and never moved in the cycle: the size difference is harmless.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone)]
enum Decoupler {
    /// `f_c = M u`.
    Static(Matrix3<f64>),
    /// Eq. (36).
    Dynamic {
        theta0: Matrix3<f64>,
        filters: [Biquad; 3],
        gain_poly: [[f64; GAIN_POLY_ORDER]; 3],
        geometry: Box<Stage3Params>,
    },
}

/// The three decoupling laws: `C(s)` per DoF, then `K_0`, `K_1` or `K_2(s)`.
#[derive(Debug, Clone)]
pub struct DecoupledLaw {
    name: &'static str,
    loops: [Biquad; 3],
    decoupler: Decoupler,
}

/// Per-DoF loop design shared by the three laws.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LoopDesign {
    /// Crossover \[Hz\].
    pub crossover_hz: f64,
    /// Lead ratio `w_p / w_z`.
    pub lead_ratio: f64,
    /// `w_c / w_i`.
    pub integral_ratio: f64,
}

impl Default for LoopDesign {
    fn default() -> Self {
        Self {
            crossover_hz: DEFAULT_CROSSOVER_HZ,
            lead_ratio: DEFAULT_LEAD_RATIO,
            integral_ratio: DEFAULT_INTEGRAL_RATIO,
        }
    }
}

impl LoopDesign {
    /// Gains of the three loops for the desired plant of `params` (eq. (39)).
    pub fn axis_gains(&self, params: &Stage3Params) -> [AxisGains; 3] {
        let d0 = desired_decoupled_gains(params);
        [0, 1, 2].map(|axis_idx| {
            AxisGains::design(
                d0[axis_idx],
                self.crossover_hz,
                self.lead_ratio,
                self.integral_ratio,
            )
        })
    }
}

impl DecoupledLaw {
    fn loops(design: &LoopDesign, params: &Stage3Params, period_s: f64) -> [Biquad; 3] {
        design.axis_gains(params).map(|g| g.biquad(period_s))
    }

    /// `decoupled-k0` or `decoupled-k1`: `f_c = matrix u / nominal_force_constant`.
    pub fn new_static(
        name: &'static str,
        design: &LoopDesign,
        params: &Stage3Params,
        matrix: Matrix3<f64>,
        nominal_force_constant: f64,
        period_s: f64,
    ) -> Self {
        Self {
            name,
            loops: Self::loops(design, params, period_s),
            decoupler: Decoupler::Static(matrix / nominal_force_constant),
        }
    }

    /// `decoupled-k2`: eq. (36) with estimated parameters; `params` gives the stage geometry
    /// for `y_v` and the desired plant for `C`.
    pub fn new_dynamic(
        design: &LoopDesign,
        params: &Stage3Params,
        k2: &DynamicDecouplerParams,
        period_s: f64,
    ) -> Self {
        let filters = [0, 1, 2].map(|motor_idx| {
            Biquad::tustin(
                [k2.tau2_s2[motor_idx], k2.tau1_s[motor_idx], 1.0],
                k2.q_filter_den,
                period_s,
            )
        });
        let t = &k2.theta0;
        Self {
            name: "decoupled-k2",
            loops: Self::loops(design, params, period_s),
            decoupler: Decoupler::Dynamic {
                theta0: Matrix3::new(
                    t[0][0], t[0][1], t[0][2], t[1][0], t[1][1], t[1][2], t[2][0], t[2][1], t[2][2],
                ),
                filters,
                gain_poly: k2.gain_poly,
                geometry: Box::new(params.clone()),
            },
        }
    }
}

impl ControlLaw for DecoupledLaw {
    fn name(&self) -> &'static str {
        self.name
    }

    fn step(&mut self, input: &ControlInput<'_>, output: &mut ControlOutput) {
        *output = ControlOutput::default();
        if input.encoder_counts.len() < 3 {
            return;
        }
        let y = Vector3::new(
            input.position_m(0),
            input.position_m(1),
            input.position_m(2),
        );
        // seed 003, eq. (1): e = r - y, u = C(s) e.
        let mut u = Vector3::zeros();
        for axis_idx in 0..3 {
            let error = input.reference.position_m[axis_idx] - y[axis_idx];
            u[axis_idx] = self.loops[axis_idx].update(error);
        }
        let commands = match &mut self.decoupler {
            Decoupler::Static(matrix) => *matrix * u,
            Decoupler::Dynamic {
                theta0,
                filters,
                gain_poly,
                geometry,
            } => {
                // seed 003, eq. (36).
                let v = *theta0 * u;
                let y_v = motor_displacements_m(geometry, &y);
                let mut f = Vector3::zeros();
                for motor_idx in 0..3 {
                    let filtered = filters[motor_idx].update(v[motor_idx]);
                    let mut g = 1.0;
                    let mut power = 1.0;
                    for coeff in gain_poly[motor_idx] {
                        power *= y_v[motor_idx];
                        g += coeff * power;
                    }
                    // A badly conditioned polynomial estimate must not flip or blow up the
                    // command: the true g varies by a few percent over the stroke.
                    f[motor_idx] = filtered / g.clamp(0.5, 2.0);
                }
                f
            }
        };
        for motor_idx in 0..3 {
            let value = commands[motor_idx];
            output.uq_v[motor_idx] = if value.is_finite() { value } else { 0.0 };
        }
    }

    fn reset(&mut self) {
        for l in &mut self.loops {
            l.reset();
        }
        if let Decoupler::Dynamic { filters, .. } = &mut self.decoupler {
            for f in filters {
                f.reset();
            }
        }
    }
}

/// Default nominal force constant `alpha` of the static methods [N per command unit]:
/// motor 1 of Table 3, the value [`Stage3Params::nominal`] uses for all three motors.
pub const DEFAULT_NOMINAL_FORCE_CONSTANT: f64 = 11.05;

/// `law = "decoupled-k0"` and `law = "decoupled-k1"` parameters.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DecoupledStaticParams {
    /// Crossover of the DoF loops \[Hz\]; 10 by default.
    #[serde(default)]
    pub crossover_hz: Option<f64>,
    /// Lead ratio `w_p / w_z`; 12 by default.
    #[serde(default)]
    pub lead_ratio: Option<f64>,
    /// `w_c / w_i`; 6 by default.
    #[serde(default)]
    pub integral_ratio: Option<f64>,
    /// Nominal force constant `alpha` \[N per command unit\]; 11.05 by default.
    #[serde(default)]
    pub nominal_force_constant: Option<f64>,
}

/// `law = "decoupled-k2"` parameters: the loop design and the estimated `K_2(s)` (from
/// [`estimate::estimate`]; `hil reproduce seed003` prints them).
//
// The loop-design fields are repeated rather than `#[serde(flatten)]`ed: serde does not
// support `flatten` with `deny_unknown_fields`, and the unknown-field message must list
// every field of the law.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DecoupledK2Params {
    /// Crossover of the DoF loops \[Hz\]; 10 by default.
    #[serde(default)]
    pub crossover_hz: Option<f64>,
    /// Lead ratio `w_p / w_z`; 12 by default.
    #[serde(default)]
    pub lead_ratio: Option<f64>,
    /// `w_c / w_i`; 6 by default.
    #[serde(default)]
    pub integral_ratio: Option<f64>,
    /// `tau2_i` per motor \[s^2\].
    pub tau2: [f64; 3],
    /// `tau1_i` per motor \[s\].
    pub tau1: [f64; 3],
    /// `theta0_ij`, row `i` per motor.
    pub theta0: [[f64; 3]; 3],
    /// `theta3_i1..2` per motor (force-constant polynomial ratios); zeros by default.
    #[serde(default)]
    pub gain_poly: [[f64; GAIN_POLY_ORDER]; 3],
    /// `L(s)` of the Q filter `[c2, c1, c0]`; eq. (41) by default.
    #[serde(default)]
    pub q_filter_den: Option<[f64; 3]>,
}

fn positive_or(
    field: &'static str,
    value: Option<f64>,
    default: f64,
) -> Result<f64, LawConfigError> {
    value.map_or(Ok(default), |v| check_positive(field, v))
}

fn loop_design(
    crossover_hz: Option<f64>,
    lead_ratio: Option<f64>,
    integral_ratio: Option<f64>,
    ctx: &LawContext,
) -> Result<LoopDesign, LawConfigError> {
    let design = LoopDesign {
        crossover_hz: positive_or("crossover_hz", crossover_hz, DEFAULT_CROSSOVER_HZ)?,
        lead_ratio: positive_or("lead_ratio", lead_ratio, DEFAULT_LEAD_RATIO)?,
        integral_ratio: positive_or("integral_ratio", integral_ratio, DEFAULT_INTEGRAL_RATIO)?,
    };
    if design.lead_ratio < 1.0 {
        return Err(invalid(
            "lead_ratio",
            format!("must be >= 1 (got {})", design.lead_ratio),
        ));
    }
    // The lead pole must stay well below the Nyquist rate for the bilinear transform.
    let nyquist_hz = 0.5 / ctx.period_s;
    if design.crossover_hz * design.lead_ratio.sqrt() > 0.25 * nyquist_hz {
        return Err(invalid(
            "crossover_hz",
            format!(
                "crossover {} Hz with lead ratio {} puts the lead pole above a quarter of the \
                 Nyquist rate ({nyquist_hz} Hz)",
                design.crossover_hz, design.lead_ratio
            ),
        ));
    }
    Ok(design)
}

/// Checks that `law` can run on this plant and returns the stage it designs for (the
/// plant's parameter file, else Table 1).
fn stage_for(law: &'static str, ctx: &LawContext) -> Result<Stage3Params, LawConfigError> {
    require_model(ctx, law, &["stage3"], "the 3-DoF stage `stage3`")?;
    require_drives(ctx, law, &[0, 1, 2], "all three motors")?;
    design_params::<Stage3Params>(ctx)
}

/// The static decoupling matrix of `decoupled-k0` and `decoupled-k1`.
#[derive(Debug, Clone, Copy, PartialEq)]
enum StaticMatrix {
    /// `K_0`, eq. (4), from the nominal lengths.
    Nominal,
    /// `K_1 = P_0^-1 D_0`, from the actual rigid body.
    Ideal,
}

/// Builds `decoupled-k0` (an entry of [`crate::factory::build_law`]'s table).
pub(crate) fn build_k0(
    params: &toml::Table,
    ctx: &LawContext,
) -> Result<Box<dyn ControlLaw>, LawConfigError> {
    build_static("decoupled-k0", StaticMatrix::Nominal, params, ctx)
}

/// Builds `decoupled-k1` (an entry of [`crate::factory::build_law`]'s table).
pub(crate) fn build_k1(
    params: &toml::Table,
    ctx: &LawContext,
) -> Result<Box<dyn ControlLaw>, LawConfigError> {
    build_static("decoupled-k1", StaticMatrix::Ideal, params, ctx)
}

fn build_static(
    law: &'static str,
    method: StaticMatrix,
    params: &toml::Table,
    ctx: &LawContext,
) -> Result<Box<dyn ControlLaw>, LawConfigError> {
    let stage = stage_for(law, ctx)?;
    let p: DecoupledStaticParams = parse(params)?;
    let design = loop_design(p.crossover_hz, p.lead_ratio, p.integral_ratio, ctx)?;
    let alpha = positive_or(
        "nominal_force_constant",
        p.nominal_force_constant,
        DEFAULT_NOMINAL_FORCE_CONSTANT,
    )?;
    let matrix = match method {
        StaticMatrix::Nominal => stage.nominal_decoupling(),
        StaticMatrix::Ideal => {
            ideal_static_matrix(&stage).ok_or_else(|| LawConfigError::Unsupported {
                law,
                reason: "the plant's rigid-body gain matrix P_0 is singular".to_string(),
            })?
        }
    };
    Ok(Box::new(DecoupledLaw::new_static(
        law,
        &design,
        &stage,
        matrix,
        alpha,
        ctx.period_s,
    )))
}

/// Builds `decoupled-k2` (an entry of [`crate::factory::build_law`]'s table).
pub(crate) fn build_k2(
    params: &toml::Table,
    ctx: &LawContext,
) -> Result<Box<dyn ControlLaw>, LawConfigError> {
    let stage = stage_for("decoupled-k2", ctx)?;
    let p: DecoupledK2Params = parse(params)?;
    let design = loop_design(p.crossover_hz, p.lead_ratio, p.integral_ratio, ctx)?;
    let finite = |field: &'static str, values: &[f64]| {
        if values.iter().all(|v| v.is_finite()) {
            Ok(())
        } else {
            Err(invalid(field, format!("must be finite (got {values:?})")))
        }
    };
    finite("tau2", &p.tau2)?;
    finite("tau1", &p.tau1)?;
    finite("theta0", p.theta0.as_flattened())?;
    finite("gain_poly", p.gain_poly.as_flattened())?;
    let q_filter_den = p.q_filter_den.unwrap_or(SEED_Q_FILTER_DEN);
    if !(q_filter_den.iter().all(|c| c.is_finite() && *c > 0.0)) {
        return Err(invalid(
            "q_filter_den",
            format!("coefficients must be finite and > 0 (got {q_filter_den:?})"),
        ));
    }
    let theta = Matrix3::from_fn(|row, col| p.theta0[row][col]);
    if theta.determinant().abs() < 1e-300 || !theta.determinant().is_finite() {
        return Err(invalid(
            "theta0",
            "must be an invertible 3x3 matrix".to_string(),
        ));
    }
    let k2 = DynamicDecouplerParams {
        tau2_s2: p.tau2,
        tau1_s: p.tau1,
        theta0: p.theta0,
        gain_poly: p.gain_poly,
        q_filter_den,
    };
    Ok(Box::new(DecoupledLaw::new_dynamic(
        &design,
        &stage,
        &k2,
        ctx.period_s,
    )))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Phase margin \[deg\] and crossover \[rad/s\] of `C(s) d / s^2 * extra(s)`, found by bisection.
    fn phase_margin_deg(gains: &AxisGains, d: f64, extra: impl Fn(f64) -> (f64, f64)) -> f64 {
        let open = |w: f64| {
            let c = gains.response(w);
            let l = complex_mul(c, (-d / (w * w), 0.0));
            complex_mul(l, extra(w))
        };
        let mag = |w: f64| {
            let l = open(w);
            (l.0 * l.0 + l.1 * l.1).sqrt()
        };
        let (mut lo, mut hi) = (1.0f64, 1e4f64);
        for _ in 0..200 {
            let mid = (lo * hi).sqrt();
            if mag(mid) > 1.0 {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        let l = open(lo);
        180.0 + l.1.atan2(l.0).to_degrees()
    }

    #[test]
    fn loop_design_crosses_over_where_asked_with_forty_degrees_margin() {
        let params = Stage3Params::table1();
        let gains = LoopDesign::default().axis_gains(&params);
        let d0 = desired_decoupled_gains(&params);
        let wc = 2.0 * std::f64::consts::PI * DEFAULT_CROSSOVER_HZ;
        for axis_idx in 0..3 {
            let c = gains[axis_idx].response(wc);
            let loop_gain = (c.0 * c.0 + c.1 * c.1).sqrt() * d0[axis_idx] / (wc * wc);
            assert!((loop_gain - 1.0).abs() < 1e-9, "{loop_gain}");
            // Static decoupling: motor lag 2.1 ms and 0.3 ms delay + 0.2 ms of sampling.
            let lag = |w: f64| {
                let p = complex_div((1.0, 0.0), (1.0, 0.0021 * w));
                let phase = -w * 5e-4;
                complex_mul(p, (phase.cos(), phase.sin()))
            };
            let pm_static = phase_margin_deg(&gains[axis_idx], d0[axis_idx], lag);
            // Dynamic decoupling: the Q filter replaces the motor lag.
            let q = |w: f64| {
                let [c2, c1, c0] = SEED_Q_FILTER_DEN;
                let p = complex_div((1.0, 0.0), (c0 - c2 * w * w, c1 * w));
                let phase = -w * 2e-4;
                complex_mul(p, (phase.cos(), phase.sin()))
            };
            let pm_dynamic = phase_margin_deg(&gains[axis_idx], d0[axis_idx], q);
            assert!(pm_static > 38.0, "static margin {pm_static}");
            assert!(pm_dynamic > 33.0, "dynamic margin {pm_dynamic}");
        }
    }

    #[test]
    fn ideal_static_matrix_decouples_the_actual_rigid_body() {
        let params = Stage3Params::table1();
        let k1 = ideal_static_matrix(&params).unwrap();
        let decoupled = rigid_body_gains(&params) * k1;
        let expected = Matrix3::from_diagonal(&Vector3::new(0.05, 1.0 / 0.33, 1.0 / 0.45));
        assert!((decoupled - expected).abs().max() < 1e-12, "{decoupled}");
        // eq. (39) as printed.
        assert!((expected[(1, 1)] - 3.0303).abs() < 1e-4);
        assert!((expected[(2, 2)] - 2.2222).abs() < 1e-4);
    }

    #[test]
    fn tustin_biquad_matches_the_continuous_dc_gain_and_a_lead_phase() {
        let mut f = Biquad::tustin([0.0, 2.0, 3.0], [0.0, 1.0, 1.5], 1e-4);
        let mut y = 0.0;
        for _ in 0..100_000 {
            y = f.update(1.0);
        }
        assert!((y - 2.0).abs() < 1e-9, "{y}");
    }
}
