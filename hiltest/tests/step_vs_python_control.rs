//! Our step-response metrics against python-control's `step_info` (0.10.2) on the same
//! data: trajectories recorded from real runs (`hil run --record`) of an SDK controller on
//! the gantry, the stage3 decoupling (42 % overshoot) and the H-gantry's flatness law, plus
//! synthetic responses (negative steps, undershoot), with the default and with changed
//! settling band and rise limits, against the response's own final value and a given one.

mod common;

use common::{hil, run_python, serial};
use hiltest::expect::{FinalValue, Metric, NumericCheck, Op};
use hiltest::measure::{step_of_axis, Trace};
use hiltest::step::{step_info, StepInfo, StepOptions};

/// Reads cases `{t, y, yfinal, band, limits}` (JSON on stdin) and prints `step_info` of each.
const STEP_INFO: &str = r#"
import json, sys, math
import control
out = []
for case in json.load(sys.stdin):
    kwargs = dict(SettlingTimeThreshold=case["band"], RiseTimeLimits=tuple(case["limits"]))
    if case["yfinal"] is not None:
        kwargs["yfinal"] = case["yfinal"]
    info = control.step_info(case["y"], T=case["t"], **kwargs)
    out.append({k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in info.items()})
print(json.dumps(out))
"#;

struct Case {
    what: String,
    t: Vec<f64>,
    y: Vec<f64>,
    yfinal: Option<f64>,
    options: StepOptions,
    ours: StepInfo,
}

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-9 * a.abs().max(b.abs()).max(1e-300) || a == b
}

fn compare(cases: &[Case]) {
    let input: Vec<serde_json::Value> = cases
        .iter()
        .map(|c| {
            serde_json::json!({
                "t": c.t, "y": c.y, "yfinal": c.yfinal,
                "band": c.options.settling_band,
                "limits": [c.options.rise_limits.0, c.options.rise_limits.1],
            })
        })
        .collect();
    let (ok, stdout, stderr) = run_python(STEP_INFO, &serde_json::to_string(&input).unwrap());
    assert!(ok, "python-control step_info failed: {stderr}");
    let theirs: Vec<serde_json::Value> = serde_json::from_str(&stdout).unwrap();
    assert_eq!(theirs.len(), cases.len());
    for (case, info) in cases.iter().zip(&theirs) {
        let ours = &case.ours;
        let value = |key: &str| info[key].as_f64();
        let pairs = [
            ("RiseTime", ours.rise_time_s, value("RiseTime")),
            ("SettlingTime", ours.settling_time_s, value("SettlingTime")),
            (
                "Overshoot",
                Some(ours.overshoot_percent),
                value("Overshoot"),
            ),
            (
                "Undershoot",
                Some(ours.undershoot_percent),
                value("Undershoot"),
            ),
            ("Peak", Some(ours.peak), value("Peak")),
            ("PeakTime", Some(ours.peak_time_s), value("PeakTime")),
            (
                "SteadyStateValue",
                Some(ours.final_value),
                value("SteadyStateValue"),
            ),
        ];
        for (key, ours, theirs) in pairs {
            let same = match (ours, theirs) {
                (Some(a), Some(b)) => close(a, b),
                (a, b) => a == b,
            };
            assert!(
                same,
                "{}: {key}: ours {ours:?}, python-control {theirs:?}",
                case.what
            );
        }
    }
}

/// Records `scenario` with `hil run` and returns its trace.
fn record(scenario: &str, dir: &std::path::Path) -> Trace {
    let file = dir.join(format!("{}.mcap", scenario.replace('/', "-")));
    let (code, stdout, stderr) = hil(&[
        "run",
        "--scenario",
        &format!("scenarios/tests/{scenario}.toml"),
        "--record",
        file.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "hil run {scenario}: {stdout}{stderr}");
    Trace::from_recording(recording::reader::load(&file).unwrap())
}

fn check(
    final_value: FinalValue,
    step: StepOptions,
    window: Option<hiltest::expect::Window>,
) -> NumericCheck {
    NumericCheck {
        metric: Metric::RiseTime,
        target: None,
        op: Op::Le,
        limit: 1.0,
        window,
        step,
        final_value,
    }
}

#[test]
fn step_metrics_of_recorded_runs_agree_with_python_control() {
    let _machine = serial();
    let dir = tempfile::tempdir().unwrap();
    let wide = StepOptions {
        settling_band: 0.05,
        rise_limits: (0.05, 0.95),
    };
    let runs = [
        ("sdk/pd-rust", vec![0, 1], None),
        ("seed003/decoupled-k0", vec![0], None),
        ("seed002/flatness-x", vec![0, 1], None),
        (
            "seed000/gslqr",
            vec![0, 1],
            Some(hiltest::expect::Window {
                start_s: 0.9,
                end_s: 2.0,
            }),
        ),
    ];
    let mut cases = Vec::new();
    for (scenario, axes, window) in runs {
        let trace = record(scenario, dir.path());
        for axis in axes {
            for (final_value, options) in [
                (FinalValue::Response, StepOptions::default()),
                (FinalValue::Response, wide),
                (FinalValue::Reference, StepOptions::default()),
            ] {
                let c = check(final_value, options, window);
                let (ours, found) = step_of_axis(&trace, axis, window, &c).unwrap();
                // The same samples step_of_axis measured: from the step on, relative to it.
                let start = trace
                    .telemetry
                    .iter()
                    .position(|r| r.sim_time_ns as f64 * 1e-9 >= found.t_step_s - 1e-12)
                    .unwrap();
                let (t, y): (Vec<f64>, Vec<f64>) = trace.telemetry[start..start + found.n_samples]
                    .iter()
                    .map(|r| {
                        (
                            r.sim_time_ns as f64 * 1e-9 - found.t_step_s,
                            r.position_m[axis] - found.y_init,
                        )
                    })
                    .unzip();
                let yfinal = match final_value {
                    FinalValue::Response => None,
                    FinalValue::Reference => Some(found.reference_final - found.y_init),
                };
                // The reference's final value may not be reached (rise or settling time
                // undefined): python-control raises there, ours says None; compare the
                // cases where python-control has a value.
                if final_value == FinalValue::Reference && ours.rise_time_s.is_none() {
                    continue;
                }
                cases.push(Case {
                    what: format!("{scenario} axis {axis} {final_value:?} {options:?}"),
                    t,
                    y,
                    yfinal,
                    options,
                    ours,
                });
            }
        }
    }
    assert!(cases.len() >= 18, "{} cases", cases.len());
    // The stage3 step overshoots: the comparison covers a nonzero overshoot.
    assert!(cases.iter().any(|c| c.ours.overshoot_percent > 30.0));
    compare(&cases);
}

/// A response as a function of time.
type Shape = Box<dyn Fn(f64) -> f64>;

#[test]
fn step_metrics_of_synthetic_responses_agree_with_python_control() {
    let t: Vec<f64> = (0..3000).map(|k| k as f64 * 1e-3).collect();
    // Underdamped, negative, and non-minimum-phase (undershoot) second-order responses.
    let shapes: [(&str, Shape); 3] = [
        (
            "underdamped",
            Box::new(|t: f64| 1.0 - (-3.0 * t).exp() * (8.0 * t).cos()),
        ),
        (
            "negative",
            Box::new(|t: f64| -2.0 * (1.0 - (-2.0 * t).exp() * (1.0 + 2.0 * t))),
        ),
        (
            "undershoot",
            Box::new(|t: f64| {
                1.0 - (-4.0 * t).exp() * (1.0 + 4.0 * t) - 1.5 * t * (-6.0 * t).exp()
            }),
        ),
    ];
    let mut cases = Vec::new();
    for (name, f) in &shapes {
        let y: Vec<f64> = t.iter().map(|&t| f(t)).collect();
        for options in [
            StepOptions::default(),
            StepOptions {
                settling_band: 0.1,
                rise_limits: (0.2, 0.8),
            },
        ] {
            cases.push(Case {
                what: format!("{name} {options:?}"),
                ours: step_info(&t, &y, None, &options).unwrap(),
                t: t.clone(),
                y: y.clone(),
                yfinal: None,
                options,
            });
        }
    }
    assert!(cases.iter().any(|c| c.ours.undershoot_percent > 1.0));
    compare(&cases);
}
