//! The answering process of a benchmark and both ends of the pipe to it.
//!
//! The measuring process starts this executable again with a hidden `hil bench ...-peer`
//! subcommand ([`Peer::start`]), its stdout piped back. The peer prints `ready` (and what
//! the measuring side needs to connect) when it listens, answers messages, and prints
//! `cpu_ns N` after the measured part: its CLOCK_PROCESS_CPUTIME_ID from the first recorded
//! round trip on. [`serve`] is that loop for the peers that echo sequence numbers.

use std::io::{BufRead, BufReader, StdoutLock, Write};
use std::process::{Child, ChildStdout, Stdio};

use anyhow::{bail, Context};
use runtime::clock::process_cpu_ns;

/// The peer process; killed and reaped if dropped before it finished.
pub(crate) struct Peer {
    child: Child,
    stdout: BufReader<ChildStdout>,
    finished: bool,
}

impl Peer {
    /// Starts this executable with `args` (a hidden `hil bench ...` peer subcommand), its
    /// stdout piped back for the `ready` / `cpu_ns` lines. The peer gets SIGTERM if this
    /// process dies first.
    pub(crate) fn start(args: &[String]) -> anyhow::Result<Self> {
        let exe = std::env::current_exe().context("cannot find the hil executable")?;
        let mut command = std::process::Command::new(&exe);
        command
            .args(args)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit());
        let mut child = runtime::process::die_with_parent(&mut command)
            .spawn()
            .with_context(|| format!("cannot start the bench peer ({})", exe.display()))?;
        let stdout = BufReader::new(child.stdout.take().expect("stdout is piped"));
        Ok(Self {
            child,
            stdout,
            finished: false,
        })
    }

    /// Reads the next line and returns what follows `key`.
    pub(crate) fn expect_line(&mut self, key: &str) -> anyhow::Result<String> {
        let mut line = String::new();
        self.stdout.read_line(&mut line)?;
        match line.strip_prefix(key) {
            Some(rest) => Ok(rest.trim().to_string()),
            None => bail!("bench peer exited or said {line:?} instead of {key:?}"),
        }
    }

    /// Reads the `cpu_ns` line the peer prints after a measured part [ns].
    pub(crate) fn cpu_ns(&mut self) -> anyhow::Result<u64> {
        let cpu = self.expect_line("cpu_ns ")?;
        cpu.parse::<u64>()
            .with_context(|| format!("bench peer sent CPU time {cpu:?}"))
    }

    /// Waits for the peer's exit.
    pub(crate) fn finish(mut self) -> anyhow::Result<()> {
        let status = self.child.wait()?;
        self.finished = true;
        if !status.success() {
            bail!("bench peer failed ({status})");
        }
        Ok(())
    }
}

impl Drop for Peer {
    fn drop(&mut self) {
        if !self.finished {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

/// The peer's end of the pipe: its stdout, read by [`Peer`].
pub(crate) struct ToParent {
    out: StdoutLock<'static>,
}

impl ToParent {
    pub(crate) fn new() -> Self {
        Self {
            out: std::io::stdout().lock(),
        }
    }

    /// Says the peer listens; `info` (may be empty) is what [`Peer::expect_line`] returns.
    pub(crate) fn ready(&mut self, info: &str) -> anyhow::Result<()> {
        writeln!(self.out, "ready {info}")?;
        self.out.flush()?;
        Ok(())
    }

    /// Reports the peer's CPU time over the measured part, read by [`Peer::cpu_ns`].
    pub(crate) fn cpu_ns(&mut self, cpu_ns: u64) -> anyhow::Result<()> {
        writeln!(self.out, "cpu_ns {cpu_ns}")?;
        self.out.flush()?;
        Ok(())
    }
}

/// What an answering process does with each message of a ping-pong.
pub(crate) trait Answering {
    /// Waits for the next message: its sequence number, or `None` at the end of the run.
    fn next(&mut self) -> anyhow::Result<Option<u64>>;
    /// Answers the message numbered `seq` that [`Answering::next`] just returned.
    fn answer(&mut self, seq: u64) -> anyhow::Result<()>;
}

/// Says `ready {info}`, answers every message until the end of the run and reports the CPU
/// time from message `warmup` (the first recorded one) on.
pub(crate) fn serve(
    answering: &mut impl Answering,
    warmup: u64,
    info: &str,
) -> anyhow::Result<i32> {
    let mut to_parent = ToParent::new();
    to_parent.ready(info)?;
    let mut cpu_start_ns = None;
    while let Some(seq) = answering.next()? {
        if seq == warmup {
            cpu_start_ns = Some(process_cpu_ns());
        }
        answering.answer(seq)?;
    }
    to_parent.cpu_ns(cpu_start_ns.map_or(0, |start| process_cpu_ns() - start))?;
    Ok(runtime::process::EXIT_OK)
}

/// Pins the calling thread (the whole process when single-threaded) to `cpu`.
pub(crate) fn pin_to_cpu(cpu: usize) -> anyhow::Result<()> {
    runtime::clock::pin_to_cpu(cpu).with_context(|| format!("cannot pin to CPU {cpu}"))
}
