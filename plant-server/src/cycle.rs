//! One plant cycle as pure functions: which commands answer a sample, how the interval is
//! integrated between their arrivals, and what the cycle's Sample and Telemetry hold.
//!
//! The plant-server's loop ([`crate::server`]) calls these with the commands it receives
//! from shared memory; `hil replay` calls the same functions with the commands of a
//! recording. The physics of a cycle is written once, so a replay cannot drift from the
//! plant: a change here changes both.

use models::{DriveVoltages, Plant, PlantInfo, MAX_DRIVES, MAX_ENCODERS};
use runtime::wire::{self, Command, CommandError, Sample, Telemetry};

use crate::io::{saturate, Measurement};

/// Most controller processes one plant serves.
pub const MAX_CONTROLLERS: usize = 8;
/// Most voltage changes one cycle can hold: a command per controller plus a late one each,
/// or a zero-voltage miss reaction.
pub const MAX_ARRIVALS: usize = MAX_CONTROLLERS * 2;

/// New voltages for some drives, taking effect `offset_ns` after the cycle's tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Arrival {
    /// When the voltages take effect, from the start of the cycle \[ns\].
    pub offset_ns: u64,
    /// Bit i set: the arrival sets drive i.
    pub mask: u32,
    /// d-axis voltages (drives in `mask`) \[V\].
    pub ud_v: [f64; MAX_DRIVES],
    /// q-axis voltages (drives in `mask`) \[V\].
    pub uq_v: [f64; MAX_DRIVES],
}

const NO_ARRIVAL: Arrival = Arrival {
    offset_ns: 0,
    mask: 0,
    ud_v: [0.0; MAX_DRIVES],
    uq_v: [0.0; MAX_DRIVES],
};

/// The drives each controller of a scenario owns: `(controller id, drive mask)`.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Owners {
    owners: Vec<(u32, u32)>,
}

impl Owners {
    /// The owners of `scenario`'s drives.
    pub fn of(scenario: &runtime::scenario::Scenario) -> Self {
        Self {
            owners: scenario
                .controllers
                .iter()
                .map(|c| (c.id, c.drive_mask()))
                .collect(),
        }
    }

    /// Drives controller `id` owns (0 for an unknown controller).
    pub fn mask_of(&self, id: u32) -> u32 {
        self.owners
            .iter()
            .find(|(owner, _)| *owner == id)
            .map_or(0, |(_, mask)| *mask)
    }
}

/// Why a received command is not applied.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum Rejection {
    /// The command answers a sample that was not published yet.
    #[error("controller {controller_id} answered sample {sample_seq} which was not published yet (current {current_seq})")]
    FromTheFuture {
        /// Sender.
        controller_id: u32,
        /// The sample it claims to answer.
        sample_seq: u64,
        /// The cycle being collected.
        current_seq: u64,
    },
    /// The sender's controller id is not in the scenario.
    #[error("controller {controller_id} is not a controller of this run's scenario (check its [[controller]] id and GANTRY_HIL_CONTROLLER_ID)")]
    UnknownController {
        /// The id the command claims.
        controller_id: u32,
    },
    /// The command is invalid for its sender or the plant.
    #[error(transparent)]
    Invalid(#[from] CommandError),
}

/// What a command offered to a [`CycleCommands`] did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Verdict {
    /// It answers this cycle's sample; its voltages take effect at its arrival.
    Answered,
    /// It answers an earlier sample: applied at its arrival (a real drive applies whatever
    /// arrives) but it does not answer this cycle.
    Late,
    /// Not applied.
    Rejected(Rejection),
}

/// The commands collected for one cycle, in a fixed-size array (no allocation in the cycle).
#[derive(Debug, Clone)]
pub struct CycleCommands {
    seq: u64,
    needed_mask: u32,
    answered_mask: u32,
    arrivals: [Arrival; MAX_ARRIVALS],
    n_arrivals: usize,
}

impl CycleCommands {
    /// Collection for the sample `seq`, complete when every drive in `needed_mask` is
    /// answered.
    pub fn new(seq: u64, needed_mask: u32) -> Self {
        Self {
            seq,
            needed_mask,
            answered_mask: 0,
            arrivals: [NO_ARRIVAL; MAX_ARRIVALS],
            n_arrivals: 0,
        }
    }

    /// Takes one received command. `owned_mask` is what its sender owns, `offset_ns` when it
    /// takes effect; answering commands set the reference and the timestamps of `telemetry`
    /// (`arrival_ns` is when the plant received it).
    pub fn offer(
        &mut self,
        cmd: &Command,
        owned_mask: u32,
        n_drives: usize,
        offset_ns: u64,
        arrival_ns: u64,
        telemetry: &mut Telemetry,
    ) -> Verdict {
        if cmd.sample_seq > self.seq {
            return Verdict::Rejected(Rejection::FromTheFuture {
                controller_id: cmd.controller_id,
                sample_seq: cmd.sample_seq,
                current_seq: self.seq,
            });
        }
        if owned_mask == 0 {
            // Every controller of a scenario owns at least one drive (validated).
            return Verdict::Rejected(Rejection::UnknownController {
                controller_id: cmd.controller_id,
            });
        }
        if let Err(e) = cmd.validate(owned_mask, n_drives) {
            return Verdict::Rejected(e.into());
        }
        self.push(Arrival {
            offset_ns,
            mask: cmd.drive_mask,
            ud_v: cmd.ud_v,
            uq_v: cmd.uq_v,
        });
        if cmd.sample_seq < self.seq {
            return Verdict::Late;
        }
        self.answered_mask |= cmd.drive_mask;
        merge_reference(
            &mut telemetry.reference_m,
            cmd,
            usize::from(telemetry.n_encoders),
        );
        telemetry.command_arrival_ns = arrival_ns;
        telemetry.controller_rx_ns = cmd.rx_ns;
        telemetry.controller_tx_ns = cmd.tx_ns;
        Verdict::Answered
    }

    /// Whether every needed drive has its command.
    pub fn is_complete(&self) -> bool {
        self.missing() == 0
    }

    /// Needed drives without a command yet.
    pub fn missing(&self) -> u32 {
        self.needed_mask & !self.answered_mask
    }

    /// The zero-voltage miss reaction (`run.miss_policy = "zero-voltage"`): the drives in
    /// `mask` get zero volts from `offset_ns` (the deadline) on.
    pub fn zero_voltage_from(&mut self, mask: u32, offset_ns: u64) {
        self.push(Arrival {
            offset_ns,
            mask,
            ..NO_ARRIVAL
        });
    }

    fn push(&mut self, arrival: Arrival) {
        // More arrivals than MAX_ARRIVALS means more late duplicates than controllers; the
        // earliest ones win, the report counts them all as late or answered.
        if self.n_arrivals < MAX_ARRIVALS {
            self.arrivals[self.n_arrivals] = arrival;
            self.n_arrivals += 1;
        }
    }

    /// The arrivals collected, in the order they came.
    pub fn arrivals(&self) -> &[Arrival] {
        &self.arrivals[..self.n_arrivals]
    }

    /// Integrates this cycle; see [`integrate_cycle`].
    pub fn integrate(
        &mut self,
        plant: &mut dyn Plant,
        applied: &mut DriveVoltages,
        limits: &CycleLimits,
    ) -> Integrated {
        integrate_cycle(
            plant,
            applied,
            &mut self.arrivals[..self.n_arrivals],
            limits,
        )
    }
}

/// What bounds a cycle's integration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CycleLimits {
    /// Cycle length \[ns\].
    pub period_ns: u64,
    /// Drives of the plant.
    pub n_drives: usize,
    /// DC bus voltage `V_dc` of the drives: each drive's dq voltage is limited to
    /// `|u_dq| <= V_dc / sqrt(3)` ([`crate::io::saturate`]) \[V\].
    pub bus_voltage_v: f64,
}

/// What the integration of a cycle applied.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Integrated {
    /// The voltages in effect at the end of the cycle, after saturation \[V\].
    pub voltages: DriveVoltages,
    /// Whether any voltage of the cycle was clipped.
    pub clipped: bool,
}

/// Advances `plant` by one cycle, piecewise: the interval before each arrival with the
/// voltages in effect (`applied`, updated as arrivals take effect), limited to the
/// inverter's voltage circle, then the rest of the period with the last ones. Arrivals are sorted by their
/// offset first; an arrival at or after the period end takes effect in the next cycle
/// (clamped to the end of this one).
pub fn integrate_cycle(
    plant: &mut dyn Plant,
    applied: &mut DriveVoltages,
    arrivals: &mut [Arrival],
    limits: &CycleLimits,
) -> Integrated {
    arrivals.sort_unstable_by_key(|a| a.offset_ns);
    let mut t_ns = 0u64;
    let mut clipped = false;
    for a in arrivals.iter() {
        let at = a.offset_ns.min(limits.period_ns);
        if at > t_ns {
            let mut v = *applied;
            clipped |= saturate(&mut v, limits.n_drives, limits.bus_voltage_v);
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
    let mut v = *applied;
    clipped |= saturate(&mut v, limits.n_drives, limits.bus_voltage_v);
    if limits.period_ns > t_ns {
        plant.advance(&v, (limits.period_ns - t_ns) as f64 * 1e-9);
    }
    Integrated {
        voltages: v,
        clipped,
    }
}

/// The Telemetry of cycle `seq` at its start: ground truth of `plant`, no command yet
/// (references NaN until a controller echoes one).
pub fn cycle_telemetry(
    seq: u64,
    period_ns: u64,
    tick_lateness_ns: i64,
    plant: &dyn Plant,
) -> Telemetry {
    let info = plant.info();
    let mut telemetry = Telemetry {
        seq,
        sim_time_ns: seq * period_ns,
        tick_lateness_ns,
        n_states: info.n_states as u16,
        n_encoders: info.n_encoders as u16,
        n_drives: info.n_drives as u16,
        reference_m: [f64::NAN; MAX_ENCODERS],
        ..Telemetry::default()
    };
    telemetry.state[..info.n_states].copy_from_slice(plant.state());
    plant.encoder_positions_m(&mut telemetry.position_m[..info.n_encoders]);
    telemetry
}

/// The Sample of cycle `seq`: what the sensors measured, the flags of the previous cycle.
pub fn cycle_sample(
    seq: u64,
    period_ns: u64,
    measurement: &Measurement,
    status: u32,
    info: &PlantInfo,
    publish_ns: u64,
) -> Sample {
    Sample {
        seq,
        sim_time_ns: seq * period_ns,
        publish_ns,
        encoder_counts: measurement.encoder_counts,
        current_d_a: measurement.current_d_a,
        current_q_a: measurement.current_q_a,
        status,
        n_encoders: info.n_encoders as u16,
        n_drives: info.n_drives as u16,
    }
}

/// The status flags the next Sample carries after a cycle with these Telemetry flags.
pub fn next_sample_status(cycle_flags: u32) -> u32 {
    let mut status = 0;
    if cycle_flags & wire::TELEMETRY_SATURATED != 0 {
        status |= wire::SAMPLE_SATURATED;
    }
    if cycle_flags & wire::TELEMETRY_DEADLINE_MISS != 0 {
        status |= wire::SAMPLE_PREV_DEADLINE_MISSED;
    }
    status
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

#[cfg(test)]
mod tests {
    use super::*;

    fn command(seq: u64, id: u32, mask: u32, uq_v: f64) -> Command {
        Command {
            sample_seq: seq,
            controller_id: id,
            drive_mask: mask,
            uq_v: [uq_v; MAX_DRIVES],
            reference_m: [1.0, 2.0, f64::NAN, f64::NAN],
            ..Command::default()
        }
    }

    fn plant() -> Box<dyn Plant> {
        models::build("gantry6", &models::BuildOptions::default()).unwrap()
    }

    #[test]
    fn a_cycle_is_complete_when_every_needed_drive_is_answered_and_late_ones_do_not_count() {
        let plant = plant();
        let mut telemetry = cycle_telemetry(5, 100_000, 0, plant.as_ref());
        let mut cycle = CycleCommands::new(5, 0b11);
        assert_eq!(
            cycle.offer(&command(4, 1, 0b01, 1.0), 0b01, 2, 10, 99, &mut telemetry),
            Verdict::Late
        );
        assert_eq!(cycle.missing(), 0b11);
        assert_eq!(
            cycle.offer(&command(5, 1, 0b01, 1.0), 0b01, 2, 20, 100, &mut telemetry),
            Verdict::Answered
        );
        assert!(matches!(
            cycle.offer(&command(6, 2, 0b10, 1.0), 0b10, 2, 30, 101, &mut telemetry),
            Verdict::Rejected(Rejection::FromTheFuture { sample_seq: 6, .. })
        ));
        assert!(matches!(
            cycle.offer(&command(5, 2, 0b01, 1.0), 0b10, 2, 30, 101, &mut telemetry),
            Verdict::Rejected(Rejection::Invalid(CommandError::DriveNotOwned { .. }))
        ));
        assert!(!cycle.is_complete());
        assert_eq!(
            cycle.offer(&command(5, 2, 0b10, 1.0), 0b10, 2, 40, 102, &mut telemetry),
            Verdict::Answered
        );
        assert!(cycle.is_complete());
        // Late and answering commands are applied; rejected ones are not.
        assert_eq!(cycle.arrivals().len(), 3);
        assert_eq!(telemetry.command_arrival_ns, 102);
        assert_eq!(telemetry.reference_m[..2], [1.0, 2.0]);
    }

    #[test]
    fn the_interval_before_an_arrival_runs_on_the_previous_voltages() {
        let limits = CycleLimits {
            period_ns: 100_000,
            n_drives: 2,
            bus_voltage_v: 300.0,
        };
        // Piecewise by hand: 40 us at the old 0 V, then 60 us at 5 V.
        let mut by_hand = plant();
        let five = DriveVoltages {
            ud_v: [0.0; MAX_DRIVES],
            uq_v: [5.0; MAX_DRIVES],
        };
        by_hand.advance(&DriveVoltages::default(), 40e-6);
        by_hand.advance(&five, 60e-6);

        let mut p = plant();
        let mut applied = DriveVoltages::default();
        let mut arrivals = [Arrival {
            offset_ns: 40_000,
            mask: 0b11,
            ud_v: [0.0; MAX_DRIVES],
            uq_v: [5.0; MAX_DRIVES],
        }];
        let done = integrate_cycle(p.as_mut(), &mut applied, &mut arrivals, &limits);
        assert!(!done.clipped);
        assert_eq!(done.voltages, applied);
        assert_eq!(p.state(), by_hand.state());
    }

    #[test]
    fn voltages_beyond_the_inverters_circle_are_limited_and_reported() {
        let limits = CycleLimits {
            period_ns: 100_000,
            n_drives: 2,
            bus_voltage_v: 300.0,
        };
        let mut p = plant();
        let mut applied = DriveVoltages::default();
        let mut cycle = CycleCommands::new(0, 0b11);
        let mut telemetry = cycle_telemetry(0, limits.period_ns, 0, p.as_ref());
        cycle.offer(&command(0, 1, 0b11, 450.0), 0b11, 2, 0, 1, &mut telemetry);
        let done = cycle.integrate(p.as_mut(), &mut applied, &limits);
        assert!(done.clipped);
        // V_dc = 300 V allows |u_dq| <= 300 / sqrt(3) = 173.2 V.
        let limit_v = 300.0 / 3.0_f64.sqrt();
        assert!(done.voltages.uq_v[..2]
            .iter()
            .all(|u| (u - limit_v).abs() < 1e-9));
        // What is applied stays the command; only the plant sees the clipped value.
        assert_eq!(applied.uq_v[0], 450.0);
    }
}
