//! Velocity and acceleration estimates from quantised encoder positions.
//!
//! Laws never see the plant's velocity; they estimate it from the encoder counts, as a real
//! drive does. [`KinematicObserver`] is a third-order tracking observer (an alpha-beta-gamma
//! filter) with a constant-acceleration model: predict `p, v, a` over one period, then
//! correct with the position residual. Its gains are the critically damped ("fading
//! memory", Morrison 1969) choice that puts all three error poles at `z = exp(-w T)`, with
//! `w = 2 pi bandwidth_hz`:
//!
//! `alpha = 1 - th^3`, `beta = 1.5 (1 - th)^2 (1 + th)`, `gamma = 0.5 (1 - th)^3`.
//!
//! Being type 3, the observer tracks a constant acceleration without lag in steady state,
//! unlike a low-pass filtered backward difference, which lags a ramp by its time constant.
//! Bandwidth trades quantisation noise against lag: raise it until the velocity noise (about
//! `resolution * w`) is acceptable in the voltages.
//!
//! ```
//! use controllers::estimator::KinematicObserver;
//! let mut obs = KinematicObserver::new(200.0);
//! for k in 0..4000 {
//!     let t = k as f64 * 1e-4;
//!     obs.update(0.5 * t, 1e-4); // 0.5 m/s ramp
//! }
//! assert!((obs.velocity_m_s() - 0.5).abs() < 1e-6);
//! ```

/// Third-order tracking observer of position, velocity and acceleration for one channel.
///
/// `update` does no allocation and bounded work.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KinematicObserver {
    bandwidth_hz: f64,
    position_m: f64,
    velocity_m_s: f64,
    acceleration_m_s2: f64,
    initialised: bool,
}

impl KinematicObserver {
    /// An observer with its error poles at `2 pi bandwidth_hz` rad/s. A non-finite or
    /// non-positive bandwidth is replaced by 1 Hz; callers validate configuration first.
    pub fn new(bandwidth_hz: f64) -> Self {
        let bandwidth_hz = if bandwidth_hz.is_finite() && bandwidth_hz > 0.0 {
            bandwidth_hz
        } else {
            1.0
        };
        Self {
            bandwidth_hz,
            position_m: 0.0,
            velocity_m_s: 0.0,
            acceleration_m_s2: 0.0,
            initialised: false,
        }
    }

    /// Observer bandwidth \[Hz\].
    pub fn bandwidth_hz(&self) -> f64 {
        self.bandwidth_hz
    }

    /// The gains `(alpha, beta, gamma)` for period `period_s`.
    pub fn gains(&self, period_s: f64) -> (f64, f64, f64) {
        let theta = (-2.0 * std::f64::consts::PI * self.bandwidth_hz * period_s).exp();
        let one_minus = 1.0 - theta;
        (
            1.0 - theta * theta * theta,
            1.5 * one_minus * one_minus * (1.0 + theta),
            0.5 * one_minus * one_minus * one_minus,
        )
    }

    /// Feeds one position sample taken `period_s` after the previous one.
    ///
    /// The first sample after construction or [`reset`](Self::reset) initialises the
    /// position with zero velocity and acceleration. A non-finite sample or a non-positive
    /// period leaves the estimate unchanged.
    pub fn update(&mut self, position_m: f64, period_s: f64) {
        if !position_m.is_finite() {
            return;
        }
        if !self.initialised {
            self.position_m = position_m;
            self.velocity_m_s = 0.0;
            self.acceleration_m_s2 = 0.0;
            self.initialised = true;
            return;
        }
        if !(period_s.is_finite() && period_s > 0.0) {
            return;
        }
        let t = period_s;
        let (alpha, beta, gamma) = self.gains(t);
        let p_pred = self.position_m + self.velocity_m_s * t + 0.5 * self.acceleration_m_s2 * t * t;
        let v_pred = self.velocity_m_s + self.acceleration_m_s2 * t;
        let residual = position_m - p_pred;
        self.position_m = p_pred + alpha * residual;
        self.velocity_m_s = v_pred + beta / t * residual;
        self.acceleration_m_s2 += 2.0 * gamma / (t * t) * residual;
    }

    /// Filtered position \[m\].
    pub fn position_m(&self) -> f64 {
        self.position_m
    }

    /// Estimated velocity \[m/s\].
    pub fn velocity_m_s(&self) -> f64 {
        self.velocity_m_s
    }

    /// Estimated acceleration \[m/s^2\].
    pub fn acceleration_m_s2(&self) -> f64 {
        self.acceleration_m_s2
    }

    /// Forgets the state; the next sample re-initialises it.
    pub fn reset(&mut self) {
        *self = Self::new(self.bandwidth_hz);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Matrix3;

    #[test]
    fn error_poles_sit_at_the_requested_bandwidth() {
        let t = 1e-4;
        let obs = KinematicObserver::new(300.0);
        let (alpha, beta, gamma) = obs.gains(t);
        let f = Matrix3::new(1.0, t, 0.5 * t * t, 0.0, 1.0, t, 0.0, 0.0, 1.0);
        let k = nalgebra::Vector3::new(alpha, beta / t, 2.0 * gamma / (t * t));
        let h = nalgebra::RowVector3::new(1.0, 0.0, 0.0);
        let err = (Matrix3::identity() - k * h) * f;
        let theta = (-2.0 * std::f64::consts::PI * 300.0 * t).exp();
        // Characteristic polynomial of err must be (z - theta)^3: check via trace,
        // sum of principal 2x2 minors and determinant.
        let trace = err.trace();
        let det = err.determinant();
        let minors = err[(0, 0)] * err[(1, 1)] - err[(0, 1)] * err[(1, 0)]
            + err[(0, 0)] * err[(2, 2)]
            - err[(0, 2)] * err[(2, 0)]
            + err[(1, 1)] * err[(2, 2)]
            - err[(1, 2)] * err[(2, 1)];
        assert!((trace - 3.0 * theta).abs() < 1e-9, "trace {trace}");
        assert!(
            (minors - 3.0 * theta * theta).abs() < 1e-9,
            "minors {minors}"
        );
        assert!((det - theta.powi(3)).abs() < 1e-9, "det {det}");
    }

    #[test]
    fn tracks_constant_acceleration_without_lag() {
        let t = 1e-4;
        let mut obs = KinematicObserver::new(100.0);
        for k in 0..5000 {
            let time = k as f64 * t;
            obs.update(0.1 + 0.2 * time + 1.5 * time * time, t);
        }
        let time = 4999.0 * t;
        assert!((obs.velocity_m_s() - (0.2 + 3.0 * time)).abs() < 1e-6);
        assert!((obs.acceleration_m_s2() - 3.0).abs() < 1e-4);
    }

    #[test]
    fn quantised_standstill_gives_small_velocity_noise() {
        // 1 um encoder dithering between two counts at 10 kHz.
        let t = 1e-4;
        let res = 1e-6;
        let mut obs = KinematicObserver::new(200.0);
        let mut worst = 0.0f64;
        for k in 0..20_000 {
            let counts = if (k / 7) % 2 == 0 { 1000 } else { 1001 };
            obs.update(counts as f64 * res, t);
            if k > 1000 {
                worst = worst.max(obs.velocity_m_s().abs());
            }
        }
        // Bounded by a few times resolution * bandwidth (2 pi 200 * 1 um = 1.3 mm/s).
        assert!(worst < 5e-3, "velocity noise {worst}");
    }

    #[test]
    fn reset_reinitialises_at_next_sample_and_ignores_bad_samples() {
        let mut obs = KinematicObserver::new(50.0);
        obs.update(1.0, 1e-3);
        obs.update(1.1, 1e-3);
        assert!(obs.velocity_m_s() > 0.0);
        obs.reset();
        obs.update(5.0, 1e-3);
        assert_eq!(obs.position_m(), 5.0);
        assert_eq!(obs.velocity_m_s(), 0.0);
        obs.update(f64::NAN, 1e-3);
        obs.update(6.0, 0.0);
        assert_eq!(obs.position_m(), 5.0);
    }
}
