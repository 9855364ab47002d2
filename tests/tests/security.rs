//! Private files: what a run creates is readable by this user only, and the launcher never
//! works in a directory another user could have prepared.

use std::os::unix::fs::PermissionsExt;
use std::path::Path;
use std::process::Command;
use std::time::Duration;

use tests::{hil_bin, instance};

fn files_with(dir: &Path, prefix: &str, found: &mut Vec<std::path::PathBuf>) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for entry in entries.flatten() {
        let path = entry.path();
        if entry.file_name().to_string_lossy().contains(prefix) {
            found.push(path.clone());
        }
        if path.is_dir() && !path.is_symlink() {
            files_with(&path, prefix, found);
        }
    }
}

#[test]
fn shared_memory_and_iceoryx2_files_of_a_run_are_closed_to_other_users() {
    let inst = instance("modes");
    let mut run = Command::new(hil_bin())
        .args([
            "run",
            "--mode",
            "realtime",
            "--rate-hz",
            "1000",
            "--duration-s",
            "3",
            "--instance",
            &inst,
        ])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    std::thread::sleep(Duration::from_millis(1500));
    let prefix = format!("iox2_hil_{inst}_");
    let mut files = Vec::new();
    files_with(Path::new("/dev/shm"), &prefix, &mut files);
    files_with(Path::new("/tmp/iceoryx2"), &prefix, &mut files);
    assert!(run.wait().unwrap().success());
    assert!(files.len() > 10, "found only {files:?}");
    let open: Vec<String> = files
        .iter()
        .filter_map(|f| {
            let mode = std::fs::symlink_metadata(f).ok()?.permissions().mode() & 0o777;
            (mode & 0o007 != 0).then(|| format!("{} {mode:04o}", f.display()))
        })
        .collect();
    assert!(open.is_empty(), "files other users can open: {open:?}");
}

#[test]
fn a_users_directory_that_is_a_symlink_is_refused_and_nothing_is_written_through_it() {
    let tmp = tempfile::tempdir().unwrap();
    let target = tmp.path().join("elsewhere");
    std::fs::create_dir(&target).unwrap();
    // SAFETY: getuid has no preconditions.
    let uid = unsafe { libc::getuid() };
    std::os::unix::fs::symlink(&target, tmp.path().join(format!("gantry-hil-{uid}"))).unwrap();
    let out = Command::new(hil_bin())
        .args(["run", "--duration-s", "0.01"])
        .env("TMPDIR", tmp.path())
        .env_remove("XDG_RUNTIME_DIR")
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    assert!(stderr.contains("symlink"), "{stderr}");
    assert_eq!(std::fs::read_dir(&target).unwrap().count(), 0);
}

#[test]
fn a_users_directory_others_can_write_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    // SAFETY: getuid has no preconditions.
    let uid = unsafe { libc::getuid() };
    let dir = tmp.path().join(format!("gantry-hil-{uid}"));
    std::fs::create_dir(&dir).unwrap();
    std::fs::set_permissions(&dir, std::fs::Permissions::from_mode(0o777)).unwrap();
    let out = Command::new(hil_bin())
        .args(["run", "--duration-s", "0.01"])
        .env("TMPDIR", tmp.path())
        .env_remove("XDG_RUNTIME_DIR")
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    assert!(stderr.contains("0777"), "{stderr}");
}
