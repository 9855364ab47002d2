//! The seeds' experiments (`hil reproduce seed000|seed002|seed003`): each runs its comparison
//! as real plant-server and controller processes through the launcher and builds the table
//! the paper reports, computed from our runs, never typed in.
#![deny(missing_docs)]

pub mod in_process;
pub mod perturb;
pub mod seed000;
pub mod seed002;
pub mod seed003;
pub mod sweep;

pub use seed000::{seed000, Seed000Table};
pub use seed002::{seed002, Seed002Table};
pub use seed003::{seed003, Seed003Table};
