//! One cell of a grid: where it stands (read from its run directory), running it in this
//! process, and refusing the results of another config.

use crate::grid::suite_file::{Cell, Suite};
use crate::run::{self, Manifest};
use crate::{Result, SuiteError};

/// Where a cell stands, read from its run directory.
#[derive(Debug, Clone, PartialEq)]
pub enum CellState {
    Pending,
    /// Rows up to `env_step`; a resume starts from the newest checkpoint (None: from the start).
    Partial {
        env_step: u64,
        resumes_from: Option<run::ResumePoint>,
    },
    Failed {
        error: String,
    },
    /// The last evaluation's mean return and, for tasks with a success flag, success rate.
    Done {
        final_return: Option<f64>,
        final_success: Option<f64>,
    },
    /// Results of another config than the suite's now: neither done nor to be resumed.
    Stale,
}

impl CellState {
    pub fn of(cell: &Cell) -> Self {
        if run::is_done(&cell.dir) {
            return CellState::Done {
                final_return: run::final_mean_return(&cell.dir).ok(),
                final_success: run::final_success_rate(&cell.dir).ok().flatten(),
            };
        }
        if let Ok(error) = std::fs::read_to_string(cell.failed_path()) {
            return CellState::Failed { error: error.trim().to_string() };
        }
        match run::latest_env_step(&cell.dir) {
            Some(env_step) => {
                CellState::Partial { env_step, resumes_from: run::resume_point(&cell.dir).ok().flatten() }
            }
            None => CellState::Pending,
        }
    }

    /// [`CellState::of`], or stale where the cell's results were written by another config
    /// than the suite's (which `grid` runs again only with --force). Needs the interpreter.
    pub fn in_suite(cell: &Cell, suite: &Suite) -> Result<Self> {
        Ok(if is_stale(cell, suite)? { CellState::Stale } else { CellState::of(cell) })
    }

    pub fn name(&self) -> &'static str {
        match self {
            CellState::Stale => "stale",
            CellState::Pending => "pending",
            CellState::Partial { .. } => "partial",
            CellState::Failed { .. } => "failed",
            CellState::Done { .. } => "done",
        }
    }

    pub fn is_done(&self) -> bool {
        matches!(self, CellState::Done { .. })
    }
}

/// `tdmpc-bench cell`: run cell `index` of `suite` in this process (what the local executor
/// and a cluster array task run). The run holds its directory's lock, so two processes never
/// write one cell; under a local grid the cell dies with its supervisor.
pub fn run_cell(suite: &Suite, index: usize, threads: usize) -> Result<f64> {
    let cells = suite.cells();
    let cell =
        cells.get(index).ok_or_else(|| SuiteError::NoCell { suite: suite.path.clone(), index, count: cells.len() })?;
    // What grid refuses before any cell starts, a cell run alone (by Slurm, by hand) refuses
    // before it makes its directory.
    suite.validate_cell(cell)?;
    let supervisor = std::env::var("TDMPC_BENCH_SUPERVISOR").ok().and_then(|p| p.parse::<i32>().ok());
    if let Some(supervisor) = supervisor {
        // SAFETY: prctl and getppid only read or set this process's own attributes.
        let orphaned = unsafe {
            libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL);
            libc::getppid() != supervisor
        };
        if orphaned {
            return Err(SuiteError::Orphaned);
        }
    }
    let threads = Manifest::resumed_threads(&cell.dir)?.unwrap_or(threads);
    if supervisor.is_some() {
        return crate::driver::train(&cell.train_args(suite, threads));
    }
    // Under a local grid the supervisor records a failure; elsewhere (a Slurm task, by hand)
    // the cell does, so that `status` shows it. A busy directory is another process's run.
    let _ = std::fs::remove_file(cell.failed_path());
    let result = crate::driver::train(&cell.train_args(suite, threads));
    if let Err(e) = &result
        && !matches!(e, SuiteError::Busy { .. })
        && cell.dir.is_dir()
    {
        let _ = std::fs::write(cell.failed_path(), e.to_string());
    }
    result
}

/// The cells whose run directory was written by another config.
pub fn stale_cells(suite: &Suite) -> Result<Vec<Cell>> {
    let mut stale = Vec::new();
    for cell in suite.cells() {
        if is_stale(&cell, suite)? {
            stale.push(cell);
        }
    }
    Ok(stale)
}

/// Whether `cell`'s run directory holds a run of another config than the suite's.
fn is_stale(cell: &Cell, suite: &Suite) -> Result<bool> {
    Ok(match Manifest::read(&cell.dir)? {
        Some(manifest) => crate::algo::with_keys_added_later(manifest.identity).hash() != cell.config_hash(suite)?,
        None => false,
    })
}

/// Refuse the `stale` cells before anything runs, or with `force` delete them, to be run
/// again from scratch.
pub fn discard_stale(suite: &Suite, stale: &[Cell], force: bool) -> Result<()> {
    if !stale.is_empty() && !force {
        return Err(SuiteError::Stale {
            suite: suite.path.clone(),
            count: stale.len(),
            cells: stale.iter().map(Cell::label).collect::<Vec<_>>().join("; "),
        });
    }
    for cell in stale {
        std::fs::remove_dir_all(&cell.dir).map_err(|error| SuiteError::Io {
            op: "removing",
            path: cell.dir.clone(),
            error,
        })?;
    }
    Ok(())
}
