//! Thrust-allocation baseline of seed 000 (its ref. \[1\], Li, Yao and Wang 2018), in two
//! readings.
//!
//! Seed 000 describes the baseline only by its allocation ratio
//! `u1 / u2 = k_t2 l2 / (k_t1 l1)` (Section 3).
//!
//! # `thrust-allocation`: as the paper's comparison runs it
//!
//! The same GSLQR feedback as Algo (1) (`u = -K eps`, eq. (30), same `Q`, `R` and design
//! `l1`), whose total voltage `U = u1 + u2` is redistributed between the motors in the
//! seed's ratio: `u1 = U a1 / (a1 + a2)`, `u2 = U a2 / (a1 + a2)` with `a1 = k_t2 l2` and
//! `a2 = k_t1 l1`, so `u1 / u2 = k_t2 l2 / (k_t1 l1)`. With equal coils this puts the
//! thrusts in the ratio `f1 / f2 = l2 / l1`: no torque about the centroid from the common
//! drive. What the redistribution removes is GSLQR's differential voltage `u1 - u2`.
//!
//! # `thrust-allocation-pid`: a stand-alone centroid loop (our earlier reading)
//!
//! 1. One position loop on the centroid: `y_C = (l2 y1 + l1 y2) / L` (seed 000, eq. (2)),
//!    with a PID ([`PidGains`]: derivative on the measured centroid velocity, clamping
//!    anti-windup) giving a common voltage `U` against the error `yd - y_C`.
//! 2. The voltage is split in the seed's ratio: `u1 = w1 U`, `u2 = w2 U` with
//!    `w1 = 2 k_t2 l2 / (k_t1 l1 + k_t2 l2)`, `w2 = 2 k_t1 l1 / (k_t1 l1 + k_t2 l2)`, so
//!    `u1 / u2 = k_t2 l2 / (k_t1 l1)` and `w1 = w2 = 1` for a centred load. With equal coil
//!    resistances this puts the thrusts in the ratio `f1 / f2 = l2 / l1`, which produces no
//!    torque about the centroid (`f1 l1 = f2 l2`), so the common loop does not excite the
//!    beam rotation.
//!
//! Departures: ref. \[1\] wraps the allocation in an adaptive robust controller with its own
//! synchronisation loop; the seed compares only against the allocation, so we keep no
//! rotation loop (the joint stiffness `K_alpha` alone keeps `y1 ~ y2`). The split is applied
//! to voltages, as the seed writes it, not to forces: the back-EMF `k_e y'` is common to
//! both motors while they move together, so the thrust ratio is exact only at low speed.

use serde::Deserialize;

use nalgebra::SMatrix;

use crate::config::{gantry_design, parse, LawConfigError, LawContext};
use crate::estimator::KinematicObserver;
use crate::gslqr::{feedback, GantryErrorState, GslqrOptions, GslqrParams};
use crate::law::{clamp_voltage, ControlInput, ControlLaw, ControlOutput};
use crate::pid::{pid_update, PidGainParams, PidGains};

/// Geometry and motor constants the allocation needs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AllocationGeometry {
    /// Distance from Y1 to the centroid \[m\].
    pub l1_m: f64,
    /// Distance from Y2 to the centroid \[m\].
    pub l2_m: f64,
    /// Thrust constant of Y1 \[N/A\].
    pub kt1_n_per_a: f64,
    /// Thrust constant of Y2 \[N/A\].
    pub kt2_n_per_a: f64,
}

impl AllocationGeometry {
    /// The split weights `(w1, w2)` (see the module documentation), `w1 + w2 = 2`.
    pub fn weights(&self) -> (f64, f64) {
        let a1 = self.kt2_n_per_a * self.l2_m;
        let a2 = self.kt1_n_per_a * self.l1_m;
        (2.0 * a1 / (a1 + a2), 2.0 * a2 / (a1 + a2))
    }

    fn from_design(
        ctx: &LawContext,
        law: &'static str,
        l1: Option<f64>,
    ) -> Result<Self, LawConfigError> {
        let design = gantry_design(ctx, law, l1)?;
        Ok(Self {
            l1_m: design.l1_m,
            l2_m: design.params.beam_length_m - design.l1_m,
            kt1_n_per_a: design.params.force_constant1_n_per_a,
            kt2_n_per_a: design.params.force_constant2_n_per_a,
        })
    }
}

/// GSLQR feedback with its total voltage redistributed in the seed's ratio.
#[derive(Debug, Clone)]
pub struct ThrustAllocation {
    k: SMatrix<f64, 2, 6>,
    state: GantryErrorState,
    weights: (f64, f64),
    voltage_limit_v: f64,
}

impl ThrustAllocation {
    /// The law for the GSLQR gain `k` (from [`crate::gslqr::design_gslqr`]) and geometry.
    pub fn new(k: SMatrix<f64, 2, 6>, options: GslqrOptions, geometry: AllocationGeometry) -> Self {
        Self {
            k,
            state: GantryErrorState::new(options.observer_bandwidth_hz),
            weights: geometry.weights(),
            voltage_limit_v: options.voltage_limit_v.abs(),
        }
    }

    /// The split weights `(w1, w2)` in use.
    pub fn weights(&self) -> (f64, f64) {
        self.weights
    }
}

impl ControlLaw for ThrustAllocation {
    fn name(&self) -> &'static str {
        "thrust-allocation"
    }

    fn step(&mut self, input: &ControlInput<'_>, output: &mut ControlOutput) {
        *output = ControlOutput::default();
        let Some(eps) = self.state.update(input) else {
            return;
        };
        let u = feedback(&self.k, &eps); // seed 000, eq. (30)
                                         // The total, split so that u1 / u2 = k_t2 l2 / (k_t1 l1) (seed 000, Section 3).
        let half_total_v = 0.5 * (u[0] + u[1]);
        output.uq_v[0] = clamp_voltage(self.weights.0 * half_total_v, self.voltage_limit_v);
        output.uq_v[1] = clamp_voltage(self.weights.1 * half_total_v, self.voltage_limit_v);
    }

    fn reset(&mut self) {
        self.state.reset();
    }
}

/// Builds `thrust-allocation` (an entry of [`crate::factory::build_law`]'s table); its
/// parameters are those of `gslqr`.
pub(crate) fn build(
    params: &toml::Table,
    ctx: &LawContext,
) -> Result<Box<dyn ControlLaw>, LawConfigError> {
    const LAW: &str = "thrust-allocation";
    let p: GslqrParams = parse(params)?;
    if p.integral_weight.is_some() {
        return Err(crate::config::invalid(
            "integral_weight",
            "the thrust allocation has no integral option (the total voltage is split)".into(),
        ));
    }
    let setup = p.validate(ctx, LAW)?;
    let geometry = AllocationGeometry::from_design(ctx, LAW, p.l1_m)?;
    Ok(Box::new(ThrustAllocation::new(
        setup.gain()?,
        setup.options,
        geometry,
    )))
}

/// Common centroid PID loop with the seed's thrust allocation (`thrust-allocation-pid`).
#[derive(Debug, Clone)]
pub struct ThrustAllocationPid {
    gains: PidGains,
    common_gains: PidGains,
    geometry: AllocationGeometry,
    weights: (f64, f64),
    observer: KinematicObserver,
    integrator_v: f64,
}

impl ThrustAllocationPid {
    /// A law for the given loop gains (on `U`) and geometry; `gains.output_limit_v` limits
    /// each of `u1`, `u2`.
    pub fn new(gains: PidGains, geometry: AllocationGeometry) -> Self {
        let weights = geometry.weights();
        // Limit U so that neither w1 U nor w2 U exceeds the per-drive limit; the
        // anti-windup then acts on the common loop.
        let common_gains = PidGains {
            output_limit_v: gains.output_limit_v.abs() / weights.0.max(weights.1),
            ..gains
        };
        Self {
            gains,
            common_gains,
            geometry,
            weights,
            observer: KinematicObserver::new(gains.observer_bandwidth_hz),
            integrator_v: 0.0,
        }
    }

    /// The split weights `(w1, w2)` in use.
    pub fn weights(&self) -> (f64, f64) {
        self.weights
    }
}

impl ControlLaw for ThrustAllocationPid {
    fn name(&self) -> &'static str {
        "thrust-allocation-pid"
    }

    fn step(&mut self, input: &ControlInput<'_>, output: &mut ControlOutput) {
        *output = ControlOutput::default();
        if input.encoder_counts.len() < 2 {
            return;
        }
        let g = &self.geometry;
        let length_m = g.l1_m + g.l2_m;
        // seed 000, eq. (2).
        let yc_m = (g.l2_m * input.position_m(0) + g.l1_m * input.position_m(1)) / length_m;
        self.observer.update(yc_m, input.period_s);
        let error_m = input.reference.position_m[0] - yc_m;
        let common_v = pid_update(
            &self.common_gains,
            error_m,
            self.observer.velocity_m_s(),
            input.period_s,
            &mut self.integrator_v,
        );
        let limit_v = self.gains.output_limit_v.abs();
        output.uq_v[0] = (self.weights.0 * common_v).clamp(-limit_v, limit_v);
        output.uq_v[1] = (self.weights.1 * common_v).clamp(-limit_v, limit_v);
    }

    fn reset(&mut self) {
        self.observer.reset();
        self.integrator_v = 0.0;
    }
}

/// `law = "thrust-allocation-pid"` parameters: the centroid loop's PID gains (on the common
/// voltage) and the design load position.
//
// The gains are repeated rather than `#[serde(flatten)]`ed from [`PidGainParams`]: serde
// does not support `flatten` with `deny_unknown_fields`, and the unknown-field message must
// list every field of this law.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ThrustAllocationParams {
    /// Design load position `l1` \[m\]; the plant's `load_position_m` by default.
    pub l1_m: Option<f64>,
    /// Proportional gain \[V/m\].
    pub kp_v_per_m: f64,
    /// Integral gain \[V/(m s)\].
    pub ki_v_per_m_s: f64,
    /// Derivative gain \[V s/m\].
    pub kd_v_s_per_m: f64,
    /// Output clamp per drive \[V\].
    pub output_limit_v: f64,
    /// Velocity observer bandwidth \[Hz\]; the law's default (at most 0.2/T) if unset.
    pub observer_bandwidth_hz: Option<f64>,
}

impl Default for ThrustAllocationParams {
    fn default() -> Self {
        let g = PidGainParams::default();
        Self {
            l1_m: None,
            kp_v_per_m: g.kp_v_per_m,
            ki_v_per_m_s: g.ki_v_per_m_s,
            kd_v_s_per_m: g.kd_v_s_per_m,
            output_limit_v: g.output_limit_v,
            observer_bandwidth_hz: g.observer_bandwidth_hz,
        }
    }
}

impl ThrustAllocationParams {
    fn gains(&self) -> PidGainParams {
        PidGainParams {
            kp_v_per_m: self.kp_v_per_m,
            ki_v_per_m_s: self.ki_v_per_m_s,
            kd_v_s_per_m: self.kd_v_s_per_m,
            output_limit_v: self.output_limit_v,
            observer_bandwidth_hz: self.observer_bandwidth_hz,
        }
    }
}

/// Builds `thrust-allocation-pid` (an entry of [`crate::factory::build_law`]'s table).
pub(crate) fn build_pid(
    params: &toml::Table,
    ctx: &LawContext,
) -> Result<Box<dyn ControlLaw>, LawConfigError> {
    let p: ThrustAllocationParams = parse(params)?;
    let geometry = AllocationGeometry::from_design(ctx, "thrust-allocation-pid", p.l1_m)?;
    let gains = p.gains().validate(ctx)?;
    Ok(Box::new(ThrustAllocationPid::new(gains, geometry)))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::law::ReferencePoint;

    #[test]
    fn voltages_follow_the_seed_ratio() {
        let geometry = AllocationGeometry {
            l1_m: 0.2,
            l2_m: 0.6,
            kt1_n_per_a: 61.0,
            kt2_n_per_a: 50.0,
        };
        let mut law = ThrustAllocationPid::new(PidGains::default(), geometry);
        let mut reference = ReferencePoint::default();
        reference.position_m[0] = 1e-3;
        let input = ControlInput {
            time_s: 0.0,
            period_s: 1e-4,
            encoder_counts: &[0, 0],
            encoder_resolution_m: 1e-7,
            current_d_a: &[0.0; 2],
            current_q_a: &[0.0; 2],
            reference: &reference,
        };
        let mut out = ControlOutput::default();
        law.step(&input, &mut out);
        assert!(out.uq_v[0] > 0.0);
        let ratio = out.uq_v[0] / out.uq_v[1];
        assert!(
            (ratio - 50.0 * 0.6 / (61.0 * 0.2)).abs() < 1e-12,
            "ratio {ratio}"
        );
        let (w1, w2) = law.weights();
        assert!((w1 + w2 - 2.0).abs() < 1e-12);
    }

    #[test]
    fn gslqr_total_voltage_is_split_in_the_seed_ratio() {
        use crate::gslqr::{design_gslqr, Gslqr, SEED_Q_DIAG, SEED_R};
        use models::gantry6::Gantry6Params;
        let k = design_gslqr(&Gantry6Params::table1(), 0.2, SEED_Q_DIAG, SEED_R).unwrap();
        let geometry = AllocationGeometry {
            l1_m: 0.2,
            l2_m: 0.6,
            kt1_n_per_a: 61.0,
            kt2_n_per_a: 61.0,
        };
        let mut allocated = ThrustAllocation::new(k, GslqrOptions::default(), geometry);
        let mut gslqr = Gslqr::new(k, GslqrOptions::default());
        let mut reference = ReferencePoint::default();
        reference.position_m[0] = 0.1;
        let input = ControlInput {
            time_s: 0.0,
            period_s: 1e-4,
            encoder_counts: &[100, -300],
            encoder_resolution_m: 1e-7,
            current_d_a: &[0.0; 2],
            current_q_a: &[0.2, -0.1],
            reference: &reference,
        };
        let (mut out, mut out_gslqr) = (ControlOutput::default(), ControlOutput::default());
        allocated.step(&input, &mut out);
        gslqr.step(&input, &mut out_gslqr);
        let total = out_gslqr.uq_v[0] + out_gslqr.uq_v[1];
        assert!((out.uq_v[0] + out.uq_v[1] - total).abs() < 1e-9 * total.abs());
        // u1 / u2 = k_t2 l2 / (k_t1 l1) = 3.
        assert!((out.uq_v[0] / out.uq_v[1] - 3.0).abs() < 1e-12);
        assert_eq!(allocated.name(), "thrust-allocation");
    }
}
