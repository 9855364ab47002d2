//! Seed 000's proposed law: GSLQR plus virtual-centroid force feed-forward decoupling.
//!
//! Seed 000, eqs. (31)-(32) split each motor's thrust into a virtual centroid mass `M/2`,
//! its rail damping and a cross-coupling force:
//! `f1 - f_bc1 - f_xc = (M/2) y1'' + b1 y1'`, `f2 - f_bc2 + f_xc = (M/2) y2'' + b2 y2'`,
//! with (Eq_coupled)
//!
//! ```text
//! f_bc1 =  K_a/L^2 (y1 - y2) + (J - M l1 l2)/L^2 (y1'' - y2'') - M (l1 - l2)/(2 L) y1''
//! f_bc2 = -K_a/L^2 (y1 - y2) - (J - M l1 l2)/L^2 (y1'' - y2'') + M (l1 - l2)/(2 L) y2''
//! ```
//!
//! For the linear model (9)-(10) these identities hold exactly with `f_xc = 0` (checked in
//! the tests against `models::gantry6::linear_matrices`). The law adds the estimated
//! coupling forces, scaled by the FF gain (0.13 in the seed, "by experience"), to the GSLQR
//! output (seed 000, Figure 9): `u = -K eps + u_ff`.
//!
//! Two laws, one per reading of the force-to-voltage step:
//!
//! * `gslqr-ff` (the paper's form): Figure 9 adds `FF gain x f_bc` to the voltage command
//!   as drawn, the gain 0.13 multiplying the coupling force in newtons and the product
//!   added in volts, `u_ff = 0.13 [V/N] f_bc`. This is what the paper runs.
//! * `gslqr-ff-physical`: the force increment converted to volts through the motor model
//!   (7)-(8), `u = R i + k_e y' + L_a i'` with `i = f / k_t`. The feed-forward is an
//!   increment of force on top of the thrust the GSLQR already commands, so only the
//!   resistive term applies, `u_ff = gain R f_bc / k_t` (`R/k_t = 0.138 V/N`: about seven
//!   times weaker than the paper's form with the same gain). Adding `k_e y'` would
//!   compensate the back-EMF a second time (GSLQR has `y'` and `i` in its state), and
//!   `L_a i'` is negligible below the coil corner `R / L_a = 1657 rad/s`.
//!
//! The accelerations `y''` in `f_bc` (`ff_acceleration`):
//!
//! * `"model"` (default): the nominal model's prediction, rows 3-4 of `A x` with the
//!   estimated state `(y1, y2, v1, v2, i1, i2)` (velocities from the GSLQR observers,
//!   measured currents). Then `f_bc_i = k_t i_i - (M/2) y_i'' - b_i y_i'` needs no second
//!   derivative of the encoder, has no estimation lag, and its noise is that of the current
//!   sensors.
//! * `"observer"`: a second pair of [`KinematicObserver`]s with their own lower bandwidth
//!   (`ff_observer_bandwidth_hz`, 100 Hz), because the acceleration estimate amplifies
//!   encoder quantisation by the square of the bandwidth. Its lag (a 100 Hz observer
//!   behind a step's acceleration) costs much of the decoupling: on the step (34) near Y1
//!   the max |y1 - y2| is about twice that of `"model"` (`hil reproduce seed000` measures
//!   both, with the voltage noise of each).
//!
//! Positions in `f_bc` are the raw encoder positions.

use models::gantry6::Gantry6Params;
use nalgebra::SMatrix;
use serde::Deserialize;

use crate::config::{check_bandwidth, invalid, parse, LawConfigError, LawContext};
use crate::estimator::KinematicObserver;
use crate::gslqr::{default_q, default_r, feedback, GantryErrorState, GslqrOptions, GslqrParams};
use crate::law::{clamp_voltage, ControlInput, ControlLaw, ControlOutput};

/// Seed 000's FF gain for the decoupling forces (in the paper's form, volts per newton).
pub const SEED_FF_GAIN: f64 = 0.13;

/// How the coupling force becomes a voltage (see the module documentation).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FfConversion {
    /// `u_ff = gain f_bc`, the gain in V/N: seed 000's Figure 9 as drawn (`gslqr-ff`).
    Paper,
    /// `u_ff = gain (R / k_t) f_bc`: through the motor's resistance (`gslqr-ff-physical`).
    Physical,
}

/// Where the accelerations in the coupling forces come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FfAcceleration {
    /// Acceleration observers on the encoders.
    Observer,
    /// The nominal model's prediction from the estimated state.
    Model,
}
/// Default bandwidth of the acceleration observers \[Hz\].
pub const DEFAULT_FF_OBSERVER_BANDWIDTH_HZ: f64 = 100.0;

/// Coefficients of Eq_coupled for one load position, and the motor constants.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CouplingModel {
    /// `K_alpha / L^2` \[N/m\].
    pub stiffness_n_per_m: f64,
    /// `(J - M l1 l2) / L^2` \[kg\].
    pub relative_mass_kg: f64,
    /// `M (l1 - l2) / (2 L)` \[kg\].
    pub offset_mass_kg: f64,
    /// `R_a / k_t` per motor \[V/N\].
    pub volts_per_newton: [f64; 2],
    /// Rows 3-4 of the nominal `A(l1)`: the model's accelerations from the state.
    pub acceleration_rows: SMatrix<f64, 2, 6>,
}

impl CouplingModel {
    /// Coefficients for the gantry with the centroid at `l1_m` from Y1.
    pub fn new(params: &Gantry6Params, l1_m: f64) -> Self {
        let length_m = params.beam_length_m;
        let l2_m = length_m - l1_m;
        let mass_kg = params.mass_crossbeam_kg;
        let inertia_kg_m2 = params.inertia_kg_m2(l1_m); // seed 000, eq. (4)
        let l_sq = length_m * length_m;
        Self {
            stiffness_n_per_m: params.joint_stiffness_n_m_per_rad / l_sq,
            relative_mass_kg: (inertia_kg_m2 - mass_kg * l1_m * l2_m) / l_sq,
            offset_mass_kg: mass_kg * (l1_m - l2_m) / (2.0 * length_m),
            volts_per_newton: [
                params.resistance1_ohm / params.force_constant1_n_per_a,
                params.resistance2_ohm / params.force_constant2_n_per_a,
            ],
            acceleration_rows: models::gantry6::linear_matrices(params, l1_m)
                .0
                .fixed_rows::<2>(2)
                .into_owned(),
        }
    }

    /// The model's accelerations `(y1'', y2'')` for the state `x` (seed 000, eq. (11)).
    pub fn model_acceleration_m_s2(&self, x: &[f64; 6]) -> [f64; 2] {
        let mut acc = [0.0; 2];
        for (row, a) in acc.iter_mut().enumerate() {
            *a = (0..6)
                .map(|col| self.acceleration_rows[(row, col)] * x[col])
                .sum();
        }
        acc
    }

    /// `(f_bc1, f_bc2)` \[N\] (seed 000, Eq_coupled).
    pub fn coupling_forces_n(&self, y_m: [f64; 2], acc_m_s2: [f64; 2]) -> [f64; 2] {
        let spring_n = self.stiffness_n_per_m * (y_m[0] - y_m[1]);
        let relative_n = self.relative_mass_kg * (acc_m_s2[0] - acc_m_s2[1]);
        [
            spring_n + relative_n - self.offset_mass_kg * acc_m_s2[0],
            -spring_n - relative_n + self.offset_mass_kg * acc_m_s2[1],
        ]
    }
}

/// How the feed-forward of [`GslqrFf`] is formed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FfOptions {
    /// Gain on the decoupling forces (V/N in the paper's form, dimensionless physically).
    pub gain: f64,
    /// Force-to-voltage conversion.
    pub conversion: FfConversion,
    /// Source of the accelerations.
    pub acceleration: FfAcceleration,
    /// Bandwidth of the acceleration observers \[Hz\] (with `FfAcceleration::Observer`).
    pub observer_bandwidth_hz: f64,
}

/// GSLQR with virtual-centroid force feed-forward (seed 000, Figure 9).
#[derive(Debug, Clone)]
pub struct GslqrFf {
    k: SMatrix<f64, 2, 6>,
    state: GantryErrorState,
    acceleration_observers: [KinematicObserver; 2],
    coupling: CouplingModel,
    ff: FfOptions,
    voltage_limit_v: f64,
    last_feedforward_v: [f64; 2],
}

impl GslqrFf {
    /// A law with GSLQR gain `k`, the coupling model of the design load position and the
    /// feed-forward options.
    pub fn new(
        k: SMatrix<f64, 2, 6>,
        options: GslqrOptions,
        coupling: CouplingModel,
        ff: FfOptions,
    ) -> Self {
        Self {
            k,
            state: GantryErrorState::new(options.observer_bandwidth_hz),
            acceleration_observers: [KinematicObserver::new(ff.observer_bandwidth_hz); 2],
            coupling,
            ff,
            voltage_limit_v: options.voltage_limit_v.abs(),
            last_feedforward_v: [0.0; 2],
        }
    }

    /// The feed-forward voltages for measured positions and accelerations.
    pub fn feedforward_v(&self, y_m: [f64; 2], acc_m_s2: [f64; 2]) -> [f64; 2] {
        let f_bc = self.coupling.coupling_forces_n(y_m, acc_m_s2);
        let volts_per_newton = match self.ff.conversion {
            FfConversion::Paper => [1.0, 1.0],
            FfConversion::Physical => self.coupling.volts_per_newton,
        };
        [
            self.ff.gain * volts_per_newton[0] * f_bc[0],
            self.ff.gain * volts_per_newton[1] * f_bc[1],
        ]
    }

    /// The feed-forward part of the last output \[V\] (for measuring its noise).
    pub fn last_feedforward_v(&self) -> [f64; 2] {
        self.last_feedforward_v
    }
}

impl ControlLaw for GslqrFf {
    fn name(&self) -> &'static str {
        match self.ff.conversion {
            FfConversion::Paper => "gslqr-ff",
            FfConversion::Physical => "gslqr-ff-physical",
        }
    }

    fn step(&mut self, input: &ControlInput<'_>, output: &mut ControlOutput) {
        *output = ControlOutput::default();
        let Some(eps) = self.state.update(input) else {
            return;
        };
        let y_m = [input.position_m(0), input.position_m(1)];
        for (obs, y) in self.acceleration_observers.iter_mut().zip(y_m) {
            obs.update(y, input.period_s);
        }
        let acc_m_s2 = match self.ff.acceleration {
            FfAcceleration::Observer => [
                self.acceleration_observers[0].acceleration_m_s2(),
                self.acceleration_observers[1].acceleration_m_s2(),
            ],
            // eps carries the estimated velocities and the measured currents.
            FfAcceleration::Model => self
                .coupling
                .model_acceleration_m_s2(&[y_m[0], y_m[1], eps[2], eps[3], eps[4], eps[5]]),
        };
        let u_fb = feedback(&self.k, &eps); // seed 000, eq. (30)
        let u_ff = self.feedforward_v(y_m, acc_m_s2);
        self.last_feedforward_v = u_ff;
        output.uq_v[0] = clamp_voltage(u_fb[0] + u_ff[0], self.voltage_limit_v);
        output.uq_v[1] = clamp_voltage(u_fb[1] + u_ff[1], self.voltage_limit_v);
    }

    fn reset(&mut self) {
        self.state.reset();
        for obs in &mut self.acceleration_observers {
            obs.reset();
        }
        self.last_feedforward_v = [0.0; 2];
    }
}

fn default_ff_gain() -> f64 {
    SEED_FF_GAIN
}

/// `law = "gslqr-ff"` parameters: those of `gslqr` plus the feed-forward.
//
// The `gslqr` fields are repeated rather than `#[serde(flatten)]`ed from [`GslqrParams`]:
// serde does not support `flatten` with `deny_unknown_fields`, and the unknown-field message
// must list every field of this law.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GslqrFfParams {
    /// Diagonal of `Q`.
    #[serde(default = "default_q")]
    pub q: Vec<f64>,
    /// `R = r I2`.
    #[serde(default = "default_r")]
    pub r: f64,
    /// Design load position `l1` \[m\]; the plant's `load_position_m` by default.
    #[serde(default)]
    pub l1_m: Option<f64>,
    /// Velocity observer bandwidth \[Hz\]; 300 Hz (at most 0.2/T) by default.
    #[serde(default)]
    pub observer_bandwidth_hz: Option<f64>,
    /// Output clamp \[V\]; none by default.
    #[serde(default)]
    pub voltage_limit_v: Option<f64>,
    /// Gain on the decoupling forces `f_bc1`, `f_bc2`; seed 000's 0.13 by default.
    #[serde(default = "default_ff_gain")]
    pub ff_gain: f64,
    /// Bandwidth of the acceleration observers \[Hz\]; 100 Hz (at most 0.2/T) by default.
    #[serde(default)]
    pub ff_observer_bandwidth_hz: Option<f64>,
    /// Source of the accelerations in `f_bc`: `"model"` (default) or `"observer"`.
    #[serde(default = "default_ff_acceleration")]
    pub ff_acceleration: FfAcceleration,
}

fn default_ff_acceleration() -> FfAcceleration {
    FfAcceleration::Model
}

impl GslqrFfParams {
    /// The GSLQR part, checked as `gslqr` checks it.
    fn lqr(&self) -> GslqrParams {
        GslqrParams {
            q: self.q.clone(),
            r: self.r,
            l1_m: self.l1_m,
            observer_bandwidth_hz: self.observer_bandwidth_hz,
            voltage_limit_v: self.voltage_limit_v,
            integral_weight: None,
        }
    }
}

/// Builds `gslqr-ff`, the paper's form (an entry of [`crate::factory::build_law`]'s table).
pub(crate) fn build(
    params: &toml::Table,
    ctx: &LawContext,
) -> Result<Box<dyn ControlLaw>, LawConfigError> {
    build_with(params, ctx, "gslqr-ff", FfConversion::Paper)
}

/// Builds `gslqr-ff-physical`, the `R / k_t` conversion.
pub(crate) fn build_physical(
    params: &toml::Table,
    ctx: &LawContext,
) -> Result<Box<dyn ControlLaw>, LawConfigError> {
    build_with(params, ctx, "gslqr-ff-physical", FfConversion::Physical)
}

fn build_with(
    params: &toml::Table,
    ctx: &LawContext,
    law: &'static str,
    conversion: FfConversion,
) -> Result<Box<dyn ControlLaw>, LawConfigError> {
    let p: GslqrFfParams = parse(params)?;
    let setup = p.lqr().validate(ctx, law)?;
    if !p.ff_gain.is_finite() {
        return Err(invalid(
            "ff_gain",
            format!("must be finite (got {})", p.ff_gain),
        ));
    }
    let ff_observer_bandwidth_hz = check_bandwidth(
        "ff_observer_bandwidth_hz",
        p.ff_observer_bandwidth_hz,
        DEFAULT_FF_OBSERVER_BANDWIDTH_HZ,
        ctx,
    )?;
    let coupling = CouplingModel::new(&setup.design.params, setup.design.l1_m);
    Ok(Box::new(GslqrFf::new(
        setup.gain()?,
        setup.options,
        coupling,
        FfOptions {
            gain: p.ff_gain,
            conversion,
            acceleration: p.ff_acceleration,
            observer_bandwidth_hz: ff_observer_bandwidth_hz,
        },
    )))
}

#[cfg(test)]
mod tests {
    use super::*;
    use models::gantry6::linear_matrices;
    use nalgebra::SVector;

    #[test]
    fn eq_coupled_matches_the_linear_model_exactly() {
        // For any state, the accelerations of eq. (11) satisfy eqs. (31)-(32) with f_xc = 0:
        // f_i - (M/2) y_i'' - b_i y_i' = f_bc_i.
        let params = Gantry6Params::table1();
        for l1_m in [0.2, 0.4, 0.5, 0.7] {
            let (a, _b) = linear_matrices(&params, l1_m);
            let coupling = CouplingModel::new(&params, l1_m);
            let x = SVector::<f64, 6>::from_column_slice(&[1e-3, -2e-3, 0.3, -0.1, 1.5, -0.7]);
            let dx = a * x;
            let acc = [dx[2], dx[3]];
            let f_bc = coupling.coupling_forces_n([x[0], x[1]], acc);
            let m_half = params.mass_crossbeam_kg / 2.0;
            let f1 = params.force_constant1_n_per_a * x[4];
            let f2 = params.force_constant2_n_per_a * x[5];
            let lhs1 = f1 - m_half * acc[0] - params.damping1_n_s_per_m * x[2];
            let lhs2 = f2 - m_half * acc[1] - params.damping2_n_s_per_m * x[3];
            assert!(
                (lhs1 - f_bc[0]).abs() < 1e-9 * f1.abs().max(1.0),
                "l1={l1_m}: {lhs1} vs {}",
                f_bc[0]
            );
            assert!(
                (lhs2 - f_bc[1]).abs() < 1e-9 * f2.abs().max(1.0),
                "l1={l1_m}: {lhs2} vs {}",
                f_bc[1]
            );
        }
    }

    #[test]
    fn feedforward_is_the_gain_times_the_coupling_force_in_volts_or_through_r_over_kt() {
        let params = Gantry6Params::table1();
        let coupling = CouplingModel::new(&params, 0.2);
        let options = |conversion| FfOptions {
            gain: 0.5,
            conversion,
            acceleration: FfAcceleration::Observer,
            observer_bandwidth_hz: 100.0,
        };
        // Spring term only: K_a / L^2 * 1e-4 m = 8.2 N.
        let force_n = 52_520.0 / 0.64 * 1e-4;
        let paper = GslqrFf::new(
            SMatrix::zeros(),
            GslqrOptions::default(),
            coupling,
            options(FfConversion::Paper),
        );
        let u = paper.feedforward_v([1e-4, 0.0], [0.0, 0.0]);
        // The paper's form: the gain times newtons, added in volts.
        assert!((u[0] - 0.5 * force_n).abs() < 1e-12 && (u[1] + 0.5 * force_n).abs() < 1e-12);
        assert_eq!(paper.name(), "gslqr-ff");
        let physical = GslqrFf::new(
            SMatrix::zeros(),
            GslqrOptions::default(),
            coupling,
            options(FfConversion::Physical),
        );
        let u = physical.feedforward_v([1e-4, 0.0], [0.0, 0.0]);
        let expected = 0.5 * 8.4 / 61.0 * force_n;
        assert!((u[0] - expected).abs() < 1e-12 && (u[1] + expected).abs() < 1e-12);
        assert_eq!(physical.name(), "gslqr-ff-physical");
    }

    #[test]
    fn model_acceleration_gives_the_coupling_force_of_the_linear_model() {
        // With the model's accelerations, f_bc = k_t i - (M/2) y'' - b y' exactly.
        let params = Gantry6Params::table1();
        let coupling = CouplingModel::new(&params, 0.2);
        let x = [1e-3, -2e-3, 0.3, -0.1, 1.5, -0.7];
        let acc = coupling.model_acceleration_m_s2(&x);
        let (a, _b) = linear_matrices(&params, 0.2);
        let dx = a * SVector::<f64, 6>::from_column_slice(&x);
        assert!((acc[0] - dx[2]).abs() < 1e-9 && (acc[1] - dx[3]).abs() < 1e-9);
    }
}
