//! The Slurm executor: a suite's unfinished cells as one job array, submitted with sbatch.
//! Each array task runs `tdmpc-bench cell SUITE --index I` (what the local executor runs)
//! with the cell's index as its task id, writing the same run directories on the shared
//! filesystem; the script and the task logs stay under the suite's run root, in `slurm/`.

mod commands;
mod jobs;
mod script;

use std::path::{Path, PathBuf};

pub use jobs::{CellTasks, Submission, TaskState, cell_tasks};
pub use script::{SlurmOptions, array_spec};

use crate::grid::cell::{CellState, discard_stale, stale_cells};
use crate::grid::suite_file::Suite;
use crate::run::unix_seconds;
use crate::{Result, SuiteError};

/// What `grid --executor slurm` did.
#[derive(Debug)]
pub enum Submitted {
    /// Every cell is done or still queued from an earlier submission.
    Nothing {
        done: usize,
        queued: Vec<String>,
    },
    /// The script of these cells, written and not submitted (`--dry-run`).
    DryRun {
        script: PathBuf,
        cells: Vec<usize>,
    },
    Queued {
        job_id: String,
        script: PathBuf,
        cells: Vec<usize>,
    },
}

/// The suite's Slurm directory: scripts, task logs and the record of submissions.
pub fn slurm_dir(suite: &Suite) -> PathBuf {
    absolute(&suite.out).join("slurm")
}

/// Write the job-array script of the cells that are neither done nor queued, and (unless
/// `dry_run`) submit it. Cells whose config changed are refused, or with `force` discarded.
pub fn submit(suite: &Suite, opts: &SlurmOptions, force: bool, dry_run: bool) -> Result<Submitted> {
    opts.check()?;
    suite.validate()?;
    let dir = slurm_dir(suite);
    if dir.to_string_lossy().chars().any(|c| c.is_whitespace() || c == '%') {
        return Err(SuiteError::Suite {
            at: suite.path.display().to_string(),
            message: format!(
                "the run root {} holds a space or a %, which sbatch's --output cannot take: choose another `out`",
                dir.display()
            ),
        });
    }
    let cells = suite.cells();
    let queued = cell_tasks(&dir, &cells)?;
    if let Some(why) = queued.notes.first() {
        return Err(SuiteError::SlurmUnknown { why: why.clone() });
    }
    let active = |index: usize| queued.tasks.get(&index).filter(|t| t.is_active());
    let stale = stale_cells(suite)?;
    let running: Vec<String> =
        stale.iter().filter_map(|c| Some(format!("{} ({})", c.label(), active(c.index)?.task))).collect();
    if force && !running.is_empty() {
        return Err(SuiteError::StillQueued { cells: running.join("; ") });
    }
    discard_stale(suite, &stale, force)?;

    let (mut done, mut waiting, mut todo) = (0, Vec::new(), Vec::new());
    for cell in &cells {
        match active(cell.index) {
            _ if CellState::of(cell).is_done() => done += 1,
            Some(task) => waiting.push(format!("{} ({} {})", cell.label(), task.task, task.state)),
            None => todo.push(cell.index),
        }
    }
    if todo.is_empty() {
        return Ok(Submitted::Nothing { done, queued: waiting });
    }
    std::fs::create_dir_all(&dir).map_err(|error| SuiteError::Io { op: "creating", path: dir.clone(), error })?;
    let exe = std::env::current_exe().map_err(|error| SuiteError::Io {
        op: "finding",
        path: "this executable".into(),
        error,
    })?;
    // The tasks read a copy of the suite as submitted: an edit of the suite file while they
    // wait must not change which cell a task id names.
    let path = new_script_path(&dir, &format!("array-{}", unix_seconds()));
    let suite_copy = path.with_extension("toml");
    std::fs::copy(&suite.path, &suite_copy).map_err(|error| SuiteError::Io {
        op: "copying the suite to",
        path: suite_copy.clone(),
        error,
    })?;
    let job = script::ArrayJob {
        name: &suite.name,
        suite: &suite_copy,
        cells: &todo,
        slurm_dir: &dir,
        workdir: &absolute(Path::new(".")),
        exe: &exe,
    };
    crate::run::write_atomic(&path, script::script(&job, opts).as_bytes())?;
    if dry_run {
        return Ok(Submitted::DryRun { script: path, cells: todo });
    }
    let job_id = commands::sbatch(&path).inspect_err(|_| {
        // Only submitted scripts (and dry runs') are kept.
        let _ = std::fs::remove_file(&path);
        let _ = std::fs::remove_file(&suite_copy);
    })?;
    let submission = Submission {
        job_id: job_id.clone(),
        submitted_unix: unix_seconds(),
        script: path.clone(),
        cells: todo.iter().map(|&i| (i, cells[i].dir.display().to_string())).collect(),
    };
    jobs::record(&dir, &submission)
        .map_err(|e| SuiteError::SlurmUnrecorded { job_id: job_id.clone(), why: e.to_string() })?;
    Ok(Submitted::Queued { job_id, script: path, cells: todo })
}

/// `dir/<stem>.sbatch`, or `<stem>-2.sbatch`, ... if that is taken: scripts are kept.
fn new_script_path(dir: &Path, stem: &str) -> PathBuf {
    let taken = |p: &PathBuf| p.exists() || p.with_extension("toml").exists();
    let mut path = dir.join(format!("{stem}.sbatch"));
    for n in 2.. {
        if !taken(&path) {
            break;
        }
        path = dir.join(format!("{stem}-{n}.sbatch"));
    }
    path
}

fn absolute(path: &Path) -> PathBuf {
    std::path::absolute(path).unwrap_or_else(|_| path.to_path_buf())
}
