//! The job-array script: one array task per unfinished cell, its task id the cell's index,
//! each running `tdmpc-bench cell` (the command the local executor runs too), asking for a
//! signal before its time limit and requeueing itself when it comes.

use std::path::{Path, PathBuf};

use crate::run::signals::EXIT_RESUMABLE;
use crate::{Result, SuiteError};

/// What the array asks Slurm for, and how its tasks run.
#[derive(Debug, Clone)]
pub struct SlurmOptions {
    pub partition: Option<String>,
    /// Each task's time limit, in one of sbatch's --time formats.
    pub time: Option<String>,
    /// CPUs per task, which are also the cell's torch threads.
    pub cpus_per_task: usize,
    pub gpus_per_task: Option<usize>,
    /// Memory per node, as sbatch's --mem takes it (e.g. 8G).
    pub mem: Option<String>,
    pub account: Option<String>,
    /// At most this many tasks at once (the array's `%N`).
    pub array_parallelism: Option<usize>,
    /// Seconds before the time limit at which the task is told to stop and requeue itself.
    pub signal_before_s: u64,
    /// Further `#SBATCH` options, e.g. `--qos=long`.
    pub sbatch_args: Vec<String>,
    /// Passed on to the cells.
    pub venv: Option<PathBuf>,
}

impl SlurmOptions {
    /// Two minutes: the time a cell needs to stop, with room for slurmctld's 30-second
    /// signalling tick (which can send the signal up to 60 s early).
    pub const SIGNAL_BEFORE_S: u64 = 120;

    pub fn new(cpus_per_task: usize) -> Self {
        SlurmOptions {
            partition: None,
            time: None,
            cpus_per_task,
            gpus_per_task: None,
            mem: None,
            account: None,
            array_parallelism: None,
            signal_before_s: Self::SIGNAL_BEFORE_S,
            sbatch_args: Vec::new(),
            venv: None,
        }
    }

    /// Refuse what sbatch would refuse, or what would break the script, before anything is
    /// written: each value goes into an `#SBATCH` line of its own.
    pub fn check(&self) -> Result<()> {
        let bad = |key: &str, value: &str, expected: &str| SuiteError::Setting {
            key: key.into(),
            value: value.into(),
            expected: expected.into(),
        };
        for (key, value) in [("--partition", &self.partition), ("--account", &self.account)] {
            if let Some(v) = value
                && (v.is_empty() || v.chars().any(|c| c.is_whitespace() || c.is_control()))
            {
                return Err(bad(
                    key,
                    v,
                    "a name without spaces (sinfo -s lists the partitions, sacctmgr the accounts)",
                ));
            }
        }
        if let Some(mem) = &self.mem {
            let digits = mem.trim_end_matches(['K', 'M', 'G', 'T', 'k', 'm', 'g', 't']);
            if digits.is_empty() || !digits.bytes().all(|b| b.is_ascii_digit()) || mem.len() - digits.len() > 1 {
                return Err(bad("--mem", mem, "a size such as 4096 (MiB), 500M or 8G"));
            }
        }
        if let Some(time) = &self.time {
            let seconds = time_limit_s(time).ok_or_else(|| {
                bad("--time", time, "minutes, MM:SS, HH:MM:SS, D-HH, D-HH:MM, D-HH:MM:SS or UNLIMITED, e.g. 12:00:00")
            })?;
            // slurmctld signals on a 30-second tick, up to 60 s before the asked time.
            let least = self.signal_before_s.saturating_add(60);
            if matches!(seconds, TimeLimit::Seconds(s) if s <= least) {
                return Err(bad(
                    "--time",
                    time,
                    &format!(
                        "more than {least} s: the stop signal comes {} s before the end (--signal-before), and up to 60 s earlier",
                        self.signal_before_s
                    ),
                ));
            }
        }
        for arg in &self.sbatch_args {
            if !arg.starts_with('-') || arg.chars().any(|c| c == '\n' || c == '\r') {
                return Err(bad("--sbatch-arg", arg, "one sbatch option on one line, e.g. --qos=long"));
            }
            let name = arg.split(['=', ' ']).next().unwrap_or_default();
            if let Some((_, instead)) = OWN_OPTIONS.iter().find(|(own, _)| own.split(',').any(|o| o == name)) {
                return Err(bad("--sbatch-arg", arg, instead));
            }
        }
        Ok(())
    }
}

/// The sbatch options the script sets itself, which the array needs as they are (task id =
/// cell index, one log per task appended to, the stop signal, requeueing), with what to
/// use instead.
const OWN_OPTIONS: [(&str, &str); 7] = [
    ("--array,-a", "not --array: the array is the unfinished cells (limit it with --array-parallelism)"),
    (
        "--output,-o,--error,-e,--open-mode",
        "not --output, --error or --open-mode: each task logs to slurm/<job>_<cell>.log",
    ),
    ("--signal", "not --signal: use --signal-before SECONDS"),
    ("--no-requeue,--requeue", "not --requeue/--no-requeue: the array is requeueable, so that preempted cells resume"),
    ("--cpus-per-task,-c", "not --cpus-per-task here: use --cpus-per-task"),
    ("--ntasks,-n", "not --ntasks: each array task is one cell process"),
    (
        "--time,-t,--partition,-p,--mem,--account,-A,--gpus-per-task",
        "not this option here: tdmpc-bench grid has it under the same name",
    ),
];

/// A job's time limit as sbatch's --time gives it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum TimeLimit {
    Seconds(u64),
    /// UNLIMITED, INFINITE or 0.
    Unlimited,
}

/// The time limit in any of sbatch's --time formats; None for what sbatch would refuse.
fn time_limit_s(text: &str) -> Option<TimeLimit> {
    if ["unlimited", "infinite", "0"].contains(&text.to_ascii_lowercase().as_str()) {
        return Some(TimeLimit::Unlimited);
    }
    let number = |s: &str| (!s.is_empty() && s.bytes().all(|b| b.is_ascii_digit())).then(|| s.parse::<u64>().ok())?;
    let (days, rest) = match text.split_once('-') {
        Some((d, rest)) => (Some(number(d)?), rest),
        None => (None, text),
    };
    let parts: Vec<u64> = rest.split(':').map(number).collect::<Option<_>>()?;
    let (d, h, m, s) = match (days, parts.as_slice()) {
        (None, [m]) => (0, 0, *m, 0),
        (None, [m, s]) => (0, 0, *m, *s),
        (None, [h, m, s]) => (0, *h, *m, *s),
        (Some(d), [h]) => (d, *h, 0, 0),
        (Some(d), [h, m]) => (d, *h, *m, 0),
        (Some(d), [h, m, s]) => (d, *h, *m, *s),
        _ => return None,
    };
    let seconds = d.checked_mul(86400)?.checked_add(h.checked_mul(3600)?)?.checked_add(m.checked_mul(60)?)?;
    Some(TimeLimit::Seconds(seconds.checked_add(s)?))
}

/// Where the array's task logs go, one `<job id>_<cell index>.log` each.
pub fn log_path(slurm_dir: &Path, job_id: &str, cell: usize) -> PathBuf {
    slurm_dir.join(format!("{job_id}_{cell}.log"))
}

/// What one script runs: which cells of which suite, from where.
pub struct ArrayJob<'a> {
    pub name: &'a str,
    pub suite: &'a Path,
    pub cells: &'a [usize],
    /// The directory of the logs (and of the script).
    pub slurm_dir: &'a Path,
    /// The directory the cells run in (their run directories are relative to it).
    pub workdir: &'a Path,
    pub exe: &'a Path,
}

/// The batch script of `job`. Paths are absolute, so it runs from anywhere on the cluster's
/// shared filesystem.
pub fn script(job: &ArrayJob, opts: &SlurmOptions) -> String {
    let mut lines = vec![
        "#!/bin/bash".to_string(),
        format!("# tdmpc-bench grid {}: one array task per unfinished cell, its task id the cell's index", job.name),
        format!("#SBATCH --job-name={}", job_name(job.name)),
        format!(
            "#SBATCH --array={}{}",
            array_spec(job.cells),
            opts.array_parallelism.map(|n| format!("%{n}")).unwrap_or_default()
        ),
        "#SBATCH --ntasks=1".into(),
        format!("#SBATCH --cpus-per-task={}", opts.cpus_per_task),
        format!("#SBATCH --output={}", job.slurm_dir.join("%A_%a.log").display()),
        // A requeued attempt appends to the log instead of truncating it.
        "#SBATCH --open-mode=append".into(),
        "#SBATCH --requeue".into(),
        format!("#SBATCH --signal=B:USR1@{}", opts.signal_before_s),
    ];
    let optional = [
        ("partition", opts.partition.clone()),
        ("time", opts.time.clone()),
        ("mem", opts.mem.clone()),
        ("account", opts.account.clone()),
        ("gpus-per-task", opts.gpus_per_task.map(|n| n.to_string())),
    ];
    lines.extend(optional.into_iter().filter_map(|(key, value)| Some(format!("#SBATCH --{key}={}", value?))));
    lines.extend(opts.sbatch_args.iter().map(|arg| format!("#SBATCH {arg}")));
    let venv = opts.venv.as_ref().map(|v| format!(" --venv {}", quote(v))).unwrap_or_default();
    lines.push(format!(
        r#"
# Slurm's warning before the time limit (USR1, to this shell only) and a preemption, requeue or
# scancel (TERM, to every process) stop the cell at once, resumable from its last checkpoint.
# After the warning the task requeues itself; after TERM, Slurm decides (a preemption or a
# requeue runs it again, scancel ends it). The traps only keep the first signal: bash must not
# do work inside them. The loop polls, so that a signal that comes between two commands is
# still passed on within a second.
signal=
trap 'signal=${{signal:-USR1}}' USR1
trap 'signal=${{signal:-TERM}}' TERM
cd {workdir} || exit 1
echo "tdmpc-bench: cell $SLURM_ARRAY_TASK_ID, attempt $((${{SLURM_RESTART_COUNT:-0}} + 1)), job $SLURM_JOB_ID on $(hostname), $(date -Is)"
{exe}{venv} cell {suite} --index "$SLURM_ARRAY_TASK_ID" --threads {threads} &
cell=$!
forwarded=
while kill -0 "$cell" 2>/dev/null; do
    if [ -n "$signal" ] && [ -z "$forwarded" ]; then
        kill -s "$signal" "$cell" 2>/dev/null
        forwarded=1
    fi
    sleep 1 &
    wait $!
done
wait "$cell"
status=$?
if [ "$signal" = USR1 ] && [ "$status" = {resumable} ]; then
    echo "tdmpc-bench: cell $SLURM_ARRAY_TASK_ID stopped before the time limit: requeueing it"
    scontrol requeue "${{SLURM_ARRAY_JOB_ID}}_${{SLURM_ARRAY_TASK_ID}}"
fi
exit "$status""#,
        workdir = quote(job.workdir),
        exe = quote(job.exe),
        suite = quote(job.suite),
        threads = opts.cpus_per_task,
        resumable = EXIT_RESUMABLE,
    ));
    lines.join("\n") + "\n"
}

/// The suite's name as a job name: characters other than letters, digits, `.`, `_` and `-`
/// become `_` (an #SBATCH line ends at white space).
fn job_name(name: &str) -> String {
    name.chars().map(|c| if c.is_ascii_alphanumeric() || "._-".contains(c) { c } else { '_' }).collect()
}

/// A path as one shell word.
fn quote(path: &Path) -> String {
    format!("'{}'", path.display().to_string().replace('\'', r"'\''"))
}

/// Sorted indices as Slurm writes an array: runs of consecutive indices as "a-b".
pub fn array_spec(indices: &[usize]) -> String {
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

    fn job<'a>(cells: &'a [usize]) -> ArrayJob<'a> {
        ArrayJob {
            name: "t",
            suite: Path::new("/shared/suites/t.toml"),
            cells,
            slurm_dir: Path::new("/shared/runs/t/slurm"),
            workdir: Path::new("/shared/it's here"),
            exe: Path::new("/opt/tdmpc-bench"),
        }
    }

    #[test]
    fn the_script_is_an_array_of_the_given_cells_with_the_asked_resources() {
        let mut opts = SlurmOptions::new(2);
        opts.partition = Some("cpu".into());
        opts.time = Some("12:00:00".into());
        opts.array_parallelism = Some(4);
        opts.sbatch_args = vec!["--qos=long".into()];
        let script = script(&job(&[0, 1, 2, 5, 7, 8]), &opts);
        for line in [
            "#SBATCH --array=0-2,5,7-8%4\n",
            "#SBATCH --cpus-per-task=2\n",
            "#SBATCH --output=/shared/runs/t/slurm/%A_%a.log\n",
            "#SBATCH --requeue\n",
            "#SBATCH --signal=B:USR1@120\n",
            "#SBATCH --partition=cpu\n",
            "#SBATCH --time=12:00:00\n",
            "#SBATCH --qos=long\n",
            "cd '/shared/it'\\''s here' || exit 1\n",
            "'/opt/tdmpc-bench' cell '/shared/suites/t.toml' --index \"$SLURM_ARRAY_TASK_ID\" --threads 2 &\n",
            "if [ \"$signal\" = USR1 ] && [ \"$status\" = 75 ]; then\n",
        ] {
            assert!(script.contains(line), "{line:?} missing from:\n{script}");
        }
        assert!(!script.contains("--mem") && !script.contains("--account"), "unset options are left out");
        assert_eq!(job_name("my suite\n#x"), "my_suite__x");
    }

    #[test]
    fn time_limits_read_as_sbatch_reads_them() {
        let cases = [("30", 1800), ("5:30", 330), ("1:00:00", 3600), ("2-3", 183600), ("1-0:1", 86460)];
        for (text, seconds) in cases {
            assert_eq!(time_limit_s(text), Some(TimeLimit::Seconds(seconds)), "{text}");
        }
        for text in ["UNLIMITED", "infinite", "0"] {
            assert_eq!(time_limit_s(text), Some(TimeLimit::Unlimited), "{text}");
        }
        for text in ["", "1:2:3:4", "a", "1-", "-1", "1:x", "99999999999999999999", "999999999999999-0"] {
            assert_eq!(time_limit_s(text), None, "{text}");
        }
    }

    #[test]
    fn bad_options_are_refused_with_what_would_be_right() {
        let with = |f: &dyn Fn(&mut SlurmOptions)| {
            let mut opts = SlurmOptions::new(1);
            f(&mut opts);
            opts.check().map_err(|e| e.to_string())
        };
        assert!(with(&|_| {}).is_ok());
        let time = with(&|o| o.time = Some("1:2:3:4".into())).unwrap_err();
        assert!(time.contains("HH:MM:SS"), "{time}");
        let short = with(&|o| o.time = Some("3".into())).unwrap_err();
        assert!(short.contains("more than 180 s") && short.contains("--signal-before"), "{short}");
        assert!(with(&|o| o.time = Some("4".into())).is_ok());
        assert!(with(&|o| o.mem = Some("8GB".into())).unwrap_err().contains("8G"));
        assert!(with(&|o| o.partition = Some("a b".into())).unwrap_err().contains("sinfo -s"));
        assert!(with(&|o| o.sbatch_args = vec!["qos=long".into()]).unwrap_err().contains("--qos=long"));
        assert!(with(&|o| o.time = Some("UNLIMITED".into())).is_ok());
        assert!(with(&|o| o.mem = Some("8g".into())).is_ok());
        for (own, instead) in [("--array=0-3", "--array-parallelism"), ("-o x.log", "slurm/<job>_<cell>.log")] {
            let refused = with(&|o| o.sbatch_args = vec![own.into()]).unwrap_err();
            assert!(refused.contains(instead), "{refused}");
        }
    }
}
