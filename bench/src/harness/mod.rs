//! What the benchmarks share, at the bottom of the crate: no module here imports a
//! benchmark.
//!
//! - [`endpoint`]: the [`endpoint::Endpoint`] trait (one side of a Sample/Command
//!   transport), the receive timeout, and the endpoint on our runtime's path.
//! - [`raw`]: plain iceoryx2 ports, busy polling.
//! - [`blackboard`]: iceoryx2's blackboard (latest value per key) as a transport.
//! - [`peer`]: starting the answering process, the pipe to it, its answering loop, CPU
//!   pinning.
//! - [`round_trip`]: the measuring loop and the Sample/Command ping-pong.
//! - [`table`]: table cells and Markdown tables.
//!
//! Inside: `round_trip` uses `endpoint` and `peer`, `raw` and `blackboard` use `endpoint`; `peer` and
//! `table` use nothing of the crate.

pub(crate) mod blackboard;
pub(crate) mod endpoint;
pub(crate) mod peer;
pub(crate) mod raw;
pub(crate) mod round_trip;
pub(crate) mod table;
