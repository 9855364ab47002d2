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

/// Reads one of the clocks Linux always has (the two above) in nanoseconds: the one
/// `clock_gettime` call of the workspace.
fn clock_ns(clock: libc::clockid_t) -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec; the callers pass CLOCK_MONOTONIC or
    // CLOCK_PROCESS_CPUTIME_ID, which always exist on Linux, so the call cannot fail.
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

/// The CPU a role is pinned to, if any.
pub fn role_cpu(config: &RtConfig, role: Role) -> Option<usize> {
    if config.cpu.is_some() {
        return config.cpu;
    }
    let n_cpus = online_cpus();
    if !config.pin || n_cpus < 2 {
        return None;
    }
    match role {
        Role::Plant => Some(0),
        Role::Controller(i) => Some(1 + i % (n_cpus - 1)),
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
        if online_cpus() >= 2 {
            assert_eq!(role_cpu(&config, Role::Plant), Some(0));
            assert_eq!(role_cpu(&config, Role::Controller(0)), Some(1));
            assert_ne!(role_cpu(&config, Role::Controller(5)), Some(0));
        }
        assert_eq!(role_cpu(&config, Role::Other), None);
        let fixed = RtConfig {
            cpu: Some(1),
            ..RtConfig::default()
        };
        assert_eq!(role_cpu(&fixed, Role::Plant), Some(1));
        let off = RtConfig {
            pin: false,
            ..RtConfig::default()
        };
        assert_eq!(role_cpu(&off, Role::Controller(0)), None);
    }

    #[test]
    fn period_of_20_khz_is_50_us() {
        assert_eq!(period_ns(20_000.0), 50_000);
    }
}
