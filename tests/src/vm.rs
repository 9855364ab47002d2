//! Run executables on real vcan: natively when this kernel has vcan, otherwise in a qemu VM.
//!
//! The CI machine's kernel has no CAN support at all, so the vcan tests boot a
//! Debian kernel that ships `can.ko`, `can-raw.ko`, `can-dev.ko` and `vcan.ko`
//! in qemu (TCG only, never KVM) with a tiny initramfs: busybox, the modules,
//! the executables under test and the shared libraries `ldd` lists. The bash
//! scripts in `tests/vm/` do the work (`prepare.sh` installs prerequisites and
//! caches the kernel, `build-initramfs.sh`, `boot.sh`, and `run-in-vm.sh` for
//! manual use); this module drives them and parses the console.
//!
//! Inside the VM each command is wrapped so that the console shows
//! `VCAN-TEST-BEGIN <name>` … `VCAN-TEST-EXIT <name> <code>`; `/init` prints
//! `VCAN-VM-READY` once the vcan interfaces are up and `VCAN-VM-SETUP-FAILED
//! <reason>` if it cannot get there.
//!
//! Nothing here skips: a missing prerequisite is an error ([`VmError`]) that
//! names it and the command that installs it. Outside CI `prepare.sh` installs
//! missing packages itself (we are root); with `CI=true` it only reports.
//!
//! Environment knobs: `GANTRY_VCAN_MODE=auto|native|vm` (default `auto`),
//! `GANTRY_VM_CACHE` (kernel cache dir), `GANTRY_VM_MACHINE` (qemu machine,
//! default `pc`), `GANTRY_VM_MEM`, `GANTRY_VM_SMP`, `GANTRY_VM_BOOT_TIMEOUT`
//! (seconds to reach `VCAN-VM-READY`, default 90), `GANTRY_VM_KEEP=1` (keep the
//! work dir with the initramfs), `GANTRY_VM_QUIET=1` (do not echo the console
//! to stderr).

use std::collections::BTreeMap;
use std::fmt;
use std::io::{BufRead, BufReader, Read};
use std::path::{Path, PathBuf};
use std::process::{Command, ExitStatus, Stdio};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::mpsc;
use std::time::{Duration, Instant};

/// Directory holding the VM scripts (`tests/vm`).
pub fn scripts_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("vm")
}

/// Where executables given to [`VmSpec::executable`] live inside the VM.
pub const VM_BIN_DIR: &str = "/opt/gantry/bin";

/// Console line printed by `/init` when the vcan interfaces are up.
pub const READY_SENTINEL: &str = "VCAN-VM-READY";
/// Console line printed by `/init` when the VM could not be set up.
pub const SETUP_FAILED_SENTINEL: &str = "VCAN-VM-SETUP-FAILED";
/// Printed before a command starts: `VCAN-TEST-BEGIN <name>`.
pub const BEGIN_SENTINEL: &str = "VCAN-TEST-BEGIN";
/// Printed after a command ends: `VCAN-TEST-EXIT <name> <code>`.
pub const EXIT_SENTINEL: &str = "VCAN-TEST-EXIT";

/// One command to run on vcan.
#[derive(Debug, Clone)]
pub struct VmCommand {
    /// Unique name, used in the sentinel lines (no whitespace).
    pub name: String,
    /// `argv[0]` is a VM path (for example one added with [`VmSpec::file`]).
    pub argv: Vec<String>,
    /// Extra environment variables.
    pub env: Vec<(String, String)>,
    /// Kill the command (SIGKILL) after this long; the exit code is then 137.
    pub timeout: Option<Duration>,
}

impl VmCommand {
    /// A command named `name` running `argv`.
    pub fn new(name: &str, argv: &[&str]) -> Self {
        Self {
            name: name.to_owned(),
            argv: argv.iter().map(|a| (*a).to_owned()).collect(),
            env: Vec::new(),
            timeout: None,
        }
    }

    /// Adds an environment variable.
    pub fn env(mut self, key: &str, value: &str) -> Self {
        self.env.push((key.to_owned(), value.to_owned()));
        self
    }

    /// Sets a per-command timeout.
    pub fn timeout(mut self, timeout: Duration) -> Self {
        self.timeout = Some(timeout);
        self
    }
}

/// What to put into the VM and what to run there.
#[derive(Debug, Clone)]
pub struct VmSpec {
    /// (path in the VM, path on the host). Executables also get their shared libraries.
    pub files: Vec<(String, PathBuf)>,
    /// (directory in the VM, directory on the host): copied as they are (symlinks kept,
    /// modification times preserved); ELF files in them get their shared libraries.
    pub trees: Vec<(String, PathBuf)>,
    /// Patterns (tar `--exclude`) left out of every tree.
    pub excludes: Vec<String>,
    /// Run in order; a failing command does not stop the later ones.
    pub commands: Vec<VmCommand>,
    /// vcan interfaces created (and set up) before the commands run.
    pub vcan: Vec<String>,
    /// Wall-clock limit for the whole VM run, boot included.
    pub timeout: Duration,
}

impl VmSpec {
    /// An empty spec with interfaces `vcan0` and `vcan1`.
    pub fn new(timeout: Duration) -> Self {
        Self {
            files: Vec::new(),
            trees: Vec::new(),
            excludes: Vec::new(),
            commands: Vec::new(),
            vcan: vec!["vcan0".into(), "vcan1".into()],
            timeout,
        }
    }

    /// Puts host file `host` at `vm_path` (absolute) in the VM.
    pub fn file(mut self, vm_path: &str, host: impl Into<PathBuf>) -> Self {
        self.files.push((vm_path.to_owned(), host.into()));
        self
    }

    /// Puts the contents of host directory `host` at `vm_dir` (absolute) in the VM.
    pub fn tree(mut self, vm_dir: &str, host: impl Into<PathBuf>) -> Self {
        self.trees.push((vm_dir.to_owned(), host.into()));
        self
    }

    /// Leaves what matches `pattern` (tar `--exclude`: a name or glob at any depth) out
    /// of every tree.
    pub fn exclude(mut self, pattern: &str) -> Self {
        self.excludes.push(pattern.to_owned());
        self
    }

    /// Puts the independent CAN tools of `tools` into the VM at their host paths (so a
    /// command line naming them works natively and in the VM alike): the python
    /// interpreter with its standard library (without tests, IDLE, Tk, lib2to3 and the
    /// static libpython), the unpacked CANopen stack, and the can-utils programs.
    pub fn tools(mut self, tools: &Tools) -> Self {
        self = self.file(&path_str(&tools.python), &tools.python);
        for dir in [&tools.python_lib, &tools.python_site] {
            self = self.tree(&path_str(dir), dir);
        }
        for unwanted in [
            "./config-3.*",
            "./test",
            "./idlelib",
            "./tkinter",
            "./turtledemo",
            "./lib2to3",
            "./ensurepip",
            "./pydoc_data",
            "_test*.so",
            "xx*.so",
        ] {
            self = self.exclude(unwanted);
        }
        for name in CAN_UTILS {
            let exe = tools.can_utils.join(name);
            self = self.file(&path_str(&exe), exe);
        }
        self
    }

    /// Adds a command.
    pub fn command(mut self, command: VmCommand) -> Self {
        self.commands.push(command);
        self
    }

    /// Puts `host` at `/opt/gantry/bin/<file name>` (once) and runs it with
    /// `args` as command `name`.
    pub fn executable(self, name: &str, host: &Path, args: &[&str]) -> Self {
        let vm_path = vm_bin_path(host);
        let mut spec = if self.files.iter().any(|(v, _)| *v == vm_path) {
            self
        } else {
            self.file(&vm_path, host)
        };
        let mut argv = vec![vm_path.as_str()];
        argv.extend_from_slice(args);
        spec.commands.push(VmCommand::new(name, &argv));
        spec
    }

    /// Sets the vcan interfaces to create.
    pub fn vcan(mut self, ifaces: &[&str]) -> Self {
        self.vcan = ifaces.iter().map(|i| (*i).to_owned()).collect();
        self
    }
}

fn path_str(path: &Path) -> String {
    path.to_string_lossy().into_owned()
}

fn vm_bin_path(host: &Path) -> String {
    let name = host
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "exe".into());
    format!("{VM_BIN_DIR}/{name}")
}

/// Where the commands ran.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum VcanMode {
    /// On this machine's kernel.
    Native,
    /// Inside the qemu VM.
    Vm,
}

/// Result of a run: exit code per command and the full console log.
#[derive(Debug, Clone)]
pub struct VmOutcome {
    /// Native or VM.
    pub mode: VcanMode,
    /// Exit code per command name (commands that never finished are absent).
    pub exit_codes: BTreeMap<String, i32>,
    /// Everything the commands (and, in the VM, `/init`) printed, `\r` removed.
    pub console: String,
    /// From qemu start to `VCAN-VM-READY` (VM mode only).
    pub boot_time: Option<Duration>,
    /// Whole run, preparation and initramfs build included.
    pub elapsed: Duration,
}

impl VmOutcome {
    /// Exit code of command `name`, if it finished.
    pub fn exit_code(&self, name: &str) -> Option<i32> {
        self.exit_codes.get(name).copied()
    }

    /// Console lines between `VCAN-TEST-BEGIN name` and `VCAN-TEST-EXIT name`.
    pub fn output_of(&self, name: &str) -> String {
        section(&self.console, name)
    }
}

fn section(console: &str, name: &str) -> String {
    let mut out = String::new();
    let mut inside = false;
    for line in console.lines() {
        if let Some(n) = sentinel_arg(line, BEGIN_SENTINEL) {
            inside = n == name;
            continue;
        }
        if let Some(rest) = sentinel_arg(line, EXIT_SENTINEL) {
            if rest.split_whitespace().next() == Some(name) {
                inside = false;
                continue;
            }
        }
        if inside {
            out.push_str(line);
            out.push('\n');
        }
    }
    out
}

/// The text after `sentinel ` when `line` contains it.
fn sentinel_arg<'a>(line: &'a str, sentinel: &str) -> Option<&'a str> {
    let at = line.find(sentinel)?;
    let rest = &line[at + sentinel.len()..];
    rest.strip_prefix(' ').map(str::trim)
}

/// Parses `VCAN-TEST-EXIT <name> <code>` lines.
pub fn parse_exit_codes(console: &str) -> BTreeMap<String, i32> {
    let mut codes = BTreeMap::new();
    for line in console.lines() {
        if let Some(rest) = sentinel_arg(line, EXIT_SENTINEL) {
            let mut it = rest.split_whitespace();
            if let (Some(name), Some(Ok(code))) = (it.next(), it.next().map(str::parse::<i32>)) {
                codes.insert(name.to_owned(), code);
            }
        }
    }
    codes
}

/// Why a run could not produce exit codes for every command.
#[derive(Debug)]
pub enum VmError {
    /// A host prerequisite is missing or could not be installed/fetched;
    /// the message names it and the install command.
    Prerequisite(String),
    /// `build-initramfs.sh` failed.
    Build(String),
    /// qemu (or a native command) could not be started.
    Spawn(String),
    /// `/init` printed `VCAN-VM-SETUP-FAILED`.
    SetupFailed {
        /// What failed (for example `insmod vcan.ko`).
        reason: String,
        /// Console so far.
        console: String,
    },
    /// The run exceeded [`VmSpec::timeout`].
    Timeout {
        /// The limit.
        after: Duration,
        /// Console so far.
        console: String,
    },
    /// The VM stopped before every command printed its exit sentinel.
    Incomplete {
        /// Commands without an exit code.
        missing: Vec<String>,
        /// qemu's exit status.
        status: String,
        /// Whole console.
        console: String,
    },
}

impl fmt::Display for VmError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            VmError::Prerequisite(m) => write!(f, "vcan VM prerequisite missing: {m}"),
            VmError::Build(m) => write!(f, "building the vcan VM initramfs failed: {m}"),
            VmError::Spawn(m) => write!(f, "could not start: {m}"),
            VmError::SetupFailed { reason, console } => {
                write!(f, "vcan VM setup failed: {reason}\n--- console ---\n{console}")
            }
            VmError::Timeout { after, console } => {
                write!(f, "vcan run timed out after {after:?}\n--- console ---\n{console}")
            }
            VmError::Incomplete {
                missing,
                status,
                console,
            } => write!(
                f,
                "vcan VM stopped ({status}) before these commands finished: {}\n--- console ---\n{console}",
                missing.join(", ")
            ),
        }
    }
}

impl std::error::Error for VmError {}

fn mode_from_env() -> Result<Option<VcanMode>, VmError> {
    match std::env::var("GANTRY_VCAN_MODE").as_deref() {
        Err(_) | Ok("") | Ok("auto") => Ok(None),
        Ok("native") => Ok(Some(VcanMode::Native)),
        Ok("vm") => Ok(Some(VcanMode::Vm)),
        Ok(other) => Err(VmError::Prerequisite(format!(
            "GANTRY_VCAN_MODE={other}: expected auto, native or vm"
        ))),
    }
}

fn iface_is_up(iface: &str) -> bool {
    std::fs::read_to_string(format!("/sys/class/net/{iface}/flags"))
        .ok()
        .and_then(|s| u32::from_str_radix(s.trim().trim_start_matches("0x"), 16).ok())
        .is_some_and(|flags| flags & 1 != 0) // IFF_UP
}

fn quiet(cmd: &mut Command) -> bool {
    cmd.stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success())
}

/// Makes sure `ifaces` exist as vcan interfaces on this kernel and are up,
/// creating them (needs root) when the kernel supports vcan. False when this
/// kernel cannot provide them.
pub fn ensure_native_vcan(ifaces: &[&str]) -> bool {
    for iface in ifaces {
        if iface_is_up(iface) {
            continue;
        }
        if !Path::new("/sys/class/net").join(iface).exists() {
            if !Path::new("/sys/module/vcan").exists() {
                // Loads the module if there is one; harmless if built in or absent.
                quiet(Command::new("modprobe").arg("vcan"));
            }
            if !quiet(Command::new("ip").args(["link", "add", "dev", iface, "type", "vcan"])) {
                return false;
            }
        }
        if !quiet(Command::new("ip").args(["link", "set", "up", iface])) || !iface_is_up(iface) {
            return false;
        }
    }
    true
}

/// True when this machine's kernel gives us `vcan0` and `vcan1` (existing or
/// created now). `GANTRY_VCAN_MODE=vm` forces false, `native` forces true.
pub fn vcan_available_natively() -> bool {
    match mode_from_env() {
        Ok(Some(VcanMode::Vm)) => false,
        Ok(Some(VcanMode::Native)) => true,
        _ => ensure_native_vcan(&["vcan0", "vcan1"]),
    }
}

/// Runs `spec` on real vcan: natively if [`vcan_available_natively`]-style
/// detection succeeds for `spec.vcan`, otherwise in the VM.
pub fn run_on_vcan(spec: &VmSpec) -> Result<VmOutcome, VmError> {
    let ifaces: Vec<&str> = spec.vcan.iter().map(String::as_str).collect();
    match mode_from_env()? {
        Some(VcanMode::Vm) => run_vm(spec),
        Some(VcanMode::Native) => {
            if !ensure_native_vcan(&ifaces) {
                return Err(VmError::Prerequisite(format!(
                    "GANTRY_VCAN_MODE=native but this kernel cannot provide {ifaces:?} \
                     (try: modprobe vcan; ip link add dev vcan0 type vcan; ip link set up vcan0)"
                )));
            }
            run_native(spec)
        }
        None if ensure_native_vcan(&ifaces) => run_native(spec),
        None => run_vm(spec),
    }
}

/// The brief form: runs each `(executable, args)` in the VM (always the VM,
/// see [`run_on_vcan`] for the native-first variant). Command names are the
/// executables' file names (suffixed `-2`, `-3`… when repeated).
pub fn run_in_vm(
    executables: &[(&Path, &[&str])],
    timeout: Duration,
) -> Result<VmOutcome, VmError> {
    let mut spec = VmSpec::new(timeout);
    let mut used: BTreeMap<String, usize> = BTreeMap::new();
    for (exe, args) in executables {
        let base = exe
            .file_name()
            .map(|n| n.to_string_lossy().replace(char::is_whitespace, "_"))
            .unwrap_or_else(|| "exe".into());
        let n = used.entry(base.clone()).or_insert(0);
        *n += 1;
        let name = if *n == 1 { base } else { format!("{base}-{n}") };
        spec = spec.executable(&name, exe, args);
    }
    run_vm(&spec)
}

fn sh_quote(s: &str) -> String {
    format!("'{}'", s.replace('\'', r"'\''"))
}

/// The `/gantry/commands.sh` fragment that `/init` sources.
pub fn commands_script(spec: &VmSpec) -> String {
    let mut s = String::from("# generated by tests/src/vm.rs\n");
    for c in &spec.commands {
        s.push_str(&format!(
            "echo {}\n",
            sh_quote(&format!("{BEGIN_SENTINEL} {}", c.name))
        ));
        s.push_str("( cd /tmp && exec");
        if let Some(t) = c.timeout {
            s.push_str(&format!(" timeout -s KILL {}", t.as_secs().max(1)));
        }
        if !c.env.is_empty() {
            s.push_str(" env");
            for (k, v) in &c.env {
                s.push(' ');
                s.push_str(&sh_quote(&format!("{k}={v}")));
            }
        }
        for a in &c.argv {
            s.push(' ');
            s.push_str(&sh_quote(a));
        }
        s.push_str(" ) </dev/null\n");
        s.push_str(&format!("echo \"{EXIT_SENTINEL} {} $?\"\n", c.name));
    }
    s
}

fn validate(spec: &VmSpec) -> Result<(), VmError> {
    let mut names = std::collections::BTreeSet::new();
    for c in &spec.commands {
        if c.name.is_empty()
            || c.name.contains(char::is_whitespace)
            || c.name.contains(['\'', '"', '$', '`', '\\'])
        {
            return Err(VmError::Build(format!("bad command name {:?}", c.name)));
        }
        if !names.insert(&c.name) {
            return Err(VmError::Build(format!(
                "duplicate command name {:?}",
                c.name
            )));
        }
        if c.argv.is_empty() {
            return Err(VmError::Build(format!(
                "command {} has an empty argv",
                c.name
            )));
        }
    }
    for iface in &spec.vcan {
        if iface.is_empty()
            || iface.len() > 15
            || !iface
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || "-_.".contains(c))
        {
            return Err(VmError::Build(format!("bad interface name {iface:?}")));
        }
    }
    for (vm, host) in &spec.trees {
        if !vm.starts_with('/') || vm.contains('=') {
            return Err(VmError::Build(format!(
                "VM directory must be absolute without '=': {vm}"
            )));
        }
        if !host.is_dir() {
            return Err(VmError::Build(format!(
                "host directory {} (for {vm}) does not exist",
                host.display()
            )));
        }
    }
    for (vm, host) in &spec.files {
        if !vm.starts_with('/') || vm.contains('=') {
            return Err(VmError::Build(format!(
                "VM path must be absolute without '=': {vm}"
            )));
        }
        if !host.exists() {
            return Err(VmError::Build(format!(
                "host file {} (for {vm}) does not exist",
                host.display()
            )));
        }
    }
    Ok(())
}

fn echo_enabled() -> bool {
    std::env::var("GANTRY_VM_QUIET").as_deref() != Ok("1")
}

/// Output of `prepare.sh`.
#[derive(Debug, Clone)]
pub struct Prepared {
    /// Kernel image to boot.
    pub kernel: PathBuf,
    /// Directory with the CAN modules.
    pub modules: PathBuf,
    /// Static busybox.
    pub busybox: PathBuf,
}

/// The independent CAN tools the suite runs against `can-bridge`, as `prepare.sh` found or
/// fetched them on this host; [`VmSpec::tools`] puts them into the VM at the same paths.
#[derive(Debug, Clone)]
pub struct Tools {
    /// Debian's `python3.11`.
    pub python: PathBuf,
    /// Its standard library directory.
    pub python_lib: PathBuf,
    /// The unpacked wheels of `tests/vm/python/requirements.txt` (canopen, python-can, ...),
    /// for `PYTHONPATH`.
    pub python_site: PathBuf,
    /// Directory holding the can-utils programs [`CAN_UTILS`].
    pub can_utils: PathBuf,
}

/// The can-utils programs the suite uses.
pub const CAN_UTILS: [&str; 4] = ["cangen", "candump", "canplayer", "cansend"];

/// What `prepare.sh` printed: its `KEY=VALUE` lines, and its diagnostics.
struct PrepareOutput {
    lines: BTreeMap<String, PathBuf>,
    stderr: String,
}

impl PrepareOutput {
    fn get(&self, key: &str) -> Result<PathBuf, VmError> {
        self.lines.get(key).cloned().ok_or_else(|| {
            VmError::Prerequisite(format!(
                "prepare.sh printed no {key} (printed {:?}):\n{}",
                self.lines, self.stderr
            ))
        })
    }
}

/// Runs `tests/vm/prepare.sh ARGS`.
fn run_prepare(args: &[&str]) -> Result<PrepareOutput, VmError> {
    let script = scripts_dir().join("prepare.sh");
    let out = Command::new("bash")
        .arg(&script)
        .args(args)
        .stdin(Stdio::null())
        .output()
        .map_err(|e| VmError::Prerequisite(format!("cannot run bash {}: {e}", script.display())))?;
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    if !out.status.success() {
        return Err(VmError::Prerequisite(format!(
            "{} failed ({}):\n{stderr}",
            script.display(),
            out.status
        )));
    }
    let lines = String::from_utf8_lossy(&out.stdout)
        .lines()
        .filter_map(|l| l.split_once('='))
        .map(|(k, v)| (k.to_owned(), PathBuf::from(v)))
        .collect();
    Ok(PrepareOutput { lines, stderr })
}

fn tools_of(out: &PrepareOutput) -> Result<Tools, VmError> {
    let tools = Tools {
        python: out.get("VM_PYTHON")?,
        python_lib: out.get("VM_PYTHON_LIB")?,
        python_site: out.get("VM_PYTHON_SITE")?,
        can_utils: out.get("VM_CAN_UTILS")?,
    };
    let mut paths = vec![
        tools.python.clone(),
        tools.python_lib.clone(),
        tools.python_site.clone(),
    ];
    paths.extend(CAN_UTILS.iter().map(|name| tools.can_utils.join(name)));
    for path in paths {
        if !path.exists() {
            return Err(VmError::Prerequisite(format!(
                "{} does not exist although prepare.sh reported it (install: \
                 apt-get install -y --no-install-recommends can-utils python3.11; \
                 then rerun tests/vm/prepare.sh)",
                path.display()
            )));
        }
    }
    Ok(tools)
}

/// Runs `tests/vm/prepare.sh`: checks (outside CI: installs) host packages and
/// fetches/caches the kernel and the Python CANopen stack.
pub fn prepare() -> Result<Prepared, VmError> {
    let out = run_prepare(&[])?;
    Ok(Prepared {
        kernel: out.get("VM_KERNEL")?,
        modules: out.get("VM_MODULES")?,
        busybox: out.get("VM_BUSYBOX")?,
    })
}

/// Runs `tests/vm/prepare.sh --tools-only`: the can-utils and the Python CANopen stack
/// (installed or fetched outside CI), without the kernel, for a native run too.
pub fn prepare_tools() -> Result<Tools, VmError> {
    tools_of(&run_prepare(&["--tools-only"])?)
}

static RUN_COUNTER: AtomicUsize = AtomicUsize::new(0);

struct WorkDir(PathBuf);

impl Drop for WorkDir {
    fn drop(&mut self) {
        if std::env::var_os("GANTRY_VM_KEEP").is_none() {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }
}

fn work_dir() -> Result<WorkDir, VmError> {
    let base = option_env!("CARGO_TARGET_TMPDIR")
        .map(PathBuf::from)
        .unwrap_or_else(std::env::temp_dir);
    let dir = base.join(format!(
        "gantry-vm-{}-{}",
        std::process::id(),
        RUN_COUNTER.fetch_add(1, Ordering::Relaxed)
    ));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir)
        .map_err(|e| VmError::Build(format!("create {}: {e}", dir.display())))?;
    Ok(WorkDir(dir))
}

/// Builds the initramfs for `spec` into `out` (uncompressed newc cpio).
pub fn build_initramfs(spec: &VmSpec, prepared: &Prepared, out: &Path) -> Result<(), VmError> {
    validate(spec)?;
    let commands = out.with_extension("commands.sh");
    std::fs::write(&commands, commands_script(spec))
        .map_err(|e| VmError::Build(format!("write {}: {e}", commands.display())))?;
    let mut cmd = Command::new("bash");
    cmd.arg(scripts_dir().join("build-initramfs.sh"))
        .arg("--out")
        .arg(out)
        .arg("--commands")
        .arg(&commands)
        .arg("--vcan")
        .arg(spec.vcan.join(","))
        .env("VM_MODULES", &prepared.modules)
        .env("VM_BUSYBOX", &prepared.busybox)
        .stdin(Stdio::null());
    for (flag, list) in [("--file", &spec.files), ("--tree", &spec.trees)] {
        for (vm, host) in list {
            let mut arg = std::ffi::OsString::from(format!("{vm}="));
            arg.push(host.as_os_str());
            cmd.arg(flag).arg(arg);
        }
    }
    for pattern in &spec.excludes {
        cmd.arg("--exclude").arg(pattern);
    }
    let o = cmd
        .output()
        .map_err(|e| VmError::Build(format!("cannot run build-initramfs.sh: {e}")))?;
    if !o.status.success() {
        return Err(VmError::Build(format!(
            "{}\n{}",
            o.status,
            String::from_utf8_lossy(&o.stderr)
        )));
    }
    Ok(())
}

/// How one qemu run ended.
enum BootEnd {
    /// qemu exited by itself.
    Exited(ExitStatus),
    /// The overall deadline passed.
    TimedOut,
    /// No `VCAN-VM-READY` within the boot limit (a hung boot).
    NoReady(Duration),
}

struct Boot {
    end: BootEnd,
    console: String,
    boot_time: Option<Duration>,
    setup_failed: Option<String>,
}

/// Limit for reaching `VCAN-VM-READY` (`GANTRY_VM_BOOT_TIMEOUT` seconds, default 90).
fn boot_limit() -> Duration {
    let secs = std::env::var("GANTRY_VM_BOOT_TIMEOUT")
        .ok()
        .and_then(|s| s.parse::<u64>().ok())
        .unwrap_or(90);
    Duration::from_secs(secs)
}

fn boot_once(prepared: &Prepared, initrd: &Path, deadline: Instant) -> Result<Boot, VmError> {
    let mut child = Command::new("bash")
        .arg(scripts_dir().join("boot.sh"))
        .arg("--kernel")
        .arg(&prepared.kernel)
        .arg("--initrd")
        .arg(initrd)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .map_err(|e| VmError::Spawn(format!("bash boot.sh: {e}")))?;
    let boot_start = Instant::now();
    let ready_deadline = boot_start + boot_limit();
    let (tx, rx) = mpsc::channel::<String>();
    let stdout = child.stdout.take().expect("piped stdout");
    let reader = std::thread::spawn(move || {
        let mut r = BufReader::new(stdout);
        let mut buf = Vec::new();
        loop {
            buf.clear();
            match r.read_until(b'\n', &mut buf) {
                Ok(0) | Err(_) => break,
                Ok(_) => {
                    let line = String::from_utf8_lossy(&buf).replace('\r', "");
                    if tx.send(line.trim_end_matches('\n').to_owned()).is_err() {
                        break;
                    }
                }
            }
        }
    });
    let mut stderr = child.stderr.take().expect("piped stderr");
    let err_reader = std::thread::spawn(move || {
        let mut s = String::new();
        let _ = stderr.read_to_string(&mut s);
        s
    });

    let echo = echo_enabled();
    let mut console = String::new();
    let mut boot_time = None;
    let mut setup_failed = None;
    let mut end = None;
    loop {
        let now = Instant::now();
        let limit = if boot_time.is_none() {
            deadline.min(ready_deadline)
        } else {
            deadline
        };
        if now >= limit {
            end = Some(if now >= deadline {
                BootEnd::TimedOut
            } else {
                BootEnd::NoReady(boot_limit())
            });
            break;
        }
        match rx.recv_timeout(limit - now) {
            Ok(line) => {
                if echo {
                    eprintln!("[vm] {line}");
                }
                if boot_time.is_none() && line.contains(READY_SENTINEL) {
                    boot_time = Some(boot_start.elapsed());
                }
                if let Some(reason) = sentinel_arg(&line, SETUP_FAILED_SENTINEL) {
                    setup_failed = Some(reason.to_owned());
                }
                console.push_str(&line);
                console.push('\n');
            }
            Err(mpsc::RecvTimeoutError::Disconnected) => break,
            Err(mpsc::RecvTimeoutError::Timeout) => {}
        }
    }
    if end.is_some() {
        let _ = child.kill(); // boot.sh execs qemu: this is qemu
    }
    let status = child
        .wait()
        .map_err(|e| VmError::Spawn(format!("wait for qemu: {e}")))?;
    let _ = reader.join();
    let qemu_stderr = err_reader.join().unwrap_or_default();
    if !qemu_stderr.trim().is_empty() {
        console.push_str("--- qemu stderr ---\n");
        console.push_str(&qemu_stderr);
    }
    Ok(Boot {
        end: end.unwrap_or(BootEnd::Exited(status)),
        console,
        boot_time,
        setup_failed,
    })
}

/// Always runs `spec` in the VM. A boot that does not reach `VCAN-VM-READY`
/// within `GANTRY_VM_BOOT_TIMEOUT` (90 s) is retried once.
pub fn run_vm(spec: &VmSpec) -> Result<VmOutcome, VmError> {
    let start = Instant::now();
    let deadline = start + spec.timeout;
    validate(spec)?;
    let prepared = prepare()?;
    let dir = work_dir()?;
    let initrd = dir.0.join("initrd.cpio");
    build_initramfs(spec, &prepared, &initrd)?;

    let mut earlier = String::new();
    let mut attempt = 1;
    let boot = loop {
        let boot = boot_once(&prepared, &initrd, deadline)?;
        match boot.end {
            BootEnd::NoReady(limit) if attempt < 2 && Instant::now() < deadline => {
                eprintln!("[vm] no {READY_SENTINEL} within {limit:?}: killed qemu, booting again");
                earlier.push_str(&format!(
                    "--- boot attempt {attempt} (hung, killed) ---\n{}",
                    boot.console
                ));
                attempt += 1;
            }
            _ => break boot,
        }
    };
    let console = format!("{earlier}{}", boot.console);
    let status = match boot.end {
        BootEnd::Exited(status) => status.to_string(),
        BootEnd::TimedOut => {
            return Err(VmError::Timeout {
                after: spec.timeout,
                console,
            })
        }
        BootEnd::NoReady(limit) => {
            return Err(VmError::Incomplete {
                missing: spec.commands.iter().map(|c| c.name.clone()).collect(),
                status: format!("boot hung twice: no {READY_SENTINEL} within {limit:?}"),
                console,
            })
        }
    };
    if let Some(reason) = boot.setup_failed {
        return Err(VmError::SetupFailed { reason, console });
    }
    let exit_codes = parse_exit_codes(&boot.console);
    let missing: Vec<String> = spec
        .commands
        .iter()
        .filter(|c| !exit_codes.contains_key(&c.name))
        .map(|c| c.name.clone())
        .collect();
    if !missing.is_empty() {
        return Err(VmError::Incomplete {
            missing,
            status,
            console,
        });
    }
    Ok(VmOutcome {
        mode: VcanMode::Vm,
        exit_codes,
        console,
        boot_time: boot.boot_time,
        elapsed: start.elapsed(),
    })
}

fn status_code(status: ExitStatus) -> i32 {
    use std::os::unix::process::ExitStatusExt;
    status
        .code()
        .unwrap_or_else(|| 128 + status.signal().unwrap_or(0))
}

/// Runs `spec` on this machine (vcan must already be there): VM paths of
/// `spec.files` in the arguments are replaced by their host paths. The
/// console has the same sentinel lines as in the VM.
pub fn run_native(spec: &VmSpec) -> Result<VmOutcome, VmError> {
    let start = Instant::now();
    validate(spec)?;
    let map: BTreeMap<&str, &Path> = spec
        .files
        .iter()
        .map(|(v, h)| (v.as_str(), h.as_path()))
        .collect();
    let echo = echo_enabled();
    let mut console = String::new();
    let mut exit_codes = BTreeMap::new();
    for c in &spec.commands {
        console.push_str(&format!("{BEGIN_SENTINEL} {}\n", c.name));
        let args: Vec<std::ffi::OsString> = c
            .argv
            .iter()
            .map(|a| {
                map.get(a.as_str())
                    .map_or_else(|| a.into(), |h| h.as_os_str().to_owned())
            })
            .collect();
        let mut child = Command::new(&args[0])
            .args(&args[1..])
            .envs(c.env.iter().map(|(k, v)| (k, v)))
            .current_dir(std::env::temp_dir())
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .map_err(|e| VmError::Spawn(format!("{:?}: {e}", args[0])))?;
        let mut out = child.stdout.take().expect("piped");
        let mut err = child.stderr.take().expect("piped");
        let t_out = std::thread::spawn(move || {
            let mut s = Vec::new();
            let _ = out.read_to_end(&mut s);
            s
        });
        let t_err = std::thread::spawn(move || {
            let mut s = Vec::new();
            let _ = err.read_to_end(&mut s);
            s
        });
        let limit = c.timeout.unwrap_or(spec.timeout);
        let cmd_start = Instant::now();
        let status = loop {
            if let Some(st) = child
                .try_wait()
                .map_err(|e| VmError::Spawn(e.to_string()))?
            {
                break Some(st);
            }
            if cmd_start.elapsed() >= limit || start.elapsed() >= spec.timeout {
                let _ = child.kill();
                let _ = child.wait();
                break None;
            }
            std::thread::sleep(Duration::from_millis(20));
        };
        let text = format!(
            "{}{}",
            String::from_utf8_lossy(&t_out.join().unwrap_or_default()),
            String::from_utf8_lossy(&t_err.join().unwrap_or_default())
        );
        if echo {
            for line in text.lines() {
                eprintln!("[native] {line}");
            }
        }
        console.push_str(&text);
        if !text.is_empty() && !text.ends_with('\n') {
            console.push('\n');
        }
        match status {
            Some(st) => {
                let code = status_code(st);
                console.push_str(&format!("{EXIT_SENTINEL} {} {code}\n", c.name));
                exit_codes.insert(c.name.clone(), code);
            }
            None if c.timeout.is_some() && start.elapsed() < spec.timeout => {
                console.push_str(&format!("{EXIT_SENTINEL} {} 137\n", c.name));
                exit_codes.insert(c.name.clone(), 137);
            }
            None => {
                return Err(VmError::Timeout {
                    after: spec.timeout,
                    console,
                })
            }
        }
    }
    Ok(VmOutcome {
        mode: VcanMode::Native,
        exit_codes,
        console,
        boot_time: None,
        elapsed: start.elapsed(),
    })
}

/// A minimal test runner for binaries that run on vcan (the `vcan-suite`
/// binary): named cases, `VCAN-CASE` result lines, a summary, exit status.
pub mod suite {
    use std::collections::BTreeMap;
    use std::path::PathBuf;
    use std::sync::OnceLock;
    use std::time::Instant;

    /// What a case returns.
    pub type CaseResult = Result<(), Box<dyn std::error::Error>>;
    /// A named case.
    pub type Case = (&'static str, fn() -> CaseResult);

    /// Prefix of the per-case result lines: `VCAN-CASE <name> ok|FAILED <why>`.
    pub const CASE_PREFIX: &str = "VCAN-CASE";
    /// Prefix of the summary line: `VCAN-SUITE <passed> passed <failed> failed`.
    pub const SUMMARY_PREFIX: &str = "VCAN-SUITE";

    /// One parsed result line.
    #[derive(Debug, Clone, PartialEq, Eq)]
    pub struct CaseOutcome {
        /// Case name.
        pub name: String,
        /// Passed?
        pub passed: bool,
        /// Rest of the line (duration, failure reason).
        pub detail: String,
    }

    /// Parses the `VCAN-CASE` lines of a suite's output.
    pub fn parse(output: &str) -> Vec<CaseOutcome> {
        output
            .lines()
            .filter_map(|l| {
                let rest = l
                    .get(l.find(CASE_PREFIX)? + CASE_PREFIX.len()..)?
                    .strip_prefix(' ')?;
                let mut it = rest.splitn(3, ' ');
                let name = it.next()?.to_owned();
                let passed = match it.next()? {
                    "ok" => true,
                    "FAILED" => false,
                    _ => return None,
                };
                Some(CaseOutcome {
                    name,
                    passed,
                    detail: it.next().unwrap_or("").trim().to_owned(),
                })
            })
            .collect()
    }

    /// Option that names a tool for the cases: `--tool NAME=PATH`.
    pub const TOOL_OPTION: &str = "--tool";

    static TOOLS: OnceLock<BTreeMap<String, PathBuf>> = OnceLock::new();

    /// The path given as `--tool name=PATH`; the error says how the suite must be started.
    pub fn tool(name: &str) -> Result<PathBuf, String> {
        TOOLS
            .get()
            .and_then(|tools| tools.get(name))
            .cloned()
            .ok_or_else(|| {
                format!(
                    "vcan-suite was started without {TOOL_OPTION} {name}=PATH \
                     (tests/tests/vcan.rs passes it; see tests/vm/README.md)"
                )
            })
    }

    /// Splits the command line into `--tool` settings and the rest.
    fn take_tools(args: Vec<String>) -> Result<(BTreeMap<String, PathBuf>, Vec<String>), String> {
        let mut tools = BTreeMap::new();
        let mut rest = Vec::new();
        let mut args = args.into_iter();
        while let Some(arg) = args.next() {
            if arg != TOOL_OPTION {
                rest.push(arg);
                continue;
            }
            let setting = args
                .next()
                .ok_or_else(|| format!("{TOOL_OPTION} needs NAME=PATH"))?;
            let (name, path) = setting
                .split_once('=')
                .ok_or_else(|| format!("{TOOL_OPTION} {setting}: expected NAME=PATH"))?;
            tools.insert(name.to_owned(), PathBuf::from(path));
        }
        Ok((tools, rest))
    }

    /// Runs `cases` per the command line (`--list`, `--exact NAME`, substring
    /// filters, and `--tool NAME=PATH` for [`tool`]) and returns the process exit
    /// code: 0 only when at least one case ran and all passed.
    pub fn main(cases: &[Case]) -> std::process::ExitCode {
        let (tools, args) = match take_tools(std::env::args().skip(1).collect()) {
            Ok(split) => split,
            Err(e) => {
                eprintln!("vcan-suite: {e}");
                return std::process::ExitCode::FAILURE;
            }
        };
        let _ = TOOLS.set(tools);
        if args.iter().any(|a| a == "--list") {
            for (name, _) in cases {
                println!("{name}");
            }
            return std::process::ExitCode::SUCCESS;
        }
        let exact = args.iter().any(|a| a == "--exact");
        let filters: Vec<&String> = args.iter().filter(|a| !a.starts_with("--")).collect();
        let selected = |name: &str| {
            filters.is_empty()
                || filters.iter().any(|f| {
                    if exact {
                        name == f.as_str()
                    } else {
                        name.contains(f.as_str())
                    }
                })
        };
        let (mut passed, mut failed) = (0usize, 0usize);
        for (name, case) in cases.iter().filter(|(n, _)| selected(n)) {
            println!("VCAN-CASE-START {name}");
            let t = Instant::now();
            let result = std::panic::catch_unwind(case);
            let ms = t.elapsed().as_millis();
            match result {
                Ok(Ok(())) => {
                    passed += 1;
                    println!("{CASE_PREFIX} {name} ok {ms} ms");
                }
                Ok(Err(e)) => {
                    failed += 1;
                    println!(
                        "{CASE_PREFIX} {name} FAILED {}",
                        e.to_string().replace('\n', " | ")
                    );
                }
                Err(p) => {
                    failed += 1;
                    let msg = p
                        .downcast_ref::<String>()
                        .cloned()
                        .or_else(|| p.downcast_ref::<&str>().map(|s| (*s).to_owned()))
                        .unwrap_or_else(|| "panic".into());
                    println!(
                        "{CASE_PREFIX} {name} FAILED panicked: {}",
                        msg.replace('\n', " | ")
                    );
                }
            }
        }
        println!("{SUMMARY_PREFIX} {passed} passed {failed} failed");
        if failed == 0 && passed > 0 {
            std::process::ExitCode::SUCCESS
        } else {
            std::process::ExitCode::FAILURE
        }
    }
}

#[cfg(test)]
mod unit {
    use super::*;

    #[test]
    fn parses_sentinels_and_sections() {
        let console =
            "junk\nVCAN-TEST-BEGIN a\nline 1\nVCAN-TEST-EXIT a 0\n[ 1.0] x VCAN-TEST-EXIT b 3\n";
        let codes = parse_exit_codes(console);
        assert_eq!(codes.get("a"), Some(&0));
        assert_eq!(codes.get("b"), Some(&3));
        assert_eq!(section(console, "a"), "line 1\n");
    }

    #[test]
    fn quotes_arguments_for_sh() {
        let spec = VmSpec::new(Duration::from_secs(1))
            .command(VmCommand::new("x", &["/bin/echo", "it's", "a b"]).env("K", "v w"));
        let s = commands_script(&spec);
        assert!(s.contains(r"'/bin/echo' 'it'\''s' 'a b'"), "{s}");
        assert!(s.contains("env 'K=v w'"), "{s}");
        assert!(s.contains("echo \"VCAN-TEST-EXIT x $?\""), "{s}");
    }

    #[test]
    fn parses_case_lines() {
        let out = "VCAN-CASE-START a\nVCAN-CASE a ok 3 ms\nVCAN-CASE b FAILED boom bang\nVCAN-SUITE 1 passed 1 failed\n";
        let cases = suite::parse(out);
        assert_eq!(cases.len(), 2);
        assert!(cases[0].passed && !cases[1].passed);
        assert_eq!(cases[1].detail, "boom bang");
    }
}
