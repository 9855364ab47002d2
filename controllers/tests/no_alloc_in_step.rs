//! `ControlLaw::step` never allocates: a counting global allocator watches this thread.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

use controllers::factory::{build_law, LawContext, LAW_NAMES};
use controllers::law::{ControlInput, ControlOutput};
use controllers::reference::{ReferenceConfig, ReferencePoint};

struct CountingAllocator;

thread_local! {
    static COUNTING: Cell<bool> = const { Cell::new(false) };
    static ALLOCATIONS: Cell<usize> = const { Cell::new(0) };
}

fn note_allocation() {
    // try_with: the thread-locals may already be gone while a thread shuts down.
    let _ = COUNTING.try_with(|counting| {
        if counting.get() {
            let _ = ALLOCATIONS.try_with(|n| n.set(n.get() + 1));
        }
    });
}

// SAFETY: every call is forwarded unchanged to the system allocator.
unsafe impl GlobalAlloc for CountingAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        note_allocation();
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        note_allocation();
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        note_allocation();
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: CountingAllocator = CountingAllocator;

fn count_allocations(f: impl FnOnce()) -> usize {
    ALLOCATIONS.with(|n| n.set(0));
    COUNTING.with(|c| c.set(true));
    f();
    COUNTING.with(|c| c.set(false));
    ALLOCATIONS.with(|n| n.get())
}

/// A context each law accepts: the gantry laws on gantry6, the seed 003 decoupling laws on
/// stage3 (`decoupled-k2` with estimate-like parameters), `flatness` on hgantry12.
fn context_and_params(name: &str) -> (LawContext, toml::Table) {
    let mut ctx = LawContext::gantry6(1e-4, 1e-7, 0.2);
    let mut params = toml::Table::new();
    if name.starts_with("decoupled-") {
        ctx.model = "stage3".to_string();
        ctx.drives = vec![0, 1, 2];
        if name == "decoupled-k2" {
            params = toml::from_str(
                "tau2 = [4e-7, 2e-7, 6e-7]\ntau1 = [2e-3, 2e-3, 2e-3]\n\
                 theta0 = [[0.05, -0.4, 0.0], [0.02, 0.2, -0.4], [0.02, 0.2, 0.4]]\n\
                 gain_poly = [[-8.8, -3e4], [-9.4, -4e4], [-13.1, -2e4]]",
            )
            .unwrap();
        }
    } else if name == "flatness" {
        ctx.model = "hgantry12".to_string();
        ctx.drives = vec![0, 1, 2];
    }
    (ctx, params)
}

#[test]
fn no_law_allocates_in_step_or_reset_and_no_reference_in_evaluate() {
    // The counter works: a Vec allocation is seen.
    assert_eq!(
        count_allocations(|| drop(std::hint::black_box(vec![1u8; 16]))),
        1
    );

    let references: Vec<_> = [
        "kind = \"step34\"",
        "kind = \"ramp33\"",
        "kind = \"step\"\namplitude = [1e-4, 0, 1e-4]\nstart_s = 0.01\nend_s = 0.02",
        "kind = \"jerk-limited\"\ndistance = [0.1, 0.1]\nmax_velocity_m_s = 1\nmax_acceleration_m_s2 = 20\nmax_jerk_m_s3 = 2000",
    ]
    .iter()
    .map(|text| {
        let table: toml::Table = toml::from_str(text).unwrap();
        ReferenceConfig::from_table(&table).unwrap().build().unwrap()
    })
    .collect();

    for &name in LAW_NAMES {
        let (ctx, params) = context_and_params(name);
        let mut law = build_law(name, &params, &ctx).unwrap();
        for reference in &references {
            let mut point = ReferencePoint::default();
            let mut out = ControlOutput::default();
            let n = count_allocations(|| {
                for k in 0..2000i64 {
                    let t = k as f64 * 1e-4;
                    reference.evaluate(t, &mut point);
                    let counts = [k * 3, k * 3 - (k % 7), k * 2];
                    let currents = [0.01 * (k % 5) as f64, -0.02, 0.01];
                    let input = ControlInput {
                        time_s: t,
                        period_s: 1e-4,
                        encoder_counts: &counts,
                        encoder_resolution_m: 1e-7,
                        current_d_a: &[0.0, 0.0, 0.0],
                        current_q_a: &currents,
                        reference: &point,
                    };
                    law.step(&input, &mut out);
                }
                law.reset();
            });
            assert_eq!(n, 0, "{name} allocated {n} times");
            assert!(out.uq_v.iter().all(|u| u.is_finite()), "{name}");
        }
    }
}
