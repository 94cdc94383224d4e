//! End-to-end runs of `tdmpc-bench grid`, `cell` and `status` on tiny suites.

#![allow(clippy::unwrap_used)] // test helpers: a failure here is a test failure

mod common;

use common::{tempdir, text};
use std::collections::HashSet;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

/// A tiny suite in `dir` whose cells write under dir/runs.
fn suite(dir: &Path, tasks: &[&str], algos: &[&str], env_steps: u64, eval_every: u64) -> PathBuf {
    let quoted = |items: &[&str]| items.iter().map(|s| format!("{s:?}")).collect::<Vec<_>>().join(", ");
    let text = format!(
        r#"name = "tiny"
tasks = [{}]
algos = [{}]
seeds = [1, 2]
env_steps = {env_steps}
eval_every = {eval_every}
eval_episodes = 2
out = {:?}

[algo.tdmpc]
seed_steps = 200
num_samples = 32
num_elites = 4
batch_size = 32
mlp_dim = 32
enc_dim = 32
latent_dim = 16
iterations = 2

[algo.sac]
sac_protocol = "sb3"
learning_starts = 200
"#,
        quoted(tasks),
        quoted(algos),
        dir.join("runs").display().to_string()
    );
    let path = dir.join("tiny.toml");
    std::fs::write(&path, text).unwrap();
    path
}

fn bench(args: &[&str], suite: &Path) -> Command {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_tdmpc-bench"));
    cmd.args(args).arg(suite);
    cmd
}

fn run(args: &[&str], suite: &Path) -> Output {
    bench(args, suite).output().unwrap()
}

fn rows(path: &Path) -> Vec<Vec<String>> {
    std::fs::read_to_string(path).unwrap().lines().skip(1).map(|l| l.split(',').map(String::from).collect()).collect()
}

fn rows_if_any(path: &Path) -> usize {
    std::fs::read_to_string(path).map(|t| t.lines().count().saturating_sub(1)).unwrap_or(0)
}

/// Every cell directory under dir/runs, with the eval.csv checks that no row is lost or
/// doubled: each (env_step, episode) once, at every evaluation point of the budget.
fn check_complete(dir: &Path, cells: usize, evals: usize) {
    let mut seen = 0;
    for task in std::fs::read_dir(dir.join("runs")).unwrap() {
        for algo in std::fs::read_dir(task.unwrap().path()).unwrap() {
            for seed in std::fs::read_dir(algo.unwrap().path()).unwrap() {
                let cell = seed.unwrap().path();
                assert!(cell.join("done").exists(), "{} finished", cell.display());
                let eval = rows(&cell.join("eval.csv"));
                let keys: HashSet<(String, String)> = eval.iter().map(|r| (r[5].clone(), r[8].clone())).collect();
                assert_eq!((eval.len(), keys.len()), (evals * 2, evals * 2), "{}: {eval:?}", cell.display());
                let train = rows(&cell.join("train.csv"));
                let episodes: Vec<u64> = train.iter().map(|r| r[5].parse().unwrap()).collect();
                assert_eq!(episodes, (0..episodes.len() as u64).collect::<Vec<_>>(), "{}", cell.display());
                seen += 1;
            }
        }
    }
    assert_eq!(seen, cells);
}

#[test]
fn a_tiny_grid_runs_every_cell_and_a_rerun_skips_them() {
    let dir = tempdir("grid", "complete");
    let suite = suite(&dir, &["gym:Pendulum-v1"], &["tdmpc", "sac"], 400, 200);
    let out = run(&["grid", "--jobs", "2"], &suite);
    assert!(out.status.success(), "{}", text(&out));
    check_complete(&dir, 4, 3);
    let status = run(&["status"], &suite);
    assert_eq!(text(&status).matches(" done ").count(), 4, "{}", text(&status));

    let again = run(&["grid"], &suite);
    assert!(again.status.success());
    assert!(text(&again).contains("4 already done, 0 to run"), "{}", text(&again));
    check_complete(&dir, 4, 3);

    // Results of a build from before a config key existed are still this suite's results.
    for seed in ["seed_1", "seed_2"] {
        let path = dir.join("runs/gym-Pendulum-v1/tdmpc").join(seed).join("manifest.json");
        let mut manifest: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        assert!(manifest["config"].as_object_mut().unwrap().remove("num_channels").is_some());
        std::fs::write(&path, manifest.to_string()).unwrap();
    }
    let older = run(&["grid"], &suite);
    assert!(older.status.success(), "{}", text(&older));
    assert!(text(&older).contains("4 already done, 0 to run"), "{}", text(&older));

    // A changed config is refused before anything runs, then rerun from scratch with --force.
    let changed = std::fs::read_to_string(&suite).unwrap().replace("iterations = 2", "iterations = 1");
    std::fs::write(&suite, changed).unwrap();
    let refused = run(&["grid"], &suite);
    assert!(!refused.status.success());
    assert!(text(&refused).contains("config of 2 cell(s) changed") && text(&refused).contains("--force"));
    // status shows what grid would refuse: those cells are stale, not done.
    let status = text(&run(&["status"], &suite));
    assert_eq!((status.matches(" stale ").count(), status.matches(" done ").count()), (2, 2), "{status}");
    assert!(status.contains("changed since it ran: grid --force discards its results"), "{status}");
    let forced = run(&["grid", "--force"], &suite);
    assert!(forced.status.success(), "{}", text(&forced));
    assert!(text(&forced).contains("2 already done, 2 to run"), "{}", text(&forced));
}

#[test]
fn a_killed_grid_resumes_with_no_row_lost_or_doubled() {
    let dir = tempdir("grid", "killed");
    let suite = suite(&dir, &["gym:Pendulum-v1"], &["tdmpc"], 1000, 200);
    let mut grid = bench(&["grid", "--jobs", "2"], &suite).stdout(Stdio::null()).stderr(Stdio::null()).spawn().unwrap();
    // SIGKILL the supervisor once both cells are well into training, past a checkpoint.
    let cell = |s: u32| dir.join(format!("runs/gym-Pendulum-v1/tdmpc/seed_{s}"));
    let trained = || {
        (1..=2)
            .filter(|&s| {
                cell(s).join("checkpoint/progress.json").exists() && rows_if_any(&cell(s).join("train.csv")) >= 3
            })
            .count()
    };
    let start = Instant::now();
    while trained() < 2 && start.elapsed() < Duration::from_secs(300) {
        assert!(grid.try_wait().unwrap().is_none(), "the grid ended before it could be killed");
        std::thread::sleep(Duration::from_millis(100));
    }
    std::thread::sleep(Duration::from_millis(500));
    grid.kill().unwrap();
    grid.wait().unwrap();
    std::thread::sleep(Duration::from_millis(500)); // the cells die with their supervisor
    let status = text(&run(&["status"], &suite));
    assert!(status.contains("partial") && status.contains("resumes from env step"), "{status}");

    let out = run(&["grid", "--jobs", "2"], &suite);
    assert!(out.status.success(), "{}", text(&out));
    check_complete(&dir, 2, 6);
}

#[test]
fn sigterm_stops_the_grid_and_its_cells_and_a_rerun_completes() {
    let dir = tempdir("grid", "sigterm");
    let suite = suite(&dir, &["gym:Pendulum-v1"], &["tdmpc"], 1000, 200);
    let grid = bench(&["grid", "--jobs", "2"], &suite).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
    let checkpoint = dir.join("runs/gym-Pendulum-v1/tdmpc/seed_1/checkpoint/progress.json");
    let start = Instant::now();
    while !checkpoint.exists() && start.elapsed() < Duration::from_secs(300) {
        std::thread::sleep(Duration::from_millis(100));
    }
    let killed = Command::new("kill").args(["-TERM", &grid.id().to_string()]).status().unwrap();
    assert!(killed.success());
    let out = grid.wait_with_output().unwrap();
    assert!(!out.status.success(), "an interrupted grid exits non-zero");
    assert!(text(&out).contains("rerun the same command to resume"), "{}", text(&out));
    // status says how fast each stopped cell went and what the grid has left at those rates.
    let status = text(&run(&["status"], &suite));
    let seed_1 = status.lines().find(|l| l.contains(" 1  partial ")).unwrap_or_default();
    assert!(seed_1.contains(" env steps/s so far, about ") && seed_1.contains(" h left at that rate"), "{status}");
    assert!(status.contains("left: about ") && status.contains(" CPU core-hours for the unfinished cells"), "{status}");
    // Its cells were stopped with it: nothing holds their locks, and a rerun completes them.
    let again = run(&["grid", "--jobs", "2"], &suite);
    assert!(again.status.success(), "{}", text(&again));
    check_complete(&dir, 2, 6);
}

#[test]
fn a_failing_cell_is_reported_and_the_others_finish() {
    let dir = tempdir("grid", "failing");
    // CarRacing needs Box2D, which the venv lacks: making it raises inside Python.
    let suite = suite(&dir, &["gym:CarRacing-v3", "gym:Pendulum-v1"], &["tdmpc"], 200, 200);
    let out = run(&["grid", "--jobs", "2"], &suite);
    assert!(!out.status.success());
    let report = text(&out);
    assert!(report.contains("2 of 4 cells failed"), "{report}");
    assert!(report.contains("gym:CarRacing-v3 tdmpc seed 1") && report.contains("Box2D"), "{report}");
    let status = text(&run(&["status"], &suite));
    assert_eq!((status.matches(" done ").count(), status.matches(" failed ").count()), (2, 2), "{status}");
}

#[test]
fn bad_suite_files_fail_before_any_cell_starts() {
    let dir = tempdir("grid", "bad");
    let good = std::fs::read_to_string(suite(&dir, &["gym:Pendulum-v1"], &["tdmpc"], 200, 200)).unwrap();
    let path = dir.join("bad.toml");
    let cases = [
        (good.replace("eval_every", "eval_evry"), "unknown field `eval_evry`"),
        (good.replace("gym:Pendulum-v1", "gym:Pendulum-v7"), "Pendulum-v1"),
        (good.replace(r#"algos = ["tdmpc"]"#, r#"algos = ["tdmcp"]"#), "bad.toml:3:"),
        (good.replace("iterations = 2", "iteratons = 2"), "iterations"),
        // A GPU that this machine lacks is refused before any cell starts; a typo at its line.
        (good.replace("iterations = 2", "iterations = 2\ndevice = \"cuda\""), "CUDA device(s) on this machine"),
        (good.replace("iterations = 2", "iterations = 2\ndevice = \"gpu\""), "use cpu, cuda or cuda:N"),
        (
            good.replace(r#"algos = ["tdmpc"]"#, r#"algos = ["tdmpc", "sac"]"#)
                .replace("learning_starts = 200", "learning_starts = 200\ndevice = \"cuda\""),
            "SAC runs SB3 on the CPU: drop --device",
        ),
        (
            good.replace(r#"algos = ["tdmpc"]"#, r#"algos = ["tdmpc", "sac"]"#)
                .replace("learning_starts", "learning_start"),
            "learning_starts",
        ),
        // The name is a directory name: no separators, no `..`, the rule said.
        (good.replace(r#"name = "tiny""#, r#"name = "../elsewhere""#), "bad.toml:1:8: suite name \"../elsewhere\""),
        (good.replace(r#"name = "tiny""#, r#"name = "a/b""#), "use letters, digits, '-', '_' and '.' (not first)"),
        // A cell twice: refused at its line.
        (good.replace("seeds = [1, 2]", "seeds = [1, 2, 1]"), "bad.toml:4:16: the seed 1 is listed twice"),
        (good.replace(r#"algos = ["tdmpc"]"#, r#"algos = ["tdmpc", "tdmpc"]"#), "the algorithm tdmpc is listed twice"),
        (
            good.replace(r#"tasks = ["gym:Pendulum-v1"]"#, r#"tasks = ["gym:Pendulum-v1", "gym:Pendulum-v1"]"#),
            "bad.toml:2:29: the task gym:Pendulum-v1 is listed twice",
        ),
        // Every count has bounds, refused at its line.
        (
            good.replace("env_steps = 200", "env_steps = 0"),
            "bad.toml:5:13: env_steps = 0: expected a whole number in 1..",
        ),
        (good.replace("eval_episodes = 2", "eval_episodes = 100000"), "bad.toml:7:17: eval_episodes = 100000"),
        (good.replace("iterations = 2", "iterations = 1000"), "bad.toml:18:1: tdmpc overrides for gym:Pendulum-v1"),
        (good.replace("iterations = 2", "iterations = 1000"), "iterations=1000: expected a whole number in 1..=100"),
        // A bad key is shown at its own line, not at every line of its table.
        (good.replace("iterations = 2", "iterations = 2\nhorizn = 3"), "bad.toml:19:1: tdmpc overrides"),
        (good.replace("num_samples = 32", "num_samples = 2"), "bad.toml:12:1: tdmpc overrides"),
        // SAC's keys that the suite sets itself, with where to set them instead.
        (
            good.replace(r#"algos = ["tdmpc"]"#, r#"algos = ["tdmpc", "sac"]"#)
                .replace("learning_starts = 200", "learning_starts = 200\nseed = 3"),
            "SAC seed: set by the suite, not by --set or a suite's [algo.sac] table: the run's seed seeds SAC",
        ),
    ];
    for (text_of_suite, expected) in cases {
        std::fs::write(&path, &text_of_suite).unwrap();
        // grid, status and a cell alone refuse the same suite the same way, and start nothing
        // (but for a GPU that this machine lacks: status may be asked on a login node without one).
        let status: &[&str] = if expected.contains("CUDA device") { &["grid"] } else { &["status"] };
        // A cell checks its own task and overrides: a SAC cell where the suite has them.
        let cell = if text_of_suite.contains(r#""sac"]"#) { "2" } else { "0" };
        for command in [&["grid"][..], status, &["cell", "--index", cell]] {
            let out = run(command, &path);
            assert!(!out.status.success(), "{command:?}: {}", text(&out));
            assert!(text(&out).contains(expected), "{command:?}: expected {expected:?} in: {}", text(&out));
            assert!(!dir.join("runs").exists(), "{command:?}: no cell started");
        }
    }
    let out = run(&["cell", "--index", "7"], &dir.join("tiny.toml"));
    assert!(text(&out).contains("no cell 7: the suite has 2 cells (0-1)"), "{}", text(&out));
    // train --suite takes the same rule.
    let out = Command::new(env!("CARGO_BIN_EXE_tdmpc-bench"))
        .args(["train", "--task", "gym:Pendulum-v1", "--suite", "../x", "--out"])
        .arg(dir.join("never"))
        .output()
        .unwrap();
    assert!(!out.status.success() && text(&out).contains("suite name \"../x\""), "{}", text(&out));
    assert!(!dir.join("never").exists());
}

/// `queue` runs the cells a queue file lists, from several suites, in its order; a cell that
/// fails does not stop the ones after it, a rerun skips what is done, and a cell its suite
/// does not have is refused at load with the queue file's line.
#[test]
fn a_queue_runs_cells_of_several_suites_in_order_and_goes_on_past_a_failure() {
    let dir = tempdir("grid", "queue");
    for part in ["a", "b"] {
        std::fs::create_dir_all(dir.join(part)).unwrap();
    }
    let first = suite(&dir.join("a"), &["gym:Pendulum-v1"], &["tdmpc"], 400, 200);
    let second = suite(&dir.join("b"), &["gym:Pendulum-v1"], &["sac"], 400, 200);
    // The first entry's seed 2 fails: its run directory holds rows of no run (refused, not overwritten).
    let blocked = dir.join("a/runs/gym-Pendulum-v1/tdmpc/seed_2");
    std::fs::create_dir_all(&blocked).unwrap();
    std::fs::write(blocked.join("eval.csv"), "schema,suite\n2,someone-else\n").unwrap();
    let entry = |suite: &Path, algo: &str, seeds: &str| {
        format!(
            "[[cell]]\nsuite = {:?}\ntask = \"gym:Pendulum-v1\"\nalgo = {algo:?}\nseeds = {seeds}\n\n",
            suite.display()
        )
    };
    let queue = dir.join("queue.toml");
    std::fs::write(&queue, entry(&first, "tdmpc", "[2, 1]") + &entry(&second, "sac", "[1]")).unwrap();

    let out = Command::new(env!("CARGO_BIN_EXE_tdmpc-bench")).args(["queue"]).arg(&queue).output().unwrap();
    assert!(!out.status.success(), "a failed cell makes the queue exit non-zero: {}", text(&out));
    let said = text(&out);
    assert!(said.contains("1 of 3 cells failed") && said.contains("tdmpc seed 2"), "{said}");
    for done in ["a/runs/gym-Pendulum-v1/tdmpc/seed_1", "b/runs/gym-Pendulum-v1/sac/seed_1"] {
        assert!(dir.join(done).join("done").exists(), "{done} ran after the failure: {said}");
    }
    assert_eq!(std::fs::read_to_string(blocked.join("eval.csv")).unwrap(), "schema,suite\n2,someone-else\n");
    // In order: seed 2, then seed 1 of the first suite, then the second suite's cell.
    let started: Vec<&str> = said.lines().filter(|l| l.starts_with("start")).collect();
    assert_eq!(started.len(), 3, "{said}");
    assert!(started[0].contains("seed 2") && started[1].contains("seed 1") && started[2].contains("sac"), "{said}");

    let status =
        Command::new(env!("CARGO_BIN_EXE_tdmpc-bench")).args(["queue", "--status"]).arg(&queue).output().unwrap();
    let table = text(&status);
    assert!(status.status.success(), "{table}");
    assert_eq!(table.matches(" done ").count(), 2, "{table}");

    // A rerun skips the finished cells (and fails the blocked one again) without training.
    let started = Instant::now();
    let again = Command::new(env!("CARGO_BIN_EXE_tdmpc-bench")).args(["queue"]).arg(&queue).output().unwrap();
    let restarted = text(&again).lines().any(|l| l.starts_with("start") && l.contains("seed 1"));
    assert!(!again.status.success() && !restarted, "{}", text(&again));
    assert!(started.elapsed() < Duration::from_secs(120), "nothing retrained");

    std::fs::write(&queue, entry(&first, "tdmpc", "[1]") + &entry(&second, "tdmpc", "[7]")).unwrap();
    let bad = Command::new(env!("CARGO_BIN_EXE_tdmpc-bench")).args(["queue", "--status"]).arg(&queue).output().unwrap();
    let message = text(&bad);
    assert!(!bad.status.success(), "{message}");
    assert!(
        message.contains("queue.toml:7") && message.contains("has no cell gym:Pendulum-v1 / tdmpc seed 7"),
        "{message}"
    );
}
