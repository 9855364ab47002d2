//! Pins the exact bits of each model's trajectory, outputs and continuous-time view, so a
//! refactoring of the integration code can prove it changed no result, not even in the
//! last bit. The reference hashes were recorded before the `Plant` implementations were
//! merged into one generic `Simulated` plant.
//!
//! If a change to the physics is intended, rerun and take the new hashes from the failure
//! messages; say in the commit why the numbers moved.

use models::gantry6::{Gantry6, Gantry6Options, Gantry6Params, LoadTrajectory};
use models::hgantry12::{Hgantry12, Hgantry12Options, Hgantry12Params};
use models::stage3::{Stage3, Stage3Options, Stage3Params};
use models::{build, BuildOptions, ContinuousModel, DriveVoltages, Plant, MAX_DRIVES};
use models::{MAX_ENCODERS, MODEL_NAMES};
use nalgebra::SVector;

/// FNV-1a over the bit patterns of every value fed in: any change in any bit shows.
struct BitHash(u64);

impl BitHash {
    fn new() -> Self {
        Self(0xcbf2_9ce4_8422_2325)
    }

    fn add(&mut self, value: f64) {
        for byte in value.to_bits().to_le_bytes() {
            self.0 ^= u64::from(byte);
            self.0 = self.0.wrapping_mul(0x0000_0100_0000_01b3);
        }
    }

    fn add_all(&mut self, values: &[f64]) {
        for value in values {
            self.add(*value);
        }
    }
}

/// Input of step `step_idx`: every d and q channel moving, with the occasional NaN and
/// infinity (which the plants must apply as 0) so sanitising is pinned too.
fn input(step_idx: u32, amplitude_v: f64) -> DriveVoltages {
    let mut voltages = DriveVoltages::default();
    let phase_rad = f64::from(step_idx) * 7e-3;
    for drive_idx in 0..MAX_DRIVES {
        let offset_rad = drive_idx as f64 * 1.3;
        voltages.uq_v[drive_idx] = amplitude_v * (phase_rad + offset_rad).sin();
        voltages.ud_v[drive_idx] = 0.2 * amplitude_v * (2.0 * phase_rad + offset_rad).cos();
    }
    if step_idx % 97 == 13 {
        voltages.uq_v[step_idx as usize % 3] = f64::NAN;
    }
    if step_idx % 131 == 17 {
        voltages.ud_v[0] = f64::INFINITY;
        voltages.uq_v[1] = f64::NEG_INFINITY;
    }
    voltages
}

/// Runs `n_steps` control intervals the way the plant-server does (each split at a command
/// latency, the previous input held until then), plus intervals that must be ignored, and
/// hashes the state, encoders, currents and time after every call.
fn trajectory_hash(plant: &mut dyn Plant, n_steps: u32, amplitude_v: f64) -> u64 {
    let mut hash = BitHash::new();
    let mut encoders = [0.0; MAX_ENCODERS];
    let mut currents_d = [0.0; MAX_DRIVES];
    let mut currents_q = [0.0; MAX_DRIVES];
    let mut previous = DriveVoltages::default();
    for step_idx in 0..n_steps {
        let voltages = input(step_idx, amplitude_v);
        plant.advance(&previous, 2.3e-5);
        plant.advance(&voltages, 1e-4 - 2.3e-5);
        if step_idx % 50 == 7 {
            // Not finite and positive: no effect at all.
            plant.advance(&voltages, f64::NAN);
            plant.advance(&voltages, 0.0);
            plant.advance(&voltages, -1e-4);
        }
        previous = voltages;
        // Sentinels show which slots a plant writes and which it leaves alone.
        encoders.fill(-7.0);
        currents_d.fill(-7.0);
        currents_q.fill(-7.0);
        plant.encoder_positions_m(&mut encoders);
        plant.motor_currents_a(&mut currents_d, &mut currents_q);
        hash.add_all(plant.state());
        hash.add_all(&encoders);
        hash.add_all(&currents_d);
        hash.add_all(&currents_q);
        hash.add(plant.time_s());
    }
    // A pinned NaN or a plant at rest would prove little.
    assert!(
        plant.state().iter().all(|x| x.is_finite()),
        "{:?}",
        plant.state()
    );
    assert!(plant.state().iter().any(|x| *x != 0.0));
    hash.0
}

/// Hashes the continuous-time view (derivative, Jacobian, energy) at states along a line.
fn continuous_hash<M: ContinuousModel<N>, const N: usize>(model: &M, scale: f64) -> u64 {
    let mut hash = BitHash::new();
    for point_idx in 0..20 {
        let t_s = 0.05 * f64::from(point_idx);
        let state = SVector::<f64, N>::from_fn(|row, _| {
            scale * ((row as f64 + 1.0) * 0.37 + f64::from(point_idx) * 0.11).sin()
        });
        let voltages = input(point_idx * 11, 20.0);
        let voltages = DriveVoltages {
            uq_v: voltages.uq_v.map(|v| if v.is_finite() { v } else { 1.0 }),
            ud_v: voltages.ud_v.map(|v| if v.is_finite() { v } else { 1.0 }),
        };
        hash.add_all(model.derivative(t_s, &state, &voltages).as_slice());
        if let Some(jacobian) = model.jacobian(t_s, &state, &voltages) {
            hash.add_all(jacobian.as_slice());
        }
        hash.add(model.stored_energy_j(t_s, &state));
    }
    hash.0
}

fn assert_pinned(what: &str, actual: u64, expected: u64) {
    assert_eq!(
        actual, expected,
        "{what}: trajectory bits changed (hash now {actual:#018x}, pinned {expected:#018x})"
    );
}

#[test]
fn every_built_model_reproduces_its_pinned_trajectory_bit_for_bit() {
    let pinned: [(&str, u32, f64, u64); 3] = [
        ("gantry6", 4, 50.0, 0xc264_f5dc_55f5_7511),
        ("hgantry12", 4, 50.0, 0x0a48_cf9c_a27a_865c),
        ("stage3", 4, 1.0, 0x20fd_8904_7b33_4985),
    ];
    assert_eq!(pinned.map(|(name, ..)| name), MODEL_NAMES);
    for (name, substeps, amplitude_v, expected) in pinned {
        let opts = BuildOptions {
            substeps,
            ..BuildOptions::default()
        };
        let mut plant = build(name, &opts).unwrap();
        assert_pinned(
            name,
            trajectory_hash(plant.as_mut(), 3000, amplitude_v),
            expected,
        );
    }
}

#[test]
fn gantry6_with_a_moving_load_reproduces_its_pinned_trajectory_bit_for_bit() {
    let trajectories = [
        LoadTrajectory::Sinusoidal {
            load_from_m: 0.2,
            load_to_m: 0.6,
            period_s: 0.1,
        },
        LoadTrajectory::ConstantVelocity {
            load_from_m: 0.7,
            load_to_m: 0.15,
            speed_m_per_s: 2.0,
        },
    ];
    // (trajectory, continuous-time view) per load trajectory.
    let pinned = [
        (0x659c_4b83_101d_0108, 0xdbd5_865b_3e9e_856e),
        (0x9fb1_0fa9_5f4c_ceee, 0xf43b_1e31_be46_5a78),
    ];
    for (trajectory, (expected, expected_continuous)) in trajectories.into_iter().zip(pinned) {
        let options = Gantry6Options {
            load_trajectory: Some(trajectory),
            substeps: 3,
            ..Gantry6Options::default()
        };
        let mut plant = Gantry6::new(Gantry6Params::table1(), options).unwrap();
        let what = format!("gantry6 {trajectory:?}");
        assert_pinned(&what, trajectory_hash(&mut plant, 2000, 50.0), expected);
        let continuous = continuous_hash(&plant, 0.5);
        assert_pinned(
            &format!("{what} continuous"),
            continuous,
            expected_continuous,
        );
    }
}

#[test]
fn hgantry12_off_centre_reproduces_its_pinned_trajectory_bit_for_bit() {
    let options = Hgantry12Options {
        substeps: 2,
        load_position_m: Some(0.25),
    };
    let mut params = Hgantry12Params::table1();
    params.mass_mover1_kg = 4.0;
    params.head_offset_m = 0.03;
    params.inductance_d_h = [4.0e-3, 4.5e-3, 5.0e-3];
    let mut plant = Hgantry12::new(params, options).unwrap();
    assert_pinned(
        "hgantry12",
        trajectory_hash(&mut plant, 2000, 50.0),
        0x0263_989b_252c_f49b,
    );
    assert_pinned(
        "hgantry12 continuous",
        continuous_hash(&plant, 0.5),
        0xe08b_e535_3d93_4605,
    );
}

#[test]
fn stage3_with_delays_off_the_substep_grid_reproduces_its_pinned_trajectory_bit_for_bit() {
    let mut params = Stage3Params::table1();
    // Delays that are not multiples of the substep, and one longer than an interval.
    params.delay_s = [0.37e-4, 1.7e-4, 0.0];
    let mut plant = Stage3::new(params, Stage3Options { substeps: 3 }).unwrap();
    assert_pinned(
        "stage3",
        trajectory_hash(&mut plant, 2000, 1.0),
        0xfc7f_fcc1_f09a_b0c4,
    );
    assert_pinned(
        "stage3 continuous",
        continuous_hash(&plant, 1e-3),
        0xf267_1c6b_728d_a225,
    );
}
