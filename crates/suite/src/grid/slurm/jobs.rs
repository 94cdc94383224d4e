//! The suite's submissions (`slurm/submissions.jsonl` under its run root, one JSON line per
//! sbatch) and where their array tasks stand, as Slurm says: squeue while it remembers the
//! job (MinJobAge after its end), scontrol for a failed task's exit code, sacct after that.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::grid::slurm::commands;
use crate::grid::slurm::script::log_path;
use crate::grid::suite_file::Cell;
use crate::{Result, SuiteError};

const SUBMISSIONS: &str = "submissions.jsonl";

/// One sbatch of an array.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Submission {
    pub job_id: String,
    pub submitted_unix: u64,
    pub script: PathBuf,
    /// Array task id (the cell's index in the suite as submitted) -> the cell's run
    /// directory, which names the cell even after the suite file is edited.
    pub cells: BTreeMap<usize, String>,
}

/// Append `submission` to the record in `slurm_dir`.
pub fn record(slurm_dir: &Path, submission: &Submission) -> Result<()> {
    let path = slurm_dir.join(SUBMISSIONS);
    let io = |error| SuiteError::Io { op: "appending to", path: path.clone(), error };
    let mut file = std::fs::OpenOptions::new().create(true).append(true).open(&path).map_err(io)?;
    let line = serde_json::to_string(submission).map_err(|e| io(std::io::Error::other(e)))?;
    writeln!(file, "{line}").map_err(io)
}

/// Every recorded submission, oldest first (none if the suite was never submitted).
pub fn submissions(slurm_dir: &Path) -> Result<Vec<Submission>> {
    let path = slurm_dir.join(SUBMISSIONS);
    let text = match std::fs::read_to_string(&path) {
        Ok(text) => text,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(error) => return Err(SuiteError::Io { op: "reading", path, error }),
    };
    let parse = |(i, line): (usize, &str)| {
        serde_json::from_str(line).map_err(|e| SuiteError::Csv {
            path: path.clone(),
            line: Some(i as u64 + 1),
            message: format!("not a submission record ({e}); the file is written by `grid --executor slurm` only"),
        })
    };
    text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty()).map(parse).collect()
}

/// Where one array task stands.
#[derive(Debug, Clone, PartialEq)]
pub struct TaskState {
    /// `<job id>_<cell index>`, as squeue and scontrol name it.
    pub task: String,
    /// Slurm's state: PENDING, RUNNING, COMPLETED, FAILED, ...; `UNKNOWN` where Slurm no
    /// longer knows the job.
    pub state: String,
    /// Why it is pending or how it ended (squeue's reason), where Slurm says.
    pub reason: Option<String>,
    /// `exit:signal` of an ended task that did not complete.
    pub exit_code: Option<String>,
    pub log: PathBuf,
}

impl TaskState {
    /// Whether Slurm may still run it (or runs it now): the cell must not be submitted
    /// again. Any state but the ends is (PENDING, RUNNING, REQUEUED, SPECIAL_EXIT, ...).
    pub fn is_active(&self) -> bool {
        const ENDED: [&str; 10] = [
            "COMPLETED",
            "FAILED",
            "CANCELLED",
            "TIMEOUT",
            "NODE_FAIL",
            "PREEMPTED",
            "BOOT_FAIL",
            "DEADLINE",
            "OUT_OF_MEMORY",
            "UNKNOWN",
        ];
        !ENDED.contains(&self.state.as_str())
    }

    /// Whether it ended without completing.
    pub fn has_failed(&self) -> bool {
        !self.is_active() && !matches!(self.state.as_str(), "COMPLETED" | "UNKNOWN")
    }
}

/// Each submitted cell's task in the newest submission that holds it, by the cell's index,
/// with notes on what could not be asked (no Slurm client here, controller down).
#[derive(Debug, Default)]
pub struct CellTasks {
    pub tasks: BTreeMap<usize, TaskState>,
    pub notes: Vec<String>,
}

/// Ask Slurm where the tasks of the suite's submissions that ran `cells` stand.
pub fn cell_tasks(slurm_dir: &Path, cells: &[Cell]) -> Result<CellTasks> {
    let mut newest: BTreeMap<String, (String, usize)> = BTreeMap::new();
    for submission in submissions(slurm_dir)? {
        for (&task, dir) in &submission.cells {
            newest.insert(dir.clone(), (submission.job_id.clone(), task));
        }
    }
    // job -> (cell index now, array task id)
    let mut jobs: BTreeMap<String, Vec<(usize, usize)>> = BTreeMap::new();
    for cell in cells {
        if let Some((job, task)) = newest.get(&cell.dir.display().to_string()) {
            jobs.entry(job.clone()).or_default().push((cell.index, *task));
        }
    }
    let mut found = CellTasks::default();
    for (job, cells) in jobs {
        let states = match job_states(&job) {
            Ok(states) => states,
            Err(e @ SuiteError::SlurmMissing { .. }) => {
                found.notes.push(format!("Slurm states left out: {e}"));
                return Ok(found);
            }
            Err(e) => {
                found.notes.push(format!("job {job}: {e}"));
                BTreeMap::new()
            }
        };
        for (cell, task_id) in cells {
            let (state, reason, exit_code) = states.get(&task_id).cloned().unwrap_or(("UNKNOWN".into(), None, None));
            let log = log_path(slurm_dir, &job, task_id);
            let mut task = TaskState { task: format!("{job}_{task_id}"), state, reason, exit_code, log };
            if task.exit_code.is_none() && task.has_failed() {
                task.exit_code = scontrol_exit_code(&task.task);
            }
            found.tasks.insert(cell, task);
        }
    }
    Ok(found)
}

type States = BTreeMap<usize, (String, Option<String>, Option<String>)>;

/// State, reason and (from sacct) exit code of every task of array `job`, by task id.
fn job_states(job: &str) -> Result<States> {
    match commands::run("squeue", &["-h", "-t", "all", "-r", "-j", job, "-o", "%K|%T|%r"]) {
        Ok(out) => Ok(out
            .lines()
            .filter_map(|line| {
                let mut fields = line.split('|').map(str::trim);
                let task = fields.next()?.parse().ok()?;
                let state = fields.next()?.to_string();
                let reason = fields.next().filter(|r| !r.is_empty() && *r != "None").map(String::from);
                Some((task, (state, reason, None)))
            })
            .collect()),
        // squeue forgets a job MinJobAge after it ends; the accounting database remembers.
        Err(SuiteError::SlurmRefused { message, .. }) if message.contains("Invalid job id") => sacct_states(job),
        Err(e) => Err(e),
    }
}

fn sacct_states(job: &str) -> Result<States> {
    let out = commands::run("sacct", &["-n", "-P", "-X", "-j", job, "-o", "JobID,State,ExitCode"])?;
    Ok(out
        .lines()
        .filter_map(|line| {
            let mut fields = line.split('|');
            let task = fields.next()?.split_once('_')?.1.parse().ok()?;
            // "CANCELLED by 1000" -> CANCELLED
            let state = fields.next()?.split_whitespace().next()?.to_string();
            let exit_code = fields.next().map(|c| c.trim().to_string());
            Some((task, (state, None, exit_code)))
        })
        .collect())
}

/// `ExitCode=` of `scontrol show job TASK`, while slurmctld remembers the task.
fn scontrol_exit_code(task: &str) -> Option<String> {
    let out = commands::run("scontrol", &["-o", "show", "job", task]).ok()?;
    out.split_whitespace().find_map(|field| field.strip_prefix("ExitCode=")).map(String::from)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn submissions_are_recorded_one_line_each_and_read_back_in_order() {
        let dir = std::env::temp_dir().join(format!("tdmpc-bench-submissions-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        assert!(submissions(&dir).unwrap().is_empty());
        let cells = BTreeMap::from([(0, "runs/a".to_string()), (2, "runs/b".to_string())]);
        let first = Submission { job_id: "7".into(), submitted_unix: 1, script: dir.join("a.sbatch"), cells };
        let second = Submission { job_id: "9".into(), cells: BTreeMap::from([(2, "runs/b".into())]), ..first.clone() };
        record(&dir, &first).unwrap();
        record(&dir, &second).unwrap();
        assert_eq!(submissions(&dir).unwrap(), [first, second]);
        std::fs::write(dir.join(SUBMISSIONS), "{not json\n").unwrap();
        let bad = submissions(&dir).unwrap_err().to_string();
        assert!(bad.contains("submissions.jsonl:1") && bad.contains("grid --executor slurm"), "{bad}");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_task_is_active_until_it_ends_and_failed_unless_it_completed() {
        let task = |state: &str| TaskState {
            task: "7_1".into(),
            state: state.into(),
            reason: None,
            exit_code: None,
            log: PathBuf::new(),
        };
        assert!(task("PENDING").is_active() && task("RUNNING").is_active() && task("REQUEUED").is_active());
        assert!(task("SPECIAL_EXIT").is_active(), "a state this list does not know may still run");
        assert!(!task("COMPLETED").is_active() && !task("COMPLETED").has_failed());
        assert!(task("FAILED").has_failed() && task("TIMEOUT").has_failed() && task("CANCELLED").has_failed());
        assert!(!task("UNKNOWN").has_failed() && !task("UNKNOWN").is_active());
    }
}
