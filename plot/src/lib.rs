//! Figures from a recording (`hil plot FILE.mcap -o DIR`, `hil run --plot DIR`): PNGs for a
//! motion-control engineer: reference and true position per axis, the synchronization error,
//! applied voltages, measured currents, the round-trip latency histogram and the tick
//! lateness over time.
//!
//! The recording is read once with the shared reader of `hil inspect`
//! ([`recording::reader::read_recording`]) into columns of `f64` (one per channel), so a
//! 1e6-cycle file costs a few hundred MB, not a tree of JSON values. Every trace is reduced to
//! at most four points per pixel column (first, min, max, last: the M4 envelope), so drawing
//! time does not grow with the recording and a one-cycle spike stays visible.
//!
//! Text is drawn with DejaVu Sans embedded in the binary (`plot/fonts/`, Bitstream Vera
//! license) through plotters' `ab_glyph` backend, so the build needs no system font
//! libraries. PNGs are encoded with the `png` crate.

#![deny(missing_docs)]

use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use plotters::coord::Shift;
use plotters::prelude::*;
use runtime::scenario::{Mode, Scenario};
use runtime::stats::LatencyHistogram;

use recording::format::{
    parse, LatencyRecord, SampleRecord, TelemetryRecord, TOPIC_LATENCY, TOPIC_SAMPLE,
    TOPIC_TELEMETRY,
};
use recording::reader::read_recording;

/// `hil plot` arguments.
#[derive(Debug, Clone, clap::Args)]
pub struct PlotArgs {
    /// Recording (MCAP) written by `hil record` or `hil run --record`.
    pub file: PathBuf,
    /// Directory for the PNGs (created if missing).
    #[arg(short = 'o', long = "out", value_name = "DIR")]
    pub out: PathBuf,
}

/// Width of every figure, in pixels.
pub const FIGURE_WIDTH_PX: u32 = 1200;
/// Height of every figure, in pixels.
pub const FIGURE_HEIGHT_PX: u32 = 800;

/// Font family name the embedded font is registered under; plotters' default text style
/// asks for it too.
const FONT: &str = "sans-serif";
static FONT_TTF: &[u8] = include_bytes!("../fonts/DejaVuSans.ttf");

/// Bins of the latency histogram (log-spaced).
const N_HISTOGRAM_BINS: usize = 80;

/// Trace colours per axis or drive (the matplotlib "tab10" colours: distinct, print well).
pub const TRACE_COLORS: [RGBColor; 6] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
];
/// Colour of the reference traces.
const REFERENCE_COLOR: RGBColor = RGBColor(0, 0, 0);

/// What was written and what was skipped, for one line per file.
#[derive(Debug, Default)]
pub struct PlotOutcome {
    /// The PNG files written, in order.
    pub written: Vec<PathBuf>,
    /// Figures not written: (file name, reason).
    pub skipped: Vec<(String, String)>,
    /// What the reader of the figures should know (e.g. generic channel names).
    pub notes: Vec<String>,
}

impl PlotOutcome {
    /// One line per file written or skipped, and one per note.
    pub fn lines(&self) -> Vec<String> {
        let mut lines: Vec<String> = self.notes.iter().map(|n| format!("note: {n}")).collect();
        lines.extend(
            self.written
                .iter()
                .map(|p| format!("wrote {}", p.display())),
        );
        lines.extend(
            self.skipped
                .iter()
                .map(|(name, why)| format!("skipped {name}: {why}")),
        );
        lines
    }
}

/// `hil plot`: writes the figures and prints one line per file; exit code 0.
pub fn main_with(args: &PlotArgs) -> anyhow::Result<i32> {
    let outcome = plot_recording(&args.file, &args.out, "-o/--out")?;
    for line in outcome.lines() {
        println!("plot: {line}");
    }
    Ok(0)
}

/// Creates `dir` if needed and checks that a file can be written in it; errors name `flag`.
/// Called before a run so that `hil run --plot` fails before it starts, not after.
pub fn prepare_output_dir(dir: &Path, flag: &str) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir)
        .with_context(|| format!("{flag} {}: cannot create the directory", dir.display()))?;
    let probe = dir.join(format!(".hil-plot-probe-{}", std::process::id()));
    std::fs::write(&probe, b"")
        .with_context(|| format!("{flag} {}: cannot write in the directory", dir.display()))?;
    let _ = std::fs::remove_file(&probe);
    Ok(())
}

/// Reads `file` and writes every figure into `out_dir`, created once the recording is known
/// to be usable; errors about the directory name `flag`.
pub fn plot_recording(file: &Path, out_dir: &Path, flag: &str) -> anyhow::Result<PlotOutcome> {
    register_font()?;
    let mut series = RunSeries::default();
    let extras = read_recording(file, |topic, log_time_ns, data| {
        series.on_message(topic, log_time_ns, data)
    })?;
    let missing: Vec<&str> = [
        (TOPIC_TELEMETRY, series.telemetry_time_s.len()),
        (TOPIC_SAMPLE, series.sample_time_s.len()),
        (TOPIC_LATENCY, series.latency_time_s.len()),
    ]
    .into_iter()
    .filter(|(_, n)| *n == 0)
    .map(|(topic, _)| topic)
    .collect();
    if !missing.is_empty() {
        bail!(
            "{}: no messages on {} (needed for the figures); is it a recording of `hil record`?",
            file.display(),
            missing.join(", ")
        );
    }
    let layout = ChannelLayout::from_scenario(extras.scenario.as_deref(), file, &series);
    prepare_output_dir(out_dir, flag)?;

    let mut outcome = PlotOutcome::default();
    if let Some(note) = &layout.note {
        outcome.notes.push(note.clone());
    }
    let figures = Figures {
        out_dir,
        flag,
        series: &series,
        layout: &layout,
    };
    figures.write(&mut outcome, "positions.png", &draw_positions)?;
    if layout.sync_pair.is_some() {
        figures.write(&mut outcome, "sync_error.png", &draw_sync_error)?;
    }
    figures.write(&mut outcome, "voltages.png", &draw_voltages)?;
    figures.write(&mut outcome, "currents.png", &draw_currents)?;
    figures.write(&mut outcome, "latency_hist.png", &draw_latency_histogram)?;
    figures.write(&mut outcome, "tick_lateness.png", &draw_tick_lateness)?;
    if layout.sync_pair.is_none() {
        outcome
            .skipped
            .push(("sync_error.png".to_string(), layout.no_sync_reason.clone()));
    }
    Ok(outcome)
}

/// Draws one figure on the whole image.
type DrawFigure =
    dyn Fn(&DrawingArea<BitMapBackend, Shift>, &RunSeries, &ChannelLayout) -> anyhow::Result<()>;

/// Where and from what the figures are drawn.
struct Figures<'a> {
    out_dir: &'a Path,
    flag: &'a str,
    series: &'a RunSeries,
    layout: &'a ChannelLayout,
}

impl Figures<'_> {
    fn write(
        &self,
        outcome: &mut PlotOutcome,
        name: &str,
        draw: &DrawFigure,
    ) -> anyhow::Result<()> {
        let path = self.out_dir.join(name);
        render_png(&path, &|root| draw(root, self.series, self.layout)).with_context(|| {
            format!(
                "{} {}: cannot write {name}",
                self.flag,
                self.out_dir.display()
            )
        })?;
        outcome.written.push(path);
        Ok(())
    }
}

fn register_font() -> anyhow::Result<()> {
    static REGISTERED: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    let ok = *REGISTERED
        .get_or_init(|| plotters::style::register_font(FONT, FontStyle::Normal, FONT_TTF).is_ok());
    if !ok {
        bail!("the embedded font plot/fonts/DejaVuSans.ttf cannot be loaded");
    }
    Ok(())
}

/// Draws a figure into an RGB buffer and writes it as PNG.
fn render_png(
    path: &Path,
    draw: &dyn Fn(&DrawingArea<BitMapBackend, Shift>) -> anyhow::Result<()>,
) -> anyhow::Result<()> {
    let (w, h) = (FIGURE_WIDTH_PX, FIGURE_HEIGHT_PX);
    let mut rgb = vec![0u8; w as usize * h as usize * 3];
    {
        let root = BitMapBackend::with_buffer(&mut rgb, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(plot_error)?;
        draw(&root)?;
        root.present().map_err(plot_error)?;
    }
    let file = std::fs::File::create(path)?;
    let mut encoder = png::Encoder::new(std::io::BufWriter::new(file), w, h);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    // Plots are mostly flat colour: adaptive filtering makes them several times smaller.
    encoder.set_compression(png::Compression::Best);
    encoder.set_adaptive_filter(png::AdaptiveFilterType::Adaptive);
    let mut writer = encoder.write_header()?;
    writer.write_image_data(&rgb)?;
    writer.finish()?;
    Ok(())
}

/// plotters' errors borrow nothing but are generic over the backend; one message for all.
fn plot_error<E: std::fmt::Display>(e: E) -> anyhow::Error {
    anyhow::anyhow!("drawing failed: {e}")
}

/// The recording as columns: one `Vec<f64>` per channel, indexed by message.
#[derive(Debug, Default)]
pub(crate) struct RunSeries {
    /// Simulated time of each `/telemetry` message [s].
    pub telemetry_time_s: Vec<f64>,
    /// True position per encoder channel [m or rad].
    pub position_m: Vec<Vec<f64>>,
    /// Reference per encoder channel [m or rad]; NaN where no controller tracks it.
    pub reference_m: Vec<Vec<f64>>,
    /// Applied d-axis voltage per drive [V].
    pub applied_ud_v: Vec<Vec<f64>>,
    /// Applied q-axis voltage per drive [V].
    pub applied_uq_v: Vec<Vec<f64>>,
    /// Simulated time of each `/sample` message [s].
    pub sample_time_s: Vec<f64>,
    /// Measured d-axis current per drive [A].
    pub current_d_a: Vec<Vec<f64>>,
    /// Measured q-axis current per drive [A].
    pub current_q_a: Vec<Vec<f64>>,
    /// Simulated time of each `/latency` message [s].
    pub latency_time_s: Vec<f64>,
    /// Round trip [us]; NaN where the cycle was not answered in time.
    pub round_trip_us: Vec<f64>,
    /// Tick lateness [us].
    pub tick_lateness_us: Vec<f64>,
}

/// Appends one row: `values[j]` to column `j`, NaN for columns the row does not have; a row
/// with more channels than seen so far adds columns that are NaN before it.
fn push_row(columns: &mut Vec<Vec<f64>>, n_rows_before: usize, values: &[f64]) {
    while columns.len() < values.len() {
        columns.push(vec![f64::NAN; n_rows_before]);
    }
    for (idx, column) in columns.iter_mut().enumerate() {
        column.push(values.get(idx).copied().unwrap_or(f64::NAN));
    }
}

fn us(ns: i64) -> f64 {
    ns as f64 * 1e-3
}

impl RunSeries {
    /// Takes one message of the recording; other topics are ignored.
    pub fn on_message(&mut self, topic: &str, log_time_ns: u64, data: &[u8]) -> anyhow::Result<()> {
        let time_s = log_time_ns as f64 * 1e-9;
        match topic {
            TOPIC_TELEMETRY => {
                let t: TelemetryRecord = parse(topic, data)?;
                let n = self.telemetry_time_s.len();
                push_row(&mut self.position_m, n, &t.position_m);
                push_row(&mut self.reference_m, n, &t.reference_m);
                push_row(&mut self.applied_ud_v, n, &t.applied_ud_v);
                push_row(&mut self.applied_uq_v, n, &t.applied_uq_v);
                self.telemetry_time_s.push(time_s);
            }
            TOPIC_SAMPLE => {
                let s: SampleRecord = parse(topic, data)?;
                let n = self.sample_time_s.len();
                push_row(&mut self.current_d_a, n, &s.current_d_a);
                push_row(&mut self.current_q_a, n, &s.current_q_a);
                self.sample_time_s.push(time_s);
            }
            TOPIC_LATENCY => {
                let l: LatencyRecord = parse(topic, data)?;
                self.round_trip_us
                    .push(l.round_trip_ns.map_or(f64::NAN, us));
                self.tick_lateness_us.push(us(l.tick_lateness_ns));
                self.latency_time_s.push(time_s);
            }
            _ => {}
        }
        Ok(())
    }

    /// Synchronization error `position[a] - position[b]` per cycle [um].
    pub fn sync_error_um(&self, (a, b): (usize, usize)) -> Vec<f64> {
        match (self.position_m.get(a), self.position_m.get(b)) {
            (Some(ya), Some(yb)) => ya.iter().zip(yb).map(|(p, q)| (p - q) * 1e6).collect(),
            _ => Vec::new(),
        }
    }
}

/// Channel names and the synchronized pair, from the scenario stored in the recording.
struct ChannelLayout {
    /// Encoder channel names with unit suffix (`y1_m`, `theta_x_rad`).
    encoder_names: Vec<String>,
    /// Encoder channels whose difference is the synchronization error.
    sync_pair: Option<(usize, usize)>,
    /// Why there is no sync error figure.
    no_sync_reason: String,
    /// Plant model name, if known.
    model: Option<String>,
    /// Run mode, if known.
    mode: Option<Mode>,
    /// Why the names are generic, if they are.
    note: Option<String>,
}

impl ChannelLayout {
    fn from_scenario(text: Option<&str>, file: &Path, series: &RunSeries) -> Self {
        let generic = |note: String| ChannelLayout {
            encoder_names: (0..series.position_m.len())
                .map(|idx| format!("encoder{}_m", idx + 1))
                .collect(),
            sync_pair: None,
            no_sync_reason: note.clone(),
            model: None,
            mode: None,
            note: Some(note),
        };
        let Some(text) = text else {
            return generic(
                "no scenario stored in the recording: generic channel names, and which \
                 encoders are synchronized is unknown"
                    .to_string(),
            );
        };
        let origin = format!("scenario stored in {}", file.display());
        let scenario = match Scenario::parse(text, &origin) {
            Ok(s) => s,
            Err(e) => return generic(runtime::describe_error(&e)),
        };
        let plant = match plant_server::server::build_plant(&scenario) {
            Ok(p) => p,
            Err(e) => return generic(format!("{origin}: {}", runtime::describe_error(&e))),
        };
        let info = plant.info();
        ChannelLayout {
            encoder_names: info.encoder_names.iter().map(|n| n.to_string()).collect(),
            sync_pair: info.sync_pair,
            no_sync_reason: format!(
                "the {} plant has no pair of synchronized drives",
                info.model
            ),
            model: Some(info.model.to_string()),
            mode: Some(scenario.run.mode),
            note: None,
        }
    }

    fn name(&self, idx: usize) -> String {
        self.encoder_names
            .get(idx)
            .cloned()
            .unwrap_or_else(|| format!("encoder{}_m", idx + 1))
    }
}

/// How to show a position channel: axis name, unit label and factor from SI.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct DisplayUnit {
    /// Channel name without the unit suffix (`y1`).
    pub axis: String,
    /// Unit shown (`mm`, `µm`, `mrad`, `µrad`).
    pub unit: String,
    /// Multiply the SI value by this.
    pub scale: f64,
}

/// mm (mrad) for motions of a millimetre (milliradian) or more, µm (µrad) below.
pub(crate) fn display_unit(channel_name: &str, max_abs_si: f64) -> DisplayUnit {
    let (axis, base) = if let Some(axis) = channel_name.strip_suffix("_rad") {
        (axis, "rad")
    } else if let Some(axis) = channel_name.strip_suffix("_m") {
        (axis, "m")
    } else {
        return DisplayUnit {
            axis: channel_name.to_string(),
            unit: "SI".to_string(),
            scale: 1.0,
        };
    };
    let (prefix, scale) = if max_abs_si < 1e-3 {
        ("µ", 1e6)
    } else {
        ("m", 1e3)
    };
    DisplayUnit {
        axis: axis.to_string(),
        unit: format!("{prefix}{base}"),
        scale,
    }
}

/// Reduces a trace to at most four points per pixel column (M4: the first, minimum, maximum
/// and last sample of each column, in time order), so a plot of any length keeps its exact
/// envelope, spikes of a single sample included. Columns split `[t_min, t_max]` evenly.
/// Non-finite values break the line: the result is a list of polylines.
pub(crate) fn envelope(
    time_s: &[f64],
    values: &[f64],
    (t_min, t_max): (f64, f64),
    n_columns: usize,
) -> Vec<Vec<(f64, f64)>> {
    let n_columns = n_columns.max(1);
    let span = t_max - t_min;
    let column_of = |t: f64| -> usize {
        if span > 0.0 {
            (((t - t_min) / span) * n_columns as f64).clamp(0.0, (n_columns - 1) as f64) as usize
        } else {
            0
        }
    };
    let mut lines: Vec<Vec<(f64, f64)>> = Vec::new();
    let mut line: Vec<(f64, f64)> = Vec::new();
    // The open column: its number and the indices of first, min, max, last.
    let mut bucket: Option<(usize, [usize; 4])> = None;
    let flush = |bucket: &mut Option<(usize, [usize; 4])>, line: &mut Vec<(f64, f64)>| {
        if let Some((_, mut idx)) = bucket.take() {
            idx.sort_unstable();
            let mut previous = usize::MAX;
            for i in idx {
                if i != previous {
                    line.push((time_s[i], values[i]));
                    previous = i;
                }
            }
        }
    };
    for (i, (&t, &v)) in time_s.iter().zip(values).enumerate() {
        if !v.is_finite() || !t.is_finite() {
            flush(&mut bucket, &mut line);
            if !line.is_empty() {
                lines.push(std::mem::take(&mut line));
            }
            continue;
        }
        let column = column_of(t);
        match &mut bucket {
            Some((open, idx)) if *open == column => {
                if v < values[idx[1]] {
                    idx[1] = i;
                }
                if v > values[idx[2]] {
                    idx[2] = i;
                }
                idx[3] = i;
            }
            _ => {
                flush(&mut bucket, &mut line);
                bucket = Some((column, [i; 4]));
            }
        }
    }
    flush(&mut bucket, &mut line);
    if !line.is_empty() {
        lines.push(line);
    }
    lines
}

/// Finite minimum and maximum of `values`, if any.
fn finite_range(values: impl Iterator<Item = f64>) -> Option<(f64, f64)> {
    values
        .filter(|v| v.is_finite())
        .fold(None, |acc, v| match acc {
            None => Some((v, v)),
            Some((lo, hi)) => Some((lo.min(v), hi.max(v))),
        })
}

/// A y range with 5 % margins that is never empty.
fn padded((lo, hi): (f64, f64)) -> (f64, f64) {
    let span = hi - lo;
    let pad = if span > 0.0 {
        0.05 * span
    } else if lo != 0.0 {
        0.05 * lo.abs()
    } else {
        1.0
    };
    (lo - pad, hi + pad)
}

fn time_range(time_s: &[f64]) -> (f64, f64) {
    match finite_range(time_s.iter().copied()) {
        Some((lo, hi)) if hi > lo => (lo, hi),
        Some((lo, _)) => (lo, lo + 1e-3),
        None => (0.0, 1.0),
    }
}

/// One line on a time plot.
struct Trace<'a> {
    label: String,
    time_s: &'a [f64],
    values: &'a [f64],
    /// Display units per SI unit.
    scale: f64,
    color: RGBColor,
    dashed: bool,
}

fn text(size: u32) -> TextStyle<'static> {
    (FONT, size).into_font().into()
}

/// Draws traces against simulated time in one panel, with legend.
fn draw_time_panel(
    area: &DrawingArea<BitMapBackend, Shift>,
    caption: &str,
    y_desc: &str,
    time_s: (f64, f64),
    traces: &[Trace],
) -> anyhow::Result<()> {
    let y_range = finite_range(
        traces
            .iter()
            .flat_map(|tr| tr.values.iter().map(move |v| v * tr.scale)),
    )
    .map(padded)
    .unwrap_or((-1.0, 1.0));
    let mut chart = ChartBuilder::on(area)
        .caption(caption, text(18))
        .margin(8)
        .x_label_area_size(40)
        .y_label_area_size(80)
        .build_cartesian_2d(time_s.0..time_s.1, y_range.0..y_range.1)
        .map_err(plot_error)?;
    chart
        .configure_mesh()
        .x_desc("time [s]")
        .y_desc(y_desc)
        .label_style(text(14))
        .axis_desc_style(text(15))
        .light_line_style(RGBColor(235, 235, 235))
        .draw()
        .map_err(plot_error)?;
    let n_columns = chart.plotting_area().dim_in_pixel().0 as usize;
    for trace in traces {
        let lines = envelope(trace.time_s, trace.values, time_s, n_columns);
        // plotters joins wide strokes with miters, which shoot far out of the chart at the
        // acute angles of a dense envelope: dense traces are drawn 1 px wide.
        let n_points: usize = lines.iter().map(Vec::len).sum();
        let width = if trace.dashed || n_points > n_columns {
            1
        } else {
            2
        };
        let style = trace.color.stroke_width(width);
        for (line_idx, line) in lines.into_iter().enumerate() {
            let points = line.into_iter().map(|(t, v)| (t, v * trace.scale));
            // A sample between two gaps is no line: a dot, so that it is not lost.
            let annotation = if points.len() == 1 {
                chart
                    .draw_series(points.map(|p| Circle::new(p, 1, trace.color.filled())))
                    .map_err(plot_error)?
            } else if trace.dashed {
                chart
                    .draw_series(DashedLineSeries::new(points, 6, 4, style))
                    .map_err(plot_error)?
            } else {
                chart
                    .draw_series(LineSeries::new(points, style))
                    .map_err(plot_error)?
            };
            if line_idx == 0 {
                let color = trace.color;
                let dashed = trace.dashed;
                annotation.label(trace.label.clone()).legend(move |(x, y)| {
                    let (w, gap) = if dashed { (1, 10) } else { (2, 0) };
                    EmptyElement::at((x, y))
                        + PathElement::new(vec![(0, 0), (7 + gap / 2, 0)], color.stroke_width(w))
                        + PathElement::new(vec![(7 + gap, 0), (24, 0)], color.stroke_width(w))
                });
            }
        }
    }
    chart
        .configure_series_labels()
        .label_font(text(14))
        .background_style(WHITE.mix(0.85))
        .border_style(RGBColor(120, 120, 120))
        .position(SeriesLabelPosition::UpperRight)
        .draw()
        .map_err(plot_error)?;
    Ok(())
}

/// The figure's title bar, returning the area below it.
fn titled<'a>(
    root: &DrawingArea<BitMapBackend<'a>, Shift>,
    title: &str,
) -> anyhow::Result<DrawingArea<BitMapBackend<'a>, Shift>> {
    root.titled(title, text(22)).map_err(plot_error)
}

fn draw_positions(
    root: &DrawingArea<BitMapBackend, Shift>,
    series: &RunSeries,
    layout: &ChannelLayout,
) -> anyhow::Result<()> {
    let model = layout.model.as_deref().unwrap_or("plant");
    let body = titled(
        root,
        &format!("Reference and true position per axis ({model})"),
    )?;
    let n_axes = series.position_m.len().max(1);
    let panels = body.split_evenly((n_axes, 1));
    let time = time_range(&series.telemetry_time_s);
    for (idx, (panel, position)) in panels.iter().zip(&series.position_m).enumerate() {
        let reference = &series.reference_m[idx];
        let max_abs = position
            .iter()
            .chain(reference)
            .filter(|v| v.is_finite())
            .fold(0.0f64, |m, v| m.max(v.abs()));
        let unit = display_unit(&layout.name(idx), max_abs);
        let color = TRACE_COLORS[idx % TRACE_COLORS.len()];
        // The reference first, so that the true position is drawn over it.
        let mut traces = Vec::new();
        let tracked = reference.iter().any(|v| v.is_finite());
        if tracked {
            traces.push(Trace {
                label: format!("{} reference", unit.axis),
                time_s: &series.telemetry_time_s,
                values: reference,
                scale: unit.scale,
                color: REFERENCE_COLOR,
                dashed: true,
            });
        }
        traces.push(Trace {
            label: format!("{} true", unit.axis),
            time_s: &series.telemetry_time_s,
            values: position,
            scale: unit.scale,
            color,
            dashed: false,
        });
        let caption = if tracked {
            unit.axis.clone()
        } else {
            format!("{} (no reference: not tracked)", unit.axis)
        };
        draw_time_panel(
            panel,
            &caption,
            &format!("{} [{}]", unit.axis, unit.unit),
            time,
            &traces,
        )?;
    }
    Ok(())
}

fn draw_sync_error(
    root: &DrawingArea<BitMapBackend, Shift>,
    series: &RunSeries,
    layout: &ChannelLayout,
) -> anyhow::Result<()> {
    let Some(pair) = layout.sync_pair else {
        bail!("the plant has no synchronized pair");
    };
    let a = display_unit(&layout.name(pair.0), 0.0).axis;
    let b = display_unit(&layout.name(pair.1), 0.0).axis;
    let error_um = series.sync_error_um(pair);
    let max_abs = error_um
        .iter()
        .filter(|v| v.is_finite())
        .fold(0.0f64, |m, v| m.max(v.abs()));
    let body = titled(
        root,
        &format!(
            "Synchronization error {a} − {b} (true positions), max |{a} − {b}| = {max_abs:.3} µm"
        ),
    )?;
    draw_time_panel(
        &body,
        "",
        &format!("{a} − {b} [µm]"),
        time_range(&series.telemetry_time_s),
        &[Trace {
            label: format!("{a} − {b}"),
            time_s: &series.telemetry_time_s,
            values: &error_um,
            scale: 1.0,
            color: TRACE_COLORS[3],
            dashed: false,
        }],
    )
}

/// Two panels (d above q), one trace per drive.
fn draw_dq(
    root: &DrawingArea<BitMapBackend, Shift>,
    title: &str,
    time_s: &[f64],
    (d, q): (&[Vec<f64>], &[Vec<f64>]),
    (d_desc, q_desc): (&str, &str),
) -> anyhow::Result<()> {
    let body = titled(root, title)?;
    let panels = body.split_evenly((2, 1));
    let time = time_range(time_s);
    for (panel, (columns, desc, axis)) in panels
        .iter()
        .zip([(d, d_desc, "d axis"), (q, q_desc, "q axis")])
    {
        let traces: Vec<Trace> = columns
            .iter()
            .enumerate()
            .map(|(drive_idx, values)| Trace {
                label: format!("drive {}", drive_idx + 1),
                time_s,
                values,
                scale: 1.0,
                color: TRACE_COLORS[drive_idx % TRACE_COLORS.len()],
                dashed: false,
            })
            .collect();
        draw_time_panel(panel, axis, desc, time, &traces)?;
    }
    Ok(())
}

fn draw_voltages(
    root: &DrawingArea<BitMapBackend, Shift>,
    series: &RunSeries,
    _layout: &ChannelLayout,
) -> anyhow::Result<()> {
    draw_dq(
        root,
        "Applied voltages per drive (after saturation)",
        &series.telemetry_time_s,
        (&series.applied_ud_v, &series.applied_uq_v),
        ("u_d [V]", "u_q [V]"),
    )
}

fn draw_currents(
    root: &DrawingArea<BitMapBackend, Shift>,
    series: &RunSeries,
    _layout: &ChannelLayout,
) -> anyhow::Result<()> {
    draw_dq(
        root,
        "Measured currents per drive (sensor noise included)",
        &series.sample_time_s,
        (&series.current_d_a, &series.current_q_a),
        ("i_d [A]", "i_q [A]"),
    )
}

/// Log-spaced histogram: bin edges from `lo` to `hi` (both > 0) and counts.
pub(crate) fn log_histogram(values: &[f64], n_bins: usize) -> Option<(Vec<f64>, Vec<u64>)> {
    let (lo, hi) = finite_range(values.iter().copied().filter(|v| *v > 0.0))?;
    let (lo, hi) = if hi > lo * 1.01 {
        (lo, hi)
    } else {
        (lo / 1.1, hi * 1.1)
    };
    let (log_lo, log_hi) = (lo.ln(), hi.ln());
    let width = (log_hi - log_lo) / n_bins as f64;
    let edges: Vec<f64> = (0..=n_bins)
        .map(|k| (log_lo + width * k as f64).exp())
        .collect();
    let mut counts = vec![0u64; n_bins];
    for &v in values.iter().filter(|v| v.is_finite() && **v > 0.0) {
        let bin = (((v.ln() - log_lo) / width) as usize).min(n_bins - 1);
        counts[bin] += 1;
    }
    Some((edges, counts))
}

fn format_us(v: f64) -> String {
    if v >= 10.0 {
        format!("{v:.0}")
    } else if v >= 1.0 {
        format!("{v:.1}")
    } else {
        format!("{v:.2}")
    }
}

fn draw_latency_histogram(
    root: &DrawingArea<BitMapBackend, Shift>,
    series: &RunSeries,
    _layout: &ChannelLayout,
) -> anyhow::Result<()> {
    let mut percentiles = LatencyHistogram::new();
    for v in series.round_trip_us.iter().filter(|v| v.is_finite()) {
        percentiles.record((v * 1e3).round() as i64);
    }
    let p = percentiles.summary();
    let n_unanswered = series.round_trip_us.len() as u64 - p.count;
    let title = format!(
        "Round trip (sample publish → command at the plant), {} cycles{}: p50 {} µs, p99 {} µs, max {} µs",
        p.count,
        if n_unanswered > 0 {
            format!(" ({n_unanswered} unanswered)")
        } else {
            String::new()
        },
        format_us(p.p50 as f64 * 1e-3),
        format_us(p.p99 as f64 * 1e-3),
        format_us(p.max as f64 * 1e-3),
    );
    let body = titled(root, &title)?;
    let Some((edges, counts)) = log_histogram(&series.round_trip_us, N_HISTOGRAM_BINS) else {
        body.draw(&Text::new(
            "no cycle was answered in time: nothing to show",
            (40, 40),
            text(18),
        ))
        .map_err(plot_error)?;
        return Ok(());
    };
    let max_count = counts.iter().copied().max().unwrap_or(1).max(1) as f64;
    let (x_lo, x_hi) = (edges[0], edges[edges.len() - 1]);
    // Bars start below 1 so that a bin of one cycle is visible on the log count axis.
    let floor = 0.7;
    let mut chart = ChartBuilder::on(&body)
        .margin(12)
        .x_label_area_size(45)
        .y_label_area_size(80)
        .build_cartesian_2d(
            (x_lo..x_hi).log_scale(),
            (floor..max_count * 2.0).log_scale(),
        )
        .map_err(plot_error)?;
    chart
        .configure_mesh()
        .x_desc("round trip [µs] (log scale)")
        .y_desc("cycles (log scale)")
        .x_label_formatter(&|v| format_us(*v))
        .y_label_formatter(&|v| format!("{v:.0}"))
        .label_style(text(14))
        .axis_desc_style(text(15))
        .light_line_style(RGBColor(235, 235, 235))
        .draw()
        .map_err(plot_error)?;
    let color = TRACE_COLORS[0];
    chart
        .draw_series(
            counts
                .iter()
                .enumerate()
                .filter(|(_, c)| **c > 0)
                .map(|(k, c)| {
                    Rectangle::new(
                        [(edges[k], floor), (edges[k + 1], *c as f64)],
                        color.filled(),
                    )
                }),
        )
        .map_err(plot_error)?
        .label("cycles per bin")
        .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 20, y + 5)], color.filled()));
    for (name, value_ns, marker) in [
        ("p50", p.p50, TRACE_COLORS[2]),
        ("p99", p.p99, TRACE_COLORS[3]),
    ] {
        let x = (value_ns as f64 * 1e-3).clamp(x_lo, x_hi);
        chart
            .draw_series(LineSeries::new(
                [(x, floor), (x, max_count * 2.0)],
                marker.stroke_width(2),
            ))
            .map_err(plot_error)?
            .label(format!("{name} = {} µs", format_us(value_ns as f64 * 1e-3)))
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 24, y)], marker.stroke_width(2))
            });
    }
    chart
        .configure_series_labels()
        .label_font(text(14))
        .background_style(WHITE.mix(0.85))
        .border_style(RGBColor(120, 120, 120))
        .position(SeriesLabelPosition::UpperRight)
        .draw()
        .map_err(plot_error)?;
    Ok(())
}

fn draw_tick_lateness(
    root: &DrawingArea<BitMapBackend, Shift>,
    series: &RunSeries,
    layout: &ChannelLayout,
) -> anyhow::Result<()> {
    let mode = layout.mode;
    let all_zero = series.tick_lateness_us.iter().all(|v| *v == 0.0);
    let title = match (all_zero, mode) {
        (true, Some(Mode::Lockstep)) => {
            "Tick lateness: all zero (lockstep: cycles are not paced by the wall clock)".to_string()
        }
        (true, _) => "Tick lateness: all zero".to_string(),
        (false, _) => {
            let max = series
                .tick_lateness_us
                .iter()
                .fold(f64::NEG_INFINITY, |m, v| m.max(*v));
            format!(
                "Tick lateness (cycle start − due time), max {} µs",
                format_us(max)
            )
        }
    };
    let body = titled(root, &title)?;
    let panels = body.split_evenly((2, 1));
    let time = time_range(&series.latency_time_s);
    draw_time_panel(
        &panels[0],
        "tick lateness over time",
        "lateness [µs]",
        time,
        &[Trace {
            label: "tick lateness".to_string(),
            time_s: &series.latency_time_s,
            values: &series.tick_lateness_us,
            scale: 1.0,
            color: TRACE_COLORS[0],
            dashed: false,
        }],
    )?;
    draw_time_panel(
        &panels[1],
        "round trip over time (gaps: not answered in time)",
        "round trip [µs]",
        time,
        &[Trace {
            label: "round trip".to_string(),
            time_s: &series.latency_time_s,
            values: &series.round_trip_us,
            scale: 1.0,
            color: TRACE_COLORS[1],
            dashed: false,
        }],
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn envelope_keeps_a_one_sample_spike_among_a_million_samples() {
        let n = 1_000_000;
        let time_s: Vec<f64> = (0..n).map(|i| i as f64 * 1e-4).collect();
        let mut values = vec![0.0; n];
        values[543_210] = 1.0;
        values[12_345] = -2.0;
        let lines = envelope(&time_s, &values, time_range(&time_s), 1000);
        assert_eq!(lines.len(), 1);
        let points = &lines[0];
        assert!(points.len() <= 4 * 1000, "{} points", points.len());
        assert!(points.contains(&(time_s[543_210], 1.0)), "spike lost");
        assert!(
            points.contains(&(time_s[12_345], -2.0)),
            "negative spike lost"
        );
        // In time order, from the first to the last sample.
        assert!(points.windows(2).all(|w| w[0].0 <= w[1].0));
        assert_eq!(points[0], (0.0, 0.0));
        assert_eq!(*points.last().unwrap(), (time_s[n - 1], 0.0));
    }

    #[test]
    fn envelope_of_a_short_trace_is_the_trace_and_nan_breaks_the_line() {
        let time_s = [0.0, 1.0, 2.0, 3.0, 4.0];
        let values = [1.0, 2.0, f64::NAN, 4.0, 5.0];
        let lines = envelope(&time_s, &values, (0.0, 4.0), 800);
        assert_eq!(
            lines,
            vec![vec![(0.0, 1.0), (1.0, 2.0)], vec![(3.0, 4.0), (4.0, 5.0)]]
        );
        assert!(envelope(&time_s, &[f64::NAN; 5], (0.0, 4.0), 800).is_empty());
    }

    #[test]
    fn envelope_column_holds_first_min_max_last_in_time_order() {
        // One column: first 0, max 9 at index 1, min -3 at index 2, last 1.
        let time_s = [0.0, 0.1, 0.2, 0.3, 0.4];
        let values = [0.0, 9.0, -3.0, 2.0, 1.0];
        let lines = envelope(&time_s, &values, (0.0, 0.4), 1);
        assert_eq!(
            lines,
            vec![vec![(0.0, 0.0), (0.1, 9.0), (0.2, -3.0), (0.4, 1.0)]]
        );
    }

    fn telemetry_json(seq: u64, position_m: [f64; 2]) -> Vec<u8> {
        serde_json::to_vec(&serde_json::json!({
            "seq": seq, "sim_time_ns": seq * 100_000, "sample_publish_ns": 0,
            "command_arrival_ns": 0, "controller_rx_ns": 0, "controller_tx_ns": 0,
            "tick_lateness_ns": 0, "state": [], "position_m": position_m,
            "reference_m": [0.001, null], "applied_ud_v": [0.5, -0.5],
            "applied_uq_v": [1.0, 2.0], "flags": 0,
        }))
        .unwrap()
    }

    #[test]
    fn series_are_taken_per_channel_and_sync_error_is_y1_minus_y2_in_um() {
        let mut series = RunSeries::default();
        let positions = [[0.0, 0.0], [1.0e-3, 0.999e-3], [2.0e-3, 2.0025e-3]];
        for (seq, p) in positions.iter().enumerate() {
            let seq = seq as u64;
            series
                .on_message(TOPIC_TELEMETRY, seq * 100_000, &telemetry_json(seq, *p))
                .unwrap();
        }
        assert_eq!(series.telemetry_time_s, vec![0.0, 1e-4, 2e-4]);
        assert_eq!(series.position_m[1], vec![0.0, 0.999e-3, 2.0025e-3]);
        assert_eq!(series.reference_m[0], vec![0.001; 3]);
        assert!(series.reference_m[1].iter().all(|v| v.is_nan()));
        assert_eq!(series.applied_uq_v[1], vec![2.0; 3]);
        let error_um = series.sync_error_um((0, 1));
        let expected = [0.0, 1.0, -2.5];
        for (e, x) in error_um.iter().zip(expected) {
            assert!((e - x).abs() < 1e-9, "{error_um:?}");
        }
        // y2 - y1 is the opposite sign: the pair order matters.
        assert!((series.sync_error_um((1, 0))[2] - 2.5).abs() < 1e-9);
    }

    #[test]
    fn a_latency_message_without_round_trip_is_a_gap_not_a_zero() {
        let mut series = RunSeries::default();
        let answered = br#"{"seq":0,"round_trip_ns":12500,"sample_latency_ns":1,"compute_ns":1,"command_latency_ns":1,"tick_lateness_ns":-3000}"#;
        let missed = br#"{"seq":1,"round_trip_ns":null,"sample_latency_ns":null,"compute_ns":null,"command_latency_ns":null,"tick_lateness_ns":0}"#;
        series.on_message(TOPIC_LATENCY, 0, answered).unwrap();
        series.on_message(TOPIC_LATENCY, 100_000, missed).unwrap();
        assert_eq!(series.round_trip_us[0], 12.5);
        assert!(series.round_trip_us[1].is_nan());
        assert_eq!(series.tick_lateness_us, vec![-3.0, 0.0]);
        let err = series.on_message(TOPIC_LATENCY, 0, b"{").unwrap_err();
        assert!(format!("{err}").contains("/latency"), "{err}");
    }

    #[test]
    fn a_row_with_more_channels_adds_a_column_that_is_nan_before_it() {
        let mut columns = Vec::new();
        push_row(&mut columns, 0, &[1.0]);
        push_row(&mut columns, 1, &[2.0, 3.0]);
        push_row(&mut columns, 2, &[4.0]);
        assert_eq!(columns[0], vec![1.0, 2.0, 4.0]);
        assert!(columns[1][0].is_nan() && columns[1][2].is_nan());
        assert_eq!(columns[1][1], 3.0);
    }

    #[test]
    fn positions_are_shown_in_mm_or_um_as_the_motion_needs() {
        let mm = display_unit("y1_m", 0.05);
        assert_eq!(
            (mm.axis.as_str(), mm.unit.as_str(), mm.scale),
            ("y1", "mm", 1e3)
        );
        let um = display_unit("y_m", 2e-4);
        assert_eq!((um.unit.as_str(), um.scale), ("µm", 1e6));
        let urad = display_unit("theta_x_rad", 1e-5);
        assert_eq!(
            (urad.axis.as_str(), urad.unit.as_str()),
            ("theta_x", "µrad")
        );
    }

    #[test]
    fn channel_names_and_sync_pair_come_from_the_stored_scenario() {
        let mut series = RunSeries::default();
        push_row(&mut series.position_m, 0, &[0.0, 0.0]);
        let file = Path::new("run.mcap");
        let gantry6 = Scenario::default_scenario().to_toml();
        let layout = ChannelLayout::from_scenario(Some(&gantry6), file, &series);
        assert_eq!(layout.encoder_names, vec!["y1_m", "y2_m"]);
        assert_eq!(layout.sync_pair, Some((0, 1)));
        assert_eq!(layout.mode, Some(Mode::Lockstep));
        assert!(layout.note.is_none());

        let layout = ChannelLayout::from_scenario(None, file, &series);
        assert_eq!(layout.encoder_names, vec!["encoder1_m", "encoder2_m"]);
        assert_eq!(layout.sync_pair, None);
        assert!(layout.note.unwrap().contains("no scenario stored"));

        let layout = ChannelLayout::from_scenario(Some("[run]\nrate_hz = -1"), file, &series);
        assert_eq!(layout.sync_pair, None);
        assert!(layout.note.unwrap().contains("run.mcap"));
    }

    #[test]
    fn log_histogram_counts_every_positive_value_once() {
        let values = [1.0, 10.0, 100.0, 100.0, f64::NAN, 0.0, 50.0];
        let (edges, counts) = log_histogram(&values, 4).unwrap();
        assert_eq!(edges.len(), 5);
        assert!((edges[0] - 1.0).abs() < 1e-12 && (edges[4] - 100.0).abs() < 1e-9);
        assert_eq!(counts.iter().sum::<u64>(), 5);
        assert_eq!(counts[0], 1); // 1 in [1, 3.16)
        assert_eq!(counts[3], 3); // 50, 100, 100 in [31.6, 100]
        assert!(log_histogram(&[f64::NAN, 0.0], 4).is_none());
    }
}
