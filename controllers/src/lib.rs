//! Control laws from the seeds (pure code) and the controller process that runs them.
#![deny(missing_docs)]

pub mod law;
pub mod reference;
