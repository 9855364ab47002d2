//! Seed 002's flatness-based control in successive loops for the H-gantry (`hgantry12`):
//! three chained subsystems, positions -> velocities -> currents, each stabilised by
//! inverting its own dynamics with a diagonal gain (eqs. (65)-(67)).
//!
//! State as in seed 002, eq. (33), and `models::hgantry12`: `x_1,3 = q = (X, Theta, Y)`,
//! `x_4,6 = q'`, `x_7,12 = (i_d1, i_q1, i_d2, i_q2, i_d3, i_q3)`; outputs `u = (u_d, u_q)` per
//! drive (X1, X2, head), eq. (34).
//!
//! * Loop 1, eq. (65) (`f_1,3 = 0`, `g_1,3 = I`): the velocity setpoint
//!   `v_1 = q'_d = q'_r - K_1 (q - q_r)`.
//! * Loop 2, eq. (66): `q'' = M^-1 (Q(F) - C q' - D q' - K q)` (docs/models.md, the
//!   physically consistent model, not the seed's typed formulas), so the loop asks for the
//!   acceleration `a = dv_1/dt - K_2 (q' - v_1)`, `dv_1/dt = q''_r - K_1 (q' - q'_r)`, and
//!   inverts the mechanics: generalised force `Q = M a + C q' + D q' + K q`, motor thrusts
//!   from `Q = (F_1 + F_2, (L/2) cos Theta (F_1 - F_2), F_3)`. The virtual inputs are the
//!   thrusts; the non-flat current setpoints follow from them: `i_d* = 0` and
//!   `i_q* = F / k_t` with `k_t = 1.5 (pi/tau) lambda` (61 N/A), exact for any saliency when
//!   `i_d = 0`.
//! * Loop 3, eq. (67): the dq motor equations inverted with the corrected signs of
//!   docs/models.md, `u_d = L_d (-K_3d (i_d - i_d*)) + R i_d - w L_q i_q`,
//!   `u_q = L_q (-K_3q (i_q - i_q*)) + R i_q + w (L_d i_d + lambda)`, `w = (pi/tau) v`.
//!
//! Departures from the seed, and why:
//!
//! * Eq. (66)'s text calls its gain `K_3`, and eq. (67) says its output "becomes setpoint to
//!   the subsystem of Eq. (60)": copy-paste typos; the gains are `K_1`, `K_2`, `K_3` and
//!   `u` goes to the plant.
//! * Eq. (66)'s setpoint list omits `x_11^d`; all six current setpoints are used.
//! * Eq. (67)'s `dx_7,12^d/dt` is taken as 0: the current setpoints are built from
//!   estimated velocities, and differencing them would amplify the encoder noise. With
//!   `K_3` well above `K_2` this costs a lag of about `1/K_3` (0.5 ms) in the current loop.
//! * The law sees no velocities: `q'` comes from a [`KinematicObserver`] per encoder
//!   (`X = (X1 + X2)/2`, `Theta = asin((X1 - X2)/L)`, `Y` from the head encoder), and the
//!   measured `i_d`, `i_q`.
//!
//! Integral action (`integral = true`, not in seed 002): loop 1 becomes
//! `v_1 = q'_r - K_1 e - K_I int e`, `e = q - q_r`, with `K_I = K_1^2 / 4` per axis, which
//! makes the position error `e'' + K_1 e' + K_I e = 0` critically damped (a double pole at
//! `K_1 / 2`) while a constant force (friction, a wrong mass under constant acceleration)
//! no longer leaves a steady error. The feed-forward of loop 2 gets the matching
//! `-K_I e`. No anti-windup (the integral is of a small tracking error).
//!
//! Gains (defaults, rad/s): `K_1 = diag(60, 60, 60)`, `K_2 = diag(300, 300, 300)`,
//! `K_3 = 2000` on every current. Each loop is five to seven times faster than the one it
//! feeds, so the cascade behaves like three first-order lags; `K_3 T = 0.2` at 10 kHz keeps
//! the sampled current loop far from its stability limit (`K_3 T < 2`). The reference is
//! read from encoder channels 0, 1 (`x1`, `x2`) and 2 (`y`), with velocity and acceleration.
//!
//! `step` does not allocate.

use models::hgantry12::{coriolis_matrix, damping_matrix, mass_matrix, Hgantry12Params};
use nalgebra::Vector3;
use serde::Deserialize;

use crate::config::{
    check_limit, design_params, invalid, parse, require_drives, require_model, resolve_bandwidth,
    BandwidthOutOfRange, LawConfigError, LawContext,
};
use crate::estimator::KinematicObserver;
use crate::law::{ControlInput, ControlLaw, ControlOutput};

/// Gains and limits of [`Flatness`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FlatnessGains {
    /// Diagonal of `K_1` for `(X, Theta, Y)` \[1/s\].
    pub k1_per_s: [f64; 3],
    /// Diagonal of `K_2` for `(X', Theta', Y')` \[1/s\].
    pub k2_per_s: [f64; 3],
    /// Diagonal of `K_3` for `(i_d1, i_q1, i_d2, i_q2, i_d3, i_q3)` \[1/s\].
    pub k3_per_s: [f64; 6],
    /// Bandwidth of the encoder velocity observers \[Hz\].
    pub observer_bandwidth_hz: f64,
    /// Clamp on the q-current setpoints \[A\].
    pub current_limit_a: f64,
    /// Clamp on the output voltages \[V\].
    pub voltage_limit_v: f64,
    /// Integral action in loop 1 with `K_I = K_1^2 / 4` (see the module docs).
    pub integral: bool,
}

impl Default for FlatnessGains {
    fn default() -> Self {
        Self {
            k1_per_s: [60.0; 3],
            k2_per_s: [300.0; 3],
            k3_per_s: [2000.0; 6],
            observer_bandwidth_hz: 300.0,
            current_limit_a: 20.0,
            voltage_limit_v: 300.0,
            integral: false,
        }
    }
}

/// Setpoints and inner quantities of the last step, for inspection and tests.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct FlatnessInternals {
    /// Estimated `(X, Theta, Y)`.
    pub q: [f64; 3],
    /// Estimated `q'`.
    pub q_dot: [f64; 3],
    /// Velocity setpoint `v_1` (eq. (65)).
    pub velocity_setpoint: [f64; 3],
    /// Thrust per motor \[N\] (virtual input of loop 2).
    pub thrust_n: [f64; 3],
    /// q-current setpoints \[A\].
    pub current_q_setpoint_a: [f64; 3],
}

/// Flatness-based control in successive loops for `hgantry12` (drives 0, 1, 2).
#[derive(Debug, Clone)]
pub struct Flatness {
    params: Hgantry12Params,
    gains: FlatnessGains,
    observers: [KinematicObserver; 3],
    internals: FlatnessInternals,
    /// Integral of the position error `q - q_r` (integral option) \[m s, rad s\].
    error_integral: Vector3<f64>,
}

impl Flatness {
    /// The law for the design model `params` with `gains`.
    pub fn new(params: Hgantry12Params, gains: FlatnessGains) -> Self {
        Self {
            params,
            gains,
            observers: [KinematicObserver::new(gains.observer_bandwidth_hz); 3],
            internals: FlatnessInternals::default(),
            error_integral: Vector3::zeros(),
        }
    }

    /// Quantities of the last step.
    pub fn internals(&self) -> &FlatnessInternals {
        &self.internals
    }

    /// Generalised coordinates and velocities from the encoder channels `(X1, X2, Y)`.
    fn coordinates(
        &self,
        positions: [f64; 3],
        velocities: [f64; 3],
    ) -> (Vector3<f64>, Vector3<f64>) {
        let length_m = self.params.beam_length_m;
        // seed 002, eq. (1): Theta = asin((X1 - X2) / L).
        let theta = ((positions[0] - positions[1]) / length_m)
            .clamp(-1.0, 1.0)
            .asin();
        let lever_m = length_m * theta.cos();
        (
            Vector3::new(0.5 * (positions[0] + positions[1]), theta, positions[2]),
            Vector3::new(
                0.5 * (velocities[0] + velocities[1]),
                (velocities[0] - velocities[1]) / lever_m,
                velocities[2],
            ),
        )
    }
}

impl ControlLaw for Flatness {
    fn name(&self) -> &'static str {
        "flatness"
    }

    fn step(&mut self, input: &ControlInput<'_>, output: &mut ControlOutput) {
        *output = ControlOutput::default();
        if input.encoder_counts.len() < 3
            || input.current_d_a.len() < 3
            || input.current_q_a.len() < 3
        {
            return;
        }
        let p = &self.params;
        let g = &self.gains;
        let mut positions = [0.0; 3];
        let mut velocities = [0.0; 3];
        for channel in 0..3 {
            positions[channel] = input.position_m(channel);
            self.observers[channel].update(positions[channel], input.period_s);
            velocities[channel] = self.observers[channel].velocity_m_s();
        }
        let (q, q_dot) = self.coordinates(positions, velocities);
        let r = input.reference;
        let (q_ref, q_dot_ref) = self.coordinates(
            [r.position_m[0], r.position_m[1], r.position_m[2]],
            [r.velocity_m_s[0], r.velocity_m_s[1], r.velocity_m_s[2]],
        );
        let length_m = p.beam_length_m;
        let q_ddot_ref = Vector3::new(
            0.5 * (r.acceleration_m_s2[0] + r.acceleration_m_s2[1]),
            (r.acceleration_m_s2[0] - r.acceleration_m_s2[1]) / (length_m * q_ref[1].cos()),
            r.acceleration_m_s2[2],
        );
        let k1 = Vector3::from(g.k1_per_s);
        let k2 = Vector3::from(g.k2_per_s);

        // Loop 1, seed 002 eq. (65): v_1 = q'_r - K_1 (q - q_r) (- K_I int (q - q_r)).
        let error = q - q_ref;
        let mut velocity_setpoint = q_dot_ref - k1.component_mul(&error);
        // Its derivative along the motion, the feed-forward of eq. (66).
        let mut velocity_setpoint_dot = q_ddot_ref - k1.component_mul(&(q_dot - q_dot_ref));
        if g.integral {
            let k_integral = k1.component_mul(&k1) * 0.25;
            self.error_integral += error * input.period_s;
            velocity_setpoint -= k_integral.component_mul(&self.error_integral);
            velocity_setpoint_dot -= k_integral.component_mul(&error);
        }
        // Loop 2, eq. (66): acceleration asked of the mechanics, then the inverse dynamics.
        let acceleration = velocity_setpoint_dot - k2.component_mul(&(q_dot - velocity_setpoint));
        let generalised_force = mass_matrix(p, &q) * acceleration
            + coriolis_matrix(p, &q, &q_dot) * q_dot
            + damping_matrix(p, &q) * q_dot
            + Vector3::new(0.0, p.joint_stiffness_n_m_per_rad * q[1], 0.0);
        let lever_m = 0.5 * length_m * q[1].cos();
        let thrust_n = [
            0.5 * (generalised_force[0] + generalised_force[1] / lever_m),
            0.5 * (generalised_force[0] - generalised_force[1] / lever_m),
            generalised_force[2],
        ];

        // Loop 3, eq. (67), with the current setpoints of the non-flat states.
        let mut current_q_setpoint_a = [0.0; 3];
        for drive_idx in 0..3 {
            let force_constant = p.force_constant_n_per_a(drive_idx);
            let iq_set =
                (thrust_n[drive_idx] / force_constant).clamp(-g.current_limit_a, g.current_limit_a);
            current_q_setpoint_a[drive_idx] = iq_set;
            let id = input.current_d_a[drive_idx];
            let iq = input.current_q_a[drive_idx];
            let (ld, lq) = (p.inductance_d_h[drive_idx], p.inductance_q_h[drive_idx]);
            let resistance = p.resistance_ohm[drive_idx];
            // Electrical speed w = (pi / tau) v of the mover (encoder velocity).
            let omega = std::f64::consts::PI / p.pole_pitch_m[drive_idx] * velocities[drive_idx];
            let ud = ld * (-g.k3_per_s[2 * drive_idx] * id) + resistance * id - omega * lq * iq;
            let uq = lq * (-g.k3_per_s[2 * drive_idx + 1] * (iq - iq_set))
                + resistance * iq
                + omega * (ld * id + p.flux_linkage_wb[drive_idx]);
            let limit = g.voltage_limit_v;
            output.ud_v[drive_idx] = if ud.is_finite() {
                ud.clamp(-limit, limit)
            } else {
                0.0
            };
            output.uq_v[drive_idx] = if uq.is_finite() {
                uq.clamp(-limit, limit)
            } else {
                0.0
            };
        }
        self.internals = FlatnessInternals {
            q: [q[0], q[1], q[2]],
            q_dot: [q_dot[0], q_dot[1], q_dot[2]],
            velocity_setpoint: [
                velocity_setpoint[0],
                velocity_setpoint[1],
                velocity_setpoint[2],
            ],
            thrust_n,
            current_q_setpoint_a,
        };
    }

    fn reset(&mut self) {
        for obs in &mut self.observers {
            obs.reset();
        }
        self.internals = FlatnessInternals::default();
        self.error_integral = Vector3::zeros();
    }
}

/// `law = "flatness"` parameters; defaults are [`FlatnessGains::default`].
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FlatnessParams {
    /// Diagonal of `K_1` for `(X, Theta, Y)` \[1/s\].
    pub k1_per_s: [f64; 3],
    /// Diagonal of `K_2` for `(X', Theta', Y')` \[1/s\].
    pub k2_per_s: [f64; 3],
    /// Diagonal of `K_3` for `(i_d1, i_q1, i_d2, i_q2, i_d3, i_q3)` \[1/s\].
    pub k3_per_s: [f64; 6],
    /// Velocity observer bandwidth \[Hz\]; 300 (at most 0.2/T) by default.
    pub observer_bandwidth_hz: Option<f64>,
    /// Clamp on the q-current setpoints \[A\].
    pub current_limit_a: f64,
    /// Clamp on the output voltages \[V\].
    pub voltage_limit_v: f64,
    /// Integral action in loop 1 (`K_I = K_1^2 / 4`); off by default.
    pub integral: bool,
}

impl Default for FlatnessParams {
    fn default() -> Self {
        let g = FlatnessGains::default();
        Self {
            k1_per_s: g.k1_per_s,
            k2_per_s: g.k2_per_s,
            k3_per_s: g.k3_per_s,
            observer_bandwidth_hz: None,
            current_limit_a: g.current_limit_a,
            voltage_limit_v: g.voltage_limit_v,
            integral: g.integral,
        }
    }
}

/// Builds `flatness` (an entry of [`crate::factory::build_law`]'s table).
pub(crate) fn build(
    params: &toml::Table,
    ctx: &LawContext,
) -> Result<Box<dyn ControlLaw>, LawConfigError> {
    const LAW: &str = "flatness";
    require_model(ctx, LAW, &["hgantry12"], "the H-gantry `hgantry12`")?;
    require_drives(ctx, LAW, &[0, 1, 2], "all three motors")?;
    let p: FlatnessParams = parse(params)?;
    for (field, values) in [
        ("k1_per_s", &p.k1_per_s[..]),
        ("k2_per_s", &p.k2_per_s[..]),
        ("k3_per_s", &p.k3_per_s[..]),
    ] {
        if !values.iter().all(|v| v.is_finite() && *v > 0.0) {
            return Err(invalid(
                field,
                format!("gains must be finite and > 0 (got {values:?})"),
            ));
        }
    }
    // The sampled current loop i' = -K_3 i is stable for K_3 T < 2; keep a margin.
    if p.k3_per_s.iter().any(|k| k * ctx.period_s > 1.0) {
        return Err(invalid(
            "k3_per_s",
            format!(
                "must be <= 1/T = {} 1/s at this rate (got {:?})",
                1.0 / ctx.period_s,
                p.k3_per_s
            ),
        ));
    }
    check_limit("current_limit_a", p.current_limit_a)?;
    check_limit("voltage_limit_v", p.voltage_limit_v)?;
    // The same rule as the other laws' observers; this law's message does not name the period.
    let observer_bandwidth_hz = resolve_bandwidth(
        p.observer_bandwidth_hz,
        FlatnessGains::default().observer_bandwidth_hz,
        ctx.period_s,
    )
    .map_err(|BandwidthOutOfRange { hz, max_hz }| {
        invalid(
            "observer_bandwidth_hz",
            format!("must be in (0, {max_hz}] Hz (got {hz})"),
        )
    })?;
    let design = design_params::<Hgantry12Params>(ctx)?;
    Ok(Box::new(Flatness::new(
        design,
        FlatnessGains {
            k1_per_s: p.k1_per_s,
            k2_per_s: p.k2_per_s,
            k3_per_s: p.k3_per_s,
            observer_bandwidth_hz,
            current_limit_a: p.current_limit_a,
            voltage_limit_v: p.voltage_limit_v,
            integral: p.integral,
        },
    )))
}
