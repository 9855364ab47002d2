//! Seed 000's Gantry Synchronization LQR (GSLQR) law, `u = -K eps` (eq. (30)), with the
//! gain designed by [`crate::gslqr_design`] (re-exported here), and its `law = "gslqr"`
//! parameters.
//!
//! Where we depart from the seed: the seed reads `y1'`, `y2'` from the plant; we estimate
//! them from the encoder counts with a [`KinematicObserver`] (a real drive has no velocity
//! sensor here). The seed's `eps` keeps the absolute velocities (not `y' - yd'`), so the
//! law lags a ramp; we keep that, as it is what the seed evaluates. An optional voltage
//! clamp models the amplifier's supply limit (the seed has none).
//!
//! ```
//! use controllers::gslqr::{design_gslqr, Gslqr, GslqrOptions, SEED_Q_DIAG, SEED_R};
//! use controllers::law::ControlLaw;
//! use models::gantry6::Gantry6Params;
//! let k = design_gslqr(&Gantry6Params::table1(), 0.2, SEED_Q_DIAG, SEED_R).unwrap();
//! let law = Gslqr::new(k, GslqrOptions::default());
//! assert_eq!(law.name(), "gslqr");
//! ```

use nalgebra::SMatrix;
use serde::Deserialize;

use crate::config::{
    check_bandwidth, check_limit, check_positive, gantry_design, invalid, parse, GantryDesign,
    LawConfigError, LawContext,
};
use crate::estimator::KinematicObserver;
use crate::law::{clamp_voltage, ControlInput, ControlLaw, ControlOutput};
// The design, re-exported: `controllers::gslqr::design_gslqr` and the rest stay valid.
pub use crate::gslqr_design::{
    design_gslqr, design_gslqr_integral, design_gslqr_report, parse_q_diag, ComplexPair,
    DesignError, GslqrDesign, GslqrDesignRequest, DOCUMENTED_INTEGRAL_WEIGHT, ERROR_STATE_NAMES,
    LENGTH_TOLERANCE_M, SEED_Q_DIAG, SEED_R,
};

/// Runtime options of the GSLQR law that are not part of the design.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GslqrOptions {
    /// Bandwidth of the velocity observers \[Hz\].
    pub observer_bandwidth_hz: f64,
    /// Symmetric clamp on each output voltage \[V\]; `f64::INFINITY` for none.
    pub voltage_limit_v: f64,
}

impl Default for GslqrOptions {
    fn default() -> Self {
        Self {
            observer_bandwidth_hz: DEFAULT_OBSERVER_BANDWIDTH_HZ,
            voltage_limit_v: f64::INFINITY,
        }
    }
}

/// Default bandwidth of the encoder velocity observers \[Hz\].
pub const DEFAULT_OBSERVER_BANDWIDTH_HZ: f64 = 300.0;

/// The error state of seed 000 estimated from the measurements, and the observers.
#[derive(Debug, Clone, Copy)]
pub(crate) struct GantryErrorState {
    pub(crate) observers: [KinematicObserver; 2],
}

impl GantryErrorState {
    pub(crate) fn new(observer_bandwidth_hz: f64) -> Self {
        Self {
            observers: [KinematicObserver::new(observer_bandwidth_hz); 2],
        }
    }

    /// Updates the observers and returns `eps` (seed 000, below eq. (18)), or `None` if the
    /// input has fewer than two encoders or currents.
    pub(crate) fn update(&mut self, input: &ControlInput<'_>) -> Option<[f64; 6]> {
        if input.encoder_counts.len() < 2 || input.current_q_a.len() < 2 {
            return None;
        }
        let y1_m = input.position_m(0);
        let y2_m = input.position_m(1);
        self.observers[0].update(y1_m, input.period_s);
        self.observers[1].update(y2_m, input.period_s);
        // Both channels carry the same yd (seed 000: x_d = (yd, yd, 0, 0, 0, 0)).
        let yd_m = input.reference.position_m[0];
        Some([
            y1_m - yd_m,
            y2_m - yd_m,
            self.observers[0].velocity_m_s(),
            self.observers[1].velocity_m_s(),
            input.current_q_a[0],
            input.current_q_a[1],
        ])
    }

    pub(crate) fn reset(&mut self) {
        for obs in &mut self.observers {
            obs.reset();
        }
    }
}

/// `u = -K eps` (seed 000, eq. (30)).
pub(crate) fn feedback(k: &SMatrix<f64, 2, 6>, eps: &[f64; 6]) -> [f64; 2] {
    let mut u = [0.0; 2];
    for (drive_idx, u_v) in u.iter_mut().enumerate() {
        let mut acc = 0.0;
        for (state_idx, e) in eps.iter().enumerate() {
            acc += k[(drive_idx, state_idx)] * e;
        }
        *u_v = -acc;
    }
    u
}

/// The GSLQR law (seed 000, eq. (30)) on drives 0 and 1, optionally with integral action.
#[derive(Debug, Clone)]
pub struct Gslqr {
    k: SMatrix<f64, 2, 6>,
    state: GantryErrorState,
    voltage_limit_v: f64,
    /// Gain on the integrated position errors (integral option), and their integrals \[m s\].
    integral: Option<(SMatrix<f64, 2, 2>, [f64; 2])>,
}

impl Gslqr {
    /// A law with gain `k` (from [`design_gslqr`]).
    pub fn new(k: SMatrix<f64, 2, 6>, options: GslqrOptions) -> Self {
        Self {
            k,
            state: GantryErrorState::new(options.observer_bandwidth_hz),
            voltage_limit_v: options.voltage_limit_v.abs(),
            integral: None,
        }
    }

    /// The law with integral action, `u = -K eps - K_i z`, `z' = (eps1, eps2)`, gains from
    /// [`design_gslqr_integral`].
    pub fn with_integral(
        k: SMatrix<f64, 2, 6>,
        k_integral: SMatrix<f64, 2, 2>,
        options: GslqrOptions,
    ) -> Self {
        Self {
            integral: Some((k_integral, [0.0; 2])),
            ..Self::new(k, options)
        }
    }

    /// The gain in use.
    pub fn gain(&self) -> &SMatrix<f64, 2, 6> {
        &self.k
    }
}

impl ControlLaw for Gslqr {
    fn name(&self) -> &'static str {
        "gslqr"
    }

    fn step(&mut self, input: &ControlInput<'_>, output: &mut ControlOutput) {
        *output = ControlOutput::default();
        let Some(eps) = self.state.update(input) else {
            return;
        };
        let mut u = feedback(&self.k, &eps);
        if let Some((k_integral, z)) = &mut self.integral {
            for (z_i, e) in z.iter_mut().zip(&eps[..2]) {
                *z_i += e * input.period_s;
            }
            for (drive_idx, u_v) in u.iter_mut().enumerate() {
                *u_v -= k_integral[(drive_idx, 0)] * z[0] + k_integral[(drive_idx, 1)] * z[1];
            }
        }
        output.uq_v[0] = clamp_voltage(u[0], self.voltage_limit_v);
        output.uq_v[1] = clamp_voltage(u[1], self.voltage_limit_v);
    }

    fn reset(&mut self) {
        self.state.reset();
        if let Some((_, z)) = &mut self.integral {
            *z = [0.0; 2];
        }
    }
}

/// Default of [`GslqrParams::q`] (and of `gslqr-ff`'s).
pub(crate) fn default_q() -> Vec<f64> {
    SEED_Q_DIAG.to_vec()
}

/// Default of [`GslqrParams::r`] (and of `gslqr-ff`'s).
pub(crate) fn default_r() -> f64 {
    SEED_R
}

/// `law = "gslqr"` parameters.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GslqrParams {
    /// Diagonal of `Q` for `(eps1, eps2, y1', y2', i1, i2)`; seed 000's by default.
    #[serde(default = "default_q")]
    pub q: Vec<f64>,
    /// `R = r I2`; seed 000's 0.02 by default.
    #[serde(default = "default_r")]
    pub r: f64,
    /// Design load position `l1` \[m\]; the plant's `load_position_m` by default.
    #[serde(default)]
    pub l1_m: Option<f64>,
    /// Velocity observer bandwidth \[Hz\]; 300 Hz (at most 0.2/T) by default.
    #[serde(default)]
    pub observer_bandwidth_hz: Option<f64>,
    /// Output clamp \[V\]; none by default (the plant clips to its bus voltage).
    #[serde(default)]
    pub voltage_limit_v: Option<f64>,
    /// Integral action (not in seed 000): the weight `q_int` on the integrated position
    /// errors in the augmented LQR ([`design_gslqr_integral`]); off by default.
    /// [`DOCUMENTED_INTEGRAL_WEIGHT`] (4898) is the documented choice.
    #[serde(default)]
    pub integral_weight: Option<f64>,
}

/// GSLQR parameters checked against the plant, ready for the design; `gslqr-ff` shares it.
pub(crate) struct LqrSetup {
    /// Nominal model and design load position.
    pub(crate) design: GantryDesign,
    /// Runtime options of the law.
    pub(crate) options: GslqrOptions,
    pub(crate) q_diag: [f64; 6],
    pub(crate) r: f64,
}

impl LqrSetup {
    /// The GSLQR gain for these parameters.
    pub(crate) fn gain(&self) -> Result<SMatrix<f64, 2, 6>, DesignError> {
        design_gslqr(&self.design.params, self.design.l1_m, self.q_diag, self.r)
    }
}

impl GslqrParams {
    /// Checks the parameters of `law` (`gslqr`, or the GSLQR part of `gslqr-ff`) for the
    /// plant of `ctx`.
    pub(crate) fn validate(
        &self,
        ctx: &LawContext,
        law: &'static str,
    ) -> Result<LqrSetup, LawConfigError> {
        let design = gantry_design(ctx, law, self.l1_m)?;
        let observer_bandwidth_hz = check_bandwidth(
            "observer_bandwidth_hz",
            self.observer_bandwidth_hz,
            DEFAULT_OBSERVER_BANDWIDTH_HZ,
            ctx,
        )?;
        let voltage_limit_v = match self.voltage_limit_v {
            Some(v) => check_limit("voltage_limit_v", v)?,
            None => f64::INFINITY,
        };
        Ok(LqrSetup {
            design,
            options: GslqrOptions {
                observer_bandwidth_hz,
                voltage_limit_v,
            },
            q_diag: q_array(&self.q)?,
            r: check_positive("r", self.r)?,
        })
    }
}

fn q_array(q: &[f64]) -> Result<[f64; 6], LawConfigError> {
    if q.len() != 6 {
        return Err(invalid("q", format!("expected 6 weights, got {}", q.len())));
    }
    let mut out = [0.0; 6];
    for (idx, (o, v)) in out.iter_mut().zip(q).enumerate() {
        if !(v.is_finite() && *v >= 0.0) {
            return Err(invalid(
                "q",
                format!("weight {idx} must be finite and >= 0 (got {v})"),
            ));
        }
        *o = *v;
    }
    Ok(out)
}

/// Builds `gslqr` (an entry of [`crate::factory::build_law`]'s table).
pub(crate) fn build(
    params: &toml::Table,
    ctx: &LawContext,
) -> Result<Box<dyn ControlLaw>, LawConfigError> {
    let p = parse::<GslqrParams>(params)?;
    let setup = p.validate(ctx, "gslqr")?;
    match p.integral_weight {
        None => Ok(Box::new(Gslqr::new(setup.gain()?, setup.options))),
        Some(q_int) => {
            let q_int = check_positive("integral_weight", q_int)?;
            let (k, k_integral) = design_gslqr_integral(
                &setup.design.params,
                setup.design.l1_m,
                setup.q_diag,
                setup.r,
                q_int,
            )?;
            Ok(Box::new(Gslqr::with_integral(k, k_integral, setup.options)))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::law::ReferencePoint;
    use models::gantry6::Gantry6Params;

    #[test]
    fn law_output_is_minus_k_times_error_state() {
        let k = design_gslqr(&Gantry6Params::table1(), 0.2, SEED_Q_DIAG, SEED_R).unwrap();
        let mut law = Gslqr::new(k, GslqrOptions::default());
        let mut reference = ReferencePoint::default();
        reference.position_m[0] = 0.1;
        reference.position_m[1] = 0.1;
        let counts = [50_000i64, 40_000];
        let currents = [0.5, -0.25];
        let input = ControlInput {
            time_s: 0.0,
            period_s: 1e-4,
            encoder_counts: &counts,
            encoder_resolution_m: 1e-6,
            current_d_a: &[0.0, 0.0],
            current_q_a: &currents,
            reference: &reference,
        };
        let mut out = ControlOutput::default();
        law.step(&input, &mut out);
        // First sample: velocities are initialised to zero.
        let eps = [0.05 - 0.1, 0.04 - 0.1, 0.0, 0.0, 0.5, -0.25];
        for drive_idx in 0..2 {
            let expected: f64 = -(0..6).map(|j| k[(drive_idx, j)] * eps[j]).sum::<f64>();
            assert!((out.uq_v[drive_idx] - expected).abs() < 1e-9 * expected.abs().max(1.0));
        }
        assert_eq!(out.uq_v[2], 0.0);
        // Too few channels: zero output, no panic.
        let short = ControlInput {
            encoder_counts: &counts[..1],
            ..input
        };
        law.step(&short, &mut out);
        assert_eq!(out, ControlOutput::default());
    }
}
