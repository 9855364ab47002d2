//! The controller's model is not the plant: the integral options of `gslqr` and `flatness`
//! remove the steady error a plant effect the laws do not model (Coulomb friction) leaves,
//! and a `[nominal] scale` changes what a law designs from.

use controllers::factory::{build_law, LawContext};
use controllers::law::{ControlInput, ControlLaw, ControlOutput, ReferencePoint};
use controllers::reference::ReferenceConfig;
use models::gantry6::{Gantry6, Gantry6Options, Gantry6Params};
use models::hgantry12::{Hgantry12, Hgantry12Options, Hgantry12Params};
use models::{DriveVoltages, Plant, PlantEffects};

const PERIOD_S: f64 = 1e-4;
const RESOLUTION_M: f64 = 1e-7;

fn friction(n_drives: usize) -> PlantEffects {
    PlantEffects {
        coulomb_friction_n: vec![5.0; n_drives],
        ..PlantEffects::default()
    }
}

/// Runs `law` on `plant` against `reference_toml` until the end of `window_s`; returns the
/// mean |error| of encoder 0 over `window_s`.
fn mean_error_m(
    law: &mut dyn ControlLaw,
    plant: &mut dyn Plant,
    reference_toml: &str,
    window_s: (f64, f64),
) -> f64 {
    let duration_s = window_s.1;
    let table: toml::Table = toml::from_str(reference_toml).unwrap();
    let reference = ReferenceConfig::from_table(&table)
        .unwrap()
        .build()
        .unwrap();
    let info = plant.info().clone();
    let mut point = ReferencePoint::default();
    let mut output = ControlOutput::default();
    let mut positions = [0.0; 4];
    let (mut current_d, mut current_q) = ([0.0; 4], [0.0; 4]);
    let n_cycles = (duration_s / PERIOD_S).round() as usize;
    let (mut sum, mut n) = (0.0, 0);
    for k in 0..n_cycles {
        let time_s = k as f64 * PERIOD_S;
        plant.encoder_positions_m(&mut positions);
        plant.motor_currents_a(&mut current_d, &mut current_q);
        let counts = positions.map(|p| (p / RESOLUTION_M).round() as i64);
        reference.evaluate(time_s, &mut point);
        let input = ControlInput {
            time_s,
            period_s: PERIOD_S,
            encoder_counts: &counts[..info.n_encoders],
            encoder_resolution_m: RESOLUTION_M,
            current_d_a: &current_d[..info.n_drives],
            current_q_a: &current_q[..info.n_drives],
            reference: &point,
        };
        law.step(&input, &mut output);
        plant.advance(
            &DriveVoltages {
                ud_v: output.ud_v,
                uq_v: output.uq_v,
            },
            PERIOD_S,
        );
        if time_s >= window_s.0 {
            sum += (positions[0] - point.position_m[0]).abs();
            n += 1;
        }
    }
    sum / f64::from(n)
}

#[test]
fn gslqr_integral_option_removes_the_steady_error_coulomb_friction_leaves() {
    let mut params = Gantry6Params::table1();
    params.effects = friction(2);
    let options = Gantry6Options {
        l1_m: 0.2,
        ..Gantry6Options::default()
    };
    let ctx = LawContext::gantry6(PERIOD_S, RESOLUTION_M, 0.2);
    let reference = "kind = \"step\"\namplitude = [0.01, 0.01]\nstart_s = 0.1\n";
    let mut errors = Vec::new();
    for law_params in ["", "integral_weight = 4898.0"] {
        let mut law = build_law("gslqr", &toml::from_str(law_params).unwrap(), &ctx).unwrap();
        let mut plant = Gantry6::new(params.clone(), options).unwrap();
        errors.push(mean_error_m(
            law.as_mut(),
            &mut plant,
            reference,
            (5.8, 6.0),
        ));
    }
    // Without integral the friction holds the axis short of the step (it creeps at less
    // than the 0.1 mm/s smoothing speed); with it the error goes (nearly) away.
    println!("gslqr errors without / with integral: {errors:?}");
    assert!(errors[0] > 1e-3, "plain GSLQR error {:e}", errors[0]);
    assert!(errors[1] < 0.1 * errors[0], "errors {errors:?}");
}

#[test]
fn flatness_integral_option_removes_the_steady_error_coulomb_friction_leaves() {
    let mut params = Hgantry12Params::table1();
    params.effects = friction(3);
    let ctx = LawContext {
        period_s: PERIOD_S,
        encoder_resolution_m: RESOLUTION_M,
        model: "hgantry12".to_string(),
        load_position_m: None,
        params_file: None,
        param_scale: toml::Table::new(),
        drives: vec![0, 1, 2],
    };
    // Seed 000's ramp (33): 1 m/s from 0.2 s; the friction opposes the motion at full force.
    let reference = "kind = \"ramp33\"\n";
    let mut errors = Vec::new();
    for law_params in ["", "integral = true"] {
        let mut law = build_law("flatness", &toml::from_str(law_params).unwrap(), &ctx).unwrap();
        let mut plant = Hgantry12::new(params.clone(), Hgantry12Options::default()).unwrap();
        errors.push(mean_error_m(
            law.as_mut(),
            &mut plant,
            reference,
            (1.6, 1.9),
        ));
    }
    println!("flatness errors without / with integral: {errors:?}");
    assert!(errors[0] > 1e-6, "plain flatness error {:e}", errors[0]);
    assert!(errors[1] < 0.1 * errors[0], "errors {errors:?}");
}

#[test]
fn a_nominal_scale_changes_the_model_a_law_designs_from() {
    let output = |scale: &str| {
        let mut ctx = LawContext::gantry6(PERIOD_S, RESOLUTION_M, 0.2);
        ctx.param_scale = toml::from_str(scale).unwrap();
        let mut law = build_law("gslqr", &toml::Table::new(), &ctx).unwrap();
        let point = ReferencePoint::default();
        let input = ControlInput {
            time_s: 0.0,
            period_s: PERIOD_S,
            encoder_counts: &[1000, -500],
            encoder_resolution_m: RESOLUTION_M,
            current_d_a: &[0.0; 2],
            current_q_a: &[0.1, 0.2],
            reference: &point,
        };
        let mut out = ControlOutput::default();
        law.step(&input, &mut out);
        out.uq_v
    };
    assert_eq!(output(""), output("mass_crossbeam_kg = 1.0"));
    assert_ne!(output(""), output("mass_crossbeam_kg = 1.2"));
}
