//! plant-server: steps a plant model at a configured rate and exchanges Samples and Commands
//! with controller processes over iceoryx2 shared memory.
//!
//! - [`authority`]: which command publishers may command (start handshake, id binding).
//! - [`io`]: encoder quantization, current noise, measurement delay, voltage saturation.
//! - [`cycle`]: one cycle as pure functions (which commands count, the piecewise
//!   integration, the Sample and Telemetry), shared with `hil replay`.
//! - [`server`]: the cycle loop (realtime and lockstep).
//! - [`cli`]: the `plant-server` command line, shared by the `plant-server` binary and
//!   `hil plant-server`.
#![deny(missing_docs)]

pub mod authority;
pub mod cli;
pub mod cycle;
pub mod io;
pub mod server;
