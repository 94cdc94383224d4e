//! One process at a time per run directory: an exclusive `flock` on `DIR/.lock`, held for
//! the process's whole run and released when it exits, however it exits.

use std::fs::File;
use std::os::fd::AsRawFd;
use std::path::{Path, PathBuf};

use crate::{Result, SuiteError};

/// The lock file's name in its run directory.
const LOCK: &str = ".lock";

/// The held lock of one run directory, and what taking it created.
#[derive(Debug)]
pub struct Lock {
    file: File,
    dir: PathBuf,
    /// Whether the lock file was new.
    made_file: bool,
    /// The directories that were new: the run directory and the parents it needed, innermost
    /// first.
    made_dirs: Vec<PathBuf>,
}

impl Lock {
    /// Take the lock of `dir` (creating it), or fail at once if another process holds it.
    pub fn acquire(dir: &Path) -> Result<Lock> {
        if dir.exists() && !dir.is_dir() {
            return Err(SuiteError::NotADirectory { path: dir.into(), what: "a run's --out" });
        }
        let made_dirs: Vec<PathBuf> =
            dir.ancestors().take_while(|d| !d.as_os_str().is_empty() && !d.exists()).map(Path::to_path_buf).collect();
        std::fs::create_dir_all(dir).map_err(|source| SuiteError::Io {
            op: "creating",
            path: dir.into(),
            error: source,
        })?;
        let path: PathBuf = dir.join(LOCK);
        let made_file = !path.exists();
        let file = File::create(&path).map_err(|source| SuiteError::Io {
            op: "creating",
            path: path.clone(),
            error: source,
        })?;
        // SAFETY: flock on a file descriptor this function owns; released when the file is closed.
        if unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) } != 0 {
            let error = std::io::Error::last_os_error();
            if error.kind() == std::io::ErrorKind::WouldBlock {
                return Err(SuiteError::Busy { dir: dir.into() });
            }
            // e.g. ENOSYS or ENOLCK: a network filesystem mounted without locks.
            return Err(SuiteError::Io { op: "locking (flock; the filesystem must support it)", path, error });
        }
        Ok(Lock { file, dir: dir.into(), made_file, made_dirs })
    }

    /// Let go of the lock, first removing what taking it created (after a run that wrote
    /// nothing): the lock file, then each new directory left empty. Held while it removes, so
    /// a process starting there meanwhile is refused as busy or finds a directory not empty.
    pub fn release_undoing_creation(self) {
        if self.made_file {
            let _ = std::fs::remove_file(self.dir.join(LOCK));
        }
        for dir in &self.made_dirs {
            if std::fs::remove_dir(dir).is_err() {
                break; // not empty: whatever came in meanwhile stays
            }
        }
        drop(self.file);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_second_holder_is_refused_until_the_first_lets_go() {
        let dir = std::env::temp_dir().join(format!("tdmpc-bench-lock-{}", std::process::id()));
        let first = Lock::acquire(&dir).unwrap();
        assert!(matches!(Lock::acquire(&dir), Err(SuiteError::Busy { .. })));
        drop(first);
        assert!(Lock::acquire(&dir).is_ok());
        let _ = std::fs::remove_dir_all(&dir);
    }
}
