//! Process plumbing every binary shares: the exit-code convention, and child processes
//! that die with the process that started them.

use std::os::unix::process::CommandExt;

/// Exit code: the run or command succeeded.
pub const EXIT_OK: i32 = 0;
/// Exit code: an error (bad input, a crashed child, a timeout, Ctrl-C). Usage errors of the
/// command line exit with it too, not with clap's 2.
pub const EXIT_ERROR: i32 = 1;
/// Exit code: the plant ended the run with a fault (the report is still printed).
pub const EXIT_FAULT: i32 = 3;

/// Builds the command line of a child process from its typed arguments: each option once,
/// in the form clap parses back (`--name value`, `--flag`).
#[derive(Debug, Default)]
pub struct Argv(Vec<String>);

impl Argv {
    /// An empty command line.
    pub fn new() -> Self {
        Self::default()
    }

    /// `--name value`.
    pub fn value(mut self, name: &str, value: impl std::fmt::Display) -> Self {
        self.0.push(format!("--{name}"));
        self.0.push(value.to_string());
        self
    }

    /// `--name value` if `value` is set.
    pub fn option(self, name: &str, value: Option<impl std::fmt::Display>) -> Self {
        match value {
            Some(value) => self.value(name, value),
            None => self,
        }
    }

    /// `--name a,b,c` if `values` is not empty.
    pub fn list(mut self, name: &str, values: &[impl std::fmt::Display]) -> Self {
        if !values.is_empty() {
            let joined: Vec<String> = values.iter().map(|v| v.to_string()).collect();
            self.0.push(format!("--{name}"));
            self.0.push(joined.join(","));
        }
        self
    }

    /// `--name` if `on`.
    pub fn flag(mut self, name: &str, on: bool) -> Self {
        if on {
            self.0.push(format!("--{name}"));
        }
        self
    }

    /// The arguments.
    pub fn finish(self) -> Vec<String> {
        self.0
    }
}

/// Makes the child started by `command` receive SIGTERM when the thread that started it
/// exits (`PR_SET_PDEATHSIG`), so no child outlives a launcher or benchmark that is killed.
pub fn die_with_parent(command: &mut std::process::Command) -> &mut std::process::Command {
    // SAFETY: the closure runs between fork and exec; prctl is async-signal-safe and the
    // closure allocates nothing and touches no lock.
    unsafe {
        command.pre_exec(|| {
            if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            Ok(())
        })
    }
}

/// Makes the child started by `command` run on `cpu` only (set between fork and exec, so
/// it holds for any program: a user's controller in any language is pinned as ours are).
pub fn pin_child_to_cpu(
    command: &mut std::process::Command,
    cpu: usize,
) -> &mut std::process::Command {
    // SAFETY: the closure runs between fork and exec; it builds a cpu_set_t on the stack and
    // makes one system call (sched_setaffinity is async-signal-safe); no allocation, no lock.
    unsafe {
        command.pre_exec(move || {
            if cpu >= libc::CPU_SETSIZE as usize {
                return Ok(());
            }
            let mut set: libc::cpu_set_t = std::mem::zeroed();
            libc::CPU_SET(cpu, &mut set);
            // A refused pin (a restricted cpuset) leaves the child unpinned, as our own
            // processes warn and go on.
            libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set);
            Ok(())
        })
    }
}

/// A program of the workspace that is not part of `hil` (its dependencies would add minutes
/// to the build of `hil` alone): found next to the `hil` executable, as `cargo build` puts
/// every binary of a profile in one directory.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{program} is not built: {} does not exist; build it with `cargo build --release -p {package}` (or without --release for a debug hil)", .path.display())]
pub struct SiblingMissing {
    /// Program name.
    pub program: String,
    /// Its package.
    pub package: String,
    /// Where it was looked for.
    pub path: std::path::PathBuf,
}

/// The path of `program` (of cargo package `package`) in the directory of the executable
/// `next_to` (the running `hil`, or the `hil` a launcher starts), or an error that names the
/// `cargo build` command that makes it.
pub fn sibling_executable(
    next_to: &std::path::Path,
    program: &str,
    package: &str,
) -> Result<std::path::PathBuf, SiblingMissing> {
    let path = next_to
        .parent()
        .unwrap_or(std::path::Path::new("."))
        .join(program);
    if path.is_file() {
        Ok(path)
    } else {
        Err(SiblingMissing {
            program: program.to_string(),
            package: package.to_string(),
            path,
        })
    }
}

/// [`sibling_executable`] next to the running executable.
pub fn own_sibling_executable(
    program: &str,
    package: &str,
) -> Result<std::path::PathBuf, SiblingMissing> {
    sibling_executable(
        &std::env::current_exe().unwrap_or_default(),
        program,
        package,
    )
}

/// The exit code of a binary whose work returned `result`, printing an error as one line
/// `role: error: cause: cause` on stderr (the one place errors of a process are printed).
pub fn exit_code<E>(role: &str, result: Result<i32, E>) -> i32
where
    E: std::ops::Deref<Target = dyn std::error::Error + Send + Sync + 'static>,
{
    match result {
        Ok(code) => code,
        Err(e) => {
            let error: &(dyn std::error::Error + 'static) = &*e;
            eprintln!("{role}: error: {}", crate::describe_error(error));
            EXIT_ERROR
        }
    }
}

/// Parses the command line of a binary. `--help` and `--version` print and exit 0; a usage
/// error prints clap's message and exits [`EXIT_ERROR`] (clap itself would exit 2), so every
/// binary of the workspace has the same three exit codes.
pub fn parse_args<T: clap::Parser>() -> T {
    match T::try_parse() {
        Ok(args) => args,
        Err(e) => {
            let code = if e.use_stderr() { EXIT_ERROR } else { EXIT_OK };
            // Printing can only fail on a closed stderr/stdout; the exit code still tells.
            let _ = e.print();
            std::process::exit(code);
        }
    }
}
