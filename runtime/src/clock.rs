//! Clock, pacing and real-time process setup.
//!
//! The pacer sleeps to an absolute CLOCK_MONOTONIC deadline minus a spin tail, then spins the
//! rest: a plain sleep cannot hold a 20 kHz period on a shared 2-core machine (wake-up jitter
//! of tens of microseconds), a plain spin burns a whole core. Timer slack is set to the
//! minimum so the kernel does not round the sleep up by its default 50 us.

use std::time::Duration;

/// CLOCK_MONOTONIC in nanoseconds.
pub fn monotonic_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec; CLOCK_MONOTONIC is always available on Linux.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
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
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RtConfig {
    /// SCHED_FIFO priority (1..=99); `None` keeps the normal scheduler.
    pub fifo_priority: Option<i32>,
    /// CPU to pin the process to.
    pub cpu: Option<usize>,
    /// Lock all current and future memory (no page faults in the cycle).
    #[serde(default)]
    pub mlockall: bool,
}

/// Applies the real-time settings. Returns one human-readable warning per setting the OS
/// refused; the run goes on without it (a HIL run on a laptop is still useful).
pub fn apply_rt(config: &RtConfig) -> Vec<String> {
    let mut warnings = Vec::new();
    // SAFETY: prctl with PR_SET_TIMERSLACK takes an integer argument and touches no memory.
    if unsafe { libc::prctl(libc::PR_SET_TIMERSLACK, 1 as libc::c_ulong, 0, 0, 0) } != 0 {
        warnings.push(format!(
            "cannot set timer slack to 1 ns: {}",
            std::io::Error::last_os_error()
        ));
    }
    if let Some(cpu) = config.cpu {
        // SAFETY: cpu_set_t is plain data; CPU_SET writes inside it; sched_setaffinity reads it.
        let rc = unsafe {
            let mut set: libc::cpu_set_t = std::mem::zeroed();
            libc::CPU_SET(cpu, &mut set);
            libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set)
        };
        if rc != 0 {
            warnings.push(format!(
                "cannot pin to CPU {cpu}: {}",
                std::io::Error::last_os_error()
            ));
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
    fn period_of_20_khz_is_50_us() {
        assert_eq!(period_ns(20_000.0), 50_000);
    }
}
