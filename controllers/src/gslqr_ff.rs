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
//! Force to voltage: the motor model (7)-(8) gives `u = R i + k_e y' + L_a i'` with
//! `i = f / k_t`. The feed-forward is an *increment* of force on top of the thrust the
//! GSLQR already commands, so we convert it with the resistive term only,
//! `u_ff = R f_ff / k_t`. Adding `k_e y'` here would compensate the whole back-EMF a second
//! time (GSLQR already has `y'` and `i` in its state and accounts for it), and `L_a i'`
//! is negligible below the coil corner `R / L_a = 1657 rad/s`.
//!
//! Accelerations `y''` come from a second pair of [`KinematicObserver`]s with their own
//! (lower) bandwidth, because the acceleration estimate amplifies encoder quantisation by
//! the square of the bandwidth. Positions in `f_bc` are the raw encoder positions.

use models::gantry6::Gantry6Params;
use nalgebra::SMatrix;
use serde::Deserialize;

use crate::config::{check_bandwidth, invalid, parse, LawConfigError, LawContext};
use crate::estimator::KinematicObserver;
use crate::gslqr::{default_q, default_r, feedback, GantryErrorState, GslqrOptions, GslqrParams};
use crate::law::{clamp_voltage, ControlInput, ControlLaw, ControlOutput};

/// Seed 000's FF gain for the decoupling forces.
pub const SEED_FF_GAIN: f64 = 0.13;
/// Default bandwidth of the acceleration observers [Hz].
pub const DEFAULT_FF_OBSERVER_BANDWIDTH_HZ: f64 = 100.0;

/// Coefficients of Eq_coupled for one load position, and the motor constants.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CouplingModel {
    /// `K_alpha / L^2` [N/m].
    pub stiffness_n_per_m: f64,
    /// `(J - M l1 l2) / L^2` [kg].
    pub relative_mass_kg: f64,
    /// `M (l1 - l2) / (2 L)` [kg].
    pub offset_mass_kg: f64,
    /// `R_a / k_t` per motor [V/N].
    pub volts_per_newton: [f64; 2],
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
        }
    }

    /// `(f_bc1, f_bc2)` [N] (seed 000, Eq_coupled).
    pub fn coupling_forces_n(&self, y_m: [f64; 2], acc_m_s2: [f64; 2]) -> [f64; 2] {
        let spring_n = self.stiffness_n_per_m * (y_m[0] - y_m[1]);
        let relative_n = self.relative_mass_kg * (acc_m_s2[0] - acc_m_s2[1]);
        [
            spring_n + relative_n - self.offset_mass_kg * acc_m_s2[0],
            -spring_n - relative_n + self.offset_mass_kg * acc_m_s2[1],
        ]
    }
}

/// GSLQR with virtual-centroid force feed-forward (seed 000, Figure 9).
#[derive(Debug, Clone)]
pub struct GslqrFf {
    k: SMatrix<f64, 2, 6>,
    state: GantryErrorState,
    acceleration_observers: [KinematicObserver; 2],
    coupling: CouplingModel,
    ff_gain: f64,
    voltage_limit_v: f64,
}

impl GslqrFf {
    /// A law with GSLQR gain `k`, the coupling model of the design load position, the FF
    /// gain and the bandwidth of the acceleration observers.
    pub fn new(
        k: SMatrix<f64, 2, 6>,
        options: GslqrOptions,
        coupling: CouplingModel,
        ff_gain: f64,
        ff_observer_bandwidth_hz: f64,
    ) -> Self {
        Self {
            k,
            state: GantryErrorState::new(options.observer_bandwidth_hz),
            acceleration_observers: [KinematicObserver::new(ff_observer_bandwidth_hz); 2],
            coupling,
            ff_gain,
            voltage_limit_v: options.voltage_limit_v.abs(),
        }
    }

    /// The feed-forward voltages for measured positions and accelerations.
    pub fn feedforward_v(&self, y_m: [f64; 2], acc_m_s2: [f64; 2]) -> [f64; 2] {
        let f_bc = self.coupling.coupling_forces_n(y_m, acc_m_s2);
        [
            self.ff_gain * self.coupling.volts_per_newton[0] * f_bc[0],
            self.ff_gain * self.coupling.volts_per_newton[1] * f_bc[1],
        ]
    }
}

impl ControlLaw for GslqrFf {
    fn name(&self) -> &'static str {
        "gslqr-ff"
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
        let acc_m_s2 = [
            self.acceleration_observers[0].acceleration_m_s2(),
            self.acceleration_observers[1].acceleration_m_s2(),
        ];
        let u_fb = feedback(&self.k, &eps); // seed 000, eq. (30)
        let u_ff = self.feedforward_v(y_m, acc_m_s2);
        output.uq_v[0] = clamp_voltage(u_fb[0] + u_ff[0], self.voltage_limit_v);
        output.uq_v[1] = clamp_voltage(u_fb[1] + u_ff[1], self.voltage_limit_v);
    }

    fn reset(&mut self) {
        self.state.reset();
        for obs in &mut self.acceleration_observers {
            obs.reset();
        }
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
    /// Design load position `l1` [m]; the plant's `load_position_m` by default.
    #[serde(default)]
    pub l1_m: Option<f64>,
    /// Velocity observer bandwidth [Hz]; 300 Hz (at most 0.2/T) by default.
    #[serde(default)]
    pub observer_bandwidth_hz: Option<f64>,
    /// Output clamp [V]; none by default.
    #[serde(default)]
    pub voltage_limit_v: Option<f64>,
    /// Gain on the decoupling forces `f_bc1`, `f_bc2`; seed 000's 0.13 by default.
    #[serde(default = "default_ff_gain")]
    pub ff_gain: f64,
    /// Bandwidth of the acceleration observers [Hz]; 100 Hz (at most 0.2/T) by default.
    #[serde(default)]
    pub ff_observer_bandwidth_hz: Option<f64>,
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
        }
    }
}

/// Builds `gslqr-ff` (an entry of [`crate::factory::build_law`]'s table).
pub(crate) fn build(
    params: &toml::Table,
    ctx: &LawContext,
) -> Result<Box<dyn ControlLaw>, LawConfigError> {
    let p: GslqrFfParams = parse(params)?;
    let setup = p.lqr().validate(ctx, "gslqr-ff")?;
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
        p.ff_gain,
        ff_observer_bandwidth_hz,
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
    fn feedforward_is_gain_times_resistive_voltage_of_the_coupling_force() {
        let params = Gantry6Params::table1();
        let coupling = CouplingModel::new(&params, 0.2);
        let law = GslqrFf::new(
            SMatrix::zeros(),
            GslqrOptions::default(),
            coupling,
            0.5,
            100.0,
        );
        let u = law.feedforward_v([1e-4, 0.0], [0.0, 0.0]);
        // Spring term only: K_a / L^2 * 1e-4 m, times R / k_t, times the gain.
        let expected = 0.5 * 8.4 / 61.0 * 52_520.0 / 0.64 * 1e-4;
        assert!((u[0] - expected).abs() < 1e-12 && (u[1] + expected).abs() < 1e-12);
    }
}
