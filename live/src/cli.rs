//! The `hil-live` command line: serve, join the instance as a monitor, send frames at the
//! display rate until the end of the run.

use std::sync::atomic::Ordering;
use std::time::Duration;

use clap::Parser;
use launch::remote::LiveArgs;
use runtime::clock::monotonic_ns;

use crate::frame::{Decimator, Frame};
use crate::server::LiveServer;
use crate::source::Source;

/// How often the monitors are emptied (as the progress display's).
pub const DRAIN_PERIOD: Duration = Duration::from_millis(2);
/// How long the last frame stays up after the end of the run before the program leaves.
const LINGER: Duration = Duration::from_millis(500);

/// Serves a gantry-hil instance live over the Foxglove WebSocket protocol.
#[derive(Debug, Parser)]
#[command(name = "hil-live", version)]
pub struct Cli {
    /// What to serve, where, how often.
    #[command(flatten)]
    pub args: LiveArgs,
}

/// Runs the live view; returns the process exit code.
pub fn main_with(cli: Cli) -> anyhow::Result<i32> {
    let args = cli.args;
    let stop = runtime::signals::install_stop_flag();
    let mut decimator = Decimator::new(args.rate_hz, monotonic_ns()).map_err(anyhow::Error::msg)?;
    runtime::names::validate_instance(&args.instance).map_err(anyhow::Error::msg)?;
    if !(args.startup_timeout_s.is_finite()
        && args.startup_timeout_s > 0.0
        && args.startup_timeout_s <= runtime::scenario::MAX_STARTUP_TIMEOUT_S)
    {
        anyhow::bail!(
            "--startup-timeout-s must be in (0, {}] (got {})",
            runtime::scenario::MAX_STARTUP_TIMEOUT_S,
            args.startup_timeout_s
        );
    }
    // Serve first: a taken port fails at once, before the plant waits for us.
    let mut server = LiveServer::start(&args.addr)?;
    let (host, _) = launch::remote::split_live_addr(&args.addr)?;
    eprintln!(
        "hil-live: instance {:?} live on ws://{host}:{} ({} messages/s per channel; in \
         Foxglove: Open connection, Foxglove WebSocket; layout live/foxglove-layout.json)",
        args.instance,
        server.port(),
        args.rate_hz
    );
    let startup = Duration::from_secs_f64(args.startup_timeout_s);
    let mut source = Source::open(&args.instance, startup)?;
    eprintln!("hil-live: joined instance {:?}", args.instance);

    let mut frame = Frame::default();
    let mut last_message_ns = monotonic_ns();
    let mut ended_at: Option<u64> = None;
    let mut n_cycles = 0u64;
    while !stop.load(Ordering::Relaxed) {
        let n_drained = source.drain(&mut frame)?;
        if let Some(t) = &frame.telemetry {
            n_cycles = n_cycles.max(t.seq + 1);
        }
        let now = monotonic_ns();
        if n_drained > 0 {
            last_message_ns = now;
        }
        if decimator.due(now) && !frame.is_empty() {
            server.send(&frame.take());
        }
        // The end: the end-of-run sample, or the plant gone without it reaching us (a view
        // that fell behind may have lost it).
        if frame.end_of_run || (n_drained == 0 && source.plant_gone()) {
            let at = *ended_at.get_or_insert(now);
            if now - at > LINGER.as_nanos() as u64 {
                server.send(&frame.take());
                break;
            }
        } else if now - last_message_ns > 2 * startup.as_nanos() as u64 {
            anyhow::bail!(
                "no message from instance {:?} for {:.0} s: the plant is gone",
                args.instance,
                2.0 * args.startup_timeout_s
            );
        }
        std::thread::sleep(DRAIN_PERIOD);
    }
    // What a view that fell behind did not see is said, not hidden.
    eprintln!(
        "hil-live: {n_cycles} cycles, {} cycles not seen; {} messages sent to {} client(s)",
        n_cycles.saturating_sub(source.n_telemetry),
        server.n_logged,
        server.client_count()
    );
    Ok(runtime::process::EXIT_OK)
}
