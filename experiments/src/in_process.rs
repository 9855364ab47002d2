//! A law run against its scenario's plant inside one process, through the plant-server's
//! own cycle (`plant_server::cycle::integrate_cycle`, `plant_server::io::Sensors`): the same
//! sensors, voltage limit, command latency and integration as a process run, for the
//! quantities the report does not carry (inner states, the feed-forward voltage).

use anyhow::Context;
use controllers::law::{ControlInput, ControlLaw, ControlOutput};
use controllers::reference::{ReferenceConfig, ReferencePoint};
use models::{DriveVoltages, Plant, MAX_ENCODERS};
use plant_server::cycle::{integrate_cycle, Arrival, CycleLimits};
use plant_server::io::Sensors;
use runtime::clock::period_ns;
use runtime::scenario::Scenario;

/// What [`run_law_in_process`] shows its observer after each controller step.
pub struct CycleView<'a, L: ?Sized> {
    /// Time of the sample the law answered \[s\].
    pub time_s: f64,
    /// The plant at the sample (before the cycle is integrated).
    pub plant: &'a dyn Plant,
    /// The law's output for this sample.
    pub output: &'a ControlOutput,
    /// The reference at the sample.
    pub reference: &'a ReferencePoint,
    /// The law, after its step.
    pub law: &'a L,
}

/// Runs `law` against the plant of `scenario` for the scenario's duration, in lockstep with
/// its virtual latency, calling `observe` after every controller step.
pub fn run_law_in_process<L: ControlLaw + ?Sized>(
    scenario: &Scenario,
    law: &mut L,
    mut observe: impl FnMut(&CycleView<'_, L>),
) -> anyhow::Result<()> {
    let mut plant = plant_server::server::build_plant(scenario).context("in-process plant")?;
    let mut sensors = Sensors::new(&scenario.plant, scenario.run.seed);
    let reference = ReferenceConfig::from_table(&scenario.reference)?.build()?;
    let period = period_ns(scenario.run.rate_hz);
    let period_s = period as f64 * 1e-9;
    let latency_ns = (scenario.run.virtual_latency_us * 1000.0).round() as u64;
    let n_drives = plant.info().n_drives;
    let limits = CycleLimits {
        period_ns: period,
        n_drives,
        bus_voltage_v: scenario.plant.bus_voltage_v,
    };
    let mut applied = DriveVoltages::default();
    let mut point = ReferencePoint::default();
    let mut output = ControlOutput::default();
    let mut counts = [0i64; MAX_ENCODERS];
    let resolution_m = scenario.plant.encoder_resolution_m;
    for seq in 0..scenario.n_cycles() {
        let time_s = (seq * period) as f64 * 1e-9;
        let measurement = sensors.measure(plant.as_ref())?;
        let n_encoders = plant.info().n_encoders;
        counts[..n_encoders].copy_from_slice(&measurement.encoder_counts[..n_encoders]);
        reference.evaluate(time_s, &mut point);
        let input = ControlInput {
            time_s,
            period_s,
            encoder_counts: &counts[..n_encoders],
            encoder_resolution_m: resolution_m,
            current_d_a: &measurement.current_d_a[..n_drives],
            current_q_a: &measurement.current_q_a[..n_drives],
            reference: &point,
        };
        law.step(&input, &mut output);
        observe(&CycleView {
            time_s,
            plant: plant.as_ref(),
            output: &output,
            reference: &point,
            law,
        });
        let mut arrivals = [Arrival {
            offset_ns: latency_ns,
            mask: (1u32 << n_drives) - 1,
            ud_v: output.ud_v,
            uq_v: output.uq_v,
        }];
        integrate_cycle(plant.as_mut(), &mut applied, &mut arrivals, &limits);
    }
    Ok(())
}
