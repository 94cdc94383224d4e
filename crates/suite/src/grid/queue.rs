//! A queue: cells of several suites in priority order, run one after another on this
//! machine (a lab's one workstation): finished cells are skipped, a checkpointed one resumes,
//! a failed one is reported and the next starts. Rerunning the same command continues.

use std::path::{Path, PathBuf};

use serde::Deserialize;
use toml::Spanned;

use crate::grid::cell::CellState;
use crate::grid::local::{self, GridOptions, GridSummary};
use crate::grid::suite_file::{Cell, Suite};
use crate::{Result, SuiteError};

/// A queue file as written: `[[cell]]` tables, each naming a suite file (relative to the
/// queue file) and one task, algorithm and seeds of it.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct QueueFile {
    #[serde(rename = "cell")]
    cells: Vec<Spanned<Entry>>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct Entry {
    suite: String,
    task: String,
    algo: String,
    seeds: Vec<u64>,
}

/// A loaded queue: each cell with its suite, in the file's order.
#[derive(Debug)]
pub struct Queue {
    pub path: PathBuf,
    pub cells: Vec<(Suite, Cell)>,
}

impl Queue {
    /// Read a queue file and the suites it names; every cell must be one of its suite's.
    pub fn load(path: &Path) -> Result<Queue> {
        let text = std::fs::read_to_string(path).map_err(|source| SuiteError::Io {
            op: "reading",
            path: path.into(),
            error: source,
        })?;
        let at = |offset: usize| {
            let line = text[..offset.min(text.len())].matches('\n').count() + 1;
            format!("{}:{line}", path.display())
        };
        let file: QueueFile = toml::from_str(&text).map_err(|e| SuiteError::Suite {
            at: path.display().to_string(),
            message: format!("{}; a queue is [[cell]] tables of suite, task, algo and seeds", e.to_string().trim_end()),
        })?;
        let base = path.parent().unwrap_or(Path::new("."));
        let mut cells: Vec<(Suite, Cell)> = Vec::new();
        for entry in &file.cells {
            let where_ = at(entry.span().start);
            let entry = entry.get_ref();
            let suite = Suite::load(&base.join(&entry.suite))?;
            for &seed in &entry.seeds {
                let cell = suite
                    .cells()
                    .into_iter()
                    .find(|c| c.task.to_string() == entry.task && c.algo.name() == entry.algo && c.seed == seed)
                    .ok_or_else(|| SuiteError::Suite {
                        at: where_.clone(),
                        message: format!(
                            "{} has no cell {} / {} seed {seed}: its tasks are {}, algos {}, seeds {:?}",
                            suite.path.display(),
                            entry.task,
                            entry.algo,
                            suite.tasks.iter().map(ToString::to_string).collect::<Vec<_>>().join(", "),
                            suite.algos.iter().map(|a| a.name()).collect::<Vec<_>>().join(", "),
                            suite.seeds
                        ),
                    })?;
                if cells.iter().any(|(_, c)| c.dir == cell.dir) {
                    return Err(SuiteError::Suite {
                        at: where_.clone(),
                        message: format!("{} is in the queue twice", cell.label()),
                    });
                }
                cells.push((suite.clone(), cell));
            }
        }
        if cells.is_empty() {
            return Err(SuiteError::Suite { at: path.display().to_string(), message: "no [[cell]] in it".into() });
        }
        Ok(Queue { path: path.into(), cells })
    }

    /// One line per cell, in queue order: its suite, label, state and how far it got.
    pub fn status(&self) -> Result<String> {
        let mut lines = vec![format!("{:<4} {:<16} {:<48} {:<8} {}", "#", "suite", "cell", "state", "env steps")];
        for (i, (suite, cell)) in self.cells.iter().enumerate() {
            let state = CellState::in_suite(cell, suite)?;
            let steps = crate::run::latest_env_step(&cell.dir).unwrap_or(0);
            lines.push(format!(
                "{i:<4} {:<16} {:<48} {:<8} {steps}/{}",
                suite.name,
                cell.label(),
                state.name(),
                suite.env_steps
            ));
        }
        Ok(lines.join("\n"))
    }
}

/// Run the queue's unfinished cells one at a time, each on `threads` torch threads in its own
/// process (as `grid` runs a cell), until every one is done or failed, or a signal stops it;
/// the cells done (before or now) and failed, in queue order.
pub fn run(queue: &Queue, threads: usize, venv: Option<PathBuf>) -> Result<GridSummary> {
    let mut summary = GridSummary::default();
    for (suite, cell) in &queue.cells {
        if CellState::of(cell).is_done() {
            summary.done.push(cell.label());
            continue;
        }
        let opts = GridOptions { jobs: 1, threads_per_job: threads, force: false, venv: venv.clone() };
        // A cell that cannot start (its suite no longer valid, its results another config's)
        // is reported like one that failed, and the next one runs.
        match local::run_cells(suite, vec![cell.clone()], &opts) {
            Ok(ran) => {
                summary.done.extend(ran.done);
                summary.failed.extend(ran.failed);
                if ran.interrupted {
                    summary.interrupted = true;
                    break;
                }
            }
            Err(error) => summary.failed.push((cell.label(), error.to_string())),
        }
    }
    Ok(summary)
}
