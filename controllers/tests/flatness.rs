//! Seed 002's flatness-based control in successive loops on the simulated `hgantry12`
//! (built with `models::build`, sampled with encoder quantisation and measured currents).

use controllers::factory::{build_law, LawContext};
use controllers::law::{ControlInput, ControlOutput};
use controllers::reference::{ReferenceConfig, ReferencePoint};

const RESOLUTION_M: f64 = 1e-7;
const PERIOD_S: f64 = 1e-4;

struct Outcome {
    /// Max |encoder - reference| per channel (x1, x2, y) [m].
    max_error_m: [f64; 3],
    /// |encoder - reference| per channel at the end [m].
    final_error_m: [f64; 3],
    /// Max |Theta| [rad].
    max_theta_rad: f64,
    /// Peak |u| over both axes and all drives [V].
    peak_voltage_v: f64,
}

fn run(reference_toml: &str, duration_s: f64) -> Outcome {
    let ctx = LawContext {
        period_s: PERIOD_S,
        encoder_resolution_m: RESOLUTION_M,
        model: "hgantry12".to_string(),
        load_position_m: None,
        params_file: None,
        param_scale: toml::Table::new(),
        drives: vec![0, 1, 2],
    };
    let mut law = build_law("flatness", &toml::Table::new(), &ctx).unwrap();
    let mut plant = models::build("hgantry12", &models::BuildOptions::default()).unwrap();
    let table: toml::Table = toml::from_str(reference_toml).unwrap();
    let reference = ReferenceConfig::from_table(&table)
        .unwrap()
        .build()
        .unwrap();
    let mut point = ReferencePoint::default();
    let mut output = ControlOutput::default();
    let mut previous = models::DriveVoltages::default();
    let (mut encoders, mut id, mut iq) = ([0.0; 3], [0.0; 3], [0.0; 3]);
    let mut outcome = Outcome {
        max_error_m: [0.0; 3],
        final_error_m: [0.0; 3],
        max_theta_rad: 0.0,
        peak_voltage_v: 0.0,
    };
    let n_cycles = (duration_s / PERIOD_S).round() as usize;
    for k in 0..n_cycles {
        let time_s = k as f64 * PERIOD_S;
        plant.encoder_positions_m(&mut encoders);
        plant.motor_currents_a(&mut id, &mut iq);
        let counts = encoders.map(|p| (p / RESOLUTION_M).round() as i64);
        reference.evaluate(time_s, &mut point);
        for (channel, position_m) in encoders.iter().enumerate() {
            let error = (position_m - point.position_m[channel]).abs();
            outcome.max_error_m[channel] = outcome.max_error_m[channel].max(error);
            outcome.final_error_m[channel] = error;
        }
        outcome.max_theta_rad = outcome.max_theta_rad.max(plant.state()[1].abs());
        let input = ControlInput {
            time_s,
            period_s: PERIOD_S,
            encoder_counts: &counts,
            encoder_resolution_m: RESOLUTION_M,
            current_d_a: &id,
            current_q_a: &iq,
            reference: &point,
        };
        law.step(&input, &mut output);
        for drive_idx in 0..3 {
            outcome.peak_voltage_v = outcome
                .peak_voltage_v
                .max(output.ud_v[drive_idx].abs())
                .max(output.uq_v[drive_idx].abs());
        }
        let voltages = models::DriveVoltages {
            ud_v: output.ud_v,
            uq_v: output.uq_v,
        };
        // As the plant-server in lockstep: the command takes effect 20 us after its sample.
        plant.advance(&previous, 20e-6);
        plant.advance(&voltages, PERIOD_S - 20e-6);
        previous = voltages;
    }
    outcome
}

#[test]
fn flatness_tracks_a_jerk_limited_move_of_beam_and_head_with_sub_millimetre_errors() {
    let outcome = run(
        "kind = \"jerk-limited\"\ndistance = [0.3, 0.3, -0.25]\nstart_s = 0.1\n\
         max_velocity_m_s = 0.5\nmax_acceleration_m_s2 = 5.0\nmax_jerk_m_s3 = 100.0",
        1.5,
    );
    for channel in 0..3 {
        assert!(
            outcome.max_error_m[channel] < 1e-3,
            "channel {channel}: max error {} m",
            outcome.max_error_m[channel]
        );
        assert!(
            outcome.final_error_m[channel] < 5e-6,
            "channel {channel}: final error {} m",
            outcome.final_error_m[channel]
        );
    }
    // The two rail drives stay synchronised: the beam barely rotates.
    assert!(
        outcome.max_theta_rad < 1e-4,
        "theta {}",
        outcome.max_theta_rad
    );
    assert!(outcome.peak_voltage_v < 300.0, "{}", outcome.peak_voltage_v);
}

#[test]
fn flatness_settles_a_head_step_without_moving_the_beam() {
    let outcome = run(
        "kind = \"step\"\namplitude = [0.0, 0.0, 0.01]\nstart_s = 0.05",
        0.6,
    );
    assert!(
        outcome.final_error_m[2] < 5e-6,
        "head final error {}",
        outcome.final_error_m[2]
    );
    // The beam reacts to the head's thrust but is held within a few micrometres.
    assert!(
        outcome.max_error_m[0] < 5e-5,
        "x1 {}",
        outcome.max_error_m[0]
    );
    assert!(
        outcome.max_error_m[1] < 5e-5,
        "x2 {}",
        outcome.max_error_m[1]
    );
}
