//! Stopping a run from outside: Slurm's warning before a time limit (SIGUSR1), a preemption,
//! requeue or scancel (SIGTERM), Ctrl-C (SIGINT). The process ends at once, as after a kill -
//! which the run directory survives by design - except that a checkpoint being written is
//! finished first. The run then resumes from its newest checkpoint: the rows written after
//! it are cut and written again, so none is lost or doubled.

use std::io::Write;
use std::sync::Mutex;

use signal_hook::consts::{SIGINT, SIGTERM, SIGUSR1};

use crate::{Result, SuiteError};

/// The exit status of a run stopped by a signal after it saved a checkpoint: resuming it
/// continues from there (EX_TEMPFAIL of sysexits.h: "try again later").
pub const EXIT_RESUMABLE: i32 = 75;

/// What this process has written that a stop keeps.
#[derive(Clone, Copy)]
enum Written {
    Nothing,
    /// A checkpoint, at this env step.
    Checkpoint(u64),
    /// The finished run.
    Run,
}

/// Held while a checkpoint or the run's end is written.
static WRITTEN: Mutex<Written> = Mutex::new(Written::Nothing);

/// Save a checkpoint with `write`: a stopping signal waits until it is complete, and the
/// stop is then reported as resumable from `env_step`.
pub fn checkpoint<T>(env_step: u64, write: impl FnOnce() -> Result<T>) -> Result<T> {
    record(Written::Checkpoint(env_step), write)
}

/// Finish the run with `write` (manifest, done marker, checkpoint removal) before a stopping
/// signal takes effect; a signal after it ends the process as a success.
pub fn finishing<T>(write: impl FnOnce() -> Result<T>) -> Result<T> {
    record(Written::Run, write)
}

/// `write` with stopping signals held off, then `what` it wrote recorded (not if it failed).
fn record<T>(what: Written, write: impl FnOnce() -> Result<T>) -> Result<T> {
    let mut written = WRITTEN.lock().unwrap_or_else(|e| e.into_inner());
    let result = write()?;
    *written = what;
    Ok(result)
}

/// From now on SIGINT, SIGTERM and SIGUSR1 stop this process: with status [`EXIT_RESUMABLE`]
/// if it saved a checkpoint, 0 if the run has finished, else 1 (it made no progress that a
/// resume would keep, so a task requeued for the same time limit would end the same way).
pub fn stop_on_signals() -> Result<()> {
    let mut signals = signal_hook::iterator::Signals::new([SIGINT, SIGTERM, SIGUSR1]).map_err(|error| {
        SuiteError::Io { op: "installing", path: "a handler for SIGINT, SIGTERM and SIGUSR1".into(), error }
    })?;
    std::thread::spawn(move || {
        let Some(signal) = signals.forever().next() else { return };
        let name = match signal {
            SIGUSR1 => "SIGUSR1",
            SIGTERM => "SIGTERM",
            _ => "SIGINT",
        };
        let written = *WRITTEN.lock().unwrap_or_else(|e| e.into_inner());
        let (message, status) = match written {
            Written::Run => (format!("{name} after the run finished"), 0),
            Written::Checkpoint(step) => (
                format!("stopped by {name}: rerun the same command to resume from the checkpoint at env step {step}"),
                EXIT_RESUMABLE,
            ),
            Written::Nothing => (
                format!(
                    "error: stopped by {name} before this process saved a checkpoint: a resume starts where this \
                     one did. Under Slurm, give each task more --time than one evaluation interval of the run takes"
                ),
                1,
            ),
        };
        let _ = writeln!(std::io::stderr(), "{message}");
        // SAFETY: _exit ends the process without running atexit handlers (libtorch's and
        // Python's, which another thread may be inside); every row is flushed as written.
        unsafe { libc::_exit(status) };
    });
    Ok(())
}
