//! One process at a time per run directory: an exclusive `flock` on `DIR/.lock`, held for
//! the process's whole run and released when it exits, however it exits.

use std::fs::File;
use std::os::fd::AsRawFd;
use std::path::{Path, PathBuf};

use crate::{Result, SuiteError};

/// The held lock of one run directory.
#[derive(Debug)]
pub struct Lock {
    _file: File,
}

impl Lock {
    /// Take the lock of `dir` (creating it), or fail at once if another process holds it.
    pub fn acquire(dir: &Path) -> Result<Lock> {
        std::fs::create_dir_all(dir).map_err(|source| SuiteError::Io {
            op: "creating",
            path: dir.into(),
            error: source,
        })?;
        let path: PathBuf = dir.join(".lock");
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
        Ok(Lock { _file: file })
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
