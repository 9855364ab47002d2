//! The controller process: receives Samples, runs a [`ControlLaw`], publishes Commands.
//!
//! This is the only module of the crate that touches shared memory; it converts between the
//! runtime's wire types and the law's [`ControlInput`]/[`ControlOutput`].

use std::sync::atomic::{AtomicBool, Ordering};

use runtime::clock::{monotonic_ns, period_ns};
use runtime::iceoryx2::prelude::Service;
use runtime::ipc::{HilServices, IpcError};
use runtime::scenario::{Mode, Scenario};
use runtime::wait::receive_next;
use runtime::wire::{self, Command, Sample};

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
    /// The plant stopped sending samples.
    #[error("no sample from the plant-server of instance {instance:?} for {timeout_s} s")]
    PlantSilent {
        /// Instance.
        instance: String,
        /// How long it waited \[s\].
        timeout_s: f64,
    },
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
pub fn run<S: Service>(
    scenario: &Scenario,
    instance: &str,
    index: usize,
    stop: &AtomicBool,
) -> Result<ControllerSummary, ControllerError> {
    let (mut law, reference) = build_for_scenario(scenario, index)?;
    let config = &scenario.controllers[index];
    let strategy = scenario.controller_wait(index, runtime::clock::online_cpus());
    let node_name = format!("controller-{}", config.id);
    let node = runtime::ipc::create_node::<S>(instance, &node_name)?;
    let services = HilServices::<S>::open(&node, instance)?;
    let sample_rx = services.sample_subscriber()?;
    let mut command_tx = services.command_publisher()?;

    let period = period_ns(scenario.run.rate_hz);
    let period_s = period as f64 * 1e-9;
    let drive_mask = config.drive_mask();
    let silence_ns = (scenario.run.startup_timeout_s * 1e9) as u64;
    let mut summary = ControllerSummary::default();
    let mut expected_ns = None;
    let mut point = ReferencePoint::default();
    let mut output = ControlOutput::default();
    let mut counts = [0i64; MAX_ENCODERS];
    let mut last_sample_ns = monotonic_ns();

    loop {
        if stop.load(Ordering::Relaxed) {
            return Ok(summary);
        }
        // Wake at least every 100 ms to notice a stop request or a silent plant.
        let deadline = monotonic_ns() + 100_000_000;
        let Some(mut sample) = receive_next(&sample_rx, strategy, expected_ns, deadline)? else {
            if monotonic_ns() - last_sample_ns > silence_ns {
                return Err(ControllerError::PlantSilent {
                    instance: instance.to_string(),
                    timeout_s: scenario.run.startup_timeout_s,
                });
            }
            continue;
        };
        // Answer the newest sample; older ones are stale (counted).
        while let Some(newer) = sample_rx.try_receive()? {
            summary.n_skipped += 1;
            sample = newer;
        }
        let rx_ns = monotonic_ns();
        last_sample_ns = rx_ns;
        if sample.status & wire::SAMPLE_END_OF_RUN != 0 {
            return Ok(summary);
        }
        let time_s = sample.sim_time_ns as f64 * 1e-9;
        reference.evaluate(time_s, &mut point);
        let n_enc = (sample.n_encoders as usize).min(MAX_ENCODERS);
        counts[..n_enc].copy_from_slice(&sample.encoder_counts[..n_enc]);
        let n_drives = (sample.n_drives as usize).min(wire::MAX_DRIVES);
        let input = ControlInput {
            time_s,
            period_s,
            encoder_counts: &counts[..n_enc],
            encoder_resolution_m: scenario.plant.encoder_resolution_m,
            current_d_a: &sample.current_d_a[..n_drives],
            current_q_a: &sample.current_q_a[..n_drives],
            reference: &point,
        };
        law.step(&input, &mut output);
        let n_tracked = n_enc.min(reference.tracked_channels());
        let mut command = command_for(&sample, &output, &point, config.id, drive_mask, n_tracked);
        command.rx_ns = rx_ns;
        command.tx_ns = monotonic_ns();
        command_tx.send(&command, services.command_subscriber_count())?;
        summary.n_answered += 1;
        // Lockstep: the next sample follows this command at once, not a period later.
        if scenario.run.mode == Mode::Realtime {
            expected_ns = Some(sample.publish_ns + period);
        }
    }
}

fn command_for(
    sample: &Sample,
    output: &ControlOutput,
    point: &ReferencePoint,
    controller_id: u32,
    drive_mask: u32,
    n_encoders: usize,
) -> Command {
    let mut reference_m = [f64::NAN; wire::MAX_ENCODERS];
    reference_m[..n_encoders].copy_from_slice(&point.position_m[..n_encoders]);
    Command {
        sample_seq: sample.seq,
        rx_ns: 0,
        tx_ns: 0,
        ud_v: output.ud_v,
        uq_v: output.uq_v,
        reference_m,
        controller_id,
        drive_mask,
    }
}
