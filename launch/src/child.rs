//! Child processes of a run: their typed command lines, starting them so that they die with
//! the launcher, polling, signalling and stopping them.

use std::process::{Child, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use std::os::fd::{AsFd, AsRawFd, FromRawFd, OwnedFd};

use anyhow::Context;

/// A supervised child process.
pub(crate) struct Supervised {
    pub(crate) role: String,
    pub(crate) child: Child,
    pub(crate) status: Option<ExitStatus>,
    /// Whether the launcher had to signal it to stop (then its exit is not a failure).
    pub(crate) stopped_by_launcher: bool,
    /// Whether exit code 3 (the plant ended the run with a fault) is a clean end for it: a
    /// CAN drive-sim passes the plant's fault on.
    pub(crate) passes_plant_fault: bool,
    /// A pidfd of the child (readable once it has exited), so that the launcher can sleep
    /// until a child leaves instead of polling; `None` where the kernel has no
    /// `pidfd_open` (before 5.3), and then [`wait_for_change`] wakes every 5 ms.
    pidfd: Option<OwnedFd>,
}

impl Supervised {
    /// A child just started as `role`.
    pub(crate) fn started(role: &str, child: Child) -> Self {
        // SAFETY: pidfd_open of a child we have not reaped (its pid cannot be reused); the
        // returned descriptor is ours alone.
        let fd = unsafe { libc::syscall(libc::SYS_pidfd_open, child.id() as libc::pid_t, 0) };
        let pidfd = (fd >= 0).then(|| unsafe { OwnedFd::from_raw_fd(fd as libc::c_int) });
        Self {
            role: role.to_string(),
            child,
            status: None,
            stopped_by_launcher: false,
            passes_plant_fault: false,
            pidfd,
        }
    }

    pub(crate) fn poll(&mut self) -> anyhow::Result<Option<ExitStatus>> {
        if self.status.is_none() {
            self.status = self
                .child
                .try_wait()
                .with_context(|| format!("cannot wait for {}", self.role))?;
        }
        Ok(self.status)
    }

    /// Whether the child is stopped (SIGSTOP, a debugger): it will not leave by itself.
    pub(crate) fn is_stopped(&self) -> bool {
        let pid = self.child.id();
        std::fs::read_to_string(format!("/proc/{pid}/stat")).is_ok_and(|stat| {
            stat.rsplit(')')
                .next()
                .is_some_and(|rest| matches!(rest.trim_start().chars().next(), Some('T' | 't')))
        })
    }

    pub(crate) fn signal(&mut self, signal: libc::c_int) {
        if self.status.is_none() {
            self.stopped_by_launcher = true;
            // SAFETY: kill with a pid we spawned and have not reaped yet.
            unsafe { libc::kill(self.child.id() as libc::pid_t, signal) };
        }
    }
}

pub(crate) fn describe(status: ExitStatus) -> String {
    use std::os::unix::process::ExitStatusExt;
    match (status.code(), status.signal()) {
        (Some(code), _) => format!("exit code {code}"),
        (None, Some(sig)) => format!("signal {sig} ({})", signal_name(sig)),
        _ => "unknown status".to_string(),
    }
}

fn signal_name(sig: i32) -> &'static str {
    match sig {
        libc::SIGKILL => "SIGKILL",
        libc::SIGTERM => "SIGTERM",
        libc::SIGINT => "SIGINT",
        libc::SIGSEGV => "SIGSEGV",
        libc::SIGABRT => "SIGABRT",
        libc::SIGBUS => "SIGBUS",
        libc::SIGFPE => "SIGFPE",
        _ => "other",
    }
}

/// A child process of a run, with its typed arguments. The host binary (`hil`) must route
/// [`ChildCommand::subcommand`] to the crate's entry point with these arguments; a test of
/// the `hil` binary parses every child's command line back with its own parser.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ChildCommand {
    /// `hil plant-server`.
    PlantServer(plant_server::cli::Args),
    /// `hil controller`.
    Controller(controllers::cli::Args),
    /// `hil record`.
    Recorder(recording::recorder::RecordArgs),
    /// `hil can-bridge` (a drive-sim or master bridge of a run over CAN).
    CanBridge(can_bridge::cli::Args),
}

impl ChildCommand {
    /// The subcommand of the host binary that runs this child.
    pub fn subcommand(&self) -> &'static str {
        match self {
            Self::PlantServer(_) => "plant-server",
            Self::Controller(_) => "controller",
            Self::Recorder(_) => "record",
            Self::CanBridge(_) => "can-bridge",
        }
    }

    /// The whole argument list: subcommand, then its arguments.
    pub fn argv(&self) -> Vec<String> {
        let mut argv = vec![self.subcommand().to_string()];
        argv.extend(match self {
            Self::PlantServer(args) => args.to_args(),
            Self::Controller(args) => args.to_args(),
            Self::Recorder(args) => args.to_args(),
            Self::CanBridge(args) => args.to_args(),
        });
        argv
    }
}

/// Starts `command` as a child of `exe` (the `hil` executable) that dies with the launcher.
pub(crate) fn spawn(
    exe: &std::path::Path,
    role: &str,
    command: &ChildCommand,
) -> anyhow::Result<Supervised> {
    let mut process = std::process::Command::new(exe);
    process
        .args(command.argv())
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::inherit());
    runtime::process::die_with_parent(&mut process);
    let child = process
        .spawn()
        .with_context(|| format!("cannot start {role} ({})", exe.display()))?;
    Ok(Supervised::started(role, child))
}

/// Starts `program` (one of the workspace's programs outside `hil`, see [`crate::remote`])
/// with `args`; it dies with the launcher, its output goes to our stderr.
pub(crate) fn spawn_program(
    role: &str,
    program: &std::path::Path,
    args: &[String],
) -> anyhow::Result<Supervised> {
    let mut process = std::process::Command::new(program);
    process
        .args(args)
        .stdin(Stdio::null())
        .stdout(stderr_for_child()?)
        .stderr(Stdio::inherit());
    runtime::process::die_with_parent(&mut process);
    let child = process
        .spawn()
        .with_context(|| format!("cannot start {role} ({})", program.display()))?;
    Ok(Supervised::started(role, child))
}

/// Our stderr, for a child's stdout (the report owns our stdout).
fn stderr_for_child() -> anyhow::Result<Stdio> {
    Ok(Stdio::from(
        std::io::stderr()
            .as_fd()
            .try_clone_to_owned()
            .context("cannot pass stderr to a child")?,
    ))
}

/// The user's own controller program (`law = "external"`): what to start and how.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ExternalCommand {
    /// Program and arguments, placeholders already replaced.
    pub argv: Vec<String>,
    /// Working directory.
    pub cwd: Option<std::path::PathBuf>,
    /// Environment: the `GANTRY_HIL_*` variables and the scenario's `env`.
    pub env: Vec<(String, String)>,
    /// The CPU the program is pinned to, as our controller of the same index would be.
    pub cpu: Option<usize>,
}

impl ExternalCommand {
    /// The external command of controller `c`, joining `config` (its SDK configuration).
    pub fn new(
        c: &runtime::scenario::ControllerConfig,
        config: &hil_sdk::Config,
        cpu: Option<usize>,
    ) -> Self {
        let drives: Vec<String> = c.drives.iter().map(|d| d.to_string()).collect();
        let scenario = config
            .scenario
            .as_ref()
            .map(|p| p.display().to_string())
            .unwrap_or_default();
        let argv = c
            .command
            .iter()
            .map(|arg| {
                arg.replace("{instance}", &config.instance)
                    .replace("{controller_id}", &c.id.to_string())
                    .replace("{drives}", &drives.join(","))
                    .replace("{scenario}", &scenario)
            })
            .collect();
        let mut env: Vec<(String, String)> = config
            .to_env()
            .into_iter()
            .map(|(k, v)| (k.to_string(), v))
            .collect();
        env.extend(c.env.iter().map(|(k, v)| (k.clone(), v.clone())));
        Self {
            argv,
            cwd: c.cwd.clone(),
            env,
            cpu,
        }
    }

    /// Replaces `{hil_dir}` in the program and its arguments by the directory of `hil_exe`
    /// (the `hil` executable of the run), where a cargo build puts the other binaries of the
    /// same workspace (the SDK examples).
    pub fn with_hil_exe(mut self, hil_exe: &std::path::Path) -> Self {
        let dir = hil_exe
            .parent()
            .map(|d| d.display().to_string())
            .unwrap_or_default();
        for arg in &mut self.argv {
            *arg = arg.replace("{hil_dir}", &dir);
        }
        self
    }

    /// The line a user pastes to start it by hand (attach mode).
    pub fn shell_line(&self, program: &str) -> String {
        let vars: Vec<String> = self
            .env
            .iter()
            .map(|(k, v)| format!("{k}={}", shell_quote(v)))
            .collect();
        format!("{} {program}", vars.join(" "))
    }
}

fn shell_quote(text: &str) -> String {
    if text
        .chars()
        .all(|c| c.is_ascii_alphanumeric() || "-_./:,=+".contains(c))
    {
        text.to_string()
    } else {
        format!("'{}'", text.replace('\'', "'\\''"))
    }
}

/// Starts the user's controller program; it dies with the launcher like ours, its stdout
/// goes to our stderr (the report owns stdout).
pub(crate) fn spawn_external(role: &str, command: &ExternalCommand) -> anyhow::Result<Supervised> {
    let Some((program, args)) = command.argv.split_first() else {
        anyhow::bail!("{role}: empty command");
    };
    let mut process = std::process::Command::new(program);
    process
        .args(args)
        .envs(command.env.iter().map(|(k, v)| (k.as_str(), v.as_str())))
        .stdin(Stdio::null())
        .stdout(stderr_for_child()?)
        .stderr(Stdio::inherit());
    if let Some(cwd) = &command.cwd {
        process.current_dir(cwd);
    }
    runtime::process::die_with_parent(&mut process);
    if let Some(cpu) = command.cpu {
        runtime::process::pin_child_to_cpu(&mut process, cpu);
    }
    let child = process.spawn().with_context(|| {
        format!(
            "cannot start {role}{}",
            command
                .cwd
                .as_ref()
                .map(|d| format!(" in {}", d.display()))
                .unwrap_or_default()
        )
    })?;
    Ok(Supervised::started(role, child))
}

/// How often [`wait_for_change`] looks when a child has no pidfd.
const POLL_WITHOUT_PIDFD: Duration = Duration::from_millis(5);

/// Sleeps until one of `children` that has not been seen to exit does, a stop is requested
/// (SIGINT/SIGTERM: `runtime::signals::stop_fd`) or `timeout` has passed, whichever is
/// first; the caller then looks at what changed. The launcher supervises a run in this
/// wait, so it takes no CPU from the loop's processes while they run (it used to wake
/// every 5 ms to poll them: 200 wake-ups a second on the loop's CPUs, each preempting the
/// plant or a spinning controller for about 10-25 us on the 2-CPU development VM).
pub(crate) fn wait_for_change<'a>(
    children: impl IntoIterator<Item = &'a Supervised>,
    timeout: Duration,
) {
    let mut fds: Vec<libc::pollfd> = Vec::new();
    let mut timeout = timeout;
    for child in children {
        if child.status.is_some() {
            continue;
        }
        match &child.pidfd {
            Some(fd) => fds.push(libc::pollfd {
                fd: fd.as_raw_fd(),
                events: libc::POLLIN,
                revents: 0,
            }),
            None => timeout = timeout.min(POLL_WITHOUT_PIDFD),
        }
    }
    match runtime::signals::stop_fd() {
        Some(fd) => fds.push(libc::pollfd {
            fd: fd.as_raw_fd(),
            events: libc::POLLIN,
            revents: 0,
        }),
        None => timeout = timeout.min(POLL_WITHOUT_PIDFD),
    }
    // The descriptors live for the call; a signal or an error ends the wait early, which
    // only makes the caller look sooner.
    let _ = runtime::clock::poll_fds(&mut fds, timeout);
}

/// SIGTERM every running child, wait up to 2 s, then SIGKILL and reap.
pub(crate) fn stop_all(children: &mut [Supervised]) {
    for child in children.iter_mut() {
        child.signal(libc::SIGTERM);
        // A stopped (SIGSTOP) child only handles the SIGTERM once it runs again.
        child.signal(libc::SIGCONT);
    }
    let started = Instant::now();
    while started.elapsed() < Duration::from_secs(2) {
        let mut running = 0;
        for child in children.iter_mut() {
            if matches!(child.poll(), Ok(None)) {
                running += 1;
            }
        }
        if running == 0 {
            return;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    for child in children.iter_mut() {
        if child.status.is_none() {
            child.stopped_by_launcher = true;
            let _ = child.child.kill();
            child.status = child.child.wait().ok();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A child running `sleep`, with the launcher's stop descriptor in place (without it the
    /// wait falls back to looking every 5 ms).
    fn sleeper(seconds: &str) -> Supervised {
        runtime::signals::install_stop_flag();
        let child = std::process::Command::new("sleep")
            .arg(seconds)
            .spawn()
            .expect("sleep runs");
        Supervised::started("sleeper", child)
    }

    /// This thread's voluntary context switches so far (each sleep that ended is one).
    fn voluntary_switches() -> u64 {
        std::fs::read_to_string("/proc/thread-self/status")
            .unwrap()
            .lines()
            .find_map(|l| l.strip_prefix("voluntary_ctxt_switches:"))
            .unwrap()
            .trim()
            .parse()
            .unwrap()
    }

    #[test]
    fn the_wait_ends_when_a_child_exits_not_at_its_timeout() {
        let mut quick = sleeper("0.2");
        let mut slow = sleeper("30");
        let started = Instant::now();
        wait_for_change([&quick, &slow], Duration::from_secs(20));
        assert!(
            started.elapsed() < Duration::from_secs(10),
            "woke after {:?}",
            started.elapsed()
        );
        assert!(quick.poll().unwrap().is_some(), "the quick child has left");
        assert!(slow.poll().unwrap().is_none());
        // A child seen to exit no longer wakes the wait: it sleeps to its timeout.
        let started = Instant::now();
        wait_for_change([&quick, &slow], Duration::from_millis(300));
        assert!(started.elapsed() >= Duration::from_millis(290));
        stop_all(std::slice::from_mut(&mut slow));
    }

    #[test]
    fn the_wait_sleeps_through_while_children_run() {
        let mut child = sleeper("30");
        assert!(child.pidfd.is_some(), "this kernel has pidfd_open");
        let before = voluntary_switches();
        wait_for_change([&child], Duration::from_millis(500));
        let woke = voluntary_switches() - before;
        // Polling every 5 ms, as the launcher did, would wake about 100 times.
        assert!(woke <= 3, "woke {woke} times in 500 ms");
        stop_all(std::slice::from_mut(&mut child));
    }
}
