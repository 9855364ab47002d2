//! The private working directory and its files get their modes whatever the process's
//! umask is at that moment: iceoryx2 narrows it (`umask(!permission)`) while it binds an
//! event's socket, in any thread, and a work directory made then came out 0o600 (no x bit:
//! unusable). Its own test binary: the umask is the process's, and other tests run in
//! parallel threads.

use std::os::unix::fs::PermissionsExt;

use runtime::private::{InstanceLock, WorkDir};

fn mode(path: &std::path::Path) -> u32 {
    std::fs::metadata(path).unwrap().permissions().mode() & 0o777
}

#[test]
fn work_dirs_and_their_files_have_their_modes_under_iceoryx2s_umask() {
    // SAFETY: umask has no preconditions; this binary has this one test.
    let before = unsafe { libc::umask(0o177) };
    let dir = WorkDir::create("umask-test");
    let lock = InstanceLock::acquire(&runtime::names::unique_instance("umask"), "test");
    // SAFETY: as above.
    unsafe { libc::umask(before) };
    let dir = dir.unwrap();
    let lock = lock.unwrap();
    assert_eq!(mode(dir.path()), 0o700, "the working directory");
    // SAFETY: as above.
    let before = unsafe { libc::umask(0o777) };
    let file = dir.write_new("report.json", b"{}");
    // SAFETY: as above.
    unsafe { libc::umask(before) };
    assert_eq!(mode(&file.unwrap()), 0o600, "a file in it");
    assert_eq!(mode(lock.path()), 0o600, "the instance lock");
    let _ = std::fs::remove_file(lock.path());
}
