//! Clock, pacing and real-time process setup.
//!
//! The pacer sleeps to an absolute CLOCK_MONOTONIC deadline minus a spin tail, then spins the
//! rest: a plain sleep cannot hold a 20 kHz period on a shared 2-core machine (wake-up jitter
//! of tens of microseconds), a plain spin burns a whole core. Timer slack is set to the
//! minimum so the kernel does not round the sleep up by its default 50 us.

use std::time::Duration;

/// CLOCK_MONOTONIC in nanoseconds.
pub fn monotonic_ns() -> u64 {
    clock_ns(libc::CLOCK_MONOTONIC)
}

/// CPU time this process has used so far, all threads [ns] (CLOCK_PROCESS_CPUTIME_ID).
pub fn process_cpu_ns() -> u64 {
    clock_ns(libc::CLOCK_PROCESS_CPUTIME_ID)
}

/// CLOCK_MONOTONIC_COARSE [ns]: the clock of [`monotonic_ns`], up to one scheduler tick
/// behind, read without the time-stamp counter (about 10 ns in the development VM against
/// 30): for a give-up time seconds away, which needs no more.
pub fn coarse_monotonic_ns() -> u64 {
    clock_ns(libc::CLOCK_MONOTONIC_COARSE)
}

/// Reads one of the clocks Linux always has (the three above) in nanoseconds: the one
/// `clock_gettime` call of the workspace.
fn clock_ns(clock: libc::clockid_t) -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec; the callers pass CLOCK_MONOTONIC,
    // CLOCK_MONOTONIC_COARSE or CLOCK_PROCESS_CPUTIME_ID, which always exist on Linux, so
    // the call cannot fail.
    unsafe { libc::clock_gettime(clock, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// Pins the calling thread (the whole process if it has one thread) to `cpu`.
pub fn pin_to_cpu(cpu: usize) -> std::io::Result<()> {
    if cpu >= libc::CPU_SETSIZE as usize {
        return Err(std::io::Error::new(
            std::io::ErrorKind::InvalidInput,
            format!(
                "CPU {cpu} is beyond the {} a cpu_set_t holds",
                libc::CPU_SETSIZE
            ),
        ));
    }
    // SAFETY: a zeroed cpu_set_t is a valid empty set; CPU_SET writes inside it (the index is
    // checked above); sched_setaffinity only reads it.
    let rc = unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        libc::CPU_SET(cpu, &mut set);
        libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set)
    };
    if rc == 0 {
        Ok(())
    } else {
        Err(std::io::Error::last_os_error())
    }
}

/// Sleeps until the absolute CLOCK_MONOTONIC time `deadline_ns` (no spin).
pub fn sleep_until_ns(deadline_ns: u64) {
    let ts = libc::timespec {
        tv_sec: (deadline_ns / 1_000_000_000) as libc::time_t,
        tv_nsec: (deadline_ns % 1_000_000_000) as libc::c_long,
    };
    loop {
        // SAFETY: `ts` is a valid timespec; a null remainder is allowed with TIMER_ABSTIME.
        let rc = unsafe {
            libc::clock_nanosleep(
                libc::CLOCK_MONOTONIC,
                libc::TIMER_ABSTIME,
                &ts,
                std::ptr::null_mut(),
            )
        };
        if rc != libc::EINTR {
            return;
        }
    }
}

/// Waits up to `timeout` until one of `fds` is ready (`ppoll`: a timeout to the nanosecond,
/// unlike a socket timeout counted in scheduler ticks); returns how many are, 0 when the
/// timeout passed or a signal ended the wait early (the caller looks and waits again).
/// The one `ppoll` of the workspace.
pub fn poll_fds(fds: &mut [libc::pollfd], timeout: std::time::Duration) -> std::io::Result<usize> {
    let ts = libc::timespec {
        tv_sec: timeout.as_secs().min(i32::MAX as u64) as libc::time_t,
        tv_nsec: timeout.subsec_nanos() as libc::c_long,
    };
    // SAFETY: `fds` is a valid, writable slice of pollfds (their descriptors are the
    // caller's, open for the call), a valid timespec, and a null signal mask (none changed).
    let rc = unsafe {
        libc::ppoll(
            fds.as_mut_ptr(),
            fds.len() as libc::nfds_t,
            &ts,
            std::ptr::null(),
        )
    };
    if rc < 0 {
        let error = std::io::Error::last_os_error();
        if error.kind() == std::io::ErrorKind::Interrupted {
            return Ok(0);
        }
        return Err(error);
    }
    Ok(rc as usize)
}

/// Waits until `deadline_ns`: sleeps to `deadline_ns - spin_tail_ns`, then spins.
pub fn wait_until_ns(deadline_ns: u64, spin_tail_ns: u64) {
    let now = monotonic_ns();
    if deadline_ns > now + spin_tail_ns {
        sleep_until_ns(deadline_ns - spin_tail_ns);
    }
    while monotonic_ns() < deadline_ns {
        std::hint::spin_loop();
    }
}

/// Whether a tick that woke `lateness_ns` late woke after the command deadline that lies
/// `deadline_after_tick_ns` after it: then no answer could have been in time, and a miss
/// is the timer's. The plant counts its `late_tick_misses` by it and `hil bench loop`'s
/// baseline its misses, so both use one criterion.
pub fn woke_past_deadline(lateness_ns: i64, deadline_after_tick_ns: u64) -> bool {
    u64::try_from(lateness_ns).is_ok_and(|late| late > deadline_after_tick_ns)
}

/// Fixed-rate absolute-deadline pacer: tick k is due at `start + k * period`, so lateness in
/// one cycle does not shift the following ones.
#[derive(Debug, Clone)]
pub struct Pacer {
    start_ns: u64,
    period_ns: u64,
    spin_tail_ns: u64,
    tick: u64,
}

impl Pacer {
    /// A pacer whose tick 0 is due at `start_ns`.
    pub fn new(start_ns: u64, period_ns: u64, spin_tail_ns: u64) -> Self {
        Self {
            start_ns,
            period_ns,
            spin_tail_ns,
            tick: 0,
        }
    }

    /// Due time of tick `tick` [ns].
    pub fn due_ns(&self, tick: u64) -> u64 {
        self.start_ns + tick * self.period_ns
    }

    /// Waits for the next tick and returns (tick index, lateness in ns). If a tick is already
    /// more than a full period late it is still served (the plant never skips a cycle of
    /// simulated time); the lateness shows it.
    pub fn wait_next(&mut self) -> (u64, i64) {
        let due = self.due_ns(self.tick);
        wait_until_ns(due, self.spin_tail_ns);
        let lateness = monotonic_ns() as i64 - due as i64;
        let tick = self.tick;
        self.tick += 1;
        (tick, lateness)
    }
}

/// Real-time settings for a process: each is optional and each failure is reported.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RtConfig {
    /// SCHED_FIFO priority (1..=99); `None` keeps the normal scheduler.
    pub fifo_priority: Option<i32>,
    /// CPU to pin every process to (overrides `pin`).
    pub cpu: Option<usize>,
    /// Pin each role to its own CPU: the plant-server to CPU 0, controller `i` to CPU
    /// `1 + i mod (n - 1)` (on a machine with n >= 2 CPUs). Measured here with
    /// `hil bench transport`: unpinned, a process woken from a block lands on its waker's
    /// CPU and the two then take turns on one core (p50 round trip 110-170 us with
    /// spin-then-block); pinned, the same strategies give 1.5 us p50. Default on.
    #[serde(default = "default_pin")]
    pub pin: bool,
    /// Lock all current and future memory (no page faults in the cycle).
    #[serde(default)]
    pub mlockall: bool,
}

fn default_pin() -> bool {
    true
}

impl Default for RtConfig {
    fn default() -> Self {
        Self {
            fifo_priority: None,
            cpu: None,
            mlockall: false,
            pin: default_pin(),
        }
    }
}

/// Which process applies the real-time settings (for per-role CPU pinning).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    /// The plant-server (or a bridge standing in for it).
    Plant,
    /// Controller number `i` of the scenario.
    Controller(usize),
    /// Anything else (recorder, bench peers): not pinned by role.
    Other,
}

/// CPUs online (at least 1). Not this process's affinity: a process that is already
/// pinned to one CPU still shares the machine's CPUs with the others of the run.
pub fn online_cpus() -> usize {
    // SAFETY: sysconf takes a constant and touches no memory.
    let online = unsafe { libc::sysconf(libc::_SC_NPROCESSORS_ONLN) };
    usize::try_from(online).unwrap_or(1).max(1)
}

/// The CPU a role is pinned to, if any. Isolated CPUs (see [`isolated_cpus`]) come first:
/// the plant gets the first of them, controllers the next ones, then the other CPUs.
pub fn role_cpu(config: &RtConfig, role: Role) -> Option<usize> {
    role_cpu_among(config, role, online_cpus(), &isolated_cpus())
}

/// [`role_cpu`] on a machine of `n_cpus` CPUs (numbered `0..n_cpus`) of which `isolated` are
/// kept free of other tasks by the kernel.
pub fn role_cpu_among(
    config: &RtConfig,
    role: Role,
    n_cpus: usize,
    isolated: &[usize],
) -> Option<usize> {
    if config.cpu.is_some() {
        return config.cpu;
    }
    if !config.pin || n_cpus < 2 {
        return None;
    }
    // Isolated CPUs first, then the rest in order: without isolated CPUs this is 0, 1, 2...
    let mut order: Vec<usize> = isolated.iter().copied().filter(|&c| c < n_cpus).collect();
    order.extend((0..n_cpus).filter(|c| !isolated.contains(c)));
    match role {
        Role::Plant => Some(order[0]),
        Role::Controller(i) => Some(order[1 + i % (n_cpus - 1)]),
        Role::Other => None,
    }
}

/// Applies the real-time settings. Returns one human-readable warning per setting the OS
/// refused; the run goes on without it (a HIL run on a laptop is still useful).
pub fn apply_rt(config: &RtConfig, role: Role) -> Vec<String> {
    let mut warnings = Vec::new();
    // SAFETY: prctl with PR_SET_TIMERSLACK takes an integer argument and touches no memory.
    if unsafe { libc::prctl(libc::PR_SET_TIMERSLACK, 1 as libc::c_ulong, 0, 0, 0) } != 0 {
        warnings.push(format!(
            "cannot set timer slack to 1 ns: {}",
            std::io::Error::last_os_error()
        ));
    }
    if let Some(cpu) = role_cpu(config, role) {
        if let Err(e) = pin_to_cpu(cpu) {
            warnings.push(format!("cannot pin to CPU {cpu}: {e}"));
        }
    }
    if let Some(priority) = config.fifo_priority {
        let param = libc::sched_param {
            sched_priority: priority,
        };
        // SAFETY: `param` is a valid sched_param for the calling process (pid 0).
        if unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) } != 0 {
            warnings.push(format!(
                "cannot switch to SCHED_FIFO priority {priority}: {} (needs root or CAP_SYS_NICE; running with the normal scheduler)",
                std::io::Error::last_os_error()
            ));
        }
    }
    if config.mlockall {
        // SAFETY: mlockall takes flags only.
        if unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) } != 0 {
            warnings.push(format!(
                "cannot lock memory (mlockall): {} (raise RLIMIT_MEMLOCK or run as root)",
                std::io::Error::last_os_error()
            ));
        }
    }
    warnings
}

/// A CPU list in the kernel's format could not be read.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum CpuListError {
    /// A part of the list is not a CPU number, a range `a-b` or a strided range `a-b:used/group`.
    Invalid {
        /// The part that was not understood.
        part: String,
    },
    /// A range ends before it starts (`5-2`) or a stride group is empty.
    BadRange {
        /// The part that was not understood.
        part: String,
    },
}

impl std::fmt::Display for CpuListError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Invalid { part } => write!(f, "`{part}` is not a CPU number or range"),
            Self::BadRange { part } => write!(f, "`{part}` is an empty or reversed CPU range"),
        }
    }
}

impl std::error::Error for CpuListError {}

/// Parses a CPU list in the kernel's format (`/sys/devices/system/cpu/isolated`, `isolcpus=`,
/// `nohz_full=`; Documentation/admin-guide/kernel-parameters.rst): `2-3,5`, an empty line for
/// none, and strided ranges `0-7:2/4` (2 CPUs of every group of 4: 0, 1, 4, 5). Sorted, no
/// duplicates.
pub fn parse_cpu_list(text: &str) -> Result<Vec<usize>, CpuListError> {
    let mut cpus = Vec::new();
    for part in text
        .trim()
        .split(',')
        .map(str::trim)
        .filter(|p| !p.is_empty())
    {
        let invalid = || CpuListError::Invalid {
            part: part.to_string(),
        };
        let bad_range = || CpuListError::BadRange {
            part: part.to_string(),
        };
        let number = |t: &str| t.trim().parse::<usize>().map_err(|_| invalid());
        let (range, stride) = match part.split_once(':') {
            Some((range, stride)) => {
                let (used, group) = stride.split_once('/').ok_or_else(invalid)?;
                (range, Some((number(used)?, number(group)?)))
            }
            None => (part, None),
        };
        let (first, last) = match range.split_once('-') {
            Some((a, b)) => (number(a)?, number(b)?),
            None if stride.is_none() => (number(range)?, number(range)?),
            None => return Err(invalid()),
        };
        if last < first {
            return Err(bad_range());
        }
        match stride {
            Some((used, group)) => {
                if used == 0 || group == 0 || used > group {
                    return Err(bad_range());
                }
                cpus.extend((first..=last).filter(|c| (c - first) % group < used));
            }
            None => cpus.extend(first..=last),
        }
    }
    cpus.sort_unstable();
    cpus.dedup();
    Ok(cpus)
}

/// What the kernel command line asks for CPU isolation.
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Serialize)]
pub struct CmdlineIsolation {
    /// CPUs of `isolcpus=` (its flags such as `nohz,domain,managed_irq` left out).
    pub isolcpus: Vec<usize>,
    /// CPUs of `nohz_full=` (no scheduler tick while one task runs).
    pub nohz_full: Vec<usize>,
}

/// Reads `isolcpus=` and `nohz_full=` from a kernel command line (`/proc/cmdline`). Words
/// after a lone `--` go to init, not the kernel, and are ignored.
pub fn parse_cmdline_isolation(cmdline: &str) -> Result<CmdlineIsolation, String> {
    let mut isolation = CmdlineIsolation::default();
    for word in cmdline.split_whitespace().take_while(|w| *w != "--") {
        if let Some(value) = word.strip_prefix("isolcpus=") {
            // isolcpus=[flag,...,]<cpu-list>: flags are words, the list starts at a digit.
            let list_start = value
                .split(',')
                .position(|p| p.starts_with(|c: char| c.is_ascii_digit()))
                .unwrap_or(usize::MAX);
            let list: Vec<&str> = value.split(',').skip(list_start).collect();
            isolation.isolcpus = parse_cpu_list(&list.join(","))
                .map_err(|e| format!("/proc/cmdline: isolcpus={value}: {e}"))?;
        } else if let Some(value) = word.strip_prefix("nohz_full=") {
            isolation.nohz_full = parse_cpu_list(value)
                .map_err(|e| format!("/proc/cmdline: nohz_full={value}: {e}"))?;
        }
    }
    Ok(isolation)
}

const ISOLATED_CPUS_PATH: &str = "/sys/devices/system/cpu/isolated";

/// CPUs the kernel keeps free of other tasks: `/sys/devices/system/cpu/isolated` and the
/// `isolcpus=` of `/proc/cmdline` (an unreadable or malformed file counts as none; the
/// [`check_rt`] report says why).
pub fn isolated_cpus() -> Vec<usize> {
    let mut cpus = std::fs::read_to_string(ISOLATED_CPUS_PATH)
        .ok()
        .and_then(|t| parse_cpu_list(&t).ok())
        .unwrap_or_default();
    if let Some(isolation) = std::fs::read_to_string("/proc/cmdline")
        .ok()
        .and_then(|t| parse_cmdline_isolation(&t).ok())
    {
        cpus.extend(isolation.isolcpus);
    }
    cpus.sort_unstable();
    cpus.dedup();
    cpus
}

/// What this machine offers a real-time run, found by trying each setting ([`check_rt`]).
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct RtAvailability {
    /// A thread could switch to SCHED_FIFO.
    pub sched_fifo: bool,
    /// A thread could pin itself to one CPU.
    pub affinity: bool,
    /// The process could lock its memory (mlockall).
    pub mlockall: bool,
    /// CPUs kept free of other tasks (see [`isolated_cpus`]).
    pub isolated_cpus: Vec<usize>,
    /// CPUs of `nohz_full=`.
    pub nohz_full_cpus: Vec<usize>,
    /// The kernel's real-time throttling: the share of each second SCHED_FIFO tasks may run
    /// ([`rt_throttle`]); `None` when it is off (`kernel.sched_rt_runtime_us = -1`) or unknown.
    pub rt_throttle: Option<f64>,
    /// DAMON's kernel threads (`kdamond.N`) that may run on CPUs the loop uses
    /// ([`loop_cpu_kdamonds`]), e.g. `kdamond.0 (pid 344, CPUs 0-1)`.
    pub kdamonds: Vec<String>,
    /// One phrase per missing piece, saying why (empty when everything is there).
    pub missing: Vec<String>,
}

impl RtAvailability {
    /// One line of what is available, e.g.
    /// `SCHED_FIFO yes, CPU affinity yes, mlockall no, isolated CPUs none, nohz_full none`.
    pub fn summary_line(&self) -> String {
        let yes_no = |b: bool| if b { "yes" } else { "no" };
        let list = |cpus: &[usize]| {
            if cpus.is_empty() {
                "none".to_string()
            } else {
                cpus.iter()
                    .map(usize::to_string)
                    .collect::<Vec<_>>()
                    .join(",")
            }
        };
        format!(
            "SCHED_FIFO {}, CPU affinity {}, mlockall {}, isolated CPUs {}, nohz_full {}, RT throttling {}, kdamond on loop CPUs {}",
            yes_no(self.sched_fifo),
            yes_no(self.affinity),
            yes_no(self.mlockall),
            list(&self.isolated_cpus),
            list(&self.nohz_full_cpus),
            self.rt_throttle
                .map_or("off".to_string(), |share| format!("{:.0} %", share * 100.0)),
            if self.kdamonds.is_empty() {
                "none".to_string()
            } else {
                self.kdamonds.join(", ")
            }
        )
    }

    /// The one warning line to print when something is missing, naming what.
    pub fn warning(&self) -> Option<String> {
        if self.missing.is_empty() {
            return None;
        }
        Some(format!(
            "real-time setup incomplete, missing: {}; deadlines measured here include what the \
             missing pieces let the kernel do to the loop",
            self.missing.join("; ")
        ))
    }
}

/// Tries each real-time setting without keeping it: SCHED_FIFO and CPU pinning on a
/// short-lived thread (both are per thread on Linux), `mlockall(MCL_CURRENT | MCL_ONFAULT)`
/// undone at once, and reads the isolated CPUs from `/sys` and `/proc/cmdline`. Call it at
/// start, not in the cycle (it spawns a thread).
pub fn check_rt() -> RtAvailability {
    let mut missing = Vec::new();
    let probe = std::thread::spawn(|| {
        let param = libc::sched_param { sched_priority: 1 };
        // SAFETY: `param` is a valid sched_param for the calling thread (pid 0); the thread
        // ends right after, so the policy dies with it.
        let fifo = if unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) } == 0 {
            Ok(())
        } else {
            Err(std::io::Error::last_os_error().to_string())
        };
        let affinity = pin_to_cpu(current_cpu()).map_err(|e| e.to_string());
        (fifo, affinity)
    })
    .join();
    let (fifo, affinity) = probe.unwrap_or_else(|_| {
        let panicked = Err("the probe thread panicked".to_string());
        (panicked.clone(), panicked)
    });
    if let Err(e) = &fifo {
        missing.push(format!(
            "SCHED_FIFO ({e}; RLIMIT_RTPRIO {}, needs root or CAP_SYS_NICE)",
            rlimit_text(libc::RLIMIT_RTPRIO)
        ));
    }
    if let Err(e) = &affinity {
        missing.push(format!("CPU affinity ({e})"));
    }
    // SAFETY: mlockall/munlockall take flags only; MCL_ONFAULT locks pages as they fault in,
    // so the probe does not touch the whole address space.
    let mlockall = if unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_ONFAULT) } == 0 {
        // SAFETY: as above.
        unsafe { libc::munlockall() };
        true
    } else {
        missing.push(format!(
            "mlockall ({}; RLIMIT_MEMLOCK {})",
            std::io::Error::last_os_error(),
            rlimit_text(libc::RLIMIT_MEMLOCK)
        ));
        false
    };
    let (sys_isolated, sys_error) = match std::fs::read_to_string(ISOLATED_CPUS_PATH) {
        Ok(text) => match parse_cpu_list(&text) {
            Ok(cpus) => (cpus, None),
            Err(e) => (Vec::new(), Some(format!("{ISOLATED_CPUS_PATH}: {e}"))),
        },
        Err(e) => (Vec::new(), Some(format!("{ISOLATED_CPUS_PATH}: {e}"))),
    };
    let (cmdline, cmdline_error) = match std::fs::read_to_string("/proc/cmdline") {
        Ok(text) => match parse_cmdline_isolation(&text) {
            Ok(isolation) => (isolation, None),
            Err(e) => (CmdlineIsolation::default(), Some(e)),
        },
        Err(e) => (
            CmdlineIsolation::default(),
            Some(format!("/proc/cmdline: {e}")),
        ),
    };
    let mut isolated = sys_isolated;
    isolated.extend(cmdline.isolcpus.iter().copied());
    isolated.sort_unstable();
    isolated.dedup();
    if isolated.is_empty() {
        let why = [sys_error, cmdline_error]
            .into_iter()
            .flatten()
            .collect::<Vec<_>>();
        missing.push(if why.is_empty() {
            "isolated CPUs (no isolcpus= or nohz_full= on the kernel command line, \
             /sys/devices/system/cpu/isolated empty)"
                .to_string()
        } else {
            format!("isolated CPUs ({})", why.join("; "))
        });
    }
    let throttle = rt_throttle();
    if let Some(share) = throttle {
        missing.push(format!(
            "RT throttling off (kernel.sched_rt_runtime_us: SCHED_FIFO tasks may run {:.0} % of \
             each second, so a loop that spins at high rates is stopped for the rest; \
             `sysctl kernel.sched_rt_runtime_us=-1` on a machine whose loop CPUs are isolated)",
            share * 100.0
        ));
    }
    let kdamonds = loop_cpu_kdamonds(&isolated);
    if !kdamonds.is_empty() {
        missing.push(format!(
            "no DAMON monitor on the loop's CPUs ({} running: DAMON's memory-access monitor, \
             on cloud VMs often there for proactive reclaim; measured on the development VM it \
             takes a CPU for 1-4 ms every 0.5 s, and every such time is a run of deadline \
             misses at 5-20 kHz; isolated CPUs keep it off the loop, or stop it: \
             `echo off > /sys/kernel/mm/damon/admin/kdamonds/N/state`)",
            kdamonds.join(", ")
        ));
    }
    RtAvailability {
        sched_fifo: fifo.is_ok(),
        affinity: affinity.is_ok(),
        mlockall,
        isolated_cpus: isolated,
        nohz_full_cpus: cmdline.nohz_full,
        rt_throttle: throttle,
        kdamonds,
        missing,
    }
}

/// DAMON's monitoring threads (`kdamond.N`, found by name in `/proc`) allowed on a CPU the
/// loop may use: any CPU when none is isolated, else an isolated one. Each as
/// `kdamond.0 (pid 344, CPUs 0-1)`.
pub fn loop_cpu_kdamonds(isolated: &[usize]) -> Vec<String> {
    let Ok(dir) = std::fs::read_dir("/proc") else {
        return Vec::new();
    };
    let mut found: Vec<(u32, String)> = dir
        .flatten()
        .filter_map(|entry| {
            let pid: u32 = entry.file_name().to_str()?.parse().ok()?;
            let comm = std::fs::read_to_string(entry.path().join("comm")).ok()?;
            let comm = comm.trim();
            if !comm.starts_with("kdamond") {
                return None;
            }
            let status = std::fs::read_to_string(entry.path().join("status")).ok()?;
            let allowed = status
                .lines()
                .find_map(|l| l.strip_prefix("Cpus_allowed_list:"))?
                .trim()
                .to_string();
            let cpus = parse_cpu_list(&allowed).ok()?;
            may_run_on_loop_cpus(&cpus, isolated)
                .then(|| (pid, format!("{comm} (pid {pid}, CPUs {allowed})")))
        })
        .collect();
    found.sort();
    found.into_iter().map(|(_, text)| text).collect()
}

/// Whether a thread allowed on `allowed` may run where the loop runs: on an isolated CPU,
/// or anywhere when none is isolated (then the loop shares every CPU).
fn may_run_on_loop_cpus(allowed: &[usize], isolated: &[usize]) -> bool {
    isolated.is_empty() || allowed.iter().any(|c| isolated.contains(c))
}

/// The share of each `kernel.sched_rt_period_us` that SCHED_FIFO tasks may run
/// (`kernel.sched_rt_runtime_us`, 95 % by default); `None` when throttling is off (-1) or
/// the files cannot be read.
pub fn rt_throttle() -> Option<f64> {
    let read = |name: &str| -> Option<i64> {
        std::fs::read_to_string(format!("/proc/sys/kernel/{name}"))
            .ok()?
            .trim()
            .parse()
            .ok()
    };
    throttle_share(read("sched_rt_runtime_us")?, read("sched_rt_period_us")?)
}

fn throttle_share(runtime_us: i64, period_us: i64) -> Option<f64> {
    (runtime_us >= 0 && period_us > 0).then(|| runtime_us as f64 / period_us as f64)
}

/// The CPU the calling thread runs on (0 if the kernel does not say).
fn current_cpu() -> usize {
    // SAFETY: sched_getcpu takes no arguments.
    usize::try_from(unsafe { libc::sched_getcpu() }).unwrap_or(0)
}

/// A resource limit as `soft/hard` (`unlimited` for RLIM_INFINITY).
fn rlimit_text(resource: libc::__rlimit_resource_t) -> String {
    let mut limit = libc::rlimit {
        rlim_cur: 0,
        rlim_max: 0,
    };
    // SAFETY: `limit` is a valid, writable rlimit.
    if unsafe { libc::getrlimit(resource, &mut limit) } != 0 {
        return "unknown".to_string();
    }
    let text = |v: libc::rlim_t| {
        if v == libc::RLIM_INFINITY {
            "unlimited".to_string()
        } else {
            v.to_string()
        }
    };
    format!("{}/{}", text(limit.rlim_cur), text(limit.rlim_max))
}

/// Converts a rate in Hz to a period in ns.
pub fn period_ns(rate_hz: f64) -> u64 {
    (1e9 / rate_hz).round() as u64
}

/// `Duration` from ns.
pub fn ns(value: u64) -> Duration {
    Duration::from_nanos(value)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_miss_is_the_timers_only_when_the_tick_woke_after_the_command_deadline() {
        // 10 kHz, deadline_fraction 0.8: the command is wanted 80 us after the tick.
        let deadline = 80_000;
        assert!(!woke_past_deadline(0, deadline));
        assert!(!woke_past_deadline(-5, deadline), "early wake-up");
        assert!(
            !woke_past_deadline(80_000, deadline),
            "woke at the deadline"
        );
        assert!(woke_past_deadline(80_001, deadline));
        assert!(woke_past_deadline(5_000_000, deadline));
    }

    #[test]
    fn pacer_deadlines_are_absolute_and_never_early() {
        let start = monotonic_ns() + 1_000_000;
        let mut pacer = Pacer::new(start, 500_000, 100_000);
        for expected_tick in 0..4 {
            let (tick, lateness) = pacer.wait_next();
            assert_eq!(tick, expected_tick);
            assert!(lateness >= 0, "woke {lateness} ns early");
        }
        assert_eq!(pacer.due_ns(3), start + 1_500_000);
    }

    #[test]
    fn roles_are_pinned_to_separate_cpus_unless_overridden() {
        let config = RtConfig::default();
        assert!(config.pin);
        assert_eq!(role_cpu_among(&config, Role::Plant, 2, &[]), Some(0));
        assert_eq!(
            role_cpu_among(&config, Role::Controller(0), 2, &[]),
            Some(1)
        );
        assert_eq!(
            role_cpu_among(&config, Role::Controller(5), 4, &[]),
            Some(3)
        );
        assert_ne!(
            role_cpu_among(&config, Role::Controller(5), 2, &[]),
            Some(0)
        );
        assert_eq!(role_cpu_among(&config, Role::Other, 2, &[]), None);
        assert_eq!(role_cpu_among(&config, Role::Plant, 1, &[]), None);
        let fixed = RtConfig {
            cpu: Some(1),
            ..RtConfig::default()
        };
        assert_eq!(role_cpu_among(&fixed, Role::Plant, 4, &[2, 3]), Some(1));
        let off = RtConfig {
            pin: false,
            ..RtConfig::default()
        };
        assert_eq!(role_cpu_among(&off, Role::Controller(0), 4, &[]), None);
    }

    #[test]
    fn plant_and_controllers_take_the_isolated_cpus_first() {
        let config = RtConfig::default();
        // isolcpus=2-3 on 4 CPUs: plant on 2, controller 0 on 3, the next ones on 0 and 1.
        let isolated = parse_cpu_list("2-3\n").unwrap();
        let cpu = |role| role_cpu_among(&config, role, 4, &isolated);
        assert_eq!(cpu(Role::Plant), Some(2));
        assert_eq!(cpu(Role::Controller(0)), Some(3));
        assert_eq!(cpu(Role::Controller(1)), Some(0));
        assert_eq!(cpu(Role::Controller(2)), Some(1));
        assert_eq!(cpu(Role::Controller(3)), Some(3));
        // An isolated CPU that is not online is not used.
        assert_eq!(role_cpu_among(&config, Role::Plant, 2, &[7]), Some(0));
    }

    #[test]
    fn cpu_lists_in_the_kernel_format_parse() {
        // /sys/devices/system/cpu/isolated on a machine without isolation: one empty line.
        assert_eq!(parse_cpu_list("\n"), Ok(vec![]));
        assert_eq!(parse_cpu_list("2-3,5\n"), Ok(vec![2, 3, 5]));
        assert_eq!(parse_cpu_list("5,1-2,2"), Ok(vec![1, 2, 5]));
        assert_eq!(parse_cpu_list("7"), Ok(vec![7]));
        // Strided range from kernel-parameters.rst: 2 of every 4 CPUs of 0-7... here 0-9:2/5.
        assert_eq!(parse_cpu_list("0-9:2/5"), Ok(vec![0, 1, 5, 6]));
        assert_eq!(
            parse_cpu_list("2-x"),
            Err(CpuListError::Invalid {
                part: "2-x".to_string()
            })
        );
        assert_eq!(
            parse_cpu_list("5-2"),
            Err(CpuListError::BadRange {
                part: "5-2".to_string()
            })
        );
        assert!(parse_cpu_list("0-7:0/4").is_err());
        assert!(parse_cpu_list("domain").is_err());
    }

    #[test]
    fn kernel_command_line_isolation_is_read_with_flags_and_without_init_arguments() {
        let tuned = "BOOT_IMAGE=/vmlinuz-6.8.0-rt root=UUID=3f1c ro quiet \
                     isolcpus=nohz,domain,managed_irq,2-3,6 nohz_full=2-3 rcu_nocbs=2-3 \
                     irqaffinity=0-1";
        assert_eq!(
            parse_cmdline_isolation(tuned),
            Ok(CmdlineIsolation {
                isolcpus: vec![2, 3, 6],
                nohz_full: vec![2, 3],
            })
        );
        assert_eq!(
            parse_cmdline_isolation("root=/dev/sda1 isolcpus=1").map(|i| i.isolcpus),
            Ok(vec![1])
        );
        // This VM's command line: nothing isolated; `isolcpus=` after `--` belongs to init.
        let vm = "mitigations=auto console=ttyS0 quiet reboot=k panic=1 sched_vcpu_pack=15 \
                  rdinit=/process_api -- --firecracker-init isolcpus=1";
        assert_eq!(parse_cmdline_isolation(vm), Ok(CmdlineIsolation::default()));
        let bad = parse_cmdline_isolation("ro nohz_full=3-1").unwrap_err();
        assert!(bad.contains("nohz_full=3-1"), "{bad}");
    }

    #[test]
    fn rt_warning_names_every_missing_piece_and_is_silent_when_nothing_is() {
        let complete = RtAvailability {
            sched_fifo: true,
            affinity: true,
            mlockall: true,
            isolated_cpus: vec![1],
            nohz_full_cpus: vec![1],
            rt_throttle: None,
            kdamonds: Vec::new(),
            missing: Vec::new(),
        };
        assert_eq!(complete.warning(), None);
        assert_eq!(
            complete.summary_line(),
            "SCHED_FIFO yes, CPU affinity yes, mlockall yes, isolated CPUs 1, nohz_full 1, RT throttling off, kdamond on loop CPUs none"
        );
        assert_eq!(throttle_share(950_000, 1_000_000), Some(0.95));
        assert_eq!(throttle_share(-1, 1_000_000), None);
        let bare = RtAvailability {
            missing: vec!["SCHED_FIFO (EPERM)".into(), "isolated CPUs (none)".into()],
            ..RtAvailability::default()
        };
        let warning = bare.warning().unwrap();
        assert!(warning.contains("SCHED_FIFO (EPERM)") && warning.contains("isolated CPUs"));
        // What check_rt finds must agree with its own list of missing pieces.
        let found = check_rt();
        assert_eq!(
            found.sched_fifo,
            !found.missing.iter().any(|m| m.starts_with("SCHED_FIFO"))
        );
        assert_eq!(
            found.mlockall,
            !found.missing.iter().any(|m| m.starts_with("mlockall"))
        );
        assert_eq!(
            found.isolated_cpus.is_empty(),
            found.missing.iter().any(|m| m.starts_with("isolated CPUs"))
        );
        assert_eq!(
            found.rt_throttle.is_some(),
            found.missing.iter().any(|m| m.starts_with("RT throttling"))
        );
        assert_eq!(
            found.kdamonds.is_empty(),
            !found.missing.iter().any(|m| m.starts_with("no DAMON"))
        );
    }

    #[test]
    fn a_kdamond_counts_where_the_loop_runs_and_not_on_housekeeping_cpus() {
        // Nothing isolated: the loop shares every CPU, so any kdamond may hit it.
        assert!(may_run_on_loop_cpus(&[0, 1], &[]));
        assert!(may_run_on_loop_cpus(&[0], &[]));
        // CPUs 2-3 isolated for the loop: a kdamond kept on 0-1 does not count.
        assert!(!may_run_on_loop_cpus(&[0, 1], &[2, 3]));
        assert!(may_run_on_loop_cpus(&[0, 1, 2, 3], &[2, 3]));
        // Whatever /proc holds, each one found is named with its pid and CPUs.
        for found in loop_cpu_kdamonds(&[]) {
            assert!(
                found.starts_with("kdamond") && found.contains("(pid ") && found.contains("CPUs"),
                "{found}"
            );
        }
    }

    #[test]
    fn period_of_20_khz_is_50_us() {
        assert_eq!(period_ns(20_000.0), 50_000);
    }
}
