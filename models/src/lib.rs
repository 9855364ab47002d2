//! Plant physics of the seeds' systems: parameters, equations of motion and a fixed-step
//! integrator, behind one [`Plant`] trait. Pure code: no processes, no IPC, no clocks.
//!
//! Architecture invariant: this crate depends only on nalgebra, serde and toml. Both
//! `plant-server` (which simulates the true plant) and `controllers` (which design from a
//! nominal model) use it, so a controller's design model and the simulated plant are written once.
#![deny(missing_docs)]

pub mod effects;
pub mod gantry6;
pub mod hgantry12;
pub mod params;
pub mod rk4;
pub mod simulated;
pub mod stage3;

use nalgebra::{SMatrix, SVector};

pub use effects::PlantEffects;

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
    /// d-axis voltage per drive \[V\].
    pub ud_v: [f64; MAX_DRIVES],
    /// q-axis voltage per drive \[V\].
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
/// [`Plant::advance`]; the plant-server calls it every cycle. Every model here is one
/// implementation, [`simulated::Simulated`], over the model's [`ContinuousModel`] physics.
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
    /// True positions at the encoder locations \[m\], `n_encoders` entries written.
    fn encoder_positions_m(&self, out: &mut [f64]);
    /// True motor currents per drive (d, q) \[A\], `n_drives` entries written to each.
    fn motor_currents_a(&self, out_d: &mut [f64], out_q: &mut [f64]);
    /// Simulated time since the start \[s\].
    fn time_s(&self) -> f64;
}

/// Continuous-time view of a model `x' = f(t, x, u)`, for linearisation, controller design
/// and the conformance tests. Not used by the plant-server cycle, which calls [`Plant::advance`].
pub trait ContinuousModel<const N: usize> {
    /// State derivative at `t_s` for `state`, with the inputs `voltages` applied *now*
    /// (for a model with transport delays, `voltages` are the already-delayed inputs).
    fn derivative(
        &self,
        t_s: f64,
        state: &SVector<f64, N>,
        voltages: &DriveVoltages,
    ) -> SVector<f64, N>;

    /// Analytic Jacobian `d f / d x` at the same point, if the model provides one.
    fn jacobian(
        &self,
        _t_s: f64,
        _state: &SVector<f64, N>,
        _voltages: &DriveVoltages,
    ) -> Option<SMatrix<f64, N, N>> {
        None
    }

    /// Energy stored in the state \[J\]: kinetic, spring and magnetic. Without damping,
    /// resistance and inputs it is constant along a trajectory.
    fn stored_energy_j(&self, t_s: f64, state: &SVector<f64, N>) -> f64;

    /// Power entering through the inputs and power dissipated at `(t_s, state)` with
    /// `voltages` applied now \[W\]. Along any trajectory of a model whose parameters do not
    /// change with time, `d/dt stored_energy_j = input_w - dissipated_w` (the power-balance
    /// check of the conformance suite).
    fn power_flow(&self, t_s: f64, state: &SVector<f64, N>, voltages: &DriveVoltages) -> PowerFlow;
}

/// The two sides of a model's power balance at one instant (see
/// [`ContinuousModel::power_flow`]).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PowerFlow {
    /// Power the inputs deliver (electrical, or mechanical for force inputs) \[W\].
    pub input_w: f64,
    /// Power turned into heat: copper losses, viscous and Coulomb friction \[W\].
    pub dissipated_w: f64,
}

/// Why a model could not be built or run.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    /// The model name is not one of [`MODEL_NAMES`].
    #[error("unknown model `{name}`; valid models: {valid}")]
    UnknownModel {
        /// Name that was asked for.
        name: String,
        /// The valid names, comma-separated.
        valid: String,
    },
    /// A parameter file or parameter set failed to load or validate.
    #[error(transparent)]
    Params(#[from] params::ParamsError),
    /// A build or run option is out of range or does not apply to the model.
    #[error("option {option} {reason}")]
    InvalidOption {
        /// Option name, e.g. `l1_m` or `substeps`.
        option: String,
        /// What is wrong, in words, with the offending value.
        reason: String,
    },
}

/// Names accepted by [`build`].
pub const MODEL_NAMES: &[&str] = &["gantry6", "hgantry12", "stage3"];

/// Options of [`build`] that apply to every model.
#[derive(Debug, Clone, PartialEq)]
pub struct BuildOptions {
    /// RK4 substeps per [`Plant::advance`] call, at least 1.
    pub substeps: u32,
    /// Parameter TOML file; `None` uses the seed's values (see `models/params/<model>.toml`).
    pub params_file: Option<std::path::PathBuf>,
    /// Load position along the beam as the distance from drive 1's rail \[m\]; `None`
    /// centres it. gantry6: `l1`, the centroid's distance from Y1 (fixed); hgantry12: the
    /// head's initial position (it then moves with its own motor). Rejected for stage3.
    pub load_position_m: Option<f64>,
    /// Moving load, gantry6 only (rejected for the other models); overrides `load_position_m`.
    pub load_trajectory: Option<gantry6::LoadTrajectory>,
}

impl Default for BuildOptions {
    fn default() -> Self {
        Self {
            substeps: 4,
            params_file: None,
            load_position_m: None,
            load_trajectory: None,
        }
    }
}

/// Builds the named model, at rest, from its parameter file or the seed's defaults.
///
/// ```
/// let plant = models::build("gantry6", &models::BuildOptions::default()).unwrap();
/// assert_eq!(plant.info().n_states, 6);
/// assert!(models::build("gantry7", &models::BuildOptions::default()).is_err());
/// ```
pub fn build(model: &str, opts: &BuildOptions) -> Result<Box<dyn Plant>, ModelError> {
    match model {
        "gantry6" => {
            let params: gantry6::Gantry6Params = params_or_seed(opts.params_file.as_deref())?;
            let options = gantry6::Gantry6Options {
                l1_m: opts.load_position_m.unwrap_or(0.5 * params.beam_length_m),
                substeps: opts.substeps,
                load_trajectory: opts.load_trajectory,
            };
            Ok(Box::new(gantry6::Gantry6::new(params, options)?))
        }
        "hgantry12" => {
            reject_option(model, "load_trajectory", opts.load_trajectory.is_some())?;
            let params: hgantry12::Hgantry12Params = params_or_seed(opts.params_file.as_deref())?;
            let options = hgantry12::Hgantry12Options {
                substeps: opts.substeps,
                load_position_m: opts.load_position_m,
            };
            Ok(Box::new(hgantry12::Hgantry12::new(params, options)?))
        }
        "stage3" => {
            reject_option(model, "load_position_m", opts.load_position_m.is_some())?;
            reject_option(model, "load_trajectory", opts.load_trajectory.is_some())?;
            let params: stage3::Stage3Params = params_or_seed(opts.params_file.as_deref())?;
            let options = stage3::Stage3Options {
                substeps: opts.substeps,
            };
            Ok(Box::new(stage3::Stage3::new(params, options)?))
        }
        _ => Err(ModelError::UnknownModel {
            name: model.to_string(),
            valid: MODEL_NAMES.join(", "),
        }),
    }
}

/// The parameter file's values, or the seed's (each set's `Default`) without a file.
fn params_or_seed<P: params::ParamSet + Default>(
    file: Option<&std::path::Path>,
) -> Result<P, params::ParamsError> {
    file.map_or_else(|| Ok(P::default()), params::load_toml_file)
}

/// An option set for a model that has no use for it is an error, not silently ignored.
fn reject_option(model: &str, option: &str, is_set: bool) -> Result<(), ModelError> {
    if is_set {
        Err(ModelError::InvalidOption {
            option: option.to_string(),
            reason: format!("does not apply to model {model}"),
        })
    } else {
        Ok(())
    }
}

/// Mean wall-clock time of one RK4 step of the named model \[ns\], measured over `n_steps`
/// calls of [`Plant::advance`] with one substep each and a varying input.
///
/// For `hil bench model`; the criterion bench in `benches/step.rs` is the careful measurement.
pub fn bench_ns_per_step(model: &str, n_steps: u32) -> Result<f64, ModelError> {
    if n_steps == 0 {
        return Err(ModelError::InvalidOption {
            option: "n_steps".to_string(),
            reason: "must be >= 1 (got 0)".to_string(),
        });
    }
    let opts = BuildOptions {
        substeps: 1,
        ..BuildOptions::default()
    };
    let mut plant = build(model, &opts)?;
    let n_drives = plant.info().n_drives;
    let mut voltages = DriveVoltages::default();
    let start = std::time::Instant::now();
    for step_idx in 0..n_steps {
        // A slowly turning input keeps the state moving without leaving the working range.
        let phase_rad = f64::from(step_idx) * 1e-3;
        for drive_idx in 0..n_drives {
            voltages.uq_v[drive_idx] = (phase_rad + drive_idx as f64).sin();
        }
        plant.advance(std::hint::black_box(&voltages), 1e-5);
    }
    std::hint::black_box(plant.state());
    Ok(start.elapsed().as_nanos() as f64 / f64::from(n_steps))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unknown_model_error_lists_every_valid_name() {
        let err = build("gantry7", &BuildOptions::default()).err().unwrap();
        let text = err.to_string();
        assert!(text.contains("gantry7"), "{text}");
        for name in MODEL_NAMES {
            assert!(text.contains(name), "{text}");
        }
    }

    #[test]
    fn every_listed_model_builds_with_defaults() {
        for name in MODEL_NAMES {
            let plant = build(name, &BuildOptions::default()).unwrap();
            assert_eq!(plant.info().model, *name);
            assert_eq!(plant.state().len(), plant.info().n_states);
        }
    }

    #[test]
    fn missing_params_file_is_reported_with_its_path() {
        let opts = BuildOptions {
            params_file: Some("/nonexistent/gantry6.toml".into()),
            ..BuildOptions::default()
        };
        let err = build("gantry6", &opts).err().unwrap();
        assert!(
            err.to_string().contains("/nonexistent/gantry6.toml"),
            "{err}"
        );
    }

    #[test]
    fn options_that_do_not_apply_are_rejected() {
        let opts = BuildOptions {
            load_position_m: Some(0.2),
            ..BuildOptions::default()
        };
        assert!(build("stage3", &opts).is_err());
        assert!(build("hgantry12", &opts).is_ok());
        let opts = BuildOptions {
            load_trajectory: Some(gantry6::LoadTrajectory::Sinusoidal {
                load_from_m: 0.2,
                load_to_m: 0.6,
                period_s: 1.0,
            }),
            ..BuildOptions::default()
        };
        let err = build("hgantry12", &opts).err().unwrap();
        assert!(err.to_string().contains("load_trajectory"), "{err}");
        assert!(build("gantry6", &opts).is_ok());
    }

    #[test]
    fn shipped_params_files_load_through_build() {
        for name in MODEL_NAMES {
            let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
                .join(format!("params/{name}.toml"));
            let opts = BuildOptions {
                params_file: Some(path),
                ..BuildOptions::default()
            };
            build(name, &opts).unwrap();
        }
    }

    #[test]
    fn bench_reports_a_positive_time() {
        let ns = bench_ns_per_step("gantry6", 1000).unwrap();
        assert!(ns > 0.0 && ns.is_finite());
        assert!(bench_ns_per_step("nope", 10).is_err());
    }
}
