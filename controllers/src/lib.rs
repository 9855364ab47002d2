//! Control laws from the seeds (pure code) and the controller process that runs them.
#![deny(missing_docs)]

pub mod care;
pub mod cli;
pub mod decoupling;
pub mod estimator;
pub mod factory;
pub mod flatness;
pub mod gslqr;
pub mod gslqr_ff;
pub mod law;
pub mod pid;
pub mod process;
pub mod reference;
pub mod thrust_allocation;

pub use factory::{build_law, LawConfigError, LawContext, LAW_NAMES};
