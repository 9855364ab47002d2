//! One [`Plant`] implementation for every model: [`Simulated`] keeps the state and the
//! simulated time and integrates a model's [`ContinuousModel::derivative`] with RK4
//! substeps; a model supplies only its physics and its channels ([`PlantModel`]).
//!
//! Each model file defines its plant as an alias, e.g.
//! `pub type Gantry6 = Simulated<Gantry6Physics, 6>`, with its constructor and accessors as
//! inherent methods of that instantiation.
//!
//! ```
//! use models::gantry6::{Gantry6, Gantry6Options, Gantry6Params};
//! use models::{DriveVoltages, Plant};
//! let mut plant = Gantry6::new(Gantry6Params::table1(), Gantry6Options::default()).unwrap();
//! let mut voltages = DriveVoltages::default();
//! voltages.uq_v[..2].copy_from_slice(&[10.0, 10.0]);
//! plant.advance(&voltages, 1e-3);
//! assert!(plant.state_vector()[2] > 0.0); // Y1 speeds up
//! ```

use nalgebra::SVector;

use crate::rk4::rk4_substeps_with_inputs;
use crate::{
    ContinuousModel, DriveVoltages, ModelError, Plant, PlantInfo, MAX_DRIVES, MAX_ENCODERS,
};

/// What a model adds to its [`ContinuousModel`] physics to become a [`Plant`] through
/// [`Simulated`]: its channels, and, for a model with input delays, how the commands reach it.
pub trait PlantModel<const N: usize>: ContinuousModel<N> + Send {
    /// Channel counts and names; `n_states` is `N`.
    const INFO: PlantInfo;

    /// True positions at the encoder locations for `state` \[m\]; the first
    /// `INFO.n_encoders` entries are the encoders, the rest is ignored.
    fn encoder_positions_m(&self, state: &SVector<f64, N>) -> [f64; MAX_ENCODERS];

    /// True motor currents per drive for `state`, `(d, q)` \[A\]; the first `INFO.n_drives`
    /// entries of each are the drives, the rest is ignored.
    fn motor_currents_a(&self, state: &SVector<f64, N>) -> ([f64; MAX_DRIVES], [f64; MAX_DRIVES]);

    /// Called once per [`Plant::advance`], before integrating, with the commanded voltages
    /// (non-finite values already replaced by 0 V) and the interval's start time. The
    /// default does nothing; a model with a delay line records the command here.
    fn record_command(&mut self, _commanded: &DriveVoltages, _start_s: f64) {}

    /// The inputs that reach the model at time `time_s` (inside an interval where they do not
    /// change), passed to [`ContinuousModel::derivative`]. The default is the commanded
    /// voltages themselves (no delay).
    fn inputs_at(&self, commanded: &DriveVoltages, _time_s: f64) -> DriveVoltages {
        *commanded
    }

    /// The first time strictly inside `(after_s, before_s)` at which the inputs that reach
    /// the model change (a delayed command arriving at a motor), or `None`. [`Simulated`]
    /// splits its integration there, so a delay is applied exactly, not rounded to the
    /// substep grid. The default (no delay line) never splits.
    fn next_input_change_s(&self, _after_s: f64, _before_s: f64) -> Option<f64> {
        None
    }
}

/// A [`PlantModel`] run as a [`Plant`]: the model's derivative integrated with a fixed
/// number of RK4 substeps per [`Plant::advance`], the inputs held over each substep.
///
/// For a model whose inputs change inside an interval (a transport delay), the interval is
/// split at every change ([`PlantModel::next_input_change_s`]) and each piece integrated
/// with its share of the substeps (at least one), the inputs constant over it: the delayed
/// command takes effect at exactly its time.
#[derive(Debug, Clone)]
pub struct Simulated<M, const N: usize> {
    model: M,
    info: PlantInfo,
    substeps: u32,
    state: SVector<f64, N>,
    time_s: f64,
}

impl<M: PlantModel<N>, const N: usize> Simulated<M, N> {
    /// The plant at time 0 in `initial_state`; `substeps` has passed [`check_substeps`].
    pub(crate) fn from_model(model: M, substeps: u32, initial_state: SVector<f64, N>) -> Self {
        Self {
            model,
            info: M::INFO,
            substeps,
            state: initial_state,
            time_s: 0.0,
        }
    }

    /// The model's physics (parameters and precomputed terms).
    pub fn model(&self) -> &M {
        &self.model
    }

    /// The state as a fixed-size vector (order in the model's module documentation).
    pub fn state_vector(&self) -> &SVector<f64, N> {
        &self.state
    }
}

/// Fails unless `substeps` is at least 1; every model's constructor checks it.
pub(crate) fn check_substeps(substeps: u32) -> Result<(), ModelError> {
    if substeps == 0 {
        return Err(ModelError::InvalidOption {
            option: "substeps".to_string(),
            reason: "must be >= 1 (got 0)".to_string(),
        });
    }
    Ok(())
}

/// A voltage that is NaN or infinite is applied as 0 V: an amplifier cannot output it,
/// and one bad frame must not poison the simulated state for the rest of the run.
fn sanitized(voltages: &DriveVoltages) -> DriveVoltages {
    let finite_or_zero = |value_v: f64| if value_v.is_finite() { value_v } else { 0.0 };
    DriveVoltages {
        ud_v: voltages.ud_v.map(finite_or_zero),
        uq_v: voltages.uq_v.map(finite_or_zero),
    }
}

/// `values` followed by zeros, for [`PlantModel`]'s fixed-size channel arrays.
pub(crate) fn padded<const K: usize>(values: &[f64]) -> [f64; K] {
    let mut channels = [0.0; K];
    for (slot, value) in channels.iter_mut().zip(values) {
        *slot = *value;
    }
    channels
}

/// Writes the first `n` of `values` into `out` (fewer if `out` is shorter).
fn copy_channels<const K: usize>(out: &mut [f64], values: [f64; K], n: usize) {
    for (slot, value) in out.iter_mut().zip(values).take(n) {
        *slot = value;
    }
}

impl<M: PlantModel<N>, const N: usize> Plant for Simulated<M, N> {
    fn info(&self) -> &PlantInfo {
        &self.info
    }

    fn state(&self) -> &[f64] {
        self.state.as_slice()
    }

    /// Ignores a slice of the wrong length (the state is left unchanged).
    fn set_state(&mut self, state: &[f64]) {
        if state.len() == N {
            self.state.copy_from_slice(state);
        }
    }

    /// Does nothing when `dt_s` is not finite and positive; non-finite voltages act as 0 V.
    fn advance(&mut self, voltages: &DriveVoltages, dt_s: f64) {
        if !(dt_s.is_finite() && dt_s > 0.0) {
            return;
        }
        let commanded = sanitized(voltages);
        let start_s = self.time_s;
        let end_s = start_s + dt_s;
        self.model.record_command(&commanded, start_s);
        let model = &self.model;
        let mut piece_start_s = start_s;
        loop {
            let piece_end_s = model
                .next_input_change_s(piece_start_s, end_s)
                .unwrap_or(end_s);
            let unsplit = piece_end_s == end_s && piece_start_s == start_s;
            // A piece gets the substeps its length is worth, at least one; without a split
            // the interval is integrated exactly as given (`dt_s`, `substeps`).
            let (piece_s, n_substeps) = if unsplit {
                (dt_s, self.substeps)
            } else {
                let piece_s = piece_end_s - piece_start_s;
                let share = (f64::from(self.substeps) * piece_s / dt_s).ceil() as u32;
                (piece_s, share.max(1))
            };
            // The inputs are constant over the piece; read them at its middle, away from
            // the switching times at its ends.
            let held = model.inputs_at(&commanded, piece_start_s + 0.5 * piece_s);
            self.state = rk4_substeps_with_inputs(
                &self.state,
                piece_start_s,
                piece_s,
                n_substeps,
                |_| held,
                |t_s, x, inputs| model.derivative(t_s, x, inputs),
            );
            if piece_end_s >= end_s {
                break;
            }
            piece_start_s = piece_end_s;
        }
        self.time_s += dt_s;
    }

    fn encoder_positions_m(&self, out: &mut [f64]) {
        let positions_m = self.model.encoder_positions_m(&self.state);
        copy_channels(out, positions_m, self.info.n_encoders);
    }

    fn motor_currents_a(&self, out_d: &mut [f64], out_q: &mut [f64]) {
        let (currents_d_a, currents_q_a) = self.model.motor_currents_a(&self.state);
        copy_channels(out_d, currents_d_a, self.info.n_drives);
        copy_channels(out_q, currents_q_a, self.info.n_drives);
    }

    fn time_s(&self) -> f64 {
        self.time_s
    }
}

/// The plant's continuous-time view is its model's.
impl<M: PlantModel<N>, const N: usize> ContinuousModel<N> for Simulated<M, N> {
    fn derivative(
        &self,
        t_s: f64,
        state: &SVector<f64, N>,
        voltages: &DriveVoltages,
    ) -> SVector<f64, N> {
        self.model.derivative(t_s, state, voltages)
    }

    fn jacobian(
        &self,
        t_s: f64,
        state: &SVector<f64, N>,
        voltages: &DriveVoltages,
    ) -> Option<nalgebra::SMatrix<f64, N, N>> {
        self.model.jacobian(t_s, state, voltages)
    }

    fn stored_energy_j(&self, t_s: f64, state: &SVector<f64, N>) -> f64 {
        self.model.stored_energy_j(t_s, state)
    }

    fn power_flow(
        &self,
        t_s: f64,
        state: &SVector<f64, N>,
        voltages: &DriveVoltages,
    ) -> crate::PowerFlow {
        self.model.power_flow(t_s, state, voltages)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{build, BuildOptions, MODEL_NAMES};

    fn every_model() -> impl Iterator<Item = Box<dyn Plant>> {
        MODEL_NAMES
            .iter()
            .map(|name| build(name, &BuildOptions::default()).unwrap())
    }

    /// A small command on drive 0, so every model moves.
    fn drive0(value: f64) -> DriveVoltages {
        let mut voltages = DriveVoltages::default();
        voltages.uq_v[0] = value;
        voltages
    }

    #[test]
    fn non_finite_voltages_act_as_zero_volts_in_every_model() {
        for (mut with_bad, mut with_zero) in every_model().zip(every_model()) {
            let mut bad = drive0(0.5);
            for drive_idx in 1..MAX_DRIVES {
                bad.uq_v[drive_idx] = [f64::NAN, f64::INFINITY, f64::NEG_INFINITY][drive_idx % 3];
            }
            bad.ud_v = [f64::NAN; MAX_DRIVES];
            for _ in 0..100 {
                with_bad.advance(&bad, 1e-4);
                with_zero.advance(&drive0(0.5), 1e-4);
            }
            let model = with_bad.info().model;
            assert!(with_bad.state().iter().any(|x| *x != 0.0), "{model} moved");
            assert_eq!(with_bad.state(), with_zero.state(), "{model}");
        }
    }

    #[test]
    fn intervals_that_are_not_finite_and_positive_change_nothing() {
        for mut plant in every_model() {
            plant.advance(&drive0(0.5), 1e-4);
            let state = plant.state().to_vec();
            for dt_s in [f64::NAN, f64::INFINITY, 0.0, -1e-4] {
                plant.advance(&drive0(0.5), dt_s);
            }
            assert_eq!(plant.state(), state, "{}", plant.info().model);
            assert_eq!(plant.time_s(), 1e-4);
        }
    }

    #[test]
    fn a_state_of_the_wrong_length_is_ignored() {
        for mut plant in every_model() {
            let n_states = plant.info().n_states;
            let before = plant.state().to_vec();
            plant.set_state(&vec![1.0; n_states - 1]);
            plant.set_state(&vec![1.0; n_states + 1]);
            assert_eq!(plant.state(), before, "{}", plant.info().model);
            plant.set_state(&vec![1.0; n_states]);
            assert!(plant.state().iter().all(|x| *x == 1.0));
        }
    }

    #[test]
    fn outputs_fill_only_the_plants_own_channels_and_accept_short_slices() {
        const UNTOUCHED: f64 = -99.0;
        for mut plant in every_model() {
            plant.advance(&drive0(0.5), 1e-3);
            let info = plant.info().clone();
            let mut encoders = [UNTOUCHED; MAX_ENCODERS];
            let mut currents_d = [UNTOUCHED; MAX_DRIVES];
            let mut currents_q = [UNTOUCHED; MAX_DRIVES];
            plant.encoder_positions_m(&mut encoders);
            plant.motor_currents_a(&mut currents_d, &mut currents_q);
            for (channels, n) in [
                (&encoders, info.n_encoders),
                (&currents_d, info.n_drives),
                (&currents_q, info.n_drives),
            ] {
                assert!(channels[..n].iter().all(|x| *x != UNTOUCHED), "{info:?}");
                assert!(channels[n..].iter().all(|x| *x == UNTOUCHED), "{info:?}");
            }
            assert!(
                currents_q[0] != 0.0,
                "{}: drive 0 carries current",
                info.model
            );
            let mut one = [UNTOUCHED];
            plant.encoder_positions_m(&mut one);
            assert_eq!(one[0], encoders[0]);
            plant.motor_currents_a(&mut [], &mut one);
            assert_eq!(one[0], currents_q[0]);
        }
    }
}
