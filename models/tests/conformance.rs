//! Plant-model conformance suite: every check is written once, generic over the model, and
//! instantiated for each model by the `conformance_suite!` macro at the bottom.
//!
//! Checks: finite state over a long random input sequence, analytic Jacobian against finite
//! differences, energy conservation without damping, resistance and inputs, energy decay with
//! damping, the power balance with inputs (power in = losses + d/dt stored energy, at points
//! and integrated along a driven trajectory, with and without the plant effects), mirror
//! symmetry, bit-for-bit determinism, and no allocation in `advance` (counted by a
//! thread-local counting global allocator).

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

use models::gantry6::{Gantry6, Gantry6Options, Gantry6Params};
use models::hgantry12::{Hgantry12, Hgantry12Options, Hgantry12Params};
use models::stage3::{Stage3, Stage3Options, Stage3Params};
use models::{ContinuousModel, DriveVoltages, Plant, PlantEffects, MAX_DRIVES};
use nalgebra::{SMatrix, SVector};

// ---------------------------------------------------------------------------------------
// Counting allocator: counts allocations made by the current thread only, so tests running
// in parallel on other threads do not disturb the count.

struct CountingAllocator;

thread_local! {
    static ALLOCATIONS_ON_THIS_THREAD: Cell<u64> = const { Cell::new(0) };
}

unsafe impl GlobalAlloc for CountingAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let _ = ALLOCATIONS_ON_THIS_THREAD.try_with(|count| count.set(count.get() + 1));
        // SAFETY: forwarded unchanged to the system allocator.
        unsafe { System.alloc(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: `ptr` came from `System.alloc` with this layout.
        unsafe { System.dealloc(ptr, layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        let _ = ALLOCATIONS_ON_THIS_THREAD.try_with(|count| count.set(count.get() + 1));
        // SAFETY: forwarded unchanged to the system allocator.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: CountingAllocator = CountingAllocator;

fn allocations_on_this_thread() -> u64 {
    ALLOCATIONS_ON_THIS_THREAD.with(Cell::get)
}

// ---------------------------------------------------------------------------------------
// A small seeded RNG (xorshift64*), so the suite needs no extra dependency.

struct XorShift64(u64);

impl XorShift64 {
    fn new(seed: u64) -> Self {
        Self(seed.max(1))
    }

    fn next_u64(&mut self) -> u64 {
        let mut x = self.0;
        x ^= x >> 12;
        x ^= x << 25;
        x ^= x >> 27;
        self.0 = x;
        x.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }

    /// Uniform in [-1, 1).
    fn symmetric_unit(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
    }
}

fn random_voltages(rng: &mut XorShift64, n_drives: usize, amplitude_v: f64) -> DriveVoltages {
    let mut voltages = DriveVoltages::default();
    for drive_idx in 0..n_drives {
        voltages.ud_v[drive_idx] = amplitude_v * rng.symmetric_unit();
        voltages.uq_v[drive_idx] = amplitude_v * rng.symmetric_unit();
    }
    voltages
}

// ---------------------------------------------------------------------------------------
// What each model supplies to the suite.

/// A model under test with the configurations the checks need.
struct Case<P, const N: usize> {
    /// The model with its seed parameters.
    nominal: P,
    /// Input amplitude for random inputs (volts, or command units for stage3).
    amplitude_v: f64,
    /// Control interval [s].
    dt_s: f64,
    /// No damping, no resistance, and an initial state holding energy.
    conservative: (P, SVector<f64, N>),
    /// Relative energy drift allowed over `n_energy_steps` steps.
    energy_rel_tol: f64,
    /// With damping, an initial state holding energy (None: no dissipation check).
    dissipative: Option<(P, SVector<f64, N>)>,
    /// A mirror-symmetric configuration with its state and input mirrors.
    symmetric: P,
    mirror_state: fn(&SVector<f64, N>) -> SVector<f64, N>,
    mirror_voltages: fn(&DriveVoltages) -> DriveVoltages,
    /// Points (state, input) where the Jacobian is checked; each model picks its range.
    jacobian_points: Vec<(SVector<f64, N>, DriveVoltages)>,
    /// The model with every plant effect it supports switched on (friction, cogging,
    /// ripple); the nominal model again for a model without effects.
    with_effects: P,
    /// Points (state, input) where the power balance is checked.
    power_points: Vec<(SVector<f64, N>, DriveVoltages)>,
}

fn state_of<P: Plant, const N: usize>(plant: &P) -> SVector<f64, N> {
    SVector::from_column_slice(plant.state())
}

const N_RANDOM_STEPS: u32 = 20_000;
const N_ENERGY_STEPS: u32 = 10_000;

fn check_finite_over_long_random_inputs<P: Plant + Clone, const N: usize>(case: &Case<P, N>) {
    let mut plant = case.nominal.clone();
    let n_drives = plant.info().n_drives;
    let mut rng = XorShift64::new(0xC0FFEE);
    let mut voltages = random_voltages(&mut rng, n_drives, case.amplitude_v);
    let mut encoders = [0.0; models::MAX_ENCODERS];
    let mut currents_d = [0.0; MAX_DRIVES];
    let mut currents_q = [0.0; MAX_DRIVES];
    for step_idx in 0..N_RANDOM_STEPS {
        // A new random input with probability 1/16 per interval (mean hold 16 intervals),
        // so the plant sees both steps and sustained inputs.
        if rng.next_u64().is_multiple_of(16) {
            voltages = random_voltages(&mut rng, n_drives, case.amplitude_v);
        }
        plant.advance(&voltages, case.dt_s);
        plant.encoder_positions_m(&mut encoders);
        plant.motor_currents_a(&mut currents_d, &mut currents_q);
        let all_finite = plant.state().iter().all(|x| x.is_finite())
            && encoders.iter().all(|x| x.is_finite())
            && currents_q.iter().all(|x| x.is_finite());
        assert!(
            all_finite,
            "non-finite after step {step_idx}: {:?}",
            plant.state()
        );
    }
    let expected_time_s = f64::from(N_RANDOM_STEPS) * case.dt_s;
    assert!((plant.time_s() - expected_time_s).abs() < 1e-9 * expected_time_s);
}

fn check_jacobian_against_finite_differences<P: Plant + ContinuousModel<N>, const N: usize>(
    case: &Case<P, N>,
) {
    check_jacobian_of(&case.nominal, case);
    check_jacobian_of(&case.with_effects, case);
}

fn check_jacobian_of<P: Plant + ContinuousModel<N>, const N: usize>(model: &P, case: &Case<P, N>) {
    let mut n_checked = 0;
    for (state, voltages) in &case.jacobian_points {
        let Some(analytic) = model.jacobian(0.0, state, voltages) else {
            continue;
        };
        let mut numeric = SMatrix::<f64, N, N>::zeros();
        for col in 0..N {
            let step = 1e-7 * (1.0 + state[col].abs());
            let mut plus = *state;
            let mut minus = *state;
            plus[col] += step;
            minus[col] -= step;
            let column = (model.derivative(0.0, &plus, voltages)
                - model.derivative(0.0, &minus, voltages))
                / (2.0 * step);
            numeric.set_column(col, &column);
        }
        let scale = 1.0 + analytic.abs().max();
        let worst = (analytic - numeric).abs().max();
        assert!(
            worst < 1e-6 * scale,
            "Jacobian off by {worst} (scale {scale}) at {state:?}"
        );
        n_checked += 1;
    }
    let provides = case
        .jacobian_points
        .first()
        .is_some_and(|(state, voltages)| model.jacobian(0.0, state, voltages).is_some());
    if provides {
        assert_eq!(n_checked, case.jacobian_points.len());
    }
}

/// `d/dt stored energy` along the model's own motion, by a central difference.
fn energy_rate_w<P: ContinuousModel<N>, const N: usize>(
    model: &P,
    state: &SVector<f64, N>,
    voltages: &DriveVoltages,
) -> f64 {
    let x_dot = model.derivative(0.0, state, voltages);
    let step_s = 1e-7;
    (model.stored_energy_j(0.0, &(state + x_dot * step_s))
        - model.stored_energy_j(0.0, &(state - x_dot * step_s)))
        / (2.0 * step_s)
}

/// One RK4 step of the state and, alongside, of the net work `int (in - dissipated) dt`:
/// RK4 on the system augmented by `W' = P_in - P_diss`.
fn rk4_step_with_work<P: ContinuousModel<N>, const N: usize>(
    model: &P,
    state: &SVector<f64, N>,
    voltages: &DriveVoltages,
    dt_s: f64,
) -> (SVector<f64, N>, f64) {
    let rates = |x: &SVector<f64, N>| {
        let flow = model.power_flow(0.0, x, voltages);
        (
            model.derivative(0.0, x, voltages),
            flow.input_w - flow.dissipated_w,
        )
    };
    let (k1, w1) = rates(state);
    let (k2, w2) = rates(&(state + k1 * (0.5 * dt_s)));
    let (k3, w3) = rates(&(state + k2 * (0.5 * dt_s)));
    let (k4, w4) = rates(&(state + k3 * dt_s));
    (
        state + (k1 + (k2 + k3) * 2.0 + k4) * (dt_s / 6.0),
        (w1 + 2.0 * (w2 + w3) + w4) * (dt_s / 6.0),
    )
}

fn check_power_balance_with_inputs<P: Plant + ContinuousModel<N> + Clone, const N: usize>(
    case: &Case<P, N>,
) {
    for model in [&case.nominal, &case.with_effects] {
        // At points: d/dt E = P_in - P_diss, with inputs that do work.
        let mut n_with_input_power = 0;
        for (state, voltages) in &case.power_points {
            let flow = model.power_flow(0.0, state, voltages);
            let rate_w = energy_rate_w(model, state, voltages);
            let balance_w = flow.input_w - flow.dissipated_w;
            let scale_w = flow.input_w.abs() + flow.dissipated_w.abs() + rate_w.abs() + 1e-9;
            assert!(
                (rate_w - balance_w).abs() < 1e-6 * scale_w,
                "{}: dE/dt = {rate_w} W, in - dissipated = {} - {} W at {state:?}",
                model.info().model,
                flow.input_w,
                flow.dissipated_w
            );
            if flow.input_w.abs() > 1e-3 * scale_w {
                n_with_input_power += 1;
            }
        }
        assert!(
            n_with_input_power > case.power_points.len() / 2,
            "the inputs must do work at most points"
        );
        // Integrated over a driven trajectory: E(T) - E(0) = int (P_in - P_diss) dt.
        let mut rng = XorShift64::new(21);
        let n_drives = model.info().n_drives;
        let mut state = case.power_points[0].0;
        let energy_start_j = model.stored_energy_j(0.0, &state);
        let mut work_j = 0.0;
        let mut voltages = random_voltages(&mut rng, n_drives, case.amplitude_v);
        for step_idx in 0..4000 {
            if step_idx % 200 == 0 {
                voltages = random_voltages(&mut rng, n_drives, case.amplitude_v);
            }
            let (next, work) = rk4_step_with_work(model, &state, &voltages, case.dt_s / 8.0);
            state = next;
            work_j += work;
        }
        let change_j = model.stored_energy_j(0.0, &state) - energy_start_j;
        let scale_j = change_j.abs() + work_j.abs() + energy_start_j.abs() + 1e-9;
        assert!(
            (change_j - work_j).abs() < 1e-7 * scale_j,
            "{}: energy change {change_j} J, net work {work_j} J",
            model.info().model
        );
    }
}

fn check_energy_conserved_without_losses<P: Plant + ContinuousModel<N> + Clone, const N: usize>(
    case: &Case<P, N>,
) {
    let (mut plant, initial) = (case.conservative.0.clone(), case.conservative.1);
    plant.set_state(initial.as_slice());
    let energy_start_j = plant.stored_energy_j(0.0, &initial);
    assert!(energy_start_j > 0.0, "the initial state must hold energy");
    let zero = DriveVoltages::default();
    let mut worst_rel = 0.0_f64;
    for _ in 0..N_ENERGY_STEPS {
        plant.advance(&zero, case.dt_s);
        let energy_j = plant.stored_energy_j(plant.time_s(), &state_of(&plant));
        worst_rel = worst_rel.max((energy_j - energy_start_j).abs() / energy_start_j);
    }
    assert!(
        worst_rel < case.energy_rel_tol,
        "energy drift {worst_rel:e} > {:e}",
        case.energy_rel_tol
    );
}

fn check_energy_decays_with_damping<P: Plant + ContinuousModel<N> + Clone, const N: usize>(
    case: &Case<P, N>,
) {
    let Some((plant, initial)) = &case.dissipative else {
        return;
    };
    let mut plant = plant.clone();
    plant.set_state(initial.as_slice());
    let zero = DriveVoltages::default();
    let mut energy_before_j = plant.stored_energy_j(0.0, initial);
    let energy_start_j = energy_before_j;
    for step_idx in 0..N_ENERGY_STEPS {
        plant.advance(&zero, case.dt_s);
        let energy_j = plant.stored_energy_j(plant.time_s(), &state_of(&plant));
        assert!(
            energy_j <= energy_before_j * (1.0 + 1e-9),
            "energy rose at step {step_idx}: {energy_before_j} -> {energy_j}"
        );
        energy_before_j = energy_j;
    }
    assert!(
        energy_before_j < 0.9 * energy_start_j,
        "damping must remove energy"
    );
}

fn check_mirror_symmetry<P: Plant + Clone, const N: usize>(case: &Case<P, N>) {
    let mut rng = XorShift64::new(42);
    let mut original = case.symmetric.clone();
    let mut mirrored = case.symmetric.clone();
    let mut initial = SVector::<f64, N>::zeros();
    for value in initial.iter_mut() {
        *value = 1e-3 * rng.symmetric_unit();
    }
    original.set_state(initial.as_slice());
    mirrored.set_state((case.mirror_state)(&initial).as_slice());
    let n_drives = original.info().n_drives;
    for _ in 0..2000 {
        let voltages = random_voltages(&mut rng, n_drives, case.amplitude_v);
        original.advance(&voltages, case.dt_s);
        mirrored.advance(&(case.mirror_voltages)(&voltages), case.dt_s);
    }
    let expected = (case.mirror_state)(&state_of(&original));
    let actual: SVector<f64, N> = state_of(&mirrored);
    let scale = 1.0 + expected.abs().max();
    assert!(
        (expected - actual).abs().max() < 1e-9 * scale,
        "mirror of the run {expected:?} != mirrored run {actual:?}"
    );

    // A symmetric start driven by symmetric inputs stays exactly on the symmetric subspace.
    let mut plant = case.symmetric.clone();
    for _ in 0..2000 {
        let voltages = random_voltages(&mut rng, n_drives, case.amplitude_v);
        let mirror = (case.mirror_voltages)(&voltages);
        let mut symmetric_voltages = DriveVoltages::default();
        for drive_idx in 0..MAX_DRIVES {
            symmetric_voltages.ud_v[drive_idx] =
                0.5 * (voltages.ud_v[drive_idx] + mirror.ud_v[drive_idx]);
            symmetric_voltages.uq_v[drive_idx] =
                0.5 * (voltages.uq_v[drive_idx] + mirror.uq_v[drive_idx]);
        }
        plant.advance(&symmetric_voltages, case.dt_s);
    }
    let state: SVector<f64, N> = state_of(&plant);
    let asymmetry = (state - (case.mirror_state)(&state)).abs().max();
    assert!(
        asymmetry < 1e-12 * (1.0 + state.abs().max()),
        "asymmetry {asymmetry} in {state:?}"
    );
}

fn check_determinism<P: Plant + Clone, const N: usize>(case: &Case<P, N>) {
    let run = || {
        let mut plant = case.nominal.clone();
        let mut rng = XorShift64::new(7);
        let n_drives = plant.info().n_drives;
        for _ in 0..3000 {
            plant.advance(
                &random_voltages(&mut rng, n_drives, case.amplitude_v),
                case.dt_s,
            );
        }
        plant.state().to_vec()
    };
    let first = run();
    let second = run();
    assert!(
        first
            .iter()
            .zip(&second)
            .all(|(a, b)| a.to_bits() == b.to_bits()),
        "runs differ"
    );
    // Same through the factory: two independently built plants agree bit for bit.
    let name = case.nominal.info().model;
    let mut built = [0, 1].map(|_| models::build(name, &models::BuildOptions::default()).unwrap());
    let mut rng = XorShift64::new(9);
    for _ in 0..500 {
        let voltages = random_voltages(&mut rng, case.nominal.info().n_drives, case.amplitude_v);
        for plant in built.iter_mut() {
            plant.advance(&voltages, case.dt_s);
        }
    }
    assert_eq!(built[0].state(), built[1].state());
}

fn check_advance_does_not_allocate<P: Plant + Clone, const N: usize>(case: &Case<P, N>) {
    let mut plant = case.nominal.clone();
    let mut rng = XorShift64::new(3);
    let n_drives = plant.info().n_drives;
    let inputs: Vec<DriveVoltages> = (0..200)
        .map(|_| random_voltages(&mut rng, n_drives, case.amplitude_v))
        .collect();
    let mut encoders = [0.0; models::MAX_ENCODERS];
    let before = allocations_on_this_thread();
    for voltages in &inputs {
        plant.advance(voltages, case.dt_s);
        plant.encoder_positions_m(&mut encoders);
    }
    let after = allocations_on_this_thread();
    assert_eq!(
        after - before,
        0,
        "advance allocated {} times",
        after - before
    );
    // The counter works: a Vec allocation is seen.
    let probe = vec![1u8; 16];
    assert!(allocations_on_this_thread() > after, "{probe:?}");
}

fn check_substeps_converge<P: Plant + Clone, const N: usize>(
    case: &Case<P, N>,
    with_substeps: fn(u32) -> P,
) {
    // Integrating the same inputs with 2, 4 and 8 substeps: errors fall like RK4's.
    let run = |substeps: u32| {
        let mut plant = with_substeps(substeps);
        let mut rng = XorShift64::new(11);
        let n_drives = plant.info().n_drives;
        for _ in 0..200 {
            plant.advance(
                &random_voltages(&mut rng, n_drives, case.amplitude_v),
                case.dt_s,
            );
        }
        state_of::<P, N>(&plant)
    };
    let reference = run(32);
    let error_2 = (run(1) - reference).abs().max();
    let error_4 = (run(2) - reference).abs().max();
    assert!(
        error_4 < error_2 / 8.0 || error_2 < 1e-12,
        "1 substep: {error_2:e}, 2 substeps: {error_4:e}"
    );
}

macro_rules! conformance_suite {
    ($module:ident, $plant:ty, $n:expr, $case:expr, $with_substeps:expr) => {
        mod $module {
            use super::*;

            fn case() -> Case<$plant, $n> {
                $case
            }

            #[test]
            fn state_stays_finite_over_a_long_random_input_sequence() {
                check_finite_over_long_random_inputs(&case());
            }

            #[test]
            fn analytic_jacobian_matches_finite_differences() {
                check_jacobian_against_finite_differences(&case());
            }

            #[test]
            fn energy_is_conserved_without_damping_resistance_and_inputs() {
                check_energy_conserved_without_losses(&case());
            }

            #[test]
            fn energy_never_rises_with_damping_and_no_inputs() {
                check_energy_decays_with_damping(&case());
            }

            #[test]
            fn power_in_equals_losses_plus_rate_of_stored_energy_with_inputs() {
                check_power_balance_with_inputs(&case());
            }

            #[test]
            fn mirrored_configuration_gives_the_mirrored_run() {
                check_mirror_symmetry(&case());
            }

            #[test]
            fn two_runs_with_the_same_inputs_are_bit_identical() {
                check_determinism(&case());
            }

            #[test]
            fn advance_does_not_allocate() {
                check_advance_does_not_allocate(&case());
            }

            #[test]
            fn more_substeps_converge_at_rk4_rate() {
                check_substeps_converge(&case(), $with_substeps);
            }
        }
    };
}

// ---------------------------------------------------------------------------------------
// gantry6

fn gantry6(params: Gantry6Params, l1_m: f64, substeps: u32) -> Gantry6 {
    let options = Gantry6Options {
        l1_m,
        substeps,
        load_trajectory: None,
    };
    Gantry6::new(params, options).unwrap()
}

/// Table 1 without damping and resistance: with the electrical power `(k_t/k_e) u i` of the
/// datasheet constants, the seed-000 model conserves its energy.
fn gantry6_lossless() -> Gantry6Params {
    let mut params = Gantry6Params::table1();
    params.damping1_n_s_per_m = 0.0;
    params.damping2_n_s_per_m = 0.0;
    params.resistance1_ohm = 0.0;
    params.resistance2_ohm = 0.0;
    params
}

/// Every plant effect on, different per drive, so that a mix-up of drives shows.
fn effects(n_drives: usize) -> PlantEffects {
    PlantEffects {
        coulomb_friction_n: [5.0, 3.0, 2.0][..n_drives].to_vec(),
        cogging_force_n: [2.0, 1.0, 0.5][..n_drives].to_vec(),
        thrust_ripple: [0.05, 0.03, 0.02][..n_drives].to_vec(),
        ..PlantEffects::default()
    }
}

fn gantry6_case() -> Case<Gantry6, 6> {
    let initial = SVector::<f64, 6>::from_column_slice(&[0.0, 1e-4, 0.1, -0.05, 1.0, -0.5]);
    let mut rng = XorShift64::new(5);
    let jacobian_points = (0..5)
        .map(|_| {
            let state = SVector::<f64, 6>::from_fn(|_, _| rng.symmetric_unit());
            (state, random_voltages(&mut rng, 2, 50.0))
        })
        .collect();
    let mut with_effects = Gantry6Params::table1();
    with_effects.effects = effects(2);
    let power_points = (0..8)
        .map(|_| {
            let mut state = SVector::<f64, 6>::from_fn(|_, _| rng.symmetric_unit());
            state[0] *= 1e-2;
            state[1] *= 1e-2;
            (state, random_voltages(&mut rng, 2, 50.0))
        })
        .collect();
    Case {
        nominal: gantry6(Gantry6Params::table1(), 0.2, 4),
        amplitude_v: 50.0,
        dt_s: 1e-4,
        conservative: (gantry6(gantry6_lossless(), 0.3, 4), initial),
        energy_rel_tol: 1e-6,
        dissipative: Some((gantry6(Gantry6Params::table1(), 0.3, 4), initial)),
        symmetric: gantry6(Gantry6Params::table1(), 0.4, 4),
        mirror_state: |x| {
            SVector::<f64, 6>::from_column_slice(&[x[1], x[0], x[3], x[2], x[5], x[4]])
        },
        mirror_voltages: |v| {
            let mut mirrored = *v;
            mirrored.uq_v.swap(0, 1);
            mirrored.ud_v.swap(0, 1);
            mirrored
        },
        jacobian_points,
        with_effects: gantry6(with_effects, 0.2, 4),
        power_points,
    }
}

conformance_suite!(
    gantry6_conformance,
    Gantry6,
    6,
    gantry6_case(),
    |substeps| gantry6(Gantry6Params::table1(), 0.2, substeps)
);

// ---------------------------------------------------------------------------------------
// hgantry12

fn hgantry12(params: Hgantry12Params, load_position_m: Option<f64>, substeps: u32) -> Hgantry12 {
    let options = Hgantry12Options {
        substeps,
        load_position_m,
    };
    Hgantry12::new(params, options).unwrap()
}

/// Unbalanced movers, an offset head and salient motors exercise every nonlinear term.
fn hgantry12_unbalanced(lossless: bool) -> Hgantry12Params {
    let mut params = Hgantry12Params::table1();
    params.mass_mover1_kg = 4.0;
    params.head_offset_m = 0.03;
    params.inductance_d_h = [4.0e-3, 4.5e-3, 5.0e-3];
    params.joint_damping_n_m_s_per_rad = 2.0;
    if lossless {
        params.resistance_ohm = [0.0; 3];
        params.rail_damping1_n_s_per_m = 0.0;
        params.rail_damping2_n_s_per_m = 0.0;
        params.head_damping_n_s_per_m = 0.0;
        params.joint_damping_n_m_s_per_rad = 0.0;
    }
    params
}

fn hgantry12_case() -> Case<Hgantry12, 12> {
    // Large angle and rates on purpose: the model is exact for any Theta, and only large
    // angles make the sin/cos terms big enough for the energy balance to expose errors.
    let initial = SVector::<f64, 12>::from_column_slice(&[
        0.05, 0.3, 0.1, 0.2, 5.0, -0.3, 0.4, 1.5, -0.3, -1.0, 0.2, 0.8,
    ]);
    let mut rng = XorShift64::new(17);
    let power_points = (0..8)
        .map(|_| {
            let mut state = initial;
            for value in state.iter_mut() {
                *value *= 1.0 + 0.5 * rng.symmetric_unit();
            }
            (state, random_voltages(&mut rng, 3, 50.0))
        })
        .collect();
    let mut with_effects = hgantry12_unbalanced(false);
    with_effects.effects = effects(3);
    Case {
        nominal: hgantry12(Hgantry12Params::table1(), Some(0.25), 4),
        amplitude_v: 50.0,
        dt_s: 1e-4,
        conservative: (hgantry12(hgantry12_unbalanced(true), None, 8), initial),
        energy_rel_tol: 1e-7,
        dissipative: Some((hgantry12(hgantry12_unbalanced(false), None, 4), initial)),
        symmetric: {
            // Offset head kept: the mirror X -> X, Theta -> -Theta, Y -> -Y preserves it.
            let mut params = Hgantry12Params::table1();
            params.head_offset_m = 0.03;
            hgantry12(params, None, 4)
        },
        mirror_state: |x| {
            SVector::<f64, 12>::from_column_slice(&[
                x[0], -x[1], -x[2], x[3], -x[4], -x[5], x[8], x[9], x[6], x[7], x[10], -x[11],
            ])
        },
        mirror_voltages: |v| {
            let mut mirrored = *v;
            mirrored.ud_v.swap(0, 1);
            mirrored.uq_v.swap(0, 1);
            mirrored.uq_v[2] = -v.uq_v[2];
            mirrored
        },
        // No analytic Jacobian yet: the check verifies that none is claimed.
        jacobian_points: vec![(initial, DriveVoltages::default())],
        with_effects: hgantry12(with_effects, Some(0.25), 4),
        power_points,
    }
}

conformance_suite!(
    hgantry12_conformance,
    Hgantry12,
    12,
    hgantry12_case(),
    |substeps| hgantry12(Hgantry12Params::table1(), Some(0.25), substeps)
);

// ---------------------------------------------------------------------------------------
// stage3

fn stage3(params: Stage3Params, substeps: u32) -> Stage3 {
    Stage3::new(params, Stage3Options { substeps }).unwrap()
}

fn stage3_case() -> Case<Stage3, 9> {
    // No lag state: without forces the free mover keeps its kinetic energy exactly.
    let initial = SVector::<f64, 9>::from_column_slice(&[
        1e-4, 2e-4, -1e-4, 1e-3, -2e-3, 3e-3, 0.0, 0.0, 0.0,
    ]);
    let mut rng = XorShift64::new(13);
    let jacobian_points: Vec<(SVector<f64, 9>, DriveVoltages)> = (0..5)
        .map(|_| {
            // Displacements well inside the +-2 mm polynomial range (and off its edge).
            let mut state = SVector::<f64, 9>::zeros();
            state[0] = 5e-4 * rng.symmetric_unit();
            state[1] = 3e-3 * rng.symmetric_unit();
            state[2] = 3e-3 * rng.symmetric_unit();
            for idx in 3..9 {
                state[idx] = rng.symmetric_unit();
            }
            (state, random_voltages(&mut rng, 3, 1.0))
        })
        .collect();
    let power_points: Vec<_> = jacobian_points.clone();
    Case {
        nominal: stage3(Stage3Params::table1(), 4),
        amplitude_v: 1.0,
        dt_s: 1e-4,
        conservative: (stage3(Stage3Params::table1(), 4), initial),
        energy_rel_tol: 1e-12,
        dissipative: None,
        symmetric: stage3(Stage3Params::nominal(), 4),
        mirror_state: |x| {
            SVector::<f64, 9>::from_column_slice(&[
                x[0], x[1], -x[2], x[3], x[4], -x[5], x[6], x[8], x[7],
            ])
        },
        mirror_voltages: |v| {
            let mut mirrored = *v;
            mirrored.uq_v.swap(1, 2);
            mirrored.ud_v.swap(1, 2);
            mirrored
        },
        jacobian_points,
        // The stage has no plant effects (voice coils without guides).
        with_effects: stage3(Stage3Params::table1(), 4),
        power_points,
    }
}

conformance_suite!(stage3_conformance, Stage3, 9, stage3_case(), |substeps| {
    stage3(Stage3Params::table1(), substeps)
});
