//! Exclusive folder locks: one process at a time trains in a run folder or
//! drives a sweep folder.
//!
//! The lock is an OS lock (`flock` on Unix, `LockFileEx` on Windows) on a
//! lock file in the folder, which holds the owner's PID for the refusal
//! message. The OS drops the lock when the process exits or dies, so a crash
//! never leaves a stale lock; the file itself stays and is reused.

use std::fs::{File, OpenOptions};
use std::io::{Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use super::{RunError, io_error};

/// A held lock; dropping it releases the lock.
#[derive(Debug)]
pub struct FolderLock {
    _file: File,
    pub path: PathBuf,
}

impl FolderLock {
    /// Takes the lock file `name` in `dir` for `what` (e.g. "train"), or
    /// refuses at once, naming the process that holds it.
    pub fn acquire(dir: &Path, name: &str, what: &str) -> Result<FolderLock, RunError> {
        let path = dir.join(name);
        let mut options = OpenOptions::new();
        options.read(true).write(true).create(true).truncate(false);
        // A lock file that is a symbolic link is refused, not followed (its target would be overwritten).
        #[cfg(unix)]
        std::os::unix::fs::OpenOptionsExt::custom_flags(&mut options, libc::O_NOFOLLOW);
        if std::fs::symlink_metadata(&path).is_ok_and(|m| m.file_type().is_symlink()) {
            return Err(io_error(
                &path,
                "the lock file is a symbolic link; remove it (a real one is made in its place)",
            ));
        }
        let mut file = options.open(&path).map_err(|e| io_error(&path, format!("cannot open the lock file: {e}")))?;
        match file.try_lock() {
            Ok(()) => {}
            Err(std::fs::TryLockError::WouldBlock) => {
                let mut holder = String::new();
                let _ = file.read_to_string(&mut holder);
                let holder = holder.trim();
                let who = if holder.is_empty() { "another process".to_string() } else { format!("process {holder}") };
                return Err(RunError::Locked {
                    path: dir.to_path_buf(),
                    message: format!(
                        "{who} is using it (lock {}); wait for it to stop, or stop it first",
                        path.display()
                    ),
                });
            }
            Err(std::fs::TryLockError::Error(e)) => return Err(io_error(&path, format!("cannot lock: {e}"))),
        }
        let pid = format!("{} ({what})\n", std::process::id());
        file.set_len(0)
            .and_then(|_| file.seek(SeekFrom::Start(0)))
            .and_then(|_| file.write_all(pid.as_bytes()))
            .and_then(|_| file.flush())
            .map_err(|e| io_error(&path, e))?;
        Ok(FolderLock { _file: file, path })
    }
}

/// The lock file of a run folder.
pub const RUN_LOCK: &str = ".lock";
/// The lock file a sweep worker holds in a run's folder of run folders
/// (`runs/<name>/`) while it trains that run.
pub const CLAIM_LOCK: &str = "claim.lock";
/// The lock file of a sweep folder.
pub const SWEEP_LOCK: &str = "sweep.lock";

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_second_holder_is_refused_with_the_pid_and_the_lock_frees_on_drop() {
        let dir = std::env::temp_dir().join(format!("vdfp-lock-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let first = FolderLock::acquire(&dir, RUN_LOCK, "train").unwrap();
        let err = FolderLock::acquire(&dir, RUN_LOCK, "train").unwrap_err().to_string();
        assert!(err.contains(&format!("process {} (train)", std::process::id())), "{err}");
        drop(first);
        FolderLock::acquire(&dir, RUN_LOCK, "train").unwrap();
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    #[cfg(unix)]
    fn a_lock_file_that_is_a_symbolic_link_is_refused_and_its_target_kept() {
        let dir = std::env::temp_dir().join(format!("vdfp-lock-link-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let target = dir.join("precious.txt");
        std::fs::write(&target, "keep me").unwrap();
        std::os::unix::fs::symlink(&target, dir.join(RUN_LOCK)).unwrap();
        let err = FolderLock::acquire(&dir, RUN_LOCK, "train").unwrap_err().to_string();
        assert!(err.contains("symbolic link"), "{err}");
        assert_eq!(std::fs::read_to_string(&target).unwrap(), "keep me");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
