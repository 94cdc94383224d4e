//! A user's own agent in Python, `--algo py:<module>:<Class>` (docs/agents.md): it learns on
//! the suite's loop and rows, resumes exactly after a kill, joins a grid and its report beside
//! TD-MPC, and each way of breaking the protocol fails with what was wrong.

#![allow(clippy::unwrap_used)] // test helpers: a failure here is a test failure

mod common;

use common::{tempdir, text};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

const LEARNER: &str = "py:random_search:RandomSearch";
/// A point pushed towards 0 along a line, 50 steps (tests/fixtures/myenvs.py).
const TASK: &str = "gym:myenvs:MyLine-v0";

/// The binary with the example agents, the fixture agents and the fixture envs importable.
fn bench() -> Command {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let path = std::env::join_paths([root.join("examples/agents"), root.join("tests/fixtures")]).unwrap();
    let mut command = Command::new(env!("CARGO_BIN_EXE_tdmpc-bench"));
    command.env("PYTHONPATH", path);
    command
}

/// `train` of `algo` on MyLine into `out`: (env steps, eval every), 5 evaluation episodes.
fn train(algo: &str, out: &Path, (env_steps, every): (u64, u64), extra: &[&str]) -> Command {
    let mut command = bench();
    command.args(["train", "--algo", algo, "--task", TASK, "--threads", "1", "--eval-episodes", "5"]);
    command.args(["--env-steps", &env_steps.to_string(), "--eval-every", &every.to_string(), "--out"]);
    command.arg(out).args(extra);
    command
}

fn column(path: &Path, name: &str) -> Vec<String> {
    let text = std::fs::read_to_string(path).unwrap();
    let mut reader = csv::Reader::from_reader(text.as_bytes());
    let at = reader.headers().unwrap().iter().position(|h| h == name).unwrap();
    reader.records().map(|r| r.unwrap()[at].to_string()).collect()
}

/// The mean return of each evaluation, by nominal step.
fn curve(run: &Path) -> Vec<(u64, f64)> {
    let path = run.join("eval.csv");
    let (steps, returns) = (column(&path, "nominal_step"), column(&path, "return"));
    let mut curve: Vec<(u64, f64, u32)> = Vec::new();
    for (step, ret) in steps.iter().zip(&returns) {
        let (step, ret): (u64, f64) = (step.parse().unwrap(), ret.parse().unwrap());
        match curve.last_mut() {
            Some(last) if last.0 == step => (last.1, last.2) = (last.1 + ret, last.2 + 1),
            _ => curve.push((step, ret, 1)),
        }
    }
    curve.into_iter().map(|(step, sum, n)| (step, sum / f64::from(n))).collect()
}

/// Rows without the wall-clock column, which no two runs share.
fn rows_without_wall(path: &Path) -> Vec<String> {
    let text = std::fs::read_to_string(path).unwrap();
    text.lines().map(|l| l.rsplit_once(',').unwrap().0.to_string()).collect()
}

#[test]
fn a_python_agent_learns_on_the_suites_loop_and_rows() {
    let dir = tempdir("agents", "learns");
    let out = dir.join("run");
    let run = train(LEARNER, &out, (3000, 1000), &["--set", "sigma=0.5"]).output().unwrap();
    assert!(run.status.success(), "{}", text(&run));
    let curve = curve(&out);
    assert_eq!(curve.iter().map(|(s, _)| *s).collect::<Vec<_>>(), [0, 1000, 2000, 3000]);
    let (first, last) = (curve[0].1, curve[3].1);
    assert!(last > first + 5.0, "random search improves the line policy: {curve:?}");
    // The agent's dict, averaged per episode, in train.csv; its record in the manifest.
    let metrics = column(&out.join("train.csv"), "metrics");
    assert!(metrics.iter().all(|m| m.contains("\"best_return\":")), "{metrics:?}");
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("manifest.json")).unwrap()).unwrap();
    assert_eq!(manifest["algo"], LEARNER);
    assert_eq!(manifest["config"]["sigma"], 0.5, "a TOML-typed value: {}", manifest["config"]);
    assert_eq!(manifest["agent"]["agent"], LEARNER);
    assert_eq!(manifest["agent"]["module_sha256"].as_str().unwrap().len(), 64);
    assert_eq!(manifest["agent"]["module_file"], "examples/agents/random_search.py", "relative, no absolute path");
    assert!(manifest["agent"]["packages"]["numpy"].is_string(), "{}", manifest["agent"]);
}

#[test]
fn a_killed_python_agent_resumes_to_the_rows_of_an_uninterrupted_run() {
    let dir = tempdir("agents", "resume");
    let (whole, killed) = (dir.join("whole"), dir.join("killed"));
    let budget = (3000, 1000);
    // A checkpoint after every episode, so that the kill lands between two of them.
    let every_episode = ["--checkpoint-minutes", "0"];
    assert!(train(LEARNER, &whole, budget, &every_episode).output().unwrap().status.success());
    let mut command = train(LEARNER, &killed, budget, &every_episode);
    let mut child = command.stdout(Stdio::null()).stderr(Stdio::null()).spawn().unwrap();
    let train_csv = killed.join("train.csv");
    while column_count(&train_csv) < 25 {
        std::thread::sleep(std::time::Duration::from_millis(20));
        assert!(child.try_wait().unwrap().is_none(), "killed before it finished");
    }
    child.kill().unwrap();
    child.wait().unwrap();
    let resumed = train(LEARNER, &killed, budget, &every_episode).output().unwrap();
    assert!(resumed.status.success(), "{}", text(&resumed));
    for file in ["eval.csv", "train.csv"] {
        assert_eq!(rows_without_wall(&killed.join(file)), rows_without_wall(&whole.join(file)), "{file}");
    }
}

fn column_count(path: &Path) -> usize {
    std::fs::read_to_string(path).map(|t| t.lines().count().saturating_sub(1)).unwrap_or(0)
}

/// A grid with TD-MPC, `sb3:TD3`, `sb3:PPO` and a `py:` agent, a failing `py:` cell among
/// them, then its report.
#[test]
fn a_python_agent_joins_a_grid_and_its_report() {
    let dir = tempdir("agents", "grid");
    let suite = dir.join("mine.toml");
    let text_of_suite = format!(
        r#"name = "mine"
tasks = ["{TASK}"]
algos = ["tdmpc", "sb3:TD3", "sb3:PPO", "{LEARNER}", "py:myagents:Nan"]
seeds = [1]
env_steps = 300
eval_every = 150
eval_episodes = 2
out = {:?}

[algo.tdmpc]
seed_steps = 100
num_samples = 32
num_elites = 4
mlp_dim = 32

[algo."sb3:TD3"]
learning_starts = 100

[algo."sb3:PPO"]
n_steps = 64
batch_size = 32

[algo."{LEARNER}"]
sigma = 0.3
"#,
        dir.join("runs").display().to_string()
    );
    std::fs::write(&suite, text_of_suite).unwrap();
    let grid = bench().args(["grid", "--jobs", "1"]).arg(&suite).output().unwrap();
    let said = text(&grid);
    assert!(!grid.status.success(), "{said}");
    assert!(said.contains("1 of 5 cells failed") && said.contains("py:myagents:Nan.act returned"), "{said}");
    let cell = |algo: &str| dir.join("runs/gym-myenvs-MyLine-v0").join(algo).join("seed_1");
    for done in ["tdmpc", "sb3-TD3", "sb3-PPO", "py-random_search-RandomSearch"] {
        assert!(cell(done).join("done").exists(), "{done}: {said}");
    }
    let failed = std::fs::read_to_string(cell("py-myagents-Nan").join("failed.txt")).unwrap();
    assert!(failed.contains("not finite"), "{failed}");
    let status = bench().arg("status").arg(&suite).output().unwrap();
    assert_eq!(text(&status).matches(" done ").count(), 4, "{}", text(&status));

    // A suite's mistakes about a user's algorithm are shown where they are written: a table
    // of one that no cell runs (a typo of its name), a class that is not there (at `algos`).
    let good = std::fs::read_to_string(&suite).unwrap();
    for (wrong, expected) in [
        (
            good.replace(r#"[algo."sb3:PPO"]"#, r#"[algo."sb3:PP0"]"#),
            "mine-typo.toml:19:7: overrides for sb3:PP0, which is not in algos",
        ),
        (
            good.replace(LEARNER, "py:random_search:RandomSerch"),
            "mine-typo.toml:3:41: py:random_search:RandomSerch on gym:myenvs:MyLine-v0: py:random_search:RandomSerch: random_search has no class 'RandomSerch'",
        ),
    ] {
        let typo = dir.join("mine-typo.toml");
        std::fs::write(&typo, &wrong).unwrap();
        let out = bench().arg("status").arg(&typo).output().unwrap();
        assert!(!out.status.success() && text(&out).contains(expected), "expected {expected:?} in: {}", text(&out));
    }

    let report = dir.join("report");
    let out = bench().arg("report").arg(dir.join("runs")).arg("--out").arg(&report).output().unwrap();
    assert!(out.status.success(), "{}", text(&out));
    let aggregate = std::fs::read_to_string(report.join("aggregate.csv")).unwrap();
    assert!(aggregate.contains(&format!(",{TASK},{LEARNER},300,1,")), "{aggregate}");
    for algo in ["tdmpc", "sb3:TD3", "sb3:PPO"] {
        assert!(aggregate.contains(&format!(",{TASK},{algo},300,1,")), "{algo}: {aggregate}");
    }
    // An SB3 algorithm's manifest reads its arguments back from the model it built.
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(cell("sb3-PPO").join("manifest.json")).unwrap()).unwrap();
    assert_eq!(
        (manifest["sb3"]["sb3_arguments"]["n_steps"].as_u64(), manifest["config"]["n_steps"].as_str()),
        (Some(64), Some("64"))
    );
}

/// A user's agent on a benchmark task is reported beside every published curve of that task
/// (TD-MPC, TD-MPC2, SAC and DreamerV3's), as TD-MPC is beside its own.
#[test]
fn a_python_agent_is_reported_beside_the_published_curves_of_its_task() {
    let dir = tempdir("agents", "published");
    let run = dir.join("runs/random");
    let mut command = bench();
    command.args(["train", "--algo", "py:random_agent:Random", "--task", "dmc:cartpole-swingup", "--env-steps"]);
    let out =
        command.args(["1000", "--eval-every", "1000", "--eval-episodes", "1", "--out"]).arg(&run).output().unwrap();
    assert!(out.status.success(), "{}", text(&out));
    let report = dir.join("report");
    let out = bench()
        .arg("report")
        .arg(dir.join("runs"))
        .args(["--reference", "published", "--reps", "50", "--out"])
        .arg(&report)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", text(&out));
    assert!(!text(&out).contains("no published curve"), "the task's published curves are drawn: {}", text(&out));
}

/// Any SB3 algorithm by name, sb3-contrib's too, on the SAC baseline's loop; one that cannot act
/// in the task's action space, an unknown name and the arguments the suite sets are refused
/// before anything is written.
#[test]
fn sb3_algorithms_by_name_are_checked_before_anything_is_written() {
    let dir = tempdir("agents", "sb3");
    let tqc = train("sb3:TQC", &dir.join("tqc"), (100, 100), &["--set", "learning_starts=50"]).output().unwrap();
    assert!(tqc.status.success(), "sb3-contrib's TQC: {}", text(&tqc));
    for (algo, extra, expected) in [
        ("sb3:DQN", &[][..], "sb3:DQN cannot act in this task's action space Box(-1.0, 1.0, (1,), float32)"),
        (
            "sb3:TD4",
            &[],
            "stable-baselines3 2.9.2 has no algorithm 'TD4' (did you mean sb3:TD3?); its algorithms: sb3:A2C",
        ),
        ("sb3:PPO", &["--set", "seed=3"], "sb3:PPO seed: set by the suite"),
        ("sb3:PPO", &["--set", "n_step=3"], "sb3:PPO has no hyperparameter 'n_step'; did you mean n_steps"),
        ("sb3:TD3", &["--set", "learning_rate=-1"], "sb3:TD3 learning_rate=-1: expected a positive number"),
        ("sb3:my-algo", &[], "unknown algorithm \"sb3:my-algo\": <Name> is a class name"),
    ] {
        let out = dir.join("run");
        let run = train(algo, &out, (100, 100), extra).output().unwrap();
        let said = text(&run);
        assert!(!run.status.success() && said.contains(expected), "{algo}: expected {expected:?} in: {said}");
        assert!(!said.contains("Traceback") && !said.contains("panicked"), "{algo}: {said}");
        assert!(!out.exists(), "{algo} left its --out");
    }
}

/// Each way of breaking the protocol: one message naming the agent, the method, the env step
/// and what was expected (the agent's own exceptions with their traceback); a run that fails
/// before it starts leaves nothing behind.
#[test]
fn bad_agents_fail_with_what_was_wrong() {
    let dir = tempdir("agents", "bad");
    let cases: [(&str, &str, bool); 13] = [
        ("py:nosuchmodule:Agent", "py:nosuchmodule:Agent: importing 'nosuchmodule' failed: ModuleNotFoundError", false),
        ("py:myagents:Nope", "myagents has no class 'Nope' (its classes: ", false),
        (
            "py:myagents:NoObserve",
            "py:myagents:NoObserve has no method observe: an agent implements act, observe",
            false,
        ),
        (
            "py:myagents:NoExplore",
            "py:myagents:NoExplore.act(self, observation) cannot be called as the suite calls it (got an unexpected keyword argument 'explore'): expected act(self, observation, *, explore)",
            false,
        ),
        ("py:my-agents:X", "unknown algorithm \"py:my-agents:X\": <module> is a dotted Python module name", false),
        (
            "py:myagents:Wide",
            "py:myagents:Wide.act returned array([0., 0.], dtype=float32) at env step 0: shape (2,), not (1,)",
            false,
        ),
        ("py:myagents:Nan", "at env step 0: not finite; expected an element of Box(-1.0, 1.0, (1,), float32)", false),
        (
            "py:myagents:Far",
            "py:myagents:Far.act returned array([2.], dtype=float32) at env step 0: out of bounds",
            false,
        ),
        ("py:myagents:Ints", "dtype int64, not a float dtype", false),
        ("py:myagents:Listed", "py:myagents:Listed.act returned [0.0] at env step 0: a list, not a numpy array", false),
        (
            "py:myagents:Raises",
            "py:myagents:Raises.act at env step 0: Python raised ValueError(\"my agent's own bug\")",
            true,
        ),
        (
            "py:myagents:RaisesInObserve",
            "py:myagents:RaisesInObserve.observe at env step 0: Python raised RuntimeError('observe broke')",
            true,
        ),
        (
            "py:myagents:Wordy",
            "py:myagents:Wordy.observe returned 'loss': 'high' at env step 0: expected a number",
            false,
        ),
    ];
    for (algo, expected, traceback) in cases {
        let out: PathBuf = dir.join(algo.replace(':', "-"));
        let run = train(algo, &out, (100, 100), &[]).output().unwrap();
        let said = text(&run);
        assert_eq!(run.status.code(), Some(1), "{algo}: {said}");
        assert!(said.contains(expected), "{algo}: expected {expected:?} in: {said}");
        assert!(!said.contains("panicked"), "{algo}: {said}");
        assert_eq!(said.contains("Traceback"), traceback, "{algo}: a traceback only for the agent's own code: {said}");
    }
    // Refused before the run began: nothing left behind.
    for algo in [
        "py:nosuchmodule:Agent",
        "py:myagents:Nope",
        "py:myagents:NoObserve",
        "py:myagents:NoExplore",
        "py:my-agents:X",
    ] {
        assert!(!dir.join(algo.replace(':', "-")).exists(), "{algo} left its --out");
    }
    let save = train("py:myagents:RaisesInSave", &dir.join("save"), (200, 100), &[]).output().unwrap();
    assert!(
        text(&save).contains("py:myagents:RaisesInSave.save at env step 50: Python raised RuntimeError('save broke')"),
        "{}",
        text(&save)
    );
}
