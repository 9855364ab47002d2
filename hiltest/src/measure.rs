//! The measured value of each expectation: from the plant's report for whole-run metrics,
//! from the recording (true positions, the controllers' reference, applied voltages,
//! measured currents, per-cycle flags) for windows and step-response metrics.
//!
//! Over the whole run the recording gives the report's own figures: the plant computes its
//! tracking errors from the same Telemetry it publishes to the recorder (cycles with a
//! finite reference, the fault cycle left out), a unit test checks both ways agree.

use recording::format::{SampleRecord, TelemetryRecord};
use runtime::report::RunReport;
use runtime::wire::{TELEMETRY_DEADLINE_MISS, TELEMETRY_FAULT, TELEMETRY_SATURATED};

use crate::expect::{
    Channels, FinalValue, Metric, NumericCheck, Per, RoundTripStat, Source, Window,
};
use crate::step::{step_info, StepInfo};

/// The columns of a recording the metrics need.
#[derive(Debug, Clone, Default)]
pub struct Trace {
    /// `/telemetry` in cycle order.
    pub telemetry: Vec<TelemetryRecord>,
    /// `/sample` in cycle order.
    pub samples: Vec<SampleRecord>,
}

impl Trace {
    /// The trace of a loaded recording.
    pub fn from_recording(recording: recording::reader::Recording) -> Self {
        let mut telemetry = recording.telemetry;
        telemetry.sort_by_key(|t| t.seq);
        let mut samples = recording.samples;
        samples.sort_by_key(|s| s.seq);
        Self { telemetry, samples }
    }
}

/// How the step of an axis was found in a window.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct StepWindow {
    /// Simulated time of the first cycle with the new reference \[s\].
    pub t_step_s: f64,
    /// True position at that cycle (`yinit`) \[m or rad\].
    pub y_init: f64,
    /// Reference at the end of the window \[m or rad\].
    pub reference_final: f64,
    /// True position at the end of the window \[m or rad\].
    pub position_final: f64,
    /// Cycles from the step to the end of the window.
    pub n_samples: usize,
}

/// The value of one target (axis, drive, or the run), or why there is none.
pub type TargetValue = Result<f64, String>;

fn telemetry_in<'a>(
    trace: &'a Trace,
    window: Option<Window>,
) -> impl Iterator<Item = (usize, &'a TelemetryRecord)> + 'a {
    trace
        .telemetry
        .iter()
        .enumerate()
        .filter(move |(_, t)| window.is_none_or(|w| w.contains(t.sim_time_ns as f64 * 1e-9)))
}

/// Finds the step of `axis` in `window` (the first cycle whose reference differs from the
/// one before it; before the run's first cycle, the reference is taken to be the initial
/// position, so a step at t = 0 counts) and computes its characteristics.
pub fn step_of_axis(
    trace: &Trace,
    axis: usize,
    window: Option<Window>,
    check: &NumericCheck,
) -> Result<(StepInfo, StepWindow), String> {
    let cycles: Vec<usize> = telemetry_in(trace, window).map(|(i, _)| i).collect();
    let (Some(&first), Some(&last)) = (cycles.first(), cycles.last()) else {
        return Err("no recorded cycle in the window".to_string());
    };
    let position = |i: usize| {
        trace.telemetry[i]
            .position_m
            .get(axis)
            .copied()
            .unwrap_or(f64::NAN)
    };
    let reference = |i: usize| {
        trace.telemetry[i]
            .reference_m
            .get(axis)
            .copied()
            .unwrap_or(f64::NAN)
    };
    let mut before = if first == 0 {
        position(0)
    } else {
        reference(first - 1)
    };
    let mut step_idx = None;
    for &i in &cycles {
        let r = reference(i);
        if !r.is_finite() {
            return Err(format!(
                "the reference is not defined at t = {} s (no controller tracks this axis)",
                trace.telemetry[i].sim_time_ns as f64 * 1e-9
            ));
        }
        if r != before {
            step_idx = Some(i);
            break;
        }
        before = r;
    }
    let Some(step_idx) = step_idx else {
        return Err("the reference does not change in the window: no step to measure".into());
    };
    let t0 = trace.telemetry[step_idx].sim_time_ns as f64 * 1e-9;
    let y_init = position(step_idx);
    let (t, y): (Vec<f64>, Vec<f64>) = (step_idx..=last)
        .map(|i| {
            (
                trace.telemetry[i].sim_time_ns as f64 * 1e-9 - t0,
                position(i) - y_init,
            )
        })
        .unzip();
    let reference_final = reference(last);
    let final_value = match check.final_value {
        FinalValue::Response => None,
        FinalValue::Reference => Some(reference_final - y_init),
    };
    let info = step_info(&t, &y, final_value, &check.step).map_err(|e| e.to_string())?;
    Ok((
        info,
        StepWindow {
            t_step_s: t0,
            y_init,
            reference_final,
            position_final: position(last),
            n_samples: t.len(),
        },
    ))
}

/// The value of `check`'s metric for target `idx` (an axis, a drive, or 0 for the run).
/// `trace` is needed (and given) when [`crate::expect::Expectation::needs_recording`].
pub fn measure(
    check: &NumericCheck,
    idx: usize,
    report: &RunReport,
    trace: Option<&Trace>,
    channels: &Channels,
) -> TargetValue {
    let uses_recording = check.window.is_some() || check.metric.source() == Source::Recording;
    if uses_recording {
        let trace = trace.ok_or_else(|| "the run has no recording".to_string())?;
        return measure_recording(check, idx, trace, channels);
    }
    let per_axis = |values: &[Option<f64>]| -> TargetValue {
        values
            .get(idx)
            .copied()
            .flatten()
            .ok_or_else(|| "the axis is not tracked (no controller gives its reference)".into())
    };
    let count = |n: u64| Ok(n as f64);
    match check.metric {
        Metric::MaxTrackingError => per_axis(&report.max_tracking_error_m),
        Metric::RmsTrackingError => per_axis(&report.rms_tracking_error_m),
        Metric::MaxSyncError => report
            .max_sync_error_mm
            .ok_or_else(|| "the report has no synchronization error".into()),
        Metric::FinalPosition => report
            .final_position_m
            .get(idx)
            .copied()
            .ok_or_else(|| "the report has no such axis".into()),
        Metric::DeadlineMisses => count(report.deadline_misses),
        Metric::LateTickMisses => count(report.late_tick_misses),
        Metric::MissRuns => count(report.miss_runs),
        Metric::LongestMissRun => count(report.longest_miss_run),
        Metric::SaturatedCycles => count(report.saturated_cycles),
        Metric::LateCommands => count(report.late_commands),
        Metric::RejectedCommands => count(report.rejected_commands),
        Metric::UndeliveredMessages => count(report.undelivered_messages),
        Metric::ForeignCommands => count(report.foreign_commands),
        Metric::Cycles => count(report.cycles),
        Metric::RoundTrip(stat) => {
            let p = &report.round_trip_ns;
            if p.count == 0 {
                return Err("no cycle was answered in time: no round trip".into());
            }
            Ok(match stat {
                RoundTripStat::P50 => p.p50 as f64,
                RoundTripStat::P90 => p.p90 as f64,
                RoundTripStat::P99 => p.p99 as f64,
                RoundTripStat::P999 => p.p999 as f64,
                RoundTripStat::Max => p.max as f64,
                RoundTripStat::Mean => p.mean,
            })
        }
        _ => Err(format!("{} comes from the recording", check.metric.name())),
    }
}

fn measure_recording(
    check: &NumericCheck,
    idx: usize,
    trace: &Trace,
    channels: &Channels,
) -> TargetValue {
    let window = check.window;
    let in_window: Vec<&TelemetryRecord> = telemetry_in(trace, window).map(|(_, t)| t).collect();
    if in_window.is_empty() {
        return Err("no recorded cycle in the window".into());
    }
    let tracked = || {
        in_window.iter().filter_map(move |t| {
            let r = t.reference_m.get(idx).copied().unwrap_or(f64::NAN);
            (r.is_finite() && t.flags & TELEMETRY_FAULT == 0).then(|| t.position_m[idx] - r)
        })
    };
    let not_tracked = || "the axis is not tracked in the window (no reference)".to_string();
    let step = || step_of_axis(trace, idx, window, check);
    let hypot_max = |values: Vec<f64>| values.into_iter().fold(0.0_f64, f64::max);
    match check.metric {
        Metric::MaxTrackingError => tracked()
            .map(f64::abs)
            .reduce(f64::max)
            .ok_or_else(not_tracked),
        Metric::RmsTrackingError => {
            let (n, sum) = tracked().fold((0usize, 0.0), |(n, s), e| (n + 1, s + e * e));
            if n == 0 {
                Err(not_tracked())
            } else {
                Ok((sum / n as f64).sqrt())
            }
        }
        Metric::MaxSyncError => {
            let (a, b) = channels
                .sync_pair
                .ok_or_else(|| "the plant has no synchronized pair".to_string())?;
            Ok(in_window
                .iter()
                .map(|t| (t.position_m[a] - t.position_m[b]).abs())
                .fold(0.0, f64::max)
                * 1e3)
        }
        Metric::FinalPosition => in_window
            .last()
            .and_then(|t| t.position_m.get(idx).copied())
            .ok_or_else(|| "no such axis in the recording".into()),
        Metric::DeadlineMisses => Ok(in_window
            .iter()
            .filter(|t| t.flags & TELEMETRY_DEADLINE_MISS != 0)
            .count() as f64),
        Metric::SaturatedCycles => Ok(in_window
            .iter()
            .filter(|t| t.flags & TELEMETRY_SATURATED != 0)
            .count() as f64),
        Metric::RiseTime => step()?
            .0
            .rise_time_s
            .ok_or_else(|| never_reached("the upper rise limit", check)),
        Metric::SettlingTime => step()?
            .0
            .settling_time_s
            .ok_or_else(|| never_reached("the settling band", check)),
        Metric::Overshoot => Ok(step()?.0.overshoot_percent),
        Metric::Undershoot => Ok(step()?.0.undershoot_percent),
        Metric::Peak => Ok(step()?.0.peak),
        Metric::PeakTime => Ok(step()?.0.peak_time_s),
        Metric::SteadyStateError => {
            let (_, w) = step()?;
            Ok((w.reference_final - w.position_final).abs())
        }
        Metric::PeakVoltage => Ok(hypot_max(
            in_window
                .iter()
                .filter_map(|t| Some(t.applied_ud_v.get(idx)?.hypot(*t.applied_uq_v.get(idx)?)))
                .collect(),
        )),
        Metric::PeakCurrent => {
            let currents: Vec<f64> = trace
                .samples
                .iter()
                .filter(|s| window.is_none_or(|w| w.contains(s.sim_time_ns as f64 * 1e-9)))
                .filter_map(|s| Some(s.current_d_a.get(idx)?.hypot(*s.current_q_a.get(idx)?)))
                .collect();
            if currents.is_empty() {
                Err("no recorded sample in the window".into())
            } else {
                Ok(hypot_max(currents))
            }
        }
        other => Err(format!(
            "{} is a whole-run value of the report",
            other.name()
        )),
    }
}

fn never_reached(what: &str, check: &NumericCheck) -> String {
    let against = match check.final_value {
        FinalValue::Response => "its own final value",
        FinalValue::Reference => "the reference",
    };
    format!("the response never reaches {what} (measured against {against})")
}

/// The targets of a check: the one it names, or every axis or drive of the plant.
pub fn targets(check: &NumericCheck, channels: &Channels) -> Vec<usize> {
    match (check.target, check.metric.per()) {
        (Some(t), _) => vec![t],
        (None, Per::Axis) => (0..channels.axes.len()).collect(),
        (None, Per::Drive) => (0..channels.n_drives).collect(),
        (None, Per::Run) => vec![0],
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::expect::Op;

    fn record(
        seq: u64,
        dt_ns: u64,
        position: [f64; 2],
        reference: [f64; 2],
        flags: u32,
    ) -> TelemetryRecord {
        TelemetryRecord {
            seq,
            sim_time_ns: seq * dt_ns,
            sample_publish_ns: 0,
            command_arrival_ns: 0,
            controller_rx_ns: 0,
            controller_tx_ns: 0,
            tick_lateness_ns: 0,
            state: vec![],
            position_m: position.to_vec(),
            reference_m: reference.to_vec(),
            applied_ud_v: vec![3.0, 0.0],
            applied_uq_v: vec![4.0, 1.0],
            flags,
        }
    }

    fn check(metric: Metric, window: Option<Window>) -> NumericCheck {
        NumericCheck {
            metric,
            target: None,
            op: Op::Le,
            limit: 1.0,
            window,
            step: Default::default(),
            final_value: FinalValue::Response,
        }
    }

    fn channels() -> Channels {
        Channels {
            axes: vec!["y1_m".into(), "y2_m".into()],
            n_drives: 2,
            sync_pair: Some((0, 1)),
        }
    }

    /// A unit step at cycle 2 of 10 (1 ms cycles): y1 follows with a 20 % overshoot.
    fn trace() -> Trace {
        let y1 = [0.0, 0.0, 0.0, 0.5, 1.2, 1.1, 1.0, 1.0, 1.0, 1.0];
        let telemetry = (0..10)
            .map(|k| {
                let r = if k >= 2 { 1.0 } else { 0.0 };
                let flags = if k == 4 { TELEMETRY_DEADLINE_MISS } else { 0 };
                record(k as u64, 1_000_000, [y1[k], 0.9 * y1[k]], [r, r], flags)
            })
            .collect();
        Trace {
            telemetry,
            samples: vec![],
        }
    }

    #[test]
    fn the_step_is_found_where_the_reference_changes_and_measured_from_there() {
        let (info, w) = step_of_axis(&trace(), 0, None, &check(Metric::Overshoot, None)).unwrap();
        assert_eq!(w.t_step_s, 0.002);
        assert_eq!(w.n_samples, 8);
        assert!((info.overshoot_percent - 20.0).abs() < 1e-9);
        assert!((info.peak_time_s - 0.002).abs() < 1e-12);
        assert_eq!(info.rise_time_s, Some(0.001));
    }

    #[test]
    fn a_step_at_the_first_cycle_counts_against_the_initial_position() {
        let mut t = trace();
        t.telemetry
            .iter_mut()
            .for_each(|r| r.reference_m = vec![1.0, 1.0]);
        let (_, w) = step_of_axis(&t, 0, None, &check(Metric::RiseTime, None)).unwrap();
        assert_eq!(w.t_step_s, 0.0);
        // A window after the step has none.
        let late = Some(Window {
            start_s: 0.005,
            end_s: 0.01,
        });
        assert!(
            step_of_axis(&trace(), 0, late, &check(Metric::RiseTime, late))
                .unwrap_err()
                .contains("does not change")
        );
    }

    #[test]
    fn windows_count_flags_and_errors_of_their_cycles_only() {
        let t = trace();
        let c = channels();
        let whole = check(
            Metric::DeadlineMisses,
            Some(Window {
                start_s: 0.0,
                end_s: 0.01,
            }),
        );
        assert_eq!(measure_recording(&whole, 0, &t, &c), Ok(1.0));
        let after = check(
            Metric::DeadlineMisses,
            Some(Window {
                start_s: 0.005,
                end_s: 0.01,
            }),
        );
        assert_eq!(measure_recording(&after, 0, &t, &c), Ok(0.0));
        let settled = Some(Window {
            start_s: 0.006,
            end_s: 0.01,
        });
        assert_eq!(
            measure_recording(&check(Metric::MaxTrackingError, settled), 0, &t, &c),
            Ok(0.0)
        );
        let sync = measure_recording(&check(Metric::MaxSyncError, None), 0, &t, &c).unwrap();
        assert!((sync - 0.12e3).abs() < 1e-9, "{sync}");
        assert_eq!(
            measure_recording(&check(Metric::PeakVoltage, None), 0, &t, &c),
            Ok(5.0)
        );
    }

    #[test]
    fn the_recording_gives_the_reports_tracking_errors_over_the_whole_run() {
        // The plant leaves out cycles without a reference and the fault cycle.
        let mut t = trace();
        t.telemetry[0].reference_m = vec![f64::NAN, f64::NAN];
        t.telemetry[9].flags = TELEMETRY_FAULT;
        t.telemetry[9].position_m = vec![50.0, 50.0];
        let c = channels();
        let max = measure_recording(&check(Metric::MaxTrackingError, None), 0, &t, &c).unwrap();
        let rms = measure_recording(&check(Metric::RmsTrackingError, None), 0, &t, &c).unwrap();
        let errors: Vec<f64> = [0.0, -1.0, -0.5, 0.2, 0.1, 0.0, 0.0, 0.0].to_vec();
        let expect_rms = (errors.iter().map(|e| e * e).sum::<f64>() / errors.len() as f64).sqrt();
        assert_eq!(max, 1.0);
        assert!((rms - expect_rms).abs() < 1e-12);
    }
}
