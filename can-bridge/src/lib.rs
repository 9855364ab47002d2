//! CANopen CiA 402 drive bus bridge: codec, object dictionary, drive and master logic.
//!
//! Lets the controllers that run over shared memory drive the plant through a CAN bus,
//! exactly as they would drive real amplifiers. Everything except [`io`] is pure and
//! transport-independent: frames and nanosecond timestamps in, frames out, so tests run
//! in-process and deterministic over [`bus::LoopbackBus`]. The protocol subset, frame
//! table and scaling are documented in `docs/can.md`; `drive.eds` describes the drive's
//! object dictionary.
//!
//! Layers, bottom up: [`frame`] (CAN frames, CiA 301 messages) → [`od`] (with its EDS,
//! [`eds`]), [`cia402`] → [`drive`] (a simulated node) and [`master`] (the NMT master /
//! controller side) → [`bus`], [`io`] (transports), with [`log`], [`timing`], [`diag`]
//! beside them.
//!
//! On top, [`role`] and [`cli`] are the `can-bridge` processes (`hil can-bridge --role
//! drive-sim|master`): they move data between the bus and shared memory and are the only
//! modules that use `runtime` (clock, iceoryx2 services, scenario files).

#![deny(missing_docs)]

pub mod bus;
pub mod cia402;
pub mod cli;
pub mod diag;
pub mod drive;
pub mod eds;
pub mod frame;
pub mod io;
pub mod log;
pub mod master;
pub mod od;
pub mod ring;
pub mod role;
pub mod timing;
pub mod units;

pub use frame::{CanFrame, FrameError, Message, NodeId};
