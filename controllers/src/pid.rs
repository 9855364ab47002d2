//! Independent PID position loop per motor (the industrial baseline seed 000 argues against).
//!
//! For each drive `d` the law reads encoder `d` and the reference of channel `d`:
//! `u = kp e + I - kd v_hat`, with `e = y_ref - y`, `I' = ki e`, and `v_hat` the encoder
//! velocity from a [`KinematicObserver`]. The derivative acts on the measurement (filtered
//! by the observer), not on the error, so reference steps do not kick the output.
//! Anti-windup by clamping (conditional integration): the integrator is frozen while the
//! output is saturated and the error would push it further into saturation.

use serde::Deserialize;

use crate::config::{check_bandwidth, check_limit, invalid, parse, LawConfigError, LawContext};
use crate::estimator::KinematicObserver;
use crate::law::{clamp_voltage, ControlInput, ControlLaw, ControlOutput, MAX_DRIVES};

/// Gains and limits of [`Pid`], the same for every drive.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PidGains {
    /// Proportional gain \[V/m\].
    pub kp_v_per_m: f64,
    /// Integral gain \[V/(m s)\].
    pub ki_v_per_m_s: f64,
    /// Derivative gain on the measured velocity \[V s/m\].
    pub kd_v_s_per_m: f64,
    /// Output clamp per drive \[V\] (positive).
    pub output_limit_v: f64,
    /// Bandwidth of the velocity observer \[Hz\].
    pub observer_bandwidth_hz: f64,
}

impl Default for PidGains {
    /// Tuned on the Table 1 model (any `l1`): about 0.35 s to settle within 2 % of a step,
    /// without overshoot beyond a few percent; the back-EMF (`k_e k_t / R = 360 N s/m` per
    /// motor) already damps the loop, so the derivative gain is small.
    fn default() -> Self {
        Self {
            kp_v_per_m: 1500.0,
            ki_v_per_m_s: 3000.0,
            kd_v_s_per_m: 5.0,
            output_limit_v: 300.0,
            observer_bandwidth_hz: 300.0,
        }
    }
}

/// PID per motor with derivative on measurement and clamping anti-windup.
#[derive(Debug, Clone)]
pub struct Pid {
    gains: PidGains,
    observers: [KinematicObserver; MAX_DRIVES],
    integrator_v: [f64; MAX_DRIVES],
}

impl Pid {
    /// A PID law with `gains` on every drive.
    pub fn new(gains: PidGains) -> Self {
        Self {
            gains,
            observers: [KinematicObserver::new(gains.observer_bandwidth_hz); MAX_DRIVES],
            integrator_v: [0.0; MAX_DRIVES],
        }
    }

    /// The gains in use.
    pub fn gains(&self) -> &PidGains {
        &self.gains
    }
}

/// One PID update with clamping anti-windup; returns the clamped output and updates
/// `integrator_v`. Shared with the thrust-allocation law's common loop.
pub(crate) fn pid_update(
    gains: &PidGains,
    error_m: f64,
    velocity_m_s: f64,
    period_s: f64,
    integrator_v: &mut f64,
) -> f64 {
    let limit_v = gains.output_limit_v.abs();
    let unclamped_v =
        gains.kp_v_per_m * error_m + *integrator_v - gains.kd_v_s_per_m * velocity_m_s;
    let saturated_high = unclamped_v > limit_v && error_m > 0.0;
    let saturated_low = unclamped_v < -limit_v && error_m < 0.0;
    if !(saturated_high || saturated_low) && period_s.is_finite() && period_s > 0.0 {
        *integrator_v =
            (*integrator_v + gains.ki_v_per_m_s * error_m * period_s).clamp(-limit_v, limit_v);
    }
    clamp_voltage(unclamped_v, limit_v)
}

impl ControlLaw for Pid {
    fn name(&self) -> &'static str {
        "pid"
    }

    fn step(&mut self, input: &ControlInput<'_>, output: &mut ControlOutput) {
        *output = ControlOutput::default();
        let n = input.encoder_counts.len().min(MAX_DRIVES);
        for idx in 0..n {
            let y_m = input.position_m(idx);
            self.observers[idx].update(y_m, input.period_s);
            let error_m = input.reference.position_m[idx] - y_m;
            output.uq_v[idx] = pid_update(
                &self.gains,
                error_m,
                self.observers[idx].velocity_m_s(),
                input.period_s,
                &mut self.integrator_v[idx],
            );
        }
    }

    fn reset(&mut self) {
        for obs in &mut self.observers {
            obs.reset();
        }
        self.integrator_v = [0.0; MAX_DRIVES];
    }
}

/// PID gains as written in a scenario; defaults are [`PidGains::default`].
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PidGainParams {
    /// Proportional gain \[V/m\].
    pub kp_v_per_m: f64,
    /// Integral gain \[V/(m s)\].
    pub ki_v_per_m_s: f64,
    /// Derivative gain on the measured velocity \[V s/m\].
    pub kd_v_s_per_m: f64,
    /// Output clamp \[V\].
    pub output_limit_v: f64,
    /// Velocity observer bandwidth \[Hz\]; the law's default (at most 0.2/T) if unset.
    pub observer_bandwidth_hz: Option<f64>,
}

impl Default for PidGainParams {
    fn default() -> Self {
        let g = PidGains::default();
        Self {
            kp_v_per_m: g.kp_v_per_m,
            ki_v_per_m_s: g.ki_v_per_m_s,
            kd_v_s_per_m: g.kd_v_s_per_m,
            output_limit_v: g.output_limit_v,
            observer_bandwidth_hz: None,
        }
    }
}

impl PidGainParams {
    /// Checks the gains; also the thrust-allocation law's common loop.
    pub(crate) fn validate(&self, ctx: &LawContext) -> Result<PidGains, LawConfigError> {
        for (field, v) in [
            ("kp_v_per_m", self.kp_v_per_m),
            ("ki_v_per_m_s", self.ki_v_per_m_s),
            ("kd_v_s_per_m", self.kd_v_s_per_m),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(invalid(field, format!("must be finite and >= 0 (got {v})")));
            }
        }
        check_limit("output_limit_v", self.output_limit_v)?;
        let observer_bandwidth_hz = check_bandwidth(
            "observer_bandwidth_hz",
            self.observer_bandwidth_hz,
            PidGains::default().observer_bandwidth_hz,
            ctx,
        )?;
        Ok(PidGains {
            kp_v_per_m: self.kp_v_per_m,
            ki_v_per_m_s: self.ki_v_per_m_s,
            kd_v_s_per_m: self.kd_v_s_per_m,
            output_limit_v: self.output_limit_v,
            observer_bandwidth_hz,
        })
    }
}

/// `law = "pid"` parameters (the same gains on every owned drive).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(transparent)]
pub struct PidParams {
    /// Gains.
    pub gains: PidGainParams,
}

/// Builds `pid` (an entry of [`crate::factory::build_law`]'s table).
pub(crate) fn build(
    params: &toml::Table,
    ctx: &LawContext,
) -> Result<Box<dyn ControlLaw>, LawConfigError> {
    let p: PidParams = parse(params)?;
    let gains = p.gains.validate(ctx)?;
    if ctx.drives.is_empty() {
        return Err(LawConfigError::Unsupported {
            law: "pid",
            reason: "the controller owns no drive".to_string(),
        });
    }
    Ok(Box::new(Pid::new(gains)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn integrator_freezes_while_saturated_in_the_error_direction() {
        let gains = PidGains {
            kp_v_per_m: 1000.0,
            ki_v_per_m_s: 1000.0,
            kd_v_s_per_m: 0.0,
            output_limit_v: 10.0,
            observer_bandwidth_hz: 100.0,
        };
        let mut integ = 0.0;
        // Large positive error: output saturates at +10 V and the integrator stays at 0.
        for _ in 0..1000 {
            let u = pid_update(&gains, 1.0, 0.0, 1e-3, &mut integ);
            assert_eq!(u, 10.0);
        }
        assert_eq!(integ, 0.0);
        // Error reverses: integrator may move again (towards leaving saturation).
        let u = pid_update(&gains, -0.001, 0.0, 1e-3, &mut integ);
        assert!(u < 0.0 && integ < 0.0);
    }

    #[test]
    fn derivative_acts_on_measurement_not_reference() {
        let gains = PidGains {
            kp_v_per_m: 0.0,
            ki_v_per_m_s: 0.0,
            kd_v_s_per_m: 2.0,
            output_limit_v: 100.0,
            observer_bandwidth_hz: 100.0,
        };
        let mut integ = 0.0;
        assert_eq!(pid_update(&gains, 5.0, 0.0, 1e-3, &mut integ), 0.0);
        assert_eq!(pid_update(&gains, 0.0, 1.5, 1e-3, &mut integ), -3.0);
    }
}
