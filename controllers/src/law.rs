//! The [`ControlLaw`] trait: what every controller sees and returns each cycle.
//!
//! Architecture invariant: laws are pure code. Nothing in `law` or `laws` imports iceoryx2,
//! socketcan or the runtime's wire types; the `process` module converts at the boundary.
//!
//! This module is the bottom of the crate: it imports no other module of it. The
//! [`ReferencePoint`] a law reads is defined here, with the law's input, so that
//! `reference` (which produces it) depends on `law` and not the other way round.

/// Most drives a law may command (matches `models::MAX_DRIVES`).
pub const MAX_DRIVES: usize = models::MAX_DRIVES;
/// Most encoder channels a law may read (matches `models::MAX_ENCODERS`).
pub const MAX_ENCODERS: usize = models::MAX_ENCODERS;

/// The reference at one instant, per encoder channel (produced by
/// [`crate::reference::Reference::evaluate`]).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ReferencePoint {
    /// Desired position \[m\] (or \[rad\] for rotational channels).
    pub position_m: [f64; MAX_ENCODERS],
    /// Desired velocity \[m/s\].
    pub velocity_m_s: [f64; MAX_ENCODERS],
    /// Desired acceleration \[m/s^2\].
    pub acceleration_m_s2: [f64; MAX_ENCODERS],
}

/// What a real controller has at the start of a cycle.
#[derive(Debug, Clone, Copy)]
pub struct ControlInput<'a> {
    /// Time of the sample \[s\] (the plant's sample time; the controller's clock in a real drive).
    pub time_s: f64,
    /// Controller period \[s\].
    pub period_s: f64,
    /// Encoder readings as integer counts, one per encoder channel.
    pub encoder_counts: &'a [i64],
    /// Length of one encoder count \[m\].
    pub encoder_resolution_m: f64,
    /// Measured d-axis currents per drive \[A\].
    pub current_d_a: &'a [f64],
    /// Measured q-axis currents per drive \[A\] (the coil current for DC-model motors).
    pub current_q_a: &'a [f64],
    /// Reference for each encoder channel at `time_s`.
    pub reference: &'a ReferencePoint,
}

impl ControlInput<'_> {
    /// Encoder channel `idx` converted to metres.
    pub fn position_m(&self, idx: usize) -> f64 {
        self.encoder_counts[idx] as f64 * self.encoder_resolution_m
    }
}

/// What a law returns: voltages per drive, dq frame.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ControlOutput {
    /// d-axis voltage per drive \[V\].
    pub ud_v: [f64; MAX_DRIVES],
    /// q-axis voltage per drive \[V\] (terminal voltage for DC-model motors).
    pub uq_v: [f64; MAX_DRIVES],
}

/// Clamps a voltage to `[-limit, limit]`; NaN becomes 0 so a bad estimate never reaches a
/// drive.
pub(crate) fn clamp_voltage(u_v: f64, limit_v: f64) -> f64 {
    if u_v.is_nan() {
        0.0
    } else {
        u_v.clamp(-limit_v, limit_v)
    }
}

/// A discrete-time control law.
///
/// `step` is called once per cycle; it must not allocate, block or do I/O, and must return
/// in bounded time. Laws estimate velocities and accelerations from the encoder counts
/// themselves: they never see the plant's state.
pub trait ControlLaw: Send {
    /// Name as used on the command line (`gslqr`, ...).
    fn name(&self) -> &'static str;
    /// Computes the voltages for this cycle.
    fn step(&mut self, input: &ControlInput<'_>, output: &mut ControlOutput);
    /// Forgets all internal state (estimators, integrators), as after a drive re-enable.
    fn reset(&mut self);
}
