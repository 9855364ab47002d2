//! Plant physics of the seeds' systems: parameters, equations of motion and a fixed-step
//! integrator, behind one [`Plant`] trait. Pure code: no processes, no IPC, no clocks.
//!
//! Architecture invariant: this crate depends only on nalgebra, serde and toml. Both
//! `plant-server` (which simulates the true plant) and `controllers` (which design from a
//! nominal model) use it, so a controller's design model and the simulated plant are written once.
#![deny(missing_docs)]

pub mod gantry6;
pub mod params;
pub mod rk4;

/// Most motors (drives) a plant may have; sized for the 3-motor H-gantry and the 3-motor stage.
pub const MAX_DRIVES: usize = 4;
/// Most position sensors (encoders) a plant may have.
pub const MAX_ENCODERS: usize = 4;
/// Most states a plant may have (hgantry12 has 12).
pub const MAX_STATES: usize = 16;

/// Voltages applied to the motor terminals in one interval, per drive, in the dq frame.
///
/// For the DC-model motors of seed 000 (gantry6) only `uq_v` is used: it is the terminal
/// voltage of the coil. For stage3 (seed 003) `uq_v` is the drive's force command input.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct DriveVoltages {
    /// d-axis voltage per drive [V].
    pub ud_v: [f64; MAX_DRIVES],
    /// q-axis voltage per drive [V].
    pub uq_v: [f64; MAX_DRIVES],
}

/// Static description of a plant: how many of each channel it has and what they are called.
#[derive(Debug, Clone, PartialEq)]
pub struct PlantInfo {
    /// Model name as used in scenarios and on the command line (`gantry6`, ...).
    pub model: &'static str,
    /// Number of states of the continuous model.
    pub n_states: usize,
    /// Number of drives (motors) with voltage inputs.
    pub n_drives: usize,
    /// Number of encoders (position channels) the plant reports.
    pub n_encoders: usize,
    /// Names of the state variables with units, e.g. `y1_m`.
    pub state_names: &'static [&'static str],
    /// Names of the encoder channels, e.g. `y1_m`.
    pub encoder_names: &'static [&'static str],
    /// Pair of encoder channels whose difference is the synchronization error (dual drives).
    pub sync_pair: Option<(usize, usize)>,
}

/// A continuous-time plant model advanced by a fixed-step integrator.
///
/// Implementations keep their state in nalgebra fixed-size types and must not allocate in
/// [`Plant::advance`]; the plant-server calls it every cycle.
pub trait Plant: Send {
    /// Channel counts and names.
    fn info(&self) -> &PlantInfo;
    /// Current state vector, `info().n_states` long.
    fn state(&self) -> &[f64];
    /// Overwrites the state (tests, initial conditions). `state.len()` must be `n_states`.
    fn set_state(&mut self, state: &[f64]);
    /// Advances the model by `dt_s` seconds with the voltages held constant, using the
    /// configured number of RK4 substeps.
    fn advance(&mut self, voltages: &DriveVoltages, dt_s: f64);
    /// True positions at the encoder locations [m], `n_encoders` entries written.
    fn encoder_positions_m(&self, out: &mut [f64]);
    /// True motor currents per drive (d, q) [A], `n_drives` entries written to each.
    fn motor_currents_a(&self, out_d: &mut [f64], out_q: &mut [f64]);
    /// Simulated time since the start [s].
    fn time_s(&self) -> f64;
}
