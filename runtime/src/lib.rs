//! gantry-hil runtime: the bottom layer every process shares.
//!
//! - [`wire`]: the only types that cross a process boundary (Sample, Command, Telemetry).
//! - [`names`] and [`ipc`]: iceoryx2 services per plant instance, sized so nothing is
//!   silently dropped.
//! - [`clock`] and [`wait`]: absolute-deadline pacing, real-time setup, wait strategies.
//! - [`stats`]: HDR latency histograms; [`report`]: the run report every tool prints.
//! - [`scenario`]: scenario files and their validation.
//!
//! Architecture invariant: `runtime` depends on no other crate of the workspace.
#![deny(missing_docs)]

pub mod clock;
pub mod ipc;
pub mod names;
pub mod report;
pub mod scenario;
pub mod signals;
pub mod stats;
pub mod wait;
pub mod wire;

pub use iceoryx2;
