//! The live view of a run (`hil run --live`, the `hil-live` program): an instance's
//! channels served over the Foxglove WebSocket protocol with the official `foxglove` SDK,
//! the same topics and JSON schemas as the MCAP recording (`recording::format`), so a user
//! opens Foxglove, connects to `ws://HOST:8765`, and sees the run as it goes
//! (`live/foxglove-layout.json` arranges the main plots).
//!
//! It is a passive monitor of the instance, like the progress display: deep-buffered
//! subscribers without event listeners on every topic, drained every 2 ms, which the plant
//! does not count among the consumers a message must reach; it never makes the plant wait
//! inside the cycle. What it sends is decimated to a display rate ([`frame::Decimator`],
//! 50 messages per second and channel by default): the latest cycle's sample, command of
//! each controller, telemetry and latency, and the events since the last frame. A slow
//! viewer only loses WebSocket messages (the SDK drops what a client's queue cannot take);
//! no viewer at all costs the serialization nothing (a channel nobody subscribed to is
//! skipped).
#![deny(missing_docs)]

pub mod cli;
pub mod frame;
pub mod server;
pub mod source;
