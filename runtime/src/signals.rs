//! Stop requests: SIGINT and SIGTERM set a flag that the cycle loops poll, so every process
//! leaves through its normal path (reports written, shared memory released). A process that
//! sleeps instead of polling (the launcher supervising its children) waits on
//! [`stop_fd`] as well, which the same handler makes readable.

use std::os::fd::BorrowedFd;
use std::sync::atomic::{AtomicBool, AtomicI32, Ordering};

static STOP: AtomicBool = AtomicBool::new(false);
/// An eventfd the handler writes to; -1 until `install_stop_flag` made it.
static STOP_FD: AtomicI32 = AtomicI32::new(-1);

extern "C" fn on_signal(_signal: libc::c_int) {
    STOP.store(true, Ordering::SeqCst);
    let fd = STOP_FD.load(Ordering::SeqCst);
    if fd >= 0 {
        // SAFETY: write(2) on an eventfd is async-signal-safe; errno is restored so that
        // the interrupted code sees its own.
        unsafe {
            let errno = *libc::__errno_location();
            let one: u64 = 1;
            libc::write(fd, (&one as *const u64).cast(), std::mem::size_of::<u64>());
            *libc::__errno_location() = errno;
        }
    }
}

/// Installs the SIGINT/SIGTERM handler and returns the flag it sets.
pub fn install_stop_flag() -> &'static AtomicBool {
    if STOP_FD.load(Ordering::SeqCst) < 0 {
        // SAFETY: eventfd with flags only; the descriptor is kept for the process's life.
        let fd = unsafe { libc::eventfd(0, libc::EFD_CLOEXEC | libc::EFD_NONBLOCK) };
        if fd >= 0
            && STOP_FD
                .compare_exchange(-1, fd, Ordering::SeqCst, Ordering::SeqCst)
                .is_err()
        {
            // SAFETY: our own descriptor, not published.
            unsafe { libc::close(fd) };
        }
    }
    for signal in [libc::SIGINT, libc::SIGTERM] {
        // SAFETY: the handler only stores to atomics and writes to an eventfd, which is
        // async-signal-safe.
        unsafe {
            let mut action: libc::sigaction = std::mem::zeroed();
            action.sa_sigaction = on_signal as *const () as usize;
            libc::sigemptyset(&mut action.sa_mask);
            action.sa_flags = 0;
            libc::sigaction(signal, &action, std::ptr::null_mut());
        }
    }
    &STOP
}

/// The flag, whether or not the handler is installed.
pub fn stop_flag() -> &'static AtomicBool {
    &STOP
}

/// A descriptor that becomes readable (and stays so) once a stop is requested, for a
/// process that blocks in `poll` rather than polling the flag; `None` before
/// [`install_stop_flag`] or if the kernel refused the eventfd (then poll the flag).
pub fn stop_fd() -> Option<BorrowedFd<'static>> {
    let fd = STOP_FD.load(Ordering::SeqCst);
    // SAFETY: the eventfd is never closed once published.
    (fd >= 0).then(|| unsafe { BorrowedFd::borrow_raw(fd) })
}
