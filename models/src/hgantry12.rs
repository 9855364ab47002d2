//! Seed 002's H-type gantry: beam translation `X`, rotation `Theta`, load position `Y` and
//! three PMLSMs in the dq frame; 12 states, 6 voltage inputs, nonlinear.
//!
//! The seed's equations (2)-(46) have typos and dimensional errors, so the mechanics are
//! re-derived here from a Lagrangian (full derivation in `docs/models.md`):
//!
//! `M(q) q'' + C(q, q') q' + D(q) q' + K q = Q(q, i)`, `q = (X, Theta, Y)`,
//!
//! with the beam (mass `m_b`, inertia `m_b L^2 / 12`), both motor movers as point masses at
//! the beam ends, and the head (mass `m_h`, inertia `m_h L_h^2 / 12`, offset `d` from the beam
//! axis) at distance `Y` from the beam centre. Motor `k`'s standard PMLSM dq equations are
//! `L_d i_d' = u_d - R i_d + w L_q i_q`, `L_q i_q' = u_q - R i_q - w (L_d i_d + lambda)`,
//! `w = (pi / tau) v`, thrust `F = 1.5 (pi / tau) (lambda i_q + (L_d - L_q) i_d i_q)`.
//!
//! State (seed 002, eq. (33) order): `(X, Theta, Y, X', Theta', Y', i_d1, i_q1, i_d2, i_q2,
//! i_d3, i_q3)`. Inputs (eq. (34)): drive `k` takes `ud_v\[k\]`, `uq_v\[k\]`; drives 0 and 1 are
//! the rail motors at `X1 = X + (L/2) sin Theta` and `X2 = X - (L/2) sin Theta`, drive 2
//! moves the head along the beam. Encoders: `X1`, `X2`, `Y`.
//!
//! ```
//! use models::hgantry12::{mass_matrix, Hgantry12Params};
//! use nalgebra::Vector3;
//! let mass = mass_matrix(&Hgantry12Params::table1(), &Vector3::new(0.0, 0.0, 0.1));
//! assert!(mass.cholesky().is_some()); // symmetric positive definite
//! ```

use std::f64::consts::PI;
use std::path::Path;

use nalgebra::{Matrix3, SVector, Vector3};
use serde::{Deserialize, Serialize};

use crate::effects::PlantEffects;
use crate::gantry6::check_load_position;
use crate::params::{self, Checker, ParamSet, ParamsError};
use crate::simulated::{check_substeps, padded, PlantModel, Simulated};
use crate::{
    ContinuousModel, DriveVoltages, ModelError, PlantInfo, PowerFlow, MAX_DRIVES, MAX_ENCODERS,
};

/// Number of states.
pub const N_STATES: usize = 12;
/// Number of drives (two rail motors and the head motor).
pub const N_DRIVES: usize = 3;

/// Thrust constant of seed 000, Table 1, that the default motors reproduce, per A rms
/// \[N/A_rms\] (the datasheet convention; see [`Hgantry12Params::table1`]).
pub const TABLE1_FORCE_CONSTANT_N_PER_A_RMS: f64 = 61.0;
/// Back-EMF constant of seed 000, Table 1, line-to-line peak \[V/(m/s)\]; the default motors
/// come within 0.5 % of it.
pub const TABLE1_BACK_EMF_V_S_PER_M: f64 = 49.6;
/// Default pole pitch `tau` \[m\]; with it the flux linkage follows from the force constant.
pub const DEFAULT_POLE_PITCH_M: f64 = 0.025;

/// Physical parameters; per-motor arrays are indexed drive 0 (X1), 1 (X2), 2 (head).
///
/// Defaults map seed 000, Table 1 onto this model (the seed 002 gives no numbers): the
/// 25 kg moving mass is split into a 10 kg head (`M_l`), a 9 kg beam and two 3 kg movers;
/// `L = 0.8 m`; joint stiffness `K_alpha`; rail damping `b1 = b2 = 5 N·s/m` (also used for
/// the head's guide); `R = 8.4 Ohm`, `L_d = L_q = 5.07 mH`; pole pitch 25 mm and the flux
/// linkage `lambda = 0.2288 Wb` chosen so that the force per A rms is Table 1's
/// `k_t = 61 N/A`: with the amplitude-invariant dq currents (`i_q` is the phase current's
/// peak), `F = 1.5 (pi / tau) lambda i_q = 1.5 sqrt(2) (pi / tau) lambda I_rms`. The same
/// `lambda` gives a line-to-line peak back-EMF `sqrt(3) (pi / tau) lambda = 49.8 V/(m/s)`,
/// Table 1's `k_e = 49.6` within 0.5 %: the two datasheet constants are consistent
/// (`k_t / k_e = sqrt(1.5)`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Hgantry12Params {
    /// Beam mass `m_b` \[kg\].
    pub mass_beam_kg: f64,
    /// Mover mass of rail motor 1, `m_1` \[kg\], a point mass at the beam end `-L/2`.
    pub mass_mover1_kg: f64,
    /// Mover mass of rail motor 2, `m_2` \[kg\], a point mass at the beam end `+L/2`.
    pub mass_mover2_kg: f64,
    /// Head (load plus its motor's mover) mass `m_h` \[kg\].
    pub mass_head_kg: f64,
    /// Beam length between the rails `L_b` \[m\].
    pub beam_length_m: f64,
    /// Head length along the beam `L_h` \[m\] (its inertia is `m_h L_h^2 / 12`).
    pub head_length_m: f64,
    /// Offset `d` of the head's centre of mass from the beam axis \[m\] (seed 002's sign).
    pub head_offset_m: f64,
    /// Joint stiffness against beam rotation `k_b = k_b1 + k_b2` \[N·m/rad\].
    pub joint_stiffness_n_m_per_rad: f64,
    /// Joint damping against beam rotation `c_b = c_b1 + c_b2` \[N·m·s/rad\].
    pub joint_damping_n_m_s_per_rad: f64,
    /// Rail damping at mover 1, `c_g1` \[N·s/m\].
    pub rail_damping1_n_s_per_m: f64,
    /// Rail damping at mover 2, `c_g2` \[N·s/m\].
    pub rail_damping2_n_s_per_m: f64,
    /// Damping of the head's guide along the beam, `c_y` \[N·s/m\].
    pub head_damping_n_s_per_m: f64,
    /// Phase resistance `R_s` per motor \[Ohm\].
    pub resistance_ohm: [f64; 3],
    /// d-axis inductance `L_d` per motor \[H\].
    pub inductance_d_h: [f64; 3],
    /// q-axis inductance `L_q` per motor \[H\].
    pub inductance_q_h: [f64; 3],
    /// Permanent-magnet flux linkage `lambda_pm` per motor \[Wb\].
    pub flux_linkage_wb: [f64; 3],
    /// Pole pitch `tau` per motor \[m\].
    pub pole_pitch_m: [f64; 3],
    /// Effects the seeds do not model, per drive (X1, X2, head); none by default.
    pub effects: PlantEffects,
}

impl Hgantry12Params {
    /// Seed 000, Table 1 mapped onto the H-gantry (see the type's documentation).
    pub fn table1() -> Self {
        // F = 1.5 (pi/tau) lambda i_q with i_q = sqrt(2) I_rms: 61 N per A rms.
        let flux_linkage_wb = TABLE1_FORCE_CONSTANT_N_PER_A_RMS
            / (1.5 * std::f64::consts::SQRT_2 * PI / DEFAULT_POLE_PITCH_M);
        Self {
            mass_beam_kg: 9.0,
            mass_mover1_kg: 3.0,
            mass_mover2_kg: 3.0,
            mass_head_kg: 10.0,
            beam_length_m: 0.8,
            head_length_m: 0.1,
            head_offset_m: 0.0,
            joint_stiffness_n_m_per_rad: 52_520.0,
            joint_damping_n_m_s_per_rad: 0.0,
            rail_damping1_n_s_per_m: 5.0,
            rail_damping2_n_s_per_m: 5.0,
            head_damping_n_s_per_m: 5.0,
            resistance_ohm: [8.4; 3],
            inductance_d_h: [5.07e-3; 3],
            inductance_q_h: [5.07e-3; 3],
            flux_linkage_wb: [flux_linkage_wb; 3],
            pole_pitch_m: [DEFAULT_POLE_PITCH_M; 3],
            effects: PlantEffects::default(),
        }
    }

    /// Reads and validates a parameter file; omitted fields keep their defaults.
    pub fn from_toml_file(path: &Path) -> Result<Self, ParamsError> {
        params::load_toml_file(path)
    }

    /// Thrust constant of motor `drive_idx` with `i_d = 0` per A of the dq current `i_q`
    /// (the phase current's peak), `1.5 (pi / tau) lambda` \[N/A\]; 0 for an index out of
    /// range. 43.1 N/A for the defaults, which is 61 N per A rms.
    pub fn force_constant_n_per_a(&self, drive_idx: usize) -> f64 {
        if drive_idx >= N_DRIVES {
            return 0.0;
        }
        1.5 * PI / self.pole_pitch_m[drive_idx] * self.flux_linkage_wb[drive_idx]
    }

    /// Thrust constant per A rms of the phase current, `sqrt(2)` times
    /// [`Self::force_constant_n_per_a`] (the datasheet's `k_t`) \[N/A_rms\].
    pub fn force_constant_n_per_a_rms(&self, drive_idx: usize) -> f64 {
        std::f64::consts::SQRT_2 * self.force_constant_n_per_a(drive_idx)
    }

    /// Line-to-line peak back-EMF constant, `sqrt(3) (pi / tau) lambda` (the datasheet's
    /// `k_e`) \[V/(m/s)\]; 0 for an index out of range.
    pub fn back_emf_line_to_line_v_s_per_m(&self, drive_idx: usize) -> f64 {
        if drive_idx >= N_DRIVES {
            return 0.0;
        }
        3.0_f64.sqrt() * PI / self.pole_pitch_m[drive_idx] * self.flux_linkage_wb[drive_idx]
    }

    /// Rotational inertia that does not depend on `Y`: `J_b + J_h + (m_1 + m_2) L^2 / 4`.
    fn base_inertia_kg_m2(&self) -> f64 {
        let length_m = self.beam_length_m;
        self.mass_beam_kg * length_m * length_m / 12.0
            + self.mass_head_kg * self.head_length_m * self.head_length_m / 12.0
            + (self.mass_mover1_kg + self.mass_mover2_kg) * length_m * length_m / 4.0
    }
}

impl Default for Hgantry12Params {
    fn default() -> Self {
        Self::table1()
    }
}

impl ParamSet for Hgantry12Params {
    fn validate(&self, file: &str) -> Result<(), ParamsError> {
        let check = Checker::new(file);
        check.positive("mass_beam_kg", self.mass_beam_kg)?;
        check.non_negative("mass_mover1_kg", self.mass_mover1_kg)?;
        check.non_negative("mass_mover2_kg", self.mass_mover2_kg)?;
        check.positive("mass_head_kg", self.mass_head_kg)?;
        check.positive("beam_length_m", self.beam_length_m)?;
        check.non_negative("head_length_m", self.head_length_m)?;
        check.finite("head_offset_m", self.head_offset_m)?;
        check.non_negative(
            "joint_stiffness_n_m_per_rad",
            self.joint_stiffness_n_m_per_rad,
        )?;
        check.non_negative(
            "joint_damping_n_m_s_per_rad",
            self.joint_damping_n_m_s_per_rad,
        )?;
        check.non_negative("rail_damping1_n_s_per_m", self.rail_damping1_n_s_per_m)?;
        check.non_negative("rail_damping2_n_s_per_m", self.rail_damping2_n_s_per_m)?;
        check.non_negative("head_damping_n_s_per_m", self.head_damping_n_s_per_m)?;
        for drive_idx in 0..N_DRIVES {
            check.non_negative(
                &format!("resistance_ohm[{drive_idx}]"),
                self.resistance_ohm[drive_idx],
            )?;
            check.positive(
                &format!("inductance_d_h[{drive_idx}]"),
                self.inductance_d_h[drive_idx],
            )?;
            check.positive(
                &format!("inductance_q_h[{drive_idx}]"),
                self.inductance_q_h[drive_idx],
            )?;
            check.positive(
                &format!("flux_linkage_wb[{drive_idx}]"),
                self.flux_linkage_wb[drive_idx],
            )?;
            check.positive(
                &format!("pole_pitch_m[{drive_idx}]"),
                self.pole_pitch_m[drive_idx],
            )?;
        }
        self.effects.validate(file, N_DRIVES)
    }
}

/// Mass matrix `M(q)` for `q = (X, Theta, Y)` (derivation in `docs/models.md`).
///
/// Departs from seed 002, eq. (3), which has `m_b` where the head mass `m_h` belongs
/// (entries 13, 31, 33 and the `Y^2` term) and `0.25 (m_1 + m_2) L_b` where `L_b^2` belongs.
pub fn mass_matrix(params: &Hgantry12Params, q: &Vector3<f64>) -> Matrix3<f64> {
    let (sin_theta, cos_theta) = q[1].sin_cos();
    mass_matrix_sc(params, sin_theta, cos_theta, q[2])
}

fn mass_matrix_sc(p: &Hgantry12Params, sin_theta: f64, cos_theta: f64, y_m: f64) -> Matrix3<f64> {
    let m_h = p.mass_head_kg;
    let d = p.head_offset_m;
    let m_xx = p.mass_beam_kg + p.mass_mover1_kg + p.mass_mover2_kg + m_h;
    let m_xt = 0.5 * (p.mass_mover1_kg - p.mass_mover2_kg) * p.beam_length_m * cos_theta
        - m_h * (y_m * cos_theta - d * sin_theta);
    let m_xy = -m_h * sin_theta;
    let m_tt = p.base_inertia_kg_m2() + m_h * (y_m * y_m + d * d);
    let m_ty = -m_h * d;
    Matrix3::new(m_xx, m_xt, m_xy, m_xt, m_tt, m_ty, m_xy, m_ty, m_h)
}

/// Partial derivatives `[dM/dX, dM/dTheta, dM/dY]` of the mass matrix at `q`.
pub fn mass_matrix_partials(params: &Hgantry12Params, q: &Vector3<f64>) -> [Matrix3<f64>; 3] {
    let p = params;
    let (sin_theta, cos_theta) = q[1].sin_cos();
    let y_m = q[2];
    let m_h = p.mass_head_kg;
    let d = p.head_offset_m;
    // d M_XTheta / d Theta, d M_XY / d Theta.
    let dxt_dtheta = -0.5 * (p.mass_mover1_kg - p.mass_mover2_kg) * p.beam_length_m * sin_theta
        + m_h * (y_m * sin_theta + d * cos_theta);
    let dxy_dtheta = -m_h * cos_theta;
    let d_theta = Matrix3::new(
        0.0, dxt_dtheta, dxy_dtheta, dxt_dtheta, 0.0, 0.0, dxy_dtheta, 0.0, 0.0,
    );
    // d M_XTheta / d Y, d M_ThetaTheta / d Y.
    let dxt_dy = -m_h * cos_theta;
    let d_y = Matrix3::new(
        0.0,
        dxt_dy,
        0.0,
        dxt_dy,
        2.0 * m_h * y_m,
        0.0,
        0.0,
        0.0,
        0.0,
    );
    [Matrix3::zeros(), d_theta, d_y]
}

/// Coriolis/centrifugal matrix `C(q, q')` from the Christoffel symbols of `M`, so that
/// `dM/dt - 2 C` is skew-symmetric; `C q'` equals seed 002's `H q'` (eq. (4)) with its
/// typos corrected (`m_b` -> `m_h`, `Theta` -> `Theta'` in entry 32).
pub fn coriolis_matrix(
    params: &Hgantry12Params,
    q: &Vector3<f64>,
    qdot: &Vector3<f64>,
) -> Matrix3<f64> {
    let partials = mass_matrix_partials(params, q);
    let mut coriolis = Matrix3::zeros();
    for row in 0..3 {
        for col in 0..3 {
            let mut sum = 0.0;
            for (idx, d_mass) in partials.iter().enumerate() {
                // Christoffel symbol of the first kind, Gamma_{row col idx}.
                let gamma = 0.5
                    * (d_mass[(row, col)] + partials[col][(row, idx)] - partials[row][(idx, col)]);
                sum += gamma * qdot[idx];
            }
            coriolis[(row, col)] = sum;
        }
    }
    coriolis
}

/// Coriolis/centrifugal forces `C(q, q') q'` in closed form (what the integrator uses).
fn coriolis_forces(
    p: &Hgantry12Params,
    sin_theta: f64,
    cos_theta: f64,
    y_m: f64,
    qdot: &Vector3<f64>,
) -> Vector3<f64> {
    let m_h = p.mass_head_kg;
    let theta_dot = qdot[1];
    let y_dot = qdot[2];
    let dxt_dtheta = -0.5 * (p.mass_mover1_kg - p.mass_mover2_kg) * p.beam_length_m * sin_theta
        + m_h * (y_m * sin_theta + p.head_offset_m * cos_theta);
    Vector3::new(
        dxt_dtheta * theta_dot * theta_dot - 2.0 * m_h * cos_theta * theta_dot * y_dot,
        2.0 * m_h * y_m * y_dot * theta_dot,
        -m_h * y_m * theta_dot * theta_dot,
    )
}

/// Damping matrix `D(q)` from the Rayleigh function
/// `1/2 (c_g1 X1'^2 + c_g2 X2'^2 + c_b Theta'^2 + c_y Y'^2)`.
pub fn damping_matrix(params: &Hgantry12Params, q: &Vector3<f64>) -> Matrix3<f64> {
    let p = params;
    let lever_m = 0.5 * p.beam_length_m * q[1].cos();
    let (c1, c2) = (p.rail_damping1_n_s_per_m, p.rail_damping2_n_s_per_m);
    Matrix3::new(
        c1 + c2,
        lever_m * (c1 - c2),
        0.0,
        lever_m * (c1 - c2),
        lever_m * lever_m * (c1 + c2) + p.joint_damping_n_m_s_per_rad,
        0.0,
        0.0,
        0.0,
        p.head_damping_n_s_per_m,
    )
}

/// Thrust of motor `drive_idx` \[N\]: `1.5 (pi / tau) (lambda i_q + (L_d - L_q) i_d i_q)`;
/// 0 for an index out of range.
///
/// Departs from seed 002, eqs. (10)-(11) and (23)-(25), which divide the force by a mass,
/// multiply by a pole count and flip the sign of the reluctance term.
pub fn thrust_n(
    params: &Hgantry12Params,
    drive_idx: usize,
    current_d_a: f64,
    current_q_a: f64,
) -> f64 {
    if drive_idx >= N_DRIVES {
        return 0.0;
    }
    let p = params;
    let saliency_h = p.inductance_d_h[drive_idx] - p.inductance_q_h[drive_idx];
    1.5 * PI / p.pole_pitch_m[drive_idx]
        * (p.flux_linkage_wb[drive_idx] * current_q_a + saliency_h * current_d_a * current_q_a)
}

/// Run options of [`Hgantry12`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Hgantry12Options {
    /// RK4 substeps per [`Plant::advance`](crate::Plant::advance) call, at least 1.
    pub substeps: u32,
    /// Initial load (head) position as the distance from rail 1 along the beam \[m\], in
    /// `(0, L)`, so `Y = load_position_m - L/2`; `None` centres the head.
    pub load_position_m: Option<f64>,
}

impl Default for Hgantry12Options {
    fn default() -> Self {
        Self {
            substeps: 4,
            load_position_m: None,
        }
    }
}

const STATE_NAMES: &[&str] = &[
    "x_m",
    "theta_rad",
    "y_m",
    "x_dot_m_per_s",
    "theta_dot_rad_per_s",
    "y_dot_m_per_s",
    "id1_a",
    "iq1_a",
    "id2_a",
    "iq2_a",
    "id3_a",
    "iq3_a",
];
const ENCODER_NAMES: &[&str] = &["x1_m", "x2_m", "y_m"];

/// The H-gantry as a [`Plant`](crate::Plant).
pub type Hgantry12 = Simulated<Hgantry12Physics, N_STATES>;

/// The physics of [`Hgantry12`]: the Lagrangian mechanics and the dq motor equations with
/// the parameters the plant was built with.
#[derive(Debug, Clone)]
pub struct Hgantry12Physics {
    params: Hgantry12Params,
    /// `pi / tau` per motor \[rad/m\], precomputed.
    electrical_rad_per_m: [f64; 3],
}

impl Hgantry12 {
    /// Builds the plant at rest, head at the requested position; validates everything.
    pub fn new(params: Hgantry12Params, options: Hgantry12Options) -> Result<Self, ModelError> {
        params.validate("Hgantry12Params")?;
        check_substeps(options.substeps)?;
        let length_m = params.beam_length_m;
        let y_m = match options.load_position_m {
            None => 0.0,
            Some(position_m) => {
                check_load_position("load_position_m", position_m, length_m)?;
                position_m - 0.5 * length_m
            }
        };
        let mut state = SVector::zeros();
        state[2] = y_m;
        let electrical_rad_per_m = [
            PI / params.pole_pitch_m[0],
            PI / params.pole_pitch_m[1],
            PI / params.pole_pitch_m[2],
        ];
        let physics = Hgantry12Physics {
            params,
            electrical_rad_per_m,
        };
        Ok(Self::from_model(physics, options.substeps, state))
    }

    /// The parameters the plant was built with.
    pub fn params(&self) -> &Hgantry12Params {
        &self.model().params
    }
}

impl Hgantry12Physics {
    /// Derivative with inputs `[ud1, uq1, ud2, uq2, ud3, uq3]` (seed 002, eq. (34)).
    fn derivative_u(&self, x: &SVector<f64, N_STATES>, u_v: &[f64; 6]) -> SVector<f64, N_STATES> {
        let p = &self.params;
        let (sin_theta, cos_theta) = x[1].sin_cos();
        let y_m = x[2];
        let qdot = Vector3::new(x[3], x[4], x[5]);
        let lever_m = 0.5 * p.beam_length_m * cos_theta;

        // Mover speeds along their rails and the head's along the beam (seed 002, eq. (32),
        // with sin Theta kept: X1 = X + (L/2) sin Theta).
        let speeds_m_per_s = [
            qdot[0] + lever_m * qdot[1],
            qdot[0] - lever_m * qdot[1],
            qdot[2],
        ];

        let mut x_dot = SVector::<f64, N_STATES>::zeros();
        x_dot[0] = qdot[0];
        x_dot[1] = qdot[1];
        x_dot[2] = qdot[2];

        let positions_m = [
            x[0] + 0.5 * p.beam_length_m * sin_theta,
            x[0] - 0.5 * p.beam_length_m * sin_theta,
            y_m,
        ];
        let mut thrusts_n = [0.0; 3];
        for drive_idx in 0..N_DRIVES {
            // Thrust ripple scales the flux linkage seen by thrust and back-EMF alike.
            let flux_linkage_wb = p.flux_linkage_wb[drive_idx]
                * p.effects.ripple_factor(drive_idx, positions_m[drive_idx]).0;
            let current_d_a = x[6 + 2 * drive_idx];
            let current_q_a = x[7 + 2 * drive_idx];
            let inductance_d_h = p.inductance_d_h[drive_idx];
            let inductance_q_h = p.inductance_q_h[drive_idx];
            let resistance_ohm = p.resistance_ohm[drive_idx];
            let omega_rad_s = self.electrical_rad_per_m[drive_idx] * speeds_m_per_s[drive_idx];
            // Standard PMLSM dq equations. Departs from seed 002, eqs. (9), (27), (29), (31),
            // whose d-axis cross term has the wrong sign (-w L_q i_q).
            x_dot[6 + 2 * drive_idx] = (u_v[2 * drive_idx] - resistance_ohm * current_d_a
                + omega_rad_s * inductance_q_h * current_q_a)
                / inductance_d_h;
            x_dot[7 + 2 * drive_idx] = (u_v[2 * drive_idx + 1]
                - resistance_ohm * current_q_a
                - omega_rad_s * (inductance_d_h * current_d_a + flux_linkage_wb))
                / inductance_q_h;
            thrusts_n[drive_idx] = 1.5
                * self.electrical_rad_per_m[drive_idx]
                * (flux_linkage_wb * current_q_a
                    + (inductance_d_h - inductance_q_h) * current_d_a * current_q_a)
                + p.effects.cogging_n(drive_idx, positions_m[drive_idx])
                + p.effects.friction_n(drive_idx, speeds_m_per_s[drive_idx]);
        }

        // Generalised forces: seed 002, eq. (7) with cos Theta kept on the moment arm.
        let motor_forces = Vector3::new(
            thrusts_n[0] + thrusts_n[1],
            lever_m * (thrusts_n[0] - thrusts_n[1]),
            thrusts_n[2],
        );
        let (c1, c2) = (p.rail_damping1_n_s_per_m, p.rail_damping2_n_s_per_m);
        let rail_friction = [c1 * speeds_m_per_s[0], c2 * speeds_m_per_s[1]];
        let damping_forces = Vector3::new(
            rail_friction[0] + rail_friction[1],
            lever_m * (rail_friction[0] - rail_friction[1])
                + p.joint_damping_n_m_s_per_rad * qdot[1],
            p.head_damping_n_s_per_m * qdot[2],
        );
        let spring_forces = Vector3::new(0.0, p.joint_stiffness_n_m_per_rad * x[1], 0.0);
        let coriolis = coriolis_forces(p, sin_theta, cos_theta, y_m, &qdot);
        let rhs = motor_forces - damping_forces - spring_forces - coriolis;

        let mass = mass_matrix_sc(p, sin_theta, cos_theta, y_m);
        // M is SPD for valid parameters; a failed factorisation (impossible after
        // validation) yields zero acceleration rather than a panic.
        let qddot = mass
            .cholesky()
            .map_or_else(Vector3::zeros, |factor| factor.solve(&rhs));
        x_dot[3] = qddot[0];
        x_dot[4] = qddot[1];
        x_dot[5] = qddot[2];
        x_dot
    }
}

fn input_vector(voltages: &DriveVoltages) -> [f64; 6] {
    let mut u_v = [0.0; 6];
    for drive_idx in 0..N_DRIVES {
        u_v[2 * drive_idx] = voltages.ud_v[drive_idx];
        u_v[2 * drive_idx + 1] = voltages.uq_v[drive_idx];
    }
    u_v
}

impl ContinuousModel<N_STATES> for Hgantry12Physics {
    fn derivative(
        &self,
        _t_s: f64,
        state: &SVector<f64, N_STATES>,
        voltages: &DriveVoltages,
    ) -> SVector<f64, N_STATES> {
        self.derivative_u(state, &input_vector(voltages))
    }

    /// `1/2 q'^T M(q) q' + 1/2 k_b Theta^2 + 1.5 * 1/2 sum (L_d i_d^2 + L_q i_q^2)`; the 1.5
    /// is the amplitude-invariant dq transform's power factor.
    fn stored_energy_j(&self, _t_s: f64, state: &SVector<f64, N_STATES>) -> f64 {
        let p = &self.params;
        let q = Vector3::new(state[0], state[1], state[2]);
        let qdot = Vector3::new(state[3], state[4], state[5]);
        let kinetic_j = 0.5 * qdot.dot(&(mass_matrix(p, &q) * qdot));
        let spring_j = 0.5 * p.joint_stiffness_n_m_per_rad * state[1] * state[1];
        let mut magnetic_j = 0.0;
        for drive_idx in 0..N_DRIVES {
            let current_d_a = state[6 + 2 * drive_idx];
            let current_q_a = state[7 + 2 * drive_idx];
            magnetic_j += 0.75
                * (p.inductance_d_h[drive_idx] * current_d_a * current_d_a
                    + p.inductance_q_h[drive_idx] * current_q_a * current_q_a);
        }
        let positions_m = self.mover_positions_m(state);
        let cogging_j: f64 = (0..N_DRIVES)
            .map(|drive_idx| {
                p.effects
                    .cogging_energy_j(drive_idx, positions_m[drive_idx])
            })
            .sum();
        kinetic_j + spring_j + magnetic_j + cogging_j
    }

    /// In: `1.5 sum (u_d i_d + u_q i_q)` (amplitude-invariant dq); dissipated: copper
    /// `1.5 sum R (i_d^2 + i_q^2)`, the Rayleigh damping `q'^T D q'` and Coulomb friction.
    fn power_flow(
        &self,
        _t_s: f64,
        state: &SVector<f64, N_STATES>,
        voltages: &DriveVoltages,
    ) -> PowerFlow {
        let p = &self.params;
        let q = Vector3::new(state[0], state[1], state[2]);
        let qdot = Vector3::new(state[3], state[4], state[5]);
        let lever_m = 0.5 * p.beam_length_m * state[1].cos();
        let speeds_m_per_s = [
            qdot[0] + lever_m * qdot[1],
            qdot[0] - lever_m * qdot[1],
            qdot[2],
        ];
        let mut flow = PowerFlow {
            input_w: 0.0,
            dissipated_w: qdot.dot(&(damping_matrix(p, &q) * qdot)),
        };
        for drive_idx in 0..N_DRIVES {
            let current_d_a = state[6 + 2 * drive_idx];
            let current_q_a = state[7 + 2 * drive_idx];
            flow.input_w += 1.5
                * (voltages.ud_v[drive_idx] * current_d_a + voltages.uq_v[drive_idx] * current_q_a);
            flow.dissipated_w += 1.5
                * p.resistance_ohm[drive_idx]
                * (current_d_a * current_d_a + current_q_a * current_q_a)
                - p.effects.friction_n(drive_idx, speeds_m_per_s[drive_idx])
                    * speeds_m_per_s[drive_idx];
        }
        flow
    }
}

impl Hgantry12Physics {
    /// Mover positions along their travel: `X1`, `X2` on the rails and `Y` on the beam \[m\].
    fn mover_positions_m(&self, state: &SVector<f64, N_STATES>) -> [f64; 3] {
        let half_span_m = 0.5 * self.params.beam_length_m * state[1].sin();
        [state[0] + half_span_m, state[0] - half_span_m, state[2]]
    }
}

impl PlantModel<N_STATES> for Hgantry12Physics {
    const INFO: PlantInfo = PlantInfo {
        model: "hgantry12",
        n_states: N_STATES,
        n_drives: N_DRIVES,
        n_encoders: 3,
        state_names: STATE_NAMES,
        encoder_names: ENCODER_NAMES,
        sync_pair: Some((0, 1)),
    };

    /// `X1 = X + (L/2) sin Theta`, `X2 = X - (L/2) sin Theta` and `Y`.
    fn encoder_positions_m(&self, state: &SVector<f64, N_STATES>) -> [f64; MAX_ENCODERS] {
        padded(&self.mover_positions_m(state))
    }

    fn motor_currents_a(
        &self,
        state: &SVector<f64, N_STATES>,
    ) -> ([f64; MAX_DRIVES], [f64; MAX_DRIVES]) {
        (
            padded(&[state[6], state[8], state[10]]),
            padded(&[state[7], state[9], state[11]]),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Plant;

    fn params() -> Hgantry12Params {
        Hgantry12Params::table1()
    }

    fn uq(u1_v: f64, u2_v: f64, u3_v: f64) -> DriveVoltages {
        let mut voltages = DriveVoltages::default();
        voltages.uq_v[..3].copy_from_slice(&[u1_v, u2_v, u3_v]);
        voltages
    }

    /// Working range: |Theta| <= 5 mrad, |Y| <= 0.35 m (head inside the 0.8 m beam).
    fn working_range() -> impl Iterator<Item = Vector3<f64>> {
        (0..=10).flat_map(|theta_idx| {
            (0..=14).map(move |y_idx| {
                Vector3::new(
                    0.3,
                    -5e-3 + 1e-3 * f64::from(theta_idx),
                    -0.35 + 0.05 * f64::from(y_idx),
                )
            })
        })
    }

    #[test]
    fn default_motors_have_both_table1_datasheet_constants() {
        // k_t = 61 N/A rms exactly, k_e = 49.6 V/(m/s) line-to-line peak within 0.5 %: one
        // flux linkage reproduces both (seed 000's two constants are consistent).
        for drive_idx in 0..3 {
            let per_rms = params().force_constant_n_per_a_rms(drive_idx);
            assert!((per_rms - 61.0).abs() < 1e-9, "{per_rms}");
            let back_emf = params().back_emf_line_to_line_v_s_per_m(drive_idx);
            assert!((back_emf / 49.6 - 1.0).abs() < 5e-3, "{back_emf}");
            // 2 A rms is a dq current of 2 sqrt(2) A.
            let thrust = thrust_n(&params(), drive_idx, 0.0, 2.0 * std::f64::consts::SQRT_2);
            assert!((thrust - 122.0).abs() < 1e-9, "{thrust}");
        }
        assert!((params().flux_linkage_wb[0] - 0.2288).abs() < 1e-4);
        assert_eq!(thrust_n(&params(), 3, 0.0, 2.0), 0.0);
    }

    #[test]
    fn mass_matrix_is_symmetric_positive_definite_over_the_working_range() {
        let mut unbalanced = params();
        unbalanced.mass_mover1_kg = 4.0;
        unbalanced.head_offset_m = 0.03;
        for p in [params(), unbalanced] {
            for q in working_range() {
                let mass = mass_matrix(&p, &q);
                assert_eq!(mass, mass.transpose());
                let eigen = mass.symmetric_eigenvalues();
                assert!(eigen.min() > 1e-3, "q = {q:?}, eigenvalues {eigen:?}");
            }
        }
    }

    #[test]
    fn mass_matrix_partials_match_finite_differences() {
        let mut p = params();
        p.mass_mover1_kg = 4.0;
        p.head_offset_m = 0.03;
        for q in working_range().step_by(7) {
            let analytic = mass_matrix_partials(&p, &q);
            for (idx, partial) in analytic.iter().enumerate() {
                let step = 1e-6;
                let mut q_plus = q;
                let mut q_minus = q;
                q_plus[idx] += step;
                q_minus[idx] -= step;
                let numeric = (mass_matrix(&p, &q_plus) - mass_matrix(&p, &q_minus)) / (2.0 * step);
                assert!((numeric - partial).abs().max() < 1e-6, "idx {idx} q {q:?}");
            }
        }
    }

    #[test]
    fn mass_matrix_rate_minus_twice_coriolis_is_skew_symmetric() {
        let mut p = params();
        p.mass_mover1_kg = 4.0;
        p.head_offset_m = 0.03;
        let qdot = Vector3::new(0.7, 0.3, -1.1);
        for q in working_range().step_by(5) {
            // dM/dt by central differences along the motion, independent of the partials.
            let step_s = 1e-7;
            let mass_rate = (mass_matrix(&p, &(q + qdot * step_s))
                - mass_matrix(&p, &(q - qdot * step_s)))
                / (2.0 * step_s);
            let n = mass_rate - 2.0 * coriolis_matrix(&p, &q, &qdot);
            assert!((n + n.transpose()).abs().max() < 1e-6, "q = {q:?}: {n}");
        }
    }

    #[test]
    fn closed_form_coriolis_forces_equal_the_christoffel_matrix_times_velocity() {
        let mut p = params();
        p.mass_mover2_kg = 2.0;
        p.head_offset_m = -0.02;
        let qdot = Vector3::new(-0.4, 0.9, 0.6);
        for q in working_range().step_by(3) {
            let (sin_theta, cos_theta) = q[1].sin_cos();
            let closed = coriolis_forces(&p, sin_theta, cos_theta, q[2], &qdot);
            let from_matrix = coriolis_matrix(&p, &q, &qdot) * qdot;
            assert!((closed - from_matrix).abs().max() < 1e-12, "q = {q:?}");
        }
    }

    #[test]
    fn centred_load_with_equal_voltages_does_not_rotate_the_beam() {
        let mut plant = Hgantry12::new(params(), Hgantry12Options::default()).unwrap();
        for _ in 0..5000 {
            plant.advance(&uq(30.0, 30.0, 0.0), 1e-4);
        }
        let x = plant.state_vector();
        assert!(x[0] > 0.01, "the beam must move, X = {}", x[0]);
        assert_eq!(x[1], 0.0, "Theta must stay exactly 0");
        assert_eq!(x[2], 0.0, "the head must not drift");
    }

    #[test]
    fn load_near_drive_1_makes_the_drive_2_side_lead_under_equal_voltages() {
        let options = Hgantry12Options {
            load_position_m: Some(0.1),
            ..Hgantry12Options::default()
        };
        let mut plant = Hgantry12::new(params(), options).unwrap();
        let mut encoders = [0.0; 3];
        for step_idx in 0..200 {
            plant.advance(&uq(30.0, 30.0, 0.0), 1e-4);
            if step_idx == 20 || step_idx == 199 {
                plant.encoder_positions_m(&mut encoders);
                assert!(
                    encoders[1] > encoders[0],
                    "step {step_idx}: x1 = {}, x2 = {}",
                    encoders[0],
                    encoders[1]
                );
            }
        }
        // Mirrored load: the drive 1 side leads.
        let options = Hgantry12Options {
            load_position_m: Some(0.7),
            ..Hgantry12Options::default()
        };
        let mut plant = Hgantry12::new(params(), options).unwrap();
        for _ in 0..200 {
            plant.advance(&uq(30.0, 30.0, 0.0), 1e-4);
        }
        plant.encoder_positions_m(&mut encoders);
        assert!(
            encoders[0] > encoders[1],
            "x1 = {}, x2 = {}",
            encoders[0],
            encoders[1]
        );
    }

    #[test]
    fn steady_state_thrust_equals_the_force_constant_times_iq() {
        // At constant speed each mover's thrust balances its rail friction: c_g v = k i_q,
        // with k = 61 / sqrt(2) N per dq ampere.
        let k = params().force_constant_n_per_a(0);
        let mut plant = Hgantry12::new(params(), Hgantry12Options::default()).unwrap();
        for _ in 0..30_000 {
            plant.advance(&uq(20.0, 20.0, 0.0), 1e-4);
        }
        let x = *plant.state_vector();
        let speed_m_per_s = x[3];
        assert!(speed_m_per_s > 0.1, "v = {speed_m_per_s}");
        let friction_n = 5.0 * speed_m_per_s;
        assert!(
            (friction_n - k * x[7]).abs() < 1e-6 * friction_n,
            "{friction_n} vs {}",
            k * x[7]
        );
        assert!((friction_n - k * x[9]).abs() < 1e-6 * friction_n);
        // The q-axis balance u_q = R i_q + w (L_d i_d + lambda) holds at steady state.
        let omega = PI / 0.025 * speed_m_per_s;
        let expected_uq = 8.4 * x[7] + omega * (5.07e-3 * x[6] + params().flux_linkage_wb[0]);
        assert!((expected_uq - 20.0).abs() < 1e-6, "{expected_uq}");

        // The head motor alone: its thrust balances the head guide's friction.
        let mut plant = Hgantry12::new(params(), Hgantry12Options::default()).unwrap();
        for _ in 0..30_000 {
            plant.advance(&uq(0.0, 0.0, 2.0), 1e-4);
        }
        let x = *plant.state_vector();
        let head_friction_n = 5.0 * x[5];
        assert!(x[5] > 0.01, "head speed {}", x[5]);
        assert!((head_friction_n - k * x[11]).abs() < 1e-6 * head_friction_n);
    }

    #[test]
    fn d_axis_cross_term_has_the_standard_sign() {
        // Moving forward with positive i_q, w L_q i_q drives i_d positive (standard PMSM).
        let plant = Hgantry12::new(params(), Hgantry12Options::default()).unwrap();
        let mut state = SVector::<f64, N_STATES>::zeros();
        state[3] = 1.0; // X' = 1 m/s, both movers at 1 m/s
        state[7] = 2.0; // i_q1 = 2 A
        let x_dot = plant.derivative(0.0, &state, &DriveVoltages::default());
        let expected = PI / 0.025 * 1.0 * 5.07e-3 * 2.0 / 5.07e-3;
        assert!(
            (x_dot[6] - expected).abs() < 1e-9,
            "{} vs {expected}",
            x_dot[6]
        );
    }

    #[test]
    fn head_motor_thrust_accelerates_the_head_and_reacts_on_the_beam() {
        let mut plant = Hgantry12::new(params(), Hgantry12Options::default()).unwrap();
        for _ in 0..100 {
            plant.advance(&uq(0.0, 0.0, 20.0), 1e-4);
        }
        let x = plant.state_vector();
        assert!(x[5] > 0.0, "head speeds up along +Y");
        // With Theta = 0 the head's force is along the beam: no X motion, and no rotation
        // because the force passes through the axis.
        assert!(
            x[0].abs() < 1e-12 && x[1].abs() < 1e-12,
            "X = {}, Theta = {}",
            x[0],
            x[1]
        );
    }

    #[test]
    fn load_position_outside_the_beam_is_rejected() {
        for position_m in [0.0, 0.8, -0.2, f64::INFINITY] {
            let options = Hgantry12Options {
                load_position_m: Some(position_m),
                ..Hgantry12Options::default()
            };
            let err = Hgantry12::new(params(), options).unwrap_err();
            assert!(err.to_string().contains("load_position_m"), "{err}");
        }
    }

    #[test]
    fn shipped_params_file_equals_the_defaults() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("params/hgantry12.toml");
        let loaded = Hgantry12Params::from_toml_file(&path).unwrap();
        let defaults = params();
        for drive_idx in 0..3 {
            let ratio = loaded.flux_linkage_wb[drive_idx] / defaults.flux_linkage_wb[drive_idx];
            assert!((ratio - 1.0).abs() < 1e-12);
        }
        let mut loaded_rounded = loaded.clone();
        loaded_rounded.flux_linkage_wb = defaults.flux_linkage_wb;
        assert_eq!(loaded_rounded, defaults);
    }

    #[test]
    fn bad_per_motor_value_names_the_array_element() {
        let err = params::parse_toml_str::<Hgantry12Params>(
            "resistance_ohm = [8.4, -1.0, 8.4]\n",
            "hgantry12.toml",
        )
        .unwrap_err();
        assert_eq!(
            err.to_string(),
            "hgantry12.toml: field resistance_ohm[1] must be >= 0 (got -1)"
        );
    }
}
