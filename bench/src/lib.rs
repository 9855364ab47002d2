//! Benchmarks (`hil bench ...`) that print tables (and JSON with `--json`), each compared
//! against a baseline measured in the same run.
//!
//! - `hil bench transport`: Sample/Command ping-pong between two processes over our runtime's
//!   path (one row per wait strategy), raw iceoryx2, a Unix datagram socket, UDP, a
//!   shared-memory seqlock (the physical limit), and through the Zenoh bridges on loopback.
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
//! - `hil bench sdk`: the round trip of a controller written with each SDK (Rust, C,
//!   Python) next to the built-in controller.
//!
//! Benchmarks print what they measure; nothing here asserts on timing.
//!
//! # Modules
//!
//! ```text
//! scaling     -> transport, harness
//! transport   -> chunk_seqlock, seqlock, zenoh, harness
//! zenoh       -> transport (its peer), harness
//! chunk_seqlock -> seqlock, harness
//! seqlock     -> harness
//! can         -> harness
//! closed_loop -> baseline, harness
//! baseline    -> (no module of this crate)
//! model       -> (no module of this crate)
//! harness     -> (no module of this crate; inside it round_trip -> endpoint, peer and
//!                 raw -> endpoint)
//! ```
//!
//! Each line names what a module uses; there are no cycles. `harness` is at the
//! bottom and imports no benchmark: the `Endpoint` trait, our runtime's endpoint, plain
//! iceoryx2 ports, starting peers and the pipe to them, the measuring loop and the
//! Sample/Command ping-pong, table cells. `transport` owns the transports compared and the
//! `hil bench peer` process; `scaling` reuses that peer for its controller fan-out (its
//! `--wait` is a `hil-*` transport). `seqlock` is the transport benchmark's shared-memory
//! baseline; `chunk_seqlock` puts its slot inside iceoryx2 chunks. `model` uses only the `models` crate.
#![deny(missing_docs)]

mod baseline;
mod breakdown;
mod can;
mod chunk_seqlock;
mod closed_loop;
mod harness;
mod model;
mod scaling;
mod sdk;
mod seqlock;
mod transport;
mod zenoh;

pub use breakdown::{run_breakdown, BreakdownArgs};
pub use can::{run_can, run_can_peer, CanArgs, CanPeerArgs};
pub use closed_loop::{run_loop, LoopArgs};
pub use model::{run_model, ModelArgs};
pub use scaling::{run_payload_peer, run_scaling, PayloadPeerArgs, ScalingArgs};
pub use sdk::{run_sdk, SdkArgs};
pub use transport::{run_peer, run_transport, PeerArgs, TransportArgs};
