//! The children of a run that are programs of their own, outside `hil`: the Zenoh bridge's
//! plant side (`hil-zenoh plant`, for `[remote]` controllers) and the live view (`hil-live`,
//! for `hil run --live`). Their dependencies (zenoh, the Foxglove SDK) would add minutes to
//! the build of `hil`, so they are separate binaries, found next to the `hil` executable;
//! their command lines are defined here, once, and parsed back by those programs.

use std::path::PathBuf;

use runtime::process::Argv;

/// The Zenoh bridge's program and package.
pub const ZENOH_PROGRAM: &str = "hil-zenoh";
/// The live view's program and package.
pub const LIVE_PROGRAM: &str = "hil-live";
/// Where `hil run --live` serves when no address is given.
pub const DEFAULT_LIVE_ADDR: &str = "127.0.0.1:8765";
/// Messages per second and channel the live view sends by default.
pub const DEFAULT_LIVE_RATE_HZ: f64 = 50.0;

/// Why a live view address is unusable.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("--live {0:?} is not HOST:PORT (e.g. {DEFAULT_LIVE_ADDR}; port 0 for any free one)")]
pub struct LiveAddrError(pub String);

/// The host and port of a live view address `HOST:PORT` (`[::1]:PORT` for IPv6).
pub fn split_live_addr(addr: &str) -> Result<(&str, u16), LiveAddrError> {
    addr.rsplit_once(':')
        .and_then(|(host, port)| {
            let host = host.trim_start_matches('[').trim_end_matches(']');
            (!host.is_empty()).then_some((host, port.parse().ok()?))
        })
        .ok_or_else(|| LiveAddrError(addr.to_string()))
}

/// `hil-zenoh plant`: the plant side of the Zenoh bridge for the scenario's `[remote]`
/// controllers.
#[derive(Debug, Clone, PartialEq, Eq, clap::Args)]
pub struct ZenohPlantArgs {
    /// The run's resolved scenario (its `[remote]` section names the remote controllers and
    /// the Zenoh endpoints).
    #[arg(long)]
    pub scenario: PathBuf,
    /// The plant's instance.
    #[arg(long)]
    pub instance: String,
}

impl ZenohPlantArgs {
    /// The whole argument list after the program name.
    pub fn argv(&self) -> Vec<String> {
        let mut argv = vec!["plant".to_string()];
        argv.extend(
            Argv::new()
                .value("scenario", self.scenario.display())
                .value("instance", &self.instance)
                .finish(),
        );
        argv
    }
}

/// `hil-live`: the live view of an instance over the Foxglove WebSocket protocol.
#[derive(Debug, Clone, PartialEq, clap::Args)]
pub struct LiveArgs {
    /// The instance to watch.
    #[arg(long)]
    pub instance: String,
    /// Address of the WebSocket server (HOST:PORT; port 0: any free port).
    #[arg(long, default_value = DEFAULT_LIVE_ADDR)]
    pub addr: String,
    /// Messages per second on each channel (the latest cycle's), at most 1000.
    #[arg(long, default_value_t = DEFAULT_LIVE_RATE_HZ)]
    pub rate_hz: f64,
    /// How long to wait for the plant's services [s].
    #[arg(long, default_value_t = 20.0)]
    pub startup_timeout_s: f64,
}

impl LiveArgs {
    /// The whole argument list after the program name.
    pub fn argv(&self) -> Vec<String> {
        Argv::new()
            .value("instance", &self.instance)
            .value("addr", &self.addr)
            .value("rate-hz", self.rate_hz)
            .value("startup-timeout-s", self.startup_timeout_s)
            .finish()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Debug, Parser)]
    struct Live {
        #[command(flatten)]
        args: LiveArgs,
    }

    #[test]
    fn a_live_address_is_host_and_port() {
        assert_eq!(split_live_addr("127.0.0.1:8765"), Ok(("127.0.0.1", 8765)));
        assert_eq!(split_live_addr("[::1]:0"), Ok(("::1", 0)));
        for bad in ["nonsense", "host:", ":80", "host:70000", "host:port"] {
            let err = split_live_addr(bad).unwrap_err().to_string();
            assert!(err.contains("--live") && err.contains(bad), "{err}");
        }
    }

    #[test]
    fn the_live_views_command_line_parses_back() {
        let args = LiveArgs {
            instance: "run-1".into(),
            addr: "127.0.0.1:0".into(),
            rate_hz: 25.0,
            startup_timeout_s: 2.0,
        };
        let argv = std::iter::once("hil-live".to_string()).chain(args.argv());
        assert_eq!(Live::try_parse_from(argv).unwrap().args, args);
    }
}
