//! Control laws from the seeds (pure code) and the controller process that runs them.
//!
//! Module map: what each module imports from the crate. Every line uses only modules on
//! the lines above it, so there are no cycles.
//!
//! ```text
//! law, care, estimator  -  (the bottom: the ControlLaw trait and its input, Riccati, observers)
//! reference             -  law
//! gslqr_design          -  care
//! config                -  gslqr_design
//! pid                   -  config, estimator, law
//! gslqr                 -  config, estimator, gslqr_design, law
//! gslqr_ff              -  config, estimator, gslqr, law
//! thrust_allocation     -  config, estimator, gslqr, law, pid
//! decoupling            -  config, law (decoupling::estimate: decoupling, law)
//! flatness              -  config, estimator, law
//! factory               -  config, law and the law modules above
//! process               -  config, factory, law, reference (and runtime)
//! cli                   -  process (and runtime)
//! ```
//!
//! `config` holds what a law is configured from ([`LawContext`]), why a configuration is
//! refused ([`LawConfigError`]) and the checks the laws share; each law module owns its
//! parameter struct and its `build` function, and `factory` is the table from law names
//! to those functions. Only `process` and `cli` touch `runtime`: the laws are pure code.
#![deny(missing_docs)]

pub mod care;
pub mod cli;
pub mod config;
pub mod decoupling;
pub mod estimator;
pub mod factory;
pub mod flatness;
pub mod gslqr;
pub mod gslqr_design;
pub mod gslqr_ff;
pub mod law;
pub mod pid;
pub mod process;
pub mod reference;
pub mod thrust_allocation;

pub use config::{LawConfigError, LawContext};
pub use factory::{build_law, LAW_NAMES};
