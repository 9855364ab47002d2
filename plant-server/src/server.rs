//! The plant-server cycle: publish the Sample, wait for the Commands answering it, apply
//! them at the moment they arrived, advance the model, publish Telemetry.
//!
//! Loop delay as a real drive shows it: within a cycle of length T the plant integrates the
//! interval before a command's arrival with the previous voltages and the rest with the new
//! ones. In realtime mode the arrival is the measured wall-clock offset from the tick; in
//! lockstep mode it is the configured virtual latency, so results are bit-identical across
//! runs with the same seed.

use std::sync::atomic::{AtomicBool, Ordering};

use models::{DriveVoltages, Plant, MAX_DRIVES, MAX_ENCODERS};
use runtime::clock::{monotonic_ns, period_ns, Pacer};
use runtime::iceoryx2::prelude::Service;
use runtime::ipc::{HilServices, IpcError};
use runtime::report::RunReport;
use runtime::scenario::{MissPolicy, Mode, Scenario};
use runtime::stats::CycleStats;
use runtime::wait::{receive_next, WaitStrategy};
use runtime::wire::{self, Command, Sample, Telemetry};

use crate::io::{saturate, SensorError, Sensors};

/// Most controller processes one plant serves.
pub const MAX_CONTROLLERS: usize = 8;

/// Options of the plant-server that are not part of the scenario.
#[derive(Debug, Clone)]
pub struct ServerOptions {
    /// Plant instance (service prefix).
    pub instance: String,
    /// Recorders that must be connected before the first cycle.
    pub expect_recorders: usize,
    /// Telemetry-only subscribers (the launcher's progress display) that must be connected
    /// before the first cycle.
    pub expect_monitors: usize,
}

/// How many telemetry subscribers a publish must reach to count as delivered: all but the
/// monitors (the launcher's progress display). A monitor that falls behind loses display
/// updates, not data, so it must not show up as undelivered messages in the report; a
/// recorder that loses a message finds the gap in the sequence numbers itself and fails.
fn telemetry_expected<S: Service>(services: &HilServices<S>, options: &ServerOptions) -> usize {
    services
        .telemetry_subscriber_count()
        .saturating_sub(options.expect_monitors)
}

/// Why the plant-server could not run.
#[derive(Debug, thiserror::Error)]
pub enum ServerError {
    /// The model could not be built.
    #[error("plant model")]
    Model(#[from] models::ModelError),
    /// Shared memory failed.
    #[error(transparent)]
    Ipc(#[from] IpcError),
    /// Not every process connected in time.
    #[error("startup: after {timeout_s} s only {have} of {want} {what} connected to instance {instance:?}")]
    Startup {
        /// Instance.
        instance: String,
        /// What was awaited.
        what: &'static str,
        /// How many connected.
        have: usize,
        /// How many were expected.
        want: usize,
        /// Timeout [s].
        timeout_s: f64,
    },
    /// The scenario has more controllers than the plant serves.
    #[error("scenario has {0} controllers; the plant-server serves at most {MAX_CONTROLLERS}")]
    TooManyControllers(usize),
    /// A scenario controller owns a drive the model does not have.
    #[error("controller {id} owns drive {drive}, but model {model} has {n_drives} drives")]
    NoSuchDrive {
        /// Controller id.
        id: u32,
        /// Drive.
        drive: usize,
        /// Model.
        model: String,
        /// Drives the model has.
        n_drives: usize,
    },
    /// The load trajectory table is invalid.
    #[error("plant.load_trajectory: {0}")]
    LoadTrajectory(String),
}

#[derive(Clone, Copy)]
struct Arrival {
    offset_ns: u64,
    mask: u32,
    ud_v: [f64; MAX_DRIVES],
    uq_v: [f64; MAX_DRIVES],
}

/// Builds the plant of a scenario (also used by the launcher to validate before spawning).
pub fn build_plant(scenario: &Scenario) -> Result<Box<dyn Plant>, ServerError> {
    let load_trajectory = match &scenario.plant.load_trajectory {
        None => None,
        Some(table) => Some(
            toml::Value::Table(table.clone())
                .try_into::<models::gantry6::LoadTrajectory>()
                .map_err(|e| ServerError::LoadTrajectory(e.to_string().trim_end().to_string()))?,
        ),
    };
    let plant = models::build(
        &scenario.plant.model,
        &models::BuildOptions {
            substeps: scenario.plant.substeps,
            params_file: scenario.plant.params_file.clone(),
            load_position_m: scenario.plant.load_position_m,
            load_trajectory,
        },
    )?;
    let n_drives = plant.info().n_drives;
    if scenario.controllers.len() > MAX_CONTROLLERS {
        return Err(ServerError::TooManyControllers(scenario.controllers.len()));
    }
    for c in &scenario.controllers {
        if let Some(&drive) = c.drives.iter().find(|&&d| d >= n_drives) {
            return Err(ServerError::NoSuchDrive {
                id: c.id,
                drive,
                model: scenario.plant.model.clone(),
                n_drives,
            });
        }
    }
    Ok(plant)
}

/// Tracking-error accumulators per axis.
#[derive(Default)]
struct Tracking {
    max_abs_m: [f64; MAX_ENCODERS],
    sum_sq_m2: [f64; MAX_ENCODERS],
    n: [u64; MAX_ENCODERS],
    max_sync_m: f64,
}

/// In lockstep, how often the wait for commands checks that a command publisher is left.
const PEER_CHECK_NS: u64 = 100_000_000;

/// Runs the plant-server until the scenario's duration, a fault, or `stop`.
pub fn run<S: Service>(
    scenario: &Scenario,
    options: &ServerOptions,
    stop: &AtomicBool,
) -> Result<RunReport, ServerError> {
    let mut plant = build_plant(scenario)?;
    let info = plant.info().clone();
    let run = &scenario.run;
    let period = period_ns(run.rate_hz);
    let n_cycles = scenario.n_cycles();
    let strategy = WaitStrategy::parse(&run.plant_wait).unwrap_or(WaitStrategy::Spin);

    let node = runtime::ipc::create_node::<S>(&options.instance, "plant-server")?;
    let services = HilServices::<S>::open(&node, &options.instance)?;
    let mut sample_tx = services.sample_publisher()?;
    let mut telemetry_tx = services.telemetry_publisher()?;
    let command_rx = services.command_subscriber()?;

    let controllers: Vec<(u32, u32)> = scenario
        .controllers
        .iter()
        .map(|c| (c.id, c.drive_mask()))
        .collect();
    let needed_mask = scenario.owned_drives_mask();
    wait_for_peers(&services, scenario, options, stop)?;

    let mut sensors = Sensors::new(&scenario.plant, run.seed);
    let mut stats = CycleStats::default();
    let mut tracking = Tracking::default();
    let mut applied = DriveVoltages::default();
    let mut fault: Option<String> = None;
    let (mut deadline_misses, mut late_commands, mut rejected, mut saturated_cycles) =
        (0u64, 0u64, 0u64, 0u64);
    let mut consecutive_misses = 0u64;
    let mut prev_flags = 0u32;
    let mut n_logged_rejections = 0u32;
    let virtual_latency_ns = (run.virtual_latency_us * 1000.0).round() as u64;
    let lockstep_timeout_ns = (run.startup_timeout_s * 1e9) as u64;

    let wall_start = monotonic_ns();
    let mut pacer = Pacer::new(wall_start + 2_000_000, period, run.spin_tail_us * 1000);
    let mut cycles_done = 0u64;

    for seq in 0..n_cycles {
        let (due_ns, lateness_ns) = match run.mode {
            Mode::Realtime => {
                let (tick, lateness) = pacer.wait_next();
                (pacer.due_ns(tick), lateness)
            }
            Mode::Lockstep => (monotonic_ns(), 0),
        };
        if run.mode == Mode::Realtime {
            stats.tick_lateness.record(lateness_ns);
        }

        let measurement = match sensors.measure(plant.as_ref()) {
            Ok(m) => m,
            Err(e @ SensorError::PositionOutOfRange { .. }) => {
                fault = Some(e.to_string());
                break;
            }
        };
        let mut telemetry = Telemetry {
            seq,
            sim_time_ns: seq * period,
            tick_lateness_ns: lateness_ns,
            n_states: info.n_states as u16,
            n_encoders: info.n_encoders as u16,
            n_drives: info.n_drives as u16,
            reference_m: [f64::NAN; MAX_ENCODERS],
            ..Telemetry::default()
        };
        telemetry.state[..info.n_states].copy_from_slice(plant.state());
        plant.encoder_positions_m(&mut telemetry.position_m[..info.n_encoders]);

        let publish_ns = monotonic_ns();
        let sample = Sample {
            seq,
            sim_time_ns: seq * period,
            publish_ns,
            encoder_counts: measurement.encoder_counts,
            current_d_a: measurement.current_d_a,
            current_q_a: measurement.current_q_a,
            status: prev_flags,
            n_encoders: info.n_encoders as u16,
            n_drives: info.n_drives as u16,
        };
        sample_tx.send(&sample, services.sample_subscriber_count())?;
        telemetry.sample_publish_ns = publish_ns;

        // Collect the commands answering this sample.
        let deadline_ns = match run.mode {
            Mode::Realtime => due_ns + (run.deadline_fraction * period as f64) as u64,
            Mode::Lockstep => publish_ns + lockstep_timeout_ns,
        };
        let mut arrivals = [Arrival {
            offset_ns: 0,
            mask: 0,
            ud_v: [0.0; MAX_DRIVES],
            uq_v: [0.0; MAX_DRIVES],
        }; MAX_CONTROLLERS * 2];
        let mut n_arrivals = 0usize;
        let mut answered_mask = 0u32;
        let mut cycle_flags = 0u32;
        let mut publishers_gone = false;
        while answered_mask & needed_mask != needed_mask {
            // Lockstep waits long: look every 100 ms whether anyone is left to answer.
            let wait_until = match run.mode {
                Mode::Realtime => deadline_ns,
                Mode::Lockstep => deadline_ns.min(monotonic_ns().saturating_add(PEER_CHECK_NS)),
            };
            let Some(cmd) = receive_next(&command_rx, strategy, None, wait_until)? else {
                if wait_until < deadline_ns {
                    if services.command_publisher_count() == 0 {
                        publishers_gone = true;
                        break;
                    }
                    continue;
                }
                break;
            };
            let arrival_ns = monotonic_ns();
            let owned = controllers
                .iter()
                .find(|(id, _)| *id == cmd.controller_id)
                .map(|(_, mask)| *mask)
                .unwrap_or(0);
            let verdict = if cmd.sample_seq > seq {
                Err(format!(
                    "controller {} answered sample {} which was not published yet (current {seq})",
                    cmd.controller_id, cmd.sample_seq
                ))
            } else {
                cmd.validate(owned, info.n_drives)
                    .map_err(|e| e.to_string())
            };
            if let Err(message) = verdict {
                rejected += 1;
                cycle_flags |= wire::TELEMETRY_REJECTED;
                if n_logged_rejections < 10 {
                    eprintln!("plant-server: rejected command: {message}");
                    n_logged_rejections += 1;
                    if n_logged_rejections == 10 {
                        eprintln!("plant-server: further rejections are counted, not logged");
                    }
                }
                continue;
            }
            let offset_ns = match run.mode {
                Mode::Realtime => arrival_ns.saturating_sub(due_ns),
                Mode::Lockstep => virtual_latency_ns,
            };
            if n_arrivals < arrivals.len() {
                arrivals[n_arrivals] = Arrival {
                    offset_ns,
                    mask: cmd.drive_mask,
                    ud_v: cmd.ud_v,
                    uq_v: cmd.uq_v,
                };
                n_arrivals += 1;
            }
            if cmd.sample_seq < seq {
                // A real drive applies whatever arrives; it is late, so it does not answer
                // this cycle.
                late_commands += 1;
                continue;
            }
            answered_mask |= cmd.drive_mask;
            merge_reference(&mut telemetry.reference_m, &cmd, info.n_encoders);
            telemetry.command_arrival_ns = arrival_ns;
            telemetry.controller_rx_ns = cmd.rx_ns;
            telemetry.controller_tx_ns = cmd.tx_ns;
        }

        let missing = needed_mask & !answered_mask;
        if missing != 0 {
            if publishers_gone {
                fault = Some(format!(
                    "lockstep: no command for drives {missing:#b} of sample {seq}: every command \
                     publisher (controller or CAN drive-sim) has gone"
                ));
            } else if run.mode == Mode::Lockstep {
                fault = Some(format!(
                    "lockstep: no command for drives {missing:#b} of sample {seq} within {} s",
                    run.startup_timeout_s
                ));
            }
            deadline_misses += 1;
            consecutive_misses += 1;
            cycle_flags |= wire::TELEMETRY_DEADLINE_MISS;
            if run.miss_policy == MissPolicy::ZeroVoltage && n_arrivals < arrivals.len() {
                arrivals[n_arrivals] = Arrival {
                    offset_ns: deadline_ns.saturating_sub(due_ns),
                    mask: missing,
                    ud_v: [0.0; MAX_DRIVES],
                    uq_v: [0.0; MAX_DRIVES],
                };
                n_arrivals += 1;
            }
            if run.fault_after_misses > 0 && consecutive_misses >= run.fault_after_misses {
                fault = Some(format!(
                    "fault stop after {consecutive_misses} consecutive deadline misses (run.fault_after_misses = {})",
                    run.fault_after_misses
                ));
            }
        } else {
            consecutive_misses = 0;
            stats.record_exchange(
                publish_ns,
                telemetry.controller_rx_ns,
                telemetry.controller_tx_ns,
                telemetry.command_arrival_ns,
            );
        }
        if fault.is_some() {
            // Fault reaction: zero voltage (recorded as applied), then the run ends.
            cycle_flags |= wire::TELEMETRY_FAULT;
            telemetry.flags = cycle_flags;
            telemetry_tx.send(&telemetry, telemetry_expected(&services, options))?;
            cycles_done = seq + 1;
            break;
        }

        // Integrate the cycle piecewise between command arrivals.
        let arrivals = &mut arrivals[..n_arrivals];
        arrivals.sort_unstable_by_key(|a| a.offset_ns);
        let mut t_ns = 0u64;
        let mut clipped = false;
        for a in arrivals.iter() {
            let at = a.offset_ns.min(period);
            if at > t_ns {
                let mut v = applied;
                clipped |= saturate(&mut v, info.n_drives, scenario.plant.bus_voltage_v);
                plant.advance(&v, (at - t_ns) as f64 * 1e-9);
                t_ns = at;
            }
            for d in 0..MAX_DRIVES {
                if a.mask & (1 << d) != 0 {
                    applied.ud_v[d] = a.ud_v[d];
                    applied.uq_v[d] = a.uq_v[d];
                }
            }
        }
        let mut v = applied;
        clipped |= saturate(&mut v, info.n_drives, scenario.plant.bus_voltage_v);
        if period > t_ns {
            plant.advance(&v, (period - t_ns) as f64 * 1e-9);
        }
        if clipped {
            saturated_cycles += 1;
            cycle_flags |= wire::TELEMETRY_SATURATED;
        }
        telemetry.applied_ud_v = v.ud_v;
        telemetry.applied_uq_v = v.uq_v;
        telemetry.flags = cycle_flags;
        telemetry_tx.send(&telemetry, telemetry_expected(&services, options))?;
        track(&mut tracking, &telemetry, info.n_encoders, info.sync_pair);

        prev_flags = 0;
        if cycle_flags & wire::TELEMETRY_SATURATED != 0 {
            prev_flags |= wire::SAMPLE_SATURATED;
        }
        if cycle_flags & wire::TELEMETRY_DEADLINE_MISS != 0 {
            prev_flags |= wire::SAMPLE_PREV_DEADLINE_MISSED;
        }
        cycles_done = seq + 1;
        if stop.load(Ordering::Relaxed) {
            fault = Some(format!("stopped by signal after {cycles_done} cycles"));
            break;
        }
    }
    let wall_s = (monotonic_ns() - wall_start) as f64 * 1e-9;

    // Tell the controllers the run is over.
    let mut last = Sample {
        seq: cycles_done,
        sim_time_ns: cycles_done * period,
        publish_ns: monotonic_ns(),
        status: wire::SAMPLE_END_OF_RUN
            | if fault.is_some() {
                wire::SAMPLE_FAULT
            } else {
                0
            },
        n_encoders: info.n_encoders as u16,
        n_drives: info.n_drives as u16,
        ..Sample::default()
    };
    if let Ok(m) = sensors.measure(plant.as_ref()) {
        last.encoder_counts = m.encoder_counts;
    }
    sample_tx.send(&last, services.sample_subscriber_count())?;

    let mut final_position = [0.0; MAX_ENCODERS];
    plant.encoder_positions_m(&mut final_position[..info.n_encoders]);
    let n_enc = info.n_encoders;
    let latency = stats.summary();
    Ok(RunReport {
        instance: options.instance.clone(),
        model: info.model.to_string(),
        laws: scenario.controllers.iter().map(|c| c.law.clone()).collect(),
        mode: run.mode.to_string(),
        rate_hz: run.rate_hz,
        cycles: cycles_done,
        simulated_s: cycles_done as f64 * period as f64 * 1e-9,
        wall_s,
        cycles_per_s: if wall_s > 0.0 {
            cycles_done as f64 / wall_s
        } else {
            0.0
        },
        axes: info.encoder_names[..n_enc]
            .iter()
            .map(|s| s.to_string())
            .collect(),
        max_tracking_error_m: (0..n_enc)
            .map(|a| (tracking.n[a] > 0).then_some(tracking.max_abs_m[a]))
            .collect(),
        rms_tracking_error_m: (0..n_enc)
            .map(|a| {
                (tracking.n[a] > 0).then(|| (tracking.sum_sq_m2[a] / tracking.n[a] as f64).sqrt())
            })
            .collect(),
        max_sync_error_mm: info.sync_pair.map(|_| tracking.max_sync_m * 1e3),
        final_position_m: final_position[..n_enc].to_vec(),
        deadline_misses,
        late_commands,
        rejected_commands: rejected,
        saturated_cycles,
        undelivered_messages: sample_tx.n_undelivered + telemetry_tx.n_undelivered,
        fault,
        round_trip_ns: latency.round_trip_ns,
        sample_latency_ns: latency.sample_latency_ns,
        compute_ns: latency.compute_ns,
        command_latency_ns: latency.command_latency_ns,
        tick_lateness_ns: latency.tick_lateness_ns,
    })
}

/// Takes, per axis, the first reference a controller set (controllers set NaN for axes they
/// do not track).
fn merge_reference(reference: &mut [f64; MAX_ENCODERS], cmd: &Command, n_encoders: usize) {
    for (mine, theirs) in reference[..n_encoders].iter_mut().zip(&cmd.reference_m) {
        if mine.is_nan() && theirs.is_finite() {
            *mine = *theirs;
        }
    }
}

fn track(
    tracking: &mut Tracking,
    telemetry: &Telemetry,
    n_encoders: usize,
    sync_pair: Option<(usize, usize)>,
) {
    for axis in 0..n_encoders {
        let r = telemetry.reference_m[axis];
        if r.is_finite() {
            let e = telemetry.position_m[axis] - r;
            tracking.max_abs_m[axis] = tracking.max_abs_m[axis].max(e.abs());
            tracking.sum_sq_m2[axis] += e * e;
            tracking.n[axis] += 1;
        }
    }
    if let Some((a, b)) = sync_pair {
        let sync = (telemetry.position_m[a] - telemetry.position_m[b]).abs();
        tracking.max_sync_m = tracking.max_sync_m.max(sync);
    }
}

/// Waits until every controller (and recorder) is connected, so cycle 0 is not missed.
fn wait_for_peers<S: Service>(
    services: &HilServices<S>,
    scenario: &Scenario,
    options: &ServerOptions,
    stop: &AtomicBool,
) -> Result<(), ServerError> {
    let n_controllers = scenario.controllers.len();
    let timeout_s = scenario.run.startup_timeout_s;
    let give_up = monotonic_ns() + (timeout_s * 1e9) as u64;
    loop {
        let checks = [
            (
                "command publishers (controllers)",
                services.command_publisher_count(),
                n_controllers,
            ),
            (
                "sample subscribers (controllers and recorders)",
                services.sample_subscriber_count(),
                n_controllers + options.expect_recorders,
            ),
            (
                "telemetry subscribers (recorders and monitors)",
                services.telemetry_subscriber_count(),
                options.expect_recorders + options.expect_monitors,
            ),
        ];
        let missing = checks.iter().find(|(_, have, want)| have < want);
        match missing {
            None => return Ok(()),
            Some(&(what, have, want)) => {
                if monotonic_ns() > give_up || stop.load(Ordering::Relaxed) {
                    return Err(ServerError::Startup {
                        instance: options.instance.clone(),
                        what,
                        have,
                        want,
                        timeout_s,
                    });
                }
            }
        }
        std::thread::sleep(std::time::Duration::from_millis(2));
    }
}
