//! Fixed-step classical Runge-Kutta (RK4) integration on nalgebra fixed-size vectors.
//!
//! The derivative is any closure `f(t, x) -> dx/dt`; the state lives on the stack
//! (`SVector<f64, N>`), so a step never allocates. Every plant's [`crate::Plant::advance`]
//! ([`crate::simulated::Simulated`]) calls [`rk4_substeps_with_inputs`], with the inputs held
//! constant over each substep (zero-order hold; they change between substeps only for a
//! model with a transport delay).
//!
//! ```
//! use models::rk4::rk4_substeps;
//! use nalgebra::SVector;
//! // dx/dt = -x from x(0) = 1: after 1 s, x = exp(-1).
//! let x = rk4_substeps(&SVector::<f64, 1>::new(1.0), 0.0, 1.0, 10, |_t, x| -x);
//! assert!((x[0] - (-1.0_f64).exp()).abs() < 1e-6);
//! ```

use nalgebra::SVector;

/// One classical RK4 step of length `dt_s` from `(t_s, x)`; returns the state at `t_s + dt_s`.
#[inline]
pub fn rk4_step<const N: usize, F>(
    x: &SVector<f64, N>,
    t_s: f64,
    dt_s: f64,
    f: &mut F,
) -> SVector<f64, N>
where
    F: FnMut(f64, &SVector<f64, N>) -> SVector<f64, N>,
{
    let half_dt_s = 0.5 * dt_s;
    let k1 = f(t_s, x);
    let k2 = f(t_s + half_dt_s, &(x + k1 * half_dt_s));
    let k3 = f(t_s + half_dt_s, &(x + k2 * half_dt_s));
    let k4 = f(t_s + dt_s, &(x + k3 * dt_s));
    x + (k1 + (k2 + k3) * 2.0 + k4) * (dt_s / 6.0)
}

/// Integrates over `interval_s` seconds from `(t_s, x)` with `n_substeps` equal RK4 steps
/// and returns the final state. `n_substeps == 0` is treated as one step.
#[inline]
pub fn rk4_substeps<const N: usize, F>(
    x: &SVector<f64, N>,
    t_s: f64,
    interval_s: f64,
    n_substeps: u32,
    mut f: F,
) -> SVector<f64, N>
where
    F: FnMut(f64, &SVector<f64, N>) -> SVector<f64, N>,
{
    rk4_substeps_with_inputs(x, t_s, interval_s, n_substeps, |_| (), |t, x, _| f(t, x))
}

/// [`rk4_substeps`] with inputs that may change from one substep to the next (a transport
/// delay): `inputs(step_start_s)` gives the inputs held over the substep starting at
/// `step_start_s`, and `f(t, x, inputs)` the derivative.
#[inline]
pub fn rk4_substeps_with_inputs<const N: usize, U, I, F>(
    x: &SVector<f64, N>,
    t_s: f64,
    interval_s: f64,
    n_substeps: u32,
    mut inputs: I,
    mut f: F,
) -> SVector<f64, N>
where
    I: FnMut(f64) -> U,
    F: FnMut(f64, &SVector<f64, N>, &U) -> SVector<f64, N>,
{
    let n_substeps = n_substeps.max(1);
    let step_s = interval_s / f64::from(n_substeps);
    let mut state = *x;
    for step_idx in 0..n_substeps {
        // Stage times from the step index, not by accumulation, so long runs do not drift.
        let step_start_s = t_s + step_s * f64::from(step_idx);
        let held = inputs(step_start_s);
        state = rk4_step(&state, step_start_s, step_s, &mut |t, x| f(t, x, &held));
    }
    state
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector2;

    /// Harmonic oscillator x'' = -w^2 x, integrated over one period.
    fn oscillator_error_after_one_period(n_steps: u32) -> f64 {
        let omega_rad_s = 2.0 * std::f64::consts::PI;
        let x0 = Vector2::new(1.0, 0.0);
        let x = rk4_substeps(&x0, 0.0, 1.0, n_steps, |_t, x| {
            Vector2::new(x[1], -omega_rad_s * omega_rad_s * x[0])
        });
        (x - x0).norm()
    }

    #[test]
    fn rk4_error_falls_with_fourth_power_of_step() {
        let coarse = oscillator_error_after_one_period(50);
        let fine = oscillator_error_after_one_period(100);
        let order = (coarse / fine).log2();
        assert!((3.7..4.3).contains(&order), "observed order {order}");
        assert!(fine < 1e-5, "error {fine}");
    }

    #[test]
    fn rk4_is_exact_for_cubic_time_polynomials() {
        // dx/dt = 3 t^2 + 2 t + 1 -> x(t) = t^3 + t^2 + t; RK4 is exact up to degree 3 in t.
        let x = rk4_substeps(&SVector::<f64, 1>::zeros(), 0.0, 2.0, 1, |t, _x| {
            SVector::<f64, 1>::new(3.0 * t * t + 2.0 * t + 1.0)
        });
        assert!((x[0] - 14.0).abs() < 1e-12, "got {}", x[0]);
    }

    #[test]
    fn rk4_substeps_pass_stage_times_from_the_interval_start() {
        // dx/dt = t from t0 = 5 over 1 s: x = (6^2 - 5^2) / 2 = 5.5.
        let x = rk4_substeps(&SVector::<f64, 1>::zeros(), 5.0, 1.0, 7, |t, _x| {
            SVector::<f64, 1>::new(t)
        });
        assert!((x[0] - 5.5).abs() < 1e-12, "got {}", x[0]);
    }

    #[test]
    fn inputs_are_sampled_once_per_substep_at_its_start() {
        // dx/dt = u with u held per substep at u = step start time: over [0, 1] in 4
        // substeps, x = 0.25 * (0 + 0.25 + 0.5 + 0.75) = 0.375.
        let mut sample_times_s = Vec::new();
        let x = rk4_substeps_with_inputs(
            &SVector::<f64, 1>::zeros(),
            0.0,
            1.0,
            4,
            |step_start_s| {
                sample_times_s.push(step_start_s);
                step_start_s
            },
            |_t, _x, u| SVector::<f64, 1>::new(*u),
        );
        assert_eq!(sample_times_s, [0.0, 0.25, 0.5, 0.75]);
        assert!((x[0] - 0.375).abs() < 1e-15, "got {}", x[0]);
    }

    #[test]
    fn zero_substeps_behaves_as_one_step() {
        let f = |_t: f64, x: &SVector<f64, 1>| -x;
        let x0 = SVector::<f64, 1>::new(1.0);
        assert_eq!(
            rk4_substeps(&x0, 0.0, 0.1, 0, f),
            rk4_substeps(&x0, 0.0, 0.1, 1, f)
        );
    }
}
