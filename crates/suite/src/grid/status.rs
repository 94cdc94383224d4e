//! `tdmpc-bench status`: one line per cell, read from its run directory (stale where another
//! config than the suite's wrote it), with the Slurm
//! state of its array task where the suite was submitted, and the log tail of each task
//! that failed.

use std::collections::BTreeMap;

use crate::Result;
use crate::grid::cell::CellState;
use crate::grid::slurm::{self, TaskState};
use crate::grid::suite_file::{Cell, Suite};
use crate::run::{self, Manifest};

/// Lines of a failed task's log shown under the table.
const LOG_TAIL: usize = 5;

pub fn status(suite: &Suite) -> Result<String> {
    let cells = suite.cells();
    let submitted = slurm::cell_tasks(&slurm::slurm_dir(suite), &cells)?;
    let slurm_column = !submitted.tasks.is_empty();
    // As wide as the longest algorithm name (a user's py:<module>:<Class> can be long).
    let algo_width = cells.iter().map(|c| c.algo.name().len()).max().unwrap_or(0).max(6);
    let mut text = format!(
        "{:>4}  {:<32} {:<algo_width$} {:>4}  {:<8} {:>15}  {}{}\n",
        "cell",
        "task",
        "algo",
        "seed",
        "state",
        "env steps",
        if slurm_column { format!("{:<28} ", "slurm task") } else { String::new() },
        "last"
    );
    let mut failed_tasks = Vec::new();
    // (task, algo) -> env steps per second measured by a cell of it; core-hours left, cells without a rate.
    let mut rates: BTreeMap<(String, String), f64> = BTreeMap::new();
    let (mut core_hours_left, mut unmeasured) = (0.0, Vec::new());
    for cell in &cells {
        if let Some(rate) = pace(cell) {
            rates.entry((cell.task.to_string(), cell.algo.name())).or_insert(rate);
        }
    }
    for cell in &cells {
        let state = CellState::in_suite(cell, suite)?;
        let (steps, last) = match &state {
            CellState::Stale => (
                run::latest_env_step(&cell.dir).unwrap_or(0),
                "its config (a py: agent's module included) changed since it ran: grid --force discards its results and runs it again".to_string(),
            ),
            CellState::Done { final_return, final_success } => {
                let score = match (final_success, final_return) {
                    (Some(s), Some(r)) => format!("final success {s:.2} (return {r:.1})"),
                    (None, Some(r)) => format!("final return {r:.1}"),
                    _ => String::new(),
                };
                (suite.env_steps, score)
            }
            CellState::Partial { env_step, resumes_from } => {
                let from = match resumes_from {
                    Some(run::ResumePoint { env_step: Some(step), interrupted_updates: None }) => {
                        format!("env step {step}")
                    }
                    Some(run::ResumePoint { env_step: Some(step), interrupted_updates: Some(done) }) => {
                        format!("env step {step}, inside the updates of the episode that ended there ({done} done)")
                    }
                    _ => "the start".to_string(),
                };
                let mut last = format!("resumes from {from}");
                if let Some(rate) = pace(cell) {
                    let hours = suite.env_steps.saturating_sub(*env_step) as f64 / rate / 3600.0;
                    last += &format!("; {rate:.0} env steps/s so far, about {hours:.1} h left at that rate");
                }
                (*env_step, last)
            }
            CellState::Failed { error } => (run::latest_env_step(&cell.dir).unwrap_or(0), error.clone()),
            CellState::Pending => (0, String::new()),
        };
        if matches!(state, CellState::Partial { .. } | CellState::Pending) {
            let left = suite.env_steps.saturating_sub(steps) as f64;
            match rates.get(&(cell.task.to_string(), cell.algo.name())) {
                Some(rate) => core_hours_left += left / rate / 3600.0 * cell_threads(cell) as f64,
                None => unmeasured.push(cell.index),
            }
        }
        let task = submitted.tasks.get(&cell.index);
        let slurm = match task {
            Some(task) => format!("{:<28} ", describe(task)),
            None if slurm_column => format!("{:<28} ", "-"),
            None => String::new(),
        };
        if let Some(task) = task.filter(|t| t.has_failed() && !state.is_done()) {
            failed_tasks.push((cell.index, task));
        }
        let line = format!(
            "{:>4}  {:<32} {:<algo_width$} {:>4}  {:<8} {:>15}  {slurm}{last}",
            cell.index,
            cell.task.to_string(),
            cell.algo.name(),
            cell.seed,
            state.name(),
            format!("{steps}/{}", suite.env_steps)
        );
        text += line.trim_end();
        text.push('\n');
    }
    for (index, task) in failed_tasks {
        text += &format!("\ncell {index}: Slurm task {} {}; ", task.task, describe_end(task));
        match std::fs::read(&task.log) {
            Ok(bytes) => {
                let log = String::from_utf8_lossy(&bytes);
                let lines: Vec<&str> = log.lines().collect();
                text += &format!("last lines of {}:\n", task.log.display());
                for line in &lines[lines.len().saturating_sub(LOG_TAIL)..] {
                    text += &format!("    {line}\n");
                }
            }
            Err(e) => text += &format!("no log at {} ({e})\n", task.log.display()),
        }
    }
    if core_hours_left > 0.0 || !unmeasured.is_empty() {
        text += &format!(
            "\nleft: about {core_hours_left:.1} CPU core-hours for the unfinished cells at the rates their runs \
             measured (a pending cell at its task and algorithm's){}\n",
            if unmeasured.is_empty() {
                String::new()
            } else {
                format!("; no rate measured yet for cells {unmeasured:?}")
            }
        );
    }
    for note in &submitted.notes {
        text += &format!("\nnote: {note}\n");
    }
    Ok(text)
}

/// The env steps per second of wall time a cell's run has gone at so far (its last train.csv
/// row), if it has begun.
fn pace(cell: &Cell) -> Option<f64> {
    run::latest_pace(&cell.dir)
        .filter(|&(steps, wall)| steps > 0 && wall > 0.0)
        .map(|(steps, wall)| steps as f64 / wall)
}

/// The threads a cell's run has (its manifest's; 1 for a run not begun, the grid's default).
fn cell_threads(cell: &Cell) -> usize {
    Manifest::resumed_threads(&cell.dir).ok().flatten().unwrap_or(1)
}

/// "7_3 RUNNING", "7_4 PENDING (BeginTime)", "7_5 FAILED exit 1".
fn describe(task: &TaskState) -> String {
    let detail = match (&task.exit_code, &task.reason) {
        (Some(code), _) if task.has_failed() => format!(" exit {}", code.strip_suffix(":0").unwrap_or(code)),
        (_, Some(reason)) if task.is_active() => format!(" ({reason})"),
        _ => String::new(),
    };
    format!("{} {}{detail}", task.task, task.state)
}

/// How a failed task ended, in words: state, exit code (status:signal) and Slurm's reason.
fn describe_end(task: &TaskState) -> String {
    let mut words = task.state.clone();
    if let Some(code) = &task.exit_code {
        words += &format!(", exit code {code}");
    }
    if let Some(reason) = &task.reason {
        words += &format!(", reason {reason}");
    }
    words
}
