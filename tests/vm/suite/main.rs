//! `vcan-suite`: the test cases that need real vcan; run by `tests/tests/vcan.rs` natively or in the VM.
//!
//! Not run by `cargo test` directly (it is a `[[bin]]`): the `vcan` integration
//! test runs it on this kernel when it has vcan, otherwise inside the qemu VM
//! (tests/vm/), and asserts that every case passed. Add cases to a module here
//! and list them in `CASES`. Usage: `vcan-suite [--list] [--exact] [FILTER...]`.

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
];

fn main() -> std::process::ExitCode {
    suite::main(CASES)
}
