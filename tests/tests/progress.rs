//! The progress display of `hil run`: silent when stderr is not a terminal, a bar with live
//! cyclictest-style figures when it is (a pseudo-terminal here), and never a cause of
//! undelivered messages.

use std::fs::File;
use std::io::Read;
use std::os::fd::{FromRawFd, OwnedFd};
use std::process::{Command, Stdio};

use tests::{hil_bin, instance, leftover_files};

const RUN_ARGS: [&str; 6] = [
    "--mode",
    "realtime",
    "--rate-hz",
    "1000",
    "--duration-s",
    "0.6",
];

fn assert_report_is_complete(stdout: &str) {
    assert!(stdout.contains("samples "), "no report on stdout: {stdout}");
    assert!(
        stdout.contains("undelivered messages 0"),
        "the display must not cost deliveries: {stdout}"
    );
}

#[test]
fn run_without_a_terminal_prints_the_report_and_no_progress_output() {
    let inst = instance("no-tty");
    let out = Command::new(hil_bin())
        .args(["run", "--instance", &inst])
        .args(RUN_ARGS)
        .stdin(Stdio::null())
        .output()
        .expect("start hil");
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "hil run failed: {stderr}");
    assert_report_is_complete(&stdout);
    for text in [&stdout, &stderr] {
        for bar_output in ["C: ", "/600 cycles", "eta ", "\r", "\x1b["] {
            assert!(
                !text.contains(bar_output),
                "progress output {bar_output:?} without a terminal:\n{text}"
            );
        }
    }
    assert!(leftover_files(&inst).is_empty());
}

/// A pseudo-terminal of 80 x 24: (master, slave).
fn open_pty() -> (File, OwnedFd) {
    // SAFETY: plain libc calls on descriptors this function owns; ptsname's buffer is read
    // before any other pty call.
    unsafe {
        let master = libc::posix_openpt(libc::O_RDWR | libc::O_NOCTTY);
        assert!(
            master >= 0,
            "posix_openpt: {}",
            std::io::Error::last_os_error()
        );
        assert_eq!(libc::grantpt(master), 0);
        assert_eq!(libc::unlockpt(master), 0);
        let size = libc::winsize {
            ws_row: 24,
            ws_col: 80,
            ws_xpixel: 0,
            ws_ypixel: 0,
        };
        assert_eq!(libc::ioctl(master, libc::TIOCSWINSZ, &size), 0);
        let name = libc::ptsname(master);
        assert!(!name.is_null());
        let slave = libc::open(name, libc::O_RDWR | libc::O_NOCTTY);
        assert!(
            slave >= 0,
            "open pty slave: {}",
            std::io::Error::last_os_error()
        );
        (File::from_raw_fd(master), OwnedFd::from_raw_fd(slave))
    }
}

/// The largest count shown after `label` (`label C: N ...`) in the terminal output.
fn largest_count(screen: &str, label: &str) -> Option<u64> {
    screen
        .match_indices(label)
        .filter_map(|(at, _)| {
            let rest = screen[at + label.len()..].trim_start().strip_prefix("C:")?;
            rest.split_whitespace().next()?.parse::<u64>().ok()
        })
        .max()
}

#[test]
fn run_on_a_terminal_shows_cycles_and_live_round_trip_and_lateness() {
    let inst = instance("tty");
    let (mut master, slave) = open_pty();
    let child = Command::new(hil_bin())
        .args(["run", "--instance", &inst])
        .args(RUN_ARGS)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::from(slave))
        .spawn()
        .expect("start hil");
    // The slave is now only held by hil and its children; reading the master ends (EIO)
    // when the last of them exits.
    let reader = std::thread::spawn(move || {
        let mut screen = Vec::new();
        let mut buf = [0u8; 4096];
        while let Ok(n) = master.read(&mut buf) {
            if n == 0 {
                break;
            }
            screen.extend_from_slice(&buf[..n]);
        }
        String::from_utf8_lossy(&screen).into_owned()
    });
    let out = child.wait_with_output().expect("wait for hil");
    let screen = reader.join().expect("pty reader");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "hil run failed: {screen}");
    assert_report_is_complete(&stdout);
    assert!(screen.contains("/600 cycles"), "no bar: {screen:?}");
    let round_trips = largest_count(&screen, "round trip").unwrap_or(0);
    let ticks = largest_count(&screen, "tick lateness").unwrap_or(0);
    assert!(
        round_trips > 0 && ticks > 0,
        "no live figures (round trip C: {round_trips}, tick lateness C: {ticks}): {screen:?}"
    );
    assert!(ticks <= 600, "more ticks than cycles: {screen:?}");
    assert!(leftover_files(&inst).is_empty());
}
