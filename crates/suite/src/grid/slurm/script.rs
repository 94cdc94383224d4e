//! The Slurm executor: the suite's unfinished cells as one job array, one
//! `tdmpc-bench cell` per array task (the command the local executor runs too).

use std::path::Path;

use crate::grid::cell::CellState;
use crate::grid::suite_file::Suite;
use crate::{Result, SuiteError};

/// A Slurm batch script that runs the suite's unfinished cells as one job array, one
/// `tdmpc-bench cell` per array task (the same command the local grid runs). Cells resume
/// from their checkpoints, so resubmitting the script after a preemption continues them.
pub fn slurm_script(suite: &Suite, exe: &Path, threads: usize, extra: &[String]) -> Result<String> {
    let pending: Vec<usize> = suite.cells().iter().filter(|c| !CellState::of(c).is_done()).map(|c| c.index).collect();
    if pending.is_empty() {
        return Err(SuiteError::NothingToRun { suite: suite.path.clone() });
    }
    let absolute = |p: &Path| std::path::absolute(p).unwrap_or_else(|_| p.to_path_buf());
    let logs = absolute(&suite.out).join("slurm");
    let mut script = format!(
        "#!/bin/bash\n#SBATCH --job-name={name}\n#SBATCH --array={array}\n#SBATCH --cpus-per-task={threads}\n#SBATCH --output={logs}/%A_%a.log\n",
        name = suite.name,
        array = index_ranges(&pending),
        logs = logs.display()
    );
    for line in extra {
        script += &format!("#SBATCH {line}\n");
    }
    script += &format!(
        "mkdir -p {logs}\ncd {cwd}\nexec {exe} cell {suite} --index \"$SLURM_ARRAY_TASK_ID\" --threads {threads}\n",
        logs = logs.display(),
        cwd = absolute(Path::new(".")).display(),
        exe = exe.display(),
        suite = absolute(&suite.path).display()
    );
    Ok(script)
}

/// Sorted indices as Slurm writes an array: runs of consecutive indices as "a-b".
fn index_ranges(indices: &[usize]) -> String {
    let mut ranges: Vec<(usize, usize)> = Vec::new();
    for &i in indices {
        match ranges.last_mut() {
            Some((_, end)) if *end + 1 == i => *end = i,
            _ => ranges.push((i, i)),
        }
    }
    let text: Vec<String> =
        ranges.iter().map(|&(a, b)| if a == b { a.to_string() } else { format!("{a}-{b}") }).collect();
    text.join(",")
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::grid::suite_file::tests::{GOOD, write};

    #[test]
    fn the_slurm_script_is_a_job_array_of_the_unfinished_cells() {
        let suite = Suite::load(&write("slurm", GOOD)).unwrap();
        let script = slurm_script(&suite, Path::new("/opt/tdmpc-bench"), 2, &["--partition=cpu".into()]).unwrap();
        assert!(script.starts_with("#!/bin/bash\n#SBATCH --job-name=t\n#SBATCH --array=0-7\n"), "{script}");
        assert_eq!(index_ranges(&[0, 1, 2, 5, 7, 8]), "0-2,5,7-8");
        assert!(script.contains("#SBATCH --cpus-per-task=2\n") && script.contains("#SBATCH --partition=cpu\n"));
        assert!(
            script.contains("exec /opt/tdmpc-bench cell /")
                && script.contains(r#"--index "$SLURM_ARRAY_TASK_ID" --threads 2"#)
        );
    }
}
