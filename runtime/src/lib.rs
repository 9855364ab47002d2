//! gantry-hil runtime: the bottom layer every process shares.
//!
//! - [`wire`]: the only types that cross a process boundary (Sample, Command, Telemetry).
//! - [`names`] and [`ipc`]: iceoryx2 services per plant instance, sized so nothing is
//!   silently dropped.
//! - [`clock`] and [`wait`]: absolute-deadline pacing, real-time setup, wait strategies.
//! - [`stats`]: HDR latency histograms; [`report`]: the run report every tool prints.
//! - [`scenario`]: scenario files and their validation.
//! - [`private`]: the user's private directory, working directories and instance locks.
//! - [`process`]: child processes that die with their parent, and the exit codes of every
//!   binary.
//!
//! Architecture invariant: `runtime` depends on no other crate of the workspace.
#![deny(missing_docs)]

pub mod clock;
pub mod ipc;
pub mod names;
pub mod private;
pub mod process;
pub mod report;
pub mod scenario;
pub mod signals;
pub mod stats;
pub mod wait;
pub mod wire;

pub use iceoryx2;

/// One line for an error and its causes, `error: cause: cause`, for the binaries' messages.
/// A cause whose text the line already contains is not repeated (errors whose message
/// includes their source would otherwise print it twice).
pub fn describe_error(error: &(dyn std::error::Error + 'static)) -> String {
    let mut text = error.to_string();
    let mut source = error.source();
    while let Some(cause) = source {
        let cause_text = cause.to_string();
        if !text.contains(&cause_text) {
            text.push_str(": ");
            text.push_str(&cause_text);
        }
        source = cause.source();
    }
    text
}

#[cfg(test)]
mod tests {
    #[derive(Debug, thiserror::Error)]
    #[error("cannot read x: {source}")]
    struct Outer {
        source: std::io::Error,
    }

    #[derive(Debug, thiserror::Error)]
    #[error("scenario")]
    struct Context {
        #[source]
        inner: Outer,
    }

    #[test]
    fn causes_are_listed_once() {
        let io = || std::io::Error::new(std::io::ErrorKind::NotFound, "no such file");
        assert_eq!(
            super::describe_error(&Outer { source: io() }),
            "cannot read x: no such file"
        );
        assert_eq!(
            super::describe_error(&Context {
                inner: Outer { source: io() }
            }),
            "scenario: cannot read x: no such file"
        );
    }
}
