//! Step-response characteristics of a sampled response, with the definitions of
//! python-control's `step_info` (0.10.2) and MATLAB's `stepinfo`: rise time from 10 % to
//! 90 % of the final value, settling time into a band of 2 % of it, overshoot and undershoot
//! in percent of it, the peak and when it happens.
//!
//! Like `step_info` on response data, everything is read off the samples (no interpolation
//! between them), the response is taken relative to its start (`y - y_init`, MATLAB's
//! `yinit`) and time from the step (`t - t_step`). `hiltest/tests/step_vs_python_control.rs`
//! computes these on recorded trajectories with the python `control` package and compares.
//!
//! ```no_run
//! use hiltest::step::{step_info, StepOptions};
//! // A first-order response sampled every 10 ms: y = 1 - exp(-t / 0.1).
//! let t: Vec<f64> = (0..200).map(|k| k as f64 * 0.01).collect();
//! let y: Vec<f64> = t.iter().map(|t| 1.0 - (-t / 0.1f64).exp()).collect();
//! let info = step_info(&t, &y, None, &StepOptions::default()).unwrap();
//! // 10-90 % of a first-order lag: 0.1 ln 9 = 0.2197 s, on the 10 ms grid.
//! assert!((info.rise_time_s.unwrap() - 0.22).abs() < 0.011);
//! assert_eq!(info.overshoot_percent, 0.0);
//! ```
//!
//! (The crate has no doctests, see its Cargo.toml; this example is the unit test
//! `the_module_example_holds`.)

/// Settings of the characteristics, as `step_info`'s keyword arguments.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepOptions {
    /// Settling band as a fraction of the final value (`SettlingTimeThreshold`, 0.02).
    pub settling_band: f64,
    /// Lower and upper fraction of the final value for the rise time (`RiseTimeLimits`,
    /// 0.1 and 0.9).
    pub rise_limits: (f64, f64),
}

impl Default for StepOptions {
    fn default() -> Self {
        Self {
            settling_band: 0.02,
            rise_limits: (0.1, 0.9),
        }
    }
}

/// The characteristics of one response; `None` where `step_info` gives NaN or raises
/// (a level never reached, a response that never settles).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepInfo {
    /// Time from the first sample at the lower rise limit to the first at the upper one \[s\]
    /// (`RiseTime`).
    pub rise_time_s: Option<f64>,
    /// Time of the first sample after which the response stays inside the settling band
    /// around the final value \[s\] (`SettlingTime`).
    pub settling_time_s: Option<f64>,
    /// How far the response goes beyond the final value, in percent of it (`Overshoot`).
    pub overshoot_percent: f64,
    /// How far it goes the other way than the final value, in percent of it (`Undershoot`).
    pub undershoot_percent: f64,
    /// Largest |y| (`Peak`).
    pub peak: f64,
    /// Time of the first sample at the peak \[s\] (`PeakTime`).
    pub peak_time_s: f64,
    /// The final value the characteristics refer to (`SteadyStateValue`).
    pub final_value: f64,
}

/// Why a step response has no characteristics.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum StepError {
    /// Times and values differ in length, or there are none.
    #[error(
        "a step response needs as many times as values, at least one (got {times} and {values})"
    )]
    Shape {
        /// Number of times.
        times: usize,
        /// Number of values.
        values: usize,
    },
    /// The final value is zero or not finite: nothing to take fractions of.
    #[error("the final value of the step is {0}: the response does not step")]
    NoStep(f64),
}

/// The step-response characteristics of `y` sampled at times `t` (both from the step on,
/// `y` relative to its initial value). `final_value` is the value the response is measured
/// against; the last sample when `None` (what `step_info` does for response data).
pub fn step_info(
    t: &[f64],
    y: &[f64],
    final_value: Option<f64>,
    options: &StepOptions,
) -> Result<StepInfo, StepError> {
    if t.len() != y.len() || y.is_empty() {
        return Err(StepError::Shape {
            times: t.len(),
            values: y.len(),
        });
    }
    let inf = final_value.unwrap_or(y[y.len() - 1]);
    if inf == 0.0 || !inf.is_finite() {
        return Err(StepError::NoStep(inf));
    }
    let sign = inf.signum();
    let first_at = |level: f64| y.iter().position(|v| sign * (v - level * inf) >= 0.0);
    let (lower, upper) = options.rise_limits;
    let (tr_lower, tr_upper) = (first_at(lower), first_at(upper));
    let rise_time_s = match (tr_lower, tr_upper) {
        (Some(lo), Some(hi)) => Some(t[hi] - t[lo]),
        _ => None,
    };
    let settled = y
        .iter()
        .rposition(|v| (v / inf - 1.0).abs() >= options.settling_band)
        .map_or(0, |last_outside| last_outside + 1);
    let settling_time_s = t.get(settled).copied();
    let signed_max = y.iter().map(|v| sign * v).fold(f64::NEG_INFINITY, f64::max);
    let beyond = signed_max.abs() - inf.abs();
    let overshoot_percent = if beyond > 0.0 {
        (100.0 * beyond / inf).abs()
    } else {
        0.0
    };
    // The first sample of the most negative signed value (numpy's argmin).
    let mut us_idx = 0;
    for (idx, v) in y.iter().enumerate() {
        if sign * v < sign * y[us_idx] {
            us_idx = idx;
        }
    }
    let undershoot_percent = if sign * y[us_idx] < 0.0 {
        -100.0 * y[us_idx] / inf
    } else {
        0.0
    };
    let mut peak_idx = 0;
    for (idx, v) in y.iter().enumerate() {
        if v.abs() > y[peak_idx].abs() {
            peak_idx = idx;
        }
    }
    Ok(StepInfo {
        rise_time_s,
        settling_time_s,
        overshoot_percent,
        undershoot_percent,
        peak: y[peak_idx].abs(),
        peak_time_s: t[peak_idx],
        final_value: inf,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid(n: usize, dt: f64) -> Vec<f64> {
        (0..n).map(|k| k as f64 * dt).collect()
    }

    #[test]
    fn the_module_example_holds() {
        let t: Vec<f64> = (0..200).map(|k| k as f64 * 0.01).collect();
        let y: Vec<f64> = t.iter().map(|t| 1.0 - (-t / 0.1f64).exp()).collect();
        let info = step_info(&t, &y, None, &StepOptions::default()).unwrap();
        assert!((info.rise_time_s.unwrap() - 0.22).abs() < 0.011);
        assert_eq!(info.overshoot_percent, 0.0);
    }

    #[test]
    fn an_underdamped_second_order_step_has_the_textbook_overshoot_and_settling_time() {
        // zeta = 0.5, wn = 10 rad/s: overshoot exp(-pi zeta / sqrt(1 - zeta^2)) = 16.3 %,
        // 2 % settling time about 4 / (zeta wn) = 0.8 s.
        let (zeta, wn) = (0.5f64, 10.0f64);
        let wd = wn * (1.0 - zeta * zeta).sqrt();
        let t = grid(40_000, 1e-4);
        let y: Vec<f64> = t
            .iter()
            .map(|&t| {
                1.0 - (-zeta * wn * t).exp()
                    * ((wd * t).cos() + zeta / (1.0 - zeta * zeta).sqrt() * (wd * t).sin())
            })
            .collect();
        let info = step_info(&t, &y, Some(1.0), &StepOptions::default()).unwrap();
        let expected_os = 100.0 * (-std::f64::consts::PI * zeta / (1.0 - zeta * zeta).sqrt()).exp();
        assert!(
            (info.overshoot_percent - expected_os).abs() < 0.01,
            "{info:?}"
        );
        assert!(
            (info.peak_time_s - std::f64::consts::PI / wd).abs() < 2e-4,
            "{info:?}"
        );
        let ts = info.settling_time_s.unwrap();
        assert!((0.7..0.85).contains(&ts), "{info:?}");
        assert_eq!(info.undershoot_percent, 0.0);
    }

    #[test]
    fn a_response_that_never_reaches_the_reference_has_no_rise_or_settling_time() {
        let t = grid(100, 0.01);
        let y: Vec<f64> = t
            .iter()
            .map(|t| 0.5 * (1.0 - (-t / 0.05f64).exp()))
            .collect();
        let info = step_info(&t, &y, Some(1.0), &StepOptions::default()).unwrap();
        assert_eq!(info.rise_time_s, None);
        assert_eq!(info.settling_time_s, None);
        // Against its own final value it rises and settles.
        let own = step_info(&t, &y, None, &StepOptions::default()).unwrap();
        assert!(own.rise_time_s.is_some() && own.settling_time_s.is_some());
    }

    #[test]
    fn negative_steps_and_undershoot_follow_the_sign_of_the_final_value() {
        // A non-minimum-phase shape going down: first up by 0.2, then to -1 with 10 % overshoot.
        let t = grid(5, 1.0);
        let y = [0.0, 0.2, -0.5, -1.1, -1.0];
        let info = step_info(&t, &y, None, &StepOptions::default()).unwrap();
        assert!((info.undershoot_percent - 20.0).abs() < 1e-12, "{info:?}");
        assert!((info.overshoot_percent - 10.0).abs() < 1e-9, "{info:?}");
        assert_eq!(info.peak, 1.1);
        assert_eq!(info.peak_time_s, 3.0);
        assert_eq!(info.settling_time_s, Some(4.0));
        assert_eq!(info.rise_time_s, Some(1.0));
    }

    #[test]
    fn a_flat_response_is_an_error_not_a_division_by_zero() {
        let t = grid(3, 1.0);
        assert_eq!(
            step_info(&t, &[0.0; 3], None, &StepOptions::default()),
            Err(StepError::NoStep(0.0))
        );
        assert!(matches!(
            step_info(&t, &[1.0; 2], None, &StepOptions::default()),
            Err(StepError::Shape { .. })
        ));
    }
}
