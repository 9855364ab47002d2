//! Seed 000's dual-drive gantry: the 6-state linear model of eqs. (1)-(12) with Table 1.
//!
//! Two DC-model PMLMs (Y1, Y2) push a crossbeam of mass `M` (load included) whose centroid
//! `C` sits `l1` from Y1 and `l2 = L - l1` from Y2; a joint stiffness `K_alpha` resists the
//! beam's small rotation `alpha = (y2 - y1) / L`. State `(y1, y2, y1', y2', i1, i2)`,
//! inputs `(u1, u2)`; `x' = A(l1) x + B u` (seed 000, eq. (11)).
//!
//! The seed's cases fix the centroid distance `l1` directly (0.2 m and 0.5 m, Tables 2-3),
//! as the paper states them. The load may instead move along the beam during a run
//! ([`LoadTrajectory`], the load's position `s(t)` from Y1's rail): then the centroid
//! follows from the masses, `l1 = ((M - M_l) L/2 + M_l s) / M` (it stays within
//! `[0.24, 0.56] m` for Table 1; the seed's 0.2 m is outside what a 10 kg load on a 15 kg
//! beam allows), `J` is eq. (4) at that `l1`, and the equations get the two terms a
//! moving centroid adds to eqs. (5)-(6) written in momentum form: `M y_C'' = F` with the
//! centroid `y_C = y1 + l1 alpha` moving along the beam (`2 l1' alpha' + l1'' alpha`), and
//! `d/dt (J alpha') = tau` (`J' alpha'`). See [`moving_load_matrix`].
//!
//! Plant effects the seed does not model (Coulomb friction, cogging, thrust ripple) come
//! from the parameter file's `[effects]` table ([`crate::effects`]); none by default.
//!
//! ```
//! use models::gantry6::{linear_matrices, Gantry6Params};
//! let (a, _b) = linear_matrices(&Gantry6Params::table1(), 0.2);
//! assert!((a[(2, 0)] + 5627.0).abs() < 0.5); // seed 000, printed A below Table 1
//! ```

use std::path::Path;

use nalgebra::{Matrix2, SMatrix, SVector, Vector2};
use serde::{Deserialize, Serialize};

use crate::effects::PlantEffects;
use crate::params::{self, Checker, ParamSet, ParamsError};
use crate::simulated::{check_substeps, padded, PlantModel, Simulated};
use crate::{
    ContinuousModel, DriveVoltages, ModelError, PlantInfo, PowerFlow, MAX_DRIVES, MAX_ENCODERS,
};

/// Number of states of the seed-000 model.
pub const N_STATES: usize = 6;

/// Physical parameters of seed 000, Table 1, with units in the field names.
///
/// Departures from the printed table, both unit typos: the rail damping is in N·s/m (the
/// table says N·m·s) and `K_alpha` is a torsional stiffness in N·m/rad (the table says N/m).
/// With these units the seed's a31..a46 are exactly `-W K`, `-W b`, `W k_t`, where
/// `W = G diag(1/M, 1/J) G^T` is the inverse mass matrix seen at the two motors; the
/// printed matrix confirms the numbers.
///
/// `k_t = 61 N/A` and `k_e = 49.6 V/(m/s)` are datasheet constants of a three-phase motor
/// (force per A rms, line-to-line peak back-EMF); their ratio is about `sqrt(1.5)`, and the
/// electrical power of eq. (8)'s port is `(k_t / k_e) u i`, which makes the model
/// power-consistent (see [`ContinuousModel::power_flow`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Gantry6Params {
    /// Mass of the crossbeam including the load, `M` \[kg\].
    pub mass_crossbeam_kg: f64,
    /// Mass of the load on the crossbeam, `M_l` \[kg\]; part of `M`, not added to it.
    pub mass_load_kg: f64,
    /// Length of the crossbeam between the two rails, `L` \[m\].
    pub beam_length_m: f64,
    /// Viscous damping of the Y1 rail, `b1` \[N·s/m\].
    pub damping1_n_s_per_m: f64,
    /// Viscous damping of the Y2 rail, `b2` \[N·s/m\].
    pub damping2_n_s_per_m: f64,
    /// Joint stiffness against beam rotation, `K_alpha` \[N·m/rad\].
    pub joint_stiffness_n_m_per_rad: f64,
    /// Thrust constant of the Y1 motor, `k_t1` \[N/A\].
    pub force_constant1_n_per_a: f64,
    /// Thrust constant of the Y2 motor, `k_t2` \[N/A\].
    pub force_constant2_n_per_a: f64,
    /// Back-EMF constant of the Y1 motor, `k_e1` \[V·s/m\].
    pub back_emf1_v_s_per_m: f64,
    /// Back-EMF constant of the Y2 motor, `k_e2` \[V·s/m\].
    pub back_emf2_v_s_per_m: f64,
    /// Coil inductance of the Y1 motor, `L_a1` \[H\].
    pub inductance1_h: f64,
    /// Coil inductance of the Y2 motor, `L_a2` \[H\].
    pub inductance2_h: f64,
    /// Coil resistance of the Y1 motor, `R_a1` \[Ohm\].
    pub resistance1_ohm: f64,
    /// Coil resistance of the Y2 motor, `R_a2` \[Ohm\].
    pub resistance2_ohm: f64,
    /// Effects the seed does not model, per drive (Y1, Y2); none by default.
    pub effects: PlantEffects,
}

impl Gantry6Params {
    /// The values of seed 000, Table 1.
    pub fn table1() -> Self {
        Self {
            mass_crossbeam_kg: 25.0,
            mass_load_kg: 10.0,
            beam_length_m: 0.8,
            damping1_n_s_per_m: 5.0,
            damping2_n_s_per_m: 5.0,
            joint_stiffness_n_m_per_rad: 52_520.0,
            force_constant1_n_per_a: 61.0,
            force_constant2_n_per_a: 61.0,
            back_emf1_v_s_per_m: 49.6,
            back_emf2_v_s_per_m: 49.6,
            inductance1_h: 5.07e-3,
            inductance2_h: 5.07e-3,
            resistance1_ohm: 8.4,
            resistance2_ohm: 8.4,
            effects: PlantEffects::default(),
        }
    }

    /// Reads and validates a parameter file; fields it omits keep their Table 1 values.
    pub fn from_toml_file(path: &Path) -> Result<Self, ParamsError> {
        params::load_toml_file(path)
    }

    /// Moment of inertia of the beam about its centroid for a given `l1`, `J` \[kg·m²\].
    pub fn inertia_kg_m2(&self, l1_m: f64) -> f64 {
        let l2_m = self.beam_length_m - l1_m;
        // seed 000, eq. (4) (equal to eq. (3) with l2 = L - l1).
        self.mass_crossbeam_kg / 3.0 * (l1_m * l1_m - l1_m * l2_m + l2_m * l2_m)
    }

    /// Centroid distance from Y1 `l1` for the load at `load_position_m` from Y1's rail
    /// \[m\]: the beam (`M - M_l`, uniform) and the load (`M_l`) weighted by their masses.
    pub fn centroid_m(&self, load_position_m: f64) -> f64 {
        let beam_kg = self.mass_crossbeam_kg - self.mass_load_kg;
        (beam_kg * 0.5 * self.beam_length_m + self.mass_load_kg * load_position_m)
            / self.mass_crossbeam_kg
    }

    /// `k_t / k_e` per motor: the factor on `u i` that gives the electrical power of the
    /// seed's datasheet constants (`sqrt(1.5)` for a motor with rms force constant and
    /// line-to-line back-EMF; 1.2298 for Table 1).
    pub fn electrical_power_factors(&self) -> [f64; 2] {
        [
            self.force_constant1_n_per_a / self.back_emf1_v_s_per_m,
            self.force_constant2_n_per_a / self.back_emf2_v_s_per_m,
        ]
    }

    /// The inverse mass matrix seen at the two motors, `W = G diag(1/M, 1/J) G^T` with
    /// `G = [[1, -l1], [1, l2]]`, for the centroid at `l1_m`.
    pub fn inverse_mass_matrix(&self, l1_m: f64) -> Matrix2<f64> {
        let l2_m = self.beam_length_m - l1_m;
        let inertia = self.inertia_kg_m2(l1_m);
        let mass = self.mass_crossbeam_kg;
        Matrix2::new(
            1.0 / mass + l1_m * l1_m / inertia,
            1.0 / mass - l1_m * l2_m / inertia,
            1.0 / mass - l1_m * l2_m / inertia,
            1.0 / mass + l2_m * l2_m / inertia,
        )
    }
}

impl Default for Gantry6Params {
    fn default() -> Self {
        Self::table1()
    }
}

impl ParamSet for Gantry6Params {
    fn validate(&self, file: &str) -> Result<(), ParamsError> {
        let check = Checker::new(file);
        check.positive("mass_crossbeam_kg", self.mass_crossbeam_kg)?;
        check.non_negative("mass_load_kg", self.mass_load_kg)?;
        check.require(
            "mass_load_kg",
            self.mass_load_kg,
            self.mass_load_kg < self.mass_crossbeam_kg,
            &format!(
                "< mass_crossbeam_kg ({}), which includes it",
                self.mass_crossbeam_kg
            ),
        )?;
        check.positive("beam_length_m", self.beam_length_m)?;
        check.non_negative("damping1_n_s_per_m", self.damping1_n_s_per_m)?;
        check.non_negative("damping2_n_s_per_m", self.damping2_n_s_per_m)?;
        check.non_negative(
            "joint_stiffness_n_m_per_rad",
            self.joint_stiffness_n_m_per_rad,
        )?;
        check.positive("force_constant1_n_per_a", self.force_constant1_n_per_a)?;
        check.positive("force_constant2_n_per_a", self.force_constant2_n_per_a)?;
        check.positive("back_emf1_v_s_per_m", self.back_emf1_v_s_per_m)?;
        check.positive("back_emf2_v_s_per_m", self.back_emf2_v_s_per_m)?;
        check.positive("inductance1_h", self.inductance1_h)?;
        check.positive("inductance2_h", self.inductance2_h)?;
        check.non_negative("resistance1_ohm", self.resistance1_ohm)?;
        check.non_negative("resistance2_ohm", self.resistance2_ohm)?;
        self.effects.validate(file, 2)
    }
}

/// State matrix `A` (6x6) and input matrix `B` (6x2) of seed 000, eq. (11), for the
/// centroid at `l1_m` from Y1 (`l2 = L - l1`).
///
/// Entries a31..a46 are the seed's formulas verbatim (with `J l1 + J l2` written `J L`);
/// rows 5-6 are the coil equations (8). `l1_m` should lie in `(0, L)`; the function does
/// not check it (it is called inside the integration loop) and never panics.
pub fn linear_matrices(
    params: &Gantry6Params,
    l1_m: f64,
) -> (SMatrix<f64, 6, 6>, SMatrix<f64, 6, 2>) {
    let p = params;
    let length_m = p.beam_length_m;
    let l1 = l1_m;
    let l2 = length_m - l1_m;
    let mass_kg = p.mass_crossbeam_kg;
    let inertia_kg_m2 = p.inertia_kg_m2(l1_m); // seed 000, eq. (4)
    let (b1, b2) = (p.damping1_n_s_per_m, p.damping2_n_s_per_m);
    let (kt1, kt2) = (p.force_constant1_n_per_a, p.force_constant2_n_per_a);
    let k_alpha = p.joint_stiffness_n_m_per_rad;

    // The seed's denominators: M l1 + M l2 = M L and J l1 + J l2 = J L.
    let m_l = mass_kg * length_m;
    let j_l = inertia_kg_m2 * length_m;

    let mut a = SMatrix::<f64, 6, 6>::zeros();
    a[(0, 2)] = 1.0;
    a[(1, 3)] = 1.0;
    // seed 000, a31..a36 (below eq. (12)).
    a[(2, 0)] = -k_alpha * l1 / j_l;
    a[(2, 1)] = k_alpha * l1 / j_l;
    a[(2, 2)] = -b1 * length_m / m_l - b1 * length_m * l1 * l1 / j_l;
    a[(2, 3)] = -b2 * length_m / m_l + b2 * length_m * l1 * l2 / j_l;
    a[(2, 4)] = kt1 * length_m / m_l + kt1 * length_m * l1 * l1 / j_l;
    a[(2, 5)] = kt2 * length_m / m_l - kt2 * length_m * l1 * l2 / j_l;
    // seed 000, a41..a46.
    a[(3, 0)] = k_alpha * l2 / j_l;
    a[(3, 1)] = -k_alpha * l2 / j_l;
    a[(3, 2)] = -b1 * length_m / m_l + b1 * length_m * l1 * l2 / j_l;
    a[(3, 3)] = -b2 * length_m / m_l - b2 * length_m * l2 * l2 / j_l;
    a[(3, 4)] = kt1 * length_m / m_l - kt1 * length_m * l1 * l2 / j_l;
    a[(3, 5)] = kt2 * length_m / m_l + kt2 * length_m * l2 * l2 / j_l;
    // seed 000, eq. (8): L_a i' = u - k_e y' - R_a i.
    a[(4, 2)] = -p.back_emf1_v_s_per_m / p.inductance1_h;
    a[(4, 4)] = -p.resistance1_ohm / p.inductance1_h;
    a[(5, 3)] = -p.back_emf2_v_s_per_m / p.inductance2_h;
    a[(5, 5)] = -p.resistance2_ohm / p.inductance2_h;

    let mut b = SMatrix::<f64, 6, 2>::zeros();
    b[(4, 0)] = 1.0 / p.inductance1_h;
    b[(5, 1)] = 1.0 / p.inductance2_h;
    (a, b)
}

/// How the load moves along the beam during a run: its position `s(t)` measured from Y1's
/// rail \[m\]. The centroid `l1` follows from the masses ([`Gantry6Params::centroid_m`]).
///
/// Both kinds start at `load_from_m` at `t = 0` and stay between `load_from_m` and
/// `load_to_m`, both inside the beam. In a TOML scenario:
/// `{ kind = "sinusoidal", load_from_m = 0.1, load_to_m = 0.7, period_s = 2.0 }`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum LoadTrajectory {
    /// Back and forth between the bounds at constant speed (a triangle wave). The
    /// reversals are instantaneous: their impulse (`l1''`) is not applied.
    ConstantVelocity {
        /// Start and first bound \[m\].
        load_from_m: f64,
        /// Second bound \[m\].
        load_to_m: f64,
        /// Speed along the beam \[m/s\].
        speed_m_per_s: f64,
    },
    /// `s(t) = from + (to - from) (1 - cos(2 pi t / T)) / 2`.
    Sinusoidal {
        /// Start and first bound \[m\].
        load_from_m: f64,
        /// Second bound \[m\].
        load_to_m: f64,
        /// Period of one full oscillation `T` \[s\].
        period_s: f64,
    },
}

impl LoadTrajectory {
    /// Load position from Y1's rail at time `t_s` \[m\]; times before 0 count as 0.
    pub fn position_m(&self, t_s: f64) -> f64 {
        self.kinematics(t_s).0
    }

    /// Position \[m\], velocity \[m/s\] and acceleration \[m/s²\] of the load at `t_s`.
    pub fn kinematics(&self, t_s: f64) -> (f64, f64, f64) {
        let t_s = t_s.max(0.0);
        match *self {
            Self::ConstantVelocity {
                load_from_m,
                load_to_m,
                speed_m_per_s,
            } => {
                let span_m = (load_to_m - load_from_m).abs();
                if span_m == 0.0 {
                    return (load_from_m, 0.0, 0.0);
                }
                let direction = (load_to_m - load_from_m).signum();
                let travelled_m = (speed_m_per_s * t_s) % (2.0 * span_m);
                let (offset_m, velocity) = if travelled_m <= span_m {
                    (travelled_m, speed_m_per_s)
                } else {
                    (2.0 * span_m - travelled_m, -speed_m_per_s)
                };
                (
                    load_from_m + offset_m * direction,
                    velocity * direction,
                    0.0,
                )
            }
            Self::Sinusoidal {
                load_from_m,
                load_to_m,
                period_s,
            } => {
                let rate_rad_s = 2.0 * std::f64::consts::PI / period_s;
                let half_span_m = 0.5 * (load_to_m - load_from_m);
                let (sin, cos) = (rate_rad_s * t_s).sin_cos();
                (
                    load_from_m + half_span_m * (1.0 - cos),
                    half_span_m * rate_rad_s * sin,
                    half_span_m * rate_rad_s * rate_rad_s * cos,
                )
            }
        }
    }

    /// Checks that both bounds lie strictly inside the beam `(0, beam_length_m)` and that
    /// the speed or period is positive.
    pub fn validate(&self, beam_length_m: f64) -> Result<(), ModelError> {
        let (from_m, to_m, rate, rate_name) = match *self {
            Self::ConstantVelocity {
                load_from_m,
                load_to_m,
                speed_m_per_s,
            } => (
                load_from_m,
                load_to_m,
                speed_m_per_s,
                "load_trajectory.speed_m_per_s",
            ),
            Self::Sinusoidal {
                load_from_m,
                load_to_m,
                period_s,
            } => (load_from_m, load_to_m, period_s, "load_trajectory.period_s"),
        };
        check_load_position("load_trajectory.load_from_m", from_m, beam_length_m)?;
        check_load_position("load_trajectory.load_to_m", to_m, beam_length_m)?;
        if !(rate.is_finite() && rate > 0.0) {
            return Err(ModelError::InvalidOption {
                option: rate_name.to_string(),
                reason: format!("must be finite and > 0 (got {rate})"),
            });
        }
        Ok(())
    }
}

/// The terms a moving centroid adds to `x' = A(l1) x + B u`, as a matrix `E` (rows 3-4,
/// columns `y1, y2, y1', y2'`) so that `x' = (A + E) x + B u`, for the centroid at `l1_m`
/// moving at `l1_rate_m_per_s` with acceleration `l1_accel_m_per_s2`.
///
/// From `M y_C'' = F` and `d/dt (J alpha') = tau` (seed 000, eqs. (5)-(6) in momentum form)
/// with `y1 = y_C - l1 alpha`, `y2 = y_C + l2 alpha`, `alpha = (y2 - y1) / L`:
///
/// ```text
/// y1'' = [A x + B u]_3 - (2 l1' alpha' + l1'' alpha) + l1 (J'/J) alpha'
/// y2'' = [A x + B u]_4 - (2 l1' alpha' + l1'' alpha) - l2 (J'/J) alpha'
/// ```
///
/// with `J' = M (l1 - l2) l1'` (eq. (4) differentiated). Zero for a load at rest.
pub fn moving_load_matrix(
    params: &Gantry6Params,
    l1_m: f64,
    l1_rate_m_per_s: f64,
    l1_accel_m_per_s2: f64,
) -> SMatrix<f64, 6, 6> {
    let length_m = params.beam_length_m;
    let l2_m = length_m - l1_m;
    let inertia = params.inertia_kg_m2(l1_m);
    let inertia_rate = params.mass_crossbeam_kg * (l1_m - l2_m) * l1_rate_m_per_s;
    // Coefficients of alpha' and alpha in each row; alpha = (y2 - y1)/L, alpha' likewise.
    let common_rate = -2.0 * l1_rate_m_per_s;
    let common_angle = -l1_accel_m_per_s2;
    let rate_terms = [
        common_rate + l1_m * inertia_rate / inertia,
        common_rate - l2_m * inertia_rate / inertia,
    ];
    let mut terms = SMatrix::<f64, 6, 6>::zeros();
    for (row_idx, rate_term) in rate_terms.iter().enumerate() {
        let row = 2 + row_idx;
        terms[(row, 0)] = -common_angle / length_m;
        terms[(row, 1)] = common_angle / length_m;
        terms[(row, 2)] = -rate_term / length_m;
        terms[(row, 3)] = rate_term / length_m;
    }
    terms
}
/// Fails unless `value_m` lies strictly inside `(0, beam_length_m)`; hgantry12 checks its
/// load position with it too.
pub(crate) fn check_load_position(
    option: &str,
    value_m: f64,
    beam_length_m: f64,
) -> Result<(), ModelError> {
    if value_m.is_finite() && value_m > 0.0 && value_m < beam_length_m {
        Ok(())
    } else {
        Err(ModelError::InvalidOption {
            option: option.to_string(),
            reason: format!("must lie in (0, {beam_length_m}) m, inside the beam (got {value_m})"),
        })
    }
}

/// Run options of [`Gantry6`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Gantry6Options {
    /// Centroid distance from Y1 \[m\], in `(0, L)`; used when `load_trajectory` is `None`.
    pub l1_m: f64,
    /// RK4 substeps per [`Plant::advance`](crate::Plant::advance) call, at least 1.
    pub substeps: u32,
    /// Moving load; overrides `l1_m` when set.
    pub load_trajectory: Option<LoadTrajectory>,
}

impl Default for Gantry6Options {
    /// Load centred on the Table 1 beam, 4 substeps, no motion.
    fn default() -> Self {
        Self {
            l1_m: 0.4,
            substeps: 4,
            load_trajectory: None,
        }
    }
}

const STATE_NAMES: &[&str] = &[
    "y1_m",
    "y2_m",
    "y1_dot_m_per_s",
    "y2_dot_m_per_s",
    "i1_a",
    "i2_a",
];
const ENCODER_NAMES: &[&str] = &["y1_m", "y2_m"];

/// The seed-000 gantry as a [`Plant`](crate::Plant): drive 0 is Y1 (`uq_v[0] = u1`), drive 1
/// is Y2.
pub type Gantry6 = Simulated<Gantry6Physics, N_STATES>;

/// The physics of [`Gantry6`]: `x' = A(l1(t)) x + B u` with the parameters and options the
/// plant was built with.
#[derive(Debug, Clone)]
pub struct Gantry6Physics {
    params: Gantry6Params,
    options: Gantry6Options,
    /// `A` at the fixed `l1`, used when the load does not move.
    a_fixed: SMatrix<f64, 6, 6>,
    b: SMatrix<f64, 6, 2>,
}

impl Gantry6 {
    /// Builds the plant at rest at the origin; validates the parameters and options.
    pub fn new(params: Gantry6Params, options: Gantry6Options) -> Result<Self, ModelError> {
        params.validate("Gantry6Params")?;
        check_substeps(options.substeps)?;
        match options.load_trajectory {
            Some(trajectory) => trajectory.validate(params.beam_length_m)?,
            None => check_load_position("l1_m", options.l1_m, params.beam_length_m)?,
        }
        let l1_start_m = options.load_trajectory.map_or(options.l1_m, |trajectory| {
            params.centroid_m(trajectory.position_m(0.0))
        });
        let (a_fixed, b) = linear_matrices(&params, l1_start_m);
        let physics = Gantry6Physics {
            params,
            options,
            a_fixed,
            b,
        };
        Ok(Self::from_model(
            physics,
            options.substeps,
            SVector::zeros(),
        ))
    }

    /// The parameters the plant was built with.
    pub fn params(&self) -> &Gantry6Params {
        &self.model().params
    }

    /// Centroid distance from Y1, `l1`, at time `t_s` \[m\].
    pub fn centroid_m(&self, t_s: f64) -> f64 {
        self.model().centroid(t_s).0
    }
}

impl Gantry6Physics {
    /// Centroid distance from Y1 at `t_s` \[m\], with its rate \[m/s\] and acceleration
    /// [m/s²]: the fixed `l1`, or the centroid of the moving load.
    fn centroid(&self, t_s: f64) -> (f64, f64, f64) {
        match self.options.load_trajectory {
            None => (self.options.l1_m, 0.0, 0.0),
            Some(trajectory) => {
                let p = &self.params;
                let (position_m, velocity, acceleration) = trajectory.kinematics(t_s);
                let share = p.mass_load_kg / p.mass_crossbeam_kg;
                (
                    p.centroid_m(position_m),
                    share * velocity,
                    share * acceleration,
                )
            }
        }
    }

    /// `A + E` at `t_s`: the fixed `A`, or `A(l1(t))` plus the moving-load terms.
    fn state_matrix(&self, t_s: f64) -> SMatrix<f64, 6, 6> {
        match self.options.load_trajectory {
            None => self.a_fixed,
            Some(_) => {
                // Rebuilt on the stack at each stage: ~80 flops, no allocation.
                let (l1_m, l1_rate, l1_accel) = self.centroid(t_s);
                let (a, _b) = linear_matrices(&self.params, l1_m);
                a + moving_load_matrix(&self.params, l1_m, l1_rate, l1_accel)
            }
        }
    }

    /// The forces of the plant effects on Y1 and Y2 beyond `k_t i` \[N\] and the extra
    /// back-EMF of the thrust ripple \[V\] (all 0 without effects).
    fn effect_terms(&self, state: &SVector<f64, N_STATES>) -> ([f64; 2], [f64; 2]) {
        let p = &self.params;
        let effects = &p.effects;
        let force_constants = [p.force_constant1_n_per_a, p.force_constant2_n_per_a];
        let back_emfs = [p.back_emf1_v_s_per_m, p.back_emf2_v_s_per_m];
        let mut forces_n = [0.0; 2];
        let mut emf_v = [0.0; 2];
        for drive_idx in 0..2 {
            let position_m = state[drive_idx];
            let speed_m_per_s = state[2 + drive_idx];
            let current_a = state[4 + drive_idx];
            let ripple = effects.ripple_factor(drive_idx, position_m).0 - 1.0;
            forces_n[drive_idx] = force_constants[drive_idx] * ripple * current_a
                + effects.cogging_n(drive_idx, position_m)
                + effects.friction_n(drive_idx, speed_m_per_s);
            emf_v[drive_idx] = back_emfs[drive_idx] * ripple * speed_m_per_s;
        }
        (forces_n, emf_v)
    }

    /// `x' = (A(l1(t)) + E(t)) x + B u` at time `t_s` (seed 000, eq. (11)), plus the plant
    /// effects.
    fn derivative_u(
        &self,
        t_s: f64,
        state: &SVector<f64, N_STATES>,
        u_v: &Vector2<f64>,
    ) -> SVector<f64, N_STATES> {
        let mut x_dot = self.state_matrix(t_s) * state + self.b * u_v;
        if !self.params.effects.is_none() {
            let (forces_n, emf_v) = self.effect_terms(state);
            let w = self.params.inverse_mass_matrix(self.centroid(t_s).0);
            let accel = w * Vector2::new(forces_n[0], forces_n[1]);
            x_dot[2] += accel[0];
            x_dot[3] += accel[1];
            x_dot[4] -= emf_v[0] / self.params.inductance1_h;
            x_dot[5] -= emf_v[1] / self.params.inductance2_h;
        }
        x_dot
    }
}

impl ContinuousModel<N_STATES> for Gantry6Physics {
    fn derivative(
        &self,
        t_s: f64,
        state: &SVector<f64, N_STATES>,
        voltages: &DriveVoltages,
    ) -> SVector<f64, N_STATES> {
        let u_v = Vector2::new(voltages.uq_v[0], voltages.uq_v[1]);
        self.derivative_u(t_s, state, &u_v)
    }

    /// `A(l1(t)) + E(t)`, plus the derivatives of the plant effects.
    fn jacobian(
        &self,
        t_s: f64,
        state: &SVector<f64, N_STATES>,
        _voltages: &DriveVoltages,
    ) -> Option<SMatrix<f64, N_STATES, N_STATES>> {
        let mut jacobian = self.state_matrix(t_s);
        let p = &self.params;
        let effects = &p.effects;
        if effects.is_none() {
            return Some(jacobian);
        }
        let w = p.inverse_mass_matrix(self.centroid(t_s).0);
        let force_constants = [p.force_constant1_n_per_a, p.force_constant2_n_per_a];
        let back_emfs = [p.back_emf1_v_s_per_m, p.back_emf2_v_s_per_m];
        let inductances = [p.inductance1_h, p.inductance2_h];
        for drive_idx in 0..2 {
            let position_m = state[drive_idx];
            let speed_m_per_s = state[2 + drive_idx];
            let current_a = state[4 + drive_idx];
            let (factor, slope) = effects.ripple_factor(drive_idx, position_m);
            // d (extra force of drive d) / d (y_d, y_d', i_d).
            let d_position = force_constants[drive_idx] * slope * current_a
                + effects.cogging_slope_n_per_m(drive_idx, position_m);
            let d_speed = effects.friction_slope_n_s_per_m(drive_idx, speed_m_per_s);
            let d_current = force_constants[drive_idx] * (factor - 1.0);
            for row_idx in 0..2 {
                let gain = w[(row_idx, drive_idx)];
                jacobian[(2 + row_idx, drive_idx)] += gain * d_position;
                jacobian[(2 + row_idx, 2 + drive_idx)] += gain * d_speed;
                jacobian[(2 + row_idx, 4 + drive_idx)] += gain * d_current;
            }
            let inductance = inductances[drive_idx];
            jacobian[(4 + drive_idx, drive_idx)] -=
                back_emfs[drive_idx] * slope * speed_m_per_s / inductance;
            jacobian[(4 + drive_idx, 2 + drive_idx)] -=
                back_emfs[drive_idx] * (factor - 1.0) / inductance;
        }
        Some(jacobian)
    }

    /// `1/2 y'^T W^-1 y' + 1/2 K_alpha (y2 - y1)^2 / L^2 + 1/2 sum c_i L_a i^2` plus the
    /// cogging potentials, with `W` the inverse mass matrix at the motors (see
    /// [`Gantry6Params`]) and `c_i = k_t / k_e` the electrical power factor. Conserved
    /// without damping, resistance and inputs (for a fixed load).
    fn stored_energy_j(&self, t_s: f64, state: &SVector<f64, N_STATES>) -> f64 {
        let p = &self.params;
        let w = p.inverse_mass_matrix(self.centroid(t_s).0);
        let velocity = Vector2::new(state[2], state[3]);
        let kinetic_j = match w.try_inverse() {
            Some(mass_matrix) => 0.5 * velocity.dot(&(mass_matrix * velocity)),
            None => f64::NAN,
        };
        let twist = (state[1] - state[0]) / p.beam_length_m;
        let spring_j = 0.5 * p.joint_stiffness_n_m_per_rad * twist * twist;
        let [c1, c2] = p.electrical_power_factors();
        let magnetic_j = 0.5
            * (c1 * p.inductance1_h * state[4] * state[4]
                + c2 * p.inductance2_h * state[5] * state[5]);
        let cogging_j =
            p.effects.cogging_energy_j(0, state[0]) + p.effects.cogging_energy_j(1, state[1]);
        kinetic_j + spring_j + magnetic_j + cogging_j
    }

    /// In: `sum c_i u_i i_i` (`c_i = k_t / k_e`, see [`Gantry6Params`]); dissipated: copper
    /// `sum c_i R_i i_i^2`, rail damping `sum b_i y_i'^2` and Coulomb friction.
    fn power_flow(
        &self,
        _t_s: f64,
        state: &SVector<f64, N_STATES>,
        voltages: &DriveVoltages,
    ) -> PowerFlow {
        let p = &self.params;
        let factors = p.electrical_power_factors();
        let resistances = [p.resistance1_ohm, p.resistance2_ohm];
        let dampings = [p.damping1_n_s_per_m, p.damping2_n_s_per_m];
        let mut flow = PowerFlow::default();
        for drive_idx in 0..2 {
            let current_a = state[4 + drive_idx];
            let speed_m_per_s = state[2 + drive_idx];
            flow.input_w += factors[drive_idx] * voltages.uq_v[drive_idx] * current_a;
            flow.dissipated_w +=
                factors[drive_idx] * resistances[drive_idx] * current_a * current_a
                    + dampings[drive_idx] * speed_m_per_s * speed_m_per_s
                    - p.effects.friction_n(drive_idx, speed_m_per_s) * speed_m_per_s;
        }
        flow
    }
}
impl PlantModel<N_STATES> for Gantry6Physics {
    const INFO: PlantInfo = PlantInfo {
        model: "gantry6",
        n_states: N_STATES,
        n_drives: 2,
        n_encoders: 2,
        state_names: STATE_NAMES,
        encoder_names: ENCODER_NAMES,
        sync_pair: Some((0, 1)),
    };

    fn encoder_positions_m(&self, state: &SVector<f64, N_STATES>) -> [f64; MAX_ENCODERS] {
        padded(&[state[0], state[1]])
    }

    /// The DC-model coils carry only the q current.
    fn motor_currents_a(
        &self,
        state: &SVector<f64, N_STATES>,
    ) -> ([f64; MAX_DRIVES], [f64; MAX_DRIVES]) {
        ([0.0; MAX_DRIVES], padded(&[state[4], state[5]]))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::params::parse_toml_str;
    use crate::Plant;

    fn voltages(u1_v: f64, u2_v: f64) -> DriveVoltages {
        let mut voltages = DriveVoltages::default();
        voltages.uq_v[0] = u1_v;
        voltages.uq_v[1] = u2_v;
        voltages
    }

    /// Asserts `actual` equals a value printed with `decimals` decimals, to that precision.
    fn assert_printed(actual: f64, printed: f64, decimals: i32, what: &str) {
        let half_ulp = 0.5 * 10f64.powi(-decimals) + 1e-12;
        assert!(
            (actual - printed).abs() <= half_ulp,
            "{what}: computed {actual}, seed prints {printed}"
        );
    }

    #[test]
    fn state_matrix_at_l1_0_2_matches_the_matrix_printed_in_seed_000() {
        let (a, _b) = linear_matrices(&Gantry6Params::table1(), 0.2);
        // (row, col, printed value, printed decimals), seed 000 below Table 1.
        let printed: &[(usize, usize, f64, i32)] = &[
            (2, 0, -5627.0, 0),
            (2, 1, 5627.0, 0),
            (2, 2, -0.286, 3),
            (2, 3, 0.057, 3),
            (2, 4, 3.486, 3),
            (2, 5, -0.697, 3),
            (3, 0, 16881.0, 0),
            (3, 1, -16881.0, 0),
            (3, 2, 0.057, 3),
            (3, 3, -0.971, 3),
            (3, 4, -0.697, 3),
            (3, 5, 11.85, 2),
            (4, 2, -9783.0, 0),
            (4, 4, -1657.0, 0),
            (5, 3, -9783.0, 0),
            (5, 5, -1657.0, 0),
            (0, 2, 1.0, 0),
            (1, 3, 1.0, 0),
        ];
        let mut n_nonzero = 0;
        for &(row, col, value, decimals) in printed {
            assert_printed(a[(row, col)], value, decimals, &format!("a[{row},{col}]"));
        }
        for value in a.iter() {
            if *value != 0.0 {
                n_nonzero += 1;
            }
        }
        assert_eq!(
            n_nonzero,
            printed.len(),
            "A has entries the seed prints as 0"
        );
    }

    #[test]
    fn input_matrix_feeds_each_coil_with_one_over_inductance() {
        let (_a, b) = linear_matrices(&Gantry6Params::table1(), 0.2);
        let mut expected = SMatrix::<f64, 6, 2>::zeros();
        expected[(4, 0)] = 1.0 / 5.07e-3;
        expected[(5, 1)] = 1.0 / 5.07e-3;
        assert_eq!(b, expected);
    }

    #[test]
    fn mirrored_load_position_swaps_the_two_motors() {
        let params = Gantry6Params::table1();
        let (a_left, _) = linear_matrices(&params, 0.2);
        let (a_right, _) = linear_matrices(&params, 0.6);
        // Swapping y1<->y2, y1'<->y2', i1<->i2 must map A(l1) onto A(L - l1).
        let swap = [1, 0, 3, 2, 5, 4];
        for row in 0..6 {
            for col in 0..6 {
                let mirrored = a_left[(swap[row], swap[col])];
                assert!(
                    (mirrored - a_right[(row, col)]).abs() <= 1e-9 * (1.0 + mirrored.abs()),
                    "[{row},{col}] {mirrored} vs {}",
                    a_right[(row, col)]
                );
            }
        }
    }

    #[test]
    fn seed_entries_equal_the_inverse_mass_matrix_form() {
        // a33..a36 are -W diag(b) and W k_t with W = G diag(1/M, 1/J) G^T: a physical check
        // that the seed's formulas are transcribed with the right signs.
        let params = Gantry6Params::table1();
        let l1_m = 0.27;
        let l2_m = params.beam_length_m - l1_m;
        let inertia = params.inertia_kg_m2(l1_m);
        let mass = params.mass_crossbeam_kg;
        let w11 = 1.0 / mass + l1_m * l1_m / inertia;
        let w12 = 1.0 / mass - l1_m * l2_m / inertia;
        let w22 = 1.0 / mass + l2_m * l2_m / inertia;
        let (a, _) = linear_matrices(&params, l1_m);
        let close = |x: f64, y: f64| (x - y).abs() < 1e-9 * (1.0 + y.abs());
        assert!(close(a[(2, 2)], -5.0 * w11));
        assert!(close(a[(2, 3)], -5.0 * w12));
        assert!(close(a[(3, 3)], -5.0 * w22));
        assert!(close(a[(2, 4)], 61.0 * w11));
        assert!(close(a[(3, 4)], 61.0 * w12));
        assert!(close(a[(3, 5)], 61.0 * w22));
    }

    #[test]
    fn load_outside_the_beam_is_rejected() {
        for l1_m in [0.0, 0.8, -0.1, 1.0, f64::NAN] {
            let options = Gantry6Options {
                l1_m,
                ..Gantry6Options::default()
            };
            let err = Gantry6::new(Gantry6Params::table1(), options).unwrap_err();
            assert!(err.to_string().contains("l1_m"), "{err}");
        }
        let options = Gantry6Options {
            load_trajectory: Some(LoadTrajectory::Sinusoidal {
                load_from_m: 0.2,
                load_to_m: 0.9,
                period_s: 1.0,
            }),
            ..Gantry6Options::default()
        };
        let err = Gantry6::new(Gantry6Params::table1(), options).unwrap_err();
        assert!(
            err.to_string().contains("load_trajectory.load_to_m"),
            "{err}"
        );
    }

    #[test]
    fn zero_substeps_is_rejected() {
        let options = Gantry6Options {
            substeps: 0,
            ..Gantry6Options::default()
        };
        assert!(Gantry6::new(Gantry6Params::table1(), options).is_err());
    }

    #[test]
    fn equal_voltages_with_centred_load_reach_the_electromechanical_terminal_speed() {
        // Steady state per motor: k_t i = b v and u = k_e v + R i  =>  v = u / (k_e + R b / k_t).
        let mut plant = Gantry6::new(Gantry6Params::table1(), Gantry6Options::default()).unwrap();
        let u_v = 10.0;
        for _ in 0..20_000 {
            plant.advance(&voltages(u_v, u_v), 1e-4);
        }
        let expected_m_per_s = u_v / (49.6 + 8.4 * 5.0 / 61.0);
        let x = plant.state_vector();
        assert!(
            (x[2] - expected_m_per_s).abs() < 1e-6 * expected_m_per_s,
            "v1 = {}",
            x[2]
        );
        assert_eq!(x[0], x[1], "centred load must keep y1 == y2 exactly");
        let expected_current_a = 5.0 * expected_m_per_s / 61.0;
        assert!((x[4] - expected_current_a).abs() < 1e-6, "i1 = {}", x[4]);
    }

    #[test]
    fn load_near_y1_makes_the_y2_side_lead_under_equal_voltages() {
        let options = Gantry6Options {
            l1_m: 0.2,
            ..Gantry6Options::default()
        };
        let mut plant = Gantry6::new(Gantry6Params::table1(), options).unwrap();
        for _ in 0..50 {
            plant.advance(&voltages(20.0, 20.0), 1e-4);
        }
        let mut encoders = [0.0; 2];
        plant.encoder_positions_m(&mut encoders);
        assert!(
            encoders[1] > encoders[0],
            "y1 = {}, y2 = {}",
            encoders[0],
            encoders[1]
        );
    }

    #[test]
    fn triangle_trajectory_reflects_at_its_bounds() {
        let trajectory = LoadTrajectory::ConstantVelocity {
            load_from_m: 0.6,
            load_to_m: 0.2,
            speed_m_per_s: 0.1,
        };
        let expect = [
            (0.0, 0.6),
            (1.0, 0.5),
            (4.0, 0.2),
            (5.0, 0.3),
            (8.0, 0.6),
            (9.0, 0.5),
            (-1.0, 0.6),
        ];
        for (t_s, l1_m) in expect {
            assert!(
                (trajectory.position_m(t_s) - l1_m).abs() < 1e-12,
                "t = {t_s}"
            );
        }
        let sine = LoadTrajectory::Sinusoidal {
            load_from_m: 0.2,
            load_to_m: 0.6,
            period_s: 2.0,
        };
        assert!((sine.position_m(0.0) - 0.2).abs() < 1e-12);
        assert!((sine.position_m(1.0) - 0.6).abs() < 1e-12);
        assert!((sine.position_m(0.5) - 0.4).abs() < 1e-12);
    }

    #[test]
    fn a_standing_trajectory_reproduces_the_fixed_load_bit_for_bit() {
        // The load standing 0.3 m from Y1's rail puts the centroid at centroid_m(0.3).
        let fixed = Gantry6Options {
            l1_m: Gantry6Params::table1().centroid_m(0.3),
            ..Gantry6Options::default()
        };
        let standing = Gantry6Options {
            load_trajectory: Some(LoadTrajectory::ConstantVelocity {
                load_from_m: 0.3,
                load_to_m: 0.3,
                speed_m_per_s: 1.0,
            }),
            ..fixed
        };
        let mut plant_fixed = Gantry6::new(Gantry6Params::table1(), fixed).unwrap();
        let mut plant_standing = Gantry6::new(Gantry6Params::table1(), standing).unwrap();
        for step_idx in 0..500 {
            let u = voltages((step_idx as f64 * 0.01).sin() * 30.0, 12.0);
            plant_fixed.advance(&u, 1e-4);
            plant_standing.advance(&u, 1e-4);
        }
        assert_eq!(plant_fixed.state(), plant_standing.state());
    }

    #[test]
    fn a_moving_load_changes_the_synchronisation_error() {
        // The load sweeps from the Y1 side to the Y2 side: the leading side must swap.
        let options = Gantry6Options {
            load_trajectory: Some(LoadTrajectory::ConstantVelocity {
                load_from_m: 0.1,
                load_to_m: 0.7,
                speed_m_per_s: 0.6,
            }),
            ..Gantry6Options::default()
        };
        let mut plant = Gantry6::new(Gantry6Params::table1(), options).unwrap();
        let mut first_error_m = None;
        let mut encoders = [0.0; 2];
        for step_idx in 0..10_000 {
            // A 5 Hz square wave in voltage keeps the axis accelerating back and forth.
            let u_v = if (step_idx / 1000) % 2 == 0 {
                20.0
            } else {
                -20.0
            };
            plant.advance(&voltages(u_v, u_v), 1e-4);
            if step_idx == 400 {
                plant.encoder_positions_m(&mut encoders);
                first_error_m = Some((encoders[1] - encoders[0]) * u_v.signum());
            }
        }
        assert!(
            first_error_m.unwrap() > 0.0,
            "Y2 leads while the load is near Y1"
        );
        // At t = 1 s the load has reached 0.7 m (near Y2); restarted from rest, Y1 must lead now.
        let mut late = plant.clone();
        late.set_state(&[0.0; 6]);
        for _ in 0..400 {
            late.advance(&voltages(20.0, 20.0), 1e-4);
        }
        late.encoder_positions_m(&mut encoders);
        assert!(
            encoders[0] > encoders[1],
            "y1 = {}, y2 = {}",
            encoders[0],
            encoders[1]
        );
    }

    #[test]
    fn the_centroid_stays_within_what_the_masses_allow() {
        // 15 kg beam, 10 kg load: l1 = (15 * 0.4 + 10 s) / 25 lies in [0.24, 0.56] m.
        let params = Gantry6Params::table1();
        assert!((params.centroid_m(0.0) - 0.24).abs() < 1e-12);
        assert!((params.centroid_m(0.8) - 0.56).abs() < 1e-12);
        assert!((params.centroid_m(0.4) - 0.4).abs() < 1e-12);
    }

    #[test]
    fn a_moving_load_conserves_centroid_momentum_and_obeys_the_angular_momentum_law() {
        // No external force (no damping, no currents): M y_C'' = 0 with the moving centroid
        // y_C = y1 + l1 alpha, and d/dt (J alpha') = -K_alpha alpha.
        let mut params = Gantry6Params::table1();
        params.damping1_n_s_per_m = 0.0;
        params.damping2_n_s_per_m = 0.0;
        let trajectory = LoadTrajectory::Sinusoidal {
            load_from_m: 0.1,
            load_to_m: 0.7,
            period_s: 0.9,
        };
        let options = Gantry6Options {
            load_trajectory: Some(trajectory),
            ..Gantry6Options::default()
        };
        let plant = Gantry6::new(params.clone(), options).unwrap();
        let length_m = params.beam_length_m;
        let share = params.mass_load_kg / params.mass_crossbeam_kg;
        for (t_s, y2_m, v1, v2) in [
            (0.1, 1e-3, 0.3, -0.2),
            (0.37, -4e-4, -1.0, 0.5),
            (0.61, 2e-3, 0.05, 0.9),
        ] {
            let state = SVector::<f64, 6>::from_column_slice(&[0.0, y2_m, v1, v2, 0.0, 0.0]);
            let x_dot = plant.derivative(t_s, &state, &DriveVoltages::default());
            let (s_m, s_rate, s_accel) = trajectory.kinematics(t_s);
            let (l1, l1_rate, l1_accel) = (params.centroid_m(s_m), share * s_rate, share * s_accel);
            let alpha = y2_m / length_m;
            let alpha_rate = (v2 - v1) / length_m;
            let alpha_accel = (x_dot[3] - x_dot[2]) / length_m;
            let centroid_accel =
                x_dot[2] + l1 * alpha_accel + 2.0 * l1_rate * alpha_rate + l1_accel * alpha;
            assert!(
                centroid_accel.abs() < 1e-9,
                "t = {t_s}: y_C'' = {centroid_accel}"
            );
            let inertia = params.inertia_kg_m2(l1);
            let inertia_rate = params.mass_crossbeam_kg * (2.0 * l1 - length_m) * l1_rate;
            let torque = inertia * alpha_accel + inertia_rate * alpha_rate;
            let expected = -params.joint_stiffness_n_m_per_rad * alpha;
            assert!(
                (torque - expected).abs() < 1e-9 * expected.abs().max(1.0),
                "t = {t_s}: {torque} vs {expected}"
            );
        }
    }

    #[test]
    fn shipped_params_file_equals_table1() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("params/gantry6.toml");
        assert_eq!(
            Gantry6Params::from_toml_file(&path).unwrap(),
            Gantry6Params::table1()
        );
    }

    #[test]
    fn params_file_overrides_fields_and_validates() {
        let params: Gantry6Params = parse_toml_str("mass_load_kg = 5.0\n", "gantry6.toml").unwrap();
        assert_eq!(params.mass_load_kg, 5.0);
        assert_eq!(params.mass_crossbeam_kg, 25.0);
        let err = parse_toml_str::<Gantry6Params>("mass_crossbeam_kg = -1\n", "gantry6.toml")
            .unwrap_err();
        assert_eq!(
            err.to_string(),
            "gantry6.toml: field mass_crossbeam_kg must be > 0 (got -1)"
        );
        let err =
            parse_toml_str::<Gantry6Params>("mass_load_kg = 30.0\n", "gantry6.toml").unwrap_err();
        assert!(
            err.to_string()
                .contains("field mass_load_kg must be < mass_crossbeam_kg"),
            "{err}"
        );
        let err =
            parse_toml_str::<Gantry6Params>("inductance_h = 1.0\n", "gantry6.toml").unwrap_err();
        assert!(
            err.to_string().contains("unknown field `inductance_h`"),
            "{err}"
        );
    }
}
