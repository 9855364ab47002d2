//! Benchmarks (`hil bench ...`) that print tables (and JSON with `--json`), each compared
//! against a baseline measured in the same run.
//!
//! - `hil bench transport`: Sample/Command ping-pong between two processes over our runtime's
//!   path (one row per wait strategy), raw iceoryx2, a Unix datagram socket, UDP and a
//!   shared-memory seqlock (the physical limit).
//! - `hil bench can`: a CANopen bus cycle over SocketCAN (vcan) between the real master and
//!   drive nodes in two processes, next to the shared-memory round trip between the same
//!   processes, plus the computed wire time of the cycle's frames on a real bus.
//! - `hil bench loop`: the full closed loop (`hil run`) at several realtime rates, plus
//!   lockstep throughput.
//! - `hil bench scaling`: round trip and CPU against the number of controller processes
//!   (fan-out over our runtime) and against the payload size (iceoryx2 zero-copy vs a Unix
//!   stream socket).
//!
//! - `hil bench model`: ns per RK4 step of each plant model.
//!
//! Benchmarks print what they measure; nothing here asserts on timing.
#![deny(missing_docs)]

mod can;
mod closed_loop;
mod model;
mod scaling;
mod seqlock;
mod transport;

pub use can::{run_can, run_can_peer, CanArgs, CanPeerArgs};
pub use closed_loop::{run_loop, LoopArgs};
pub use model::{run_model, ModelArgs};
pub use scaling::{run_payload_peer, run_scaling, PayloadPeerArgs, ScalingArgs};
pub use transport::{run_peer, run_transport, PeerArgs, TransportArgs};

use runtime::clock::process_cpu_ns;

/// The 1, 5 and 15 minute load averages (`/proc/loadavg`), for the table headers; empty
/// if unreadable.
fn load_average() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .map(|text| {
            text.split_whitespace()
                .take(3)
                .collect::<Vec<_>>()
                .join(" ")
        })
        .unwrap_or_default()
}

/// Microseconds with one decimal, for table cells.
fn us(value_ns: u64) -> String {
    format!("{:.1}", value_ns as f64 / 1000.0)
}
