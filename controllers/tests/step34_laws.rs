//! Every law converges on seed 000's step (34) on the linear 6-state model (closed loop in-process).
//!
//! The plant is `x' = A(l1) x + B u` from `models::gantry6::linear_matrices`, integrated with
//! RK4 at 4 substeps per 10 kHz cycle; the laws see quantised encoders (0.1 um) and the
//! currents, and their voltages are clipped to a 300 V bus as the plant-server does.

use controllers::factory::{build_law, LawContext, LAW_NAMES};
use controllers::law::{ControlInput, ControlLaw, ControlOutput};
use controllers::reference::{ReferenceConfig, ReferencePoint};
use models::gantry6::{linear_matrices, Gantry6Params};
use nalgebra::{SMatrix, SVector, Vector2};

const PERIOD_S: f64 = 1e-4;
const RESOLUTION_M: f64 = 1e-7;
const BUS_V: f64 = 300.0;

struct RunResult {
    /// Mean |y - 0.1| over the last 0.1 s of the high phase (t in [1.9, 2.0)).
    hold_error_m: f64,
    /// Largest |y| at the end of the run.
    final_error_m: f64,
    /// Max |y1 - y2| over the run.
    max_sync_error_m: f64,
}

fn run(law: &mut dyn ControlLaw, l1_m: f64, duration_s: f64) -> RunResult {
    let params = Gantry6Params::table1();
    let (a, b): (SMatrix<f64, 6, 6>, SMatrix<f64, 6, 2>) = linear_matrices(&params, l1_m);
    let table: toml::Table = toml::from_str("kind = \"step34\"").unwrap();
    let reference = ReferenceConfig::from_table(&table)
        .unwrap()
        .build()
        .unwrap();
    let mut x = SVector::<f64, 6>::zeros();
    let mut point = ReferencePoint::default();
    let mut out = ControlOutput::default();
    let n_cycles = (duration_s / PERIOD_S) as usize;
    let (mut hold_sum, mut hold_n, mut max_sync) = (0.0, 0, 0.0f64);
    for k in 0..n_cycles {
        let t = k as f64 * PERIOD_S;
        reference.evaluate(t, &mut point);
        let counts = [
            (x[0] / RESOLUTION_M).round() as i64,
            (x[1] / RESOLUTION_M).round() as i64,
        ];
        let currents = [x[4], x[5]];
        let input = ControlInput {
            time_s: t,
            period_s: PERIOD_S,
            encoder_counts: &counts,
            encoder_resolution_m: RESOLUTION_M,
            current_d_a: &[0.0, 0.0],
            current_q_a: &currents,
            reference: &point,
        };
        law.step(&input, &mut out);
        let u = Vector2::new(
            out.uq_v[0].clamp(-BUS_V, BUS_V),
            out.uq_v[1].clamp(-BUS_V, BUS_V),
        );
        let h = PERIOD_S / 4.0;
        for _ in 0..4 {
            let f = |x: &SVector<f64, 6>| a * x + b * u;
            let k1 = f(&x);
            let k2 = f(&(x + k1 * (h / 2.0)));
            let k3 = f(&(x + k2 * (h / 2.0)));
            let k4 = f(&(x + k3 * h));
            x += (k1 + k2 * 2.0 + k3 * 2.0 + k4) * (h / 6.0);
        }
        assert!(
            x.iter().all(|v| v.is_finite()),
            "{}: state diverged at t={t}",
            law.name()
        );
        max_sync = max_sync.max((x[0] - x[1]).abs());
        if (1.9..2.0).contains(&t) {
            hold_sum += (x[0] - 0.1).abs() + (x[1] - 0.1).abs();
            hold_n += 2;
        }
    }
    RunResult {
        hold_error_m: hold_sum / hold_n.max(1) as f64,
        final_error_m: x[0].abs().max(x[1].abs()),
        max_sync_error_m: max_sync,
    }
}

/// Laws for other plants (seed 002's H-gantry with its head motor, seed 003's stage); every
/// other law drives the dual-drive gantry and is checked here.
const OTHER_PLANT_LAWS: [&str; 4] = ["decoupled-k0", "decoupled-k1", "decoupled-k2", "flatness"];

fn gantry_laws() -> impl Iterator<Item = &'static str> {
    LAW_NAMES
        .iter()
        .copied()
        .filter(|name| !OTHER_PLANT_LAWS.contains(name))
}

#[test]
fn every_law_converges_on_step34_for_both_seed_load_positions() {
    for l1_m in [0.2, 0.5] {
        let mut sync_by_law = Vec::new();
        for name in gantry_laws() {
            let ctx = LawContext::gantry6(PERIOD_S, RESOLUTION_M, l1_m);
            let mut law = build_law(name, &toml::Table::new(), &ctx).unwrap();
            let r = run(law.as_mut(), l1_m, 3.0);
            println!(
                "l1={l1_m} {name:18} hold error {:.3e} m, final {:.3e} m, max sync {:.3e} m",
                r.hold_error_m, r.final_error_m, r.max_sync_error_m
            );
            // Within 10 % of the 0.1 m step after 0.9 s, and back within 10 % after 1 s. The
            // seed's GSLQR weights leave a slow closed-loop pole at -3.13 rad/s (time
            // constant 0.32 s), so about 6 % of the step remains after 0.9 s.
            assert!(
                r.hold_error_m < 1e-2,
                "{name} l1={l1_m}: hold error {}",
                r.hold_error_m
            );
            assert!(
                r.final_error_m < 1e-2,
                "{name} l1={l1_m}: final error {}",
                r.final_error_m
            );
            // Bounded synchronisation error (independent PID has the largest, ~7 % of the step).
            assert!(
                r.max_sync_error_m < 2e-2,
                "{name} l1={l1_m}: sync error {}",
                r.max_sync_error_m
            );
            sync_by_law.push((name, r.max_sync_error_m));
        }
        // Seed 000's ranking (Tables 2-3): proposed < thrust allocation < GSLQR.
        let sync = |law: &str| sync_by_law.iter().find(|(n, _)| *n == law).unwrap().1;
        assert!(
            sync("gslqr-ff") < sync("thrust-allocation"),
            "l1={l1_m}: {sync_by_law:?}"
        );
        assert!(
            sync("thrust-allocation") < sync("gslqr"),
            "l1={l1_m}: {sync_by_law:?}"
        );
    }
}

#[test]
fn reset_makes_a_law_repeat_its_run_bit_for_bit() {
    let ctx = LawContext::gantry6(PERIOD_S, RESOLUTION_M, 0.2);
    for name in gantry_laws() {
        let mut law = build_law(name, &toml::Table::new(), &ctx).unwrap();
        let first = run(law.as_mut(), 0.2, 1.2);
        law.reset();
        let second = run(law.as_mut(), 0.2, 1.2);
        assert_eq!(first.max_sync_error_m, second.max_sync_error_m, "{name}");
        assert_eq!(first.final_error_m, second.final_error_m, "{name}");
    }
}
