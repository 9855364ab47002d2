//! The controller process: receives Samples, runs a [`ControlLaw`], publishes Commands,
//! over the controller SDK (`hil_sdk::Controller`), the same path a user's controller takes.
//!
//! This is the only module of the crate that touches shared memory; it converts between the
//! runtime's wire types and the law's [`ControlInput`]/[`ControlOutput`].

use std::sync::atomic::{AtomicBool, Ordering};

use runtime::clock::period_ns;
use runtime::ipc::{HilService, IpcError};
use runtime::scenario::Scenario;
use runtime::wire;

use crate::law::{ControlInput, ControlLaw, ControlOutput, MAX_ENCODERS};
use crate::reference::{Reference, ReferencePoint};

/// Why a controller process cannot run.
#[derive(Debug, thiserror::Error)]
pub enum ControllerError {
    /// `--index` names no controller of the scenario.
    #[error("--index {index}: the scenario has {n} controller(s)")]
    NoSuchController {
        /// Requested index.
        index: usize,
        /// Controllers in the scenario.
        n: usize,
    },
    /// The law's parameters are invalid.
    #[error("controller[{index}] (law {law})")]
    Law {
        /// Index in the scenario.
        index: usize,
        /// Law name.
        law: String,
        /// What is wrong.
        source: crate::LawConfigError,
    },
    /// The reference is invalid.
    #[error(transparent)]
    Reference(#[from] crate::reference::ReferenceError),
    /// Shared memory failed.
    #[error(transparent)]
    Ipc(#[from] IpcError),
    /// The SDK failed (connection, configuration).
    #[error(transparent)]
    Sdk(#[from] hil_sdk::SdkError),
}

/// What a controller process did, printed when it exits.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ControllerSummary {
    /// Samples answered.
    pub n_answered: u64,
    /// Samples skipped because a newer one was already waiting (realtime, controller late).
    pub n_skipped: u64,
}

/// Builds the law and the reference of controller `index` of `scenario` (also used by the
/// launcher to validate a scenario before starting processes).
pub fn build_for_scenario(
    scenario: &Scenario,
    index: usize,
) -> Result<(Box<dyn ControlLaw>, Reference), ControllerError> {
    let config = scenario
        .controllers
        .get(index)
        .ok_or(ControllerError::NoSuchController {
            index,
            n: scenario.controllers.len(),
        })?;
    // The nominal model: `[nominal]` when the scenario has one, else the plant's own file.
    let (params_file, param_scale) = match &scenario.nominal {
        Some(nominal) => (nominal.params_file.clone(), nominal.scale.clone()),
        None => (scenario.plant.params_file.clone(), toml::Table::new()),
    };
    let context = crate::LawContext {
        period_s: period_ns(scenario.run.rate_hz) as f64 * 1e-9,
        encoder_resolution_m: scenario.plant.encoder_resolution_m,
        model: scenario.plant.model.clone(),
        load_position_m: scenario.plant.load_position_m,
        params_file,
        param_scale,
        drives: config.drives.clone(),
    };
    let law = crate::build_law(&config.law, &config.params, &context).map_err(|source| {
        ControllerError::Law {
            index,
            law: config.law.clone(),
            source,
        }
    })?;
    let reference = crate::reference::ReferenceConfig::from_table(&scenario.reference)?.build()?;
    Ok((law, reference))
}

/// Runs controller `index` of `scenario` against plant instance `instance` until the
/// end-of-run sample, `stop`, or an error.
pub fn run<S: HilService>(
    scenario: &Scenario,
    instance: &str,
    index: usize,
    stop: &AtomicBool,
) -> Result<ControllerSummary, ControllerError> {
    let (law, reference) = build_for_scenario(scenario, index)?;
    let config = hil_sdk::Config::for_scenario(scenario, index, instance).ok_or(
        ControllerError::NoSuchController {
            index,
            n: scenario.controllers.len(),
        },
    )?;
    let controller = hil_sdk::Controller::<S>::connect_with(config)?;
    run_law(controller, law, &reference, stop)
}

/// Runs a [`ControlLaw`] on an SDK controller until the end of the run or `stop`: for each
/// sample the law sees the encoder counts, the measured currents and the reference at the
/// sample's time, and its voltages (and the reference, for the report) are sent back. The
/// built-in controllers run this way, and so can a user's own law written against
/// [`ControlLaw`].
pub fn run_law<S: HilService>(
    mut controller: hil_sdk::Controller<S>,
    mut law: Box<dyn ControlLaw>,
    reference: &Reference,
    stop: &AtomicBool,
) -> Result<ControllerSummary, ControllerError> {
    let period_s = controller.config().period_ns() as f64 * 1e-9;
    let resolution_m = controller.config().encoder_resolution_m;
    let mut point = ReferencePoint::default();
    let mut output = ControlOutput::default();
    let mut counts = [0i64; MAX_ENCODERS];
    let summary = |c: &hil_sdk::Controller<S>| ControllerSummary {
        n_answered: c.summary().n_answered,
        n_skipped: c.summary().n_skipped,
    };
    loop {
        if stop.load(Ordering::Relaxed) {
            return Ok(summary(&controller));
        }
        // Wake at least every 100 ms to notice a stop request.
        let sample = match controller.next_sample_timeout(std::time::Duration::from_millis(100)) {
            Ok(Some(hil_sdk::Next::Sample(sample))) => sample,
            Ok(Some(hil_sdk::Next::EndOfRun { .. })) => return Ok(summary(&controller)),
            Ok(None) => {
                controller.check_plant_alive()?;
                continue;
            }
            Err(e) => return Err(e.into()),
        };
        let time_s = sample.sim_time_ns as f64 * 1e-9;
        reference.evaluate(time_s, &mut point);
        let n_enc = (sample.n_encoders as usize).min(MAX_ENCODERS);
        counts[..n_enc].copy_from_slice(&sample.encoder_counts[..n_enc]);
        let n_drives = (sample.n_drives as usize).min(wire::MAX_DRIVES);
        let input = ControlInput {
            time_s,
            period_s,
            encoder_counts: &counts[..n_enc],
            encoder_resolution_m: resolution_m,
            current_d_a: &sample.current_d_a[..n_drives],
            current_q_a: &sample.current_q_a[..n_drives],
            reference: &point,
        };
        law.step(&input, &mut output);
        let n_tracked = n_enc.min(reference.tracked_channels());
        controller.send_with(|command| {
            *command.ud_v = output.ud_v;
            *command.uq_v = output.uq_v;
            command.reference_m[..n_tracked].copy_from_slice(&point.position_m[..n_tracked]);
        })?;
    }
}
