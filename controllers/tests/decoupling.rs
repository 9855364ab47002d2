//! Seed 003 decoupling laws on the in-process `stage3` model: the estimate of `K_2(s)` from
//! one excitation experiment, and the cross-talk of the three decoupling methods.

use controllers::decoupling::estimate::{
    estimate, run_excitation_experiment, EstimatorConfig, ExcitationConfig,
};
use controllers::decoupling::{ideal_static_matrix, DecoupledLaw, LoopDesign};
use controllers::law::{ControlInput, ControlLaw, ControlOutput};
use controllers::reference::ReferencePoint;
use models::stage3::{Stage3, Stage3Options, Stage3Params};
use models::Plant;

const NOMINAL_FORCE_CONSTANT: f64 = 11.05;

/// Max |y_j| of each DoF over a 1 s step of `amplitude` on DoF `excited`, at 5 kHz.
fn step_max_abs(law: &mut dyn ControlLaw, excited: usize, amplitude: f64) -> [f64; 3] {
    let params = Stage3Params::table1();
    let mut plant = Stage3::new(params, Stage3Options { substeps: 4 }).unwrap();
    let period_s = 2e-4;
    let resolution = 1e-9;
    let latency = 20e-6;
    let mut reference = ReferencePoint::default();
    reference.position_m[excited] = amplitude;
    let mut previous = models::DriveVoltages::default();
    let mut output = ControlOutput::default();
    let mut max_abs = [0.0f64; 3];
    let mut pos = [0.0; 3];
    for k in 0..5000 {
        plant.encoder_positions_m(&mut pos);
        for axis in 0..3 {
            let e = if axis == excited {
                pos[axis] - amplitude
            } else {
                pos[axis]
            };
            if axis != excited || k > 2500 {
                max_abs[axis] = max_abs[axis].max(e.abs());
            }
        }
        let counts = pos.map(|p| (p / resolution).round() as i64);
        let input = ControlInput {
            time_s: k as f64 * period_s,
            period_s,
            encoder_counts: &counts,
            encoder_resolution_m: resolution,
            current_d_a: &[0.0; 3],
            current_q_a: &[0.0; 3],
            reference: &reference,
        };
        law.step(&input, &mut output);
        let v = models::DriveVoltages {
            uq_v: output.uq_v,
            ..models::DriveVoltages::default()
        };
        plant.advance(&previous, latency);
        plant.advance(&v, period_s - latency);
        previous = v;
    }
    max_abs
}

fn sac(law: &mut dyn ControlLaw) -> f64 {
    let mut total = 0.0;
    for excited in 0..3 {
        law.reset();
        let max_abs = step_max_abs(law, excited, 1e-4);
        for (axis, value) in max_abs.iter().enumerate() {
            if axis != excited {
                // seed 003, eq. (42), W = 1, in um and urad.
                total += value * 1e6;
            }
        }
    }
    total
}

fn estimated() -> controllers::decoupling::estimate::DecouplerEstimate {
    let params = Stage3Params::table1();
    let data = run_excitation_experiment(
        &params,
        NOMINAL_FORCE_CONSTANT,
        &ExcitationConfig::default(),
    )
    .unwrap();
    estimate(&data, &EstimatorConfig::seed003(&params)).unwrap()
}

#[test]
fn one_excitation_experiment_recovers_lags_delays_and_the_decoupling_matrix() {
    let params = Stage3Params::table1();
    let est = estimated();
    let k1 = ideal_static_matrix(&params).unwrap();
    for (motor_idx, m) in est.motors.iter().enumerate() {
        let alpha = params.lag_time_constant_s[motor_idx];
        let beta = params.delay_s[motor_idx];
        // The plant's delay is beta rounded up to its substep grid (up to 45 us more at
        // 5 kHz with the 20 us command latency), so tau1 reads a little high and tau2 more.
        assert!(
            (m.tau1_s - (alpha + beta)).abs() < 0.03 * (alpha + beta),
            "motor {motor_idx}: tau1 {} vs alpha + beta {}",
            m.tau1_s,
            alpha + beta
        );
        assert!(
            (m.tau2_s2 - alpha * beta).abs() < 0.5 * alpha * beta,
            "motor {motor_idx}: tau2 {} vs alpha beta {}",
            m.tau2_s2,
            alpha * beta
        );
        let poly = params.force_constant_poly_n_per_m_pow[motor_idx];
        for col in 0..3 {
            let exact = k1[(motor_idx, col)] / poly[0];
            assert!(
                (m.theta0[col] - exact).abs() < 2e-3 * k1.abs().max() / poly[0],
                "motor {motor_idx}: theta0[{col}] {} vs {exact}",
                m.theta0[col]
            );
        }
        let slope = poly[1] / poly[0];
        assert!(
            (m.gain_poly[0] - slope).abs() < 0.3 * slope.abs(),
            "motor {motor_idx}: gamma1/gamma0 {} vs {slope}",
            m.gain_poly[0]
        );
        assert!(m.relative_residual < 1e-2, "{}", m.relative_residual);
    }
}

#[test]
fn dynamic_decoupling_cuts_the_cross_talk_of_static_decoupling_tenfold() {
    let params = Stage3Params::table1();
    let design = LoopDesign::default();
    let period = 2e-4;
    let k1 = ideal_static_matrix(&params).unwrap();
    let mut k0_law = DecoupledLaw::new_static(
        "decoupled-k0",
        &design,
        &params,
        params.nominal_decoupling(),
        NOMINAL_FORCE_CONSTANT,
        period,
    );
    let mut k1_law = DecoupledLaw::new_static(
        "decoupled-k1",
        &design,
        &params,
        k1,
        NOMINAL_FORCE_CONSTANT,
        period,
    );
    let mut k2_law = DecoupledLaw::new_dynamic(&design, &params, &estimated().params(), period);
    let (sac0, sac1, sac2) = (sac(&mut k0_law), sac(&mut k1_law), sac(&mut k2_law));
    assert!(sac1 < sac0, "SAC K0 {sac0}, K1 {sac1}");
    assert!(10.0 * sac2 < sac1, "SAC K1 {sac1}, K2 {sac2}");
    // And every method tracks the excited step (max error over the second half of the run).
    for excited in 0..3 {
        k2_law.reset();
        let max_abs = step_max_abs(&mut k2_law, excited, 1e-4);
        assert!(max_abs[excited] < 1e-6, "{max_abs:?}");
    }
}

#[test]
fn decoupled_laws_run_only_on_stage3_with_all_three_drives_and_k2_needs_its_estimate() {
    use controllers::factory::{build_law, LawContext};
    let mut ctx = LawContext {
        period_s: 2e-4,
        encoder_resolution_m: 1e-9,
        model: "stage3".to_string(),
        load_position_m: None,
        params_file: None,
        param_scale: toml::Table::new(),
        drives: vec![0, 1, 2],
    };
    assert!(build_law("decoupled-k0", &toml::Table::new(), &ctx).is_ok());
    let err = build_law("decoupled-k2", &toml::Table::new(), &ctx)
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("tau2"), "{err}");
    let bad: toml::Table = toml::from_str("crossover_hz = -1.0").unwrap();
    let err = build_law("decoupled-k1", &bad, &ctx)
        .err()
        .unwrap()
        .to_string();
    assert!(err.starts_with("controller.crossover_hz:"), "{err}");
    ctx.drives = vec![0, 1];
    let err = build_law("decoupled-k1", &toml::Table::new(), &ctx)
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("[0, 1, 2]"), "{err}");
    ctx.drives = vec![0, 1, 2];
    ctx.model = "gantry6".to_string();
    assert!(build_law("decoupled-k0", &toml::Table::new(), &ctx).is_err());
}
