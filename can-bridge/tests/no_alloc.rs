//! The cycle (master and drives exchanging SYNC, PDOs, heartbeats) never allocates.

mod common;

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicU64, Ordering};

use can_bridge::bus::LoopbackBus;
use can_bridge::drive::{DriveMeasurement, VoltageCommand};
use can_bridge::timing::BusTiming;
use common::Rig;

struct CountingAllocator;

static N_ALLOCATIONS: AtomicU64 = AtomicU64::new(0);

thread_local! {
    static COUNTING: Cell<bool> = const { Cell::new(false) };
}

unsafe impl GlobalAlloc for CountingAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if COUNTING.with(Cell::get) {
            N_ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        }
        // SAFETY: forwarded unchanged to the system allocator.
        unsafe { System.alloc(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: `ptr` came from `alloc` above, i.e. from the system allocator.
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static ALLOCATOR: CountingAllocator = CountingAllocator;

#[test]
fn a_thousand_cycles_with_two_drives_allocate_nothing() {
    let mut rig = Rig::new(&[1, 2], LoopbackBus::with_timing(BusTiming::new(1_000_000)));
    rig.keep_trace = false;
    rig.boot(50);
    assert!(rig.master.all_enabled());
    let voltages = [VoltageCommand {
        ud_v: 1.0,
        uq_v: -2.0,
    }; 2];
    // Warm-up: queues reach their working size.
    for _ in 0..100 {
        rig.cycle(&voltages);
    }
    COUNTING.with(|c| c.set(true));
    for cycle in 0..1_000u32 {
        rig.set_measurement(
            0,
            DriveMeasurement {
                position_counts: i64::from(cycle) * 10,
                current_q_a: 0.25,
                ..DriveMeasurement::default()
            },
        );
        rig.cycle(&voltages);
        let _ = rig.bus.end_cycle(rig.period_ns);
        while rig.master.pop_event().is_some() {}
        for drive in &mut rig.drives {
            while drive.pop_event().is_some() {}
        }
    }
    COUNTING.with(|c| c.set(false));
    assert!(rig.master.cycle_complete());
    assert_eq!(N_ALLOCATIONS.load(Ordering::Relaxed), 0);
}
