//! The `[[expect]]` entries of a scenario: a metric, a comparison and a limit, optionally
//! for one axis (or drive) and over a window of simulated time, checked before anything runs.
//!
//! ```toml
//! [[expect]]
//! metric = "overshoot_percent"   # see METRICS
//! axis = "y1"                    # one axis (with or without its unit suffix); all if absent
//! op = "<="                      # <, <=, >, >=, ==, !=
//! limit = 15.0
//! window_s = [0.9, 2.0]          # cycles with 0.9 <= t < 2.0 (simulated time)
//!
//! [[expect]]
//! metric = "fault"               # the run must end with a fault
//! contains = "consecutive deadline misses"
//! ```
//!
//! `runtime` keeps these entries as TOML tables ([`runtime::scenario::Scenario::expectations`]);
//! this module owns their fields, as `controllers` owns `[reference]`.

use runtime::scenario::Scenario;

use crate::step::StepOptions;

/// Where a metric's value comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Source {
    /// The plant's report (whole run); over a window, the recording.
    Report,
    /// The recording only (the run records when an expectation needs one).
    Recording,
    /// The report only: a whole-run count or statistic that takes no window.
    ReportOnly,
}

/// What a metric is measured on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Per {
    /// Each encoder axis (`axis` selects one).
    Axis,
    /// Each drive (`drive` selects one).
    Drive,
    /// The whole run.
    Run,
}

/// A metric `hil test` can check.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Metric {
    /// Max |position - reference| \[m or rad\].
    MaxTrackingError,
    /// RMS of position - reference \[m or rad\].
    RmsTrackingError,
    /// Max |y1 - y2| of the synchronized pair \[mm\].
    MaxSyncError,
    /// True position at the end (of the window) \[m or rad\].
    FinalPosition,
    /// Cycles whose command missed its deadline.
    DeadlineMisses,
    /// Of those, the cycles whose tick itself woke after the deadline (the timer's).
    LateTickMisses,
    /// Runs of consecutive deadline misses.
    MissRuns,
    /// The longest run of consecutive deadline misses [cycles].
    LongestMissRun,
    /// Cycles in which a voltage was clipped.
    SaturatedCycles,
    /// Commands that arrived after their cycle.
    LateCommands,
    /// Rejected commands.
    RejectedCommands,
    /// Publishes that did not reach every subscriber.
    UndeliveredMessages,
    /// Commands from processes the run did not plan for.
    ForeignCommands,
    /// Cycles run.
    Cycles,
    /// A statistic of the round trip \[ns\].
    RoundTrip(RoundTripStat),
    /// 10-90 % rise time \[s\].
    RiseTime,
    /// Settling time into the band \[s\].
    SettlingTime,
    /// Overshoot \[% of the step\].
    Overshoot,
    /// Undershoot \[% of the step\].
    Undershoot,
    /// Largest |y - y_init| \[m or rad\].
    Peak,
    /// Time of the peak from the step \[s\].
    PeakTime,
    /// |reference - position| at the end of the window \[m or rad\].
    SteadyStateError,
    /// Largest |u_dq| applied to a drive \[V\].
    PeakVoltage,
    /// Largest measured |i_dq| of a drive \[A\].
    PeakCurrent,
}

/// Which round-trip statistic.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RoundTripStat {
    /// Median.
    P50,
    /// 90th percentile.
    P90,
    /// 99th percentile.
    P99,
    /// 99.9th percentile.
    P999,
    /// Maximum.
    Max,
    /// Mean.
    Mean,
}

/// Every metric: (name in the scenario, metric, unit, what it is per, source).
pub const METRICS: &[(&str, Metric, &str, Per, Source)] = &[
    (
        "max_tracking_error_m",
        Metric::MaxTrackingError,
        "m",
        Per::Axis,
        Source::Report,
    ),
    (
        "rms_tracking_error_m",
        Metric::RmsTrackingError,
        "m",
        Per::Axis,
        Source::Report,
    ),
    (
        "max_sync_error_mm",
        Metric::MaxSyncError,
        "mm",
        Per::Run,
        Source::Report,
    ),
    (
        "final_position_m",
        Metric::FinalPosition,
        "m",
        Per::Axis,
        Source::Report,
    ),
    (
        "deadline_misses",
        Metric::DeadlineMisses,
        "",
        Per::Run,
        Source::Report,
    ),
    (
        "late_tick_misses",
        Metric::LateTickMisses,
        "",
        Per::Run,
        Source::ReportOnly,
    ),
    (
        "miss_runs",
        Metric::MissRuns,
        "",
        Per::Run,
        Source::ReportOnly,
    ),
    (
        "longest_miss_run",
        Metric::LongestMissRun,
        "",
        Per::Run,
        Source::ReportOnly,
    ),
    (
        "saturated_cycles",
        Metric::SaturatedCycles,
        "",
        Per::Run,
        Source::Report,
    ),
    (
        "late_commands",
        Metric::LateCommands,
        "",
        Per::Run,
        Source::ReportOnly,
    ),
    (
        "rejected_commands",
        Metric::RejectedCommands,
        "",
        Per::Run,
        Source::ReportOnly,
    ),
    (
        "undelivered_messages",
        Metric::UndeliveredMessages,
        "",
        Per::Run,
        Source::ReportOnly,
    ),
    (
        "foreign_commands",
        Metric::ForeignCommands,
        "",
        Per::Run,
        Source::ReportOnly,
    ),
    ("cycles", Metric::Cycles, "", Per::Run, Source::ReportOnly),
    (
        "round_trip_p50_ns",
        Metric::RoundTrip(RoundTripStat::P50),
        "ns",
        Per::Run,
        Source::ReportOnly,
    ),
    (
        "round_trip_p90_ns",
        Metric::RoundTrip(RoundTripStat::P90),
        "ns",
        Per::Run,
        Source::ReportOnly,
    ),
    (
        "round_trip_p99_ns",
        Metric::RoundTrip(RoundTripStat::P99),
        "ns",
        Per::Run,
        Source::ReportOnly,
    ),
    (
        "round_trip_p999_ns",
        Metric::RoundTrip(RoundTripStat::P999),
        "ns",
        Per::Run,
        Source::ReportOnly,
    ),
    (
        "round_trip_max_ns",
        Metric::RoundTrip(RoundTripStat::Max),
        "ns",
        Per::Run,
        Source::ReportOnly,
    ),
    (
        "round_trip_mean_ns",
        Metric::RoundTrip(RoundTripStat::Mean),
        "ns",
        Per::Run,
        Source::ReportOnly,
    ),
    (
        "rise_time_s",
        Metric::RiseTime,
        "s",
        Per::Axis,
        Source::Recording,
    ),
    (
        "settling_time_s",
        Metric::SettlingTime,
        "s",
        Per::Axis,
        Source::Recording,
    ),
    (
        "overshoot_percent",
        Metric::Overshoot,
        "%",
        Per::Axis,
        Source::Recording,
    ),
    (
        "undershoot_percent",
        Metric::Undershoot,
        "%",
        Per::Axis,
        Source::Recording,
    ),
    ("peak_m", Metric::Peak, "m", Per::Axis, Source::Recording),
    (
        "peak_time_s",
        Metric::PeakTime,
        "s",
        Per::Axis,
        Source::Recording,
    ),
    (
        "steady_state_error_m",
        Metric::SteadyStateError,
        "m",
        Per::Axis,
        Source::Recording,
    ),
    (
        "peak_voltage_v",
        Metric::PeakVoltage,
        "V",
        Per::Drive,
        Source::Recording,
    ),
    (
        "peak_current_a",
        Metric::PeakCurrent,
        "A",
        Per::Drive,
        Source::Recording,
    ),
];

/// The name of the fault "metric": `metric = "fault"` with `contains = "..."`.
pub const FAULT_METRIC: &str = "fault";

impl Metric {
    fn entry(self) -> &'static (&'static str, Metric, &'static str, Per, Source) {
        METRICS
            .iter()
            .find(|entry| entry.1 == self)
            .expect("every metric is in METRICS")
    }

    /// Its name in a scenario.
    pub fn name(self) -> &'static str {
        self.entry().0
    }

    /// Its unit ("" for counts).
    pub fn unit(self) -> &'static str {
        self.entry().2
    }

    /// What it is measured on.
    pub fn per(self) -> Per {
        self.entry().3
    }

    /// Where it comes from.
    pub fn source(self) -> Source {
        self.entry().4
    }

    /// Whether it is a step-response characteristic.
    pub fn is_step(self) -> bool {
        matches!(
            self,
            Self::RiseTime
                | Self::SettlingTime
                | Self::Overshoot
                | Self::Undershoot
                | Self::Peak
                | Self::PeakTime
                | Self::SteadyStateError
        )
    }
}

/// A comparison of the measured value with the limit.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Op {
    /// measured < limit.
    Lt,
    /// measured <= limit.
    Le,
    /// measured > limit.
    Gt,
    /// measured >= limit.
    Ge,
    /// measured == limit (exactly: for counts).
    Eq,
    /// measured != limit.
    Ne,
}

impl Op {
    /// The operators as written, in order.
    pub const ALL: [(&'static str, Op); 6] = [
        ("<", Op::Lt),
        ("<=", Op::Le),
        (">", Op::Gt),
        (">=", Op::Ge),
        ("==", Op::Eq),
        ("!=", Op::Ne),
    ];

    /// As written in a scenario.
    pub fn symbol(self) -> &'static str {
        Self::ALL
            .iter()
            .find(|(_, op)| *op == self)
            .map_or("?", |(s, _)| s)
    }

    /// Whether `measured op limit` holds (never for NaN).
    pub fn holds(self, measured: f64, limit: f64) -> bool {
        match self {
            Self::Lt => measured < limit,
            Self::Le => measured <= limit,
            Self::Gt => measured > limit,
            Self::Ge => measured >= limit,
            Self::Eq => measured == limit,
            Self::Ne => !measured.is_nan() && measured != limit,
        }
    }

    /// How far `measured` is from failing (larger is safer), to pick the worst of several
    /// axes.
    pub fn margin(self, measured: f64, limit: f64) -> f64 {
        match self {
            Self::Lt | Self::Le => limit - measured,
            Self::Gt | Self::Ge => measured - limit,
            Self::Eq => -(measured - limit).abs(),
            Self::Ne => (measured - limit).abs(),
        }
    }
}

/// Which part of the run an expectation looks at.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Window {
    /// First simulated time included \[s\].
    pub start_s: f64,
    /// First simulated time excluded \[s\].
    pub end_s: f64,
}

impl Window {
    /// Whether simulated time `t_s` is inside.
    pub fn contains(&self, t_s: f64) -> bool {
        t_s >= self.start_s && t_s < self.end_s
    }
}

/// What the step characteristics are measured against.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum FinalValue {
    /// The response's last value in the window (`step_info`'s and `stepinfo`'s default for
    /// response data).
    #[default]
    Response,
    /// The reference's last value in the window: a response that stops short of it has no
    /// rise time if it stays below 90 %, and its overshoot is relative to the target.
    Reference,
}

/// A numeric expectation: `metric[target] op limit`.
#[derive(Debug, Clone, PartialEq)]
pub struct NumericCheck {
    /// The metric.
    pub metric: Metric,
    /// The axis or drive index; every one if `None`.
    pub target: Option<usize>,
    /// The comparison.
    pub op: Op,
    /// The limit, in the metric's unit.
    pub limit: f64,
    /// The part of the run; the whole run if `None`.
    pub window: Option<Window>,
    /// Settling band and rise limits (step metrics).
    pub step: StepOptions,
    /// The final value of the step metrics.
    pub final_value: FinalValue,
}

/// What one `[[expect]]` entry requires.
#[derive(Debug, Clone, PartialEq)]
pub enum Check {
    /// A metric compared with a limit.
    Numeric(NumericCheck),
    /// The run ends with a fault whose message contains this text (any fault if empty).
    Fault {
        /// The text.
        contains: String,
    },
}

/// One `[[expect]]` entry, validated.
#[derive(Debug, Clone, PartialEq)]
pub struct Expectation {
    /// Its index among the scenario's `[[expect]]` entries.
    pub index: usize,
    /// What the table and the JUnit file call it (`name`, or the entry written out).
    pub label: String,
    /// What it requires.
    pub check: Check,
}

impl Expectation {
    /// Whether checking it needs a recording of the run.
    pub fn needs_recording(&self) -> bool {
        match &self.check {
            Check::Numeric(n) => n.window.is_some() || n.metric.source() == Source::Recording,
            Check::Fault { .. } => false,
        }
    }
}

/// Channel names of the scenario's plant, to resolve `axis` and `drive`.
#[derive(Debug, Clone, PartialEq)]
pub struct Channels {
    /// Encoder axis names with unit suffix (`y1_m`).
    pub axes: Vec<String>,
    /// Number of drives.
    pub n_drives: usize,
    /// The synchronized pair of axes, if the plant has one.
    pub sync_pair: Option<(usize, usize)>,
}

impl Channels {
    /// The axis name without its unit suffix (`y1_m` -> `y1`).
    pub fn short_axis(&self, idx: usize) -> &str {
        let name = self.axes.get(idx).map_or("?", String::as_str);
        name.strip_suffix("_m")
            .or_else(|| name.strip_suffix("_rad"))
            .unwrap_or(name)
    }

    /// How a target of `per` is called in messages: `y1`, `drive 0`, or nothing.
    pub fn target_name(&self, per: Per, idx: usize) -> String {
        match per {
            Per::Axis => self.short_axis(idx).to_string(),
            Per::Drive => format!("drive {idx}"),
            Per::Run => String::new(),
        }
    }
}

/// An `[[expect]]` entry that cannot be checked, naming the entry and the field.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{origin}: expect[{index}].{field} {message}")]
pub struct ExpectError {
    /// The scenario file.
    pub origin: String,
    /// Index of the entry.
    pub index: usize,
    /// The field.
    pub field: String,
    /// What is wrong.
    pub message: String,
}

const FIELDS: &[&str] = &[
    "metric",
    "axis",
    "drive",
    "op",
    "limit",
    "window_s",
    "settling_band",
    "rise_limits",
    "final",
    "contains",
    "name",
];

/// Validates every `[[expect]]` entry of `scenario` against its plant's `channels`.
pub fn parse_expectations(
    scenario: &Scenario,
    channels: &Channels,
    origin: &str,
) -> Result<Vec<Expectation>, ExpectError> {
    scenario
        .expectations
        .iter()
        .enumerate()
        .map(|(index, table)| parse_one(table, index, scenario, channels, origin))
        .collect()
}

fn number(value: &toml::Value) -> Option<f64> {
    value
        .as_float()
        .or_else(|| value.as_integer().map(|i| i as f64))
}

fn pair(value: &toml::Value) -> Option<(f64, f64)> {
    match value.as_array().map(Vec::as_slice) {
        Some([a, b]) => Some((number(a)?, number(b)?)),
        _ => None,
    }
}

fn parse_one(
    table: &toml::Table,
    index: usize,
    scenario: &Scenario,
    channels: &Channels,
    origin: &str,
) -> Result<Expectation, ExpectError> {
    let error = |field: &str, message: String| ExpectError {
        origin: origin.to_string(),
        index,
        field: field.to_string(),
        message,
    };
    if let Some(unknown) = table.keys().find(|k| !FIELDS.contains(&k.as_str())) {
        return Err(error(
            unknown,
            format!(
                "is not a field of an expectation (fields: {})",
                FIELDS.join(", ")
            ),
        ));
    }
    let text = |field: &str| -> Result<Option<&str>, ExpectError> {
        match table.get(field) {
            None => Ok(None),
            Some(v) => v
                .as_str()
                .map(Some)
                .ok_or_else(|| error(field, format!("must be a string (got {v})"))),
        }
    };
    let name = text("name")?.map(str::to_string);
    let metric_name = text("metric")?
        .ok_or_else(|| error("metric", "is missing".to_string()))?
        .to_string();
    if metric_name == FAULT_METRIC {
        if let Some(other) = table
            .keys()
            .find(|k| !["metric", "contains", "name"].contains(&k.as_str()))
        {
            return Err(error(
                other,
                "does not apply to metric = \"fault\" (it takes `contains` only)".to_string(),
            ));
        }
        let contains = text("contains")?.unwrap_or_default().to_string();
        let label = name.unwrap_or_else(|| {
            if contains.is_empty() {
                "fault (any)".to_string()
            } else {
                format!("fault contains {contains:?}")
            }
        });
        return Ok(Expectation {
            index,
            label,
            check: Check::Fault { contains },
        });
    }
    let Some(&(_, metric, _, per, source)) = METRICS.iter().find(|m| m.0 == metric_name) else {
        let names: Vec<&str> = METRICS.iter().map(|m| m.0).collect();
        return Err(error(
            "metric",
            format!(
                "{metric_name:?} is not a metric (metrics: {}, {FAULT_METRIC})",
                names.join(", ")
            ),
        ));
    };
    if table.contains_key("contains") {
        return Err(error(
            "contains",
            "is for metric = \"fault\" only".to_string(),
        ));
    }
    let target = match per {
        Per::Axis => {
            if table.contains_key("drive") {
                return Err(error(
                    "drive",
                    format!("does not apply to {metric_name} (it is per axis: use `axis`)"),
                ));
            }
            match text("axis")? {
                None => None,
                Some(axis) => {
                    let found = (0..channels.axes.len())
                        .find(|&i| channels.axes[i] == axis || channels.short_axis(i) == axis);
                    let names: Vec<&str> = (0..channels.axes.len())
                        .map(|i| channels.short_axis(i))
                        .collect();
                    Some(found.ok_or_else(|| {
                        error(
                            "axis",
                            format!(
                                "{axis:?} is not an axis of {} (axes: {})",
                                scenario.plant.model,
                                names.join(", ")
                            ),
                        )
                    })?)
                }
            }
        }
        Per::Drive => {
            if table.contains_key("axis") {
                return Err(error(
                    "axis",
                    format!("does not apply to {metric_name} (it is per drive: use `drive`)"),
                ));
            }
            match table.get("drive") {
                None => None,
                Some(v) => {
                    let drive = v.as_integer().filter(|d| *d >= 0).map(|d| d as usize);
                    match drive {
                        Some(d) if d < channels.n_drives => Some(d),
                        _ => {
                            return Err(error(
                                "drive",
                                format!(
                                    "must be a drive index 0..{} of {} (got {v})",
                                    channels.n_drives, scenario.plant.model
                                ),
                            ))
                        }
                    }
                }
            }
        }
        Per::Run => {
            if let Some(field) = ["axis", "drive"].iter().find(|f| table.contains_key(**f)) {
                return Err(error(
                    field,
                    format!("does not apply to {metric_name} (a value of the whole run)"),
                ));
            }
            None
        }
    };
    if metric == Metric::MaxSyncError && channels.sync_pair.is_none() {
        return Err(error(
            "metric",
            format!(
                "max_sync_error_mm: the {} plant has no pair of synchronized drives",
                scenario.plant.model
            ),
        ));
    }
    let op_text = text("op")?.ok_or_else(|| error("op", "is missing".to_string()))?;
    let op = Op::ALL
        .iter()
        .find(|(s, _)| *s == op_text)
        .map(|(_, op)| *op)
        .ok_or_else(|| {
            let ops: Vec<&str> = Op::ALL.iter().map(|(s, _)| *s).collect();
            error(
                "op",
                format!("{op_text:?} is not a comparison ({})", ops.join(", ")),
            )
        })?;
    let limit = match table.get("limit") {
        None => return Err(error("limit", "is missing".to_string())),
        Some(v) => number(v)
            .filter(|l| l.is_finite())
            .ok_or_else(|| error("limit", format!("must be a finite number (got {v})")))?,
    };
    let window = match table.get("window_s") {
        None => None,
        Some(v) => {
            let duration_s = scenario.run.duration_s;
            let bad = |why: &str| {
                error(
                    "window_s",
                    format!(
                        "must be [start, end] in simulated seconds with 0 <= start < end <= \
                         run.duration_s ({duration_s} s){why} (got {v})"
                    ),
                )
            };
            if source == Source::ReportOnly {
                return Err(error(
                    "window_s",
                    format!("does not apply to {metric_name}: a whole-run value of the report"),
                ));
            }
            let (start_s, end_s) = pair(v).ok_or_else(|| bad(""))?;
            if !(start_s.is_finite() && end_s.is_finite()) || start_s < 0.0 || end_s <= start_s {
                return Err(bad(""));
            }
            // The window's end may be the run's end give or take rounding of the cycles.
            if end_s > duration_s * (1.0 + 1e-9) {
                return Err(bad(": it ends after the run"));
            }
            Some(Window { start_s, end_s })
        }
    };
    let step_only = |field: &str| -> Result<(), ExpectError> {
        if table.contains_key(field) && !metric.is_step() {
            Err(error(
                field,
                format!("is for the step-response metrics, not {metric_name}"),
            ))
        } else {
            Ok(())
        }
    };
    let mut step = StepOptions::default();
    step_only("settling_band")?;
    if let Some(v) = table.get("settling_band") {
        step.settling_band = number(v).filter(|b| *b > 0.0 && *b < 1.0).ok_or_else(|| {
            error(
                "settling_band",
                format!("must be a fraction in (0, 1) (got {v})"),
            )
        })?;
    }
    step_only("rise_limits")?;
    if let Some(v) = table.get("rise_limits") {
        step.rise_limits = pair(v)
            .filter(|(lo, hi)| *lo >= 0.0 && lo < hi && *hi <= 1.0)
            .ok_or_else(|| {
                error(
                    "rise_limits",
                    format!("must be [low, high] with 0 <= low < high <= 1 (got {v})"),
                )
            })?;
    }
    step_only("final")?;
    let final_value = match text("final")? {
        None | Some("response") => FinalValue::Response,
        Some("reference") => FinalValue::Reference,
        Some(other) => {
            return Err(error(
                "final",
                format!("{other:?} must be \"response\" or \"reference\""),
            ))
        }
    };
    let label = name.unwrap_or_else(|| {
        let mut label = metric_name.clone();
        if let Some(t) = target {
            label.push_str(&format!("[{}]", channels.target_name(per, t)));
        }
        label.push_str(&format!(" {} {}", op.symbol(), format_number(limit)));
        if let Some(w) = window {
            label.push_str(&format!(
                " in [{}, {}) s",
                format_number(w.start_s),
                format_number(w.end_s)
            ));
        }
        label
    });
    Ok(Expectation {
        index,
        label,
        check: Check::Numeric(NumericCheck {
            metric,
            target,
            op,
            limit,
            window,
            step,
            final_value,
        }),
    })
}

/// A number as short as it can be written exactly enough to read: four significant digits,
/// scientific below 1e-3 and from 1e6 on.
pub fn format_number(value: f64) -> String {
    if value == 0.0 || !value.is_finite() {
        return format!("{value}");
    }
    if value.fract() == 0.0 && value.abs() < 1e6 {
        return format!("{value:.0}");
    }
    let magnitude = value.abs();
    if !(1e-3..1e6).contains(&magnitude) {
        let text = format!("{value:.3e}");
        // 1.200e-4 -> 1.2e-4
        match text.split_once('e') {
            Some((mantissa, exp)) if mantissa.contains('.') => {
                format!(
                    "{}e{exp}",
                    mantissa.trim_end_matches('0').trim_end_matches('.')
                )
            }
            _ => text,
        }
    } else {
        let digits = (3 - magnitude.log10().floor() as i32).max(0) as usize;
        let text = format!("{value:.digits$}");
        if text.contains('.') {
            text.trim_end_matches('0').trim_end_matches('.').to_string()
        } else {
            text
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn channels() -> Channels {
        Channels {
            axes: vec!["y1_m".into(), "y2_m".into()],
            n_drives: 2,
            sync_pair: Some((0, 1)),
        }
    }

    fn parse(entries: &str) -> Result<Vec<Expectation>, ExpectError> {
        let text = format!("{}\n{entries}", runtime::scenario::DEFAULT_SCENARIO_TOML);
        let scenario = Scenario::parse(&text, "t.toml").unwrap();
        parse_expectations(&scenario, &channels(), "t.toml")
    }

    #[test]
    fn a_full_entry_is_read_with_its_axis_window_and_step_options() {
        let e = parse(
            "[[expect]]\nmetric = \"settling_time_s\"\naxis = \"y2\"\nop = \"<\"\nlimit = 0.3\n\
             window_s = [1, 2.0]\nsettling_band = 0.05\nfinal = \"reference\"\n",
        )
        .unwrap();
        let Check::Numeric(n) = &e[0].check else {
            panic!("{e:?}")
        };
        assert_eq!(n.metric, Metric::SettlingTime);
        assert_eq!(n.target, Some(1));
        assert_eq!(n.op, Op::Lt);
        assert_eq!(
            n.window,
            Some(Window {
                start_s: 1.0,
                end_s: 2.0
            })
        );
        assert_eq!(n.step.settling_band, 0.05);
        assert_eq!(n.final_value, FinalValue::Reference);
        assert_eq!(e[0].label, "settling_time_s[y2] < 0.3 in [1, 2) s");
        assert!(e[0].needs_recording());
    }

    #[test]
    fn bad_metric_axis_window_or_op_is_an_error_naming_the_field() {
        let cases = [
            (
                "metric = \"overshot_percent\"\nop = \"<\"\nlimit = 1",
                "expect[0].metric",
                "overshoot_percent",
            ),
            (
                "metric = \"rise_time_s\"\naxis = \"x\"\nop = \"<\"\nlimit = 1",
                "expect[0].axis",
                "axes: y1, y2",
            ),
            (
                "metric = \"rise_time_s\"\nop = \"<\"\nlimit = 1\nwindow_s = [2, 1]",
                "expect[0].window_s",
                "start < end",
            ),
            (
                "metric = \"rise_time_s\"\nop = \"<\"\nlimit = 1\nwindow_s = [0, 9]",
                "expect[0].window_s",
                "ends after the run",
            ),
            (
                "metric = \"rejected_commands\"\nop = \"==\"\nlimit = 0\nwindow_s = [0, 1]",
                "expect[0].window_s",
                "whole-run",
            ),
            (
                "metric = \"rise_time_s\"\nop = \"=<\"\nlimit = 1",
                "expect[0].op",
                "<=",
            ),
            (
                "metric = \"rise_time_s\"\nop = \"<\"",
                "expect[0].limit",
                "missing",
            ),
            (
                "metric = \"deadline_misses\"\naxis = \"y1\"\nop = \"==\"\nlimit = 0",
                "expect[0].axis",
                "whole run",
            ),
            (
                "metric = \"peak_voltage_v\"\ndrive = 2\nop = \"<\"\nlimit = 1",
                "expect[0].drive",
                "0..2",
            ),
            (
                "metric = \"max_tracking_error_m\"\nop = \"<\"\nlimit = 1\nsettling_band = 0.1",
                "expect[0].settling_band",
                "step-response",
            ),
            (
                "metric = \"fault\"\nop = \"==\"",
                "expect[0].op",
                "contains",
            ),
            (
                "metric = \"cycles\"\nop = \"==\"\nlimit = 1\nlimt = 2",
                "expect[0].limt",
                "not a field",
            ),
        ];
        for (entry, field, hint) in cases {
            let err = parse(&format!("[[expect]]\n{entry}\n"))
                .unwrap_err()
                .to_string();
            assert!(err.starts_with("t.toml: "), "{err}");
            assert!(err.contains(field), "{field} not in: {err}");
            assert!(err.contains(hint), "{hint} not in: {err}");
        }
    }

    #[test]
    fn the_sync_error_needs_a_plant_with_a_synchronized_pair() {
        let text = format!(
            "{}\n[[expect]]\nmetric = \"max_sync_error_mm\"\nop = \"<\"\nlimit = 1\n",
            runtime::scenario::DEFAULT_SCENARIO_TOML
        );
        let scenario = Scenario::parse(&text, "s.toml").unwrap();
        let no_pair = Channels {
            sync_pair: None,
            ..channels()
        };
        let err = parse_expectations(&scenario, &no_pair, "s.toml").unwrap_err();
        assert_eq!(err.field, "metric");
    }

    #[test]
    fn comparisons_never_hold_for_nan_and_the_worst_axis_has_the_smallest_margin() {
        for (_, op) in Op::ALL {
            assert!(!op.holds(f64::NAN, 1.0), "{op:?}");
        }
        assert!(Op::Le.holds(1.0, 1.0) && !Op::Lt.holds(1.0, 1.0));
        assert!(Op::Le.margin(0.9, 1.0) > Op::Le.margin(0.95, 1.0));
        assert!(Op::Ge.margin(0.9, 1.0) < Op::Ge.margin(0.95, 1.0));
    }

    #[test]
    fn numbers_are_written_short() {
        assert_eq!(format_number(0.00012), "1.2e-4");
        assert_eq!(format_number(0.7771), "0.7771");
        assert_eq!(format_number(15.0), "15");
        assert_eq!(format_number(123.456), "123.5");
        assert_eq!(format_number(2.5e7), "2.5e7");
    }
}
