//! `vcan-suite`: the test cases that need real vcan; run by `tests/tests/vcan.rs` natively or in the VM.
//!
//! Not run by `cargo test` directly (it is a `[[bin]]`): the `vcan` integration
//! test runs it on this kernel when it has vcan, otherwise inside the qemu VM
//! (tests/vm/), and asserts that every case passed. Add cases to a module here
//! and list them in `CASES`. Usage: `vcan-suite [--list] [--exact] [--tool NAME=PATH]...
//! [FILTER...]`; the cases against independent CAN tools (`python`, `can_utils`) find them
//! through `--tool` (python, python-site, python-scripts, eds, can-utils).

mod bench;
mod bus;
mod can_utils;
mod closed_loop;
mod hil_test;
mod python;
mod smoke;

use tests::vm::suite::{self, Case};

/// Every case, in run order.
const CASES: &[Case] = &[
    (
        "vcan0_two_sockets_loopback",
        smoke::vcan0_two_sockets_loopback,
    ),
    (
        "vcan1_is_isolated_from_vcan0",
        smoke::vcan1_is_isolated_from_vcan0,
    ),
    (
        "missing_interface_is_enodev",
        smoke::missing_interface_is_enodev,
    ),
    (
        "dev_shm_is_tmpfs_and_mmapable",
        smoke::dev_shm_is_tmpfs_and_mmapable,
    ),
    (
        "canopen_boot_and_state_machine_over_vcan",
        bus::canopen_boot_and_state_machine_over_vcan,
    ),
    (
        "canopen_cyclic_exchange_over_vcan",
        bus::canopen_cyclic_exchange_over_vcan,
    ),
    (
        "canopen_heartbeat_loss_faults_drives_over_vcan",
        bus::canopen_heartbeat_loss_faults_drives_over_vcan,
    ),
    (
        "canopen_malformed_frame_flood_is_counted_over_vcan",
        bus::canopen_malformed_frame_flood_is_counted_over_vcan,
    ),
    ("closed_loop_over_can", closed_loop::closed_loop_over_can),
    (
        "drive_fault_mid_run_is_recovered_over_can",
        closed_loop::drive_fault_mid_run_is_recovered_over_can,
    ),
    (
        "closed_loop_realtime_over_can",
        closed_loop::closed_loop_realtime_over_can,
    ),
    (
        "closed_loop_bus_clocked_over_can",
        closed_loop::closed_loop_bus_clocked_over_can,
    ),
    (
        "stopped_drive_is_rebooted_mid_run_over_can",
        closed_loop::stopped_drive_is_rebooted_mid_run_over_can,
    ),
    (
        "all_drives_stopped_mid_run_ends_the_run_with_a_fault_over_can",
        closed_loop::all_drives_stopped_mid_run_ends_the_run_with_a_fault_over_can,
    ),
    (
        "hil_test_runs_can_scenarios_with_junit",
        hil_test::hil_test_runs_can_scenarios_with_junit,
    ),
    (
        "bench_can_reports_vcan_next_to_shm_round_trips",
        bench::bench_can_reports_vcan_next_to_shm_round_trips,
    ),
    (
        "python_canopen_master_runs_the_drive_sim_over_vcan",
        python::python_canopen_master_runs_the_drive_sim_over_vcan,
    ),
    (
        "our_master_runs_python_canopen_drives_over_vcan",
        python::our_master_runs_python_canopen_drives_over_vcan,
    ),
    (
        "cangen_flood_is_counted_while_the_loop_runs_over_can",
        can_utils::cangen_flood_is_counted_while_the_loop_runs_over_can,
    ),
    (
        "candump_log_replayed_with_canplayer_into_the_drive_sim",
        can_utils::candump_log_replayed_with_canplayer_into_the_drive_sim,
    ),
];

fn main() -> std::process::ExitCode {
    suite::main(CASES)
}
