//! Reference trajectories: position, velocity and acceleration per encoder channel over time.

use crate::law::MAX_ENCODERS;

/// The reference at one instant, per encoder channel.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ReferencePoint {
    /// Desired position [m] (or [rad] for rotational channels).
    pub position_m: [f64; MAX_ENCODERS],
    /// Desired velocity [m/s].
    pub velocity_m_s: [f64; MAX_ENCODERS],
    /// Desired acceleration [m/s^2].
    pub acceleration_m_s2: [f64; MAX_ENCODERS],
}
