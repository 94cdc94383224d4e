//! `tdmpc-bench status`: one line per cell, read from its run directory (stale where another
//! config than the suite's wrote it), with the Slurm
//! state of its array task where the suite was submitted, and the log tail of each task
//! that failed.

use crate::Result;
use crate::grid::cell::CellState;
use crate::grid::slurm::{self, TaskState};
use crate::grid::suite_file::Suite;
use crate::run;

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
                (*env_step, format!("resumes from {from}"))
            }
            CellState::Failed { error } => (run::latest_env_step(&cell.dir).unwrap_or(0), error.clone()),
            CellState::Pending => (0, String::new()),
        };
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
    for note in &submitted.notes {
        text += &format!("\nnote: {note}\n");
    }
    Ok(text)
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
