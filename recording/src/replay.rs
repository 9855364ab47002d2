//! `hil replay`: re-runs the plant of a lockstep recording on its recorded commands and
//! checks that it reproduces the recorded samples and telemetry bit for bit.
//!
//! The replay calls the plant-server's own cycle functions (`plant_server::cycle`): the
//! same commands are accepted, arrive at the same virtual latency and are integrated by
//! the same piecewise integration, so a replay cannot drift from the plant.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use models::DriveVoltages;
use plant_server::cycle::{cycle_telemetry, CycleCommands, CycleLimits, Owners, Verdict};
use plant_server::io::Sensors;
use runtime::scenario::{Mode, Scenario};
use runtime::wire;
use serde::Serialize;

use crate::format::{CommandRecord, TelemetryRecord};
use crate::reader::Recording;

/// `hil replay` arguments.
#[derive(Debug, Clone, clap::Args)]
pub struct ReplayArgs {
    /// Recording (MCAP) of a lockstep run, with its scenario.
    pub file: PathBuf,
    /// Print the result as one JSON object.
    #[arg(long)]
    pub json: bool,
}

/// What `hil replay` reports.
#[derive(Debug, Clone, Serialize)]
pub struct ReplayOutcome {
    /// The file.
    pub file: String,
    /// Cycles reproduced identically (before the first mismatch, if any).
    pub cycles: u64,
    /// Whether every compared value matched bit for bit.
    pub identical: bool,
    /// The first difference, if any.
    pub first_mismatch: Option<String>,
}

fn same_bits(a: &[f64], b: &[f64]) -> bool {
    a.len() == b.len()
        && a.iter()
            .zip(b)
            .all(|(x, y)| x.to_bits() == y.to_bits() || (x.is_nan() && y.is_nan()))
}

/// Re-runs the plant of a lockstep recording on its recorded commands through the
/// plant-server's cycle functions (same sensors and seed, commands applied at the virtual
/// latency, piecewise integration, saturation), and compares every recorded Sample
/// (encoder counts, currents) and Telemetry (state, positions, applied voltages, saturation)
/// bit for bit.
pub fn replay_recording(path: &Path, rec: &Recording) -> anyhow::Result<ReplayOutcome> {
    let text = rec.scenario.as_deref().with_context(|| {
        format!(
            "{} has no stored scenario; record with `hil run --record` or `hil record --scenario`",
            path.display()
        )
    })?;
    let scenario = Scenario::parse(text, &format!("scenario stored in {}", path.display()))?;
    if scenario.run.mode != Mode::Lockstep {
        bail!(
            "{} is a {} recording; only lockstep runs can be replayed (the arrival times of a \
             realtime run's commands are not recorded exactly)",
            path.display(),
            scenario.run.mode
        );
    }
    if rec.samples.is_empty() {
        bail!("{} has no samples", path.display());
    }
    let mut plant = plant_server::server::build_plant(&scenario)?;
    let info = plant.info().clone();
    let (n_enc, n_drives) = (info.n_encoders, info.n_drives);
    let mut sensors = Sensors::new(&scenario.plant, scenario.run.seed);
    let period = runtime::clock::period_ns(scenario.run.rate_hz);
    let limits = CycleLimits {
        period_ns: period,
        n_drives,
        bus_voltage_v: scenario.plant.bus_voltage_v,
    };
    let virtual_latency_ns = (scenario.run.virtual_latency_us * 1000.0).round() as u64;
    let owners = Owners::of(&scenario);
    let needed_mask = scenario.owned_drives_mask();
    let mut commands: BTreeMap<u64, Vec<&CommandRecord>> = BTreeMap::new();
    for c in &rec.commands {
        commands.entry(c.sample_seq).or_default().push(c);
    }
    let telemetry: BTreeMap<u64, &TelemetryRecord> =
        rec.telemetry.iter().map(|t| (t.seq, t)).collect();

    let mut applied = DriveVoltages::default();
    let mut cycles = 0u64;
    let mismatch = |cycles: u64, message: String| ReplayOutcome {
        file: path.display().to_string(),
        cycles,
        identical: false,
        first_mismatch: Some(message),
    };
    for (expected_seq, sample) in rec.samples.iter().enumerate() {
        let seq = sample.seq;
        if seq != expected_seq as u64 {
            return Ok(mismatch(
                cycles,
                format!("sample {expected_seq} is missing from the recording"),
            ));
        }
        let Some(tel) = telemetry.get(&seq) else {
            return Ok(mismatch(
                cycles,
                format!("telemetry {seq} is missing from the recording"),
            ));
        };
        let m = match sensors.measure(plant.as_ref()) {
            Ok(m) => m,
            Err(e) => return Ok(mismatch(cycles, format!("cycle {seq}: {e}"))),
        };
        if m.encoder_counts[..n_enc] != sample.encoder_counts[..] {
            return Ok(mismatch(
                cycles,
                format!(
                    "cycle {seq}: encoder counts {:?}, recorded {:?}",
                    &m.encoder_counts[..n_enc],
                    sample.encoder_counts
                ),
            ));
        }
        if !same_bits(&m.current_d_a[..n_drives], &sample.current_d_a)
            || !same_bits(&m.current_q_a[..n_drives], &sample.current_q_a)
        {
            return Ok(mismatch(
                cycles,
                format!(
                    "cycle {seq}: currents d {:?} q {:?}, recorded d {:?} q {:?}",
                    &m.current_d_a[..n_drives],
                    &m.current_q_a[..n_drives],
                    sample.current_d_a,
                    sample.current_q_a
                ),
            ));
        }
        let mut replayed = cycle_telemetry(seq, period, 0, plant.as_ref());
        if !same_bits(&replayed.state[..info.n_states], &tel.state)
            || !same_bits(&replayed.position_m[..n_enc], &tel.position_m)
        {
            return Ok(mismatch(
                cycles,
                format!(
                    "cycle {seq}: state {:?}, recorded {:?}",
                    &replayed.state[..info.n_states],
                    tel.state
                ),
            ));
        }
        if tel.flags & wire::TELEMETRY_FAULT != 0 {
            // The plant stops in the fault cycle without integrating it.
            cycles += 1;
            break;
        }
        // The commands of this cycle, as the lockstep plant-server takes them: every command
        // answering this sample, at the virtual latency. Their drive masks are disjoint, so
        // their order does not matter.
        let mut cycle = CycleCommands::new(seq, needed_mask);
        for c in commands.get(&seq).into_iter().flatten() {
            let cmd = c.to_wire();
            let owned = owners.mask_of(cmd.controller_id);
            let verdict = cycle.offer(&cmd, owned, n_drives, virtual_latency_ns, 0, &mut replayed);
            debug_assert!(!matches!(verdict, Verdict::Late));
        }
        let done = cycle.integrate(plant.as_mut(), &mut applied, &limits);
        let v = done.voltages;
        if !same_bits(&v.ud_v[..n_drives], &tel.applied_ud_v)
            || !same_bits(&v.uq_v[..n_drives], &tel.applied_uq_v)
        {
            return Ok(mismatch(
                cycles,
                format!(
                    "cycle {seq}: applied ud {:?} uq {:?}, recorded ud {:?} uq {:?}",
                    &v.ud_v[..n_drives],
                    &v.uq_v[..n_drives],
                    tel.applied_ud_v,
                    tel.applied_uq_v
                ),
            ));
        }
        let recorded_clipped = tel.flags & wire::TELEMETRY_SATURATED != 0;
        if done.clipped != recorded_clipped {
            return Ok(mismatch(
                cycles,
                format!(
                    "cycle {seq}: saturation {}, recorded {recorded_clipped}",
                    done.clipped
                ),
            ));
        }
        cycles += 1;
    }
    Ok(ReplayOutcome {
        file: path.display().to_string(),
        cycles,
        identical: true,
        first_mismatch: None,
    })
}

/// `hil replay`: exit code 0 if the re-run reproduces the recording bit for bit, 1 if not.
pub fn replay(args: &ReplayArgs) -> anyhow::Result<i32> {
    let rec = crate::reader::load(&args.file)?;
    let outcome = replay_recording(&args.file, &rec)?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&outcome)?);
    } else if outcome.identical {
        println!(
            "replay: {} cycles of {} reproduced bit for bit",
            outcome.cycles, outcome.file
        );
    } else {
        println!(
            "replay: {} differs: {}",
            outcome.file,
            outcome.first_mismatch.as_deref().unwrap_or("?")
        );
    }
    Ok(if outcome.identical {
        runtime::process::EXIT_OK
    } else {
        runtime::process::EXIT_ERROR
    })
}

#[cfg(test)]
mod tests {
    use models::MAX_DRIVES;

    use super::*;
    use crate::format::SampleRecord;

    /// A lockstep run of the default scenario in which every controller commands a constant
    /// 1 V on its drives, written down independently of `replay_recording`: the previous
    /// voltages until the virtual latency, the new ones for the rest of the cycle.
    fn constant_voltage_recording(n_cycles: u64) -> Recording {
        let scenario = Scenario::default_scenario();
        let mut plant = plant_server::server::build_plant(&scenario).unwrap();
        let info = plant.info().clone();
        let (n_enc, n_drives) = (info.n_encoders, info.n_drives);
        let mut sensors = Sensors::new(&scenario.plant, scenario.run.seed);
        let period = runtime::clock::period_ns(scenario.run.rate_hz);
        let latency = ((scenario.run.virtual_latency_us * 1000.0).round() as u64).min(period);
        let mut commanded = DriveVoltages::default();
        for d in 0..n_drives {
            commanded.uq_v[d] = 1.0;
        }
        let mut rec = Recording {
            scenario: Some(scenario.to_toml()),
            ..Recording::default()
        };
        let mut previous = DriveVoltages::default();
        for seq in 0..n_cycles {
            let m = sensors.measure(plant.as_ref()).unwrap();
            rec.samples.push(SampleRecord {
                seq,
                sim_time_ns: seq * period,
                publish_ns: 0,
                encoder_counts: m.encoder_counts[..n_enc].to_vec(),
                current_d_a: m.current_d_a[..n_drives].to_vec(),
                current_q_a: m.current_q_a[..n_drives].to_vec(),
                status: 0,
                fault: false,
                saturated: false,
                prev_deadline_missed: false,
            });
            rec.telemetry.push(TelemetryRecord {
                seq,
                sim_time_ns: seq * period,
                sample_publish_ns: 0,
                command_arrival_ns: 0,
                controller_rx_ns: 0,
                controller_tx_ns: 0,
                tick_lateness_ns: 0,
                state: plant.state().to_vec(),
                position_m: {
                    let mut p = vec![0.0; n_enc];
                    plant.encoder_positions_m(&mut p);
                    p
                },
                reference_m: vec![0.0; n_enc],
                applied_ud_v: commanded.ud_v[..n_drives].to_vec(),
                applied_uq_v: commanded.uq_v[..n_drives].to_vec(),
                flags: 0,
            });
            for c in &scenario.controllers {
                let mut ud_v = vec![0.0; MAX_DRIVES];
                let mut uq_v = vec![0.0; MAX_DRIVES];
                for &d in &c.drives {
                    ud_v[d] = commanded.ud_v[d];
                    uq_v[d] = commanded.uq_v[d];
                }
                rec.commands.push(CommandRecord {
                    sample_seq: seq,
                    controller_id: c.id,
                    drive_mask: c.drive_mask(),
                    rx_ns: 0,
                    tx_ns: 0,
                    compute_ns: 0,
                    ud_v,
                    uq_v,
                    reference_m: vec![f64::NAN; wire::MAX_ENCODERS],
                });
            }
            if latency > 0 {
                plant.advance(&previous, latency as f64 * 1e-9);
            }
            if period > latency {
                plant.advance(&commanded, (period - latency) as f64 * 1e-9);
            }
            previous = commanded;
        }
        rec
    }

    #[test]
    fn replay_reproduces_a_recording_and_finds_a_one_ulp_difference_in_a_current() {
        let path = Path::new("synthetic.mcap");
        let mut rec = constant_voltage_recording(50);
        let outcome = replay_recording(path, &rec).unwrap();
        assert!(outcome.identical, "{:?}", outcome.first_mismatch);
        assert_eq!(outcome.cycles, 50);
        // The plant moved, so the comparison covers more than a state at rest.
        assert_ne!(rec.telemetry[49].state, rec.telemetry[0].state);

        let current = &mut rec.samples[37].current_q_a[1];
        *current = f64::from_bits(current.to_bits() + 1);
        let outcome = replay_recording(path, &rec).unwrap();
        assert!(!outcome.identical);
        assert_eq!(outcome.cycles, 37);
        let mismatch = outcome.first_mismatch.unwrap();
        assert!(mismatch.starts_with("cycle 37: currents"), "{mismatch}");
    }
}
