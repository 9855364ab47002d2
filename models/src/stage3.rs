//! Seed 003's 3-DoF short-stroke stage (`z`, `theta_x`, `theta_y`) driven by three voice-coil
//! motors, each with a first-order lag, a transport delay and a position-dependent force
//! constant.
//!
//! Per motor `i` (seed 003, eqs. (9)-(10)): the command `f_c,i` (drive `i`'s `uq_v[i]`) is
//! delayed by `beta_i`, low-pass filtered, `alpha_i c_i' + c_i = f_c,i(t - beta_i)`, and
//! produces the force `f_i = g_i(y_v,i) c_i`, with `g_i` the Table 3 polynomial of the
//! motor's displacement `y_v,i`. Seed eq. (9) writes the lag and `g_i` as one transfer
//! function; we put `g_i` after the lag (the coil current lags, the force constant acts on
//! the present current at the present position), which is the same for constant `g_i`.
//!
//! The rigid body (seed 003, eqs. (6)-(7)): `y'' = P f` with `y = (z, theta_x, theta_y)` of
//! the target point and `P` from the Table 1 geometry ([`rigid_body_gains`]).
//!
//! State: `(z, theta_x, theta_y, z', theta_x', theta_y', c_1, c_2, c_3)`. The delay is a line of
//! time-stamped commands; the integration is split at every time a delayed command reaches
//! a motor (`t_k + beta_i`), so each motor sees its command exactly `beta_i` after it was
//! applied, whatever the substep grid and however the plant-server splits its cycle.
//!
//! ```
//! use models::stage3::nominal_decoupling_matrix;
//! let k0 = nominal_decoupling_matrix(0.1, 0.1, 0.1);
//! assert!((k0[(0, 1)] + 5.0).abs() < 1e-12); // seed 003, eq. (38)
//! ```

use std::path::Path;

use nalgebra::{Matrix3, SMatrix, SVector, Vector3};
use serde::{Deserialize, Serialize};

use crate::params::{self, Checker, ParamSet, ParamsError};
use crate::simulated::{check_substeps, padded, PlantModel, Simulated};
use crate::{
    ContinuousModel, DriveVoltages, ModelError, PlantInfo, PowerFlow, MAX_DRIVES, MAX_ENCODERS,
};

/// Number of states.
pub const N_STATES: usize = 9;
/// Number of motors.
pub const N_DRIVES: usize = 3;
/// Order + 1 of the force-constant polynomial (seed 003 uses order 5).
pub const N_POLY_COEFFS: usize = 6;
/// Commands remembered by the delay line; a delay longer than this many `advance`
/// intervals is cut to the oldest remembered command.
pub const DELAY_LINE_CAPACITY: usize = 1024;

/// Physical parameters of seed 003 (Tables 1-3, Section 4.1), coordinates in `C_xyz` \[m\].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Stage3Params {
    /// Mover mass `m` \[kg\].
    pub mass_kg: f64,
    /// Moment of inertia about x at the centre of mass `J_x` \[kg·m²\].
    pub inertia_x_kg_m2: f64,
    /// Moment of inertia about y at the centre of mass `J_y` \[kg·m²\].
    pub inertia_y_kg_m2: f64,
    /// Centre of mass `(x_0, y_0)` relative to the target point \[m\] (Table 1).
    pub com_xy_m: [f64; 2],
    /// Force points of the motors `(x_i, y_i)` \[m\] (Table 1).
    pub motor_xy_m: [[f64; 2]; 3],
    /// Motor lag time constants `alpha_i` \[s\] (Table 2).
    pub lag_time_constant_s: [f64; 3],
    /// Transport delays `beta_i` \[s\] (Table 2).
    pub delay_s: [f64; 3],
    /// Force-constant polynomial per motor, coefficient `j` in N/m^j per command unit
    /// (Table 3; the table's own coefficient names are also `alpha`).
    pub force_constant_poly_n_per_m_pow: [[f64; N_POLY_COEFFS]; 3],
    /// Displacement range where the polynomial is trusted \[m\]: beyond `±` it, `g_i` is held
    /// at the edge value (the polynomial is a fit to measurements over a finite stroke and
    /// diverges outside it). Departure from the seed, which states no range.
    pub force_constant_range_m: f64,
    /// Nominal lengths `(l_1, l_2, l_3)` of Figure 3a \[m\], for the nominal decoupling matrix.
    pub nominal_lengths_m: [f64; 3],
}

impl Stage3Params {
    /// The values of seed 003: Table 1 geometry, `m = 20 kg`, `J_x = 0.33`, `J_y = 0.45`,
    /// Tables 2 and 3, nominal `l_1 = l_2 = l_3 = 0.1 m`, polynomial trusted over ±2 mm.
    pub fn table1() -> Self {
        Self {
            mass_kg: 20.0,
            inertia_x_kg_m2: 0.33,
            inertia_y_kg_m2: 0.45,
            com_xy_m: [0.01, 0.01],
            motor_xy_m: [[-0.005, -0.1], [0.095, 0.105], [-0.1, 0.095]],
            lag_time_constant_s: [0.002, 0.0018, 0.0021],
            delay_s: [0.0002, 0.0001, 0.0003],
            force_constant_poly_n_per_m_pow: [
                [11.05, -97.35, -3.47e5, 1.11e8, 7.02e10, -3.28e13],
                [11.54, -108.42, -4.67e5, 6.88e7, 9.44e10, -1.30e13],
                [11.50, -150.54, -2.30e5, 1.38e8, 2.26e10, -3.73e13],
            ],
            force_constant_range_m: 0.002,
            nominal_lengths_m: [0.1, 0.1, 0.1],
        }
    }

    /// The nominal stage of Figure 3a: centre of mass at the target point, motors at
    /// `(0, -l_1)`, `(l_2, l_3)`, `(-l_2, l_3)`, and the Table 2/3 values of motor 1 for all
    /// three motors (so the stage is mirror-symmetric in x).
    pub fn nominal() -> Self {
        let table = Self::table1();
        let [l1, l2, l3] = table.nominal_lengths_m;
        Self {
            com_xy_m: [0.0, 0.0],
            motor_xy_m: [[0.0, -l1], [l2, l3], [-l2, l3]],
            lag_time_constant_s: [table.lag_time_constant_s[0]; 3],
            delay_s: [table.delay_s[0]; 3],
            force_constant_poly_n_per_m_pow: [table.force_constant_poly_n_per_m_pow[0]; 3],
            ..table
        }
    }

    /// Reads and validates a parameter file; omitted fields keep the seed's values.
    pub fn from_toml_file(path: &Path) -> Result<Self, ParamsError> {
        params::load_toml_file(path)
    }

    /// Nominal static decoupling matrix `K_0` from [`Self::nominal_lengths_m`] (seed 003, eq. (4)).
    pub fn nominal_decoupling(&self) -> Matrix3<f64> {
        let [l1, l2, l3] = self.nominal_lengths_m;
        nominal_decoupling_matrix(l1, l2, l3)
    }
}

impl Default for Stage3Params {
    fn default() -> Self {
        Self::table1()
    }
}

impl ParamSet for Stage3Params {
    fn validate(&self, file: &str) -> Result<(), ParamsError> {
        let check = Checker::new(file);
        check.positive("mass_kg", self.mass_kg)?;
        check.positive("inertia_x_kg_m2", self.inertia_x_kg_m2)?;
        check.positive("inertia_y_kg_m2", self.inertia_y_kg_m2)?;
        for axis_idx in 0..2 {
            check.finite(&format!("com_xy_m[{axis_idx}]"), self.com_xy_m[axis_idx])?;
        }
        for motor_idx in 0..N_DRIVES {
            for axis_idx in 0..2 {
                check.finite(
                    &format!("motor_xy_m[{motor_idx}][{axis_idx}]"),
                    self.motor_xy_m[motor_idx][axis_idx],
                )?;
            }
            check.positive(
                &format!("lag_time_constant_s[{motor_idx}]"),
                self.lag_time_constant_s[motor_idx],
            )?;
            check.non_negative(&format!("delay_s[{motor_idx}]"), self.delay_s[motor_idx])?;
            for (coeff_idx, coeff) in self.force_constant_poly_n_per_m_pow[motor_idx]
                .iter()
                .enumerate()
            {
                check.finite(
                    &format!("force_constant_poly_n_per_m_pow[{motor_idx}][{coeff_idx}]"),
                    *coeff,
                )?;
            }
            let at_rest = self.force_constant_poly_n_per_m_pow[motor_idx][0];
            check.require(
                &format!("force_constant_poly_n_per_m_pow[{motor_idx}][0]"),
                at_rest,
                at_rest != 0.0,
                "!= 0 (the motor must produce force at rest)",
            )?;
            check.positive(
                &format!("nominal_lengths_m[{motor_idx}]"),
                self.nominal_lengths_m[motor_idx],
            )?;
        }
        check.non_negative("force_constant_range_m", self.force_constant_range_m)
    }
}

/// Rigid-body gains `P` with `y'' = P f` (seed 003, eqs. (6)-(7)): row 0 is `z`, row 1
/// `theta_x`, row 2 `theta_y` of the target point; column `i` is motor `i`'s force.
///
/// With Table 1 this reproduces eq. (37) except the sign of `P_21`: eq. (7) gives
/// `-(y_0 - y_1) / J_x = -0.3333` (motor 1 sits at negative `y`, so its force tilts
/// `theta_x` negative, as in the nominal eq. (2)); eq. (37) prints `+0.3333`, a lost sign.
pub fn rigid_body_gains(params: &Stage3Params) -> Matrix3<f64> {
    let p = params;
    let [x0, y0] = p.com_xy_m;
    let mut gains = Matrix3::zeros();
    for (motor_idx, [xi, yi]) in p.motor_xy_m.iter().copied().enumerate() {
        // seed 003, eq. (7).
        gains[(0, motor_idx)] = 1.0 / p.mass_kg
            + x0 * (x0 - xi) / p.inertia_y_kg_m2
            + y0 * (y0 - yi) / p.inertia_x_kg_m2;
        gains[(1, motor_idx)] = -(y0 - yi) / p.inertia_x_kg_m2;
        gains[(2, motor_idx)] = (x0 - xi) / p.inertia_y_kg_m2;
    }
    gains
}

/// Nominal rigid-body gains of seed 003, eq. (3) (centre of mass at the target point).
pub fn nominal_rigid_body_gains(
    mass_kg: f64,
    inertia_x_kg_m2: f64,
    inertia_y_kg_m2: f64,
    lengths_m: [f64; 3],
) -> Matrix3<f64> {
    let [l1, l2, l3] = lengths_m;
    let inv_mass = 1.0 / mass_kg;
    Matrix3::new(
        inv_mass,
        inv_mass,
        inv_mass,
        -l1 / inertia_x_kg_m2,
        l3 / inertia_x_kg_m2,
        l3 / inertia_x_kg_m2,
        0.0,
        -l2 / inertia_y_kg_m2,
        l2 / inertia_y_kg_m2,
    )
}

/// Nominal static decoupling matrix `K` of seed 003, eq. (4): `f_c = K u` makes the nominal
/// plant `P K = diag(1/m, 1/J_x, 1/J_y)` (eq. (5)).
pub fn nominal_decoupling_matrix(l1_m: f64, l2_m: f64, l3_m: f64) -> Matrix3<f64> {
    let span_m = l1_m + l3_m;
    Matrix3::new(
        l3_m / span_m,
        -1.0 / span_m,
        0.0,
        l1_m / (2.0 * span_m),
        1.0 / (2.0 * span_m),
        -1.0 / (2.0 * l2_m),
        l1_m / (2.0 * span_m),
        1.0 / (2.0 * span_m),
        1.0 / (2.0 * l2_m),
    )
}

/// Displacements of the three motors \[m\] for target-point coordinates `y = (z, theta_x,
/// theta_y)`: `y_v,i = z + y_i theta_x - x_i theta_y` (small angles).
pub fn motor_displacements_m(params: &Stage3Params, target: &Vector3<f64>) -> Vector3<f64> {
    let mut displacements = Vector3::zeros();
    for (motor_idx, [xi, yi]) in params.motor_xy_m.iter().copied().enumerate() {
        displacements[motor_idx] = target[0] + yi * target[1] - xi * target[2];
    }
    displacements
}

/// Force constant `g_i(y_v)` of motor `motor_idx` and its derivative `dg/dy` (seed 003,
/// eq. (18) with Table 3), held at the range edge outside `±force_constant_range_m`.
/// Returns `(0, 0)` for an index out of range.
pub fn force_constant(params: &Stage3Params, motor_idx: usize, displacement_m: f64) -> (f64, f64) {
    if motor_idx >= N_DRIVES {
        return (0.0, 0.0);
    }
    let range_m = params.force_constant_range_m;
    let clamped_m = displacement_m.clamp(-range_m, range_m);
    let inside = clamped_m == displacement_m;
    let coeffs = &params.force_constant_poly_n_per_m_pow[motor_idx];
    // Horner's scheme for the value and the derivative together.
    let mut value = 0.0;
    let mut slope = 0.0;
    for coeff in coeffs.iter().rev() {
        slope = slope * clamped_m + value;
        value = value * clamped_m + coeff;
    }
    (value, if inside { slope } else { 0.0 })
}

/// Commands with the time they were applied, in a fixed ring buffer (no allocation after
/// construction).
#[derive(Debug, Clone)]
struct DelayLine {
    start_times_s: Vec<f64>,
    commands: Vec<[f64; 3]>,
    /// Index where the next command goes.
    next_idx: usize,
    n_stored: usize,
}

impl DelayLine {
    fn new() -> Self {
        Self {
            start_times_s: vec![0.0; DELAY_LINE_CAPACITY],
            commands: vec![[0.0; 3]; DELAY_LINE_CAPACITY],
            next_idx: 0,
            n_stored: 0,
        }
    }

    fn push(&mut self, start_time_s: f64, command: [f64; 3]) {
        self.start_times_s[self.next_idx] = start_time_s;
        self.commands[self.next_idx] = command;
        self.next_idx = (self.next_idx + 1) % DELAY_LINE_CAPACITY;
        self.n_stored = (self.n_stored + 1).min(DELAY_LINE_CAPACITY);
    }

    /// Command of motor `motor_idx` in force at time `time_s`: the newest one applied at or
    /// before it; 0 before the first. (Callers ask at the middle of an interval without a
    /// change, so no tolerance is needed.)
    fn command_at(&self, motor_idx: usize, time_s: f64) -> f64 {
        for back_idx in 1..=self.n_stored {
            let idx = (self.next_idx + DELAY_LINE_CAPACITY - back_idx) % DELAY_LINE_CAPACITY;
            if self.start_times_s[idx] <= time_s {
                return self.commands[idx][motor_idx];
            }
        }
        if self.n_stored == DELAY_LINE_CAPACITY {
            // Older than anything remembered: the oldest is the best we have.
            self.commands[self.next_idx][motor_idx]
        } else {
            0.0
        }
    }

    /// The earliest `t_k + delay_i` strictly inside `(after_s, before_s)` over the stored
    /// commands `k` and motors `i`. Changes closer than 1 ps to either end are ignored: they
    /// are the ends themselves, up to rounding.
    fn next_switch_s(&self, delays_s: &[f64; 3], after_s: f64, before_s: f64) -> Option<f64> {
        const TOLERANCE_S: f64 = 1e-12;
        let longest_s = delays_s.iter().copied().fold(0.0, f64::max);
        let mut next: Option<f64> = None;
        for back_idx in 1..=self.n_stored {
            let idx = (self.next_idx + DELAY_LINE_CAPACITY - back_idx) % DELAY_LINE_CAPACITY;
            let start_s = self.start_times_s[idx];
            if start_s + longest_s <= after_s {
                break; // older commands reached every motor before `after_s`
            }
            for delay_s in delays_s {
                let switch_s = start_s + delay_s;
                if switch_s > after_s + TOLERANCE_S
                    && switch_s < before_s - TOLERANCE_S
                    && next.is_none_or(|n| switch_s < n)
                {
                    next = Some(switch_s);
                }
            }
        }
        next
    }
}

/// Run options of [`Stage3`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Stage3Options {
    /// RK4 substeps per [`Plant::advance`](crate::Plant::advance) call, at least 1.
    pub substeps: u32,
}

impl Default for Stage3Options {
    fn default() -> Self {
        Self { substeps: 4 }
    }
}

const STATE_NAMES: &[&str] = &[
    "z_m",
    "theta_x_rad",
    "theta_y_rad",
    "z_dot_m_per_s",
    "theta_x_dot_rad_per_s",
    "theta_y_dot_rad_per_s",
    "cmd1_lagged",
    "cmd2_lagged",
    "cmd3_lagged",
];
const ENCODER_NAMES: &[&str] = &["z_m", "theta_x_rad", "theta_y_rad"];

/// The 3-DoF stage as a [`Plant`](crate::Plant). Drive `i` takes its force command in
/// `uq_v[i]`; the encoders report the target point's `z` \[m\], `theta_x` and `theta_y`
/// \[rad\]; `motor_currents_a` reports the lagged commands `c_i` as q currents.
pub type Stage3 = Simulated<Stage3Physics, N_STATES>;

/// The physics of [`Stage3`]: the rigid body, the motor lags and force constants with the
/// parameters the plant was built with, and the delay line of the commands applied so far.
#[derive(Debug, Clone)]
pub struct Stage3Physics {
    params: Stage3Params,
    gains: Matrix3<f64>,
    history: DelayLine,
}

impl Stage3 {
    /// Builds the stage at rest; validates the parameters and options.
    pub fn new(params: Stage3Params, options: Stage3Options) -> Result<Self, ModelError> {
        params.validate("Stage3Params")?;
        check_substeps(options.substeps)?;
        let gains = rigid_body_gains(&params);
        let physics = Stage3Physics {
            params,
            gains,
            history: DelayLine::new(),
        };
        Ok(Self::from_model(
            physics,
            options.substeps,
            SVector::zeros(),
        ))
    }

    /// The parameters the plant was built with.
    pub fn params(&self) -> &Stage3Params {
        &self.model().params
    }
}

impl Stage3Physics {
    /// Derivative with the delayed commands `delayed` reaching the motors now.
    fn derivative_u(
        &self,
        x: &SVector<f64, N_STATES>,
        delayed: &[f64; 3],
    ) -> SVector<f64, N_STATES> {
        let p = &self.params;
        let target = Vector3::new(x[0], x[1], x[2]);
        let displacements_m = motor_displacements_m(p, &target);
        let mut forces_n = Vector3::zeros();
        let mut x_dot = SVector::<f64, N_STATES>::zeros();
        for motor_idx in 0..N_DRIVES {
            let lagged = x[6 + motor_idx];
            forces_n[motor_idx] =
                force_constant(p, motor_idx, displacements_m[motor_idx]).0 * lagged;
            // seed 003, eq. (9): alpha c' + c = f_c(t - beta).
            x_dot[6 + motor_idx] = (delayed[motor_idx] - lagged) / p.lag_time_constant_s[motor_idx];
        }
        let acceleration = self.gains * forces_n;
        x_dot[0] = x[3];
        x_dot[1] = x[4];
        x_dot[2] = x[5];
        x_dot[3] = acceleration[0];
        x_dot[4] = acceleration[1];
        x_dot[5] = acceleration[2];
        x_dot
    }
}

impl ContinuousModel<N_STATES> for Stage3Physics {
    /// `voltages.uq_v` are taken as the already-delayed commands.
    fn derivative(
        &self,
        _t_s: f64,
        state: &SVector<f64, N_STATES>,
        voltages: &DriveVoltages,
    ) -> SVector<f64, N_STATES> {
        self.derivative_u(
            state,
            &[voltages.uq_v[0], voltages.uq_v[1], voltages.uq_v[2]],
        )
    }

    fn jacobian(
        &self,
        _t_s: f64,
        state: &SVector<f64, N_STATES>,
        _voltages: &DriveVoltages,
    ) -> Option<SMatrix<f64, N_STATES, N_STATES>> {
        let p = &self.params;
        let target = Vector3::new(state[0], state[1], state[2]);
        let displacements_m = motor_displacements_m(p, &target);
        let mut jacobian = SMatrix::<f64, N_STATES, N_STATES>::zeros();
        for axis_idx in 0..3 {
            jacobian[(axis_idx, 3 + axis_idx)] = 1.0;
        }
        for motor_idx in 0..N_DRIVES {
            let (value, slope) = force_constant(p, motor_idx, displacements_m[motor_idx]);
            let lagged = state[6 + motor_idx];
            let [xi, yi] = p.motor_xy_m[motor_idx];
            // d y_v,i / d (z, theta_x, theta_y).
            let displacement_gradient = [1.0, yi, -xi];
            for axis_idx in 0..3 {
                let gain = self.gains[(axis_idx, motor_idx)];
                jacobian[(3 + axis_idx, 6 + motor_idx)] = gain * value;
                for (coord_idx, d_displacement) in displacement_gradient.iter().enumerate() {
                    jacobian[(3 + axis_idx, coord_idx)] += gain * slope * lagged * d_displacement;
                }
            }
            jacobian[(6 + motor_idx, 6 + motor_idx)] = -1.0 / p.lag_time_constant_s[motor_idx];
        }
        Some(jacobian)
    }

    /// Kinetic energy of the rigid mover, `1/2 (m z_c'^2 + J_x theta_x'^2 + J_y theta_y'^2)`,
    /// with the centre-of-mass speed `z_c' = z' + y_0 theta_x' - x_0 theta_y'`.
    fn stored_energy_j(&self, _t_s: f64, state: &SVector<f64, N_STATES>) -> f64 {
        let p = &self.params;
        let [x0, y0] = p.com_xy_m;
        let com_speed = state[3] + y0 * state[4] - x0 * state[5];
        0.5 * (p.mass_kg * com_speed * com_speed
            + p.inertia_x_kg_m2 * state[4] * state[4]
            + p.inertia_y_kg_m2 * state[5] * state[5])
    }

    /// In: the motor forces times their points' speeds, `sum f_i y_v,i'`; nothing is
    /// dissipated (the seed's stage has no friction or damping).
    fn power_flow(
        &self,
        _t_s: f64,
        state: &SVector<f64, N_STATES>,
        _voltages: &DriveVoltages,
    ) -> PowerFlow {
        let p = &self.params;
        let target = Vector3::new(state[0], state[1], state[2]);
        let rates = Vector3::new(state[3], state[4], state[5]);
        let displacements_m = motor_displacements_m(p, &target);
        let speeds_m_per_s = motor_displacements_m(p, &rates);
        let mut flow = PowerFlow::default();
        for motor_idx in 0..N_DRIVES {
            let force_n =
                force_constant(p, motor_idx, displacements_m[motor_idx]).0 * state[6 + motor_idx];
            flow.input_w += force_n * speeds_m_per_s[motor_idx];
        }
        flow
    }
}

impl PlantModel<N_STATES> for Stage3Physics {
    const INFO: PlantInfo = PlantInfo {
        model: "stage3",
        n_states: N_STATES,
        n_drives: N_DRIVES,
        n_encoders: 3,
        state_names: STATE_NAMES,
        encoder_names: ENCODER_NAMES,
        sync_pair: None,
    };

    fn encoder_positions_m(&self, state: &SVector<f64, N_STATES>) -> [f64; MAX_ENCODERS] {
        padded(&[state[0], state[1], state[2]])
    }

    /// The lagged commands `c_i` as q currents.
    fn motor_currents_a(
        &self,
        state: &SVector<f64, N_STATES>,
    ) -> ([f64; MAX_DRIVES], [f64; MAX_DRIVES]) {
        ([0.0; MAX_DRIVES], padded(&[state[6], state[7], state[8]]))
    }

    /// Remembers the commands with the time they were applied, for the delay line.
    fn record_command(&mut self, commanded: &DriveVoltages, start_s: f64) {
        let [c1, c2, c3, ..] = commanded.uq_v;
        self.history.push(start_s, [c1, c2, c3]);
    }

    /// seed 003, eq. (10): a true delay; each motor gets the command applied `beta_i`
    /// before `time_s`.
    fn inputs_at(&self, _commanded: &DriveVoltages, time_s: f64) -> DriveVoltages {
        let mut delayed = DriveVoltages::default();
        for (motor_idx, slot) in delayed.uq_v.iter_mut().take(N_DRIVES).enumerate() {
            *slot = self
                .history
                .command_at(motor_idx, time_s - self.params.delay_s[motor_idx]);
        }
        delayed
    }

    /// The next time a delayed command reaches a motor.
    fn next_input_change_s(&self, after_s: f64, before_s: f64) -> Option<f64> {
        self.history
            .next_switch_s(&self.params.delay_s, after_s, before_s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Plant;

    fn commands(c1: f64, c2: f64, c3: f64) -> DriveVoltages {
        let mut voltages = DriveVoltages::default();
        voltages.uq_v[..3].copy_from_slice(&[c1, c2, c3]);
        voltages
    }

    #[test]
    fn rigid_body_gains_reproduce_seed_003_eq_37() {
        let gains = rigid_body_gains(&Stage3Params::table1());
        // Printed with 4 significant digits; P_21 with the sign eq. (7) gives (see docs).
        let printed: [[f64; 3]; 3] = [
            [0.05367, 0.04523, 0.04987],
            [-0.3333, 0.2879, 0.2576],
            [0.03333, -0.1889, 0.2444],
        ];
        for row in 0..3 {
            for col in 0..3 {
                let value = printed[row][col];
                let half_digit = 0.5 * 10f64.powf(value.abs().log10().floor() - 3.0);
                assert!(
                    (gains[(row, col)] - value).abs() <= half_digit + 1e-12,
                    "P[{row},{col}] = {} vs printed {value}",
                    gains[(row, col)]
                );
            }
        }
    }

    #[test]
    fn nominal_decoupling_matrix_reproduces_seed_003_eq_38() {
        let k0 = Stage3Params::table1().nominal_decoupling();
        let expected = Matrix3::new(0.5, -5.0, 0.0, 0.25, 2.5, -5.0, 0.25, 2.5, 5.0);
        assert!((k0 - expected).abs().max() < 1e-12, "{k0}");
    }

    #[test]
    fn nominal_decoupling_diagonalises_the_nominal_plant_eq_5() {
        let p = Stage3Params::table1();
        let nominal = nominal_rigid_body_gains(
            p.mass_kg,
            p.inertia_x_kg_m2,
            p.inertia_y_kg_m2,
            p.nominal_lengths_m,
        );
        let decoupled = nominal * p.nominal_decoupling();
        let expected = Matrix3::from_diagonal(&Vector3::new(1.0 / 20.0, 1.0 / 0.33, 1.0 / 0.45));
        assert!((decoupled - expected).abs().max() < 1e-12, "{decoupled}");
        // And eq. (7) reduces to eq. (3) on the nominal geometry.
        assert!(
            (rigid_body_gains(&Stage3Params::nominal()) - nominal)
                .abs()
                .max()
                < 1e-12
        );
    }

    #[test]
    fn force_constant_follows_table_3_and_holds_at_the_range_edge() {
        let p = Stage3Params::table1();
        assert_eq!(force_constant(&p, 1, 0.0), (11.54, -108.42));
        let y: f64 = 1e-3;
        let c = p.force_constant_poly_n_per_m_pow[2];
        let direct: f64 = c
            .iter()
            .enumerate()
            .map(|(j, a)| a * y.powi(j as i32))
            .sum();
        assert!((force_constant(&p, 2, y).0 - direct).abs() < 1e-12);
        let edge = force_constant(&p, 0, 0.002).0;
        assert_eq!(force_constant(&p, 0, 0.01), (edge, 0.0));
        assert_eq!(force_constant(&p, 5, 0.0), (0.0, 0.0));
    }

    #[test]
    fn a_step_command_appears_at_each_motor_exactly_its_delay_later() {
        // 5 kHz cycles split as the plant-server splits them at a 20 us command arrival; the
        // step is applied at t_c = 0.2 ms + 20 us, off every substep grid. Motor i's lagged
        // command must be exactly 0 until t_c + beta_i and then follow
        // 1 - exp(-(t - t_c - beta_i) / alpha_i).
        let params = Stage3Params::table1();
        let mut stage = Stage3::new(params.clone(), Stage3Options { substeps: 4 }).unwrap();
        let (period_s, arrival_s) = (2e-4, 2e-5);
        let step_at_s = period_s + arrival_s;
        let mut previous = commands(0.0, 0.0, 0.0);
        for cycle in 0..12 {
            let command = if cycle >= 1 {
                commands(1.0, 1.0, 1.0)
            } else {
                commands(0.0, 0.0, 0.0)
            };
            stage.advance(&previous, arrival_s);
            // Probe the interval after the arrival in 10 us pieces, as an observer would.
            let mut remaining_s = period_s - arrival_s;
            while remaining_s > 1e-12 {
                let piece_s = remaining_s.min(1e-5);
                stage.advance(&command, piece_s);
                remaining_s -= piece_s;
                let time_s = stage.time_s();
                for motor_idx in 0..3 {
                    let onset_s = step_at_s + params.delay_s[motor_idx];
                    let lagged = stage.state_vector()[6 + motor_idx];
                    let alpha_s = params.lag_time_constant_s[motor_idx];
                    if time_s <= onset_s + 1e-12 {
                        assert_eq!(lagged, 0.0, "motor {motor_idx} moved at {time_s} s");
                    } else {
                        let expected = 1.0 - (-(time_s - onset_s) / alpha_s).exp();
                        assert!(
                            (lagged - expected).abs() < 1e-9,
                            "motor {motor_idx} at {time_s} s: {lagged} vs {expected}"
                        );
                    }
                }
            }
            previous = command;
        }
    }

    #[test]
    fn each_motor_responds_only_after_its_own_delay() {
        // 10 kHz control with 2 substeps: delays 0.2, 0.1, 0.3 ms are 4, 2, 6 substeps.
        let mut stage = Stage3::new(Stage3Params::table1(), Stage3Options { substeps: 2 }).unwrap();
        let mut first_response_s = [f64::NAN; 3];
        for _ in 0..10 {
            stage.advance(&commands(1.0, 1.0, 1.0), 1e-4);
            for (motor_idx, first_s) in first_response_s.iter_mut().enumerate() {
                if first_s.is_nan() && stage.state_vector()[6 + motor_idx] != 0.0 {
                    // The response starts within the interval that just ended.
                    *first_s = stage.time_s() - 1e-4;
                }
            }
        }
        for (motor_idx, delay_s) in [2e-4, 1e-4, 3e-4].iter().enumerate() {
            assert!(
                (first_response_s[motor_idx] - delay_s).abs() < 1e-9,
                "motor {motor_idx}: response from {} s",
                first_response_s[motor_idx]
            );
        }
    }

    #[test]
    fn lagged_command_follows_the_first_order_step_response() {
        let mut stage = Stage3::new(Stage3Params::table1(), Stage3Options { substeps: 4 }).unwrap();
        for _ in 0..50 {
            stage.advance(&commands(2.0, 0.0, 0.0), 1e-4);
        }
        // t = 5 ms; command reached motor 1 at 0.2 ms, alpha_1 = 2 ms.
        let expected = 2.0 * (1.0 - (-(5e-3 - 2e-4) / 2e-3_f64).exp());
        let lagged = stage.state_vector()[6];
        assert!((lagged - expected).abs() < 1e-6, "{lagged} vs {expected}");
    }

    #[test]
    fn acceleration_is_rigid_gains_times_position_dependent_forces() {
        let stage = Stage3::new(Stage3Params::table1(), Stage3Options::default()).unwrap();
        let mut state = SVector::<f64, N_STATES>::zeros();
        state[0] = 5e-4; // z = 0.5 mm
        state[1] = 1e-3; // theta_x = 1 mrad
        state[6] = 1.0;
        state[7] = -0.5;
        state[8] = 0.25;
        let x_dot = stage.derivative(0.0, &state, &DriveVoltages::default());
        let p = stage.params();
        let y_v = motor_displacements_m(p, &Vector3::new(5e-4, 1e-3, 0.0));
        // Motor 1 at y = -0.1: z - 0.1 * 1e-3 = 0.4 mm.
        assert!((y_v[0] - 4e-4).abs() < 1e-15);
        let forces = Vector3::new(
            force_constant(p, 0, y_v[0]).0,
            -0.5 * force_constant(p, 1, y_v[1]).0,
            0.25 * force_constant(p, 2, y_v[2]).0,
        );
        let expected = rigid_body_gains(p) * forces;
        for axis_idx in 0..3 {
            assert!((x_dot[3 + axis_idx] - expected[axis_idx]).abs() < 1e-12);
        }
    }

    #[test]
    fn nominal_decoupling_of_the_nominal_stage_moves_only_z() {
        let mut stage = Stage3::new(Stage3Params::nominal(), Stage3Options::default()).unwrap();
        let command = Stage3Params::nominal().nominal_decoupling() * Vector3::new(1.0, 0.0, 0.0);
        for _ in 0..200 {
            stage.advance(&commands(command[0], command[1], command[2]), 1e-4);
        }
        let x = stage.state_vector();
        assert!(x[0] > 1e-5, "z = {}", x[0]);
        assert!(
            x[1].abs() < 1e-12 * x[0].abs().max(1.0) && x[2].abs() < 1e-12,
            "{x}"
        );
    }

    #[test]
    fn delay_line_returns_zero_before_the_first_command_and_never_allocates_more() {
        let mut line = DelayLine::new();
        assert_eq!(line.command_at(0, 1.0), 0.0);
        for step_idx in 0..(DELAY_LINE_CAPACITY + 10) {
            line.push(step_idx as f64, [step_idx as f64; 3]);
        }
        assert_eq!(line.start_times_s.len(), DELAY_LINE_CAPACITY);
        assert_eq!(line.command_at(1, 1030.5), 1030.0);
        // Older than the buffer: the oldest remembered command (index 10).
        assert_eq!(line.command_at(1, 0.0), 10.0);
    }

    #[test]
    fn shipped_params_file_equals_table1() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("params/stage3.toml");
        assert_eq!(
            Stage3Params::from_toml_file(&path).unwrap(),
            Stage3Params::table1()
        );
    }
}
