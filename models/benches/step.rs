//! Criterion bench: wall-clock time of one RK4 step (one `advance` with one substep) per model.
//!
//! Run with `cargo bench -p models --bench step`; criterion prints the time per iteration,
//! which is ns per RK4 step. The target for hgantry12 is < 1 us per step. `gantry6` is the
//! baseline measured in the same run (a 6x6 matrix-vector product per stage).

use criterion::{black_box, criterion_group, criterion_main, Criterion};
use models::{build, BuildOptions, DriveVoltages, MODEL_NAMES};

fn rk4_step_per_model(c: &mut Criterion) {
    let mut group = c.benchmark_group("rk4_step");
    for name in MODEL_NAMES {
        let opts = BuildOptions {
            substeps: 1,
            ..BuildOptions::default()
        };
        let mut plant = build(name, &opts).expect("every listed model builds with defaults");
        let mut voltages = DriveVoltages::default();
        for drive_idx in 0..plant.info().n_drives {
            voltages.uq_v[drive_idx] = 1.0 + drive_idx as f64;
            voltages.ud_v[drive_idx] = 0.1;
        }
        group.bench_function(*name, |bencher| {
            bencher.iter(|| plant.advance(black_box(&voltages), black_box(1e-5)));
        });
    }
    group.finish();
}

criterion_group!(benches, rk4_step_per_model);
criterion_main!(benches);
