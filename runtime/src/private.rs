//! The user's private files: one directory per user (mode 0700, checked, never a symlink)
//! that holds the instance locks and the runs' working directories.
//!
//! Threat model: processes of other users must not read or change a run's files, nor make
//! a run follow a symlink they planted. Processes of the same user are trusted with the
//! files (they could attach a debugger anyway); what the lock adds is that two runs of the
//! same user never share an instance by accident.

use std::fs::{DirBuilder, File, OpenOptions};
use std::io::{Read, Seek, Write};
use std::os::unix::fs::{DirBuilderExt, MetadataExt, OpenOptionsExt, PermissionsExt};
use std::path::{Path, PathBuf};

/// Why a private file or directory cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum PrivateError {
    /// The directory exists but another user could change it.
    #[error("refusing to use {path}: {why}")]
    Unsafe {
        /// Directory.
        path: PathBuf,
        /// What is wrong (owner, mode, symlink).
        why: String,
    },
    /// A file operation failed.
    #[error("{what} {path}")]
    Io {
        /// What was being done.
        what: &'static str,
        /// File.
        path: PathBuf,
        /// OS error.
        source: std::io::Error,
    },
    /// Another process holds the instance.
    #[error("instance {instance:?} is in use by {owner} (lock {path})")]
    InUse {
        /// Instance.
        instance: String,
        /// Who holds it, e.g. `pid 1234`.
        owner: String,
        /// Lock file.
        path: PathBuf,
    },
}

fn io<'a>(what: &'static str, path: &'a Path) -> impl FnOnce(std::io::Error) -> PrivateError + 'a {
    move |source| PrivateError::Io {
        what,
        path: path.to_path_buf(),
        source,
    }
}

/// The user's private directory: `$XDG_RUNTIME_DIR/gantry-hil` when the session has one,
/// else `<temp dir>/gantry-hil-<uid>`. Created with mode 0700; an existing one must be a
/// directory (not a symlink) owned by this user with no access for group or others.
pub fn user_dir() -> Result<PathBuf, PrivateError> {
    // SAFETY: getuid has no preconditions and cannot fail.
    let uid = unsafe { libc::getuid() };
    let dir = match std::env::var_os("XDG_RUNTIME_DIR").map(PathBuf::from) {
        Some(runtime_dir) if runtime_dir.is_absolute() && owned_private(&runtime_dir, uid) => {
            runtime_dir.join("gantry-hil")
        }
        _ => std::env::temp_dir().join(format!("gantry-hil-{uid}")),
    };
    match DirBuilder::new().mode(0o700).create(&dir) {
        Ok(()) => {}
        Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {}
        Err(e) => return Err(io("cannot create", &dir)(e)),
    }
    check_private_dir(&dir, uid)?;
    // Ours and private: make it usable too (one created under a narrowed umask lacks x).
    set_mode(&dir, 0o700)?;
    Ok(dir)
}

/// Sets `path`'s mode exactly. The mode given at creation is narrowed by the process's
/// umask, which is not ours alone to rely on: iceoryx2 sets it for the moment it binds an
/// event's socket (`umask(!permission)`, 0o177 for 0o600), in whatever thread, so a
/// directory made then at 0o700 came out 0o600, unusable (seen in the CI, in the runtime's
/// tests running in parallel). chmod is not narrowed.
fn set_mode(path: &Path, mode: u32) -> Result<(), PrivateError> {
    std::fs::set_permissions(path, std::fs::Permissions::from_mode(mode))
        .map_err(io("cannot set the mode of", path))
}

/// [`set_mode`] 0600 for a file just opened at `path`, through its descriptor (fchmod).
fn set_file_private(file: &File, path: &Path) -> Result<(), PrivateError> {
    file.set_permissions(std::fs::Permissions::from_mode(0o600))
        .map_err(io("cannot set the mode of", path))
}

fn owned_private(dir: &Path, uid: u32) -> bool {
    check_private_dir(dir, uid).is_ok()
}

/// Checks that `dir` is a real directory of `uid` without group or other access.
fn check_private_dir(dir: &Path, uid: u32) -> Result<(), PrivateError> {
    let meta = std::fs::symlink_metadata(dir).map_err(io("cannot inspect", dir))?;
    let unsafe_dir = |why: String| PrivateError::Unsafe {
        path: dir.to_path_buf(),
        why,
    };
    if meta.file_type().is_symlink() {
        return Err(unsafe_dir("it is a symlink".to_string()));
    }
    if !meta.is_dir() {
        return Err(unsafe_dir("it is not a directory".to_string()));
    }
    if meta.uid() != uid {
        return Err(unsafe_dir(format!(
            "it belongs to uid {}, not to this user (uid {uid})",
            meta.uid()
        )));
    }
    let mode = meta.permissions().mode() & 0o777;
    if mode & 0o077 != 0 {
        return Err(unsafe_dir(format!(
            "its mode is {mode:04o}; other users could change it (must be 0700)"
        )));
    }
    Ok(())
}

/// A new private working directory for one run of `instance`: a fresh name (never reused),
/// mode 0700, inside [`user_dir`]. Removed on drop unless [`WorkDir::keep`] is called.
#[derive(Debug)]
pub struct WorkDir {
    dir: Option<tempfile::TempDir>,
    path: PathBuf,
}

impl WorkDir {
    /// Creates the directory.
    pub fn create(instance: &str) -> Result<Self, PrivateError> {
        let base = user_dir()?;
        let dir = tempfile::Builder::new()
            .prefix(&format!("run-{instance}-"))
            .permissions(std::fs::Permissions::from_mode(0o700))
            .tempdir_in(&base)
            .map_err(io("cannot create a working directory in", &base))?;
        let path = dir.path().to_path_buf();
        set_mode(&path, 0o700)?;
        Ok(Self {
            dir: Some(dir),
            path,
        })
    }

    /// Its path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Keeps the directory after the run, renamed `kept-...` so that no later run takes it
    /// for the leftover of a killed one; returns where it is now.
    pub fn keep(&mut self) -> PathBuf {
        if let Some(dir) = self.dir.take() {
            let old = dir.keep();
            let name = old
                .file_name()
                .map(|n| n.to_string_lossy().replacen("run-", "kept-", 1))
                .unwrap_or_default();
            let new = old.with_file_name(name);
            if std::fs::rename(&old, &new).is_ok() {
                self.path = new;
            } else {
                self.path = old;
            }
        }
        self.path.clone()
    }

    /// Writes `contents` to a new file `name` in the directory (created, never through an
    /// existing file or symlink: `O_EXCL`, mode 0600).
    pub fn write_new(&self, name: &str, contents: &[u8]) -> Result<PathBuf, PrivateError> {
        let path = self.path.join(name);
        let mut file = OpenOptions::new()
            .write(true)
            .create_new(true)
            .mode(0o600)
            .custom_flags(libc::O_NOFOLLOW)
            .open(&path)
            .map_err(io("cannot create", &path))?;
        set_file_private(&file, &path)?;
        file.write_all(contents)
            .map_err(io("cannot write", &path))?;
        Ok(path)
    }
}

/// Removes the working directories that runs killed with SIGKILL left behind: a
/// `run-<instance>-*` directory whose instance lock nobody holds (call while holding the lock
/// of `own_instance`, whose leftovers are then stale too). Returns how many were removed.
pub fn remove_stale_workdirs(own_instance: &str) -> usize {
    let Ok(base) = user_dir() else {
        return 0;
    };
    let Ok(entries) = std::fs::read_dir(&base) else {
        return 0;
    };
    let mut removed = 0;
    for entry in entries.flatten() {
        let name = entry.file_name().to_string_lossy().into_owned();
        let Some(rest) = name.strip_prefix("run-") else {
            continue;
        };
        // `run-<instance>-<random suffix>`; instance names have no '/'.
        let Some((instance, _)) = rest.rsplit_once('-') else {
            continue;
        };
        let stale = instance == own_instance || InstanceLock::acquire(instance, "cleanup").is_ok();
        let path = entry.path();
        let is_dir = std::fs::symlink_metadata(&path).is_ok_and(|m| m.is_dir());
        if stale && is_dir && std::fs::remove_dir_all(&path).is_ok() {
            removed += 1;
        }
    }
    removed
}

/// The lock of an instance, held for a run: a second run on the same instance fails at once
/// naming the holder. Released when dropped (or when the process dies, whatever the cause:
/// the kernel drops `flock` locks with the last descriptor).
#[derive(Debug)]
pub struct InstanceLock {
    _file: File,
    path: PathBuf,
}

impl InstanceLock {
    /// Takes the lock of `instance` for this process (`what` names the holder, e.g.
    /// `hil run`).
    pub fn acquire(instance: &str, what: &str) -> Result<Self, PrivateError> {
        let path = user_dir()?.join(format!("{instance}.lock"));
        let mut file = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .mode(0o600)
            .custom_flags(libc::O_NOFOLLOW)
            .open(&path)
            .map_err(io("cannot open lock", &path))?;
        set_file_private(&file, &path)?;
        use std::os::fd::AsRawFd;
        // SAFETY: flock on a descriptor we own; no memory is passed.
        let rc = unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) };
        if rc != 0 {
            let err = std::io::Error::last_os_error();
            if err.raw_os_error() == Some(libc::EWOULDBLOCK) {
                let mut owner = String::new();
                let _ = file.read_to_string(&mut owner);
                let owner = owner.trim();
                return Err(PrivateError::InUse {
                    instance: instance.to_string(),
                    owner: if owner.is_empty() {
                        "another process".to_string()
                    } else {
                        owner.to_string()
                    },
                    path,
                });
            }
            return Err(io("cannot lock", &path)(err));
        }
        let holder = format!("{what} (pid {})", std::process::id());
        file.set_len(0).map_err(io("cannot write lock", &path))?;
        file.rewind().map_err(io("cannot write lock", &path))?;
        file.write_all(holder.as_bytes())
            .map_err(io("cannot write lock", &path))?;
        Ok(Self { _file: file, path })
    }

    /// The lock file.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_second_lock_on_an_instance_fails_naming_the_holder_and_is_free_after_drop() {
        let instance = crate::names::unique_instance("lock-test");
        let first = InstanceLock::acquire(&instance, "hil run").unwrap();
        let err = InstanceLock::acquire(&instance, "hil run").unwrap_err();
        let text = err.to_string();
        assert!(
            text.contains(&format!("hil run (pid {})", std::process::id())),
            "{text}"
        );
        drop(first);
        let again = InstanceLock::acquire(&instance, "hil run").unwrap();
        let _ = std::fs::remove_file(again.path());
    }

    #[test]
    fn work_dirs_are_new_private_and_refuse_to_write_through_an_existing_file() {
        let a = WorkDir::create("wd-test").unwrap();
        let b = WorkDir::create("wd-test").unwrap();
        assert_ne!(a.path(), b.path());
        let mode = std::fs::metadata(a.path()).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode, 0o700);
        let file = a.write_new("scenario.toml", b"x").unwrap();
        let mode = std::fs::metadata(&file).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode, 0o600);
        // A symlink planted under the name is not followed.
        let target = b.path().join("target");
        std::fs::write(&target, "keep").unwrap();
        std::os::unix::fs::symlink(&target, a.path().join("report.json")).unwrap();
        assert!(a.write_new("report.json", b"overwritten").is_err());
        assert_eq!(std::fs::read_to_string(&target).unwrap(), "keep");
        let path = a.path().to_path_buf();
        drop(a);
        assert!(!path.exists());
    }

    #[test]
    fn a_killed_runs_directory_is_removed_by_the_next_run_but_a_kept_one_stays() {
        let instance = crate::names::unique_instance("stale");
        let mut leftover = WorkDir::create(&instance).unwrap();
        let leftover_path = leftover.path().to_path_buf();
        // As if the launcher was killed: the directory stays, its lock is gone.
        std::mem::forget(leftover.dir.take());
        let mut kept = WorkDir::create(&instance).unwrap();
        let kept_path = kept.keep();
        let lock = InstanceLock::acquire("another-instance-than-the-stale-one", "t").unwrap();
        assert!(remove_stale_workdirs("another-instance-than-the-stale-one") >= 1);
        assert!(!leftover_path.exists());
        assert!(kept_path.exists());
        let _ = std::fs::remove_dir_all(kept_path);
        let _ = std::fs::remove_file(lock.path());
    }

    #[test]
    fn a_directory_other_users_can_write_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::set_permissions(dir.path(), std::fs::Permissions::from_mode(0o777)).unwrap();
        // SAFETY: getuid has no preconditions.
        let uid = unsafe { libc::getuid() };
        let err = check_private_dir(dir.path(), uid).unwrap_err().to_string();
        assert!(err.contains("0777"), "{err}");
        let link = dir.path().join("link");
        std::os::unix::fs::symlink(dir.path(), &link).unwrap();
        assert!(check_private_dir(&link, uid)
            .unwrap_err()
            .to_string()
            .contains("symlink"));
    }
}
