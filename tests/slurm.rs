//! `grid --executor slurm` against a real Slurm: the single-node cluster that `make test`
//! starts with .ci/slurm-local.sh (Debian's slurm-wlm and munge). Without a running Slurm
//! these tests say so and pass, unless TDMPC_BENCH_REQUIRE_SLURM=1 (as in CI), where that
//! is a failure.

#![allow(clippy::unwrap_used)] // test helpers: a failure here is a test failure

mod common;

use common::{tempdir, text};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// The cluster has two CPUs: one test's array at a time, so that timings stay predictable.
static CLUSTER: Mutex<()> = Mutex::new(());

/// How long an array may take before the test gives up.
const PATIENCE: Duration = Duration::from_secs(420);

/// Whether a Slurm answers here; if not, the skip is said (or, where required, fails).
fn slurm_running(test: &str) -> bool {
    let answer = Command::new("sinfo").args(["-h", "-o", "%T"]).output();
    let why = match &answer {
        Ok(out) if out.status.success() && !out.stdout.is_empty() => return true,
        Ok(out) => format!("sinfo failed: {}", text(out).trim()),
        Err(e) => format!("sinfo cannot run: {e}"),
    };
    if std::env::var("TDMPC_BENCH_REQUIRE_SLURM").is_ok_and(|v| v == "1") {
        panic!("{test}: Slurm is required here (TDMPC_BENCH_REQUIRE_SLURM=1), but {why}");
    }
    eprintln!("SKIPPED {test}: no running Slurm ({why}); as root, `.ci/slurm-local.sh up` starts one");
    false
}

fn fixtures() -> &'static Path {
    Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures"))
}

/// `tdmpc-bench ARGS SUITE` with the fixtures' environments importable; sbatch passes the
/// environment on to the tasks.
fn bench(args: &[&str], suite: &Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_tdmpc-bench"))
        .args(args)
        .arg(suite)
        .env("PYTHONPATH", fixtures())
        .output()
        .unwrap()
}

/// A suite of tiny TD-MPC cells named "slurm-test", its run root at `dir/<runs>`.
fn suite(dir: &Path, runs: &str, tasks: &[&str], seeds: &[u64], env_steps: u64) -> PathBuf {
    let list = |items: Vec<String>| items.join(", ");
    let text = format!(
        "name = \"slurm-test\"\ntasks = [{}]\nalgos = [\"tdmpc\"]\nseeds = [{}]\nenv_steps = {env_steps}\n\
         eval_every = 150\neval_episodes = 2\nout = {:?}\n\n\
         [algo.tdmpc]\nseed_steps = 100\nnum_samples = 32\nnum_elites = 4\nmlp_dim = 32\n",
        list(tasks.iter().map(|t| format!("{t:?}")).collect()),
        list(seeds.iter().map(u64::to_string).collect()),
        dir.join(runs).display().to_string()
    );
    let path = dir.join(format!("{runs}.toml"));
    std::fs::write(&path, text).unwrap();
    path
}

fn cell_dir(dir: &Path, runs: &str, task: &str, seed: u64) -> PathBuf {
    dir.join(runs).join(task.replace(':', "-")).join("tdmpc").join(format!("seed_{seed}"))
}

/// The job id of `grid --executor slurm`'s "submitted job N: ..." line.
fn submitted_job(out: &Output) -> String {
    let said = text(out);
    assert!(out.status.success(), "{said}");
    let line = said.lines().find(|l| l.starts_with("submitted job ")).unwrap_or_else(|| panic!("{said}"));
    line["submitted job ".len()..].split(':').next().unwrap().to_string()
}

fn squeue(args: &[&str]) -> String {
    let out = Command::new("squeue").args(args).output().unwrap();
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// Poll `done` every `every` until it holds; fail with `what_failed()` after PATIENCE.
fn poll_until(every: Duration, done: impl Fn() -> bool, what_failed: impl Fn() -> String) {
    let start = Instant::now();
    while !done() {
        assert!(start.elapsed() < PATIENCE, "after {PATIENCE:?}: {}", what_failed());
        std::thread::sleep(every);
    }
}

/// Wait until no task of `job` is pending or running.
fn wait_for(job: &str) {
    poll_until(
        Duration::from_millis(500),
        || squeue(&["-h", "-r", "-j", job, "-t", "PD,R,CG,CF,RQ,S", "-o", "%i"]).trim().is_empty(),
        || format!("job {job} still queued: {}", squeue(&["-t", "all"])),
    );
}

/// Wait until `cell` has a checkpoint and at least `episodes` training rows.
fn wait_for_training(cell: &Path, episodes: usize) {
    let rows = || std::fs::read_to_string(cell.join("train.csv")).map_or(0, |t| t.lines().count().saturating_sub(1));
    poll_until(
        Duration::from_millis(100),
        || cell.join("checkpoint/progress.json").exists() && rows() >= episodes,
        || format!("{} never trained", cell.display()),
    );
}

/// A requeued task waits about two minutes before Slurm starts it again: start it now.
fn start_when_requeued(task: &str) {
    poll_until(
        Duration::from_millis(200),
        || squeue(&["-h", "-j", task, "-o", "%T"]).trim() == "PENDING",
        || format!("{task} was not requeued: {}", squeue(&["-t", "all"])),
    );
    // slurmd refuses to launch a job it is still cleaning up after ("already killed, do not
    // launch batch job"), and the task then fails: let the old attempt's end settle first.
    std::thread::sleep(Duration::from_secs(5));
    let started = Command::new("scontrol").args(["update", &format!("JobId={task}"), "StartTime=now"]).status();
    assert!(started.unwrap().success());
}

/// A file's lines without the wall-clock column, which no two runs share.
fn rows(path: &Path) -> Vec<String> {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    text.lines().map(|l| l.rsplit_once(',').map_or(l, |(kept, _)| kept).to_string()).collect()
}

fn assert_same_rows(cell: &Path, reference: &Path) {
    assert!(cell.join("done").exists(), "{} finished", cell.display());
    for file in ["eval.csv", "train.csv"] {
        assert_eq!(rows(&cell.join(file)), rows(&reference.join(file)), "{}: {file}", cell.display());
    }
}

#[test]
fn a_grid_submitted_to_slurm_writes_what_a_local_grid_writes_and_is_not_submitted_twice() {
    if !slurm_running("a_grid_submitted_to_slurm_...") {
        return;
    }
    let _cluster = CLUSTER.lock().unwrap_or_else(|e| e.into_inner());
    let dir = tempdir("slurm", "grid");
    let tasks = ["gym:myenvs:MyLine-v0", "gym:Pendulum-v1"];
    let on_slurm = suite(&dir, "slurm", &tasks, &[1, 2], 450);
    let out = bench(&["grid", "--executor", "slurm", "--time", "20", "--array-parallelism", "2"], &on_slurm);
    let job = submitted_job(&out);
    // Right after the submission each cell's task is queued or running.
    let status = text(&bench(&["status"], &on_slurm));
    for cell in 0..4 {
        let line = status.lines().find(|l| l.trim_start().starts_with(&format!("{cell} "))).unwrap();
        assert!(
            line.contains(&format!("{job}_{cell} PENDING")) || line.contains(&format!("{job}_{cell} RUNNING")),
            "{status}"
        );
    }
    let script = dir.join("slurm/slurm");
    assert!(std::fs::read_dir(&script).unwrap().any(|f| f.unwrap().path().extension().is_some_and(|e| e == "sbatch")));
    wait_for(&job);
    let status = text(&bench(&["status"], &on_slurm));
    assert_eq!(status.matches(" COMPLETED").count(), 4, "{status}");
    assert_eq!(status.matches(" done ").count(), 4, "{status}");

    let local = suite(&dir, "local", &tasks, &[1, 2], 450);
    let out = bench(&["grid", "--jobs", "2"], &local);
    assert!(out.status.success(), "{}", text(&out));
    for task in tasks {
        for seed in [1, 2] {
            assert_same_rows(&cell_dir(&dir, "slurm", task, seed), &cell_dir(&dir, "local", task, seed));
        }
    }
    let again = bench(&["grid", "--executor", "slurm"], &on_slurm);
    assert!(again.status.success() && text(&again).contains("nothing to submit: 4 cell(s) done"), "{}", text(&again));
    let records = std::fs::read_to_string(dir.join("slurm/slurm/submissions.jsonl")).unwrap();
    assert_eq!(records.lines().count(), 1, "{records}");
}

#[test]
fn a_task_requeued_mid_run_resumes_with_every_row_once() {
    if !slurm_running("a_task_requeued_mid_run_...") {
        return;
    }
    let _cluster = CLUSTER.lock().unwrap_or_else(|e| e.into_inner());
    let dir = tempdir("slurm", "requeue");
    let task = "gym:myenvs:MyLine-v0";
    let on_slurm = suite(&dir, "slurm", &[task], &[1, 2], 1200);
    let job = submitted_job(&bench(&["grid", "--executor", "slurm", "--time", "20"], &on_slurm));
    // Cell 0 gets Slurm's warning before a time limit (USR1 to the batch shell): it stops and
    // requeues itself. Cell 1 is requeued from outside, as a preemption would (SIGTERM).
    wait_for_training(&cell_dir(&dir, "slurm", task, 1), 4);
    wait_for_training(&cell_dir(&dir, "slurm", task, 2), 4);
    // A changed config cannot be forced onto cells that are still running; the tasks read the
    // suite as submitted, so the edit is harmless to them.
    let submitted = std::fs::read_to_string(&on_slurm).unwrap();
    std::fs::write(&on_slurm, submitted.replace("mlp_dim = 32", "mlp_dim = 16")).unwrap();
    let forced = bench(&["grid", "--executor", "slurm", "--force"], &on_slurm);
    assert!(!forced.status.success() && text(&forced).contains("still queued or running"), "{}", text(&forced));
    std::fs::write(&on_slurm, submitted).unwrap();
    let warned = Command::new("scancel").args(["--signal=USR1", "--batch", &format!("{job}_0")]).status();
    assert!(warned.unwrap().success());
    let requeued = Command::new("scontrol").args(["requeue", &format!("{job}_1")]).status();
    assert!(requeued.unwrap().success());
    start_when_requeued(&format!("{job}_0"));
    start_when_requeued(&format!("{job}_1"));
    wait_for(&job);

    let local = suite(&dir, "local", &[task], &[1, 2], 1200);
    let out = bench(&["grid", "--jobs", "2"], &local);
    assert!(out.status.success(), "{}", text(&out));
    for (seed, signal) in [(1, "SIGUSR1"), (2, "SIGTERM")] {
        let cell = cell_dir(&dir, "slurm", task, seed);
        assert_same_rows(&cell, &cell_dir(&dir, "local", task, seed));
        let log = std::fs::read_to_string(dir.join(format!("slurm/slurm/{job}_{}.log", seed - 1))).unwrap();
        assert!(log.contains(&format!("stopped by {signal}: rerun the same command to resume")), "{log}");
        assert!(log.contains("attempt 2,"), "{log}");
    }
    let status = text(&bench(&["status"], &on_slurm));
    assert_eq!(status.matches(" COMPLETED").count(), 2, "{status}");
}

#[test]
fn a_failed_task_shows_its_exit_code_and_log_and_is_submitted_again() {
    if !slurm_running("a_failed_task_...") {
        return;
    }
    let _cluster = CLUSTER.lock().unwrap_or_else(|e| e.into_inner());
    let dir = tempdir("slurm", "failed");
    // CarRacing needs Box2D, which the venv lacks: its cell fails when it makes the env.
    let path = suite(&dir, "slurm", &["gym:myenvs:MyLine-v0", "gym:CarRacing-v3"], &[1], 150);
    let job = submitted_job(&bench(&["grid", "--executor", "slurm"], &path));
    wait_for(&job);
    let status = text(&bench(&["status"], &path));
    assert!(status.contains(&format!("{job}_0 COMPLETED")), "{status}");
    assert!(status.contains(&format!("{job}_1 FAILED exit 1")), "{status}");
    let failed = status.lines().find(|l| l.trim_start().starts_with("1 ")).unwrap();
    assert!(failed.contains(" failed ") && failed.contains("Box2D"), "the cell records its error: {status}");
    assert!(status.contains(&format!("cell 1: Slurm task {job}_1 FAILED, exit code 1:0")), "{status}");
    assert!(status.contains("    error: ") && status.contains("Box2D"), "the log's tail: {status}");
    // A resubmission runs what is left: the failed cell.
    let again = bench(&["grid", "--executor", "slurm"], &path);
    let second = submitted_job(&again);
    assert!(text(&again).contains("1 cell(s) (1)"), "{}", text(&again));
    wait_for(&second);
}

#[test]
fn slurm_errors_say_what_to_install_or_fix() {
    let dir = tempdir("slurm", "errors");
    let path = suite(&dir, "slurm", &["gym:myenvs:MyLine-v0"], &[1], 150);
    let expect = |args: &[&str], env: &[(&str, &str)], words: &[&str]| {
        let mut command = Command::new(env!("CARGO_BIN_EXE_tdmpc-bench"));
        command.args(args).arg(&path).env("PYTHONPATH", fixtures());
        for (key, value) in env {
            command.env(key, value);
        }
        let out = command.output().unwrap();
        assert!(!out.status.success(), "{args:?} failed");
        for word in words {
            assert!(text(&out).contains(word), "{word:?} in: {}", text(&out));
        }
        assert!(!text(&out).contains("panicked"), "{}", text(&out));
    };
    // No Slurm client at all (a PATH without sbatch): nothing is written either.
    expect(&["grid", "--executor", "slurm"], &[("PATH", "/nonexistent")], &["sbatch is not on PATH", "slurm-client"]);
    assert!(!dir.join("slurm/slurm/submissions.jsonl").exists());
    expect(&["grid", "--executor", "slurm", "--time", "1"], &[], &["--time", "more than 180 s"]);
    expect(&["grid", "--partition", "cpu"], &[], &["--partition is an option of --executor slurm"]);
    // --dry-run writes the script and submits nothing, Slurm or not.
    let dry = bench(&["grid", "--executor", "slurm", "--dry-run", "--partition", "cpu", "--mem", "2G"], &path);
    assert!(dry.status.success(), "{}", text(&dry));
    assert!(text(&dry).contains("#SBATCH --partition=cpu\n#SBATCH --mem=2G") && text(&dry).contains("not submitted"));

    if !slurm_running("slurm_errors_say_what_to_install_or_fix (the cluster's refusals)") {
        return;
    }
    expect(&["grid", "--executor", "slurm", "--partition", "nosuch"], &[], &["invalid partition", "sinfo -s"]);
    // A controller nobody runs: a slurm.conf naming an unused port (sbatch retries ~10 s).
    let conf = dir.join("nowhere.conf");
    std::fs::write(&conf, "ClusterName=nowhere\nSlurmctldHost=localhost\nSlurmctldPort=9\nAuthType=auth/munge\n")
        .unwrap();
    expect(
        &["grid", "--executor", "slurm"],
        &[("SLURM_CONF", conf.to_str().unwrap())],
        &["Unable to contact slurm controller", "scontrol ping"],
    );
    assert!(!dir.join("slurm/slurm/submissions.jsonl").exists(), "no failed submission is recorded");
}
